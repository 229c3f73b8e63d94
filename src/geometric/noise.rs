//! Sensor noise of a view, estimated from the image itself, and the pre-blur it calls for.
//!
//! The velocity step (DIS flow, photometric and forward–backward checks) runs on the views'
//! luma. On clean images it is best at full sharpness: camera motion needs every detail for
//! sub-pixel accuracy. On noisy ones (a real sensor, σ of a few levels) the flow's gradients
//! and the photometric check see the noise, and a light blur first helps, on camera motion
//! and on moving objects alike. So the blur follows the estimated noise
//! ([`super::GeometricParams::denoise`]).

use crate::flow::plane::Plane;
use rayon::prelude::*;

/// Standard deviation of white noise in `img` (intensities in [0, 1]), by Immerkær's method
/// ("Fast noise variance estimation", CVIU 1996): the mean absolute response to the 3×3
/// kernel `[1 −2 1; −2 4 −2; 1 −2 1]`, which is blind to planes and to most of an image's
/// edges, scaled so that white noise of σ gives σ. Textured but clean images read a little
/// above zero (synthetic 256² views: 0.2–1.0 levels of 255). 0 for images under 3×3.
pub fn noise_sigma(img: &Plane) -> f32 {
    let (w, h) = (img.w, img.h);
    if w < 3 || h < 3 {
        return 0.0;
    }
    let sum: f64 = (1..h - 1)
        .into_par_iter()
        .map(|y| {
            let (a, b, c) = (img.row(y - 1), img.row(y), img.row(y + 1));
            let mut s = 0.0f64;
            for x in 1..w - 1 {
                let r = (a[x - 1] + a[x + 1] + c[x - 1] + c[x + 1])
                    - 2.0 * (a[x] + c[x] + b[x - 1] + b[x + 1])
                    + 4.0 * b[x];
                s += f64::from(r.abs());
            }
            s
        })
        .sum();
    let n = ((w - 2) * (h - 2)) as f64;
    ((std::f64::consts::FRAC_PI_2).sqrt() * sum / (6.0 * n)) as f32
}

/// How strongly to blur the velocity step's luma for a noise level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Denoise {
    /// σ (flow-grid pixels) of the blur at and above `full` noise.
    pub sigma: f64,
    /// Estimated noise (σ, intensities in [0, 1]) at and below which nothing is blurred.
    pub clean: f64,
    /// Estimated noise at which the blur reaches `sigma` (linear in between).
    pub full: f64,
}

impl Default for Denoise {
    /// Measured with `drsc eval` on the hard valid split with uniform noise added to the RS
    /// images (ffmpeg `noise=alls=8:allf=u`, which reads as 1.6–2.1 levels here): a blur of σ
    /// 0.8 / 1.2 / 1.6 px gave +0.60 / +0.58 / +0.76 dB; on the clean valid splits the same
    /// blur cost up to 0.8 dB on camera motion, so clean views (≤ 1.0 level) are not blurred.
    fn default() -> Self {
        Self {
            sigma: 1.4,
            clean: 1.0 / 255.0,
            full: 1.5 / 255.0,
        }
    }
}

impl Denoise {
    /// The blur σ for estimated noise `noise` (0: none).
    pub fn blur_for(&self, noise: f32) -> f32 {
        let span = (self.full - self.clean).max(1e-9);
        let k = ((f64::from(noise) - self.clean) / span).clamp(0.0, 1.0);
        (k * self.sigma) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A smooth, textured image: a ramp and a few slow sinusoids, in [0.1, 0.9].
    fn scene(w: usize, h: usize) -> Plane {
        Plane::from_fn(w, h, |x, y| {
            let (x, y) = (x as f32, y as f32);
            0.5 + 0.2 * (x / 9.0).sin() * (y / 13.0).cos() + 0.1 * (x + y) / (w + h) as f32 - 0.05
        })
    }

    #[test]
    fn reads_the_noise_that_was_added_and_little_on_a_clean_image() {
        let (w, h) = (160, 120);
        let clean = scene(w, h);
        assert!(
            noise_sigma(&clean) < 0.5 / 255.0,
            "{}",
            noise_sigma(&clean) * 255.0
        );
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for sigma in [2.0f32 / 255.0, 5.0 / 255.0] {
            // Uniform noise of standard deviation σ: half-width σ·√3.
            let a = sigma * 3f32.sqrt();
            let data = clean
                .data
                .iter()
                .map(|v| v + rng.gen_range(-a..a))
                .collect();
            let noisy = Plane { w, h, data };
            let est = noise_sigma(&noisy);
            assert!(
                (est / sigma - 1.0).abs() < 0.1,
                "σ {} read as {}",
                sigma * 255.0,
                est * 255.0
            );
        }
        assert_eq!(noise_sigma(&Plane::filled(2, 9, 0.5)), 0.0);
    }

    #[test]
    fn blur_is_off_on_clean_views_and_full_on_noisy_ones() {
        let d = Denoise::default();
        assert_eq!(d.blur_for(0.0), 0.0);
        assert_eq!(d.blur_for(0.9 / 255.0), 0.0);
        let mid = d.blur_for(1.25 / 255.0);
        assert!(mid > 0.0 && mid < d.sigma as f32, "{mid}");
        assert!((d.blur_for(1.5 / 255.0) - d.sigma as f32).abs() < 1e-6);
        assert!((d.blur_for(9.0 / 255.0) - d.sigma as f32).abs() < 1e-6);
    }
}
