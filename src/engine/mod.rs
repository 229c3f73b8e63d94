//! The inference engine behind the server: a pool of model workers on dedicated OS threads, a
//! bounded queue with cancellation, and dynamic batching of same-size network calls.
//!
//! # Layout
//! * [`pool`]: [`Engine`] — worker threads (one [`crate::infer::Correct`] replica each),
//!   restarts, readiness, draining and joining on shutdown.
//! * [`queue`]: the bounded FIFO shared by the workers; dropping a [`Ticket`] removes its
//!   queued job, or stops its running job at the next unit boundary.
//! * [`batching`]: running a batch of queued jobs through the corrector's prepare / run /
//!   assemble steps (units of same-size jobs share a run when the corrector allows it).
//! * [`stats`]: Prometheus metrics the engine updates.
//!
//! The async side sees only [`Infer`] and the plain data types of this module (no `tch`
//! types): requests carry compact decoded images (8/16-bit), outputs carry 8-bit frames
//! (16-bit for a job that asks for them, [`Job::depth`]).

pub mod batching;
pub mod pool;
pub mod queue;
pub mod stats;

pub use pool::{Engine, EngineConfig, Factory, HookAction, Hooks};
pub use queue::Ticket;
pub use stats::EngineMetrics;

use crate::geometric::align::Misalignment;
use crate::geometric::RigReport;
use crate::imageio::{Depth, Pixels};
use crate::model_info::ModelInfo;
use crate::schedule::Schedule;
use serde::Serialize;
use std::time::{Duration, Instant};

/// One pair to correct: two decoded images of the same size and the frames wanted. Images stay
/// in their compact source form (8 or 16 bits) until the worker converts them.
#[derive(Debug, Clone)]
pub struct Job {
    pub t2b: Pixels,
    pub b2t: Pixels,
    pub schedule: Schedule,
    /// After this instant the result is useless: queued work is skipped and answered
    /// [`EngineError::DeadlineExceeded`].
    pub deadline: Option<Instant>,
    /// Which of the engine's correctors runs it, by [`ModelInfo::method`] (`geometric`,
    /// `network`, `guided`); `None`: the primary one (what `--method` chose).
    pub method: Option<String>,
    /// The rig misalignment pooled over the stream this pair belongs to
    /// ([`crate::geometric::RigTracker::hint`]): b2t is resampled by it before the per-pair
    /// step (correctors that realign the rig); `None` for a pair on its own.
    pub rig_hint: Option<Misalignment>,
    /// Bits per sample of the frames it returns.
    pub depth: Depth,
    /// The rig's trigger offset ([`crate::pair::RsPair::sync_offset`]; 0: cameras triggered
    /// together).
    pub sync_offset: f64,
}

/// The frames of one job.
#[derive(Debug, Clone)]
pub struct Output {
    pub width: usize,
    pub height: usize,
    /// `N` frames, each interleaved RGB, rows top to bottom: 8-bit (`H·W·3` bytes), or 16-bit
    /// big-endian (`H·W·6` bytes, PNG's order) for [`Depth::Sixteen`].
    pub frames: Vec<Vec<u8>>,
    /// Bits per sample of `frames` (the job's).
    pub depth: Depth,
    /// Normalised scan time of each frame.
    pub times: Vec<f64>,
    pub timing: Timing,
    /// What the corrector did about the rig's misalignment (realigned b2t, and by what).
    pub rig: RigReport,
}

/// Where a job's time went inside the engine.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Timing {
    /// Enqueue → picked up by a worker.
    pub queue_wait: Duration,
    /// Picked up → frames ready (preparation, network calls of its batch, assembly, to 8-bit).
    pub engine: Duration,
    /// Network calls in the batch(es) this job ran in, and jobs sharing them.
    pub batch_calls: usize,
    pub batch_jobs: usize,
}

/// Why a job got no frames.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum EngineError {
    /// The queue holds `--queue-capacity` jobs already.
    #[error("the server is overloaded: {capacity} requests are already queued; retry later")]
    QueueFull { capacity: usize },
    /// Workers are still loading the model or warming up.
    #[error("the model is not ready yet (workers are loading or warming up)")]
    NotReady,
    /// The engine is draining for shutdown.
    #[error("the server is shutting down")]
    ShuttingDown,
    /// The job's deadline passed before it ran.
    #[error("the request deadline passed before the work finished")]
    DeadlineExceeded,
    /// The requester went away; the work was stopped.
    #[error("the request was cancelled")]
    Cancelled,
    /// The inputs were rejected by the network code (e.g. too small).
    #[error("{0}")]
    Invalid(String),
    /// The job asked for a corrector this engine does not run.
    #[error("method {asked:?} is not served here; this server runs: {served}")]
    UnknownMethod { asked: String, served: String },
    /// The worker failed (libtorch error, panic, out of memory); it is being rebuilt.
    #[error("inference failed: {0}")]
    WorkerFailed(String),
}

/// Readiness and counters, for health endpoints.
#[derive(Debug, Clone, Serialize)]
pub struct Health {
    /// Every worker has loaded its replica and run its warm-up.
    pub ready: bool,
    /// Jobs are accepted: some replica has warmed up (a worker being rebuilt after a failure
    /// does not stop the service) and the engine is not closed.
    pub accepting: bool,
    pub workers: usize,
    pub workers_ready: usize,
    pub queue_depth: usize,
    pub queue_capacity: usize,
    pub restarts: u64,
    pub closed: bool,
}

/// What the engine runs, for `GET /v1/models`.
#[derive(Debug, Clone, Serialize)]
pub struct EngineInfo {
    /// The primary corrector of the first loaded replica (all replicas load the same
    /// weights): what a job without a method runs.
    pub model: Option<ModelInfo>,
    /// Every corrector a job may ask for by method (the primary first).
    pub methods: Vec<ModelInfo>,
    pub workers: usize,
    pub threads_per_worker: Option<usize>,
    pub max_batch: usize,
    pub batch_delay_ms: f64,
    pub queue_capacity: usize,
}

/// The index of the corrector running `method` among `methods` (the engine's, primary first).
///
/// # Errors
/// [`EngineError::UnknownMethod`] naming the methods there are.
pub fn find_method(methods: &[ModelInfo], method: &str) -> Result<usize, EngineError> {
    methods
        .iter()
        .position(|i| i.method == method)
        .ok_or_else(|| EngineError::UnknownMethod {
            asked: method.to_string(),
            served: methods
                .iter()
                .map(|i| i.method.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        })
}

/// The engine as the server sees it. Object-safe, so tests can substitute a fake.
pub trait Infer: Send + Sync + 'static {
    /// Queues a job without blocking.
    ///
    /// # Errors
    /// [`EngineError::QueueFull`] at once when the queue is full, [`EngineError::NotReady`]
    /// before warm-up, [`EngineError::ShuttingDown`] after [`Infer::close`].
    fn submit(&self, job: Job) -> Result<Ticket, EngineError>;
    fn health(&self) -> Health;
    fn info(&self) -> EngineInfo;
    /// Stops accepting jobs; queued and running work continues.
    fn close(&self);
    /// Blocks until every worker has finished the queued work and exited, at most `timeout`;
    /// jobs still queued then are answered [`EngineError::ShuttingDown`]. True if drained.
    fn drain(&self, timeout: Duration) -> bool;
}
