//! The rig's residual misalignment, measured on the pair itself.
//!
//! A beam-splitter rig is never aligned exactly: without a calibration (`drsc calibrate`), or
//! with one made before the rig was knocked, the b2t view sits shifted, turned or scaled by a
//! fraction of a pixel to a few pixels against t2b. The velocity model reads that as motion:
//! a 1-px shift of b2t cost the `--hard` test split 5.3 dB (camera motion 9.8 dB).
//!
//! The pair measures it. t2b and b2t expose their middle rows at the same instant, so there the
//! flow between them is the rig's offset alone, whatever moves; near the middle row it is that
//! offset plus the velocity times a small readout gap, `f = c + factor·v`. Per column band the
//! rows near the middle give the intercept `c` (a robust line in `factor`), and across the bands
//! a line in `x` gives the shift, the scale (horizontal offsets growing with `x`) and the
//! rotation (vertical offsets growing with `x`) of a similarity ([`Misalignment`]). Its other
//! half (offsets growing with `y`) is what a uniform motion also produces, so one pair cannot
//! tell them apart: the similarity assumes a rig turns and scales, it does not shear.
//!
//! A flow vector counts by how well the image constrains its component (untextured pixels are
//! DIS's fill, not a measurement), a band only where most of its vectors lie on its line (an
//! object crossing it does not), and each of the four parameters only where it lies
//! 2.5 standard errors from zero, the bands' error growing with their velocity:
//! DIS's flow near the middle rows is biased by a few hundredths of the motion around it, and
//! that bias, not the rig, is what a fast object shows there.
//!
//! Where the similarity moves some corner of the frame by more than
//! [`super::GeometricParams::self_align`] pixels, and the two images' middle rows match better
//! through it than without it ([`Misalignment::confirmed`]: the check that keeps an aligned
//! rig's pairs as they are), b2t is resampled onto t2b (bicubic, as `--rig` does) and the
//! per-pair step runs again on the aligned pair.

use crate::flow::dis::Flow;
use crate::flow::plane::Plane;
use crate::warp::cubic::cubic_weights;
use rayon::prelude::*;

/// Rows whose readout gap `|1 − 2y/(H−1)|` is at most this measure the offset.
const BAND: f32 = 0.25;
/// Column bands across the frame.
const BANDS: usize = 12;
/// Columns and rows this close to the frame's edge are not used (the flow is weakest there).
const MARGIN: usize = 3;
/// A flow vector whose round trip through the backward flow misses by more (reduced-grid px)
/// is not used.
const ROUND_TRIP: f32 = 0.5;
/// Residual scale of the robust fits (reduced-grid px).
const HUBER: f32 = 0.25;
/// Less inlier weight than this in a band: the band gives no estimate …
const MIN_POINTS: usize = 24;
/// … nor a smaller share of its flow vectors than this.
const INLIERS: f32 = 0.8;
/// A band's intercept errs by about this (reduced-grid px) over 1000 flow vectors …
const NOISE: f32 = 0.05;
/// … and by this share of its velocity (reduced-grid px per readout).
const BIAS: f32 = 0.03;
/// A parameter of the similarity nearer zero than this many standard errors is zero.
const SIGNIFICANCE: f32 = 2.5;
/// Rows on each side of the middle that [`Misalignment::confirmed`] compares …
const MIDDLE_ROWS: usize = 2;
/// … and by how much (a share of the unshifted difference) the shift must lower theirs.
const CONFIRM: f64 = 0.02;

/// Whether a [`Misalignment::improvement`] confirms the misalignment tested (the middle rows'
/// difference at least 2 % lower above and below the middle).
pub fn confirms(improvement: Option<f64>) -> bool {
    improvement.is_some_and(|i| i > CONFIRM)
}

/// A small similarity from t2b to b2t pixels (full resolution, pixel centres at integers): the
/// b2t view shows t2b's pixel `(x, y)` at `(x, y) + shift(x, y)`, with
/// `shift = (tx + scale·dx − rotation·dy, ty + rotation·dx + scale·dy)` about the frame's
/// centre `(dx, dy) = (x − cx, y − cy)`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Misalignment {
    pub tx: f64,
    pub ty: f64,
    /// Relative scale minus one.
    pub scale: f64,
    /// Rotation, radians (small-angle).
    pub rotation: f64,
    /// The frame's centre, `((W−1)/2, (H−1)/2)`.
    pub centre: (f64, f64),
}

impl Misalignment {
    /// Where b2t shows t2b's pixel `(x, y)`, relative to it.
    pub fn shift(&self, x: f64, y: f64) -> (f64, f64) {
        let (dx, dy) = (x - self.centre.0, y - self.centre.1);
        (
            self.tx + self.scale * dx - self.rotation * dy,
            self.ty + self.rotation * dx + self.scale * dy,
        )
    }

    /// The largest shift over the frame (at a corner), pixels.
    pub fn largest_shift(&self) -> f64 {
        let (cx, cy) = self.centre;
        [
            (0.0, 0.0),
            (2.0 * cx, 0.0),
            (0.0, 2.0 * cy),
            (2.0 * cx, 2.0 * cy),
        ]
        .iter()
        .map(|&(x, y)| {
            let (u, v) = self.shift(x, y);
            u.hypot(v)
        })
        .fold(0.0, f64::max)
    }

    /// Measures the misalignment of a `w × h` pair from its t2b→b2t flow `f` and b2t→t2b flow
    /// `g` (any reduced grid of the frame's aspect, in that grid's pixels); `None` where the
    /// middle rows hold too little usable flow to say.
    pub fn estimate(luma: &Plane, f: &Flow, g: &Flow, size: (usize, usize)) -> Option<Self> {
        Measurement::of(luma, f, g, size, 0.0).map(|m| m.significant())
    }

    /// `[tx, ty, scale, rotation]`.
    pub fn params(&self) -> [f64; 4] {
        [self.tx, self.ty, self.scale, self.rotation]
    }

    /// The similarity of `[tx, ty, scale, rotation]` about `centre`.
    pub fn from_params([tx, ty, scale, rotation]: [f64; 4], centre: (f64, f64)) -> Self {
        Self {
            tx,
            ty,
            scale,
            rotation,
            centre,
        }
    }

    /// The composition of two small misalignments of one frame (`self` applied after `o`, to
    /// first order: their parameters add).
    pub fn plus(&self, o: &Self) -> Self {
        Self {
            tx: self.tx + o.tx,
            ty: self.ty + o.ty,
            scale: self.scale + o.scale,
            rotation: self.rotation + o.rotation,
            centre: self.centre,
        }
    }
    /// Whether b2t's middle rows match t2b's better with this misalignment than without, on
    /// the full-resolution planes `t`, `b` of one channel (both views expose their middle rows
    /// at nearly the same instant, so there the images differ by the rig alone): the absolute
    /// difference over the two rows above the middle, b2t scaled to t2b's mean there, sampled
    /// at the shifted positions (bicubic), must be at least 2 % below the unshifted one, and
    /// likewise over the two rows below. This rejects what a biased flow made up, and a fast
    /// vertical motion across the middle (which moves the rows above and below the other way).
    pub fn confirmed(&self, t: &Plane, b: &Plane) -> bool {
        confirms(self.improvement(t, b))
    }

    /// By how much b2t's middle rows match t2b's better through this misalignment than
    /// without it ([`Self::confirmed`]): the smaller of the rows above's and the rows below's
    /// relative drop in absolute difference (negative where it matches worse); `None` for a
    /// frame too small or too dark to tell.
    pub fn improvement(&self, t: &Plane, b: &Plane) -> Option<f64> {
        self.improvement_at(t, b, 0.0)
    }

    /// [`Self::improvement`] for a rig whose b2t camera starts reading `sync` readouts late
    /// ([`super::GeometricParams::sync_offset`]): the rows compared are those around row
    /// `(1 + sync)(H−1)/2`, where both views are read at the same instant.
    pub fn improvement_at(&self, t: &Plane, b: &Plane, sync: f32) -> Option<f64> {
        let (w, h) = (t.w, t.h);
        if w < 2 * MARGIN + 8 || h < 2 * MIDDLE_ROWS + 2 {
            return None;
        }
        // The rows just above and just below the simultaneous row (that row itself, where it
        // falls on one, in neither): motion shifts the two halves' content in opposite
        // directions, the rig in the same one.
        let c = (h - 1) as f64 * (1.0 + f64::from(sync)) / 2.0;
        let (lo, hi) = if c.fract() == 0.0 {
            (c - 1.0, c + 1.0)
        } else {
            (c.floor(), c.ceil())
        };
        if lo < (MIDDLE_ROWS - 1) as f64 || hi + (MIDDLE_ROWS - 1) as f64 > (h - 1) as f64 {
            return None;
        }
        let (top, bottom) = (lo as usize, hi as usize);
        let halves: [Vec<usize>; 2] = [
            (0..MIDDLE_ROWS).map(|k| top - k).collect(),
            (0..MIDDLE_ROWS).map(|k| bottom + k).collect(),
        ];
        let cols = MARGIN..w - MARGIN;
        let sum = |p: &Plane| -> f64 {
            halves
                .iter()
                .flatten()
                .map(|&y| {
                    p.row(y)[cols.clone()]
                        .iter()
                        .map(|&v| f64::from(v))
                        .sum::<f64>()
                })
                .sum()
        };
        let (mt, mb) = (sum(t), sum(b));
        if mb <= 0.0 {
            return None;
        }
        let k = mt / mb;
        let errors = |rows: &[usize]| {
            let (mut e0, mut e1) = (0.0, 0.0);
            for &y in rows {
                for x in cols.clone() {
                    let tv = f64::from(t.at(x, y));
                    e0 += (tv - k * f64::from(b.at(x, y))).abs();
                    let (u, v) = self.shift(x as f64, y as f64);
                    e1 += (tv - k * bicubic(b, x as f64 + u, y as f64 + v)).abs();
                }
            }
            (e0, e1)
        };
        let [(a0, a1), (b0, b1)] = [errors(&halves[0]), errors(&halves[1])];
        let drop = |e0: f64, e1: f64| if e0 > 0.0 { 1.0 - e1 / e0 } else { 0.0 };
        let better = drop(a0, a1).min(drop(b0, b1));
        tracing::debug!(
            above = ?(a0, a1),
            below = ?(b0, b1),
            better,
            "misalignment checked on the middle rows (unshifted, shifted)"
        );
        Some(better)
    }

    /// The b2t view resampled onto t2b's pixels: `out(x, y) = b(x + shift)` (bicubic, Keys
    /// a = −0.75 as `--rig`, positions clamped to the frame).
    pub fn aligned(&self, b: &[Plane; 3]) -> [Plane; 3] {
        let (w, h) = (b[0].w, b[0].h);
        let m = *self;
        let sample = |p: &Plane, x: usize, y: usize| {
            let (u, v) = m.shift(x as f64, y as f64);
            bicubic(p, x as f64 + u, y as f64 + v).clamp(0.0, 1.0) as f32
        };
        std::array::from_fn(|c| Plane::from_fn(w, h, |x, y| sample(&b[c], x, y)))
    }
}

/// One pair's measurement of the misalignment, before any parameter is dropped: the
/// parameters `[tx, ty, scale, rotation]` of [`Misalignment`] and their standard errors (an
/// infinite one where the bands could not say).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Measurement {
    pub value: [f64; 4],
    pub se: [f64; 4],
    /// The frame's centre, `((W−1)/2, (H−1)/2)`.
    pub centre: (f64, f64),
}

impl Measurement {
    /// Measures the misalignment of a `w × h` pair from its t2b→b2t flow `f` and b2t→t2b flow
    /// `g` (any reduced grid of the frame's aspect, in that grid's pixels); `None` where the
    /// middle rows hold too little usable flow to say. `sync`: the rig's trigger offset
    /// ([`super::GeometricParams::sync_offset`]), which moves the rows where the views are
    /// read at the same instant (the bands) to `(1 + sync)/2` of the frame.
    pub fn of(luma: &Plane, f: &Flow, g: &Flow, (w, h): (usize, usize), sync: f32) -> Option<Self> {
        let (sw, sh) = (f.u.w, f.u.h);
        if sw < 4 * MARGIN + BANDS || sh < 4 * MARGIN + 8 {
            return None;
        }
        let texture = Texture::new(luma);
        let hm = (sh - 1) as f32;
        let rows: Vec<usize> = (MARGIN..sh - MARGIN)
            .filter(|&y| (1.0 + sync - 2.0 * y as f32 / hm).abs() <= BAND)
            .collect();
        let span = (sw - 2 * MARGIN) as f32 / BANDS as f32;
        let cx = (sw - 1) as f32 / 2.0;
        let bands: Vec<Band> = (0..BANDS)
            .into_par_iter()
            .filter_map(|k| {
                let x0 = MARGIN + (k as f32 * span).round() as usize;
                let x1 = MARGIN + ((k + 1) as f32 * span).round() as usize;
                let mut pts = Vec::with_capacity((x1 - x0) * rows.len());
                for &y in &rows {
                    let factor = 1.0 + sync - 2.0 * y as f32 / hm;
                    for x in x0..x1 {
                        let (fx, fy) = (f.u.at(x, y), f.v.at(x, y));
                        let (qx, qy) = (x as f32 + fx, y as f32 + fy);
                        let (bx, by) = g.u.sample2(&g.v, qx, qy);
                        if (fx + bx).hypot(fy + by) <= ROUND_TRIP {
                            let (tu, tv) = texture.at(x, y);
                            pts.push((factor, fx, fy, tu, tv));
                        }
                    }
                }
                if pts.len() < MIN_POINTS {
                    return None;
                }
                let xs: Vec<f32> = pts.iter().map(|p| p.0).collect();
                let col = |f: fn(&(f32, f32, f32, f32, f32)) -> f32| {
                    pts.iter().map(f).collect::<Vec<_>>()
                };
                let (wu, wv) = (col(|p| p.3), col(|p| p.4));
                let (cu, nu) = weighted_robust_line(&xs, &col(|p| p.1), &wu)?;
                let (cv, nv) = weighted_robust_line(&xs, &col(|p| p.2), &wv)?;
                let (tu, tv): (f32, f32) = (wu.iter().sum(), wv.iter().sum());
                let n = nu.min(nv);
                let frac = (nu / tu.max(1e-6)).min(nv / tv.max(1e-6));
                // A band where many flow vectors leave the line is crossed by a motion
                // boundary (an object in front of the background): its intercept is not the
                // rig's.
                (n >= MIN_POINTS as f32 && frac >= INLIERS).then(|| Band {
                    x: 0.5 * (x0 + x1 - 1) as f32 - cx,
                    c: [cu.0, cv.0],
                    slope: cu.1.hypot(cv.1),
                    n,
                })
            })
            .collect();
        if bands.len() < BANDS / 2 {
            return None;
        }
        let [[tx, scale], [ty, rotation]] = [0, 1].map(|k| line_fit(&bands, k));
        // Reduced-grid pixels → full-resolution ones (both grids share the frame's centre).
        let (kx, ky) = (w as f64 / sw as f64, h as f64 / sh as f64);
        let k = [kx, ky, 1.0, ky / kx];
        let params = [tx, ty, scale, rotation];
        Some(Self {
            value: std::array::from_fn(|i| params[i].0 * k[i]),
            se: std::array::from_fn(|i| params[i].1 * k[i]),
            centre: ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0),
        })
    }

    /// The similarity of the parameters that lie 2.5 standard errors or more from
    /// zero (the others zero).
    pub fn significant(&self) -> Misalignment {
        let z = f64::from(SIGNIFICANCE);
        let p: [f64; 4] = std::array::from_fn(|i| {
            if self.value[i].abs() >= z * self.se[i] {
                self.value[i]
            } else {
                0.0
            }
        });
        Misalignment::from_params(p, self.centre)
    }

    /// The same measurement of a pair whose b2t view had already been resampled by `applied`
    /// (its values, measured on the resampled view, are what remained), as one of the rig.
    pub fn plus(&self, applied: &Misalignment) -> Self {
        let a = applied.params();
        Self {
            value: std::array::from_fn(|i| self.value[i] + a[i]),
            ..*self
        }
    }
}

/// `p` at `(x, y)`, bicubic (Keys a = −0.75), the taps clamped to the plane.
fn bicubic(p: &Plane, x: f64, y: f64) -> f64 {
    let (w, h) = (p.w as i64, p.h as i64);
    let (x0, y0) = (x.floor(), y.floor());
    let (wx, wy) = (cubic_weights(x - x0), cubic_weights(y - y0));
    let tap = |base: f64, k: usize, n: i64| (base as i64 + k as i64 - 1).clamp(0, n - 1) as usize;
    let mut s = 0.0;
    for (j, wyj) in wy.iter().enumerate() {
        let row = p.row(tap(y0, j, h));
        let acc: f64 = (0..4).map(|k| wx[k] * f64::from(row[tap(x0, k, w)])).sum();
        s += wyj * acc;
    }
    s
}

/// How well the image constrains each flow component, per pixel: the local mean of the squared
/// horizontal and vertical gradients (σ 2 px), as a weight in [0, 1] (1 from a slope of about
/// 5 levels of 255 per pixel). In flat or striped regions DIS fills in a component from the
/// neighbourhood, and such a fill near the middle row is no measurement of the rig.
struct Texture {
    xx: Plane,
    yy: Plane,
}

impl Texture {
    /// Squared gradient (intensities in [0, 1]) at which a component counts fully.
    const FULL: f32 = 1.5e-5;

    fn new(img: &Plane) -> Self {
        let (w, h) = (img.w, img.h);
        let sq = |vertical: bool| {
            Plane::from_fn(w, h, |x, y| {
                let d = if vertical {
                    img.at(x, (y + 1).min(h - 1)) - img.at(x, y.saturating_sub(1))
                } else {
                    img.at((x + 1).min(w - 1), y) - img.at(x.saturating_sub(1), y)
                };
                0.25 * d * d
            })
            .blur(2.0)
        };
        let (xx, yy) = rayon::join(|| sq(false), || sq(true));
        Self { xx, yy }
    }

    /// `(weight of f_x, weight of f_y)` at `(x, y)`.
    fn at(&self, x: usize, y: usize) -> (f32, f32) {
        let k = |v: f32| (v / Self::FULL).min(1.0);
        (k(self.xx.at(x, y)), k(self.yy.at(x, y)))
    }
}

/// One column band's measurement: its centre column (from the frame's centre), the intercepts
/// of `f_x` and `f_y` at the middle row, the velocity (the lines' slope, its length) and the
/// number of flow vectors on the lines.
struct Band {
    x: f32,
    c: [f32; 2],
    slope: f32,
    n: f32,
}

/// The line `c_k(x) = t + m·x` through the bands' intercepts of component `k`, each weighted
/// by its expected error (the flow's noise over its `n` vectors, and an error that grows with
/// the band's velocity: DIS's flow near the middle row is biased by a few hundredths of the
/// motion), robustly (Huber on the normalised residual): `[(t, its standard error), (m, its
/// standard error)]`, the errors infinite where the bands do not spread.
fn line_fit(bands: &[Band], k: usize) -> [(f64, f64); 2] {
    let kappa = f64::from(BIAS);
    let var: Vec<f64> = bands
        .iter()
        .map(|b| {
            let noise = f64::from(NOISE) * f64::from(NOISE) * 1000.0 / f64::from(b.n);
            noise + (kappa * f64::from(b.slope)).powi(2)
        })
        .collect();
    let mut w: Vec<f64> = var.iter().map(|v| 1.0 / v).collect();
    let (mut t, mut m, mut cov) = (0.0, 0.0, [0.0; 3]);
    for _ in 0..6 {
        let mut sums = LineSums::default();
        for (b, &wi) in bands.iter().zip(&w) {
            sums.add(f64::from(b.x), f64::from(b.c[k]), wi);
        }
        let det = sums.det();
        if det <= 1e-12 * sums.s * sums.s {
            return [(0.0, f64::INFINITY); 2];
        }
        (t, m) = sums.line(det);
        cov = [sums.sxx / det, -sums.sx / det, sums.s / det];
        for ((b, wi), &v) in bands.iter().zip(w.iter_mut()).zip(&var) {
            let r = (f64::from(b.c[k]) - t - m * f64::from(b.x)).abs() / v.sqrt();
            *wi = (2.0 / r.max(2.0)) / v;
        }
    }
    // Scatter beyond the expected error widens the standard errors.
    let chi2: f64 = bands
        .iter()
        .zip(&var)
        .map(|(b, v)| (f64::from(b.c[k]) - t - m * f64::from(b.x)).powi(2) / v)
        .sum();
    let excess = (chi2 / (bands.len() as f64 - 2.0).max(1.0)).max(1.0);
    let (se_t, se_m) = ((cov[0] * excess).sqrt(), (cov[2] * excess).sqrt());
    // Rounded as the flow's own precision (f32), as the estimate always was.
    let r = |v: f64| f64::from(v as f32);
    [(r(t), se_t), (r(m), se_m)]
}

/// The weighted sums behind a least-squares line `y = t + m·x`.
#[derive(Debug, Default)]
struct LineSums {
    s: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
}

impl LineSums {
    fn add(&mut self, x: f64, y: f64, w: f64) {
        self.s += w;
        self.sx += w * x;
        self.sy += w * y;
        self.sxx += w * x * x;
        self.sxy += w * x * y;
    }

    /// The normal equations' determinant (zero when `x` does not spread).
    fn det(&self) -> f64 {
        self.s * self.sxx - self.sx * self.sx
    }

    /// `(t, m)`, given a nonzero [`Self::det`].
    fn line(&self, det: f64) -> (f64, f64) {
        let m = (self.s * self.sxy - self.sx * self.sy) / det;
        ((self.sy - m * self.sx) / self.s, m)
    }
}

/// `y ≈ a + b·x` by iteratively reweighted least squares (Huber weights) over points of weight
/// `prior`: `((a, b), the weight of the points within 2 Huber scales)`; `None` when `x` does
/// not spread.
fn weighted_robust_line(x: &[f32], y: &[f32], prior: &[f32]) -> Option<((f32, f32), f32)> {
    let mut w: Vec<f64> = prior.iter().map(|&p| f64::from(p)).collect();
    let mut fit = (0.0f64, 0.0f64);
    for _ in 0..6 {
        let mut sums = LineSums::default();
        for ((&xi, &yi), &wi) in x.iter().zip(y).zip(&w) {
            sums.add(f64::from(xi), f64::from(yi), wi);
        }
        let det = sums.det();
        if sums.s <= 0.0 || det <= 1e-9 * sums.s * sums.s {
            return None;
        }
        fit = sums.line(det);
        for (((&xi, &yi), wi), &p) in x.iter().zip(y).zip(w.iter_mut()).zip(prior) {
            let r = (f64::from(yi) - fit.0 - fit.1 * f64::from(xi)).abs();
            *wi = f64::from(p) * (f64::from(HUBER) / r.max(f64::from(HUBER)));
        }
    }
    let inliers = x
        .iter()
        .zip(y)
        .zip(prior)
        .filter(|((&xi, &yi), _)| {
            (f64::from(yi) - fit.0 - fit.1 * f64::from(xi)).abs() <= 2.0 * f64::from(HUBER)
        })
        .map(|(_, &p)| p)
        .sum();
    Some(((fit.0 as f32, fit.1 as f32), inliers))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth random texture in [0.1, 0.9] (a few octaves of sines).
    fn texture(w: usize, h: usize) -> Plane {
        Plane::from_fn(w, h, |x, y| {
            let (x, y) = (x as f32, y as f32);
            0.5 + 0.13 * (0.31 * x + 0.17 * y).sin()
                + 0.12 * (0.23 * y - 0.41 * x + 1.0).sin()
                + 0.1 * (0.77 * x + 0.53 * y + 2.0).sin() * (0.19 * y).cos()
        })
    }

    /// The flows of an aligned-rig pair under `v(x)` (px per readout, on this grid) seen
    /// through the misalignment `m`: `f = shift + factor·v`, `g` its inverse (to first order).
    fn flows(
        m: &Misalignment,
        w: usize,
        h: usize,
        v: impl Fn(usize, usize) -> (f32, f32) + Sync,
    ) -> (Flow, Flow) {
        let hm = (h - 1) as f32;
        let comp = |k: usize| {
            Plane::from_fn(w, h, |x, y| {
                let factor = 1.0 - 2.0 * y as f32 / hm;
                let s = m.shift(x as f64, y as f64);
                let s = [s.0 as f32, s.1 as f32];
                let vv = v(x, y);
                s[k] + factor * [vv.0, vv.1][k]
            })
        };
        let f = Flow {
            u: comp(0),
            v: comp(1),
        };
        let g = Flow {
            u: f.u.map(|x| -x),
            v: f.v.map(|x| -x),
        };
        (f, g)
    }

    fn similarity(tx: f64, ty: f64, scale: f64, rotation: f64, w: usize, h: usize) -> Misalignment {
        Misalignment {
            tx,
            ty,
            scale,
            rotation,
            centre: ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0),
        }
    }

    #[test]
    fn the_middle_rows_give_the_rigs_similarity_whatever_moves() {
        let (w, h) = (160, 120);
        let luma = texture(w, h);
        let truth = similarity(0.7, -0.4, 0.004, 0.003, w, h);
        // A pan with a zoom: the velocity grows with x, the rows near the middle still show
        // the rig alone.
        let (f, g) = flows(&truth, w, h, |x, _| (1.5 + 0.01 * x as f32, -1.0));
        let m = Misalignment::estimate(&luma, &f, &g, (w, h)).unwrap();
        assert!(
            (m.tx - 0.7).abs() < 0.03 && (m.ty + 0.4).abs() < 0.03,
            "{m:?}"
        );
        assert!((m.scale - 0.004).abs() < 3e-4, "{m:?}");
        assert!((m.rotation - 0.003).abs() < 3e-4, "{m:?}");
        // Twice the frame: the same similarity in full-resolution pixels.
        let full = Misalignment::estimate(&luma, &f, &g, (2 * w, 2 * h)).unwrap();
        assert!(
            (full.tx - 1.4).abs() < 0.06 && (full.scale - 0.004).abs() < 3e-4,
            "{full:?}"
        );
        // Under fast motion DIS's flow near the middle rows is less certain: the shift is still
        // measured, a scale and rotation this small are not claimed.
        let (f, g) = flows(&truth, w, h, |x, _| (6.0 + 0.03 * x as f32, -3.0));
        let fast = Misalignment::estimate(&luma, &f, &g, (w, h)).unwrap();
        assert!(
            (fast.tx - 0.7).abs() < 0.03 && (fast.ty + 0.4).abs() < 0.03,
            "{fast:?}"
        );
        assert_eq!((fast.scale, fast.rotation), (0.0, 0.0), "{fast:?}");
        // An aligned rig under the same motion measures as aligned.
        let none = similarity(0.0, 0.0, 0.0, 0.0, w, h);
        let (f, g) = flows(&none, w, h, |x, _| (6.0 + 0.03 * x as f32, -3.0));
        let m = Misalignment::estimate(&luma, &f, &g, (w, h)).unwrap();
        assert!(m.largest_shift() < 0.02, "{m:?}");
    }

    #[test]
    fn an_object_crossing_the_middle_rows_does_not_move_the_estimate() {
        let (w, h) = (160, 120);
        let luma = texture(w, h);
        let truth = similarity(0.5, 0.3, 0.0, 0.0, w, h);
        // A fast object over two of the twelve column bands, whose flow near the middle rows is
        // biased by 2 px (what DIS does at its boundary).
        let (mut f, g) = flows(&truth, w, h, |_, _| (4.0, 0.0));
        for y in 40..80 {
            for x in 60..85 {
                f.u.data[y * w + x] += 2.0 + 25.0 * (1.0 - 2.0 * y as f32 / 119.0);
            }
        }
        let m = Misalignment::estimate(&luma, &f, &g, (w, h)).unwrap();
        assert!(
            (m.tx - 0.5).abs() < 0.06 && (m.ty - 0.3).abs() < 0.03,
            "{m:?}"
        );
        assert!(m.scale.abs() < 5e-4 && m.rotation.abs() < 5e-4, "{m:?}");
        // No usable middle rows (flat views): no estimate at all.
        let flat = Plane::filled(w, h, 0.5);
        assert!(Misalignment::estimate(&flat, &f, &g, (w, h)).is_none());
    }

    #[test]
    fn the_images_confirm_a_true_shift_and_reject_a_made_up_one() {
        let (w, h) = (96, 64);
        let t = texture(w, h);
        let m = similarity(0.6, -0.35, 0.0, 0.002, w, h);
        // b2t shows t2b's pixel x at x + shift(x): b(x + shift) = t(x), so b(z) ≈ t(z − shift).
        let b = Plane::from_fn(w, h, |x, y| {
            let (u, v) = m.shift(x as f64, y as f64);
            bicubic(&t, x as f64 - u, y as f64 - v) as f32
        });
        assert!(m.confirmed(&t, &b));
        let wrong = similarity(-0.6, 0.35, 0.0, -0.002, w, h);
        assert!(!wrong.confirmed(&t, &b));
        // On aligned views no shift is confirmed.
        assert!(!m.confirmed(&t, &t));
        // The resampled view is t2b again, inside the frame (bicubic twice: within 2 %).
        let [r, _, _] = m.aligned(&[b.clone(), b.clone(), b]);
        let err = (8..h - 8)
            .flat_map(|y| (8..w - 8).map(move |x| (x, y)))
            .map(|(x, y)| (r.at(x, y) - t.at(x, y)).abs())
            .fold(0.0f32, f32::max);
        assert!(err < 0.02, "largest error {err}");
    }

    #[test]
    fn the_largest_shift_is_at_a_corner() {
        let m = similarity(0.0, 0.0, 0.01, 0.0, 201, 101);
        assert!((m.largest_shift() - 0.01 * 100f64.hypot(50.0)).abs() < 1e-9);
        assert_eq!(similarity(0.3, -0.4, 0.0, 0.0, 9, 9).largest_shift(), 0.5);
    }
}
