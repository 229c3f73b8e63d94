//! Rig calibration on synthetic misaligned pairs: a known orientation, homography and
//! per-channel gain/offset applied to a synthetic b2t camera, recovered by `drsc calibrate`'s
//! estimator, then used for correction.

use crate::common::scene::{psnr, Scene};
use drsc::infer::{Correct, Geometric, RsPair, Schedule};
use drsc::rig::{
    corner_error, estimate, estimate_with, Distortion, EstimateOptions, Orientation, Rig,
};
use tch::Tensor;

/// The b2t camera of a real rig: mirrored by the splitter, rotated 0.8°, scaled 1.5 %, shifted
/// (2.5, −1.8) px, and darker in red and green (the gain brightens them back).
fn true_rig(w: usize, h: usize) -> Rig {
    let (cx, cy) = ((w - 1) as f64 / 2.0, (h - 1) as f64 / 2.0);
    let (a, s) = (0.8f64.to_radians(), 1.015);
    let (c, sn) = (s * a.cos(), s * a.sin());
    let mut rig = Rig::identity((w, h));
    rig.orientation = Orientation::FlipHorizontal;
    rig.homography = [
        [c, -sn, cx - c * cx + sn * cy + 2.5],
        [sn, c, cy - sn * cx - c * cy - 1.8],
        [0.0, 0.0, 1.0],
    ];
    rig.gain = [1.25, 1.15, 0.95];
    rig.offset = [-0.03, 0.02, 0.01];
    rig
}

fn scene(v: (f64, f64), a: [[f64; 2]; 2], seed: u64) -> Scene {
    Scene {
        h: 96,
        w: 128,
        v,
        a,
        seed,
    }
}

const STILL: [[f64; 2]; 2] = [[0.0, 0.0], [0.0, 0.0]];

fn geometric_psnr(t2b: &Tensor, b2t: &Tensor, gt: &Tensor) -> f64 {
    let pair = RsPair {
        t2b: t2b.shallow_clone(),
        b2t: b2t.shallow_clone(),
        sync_offset: 0.0,
    };
    let out = Geometric::default()
        .correct(&pair, &Schedule::from_times(&[0.5]).unwrap())
        .unwrap();
    psnr(&out.get(0), gt, 12)
}

#[test]
fn calibration_recovers_a_known_misalignment_and_restores_correction() {
    let truth = true_rig(128, 96);
    // Calibrate on a static scene: both cameras see the same image, b2t through the rig.
    let stat = scene((0.0, 0.0), STILL, 3).gs(0.0);
    let cal = estimate(&[(stat.shallow_clone(), truth.simulate(&stat))]).unwrap();
    eprintln!(
        "{:?} residual {:.3} px, warnings {:?}",
        cal.rig, cal.residual_px, cal.warnings
    );
    assert_eq!(cal.rig.orientation, Orientation::FlipHorizontal);
    let err = corner_error(&cal.rig.homography, &truth.homography, (128, 96));
    assert!(err <= 0.5, "corner error {err:.3} px");
    for c in 0..3 {
        assert!(
            (cal.rig.gain[c] - truth.gain[c]).abs() < 0.03,
            "{:?}",
            cal.rig.gain
        );
        assert!(
            (cal.rig.offset[c] - truth.offset[c]).abs() < 0.02,
            "{:?}",
            cal.rig.offset
        );
    }
    assert!(cal.residual_px < 0.5, "{}", cal.residual_px);
    assert!(cal.warnings.is_empty(), "{:?}", cal.warnings);

    // Correct a moving scene recorded through the same rig: a pan with rotation and zoom, where
    // the corrector reaches a realistic PSNR (on a pure slow pan it reaches 54 dB, where the
    // rig's own resampling of b2t — two bilinear interpolations here — dominates).
    let moving = scene((14.0, 5.0), [[0.01, -0.03], [0.03, 0.01]], 5);
    let (t2b, b2t, gt) = (moving.t2b(), moving.b2t(), moving.gs(0.5));
    let raw = truth.simulate(&b2t);
    let aligned = geometric_psnr(&t2b, &b2t, &gt);
    let calibrated = geometric_psnr(&t2b, &cal.rig.apply(&raw), &gt);
    let uncalibrated = geometric_psnr(&t2b, &raw, &gt);
    let exact = geometric_psnr(&t2b, &truth.apply(&raw), &gt);
    eprintln!(
        "aligned {aligned:.2} dB, calibrated {calibrated:.2} dB (true rig {exact:.2} dB), \
         uncalibrated {uncalibrated:.2} dB"
    );
    // Not worse than the perfectly aligned pair by more than 0.5 dB (it comes out higher: the
    // bicubic resampling smooths b2t a little, which the flow estimate likes), and close to
    // the true rig's correction (the bound is the aligned case; this one is ours).
    assert!(
        calibrated >= aligned - 0.5,
        "calibrated {calibrated:.2} dB vs perfectly aligned {aligned:.2} dB"
    );
    assert!(
        (calibrated - exact).abs() <= 1.5,
        "calibrated {calibrated:.2} dB vs true rig {exact:.2} dB"
    );
    assert!(
        uncalibrated < aligned - 6.0,
        "without calibration {uncalibrated:.2} dB vs aligned {aligned:.2} dB"
    );
}

/// The true rig plus a lens-distortion difference: b2t's lens has 1.2 px more barrel
/// distortion at the corners (radial, r² about a point off the centre), on a fine grid.
fn distorted_rig(w: usize, h: usize) -> Rig {
    let mut rig = true_rig(w, h);
    let (cols, rows) = (33usize, 25usize);
    let (cx, cy) = (0.52 * (w - 1) as f64, 0.47 * (h - 1) as f64);
    let r2max = cx.max(w as f64 - 1.0 - cx).powi(2) + cy.max(h as f64 - 1.0 - cy).powi(2);
    let mut d = Distortion::zero(cols, rows);
    for j in 0..rows {
        for i in 0..cols {
            let x = i as f64 * (w - 1) as f64 / (cols - 1) as f64;
            let y = j as f64 * (h - 1) as f64 / (rows - 1) as f64;
            let r2 = ((x - cx).powi(2) + (y - cy).powi(2)) / r2max;
            // 1.2 px at the far corner, pointing inwards.
            let k = -1.2 * r2 / r2max.sqrt();
            d.dx[j][i] = k * (x - cx);
            d.dy[j][i] = k * (y - cy);
        }
    }
    rig.distortion = Some(d);
    rig
}

/// Largest distance over interior points between where two rigs sample b2t, px.
fn position_error(a: &Rig, b: &Rig, margin: f64) -> f64 {
    let (w, h) = (a.size[0] as f64, a.size[1] as f64);
    let mut worst = 0.0f64;
    for j in 0..=10 {
        for i in 0..=10 {
            let x = margin + (w - 1.0 - 2.0 * margin) * i as f64 / 10.0;
            let y = margin + (h - 1.0 - 2.0 * margin) * j as f64 / 10.0;
            let (p, q) = (a.position(x, y), b.position(x, y));
            worst = worst.max((p.0 - q.0).hypot(p.1 - q.1));
        }
    }
    worst
}

#[test]
fn a_lens_distortion_difference_is_calibrated_and_restores_correction() {
    let (w, h) = (128usize, 96usize);
    let truth = distorted_rig(w, h);
    let stat = scene((0.0, 0.0), STILL, 3).gs(0.0);
    let pair = [(stat.shallow_clone(), truth.simulate(&stat))];
    let cal = estimate(&pair).unwrap();
    let plain = estimate_with(&pair, EstimateOptions { distortion: false }).unwrap();
    let (before, after) = cal.distortion_residuals.unwrap();
    eprintln!(
        "residual {before:.3} → {after:.3} px; field up to {:.2} px; homography only: {:.3} px",
        cal.rig.distortion.as_ref().map_or(0.0, |d| d.max_px()),
        plain.residual_px
    );
    assert!(cal.rig.distortion.is_some(), "the field was not kept");
    assert!(plain.rig.distortion.is_none());
    assert_eq!(plain.residual_px, before);
    assert!(after < 0.6 * before, "residual {before:.3} → {after:.3} px");
    // Where b2t is sampled: within a few hundredths of a pixel of the truth with the field,
    // several tenths off with the homography alone.
    let with = position_error(&cal.rig, &truth, 6.0);
    let without = position_error(&plain.rig, &truth, 6.0);
    eprintln!(
        "sample position error: {with:.3} px with the field ({:.3} px 16 px in), {without:.3} px without",
        position_error(&cal.rig, &truth, 16.0)
    );
    assert!(with < 0.08, "{with:.3} px");
    assert!(without > 3.0 * with, "{without:.3} vs {with:.3} px");

    // A moving scene through the same rig: the field's correction shows in the GS frame.
    let moving = scene((14.0, 5.0), [[0.01, -0.03], [0.03, 0.01]], 5);
    let (t2b, b2t, gt) = (moving.t2b(), moving.b2t(), moving.gs(0.5));
    let raw = truth.simulate(&b2t);
    let full = geometric_psnr(&t2b, &cal.rig.apply(&raw), &gt);
    let homography = geometric_psnr(&t2b, &plain.rig.apply(&raw), &gt);
    let exact = geometric_psnr(&t2b, &truth.apply(&raw), &gt);
    eprintln!(
        "with the field {full:.2} dB, homography only {homography:.2} dB, true rig {exact:.2} dB"
    );
    assert!(full > homography + 1.5, "{full:.2} vs {homography:.2} dB");
    assert!(full > exact - 2.5, "{full:.2} vs {exact:.2} dB");

    // The command: the field is printed and written, `--no-distortion` leaves it out, and
    // `correct --rig` with the field's file corrects better.
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    save_png(&stat, &dir.path().join("t.png"));
    save_png(&truth.simulate(&stat), &dir.path().join("b.png"));
    save_png(&t2b, &dir.path().join("mt.png"));
    save_png(&raw, &dir.path().join("mb.png"));
    let (t_png, b_png) = (p("t.png"), p("b.png"));
    let mut psnrs = Vec::new();
    for (out, extra) in [
        ("field.json", None),
        ("plain.json", Some("--no-distortion")),
    ] {
        let mut args = vec!["calibrate", "--t2b", &t_png, "--b2t", &b_png];
        args.extend(extra);
        let rig_file = p(out);
        args.extend(["--out", &rig_file]);
        let r = drsc(&args);
        let stdout = String::from_utf8_lossy(&r.stdout);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let rig = Rig::load(std::path::Path::new(&rig_file)).unwrap();
        assert_eq!(rig.distortion.is_some(), extra.is_none(), "{stdout}");
        assert_eq!(
            stdout.contains("lens distortion: a 9x7 field"),
            extra.is_none(),
            "{stdout}"
        );
        let r = correct_half(dir.path(), &rig_file);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let got = drsc::imageio::read(&dir.path().join("o/frame_000.png"))
            .unwrap()
            .to_tensor();
        psnrs.push(psnr(&got, &gt, 12));
    }
    assert!(
        psnrs[0] > psnrs[1] + 1.0,
        "field {:.2} dB vs homography {:.2} dB",
        psnrs[0],
        psnrs[1]
    );

    // A rig without a distortion difference gets no field: its file stays as before.
    let clean = estimate(&[(stat.shallow_clone(), true_rig(w, h).simulate(&stat))]).unwrap();
    eprintln!(
        "undistorted rig: position error {:.3} px, residuals {:?}",
        position_error(&clean.rig, &true_rig(w, h), 6.0),
        clean.distortion_residuals
    );
    assert!(
        clean.rig.distortion.is_none(),
        "{:?}",
        clean.distortion_residuals
    );
}

#[test]
fn a_moving_scene_is_flagged() {
    // Two RS views of a moving scene are not related by a homography: the residual says so.
    let moving = scene((10.0, 0.0), STILL, 7);
    let cal = estimate(&[(moving.t2b(), moving.b2t())]).unwrap();
    assert!(
        cal.warnings.iter().any(|w| w.contains("static")),
        "residual {:.2} px, warnings {:?}",
        cal.residual_px,
        cal.warnings
    );
}

fn save_png(t: &Tensor, path: &std::path::Path) {
    let img = drsc::imageio::RgbImage::from_tensor(t).unwrap();
    drsc::imageio::write_png(&img, path).unwrap();
}

fn drsc(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

/// `drsc correct` of `dir/mt.png` + `dir/mb.png` at t = ½ with the geometric corrector and
/// `--rig rig` into `dir/o`.
fn correct_half(dir: &std::path::Path, rig: &str) -> std::process::Output {
    let p = |n: &str| dir.join(n).to_str().unwrap().to_string();
    drsc(&[
        "correct",
        "--t2b",
        &p("mt.png"),
        "--b2t",
        &p("mb.png"),
        "--out",
        &p("o"),
        "--method",
        "geometric",
        "--times",
        "0.5",
        "--rig",
        rig,
    ])
}

#[test]
fn calibrate_command_writes_a_rig_that_correct_uses_and_bad_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let truth = true_rig(128, 96);
    let stat = scene((0.0, 0.0), STILL, 3).gs(0.0);
    save_png(&stat, &dir.path().join("t.png"));
    save_png(&truth.simulate(&stat), &dir.path().join("b.png"));
    let out = drsc(&[
        "calibrate",
        "--t2b",
        &p("t.png"),
        "--b2t",
        &p("b.png"),
        "--out",
        &p("rig.json"),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("FlipHorizontal") && stdout.contains("residual"),
        "{stdout}"
    );
    let rig = Rig::load(&dir.path().join("rig.json")).unwrap();
    assert!(corner_error(&rig.homography, &truth.homography, (128, 96)) <= 0.5);

    let moving = scene((6.0, 2.0), STILL, 5);
    save_png(&moving.t2b(), &dir.path().join("mt.png"));
    save_png(&truth.simulate(&moving.b2t()), &dir.path().join("mb.png"));
    let run = |rig: &str| correct_half(dir.path(), rig);
    let ok = run(&p("rig.json"));
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let got = drsc::imageio::read(&dir.path().join("o/frame_000.png"))
        .unwrap()
        .to_tensor();
    let db = psnr(&got, &moving.gs(0.5), 12);
    assert!(db > 40.0, "{db:.2} dB with the rig");

    let text = std::fs::read_to_string(dir.path().join("rig.json")).unwrap();
    std::fs::write(
        dir.path().join("v2.json"),
        text.replace("\"version\": 1", "\"version\": 2"),
    )
    .unwrap();
    let e = String::from_utf8_lossy(&run(&p("v2.json")).stderr).to_string();
    assert!(e.contains("v2.json") && e.contains("version 2"), "{e}");
    let small = serde_json::to_string(&Rig::identity((64, 48))).unwrap();
    std::fs::write(dir.path().join("small.json"), small).unwrap();
    let e = String::from_utf8_lossy(&run(&p("small.json")).stderr).to_string();
    assert!(e.contains("64x48") && e.contains("128x96"), "{e}");
}

/// Writes `frames` (`[3, H, W]` RGB in [0, 1]) as a lossless FFV1 video.
fn write_video(path: &std::path::Path, frames: &[Tensor]) {
    let s = frames[0].size();
    let (h, w) = (s[1] as usize, s[2] as usize);
    let fps = drsc::video::Rational { num: 30, den: 1 };
    let mut enc =
        drsc::video::Encoder::create(path, (w, h), fps, drsc::video::Codec::Ffv1, 0).unwrap();
    for f in frames {
        let img = drsc::imageio::RgbImage::from_tensor(&f.clamp(0.0, 1.0)).unwrap();
        enc.write_frame(&img.to_rgb8()).unwrap();
    }
    enc.finish().unwrap();
}

/// `drsc calibrate --t2b-video/--b2t-video`: two recordings of a static scene with sensor
/// noise (σ 8 levels, new in every frame) calibrate the rig from their averaged frames as well
/// as a clean pair does, better than one noisy frame does; a recording in which the scene
/// moves is flagged; recordings of different sizes are refused naming both.
#[test]
fn calibrate_from_static_recordings_averages_their_frames() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let truth = true_rig(128, 96);
    let stat = scene((0.0, 0.0), STILL, 3).gs(0.0);
    let seen = truth.simulate(&stat);
    tch::manual_seed(11);
    let noisy = |t: &Tensor| t + Tensor::randn_like(t) * (8.0 / 255.0);
    let t2b: Vec<Tensor> = (0..16).map(|_| noisy(&stat)).collect();
    let b2t: Vec<Tensor> = (0..16).map(|_| noisy(&seen)).collect();
    write_video(&dir.path().join("t.mkv"), &t2b);
    write_video(&dir.path().join("b.mkv"), &b2t);
    let out = drsc(&[
        "calibrate",
        "--t2b-video",
        &p("t.mkv"),
        "--b2t-video",
        &p("b.mkv"),
        "--out",
        &p("rig.json"),
    ]);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stderr}");
    assert!(stdout.contains("16 frame(s) averaged"), "{stdout}");
    assert!(!stderr.contains("warning"), "{stderr}");
    let rig = Rig::load(&dir.path().join("rig.json")).unwrap();
    assert_eq!(rig.orientation, truth.orientation);
    let averaged = corner_error(&rig.homography, &truth.homography, (128, 96));
    let one = estimate(&[(t2b[0].clamp(0.0, 1.0), b2t[0].clamp(0.0, 1.0))]).unwrap();
    let single = corner_error(&one.rig.homography, &truth.homography, (128, 96));
    eprintln!("corner error: averaged {averaged:.3} px, one noisy frame {single:.3} px");
    assert!(averaged <= 0.5, "{averaged:.3} px");
    assert!(averaged < single, "{averaged:.3} vs {single:.3} px");
    for (g, t) in rig.gain.iter().zip(truth.gain) {
        assert!(
            (g - t).abs() < 0.05,
            "gain {:?} vs {:?}",
            rig.gain,
            truth.gain
        );
    }

    // The scene pans through the recording: flagged.
    let moving: Vec<Tensor> = (0..8)
        .map(|k| scene((0.0, 0.0), STILL, 3).gs(0.0).roll([k * 2], [2]))
        .collect();
    write_video(&dir.path().join("m.mkv"), &moving);
    let seen_moving: Vec<Tensor> = moving.iter().map(|f| truth.simulate(f)).collect();
    write_video(&dir.path().join("mb.mkv"), &seen_moving);
    let out = drsc(&[
        "calibrate",
        "--t2b-video",
        &p("m.mkv"),
        "--b2t-video",
        &p("mb.mkv"),
        "--out",
        &p("m.json"),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("static scene"), "{stderr}");

    let small: Vec<Tensor> = t2b.iter().map(|f| f.narrow(1, 0, 64)).collect();
    write_video(&dir.path().join("s.mkv"), &small);
    let out = drsc(&[
        "calibrate",
        "--t2b-video",
        &p("s.mkv"),
        "--b2t-video",
        &p("b.mkv"),
        "--out",
        &p("s.json"),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("128x64") && stderr.contains("128x96"),
        "{stderr}"
    );
}
