//! Dataset readers at arbitrary sizes, and the shipped training configs.

use drsc::data::readers::{load, open, open_split};
use drsc::imageio::{write_png, RgbImage};
use drsc::train::{Stage, TrainConfig};
use std::path::Path;
use tch::{Device, Kind, Tensor};

fn png(path: &Path, h: usize, w: usize, v: f64) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let t = Tensor::full([3, h as i64, w as i64], v, (Kind::Float, Device::Cpu));
    write_png(&RgbImage::from_tensor(&t).unwrap(), path).unwrap();
}

#[test]
fn real_rig_and_gopro_layouts_any_size() {
    let tmp = tempfile::tempdir().unwrap();
    let real = tmp.path().join("rig");
    for i in [0, 1, 10, 2] {
        png(&real.join(format!("s2/{i}_t2b.png")), 37, 53, 0.2);
        png(&real.join(format!("s2/{i}_b2t.png")), 37, 53, 0.6);
    }
    let d = open(&real).unwrap();
    assert_eq!(d.len(), 4);
    assert!(!d.has_gt());
    let idx: Vec<usize> = d.samples.iter().map(|s| s.index).collect();
    assert_eq!(idx, vec![0, 1, 2, 10], "numeric order, no zero padding");
    let l = load(&d.samples[0], true).unwrap();
    assert_eq!(l.x.size(), vec![2, 3, 37, 53]);
    assert!(l.gs.is_none());

    // What rig software writes: 16-bit TIFF, BMP (the two views of a pair alike).
    let cam = tmp.path().join("cam");
    std::fs::create_dir_all(&cam).unwrap();
    let flat16 = |v: u16| {
        image::DynamicImage::ImageRgb16(image::ImageBuffer::from_pixel(29, 17, image::Rgb([v; 3])))
    };
    for (name, v) in [("0_t2b.tif", 13107u16), ("0_b2t.tif", 39321)] {
        flat16(v).save(cam.join(name)).unwrap();
    }
    for (name, v) in [("1_t2b.bmp", 51u16 * 257), ("1_b2t.bmp", 153 * 257)] {
        image::DynamicImage::ImageRgb8(flat16(v).to_rgb8())
            .save(cam.join(name))
            .unwrap();
    }
    let d = open(&cam).unwrap();
    assert_eq!(d.len(), 2);
    for s in &d.samples {
        let l = load(s, true).unwrap();
        assert_eq!(l.x.size(), vec![2, 3, 17, 29]);
        let m = f64::try_from(l.x.mean(Kind::Double)).unwrap();
        assert!((m - 0.4).abs() < 1e-6, "{}: mean {m}", s.t2b.display());
    }

    let root = tmp.path().join("gopro");
    for (split, seq) in [("train", "a"), ("train", "b"), ("valid", "c")] {
        for i in 0..2 {
            let dir = root.join(split).join(seq);
            png(&dir.join(format!("RS/{i:08}_rs_t2b.png")), 45, 61, 0.1);
            png(&dir.join(format!("RS/{i:08}_rs_b2t.png")), 45, 61, 0.3);
            for k in 0..9 {
                png(
                    &dir.join(format!("GS/{i:08}_gs_{k:03}.png")),
                    45,
                    61,
                    0.05 * k as f64,
                );
            }
        }
    }
    // A folder ending in "avi" is skipped, as in the original.
    png(
        &root.join("train/clip_avi/RS/00000000_rs_t2b.png"),
        45,
        61,
        0.1,
    );
    let tr = open_split(&root, "train").unwrap().unwrap();
    assert_eq!(tr.len(), 4);
    assert!(tr.has_gt());
    assert_eq!(tr.first_sequence().len(), 2);
    let l = load(&tr.samples[3], true).unwrap();
    let gs = l.gs.unwrap();
    assert_eq!(gs.size(), vec![9, 3, 45, 61]);
    let v8 = f64::try_from(gs.get(8).mean(Kind::Double)).unwrap();
    assert!((v8 - 0.4).abs() < 1.0 / 255.0, "GT frame order");
    assert!(open_split(&root, "test").is_none());
    assert!(open(&tmp.path().join("missing")).is_err());
}

#[test]
fn shipped_configs_parse_with_the_original_values() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    for name in [
        "official-stage1",
        "official-stage2",
        "lite-stage1",
        "lite-stage2",
        "smoke",
    ] {
        let c = TrainConfig::read(&dir.join(format!("{name}.toml"))).unwrap();
        assert_eq!(c.optim.clip, 20.0, "{name}");
        assert_eq!(c.optim.adamw.weight_decay, 0.01, "{name}");
        if name.ends_with("stage2") {
            assert_eq!(c.stage, Stage::Two);
            assert_eq!((c.optim.lr, c.optim.eta_min), (5e-5, 1e-6));
            assert_eq!(
                (c.data.patch, c.distill.crop, c.distill.momentum),
                (320, 32, 1.0)
            );
            assert_eq!(c.student_patch(), 256);
        } else if name.ends_with("stage1") {
            assert_eq!(
                (c.optim.lr, c.optim.eta_min, c.data.patch),
                (1e-4, 1e-7, 256)
            );
        }
    }
    // Every shipped config parses and validates (a typo in a key is an error).
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        if path.extension().is_some_and(|x| x == "toml") {
            if let Err(e) = TrainConfig::read(&path) {
                panic!("{}: {e}", path.display());
            }
        }
    }
    let f = TrainConfig::read(&dir.join("lite-flow-warmup.toml")).unwrap();
    assert!(f.warmup.flows_only() && f.warmup.levels[0] == 0.0);
    let o = TrainConfig::read(&dir.join("official-stage1.toml")).unwrap();
    assert_eq!(
        (o.data.batch, o.steps, o.optim.period),
        (48, 205_000, 300_000)
    );
}
