//! Training the guided corrector end to end on tiny synthetic data: supervised training improves
//! the frames of the pairs it sees, resumes exactly and writes a model `correct` serves as
//! `guided`; the self-supervised objective trains from RS pairs alone; bad data is refused.

use drsc::data::synth::{synth_from_images, SynthConfig};
use drsc::train::{GuidedTrainer, TrainConfig};
use std::path::{Path, PathBuf};
use std::process::Command;

/// A synthetic RS-GOPRO dataset (moving objects in every sequence).
fn dataset(dir: &Path, seqs: usize) -> PathBuf {
    // Photos from analytic textures (libtorch's global generator, which concurrent tests
    // reseed, is not used: the data are the same on every run).
    let photos = dir.join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    for i in 0..4u64 {
        let s = crate::common::scene::Scene {
            h: 200,
            w: 200,
            v: (0.0, 0.0),
            a: [[0.0, 0.0], [0.0, 0.0]],
            seed: 40 + i,
        };
        let img = drsc::imageio::RgbImage::from_tensor(&s.gs(0.0)).unwrap();
        drsc::imageio::write_png(&img, &photos.join(format!("p{i}.png"))).unwrap();
    }
    let out = dir.join("synth");
    let cfg = SynthConfig {
        sequences: seqs,
        pairs_per_seq: 2,
        height: 80,
        width: 96,
        max_motion: 8.0,
        seed: 3,
        flows: false,
        objects: 1.0,
        hard: false,
        displacements: false,
        sync_offset: 0.0,
    };
    synth_from_images(&photos, &out, &cfg, |_, _| {}).unwrap();
    out
}

fn config(data: &Path, extra: &str) -> TrainConfig {
    let text = format!(
        "corrector = \"guided\"\nsteps = 40\nseed = 4\nthreads = 1\nlog_every = 1\n\
         checkpoint_every = 2\nvalidate_every = 0\n[data]\npath = {data:?}\nbatch = 2\n\
         cache = true\n[optim]\nlr = 3e-3\neta_min = 1e-4\nperiod = 40\nclip = 1.0\n\
         weight_decay = 0.0\n{extra}"
    );
    TrainConfig::from_toml(&text, Path::new("")).unwrap()
}

fn losses(log: &Path) -> Vec<f64> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.get("total")?.as_f64()
        })
        .collect()
}

#[test]
fn supervised_training_improves_on_the_geometric_start_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), 3);
    // 40 steps must fit the training pairs better than the geometric corrector (the model's
    // starting point), scored below through the served path.
    let split = data.join("train");
    let a = tmp.path().join("a");
    let cfg = config(&split, "[guided]\nobjective = \"supervised\"\ntimes = 3\n");
    let mut t = GuidedTrainer::new(cfg.clone(), &a, false).unwrap();
    t.run(None, |_| {}).unwrap();
    drop(t);
    for f in [
        "last.safetensors",
        "state.json",
        "last.optim.safetensors",
        "config.toml",
    ] {
        assert!(a.join(f).exists(), "{f} missing");
    }

    // Served through `drsc correct`, before (geometric) and after training, on a training pair.
    let seq = std::fs::read_dir(&split)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.join("RS").is_dir())
        .unwrap();
    let rs = seq.join("RS");
    let run = |method: &str, model: Option<&Path>, out: &Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_drsc"));
        c.args([
            "correct",
            "--threads",
            "1",
            "--method",
            method,
            "--frames",
            "9",
        ])
        .arg("--t2b")
        .arg(rs.join("00000000_rs_t2b.png"))
        .arg("--b2t")
        .arg(rs.join("00000000_rs_b2t.png"))
        .arg("--out")
        .arg(out);
        if let Some(m) = model {
            c.arg("--model").arg(m);
        }
        c.output().unwrap()
    };
    let score = |dir: &Path| {
        let mut sum = 0.0;
        for k in 0..9 {
            let f = drsc::imageio::read(&dir.join(format!("frame_{k:03}.png")))
                .unwrap()
                .to_tensor();
            let g = drsc::imageio::read(&seq.join(format!("GS/00000000_gs_{k:03}.png")))
                .unwrap()
                .to_tensor();
            sum += crate::common::scene::psnr(&f, &g, 4) / 9.0;
        }
        sum
    };
    let geo_dir = tmp.path().join("geo");
    let o = run("geometric", None, &geo_dir);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let g_dir = tmp.path().join("guided");
    let o = run("auto", Some(&a.join("last.safetensors")), &g_dir);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(g_dir.join("frames.json")).unwrap()).unwrap();
    assert_eq!(fj["model"]["method"], "guided", "{fj}");
    let (pg, pq) = (score(&geo_dir), score(&g_dir));
    eprintln!("training pair: geometric {pg:.2} dB, guided after 40 steps {pq:.2} dB");
    assert!(
        pq > pg + 0.1,
        "geometric {pg:.2} dB vs trained guided {pq:.2} dB"
    );

    // A guided file is not SelfDRSC weights: a clear error, exit code 2 or 3, no panic.
    let o = run(
        "network",
        Some(&a.join("last.safetensors")),
        &tmp.path().join("x"),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--method guided"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        !err.contains("  "),
        "a broken line continuation in the message: {err}"
    );

    // 4 steps, then resume for 4 more: the same losses as 8 in one go.
    let mut short = cfg.clone();
    short.validate_every = 0;
    let one = tmp.path().join("one");
    GuidedTrainer::new(short.clone(), &one, false)
        .unwrap()
        .run(Some(8), |_| {})
        .unwrap();
    let two = tmp.path().join("two");
    GuidedTrainer::new(short.clone(), &two, false)
        .unwrap()
        .run(Some(4), |_| {})
        .unwrap();
    let mut t = GuidedTrainer::new(short, &two, true).unwrap();
    assert_eq!(t.step, 4);
    t.run(Some(4), |_| {}).unwrap();
    let (l1, l2) = (
        losses(&one.join("log.jsonl")),
        losses(&two.join("log.jsonl")),
    );
    assert_eq!(l1.len(), 8);
    assert_eq!(l2.len(), 8);
    for (x, y) in l1.iter().zip(&l2) {
        assert!(
            (x - y).abs() <= 1e-6 * x.abs().max(1e-9),
            "{l1:?} vs {l2:?}"
        );
    }
}

#[test]
fn self_supervised_training_needs_no_gt_and_supervised_refuses_pairs_without_it() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path(), 3);
    // A rig folder: `<seq>/{i}_t2b.png`, `{i}_b2t.png`, no GT.
    let rig = tmp.path().join("rig/cap0");
    std::fs::create_dir_all(&rig).unwrap();
    let mut n = 0;
    for e in std::fs::read_dir(data.join("train")).unwrap() {
        let rs = e.unwrap().path().join("RS");
        for i in 0..2 {
            for v in ["t2b", "b2t"] {
                std::fs::copy(
                    rs.join(format!("{i:08}_rs_{v}.png")),
                    rig.join(format!("{n}_{v}.png")),
                )
                .unwrap();
            }
            n += 1;
        }
    }
    let root = tmp.path().join("rig");
    let cfg = config(&root, "[guided]\nobjective = \"self-supervised\"\n");
    let out = tmp.path().join("ss");
    let mut t = GuidedTrainer::new(cfg, &out, false).unwrap();
    t.run(Some(12), |_| {}).unwrap();
    let l = losses(&out.join("log.jsonl"));
    assert_eq!(l.len(), 12);
    assert!(l.iter().all(|v| v.is_finite() && *v > 0.0), "{l:?}");
    let early: f64 = l[..4].iter().sum::<f64>() / 4.0;
    let late: f64 = l[8..].iter().sum::<f64>() / 4.0;
    eprintln!("self-supervised loss {early:.5} -> {late:.5}");
    assert!(late < early, "self-supervised loss did not fall: {l:?}");
    assert!(out.join("last.safetensors").exists());

    let cfg = config(&root, "[guided]\nobjective = \"supervised\"\n");
    let e = GuidedTrainer::new(cfg, &tmp.path().join("sup"), false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("GT") && e.contains("self-supervised"), "{e}");
}
