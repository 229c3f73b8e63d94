//! `drsc eval`: PSNR/SSIM with the official protocol, next to the naive baselines.

use super::model_args::ModelArgs;
use crate::data::readers;
use crate::eval::report::evaluate;
use crate::{Error, Result};
use indicatif::ProgressBar;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Dataset with GT: an RS-GOPRO root (its test/ split is used), a split or one sequence.
    #[arg(long)]
    pub data: PathBuf,
    /// Write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Border cropped before scoring (the official test uses 20).
    #[arg(long, default_value_t = crate::eval::metrics::TEST_BORDER)]
    pub border: i64,
    /// Network calls per forward pass.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    #[command(flatten)]
    pub model: ModelArgs,
}

pub fn run(a: EvalArgs) -> Result<()> {
    let data = match readers::open_split(&a.data, "test") {
        Some(d) => d?,
        None => readers::open(&a.data)?,
    };
    let model = a.model.load()?;
    let device = model.vs.device();
    let bar = ProgressBar::new(data.len() as u64);
    let rep = evaluate(&model.net, &data, device, a.border, a.batch, |i, _| {
        bar.set_position(i as u64)
    })?;
    bar.finish_and_clear();
    print!("{}", rep.markdown());
    if let Some(p) = &a.json {
        let text = serde_json::to_string_pretty(&rep)
            .map_err(|e| Error::InvalidArgument(e.to_string()))?;
        std::fs::write(p, text).map_err(|e| Error::io(p, e))?;
    }
    Ok(())
}
