//! A training-free corrector that uses the dual reversed geometry directly (no weights).
//!
//! Model: every scene point moves with a constant velocity `v` (pixels per readout) during the
//! readout. t2b row `y` is exposed at `a = y/(H−1)`, b2t row `y` at `1 − a`, so a dense flow `f`
//! from t2b to b2t obeys `f = v·(1 − 2a − f_y/(H−1))`. We
//! 1. estimate `f` (t2b→b2t) and `g` (b2t→t2b) with Dense Inverse Search ([`crate::flow::dis`];
//!    both directions at once, on a copy reduced to `max_side`),
//! 2. recover `v` where the factor is well away from zero (it vanishes near the middle row),
//!    weighted by that factor, photometric and forward–backward consistency ([`velocity`]),
//!    and pool each view's evidence with the other's, moved along the flow (a scene point has
//!    one velocity in both views),
//! 3. fill and smooth `v` by normalized convolution ([`fill`]); where the views differ by a
//!    strong brightness falloff ([`photometric`]), steps 1–3 run again on b2t matched to t2b,
//!    and where the flow at the middle rows (exposed by both cameras at the same instant) shows
//!    that the rig itself is misaligned ([`align`]), on b2t resampled onto t2b (a stream's
//!    pairs pool that measurement and resample b2t before the first pass: [`align_stream`]),
//! 4. for a time `t`, sample t2b at the point `q` solving `q = p + v(q)·(a(q) − t)` (a few
//!    fixed-point steps on the reduced grid), likewise b2t with `1 − a`, and blend both by how
//!    close each one's exposure time at `q` is to `t` ([`sample`]).
//!
//! Everything runs in plain Rust on `f32` planes (rayon, in the caller's pool sized from the
//! libtorch thread setting: [`crate::flow::par`]); tensors appear only at the boundary.
//! Strong on smooth camera motion; it cannot resolve occlusions or objects whose motion
//! changes within the readout, which is where the learned model should win.

pub mod align;
pub mod align_stream;
pub mod fill;
pub mod hypotheses;
pub mod noise;
pub mod photometric;
pub mod sample;
pub mod velocity;

pub use align_stream::{RigReport, RigTracker};

use crate::flow::dis::{dis_flow, DisParams, Flow};
use crate::flow::par;
use crate::flow::plane::{luma, planes_from_tensor, planes_to_tensor, Plane};
use std::time::Instant;
use tch::{Device, Tensor};

/// Tunables of the geometric corrector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeometricParams {
    /// The flow between the two views.
    pub flow: DisParams,
    /// `|1 − 2a − f_y/(H−1)|` below this gives no velocity evidence.
    pub min_factor: f64,
    /// Smoothing of the velocity field, as a fraction of the (reduced) image diagonal (σ at
    /// least 0.3 px). The default, 0.0014 (σ ≈ 0.5 px at 256², 0.56 px on the 320×240 flow grid
    /// of a 640×480 pair), keeps the DIS flow's motion boundaries: measured with `drsc eval`
    /// against 0.01 (σ ≈ 3.6 px), +1.7 dB on occluding objects and +0.1 on camera motion on the
    /// standard synthetic test split, +1.1 / −0.02 dB on the `--hard` one.
    pub smooth: f64,
    /// σ (reduced-grid pixels) of the window of the structure tensor that makes the
    /// forward–backward consistency check count only the round-trip error across edges
    /// ([`velocity`]; 0: the full vector). Measured with `drsc eval` against 0, valid splits:
    /// hard objects 31.31 → 32.08 dB, camera 42.23 → 41.96, mean 34.95 → 35.38; standard
    /// objects 38.97 → 39.06, camera 50.91 → 50.95 (σ 0.7 and 3 within 0.03 dB of 1.5).
    pub aperture: f64,
    /// Weight of the forward–backward check in a flow vector's reliability
    /// `exp(−(photometric + round_trip · |d|²))` (`d`: the round-trip error in reduced-grid
    /// pixels, across edges only; [`velocity`]). With the views' evidence pooled
    /// ([`Self::cross_view`]) a pixel whose backward flow failed still has the other view's
    /// measurement, and the full-weight check mostly discarded good forward flow on fast
    /// objects. Measured with `drsc eval` against 1 (camera / objects / mean dB): hard test
    /// 43.85 / 31.45 / 35.58 → 43.85 / 31.64 / 35.71, hard valid 41.84 / 32.72 / 35.76 → 41.79 /
    /// 32.83 / 35.82, standard test 43.40 → 43.42 and valid 44.16 → 44.15 (mean), VGA hard test
    /// 30.60 → 30.61 and valid 35.23 → 35.28. 0.25 gained 0.08 more on the hard test split but
    /// lost 0.4 dB on camera motion where the b2t view is strongly vignetted (56 % at the
    /// corners; 0.5: −0.2, the mean unchanged), where DIS and the photometric check see views
    /// that are not yet matched.
    pub round_trip: f64,
    /// Blur of the velocity step's luma by the views' estimated sensor noise ([`noise`];
    /// `None`: never). Clean views are not blurred. Measured with `drsc eval` on the hard test
    /// split with noise added to the RS images (ffmpeg `noise=alls=8:allf=u`): camera 39.21 →
    /// 40.39 dB, objects 30.34 → 30.99; on the VGA-sized hard split with the same noise
    /// (flowed at half size, where the noise is halved, so it seldom reaches the threshold)
    /// +0.02 dB; clean splits unchanged.
    pub denoise: Option<noise::Denoise>,
    /// Fixed-point iterations for the sample position (the map contracts by `|v_y|/(H−1)` per
    /// step, a few hundredths for real motions: three steps leave ≪ 0.1 px).
    pub steps: usize,
    /// Exposure-time tolerance of the blend (normalised time).
    pub blend_tau: f64,
    /// Where the two views' samples agree within this (mean absolute RGB difference, in
    /// [0, 1]), they are averaged instead of blended by exposure time (0: off;
    /// [`sample::render_into`]). Two cameras see the same point with independent noise and
    /// interpolation errors, so the average halves their variance where the motion is right.
    /// Measured with `drsc eval`, 0.04 against off (with [`Self::agree_edge`]): hard test
    /// split, camera 43.75 → 43.91 dB, objects ±0; the same with independent input noise
    /// (σ ≈ 2.3 levels) camera 40.33 → 40.75, objects 29.87 → 29.89; standard split ±0.01.
    pub agree: f64,
    /// … except near motion boundaries (known when the hypotheses are on; without them the
    /// views are averaged everywhere): where a velocity field's [`hypotheses::kink`] exceeds
    /// this many velocity-grid pixels per readout, one view may show an occluder in the colour
    /// of what it hides. Against averaging everywhere: standard split objects −0.09 → −0.01
    /// dB, hard split camera +0.17 → +0.16, with input noise camera +0.72 → +0.42.
    pub agree_edge: f32,
    /// … unless the views are noisy: where their estimated noise (full resolution, G plane,
    /// the mean of the two views; [`noise::noise_sigma`], in [0, 1]) reads at least this, the
    /// views are averaged near motion boundaries too (`f64::INFINITY`: never). There the
    /// noise that the boundaries' exposure-time blend passes on costs more than the rare
    /// occluder seen in its background's colour. Measured with `drsc eval` on copies of the
    /// hard splits whose RS images went through ffmpeg `noise=alls=8:allf=u:all_seed=N` (a
    /// seed per image, so the two views' noise is independent; reading 2.2–2.6 levels; camera /
    /// objects / mean dB, against never): hard valid 39.37 / 32.40 / 34.72 → 39.74 / 32.48 /
    /// 34.90, hard test 40.82 / 31.65 / 34.70 → 41.03 / 31.72 / 34.82, VGA hard valid 32.11 →
    /// 32.34 and test 34.85 → 34.95 (mean); `alls=4` (reading 1.2) hard test 35.06 → 35.11.
    /// Clean views read 0.2–0.7 levels and are never averaged there (always averaging would
    /// cost the clean standard valid split 0.08 dB): every clean split scores the same, bit
    /// for bit.
    pub agree_noisy: f64,
    /// Flows and velocities are estimated on a copy scaled to at most this many pixels on the
    /// long side (the velocity field is smooth; this bounds the cost on large frames).
    pub max_side: i64,
    /// The sample positions' fixed point is solved on a grid of at most this many pixels on
    /// the long side and upsampled (the velocity field is smoother than this grid).
    pub offset_side: i64,
    /// Motion hypotheses at motion boundaries ([`hypotheses`]); `None`: the fixed point alone.
    pub hypotheses: Option<hypotheses::HypothesisParams>,
    /// Match the b2t view's per-channel gain to t2b's before rendering ([`photometric`]).
    pub match_gain: bool,
    /// … and, where the views' brightness ratio varies smoothly across the frame by more than
    /// about 8 % (vignetting that differs between the two lenses, a splitter whose split
    /// depends on the angle), a per-channel gain and offset with a common falloff
    /// ([`photometric::Falloff`]). Measured with `drsc eval` on the hard test split with the
    /// b2t images through ffmpeg `vignette=angle=PI/12`: 33.83 → 35.45 dB (the split
    /// without it: 35.29); `PI/6` (56 % at the corners): 28.64 → 34.04; splits without
    /// falloff: unchanged (hard valid 35.38 → 35.37). About 2 ms of CPU per 640×480 pair where
    /// the views' ratio differs between regions of the frame; elsewhere a pre-test skips the
    /// fit ([`photometric`]).
    pub match_falloff: bool,
    /// Where the fitted falloff reaches more than this (largest `|log F|` over the frame), the
    /// velocity step runs a second time, on b2t matched to t2b by it, and the photometry is
    /// measured again along the new velocities (`None`: never). The first pass's flow and its
    /// photometric check compare views that differ by the falloff, which they read as a
    /// mismatch near the corners. Measured with `drsc eval` (camera / objects / mean dB): hard
    /// test split with the b2t images through ffmpeg `vignette=angle=PI/6` (56 % at the
    /// corners, strength ≈ 0.55) 42.51 / 30.28 / 34.36 → 44.38 / 31.11 / 35.53, `PI/12` (≈ 0.14)
    /// 44.11 / 31.72 / 35.85 → 44.67 / 31.78 / 36.07; held out, the hard valid split through
    /// `PI/6` 31.88 → 33.51 and `PI/9` 34.85 → 35.47 (mean). 0.12 lies above the false falloffs
    /// that clean pairs sometimes fit (one pair of the hard valid split, 0.094, which a second
    /// pass costs 0.8 dB); clean splits are unchanged, bit for bit. A third pass moved the
    /// vignetted splits by −0.05 to +0.04. One more flow and velocity step on such pairs.
    pub rematch: Option<f64>,
    /// Each view's velocity evidence includes the other view's, moved into its pixels along
    /// the flow between them ([`velocity::Evidence::transferred`]): a scene point has one
    /// velocity whichever view sees it, and where one view's flow fails (a thin, fast object
    /// that DIS tracks from one side only) the other's measurement still holds. Measured with
    /// `drsc eval` against off (camera / objects / mean dB): hard test 43.87 / 31.14 / 35.38 →
    /// 43.85 / 31.45 / 35.58, hard valid 41.96 / 32.27 / 35.50 → 41.84 / 32.72 / 35.76, standard
    /// test 49.05 / 39.10 / 43.08 → 49.16 / 39.56 / 43.40, VGA hard 36.75 / 26.68 / 30.46 →
    /// 36.84 / 26.85 / 30.60; about 0.7 ms more per 640×480 pair.
    pub cross_view: bool,
    /// Where the rig's residual misalignment measured on the pair ([`align`]: a similarity
    /// from the flow at the middle rows, confirmed on the images there) moves a corner of the
    /// frame by more than this many pixels, b2t is resampled onto t2b and the per-pair step
    /// runs again on the aligned pair (`None`: never). Measured with `drsc eval` on copies of
    /// the hard test split whose b2t images went through a similarity (bicubic; mean PSNR dB,
    /// without → with): shift 0.25 px 34.46 → 35.40, 1 px 30.42 → 35.33, rotation 0.2° 34.32 →
    /// 35.17, scale 0.5 % 33.98 → 35.51, an uncalibrated rig (2.5, −1.5 px, 0.3°, 0.4 %) 25.97 →
    /// 34.75 (the aligned split: 35.71); held out, the hard valid split through (0.6, −0.4 px,
    /// 0.15°, 0.3 %) 31.57 → 33.65 and the standard test split through (0.5, 0.3 px, 0.1°)
    /// 35.75 → 42.14. Aligned splits are unchanged (hard test 35.71: one pair realigned,
    /// objects 31.64 → 31.63; hard valid 35.82, standard test 43.42, bit for bit). A misaligned
    /// pair costs about twice the per-pair step.
    pub self_align: Option<f64>,
    /// The rig's sub-frame trigger offset, in readouts: the b2t camera starts reading this
    /// long after t2b (negative: before), so b2t row `y` is exposed at `1 − y/(H−1) + δ` on
    /// t2b's clock, which the frames' times keep. It moves the row where the two views agree
    /// (the flow's zero) from the middle row to `(1 + δ)/2` of the frame. A property of the
    /// pair (its rig: [`crate::rig::Rig::sync_offset`], `--sync-offset`), not a tunable:
    /// [`GeometricCorrector::for_pair`] sets it; [`Self::mode_name`] ignores it.
    pub sync_offset: f64,
}

impl Default for GeometricParams {
    fn default() -> Self {
        Self {
            flow: DisParams::default(),
            min_factor: 0.05,
            smooth: 0.0014,
            aperture: 1.5,
            round_trip: 0.5,
            denoise: Some(noise::Denoise::default()),
            steps: 3,
            blend_tau: 0.05,
            agree: 0.04,
            agree_edge: 4.0,
            agree_noisy: 1.0 / 255.0,
            max_side: 320,
            offset_side: 160,
            hypotheses: Some(hypotheses::HypothesisParams::default()),
            match_gain: true,
            match_falloff: true,
            rematch: Some(0.12),
            cross_view: true,
            self_align: Some(0.15),
            sync_offset: 0.0,
        }
    }
}

impl GeometricParams {
    /// The fast mode (`--geometric fast`): the fixed point alone (no motion hypotheses) and
    /// the exposure-time blend alone (no agreement averaging); gain matching stays. About
    /// 1.6× faster for 9 frames at 640×480 (README, "Geometric corrector speed"); on camera
    /// motion nearly as good (hard test split −0.16 dB, standard +0.03), on moving objects
    /// 1.2–1.6 dB lower.
    pub fn fast() -> Self {
        Self {
            hypotheses: None,
            agree: 0.0,
            ..Self::default()
        }
    }

    /// `full` (the default), `fast` ([`Self::fast`]) or `custom`: what `/v1/models` reports.
    pub fn mode_name(&self) -> &'static str {
        let tunables = Self {
            sync_offset: 0.0,
            ..*self
        };
        if tunables == Self::default() {
            "full"
        } else if tunables == Self::fast() {
            "fast"
        } else {
            "custom"
        }
    }

    /// [`Self::sync_offset`] in `f32`, as the per-pixel loops use it.
    pub fn sync(&self) -> f32 {
        self.sync_offset as f32
    }

    /// The grid `(gw, gh)` on which the sample positions of a `w × h` frame are solved: the
    /// frame's aspect with at most `offset_side` pixels on the long side.
    pub fn offset_grid(&self, w: usize, h: usize) -> (usize, usize) {
        let k = (self.offset_side as f64 / w.max(h) as f64).min(1.0);
        (
            ((w as f64 * k).round() as usize).clamp(2, w.max(2)),
            ((h as f64 * k).round() as usize).clamp(2, h.max(2)),
        )
    }
}

/// The weights-free geometric corrector.
#[derive(Debug, Clone, Default)]
pub struct GeometricCorrector {
    pub params: GeometricParams,
}

/// Per-pair state: both velocity fields, `[1, 2, h, w]` on the reduced grid the flow ran on
/// (the frame's aspect, long side ≤ `max_side`), in full-resolution pixels per readout.
#[derive(Debug)]
pub struct Velocities {
    /// In t2b coordinates.
    pub t2b: Tensor,
    /// In b2t coordinates.
    pub b2t: Tensor,
    /// The rig's misalignment measured on the pair, where it was large enough that b2t was
    /// resampled onto t2b before the velocities were estimated ([`GeometricParams::self_align`]);
    /// [`GeometricCorrector::views_with`] resamples b2t the same way.
    pub align: Option<align::Misalignment>,
}

/// A pair ready to render ([`GeometricCorrector::prepare_views`]): both views RGB-packed and
/// both velocity fields (reduced grid, full-resolution pixels per readout) as planes.
pub struct PairViews {
    /// `(W, H)` of the frames.
    pub size: (usize, usize),
    t2b: sample::Packed,
    b2t: sample::Packed,
    /// `(t2b, b2t)` velocities.
    v: (Flow, Flow),
    /// What the [`hypotheses`] test needs of the pair (when it is on).
    boundaries: Option<hypotheses::Boundaries>,
    /// Offset-grid cells at motion boundaries, where the views are not averaged
    /// ([`GeometricParams::agree`]; known when the hypothesis test is on).
    edges: Option<Vec<bool>>,
    /// The pair's [`GeometricParams::sync_offset`].
    sync: f32,
}

impl std::fmt::Debug for PairViews {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PairViews")
            .field("size", &self.size)
            .finish()
    }
}

/// The time `t` (t2b's clock) on each view's own clock, `[t2b, b2t]`: b2t's readout starts
/// `sync` readouts later ([`GeometricParams::sync_offset`]), so the frame at `t` lies at
/// `t − sync` of it. The samplers see each view as if its readout started at 0.
pub fn view_times(t: f64, sync: f32) -> [f32; 2] {
    [t as f32, (t - f64::from(sync)) as f32]
}

fn velocity_tensors((va, vb): &(Flow, Flow), align: Option<align::Misalignment>) -> Velocities {
    Velocities {
        t2b: planes_to_tensor(&[&va.u, &va.v], Device::Cpu),
        b2t: planes_to_tensor(&[&vb.u, &vb.v], Device::Cpu),
        align,
    }
}

/// One run of the velocity step on a pair.
struct Pass {
    /// `(t2b, b2t)` velocities (reduced grid, full-resolution pixels per readout).
    v: (Flow, Flow),
    /// `(t2b→b2t, b2t→t2b)` flows (reduced grid, its pixels).
    flows: (Flow, Flow),
    /// t2b's luma on the reduced grid, as the flow saw it.
    luma: Plane,
    times: PrepareTimes,
}

fn flow_of(t: &Tensor) -> Flow {
    let mut p = planes_from_tensor(t).unwrap_or_default().into_iter();
    match (p.next(), p.next()) {
        (Some(u), Some(v)) => Flow { u, v },
        _ => panic!(
            "geometric corrector: expected a [1, 2, h, w] velocity, got {:?}",
            t.size()
        ),
    }
}

/// A per-frame blend correction: `(offsets of t2b, offsets of b2t, t)` → `[logit, r, g, b]`
/// planes on the offset grid.
pub type Correction<'a> = dyn Fn(&Flow, &Flow, f64) -> [Plane; 4] + 'a;

/// Where the per-pair step's time went, in milliseconds.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct PrepareTimes {
    /// Copying the two images out of their tensors.
    pub read_ms: f64,
    /// Luma, reduction to `max_side` and both DIS flows.
    pub flow_ms: f64,
    /// Both velocity fields (evidence, smoothing, filling).
    pub velocity_ms: f64,
}

impl PrepareTimes {
    /// Both runs' flow and velocity time (a pair whose velocity step ran twice).
    fn plus(self, o: PrepareTimes) -> Self {
        Self {
            read_ms: self.read_ms + o.read_ms,
            flow_ms: self.flow_ms + o.flow_ms,
            velocity_ms: self.velocity_ms + o.velocity_ms,
        }
    }
}

/// `[1, 3, H, W]` RGB → planes.
///
/// # Panics
/// On any other shape (callers pass validated pairs).
fn rgb(t: &Tensor) -> [Plane; 3] {
    let p = planes_from_tensor(t).unwrap_or_default();
    match <[Plane; 3]>::try_from(p) {
        Ok(p) => p,
        Err(_) => panic!(
            "geometric corrector: expected a [1, 3, H, W] image, got {:?}",
            t.size()
        ),
    }
}

/// Once per process: a rig this far off should be calibrated (a pair realigned on its own runs
/// the velocity step twice, and one pair cannot tell all of a rotation from motion).
fn warn_misaligned(m: &align::Misalignment, pooled: bool) {
    static TOLD: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    if !TOLD.swap(true, std::sync::atomic::Ordering::Relaxed) {
        tracing::warn!(
            shift_px = m.largest_shift(),
            tx = m.tx,
            ty = m.ty,
            scale = m.scale,
            rotation_deg = m.rotation.to_degrees(),
            pooled,
            "the b2t view is misaligned with t2b; it is realigned (per pair, or from a stream's \
             pooled estimate), a rig calibration (`drsc calibrate`, then --rig) removes it once"
        );
    }
}

impl GeometricCorrector {
    /// This corrector for a pair whose b2t readout starts `sync_offset` readouts after t2b's
    /// ([`GeometricParams::sync_offset`]).
    pub fn for_pair(&self, sync_offset: f64) -> Self {
        Self {
            params: GeometricParams {
                sync_offset,
                ..self.params
            },
        }
    }

    /// Estimates the velocity fields of a pair (`[1, 3, H, W]` RGB images in [0, 1]): the
    /// per-pair step (flows, velocities); frames then cost one [`Self::frame`] each.
    pub fn velocities(&self, t2b: &Tensor, b2t: &Tensor) -> Velocities {
        self.velocities_timed(t2b, b2t).0
    }

    /// [`Self::velocities`] and where its time went (for `drsc bench`).
    pub fn velocities_timed(&self, t2b: &Tensor, b2t: &Tensor) -> (Velocities, PrepareTimes) {
        let (v, times, _) = self.velocities_hinted(t2b, b2t, None);
        (v, times)
    }

    /// [`Self::velocities_timed`] of a pair of a stream whose pooled misalignment is `hint`
    /// ([`RigTracker::hint`]), and what was done about the rig.
    pub fn velocities_hinted(
        &self,
        t2b: &Tensor,
        b2t: &Tensor,
        hint: Option<align::Misalignment>,
    ) -> (Velocities, PrepareTimes, RigReport) {
        let t0 = Instant::now();
        let (a, b) = (rgb(t2b), rgb(b2t));
        let read_ms = t0.elapsed().as_secs_f64() * 1e3;
        let p = &self.params;
        let (v, report, mut times) = par::install(|| {
            let hint = self.usable_hint(hint);
            let b1 = hint.map(|h| h.aligned(&b));
            let first = self.velocities_of(&a, b1.as_ref().unwrap_or(&b));
            let (again, report) = self.realignment(&first, &a, &b, b1.as_ref(), hint);
            let (b, pass) = match again {
                Some(m) => {
                    let b = m.aligned(&b);
                    let mut pass = self.velocities_of(&a, &b);
                    pass.times = first.times.plus(pass.times);
                    (b, pass)
                }
                None => (b1.unwrap_or(b), first),
            };
            let ph = p.match_gain.then(|| {
                photometric::view_photometry(&a, &b, (&pass.v.0, p.sync()), p.match_falloff)
            });
            match self.second_pass(&a, &b, ph.as_ref()) {
                Some((v, _, again)) => (v, report, pass.times.plus(again)),
                None => (pass.v, report, pass.times),
            }
        });
        times.read_ms = read_ms;
        (velocity_tensors(&v, report.applied), times, report)
    }

    /// A stream's pooled misalignment where realignment is on ([`GeometricParams::self_align`])
    /// and it moves a corner of the frame by more than that.
    fn usable_hint(&self, hint: Option<align::Misalignment>) -> Option<align::Misalignment> {
        let limit = self.params.self_align?;
        hint.filter(|h| h.largest_shift() > limit)
    }

    /// What to do about the rig after a first pass on `a` and `b1` (b2t resampled by `hint`;
    /// `None`: b2t `b` as it came): the misalignment to resample `b` by for a second pass, where
    /// what the pass measured moves a corner of the frame by more than
    /// [`GeometricParams::self_align`] and the images' middle rows confirm it
    /// ([`align::Misalignment::confirmed`], on the G planes), and the pair's [`RigReport`].
    fn realignment(
        &self,
        first: &Pass,
        a: &[Plane; 3],
        b: &[Plane; 3],
        b1: Option<&[Plane; 3]>,
        hint: Option<align::Misalignment>,
    ) -> (Option<align::Misalignment>, RigReport) {
        let Some(limit) = self.params.self_align else {
            return (None, RigReport::default());
        };
        let size = (a[0].w, a[0].h);
        let (f, g) = (&first.flows.0, &first.flows.1);
        let raw = align::Measurement::of(&first.luma, f, g, size, self.params.sync());
        // This pair's own estimate (of what the hint left), tested where it is large.
        let mut tested = None;
        let own = raw.map(|r| r.significant()).filter(|m| {
            let large = m.largest_shift() > limit;
            tracing::debug!(
                ?m,
                large,
                pooled = hint.is_some(),
                "rig misalignment measured on the pair"
            );
            if !large {
                return false;
            }
            tested = m.improvement_at(&a[1], &b1.unwrap_or(b)[1], self.params.sync());
            align::confirms(tested)
        });
        let again = match (own, hint) {
            (Some(m), Some(h)) => Some(m.plus(&h)),
            (m, None) => m,
            (None, Some(_)) => None,
        };
        let applied = again.or(hint);
        if let Some(h) = hint {
            // The stream's evidence for the misalignment applied: this pair's images.
            tested = applied
                .unwrap_or(h)
                .improvement_at(&a[1], &b[1], self.params.sync());
        }
        if let Some(m) = applied {
            warn_misaligned(&m, hint.is_some());
        }
        let report = RigReport {
            applied,
            pooled: hint.is_some(),
            measured: raw.map(|r| hint.map_or(r, |h| r.plus(&h))),
            check: tested,
        };
        (again, report)
    }

    /// The per-pair step of a pair that is to be rendered here: the images are read once, for
    /// both the velocities and the packed views ([`Self::render`]).
    pub fn prepare_views(&self, t2b: &Tensor, b2t: &Tensor) -> PairViews {
        self.prepare_views_hinted(t2b, b2t, None).0
    }

    /// [`Self::prepare_views`] of a pair of a stream whose pooled misalignment is `hint`
    /// ([`RigTracker::hint`]; b2t is resampled by it before the velocity step), and what was
    /// done about the rig (for the stream's [`RigTracker::record`] and its client).
    pub fn prepare_views_hinted(
        &self,
        t2b: &Tensor,
        b2t: &Tensor,
        hint: Option<align::Misalignment>,
    ) -> (PairViews, RigReport) {
        let (a, b) = (rgb(t2b), rgb(b2t));
        par::install(|| {
            let hint = self.usable_hint(hint);
            let b1 = hint.map(|h| h.aligned(&b));
            let seen = b1.as_ref().unwrap_or(&b);
            let (first, (pa, pb)) = rayon::join(
                || self.velocities_of(&a, seen),
                || rayon::join(|| sample::Packed::new(&a), || sample::Packed::new(seen)),
            );
            let (again, report) = self.realignment(&first, &a, &b, b1.as_ref(), hint);
            let views = match again {
                Some(m) => {
                    let b = m.aligned(&b);
                    let (pass, pb) =
                        rayon::join(|| self.velocities_of(&a, &b), || sample::Packed::new(&b));
                    self.assemble(&a, &b, pass.v, (pa, pb), true)
                }
                None => self.assemble(&a, b1.as_ref().unwrap_or(&b), first.v, (pa, pb), true),
            };
            (views, report)
        })
    }

    /// Whether the views `a`, `b` are noisy enough to be averaged near motion boundaries too
    /// ([`GeometricParams::agree_noisy`]): the mean of their G planes' estimated noise.
    fn noisy(&self, a: &[Plane; 3], b: &[Plane; 3]) -> bool {
        let limit = self.params.agree_noisy;
        if !limit.is_finite() || self.params.agree <= 0.0 {
            return false;
        }
        let (na, nb) = rayon::join(|| noise::noise_sigma(&a[1]), || noise::noise_sigma(&b[1]));
        let n = 0.5 * f64::from(na + nb);
        tracing::trace!(noise = n * 255.0, "views' noise at full resolution");
        n >= limit
    }

    /// [`PairViews`] of a pair whose velocities are already known.
    pub fn views_with(&self, t2b: &Tensor, b2t: &Tensor, v: &Velocities) -> PairViews {
        let (a, b) = (rgb(t2b), rgb(b2t));
        let align = v.align;
        let v = (flow_of(&v.t2b), flow_of(&v.b2t));
        par::install(|| {
            let b = match align {
                Some(m) => m.aligned(&b),
                None => b,
            };
            let packed = rayon::join(|| sample::Packed::new(&a), || sample::Packed::new(&b));
            self.assemble(&a, &b, v, packed, false)
        })
    }

    /// The rest of the per-pair step, from both views' planes `a`, `b`, velocities `v` and
    /// packed views: the b2t view's gain over t2b is divided out
    /// ([`GeometricParams::match_gain`]), beside the hypotheses' boundaries; with
    /// `second_pass`, a strong falloff between the views first re-runs the velocity step on
    /// matched views ([`GeometricParams::rematch`]).
    fn assemble(
        &self,
        a: &[Plane; 3],
        b: &[Plane; 3],
        v: (Flow, Flow),
        (pa, pb): (sample::Packed, sample::Packed),
        second_pass: bool,
    ) -> PairViews {
        // The hypotheses keep their own gain (the views' mean ratios): with the estimated one
        // they scored 0.03 dB lower on the hard split.
        let p = &self.params;
        let boundaries_of = |v: &(Flow, Flow)| {
            p.hypotheses
                .as_ref()
                .map(|hp| hypotheses::Boundaries::new(v, (&pa, &pb), hp))
        };
        let ((gain, boundaries), noisy) = rayon::join(
            || {
                rayon::join(
                    || {
                        p.match_gain.then(|| {
                            photometric::view_photometry(a, b, (&v.0, p.sync()), p.match_falloff)
                        })
                    },
                    || boundaries_of(&v),
                )
            },
            || self.noisy(a, b),
        );
        let again = second_pass
            .then(|| self.second_pass(a, b, gain.as_ref()))
            .flatten();
        let (v, gain, boundaries) = match again {
            Some((v, ph, _)) => {
                let boundaries = boundaries_of(&v);
                (v, Some(ph), boundaries)
            }
            None => (v, gain, boundaries),
        };
        tracing::trace!(?gain, "b2t gain over t2b");
        let size = (a[0].w, a[0].h);
        let edges = match &boundaries {
            Some(b) if self.params.agree > 0.0 && !noisy => {
                let grid = self.params.offset_grid(size.0, size.1);
                Some(b.edges(size, grid, self.params.agree_edge))
            }
            _ => None,
        };
        PairViews {
            size,
            t2b: pa,
            b2t: match gain {
                Some(photometric::Photometry {
                    gain,
                    offset,
                    falloff: Some(f),
                }) => pb.matched(gain.map(|g| 1.0 / g), offset, |x, y| f.at(x, y)),
                Some(ph) => pb.scaled(ph.gain.map(|g| 1.0 / g)),
                None => pb,
            },
            v,
            boundaries,
            edges,
            sync: p.sync(),
        }
    }

    /// The reduced grid `(sw, sh)` of a `w × h` frame and its scale (≤ 1).
    fn reduced(&self, (w, h): (usize, usize)) -> ((usize, usize), f64) {
        let scale = (self.params.max_side as f64 / w.max(h) as f64).min(1.0);
        if scale < 1.0 {
            (
                (
                    ((w as f64 * scale).round() as usize).max(8),
                    ((h as f64 * scale).round() as usize).max(8),
                ),
                scale,
            )
        } else {
            ((w, h), 1.0)
        }
    }

    /// The luma of an RGB image on the reduced grid (anti-aliased).
    fn small_luma(&self, img: &[Plane; 3]) -> Plane {
        let ((sw, sh), scale) = self.reduced((img[0].w, img[0].h));
        let g = luma(&img[0], &img[1], &img[2]);
        if scale < 1.0 {
            g.blur((0.5 / scale) as f32).resize(sw, sh)
        } else {
            g
        }
    }

    /// Where the b2t view's photometry `ph` over t2b has a falloff stronger than
    /// [`GeometricParams::rematch`]: both velocity fields again, estimated on b2t matched to
    /// t2b by it (the first pass's flow and photometric check were misled by the unmatched
    /// views), the photometry measured again along them, and the time that took.
    fn second_pass(
        &self,
        a: &[Plane; 3],
        b: &[Plane; 3],
        ph: Option<&photometric::Photometry>,
    ) -> Option<((Flow, Flow), photometric::Photometry, PrepareTimes)> {
        let (ph, limit) = (ph?, self.params.rematch?);
        if ph.falloff.as_ref()?.strength() <= limit {
            return None;
        }
        let matched = photometric::matched_planes(b, ph);
        let pass = self.velocities_of(a, &matched);
        let p = &self.params;
        let ph = photometric::view_photometry(a, b, (&pass.v.0, p.sync()), p.match_falloff);
        Some((pass.v, ph, pass.times))
    }

    fn velocities_of(&self, a: &[Plane; 3], b: &[Plane; 3]) -> Pass {
        let t0 = Instant::now();
        let (w, h) = (a[0].w, a[0].h);
        let ((sw, sh), _) = self.reduced((w, h));
        let (ga, gb) = rayon::join(|| self.small_luma(a), || self.small_luma(b));
        let (ga, gb) = match &self.params.denoise {
            Some(d) => {
                // One rig, one sensor type: the views' mean noise decides for both.
                let (na, nb) = rayon::join(|| noise::noise_sigma(&ga), || noise::noise_sigma(&gb));
                // A codec's blocks show in the full-resolution image (the reduction hides them).
                let (ka, kb) =
                    rayon::join(|| noise::blockiness(&a[1]), || noise::blockiness(&b[1]));
                let sigma = d.blur_for_views(0.5 * (na + nb), ka.max(kb));
                tracing::trace!(
                    noise = 0.5 * (na + nb) * 255.0,
                    blocks = ka.max(kb),
                    sigma,
                    "velocity-step pre-blur"
                );
                if sigma > 0.0 {
                    rayon::join(|| ga.blur(sigma), || gb.blur(sigma))
                } else {
                    (ga, gb)
                }
            }
            None => (ga, gb),
        };
        // Both directions at once: t2b→b2t and b2t→t2b.
        let fp = &self.params.flow;
        let (f, g) = rayon::join(|| dis_flow(&ga, &gb, fp), || dis_flow(&gb, &ga, fp));
        let t1 = Instant::now();
        let (ea, eb) = rayon::join(
            || velocity::evidence(&ga, &gb, &f, &g, false, &self.params),
            || velocity::evidence(&gb, &ga, &g, &f, true, &self.params),
        );
        let p = &self.params;
        let (va, vb) = if p.cross_view {
            // What each view measured, moved into the other's pixels along its flow.
            let (from_b, from_a) = rayon::join(|| eb.transferred(&g), || ea.transferred(&f));
            rayon::join(|| ea.plus(&from_b).field(p), || eb.plus(&from_a).field(p))
        } else {
            rayon::join(|| ea.field(p), || eb.field(p))
        };
        // Reduced-grid pixels → full-resolution pixels.
        let (kx, ky) = (w as f32 / sw as f32, h as f32 / sh as f32);
        let full = |v: Flow| Flow {
            u: v.u.map(|x| x * kx),
            v: v.v.map(|y| y * ky),
        };
        let v = (full(va), full(vb));
        let times = PrepareTimes {
            read_ms: 0.0,
            flow_ms: (t1 - t0).as_secs_f64() * 1e3,
            velocity_ms: t1.elapsed().as_secs_f64() * 1e3,
        };
        Pass {
            v,
            flows: (f, g),
            luma: ga,
            times,
        }
    }

    /// Both views' sample offsets for time `t` on the offset grid.
    fn offsets(&self, p: &PairViews, t: f64) -> (Flow, Flow) {
        let (w, h) = p.size;
        let (steps, ts) = (self.params.steps, view_times(t, p.sync));
        let grid = self.params.offset_grid(w, h);
        let (da, db) = rayon::join(
            || sample::offsets(&p.v.0, (w, h), grid, ts[0], false, steps),
            || sample::offsets(&p.v.1, (w, h), grid, ts[1], true, steps),
        );
        match (&self.params.hypotheses, &p.boundaries) {
            (Some(hp), Some(b)) => hypotheses::select(&da, &db, &p.v, b, (w, h), ts, hp),
            _ => (da, db),
        }
    }

    /// Both views' sample offsets `q − p` for time `t` at the full-resolution positions
    /// `(xs[i], ys[j])` of a `w × h` frame (the pair given to [`Self::velocities`]): the flow
    /// from the GS frame at `t` to each RS image, `(t2b, b2t)` on a `xs.len() × ys.len()` grid.
    pub fn offsets_at(
        &self,
        v: &Velocities,
        (w, h): (usize, usize),
        xs: &[f32],
        ys: &[f32],
        t: f64,
    ) -> (Flow, Flow) {
        let (va, vb) = (flow_of(&v.t2b), flow_of(&v.b2t));
        let (steps, ts) = (self.params.steps, view_times(t, self.params.sync()));
        par::install(|| {
            rayon::join(
                || sample::offsets_at(&va, (w, h), xs, ys, ts[0], false, steps),
                || sample::offsets_at(&vb, (w, h), xs, ys, ts[1], true, steps),
            )
        })
    }

    /// GS frame at normalised time `t`, `[1, 3, H, W]` (the pair given to [`Self::velocities`]).
    pub fn frame(&self, t2b: &Tensor, b2t: &Tensor, v: &Velocities, t: f64) -> Tensor {
        self.frames_with(t2b, b2t, v, &[t])
    }

    /// GS frames at `times` from prepared velocities → `[N, 3, H, W]`; the images are read
    /// once for all frames.
    pub fn frames_with(&self, t2b: &Tensor, b2t: &Tensor, v: &Velocities, times: &[f64]) -> Tensor {
        let views = self.views_with(t2b, b2t, v);
        self.render_tensor(&views, times, None)
            .to_device(t2b.device())
    }

    /// The frames at `times` of a prepared pair → `[N, 3, H, W]` on the CPU.
    pub fn render_tensor(
        &self,
        p: &PairViews,
        times: &[f64],
        correct: Option<&Correction<'_>>,
    ) -> Tensor {
        let (w, h) = p.size;
        let mut out = vec![0.0f32; times.len() * 3 * w * h];
        self.render(p, times, correct, &mut out);
        Tensor::from_slice(&out).view([times.len() as i64, 3, h as i64, w as i64])
    }

    /// Renders the frames at `times` of a prepared pair into `out` (`[N, 3, H, W]` planar RGB,
    /// `N = times.len()`), with an optional blend correction per frame.
    ///
    /// # Panics
    /// When `out` does not hold exactly `N` frames of the pair's size.
    pub fn render(
        &self,
        p: &PairViews,
        times: &[f64],
        correct: Option<&Correction<'_>>,
        out: &mut [f32],
    ) {
        let (w, h) = p.size;
        assert_eq!(
            out.len(),
            times.len() * 3 * w * h,
            "render: output of the wrong size"
        );
        for (&t, frame) in times.iter().zip(out.chunks_mut(3 * w * h)) {
            self.render_frame(p, t, correct, sample::FrameOut::Planar(frame));
        }
    }

    /// The frames at `times` of a prepared pair as interleaved 8-bit RGB (`3·W·H` bytes each,
    /// `round(255·v)`), with an optional blend correction per frame: what the server sends,
    /// without a float frame in between.
    pub fn render_rgb8(
        &self,
        p: &PairViews,
        times: &[f64],
        correct: Option<&Correction<'_>>,
    ) -> Vec<Vec<u8>> {
        let (w, h) = p.size;
        times
            .iter()
            .map(|&t| {
                let mut frame = vec![0u8; 3 * w * h];
                self.render_frame(p, t, correct, sample::FrameOut::Rgb8(&mut frame));
                frame
            })
            .collect()
    }

    /// One frame at `t` into `out`: its offsets, its correction, the rendering on this
    /// thread's pool.
    fn render_frame(
        &self,
        p: &PairViews,
        t: f64,
        correct: Option<&Correction<'_>>,
        out: sample::FrameOut<'_>,
    ) {
        let (da, db) = par::install(|| self.offsets(p, t));
        // The correction runs on this thread (libtorch tensors are not `Sync`).
        let planes = correct.map(|c| c(&da, &db, t));
        let corr = planes.as_ref().map(|[l, r, g, bl]| sample::BlendPlanes {
            logit: l,
            residual: [r, g, bl],
        });
        let tau = self.params.blend_tau as f32;
        let agree = sample::Agreement {
            tol: self.params.agree as f32,
            except: p.edges.as_deref(),
        };
        par::install(|| {
            let ts = view_times(t, p.sync);
            sample::render_into(&p.t2b, &p.b2t, &da, &db, ts, tau, agree, corr, out)
        });
    }

    /// GS frames of the pair `t2b`, `b2t` (`[1, 3, H, W]` RGB) at `times` → `[N, 3, H, W]`.
    pub fn frames(&self, t2b: &Tensor, b2t: &Tensor, times: &[f64]) -> Tensor {
        let views = self.prepare_views(t2b, b2t);
        self.render_tensor(&views, times, None)
            .to_device(t2b.device())
    }
}
