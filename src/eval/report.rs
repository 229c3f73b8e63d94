//! `drsc eval`: per-sequence, per-group and mean PSNR/SSIM over the 9 GT frames of every pair,
//! for the corrected methods (learned models, the geometric corrector) and the naive baselines
//! (t2b as is, b2t as is, the mean of the pair), with timing.

use super::metrics::Reference;
use super::{score_against, score_still, FrameMeans};
use crate::data::readers::{load, Dataset, Sample};
use crate::data::synth::read_scene_info;
use crate::geometric::RigTracker;
use crate::infer::{correct_all, correct_in_stream, Correct};
use crate::pair::{bgr_to_rgb, RsPair};
use crate::schedule::Schedule;
use crate::{Error, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;
use tch::{Device, Tensor};

/// The naive baselines, scored after the subjects, in table order.
pub const BASELINES: [&str; 3] = ["t2b", "b2t", "mean"];

/// Group of sequences without a `scene.json` (data from other sources than `drsc synth`).
pub const UNGROUPED: &str = "all";

/// A corrector under evaluation, under the name its rows carry.
pub struct Subject {
    pub name: String,
    pub corrector: Box<dyn Correct>,
    /// The split's pairs come from one rig: its misalignment pools over them in order, as
    /// over a video's or a WebSocket stream's pairs ([`Subject::in_stream`]).
    stream: Option<std::sync::Mutex<StreamRig>>,
}

/// A [`Subject::in_stream`]'s pooled rig, and how many pairs it realigned.
#[derive(Debug, Default)]
struct StreamRig {
    tracker: RigTracker,
    realigned: usize,
}

impl Subject {
    pub fn new(name: impl Into<String>, corrector: Box<dyn Correct>) -> Self {
        Self {
            name: name.into(),
            corrector,
            stream: None,
        }
    }

    /// The same, correcting the split's pairs in order as one stream of one rig (its
    /// misalignment pooled over them: [`RigTracker`]).
    pub fn in_stream(mut self) -> Self {
        self.stream = Some(Default::default());
        self
    }

    /// Pairs a [`Subject::in_stream`] realigned so far, and the pooled misalignment now.
    pub fn stream_rig(&self) -> Option<(usize, Option<crate::geometric::align::Misalignment>)> {
        let s = self.stream.as_ref()?.lock().ok()?;
        Some((s.realigned, s.tracker.hint()))
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The frames of `pair` at the schedule's times → `[N, 3, H, W]` RGB on the CPU.
    fn correct(&self, pair: &RsPair, sched: &Schedule) -> Result<Tensor> {
        let frames = match &self.stream {
            Some(s) => {
                let mut s = s
                    .lock()
                    .map_err(|_| Error::Internal("the stream's rig lock is poisoned".into()))?;
                let (frames, rig) =
                    correct_in_stream(self.corrector.as_ref(), pair, sched, s.tracker.hint())?;
                s.tracker.record(&rig);
                s.realigned += usize::from(rig.applied.is_some());
                frames
            }
            None => correct_all(self.corrector.as_ref(), pair, sched)?,
        };
        Ok(frames.to_device(Device::Cpu))
    }
}

/// Mean scores of one method over a set of pairs.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Score {
    pub psnr: f64,
    pub ssim: f64,
    pub pairs: usize,
    /// Frames identical to their GT, which score [`super::metrics::psnr_ceiling`] (the
    /// official script's infinity would make the mean infinite).
    pub exact: usize,
}

impl Score {
    fn add(&mut self, f: &FrameMeans) {
        self.psnr += f.psnr;
        self.ssim += f.ssim;
        self.exact += f.exact;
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

type Table = BTreeMap<String, BTreeMap<String, Score>>;

/// The wall time of an evaluation, seconds: waiting for decoded pairs (decoding runs on a
/// loader thread, overlapped with the rest), correcting (every subject), scoring (every method
/// incl. the baselines), and in all.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TimeSplit {
    pub load_wait: f64,
    pub correct: f64,
    pub score: f64,
    pub total: f64,
}

/// The evaluation result.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Border cropped before scoring.
    pub border: i64,
    /// Methods in table order: the subjects, then [`BASELINES`].
    pub methods: Vec<String>,
    /// Method → sequence → score.
    pub per_sequence: Table,
    /// Method → group (`camera`, `objects` from `scene.json`, else [`UNGROUPED`]) → score.
    pub per_group: Table,
    /// Method → mean over all pairs.
    pub mean: BTreeMap<String, Score>,
    /// Subject → mean time per pair (9 frames), seconds.
    pub secs_per_pair: BTreeMap<String, f64>,
    /// Where the evaluation's wall time went.
    pub time: TimeSplit,
    pub pairs: usize,
}

/// The group of a sample (its sequence's `scene.json` group, else [`UNGROUPED`]) and its rig's
/// trigger offset (`scene.json`'s, else 0).
fn scene_of(s: &Sample) -> (String, f64) {
    s.t2b
        .parent()
        .and_then(|rs| rs.parent())
        .and_then(read_scene_info)
        .map_or_else(
            || (UNGROUPED.to_string(), 0.0),
            |i| (i.group, i.sync_offset),
        )
}

/// Evaluates every subject on every pair of `data` (which must have GT), with the baselines.
/// `sync_offset`: the rig's trigger offset ([`RsPair::sync_offset`]) for every pair; `None`:
/// each sequence's own (`drsc synth --sync-offset` records it in its `scene.json`), else 0.
/// `rig`: the calibration every b2t image is aligned with first (as `drsc correct --rig`); the
/// b2t baseline is then the aligned image.
pub fn evaluate(
    subjects: &[Subject],
    data: &Dataset,
    device: Device,
    border: i64,
    sync_offset: Option<f64>,
    rig: Option<&crate::rig::Rig>,
    mut progress: impl FnMut(usize, usize),
) -> Result<EvalReport> {
    if !data.has_gt() {
        return Err(Error::InvalidArgument(format!(
            "{}: evaluation needs GT frames (RS-GOPRO layout with GS/)",
            data.root.display()
        )));
    }
    let mut names: Vec<String> = subjects.iter().map(|s| s.name().to_string()).collect();
    for (i, n) in names.iter().enumerate() {
        if names[..i].contains(n) || BASELINES.contains(&n.as_str()) {
            return Err(Error::InvalidArgument(format!(
                "method name {n:?} is used twice"
            )));
        }
    }
    names.extend(BASELINES.iter().map(|s| s.to_string()));
    let sched = Schedule::uniform(9)?;
    let (mut seqs, mut groups) = (Table::new(), Table::new());
    let mut total: BTreeMap<String, Score> = BTreeMap::new();
    let mut secs: BTreeMap<String, f64> = BTreeMap::new();
    let mut split = TimeSplit::default();
    let started = Instant::now();
    // Decoding the next pairs (11 PNGs each) overlaps the correction of this one.
    let (tx, rx) = std::sync::mpsc::sync_channel(2);
    let samples = &data.samples;
    std::thread::scope(|scope| -> Result<()> {
        scope.spawn(move || {
            for s in samples {
                if tx.send(load(s, true).map(|l| (l, scene_of(s)))).is_err() {
                    return;
                }
            }
        });
        for (i, s) in data.samples.iter().enumerate() {
            let t = Instant::now();
            let (l, (group, own_sync)) = rx
                .recv()
                .map_err(|_| Error::Internal("the evaluation loader stopped".into()))??;
            split.load_wait += t.elapsed().as_secs_f64();
            let gt = l.gs.ok_or_else(|| {
                Error::InvalidArgument(format!("{}: missing GT frames", s.t2b.display()))
            })?;
            // Readers give BGR (the network's order); scoring is per channel, done in RGB.
            let gt = bgr_to_rgb(&gt, 1);
            let mut pair = RsPair::from_bgr(&l.x)?;
            if let Some(rig) = rig {
                let sz = pair.b2t.size();
                let (h, w) = (sz[sz.len() - 2], sz[sz.len() - 1]);
                rig.check_size((w as usize, h as usize))
                    .map_err(|e| Error::InvalidArgument(format!("{}: {e}", s.b2t.display())))?;
                pair.b2t = rig.apply(&pair.b2t.view([3, h, w])).view(&sz[..]);
            }
            let on_device = RsPair {
                t2b: pair.t2b.to_device(device),
                b2t: pair.b2t.to_device(device),
                sync_offset: sync_offset.unwrap_or(own_sync),
            };
            let mut outs = Vec::new();
            for sub in subjects {
                let t = Instant::now();
                outs.push(sub.correct(&on_device, &sched)?);
                let dt = t.elapsed().as_secs_f64();
                *secs.entry(sub.name().to_string()).or_default() += dt;
                split.correct += dt;
            }
            let t = Instant::now();
            // The GT's quantisation and SSIM statistics, once for all methods; the baselines
            // are still images, scored against every GT frame.
            let reference = Reference::new(&gt, border);
            let mut scores: Vec<FrameMeans> =
                outs.iter().map(|o| score_against(o, &reference)).collect();
            for still in [
                pair.t2b.shallow_clone(),
                pair.b2t.shallow_clone(),
                (&pair.t2b + &pair.b2t) * 0.5,
            ] {
                scores.push(score_still(&still, &reference));
            }
            for (m, f) in names.iter().zip(scores.iter()) {
                let add = |t: &mut Table, key: &str| {
                    t.entry(m.clone())
                        .or_default()
                        .entry(key.to_string())
                        .or_default()
                        .add(f)
                };
                add(&mut seqs, &s.seq);
                add(&mut groups, &group);
                total.entry(m.clone()).or_default().add(f);
            }
            split.score += t.elapsed().as_secs_f64();
            progress(i + 1, data.len());
        }
        Ok(())
    })?;
    split.total = started.elapsed().as_secs_f64();
    let finish = |t: Table| -> Table {
        t.into_iter()
            .map(|(m, v)| (m, v.into_iter().map(|(k, s)| (k, s.finish())).collect()))
            .collect()
    };
    let n = data.len().max(1) as f64;
    Ok(EvalReport {
        border,
        methods: names,
        per_sequence: finish(seqs),
        per_group: finish(groups),
        mean: total.into_iter().map(|(k, v)| (k, v.finish())).collect(),
        secs_per_pair: secs.into_iter().map(|(k, v)| (k, v / n)).collect(),
        time: split,
        pairs: data.len(),
    })
}

impl EvalReport {
    fn table(&self, first: &str, rows: &[(String, BTreeMap<String, Score>)]) -> String {
        let mut s = format!("| {first} | pairs |");
        for m in &self.methods {
            s.push_str(&format!(" {m} PSNR | {m} SSIM |"));
        }
        s.push_str("\n|---|---|");
        for _ in &self.methods {
            s.push_str("---|---|");
        }
        s.push('\n');
        for (name, by_method) in rows {
            let n = by_method.values().next().map_or(0, |x| x.pairs);
            s.push_str(&format!("| {name} | {n} |"));
            for m in &self.methods {
                match by_method.get(m) {
                    Some(x) => s.push_str(&format!(" {:.2} | {:.4} |", x.psnr, x.ssim)),
                    None => s.push_str(" - | - |"),
                }
            }
            s.push('\n');
        }
        s
    }

    /// Rows of `t` (method → key → score) turned into key → method → score.
    fn rows(&self, t: &Table) -> Vec<(String, BTreeMap<String, Score>)> {
        let mut out: BTreeMap<String, BTreeMap<String, Score>> = BTreeMap::new();
        for (m, by_key) in t {
            for (k, s) in by_key {
                out.entry(k.clone())
                    .or_default()
                    .insert(m.clone(), s.clone());
            }
        }
        out.into_iter().collect()
    }

    /// Markdown: the summary table (one row per group and the mean), then the per-sequence one.
    pub fn markdown(&self) -> String {
        let mut summary = self.rows(&self.per_group);
        summary.push(("**mean**".into(), self.mean.clone()));
        let mut s = self.table("group", &summary);
        s.push_str(&format!(
            "\nborder {} px, 8-bit, MATLAB SSIM; time per pair (9 frames):",
            self.border
        ));
        for (m, t) in &self.secs_per_pair {
            s.push_str(&format!(" {m} {t:.3} s;"));
        }
        s.pop();
        let exact: Vec<String> = self
            .methods
            .iter()
            .filter_map(|m| self.mean.get(m).map(|x| (m, x.exact)))
            .filter(|(_, n)| *n > 0)
            .map(|(m, n)| format!("{m} {n}"))
            .collect();
        if !exact.is_empty() {
            s.push_str(&format!(
                "\nframes identical to the GT (scored as a one-level error in one sample, the \
                 highest finite PSNR, where the official script gives infinity): {}",
                exact.join(", ")
            ));
        }
        let t = &self.time;
        s.push_str(&format!(
            "\nwall time {:.1} s: correcting {:.1} s, scoring {:.1} s, waiting for decoded pairs \
             {:.1} s",
            t.total, t.correct, t.score, t.load_wait
        ));
        s.push_str("\n\n");
        s.push_str(&self.table("sequence", &self.rows(&self.per_sequence)));
        s
    }
}
