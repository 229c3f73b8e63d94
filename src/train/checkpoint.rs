//! Checkpoints of a training run: `last.safetensors` (weights with their config),
//! `last.optim.safetensors` (AdamW moments), `last.teacher.safetensors` (a momentum teacher)
//! and `state.json`, each written atomically, and `--resume` reading them back exactly.

use super::optim::AdamW;
use super::trainer::{Net, Trainer};
use crate::weights::{self, write_atomic, WeightsFile};
use crate::{Error, Result};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use tch::Device;

/// What `state.json` holds (besides the two safetensors files) to resume exactly.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    pub step: u64,
    pub stage: u8,
    pub seed: u64,
    /// ChaCha8 word position of the sampler (decimal string: it is a u128).
    pub rng_word_pos: String,
    pub best_psnr: Option<f64>,
}

/// Reads `out/state.json`.
pub(super) fn read_state(out: &Path) -> Result<TrainState> {
    let sp = out.join("state.json");
    let text = std::fs::read_to_string(&sp).map_err(|e| Error::io(&sp, e))?;
    serde_json::from_str(&text)
        .map_err(|e| Error::InvalidArgument(format!("{}: {e}", sp.display())))
}

/// Writes `out/state.json` atomically.
pub(super) fn write_state(out: &Path, st: &TrainState) -> Result<()> {
    let text = serde_json::to_string_pretty(st).map_err(|e| Error::Internal(e.to_string()))?;
    write_atomic(&out.join("state.json"), text.as_bytes())
}

/// Writes the AdamW state to `out/last.optim.safetensors` atomically.
pub(super) fn save_optim(out: &Path, opt: &AdamW) -> Result<()> {
    let (opt_step, tensors) = opt.state();
    let mut meta = HashMap::new();
    meta.insert("drsc.optim_step".to_string(), opt_step.to_string());
    let bytes = weights::to_bytes(&tensors, &meta, false)?;
    write_atomic(&out.join("last.optim.safetensors"), &bytes)
}

/// Restores the AdamW state and the sampler position saved with `st` in `out`.
pub(super) fn restore_optim_and_rng(
    out: &Path,
    st: &TrainState,
    opt: &mut AdamW,
    rng: &mut ChaCha8Rng,
    device: Device,
) -> Result<()> {
    let o = WeightsFile::read(&out.join("last.optim.safetensors"))?;
    let opt_step: i64 = o
        .metadata
        .get("drsc.optim_step")
        .and_then(|s| s.parse().ok())
        .unwrap_or(st.step as i64);
    opt.load_state(opt_step, o.tensors, device);
    let pos: u128 = st.rng_word_pos.parse().map_err(|_| {
        Error::InvalidArgument(format!(
            "{}: bad rng_word_pos",
            out.join("state.json").display()
        ))
    })?;
    rng.set_word_pos(pos);
    Ok(())
}

impl Trainer {
    pub(super) fn resume(&mut self) -> Result<()> {
        let sp = self.out.join("state.json");
        let st = read_state(&self.out)?;
        if st.stage != self.cfg.stage.number() || st.seed != self.cfg.seed {
            return Err(Error::InvalidArgument(format!(
                "{} is from stage {} seed {}, the config says stage {} seed {}",
                sp.display(),
                st.stage,
                st.seed,
                self.cfg.stage.number(),
                self.cfg.seed
            )));
        }
        let w = WeightsFile::read(&self.out.join("last.safetensors"))?;
        let cfg = w.resolve_config(None)?;
        if cfg != self.model.net.config() {
            self.model = Net::new(cfg, self.device);
        }
        w.apply(&self.model.vs)?;
        if let (Some(t), true) = (&self.teacher, self.cfg.distill.momentum < 1.0) {
            WeightsFile::read(&self.out.join("last.teacher.safetensors"))?.apply(&t.vs)?;
        }
        restore_optim_and_rng(&self.out, &st, &mut self.opt, &mut self.rng, self.device)?;
        self.step = st.step;
        self.best_psnr = st.best_psnr;
        tracing::info!(step = self.step, "resumed");
        Ok(())
    }

    fn metadata(&self) -> HashMap<String, String> {
        let mut m = weights::config_metadata(&self.model.net.config());
        m.insert("drsc.step".into(), self.step.to_string());
        m.insert("drsc.stage".into(), self.cfg.stage.number().to_string());
        m
    }

    /// Writes `name` (model weights with their config), atomically.
    pub fn save_model(&self, name: &str) -> Result<()> {
        weights::save_var_store(
            &self.model.vs,
            &self.out.join(name),
            &self.metadata(),
            false,
        )
    }

    /// Writes `last.safetensors`, the optimiser state and `state.json` (each atomically; the
    /// state last, so a crash in between leaves the previous consistent triple's state behind
    /// the newer weights at worst).
    pub fn checkpoint(&self) -> Result<()> {
        save_optim(&self.out, &self.opt)?;
        self.save_model("last.safetensors")?;
        if let (Some(t), true) = (&self.teacher, self.cfg.distill.momentum < 1.0) {
            // A momentum teacher changes: keep it for --resume.
            let meta = weights::config_metadata(&t.net.config());
            weights::save_var_store(
                &t.vs,
                &self.out.join("last.teacher.safetensors"),
                &meta,
                false,
            )?;
        }
        let st = TrainState {
            step: self.step,
            stage: self.cfg.stage.number(),
            seed: self.cfg.seed,
            rng_word_pos: self.rng.get_word_pos().to_string(),
            best_psnr: self.best_psnr,
        };
        write_state(&self.out, &st)
    }
}
