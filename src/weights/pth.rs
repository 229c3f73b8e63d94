//! Reading original PyTorch checkpoints (`torch.save(state_dict)` zip archives, `.pth`).

use crate::{Error, Result};
use std::path::Path;
use tch::Tensor;

/// Reads the tensors of a PyTorch checkpoint through libtorch's unpickler, strips a DataParallel
/// `module.` prefix, and returns them sorted by name.
pub fn read_pth(path: &Path) -> Result<Vec<(String, Tensor)>> {
    if !path.exists() {
        return Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    let tensors = Tensor::loadz_multi(path).map_err(|e| Error::Weights {
        path: path.display().to_string(),
        problems: format!("cannot read as a PyTorch checkpoint ({e})"),
    })?;
    let mut out: Vec<(String, Tensor)> = tensors
        .into_iter()
        .map(|(n, t)| (strip_prefixes(&n).to_string(), t))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Drops the wrappers original checkpoints may carry: a `params.`/`state_dict.` key and a
/// DataParallel/DDP `module.` prefix.
pub fn strip_prefixes(name: &str) -> &str {
    let mut n = name;
    for p in ["params.", "state_dict.", "params_ema.", "module."] {
        if let Some(rest) = n.strip_prefix(p) {
            n = rest;
        }
    }
    n
}
