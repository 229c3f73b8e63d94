//! Flow evaluation against exact flows (`drsc synth` writes them to `FL/`): end-point error, EPE
//! on moving pixels and time per call, for choosing estimators and their parameters
//! (`drsc flow-eval`).

use super::dis::{dis_flow, DisParams};
use super::plane::{planes_from_tensor, planes_to_tensor, Plane};
use super::{epe, FlowEstimator};
use crate::data::readers;
use crate::data::synth::{read_flo, FLOW_PAIRS};
use crate::{Error, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// Pixels whose true motion exceeds this many pixels count as moving.
pub const MOVING_PX: f64 = 2.0;

/// One evaluation case: two GS frames and the exact backward flow between them.
#[derive(Debug)]
pub struct Case {
    /// `[1, 3, H, W]` BGR in [0, 1].
    pub first: Tensor,
    /// `[1, 3, H, W]` BGR in [0, 1].
    pub second: Tensor,
    /// `[1, 2, H, W]` in pixels: `first(x) ≈ second(x + truth(x))`.
    pub truth: Tensor,
}

impl Case {
    /// The case resized to `w × h` (bilinear; the flow's vectors scaled with the image).
    pub fn resized(&self, w: i64, h: i64) -> Case {
        let s = self.truth.size();
        let up = |x: &Tensor| x.upsample_bilinear2d([h, w], false, None, None);
        let t = up(&self.truth);
        let truth = Tensor::cat(
            &[
                t.narrow(1, 0, 1) * (w as f64 / s[3] as f64),
                t.narrow(1, 1, 1) * (h as f64 / s[2] as f64),
            ],
            1,
        );
        Case {
            first: up(&self.first),
            second: up(&self.second),
            truth,
        }
    }
}

/// Reads the cases of a `drsc synth` output (its `test` split) or of one split/sequence.
///
/// # Errors
/// When the folder has no readable samples or no `FL/*.flo` files.
pub fn load_cases(data: &Path, limit: usize, dev: Device) -> Result<(PathBuf, Vec<Case>)> {
    let set = match readers::open_split(data, "test") {
        Some(d) => d?,
        None => readers::open(data)?,
    };
    let mut cases = Vec::new();
    'outer: for s in &set.samples {
        let Some(gs_dir) = s.gs.first().and_then(|p| p.parent()) else {
            continue;
        };
        let fl = gs_dir.with_file_name("FL");
        for (x, y) in FLOW_PAIRS {
            let f = fl.join(format!("{:08}_flow_{x}_{y}.flo", s.index));
            if !f.exists() {
                continue;
            }
            let (Some(gx), Some(gy)) = (s.gs.get(x), s.gs.get(y)) else {
                continue;
            };
            cases.push(Case {
                first: readers::read_bgr(gx)?.unsqueeze(0).to_device(dev),
                second: readers::read_bgr(gy)?.unsqueeze(0).to_device(dev),
                truth: read_flo(&f)?.unsqueeze(0).to_device(dev),
            });
            if limit > 0 && cases.len() >= limit {
                break 'outer;
            }
        }
    }
    if cases.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no FL/*.flo files (render the data with `drsc synth` without --no-flows)",
            set.root.display()
        )));
    }
    Ok((set.root, cases))
}

/// A flow estimator under evaluation.
#[derive(Debug)]
pub enum Estimator {
    /// A differentiable tensor estimator (classical Horn–Schunck, PWC-Net).
    Tensor(Box<dyn FlowEstimator>),
    /// Dense Inverse Search on planes (the inference path's flow).
    Dis(DisParams),
}

/// BGR `[1, 3, H, W]` → the luma plane the geometric corrector feeds the flow.
fn luma_bgr(x: &Tensor) -> Result<Plane> {
    let p = planes_from_tensor(x)?;
    if p.len() != 3 {
        return Err(Error::InvalidArgument("expected a 3-channel image".into()));
    }
    Ok(super::plane::luma(&p[2], &p[1], &p[0]))
}

impl Estimator {
    /// Backward flow `[1, 2, H, W]` between two `[1, 3, H, W]` BGR frames.
    pub fn flow(&self, first: &Tensor, second: &Tensor) -> Result<Tensor> {
        match self {
            Estimator::Tensor(e) => Ok(tch::no_grad(|| e.flow(first, second))),
            Estimator::Dis(p) => {
                let (a, b) = (luma_bgr(first)?, luma_bgr(second)?);
                let f = super::par::install(|| dis_flow(&a, &b, p));
                Ok(planes_to_tensor(&[&f.u, &f.v], first.device()))
            }
        }
    }
}

/// One estimator's scores over a set of cases.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub estimator: String,
    /// Mean end-point error (px) over the cases (border excluded).
    pub epe: f64,
    /// Mean over the cases that have moving pixels of their EPE on those pixels; `None` when no
    /// case has any.
    pub epe_moving: Option<f64>,
    /// Cases that have moving pixels.
    pub moving_cases: usize,
    pub ms_per_call: f64,
    pub flows: usize,
    pub width: i64,
    pub height: i64,
}

/// EPE restricted to pixels whose true motion exceeds [`MOVING_PX`] (border excluded); `None`
/// when there are none.
pub fn epe_moving(pred: &Tensor, truth: &Tensor, border: i64) -> Option<f64> {
    let s = pred.size();
    let (h, w) = (s[2], s[3]);
    let b = border.min((h - 1) / 2).min((w - 1) / 2).max(0);
    let crop = |t: &Tensor| t.narrow(2, b, h - 2 * b).narrow(3, b, w - 2 * b);
    let norm = |t: &Tensor| t.square().sum_dim_intlist(1, false, Kind::Float).sqrt();
    let moving = norm(&crop(truth)).gt(MOVING_PX).to_kind(Kind::Float);
    let n = f64::try_from(moving.sum(Kind::Double)).unwrap_or(0.0);
    if n < 1.0 {
        return None;
    }
    let err = norm(&(crop(pred) - crop(truth)));
    f64::try_from((err * moving).sum(Kind::Double))
        .ok()
        .map(|e| e / n)
}

/// Scores `est` on `cases` (one warm-up call first, not timed).
///
/// # Errors
/// When the estimator fails on a case.
pub fn evaluate(name: &str, est: &Estimator, cases: &[Case], border: i64) -> Result<Row> {
    let first = cases
        .first()
        .ok_or_else(|| Error::InvalidArgument("no flow cases to evaluate".into()))?;
    let _warm = est.flow(&first.first, &first.second)?;
    let (mut e, mut em, mut nm, mut ms) = (0.0, 0.0, 0usize, 0.0);
    for c in cases {
        let t0 = Instant::now();
        let pred = est.flow(&c.first, &c.second)?;
        if let Device::Cuda(i) = pred.device() {
            tch::Cuda::synchronize(i as i64);
        }
        ms += t0.elapsed().as_secs_f64() * 1e3;
        e += epe(&pred, &c.truth, border);
        if let Some(m) = epe_moving(&pred, &c.truth, border) {
            em += m;
            nm += 1;
        }
    }
    let n = cases.len() as f64;
    let s = first.truth.size();
    Ok(Row {
        estimator: name.to_string(),
        epe: e / n,
        epe_moving: (nm > 0).then(|| em / nm as f64),
        moving_cases: nm,
        ms_per_call: ms / n,
        flows: cases.len(),
        width: s[3],
        height: s[2],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epe_moving_ignores_cases_without_motion() {
        let still = Tensor::zeros([1, 2, 16, 16], (Kind::Float, Device::Cpu));
        assert_eq!(epe_moving(&(&still + 0.5), &still, 2), None);
        let moving = Tensor::full([1, 2, 16, 16], 3.0, (Kind::Float, Device::Cpu));
        let e = epe_moving(&(&moving + 1.0), &moving, 2).unwrap();
        assert!((e - 2f64.sqrt()).abs() < 1e-6);
        // The mean over cases counts only the cases with moving pixels.
        let cases = [
            Case {
                first: Tensor::zeros([1, 3, 16, 16], (Kind::Float, Device::Cpu)),
                second: Tensor::zeros([1, 3, 16, 16], (Kind::Float, Device::Cpu)),
                truth: still.shallow_clone(),
            },
            Case {
                first: Tensor::zeros([1, 3, 16, 16], (Kind::Float, Device::Cpu)),
                second: Tensor::zeros([1, 3, 16, 16], (Kind::Float, Device::Cpu)),
                truth: moving.shallow_clone(),
            },
        ];
        let zero = Estimator::Dis(DisParams::default());
        let row = evaluate("dis", &zero, &cases, 2).unwrap();
        assert_eq!(row.moving_cases, 1);
        // Flat images: DIS returns zero flow, so the moving EPE is |(3, 3)| on the one case.
        let m = row.epe_moving.unwrap();
        assert!((m - 18f64.sqrt()).abs() < 1e-4, "{m}");
    }
}
