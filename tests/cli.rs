//! `drsc correct` and `drsc convert` through the real binary: outputs and every bad input.

use drsc::infer::Model;
use drsc::net::Preset;
use drsc::weights;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use tch::{Device, Kind, Tensor};

fn drsc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run drsc")
}

/// Asserts a clean failure: non-zero exit, one `drsc: error:` line naming `needle`, no panic.
fn assert_fails(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "expected failure, got success; stderr: {err}"
    );
    assert!(!err.contains("panicked"), "panicked: {err}");
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("drsc: error:"))
        .collect();
    assert_eq!(lines.len(), 1, "one error line expected, stderr: {err}");
    assert!(
        lines[0].to_lowercase().contains(&needle.to_lowercase()),
        "error line {:?} does not mention {needle:?}",
        lines[0]
    );
}

fn write_png(path: &Path, w: u32, h: u32, seed: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let v = |k: u32| ((x * (3 + k + seed) + y * (5 + 2 * k) + seed * 17) % 256) as u8;
        image::Rgb([v(0), v(1), v(2)])
    });
    img.save(path).unwrap();
}

/// A t2b/b2t pair of `w × h` test images, `a.png` and `b.png` in `d`.
fn write_pair(d: &Path, w: u32, h: u32) -> (PathBuf, PathBuf) {
    let (a, b) = (d.join("a.png"), d.join("b.png"));
    write_png(&a, w, h, 1);
    write_png(&b, w, h, 2);
    (a, b)
}

fn tiny_model(dir: &Path, preset: Preset) -> PathBuf {
    let m = Model::deterministic(preset.config(), 1.0, Device::Cpu);
    let path = dir.join(format!("{preset}.safetensors"));
    weights::save_var_store(
        &m.vs,
        &path,
        &weights::config_metadata(&preset.config()),
        false,
    )
    .unwrap();
    path
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn correct_writes_frames_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (a, b) = write_pair(d, 56, 40);
    let model = tiny_model(d, Preset::Lite);
    let out = d.join("out");
    let r = drsc(&[
        "correct",
        "--t2b",
        s(&a),
        "--b2t",
        s(&b),
        "--out",
        s(&out),
        "--model",
        s(&model),
        "--frames",
        "5",
        "--threads",
        "1",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    for k in 0..5 {
        let img = image::open(out.join(format!("frame_{k:03}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (56, 40));
    }
    assert!(!out.join("frame_005.png").exists());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("frames.json")).unwrap()).unwrap();
    let frames = json["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 5);
    assert_eq!(frames[2]["time"].as_f64().unwrap(), 0.5);
    assert!(frames[0].get("offset_us").is_none());
    assert_eq!(json["model"]["preset"], "lite");

    // fps + readout: 39 rows x 10 us = 390 us window; 10 kfps -> frames at 0,100,200,300 us.
    let out2 = d.join("out2");
    let r = drsc(&[
        "correct",
        "--t2b",
        s(&a),
        "--b2t",
        s(&b),
        "--out",
        s(&out2),
        "--model",
        s(&model),
        "--fps",
        "10000",
        "--readout-us",
        "10",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out2.join("frames.json")).unwrap()).unwrap();
    let frames = json["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 4);
    assert!((frames[3]["offset_us"].as_f64().unwrap() - 300.0).abs() < 1e-6);

    // Explicit times, and a gray 16-bit input.
    let g = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(56, 40, |x, y| {
        image::Luma([((x * 1000 + y * 77) % 65536) as u16])
    });
    let gray = d.join("g.png");
    g.save(&gray).unwrap();
    let out3 = d.join("out3");
    let r = drsc(&[
        "correct",
        "--t2b",
        s(&gray),
        "--b2t",
        s(&gray),
        "--out",
        s(&out3),
        "--model",
        s(&model),
        "--times",
        "0.1,0.9",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(out3.join("frame_001.png").exists());

    // The training-free corrector needs no model.
    let out4 = d.join("out4");
    let r = drsc(&[
        "correct",
        "--t2b",
        s(&a),
        "--b2t",
        s(&b),
        "--out",
        s(&out4),
        "--method",
        "geometric",
        "--frames",
        "3",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(out4.join("frame_002.png").exists());
    let mode = |out: &Path| {
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("frames.json")).unwrap())
                .unwrap();
        (
            json["model"]["method"].clone(),
            json["model"]["mode"].clone(),
        )
    };
    assert_eq!(mode(&out4), ("geometric".into(), "full".into()));
    // … and its fast mode says so in what it writes.
    let out5 = d.join("out5");
    let r = drsc(&[
        "correct",
        "--t2b",
        s(&a),
        "--b2t",
        s(&b),
        "--out",
        s(&out5),
        "--method",
        "geometric",
        "--geometric",
        "fast",
        "--frames",
        "3",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(out5.join("frame_002.png").exists());
    assert_eq!(mode(&out5), ("geometric".into(), "fast".into()));
    // A learned model reports no geometric mode.
    assert!(mode(&out).1.is_null());
}

#[test]
fn correct_rejects_bad_input_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (a, b) = write_pair(d, 40, 32);
    let (small, other) = (d.join("s.png"), d.join("o.png"));
    write_png(&small, 4, 4, 3);
    write_png(&other, 48, 32, 4);
    let text = d.join("t.png");
    std::fs::write(&text, "hello").unwrap();
    let lite = tiny_model(d, Preset::Lite);
    let out = d.join("out");
    let base = |t2b: &Path, b2t: &Path| {
        vec![
            "correct".to_string(),
            "--t2b".into(),
            s(t2b).into(),
            "--b2t".into(),
            s(b2t).into(),
            "--out".into(),
            s(&out).into(),
            "--model".into(),
            s(&lite).into(),
        ]
    };
    let run = |args: Vec<String>| drsc(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_fails(&run(base(&d.join("missing.png"), &b)), "missing.png");
    assert_fails(&run(base(&a, &other)), "same size");
    assert_fails(&run(base(&small, &small)), "at least");
    assert_fails(&run(base(&text, &b)), "unsupported image format");
    let mut bad_times = base(&a, &b);
    bad_times.extend(["--times".into(), "0.5,1.5".into()]);
    assert_fails(&run(bad_times), "outside [0, 1]");
    let mut one = base(&a, &b);
    one.extend(["--frames".into(), "1".into()]);
    assert_fails(&run(one), "at least 2 frames");
    let mut slow = base(&a, &b);
    slow.extend([
        "--fps".into(),
        "10".into(),
        "--readout-us".into(),
        "10".into(),
    ]);
    assert_fails(&run(slow), "fewer than 2 frames");
    let mut wrong = base(&a, &b);
    wrong.extend(["--preset".into(), "official".into()]);
    assert_fails(&run(wrong), "--preset");
    // A file with no metadata that does not fit the preset: names the mis-shaped tensors.
    let raw = d.join("raw.safetensors");
    let m = Model::deterministic(Preset::Lite.config(), 1.0, Device::Cpu);
    weights::save_var_store(&m.vs, &raw, &Default::default(), false).unwrap();
    let mut args = base(&a, &b);
    args[8] = s(&raw).into();
    args.extend(["--preset".into(), "official".into()]);
    assert_fails(&run(args), "mis-shaped");
    let garbage = d.join("g.safetensors");
    std::fs::write(&garbage, b"\x08\x00\x00\x00\x00\x00\x00\x00{}").unwrap();
    let mut args = base(&a, &b);
    args[8] = s(&garbage).into();
    assert_fails(&run(args), "g.safetensors");
}

#[test]
fn convert_reads_original_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Dump deterministic lite weights raw, then let the Python writer wrap them as an original
    // checkpoint would be: {'params': state_dict} with DataParallel 'module.' keys.
    let m = Model::deterministic(Preset::Lite.config(), 1.0, Device::Cpu);
    let mut manifest = Vec::new();
    let mut raw: Vec<f32> = Vec::new();
    let mut vars: Vec<(String, Tensor)> = m.vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in &vars {
        manifest.push(serde_json::json!({"name": name, "shape": t.size(), "offset": raw.len()}));
        raw.extend(Vec::<f32>::try_from(t.flatten(0, -1)).unwrap());
    }
    std::fs::write(d.join("m.json"), serde_json::to_string(&manifest).unwrap()).unwrap();
    let bytes: Vec<u8> = raw.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(d.join("raw.bin"), bytes).unwrap();
    let pth = d.join("ckpt.pth");
    let tool = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/make_test_pth.py");
    let st = Command::new("python3")
        .arg(&tool)
        .args([
            "from-raw",
            s(&d.join("m.json")),
            s(&d.join("raw.bin")),
            s(&pth),
        ])
        .args(["--wrap", "params", "--prefix", "module."])
        .status()
        .expect("python3");
    assert!(st.success());

    let out = d.join("ckpt.safetensors");
    let r = drsc(&["convert", s(&pth), s(&out), "--preset", "lite"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    // Self-describing: loads without --preset, values identical.
    let loaded = Model::load(&out, None, Device::Cpu).unwrap();
    assert_eq!(loaded.info.preset, "lite");
    let lv = loaded.vs.variables();
    for (name, t) in &vars {
        assert!(lv[name].to_kind(Kind::Float).equal(t), "{name}");
    }
    // Half storage halves the file and restores f32 on load.
    let half = d.join("half.safetensors");
    let r = drsc(&["convert", s(&pth), s(&half), "--preset", "lite", "--half"]);
    assert!(r.status.success());
    let size = |p: &Path| std::fs::metadata(p).unwrap().len() as f64;
    assert!(size(&half) < 0.55 * size(&out));
    let hm = Model::load(&half, None, Device::Cpu).unwrap();
    assert_eq!(
        hm.vs.variables()["ife_net.conv1.0.weight"].kind(),
        Kind::Float
    );

    // The wrong preset names the problem; nothing is written.
    let bad = d.join("bad.safetensors");
    assert_fails(
        &drsc(&["convert", s(&pth), s(&bad), "--preset", "official"]),
        "mis-shaped",
    );
    assert!(!bad.exists());
    assert_fails(
        &drsc(&["convert", s(&d.join("nope.pth")), s(&bad)]),
        "nope.pth",
    );
}

/// `drsc bench --t2b/--b2t` times the geometric path on the given pair (its size and file in the
/// JSON), in process and through the engine, and a missing file is a clean error naming it.
#[test]
fn bench_times_the_geometric_path_on_a_given_pair() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (a, b) = write_pair(d, 72, 48);
    let json = d.join("bench.json");
    let bench = |t2b: &Path, extra: &[&str]| {
        let mut args = vec![
            "bench",
            "--paths",
            "geometric",
            "--t2b",
            s(t2b),
            "--b2t",
            s(&b),
        ];
        args.extend_from_slice(extra);
        drsc(&args)
    };
    let r = bench(&a, &["--runs", "1", "--json", s(&json)]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rows = v["geometric"].as_array().expect("geometric rows");
    assert_eq!(rows.len(), 1, "{v}");
    assert_eq!(
        (rows[0]["width"].as_i64(), rows[0]["height"].as_i64()),
        (Some(72), Some(48))
    );
    assert_eq!(rows[0]["pair"].as_str(), Some(s(&a)));
    assert_eq!(rows[0]["mode"].as_str(), Some("full"));
    for key in ["ms_per_pair_9", "engine_ms_9", "engine_ms_1"] {
        assert!(rows[0][key].as_f64().is_some_and(|t| t > 0.0), "{key}: {v}");
    }
    let r = bench(
        &a,
        &["--runs", "1", "--geometric", "fast", "--json", s(&json)],
    );
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["geometric"][0]["mode"].as_str(), Some("fast"), "{v}");
    let missing = d.join("nope.png");
    let r = bench(&missing, &[]);
    assert_fails(&r, "nope.png");
}

/// 16-bit inputs give 16-bit frames by default, with the precision 8 bits would round away
/// (a still scene: every frame is the input); `--depth 8` writes 8-bit ones.
#[test]
fn correct_keeps_sixteen_bit_inputs_sixteen_bit() {
    let d = tempfile::tempdir().unwrap();
    let (w, h) = (48u32, 40u32);
    let src = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(w, h, |x, y| {
        let v = |k: u32| (1000 + x * 811 + y * 997 + k * 3001 + (x * y * 37) % 251) as u16;
        image::Rgb([v(0), v(1), v(2)])
    });
    let (a, b) = (d.path().join("a.png"), d.path().join("b.png"));
    src.save(&a).unwrap();
    src.save(&b).unwrap();
    let run = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "correct",
            "--t2b",
            s(&a),
            "--b2t",
            s(&b),
            "--out",
            s(out),
            "--method",
            "geometric",
            "--frames",
            "3",
        ];
        args.extend_from_slice(extra);
        let r = drsc(&args);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("frames.json")).unwrap())
                .unwrap();
        (
            image::open(out.join("frame_001.png")).unwrap(),
            json["bits"].clone(),
        )
    };
    let (img, bits) = run(&d.path().join("deep"), &[]);
    assert_eq!(bits, 16);
    assert_eq!(img.color(), image::ColorType::Rgb16);
    let got = img.to_rgb16().into_raw();
    let want = src.into_raw();
    let err: f64 = got
        .iter()
        .zip(&want)
        .map(|(&g, &w)| (f64::from(g) - f64::from(w)).abs())
        .sum::<f64>()
        / want.len() as f64;
    // 8 bits would be off by 64 levels of 65535 on average here.
    assert!(err < 4.0, "mean error {err} of 65535");
    let (img, bits) = run(&d.path().join("shallow"), &["--depth", "8"]);
    assert_eq!(bits, 8);
    assert_eq!(img.color(), image::ColorType::Rgb8);
}

/// `--sync-offset` (a rig whose b2t camera starts reading late) reaches the geometric
/// corrector and `frames.json`, equals a rig file's `sync_offset`, and is refused where it
/// cannot be honoured: out of range, or for the SelfDRSC network, which assumes cameras that
/// start together.
#[test]
fn correct_takes_the_rigs_trigger_offset() {
    let d = tempfile::tempdir().unwrap();
    let (a, b) = write_pair(d.path(), 64, 48);
    let run = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "correct",
            "--t2b",
            s(&a),
            "--b2t",
            s(&b),
            "--out",
            s(out),
            "--frames",
            "3",
        ];
        args.extend_from_slice(extra);
        drsc(&args)
    };
    let read = |out: &Path| {
        let r = |f: &str| std::fs::read(out.join(f)).unwrap();
        let json: serde_json::Value = serde_json::from_slice(&r("frames.json")).unwrap();
        (
            json["sync_offset"].clone(),
            r("frame_000.png"),
            r("frame_002.png"),
        )
    };
    let geo = ["--method", "geometric"];
    let (plain, late, rigged) = (d.path().join("p"), d.path().join("l"), d.path().join("r"));
    assert!(run(&plain, &geo).status.success());
    let r = run(&late, &[&geo[..], &["--sync-offset", "-0.2"]].concat());
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let (p, l) = (read(&plain), read(&late));
    assert_eq!(p.0, serde_json::Value::Null, "no offset, no field");
    assert_eq!(l.0, serde_json::json!(-0.2));
    assert!(p.1 != l.1 && p.2 != l.2, "the offset changes the frames");
    // The same offset from a rig file (which also resamples b2t: compared with the flag on
    // a rig file without one).
    let mut rig = drsc::rig::Rig::identity((64, 48));
    let (rig0, rig_path) = (d.path().join("rig0.json"), d.path().join("rig.json"));
    std::fs::write(&rig0, serde_json::to_string(&rig).unwrap()).unwrap();
    rig.sync_offset = -0.2;
    std::fs::write(&rig_path, serde_json::to_string(&rig).unwrap()).unwrap();
    let flagged = d.path().join("f");
    let r = run(&rigged, &[&geo[..], &["--rig", s(&rig_path)]].concat());
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let args = [&geo[..], &["--rig", s(&rig0), "--sync-offset", "-0.2"]].concat();
    assert!(run(&flagged, &args).status.success());
    let (rf, ff) = (read(&rigged), read(&flagged));
    assert_eq!(rf.0, serde_json::json!(-0.2));
    assert!(
        rf == ff,
        "the rig file's offset and the flag give the same frames"
    );
    // Refused.
    let bad = d.path().join("bad");
    assert_fails(
        &run(&bad, &[&geo[..], &["--sync-offset", "0.8"]].concat()),
        "sync offset",
    );
    assert_fails(
        &run(&bad, &[&geo[..], &["--sync-offset", "NaN"]].concat()),
        "sync offset",
    );
    let lite = tiny_model(d.path(), Preset::Lite);
    let net = [
        "--method",
        "network",
        "--model",
        s(&lite),
        "--sync-offset",
        "0.1",
    ];
    assert_fails(&run(&bad, &net), "geometric");
    rig.sync_offset = 0.9;
    std::fs::write(&rig_path, serde_json::to_string(&rig).unwrap()).unwrap();
    assert_fails(
        &run(&bad, &[&geo[..], &["--rig", s(&rig_path)]].concat()),
        "sync offset",
    );
    // `auto` is a usage error that says where the offset can be estimated.
    let auto = run(&bad, &[&geo[..], &["--sync-offset", "auto"]].concat());
    assert_eq!(auto.status.code(), Some(2));
    let err = String::from_utf8_lossy(&auto.stderr);
    assert!(
        err.contains("one pair cannot tell") && err.contains("--sync-offset auto"),
        "{err}"
    );
}
