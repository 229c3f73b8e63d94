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
//! Where the ratio of the views also varies across the frame (two lenses that vignette
//! differently, a splitter whose split depends on the angle), a smooth falloff common to the
//! three channels is fitted jointly with per-channel gains and offsets ([`Falloff`]) and
//! divided out too; it is used only where it is large (≥ 8 %) and explains the views clearly
//! better than gains and offsets alone, so views without one are matched exactly as before.
//! The fit is not even tried where the median ratio of the frame's 4 × 4 regions is the same
//! everywhere (within 2 %).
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

/// `(b2t x, b2t y, [(t2b, b2t); 3])` at corresponding sample points (NaN: clipped), from the
/// `[R, G, B]` planes of both views (`W × H`, values in [0, 1]) and the t2b velocity field `v`
/// (any grid of the frame's aspect, full-resolution pixels per readout).
type Pairs = Vec<(f32, f32, [(f32, f32); 3])>;

fn correspondences(a: &[Plane; 3], b: &[Plane; 3], v: &Flow, sync: f32) -> Pairs {
    let (w, h) = (a[0].w, a[0].h);
    let hm = (h as f32 - 1.0).max(1.0);
    let (kx, ky) = (v.u.w as f32 / w as f32, v.u.h as f32 / h as f32);
    let stride = ((w * h) as f64 / SAMPLES as f64).sqrt().floor().max(1.0) as usize;
    (0..h)
        .into_par_iter()
        .step_by(stride)
        .flat_map_iter(|y| {
            (0..w).step_by(stride).filter_map(move |x| {
                let (xf, yf) = (x as f32, y as f32);
                let (ux, uy) =
                    v.u.sample2(&v.v, (xf + 0.5) * kx - 0.5, (yf + 0.5) * ky - 0.5);
                // Row `y` of t2b is exposed at `y/hm`, row `q_y` of b2t at `1 − q_y/hm + δ`
                // (`sync`: GeometricParams::sync_offset): the scene point moves by
                // `v·(1 + δ − q_y/hm − y/hm)` between the two.
                let k = 1.0 + uy / hm;
                if k < 0.05 {
                    return None;
                }
                let qy = (yf + uy * (1.0 + sync - yf / hm)) / k;
                let qx = xf + ux * (1.0 + sync - qy / hm - yf / hm);
                if !(0.0..=w as f32 - 1.0).contains(&qx) || !(0.0..=hm).contains(&qy) {
                    return None;
                }
                Some((
                    qx,
                    qy,
                    [0, 1, 2].map(|c| {
                        let (s, t) = (a[c].at(x, y), b[c].sample(qx, qy));
                        let ok = |z: f32| (CLIP..=1.0 - CLIP).contains(&z);
                        if ok(s) && ok(t) {
                            (s, t)
                        } else {
                            (f32::NAN, f32::NAN)
                        }
                    }),
                ))
            })
        })
        .collect()
}

/// Per-channel gain `g` with `b2t ≈ g · t2b` at corresponding points, from the `[R, G, B]`
/// planes of both views (`W × H`, values in [0, 1]) and the t2b velocity field `v` (any grid of
/// the frame's aspect, full-resolution pixels per readout). Channels without enough unclipped
/// correspondences, or with an implausible ratio, get 1.
pub fn view_gain(a: &[Plane; 3], b: &[Plane; 3], v: &Flow) -> [f32; 3] {
    gain_of(&correspondences(a, b, v, 0.0))
}

fn gain_of(pairs: &Pairs) -> [f32; 3] {
    let mut g = [1.0f32; 3];
    g.par_iter_mut()
        .enumerate()
        .for_each(|(c, g)| *g = channel_gain(pairs.iter().map(|p| p.2[c])));
    g
}

/// The b2t view's photometry over t2b's, `b2t ≈ gain_c · F(x, y) · t2b + offset_c`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Photometry {
    pub gain: [f32; 3],
    pub offset: [f32; 3],
    /// `None`: `F = 1`.
    pub falloff: Option<Falloff>,
}

/// The b2t view's RGB planes `b` with its photometry `ph` over t2b divided out: every pixel
/// `(b_c − offset_c) / (gain_c · F(x, y))`, in t2b's photometry.
pub fn matched_planes(b: &[Plane; 3], ph: &Photometry) -> [Plane; 3] {
    let (w, h) = (b[0].w, b[0].h);
    // F once per pixel, for all three channels.
    let f = ph
        .falloff
        .as_ref()
        .map(|f| Plane::from_fn(w, h, |x, y| f.at(x as f32, y as f32)));
    std::array::from_fn(|c| {
        let (p, k) = (&b[c], 1.0 / ph.gain[c]);
        Plane::from_fn(w, h, |x, y| {
            let i = y * w + x;
            let fi = f.as_ref().map_or(1.0, |f| f.data[i]);
            (p.data[i] - ph.offset[c]) * k / fi
        })
    })
}

/// The b2t view's photometry over t2b's: the per-channel gain ([`view_gain`]) and, with
/// `falloff`, where the views' brightness ratio also varies across the frame (a beam
/// splitter's angle-dependent split, two lenses' different vignetting), a smooth [`Falloff`]
/// fitted jointly with per-channel gains and offsets (then those replace the plain gains).
pub fn view_photometry(
    a: &[Plane; 3],
    b: &[Plane; 3],
    (v, sync): (&Flow, f32),
    falloff: bool,
) -> Photometry {
    let pairs = correspondences(a, b, v, sync);
    let gain = gain_of(&pairs);
    match falloff
        .then(|| Falloff::fit(&pairs, gain, (a[0].w, a[0].h)))
        .flatten()
    {
        Some((gain, offset, f)) => Photometry {
            gain,
            offset,
            falloff: Some(f),
        },
        None => Photometry {
            gain,
            offset: [0.0; 3],
            falloff: None,
        },
    }
}

/// At most about this many corresponding points go into the joint fit.
const FIT_POINTS: usize = 3000;
/// Unknowns of the joint fit: 3 gains, 3 offsets, the falloff's coefficients.
const K: usize = 5;
const N: usize = 6 + K;

/// A smooth brightness ratio across the frame, common to the three channels: `log F` a
/// quadratic without constant in the frame's normalised coordinates (a radial vignetting
/// difference and a linear tilt are both in it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Falloff {
    coef: [f64; K],
    /// `2/(W−1)`, `2/(H−1)`.
    scale: (f64, f64),
}

impl Falloff {
    /// Smaller variations than this (largest |log F| over the frame) are not applied: the
    /// views are matched by the per-channel gain alone, exactly as before.
    const MIN_EFFECT: f64 = 0.08;
    /// … and only where it cuts the median absolute residual of the gain-and-offset fit by at
    /// least this factor.
    const MIN_GAIN: f64 = 0.6;
    /// The fit is not tried where the median log ratio `ln(b2t / (gain·t2b))` of the 4 × 4
    /// regions of the frame spreads less than this: a falloff of [`Self::MIN_EFFECT`] at the
    /// corners spreads them by about 0.04, matched views by a few thousandths. Saves the fit's
    /// ~2 ms per 640×480 pair on views without a falloff; the frames are the same (on every
    /// split of the README's tables, with and without vignetting, bit for bit).
    const MIN_SPREAD: f64 = 0.02;
    /// Regions per side of [`Self::regional_spread`], and the fewest samples a region needs to
    /// count.
    const REGIONS: usize = 4;
    const REGION_SAMPLES: usize = 32;

    /// The spread (largest minus smallest) of the regions' median log ratio of the views after
    /// the per-channel gains `g0`, over the regions with enough samples (0 with fewer than two).
    fn regional_spread(pairs: &Pairs, g0: [f32; 3], (w, h): (usize, usize)) -> f64 {
        let n = Self::REGIONS;
        let mut bins: Vec<Vec<f64>> = vec![Vec::new(); n * n];
        for &(x, y, c) in pairs {
            let bx = ((x / w.max(1) as f32 * n as f32) as usize).min(n - 1);
            let by = ((y / h.max(1) as f32 * n as f32) as usize).min(n - 1);
            for (k, &(s, t)) in c.iter().enumerate() {
                if s.is_finite() && t.is_finite() && s > 0.0 && t > 0.0 && g0[k] > 0.0 {
                    bins[by * n + bx].push(f64::from((t / (g0[k] * s)).ln()));
                }
            }
        }
        let medians: Vec<f64> = bins
            .into_iter()
            .filter(|b| b.len() >= Self::REGION_SAMPLES)
            .map(|mut b| upper_median(&mut b))
            .collect();
        if medians.len() < 2 {
            return 0.0;
        }
        let (lo, hi) = medians
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &m| {
                (l.min(m), h.max(m))
            });
        hi - lo
    }

    fn basis(xn: f64, yn: f64) -> [f64; K] {
        [xn, yn, xn * xn, yn * yn, xn * yn]
    }

    fn log_at(&self, xn: f64, yn: f64) -> f64 {
        Self::basis(xn, yn)
            .iter()
            .zip(&self.coef)
            .map(|(b, c)| b * c)
            .sum()
    }

    /// The largest `|log F|` over the frame (on a 9 × 9 grid that includes the corners).
    pub fn strength(&self) -> f64 {
        let mut worst = 0.0f64;
        for j in 0..=8 {
            for i in 0..=8 {
                worst = worst.max(
                    self.log_at(i as f64 / 4.0 - 1.0, j as f64 / 4.0 - 1.0)
                        .abs(),
                );
            }
        }
        worst
    }

    /// `F` at pixel `(x, y)`.
    pub fn at(&self, x: f32, y: f32) -> f32 {
        self.log_at(
            f64::from(x) * self.scale.0 - 1.0,
            f64::from(y) * self.scale.1 - 1.0,
        )
        .exp() as f32
    }

    /// Gauss–Newton on `t_c = g_c · F · s_c + o_c` over the unclipped channel samples, from
    /// the gains `g0`, no offset and `F = 1`; each step keeps the samples within 2.5 median
    /// absolute residuals of the current fit (or a floor). `(gains, offsets, falloff)` where
    /// the falloff is plausible, large enough to matter, and explains the views clearly better
    /// than gains and offsets alone.
    fn fit(
        pairs: &Pairs,
        g0: [f32; 3],
        (w, h): (usize, usize),
    ) -> Option<([f32; 3], [f32; 3], Self)> {
        let scale = (
            2.0 / (w as f64 - 1.0).max(1.0),
            2.0 / (h as f64 - 1.0).max(1.0),
        );
        // `(channel, basis, s, t)`.
        let pts: Vec<(usize, [f64; K], f64, f64)> = pairs
            .iter()
            .step_by((pairs.len() / FIT_POINTS).max(1))
            .flat_map(|&(x, y, c)| {
                let b = Self::basis(f64::from(x) * scale.0 - 1.0, f64::from(y) * scale.1 - 1.0);
                c.into_iter()
                    .enumerate()
                    .filter(|(_, (s, _))| s.is_finite())
                    .map(move |(k, (s, t))| (k, b, f64::from(s), f64::from(t)))
            })
            .collect();
        if pts.len() < 3 * MIN_SAMPLES {
            return None;
        }
        let spread = Self::regional_spread(pairs, g0, (w, h));
        if spread < Self::MIN_SPREAD {
            tracing::trace!(spread, "no regional brightness ratio: falloff fit skipped");
            return None;
        }
        let (th, med) = gauss_newton(&pts, g0, true)?;
        let f = Self {
            coef: std::array::from_fn(|k| th[6 + k]),
            scale,
        };
        // Implausible fields are failed fits.
        let worst = f.strength();
        if worst < Self::MIN_EFFECT {
            tracing::trace!(worst, ?th, "photometric falloff below the threshold");
            return None;
        }
        // The same fit without the falloff (gains and offsets alone), to compare with.
        let (_, med0) = gauss_newton(&pts, g0, false)?;
        tracing::trace!(worst, med, med0, ?th, "photometric falloff fit");
        let gains: [f32; 3] = std::array::from_fn(|c| th[c] as f32);
        let offsets: [f32; 3] = std::array::from_fn(|c| th[3 + c] as f32);
        let plausible = worst < f64::from(GAIN_RANGE.1).ln()
            && gains
                .iter()
                .all(|g| (GAIN_RANGE.0..=GAIN_RANGE.1).contains(g))
            && offsets.iter().all(|o| o.abs() < 0.2);
        let better = med < Self::MIN_GAIN * med0;
        (plausible && better).then_some((gains, offsets, f))
    }
}

/// `(channel, basis, s, t)` samples of the joint fit.
type Samples = [(usize, [f64; K], f64, f64)];

/// The Gauss–Newton fit of [`Falloff::fit`] (with `falloff` false, `F` stays 1): the
/// parameters and the median absolute residual of the samples at the end.
fn gauss_newton(pts: &Samples, g0: [f32; 3], falloff: bool) -> Option<([f64; N], f64)> {
    let mut th = [0.0f64; N];
    for c in 0..3 {
        th[c] = f64::from(g0[c]);
    }
    let model = |th: &[f64; N], &(c, b, s, _): &(usize, [f64; K], f64, f64)| {
        let l: f64 = b.iter().zip(&th[6..]).map(|(b, k)| b * k).sum();
        let f = l.exp();
        (th[c] * f * s + th[3 + c], f)
    };
    let median_residual = |th: &[f64; N]| {
        let mut res: Vec<f64> = pts.iter().map(|p| (p.3 - model(th, p).0).abs()).collect();
        upper_median(&mut res)
    };
    // The tolerance's floor shrinks over the steps: the first ones must keep the corners of a
    // strong falloff, which F = 1 fits badly, the last ones only the samples that fit.
    for floor in [0.25, 0.1, 0.03, 0.01, 0.01] {
        let tol = (2.5 * median_residual(&th)).max(floor);
        let (mut jtj, mut jtr, mut n) = ([[0.0f64; N]; N], [0.0f64; N], 0usize);
        for p in pts {
            let (m, f) = model(&th, p);
            let r = p.3 - m;
            if r.abs() > tol {
                continue;
            }
            let (c, b, s) = (p.0, &p.1, p.2);
            // The sample's nonzero Jacobian entries: its channel's gain and offset, F's terms.
            let mut idx = [0usize; 2 + K];
            let mut j = [0.0f64; 2 + K];
            (idx[0], j[0]) = (c, f * s);
            (idx[1], j[1]) = (3 + c, 1.0);
            for k in 0..K {
                (idx[2 + k], j[2 + k]) = (6 + k, th[c] * f * s * b[k]);
            }
            let m = if falloff { 2 + K } else { 2 };
            for a in 0..m {
                jtr[idx[a]] += j[a] * r;
                for l in 0..m {
                    jtj[idx[a]][idx[l]] += j[a] * j[l];
                }
            }
            n += 1;
        }
        if n < 3 * MIN_SAMPLES {
            return None;
        }
        if !falloff {
            // F's unknowns have no equation: pin them at 0.
            for (k, row) in jtj.iter_mut().enumerate().skip(6) {
                row[k] = 1.0;
            }
        }
        let d = solve(jtj, jtr)?;
        for i in 0..N {
            th[i] += d[i];
        }
    }
    Some((th, median_residual(&th)))
}

/// The upper median of `v` (the element at `len/2` in order; `v` is reordered, not empty).
fn upper_median(v: &mut [f64]) -> f64 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// `x` with `A x = b` (Gaussian elimination with partial pivoting, a small ridge for
/// stability); `None` when singular.
fn solve(mut a: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    let tr: f64 = (0..N).map(|i| a[i][i]).sum::<f64>() / N as f64;
    for (i, row) in a.iter_mut().enumerate() {
        row[i] += 1e-9 * tr;
    }
    for col in 0..N {
        let piv = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-12 * tr.max(1e-300) {
            return None;
        }
        a.swap(col, piv);
        b.swap(col, piv);
        for r in col + 1..N {
            let k = a[r][col] / a[col][col];
            let pivot_row = a[col];
            for (x, p) in a[r][col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= k * p;
            }
            b[r] -= k * b[col];
        }
    }
    let mut x = [0.0f64; N];
    for r in (0..N).rev() {
        let s: f64 = (r + 1..N).map(|c| a[r][c] * x[c]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    Some(x)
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

    /// The b2t view of t2b's scene `a` under horizontal motion of 6 px per readout, with
    /// per-channel `gain` and `offset` and a falloff `f(x, y)`: b2t row `y` sees the scene
    /// `6·(1 − 2y/hm)` further right than t2b row `y` (a texture varying slowly in y keeps the
    /// tests simple: rows match, so the shift is applied per row).
    fn moved_view(
        a: &[Plane; 3],
        gain: [f32; 3],
        offset: [f32; 3],
        f: impl Fn(f32, f32) -> f32 + Sync,
    ) -> [Plane; 3] {
        let (w, h) = (a[0].w, a[0].h);
        let hm = (h - 1) as f32;
        [0usize, 1, 2].map(|c| {
            Plane::from_fn(w, h, |x, y| {
                let shift = 6.0 * (1.0 - 2.0 * y as f32 / hm);
                let (xf, yf) = (x as f32, y as f32);
                (gain[c] * f(xf, yf) * a[c].sample(xf - shift, yf) + offset[c]).min(1.0)
            })
        })
    }

    /// A `w × h` frame's velocity field on the half-size grid: `speed` px per readout to the
    /// right everywhere ([`moved_view`] renders 6).
    fn rightward(w: usize, h: usize, speed: f32) -> Flow {
        Flow {
            u: Plane::filled(w / 2, h / 2, speed),
            v: Plane::filled(w / 2, h / 2, 0.0),
        }
    }

    /// A radial falloff `F = exp(−k·r²)` over a `w × h` frame (`r²` = 2 at the corners).
    fn radial(w: usize, h: usize, k: f32) -> impl Fn(f32, f32) -> f32 + Sync + Copy {
        move |x, y| {
            let (xn, yn) = (
                2.0 * x / (w - 1) as f32 - 1.0,
                2.0 * y / (h - 1) as f32 - 1.0,
            );
            (-k * (xn * xn + yn * yn)).exp()
        }
    }

    /// A b2t view that is t2b's scene moved by the velocity field, times a per-channel gain:
    /// the gain is recovered to 0.2 %, and 1 without one.
    #[test]
    fn recovers_a_per_channel_gain_through_motion() {
        let (w, h) = (96, 64);
        let v = rightward(w, h, 6.0);
        let a = tex(w, h);
        for gain in [[1.0, 1.0, 1.0], [1.06, 0.97, 1.02]] {
            let b = moved_view(&a, gain, [0.0; 3], |_, _| 1.0);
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

    /// A b2t view with a radial falloff (vignetting: 75 % at the corners), a per-channel gain
    /// and an offset on top of t2b's scene moved by the velocity field: the joint fit recovers
    /// the falloff to 1 % across the frame, and the view matched by it is t2b's photometry;
    /// without a falloff none is reported and the plain gains stay.
    #[test]
    fn recovers_a_vignetting_difference_with_gain_and_offset() {
        let (w, h) = (128, 96);
        let v = rightward(w, h, 6.0);
        let a = tex(w, h);
        let vig = radial(w, h, 0.144);
        let (gain, offset) = ([1.04f32, 0.97, 1.01], [0.01f32, -0.01, 0.0]);
        let view = |falloff: bool| {
            moved_view(
                &a,
                gain,
                offset,
                |x, y| if falloff { vig(x, y) } else { 1.0 },
            )
        };
        let ph = view_photometry(&a, &view(true), (&v, 0.0), true);
        let f = ph.falloff.expect("a falloff");
        // The fit's gains absorb F's level: compare the product, relative to the centre.
        let c = f.at(63.5, 47.5) * ph.gain[1];
        for (x, y) in [
            (0.0, 0.0),
            (127.0, 0.0),
            (0.0, 95.0),
            (64.0, 10.0),
            (100.0, 60.0),
        ] {
            let want = vig(x, y) / vig(63.5, 47.5);
            let got = f.at(x, y) * ph.gain[1] / c;
            assert!((got - want).abs() < 0.01, "({x}, {y}): {got} vs {want}");
        }
        for (got, want) in ph.offset.iter().zip(offset) {
            assert!((got - want).abs() < 0.01, "{:?}", ph.offset);
        }
        // Its strength is the corners' |log F| (0.144 · 2), and dividing the fit out of the
        // view gives t2b's photometry back.
        assert!((f.strength() - 0.288).abs() < 0.03, "{}", f.strength());
        let matched = matched_planes(&view(true), &ph);
        let plain = moved_view(&a, [1.0; 3], [0.0; 3], |_, _| 1.0);
        for (m, p) in matched.iter().zip(&plain) {
            let worst = m
                .data
                .iter()
                .zip(&p.data)
                .map(|(m, p)| (m - p).abs())
                .fold(0.0, f32::max);
            assert!(worst < 0.01, "matched view off by {worst}");
        }
        // No falloff: the plain per-channel gains, as without the fit.
        let flat = view(false);
        let ph = view_photometry(&a, &flat, (&v, 0.0), true);
        assert_eq!(ph.falloff, None);
        assert_eq!(ph.gain, view_gain(&a, &flat, &v));
        assert_eq!(
            view_photometry(&a, &view(true), (&v, 0.0), false).falloff,
            None
        );
    }

    /// The regional pre-test skips the fit on views that differ by gains and offsets alone
    /// and keeps it for a falloff just above [`Falloff::MIN_EFFECT`] at the corners, which is
    /// then fitted.
    #[test]
    fn the_fit_is_skipped_only_without_a_regional_ratio() {
        let (w, h) = (128, 96);
        let v = rightward(w, h, 6.0);
        let a = tex(w, h);
        let (gain, offset) = ([1.04f32, 0.97, 1.01], [0.01f32, -0.01, 0.0]);
        let spread_of = |b: &[Plane; 3]| {
            let pairs = correspondences(&a, b, &v, 0.0);
            Falloff::regional_spread(&pairs, gain_of(&pairs), (w, h))
        };
        let flat = spread_of(&moved_view(&a, gain, offset, |_, _| 1.0));
        assert!(
            flat < 0.5 * Falloff::MIN_SPREAD,
            "matched views spread {flat}"
        );
        // log F = −0.045·r²: 0.09 at the corners (r² = 2).
        let b = moved_view(&a, gain, offset, radial(w, h, 0.045));
        let spread = spread_of(&b);
        assert!(spread > Falloff::MIN_SPREAD, "falloff spread {spread}");
        assert!(view_photometry(&a, &b, (&v, 0.0), true).falloff.is_some());
    }

    /// Black or saturated views give no estimate: gain 1.
    #[test]
    fn clipped_views_keep_gain_one() {
        let (w, h) = (40, 30);
        let v = rightward(w, h, 0.0);
        let black = [0, 1, 2].map(|_| Plane::filled(w, h, 0.0));
        let white = [0, 1, 2].map(|_| Plane::filled(w, h, 1.0));
        assert_eq!(view_gain(&black, &white, &v), [1.0; 3]);
        assert_eq!(view_gain(&white, &white, &v), [1.0; 3]);
    }
}
