//! The shipped default model (`models/default.safetensors`, embedded at build time): it is the
//! trained `lite` network, small enough to ship, with its held-out evaluation recorded; `drsc
//! correct` and `drsc serve` use it (`--method network`) or the better-scoring geometric
//! corrector (`--method auto`) when no `--model` is given.

use crate::common::scene::{psnr, Scene};
use clap::Parser;
use drsc::infer::model::EMBEDDED_DEFAULT;
use drsc::infer::{Correct, Geometric, Model, NetworkCorrector, RecordedEval, RsPair, Schedule};
use std::process::Command;
use tch::Device;

fn embedded() -> Model {
    assert!(
        EMBEDDED_DEFAULT.is_some(),
        "models/default.safetensors was not embedded in this build"
    );
    Model::embedded_default(None, Device::Cpu).unwrap()
}

#[test]
fn the_default_model_is_the_trained_lite_network_within_budget() {
    let bytes = EMBEDDED_DEFAULT.expect("embedded model");
    assert!(bytes.len() <= 20 << 20, "{} bytes", bytes.len());
    let m = embedded();
    assert_eq!(m.info.preset, "lite");
    assert_eq!(m.info.source, "embedded:models/default.safetensors");
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.safetensors");
    let w = drsc::weights::WeightsFile::read(&path).unwrap();
    // Training provenance and the held-out evaluation travel with the weights.
    assert_eq!(w.metadata.get("drsc.stage").map(String::as_str), Some("2"));
    assert!(w.metadata.contains_key("drsc.step"));
    let rec = RecordedEval::embedded().expect("models/default.safetensors has drsc.eval");
    assert_eq!(rec.pairs, 120);
    for m in ["model", "geometric", "t2b", "b2t", "mean"] {
        assert!(
            rec.psnr[m].is_finite() && rec.psnr[m] > 20.0,
            "{m}: {rec:?}"
        );
    }
}

#[test]
fn the_default_model_gives_sane_frames_and_auto_picks_the_better_corrector() {
    // Analytic texture and affine motion: nothing like the training photos.
    let scene = Scene {
        h: 96,
        w: 112,
        v: (6.0, 2.0),
        a: [[0.02, -0.03], [0.03, 0.01]],
        seed: 4,
    };
    let pair = RsPair {
        t2b: scene.t2b(),
        b2t: scene.b2t(),
        sync_offset: 0.0,
    };
    let times = [0.0, 0.25, 0.5, 0.75, 1.0];
    let sched = Schedule::from_times(&times).unwrap();
    let out = NetworkCorrector::new(embedded())
        .correct(&pair, &sched)
        .unwrap();
    let geo = Geometric::default().correct(&pair, &sched).unwrap();
    let (mut ours, mut geometric, mut naive) = (0.0, 0.0, 0.0);
    let n = times.len() as f64;
    for (i, &t) in times.iter().enumerate() {
        let gt = scene.gs(t);
        let mean = (&pair.t2b + &pair.b2t) * 0.5;
        ours += psnr(&out.get(i as i64), &gt, 8) / n;
        geometric += psnr(&geo.get(i as i64), &gt, 8) / n;
        naive += [
            psnr(&pair.t2b, &gt, 8),
            psnr(&pair.b2t, &gt, 8),
            psnr(&mean, &gt, 8),
        ]
        .into_iter()
        .fold(f64::MIN, f64::max)
            / n;
    }
    eprintln!("default model {ours:.2} dB, geometric {geometric:.2} dB, best naive {naive:.2} dB");
    // Real frames, not noise: at least the level of the best naive baseline (models/README.md
    // explains why this CPU-trained model does not yet get beyond it).
    assert!(ours > naive - 1.0, "{ours:.2} dB vs naive {naive:.2} dB");
    // `--method auto` follows the recorded held-out evaluation; it agrees with this scene.
    let rec = RecordedEval::embedded().expect("recorded evaluation");
    assert_eq!(rec.prefers_network(), ours >= geometric, "{rec:?}");
}

/// The method `auto` picks without `--model`: the embedded network when its record prefers it.
fn auto_method() -> &'static str {
    if RecordedEval::embedded().is_none_or(|e| e.prefers_network()) {
        "network"
    } else {
        "geometric"
    }
}

#[test]
fn correct_without_model_uses_the_default() {
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene {
        h: 64,
        w: 80,
        v: (3.0, 1.0),
        a: [[0.0, 0.0], [0.0, 0.0]],
        seed: 9,
    };
    let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
    for (t, p) in [(scene.t2b(), &a), (scene.b2t(), &b)] {
        let img = drsc::imageio::RgbImage::from_tensor(&t).unwrap();
        drsc::imageio::write_png(&img, p).unwrap();
    }
    // No --method: the default is auto.
    for (method, want) in [
        ("network", "network"),
        ("auto", auto_method()),
        ("", auto_method()),
    ] {
        let out = dir.path().join(format!("out-{method}"));
        let flag: &[&str] = if method.is_empty() {
            &[]
        } else {
            &["--method", method]
        };
        let r = Command::new(env!("CARGO_BIN_EXE_drsc"))
            .args(["correct", "--frames", "3"])
            .args(flag)
            .arg("--t2b")
            .arg(&a)
            .arg("--b2t")
            .arg(&b)
            .arg("--out")
            .arg(&out)
            .env_remove("DRSC_MODEL")
            .env_remove("DRSC_METHOD")
            .output()
            .unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("frames.json")).unwrap())
                .unwrap();
        assert_eq!(json["model"]["method"], want, "{method}: {json}");
        if want == "network" {
            assert_eq!(
                json["model"]["source"],
                "embedded:models/default.safetensors"
            );
        }
        assert_eq!(json["frames"].as_array().unwrap().len(), 3);
    }
}

#[test]
fn serve_without_model_builds_workers_from_the_default() {
    for (method, want) in [("network", "network"), ("auto", auto_method())] {
        let cli = drsc::cli::Cli::try_parse_from(["drsc", "serve", "--method", method]).unwrap();
        let drsc::cli::Command::Serve(args) = cli.command else {
            panic!("not serve");
        };
        let info = args.factory()(0).unwrap().info();
        assert_eq!(info.method, want, "{method}");
        if want == "network" {
            assert_eq!(info.source, "embedded:models/default.safetensors");
        }
    }
}
