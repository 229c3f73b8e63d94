//! A fake [`Infer`]: no model, no libtorch work. Each job is answered on its own thread, after
//! an optional [`Gate`], with frames whose every byte is `round(255·t)` for the frame's time,
//! so tests of the server's own logic (admission, sessions, flow control) run fast and can
//! check which frame went where.

use super::server::Gate;
use drsc::engine::{EngineError, EngineInfo, Health, Infer, Job, Output, Ticket, Timing};
use drsc::infer::ModelInfo;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

#[derive(Default)]
pub struct FakeEngine {
    /// Jobs wait here before they are answered while it is closed.
    pub gate: Gate,
    /// Jobs submitted so far.
    pub submitted: AtomicUsize,
    closed: AtomicBool,
}

/// The byte value of every pixel of a fake frame at time `t`.
pub fn fake_value(t: f64) -> u8 {
    (255.0 * t).round() as u8
}

impl Infer for FakeEngine {
    fn submit(&self, job: Job) -> Result<Ticket, EngineError> {
        if self.closed.load(Ordering::SeqCst) {
            return Err(EngineError::ShuttingDown);
        }
        self.submitted.fetch_add(1, Ordering::SeqCst);
        let (tx, rx) = tokio::sync::oneshot::channel();
        let gate = self.gate.clone();
        std::thread::spawn(move || {
            gate.pass();
            let (w, h) = (job.t2b.width, job.t2b.height);
            let times = job.schedule.times.clone();
            let frames = times
                .iter()
                .map(|&t| vec![fake_value(t); w * h * 3])
                .collect();
            let _ = tx.send(Ok(Output {
                width: w,
                height: h,
                frames,
                depth: Default::default(),
                times,
                timing: Timing::default(),
                rig: Default::default(),
            }));
        });
        Ok(Ticket::new(rx, None))
    }

    fn health(&self) -> Health {
        let closed = self.closed.load(Ordering::SeqCst);
        Health {
            ready: !closed,
            accepting: !closed,
            workers: 1,
            workers_ready: 1,
            queue_depth: 0,
            queue_capacity: 64,
            restarts: 0,
            closed,
        }
    }

    fn info(&self) -> EngineInfo {
        EngineInfo {
            model: Some(ModelInfo::geometric(tch::Device::Cpu)),
            methods: vec![ModelInfo::geometric(tch::Device::Cpu)],
            workers: 1,
            threads_per_worker: None,
            max_batch: 1,
            batch_delay_ms: 0.0,
            queue_capacity: 64,
        }
    }

    fn close(&self) {
        self.closed.store(true, Ordering::SeqCst);
    }

    fn drain(&self, _timeout: Duration) -> bool {
        true
    }
}
