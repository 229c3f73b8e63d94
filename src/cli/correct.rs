//! `drsc correct`: one pair in, PNG frames + `frames.json` out.

use super::model_args::ModelArgs;
use super::values::{DepthArg, MethodArg};
use crate::imageio;
use crate::infer::correct_in_stream;
use crate::pair::RsPair;
pub use crate::timing::{FrameEntry, FramesJson};
use crate::timing::{Names, RawTiming, TimingSpec};
use crate::{Error, Result};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct CorrectArgs {
    /// The top-to-bottom RS image (PNG, JPEG, TIFF, BMP or WebP).
    #[arg(long)]
    pub t2b: PathBuf,
    /// The bottom-to-top RS image, same size.
    #[arg(long)]
    pub b2t: PathBuf,
    /// Output folder (created): frame_000.png … and frames.json.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub timing: TimingArgs,
    /// `auto` (default): the network for `--model`; without it, the embedded model or the
    /// geometric corrector, whichever its recorded evaluation scored higher. `network`: the
    /// learned DRSC model (`--model`, else the embedded one); `geometric`: the training-free
    /// corrector (no weights).
    #[arg(long, value_enum, default_value = "auto", env = "DRSC_METHOD")]
    pub method: MethodArg,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Rig calibration (`drsc calibrate`): b2t is oriented, warped and photometrically matched
    /// to t2b before correction.
    #[arg(long, env = "DRSC_RIG")]
    pub rig: Option<PathBuf>,
    /// The rig's trigger offset, in readouts: the b2t camera starts reading this long after
    /// t2b (negative: before), e.g. a 1.5 ms trigger delay on a 30 ms readout is 0.05. The
    /// frames' times stay on t2b's clock. Overrides the `--rig` file's `sync_offset`; the
    /// geometric corrector only.
    #[arg(long, allow_hyphen_values = true, value_parser = one_pair_sync_offset)]
    pub sync_offset: Option<f64>,
    /// Bits per sample of the frame PNGs: `auto` writes 16 when either input has more than 8
    /// (16-bit PNG or TIFF, float TIFF), so their precision is not rounded away.
    #[arg(long, value_enum, default_value = "auto")]
    pub depth: DepthArg,
}

/// How many frames, at which times. Exactly one of `--frames`, `--times`, `--fps`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TimingArgs {
    /// N frames at times k/(N−1) (default 9).
    #[arg(long, conflicts_with_all = ["times", "fps"])]
    pub frames: Option<usize>,
    /// Explicit normalised times in [0, 1], comma-separated (0 = first t2b row, 1 = last).
    #[arg(long, value_delimiter = ',', conflicts_with = "fps")]
    pub times: Option<Vec<f64>>,
    /// Output framerate; needs --readout-us.
    #[arg(long, requires = "readout_us")]
    pub fps: Option<f64>,
    /// Per-row readout time in microseconds (the readout window is (H−1)·R).
    #[arg(long)]
    pub readout_us: Option<f64>,
}

impl TimingArgs {
    /// The library's validated timing request (messages name these flags).
    ///
    /// # Errors
    /// [`crate::Error::InvalidArgument`] for conflicting or out-of-range values.
    pub fn spec(&self) -> Result<TimingSpec> {
        self.raw().validate(Names::CLI)
    }

    /// The flags as given, before validation.
    pub fn raw(&self) -> RawTiming {
        RawTiming {
            frames: self.frames,
            times: self.times.clone(),
            fps: self.fps,
            readout_us: self.readout_us,
        }
    }
}

pub fn run(a: CorrectArgs) -> Result<()> {
    crate::alloc::keep_freed_memory();
    let timing = a.timing.spec()?;
    let t2b = imageio::read(&a.t2b)?;
    let mut b2t = imageio::read(&a.b2t)?;
    let depth = a.depth.resolve(t2b.source_bits.max(b2t.source_bits));
    let mut sync_offset = 0.0;
    if let Some(path) = &a.rig {
        let rig = crate::rig::Rig::load(path)?;
        rig.check_size((b2t.width, b2t.height))?;
        b2t = imageio::RgbImage::from_tensor(&rig.apply(&b2t.to_tensor()))?;
        sync_offset = rig.sync_offset;
    }
    let pair =
        RsPair::from_images(&t2b, &b2t)?.with_sync_offset(a.sync_offset.unwrap_or(sync_offset))?;
    let (h, w) = pair.size();
    let schedule = timing.schedule(h)?;
    let spec = a.model.spec(a.method);
    if let Some(note) = spec.auto_note() {
        tracing::info!("{note}");
    }
    a.model.apply_threads()?;
    let corrector = spec.build(0)?;
    let info = corrector.info();
    let started = std::time::Instant::now();
    // A pair on its own: the rig's misalignment is measured on it alone (no stream to pool).
    let (frames, rig) = correct_in_stream(corrector.as_ref(), &pair, &schedule, None)?;
    tracing::info!(
        frames = schedule.len(),
        calls = schedule.calls.len(),
        secs = started.elapsed().as_secs_f64(),
        "corrected"
    );
    std::fs::create_dir_all(&a.out).map_err(|e| Error::io(&a.out, e))?;
    let mut json = FramesJson::new((w, h), &timing, info, &schedule.times);
    json.realigned = rig.realignment();
    json.sync_offset = (pair.sync_offset != 0.0).then_some(pair.sync_offset);
    json.bits = depth.bits();
    for entry in &json.frames {
        let img = imageio::RgbImage::from_tensor(&frames.get(entry.index as i64))?;
        imageio::write_png_depth(&img, &a.out.join(&entry.file), depth)?;
    }
    let path = a.out.join("frames.json");
    std::fs::write(&path, json.to_json()).map_err(|e| Error::io(&path, e))?;
    println!(
        "wrote {} frames ({}-bit PNG) to {}",
        schedule.len(),
        depth.bits(),
        a.out.display()
    );
    Ok(())
}

/// `--sync-offset` of one pair: a number of readouts. `auto` is refused with what to use
/// instead: one pair cannot tell the offset.
fn one_pair_sync_offset(s: &str) -> std::result::Result<f64, String> {
    if s == "auto" {
        return Err(
            "one pair cannot tell the trigger offset: measure it with `drsc calibrate \
                    --moving DIR` (or --moving-t2b-video), or let `correct-video --sync-offset \
                    auto` or `drsc stream --sync-offset auto` estimate it on many pairs"
                .into(),
        );
    }
    s.parse::<f64>()
        .map_err(|_| format!("{s:?} is not a number of readouts"))
}
