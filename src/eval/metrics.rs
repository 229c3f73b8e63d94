//! PSNR and SSIM as the official test script computes them (SELFDRSC.md §9,
//! `utils_image.calculate_psnr` / `calculate_ssim`): 8-bit images (rounded), a border cropped on
//! every side, PSNR over all channels, MATLAB-style SSIM (11×11 Gaussian, σ = 1.5, 'valid'
//! region, C1 = (0.01·255)², C2 = (0.03·255)²) per channel and averaged.

use tch::{Kind, Tensor};

/// The official test's border (the training-time validation uses 1).
pub const TEST_BORDER: i64 = 20;

/// `[C, H, W]` in [0, 1] → the same as f64 on the 0–255 grid: `round(clamp(x)·255)`.
pub fn quantize(x: &Tensor) -> Tensor {
    (x.to_kind(Kind::Double).clamp(0.0, 1.0) * 255.0).round()
}

fn crop(x: &Tensor, border: i64) -> Tensor {
    let s = x.size();
    let (h, w) = (s[s.len() - 2], s[s.len() - 1]);
    let b = border.min((h - 1) / 2).min((w - 1) / 2).max(0);
    x.narrow(-2, b, h - 2 * b).narrow(-1, b, w - 2 * b)
}

/// PSNR in dB of two `[C, H, W]` images in [0, 1] (quantised to 8 bits, border cropped).
/// Identical images give `f64::INFINITY`.
pub fn psnr(a: &Tensor, b: &Tensor, border: i64) -> f64 {
    let a = crop(&quantize(a), border);
    let b = crop(&quantize(b), border);
    let mse = f64::try_from((a - b).square().mean(Kind::Double)).unwrap_or(f64::NAN);
    if mse == 0.0 {
        return f64::INFINITY;
    }
    20.0 * (255.0 / mse.sqrt()).log10()
}

/// The 11×11 Gaussian window (σ = 1.5) as `cv2.getGaussianKernel` ⊗ its transpose.
fn window(device: tch::Device) -> Tensor {
    let k: Vec<f64> = (0..11)
        .map(|i| {
            let d = i as f64 - 5.0;
            (-(d * d) / (2.0 * 1.5 * 1.5)).exp()
        })
        .collect();
    let s: f64 = k.iter().sum();
    let g = Tensor::from_slice(&k).to_device(device) / s;
    g.view([11, 1])
        .matmul(&g.view([1, 11]))
        .view([1, 1, 11, 11])
}

/// MATLAB-style SSIM of two `[C, H, W]` images in [0, 1] (quantised, border cropped), the mean
/// over channels of each channel's mean SSIM map.
pub fn ssim(a: &Tensor, b: &Tensor, border: i64) -> f64 {
    let a = crop(&quantize(a), border).unsqueeze(1);
    let b = crop(&quantize(b), border).unsqueeze(1);
    let w = window(a.device());
    let f = |x: &Tensor| x.conv2d(&w, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1);
    let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
    let (mu1, mu2) = (f(&a), f(&b));
    let (mu1_sq, mu2_sq, mu12) = (mu1.square(), mu2.square(), &mu1 * &mu2);
    let s1 = f(&a.square()) - &mu1_sq;
    let s2 = f(&b.square()) - &mu2_sq;
    let s12 = f(&(&a * &b)) - &mu12;
    let map = ((&mu12 * 2.0 + c1) * (s12 * 2.0 + c2)) / ((mu1_sq + mu2_sq + c1) * (s1 + s2 + c2));
    // Mean per channel, then over channels (equal sizes: the overall mean).
    f64::try_from(map.mean(Kind::Double)).unwrap_or(f64::NAN)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn identical_and_known_values() {
        let a = Tensor::rand([3, 40, 50], (Kind::Float, Device::Cpu));
        assert!(psnr(&a, &a, 1).is_infinite());
        assert!((ssim(&a, &a, 1) - 1.0).abs() < 1e-12);
        // A constant offset of 10 levels: MSE 100, PSNR = 20·log10(255/10).
        let b = (quantize(&a).clamp(0.0, 200.0) / 255.0).to_kind(Kind::Float);
        let c = &b + 10.0 / 255.0;
        let p = psnr(&b, &c, 0);
        assert!((p - 20.0 * (25.5f64).log10()).abs() < 1e-6, "{p}");
        assert!(ssim(&b, &c, 0) < 1.0);
    }
}
