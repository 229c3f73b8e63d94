//! Optical flow: the differentiable estimators of the BDWarping losses (SELFDRSC.md §5.1) and
//! the fast flow of the inference path.
//!
//! [`FlowEstimator`] is the interface the trainer uses; [`pwc::Pwc`] is the frozen PWC-Net of the
//! original (weights converted from `network-default.pytorch`); [`classical::Classical`] is a
//! weights-free coarse-to-fine Horn–Schunck in tensor ops (the default: nothing to download).
//! [`dis::dis_flow`] is Dense Inverse Search in plain Rust on [`plane::Plane`]s (not
//! differentiable, many times faster and sharper at motion boundaries): the geometric
//! corrector's flow. [`eval`] scores them against exact flows (`drsc flow-eval`).

pub mod classical;
pub mod correlation;
pub mod dis;
pub mod eval;
pub mod par;
pub mod plane;
pub mod pwc;

use crate::{Error, Result};
use std::str::FromStr;
use tch::Tensor;

/// Estimates backward flows between images: `first(x) ≈ second(x + F(x))`.
///
/// Implementations are differentiable with respect to both images (the original lets the
/// gradients of the losses flow through the frozen PWC-Net into the predicted GS frames).
pub trait FlowEstimator: std::fmt::Debug {
    /// Short name for logs and reports.
    fn name(&self) -> &str;

    /// * `first`, `second`: `[N, 3, H, W]` BGR in [0, 1], any size
    /// * returns `[N, 2, H, W]` (dx, dy) in pixels
    fn flow(&self, first: &Tensor, second: &Tensor) -> Tensor;

    /// Flows for several ordered pairs of the same frames in one batched call: `pairs[i] = (a, b)`
    /// gives `flow(frames[a], frames[b])`. Implementations may share per-image work
    /// (PWC-Net extracts each frame's features once).
    fn pairwise(&self, frames: &[&Tensor], pairs: &[(usize, usize)]) -> Vec<Tensor> {
        if pairs.is_empty() {
            return vec![];
        }
        let a: Vec<&Tensor> = pairs.iter().map(|p| frames[p.0]).collect();
        let b: Vec<&Tensor> = pairs.iter().map(|p| frames[p.1]).collect();
        let n = frames[0].size()[0];
        self.flow(&Tensor::cat(&a, 0), &Tensor::cat(&b, 0))
            .split(n, 0)
    }
}

/// Which estimator to use.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum FlowKind {
    /// PWC-Net with converted weights (the original's choice; needs a weights file).
    Pwc,
    /// Weights-free coarse-to-fine Horn–Schunck ([`classical::Classical`]).
    Classical,
}

impl FlowKind {
    /// The estimator used when a config names none (see README: chosen by EPE and speed).
    pub fn default_estimator() -> Self {
        Self::Classical
    }
}

impl FromStr for FlowKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "pwc" => Ok(Self::Pwc),
            "classical" => Ok(Self::Classical),
            _ => Err(Error::InvalidArgument(format!(
                "unknown flow estimator {s:?} (expected pwc or classical)"
            ))),
        }
    }
}

/// Average end-point error between two `[N, 2, H, W]` flows, optionally ignoring a border.
pub fn epe(pred: &Tensor, truth: &Tensor, border: i64) -> f64 {
    let s = pred.size();
    let (h, w) = (s[2], s[3]);
    let b = border.min((h - 1) / 2).min((w - 1) / 2).max(0);
    let crop = |t: &Tensor| t.narrow(2, b, h - 2 * b).narrow(3, b, w - 2 * b);
    let d = (crop(pred) - crop(truth))
        .square()
        .sum_dim_intlist(1, false, tch::Kind::Float)
        .sqrt();
    f64::try_from(d.mean(tch::Kind::Double)).unwrap_or(f64::NAN)
}
