//! The web page end to end in headless Chromium (Debian's `chromium`), driven over the Chrome
//! DevTools Protocol: pick a t2b and a b2t file, press Correct, wait for the frames, assert
//! they are decoded and shown, and step through them.
//!
//! Chromium must be installed (`apt-get install -y chromium`; `.ci/run` does it). Where it is
//! not, the test fails — unless DRSC_SKIP_BROWSER_TEST=1 is set outside CI.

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

    async fn wait_for(&mut self, expr: &str, what: &str) -> Value {
        for _ in 0..600 {
            let v = self.eval(expr).await;
            if v.as_bool() == Some(true) {
                return v;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let status = self
            .eval("document.getElementById('status').textContent")
            .await;
        panic!("timed out waiting for {what}; page status: {status}");
    }
}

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
    let s = TestServer::ready(Opts::default()).await;
    let dir = tempfile::tempdir().unwrap();
    let (t2b, b2t) = (dir.path().join("a_t2b.png"), dir.path().join("a_b2t.png"));
    std::fs::write(&t2b, png(48, 40, 1)).unwrap();
    std::fs::write(&b2t, png(48, 40, 2)).unwrap();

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

    cdp.set_file("#t2b", &t2b).await;
    cdp.set_file("#b2t", &b2t).await;
    cdp.wait_for(
        "document.getElementById('preview-t2b').naturalWidth === 48 && \
         document.getElementById('preview-b2t').naturalWidth === 48",
        "the input previews",
    )
    .await;
    cdp.eval("document.getElementById('frames').value = '5'; document.getElementById('run').click(); true")
        .await;
    cdp.wait_for(
        "(() => { const imgs = [...document.querySelectorAll('#frames img')]; \
          return imgs.length === 5 && imgs.every(i => i.complete && i.naturalWidth === 48 && i.naturalHeight === 40) \
            && !document.getElementById('result').hidden \
            && document.getElementById('frame').naturalWidth === 48; })()",
        "five decoded frames on the page",
    )
    .await;
    let status = cdp
        .eval("document.getElementById('status').textContent")
        .await;
    assert!(
        status.as_str().unwrap().starts_with("5 frames, 48x40"),
        "{status}"
    );
    // Frame stepping: scrub to frame 4, then step forward to 5.
    cdp.eval(
        "const s = document.getElementById('scrub'); s.value = 3; \
         s.dispatchEvent(new Event('input')); true",
    )
    .await;
    let info = cdp
        .eval("document.getElementById('frame-info').textContent")
        .await;
    assert!(info.as_str().unwrap().starts_with("frame 4/5"), "{info}");
    cdp.eval("document.getElementById('next').click(); true")
        .await;
    let info = cdp
        .eval("document.getElementById('frame-info').textContent")
        .await;
    assert!(
        info.as_str().unwrap().starts_with("frame 5/5 (t = 1.000"),
        "{info}"
    );
    let shown = cdp
        .eval("document.getElementById('frame').src === document.querySelectorAll('#frames img')[4].src")
        .await;
    assert_eq!(shown, json!(true));
    // DRSC_WEB_SCREENSHOT=FILE.png keeps a picture of the page, for a human look.
    if let Ok(path) = std::env::var("DRSC_WEB_SCREENSHOT") {
        use base64::Engine as _;
        let shot = cdp
            .call("Page.captureScreenshot", json!({"format": "png"}))
            .await;
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(shot["data"].as_str().unwrap())
            .unwrap();
        std::fs::write(path, bytes).unwrap();
    }
    s.stop().await;
}
