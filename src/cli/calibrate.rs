//! `drsc calibrate`: a rig file from pairs of a static scene (the spatial and photometric
//! mapping of b2t onto t2b) and, from pairs of a moving scene, the cameras' trigger offset.

use crate::data::readers;
use crate::imageio;
use crate::pair::bgr_to_rgb;
use crate::rig::{estimate_with, EstimateOptions, Rig, SyncPairs};
use crate::video::Decoder;
use crate::video_correct::{check_pairable, for_sampled_pairs};
use crate::{Error, Result};
use std::path::{Path, PathBuf};
use tch::Tensor;

/// At most this many moving pairs (spread over the folder) go into the offset's estimate.
const MAX_MOVING: usize = 32;
/// A shift fitted with the offset (no static pairs) smaller than this (px) is not written.
const MIN_SHIFT: f64 = 0.05;
/// At most this many frames (spread over the recording) are averaged into a static pair.
const MAX_STATIC: usize = 32;
/// A static recording whose first and last averaged t2b frames differ by more than this (mean
/// absolute difference of 8 × 8 block means, 8-bit levels) is not static: the average smears
/// what moved.
const STATIC_CHANGE: f64 = 3.0;

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// t2b image(s) of a static scene (repeat the flag for several pairs).
    #[arg(long, required_unless_present_any = ["moving", "moving_t2b_video", "t2b_video"])]
    pub t2b: Vec<PathBuf>,
    /// The b2t image(s), in the same order, as the b2t camera records them (unflipped).
    #[arg(long, required_unless_present_any = ["moving", "moving_t2b_video", "t2b_video"])]
    pub b2t: Vec<PathBuf>,
    /// Instead of --t2b/--b2t: a recorded t2b video of a static scene (any format ffmpeg reads;
    /// needs --b2t-video). Up to 32 frames spread over it are averaged, which removes most of
    /// the sensor noise and compression artefacts the match would otherwise fit.
    #[arg(long, requires = "b2t_video", conflicts_with_all = ["t2b", "b2t"])]
    pub t2b_video: Option<PathBuf>,
    /// The b2t video of the static scene, recorded with it (same size and frame rate).
    #[arg(long, requires = "t2b_video")]
    pub b2t_video: Option<PathBuf>,
    /// Pairs of a moving scene (a folder of `N_t2b.png` / `N_b2t.png`, or the RS-GOPRO
    /// layout): the cameras' trigger offset is estimated on them (`sync_offset` in the rig
    /// file). Pan or rotate the camera; pairs that move differently (left, then right) tell
    /// the offset from a residual shift of the rig when no static pairs are given.
    #[arg(long, conflicts_with = "moving_t2b_video")]
    pub moving: Option<PathBuf>,
    /// Instead of `--moving`: a recorded t2b video of a moving scene (any format ffmpeg
    /// reads; needs --moving-b2t-video). Up to 32 pairs spread over it go into the estimate.
    #[arg(long, requires = "moving_b2t_video")]
    pub moving_t2b_video: Option<PathBuf>,
    /// The b2t video, recorded with it (same size and frame rate, frame k with frame k).
    #[arg(long, requires = "moving_t2b_video")]
    pub moving_b2t_video: Option<PathBuf>,
    /// Start from this rig file instead of static pairs (with `--moving`: add the trigger
    /// offset to an existing calibration).
    #[arg(long, conflicts_with_all = ["t2b", "b2t", "t2b_video"])]
    pub rig: Option<PathBuf>,
    /// Fit only the homography: no lens-distortion field (`distortion` in the rig file), which
    /// is otherwise fitted on the static pairs and kept where it cuts the residual
    /// misalignment by a fifth or more.
    #[arg(long)]
    pub no_distortion: bool,
    /// Output rig file.
    #[arg(long, default_value = "rig.json")]
    pub out: PathBuf,
}

pub fn run(a: CalibrateArgs) -> Result<()> {
    let opts = EstimateOptions {
        distortion: !a.no_distortion,
    };
    let spatial = if let Some(path) = &a.rig {
        Some(Rig::load(path)?)
    } else if let (Some(t), Some(b)) = (&a.t2b_video, &a.b2t_video) {
        Some(static_video_calibration(t, b, opts)?)
    } else if a.t2b.is_empty() && a.b2t.is_empty() {
        None
    } else {
        Some(static_calibration(&a, opts)?)
    };
    let given = spatial.is_some();
    let mut moving = MovingPairs {
        rig: spatial,
        pairs: SyncPairs::new(),
    };
    let source = match (&a.moving, &a.moving_t2b_video, &a.moving_b2t_video) {
        (Some(dir), _, _) => {
            folder_pairs(dir, &mut moving)?;
            Some(dir.display().to_string())
        }
        (None, Some(t), Some(b)) => {
            video_pairs(t, b, &mut moving)?;
            Some(format!("{} and {}", t.display(), b.display()))
        }
        _ => None,
    };
    let rig =
        match (moving.rig.take(), source) {
            (Some(rig), None) => rig,
            (rig, Some(source)) => with_sync_offset(rig, given, &moving.pairs, &source)?,
            (None, None) => return Err(Error::InvalidArgument(
                "give static pairs (--t2b/--b2t or --t2b-video/--b2t-video), --rig, --moving or \
                 --moving-t2b-video"
                    .into(),
            )),
        };
    rig.save(&a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

/// The moving pairs of the offset's estimate, taken one at a time: each b2t aligned by the
/// rig (the identity, of the first pair's size, when there is none), then reduced
/// ([`SyncPairs`]), so no more than one full-resolution pair is held.
struct MovingPairs {
    rig: Option<Rig>,
    pairs: SyncPairs,
}

impl MovingPairs {
    /// Adds a pair `[3, H, W]` RGB.
    fn push(&mut self, t2b: &Tensor, b2t: &Tensor) -> Result<()> {
        let (h, w) = (t2b.size()[1] as usize, t2b.size()[2] as usize);
        let r = self.rig.get_or_insert_with(|| Rig::identity((w, h)));
        r.check_size((w, h))?;
        self.pairs.add(t2b, &r.apply(b2t))
    }
}

/// Up to [`MAX_MOVING`] moving pairs spread over the folder `dir`.
fn folder_pairs(dir: &Path, into: &mut MovingPairs) -> Result<()> {
    let data = readers::open(dir)?;
    if data.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no moving pairs found",
            dir.display()
        )));
    }
    let n = data.samples.len();
    let k = n.min(MAX_MOVING);
    for i in 0..k {
        let x = bgr_to_rgb(&readers::load(&data.samples[i * n / k], false)?.x, 1);
        into.push(&x.get(0), &x.get(1))?;
    }
    Ok(())
}

/// Up to [`MAX_MOVING`] pairs spread evenly over two recorded videos (frame k with frame k).
fn video_pairs(t2b: &Path, b2t: &Path, into: &mut MovingPairs) -> Result<()> {
    sample_recordings(t2b, b2t, MAX_MOVING, |x, y| {
        into.push(&x.to_tensor(), &y.to_tensor())
    })?;
    Ok(())
}

/// Hands up to `max` pairs spread evenly over two recordings (frame k with frame k) to `each`,
/// one at a time; returns how many were taken (at least one), every how many frames, and of
/// how many.
///
/// # Errors
/// Recordings that do not pair ([`check_pairable`]) or that give no frame, and `each`'s.
fn sample_recordings(
    t2b: &Path,
    b2t: &Path,
    max: usize,
    each: impl FnMut(imageio::Pixels, imageio::Pixels) -> Result<()>,
) -> Result<(usize, u64, u64)> {
    let mut a = Decoder::open(t2b, None, None)?;
    let mut b = Decoder::open(b2t, None, None)?;
    check_pairable(&a.info, &b.info)?;
    let frames = a.info.frames.min(b.info.frames).max(1);
    let step = frames.div_ceil(max as u64);
    let taken = for_sampled_pairs(&mut a, &mut b, step, max, each)?;
    if taken == 0 {
        return Err(Error::Video(format!(
            "{} / {}: no frames could be read",
            t2b.display(),
            b2t.display()
        )));
    }
    Ok((taken, step, frames))
}

/// `rig` (aligned by when `pairs` were added; `fix_shift`: it came from a calibration, so
/// its shift is known) with the trigger offset estimated on the moving `pairs` (read from
/// `source`).
fn with_sync_offset(
    rig: Option<Rig>,
    fix_shift: bool,
    pairs: &SyncPairs,
    source: &str,
) -> Result<Rig> {
    let mut rig = rig.ok_or_else(|| Error::Internal("no moving pair was read".into()))?;
    let e = pairs.estimate(fix_shift)?;
    println!(
        "trigger offset {:+.3} readouts (b2t starts reading {} t2b) from {} moving pair(s), \
         {} flow vectors; model cost {:.4} against {:.4} with simultaneous cameras, \
         sharpness {:.3}{}",
        e.offset,
        if e.offset >= 0.0 { "after" } else { "before" },
        e.pairs,
        e.points,
        e.cost,
        e.cost_at_zero,
        e.spread,
        if fix_shift {
            String::new()
        } else {
            format!(
                "; residual shift of the rig ({:.2}, {:.2}) px",
                e.shift.0, e.shift.1
            )
        }
    );
    if !e.tells() {
        let w = "the moving pairs hardly tell the trigger offset apart (too little motion, or, \
                 without static pairs, the same motion in every pair): the offset is uncertain";
        tracing::warn!("{w}");
        eprintln!("drsc calibrate: warning: {w}");
    }
    rig.sync_offset = e.rounded();
    if !fix_shift && e.shift.0.hypot(e.shift.1) > MIN_SHIFT {
        // No spatial calibration was given: the fitted shift is the rig's (t2b pixel x shows
        // what b2t shows at x + shift).
        rig.homography[0][2] += e.shift.0;
        rig.homography[1][2] += e.shift.1;
    }
    let note = format!("trigger offset from {} moving pair(s) of {source}", e.pairs);
    rig.note = Some(match rig.note.take() {
        Some(n) => format!("{n}; {note}"),
        None => note,
    });
    Ok(rig)
}

/// The spatial and photometric calibration from the static pairs of `a`.
fn static_calibration(a: &CalibrateArgs, opts: EstimateOptions) -> Result<Rig> {
    if a.t2b.len() != a.b2t.len() {
        return Err(Error::InvalidArgument(format!(
            "{} --t2b images but {} --b2t images: give them in pairs",
            a.t2b.len(),
            a.b2t.len()
        )));
    }
    let mut pairs = Vec::new();
    for (t, b) in a.t2b.iter().zip(&a.b2t) {
        let (ti, bi) = (imageio::read(t)?, imageio::read(b)?);
        if (ti.width, ti.height) != (bi.width, bi.height) {
            return Err(Error::InvalidImage(format!(
                "{} is {}x{} but {} is {}x{}",
                t.display(),
                ti.width,
                ti.height,
                b.display(),
                bi.width,
                bi.height
            )));
        }
        pairs.push((ti.to_tensor(), bi.to_tensor()));
    }
    spatial_rig(&pairs, opts)
}

/// The spatial and photometric calibration from two recordings of a static scene: up to
/// [`MAX_STATIC`] frames spread over them, averaged per camera into one pair (running sums:
/// one frame of each camera in memory at a time).
fn static_video_calibration(t2b: &Path, b2t: &Path, opts: EstimateOptions) -> Result<Rig> {
    // On 8 × 8 block means: sensor noise mostly averages out, a moving scene does not.
    let blocks = |t: &Tensor| {
        t.unsqueeze(0)
            .avg_pool2d([8, 8], [8, 8], [0, 0], true, true, None)
    };
    let mut sums: Option<(Tensor, Tensor)> = None;
    let (mut first, mut last) = (None, None);
    let (n, step, frames) = sample_recordings(t2b, b2t, MAX_STATIC, |x, y| {
        let (x, y) = (x.to_tensor(), y.to_tensor());
        let coarse = blocks(&x);
        first.get_or_insert_with(|| coarse.shallow_clone());
        last = Some(coarse);
        sums = Some(match sums.take() {
            Some((sx, sy)) => (sx + x, sy + y),
            None => (x, y),
        });
        Ok(())
    })?;
    let (Some((sx, sy)), Some(first), Some(last)) = (sums, first, last) else {
        return Err(Error::Internal("no frame was averaged".into()));
    };
    let change = f64::try_from((first - last).abs().mean(tch::Kind::Float))
        .map_err(|e| Error::Internal(e.to_string()))?
        * 255.0;
    if change > STATIC_CHANGE {
        let w = format!(
            "{}: the scene changes by {change:.1} levels on average between the first and the \
             last frame used: calibrate on a static scene (a still rig, nothing moving)",
            t2b.display()
        );
        tracing::warn!("{w}");
        eprintln!("drsc calibrate: warning: {w}");
    }
    let pair = (sx / n as f64, sy / n as f64);
    println!("static recordings: {n} frame(s) averaged per camera (one in {step} of {frames})");
    let mut rig = spatial_rig(&[pair], opts)?;
    rig.note = Some(format!(
        "drsc calibrate from {n} averaged frames of the static recordings {} and {}",
        t2b.display(),
        b2t.display()
    ));
    Ok(rig)
}

/// The spatial and photometric calibration from static `pairs` (`[3, H, W]` RGB), reported.
fn spatial_rig(pairs: &[(Tensor, Tensor)], opts: EstimateOptions) -> Result<Rig> {
    let cal = estimate_with(pairs, opts)?;
    let m = cal.rig.homography;
    println!(
        "static pairs: orientation {:?}, homography [{:.5} {:.5} {:.3}; {:.5} {:.5} {:.3}; {:.2e} {:.2e} 1], \
         gain {:.3?}, offset {:.3?}; residual misalignment {:.3} px, photometric RMSE {:.2} (8-bit)",
        cal.rig.orientation,
        m[0][0],
        m[0][1],
        m[0][2],
        m[1][0],
        m[1][1],
        m[1][2],
        m[2][0],
        m[2][1],
        cal.rig.gain,
        cal.rig.offset,
        cal.residual_px,
        cal.photometric_rmse
    );
    match (&cal.rig.distortion, cal.distortion_residuals) {
        (Some(d), Some((before, after))) => println!(
            "lens distortion: a {}x{} field up to {:.2} px (residual {before:.3} px with the \
             homography alone, {after:.3} px with the field)",
            d.grid[0],
            d.grid[1],
            d.max_px()
        ),
        (None, Some((before, after))) => println!(
            "lens distortion: none measured (a field would leave {after:.3} px against \
             {before:.3} px; not kept)"
        ),
        _ => {}
    }
    for w in &cal.warnings {
        tracing::warn!("{w}");
        eprintln!("drsc calibrate: warning: {w}");
    }
    Ok(cal.rig)
}
