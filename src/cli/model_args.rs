//! Flags shared by every command that loads a model.

use crate::device::DeviceChoice;
use crate::infer::{Model, Precision, RecordedEval};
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
    /// The network for an explicit `--model` (or demo weights); without one, the embedded default
    /// model unless its recorded evaluation (models/README.md) scored it below the geometric
    /// corrector, in which case the geometric corrector.
    Auto,
    /// The learned DRSC network (`--model`, else the embedded default; an error without either).
    Network,
    /// The training-free geometric corrector (no weights).
    Geometric,
}

impl Method {
    /// Resolves `Auto`: `explicit` says a model was given; the embedded default model (if any) is
    /// judged by its recorded evaluation.
    pub fn resolve(self, explicit: bool) -> Method {
        let embedded = crate::infer::model::EMBEDDED_DEFAULT
            .is_some()
            .then(|| RecordedEval::embedded().is_none_or(|e| e.prefers_network()));
        self.resolve_with(explicit, embedded)
    }

    /// [`Method::resolve`] given `embedded`: `None` without an embedded model, else whether its
    /// record prefers it to the geometric corrector.
    pub fn resolve_with(self, explicit: bool, embedded: Option<bool>) -> Method {
        match self {
            Method::Auto if explicit || embedded == Some(true) => Method::Network,
            Method::Auto => Method::Geometric,
            m => m,
        }
    }

    /// Why `auto` chose the geometric corrector, for the log (`None` when it did not).
    pub fn auto_note(self, explicit: bool) -> Option<String> {
        if self != Method::Auto || self.resolve(explicit) != Method::Geometric {
            return None;
        }
        Some(match RecordedEval::embedded() {
            Some(e) => format!(
                "using the training-free geometric corrector: on {} ({} pairs) it scored {:.2} dB \
                 against the embedded model's {:.2} dB (pass --method network for the model)",
                e.data,
                e.pairs,
                e.psnr.get("geometric").copied().unwrap_or(f64::NAN),
                e.psnr.get("model").copied().unwrap_or(f64::NAN)
            ),
            None => "no model given and none embedded in this build: using the training-free \
                     geometric corrector (pass --model FILE.safetensors for the learned network)"
                .into(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_prefers_an_explicit_model_then_a_recorded_better_embedded_one() {
        use Method::*;
        assert_eq!(Auto.resolve_with(true, None), Network);
        assert_eq!(Auto.resolve_with(true, Some(false)), Network);
        assert_eq!(Auto.resolve_with(false, Some(true)), Network);
        assert_eq!(Auto.resolve_with(false, Some(false)), Geometric);
        assert_eq!(Auto.resolve_with(false, None), Geometric);
        assert_eq!(Network.resolve_with(false, Some(false)), Network);
        assert_eq!(Geometric.resolve_with(true, Some(true)), Geometric);
    }
}
