//! `drsc correct`: one pair in, PNG frames + `frames.json` out.

use super::model_args::ModelArgs;
use crate::geometric::GeometricCorrector;
use crate::imageio;
use crate::infer::{Corrector, RsPair, Schedule};
use crate::{Error, Result};
use serde::Serialize;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct CorrectArgs {
    /// The top-to-bottom RS image (PNG or JPEG).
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
    /// `network`: the learned DRSC model; `geometric`: the training-free corrector (no weights).
    #[arg(long, value_enum, default_value = "network")]
    pub method: Method,
    #[command(flatten)]
    pub model: ModelArgs,
}

/// Which corrector to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    Network,
    Geometric,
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
    /// The schedule for an image of height `h`.
    pub fn schedule(&self, h: usize) -> Result<Schedule> {
        if let Some(t) = &self.times {
            return Schedule::from_times(t);
        }
        if let Some(fps) = self.fps {
            let r = self
                .readout_us
                .ok_or_else(|| Error::InvalidArgument("--fps needs --readout-us".into()))?;
            return Schedule::from_fps(fps, r, h);
        }
        Schedule::uniform(self.frames.unwrap_or(9))
    }
}

/// One entry of `frames.json`.
#[derive(Debug, Serialize)]
pub struct FrameEntry {
    pub index: usize,
    pub file: String,
    /// Normalised scan time in [0, 1].
    pub time: f64,
    /// Microseconds after the first t2b row's exposure, when the readout is known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offset_us: Option<f64>,
}

/// `frames.json`.
#[derive(Debug, Serialize)]
pub struct FramesJson {
    pub width: usize,
    pub height: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub readout_us: Option<f64>,
    /// The model's description (`ModelInfo`), or `{"method": "geometric"}`.
    pub model: serde_json::Value,
    pub frames: Vec<FrameEntry>,
}

pub fn run(a: CorrectArgs) -> Result<()> {
    let t2b = imageio::read(&a.t2b)?;
    let b2t = imageio::read(&a.b2t)?;
    let pair = RsPair::from_images(&t2b, &b2t)?;
    let (h, w) = pair.size();
    let schedule = a.timing.schedule(h)?;
    let started = std::time::Instant::now();
    let (frames, info) = match a.method {
        Method::Network => {
            let model = a.model.load()?;
            let info = serde_json::to_value(&model.info).unwrap_or_default();
            let corrector = Corrector::new(model).with_precision(a.model.precision);
            (corrector.correct(&pair, &schedule)?, info)
        }
        Method::Geometric => {
            let frames = GeometricCorrector::default().correct(&pair, &schedule)?;
            (frames, serde_json::json!({"method": "geometric"}))
        }
    };
    tracing::info!(
        frames = schedule.len(),
        calls = schedule.calls.len(),
        secs = started.elapsed().as_secs_f64(),
        "corrected"
    );
    std::fs::create_dir_all(&a.out).map_err(|e| Error::io(&a.out, e))?;
    let window = a.timing.readout_us.map(|r| (h as f64 - 1.0) * r);
    let mut entries = Vec::new();
    for (i, &t) in schedule.times.iter().enumerate() {
        let file = format!("frame_{i:03}.png");
        let img = imageio::RgbImage::from_tensor(&frames.get(i as i64))?;
        imageio::write_png(&img, &a.out.join(&file))?;
        entries.push(FrameEntry {
            index: i,
            file,
            time: t,
            offset_us: window.map(|w| t * w),
        });
    }
    let json = FramesJson {
        width: w,
        height: h,
        readout_us: a.timing.readout_us,
        model: info,
        frames: entries,
    };
    let path = a.out.join("frames.json");
    let text = serde_json::to_string_pretty(&json)
        .map_err(|e| Error::InvalidArgument(format!("frames.json: {e}")))?;
    std::fs::write(&path, text + "\n").map_err(|e| Error::io(&path, e))?;
    println!("wrote {} frames to {}", schedule.len(), a.out.display());
    Ok(())
}
