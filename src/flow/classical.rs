//! A weights-free flow estimator: coarse-to-fine Horn–Schunck with iterative warping, written in
//! tensor ops (CPU and CUDA), differentiable with respect to both images so that, as with the
//! original's frozen PWC-Net, the BDWarping gradients reach the predicted GS frames.
//!
//! Per pyramid level (coarse to fine, factor 2): the second image is warped by the current flow,
//! the brightness-constancy equation is linearised around it, and Jacobi iterations of the
//! Horn–Schunck normal equations update the flow with a smoothness weight `alpha²`.

use super::FlowEstimator;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Parameters of [`Classical`]. The defaults were chosen by EPE on the `valid` split of a
/// `drsc synth` set (README, "Flow estimators"); smaller `alpha` or more warps diverge there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClassicalConfig {
    /// Smoothness weight on intensities in [0, 1].
    pub alpha: f64,
    /// Warps (re-linearisations) per level.
    pub warps: usize,
    /// Jacobi iterations per warp.
    pub iterations: usize,
    /// Coarsest level side in pixels (the pyramid stops above it).
    pub min_side: i64,
    /// Gaussian pre-smoothing σ in pixels (0: none).
    pub sigma: f64,
    /// Largest change of the flow at one level, in that level's pixels (the coarser levels
    /// carry larger motions); keeps the iteration from running away on occlusions.
    pub max_update: f64,
    /// Jacobi iterations of the final, differentiable re-linearisation at full resolution. The
    /// pyramid itself runs without autograd; gradients reach the images through this last step
    /// (a truncated implicit gradient), which keeps the backward pass cheap.
    pub grad_iterations: usize,
}

impl Default for ClassicalConfig {
    fn default() -> Self {
        Self {
            alpha: 0.05,
            warps: 2,
            iterations: 40,
            min_side: 12,
            sigma: 1.0,
            max_update: 2.0,
            grad_iterations: 10,
        }
    }
}

/// Coarse-to-fine Horn–Schunck.
#[derive(Debug, Clone, Default)]
pub struct Classical {
    pub cfg: ClassicalConfig,
}

/// `[N, 3, H, W]` BGR → `[N, 1, H, W]` luma.
fn luma(x: &Tensor) -> Tensor {
    let w = Tensor::from_slice(&[0.114f32, 0.587, 0.299])
        .to_device(x.device())
        .to_kind(x.kind())
        .view([1, 3, 1, 1]);
    (x * w).sum_dim_intlist(1, true, x.kind())
}

/// Separable Gaussian blur with replicate padding, `[N, 1, H, W]`.
pub(crate) fn blur(x: &Tensor, sigma: f64) -> Tensor {
    if sigma <= 0.0 {
        return x.shallow_clone();
    }
    let r = (2.0 * sigma).ceil() as i64;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let s: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| v / s).collect();
    let n = k.len() as i64;
    let kt = Tensor::from_slice(&k)
        .to_device(x.device())
        .to_kind(x.kind());
    let p = x.pad([r, r, r, r], "replicate", None);
    let y = p.conv2d(
        &kt.view([1, 1, 1, n]),
        None::<Tensor>,
        [1, 1],
        [0, 0],
        [1, 1],
        1,
    );
    y.conv2d(
        &kt.view([1, 1, n, 1]),
        None::<Tensor>,
        [1, 1],
        [0, 0],
        [1, 1],
        1,
    )
}

/// The 3×3 neighbours of every pixel (replicate border) as nine shifted views, row-major
/// (`[0]` = up-left, `[4]` = the pixel itself), each `[N, C, H, W]`.
fn neighbours(x: &Tensor) -> Vec<Tensor> {
    let s = x.size();
    let (h, w) = (s[2], s[3]);
    let p = x.pad([1, 1, 1, 1], "replicate", None);
    let mut v = Vec::with_capacity(9);
    for dy in 0..3 {
        let rows = p.narrow(2, dy, h);
        for dx in 0..3 {
            v.push(rows.narrow(3, dx, w));
        }
    }
    v
}

/// Horn–Schunck's neighbourhood average (1/6 on the edges, 1/12 on the corners), per channel.
fn hs_average(x: &Tensor) -> Tensor {
    let n = neighbours(x);
    (&n[1] + &n[3] + &n[5] + &n[7]) * (1.0 / 6.0) + (&n[0] + &n[2] + &n[6] + &n[8]) * (1.0 / 12.0)
}

/// Central differences `(∂x, ∂y)` with replicate borders.
fn gradients(x: &Tensor) -> (Tensor, Tensor) {
    let n = neighbours(x);
    ((&n[5] - &n[3]) * 0.5, (&n[7] - &n[1]) * 0.5)
}

/// Bilinear backward warp in absolute pixels with border clamping, `[N, C, H, W]`.
fn warp_px(img: &Tensor, flow: &Tensor) -> Tensor {
    crate::warp::warp_clamped(img, flow)
}

impl Classical {
    pub fn new(cfg: ClassicalConfig) -> Self {
        Self { cfg }
    }

    /// One level: refine `flow` `[N, 2, h, w]` for `a`, `b` `[N, 1, h, w]` with `warps`
    /// re-linearisations of `iterations` Jacobi steps each.
    fn refine(
        &self,
        a: &Tensor,
        b: &Tensor,
        init: Tensor,
        warps: usize,
        iterations: usize,
    ) -> Tensor {
        let a2 = self.cfg.alpha * self.cfg.alpha;
        let c = self.cfg.max_update;
        let mut flow = init.shallow_clone();
        for _ in 0..warps {
            let bw = warp_px(b, &flow);
            let avg = (&bw + a) * 0.5;
            let (ix, iy) = gradients(&avg);
            let it = &bw - a;
            let den = (&ix * &ix + &iy * &iy) + a2;
            let grad = Tensor::cat(&[&ix, &iy], 1);
            let f0 = flow.shallow_clone();
            let mut f = flow.shallow_clone();
            for _ in 0..iterations {
                let fb = hs_average(&f);
                // t = (∇I·(f̄ − f0) + I_t)/(α² + |∇I|²); f = f̄ − ∇I·t
                let t = ((&grad * (&fb - &f0)).sum_dim_intlist(1, true, Kind::Float) + &it) / &den;
                f = fb - &grad * t;
            }
            flow = if c > 0.0 {
                &init + (f - &init).clamp(-c, c)
            } else {
                f
            };
        }
        flow
    }
}

impl FlowEstimator for Classical {
    fn name(&self) -> &str {
        "classical"
    }

    fn flow(&self, first: &Tensor, second: &Tensor) -> Tensor {
        let kind = first.kind();
        let a = blur(&luma(&first.to_kind(Kind::Float)), self.cfg.sigma);
        let b = blur(&luma(&second.to_kind(Kind::Float)), self.cfg.sigma);
        let mut pyr = vec![(a, b)];
        loop {
            let (a, b) = &pyr[pyr.len() - 1];
            let s = a.size();
            if s[2].min(s[3]) / 2 < self.cfg.min_side {
                break;
            }
            let down = |x: &Tensor| {
                let (h, w) = (s[2] / 2, s[3] / 2);
                x.upsample_bilinear2d([h, w], false, None, None)
            };
            let next = (down(a), down(b));
            pyr.push(next);
        }
        let mut flow: Option<Tensor> = None;
        tch::no_grad(|| {
            for (a, b) in pyr.iter().rev() {
                let s = a.size();
                let init = match flow.take() {
                    None => Tensor::zeros([s[0], 2, s[2], s[3]], (Kind::Float, a.device())),
                    Some(f) => {
                        let fs = f.size();
                        let up = f.upsample_bilinear2d([s[2], s[3]], false, None, None);
                        let sx = s[3] as f64 / fs[3] as f64;
                        let sy = s[2] as f64 / fs[2] as f64;
                        Tensor::cat(&[up.narrow(1, 0, 1) * sx, up.narrow(1, 1, 1) * sy], 1)
                    }
                };
                flow = Some(self.refine(a, b, init, self.cfg.warps, self.cfg.iterations));
            }
        });
        // The final differentiable step at full resolution (also run without autograd, so the
        // value does not depend on the mode).
        let flow = flow.map(|f| {
            let (a, b) = &pyr[0];
            self.refine(a, b, f.detach(), 1, self.cfg.grad_iterations)
        });
        let s = first.size();
        flow.unwrap_or_else(|| Tensor::zeros([s[0], 2, s[2], s[3]], (Kind::Float, Device::Cpu)))
            .to_kind(kind)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth texture shifted by a known sub-pixel amount is recovered (interior pixels).
    #[test]
    fn recovers_a_translation() {
        tch::manual_seed(1);
        let base = Tensor::rand([1, 3, 12, 12], (Kind::Float, Device::Cpu)).upsample_bicubic2d(
            [96, 96],
            false,
            None,
            None,
        );
        let truth = Tensor::from_slice(&[2.5f32, -1.25])
            .view([1, 2, 1, 1])
            .expand([1, 2, 96, 96], true);
        // first(x) = second(x + F): sample `base` at x − F to build `second`... i.e. first is
        // `second` warped by F.
        let second = base.shallow_clone();
        let first = crate::warp::warp_clamped(&second, &truth);
        let f = Classical::default().flow(&first, &second);
        let err = (f - &truth)
            .narrow(2, 16, 64)
            .narrow(3, 16, 64)
            .abs()
            .mean(Kind::Float);
        let e = f64::try_from(err).unwrap();
        assert!(e < 0.2, "mean error {e}");
    }

    /// Gradients reach both images (through the final differentiable step), and the value does
    /// not depend on whether autograd is on.
    #[test]
    fn differentiable_and_mode_independent() {
        let a = Tensor::rand([1, 3, 40, 48], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let b = Tensor::rand([1, 3, 40, 48], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let est = Classical::default();
        let f = est.flow(&a, &b);
        let g = tch::no_grad(|| est.flow(&a, &b));
        assert!(f.detach().allclose(&g, 1e-6, 1e-6, false));
        f.square().sum(Kind::Float).backward();
        for t in [&a, &b] {
            assert!(f64::try_from(t.grad().abs().sum(Kind::Float)).unwrap() > 0.0);
        }
    }
}
