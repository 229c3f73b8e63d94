//! Filling and smoothing a sparse, confidence-weighted field by normalized convolution over a
//! pyramid ("push-pull"): confident values spread into regions where the estimate is missing.

use super::hs_flow::blur;
use tch::Tensor;

fn down2(x: &Tensor) -> Tensor {
    let s = x.size();
    let (h, w) = ((s[2] + 1) / 2, (s[3] + 1) / 2);
    x.pad([0, w * 2 - s[3], 0, h * 2 - s[2]], "replicate", None)
        .avg_pool2d([2, 2], [2, 2], [0, 0], false, true, None::<i64>)
}

/// Normalized convolution of `value` `[B, C, H, W]` with confidence `conf` `[B, 1, H, W]` (≥ 0):
/// `G_σ*(c·v) / G_σ*c` at full resolution, with holes (where `G_σ*c` is below `min_conf`)
/// filled from ever coarser levels.
pub fn normalized_fill(value: &Tensor, conf: &Tensor, sigma: f64, min_conf: f64) -> Tensor {
    let c = value.size()[1];
    let mut num = vec![blur_c(&(value * conf), sigma, c)];
    let mut den = vec![blur(conf, sigma)];
    // Push: average numerator and denominator down the pyramid.
    loop {
        let s = num[num.len() - 1].size();
        if s[2].min(s[3]) <= 2 {
            break;
        }
        let n = blur_c(&down2(&num[num.len() - 1]), 1.0, c);
        let d = blur(&down2(&den[den.len() - 1]), 1.0);
        num.push(n);
        den.push(d);
    }
    // Pull: from the coarsest level up, blend each level with the one above by its confidence.
    let last = num.len() - 1;
    let mut est = &num[last] / (&den[last] + 1e-12);
    for l in (0..last).rev() {
        let s = num[l].size();
        let up = est.upsample_bilinear2d([s[2], s[3]], false, None, None);
        let here = &num[l] / (&den[l] + 1e-12);
        let w = (&den[l] / min_conf).clamp(0.0, 1.0);
        est = &w * here + (-&w + 1.0) * up;
    }
    est
}

fn blur_c(x: &Tensor, sigma: f64, c: i64) -> Tensor {
    let parts: Vec<Tensor> = (0..c).map(|i| blur(&x.narrow(1, i, 1), sigma)).collect();
    Tensor::cat(&parts, 1)
}
