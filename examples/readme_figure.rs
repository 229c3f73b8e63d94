//! Renders the README's figure from one test pair of a `drsc synth` dataset: a grid whose
//! columns are the times 0, ½ and 1 of the readout and whose rows are the ground truth, the
//! learned default model and the geometric corrector; a first column holds the two RS inputs
//! (t2b beside the GT row, b2t beside the learned row). Also prints each row's PSNR.
//!
//! cargo run --release --example readme_figure -- SEQ_DIR INDEX OUT.png [WEIGHTS]
//! (without WEIGHTS the embedded default model is used)

use drsc::data::readers;
use drsc::eval::metrics;
use drsc::imageio::{write_png, RgbImage};
use drsc::infer::{Correct, Geometric, Model, NetworkCorrector, Schedule};
use drsc::pair::{bgr_to_rgb, RsPair};
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [seq, index, out, rest @ ..] = args.as_slice() else {
        anyhow::bail!("usage: readme_figure SEQ_DIR INDEX OUT.png [WEIGHTS]");
    };
    let data = readers::open(Path::new(seq))?;
    let index: usize = index.parse()?;
    let sample = data
        .samples
        .get(index)
        .ok_or_else(|| anyhow::anyhow!("{seq} has {} pairs", data.len()))?;
    let l = readers::load(sample, true)?;
    let gt = bgr_to_rgb(
        &l.gs.ok_or_else(|| anyhow::anyhow!("{seq}: no GT frames"))?,
        1,
    );
    let pair = RsPair::from_bgr(&l.x)?;
    let model = match rest.first() {
        Some(p) => Model::load(&PathBuf::from(p), None, Device::Cpu)?,
        None => Model::embedded_default(None, Device::Cpu)?,
    };
    // All 9 frames (the evaluation protocol), of which 0, 4, 8 are shown.
    let sched = Schedule::uniform(9)?;
    let learned = NetworkCorrector::new(model)
        .with_max_batch(7)
        .correct(&pair, &sched)?;
    let geometric = Geometric::default().correct(&pair, &sched)?;
    let score = |p: &Tensor| {
        (0..9)
            .map(|k| metrics::psnr(&p.get(k), &gt.get(k), metrics::TEST_BORDER))
            .sum::<f64>()
            / 9.0
    };
    println!(
        "PSNR over 9 frames: learned {:.2} dB, geometric {:.2} dB",
        score(&learned),
        score(&geometric)
    );
    let s = l.x.size();
    let (h, w, gap) = (s[2], s[3], 6);
    let canvas = Tensor::ones([3, 3 * h + 2 * gap, 4 * w + 3 * gap], tch::kind::FLOAT_CPU);
    let put = |img: &Tensor, row: i64, col: i64| {
        canvas
            .narrow(1, row * (h + gap), h)
            .narrow(2, col * (w + gap), w)
            .copy_(img);
    };
    put(&pair.t2b, 0, 0);
    put(&pair.b2t, 1, 0);
    for (col, k) in [0i64, 4, 8].into_iter().enumerate() {
        let col = col as i64 + 1;
        put(&gt.get(k), 0, col);
        put(&learned.get(k), 1, col);
        put(&geometric.get(k), 2, col);
    }
    write_png(&RgbImage::from_tensor(&canvas)?, Path::new(out))?;
    println!("wrote {out}");
    Ok(())
}
