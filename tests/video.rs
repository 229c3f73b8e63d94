//! `drsc correct-video` and `drsc synth --video-out` through the real binary, on generated
//! clips: GS output against GT, PNG-folder output, flat memory on a long clip, Ctrl-C, and every
//! mismatched input.

use drsc::data::synth_video::{synth_video, SynthVideoConfig};
use drsc::video::{probe, Codec, Decoder};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn drsc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run drsc")
}

fn ok(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "drsc failed: {err}");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The single `drsc: error:` line of a clean failure.
fn error_line(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "expected failure; stderr: {err}");
    assert!(!err.contains("panicked"), "panicked: {err}");
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("drsc: error:"))
        .collect();
    assert_eq!(lines.len(), 1, "one error line expected, stderr: {err}");
    lines[0].to_string()
}

fn clip(dir: &Path, name: &str, cfg: SynthVideoConfig) -> PathBuf {
    let d = dir.join(name);
    synth_video(&d, &cfg, |_, _| {}).expect("synth video");
    d
}

fn small(frames: usize) -> SynthVideoConfig {
    SynthVideoConfig {
        width: 64,
        height: 48,
        frames,
        motion: 4.0,
        codec: Codec::Ffv1,
        ..Default::default()
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn frames_of(path: &Path) -> Vec<Vec<u8>> {
    let mut d = Decoder::open(path, None, None).unwrap();
    let mut v = Vec::new();
    while let Some(f) = d.next_frame().unwrap() {
        v.push(f);
    }
    v
}

fn psnr8(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    let mse = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    10.0 * (255.0f64.powi(2) / mse.max(1e-9)).log10()
}

fn mean_psnr(a: &[Vec<u8>], b: &[Vec<u8>]) -> f64 {
    assert_eq!(a.len(), b.len(), "frame counts");
    a.iter().zip(b).map(|(x, y)| psnr8(x, y)).sum::<f64>() / a.len() as f64
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn synth_video_renders_a_dual_rs_pair_with_gt() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("v");
    let stdout = ok(&drsc(&[
        "synth",
        "--video-out",
        "--out",
        s(&out),
        "--size",
        "48x64",
        "--video-frames",
        "5",
        "--max-motion",
        "6",
    ]));
    assert!(stdout.contains("5 frames of 64x48"), "{stdout}");
    for n in ["t2b", "b2t", "gt"] {
        let info = probe(&out.join(format!("{n}.mkv"))).unwrap();
        assert_eq!((info.width, info.height, info.frames), (64, 48, 5), "{n}");
        assert_eq!(info.fps.to_string(), "24");
        assert_eq!(info.codec, "ffv1");
    }
    let scene = json(&out.join("scene.json"));
    assert!(scene["readout_us"].as_f64().unwrap() > 0.0);
    // The two RS views differ (reversed readouts of a moving scene); t2b ≠ GT.
    let (t2b, b2t, gt) = (
        frames_of(&out.join("t2b.mkv")),
        frames_of(&out.join("b2t.mkv")),
        frames_of(&out.join("gt.mkv")),
    );
    assert!(mean_psnr(&t2b, &b2t) < 35.0);
    assert!(mean_psnr(&t2b, &gt) < 40.0);
}

#[test]
fn correct_video_reconstructs_the_gs_video() {
    let dir = tempfile::tempdir().unwrap();
    let v = clip(dir.path(), "v", small(4));
    let gs = dir.path().join("out/gs.mkv");
    let stdout = ok(&drsc(&[
        "correct-video",
        "--t2b",
        s(&v.join("t2b.mkv")),
        "--b2t",
        s(&v.join("b2t.mkv")),
        "--out",
        s(&gs),
        "--codec",
        "ffv1",
        "--method",
        "geometric",
    ]));
    assert!(stdout.contains("4 GS frames from 4 pairs"), "{stdout}");
    let out = frames_of(&gs);
    let gt = frames_of(&v.join("gt.mkv"));
    let t2b = frames_of(&v.join("t2b.mkv"));
    let b2t = frames_of(&v.join("b2t.mkv"));
    let (p_out, p_t2b, p_b2t) = (
        mean_psnr(&out, &gt),
        mean_psnr(&t2b, &gt),
        mean_psnr(&b2t, &gt),
    );
    assert!(
        p_out > p_t2b.max(p_b2t) + 3.0,
        "GS video {p_out:.2} dB vs GT; the inputs as they are: t2b {p_t2b:.2}, b2t {p_b2t:.2}"
    );
    let m = json(&dir.path().join("out/gs.frames.json"));
    assert_eq!(m["output_fps"], "24");
    assert_eq!(m["model"]["method"], "geometric");
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 4);
    assert_eq!(frames[3]["pair"], 3);
    assert_eq!(frames[3]["time"], 0.5);
    assert!((frames[3]["pair_time_s"].as_f64().unwrap() - 3.0 / 24.0).abs() < 1e-9);
    assert_eq!(m["interrupted"], false);
}

#[test]
fn correct_video_writes_png_frames_with_times() {
    let dir = tempfile::tempdir().unwrap();
    let v = clip(dir.path(), "v", small(3));
    let out = dir.path().join("frames");
    let out_arg = format!("{}/", out.display());
    // Three frames per pair, the readout known: absolute times; h264 output plays at 3 × 24.
    ok(&drsc(&[
        "correct-video",
        "--t2b",
        s(&v.join("t2b.mkv")),
        "--b2t",
        s(&v.join("b2t.mkv")),
        "--out",
        &out_arg,
        "--frames",
        "3",
        "--readout-us",
        "100",
        "--start",
        "0.04",
        "--method",
        "network",
    ]));
    let m = json(&out.join("frames.json"));
    assert_eq!(m["output_fps"], "72");
    let frames = m["frames"].as_array().unwrap();
    // --start 0.04 s at 24 fps starts at the second frame (0.0417 s): two pairs, six frames.
    assert_eq!(frames.len(), 6, "{m}");
    for (i, f) in frames.iter().enumerate() {
        let file = f["file"].as_str().unwrap();
        assert_eq!(file, format!("frame_{i:06}.png"));
        let img = image::open(out.join(file)).unwrap();
        assert_eq!((img.width(), img.height()), (64, 48));
    }
    let last = &frames[5];
    assert_eq!(last["pair"], 1);
    assert_eq!(last["time"], 1.0);
    assert_eq!(last["offset_us"], 4700.0);
    let t = last["time_s"].as_f64().unwrap();
    let pair_t = last["pair_time_s"].as_f64().unwrap();
    assert!((t - pair_t - 0.0047).abs() < 1e-9);
    assert!((pair_t - 2.0 / 24.0).abs() < 1e-9, "{pair_t}");

    // An h264 video of the same: 72 fps.
    let mp4 = dir.path().join("hfr.mp4");
    ok(&drsc(&[
        "correct-video",
        "--t2b",
        s(&v.join("t2b.mkv")),
        "--b2t",
        s(&v.join("b2t.mkv")),
        "--out",
        s(&mp4),
        "--frames",
        "3",
        "--method",
        "network",
    ]));
    let info = probe(&mp4).unwrap();
    assert_eq!((info.codec.as_str(), info.frames), ("h264", 9));
    assert_eq!(info.fps.to_string(), "72");
}

#[test]
fn correct_video_memory_stays_flat_on_a_long_clip() {
    let dir = tempfile::tempdir().unwrap();
    // The short clip is long enough for the allocators to reach their steady state.
    let (short_n, long_n) = (150, 1050);
    let short = clip(dir.path(), "short", small(short_n));
    let long = clip(dir.path(), "long", small(long_n));
    let peak = |v: &Path, tag: &str| {
        let sum = dir.path().join(format!("{tag}.json"));
        // glibc gives every thread that allocates its own malloc arena, so a run that happens
        // to use more threads (a loaded machine) peaks higher without holding more data; two
        // arenas make the two runs' peaks comparable.
        let drsc = |args: &[&str]| {
            Command::new(env!("CARGO_BIN_EXE_drsc"))
                .args(args)
                .env("RUST_LOG", "warn")
                .env("MALLOC_ARENA_MAX", "2")
                .output()
                .expect("run drsc")
        };
        ok(&drsc(&[
            "correct-video",
            "--t2b",
            s(&v.join("t2b.mkv")),
            "--b2t",
            s(&v.join("b2t.mkv")),
            "--out",
            s(&dir.path().join(format!("{tag}.mkv"))),
            "--codec",
            "ffv1",
            "--method",
            "network",
            "--threads",
            "1",
            "--json",
            s(&sum),
        ]));
        let j = json(&sum);
        (
            j["peak_rss_mb"].as_f64().unwrap(),
            j["gs_frames"].as_u64().unwrap(),
        )
    };
    let (short_mb, short_frames) = peak(&short, "short");
    let (long_mb, long_frames) = peak(&long, "long");
    assert_eq!((short_frames, long_frames), (short_n as u64, long_n as u64));
    // Holding the 900 extra pairs' decoded inputs would take 900 × 2 × 64·48·3 B = 16.6 MB as
    // 8-bit and 4 × that as f32; their GS frames another 8.3 MB. Observed with the release
    // binary (idle machine, 1 thread, MALLOC_ARENA_MAX=2): 219.5 MB for 150 pairs, 223.1 MB
    // for 1050, 223.6 MB for 2050 — the growth is the allocator settling, and it stops (a
    // leak of one frame per pair would add another 9 MB from 1050 to 2050). The debug binary
    // has seen +9 MB from 150 to 1050 on a loaded machine, hence the margin.
    assert!(
        long_mb < short_mb + 16.0,
        "peak RSS {long_mb:.1} MB for {long_n} pairs vs {short_mb:.1} MB for {short_n}"
    );
}

#[test]
fn ctrl_c_finishes_and_leaves_a_playable_file() {
    let dir = tempfile::tempdir().unwrap();
    let v = clip(dir.path(), "v", small(400));
    let out = dir.path().join("gs.mp4");
    let child = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args([
            "correct-video",
            "--t2b",
            s(&v.join("t2b.mkv")),
            "--b2t",
            s(&v.join("b2t.mkv")),
            "--out",
            s(&out),
            "--method",
            "network",
            "--threads",
            "1",
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until some frames are written, then SIGINT drsc alone (as a terminal's Ctrl-C would
    // reach drsc; its ffmpeg children sit in their own process group).
    let manifest = dir.path().join("gs.frames.json");
    let t0 = std::time::Instant::now();
    loop {
        let n = std::fs::read_to_string(&manifest)
            .map(|t| t.matches("\"pair\"").count())
            .unwrap_or(0);
        if n >= 5 {
            break;
        }
        assert!(t0.elapsed().as_secs() < 120, "no frames written");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap()
        .success());
    let res = child.wait_with_output().unwrap();
    let stdout = ok(&res);
    assert!(stdout.starts_with("interrupted: wrote"), "{stdout}");
    let m = json(&manifest);
    assert_eq!(m["interrupted"], true);
    let written = m["gs_frames"].as_u64().unwrap();
    assert!((5..400).contains(&written), "{written}");
    assert_eq!(m["frames"].as_array().unwrap().len() as u64, written);
    // Playable: ffmpeg decodes every frame the manifest lists.
    assert_eq!(frames_of(&out).len() as u64, written);
}

#[test]
fn mismatched_inputs_get_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let a = clip(dir.path(), "a", small(4));
    let b = clip(
        dir.path(),
        "b",
        SynthVideoConfig {
            width: 48,
            ..small(4)
        },
    );
    let c = clip(
        dir.path(),
        "c",
        SynthVideoConfig {
            fps: 30.0,
            ..small(4)
        },
    );
    let d = clip(dir.path(), "d", small(6));
    let out = dir.path().join("o.mkv");
    let run = |t2b: &Path, b2t: &Path, extra: &[&str]| {
        let mut args = vec![
            "correct-video",
            "--t2b",
            s(t2b),
            "--b2t",
            s(b2t),
            "--out",
            s(&out),
            "--codec",
            "ffv1",
            "--method",
            "network",
        ];
        args.extend_from_slice(extra);
        drsc(&args)
    };
    let e = error_line(&run(&a.join("t2b.mkv"), &b.join("b2t.mkv"), &[]));
    assert!(e.contains("64x48") && e.contains("48x48"), "{e}");
    let e = error_line(&run(&a.join("t2b.mkv"), &c.join("b2t.mkv"), &[]));
    assert!(e.contains("24 fps") && e.contains("30 fps"), "{e}");
    let e = error_line(&run(&a.join("t2b.mkv"), &dir.path().join("none.mp4"), &[]));
    assert!(e.contains("none.mp4") && e.contains("no such video"), "{e}");
    let junk = dir.path().join("x.mp4");
    std::fs::write(&junk, b"not a video").unwrap();
    let e = error_line(&run(&junk, &a.join("b2t.mkv"), &[]));
    assert!(e.contains("x.mp4") && e.contains("ffprobe failed"), "{e}");
    let e = error_line(&run(
        &a.join("t2b.mkv"),
        &a.join("b2t.mkv"),
        &["--offset-frames", "9"],
    ));
    assert!(e.contains("--offset-frames 9"), "{e}");
    let e = error_line(&drsc(&[
        "correct-video",
        "--t2b",
        s(&a.join("t2b.mkv")),
        "--b2t",
        s(&a.join("b2t.mkv")),
        "--out",
        s(&dir.path().join("o.mp4")),
        "--codec",
        "ffv1",
    ]));
    assert!(e.contains("ffv1") && e.contains(".mkv"), "{e}");
    let e = error_line(&run(
        &a.join("t2b.mkv"),
        &a.join("b2t.mkv"),
        &["--time", "1.5"],
    ));
    assert!(e.contains("1.5"), "{e}");

    // Different lengths: the common part, said so.
    let stdout = ok(&run(&d.join("t2b.mkv"), &a.join("b2t.mkv"), &[]));
    assert!(stdout.contains("from 4 pairs"), "{stdout}");
    assert!(
        stdout.contains("2 t2b / 0 b2t frames were left unpaired"),
        "{stdout}"
    );
    // A trigger offset pairs later frames: 6 − 2 = 4 pairs of d's t2b with a's b2t … and with
    // K = −2 the t2b video skips two.
    let stdout = ok(&run(
        &d.join("t2b.mkv"),
        &a.join("b2t.mkv"),
        &["--offset-frames", "-2"],
    ));
    assert!(
        stdout.contains("from 4 pairs") && !stdout.contains("unpaired"),
        "{stdout}"
    );
}

#[test]
fn missing_ffmpeg_names_the_package() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args([
            "synth",
            "--video-out",
            "--out",
            s(&dir.path().join("v")),
            "--size",
            "16x16",
            "--video-frames",
            "1",
        ])
        .env("DRSC_FFMPEG", "/nonexistent/ffmpeg")
        .output()
        .unwrap();
    let e = error_line(&out);
    assert!(e.contains("apt-get install ffmpeg"), "{e}");
    let png = dir.path().join("a.mkv");
    std::fs::write(&png, b"not a video").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args([
            "correct-video",
            "--t2b",
            s(&png),
            "--b2t",
            s(&png),
            "--out",
            "o.mp4",
        ])
        .env("DRSC_FFPROBE", "/nonexistent/ffprobe")
        .output()
        .unwrap();
    let e = error_line(&out);
    assert!(
        e.contains("ffprobe not found") && e.contains("apt-get install ffmpeg"),
        "{e}"
    );
}

fn encode_png(rgb: &[u8], w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_raw(w, h, rgb.to_vec()).unwrap();
    let mut c = std::io::Cursor::new(Vec::new());
    img.write_to(&mut c, image::ImageFormat::Png).unwrap();
    c.into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_sends_a_video_pair_with_live_pacing_and_writes_the_gs_video() {
    use crate::common::server::{expected_frames, max_u8_diff, Opts, TestServer};
    let server = TestServer::ready(Opts::default()).await;
    let dir = tempfile::tempdir().unwrap();
    let n = 6;
    let v = clip(dir.path(), "v", small(n));
    let out = dir.path().join("gs.mkv");
    let (url, v2, o) = (server.ws_url(), v.clone(), out.clone());
    let res = tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_drsc"))
            .args([
                "stream",
                "--url",
                &url,
                "--frames",
                "2",
                "--readout-us",
                "10",
            ])
            .args([
                "--t2b-video",
                s(&v2.join("t2b.mkv")),
                "--b2t-video",
                s(&v2.join("b2t.mkv")),
            ])
            .args(["--out", s(&o), "--codec", "ffv1", "--live"])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    let stdout = ok(&res);
    assert!(stdout.contains("6 pairs: 6 corrected"), "{stdout}");
    let m = json(&dir.path().join("gs.frames.json"));
    assert_eq!(m["output_fps"], "48");
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 2 * n);
    // Live pacing: one pair per frame period (1/24 s), so ≥ 5 periods for 6 pairs.
    assert!(m["wall_s"].as_f64().unwrap() >= 5.0 / 24.0, "{m}");
    // Absolute frame times: capture time of the pair + offset in the readout (47 rows × 10 µs).
    let last = &frames[2 * n - 1];
    assert_eq!(last["pair"], 5);
    let t = last["time_s"].as_f64().unwrap();
    assert!((t - (5.0 / 24.0 + 470e-6)).abs() < 1e-6, "{t}");
    // The frames are the server's corrections of the decoded pairs.
    let gs = frames_of(&out);
    let (t2b, b2t) = (frames_of(&v.join("t2b.mkv")), frames_of(&v.join("b2t.mkv")));
    let sched = drsc::infer::Schedule::uniform(2).unwrap();
    for p in [0, n - 1] {
        let want = expected_frames(
            &encode_png(&t2b[p], 64, 48),
            &encode_png(&b2t[p], 64, 48),
            &sched,
        );
        for k in 0..2 {
            assert!(
                max_u8_diff(&gs[2 * p + k], &want[k]) <= 1,
                "pair {p} frame {k}"
            );
        }
    }
    server.stop().await;
}

/// A video through a calibration that has drifted (`--rig` now shifts b2t 1 px off t2b): the
/// corrector measures the offset on the video's pairs, pools it, realigns every later pair from
/// the pooled estimate, and says so in `frames.json`; the GS video is nearly as good as the
/// one from the aligned video.
#[test]
fn correct_video_pools_a_drifted_rigs_offset_and_reports_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthVideoConfig {
        width: 96,
        height: 72,
        ..small(6)
    };
    let v = clip(dir.path(), "v", cfg);
    let mut rig = drsc::rig::Rig::identity((96, 72));
    rig.homography[0][2] = 1.0;
    let rig_path = dir.path().join("rig.json");
    rig.save(&rig_path).unwrap();
    let (t2b, b2t) = (v.join("t2b.mkv"), v.join("b2t.mkv"));
    let correct = |out: &Path, rig: Option<&Path>| {
        let mut args = vec![
            "correct-video",
            "--t2b",
            s(&t2b),
            "--b2t",
            s(&b2t),
            "--out",
            s(out),
            "--codec",
            "ffv1",
            "--method",
            "geometric",
            // Two pairs in the engine at once: a pair's hint is pooled from those finished
            // before it was submitted.
            "--window",
            "2",
        ];
        if let Some(r) = rig {
            args.extend(["--rig", s(r)]);
        }
        ok(&drsc(&args));
    };
    let (aligned, drifted) = (dir.path().join("a/gs.mkv"), dir.path().join("d/gs.mkv"));
    correct(&aligned, None);
    correct(&drifted, Some(&rig_path));
    let gt = frames_of(&v.join("gt.mkv"));
    let (pa, pd) = (
        mean_psnr(&frames_of(&aligned), &gt),
        mean_psnr(&frames_of(&drifted), &gt),
    );
    // Measured: 51.15 dB aligned, 49.41 through the drifted rig (b2t resampled twice, and a
    // column lost at the edge of a 96-px frame); a 1-px offset left in costs camera motion
    // about 10 dB (README, "Rig calibration").
    eprintln!("aligned {pa:.2} dB, through the drifted rig {pd:.2} dB");
    assert!(pd > pa - 2.5, "aligned {pa:.2} dB, drifted {pd:.2} dB");

    let m = json(&dir.path().join("a/gs.frames.json"));
    assert_eq!(m["realigned_pairs"], 0, "an aligned video was realigned");
    let m = json(&dir.path().join("d/gs.frames.json"));
    let frames = m["frames"].as_array().unwrap();
    eprintln!("{}", serde_json::to_string(&m["rig_misalignment"]).unwrap());
    for f in frames {
        let r = &f["realigned"];
        let tx = r["tx_px"]
            .as_f64()
            .unwrap_or_else(|| panic!("not realigned: {f}"));
        assert!((tx.abs() - 1.0).abs() < 0.25, "{f}");
        assert!(r["ty_px"].as_f64().unwrap().abs() < 0.25, "{f}");
    }
    assert!(
        frames[4..].iter().all(|f| f["realigned"]["pooled"] == true),
        "later pairs did not use the pooled estimate"
    );
    assert_eq!(m["realigned_pairs"], 6);
    let tx = m["rig_misalignment"]["tx"].as_f64().unwrap();
    assert!((tx.abs() - 1.0).abs() < 0.2, "{}", m["rig_misalignment"]);
}

/// `src` re-encoded by ffmpeg as FFV1 with 16-bit planes (what a 10–16-bit camera recording
/// converted losslessly gives).
fn deep_copy(src: &Path, dst: &Path) {
    let st = Command::new(drsc::video::ffmpeg_bin())
        .args(["-nostdin", "-v", "error", "-y", "-i", s(src)])
        .args([
            "-c:v",
            "ffv1",
            "-level",
            "3",
            "-pix_fmt",
            "gbrp16le",
            s(dst),
        ])
        .status()
        .unwrap();
    assert!(st.success(), "ffmpeg could not write {}", dst.display());
}

/// A 16-bit source gives 16-bit GS frames where the output holds them (PNG frames, FFV1) —
/// the same correction as at 8 bits, with the precision 8 bits round away — and 8-bit H.264,
/// 10-bit with `--depth 16`.
#[test]
fn correct_video_keeps_a_deep_source_deep() {
    let dir = tempfile::tempdir().unwrap();
    let v = clip(dir.path(), "v", small(2));
    let (t2b, b2t) = (dir.path().join("t2b16.mkv"), dir.path().join("b2t16.mkv"));
    deep_copy(&v.join("t2b.mkv"), &t2b);
    deep_copy(&v.join("b2t.mkv"), &b2t);
    assert_eq!(probe(&t2b).unwrap().bits, 16);
    let run = |out: &str, extra: &[&str]| {
        let mut args = vec![
            "correct-video",
            "--t2b",
            s(&t2b),
            "--b2t",
            s(&b2t),
            "--out",
            out,
        ];
        args.extend_from_slice(&["--frames", "3", "--method", "geometric"]);
        args.extend_from_slice(extra);
        drsc(&args)
    };
    let deep = dir.path().join("deep");
    ok(&run(&format!("{}/", deep.display()), &[]));
    assert_eq!(json(&deep.join("frames.json"))["bits"], 16);
    let shallow = dir.path().join("shallow");
    ok(&run(&format!("{}/", shallow.display()), &["--depth", "8"]));
    assert_eq!(json(&shallow.join("frames.json"))["bits"], 8);
    let mut fine = 0usize;
    for k in 0..6 {
        let name = format!("frame_{k:06}.png");
        let a = image::open(deep.join(&name)).unwrap();
        assert_eq!(a.color(), image::ColorType::Rgb16, "{name}");
        let b = image::open(shallow.join(&name))
            .unwrap()
            .to_rgb8()
            .into_raw();
        let a = a.to_rgb16().into_raw();
        fine += a.iter().filter(|&&x| x % 257 != 0).count();
        for (x, y) in a.iter().zip(&b) {
            assert!(
                (f64::from(*x) / 257.0 - f64::from(*y)).abs() <= 0.51,
                "{name}"
            );
        }
    }
    assert!(fine > 1000, "only {fine} samples between the 8-bit levels");
    let mkv = dir.path().join("gs16.mkv");
    ok(&run(s(&mkv), &["--codec", "ffv1"]));
    assert_eq!(probe(&mkv).unwrap().bits, 16);
    let mp4 = dir.path().join("gs.mp4");
    ok(&run(s(&mp4), &[]));
    assert_eq!(json(&dir.path().join("gs.frames.json"))["bits"], 8);
    assert_eq!(probe(&mp4).unwrap().bits, 8);
    // `--depth 16` into H.264: 10-bit High 10, finer than the 8-bit file (both lossy).
    let mp4_10 = dir.path().join("gs10.mp4");
    ok(&run(s(&mp4_10), &["--depth", "16", "--crf", "0"]));
    assert_eq!(json(&dir.path().join("gs10.frames.json"))["bits"], 10);
    assert_eq!(probe(&mp4_10).unwrap().bits, 10);
    let mut d = Decoder::open(&mp4_10, None, None).unwrap();
    let mut fine = 0usize;
    while let Some(px) = d.next_pixels().unwrap() {
        match px.samples {
            drsc::imageio::Samples::U16(v) => fine += v.iter().filter(|&&x| x % 257 != 0).count(),
            drsc::imageio::Samples::U8(_) => panic!("a 10-bit file decoded at 8 bits"),
        }
    }
    assert!(fine > 1000, "only {fine} samples between the 8-bit levels");
}

/// A deep video streamed to a server (`drsc stream --t2b-video`, FFV1 out) stays deep: its
/// pairs go up as 16-bit PNGs, the frames come back as raw RGB16 and the GS video holds exactly
/// what `correct-video` writes from the same videos; H.264 out stays 8-bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_keeps_a_deep_video_deep() {
    use crate::common::server::geometric_server;
    let server = geometric_server(64).await;
    let dir = tempfile::tempdir().unwrap();
    let v = clip(dir.path(), "v", small(3));
    let (t2b, b2t) = (dir.path().join("t2b16.mkv"), dir.path().join("b2t16.mkv"));
    deep_copy(&v.join("t2b.mkv"), &t2b);
    deep_copy(&v.join("b2t.mkv"), &b2t);
    let stream = |out: PathBuf, codec: &'static str| {
        let (url, a, b) = (server.ws_url(), t2b.clone(), b2t.clone());
        tokio::task::spawn_blocking(move || {
            Command::new(env!("CARGO_BIN_EXE_drsc"))
                .args(["stream", "--url", &url, "--frames", "2"])
                .args(["--t2b-video", s(&a), "--b2t-video", s(&b), "--out", s(&out)])
                .args(["--codec", codec])
                .output()
                .unwrap()
        })
    };
    let mp4 = dir.path().join("streamed.mp4");
    ok(&stream(mp4, "h264").await.unwrap());
    assert_eq!(json(&dir.path().join("streamed.frames.json"))["bits"], 8);
    let streamed = dir.path().join("streamed.mkv");
    let stdout = ok(&stream(streamed.clone(), "ffv1").await.unwrap());
    assert!(stdout.contains("3 pairs: 3 corrected"), "{stdout}");
    assert_eq!(probe(&streamed).unwrap().bits, 16);
    assert_eq!(json(&dir.path().join("streamed.frames.json"))["bits"], 16);
    let local = dir.path().join("local.mkv");
    ok(&drsc(&[
        "correct-video",
        "--t2b",
        s(&t2b),
        "--b2t",
        s(&b2t),
        "--out",
        s(&local),
        "--frames",
        "2",
        "--method",
        "geometric",
        "--codec",
        "ffv1",
    ]));
    let deep = |p: &Path| {
        let mut d = Decoder::open(p, None, None).unwrap();
        let mut v = Vec::new();
        while let Some(px) = d.next_pixels().unwrap() {
            match px.samples {
                drsc::imageio::Samples::U16(s) => v.push(s),
                drsc::imageio::Samples::U8(_) => panic!("{}: 8-bit frames", p.display()),
            }
        }
        v
    };
    let (got, want) = (deep(&streamed), deep(&local));
    assert_eq!(got.len(), 6);
    assert!(
        got == want,
        "the streamed GS video differs from correct-video's"
    );
    assert!(got[1].iter().filter(|&&x| x % 257 != 0).count() > 1000);
    server.stop().await;
}

/// A 24-frame 128 × 96 recording (in `dir/v`) of a rig whose b2t camera starts reading 0.12
/// readouts late.
fn late_rig(dir: &Path) -> PathBuf {
    let cfg = SynthVideoConfig {
        width: 128,
        height: 96,
        motion: 8.0,
        sync_offset: 0.12,
        ..small(24)
    };
    clip(dir, "v", cfg)
}

/// `correct-video --sync-offset` (the b2t camera starts reading late) reaches the corrector
/// and the manifest, `auto` estimates it on the first pairs of a rig whose b2t camera starts
/// 0.12 readouts late; out of range it is refused by name.
#[test]
fn correct_video_takes_the_trigger_offset() {
    let dir = tempfile::tempdir().unwrap();
    let v = late_rig(dir.path());
    let run = |out: &Path, extra: &[&str]| {
        let mut args = vec!["correct-video", "--t2b"];
        let (t, b) = (v.join("t2b.mkv"), v.join("b2t.mkv"));
        let out = format!("{}/", out.display());
        let owned = [
            s(&t).to_string(),
            "--b2t".into(),
            s(&b).to_string(),
            "--out".into(),
            out,
        ];
        args.extend(owned.iter().map(String::as_str));
        args.extend_from_slice(&["--frames", "3", "--method", "geometric"]);
        args.extend_from_slice(extra);
        drsc(&args)
    };
    let (plain, late) = (dir.path().join("plain"), dir.path().join("late"));
    ok(&run(&plain, &[]));
    ok(&run(&late, &["--sync-offset", "0.1"]));
    assert_eq!(json(&plain.join("frames.json")).get("sync_offset"), None);
    assert_eq!(json(&late.join("frames.json"))["sync_offset"], 0.1);
    let frame = |d: &Path| std::fs::read(d.join("frame_000001.png")).unwrap();
    assert_ne!(frame(&plain), frame(&late), "the offset changes the frames");
    let auto = dir.path().join("auto");
    ok(&run(&auto, &["--sync-offset", "auto"]));
    let got = json(&auto.join("frames.json"))["sync_offset"]
        .as_f64()
        .unwrap();
    assert!((got - 0.12).abs() < 0.03, "estimated {got}");
    let e = error_line(&run(&dir.path().join("bad"), &["--sync-offset", "-0.6"]));
    assert!(e.contains("sync offset"), "{e}");
    let r = run(&dir.path().join("bad"), &["--sync-offset", "soon"]);
    let e = String::from_utf8_lossy(&r.stderr);
    assert!(
        !r.status.success() && e.contains("auto") && !e.contains("panicked"),
        "{e}"
    );
}

/// A recording that starts still for more than the first window of pairs `auto` reads (96),
/// then pans: the estimate reads on until the motion tells the offset (before, it kept the
/// rig's, 0).
#[test]
fn correct_video_auto_reads_past_a_still_start() {
    let dir = tempfile::tempdir().unwrap();
    let still = clip(
        dir.path(),
        "still",
        SynthVideoConfig {
            width: 128,
            height: 96,
            motion: 0.0,
            sync_offset: 0.12,
            ..small(110)
        },
    );
    let late = late_rig(dir.path());
    let joined = dir.path().join("joined");
    std::fs::create_dir_all(&joined).unwrap();
    for cam in ["t2b.mkv", "b2t.mkv"] {
        let list = dir.path().join(format!("{cam}.txt"));
        std::fs::write(
            &list,
            format!(
                "file '{}'\nfile '{}'\n",
                s(&still.join(cam)),
                s(&late.join(cam))
            ),
        )
        .unwrap();
        let r = std::process::Command::new("ffmpeg")
            .args([
                "-v",
                "error",
                "-f",
                "concat",
                "-safe",
                "0",
                "-i",
                s(&list),
                "-c",
                "copy",
            ])
            .arg(joined.join(cam))
            .status()
            .unwrap();
        assert!(r.success(), "ffmpeg concat");
    }
    let out = dir.path().join("auto");
    ok(&drsc(&[
        "correct-video",
        "--t2b",
        s(&joined.join("t2b.mkv")),
        "--b2t",
        s(&joined.join("b2t.mkv")),
        "--out",
        &format!("{}/", out.display()),
        "--frames",
        "2",
        "--method",
        "geometric",
        "--sync-offset",
        "auto",
    ]));
    let manifest = json(&out.join("frames.json"));
    let got = manifest["sync_offset"].as_f64().unwrap_or(0.0);
    assert!((got - 0.12).abs() < 0.03, "estimated {got}");
}

/// `drsc calibrate --moving-t2b-video/--moving-b2t-video` measures the trigger offset on a
/// recording of a rig whose b2t camera starts 0.12 readouts late, into a rig file that
/// `correct-video --rig` then applies; videos that do not pair are refused by name.
#[test]
fn calibrate_measures_the_trigger_offset_on_recorded_videos() {
    let dir = tempfile::tempdir().unwrap();
    let v = late_rig(dir.path());
    let (t, b) = (v.join("t2b.mkv"), v.join("b2t.mkv"));
    let rig = dir.path().join("rig.json");
    let out = ok(&drsc(&[
        "calibrate",
        "--moving-t2b-video",
        s(&t),
        "--moving-b2t-video",
        s(&b),
        "--out",
        s(&rig),
    ]));
    assert!(out.contains("trigger offset"), "{out}");
    let got = json(&rig)["sync_offset"].as_f64().unwrap();
    assert!((got - 0.12).abs() < 0.03, "estimated {got}");
    assert!(json(&rig)["note"].as_str().unwrap().contains("t2b.mkv"));
    let gs = dir.path().join("gs");
    ok(&drsc(&[
        "correct-video",
        "--t2b",
        s(&t),
        "--b2t",
        s(&b),
        "--rig",
        s(&rig),
        "--out",
        &format!("{}/", gs.display()),
        "--method",
        "geometric",
    ]));
    assert_eq!(json(&gs.join("frames.json"))["sync_offset"], got);
    let other = clip(dir.path(), "other", small(4));
    let e = error_line(&drsc(&[
        "calibrate",
        "--moving-t2b-video",
        s(&t),
        "--moving-b2t-video",
        s(&other.join("b2t.mkv")),
    ]));
    assert!(e.contains("128x96") && e.contains("64x48"), "{e}");
}
