//! The Python client (`clients/python/drsc_client.py`) against a real `drsc serve`: REST upload
//! of a pair, a streamed folder of pairs (credits, per-pair errors, refused config), two
//! videos into a GS video, and the checked-in protobuf modules being current.
//!
//! Needs `python3` (3.10+, with `venv`) and `ffmpeg`/`ffprobe`: without them these tests FAIL,
//! they never pass vacuously. The first run creates a venv in `target/tmp/py-client-venv` and
//! pip-installs `clients/python/requirements-dev.txt` from PyPI (about 30 s); later runs reuse
//! it until the requirements change.

use crate::common::server::{decode_rgb8, png, png16};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn client() -> PathBuf {
    repo().join("clients/python")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Runs `cmd`, panicking with `hint` when the program cannot be started at all.
fn run(cmd: &mut Command, hint: &str) -> Output {
    match cmd.output() {
        Ok(o) => o,
        Err(e) => panic!("cannot run {cmd:?}: {e}. {hint}"),
    }
}

fn require_ffmpeg() {
    for tool in ["ffmpeg", "ffprobe"] {
        let ok = Command::new(tool)
            .arg("-version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        assert!(
            ok,
            "{tool} is not installed: the Python client's video mode needs ffmpeg \
             (apt-get install ffmpeg; .ci/run installs it)"
        );
    }
}

static VENV: Mutex<Option<PathBuf>> = Mutex::new(None);

/// The venv's interpreter, with `clients/python/requirements-dev.txt` installed (created on
/// first use, rebuilt when the requirements change).
fn python() -> PathBuf {
    let mut cached = VENV.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(p) = &*cached {
        return p.clone();
    }
    let system = std::env::var("PYTHON3").unwrap_or_else(|_| "python3".into());
    let hint = "the Python client test needs python3 (3.10+ with the venv module; \
                apt-get install python3 python3-venv), or PYTHON3=/path/to/python3";
    let v = run(Command::new(&system).arg("--version"), hint);
    assert!(v.status.success(), "{system} --version failed. {hint}");
    let mut stamp = text(&v.stdout) + &text(&v.stderr);
    for f in ["requirements.txt", "requirements-dev.txt"] {
        stamp += &std::fs::read_to_string(client().join(f)).unwrap();
    }
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("py-client-venv");
    let py = dir.join("bin/python");
    let fresh = std::fs::read_to_string(dir.join("drsc-stamp")).is_ok_and(|s| s == stamp);
    if !(fresh && py.exists()) {
        let t0 = Instant::now();
        // Built in place (venvs are not relocatable); the stamp, written last, marks it done.
        let _ = std::fs::remove_dir_all(&dir);
        let out = run(Command::new(&system).args(["-m", "venv"]).arg(&dir), hint);
        assert!(
            out.status.success(),
            "{system} -m venv failed ({hint}):\n{}",
            text(&out.stderr)
        );
        let out = run(
            Command::new(&py)
                .args(["-m", "pip", "install", "--disable-pip-version-check", "-q"])
                .arg("-r")
                .arg(client().join("requirements-dev.txt")),
            hint,
        );
        assert!(
            out.status.success(),
            "pip install -r clients/python/requirements-dev.txt failed (needs PyPI):\n{}\n{}",
            text(&out.stdout),
            text(&out.stderr)
        );
        std::fs::write(dir.join("drsc-stamp"), &stamp).unwrap();
        eprintln!(
            "python client venv ready in {:.1} s",
            t0.elapsed().as_secs_f64()
        );
    }
    *cached = Some(py.clone());
    py
}

/// `python clients/python/drsc_client.py ARGS` (or another script of clients/python).
fn py(script: &str, args: &[&str]) -> Output {
    run(
        Command::new(python())
            .arg(client().join(script))
            .args(args)
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .env_remove("DRSC_TOKEN")
            .current_dir(repo()),
        "",
    )
}

/// `python -c CODE` with clients/python importable.
fn py_code(code: &str) -> Output {
    run(
        Command::new(python())
            .args(["-c", code])
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .env("PYTHONPATH", client())
            .current_dir(repo()),
        "",
    )
}

fn ok_json(out: &Output, what: &str) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{what} failed ({:?}):\nstdout: {}\nstderr: {}",
        out.status,
        text(&out.stdout),
        text(&out.stderr)
    );
    let line = text(&out.stdout);
    serde_json::from_str(line.trim().lines().last().unwrap_or(""))
        .unwrap_or_else(|e| panic!("{what}: stdout is not one JSON line ({e}): {line}"))
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A `drsc serve --method geometric` child on a free loopback port, killed on drop.
struct Server {
    child: Child,
    port: u16,
    log: tempfile::NamedTempFile,
}

impl Server {
    fn start(extra: &[&str]) -> Self {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let log = tempfile::NamedTempFile::new().unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_drsc"))
            .args(["serve", "--method", "geometric", "--workers", "1"])
            .args(["--threads", "1", "--log-format", "json"])
            .args(["--listen", &format!("127.0.0.1:{port}")])
            .args(extra)
            .env_remove("DRSC_MODEL")
            .env_remove("DRSC_DEMO_WEIGHTS")
            .env_remove("DRSC_API_KEYS_FILE")
            .stdout(Stdio::null())
            .stderr(log.reopen().unwrap())
            .spawn()
            .unwrap();
        let mut s = Self { child, port, log };
        let t0 = Instant::now();
        while !s.ready() {
            if let Ok(Some(status)) = s.child.try_wait() {
                panic!("drsc serve exited ({status}) before ready:\n{}", s.log());
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "drsc serve not ready within 60 s:\n{}",
                s.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        s
    }

    /// `GET /v2/health/ready` answers 200.
    fn ready(&self) -> bool {
        let Ok(mut c) = std::net::TcpStream::connect(("127.0.0.1", self.port)) else {
            return false;
        };
        let _ = c.set_read_timeout(Some(Duration::from_secs(5)));
        let req = "GET /v2/health/ready HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n";
        let mut resp = String::new();
        c.write_all(req.as_bytes()).is_ok()
            && c.read_to_string(&mut resp).is_ok()
            && resp.starts_with("HTTP/1.1 200")
    }

    fn http(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    fn ws(&self) -> String {
        format!("ws://127.0.0.1:{}/v1/stream", self.port)
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.log.path()).unwrap_or_default()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Asserts `path` is a `w`x`h` PNG that decodes to RGB8.
fn assert_png(path: &Path, (w, h): (u32, u32)) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (fw, fh, rgb) = decode_rgb8(&bytes);
    assert_eq!((fw, fh), (w, h), "{}", path.display());
    assert_eq!(rgb.len(), (w * h * 3) as usize);
}

#[test]
fn generated_protobuf_modules_are_current() {
    let out = run(
        Command::new("bash")
            .arg(client().join("check_generated.sh"))
            .env("PYTHON", python()),
        "bash is needed",
    );
    assert!(
        out.status.success(),
        "clients/python/check_generated.sh failed:\n{}\n{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    assert!(
        text(&out.stdout).contains("up to date"),
        "{}",
        text(&out.stdout)
    );
}

#[test]
fn rest_upload_returns_frames_and_manifest_and_surfaces_json_errors() {
    let srv = Server::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
    std::fs::write(&a, png(64, 64, 1)).unwrap();
    std::fs::write(&b, png(64, 64, 2)).unwrap();
    let out = dir.path().join("out");
    let args = ["rest", "--url", &srv.http(), "--t2b", s(&a), "--b2t", s(&b)];
    let summary = ok_json(
        &py(
            "drsc_client.py",
            &[
                &args[..],
                &["--out", s(&out), "--frames", "5", "--readout-us", "10"],
            ]
            .concat(),
        ),
        "drsc_client.py rest",
    );
    assert_eq!(summary["frames"], 5);
    assert_eq!(
        (summary["width"].as_u64(), summary["height"].as_u64()),
        (Some(64), Some(64))
    );
    assert!(
        summary["timings_ms"]["engine"].as_f64().unwrap() > 0.0,
        "{summary}"
    );
    let m = read_json(&out.join("frames.json"));
    assert_eq!(m["model"]["method"], "geometric", "{m}");
    assert_eq!(m["readout_us"], 10.0);
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 5);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f["index"], k);
        assert!(
            (f["time"].as_f64().unwrap() - k as f64 / 4.0).abs() < 1e-12,
            "{f}"
        );
        // offset = time · (H − 1) · readout
        let off = f["offset_us"].as_f64().unwrap();
        assert!((off - k as f64 / 4.0 * 63.0 * 10.0).abs() < 1e-6, "{f}");
        assert_png(&out.join(f["file"].as_str().unwrap()), (64, 64));
    }

    // Per-request options: the server's alternative corrector (the embedded network beside
    // `--method geometric`), with the server's rig turned off.
    let out2 = dir.path().join("out2");
    let extra = [
        "--out",
        s(&out2),
        "--frames",
        "3",
        "--method",
        "network",
        "--rig",
        "none",
    ];
    let summary = ok_json(
        &py("drsc_client.py", &[&args[..], &extra[..]].concat()),
        "drsc_client.py rest --method network",
    );
    assert_eq!(summary["frames"], 3);
    let m = read_json(&out2.join("frames.json"));
    assert_eq!(m["model"]["method"], "network", "{m}");
    // A bad request: the server's JSON error, surfaced as ApiError with status, code, message.
    let code = format!(
        r#"
import json, drsc_client as c
try:
    c.correct_pair({a:?}, {b:?}, c.Timing(fps=120000), url={url:?})
    print(json.dumps({{"raised": None}}))
except c.ApiError as e:
    print(json.dumps({{"raised": type(e).__name__, "status": e.status, "code": e.code,
                      "message": e.message, "str": str(e)}}))
"#,
        a = s(&a),
        b = s(&b),
        url = srv.http()
    );
    let e = ok_json(&py_code(&code), "correct_pair with fps and no readout_us");
    assert_eq!(e["raised"], "ApiError", "{e}");
    assert_eq!(e["status"], 400, "{e}");
    assert_eq!(e["code"], "bad_request", "{e}");
    assert!(
        e["message"]
            .as_str()
            .unwrap()
            .contains("fps needs readout_us"),
        "{e}"
    );
    // The rig session reaches the server as the `session` field (a malformed id is named).
    let code = format!(
        r#"
import json, drsc_client as c
try:
    c.correct_pair({a:?}, {b:?}, url={url:?}, rig_session="two words")
    print(json.dumps({{"raised": None}}))
except c.ApiError as e:
    print(json.dumps({{"raised": type(e).__name__, "status": e.status, "message": e.message}}))
"#,
        a = s(&a),
        b = s(&b),
        url = srv.http()
    );
    let e = ok_json(&py_code(&code), "correct_pair with a malformed rig_session");
    assert_eq!(e["status"], 400, "{e}");
    assert!(e["message"].as_str().unwrap().contains("session"), "{e}");
    // `depth=16` reaches the server: the frames come back as 16-bit PNGs.
    let code = format!(
        r#"
import io, json, zipfile, drsc_client as c
r = c.correct_pair({a:?}, {b:?}, url={url:?}, depth=16)
print(json.dumps({{"bits": r.manifest["bits"], "frames": len(r.frames)}}))
"#,
        a = s(&a),
        b = s(&b),
        url = srv.http()
    );
    let e = ok_json(&py_code(&code), "correct_pair with depth=16");
    assert_eq!(e["bits"], 16, "{e}");
    // `sync_offset` reaches the server (the geometric corrector models it; frames.json says
    // so), and an out-of-range one comes back as the server's 400.
    let code = format!(
        r#"
import json, drsc_client as c
r = c.correct_pair({a:?}, {b:?}, url={url:?}, sync_offset=-0.05)
try:
    c.correct_pair({a:?}, {b:?}, url={url:?}, sync_offset=0.8)
    bad = None
except c.ApiError as e:
    bad = {{"status": e.status, "message": e.message}}
print(json.dumps({{"sync_offset": r.manifest.get("sync_offset"), "bad": bad}}))
"#,
        a = s(&a),
        b = s(&b),
        url = srv.http()
    );
    let e = ok_json(&py_code(&code), "correct_pair with sync_offset");
    assert_eq!(e["sync_offset"], -0.05, "{e}");
    assert_eq!(e["bad"]["status"], 400, "{e}");
    assert!(
        e["bad"]["message"]
            .as_str()
            .unwrap()
            .contains("sync_offset"),
        "{e}"
    );

    // The CLI: images of different sizes give exit 1 and the server's message.
    let small = dir.path().join("small.png");
    std::fs::write(&small, png(48, 64, 3)).unwrap();
    let bad = dir.path().join("bad");
    let res = py(
        "drsc_client.py",
        &[
            "rest",
            "--url",
            &srv.http(),
            "--t2b",
            s(&a),
            "--b2t",
            s(&small),
            "--out",
            s(&bad),
        ],
    );
    assert_eq!(res.status.code(), Some(1), "{}", text(&res.stderr));
    let err = text(&res.stderr);
    assert!(
        err.starts_with("drsc_client: error:") && err.contains("HTTP 400") && err.contains("64x64"),
        "{err}"
    );
    assert!(!bad.exists(), "nothing written on an error");
}

#[test]
fn stream_of_a_folder_honours_credits_and_reports_every_pair() {
    // A window of 2 for 6 pairs: a client that sent beyond its credits would get
    // window_exceeded errors.
    let srv = Server::start(&["--ws-window", "2", "--ws-max-window", "2"]);
    let dir = tempfile::tempdir().unwrap();
    let pairs = dir.path().join("pairs");
    std::fs::create_dir(&pairs).unwrap();
    for n in 0..6u32 {
        std::fs::write(pairs.join(format!("{n}_t2b.png")), png(64, 64, n)).unwrap();
        std::fs::write(pairs.join(format!("{n}_b2t.png")), png(64, 64, n + 20)).unwrap();
    }
    for encoding in ["raw", "png"] {
        let out = dir.path().join(format!("out-{encoding}"));
        let summary = ok_json(
            &py(
                "drsc_client.py",
                &[
                    "stream",
                    "--url",
                    &srv.ws(),
                    "--pairs",
                    s(&pairs),
                    "--out",
                    s(&out),
                    "--frames",
                    "3",
                    "--readout-us",
                    "10",
                    "--encoding",
                    encoding,
                    "--window",
                    "8",
                    "--capture-interval-us",
                    "1000",
                ],
            ),
            "drsc_client.py stream --pairs",
        );
        assert_eq!(
            summary["window"], 2,
            "the server caps the window: {summary}"
        );
        assert_eq!(summary["pairs"], 6, "{summary}");
        assert_eq!(summary["done"], 6, "{summary}");
        assert_eq!(summary["frames"], 18, "{summary}");
        assert_eq!(summary["close_code"], 1000, "{summary}");
        let report = read_json(&out.join("stream.json"));
        assert_eq!(report["errors"].as_array().unwrap().len(), 0, "{report}");
        let mut seqs: Vec<u64> = Vec::new();
        for p in report["pairs"].as_array().unwrap() {
            let seq = p["seq"].as_u64().unwrap();
            seqs.push(seq);
            assert_eq!(p["outcome"], "done", "{p}");
            let frames = p["frames"].as_array().unwrap();
            assert_eq!(frames.len(), 3, "{p}");
            for (k, f) in frames.iter().enumerate() {
                assert_eq!(f["index"], k);
                assert_eq!(f["encoding"], encoding);
                let t = k as f64 / 2.0;
                assert!((f["time"].as_f64().unwrap() - t).abs() < 1e-12, "{f}");
                // capture (seq ms) + time · (H − 1) · 10 µs
                let ts = seq as f64 * 1e6 + t * 63.0 * 10.0 * 1e3;
                assert!(
                    (f["timestamp_ns"].as_f64().unwrap() - ts).abs() <= 1.0,
                    "{f}"
                );
                assert_png(&out.join(format!("{seq}_frame_{k:03}.png")), (64, 64));
            }
        }
        assert_eq!(seqs, (0..6).collect::<Vec<_>>(), "answers in pair order");
    }
    // The raw frames (PNG written by the client) equal the server's own PNG frames.
    for k in 0..3 {
        let f = format!("4_frame_{k:03}.png");
        let a = decode_rgb8(&std::fs::read(dir.path().join("out-raw").join(&f)).unwrap());
        let b = decode_rgb8(&std::fs::read(dir.path().join("out-png").join(&f)).unwrap());
        assert!(a == b, "{f}: raw and PNG frames differ");
    }

    // Live pacing with drop-oldest and JPEG frames: every pair answered, done or dropped.
    let out = dir.path().join("out-live");
    let summary = ok_json(
        &py(
            "drsc_client.py",
            &[
                "stream",
                "--url",
                &srv.ws(),
                "--pairs",
                s(&pairs),
                "--out",
                s(&out),
                "--frames",
                "2",
                "--encoding",
                "jpeg",
                "--policy",
                "drop-oldest",
                "--live",
                "--capture-interval-us",
                "20000",
            ],
        ),
        "drsc_client.py stream --policy drop-oldest --live",
    );
    assert_eq!(summary["pairs"], 6, "{summary}");
    let done = summary["done"].as_u64().unwrap();
    assert_eq!(done + summary["dropped"].as_u64().unwrap(), 6, "{summary}");
    assert!(done >= 1, "{summary}");
    assert_eq!(summary["frames"].as_u64(), Some(2 * done), "{summary}");
    for p in read_json(&out.join("stream.json"))["pairs"]
        .as_array()
        .unwrap()
    {
        if p["outcome"] == "done" {
            let f = std::fs::read(out.join(format!("{}_frame_001.jpg", p["seq"]))).unwrap();
            assert_eq!(image::guess_format(&f).unwrap(), image::ImageFormat::Jpeg);
            assert_eq!(decode_rgb8(&f).0, 64);
        }
    }

    // 16-bit pairs in 16 bits: PNG16 frames as sent, raw RGB16 frames encoded to 16-bit PNG
    // by the client; the two hold the same samples.
    let deep = dir.path().join("deep");
    std::fs::create_dir(&deep).unwrap();
    for n in 0..2u32 {
        std::fs::write(deep.join(format!("{n}_t2b.png")), png16(64, 64, n)).unwrap();
        std::fs::write(deep.join(format!("{n}_b2t.png")), png16(64, 64, n + 3)).unwrap();
    }
    let mut got = Vec::new();
    for encoding in ["png16", "raw16"] {
        let out = dir.path().join(format!("out-{encoding}"));
        let args = [
            "stream",
            "--url",
            &srv.ws(),
            "--pairs",
            s(&deep),
            "--out",
            s(&out),
        ];
        let extra = ["--frames", "2", "--encoding", encoding];
        let summary = ok_json(
            &py("drsc_client.py", &[&args[..], &extra[..]].concat()),
            "drsc_client.py stream --encoding png16/raw16",
        );
        assert_eq!(summary["done"], 2, "{summary}");
        let img = image::open(out.join("1_frame_001.png")).unwrap();
        assert_eq!(img.color(), image::ColorType::Rgb16, "{encoding}");
        got.push(img.to_rgb16().into_raw());
    }
    assert!(
        got[0] == got[1],
        "raw16 frames encoded by the client differ from PNG16 ones"
    );
    assert!(got[0].iter().filter(|&&x| x % 257 != 0).count() > 1000);

    // A pair of another size: that pair's error, the others corrected, exit status 1.
    std::fs::write(pairs.join("3_b2t.png"), png(64, 48, 7)).unwrap();
    let out = dir.path().join("out-err");
    let res = py(
        "drsc_client.py",
        &[
            "stream",
            "--url",
            &srv.ws(),
            "--pairs",
            s(&pairs),
            "--out",
            s(&out),
            "--frames",
            "2",
        ],
    );
    assert_eq!(res.status.code(), Some(1), "{}", text(&res.stderr));
    assert!(
        text(&res.stderr).contains("pair 3: "),
        "{}",
        text(&res.stderr)
    );
    let report = read_json(&out.join("stream.json"));
    let pairs_out = report["pairs"].as_array().unwrap();
    assert_eq!(pairs_out.len(), 6);
    for p in pairs_out {
        if p["seq"] == 3 {
            assert_eq!(p["outcome"], "error", "{p}");
            assert!(!p["code"].as_str().unwrap().is_empty(), "{p}");
            assert!(p["frames"].as_array().unwrap().is_empty());
        } else {
            assert_eq!(p["outcome"], "done", "{p}");
            assert_eq!(p["frames"].as_array().unwrap().len(), 2, "{p}");
        }
    }

    // A refused Config raises ApiError("bad_config") with the server's message.
    let code = format!(
        r#"
import json, drsc_client as c
try:
    c.stream_folder({pairs:?}, c.Timing(fps=1000), url={url:?})
    print(json.dumps({{"raised": None}}))
except c.ApiError as e:
    print(json.dumps({{"raised": type(e).__name__, "code": e.code, "message": e.message}}))
"#,
        pairs = s(&pairs),
        url = srv.ws()
    );
    let e = ok_json(&py_code(&code), "stream with a bad config");
    assert_eq!(e["raised"], "ApiError", "{e}");
    assert_eq!(e["code"], "bad_config", "{e}");
    assert!(
        e["message"]
            .as_str()
            .unwrap()
            .contains("fps needs readout_us"),
        "{e}"
    );
    // The trigger offset goes in the Config; Ready reports it (report.sync_offset); an
    // out-of-range one is refused at Config.
    let code = format!(
        r#"
import json, drsc_client as c
r = c.stream_folder({pairs:?}, c.Timing(frames=2), url={url:?}, sync_offset=0.1)
try:
    c.stream_folder({pairs:?}, c.Timing(frames=2), url={url:?}, sync_offset=0.9)
    bad = None
except c.ApiError as e:
    bad = {{"code": e.code, "message": e.message}}
a = c.stream_folder({pairs:?}, c.Timing(frames=2), url={url:?}, sync_offset="auto")
try:
    c.correct_pair({a_png:?}, {a_png:?}, url={http:?}, sync_offset="auto")
    rest_auto = None
except c.DrscError as e:
    rest_auto = str(e)
print(json.dumps({{"sync_offset": r.sync_offset, "done": r.count("done"), "bad": bad,
                  "auto": a.sync_estimate, "auto_done": a.count("done"),
                  "auto_offsets": [p.sync_offset for p in a.pairs if p.outcome == "done"],
                  "rest_auto": rest_auto}}))
"#,
        pairs = s(&pairs),
        url = srv.ws(),
        a_png = s(&pairs.join("0_t2b.png")),
        http = srv.http()
    );
    let e = ok_json(&py_code(&code), "stream with a sync offset");
    assert_eq!(e["sync_offset"], 0.1, "{e}");
    // `auto`: the server estimates it on the stream's pairs and says what it found when the
    // stream ends (unrelated random views cannot tell it: not adopted, every pair keeps 0);
    // REST cannot take it (one pair).
    assert_eq!(e["auto_done"], 5, "{e}");
    assert_eq!(e["auto"]["adopted"], false, "{e}");
    assert!(!e["auto"]["message"].as_str().unwrap().is_empty(), "{e}");
    assert!(
        e["auto_offsets"]
            .as_array()
            .unwrap()
            .iter()
            .all(|o| o == 0.0),
        "{e}"
    );
    assert!(
        e["rest_auto"].as_str().unwrap().contains("needs a stream"),
        "{e}"
    );
    assert_eq!(e["done"], 5, "every pair but the odd-sized one: {e}");
    assert_eq!(e["bad"]["code"], "bad_config", "{e}");
    assert!(
        e["bad"]["message"]
            .as_str()
            .unwrap()
            .contains("sync_offset"),
        "{e}"
    );
}

#[test]
fn two_videos_stream_into_the_gs_video_drsc_itself_makes() {
    require_ffmpeg();
    let srv = Server::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    let clip = dir.path().join("clip");
    let cfg = drsc::data::synth_video::SynthVideoConfig {
        width: 64,
        height: 48,
        frames: 6,
        motion: 4.0,
        codec: drsc::video::Codec::Ffv1,
        ..Default::default()
    };
    drsc::data::synth_video::synth_video(&clip, &cfg, |_, _| {}).expect("synth video");
    let (t2b, b2t) = (clip.join("t2b.mkv"), clip.join("b2t.mkv"));
    let gs = dir.path().join("gs.mkv");
    let summary = ok_json(
        &py(
            "drsc_client.py",
            &[
                "stream",
                "--url",
                &srv.ws(),
                "--t2b-video",
                s(&t2b),
                "--b2t-video",
                s(&b2t),
                "--out",
                s(&gs),
                "--codec",
                "ffv1",
                "--frames",
                "3",
            ],
        ),
        "drsc_client.py stream --t2b-video",
    );
    assert_eq!(summary["pairs_done"], 6, "{summary}");
    assert_eq!(summary["gs_frames"], 18, "{summary}");
    assert_eq!(summary["output_fps"], "72", "{summary}");
    let m = read_json(&dir.path().join("gs.frames.json"));
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 18);
    assert_eq!(frames[17]["pair"], 5);
    assert_eq!(frames[17]["time"], 1.0);
    assert!((frames[17]["pair_time_s"].as_f64().unwrap() - 5.0 / 24.0).abs() < 1e-9);

    // The same clip through `drsc correct-video`: the streamed GS video is the same video.
    let reference = dir.path().join("ref.mkv");
    let out = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args(["correct-video", "--method", "geometric", "--codec", "ffv1"])
        .args(["--frames", "3", "--threads", "1"])
        .args(["--t2b", s(&t2b), "--b2t", s(&b2t), "--out", s(&reference)])
        .output()
        .unwrap();
    assert!(out.status.success(), "correct-video: {}", text(&out.stderr));
    let info = drsc::video::probe(&gs).unwrap();
    assert_eq!((info.width, info.height), (64, 48));
    assert_eq!(info.fps.to_string(), "72");
    let frames = |p: &Path| {
        let mut d = drsc::video::Decoder::open(p, None, None).unwrap();
        let mut v = Vec::new();
        while let Some(f) = d.next_frame().unwrap() {
            v.push(f);
        }
        v
    };
    let (ours, theirs) = (frames(&gs), frames(&reference));
    assert_eq!(ours.len(), 18);
    assert_eq!(theirs.len(), 18);
    for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        let d = crate::common::server::max_u8_diff(a, b);
        assert!(
            d <= 1,
            "GS frame {k}: max difference {d} from correct-video's frame"
        );
    }

    // A 16-bit copy of the clip stays 16-bit into FFV1 (PNG16 pairs up, raw RGB16 back), as
    // `correct-video` keeps it.
    let deep = |src: &Path, name: &str| {
        let dst = dir.path().join(name);
        let st = Command::new("ffmpeg")
            .args(["-nostdin", "-v", "error", "-y", "-i", s(src)])
            .args(["-c:v", "ffv1", "-pix_fmt", "gbrp16le", s(&dst)])
            .status()
            .unwrap();
        assert!(st.success(), "ffmpeg could not write {name}");
        dst
    };
    let (t16, b16) = (deep(&t2b, "t2b16.mkv"), deep(&b2t, "b2t16.mkv"));
    let gs16 = dir.path().join("gs16.mkv");
    let summary = ok_json(
        &py(
            "drsc_client.py",
            &[
                "stream",
                "--url",
                &srv.ws(),
                "--t2b-video",
                s(&t16),
                "--b2t-video",
                s(&b16),
                "--out",
                s(&gs16),
                "--codec",
                "ffv1",
                "--frames",
                "3",
            ],
        ),
        "drsc_client.py stream --t2b-video (16-bit)",
    );
    assert_eq!(summary["pairs_done"], 6, "{summary}");
    assert_eq!(read_json(&dir.path().join("gs16.frames.json"))["bits"], 16);
    let ref16 = dir.path().join("ref16.mkv");
    let out = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args(["correct-video", "--method", "geometric", "--codec", "ffv1"])
        .args(["--frames", "3", "--threads", "1"])
        .args(["--t2b", s(&t16), "--b2t", s(&b16), "--out", s(&ref16)])
        .output()
        .unwrap();
    assert!(out.status.success(), "correct-video: {}", text(&out.stderr));
    assert_eq!(drsc::video::probe(&gs16).unwrap().bits, 16);
    let samples = |p: &Path| {
        let mut d = drsc::video::Decoder::open(p, None, None).unwrap();
        let mut v = Vec::new();
        while let Some(px) = d.next_pixels().unwrap() {
            match px.samples {
                drsc::imageio::Samples::U16(x) => v.push(x),
                drsc::imageio::Samples::U8(_) => panic!("{}: 8-bit frames", p.display()),
            }
        }
        v
    };
    let (ours, theirs) = (samples(&gs16), samples(&ref16));
    assert_eq!((ours.len(), theirs.len()), (18, 18));
    for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        let d = a
            .iter()
            .zip(b)
            .map(|(x, y)| x.abs_diff(*y))
            .max()
            .unwrap_or(0);
        assert!(d <= 257, "16-bit GS frame {k}: max difference {d}");
    }
    let fine = ours[4].iter().filter(|&&x| x % 257 != 0).count();
    assert!(fine > 1000, "only {fine} samples between the 8-bit levels");
}
