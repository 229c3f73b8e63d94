//! The rig's trigger offset ([`super::Rig::sync_offset`]) from pairs of a moving scene.
//!
//! Static pairs cannot show it (nothing moves between the two cameras' instants), so it is
//! measured on pairs where the camera or the scene moves. A t2b pixel at row `y` is read at
//! `y/(H−1)`; the b2t row `q = y + f_y` it matches is read at `1 − q/(H−1) + δ`. A scene point
//! moving at `v` (pixels per readout) therefore shows the t2b→b2t flow
//!
//! ```text
//! f(x, y) = T + v(x, y) · (1 + δ − (2y + f_y)/(H−1))
//! ```
//!
//! (`T`: what is left of the rig's spatial misalignment). The flow vanishes on the row
//! `(1 + δ)(H−1)/2`, not on the middle row. Per pair and vertical band of the frame, the
//! velocity is modelled as linear in the row (camera translation, rotation about the optical
//! axis and zoom are), and `δ` is the value, shared by all pairs, whose model fits the
//! measured flows best (a search over [−0.5, 0.5] readouts, then refined), with outliers
//! (moving objects, flow failures) capped in the cost.
//!
//! `T` and `δ` are told apart by how the flow changes with the motion: with `T` known to be
//! zero (a rig calibrated on static pairs first), any moving pair shows `δ`; with `T` free, the
//! pairs must move differently (a pan one way and then the other, or a pan and a rotation),
//! or `δ·v` cannot be told from a shift of the rig ([`SyncEstimate::spread`] says how well
//! the pairs separate them).

use crate::flow::dis::{dis_flow, DisParams, Flow};
use crate::flow::plane::{luma, planes_from_tensor, Plane};
use crate::pair::MAX_SYNC_OFFSET;
use crate::{Error, Result};
use rayon::prelude::*;
use serde::Serialize;
use tch::Tensor;

/// The flows are measured on a copy with at most this many pixels on the long side.
const MAX_SIDE: usize = 256;
/// Vertical bands per frame, each with its own velocity model.
const BANDS: usize = 12;
/// Rows and columns this close to the border are not used (the flow is weakest there).
const MARGIN: usize = 4;
/// A flow vector whose round trip misses by more than this (reduced-grid pixels) is dropped.
const ROUND_TRIP: f32 = 0.5;
/// … and one whose match differs by more than this in luma.
const PHOTO: f32 = 0.06;
/// Residuals are capped at this (reduced-grid pixels) in the cost: a moving object or a
/// failed flow costs a constant.
const CAP: f64 = 1.0;
/// Fewer usable flow vectors than this per pair: the pair is skipped.
const MIN_POINTS: usize = 200;
/// Below this [`SyncEstimate::spread`] the pairs cannot tell the offset.
const MIN_SPREAD: f64 = 0.02;
/// Search step of the first pass over the offset, readouts.
const COARSE_STEP: f64 = 0.01;

/// What [`estimate_sync_offset`] found.
#[derive(Debug, Clone, Serialize)]
pub struct SyncEstimate {
    /// The offset, readouts (b2t starts reading this long after t2b).
    pub offset: f64,
    /// The rig's residual shift `T` (full-resolution pixels) fitted with it; zero when it was
    /// held at zero (`fix_shift`).
    pub shift: (f64, f64),
    /// Pairs that had enough usable flow.
    pub pairs: usize,
    /// Flow vectors used.
    pub points: usize,
    /// Mean capped cost per vector at the offset, and with the cameras assumed simultaneous
    /// (reduced-grid pixels²): how much the offset explains.
    pub cost: f64,
    pub cost_at_zero: f64,
    /// Mean capped cost per vector a tenth of a readout either side of the offset, over the
    /// cost at the offset, minus 1: near zero when the pairs cannot tell the offset apart
    /// (no motion, or — with the shift free — the same motion in every pair).
    pub spread: f64,
}

impl SyncEstimate {
    /// Whether the pairs tell the offset apart: its cost rises clearly either side, and both
    /// sides lie inside the search (a minimum at the edge of ±0.5 readouts is where the cost
    /// merely keeps falling, as it does on views that barely match, not an offset).
    pub fn tells(&self) -> bool {
        self.spread >= MIN_SPREAD && self.offset.abs() <= MAX_SYNC_OFFSET - 0.1 + 1e-9
    }

    /// The offset to the search's finest step (0.001 readouts), as a rig file keeps it.
    pub fn rounded(&self) -> f64 {
        (self.offset * 1000.0).round() / 1000.0
    }
}

/// One pair's usable flow vectors: `(band, y, f_x, f_y)` on the reduced grid, with its height.
struct PairFlow {
    points: Vec<(usize, f32, f32, f32)>,
    hm: f32,
}

/// The reduced luma of a `[3, H, W]` RGB tensor and the factor to full resolution.
fn small_luma(t: &Tensor) -> Result<(Plane, f64)> {
    let p = planes_from_tensor(t)?;
    if p.len() != 3 {
        return Err(Error::InvalidImage(format!(
            "expected an RGB image, got {} channels",
            p.len()
        )));
    }
    let g = luma(&p[0], &p[1], &p[2]);
    let (w, h) = (g.w, g.h);
    let k = (MAX_SIDE as f64 / w.max(h) as f64).min(1.0);
    if k >= 1.0 {
        return Ok((g, 1.0));
    }
    let (sw, sh) = (
        ((w as f64 * k).round() as usize).max(8),
        ((h as f64 * k).round() as usize).max(8),
    );
    Ok((
        g.blur((0.5 / k) as f32).resize(sw, sh),
        w as f64 / sw as f64,
    ))
}

fn pair_flow(a: &Plane, b: &Plane) -> PairFlow {
    let p = DisParams::default();
    let (f, g): (Flow, Flow) = rayon::join(|| dis_flow(a, b, &p), || dis_flow(b, a, &p));
    let (w, h) = (a.w, a.h);
    let span = (w - 2 * MARGIN) as f32 / BANDS as f32;
    let points = (MARGIN..h.saturating_sub(MARGIN))
        .into_par_iter()
        .flat_map_iter(|y| {
            let (f, g) = (&f, &g);
            (MARGIN..w.saturating_sub(MARGIN)).filter_map(move |x| {
                let (fx, fy) = (f.u.at(x, y), f.v.at(x, y));
                let (qx, qy) = (x as f32 + fx, y as f32 + fy);
                if !(0.0..=(w - 1) as f32).contains(&qx) || !(0.0..=(h - 1) as f32).contains(&qy) {
                    return None;
                }
                let (bx, by) = g.u.sample2(&g.v, qx, qy);
                if (fx + bx).hypot(fy + by) > ROUND_TRIP
                    || (a.at(x, y) - b.sample(qx, qy)).abs() > PHOTO
                {
                    return None;
                }
                let band = (((x - MARGIN) as f32 / span) as usize).min(BANDS - 1);
                Some((band, y as f32, fx, fy))
            })
        })
        .collect();
    PairFlow {
        points,
        hm: (h as f32 - 1.0).max(1.0),
    }
}

/// Sums of one band's least-squares fit of `f − T ≈ a·g + b·(y·g)` for both flow components
/// (`g`: [`factor`]), and what the shift `T` needs of them.
#[derive(Default, Clone, Copy)]
struct Normal {
    gg: f64,
    gyg: f64,
    yy: f64,
    /// `Σ g·f`, `Σ y·g·f` per component.
    gf: [[f64; 2]; 2],
    /// `Σ 1`, `Σ g`, `Σ y·g`, and `Σ f` per component.
    n: f64,
    g1: f64,
    yg1: f64,
    f1: [f64; 2],
}

impl Normal {
    fn add(&mut self, g: f64, y: f64, f: [f64; 2]) {
        self.gg += g * g;
        self.gyg += g * g * y;
        self.yy += g * g * y * y;
        for ((gf, f1), &fc) in self.gf.iter_mut().zip(&mut self.f1).zip(&f) {
            gf[0] += g * fc;
            gf[1] += g * y * fc;
            *f1 += fc;
        }
        self.n += 1.0;
        self.g1 += g;
        self.yg1 += g * y;
    }

    /// `G⁻¹·(u, v)` for the band's 2 × 2 normal matrix, or `None` where it is degenerate.
    fn inv(&self, (u, v): (f64, f64)) -> Option<(f64, f64)> {
        let det = self.gg * self.yy - self.gyg * self.gyg;
        (det.abs() >= 1e-9 * (self.gg * self.yy).max(1e-12)).then(|| {
            (
                (u * self.yy - v * self.gyg) / det,
                (v * self.gg - u * self.gyg) / det,
            )
        })
    }

    /// `[(a_x, b_x), (a_y, b_y)]` for the flows minus the shift `t`, or zeros for a
    /// degenerate band.
    fn solve(&self, t: [f64; 2]) -> [(f64, f64); 2] {
        [0, 1].map(|c| {
            let r = (
                self.gf[c][0] - t[c] * self.g1,
                self.gf[c][1] - t[c] * self.yg1,
            );
            self.inv(r).unwrap_or((0.0, 0.0))
        })
    }

    /// The band's share of the shift's normal equation: `(⟨P⊥1, P⊥f⟩ per component, ‖P⊥1‖²)`
    /// with `P⊥` the projection off the band's velocity model.
    fn shift_terms(&self) -> ([f64; 2], f64) {
        let Some(k1) = self.inv((self.g1, self.yg1)) else {
            return ([0.0; 2], 0.0);
        };
        let num = [0, 1].map(|c| self.f1[c] - (k1.0 * self.gf[c][0] + k1.1 * self.gf[c][1]));
        (num, self.n - (k1.0 * self.g1 + k1.1 * self.yg1))
    }
}

/// The model's mean capped cost per vector at offset `d` (and the fitted shift): per pair and
/// band, the linear velocity fitted to the flows by least squares jointly with the shift
/// (held at zero with `fix_shift`) over the vectors the previous pass kept (residual under the
/// cap), three passes.
fn cost_at(flows: &[PairFlow], d: f64, fix_shift: bool) -> (f64, (f64, f64)) {
    let n: usize = flows.iter().map(|p| p.points.len()).sum();
    let mut shift = [0.0f64; 2];
    let mut keep: Vec<Vec<bool>> = flows.iter().map(|p| vec![true; p.points.len()]).collect();
    let mut cost = 0.0;
    for _ in 0..3 {
        let normals: Vec<Vec<Normal>> = flows
            .par_iter()
            .zip(&keep)
            .map(|(p, k)| {
                let mut ne = vec![Normal::default(); BANDS];
                for (&(band, y, fx, fy), _) in p.points.iter().zip(k).filter(|(_, &k)| k) {
                    let g = factor(d, y, fy, p.hm);
                    ne[band].add(g, f64::from(y), [f64::from(fx), f64::from(fy)]);
                }
                ne
            })
            .collect();
        if !fix_shift {
            let (mut num, mut den) = ([0.0; 2], 0.0);
            for e in normals.iter().flatten() {
                let (u, v) = e.shift_terms();
                num = [num[0] + u[0], num[1] + u[1]];
                den += v;
            }
            if den > 1e-9 {
                shift = [num[0] / den, num[1] / den];
            }
        }
        let fits: Vec<Vec<[(f64, f64); 2]>> = normals
            .iter()
            .map(|ne| ne.iter().map(|e| e.solve(shift)).collect())
            .collect();
        let mut sum = 0.0;
        for ((p, fit), k) in flows.iter().zip(&fits).zip(keep.iter_mut()) {
            for (&(band, y, fx, fy), keep) in p.points.iter().zip(k.iter_mut()) {
                let g = factor(d, y, fy, p.hm);
                let y = f64::from(y);
                let [(ax, bx), (ay, by)] = fit[band];
                let ex = f64::from(fx) - shift[0] - g * (ax + bx * y);
                let ey = f64::from(fy) - shift[1] - g * (ay + by * y);
                let e2 = ex * ex + ey * ey;
                *keep = e2 < CAP * CAP;
                sum += e2.min(CAP * CAP);
            }
        }
        cost = sum / n.max(1) as f64;
    }
    (cost, (shift[0], shift[1]))
}

/// `1 + δ − (2y + f_y)/(H−1)`: the readout-time gap between t2b row `y` and the b2t row it
/// matches.
#[inline]
fn factor(d: f64, y: f32, fy: f32, hm: f32) -> f64 {
    1.0 + d - f64::from(2.0 * y + fy) / f64::from(hm)
}

/// Moving pairs reduced to what the offset's estimate needs, one at a time: each pair's
/// usable flow vectors on a copy at most 256 pixels on the long side, so that the
/// full-resolution images are dropped as soon as they are added (32 pairs of 4K frames would
/// otherwise hold gigabytes).
#[derive(Default)]
pub struct SyncPairs {
    flows: Vec<PairFlow>,
    /// Reduced-grid pixels → full-resolution pixels.
    scale: f64,
    /// Pairs added (with enough usable flow or not).
    added: usize,
}

impl SyncPairs {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a pair (`[3, H, W]` RGB in [0, 1], b2t already aligned by the rig's spatial
    /// calibration). A pair with too little usable flow (a static or textureless view) counts
    /// but adds nothing.
    ///
    /// # Errors
    /// [`Error::InvalidImage`] when the images are not RGB or the two views differ in size.
    pub fn add(&mut self, t2b: &Tensor, b2t: &Tensor) -> Result<()> {
        let ((ga, k), (gb, _)) = (small_luma(t2b)?, small_luma(b2t)?);
        if (ga.w, ga.h) != (gb.w, gb.h) {
            return Err(Error::InvalidImage(
                "the two views of a pair differ in size".into(),
            ));
        }
        self.added += 1;
        self.scale = k;
        let f = pair_flow(&ga, &gb);
        if f.points.len() >= MIN_POINTS {
            self.flows.push(f);
        }
        Ok(())
    }

    /// Whether no pair was added yet.
    pub fn is_empty(&self) -> bool {
        self.added == 0
    }

    /// The estimate on the pairs added so far (see [`estimate_sync_offset`]).
    ///
    /// # Errors
    /// [`Error::InvalidImage`] when no pair has enough usable flow.
    pub fn estimate(&self, fix_shift: bool) -> Result<SyncEstimate> {
        estimate_on(&self.flows, self.added, self.scale, fix_shift)
    }
}

/// Estimates the trigger offset from `pairs` of a moving scene (`[3, H, W]` RGB in [0, 1],
/// b2t already aligned by the rig's spatial calibration). `fix_shift`: the rig is known to
/// be spatially aligned (calibrated on static pairs), so the shift is held at zero and any
/// moving pair shows the offset; otherwise the shift is fitted too. [`SyncPairs`] takes the
/// pairs one at a time instead.
///
/// # Errors
/// [`Error::InvalidImage`] when no pair has enough usable flow (a static or textureless
/// scene) or the images are not RGB.
pub fn estimate_sync_offset(pairs: &[(Tensor, Tensor)], fix_shift: bool) -> Result<SyncEstimate> {
    let mut s = SyncPairs::new();
    for (a, b) in pairs {
        s.add(a, b)?;
    }
    s.estimate(fix_shift)
}

fn estimate_on(
    flows: &[PairFlow],
    added: usize,
    scale: f64,
    fix_shift: bool,
) -> Result<SyncEstimate> {
    if flows.is_empty() {
        return Err(Error::InvalidImage(format!(
            "none of the {added} moving pairs has enough usable flow between its views to show \
             the trigger offset (a static or textureless scene?)"
        )));
    }
    let cost = |d: f64| cost_at(flows, d, fix_shift).0;
    let steps = (MAX_SYNC_OFFSET / COARSE_STEP).round() as i64;
    let (mut best, mut best_cost) = (0.0, f64::INFINITY);
    for i in -steps..=steps {
        let d = i as f64 * COARSE_STEP;
        let c = cost(d);
        if c < best_cost {
            (best, best_cost) = (d, c);
        }
    }
    // Refine: a finer search around the coarse minimum.
    let centre = best;
    for i in -10..=10 {
        let d =
            (centre + f64::from(i) * COARSE_STEP / 10.0).clamp(-MAX_SYNC_OFFSET, MAX_SYNC_OFFSET);
        let c = cost(d);
        if c < best_cost {
            (best, best_cost) = (d, c);
        }
    }
    let (cost_best, shift) = cost_at(flows, best, fix_shift);
    let side = |d: f64| cost(d.clamp(-MAX_SYNC_OFFSET, MAX_SYNC_OFFSET));
    let spread = 0.5 * (side(best - 0.1) + side(best + 0.1)) / cost_best.max(1e-12) - 1.0;
    Ok(SyncEstimate {
        offset: best,
        shift: (shift.0 * scale, shift.1 * scale),
        pairs: flows.len(),
        points: flows.iter().map(|p| p.points.len()).sum(),
        cost: cost_best,
        cost_at_zero: cost(0.0),
        spread,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_offset_at_the_edge_of_the_search_does_not_tell() {
        let e = |offset: f64, spread: f64| SyncEstimate {
            offset,
            shift: (0.0, 0.0),
            pairs: 3,
            points: 1000,
            cost: 0.1,
            cost_at_zero: 0.2,
            spread,
        };
        assert!(e(0.12, 0.5).tells());
        assert!(e(-0.4, 0.5).tells());
        assert!(!e(0.12, 0.01).tells(), "not sharp");
        assert!(!e(-0.5, 3.0).tells(), "at the edge");
        assert!(!e(0.45, 3.0).tells(), "a side outside the search");
    }
}
