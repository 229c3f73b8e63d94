//! What a worker runs: the learned network (batched across requests) or the training-free
//! geometric corrector (one job at a time; it has no network calls to batch).

use super::batching::to_rgb8;
use super::queue::Entry;
use super::stats::EngineMetrics;
use super::{EngineError, Output, Timing};
use crate::geometric::GeometricCorrector;
use crate::infer::{Corrector, ModelInfo, RsPair};
use crate::{Error, Result};
use std::time::Instant;

/// A worker's replica.
#[derive(Debug)]
pub enum Backend {
    Network(Box<Corrector>),
    Geometric(GeometricCorrector),
}

impl From<Corrector> for Backend {
    fn from(c: Corrector) -> Self {
        Backend::Network(Box::new(c))
    }
}

impl Backend {
    /// The description `/v1/models` and `frames.json` report.
    pub fn info(&self) -> ModelInfo {
        match self {
            Backend::Network(c) => c.model().info.clone(),
            Backend::Geometric(_) => ModelInfo::geometric(tch::Device::Cpu),
        }
    }

    /// Corrects one pair (the warm-up path).
    pub fn correct(&self, pair: &RsPair, schedule: &crate::infer::Schedule) -> Result<tch::Tensor> {
        match self {
            Backend::Network(c) => c.correct(pair, schedule),
            Backend::Geometric(g) => g.correct(pair, schedule),
        }
    }

    /// Runs a batch of same-size jobs; one result per entry. `Err` fails the whole batch.
    pub(crate) fn run_batch(
        &self,
        entries: &[Entry],
        max_batch: usize,
        metrics: &EngineMetrics,
    ) -> Result<Vec<Result<Output, EngineError>>> {
        match self {
            Backend::Network(c) => super::batching::run_batch(c, entries, max_batch, metrics),
            Backend::Geometric(g) => Ok(entries
                .iter()
                .map(|e| run_geometric(g, e, metrics))
                .collect()),
        }
    }
}

fn run_geometric(
    g: &GeometricCorrector,
    e: &Entry,
    metrics: &EngineMetrics,
) -> Result<Output, EngineError> {
    let started = Instant::now();
    let invalid = |err: Error| match err {
        Error::InvalidImage(_) | Error::InvalidArgument(_) => EngineError::Invalid(err.to_string()),
        other => EngineError::WorkerFailed(other.to_string()),
    };
    let pair = RsPair::from_images(&e.job.t2b, &e.job.b2t).map_err(invalid)?;
    let (h, w) = pair.size();
    let t = Instant::now();
    let frames = g.correct(&pair, &e.job.schedule).map_err(invalid)?;
    metrics.network_call.observe(t.elapsed().as_secs_f64());
    metrics.batch_size.observe(1.0);
    let frames = to_rgb8(&frames, h, w).map_err(invalid)?;
    metrics.gs_frames.inc_by(frames.len() as u64);
    Ok(Output {
        width: w,
        height: h,
        frames,
        times: e.job.schedule.times.clone(),
        timing: Timing {
            queue_wait: started.saturating_duration_since(e.enqueued),
            engine: started.elapsed(),
            batch_calls: 0,
            batch_jobs: 1,
        },
    })
}
