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
/// Identical images score [`psnr_ceiling`] of the compared size, not infinity.
pub fn psnr(a: &Tensor, b: &Tensor, border: i64) -> f64 {
    let a = crop(&quantize(a), border);
    let b = crop(&quantize(b), border);
    let mse = f64::try_from((&a - &b).square().mean(Kind::Double)).unwrap_or(f64::NAN);
    psnr_of_mse(mse, a.numel())
}

/// The PSNR (dB) that identical 8-bit images of `samples` values (channels × rows × columns,
/// after the border crop) score: that of a one-level error in a single sample, `10·log10(255²·
/// samples)`, the highest finite PSNR at that size (99.6 dB for 3 × 216 × 216, a 256-px frame
/// inside the 20-px border). The official script returns infinity there, which makes every
/// mean that includes such a frame infinite (and JSON has no infinity); this keeps means finite
/// and ordered, as no other frame scores above it. Reports count such frames
/// ([`super::report::Score::exact`]).
pub fn psnr_ceiling(samples: usize) -> f64 {
    10.0 * (255.0f64 * 255.0 * samples.max(1) as f64).log10()
}

/// The 11-tap Gaussian (σ = 1.5) of `cv2.getGaussianKernel`, `[11]` f64.
fn gaussian(device: tch::Device) -> Tensor {
    let k: Vec<f64> = (0..11)
        .map(|i| {
            let d = i as f64 - 5.0;
            (-(d * d) / (2.0 * 1.5 * 1.5)).exp()
        })
        .collect();
    let s: f64 = k.iter().sum();
    Tensor::from_slice(&k).to_device(device) / s
}

/// The 11×11 Gaussian window (σ = 1.5) as `cv2.getGaussianKernel` ⊗ its transpose.
fn window(device: tch::Device) -> Tensor {
    let g = gaussian(device);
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

/// PSNR and SSIM of every frame of `pred` against `gt` (both `[N, C, H, W]` in [0, 1]) in one
/// pass: the same protocol as [`psnr`] and [`ssim`] (8-bit quantisation, border, MATLAB SSIM),
/// with the SSIM convolutions batched over frames and channels in f32 (variances from data
/// shifted by 128 so that f32 keeps them to ~1e-6 of [`ssim`]'s f64 values) and separable (the
/// window is the outer product of a 1-D Gaussian: 22 instead of 121 multiply-adds a pixel).
/// Scoring several predictions against one GT: [`Reference`].
pub fn psnr_ssim_frames(pred: &Tensor, gt: &Tensor, border: i64) -> (Vec<f64>, Vec<f64>) {
    Reference::new(gt, border).score(pred)
}

/// The GT side of [`psnr_ssim_frames`], computed once for every method scored against it: the
/// quantised, cropped frames and their SSIM mean and variance (two of the five window
/// convolutions a score needs).
pub struct Reference {
    border: i64,
    /// Quantised, cropped GT `[N, C, h, w]` (f64, 0–255).
    q: Tensor,
    /// The same in f32, shifted by −128, `[N, C, h, w]`.
    b0: Tensor,
    /// Window means of the GT, and of it shifted by −128, and its window variance,
    /// `[N, C, h − 10, w − 10]`.
    mu2: Tensor,
    m2: Tensor,
    s2: Tensor,
}

/// The 1-D Gaussian as horizontal and vertical f32 kernels.
fn separable(device: tch::Device) -> (Tensor, Tensor) {
    let g = gaussian(device).to_kind(Kind::Float);
    (g.view([1, 1, 1, 11]), g.view([1, 1, 11, 1]))
}

/// The 11×11 window mean ('valid', separable) of every channel of `x` `[M, C, H, W]`.
fn window_mean(x: &Tensor, (gx, gy): &(Tensor, Tensor)) -> Tensor {
    let s = x.size();
    let m = x
        .reshape([s[0] * s[1], 1, s[2], s[3]])
        .conv2d(gx, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1)
        .conv2d(gy, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1);
    let o = m.size();
    m.reshape([s[0], s[1], o[2], o[3]])
}

impl Reference {
    /// The reference `gt` `[N, C, H, W]` in [0, 1] with `border` cropped.
    pub fn new(gt: &Tensor, border: i64) -> Self {
        let q = crop(&quantize(gt), border);
        let b = q.to_kind(Kind::Float);
        let k = separable(b.device());
        let mu2 = window_mean(&b, &k);
        let b0 = &b - 128.0;
        let m2 = &mu2 - 128.0;
        let s2 = window_mean(&b0.square(), &k) - m2.square();
        Self {
            border,
            q,
            b0,
            mu2,
            m2,
            s2,
        }
    }

    /// PSNR and SSIM of every frame of `pred` (`[N, C, H, W]` in [0, 1], the reference's shape).
    pub fn score(&self, pred: &Tensor) -> (Vec<f64>, Vec<f64>) {
        self.score_quantized(&crop(&quantize(pred), self.border))
    }

    /// [`Reference::score`] of one still image `img` `[C, H, W]` against every reference frame
    /// (the naive baselines: an RS input shown at every time), its quantisation and SSIM
    /// statistics computed once instead of once per frame. Equal to scoring `img` repeated.
    pub fn score_still(&self, img: &Tensor) -> (Vec<f64>, Vec<f64>) {
        self.score_quantized(&crop(&quantize(img), self.border).unsqueeze(0))
    }

    /// The scores of every reference frame against `a`, quantised and cropped like the
    /// reference: `[N, C, h, w]`, or `[1, C, h, w]` for one image against every frame
    /// (broadcast).
    fn score_quantized(&self, a: &Tensor) -> (Vec<f64>, Vec<f64>) {
        let n = self.q.size()[0];
        let nan = || vec![f64::NAN; n as usize];
        let per_frame = self.q.numel() / n.max(1) as usize;
        let mse = (a - &self.q)
            .square()
            .mean_dim([1i64, 2, 3].as_slice(), false, Kind::Double);
        let psnrs = Vec::<f64>::try_from(mse)
            .unwrap_or_else(|_| nan())
            .into_iter()
            .map(|m| psnr_of_mse(m, per_frame))
            .collect();
        let a = a.to_kind(Kind::Float);
        let k = separable(a.device());
        let (c1, c2) = ((0.01f64 * 255.0).powi(2), (0.03f64 * 255.0).powi(2));
        let mu1 = window_mean(&a, &k);
        let a0 = &a - 128.0;
        let m1 = &mu1 - 128.0;
        let s1 = window_mean(&a0.square(), &k) - m1.square();
        // a0·b0 per frame (broadcast when `a` is one image), then its window mean.
        let s12 = window_mean(&(&a0 * &self.b0), &k) - &m1 * &self.m2;
        let map = ((&mu1 * &self.mu2 * 2.0 + c1) * (s12 * 2.0 + c2))
            / ((mu1.square() + self.mu2.square() + c1) * (s1 + &self.s2 + c2));
        let per = map.to_kind(Kind::Double).reshape([n, -1]).mean_dim(
            [1i64].as_slice(),
            false,
            Kind::Double,
        );
        let ssims = Vec::<f64>::try_from(per).unwrap_or_else(|_| nan());
        (psnrs, ssims)
    }
}

/// PSNR in dB of an 8-bit MSE over `samples` values ([`psnr_ceiling`] for identical images).
fn psnr_of_mse(m: f64, samples: usize) -> f64 {
    if m == 0.0 {
        psnr_ceiling(samples)
    } else {
        20.0 * (255.0 / m.sqrt()).log10()
    }
}

impl Reference {
    /// What a frame identical to its reference frame scores ([`psnr_ceiling`]).
    pub fn ceiling(&self) -> f64 {
        let n = self.q.size()[0].max(1) as usize;
        psnr_ceiling(self.q.numel() / n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn identical_and_known_values() {
        let a = Tensor::rand([3, 40, 50], (Kind::Float, Device::Cpu));
        // Identical: the one-level-error bound of 3 × 38 × 48 samples, above any real score.
        let top = psnr(&a, &a, 1);
        assert!((top - psnr_ceiling(3 * 38 * 48)).abs() < 1e-9, "{top}");
        // One sample one level off (inside the crop) scores the same: no error scores higher.
        let q = quantize(&a);
        let v = f64::try_from(q.get(0).get(5).get(5)).unwrap();
        let _ = q
            .get(0)
            .get(5)
            .get(5)
            .fill_(if v < 255.0 { v + 1.0 } else { v - 1.0 });
        let near = psnr(&a, &(q / 255.0).to_kind(Kind::Float), 1);
        assert!((near - top).abs() < 1e-9, "{near} vs {top}");
        assert!((ssim(&a, &a, 1) - 1.0).abs() < 1e-12);
        // A constant offset of 10 levels: MSE 100, PSNR = 20·log10(255/10).
        let b = (quantize(&a).clamp(0.0, 200.0) / 255.0).to_kind(Kind::Float);
        let c = &b + 10.0 / 255.0;
        let p = psnr(&b, &c, 0);
        assert!((p - 20.0 * (25.5f64).log10()).abs() < 1e-6, "{p}");
        assert!(ssim(&b, &c, 0) < 1.0);
    }

    #[test]
    fn batched_scores_equal_the_per_frame_protocol() {
        tch::manual_seed(3);
        let gt = Tensor::rand([4, 3, 48, 40], (Kind::Float, Device::Cpu));
        let noise = Tensor::randn([4, 3, 48, 40], (Kind::Float, Device::Cpu)) * 0.05;
        let pred = (&gt + noise).clamp(0.0, 1.0);
        let (p, s) = psnr_ssim_frames(&pred, &gt, 4);
        for k in 0..4 {
            let (pk, sk) = (
                psnr(&pred.get(k), &gt.get(k), 4),
                ssim(&pred.get(k), &gt.get(k), 4),
            );
            assert!(
                (p[k as usize] - pk).abs() < 1e-9,
                "psnr {} vs {pk}",
                p[k as usize]
            );
            assert!(
                (s[k as usize] - sk).abs() < 1e-5,
                "ssim {} vs {sk}",
                s[k as usize]
            );
        }
        let (p, s) = psnr_ssim_frames(&gt, &gt, 0);
        let top = Reference::new(&gt, 0).ceiling();
        assert!((top - psnr_ceiling(3 * 48 * 40)).abs() < 1e-9);
        assert!(p.iter().all(|&v| v == top), "{p:?}");
        assert!(s.iter().all(|v| (v - 1.0).abs() < 1e-6));
    }

    /// A still image scored against every reference frame at once gives what scoring it
    /// repeated frame by frame gives, and one reference serves several predictions.
    #[test]
    fn still_images_and_shared_references_score_as_the_frames_do() {
        tch::manual_seed(5);
        let gt = Tensor::rand([3, 3, 40, 36], (Kind::Float, Device::Cpu));
        let still = (gt.get(1) + Tensor::randn([3, 40, 36], (Kind::Float, Device::Cpu)) * 0.1)
            .clamp(0.0, 1.0);
        let reference = Reference::new(&gt, 3);
        let (p, s) = reference.score_still(&still);
        let repeated = still.unsqueeze(0).expand_as(&gt);
        let (pr, sr) = psnr_ssim_frames(&repeated, &gt, 3);
        assert_eq!(p.len(), 3);
        for k in 0..3 {
            assert!(
                (p[k] - pr[k]).abs() < 1e-12,
                "psnr {k}: {} vs {}",
                p[k],
                pr[k]
            );
            assert!(
                (s[k] - sr[k]).abs() < 1e-9,
                "ssim {k}: {} vs {}",
                s[k],
                sr[k]
            );
        }
        // The frame it is closest to scores best; the reference is reusable.
        assert!(p[1] > p[0] && p[1] > p[2]);
        assert_eq!(reference.score(&repeated), (pr, sr));
    }
}
