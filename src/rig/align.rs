//! [`estimate`]: a [`Rig`] from pairs of a static scene.

use super::{Orientation, Rig, RIG_VERSION};
use crate::flow::classical::{Classical, ClassicalConfig};
use crate::flow::FlowEstimator;
use crate::{Error, Result};
use serde::Serialize;
use tch::{Kind, Tensor};

/// A residual above this (px) gets a warning.
pub const RESIDUAL_WARN_PX: f64 = 1.0;
/// A fitted lens-distortion field is kept when it moves some control point by at least this
/// (px) …
const DISTORTION_MIN_PX: f64 = 0.15;
/// … and cuts the residual misalignment to this share of the homography's at most.
const DISTORTION_GAIN: f64 = 0.8;

/// What [`estimate_with`] fits beyond the orientation, homography and gain/offset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EstimateOptions {
    /// Fit a residual lens-distortion field ([`super::Distortion`]) and keep it where it
    /// measurably reduces the residual misalignment.
    pub distortion: bool,
}

impl Default for EstimateOptions {
    fn default() -> Self {
        Self { distortion: true }
    }
}

/// What [`estimate`] found.
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    pub rig: Rig,
    /// Mean optical-flow magnitude between t2b and the aligned b2t (interior), px.
    pub residual_px: f64,
    /// The residual with the homography alone, where a distortion field was fitted (kept or
    /// not): `(homography only, with the field)`, px.
    pub distortion_residuals: Option<(f64, f64)>,
    /// RMS difference between t2b and the aligned, photometrically matched b2t (8-bit levels).
    pub photometric_rmse: f64,
    /// Normalised cross-correlation of each orientation with t2b (the best one is used).
    pub orientation_scores: Vec<(Orientation, f64)>,
    /// Problems worth a look (large residual, ambiguous orientation, a moving scene).
    pub warnings: Vec<String>,
}

/// Zero-mean, unit-variance gray image `[H, W]` (per channel, then averaged): invariant to a
/// per-channel gain and offset.
fn normalized_gray(img: &Tensor) -> Tensor {
    let x = img.to_kind(Kind::Float);
    let mean = x.mean_dim(&[1i64, 2][..], true, Kind::Float);
    let std = x.std_dim(&[1i64, 2][..], true, true) + 1e-6;
    ((x - mean) / std).mean_dim(&[0i64][..], false, Kind::Float)
}

fn ncc(a: &Tensor, b: &Tensor) -> f64 {
    let a = a - a.mean(Kind::Float);
    let b = b - b.mean(Kind::Float);
    let num = (&a * &b).sum(Kind::Float);
    let den = ((&a * &a).sum(Kind::Float) * (&b * &b).sum(Kind::Float)).sqrt() + 1e-12;
    f64::try_from(num / den).unwrap_or(0.0)
}

/// Area downsampling by 2 of `[H, W]`.
fn half(t: &Tensor) -> Tensor {
    t.unsqueeze(0)
        .unsqueeze(0)
        .avg_pool2d([2, 2], [2, 2], [0, 0], false, true, None::<i64>)
        .squeeze_dim(0)
        .squeeze_dim(0)
}

/// Pixel → normalised (align_corners) coordinates, as a matrix.
fn to_norm(w: i64, h: i64) -> [[f64; 3]; 3] {
    [
        [2.0 / (w - 1) as f64, 0.0, -1.0],
        [0.0, 2.0 / (h - 1) as f64, -1.0],
        [0.0, 0.0, 1.0],
    ]
}

fn mul3(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

fn params_to_h(p: &[f64; 8]) -> [[f64; 3]; 3] {
    [
        [1.0 + p[0], p[1], p[2]],
        [p[3], 1.0 + p[4], p[5]],
        [p[6], p[7], 1.0],
    ]
}

/// Gauss–Newton steps at one pyramid level on `(template, moving)` gray pairs `[h, w]`: the
/// homography in normalised coordinates (8 parameters) plus a contrast and a bias per pair.
fn refine_level(pairs: &[(Tensor, Tensor)], p: &mut [f64; 8], iters: usize) {
    let s = pairs[0].0.size();
    let (h, w) = (s[0], s[1]);
    let o = (Kind::Double, tch::Device::Cpu);
    let xs = Tensor::linspace(-1.0, 1.0, w, o)
        .view([1, w])
        .expand([h, w], false);
    let ys = Tensor::linspace(-1.0, 1.0, h, o)
        .view([h, 1])
        .expand([h, w], false);
    let mut photo: Vec<(f64, f64)> = vec![(0.0, 0.0); pairs.len()];
    for _ in 0..iters {
        let m = params_to_h(p);
        let d = &xs * m[2][0] + &ys * m[2][1] + 1.0;
        let u = (&xs * m[0][0] + &ys * m[0][1] + m[0][2]) / &d;
        let v = (&xs * m[1][0] + &ys * m[1][1] + m[1][2]) / &d;
        let grid = Tensor::stack(&[&u, &v], 2)
            .unsqueeze(0)
            .to_kind(Kind::Float);
        let valid = u
            .abs()
            .lt(0.98)
            .logical_and(&v.abs().lt(0.98))
            .to_kind(Kind::Double)
            .view([-1, 1]);
        let n_par = 8 + 2 * pairs.len();
        let mut a = Tensor::zeros([n_par as i64, n_par as i64], o);
        let mut b = Tensor::zeros([n_par as i64, 1], o);
        for (i, (tmpl, mov)) in pairs.iter().enumerate() {
            // Gradients of the moving image in normalised units, sampled at the warp.
            let gx = (mov.narrow(1, 2, w - 2) - mov.narrow(1, 0, w - 2)) * 0.5;
            let gx = Tensor::cat(
                &[
                    gx.narrow(1, 0, 1),
                    gx.shallow_clone(),
                    gx.narrow(1, w - 3, 1),
                ],
                1,
            );
            let gy = (mov.narrow(0, 2, h - 2) - mov.narrow(0, 0, h - 2)) * 0.5;
            let gy = Tensor::cat(
                &[
                    gy.narrow(0, 0, 1),
                    gy.shallow_clone(),
                    gy.narrow(0, h - 3, 1),
                ],
                0,
            );
            let stack = Tensor::stack(&[mov.shallow_clone(), gx, gy], 0).unsqueeze(0);
            let sampled = stack
                .grid_sampler(&grid, 0, 1, true)
                .squeeze_dim(0)
                .to_kind(Kind::Double);
            let jw = sampled.get(0);
            let (ca, cb) = photo[i];
            let gxn = sampled.get(1) * ((w - 1) as f64 / 2.0) * (1.0 + ca);
            let gyn = sampled.get(2) * ((h - 1) as f64 / 2.0) * (1.0 + ca);
            let cols = [
                &gxn * &xs / &d,
                &gxn * &ys / &d,
                &gxn / &d,
                &gyn * &xs / &d,
                &gyn * &ys / &d,
                &gyn / &d,
                -(&gxn * &u + &gyn * &v) * &xs / &d,
                -(&gxn * &u + &gyn * &v) * &ys / &d,
            ];
            let mut all: Vec<Tensor> = cols.into_iter().map(|c| c.view([-1])).collect();
            for k in 0..pairs.len() {
                if k == i {
                    all.push(jw.view([-1]));
                    all.push(Tensor::ones([h * w], o));
                } else {
                    all.push(Tensor::zeros([h * w], o));
                    all.push(Tensor::zeros([h * w], o));
                }
            }
            let jac = Tensor::stack(&all, 1) * &valid;
            let r = (tmpl.to_kind(Kind::Double) - (&jw * (1.0 + ca) + cb)).view([-1, 1]) * &valid;
            a += jac.transpose(0, 1).mm(&jac);
            b += jac.transpose(0, 1).mm(&r);
        }
        let damp = Tensor::eye(a.size()[0], o)
            * (1e-9 + 1e-6 * f64::try_from(a.diagonal(0, 0, 1).mean(Kind::Double)).unwrap_or(0.0));
        let Ok(delta) = Tensor::f_linalg_solve(&(a + damp), &b, true) else {
            return;
        };
        let Ok(delta) = Vec::<f64>::try_from(delta.view([-1])) else {
            return;
        };
        for (pk, dk) in p.iter_mut().zip(&delta) {
            *pk += dk;
        }
        for (i, ph) in photo.iter_mut().enumerate() {
            ph.0 += delta[8 + 2 * i];
            ph.1 += delta[9 + 2 * i];
        }
        if delta[..8].iter().map(|d| d.abs()).fold(0.0, f64::max) < 1e-7 {
            break;
        }
    }
}

/// Estimates the rig from one or more pairs `(t2b, b2t)` of a static scene, each `[3, H, W]`
/// RGB in [0, 1] and all of one size, with the default [`EstimateOptions`] (a lens-distortion
/// field where it helps).
///
/// # Errors
/// [`Error::InvalidImage`] for no pairs, mixed sizes or images under 32 px.
pub fn estimate(pairs: &[(Tensor, Tensor)]) -> Result<Calibration> {
    estimate_with(pairs, EstimateOptions::default())
}

/// [`estimate`] with explicit options.
///
/// # Errors
/// As [`estimate`].
pub fn estimate_with(pairs: &[(Tensor, Tensor)], opts: EstimateOptions) -> Result<Calibration> {
    let _g = tch::no_grad_guard();
    let Some((first, _)) = pairs.first() else {
        return Err(Error::InvalidImage(
            "calibration needs at least one pair".into(),
        ));
    };
    let s = first.size();
    let (h, w) = (s[1], s[2]);
    for (a, b) in pairs {
        if a.size() != s || b.size() != s {
            return Err(Error::InvalidImage(format!(
                "every calibration image must be {w}x{h} (the first pair's size)"
            )));
        }
    }
    if h < 32 || w < 32 {
        return Err(Error::InvalidImage(format!(
            "calibration images are {w}x{h}; at least 32x32 is needed"
        )));
    }
    let grays: Vec<(Tensor, Tensor)> = pairs
        .iter()
        .map(|(a, b)| (normalized_gray(a), normalized_gray(b)))
        .collect();
    // Orientation: correlation of coarse views (the residual misalignment is small there).
    let coarse = |t: &Tensor| {
        let mut t = t.shallow_clone();
        while t.size()[0] > 48 && t.size()[1] > 48 {
            t = half(&t);
        }
        t
    };
    let mut scores: Vec<(Orientation, f64)> = Orientation::ALL
        .iter()
        .map(|&o| {
            let sc = grays
                .iter()
                .map(|(a, b)| ncc(&coarse(a), &coarse(&o.apply(b))))
                .sum::<f64>()
                / grays.len() as f64;
            (o, sc)
        })
        .collect();
    scores.sort_by(|a, b| b.1.total_cmp(&a.1));
    let orientation = scores[0].0;
    let mut warnings = Vec::new();
    if scores[0].1 < 0.3 {
        warnings.push(format!(
            "the two views hardly correlate (best orientation {:?}: {:.2}); are they of the same \
             static scene?",
            orientation, scores[0].1
        ));
    } else if scores[0].1 - scores[1].1 < 0.05 {
        warnings.push(format!(
            "the orientation is ambiguous ({:?} {:.2} vs {:?} {:.2}): use a scene with more \
             asymmetric structure",
            scores[0].0, scores[0].1, scores[1].0, scores[1].1
        ));
    }
    // Pyramids of (t2b, oriented b2t), coarsest first.
    let mut levels: Vec<Vec<(Tensor, Tensor)>> = vec![grays
        .iter()
        .map(|(a, b)| (a.shallow_clone(), orientation.apply(b)))
        .collect()];
    while let Some(last) = levels.last() {
        let sz = last[0].0.size();
        if sz[0] < 48 || sz[1] < 48 {
            break;
        }
        let next: Vec<(Tensor, Tensor)> = last.iter().map(|(a, b)| (half(a), half(b))).collect();
        levels.push(next);
    }
    let mut p = [0.0f64; 8];
    for lvl in levels.iter().rev() {
        refine_level(lvl, &mut p, 30);
    }
    // Normalised → pixel coordinates: H_px = N⁻¹ · H_n · N.
    let n = to_norm(w, h);
    let homography = mul3(&super::invert3(&n), &mul3(&params_to_h(&p), &n));
    let mut rig = Rig {
        version: RIG_VERSION,
        size: [w as usize, h as usize],
        orientation,
        homography,
        gain: [1.0; 3],
        offset: [0.0; 3],
        residual_px: None,
        note: Some(format!(
            "drsc calibrate from {} static pair(s)",
            pairs.len()
        )),
        sync_offset: 0.0,
        distortion: None,
    };
    // Gain/offset per channel by least squares over the interior of the warped view (on
    // block means).
    let margin = (h.min(w) / 12).max(2);
    let inner = |t: &Tensor| {
        t.narrow(-2, margin, h - 2 * margin)
            .narrow(-1, margin, w - 2 * margin)
            .to_kind(Kind::Double)
    };
    let mut gain = [1.0; 3];
    let mut offset = [0.0; 3];
    for c in 0..3usize {
        let (mut sx, mut sy, mut sxx, mut sxy, mut cnt) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (a, b) in pairs {
            // Block means: the warp's interpolation blur, which would bias the slope of a
            // per-pixel fit, hardly changes them.
            let k = (h.min(w) / 8).max(4);
            let lp = |t: Tensor| {
                t.to_kind(Kind::Float)
                    .unsqueeze(0)
                    .unsqueeze(0)
                    .avg_pool2d([k, k], [k, k], [0, 0], false, true, None::<i64>)
                    .to_kind(Kind::Double)
            };
            let warped = lp(inner(&rig.apply(b).get(c as i64)));
            let t = lp(inner(&a.get(c as i64)));
            sx += f64::try_from(warped.sum(Kind::Double))?;
            sy += f64::try_from(t.sum(Kind::Double))?;
            sxx += f64::try_from((&warped * &warped).sum(Kind::Double))?;
            sxy += f64::try_from((&warped * &t).sum(Kind::Double))?;
            cnt += warped.numel() as f64;
        }
        let var = sxx - sx * sx / cnt;
        if var > 1e-9 {
            gain[c] = (sxy - sx * sy / cnt) / var;
            offset[c] = (sy - gain[c] * sx) / cnt;
        }
        if !(gain[c].is_finite() && gain[c] > 0.0) {
            warnings.push(format!(
                "channel {c}: no usable gain (flat image?); left at 1"
            ));
            gain[c] = 1.0;
            offset[c] = 0.0;
        }
    }
    rig.gain = gain;
    rig.offset = offset;
    let (mut residual_px, mut photometric_rmse) = residuals(pairs, &rig, &inner)?;
    let mut distortion_residuals = None;
    if opts.distortion {
        // The pyramid's finest level: the full-resolution (t2b, oriented b2t) grays.
        if let Some(d) = super::distortion::fit(&levels[0], &rig.homography) {
            let with = Rig {
                distortion: Some(d),
                ..rig.clone()
            };
            let (res, rmse) = residuals(pairs, &with, &inner)?;
            distortion_residuals = Some((residual_px, res));
            let big = with.distortion.as_ref().map_or(0.0, |d| d.max_px());
            if big >= DISTORTION_MIN_PX && res <= DISTORTION_GAIN * residual_px {
                rig = with;
                residual_px = res;
                photometric_rmse = rmse;
            }
        }
    }
    rig.residual_px = Some(residual_px);
    if residual_px > RESIDUAL_WARN_PX {
        warnings.push(format!(
            "large residual misalignment ({residual_px:.2} px): the scene may not have been \
             static, or the views differ by more than a homography and a smooth lens-distortion \
             field can model (parallax, a near object)"
        ));
    }
    Ok(Calibration {
        rig,
        residual_px,
        distortion_residuals,
        photometric_rmse,
        orientation_scores: scores,
        warnings,
    })
}

/// The residual misalignment (mean optical-flow magnitude between t2b and the aligned b2t over
/// `inner`, px) and the photometric RMSE (8-bit levels) of `rig` on `pairs`.
fn residuals(
    pairs: &[(Tensor, Tensor)],
    rig: &Rig,
    inner: &dyn Fn(&Tensor) -> Tensor,
) -> Result<(f64, f64)> {
    let flow = Classical::new(ClassicalConfig::default());
    let (mut res, mut se) = (0.0, 0.0);
    for (a, b) in pairs {
        let aligned = rig.apply(b);
        let bgr = |t: &Tensor| t.flip([0]).unsqueeze(0).to_kind(Kind::Float);
        let f = flow.flow(&bgr(a), &bgr(&aligned)).squeeze_dim(0);
        let mag = (inner(&f.get(0)).square() + inner(&f.get(1)).square()).sqrt();
        res += f64::try_from(mag.mean(Kind::Double))?;
        se += f64::try_from((inner(a) - inner(&aligned)).square().mean(Kind::Double))?;
    }
    Ok((
        res / pairs.len() as f64,
        255.0 * (se / pairs.len() as f64).sqrt(),
    ))
}
