//! Flags shared by every command that loads a model.

use crate::device::DeviceChoice;
use crate::infer::{Model, Precision};
use crate::net::Preset;
use crate::{Error, Result};
use std::path::PathBuf;

/// Which model to run, where, and how.
#[derive(Debug, Clone, clap::Args)]
pub struct ModelArgs {
    /// Weights (.safetensors). Without it, the embedded default model is used.
    #[arg(long, env = "DRSC_MODEL")]
    pub model: Option<PathBuf>,
    /// Network preset, needed only for converted original checkpoints (they carry no metadata).
    #[arg(long, value_enum, env = "DRSC_PRESET")]
    pub preset: Option<Preset>,
    /// Device: cpu, cuda (error if absent) or auto.
    #[arg(long, value_enum, default_value = "cpu", env = "DRSC_DEVICE")]
    pub device: DeviceChoice,
    /// Intra-op threads for libtorch (default: all cores).
    #[arg(long, env = "DRSC_THREADS")]
    pub threads: Option<usize>,
    /// Network precision (bf16 is faster on CPUs with AVX-512 BF16/AMX, slightly less exact).
    #[arg(long, value_enum, default_value = "f32", env = "DRSC_PRECISION")]
    pub precision: Precision,
}

impl ModelArgs {
    /// Applies `--threads` and loads the model on the chosen device.
    pub fn load(&self) -> Result<Model> {
        if let Some(t) = self.threads {
            if t == 0 {
                return Err(Error::InvalidArgument(
                    "--threads must be at least 1".into(),
                ));
            }
            tch::set_num_threads(t as i32);
        }
        let device = self.device.resolve()?;
        match &self.model {
            Some(path) => Model::load(path, self.preset, device),
            None => Model::embedded_default(self.preset, device),
        }
    }
}

/// Which corrector runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// The learned network when a model is available (`--model`, demo weights or the embedded
    /// default), else the geometric corrector.
    Auto,
    /// The learned DRSC network (an error without a model).
    Network,
    /// The training-free geometric corrector (no weights).
    Geometric,
}

impl Method {
    /// Resolves `Auto` given whether a model is available.
    pub fn resolve(self, model_available: bool) -> Method {
        match self {
            Method::Auto if model_available => Method::Network,
            Method::Auto => Method::Geometric,
            m => m,
        }
    }
}
