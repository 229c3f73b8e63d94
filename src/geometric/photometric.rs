//! Photometric matching of the two views.
//!
//! The two cameras of a rig rarely see the same brightness and colour: the beam splitter
//! transmits and reflects unequal shares, and each camera has its own exposure and white
//! balance (which auto-exposure changes from frame to frame). The corrector blends the views by
//! exposure time, so an unmatched b2t view shows as a brightness ramp across the frame. Per
//! pair, the b2t view's per-channel gain over t2b is estimated from corresponding points (the
//! velocity field says where each t2b pixel's scene point lies in b2t) and divided out before
//! rendering: the frames keep t2b's photometry, as with a rig calibration (`drsc calibrate`
//! maps b2t onto t2b too).
//!
//! Measured with `drsc eval` (geometric corrector): the `--hard` test split, whose b2t view has
//! up to 6 % per-channel gain, and the standard one, which has none (README, "Default model
//! and results").

use crate::flow::dis::Flow;
use crate::flow::plane::Plane;
use rayon::prelude::*;

/// Gains outside this range are not a rig's photometry but a failed estimate.
const GAIN_RANGE: (f32, f32) = (0.5, 2.0);
/// Values this close to black or white may be clipped in one view.
const CLIP: f32 = 0.02;
/// Fewer valid samples than this per channel: no estimate (gain 1).
const MIN_SAMPLES: usize = 256;
/// About this many sample points per pair.
const SAMPLES: usize = 10_000;

/// Per-channel gain `g` with `b2t ≈ g · t2b` at corresponding points, from the `[R, G, B]`
/// planes of both views (`W × H`, values in [0, 1]) and the t2b velocity field `v` (any grid of
/// the frame's aspect, full-resolution pixels per readout). Channels without enough unclipped
/// correspondences, or with an implausible ratio, get 1.
pub fn view_gain(a: &[Plane; 3], b: &[Plane; 3], v: &Flow) -> [f32; 3] {
    let (w, h) = (a[0].w, a[0].h);
    let hm = (h as f32 - 1.0).max(1.0);
    let (kx, ky) = (v.u.w as f32 / w as f32, v.u.h as f32 / h as f32);
    let stride = ((w * h) as f64 / SAMPLES as f64).sqrt().floor().max(1.0) as usize;
    // `(t2b, b2t)` values of every corresponding sample point, per channel (NaN: clipped).
    let pairs: Vec<[(f32, f32); 3]> = (0..h)
        .into_par_iter()
        .step_by(stride)
        .flat_map_iter(|y| {
            (0..w).step_by(stride).filter_map(move |x| {
                let (xf, yf) = (x as f32, y as f32);
                let (ux, uy) =
                    v.u.sample2(&v.v, (xf + 0.5) * kx - 0.5, (yf + 0.5) * ky - 0.5);
                // Row `y` of t2b is exposed at `y/hm`, row `q_y` of b2t at `1 − q_y/hm`: the
                // scene point moves by `v·(1 − q_y/hm − y/hm)` between the two.
                let k = 1.0 + uy / hm;
                if k < 0.05 {
                    return None;
                }
                let qy = (yf + uy * (1.0 - yf / hm)) / k;
                let qx = xf + ux * (1.0 - qy / hm - yf / hm);
                if !(0.0..=w as f32 - 1.0).contains(&qx) || !(0.0..=hm).contains(&qy) {
                    return None;
                }
                Some([0, 1, 2].map(|c| {
                    let (s, t) = (a[c].at(x, y), b[c].sample(qx, qy));
                    let ok = |z: f32| (CLIP..=1.0 - CLIP).contains(&z);
                    if ok(s) && ok(t) {
                        (s, t)
                    } else {
                        (f32::NAN, f32::NAN)
                    }
                }))
            })
        })
        .collect();
    let mut g = [1.0f32; 3];
    g.par_iter_mut()
        .enumerate()
        .for_each(|(c, g)| *g = channel_gain(pairs.iter().map(|p| p[c])));
    g
}

/// The gain of one channel from its `(s, t)` pairs (NaN: clipped): the median ratio `t / s`
/// to start, then twice the ratio of sums `Σ t / Σ s` over the pairs that fit the current gain
/// (moving objects, occlusions and wrong correspondences do not).
fn channel_gain(pairs: impl Iterator<Item = (f32, f32)> + Clone) -> f32 {
    let valid = pairs.filter(|p| p.0.is_finite());
    let mut ratios: Vec<f32> = valid.clone().map(|(s, t)| t / s).collect();
    if ratios.len() < MIN_SAMPLES {
        return 1.0;
    }
    let mid = ratios.len() / 2;
    let mut g = *ratios.select_nth_unstable_by(mid, f32::total_cmp).1;
    for _ in 0..2 {
        // Within 2.5 median absolute residuals of the current fit (at least 0.01, about the
        // noise of 8-bit images).
        let mut res: Vec<f32> = valid.clone().map(|(s, t)| (t - g * s).abs()).collect();
        let med = *res.select_nth_unstable_by(mid, f32::total_cmp).1;
        let tol = (2.5 * med).max(0.01);
        let (mut ss, mut st, mut n) = (0.0f64, 0.0f64, 0usize);
        for (s, t) in valid.clone().filter(|&(s, t)| (t - g * s).abs() <= tol) {
            ss += f64::from(s);
            st += f64::from(t);
            n += 1;
        }
        if n < MIN_SAMPLES || ss <= 0.0 {
            break;
        }
        g = (st / ss) as f32;
    }
    if (GAIN_RANGE.0..=GAIN_RANGE.1).contains(&g) {
        g
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth colour texture in [0.05, 0.85].
    fn tex(w: usize, h: usize) -> [Plane; 3] {
        [0usize, 1, 2].map(|c| {
            Plane::from_fn(w, h, |x, y| {
                let (x, y) = (x as f32, y as f32);
                0.45 + 0.3 * (x * 0.13 + c as f32).sin() * (y * 0.09 - c as f32).cos()
                    + 0.1 * (x * 0.41 + y * 0.23).sin()
            })
        })
    }

    /// A b2t view that is t2b's scene moved by the velocity field, times a per-channel gain:
    /// the gain is recovered to 0.2 %, and 1 without one.
    #[test]
    fn recovers_a_per_channel_gain_through_motion() {
        let (w, h) = (96, 64);
        // Horizontal motion of 6 px per readout: b2t row `y` sees the scene `6·(1 − 2y/hm)`
        // further right than t2b row `y`; a texture varying slowly in y keeps the test simple
        // (rows match), so the shift is applied per row.
        let hm = (h - 1) as f32;
        let v = Flow {
            u: Plane::filled(48, 32, 6.0),
            v: Plane::filled(48, 32, 0.0),
        };
        let a = tex(w, h);
        for gain in [[1.0, 1.0, 1.0], [1.06, 0.97, 1.02]] {
            let b: [Plane; 3] = [0usize, 1, 2].map(|c| {
                Plane::from_fn(w, h, |x, y| {
                    let shift = 6.0 * (1.0 - 2.0 * y as f32 / hm);
                    (gain[c] * a[c].sample(x as f32 - shift, y as f32)).min(1.0)
                })
            });
            let near = |g: [f32; 3], tol: f32| {
                for c in 0..3 {
                    assert!((g[c] - gain[c]).abs() < tol, "{c}: {} vs {}", g[c], gain[c]);
                }
            };
            near(view_gain(&a, &b, &v), 0.002);
            // An object only b2t shows (bright, a tenth of the frame) does not pull the gain:
            // the plain ratio of means would be off by several percent.
            let occluded: [Plane; 3] = [0usize, 1, 2].map(|c| {
                Plane::from_fn(w, h, |x, y| {
                    if (30..60).contains(&x) && (20..40).contains(&y) {
                        0.95
                    } else {
                        b[c].at(x, y)
                    }
                })
            });
            near(view_gain(&a, &occluded, &v), 0.003);
            let mean = |p: &Plane| p.data.iter().sum::<f32>() / p.data.len() as f32;
            for c in 0..3 {
                let naive = mean(&occluded[c]) / mean(&a[c]);
                assert!((naive - gain[c]).abs() > 0.02, "{c}: naive {naive}");
            }
        }
    }

    /// Black or saturated views give no estimate: gain 1.
    #[test]
    fn clipped_views_keep_gain_one() {
        let (w, h) = (40, 30);
        let v = Flow {
            u: Plane::filled(20, 15, 0.0),
            v: Plane::filled(20, 15, 0.0),
        };
        let black = [0, 1, 2].map(|_| Plane::filled(w, h, 0.0));
        let white = [0, 1, 2].map(|_| Plane::filled(w, h, 1.0));
        assert_eq!(view_gain(&black, &white, &v), [1.0; 3]);
        assert_eq!(view_gain(&white, &white, &v), [1.0; 3]);
    }
}
