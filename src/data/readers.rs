//! Dataset readers, at any frame size (the original hard-codes 540×960 and 640×640):
//!
//! * the RS-GOPRO layout (SELFDRSC.md §1.1): `<seq>/RS/%08d_rs_t2b.png`, `%08d_rs_b2t.png` and
//!   `<seq>/GS/%08d_gs_%03d.png` (9 GT frames at times k/8), with `train/`, `valid/`, `test/`
//!   splits above the sequences;
//! * real rig captures (§1.2): `<seq>/{i}_t2b.png`, `{i}_b2t.png`, no GT.
//!
//! Sequences are sorted by name; names ending in `avi` are skipped (as the original).

use crate::imageio;
use crate::{Error, Result};
use std::path::{Path, PathBuf};
use tch::Tensor;

/// Number of GT frames per RS pair in RS-GOPRO (times k/8).
pub const GT_FRAMES: usize = 9;

/// One dual RS pair, with its GT frames when the layout has them.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Sequence folder name.
    pub seq: String,
    /// Index inside the sequence.
    pub index: usize,
    pub t2b: PathBuf,
    pub b2t: PathBuf,
    /// `GT_FRAMES` GS frames at times k/8, or empty.
    pub gs: Vec<PathBuf>,
}

/// A list of samples from one folder.
#[derive(Debug, Clone, Default)]
pub struct Dataset {
    pub root: PathBuf,
    pub samples: Vec<Sample>,
}

impl Dataset {
    /// Whether every sample has GT frames.
    pub fn has_gt(&self) -> bool {
        !self.samples.is_empty() && self.samples.iter().all(|s| !s.gs.is_empty())
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Samples of the first sequence only (the original's training-time validation).
    pub fn first_sequence(&self) -> Self {
        let first = self.samples.first().map(|s| s.seq.clone());
        Self {
            root: self.root.clone(),
            samples: self
                .samples
                .iter()
                .filter(|s| Some(&s.seq) == first.as_ref())
                .cloned()
                .collect(),
        }
    }
}

fn list_dir(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut v: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).collect();
    v.sort();
    Ok(v)
}

fn name_of(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// One RS-GOPRO sequence folder (holding `RS/` and optionally `GS/`).
fn gopro_sequence(dir: &Path) -> Result<Vec<Sample>> {
    let seq = name_of(dir);
    let rs = dir.join("RS");
    let mut idx: Vec<usize> = list_dir(&rs)?
        .iter()
        .filter_map(|p| {
            name_of(p)
                .strip_suffix("_rs_t2b.png")
                .and_then(|i| i.parse().ok())
        })
        .collect();
    idx.sort_unstable();
    let gs_dir = dir.join("GS");
    let mut out = Vec::with_capacity(idx.len());
    for i in idx {
        let t2b = rs.join(format!("{i:08}_rs_t2b.png"));
        let b2t = rs.join(format!("{i:08}_rs_b2t.png"));
        if !b2t.exists() {
            return Err(Error::InvalidArgument(format!(
                "{} has no matching {}",
                t2b.display(),
                b2t.display()
            )));
        }
        let gs: Vec<PathBuf> = (0..GT_FRAMES)
            .map(|k| gs_dir.join(format!("{i:08}_gs_{k:03}.png")))
            .collect();
        let gs = if gs.iter().all(|p| p.exists()) {
            gs
        } else {
            vec![]
        };
        out.push(Sample {
            seq: seq.clone(),
            index: i,
            t2b,
            b2t,
            gs,
        });
    }
    Ok(out)
}

/// One folder of real pairs `{i}_t2b.png` / `{i}_b2t.png` (or any other input format's
/// extension, [`imageio::INPUT_EXTENSIONS`], the same for both).
fn real_sequence(dir: &Path) -> Result<Vec<Sample>> {
    let seq = name_of(dir);
    let mut found: Vec<(usize, PathBuf, PathBuf)> = Vec::new();
    for p in list_dir(dir)? {
        let n = name_of(&p);
        for ext in imageio::INPUT_EXTENSIONS {
            if let Some(i) = n.strip_suffix(&format!("_t2b.{ext}")) {
                if let Ok(i) = i.parse::<usize>() {
                    let b = dir.join(format!("{i}_b2t.{ext}"));
                    if !b.exists() {
                        return Err(Error::InvalidArgument(format!(
                            "{} has no matching {}",
                            p.display(),
                            b.display()
                        )));
                    }
                    found.push((i, p.clone(), b));
                }
            }
        }
    }
    found.sort_by_key(|f| f.0);
    Ok(found
        .into_iter()
        .map(|(index, t2b, b2t)| Sample {
            seq: seq.clone(),
            index,
            t2b,
            b2t,
            gs: vec![],
        })
        .collect())
}

fn is_real_folder(dir: &Path) -> bool {
    list_dir(dir).is_ok_and(|v| {
        v.iter().any(|p| {
            let n = name_of(p);
            imageio::INPUT_EXTENSIONS
                .iter()
                .any(|ext| n.ends_with(&format!("_t2b.{ext}")))
        })
    })
}

/// Reads every sequence under `root`, whatever the layout: `root` may be one sequence (RS-GOPRO
/// or real) or a folder of sequences. For a dataset with splits, pass `root/train` etc. (see
/// [`open_split`]).
pub fn open(root: &Path) -> Result<Dataset> {
    if !root.is_dir() {
        return Err(Error::io(
            root,
            std::io::Error::new(std::io::ErrorKind::NotFound, "not a folder"),
        ));
    }
    let mut samples = Vec::new();
    if root.join("RS").is_dir() {
        samples = gopro_sequence(root)?;
    } else if is_real_folder(root) {
        samples = real_sequence(root)?;
    } else {
        for d in list_dir(root)?.into_iter().filter(|p| p.is_dir()) {
            if name_of(&d).ends_with("avi") {
                continue;
            }
            if d.join("RS").is_dir() {
                samples.extend(gopro_sequence(&d)?);
            } else if is_real_folder(&d) {
                samples.extend(real_sequence(&d)?);
            }
        }
    }
    if samples.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no RS pairs found (expected <seq>/RS/%08d_rs_t2b.png or <seq>/N_t2b.png)",
            root.display()
        )));
    }
    Ok(Dataset {
        root: root.to_path_buf(),
        samples,
    })
}

/// `root/split` when it exists (RS-GOPRO splits), else `None`.
pub fn open_split(root: &Path, split: &str) -> Option<Result<Dataset>> {
    let d = root.join(split);
    d.is_dir().then(|| open(&d))
}

/// Reads an image as a `[3, H, W]` **BGR** f32 tensor in [0, 1] (the network's channel order).
pub fn read_bgr(path: &Path) -> Result<Tensor> {
    let img = imageio::read(path)?;
    Ok(img.to_tensor().flip([0]))
}

/// GT frames `idx` of a sample (grid indices into its 9 GT times), `[idx.len(), 3, H, W]` BGR.
///
/// # Errors
/// A sample without GT frames (named), an unreadable frame, or frames whose size differs from
/// `(w, h)`.
pub fn load_gt_frames(s: &Sample, idx: &[usize], (w, h): (i64, i64)) -> Result<Tensor> {
    let frames = idx
        .iter()
        .map(|&k| {
            let p = s.gs.get(k).ok_or_else(|| {
                Error::InvalidArgument(format!(
                    "{}: no GT frame {k} (this stage needs data with GT, e.g. from drsc synth)",
                    s.t2b.display()
                ))
            })?;
            let f = read_bgr(p)?;
            if f.size()[1..] != [h, w] {
                return Err(Error::InvalidImage(format!(
                    "{}: {}x{} GT frame for a {w}x{h} RS pair",
                    p.display(),
                    f.size()[2],
                    f.size()[1]
                )));
            }
            Ok(f)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::stack(&frames, 0))
}

/// A loaded sample: `x` `[2, 3, H, W]` = `[t2b, b2t]` BGR, and the GT `[9, 3, H, W]` if any.
#[derive(Debug)]
pub struct Loaded {
    pub x: Tensor,
    pub gs: Option<Tensor>,
}

/// Loads a sample's images; checks that every image has the same size.
pub fn load(s: &Sample, with_gt: bool) -> Result<Loaded> {
    let t = read_bgr(&s.t2b)?;
    let b = read_bgr(&s.b2t)?;
    if t.size() != b.size() {
        return Err(Error::InvalidImage(format!(
            "{} and {} differ in size",
            s.t2b.display(),
            s.b2t.display()
        )));
    }
    let gs = if with_gt && !s.gs.is_empty() {
        let frames =
            s.gs.iter()
                .map(|p| read_bgr(p))
                .collect::<Result<Vec<_>>>()?;
        if frames.iter().any(|f| f.size() != t.size()) {
            return Err(Error::InvalidImage(format!(
                "GT frames of {} differ in size from the RS pair",
                s.t2b.display()
            )));
        }
        Some(Tensor::stack(&frames, 0))
    } else {
        None
    };
    Ok(Loaded {
        x: Tensor::stack(&[t, b], 0),
        gs,
    })
}
