//! Training the geometry-guided corrector ([`crate::guided`]): `corrector = "guided"` in a
//! training config.
//!
//! Every step draws `data.batch` whole pairs (sampled uniformly with replacement), estimates
//! their geometric velocities (no gradient: the geometric corrector is fixed), runs the motion
//! network, and scores
//! * **supervised**: `guided.times` frames at distinct GT times k/8 against the GT frames
//!   (Charbonnier + `guided.census` × census), or
//! * **self-supervised**: each RS image against its re-rendering from the other view through the
//!   corrected motion ([`GuidedModel::cross_view`]; no GT read, what a rig owner trains on).
//!
//! Pairs of different sizes may share a step (each is its own forward pass; gradients add up).
//! Files in `--out`, written atomically: `last.safetensors` (the model), `last.optim.safetensors`,
//! `state.json`, `best.safetensors` (best validation PSNR, GT data), `log.jsonl`, `config.toml`.

use super::checkpoint::{read_state, restore_optim_and_rng, save_optim, write_state, TrainState};
use super::config::{GuidedObjective, TrainConfig};
use super::losses::census;
use super::optim::{clip_grad_norm, cosine_lr, zero_grad, AdamW};
use super::trainer::{append_jsonl, StepLog, ValidLog};
use crate::data::readers::{self, Dataset, Sample};
use crate::eval::score_frames;
use crate::geometric::GeometricCorrector;
use crate::guided::GuidedModel;
use crate::infer::{correct_all, Correct, GuidedCorrector};
use crate::pair::{bgr_to_rgb, RsPair};
use crate::schedule::Schedule;
use crate::weights::{self, write_atomic, WeightsFile};
use crate::{Error, Result};
use rand::seq::index::sample as sample_indices;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// `ε` of the Charbonnier term, inside the square root: quadratic below ~0.01 (2.5 gray
/// levels), so the many pixels the geometric corrector already gets right (errors at the level
/// of 8-bit rounding) add no sign noise to the gradient, and L1 above.
const CHARBONNIER_EPS: f64 = 1e-4;

/// Side of the census term's crop.
const CENSUS_CROP: i64 = 96;

/// Stage number written to logs and `state.json` for guided runs (1 and 2 are SelfDRSC's).
const STAGE: u8 = 10;

/// The guided trainer.
#[derive(Debug)]
pub struct GuidedTrainer {
    pub cfg: TrainConfig,
    out: PathBuf,
    pub model: GuidedModel,
    geometric: GeometricCorrector,
    opt: AdamW,
    rng: ChaCha8Rng,
    pub step: u64,
    best_psnr: Option<f64>,
    train: Dataset,
    valid: Option<Dataset>,
    /// `data.cache`: decoded pairs (8-bit) and their geometric velocities (f16), by index.
    cache: HashMap<usize, Cached>,
}

/// A cached training pair: `[2, 3, H, W]` u8 views, `[9, 3, H, W]` u8 GT (when read), both
/// velocity fields in f16.
#[derive(Debug)]
struct Cached {
    views: Tensor,
    gt: Option<Tensor>,
    v_t2b: Tensor,
    v_b2t: Tensor,
}

fn to_u8(x: &Tensor) -> Tensor {
    (x * 255.0).round().clamp(0.0, 255.0).to_kind(Kind::Uint8)
}

fn from_u8(x: &Tensor) -> Tensor {
    x.to_kind(Kind::Float) / 255.0
}

/// A training pair, RGB `[1, 3, H, W]`, with its GT `[9, 3, H, W]` when read.
struct Loaded {
    a: Tensor,
    b: Tensor,
    gt: Option<Tensor>,
}

fn load(s: &Sample, with_gt: bool) -> Result<Loaded> {
    let l = readers::load(s, with_gt)?;
    let x = bgr_to_rgb(&l.x, 1);
    let gt = match (with_gt, l.gs) {
        (true, Some(g)) => Some(bgr_to_rgb(&g, 1)),
        (true, None) => {
            return Err(Error::InvalidArgument(format!(
                "{}: no GT frames (GS/) for this pair; the supervised objective needs `drsc \
                 synth` data, use guided.objective = \"self-supervised\" for real pairs",
                s.t2b.display()
            )))
        }
        _ => None,
    };
    let (h, w) = (x.size()[2] as usize, x.size()[3] as usize);
    crate::pair::check_size(h, w)
        .map_err(|e| Error::InvalidImage(format!("{}: {e}", s.t2b.display())))?;
    Ok(Loaded {
        a: x.get(0).unsqueeze(0),
        b: x.get(1).unsqueeze(0),
        gt,
    })
}

/// `x` without a `border`-pixel frame (the whole image when it is too small).
fn inner(x: &Tensor, border: i64) -> Tensor {
    let s = x.size();
    let (h, w) = (s[2], s[3]);
    if border == 0 || h <= 4 * border || w <= 4 * border {
        return x.shallow_clone();
    }
    x.narrow(2, border, h - 2 * border)
        .narrow(3, border, w - 2 * border)
}

impl GuidedTrainer {
    /// Sets up a run in `out` (created); `resume` continues it exactly.
    pub fn new(cfg: TrainConfig, out: &Path, resume: bool) -> Result<Self> {
        cfg.validate()?;
        crate::alloc::keep_freed_memory();
        if let Some(t) = cfg.threads {
            tch::set_num_threads(t.max(1) as i32);
        }
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        let (train, valid) = match readers::open_split(&cfg.data.path, "train") {
            Some(t) => (
                t?,
                readers::open_split(&cfg.data.path, "valid").transpose()?,
            ),
            None => (readers::open(&cfg.data.path)?, None),
        };
        if train.is_empty() {
            return Err(Error::InvalidArgument(format!(
                "{}: no training pairs found",
                cfg.data.path.display()
            )));
        }
        let supervised = cfg.guided.objective == GuidedObjective::Supervised;
        if supervised && !train.has_gt() {
            return Err(Error::InvalidArgument(format!(
                "{}: the supervised objective needs GT frames (GS/) for every pair; use \
                 guided.objective = \"self-supervised\" for pairs without GT",
                cfg.data.path.display()
            )));
        }
        // Validation pairs spread over the whole split (camera-only and object sequences
        // alike), not only its first sequence.
        let valid = valid.filter(Dataset::has_gt).map(|mut v| {
            let n = v.samples.len();
            let k = if cfg.validate_samples == 0 {
                n
            } else {
                cfg.validate_samples.min(n)
            };
            v.samples = (0..k)
                .map(|i| v.samples[i * n / k.max(1)].clone())
                .collect();
            v
        });
        let mut model = GuidedModel::seeded(cfg.guided.model, cfg.seed, Device::Cpu);
        if let (Some(path), false) = (&cfg.init, resume) {
            let w = WeightsFile::read(path)?;
            model = GuidedModel::new(
                GuidedModel::config_of(&w)?.ok_or_else(|| Error::Weights {
                    path: path.display().to_string(),
                    problems: "init: not a guided model".into(),
                })?,
                Device::Cpu,
            );
            w.apply(&model.vs)?;
            tracing::info!(init = %path.display(), "starting from weights");
        }
        let mut t = Self {
            geometric: GeometricCorrector { params: model.geo },
            opt: AdamW::new(cfg.optim.adamw),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            out: out.to_path_buf(),
            model,
            step: 0,
            best_psnr: None,
            train,
            valid,
            cache: HashMap::new(),
        };
        if resume {
            t.resume()?;
        }
        let text = toml::to_string_pretty(&t.cfg)
            .map_err(|e| Error::InvalidArgument(format!("cannot write config: {e}")))?;
        write_atomic(&t.out.join("config.toml"), text.as_bytes())?;
        tracing::info!(
            objective = ?t.cfg.guided.objective,
            parameters = t.model.parameters(),
            train_pairs = t.train.len(),
            valid_pairs = t.valid.as_ref().map_or(0, |v| v.len()),
            "guided training set up"
        );
        Ok(t)
    }

    fn params(&self) -> BTreeMap<String, Tensor> {
        self.model.vs.variables().into_iter().collect()
    }

    /// The loss of one pair: `(total, charbonnier, census)`.
    fn pair_loss(&mut self, i: usize) -> Result<(Tensor, f64, f64)> {
        let g = self.cfg.guided.clone();
        let supervised = g.objective == GuidedObjective::Supervised;
        let (l, va, vb) = self.pair_data(i, supervised)?;
        let s = self.model.pair(&l.a, &l.b, &va, &vb);
        let (pred, target) = match (&l.gt, supervised) {
            (Some(gt), true) => {
                let n = gt.size()[0] as usize;
                let ks: Vec<i64> = sample_indices(&mut self.rng, n, g.times.min(n))
                    .into_iter()
                    .map(|k| k as i64)
                    .collect();
                let t: Vec<f32> = ks.iter().map(|&k| k as f32 / (n - 1) as f32).collect();
                let pred = self.model.frames_tensor(&s, &Tensor::from_slice(&t));
                (pred, gt.index_select(0, &Tensor::from_slice(&ks)))
            }
            _ => {
                let (a_hat, b_hat) = self.model.cross_view(&s);
                (
                    Tensor::cat(&[a_hat, b_hat], 0),
                    Tensor::cat(&[&l.a, &l.b], 0),
                )
            }
        };
        let (p, y) = (inner(&pred, g.border), inner(&target, g.border));
        let d = &p - &y;
        let c = (&d * &d + CHARBONNIER_EPS).sqrt().mean(Kind::Float);
        // The census term on a random crop (its 49-channel transform is the costly part);
        // census reads BGR luma.
        let (pc, yc) = self.crop_pair(&p, &y, CENSUS_CROP);
        let z = census(&pc.flip([1]), &yc.flip([1]));
        let total = &c + &z * g.census;
        Ok((
            total,
            f64::try_from(&c).unwrap_or(f64::NAN),
            f64::try_from(&z).unwrap_or(f64::NAN),
        ))
    }

    /// The same random `side`-px crop of `p` and `y` `[N, 3, H, W]` (whole when smaller).
    fn crop_pair(&mut self, p: &Tensor, y: &Tensor, side: i64) -> (Tensor, Tensor) {
        let s = p.size();
        let (h, w) = (s[2], s[3]);
        if h <= side || w <= side {
            return (p.shallow_clone(), y.shallow_clone());
        }
        let top = self.rng.gen_range(0..=h - side);
        let left = self.rng.gen_range(0..=w - side);
        let c = |x: &Tensor| x.narrow(2, top, side).narrow(3, left, side);
        (c(p), c(y))
    }

    /// Pair `i` (RGB, GT when `with_gt`) and its geometric velocities, from the cache when
    /// `data.cache` is on.
    fn pair_data(&mut self, i: usize, with_gt: bool) -> Result<(Loaded, Tensor, Tensor)> {
        if let Some(c) = self.cache.get(&i) {
            let views = from_u8(&c.views);
            let l = Loaded {
                a: views.get(0).unsqueeze(0),
                b: views.get(1).unsqueeze(0),
                gt: c.gt.as_ref().map(from_u8),
            };
            return Ok((
                l,
                c.v_t2b.to_kind(Kind::Float),
                c.v_b2t.to_kind(Kind::Float),
            ));
        }
        let smp = self.train.samples[i].clone();
        let l = load(&smp, with_gt)?;
        let v = self.geometric.velocities(&l.a, &l.b);
        if !self.cfg.data.cache {
            return Ok((l, v.t2b, v.b2t));
        }
        self.cache.insert(
            i,
            Cached {
                views: to_u8(&Tensor::cat(&[&l.a, &l.b], 0)),
                gt: l.gt.as_ref().map(to_u8),
                v_t2b: v.t2b.to_kind(Kind::Half),
                v_b2t: v.b2t.to_kind(Kind::Half),
            },
        );
        // What later draws of this pair will see (rounded), so a run does not depend on when
        // its pairs were first drawn (and `--resume`, with an empty cache, repeats it).
        self.pair_data(i, with_gt)
    }

    /// One optimiser step.
    pub fn train_step(&mut self) -> Result<StepLog> {
        let t0 = Instant::now();
        self.step += 1;
        let o = self.cfg.optim.clone();
        let lr = cosine_lr(o.lr, o.eta_min, o.period, self.step);
        let params = self.params();
        zero_grad(&params);
        let n = self.cfg.data.batch;
        let (mut total, mut ch, mut ce) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let i = self.rng.gen_range(0..self.train.len());
            let (loss, c, z) = self.pair_loss(i)?;
            let loss = loss / n as f64;
            let v = f64::try_from(&loss).unwrap_or(f64::NAN);
            if !v.is_finite() {
                return Err(Error::Internal(format!(
                    "step {}: the loss is not finite on {} ({v}); lower optim.lr",
                    self.step,
                    self.train.samples[i].t2b.display()
                )));
            }
            loss.backward();
            total += v;
            ch += c / n as f64;
            ce += z / n as f64;
        }
        let gn = clip_grad_norm(&params, o.clip);
        self.opt.step(&params, lr);
        let losses = [("total", total), ("charbonnier", ch), ("census", ce)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        Ok(StepLog {
            step: self.step,
            stage: STAGE,
            losses,
            grad_norm: gn,
            lr,
            secs: t0.elapsed().as_secs_f64(),
        })
    }

    /// A frozen copy of the current weights behind the served correction path.
    pub fn snapshot(&self) -> Result<GuidedCorrector> {
        let mut m = GuidedModel::new(self.model.cfg, Device::Cpu);
        m.vs.copy(&self.model.vs)?;
        m.vs.freeze();
        Ok(GuidedCorrector::new(m, "training"))
    }

    /// PSNR/SSIM (border 1) of the 9 frames of the validation pairs, through the served path.
    pub fn validate(&mut self) -> Result<Option<ValidLog>> {
        let Some(v) = self.valid.clone() else {
            return Ok(None);
        };
        let c = self.snapshot()?;
        let sched = Schedule::uniform(9)?;
        let (mut p, mut s) = (0.0, 0.0);
        for smp in &v.samples {
            let l = readers::load(smp, true)?;
            let gt = l.gs.ok_or_else(|| {
                Error::InvalidArgument(format!("{}: missing GT frames", smp.t2b.display()))
            })?;
            let pair = RsPair::from_bgr(&l.x)?;
            let pred = correct_all(&c as &dyn Correct, &pair, &sched)?;
            let (a, b) = score_frames(&pred, &bgr_to_rgb(&gt, 1), 1);
            p += a;
            s += b;
        }
        let n = v.len().max(1) as f64;
        Ok(Some(ValidLog {
            step: self.step,
            stage: STAGE,
            valid_psnr: Some(p / n),
            valid_ssim: Some(s / n),
            valid_loss: None,
            samples: v.len(),
        }))
    }

    fn metadata(&self) -> HashMap<String, String> {
        let mut m = self.model.metadata();
        m.insert("drsc.step".into(), self.step.to_string());
        m.insert(
            "drsc.objective".into(),
            format!("{:?}", self.cfg.guided.objective).to_lowercase(),
        );
        m
    }

    /// Writes `name` (the model), atomically.
    pub fn save_model(&self, name: &str) -> Result<()> {
        weights::save_var_store(
            &self.model.vs,
            &self.out.join(name),
            &self.metadata(),
            false,
        )
    }

    fn checkpoint(&self) -> Result<()> {
        save_optim(&self.out, &self.opt)?;
        self.save_model("last.safetensors")?;
        let st = TrainState {
            step: self.step,
            stage: STAGE,
            seed: self.cfg.seed,
            rng_word_pos: self.rng.get_word_pos().to_string(),
            best_psnr: self.best_psnr,
        };
        write_state(&self.out, &st)
    }

    fn resume(&mut self) -> Result<()> {
        let sp = self.out.join("state.json");
        let st = read_state(&self.out)?;
        if st.stage != STAGE || st.seed != self.cfg.seed {
            return Err(Error::InvalidArgument(format!(
                "{} is not from a guided run with seed {}",
                sp.display(),
                self.cfg.seed
            )));
        }
        let w = WeightsFile::read(&self.out.join("last.safetensors"))?;
        if let Some(cfg) = GuidedModel::config_of(&w)? {
            if cfg != self.model.cfg {
                self.model = GuidedModel::new(cfg, Device::Cpu);
            }
        }
        w.apply(&self.model.vs)?;
        restore_optim_and_rng(&self.out, &st, &mut self.opt, &mut self.rng, Device::Cpu)?;
        self.step = st.step;
        self.best_psnr = st.best_psnr;
        tracing::info!(step = self.step, "resumed");
        Ok(())
    }

    fn append_log(&self, line: &impl Serialize) -> Result<()> {
        append_jsonl(&self.out.join("log.jsonl"), line)
    }

    /// Trains until `cfg.steps` (or `max_steps` more), logging, validating and checkpointing.
    pub fn run(&mut self, max_steps: Option<u64>, mut on_step: impl FnMut(&StepLog)) -> Result<()> {
        let end = max_steps.map_or(self.cfg.steps, |m| (self.step + m).min(self.cfg.steps));
        if self.step == 0 && self.cfg.validate_every > 0 {
            // The starting point (the geometric corrector's score for a fresh model).
            if let Some(v) = self.validate()? {
                self.append_log(&v)?;
                self.best_psnr = v.valid_psnr;
                self.save_model("best.safetensors")?;
            }
        }
        while self.step < end {
            let log = self.train_step()?;
            if self.step % self.cfg.log_every.max(1) == 0 || self.step == end {
                self.append_log(&log)?;
            }
            on_step(&log);
            let ve = self.cfg.validate_every;
            if ve > 0 && (self.step % ve == 0 || self.step == end) {
                if let Some(v) = self.validate()? {
                    tracing::info!(step = self.step, psnr = ?v.valid_psnr, "validation");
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
