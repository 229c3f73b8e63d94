//! Streaming a recorded pair of RS videos to a server as a rig would: frames decoded one at a
//! time, sent as PNG pairs over `GET /v1/stream` (paced at the videos' frame rate with `live`),
//! GS frames received as raw RGB and written to a video with its manifest as they arrive.

use super::stream::{run_source, Outcome, PairBytes, PairResult, StreamOptions, StreamReport};
use crate::imageio::Depth;
use crate::proto::v1;
use crate::timing::{FrameTimes, Names, RawTiming};
use crate::video::{Codec, Decoder, Encoder, Rational};
use crate::video_correct::check_pairable;
use crate::video_correct::manifest::{ManifestWriter, VideoFrameEntry};
use crate::{Error, Result};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;

/// What to stream and where the GS video goes.
#[derive(Debug, Clone)]
pub struct VideoStream {
    pub t2b: PathBuf,
    pub b2t: PathBuf,
    /// The GS video; its manifest goes to `<stem>.frames.json` beside it.
    pub out: PathBuf,
    pub codec: Codec,
    pub crf: u8,
    /// Frame times per pair; without frames/times/fps, one frame at 0.5.
    /// Frame times as given (one frame at t = ½ per pair when none is asked for).
    pub timing: RawTiming,
    pub policy: v1::DropPolicy,
    pub window: u32,
    /// Send one pair per frame period of the videos (a live rig) instead of as fast as the
    /// credits allow.
    pub live: bool,
    /// API token for servers started with `--api-keys-file`.
    pub token: Option<String>,
    /// Server corrector, rig calibration and trigger offset, as in [`StreamOptions`].
    pub method: Option<String>,
    pub rig: Option<String>,
    pub sync_offset: Option<f64>,
    pub estimate_sync_offset: bool,
}

/// The stream's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct VideoStreamSummary {
    pub pairs_sent: u64,
    pub pairs_done: u64,
    pub pairs_dropped: u64,
    pub pairs_failed: u64,
    pub gs_frames: u64,
    pub output_fps: String,
    /// The trigger offset the server corrected the pairs with (readouts; its `Ready`).
    pub sync_offset: f64,
    /// The server's estimate of it on the stream's pairs (`--sync-offset auto`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sync_estimate: Option<super::stream::SyncEstimateOut>,
    pub wall_s: f64,
    pub manifest: PathBuf,
    pub errors: Vec<String>,
}

/// A decoded video frame as PNG, at its depth (a 10- or 12-bit source's frames go up as
/// 16-bit PNGs, so the server corrects them at full precision).
fn png(px: &crate::imageio::Pixels) -> Result<Vec<u8>> {
    use crate::imageio::{png_interleaved, Samples};
    let (w, h) = (px.width, px.height);
    match &px.samples {
        Samples::U8(rgb) => png_interleaved(rgb, w, h, Depth::Eight, true),
        Samples::U16(v) => {
            let be: Vec<u8> = v.iter().flat_map(|s| s.to_be_bytes()).collect();
            png_interleaved(&be, w, h, Depth::Sixteen, true)
        }
    }
    .map_err(|e| Error::Video(format!("encoding a frame as PNG: {e}")))
}

/// Streams the two videos to `url` and writes the GS video.
///
/// # Errors
/// Mismatched or unreadable videos, connection failures, a refused config, ffmpeg failures.
pub async fn stream_videos(url: &str, job: &VideoStream) -> Result<VideoStreamSummary> {
    let mut t2b = Decoder::open(&job.t2b, None, None)?;
    let mut b2t = Decoder::open(&job.b2t, None, None)?;
    check_pairable(&t2b.info, &b2t.info)?;
    let (w, h) = (t2b.info.width, t2b.info.height);
    let fps = t2b.info.fps;
    let mut raw = job.timing.clone();
    if raw.frames.is_none() && raw.times.is_none() && raw.fps.is_none() {
        raw.times = Some(vec![0.5]);
    }
    let timing = raw.validate(Names::CLI)?;
    let n = timing.frame_count(h)?;
    let out_fps = match *timing.frames() {
        FrameTimes::Fps(f) => Rational::from_f64(f)
            .ok_or_else(|| Error::InvalidArgument(format!("--fps must be > 0, got {f}")))?,
        _ => fps.times(n as u64),
    };
    // A deep source (10 bits or more) stays deep where the output holds it (FFV1, PNG): its
    // pairs go up as 16-bit PNGs and the frames come back as raw RGB16, as `correct-video` keeps
    // them.
    let depth = job.codec.default_depth(t2b.info.bits.max(b2t.info.bits));
    let encoding = match depth {
        Depth::Eight => v1::Encoding::RawRgb8,
        Depth::Sixteen => v1::Encoding::RawRgb16,
    };
    let mut enc = Encoder::create_with_depth(&job.out, (w, h), out_fps, job.codec, job.crf, depth)?;
    let stem = job.out.file_stem().unwrap_or_default().to_string_lossy();
    let manifest_path = job.out.with_file_name(format!("{stem}.frames.json"));
    let mut manifest = ManifestWriter::create(
        &manifest_path,
        &serde_json::json!({
            "t2b": job.t2b, "b2t": job.b2t, "width": w, "height": h,
            "input_fps": fps.to_string(), "output_fps": out_fps.to_string(),
            "frames_per_pair": n, "readout_us": timing.readout_us(), "server": url,
            "bits": job.codec.stored_bits(depth),
        }),
    )?;
    let period_ns = 1e9 / fps.as_f64();
    let mut seq = 0u64;
    let source = std::iter::from_fn(|| {
        let pair = (|| -> Result<Option<PairBytes>> {
            let (Some(a), Some(b)) = (t2b.next_pixels()?, b2t.next_pixels()?) else {
                return Ok(None);
            };
            let p = PairBytes {
                seq,
                capture_ts_ns: (seq as f64 * period_ns).round() as i64,
                t2b: png(&a)?,
                b2t: png(&b)?,
            };
            seq += 1;
            Ok(Some(p))
        })();
        pair.transpose()
    });
    let opts = StreamOptions {
        timing: timing.clone(),
        encoding,
        policy: job.policy,
        window: job.window,
        pace: job
            .live
            .then(|| Duration::from_secs_f64(1.0 / fps.as_f64())),
        token: job.token.clone(),
        method: job.method.clone(),
        rig: job.rig.clone(),
        sync_offset: job.sync_offset,
        estimate_sync_offset: job.estimate_sync_offset,
    };
    let mut written = 0u64;
    let on_pair = |p: &PairResult| -> Result<()> {
        let Outcome::Done { realigned, .. } = p.outcome else {
            return Ok(());
        };
        for f in &p.frames {
            if (f.width as usize, f.height as usize) != (w, h) {
                return Err(Error::Video(format!(
                    "pair {}: the server sent a {}x{} frame for {w}x{h} inputs",
                    p.seq, f.width, f.height
                )));
            }
            enc.write_frame(&f.image)?;
            let pair_time_s = p.seq as f64 / fps.as_f64();
            let offset_us = timing.readout_us().map(|_| f.offset_us);
            manifest.frame(&VideoFrameEntry {
                index: written,
                file: None,
                pair: p.seq,
                time: f.time,
                pair_time_s,
                offset_us,
                time_s: offset_us.map(|_| f.timestamp_ns as f64 * 1e-9),
                realigned,
            })?;
            written += 1;
        }
        Ok(())
    };
    let report: StreamReport = run_source(url, source, &opts, false, on_pair).await?;
    enc.finish()?;
    let count = |f: fn(&Outcome) -> bool| report.pairs.iter().filter(|p| f(&p.outcome)).count();
    let summary = VideoStreamSummary {
        pairs_sent: report.pairs.len() as u64,
        pairs_done: count(|o| matches!(o, Outcome::Done { .. })) as u64,
        pairs_dropped: count(|o| matches!(o, Outcome::Dropped { .. })) as u64,
        pairs_failed: count(|o| matches!(o, Outcome::Error { .. })) as u64,
        gs_frames: written,
        output_fps: out_fps.to_string(),
        sync_offset: report.sync_offset,
        sync_estimate: report.sync_estimate.clone(),
        wall_s: report.wall_s,
        manifest: manifest_path,
        errors: report
            .errors
            .iter()
            .cloned()
            .chain(report.pairs.iter().filter_map(|p| match &p.outcome {
                Outcome::Error { code, message } => {
                    Some(format!("pair {}: {code}: {message}", p.seq))
                }
                _ => None,
            }))
            .collect(),
    };
    manifest.finish(&summary)?;
    Ok(summary)
}
