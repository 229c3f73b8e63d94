//! Data: dataset readers, training patches and synthetic dual-RS data.
//!
//! * [`readers`]: RS-GOPRO and real-rig layouts → samples and BGR tensors.
//! * [`patches`]: random crops with the full-frame maps (the training sample of §1.4).
//! * [`synth`]: rendering dual reversed RS pairs with exact GT from photos or high-fps video.

pub mod patches;
pub mod readers;
pub mod synth;

pub use readers::{open, open_split, Dataset, Sample};
