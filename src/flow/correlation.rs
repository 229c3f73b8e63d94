//! The PWC-Net cost volume as plain tensor ops (CPU and CUDA; SELFDRSC.md §5.2, fixtures
//! README §8.1). The official layer is a CuPy kernel; this is its CPU replacement, with the same
//! autograd gradient.

use tch::{Kind, Tensor};

/// Maximum displacement of the cost volume (9×9 = 81 offsets).
pub const MAX_DISPLACEMENT: i64 = 4;

/// `corr(f1, f2)[k = (dy+4)·9 + (dx+4)](y, x) = (1/C)·Σ_c f1[c, y, x]·f2[c, y+dy, x+dx]`, with
/// `f2` zero-padded by 4 (dy is the slow index).
///
/// * `f1`, `f2`: `[N, C, H, W]` → `[N, 81, H, W]` (before the LeakyReLU)
pub fn correlation(f1: &Tensor, f2: &Tensor) -> Tensor {
    let s = f1.size();
    let (c, h, w) = (s[1], s[2], s[3]);
    let d = MAX_DISPLACEMENT;
    let p = f2.constant_pad_nd([d, d, d, d]);
    let mut planes = Vec::with_capacity(((2 * d + 1) * (2 * d + 1)) as usize);
    for dy in 0..=2 * d {
        let rows = p.narrow(2, dy, h);
        for dx in 0..=2 * d {
            let win = rows.narrow(3, dx, w);
            planes.push((f1 * win).sum_dim_intlist(1, true, Kind::Float));
        }
    }
    Tensor::cat(&planes, 1) / (c as f64)
}
