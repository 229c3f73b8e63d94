//! `drsc flow-eval`: end-point error and time per call of the flow estimators on synthetic scenes
//! with exact flows (`drsc synth` writes them to `FL/`), to choose the default estimators
//! (evaluation logic: [`crate::flow::eval`]).

use crate::flow::classical::{Classical, ClassicalConfig};
use crate::flow::dis::DisParams;
use crate::flow::epe;
use crate::flow::eval::{evaluate, load_cases, Estimator, Row};
use crate::flow::pwc::Pwc;
use crate::{Error, Result};
use std::path::PathBuf;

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
    /// Classical variants to compare, as `alpha:warps:iterations[:max_update]` (the default
    /// config is always first).
    #[arg(long, value_delimiter = ',')]
    pub classical: Vec<String>,
    /// DIS variants to compare, as `patch:stride:iterations[:refine[:alpha[:finest]]]` (the
    /// default is always evaluated).
    #[arg(long, value_delimiter = ',')]
    pub dis: Vec<String>,
    /// Resize every case to WxH first (flows scaled with the image), e.g. 320x240.
    #[arg(long)]
    pub size: Option<String>,
    /// At most this many flows (0: all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Border (pixels) ignored by the EPE.
    #[arg(long, default_value_t = 4)]
    pub border: i64,
    /// Intra-op threads (default: libtorch's choice; the DIS pool follows it).
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: super::values::DeviceArg,
    #[arg(long)]
    pub json: Option<PathBuf>,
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

fn parse_dis(s: &str) -> Result<DisParams> {
    let bad = || {
        Error::InvalidArgument(format!(
            "bad --dis {s:?} (patch:stride:iterations[:refine[:alpha[:finest]]])"
        ))
    };
    let v: Vec<&str> = s.split(':').collect();
    if !(3..=6).contains(&v.len()) {
        return Err(bad());
    }
    let d = DisParams::default();
    let num = |i: usize, def: usize| -> Result<usize> {
        v.get(i).map_or(Ok(def), |x| x.parse().map_err(|_| bad()))
    };
    let p = DisParams {
        patch: num(0, d.patch)?,
        stride: num(1, d.stride)?,
        iterations: num(2, d.iterations)?,
        refine: num(3, d.refine)?,
        refine_alpha: v
            .get(4)
            .map_or(Ok(d.refine_alpha), |x| x.parse().map_err(|_| bad()))?,
        finest: num(5, d.finest)?,
        ..d
    };
    if p.patch < 2 || p.stride == 0 || p.stride > p.patch {
        return Err(bad());
    }
    Ok(p)
}

fn print(r: &Row) {
    let m = r.epe_moving.map_or("–".into(), |m| format!("{m:.3}"));
    println!(
        "| {} | {:.3} | {m} | {:.1} |",
        r.estimator, r.epe, r.ms_per_call
    );
}

pub fn run(a: FlowEvalArgs) -> Result<()> {
    if let Some(t) = a.threads {
        tch::set_num_threads(t.max(1) as i32);
    }
    let dev = a.device.resolve()?;
    let (root, mut cases) = load_cases(&a.data, a.limit, dev)?;
    if let Some(s) = &a.size {
        let (w, h) = super::parse_size(s)?;
        cases = cases.iter().map(|c| c.resized(w, h)).collect();
    }
    let mut ests: Vec<(String, Estimator)> = vec![
        (
            format!("classical {:?}", ClassicalConfig::default()),
            Estimator::Tensor(Box::new(Classical::default())),
        ),
        (
            format!("dis {:?}", DisParams::default()),
            Estimator::Dis(DisParams::default()),
        ),
    ];
    for c in &a.classical {
        let cfg = parse_classical(c)?;
        ests.push((
            format!("classical {c}"),
            Estimator::Tensor(Box::new(Classical::new(cfg))),
        ));
    }
    for c in &a.dis {
        ests.push((format!("dis {c}"), Estimator::Dis(parse_dis(c)?)));
    }
    if let Some(p) = &a.pwc_weights {
        ests.push((
            "pwc (network-default)".into(),
            Estimator::Tensor(Box::new(Pwc::load(p, dev)?.1)),
        ));
    }
    if a.pwc_untrained {
        ests.push((
            "pwc (untrained)".into(),
            Estimator::Tensor(Box::new(Pwc::deterministic(dev).1)),
        ));
    }
    let zero = cases
        .iter()
        .map(|c| epe(&c.truth.zeros_like(), &c.truth, a.border))
        .sum::<f64>()
        / cases.len() as f64;
    let s = cases[0].truth.size();
    println!(
        "{} flows from {} at {}x{}, {} threads; zero-flow EPE {zero:.3} px",
        cases.len(),
        root.display(),
        s[3],
        s[2],
        tch::get_num_threads()
    );
    println!("| estimator | EPE (px) | EPE where |flow| > 2 px | ms/call |");
    println!("|---|---|---|---|");
    let mut rows = Vec::new();
    for (name, est) in &ests {
        let row = evaluate(name, est, &cases, a.border)?;
        print(&row);
        rows.push(row);
    }
    if let Some(p) = &a.json {
        #[derive(serde::Serialize)]
        struct Report<'a> {
            zero_flow_epe: f64,
            rows: &'a [Row],
        }
        super::write_json(
            p,
            &Report {
                zero_flow_epe: zero,
                rows: &rows,
            },
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn dis_variants_parse_or_fail_clearly() {
        let p = super::parse_dis("6:3:8:2:0.03:1").unwrap();
        assert_eq!(
            (p.patch, p.stride, p.iterations, p.refine, p.finest),
            (6, 3, 8, 2, 1)
        );
        assert!(super::parse_dis("8:4").is_err());
        assert!(super::parse_dis("8:9:4").is_err());
        assert!(super::parse_dis("a:4:4").is_err());
    }
}
