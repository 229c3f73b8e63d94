//! The original's row-averaging synthesis from a high-fps GS video (SELFDRSC.md §1.3).

use crate::imageio::{self, RgbImage};
use crate::{Error, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};

/// Settings of the row-averaging synthesis (SELFDRSC.md §1.3; SelfDRSC's script defaults).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct VideoSynthConfig {
    pub src_fps: f64,
    pub dst_fps: f64,
    /// `S`: exposure of a row, in source frames.
    pub row_syn_frames: usize,
    /// `G`: readout delay between rows, in source frames.
    pub row_gap_frames: usize,
}

impl Default for VideoSynthConfig {
    fn default() -> Self {
        Self {
            src_fps: 15360.0,
            dst_fps: 24.0,
            row_syn_frames: 10,
            row_gap_frames: 1,
        }
    }
}

/// The original's synthesis from a high-fps GS sequence (sorted frames in `frames`): each pair
/// consumes `⌊src_fps/dst_fps⌋` frames of which the first `Nv = (H−1)·G + S` are used; t2b row r
/// averages rows r of frames `r·G … r·G+S−1`, b2t row r those of frames `(H−1−r)·G …`; GT j
/// averages frames `s_j … s_j+S−1`, `s_j = ⌊j·(H−1)·G/8⌋`. Frames are streamed (one in memory).
/// Writes `seq_dir/RS` and `seq_dir/GS`; returns the number of pairs.
pub fn synth_from_video(
    frames: &[PathBuf],
    seq_dir: &Path,
    cfg: &VideoSynthConfig,
) -> Result<usize> {
    let per_pair = (cfg.src_fps / cfg.dst_fps).floor() as usize;
    let (s_len, g) = (cfg.row_syn_frames.max(1), cfg.row_gap_frames);
    let first = frames
        .first()
        .ok_or_else(|| Error::InvalidArgument("no frames".into()))?;
    let h = imageio::read(first)?.height;
    let nv = (h - 1) * g + s_len;
    if per_pair < nv {
        return Err(Error::InvalidArgument(format!(
            "each pair needs (H−1)·G + S = {nv} frames but src_fps/dst_fps gives {per_pair}"
        )));
    }
    let pairs = frames.len() / per_pair;
    for sub in ["RS", "GS"] {
        std::fs::create_dir_all(seq_dir.join(sub)).map_err(|e| Error::io(seq_dir.join(sub), e))?;
    }
    let starts: Vec<usize> = (0..9).map(|j| j * (h - 1) * g / 8).collect();
    for p in 0..pairs {
        let mut t2b: Option<Tensor> = None;
        let mut b2t: Option<Tensor> = None;
        let mut gts: Vec<Option<Tensor>> = (0..9).map(|_| None).collect();
        for f in 0..nv {
            let img = imageio::read(&frames[p * per_pair + f])?
                .to_tensor()
                .to_kind(Kind::Double);
            if img.size()[1] as usize != h {
                return Err(Error::InvalidImage("frames differ in size".into()));
            }
            let t = t2b.get_or_insert_with(|| img.zeros_like());
            let b = b2t.get_or_insert_with(|| img.zeros_like());
            // Rows r with r·G ≤ f < r·G + S (t2b) and ρ = H−1−r likewise (b2t).
            for r in 0..h {
                let rho_t = r;
                let rho_b = h - 1 - r;
                for (acc, rho) in [(&mut *t, rho_t), (&mut *b, rho_b)] {
                    if rho * g <= f && f < rho * g + s_len {
                        let mut row = acc.narrow(1, r as i64, 1);
                        let _ = row.g_add_(&img.narrow(1, r as i64, 1));
                    }
                }
            }
            for (j, &sj) in starts.iter().enumerate() {
                if sj <= f && f < sj + s_len {
                    let acc = gts[j].get_or_insert_with(|| img.zeros_like());
                    let _ = acc.g_add_(&img);
                }
            }
        }
        let k = s_len as f64;
        let save = |t: &Option<Tensor>, path: PathBuf| -> Result<()> {
            match t {
                Some(t) => imageio::write_png(
                    &RgbImage::from_tensor(&(t / k).to_kind(Kind::Float))?,
                    &path,
                ),
                None => Err(Error::InvalidArgument("no frames averaged".into())),
            }
        };
        save(&t2b, seq_dir.join(format!("RS/{p:08}_rs_t2b.png")))?;
        save(&b2t, seq_dir.join(format!("RS/{p:08}_rs_b2t.png")))?;
        for (j, gt) in gts.iter().enumerate() {
            save(gt, seq_dir.join(format!("GS/{p:08}_gs_{j:03}.png")))?;
        }
    }
    Ok(pairs)
}
