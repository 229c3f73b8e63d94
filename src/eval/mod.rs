//! Evaluation with the official protocol (SELFDRSC.md §9): 9 GS frames per RS pair from the
//! N = 9 schedule, compared with the GT at times k/8, next to naive baselines.

pub mod metrics;
pub mod report;

use tch::Tensor;

/// PSNR/SSIM of predicted frames against GT frames (both `[N, 3, H, W]`), averaged over the
/// frames ([`metrics::psnr_ssim_frames`]).
pub fn score_frames(pred: &Tensor, gt: &Tensor, border: i64) -> (f64, f64) {
    let s = mean_scores(metrics::psnr_ssim_frames(pred, gt, border), f64::INFINITY);
    (s.psnr, s.ssim)
}

/// The scores of one prediction's frames, averaged over the frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMeans {
    pub psnr: f64,
    pub ssim: f64,
    /// Frames identical to their GT (scored [`metrics::psnr_ceiling`]).
    pub exact: usize,
}

/// [`score_frames`] against a [`metrics::Reference`] prepared once for several predictions.
pub fn score_against(pred: &Tensor, gt: &metrics::Reference) -> FrameMeans {
    mean_scores(gt.score(pred), gt.ceiling())
}

/// [`score_against`] of one still image `[3, H, W]` shown at every reference time.
pub fn score_still(img: &Tensor, gt: &metrics::Reference) -> FrameMeans {
    mean_scores(gt.score_still(img), gt.ceiling())
}

fn mean_scores((p, s): (Vec<f64>, Vec<f64>), ceiling: f64) -> FrameMeans {
    let n = p.len().max(1) as f64;
    FrameMeans {
        psnr: p.iter().sum::<f64>() / n,
        ssim: s.iter().sum::<f64>() / n,
        exact: p.iter().filter(|&&v| v >= ceiling).count(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// A prediction equal to its GT (a still, flat scene reproduced exactly) keeps every mean
    /// finite, so it survives JSON, and is counted; one off frame is not counted.
    #[test]
    fn frames_identical_to_the_gt_score_the_ceiling_and_are_counted() {
        tch::manual_seed(5);
        let gt = Tensor::rand([3, 3, 30, 30], (Kind::Float, Device::Cpu));
        let reference = metrics::Reference::new(&gt, 2);
        let pred = gt.copy();
        let _ = pred.get(1).fill_(0.5);
        let f = score_against(&pred, &reference);
        assert_eq!(f.exact, 2);
        assert!(f.psnr.is_finite() && f.psnr < reference.ceiling());
        let same = score_against(&gt, &reference);
        assert_eq!(same.exact, 3);
        assert!((same.psnr - metrics::psnr_ceiling(3 * 26 * 26)).abs() < 1e-9);
        let json = serde_json::json!({ "psnr": same.psnr });
        assert!(json["psnr"].is_f64(), "{json}");
        let (p, _) = score_frames(&gt, &gt, 2);
        assert_eq!(p, same.psnr);
    }
}
