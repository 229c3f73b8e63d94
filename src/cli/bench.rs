//! `drsc bench`: speed of the correction paths — the network for both presets and the geometric
//! corrector (split into flow, velocity and sampling) — not a timed test; numbers for humans and
//! JSON.

use super::values::{DeviceArg, PrecisionArg, PresetArg};
use crate::engine::{Engine, Factory};
use crate::geometric::GeometricCorrector;
use crate::infer::{Correct, Model, NetworkCorrector, Precision};
use crate::net::Preset;
use crate::pair::RsPair;
use crate::schedule::Schedule;
use crate::{Error, Result};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// A correction path to measure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchPath {
    /// The DRSC network (`--presets`, `--precisions`).
    Network,
    /// The training-free geometric corrector.
    Geometric,
    /// The guided corrector against the geometric one, both through the correction path (the
    /// cost does not depend on the weights: a fresh model is timed).
    Guided,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Paths to measure.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "network,geometric"
    )]
    pub paths: Vec<BenchPath>,
    /// The geometric corrector's mode (`--paths geometric`).
    #[arg(long, value_enum, default_value = "full")]
    pub geometric: super::values::GeometricArg,
    /// Sizes as WxH.
    #[arg(long, value_delimiter = ',', default_value = "256x256,640x480")]
    pub sizes: Vec<String>,
    /// Presets to measure.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "official,lite"
    )]
    pub presets: Vec<PresetArg>,
    /// Precisions to measure (bf16 also reports its PSNR against f32).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "f32,bf16")]
    pub precisions: Vec<PrecisionArg>,
    /// Timed repetitions (median reported) after one warm-up.
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// Intra-op threads (default: the cores this process may use).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Device.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceArg,
    /// Also write the results as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Time the geometric path on this pair (with `--b2t`) instead of the synthetic one at
    /// `--sizes`: the flow's cost depends on the content.
    #[arg(long, requires = "b2t")]
    pub t2b: Option<PathBuf>,
    /// The b2t image of `--t2b`.
    #[arg(long, requires = "t2b")]
    pub b2t: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct Row {
    preset: String,
    precision: String,
    width: i64,
    height: i64,
    threads: i32,
    ms_per_call: f64,
    ms_per_frame_n9: f64,
    frames_per_s_n9: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    psnr_vs_f32_db: Option<f64>,
}

/// One geometric-corrector measurement (medians over the runs, per pair).
#[derive(Debug, Serialize)]
struct GeometricRow {
    width: i64,
    height: i64,
    /// `synthetic`, or the t2b file the pair was read from.
    pair: String,
    /// `full` or `fast` (`--geometric`).
    mode: String,
    threads: i32,
    /// Per-pair step: images out of their tensors, both flows, both velocity fields.
    read_ms: f64,
    flow_ms: f64,
    velocity_ms: f64,
    /// Rendering one frame (fixed point, both views sampled, blend, tensor out).
    sampling_ms_per_frame: f64,
    /// Whole pair, 9 frames (N = 9) and 1 frame (t = 0.5), as `frames()` runs it.
    ms_per_pair_9: f64,
    ms_per_pair_1: f64,
    pairs_per_s_9: f64,
    pairs_per_s_1: f64,
    /// The same pair through the server's engine (one worker, decoded 8-bit pixels in, 8-bit
    /// frames out, as `X-Drsc-Engine-Ms` reports it), 9 frames and 1 frame.
    engine_ms_9: f64,
    engine_ms_1: f64,
}

/// The guided corrector's cost beside the geometric one's (medians, per pair, whole path).
#[derive(Debug, Serialize)]
struct GuidedRow {
    width: i64,
    height: i64,
    threads: i32,
    parameters: i64,
    geometric_ms_9: f64,
    guided_ms_9: f64,
    /// `guided / geometric − 1`.
    extra_9: f64,
    geometric_ms_1: f64,
    guided_ms_1: f64,
    extra_1: f64,
    /// Both through the server's engine (8-bit frames out, [`engine_ms`]), and the guided
    /// corrector's extra cost there.
    engine_geometric_ms_9: f64,
    engine_guided_ms_9: f64,
    engine_extra_9: f64,
    engine_geometric_ms_1: f64,
    engine_guided_ms_1: f64,
    engine_extra_1: f64,
}

#[derive(Debug, Serialize)]
struct Report {
    network: Vec<Row>,
    geometric: Vec<GeometricRow>,
    guided: Vec<GuidedRow>,
}

fn guided_row(w: i64, h: i64, runs: usize) -> Result<GuidedRow> {
    use crate::guided::{GuidedConfig, GuidedModel};
    use crate::infer::{correct_all, Correct, Geometric, GuidedCorrector, Schedule};
    let pair = synthetic_pair(h, w);
    let geo = Geometric::default();
    let guided = GuidedCorrector::new(
        GuidedModel::new(GuidedConfig::default(), Device::Cpu),
        "bench",
    );
    let s9 = Schedule::uniform(9)?;
    let s1 = Schedule::from_times(&[0.5])?;
    let time = |c: &dyn Correct, s: &Schedule| -> Result<f64> {
        let _ = correct_all(c, &pair, s)?; // warm-up
        let mut v = Vec::new();
        for _ in 0..runs.max(1) {
            let t0 = Instant::now();
            let _ = correct_all(c, &pair, s)?;
            v.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        Ok(median(v))
    };
    let (g9, q9) = (time(&geo, &s9)?, time(&guided, &s9)?);
    let (g1, q1) = (time(&geo, &s1)?, time(&guided, &s1)?);
    let guided_factory: Factory = Arc::new(|_| {
        let model = GuidedModel::new(GuidedConfig::default(), Device::Cpu);
        Ok(Box::new(GuidedCorrector::new(model, "bench")) as Box<dyn Correct>)
    });
    let engine = |f: &Factory, s: &Schedule| engine_ms(f.clone(), &pair, &s.times, runs);
    let (eg9, eq9) = (
        engine(&geometric_factory(GeometricCorrector::default()), &s9)?,
        engine(&guided_factory, &s9)?,
    );
    let (eg1, eq1) = (
        engine(&geometric_factory(GeometricCorrector::default()), &s1)?,
        engine(&guided_factory, &s1)?,
    );
    Ok(GuidedRow {
        width: w,
        height: h,
        threads: tch::get_num_threads(),
        parameters: guided.model.parameters(),
        geometric_ms_9: g9,
        guided_ms_9: q9,
        extra_9: q9 / g9 - 1.0,
        geometric_ms_1: g1,
        guided_ms_1: q1,
        extra_1: q1 / g1 - 1.0,
        engine_geometric_ms_9: eg9,
        engine_guided_ms_9: eq9,
        engine_extra_9: eq9 / eg9 - 1.0,
        engine_geometric_ms_1: eg1,
        engine_guided_ms_1: eq1,
        engine_extra_1: eq1 / eg1 - 1.0,
    })
}

/// The median engine time of `pair` at `times` through a one-worker [`Engine`] running
/// `factory`'s corrector with this thread's libtorch thread count: the server's path without
/// HTTP and codecs.
fn engine_ms(factory: Factory, pair: &RsPair, times: &[f64], runs: usize) -> Result<f64> {
    use crate::engine::{EngineConfig, EngineMetrics, Hooks, Infer, Job};
    use crate::imageio::{Pixels, RgbImage};
    let cfg = EngineConfig {
        workers: 1,
        threads: Some(tch::get_num_threads().max(1) as usize),
        ..EngineConfig::default()
    };
    let engine = Engine::start(
        cfg,
        factory,
        Hooks::default(),
        EngineMetrics::unregistered(),
    )
    .map_err(|e| Error::Internal(format!("cannot start the engine: {e}")))?;
    let t0 = Instant::now();
    while !engine.health().ready {
        if t0.elapsed().as_secs() > 120 {
            return Err(Error::Internal(
                "the engine did not warm up in 120 s".into(),
            ));
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let (h, w) = pair.size();
    let px = |t: &Tensor| -> Result<Pixels> {
        Pixels::from_rgb8(w, h, RgbImage::from_tensor(t)?.to_rgb8())
    };
    let job = Job {
        rig_hint: None,
        depth: crate::imageio::Depth::Eight,
        t2b: px(&pair.t2b)?,
        b2t: px(&pair.b2t)?,
        schedule: Schedule::from_times(times)?,
        deadline: None,
        method: None,
        sync_offset: 0.0,
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .map_err(|e| Error::Internal(e.to_string()))?;
    let mut ms = Vec::new();
    for i in 0..=runs.max(1) {
        let ticket = engine
            .submit(job.clone())
            .map_err(|e| Error::Internal(e.to_string()))?;
        let out = rt
            .block_on(ticket)
            .map_err(|e| Error::Internal(e.to_string()))?;
        if i > 0 {
            // The first run warms the caches at this size.
            ms.push(out.timing.engine.as_secs_f64() * 1e3);
        }
    }
    engine.close();
    Ok(median(ms))
}

/// A factory of the geometric corrector `g`.
fn geometric_factory(g: GeometricCorrector) -> Factory {
    Arc::new(move |_| {
        Ok(Box::new(crate::infer::Geometric::with_corrector(
            g.clone(),
            Device::Cpu,
        )) as Box<dyn Correct>)
    })
}

fn geometric_row(
    pair: &RsPair,
    source: &str,
    runs: usize,
    g: &GeometricCorrector,
) -> Result<GeometricRow> {
    let (h, w) = pair.size();
    let (h, w) = (h as i64, w as i64);
    let (a, b) = (pair.t2b.unsqueeze(0), pair.b2t.unsqueeze(0));
    let n9: Vec<f64> = (0..9).map(|k| k as f64 / 8.0).collect();
    let _ = g.frames(&a, &b, &n9); // warm-up
    let (mut read, mut flow, mut vel, mut samp, mut p9, mut p1) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..runs.max(1) {
        let (v, t) = g.velocities_timed(&a, &b);
        read.push(t.read_ms);
        flow.push(t.flow_ms);
        vel.push(t.velocity_ms);
        let t0 = Instant::now();
        let _ = g.frames_with(&a, &b, &v, &n9);
        samp.push(t0.elapsed().as_secs_f64() * 1e3 / 9.0);
        let t0 = Instant::now();
        let _ = g.frames(&a, &b, &n9);
        p9.push(t0.elapsed().as_secs_f64() * 1e3);
        let t0 = Instant::now();
        let _ = g.frames(&a, &b, &[0.5]);
        p1.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let (p9, p1) = (median(p9), median(p1));
    let engine_ms_9 = engine_ms(geometric_factory(g.clone()), pair, &n9, runs)?;
    let engine_ms_1 = engine_ms(geometric_factory(g.clone()), pair, &[0.5], runs)?;
    Ok(GeometricRow {
        width: w,
        height: h,
        pair: source.to_owned(),
        mode: g.params.mode_name().to_owned(),
        threads: tch::get_num_threads(),
        read_ms: median(read),
        flow_ms: median(flow),
        velocity_ms: median(vel),
        sampling_ms_per_frame: median(samp),
        ms_per_pair_9: p9,
        ms_per_pair_1: p1,
        pairs_per_s_9: 1e3 / p9,
        pairs_per_s_1: 1e3 / p1,
        engine_ms_9,
        engine_ms_1,
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn time_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..runs.max(1))
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// A smooth synthetic scene under a horizontal pan of 3 px per readout, read out by both
/// cameras of an aligned rig (the weights are untrained, so content only matters for bf16
/// error; the geometric corrector takes its usual path, no realignment).
fn synthetic_pair(h: i64, w: i64) -> RsPair {
    tch::manual_seed(0);
    let base = Tensor::rand([1, 3, h / 8 + 1, w / 8 + 1], (Kind::Float, Device::Cpu));
    let img = base.upsample_bilinear2d([h, w], false, None, None);
    // Row `y` read at `τ` (t2b: y/(H−1), b2t: 1 − y/(H−1)) shows the scene moved by 3·τ px.
    let read = |reverse: bool| {
        let o = (Kind::Float, Device::Cpu);
        let ys = Tensor::arange(h, o) / (h - 1).max(1) as f64;
        let tau = if reverse { 1.0 - &ys } else { ys };
        let xs = Tensor::arange(w, o).view([1, w]) + (tau * 3.0).view([h, 1]);
        let gx = xs * (2.0 / (w - 1).max(1) as f64) - 1.0;
        let gy = (Tensor::arange(h, o) * (2.0 / (h - 1).max(1) as f64) - 1.0)
            .view([h, 1])
            .expand([h, w], false);
        let grid = Tensor::stack(&[gx, gy], 2).unsqueeze(0);
        img.grid_sampler(&grid, 0, 1, true).squeeze_dim(0)
    };
    RsPair {
        t2b: read(false),
        b2t: read(true),
        sync_offset: 0.0,
    }
}

fn psnr(a: &Tensor, b: &Tensor) -> f64 {
    let mse = f64::try_from((a - b).square().mean(Kind::Double)).unwrap_or(f64::NAN);
    if mse.is_nan() {
        return f64::NAN; // never report a broken path as a perfect match
    }
    10.0 * (1.0 / mse.max(1e-20)).log10()
}

pub fn run(a: BenchArgs) -> Result<()> {
    crate::alloc::keep_freed_memory();
    crate::threads::apply(a.threads)?;
    let device = a.device.resolve()?;
    let threads = tch::get_num_threads();
    let sizes: Vec<(i64, i64)> = a
        .sizes
        .iter()
        .map(|s| super::parse_size(s))
        .collect::<Result<_>>()?;
    let n9 = Schedule::uniform(9)?;
    let one = Schedule::uniform(3)?;
    let mut rows = Vec::new();
    let presets: &[PresetArg] = if a.paths.contains(&BenchPath::Network) {
        &a.presets
    } else {
        &[]
    };
    if !presets.is_empty() {
        println!(
        "| preset | precision | size | threads | ms/call | ms/GS frame (N=9) | frames/s | PSNR vs f32 |"
    );
        println!("|---|---|---|---|---|---|---|---|");
    }
    for preset in presets.iter().map(|&p| Preset::from(p)) {
        for &(w, h) in &sizes {
            let pair = synthetic_pair(h, w);
            let mut reference: Option<Tensor> = None;
            for prec in a.precisions.iter().map(|&p| Precision::from(p)) {
                let model = Model::deterministic(preset.config(), 1.0, device);
                let c = NetworkCorrector::new(model)
                    .with_precision(prec)
                    .with_max_batch(1);
                let call = time_ms(a.runs, || {
                    let _ = c.correct(&pair, &one);
                });
                let mut out = None;
                let full = time_ms(a.runs.div_ceil(2), || {
                    out = c.correct(&pair, &n9).ok();
                });
                let out = out.ok_or_else(|| Error::InvalidArgument("bench run failed".into()))?;
                let psnr_db = match (&reference, prec) {
                    (Some(r), Precision::Bf16) => Some(psnr(&out, r)),
                    _ => None,
                };
                if prec == Precision::F32 {
                    reference = Some(out);
                }
                let row = Row {
                    preset: preset.to_string(),
                    precision: format!("{prec:?}").to_lowercase(),
                    width: w,
                    height: h,
                    threads,
                    ms_per_call: call,
                    ms_per_frame_n9: full / 9.0,
                    frames_per_s_n9: 9.0 * 1e3 / full,
                    psnr_vs_f32_db: psnr_db,
                };
                println!(
                    "| {} | {} | {}x{} | {} | {:.1} | {:.1} | {:.2} | {} |",
                    row.preset,
                    row.precision,
                    w,
                    h,
                    threads,
                    row.ms_per_call,
                    row.ms_per_frame_n9,
                    row.frames_per_s_n9,
                    row.psnr_vs_f32_db
                        .map_or("-".into(), |p| format!("{p:.1} dB"))
                );
                rows.push(row);
            }
        }
    }
    let mut geometric = Vec::new();
    if a.paths.contains(&BenchPath::Geometric) {
        let g = GeometricCorrector {
            params: a.geometric.into(),
        };
        println!(
            "\n| geometric ({}) | threads | read | flow | velocity | sampling/frame | pair, 9 frames | pair, 1 frame | pairs/s (9 / 1) | engine, 9 / 1 frames |",
            g.params.mode_name()
        );
        println!("|---|---|---|---|---|---|---|---|---|---|");
        let pairs: Vec<(RsPair, String)> = match (&a.t2b, &a.b2t) {
            (Some(t), Some(b)) => {
                let pair =
                    RsPair::from_images(&crate::imageio::read(t)?, &crate::imageio::read(b)?)?;
                vec![(pair, t.display().to_string())]
            }
            _ => sizes
                .iter()
                .map(|&(w, h)| (synthetic_pair(h, w), "synthetic".to_owned()))
                .collect(),
        };
        for (pair, source) in &pairs {
            let r = geometric_row(pair, source, a.runs, &g)?;
            println!(
                "| {}x{} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} / {:.1} | {:.1} / {:.1} |",
                r.width,
                r.height,
                r.threads,
                r.read_ms,
                r.flow_ms,
                r.velocity_ms,
                r.sampling_ms_per_frame,
                r.ms_per_pair_9,
                r.ms_per_pair_1,
                r.pairs_per_s_9,
                r.pairs_per_s_1,
                r.engine_ms_9,
                r.engine_ms_1
            );
            geometric.push(r);
        }
    }
    let mut guided = Vec::new();
    if a.paths.contains(&BenchPath::Guided) {
        println!(
            "\n| guided vs geometric | threads | geometric, 9 frames | guided, 9 frames | extra | geometric, 1 frame | guided, 1 frame | extra | engine extra, 9 / 1 frames |"
        );
        println!("|---|---|---|---|---|---|---|---|---|");
        for &(w, h) in &sizes {
            let r = guided_row(w, h, a.runs)?;
            println!(
                "| {}x{} | {} | {:.1} ms | {:.1} ms | {:+.0} % | {:.1} ms | {:.1} ms | {:+.0} % | {:+.0} % / {:+.0} % |",
                r.width,
                r.height,
                r.threads,
                r.geometric_ms_9,
                r.guided_ms_9,
                100.0 * r.extra_9,
                r.geometric_ms_1,
                r.guided_ms_1,
                100.0 * r.extra_1,
                100.0 * r.engine_extra_9,
                100.0 * r.engine_extra_1
            );
            guided.push(r);
        }
    }
    if let Some(path) = &a.json {
        super::write_json(
            path,
            &Report {
                network: rows,
                geometric,
                guided,
            },
        )?;
    }
    Ok(())
}
