//! Evaluation with the official protocol (SELFDRSC.md §9): 9 GS frames per RS pair from the
//! N = 9 schedule, compared with the GT at times k/8, next to naive baselines.

pub mod metrics;
pub mod report;

use crate::geometric::GeometricCorrector;
use crate::geometry::{self, PadMode, SIZE_MULTIPLE};
use crate::infer::{assemble, Schedule};
use crate::net::Drsc;
use tch::{Kind, Tensor};

/// Runs `net` on one pair `x` `[2, 3, H, W]` (BGR) with `schedule` and returns the frames
/// `[N, 3, H, W]` in **BGR**, without gradient. `max_batch` calls share one forward pass.
pub fn correct_bgr(
    net: &Drsc,
    x: &Tensor,
    schedule: &Schedule,
    pad: PadMode,
    max_batch: usize,
) -> Tensor {
    tch::no_grad(|| {
        let s = x.size();
        let (h, w) = (s[2] as usize, s[3] as usize);
        let dev = x.device();
        let (ph, pw) = (
            geometry::padded_size(h as i64, SIZE_MULTIPLE),
            geometry::padded_size(w as i64, SIZE_MULTIPLE),
        );
        let xp = geometry::pad_hw(&x.to_kind(Kind::Float), ph, pw, pad).unsqueeze(0);
        let last = h as f64 - 1.0;
        let encs: Vec<Tensor> = schedule
            .calls
            .iter()
            .map(|c| {
                let e = geometry::encoding_tensor(h, w, [0.0, c.mid.ref_row(h), last], dev);
                geometry::pad_hw(&e, ph, pw, pad)
            })
            .collect();
        let enc = Tensor::stack(&encs, 0);
        let k = encs.len() as i64;
        let mut outs = Vec::new();
        let mut start = 0;
        while start < k {
            let b = (max_batch.max(1) as i64).min(k - start);
            let xs = xp.expand([b, 2, 3, ph, pw], false);
            outs.push(
                net.forward(&xs, &enc.narrow(0, start, b))
                    .gs
                    .to_kind(Kind::Float),
            );
            start += b;
        }
        // `assemble` returns RGB; flip back to BGR.
        assemble(&Tensor::cat(&outs, 0), schedule, (h, w)).flip([1])
    })
}

/// The geometric corrector on one pair `x` `[2, 3, H, W]` (BGR) at the schedule's times →
/// `[N, 3, H, W]` **BGR** (the corrector itself works in RGB).
pub fn geometric_bgr(g: &GeometricCorrector, x: &Tensor, schedule: &Schedule) -> Tensor {
    let rgb = x.to_kind(Kind::Float).flip([1]);
    g.frames(&rgb.narrow(0, 0, 1), &rgb.narrow(0, 1, 1), &schedule.times)
        .flip([1])
}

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
