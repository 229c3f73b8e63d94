//! `drsc train`: stage 1 or 2 from a TOML config (see `configs/`).

use crate::train::config::Corrector;
use crate::train::trainer::StepLog;
use crate::train::{GuidedTrainer, TrainConfig, Trainer};
use crate::{Error, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Training configuration (TOML; see configs/).
    #[arg(long)]
    pub config: PathBuf,
    /// Output folder: log.jsonl, last.safetensors, best.safetensors, state files.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in --out exactly (weights, optimiser state, step, sampler RNG).
    #[arg(long)]
    pub resume: bool,
    /// Dataset root (overrides the config's data.path).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Start from these weights (overrides the config's `init`; ignored with --resume): e.g. a
    /// guided model to adapt to a rig with configs/guided-finetune.toml.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Stop after this many steps of this invocation (the schedule still runs to `steps`).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// VGG19 weights for the perceptual loss (overrides the config; without any, census is used).
    #[arg(long)]
    pub vgg_weights: Option<PathBuf>,
    /// No progress bar (logs only).
    #[arg(long)]
    pub quiet: bool,
    /// Intra-op threads (default: the cores this process may use, cgroup quotas included).
    #[arg(long, env = "DRSC_THREADS")]
    pub threads: Option<usize>,
}

pub fn run(a: TrainArgs) -> Result<()> {
    let mut cfg = TrainConfig::read(&a.config)?;
    if let Some(d) = a.data.clone() {
        cfg.data.path = d;
    }
    if let Some(i) = a.init.clone() {
        cfg.init = Some(i);
    }
    if let Some(v) = a.vgg_weights.clone() {
        cfg.vgg_weights = Some(v);
    }
    cfg.validate()?;
    let threads = crate::threads::apply(a.threads)?;
    tracing::info!(threads, "intra-op threads");
    let bar = progress(&a, cfg.steps)?;
    let on_step = |log: &StepLog| {
        bar.set_position(log.step);
        let total = log.losses.get("total").copied().unwrap_or(f64::NAN);
        bar.set_message(format!(
            "loss {total:.4}  lr {:.2e}  {:.2} s/step",
            log.lr, log.secs
        ));
    };
    let total = cfg.steps;
    let step = if cfg.corrector == Corrector::Guided {
        let mut t = GuidedTrainer::new(cfg, &a.out, a.resume)?;
        bar.set_position(t.step);
        t.run(a.max_steps, on_step)?;
        t.step
    } else {
        let mut t = Trainer::new(cfg, &a.out, a.resume)?;
        bar.set_position(t.step);
        t.run(a.max_steps, on_step)?;
        t.step
    };
    bar.finish();
    println!(
        "stopped at step {step} of {total}; weights in {}",
        a.out.join("last.safetensors").display()
    );
    Ok(())
}

fn progress(a: &TrainArgs, total: u64) -> Result<ProgressBar> {
    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise} < {eta_precise}]",
        )
        .map_err(|e| Error::Internal(e.to_string()))?,
    );
    Ok(bar)
}
