//! The self-supervised objective of one training step (SELFDRSC.md §6, stage 1; §7, stage 2):
//! DRSC forward, six GS→GS flows, four reconstructions, and the weighted loss terms.

use super::bdwarp::{reconstruct, GsFlows, Reconstructions, TimeCodes};
use super::losses::{charbonnier, variation, StructureLoss};
use crate::flow::FlowEstimator;
use crate::net::{Drsc, DrscOutput};
use serde::{Deserialize, Serialize};
use tch::Tensor;

/// Loss weights (the option string `"1*Charbonnier|1e-1*Perceptual|1e-1*Variation"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossWeights {
    pub charbonnier: f64,
    pub perceptual: f64,
    pub variation: f64,
    /// Stage 2: weight of `C(E_s, E_t)`.
    pub distill_charbonnier: f64,
    /// Stage 2: weight of `P(E_s, E_t)`.
    pub distill_perceptual: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            charbonnier: 1.0,
            perceptual: 0.1,
            variation: 0.1,
            distill_charbonnier: 1.0,
            distill_perceptual: 0.1,
        }
    }
}

/// One training batch.
#[derive(Debug)]
pub struct Batch {
    /// `[B, 2, 3, H, W]` = `[t2b, b2t]`, BGR in [0, 1].
    pub x: Tensor,
    /// `[B, 6, H, W]` network encoding (cropped full-frame D maps).
    pub enc: Tensor,
    /// `[B, 4, 3, 1, H, W]` BDWarping time maps (cropped full-frame T/U maps).
    pub prior: Tensor,
}

impl Batch {
    /// The central crop `[p : H−p, p : W−p]` of every tensor (the stage-2 student's view).
    pub fn crop(&self, p: i64) -> Self {
        let c = |t: &Tensor| {
            let d = t.dim() as i64;
            let s = t.size();
            let (h, w) = (s[d as usize - 2], s[d as usize - 1]);
            t.narrow(d - 2, p, h - 2 * p).narrow(d - 1, p, w - 2 * p)
        };
        Self {
            x: c(&self.x),
            enc: c(&self.enc),
            prior: c(&self.prior),
        }
    }

    pub fn to_device(&self, dev: tch::Device) -> Self {
        Self {
            x: self.x.to_device(dev),
            enc: self.enc.to_device(dev),
            prior: self.prior.to_device(dev),
        }
    }
}

/// The weighted loss terms of one step (the official `log_dict` entries), scalar tensors.
#[derive(Debug)]
pub struct LossTerms {
    /// Σ weighted Charbonnier terms (reconstructions, plus distillation in stage 2).
    pub charbonnier: Tensor,
    /// Σ weighted perceptual (or census) terms.
    pub perceptual: Tensor,
    /// Weighted flow smoothness.
    pub variation: Tensor,
    /// Stage 2 only: the weighted distillation part (already included above).
    pub distill: Option<Tensor>,
    /// Warm-up only: the weighted flow-supervision term (included in `total`).
    pub flow: Option<Tensor>,
    /// Warm-up only: what the flow term would be with zero flows (not backpropagated), so
    /// `flow / flow_zero` is the share of the target motion not yet learned.
    pub flow_zero: Option<Tensor>,
    /// The backpropagated total.
    pub total: Tensor,
}

impl LossTerms {
    /// `(name, value)` pairs for logs.
    pub fn values(&self) -> Vec<(&'static str, f64)> {
        let v = |t: &Tensor| f64::try_from(t.detach()).unwrap_or(f64::NAN);
        let mut out = vec![
            ("charbonnier", v(&self.charbonnier)),
            ("perceptual", v(&self.perceptual)),
            ("variation", v(&self.variation)),
            ("total", v(&self.total)),
        ];
        if let Some(d) = &self.distill {
            out.push(("distill", v(d)));
        }
        if let Some(f) = &self.flow {
            out.push(("flow", v(f)));
        }
        if let Some(f) = &self.flow_zero {
            out.push(("flow_zero", v(f)));
        }
        out
    }
}

/// Everything one step computes.
#[derive(Debug)]
pub struct StepTrace {
    pub out: DrscOutput,
    pub flows: GsFlows,
    pub recon: Reconstructions,
    pub losses: LossTerms,
}

/// The frozen parts of the objective: flow estimator, structural loss, weights.
#[derive(Debug)]
pub struct Objective {
    pub flow: Box<dyn FlowEstimator>,
    pub structure: StructureLoss,
    pub weights: LossWeights,
}

impl Objective {
    /// The stage-1 loss of `net` on `b`, optionally with distillation targets (stage 2's
    /// `E_t`, `[B, 9, H, W]`, detached).
    pub fn step(&self, net: &Drsc, b: &Batch, teacher: Option<&Tensor>) -> StepTrace {
        let out = net.forward(&b.x, &b.enc);
        let frames = out.gs.chunk(3, 1);
        let e = [&frames[0], &frames[1], &frames[2]];
        let flows = GsFlows::estimate(self.flow.as_ref(), e);
        let codes = TimeCodes::from_prior(&b.prior);
        let recon = reconstruct(e, &flows, &codes);
        let l_t2b = b.x.select(1, 0);
        let l_b2t = b.x.select(1, 1);
        let pairs = [
            (&recon.t2b, &l_t2b),
            (&recon.t2b_mid, &l_t2b),
            (&recon.b2t, &l_b2t),
            (&recon.b2t_mid, &l_b2t),
        ];
        let w = &self.weights;
        let sum = |f: &dyn Fn(&Tensor, &Tensor) -> Tensor| {
            pairs
                .iter()
                .map(|(r, l)| f(r, l))
                .reduce(|a, b| a + b)
                .unwrap_or_else(Tensor::new)
        };
        let mut charb = sum(&charbonnier) * w.charbonnier;
        let mut perc = sum(&|x, y| self.structure.loss(x, y)) * w.perceptual;
        let var = out
            .flows
            .iter()
            .map(variation)
            .reduce(|a, b| a + b)
            .unwrap_or_else(Tensor::new)
            * w.variation;
        let distill = teacher.map(|t| {
            let t = t.detach();
            let c = charbonnier(&out.gs, &t) * w.distill_charbonnier;
            let p = self.structure.loss(&out.gs, &t) * w.distill_perceptual;
            charb = &charb + &c;
            perc = &perc + &p;
            c + p
        });
        let total = &charb + &perc + &var;
        StepTrace {
            out,
            flows,
            recon,
            losses: LossTerms {
                charbonnier: charb,
                perceptual: perc,
                variation: var,
                distill,
                flow: None,
                flow_zero: None,
                total,
            },
        }
    }
}
