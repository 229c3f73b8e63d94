//! [`Corrector`]: one dual RS pair + frame times → GS frames.

use super::model::Model;
use super::schedule::{Call, Schedule};
use crate::geometry::{self, PadMode, SIZE_MULTIPLE};
use crate::imageio::RgbImage;
use crate::{Error, Result};
use tch::{Device, Kind, Tensor};

/// Smallest accepted image side (the network downsamples by 32; below this there is no image
/// content to speak of and the row-time maps degenerate).
pub const MIN_SIDE: usize = 8;

/// Numeric precision of the network on the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32: matches the reference.
    #[default]
    F32,
    /// bfloat16 weights and activations (warps in f32): faster on CPUs with AVX-512 BF16/AMX
    /// and on GPUs, at a small loss of accuracy.
    Bf16,
}

/// A synchronized dual pair: the two RS images as `[3, H, W]` RGB tensors in [0, 1].
#[derive(Debug)]
pub struct RsPair {
    pub t2b: Tensor,
    pub b2t: Tensor,
}

impl RsPair {
    /// Checks sizes and builds the pair from decoded images.
    pub fn from_images(t2b: &RgbImage, b2t: &RgbImage) -> Result<Self> {
        if (t2b.width, t2b.height) != (b2t.width, b2t.height) {
            return Err(Error::InvalidImage(format!(
                "t2b is {}x{} but b2t is {}x{}: the two images of a pair must have the same size",
                t2b.width, t2b.height, b2t.width, b2t.height
            )));
        }
        check_size(t2b.height, t2b.width)?;
        Ok(Self {
            t2b: t2b.to_tensor(),
            b2t: b2t.to_tensor(),
        })
    }

    /// `(H, W)`.
    pub fn size(&self) -> (usize, usize) {
        let s = self.t2b.size();
        (s[1] as usize, s[2] as usize)
    }
}

/// Rejects images too small for the network.
pub fn check_size(h: usize, w: usize) -> Result<()> {
    if h < MIN_SIDE || w < MIN_SIDE {
        return Err(Error::InvalidImage(format!(
            "image is {w}x{h}; drsc needs at least {MIN_SIDE}x{MIN_SIDE} pixels"
        )));
    }
    Ok(())
}

/// Inputs of the network calls of one pair, padded to the size grid.
#[derive(Debug)]
pub struct Prepared {
    /// `[1, 2, 3, Hp, Wp]`: `[t2b, b2t]`, BGR.
    pub x: Tensor,
    /// `[K, 6, Hp, Wp]`: one encoding per call of the schedule.
    pub enc: Tensor,
    /// Unpadded `(H, W)`.
    pub size: (usize, usize),
}

/// Runs the network on dual pairs. Owns its model; not `Sync` (one per worker thread).
#[derive(Debug)]
pub struct Corrector {
    model: Model,
    pad: PadMode,
    precision: Precision,
    max_batch: usize,
}

impl Corrector {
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

    pub fn device(&self) -> Device {
        self.model.vs.device()
    }

    /// Builds the padded network inputs for `pair` and the calls of `schedule`.
    pub fn prepare(&self, pair: &RsPair, calls: &[Call]) -> Result<Prepared> {
        let (h, w) = pair.size();
        check_size(h, w)?;
        let dev = self.device();
        let (ph, pw) = (
            geometry::padded_size(h as i64, SIZE_MULTIPLE),
            geometry::padded_size(w as i64, SIZE_MULTIPLE),
        );
        // RGB → BGR, stack [t2b, b2t].
        let bgr = Tensor::from_slice(&[2i64, 1, 0]).to_device(dev);
        let x = Tensor::stack(&[&pair.t2b, &pair.b2t], 0)
            .to_device(dev)
            .to_kind(Kind::Float)
            .index_select(1, &bgr)
            .unsqueeze(0);
        let x = geometry::pad_hw(&x, ph, pw, self.pad);
        let last = h as f64 - 1.0;
        let encs: Vec<Tensor> = calls
            .iter()
            .map(|c| {
                let e = geometry::encoding_tensor(h, w, [0.0, c.mid.ref_row(h), last], dev);
                geometry::pad_hw(&e, ph, pw, self.pad)
            })
            .collect();
        Ok(Prepared {
            x,
            enc: Tensor::stack(&encs, 0),
            size: (h, w),
        })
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

    /// Corrects one pair: `[N, 3, H, W]` RGB frames in [0, 1], in the schedule's order.
    pub fn correct(&self, pair: &RsPair, schedule: &Schedule) -> Result<Tensor> {
        let prep = self.prepare(pair, &schedule.calls)?;
        let k = schedule.calls.len() as i64;
        let mut outs = Vec::new();
        let mut start = 0;
        while start < k {
            let b = (self.max_batch as i64).min(k - start);
            let enc = prep.enc.narrow(0, start, b);
            let s = prep.x.size();
            let x = prep.x.expand([b, s[1], s[2], s[3], s[4]], false);
            outs.push(self.forward_batch(&x, &enc));
            start += b;
        }
        let out = Tensor::cat(&outs, 0);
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
    let rgb = Tensor::from_slice(&[2i64, 1, 0]).to_device(out.device());
    Tensor::stack(&frames, 0).index_select(1, &rgb).contiguous()
}
