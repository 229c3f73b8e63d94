//! Motion hypotheses at motion boundaries.
//!
//! The velocity field is estimated by patches and filled by normalized convolution, so at the
//! edge of an independently moving object it is a mixture of the object's and the
//! background's velocity: both views are then sampled with a velocity that belongs to neither,
//! and the frame shows a smeared or doubled edge. The true velocity of a GS pixel there is
//! (nearly) one of its neighbours' on either side of the edge, and under the true velocity the
//! two views, read at their own exposure times, show the same scene point. So, per GS pixel of
//! the offset grid, the velocities a few pixels away in eight directions (from both views'
//! fields) are tried as constant-velocity hypotheses, and the one under which the two views
//! agree best (mean absolute RGB difference after matching the views' mean exposure per
//! channel, averaged over the tested cells of a window of about 13×13 velocity-grid pixels)
//! replaces the fixed-point offsets where it agrees clearly better than they do. Only cells
//! near a motion boundary are tested ([`kink`]: affine camera motion has none).
//!
//! Measured with `drsc eval` (geometric corrector, before → after): hard test split, objects
//! 28.49 → 29.30 dB, camera 36.95 → 36.96, mean 31.31 → 31.85; standard split, objects 37.95 →
//! 38.72, camera 49.66 → 49.64, mean 42.63 → 43.09; SSIM up on both. It costs 6–8 ms per
//! frame at 640×480 on 2 cores (the README's "Motion hypotheses cost"), little on frames
//! without motion boundaries. Colour instead of luma (an occluder and what it hides often
//! differ more in hue than in brightness), measured the same way: objects 30.00 → 30.14 dB on
//! the hard test split (valid split 31.17 → 31.23), 38.27 → 38.47 on the standard one, camera
//! within ±0.01 (hard valid +0.13). Neighbours at 6 and 22 velocity-grid pixels instead of 6
//! and 14 ([`HypothesisParams::radii`]): objects 38.47 → 38.92 dB on the standard split, 30.14
//! → 30.27 on the hard one. The neighbours' velocities are read at the nearest velocity-grid
//! pixel, not interpolated (the field is smooth on either side of an edge; across it, an
//! interpolated value is a mixture again): 1.1 ms less per frame at 640×480, hard test split
//! objects 30.27 → 30.26 dB, camera and mean unchanged. The window averages only the tested
//! cells' costs (the untested ones, where no hypothesis moves a sample, used to be evaluated
//! for the sums alone): 0.5–1 ms less per frame, objects −0.01 dB on both test splits. Where
//! the CPU has AVX2, a cell's hypotheses are scored eight at a time (`avx2`, the same costs bit
//! for bit as the scalar loop).

use super::sample::Packed;
use crate::flow::dis::Flow;
use crate::flow::plane::Plane;
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
mod avx2;

/// Tunables of the hypothesis selection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HypothesisParams {
    /// Distances (pixels of the velocity grid) at which neighbouring velocities are taken.
    /// The far one reaches across the wide mixed zone at the edge of a large, fast object:
    /// 22 against 14 (`drsc eval`), objects +0.45 dB on the standard test split, +0.13 on the
    /// hard one (valid +0.10, `--max-motion 40` +0.10), camera within −0.03; a third radius
    /// (6, 14, 24) gained 0.1–0.2 dB more for 21 % more time per 9 frames at 640×480. On small
    /// frames the far one shrinks ([`Self::radii_on`]).
    pub radii: [f32; 2],
    /// Half-width (pixels of the velocity grid) of the window over whose tested cells
    /// disagreement is averaged, rounded to whole offset-grid cells and at most
    /// [`Self::MAX_WINDOW`] of them ([`Self::window_on`]). 6.4 px is 4 cells on frames up to
    /// about 290 px on the long side (where the offset grid is finer than 1.8 velocity-grid
    /// pixels) and 3 on larger ones. Measured with `drsc eval` against 3 cells everywhere:
    /// 256-px hard split objects +0.14 dB (test) and +0.19 (valid), standard test split +0.07,
    /// 128-px hard split +0.15 / +0.05; camera within ±0.02. On the VGA hard split 4 cells lost
    /// 0.06 dB and 2 cells 0.06: it keeps 3.
    pub window: f32,
    /// A hypothesis replaces the fixed point only where its disagreement is below this
    /// fraction of the fixed point's.
    pub ratio: f32,
    /// … and below the fixed point's by at least this much (mean absolute RGB difference per
    /// pixel, summed costs are averaged): flat regions, where every hypothesis agrees, keep the
    /// fixed point.
    pub margin: f32,
    /// Cells where no hypothesis can move either view's sample by more than this (pixels of
    /// the velocity grid, so the threshold follows the frame's scale) keep the fixed point
    /// without a test.
    pub min_shift: f32,
}

impl Default for HypothesisParams {
    fn default() -> Self {
        Self {
            radii: [6.0, 22.0],
            window: 6.4,
            ratio: 0.9,
            margin: 0.001,
            min_shift: 1.0,
        }
    }
}

impl HypothesisParams {
    /// The most offset-grid cells the window reaches on either side: on 128-px frames (one
    /// velocity-grid pixel per cell) 6 cells scored 0.15 dB below 4 on the hard valid split.
    pub const MAX_WINDOW: usize = 4;

    /// The window's half-width in offset-grid cells when a cell spans `cell` velocity-grid
    /// pixels.
    pub fn window_on(&self, cell: f32) -> usize {
        if cell.is_nan() || cell <= 0.0 {
            return 1;
        }
        ((self.window / cell).round() as usize).clamp(1, Self::MAX_WINDOW)
    }

    /// The radii on a `vw × vh` velocity grid: the far one shrinks on grids under 256 px on
    /// the long side (not below the near one), where it would reach across whole objects —
    /// on 128-px hard pairs, 22 px cost 0.3 dB on camera motion against 14, 11 px gained 0.1.
    pub fn radii_on(&self, vw: usize, vh: usize) -> Vec<f32> {
        let scale = (vw.max(vh) as f32 / 256.0).min(1.0);
        let near = self.radii[0];
        self.radii
            .iter()
            .enumerate()
            .map(|(i, &r)| if i == 0 { r } else { (r * scale).max(near) })
            .filter(|&r| r > 0.0)
            .collect()
    }
}

/// Eight directions; the first four are one of each antipodal pair ([`kink`]).
const D: f32 = std::f32::consts::FRAC_1_SQRT_2;
const DIRS: [(f32, f32); 8] = [
    (1.0, 0.0),
    (0.0, 1.0),
    (D, D),
    (-D, D),
    (-1.0, 0.0),
    (0.0, -1.0),
    (-D, -D),
    (D, -D),
];

/// Both views' sample positions of the GS pixel `(px, py)` at time `t` under the constant
/// velocity `(ux, uy)` (full-resolution pixels per readout): t2b row `y` is exposed at
/// `y/hm`, b2t at `1 − y/hm` of its own clock (on which the frame lies at `tb`:
/// [`super::view_times`]), so `q_y` solves a linear equation in each view.
#[inline]
fn positions(
    px: f32,
    py: f32,
    (ux, uy): (f32, f32),
    [t, tb]: [f32; 2],
    hm: f32,
) -> ((f32, f32), (f32, f32)) {
    let ka = 1.0 - uy / hm;
    let kb = 1.0 + uy / hm;
    // |v_y| < H per readout keeps both positive; a larger one is no valid hypothesis.
    let qay = if ka > 0.05 { (py - uy * t) / ka } else { py };
    let qby = if kb > 0.05 {
        (py + uy * (1.0 - tb)) / kb
    } else {
        py
    };
    let (a, b) = (qay / hm, 1.0 - qby / hm);
    ((px + ux * (a - t), qay), (px + ux * (b - tb), qby))
}

/// Where a field has a motion boundary within the hypotheses' reach: per point of the field's
/// grid, the largest second difference `|v(x + δ) + v(x − δ) − 2·v(x)|` (max-norm) over the
/// hypotheses' offsets `δ` (`radii` × four axes). It vanishes on affine motion (camera
/// translation, rotation, zoom), where no neighbour offers a better velocity, and is about the
/// velocity step where a neighbour lies across an edge.
pub fn kink(v: &Flow, radii: &[f32]) -> Plane {
    let offs: Vec<(isize, isize)> = radii
        .iter()
        .filter(|&&r| r > 0.0)
        .flat_map(|&r| {
            DIRS[..4]
                .iter()
                .map(move |&(dx, dy)| ((r * dx).round() as isize, (r * dy).round() as isize))
        })
        .collect();
    let (w, h) = (v.u.w, v.u.h);
    let mut out = vec![0.0f32; w * h];
    // Row-wise: the rows `y ± dy` clamped to the image, then the columns `x ± dx` clamped only
    // in the `|dx|` border columns; the interior is three aligned slices (vectorised).
    out.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(y, row)| {
            for &(dx, dy) in &offs {
                let yp = (y as isize + dy).clamp(0, h as isize - 1) as usize;
                let ym = (y as isize - dy).clamp(0, h as isize - 1) as usize;
                let a = dx.unsigned_abs().min(w);
                for p in [&v.u, &v.v] {
                    let (rp, rm, r0) = (p.row(yp), p.row(ym), p.row(y));
                    let at = |r: &[f32], x: isize| r[x.clamp(0, w as isize - 1) as usize];
                    let second = |x: usize| {
                        let x = x as isize;
                        (at(rp, x + dx) + at(rm, x - dx) - 2.0 * r0[x as usize]).abs()
                    };
                    let (lo, hi) = (a, w.saturating_sub(a).max(a));
                    for x in (0..lo).chain(hi..w) {
                        row[x] = row[x].max(second(x));
                    }
                    if lo >= hi {
                        continue;
                    }
                    let (sp, sm) = if dx >= 0 {
                        (&rp[lo + a..hi + a], &rm[lo - a..hi - a])
                    } else {
                        (&rp[lo - a..hi - a], &rm[lo + a..hi + a])
                    };
                    for (((o, &p), &m), &c) in
                        row[lo..hi].iter_mut().zip(sp).zip(sm).zip(&r0[lo..hi])
                    {
                        *o = o.max((p + m - 2.0 * c).abs());
                    }
                }
            }
        });
    Plane { w, h, data: out }
}

/// What the test needs of a pair, computed once for all its frames (velocity grid).
pub struct Boundaries {
    /// `(t2b, b2t)` RGB on the velocity grid, b2t scaled per channel to t2b's mean: the views'
    /// exposure may differ (an imperfect rig), and unmatched, every hypothesis that reads
    /// darker pixels would look more consistent.
    views: (Packed, Packed),
    /// Both velocity fields' [`kink`].
    kink: (Plane, Plane),
    /// [`HypothesisParams::radii_on`] this grid: the kinks' reach and the hypotheses'.
    radii: Vec<f32>,
}

impl Boundaries {
    /// From the `(t2b, b2t)` velocities and views (any size: they are averaged down to the
    /// velocity grid).
    pub fn new(v: &(Flow, Flow), views: (&Packed, &Packed), p: &HypothesisParams) -> Self {
        let (vw, vh) = (v.0.u.w, v.0.u.h);
        let radii = p.radii_on(vw, vh);
        let (kink, (a, b)) = rayon::join(
            || rayon::join(|| kink(&v.0, &radii), || kink(&v.1, &radii)),
            || {
                // Averaged down and smoothed like the flow's anti-aliased lumas (measured on
                // 640×480 pairs: without the smoothing, objects 0.07 dB lower).
                let small = |p: &Packed| {
                    if p.size() == (vw, vh) {
                        p.reduced(vw, vh)
                    } else {
                        p.reduced(vw, vh).smoothed()
                    }
                };
                rayon::join(|| small(views.0), || small(views.1))
            },
        );
        let (ma, mb) = (a.means(), b.means());
        let gain: [f32; 3] = std::array::from_fn(|c| (ma[c] / mb[c].max(1e-6)) as f32);
        Self {
            views: (a, b.scaled(gain)),
            kink,
            radii,
        }
    }

    /// The cells of a `gw × gh` grid over a `w × h` frame within one cell of a motion boundary:
    /// either field's [`kink`] at the cell above `min_shift` (velocity-grid pixels per
    /// readout).
    pub fn edges(
        &self,
        (w, h): (usize, usize),
        (gw, gh): (usize, usize),
        min_shift: f32,
    ) -> Vec<bool> {
        let (vw, vh) = (self.kink.0.w, self.kink.0.h);
        let (sx, sy) = (w as f32 / gw as f32, h as f32 / gh as f32);
        let (kx, ky) = (vw as f32 / w as f32, vh as f32 / h as f32);
        // The kinks are in full-resolution pixels.
        let min_shift = min_shift / kx.min(ky);
        let near: Vec<bool> = (0..gw * gh)
            .into_par_iter()
            .map(|k| {
                let (px, py) = (((k % gw) as f32 + 0.5) * sx, ((k / gw) as f32 + 0.5) * sy);
                let (x, y) = (px * kx - 0.5, py * ky - 0.5);
                self.kink.0.sample(x, y).max(self.kink.1.sample(x, y)) > min_shift
            })
            .collect();
        dilate(&near, gw, gh, 1)
    }
}

/// Replaces the fixed-point offsets `da`, `db` (offset grid, full-resolution pixels) of the
/// frame at `ts` (its time on each view's clock, [`super::view_times`]) by the best-agreeing constant-velocity hypothesis where one agrees clearly
/// better. `v`: `(t2b, b2t)` velocities on the velocity grid, `b`: the pair's [`Boundaries`];
/// `(w, h)`: the frame.
pub fn select(
    da: &Flow,
    db: &Flow,
    v: &(Flow, Flow),
    b: &Boundaries,
    (w, h): (usize, usize),
    ts: [f32; 2],
    p: &HypothesisParams,
) -> (Flow, Flow) {
    select_with(da, db, v, b, (w, h), ts, p, true)
}

/// [`select`], with the AVX2 costs where the CPU has them when `simd`.
#[allow(clippy::too_many_arguments)]
fn select_with(
    da: &Flow,
    db: &Flow,
    v: &(Flow, Flow),
    b: &Boundaries,
    (w, h): (usize, usize),
    ts: [f32; 2],
    p: &HypothesisParams,
    simd: bool,
) -> (Flow, Flow) {
    let [t, tb] = ts;
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    let (views, kink) = (&b.views, &b.kink);
    let (gw, gh) = (da.u.w, da.u.h);
    let (vw, vh) = (v.0.u.w, v.0.u.h);
    let hm = (h as f32 - 1.0).max(1.0);
    let (sx, sy) = (w as f32 / gw as f32, h as f32 / gh as f32);
    // Full-resolution position ↔ velocity grid.
    let (kx, ky) = (vw as f32 / w as f32, vh as f32 / h as f32);
    let to_v = |x: f32, y: f32| ((x + 0.5) * kx - 0.5, (y + 0.5) * ky - 0.5);
    // `min_shift` in full-resolution pixels.
    let min_shift = p.min_shift / kx.min(ky);
    let (wm, hmax) = (w as f32 - 1.0, h as f32 - 1.0);
    let inside = |q: (f32, f32)| q.0 >= 0.0 && q.0 <= wm && q.1 >= 0.0 && q.1 <= hmax;
    // A sample off the image reads the clamped border, where two views agree for no reason:
    // such a hypothesis scores as a full mismatch.
    let cost = |qa: (f32, f32), qb: (f32, f32)| {
        if !(inside(qa) && inside(qb)) {
            return 1.0;
        }
        let (xa, ya) = to_v(qa.0, qa.1);
        let (xb, yb) = to_v(qb.0, qb.1);
        let (sa, sb) = (views.0.sample(xa, ya), views.1.sample(xb, yb));
        ((sa[0] - sb[0]).abs() + (sa[1] - sb[1]).abs() + (sa[2] - sb[2]).abs()) * (1.0 / 3.0)
    };
    let radii = &b.radii;
    let n_hyp = 1 + 2 * DIRS.len() * radii.len();
    // The AVX2 costs where the CPU has them (16 hypotheses per radius, 8 per step).
    #[cfg(target_arch = "x86_64")]
    let simd = simd && crate::simd::avx2();
    // Hypothesis slot `i ≥ 1` → (radius, direction, field).
    let slot = |i: usize| {
        let j = i - 1;
        (
            radii[j / (2 * DIRS.len())],
            DIRS[(j / 2) % DIRS.len()],
            j % 2,
        )
    };
    let r = p.window_on(vw as f32 / gw as f32);
    // Cells where a hypothesis can matter: the velocity changes nearby, and the view is read
    // far enough from its exposure time for that change to move its sample.
    let active: Vec<bool> = (0..gw * gh)
        .into_par_iter()
        .map(|k| {
            let (gx, gy) = (k % gw, k / gw);
            let (px, py) = ((gx as f32 + 0.5) * sx - 0.5, (gy as f32 + 0.5) * sy - 0.5);
            let (qa, qb) = (
                (px + da.u.data[k], py + da.v.data[k]),
                (px + db.u.data[k], py + db.v.data[k]),
            );
            let (xa, ya) = to_v(qa.0, qa.1);
            let (xb, yb) = to_v(qb.0, qb.1);
            let dv = kink.0.sample(xa, ya).max(kink.1.sample(xb, yb));
            let lever = (qa.1 / hm - t).abs().max((1.0 - qb.1 / hm - tb).abs()) + 0.05;
            dv * lever > min_shift
        })
        .collect();
    // Per tested cell: the hypotheses' costs (slot 0: the fixed point).
    let cells = gw * gh;
    // Both per-slot buffers come from this thread's previous frame: every value the sums and
    // the decision read is written below first (the costs at `active` cells, the sums at
    // `rows_of_active`), so they are not zeroed (5 MB per frame at 640×480).
    let (mut costs, mut hsum) = SCRATCH.with(|s| std::mem::take(&mut *s.borrow_mut()));
    for b in [&mut costs, &mut hsum] {
        b.truncate(cells * n_hyp);
        b.resize(cells * n_hyp, 0.0);
    }
    costs
        .par_chunks_mut(gw * n_hyp)
        .enumerate()
        .for_each(|(gy, crow)| {
            let py = (gy as f32 + 0.5) * sy - 0.5;
            let (mut ux, mut uy) = (Vec::with_capacity(n_hyp), Vec::with_capacity(n_hyp));
            for gx in 0..gw {
                let px = (gx as f32 + 0.5) * sx - 0.5;
                let k = gy * gw + gx;
                if !active[k] {
                    continue;
                }
                let qa = (px + da.u.data[k], py + da.v.data[k]);
                let qb = (px + db.u.data[k], py + db.v.data[k]);
                let base = gx * n_hyp;
                let c0 = cost(qa, qb);
                crow[base] = c0;
                let (ca, cb) = (to_v(qa.0, qa.1), to_v(qb.0, qb.1));
                // The velocities the fixed point used, and how far a velocity change moves the
                // samples here: a hypothesis that moves neither by `min_shift` costs what the
                // fixed point does (it cannot win) and is not rendered.
                let u0a = v.0.u.sample2(&v.0.v, ca.0, ca.1);
                let u0b = v.1.u.sample2(&v.1.v, cb.0, cb.1);
                let lever = (qa.1 / hm - t).abs().max((1.0 - qb.1 / hm - tb).abs()) + 0.05;
                // The neighbours' velocities, in slot order (radius, direction, field).
                ux.clear();
                uy.clear();
                for &r in radii {
                    for &(dx, dy) in &DIRS {
                        for (field, c) in [(&v.0, ca), (&v.1, cb)] {
                            let u = field.u.nearest2(&field.v, c.0 + r * dx, c.1 + r * dy);
                            ux.push(u.0);
                            uy.push(u.1);
                        }
                    }
                }
                let out = &mut crow[base + 1..base + n_hyp];
                #[cfg(target_arch = "x86_64")]
                if simd {
                    let cell = avx2::Cell {
                        px,
                        py,
                        t,
                        tb,
                        hm,
                        wm,
                        hmax,
                        kx,
                        ky,
                        lever,
                        min_shift,
                        u0a,
                        u0b,
                        c0,
                    };
                    // SAFETY: `simd` holds only where the CPU has AVX2.
                    unsafe { avx2::costs((&views.0, &views.1), &cell, &ux, &uy, out) };
                    continue;
                }
                let near = |u: (f32, f32), w: (f32, f32)| {
                    (u.0 - w.0).abs().max((u.1 - w.1).abs()) * lever < min_shift
                };
                for ((o, &x), &y) in out.iter_mut().zip(&ux).zip(&uy) {
                    let u = (x, y);
                    *o = if near(u, u0a) && near(u, u0b) {
                        c0
                    } else {
                        let (ha, hb) = positions(px, py, u, ts, hm);
                        cost(ha, hb)
                    };
                }
            }
        });
    // Window sums of each hypothesis' cost over the tested cells (same slot = same relative
    // neighbour), and how many cells were tested, separably: along the rows first, then down
    // the columns at active cells.
    let rows_of_active = dilate_rows(&active, gw, gh, r);
    let mut hcount = vec![0u32; cells];
    hsum.par_chunks_mut(gw * n_hyp)
        .zip(hcount.par_chunks_mut(gw))
        .enumerate()
        .for_each(|(gy, (hrow, nrow))| {
            let crow = &costs[gy * gw * n_hyp..(gy + 1) * gw * n_hyp];
            let arow = &active[gy * gw..(gy + 1) * gw];
            for gx in 0..gw {
                if !rows_of_active[gy * gw + gx] {
                    continue;
                }
                let out = &mut hrow[gx * n_hyp..(gx + 1) * n_hyp];
                out.fill(0.0);
                for xx in gx.saturating_sub(r)..(gx + r + 1).min(gw) {
                    if !arow[xx] {
                        continue;
                    }
                    let c = &crow[xx * n_hyp..(xx + 1) * n_hyp];
                    out.iter_mut().zip(c).for_each(|(s, &c)| *s += c);
                    nrow[gx] += 1;
                }
            }
        });
    let mut du = da.u.data.clone();
    let mut dv = da.v.data.clone();
    let mut eu = db.u.data.clone();
    let mut ev = db.v.data.clone();
    du.par_chunks_mut(gw)
        .zip(dv.par_chunks_mut(gw))
        .zip(eu.par_chunks_mut(gw).zip(ev.par_chunks_mut(gw)))
        .enumerate()
        .for_each(|(gy, ((dur, dvr), (eur, evr)))| {
            let py = (gy as f32 + 0.5) * sy - 0.5;
            let mut sum = vec![0.0f32; n_hyp];
            let rows = gy.saturating_sub(r)..(gy + r + 1).min(gh);
            for gx in 0..gw {
                if !active[gy * gw + gx] {
                    continue;
                }
                sum.iter_mut().for_each(|s| *s = 0.0);
                for yy in rows.clone() {
                    let c = &hsum[(yy * gw + gx) * n_hyp..][..n_hyp];
                    sum.iter_mut().zip(c).for_each(|(s, &c)| *s += c);
                }
                let n = rows.clone().map(|yy| hcount[yy * gw + gx]).sum::<u32>() as f32;
                let (best, &bc) = sum[1..]
                    .iter()
                    .enumerate()
                    .min_by(|a, b| a.1.total_cmp(b.1))
                    .map(|(i, c)| (i + 1, c))
                    .unwrap_or((0, &f32::INFINITY));
                let c0 = sum[0];
                if bc < p.ratio * c0 && (c0 - bc) / n > p.margin {
                    let px = (gx as f32 + 0.5) * sx - 0.5;
                    let k = gy * gw + gx;
                    let (r, (dx, dy), f) = slot(best);
                    let (field, (qx, qy)) = if f == 0 {
                        (&v.0, (px + da.u.data[k], py + da.v.data[k]))
                    } else {
                        (&v.1, (px + db.u.data[k], py + db.v.data[k]))
                    };
                    let c = to_v(qx, qy);
                    let u = field.u.nearest2(&field.v, c.0 + r * dx, c.1 + r * dy);
                    let (ha, hb) = positions(px, py, u, ts, hm);
                    dur[gx] = ha.0 - px;
                    dvr[gx] = ha.1 - py;
                    eur[gx] = hb.0 - px;
                    evr[gx] = hb.1 - py;
                }
            }
        });
    SCRATCH.with(|s| *s.borrow_mut() = (costs, hsum));
    let plane = |data| Plane { w: gw, h: gh, data };
    (
        Flow {
            u: plane(du),
            v: plane(dv),
        },
        Flow {
            u: plane(eu),
            v: plane(ev),
        },
    )
}

thread_local! {
    /// [`select`]'s per-slot costs and row sums, kept for the next frame on this thread.
    static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> = Default::default();
}

/// `mask` (`gw × gh`) dilated vertically by `r` cells.
fn dilate_rows(mask: &[bool], gw: usize, gh: usize, r: usize) -> Vec<bool> {
    (0..gw * gh)
        .into_par_iter()
        .map(|k| {
            let (x, y) = (k % gw, k / gw);
            (y.saturating_sub(r)..(y + r + 1).min(gh)).any(|yy| mask[yy * gw + x])
        })
        .collect()
}

/// `mask` (`gw × gh`) dilated by the square of half-width `r`: along the rows, then
/// [`dilate_rows`].
fn dilate(mask: &[bool], gw: usize, gh: usize, r: usize) -> Vec<bool> {
    let horiz: Vec<bool> = (0..gw * gh)
        .into_par_iter()
        .map(|k| {
            let (x, y) = (k % gw, k / gw);
            mask[y * gw + x.saturating_sub(r)..y * gw + (x + r + 1).min(gw)]
                .iter()
                .any(|&m| m)
        })
        .collect();
    dilate_rows(&horiz, gw, gh, r)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flow(w: usize, h: usize, f: impl Fn(usize, usize) -> (f32, f32) + Sync) -> Flow {
        Flow {
            u: Plane::from_fn(w, h, |x, y| f(x, y).0),
            v: Plane::from_fn(w, h, |x, y| f(x, y).1),
        }
    }

    #[test]
    fn the_far_radius_shrinks_on_small_grids_only() {
        let p = HypothesisParams::default();
        assert_eq!(p.radii_on(320, 240), vec![6.0, 22.0]);
        assert_eq!(p.radii_on(256, 256), vec![6.0, 22.0]);
        assert_eq!(p.radii_on(96, 128), vec![6.0, 11.0]);
        assert_eq!(p.radii_on(40, 30), vec![6.0, 6.0]);
    }

    /// The window spans about 6.4 velocity-grid pixels in whole cells: 4 cells where the offset
    /// grid is fine (frames up to ~290 px: 128 px → 1 velocity px per cell, capped; 256 px →
    /// 1.6), 3 on larger frames (2 velocity px per cell: 640×480 and up).
    #[test]
    fn the_window_is_four_cells_on_small_frames_and_three_on_large_ones() {
        let p = HypothesisParams::default();
        let g = super::super::GeometricParams::default();
        let cell = |w: usize, h: usize| {
            let v = (g.max_side as f32 / w.max(h) as f32).min(1.0) * w as f32;
            v.round() / g.offset_grid(w, h).0 as f32
        };
        assert_eq!(p.window_on(cell(128, 128)), 4);
        assert_eq!(p.window_on(cell(256, 256)), 4);
        assert_eq!(p.window_on(cell(640, 480)), 3);
        assert_eq!(p.window_on(cell(1920, 1080)), 3);
        assert_eq!(p.window_on(f32::NAN), 1);
        assert_eq!(p.window_on(0.0), 1);
    }

    /// Affine motion (translation, rotation, zoom) has no kink; a velocity step has one of its
    /// size within reach of the edge and none beyond.
    #[test]
    fn kink_marks_velocity_steps_not_affine_motion() {
        let (w, h) = (48, 40);
        let affine = flow(w, h, |x, y| {
            (
                3.0 + 0.05 * x as f32 - 0.02 * y as f32,
                -1.0 + 0.02 * x as f32 + 0.05 * y as f32,
            )
        });
        let k = kink(&affine, &[6.0, 14.0]);
        // Away from the clamped borders the second differences of an affine field vanish.
        for y in 15..h - 15 {
            for x in 15..w - 15 {
                assert!(k.at(x, y) < 1e-4, "{x},{y}: {}", k.at(x, y));
            }
        }
        let step = flow(w, h, |x, _| if x < 24 { (8.0, 0.0) } else { (0.0, 0.0) });
        let k = kink(&step, &[6.0, 14.0]);
        assert!((k.at(20, 20) - 8.0).abs() < 1e-4, "{}", k.at(20, 20));
        assert!((k.at(30, 20) - 8.0).abs() < 1e-4, "{}", k.at(30, 20));
        assert_eq!(k.at(5, 20), 0.0, "beyond the largest radius");
    }

    /// The row-sliced [`kink`] equals the plain definition with every read clamped, borders
    /// included, on a field with no structure and a size that is not a multiple of anything.
    #[test]
    fn kink_equals_its_clamped_definition() {
        let (w, h) = (37, 23);
        let hash = |x: usize, y: usize, s: u32| {
            let k = (x as u32).wrapping_mul(73_856_093) ^ (y as u32).wrapping_mul(19_349_663) ^ s;
            (k.wrapping_mul(2_654_435_761) >> 8) as f32 / (1u32 << 24) as f32 * 10.0 - 5.0
        };
        let v = flow(w, h, |x, y| (hash(x, y, 1), hash(x, y, 2)));
        let radii = [6.0, 14.0, 40.0];
        let k = kink(&v, &radii);
        let at = |p: &Plane, x: isize, y: isize| {
            p.at(
                x.clamp(0, w as isize - 1) as usize,
                y.clamp(0, h as isize - 1) as usize,
            )
        };
        for y in 0..h as isize {
            for x in 0..w as isize {
                let mut m = 0.0f32;
                for &r in &radii {
                    for &(dx, dy) in &DIRS[..4] {
                        let (dx, dy) = ((r * dx).round() as isize, (r * dy).round() as isize);
                        for p in [&v.u, &v.v] {
                            let d =
                                at(p, x + dx, y + dy) + at(p, x - dx, y - dy) - 2.0 * at(p, x, y);
                            m = m.max(d.abs());
                        }
                    }
                }
                assert_eq!(k.at(x as usize, y as usize), m, "{x},{y}");
            }
        }
    }

    /// Where the fixed point already makes both views agree (here: a static scene seen alike),
    /// no hypothesis replaces it, whatever the field does nearby.
    #[test]
    fn agreeing_views_keep_the_fixed_point() {
        let (w, h) = (64, 48);
        let img = Plane::from_fn(w, h, |x, y| {
            0.5 + 0.3 * ((x as f32 * 0.7).sin() * (y as f32 * 0.45).cos())
        });
        // Zero velocity on the left, a fast one on the right: the left cells see a kink.
        let v = flow(w, h, |x, _| if x < 40 { (0.0, 0.0) } else { (10.0, 0.0) });
        let zero = Flow {
            u: Plane::filled(32, 24, 0.0),
            v: Plane::filled(32, 24, 0.0),
        };
        let hp = HypothesisParams::default();
        let v = (v.clone(), v);
        let view = Packed::new(&[img.clone(), img.clone(), img]);
        let b = Boundaries::new(&v, (&view, &view), &hp);
        let (da, db) = select(&zero, &zero, &v, &b, (w, h), [0.5; 2], &hp);
        // Cells left of the step, whose window lies where both views agree exactly.
        for gy in 0..24 {
            for gx in 0..14 {
                let i = gy * 32 + gx;
                assert_eq!(
                    (da.u.data[i], da.v.data[i], db.u.data[i], db.v.data[i]),
                    (0.0, 0.0, 0.0, 0.0),
                    "{gx},{gy}"
                );
            }
        }
    }

    /// Moving iso-luminant stripes (`w × h`) whose velocity field is wrong (zero) left of
    /// x = 40: the views, both fields and the fixed-point offsets at `t`.
    fn stripes(w: usize, h: usize, t: f32) -> ((Packed, Packed), (Flow, Flow), (Flow, Flow)) {
        let hm = (h - 1) as f32;
        // g(x): R and G swing in opposite directions with equal luma weight, B constant.
        let g = |x: f32| {
            let s = 0.3 * (x * 0.9).sin();
            [0.5 + s, 0.5 - s * 0.299 / 0.587, 0.5]
        };
        // t2b row y exposed at a = y/(H−1), b2t at 1 − a; the scene moves 10 px per readout.
        let view = |b2t: bool| {
            let img: [Plane; 3] = std::array::from_fn(|c| {
                Plane::from_fn(w, h, |x, y| {
                    let a = y as f32 / hm;
                    let a = if b2t { 1.0 - a } else { a };
                    g(x as f32 - 10.0 * (a - 0.5))[c]
                })
            });
            let l = crate::flow::plane::luma(&img[0], &img[1], &img[2]);
            assert!(l.data.iter().all(|&v| (v - 0.5).abs() < 1e-5));
            Packed::new(&img)
        };
        let v = flow(w, h, |x, _| if x < 40 { (0.0, 0.0) } else { (10.0, 0.0) });
        let v = (v.clone(), v);
        let grid = (w / 2, h / 2);
        let da = super::super::sample::offsets(&v.0, (w, h), grid, t, false, 3);
        let db = super::super::sample::offsets(&v.1, (w, h), grid, t, true, 3);
        ((view(false), view(true)), v, (da, db))
    }

    /// [`select`] reuses its per-slot buffers from the thread's previous frame without zeroing
    /// them, so it must never read a value it has not written this frame: with the buffers
    /// poisoned (NaN, larger than needed) the result equals a fresh thread's exactly, and
    /// frames of other sizes in between change nothing.
    #[test]
    fn reused_buffers_do_not_leak_between_frames() {
        let run = |w: usize, h: usize, t: f32| {
            let hp = HypothesisParams::default();
            let ((a, b), v, (da, db)) = stripes(w, h, t);
            let bd = Boundaries::new(&v, (&a, &b), &hp);
            let (sa, sb) = select(&da, &db, &v, &bd, (w, h), [t; 2], &hp);
            [sa.u.data, sa.v.data, sb.u.data, sb.v.data]
        };
        let on_thread = |poison: bool| {
            std::thread::spawn(move || {
                if poison {
                    SCRATCH.with(|s| {
                        *s.borrow_mut() = (vec![f32::NAN; 1 << 20], vec![f32::NAN; 1 << 20])
                    });
                }
                let first = run(64, 48, 0.2);
                let bigger = run(96, 80, 0.8);
                (first, bigger, run(64, 48, 0.2))
            })
            .join()
            .expect("select on its own thread")
        };
        let (fresh, fresh_bigger, fresh_again) = on_thread(false);
        let (poisoned, poisoned_bigger, poisoned_again) = on_thread(true);
        assert_eq!(poisoned, fresh, "stale values were read");
        assert_eq!(poisoned_bigger, fresh_bigger);
        assert_eq!(fresh_again, fresh, "after a larger frame");
        assert_eq!(poisoned_again, fresh);
        // The test ran: some cells took a hypothesis.
        let ((_, _), _, (da, _)) = stripes(64, 48, 0.2);
        assert!(fresh[0].iter().zip(&da.u.data).any(|(a, b)| a != b));
    }

    /// The AVX2 costs equal the scalar loop's, every slot of every tested cell, and so do the
    /// selected offsets: velocities with vertical components up to the frame's height (both
    /// branches of `positions`), hypotheses that leave the frame, and ones that move nothing.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_costs_equal_the_scalar_loop() {
        if !crate::simd::avx2() {
            eprintln!("no AVX2 on this CPU: nothing to compare");
            return;
        }
        let (w, h) = (64usize, 48usize);
        let hp = HypothesisParams::default();
        let ((a, b), _, _) = stripes(w, h, 0.5);
        let va = flow(w, h, |x, y| match (x < 24, y < 20, x < 44) {
            (true, _, _) => (3.0, -8.0),
            (false, true, _) => (-12.0, 15.0),
            (false, false, true) => (20.0, 46.0),
            _ => (-30.0, -47.5),
        });
        let vb = flow(w, h, |x, y| {
            if (x + y) % 29 < 14 {
                (9.0, 5.0)
            } else {
                (-25.0, 30.0)
            }
        });
        let v = (va, vb);
        let bd = Boundaries::new(&v, (&a, &b), &hp);
        let (mut outside, mut moved) = (0usize, 0usize);
        // The last two: b2t's readout starts later / earlier than t2b's (a trigger offset).
        for (t, tb) in [
            (0.0f32, 0.0),
            (0.3, 0.3),
            (0.5, 0.5),
            (0.9, 0.9),
            (0.4, 0.3),
            (0.2, 0.35),
        ] {
            let grid = (w / 2, h / 2);
            let da = super::super::sample::offsets(&v.0, (w, h), grid, t, false, 3);
            let db = super::super::sample::offsets(&v.1, (w, h), grid, tb, true, 3);
            // On a fresh thread each: the costs stay in its scratch buffer.
            let run = |simd: bool| {
                std::thread::scope(|s| {
                    s.spawn(|| {
                        let (sa, sb) = select_with(&da, &db, &v, &bd, (w, h), [t, tb], &hp, simd);
                        let costs = SCRATCH.with(|c| c.borrow().0.clone());
                        ([sa.u.data, sa.v.data, sb.u.data, sb.v.data], costs)
                    })
                    .join()
                    .expect("select on its own thread")
                })
            };
            let ((fast, fast_costs), (slow, slow_costs)) = (run(true), run(false));
            assert_eq!(fast_costs.len(), slow_costs.len());
            for (i, (f, s)) in fast_costs.iter().zip(&slow_costs).enumerate() {
                assert!(f == s, "t {t} slot {i}: {f} vs {s}");
            }
            assert_eq!(fast, slow, "t {t}: selected offsets");
            let n_hyp = 1 + 16 * bd.radii.len();
            for cell in slow_costs.chunks(n_hyp) {
                outside += cell[1..].iter().filter(|&&c| c == 1.0).count();
                moved += cell[1..]
                    .iter()
                    .filter(|&&c| c != cell[0] && c != 1.0)
                    .count();
            }
        }
        assert!(outside > 0 && moved > 0, "outside {outside}, moved {moved}");
    }

    /// The test compares colour, not only brightness: a scene of iso-luminant hue stripes
    /// moving 10 px per readout, whose velocity field is wrong (zero) left of x = 40. Where a
    /// hypothesis reaches the right velocity, it makes the views agree in colour and replaces
    /// the fixed point, although every sample has the same luma (a luma test sees no
    /// disagreement anywhere and keeps the wrong fixed point).
    #[test]
    fn iso_luminant_colour_edges_are_found() {
        let (w, h, t) = (64usize, 48usize, 0.5f32);
        let hm = (h - 1) as f32;
        let ((a, b), v, (da, db)) = stripes(w, h, t);
        let hp = HypothesisParams::default();
        let bd = Boundaries::new(&v, (&a, &b), &hp);
        let (sa, _) = select(&da, &db, &v, &bd, (w, h), [t; 2], &hp);
        // Left of the step, within the 6-px radius, on rows far from the middle (where the
        // velocity moves the samples): the t2b offset of 10 px per readout, 10·(a − t).
        let mut found = 0;
        for gy in (0..24).filter(|gy| !(6..18).contains(gy)) {
            for gx in 17..20 {
                let py = (gy as f32 + 0.5) * 2.0 - 0.5;
                let want = 10.0 * (py / hm - t);
                let got = sa.u.data[gy * 32 + gx];
                assert!(
                    got == 0.0 || (got - want).abs() < 0.5,
                    "({gx},{gy}): {got} vs {want}"
                );
                found += usize::from((got - want).abs() < 0.5);
            }
        }
        assert!(found >= 30, "{found} of 36 cells found the right velocity");
    }
}
