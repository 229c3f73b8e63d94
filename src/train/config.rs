//! The training configuration (TOML), with the original values (SELFDRSC.md §8) as defaults.
//!
//! Every field has a default, so a config names only what it changes; unknown keys are errors
//! (a typo must not silently train with a default).

use super::objective::LossWeights;
use super::optim::AdamWConfig;
use crate::device::DeviceChoice;
use crate::flow::FlowKind;
use crate::net::Preset;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Training stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Stage {
    /// Supervised warm-up on synthetic GT ([`WarmupConfig`]): the GT frames, plus the geometric
    /// corrector's per-view sample offsets as targets of the network's flows. Not part of the
    /// published recipe; it starts stage 1 from motion instead of from the "blend" plateau.
    #[serde(rename = "warmup")]
    Warmup,
    /// Self-supervised BDWarping losses from scratch.
    #[serde(rename = "1")]
    One,
    /// Self-distillation from a stage-1 teacher.
    #[serde(rename = "2")]
    Two,
}

impl Stage {
    pub fn number(self) -> u8 {
        match self {
            Stage::Warmup => 0,
            Stage::One => 1,
            Stage::Two => 2,
        }
    }
}

/// Numeric precision of the training forward/backward pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainPrecision {
    #[default]
    F32,
    /// bf16 autocast on CUDA (master weights and optimiser state stay f32).
    Bf16,
}

/// `[data]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Dataset root: RS-GOPRO with `train/` and `valid/` splits, a folder of sequences, or one
    /// sequence (`--data` overrides it).
    pub path: PathBuf,
    /// Training patch side: 256 in stage 1, 320 in stage 2 (the student then sees P − 2·crop).
    pub patch: usize,
    /// Samples per step (the original: 48 in stage 1, 32 in stage 2, over 8 GPUs).
    pub batch: usize,
    /// Keep decoded frames in memory (for small datasets).
    pub cache: bool,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            path: PathBuf::from("data/rsgopro"),
            patch: 256,
            batch: 48,
            cache: false,
        }
    }
}

/// `[optim]`: AdamW, clipping and the cosine schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    /// Initial learning rate (1e-4 in stage 1, 5e-5 in stage 2).
    pub lr: f64,
    /// Cosine floor (1e-7 in stage 1, 1e-6 in stage 2).
    pub eta_min: f64,
    /// Cosine period `T0` in steps (300000; the original stops before it ends).
    pub period: u64,
    /// Global L2 gradient-norm clip.
    pub clip: f64,
    #[serde(flatten)]
    pub adamw: AdamWConfig,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            eta_min: 1e-7,
            period: 300_000,
            clip: 20.0,
            adamw: AdamWConfig::default(),
        }
    }
}

/// `[flow]`: the frozen flow estimator of the BDWarping losses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlowConfig {
    pub estimator: FlowKind,
    /// PWC-Net weights (safetensors converted from `network-default.pytorch`).
    pub pwc_weights: Option<PathBuf>,
}

impl Default for FlowConfig {
    fn default() -> Self {
        Self {
            estimator: FlowKind::default_estimator(),
            pwc_weights: None,
        }
    }
}

/// `[distill]`: stage 2 only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistillConfig {
    /// The stage-1 checkpoint: teacher and student start from it.
    pub teacher: Option<PathBuf>,
    /// Border `p` cropped from each side for the student (`diff_patch_size / 2` = 32).
    pub crop: usize,
    /// Teacher momentum `c`: `θ_E ← c·θ_E + (1−c)·θ_G` after each step; 1 keeps it frozen (the
    /// published setting).
    pub momentum: f64,
}

impl Default for DistillConfig {
    fn default() -> Self {
        Self {
            teacher: None,
            crop: 32,
            momentum: 1.0,
        }
    }
}

/// `[warmup]`: the supervised warm-up stage (`stage = "warmup"`, data with GT frames).
///
/// Loss = `frames·C(E, G) + census·P(E, G) + flow·Σ_l w_l·|F_l − D|`: `E` the network's three
/// frames, `G` the GT frames at the same grid indices (0, m, 8), `F_l` the four flow estimates
/// (`w` = `levels`, by default 1/8, 1/4, 1/2, 1 from coarse to final), `D` the geometric
/// corrector's sample offsets of each view at the three slot times (the flow from the GS frame
/// to that RS image, computed from the two RS inputs of the full frame), at the flows' half
/// resolution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WarmupConfig {
    /// Weight of the Charbonnier term against the GT frames.
    pub frames: f64,
    /// Weight of the structure (census/perceptual) term against the GT frames.
    pub census: f64,
    /// Weight of the flow term (L1 in half-resolution pixels).
    pub flow: f64,
    /// The geometric corrector estimates its flow at this longer side at most.
    pub max_side: i64,
    /// Weights `w_l` of the four flow estimates `F1..F4` in the flow term (coarse to final).
    pub levels: [f64; 4],
    /// How a fresh network starts (ignored with `init` or `--resume`).
    pub start: WarmupStart,
    /// Flow-only warm-up: run (and train) the flow net's first `blocks` blocks only (1..=4);
    /// the levels past them must weigh 0.
    pub blocks: usize,
}

impl Default for WarmupConfig {
    fn default() -> Self {
        Self {
            frames: 1.0,
            census: 0.1,
            flow: 0.05,
            max_side: 256,
            levels: [0.125, 0.25, 0.5, 1.0],
            start: WarmupStart::Random,
            blocks: 4,
        }
    }
}

impl WarmupConfig {
    /// With no frame terms the step runs the flow net alone (no context or fusion net).
    pub fn flows_only(&self) -> bool {
        self.frames == 0.0 && self.census == 0.0
    }
}

/// `warmup.start`: the weights a fresh warm-up starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WarmupStart {
    /// PyTorch's default initialisation everywhere (seeded).
    Random,
    /// The same, except that the flow blocks' output layers and the fusion net's last layer
    /// are scaled by 1e-3 and the 1×1 flow convs are identities: the untrained network returns
    /// the mean of the two RS images at every slot, with near-zero flows, and each flow block
    /// learns a residual (see [`crate::train::warmup::start_as_blend`]).
    Blend,
}

/// `[pseudo]`: pseudo-targets from the training-free geometric corrector. No ground truth is
/// involved: the targets are computed from the two RS inputs alone, so training stays
/// self-supervised. They pull a fresh network out of the trivial "blend the inputs" solution that
/// the BDWarping losses alone leave only slowly; the BDWarping terms keep correcting the targets
/// where the geometric model is wrong (occlusions, independent motion).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PseudoConfig {
    /// Weight of `C(E, G) + 0.1·P(E, G)` between the network's frames `E` and the geometric
    /// corrector's `G` at the same times (0: off, the original objective).
    pub weight: f64,
    /// The geometric corrector estimates flow at this longer side at most (cost vs accuracy).
    pub max_side: i64,
}

impl Default for PseudoConfig {
    fn default() -> Self {
        Self {
            weight: 0.0,
            max_side: 128,
        }
    }
}

/// Which corrector a run trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Corrector {
    /// The SelfDRSC network (stages 1 and 2).
    #[default]
    Selfdrsc,
    /// The geometry-guided corrector ([`crate::guided`]; `[guided]`).
    Guided,
}

/// What the guided corrector learns from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GuidedObjective {
    /// The GT frames of synthetic data (`drsc synth`) at the 9 times k/8.
    Supervised,
    /// No GT: each RS image re-rendered from the other view through the corrected motion
    /// (what a rig owner can train on).
    SelfSupervised,
}

/// `[guided]`: training the guided corrector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GuidedTrainConfig {
    pub objective: GuidedObjective,
    /// Frames per pair per step (supervised: distinct GT times drawn at random).
    pub times: usize,
    /// Weight of the census structure term.
    pub census: f64,
    /// Pixels of the frame border left out of the loss.
    pub border: i64,
    /// Widths and bounds of a model started from scratch.
    pub model: crate::guided::GuidedConfig,
}

impl Default for GuidedTrainConfig {
    fn default() -> Self {
        Self {
            objective: GuidedObjective::Supervised,
            times: 3,
            census: 0.1,
            border: 8,
            model: crate::guided::GuidedConfig::default(),
        }
    }
}

/// The whole training configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// `selfdrsc` (default) or `guided`.
    pub corrector: Corrector,
    pub stage: Stage,
    /// Network preset of the trained model.
    pub preset: Preset,
    /// Total optimiser steps (205000 in stage 1, 110000 in stage 2).
    pub steps: u64,
    /// Seed of the data sampler and of the initial weights.
    pub seed: u64,
    pub device: DeviceChoice,
    pub precision: TrainPrecision,
    /// libtorch intra-op threads (default: all cores).
    pub threads: Option<usize>,
    /// Write `log.jsonl` every this many steps.
    pub log_every: u64,
    /// Write `last.safetensors` (and the optimiser state) every this many steps.
    pub checkpoint_every: u64,
    /// Validate every this many steps (0: never).
    pub validate_every: u64,
    /// At most this many validation samples (0: all of the first valid sequence).
    pub validate_samples: usize,
    /// VGG19 weights for the perceptual loss (torchvision `features.N.*` in safetensors);
    /// without them the census substitute is used.
    pub vgg_weights: Option<PathBuf>,
    pub data: DataConfig,
    pub optim: OptimConfig,
    pub loss: LossWeights,
    pub flow: FlowConfig,
    pub distill: DistillConfig,
    pub pseudo: PseudoConfig,
    pub warmup: WarmupConfig,
    pub guided: GuidedTrainConfig,
    /// Warm-up and stage 1: start from these weights instead of the seeded initialisation
    /// (ignored when resuming).
    pub init: Option<PathBuf>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            corrector: Corrector::Selfdrsc,
            stage: Stage::One,
            preset: Preset::Official,
            steps: 205_000,
            seed: 0,
            device: DeviceChoice::Auto,
            precision: TrainPrecision::F32,
            threads: None,
            log_every: 10,
            checkpoint_every: 1000,
            validate_every: 5000,
            validate_samples: 0,
            vgg_weights: None,
            data: DataConfig::default(),
            optim: OptimConfig::default(),
            loss: LossWeights::default(),
            flow: FlowConfig::default(),
            distill: DistillConfig::default(),
            pseudo: PseudoConfig::default(),
            warmup: WarmupConfig::default(),
            guided: GuidedTrainConfig::default(),
            init: None,
        }
    }
}

impl TrainConfig {
    /// Parses TOML. Relative paths are resolved against `base` (the config file's folder).
    pub fn from_toml(text: &str, base: &Path) -> Result<Self> {
        let mut c: Self = toml::from_str(text)
            .map_err(|e| Error::InvalidArgument(format!("bad training config: {e}")))?;
        let fix = |p: &mut PathBuf| {
            if p.is_relative() && !p.as_os_str().is_empty() {
                *p = base.join(&*p);
            }
        };
        fix(&mut c.data.path);
        for p in [
            c.init.as_mut(),
            c.vgg_weights.as_mut(),
            c.flow.pwc_weights.as_mut(),
            c.distill.teacher.as_mut(),
        ]
        .into_iter()
        .flatten()
        {
            fix(p);
        }
        c.validate()?;
        Ok(c)
    }

    /// Reads a TOML file; relative paths inside are relative to the current directory (the
    /// configs in `configs/` are written for running from the repository root).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_toml(&text, Path::new(""))
    }

    /// Consistency checks.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidArgument(m));
        if self.data.batch == 0 || self.steps == 0 {
            return bad("data.batch and steps must be at least 1".into());
        }
        if self.corrector == Corrector::Guided {
            let g = &self.guided;
            if g.times == 0 || g.times > 9 {
                return bad(format!("guided.times = {}: must lie in 1..=9", g.times));
            }
            if !(g.census >= 0.0 && g.census.is_finite()) || g.border < 0 {
                return bad("guided.census and guided.border must be ≥ 0".into());
            }
            return Ok(());
        }
        if self.data.patch < 32 || self.data.patch % 32 != 0 {
            return bad(format!(
                "data.patch = {}: must be a multiple of 32",
                self.data.patch
            ));
        }
        if self.data.batch == 0 || self.steps == 0 {
            return bad("data.batch and steps must be at least 1".into());
        }
        if self.stage == Stage::Two {
            let inner = self.data.patch as i64 - 2 * self.distill.crop as i64;
            if inner < 32 || inner % 32 != 0 {
                return bad(format!(
                    "stage 2: patch − 2·crop = {inner} must be a positive multiple of 32"
                ));
            }
            if self.distill.teacher.is_none() {
                return bad("stage 2 needs distill.teacher (the stage-1 checkpoint)".into());
            }
            if !(0.0..=1.0).contains(&self.distill.momentum) {
                return bad("distill.momentum must lie in [0, 1]".into());
            }
        }
        if self.student_patch() < 64 {
            return bad(format!(
                "the network's training patch is {} px; it must be at least 64: at 32 px the \
                 deepest (H/32) maps are 1 px wide and the network's warp divides by (W−1) = 0, \
                 which makes every gradient NaN (as in the original code)",
                self.student_patch()
            ));
        }
        if !(self.pseudo.weight >= 0.0 && self.pseudo.weight.is_finite()) {
            return bad(format!(
                "pseudo.weight = {}: must be ≥ 0",
                self.pseudo.weight
            ));
        }
        if self.pseudo.max_side < 32 {
            return bad(format!(
                "pseudo.max_side = {}: must be ≥ 32",
                self.pseudo.max_side
            ));
        }
        if self.stage != Stage::One && self.pseudo.weight > 0.0 {
            return bad("pseudo-targets are for stage 1; stage 2 distils its own teacher and the warm-up has GT".into());
        }
        if self.stage == Stage::Warmup {
            let w = &self.warmup;
            let ok = |x: f64| x >= 0.0 && x.is_finite();
            if !(ok(w.frames) && ok(w.census) && ok(w.flow)) || w.frames + w.census + w.flow <= 0.0
            {
                return bad(format!(
                    "warmup.frames = {}, warmup.census = {}, warmup.flow = {}: each must be ≥ 0 and \
                     one of them > 0",
                    w.frames, w.census, w.flow
                ));
            }
            if w.max_side < 32 {
                return bad(format!("warmup.max_side = {}: must be ≥ 32", w.max_side));
            }
            if !(1..=4).contains(&w.blocks) || (w.blocks < 4 && !w.flows_only()) {
                return bad(format!(
                    "warmup.blocks = {}: must be 1..=4, and below 4 only with frames = census = 0 \
                     (the frames need the final flow)",
                    w.blocks
                ));
            }
            if w.levels[w.blocks..].iter().any(|&x| x != 0.0) {
                return bad(format!(
                    "warmup.levels = {:?} weighs a flow estimate past warmup.blocks = {}",
                    w.levels, w.blocks
                ));
            }
            if !w.levels.iter().all(|&x| ok(x)) || w.levels.iter().sum::<f64>() <= 0.0 {
                return bad(format!(
                    "warmup.levels = {:?}: each must be ≥ 0 and one of them > 0",
                    w.levels
                ));
            }
        }
        if self.flow.estimator == FlowKind::Pwc && self.flow.pwc_weights.is_none() {
            return bad(
                "flow.estimator = \"pwc\" needs flow.pwc_weights (convert network-default.pytorch \
                 with scripts/convert-weights.py), or use estimator = \"classical\""
                    .into(),
            );
        }
        Ok(())
    }

    /// The side of the patch the trained network sees.
    pub fn student_patch(&self) -> usize {
        match self.stage {
            Stage::Warmup | Stage::One => self.data.patch,
            Stage::Two => self.data.patch - 2 * self.distill.crop,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_original_stage1() {
        let c =
            TrainConfig::from_toml("[flow]\nestimator = \"classical\"\n", Path::new("")).unwrap();
        assert_eq!(c.optim.lr, 1e-4);
        assert_eq!(c.optim.eta_min, 1e-7);
        assert_eq!(c.optim.adamw.weight_decay, 0.01);
        assert_eq!(c.optim.clip, 20.0);
        assert_eq!(c.data.patch, 256);
        assert_eq!(c.loss.perceptual, 0.1);
        assert_eq!(c.steps, 205_000);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        assert!(TrainConfig::from_toml("stepz = 3\n", Path::new("")).is_err());
        let e = TrainConfig::from_toml(
            "[flow]\nestimator = \"classical\"\n[data]\npatch = 100\n",
            Path::new(""),
        );
        assert!(e.is_err());
        let e = TrainConfig::from_toml(
            "stage = \"2\"\n[flow]\nestimator = \"classical\"\n",
            Path::new(""),
        );
        assert!(e.is_err(), "stage 2 without a teacher");
        let e = TrainConfig::from_toml(
            "[flow]\nestimator = \"classical\"\n[data]\npatch = 32\n",
            Path::new(""),
        );
        assert!(e.is_err(), "a 32-px patch gives NaN gradients");
        let flow = "[flow]\nestimator = \"classical\"\n";
        let ok = TrainConfig::from_toml(&format!("{flow}[pseudo]\nweight = 0.5\n"), Path::new(""));
        assert_eq!(ok.unwrap().pseudo.weight, 0.5);
        let e = TrainConfig::from_toml(&format!("{flow}[pseudo]\nweight = -1\n"), Path::new(""));
        assert!(e.is_err(), "negative pseudo weight");
        let e = TrainConfig::from_toml(
            &format!(
                "stage = \"2\"\n{flow}[distill]\nteacher = \"t.safetensors\"\n[pseudo]\nweight = 1\n"
            ),
            Path::new(""),
        );
        assert!(e.unwrap_err().to_string().contains("stage 1"));
        // The warm-up stage: its weights are checked, pseudo-targets are refused.
        let w = format!("stage = \"warmup\"\n{flow}");
        let ok = TrainConfig::from_toml(&format!("{w}[warmup]\nflow = 0.1\n"), Path::new(""));
        assert_eq!(ok.unwrap().warmup.flow, 0.1);
        let e = TrainConfig::from_toml(&format!("{w}[warmup]\nflow = -1\n"), Path::new(""));
        assert!(e.unwrap_err().to_string().contains("warmup.flow"));
        let e = TrainConfig::from_toml(
            &format!("{w}[warmup]\nframes = 0\ncensus = 0\nflow = 0\n"),
            Path::new(""),
        );
        assert!(e.is_err(), "all warm-up weights zero");
        let e = TrainConfig::from_toml(&format!("{w}[warmup]\nmax_side = 8\n"), Path::new(""));
        assert!(e.unwrap_err().to_string().contains("warmup.max_side"));
        for bad in ["[0, 0, 0, 0]", "[-1, 0, 0, 1]"] {
            let e =
                TrainConfig::from_toml(&format!("{w}[warmup]\nlevels = {bad}\n"), Path::new(""));
            assert!(
                e.unwrap_err().to_string().contains("warmup.levels"),
                "{bad}"
            );
        }
        let c = TrainConfig::from_toml(
            &format!("{w}[warmup]\nframes = 0\ncensus = 0\nstart = \"blend\"\n"),
            Path::new(""),
        )
        .unwrap();
        assert!(c.warmup.flows_only() && c.warmup.start == WarmupStart::Blend);
        let cut = |extra: &str| {
            TrainConfig::from_toml(
                &format!("{w}[warmup]\nframes = 0\ncensus = 0\n{extra}"),
                Path::new(""),
            )
        };
        assert!(cut("blocks = 2\nlevels = [0, 1, 0, 0]\n").is_ok());
        for bad in [
            "blocks = 2\n",
            "blocks = 0\nlevels = [0, 0, 0, 0]\n",
            "blocks = 5\n",
        ] {
            let e = cut(bad).unwrap_err().to_string();
            assert!(e.contains("warmup.blocks"), "{bad}: {e}");
        }
        // Frames need the final flow: a cut flow net is for the flow-only warm-up.
        let e = TrainConfig::from_toml(
            &format!("{w}[warmup]\nblocks = 2\nlevels = [0, 1, 0, 0]\n"),
            Path::new(""),
        );
        assert!(e.unwrap_err().to_string().contains("warmup.blocks"));
        let e = TrainConfig::from_toml(&format!("{w}[warmup]\nstart = \"zero\"\n"), Path::new(""));
        assert!(e.is_err());
        let e = TrainConfig::from_toml(&format!("{w}[pseudo]\nweight = 1\n"), Path::new(""));
        assert!(e.unwrap_err().to_string().contains("pseudo"));
        // Guided runs: their own checks, named by key.
        let g = "corrector = \"guided\"\n[guided]\n";
        let e = TrainConfig::from_toml(&format!("{g}times = 0\n"), Path::new(""));
        assert!(e.unwrap_err().to_string().contains("guided.times"));
        let e = TrainConfig::from_toml(&format!("{g}times = 10\n"), Path::new(""));
        assert!(e.unwrap_err().to_string().contains("guided.times"));
        let e = TrainConfig::from_toml(&format!("{g}census = -1\n"), Path::new(""));
        assert!(e.unwrap_err().to_string().contains("guided.census"));
        let e = TrainConfig::from_toml(&format!("{g}objective = \"magic\"\n"), Path::new(""));
        assert!(e.is_err(), "unknown objective");
        let ok = TrainConfig::from_toml(
            &format!("{g}objective = \"self-supervised\"\n"),
            Path::new(""),
        );
        assert_eq!(
            ok.unwrap().guided.objective,
            GuidedObjective::SelfSupervised
        );
    }
}
