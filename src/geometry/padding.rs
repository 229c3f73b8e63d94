//! Padding to the network's size grid and cropping back (SELFDRSC.md §2.5).
//!
//! Pads only at the right and bottom. Implemented as an index gather, which equals torch's
//! `replicate`/`circular` pads where those are defined and extends circular padding to pads
//! larger than the image (tiling), where the official code crashes (§8.8 of the fixtures README).

use tch::{Device, Tensor};

/// Every network input side must be a multiple of this.
pub const SIZE_MULTIPLE: i64 = 32;

/// How the padded rows/columns are filled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PadMode {
    /// Copies of the first rows/columns (`F.pad(..., mode='circular')`): the final (stage-2)
    /// model's test path; drsc's default.
    Circular,
    /// Copies of the last row/column: the stage-1 test path.
    Replicate,
}

/// `((n−1)/m + 1)·m`: the smallest multiple of `m` that is ≥ n.
pub fn padded_size(n: i64, m: i64) -> i64 {
    ((n - 1) / m + 1) * m
}

fn gather_index(n: i64, to: i64, mode: PadMode, device: Device) -> Tensor {
    let idx: Vec<i64> = (0..to)
        .map(|i| match mode {
            PadMode::Circular => i % n,
            PadMode::Replicate => i.min(n - 1),
        })
        .collect();
    Tensor::from_slice(&idx).to_device(device)
}

/// Pads the last two dims of `x` (`[..., H, W]`) to `[..., ph, pw]`.
pub fn pad_hw(x: &Tensor, ph: i64, pw: i64, mode: PadMode) -> Tensor {
    let dims = x.dim();
    let (h, w) = (x.size()[dims - 2], x.size()[dims - 1]);
    let mut y = x.shallow_clone();
    if ph != h {
        y = y.index_select(dims as i64 - 2, &gather_index(h, ph, mode, x.device()));
    }
    if pw != w {
        y = y.index_select(dims as i64 - 1, &gather_index(w, pw, mode, x.device()));
    }
    y
}

/// Crops the last two dims of `x` to the top-left `h × w`.
pub fn crop_hw(x: &Tensor, h: i64, w: i64) -> Tensor {
    let dims = x.dim() as i64;
    x.narrow(dims - 2, 0, h).narrow(dims - 1, 0, w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn padded_size_rounds_up() {
        assert_eq!(padded_size(50, 32), 64);
        assert_eq!(padded_size(64, 32), 64);
        assert_eq!(padded_size(540, 32), 544);
        assert_eq!(padded_size(1, 32), 32);
    }

    #[test]
    fn circular_and_replicate_agree_with_torch_pad() {
        let x = Tensor::arange(2 * 5 * 7, (Kind::Float, Device::Cpu)).view([1, 2, 5, 7]);
        for (mode, name) in [
            (PadMode::Circular, "circular"),
            (PadMode::Replicate, "replicate"),
        ] {
            let ours = pad_hw(&x, 8, 9, mode);
            let theirs = x.pad([0, 2, 0, 3], name, None);
            assert_eq!(ours.size(), vec![1, 2, 8, 9]);
            assert!(ours.equal(&theirs), "{name}");
            assert!(crop_hw(&ours, 5, 7).equal(&x));
        }
    }

    #[test]
    fn circular_tiles_beyond_one_wrap() {
        let x = Tensor::from_slice(&[1f32, 2., 3.]).view([1, 1, 1, 3]);
        let y = pad_hw(&x, 1, 8, PadMode::Circular);
        let v: Vec<f32> = Vec::try_from(y.flatten(0, -1)).unwrap();
        assert_eq!(v, vec![1., 2., 3., 1., 2., 3., 1., 2.]);
    }
}
