//! A training-free corrector that uses the dual reversed geometry directly (no weights).
//!
//! Model: every scene point moves with a constant velocity `v` (pixels per readout) during the
//! readout. t2b row `y` is exposed at `a = y/(H−1)`, b2t row `y` at `1 − a`, so a dense flow `f`
//! from t2b to b2t obeys `f = v·(1 − 2a − f_y/(H−1))`. We
//! 1. estimate `f` (t2b→b2t) and `g` (b2t→t2b) with a weights-free optical flow,
//! 2. recover `v` where the factor is well away from zero (it vanishes near the middle row),
//!    weighted by that factor, photometric and forward–backward consistency,
//! 3. fill and smooth `v` by normalized convolution,
//! 4. for a time `t`, sample t2b at the point `q` solving `q = p + v(q)·(a(q) − t)` (a few
//!    fixed-point steps), likewise b2t with `1 − a`, and blend both by how close each one's
//!    exposure time at `q` is to `t`.
//!
//! Strong on smooth camera motion; it cannot resolve occlusions or objects whose motion
//! changes within the readout, which is where the learned model should win.

pub mod fill;
pub mod hs_flow;

use hs_flow::{gray, hs_flow, warp_border, HsParams};
use tch::{Device, Kind, Tensor};

/// Tunables of the geometric corrector.
#[derive(Debug, Clone, Copy)]
pub struct GeometricParams {
    pub flow: HsParams,
    /// `|1 − 2a − f_y/(H−1)|` below this gives no velocity evidence.
    pub min_factor: f64,
    /// Smoothing of the velocity field, as a fraction of the image diagonal.
    pub smooth: f64,
    /// Fixed-point iterations for the sample position.
    pub steps: usize,
    /// Exposure-time tolerance of the blend (normalised time).
    pub blend_tau: f64,
    /// Flows and velocities are estimated on a copy scaled to at most this many pixels on the
    /// long side (the velocity field is smooth; this bounds the cost on large frames).
    pub max_side: i64,
}

impl Default for GeometricParams {
    fn default() -> Self {
        Self {
            flow: HsParams::default(),
            min_factor: 0.05,
            smooth: 0.01,
            steps: 6,
            blend_tau: 0.05,
            max_side: 320,
        }
    }
}

/// Row exposure times `[1, 1, H, W]`: t2b `y/(H−1)`, or b2t `1 − y/(H−1)`.
fn row_time(h: i64, w: i64, b2t: bool, dev: Device) -> Tensor {
    let t = Tensor::arange(h, (Kind::Float, dev)) / (h as f64 - 1.0);
    let t = if b2t { -t + 1.0 } else { t };
    t.view([1, 1, h, 1]).expand([1, 1, h, w], false)
}

/// The velocity field of one view, `[1, 2, H, W]`, from its flow to the other view.
fn velocity(
    src: &Tensor,
    dst: &Tensor,
    flow: &Tensor,
    back: &Tensor,
    b2t: bool,
    p: &GeometricParams,
) -> Tensor {
    let s = flow.size();
    let (h, w) = (s[2], s[3]);
    let a = row_time(h, w, b2t, flow.device());
    let fy_t = flow.narrow(1, 1, 1) / (h as f64 - 1.0);
    // t2b: 1 − 2a − f_y/(H−1); b2t (time b = 1 − y/(H−1)): a(q+g) − b = 1 − 2b + g_y/(H−1).
    let factor = if b2t {
        -(&a * 2.0) + 1.0 + &fy_t
    } else {
        -(&a * 2.0) + 1.0 - &fy_t
    };
    let photo = (src - warp_border(dst, flow))
        .abs()
        .mean_dim([1i64].as_slice(), true, Kind::Float);
    let fb = (flow + warp_border(back, flow)).square().sum_dim_intlist(
        [1i64].as_slice(),
        true,
        Kind::Float,
    );
    let reliab = (-(photo / 0.05).square() - fb / 1.0).exp();
    let active = factor.abs().ge(p.min_factor).to_kind(Kind::Float);
    // c·v = c·f/factor with c = factor²·reliability: computed without dividing by ~0.
    let c = factor.square() * &reliab * &active;
    let cv = flow * (&factor * &reliab * &active);
    let diag = ((h * h + w * w) as f64).sqrt();
    let sigma = (p.smooth * diag).max(1.0);
    let num = fill::normalized_fill(&cv, &Tensor::ones_like(&c), sigma, 1e-3);
    let den = fill::normalized_fill(&c, &Tensor::ones_like(&c), sigma, 1e-3);
    let v = &num / (&den + 1e-6);
    // Where even the smoothed evidence is weak, fall back to a coarse fill of v.
    let conf = (&den / 0.05).clamp(0.0, 1.0);
    let coarse = fill::normalized_fill(&v, &den, 8.0 * sigma, 0.05);
    &conf * v + (-&conf + 1.0) * coarse
}

/// Samples `img` `[1, C, H, W]` at the position `q` with `q = p + v(q)·(a(q) − t)`; returns the
/// sample and the exposure-time error `|a(q) − t|` `[1, 1, H, W]`.
fn sample_at_time(img: &Tensor, v: &Tensor, t: f64, b2t: bool, steps: usize) -> (Tensor, Tensor) {
    let s = img.size();
    let (h, w) = (s[2], s[3]);
    let dev = img.device();
    let ys = Tensor::arange(h, (Kind::Float, dev)).view([1, 1, h, 1]);
    let mut d = Tensor::zeros([1, 2, h, w], (Kind::Float, dev)); // q − p
    for _ in 0..steps {
        let vq = warp_border(v, &d);
        let qy = &ys + d.narrow(1, 1, 1);
        let aq = qy / (h as f64 - 1.0);
        let aq = if b2t { -aq + 1.0 } else { aq };
        d = vq * (aq - t);
    }
    let qy = (&ys + d.narrow(1, 1, 1)).clamp(0.0, h as f64 - 1.0);
    let aq = &qy / (h as f64 - 1.0);
    let aq = if b2t { -aq + 1.0 } else { aq };
    (warp_border(img, &d), (aq - t).abs())
}

/// The weights-free geometric corrector.
#[derive(Debug, Clone, Default)]
pub struct GeometricCorrector {
    pub params: GeometricParams,
}

/// Per-pair state: both velocity fields.
#[derive(Debug)]
pub struct Velocities {
    /// `[1, 2, H, W]` in t2b coordinates.
    pub t2b: Tensor,
    /// `[1, 2, H, W]` in b2t coordinates.
    pub b2t: Tensor,
}

impl GeometricCorrector {
    /// Estimates the velocity fields of a pair (`[1, 3, H, W]` RGB images).
    pub fn velocities(&self, t2b: &Tensor, b2t: &Tensor) -> Velocities {
        tch::no_grad(|| {
            let s = t2b.size();
            let (h, w) = (s[2], s[3]);
            let scale = (self.params.max_side as f64 / h.max(w) as f64).min(1.0);
            let (a, b) = if scale < 1.0 {
                let (sh, sw) = (
                    ((h as f64 * scale).round() as i64).max(8),
                    ((w as f64 * scale).round() as i64).max(8),
                );
                let small = |x: &Tensor| {
                    let sigma = 0.5 / scale;
                    let c: Vec<Tensor> = (0..3)
                        .map(|i| hs_flow::blur(&x.narrow(1, i, 1), sigma))
                        .collect();
                    Tensor::cat(&c, 1).upsample_bilinear2d([sh, sw], false, None, None)
                };
                (small(t2b), small(b2t))
            } else {
                (t2b.shallow_clone(), b2t.shallow_clone())
            };
            let (ga, gb) = (gray(&a), gray(&b));
            // Both directions in one batch: [t2b→b2t, b2t→t2b].
            let fg = hs_flow(
                &Tensor::cat(&[&ga, &gb], 0),
                &Tensor::cat(&[&gb, &ga], 0),
                &self.params.flow,
            );
            let (f, g) = (fg.narrow(0, 0, 1), fg.narrow(0, 1, 1));
            let va = velocity(&a, &b, &f, &g, false, &self.params);
            let vb = velocity(&b, &a, &g, &f, true, &self.params);
            let full = |v: Tensor| {
                if scale < 1.0 {
                    let sz = v.size();
                    let up = v.upsample_bilinear2d([h, w], false, None, None);
                    Tensor::cat(
                        &[
                            up.narrow(1, 0, 1) * (w as f64 / sz[3] as f64),
                            up.narrow(1, 1, 1) * (h as f64 / sz[2] as f64),
                        ],
                        1,
                    )
                } else {
                    v
                }
            };
            Velocities {
                t2b: full(va),
                b2t: full(vb),
            }
        })
    }

    /// GS frame at normalised time `t`, `[1, 3, H, W]`.
    pub fn frame(&self, t2b: &Tensor, b2t: &Tensor, v: &Velocities, t: f64) -> Tensor {
        tch::no_grad(|| {
            let (sa, ea) = sample_at_time(t2b, &v.t2b, t, false, self.params.steps);
            let (sb, eb) = sample_at_time(b2t, &v.b2t, t, true, self.params.steps);
            let tau = self.params.blend_tau;
            let wa = (-(ea / tau).square()).exp() + 1e-4;
            let wb = (-(eb / tau).square()).exp() + 1e-4;
            ((sa * &wa + sb * &wb) / (wa + wb)).clamp(0.0, 1.0)
        })
    }

    /// GS frames of the pair `t2b`, `b2t` (`[1, 3, H, W]` RGB) at `times` → `[N, 3, H, W]`.
    pub fn frames(&self, t2b: &Tensor, b2t: &Tensor, times: &[f64]) -> Tensor {
        let v = self.velocities(t2b, b2t);
        self.frames_with(t2b, b2t, &v, times)
    }

    /// GS frames at `times` given the pair's velocities → `[N, 3, H, W]`.
    pub fn frames_with(&self, t2b: &Tensor, b2t: &Tensor, v: &Velocities, times: &[f64]) -> Tensor {
        let frames: Vec<Tensor> = times.iter().map(|&t| self.frame(t2b, b2t, v, t)).collect();
        Tensor::cat(&frames, 0)
    }
}
