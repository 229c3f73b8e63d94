//! The one admission path for a pair, shared by `POST /v1/correct` and the WebSocket stream:
//! probe both images (format and dimensions from the headers, the pixel limit: no
//! decompression bombs), match their sizes (and the stream's size), check the network's size
//! rules and the frame limit, build the schedule, reserve the pair's pixels in the server-wide
//! [`PixelBudget`], decode (on the blocking pool) and submit to the engine. Every refusal is
//! an [`ApiError`]: REST sends it as the HTTP response, the stream as an `Error` message with
//! the same code and message.

use super::{ApiError, AppState};
use crate::engine::{Job, Ticket};
use crate::geometric::align::Misalignment;
use crate::imageio;
use crate::pair::check_size;
use crate::rig::Rig;
use crate::timing::TimingSpec;
use axum::body::Bytes;
use axum::http::StatusCode;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One pair as a client sent it.
#[derive(Debug, Clone)]
pub struct Submission {
    /// The encoded t2b and b2t images (PNG, JPEG, TIFF, BMP or WebP).
    pub t2b: Bytes,
    pub b2t: Bytes,
    pub timing: TimingSpec,
    /// Size `(W, H)` the pair must have (a stream keeps the size of its first pair).
    pub expect_size: Option<(usize, usize)>,
    /// After this instant the work is useless.
    pub deadline: Instant,
    /// The corrector by method (`None`: the server's primary one).
    pub method: Option<String>,
    /// The rig calibration to align b2t with (already resolved against the server's `--rig`).
    pub rig: Option<Arc<Rig>>,
    /// The stream's pooled rig misalignment ([`crate::geometric::RigTracker::hint`]).
    pub rig_hint: Option<Misalignment>,
    /// Bits per sample of the frames.
    pub depth: imageio::Depth,
    /// The cameras' trigger offset in readouts, already resolved against the rig's
    /// ([`super::options::resolve_sync_offset`]).
    pub sync_offset: f64,
}

/// A pair handed to the engine.
#[derive(Debug)]
pub struct Admitted {
    /// The frames, when the engine has them.
    pub ticket: Ticket,
    /// `(W, H)` of the pair.
    pub size: (usize, usize),
    /// Frames the pair will produce.
    pub frames: usize,
    /// Decoding both images.
    pub decode_time: Duration,
    /// The pair's share of the pixel budget; hold it until the answer is encoded.
    pub permit: PixelPermit,
}

/// Server-wide count of pixels held by admitted pairs, bounded by `--max-inflight-pixels`.
#[derive(Debug)]
pub struct PixelBudget {
    limit: usize,
    used: Arc<AtomicUsize>,
}

/// Pixels reserved in a [`PixelBudget`]; given back when dropped.
#[derive(Debug)]
pub struct PixelPermit {
    n: usize,
    used: Arc<AtomicUsize>,
}

impl Drop for PixelPermit {
    fn drop(&mut self) {
        self.used.fetch_sub(self.n, Ordering::SeqCst);
    }
}

impl PixelBudget {
    pub fn new(limit: usize) -> Self {
        Self {
            limit,
            used: Arc::default(),
        }
    }

    /// The budget.
    pub fn limit(&self) -> usize {
        self.limit
    }

    /// Pixels held now.
    pub fn used(&self) -> usize {
        self.used.load(Ordering::SeqCst)
    }

    /// Reserves `n` pixels.
    ///
    /// # Errors
    /// 413 `too_large` if `n` exceeds the whole budget, 429 `overloaded` (`Retry-After`) if
    /// it does not fit now.
    pub fn reserve(&self, n: usize) -> Result<PixelPermit, ApiError> {
        if n > self.limit {
            return Err(ApiError::too_large(format!(
                "the pair needs {n} pixels of working memory (W·H·(2 + frames), 16-bit frames \
                 counting twice); this server \
                 holds at most {} for all requests (--max-inflight-pixels)",
                self.limit
            )));
        }
        self.used
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |u| {
                u.checked_add(n).filter(|&t| t <= self.limit)
            })
            .map_err(|u| {
                ApiError::new(
                    StatusCode::TOO_MANY_REQUESTS,
                    "overloaded",
                    format!(
                        "the server is holding {u} of its {} pixels for pairs in progress; \
                         this pair needs {n}; retry later",
                        self.limit
                    ),
                )
                .with_retry_after(1)
            })?;
        Ok(PixelPermit {
            n,
            used: Arc::clone(&self.used),
        })
    }
}

/// Format check, dimensions from the header only (no decode), pixel limit.
///
/// # Errors
/// 415 for an unsupported format, 422 for an unreadable header, 413 over `max_pixels`.
pub fn probe(bytes: &[u8], what: &str, max_pixels: usize) -> Result<(usize, usize), ApiError> {
    let format = imageio::sniff_format(bytes).map_err(|e| match e {
        crate::Error::UnsupportedFormat(m) => {
            crate::Error::UnsupportedFormat(format!("{what}: {m}"))
        }
        other => other,
    })?;
    let (w, h) = image::ImageReader::with_format(std::io::Cursor::new(bytes), format)
        .into_dimensions()
        .map_err(|e| crate::Error::Decode {
            what: what.into(),
            reason: e.to_string(),
        })?;
    let (w, h) = (w as usize, h as usize);
    if w.saturating_mul(h) > max_pixels {
        return Err(ApiError::too_large(format!(
            "{what} is {w}x{h} = {} pixels; this server accepts at most {max_pixels}",
            w * h
        )));
    }
    Ok((w, h))
}

/// Checks, decodes and submits one pair (see the module doc for the order).
///
/// # Errors
/// The [`ApiError`] of the first check that fails, or of the engine's refusal.
pub async fn admit(state: &AppState, s: Submission) -> Result<Admitted, ApiError> {
    let limits = state.cfg.limits;
    if state.is_shutting_down() {
        return Err(crate::engine::EngineError::ShuttingDown.into());
    }
    if !state.engine.health().accepting {
        return Err(crate::engine::EngineError::NotReady.into());
    }
    let (w, h) = probe(&s.t2b, "t2b", limits.max_pixels)?;
    let (w2, h2) = probe(&s.b2t, "b2t", limits.max_pixels)?;
    if (w, h) != (w2, h2) {
        return Err(crate::Error::InvalidImage(format!(
            "t2b is {w}x{h} but b2t is {w2}x{h2}: the two images of a pair must have the same size"
        ))
        .into());
    }
    if let Some((ew, eh)) = s.expect_size {
        if (ew, eh) != (w, h) {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "size_changed",
                format!(
                    "pair is {w}x{h} but the stream started at {ew}x{eh}; the size must stay \
                     the same"
                ),
            ));
        }
    }
    check_size(h, w)?;
    if let Some(rig) = &s.rig {
        rig.check_size((w, h))?;
    }
    let n = s.timing.frame_count(h)?;
    if n > limits.max_frames {
        return Err(ApiError::too_large(format!(
            "{n} frames requested; this server returns at most {} per pair",
            limits.max_frames
        )));
    }
    let schedule = s.timing.schedule(h)?;
    let permit = state.budget.reserve(w.saturating_mul(h).saturating_mul(
        // 16-bit frames hold twice the bytes: each counts as two.
        (n * usize::from(s.depth.bits() / 8)).saturating_add(2),
    ))?;
    let t = Instant::now();
    let sync_offset = s.sync_offset;
    let (t2b, b2t, rig) = (s.t2b, s.b2t, s.rig);
    // Both images at once, b2t on a scoped thread: the pair's latency pays for one decode, not
    // two. (Not rayon's pool: its idle threads spin for a while after the decode, just when the
    // engine starts on the same cores.)
    let (t2b, b2t) = tokio::task::spawn_blocking(move || {
        let (t2b, b2t) = std::thread::scope(|sc| {
            let b2t = sc.spawn(|| {
                let b2t = imageio::decode_pixels(&b2t, "b2t")?;
                match &rig {
                    Some(rig) => rig.apply_pixels(&b2t),
                    None => Ok(b2t),
                }
            });
            let t2b = imageio::decode_pixels(&t2b, "t2b");
            let b2t = b2t
                .join()
                .unwrap_or_else(|_| Err(crate::Error::Internal("the b2t decoder panicked".into())));
            (t2b, b2t)
        });
        Ok::<_, crate::Error>((t2b?, b2t?))
    })
    .await
    .map_err(|e| ApiError::internal(format!("decoding stopped: {e}")))??;
    let decode_time = t.elapsed();
    let ticket = state.engine.submit(Job {
        t2b,
        b2t,
        schedule,
        deadline: Some(s.deadline),
        method: s.method,
        rig_hint: s.rig_hint,
        depth: s.depth,
        sync_offset,
    })?;
    Ok(Admitted {
        ticket,
        size: (w, h),
        frames: n,
        decode_time,
        permit,
    })
}
