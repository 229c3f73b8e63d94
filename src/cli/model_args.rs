//! Flags shared by every command that loads a model or builds a corrector.

use super::values::{DeviceArg, GeometricArg, MethodArg, PrecisionArg, PresetArg};
use crate::infer::{CorrectorSpec, Method, Model, WeightsSource};
use crate::Result;
use std::path::PathBuf;

/// Which model to run, where, and how.
#[derive(Debug, Clone, clap::Args)]
pub struct ModelArgs {
    /// Weights (.safetensors). Without it, the embedded default model is used.
    #[arg(long, env = "DRSC_MODEL")]
    pub model: Option<PathBuf>,
    /// Network preset, needed only for converted original checkpoints (they carry no metadata).
    #[arg(long, value_enum, env = "DRSC_PRESET")]
    pub preset: Option<PresetArg>,
    /// Device: cpu, cuda (error if absent) or auto.
    #[arg(long, value_enum, default_value = "cpu", env = "DRSC_DEVICE")]
    pub device: DeviceArg,
    /// Intra-op threads (default: the cores this process may use, cgroup quotas included).
    #[arg(long, env = "DRSC_THREADS")]
    pub threads: Option<usize>,
    /// Network precision (bf16 is faster on CPUs with AVX-512 BF16/AMX, slightly less exact).
    #[arg(long, value_enum, default_value = "f32", env = "DRSC_PRECISION")]
    pub precision: PrecisionArg,
    /// The geometric corrector's mode (when it serves, or runs beside a learned model):
    /// `fast` skips the motion hypotheses and the agreement averaging.
    #[arg(long, value_enum, default_value = "full", env = "DRSC_GEOMETRIC")]
    pub geometric: GeometricArg,
}

impl ModelArgs {
    /// Applies `--threads`, else all available cores (an error for 0); returns the count.
    pub fn apply_threads(&self) -> Result<usize> {
        crate::threads::apply(self.threads)
    }

    /// Applies `--threads` and loads the network model on the chosen device.
    pub fn load(&self) -> Result<Model> {
        self.apply_threads()?;
        self.spec(MethodArg::Network)
            .load_model(self.device.resolve()?)
    }

    /// The corrector these flags and `method` describe.
    pub fn spec(&self, method: MethodArg) -> CorrectorSpec {
        CorrectorSpec {
            method: Method::from(method),
            weights: self
                .model
                .clone()
                .map_or(WeightsSource::Embedded, WeightsSource::File),
            preset: self.preset.map(Into::into),
            device: self.device.into(),
            precision: self.precision.into(),
            max_batch: 4,
            geometric: self.geometric.into(),
        }
    }
}
