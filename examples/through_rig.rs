//! Records synthetic data through a rig: what a real rig's b2t camera would have recorded,
//! to measure `drsc calibrate` and `--rig` (README, "Rig calibration").
//!
//! cargo run --release --example through_rig -- RIG.json SPLIT OUT_SPLIT
//!     copies an RS-GOPRO split (or root), every `*_rs_b2t.png` through `Rig::simulate`
//!     (t2b images and GT copied as they are);
//! cargo run --release --example through_rig -- RIG.json --still PHOTO OUT_DIR
//!     writes a static calibration pair of a photo (centre crop to the rig's size):
//!     `OUT_DIR/static_t2b.png` and `OUT_DIR/static_b2t.png`.

use drsc::imageio::{read, write_png, RgbImage};
use drsc::rig::Rig;
use std::path::Path;
use tch::Tensor;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: through_rig RIG.json SPLIT OUT_SPLIT | RIG.json --still PHOTO OUT_DIR";
    let [rig, rest @ ..] = args.as_slice() else {
        return Err(usage.into());
    };
    let rig = Rig::load(Path::new(rig))?;
    match rest {
        [flag, photo, out] if flag == "--still" => still(&rig, Path::new(photo), Path::new(out)),
        [src, out] => copy(&rig, Path::new(src), Path::new(out)),
        _ => Err(usage.into()),
    }
}

fn still(rig: &Rig, photo: &Path, out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let img = read(photo)?.to_tensor();
    let s = img.size();
    let [w, h] = rig.size.map(|v| v as i64);
    if s[1] < h || s[2] < w {
        return Err(format!("{} is smaller than the rig's {w}x{h}", photo.display()).into());
    }
    let crop = img
        .narrow(1, (s[1] - h) / 2, h)
        .narrow(2, (s[2] - w) / 2, w)
        .contiguous();
    std::fs::create_dir_all(out)?;
    write_png(&RgbImage::from_tensor(&crop)?, &out.join("static_t2b.png"))?;
    write_png(
        &RgbImage::from_tensor(&rig.simulate(&crop))?,
        &out.join("static_b2t.png"),
    )?;
    Ok(())
}

fn copy(rig: &Rig, src: &Path, out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    std::fs::create_dir_all(out)?;
    let mut entries: Vec<_> = std::fs::read_dir(src)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let (from, to) = (e.path(), out.join(e.file_name()));
        if e.file_type()?.is_dir() {
            copy(rig, &from, &to)?;
        } else if e.file_name().to_string_lossy().ends_with("_rs_b2t.png") {
            let img: Tensor = read(&from)?.to_tensor();
            write_png(&RgbImage::from_tensor(&rig.simulate(&img))?, &to)?;
        } else {
            std::fs::copy(&from, &to)?;
        }
    }
    Ok(())
}
