//! `correct-video`: two RS videos in, a GS video (or a folder of PNG frames) out, streamed
//! through the engine — the same worker pool and batched correction path the server uses.
//!
//! Memory is flat in the video's length: both inputs are decoded one frame at a time by ffmpeg
//! children ([`crate::video::Decoder`]), at most `window` pairs are in the engine at once, and
//! results are written in order as soon as the oldest pair is done, into an ffmpeg encoder and a
//! manifest written as it goes ([`manifest::ManifestWriter`]).

pub mod manifest;
mod sync;

pub use sync::SyncOffset;

use crate::engine::{EngineError, Infer, Job};
use crate::geometric::align::Misalignment;
use crate::geometric::RigTracker;
use crate::imageio::{Depth, Pixels};
use crate::model_info::ModelInfo;
use crate::rig::Rig;
use crate::schedule::Schedule;
use crate::timing::{Names, RawTiming};
use crate::video::{Codec, Decoder, Encoder, Rational, VideoInfo};
use crate::{Error, Result};
use manifest::{ManifestWriter, VideoFrameEntry};
use serde::Serialize;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Where the GS frames go.
#[derive(Debug, Clone)]
pub enum VideoOutput {
    /// A video file (container from the extension) and its manifest `<stem>.frames.json`.
    Video {
        path: PathBuf,
        codec: Codec,
        crf: u8,
    },
    /// `frame_000000.png …` and `frames.json` in a folder.
    Frames { dir: PathBuf },
}

impl VideoOutput {
    /// Where the manifest goes.
    pub fn manifest_path(&self) -> PathBuf {
        match self {
            VideoOutput::Video { path, .. } => {
                let stem = path.file_stem().unwrap_or_default().to_string_lossy();
                path.with_file_name(format!("{stem}.frames.json"))
            }
            VideoOutput::Frames { dir } => dir.join("frames.json"),
        }
    }
}

/// Which GS frames each pair gives.
#[derive(Debug, Clone, PartialEq)]
pub enum FramesPerPair {
    /// One frame at this normalised scan time: a GS video at the cameras' rate.
    Time(f64),
    /// `N` frames at k/(N−1); the output plays at N × the input rate.
    Frames(usize),
    /// Frames `1/fps` apart across the readout window (needs the readout); the output plays at
    /// `fps`.
    Fps(f64),
}

/// Settings of [`correct_video`].
#[derive(Debug, Clone)]
pub struct VideoJob {
    pub t2b: PathBuf,
    pub b2t: PathBuf,
    pub output: VideoOutput,
    pub per_pair: FramesPerPair,
    /// Per-row readout time, µs (required by [`FramesPerPair::Fps`]; makes times absolute).
    pub readout_us: Option<f64>,
    /// Seconds into both videos where processing starts (at the first frame at or after it).
    pub start: Option<f64>,
    /// Seconds of video to process.
    pub duration: Option<f64>,
    /// `K > 0`: b2t frame K pairs with t2b frame 0 (the b2t camera started K frames earlier);
    /// `K < 0`: t2b frame |K| pairs with b2t frame 0.
    pub offset_frames: i64,
    /// Pairs in the engine at once (decoding runs ahead of correction by this much).
    pub window: usize,
    /// Rig calibration applied to every b2t frame before correction.
    pub rig: Option<Rig>,
    /// The rig's trigger offset ([`crate::pair::RsPair::sync_offset`]): the rig file's, a
    /// given one, or estimated on the first pairs.
    pub sync_offset: SyncOffset,
    /// Bits per sample of the GS frames; `None`: 16 when either video has more than 8 (a
    /// 10-, 12- or 16-bit source) and the output holds them (PNG frames, FFV1, PNG codec),
    /// else 8.
    pub depth: Option<Depth>,
}

/// Progress after each written pair.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub pairs_done: u64,
    /// Pairs expected (from the streams' frame counts; 0 when unknown).
    pub pairs_total: u64,
    pub frames_written: u64,
}

/// What [`correct_video`] did; also the manifest's closing fields.
#[derive(Debug, Clone, Serialize)]
pub struct VideoSummary {
    pub pairs: u64,
    /// GS frames written.
    pub gs_frames: u64,
    pub output_fps: String,
    /// Stopped early by Ctrl-C / SIGTERM (the output holds every pair finished until then).
    pub interrupted: bool,
    /// Frames left unpaired at the end of the longer input (the common part was processed).
    pub unpaired_t2b_frames: u64,
    pub unpaired_b2t_frames: u64,
    pub seconds: f64,
    pub pairs_per_second: f64,
    /// Peak resident memory of this process (`VmHWM`), MB; ffmpeg children not included.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_rss_mb: Option<f64>,
    /// Pairs whose b2t frame was resampled onto t2b (the rig's misalignment measured on the
    /// video; `frames.json` says by what, per frame) …
    pub realigned_pairs: u64,
    /// … and the misalignment pooled over the last pairs at the end, when there is one (a
    /// calibration, `drsc calibrate` then `--rig`, would remove it before correction).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rig_misalignment: Option<Misalignment>,
    pub manifest: PathBuf,
}

#[derive(Serialize)]
struct Header<'a> {
    t2b: &'a Path,
    b2t: &'a Path,
    width: usize,
    height: usize,
    input_fps: String,
    output_fps: String,
    frames_per_pair: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    readout_us: Option<f64>,
    start_s: f64,
    offset_frames: i64,
    #[serde(skip_serializing_if = "Option::is_none")]
    codec: Option<Codec>,
    /// Bits per sample of the GS frames as stored (10 for 16-bit frames in H.264).
    bits: u8,
    model: &'a ModelInfo,
    #[serde(skip_serializing_if = "Option::is_none")]
    rig: Option<&'a Rig>,
    /// The trigger offset the pairs were corrected with (readouts; absent: 0).
    #[serde(skip_serializing_if = "Option::is_none")]
    sync_offset: Option<f64>,
}

/// Checks that two probed inputs can be paired: same size and frame rate.
///
/// # Errors
/// [`Error::Video`] naming both values when they differ.
pub fn check_pairable(t2b: &VideoInfo, b2t: &VideoInfo) -> Result<()> {
    if (t2b.width, t2b.height) != (b2t.width, b2t.height) {
        return Err(Error::Video(format!(
            "the t2b video is {}x{} but the b2t video is {}x{}: both cameras of a rig must \
             record the same frame size",
            t2b.width, t2b.height, b2t.width, b2t.height
        )));
    }
    let (a, b) = (t2b.fps.as_f64(), b2t.fps.as_f64());
    if (a - b).abs() > 1e-3 * a.max(b) {
        return Err(Error::Video(format!(
            "the t2b video runs at {} fps but the b2t video at {} fps: the two cameras must be \
             synchronized (same frame rate)",
            t2b.fps, b2t.fps
        )));
    }
    Ok(())
}

/// Hands every `step`-th pair of two decoders (frame k with frame k, from where they stand)
/// to `each`, one at a time, until `max` pairs are taken or either video ends; returns how
/// many were taken.
///
/// # Errors
/// The decoders' errors and `each`'s.
pub fn for_sampled_pairs(
    t2b: &mut Decoder,
    b2t: &mut Decoder,
    step: u64,
    max: usize,
    mut each: impl FnMut(Pixels, Pixels) -> Result<()>,
) -> Result<usize> {
    let (mut taken, mut k) = (0usize, 0u64);
    while taken < max {
        let (Some(a), Some(b)) = (t2b.next_pixels()?, b2t.next_pixels()?) else {
            break;
        };
        if k % step.max(1) == 0 {
            each(a, b)?;
            taken += 1;
        }
        k += 1;
    }
    Ok(taken)
}

fn schedule_of(per_pair: &FramesPerPair, readout_us: Option<f64>, h: usize) -> Result<Schedule> {
    match *per_pair {
        FramesPerPair::Time(t) => Schedule::from_times(&[t]),
        FramesPerPair::Frames(n) => RawTiming {
            frames: Some(n),
            readout_us,
            ..Default::default()
        }
        .validate(Names::CLI)?
        .schedule(h),
        FramesPerPair::Fps(fps) => RawTiming {
            fps: Some(fps),
            readout_us,
            ..Default::default()
        }
        .validate(Names::CLI)?
        .schedule(h),
    }
}

fn output_fps(per_pair: &FramesPerPair, input: Rational, n: usize) -> Result<Rational> {
    match *per_pair {
        FramesPerPair::Time(_) => Ok(input),
        FramesPerPair::Frames(_) => Ok(input.times(n as u64)),
        FramesPerPair::Fps(f) => Rational::from_f64(f)
            .ok_or_else(|| Error::InvalidArgument(format!("--fps must be > 0, got {f}"))),
    }
}

fn engine_error(pair: u64, e: EngineError) -> Error {
    match e {
        EngineError::Invalid(m) => Error::InvalidImage(format!("pair {pair}: {m}")),
        e => Error::Video(format!("pair {pair}: {e}")),
    }
}

/// Peak resident set size of this process in MB (Linux `VmHWM`).
pub fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// The b2t frame, aligned by the rig if there is one.
fn align_b2t(rig: Option<&Rig>, raw: Pixels) -> Result<Pixels> {
    match rig {
        Some(rig) => rig.apply_pixels(&raw),
        None => Ok(raw),
    }
}

/// Sink of GS frames: the encoder or the PNG folder.
enum Sink {
    Video(Encoder),
    Frames(PathBuf),
}

/// Corrects every pair of two synchronized RS videos with `engine` (which must be ready) and
/// writes the GS frames in order. Stops early, leaving complete output, when `stop` is set: no
/// new pair is read, the pairs already in the engine are finished and written, the encoder is
/// closed cleanly.
///
/// # Errors
/// Mismatched or unreadable inputs, bad timing, ffmpeg or engine failures; all name the problem.
pub fn correct_video(
    job: &VideoJob,
    engine: &dyn Infer,
    model: &ModelInfo,
    stop: &AtomicBool,
    mut progress: impl FnMut(Progress),
) -> Result<VideoSummary> {
    if job.window == 0 {
        return Err(Error::InvalidArgument("--window must be at least 1".into()));
    }
    for (name, v) in [("--start", job.start), ("--duration", job.duration)] {
        if let Some(v) = v {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "{name} must be ≥ 0 s, got {v}"
                )));
            }
        }
    }
    let mut t2b = Decoder::open(&job.t2b, job.start, job.duration)?;
    let mut b2t = Decoder::open(&job.b2t, job.start, job.duration)?;
    check_pairable(&t2b.info, &b2t.info)?;
    let (w, h) = (t2b.info.width, t2b.info.height);
    crate::pair::check_size(h, w)?;
    if let Some(rig) = &job.rig {
        rig.check_size((w, h))?;
    }
    let schedule = schedule_of(&job.per_pair, job.readout_us, h)?;
    let depth = match (job.depth, &job.output) {
        (Some(d), _) => d,
        (None, VideoOutput::Video { codec, .. }) => {
            codec.default_depth(t2b.info.bits.max(b2t.info.bits))
        }
        (None, VideoOutput::Frames { .. }) => Depth::keeping(t2b.info.bits.max(b2t.info.bits)),
    };
    let n = schedule.len();
    let in_fps = t2b.info.fps;
    let out_fps = output_fps(&job.per_pair, in_fps, n)?;
    let (skip_t2b, skip_b2t) = if job.offset_frames >= 0 {
        (0, job.offset_frames as u64)
    } else {
        (job.offset_frames.unsigned_abs(), 0)
    };
    let start = job.start.unwrap_or(0.0);
    // ffmpeg starts at the first frame at or after `start` (constant frame rate assumed).
    let first_frame = (start * in_fps.as_f64() - 1e-6).ceil().max(0.0) as u64;
    // Expected pairs, for the progress bar and the length warning.
    let avail = |info: &VideoInfo, skip: u64| {
        let after_start = info.frames.saturating_sub(first_frame);
        let limited = match job.duration {
            Some(d) => after_start.min((d * info.fps.as_f64()).ceil() as u64),
            None => after_start,
        };
        limited.saturating_sub(skip)
    };
    let (avail_t2b, avail_b2t) = (avail(&t2b.info, skip_t2b), avail(&b2t.info, skip_b2t));
    if avail_t2b != avail_b2t && t2b.info.frames > 0 && b2t.info.frames > 0 {
        tracing::warn!(
            t2b = avail_t2b,
            b2t = avail_b2t,
            "the inputs differ in length: processing the common {} pairs",
            avail_t2b.min(avail_b2t)
        );
    }
    let total = avail_t2b.min(avail_b2t);
    let sync_offset = match job.sync_offset {
        SyncOffset::Rig => job.rig.as_ref().map_or(0.0, |r| r.sync_offset),
        SyncOffset::Fixed(d) => d,
        SyncOffset::Estimate => sync::estimate(job, (skip_t2b, skip_b2t))?,
    };
    crate::pair::check_sync_offset(sync_offset)?;
    if t2b.skip(skip_t2b)? < skip_t2b || b2t.skip(skip_b2t)? < skip_b2t {
        return Err(Error::InvalidArgument(format!(
            "--offset-frames {} skips past the end of a video",
            job.offset_frames
        )));
    }

    let manifest_path = job.output.manifest_path();
    let mut sink = match &job.output {
        VideoOutput::Video { path, codec, crf } => Sink::Video(Encoder::create_with_depth(
            path,
            (w, h),
            out_fps,
            *codec,
            *crf,
            depth,
        )?),
        VideoOutput::Frames { dir } => {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            Sink::Frames(dir.clone())
        }
    };
    let header = Header {
        t2b: &job.t2b,
        b2t: &job.b2t,
        width: w,
        height: h,
        input_fps: in_fps.to_string(),
        output_fps: out_fps.to_string(),
        frames_per_pair: n,
        readout_us: job.readout_us,
        start_s: start,
        offset_frames: job.offset_frames,
        codec: match &job.output {
            VideoOutput::Video { codec, .. } => Some(*codec),
            VideoOutput::Frames { .. } => None,
        },
        bits: match &job.output {
            VideoOutput::Video { codec, .. } => codec.stored_bits(depth),
            VideoOutput::Frames { .. } => depth.bits(),
        },
        model,
        rig: job.rig.as_ref(),
        sync_offset: (sync_offset != 0.0).then_some(sync_offset),
    };
    let mut manifest = ManifestWriter::create(&manifest_path, &header)?;
    tracing::info!(
        width = w,
        height = h,
        input_fps = %in_fps,
        output_fps = %out_fps,
        frames_per_pair = n,
        pairs = total,
        "correcting video"
    );

    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .map_err(|e| Error::io("tokio runtime", e))?;
    let window_us = job.readout_us.map(|r| (h as f64 - 1.0) * r);
    let started = Instant::now();
    let mut inflight = VecDeque::new();
    let (mut next_pair, mut pairs_done, mut written) = (0u64, 0u64, 0u64);
    let mut eof = false;
    let mut interrupted = false;
    // One rig for the whole video: its misalignment pools over the pairs.
    let (mut tracker, mut realigned_pairs) = (RigTracker::new(), 0u64);
    let (mut unpaired_t2b, mut unpaired_b2t) = (0u64, 0u64);
    loop {
        if !eof && !interrupted && stop.load(Ordering::SeqCst) {
            interrupted = true;
            tracing::warn!(
                in_flight = inflight.len(),
                "interrupted: finishing the pairs in flight and closing the output"
            );
        }
        if !eof && !interrupted && inflight.len() < job.window {
            match (t2b.next_pixels()?, b2t.next_pixels()?) {
                (Some(a), Some(b)) => {
                    let job = Job {
                        rig_hint: tracker.hint(),
                        depth,
                        t2b: a,
                        b2t: align_b2t(job.rig.as_ref(), b)?,
                        schedule: schedule.clone(),
                        deadline: None,
                        method: None,
                        sync_offset,
                    };
                    let ticket = engine.submit(job).map_err(|e| engine_error(next_pair, e))?;
                    inflight.push_back((next_pair, ticket));
                    next_pair += 1;
                }
                (a, b) => {
                    eof = true;
                    // What the longer input has left, from its frame count (not decoded).
                    if a.is_some() {
                        unpaired_t2b = avail_t2b.saturating_sub(next_pair).max(1);
                    }
                    if b.is_some() {
                        unpaired_b2t = avail_b2t.saturating_sub(next_pair).max(1);
                    }
                }
            }
            continue;
        }
        let Some((pair, ticket)) = inflight.pop_front() else {
            break;
        };
        let out = rt.block_on(ticket).map_err(|e| engine_error(pair, e))?;
        let pair_time_s = (first_frame + pair + skip_t2b) as f64 / in_fps.as_f64();
        tracker.record(&out.rig);
        let realigned = out.rig.realignment();
        realigned_pairs += u64::from(realigned.is_some());
        for (rgb, &time) in out.frames.iter().zip(&out.times) {
            let file = match &mut sink {
                Sink::Video(enc) => {
                    enc.write_frame(rgb)?;
                    None
                }
                Sink::Frames(dir) => {
                    let name = format!("frame_{written:06}.png");
                    let path = dir.join(&name);
                    let png = crate::imageio::png_interleaved(rgb, w, h, out.depth, false)?;
                    std::fs::write(&path, png).map_err(|e| Error::io(&path, e))?;
                    Some(name)
                }
            };
            let offset_us = window_us.map(|win| time * win);
            manifest.frame(&VideoFrameEntry {
                index: written,
                file,
                pair,
                time,
                pair_time_s,
                offset_us,
                time_s: offset_us.map(|o| pair_time_s + o * 1e-6),
                realigned,
            })?;
            written += 1;
        }
        pairs_done += 1;
        progress(Progress {
            pairs_done,
            pairs_total: total,
            frames_written: written,
        });
    }
    if let Sink::Video(enc) = sink {
        enc.finish()?;
    }
    if unpaired_t2b + unpaired_b2t > 0 {
        tracing::warn!(
            unpaired_t2b,
            unpaired_b2t,
            pairs = pairs_done,
            "the inputs differ in length: processed the common part only"
        );
    }
    let seconds = started.elapsed().as_secs_f64();
    let summary = VideoSummary {
        pairs: pairs_done,
        gs_frames: written,
        output_fps: out_fps.to_string(),
        interrupted,
        unpaired_t2b_frames: unpaired_t2b,
        unpaired_b2t_frames: unpaired_b2t,
        seconds,
        pairs_per_second: pairs_done as f64 / seconds.max(1e-9),
        peak_rss_mb: peak_rss_mb(),
        realigned_pairs,
        rig_misalignment: tracker.hint(),
        manifest: manifest_path,
    };
    manifest.finish(&summary)?;
    Ok(summary)
}
