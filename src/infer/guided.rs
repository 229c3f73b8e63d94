//! The geometry-guided learned corrector behind [`Correct`] ([`crate::guided`]): preparing a
//! pair runs the geometric velocity estimate and the motion network once; a unit is one frame
//! (its sample positions from the corrected velocities, the blend head, the plain-Rust sampler).
//! Pairs are not batched together (each has its own fields), as for the geometric corrector.

use super::correct::{
    float_views, frames_in_order, one_per_part, require_frames, require_simultaneous, Batching,
    Correct, Prepared,
};
use crate::device::device_name;
use crate::flow::dis::Flow;
use crate::flow::plane::{planes_from_tensor, planes_to_tensor, Plane};
use crate::geometric::align::Misalignment;
use crate::geometric::{GeometricCorrector, PairViews, Velocities};
use crate::guided::{GuidedModel, PairState, PRESET_NAME};
use crate::model_info::ModelInfo;
use crate::pair::RsPair;
use crate::schedule::Schedule;
use crate::Result;
use std::ops::Range;
use tch::{Device, Tensor};

/// A [`GuidedModel`] serving frames (CPU: the sampler is plain Rust; the networks are small).
#[derive(Debug)]
pub struct GuidedCorrector {
    pub model: GuidedModel,
    geometric: GeometricCorrector,
    source: String,
}

impl GuidedCorrector {
    /// Serves `model` (weights from `source`, for `/v1/models`).
    pub fn new(model: GuidedModel, source: &str) -> Self {
        let geometric = GeometricCorrector { params: model.geo };
        Self {
            model,
            geometric,
            source: source.to_string(),
        }
    }

    fn state(&self, p: &Prepared) -> Result<PairState> {
        Ok(PairState {
            t2b: p.tensor(0)?.shallow_clone(),
            b2t: p.tensor(1)?.shallow_clone(),
            v_t2b: p.tensor(2)?.shallow_clone(),
            v_b2t: p.tensor(3)?.shallow_clone(),
            features: p.tensor(4)?.shallow_clone(),
        })
    }

    /// The blend head of pair `s` as the renderer's per-frame correction.
    fn correction<'a>(&'a self, s: &'a PairState) -> impl Fn(&Flow, &Flow, f64) -> [Plane; 4] + 'a {
        move |da: &Flow, db: &Flow, t: f64| -> [Plane; 4] {
            let tt = Tensor::from_slice(&[t as f32]);
            let c = tch::no_grad(|| {
                self.model
                    .correction(s, &flow_tensor(da), &flow_tensor(db), &tt)
            });
            let planes =
                planes_from_tensor(&Tensor::cat(&[c.logit, c.residual], 1)).unwrap_or_default();
            match <[Plane; 4]>::try_from(planes) {
                Ok(p) => p,
                Err(_) => {
                    let (w, h) = (da.u.w, da.u.h);
                    std::array::from_fn(|_| Plane::filled(w, h, 0.0))
                }
            }
        }
    }
}

fn flow_tensor(f: &Flow) -> Tensor {
    planes_to_tensor(&[&f.u, &f.v], Device::Cpu)
}

impl Correct for GuidedCorrector {
    fn info(&self) -> ModelInfo {
        ModelInfo {
            method: "guided".into(),
            preset: PRESET_NAME.into(),
            config: None,
            parameters: self.model.parameters(),
            source: self.source.clone(),
            device: device_name(Device::Cpu),
            mode: None,
            sync_offset: false,
        }
    }

    fn device(&self) -> Device {
        Device::Cpu
    }

    fn batching(&self) -> Batching {
        Batching {
            max_units: 3,
            across_pairs: false,
        }
    }

    fn prepare(&self, pair: &RsPair, schedule: &Schedule) -> Result<Prepared> {
        self.prepare_hinted(pair, schedule, None)
    }

    fn prepare_hinted(
        &self,
        pair: &RsPair,
        schedule: &Schedule,
        hint: Option<Misalignment>,
    ) -> Result<Prepared> {
        require_simultaneous(pair, "guided model")?;
        let (a, b) = float_views(pair, Device::Cpu)?;
        require_frames(schedule)?;
        let (h, w) = pair.size();
        let (v, _, rig) = self.geometric.velocities_hinted(&a, &b, hint);
        let s = tch::no_grad(|| self.model.pair(&a, &b, &v.t2b, &v.b2t));
        // The views packed once, with the corrected velocities, for every frame of the pair.
        let corrected = Velocities {
            t2b: s.v_t2b.shallow_clone(),
            b2t: s.v_b2t.shallow_clone(),
            align: v.align,
        };
        let views = self.geometric.views_with(&s.t2b, &s.b2t, &corrected);
        Ok(Prepared::new(
            (h, w),
            schedule.len(),
            vec![s.t2b, s.b2t, s.v_t2b, s.v_b2t, s.features],
            schedule.times.clone(),
        )
        .with_state(views)
        .with_rig(rig))
    }

    fn run(&self, parts: &[(&Prepared, Range<usize>)]) -> Result<Vec<Tensor>> {
        let mut outs = Vec::with_capacity(parts.len());
        for (p, r) in parts {
            let (s, times) = (self.state(p)?, p.times_of(r)?);
            let views = p.state::<PairViews>()?;
            let correct = self.correction(&s);
            outs.push(self.geometric.render_tensor(views, times, Some(&correct)));
        }
        one_per_part(outs.len(), parts.len())?;
        Ok(outs)
    }

    fn renders_rgb8(&self) -> bool {
        true
    }

    fn run_rgb8(&self, parts: &[(&Prepared, Range<usize>)]) -> Result<Vec<Vec<Vec<u8>>>> {
        parts
            .iter()
            .map(|(p, r)| {
                let (s, times) = (self.state(p)?, p.times_of(r)?);
                let correct = self.correction(&s);
                Ok(self
                    .geometric
                    .render_rgb8(p.state::<PairViews>()?, times, Some(&correct)))
            })
            .collect()
    }

    fn assemble(&self, prep: &Prepared, outs: &[Tensor], schedule: &Schedule) -> Result<Tensor> {
        frames_in_order(prep, outs, schedule, "guided")
    }
}
