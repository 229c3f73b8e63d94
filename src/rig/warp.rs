//! [`Rig::apply`] on compact interleaved images ([`Pixels`], 8 or 16 bits), in plain Rust:
//! what the server and `correct-video` run on every b2t image before it is queued, without a
//! tensor round trip. Same sampling as the tensor version (bicubic, border padding, pixel
//! centres at integers); 8-bit output rounds, so the two agree within one grey level.

use super::{Orientation, Rig};
use crate::imageio::{Pixels, Samples};
use crate::warp::cubic::cubic_weights;
use crate::Result;
use rayon::prelude::*;

impl Rig {
    /// Aligns a raw b2t image with t2b (see [`Rig::apply`]), keeping its sample depth.
    ///
    /// # Errors
    /// [`crate::Error::InvalidArgument`] when the image is not the calibration's size.
    pub fn apply_pixels(&self, b2t: &Pixels) -> Result<Pixels> {
        self.check_size((b2t.width, b2t.height))?;
        let samples = match &b2t.samples {
            Samples::U8(v) => Samples::U8(self.warp(v, b2t.width, b2t.height, 255.0)),
            Samples::U16(v) => Samples::U16(self.warp(v, b2t.width, b2t.height, 65535.0)),
        };
        Ok(Pixels {
            width: b2t.width,
            height: b2t.height,
            samples,
        })
    }

    /// Warps interleaved RGB samples of full scale `max` (255 or 65535).
    fn warp<T: Sample>(&self, src: &[T], w: usize, h: usize, max: f64) -> Vec<T> {
        let m = self.homography;
        let (flip_x, flip_y) = match self.orientation {
            Orientation::None => (false, false),
            Orientation::FlipVertical => (false, true),
            Orientation::FlipHorizontal => (true, false),
            Orientation::Rotate180 => (true, true),
        };
        // Per channel: value = gain·(sample/max) + offset, back to the sample scale.
        let gain = self.gain;
        let offset = self.offset.map(|o| o * max);
        let mut out = vec![T::default(); src.len()];
        let (wi, hi) = (w as i64 - 1, h as i64 - 1);
        out.par_chunks_mut(3 * w)
            .enumerate()
            .for_each(|(row, line)| {
                // The lens-distortion field along this row, if any.
                let field = self.distortion.as_ref().map(|d| d.row(row, (w, h)));
                for col in 0..w {
                    let (x, y) = match &field {
                        Some((dx, dy)) => (col as f64 + dx[col], row as f64 + dy[col]),
                        None => (col as f64, row as f64),
                    };
                    let d = m[2][0] * x + m[2][1] * y + m[2][2];
                    // Oriented-b2t coordinates of the sample.
                    let u = (m[0][0] * x + m[0][1] * y + m[0][2]) / d;
                    let v = (m[1][0] * x + m[1][1] * y + m[1][2]) / d;
                    let (x0, y0) = (u.floor(), v.floor());
                    let (wx, wy) = (cubic_weights(u - x0), cubic_weights(v - y0));
                    // Taps clamped to the image (border padding), then mapped to raw
                    // coordinates (the orientation is its own inverse).
                    let tap = |base: f64, k: usize, max: i64, flip: bool| {
                        let i = (base as i64 + k as i64 - 1).clamp(0, max);
                        (if flip { max - i } else { i }) as usize
                    };
                    let xs: [usize; 4] = std::array::from_fn(|k| tap(x0, k, wi, flip_x));
                    let ys: [usize; 4] = std::array::from_fn(|k| tap(y0, k, hi, flip_y));
                    for c in 0..3 {
                        let mut s = 0.0;
                        for (j, &yy) in ys.iter().enumerate() {
                            let r = &src[yy * w * 3..];
                            let mut acc = 0.0;
                            for (k, &xx) in xs.iter().enumerate() {
                                acc += wx[k] * r[xx * 3 + c].to_f64();
                            }
                            s += wy[j] * acc;
                        }
                        line[col * 3 + c] = T::from_f64((gain[c] * s + offset[c]).clamp(0.0, max));
                    }
                }
            });
        out
    }
}

/// An 8- or 16-bit sample.
trait Sample: Copy + Default + Send + Sync {
    fn to_f64(self) -> f64;
    /// From a value already clamped to the sample's range (rounded).
    fn from_f64(v: f64) -> Self;
}

impl Sample for u8 {
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn from_f64(v: f64) -> Self {
        v.round() as u8
    }
}

impl Sample for u16 {
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn from_f64(v: f64) -> Self {
        v.round() as u16
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn matches_the_tensor_warp_within_one_level() {
        let (w, h) = (37usize, 29usize);
        let rgb: Vec<u8> = (0..w * h * 3)
            .map(|i| ((i * 37 + (i / (3 * w)) * 11) % 251) as u8)
            .collect();
        let img = Pixels::from_rgb8(w, h, rgb.clone()).unwrap();
        let mut field = super::super::Distortion::zero(3, 2);
        field.dx = vec![vec![1.2, -0.4, 0.3], vec![0.0, 0.7, -1.1]];
        field.dy = vec![vec![-0.6, 0.2, 0.9], vec![0.5, -0.3, 0.0]];
        let cases = Orientation::ALL
            .into_iter()
            .map(|o| (o, None))
            .chain([(Orientation::FlipHorizontal, Some(field))]);
        for (orientation, distortion) in cases {
            let mut rig = Rig::identity((w, h));
            rig.orientation = orientation;
            rig.distortion = distortion;
            rig.homography = [[1.02, 0.03, -1.2], [-0.02, 0.98, 1.7], [1e-4, -2e-4, 1.0]];
            rig.gain = [0.9, 1.1, 1.05];
            rig.offset = [0.02, -0.03, 0.01];
            let fast = rig.apply_pixels(&img).unwrap();
            let Samples::U8(fast) = fast.samples else {
                panic!("8-bit in, 8-bit out")
            };
            let t = img.to_tensor();
            let slow = (rig.apply(&t) * 255.0)
                .round()
                .to_kind(Kind::Uint8)
                .permute([1, 2, 0])
                .contiguous()
                .view([-1]);
            let slow = Vec::<u8>::try_from(slow).unwrap();
            let worst = fast
                .iter()
                .zip(&slow)
                .map(|(&a, &b)| (i16::from(a) - i16::from(b)).abs())
                .max()
                .unwrap();
            assert!(worst <= 1, "{orientation:?}: {worst} levels apart");
            // The warp did something: not the input.
            assert_ne!(fast, rgb, "{orientation:?}");
        }
        let small = Pixels::from_rgb8(8, 8, vec![0; 192]).unwrap();
        let err = Rig::identity((w, h)).apply_pixels(&small).unwrap_err();
        assert!(err.to_string().contains("37x29"), "{err}");
    }

    #[test]
    fn sixteen_bit_images_stay_sixteen_bit() {
        let img = Pixels {
            width: 8,
            height: 8,
            samples: Samples::U16((0..192).map(|i| (i * 300) as u16).collect()),
        };
        let mut rig = Rig::identity((8, 8));
        rig.gain = [2.0; 3];
        let out = rig.apply_pixels(&img).unwrap();
        let Samples::U16(v) = out.samples else {
            panic!("16-bit in, 16-bit out")
        };
        assert_eq!(v[1], 600);
        assert_eq!(v[191], 65535, "clamped to full scale");
    }
}
