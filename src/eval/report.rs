//! `drsc eval`: per-sequence and mean PSNR/SSIM over the 9 GT frames of every pair, for the model
//! and the naive baselines (t2b as is, b2t as is, the mean of the pair), with timing.

use super::{correct_bgr, score_frames};
use crate::data::readers::{load, Dataset};
use crate::geometry::PadMode;
use crate::infer::Schedule;
use crate::net::Drsc;
use crate::{Error, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;
use tch::{Device, Tensor};

/// Methods compared, in table order.
pub const METHODS: [&str; 4] = ["model", "t2b", "b2t", "mean"];

/// Mean scores of one method over a set of pairs.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Score {
    pub psnr: f64,
    pub ssim: f64,
    pub pairs: usize,
}

impl Score {
    fn add(&mut self, p: f64, s: f64) {
        self.psnr += p;
        self.ssim += s;
        self.pairs += 1;
    }

    fn finish(mut self) -> Self {
        if self.pairs > 0 {
            self.psnr /= self.pairs as f64;
            self.ssim /= self.pairs as f64;
        }
        self
    }
}

/// The evaluation result.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Border cropped before scoring.
    pub border: i64,
    /// Method → sequence → score.
    pub per_sequence: BTreeMap<String, BTreeMap<String, Score>>,
    /// Method → mean over all pairs.
    pub mean: BTreeMap<String, Score>,
    /// Mean model time per pair (9 frames, 7 calls), seconds.
    pub secs_per_pair: f64,
    pub pairs: usize,
}

/// Evaluates `net` on every pair of `data` (which must have GT).
pub fn evaluate(
    net: &Drsc,
    data: &Dataset,
    device: Device,
    border: i64,
    max_batch: usize,
    mut progress: impl FnMut(usize, usize),
) -> Result<EvalReport> {
    if !data.has_gt() {
        return Err(Error::InvalidArgument(format!(
            "{}: evaluation needs GT frames (RS-GOPRO layout with GS/)",
            data.root.display()
        )));
    }
    let sched = Schedule::uniform(9)?;
    let mut acc: BTreeMap<String, BTreeMap<String, Score>> = BTreeMap::new();
    let mut total: BTreeMap<String, Score> = BTreeMap::new();
    let mut secs = 0.0;
    for (i, s) in data.samples.iter().enumerate() {
        let l = load(s, true)?;
        let gt =
            l.gs.ok_or_else(|| Error::InvalidArgument("missing GT".into()))?;
        let x = l.x.to_device(device);
        let t = Instant::now();
        let pred =
            correct_bgr(net, &x, &sched, PadMode::Circular, max_batch).to_device(Device::Cpu);
        secs += t.elapsed().as_secs_f64();
        let x = x.to_device(Device::Cpu);
        let rep = |img: Tensor| img.unsqueeze(0).expand_as(&gt);
        let outs = [
            pred,
            rep(x.get(0)),
            rep(x.get(1)),
            rep((x.get(0) + x.get(1)) * 0.5),
        ];
        for (m, o) in METHODS.iter().zip(outs.iter()) {
            let (p, q) = score_frames(o, &gt, border);
            acc.entry(m.to_string())
                .or_default()
                .entry(s.seq.clone())
                .or_default()
                .add(p, q);
            total.entry(m.to_string()).or_default().add(p, q);
        }
        progress(i + 1, data.len());
    }
    let per_sequence = acc
        .into_iter()
        .map(|(m, seqs)| (m, seqs.into_iter().map(|(k, v)| (k, v.finish())).collect()))
        .collect();
    Ok(EvalReport {
        border,
        per_sequence,
        mean: total.into_iter().map(|(k, v)| (k, v.finish())).collect(),
        secs_per_pair: secs / data.len().max(1) as f64,
        pairs: data.len(),
    })
}

impl EvalReport {
    /// A markdown table: one row per sequence and the mean, PSNR/SSIM per method.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        s.push_str("| sequence | pairs |");
        for m in METHODS {
            s.push_str(&format!(" {m} PSNR | {m} SSIM |"));
        }
        s.push('\n');
        s.push_str("|---|---|");
        for _ in METHODS {
            s.push_str("---|---|");
        }
        s.push('\n');
        let seqs: Vec<&String> = self
            .per_sequence
            .get("model")
            .map(|m| m.keys().collect())
            .unwrap_or_default();
        let row = |name: &str, get: &dyn Fn(&str) -> Option<Score>| {
            let n = get("model").map_or(0, |x| x.pairs);
            let mut r = format!("| {name} | {n} |");
            for m in METHODS {
                match get(m) {
                    Some(x) => r.push_str(&format!(" {:.2} | {:.4} |", x.psnr, x.ssim)),
                    None => r.push_str(" - | - |"),
                }
            }
            r.push('\n');
            r
        };
        for q in seqs {
            s.push_str(&row(q, &|m| {
                self.per_sequence.get(m).and_then(|x| x.get(q)).cloned()
            }));
        }
        s.push_str(&row("**mean**", &|m| self.mean.get(m).cloned()));
        s.push_str(&format!(
            "\nborder {} px, 8-bit, MATLAB SSIM; model time {:.3} s per pair (9 frames)\n",
            self.border, self.secs_per_pair
        ));
        s
    }
}
