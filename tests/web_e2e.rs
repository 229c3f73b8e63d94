//! The web page end to end in headless Chromium (Debian's `chromium`), driven over the Chrome
//! DevTools Protocol: the method menu from `/v1/models`; pick a t2b and a b2t file, choose a
//! method, press Correct, wait for the frames, step through them, move the wipe; a rig.json
//! that undoes a mirrored b2t; the built-in sample; the live mode streaming two local videos
//! over the WebSocket.
//!
//! Chromium must be installed (`apt-get install -y chromium`; `.ci/run` does it), and ffmpeg
//! for the live mode's videos. Where Chromium is not, the test fails — unless
//! DRSC_SKIP_BROWSER_TEST=1 is set outside CI.

use crate::common::server::*;
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::io::BufRead;
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;

fn chromium_binary() -> Option<String> {
    if let Ok(p) = std::env::var("DRSC_CHROMIUM") {
        return Some(p);
    }
    ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .find(|b| {
            Command::new(b)
                .arg("--version")
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
        })
        .map(String::from)
}

struct Browser {
    child: Child,
    _profile: tempfile::TempDir,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts headless Chromium with a fresh profile; returns it and its DevTools WebSocket URL.
fn launch(bin: &str) -> (Browser, String) {
    let profile = tempfile::tempdir().unwrap();
    let mut child = Command::new(bin)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--no-default-browser-check",
            "--remote-debugging-port=0",
            "--remote-debugging-address=127.0.0.1",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg("about:blank")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {bin}: {e}"));
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if let Some(i) = line.find("ws://") {
                let _ = tx.send(line[i..].trim().to_string());
            }
        }
    });
    let url = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("chromium printed no DevTools URL within 60 s");
    (
        Browser {
            child,
            _profile: profile,
        },
        url,
    )
}

/// A minimal CDP client over one browser connection, one attached page session.
struct Cdp {
    ws: tokio_tungstenite::WebSocketStream<
        tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    >,
    next_id: u64,
    session: Option<String>,
}

impl Cdp {
    async fn call(&mut self, method: &str, params: Value) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if let Some(s) = &self.session {
            msg["sessionId"] = json!(s);
        }
        self.ws
            .send(Message::Text(msg.to_string().into()))
            .await
            .unwrap();
        loop {
            let m = tokio::time::timeout(Duration::from_secs(30), self.ws.next())
                .await
                .unwrap_or_else(|_| panic!("{method}: no answer in 30 s"))
                .expect("devtools connection closed")
                .unwrap();
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(&t).unwrap();
            if v["id"] == json!(id) {
                assert!(v.get("error").is_none(), "{method}: {}", v["error"]);
                return v["result"].clone();
            }
        }
    }

    async fn eval(&mut self, expr: &str) -> Value {
        let r = self
            .call(
                "Runtime.evaluate",
                json!({"expression": expr, "returnByValue": true, "awaitPromise": true}),
            )
            .await;
        assert!(
            r.get("exceptionDetails").is_none(),
            "{expr}: {}",
            r["exceptionDetails"]
        );
        r["result"]["value"].clone()
    }

    async fn set_file(&mut self, selector: &str, path: &std::path::Path) {
        let doc = self.call("DOM.getDocument", json!({"depth": 0})).await;
        let root = doc["root"]["nodeId"].clone();
        let node = self
            .call(
                "DOM.querySelector",
                json!({"nodeId": root, "selector": selector}),
            )
            .await;
        self.call(
            "DOM.setFileInputFiles",
            json!({"nodeId": node["nodeId"], "files": [path.display().to_string()]}),
        )
        .await;
    }

    async fn text(&mut self, id: &str) -> String {
        let v = self
            .eval(&format!("document.getElementById('{id}').textContent"))
            .await;
        v.as_str().unwrap_or_default().to_string()
    }

    async fn wait_for(&mut self, expr: &str, what: &str) -> Value {
        for _ in 0..600 {
            let v = self.eval(expr).await;
            if v.as_bool() == Some(true) {
                return v;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let status = self.text("status").await;
        let live = self.text("live-status").await;
        panic!("timed out waiting for {what}; page status: {status:?}, live: {live:?}");
    }
}

/// A 48x40, 10 fps, 6-frame VP8 WebM test pattern (`ffmpeg`'s testsrc, shifted by `seed`).
fn webm(path: &std::path::Path, seed: u32) {
    let ok = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-y", "-f", "lavfi", "-i"])
        .arg(format!("testsrc=size=48x40:rate=10,hue=h={}", seed * 40))
        .args(["-t", "0.6", "-c:v", "libvpx", "-b:v", "1M"])
        .arg(path)
        .status()
        .expect("ffmpeg is needed for the live-mode videos (apt-get install -y ffmpeg)");
    assert!(ok.success(), "ffmpeg failed");
}

/// The `src` of every thumbnail in the strip (data: URLs of the frames' PNGs).
const STRIP_SRCS: &str = "[...document.querySelectorAll('#strip img')].map(i => i.src)";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn web_page_uploads_a_pair_and_plays_the_frames() {
    let Some(bin) = chromium_binary() else {
        let skip = std::env::var("DRSC_SKIP_BROWSER_TEST").is_ok_and(|v| v == "1");
        if skip && std::env::var("CI").is_err() {
            eprintln!("web_e2e: chromium not found; skipped (DRSC_SKIP_BROWSER_TEST=1)");
            return;
        }
        panic!(
            "chromium is not installed: the web page test needs it (apt-get install -y chromium, \
             or DRSC_CHROMIUM=/path/to/chrome; DRSC_SKIP_BROWSER_TEST=1 skips it outside CI)"
        );
    };
    let mut opts = Opts {
        alternative: true,
        ..Opts::default()
    };
    // The built-in sample is 320x256.
    opts.server.limits.max_pixels = 320 * 256;
    let s = TestServer::ready(opts).await;
    let dir = tempfile::tempdir().unwrap();
    // The t2b as a 16-bit TIFF, as camera software writes it: the page cannot preview it,
    // the server reads it.
    let (t2b, b2t) = (dir.path().join("a_t2b.tif"), dir.path().join("a_b2t.png"));
    let b2t_png = png(48, 40, 2);
    image::DynamicImage::ImageRgb16(image::load_from_memory(&png(48, 40, 1)).unwrap().to_rgb16())
        .save(&t2b)
        .unwrap();
    std::fs::write(&b2t, &b2t_png).unwrap();
    let raw_b2t = dir.path().join("a_b2t_mirrored.png");
    std::fs::write(&raw_b2t, mirrored(&b2t_png)).unwrap();
    let rig = dir.path().join("rig.json");
    let mut r = drsc::rig::Rig::identity((48, 40));
    r.orientation = drsc::rig::Orientation::FlipHorizontal;
    // A lens-distortion field of zeros: shown by the page, applied by the server, no change.
    r.distortion = Some(drsc::rig::Distortion::zero(2, 2));
    r.save(&rig).unwrap();
    let (v_t2b, v_b2t) = (dir.path().join("t2b.webm"), dir.path().join("b2t.webm"));
    webm(&v_t2b, 0);
    webm(&v_b2t, 1);

    let (_browser, url) = tokio::task::spawn_blocking(move || launch(&bin))
        .await
        .unwrap();
    let (ws, _) = tokio_tungstenite::connect_async(url.as_str())
        .await
        .unwrap();
    let mut cdp = Cdp {
        ws,
        next_id: 0,
        session: None,
    };
    let target = cdp
        .call("Target.createTarget", json!({"url": s.url("/")}))
        .await;
    let attached = cdp
        .call(
            "Target.attachToTarget",
            json!({"targetId": target["targetId"], "flatten": true}),
        )
        .await;
    cdp.session = Some(attached["sessionId"].as_str().unwrap().to_string());
    cdp.wait_for(
        "document.readyState === 'complete' && !!document.getElementById('t2b')",
        "the page to load",
    )
    .await;
    // The method menu lists what the server runs.
    cdp.wait_for(
        "document.getElementById('method').options.length === 3",
        "the method menu",
    )
    .await;
    let methods = cdp
        .eval("[...document.getElementById('method').options].map(o => o.value)")
        .await;
    assert_eq!(methods, json!(["auto", "network", "geometric"]));
    let info = cdp.text("server-info").await;
    assert!(
        info.starts_with("Serving network") && info.contains("also geometric"),
        "{info}"
    );

    cdp.set_file("#t2b", &t2b).await;
    cdp.set_file("#b2t", &b2t).await;
    cdp.wait_for(
        "document.getElementById('name-t2b').textContent.endsWith('no preview in this browser') && \
         document.getElementById('preview-b2t').naturalWidth === 48",
        "the input previews (none for the TIFF)",
    )
    .await;
    cdp.eval(
        "document.getElementById('frames').value = '5'; \
         document.getElementById('method').value = 'geometric'; \
         document.getElementById('run').click(); true",
    )
    .await;
    let five = "(() => { const imgs = [...document.querySelectorAll('#strip img')]; \
          return imgs.length === 5 && imgs.every(i => i.complete && i.naturalWidth === 48 && i.naturalHeight === 40) \
            && !document.getElementById('result').hidden \
            && document.getElementById('frame').naturalWidth === 48 \
            && document.getElementById('status').textContent.startsWith('5 frames'); })()";
    cdp.wait_for(five, "five decoded frames on the page").await;
    let status = cdp.text("status").await;
    assert!(status.starts_with("5 frames, 48x40"), "{status}");
    let timings = cdp.text("timings").await;
    assert!(
        timings.starts_with("method geometric · rig none · server: decode")
            && timings.contains("engine"),
        "{timings}"
    );
    let aligned = cdp.eval(STRIP_SRCS).await;
    // Frame stepping: scrub to frame 4, then step forward to 5.
    cdp.eval(
        "const s = document.getElementById('scrub'); s.value = 3; \
         s.dispatchEvent(new Event('input')); true",
    )
    .await;
    let info = cdp.text("frame-info").await;
    assert!(info.starts_with("frame 4/5"), "{info}");
    cdp.eval("document.getElementById('next').click(); true")
        .await;
    let info = cdp.text("frame-info").await;
    assert!(info.starts_with("frame 5/5 (t = 1.000"), "{info}");
    let shown = cdp
        .eval("document.getElementById('frame').src === document.querySelectorAll('#strip img')[4].src")
        .await;
    assert_eq!(shown, json!(true));
    let caption = cdp
        .eval("document.querySelectorAll('#strip figcaption')[2].textContent")
        .await;
    assert_eq!(caption, json!("t = 0.500"));
    // The wipe: the GS frame is clipped at the line, the input shows left of it.
    cdp.eval(
        "const w = document.getElementById('wipe'); w.value = 30; \
         w.dispatchEvent(new Event('input')); \
         const c = document.getElementById('compare-with'); c.value = 'b2t'; \
         c.dispatchEvent(new Event('change')); true",
    )
    .await;
    let clip = cdp
        .eval("document.getElementById('frame').style.clipPath")
        .await;
    assert_eq!(clip, json!("inset(0px 0px 0px 30%)"));
    cdp.wait_for(
        "document.getElementById('base').naturalWidth === 48",
        "the input under the wipe",
    )
    .await;

    // A mirrored b2t with the rig.json that undoes it: the same frames as the aligned pair.
    cdp.set_file("#b2t", &raw_b2t).await;
    cdp.set_file("#rig", &rig).await;
    cdp.wait_for(
        "document.getElementById('rig-info').textContent.includes('flip_horizontal') && \
         document.getElementById('rig-info').textContent.includes('lens distortion on a 2x2 grid')",
        "the rig file to be read",
    )
    .await;
    cdp.eval("document.getElementById('status').textContent = ''; document.getElementById('run').click(); true")
        .await;
    cdp.wait_for(five, "the calibrated frames").await;
    let timings = cdp.text("timings").await;
    assert!(timings.contains("rig applied"), "{timings}");
    assert_eq!(cdp.eval(STRIP_SRCS).await, aligned);
    cdp.eval("document.getElementById('rig-clear').click(); true")
        .await;
    // A trigger offset goes with the request (the geometric corrector models it) and the
    // answer says so.
    cdp.eval(
        "document.getElementById('sync-offset').value = '0.05'; \
         document.getElementById('status').textContent = ''; \
         document.getElementById('run').click(); true",
    )
    .await;
    cdp.wait_for(five, "the frames with a trigger offset").await;
    let timings = cdp.text("timings").await;
    assert!(timings.contains("trigger offset 0.05"), "{timings}");
    cdp.eval("document.getElementById('sync-offset').value = ''; true")
        .await;

    // The built-in sample, corrected at once.
    cdp.eval("document.getElementById('status').textContent = ''; document.getElementById('sample').click(); true")
        .await;
    cdp.wait_for(
        "document.getElementById('status').textContent.startsWith('5 frames, 320x256') && \
         document.getElementById('preview-t2b').naturalWidth === 320 && \
         [...document.querySelectorAll('#strip img')].every(i => i.naturalWidth === 320)",
        "the sample's frames",
    )
    .await;

    // Live mode: two 6-frame videos streamed over the WebSocket, one GS frame per pair.
    cdp.set_file("#live-t2b", &v_t2b).await;
    cdp.set_file("#live-b2t", &v_b2t).await;
    cdp.eval(
        "document.getElementById('live-fps').value = '10'; \
         document.getElementById('live-sync-auto').checked = true; \
         document.getElementById('live-start').click(); true",
    )
    .await;
    cdp.wait_for(
        "document.getElementById('live-status').textContent.includes('finished') && \
         document.getElementById('live-frame').naturalWidth === 48",
        "the live stream to finish",
    )
    .await;
    let live = cdp.text("live-status").await;
    assert!(
        live.starts_with("6/6 pairs corrected, 6 GS frames"),
        "{live}"
    );
    // The server's word on the trigger offset it estimated on the stream (adopted or not).
    assert!(live.contains("trigger offset"), "{live}");
    // DRSC_WEB_SCREENSHOT=FILE.png keeps a picture of the page, for a human look.
    if let Ok(path) = std::env::var("DRSC_WEB_SCREENSHOT") {
        use base64::Engine as _;
        let shot = cdp
            .call(
                "Page.captureScreenshot",
                json!({"format": "png", "captureBeyondViewport": true}),
            )
            .await;
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(shot["data"].as_str().unwrap())
            .unwrap();
        std::fs::write(path, bytes).unwrap();
    }
    s.stop().await;
}
