//! Writes inputs for trying `drsc correct` without a camera rig or trained weights:
//! an analytic dual RS pair (`t2b.png`, `b2t.png`) of the given size and a file with the
//! deterministic (untrained) weights of a preset.
//!
//! cargo run --release --example make_demo_inputs -- OUT_DIR [WIDTH HEIGHT] [official|lite]

use drsc::infer::Model;
use drsc::net::Preset;
use drsc::weights;
use std::path::PathBuf;
use tch::{Device, Kind, Tensor};

fn render(h: i64, w: i64, reverse: bool) -> Tensor {
    let opts = (Kind::Double, Device::Cpu);
    let ys = Tensor::arange(h, opts).view([h, 1]);
    let t = &ys / (h - 1) as f64;
    let t = if reverse { -t + 1.0 } else { t };
    let xs = Tensor::arange(w, opts).view([1, w]);
    // Pan (12, 4) px per readout plus a slight rotation about the centre.
    let (cx, cy) = ((w - 1) as f64 / 2.0, (h - 1) as f64 / 2.0);
    let ang = &t * 0.03;
    let dx = &xs - cx;
    let dy = &ys - cy;
    let x0 = &dx * ang.cos() + &dy * ang.sin() + cx - &t * 12.0;
    let y0 = -&dx * ang.sin() + &dy * ang.cos() + cy - &t * 4.0;
    let ch = |fx: f64, fy: f64, p: f64| (&x0 * fx + &y0 * fy + p).sin() * 0.25 + 0.5;
    Tensor::stack(
        &[
            ch(0.05, 0.021, 0.0) + ch(0.013, -0.04, 1.0) * 0.5 - 0.25,
            ch(-0.03, 0.05, 2.0),
            ch(0.02, 0.07, 4.0) * 0.7 + ch(0.09, 0.01, 3.0) * 0.3,
        ],
        0,
    )
    .clamp(0.0, 1.0)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = PathBuf::from(args.first().map_or("demo", String::as_str));
    let w: i64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(640);
    let h: i64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(640);
    let preset = match args.get(3).map(String::as_str) {
        Some("lite") => Preset::Lite,
        _ => Preset::Official,
    };
    std::fs::create_dir_all(&out).expect("create output folder");
    for (name, rev) in [("t2b", false), ("b2t", true)] {
        let img = render(h, w, rev);
        let u8s = (img * 255.0)
            .round()
            .to_kind(Kind::Uint8)
            .permute([1, 2, 0])
            .contiguous();
        let data: Vec<u8> = Vec::try_from(u8s.flatten(0, -1)).expect("pixels");
        image::RgbImage::from_raw(w as u32, h as u32, data)
            .expect("buffer")
            .save(out.join(format!("{name}.png")))
            .expect("write png");
    }
    let m = Model::deterministic(preset.config(), 1.0, Device::Cpu);
    let path = out.join(format!("{preset}-untrained.safetensors"));
    weights::save_var_store(
        &m.vs,
        &path,
        &weights::config_metadata(&preset.config()),
        false,
    )
    .expect("write weights");
    println!(
        "wrote {}/{{t2b,b2t}}.png and {}",
        out.display(),
        path.display()
    );
}
