//! A model's recorded evaluation (`drsc eval --record`), kept in its safetensors metadata under
//! [`META_EVAL`]: which corrector `--method auto` should prefer for the embedded default model.

use super::model::EMBEDDED_DEFAULT;
use crate::{Error, Result};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Metadata key of the recorded evaluation (JSON of [`RecordedEval`]).
pub const META_EVAL: &str = "drsc.eval";

/// Mean scores of one `drsc eval` run, by method (`model`, `geometric`, `t2b`, `b2t`, `mean`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedEval {
    /// The evaluated data (as given to `drsc eval --data`).
    pub data: String,
    pub pairs: usize,
    pub border: i64,
    pub psnr: BTreeMap<String, f64>,
    pub ssim: BTreeMap<String, f64>,
}

impl RecordedEval {
    /// Whether the model scored at least as well as the geometric corrector (true when either
    /// score is missing: nothing speaks against the model).
    pub fn prefers_network(&self) -> bool {
        match (self.psnr.get("model"), self.psnr.get("geometric")) {
            (Some(m), Some(g)) => m >= g,
            _ => true,
        }
    }

    /// Reads the record from safetensors bytes (`None`: not recorded).
    pub fn from_safetensors(bytes: &[u8]) -> Result<Option<Self>> {
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::InvalidArgument(format!("not a safetensors file ({e})")))?;
        let Some(text) = meta.metadata().as_ref().and_then(|m| m.get(META_EVAL)) else {
            return Ok(None);
        };
        serde_json::from_str(text)
            .map(Some)
            .map_err(|e| Error::InvalidArgument(format!("bad {META_EVAL} metadata: {e}")))
    }

    /// The embedded default model's record.
    pub fn embedded() -> Option<Self> {
        EMBEDDED_DEFAULT.and_then(|b| Self::from_safetensors(b).ok().flatten())
    }
}
