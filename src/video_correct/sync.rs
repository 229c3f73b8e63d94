//! `correct-video --sync-offset auto`: the cameras' trigger offset estimated on the videos'
//! first pairs ([`crate::rig::SyncPairs`], one pair in memory at a time) before they are
//! corrected.

use super::{align_b2t, for_sampled_pairs, VideoJob};
use crate::rig::SyncPairs;
use crate::video::Decoder;
use crate::Result;

/// Pairs read from the start of the videos …
const SCAN: usize = 96;
/// … of which every this-many-th is used (more varied motion than consecutive pairs).
const STRIDE: usize = 4;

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

/// The offset estimated on the first pairs of `job`'s videos (`skip`: frames skipped at the
/// start of each, `--offset-frames`), or the rig's where the pairs cannot tell it (too little
/// motion, or without a rig the same motion throughout), with a warning.
pub(super) fn estimate(job: &VideoJob, (skip_t2b, skip_b2t): (u64, u64)) -> Result<f64> {
    let mut t2b = Decoder::open(&job.t2b, job.start, job.duration)?;
    let mut b2t = Decoder::open(&job.b2t, job.start, job.duration)?;
    t2b.skip(skip_t2b)?;
    b2t.skip(skip_b2t)?;
    let mut pairs = SyncPairs::new();
    for_sampled_pairs(
        &mut t2b,
        &mut b2t,
        STRIDE as u64,
        SCAN.div_ceil(STRIDE),
        |a, b| {
            let b = align_b2t(job.rig.as_ref(), b)?;
            pairs.add(&a.to_tensor(), &b.to_tensor())
        },
    )?;
    let fallback = job.rig.as_ref().map_or(0.0, |r| r.sync_offset);
    let e = match pairs.estimate(job.rig.is_some()) {
        Ok(e) => e,
        Err(err) => {
            tracing::warn!(%err, fallback, "the trigger offset could not be estimated");
            return Ok(fallback);
        }
    };
    if !e.tells() {
        tracing::warn!(
            estimate = e.offset,
            sharpness = e.spread,
            fallback,
            "the first pairs cannot tell the trigger offset (too little or too uniform \
             motion): keeping the rig's; `drsc calibrate --moving` on varied motion measures it"
        );
        return Ok(fallback);
    }
    let offset = e.rounded();
    tracing::info!(
        offset,
        pairs = e.pairs,
        cost = e.cost,
        cost_simultaneous = e.cost_at_zero,
        "trigger offset estimated on the first pairs"
    );
    Ok(offset)
}
