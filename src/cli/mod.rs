//! The `drsc` command line. Each subcommand turns its flags into library calls; no logic of its
//! own lives here.

pub mod bench;
pub mod bench_train;
pub mod calibrate;
pub mod convert;
pub mod correct;
pub mod correct_video;
pub mod eval;
pub mod flow_eval;
pub mod loadtest;
pub mod model_args;
pub mod serve;
pub mod stream;
pub mod synth;
pub mod train;
pub mod values;

use clap::{Parser, Subcommand};
use std::path::Path;
use std::process::ExitCode;

/// Dual reversed rolling-shutter correction: synchronized t2b/b2t pairs → global-shutter frames.
#[derive(Debug, Parser)]
#[command(name = "drsc", version, about, long_about = None)]
pub struct Cli {
    /// Log format on stderr.
    #[arg(
        long,
        global = true,
        value_enum,
        default_value = "pretty",
        env = "DRSC_LOG_FORMAT"
    )]
    pub log_format: LogFormat,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum LogFormat {
    Pretty,
    Json,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Correct one dual RS pair into GS frames (PNG files + frames.json).
    Correct(correct::CorrectArgs),
    /// Calibrate a rig from static-scene pairs: orientation, homography b2t→t2b, gain/offset.
    Calibrate(calibrate::CalibrateArgs),
    /// Correct two synchronized RS videos into a GS video (or PNG frames), streaming.
    CorrectVideo(correct_video::CorrectVideoArgs),
    /// Convert an original SelfDRSC PyTorch checkpoint (.pth) to safetensors.
    Convert(convert::ConvertArgs),
    /// Measure network speed for both presets (ms per call, ms per GS frame, frames/s).
    Bench(bench::BenchArgs),
    /// Serve the REST API, the WebSocket stream and the web page (see README "Server").
    Serve(serve::ServeArgs),
    /// Stream a folder of pairs (N_t2b.png / N_b2t.png) to a server over WebSocket.
    Stream(stream::StreamArgs),
    /// Load-test a local server: throughput, latency percentiles, server overhead.
    Loadtest(loadtest::LoadtestArgs),
    /// Train the network self-supervised (stage 1) or by self-distillation (stage 2).
    Train(train::TrainArgs),
    /// Score a model on GT data (PSNR/SSIM, official protocol) next to naive baselines.
    Eval(eval::EvalArgs),
    /// Render synthetic dual RS pairs with exact GT (RS-GOPRO layout) from photos or high-fps video.
    Synth(synth::SynthArgs),
    /// Measure training-step speed (ms/step, images/s) with a breakdown of the step.
    BenchTrain(bench_train::BenchTrainArgs),
    /// End-point error and speed of the flow estimators on synthetic scenes with exact flows.
    FlowEval(flow_eval::FlowEvalArgs),
}

/// Sets up `tracing` on stderr (RUST_LOG filters; default `info`).
pub fn init_tracing(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Pretty => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

/// Entry point of the binary: runs the command, prints errors as one line, returns the exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    init_tracing(cli.log_format);
    let res = match cli.command {
        Command::Correct(a) => correct::run(a),
        Command::CorrectVideo(a) => correct_video::run(a),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Convert(a) => convert::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Stream(a) => stream::run(a),
        Command::Loadtest(a) => loadtest::run(a),
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Synth(a) => synth::run(a),
        Command::BenchTrain(a) => bench_train::run(a),
        Command::FlowEval(a) => flow_eval::run(a),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("drsc: error: {e:#}");
            ExitCode::from(exit_code(&e) as u8)
        }
    }
}

/// Exit status for success.
pub const EXIT_OK: i32 = 0;
/// Exit status for a usage error: bad flags or flag values (clap's own errors use it too), a
/// device the machine lacks.
pub const EXIT_USAGE: i32 = 2;
/// Exit status for bad input: an image, weights, data, key or rig file that cannot be used or
/// read, an address that cannot be bound.
pub const EXIT_INPUT: i32 = 3;
/// Exit status of an internal failure (libtorch, a bug), also when it ends the process
/// abruptly (sysexits' EX_SOFTWARE).
pub const EXIT_INTERNAL: i32 = 70;

/// The exit status for a failed command (README "Exit codes").
pub fn exit_code(e: &crate::Error) -> i32 {
    use crate::Error;
    match e {
        Error::InvalidArgument(_) | Error::Device(_) => EXIT_USAGE,
        Error::InvalidImage(_)
        | Error::UnsupportedFormat(_)
        | Error::Decode { .. }
        | Error::Weights { .. }
        | Error::NoModel(_)
        | Error::Rig { .. }
        | Error::Io { .. } => EXIT_INPUT,
        _ => EXIT_INTERNAL,
    }
}

/// Writes `value` as pretty JSON (with a final newline) to `path`: the machine-readable result
/// file of the bench, eval, load-test and stream commands.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> crate::Result<()> {
    let text =
        serde_json::to_string_pretty(value).map_err(|e| crate::Error::Internal(e.to_string()))?;
    std::fs::write(path, text + "\n").map_err(|e| crate::Error::io(path, e))
}

/// `WxH` (both at least 8) → `(w, h)`.
pub(crate) fn parse_size(s: &str) -> crate::Result<(i64, i64)> {
    let bad =
        || crate::Error::InvalidArgument(format!("bad size {s:?} (expected WxH, e.g. 640x480)"));
    let (w, h) = s.split_once('x').ok_or_else(bad)?;
    let w: i64 = w.parse().map_err(|_| bad())?;
    let h: i64 = h.parse().map_err(|_| bad())?;
    if w < 8 || h < 8 {
        return Err(bad());
    }
    Ok((w, h))
}
