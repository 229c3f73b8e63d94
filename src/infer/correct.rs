//! [`Correct`]: the one correction path. Every corrector (the learned network, the geometric
//! corrector) turns a pair and a [`Schedule`] into frames in three steps:
//!
//! 1. [`Correct::prepare`]: per-pair work (padding and encodings; flows and velocities),
//!    giving a [`Prepared`] with a number of **units** (network calls; frames);
//! 2. [`Correct::run`]: runs a batch of units, possibly of several pairs at once when
//!    [`Batching::across_pairs`] says so (the engine batches same-size requests);
//! 3. [`Correct::assemble`]: the pair's frames `[N, 3, H, W]` RGB from its units' outputs.
//!
//! [`correct`] drives the three steps for one pair (CLI, eval, training's pseudo-targets), with
//! a cancellation check between batches; the engine drives them across requests.

use crate::geometric::align::Misalignment;
use crate::geometric::RigReport;
use crate::model_info::ModelInfo;
use crate::pair::{check_size, RsPair};
use crate::schedule::Schedule;
use crate::{Error, Result};
use std::any::Any;
use std::ops::Range;
use tch::{Device, Kind, Tensor};

/// How a corrector's units may be batched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Batching {
    /// Most units per [`Correct::run`] call.
    pub max_units: usize,
    /// Units of different pairs (of the same padded size) may share one [`Correct::run`].
    pub across_pairs: bool,
}

/// A pair after [`Correct::prepare`]: what its units need, opaque to the caller.
pub struct Prepared {
    /// Unpadded `(H, W)` of the pair.
    pub size: (usize, usize),
    /// Units of work ([`Correct::run`] runs ranges of `0..units`).
    pub units: usize,
    /// The corrector's per-pair tensors (network: padded input and encodings; geometric: the
    /// images and velocity fields).
    pub(crate) tensors: Vec<Tensor>,
    /// The normalised time of each unit (network: the call's middle time; geometric: the
    /// frame's time).
    pub(crate) unit_times: Vec<f64>,
    /// The corrector's per-pair state that is not a tensor (the geometric corrector: packed
    /// views and velocity planes), read back with [`Prepared::state`].
    state: Option<Box<dyn Any + Send>>,
    /// What was done about the rig's misalignment (correctors that realign b2t on the pair).
    pub rig: RigReport,
}

impl std::fmt::Debug for Prepared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prepared")
            .field("size", &self.size)
            .field("units", &self.units)
            .field("tensors", &self.tensors.len())
            .field("unit_times", &self.unit_times)
            .field("state", &self.state.is_some())
            .field("rig", &self.rig)
            .finish()
    }
}

impl Prepared {
    /// A prepared pair of `size` with `units` units, the corrector's per-pair `tensors` and
    /// each unit's time (correctors outside this crate build theirs with this).
    pub fn new(
        size: (usize, usize),
        units: usize,
        tensors: Vec<Tensor>,
        unit_times: Vec<f64>,
    ) -> Self {
        Self {
            size,
            units,
            tensors,
            unit_times,
            state: None,
            rig: RigReport::default(),
        }
    }

    /// The same with the corrector's report on the rig's misalignment attached.
    pub fn with_rig(mut self, rig: RigReport) -> Self {
        self.rig = rig;
        self
    }

    /// The same with the corrector's own per-pair `state` attached.
    pub fn with_state<T: Any + Send>(mut self, state: T) -> Self {
        self.state = Some(Box::new(state));
        self
    }

    /// The state attached by [`Prepared::with_state`], or an internal error when there is none
    /// of type `T` (a pair prepared by another corrector).
    pub fn state<T: Any>(&self) -> Result<&T> {
        self.state
            .as_ref()
            .and_then(|s| s.downcast_ref::<T>())
            .ok_or_else(|| {
                Error::Internal(format!(
                    "prepared pair has no {} state",
                    std::any::type_name::<T>()
                ))
            })
    }

    /// The corrector's per-pair tensors.
    pub fn tensors(&self) -> &[Tensor] {
        &self.tensors
    }

    /// The normalised time of each unit.
    pub fn unit_times(&self) -> &[f64] {
        &self.unit_times
    }

    /// The times of the units `r`, or an internal error when the range is not the pair's.
    pub(crate) fn times_of(&self, r: &Range<usize>) -> Result<&[f64]> {
        self.unit_times
            .get(r.clone())
            .ok_or_else(|| Error::Internal(format!("units {r:?} of a {}-unit pair", self.units)))
    }

    /// The tensor at `i`, or an internal error naming the corrector's broken invariant.
    pub(crate) fn tensor(&self, i: usize) -> Result<&Tensor> {
        self.tensors
            .get(i)
            .ok_or_else(|| Error::Internal(format!("prepared pair has no tensor {i}")))
    }
}

/// A corrector: one replica, owned by one thread (libtorch modules are `Send`, not `Sync`).
pub trait Correct: Send {
    /// What `/v1/models` and `frames.json` report.
    fn info(&self) -> ModelInfo;

    /// The device the work runs on.
    fn device(&self) -> Device;

    /// How units may be batched.
    fn batching(&self) -> Batching;

    /// Per-pair work for `pair` and the frames of `schedule`.
    ///
    /// # Errors
    /// [`Error::InvalidImage`] / [`Error::InvalidArgument`] for inputs it cannot correct.
    fn prepare(&self, pair: &RsPair, schedule: &Schedule) -> Result<Prepared>;

    /// [`Correct::prepare`] of a pair of a stream whose pooled rig misalignment is `hint`
    /// ([`crate::geometric::RigTracker::hint`]); a corrector that does not realign the rig
    /// ignores it.
    ///
    /// # Errors
    /// As [`Correct::prepare`].
    fn prepare_hinted(
        &self,
        pair: &RsPair,
        schedule: &Schedule,
        hint: Option<Misalignment>,
    ) -> Result<Prepared> {
        let _ = hint;
        self.prepare(pair, schedule)
    }

    /// Runs the units `range` of each `(prepared, range)` part as one batch; returns one output
    /// per part (rows in unit order; the layout is the corrector's own, read by `assemble`).
    fn run(&self, parts: &[(&Prepared, Range<usize>)]) -> Result<Vec<Tensor>>;

    /// The frames `[N, 3, H, W]` (RGB, f32 in [0, 1], `schedule`'s order) from the outputs of
    /// all units of `prep`, in order (`outs` as [`Correct::run`] returned them, concatenated
    /// along dimension 0 by the caller or given in pieces).
    fn assemble(&self, prep: &Prepared, outs: &[Tensor], schedule: &Schedule) -> Result<Tensor>;

    /// Whether the units are frames that [`Correct::run_rgb8`] renders straight to 8-bit RGB;
    /// the engine then uses it instead of `run`, `assemble` and rounding for batches of 8-bit
    /// jobs (16-bit ones take the float path).
    fn renders_rgb8(&self) -> bool {
        false
    }

    /// [`Correct::run`] for a corrector that [`Correct::renders_rgb8`]: per part, its frames
    /// (one per unit, in order) as interleaved 8-bit RGB, `3·W·H` bytes each, equal to
    /// `round(255·v)` of the frames `assemble` gives.
    ///
    /// # Errors
    /// [`Error::Internal`] from a corrector that does not render 8-bit frames.
    fn run_rgb8(&self, parts: &[(&Prepared, Range<usize>)]) -> Result<Vec<Vec<Vec<u8>>>> {
        let _ = parts;
        Err(Error::Internal(
            "this corrector does not render 8-bit frames".into(),
        ))
    }

    /// Corrects one pair ([`correct_all`]).
    fn correct(&self, pair: &RsPair, schedule: &Schedule) -> Result<Tensor> {
        correct_all(self, pair, schedule)
    }
}

/// [`Error::InvalidArgument`] for a schedule without frames (checked before any per-pair work).
pub(crate) fn require_frames(schedule: &Schedule) -> Result<()> {
    if schedule.is_empty() {
        return Err(Error::InvalidArgument("no frame times given".into()));
    }
    Ok(())
}

/// [`Error::InvalidArgument`] for a pair whose cameras do not start reading together
/// ([`RsPair::sync_offset`]) given to a corrector that assumes they do (`what`: its name).
pub(crate) fn require_simultaneous(pair: &RsPair, what: &str) -> Result<()> {
    if pair.sync_offset == 0.0 {
        return Ok(());
    }
    Err(Error::InvalidArgument(format!(
        "the {what} assumes cameras that start reading together, but this pair's b2t readout \
         starts {} readouts after t2b's (sync offset); use the geometric corrector (method \
         geometric), which models the offset",
        pair.sync_offset
    )))
}

/// The views of `pair` as `[1, 3, H, W]` float tensors on `device`, once its size is checked
/// ([`check_size`]).
pub(crate) fn float_views(pair: &RsPair, device: Device) -> Result<(Tensor, Tensor)> {
    let (h, w) = pair.size();
    check_size(h, w)?;
    let batch = |t: &Tensor| t.to_device(device).to_kind(Kind::Float).unsqueeze(0);
    Ok((batch(&pair.t2b), batch(&pair.b2t)))
}

/// Corrects one pair: `[N, 3, H, W]` RGB frames in [0, 1], in the schedule's order.
/// `cancelled` is asked between batches; when it says yes, [`Error::Cancelled`].
pub fn correct<C: Correct + ?Sized>(
    c: &C,
    pair: &RsPair,
    schedule: &Schedule,
    cancelled: &dyn Fn() -> bool,
) -> Result<Tensor> {
    require_frames(schedule)?;
    let prep = c.prepare(pair, schedule)?;
    run_prepared(c, &prep, schedule, cancelled)
}

/// [`correct_all`] of a pair of a stream whose pooled rig misalignment is `hint`
/// ([`crate::geometric::RigTracker::hint`]), and what the corrector did about the rig (for
/// the stream's [`crate::geometric::RigTracker::record`]).
///
/// # Errors
/// As [`correct`].
pub fn correct_in_stream<C: Correct + ?Sized>(
    c: &C,
    pair: &RsPair,
    schedule: &Schedule,
    hint: Option<Misalignment>,
) -> Result<(Tensor, RigReport)> {
    require_frames(schedule)?;
    let prep = c.prepare_hinted(pair, schedule, hint)?;
    Ok((run_prepared(c, &prep, schedule, &|| false)?, prep.rig))
}

/// The frames of a prepared pair: its units in batches of [`Batching::max_units`], then
/// [`Correct::assemble`].
fn run_prepared<C: Correct + ?Sized>(
    c: &C,
    prep: &Prepared,
    schedule: &Schedule,
    cancelled: &dyn Fn() -> bool,
) -> Result<Tensor> {
    let step = c.batching().max_units.max(1);
    let mut outs = Vec::new();
    let mut start = 0;
    while start < prep.units {
        if cancelled() {
            return Err(Error::Cancelled("the request was abandoned".into()));
        }
        let end = (start + step).min(prep.units);
        outs.extend(c.run(&[(prep, start..end)])?);
        start = end;
    }
    c.assemble(prep, &outs, schedule)
}

/// [`correct`] without cancellation.
pub fn correct_all<C: Correct + ?Sized>(
    c: &C,
    pair: &RsPair,
    schedule: &Schedule,
) -> Result<Tensor> {
    correct(c, pair, schedule, &|| false)
}

/// The frames of a corrector whose units are frames (one output row per unit, in schedule
/// order): the outputs concatenated, checked against the schedule. `what` names the corrector
/// in the internal error.
pub(crate) fn frames_in_order(
    prep: &Prepared,
    outs: &[Tensor],
    schedule: &Schedule,
    what: &str,
) -> Result<Tensor> {
    let out = Tensor::f_cat(outs, 0)?;
    if out.size()[0] as usize != schedule.len() || prep.units != schedule.len() {
        return Err(Error::Internal(format!(
            "{} {what} frames for a {}-frame schedule",
            out.size()[0],
            schedule.len()
        )));
    }
    Ok(out)
}

/// Checks that a corrector returned one output per part (`outs` outputs for `parts` parts).
pub(crate) fn one_per_part(outs: usize, parts: usize) -> Result<()> {
    if outs != parts {
        return Err(Error::Internal(format!(
            "corrector returned {outs} outputs for {parts} parts"
        )));
    }
    Ok(())
}
