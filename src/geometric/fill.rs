//! Filling and smoothing a sparse, confidence-weighted field by normalized convolution over a
//! pyramid ("push-pull"): confident values spread into regions where the estimate is missing.

use crate::flow::plane::Plane;
use rayon::prelude::*;

/// `c · v` per channel.
fn weighted(value: &[Plane], conf: &Plane) -> Vec<Plane> {
    value.iter().map(|v| v.zip(conf, |a, c| a * c)).collect()
}

/// Normalized convolution of `value` (channels of one size) with confidence `conf` (≥ 0):
/// `G_σ*(c·v) / G_σ*c` at full resolution, with holes (where `G_σ*c` is below `min_conf`) filled
/// from ever coarser levels (each a 2×2 average and a σ = 1 blur of the one below).
pub fn normalized_fill(value: &[Plane], conf: &Plane, sigma: f32, min_conf: f32) -> Vec<Plane> {
    let mut num: Vec<Vec<Plane>> = vec![weighted(value, conf)
        .par_iter()
        .map(|p| p.blur(sigma))
        .collect()];
    let mut den = vec![conf.blur(sigma)];
    // Push: average numerator and denominator down the pyramid.
    loop {
        let d = &den[den.len() - 1];
        if d.w.min(d.h) <= 2 {
            break;
        }
        let n: Vec<Plane> = num[num.len() - 1]
            .par_iter()
            .map(|p| p.down2().blur(1.0))
            .collect();
        let d = d.down2().blur(1.0);
        num.push(n);
        den.push(d);
    }
    // Pull: from the coarsest level up, blend each level with the one above by its confidence.
    let last = num.len() - 1;
    let mut est: Vec<Plane> = num[last]
        .iter()
        .map(|n| n.zip(&den[last], |a, d| a / (d + 1e-12)))
        .collect();
    for l in (0..last).rev() {
        let d = &den[l];
        est = num[l]
            .par_iter()
            .zip(est.par_iter())
            .map(|(n, e)| {
                let up = e.resize(d.w, d.h);
                Plane::from_fn(d.w, d.h, |x, y| {
                    let k = y * d.w + x;
                    let dk = d.data[k];
                    let wgt = (dk / min_conf).clamp(0.0, 1.0);
                    wgt * n.data[k] / (dk + 1e-12) + (1.0 - wgt) * up.data[k]
                })
            })
            .collect();
    }
    est
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Known values on the left half only: the right half is filled with them, the left keeps
    /// them.
    #[test]
    fn fills_holes_from_confident_regions() {
        let (w, h) = (40, 24);
        let v = Plane::from_fn(w, h, |x, _| if x < w / 2 { 3.0 } else { -50.0 });
        let c = Plane::from_fn(w, h, |x, _| if x < w / 2 { 1.0 } else { 0.0 });
        let out = normalized_fill(&[v], &c, 1.5, 0.05);
        for y in 0..h {
            for x in 0..w {
                assert!(
                    (out[0].at(x, y) - 3.0).abs() < 1e-3,
                    "{x},{y}: {}",
                    out[0].at(x, y)
                );
            }
        }
    }
}
