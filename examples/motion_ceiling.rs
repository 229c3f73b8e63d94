//! What would perfect motion give? Scores a `drsc synth` split, per group, with the geometric
//! corrector as served and with the exact motion the synthesizer knows, to tell the error of the
//! motion estimate apart from the error of the model that renders from it.
//!
//! Rows (PSNR dB over the 9 GT frames, 20-px border, 8-bit, like `drsc eval`):
//! * `geometric`: the corrector as served (estimated velocities).
//! * `exact velocity`: the same renderer with each view's exact velocity (`FL/*_vel_*.flo`, the
//!   secant of the true motion over the readout) instead of the estimated one.
//! * `exact displacement, splat`: each view forward-splatted with its pixels' exact displacement
//!   to the frame's time (`FL/*_disp_*.flo`, true motion: rotation and zoom that change within
//!   the readout included), both views weighted by exposure-time distance and, for visibility,
//!   by how much a pixel's motion differs from the view's median motion (the moving object in
//!   front); pixels no view reaches keep the geometric frame.
//! * `best of three per 16 px`: per 16×16 block, whichever of the t2b splat, the b2t splat and the
//!   geometric frame is nearest the GT (an oracle of visibility on exact motion).
//!
//! Data: `drsc synth … --displacements` (the velocities come with every synth that writes flows).
//!
//! cargo run --release --example motion_ceiling -- SPLIT_DIR [THREADS]

use anyhow::{bail, Context, Result};
use drsc::data::readers::{self, Sample};
use drsc::data::synth::{read_flo, read_scene_info};
use drsc::eval::score_frames;
use drsc::geometric::{GeometricCorrector, Velocities};
use drsc::pair::bgr_to_rgb;
use drsc::warp::splat;
use std::collections::BTreeMap;
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// Visibility weight per px/readout of a pixel's motion away from its view's median motion.
const DEPTH_BETA: f64 = 2.0;
/// Exposure-time scale of the views' weights in the splat.
const TIME_TAU: f64 = 0.25;
/// Block side of the visibility oracle.
const BLOCK: i64 = 16;
const BORDER: i64 = 20;
const ROWS: [&str; 4] = [
    "geometric",
    "exact velocity",
    "exact displacement, splat",
    "best of three per 16 px",
];

fn flo(dir: &Path, name: String) -> Result<Tensor> {
    let p = dir.join(name);
    Ok(read_flo(&p)
        .with_context(|| format!("{} (run drsc synth with --displacements)", p.display()))?
        .unsqueeze(0))
}

/// Forward splat of one view `[1, 3, H, W]` by its displacement `[1, 2, H, W]`, each pixel
/// weighted by `z` `[1, 1, H, W]` → (weighted colour sum `[1, 3, H, W]`, weight `[1, 1, H, W]`).
fn splat_view(img: &Tensor, disp: &Tensor, z: &Tensor) -> (Tensor, Tensor) {
    let (s, _) = splat(&Tensor::cat(&[img * z, z.shallow_clone()], 1), disp);
    (s.narrow(1, 0, 3), s.narrow(1, 3, 1))
}

/// How far each pixel's velocity `[1, 2, H, W]` is from the view's median, as a visibility
/// weight `[1, 1, H, W]`.
fn depth_weight(v: &Tensor) -> Result<Tensor> {
    let med = |c: i64| -> Result<f64> { Ok(f64::try_from(v.narrow(1, c, 1).median())?) };
    let (mu, mv) = (med(0)?, med(1)?);
    let d = ((v.narrow(1, 0, 1) - mu).square() + (v.narrow(1, 1, 1) - mv).square()).sqrt();
    Ok((d * DEPTH_BETA).clamp(-30.0, 30.0).exp())
}

/// Per-pixel absolute error `[1, 1, H, W]` averaged over `BLOCK`² blocks.
fn block_error(x: &Tensor, gt: &Tensor) -> Tensor {
    let s = gt.size();
    (x - gt)
        .abs()
        .sum_dim_intlist(1, true, Kind::Float)
        .avg_pool2d([BLOCK, BLOCK], [BLOCK, BLOCK], [0, 0], true, true, None)
        .upsample_nearest2d([s[2], s[3]], None, None)
}

/// The four rows' PSNR for one pair.
fn score_pair(geo: &GeometricCorrector, s: &Sample) -> Result<[f64; 4]> {
    let l = readers::load(s, true)?;
    let x = bgr_to_rgb(&l.x, 1);
    let gt = bgr_to_rgb(&l.gs.context("no GT frames")?, 1);
    let (a, b) = (x.narrow(0, 0, 1), x.narrow(0, 1, 1));
    let (h, w) = (a.size()[2], a.size()[3]);
    let fl = s
        .t2b
        .parent()
        .and_then(Path::parent)
        .context("layout")?
        .join("FL");
    let i = s.index;
    let times: Vec<f64> = (0..9).map(|k| k as f64 / 8.0).collect();
    let est = geo.velocities(&a, &b);
    let geo_frames = geo.frames_with(&a, &b, &est, &times);
    let exact = Velocities {
        t2b: flo(&fl, format!("{i:08}_vel_t2b.flo"))?,
        b2t: flo(&fl, format!("{i:08}_vel_b2t.flo"))?,
        align: None,
    };
    let vel_frames = geo.frames_with(&a, &b, &exact, &times);
    // The b2t view's gain matched to t2b's by the mean ratio (the hard split's views differ).
    let mean = |t: &Tensor| t.mean_dim(&[2i64, 3][..], true, Kind::Float);
    let b = &b * (mean(&a) / mean(&b));
    let rows = Tensor::arange(h, (Kind::Float, Device::Cpu)).view([1, 1, h, 1]) / (h - 1) as f64;
    let rows = rows.expand([1, 1, h, w], false);
    let exposure = [rows.shallow_clone(), 1.0 - &rows];
    let depth = [depth_weight(&exact.t2b)?, depth_weight(&exact.b2t)?];
    let (mut splatted, mut picked) = (Vec::new(), Vec::new());
    for (k, &t) in times.iter().enumerate() {
        let fallback = geo_frames.get(k as i64).unsqueeze(0);
        let g = gt.get(k as i64).unsqueeze(0);
        let (mut num, mut den) = (fallback.zeros_like(), rows.zeros_like());
        let mut views = Vec::new();
        for (j, (img, name)) in [(&a, "t2b"), (&b, "b2t")].into_iter().enumerate() {
            let disp = flo(&fl, format!("{i:08}_disp_{name}_{k}.flo"))?;
            let near = (-((&exposure[j] - t).abs() / TIME_TAU)).exp() + 1e-3;
            let (n, d) = splat_view(img, &disp, &(&depth[j] * near));
            num += &n;
            den += &d;
            let (n1, d1) = splat_view(img, &disp, &depth[j]);
            let reached = d1.gt(1e-6).expand([1, 3, h, w], false);
            views.push((n1 / d1.clamp_min(1e-12)).where_self(&reached, &fallback));
        }
        let reached = den.gt(1e-6).expand([1, 3, h, w], false);
        splatted.push((num / den.clamp_min(1e-12)).where_self(&reached, &fallback));
        let cands = [&views[0], &views[1], &fallback];
        let errs = Tensor::cat(&cands.map(|c| block_error(c, &g)), 1);
        let best = errs.argmin(1, true);
        let mut out = fallback.shallow_clone();
        for (c, cand) in cands.iter().enumerate().take(2) {
            out = cand.where_self(&best.eq(c as i64).expand([1, 3, h, w], false), &out);
        }
        picked.push(out);
    }
    let score = |f: &Tensor| score_frames(&f.clamp(0.0, 1.0), &gt, BORDER).0;
    Ok([
        score(&geo_frames),
        score(&vel_frames),
        score(&Tensor::cat(&splatted, 0)),
        score(&Tensor::cat(&picked, 0)),
    ])
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let Some(split) = args.next() else {
        bail!("usage: motion_ceiling SPLIT_DIR [THREADS]");
    };
    let threads: usize = args.next().map_or(Ok(2), |s| s.parse())?;
    tch::set_num_threads(threads as i32);
    let data = readers::open(Path::new(&split))?;
    let geo = GeometricCorrector::default();
    let mut groups: BTreeMap<String, Vec<[f64; 4]>> = BTreeMap::new();
    for s in &data.samples {
        let group = s
            .t2b
            .parent()
            .and_then(Path::parent)
            .and_then(read_scene_info)
            .map_or_else(|| "all".to_string(), |i| i.group);
        let r = score_pair(&geo, s)?;
        eprintln!("{} {} {group}: {r:.2?}", s.seq, s.index);
        groups.entry(group).or_default().push(r);
    }
    let all: Vec<[f64; 4]> = groups.values().flatten().copied().collect();
    print!("| motion | ");
    for g in groups.keys() {
        print!("{g} ({}) | ", groups[g].len());
    }
    println!("mean ({}) |", all.len());
    println!("|---|{}---|", "---|".repeat(groups.len()));
    for (r, name) in ROWS.iter().enumerate() {
        let avg = |v: &[[f64; 4]]| v.iter().map(|x| x[r]).sum::<f64>() / v.len().max(1) as f64;
        print!("| {name} | ");
        for v in groups.values() {
            print!("{:.2} | ", avg(v));
        }
        println!("{:.2} |", avg(&all));
    }
    Ok(())
}
