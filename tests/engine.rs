//! The engine's worker loop with a counting stand-in corrector: running jobs stop at the next
//! unit boundary when their requester goes away or their deadline passes, the worker takes the
//! next job at once, and joining the engine stops a running job.

use drsc::engine::{Engine, EngineConfig, EngineError, EngineMetrics, Factory, Hooks, Infer, Job};
use drsc::imageio::Pixels;
use drsc::infer::{Batching, Correct, ModelInfo, Prepared, RsPair, Schedule};
use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tch::{Device, Kind, Tensor};

/// Each unit (a frame) sleeps `unit` and counts itself; frames are black, preparing is free.
struct Slow {
    unit: Duration,
    units_run: Arc<AtomicUsize>,
}

impl Correct for Slow {
    fn info(&self) -> ModelInfo {
        ModelInfo::geometric(Device::Cpu)
    }
    fn device(&self) -> Device {
        Device::Cpu
    }
    fn batching(&self) -> Batching {
        Batching {
            max_units: 1,
            across_pairs: false,
        }
    }
    fn prepare(&self, pair: &RsPair, schedule: &Schedule) -> drsc::Result<Prepared> {
        Ok(Prepared::new(
            pair.size(),
            schedule.len(),
            vec![],
            schedule.times.clone(),
        ))
    }
    fn run(&self, parts: &[(&Prepared, Range<usize>)]) -> drsc::Result<Vec<Tensor>> {
        let mut outs = Vec::new();
        for (p, r) in parts {
            for _ in r.clone() {
                std::thread::sleep(self.unit);
                self.units_run.fetch_add(1, Ordering::SeqCst);
            }
            let (h, w) = (p.size.0 as i64, p.size.1 as i64);
            outs.push(Tensor::zeros(
                [r.len() as i64, 3, h, w],
                (Kind::Float, Device::Cpu),
            ));
        }
        Ok(outs)
    }
    fn assemble(&self, _: &Prepared, outs: &[Tensor], _: &Schedule) -> drsc::Result<Tensor> {
        Ok(Tensor::cat(outs, 0))
    }
}

fn job(frames: usize, deadline: Option<Instant>) -> Job {
    let img = Pixels::from_rgb8(16, 16, vec![100; 16 * 16 * 3]).unwrap();
    Job {
        t2b: img.clone(),
        b2t: img,
        schedule: Schedule::uniform(frames).unwrap(),
        deadline,
        method: None,
        rig_hint: None,
        depth: Default::default(),
        sync_offset: 0.0,
    }
}

fn engine(unit: Duration) -> (Arc<Engine>, Arc<AtomicUsize>, EngineMetrics) {
    let units_run = Arc::new(AtomicUsize::new(0));
    let counter = Arc::clone(&units_run);
    let factory: Factory = Arc::new(move |_| {
        Ok(Box::new(Slow {
            unit,
            units_run: Arc::clone(&counter),
        }) as Box<dyn Correct>)
    });
    let metrics = EngineMetrics::unregistered();
    let cfg = EngineConfig {
        warmup_size: (16, 16),
        ..EngineConfig::default()
    };
    let e = Engine::start(cfg, factory, Hooks::default(), metrics.clone()).unwrap();
    let t0 = Instant::now();
    while !e.health().ready {
        assert!(t0.elapsed() < Duration::from_secs(30), "engine never ready");
        std::thread::sleep(Duration::from_millis(5));
    }
    units_run.store(0, Ordering::SeqCst); // forget the warm-up
    (e, units_run, metrics)
}

fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn a_dropped_request_stops_at_the_next_unit_and_frees_the_worker() {
    let unit = Duration::from_millis(40);
    let (e, units, metrics) = engine(unit);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    // 64 frames: 64 units of 40 ms, 2.6 s of work nobody will read.
    let abandoned = e.submit(job(64, None)).unwrap();
    wait_for("the job to start", || units.load(Ordering::SeqCst) >= 2);
    drop(abandoned); // the client disconnects
    let dropped_at = Instant::now();
    // The worker must take the next job within about one unit.
    let next = e.submit(job(2, None)).unwrap();
    let out = rt.block_on(next).unwrap();
    let free_after = dropped_at.elapsed();
    assert_eq!(out.frames.len(), 2);
    // The rest of the abandoned job would need 62 units (2.5 s); the worker took the next job
    // after at most the unit in progress (a generous bound for a loaded CI machine).
    assert!(
        free_after < unit * 40,
        "the worker was busy {free_after:?} after the disconnect (one unit is {unit:?})"
    );
    assert!(
        units.load(Ordering::SeqCst) < 20,
        "{} units ran",
        units.load(Ordering::SeqCst)
    );
    assert_eq!(metrics.jobs_cancelled.get(), 1);
}

#[test]
fn a_running_job_stops_at_its_deadline() {
    let (e, units, metrics) = engine(Duration::from_millis(30));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let t = e
        .submit(job(64, Some(Instant::now() + Duration::from_millis(150))))
        .unwrap();
    assert_eq!(rt.block_on(t).unwrap_err(), EngineError::DeadlineExceeded);
    assert!(units.load(Ordering::SeqCst) < 20);
    assert_eq!(metrics.jobs_cancelled.get(), 1);
}

#[test]
fn joining_stops_a_running_job_and_every_worker_exits() {
    let (e, units, _) = engine(Duration::from_millis(30));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let t = e.submit(job(64, None)).unwrap();
    let queued = e.submit(job(3, None)).unwrap();
    wait_for("the job to start", || units.load(Ordering::SeqCst) >= 1);
    let t0 = Instant::now();
    assert!(e.join(Duration::from_secs(10)), "workers still running");
    assert!(
        t0.elapsed() < Duration::from_millis(500),
        "{:?}",
        t0.elapsed()
    );
    assert_eq!(rt.block_on(t).unwrap_err(), EngineError::ShuttingDown);
    assert_eq!(rt.block_on(queued).unwrap_err(), EngineError::ShuttingDown);
    assert!(matches!(
        e.submit(job(2, None)),
        Err(EngineError::ShuttingDown)
    ));
}

#[test]
fn default_threads_split_the_available_cores_across_workers() {
    let factory: Factory =
        Arc::new(|_| Ok(Box::new(drsc::infer::Geometric::default()) as Box<dyn Correct>));
    let cfg = EngineConfig {
        workers: 2,
        threads: None,
        warmup_size: (16, 16),
        ..EngineConfig::default()
    };
    let e = Engine::start(
        cfg,
        factory,
        Hooks::default(),
        EngineMetrics::unregistered(),
    )
    .unwrap();
    let cores = drsc::threads::available_cores();
    assert_eq!(
        e.info().threads_per_worker,
        Some(drsc::threads::per_worker(cores, 2))
    );
    assert!(e.join(Duration::from_secs(30)));
}
