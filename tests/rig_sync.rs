//! The cameras' trigger offset (`sync_offset`) from pairs of a moving scene: the estimator on
//! `drsc synth` rigs whose b2t camera starts late or early, with and without a residual shift
//! of the rig, and `drsc calibrate --moving`.

use drsc::data::synth::{synth_from_images, SynthConfig};
use drsc::rig::estimate_sync_offset;
use std::path::Path;
use tch::Tensor;

/// Renders a `drsc synth` split (128 px, one pair per sequence, half the sequences with moving
/// objects) of a rig whose b2t camera starts `sync_offset` readouts late into `out`.
fn synth_rig(out: &Path, sync_offset: f64) {
    synth_rig_of(out, sync_offset, 10);
}

/// [`synth_rig`] with `sequences` sequences (split into train/valid/test under `out/synth`).
pub(crate) fn synth_rig_of(out: &Path, sync_offset: f64, sequences: usize) {
    let photos = out.join("photos");
    crate::common::scene::write_scene_photos(&photos, 3, 70);
    let cfg = SynthConfig {
        sequences,
        pairs_per_seq: 1,
        height: 128,
        width: 128,
        max_motion: 20.0,
        seed: 9,
        flows: false,
        objects: 0.5,
        hard: false,
        displacements: false,
        sync_offset,
    };
    synth_from_images(&photos, &out.join("synth"), &cfg, |_, _| {}).unwrap();
}

/// The training split's pairs `(t2b, b2t)`, `[3, H, W]` RGB.
fn pairs(out: &Path) -> Vec<(Tensor, Tensor)> {
    let data = drsc::data::readers::open(&out.join("synth/train")).unwrap();
    data.samples
        .iter()
        .map(|s| {
            let x = drsc::pair::bgr_to_rgb(&drsc::data::readers::load(s, false).unwrap().x, 1);
            (x.get(0), x.get(1))
        })
        .collect()
}

#[test]
fn the_trigger_offset_is_estimated_from_moving_pairs() {
    for truth in [0.07, 0.0, -0.12] {
        let d = tempfile::tempdir().unwrap();
        synth_rig(d.path(), truth);
        let p = pairs(d.path());
        assert!(p.len() >= 6, "{} pairs", p.len());
        for fix_shift in [true, false] {
            let e = estimate_sync_offset(&p, fix_shift).unwrap();
            eprintln!("truth {truth}, shift fixed {fix_shift}: {e:?}");
            assert!(
                (e.offset - truth).abs() < 0.015,
                "truth {truth}: estimated {:.3} (shift fixed: {fix_shift})",
                e.offset
            );
            assert!(e.shift.0.hypot(e.shift.1) < 0.15, "{:?}", e.shift);
            if truth != 0.0 {
                assert!(e.cost < 0.7 * e.cost_at_zero, "{e:?}");
            }
        }
        // A rig also shifted by 2 px (b2t(x) shows what t2b shows at x − 2): with the shift
        // free, both are recovered, the pairs' different motions telling them apart.
        if truth != 0.0 {
            let shifted: Vec<(Tensor, Tensor)> = p
                .iter()
                .map(|(a, b)| (a.shallow_clone(), b.roll([2], [2])))
                .collect();
            let e = estimate_sync_offset(&shifted, false).unwrap();
            eprintln!("truth {truth}, shifted rig: {e:?}");
            assert!((e.offset - truth).abs() < 0.02, "shifted: {:.3}", e.offset);
            assert!(
                (e.shift.0 - 2.0).abs() < 0.25 && e.shift.1.abs() < 0.25,
                "{:?}",
                e.shift
            );
        }
    }
}

#[test]
fn calibrate_moving_writes_the_offset_and_names_bad_input() {
    let d = tempfile::tempdir().unwrap();
    synth_rig(d.path(), -0.06);
    let out = d.path().join("rig.json");
    let run = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_drsc"))
            .args(args)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    };
    let train = d.path().join("synth/train");
    let r = run(&[
        "calibrate",
        "--moving",
        train.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let rig = drsc::rig::Rig::load(&out).unwrap();
    assert!(
        (rig.sync_offset + 0.06).abs() < 0.015,
        "{}",
        rig.sync_offset
    );
    assert!(String::from_utf8_lossy(&r.stdout).contains("trigger offset"));
    // Added to an existing calibration: its mapping is kept.
    let mut base = drsc::rig::Rig::identity((128, 128));
    base.gain = [1.1, 1.0, 0.9];
    let base_path = d.path().join("base.json");
    base.save(&base_path).unwrap();
    let r = run(&[
        "calibrate",
        "--rig",
        base_path.to_str().unwrap(),
        "--moving",
        train.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let rig = drsc::rig::Rig::load(&out).unwrap();
    assert_eq!(rig.gain, base.gain);
    assert!(
        (rig.sync_offset + 0.06).abs() < 0.015,
        "{}",
        rig.sync_offset
    );
    // Nothing to calibrate from, an empty folder, a rig of another size.
    let err = |r: &std::process::Output| String::from_utf8_lossy(&r.stderr).to_string();
    let r = run(&["calibrate", "--out", out.to_str().unwrap()]);
    assert!(!r.status.success());
    let empty = d.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let r = run(&["calibrate", "--moving", empty.to_str().unwrap()]);
    assert!(
        !r.status.success() && !err(&r).contains("panicked"),
        "{}",
        err(&r)
    );
    base.size = [64, 64];
    base.save(&base_path).unwrap();
    let r = run(&[
        "calibrate",
        "--rig",
        base_path.to_str().unwrap(),
        "--moving",
        train.to_str().unwrap(),
    ]);
    assert!(
        !r.status.success() && err(&r).contains("64x64"),
        "{}",
        err(&r)
    );
}

/// `eval` and `synth` name an offset outside ±0.5 readouts before doing any work.
#[test]
fn eval_and_synth_refuse_an_offset_out_of_range() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().to_str().unwrap();
    for args in [
        vec![
            "eval",
            "--data",
            dir,
            "--methods",
            "geometric",
            "--sync-offset",
            "0.9",
        ],
        vec![
            "synth",
            "--images",
            dir,
            "--out",
            dir,
            "--sync-offset",
            "-0.7",
        ],
    ] {
        let r = std::process::Command::new(env!("CARGO_BIN_EXE_drsc"))
            .args(&args)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success(), "{args:?} succeeded");
        assert!(
            err.contains("sync offset") && !err.contains("panicked"),
            "{args:?}: {err}"
        );
    }
}
