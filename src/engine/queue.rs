//! The bounded job queue shared by the workers, and [`Ticket`], the caller's handle on a job.
//!
//! A `std::sync::Mutex` + `Condvar` suffices: workers are OS threads that block on the condvar,
//! and the async side only pushes or removes entries (never waits while holding the lock).

use super::batching::BatchKey;
use super::stats::EngineMetrics;
use super::{EngineError, Job, Output};
use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, Weak};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// The reply channel of a job.
pub(crate) type Reply = oneshot::Sender<Result<Output, EngineError>>;

/// A queued job.
#[derive(Debug)]
pub(crate) struct Entry {
    pub id: u64,
    /// Jobs with the same key can share a run: see [`BatchKey`].
    pub key: BatchKey,
    /// Network calls of the job.
    pub calls: usize,
    pub job: Job,
    pub reply: Reply,
    pub enqueued: Instant,
}

impl Entry {
    /// Why this job should stop now (`None`: keep going): its ticket was dropped (the
    /// requester went away) or its deadline passed.
    pub fn stop_reason(&self, now: Instant) -> Option<EngineError> {
        if self.reply.is_closed() {
            Some(EngineError::Cancelled)
        } else if self.job.deadline.is_some_and(|d| d <= now) {
            Some(EngineError::DeadlineExceeded)
        } else {
            None
        }
    }
}

#[derive(Debug, Default)]
struct State {
    q: VecDeque<Entry>,
    closed: bool,
    next_id: u64,
}

/// FIFO of at most `capacity` jobs.
#[derive(Debug)]
pub(crate) struct Queue {
    state: Mutex<State>,
    cv: Condvar,
    pub capacity: usize,
    metrics: EngineMetrics,
}

impl Queue {
    pub fn new(capacity: usize, metrics: EngineMetrics) -> Self {
        Self {
            state: Mutex::new(State::default()),
            cv: Condvar::new(),
            capacity: capacity.max(1),
            metrics,
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A worker that panicked while holding the lock leaves a consistent VecDeque behind
        // (we never panic mid-update), so poisoning is ignored.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Appends a job and returns its ticket.
    pub fn push(
        self: &Arc<Self>,
        key: BatchKey,
        calls: usize,
        job: Job,
    ) -> Result<Ticket, EngineError> {
        let (tx, rx) = oneshot::channel();
        let mut st = self.lock();
        if st.closed {
            return Err(EngineError::ShuttingDown);
        }
        if st.q.len() >= self.capacity {
            return Err(EngineError::QueueFull {
                capacity: self.capacity,
            });
        }
        let id = st.next_id;
        st.next_id += 1;
        st.q.push_back(Entry {
            id,
            key,
            calls,
            job,
            reply: tx,
            enqueued: Instant::now(),
        });
        self.metrics.queue_depth.set(st.q.len() as i64);
        drop(st);
        self.cv.notify_all();
        let weak: Weak<Queue> = Arc::downgrade(self);
        Ok(Ticket::new(
            rx,
            Some(Box::new(move || {
                weak.upgrade().is_some_and(|q| q.remove(id))
            })),
        ))
    }

    /// Removes a queued job (the caller went away). True if it was still queued.
    pub fn remove(&self, id: u64) -> bool {
        let mut st = self.lock();
        let before = st.q.len();
        st.q.retain(|e| e.id != id);
        let removed = st.q.len() != before;
        self.metrics.queue_depth.set(st.q.len() as i64);
        removed
    }

    pub fn len(&self) -> usize {
        self.lock().q.len()
    }

    pub fn is_closed(&self) -> bool {
        self.lock().closed
    }

    /// No more pushes; workers drain what is queued, then [`Queue::next_batch`] returns `None`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.cv.notify_all();
    }

    /// Empties the queue, answering every job with `err`.
    pub fn fail_all(&self, err: EngineError) {
        let drained: Vec<Entry> = {
            let mut st = self.lock();
            let v = st.q.drain(..).collect();
            self.metrics.queue_depth.set(0);
            v
        };
        for e in drained {
            let _ = e.reply.send(Err(err.clone()));
        }
    }

    /// Blocks until a batch is due and takes it: the oldest job plus later jobs of the same
    /// key, up to `max_calls(key)` network calls, once that many are waiting or the oldest job
    /// has waited `delay` (the Triton rule: preferred batch size, max queue delay). Jobs past
    /// their deadline are answered and skipped. `None` once the queue is closed and empty.
    pub fn next_batch(
        &self,
        max_calls: &dyn Fn(BatchKey) -> usize,
        delay: Duration,
    ) -> Option<Vec<Entry>> {
        let mut st = self.lock();
        loop {
            self.expire(&mut st);
            let Some(first) = st.q.front() else {
                if st.closed {
                    return None;
                }
                st = self.cv.wait(st).unwrap_or_else(|p| p.into_inner());
                continue;
            };
            let key = first.key;
            let max_calls = max_calls(key).max(1);
            let due = first.enqueued + delay;
            let waiting: usize = st.q.iter().filter(|e| e.key == key).map(|e| e.calls).sum();
            let now = Instant::now();
            if waiting >= max_calls || now >= due || st.closed {
                let taken = take_batch(&mut st.q, key, max_calls);
                self.metrics.queue_depth.set(st.q.len() as i64);
                return Some(taken);
            }
            st = self
                .cv
                .wait_timeout(st, due - now)
                .map(|(g, _)| g)
                .unwrap_or_else(|p| p.into_inner().0);
        }
    }

    fn expire(&self, st: &mut State) {
        let now = Instant::now();
        if !st
            .q
            .iter()
            .any(|e| e.job.deadline.is_some_and(|d| d <= now))
        {
            return;
        }
        let (late, keep): (Vec<Entry>, Vec<Entry>) =
            st.q.drain(..)
                .partition(|e| e.job.deadline.is_some_and(|d| d <= now));
        st.q = keep.into();
        self.metrics.queue_depth.set(st.q.len() as i64);
        for e in late {
            let _ = e.reply.send(Err(EngineError::DeadlineExceeded));
        }
    }
}

/// Takes the first job and following jobs with the same key while the batch has room.
fn take_batch(q: &mut VecDeque<Entry>, key: BatchKey, max_calls: usize) -> Vec<Entry> {
    let mut taken = Vec::new();
    let mut calls = 0;
    let mut i = 0;
    while i < q.len() {
        if calls >= max_calls {
            break;
        }
        if q[i].key == key {
            if let Some(e) = q.remove(i) {
                calls += e.calls;
                taken.push(e);
            }
        } else {
            i += 1;
        }
    }
    taken
}

/// The caller's handle on a submitted job: a future of its result. Dropping a ticket whose job
/// is still queued removes the job (a client that disconnects frees its queued work).
pub struct Ticket {
    rx: oneshot::Receiver<Result<Output, EngineError>>,
    cancel: Option<Box<dyn FnOnce() -> bool + Send>>,
}

impl std::fmt::Debug for Ticket {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ticket")
            .field("pending", &self.cancel.is_some())
            .finish()
    }
}

impl Ticket {
    /// A ticket over a reply channel; `cancel` removes the job if it has not started and says
    /// whether it did (engines without a queue pass `None`).
    pub fn new(
        rx: oneshot::Receiver<Result<Output, EngineError>>,
        cancel: Option<Box<dyn FnOnce() -> bool + Send>>,
    ) -> Self {
        Self { rx, cancel }
    }

    /// Removes the job from the queue if no worker has taken it yet. True if it was removed;
    /// callers then drop the ticket.
    pub fn cancel(&mut self) -> bool {
        self.cancel.take().is_some_and(|c| c())
    }
}

impl Future for Ticket {
    type Output = Result<Output, EngineError>;

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        match Pin::new(&mut self.rx).poll(cx) {
            Poll::Ready(r) => {
                self.cancel = None;
                Poll::Ready(r.unwrap_or_else(|_| {
                    Err(EngineError::WorkerFailed(
                        "the job was dropped by the engine".into(),
                    ))
                }))
            }
            Poll::Pending => Poll::Pending,
        }
    }
}

impl Drop for Ticket {
    /// A queued job is removed; a running one sees its reply channel closed and stops at its
    /// next unit boundary (`Entry::stop_reason`).
    fn drop(&mut self) {
        if let Some(c) = self.cancel.take() {
            c();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imageio::Pixels;
    use crate::schedule::Schedule;

    fn key(h: i64, w: i64) -> BatchKey {
        BatchKey {
            corrector: 0,
            size: (h, w),
        }
    }

    fn job(n: usize) -> Job {
        let img = Pixels::from_rgb8(8, 8, vec![0; 3 * 64]).unwrap();
        Job {
            t2b: img.clone(),
            b2t: img,
            schedule: Schedule::uniform(n).unwrap(),
            deadline: None,
            method: None,
            rig_hint: None,
            depth: Default::default(),
            sync_offset: 0.0,
        }
    }

    #[test]
    fn bounded_cancellable_and_batched_by_size() {
        let q = Arc::new(Queue::new(3, EngineMetrics::unregistered()));
        let a = q.push(key(32, 32), 2, job(4)).unwrap();
        let b = q.push(key(64, 32), 1, job(3)).unwrap();
        let c = q.push(key(32, 32), 2, job(4)).unwrap();
        assert_eq!(
            q.push(key(32, 32), 1, job(3)).unwrap_err(),
            EngineError::QueueFull { capacity: 3 }
        );
        drop(b); // the client went away: its slot is free at once
        assert_eq!(q.len(), 2);
        let _d = q.push(key(64, 32), 1, job(3)).unwrap();
        // The oldest job and the next of the same size share a batch; the other size waits.
        let batch = q.next_batch(&|_| 4, Duration::ZERO).unwrap();
        assert_eq!(
            batch.iter().map(|e| e.key).collect::<Vec<_>>(),
            vec![key(32, 32); 2]
        );
        assert_eq!(q.len(), 1);
        drop((a, c));
        q.close();
        assert!(q.push(key(32, 32), 1, job(3)).is_err());
        assert_eq!(
            q.next_batch(&|_| 4, Duration::ZERO).unwrap()[0].key,
            key(64, 32)
        );
        assert!(q.next_batch(&|_| 4, Duration::ZERO).is_none());
    }

    #[test]
    fn a_dropped_ticket_flags_its_running_job() {
        let q = Arc::new(Queue::new(2, EngineMetrics::unregistered()));
        let t = q.push(key(32, 32), 1, job(3)).unwrap();
        let batch = q.next_batch(&|_| 1, Duration::ZERO).unwrap();
        assert_eq!(batch[0].stop_reason(Instant::now()), None);
        drop(t); // the client went away while a worker runs the job
        assert_eq!(
            batch[0].stop_reason(Instant::now()),
            Some(EngineError::Cancelled)
        );
    }

    #[test]
    fn expired_jobs_are_answered_not_run() {
        let q = Arc::new(Queue::new(4, EngineMetrics::unregistered()));
        let mut late = job(3);
        late.deadline = Some(Instant::now());
        let mut t = q.push(key(32, 32), 1, late).unwrap();
        q.close();
        assert!(q.next_batch(&|_| 1, Duration::ZERO).is_none());
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .unwrap();
        assert_eq!(
            rt.block_on(&mut t).unwrap_err(),
            EngineError::DeadlineExceeded
        );
    }
}
