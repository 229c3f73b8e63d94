//! Inference: turn a dual RS pair and a list of scan times into GS frames.
//!
//! [`Schedule`] decides which network calls produce which frames, [`Corrector`] prepares the
//! padded inputs, runs the calls in batches and assembles the frames, [`Model`] loads weights.

pub mod corrector;
pub mod model;
pub mod recorded;
pub mod schedule;

pub use corrector::{assemble, check_size, Corrector, Precision, Prepared, RsPair, MIN_SIDE};
pub use model::{Model, ModelInfo};
pub use recorded::{RecordedEval, META_EVAL};
pub use schedule::{Call, MidTime, Schedule};
