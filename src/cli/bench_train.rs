//! `drsc bench-train`: training-step speed (ms/step, images/s) for presets, patch sizes and batch
//! sizes, with a breakdown of one step into its parts. Untrained deterministic weights and a
//! synthetic scene (speed does not depend on either).

use crate::flow::classical::Classical;
use crate::flow::pwc::Pwc;
use crate::flow::{FlowEstimator, FlowKind};
use crate::init;
use crate::net::{Drsc, Preset};
use crate::train::bdwarp::{reconstruct, GsFlows, TimeCodes};
use crate::train::losses::{StructureLoss, Vgg19Features};
use crate::train::optim::{clip_grad_norm, AdamW, AdamWConfig};
use crate::train::{Batch, LossWeights, Objective};
use crate::Result;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

#[derive(Debug, clap::Args)]
pub struct BenchTrainArgs {
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "official,lite"
    )]
    pub presets: Vec<super::values::PresetArg>,
    /// Patch sides.
    #[arg(long, value_delimiter = ',', default_value = "256")]
    pub patches: Vec<i64>,
    #[arg(long, value_delimiter = ',', default_value = "1,4")]
    pub batches: Vec<i64>,
    /// Flow estimator (pwc uses the deterministic weights: same cost as the real ones).
    #[arg(long, value_enum, default_value = "classical")]
    pub flow: FlowKind,
    /// Perceptual term: census (default) or the VGG19 perceptual loss (deterministic weights).
    #[arg(long)]
    pub vgg: bool,
    /// Timed steps (median reported) after one warm-up step.
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: super::values::DeviceArg,
    /// Intra-op threads (default: the cores this process may use).
    #[arg(long)]
    pub threads: Option<usize>,
    /// bf16 autocast (CUDA only).
    #[arg(long)]
    pub bf16: bool,
    /// Also write the results as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct Row {
    preset: String,
    patch: i64,
    batch: i64,
    flow: String,
    structure: String,
    device: String,
    threads: i32,
    bf16: bool,
    ms_per_step: f64,
    images_per_s: f64,
    /// Median ms of the parts of a step (forward only for the parts; backward+optimiser last).
    ms_net_forward: f64,
    ms_flows: f64,
    ms_reconstruct: f64,
    ms_backward_and_update: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn sync(d: Device) {
    if let Device::Cuda(i) = d {
        tch::Cuda::synchronize(i as i64);
    }
}

/// A smooth random batch with real maps (grid index 4, crop at the origin).
fn batch(b: i64, p: i64, dev: Device) -> Batch {
    let x = Tensor::rand([b, 2, 3, p / 8, p / 8], (Kind::Float, dev))
        .view([b * 2, 3, p / 8, p / 8])
        .upsample_bilinear2d([p, p], false, None, None)
        .view([b, 2, 3, p, p]);
    let pt = crate::data::patches::patch_at(&x.get(0), p as usize, 4, 0, 0);
    Batch {
        enc: pt.enc.unsqueeze(0).expand([b, 6, p, p], true),
        prior: pt.prior.unsqueeze(0).expand([b, 4, 3, 1, p, p], true),
        x,
    }
}

pub fn run(a: BenchTrainArgs) -> Result<()> {
    crate::threads::apply(a.threads)?;
    let dev = a.device.resolve()?;
    let threads = tch::get_num_threads();
    let flow: Box<dyn FlowEstimator> = match a.flow {
        FlowKind::Pwc => Box::new(Pwc::deterministic(dev).1),
        FlowKind::Classical => Box::new(Classical::default()),
    };
    let structure = if a.vgg {
        let (vs, vgg) = Vgg19Features::deterministic(dev);
        StructureLoss::Perceptual { _vs: vs, vgg }
    } else {
        StructureLoss::Census
    };
    let obj = Objective {
        flow,
        structure,
        weights: LossWeights::default(),
    };
    println!("| preset | patch | batch | flow | loss | ms/step | images/s | net fwd | flows | recon | bwd+AdamW |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    for preset in a.presets.iter().map(|&p| Preset::from(p)) {
        let vs = nn::VarStore::new(dev);
        let net = Drsc::new(&vs.root(), preset.config());
        init::fill_deterministic(&vs, 1.0, crate::net::param_kind);
        let params: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
        for &p in &a.patches {
            for &b in &a.batches {
                let bt = batch(b, p, dev);
                let mut opt = AdamW::new(AdamWConfig::default());
                let (mut tot, mut fwd, mut fl, mut rec, mut bwd) =
                    (vec![], vec![], vec![], vec![], vec![]);
                for i in 0..=a.steps {
                    let t0 = Instant::now();
                    let run = || {
                        let ta = Instant::now();
                        let out = net.forward(&bt.x, &bt.enc);
                        sync(dev);
                        let t_fwd = ta.elapsed().as_secs_f64();
                        let fr = out.gs.chunk(3, 1);
                        let e = [&fr[0], &fr[1], &fr[2]];
                        let tb = Instant::now();
                        let flows = GsFlows::estimate(obj.flow.as_ref(), e);
                        sync(dev);
                        let t_fl = tb.elapsed().as_secs_f64();
                        let tc = Instant::now();
                        let _ = reconstruct(e, &flows, &TimeCodes::from_prior(&bt.prior));
                        sync(dev);
                        (t_fwd, t_fl, tc.elapsed().as_secs_f64())
                    };
                    // Parts, measured on their own forward pass (no backward).
                    let (f1, f2, f3) = tch::no_grad(run);
                    let t1 = Instant::now();
                    let l = if a.bf16 {
                        tch::autocast(true, || obj.step(&net, &bt, None).losses)
                    } else {
                        obj.step(&net, &bt, None).losses
                    };
                    for g in params.values() {
                        let mut gr = g.grad();
                        if gr.defined() {
                            let _ = gr.zero_();
                        }
                    }
                    l.total.backward();
                    clip_grad_norm(&params, 20.0);
                    opt.step(&params, 1e-4);
                    sync(dev);
                    let full = t1.elapsed().as_secs_f64();
                    let _ = t0;
                    if i > 0 {
                        tot.push(full * 1e3);
                        fwd.push(f1 * 1e3);
                        fl.push(f2 * 1e3);
                        rec.push(f3 * 1e3);
                        bwd.push((full - f1 - f2 - f3).max(0.0) * 1e3);
                    }
                }
                let ms = median(tot);
                let row = Row {
                    preset: preset.to_string(),
                    patch: p,
                    batch: b,
                    flow: obj.flow.name().to_string(),
                    structure: obj.structure.name().to_string(),
                    device: crate::device::device_name(dev),
                    threads,
                    bf16: a.bf16,
                    ms_per_step: ms,
                    images_per_s: b as f64 * 1e3 / ms,
                    ms_net_forward: median(fwd),
                    ms_flows: median(fl),
                    ms_reconstruct: median(rec),
                    ms_backward_and_update: median(bwd),
                };
                println!(
                    "| {} | {} | {} | {} | {} | {:.0} | {:.2} | {:.0} | {:.0} | {:.0} | {:.0} |",
                    row.preset,
                    p,
                    b,
                    row.flow,
                    row.structure,
                    row.ms_per_step,
                    row.images_per_s,
                    row.ms_net_forward,
                    row.ms_flows,
                    row.ms_reconstruct,
                    row.ms_backward_and_update
                );
                rows.push(row);
            }
        }
    }
    if let Some(path) = &a.json {
        super::write_json(path, &rows)?;
    }
    Ok(())
}
