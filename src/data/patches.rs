//! Training patches (SELFDRSC.md §1.4, §2.4): the grid index `m ~ U{1..7}`, one random `P×P` crop
//! applied to both RS images and to every map, and the maps themselves, computed on the **full
//! frame** and then cropped (never rebuilt for the patch size).

use crate::geometry::{
    distortion_b2t, distortion_t2b, ref_rows, row_map_tensor, time_map_b2t, time_map_t2b,
};
use crate::{Error, Result};
use rand::Rng;
use tch::{Device, Kind, Tensor};

/// Points of the training reference-row grid (`ext_frames`).
pub const GRID: usize = 9;

/// One training patch.
#[derive(Debug)]
pub struct Patch {
    /// `[2, 3, P, P]` = `[t2b, b2t]`, BGR.
    pub x: Tensor,
    /// `[6, P, P]` network encoding `[Dt(ref0), Dt(ref_m), Dt(ref8), Db(ref0), Db(ref_m), Db(ref8)]`.
    pub enc: Tensor,
    /// `[4, 3, 1, P, P]` = `[TM_t2b(ref_m), TM_t2b(ref8), TM_b2t(ref_m), TM_b2t(ref8)]`.
    pub prior: Tensor,
    /// The grid index of the middle frame (1..=7).
    pub m: usize,
    /// Crop origin in the full frame.
    pub top: usize,
    pub left: usize,
}

impl Patch {
    /// The grid indices of the network's three output slots: 0, `m`, `GRID − 1` (the GT frames
    /// and geometric times its outputs are compared with).
    pub fn slots(&self) -> [usize; 3] {
        [0, self.m, GRID - 1]
    }
}

/// `[6, h, w]`: the encoding for grid index `m`, rows `top..top+h` of a frame of height `h_full`.
pub fn encoding_crop(
    h_full: usize,
    m: usize,
    top: usize,
    h: usize,
    w: usize,
    dev: Device,
) -> Tensor {
    let refs = ref_rows(h_full, GRID);
    let sel = [refs[0], refs[m], refs[GRID - 1]];
    let mut maps = Vec::with_capacity(6);
    for r in sel {
        maps.push(row_map_tensor(
            &distortion_t2b(h_full, r)[top..top + h],
            w,
            dev,
        ));
    }
    for r in sel {
        maps.push(row_map_tensor(
            &distortion_b2t(h_full, r)[top..top + h],
            w,
            dev,
        ));
    }
    Tensor::stack(&maps, 0).to_kind(Kind::Float)
}

/// `[4, 3, 1, h, w]`: the BDWarping planes (forward, backward, mask) for grid index `m` and for
/// ref row H−1, rows `top..top+h` of a frame of height `h_full`.
pub fn prior_crop(h_full: usize, m: usize, top: usize, h: usize, w: usize, dev: Device) -> Tensor {
    let refs = ref_rows(h_full, GRID);
    let maps = [
        time_map_t2b(h_full, refs[m]),
        time_map_t2b(h_full, refs[GRID - 1]),
        time_map_b2t(h_full, refs[m]),
        time_map_b2t(h_full, refs[GRID - 1]),
    ];
    let planes: Vec<Tensor> = maps
        .iter()
        .map(|tm| {
            let p: Vec<Tensor> = [&tm.forward, &tm.backward, &tm.mask]
                .iter()
                .map(|rows| row_map_tensor(&rows[top..top + h], w, dev).unsqueeze(0))
                .collect();
            Tensor::stack(&p, 0)
        })
        .collect();
    Tensor::stack(&planes, 0).to_kind(Kind::Float)
}

/// Draws a patch of side `p` from a full-frame pair `x` `[2, 3, H, W]`: `m`, then `top`, then
/// `left` (the original's order of random draws).
pub fn random_patch(x: &Tensor, p: usize, rng: &mut impl Rng) -> Result<Patch> {
    let s = x.size();
    let (h, w) = (s[2] as usize, s[3] as usize);
    if h < p || w < p {
        return Err(Error::InvalidImage(format!(
            "a {w}x{h} frame is smaller than the {p}x{p} training patch; lower `patch` in the config"
        )));
    }
    let m = rng.gen_range(1..GRID - 1);
    let top = rng.gen_range(0..=h - p);
    let left = rng.gen_range(0..=w - p);
    Ok(patch_at(x, p, m, top, left))
}

/// The patch of side `p` at `(top, left)` for grid index `m`.
pub fn patch_at(x: &Tensor, p: usize, m: usize, top: usize, left: usize) -> Patch {
    let h = x.size()[2] as usize;
    let dev = x.device();
    let crop = x
        .narrow(2, top as i64, p as i64)
        .narrow(3, left as i64, p as i64)
        .contiguous();
    Patch {
        x: crop,
        enc: encoding_crop(h, m, top, p, p, dev),
        prior: prior_crop(h, m, top, p, p, dev),
        m,
        top,
        left,
    }
}
