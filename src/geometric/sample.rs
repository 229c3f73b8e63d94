//! Rendering a GS frame at time `t` from both views and their velocity fields.
//!
//! Per view, the sample position `q` of output pixel `p` solves `q = p + v(q)·(a(q) − t)` (`a`:
//! that view's row exposure time). The fixed point is iterated on the reduced grid of the
//! velocity field or coarser (the field is smooth there by construction), its offset `q − p` is upsampled
//! bilinearly, and one full-resolution pass samples both views and blends them by how close
//! each one's exposure time at `q` is to `t`.

use crate::flow::dis::Flow;
use crate::flow::plane::Plane;
use rayon::prelude::*;

/// Sample offsets `q − p` (full-resolution pixels) on a `gw × gh` grid for time `t`.
/// `v`: velocity in full-resolution pixels per readout, on a `v.u.w × v.u.h` grid; both grids
/// cover the `w × h` frame (`align_corners=False` placement).
pub fn offsets(
    v: &Flow,
    (w, h): (usize, usize),
    (gw, gh): (usize, usize),
    t: f32,
    b2t: bool,
    steps: usize,
) -> Flow {
    let (sx, sy) = (w as f32 / gw as f32, h as f32 / gh as f32);
    let xs: Vec<f32> = (0..gw).map(|x| (x as f32 + 0.5) * sx - 0.5).collect();
    let ys: Vec<f32> = (0..gh).map(|y| (y as f32 + 0.5) * sy - 0.5).collect();
    offsets_at(v, (w, h), &xs, &ys, t, b2t, steps)
}

/// [`offsets`] at the full-resolution positions `(xs[i], ys[j])` of a `xs.len() × ys.len()`
/// grid (any placement, e.g. the half-resolution grid of a training patch).
pub fn offsets_at(
    v: &Flow,
    (w, h): (usize, usize),
    xs: &[f32],
    ys: &[f32],
    t: f32,
    b2t: bool,
    steps: usize,
) -> Flow {
    let (lw, lh) = (xs.len(), ys.len());
    let (vx, vy) = (w as f32 / v.u.w as f32, h as f32 / v.u.h as f32);
    let hm = (h as f32 - 1.0).max(1.0);
    let mut du = vec![0.0f32; lw * lh];
    let mut dv = vec![0.0f32; lw * lh];
    du.par_chunks_mut(lw.max(1))
        .zip(dv.par_chunks_mut(lw.max(1)))
        .zip(ys.par_iter())
        .for_each(|((ur, vr), &py)| {
            for (xl, &px) in xs.iter().enumerate() {
                let (mut dx, mut dy) = (0.0f32, 0.0f32);
                for _ in 0..steps {
                    let (qx, qy) = (px + dx, py + dy);
                    let (lx, ly) = ((qx + 0.5) / vx - 0.5, (qy + 0.5) / vy - 0.5);
                    let a = qy / hm;
                    let a = if b2t { 1.0 - a } else { a };
                    let (vx, vy) = v.u.sample2(&v.v, lx, ly);
                    dx = vx * (a - t);
                    dy = vy * (a - t);
                }
                ur[xl] = dx;
                vr[xl] = dy;
            }
        });
    Flow {
        u: Plane {
            w: lw,
            h: lh,
            data: du,
        },
        v: Plane {
            w: lw,
            h: lh,
            data: dv,
        },
    }
}

/// Horizontal interpolation table of an `align_corners=False` upsampling from `n` to `m`.
fn table(m: usize, n: usize) -> Vec<(usize, usize, f32)> {
    let s = n as f32 / m as f32;
    (0..m)
        .map(|i| {
            let x = ((i as f32 + 0.5) * s - 0.5).max(0.0);
            let i0 = (x as usize).min(n - 1);
            (i0, (i0 + 1).min(n - 1), x - i0 as f32)
        })
        .collect()
}

/// The GS frame at `t`: both views (`[R, G, B]` planes of the full frame) sampled at their
/// offsets `da`, `db` (reduced grid) and blended with exposure-time tolerance `tau`; `[3, H, W]`
/// RGB in [0, 1], planar.
pub fn render(a: &[Plane; 3], b: &[Plane; 3], da: &Flow, db: &Flow, t: f32, tau: f32) -> Vec<f32> {
    render_corrected(a, b, da, db, t, tau, None)
}

/// A learned correction of the blend, on the offset grid (the guided corrector's head): a logit
/// `L` that scales the t2b weight by `e^{L/2}` and the b2t weight by `e^{−L/2}`, and an RGB
/// residual added before clamping. Zero planes leave the frame bit-identical to [`render`].
#[derive(Debug, Clone, Copy)]
pub struct BlendPlanes<'a> {
    pub logit: &'a Plane,
    pub residual: [&'a Plane; 3],
}

/// [`render`] with an optional [`BlendPlanes`] correction (same grid as `da`).
pub fn render_corrected(
    a: &[Plane; 3],
    b: &[Plane; 3],
    da: &Flow,
    db: &Flow,
    t: f32,
    tau: f32,
    corr: Option<BlendPlanes<'_>>,
) -> Vec<f32> {
    let (w, h) = (a[0].w, a[0].h);
    let hm = (h as f32 - 1.0).max(1.0);
    let (lw, lh) = (da.u.w, da.u.h);
    let tx = table(w, lw);
    let ty = table(h, lh);
    let mut out = vec![0.0f32; 3 * w * h];
    let (r, gb) = out.split_at_mut(w * h);
    let (g, bl) = gb.split_at_mut(w * h);
    let (wm, hmax) = ((w - 1) as f32, (h - 1) as f32);
    r.par_chunks_mut(w)
        .zip(g.par_chunks_mut(w).zip(bl.par_chunks_mut(w)))
        .enumerate()
        .for_each(|(y, (rr, (gr, br)))| {
            let (y0, y1, fy) = ty[y];
            // The offsets of this row, interpolated vertically once: [view][component][lw].
            let lerp_row = |p: &Plane| -> Vec<f32> {
                let (r0, r1) = (p.row(y0), p.row(y1));
                r0.iter().zip(r1).map(|(&a, &b)| a + fy * (b - a)).collect()
            };
            let rows: Vec<Vec<f32>> = [&da.u, &da.v, &db.u, &db.v]
                .iter()
                .map(|p| lerp_row(p))
                .collect();
            // [logit, r, g, b] of this row, when corrected.
            let crow: Option<Vec<Vec<f32>>> = corr.map(|c| {
                [c.logit, c.residual[0], c.residual[1], c.residual[2]]
                    .iter()
                    .map(|p| lerp_row(p))
                    .collect()
            });
            let at_x = |r: &[f32], x0: usize, x1: usize, fx: f32| r[x0] + fx * (r[x1] - r[x0]);
            let yf = y as f32;
            for x in 0..w {
                let (x0, x1, fx) = tx[x];
                let mut acc = [0.0f32; 3];
                let mut wsum = 0.0f32;
                // e^{L/2}: 1 exactly without a correction (or with L = 0).
                let k = crow
                    .as_ref()
                    .map_or(1.0, |c| (0.5 * at_x(&c[0], x0, x1, fx)).exp());
                for (view, img, b2t) in [(0usize, a, false), (2, b, true)] {
                    let (ru, rv) = (&rows[view], &rows[view + 1]);
                    let dx = ru[x0] + fx * (ru[x1] - ru[x0]);
                    let dy = rv[x0] + fx * (rv[x1] - rv[x0]);
                    let qx = (x as f32 + dx).max(0.0).min(wm);
                    let qy = (yf + dy).max(0.0).min(hmax);
                    let at = qy / hm;
                    let at = if b2t { 1.0 - at } else { at };
                    let e = (at - t) / tau;
                    let wt = (-e * e).exp() + 1e-4;
                    let wt = if b2t { wt / k } else { wt * k };
                    let (ix, iy) = (qx as usize, qy as usize);
                    let (sx, sy) = (qx - ix as f32, qy - iy as f32);
                    let ix1 = if ix + 1 < w { ix + 1 } else { ix };
                    let iy1 = if iy + 1 < h { iy + 1 } else { iy };
                    let (k0, k1) = (iy * w, iy1 * w);
                    for (c, p) in img.iter().enumerate() {
                        let d = &p.data;
                        let top = d[k0 + ix] + sx * (d[k0 + ix1] - d[k0 + ix]);
                        let bot = d[k1 + ix] + sx * (d[k1 + ix1] - d[k1 + ix]);
                        acc[c] += wt * (top + sy * (bot - top));
                    }
                    wsum += wt;
                }
                let inv = 1.0 / wsum;
                let res = crow.as_ref().map_or([0.0; 3], |c| {
                    [
                        at_x(&c[1], x0, x1, fx),
                        at_x(&c[2], x0, x1, fx),
                        at_x(&c[3], x0, x1, fx),
                    ]
                });
                rr[x] = (acc[0] * inv + res[0]).clamp(0.0, 1.0);
                gr[x] = (acc[1] * inv + res[1]).clamp(0.0, 1.0);
                br[x] = (acc[2] * inv + res[2]).clamp(0.0, 1.0);
            }
        });
    out
}
