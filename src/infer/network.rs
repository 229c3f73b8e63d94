//! [`NetworkCorrector`]: the learned DRSC network behind [`Correct`]. A unit is one network call
//! (three frames at scan times 0, the call's middle time and 1, SELFDRSC.md §4); calls of
//! same-size pairs batch together.

use super::correct::{one_per_part, require_simultaneous, Batching, Correct, Prepared};
use super::model::Model;
use crate::geometry::{self, PadMode, SIZE_MULTIPLE};
use crate::model_info::ModelInfo;
use crate::pair::{bgr_to_rgb, check_size, rgb_to_bgr, RsPair};
use crate::schedule::{Call, Schedule};
use crate::{Error, Result};
use std::ops::Range;
use tch::{Device, Kind, Tensor};

/// Numeric precision of the network on the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32: matches the reference.
    #[default]
    F32,
    /// bfloat16 weights and activations (warps in f32): faster on CPUs with AVX-512 BF16/AMX
    /// and on GPUs, at a small loss of accuracy.
    Bf16,
}

/// Runs the network on dual pairs. Owns its model; not `Sync` (one per worker thread).
#[derive(Debug)]
pub struct NetworkCorrector {
    model: Model,
    pad: PadMode,
    precision: Precision,
    max_batch: usize,
}

impl NetworkCorrector {
    /// Circular padding (the final model's test path), f32, up to 4 calls per batch.
    pub fn new(model: Model) -> Self {
        Self {
            model,
            pad: PadMode::Circular,
            precision: Precision::F32,
            max_batch: 4,
        }
    }

    /// How images are padded to multiples of 32 (circular: stage-2 model; replicate: stage 1).
    pub fn with_padding(mut self, pad: PadMode) -> Self {
        self.pad = pad;
        self
    }

    /// Network precision. Converting to bf16 changes the weights in place.
    pub fn with_precision(mut self, p: Precision) -> Self {
        if p == Precision::Bf16 && self.precision != Precision::Bf16 {
            crate::device::warn_if_emulated_bf16(self.model.vs.device());
            self.model.vs.bfloat16();
        }
        self.precision = p;
        self
    }

    /// At most this many network calls run as one batch.
    pub fn with_max_batch(mut self, n: usize) -> Self {
        self.max_batch = n.max(1);
        self
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The padded network inputs of `pair`: `[1, 2, 3, Hp, Wp]` BGR, and one encoding
    /// `[K, 6, Hp, Wp]` per call.
    pub fn padded_inputs(&self, pair: &RsPair, calls: &[Call]) -> Result<(Tensor, Tensor)> {
        let (h, w) = pair.size();
        check_size(h, w)?;
        let dev = self.device();
        let (ph, pw) = (
            geometry::padded_size(h as i64, SIZE_MULTIPLE),
            geometry::padded_size(w as i64, SIZE_MULTIPLE),
        );
        let x = Tensor::stack(&[&pair.t2b, &pair.b2t], 0)
            .to_device(dev)
            .to_kind(Kind::Float);
        let x = rgb_to_bgr(&x, 1).unsqueeze(0);
        let x = geometry::pad_hw(&x, ph, pw, self.pad);
        let last = h as f64 - 1.0;
        let encs: Vec<Tensor> = calls
            .iter()
            .map(|c| {
                let e = geometry::encoding_tensor(h, w, [0.0, c.mid.ref_row(h), last], dev);
                geometry::pad_hw(&e, ph, pw, self.pad)
            })
            .collect();
        Ok((x, Tensor::stack(&encs, 0)))
    }

    /// Runs the network on a batch: `x` `[B, 2, 3, Hp, Wp]` (BGR), `enc` `[B, 6, Hp, Wp]` →
    /// `[B, 9, Hp, Wp]` (BGR, f32). Inference mode, no autograd.
    pub fn forward_batch(&self, x: &Tensor, enc: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let (x, enc) = match self.precision {
                Precision::F32 => (x.shallow_clone(), enc.shallow_clone()),
                Precision::Bf16 => (x.to_kind(Kind::BFloat16), enc.to_kind(Kind::BFloat16)),
            };
            self.model.net.forward(&x, &enc).gs.to_kind(Kind::Float)
        })
    }
}

impl Correct for NetworkCorrector {
    fn info(&self) -> ModelInfo {
        self.model.info.clone()
    }

    fn device(&self) -> Device {
        self.model.vs.device()
    }

    fn batching(&self) -> Batching {
        Batching {
            max_units: self.max_batch,
            across_pairs: true,
        }
    }

    fn prepare(&self, pair: &RsPair, schedule: &Schedule) -> Result<Prepared> {
        require_simultaneous(pair, "SelfDRSC network")?;
        let (x, enc) = self.padded_inputs(pair, &schedule.calls)?;
        Ok(Prepared::new(
            pair.size(),
            schedule.calls.len(),
            vec![x, enc],
            schedule.calls.iter().map(|c| c.mid.time()).collect(),
        ))
    }

    fn run(&self, parts: &[(&Prepared, Range<usize>)]) -> Result<Vec<Tensor>> {
        let mut xs = Vec::with_capacity(parts.len());
        let mut encs = Vec::with_capacity(parts.len());
        for (p, r) in parts {
            let n = r.len() as i64;
            let x = p.tensor(0)?;
            let s = x.size();
            xs.push(x.expand([n, s[1], s[2], s[3], s[4]], false));
            encs.push(p.tensor(1)?.f_narrow(0, r.start as i64, n)?);
        }
        let out = self.forward_batch(&Tensor::f_cat(&xs, 0)?, &Tensor::f_cat(&encs, 0)?);
        let mut row = 0;
        let outs: Vec<Tensor> = parts
            .iter()
            .map(|(_, r)| {
                let o = out.narrow(0, row, r.len() as i64);
                row += r.len() as i64;
                o
            })
            .collect();
        one_per_part(outs.len(), parts.len())?;
        Ok(outs)
    }

    fn assemble(&self, prep: &Prepared, outs: &[Tensor], schedule: &Schedule) -> Result<Tensor> {
        let out = Tensor::f_cat(outs, 0)?;
        if out.size()[0] as usize != schedule.calls.len() {
            return Err(Error::Internal(format!(
                "{} network outputs for {} calls",
                out.size()[0],
                schedule.calls.len()
            )));
        }
        Ok(assemble(&out, schedule, prep.size))
    }
}

/// Picks the schedule's frames out of the per-call outputs `[K, 9, Hp, Wp]` (BGR) and returns
/// `[N, 3, H, W]` RGB, cropped to `size`.
pub fn assemble(out: &Tensor, schedule: &Schedule, size: (usize, usize)) -> Tensor {
    let (h, w) = (size.0 as i64, size.1 as i64);
    let mut frames: Vec<Option<Tensor>> = (0..schedule.len()).map(|_| None).collect();
    for (ci, call) in schedule.calls.iter().enumerate() {
        for &(slot, fi) in &call.take {
            let f = out.get(ci as i64).narrow(0, 3 * slot as i64, 3);
            frames[fi] = Some(geometry::crop_hw(&f, h, w));
        }
    }
    let frames: Vec<Tensor> = frames.into_iter().flatten().collect();
    bgr_to_rgb(&Tensor::stack(&frames, 0), 1).contiguous()
}
