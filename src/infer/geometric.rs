//! The training-free geometric corrector behind [`Correct`]: preparing a pair estimates its
//! velocity fields (the flows between the two views, SELFDRSC-free) and packs both views once
//! ([`PairViews`], the prepared pair's state), and a unit is one frame rendered from them.
//! Pairs are not batched together (each has its own fields); the engine runs them one by one.

use super::correct::{
    float_views, frames_in_order, one_per_part, require_frames, Batching, Correct, Prepared,
};
use crate::geometric::align::Misalignment;
use crate::geometric::{GeometricCorrector, PairViews};
use crate::model_info::ModelInfo;
use crate::pair::RsPair;
use crate::schedule::Schedule;
use crate::Result;
use std::ops::Range;
use tch::{Device, Tensor};

/// [`GeometricCorrector`] on a device.
#[derive(Debug, Clone)]
pub struct Geometric {
    pub corrector: GeometricCorrector,
    device: Device,
}

impl Geometric {
    /// The default parameters on `device` (tensor ops: CPU or CUDA).
    pub fn new(device: Device) -> Self {
        Self {
            corrector: GeometricCorrector::default(),
            device,
        }
    }

    /// A corrector with the given parameters.
    pub fn with_corrector(corrector: GeometricCorrector, device: Device) -> Self {
        Self { corrector, device }
    }
}

impl Default for Geometric {
    fn default() -> Self {
        Self::new(Device::Cpu)
    }
}

impl Correct for Geometric {
    fn info(&self) -> ModelInfo {
        ModelInfo::geometric_mode(self.device, self.corrector.params.mode_name())
    }

    fn device(&self) -> Device {
        self.device
    }

    fn batching(&self) -> Batching {
        Batching {
            // Frames of one pair per run; cancellation is checked between runs.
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
        let (a, b) = float_views(pair, self.device)?;
        require_frames(schedule)?;
        let (h, w) = pair.size();
        let (views, rig) = self
            .corrector
            .for_pair(pair.sync_offset)
            .prepare_views_hinted(&a, &b, hint);
        Ok(
            Prepared::new((h, w), schedule.len(), vec![], schedule.times.clone())
                .with_state(views)
                .with_rig(rig),
        )
    }

    fn run(&self, parts: &[(&Prepared, Range<usize>)]) -> Result<Vec<Tensor>> {
        let mut outs = Vec::with_capacity(parts.len());
        for (p, r) in parts {
            let views = p.state::<PairViews>()?;
            let times = p.times_of(r)?;
            outs.push(
                self.corrector
                    .render_tensor(views, times, None)
                    .to_device(self.device),
            );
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
                let times = p.times_of(r)?;
                Ok(self
                    .corrector
                    .render_rgb8(p.state::<PairViews>()?, times, None))
            })
            .collect()
    }

    fn assemble(&self, prep: &Prepared, outs: &[Tensor], schedule: &Schedule) -> Result<Tensor> {
        frames_in_order(prep, outs, schedule, "geometric")
    }
}
