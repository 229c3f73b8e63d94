//! `drsc convert`: an original SelfDRSC `.pth` checkpoint → safetensors with official names.

use crate::infer::Model;
use crate::net::Preset;
use crate::weights::{self, pth, WeightsFile};
use crate::Result;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ConvertArgs {
    /// The PyTorch checkpoint (`torch.save(state_dict)`; `params`/`state_dict` wrappers and a
    /// `module.` prefix are accepted).
    pub input: PathBuf,
    /// The safetensors file to write.
    pub output: PathBuf,
    /// Network preset of the checkpoint (original SelfDRSC checkpoints are `official`).
    #[arg(long, value_enum, default_value = "official")]
    pub preset: Preset,
    /// Store weights as float16 (half the size; loading restores float32).
    #[arg(long)]
    pub half: bool,
}

pub fn run(a: ConvertArgs) -> Result<()> {
    let tensors = pth::read_pth(&a.input)?;
    let cfg = a.preset.config();
    let w = WeightsFile {
        label: a.input.display().to_string(),
        tensors,
        metadata: Default::default(),
    };
    // Validate against the network before writing anything.
    let model = Model::from_weights(&w, Some(a.preset), tch::Device::Cpu)?;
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
        a.preset
    );
    Ok(())
}
