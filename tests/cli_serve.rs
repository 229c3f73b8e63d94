//! The `drsc` binary's serving commands.

use crate::common::server::*;
use std::process::Command;

#[test]
fn serve_with_a_missing_model_file_fails_fast_naming_it() {
    let out = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--method",
            "network",
            "--model",
            "/nonexistent/missing.safetensors",
        ])
        .env_remove("DRSC_DEMO_WEIGHTS")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3), "bad input exits 3");
    let err = String::from_utf8_lossy(&out.stderr);
    let line = err.lines().last().unwrap_or("");
    assert!(
        line.starts_with("drsc: error:") && line.contains("missing.safetensors"),
        "{err}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_command_writes_the_frames_of_a_folder_of_pairs() {
    let s = TestServer::ready(Opts::default()).await;
    let pairs = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    for n in 0..3u32 {
        std::fs::write(pairs.path().join(format!("{n}_t2b.png")), png(32, 32, n)).unwrap();
        std::fs::write(
            pairs.path().join(format!("{n}_b2t.png")),
            png(32, 32, n + 9),
        )
        .unwrap();
    }
    let url = s.ws_url();
    let (p, o) = (pairs.path().to_path_buf(), out.path().to_path_buf());
    let res = tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_drsc"))
            .args([
                "stream",
                "--url",
                &url,
                "--frames",
                "3",
                "--readout-us",
                "10",
            ])
            .arg("--pairs")
            .arg(&p)
            .arg("--out")
            .arg(&o)
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    for n in 0..3 {
        for k in 0..3 {
            let f = out.path().join(format!("{n}_frame_{k:03}.png"));
            assert_eq!(
                decode_rgb8(&std::fs::read(&f).unwrap()).0,
                32,
                "{}",
                f.display()
            );
        }
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("stream.json")).unwrap())
            .unwrap();
    assert_eq!(report["pairs"].as_array().unwrap().len(), 3);
    assert_eq!(report["pairs"][2]["outcome"], "done");

    // JPEG frames, paced like a live camera, with drop-oldest.
    let jpg = tempfile::tempdir().unwrap();
    let (url, p, o) = (
        s.ws_url(),
        pairs.path().to_path_buf(),
        jpg.path().to_path_buf(),
    );
    let res = tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_drsc"))
            .args([
                "stream",
                "--url",
                &url,
                "--frames",
                "2",
                "--encoding",
                "jpeg",
            ])
            .args([
                "--policy",
                "drop-oldest",
                "--live",
                "--capture-interval-us",
                "20000",
            ])
            .arg("--pairs")
            .arg(&p)
            .arg("--out")
            .arg(&o)
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    let f = std::fs::read(jpg.path().join("2_frame_001.jpg")).unwrap();
    assert_eq!(image::guess_format(&f).unwrap(), image::ImageFormat::Jpeg);
    assert_eq!(decode_rgb8(&f).0, 32);
    s.stop().await;
}
