//! A stream's trigger offset estimated on its own pairs (`Config.estimate_sync_offset`): the
//! session keeps every [`STRIDE`]-th pair as received and, from [`FIRST`] kept pairs on and
//! again after every [`FIRST`] more, runs the trigger offset's estimate ([`SyncPairs`]) on all of them
//! on the blocking pool (one thread, so the engine's workers keep their cores). The first
//! confident estimate is adopted for the pairs that start after it; after [`MAX_PAIRS`] pairs
//! without one, the stream keeps the offset it had. A stream that ends first gets the outcome
//! of one last estimate on what it kept ([`SyncProbe::finish`]).

use crate::rig::{Rig, SyncEstimate, SyncPairs};
use axum::body::Bytes;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use tokio::task::JoinHandle;

/// Every this-many-th pair is kept (consecutive pairs of a live stream move alike).
pub const STRIDE: u64 = 2;
/// Kept pairs before the first estimate, and between two estimates.
pub const FIRST: usize = 6;
/// Kept pairs at most: with this many and no confident estimate, the probe gives up.
pub const MAX_PAIRS: usize = 24;
/// Encoded bytes kept at most (the pairs as received), and no more than a quarter of the
/// session's byte budget ([`SyncProbe::new`]).
pub const MAX_BYTES: usize = 32 << 20;

/// How a probe ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The estimate (readouts, rounded to 0.001), when one was made.
    pub offset: Option<f64>,
    /// Whether the stream adopts it.
    pub adopted: bool,
    pub pairs: usize,
    pub spread: f64,
    pub message: String,
}

type Job = JoinHandle<Result<SyncEstimate, String>>;

/// The probe of one stream.
pub struct SyncProbe {
    rig: Option<Arc<Rig>>,
    max_bytes: usize,
    offered: u64,
    kept: Vec<(Bytes, Bytes)>,
    bytes: usize,
    /// Kept pairs when the last estimate started.
    tried_at: usize,
    job: Option<Job>,
    /// The outcome has been given (or nothing is left to estimate).
    done: bool,
    /// The stream has ended: the next estimate's outcome is final, confident or not.
    ending: bool,
    /// What the last estimate that did not tell found.
    last: Option<Result<SyncEstimate, String>>,
}

impl SyncProbe {
    /// A probe whose b2t images are aligned by `rig` before the estimate (with a rig, its
    /// residual shift is held at zero: it was calibrated), keeping at most [`MAX_BYTES`] and a
    /// quarter of `session_bytes` (the session's budget, `--ws-max-session-mb`).
    pub fn new(rig: Option<Arc<Rig>>, session_bytes: usize) -> Self {
        Self {
            rig,
            max_bytes: MAX_BYTES.min(session_bytes / 4),
            offered: 0,
            kept: Vec::new(),
            bytes: 0,
            tried_at: 0,
            job: None,
            done: false,
            ending: false,
            last: None,
        }
    }

    /// Whether the session should keep polling: an estimate runs, or the stream has ended and
    /// the outcome is still to be given.
    pub fn pending(&self) -> bool {
        self.job.is_some() || (self.ending && !self.done)
    }

    /// The stream has ended (End, or the server is shutting down), or no more pairs can be
    /// kept: estimates once more on the pairs kept since the last estimate (after the running
    /// one), and makes the next outcome final.
    pub fn finish(&mut self) {
        if self.done || self.ending {
            return;
        }
        self.ending = true;
        if self.job.is_none() && self.kept.len() > self.tried_at {
            self.start();
        }
    }

    /// Offers a pair as it starts (the encoded images, shared, not copied); may start an
    /// estimate.
    pub fn offer(&mut self, t2b: &Bytes, b2t: &Bytes) {
        if self.done {
            return;
        }
        self.offered += 1;
        let n = t2b.len() + b2t.len();
        if (self.offered - 1) % STRIDE != 0 {
            return;
        }
        if self.bytes + n > self.max_bytes {
            // No room for more: the next outcome is the last.
            self.finish();
            return;
        }
        self.kept.push((t2b.clone(), b2t.clone()));
        self.bytes += n;
        if self.kept.len() >= MAX_PAIRS {
            self.finish();
        } else if self.job.is_none() && self.kept.len() >= self.tried_at + FIRST {
            self.start();
        }
    }

    fn start(&mut self) {
        self.tried_at = self.kept.len();
        let (pairs, rig) = (self.kept.clone(), self.rig.clone());
        self.job = Some(tokio::task::spawn_blocking(move || {
            let t0 = std::time::Instant::now();
            let r = estimate_on(&pairs, rig.as_deref());
            tracing::debug!(
                pairs = pairs.len(),
                secs = t0.elapsed().as_secs_f64(),
                tells = r.as_ref().is_ok_and(SyncEstimate::tells),
                "stream: trigger offset estimated"
            );
            r
        }));
    }

    /// The outcome once the probe has finished (adopted, given up, or failed); `Pending` while
    /// an estimate runs or more pairs are needed (no waker is kept then: the session polls the
    /// probe whenever it polls its pairs).
    pub fn poll_outcome(&mut self, cx: &mut Context<'_>) -> Poll<Outcome> {
        if self.done {
            return Poll::Pending;
        }
        let r = match self.job.as_mut() {
            Some(job) => match Pin::new(job).poll(cx) {
                Poll::Pending => return Poll::Pending,
                Poll::Ready(r) => {
                    self.job = None;
                    r.unwrap_or_else(|e| Err(format!("the estimate stopped: {e}")))
                }
            },
            None if self.ending => match self.last.take() {
                Some(r) => r,
                None => Err(format!(
                    "the stream ended after {} pairs, too few to estimate on",
                    self.offered
                )),
            },
            None => return Poll::Pending,
        };
        // Final once the stream has ended and nothing kept is left unestimated.
        let last = self.ending && self.kept.len() == self.tried_at;
        let outcome = match r {
            Ok(e) if e.tells() => Outcome {
                offset: Some(e.rounded()),
                adopted: true,
                pairs: e.pairs,
                spread: e.spread,
                message: format!(
                    "trigger offset {:.3} readouts estimated on {} pairs (fit cost {:.3} against \
                     {:.3} for cameras that start together)",
                    e.rounded(),
                    e.pairs,
                    e.cost,
                    e.cost_at_zero
                ),
            },
            Ok(e) if last => Outcome {
                offset: Some(e.rounded()),
                adopted: false,
                pairs: e.pairs,
                spread: e.spread,
                message: format!(
                    "{} pairs cannot tell the trigger offset (sharpness {:.3}, at least 0.02 \
                     needed: too little or too uniform motion); keeping the stream's",
                    e.pairs, e.spread
                ),
            },
            Err(m) if last => Outcome {
                offset: None,
                adopted: false,
                pairs: 0,
                spread: 0.0,
                message: format!("the trigger offset could not be estimated: {m}"),
            },
            // Not yet: more pairs (or, once the stream has ended, what it kept since).
            r => {
                self.last = Some(r);
                let fresh = self.kept.len() - self.tried_at;
                if fresh >= FIRST || (self.ending && fresh > 0) {
                    self.start();
                }
                return Poll::Pending;
            }
        };
        self.done = true;
        self.kept = Vec::new();
        Poll::Ready(outcome)
    }
}

/// Decodes the kept pairs, aligns b2t by `rig`, and estimates on one thread. A pair that does
/// not decode, or whose views differ in size or from the first pair's, is left out (the engine
/// refuses it on its own); only when none is left is that the error.
fn estimate_on(pairs: &[(Bytes, Bytes)], rig: Option<&Rig>) -> Result<SyncEstimate, String> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|_| "drsc-sync".into())
        .build()
        .map_err(|e| e.to_string())?;
    pool.install(|| {
        let _g = tch::no_grad_guard();
        // One decoded pair at a time: each is reduced as it is added.
        let mut sync = SyncPairs::new();
        let mut size = None;
        let mut first_error = None;
        for (i, (a, b)) in pairs.iter().enumerate() {
            let mut add = || -> Result<(), String> {
                let decode = |bytes: &[u8], what| {
                    crate::imageio::decode_pixels(bytes, what).map_err(|e| e.to_string())
                };
                let (a, mut b) = (decode(a, "t2b")?, decode(b, "b2t")?);
                let s = (a.width, a.height);
                if (b.width, b.height) != s || size.is_some_and(|z| z != s) {
                    return Err("its size differs from the stream's".into());
                }
                if let Some(r) = rig {
                    b = r.apply_pixels(&b).map_err(|e| e.to_string())?;
                }
                size = Some(s);
                sync.add(&a.to_tensor(), &b.to_tensor())
                    .map_err(|e| e.to_string())
            };
            if let Err(e) = add() {
                first_error.get_or_insert(format!("pair {i} of those kept: {e}"));
            }
        }
        if sync.is_empty() {
            let why = first_error.unwrap_or_default();
            return Err(format!(
                "none of the {} kept pairs can be used ({why})",
                pairs.len()
            ));
        }
        sync.estimate(rig.is_some()).map_err(|e| e.to_string())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The outcome once it is given (the probe's jobs run on the blocking pool).
    async fn outcome(p: &mut SyncProbe) -> Outcome {
        tokio::time::timeout(
            std::time::Duration::from_secs(30),
            std::future::poll_fn(|cx| p.poll_outcome(cx)),
        )
        .await
        .expect("an outcome within 30 s")
    }

    fn junk(n: usize) -> Bytes {
        Bytes::from(vec![7u8; n])
    }

    /// Every second pair is kept; the sixth kept one starts an estimate, whose failure (pairs
    /// that do not decode) is not final while the stream goes on; the stream's end makes it so,
    /// naming the problem, and nothing is estimated after that.
    #[tokio::test]
    async fn keeps_every_second_pair_and_gives_a_final_outcome_at_the_end() {
        let mut p = SyncProbe::new(None, usize::MAX);
        for _ in 0..2 * FIRST - 1 {
            p.offer(&junk(10), &junk(10));
        }
        assert_eq!(p.kept.len(), FIRST);
        assert!(p.pending(), "the sixth kept pair starts an estimate");
        // Not final: the job ends with nothing said.
        for _ in 0..3000 {
            let polled = std::future::poll_fn(|cx| Poll::Ready(p.poll_outcome(cx))).await;
            assert!(polled.is_pending(), "{polled:?}");
            if !p.pending() {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
        assert!(!p.pending());
        p.finish();
        let o = outcome(&mut p).await;
        assert!(!o.adopted && o.offset.is_none(), "{o:?}");
        assert!(o.message.contains("could not be estimated"), "{o:?}");
        assert!(
            o.message.contains("none of the 6 kept pairs") && o.message.contains("pair 0 of"),
            "{o:?}"
        );
        p.offer(&junk(10), &junk(10));
        assert!(!p.pending() && p.kept.is_empty());
    }

    /// A stream that ends before its first kept pair says so; one whose pairs outgrow the byte
    /// budget stops keeping them and estimates on what it has.
    #[tokio::test]
    async fn an_early_end_and_the_byte_budget_are_final() {
        let mut p = SyncProbe::new(None, usize::MAX);
        p.finish();
        let o = outcome(&mut p).await;
        assert!(o.message.contains("too few"), "{o:?}");

        let mut p = SyncProbe::new(None, usize::MAX);
        let big = junk(MAX_BYTES / 5);
        for _ in 0..10 {
            p.offer(&big, &big);
        }
        assert!(p.kept.len() < FIRST, "{}", p.kept.len());
        assert!(p.pending(), "over the budget: the last estimate runs");
        let o = outcome(&mut p).await;
        assert!(!o.adopted, "{o:?}");
        // A small session budget bounds it further: a quarter of it.
        let mut p = SyncProbe::new(None, 400);
        for _ in 0..6 {
            p.offer(&junk(20), &junk(20));
        }
        assert_eq!(p.kept.len(), 2, "100 bytes: two pairs of 40");
        assert!(p.pending());
    }
}
