//! Evaluation with the official protocol (SELFDRSC.md §9): 9 GS frames per RS pair from the
//! N = 9 schedule, compared with the GT at times k/8, next to naive baselines.

pub mod metrics;
pub mod report;

use tch::Tensor;

/// PSNR/SSIM of predicted frames against GT frames (both `[N, 3, H, W]`), averaged over the
/// frames ([`metrics::psnr_ssim_frames`]).
pub fn score_frames(pred: &Tensor, gt: &Tensor, border: i64) -> (f64, f64) {
    mean_scores(metrics::psnr_ssim_frames(pred, gt, border))
}

/// [`score_frames`] against a [`metrics::Reference`] prepared once for several predictions.
pub fn score_against(pred: &Tensor, gt: &metrics::Reference) -> (f64, f64) {
    mean_scores(gt.score(pred))
}

/// [`score_against`] of one still image `[3, H, W]` shown at every reference time.
pub fn score_still(img: &Tensor, gt: &metrics::Reference) -> (f64, f64) {
    mean_scores(gt.score_still(img))
}

fn mean_scores((p, s): (Vec<f64>, Vec<f64>)) -> (f64, f64) {
    let n = p.len().max(1) as f64;
    (p.iter().sum::<f64>() / n, s.iter().sum::<f64>() / n)
}
