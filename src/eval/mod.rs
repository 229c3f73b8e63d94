//! Evaluation with the official protocol (SELFDRSC.md §9): 9 GS frames per RS pair from the
//! N = 9 schedule, compared with the GT at times k/8, next to naive baselines.

pub mod metrics;
pub mod report;

use tch::Tensor;

/// PSNR/SSIM of 9 predicted frames against 9 GT frames (both `[9, 3, H, W]`), averaged over the
/// frames.
pub fn score_frames(pred: &Tensor, gt: &Tensor, border: i64) -> (f64, f64) {
    let n = pred.size()[0];
    let (mut p, mut s) = (0.0, 0.0);
    for k in 0..n {
        p += metrics::psnr(&pred.get(k), &gt.get(k), border);
        s += metrics::ssim(&pred.get(k), &gt.get(k), border);
    }
    (p / n as f64, s / n as f64)
}
