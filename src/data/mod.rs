//! Data: dataset readers, training patches and synthetic dual-RS data.
//!
//! * [`readers`]: RS-GOPRO and real-rig layouts → samples and BGR tensors.
//! * [`patches`]: random crops with the full-frame maps (the training sample of §1.4).
//! * [`synth`]: rendering dual reversed RS pairs with exact GT from photos or high-fps video.
//! * [`synth_video`]: synthetic dual RS *videos* (t2b, b2t, GT) through ffmpeg.

pub mod patches;
pub mod readers;
pub mod synth;
pub mod synth_video;

pub use readers::{open, open_split, Dataset, Sample};
