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
    let line = bad_input_error(&out);
    assert!(line.contains("missing.safetensors"), "{line}");
}

/// The last stderr line of a command that must exit 3 (bad input) with `drsc: error: …`.
fn bad_input_error(out: &std::process::Output) -> String {
    assert_eq!(out.status.code(), Some(3), "bad input exits 3");
    let err = String::from_utf8_lossy(&out.stderr);
    let line = err.lines().last().unwrap_or("").to_string();
    assert!(line.starts_with("drsc: error:"), "{err}");
    line
}

#[test]
fn serve_with_a_bad_rig_file_fails_fast_naming_it_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let rig = dir.path().join("rig.json");
    std::fs::write(&rig, "{\"version\": 1, \"size\": [64, 48]}").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args(["serve", "--listen", "127.0.0.1:0", "--method", "geometric"])
        .arg("--rig")
        .arg(&rig)
        .env_remove("DRSC_RIG")
        .output()
        .unwrap();
    let line = bad_input_error(&out);
    assert!(
        line.contains("rig.json") && line.contains("orientation"),
        "{line}"
    );
}

#[test]
fn serve_with_a_bad_cors_origin_fails_fast_naming_it() {
    let out = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args(["serve", "--listen", "127.0.0.1:0", "--method", "geometric"])
        .args([
            "--cors-origin",
            "https://ok.example",
            "--cors-origin",
            "dash.example.com",
        ])
        .env_remove("DRSC_CORS_ORIGINS")
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(2),
        "a bad flag value is a usage error"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--cors-origin \"dash.example.com\" is not an origin"),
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

    // A trigger offset: out of range, refused before connecting (a usage error); in range,
    // sent in the Config, which this server (the network corrector) refuses by name.
    let stream_with = |d: &'static str| {
        let (url, p) = (s.ws_url(), pairs.path().to_path_buf());
        let o = out.path().join(format!("sync{d}"));
        tokio::task::spawn_blocking(move || {
            Command::new(env!("CARGO_BIN_EXE_drsc"))
                .args(["stream", "--url", &url, "--frames", "2", "--sync-offset", d])
                .arg("--pairs")
                .arg(&p)
                .arg("--out")
                .arg(&o)
                .output()
                .unwrap()
        })
    };
    let res = stream_with("0.7").await.unwrap();
    assert_eq!(
        res.status.code(),
        Some(2),
        "a bad flag value is a usage error"
    );
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("drsc: error: sync offset 0.7"), "{err}");
    let res = stream_with("soon").await.unwrap();
    assert_eq!(res.status.code(), Some(2), "neither auto nor a number");
    let res = stream_with("-0.1").await.unwrap();
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("refused the config") && err.contains("geometric"),
        "{err}"
    );
    // `auto` asks the server to estimate it (Config.estimate_sync_offset): refused by name too.
    let res = stream_with("auto").await.unwrap();
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("refused the config") && err.contains("estimate_sync_offset"),
        "{err}"
    );
    s.stop().await;
}

/// A free loopback port (bound, read, released).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Issue 13 §4: SIGTERM with a short drain while a large request runs. The request may be cut;
/// the process must exit normally (no segfault, no libtorch assertion, no panic).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_during_a_long_request_with_a_short_drain_exits_cleanly() {
    for round in 0..3 {
        let port = free_port();
        let mut child = Command::new(env!("CARGO_BIN_EXE_drsc"))
            .args(["serve", "--demo-weights", "lite", "--workers", "1"])
            .args([
                "--drain-timeout",
                "1",
                "--threads",
                "1",
                "--log-format",
                "json",
            ])
            .args(["--listen", &format!("127.0.0.1:{port}")])
            .env_remove("DRSC_MODEL")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let base = format!("http://127.0.0.1:{port}");
        let client = reqwest::Client::new();
        let t0 = std::time::Instant::now();
        loop {
            let ok = client
                .get(format!("{base}/v2/health/ready"))
                .send()
                .await
                .is_ok_and(|r| r.status().is_success());
            if ok {
                break;
            }
            assert!(t0.elapsed().as_secs() < 60, "server never became ready");
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
        // 7 network calls at 480x480: seconds of work.
        let req = client
            .post(format!("{base}/v1/correct?frames=9&format=json"))
            .multipart(form(png(480, 480, 1), png(480, 480, 2)))
            .send();
        let pending = tokio::spawn(req);
        tokio::time::sleep(std::time::Duration::from_millis(600)).await;
        // SAFETY: signalling our own child process.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        let status = tokio::task::spawn_blocking(move || {
            let status = child.wait().unwrap();
            let mut err = String::new();
            use std::io::Read;
            child
                .stderr
                .take()
                .unwrap()
                .read_to_string(&mut err)
                .unwrap();
            (status, err)
        });
        let (status, err) = tokio::time::timeout(std::time::Duration::from_secs(60), status)
            .await
            .expect("the server did not exit within 60 s of SIGTERM")
            .unwrap();
        assert!(status.success(), "round {round}: exit {status:?}\n{err}");
        for bad in ["panic", "INTERNAL ASSERT", "Segmentation"] {
            assert!(!err.contains(bad), "round {round}: {bad} in the log\n{err}");
        }
        assert!(err.contains("workers stopped"), "round {round}\n{err}");
        // The cut request gets an answer or a closed connection, never a hang.
        let _ = pending.await;
    }
}
