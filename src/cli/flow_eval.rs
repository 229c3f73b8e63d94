//! `drsc flow-eval`: end-point error and time per call of the flow estimators on synthetic scenes
//! with exact flows (`drsc synth` writes them to `FL/`), to choose the default estimator.

use crate::data::readers;
use crate::data::synth::{read_flo, FLOW_PAIRS};
use crate::flow::classical::{Classical, ClassicalConfig};
use crate::flow::pwc::Pwc;
use crate::flow::{epe, FlowEstimator};
use crate::{Error, Result};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

#[derive(Debug, clap::Args)]
pub struct FlowEvalArgs {
    /// A `drsc synth` output (its test/ split is used) or one split/sequence with FL/ files.
    #[arg(long)]
    pub data: PathBuf,
    /// PWC-Net weights (converted `network-default.pytorch`); without them PWC is skipped.
    #[arg(long)]
    pub pwc_weights: Option<PathBuf>,
    /// Also evaluate PWC-Net with the untrained deterministic weights (a sanity floor).
    #[arg(long)]
    pub pwc_untrained: bool,
    /// Classical variants to compare, as alpha:warps:iterations[:max_update] (the default
    /// config is always first).
    #[arg(long, value_delimiter = ',')]
    pub classical: Vec<String>,
    /// At most this many pairs (0: all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Border (pixels) ignored by the EPE.
    #[arg(long, default_value_t = 4)]
    pub border: i64,
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: super::values::DeviceArg,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
struct Row {
    estimator: String,
    epe: f64,
    /// EPE restricted to pixels whose true motion exceeds 2 px.
    epe_moving: f64,
    ms_per_call: f64,
    flows: usize,
}

fn parse_classical(s: &str) -> Result<ClassicalConfig> {
    let bad = || Error::InvalidArgument(format!("bad --classical {s:?} (alpha:warps:iterations)"));
    let v: Vec<&str> = s.split(':').collect();
    if v.len() != 3 && v.len() != 4 {
        return Err(bad());
    }
    let d = ClassicalConfig::default();
    Ok(ClassicalConfig {
        alpha: v[0].parse().map_err(|_| bad())?,
        warps: v[1].parse().map_err(|_| bad())?,
        iterations: v[2].parse().map_err(|_| bad())?,
        max_update: match v.get(3) {
            Some(m) => m.parse().map_err(|_| bad())?,
            None => d.max_update,
        },
        ..d
    })
}

pub fn run(a: FlowEvalArgs) -> Result<()> {
    let dev = a.device.resolve()?;
    let data = match readers::open_split(&a.data, "test") {
        Some(d) => d?,
        None => readers::open(&a.data)?,
    };
    // (first, second, truth) triples from the GT frames and the exact flows.
    let mut cases: Vec<(Tensor, Tensor, Tensor)> = Vec::new();
    for s in &data.samples {
        let Some(gs_dir) = s.gs.first().and_then(|p| p.parent()) else {
            continue;
        };
        let fl = gs_dir.with_file_name("FL");
        for (x, y) in FLOW_PAIRS {
            let f = fl.join(format!("{:08}_flow_{x}_{y}.flo", s.index));
            if !f.exists() {
                continue;
            }
            let first = readers::read_bgr(&s.gs[x])?.unsqueeze(0).to_device(dev);
            let second = readers::read_bgr(&s.gs[y])?.unsqueeze(0).to_device(dev);
            cases.push((first, second, read_flo(&f)?.unsqueeze(0).to_device(dev)));
        }
        if a.limit > 0 && cases.len() >= a.limit {
            cases.truncate(a.limit);
            break;
        }
    }
    if cases.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no FL/*.flo files (render the data with `drsc synth` without --no-flows)",
            data.root.display()
        )));
    }
    let mut ests: Vec<(String, Box<dyn FlowEstimator>)> = vec![(
        format!("classical {:?}", ClassicalConfig::default()),
        Box::new(Classical::default()),
    )];
    for c in &a.classical {
        let cfg = parse_classical(c)?;
        ests.push((format!("classical {c}"), Box::new(Classical::new(cfg))));
    }
    if let Some(p) = &a.pwc_weights {
        ests.push((
            "pwc (network-default)".into(),
            Box::new(Pwc::load(p, dev)?.1),
        ));
    }
    if a.pwc_untrained {
        ests.push((
            "pwc (untrained)".into(),
            Box::new(Pwc::deterministic(dev).1),
        ));
    }
    let zero = cases
        .iter()
        .map(|(_, _, t)| epe(&t.zeros_like(), t, a.border))
        .sum::<f64>()
        / cases.len() as f64;
    println!(
        "{} flows from {}; zero-flow EPE {zero:.3} px",
        cases.len(),
        data.root.display()
    );
    println!("| estimator | EPE (px) | EPE where |flow| > 2 px | ms/call |");
    println!("|---|---|---|---|");
    let mut rows = vec![Row {
        estimator: "zero flow".into(),
        epe: zero,
        epe_moving: f64::NAN,
        ms_per_call: 0.0,
        flows: cases.len(),
    }];
    for (name, est) in &ests {
        let (mut e, mut em, mut ms) = (0.0, 0.0, 0.0);
        let _ = tch::no_grad(|| est.flow(&cases[0].0, &cases[0].1)); // warm-up
        for (f, s, t) in &cases {
            let t0 = Instant::now();
            let pred = tch::no_grad(|| est.flow(f, s));
            if let Device::Cuda(i) = dev {
                tch::Cuda::synchronize(i as i64);
            }
            ms += t0.elapsed().as_secs_f64() * 1e3;
            e += epe(&pred, t, a.border);
            let moving = t
                .square()
                .sum_dim_intlist(1, false, Kind::Float)
                .sqrt()
                .gt(2.0);
            let err = (&pred - t)
                .square()
                .sum_dim_intlist(1, false, Kind::Float)
                .sqrt();
            let n = f64::try_from(moving.sum(Kind::Double)).unwrap_or(0.0);
            if n > 0.0 {
                em += f64::try_from((err * moving.to_kind(Kind::Float)).sum(Kind::Double))
                    .unwrap_or(0.0)
                    / n;
            }
        }
        let n = cases.len() as f64;
        let row = Row {
            estimator: name.clone(),
            epe: e / n,
            epe_moving: em / n,
            ms_per_call: ms / n,
            flows: cases.len(),
        };
        println!(
            "| {} | {:.3} | {:.3} | {:.1} |",
            row.estimator, row.epe, row.epe_moving, row.ms_per_call
        );
        rows.push(row);
    }
    if let Some(p) = &a.json {
        super::write_json(p, &rows)?;
    }
    Ok(())
}
