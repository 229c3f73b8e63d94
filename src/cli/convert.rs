//! `drsc convert`: an original PyTorch checkpoint → safetensors with the official names: a
//! SelfDRSC `.pth` (the DRSC network), sniklaus' PWC-Net `network-default.pytorch`, or
//! torchvision's `vgg19` state dict (for the perceptual loss).

use crate::flow::pwc::Pwc;
use crate::infer::Model;
use crate::net::Preset;
use crate::train::losses::Vgg19Features;
use crate::weights::{self, pth, WeightsFile};
use crate::Result;
use std::collections::HashMap;
use std::path::PathBuf;
use tch::nn;

/// Which network a checkpoint holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Network {
    /// The SelfDRSC network (`flow_net.*`, `warped_context_net.*`, `ife_net.*`).
    Drsc,
    /// PWC-Net (`moduleExtractor.*` …, an optional `moduleNetwork.` prefix is dropped).
    Pwc,
    /// torchvision VGG19 (`features.0..14.*` are kept, the rest dropped).
    Vgg19,
}

#[derive(Debug, clap::Args)]
pub struct ConvertArgs {
    /// The PyTorch checkpoint (`torch.save(state_dict)`; `params`/`state_dict` wrappers and a
    /// `module.` prefix are accepted), or a drsc `.safetensors` file (a training checkpoint, to
    /// re-save, e.g. with `--half`; its metadata is kept).
    pub input: PathBuf,
    /// The safetensors file to write.
    pub output: PathBuf,
    /// Network preset of the checkpoint (original SelfDRSC checkpoints are `official`, the
    /// default for `.pth` files; drsc files describe themselves).
    #[arg(long, value_enum)]
    pub preset: Option<super::values::PresetArg>,
    /// Store weights as float16 (half the size; loading restores float32).
    #[arg(long)]
    pub half: bool,
    /// The network in the checkpoint.
    #[arg(long, value_enum, default_value = "drsc")]
    pub network: Network,
}

/// Renames the tensors of a PWC-Net or VGG19 checkpoint to drsc's names and loads them into a
/// var store of that network (failing, with every problem listed, if they do not fit).
pub fn aux_var_store(
    network: Network,
    mut tensors: Vec<(String, tch::Tensor)>,
    label: &str,
) -> Result<nn::VarStore> {
    let vs = nn::VarStore::new(tch::Device::Cpu);
    match network {
        Network::Pwc => {
            for (n, _) in tensors.iter_mut() {
                if let Some(r) = n.strip_prefix("moduleNetwork.") {
                    *n = r.to_string();
                }
            }
            let _ = Pwc::new(&vs.root());
        }
        _ => {
            tensors.retain(|(n, _)| {
                n.strip_prefix("features.")
                    .and_then(|r| r.split('.').next())
                    .and_then(|i| i.parse::<usize>().ok())
                    .is_some_and(|i| i <= 14)
            });
            let _ = Vgg19Features::new(&vs.root());
        }
    }
    let w = WeightsFile {
        label: label.to_string(),
        tensors,
        metadata: Default::default(),
    };
    w.apply(&vs)?;
    Ok(vs)
}

/// Converts a PWC-Net or VGG19 checkpoint: renames, checks against the network, writes.
fn convert_aux(a: &ConvertArgs, tensors: Vec<(String, tch::Tensor)>) -> Result<()> {
    let vs = aux_var_store(a.network, tensors, &a.input.display().to_string())?;
    let mut meta = HashMap::new();
    meta.insert(
        weights::META_FORMAT.to_string(),
        weights::FORMAT.to_string(),
    );
    meta.insert(
        "drsc.network".to_string(),
        format!("{:?}", a.network).to_lowercase(),
    );
    weights::save_var_store(&vs, &a.output, &meta, a.half)?;
    println!(
        "wrote {} ({} tensors, {} parameters, {:?})",
        a.output.display(),
        vs.variables().len(),
        crate::net::parameter_count(&vs),
        a.network
    );
    Ok(())
}

/// Re-saves a drsc safetensors file (checked against its network), keeping its metadata.
fn resave(a: &ConvertArgs) -> Result<()> {
    let w = WeightsFile::read(&a.input)?;
    let model = Model::from_weights(&w, a.preset.map(Into::into), tch::Device::Cpu)?;
    let cfg = w.resolve_config(a.preset.map(Into::into))?;
    let mut meta = w.metadata.clone();
    meta.extend(weights::config_metadata(&cfg));
    weights::save_var_store(&model.vs, &a.output, &meta, a.half)?;
    println!(
        "wrote {} ({} tensors, {} parameters, preset {}{})",
        a.output.display(),
        w.tensors.len(),
        model.info.parameters,
        model.info.preset,
        if a.half { ", float16" } else { "" }
    );
    Ok(())
}

pub fn run(a: ConvertArgs) -> Result<()> {
    if a.input.extension().and_then(|e| e.to_str()) == Some("safetensors") {
        if a.network != Network::Drsc {
            return Err(crate::Error::InvalidArgument(
                "--network pwc/vgg19 converts PyTorch checkpoints (.pth) only".into(),
            ));
        }
        return resave(&a);
    }
    let tensors = pth::read_pth(&a.input)?;
    if a.network != Network::Drsc {
        return convert_aux(&a, tensors);
    }
    let preset = a.preset.map_or(Preset::Official, Preset::from);
    let cfg = preset.config();
    let w = WeightsFile {
        label: a.input.display().to_string(),
        tensors,
        metadata: Default::default(),
    };
    // Validate against the network before writing anything.
    let model = Model::from_weights(&w, Some(preset), tch::Device::Cpu)?;
    weights::save_var_store(
        &model.vs,
        &a.output,
        &weights::config_metadata(&cfg),
        a.half,
    )?;
    println!(
        "wrote {} ({} tensors, {} parameters, preset {})",
        a.output.display(),
        w.tensors.len(),
        model.info.parameters,
        preset
    );
    Ok(())
}
