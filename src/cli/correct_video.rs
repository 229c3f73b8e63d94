//! `drsc correct-video`: two RS videos → a GS video (or PNG frames), through the engine.

use super::model_args::ModelArgs;
use super::values::{DepthArg, MethodArg};
use crate::engine::{Engine, EngineConfig, EngineMetrics, Factory, Hooks, Infer};
use crate::video::Codec;
use crate::video_correct::{correct_video, FramesPerPair, SyncOffset, VideoJob, VideoOutput};
use crate::{Error, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct CorrectVideoArgs {
    /// The top-to-bottom RS video (any container/codec ffmpeg reads).
    #[arg(long)]
    pub t2b: PathBuf,
    /// The bottom-to-top RS video, same size and frame rate.
    #[arg(long)]
    pub b2t: PathBuf,
    /// Output video (`.mp4`, `.mkv`, `.mov`, `.avi`, `.nut`), manifest `<stem>.frames.json`
    /// beside it; or `DIR/` (trailing slash) for `frame_000000.png …` + `DIR/frames.json`.
    #[arg(long)]
    pub out: String,
    /// One GS frame per pair at this normalised scan time (default 0.5): a GS video at the
    /// cameras' frame rate.
    #[arg(long, conflicts_with_all = ["frames", "fps"])]
    pub time: Option<f64>,
    /// N GS frames per pair at k/(N−1); the output plays at N × the input frame rate.
    #[arg(long, conflicts_with = "fps")]
    pub frames: Option<usize>,
    /// GS frames 1/F s apart across each readout (needs --readout-us); the output plays at F.
    #[arg(long, requires = "readout_us")]
    pub fps: Option<f64>,
    /// Per-row readout time in µs: frame times in the manifest become absolute.
    #[arg(long)]
    pub readout_us: Option<f64>,
    /// Start this many seconds into both videos.
    #[arg(long)]
    pub start: Option<f64>,
    /// Process at most this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Trigger offset in frames: K > 0 pairs b2t frame K with t2b frame 0 (b2t started K
    /// frames earlier); K < 0 pairs t2b frame |K| with b2t frame 0.
    #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
    pub offset_frames: i64,
    /// Output codec: h264 (lossy, plays everywhere; default), ffv1 or png (lossless, .mkv).
    #[arg(long, value_enum, default_value = "h264")]
    pub codec: Codec,
    /// H.264 quality: 0 lossless … 51 worst (18 looks lossless).
    #[arg(long, default_value_t = 18)]
    pub crf: u8,
    /// Pairs in flight in the engine (decoding runs this far ahead of correction).
    #[arg(long, default_value_t = 4)]
    pub window: usize,
    /// Network calls per forward batch (across the pairs in flight).
    #[arg(long, default_value_t = 4)]
    pub max_batch: usize,
    /// `auto` (default), `network` or `geometric`, as for `drsc correct`.
    #[arg(long, value_enum, default_value = "auto", env = "DRSC_METHOD")]
    pub method: MethodArg,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Rig calibration (`drsc calibrate`): every b2t frame is oriented, warped and
    /// photometrically matched to t2b before correction.
    #[arg(long, env = "DRSC_RIG")]
    pub rig: Option<PathBuf>,
    /// The rig's trigger offset, in readouts: the b2t camera starts reading this long after
    /// t2b (negative: before), as for `drsc correct`; overrides the `--rig` file's. `auto`:
    /// estimated on the first pairs, and further into the videos while they cannot tell it (as
    /// `drsc calibrate --moving` does). Whole frames of offset are `--offset-frames`.
    #[arg(long, allow_hyphen_values = true, value_parser = super::values::parse_sync)]
    pub sync_offset: Option<SyncOffset>,
    /// Also write the run's summary (pairs, frames, fps, peak memory) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Bits per sample of the GS frames: `auto` keeps a 10-, 12- or 16-bit source at 16 bits
    /// where the output holds them (PNG frames, `--codec ffv1` or `png`); H.264 stays 8-bit
    /// unless `16`, which stores 10-bit High 10 (fewer players decode it).
    #[arg(long, value_enum, default_value = "auto")]
    pub depth: DepthArg,
}

impl CorrectVideoArgs {
    fn job(&self) -> Result<VideoJob> {
        let per_pair = match (self.time, self.frames, self.fps) {
            (_, Some(n), _) => FramesPerPair::Frames(n),
            (_, _, Some(f)) => FramesPerPair::Fps(f),
            (t, None, None) => FramesPerPair::Time(t.unwrap_or(0.5)),
        };
        let output = if self.out.ends_with('/') {
            VideoOutput::Frames {
                dir: PathBuf::from(&self.out),
            }
        } else {
            if PathBuf::from(&self.out).is_dir() {
                return Err(Error::InvalidArgument(format!(
                    "--out {} is a folder: add a trailing slash for PNG frames, or name a video file",
                    self.out
                )));
            }
            VideoOutput::Video {
                path: PathBuf::from(&self.out),
                codec: self.codec,
                crf: self.crf,
            }
        };
        Ok(VideoJob {
            t2b: self.t2b.clone(),
            b2t: self.b2t.clone(),
            output,
            per_pair,
            readout_us: self.readout_us,
            start: self.start,
            duration: self.duration,
            offset_frames: self.offset_frames,
            window: self.window,
            rig: self.rig.as_deref().map(crate::rig::Rig::load).transpose()?,
            depth: self.depth.fixed(),
            sync_offset: self.sync_offset.unwrap_or_default(),
        })
    }

    /// The replica every worker builds (the corrector `--method` names).
    fn factory(&self) -> Factory {
        let mut spec = self.model.spec(self.method);
        spec.max_batch = self.max_batch.max(1);
        Arc::new(move |worker| spec.build(worker))
    }
}

/// Sets `stop` on the first Ctrl-C or SIGTERM; a second one exits at once (ffmpeg, in its own
/// process group, still sees its input close and finalises the file).
fn watch_signals(stop: Arc<AtomicBool>) {
    let spawned = std::thread::Builder::new()
        .name("drsc-signals".into())
        .spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            else {
                return;
            };
            rt.block_on(async move {
                let mut term =
                    tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
                loop {
                    let term_recv = async {
                        match term.as_mut() {
                            Some(t) => {
                                t.recv().await;
                            }
                            None => std::future::pending::<()>().await,
                        }
                    };
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term_recv => {}
                    }
                    if stop.swap(true, Ordering::SeqCst) {
                        eprintln!("drsc: interrupted again, exiting now");
                        std::process::exit(130);
                    }
                    eprintln!(
                        "drsc: stopping after the pairs in flight (press Ctrl-C again to exit at once)"
                    );
                }
            });
        });
    if let Err(e) = spawned {
        tracing::warn!("cannot watch for Ctrl-C: {e}");
    }
}

pub fn run(a: CorrectVideoArgs) -> Result<()> {
    crate::alloc::keep_freed_memory();
    let job = a.job()?;
    if let Some(note) = a.model.spec(a.method).auto_note() {
        tracing::info!("{note}");
    }
    a.model.apply_threads()?;
    let factory = a.factory();
    // Fail fast with the loader's message (no model, bad file) before decoding anything.
    let info = factory(0)?.info();
    let engine = Engine::start(
        EngineConfig {
            workers: 1,
            threads: a.model.threads,
            queue_capacity: job.window.max(1),
            max_batch: a.max_batch.max(1),
            batch_delay: Duration::from_millis(2),
            warmup_size: (64, 64),
        },
        factory,
        Hooks::default(),
        EngineMetrics::unregistered(),
    )
    .map_err(|e| Error::io("worker threads", e))?;
    let waited = Instant::now();
    while !engine.health().ready {
        if waited.elapsed() > Duration::from_secs(300) {
            return Err(Error::Video(
                "the correction worker did not become ready within 300 s".into(),
            ));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let stop = Arc::new(AtomicBool::new(false));
    watch_signals(Arc::clone(&stop));
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{wide_bar}] {pos}/{len} pairs · {per_sec} · ETA {eta} · {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let summary = correct_video(&job, engine.as_ref(), &info, &stop, |p| {
        bar.set_length(p.pairs_total.max(p.pairs_done));
        bar.set_position(p.pairs_done);
        bar.set_message(format!("{} GS frames", p.frames_written));
    });
    bar.finish_and_clear();
    engine.close();
    engine.drain(Duration::from_secs(5));
    let summary = summary?;
    let target = match &job.output {
        VideoOutput::Video { path, .. } => path.display().to_string(),
        VideoOutput::Frames { dir } => dir.display().to_string(),
    };
    println!(
        "{} {} GS frames from {} pairs to {} at {} fps ({:.1} pairs/s){}; manifest {}",
        if summary.interrupted {
            "interrupted: wrote"
        } else {
            "wrote"
        },
        summary.gs_frames,
        summary.pairs,
        target,
        summary.output_fps,
        summary.pairs_per_second,
        if summary.unpaired_t2b_frames + summary.unpaired_b2t_frames > 0 {
            format!(
                " — the inputs differ in length, {} t2b / {} b2t frames were left unpaired",
                summary.unpaired_t2b_frames, summary.unpaired_b2t_frames
            )
        } else {
            String::new()
        },
        summary.manifest.display()
    );
    if let Some(p) = &a.json {
        super::write_json(p, &summary)?;
    }
    Ok(())
}
