//! Self-supervised training of the DRSC network (SELFDRSC.md §5–§8).
//!
//! * [`config`]: the TOML training configuration with the original defaults.
//! * [`bdwarp`]: the four RS reconstructions (bidirectional distortion warping).
//! * [`losses`]: Charbonnier, perceptual (VGG19) or census, flow smoothness.
//! * [`objective`]: one step's forward pass and weighted loss terms (stage 1).
//! * [`optim`]: AdamW, gradient clipping, the cosine schedule.
//! * [`distill`]: stage 2 (self-distillation with a frozen or momentum teacher).
//! * [`warmup`]: the supervised warm-up stage (synthetic GT frames, geometric flow targets).
//! * [`pseudo`]: optional stage-1 pseudo-targets from the geometric corrector (no GT).
//! * [`guided`]: the geometry-guided corrector (supervised on synthetic GT, or self-supervised).
//! * [`trainer`]: the loop, logs, checkpoints, validation and exact resumption.

pub mod bdwarp;
pub mod checkpoint;
pub mod config;
pub mod distill;
pub mod guided;
pub mod losses;
pub mod objective;
pub mod optim;
pub mod pseudo;
pub mod trainer;
pub mod warmup;

pub use config::{Stage, TrainConfig};
pub use guided::GuidedTrainer;
pub use objective::{Batch, LossTerms, LossWeights, Objective, StepTrace};
pub use trainer::Trainer;
