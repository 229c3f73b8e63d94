//! Rendering a GS frame at time `t` from both views and their velocity fields.
//!
//! Per view, the sample position `q` of output pixel `p` solves `q = p + v(q)·(a(q) − t)` (`a`:
//! that view's row exposure time). The fixed point is iterated on the reduced grid of the
//! velocity field or coarser (the field is smooth there by construction), its offset `q − p` is upsampled
//! bilinearly, and one full-resolution pass samples both views and blends them by how close
//! each one's exposure time at `q` is to `t` (a view whose weight is negligible beside the
//! other's is not read; the weights come from a per-row table, the pixels from RGB-packed
//! copies of the views: [`Packed`]). Where the CPU has AVX2 that pass runs eight pixels at a
//! time (`avx2`, chosen at run time, bit-identical to the scalar loop; `DRSC_SIMD=off` keeps the
//! scalar one), and so does the fixed point, eight grid points at a time (`fixed_avx2`).

use crate::flow::dis::Flow;
use crate::flow::plane::Plane;
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
pub(super) mod avx2;
#[cfg(target_arch = "x86_64")]
mod fixed_avx2;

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
    offsets_at_with(v, (w, h), (xs, ys), t, b2t, steps, crate::simd::avx2())
}

/// [`offsets_at`] with the AVX2 loop (`simd`, where the CPU has AVX2) or the scalar one: the
/// same offsets.
fn offsets_at_with(
    v: &Flow,
    (w, h): (usize, usize),
    (xs, ys): (&[f32], &[f32]),
    t: f32,
    b2t: bool,
    steps: usize,
    simd: bool,
) -> Flow {
    let (lw, lh) = (xs.len(), ys.len());
    let (vx, vy) = (w as f32 / v.u.w as f32, h as f32 / v.u.h as f32);
    let hm = (h as f32 - 1.0).max(1.0);
    let mut du = vec![0.0f32; lw * lh];
    let mut dv = vec![0.0f32; lw * lh];
    #[cfg(target_arch = "x86_64")]
    let simd =
        (simd && crate::simd::avx2() && fixed_avx2::fits(v)).then_some(fixed_avx2::FixedPoint {
            v,
            scale: (vx, vy),
            hm,
            t,
            b2t,
            steps,
        });
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    du.par_chunks_mut(lw.max(1))
        .zip(dv.par_chunks_mut(lw.max(1)))
        .zip(ys.par_iter())
        .for_each(|((ur, vr), &py)| {
            #[allow(unused_mut)]
            let mut first = 0;
            #[cfg(target_arch = "x86_64")]
            if let Some(fp) = &simd {
                first = lw / 8 * 8;
                for i in (0..first).step_by(8) {
                    let (u8s, v8s) = (&mut ur[i..i + 8], &mut vr[i..i + 8]);
                    // SAFETY: `simd` is set only where the CPU has AVX2 and the field fits
                    // (`fixed_avx2::fits`); the slices hold eight values.
                    unsafe { fixed_avx2::offsets8(fp, &xs[i..i + 8], py, u8s, v8s) };
                }
            }
            for (xl, &px) in xs.iter().enumerate().skip(first) {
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

/// A learned correction of the blend, on the offset grid (the guided corrector's head): a logit
/// `L` that scales the t2b weight by `e^{L/2}` and the b2t weight by `e^{−L/2}`, and an RGB
/// residual added before clamping. Zero planes leave the frame bit-identical to no correction.
#[derive(Debug, Clone, Copy)]
pub struct BlendPlanes<'a> {
    pub logit: &'a Plane,
    pub residual: [&'a Plane; 3],
}

/// Agreement averaging of the two views ([`render_into`]).
#[derive(Debug, Clone, Copy)]
pub struct Agreement<'a> {
    /// Views whose samples differ by less than about this (mean absolute RGB difference, in
    /// [0, 1]) are averaged; 0: off.
    pub tol: f32,
    /// Cells of the offset grid where the views are never averaged (motion boundaries, where
    /// one view may show an occluder in the colour of what it hides).
    pub except: Option<&'a [bool]>,
}

impl Agreement<'_> {
    /// The exposure-time blend alone.
    pub const OFF: Agreement<'static> = Agreement {
        tol: 0.0,
        except: None,
    };
}

/// A view's weight below this fraction of the other's changes the frame by less than this
/// (relative), far below 8-bit quantisation: the view is not sampled.
const NEGLIGIBLE: f32 = 1e-6;

/// Table steps per unit of `(a − t)/τ` in the exposure-weight tables.
const LUT_STEPS: f32 = 256.0;

/// A view's exposure-time weight `exp(−((a(y) − t)/τ)²) + 1e-4` as a function of the sampled row
/// `y` (continuous), tabulated over the exposure time `a` every `τ/256` and interpolated
/// linearly: the weight depends on the position only through the row, the interpolation error
/// is below 4e-6 (the curvature of `e^{−e²}` is at most 2), and a frame needs a few thousand
/// `exp` instead of two per pixel.
struct RowWeights {
    lut: Vec<f32>,
    /// Table index per row.
    per_row: f32,
}

impl RowWeights {
    fn new(h: usize, t: f32, tau: f32, b2t: bool) -> Self {
        let per_a = (LUT_STEPS / tau.max(1e-4)).min(1e6);
        let n = per_a.ceil() as usize + 2;
        let lut = (0..n)
            .map(|i| {
                let a = (i as f32 / per_a).min(1.0);
                let a = if b2t { 1.0 - a } else { a };
                let e = (a - t) / tau;
                // The argument bounded at −30: e^{−30} ≈ 1e-13 is already far below the floor.
                (-(e * e).min(30.0)).exp() + 1e-4
            })
            .collect();
        Self {
            lut,
            per_row: per_a / (h as f32 - 1.0).max(1.0),
        }
    }

    /// The weight at row `y` ∈ [0, H − 1].
    #[inline]
    fn at(&self, y: f32) -> f32 {
        let s = y * self.per_row;
        let i = (s as usize).min(self.lut.len() - 2);
        let f = s - i as f32;
        self.lut[i] + f * (self.lut[i + 1] - self.lut[i])
    }
}

/// An RGB image with the channels of each pixel side by side (`[r, g, b, 0]`), so that one
/// bilinear tap reads one 16-byte value and the three channels are interpolated together.
pub struct Packed {
    w: usize,
    h: usize,
    px: Vec<[f32; 4]>,
}

impl Packed {
    /// Packs `[R, G, B]` planes of one size.
    pub fn new(img: &[Plane; 3]) -> Self {
        let (w, h) = (img[0].w, img[0].h);
        let mut px = vec![[0.0f32; 4]; w * h];
        px.par_chunks_mut(w.max(1))
            .enumerate()
            .for_each(|(y, row)| {
                let (r, g, b) = (img[0].row(y), img[1].row(y), img[2].row(y));
                for (x, p) in row.iter_mut().enumerate() {
                    *p = [r[x], g[x], b[x], 0.0];
                }
            });
        Self { w, h, px }
    }

    /// `(W, H)`.
    pub fn size(&self) -> (usize, usize) {
        (self.w, self.h)
    }

    /// Every pixel's channels multiplied by `k` (`[R, G, B]`); `k = [1; 3]` returns `self`.
    pub fn scaled(mut self, k: [f32; 3]) -> Self {
        if k != [1.0; 3] {
            self.px.par_iter_mut().for_each(|p| {
                for c in 0..3 {
                    p[c] *= k[c];
                }
            });
        }
        self
    }

    /// Every pixel `(x, y)` mapped to `(p_c − o[c]) · k[c] / f(x, y)` (a per-channel offset and
    /// gain and a smooth falloff).
    pub fn matched(mut self, k: [f32; 3], o: [f32; 3], f: impl Fn(f32, f32) -> f32 + Sync) -> Self {
        let w = self.w;
        self.px.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, p) in row.iter_mut().enumerate() {
                let d = f(x as f32, y as f32);
                for c in 0..3 {
                    p[c] = (p[c] - o[c]) * k[c] / d;
                }
            }
        });
        self
    }

    /// Bilinear RGB at `(qx, qy)`, clamped to the image (as [`Plane::sample`]).
    #[inline]
    pub fn sample(&self, qx: f32, qy: f32) -> [f32; 4] {
        let (wm, hm) = ((self.w - 1) as f32, (self.h - 1) as f32);
        self.at(qx.max(0.0).min(wm), qy.max(0.0).min(hm))
    }

    /// The image averaged down to `w × h` (each output pixel the mean of the input pixels its
    /// footprint touches, as adaptive average pooling); its own size returns a copy.
    pub fn reduced(&self, w: usize, h: usize) -> Self {
        let (sw, sh) = (self.w, self.h);
        let (w, h) = (w.clamp(1, sw.max(1)), h.clamp(1, sh.max(1)));
        if (w, h) == (sw, sh) {
            return Self {
                w,
                h,
                px: self.px.clone(),
            };
        }
        // Footprint [⌊i·n/m⌋, ⌈(i + 1)·n/m⌉) of output index i.
        let span = |i: usize, m: usize, n: usize| (i * n / m, ((i + 1) * n).div_ceil(m).max(1));
        let cols: Vec<(usize, usize)> = (0..w).map(|x| span(x, w, sw)).collect();
        let mut px = vec![[0.0f32; 4]; w * h];
        px.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let (y0, y1) = span(y, h, sh);
            for (o, &(x0, x1)) in row.iter_mut().zip(&cols) {
                let mut acc = [0.0f32; 4];
                for yy in y0..y1 {
                    for p in &self.px[yy * sw + x0..yy * sw + x1] {
                        for c in 0..4 {
                            acc[c] += p[c];
                        }
                    }
                }
                let k = 1.0 / ((y1 - y0) * (x1 - x0)) as f32;
                *o = acc.map(|a| a * k);
            }
        });
        Self { w, h, px }
    }

    /// The image smoothed by the separable `[1, 2, 1]/4` kernel (replicated borders).
    pub fn smoothed(&self) -> Self {
        let (w, h) = (self.w, self.h);
        let mix = |a: [f32; 4], b: [f32; 4], c: [f32; 4]| {
            std::array::from_fn(|k| 0.25 * (a[k] + c[k]) + 0.5 * b[k])
        };
        let mut tmp = vec![[0.0f32; 4]; w * h];
        tmp.par_chunks_mut(w.max(1))
            .enumerate()
            .for_each(|(y, row)| {
                let src = &self.px[y * w..(y + 1) * w];
                for (x, o) in row.iter_mut().enumerate() {
                    *o = mix(src[x.saturating_sub(1)], src[x], src[(x + 1).min(w - 1)]);
                }
            });
        let mut px = vec![[0.0f32; 4]; w * h];
        px.par_chunks_mut(w.max(1))
            .enumerate()
            .for_each(|(y, row)| {
                let (up, down) = (y.saturating_sub(1), (y + 1).min(h - 1));
                for (x, o) in row.iter_mut().enumerate() {
                    *o = mix(tmp[up * w + x], tmp[y * w + x], tmp[down * w + x]);
                }
            });
        Self { w, h, px }
    }

    /// Each channel's mean `[R, G, B]`.
    pub fn means(&self) -> [f64; 3] {
        let sum = self
            .px
            .par_chunks(self.w.max(1))
            .map(|row| {
                row.iter().fold([0.0f64; 3], |mut s, p| {
                    for c in 0..3 {
                        s[c] += f64::from(p[c]);
                    }
                    s
                })
            })
            .reduce(|| [0.0; 3], |a, b| [a[0] + b[0], a[1] + b[1], a[2] + b[2]]);
        let n = self.px.len().max(1) as f64;
        sum.map(|s| s / n)
    }

    /// Bilinear RGB at the position `(qx, qy)`, already clamped to the image.
    #[inline(always)]
    fn at(&self, qx: f32, qy: f32) -> [f32; 4] {
        let (w, h) = (self.w, self.h);
        let (ix, iy) = (qx as usize, qy as usize);
        let (sx, sy) = (qx - ix as f32, qy - iy as f32);
        let k0 = iy * w + ix;
        let k1 = if iy + 1 < h { k0 + w } else { k0 };
        let dx1 = usize::from(ix + 1 < w);
        let (p00, p01, p10, p11) = (
            self.px[k0],
            self.px[k0 + dx1],
            self.px[k1],
            self.px[k1 + dx1],
        );
        let mut out = [0.0f32; 4];
        for c in 0..4 {
            let top = p00[c] + sx * (p01[c] - p00[c]);
            let bot = p10[c] + sx * (p11[c] - p10[c]);
            out[c] = top + sy * (bot - top);
        }
        out
    }
}

/// The GS frame at `t`: both views (`[R, G, B]` planes of the full frame) sampled at their
/// offsets `da`, `db` (reduced grid) and blended with exposure-time tolerance `tau`, with an
/// optional [`BlendPlanes`] correction (same grid as `da`); `[3, H, W]` RGB in [0, 1], planar.
/// Packs the views first ([`render_into`] renders already packed ones).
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
    let mut out = vec![0.0f32; 3 * w * h];
    let (a, b) = rayon::join(|| Packed::new(a), || Packed::new(b));
    let off = Agreement::OFF;
    render_into(
        &a,
        &b,
        da,
        db,
        [t, t],
        tau,
        off,
        corr,
        FrameOut::Planar(&mut out),
    );
    out
}

/// Where [`render_into`] writes a frame (`W × H`), which it overwrites.
pub enum FrameOut<'a> {
    /// Planar RGB, `3·W·H` floats in [0, 1].
    Planar(&'a mut [f32]),
    /// Interleaved 8-bit RGB, `3·W·H` bytes, `round(255·v)` ([`to_byte`]): what the server
    /// sends, without a float frame stored.
    Rgb8(&'a mut [u8]),
}

/// [`render_corrected`] of [`Packed`] views into `out`, with agreement averaging: where the
/// two views' samples agree within `agree.tol` (mean absolute RGB difference, in [0, 1]; 0:
/// off), they are averaged instead of blended by exposure time, except in the cells
/// `agree.except` of the offset grid. `ts`: the frame's time on each view's clock, `[t2b,
/// b2t]` ([`super::view_times`]; equal for a rig whose cameras start reading together).
///
/// Per pixel, each view's exposure-time weight is computed first. Without agreement averaging,
/// a view whose weight is below `NEGLIGIBLE` of the other's is not sampled (away from the
/// middle rows one view carries the frame), which halves the memory reads of most pixels.
///
/// Agreement averaging reads both views everywhere and mixes their exposure-time weights
/// `(p, 1 − p)` with the plain average by the gate `c = 1 / (1 + d² + d⁴/2)` (≈ `e^{−d²}`) of
/// their difference `d` in units of `agree.tol`: `p' = (1 − c)·p + c/2`. Two cameras observe
/// the same scene point with independent noise and independent interpolation errors, so where
/// the motion is right the average halves their variance; where the views disagree (an
/// occlusion, a wrong velocity) the gate closes and the view exposed nearer `t` carries the
/// pixel as before.
///
/// # Panics
/// When the views differ in size or `out` does not hold one frame of theirs.
#[allow(clippy::too_many_arguments)]
pub fn render_into(
    a: &Packed,
    b: &Packed,
    da: &Flow,
    db: &Flow,
    ts: [f32; 2],
    tau: f32,
    agree: Agreement<'_>,
    corr: Option<BlendPlanes<'_>>,
    out: FrameOut<'_>,
) {
    let (w, h) = (a.w, a.h);
    let len = match &out {
        FrameOut::Planar(o) => o.len(),
        FrameOut::Rgb8(o) => o.len(),
    };
    assert_eq!(len, 3 * w * h, "render_into: output of the wrong size");
    Frame::new(a, b, da, db, ts, tau, corr, agree).render(out);
}

impl Frame<'_> {
    /// Renders every row into `out`, in parallel.
    fn render(&self, out: FrameOut<'_>) {
        let (w, h) = (self.a.w, self.a.h);
        let f = self;
        match out {
            FrameOut::Planar(out) => {
                let (r, gb) = out.split_at_mut(w * h);
                let (g, bl) = gb.split_at_mut(w * h);
                r.par_chunks_mut(w)
                    .zip(g.par_chunks_mut(w).zip(bl.par_chunks_mut(w)))
                    .enumerate()
                    .for_each(|(y, (rr, (gr, br)))| f.row(y, RowOut::Planar([rr, gr, br])));
            }
            FrameOut::Rgb8(out) => {
                out.par_chunks_mut(3 * w)
                    .enumerate()
                    .for_each(|(y, row)| f.row(y, RowOut::Rgb8(row)));
            }
        }
    }
}

/// One row of a [`FrameOut`].
enum RowOut<'a> {
    /// The R, G and B rows.
    Planar([&'a mut [f32]; 3]),
    /// `3·W` interleaved bytes.
    Rgb8(&'a mut [u8]),
}

/// A row's offsets `[a.u, a.v, b.u, b.v]` and correction `[logit, r, g, b]` on the offset
/// grid's columns, interpolated vertically, and the start of its nearest grid row (for the
/// agreement exceptions).
struct RowOffsets {
    uv: [Vec<f32>; 4],
    corr: Option<[Vec<f32>; 4]>,
    except_row: usize,
}

/// `round(255·v)` of `v` clamped to [0, 1], rounding half away from zero exactly as
/// `f32::round` does, without its libm call (the portable x86-64 baseline has no rounding
/// instruction): truncate `x + 0.5`, and step back where that sum was rounded up to the next
/// integer.
#[inline]
pub fn to_byte(v: f32) -> u8 {
    let x = v.clamp(0.0, 1.0) * 255.0;
    let k = (x + 0.5) as u8;
    // `k − ½` is exact, so is the comparison: `x` below it means the sum was rounded up.
    if x < f32::from(k) - 0.5 {
        k - 1
    } else {
        k
    }
}

/// What one frame's rows are rendered from: the packed views, their offsets and exposure-weight
/// tables, the upsampling tables of the offset grid and the optional correction.
struct Frame<'a> {
    a: &'a Packed,
    b: &'a Packed,
    da: &'a Flow,
    db: &'a Flow,
    corr: Option<BlendPlanes<'a>>,
    /// `1 / agree.tol` (0: no agreement averaging).
    inv_agree: f32,
    /// Offset-grid cells without it.
    except: Option<&'a [bool]>,
    wt_a: RowWeights,
    wt_b: RowWeights,
    tx: Vec<(usize, usize, f32)>,
    ty: Vec<(usize, usize, f32)>,
    /// The column tables of the AVX2 loop, where it runs.
    #[cfg(target_arch = "x86_64")]
    simd: Option<avx2::Columns>,
}

impl<'a> Frame<'a> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        a: &'a Packed,
        b: &'a Packed,
        da: &'a Flow,
        db: &'a Flow,
        [ta, tb]: [f32; 2],
        tau: f32,
        corr: Option<BlendPlanes<'a>>,
        agree: Agreement<'a>,
    ) -> Self {
        let (w, h) = (a.w, a.h);
        assert_eq!((b.w, b.h), (w, h), "render: views of different sizes");
        let tx = table(w, da.u.w);
        Self {
            a,
            b,
            da,
            db,
            corr,
            inv_agree: if agree.tol > 0.0 {
                1.0 / agree.tol
            } else {
                0.0
            },
            except: agree.except,
            wt_a: RowWeights::new(h, ta, tau, false),
            wt_b: RowWeights::new(h, tb, tau, true),
            #[cfg(target_arch = "x86_64")]
            simd: avx2::Columns::new(&tx, a, corr.is_none()),
            tx,
            ty: table(h, da.u.h),
        }
    }

    /// The offsets (and correction) of row `y`, interpolated vertically once.
    fn row_offsets(&self, y: usize) -> RowOffsets {
        let (y0, y1, fy) = self.ty[y];
        let lerp_row = |p: &Plane| -> Vec<f32> {
            let (r0, r1) = (p.row(y0), p.row(y1));
            r0.iter().zip(r1).map(|(&a, &b)| a + fy * (b - a)).collect()
        };
        let (da, db) = (self.da, self.db);
        RowOffsets {
            uv: [&da.u, &da.v, &db.u, &db.v].map(lerp_row),
            corr: self
                .corr
                .map(|c| [c.logit, c.residual[0], c.residual[1], c.residual[2]].map(lerp_row)),
            except_row: if fy < 0.5 { y0 } else { y1 } * da.u.w,
        }
    }

    /// Whether pixel `x` of a row is averaged by agreement (the nearest offset-grid cell is
    /// not excepted).
    #[inline]
    fn averaged(&self, ro: &RowOffsets, x0: usize, x1: usize, fx: f32) -> bool {
        self.inv_agree > 0.0
            && self.except.is_none_or(|e| {
                let gx = if fx < 0.5 { x0 } else { x1 };
                !e[ro.except_row + gx]
            })
    }

    /// Renders row `y` into `out`: the AVX2 loop where the CPU has it, then the scalar one.
    fn row(&self, y: usize, mut out: RowOut<'_>) {
        let ro = self.row_offsets(y);
        let done = self.row_simd(y, &ro, &mut out);
        match out {
            RowOut::Planar([rr, gr, br]) => self.row_scalar(y, &ro, done, |x, [cr, cg, cb]| {
                rr[x] = cr;
                gr[x] = cg;
                br[x] = cb;
            }),
            RowOut::Rgb8(row) => self.row_scalar(y, &ro, done, |x, [cr, cg, cb]| {
                row[3 * x] = to_byte(cr);
                row[3 * x + 1] = to_byte(cg);
                row[3 * x + 2] = to_byte(cb);
            }),
        }
    }

    /// The first pixels of row `y`, eight at a time, where the CPU has AVX2 and the frame has
    /// no learned correction; returns how many it rendered.
    #[cfg(target_arch = "x86_64")]
    fn row_simd(&self, y: usize, ro: &RowOffsets, out: &mut RowOut<'_>) -> usize {
        match &self.simd {
            // SAFETY: `simd` is only set where the CPU has AVX2 (`avx2::Columns::new`).
            Some(cols) => unsafe { avx2::row(self, cols, y, ro, out) },
            None => 0,
        }
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn row_simd(&self, _: usize, _: &RowOffsets, _: &mut RowOut<'_>) -> usize {
        0
    }

    /// Renders pixels `start..W` of row `y`: `put(x, rgb)`, `rgb` clamped to [0, 1].
    #[inline]
    fn row_scalar(
        &self,
        y: usize,
        ro: &RowOffsets,
        start: usize,
        mut put: impl FnMut(usize, [f32; 3]),
    ) {
        let (a, b) = (self.a, self.b);
        let (w, h) = (a.w, a.h);
        let (wm, hmax) = ((w - 1) as f32, (h - 1) as f32);
        let [au, av, bu, bv] = &ro.uv;
        // [logit, r, g, b] of this row, when corrected.
        let crow = ro.corr.as_ref();
        let at_x = |r: &[f32], x0: usize, x1: usize, fx: f32| r[x0] + fx * (r[x1] - r[x0]);
        let yf = y as f32;
        for x in start..w {
            let (x0, x1, fx) = self.tx[x];
            // e^{L/2}: 1 exactly without a correction (or with L = 0).
            let k = crow.map_or(1.0, |c| (0.5 * at_x(&c[0], x0, x1, fx)).exp());
            let xf = x as f32;
            let qa = (
                (xf + at_x(au, x0, x1, fx)).max(0.0).min(wm),
                (yf + at_x(av, x0, x1, fx)).max(0.0).min(hmax),
            );
            let qb = (
                (xf + at_x(bu, x0, x1, fx)).max(0.0).min(wm),
                (yf + at_x(bv, x0, x1, fx)).max(0.0).min(hmax),
            );
            let wa = self.wt_a.at(qa.1) * k;
            let wb = self.wt_b.at(qb.1) / k;
            let mut acc = [0.0f32; 4];
            let mut wsum = 0.0f32;
            if self.averaged(ro, x0, x1, fx) {
                let (sa, sb) = (a.at(qa.0, qa.1), b.at(qb.0, qb.1));
                let diff = (sa[0] - sb[0]).abs() + (sa[1] - sb[1]).abs() + (sa[2] - sb[2]).abs();
                let d2 = {
                    let d = diff * (self.inv_agree / 3.0);
                    d * d
                };
                let c = 1.0 / (1.0 + d2 + 0.5 * d2 * d2);
                let p = (1.0 - c) * (wa / (wa + wb)) + 0.5 * c;
                for ((o, &x), &y) in acc.iter_mut().zip(&sa).zip(&sb) {
                    *o = y + p * (x - y);
                }
                wsum = 1.0;
            } else {
                if wa >= NEGLIGIBLE * wb {
                    let s = a.at(qa.0, qa.1);
                    for (o, v) in acc.iter_mut().zip(s) {
                        *o += wa * v;
                    }
                    wsum += wa;
                }
                if wb >= NEGLIGIBLE * wa {
                    let s = b.at(qb.0, qb.1);
                    for (o, v) in acc.iter_mut().zip(s) {
                        *o += wb * v;
                    }
                    wsum += wb;
                }
            }
            let inv = 1.0 / wsum;
            let res = crow.map_or([0.0; 3], |c| {
                [
                    at_x(&c[1], x0, x1, fx),
                    at_x(&c[2], x0, x1, fx),
                    at_x(&c[3], x0, x1, fx),
                ]
            });
            put(
                x,
                [
                    (acc[0] * inv + res[0]).clamp(0.0, 1.0),
                    (acc[1] * inv + res[1]).clamp(0.0, 1.0),
                    (acc[2] * inv + res[2]).clamp(0.0, 1.0),
                ],
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tabulated weights match `exp(−((a − t)/τ)²) + 1e-4` on any row, for short and tall
    /// frames and narrow and wide tolerances.
    #[test]
    fn row_weight_tables_match_the_exact_gaussian() {
        for (h, t, tau) in [
            (64usize, 0.5f32, 0.05f32),
            (480, 0.1, 0.05),
            (33, 0.9, 0.01),
        ] {
            for b2t in [false, true] {
                let lut = RowWeights::new(h, t, tau, b2t);
                for k in 0..=997 {
                    let y = (h - 1) as f32 * k as f32 / 997.0;
                    let a = y / (h - 1) as f32;
                    let a = if b2t { 1.0 - a } else { a };
                    let exact = (-((a - t) / tau).powi(2)).exp() + 1e-4;
                    let got = lut.at(y);
                    assert!(
                        (got - exact).abs() < 1e-5,
                        "h {h} t {t} y {y}: {got} vs {exact}"
                    );
                }
            }
        }
    }

    /// The renderer equals the blend written out per pixel (both views always sampled, exact
    /// weights) to well below 8-bit quantisation, with and without a correction.
    #[test]
    fn render_matches_the_per_pixel_formula() {
        let (w, h) = (37usize, 29usize);
        let tex = |k: f32| {
            [0.0f32, 1.0, 2.0].map(|c| {
                Plane::from_fn(w, h, |x, y| {
                    0.5 + 0.4 * ((x as f32 * 0.37 + k + c) * (y as f32 * 0.21 - c)).sin()
                })
            })
        };
        let (a, b) = (tex(0.0), tex(1.3));
        let grid = (11usize, 9usize);
        let field = |s: f32| Flow {
            u: Plane::from_fn(grid.0, grid.1, |x, y| s * (x as f32 - 4.0) + 0.3 * y as f32),
            v: Plane::from_fn(grid.0, grid.1, |x, y| s * (y as f32 - 3.0) - 0.2 * x as f32),
        };
        let (da, db) = (field(0.7), field(-0.5));
        let logit = Plane::from_fn(grid.0, grid.1, |x, y| 0.3 * x as f32 - 0.2 * y as f32);
        let res = Plane::from_fn(grid.0, grid.1, |x, _| 0.01 * x as f32);
        let (t, tau) = (0.4f32, 0.05f32);
        for corr in [
            None,
            Some(BlendPlanes {
                logit: &logit,
                residual: [&res, &res, &res],
            }),
        ] {
            let out = render_corrected(&a, &b, &da, &db, t, tau, corr);
            let up = |p: &Plane| p.resize(w, h);
            let (au, av, bu, bv) = (up(&da.u), up(&da.v), up(&db.u), up(&db.v));
            let (lg, rs) = (up(&logit), up(&res));
            for y in 0..h {
                for x in 0..w {
                    let k = corr.map_or(1.0, |_| (0.5 * lg.at(x, y)).exp());
                    let view = |img: &[Plane; 3], u: &Plane, v: &Plane, b2t: bool, k: f32| {
                        let qx = (x as f32 + u.at(x, y)).clamp(0.0, (w - 1) as f32);
                        let qy = (y as f32 + v.at(x, y)).clamp(0.0, (h - 1) as f32);
                        let at = qy / (h - 1) as f32;
                        let at = if b2t { 1.0 - at } else { at };
                        let wt = ((-((at - t) / tau).powi(2)).exp() + 1e-4) * k;
                        (wt, img.each_ref().map(|p| p.sample(qx, qy)))
                    };
                    let (wa, sa) = view(&a, &au, &av, false, k);
                    let (wb, sb) = view(&b, &bu, &bv, true, 1.0 / k);
                    for c in 0..3 {
                        let r = corr.map_or(0.0, |_| rs.at(x, y));
                        let want = ((wa * sa[c] + wb * sb[c]) / (wa + wb) + r).clamp(0.0, 1.0);
                        let got = out[c * w * h + y * w + x];
                        assert!(
                            (got - want).abs() < 1e-4,
                            "({x}, {y}, {c}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    /// `to_byte` is `f32::round` of `255·clamp(v)` everywhere: a sweep of 64 ulps around every
    /// rounding boundary `(k + ½)/255`, the ends and outside [0, 1], and a dense grid.
    #[test]
    fn byte_rounding_is_exactly_f32_round() {
        let exact = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        let mut values = vec![-1.0f32, -0.0, 0.0, 1.0, 1.5, f32::NAN, f32::INFINITY];
        for k in 0..255 {
            let mid = (k as f32 + 0.5) / 255.0;
            let bits = mid.to_bits();
            values.extend((bits - 64..bits + 64).map(f32::from_bits));
        }
        values.extend((0..=1_000_000).map(|i| i as f32 / 1e6));
        for v in values {
            assert_eq!(to_byte(v), exact(v), "v = {v:e} ({:#x})", v.to_bits());
        }
    }

    /// The 8-bit renderer writes `to_byte` of the float renderer's pixels, interleaved.
    #[test]
    fn rgb8_rendering_rounds_the_float_frame() {
        let (w, h) = (23usize, 17usize);
        let img = |k: f32| {
            [0.0f32, 1.0, 2.0].map(|c| {
                Plane::from_fn(w, h, |x, y| {
                    0.5 + 0.5 * ((x as f32 + k) * 0.3 + c * y as f32).sin()
                })
            })
        };
        let (a, b) = (Packed::new(&img(0.0)), Packed::new(&img(2.0)));
        let field = |s: f32| Flow {
            u: Plane::from_fn(6, 5, |x, y| s * x as f32 - 0.4 * y as f32),
            v: Plane::from_fn(6, 5, |x, y| s * y as f32 + 0.1 * x as f32),
        };
        let (da, db) = (field(0.9), field(-0.6));
        // Both blends: the exposure-time one and agreement averaging.
        for agree in [0.0, 0.04] {
            let mut planar = vec![0.0f32; 3 * w * h];
            let out = FrameOut::Planar(&mut planar);
            let agree = Agreement {
                tol: agree,
                except: None,
            };
            render_into(&a, &b, &da, &db, [0.3; 2], 0.05, agree, None, out);
            let mut bytes = vec![0u8; 3 * w * h];
            render_into(
                &a,
                &b,
                &da,
                &db,
                [0.3; 2],
                0.05,
                agree,
                None,
                FrameOut::Rgb8(&mut bytes),
            );
            for i in 0..w * h {
                for c in 0..3 {
                    assert_eq!(
                        bytes[3 * i + c],
                        to_byte(planar[c * w * h + i]),
                        "agree {}, pixel {i}, channel {c}",
                        agree.tol
                    );
                }
            }
        }
    }

    /// The AVX2 fixed point gives the scalar loop's offsets bit for bit: grids that are and are
    /// not multiples of 8 wide, positions pushed off every side of the velocity field (clamped
    /// reads), both views, several times, and a NaN in the field (kept, as the scalar loop does).
    #[test]
    fn simd_offsets_equal_the_scalar_loop() {
        if !crate::simd::avx2() {
            eprintln!("no AVX2 here (or DRSC_SIMD=off): only the scalar loop runs");
            return;
        }
        let (fw, fh) = (23usize, 17usize);
        let mut v = Flow {
            u: Plane::from_fn(fw, fh, |x, y| {
                40.0 * ((x as f32 * 0.37).sin() + 0.02 * y as f32)
            }),
            v: Plane::from_fn(fw, fh, |x, y| {
                -30.0 * (y as f32 * 0.29 + x as f32 * 0.1).cos()
            }),
        };
        v.u.data[5 * fw + 9] = f32::NAN;
        let bits = |f: &Flow| -> Vec<u32> {
            f.u.data
                .iter()
                .chain(&f.v.data)
                .map(|x| if x.is_nan() { u32::MAX } else { x.to_bits() })
                .collect()
        };
        let mut nan = false;
        for (w, h) in [(160usize, 120usize), (101, 77)] {
            for grid in [(16usize, 12usize), (21, 13), (5, 4)] {
                let (sx, sy) = (w as f32 / grid.0 as f32, h as f32 / grid.1 as f32);
                let xs: Vec<f32> = (0..grid.0).map(|x| (x as f32 + 0.5) * sx - 0.5).collect();
                let ys: Vec<f32> = (0..grid.1).map(|y| (y as f32 + 0.5) * sy - 0.5).collect();
                for b2t in [false, true] {
                    for t in [0.0f32, 0.37, 1.0] {
                        let run = |simd| offsets_at_with(&v, (w, h), (&xs, &ys), t, b2t, 3, simd);
                        let (s, a) = (run(false), run(true));
                        assert!(
                            bits(&s) == bits(&a),
                            "{w}x{h}, grid {grid:?}, b2t {b2t}, t {t}: the AVX2 offsets differ"
                        );
                        nan |= s.u.data.iter().any(|x| x.is_nan());
                    }
                }
            }
        }
        assert!(nan, "the NaN in the field never reached an offset");
    }

    /// The AVX2 row loop renders exactly the scalar loop's frames (floats and bytes): widths
    /// that are and are not multiples of 8, offsets that leave the image on every side, times
    /// at which one view is negligible, both blends and agreement exceptions.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn simd_rows_equal_the_scalar_loop() {
        let mut compared = 0usize;
        for (w, h) in [(45usize, 31usize), (8, 9), (5, 7), (64, 40)] {
            // b2t is t2b with small differences on the left and large ones on the right, so
            // that the agreement gate takes every value.
            let tex = |k: f32| {
                [0.0f32, 1.0, 2.0].map(|c| {
                    Plane::from_fn(w, h, |x, y| {
                        let v = 0.5 + 0.6 * ((x as f32 * 0.41 + c) * (y as f32 * 0.27 - c)).sin();
                        let d = k * (x as f32 / w as f32).powi(2) * ((x * 7 + y * 3) as f32).cos();
                        (v + d).clamp(0.0, 1.0)
                    })
                })
            };
            let (a, b) = (Packed::new(&tex(0.0)), Packed::new(&tex(0.3)));
            let grid = (7usize, 6usize);
            let field = |s: f32| Flow {
                u: Plane::from_fn(grid.0, grid.1, |x, y| s * (x as f32 - 3.0) * 3.0 + y as f32),
                v: Plane::from_fn(grid.0, grid.1, |x, y| s * (y as f32 - 2.5) * 4.0 - x as f32),
            };
            let (da, db) = (field(1.3), field(-0.9));
            let except: Vec<bool> = (0..grid.0 * grid.1).map(|k| k % 3 == 1).collect();
            // The last: b2t's readout starts a tenth of a readout late.
            for t in [[0.0f32; 2], [0.3; 2], [0.5; 2], [1.0; 2], [0.45, 0.35]] {
                for (tol, ex) in [(0.0, None), (0.04, None), (0.04, Some(&except[..]))] {
                    let agree = Agreement { tol, except: ex };
                    let simd = Frame::new(&a, &b, &da, &db, t, 0.05, None, agree);
                    let mut scalar = Frame::new(&a, &b, &da, &db, t, 0.05, None, agree);
                    if simd.simd.is_none() {
                        eprintln!("no AVX2 on this CPU: nothing to compare");
                        return;
                    }
                    scalar.simd = None;
                    let planar = |f: &Frame<'_>| {
                        let mut o = vec![0.0f32; 3 * w * h];
                        f.render(FrameOut::Planar(&mut o));
                        o
                    };
                    let bytes = |f: &Frame<'_>| {
                        let mut o = vec![0u8; 3 * w * h];
                        f.render(FrameOut::Rgb8(&mut o));
                        o
                    };
                    let (got, want) = (planar(&simd), planar(&scalar));
                    for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                        assert!(g == e, "{w}x{h} t {t:?} tol {tol} float {i}: {g} vs {e}");
                    }
                    assert_eq!(bytes(&simd), bytes(&scalar), "{w}x{h} t {t:?} tol {tol}");
                    compared += 1;
                }
            }
        }
        assert_eq!(compared, 60);
    }

    /// Agreement averaging: the renderer equals its per-pixel formula; views that show the same
    /// scene with independent noise are averaged (about half the noise variance of one view),
    /// and views that disagree keep the exposure-time blend.
    #[test]
    fn agreement_averaging_halves_independent_noise_and_keeps_disagreement() {
        let (w, h) = (48usize, 40usize);
        // A deterministic hash noise of amplitude `amp` (uniform, zero mean): SplitMix64 of
        // the sample's index.
        let noise = |x: usize, y: usize, c: usize, seed: u32, amp: f32| {
            let mut z = ((((u64::from(seed) * 3 + c as u64) * h as u64 + y as u64) * w as u64
                + x as u64)
                .wrapping_add(1))
            .wrapping_mul(0x9e37_79b9_7f4a_7c15);
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            amp * ((z >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0
        };
        let scene = |x: usize, y: usize, c: usize| {
            0.5 + 0.3 * ((x as f32 * 0.3 + c as f32) * 0.5).sin() * (y as f32 * 0.2).cos()
        };
        let view = |seed: u32, shift: f32| {
            [0, 1, 2].map(|c| {
                Plane::from_fn(w, h, |x, y| {
                    scene(x, y, c) + shift + noise(x, y, c, seed, 0.02)
                })
            })
        };
        let zero = Flow::zeros(8, 8);
        let clean: Vec<f32> = (0..3)
            .flat_map(|c| (0..h).flat_map(move |y| (0..w).map(move |x| scene(x, y, c))))
            .collect();
        // Every other row of the 8×8 offset grid excepted, when `except`.
        let rows: Vec<bool> = (0..64).map(|k| (k / 8) % 2 == 1).collect();
        let render = |a: &[Plane; 3], b: &[Plane; 3], tol: f32, except: bool| {
            let mut out = vec![0.0f32; 3 * w * h];
            let (pa, pb) = (Packed::new(a), Packed::new(b));
            let agree = Agreement {
                tol,
                except: except.then_some(&rows[..]),
            };
            let frame = FrameOut::Planar(&mut out);
            render_into(&pa, &pb, &zero, &zero, [0.0; 2], 0.05, agree, None, frame);
            out
        };
        // Over the rows where the exposure-time blend takes one view alone (elsewhere both
        // weights are at their floor and it averages already).
        let one_sided = |y: usize| {
            let ya = y as f32 / (h - 1) as f32;
            let wa = (-(ya / 0.05).powi(2)).exp() + 1e-4;
            let wb = (-((1.0 - ya) / 0.05).powi(2)).exp() + 1e-4;
            wa.max(wb) > 100.0 * wa.min(wb)
        };
        let mse = |o: &[f32]| {
            let (mut s, mut n) = (0.0f32, 0usize);
            for c in 0..3 {
                for y in (0..h).filter(|&y| one_sided(y)) {
                    for x in 0..w {
                        let k = c * w * h + y * w + x;
                        s += (o[k] - clean[k]) * (o[k] - clean[k]);
                        n += 1;
                    }
                }
            }
            s / n.max(1) as f32
        };
        let (a, b) = (view(1, 0.0), view(2, 0.0));
        // The formula, pixel by pixel (zero offsets: both views read at the pixel itself).
        let agree = 0.04f32;
        let avg = render(&a, &b, agree, false);
        for y in 0..h {
            let ya = y as f32 / (h - 1) as f32;
            let wa = (-(ya / 0.05).powi(2)).exp() + 1e-4;
            let wb = (-((1.0 - ya) / 0.05).powi(2)).exp() + 1e-4;
            for x in 0..w {
                let sa: Vec<f32> = (0..3).map(|c| a[c].at(x, y)).collect();
                let sb: Vec<f32> = (0..3).map(|c| b[c].at(x, y)).collect();
                let d = (0..3).map(|c| (sa[c] - sb[c]).abs()).sum::<f32>() / (3.0 * agree);
                let gate = 1.0 / (1.0 + d * d + 0.5 * d.powi(4));
                let p = (1.0 - gate) * wa / (wa + wb) + 0.5 * gate;
                for c in 0..3 {
                    let want = (p * sa[c] + (1.0 - p) * sb[c]).clamp(0.0, 1.0);
                    let got = avg[c * w * h + y * w + x];
                    assert!((got - want).abs() < 1e-4, "({x}, {y}) {c}: {got} vs {want}");
                }
            }
        }
        // At t = 0 the exposure-time blend takes t2b alone on most rows: its noise stays.
        let one = mse(&render(&a, &b, 0.0, false));
        let two = mse(&avg);
        assert!(two < 0.65 * one, "noise variance {two:e} against {one:e}");
        // Views 0.3 apart (an occlusion, a wrong motion): the gate closes.
        let far = view(2, 0.3);
        let (blend, gated) = (render(&a, &far, 0.0, false), render(&a, &far, agree, false));
        let gap = blend
            .iter()
            .zip(&gated)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(gap < 2e-3, "disagreeing views averaged: {gap}");
        // Excepted cells keep the exposure-time blend exactly; the others are averaged.
        let (plain, partly) = (render(&a, &b, 0.0, false), render(&a, &b, agree, true));
        for y in 0..h {
            // The pixel's nearest cell row on the 8-row grid (5 pixels per cell).
            let excepted = ((y as f32 + 0.5) / 5.0 - 0.5).round().clamp(0.0, 7.0) as usize % 2 == 1;
            let row = |o: &[f32]| o[y * w..(y + 1) * w].to_vec();
            if excepted {
                assert_eq!(row(&partly), row(&plain), "row {y}");
            } else {
                assert_eq!(row(&partly), row(&avg), "row {y}");
            }
        }
    }

    /// The hypotheses' velocity-grid views: [`Packed::reduced`] is adaptive average pooling
    /// (libtorch's, on odd and even ratios), [`Packed::smoothed`] the `[1, 2, 1]/4` kernel with
    /// replicated borders, and [`Packed::means`] the channel means.
    #[test]
    fn reduced_views_are_average_pooling_and_smoothing_is_the_binomial_kernel() {
        let (w, h) = (23usize, 17usize);
        let img = [0.0f32, 1.0, 2.0].map(|c| {
            Plane::from_fn(w, h, |x, y| {
                0.5 + 0.4 * ((x as f32 * 0.61 + c) * (y as f32 * 0.33 - c)).sin()
            })
        });
        let p = Packed::new(&img);
        let t =
            crate::flow::plane::planes_to_tensor(&[&img[0], &img[1], &img[2]], tch::Device::Cpu);
        for (rw, rh) in [(11usize, 8usize), (7, 17), (23, 5), (23, 17)] {
            let r = p.reduced(rw, rh);
            assert_eq!(r.size(), (rw, rh));
            let want = t.adaptive_avg_pool2d([rh as i64, rw as i64]);
            for y in 0..rh {
                for x in 0..rw {
                    for c in 0..3 {
                        let e = want.double_value(&[0, c as i64, y as i64, x as i64]) as f32;
                        let got = r.px[y * rw + x][c];
                        assert!(
                            (got - e).abs() < 1e-5,
                            "{rw}x{rh} ({x},{y}) c{c}: {got} vs {e}"
                        );
                    }
                }
            }
        }
        let s = p.smoothed();
        let at = |x: isize, y: isize, c: usize| {
            img[c].at(
                x.clamp(0, w as isize - 1) as usize,
                y.clamp(0, h as isize - 1) as usize,
            )
        };
        let k = [0.25f32, 0.5, 0.25];
        for y in 0..h as isize {
            for x in 0..w as isize {
                for c in 0..3 {
                    let mut e = 0.0;
                    for (j, &ky) in k.iter().enumerate() {
                        for (i, &kx) in k.iter().enumerate() {
                            e += ky * kx * at(x + i as isize - 1, y + j as isize - 1, c);
                        }
                    }
                    let got = s.px[y as usize * w + x as usize][c];
                    assert!((got - e).abs() < 1e-5, "({x},{y}) c{c}: {got} vs {e}");
                }
            }
        }
        let m = p.means();
        for c in 0..3 {
            let e = img[c].data.iter().map(|&v| f64::from(v)).sum::<f64>() / (w * h) as f64;
            assert!((m[c] - e).abs() < 1e-9);
        }
    }
}
