//! A rig's residual lens distortion: what is left between the two views after the homography
//! when the two lenses (or the splitter) distort differently.
//!
//! A homography maps a plane seen through two *ideal* pinhole cameras. Two real lenses of one
//! model still differ by a few tenths of a pixel to a few pixels towards the corners (radial
//! distortion that depends on the focus, decentring, a splitter plate that is not flat), and a
//! homography cannot take that up: the geometric corrector then reads it as motion. A
//! [`Distortion`] is a smooth displacement field on a coarse grid of control points spanning the
//! frame, interpolated bilinearly, added to the t2b position before the homography:
//!
//! ```text
//! b2t sample position of t2b pixel x = H · (x + d(x))
//! ```
//!
//! [`fit`] estimates it from static pairs by Gauss–Newton on the photometric error (like the
//! homography), with a smoothness penalty on the grid so that untextured cells take their
//! neighbours' displacement.

use crate::flow::classical::blur;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Largest grid accepted in a rig file (control points per side).
pub const MAX_GRID: usize = 65;

/// A displacement field on a grid of control points (`rig.json` field `distortion`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Distortion {
    /// Control points `[columns, rows]` (at least 2 each): point `(i, j)` sits at t2b pixel
    /// `(i·(W−1)/(columns−1), j·(H−1)/(rows−1))`, so the outer ones are the frame's corners.
    pub grid: [usize; 2],
    /// Horizontal displacement (t2b pixels) at each control point, one array per grid row.
    pub dx: Vec<Vec<f64>>,
    /// Vertical displacement, likewise.
    pub dy: Vec<Vec<f64>>,
}

impl Distortion {
    /// The zero field on a `cols × rows` grid.
    pub fn zero(cols: usize, rows: usize) -> Self {
        Self {
            grid: [cols, rows],
            dx: vec![vec![0.0; cols]; rows],
            dy: vec![vec![0.0; cols]; rows],
        }
    }

    /// The grid [`fit`] uses for frames of `(w, h)`: cells of about a sixteenth of the long
    /// side, and at least 16 px.
    pub fn grid_for((w, h): (usize, usize)) -> [usize; 2] {
        let cell = (w.max(h) as f64 / 16.0).max(16.0);
        let n = |side: usize| ((((side - 1) as f64) / cell).ceil() as usize + 1).clamp(2, 17);
        [n(w), n(h)]
    }

    /// Checks the shape and the values against frames of `(w, h)`.
    pub fn validate(&self, (w, h): (usize, usize)) -> std::result::Result<(), String> {
        let [cols, rows] = self.grid;
        if !(2..=MAX_GRID).contains(&cols) || !(2..=MAX_GRID).contains(&rows) {
            return Err(format!(
                "distortion grid {cols}x{rows}: each side needs 2 to {MAX_GRID} points"
            ));
        }
        for (name, f) in [("dx", &self.dx), ("dy", &self.dy)] {
            if f.len() != rows || f.iter().any(|r| r.len() != cols) {
                return Err(format!(
                    "distortion {name} must be {rows} rows of {cols} numbers (the grid)"
                ));
            }
            let limit = w.max(h) as f64 / 8.0;
            if let Some(v) = f
                .iter()
                .flatten()
                .find(|v| !v.is_finite() || v.abs() > limit)
            {
                return Err(format!(
                    "distortion {name} holds {v}: displacements must be finite and within \
                     {limit} px"
                ));
            }
        }
        Ok(())
    }

    /// Largest displacement magnitude over the control points, px.
    pub fn max_px(&self) -> f64 {
        self.dx
            .iter()
            .flatten()
            .zip(self.dy.iter().flatten())
            .map(|(x, y)| x.hypot(*y))
            .fold(0.0, f64::max)
    }

    /// The field at every pixel of `(w, h)` frames, `[2, H, W]` (x then y, px).
    pub fn field(&self, (w, h): (usize, usize), dev: Device) -> Tensor {
        let [cols, rows] = self.grid;
        let flat = |f: &Vec<Vec<f64>>| f.iter().flatten().map(|&v| v as f32).collect::<Vec<_>>();
        let g = Tensor::cat(
            &[
                Tensor::from_slice(&flat(&self.dx)),
                Tensor::from_slice(&flat(&self.dy)),
            ],
            0,
        )
        .view([1, 2, rows as i64, cols as i64])
        .to_device(dev);
        g.upsample_bilinear2d([h as i64, w as i64], true, None, None)
            .squeeze_dim(0)
    }

    /// The field at t2b position `(x, y)` of `(w, h)` frames, px.
    pub fn at(&self, x: f64, y: f64, (w, h): (usize, usize)) -> (f64, f64) {
        let [cols, rows] = self.grid;
        let (i, fx) = cell(x, w, cols);
        let (j, fy) = cell(y, h, rows);
        let bi = |f: &Vec<Vec<f64>>| {
            (f[j][i] * (1.0 - fx) + f[j][i + 1] * fx) * (1.0 - fy)
                + (f[j + 1][i] * (1.0 - fx) + f[j + 1][i + 1] * fx) * fy
        };
        (bi(&self.dx), bi(&self.dy))
    }

    /// The field along row `y` of `(w, h)` frames: `(dx, dy)` per column, px.
    pub fn row(&self, y: usize, (w, h): (usize, usize)) -> (Vec<f64>, Vec<f64>) {
        let [cols, rows] = self.grid;
        let (j, fy) = cell(y as f64, h, rows);
        let along = |f: &Vec<Vec<f64>>| -> Vec<f64> {
            let across: Vec<f64> = (0..cols)
                .map(|i| f[j][i] * (1.0 - fy) + f[j + 1][i] * fy)
                .collect();
            (0..w)
                .map(|x| {
                    let (i, fx) = cell(x as f64, w, cols);
                    across[i] * (1.0 - fx) + across[i + 1] * fx
                })
                .collect()
        };
        (along(&self.dx), along(&self.dy))
    }

    fn add(&mut self, delta: &[f64]) {
        let [cols, rows] = self.grid;
        let n = cols * rows;
        for j in 0..rows {
            for i in 0..cols {
                self.dx[j][i] += delta[j * cols + i];
                self.dy[j][i] += delta[n + j * cols + i];
            }
        }
    }

    fn flat(&self) -> Vec<f64> {
        self.dx
            .iter()
            .flatten()
            .chain(self.dy.iter().flatten())
            .copied()
            .collect()
    }
}

/// The cell of position `p` (pixels) on a `points`-point grid over a `side`-pixel axis, and the
/// fraction into it.
fn cell(p: f64, side: usize, points: usize) -> (usize, f64) {
    let step = (side.max(2) - 1) as f64 / (points - 1) as f64;
    let g = (p / step).clamp(0.0, (points - 1) as f64);
    let i = (g.floor() as usize).min(points - 2);
    (i, g - i as f64)
}

/// Gauss–Newton stages of [`fit`]: blur σ (px) of both images, iterations.
const STAGES: [(f64, usize); 3] = [(2.0, 8), (1.0, 6), (0.0, 6)];
/// Weight of the grid's second differences against the data (relative to the mean data weight
/// per control point).
const SMOOTH: f64 = 0.05;

/// Fits the displacement field of a rig whose orientation and homography are known: `pairs`
/// are `(t2b, oriented b2t)` gray images `[H, W]` of a static scene, normalised per channel
/// (any gain and offset between the views is fitted per pair). Returns the field on
/// [`Distortion::grid_for`]'s grid, `None` when the Gauss–Newton system cannot be solved (no
/// texture).
pub fn fit(pairs: &[(Tensor, Tensor)], homography: &[[f64; 3]; 3]) -> Option<Distortion> {
    let s = pairs.first()?.0.size();
    let (h, w) = (s[0] as usize, s[1] as usize);
    let [cols, rows] = Distortion::grid_for((w, h));
    let mut d = Distortion::zero(cols, rows);
    let n = cols * rows;
    let reg = second_differences(cols, rows);
    for (sigma, iters) in STAGES {
        let blurred: Vec<(Tensor, Tensor)> = pairs
            .iter()
            .map(|(a, b)| {
                let f = |t: &Tensor| {
                    blur(
                        &t.to_kind(Kind::Float).view([1, 1, h as i64, w as i64]),
                        sigma,
                    )
                };
                (f(a), f(b))
            })
            .collect();
        for _ in 0..iters {
            let mut a = vec![0.0f64; 4 * n * n];
            let mut rhs = vec![0.0f64; 2 * n];
            for (t, b) in &blurred {
                accumulate(t, b, homography, &d, (w, h), &mut a, &mut rhs);
            }
            let mean_diag = (0..2 * n).map(|k| a[k * 2 * n + k]).sum::<f64>() / (2 * n) as f64;
            if mean_diag <= 0.0 {
                return None;
            }
            // Smoothness of the updated field: λ·RᵀR (c + δ) on each component.
            let lambda = SMOOTH * mean_diag;
            let c = d.flat();
            for comp in 0..2 {
                let o = comp * n;
                for row in &reg {
                    let rc: f64 = row.iter().map(|&(i, v)| v * c[o + i]).sum();
                    for &(i, vi) in row {
                        rhs[o + i] -= lambda * vi * rc;
                        for &(j, vj) in row {
                            a[(o + i) * 2 * n + o + j] += lambda * vi * vj;
                        }
                    }
                }
            }
            for k in 0..2 * n {
                a[k * 2 * n + k] += 1e-6 * mean_diag;
            }
            let delta = solve(a, rhs, 2 * n)?;
            d.add(&delta);
            if delta.iter().fold(0.0f64, |m, v| m.max(v.abs())) < 1e-3 {
                break;
            }
        }
    }
    Some(d)
}

/// Rows of the second-difference operator on a `cols × rows` grid (along x and along y), as
/// `(index, coefficient)` lists.
fn second_differences(cols: usize, rows: usize) -> Vec<Vec<(usize, f64)>> {
    let mut out = Vec::new();
    for j in 0..rows {
        for i in 1..cols.saturating_sub(1) {
            let k = j * cols + i;
            out.push(vec![(k - 1, 1.0), (k, -2.0), (k + 1, 1.0)]);
        }
    }
    for j in 1..rows.saturating_sub(1) {
        for i in 0..cols {
            let k = j * cols + i;
            out.push(vec![(k - cols, 1.0), (k, -2.0), (k + cols, 1.0)]);
        }
    }
    out
}

/// Adds one pair's Gauss–Newton normal equations (`a`: `[2n, 2n]` row-major, `rhs`: `[2n]`;
/// unknowns: the field's x components, then its y components) at the current field `d`.
fn accumulate(
    t2b: &Tensor,
    b2t: &Tensor,
    homography: &[[f64; 3]; 3],
    d: &Distortion,
    (w, h): (usize, usize),
    a: &mut [f64],
    rhs: &mut [f64],
) {
    let grid = super::sample_grid(homography, Some(d), h as i64, w as i64, Device::Cpu);
    let (wi, hi) = (w as i64, h as i64);
    // Where the sample falls inside the b2t view (one pixel in from its border).
    let gx = grid.select(3, 0);
    let gy = grid.select(3, 1);
    let lim_x = 1.0 - 2.0 / (w - 1) as f64;
    let lim_y = 1.0 - 2.0 / (h - 1) as f64;
    let inside = gx.abs().lt(lim_x).logical_and(&gy.abs().lt(lim_y));
    // Bicubic, as the rig is applied: bilinear blurs by an amount that depends on the
    // fractional position, which biases a local alignment.
    let warped = b2t
        .grid_sampler(&grid, 2, 1, true)
        .squeeze_dim(0)
        .squeeze_dim(0);
    let tmpl = t2b.view([hi, wi]);
    let grad = |t: &Tensor, dim: i64, len: i64| {
        let c = (t.narrow(dim, 2, len - 2) - t.narrow(dim, 0, len - 2)) * 0.5;
        Tensor::cat(
            &[
                c.narrow(dim, 0, 1),
                c.shallow_clone(),
                c.narrow(dim, len - 3, 1),
            ],
            dim,
        )
    };
    let (ggx, ggy) = (grad(&warped, 1, wi), grad(&warped, 0, hi));
    let to_vec = |t: &Tensor| Vec::<f32>::try_from(t.to_kind(Kind::Float).contiguous().view([-1]));
    let (Ok(tv), Ok(wv), Ok(gxv), Ok(gyv), Ok(iv)) = (
        to_vec(&tmpl),
        to_vec(&warped),
        to_vec(&ggx),
        to_vec(&ggy),
        to_vec(&inside.to_kind(Kind::Float)),
    ) else {
        return;
    };
    // A per-pair contrast and bias between the views (least squares over the valid pixels).
    let (mut sw, mut st, mut sww, mut swt, mut cnt) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for k in 0..tv.len() {
        if iv[k] > 0.5 {
            let (x, y) = (f64::from(wv[k]), f64::from(tv[k]));
            sw += x;
            st += y;
            sww += x * x;
            swt += x * y;
            cnt += 1.0;
        }
    }
    if cnt < 16.0 {
        return;
    }
    let var = sww - sw * sw / cnt;
    let alpha = if var > 1e-9 {
        (swt - sw * st / cnt) / var
    } else {
        1.0
    };
    let beta = (st - alpha * sw) / cnt;
    // Residual scale for the Huber weights: the median absolute residual.
    let mut res: Vec<f64> = (0..tv.len())
        .filter(|&k| iv[k] > 0.5)
        .map(|k| (f64::from(tv[k]) - alpha * f64::from(wv[k]) - beta).abs())
        .collect();
    let mid = res.len() / 2;
    res.select_nth_unstable_by(mid, f64::total_cmp);
    let huber = (1.5 * 1.4826 * res[mid]).max(1e-6);
    let [cols, rows] = d.grid;
    let n = cols * rows;
    let m = 2 * n;
    for y in 0..h {
        let (j, fy) = cell(y as f64, h, rows);
        for x in 0..w {
            let k = y * w + x;
            if iv[k] < 0.5 {
                continue;
            }
            let r = f64::from(tv[k]) - alpha * f64::from(wv[k]) - beta;
            let wt = if r.abs() <= huber {
                1.0
            } else {
                huber / r.abs()
            };
            let (i, fx) = cell(x as f64, w, cols);
            let idx = [
                j * cols + i,
                j * cols + i + 1,
                (j + 1) * cols + i,
                (j + 1) * cols + i + 1,
            ];
            let phi = [
                (1.0 - fx) * (1.0 - fy),
                fx * (1.0 - fy),
                (1.0 - fx) * fy,
                fx * fy,
            ];
            let (gxk, gyk) = (alpha * f64::from(gxv[k]), alpha * f64::from(gyv[k]));
            let mut jac = [(0usize, 0.0f64); 8];
            for q in 0..4 {
                jac[q] = (idx[q], gxk * phi[q]);
                jac[4 + q] = (n + idx[q], gyk * phi[q]);
            }
            for &(p, vp) in &jac {
                rhs[p] += wt * vp * r;
                let row = &mut a[p * m..(p + 1) * m];
                for &(q, vq) in &jac {
                    row[q] += wt * vp * vq;
                }
            }
        }
    }
}

/// Solves the symmetric positive definite system `a x = b` (`a` row-major `n × n`) by Cholesky;
/// `None` if it is not positive definite.
fn solve(mut a: Vec<f64>, mut b: Vec<f64>, n: usize) -> Option<Vec<f64>> {
    for j in 0..n {
        let mut s = a[j * n + j];
        for k in 0..j {
            s -= a[j * n + k] * a[j * n + k];
        }
        if s <= 0.0 || !s.is_finite() {
            return None;
        }
        let l = s.sqrt();
        a[j * n + j] = l;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / l;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i * n + k] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k * n + i] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    Some(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_and_fields_interpolate_the_grid_alike() {
        let mut d = Distortion::zero(3, 2);
        d.dx = vec![vec![0.0, 1.0, -2.0], vec![0.5, 0.0, 3.0]];
        d.dy = vec![vec![1.0, 0.0, 0.0], vec![0.0, 0.0, -1.0]];
        let (w, h) = (41usize, 21usize);
        d.validate((w, h)).unwrap();
        let f = d.field((w, h), Device::Cpu);
        for y in [0usize, 3, 20] {
            let (rx, ry) = d.row(y, (w, h));
            for x in [0usize, 5, 20, 33, 40] {
                let fx = f64::try_from(f.get(0).get(y as i64).get(x as i64)).unwrap();
                let fy = f64::try_from(f.get(1).get(y as i64).get(x as i64)).unwrap();
                assert!(
                    (fx - rx[x]).abs() < 1e-5 && (fy - ry[x]).abs() < 1e-5,
                    "{x},{y}"
                );
                let (ax, ay) = d.at(x as f64, y as f64, (w, h));
                assert!(
                    (ax - rx[x]).abs() < 1e-12 && (ay - ry[x]).abs() < 1e-12,
                    "{x},{y}"
                );
            }
        }
        // Control points are exact: the corners and the middle of the top row.
        let (rx, _) = d.row(0, (w, h));
        assert_eq!((rx[0], rx[20], rx[40]), (0.0, 1.0, -2.0));
        let (rx, ry) = d.row(20, (w, h));
        assert_eq!((rx[40], ry[40]), (3.0, -1.0));
        assert!((d.max_px() - 3.0f64.hypot(1.0)).abs() < 1e-12);
    }

    #[test]
    fn bad_grids_are_refused_by_name() {
        let size = (64, 48);
        let mut d = Distortion::zero(3, 2);
        d.dx.pop();
        assert!(d
            .validate(size)
            .unwrap_err()
            .contains("dx must be 2 rows of 3"));
        let mut d = Distortion::zero(1, 2);
        d.grid = [1, 2];
        assert!(d.validate(size).unwrap_err().contains("grid 1x2"));
        let mut d = Distortion::zero(2, 2);
        d.dy[1][1] = f64::NAN;
        assert!(d.validate(size).unwrap_err().contains("dy holds NaN"));
        d.dy[1][1] = 9.0;
        assert!(d.validate(size).unwrap_err().contains("within 8 px"));
    }

    #[test]
    fn the_grid_follows_the_frame_size() {
        assert_eq!(Distortion::grid_for((640, 480)), [17, 13]);
        assert_eq!(Distortion::grid_for((128, 96)), [9, 7]);
        assert_eq!(Distortion::grid_for((1920, 1080)), [17, 10]);
        assert_eq!(Distortion::grid_for((20, 10)), [3, 2]);
    }

    #[test]
    fn cholesky_solves_a_small_system() {
        let a = vec![4.0, 2.0, 0.6, 2.0, 5.0, 1.0, 0.6, 1.0, 3.0];
        let x = [1.0, -2.0, 0.5];
        let b: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| a[i * 3 + j] * x[j]).sum())
            .collect();
        let got = solve(a, b, 3).unwrap();
        for (g, w) in got.iter().zip(x) {
            assert!((g - w).abs() < 1e-12);
        }
        assert!(solve(vec![1.0, 2.0, 2.0, 1.0], vec![1.0, 1.0], 2).is_none());
    }
}
