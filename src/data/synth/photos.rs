//! Source photos: listing a folder, loading and downscaling, writing BGR frames.

use crate::imageio::{self, RgbImage};
use crate::{Error, Result};
use std::path::{Path, PathBuf};
use tch::Tensor;

/// Loads a photo as `[3, h, w]` BGR, downscaled (antialiased) so that its shorter side is about
/// `target` pixels when larger.
pub(crate) fn load_photo(path: &Path, target: u32) -> Result<Tensor> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = image::load_from_memory(&bytes).map_err(|e| Error::Decode {
        what: path.display().to_string(),
        reason: e.to_string(),
    })?;
    let short = img.width().min(img.height());
    let img = if short > target {
        let f = target as f64 / short as f64;
        img.resize(
            ((img.width() as f64 * f).round() as u32).max(1),
            ((img.height() as f64 * f).round() as u32).max(1),
            image::imageops::FilterType::Triangle,
        )
    } else {
        img
    };
    let rgb = img.to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    Ok(RgbImage::from_rgb8(w, h, rgb.as_raw())?
        .to_tensor()
        .flip([0]))
}

/// The image files (PNG, JPEG, WebP) of a folder, recursively, sorted.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))?;
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                imageio::INPUT_EXTENSIONS.contains(&x.to_ascii_lowercase().as_str())
            }) {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

pub(crate) fn write_bgr(t: &Tensor, path: &Path) -> Result<()> {
    imageio::write_png(&RgbImage::from_tensor(&t.flip([0]))?, path)
}
