//! The geometric corrector's rendering as differentiable tensor ops (training, and the guided
//! model's low-resolution inputs): the same fixed point for the sample positions, the same
//! bilinear sampling with clamped coordinates and the same exposure-time blend as the plain-Rust
//! path in [`crate::geometric::sample`], plus the guided model's corrections (a blend logit and
//! an RGB residual). A test checks that both paths agree.
//!
//! Coordinates are pixels of the grid they refer to; positions use the `align_corners=False`
//! placement between grids of different sizes, as the plain-Rust path does.

use tch::{Device, Kind, Tensor};

/// Samples `img` `[B, C, H, W]` bilinearly at pixel positions `x`, `y` `[B, h, w]` (clamped to
/// the image, as [`crate::flow::plane::Plane::sample`]) → `[B, C, h, w]`.
pub fn sample_px(img: &Tensor, x: &Tensor, y: &Tensor) -> Tensor {
    let s = img.size();
    let (h, w) = (s[2] as f64, s[3] as f64);
    let x = x.clamp(0.0, w - 1.0);
    let y = y.clamp(0.0, h - 1.0);
    // align_corners=True maps −1 … 1 to pixel centres 0 … n−1.
    let gx = x * (2.0 / (w - 1.0).max(1.0)) - 1.0;
    let gy = y * (2.0 / (h - 1.0).max(1.0)) - 1.0;
    let grid = Tensor::stack(&[gx, gy], -1);
    img.grid_sampler(&grid, 0, 1, true)
}

/// Pixel centres of an `n`-cell axis covering `full` pixels, in full-resolution pixels
/// (`align_corners=False` placement): `(i + 0.5)·full/n − 0.5`.
fn centres(n: i64, full: i64, dev: Device) -> Tensor {
    (Tensor::arange(n, (Kind::Float, dev)) + 0.5) * (full as f64 / n as f64) - 0.5
}

/// The positions `p` of a `gw × gh` grid over a `w × h` frame: `(px [1, gh, gw], py [1, gh, gw])`.
pub fn grid_positions((w, h): (i64, i64), (gw, gh): (i64, i64), dev: Device) -> (Tensor, Tensor) {
    let xs = centres(gw, w, dev)
        .view([1, 1, gw])
        .expand([1, gh, gw], true);
    let ys = centres(gh, h, dev)
        .view([1, gh, 1])
        .expand([1, gh, gw], true);
    (xs, ys)
}

/// Exposure time of row position `qy` (full-resolution pixels) in a view: `qy/(H−1)` for t2b,
/// `1 − qy/(H−1)` for b2t.
pub fn exposure(qy: &Tensor, h: i64, b2t: bool) -> Tensor {
    let a = qy / ((h - 1) as f64).max(1.0);
    if b2t {
        1.0 - a
    } else {
        a
    }
}

/// Sample offsets `q − p` `[B, 2, gh, gw]` (full-resolution pixels) of one view for times `t`
/// `[B]` (or per grid cell, `[B, gh, gw]`): the fixed point `q = p + v(q)·(a(q) − t)`, `steps` iterations from 0, as
/// [`crate::geometric::sample::offsets`]. `v`: `[B, 2, hv, wv]` in full-resolution pixels per
/// readout over the `w × h` frame.
pub fn offsets(
    v: &Tensor,
    (w, h): (i64, i64),
    (gw, gh): (i64, i64),
    t: &Tensor,
    b2t: bool,
    steps: usize,
) -> Tensor {
    let s = v.size();
    let (hv, wv) = (s[2], s[3]);
    let n = s[0].max(t.size()[0]);
    let v = batch_to(v, n);
    let (px, py) = grid_positions((w, h), (gw, gh), v.device());
    let (kx, ky) = (w as f64 / wv as f64, h as f64 / hv as f64);
    let t = times_map(t, 3);
    let mut dx = Tensor::zeros([n, gh, gw], (Kind::Float, v.device()));
    let mut dy = Tensor::zeros([n, gh, gw], (Kind::Float, v.device()));
    for _ in 0..steps {
        let (qx, qy) = (&px + &dx, &py + &dy);
        let lx = (&qx + 0.5) / kx - 0.5;
        let ly = (&qy + 0.5) / ky - 0.5;
        let a = exposure(&qy, h, b2t);
        let vq = sample_px(&v, &lx, &ly);
        let k = a - &t;
        dx = vq.select(1, 0) * &k;
        dy = vq.select(1, 1) * &k;
    }
    Tensor::stack(&[dx, dy], 1)
}

/// Times `[B]` (one per frame) or `[B, h, w]` (per pixel, e.g. a view's row times) shaped to
/// broadcast against `[B, h, w]` (`dims` 3) or `[B, 1, h, w]` (`dims` 4).
fn times_map(t: &Tensor, dims: usize) -> Tensor {
    match (t.dim(), dims) {
        (1, 3) => t.view([-1, 1, 1]),
        (1, _) => t.view([-1, 1, 1, 1]),
        (_, 3) => t.shallow_clone(),
        _ => t.unsqueeze(1),
    }
}

/// `x` `[b, …]` with batch `n` (a batch of one is broadcast).
pub fn batch_to(x: &Tensor, n: i64) -> Tensor {
    let mut s = x.size();
    if s[0] == n {
        return x.shallow_clone();
    }
    s[0] = n;
    x.expand(&s, false)
}

/// Bilinear `align_corners=False` resize of `[B, C, h, w]` to `(H, W)` (what the plain-Rust path
/// does with offsets and corrections).
pub fn upsample(x: &Tensor, (w, h): (i64, i64)) -> Tensor {
    let s = x.size();
    if (s[2], s[3]) == (h, w) {
        return x.shallow_clone();
    }
    x.upsample_bilinear2d([h, w], false, None, None)
}

/// Per-pixel corrections of the blend, on a reduced grid: the logit added to the t2b-vs-b2t
/// weight ratio, `[B, 1, gh, gw]`, and an RGB residual, `[B, 3, gh, gw]`.
#[derive(Debug)]
pub struct BlendCorrection {
    pub logit: Tensor,
    pub residual: Tensor,
}

/// The two views sampled at their positions for time `t`, and each one's blend weight.
#[derive(Debug)]
pub struct Candidates {
    /// `[B, 3, H', W']` each.
    pub t2b: Tensor,
    pub b2t: Tensor,
    /// Exposure-time weights `exp(−((a(q) − t)/τ)²) + 1e-4`, `[B, 1, H', W']` each.
    pub w_t2b: Tensor,
    pub w_b2t: Tensor,
    /// Normalised exposure-time mismatch `(a(q) − t)/τ` of each view, `[B, 1, H', W']`.
    pub e_t2b: Tensor,
    pub e_b2t: Tensor,
}

/// Samples the views `a` (t2b), `b` (b2t) `[B, 3, H, W]` at offsets `da`, `db` `[B, 2, gh, gw]`
/// upsampled to `out` `(W', H')` (the frame's size for a frame; a reduced size for the guided
/// model's inputs, with positions scaled to it). `t`: `[B]` (or per output pixel,
/// `[B, H', W']`); `tau`: the blend tolerance.
pub fn candidates(
    a: &Tensor,
    b: &Tensor,
    da: &Tensor,
    db: &Tensor,
    t: &Tensor,
    tau: f64,
    out: (i64, i64),
) -> Candidates {
    let n = a.size()[0].max(t.size()[0]).max(da.size()[0]);
    let (a, b) = (&batch_to(a, n), &batch_to(b, n));
    let t = times_map(t, 4);
    let one = |img: &Tensor, d: &Tensor, b2t: bool| view_candidate(img, d, &t, b2t, tau, out);
    let (ca, wa, ea) = one(a, da, false);
    let (cb, wb, eb) = one(b, db, true);
    Candidates {
        t2b: ca,
        b2t: cb,
        w_t2b: wa,
        w_b2t: wb,
        e_t2b: ea,
        e_b2t: eb,
    }
}

/// One view `img` `[B, 3, H, W]` sampled at offsets `d` `[B, 2, gh, gw]` upsampled to `out`,
/// at times `t` (broadcasting against `[B, 1, H', W']`) → (candidate `[B, 3, H', W']`, blend
/// weight and normalised exposure mismatch, `[B, 1, H', W']` each).
pub fn view_candidate(
    img: &Tensor,
    d: &Tensor,
    t: &Tensor,
    b2t: bool,
    tau: f64,
    (ow, oh): (i64, i64),
) -> (Tensor, Tensor, Tensor) {
    let s = img.size();
    let (h, w) = (s[2], s[3]);
    let (px, py) = grid_positions((w, h), (ow, oh), img.device());
    let d = upsample(d, (ow, oh));
    let qx = (&px + d.select(1, 0)).clamp(0.0, (w - 1) as f64);
    let qy = (&py + d.select(1, 1)).clamp(0.0, (h - 1) as f64);
    let at = exposure(&qy, h, b2t).unsqueeze(1);
    let e = (at - t) / tau;
    let wt = (-(&e * &e)).exp() + 1e-4;
    // Sampling positions in the image's own pixels (the same when `out` is the frame).
    let img = upsample_area(img, (ow, oh));
    let (sx, sy) = (ow as f64 / w as f64, oh as f64 / h as f64);
    let (lx, ly) = ((qx + 0.5) * sx - 0.5, (qy + 0.5) * sy - 0.5);
    (sample_px(&img, &lx, &ly), wt, e)
}

/// Area-style reduction of `[B, C, H, W]` to `(w, h)` (adaptive average pooling).
pub fn upsample_area(x: &Tensor, (w, h): (i64, i64)) -> Tensor {
    let s = x.size();
    if (s[2], s[3]) == (h, w) {
        return x.shallow_clone();
    }
    x.adaptive_avg_pool2d([h, w])
}

/// The blend of [`Candidates`] (at the frame's size), with an optional correction on a reduced
/// grid (upsampled): `(wₐ·e^{L/2}·A + w_b·e^{−L/2}·B)/(wₐ·e^{L/2} + w_b·e^{−L/2}) + R`, clamped
/// to [0, 1] → `[B, 3, H, W]`.
pub fn blend(c: &Candidates, corr: Option<&BlendCorrection>) -> Tensor {
    let s = c.t2b.size();
    let (wa, wb, res) = match corr {
        Some(k) => {
            let l = upsample(&k.logit, (s[3], s[2])) * 0.5;
            (
                &c.w_t2b * l.exp(),
                &c.w_b2t * (-l).exp(),
                Some(upsample(&k.residual, (s[3], s[2]))),
            )
        }
        None => (c.w_t2b.shallow_clone(), c.w_b2t.shallow_clone(), None),
    };
    let out = (&wa * &c.t2b + &wb * &c.b2t) / (&wa + &wb);
    match res {
        Some(r) => (out + r).clamp(0.0, 1.0),
        None => out.clamp(0.0, 1.0),
    }
}
