//! `drsc synth --objects` writes the camera-only / moving-objects groups, and `drsc eval` scores
//! the geometric corrector per group next to the naive baselines (JSON and markdown).

use drsc::data::synth::read_scene_info;
use std::process::Command;
use tch::{Kind, Tensor};

fn drsc(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn synth_groups_and_eval_reports_them() {
    let dir = tempfile::tempdir().unwrap();
    let (ph, data) = (dir.path().join("photos"), dir.path().join("synth"));
    crate::common::write_photos(&ph, 6, (150, 170), 12, 0.0, 3);
    let r = drsc(&[
        "synth",
        "--images",
        ph.to_str().unwrap(),
        "--out",
        data.to_str().unwrap(),
        "--sequences",
        "20",
        "--pairs-per-seq",
        "1",
        "--size",
        "64x72",
        "--max-motion",
        "5",
        "--objects",
        "0.5",
        "--no-flows",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    // Striped: half of the 16 training sequences and one of the two test ones have objects.
    let groups = |split: &str| -> Vec<(String, usize)> {
        let mut v: Vec<_> = std::fs::read_dir(data.join(split))
            .unwrap()
            .flatten()
            .filter(|e| e.path().is_dir())
            .map(|e| {
                let i = read_scene_info(&e.path()).expect("scene.json");
                (i.group, i.objects)
            })
            .collect();
        v.sort();
        v
    };
    let train = groups("train");
    assert_eq!(train.len(), 16);
    assert_eq!(train.iter().filter(|g| g.0 == "objects").count(), 8);
    assert!(train
        .iter()
        .all(|(g, n)| (g == "camera") == (*n == 0) && *n <= 3));
    let test = groups("test");
    assert_eq!(test.len(), 2);
    assert_eq!(
        (test[0].0.as_str(), test[1].0.as_str()),
        ("camera", "objects")
    );

    let json = dir.path().join("eval.json");
    let md = dir.path().join("eval.md");
    let r = drsc(&[
        "eval",
        "--data",
        data.to_str().unwrap(),
        "--methods",
        "geometric",
        "--border",
        "4",
        "--json",
        json.to_str().unwrap(),
        "--markdown",
        md.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(
        rep["methods"],
        serde_json::json!(["geometric", "t2b", "b2t", "mean"])
    );
    assert_eq!(rep["pairs"], 2);
    for g in ["camera", "objects"] {
        assert_eq!(rep["per_group"]["geometric"][g]["pairs"], 1, "{g}");
    }
    // On this gentle motion the geometric corrector beats every naive baseline.
    let psnr = |m: &str| rep["mean"][m]["psnr"].as_f64().unwrap();
    for m in ["t2b", "b2t", "mean"] {
        assert!(psnr("geometric") > psnr(m), "geometric vs {m}: {rep}");
    }
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(text.contains("| camera | 1 |") && text.contains("| objects | 1 |"));
    assert!(text.contains("| **mean** | 2 |"), "{text}");
    assert_eq!(String::from_utf8_lossy(&r.stdout), text);

    // --rig: a copy of the test split recorded through a mirroring rig scores as the original
    // once the rig is given, and far lower without it; a rig of another size is refused.
    let mirrored = dir.path().join("mirrored");
    copy_mirrored(&data.join("test"), &mirrored);
    let mut rig = drsc::rig::Rig::identity((72, 64)); // `--size` is H×W
    rig.orientation = drsc::rig::Orientation::FlipHorizontal;
    let rig_path = dir.path().join("rig.json");
    rig.save(&rig_path).unwrap();
    let score = |extra: &[&str]| -> Result<f64, String> {
        let out = dir.path().join("m.json");
        let mut args = vec![
            "eval",
            "--data",
            mirrored.to_str().unwrap(),
            "--methods",
            "geometric",
            "--border",
            "4",
            "--json",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let r = drsc(&args);
        if !r.status.success() {
            return Err(String::from_utf8_lossy(&r.stderr).to_string());
        }
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        Ok(v["mean"]["geometric"]["psnr"].as_f64().unwrap())
    };
    let through = score(&["--rig", rig_path.to_str().unwrap()]).unwrap();
    assert!(
        (through - psnr("geometric")).abs() < 0.01,
        "{through} vs {}",
        psnr("geometric")
    );
    let raw = score(&[]).unwrap();
    assert!(raw < psnr("geometric") - 3.0, "without the rig: {raw}");
    drsc::rig::Rig::identity((32, 32)).save(&rig_path).unwrap();
    let e = score(&["--rig", rig_path.to_str().unwrap()]).unwrap_err();
    assert!(e.contains("32x32") && e.contains("72x64"), "{e}");

    // --record writes the mean scores into the model file, where `--method auto` reads them for
    // the embedded model: untrained weights lose to the geometric corrector.
    let model = dir.path().join("untrained.safetensors");
    let m = drsc::infer::Model::deterministic(
        crate::common::server::tiny_config(),
        1.0,
        tch::Device::Cpu,
    );
    drsc::weights::save_var_store(
        &m.vs,
        &model,
        &drsc::weights::config_metadata(&m.net.config()),
        false,
    )
    .unwrap();
    let r = drsc(&[
        "eval",
        "--data",
        data.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--border",
        "4",
        "--record",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let rec = drsc::infer::RecordedEval::from_safetensors(&std::fs::read(&model).unwrap())
        .unwrap()
        .expect("recorded");
    assert_eq!(rec.pairs, 2);
    assert!((rec.psnr["geometric"] - psnr("geometric")).abs() < 1e-9);
    assert!(rec.psnr["model"] < rec.psnr["geometric"], "{rec:?}");
    assert!(!rec.prefers_network());
    // The file still loads, with its weights unchanged.
    let back = drsc::infer::Model::load(&model, None, tch::Device::Cpu).unwrap();
    let vars = back.vs.variables();
    for (n, t) in m.vs.variables() {
        assert!(t.equal(&vars[&n]), "{n}");
    }
    // --record needs a model file.
    let r = drsc(&["eval", "--data", data.to_str().unwrap(), "--record"]);
    assert_eq!(
        r.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );

    // Malformed --compare, and a name that collides with a method: one clear error line each.
    let clash = format!("geometric={}", model.display());
    for (compare, want) in [
        ("no-equals-sign", "NAME=WEIGHTS"),
        (clash.as_str(), "used twice"),
    ] {
        let all = [
            "eval",
            "--data",
            data.to_str().unwrap(),
            "--methods",
            "geometric",
            "--compare",
            compare,
        ];
        let r = drsc(&all);
        assert_eq!(r.status.code(), Some(2), "{all:?}");
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(
            err.contains("drsc: error:") && err.contains(want),
            "{all:?}: {err}"
        );
    }
    // A share of object sequences outside [0, 1] is refused.
    let r = drsc(&[
        "synth",
        "--images",
        ph.to_str().unwrap(),
        "--out",
        dir.path().join("bad").to_str().unwrap(),
        "--objects",
        "1.5",
    ]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("--objects 1.5"));

    // No GT: a clear error naming the folder.
    let r = drsc(&[
        "eval",
        "--data",
        ph.to_str().unwrap(),
        "--methods",
        "geometric",
    ]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("drsc: error:"));
}

/// `drsc synth` writes each RS view's exact velocity in the geometric corrector's convention
/// (per view, in its own pixels, output pixels per readout): on camera motion the corrector's
/// estimate lies close to it, and far from its negation or from zero. `--displacements` adds
/// the 9 per-time displacements per view, and refuses `--no-flows`.
#[test]
fn synth_writes_the_exact_motion_the_geometric_corrector_estimates() {
    use drsc::data::synth::read_flo;
    use drsc::geometric::GeometricCorrector;
    let dir = tempfile::tempdir().unwrap();
    let (ph, data) = (dir.path().join("photos"), dir.path().join("synth"));
    crate::common::write_photos(&ph, 4, (220, 220), 14, 0.0, 5);
    let args = |extra: &'static str| {
        let mut a = vec![
            "synth",
            "--images",
            ph.to_str().unwrap(),
            "--out",
            data.to_str().unwrap(),
            "--sequences",
            "3",
            "--pairs-per-seq",
            "1",
            "--size",
            "128x128",
            "--max-motion",
            "10",
            "--objects",
            "0",
        ];
        a.push(extra);
        a
    };
    let r = drsc(&args("--no-flows"));
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let r = drsc(&[args("--no-flows"), vec!["--displacements"]].concat());
    assert!(
        !r.status.success(),
        "--displacements with --no-flows must be refused"
    );
    let r = drsc(&args("--displacements"));
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let seq = data.join("test/seq_000");
    let fl = seq.join("FL");
    for view in ["t2b", "b2t"] {
        for k in 0..9 {
            let d = read_flo(&fl.join(format!("00000000_disp_{view}_{k}.flo"))).unwrap();
            assert_eq!(d.size(), [2, 128, 128]);
        }
    }
    let img = |v: &str| {
        let t = drsc::imageio::read(&seq.join(format!("RS/00000000_rs_{v}.png"))).unwrap();
        t.to_tensor().unsqueeze(0)
    };
    let est = GeometricCorrector::default().velocities(&img("t2b"), &img("b2t"));
    for (view, e) in [("t2b", &est.t2b), ("b2t", &est.b2t)] {
        let exact = read_flo(&fl.join(format!("00000000_vel_{view}.flo")))
            .unwrap()
            .unsqueeze(0);
        assert_eq!(
            exact.size(),
            e.size(),
            "{view}: the flow grid is the frame here"
        );
        // Interior only: the velocity fill extrapolates at the frame's edge.
        let inner = |t: &Tensor| t.narrow(2, 12, 104).narrow(3, 12, 104);
        let dist = |a: &Tensor| {
            let d = (inner(a) - inner(&exact))
                .square()
                .sum_dim_intlist(1, false, Kind::Float);
            f64::try_from(d.sqrt().median()).unwrap()
        };
        let (err, flipped, zero) = (dist(e), dist(&-e), dist(&e.zeros_like()));
        assert!(
            zero > 2.0,
            "{view}: the scene must move ({zero} px per readout)"
        );
        assert!(err < 0.2 * zero, "{view}: median error {err}, |v| {zero}");
        assert!(err * 5.0 < flipped, "{view}: {err} vs negated {flipped}");
    }
}

/// Copies an RS-GOPRO split with every b2t image mirrored (what a beam-splitter's reflection
/// records).
fn copy_mirrored(src: &std::path::Path, dst: &std::path::Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap().flatten() {
        let to = dst.join(e.file_name());
        if e.path().is_dir() {
            copy_mirrored(&e.path(), &to);
        } else if e.file_name().to_string_lossy().ends_with("_rs_b2t.png") {
            let img = image::open(e.path()).unwrap().to_rgb8();
            image::imageops::flip_horizontal(&img).save(&to).unwrap();
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}
