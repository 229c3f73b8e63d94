//! Dense Inverse Search optical flow (Kroeger, Timofte, Dai, Van Gool, "Fast Optical Flow using
//! Dense Inverse Search", ECCV 2016) in plain Rust on `f32` planes: the fast, non-differentiable
//! flow of the inference path (the geometric corrector). Training keeps the differentiable
//! tensor flows of [`super::classical`] / [`super::pwc`].
//!
//! Coarse to fine over a 2× pyramid, at every level:
//! 1. **Patch search.** Square patches on a regular grid (`patch`, `stride`) of the first image
//!    are matched in the second by inverse-compositional Gauss–Newton on the mean-normalised
//!    SSD (robust to a brightness offset between the views). Each patch starts from the best
//!    (lowest SSD) of: the coarser level's dense flow at its centre, its left and its upper
//!    neighbour's result (spatial propagation), then a second, backward pass propagates from
//!    the right and lower neighbours; a patch that drifts further than its own size from its
//!    start falls back to it.
//! 2. **Densification.** Every pixel's flow is the average of the flows of the patches that
//!    cover it, each weighted by `1/max(1, 255·|I₁(x+u) − I₀(x)|)`: at a motion boundary the
//!    patch whose motion fits the pixel wins, so the field stays sharp where objects occlude.
//! 3. **Variational refinement** (optional, `refine` iterations): a few robust (Charbonnier)
//!    brightness-constancy + smoothness Jacobi steps on the densified field, which removes the
//!    patch-grid artefacts without blurring across edges (edge-aware smoothness weights).
//!
//! Rows of patches and pixels run in parallel (rayon, in the caller's pool: [`super::par`]).
//! Where the CPU has AVX2, the 8 × 8 patch search, the densification and the refinement's
//! Jacobi sweeps run eight lanes at a time (`avx2`: the same flow bit for bit,
//! [`crate::simd::avx2`]).

use super::plane::Plane;
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
mod avx2;

/// Parameters of [`dis_flow`]. Defaults chosen by EPE on the `valid` split of a `drsc synth`
/// set (README, "Flow estimators").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisParams {
    /// Patch side in pixels.
    pub patch: usize,
    /// Distance between patch origins (smaller: denser, slower).
    pub stride: usize,
    /// Gauss–Newton iterations per patch.
    pub iterations: usize,
    /// The coarsest level's shorter side is at least this (and the patch size).
    pub min_side: usize,
    /// Finest level searched (0: full resolution; 1: half, then upsampled).
    pub finest: usize,
    /// Variational refinement iterations per level (0: off).
    pub refine: usize,
    /// Smoothness weight of the refinement (intensities in [0, 1]).
    pub refine_alpha: f32,
}

impl Default for DisParams {
    fn default() -> Self {
        Self {
            patch: 8,
            stride: 4,
            iterations: 12,
            min_side: 16,
            finest: 0,
            refine: 1,
            refine_alpha: 0.02,
        }
    }
}

/// A flow field: `(dx, dy)` planes in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Flow {
    pub u: Plane,
    pub v: Plane,
}

impl Flow {
    pub fn zeros(w: usize, h: usize) -> Self {
        Self {
            u: Plane::filled(w, h, 0.0),
            v: Plane::filled(w, h, 0.0),
        }
    }

    /// Bilinear resize to `w × h`, scaling the vectors with the image.
    pub fn resize(&self, w: usize, h: usize) -> Self {
        let (sx, sy) = (w as f32 / self.u.w as f32, h as f32 / self.u.h as f32);
        Self {
            u: self.u.resize(w, h).map(|a| a * sx),
            v: self.v.resize(w, h).map(|a| a * sy),
        }
    }
}

/// Backward flow from `a` to `b` (`a(x) ≈ b(x + f(x))`), both gray planes of one size in [0, 1].
pub fn dis_flow(a: &Plane, b: &Plane, p: &DisParams) -> Flow {
    dis_flow_with(a, b, p, crate::simd::avx2())
}

/// [`dis_flow`] with the AVX2 loops on (`simd`, where the CPU has AVX2) or off: the same flow.
pub fn dis_flow_with(a: &Plane, b: &Plane, p: &DisParams, simd: bool) -> Flow {
    let simd = simd && crate::simd::avx2();
    assert_eq!(
        (a.w, a.h),
        (b.w, b.h),
        "dis_flow: images of different sizes"
    );
    let mut pyr = vec![(a.clone(), b.clone())];
    loop {
        let (la, lb) = &pyr[pyr.len() - 1];
        if la.w.min(la.h) / 2 < p.min_side.max(p.patch) {
            break;
        }
        let next = (la.down2(), lb.down2());
        pyr.push(next);
    }
    let finest = p.finest.min(pyr.len() - 1);
    let mut flow: Option<Flow> = None;
    for (la, lb) in pyr[finest..].iter().rev() {
        let init = match flow.take() {
            Some(f) => f.resize(la.w, la.h),
            None => Flow::zeros(la.w, la.h),
        };
        let ga = gradients(la);
        let mut f = level(la, lb, &ga, init, p, simd);
        for _ in 0..p.refine {
            f = refine(la, &ga, lb, &f, p.refine_alpha, simd);
        }
        flow = Some(f);
    }
    let f = flow.unwrap_or_else(|| Flow::zeros(a.w, a.h));
    if (f.u.w, f.u.h) != (a.w, a.h) {
        f.resize(a.w, a.h)
    } else {
        f
    }
}

/// Patch rows per parallel stripe of the search.
const STRIPE: usize = 8;

/// Jacobi iterations per refinement step.
const REFINE_JACOBI: usize = 8;

/// Patch origins along a side of `n` pixels: every `stride`, plus one flush with the end.
fn origins(n: usize, patch: usize, stride: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..)
        .map(|i| i * stride)
        .take_while(|&o| o + patch <= n)
        .collect();
    if v.last().is_none_or(|&o| o + patch < n) {
        v.push(n - patch);
    }
    v
}

/// Sobel gradients (÷8) with replicate borders, `(∂x, ∂y)`.
fn gradients(img: &Plane) -> (Plane, Plane) {
    let (w, h) = (img.w, img.h);
    let mut gx = vec![0.0f32; w * h];
    let mut gy = vec![0.0f32; w * h];
    if w == 0 || h == 0 {
        return (Plane { w, h, data: gx }, Plane { w, h, data: gy });
    }
    gx.par_chunks_mut(w)
        .zip(gy.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (ox, oy))| {
            let (up, mid, down) = (
                img.row(y.saturating_sub(1)),
                img.row(y),
                img.row((y + 1).min(h - 1)),
            );
            for x in 0..w {
                let (l, r) = (x.saturating_sub(1), (x + 1).min(w - 1));
                ox[x] = (up[r] + 2.0 * mid[r] + down[r] - up[l] - 2.0 * mid[l] - down[l]) / 8.0;
                oy[x] = (down[l] + 2.0 * down[x] + down[r] - up[l] - 2.0 * up[x] - up[r]) / 8.0;
            }
        });
    (Plane { w, h, data: gx }, Plane { w, h, data: gy })
}

/// `out.len()` pixels of `b` from column `ix + fx`, row `iy + fy`, with fixed bilinear weights
/// (one shift for the whole run). The caller keeps the run inside the image:
/// `ix + out.len() < b.w`, `iy + 1 < b.h`.
#[inline]
fn bilinear_row(b: &Plane, (ix, iy): (usize, usize), (fx, fy): (f32, f32), out: &mut [f32]) {
    let n = out.len();
    let r0 = &b.data[iy * b.w + ix..iy * b.w + ix + n + 1];
    let r1 = &b.data[(iy + 1) * b.w + ix..(iy + 1) * b.w + ix + n + 1];
    for (i, o) in out.iter_mut().enumerate() {
        let top = r0[i] + fx * (r0[i + 1] - r0[i]);
        let bot = r1[i] + fx * (r1[i + 1] - r1[i]);
        *o = top + fy * (bot - top);
    }
}

/// `(⌊x⌋, ⌊y⌋)` where the bilinear taps of a run of `nx × ny` samples from `(x, y)` (the pixels
/// up to `⌊x⌋ + nx`, `⌊y⌋ + ny`) are all inside `b`; `None` elsewhere, also for a NaN or a
/// coordinate too large for `usize` arithmetic (a diverged patch: the clamped path takes it).
#[inline]
fn inside(b: &Plane, (x, y): (f32, f32), nx: usize, ny: usize) -> Option<(usize, usize)> {
    if !(x >= 0.0 && y >= 0.0) {
        return None;
    }
    let (ix, iy) = (x as usize, y as usize);
    let fits = |i: usize, n: usize, side: usize| i.checked_add(n).is_some_and(|e| e < side);
    (fits(ix, nx, b.w) && fits(iy, ny, b.h)).then_some((ix, iy))
}

/// `b` sampled at the patch at `(x0, y0)` shifted by `u`, into `out` (`patch²`, row-major).
#[inline]
fn warped_patch(b: &Plane, x0: usize, y0: usize, n: usize, u: [f32; 2], out: &mut [f32]) {
    let bx = x0 as f32 + u[0];
    let by = y0 as f32 + u[1];
    if let Some((ix, iy)) = inside(b, (bx, by), n, n) {
        let (fx, fy) = (bx - ix as f32, by - iy as f32);
        for (j, o) in out[..n * n].chunks_exact_mut(n).enumerate() {
            bilinear_row(b, (ix, iy + j), (fx, fy), o);
        }
    } else {
        for j in 0..n {
            for i in 0..n {
                out[j * n + i] = b.sample(bx + i as f32, by + j as f32);
            }
        }
    }
}

/// One patch's template: values, mean-free gradients and the inverse Gauss–Newton matrix.
struct Template {
    t: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    inv: Option<[f32; 3]>,
}

impl Template {
    fn new(a: &Plane, gx: &Plane, gy: &Plane, x0: usize, y0: usize, n: usize) -> Self {
        let mut t = Vec::with_capacity(n * n);
        let (mut px, mut py) = (Vec::with_capacity(n * n), Vec::with_capacity(n * n));
        for j in 0..n {
            let r = (y0 + j) * a.w + x0;
            t.extend_from_slice(&a.data[r..r + n]);
            px.extend_from_slice(&gx.data[r..r + n]);
            py.extend_from_slice(&gy.data[r..r + n]);
        }
        let k = (n * n) as f32;
        let (mx, my) = (px.iter().sum::<f32>() / k, py.iter().sum::<f32>() / k);
        px.iter_mut().for_each(|g| *g -= mx);
        py.iter_mut().for_each(|g| *g -= my);
        let (mut hxx, mut hxy, mut hyy) = (0.0f32, 0.0f32, 0.0f32);
        for (&x, &y) in px.iter().zip(&py) {
            hxx += x * x;
            hxy += x * y;
            hyy += y * y;
        }
        let det = hxx * hyy - hxy * hxy;
        // A textureless or one-dimensional patch: no reliable update (keeps its start).
        let inv = (det > 1e-10 * k * k).then(|| [hyy / det, -hxy / det, hxx / det]);
        Self {
            t,
            gx: px,
            gy: py,
            inv,
        }
    }

    /// [`Self::moments`] of the `n × n` patch of `b` at `(x0, y0)` shifted by `u` (`buf`: scratch
    /// of `n²`), in one AVX2 pass where `simd` and the patch is 8 × 8 and inside `b`.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    fn moments_at(
        &self,
        b: &Plane,
        (x0, y0): (usize, usize),
        n: usize,
        u: [f32; 2],
        buf: &mut [f32],
        simd: bool,
    ) -> [f32; 4] {
        #[cfg(target_arch = "x86_64")]
        if simd && n == avx2::N && self.t.len() == n * n {
            let (bx, by) = (x0 as f32 + u[0], y0 as f32 + u[1]);
            if let Some((ix, iy)) = inside(b, (bx, by), n, n) {
                // SAFETY: `simd` implies AVX2 (`dis_flow_with`); the patch and its right and
                // lower neighbour pixels are inside `b` (just tested), the template is 8 × 8.
                return unsafe {
                    avx2::moments8(b, (ix, iy), (bx - ix as f32, by - iy as f32), self)
                };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = simd;
        warped_patch(b, x0, y0, n, u, buf);
        self.moments(buf)
    }

    /// `[Σd, Σd², Σgx·d, Σgy·d]` of `d = w − t` over the warped patch `w`, in eight independent
    /// lanes (vectorised, and no serial chain of additions bounds the speed). Since the
    /// gradients are mean-free, `Σgx·d` is also their product with the mean-normalised residual.
    #[inline]
    fn moments(&self, w: &[f32]) -> [f32; 4] {
        const L: usize = 8;
        let mut acc = [[0.0f32; L]; 4];
        let whole = w.len() / L * L;
        let lanes = w[..whole]
            .chunks_exact(L)
            .zip(self.t[..whole].chunks_exact(L))
            .zip(
                self.gx[..whole]
                    .chunks_exact(L)
                    .zip(self.gy[..whole].chunks_exact(L)),
            );
        for ((wc, tc), (xc, yc)) in lanes {
            for l in 0..L {
                let d = wc[l] - tc[l];
                acc[0][l] += d;
                acc[1][l] += d * d;
                acc[2][l] += xc[l] * d;
                acc[3][l] += yc[l] * d;
            }
        }
        let mut m = acc.map(|a| a.iter().sum::<f32>());
        let rest = w[whole..]
            .iter()
            .zip(&self.t[whole..])
            .zip(self.gx[whole..].iter().zip(&self.gy[whole..]));
        for ((&wv, &tv), (&xv, &yv)) in rest {
            let d = wv - tv;
            m[0] += d;
            m[1] += d * d;
            m[2] += xv * d;
            m[3] += yv * d;
        }
        m
    }
}

/// The mean-normalised SSD `Σ(d − d̄)²` and the brightness offset `d̄` from [`Template::moments`]
/// of an `len`-pixel patch.
#[inline]
fn ssd(m: &[f32; 4], len: usize) -> (f32, f32) {
    let dm = m[0] / len as f32;
    ((m[1] - m[0] * dm).max(0.0), dm)
}

/// Patch search + densification at one level, starting from the dense `init`.
fn level(
    a: &Plane,
    b: &Plane,
    (gx, gy): &(Plane, Plane),
    init: Flow,
    p: &DisParams,
    simd: bool,
) -> Flow {
    let n = p.patch.min(a.w).min(a.h).max(1);
    let xs = origins(a.w, n, p.stride.max(1));
    let ys = origins(a.h, n, p.stride.max(1));
    let nx = xs.len();
    // Stripes of STRIPE patch rows run in parallel (a fixed size: the result does not depend
    // on the thread count). Inside a stripe, a forward raster pass that propagates from the
    // left and upper neighbours, then a backward one from the right and lower neighbours, each
    // with half of the iterations.
    let mut flows = vec![[0.0f32; 2]; nx * ys.len()];
    let mut offsets = vec![0.0f32; nx * ys.len()];
    let (it_fwd, it_bwd) = (p.iterations.div_ceil(2), p.iterations / 2);
    flows
        .par_chunks_mut(nx * STRIPE)
        .zip(offsets.par_chunks_mut(nx * STRIPE))
        .enumerate()
        .for_each(|(s, (fl, off))| {
            let mut buf = vec![0.0f32; n * n];
            let rows = fl.len() / nx;
            let mut cands = Vec::with_capacity(3);
            // Both passes use each patch's template: built once.
            let tpls: Vec<Template> = (0..rows * nx)
                .map(|i| Template::new(a, gx, gy, xs[i % nx], ys[s * STRIPE + i / nx], n))
                .collect();
            for r in 0..rows {
                let y0 = ys[s * STRIPE + r];
                for c in 0..nx {
                    let x0 = xs[c];
                    let tpl = &tpls[r * nx + c];
                    let (cx, cy) = (x0 + n / 2, y0 + n / 2);
                    cands.clear();
                    cands.push([init.u.at(cx, cy), init.v.at(cx, cy)]);
                    if c > 0 {
                        cands.push(fl[r * nx + c - 1]);
                    }
                    if r > 0 {
                        cands.push(fl[(r - 1) * nx + c]);
                    }
                    let (u, dm) = search(tpl, b, (x0, y0), n, &cands, it_fwd, &mut buf, simd);
                    fl[r * nx + c] = u;
                    off[r * nx + c] = dm;
                }
            }
            if it_bwd == 0 {
                return;
            }
            for r in (0..rows).rev() {
                let y0 = ys[s * STRIPE + r];
                for c in (0..nx).rev() {
                    let x0 = xs[c];
                    let tpl = &tpls[r * nx + c];
                    cands.clear();
                    cands.push(fl[r * nx + c]);
                    if c + 1 < nx {
                        cands.push(fl[r * nx + c + 1]);
                    }
                    if r + 1 < rows {
                        cands.push(fl[(r + 1) * nx + c]);
                    }
                    let (u, dm) = search(tpl, b, (x0, y0), n, &cands, it_bwd, &mut buf, simd);
                    fl[r * nx + c] = u;
                    off[r * nx + c] = dm;
                }
            }
        });
    densify(a, b, (&xs, &ys), n, (&flows, &offsets), simd)
}

/// Inverse-compositional Gauss–Newton for one patch from the best of `cands`; returns the flow
/// and the brightness offset at it.
#[allow(clippy::too_many_arguments)]
fn search(
    tpl: &Template,
    b: &Plane,
    at: (usize, usize),
    n: usize,
    cands: &[[f32; 2]],
    iterations: usize,
    buf: &mut [f32],
    simd: bool,
) -> ([f32; 2], f32) {
    let len = n * n;
    // (flow, SSD, offset, moments) of the best position so far.
    let mut best = (cands[0], f32::INFINITY, 0.0f32, [0.0f32; 4]);
    for &c in cands {
        let m = tpl.moments_at(b, at, n, c, buf, simd);
        let (s, dm) = ssd(&m, len);
        if s < best.1 {
            best = (c, s, dm, m);
        }
    }
    let (start, start_dm) = (best.0, best.2);
    let Some(inv) = tpl.inv else {
        return (start, start_dm);
    };
    let mut u = start;
    // The start's moments are known: the first step needs no warp.
    let mut m = best.3;
    for it in 0..=iterations {
        if it > 0 {
            m = tpl.moments_at(b, at, n, u, buf, simd);
            let (s, dm) = ssd(&m, len);
            if s < best.1 {
                best = (u, s, dm, m);
            }
        }
        if it == iterations {
            break;
        }
        let (bx, by) = (m[2], m[3]);
        let du = [inv[0] * bx + inv[1] * by, inv[1] * bx + inv[2] * by];
        u = [u[0] - du[0], u[1] - du[1]];
        if du[0] * du[0] + du[1] * du[1] < 1e-4 {
            let (s, dm) = ssd(&tpl.moments_at(b, at, n, u, buf, simd), len);
            if s < best.1 {
                best = (u, s, dm, m);
            }
            break;
        }
    }
    let d = [best.0[0] - start[0], best.0[1] - start[1]];
    if d[0] * d[0] + d[1] * d[1] > (n * n) as f32 {
        return (start, start_dm);
    }
    (best.0, best.2)
}

/// For each pixel, the range of patch indices (along one side) covering it.
fn cover(origins: &[usize], len: usize, n: usize) -> Vec<(usize, usize)> {
    (0..len)
        .map(|x| {
            let first = origins.iter().position(|&o| o + n > x).unwrap_or(0);
            let last = origins.iter().rposition(|&o| o <= x).unwrap_or(first);
            (first, last.max(first))
        })
        .collect()
}

/// Patch flows → dense flow by photometric-error-weighted averaging.
///
/// Row by row: every patch covering the row adds its flow to the pixels of its segment, each
/// weighted by its photometric fit there. A patch shifts all its pixels by the same flow, so a
/// segment is one bilinear pass with fixed weights (no per-pixel clamping inside the image).
fn densify(
    a: &Plane,
    b: &Plane,
    (xs, ys): (&[usize], &[usize]),
    n: usize,
    (flows, offsets): (&[[f32; 2]], &[f32]),
    simd: bool,
) -> Flow {
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    let (w, h) = (a.w, a.h);
    let cy = cover(ys, h, n);
    let nx = xs.len();
    let mut u = vec![0.0f32; w * h];
    let mut v = vec![0.0f32; w * h];
    u.par_chunks_mut(w)
        .zip(v.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (ur, vr))| {
            let (r0, r1) = cy[y];
            let arow = a.row(y);
            let mut sw = vec![0.0f32; w];
            let mut seg = vec![0.0f32; n];
            for r in r0..=r1 {
                for (c, &x0) in xs.iter().enumerate() {
                    let k = r * nx + c;
                    let (f, off) = (flows[k], offsets[k]);
                    let (bx, by) = (x0 as f32 + f[0], y as f32 + f[1]);
                    let taps = inside(b, (bx, by), n, 1);
                    #[cfg(target_arch = "x86_64")]
                    if let (true, Some((ix, iy))) = (simd && n == avx2::N, taps) {
                        let seg = x0..x0 + n;
                        // SAFETY: `simd` implies AVX2 (`dis_flow_with`); the samples and their
                        // right and lower neighbours are inside `b` (`taps`), the patch's
                        // segment inside the row.
                        unsafe {
                            avx2::densify8(
                                b,
                                (ix, iy),
                                (bx - ix as f32, by - iy as f32),
                                &arow[seg.clone()],
                                off,
                                f,
                                (&mut ur[seg.clone()], &mut vr[seg.clone()], &mut sw[seg]),
                            )
                        };
                        continue;
                    }
                    let mut add = |x: usize, val: f32| {
                        let d = val - arow[x] - off;
                        let wt = 1.0 / (255.0 * d.abs()).max(1.0);
                        ur[x] += wt * f[0];
                        vr[x] += wt * f[1];
                        sw[x] += wt;
                    };
                    if let Some((ix, iy)) = taps {
                        bilinear_row(b, (ix, iy), (bx - ix as f32, by - iy as f32), &mut seg);
                        for (i, &val) in seg.iter().enumerate() {
                            add(x0 + i, val);
                        }
                    } else {
                        for i in 0..n {
                            let x = x0 + i;
                            add(x, b.sample(x as f32 + f[0], by));
                        }
                    }
                }
            }
            for ((u, v), &s) in ur.iter_mut().zip(vr.iter_mut()).zip(&sw) {
                *u /= s;
                *v /= s;
            }
        });
    Flow {
        u: Plane { w, h, data: u },
        v: Plane { w, h, data: v },
    }
}

/// The linear system of a refinement step, per pixel: the inverse matrix `i11, i12, i22`, the
/// right-hand side `cu, cv` without the neighbours' increments, and the edge weights to the
/// right (`er`) and lower (`ed`) neighbour (0 past the border).
struct JacobiSystem<'a> {
    i11: &'a [f32],
    i12: &'a [f32],
    i22: &'a [f32],
    cu: &'a [f32],
    cv: &'a [f32],
    er: &'a [f32],
    ed: &'a [f32],
    w: usize,
    h: usize,
}

impl JacobiSystem<'_> {
    /// One Jacobi sweep of row `y`: the increments `d` → the row's new increments `out`.
    fn sweep_row(
        &self,
        y: usize,
        d: (&[f32], &[f32]),
        (ou, ov): (&mut [f32], &mut [f32]),
        simd: bool,
    ) {
        let (w, h) = (self.w, self.h);
        let mut x = 0;
        while x < w {
            #[cfg(target_arch = "x86_64")]
            if simd && x > 0 && y > 0 && y + 1 < h && x + 1 < w {
                // SAFETY: `simd` implies AVX2 (`dis_flow_with`); the pixels `x .. w − 1` of an
                // inner row have their four neighbours inside the planes.
                let done = unsafe {
                    avx2::jacobi_interior(
                        self,
                        y * w + x,
                        w - 1 - x,
                        d,
                        (&mut ou[x..], &mut ov[x..]),
                    )
                };
                // The rest of the interior and the last pixel, one at a time.
                for x in x + done..w {
                    (ou[x], ov[x]) = self.update(x, y, d);
                }
                return;
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = simd;
            (ou[x], ov[x]) = self.update(x, y, d);
            x += 1;
        }
    }

    /// The Jacobi update of pixel `(x, y)` from the increments `(du, dv)`.
    #[inline]
    fn update(&self, x: usize, y: usize, (du, dv): (&[f32], &[f32])) -> (f32, f32) {
        let (w, h) = (self.w, self.h);
        let k = y * w + x;
        let (mut su, mut sv) = (self.cu[k], self.cv[k]);
        if x > 0 {
            let e = self.er[k - 1];
            su += e * du[k - 1];
            sv += e * dv[k - 1];
        }
        if x + 1 < w {
            let e = self.er[k];
            su += e * du[k + 1];
            sv += e * dv[k + 1];
        }
        if y > 0 {
            let e = self.ed[k - w];
            su += e * du[k - w];
            sv += e * dv[k - w];
        }
        if y + 1 < h {
            let e = self.ed[k];
            su += e * du[k + w];
            sv += e * dv[k + w];
        }
        let (i11, i12, i22) = (self.i11[k], self.i12[k], self.i22[k]);
        (i11 * su + i12 * sv, i12 * su + i22 * sv)
    }
}

/// One refinement step: re-linearise brightness constancy at `f`, robust data and edge-aware
/// smoothness weights, then Jacobi iterations of the resulting linear system. `ga`: the
/// gradients of `a`.
fn refine(a: &Plane, ga: &(Plane, Plane), b: &Plane, f: &Flow, alpha: f32, simd: bool) -> Flow {
    let (w, h) = (a.w, a.h);
    if w < 3 || h < 3 {
        return f.clone();
    }
    let eps = 1e-3f32;
    let n = w * h;
    // Warped second image and its gradients (averaged with the first's below).
    let bw = Plane::from_fn(w, h, |x, y| {
        b.sample(x as f32 + f.u.at(x, y), y as f32 + f.v.at(x, y))
    });
    let (bx, by) = gradients(&bw);
    // Edge-aware smoothness weight per pixel at the current flow.
    let ws = Plane::from_fn(w, h, |x, y| {
        let k = y * w + x;
        let (kr, kd) = (
            if x + 1 < w { k + 1 } else { k },
            if y + 1 < h { k + w } else { k },
        );
        let (fu, fv) = (&f.u.data, &f.v.data);
        let (ux, uy) = (fu[kr] - fu[k], fu[kd] - fu[k]);
        let (vx, vy) = (fv[kr] - fv[k], fv[kd] - fv[k]);
        alpha / (ux * ux + uy * uy + vx * vx + vy * vy + eps * eps).sqrt()
    });
    // Edge weights to the right and down neighbour (mean of the two pixels' weights; 0 past
    // the border).
    let er = Plane::from_fn(w, h, |x, y| {
        if x + 1 < w {
            0.5 * (ws.at(x, y) + ws.at(x + 1, y))
        } else {
            0.0
        }
    });
    let ed = Plane::from_fn(w, h, |x, y| {
        if y + 1 < h {
            0.5 * (ws.at(x, y) + ws.at(x, y + 1))
        } else {
            0.0
        }
    });
    // Per pixel, the constant part of the Jacobi update: with data weight `d` (Charbonnier at
    // the current flow), averaged gradient `g`, temporal difference `gt` and the sum `sw` of
    // its edge weights, `[d·g gᵀ + sw·I] δ = Σ e·(f_n + δ_n − f) − d·g·gt`; we keep the
    // inverse matrix and the right-hand side without the neighbours' `δ_n`.
    // One plane per coefficient: `[i11, i12, i22, cu, cv]`.
    let mut consts: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0.0f32; n]);
    {
        let [c11, c12, c22, ccu, ccv] = &mut consts;
        c11.par_chunks_mut(w)
            .zip(c12.par_chunks_mut(w))
            .zip(c22.par_chunks_mut(w))
            .zip(ccu.par_chunks_mut(w).zip(ccv.par_chunks_mut(w)))
            .enumerate()
            .for_each(|(y, (((r11, r12), r22), (rcu, rcv)))| {
                for x in 0..w {
                    let k = y * w + x;
                    let gx = 0.5 * (ga.0.data[k] + bx.data[k]);
                    let gy = 0.5 * (ga.1.data[k] + by.data[k]);
                    let gt = bw.data[k] - a.data[k];
                    let d = 1.0 / (gt * gt + eps * eps).sqrt();
                    let (fu, fv) = (&f.u.data, &f.v.data);
                    let (mut su, mut sv, mut sw) = (0.0f32, 0.0f32, 0.0f32);
                    let mut add = |kn: usize, e: f32| {
                        su += e * (fu[kn] - fu[k]);
                        sv += e * (fv[kn] - fv[k]);
                        sw += e;
                    };
                    if x > 0 {
                        add(k - 1, er.data[k - 1]);
                    }
                    if x + 1 < w {
                        add(k + 1, er.data[k]);
                    }
                    if y > 0 {
                        add(k - w, ed.data[k - w]);
                    }
                    if y + 1 < h {
                        add(k + w, ed.data[k]);
                    }
                    let (a11, a12, a22) = (d * gx * gx + sw, d * gx * gy, d * gy * gy + sw);
                    let det = a11 * a22 - a12 * a12;
                    if det.abs() > 1e-12 {
                        r11[x] = a22 / det;
                        r12[x] = -a12 / det;
                        r22[x] = a11 / det;
                        rcu[x] = su - d * gx * gt;
                        rcv[x] = sv - d * gy * gt;
                    }
                }
            });
    }
    let sys = JacobiSystem {
        i11: &consts[0],
        i12: &consts[1],
        i22: &consts[2],
        cu: &consts[3],
        cv: &consts[4],
        er: &er.data,
        ed: &ed.data,
        w,
        h,
    };
    let mut du = vec![0.0f32; n];
    let mut dv = vec![0.0f32; n];
    let (mut nu, mut nv) = (du.clone(), dv.clone());
    for _ in 0..REFINE_JACOBI {
        nu.par_chunks_mut(w)
            .zip(nv.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, out)| sys.sweep_row(y, (&du, &dv), out, simd));
        std::mem::swap(&mut du, &mut nu);
        std::mem::swap(&mut dv, &mut nv);
    }
    let du = Plane { w, h, data: du };
    let dv = Plane { w, h, data: dv };
    Flow {
        u: f.u.zip(&du, |a, b| a + b),
        v: f.v.zip(&dv, |a, b| a + b),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texture(w: usize, h: usize, ox: f32, oy: f32) -> Plane {
        Plane::from_fn(w, h, |x, y| {
            let (x, y) = (x as f32 + ox, y as f32 + oy);
            0.5 + 0.2 * (x * 0.31).sin() * (y * 0.23).cos()
                + 0.15 * ((x + 2.0 * y) * 0.11).sin()
                + 0.1 * ((x * 0.7 - y * 0.4).sin())
        })
    }

    /// A translated texture (second = first shifted by (3.5, −2.25)) is recovered.
    #[test]
    fn recovers_a_translation() {
        let a = texture(96, 80, 0.0, 0.0);
        let b = texture(96, 80, -3.5, 2.25);
        let f = dis_flow(&a, &b, &DisParams::default());
        let mut err = 0.0f32;
        let mut k = 0;
        for y in 12..68 {
            for x in 12..84 {
                err += ((f.u.at(x, y) - 3.5).powi(2) + (f.v.at(x, y) + 2.25).powi(2)).sqrt();
                k += 1;
            }
        }
        let e = err / k as f32;
        assert!(e < 0.1, "mean EPE {e}");
    }

    /// Two regions moving differently keep a sharp boundary (the reason for DIS here).
    #[test]
    fn keeps_a_motion_boundary() {
        let (w, h) = (96, 64);
        let left = |ox: f32| texture(w, h, ox, 0.0);
        let (a0, a1) = (left(0.0), left(-4.0)); // right half moves by +4 px
        let a = a0.clone();
        let b = Plane::from_fn(
            w,
            h,
            |x, y| {
                if x < w / 2 {
                    a0.at(x, y)
                } else {
                    a1.at(x, y)
                }
            },
        );
        let f = dis_flow(&a, &b, &DisParams::default());
        // Away from the seam by one patch, each side has its own motion.
        for y in 10..54 {
            assert!(f.u.at(30, y).abs() < 0.5, "left {}", f.u.at(30, y));
            assert!((f.u.at(66, y) - 4.0).abs() < 0.5, "right {}", f.u.at(66, y));
        }
    }

    /// The one-pass moments give the mean-normalised SSD, the brightness offset and the
    /// Gauss–Newton right-hand side of the direct formulas (patch sizes with and without a
    /// remainder past the eight lanes).
    #[test]
    fn patch_moments_match_the_direct_sums() {
        let a = texture(40, 40, 0.0, 0.0);
        let b = texture(40, 40, 1.3, -0.7).map(|v| v + 0.08);
        let (gx, gy) = gradients(&a);
        for n in [5usize, 8, 12] {
            let tpl = Template::new(&a, &gx, &gy, 9, 11, n);
            let mut buf = vec![0.0f32; n * n];
            warped_patch(&b, 9, 11, n, [0.4, -0.3], &mut buf);
            let m = tpl.moments(&buf);
            let (s, dm) = ssd(&m, n * n);
            let dm_direct =
                buf.iter().zip(&tpl.t).map(|(w, t)| w - t).sum::<f32>() / (n * n) as f32;
            let r: Vec<f32> = buf
                .iter()
                .zip(&tpl.t)
                .map(|(w, t)| w - t - dm_direct)
                .collect();
            let s_direct: f32 = r.iter().map(|r| r * r).sum();
            let bx: f32 = r.iter().zip(&tpl.gx).map(|(r, g)| r * g).sum();
            let by: f32 = r.iter().zip(&tpl.gy).map(|(r, g)| r * g).sum();
            assert!(
                (dm - dm_direct).abs() < 1e-6,
                "n {n}: offset {dm} vs {dm_direct}"
            );
            assert!(
                (s - s_direct).abs() < 1e-4 * s_direct.max(1e-3),
                "n {n}: {s} vs {s_direct}"
            );
            assert!(
                (m[2] - bx).abs() < 1e-5 && (m[3] - by).abs() < 1e-5,
                "n {n}: gradient terms"
            );
        }
    }

    /// The AVX2 loops (patch search, densification, Jacobi sweeps) give the scalar flow bit
    /// for bit: a motion boundary, motion that carries patches past the image border, a size
    /// that is no multiple of eight, a brightness offset, and a patch size the kernels leave
    /// to the scalar code.
    #[test]
    fn simd_flow_equals_the_scalar_flow() {
        if !crate::simd::avx2() {
            eprintln!("no AVX2 here (or DRSC_SIMD=off): only the scalar flow runs");
            return;
        }
        let (w, h) = (101, 77);
        let (a0, a1) = (texture(w, h, 0.0, 0.0), texture(w, h, -6.3, 2.7));
        let a = a0.clone();
        let b = Plane::from_fn(w, h, |x, y| {
            if (x as f32) < 0.6 * w as f32 - 0.2 * y as f32 {
                a0.at((x + 2).min(w - 1), y) + 0.03
            } else {
                a1.at(x, y)
            }
        });
        for p in [
            DisParams::default(),
            DisParams {
                refine: 2,
                iterations: 7,
                ..DisParams::default()
            },
            DisParams {
                patch: 12,
                stride: 5,
                ..DisParams::default()
            },
        ] {
            for (x, y) in [(&a, &b), (&b, &a)] {
                let (s, v) = (
                    dis_flow_with(x, y, &p, false),
                    dis_flow_with(x, y, &p, true),
                );
                let bits = |f: &Flow| -> Vec<u32> {
                    f.u.data
                        .iter()
                        .chain(&f.v.data)
                        .map(|x| x.to_bits())
                        .collect()
                };
                assert!(bits(&s) == bits(&v), "{p:?}: the AVX2 flow differs");
                assert!(
                    s.u.data.iter().any(|&u| u.abs() > 3.0),
                    "{p:?}: no motion found"
                );
            }
        }
    }

    /// A diverged patch (a shift too large for `usize` arithmetic, or NaN) takes the clamped
    /// path, with and without AVX2: no overflow, no read outside the image, the clamped samples'
    /// moments.
    #[test]
    fn huge_or_nan_shifts_take_the_clamped_path() {
        let a = texture(40, 40, 0.0, 0.0);
        let (gx, gy) = gradients(&a);
        let tpl = Template::new(&a, &gx, &gy, 9, 11, 8);
        let bits = |m: [f32; 4]| m.map(|x| if x.is_nan() { u32::MAX } else { x.to_bits() });
        let mut buf = vec![0.0f32; 64];
        for u in [
            [1e30, 2.0],
            [3.0, 1e25],
            [f32::NAN, 0.0],
            [-1e30, 0.5],
            [f32::INFINITY, 1.0],
        ] {
            let direct: Vec<f32> = (0..64)
                .map(|k| a.sample(9.0 + u[0] + (k % 8) as f32, 11.0 + u[1] + (k / 8) as f32))
                .collect();
            let want = bits(tpl.moments(&direct));
            for simd in [false, true] {
                let m = tpl.moments_at(&a, (9, 11), 8, u, &mut buf, simd);
                assert_eq!(bits(m), want, "shift {u:?}, simd {simd}");
            }
        }
    }

    #[test]
    fn patch_origins_cover_the_side() {
        assert_eq!(origins(20, 8, 4), vec![0, 4, 8, 12]);
        assert_eq!(origins(21, 8, 4), vec![0, 4, 8, 12, 13]);
        assert_eq!(origins(8, 8, 4), vec![0]);
        let c = cover(&origins(21, 8, 4), 21, 8);
        assert_eq!(c[0], (0, 0));
        assert_eq!(c[20], (4, 4));
        assert_eq!(c[9], (1, 2));
    }
}
