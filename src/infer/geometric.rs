//! The training-free geometric corrector behind [`Correct`]: preparing a pair estimates its
//! velocity fields (the flows between the two views, SELFDRSC-free), and a unit is one frame.
//! Pairs are not batched together (each has its own fields); the engine runs them one by one.

use super::correct::{frames_in_order, one_per_part, Batching, Correct, Prepared};
use crate::geometric::{GeometricCorrector, Velocities};
use crate::model_info::ModelInfo;
use crate::pair::{check_size, RsPair};
use crate::schedule::Schedule;
use crate::{Error, Result};
use std::ops::Range;
use tch::{Device, Kind, Tensor};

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
        ModelInfo::geometric(self.device)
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
        let (h, w) = pair.size();
        check_size(h, w)?;
        if schedule.is_empty() {
            return Err(Error::InvalidArgument("no frame times given".into()));
        }
        let a = pair
            .t2b
            .to_device(self.device)
            .to_kind(Kind::Float)
            .unsqueeze(0);
        let b = pair
            .b2t
            .to_device(self.device)
            .to_kind(Kind::Float)
            .unsqueeze(0);
        let v = self.corrector.velocities(&a, &b);
        Ok(Prepared {
            size: (h, w),
            units: schedule.len(),
            tensors: vec![a, b, v.t2b, v.b2t],
            unit_times: schedule.times.clone(),
        })
    }

    fn run(&self, parts: &[(&Prepared, Range<usize>)]) -> Result<Vec<Tensor>> {
        let mut outs = Vec::with_capacity(parts.len());
        for (p, r) in parts {
            let (a, b) = (p.tensor(0)?, p.tensor(1)?);
            let v = Velocities {
                t2b: p.tensor(2)?.shallow_clone(),
                b2t: p.tensor(3)?.shallow_clone(),
            };
            let times = p.unit_times.get(r.clone()).ok_or_else(|| {
                Error::Internal(format!("units {r:?} of a {}-frame pair", p.units))
            })?;
            outs.push(self.corrector.frames_with(a, b, &v, times));
        }
        one_per_part(&outs, parts.len())?;
        Ok(outs)
    }

    fn assemble(&self, prep: &Prepared, outs: &[Tensor], schedule: &Schedule) -> Result<Tensor> {
        frames_in_order(prep, outs, schedule, "geometric")
    }
}
