//! A DRSC network with its weights, on a device, ready for inference.

use crate::device::device_name;
use crate::model_info::ModelInfo;
use crate::net::{self, Drsc, NetConfig, Preset};
use crate::weights::WeightsFile;
use crate::{Error, Result};
use std::path::Path;
use tch::{nn, Device};

/// A network and the var store that owns its weights.
#[derive(Debug)]
pub struct Model {
    pub vs: nn::VarStore,
    pub net: Drsc,
    pub info: ModelInfo,
}

impl Model {
    fn build(cfg: NetConfig, device: Device, source: String) -> Self {
        let vs = nn::VarStore::new(device);
        let net = Drsc::new(&vs.root(), cfg);
        let info = ModelInfo {
            method: "network".into(),
            preset: Preset::of(&cfg).map_or("custom".into(), |p| p.to_string()),
            config: Some(cfg),
            parameters: net::parameter_count(&vs),
            source,
            device: device_name(device),
            mode: None,
            sync_offset: false,
        };
        Self { vs, net, info }
    }

    /// Loads weights; the config comes from the file's metadata, or `preset` for files
    /// without one (converted original checkpoints).
    pub fn from_weights(w: &WeightsFile, preset: Option<Preset>, device: Device) -> Result<Self> {
        let cfg = w.resolve_config(preset)?;
        let mut m = Self::build(cfg, device, w.label.clone());
        w.apply(&m.vs)?;
        m.vs.freeze();
        Ok(m)
    }

    /// Loads a `.safetensors` file.
    pub fn load(path: &Path, preset: Option<Preset>, device: Device) -> Result<Self> {
        if path.extension().and_then(|e| e.to_str()) == Some("pth") {
            return Err(Error::Weights {
                path: path.display().to_string(),
                problems: "this is a PyTorch checkpoint; convert it first with \
                           `drsc convert IN.pth OUT.safetensors`"
                    .into(),
            });
        }
        Self::from_weights(&WeightsFile::read(path)?, preset, device)
    }

    /// A frozen copy of the weights in `vs` (a network of config `cfg` being trained), e.g. to
    /// validate a training run through the served correction path.
    ///
    /// # Errors
    /// When `vs` does not hold the variables of a `cfg` network.
    pub fn snapshot(vs: &nn::VarStore, cfg: NetConfig, source: &str) -> Result<Self> {
        let mut m = Self::build(cfg, vs.device(), source.to_string());
        m.vs.copy(vs)?;
        m.vs.freeze();
        Ok(m)
    }

    /// Untrained deterministic weights (fixtures README §3), for tests and benchmarks.
    pub fn deterministic(cfg: NetConfig, gain: f64, device: Device) -> Self {
        let mut m = Self::build(cfg, device, "deterministic".into());
        crate::init::fill_deterministic(&m.vs, gain, net::param_kind);
        m.vs.freeze();
        m
    }
}

/// The default model shipped in `models/default.safetensors`, embedded at build time.
#[cfg(drsc_default_model)]
pub const EMBEDDED_DEFAULT: Option<&[u8]> = Some(include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/models/default.safetensors"
)));
/// No default model was present at build time.
#[cfg(not(drsc_default_model))]
pub const EMBEDDED_DEFAULT: Option<&[u8]> = None;

/// The SelfDRSC (lite) model shipped in `models/selfdrsc-lite.safetensors`, embedded at build
/// time for `--method network` when the default model is a guided one.
#[cfg(drsc_selfdrsc_model)]
pub const EMBEDDED_SELFDRSC: Option<&[u8]> = Some(include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/models/selfdrsc-lite.safetensors"
)));
/// No SelfDRSC model was present at build time.
#[cfg(not(drsc_selfdrsc_model))]
pub const EMBEDDED_SELFDRSC: Option<&[u8]> = None;

impl Model {
    /// The embedded SelfDRSC network: the default model when it is one, else
    /// `models/selfdrsc-lite.safetensors`.
    pub fn embedded_selfdrsc(preset: Option<Preset>, device: Device) -> Result<Self> {
        let default_is_network = EMBEDDED_DEFAULT
            .and_then(|b| crate::weights::metadata_of_bytes(b, "embedded").ok())
            .is_some_and(|m| !crate::guided::is_guided(&m));
        if default_is_network || EMBEDDED_SELFDRSC.is_none() {
            return Self::embedded_default(preset, device);
        }
        Self::from_embedded_named(
            EMBEDDED_SELFDRSC,
            "embedded:models/selfdrsc-lite.safetensors",
            preset,
            device,
        )
    }

    /// The embedded default model (see `models/README.md`), or a clear error if this build has
    /// none.
    pub fn embedded_default(preset: Option<Preset>, device: Device) -> Result<Self> {
        Self::from_embedded(EMBEDDED_DEFAULT, preset, device)
    }

    /// [`Model::embedded_default`] with the embedded bytes given (`None`: a build without one).
    pub fn from_embedded(
        bytes: Option<&[u8]>,
        preset: Option<Preset>,
        device: Device,
    ) -> Result<Self> {
        Self::from_embedded_named(bytes, "embedded:models/default.safetensors", preset, device)
    }

    fn from_embedded_named(
        bytes: Option<&[u8]>,
        label: &str,
        preset: Option<Preset>,
        device: Device,
    ) -> Result<Self> {
        match bytes {
            Some(bytes) => {
                let w = WeightsFile::from_bytes(bytes, label)?;
                Self::from_weights(&w, preset, device)
            }
            None => Err(Error::NoModel(
                "no default model is embedded in this build; pass --model FILE.safetensors \
                 (original SelfDRSC checkpoints: convert with `drsc convert IN.pth OUT.safetensors`)"
                    .into(),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_build_without_an_embedded_model_says_how_to_pass_one() {
        let e = Model::from_embedded(None, None, Device::Cpu).unwrap_err();
        assert!(matches!(e, Error::NoModel(_)));
        assert!(e.to_string().contains("--model FILE.safetensors"), "{e}");
        let e = Model::from_embedded(Some(b"not safetensors"), None, Device::Cpu).unwrap_err();
        assert!(
            e.to_string()
                .contains("embedded:models/default.safetensors"),
            "{e}"
        );
    }
}
