//! Middlebury `.flo` files (the exact GS→GS flows).

use crate::{Error, Result};
use std::path::Path;
use tch::{Kind, Tensor};

/// Writes a Middlebury `.flo` file from a `[2, H, W]` flow.
pub fn write_flo(flow: &Tensor, path: &Path) -> Result<()> {
    let s = flow.size();
    let (h, w) = (s[1] as usize, s[2] as usize);
    let hwc: Vec<f32> = Vec::try_from(
        flow.to_kind(Kind::Float)
            .permute([1, 2, 0])
            .contiguous()
            .view([-1]),
    )?;
    let mut bytes = Vec::with_capacity(12 + hwc.len() * 4);
    bytes.extend_from_slice(&202021.25f32.to_le_bytes());
    bytes.extend_from_slice(&(w as i32).to_le_bytes());
    bytes.extend_from_slice(&(h as i32).to_le_bytes());
    for v in hwc {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// Reads a Middlebury `.flo` file as `[2, H, W]`.
pub fn read_flo(path: &Path) -> Result<Tensor> {
    let b = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = || Error::InvalidArgument(format!("{}: not a .flo file", path.display()));
    if b.len() < 12 || f32::from_le_bytes([b[0], b[1], b[2], b[3]]) != 202021.25 {
        return Err(bad());
    }
    let w = i32::from_le_bytes([b[4], b[5], b[6], b[7]]);
    let h = i32::from_le_bytes([b[8], b[9], b[10], b[11]]);
    if w <= 0 || h <= 0 || b.len() != 12 + (w as usize) * (h as usize) * 8 {
        return Err(bad());
    }
    let v: Vec<f32> = b[12..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(Tensor::from_slice(&v)
        .view([h as i64, w as i64, 2])
        .permute([2, 0, 1])
        .contiguous())
}
