//! Per-view velocity from the two flows of a pair (reduced resolution): the dual reversed
//! geometry turns flow into velocity where the readout-time gap is large enough, weighted by
//! photometric and forward–backward consistency, then filled and smoothed.
//!
//! The forward–backward check counts only the part of the round-trip error that the image can
//! show ([`Aperture`]): along an edge or a thin bar, a patch can slide without changing what
//! it sees (the aperture problem), so the two flows often disagree along it while both are
//! right across it. A full-vector check threw away every such pixel, and a thin, fast object
//! then took its background's velocity and was rendered twice, once per view, at half
//! contrast. Measured with `drsc eval` (README, "What each corrector is good at", thin
//! structures).
//!
//! Each view's [`Evidence`] is also moved into the other view's pixels along its flow
//! ([`Evidence::transferred`]) and added to the other's own before smoothing: the two flows
//! are estimated separately and often fail on different pixels (DIS may track a thin, fast
//! object from one side only), while a scene point has one velocity in both views
//! ([`super::GeometricParams::cross_view`]).

use super::fill::normalized_fill;
use super::GeometricParams;
use crate::flow::dis::Flow;
use crate::flow::plane::Plane;
use rayon::prelude::*;

/// What a view's flow says about its velocity, per pixel: `c = factor²·reliability` and
/// `c·v = factor·reliability·f` (no division by ~0), before smoothing and filling.
#[derive(Debug, Clone)]
pub struct Evidence {
    pub c: Plane,
    pub cu: Plane,
    pub cv: Plane,
}

/// [`Evidence`] for the view `src` (pixels of this grid per readout) from its own flow `flow`
/// to the other view `dst` and the other view's flow `back`; `src`, `dst` are luma.
/// [`Evidence::field`] turns it into the view's velocity field, alone or after adding the other
/// view's [`Evidence::transferred`].
///
/// t2b row `y` is exposed at `a = y/(H−1)`, so `f = v·(1 − 2a − f_y/(H−1) + δ)`; for b2t (row
/// `y` read at `b = 1 − y/(H−1)` of its own readout, which starts `δ` after t2b's:
/// [`GeometricParams::sync_offset`]) the factor is `1 − 2b + g_y/(H−1) − δ`.
pub fn evidence(
    src: &Plane,
    dst: &Plane,
    flow: &Flow,
    back: &Flow,
    b2t: bool,
    p: &GeometricParams,
) -> Evidence {
    let (w, h) = (src.w, src.h);
    let hm = (h as f32 - 1.0).max(1.0);
    let min_factor = p.min_factor as f32;
    let round_trip = p.round_trip as f32;
    let sync = p.sync();
    let st = (p.aperture > 0.0).then(|| Aperture::new(src, p.aperture as f32));
    // c = factor²·reliability and c·v = factor·reliability·f (no division by ~0).
    let mut c = vec![0.0f32; w * h];
    let mut cu = vec![0.0f32; w * h];
    let mut cv = vec![0.0f32; w * h];
    c.par_chunks_mut(w)
        .zip(cu.par_chunks_mut(w).zip(cv.par_chunks_mut(w)))
        .enumerate()
        .for_each(|(y, (cr, (ur, vr)))| {
            let a = y as f32 / hm;
            let a = if b2t { 1.0 - a } else { a };
            for x in 0..w {
                let (fx, fy) = (flow.u.at(x, y), flow.v.at(x, y));
                let factor = if b2t {
                    1.0 - 2.0 * a + fy / hm - sync
                } else {
                    1.0 - 2.0 * a - fy / hm + sync
                };
                if factor.abs() < min_factor {
                    continue;
                }
                let (qx, qy) = (x as f32 + fx, y as f32 + fy);
                let photo = (src.at(x, y) - dst.sample(qx, qy)).abs();
                let ph = (photo / 0.05) * (photo / 0.05);
                // e^{−30} ≈ 1e-13: no evidence (and libm's slow underflow path avoided).
                if ph > 30.0 {
                    continue;
                }
                let (bx, by) = back.u.sample2(&back.v, qx, qy);
                let (dx, dy) = (fx + bx, fy + by);
                let full = dx * dx + dy * dy;
                let fb = match &st {
                    // Below this the two checks differ by < 0.01 in the exponent.
                    Some(ap) if full > 0.01 => ap.error(x, y, dx, dy),
                    _ => full,
                };
                let e = ph + round_trip * fb;
                if e > 30.0 {
                    continue;
                }
                let reliab = (-e).exp();
                cr[x] = factor * factor * reliab;
                ur[x] = factor * reliab * fx;
                vr[x] = factor * reliab * fy;
            }
        });
    Evidence::from_data((w, h), c, cu, cv)
}

impl Evidence {
    /// Evidence from its three planes' row-major data on a `w × h` grid.
    fn from_data((w, h): (usize, usize), c: Vec<f32>, cu: Vec<f32>, cv: Vec<f32>) -> Self {
        Evidence {
            c: Plane { w, h, data: c },
            cu: Plane { w, h, data: cu },
            cv: Plane { w, h, data: cv },
        }
    }

    /// This evidence moved into the other view's pixels along `flow` (this view's flow to the
    /// other one): a scene point has one velocity, whichever view sees it, so
    /// what this view measured at `x` holds for the other view at `x + flow(x)` (with the
    /// same `|factor|`: the two views' readout-time gaps at a matched pair of rows are
    /// opposite). Bilinear splatting; what lands outside the frame is dropped.
    pub fn transferred(&self, flow: &Flow) -> Evidence {
        let (w, h) = (self.c.w, self.c.h);
        let mut c = vec![0.0f32; w * h];
        let mut cu = vec![0.0f32; w * h];
        let mut cv = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let e = self.c.data[i];
                if e <= 0.0 {
                    continue;
                }
                let qx = x as f32 + flow.u.data[i];
                let qy = y as f32 + flow.v.data[i];
                if !(qx > -1.0 && qy > -1.0 && qx < w as f32 && qy < h as f32) {
                    continue;
                }
                let (x0, y0) = (qx.floor(), qy.floor());
                let (fx, fy) = (qx - x0, qy - y0);
                let (eu, ev) = (self.cu.data[i], self.cv.data[i]);
                for (dx, dy, wt) in [
                    (0, 0, (1.0 - fx) * (1.0 - fy)),
                    (1, 0, fx * (1.0 - fy)),
                    (0, 1, (1.0 - fx) * fy),
                    (1, 1, fx * fy),
                ] {
                    let (xx, yy) = (x0 as isize + dx, y0 as isize + dy);
                    if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                        continue;
                    }
                    let j = yy as usize * w + xx as usize;
                    c[j] += wt * e;
                    cu[j] += wt * eu;
                    cv[j] += wt * ev;
                }
            }
        }
        Evidence::from_data((w, h), c, cu, cv)
    }

    /// The sum of two pieces of evidence on the same pixels (the two views' measurements
    /// count as two).
    pub fn plus(mut self, o: &Evidence) -> Evidence {
        for (a, b) in [
            (&mut self.c, &o.c),
            (&mut self.cu, &o.cu),
            (&mut self.cv, &o.cv),
        ] {
            a.data.iter_mut().zip(&b.data).for_each(|(a, b)| *a += b);
        }
        self
    }

    /// The velocity field: the evidence smoothed, and filled coarsely where it is weak.
    pub fn field(&self, p: &GeometricParams) -> Flow {
        let Evidence { c, cu, cv } = self;
        let (w, h) = (c.w, c.h);
        let diag = ((w * w + h * h) as f32).sqrt();
        // Below ~0.3 px the blur is the identity; the floor keeps the kernel well formed.
        let sigma = (p.smooth as f32 * diag).max(0.3);
        let (num_u, (num_v, den)) = rayon::join(
            || cu.blur(sigma),
            || rayon::join(|| cv.blur(sigma), || c.blur(sigma)),
        );
        let u = num_u.zip(&den, |n, d| n / (d + 1e-6));
        let v = num_v.zip(&den, |n, d| n / (d + 1e-6));
        // Where even the smoothed evidence is weak, fall back to a coarse fill of v.
        let coarse = normalized_fill(&[u.clone(), v.clone()], &den, 8.0 * sigma, 0.05);
        let blend = |fine: &Plane, coarse: &Plane| {
            Plane::from_fn(w, h, |x, y| {
                let k = y * w + x;
                let conf = (den.data[k] / 0.05).clamp(0.0, 1.0);
                conf * fine.data[k] + (1.0 - conf) * coarse.data[k]
            })
        };
        Flow {
            u: blend(&u, &coarse[0]),
            v: blend(&v, &coarse[1]),
        }
    }
}

/// The round-trip error that a view can show: `dᵀ S d` with `S` its normalised structure
/// tensor at the pixel (the gradients' outer products averaged over a Gaussian window,
/// divided by the largest eigenvalue, with a small isotropic floor). That is `|d|²` on texture
/// and in flat regions (where nothing says which way a patch may slide, the full check stays)
/// and only `d`'s component across the edge on an edge. Computed per pixel, only where the
/// round trip misses at all (most pixels pass the full check).
pub struct Aperture {
    gx: Plane,
    gy: Plane,
    /// Gaussian weights of the window, `(2r + 1)²`, row-major.
    kernel: Vec<f32>,
    r: usize,
}

impl Aperture {
    /// Squared gradients of intensities in [0, 1]: 1e-5 is a slope of about 0.8 levels of
    /// 255 per pixel, below which a region counts as flat.
    const FLOOR: f32 = 1e-5;

    /// The gradients of `img` (central differences) and a window of σ `sigma` pixels.
    pub fn new(img: &Plane, sigma: f32) -> Self {
        let (w, h) = (img.w, img.h);
        let grad = |x: usize, y: usize, vertical: bool| {
            if vertical {
                (img.at(x, (y + 1).min(h - 1)) - img.at(x, y.saturating_sub(1))) * 0.5
            } else {
                (img.at((x + 1).min(w - 1), y) - img.at(x.saturating_sub(1), y)) * 0.5
            }
        };
        let (gx, gy) = rayon::join(
            || Plane::from_fn(w, h, |x, y| grad(x, y, false)),
            || Plane::from_fn(w, h, |x, y| grad(x, y, true)),
        );
        let r = (2.0 * sigma).ceil().max(1.0) as usize;
        let g = |i: usize| (-((i as f32 - r as f32).powi(2)) / (2.0 * sigma * sigma)).exp();
        let kernel = (0..(2 * r + 1).pow(2))
            .map(|k| g(k % (2 * r + 1)) * g(k / (2 * r + 1)))
            .collect();
        Self { gx, gy, kernel, r }
    }

    /// `dᵀ S d` at pixel `(x, y)` for the round-trip error `d = (dx, dy)`.
    pub fn error(&self, x: usize, y: usize, dx: f32, dy: f32) -> f32 {
        let (w, h, r) = (self.gx.w, self.gx.h, self.r as isize);
        let n = 2 * self.r + 1;
        let (mut jxx, mut jxy, mut jyy, mut sw) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
        for j in -r..=r {
            let yy = y as isize + j;
            if yy < 0 || yy >= h as isize {
                continue;
            }
            let (rx, ry) = (self.gx.row(yy as usize), self.gy.row(yy as usize));
            let krow = &self.kernel[(j + r) as usize * n..][..n];
            for i in -r..=r {
                let xx = x as isize + i;
                if xx < 0 || xx >= w as isize {
                    continue;
                }
                let (a, b, k) = (rx[xx as usize], ry[xx as usize], krow[(i + r) as usize]);
                jxx += k * a * a;
                jxy += k * a * b;
                jyy += k * b * b;
                sw += k;
            }
        }
        let (jxx, jxy, jyy) = (jxx / sw, jxy / sw, jyy / sw);
        let lmax = 0.5 * (jxx + jyy) + (0.25 * (jxx - jyy) * (jxx - jyy) + jxy * jxy).sqrt();
        let f = Self::FLOOR;
        (jxx * dx * dx + 2.0 * jxy * dx * dy + jyy * dy * dy + f * (dx * dx + dy * dy)) / (lmax + f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One view's evidence of `v` (x component; `c = 1`) on the pixels where `vel` is `Some`.
    fn evidence_of(w: usize, h: usize, vel: impl Fn(usize) -> Option<f32> + Sync) -> Evidence {
        let c = Plane::from_fn(w, h, |x, _| if vel(x).is_some() { 1.0 } else { 0.0 });
        Evidence {
            cu: Plane::from_fn(w, h, |x, _| vel(x).unwrap_or(0.0)),
            cv: Plane::filled(w, h, 0.0),
            c,
        }
    }

    /// A bar at columns 10..14 of view A moves at −5 px per readout over a still background and
    /// appears 3 px further right in view B, whose own flow failed on it (no evidence there):
    /// alone, B's field gives the bar the background's velocity; with A's evidence moved along
    /// A's flow it gives the bar's.
    #[test]
    fn the_other_views_evidence_fills_where_this_views_flow_failed() {
        let (w, h) = (32usize, 32usize);
        let bar_a = |x: usize| (10..14).contains(&x);
        let bar_b = |x: usize| (13..17).contains(&x);
        // A's background at columns 14..17 is hidden by the bar in B: no evidence either.
        let a = evidence_of(w, h, |x| match x {
            _ if bar_a(x) => Some(-5.0),
            14..=16 => None,
            _ => Some(0.0),
        });
        let b = evidence_of(w, h, |x| (!bar_b(x)).then_some(0.0));
        let flow = Flow {
            u: Plane::from_fn(w, h, |x, _| if bar_a(x) { 3.0 } else { 0.0 }),
            v: Plane::filled(w, h, 0.0),
        };
        let moved = a.transferred(&flow);
        // Nothing lands outside the frame here: the splat keeps the evidence's total.
        let total = |p: &Plane| p.data.iter().sum::<f32>();
        assert!((total(&moved.c) - total(&a.c)).abs() < 1e-3);
        assert!((total(&moved.cu) - total(&a.cu)).abs() < 1e-3);
        let p = GeometricParams::default();
        let alone = b.field(&p);
        let both = b.plus(&moved).field(&p);
        for x in 13..17 {
            assert!(
                alone.u.at(x, 16).abs() < 0.5,
                "B alone at {x}: {}",
                alone.u.at(x, 16)
            );
            assert!(
                (both.u.at(x, 16) + 5.0).abs() < 0.5,
                "B with A's evidence at {x}: {}",
                both.u.at(x, 16)
            );
        }
        // The background keeps its velocity.
        assert!(both.u.at(4, 16).abs() < 1e-3 && both.u.at(24, 16).abs() < 1e-3);
    }

    /// A 64² view with a dark vertical bar at columns 30..36 on a flat background.
    fn bar() -> Plane {
        Plane::from_fn(64, 64, |x, _| if (30..36).contains(&x) { 0.1 } else { 0.8 })
    }

    #[test]
    fn aperture_error_is_full_on_flat_and_across_an_edge_only_on_it() {
        let ap = Aperture::new(&bar(), 1.5);
        // Flat, far from the bar: the full check, whichever way.
        for (dx, dy) in [(3.0, 0.0), (0.0, 3.0), (2.0, -2.0)] {
            let e = ap.error(5, 32, dx, dy);
            assert!((e - (dx * dx + dy * dy)).abs() < 1e-3, "flat: {e}");
        }
        // On the bar's edge: across (x) counts fully, along (y) almost not.
        assert!(ap.error(30, 32, 3.0, 0.0) > 0.99 * 9.0);
        assert!(ap.error(30, 32, 0.0, 3.0) < 0.01 * 9.0);
        // Near the image border the window is cut, not read outside.
        assert!(ap.error(0, 63, 1.0, 1.0).is_finite());
    }

    /// Flows that agree across the bar but slide along it (what DIS gives on a thin bar) are
    /// evidence with the aperture-aware check and none with the full one; on a textured view
    /// the same along-the-bar disagreement is still rejected.
    #[test]
    fn round_trip_error_along_an_edge_is_not_counted() {
        let (w, h) = (64usize, 64usize);
        let src = bar();
        // The other view shows the scene 6 px to the right and 9 px down (for the bar alone
        // the same as 6 px to the right); background: no motion.
        let shifted =
            |p: &Plane| Plane::from_fn(w, h, |x, y| p.at(x.saturating_sub(6), y.saturating_sub(9)));
        let dst = shifted(&src);
        // `v` on the bar's columns (in the other view: 6 px to the right), 0 elsewhere.
        let on_bar = |x: usize| (29..37).contains(&x);
        let field = |dx: usize, v: f32| {
            Plane::from_fn(
                w,
                h,
                |x, _| if on_bar(x.saturating_sub(dx)) { v } else { 0.0 },
            )
        };
        // Forward flow: +6 across the bar and 9 px down along it (photometrically right);
        // backward: −6 and 9 px down again, so the round trip misses by 18 px along the bar.
        let flow = Flow {
            u: field(0, 6.0),
            v: field(0, 9.0),
        };
        let back = Flow {
            u: field(6, -6.0),
            v: field(6, 9.0),
        };
        // The check at full weight (the default, 0.5, passes part of the textured bar's
        // evidence below).
        let run_with = |aperture: f64, src: &Plane, dst: &Plane, back: &Flow| {
            let p = GeometricParams {
                aperture,
                round_trip: 1.0,
                ..GeometricParams::default()
            };
            evidence(src, dst, &flow, back, false, &p).field(&p)
        };
        let run = |aperture: f64, src: &Plane, dst: &Plane| run_with(aperture, src, dst, &back);
        // Row 60 (a ≈ 0.95): f = v·(1 − 2a − f_y/(H−1)) ≈ −1.05·v, so v ≈ −5.7 on the bar.
        let (x, y) = (33, 60);
        let with = run(1.5, &src, &dst);
        let without = run(0.0, &src, &dst);
        assert!(
            with.u.at(x, y) < -4.0,
            "aperture-aware: u {}",
            with.u.at(x, y)
        );
        assert!(
            without.u.at(x, y).abs() < 1.0,
            "full check: u {}",
            without.u.at(x, y)
        );
        // Texture on the bar: the round trip's miss is visible, so the evidence is rejected
        // again (the forward flow still fits photometrically).
        let ts = Plane::from_fn(w, h, |x, y| {
            src.at(x, y) + 0.1 * ((x as f32 * 1.3).sin() * (y as f32 * 1.7).cos())
        });
        let td = shifted(&ts);
        let textured = run(1.5, &ts, &td);
        assert!(
            textured.u.at(x, y).abs() < 1.0,
            "texture: u {}",
            textured.u.at(x, y)
        );
        // … and accepted where the backward flow returns (−6, −9): the rejection above is
        // the round trip's, not the photometry's.
        let consistent = Flow {
            u: back.u.clone(),
            v: back.v.map(|v| -v),
        };
        let textured = run_with(1.5, &ts, &td, &consistent);
        assert!(
            textured.u.at(x, y) < -4.0,
            "texture, consistent flows: u {}",
            textured.u.at(x, y)
        );
    }
}
