//! `correct-video --sync-offset auto`: the cameras' trigger offset estimated on the videos'
//! pairs ([`crate::rig::SyncPairs`], one pair in memory at a time) before they are corrected:
//! on the first pairs, and further into the videos while those cannot tell it (a recording
//! that starts still).

use super::{align_b2t, for_sampled_pairs, VideoJob};
use crate::rig::SyncPairs;
use crate::video::Decoder;
use crate::Result;

/// Pairs read per window of the videos (the estimate is tried after each window) …
const SCAN: usize = 96;
/// … of which every this-many-th is used (more varied motion than consecutive pairs) …
const STRIDE: usize = 4;
/// … and windows at most: 1920 pairs, about a minute at 30 fps.
const MAX_WINDOWS: usize = 20;

/// What to correct the videos' pairs with.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum SyncOffset {
    /// The rig file's `sync_offset` (0 without one).
    #[default]
    Rig,
    /// This offset, readouts.
    Fixed(f64),
    /// Estimated on the first pairs (after the rig's alignment).
    Estimate,
}

/// The offset estimated on the pairs of `job`'s videos (`skip`: frames skipped at the start of
/// each, `--offset-frames`): on the first [`SCAN`] pairs, and on every further window of as
/// many (with the pairs before it) until the estimate tells, the videos end or
/// [`MAX_WINDOWS`] windows were read. The rig's offset where the pairs cannot tell it (too
/// little motion, or without a rig the same motion throughout), with a warning.
pub(super) fn estimate(job: &VideoJob, (skip_t2b, skip_b2t): (u64, u64)) -> Result<f64> {
    let mut t2b = Decoder::open(&job.t2b, job.start, job.duration)?;
    let mut b2t = Decoder::open(&job.b2t, job.start, job.duration)?;
    t2b.skip(skip_t2b)?;
    b2t.skip(skip_b2t)?;
    let mut pairs = SyncPairs::new();
    let fallback = job.rig.as_ref().map_or(0.0, |r| r.sync_offset);
    let per_window = SCAN.div_ceil(STRIDE);
    let mut last = None;
    for window in 0..MAX_WINDOWS {
        let taken = for_sampled_pairs(&mut t2b, &mut b2t, STRIDE as u64, per_window, |a, b| {
            let b = align_b2t(job.rig.as_ref(), b)?;
            pairs.add(&a.to_tensor(), &b.to_tensor())
        })?;
        if taken == 0 {
            break;
        }
        let e = pairs.estimate(job.rig.is_some());
        if let Ok(e) = &e {
            if e.tells() {
                let offset = e.rounded();
                tracing::info!(
                    offset,
                    pairs = e.pairs,
                    windows = window + 1,
                    cost = e.cost,
                    cost_simultaneous = e.cost_at_zero,
                    "trigger offset estimated on the videos' pairs"
                );
                return Ok(offset);
            }
        }
        last = Some(e);
        if taken < per_window {
            break;
        }
    }
    match last {
        None => tracing::warn!(fallback, "no pairs to estimate the trigger offset on"),
        Some(Err(err)) => {
            tracing::warn!(%err, fallback, "the trigger offset could not be estimated")
        }
        Some(Ok(e)) => tracing::warn!(
            estimate = e.offset,
            sharpness = e.spread,
            pairs = e.pairs,
            fallback,
            "the pairs read cannot tell the trigger offset (too little or too uniform motion): \
             keeping the rig's; `drsc calibrate --moving` on varied motion measures it"
        ),
    }
    Ok(fallback)
}
