//! Single-channel `f32` image buffers for the non-differentiable inference path (the fast flow
//! and the geometric corrector): row-major planes, border-clamped bilinear sampling, separable
//! blurs, resizing and the tensor boundary. Row loops run in parallel with rayon (inside the
//! caller's pool, see [`super::par`]).

use crate::{Error, Result};
use rayon::prelude::*;
use tch::{Device, Kind, Tensor};

/// A `w × h` single-channel image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Plane {
    pub w: usize,
    pub h: usize,
    pub data: Vec<f32>,
}

impl Plane {
    /// A plane filled with `v`.
    pub fn filled(w: usize, h: usize, v: f32) -> Self {
        Self {
            w,
            h,
            data: vec![v; w * h],
        }
    }

    /// Builds a plane from `f(x, y)`, rows in parallel.
    pub fn from_fn(w: usize, h: usize, f: impl Fn(usize, usize) -> f32 + Sync) -> Self {
        let mut data = vec![0.0; w * h];
        data.par_chunks_mut(w.max(1))
            .enumerate()
            .for_each(|(y, row)| {
                for (x, o) in row.iter_mut().enumerate() {
                    *o = f(x, y);
                }
            });
        Self { w, h, data }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.w + x]
    }

    #[inline]
    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.w..(y + 1) * self.w]
    }

    /// Bilinear sample at `(x, y)` (pixel centres at integers), the position clamped to the
    /// image (border behaviour, like `grid_sample(padding_mode="border", align_corners=True)`).
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> f32 {
        let x = x.clamp(0.0, (self.w - 1) as f32);
        let y = y.clamp(0.0, (self.h - 1) as f32);
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let x1 = (x0 + 1).min(self.w - 1);
        let y1 = (y0 + 1).min(self.h - 1);
        let (r0, r1) = (y0 * self.w, y1 * self.w);
        let d = &self.data;
        let top = d[r0 + x0] + fx * (d[r0 + x1] - d[r0 + x0]);
        let bot = d[r1 + x0] + fx * (d[r1 + x1] - d[r1 + x0]);
        top + fy * (bot - top)
    }

    /// [`Self::sample`] of this plane and `other` (same size) at one position, sharing the
    /// weights.
    #[inline]
    pub fn sample2(&self, other: &Plane, x: f32, y: f32) -> (f32, f32) {
        let x = x.clamp(0.0, (self.w - 1) as f32);
        let y = y.clamp(0.0, (self.h - 1) as f32);
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let x1 = (x0 + 1).min(self.w - 1);
        let y1 = (y0 + 1).min(self.h - 1);
        let (k00, k01) = (y0 * self.w + x0, y0 * self.w + x1);
        let (k10, k11) = (y1 * self.w + x0, y1 * self.w + x1);
        let s = |d: &[f32]| {
            let top = d[k00] + fx * (d[k01] - d[k00]);
            let bot = d[k10] + fx * (d[k11] - d[k10]);
            top + fy * (bot - top)
        };
        (s(&self.data), s(&other.data))
    }

    /// The values of this plane and `other` (same size) at the pixel nearest `(x, y)`, clamped
    /// to the plane.
    #[inline]
    pub fn nearest2(&self, other: &Plane, x: f32, y: f32) -> (f32, f32) {
        let x = (x + 0.5).clamp(0.0, (self.w - 1) as f32) as usize;
        let y = (y + 0.5).clamp(0.0, (self.h - 1) as f32) as usize;
        let k = y * self.w + x;
        (self.data[k], other.data[k])
    }

    /// Element-wise map of two planes of the same size.
    pub fn zip(&self, o: &Plane, f: impl Fn(f32, f32) -> f32 + Sync) -> Plane {
        debug_assert_eq!((self.w, self.h), (o.w, o.h));
        let mut data = vec![0.0; self.data.len()];
        data.par_iter_mut()
            .zip(self.data.par_iter().zip(o.data.par_iter()))
            .for_each(|(d, (&a, &b))| *d = f(a, b));
        Plane {
            w: self.w,
            h: self.h,
            data,
        }
    }

    /// Element-wise map.
    pub fn map(&self, f: impl Fn(f32) -> f32 + Sync) -> Plane {
        Plane {
            w: self.w,
            h: self.h,
            data: self.data.par_iter().map(|&a| f(a)).collect(),
        }
    }

    /// Separable Gaussian blur with replicate borders (radius ⌈3σ⌉); σ ≥ 3 uses three box
    /// passes of matching variance (cost independent of σ).
    pub fn blur(&self, sigma: f32) -> Plane {
        if sigma <= 0.0 || self.w == 0 || self.h == 0 {
            return self.clone();
        }
        if sigma >= 3.0 {
            return box_gauss(self, sigma);
        }
        let r = (3.0 * sigma).ceil() as isize;
        let mut k: Vec<f32> = (-r..=r)
            .map(|i| (-((i * i) as f32) / (2.0 * sigma * sigma)).exp())
            .collect();
        let s: f32 = k.iter().sum();
        k.iter_mut().for_each(|v| *v /= s);
        let (w, h) = (self.w, self.h);
        let clampx = |x: isize| x.clamp(0, w as isize - 1) as usize;
        let mut tmp = vec![0.0f32; w * h];
        let ru = r as usize;
        tmp.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
            let src = self.row(y);
            for (x, o) in out.iter_mut().enumerate() {
                *o = if x >= ru && x + ru < w {
                    // Interior: the window without clamping.
                    src[x - ru..=x + ru]
                        .iter()
                        .zip(&k)
                        .map(|(&s, &kv)| kv * s)
                        .sum()
                } else {
                    let mut acc = 0.0;
                    for (j, &kv) in k.iter().enumerate() {
                        acc += kv * src[clampx(x as isize + j as isize - r)];
                    }
                    acc
                };
            }
        });
        let mut data = vec![0.0f32; w * h];
        data.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
            for (j, &kv) in k.iter().enumerate() {
                let yy = (y as isize + j as isize - r).clamp(0, h as isize - 1) as usize;
                let src = &tmp[yy * w..(yy + 1) * w];
                for (o, &s) in out.iter_mut().zip(src) {
                    *o += kv * s;
                }
            }
        });
        Plane { w, h, data }
    }

    /// Bilinear resize to `w × h`, `align_corners=False` (as `upsample_bilinear2d`).
    pub fn resize(&self, w: usize, h: usize) -> Plane {
        if (w, h) == (self.w, self.h) {
            return self.clone();
        }
        let (sx, sy) = (self.w as f32 / w as f32, self.h as f32 / h as f32);
        let xs: Vec<(usize, usize, f32)> = (0..w).map(|x| src_index(x, sx, self.w)).collect();
        Plane::from_fn(w, h, |x, y| {
            let (y0, y1, fy) = src_index(y, sy, self.h);
            let (x0, x1, fx) = xs[x];
            let (r0, r1) = (self.row(y0), self.row(y1));
            let top = r0[x0] + fx * (r0[x1] - r0[x0]);
            let bot = r1[x0] + fx * (r1[x1] - r1[x0]);
            top + fy * (bot - top)
        })
    }

    /// 2×2 average down to `⌈w/2⌉ × ⌈h/2⌉` (odd sizes replicate the last row/column).
    pub fn down2(&self) -> Plane {
        let (w, h) = (self.w.div_ceil(2), self.h.div_ceil(2));
        let (lw, lh) = (self.w - 1, self.h - 1);
        Plane::from_fn(w, h, |x, y| {
            let (x0, y0) = (2 * x, 2 * y);
            let (x1, y1) = ((x0 + 1).min(lw), (y0 + 1).min(lh));
            0.25 * (self.at(x0, y0) + self.at(x1, y0) + self.at(x0, y1) + self.at(x1, y1))
        })
    }
}

/// The two source indices and the weight of the second for output index `i` of a resize by
/// `scale` (input/output), as PyTorch's `align_corners=False` bilinear.
#[inline]
fn src_index(i: usize, scale: f32, n: usize) -> (usize, usize, f32) {
    let s = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (s as usize).min(n - 1);
    let i1 = (i0 + 1).min(n - 1);
    (i0, i1, s - i0 as f32)
}

/// Gaussian approximation by three box blurs (Wells 1986), replicate borders.
fn box_gauss(p: &Plane, sigma: f32) -> Plane {
    let n = 3.0f32;
    let ideal = (12.0 * sigma * sigma / n + 1.0).sqrt();
    let mut wl = ideal.floor() as i32;
    if wl % 2 == 0 {
        wl -= 1;
    }
    let wu = wl + 2;
    let m = ((12.0 * sigma * sigma - n * (wl * wl) as f32 - 4.0 * n * wl as f32 - 3.0 * n)
        / (-4.0 * wl as f32 - 4.0))
        .round() as i32;
    let mut out = p.clone();
    for i in 0..3 {
        let r = (if i < m { wl } else { wu } - 1) / 2;
        out = box_pass(&out, r.max(0) as usize);
    }
    out
}

/// One box blur of radius `r` (horizontal then vertical), running sums, replicate borders.
fn box_pass(p: &Plane, r: usize) -> Plane {
    if r == 0 {
        return p.clone();
    }
    let (w, h) = (p.w, p.h);
    let inv = 1.0 / (2 * r + 1) as f32;
    let mut tmp = vec![0.0f32; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let src = p.row(y);
        let get = |i: isize| src[i.clamp(0, w as isize - 1) as usize];
        let mut acc: f32 = (-(r as isize)..=r as isize).map(get).sum();
        for (x, o) in out.iter_mut().enumerate() {
            *o = acc * inv;
            acc += get(x as isize + r as isize + 1) - get(x as isize - r as isize);
        }
    });
    // Vertical: running sums down the rows, one column strip per task, a whole strip row at a
    // time (contiguous, vectorised).
    let cols = 128;
    let strips: Vec<usize> = (0..w.div_ceil(cols)).collect();
    let parts: Vec<(usize, Vec<f32>)> = strips
        .par_iter()
        .map(|&s| {
            let (x0, x1) = (s * cols, ((s + 1) * cols).min(w));
            let cw = x1 - x0;
            let row = |y: isize| {
                let y = y.clamp(0, h as isize - 1) as usize;
                &tmp[y * w + x0..y * w + x1]
            };
            let mut acc = vec![0.0f32; cw];
            for y in -(r as isize)..=r as isize {
                acc.iter_mut().zip(row(y)).for_each(|(a, &v)| *a += v);
            }
            let mut out = vec![0.0f32; cw * h];
            for (y, o) in out.chunks_exact_mut(cw).enumerate() {
                o.iter_mut().zip(&acc).for_each(|(o, &a)| *o = a * inv);
                let (add, sub) = (
                    row(y as isize + r as isize + 1),
                    row(y as isize - r as isize),
                );
                for ((a, &p), &m) in acc.iter_mut().zip(add).zip(sub) {
                    *a += p - m;
                }
            }
            (x0, out)
        })
        .collect();
    let mut data = vec![0.0f32; w * h];
    for (x0, out) in parts {
        let cw = out.len() / h.max(1);
        for y in 0..h {
            data[y * w + x0..y * w + x0 + cw].copy_from_slice(&out[y * cw..(y + 1) * cw]);
        }
    }
    Plane { w, h, data }
}

/// The channels of a `[1, C, H, W]` (or `[C, H, W]`) tensor as planes (copied to the CPU as
/// `f32`).
pub fn planes_from_tensor(t: &Tensor) -> Result<Vec<Plane>> {
    let s = t.size();
    let (c, h, w) = match s.as_slice() {
        [1, c, h, w] | [c, h, w] => (*c as usize, *h as usize, *w as usize),
        _ => {
            return Err(Error::InvalidArgument(format!(
                "expected a [1, C, H, W] image, got {s:?}"
            )))
        }
    };
    if h == 0 || w == 0 {
        return Err(Error::InvalidArgument(format!("empty image {s:?}")));
    }
    let flat = t
        .to_device(Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .view([-1]);
    let mut all = vec![0.0f32; c * h * w];
    flat.f_copy_data(&mut all, c * h * w)
        .map_err(|e| Error::InvalidArgument(format!("reading an image tensor: {e}")))?;
    Ok(all
        .chunks(h * w)
        .map(|d| Plane {
            w,
            h,
            data: d.to_vec(),
        })
        .collect())
}

/// Planes of one size as a `[1, C, H, W]` `f32` tensor on `dev`.
pub fn planes_to_tensor(planes: &[&Plane], dev: Device) -> Tensor {
    let (w, h) = (planes[0].w, planes[0].h);
    let mut all = Vec::with_capacity(planes.len() * w * h);
    for p in planes {
        all.extend_from_slice(&p.data);
    }
    Tensor::from_slice(&all)
        .view([1, planes.len() as i64, h as i64, w as i64])
        .to_device(dev)
}

/// Luma of RGB planes (`0.299 R + 0.587 G + 0.114 B`, the weights the tensor flow uses).
pub fn luma(r: &Plane, g: &Plane, b: &Plane) -> Plane {
    let data = r
        .data
        .par_iter()
        .zip(g.data.par_iter().zip(b.data.par_iter()))
        .map(|(&r, (&g, &b))| 0.299 * r + 0.587 * g + 0.114 * b)
        .collect();
    Plane {
        w: r.w,
        h: r.h,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The nearest pixel rounds half up and clamps to the plane, for both planes.
    #[test]
    fn nearest2_reads_the_nearest_pixel_clamped() {
        let (u, v) = (ramp(7, 5), ramp(7, 5).map(|x| -x));
        for &(x, y, (ix, iy)) in &[
            (2.49f32, 3.5f32, (2usize, 4usize)),
            (0.5, 0.49, (1, 0)),
            (-3.0, 9.0, (0, 4)),
            (40.0, -1.0, (6, 0)),
        ] {
            assert_eq!(
                u.nearest2(&v, x, y),
                (u.at(ix, iy), v.at(ix, iy)),
                "({x}, {y})"
            );
        }
    }

    fn ramp(w: usize, h: usize) -> Plane {
        Plane::from_fn(w, h, |x, y| (x as f32 * 0.37 + y as f32 * 1.3).sin())
    }

    #[test]
    fn resize_and_blur_match_libtorch() {
        let p = ramp(37, 23);
        let t = planes_to_tensor(&[&p], Device::Cpu);
        let up = t.upsample_bilinear2d([50, 61], false, None, None);
        let ours = planes_to_tensor(&[&p.resize(61, 50)], Device::Cpu);
        let d = f64::try_from((up - ours).abs().max()).unwrap();
        assert!(d < 1e-5, "resize differs by {d}");
        // Gaussian: symmetric, normalised, smooths; box approximation close to the exact one.
        let smooth = Plane::from_fn(64, 48, |x, y| (x as f32 * 0.15 + y as f32 * 0.1).sin());
        let exact = smooth.blur(2.9);
        let boxed = smooth.blur(3.0);
        // Away from the borders (3σ), where both replicate the edge differently.
        let mut diff = 0.0f32;
        for y in 9..48 - 9 {
            for x in 9..64 - 9 {
                let i = y * 64 + x;
                diff = diff.max((exact.data[i] - boxed.data[i]).abs());
            }
        }
        assert!(diff < 0.02, "box blur off by {diff}");
        let mean = |p: &Plane| p.data.iter().sum::<f32>() / p.data.len() as f32;
        let c = Plane::filled(20, 10, 0.7);
        assert!((mean(&c.blur(1.5)) - 0.7).abs() < 1e-5);
        assert!((mean(&c.blur(8.0)) - 0.7).abs() < 1e-5);
    }

    #[test]
    fn sample_clamps_and_interpolates() {
        let p = Plane::from_fn(4, 3, |x, y| (x + 10 * y) as f32);
        assert_eq!(p.sample(1.5, 1.0), 11.5);
        assert_eq!(p.sample(-3.0, -1.0), 0.0);
        assert_eq!(p.sample(9.0, 9.0), 23.0);
        assert_eq!(p.down2().data, vec![5.5, 7.5, 20.5, 22.5]);
    }

    #[test]
    fn tensor_round_trip_and_bad_shape() {
        let t = Tensor::rand([1, 3, 5, 7], (Kind::Float, Device::Cpu));
        let p = planes_from_tensor(&t).unwrap();
        let back = planes_to_tensor(&p.iter().collect::<Vec<_>>(), Device::Cpu);
        assert!(back.equal(&t));
        assert!(
            planes_from_tensor(&Tensor::zeros([2, 3, 4, 4], (Kind::Float, Device::Cpu))).is_err()
        );
    }
}
