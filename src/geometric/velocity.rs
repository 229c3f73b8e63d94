//! Per-view velocity from the two flows of a pair (reduced resolution): the dual reversed
//! geometry turns flow into velocity where the readout-time gap is large enough, weighted by
//! photometric and forward–backward consistency, then filled and smoothed.

use super::fill::normalized_fill;
use super::GeometricParams;
use crate::flow::dis::Flow;
use crate::flow::plane::Plane;
use rayon::prelude::*;

/// The velocity field of one view (pixels of this grid per readout) from its flow `flow` to the
/// other view and the other view's flow `back`. `src`, `dst`: this and the other view's luma.
///
/// t2b row `y` is exposed at `a = y/(H−1)`, so `f = v·(1 − 2a − f_y/(H−1))`; for b2t (time
/// `b = 1 − y/(H−1)`) the factor is `1 − 2b + g_y/(H−1)`.
pub fn velocity(
    src: &Plane,
    dst: &Plane,
    flow: &Flow,
    back: &Flow,
    b2t: bool,
    p: &GeometricParams,
) -> Flow {
    let (w, h) = (src.w, src.h);
    let hm = (h as f32 - 1.0).max(1.0);
    let min_factor = p.min_factor as f32;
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
                    1.0 - 2.0 * a + fy / hm
                } else {
                    1.0 - 2.0 * a - fy / hm
                };
                if factor.abs() < min_factor {
                    continue;
                }
                let (qx, qy) = (x as f32 + fx, y as f32 + fy);
                let photo = (src.at(x, y) - dst.sample(qx, qy)).abs();
                let (bx, by) = back.u.sample2(&back.v, qx, qy);
                let fb = (fx + bx) * (fx + bx) + (fy + by) * (fy + by);
                let e = (photo / 0.05) * (photo / 0.05) + fb;
                // e^{−30} ≈ 1e-13: no evidence (and libm's slow underflow path avoided).
                if e > 30.0 {
                    continue;
                }
                let reliab = (-e).exp();
                cr[x] = factor * factor * reliab;
                ur[x] = factor * reliab * fx;
                vr[x] = factor * reliab * fy;
            }
        });
    let c = Plane { w, h, data: c };
    let cu = Plane { w, h, data: cu };
    let cv = Plane { w, h, data: cv };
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
