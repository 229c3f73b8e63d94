//! The training loop: batches of random patches, one optimiser step each, logs, checkpoints,
//! validation and exact resumption.
//!
//! Files in the output folder:
//! * `log.jsonl`: one JSON object per logged step (`step`, `stage`, every loss term, `lr`,
//!   `grad_norm`, `secs`) and per validation (`valid_psnr`/`valid_ssim` or `valid_loss`);
//! * `last.safetensors`: the model (config in the metadata), written atomically every
//!   `checkpoint_every` steps and at the end, with `last.optim.safetensors` (AdamW moments) and
//!   `state.json` (step, sampler RNG position, best score);
//! * `best.safetensors`: the model with the best validation PSNR (GT data only);
//! * `config.toml`: the configuration the run uses.

use super::config::{Stage, TrainConfig, TrainPrecision, WarmupStart};
use super::distill;
use super::losses::StructureLoss;
use super::objective::{Batch, LossTerms, Objective};
use super::optim::{clip_grad_norm, cosine_lr, zero_grad, AdamW};
use super::pseudo::PseudoTargets;
use super::warmup::{self, FlowTargets, WarmupTargets};
use crate::data::patches::{patch_at, random_patch};
use crate::data::readers::{self, Dataset};
use crate::eval::score_frames;
use crate::flow::classical::Classical;
use crate::flow::pwc::Pwc;
use crate::flow::{FlowEstimator, FlowKind};
use crate::infer::{correct_all, Model, NetworkCorrector};
use crate::net::Drsc;
use crate::pair::{bgr_to_rgb, RsPair};
use crate::schedule::Schedule;
use crate::weights::{write_atomic, WeightsFile};
use crate::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{nn, Device, Tensor};

/// One logged step.
#[derive(Debug, Clone, Serialize)]
pub struct StepLog {
    pub step: u64,
    pub stage: u8,
    #[serde(flatten)]
    pub losses: BTreeMap<String, f64>,
    pub grad_norm: f64,
    pub lr: f64,
    /// Wall time of this step.
    pub secs: f64,
}

/// One validation.
#[derive(Debug, Clone, Serialize)]
pub struct ValidLog {
    pub step: u64,
    pub stage: u8,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub valid_psnr: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub valid_ssim: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub valid_loss: Option<f64>,
    pub samples: usize,
}

/// The flow estimator a config asks for.
pub fn flow_estimator(cfg: &TrainConfig, device: Device) -> Result<Box<dyn FlowEstimator>> {
    Ok(match cfg.flow.estimator {
        FlowKind::Classical => Box::new(Classical::default()),
        FlowKind::Pwc => {
            let path = cfg.flow.pwc_weights.as_ref().ok_or_else(|| {
                Error::InvalidArgument("flow.estimator = \"pwc\" needs flow.pwc_weights".into())
            })?;
            Box::new(Pwc::load(path, device)?.1)
        }
    })
}

/// Appends `line` as one JSON line to `path` (a run's `log.jsonl`).
pub(super) fn append_jsonl(path: &Path, line: &impl Serialize) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    let text = serde_json::to_string(line).map_err(|e| Error::Internal(e.to_string()))?;
    writeln!(f, "{text}").map_err(|e| Error::io(path, e))
}

/// A network and its var store.
#[derive(Debug)]
pub struct Net {
    pub vs: nn::VarStore,
    pub net: Drsc,
}

impl Net {
    pub(super) fn new(cfg: crate::net::NetConfig, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let net = Drsc::new(&vs.root(), cfg);
        Self { vs, net }
    }

    fn params(&self) -> BTreeMap<String, Tensor> {
        self.vs.variables().into_iter().collect()
    }
}

/// The trainer. See the module docs for the files it writes.
#[derive(Debug)]
pub struct Trainer {
    pub cfg: TrainConfig,
    pub(super) out: PathBuf,
    pub(super) device: Device,
    pub model: Net,
    pub(super) teacher: Option<Net>,
    pub(super) obj: Objective,
    pub(super) opt: AdamW,
    pub(super) rng: ChaCha8Rng,
    pub step: u64,
    pub(super) best_psnr: Option<f64>,
    pub(super) train: Dataset,
    pub(super) valid: Option<Dataset>,
    pub(super) cache: HashMap<usize, Tensor>,
    /// Stage-1 pseudo-targets (`[pseudo] weight > 0`).
    pub(super) pseudo: Option<PseudoTargets>,
    /// The warm-up's flow targets (`stage = "warmup"`).
    pub(super) warmup: Option<FlowTargets>,
}

/// What a batch is compared with besides its own inputs.
#[derive(Debug)]
pub enum Targets {
    /// The published objectives (stage 1 without pseudo-targets, stage 2).
    None,
    /// Stage-1 pseudo-targets `[B, 9, P, P]`.
    Pseudo(Tensor),
    /// The warm-up's GT frames and flow targets.
    Warmup(WarmupTargets),
}

fn find_data(root: &Path) -> Result<(Dataset, Option<Dataset>)> {
    match readers::open_split(root, "train") {
        Some(train) => {
            let valid = readers::open_split(root, "valid").transpose()?;
            Ok((train?, valid))
        }
        None => Ok((readers::open(root)?, None)),
    }
}

impl Trainer {
    /// Sets up a run in `out` (created). With `resume`, continues from `out/last.safetensors`,
    /// `out/last.optim.safetensors` and `out/state.json` exactly.
    pub fn new(cfg: TrainConfig, out: &Path, resume: bool) -> Result<Self> {
        cfg.validate()?;
        if let Some(t) = cfg.threads {
            tch::set_num_threads(t.max(1) as i32);
        }
        let device = cfg.device.resolve()?;
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        let (train, mut valid) = find_data(&cfg.data.path)?;
        if let Some(v) = &valid {
            let mut v = v.first_sequence();
            if cfg.validate_samples > 0 {
                v.samples.truncate(cfg.validate_samples);
            }
            valid = Some(v);
        }
        tch::manual_seed(cfg.seed as i64);
        let mut model = Net::new(cfg.preset.config(), device);
        // Seeded per-parameter streams, independent of libtorch's global generator (which any
        // other thread of the process may draw from).
        crate::init::fill_seeded(&model.vs, cfg.seed, crate::net::param_kind);
        if cfg.stage == Stage::Warmup && cfg.warmup.start == WarmupStart::Blend {
            warmup::start_as_blend(&model.vs);
        }
        if cfg.stage == Stage::Warmup && !cfg.warmup.flows_only() && !train.has_gt() {
            return Err(Error::InvalidArgument(format!(
                "stage \"warmup\" trains on GT frames, and {} has pairs without them (use data \
                 from drsc synth, set warmup.frames and warmup.census to 0 for a flow-only \
                 warm-up, or start at stage 1)",
                cfg.data.path.display()
            )));
        }
        let init_stage = matches!(cfg.stage, Stage::Warmup | Stage::One);
        if let (Some(path), true, false) = (&cfg.init, init_stage, resume) {
            let w = WeightsFile::read(path)?;
            let icfg = w.resolve_config(Some(cfg.preset))?;
            model = Net::new(icfg, device);
            w.apply(&model.vs)?;
            tracing::info!(init = %path.display(), "starting from weights");
        }
        let mut teacher = None;
        if cfg.stage == Stage::Two {
            let path =
                cfg.distill.teacher.as_ref().ok_or_else(|| {
                    Error::InvalidArgument("stage 2 needs distill.teacher".into())
                })?;
            let w = WeightsFile::read(path)?;
            let tcfg = w.resolve_config(Some(cfg.preset))?;
            let mut t = Net::new(tcfg, device);
            w.apply(&t.vs)?;
            t.vs.freeze();
            if !resume {
                model = Net::new(tcfg, device);
                w.apply(&model.vs)?;
            }
            teacher = Some(t);
        }
        let mut weights = cfg.loss;
        let pseudo = (cfg.stage == Stage::One && cfg.pseudo.weight > 0.0).then(|| {
            // The pseudo-targets enter through the distillation terms, scaled.
            weights.distill_charbonnier *= cfg.pseudo.weight;
            weights.distill_perceptual *= cfg.pseudo.weight;
            PseudoTargets::new(cfg.pseudo.max_side)
        });
        let warmup = (cfg.stage == Stage::Warmup).then(|| FlowTargets::new(cfg.warmup.max_side));
        let obj = Objective {
            flow: flow_estimator(&cfg, device)?,
            structure: StructureLoss::new(cfg.vgg_weights.as_deref(), device)?,
            weights,
        };
        let mut t = Self {
            opt: AdamW::new(cfg.optim.adamw),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            out: out.to_path_buf(),
            device,
            model,
            teacher,
            obj,
            step: 0,
            best_psnr: None,
            train,
            valid,
            cache: HashMap::new(),
            pseudo,
            warmup,
        };
        if resume {
            t.resume()?;
        }
        let text = toml::to_string_pretty(&t.cfg)
            .map_err(|e| Error::InvalidArgument(format!("cannot write config: {e}")))?;
        write_atomic(&t.out.join("config.toml"), text.as_bytes())?;
        tracing::info!(
            stage = t.cfg.stage.number(),
            preset = %t.cfg.preset,
            train_pairs = t.train.len(),
            valid_pairs = t.valid.as_ref().map_or(0, |v| v.len()),
            flow = t.obj.flow.name(),
            structure = t.obj.structure.name(),
            device = %crate::device::device_name(device),
            "training set up"
        );
        Ok(t)
    }

    /// The full-frame pair of training sample `i` (`[2, 3, H, W]` BGR, on the device).
    fn frames(&mut self, i: usize) -> Result<Tensor> {
        if let Some(t) = self.cache.get(&i) {
            return Ok(t.shallow_clone());
        }
        let x = readers::load(&self.train.samples[i], false)?
            .x
            .to_device(self.device);
        if self.cfg.data.cache {
            self.cache.insert(i, x.shallow_clone());
        }
        Ok(x)
    }

    /// Draws one batch of random patches (sample uniformly with replacement, then `m`, `top`,
    /// `left`).
    pub fn sample_batch(&mut self) -> Result<Batch> {
        Ok(self.sample_batch_with_targets()?.0)
    }

    /// [`Trainer::sample_batch`] with the targets of the configured objective: pseudo-targets,
    /// or the warm-up's GT frames (grid indices 0, m, 8 of each patch) and flow targets.
    pub fn sample_batch_with_targets(&mut self) -> Result<(Batch, Targets)> {
        let (mut xs, mut es, mut ps, mut ts, mut fs) = (vec![], vec![], vec![], vec![], vec![]);
        for _ in 0..self.cfg.data.batch {
            let i = self.rng.gen_range(0..self.train.len());
            let x = self.frames(i)?;
            let p = random_patch(&x, self.cfg.data.patch, &mut self.rng)?;
            if let Some(pt) = self.pseudo.as_mut() {
                ts.push(pt.targets(i, &x, &p)?);
            }
            if let Some(ft) = self.warmup.as_mut() {
                fs.push(ft.targets(i, &x, &p));
            }
            // The flow-only warm-up reads no GT.
            if self.warmup.is_some() && !self.cfg.warmup.flows_only() {
                let s = x.size();
                let side = self.cfg.data.patch as i64;
                let gt = readers::load_gt_frames(&self.train.samples[i], &p.slots(), (s[3], s[2]))?
                    .narrow(2, p.top as i64, side)
                    .narrow(3, p.left as i64, side)
                    .reshape([9, side, side]);
                ts.push(gt);
            }
            xs.push(p.x);
            es.push(p.enc);
            ps.push(p.prior);
        }
        let stack = |v: &[Tensor]| Tensor::stack(v, 0).to_device(self.device);
        let targets = match (ts.is_empty(), fs.is_empty()) {
            (true, true) => Targets::None,
            (false, true) => Targets::Pseudo(stack(&ts)),
            (_, false) => Targets::Warmup(WarmupTargets {
                frames: (!ts.is_empty()).then(|| stack(&ts)),
                flows: stack(&fs),
            }),
        };
        Ok((
            Batch {
                x: Tensor::stack(&xs, 0),
                enc: Tensor::stack(&es, 0).to_device(self.device),
                prior: Tensor::stack(&ps, 0).to_device(self.device),
            },
            targets,
        ))
    }

    /// The loss terms on `b` (stage 2: teacher targets and the student crop included; stage 1:
    /// the pseudo-targets when given).
    pub fn losses(&self, b: &Batch) -> LossTerms {
        self.losses_with(b, &Targets::None)
    }

    /// The loss terms on `b` against `targets` (the warm-up's, or stage-1 pseudo-targets).
    pub fn losses_with(&self, b: &Batch, targets: &Targets) -> LossTerms {
        let run = || match (&self.teacher, self.cfg.stage, targets) {
            (_, Stage::Warmup, Targets::Warmup(t)) => {
                warmup::step(&self.model.net, b, t, &self.cfg.warmup, &self.obj.structure)
            }
            (Some(t), Stage::Two, _) => {
                distill::step(
                    &self.obj,
                    &self.model.net,
                    &t.net,
                    b,
                    self.cfg.distill.crop as i64,
                )
                .losses
            }
            (_, _, Targets::Pseudo(p)) => self.obj.step(&self.model.net, b, Some(p)).losses,
            _ => self.obj.step(&self.model.net, b, None).losses,
        };
        let bf16 = self.cfg.precision == TrainPrecision::Bf16 && self.device.is_cuda();
        if bf16 {
            tch::autocast(true, run)
        } else {
            run()
        }
    }

    /// One optimiser step; returns its log entry.
    pub fn train_step(&mut self) -> Result<StepLog> {
        let t0 = Instant::now();
        self.step += 1;
        let o = &self.cfg.optim;
        let lr = cosine_lr(o.lr, o.eta_min, o.period, self.step);
        let (b, targets) = self.sample_batch_with_targets()?;
        let params = self.model.params();
        zero_grad(&params);
        let l = self.losses_with(&b, &targets);
        l.total.backward();
        let gn = clip_grad_norm(&params, self.cfg.optim.clip);
        self.opt.step(&params, lr);
        if let (Some(t), Stage::Two) = (&self.teacher, self.cfg.stage) {
            distill::momentum_update(&t.vs, &self.model.vs, self.cfg.distill.momentum);
        }
        let losses = l
            .values()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        Ok(StepLog {
            step: self.step,
            stage: self.cfg.stage.number(),
            losses,
            grad_norm: gn,
            lr,
            secs: t0.elapsed().as_secs_f64(),
        })
    }

    /// Validation: PSNR/SSIM (border 1, as the original's training-time validation) of the N = 9
    /// frames when the valid data has GT, else the mean self-supervised loss on central patches
    /// at `m = 4`.
    pub fn validate(&mut self) -> Result<Option<ValidLog>> {
        let Some(v) = self.valid.clone() else {
            return Ok(None);
        };
        let stage = self.cfg.stage.number();
        if v.has_gt() {
            let sched = Schedule::uniform(9)?;
            // The served path (padding, batching, assembly) on a snapshot of the weights.
            let snapshot = Model::snapshot(&self.model.vs, self.model.net.config(), "training")?;
            let corrector = NetworkCorrector::new(snapshot).with_max_batch(7);
            let (mut p, mut s) = (0.0, 0.0);
            for smp in &v.samples {
                let l = readers::load(smp, true)?;
                let gt = l.gs.ok_or_else(|| {
                    Error::InvalidArgument(format!("{}: missing GT frames", smp.t2b.display()))
                })?;
                let pair = RsPair::from_bgr(&l.x)?;
                let pred = correct_all(&corrector, &pair, &sched)?.to_device(Device::Cpu);
                let (a, b) = score_frames(&pred, &bgr_to_rgb(&gt, 1), 1);
                p += a;
                s += b;
            }
            let n = v.len() as f64;
            Ok(Some(ValidLog {
                step: self.step,
                stage,
                valid_psnr: Some(p / n),
                valid_ssim: Some(s / n),
                valid_loss: None,
                samples: v.len(),
            }))
        } else {
            let size = self.cfg.data.patch;
            let mut total = 0.0;
            let mut used = 0usize;
            for smp in &v.samples {
                let x = readers::load(smp, false)?.x.to_device(self.device);
                let sz = x.size();
                let (h, w) = (sz[2] as usize, sz[3] as usize);
                if h < size || w < size {
                    continue;
                }
                used += 1;
                let p = patch_at(&x, size, 4, (h - size) / 2, (w - size) / 2);
                let b = Batch {
                    x: p.x.unsqueeze(0),
                    enc: p.enc.unsqueeze(0),
                    prior: p.prior.unsqueeze(0),
                };
                let l = tch::no_grad(|| self.losses(&b));
                total += f64::try_from(l.total).unwrap_or(f64::NAN);
            }
            if used == 0 {
                return Err(Error::InvalidArgument(format!(
                    "{}: every validation pair is smaller than the {size}-px patch, so there is \
                     nothing to validate on (use larger pairs or a smaller data.patch)",
                    v.root.display()
                )));
            }
            if used < v.len() {
                tracing::warn!(
                    skipped = v.len() - used,
                    "validation pairs smaller than the patch were skipped"
                );
            }
            Ok(Some(ValidLog {
                step: self.step,
                stage,
                valid_psnr: None,
                valid_ssim: None,
                valid_loss: Some(total / used as f64),
                samples: used,
            }))
        }
    }

    fn append_log(&self, line: &impl Serialize) -> Result<()> {
        append_jsonl(&self.out.join("log.jsonl"), line)
    }

    /// Trains until `cfg.steps` (or `max_steps` more steps, whichever is first), logging,
    /// validating and checkpointing on the way. `on_step` sees every step (progress bars).
    pub fn run(&mut self, max_steps: Option<u64>, mut on_step: impl FnMut(&StepLog)) -> Result<()> {
        let end = max_steps.map_or(self.cfg.steps, |m| (self.step + m).min(self.cfg.steps));
        while self.step < end {
            let log = self.train_step()?;
            if !log.losses.get("total").is_some_and(|v| v.is_finite()) {
                return Err(Error::Internal(format!(
                    "step {}: the loss is not finite ({:?}); lower optim.lr",
                    log.step, log.losses
                )));
            }
            if self.step % self.cfg.log_every.max(1) == 0 || self.step == end {
                self.append_log(&log)?;
            }
            on_step(&log);
            let ve = self.cfg.validate_every;
            if ve > 0 && (self.step % ve == 0 || self.step == end) {
                if let Some(v) = self.validate()? {
                    tracing::info!(step = self.step, psnr = ?v.valid_psnr, ssim = ?v.valid_ssim, loss = ?v.valid_loss, "validation");
                    self.append_log(&v)?;
                    if let Some(p) = v.valid_psnr {
                        if self.best_psnr.is_none_or(|b| p > b) {
                            self.best_psnr = Some(p);
                            self.save_model("best.safetensors")?;
                        }
                    }
                }
            }
            if self.step % self.cfg.checkpoint_every.max(1) == 0 || self.step == end {
                self.checkpoint()?;
            }
        }
        Ok(())
    }
}
