//! Which corrector a request builds: [`CorrectorSpec`] is the library's view of `--method`,
//! `--model`, `--preset`, `--device` and `--precision` (the CLI maps its flags into it), and
//! [`CorrectorSpec::build`] makes one replica (the engine's factory calls it on each worker).

use super::correct::Correct;
use super::geometric::Geometric;
use super::guided::GuidedCorrector;
use super::model::{Model, EMBEDDED_DEFAULT};
use super::network::{NetworkCorrector, Precision};
use super::recorded::RecordedEval;
use crate::device::DeviceChoice;
use crate::guided::GuidedModel;
use crate::net::Preset;
use crate::weights::WeightsFile;
use crate::{Error, Result};
use std::path::PathBuf;

/// Which corrector runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// The model in the given weights (SelfDRSC network or guided, by the file's metadata);
    /// without weights, the embedded default model unless its recorded evaluation scored it
    /// below the geometric corrector, which then runs.
    Auto,
    /// The learned SelfDRSC network (the given weights, else the embedded SelfDRSC model).
    Network,
    /// The geometry-guided learned corrector (the given weights, else the embedded default).
    Guided,
    /// The training-free geometric corrector (no weights).
    Geometric,
}

impl Method {
    /// The name `/v1/models` and the logs use.
    pub fn name(self) -> &'static str {
        match self {
            Method::Auto => "auto",
            Method::Network => "network",
            Method::Guided => "guided",
            Method::Geometric => "geometric",
        }
    }

    /// Resolves `Auto` given what the weights hold: `explicit`: the kind of the named weights
    /// (`None` when none were named); `embedded`: the embedded default's kind and whether its
    /// record prefers it to the geometric corrector (`None`: no embedded model).
    pub fn resolve_with(
        self,
        explicit: Option<WeightsKind>,
        embedded: Option<(WeightsKind, bool)>,
    ) -> Method {
        match (self, explicit, embedded) {
            (Method::Auto, Some(k), _) => k.method(),
            (Method::Auto, None, Some((k, true))) => k.method(),
            (Method::Auto, None, _) => Method::Geometric,
            (m, _, _) => m,
        }
    }
}

/// What a weights file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightsKind {
    /// SelfDRSC network weights (official names).
    Network,
    /// A guided corrector ([`crate::guided`]).
    Guided,
}

impl WeightsKind {
    /// Reads the kind from weights metadata.
    pub fn of(meta: &std::collections::HashMap<String, String>) -> Self {
        if crate::guided::is_guided(meta) {
            WeightsKind::Guided
        } else {
            WeightsKind::Network
        }
    }

    /// The method that runs such weights.
    pub fn method(self) -> Method {
        match self {
            WeightsKind::Network => Method::Network,
            WeightsKind::Guided => Method::Guided,
        }
    }

    /// The embedded default model's kind.
    pub fn embedded() -> Option<Self> {
        EMBEDDED_DEFAULT.and_then(|b| {
            crate::weights::metadata_of_bytes(b, "embedded")
                .ok()
                .map(|m| Self::of(&m))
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
    /// The geometric corrector's tunables (`--geometric`).
    pub geometric: crate::geometric::GeometricParams,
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
            geometric: crate::geometric::GeometricParams::default(),
        }
    }
}

impl CorrectorSpec {
    /// Whether weights were named (a file or demo weights).
    pub fn explicit_weights(&self) -> bool {
        self.weights != WeightsSource::Embedded
    }

    /// The kind of the named weights (`None`: none named; an unreadable file counts as network
    /// weights here, and loading it reports the problem).
    fn explicit_kind(&self) -> Option<WeightsKind> {
        match &self.weights {
            WeightsSource::Embedded => None,
            WeightsSource::Demo(_) => Some(WeightsKind::Network),
            WeightsSource::File(p) => Some(
                crate::weights::metadata_of_file(p)
                    .map_or(WeightsKind::Network, |m| WeightsKind::of(&m)),
            ),
        }
    }

    /// The method with `auto` resolved.
    pub fn resolved_method(&self) -> Method {
        let embedded = WeightsKind::embedded().map(|k| {
            (
                k,
                RecordedEval::embedded().is_none_or(|e| e.prefers_network()),
            )
        });
        self.method.resolve_with(self.explicit_kind(), embedded)
    }

    /// The other correctors a server can offer beside this one (a request's `method`): the
    /// geometric corrector beside a learned one, and the learned model the weights hold (the
    /// named file, else the embedded default) beside the geometric corrector.
    pub fn alternatives(&self) -> Vec<CorrectorSpec> {
        let primary = self.resolved_method();
        let learned = self
            .explicit_kind()
            .or_else(WeightsKind::embedded)
            .map(WeightsKind::method);
        let mut out = Vec::new();
        if primary != Method::Geometric {
            out.push(Self {
                method: Method::Geometric,
                ..self.clone()
            });
        }
        if let Some(m) = learned.filter(|&m| m != primary) {
            out.push(Self {
                method: m,
                ..self.clone()
            });
        }
        out
    }

    /// Why `auto` chose the geometric corrector, for the log (`None` when it did not).
    pub fn auto_note(&self) -> Option<String> {
        if self.method != Method::Auto || self.resolved_method() != Method::Geometric {
            return None;
        }
        Some(match RecordedEval::embedded() {
            Some(e) => format!(
                "using the training-free geometric corrector: on {} ({} pairs) it scored {:.2} dB \
                 against the embedded model's {:.2} dB (pass --method {} for the model)",
                e.data,
                e.pairs,
                e.psnr.get("geometric").copied().unwrap_or(f64::NAN),
                e.psnr.get("model").copied().unwrap_or(f64::NAN),
                WeightsKind::embedded().map_or("network", |k| k.method().name()),
            ),
            None => "no model given and none embedded in this build: using the training-free \
                     geometric corrector (pass --model FILE.safetensors for a learned model)"
                .into(),
        })
    }

    /// Loads the guided model this spec names.
    ///
    /// # Errors
    /// Missing or unreadable weights, SelfDRSC weights, no embedded guided model.
    pub fn load_guided(&self) -> Result<(GuidedModel, String)> {
        let (w, label) = match &self.weights {
            WeightsSource::File(p) => (WeightsFile::read(p)?, p.display().to_string()),
            WeightsSource::Demo(_) => {
                return Err(Error::InvalidArgument(
                    "--demo-weights are SelfDRSC presets; --method guided needs --model \
                     FILE.safetensors or the embedded default"
                        .into(),
                ))
            }
            WeightsSource::Embedded => match EMBEDDED_DEFAULT {
                Some(b) if WeightsKind::embedded() == Some(WeightsKind::Guided) => {
                    let label = "embedded:models/default.safetensors";
                    (WeightsFile::from_bytes(b, label)?, label.to_string())
                }
                _ => {
                    return Err(Error::NoModel(
                        "no guided model is embedded in this build; pass --model \
                         FILE.safetensors (a guided model: `drsc train` with \
                         configs/guided-supervised.toml)"
                            .into(),
                    ))
                }
            },
        };
        Ok((GuidedModel::from_weights(&w, tch::Device::Cpu)?, label))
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
            WeightsSource::Embedded => Model::embedded_selfdrsc(self.preset, device)?,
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
                Box::new(Geometric::with_corrector(
                    crate::geometric::GeometricCorrector {
                        params: self.geometric,
                    },
                    tch::Device::Cpu,
                ))
            }
            Method::Guided => {
                if device.is_cuda() {
                    tracing::warn!(
                        "--device {}: the guided corrector runs on the CPU (its networks are \
                         small and its sampler is plain Rust)",
                        crate::device::device_name(device)
                    );
                }
                let (m, label) = self.load_guided()?;
                Box::new(GuidedCorrector::new(m, &label))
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
    fn auto_follows_the_weights_then_a_recorded_better_embedded_model() {
        use Method::*;
        use WeightsKind as K;
        assert_eq!(Auto.resolve_with(Some(K::Network), None), Network);
        assert_eq!(
            Auto.resolve_with(Some(K::Guided), Some((K::Network, false))),
            Guided
        );
        assert_eq!(Auto.resolve_with(None, Some((K::Guided, true))), Guided);
        assert_eq!(Auto.resolve_with(None, Some((K::Network, true))), Network);
        assert_eq!(Auto.resolve_with(None, Some((K::Guided, false))), Geometric);
        assert_eq!(Auto.resolve_with(None, None), Geometric);
        assert_eq!(Network.resolve_with(None, Some((K::Guided, true))), Network);
        assert_eq!(Geometric.resolve_with(Some(K::Guided), None), Geometric);
    }

    #[test]
    fn builds_each_method() {
        let spec = CorrectorSpec {
            method: Method::Geometric,
            ..Default::default()
        };
        let info = spec.build(0).unwrap().info();
        assert_eq!(
            (info.method.as_str(), info.mode.as_deref()),
            ("geometric", Some("full"))
        );
        let spec = CorrectorSpec {
            method: Method::Geometric,
            geometric: crate::geometric::GeometricParams::fast(),
            ..Default::default()
        };
        assert_eq!(spec.build(0).unwrap().info().mode.as_deref(), Some("fast"));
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
