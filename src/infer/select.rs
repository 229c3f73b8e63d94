//! Which corrector a request builds: [`CorrectorSpec`] is the library's view of `--method`,
//! `--model`, `--preset`, `--device` and `--precision` (the CLI maps its flags into it), and
//! [`CorrectorSpec::build`] makes one replica (the engine's factory calls it on each worker).

use super::correct::Correct;
use super::geometric::Geometric;
use super::model::{Model, EMBEDDED_DEFAULT};
use super::network::{NetworkCorrector, Precision};
use super::recorded::RecordedEval;
use crate::device::DeviceChoice;
use crate::net::Preset;
use crate::Result;
use std::path::PathBuf;

/// Which corrector runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// The network for explicit weights; without them, the embedded default model unless its
    /// recorded evaluation scored it below the geometric corrector, which then runs.
    Auto,
    /// The learned DRSC network (the given weights, else the embedded default).
    Network,
    /// The training-free geometric corrector (no weights).
    Geometric,
}

impl Method {
    /// Resolves `Auto`: `explicit` says weights were given; the embedded default model (if
    /// any) is judged by its recorded evaluation.
    pub fn resolve(self, explicit: bool) -> Method {
        let embedded = EMBEDDED_DEFAULT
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

/// Where the network's weights come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum WeightsSource {
    /// The model embedded at build time (`models/default.safetensors`).
    Embedded,
    /// A `.safetensors` file.
    File(PathBuf),
    /// UNTRAINED deterministic weights of a preset (to try the API and measure speed).
    Demo(Preset),
}

/// Everything needed to build a corrector replica.
#[derive(Debug, Clone)]
pub struct CorrectorSpec {
    pub method: Method,
    pub weights: WeightsSource,
    /// Network preset for files without metadata (converted original checkpoints).
    pub preset: Option<Preset>,
    pub device: DeviceChoice,
    pub precision: Precision,
    /// Network calls per forward batch.
    pub max_batch: usize,
}

impl Default for CorrectorSpec {
    fn default() -> Self {
        Self {
            method: Method::Auto,
            weights: WeightsSource::Embedded,
            preset: None,
            device: DeviceChoice::Cpu,
            precision: Precision::F32,
            max_batch: 4,
        }
    }
}

impl CorrectorSpec {
    /// Whether weights were named (a file or demo weights).
    pub fn explicit_weights(&self) -> bool {
        self.weights != WeightsSource::Embedded
    }

    /// The method with `auto` resolved.
    pub fn resolved_method(&self) -> Method {
        self.method.resolve(self.explicit_weights())
    }

    /// Why `auto` chose the geometric corrector (`None` when it did not).
    pub fn auto_note(&self) -> Option<String> {
        self.method.auto_note(self.explicit_weights())
    }

    /// Loads the network model this spec names on `device`.
    ///
    /// # Errors
    /// Missing or unreadable weights, no embedded model, an unavailable device.
    pub fn load_model(&self, device: tch::Device) -> Result<Model> {
        Ok(match &self.weights {
            WeightsSource::Demo(p) => {
                let mut m = Model::deterministic(p.config(), 1.0, device);
                m.info.source = "deterministic (UNTRAINED demo weights)".into();
                m
            }
            WeightsSource::File(path) => Model::load(path, self.preset, device)?,
            WeightsSource::Embedded => Model::embedded_default(self.preset, device)?,
        })
    }

    /// Builds replica number `worker` (CUDA workers spread over the visible GPUs).
    ///
    /// # Errors
    /// As [`CorrectorSpec::load_model`]; `--device cuda` without CUDA says so for every method.
    pub fn build(&self, worker: usize) -> Result<Box<dyn Correct>> {
        let mut device = self.device.resolve()?;
        if let tch::Device::Cuda(_) = device {
            let n = tch::Cuda::device_count().max(1) as usize;
            device = tch::Device::Cuda(worker % n);
        }
        Ok(match self.resolved_method() {
            Method::Geometric => {
                if device.is_cuda() {
                    tracing::warn!(
                        "--device {}: the geometric corrector runs on the CPU (its flow, \
                         velocities and sampling are plain Rust on f32 planes); only the \
                         network uses the GPU",
                        crate::device::device_name(device)
                    );
                }
                Box::new(Geometric::new(tch::Device::Cpu))
            }
            Method::Network | Method::Auto => Box::new(
                NetworkCorrector::new(self.load_model(device)?)
                    .with_precision(self.precision)
                    .with_max_batch(self.max_batch),
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_prefers_explicit_weights_then_a_recorded_better_embedded_model() {
        use Method::*;
        assert_eq!(Auto.resolve_with(true, None), Network);
        assert_eq!(Auto.resolve_with(true, Some(false)), Network);
        assert_eq!(Auto.resolve_with(false, Some(true)), Network);
        assert_eq!(Auto.resolve_with(false, Some(false)), Geometric);
        assert_eq!(Auto.resolve_with(false, None), Geometric);
        assert_eq!(Network.resolve_with(false, Some(false)), Network);
        assert_eq!(Geometric.resolve_with(true, Some(true)), Geometric);
    }

    #[test]
    fn builds_each_method() {
        let spec = CorrectorSpec {
            method: Method::Geometric,
            ..Default::default()
        };
        assert_eq!(spec.build(0).unwrap().info().method, "geometric");
        let spec = CorrectorSpec {
            method: Method::Auto,
            weights: WeightsSource::Demo(Preset::Lite),
            ..Default::default()
        };
        let c = spec.build(0).unwrap();
        assert_eq!(c.info().method, "network");
        assert!(c.batching().across_pairs);
    }
}
