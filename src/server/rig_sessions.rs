//! Rig sessions of REST clients: `POST /v1/correct?session=ID` pools the rig's misalignment
//! over the successive requests that name the same session, as a WebSocket stream pools it
//! over its pairs ([`crate::geometric::RigTracker`]).
//!
//! A REST request has no stream of its own, so without a session each pair measures the rig
//! alone. The store is bounded: at most [`CAPACITY`] sessions, each forgotten after
//! [`IDLE`] without a request; a new session over the limit replaces the one used longest ago.
//! Sessions hold a few kilobytes of measurements, never images. The id is the client's
//! choice: one that another client could guess lets it feed that session's pool, so clients
//! that share a server should pick unguessable ids (a UUID). With API keys, sessions are kept
//! per key.

use super::ApiError;
use crate::geometric::align::Misalignment;
use crate::geometric::{RigReport, RigTracker};
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Sessions kept at once.
pub const CAPACITY: usize = 4096;
/// A session without a request for this long is forgotten.
pub const IDLE: Duration = Duration::from_secs(15 * 60);
/// Longest session id.
pub const MAX_ID: usize = 128;

/// The pooled rig misalignment of each open REST session.
#[derive(Debug)]
pub struct RigSessions {
    map: Mutex<HashMap<String, Entry>>,
    capacity: usize,
    idle: Duration,
}

#[derive(Debug)]
struct Entry {
    tracker: RigTracker,
    used: Instant,
}

impl Default for RigSessions {
    fn default() -> Self {
        Self::new(CAPACITY, IDLE)
    }
}

impl RigSessions {
    /// A store of at most `capacity` sessions, each forgotten after `idle` without a request.
    pub fn new(capacity: usize, idle: Duration) -> Self {
        Self {
            map: Mutex::new(HashMap::new()),
            capacity: capacity.max(1),
            idle,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Entry>> {
        // A panic while holding the lock leaves only measurements behind: keep using them.
        self.map.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The misalignment pooled over the session's pairs so far, for its next pair
    /// ([`RigTracker::hint`]); `None` for a new, forgotten or not yet confident session.
    pub fn hint(&self, id: &str) -> Option<Misalignment> {
        let mut map = self.lock();
        let e = map.get_mut(id)?;
        if e.used.elapsed() > self.idle {
            map.remove(id);
            return None;
        }
        e.used = Instant::now();
        e.tracker.hint()
    }

    /// Adds a corrected pair's report to the session (opening it if new).
    pub fn record(&self, id: &str, report: &RigReport) {
        let mut map = self.lock();
        let now = Instant::now();
        if !map.contains_key(id) && map.len() >= self.capacity {
            let idle = self.idle;
            map.retain(|_, e| now.duration_since(e.used) <= idle);
            if map.len() >= self.capacity {
                let oldest = map
                    .iter()
                    .min_by_key(|(_, e)| e.used)
                    .map(|(k, _)| k.clone());
                if let Some(k) = oldest {
                    map.remove(&k);
                }
            }
        }
        let e = map.entry(id.to_string()).or_insert_with(|| Entry {
            tracker: RigTracker::new(),
            used: now,
        });
        e.used = now;
        e.tracker.record(report);
    }

    /// Sessions held.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    /// Whether no session is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Checks a client's session id: 1 to [`MAX_ID`] characters of `A–Z a–z 0–9 - _ . :`.
///
/// # Errors
/// 400 `bad_request` naming the problem.
pub fn parse_session(v: &str) -> Result<String, ApiError> {
    let ok = |c: char| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | ':');
    if v.is_empty() || v.len() > MAX_ID || !v.chars().all(ok) {
        return Err(ApiError::bad_request(format!(
            "session: expected 1 to {MAX_ID} characters of A-Z a-z 0-9 - _ . : (got {} \
             characters{})",
            v.chars().count(),
            if v.chars().all(ok) {
                ""
            } else {
                ", some of them not allowed"
            }
        )));
    }
    Ok(v.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometric::align::Measurement;

    /// A report whose pair measured a 1-px shift of b2t (standard error 0.02 px) and whose
    /// image check confirmed it.
    fn shifted() -> RigReport {
        RigReport {
            applied: None,
            pooled: false,
            measured: Some(Measurement {
                value: [1.0, 0.0, 0.0, 0.0],
                se: [0.02, 0.02, 1e-4, 1e-4],
                centre: (127.5, 127.5),
            }),
            check: Some(0.3),
        }
    }

    #[test]
    fn a_session_pools_its_pairs_and_others_do_not_see_it() {
        let s = RigSessions::default();
        assert_eq!(s.hint("a"), None);
        for _ in 0..3 {
            s.record("a", &shifted());
        }
        let h = s.hint("a").expect("a hint after three confirmed pairs");
        assert!((h.tx - 1.0).abs() < 0.05, "{h:?}");
        assert_eq!(s.hint("b"), None);
        assert_eq!(s.len(), 1);
    }

    #[test]
    fn the_store_stays_bounded_and_forgets_idle_sessions() {
        let s = RigSessions::new(2, Duration::from_secs(3600));
        for id in ["a", "b", "c"] {
            s.record(id, &shifted());
            std::thread::sleep(Duration::from_millis(2));
        }
        assert_eq!(s.len(), 2);
        // The session used longest ago made room.
        let map = s.lock();
        assert!(!map.contains_key("a") && map.contains_key("c"));
        drop(map);
        let s = RigSessions::new(8, Duration::ZERO);
        for _ in 0..3 {
            s.record("a", &shifted());
        }
        std::thread::sleep(Duration::from_millis(2));
        assert_eq!(s.hint("a"), None, "an idle session is forgotten");
        assert!(s.is_empty());
    }

    #[test]
    fn session_ids_are_checked() {
        assert_eq!(parse_session("rig-1_a.b:c").unwrap(), "rig-1_a.b:c");
        for bad in ["", "a b", "é", &"x".repeat(MAX_ID + 1)] {
            let e = parse_session(bad).unwrap_err();
            assert_eq!(e.code, "bad_request", "{bad:?}");
            assert!(e.message.contains("session"), "{}", e.message);
        }
    }
}
