//! Inference: turn a dual RS pair and a list of scan times into GS frames, through one path.
//!
//! # Layout
//! * [`correct`](mod@correct): the [`Correct`] trait (prepare a pair → run batches of units → assemble
//!   frames) and the driver [`correct()`] every caller uses: CLI, eval, training's
//!   pseudo-targets; the engine drives the same three steps across requests.
//! * [`network`]: [`NetworkCorrector`], the learned DRSC network (units: network calls,
//!   batchable across pairs). [`model`]: loading weights ([`Model`]).
//! * [`geometric`]: [`Geometric`], the training-free corrector (units: frames).
//! * [`guided`]: [`GuidedCorrector`], the geometry-guided learned corrector (units: frames).
//! * [`select`]: which corrector a `--method`/`--model` request builds ([`CorrectorSpec`]).
//! * [`recorded`]: a model's recorded evaluation, which `auto` consults.
//!
//! The plain types live below this module: [`crate::pair`] (the pair, sizes, RGB/BGR),
//! [`crate::schedule`] (which calls make which frames), [`crate::model_info`].

pub mod correct;
pub mod geometric;
pub mod guided;
pub mod model;
pub mod network;
pub mod recorded;
pub mod select;

pub use crate::model_info::ModelInfo;
pub use crate::pair::{check_size, RsPair, MIN_SIDE};
pub use crate::schedule::{Call, MidTime, Schedule};
pub use correct::{correct, correct_all, correct_in_stream, Batching, Correct, Prepared};
pub use geometric::Geometric;
pub use guided::GuidedCorrector;
pub use model::Model;
pub use network::{assemble, NetworkCorrector, Precision};
pub use recorded::{RecordedEval, META_EVAL};
pub use select::{CorrectorSpec, Method, WeightsKind, WeightsSource};
