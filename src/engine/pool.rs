//! [`Engine`]: `workers` OS threads, each owning one model replica, fed by one bounded queue.
//!
//! Each worker: builds its replica — one [`Correct`] per factory, the primary corrector first and
//! any alternatives a job may name by method — with the factories (on its own thread, with its
//! own intra-op thread count), runs a warm-up pair through each, reports ready, then loops taking batches. A batch that fails (libtorch error or panic) answers its
//! jobs with [`EngineError::WorkerFailed`]; the worker drops its replica, counts a restart and
//! builds a new one. On [`Infer::close`] the workers finish the queue and exit; when the drain
//! deadline passes they stop running jobs at the next unit boundary, and [`Engine::join`] (also
//! run on drop) waits for the threads, so libtorch is never torn down under a running worker.

use super::batching::{batch_key, run_batch, BatchKey};
use super::queue::Queue;
use super::stats::EngineMetrics;
use super::{EngineError, EngineInfo, Health, Infer, Job, Ticket};
use crate::imageio::Pixels;
use crate::infer::Correct;
use crate::model_info::ModelInfo;
use crate::pair::RsPair;
use crate::schedule::Schedule;
use crate::Result;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Builds a worker's replica; called on the worker thread with the worker index.
pub type Factory = Arc<dyn Fn(usize) -> Result<Box<dyn Correct>> + Send + Sync>;

/// One worker's correctors: the primary one (jobs without a method) first, then the
/// alternatives a job may ask for by method.
type Replica = Vec<Box<dyn Correct>>;

/// What a [`Hooks::before_batch`] hook tells the worker.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HookAction {
    Continue,
    /// Fail this batch as a libtorch panic would (fault injection for tests).
    Panic,
}

/// Test seams: code that runs on the worker thread at fixed points. Not reachable by clients.
#[derive(Clone, Default)]
pub struct Hooks {
    /// Runs before each batch with `(worker, jobs in batch)`; may block (to hold work in
    /// flight) or ask for a failure.
    pub before_batch: Option<Arc<dyn Fn(usize, usize) -> HookAction + Send + Sync>>,
}

impl std::fmt::Debug for Hooks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Hooks")
            .field("before_batch", &self.before_batch.is_some())
            .finish()
    }
}

/// Pool settings (the `drsc serve` engine flags).
#[derive(Debug, Clone)]
pub struct EngineConfig {
    pub workers: usize,
    /// Intra-op threads per worker; `None`: the available cores split across the workers
    /// ([`crate::threads::per_worker`]), so the pool never oversubscribes the CPU.
    pub threads: Option<usize>,
    pub queue_capacity: usize,
    /// Network calls per forward batch.
    pub max_batch: usize,
    /// How long the oldest job may wait for a fuller batch.
    pub batch_delay: Duration,
    /// Size of the warm-up pair, `(H, W)`.
    pub warmup_size: (usize, usize),
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            workers: 1,
            threads: None,
            queue_capacity: 64,
            max_batch: 4,
            batch_delay: Duration::from_millis(2),
            warmup_size: (64, 64),
        }
    }
}

struct Shared {
    cfg: EngineConfig,
    queue: Arc<Queue>,
    /// The primary corrector's factory first, then the alternatives'.
    factories: Vec<Factory>,
    hooks: Hooks,
    metrics: EngineMetrics,
    ready: Vec<AtomicBool>,
    restarts: AtomicU64,
    stopping: AtomicBool,
    /// What the first warmed-up replica runs, one entry per factory; `None` before.
    methods: Mutex<Option<Vec<ModelInfo>>>,
    /// Workers still running; `exited` is notified when one ends.
    alive: Mutex<usize>,
    exited: Condvar,
}

/// The worker pool. Cheap to share behind an `Arc`; implements [`Infer`]. Dropping the last
/// handle closes the queue, stops running jobs at their next unit boundary and joins the
/// workers.
pub struct Engine {
    shared: Arc<Shared>,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("cfg", &self.shared.cfg)
            .finish()
    }
}

impl Engine {
    /// Starts the workers with one corrector each. Returns at once; [`Infer::health`] says
    /// when they are ready.
    ///
    /// # Errors
    /// When a worker thread cannot be spawned.
    pub fn start(
        cfg: EngineConfig,
        factory: Factory,
        hooks: Hooks,
        metrics: EngineMetrics,
    ) -> std::io::Result<Arc<Self>> {
        Self::start_with(cfg, vec![factory], hooks, metrics)
    }

    /// Starts the workers, each with one corrector per factory: the first serves jobs without
    /// a method ([`Job::method`]), the others the jobs that name theirs. Factories should build
    /// correctors of distinct methods (a repeated method is reachable only through the first).
    ///
    /// # Errors
    /// When a worker thread cannot be spawned.
    ///
    /// # Panics
    /// When `factories` is empty.
    pub fn start_with(
        cfg: EngineConfig,
        factories: Vec<Factory>,
        hooks: Hooks,
        metrics: EngineMetrics,
    ) -> std::io::Result<Arc<Self>> {
        assert!(
            !factories.is_empty(),
            "an engine needs at least one corrector"
        );
        let workers = cfg.workers.max(1);
        let threads = Some(
            cfg.threads
                .unwrap_or_else(|| {
                    crate::threads::per_worker(crate::threads::available_cores(), workers)
                })
                .max(1),
        );
        let cfg = EngineConfig { threads, ..cfg };
        let shared = Arc::new(Shared {
            queue: Arc::new(Queue::new(cfg.queue_capacity, metrics.clone())),
            ready: (0..workers).map(|_| AtomicBool::new(false)).collect(),
            cfg: EngineConfig { workers, ..cfg },
            factories,
            hooks,
            metrics,
            restarts: AtomicU64::new(0),
            stopping: AtomicBool::new(false),
            methods: Mutex::new(None),
            alive: Mutex::new(workers),
            exited: Condvar::new(),
        });
        let mut threads = Vec::with_capacity(workers);
        for i in 0..workers {
            let s = Arc::clone(&shared);
            let spawned = std::thread::Builder::new()
                .name(format!("drsc-worker-{i}"))
                .spawn(move || {
                    worker_main(i, &s);
                    let mut alive = s.alive.lock().unwrap_or_else(|p| p.into_inner());
                    *alive -= 1;
                    s.exited.notify_all();
                });
            match spawned {
                Ok(h) => threads.push(h),
                Err(e) => {
                    // Stop the workers already started before reporting the failure.
                    let engine = Self {
                        shared,
                        threads: Mutex::new(threads),
                    };
                    engine.join(Duration::from_secs(5));
                    return Err(e);
                }
            }
        }
        Ok(Arc::new(Self {
            shared,
            threads: Mutex::new(threads),
        }))
    }

    /// Stops the engine: closes the queue (queued jobs are answered
    /// [`EngineError::ShuttingDown`]), tells running jobs to stop at their next unit boundary,
    /// and waits up to `timeout` for every worker thread to exit. True if all exited.
    pub fn join(&self, timeout: Duration) -> bool {
        self.shared.queue.close();
        self.shared.stopping.store(true, Ordering::SeqCst);
        self.shared.queue.fail_all(EngineError::ShuttingDown);
        let deadline = Instant::now() + timeout;
        let mut threads = self.threads.lock().unwrap_or_else(|p| p.into_inner());
        while threads.iter().any(|t| !t.is_finished()) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        let all = threads.iter().all(|t| t.is_finished());
        for t in threads.drain(..).filter(|t| t.is_finished()) {
            let _ = t.join();
        }
        all
    }

    fn workers_ready(&self) -> usize {
        self.shared
            .ready
            .iter()
            .filter(|r| r.load(Ordering::SeqCst))
            .count()
    }
}

impl Infer for Engine {
    fn submit(&self, job: Job) -> Result<Ticket, EngineError> {
        if self.shared.queue.is_closed() {
            return Err(EngineError::ShuttingDown);
        }
        // Accept once any replica has warmed up: a worker being rebuilt after a failure takes
        // queued work when it is back, so the server keeps serving through restarts.
        let corrector = {
            let methods = self
                .shared
                .methods
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            let Some(methods) = methods.as_ref() else {
                return Err(EngineError::NotReady);
            };
            match &job.method {
                None => 0,
                Some(m) => super::find_method(methods, m)?,
            }
        };
        let key = batch_key(corrector, job.t2b.height, job.t2b.width);
        let calls = job.schedule.calls.len();
        self.shared.queue.push(key, calls, job)
    }

    fn health(&self) -> Health {
        let workers_ready = self.workers_ready();
        let warmed = self
            .shared
            .methods
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .is_some();
        Health {
            ready: workers_ready == self.shared.cfg.workers && !self.shared.queue.is_closed(),
            accepting: warmed && !self.shared.queue.is_closed(),
            workers: self.shared.cfg.workers,
            workers_ready,
            queue_depth: self.shared.queue.len(),
            queue_capacity: self.shared.queue.capacity,
            restarts: self.shared.restarts.load(Ordering::SeqCst),
            closed: self.shared.queue.is_closed(),
        }
    }

    fn info(&self) -> EngineInfo {
        let c = &self.shared.cfg;
        let methods = self
            .shared
            .methods
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
            .unwrap_or_default();
        EngineInfo {
            model: methods.first().cloned(),
            methods,
            workers: c.workers,
            threads_per_worker: c.threads,
            max_batch: c.max_batch,
            batch_delay_ms: c.batch_delay.as_secs_f64() * 1e3,
            queue_capacity: c.queue_capacity,
        }
    }

    fn close(&self) {
        self.shared.queue.close();
    }

    fn drain(&self, timeout: Duration) -> bool {
        self.shared.queue.close();
        let deadline = Instant::now() + timeout;
        let mut alive = self.shared.alive.lock().unwrap_or_else(|p| p.into_inner());
        while *alive > 0 {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            alive = self
                .shared
                .exited
                .wait_timeout(alive, deadline - now)
                .map(|(g, _)| g)
                .unwrap_or_else(|p| p.into_inner().0);
        }
        let drained = *alive == 0;
        drop(alive);
        self.shared.stopping.store(true, Ordering::SeqCst);
        self.shared.queue.fail_all(EngineError::ShuttingDown);
        drained
    }
}

impl Drop for Engine {
    fn drop(&mut self) {
        if !self.join(Duration::from_secs(30)) {
            tracing::warn!("engine dropped with a worker still inside a unit of work");
        }
    }
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "panic".into())
}

/// Builds the replica (every corrector) and runs the warm-up pair through each.
fn build_replica(idx: usize, s: &Shared) -> std::result::Result<Replica, String> {
    tch::set_num_threads(s.cfg.threads.unwrap_or(1).max(1) as i32);
    let built = catch_unwind(AssertUnwindSafe(|| -> Result<Replica> {
        let (h, w) = s.cfg.warmup_size;
        let rgb: Vec<u8> = (0..3 * h * w).map(|i| (i % 97) as u8).collect();
        let img = Pixels::from_rgb8(w, h, rgb)?;
        let pair = RsPair::from_pixels(&img, &img)?;
        let mut replica = Replica::with_capacity(s.factories.len());
        for factory in &s.factories {
            let c = factory(idx)?;
            let _warm = crate::infer::correct_all(c.as_ref(), &pair, &Schedule::uniform(3)?)?;
            replica.push(c);
        }
        Ok(replica)
    }));
    match built {
        Ok(Ok(c)) => Ok(c),
        Ok(Err(e)) => Err(e.to_string()),
        Err(p) => Err(panic_message(p.as_ref())),
    }
}

fn worker_main(idx: usize, s: &Shared) {
    let mut backoff = Duration::from_millis(100);
    'replica: loop {
        if s.stopping.load(Ordering::SeqCst) || (s.queue.is_closed() && s.queue.len() == 0) {
            return;
        }
        let replica = match build_replica(idx, s) {
            Ok(c) => c,
            Err(e) => {
                tracing::error!(worker = idx, error = %e, "model load/warm-up failed; retrying");
                std::thread::sleep(backoff);
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue 'replica;
            }
        };
        backoff = Duration::from_millis(100);
        s.ready[idx].store(true, Ordering::SeqCst);
        {
            let mut m = s.methods.lock().unwrap_or_else(|p| p.into_inner());
            if m.is_none() {
                *m = Some(replica.iter().map(|c| c.info()).collect());
            }
        }
        s.metrics.workers_ready.inc();
        tracing::info!(worker = idx, "worker ready");
        loop {
            // Correctors that do not batch across pairs take one job at a time.
            let take = |key: BatchKey| match replica.get(key.corrector) {
                Some(c) if c.batching().across_pairs => s.cfg.max_batch,
                _ => 1,
            };
            let Some(batch) = s.queue.next_batch(&take, s.cfg.batch_delay) else {
                s.ready[idx].store(false, Ordering::SeqCst);
                s.metrics.workers_ready.dec();
                return;
            };
            let picked = Instant::now();
            for e in &batch {
                s.metrics
                    .queue_wait
                    .observe(picked.saturating_duration_since(e.enqueued).as_secs_f64());
            }
            let outcome = catch_unwind(AssertUnwindSafe(|| {
                if let Some(h) = &s.hooks.before_batch {
                    if h(idx, batch.len()) == HookAction::Panic {
                        panic!("injected worker failure");
                    }
                }
                // Every job of a batch has the same key, so the same corrector; submit only
                // queues indices the replica has.
                let which = batch.first().map_or(0, |e| e.key.corrector);
                let corrector = replica
                    .get(which)
                    .ok_or_else(|| crate::Error::Internal(format!("no corrector {which}")))?;
                run_batch(
                    corrector.as_ref(),
                    &batch,
                    s.cfg.max_batch,
                    &s.metrics,
                    &|| s.stopping.load(Ordering::SeqCst),
                )
            }));
            let failure = match outcome {
                Ok(Ok(results)) => {
                    for (e, r) in batch.into_iter().zip(results) {
                        let _ = e.reply.send(r);
                    }
                    continue;
                }
                Ok(Err(e)) => e.to_string(),
                Err(p) => panic_message(p.as_ref()),
            };
            tracing::error!(worker = idx, error = %failure, jobs = batch.len(),
                "batch failed; rebuilding the worker");
            for e in batch {
                let _ = e
                    .reply
                    .send(Err(EngineError::WorkerFailed(failure.clone())));
            }
            s.ready[idx].store(false, Ordering::SeqCst);
            s.metrics.workers_ready.dec();
            s.restarts.fetch_add(1, Ordering::SeqCst);
            s.metrics.worker_restarts.inc();
            drop(replica);
            continue 'replica;
        }
    }
}
