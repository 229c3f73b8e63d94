//! Engine metrics (Prometheus). Names are part of the deployment contract.

use prometheus::{Histogram, HistogramOpts, IntCounter, IntGauge, Registry};

/// Handles to the engine's metrics; cheap to clone.
#[derive(Debug, Clone)]
pub struct EngineMetrics {
    /// `drsc_queue_depth`: jobs waiting for a worker.
    pub queue_depth: IntGauge,
    /// `drsc_queue_wait_seconds`: enqueue → picked up.
    pub queue_wait: Histogram,
    /// `drsc_batch_size`: network calls per forward batch.
    pub batch_size: Histogram,
    /// `drsc_network_call_seconds`: time of one forward batch.
    pub network_call: Histogram,
    /// `drsc_gs_frames_total`: GS frames produced.
    pub gs_frames: IntCounter,
    /// `drsc_worker_restarts_total`: workers rebuilt after a failure.
    pub worker_restarts: IntCounter,
    /// `drsc_workers_ready`: workers with a loaded, warmed-up model.
    pub workers_ready: IntGauge,
    /// `drsc_jobs_cancelled_total`: running jobs stopped at a unit boundary because their
    /// requester went away, their deadline passed or the server stopped.
    pub jobs_cancelled: IntCounter,
}

fn latency_buckets() -> Vec<f64> {
    vec![
        0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
    ]
}

impl EngineMetrics {
    /// Creates the metrics and registers them in `registry`.
    ///
    /// # Errors
    /// When a metric of the same name is already registered there.
    pub fn register(registry: &Registry) -> prometheus::Result<Self> {
        let m = Self::unregistered();
        registry.register(Box::new(m.queue_depth.clone()))?;
        registry.register(Box::new(m.queue_wait.clone()))?;
        registry.register(Box::new(m.batch_size.clone()))?;
        registry.register(Box::new(m.network_call.clone()))?;
        registry.register(Box::new(m.gs_frames.clone()))?;
        registry.register(Box::new(m.worker_restarts.clone()))?;
        registry.register(Box::new(m.workers_ready.clone()))?;
        registry.register(Box::new(m.jobs_cancelled.clone()))?;
        Ok(m)
    }

    /// Metrics that no registry exports (library use, tests).
    pub fn unregistered() -> Self {
        // The options below are static and valid, so construction cannot fail.
        let gauge = |n: &str, h: &str| IntGauge::new(n, h).expect("valid gauge");
        let counter = |n: &str, h: &str| IntCounter::new(n, h).expect("valid counter");
        let hist = |n: &str, h: &str, b: Vec<f64>| {
            Histogram::with_opts(HistogramOpts::new(n, h).buckets(b)).expect("valid histogram")
        };
        Self {
            queue_depth: gauge("drsc_queue_depth", "Jobs waiting for a worker"),
            queue_wait: hist(
                "drsc_queue_wait_seconds",
                "Time from enqueue until a worker picks the job up",
                latency_buckets(),
            ),
            batch_size: hist(
                "drsc_batch_size",
                "Network calls per forward batch",
                vec![1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0],
            ),
            network_call: hist(
                "drsc_network_call_seconds",
                "Duration of one forward batch of network calls",
                latency_buckets(),
            ),
            gs_frames: counter("drsc_gs_frames_total", "GS frames produced"),
            worker_restarts: counter(
                "drsc_worker_restarts_total",
                "Workers rebuilt after a failure",
            ),
            workers_ready: gauge(
                "drsc_workers_ready",
                "Workers with a loaded and warmed-up model",
            ),
            jobs_cancelled: counter(
                "drsc_jobs_cancelled_total",
                "Running jobs stopped early: requester gone, deadline passed or shutdown",
            ),
        }
    }
}
