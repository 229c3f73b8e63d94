//! The rig's misalignment pooled over a stream's pairs ([`RigTracker`]).
//!
//! One pair measures the rig's offset on its middle rows ([`super::align`]), but noisily: the
//! scale and the rotation only from how the offset changes across a few column bands, and a
//! pair with a fast object there, or with little texture, says nothing or something wrong. A
//! stream's pairs (a WebSocket session, a video) all come from the same rig, so their
//! measurements pool: a robust, error-weighted mean of the last [`RigTracker::WINDOW`] pairs'
//! measurements is far more precise than any one of them. Once the pooled estimate is
//! significant and the pairs' own image checks support it, each later pair's b2t view is
//! resampled by it *before* its velocity step ([`super::GeometricCorrector::prepare_views_hinted`]):
//! one velocity step per pair instead of two, and every pair realigned, not only those that
//! can show the misalignment on their own. What remains on a pair is measured on it as before
//! (and corrected there where it is large), so the pool keeps following the rig.

use super::align::{confirms, Measurement, Misalignment};
pub use crate::geometry::Realignment;
use std::collections::VecDeque;

/// What the per-pair step did about the rig's misalignment on one pair.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct RigReport {
    /// What the b2t view was resampled by before the pair's velocities (`None`: as it came).
    pub applied: Option<Misalignment>,
    /// Whether the resampling started from the stream's pooled estimate (the hint) rather than
    /// from this pair's measurement alone.
    pub pooled: bool,
    /// The pair's own measurement of the whole misalignment (a hint already applied added
    /// back): what [`RigTracker::record`] pools.
    #[serde(skip)]
    pub measured: Option<Measurement>,
    /// How much better the pair's middle rows matched through the misalignment tested on it
    /// ([`Misalignment::improvement`] of this pair's estimate where it was large, or of the
    /// one applied from the hint); `None`: none was tested.
    #[serde(skip)]
    pub check: Option<f64>,
}

impl RigReport {
    /// What a client is told about the pair: how b2t was resampled, if it was.
    pub fn realignment(&self) -> Option<Realignment> {
        self.applied.map(|m| Realignment {
            tx_px: m.tx,
            ty_px: m.ty,
            scale: m.scale,
            rotation_deg: m.rotation.to_degrees(),
            pooled: self.pooled,
        })
    }
}

/// A stream's pooled estimate of the rig's misalignment, fed each corrected pair's
/// [`RigReport`] in order and asked for the [`RigTracker::hint`] of the next pair.
#[derive(Debug, Clone, Default)]
pub struct RigTracker {
    recent: VecDeque<(Measurement, Option<f64>)>,
}

/// A pooled parameter nearer zero than this many standard errors is zero.
const SIGNIFICANCE: f64 = 2.5;
/// Robust weighting: residuals beyond this many standard errors count less.
const HUBER: f64 = 2.0;

impl RigTracker {
    /// Pairs pooled: a rig that moves (a knock, thermal drift) is followed within this many.
    pub const WINDOW: usize = 16;

    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a corrected pair's measurement (pairs without one are skipped).
    pub fn record(&mut self, r: &RigReport) {
        if let Some(m) = r.measured {
            self.recent.push_back((m, r.check));
            while self.recent.len() > Self::WINDOW {
                self.recent.pop_front();
            }
        }
    }

    /// Pairs pooled now.
    pub fn len(&self) -> usize {
        self.recent.len()
    }

    pub fn is_empty(&self) -> bool {
        self.recent.is_empty()
    }

    /// The pooled similarity: per parameter a robust (Huber) error-weighted mean over the
    /// pooled pairs, zero where it is not 2.5 standard errors from zero (the
    /// errors widened by the pairs' scatter beyond them); `None` before two pairs.
    pub fn pooled(&self) -> Option<Misalignment> {
        let first = self.recent.front()?;
        if self.recent.len() < 2 {
            return None;
        }
        let p: [f64; 4] = std::array::from_fn(|i| {
            let pts: Vec<(f64, f64)> = self
                .recent
                .iter()
                .map(|(m, _)| (m.value[i], m.se[i]))
                .filter(|&(v, se)| v.is_finite() && se.is_finite() && se > 0.0)
                .collect();
            pooled_mean(&pts)
                .filter(|&(mean, se)| mean.abs() >= SIGNIFICANCE * se)
                .map_or(0.0, |(mean, _)| mean)
        });
        Some(Misalignment::from_params(p, first.0.centre))
    }

    /// The misalignment to resample the next pair's b2t view by before its velocity step: the
    /// pooled one, where the pooled pairs' image checks support a misalignment: at least two
    /// confirmed theirs ([`Misalignment::confirmed`]), and at least half of those tested
    /// matched better through it at all (a check is noisy on a pair with fast motion across
    /// the middle rows; an aligned rig's pairs rarely test a misalignment, and fail those they
    /// test).
    pub fn hint(&self) -> Option<Misalignment> {
        let tested: Vec<f64> = self.recent.iter().filter_map(|(_, c)| *c).collect();
        let count = |f: &dyn Fn(f64) -> bool| tested.iter().filter(|&&c| f(c)).count();
        let (confirmed, better) = (count(&|c| confirms(Some(c))), count(&|c| c > 0.0));
        if confirmed < 2 || 2 * better < tested.len() {
            return None;
        }
        self.pooled()
            .filter(|m| m.params().iter().any(|&v| v != 0.0))
    }
}

/// `(mean, standard error)` of measurements `(value, standard error)`, robustly (Huber on the
/// normalised residual); `None` without two of them.
fn pooled_mean(pts: &[(f64, f64)]) -> Option<(f64, f64)> {
    if pts.len() < 2 {
        return None;
    }
    let mut w: Vec<f64> = pts.iter().map(|&(_, se)| 1.0 / (se * se)).collect();
    let mut mean = 0.0;
    for _ in 0..8 {
        let s: f64 = w.iter().sum();
        mean = pts.iter().zip(&w).map(|(&(v, _), &wi)| wi * v).sum::<f64>() / s;
        for (wi, &(v, se)) in w.iter_mut().zip(pts) {
            let r = (v - mean).abs() / se;
            *wi = (HUBER / r.max(HUBER)) / (se * se);
        }
    }
    // The information and the scatter of the points as weighted (an outlier the Huber weights
    // discount widens neither).
    let info: f64 = w.iter().sum();
    let chi2: f64 = pts
        .iter()
        .zip(&w)
        .map(|(&(v, _), &wi)| wi * (v - mean).powi(2))
        .sum::<f64>();
    let excess = (chi2 / (pts.len() as f64 - 1.0)).max(1.0);
    Some((mean, (excess / info).sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(value: [f64; 4], se: [f64; 4], check: Option<f64>) -> RigReport {
        RigReport {
            measured: Some(Measurement {
                value,
                se,
                centre: (127.5, 127.5),
            }),
            check,
            ..RigReport::default()
        }
    }

    #[test]
    fn pooling_recovers_a_rotation_no_single_pair_shows() {
        // 0.2° (3.5e-3 rad) measured with a standard error of 2.5e-3 per pair: no pair alone is
        // 2.5 errors from zero, twelve pooled are.
        let mut t = RigTracker::new();
        let noise = [
            0.7, -0.9, 0.2, 1.1, -0.4, 0.5, -1.2, 0.9, 0.1, -0.6, 0.8, -0.3,
        ];
        for (k, n) in noise.iter().enumerate() {
            let rot: f64 = 3.5e-3 + 1.2e-3 * n;
            assert!(rot.abs() < 2.5 * 2.5e-3);
            t.record(&report(
                [0.01 * n, 0.0, 0.0, rot],
                [0.05, 0.05, 1e-3, 2.5e-3],
                Some(if k % 3 != 0 { 0.1 } else { -0.05 }),
            ));
        }
        let h = t.hint().expect("a pooled rotation");
        assert!((h.rotation - 3.5e-3).abs() < 1e-3, "{h:?}");
        assert_eq!((h.tx, h.ty, h.scale), (0.0, 0.0, 0.0), "{h:?}");
    }

    #[test]
    fn one_wrong_pair_does_not_move_the_pool_and_an_aligned_rig_gets_no_hint() {
        let mut t = RigTracker::new();
        for k in 0..10 {
            t.record(&report(
                [0.5, -0.3, 0.0, 0.0],
                [0.05; 4],
                Some(if k != 4 { 0.1 } else { -0.2 }),
            ));
        }
        // A pair whose flow was misled by a fast object, claiming a shift of 3 px.
        t.record(&report([3.0, 2.0, 0.0, 0.0], [0.05; 4], Some(0.05)));
        let h = t.hint().expect("pooled");
        assert!(
            (h.tx - 0.5).abs() < 0.05 && (h.ty + 0.3).abs() < 0.05,
            "{h:?}"
        );

        // An aligned rig: measurements around zero, the few tested ones rejected by the image
        // check (and one that passed it by chance).
        let mut t = RigTracker::new();
        for k in 0..16 {
            let c = match k {
                3 => Some(0.03),
                5 | 9 | 12 => Some(-0.1),
                _ => None,
            };
            t.record(&report(
                [0.02, -0.01, 1e-4, 0.0],
                [0.05, 0.05, 1e-3, 1e-3],
                c,
            ));
        }
        assert_eq!(t.hint(), None);
        // The window forgets: a rig that is misaligned from now on gets a hint within it.
        for _ in 0..RigTracker::WINDOW {
            t.record(&report([0.8, 0.0, 0.0, 0.0], [0.05; 4], Some(0.2)));
        }
        assert!((t.hint().expect("the new offset").tx - 0.8).abs() < 1e-9);
        assert_eq!(t.len(), RigTracker::WINDOW);
    }
}
