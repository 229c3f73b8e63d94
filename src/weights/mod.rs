//! Weights files: safetensors with the official parameter names, and self-describing metadata.
//!
//! A drsc checkpoint stores the network config in the safetensors metadata (`drsc.config`, JSON
//! of [`NetConfig`], and `drsc.preset`), so loading needs a preset only for original checkpoints
//! converted from `.pth`, which carry none. Loading checks every tensor and reports all missing,
//! unexpected and mis-shaped names at once.

pub mod pth;

use crate::net::{NetConfig, Preset};
use crate::{Error, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use tch::{nn, Kind, Tensor};

/// Metadata key holding the JSON [`NetConfig`].
pub const META_CONFIG: &str = "drsc.config";
/// Metadata key holding the preset name, when the config is a preset.
pub const META_PRESET: &str = "drsc.preset";
/// Metadata key identifying the file format.
pub const META_FORMAT: &str = "drsc.format";
/// Value of [`META_FORMAT`].
pub const FORMAT: &str = "drsc-weights-v1";

/// A weights file read into memory (tensors on the CPU, in their stored dtype).
#[derive(Debug)]
pub struct WeightsFile {
    /// Where it came from (for messages).
    pub label: String,
    pub tensors: Vec<(String, Tensor)>,
    pub metadata: HashMap<String, String>,
}

fn kind_of(dtype: Dtype) -> Option<Kind> {
    Some(match dtype {
        Dtype::F32 => Kind::Float,
        Dtype::F16 => Kind::Half,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::F64 => Kind::Double,
        Dtype::I64 => Kind::Int64,
        Dtype::I32 => Kind::Int,
        Dtype::U8 => Kind::Uint8,
        _ => return None,
    })
}

impl WeightsFile {
    /// Parses safetensors bytes.
    pub fn from_bytes(bytes: &[u8], label: &str) -> Result<Self> {
        let bad = |reason: String| Error::Weights {
            path: label.to_string(),
            problems: reason,
        };
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
        let mut tensors = Vec::new();
        for (name, view) in st.tensors() {
            let kind = kind_of(view.dtype()).ok_or_else(|| {
                bad(format!(
                    "tensor {name}: unsupported dtype {:?}",
                    view.dtype()
                ))
            })?;
            let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
            let t = Tensor::f_from_data_size(view.data(), &shape, kind)?;
            tensors.push((name, t));
        }
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self {
            label: label.to_string(),
            tensors,
            metadata,
        })
    }

    /// Reads a `.safetensors` file.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// The network config recorded in the metadata, if any.
    pub fn config(&self) -> Result<Option<NetConfig>> {
        match self.metadata.get(META_CONFIG) {
            None => Ok(None),
            Some(s) => serde_json::from_str(s)
                .map(Some)
                .map_err(|e| Error::Weights {
                    path: self.label.clone(),
                    problems: format!("bad {META_CONFIG} metadata ({e})"),
                }),
        }
    }

    /// The config to build: the metadata's, or `preset` for files without one. A `preset` that
    /// contradicts the metadata is an error (it would otherwise be silently ignored).
    pub fn resolve_config(&self, preset: Option<Preset>) -> Result<NetConfig> {
        if self.metadata.get(META_PRESET).map(String::as_str) == Some("guided") {
            return Err(Error::Weights {
                path: self.label.clone(),
                problems: format!(
                    "this is a guided-corrector model, not SelfDRSC weights{}; run it with \
                     --method guided (or auto)",
                    preset.map_or(String::new(), |p| format!(" (--preset {p} was given)"))
                ),
            });
        }
        match (self.config()?, preset) {
            (Some(cfg), Some(p)) if cfg != p.config() => Err(Error::Weights {
                path: self.label.clone(),
                problems: format!(
                    "the file describes itself as {} but --preset {p} was given; drop --preset",
                    Preset::of(&cfg).map_or_else(|| format!("{cfg:?}"), |q| q.to_string())
                ),
            }),
            (Some(cfg), _) => Ok(cfg),
            (None, Some(p)) => Ok(p.config()),
            (None, None) => Ok(Preset::Official.config()),
        }
    }

    /// Copies the tensors into `vs` (converting dtype and device). Fails, listing every problem,
    /// unless the names and shapes match the store's variables exactly.
    pub fn apply(&self, vs: &nn::VarStore) -> Result<()> {
        let vars = vs.variables();
        let have: HashMap<&str, &Tensor> =
            self.tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
        let mut missing = Vec::new();
        let mut shape = Vec::new();
        for (name, var) in vars.iter() {
            match have.get(name.as_str()) {
                None => missing.push(name.clone()),
                Some(t) if t.size() != var.size() => shape.push(format!(
                    "{name} has shape {:?}, the network expects {:?}",
                    t.size(),
                    var.size()
                )),
                _ => {}
            }
        }
        let mut unexpected: Vec<&str> = have
            .keys()
            .copied()
            .filter(|n| !vars.contains_key(*n))
            .collect();
        missing.sort();
        shape.sort();
        unexpected.sort();
        if !(missing.is_empty() && shape.is_empty() && unexpected.is_empty()) {
            let mut parts = Vec::new();
            if !missing.is_empty() {
                parts.push(format!("{} missing: {}", missing.len(), missing.join(", ")));
            }
            if !unexpected.is_empty() {
                parts.push(format!(
                    "{} unexpected: {}",
                    unexpected.len(),
                    unexpected.join(", ")
                ));
            }
            if !shape.is_empty() {
                parts.push(format!("{} mis-shaped: {}", shape.len(), shape.join("; ")));
            }
            return Err(Error::Weights {
                path: self.label.clone(),
                problems: format!(
                    "does not fit the network ({}); is --preset right?",
                    parts.join("; ")
                ),
            });
        }
        tch::no_grad(|| -> Result<()> {
            for (name, mut var) in vars {
                let src = have[name.as_str()];
                var.f_copy_(&src.f_to_kind(var.kind())?.f_to_device(var.device())?)?;
            }
            Ok(())
        })
    }
}

/// Metadata describing `cfg`.
pub fn config_metadata(cfg: &NetConfig) -> HashMap<String, String> {
    let mut m = HashMap::new();
    m.insert(META_FORMAT.into(), FORMAT.into());
    m.insert(
        META_CONFIG.into(),
        serde_json::to_string(cfg).unwrap_or_default(),
    );
    if let Some(p) = Preset::of(cfg) {
        m.insert(META_PRESET.into(), p.name().into());
    }
    m
}

/// Serializes named tensors (sorted by name) to safetensors bytes. `half` stores floats as f16.
pub fn to_bytes(
    tensors: &[(String, Tensor)],
    metadata: &HashMap<String, String>,
    half: bool,
) -> Result<Vec<u8>> {
    let mut owned: BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)> = BTreeMap::new();
    for (name, t) in tensors {
        let t = t.f_to_device(tch::Device::Cpu)?.f_contiguous()?;
        let (t, dtype) = match t.kind() {
            Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16 if half => {
                (t.f_to_kind(Kind::Half)?, Dtype::F16)
            }
            Kind::Half => (t, Dtype::F16),
            Kind::BFloat16 => (t, Dtype::BF16),
            Kind::Double => (t, Dtype::F64),
            Kind::Int64 => (t, Dtype::I64),
            _ => (t.f_to_kind(Kind::Float)?, Dtype::F32),
        };
        let numel = t.numel();
        let mut data = vec![0u8; numel * t.kind().elt_size_in_bytes()];
        t.f_copy_data_u8(&mut data, numel)?;
        let shape = t.size().iter().map(|&d| d as usize).collect();
        owned.insert(name.clone(), (dtype, shape, data));
    }
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, (d, s, b))| {
            TensorView::new(*d, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| Error::InvalidArgument(format!("tensor {n}: {e}")))
        })
        .collect::<Result<_>>()?;
    safetensors::serialize(views, &Some(metadata.clone()))
        .map_err(|e| Error::InvalidArgument(format!("cannot serialize weights: {e}")))
}

/// Writes bytes atomically: a temporary file beside `path`, then a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty());
    if let Some(d) = dir {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Saves every variable of `vs` under its official name, with `metadata`.
pub fn save_var_store(
    vs: &nn::VarStore,
    path: &Path,
    metadata: &HashMap<String, String>,
    half: bool,
) -> Result<()> {
    let tensors: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    write_atomic(path, &to_bytes(&tensors, metadata, half)?)
}

/// The metadata of safetensors bytes (empty when there is none).
///
/// # Errors
/// Bytes that are not safetensors.
pub fn metadata_of_bytes(bytes: &[u8], label: &str) -> Result<HashMap<String, String>> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| Error::Weights {
        path: label.to_string(),
        problems: format!("not a safetensors file ({e})"),
    })?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// The metadata of a `.safetensors` file, reading only its header.
///
/// # Errors
/// An unreadable file or one that is not safetensors.
pub fn metadata_of_file(path: &Path) -> Result<HashMap<String, String>> {
    use std::io::Read;
    let label = path.display().to_string();
    let bad = |m: String| Error::Weights {
        path: label.clone(),
        problems: m,
    };
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .map_err(|_| bad("not a safetensors file (shorter than its header)".into()))?;
    let n = u64::from_le_bytes(len);
    if n > 100 << 20 {
        return Err(bad(format!("not a safetensors file (header of {n} bytes)")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|_| bad("not a safetensors file (truncated header)".into()))?;
    let v: serde_json::Value = serde_json::from_slice(&header)
        .map_err(|e| bad(format!("not a safetensors file (header: {e})")))?;
    Ok(v.get("__metadata__")
        .and_then(|m| m.as_object())
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| v.as_str().map(|s| (k.clone(), s.to_string())))
                .collect()
        })
        .unwrap_or_default())
}
