//! The DRSC network's in-network warp (`models/warplayer.py`, SELFDRSC.md §3.1).

use tch::{Kind, Tensor};

/// `linspace(−1, 1)` base grid as `[N, H, W, 2]` (x, y), in the input's dtype and device.
pub fn base_grid(n: i64, h: i64, w: i64, like: &Tensor) -> Tensor {
    let opts = (Kind::Float, like.device());
    let gx = Tensor::linspace(-1.0, 1.0, w, opts)
        .view([1, 1, w])
        .expand([n, h, w], false);
    let gy = Tensor::linspace(-1.0, 1.0, h, opts)
        .view([1, h, 1])
        .expand([n, h, w], false);
    Tensor::stack(&[gx, gy], 3).to_kind(like.kind())
}

/// Bilinear backward warp with the sample position clamped to the image (border behaviour):
/// `out(p) = img(clamp(p + flow(p)))`.
///
/// * `img`: `[N, C, H, W]`
/// * `flow`: `[N, 2, H, W]` in pixels (channel 0 = dx, 1 = dy)
/// * returns `[N, C, H, W]`
///
/// Exactly `warplayer.warp`: grid = linspace(−1,1) + flow/((size−1)/2), clamped to [−1, 1],
/// `grid_sample(bilinear, zeros, align_corners=True)`.
pub fn warp_clamped(img: &Tensor, flow: &Tensor) -> Tensor {
    if img.kind() != Kind::Float && img.kind() != Kind::Double {
        // Reduced precision (bf16/f16): sample in f32; the grid needs the resolution.
        return warp_clamped(&img.to_kind(Kind::Float), &flow.to_kind(Kind::Float))
            .to_kind(img.kind());
    }
    let s = img.size();
    let (n, h, w) = (flow.size()[0], flow.size()[2], flow.size()[3]);
    let fx = flow.narrow(1, 0, 1) / ((s[3] as f64 - 1.0) / 2.0);
    let fy = flow.narrow(1, 1, 1) / ((s[2] as f64 - 1.0) / 2.0);
    let f = Tensor::cat(&[fx, fy], 1).permute([0, 2, 3, 1]);
    let g = (base_grid(n, h, w, flow) + f).clamp(-1.0, 1.0);
    img.grid_sampler(&g, 0, 0, true)
}

/// `multi_warp`: warps `img` with each of the K flow pairs of `flows` and concatenates the results
/// frame-major.
///
/// * `img`: `[N, C, H, W]`
/// * `flows`: `[N, 2K, H, W]`
/// * returns `[N, K·C, H, W]` (channels `k·C .. (k+1)·C` = `img` warped by pair k)
pub fn multi_warp_clamped(img: &Tensor, flows: &Tensor) -> Tensor {
    let s = img.size();
    let (n, c, h, w) = (s[0], s[1], s[2], s[3]);
    let k = flows.size()[1] / 2;
    let fh = flows.size()[2];
    let fw = flows.size()[3];
    // One batched grid_sample: [N·K, C, H, W] images, [N·K, 2, H, W] flows.
    let imgs = img
        .unsqueeze(1)
        .expand([n, k, c, h, w], false)
        .reshape([n * k, c, h, w]);
    let f = flows.reshape([n * k, 2, fh, fw]);
    warp_clamped(&imgs, &f).reshape([n, k * c, fh, fw])
}

/// `(flow_x/((W−1)/2), flow_y/((H−1)/2))` as an `[N, H, W, 2]` grid offset.
fn normalised_offset(flow: &Tensor, h: i64, w: i64) -> Tensor {
    let fx = flow.narrow(1, 0, 1) / ((w as f64 - 1.0) / 2.0);
    let fy = flow.narrow(1, 1, 1) / ((h as f64 - 1.0) / 2.0);
    Tensor::cat(&[fx, fy], 1).permute([0, 2, 3, 1])
}

/// 1 where `sampled_ones` exceeds 0.999, else 0 (no gradient: the official code overwrites every
/// entry with a constant).
fn validity(sampled_ones: &Tensor) -> Tensor {
    sampled_ones.detach().gt(0.999).to_kind(sampled_ones.kind())
}

/// The BDWarping backward warp `B(img, flow)` of the training losses (`ModelSRSCRSG.warp`,
/// SELFDRSC.md §5.4). It differs from [`warp_clamped`]:
///
/// * grid `2(p + flow)/(size − 1) − 1` sampled with `align_corners=false` and **border**
///   padding, i.e. at `(p + flow)·size/(size − 1) − 0.5` in pixels (a slight zoom, a quirk);
/// * times a validity mask: a ones image sampled the same way with zeros padding, thresholded at
///   0.999, so samples that fall (essentially) outside the image become 0.
///
/// * `img`: `[N, C, H, W]`, `flow`: `[N, 2, H, W]` pixels → `[N, C, H, W]`
pub fn warp_border_masked(img: &Tensor, flow: &Tensor) -> Tensor {
    let s = flow.size();
    let (n, h, w) = (s[0], s[2], s[3]);
    let grid = base_grid(n, h, w, flow) + normalised_offset(flow, h, w);
    let out = img.grid_sampler(&grid, 0, 1, false);
    let ones = Tensor::ones([n, 1, h, w], (img.kind(), img.device()));
    let mask = tch::no_grad(|| validity(&ones.grid_sampler(&grid.detach(), 0, 0, false)));
    out * mask
}

/// PWC-Net's internal backward warp (`Backward` of sniklaus' pytorch-pwc, SELFDRSC.md §5.2):
/// `linspace(−1, 1)` grid plus the normalised flow, bilinear, **zeros** padding,
/// `align_corners=false`; a ones channel warped alongside gives the validity mask (> 0.999).
///
/// * `img`: `[N, C, h, w]`, `flow`: `[N, 2, h, w]` pixels of this level → `[N, C, h, w]`
pub fn warp_zeros_masked(img: &Tensor, flow: &Tensor) -> Tensor {
    let s = img.size();
    let (n, c, h, w) = (s[0], s[1], s[2], s[3]);
    let grid = base_grid(n, h, w, flow) + normalised_offset(flow, h, w);
    let ones = Tensor::ones([n, 1, h, w], (img.kind(), img.device()));
    let out = Tensor::cat(&[img, &ones], 1).grid_sampler(&grid, 0, 0, false);
    let mask = validity(&out.narrow(1, c, 1));
    out.narrow(1, 0, c) * mask
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn zero_flow_is_identity_and_shift_is_exact() {
        let img = Tensor::rand([1, 3, 8, 10], (Kind::Float, Device::Cpu));
        let zero = Tensor::zeros([1, 2, 8, 10], (Kind::Float, Device::Cpu));
        let out = warp_clamped(&img, &zero);
        assert!(f64::try_from((out - &img).abs().max()).unwrap() < 1e-6);
        // dx = +1: out(x) = img(x+1), last column clamps to the border.
        let shift = Tensor::zeros([1, 2, 8, 10], (Kind::Float, Device::Cpu));
        let _ = shift.narrow(1, 0, 1).fill_(1.0);
        let out = warp_clamped(&img, &shift);
        let want = img.narrow(3, 1, 9);
        let got = out.narrow(3, 0, 9);
        assert!(f64::try_from((got - want).abs().max()).unwrap() < 1e-5);
        let border = out.narrow(3, 9, 1) - img.narrow(3, 9, 1);
        assert!(f64::try_from(border.abs().max()).unwrap() < 1e-5);
    }

    #[test]
    fn multi_warp_equals_per_pair_warps() {
        let img = Tensor::rand([2, 3, 8, 8], (Kind::Float, Device::Cpu));
        let flows = Tensor::randn([2, 6, 8, 8], (Kind::Float, Device::Cpu));
        let all = multi_warp_clamped(&img, &flows);
        for k in 0..3 {
            let one = warp_clamped(&img, &flows.narrow(1, 2 * k, 2));
            assert!(all.narrow(1, 3 * k, 3).equal(&one));
        }
    }
}
