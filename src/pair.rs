//! A synchronized dual RS pair, the size rules every corrector shares, and the one place that
//! knows drsc's channel conventions: the API is RGB; the network (like the original code, which
//! reads images with OpenCV) and the dataset tensors work in BGR.

use crate::imageio::{Pixels, RgbImage};
use crate::{Error, Result};
use tch::Tensor;

/// Largest accepted `|sync_offset|`, in readouts ([`RsPair::sync_offset`]).
pub const MAX_SYNC_OFFSET: f64 = 0.5;

/// [`Error::InvalidArgument`] naming a sync offset that is not finite or exceeds
/// [`MAX_SYNC_OFFSET`].
pub fn check_sync_offset(d: f64) -> Result<()> {
    if d.is_finite() && d.abs() <= MAX_SYNC_OFFSET {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!(
            "sync offset {d} must lie in [-{MAX_SYNC_OFFSET}, {MAX_SYNC_OFFSET}] readouts (the \
             b2t readout's start after t2b's, as a fraction of the readout)"
        )))
    }
}

/// Smallest accepted image side (the network downsamples by 32; below this there is no image
/// content to speak of and the row-time maps degenerate).
pub const MIN_SIDE: usize = 8;

/// A synchronized dual pair: the two RS images as `[3, H, W]` RGB f32 tensors in [0, 1].
#[derive(Debug)]
pub struct RsPair {
    pub t2b: Tensor,
    pub b2t: Tensor,
    /// The rig's sub-frame trigger offset, in readouts: b2t starts reading this long after
    /// t2b (negative: before; 0 for a rig whose cameras are triggered together). From the
    /// rig calibration ([`crate::rig::Rig::sync_offset`]) or `--sync-offset`;
    /// [`crate::geometric::GeometricParams::sync_offset`] says what it changes.
    pub sync_offset: f64,
}

impl RsPair {
    /// Checks sizes and builds the pair from decoded images.
    pub fn from_images(t2b: &RgbImage, b2t: &RgbImage) -> Result<Self> {
        check_same_size((t2b.width, t2b.height), (b2t.width, b2t.height))?;
        check_size(t2b.height, t2b.width)?;
        Ok(Self {
            t2b: t2b.to_tensor(),
            b2t: b2t.to_tensor(),
            sync_offset: 0.0,
        })
    }

    /// Checks sizes and builds the pair from compact 8/16-bit images (the engine's job format).
    pub fn from_pixels(t2b: &Pixels, b2t: &Pixels) -> Result<Self> {
        check_same_size((t2b.width, t2b.height), (b2t.width, b2t.height))?;
        check_size(t2b.height, t2b.width)?;
        Ok(Self {
            t2b: t2b.to_tensor(),
            b2t: b2t.to_tensor(),
            sync_offset: 0.0,
        })
    }

    /// From a dataset tensor `x` `[2, 3, H, W]` = `[t2b, b2t]` in **BGR** (the readers' layout).
    pub fn from_bgr(x: &Tensor) -> Result<Self> {
        let s = x.size();
        if s.len() != 4 || s[0] != 2 || s[1] != 3 {
            return Err(Error::InvalidImage(format!(
                "expected a [2, 3, H, W] pair tensor, got {s:?}"
            )));
        }
        check_size(s[2] as usize, s[3] as usize)?;
        let rgb = bgr_to_rgb(&x.to_kind(tch::Kind::Float), 1);
        Ok(Self {
            t2b: rgb.get(0),
            b2t: rgb.get(1),
            sync_offset: 0.0,
        })
    }

    /// The pair with b2t's readout starting `sync_offset` readouts after t2b's
    /// ([`Self::sync_offset`]).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for an offset that is not finite or outside
    /// [`MAX_SYNC_OFFSET`] (half a readout: beyond it the views share too few instants).
    pub fn with_sync_offset(mut self, sync_offset: f64) -> Result<Self> {
        check_sync_offset(sync_offset)?;
        self.sync_offset = sync_offset;
        Ok(self)
    }

    /// `(H, W)`.
    pub fn size(&self) -> (usize, usize) {
        let s = self.t2b.size();
        (s[1] as usize, s[2] as usize)
    }
}

/// The two images of a pair must have the same `(W, H)`.
pub fn check_same_size(t2b: (usize, usize), b2t: (usize, usize)) -> Result<()> {
    if t2b != b2t {
        return Err(Error::InvalidImage(format!(
            "t2b is {}x{} but b2t is {}x{}: the two images of a pair must have the same size",
            t2b.0, t2b.1, b2t.0, b2t.1
        )));
    }
    Ok(())
}

/// Rejects images too small for the correctors.
pub fn check_size(h: usize, w: usize) -> Result<()> {
    if h < MIN_SIDE || w < MIN_SIDE {
        return Err(Error::InvalidImage(format!(
            "image is {w}x{h}; drsc needs at least {MIN_SIDE}x{MIN_SIDE} pixels"
        )));
    }
    Ok(())
}

/// RGB → BGR along dimension `channel_dim` (which must have size 3).
pub fn rgb_to_bgr(x: &Tensor, channel_dim: i64) -> Tensor {
    x.flip([channel_dim])
}

/// BGR → RGB along dimension `channel_dim` (the same swap).
pub fn bgr_to_rgb(x: &Tensor, channel_dim: i64) -> Tensor {
    x.flip([channel_dim])
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn sizes_and_channel_order() {
        assert!(check_size(7, 64).is_err());
        assert!(check_size(8, 8).is_ok());
        let e = check_same_size((4, 5), (5, 4)).unwrap_err().to_string();
        assert!(e.contains("t2b is 4x5 but b2t is 5x4"), "{e}");
        let x = Tensor::arange(2 * 3 * 8 * 8, (Kind::Float, Device::Cpu)).view([2, 3, 8, 8]);
        let p = RsPair::from_bgr(&x).unwrap();
        // Channel 0 of the RGB image is channel 2 (R) of the BGR one.
        assert!(p.t2b.get(0).equal(&x.get(0).get(2)));
        assert!(p.b2t.get(2).equal(&x.get(1).get(0)));
        assert!(rgb_to_bgr(&bgr_to_rgb(&x, 1), 1).equal(&x));
        assert!(RsPair::from_bgr(&x.narrow(1, 0, 2)).is_err());
    }
}
