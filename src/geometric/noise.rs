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
    /// Views whose [`blockiness`] exceeds this (either view) were block-coded (JPEG, MJPEG):
    /// the codec's quantisation error misleads the flow like noise, but the Laplacian noise
    /// estimate reads it as clean (0.1–0.7 levels), so such views get at least
    /// `blocky_sigma` (`f64::INFINITY`: never).
    pub blocky: f64,
    pub blocky_sigma: f64,
}

impl Default for Denoise {
    /// Measured with `drsc eval` on the hard valid split with uniform noise added to the RS
    /// images (ffmpeg `noise=alls=8:allf=u`, which reads as 1.6–2.1 levels here): a blur of σ
    /// 0.8 / 1.2 / 1.6 px gave +0.60 / +0.58 / +0.76 dB; on the clean valid splits the same
    /// blur cost up to 0.8 dB on camera motion, so clean views (≤ 1.0 level) are not blurred.
    ///
    /// Block-coded views: the hard test split's RS images through ffmpeg JPEG `-q:v 8` read
    /// 1.6–5.4, the hard valid split's 1.5–200 (a flat view), through `-q:v 3` 1.2–4.4; every
    /// clean, noisy and vignetted split 0.8–1.15. A blur of σ 1.4 / 2.0 / 2.8 on all pairs of
    /// the JPEG test split gave mean 32.64 → 32.98 / 33.06 / 33.09 dB, of the JPEG valid split
    /// 33.41 → 33.78 / 33.83 (σ 1.4 / 2.0), of the `-q:v 3` one 34.88 → 34.98 / 35.03.
    fn default() -> Self {
        Self {
            sigma: 1.4,
            clean: 1.0 / 255.0,
            full: 1.5 / 255.0,
            blocky: 1.3,
            blocky_sigma: 2.0,
        }
    }
}

impl Denoise {
    /// The blur σ for views with estimated noise `noise` and [`blockiness`] `blocks` (the
    /// larger of the two views'; 0: no blur).
    pub fn blur_for_views(&self, noise: f32, blocks: f32) -> f32 {
        let sigma = self.blur_for(noise);
        if f64::from(blocks) > self.blocky {
            sigma.max(self.blocky_sigma as f32)
        } else {
            sigma
        }
    }

    /// The blur σ for estimated noise `noise` (0: none).
    pub fn blur_for(&self, noise: f32) -> f32 {
        let span = (self.full - self.clean).max(1e-9);
        let k = ((f64::from(noise) - self.clean) / span).clamp(0.0, 1.0);
        (k * self.sigma) as f32
    }
}

/// Blocking of an 8 × 8 block transform codec (JPEG, MJPEG) in `img` (full resolution, as
/// decoded): per direction, the mean absolute step across the block grid's boundaries (between
/// pixels 8k − 1 and 8k) over the largest mean step at any of the 7 other phases, averaged over
/// the two directions. About 1 or less on images that were not block-coded, or were resized or
/// shifted after (then another phase carries the blocks); well above 1 on compressed ones. 1 for
/// images under 16 × 16.
pub fn blockiness(img: &Plane) -> f32 {
    let (w, h) = (img.w, img.h);
    if w < 16 || h < 16 {
        return 1.0;
    }
    // Sums of |step| per phase (x or y mod 8 of the step's right or lower pixel), horizontal
    // then vertical.
    let sums = (1..h)
        .into_par_iter()
        .map(|y| {
            let (up, row) = (img.row(y - 1), img.row(y));
            let mut acc = [0.0f64; 16];
            for x in 1..w {
                acc[x % 8] += f64::from((row[x] - row[x - 1]).abs());
            }
            let vert: f64 = (0..w).map(|x| f64::from((row[x] - up[x]).abs())).sum();
            acc[8 + y % 8] += vert;
            acc
        })
        .reduce(
            || [0.0f64; 16],
            |mut a, b| {
                for (a, b) in a.iter_mut().zip(b) {
                    *a += b;
                }
                a
            },
        );
    // Horizontal phases hold the same number of steps up to one column, vertical ones the rows
    // of that phase: normalise each by its count.
    let rows_of = |k: usize| (1..h).filter(|y| y % 8 == k).count().max(1) as f64;
    let cols_of = |k: usize| (1..w).filter(|x| x % 8 == k).count().max(1) as f64;
    let ratio = |mean: &dyn Fn(usize) -> f64| {
        let others = (1..8).map(mean).fold(0.0f64, f64::max);
        if others > 0.0 {
            mean(0) / others
        } else {
            1.0
        }
    };
    let rh = ratio(&|k| sums[k] / cols_of(k));
    let rv = ratio(&|k| sums[8 + k] / rows_of(k));
    ((rh + rv) / 2.0) as f32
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

    /// An image with a codec's 8 × 8 blocks (a constant error per block, as coarse DCT
    /// quantisation leaves) reads well above 1; the same image clean, or its blocks shifted off
    /// the grid, reads about 1; only the blocked views get the codec blur.
    #[test]
    fn finds_a_codecs_block_grid() {
        let (w, h) = (160, 120);
        let clean = scene(w, h);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let offsets: Vec<f32> = (0..(w / 8 + 1) * (h / 8 + 1))
            .map(|_| rng.gen_range(-0.02..0.02))
            .collect();
        let blocked = |shift: usize| {
            Plane::from_fn(w, h, |x, y| {
                let (bx, by) = ((x + shift) / 8, (y + shift) / 8);
                clean.data[y * w + x] + offsets[by * (w / 8 + 1) + bx]
            })
        };
        let (c, b, off) = (
            blockiness(&clean),
            blockiness(&blocked(0)),
            blockiness(&blocked(3)),
        );
        assert!((0.8..1.2).contains(&c), "clean {c}");
        assert!(b > 2.0, "blocked {b}");
        assert!(off < 1.2, "blocks off the grid {off}");
        let d = Denoise::default();
        assert_eq!(d.blur_for_views(0.0, c), 0.0);
        assert_eq!(d.blur_for_views(0.0, b), d.blocky_sigma as f32);
        assert_eq!(d.blur_for_views(1.0, b), d.sigma.max(d.blocky_sigma) as f32);
        assert_eq!(blockiness(&Plane::filled(8, 8, 0.5)), 1.0);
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
