//! `drsc stream`: streams a folder of pairs to a server's `GET /v1/stream` and writes the
//! frames (`OUT/N_frame_KKK.png` …) and `OUT/stream.json`; or a recorded pair of videos, into
//! a GS video.

use super::correct::TimingArgs;
use crate::client::{self, stream};
use crate::proto::v1;
use crate::video_correct::SyncOffset;
use crate::{Error, Result};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum EncodingArg {
    Png,
    Jpeg,
    /// Interleaved 8-bit RGB (`.rgb` files).
    Raw,
    /// 16-bit PNG frames: what a 16-bit PNG or TIFF pair resolves.
    Png16,
    /// Interleaved 16-bit RGB, big-endian (`.rgb16` files).
    Raw16,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum PolicyArg {
    Block,
    DropOldest,
}

#[derive(Debug, clap::Args)]
pub struct StreamArgs {
    /// Server stream URL.
    #[arg(long, default_value = "ws://127.0.0.1:8080/v1/stream")]
    pub url: String,
    /// Folder of pairs `N_t2b.png` / `N_b2t.png` (or .jpg, .tif, .bmp, .webp).
    #[arg(
        long,
        required_unless_present = "t2b_video",
        conflicts_with = "t2b_video"
    )]
    pub pairs: Option<PathBuf>,
    /// Instead: a recorded t2b video (any format ffmpeg reads); needs --b2t-video. `--out` is
    /// then the GS video (manifest `<stem>.frames.json` beside it); one GS frame per pair at 0.5
    /// unless --frames/--times/--fps say otherwise; `--live` paces at the videos' frame rate.
    #[arg(long, requires = "b2t_video")]
    pub t2b_video: Option<PathBuf>,
    /// The b2t video, same size and frame rate.
    #[arg(long, requires = "t2b_video")]
    pub b2t_video: Option<PathBuf>,
    /// Output folder (created), or with videos the GS video file.
    #[arg(long)]
    pub out: PathBuf,
    /// Videos: output codec (h264, or ffv1/png for lossless .mkv).
    #[arg(long, value_enum, default_value = "h264")]
    pub codec: crate::video::Codec,
    /// Videos: H.264 quality (0 lossless … 51).
    #[arg(long, default_value_t = 18)]
    pub crf: u8,
    #[command(flatten)]
    pub timing: TimingArgs,
    /// Frame encoding the server sends.
    #[arg(long, value_enum, default_value = "png")]
    pub encoding: EncodingArg,
    /// Flow control: wait for credits (block) or let the server drop stale pairs.
    #[arg(long, value_enum, default_value = "block")]
    pub policy: PolicyArg,
    /// Pairs in flight to ask for (0: server default).
    #[arg(long, default_value_t = 0)]
    pub window: u32,
    /// Capture interval between pairs, µs (capture timestamp of pair N = N × interval).
    #[arg(long, default_value_t = 33_333.0)]
    pub capture_interval_us: f64,
    /// Pace sending like a live camera (one pair per capture interval).
    #[arg(long)]
    pub live: bool,
    /// API token for servers started with --api-keys-file (sent as Authorization: Bearer).
    #[arg(long, env = "DRSC_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// The server's corrector for this stream: auto (the server's), geometric, network or
    /// guided (GET /v1/models lists what it runs).
    #[arg(long, default_value = "auto")]
    pub method: String,
    /// Rig calibration (rig.json from `drsc calibrate`) the server applies to b2t; `none`
    /// turns off the server's --rig.
    #[arg(long)]
    pub rig: Option<String>,
    /// The cameras' trigger offset in readouts, in [−0.5, 0.5] (b2t starts reading this long
    /// after t2b); overrides the rig's `sync_offset`. `auto`: the server estimates it on the
    /// stream's pairs and corrects the pairs after a confident estimate with it (stream.json's
    /// `sync_estimate`). Only the geometric corrector models it.
    #[arg(long, allow_hyphen_values = true, value_parser = super::values::parse_sync)]
    pub sync_offset: Option<SyncOffset>,
}

impl StreamArgs {
    /// `--method` as sent (`None` for auto).
    fn method(&self) -> Option<String> {
        (self.method != "auto").then(|| self.method.clone())
    }

    /// `--rig` as sent: `none`, or the file's JSON, checked here so that a bad file fails
    /// before connecting.
    fn rig(&self) -> Result<Option<String>> {
        match self.rig.as_deref() {
            None => Ok(None),
            Some("none") => Ok(Some("none".into())),
            Some(path) => {
                let rig = crate::rig::Rig::load(std::path::Path::new(path))?;
                Ok(Some(
                    serde_json::to_string(&rig).map_err(|e| Error::Internal(e.to_string()))?,
                ))
            }
        }
    }

    /// `--sync-offset` as sent (the offset, and whether the server estimates it), checked here
    /// so that an out-of-range value fails before connecting.
    fn sync_offset(&self) -> Result<(Option<f64>, bool)> {
        match self.sync_offset {
            None | Some(SyncOffset::Rig) => Ok((None, false)),
            Some(SyncOffset::Estimate) => Ok((None, true)),
            Some(SyncOffset::Fixed(d)) => {
                crate::pair::check_sync_offset(d)?;
                Ok((Some(d), false))
            }
        }
    }
}

fn policy(p: PolicyArg) -> v1::DropPolicy {
    match p {
        PolicyArg::Block => v1::DropPolicy::Block,
        PolicyArg::DropOldest => v1::DropPolicy::DropOldest,
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("tokio runtime", e))
}

fn run_videos(a: &StreamArgs, t2b: &std::path::Path, b2t: &std::path::Path) -> Result<()> {
    let sync = a.sync_offset()?;
    let job = client::video::VideoStream {
        t2b: t2b.to_path_buf(),
        b2t: b2t.to_path_buf(),
        out: a.out.clone(),
        codec: a.codec,
        crf: a.crf,
        timing: a.timing.raw(),
        policy: policy(a.policy),
        window: a.window,
        live: a.live,
        token: a.token.clone(),
        method: a.method(),
        rig: a.rig()?,
        sync_offset: sync.0,
        estimate_sync_offset: sync.1,
    };
    let s = runtime()?.block_on(client::video::stream_videos(&a.url, &job))?;
    println!(
        "{} pairs: {} corrected, {} dropped, {} failed; {} GS frames written to {} at {} fps in \
         {:.2} s; manifest {}",
        s.pairs_sent,
        s.pairs_done,
        s.pairs_dropped,
        s.pairs_failed,
        s.gs_frames,
        a.out.display(),
        s.output_fps,
        s.wall_s,
        s.manifest.display()
    );
    if let Some(e) = &s.sync_estimate {
        println!("{}", e.message);
    }
    for e in &s.errors {
        eprintln!("drsc stream: {e}");
    }
    Ok(())
}

pub fn run(a: StreamArgs) -> Result<()> {
    client::require_loopback(&a.url)?;
    let pairs_dir = match (&a.pairs, &a.t2b_video, &a.b2t_video) {
        (_, Some(t2b), Some(b2t)) => return run_videos(&a, t2b, b2t),
        (Some(d), _, _) => d,
        _ => {
            return Err(Error::InvalidArgument(
                "give --pairs DIR or --t2b-video and --b2t-video".into(),
            ))
        }
    };
    let files = client::pair_files(pairs_dir)?;
    let mut pairs = Vec::new();
    for (n, t2b, b2t) in &files {
        pairs.push(stream::PairBytes {
            seq: *n,
            capture_ts_ns: (*n as f64 * a.capture_interval_us * 1e3).round() as i64,
            t2b: std::fs::read(t2b).map_err(|e| Error::io(t2b, e))?,
            b2t: std::fs::read(b2t).map_err(|e| Error::io(b2t, e))?,
        });
    }
    let (encoding, ext) = match a.encoding {
        EncodingArg::Png => (v1::Encoding::Png, "png"),
        EncodingArg::Jpeg => (v1::Encoding::Jpeg, "jpg"),
        EncodingArg::Raw => (v1::Encoding::RawRgb8, "rgb"),
        EncodingArg::Png16 => (v1::Encoding::Png16, "png"),
        EncodingArg::Raw16 => (v1::Encoding::RawRgb16, "rgb16"),
    };
    let sync = a.sync_offset()?;
    let opts = stream::StreamOptions {
        timing: a.timing.spec()?,
        encoding,
        policy: policy(a.policy),
        window: a.window,
        pace: a
            .live
            .then(|| Duration::from_secs_f64(a.capture_interval_us / 1e6)),
        token: a.token.clone(),
        method: a.method(),
        rig: a.rig()?,
        sync_offset: sync.0,
        estimate_sync_offset: sync.1,
    };
    let report = runtime()?.block_on(stream::run(&a.url, pairs, &opts))?;
    std::fs::create_dir_all(&a.out).map_err(|e| Error::io(&a.out, e))?;
    let mut written = 0;
    for p in &report.pairs {
        for f in &p.frames {
            let path = a.out.join(format!("{}_frame_{:03}.{ext}", p.seq, f.index));
            std::fs::write(&path, &f.image).map_err(|e| Error::io(&path, e))?;
            written += 1;
        }
    }
    let path = a.out.join("stream.json");
    super::write_json(&path, &report)?;
    let done = report
        .pairs
        .iter()
        .filter(|p| matches!(p.outcome, stream::Outcome::Done { .. }))
        .count();
    println!(
        "{} pairs: {done} corrected, {} dropped or failed; {written} frames written to {} in {:.2} s",
        files.len(),
        report.pairs.len() - done,
        a.out.display(),
        report.wall_s
    );
    if let Some(e) = &report.sync_estimate {
        println!("{}", e.message);
    }
    for e in &report.errors {
        eprintln!("drsc stream: {e}");
    }
    Ok(())
}
