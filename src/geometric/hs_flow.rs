//! Dense optical flow without learned weights: coarse-to-fine Horn–Schunck with warping and
//! median filtering, in tensor ops (runs on CPU or CUDA).

use crate::warp::base_grid;
use tch::{Kind, Tensor};

/// Parameters of [`hs_flow`].
#[derive(Debug, Clone, Copy)]
pub struct HsParams {
    /// Smoothness weight (intensities in [0, 1]).
    pub alpha: f64,
    /// Warping iterations per pyramid level.
    pub warps: usize,
    /// Jacobi iterations per warp.
    pub iters: usize,
    /// Coarsest level's shorter side is at least this.
    pub min_side: i64,
}

impl Default for HsParams {
    fn default() -> Self {
        Self {
            alpha: 0.04,
            warps: 3,
            iters: 40,
            min_side: 12,
        }
    }
}

/// Luma of `[B, 3, H, W]` RGB → `[B, 1, H, W]`.
pub fn gray(rgb: &Tensor) -> Tensor {
    let w = Tensor::from_slice(&[0.299f32, 0.587, 0.114])
        .to_device(rgb.device())
        .view([1, 3, 1, 1]);
    (rgb * w).sum_dim_intlist([1i64].as_slice(), true, Kind::Float)
}

fn conv_same(x: &Tensor, k: &Tensor) -> Tensor {
    let (kh, kw) = (k.size()[2], k.size()[3]);
    let p = x.pad([kw / 2, kw / 2, kh / 2, kh / 2], "replicate", None);
    p.conv2d(k, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1)
}

/// Separable Gaussian blur of `[B, 1, H, W]`.
pub fn blur(x: &Tensor, sigma: f64) -> Tensor {
    if sigma <= 0.0 {
        return x.shallow_clone();
    }
    let r = (3.0 * sigma).ceil() as i64;
    let vals: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let s: f32 = vals.iter().sum();
    let vals: Vec<f32> = vals.iter().map(|v| v / s).collect();
    let k = Tensor::from_slice(&vals).to_device(x.device());
    let n = vals.len() as i64;
    let c = x.size()[1];
    let kx = k.view([1, 1, 1, n]).repeat([c, 1, 1, 1]);
    let ky = k.view([1, 1, n, 1]).repeat([c, 1, 1, 1]);
    let p = x.pad([r, r, 0, 0], "replicate", None);
    let y = p.conv2d(&kx, None::<Tensor>, [1, 1], [0, 0], [1, 1], c);
    let p = y.pad([0, 0, r, r], "replicate", None);
    p.conv2d(&ky, None::<Tensor>, [1, 1], [0, 0], [1, 1], c)
}

/// Bilinear backward warp with border clamping in pixel units: `out(p) = img(p + flow(p))`.
/// `img` `[B, C, H, W]`, `flow` `[B, 2, H, W]`.
pub fn warp_border(img: &Tensor, flow: &Tensor) -> Tensor {
    let s = img.size();
    let (n, h, w) = (s[0], s[2], s[3]);
    let fx = flow.narrow(1, 0, 1) / ((w as f64 - 1.0).max(1.0) / 2.0);
    let fy = flow.narrow(1, 1, 1) / ((h as f64 - 1.0).max(1.0) / 2.0);
    let g = base_grid(n, h, w, img) + Tensor::cat(&[fx, fy], 1).permute([0, 2, 3, 1]);
    img.grid_sampler(&g, 0, 1, true)
}

/// 3×3 median filter of each channel, `[B, C, H, W]`.
fn median3(x: &Tensor) -> Tensor {
    let s = x.size();
    let p = x.pad([1, 1, 1, 1], "replicate", None);
    let patches = p.unfold(2, 3, 1).unfold(3, 3, 1); // [B,C,H,W,3,3]
    patches
        .reshape([s[0], s[1], s[2], s[3], 9])
        .median_dim(-1, false)
        .0
}

fn resize(x: &Tensor, h: i64, w: i64) -> Tensor {
    x.upsample_bilinear2d([h, w], false, None, None)
}

/// Backward flow from `a` to `b` (`a(x) ≈ b(x + f(x))`), both `[B, 1, H, W]` in [0, 1];
/// returns `[B, 2, H, W]` in pixels.
pub fn hs_flow(a: &Tensor, b: &Tensor, p: &HsParams) -> Tensor {
    tch::no_grad(|| {
        let s = a.size();
        let (h, w) = (s[2], s[3]);
        let mut sizes = vec![(h, w)];
        loop {
            let (sh, sw) = sizes[sizes.len() - 1];
            if sh.min(sw) / 2 < p.min_side {
                break;
            }
            sizes.push(((sh + 1) / 2, (sw + 1) / 2));
        }
        let avg = Tensor::from_slice(&[
            1.0f32 / 12.0,
            1.0 / 6.0,
            1.0 / 12.0,
            1.0 / 6.0,
            0.0,
            1.0 / 6.0,
            1.0 / 12.0,
            1.0 / 6.0,
            1.0 / 12.0,
        ])
        .to_device(a.device())
        .view([1, 1, 3, 3])
        .repeat([2, 1, 1, 1]);
        let dx = Tensor::from_slice(&[-0.5f32, 0.0, 0.5])
            .to_device(a.device())
            .view([1, 1, 1, 3]);
        let dy = dx.view([1, 1, 3, 1]);
        let a0 = blur(a, 1.0);
        let b0 = blur(b, 1.0);
        let mut flow = Tensor::zeros(
            [s[0], 2, sizes[sizes.len() - 1].0, sizes[sizes.len() - 1].1],
            (Kind::Float, a.device()),
        );
        for (li, &(lh, lw)) in sizes.iter().enumerate().rev() {
            let (al, bl) = if li == 0 {
                (a0.shallow_clone(), b0.shallow_clone())
            } else {
                let sigma = 0.5 * (1u64 << li) as f64;
                (
                    resize(&blur(a, sigma), lh, lw),
                    resize(&blur(b, sigma), lh, lw),
                )
            };
            let fs = flow.size();
            if (fs[2], fs[3]) != (lh, lw) {
                let sx = lw as f64 / fs[3] as f64;
                let sy = lh as f64 / fs[2] as f64;
                let up = resize(&flow, lh, lw);
                flow = Tensor::cat(&[up.narrow(1, 0, 1) * sx, up.narrow(1, 1, 1) * sy], 1);
            }
            let alpha2 = p.alpha * p.alpha;
            for _ in 0..p.warps {
                let bw = warp_border(&bl, &flow);
                let ix = (conv_same(&bw, &dx) + conv_same(&al, &dx)) * 0.5;
                let iy = (conv_same(&bw, &dy) + conv_same(&al, &dy)) * 0.5;
                let it = &bw - &al;
                let denom = &ix * &ix + &iy * &iy + alpha2;
                let f0x = flow.narrow(1, 0, 1);
                let f0y = flow.narrow(1, 1, 1);
                let mut u = flow.shallow_clone();
                for _ in 0..p.iters {
                    let ubar = u.pad([1, 1, 1, 1], "replicate", None).conv2d(
                        &avg,
                        None::<Tensor>,
                        [1, 1],
                        [0, 0],
                        [1, 1],
                        2,
                    );
                    let ux = ubar.narrow(1, 0, 1);
                    let uy = ubar.narrow(1, 1, 1);
                    let r = (&ix * (&ux - &f0x) + &iy * (&uy - &f0y) + &it) / &denom;
                    u = Tensor::cat(&[&ux - &ix * &r, &uy - &iy * &r], 1);
                }
                flow = median3(&u);
            }
        }
        flow
    })
}
