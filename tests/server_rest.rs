//! REST API over a real listener with the real engine (tiny deterministic weights).

use crate::common::server::*;
use drsc::engine::Infer;
use drsc::infer::Schedule;
use std::io::Read;
use std::time::Duration;

fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .build()
        .unwrap()
}

async fn json_error(resp: reqwest::Response) -> (u16, String, String) {
    let status = resp.status().as_u16();
    let v: serde_json::Value = resp.json().await.expect("error body is JSON");
    let code = v["error"]["code"].as_str().expect("error.code").to_string();
    let msg = v["error"]["message"]
        .as_str()
        .expect("error.message")
        .to_string();
    assert!(!msg.is_empty());
    (status, code, msg)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn round_trip_zip_and_other_formats() {
    let s = TestServer::ready(Opts::default()).await;
    let (w, h) = (48u32, 40u32);
    let (t2b, b2t) = (png(w, h, 1), png(w, h, 2));
    let want = expected_frames(&t2b, &b2t, &Schedule::uniform(5).unwrap());
    let resp = client()
        .post(s.url("/v1/correct?frames=5&readout_us=10"))
        .multipart(form(t2b.clone(), b2t.clone()))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    assert_eq!(resp.headers()["content-type"], "application/zip");
    assert!(resp.headers().contains_key("x-drsc-engine-ms"));
    assert!(resp.headers().contains_key("x-request-id"));
    let body = resp.bytes().await.unwrap();
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(body.to_vec())).unwrap();
    assert_eq!(zip.len(), 6);
    let mut manifest = String::new();
    zip.by_name("frames.json")
        .unwrap()
        .read_to_string(&mut manifest)
        .unwrap();
    let m: serde_json::Value = serde_json::from_str(&manifest).unwrap();
    assert_eq!(
        (m["width"].as_u64(), m["height"].as_u64()),
        (Some(48), Some(40))
    );
    assert_eq!(m["model"]["preset"], "custom");
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 5);
    for (k, f) in frames.iter().enumerate() {
        let t = k as f64 / 4.0;
        assert_eq!(f["index"].as_u64(), Some(k as u64));
        assert_eq!(f["file"], format!("frame_{k:03}.png"));
        assert!((f["time"].as_f64().unwrap() - t).abs() < 1e-12);
        // offset = t · (H − 1) · readout_us
        assert!((f["offset_us"].as_f64().unwrap() - t * 39.0 * 10.0).abs() < 1e-9);
        let mut png_bytes = Vec::new();
        zip.by_name(&format!("frame_{k:03}.png"))
            .unwrap()
            .read_to_end(&mut png_bytes)
            .unwrap();
        let (fw, fh, rgb) = decode_rgb8(&png_bytes);
        assert_eq!((fw, fh), (w, h));
        assert!(
            max_u8_diff(&rgb, &want[k]) <= 1,
            "frame {k} differs from the corrector"
        );
    }

    // JSON: times + base64 PNGs; fps mode.
    let resp = client()
        .post(s.url("/v1/correct"))
        .header("accept", "application/json")
        .multipart(
            form(t2b.clone(), b2t.clone())
                .text("fps", "10000")
                .text("readout_us", "25"),
        )
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let v: serde_json::Value = resp.json().await.unwrap();
    let n = Schedule::from_fps(10000.0, 25.0, 40).unwrap().len();
    assert_eq!(v["frames"].as_array().unwrap().len(), n);
    assert!(v["frames"][1]["png_base64"].as_str().unwrap().len() > 100);

    // multipart/mixed: one PNG part per frame with its time.
    let resp = client()
        .post(s.url("/v1/correct?times=0,0.5,1&format=multipart"))
        .multipart(form(t2b.clone(), b2t.clone()))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let ct = resp.headers()["content-type"].to_str().unwrap().to_string();
    assert!(ct.starts_with("multipart/mixed; boundary="));
    let text = String::from_utf8_lossy(&resp.bytes().await.unwrap()).to_string();
    assert_eq!(text.matches("Content-Type: image/png").count(), 3);
    assert!(text.contains("X-Frame-Time: 0.5"));

    // APNG: an animated PNG with every frame.
    let resp = client()
        .post(s.url("/v1/correct?frames=4"))
        .header("accept", "image/apng")
        .multipart(form(t2b.clone(), b2t.clone()))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.headers()["content-type"], "image/apng");
    let bytes = resp.bytes().await.unwrap();
    let reader = png::Decoder::new(std::io::Cursor::new(bytes.to_vec()))
        .read_info()
        .unwrap();
    assert_eq!(reader.info().animation_control().unwrap().num_frames, 4);

    // GIF.
    let resp = client()
        .post(s.url("/v1/correct?frames=3&format=gif"))
        .multipart(form(t2b, b2t))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.headers()["content-type"], "image/gif");
    let bytes = resp.bytes().await.unwrap();
    let dec = image::codecs::gif::GifDecoder::new(std::io::Cursor::new(bytes.to_vec())).unwrap();
    use image::AnimationDecoder;
    assert_eq!(dec.into_frames().count(), 3);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_error_status_is_json() {
    let mut opts = Opts::default();
    opts.server.limits.max_body_bytes = 64 * 1024;
    opts.server.limits.max_pixels = 48 * 40;
    opts.server.limits.max_frames = 8;
    let s = TestServer::ready(opts).await;
    let c = client();
    let (a, b) = (png(48, 40, 1), png(48, 40, 2));
    let post = |q: &str, f: reqwest::multipart::Form| {
        c.post(s.url(&format!("/v1/correct{q}")))
            .multipart(f)
            .send()
    };
    let cases: Vec<(&str, reqwest::multipart::Form, u16, &str)> = vec![
        (
            "",
            reqwest::multipart::Form::new().part("t2b", reqwest::multipart::Part::bytes(a.clone())),
            400,
            "bad_request",
        ),
        ("", form(a.clone(), png(40, 40, 2)), 400, "invalid_image"),
        ("?frames=1", form(a.clone(), b.clone()), 400, "bad_request"),
        (
            "?frames=3&times=0,1",
            form(a.clone(), b.clone()),
            400,
            "bad_request",
        ),
        ("?fps=100", form(a.clone(), b.clone()), 400, "bad_request"),
        (
            "?frames=abc",
            form(a.clone(), b.clone()),
            400,
            "bad_request",
        ),
        (
            "?times=0,1.5",
            form(a.clone(), b.clone()),
            400,
            "bad_request",
        ),
        (
            "?format=tiff",
            form(a.clone(), b.clone()),
            400,
            "bad_request",
        ),
        (
            "?colour=red",
            form(a.clone(), b.clone()),
            400,
            "bad_request",
        ),
        ("", form(vec![7u8; 100 * 1024], b.clone()), 413, "too_large"),
        ("", form(png(64, 48, 1), png(64, 48, 2)), 413, "too_large"),
        ("?frames=9", form(a.clone(), b.clone()), 413, "too_large"),
        (
            "?frames=1000000000000",
            form(a.clone(), b.clone()),
            413,
            "too_large",
        ),
        (
            "?fps=1e300&readout_us=10",
            form(a.clone(), b.clone()),
            400,
            "bad_request",
        ),
        (
            "",
            form(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec(), b.clone()),
            415,
            "unsupported_format",
        ),
        (
            "?frames=3",
            form(a[..a.len() / 2].to_vec(), b.clone()),
            422,
            "decode",
        ),
        (
            "?frames=3",
            form(a.clone(), {
                let tiff = reencoded(&b, image::ImageFormat::Tiff, true);
                tiff[..tiff.len() / 2].to_vec()
            }),
            422,
            "decode",
        ),
    ];
    for (q, f, status, code) in cases {
        let (st, cd, msg) = json_error(post(q, f).await.unwrap()).await;
        assert_eq!((st, cd.as_str()), (status, code), "{q}: {msg}");
    }
    // An extra image part is named as unknown, not as "not text".
    let extra =
        form(a.clone(), b.clone()).part("t2b_left", reqwest::multipart::Part::bytes(a.clone()));
    let (st, _, msg) = json_error(post("", extra).await.unwrap()).await;
    assert!(
        st == 400 && msg.contains("unknown parameter \"t2b_left\""),
        "{st} {msg}"
    );
    let (st, code, msg) =
        json_error(post("?fps=100", form(a.clone(), b.clone())).await.unwrap()).await;
    assert!(
        msg.contains("fps needs readout_us") && !msg.contains("--"),
        "{st} {code} {msg}"
    );
    let r = c.get(s.url("/nope")).send().await.unwrap();
    assert_eq!(json_error(r).await.0, 404);
    // Errors axum and the layers produce are JSON too: 405 keeps its Allow header.
    let r = c.get(s.url("/v1/correct")).send().await.unwrap();
    let allow = r
        .headers()
        .get("allow")
        .map(|v| v.to_str().unwrap().to_string());
    let (st, code, msg) = json_error(r).await;
    assert_eq!((st, code.as_str()), (405, "method_not_allowed"), "{msg}");
    assert_eq!(allow.as_deref(), Some("POST"));
    assert!(msg.ends_with("allowed: POST"), "{msg}");
    let long = format!("/v1/correct?times={}", "0.5,".repeat(4000));
    let r = c
        .post(s.url(&long))
        .multipart(form(a.clone(), b.clone()))
        .send()
        .await
        .unwrap();
    assert_eq!(json_error(r).await.1, "uri_too_long");
    // A body of another type is 415 naming it; a multipart Content-Type without a boundary
    // is a malformed request (400), not the wrong type.
    let typed = |content_type: &'static str| {
        c.post(s.url("/v1/correct"))
            .header("content-type", content_type)
            .body("hello")
            .send()
    };
    let (st, code, msg) = json_error(typed("text/plain").await.unwrap()).await;
    assert_eq!(
        (st, code.as_str()),
        (415, "unsupported_media_type"),
        "{msg}"
    );
    assert!(
        msg.contains("multipart/form-data") && msg.contains("text/plain"),
        "{msg}"
    );
    let (st, code, msg) = json_error(typed("multipart/form-data").await.unwrap()).await;
    assert_eq!((st, code.as_str()), (400, "bad_request"), "{msg}");
    assert!(msg.contains("boundary"), "{msg}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn time_lists_are_parsed_strictly_as_the_cli_does() {
    let s = TestServer::ready(Opts::default()).await;
    let c = client();
    let (a, b) = (png(32, 32, 1), png(32, 32, 2));
    for bad in ["0,,1", "0,1,", ",0.5", "%200.5", "0.5%20", "0;1"] {
        let r = c
            .post(s.url(&format!("/v1/correct?times={bad}")))
            .multipart(form(a.clone(), b.clone()))
            .send()
            .await
            .unwrap();
        let (st, code, msg) = json_error(r).await;
        assert_eq!((st, code.as_str()), (400, "bad_request"), "{bad}: {msg}");
        assert!(msg.starts_with("times:"), "{bad}: {msg}");
    }
    // The same list as a form field.
    let f = form(a.clone(), b.clone()).text("times", " 0.5");
    let r = c
        .post(s.url("/v1/correct"))
        .multipart(f)
        .send()
        .await
        .unwrap();
    assert_eq!(json_error(r).await.0, 400);
    let r = c
        .post(s.url("/v1/correct?times=0,0.5,1&format=json"))
        .multipart(form(a.clone(), b.clone()))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["frames"].as_array().unwrap().len(), 3);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pixel_budget_refuses_beyond_it_and_frees_on_completion() {
    let mut opts = Opts::default();
    // Room for one 32x32 pair with 3 frames: 32·32·(2 + 3) pixels.
    opts.server.max_inflight_pixels = 32 * 32 * 5;
    let s = TestServer::ready(opts).await;
    let c = client();
    let (a, b) = (png(32, 32, 1), png(32, 32, 2));
    let send = |q: &'static str| {
        c.post(s.url(&format!("/v1/correct{q}")))
            .multipart(form(a.clone(), b.clone()))
            .send()
    };
    let before = s.gate.entered();
    s.gate.close();
    let held = tokio::spawn(send("?frames=3"));
    s.gate.wait_entered(before + 1).await;
    assert_eq!(s.state.budget.used(), 32 * 32 * 5);
    let r = send("?frames=2").await.unwrap();
    let retry = r.headers().get("retry-after").is_some();
    let (st, code, msg) = json_error(r).await;
    assert_eq!((st, code.as_str()), (429, "overloaded"), "{msg}");
    assert!(retry && msg.contains("pixels"), "{msg}");
    // Larger than the whole budget: never fits, 413.
    let (st, code, msg) = json_error(send("?frames=4").await.unwrap()).await;
    assert_eq!((st, code.as_str()), (413, "too_large"), "{msg}");
    s.gate.open();
    assert_eq!(held.await.unwrap().unwrap().status(), 200);
    wait_until(|| s.state.budget.used() == 0, "the budget to be freed").await;
    assert_eq!(send("?frames=3").await.unwrap().status(), 200);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadline_gives_504_and_the_server_keeps_serving() {
    let mut opts = Opts::default();
    opts.server.request_timeout = Duration::from_millis(400);
    let s = TestServer::ready(opts).await;
    s.gate.close();
    let (a, b) = (png(32, 32, 1), png(32, 32, 2));
    let r = client()
        .post(s.url("/v1/correct?frames=3"))
        .multipart(form(a.clone(), b.clone()))
        .send()
        .await
        .unwrap();
    assert_eq!(
        json_error(r).await,
        (
            504,
            "timeout".into(),
            "the request deadline passed before the work finished".into()
        )
    );
    s.gate.open();
    let r = client()
        .post(s.url("/v1/correct?frames=3"))
        .multipart(form(a, b))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_429_and_accepted_requests_all_complete() {
    let mut opts = Opts::default();
    opts.engine.queue_capacity = 2;
    let s = TestServer::ready(opts).await;
    s.gate.close();
    let (a, b) = (png(32, 32, 3), png(32, 32, 4));
    let send = |q: &'static str| {
        let (c, url, f) = (client(), s.url(q), form(a.clone(), b.clone()));
        tokio::spawn(async move { c.post(url).multipart(f).send().await.unwrap() })
    };
    // One request is taken by the worker (held at the gate), two fill the queue...
    let first = send("/v1/correct?frames=3");
    s.gate.wait_entered(1).await;
    let queued: Vec<_> = (0..2).map(|_| send("/v1/correct?frames=4")).collect();
    let e = s.engine.clone();
    wait_until(|| e.health().queue_depth == 2, "two queued requests").await;
    // ...and the rest are refused at once.
    for _ in 0..3 {
        let r = client()
            .post(s.url("/v1/correct?frames=3"))
            .multipart(form(a.clone(), b.clone()))
            .send()
            .await
            .unwrap();
        assert_eq!(r.headers()["retry-after"], "1");
        assert_eq!(json_error(r).await.0, 429);
    }
    s.gate.open();
    let r = first.await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["x-drsc-frames"], "3");
    for q in queued {
        let r = q.await.unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()["x-drsc-frames"], "4");
    }
    let m = client()
        .get(s.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(
        metric(
            &m,
            "drsc_http_requests_total{route=\"/v1/correct\",status=\"429\"}"
        ),
        Some(3.0)
    );
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifty_concurrent_requests_are_all_answered_correctly() {
    let mut opts = Opts::default();
    opts.engine.workers = 2;
    opts.engine.queue_capacity = 64;
    let s = TestServer::ready(opts).await;
    let inputs: Vec<(Vec<u8>, Vec<u8>)> = (0..2)
        .map(|i| (png(32, 32, 10 + i), png(32, 32, 20 + i)))
        .collect();
    let want: Vec<Vec<Vec<u8>>> = inputs
        .iter()
        .map(|(a, b)| expected_frames(a, b, &Schedule::uniform(3).unwrap()))
        .collect();
    let mut tasks = Vec::new();
    for i in 0..50 {
        let (a, b) = inputs[i % 2].clone();
        let url = s.url("/v1/correct?frames=3&format=json");
        tasks.push(tokio::spawn(async move {
            let r = client()
                .post(url)
                .multipart(form(a, b))
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 200);
            (i, r.json::<serde_json::Value>().await.unwrap())
        }));
    }
    use base64::Engine as _;
    for t in tasks {
        let (i, v) = t.await.unwrap();
        let frames = v["frames"].as_array().unwrap();
        assert_eq!(frames.len(), 3);
        for (k, f) in frames.iter().enumerate() {
            let png = base64::engine::general_purpose::STANDARD
                .decode(f["png_base64"].as_str().unwrap())
                .unwrap();
            let (_, _, rgb) = decode_rgb8(&png);
            assert!(
                max_u8_diff(&rgb, &want[i % 2][k]) <= 1,
                "request {i} frame {k}"
            );
        }
    }
    let m = client()
        .get(s.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(metric(&m, "drsc_gs_frames_total"), Some(150.0));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_disconnect_frees_queued_work() {
    use tokio::io::AsyncWriteExt;
    let s = TestServer::ready(Opts::default()).await;
    s.gate.close();
    let (a, b) = (png(32, 32, 5), png(32, 32, 6));
    let c = client();
    let (url, f) = (s.url("/v1/correct?frames=3"), form(a.clone(), b.clone()));
    let running = tokio::spawn(async move { c.post(url).multipart(f).send().await.unwrap() });
    s.gate.wait_entered(1).await;
    // A raw HTTP/1.1 upload that we abandon once it is queued.
    let boundary = "xBOUNDARYx";
    let mut body = Vec::new();
    for (name, bytes) in [("t2b", &a), ("b2t", &b)] {
        body.extend_from_slice(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{name}.png\"\r\nContent-Type: image/png\r\n\r\n").as_bytes());
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    let mut tcp = tokio::net::TcpStream::connect(s.addr).await.unwrap();
    let head = format!("POST /v1/correct?frames=3 HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\n\r\n", body.len());
    tcp.write_all(head.as_bytes()).await.unwrap();
    tcp.write_all(&body).await.unwrap();
    let e = s.engine.clone();
    wait_until(
        || e.health().queue_depth == 1,
        "the abandoned request to be queued",
    )
    .await;
    drop(tcp);
    let e = s.engine.clone();
    wait_until(
        || e.health().queue_depth == 0,
        "the queued work to be freed",
    )
    .await;
    // The batch count proves the freed job never ran: only the first batch passes the gate.
    s.gate.open();
    assert_eq!(running.await.unwrap().status(), 200);
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(s.gate.entered(), 1);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failed_worker_answers_500_is_rebuilt_and_serving_continues() {
    let opts = Opts {
        fail_batches: 1,
        ..Opts::default()
    };
    let s = TestServer::ready(opts).await;
    let (a, b) = (png(32, 32, 1), png(32, 32, 2));
    let r = client()
        .post(s.url("/v1/correct?frames=3"))
        .multipart(form(a.clone(), b.clone()))
        .send()
        .await
        .unwrap();
    let (st, code, _) = json_error(r).await;
    assert_eq!((st, code.as_str()), (500, "internal"));
    let r = client()
        .post(s.url("/v1/correct?frames=3"))
        .multipart(form(a, b))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(s.engine.health().restarts, 1);
    let m = client()
        .get(s.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(metric(&m, "drsc_worker_restarts_total"), Some(1.0));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn readiness_only_after_warm_up() {
    let hold = Gate::default();
    hold.close();
    let opts = Opts {
        hold_warmup: Some(hold.clone()),
        ..Opts::default()
    };
    let s = TestServer::start(opts).await;
    let c = client();
    let r = c.get(s.url("/v2/health/live")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let r = c.get(s.url("/v2/health/ready")).send().await.unwrap();
    assert_eq!(json_error(r).await.1, "not_ready");
    let r = c
        .post(s.url("/v1/correct"))
        .multipart(form(png(32, 32, 1), png(32, 32, 2)))
        .send()
        .await
        .unwrap();
    assert_eq!(json_error(r).await.0, 503);
    let m = c
        .get(s.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(metric(&m, "drsc_ready"), Some(0.0));
    hold.open();
    let e = s.engine.clone();
    wait_until(|| e.health().ready, "warm-up").await;
    let r = c.get(s.url("/v2/health/ready")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let m = c
        .get(s.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(metric(&m, "drsc_ready"), Some(1.0));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_finishes_work_in_flight() {
    let mut s = TestServer::ready(Opts::default()).await;
    s.gate.close();
    let (a, b) = (png(32, 32, 7), png(32, 32, 8));
    let mut tasks = Vec::new();
    for i in 0..3 {
        let (c, url, f) = (
            client(),
            s.url("/v1/correct?frames=3"),
            form(a.clone(), b.clone()),
        );
        tasks.push(tokio::spawn(async move {
            c.post(url).multipart(f).send().await.unwrap()
        }));
        if i == 0 {
            s.gate.wait_entered(1).await; // one running, two queued behind it
        }
    }
    let e = s.engine.clone();
    wait_until(|| e.health().queue_depth == 2, "queued work").await;
    s.trigger_shutdown();
    let st = s.state.clone();
    wait_until(|| st.is_shutting_down(), "shutdown to begin").await;
    // New connections are refused (or, if accepted before the listener closed, refused with 503).
    tokio::time::sleep(Duration::from_millis(100)).await;
    match client().get(s.url("/v2/health/ready")).send().await {
        Err(_) => {}
        Ok(r) => assert_eq!(r.status(), 503),
    }
    s.gate.open();
    for t in tasks {
        let r = t.await.unwrap();
        assert_eq!(r.status(), 200, "work in flight at shutdown must complete");
    }
    let h = s.handle.take().unwrap();
    tokio::time::timeout(Duration::from_secs(20), h)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert!(s.engine.health().closed);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn models_metrics_and_openapi() {
    let s = TestServer::ready(Opts::default()).await;
    let c = client();
    let v: serde_json::Value = c
        .get(s.url("/v1/models"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(v["workers"], 1);
    // The effective intra-op threads (this test server sets 1).
    assert_eq!(v["threads_per_worker"].as_u64(), Some(1));
    assert_eq!(v["model"]["source"], "deterministic");
    assert!(v["model"]["parameters"].as_i64().unwrap() > 0);
    c.post(s.url("/v1/correct?frames=3"))
        .multipart(form(png(32, 32, 1), png(32, 32, 2)))
        .send()
        .await
        .unwrap();
    let m = c
        .get(s.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    for name in [
        "drsc_http_requests_total{route=\"/v1/correct\",status=\"200\"}",
        "drsc_http_request_duration_seconds_bucket",
        "drsc_queue_depth",
        "drsc_queue_wait_seconds_count",
        "drsc_batch_size_count",
        "drsc_network_call_seconds_count",
        "drsc_gs_frames_total",
        "drsc_worker_restarts_total",
        "drsc_ready",
    ] {
        assert!(metric(&m, name).is_some(), "metric {name} missing:\n{m}");
    }
    let api: serde_json::Value = c
        .get(s.url("/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(api["openapi"].as_str().unwrap().starts_with("3."));
    assert!(api["paths"]["/v1/correct"]["post"].is_object());
    assert!(api["paths"]["/v2/health/ready"]["get"].is_object());
    let page = c
        .get(s.url("/"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(page.contains("id=\"t2b\"") && page.contains("/app.js"));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_of_different_requests_share_a_batch_and_split_back_correctly() {
    let mut opts = Opts::default();
    opts.engine.max_batch = 8;
    let s = TestServer::ready(opts).await;
    s.gate.close();
    // Hold the worker on a first request so that three others queue up behind it.
    let (c, url, f) = (
        client(),
        s.url("/v1/correct?frames=3"),
        form(png(32, 32, 0), png(32, 32, 1)),
    );
    let first = tokio::spawn(async move { c.post(url).multipart(f).send().await.unwrap() });
    s.gate.wait_entered(1).await;
    let inputs: Vec<(Vec<u8>, Vec<u8>)> = (0..3)
        .map(|i| (png(32, 32, 30 + i), png(32, 32, 40 + i)))
        .collect();
    let mut tasks = Vec::new();
    for (a, b) in inputs.clone() {
        let (c, url) = (client(), s.url("/v1/correct?frames=4&format=json"));
        tasks.push(tokio::spawn(async move {
            c.post(url).multipart(form(a, b)).send().await.unwrap()
        }));
    }
    let e = s.engine.clone();
    wait_until(|| e.health().queue_depth == 3, "three queued requests").await;
    s.gate.open();
    assert_eq!(first.await.unwrap().status(), 200);
    use base64::Engine as _;
    for (t, (a, b)) in tasks.into_iter().zip(&inputs) {
        let r = t.await.unwrap();
        assert_eq!(r.status(), 200);
        // 3 requests × 2 calls ran as one forward batch of 6.
        assert_eq!(r.headers()["x-drsc-batch-jobs"], "3");
        let v: serde_json::Value = r.json().await.unwrap();
        let want = expected_frames(a, b, &Schedule::uniform(4).unwrap());
        for (k, f) in v["frames"].as_array().unwrap().iter().enumerate() {
            let png = base64::engine::general_purpose::STANDARD
                .decode(f["png_base64"].as_str().unwrap())
                .unwrap();
            assert!(
                max_u8_diff(&decode_rgb8(&png).2, &want[k]) <= 1,
                "frame {k} went to the wrong request"
            );
        }
    }
    assert_eq!(
        s.gate.entered(),
        2,
        "one batch for the first request, one for the other three"
    );
    let m = client()
        .get(s.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(metric(&m, "drsc_batch_size_bucket{le=\"6\"}"), Some(2.0));
    assert_eq!(metric(&m, "drsc_batch_size_bucket{le=\"4\"}"), Some(1.0));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrency_limit_sheds_excess_requests_with_429() {
    let mut opts = Opts::default();
    opts.server.max_concurrent_requests = 1;
    let s = TestServer::ready(opts).await;
    s.gate.close();
    let (c, url, f) = (
        client(),
        s.url("/v1/correct?frames=3"),
        form(png(32, 32, 0), png(32, 32, 1)),
    );
    let first = tokio::spawn(async move { c.post(url).multipart(f).send().await.unwrap() });
    s.gate.wait_entered(1).await;
    let r = client()
        .post(s.url("/v1/correct?frames=3"))
        .multipart(form(png(32, 32, 0), png(32, 32, 1)))
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["retry-after"], "1");
    let (st, code, _) = json_error(r).await;
    assert_eq!((st, code.as_str()), (429, "overloaded"));
    // Other routes are not limited.
    assert_eq!(
        client()
            .get(s.url("/v2/health/live"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    s.gate.open();
    assert_eq!(first.await.unwrap().status(), 200);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn geometric_backend_serves_without_weights() {
    let s = TestServer::ready(Opts {
        geometric: true,
        ..Opts::default()
    })
    .await;
    let (w, h) = (48u32, 40u32);
    let resp = client()
        .post(s.url("/v1/correct?frames=3&format=json"))
        .multipart(form(png(w, h, 1), png(w, h, 2)))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let v: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(v["frames"].as_array().map(Vec::len), Some(3), "{v}");
    let models: serde_json::Value = client()
        .get(s.url("/v1/models"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(models["model"]["method"], "geometric", "{models}");
}

/// `bytes` (an image) re-encoded as `format`; `deep` widens 8-bit samples to 16 (`v · 257`,
/// the same value in [0, 1]).
fn reencoded(bytes: &[u8], format: image::ImageFormat, deep: bool) -> Vec<u8> {
    let img = image::load_from_memory(bytes).unwrap();
    let img = if deep {
        image::DynamicImage::ImageRgb16(img.to_rgb16())
    } else {
        img
    };
    let mut c = std::io::Cursor::new(Vec::new());
    img.write_to(&mut c, format).unwrap();
    c.into_inner()
}

/// What camera software writes (16-bit TIFF, BMP, 8-bit TIFF, WebP; the two views in
/// different formats) is corrected exactly like the same pixels as PNG.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tiff_bmp_and_webp_pairs_are_corrected_like_png() {
    use image::ImageFormat::{Bmp, Tiff, WebP};
    let s = TestServer::ready(Opts::default()).await;
    let (w, h) = (48u32, 40u32);
    let (t2b, b2t) = (png(w, h, 1), png(w, h, 2));
    let want = expected_frames(&t2b, &b2t, &Schedule::uniform(3).unwrap());
    for (fa, deep_a, fb, deep_b) in [(Tiff, true, Bmp, false), (Tiff, false, WebP, false)] {
        let (a, b) = (reencoded(&t2b, fa, deep_a), reencoded(&b2t, fb, deep_b));
        let resp = client()
            .post(s.url("/v1/correct?frames=3&format=json"))
            .multipart(form(a, b))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 200, "{fa:?} + {fb:?}");
        let v: serde_json::Value = resp.json().await.unwrap();
        let frames = v["frames"].as_array().expect("frames");
        assert_eq!(frames.len(), 3);
        for (k, f) in frames.iter().enumerate() {
            use base64::Engine;
            let png = base64::engine::general_purpose::STANDARD
                .decode(f["png_base64"].as_str().unwrap())
                .unwrap();
            let (fw, fh, rgb) = decode_rgb8(&png);
            assert_eq!((fw, fh), (w, h));
            assert!(
                max_u8_diff(&rgb, &want[k]) <= 1,
                "{fa:?} + {fb:?}: frame {k}"
            );
        }
    }
    s.stop().await;
}

/// A pair from a rig whose b2t camera is shifted by 0.8 px: the answer's `frames.json` says how
/// b2t was resampled onto t2b (measured on this pair alone: REST has no stream to pool); an
/// aligned pair's says nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_misaligned_pairs_realignment_is_in_frames_json() {
    use crate::common::scene::Scene;
    let s = geometric_server(96).await;
    let scene = Scene {
        h: 96,
        w: 96,
        v: (4.0, -1.0),
        a: [[0.0, 0.0], [0.0, 0.0]],
        seed: 44,
    };
    let rig = shifted_rig(96, 0.8);
    let png = tensor_png;
    let t2b = png(&scene.t2b());
    for (b2t, shifted) in [
        (png(&rig.simulate(&scene.b2t())), true),
        (png(&scene.b2t()), false),
    ] {
        let resp = client()
            .post(s.url("/v1/correct?frames=3&format=json"))
            .multipart(form(t2b.clone(), b2t))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 200);
        let v: serde_json::Value = resp.json().await.unwrap();
        let r = &v["realigned"];
        if shifted {
            let tx = r["tx_px"]
                .as_f64()
                .unwrap_or_else(|| panic!("not realigned: {r}"));
            assert!((tx - 0.8).abs() < 0.15, "{r}");
            assert_eq!(r["pooled"], false, "{r}");
        } else {
            assert!(r.is_null(), "an aligned pair was realigned: {r}");
        }
    }
    s.stop().await;
}

/// Successive pairs of one rig that name the same `session` pool its misalignment, as a
/// WebSocket stream's pairs do: once the pool is confident, a pair's b2t is resampled by the
/// pooled estimate (`realigned.pooled`); a pair without the session, or of another one, is
/// measured alone; a malformed session id is a 400 that names it.
#[tokio::test]
async fn a_rest_session_pools_the_rigs_misalignment_over_its_pairs() {
    use crate::common::scene::Scene;
    let s = geometric_server(96).await;
    let rig = shifted_rig(96, 0.8);
    let pair = |seed: u64| {
        let scene = Scene {
            h: 96,
            w: 96,
            v: (4.0, -1.0),
            a: [[0.0, 0.0], [0.0, 0.0]],
            seed,
        };
        (
            tensor_png(&scene.t2b()),
            tensor_png(&rig.simulate(&scene.b2t())),
        )
    };
    let post = |query: &str, (t2b, b2t): (Vec<u8>, Vec<u8>)| {
        client()
            .post(s.url(&format!("/v1/correct?frames=3&format=json{query}")))
            .multipart(form(t2b, b2t))
            .send()
    };
    let mut pooled = Vec::new();
    for seed in 50..55 {
        let resp = post("&session=rig-a", pair(seed)).await.unwrap();
        assert_eq!(resp.status(), 200);
        let v: serde_json::Value = resp.json().await.unwrap();
        let r = &v["realigned"];
        let tx = r["tx_px"]
            .as_f64()
            .unwrap_or_else(|| panic!("not realigned: {r}"));
        assert!((tx - 0.8).abs() < 0.15, "{r}");
        pooled.push(r["pooled"] == true);
    }
    assert!(!pooled[0], "the session's first pair is measured alone");
    assert!(
        pooled[3] && pooled[4],
        "the pool did not take over: {pooled:?}"
    );
    for query in ["", "&session=rig-b"] {
        let resp = post(query, pair(55)).await.unwrap();
        let v: serde_json::Value = resp.json().await.unwrap();
        assert_eq!(v["realigned"]["pooled"], false, "{query}: {v}");
    }
    let resp = post("&session=two%20words", pair(56)).await.unwrap();
    assert_eq!(resp.status(), 400);
    let v: serde_json::Value = resp.json().await.unwrap();
    assert!(
        v["error"]["message"].as_str().unwrap().contains("session"),
        "{v}"
    );
    s.stop().await;
}

/// `depth=16` answers 16-bit PNG frames (zip and json) that keep what a 16-bit source resolves
/// (a still pair: every frame is the input, to well under one 8-bit level); without it the
/// frames stay 8-bit; 8-bit previews and other depths are refused naming `depth`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn depth_16_keeps_a_sixteen_bit_pair_sixteen_bit() {
    use base64::Engine;
    let (w, h) = (48u32, 40u32);
    let s = geometric_server(48).await;
    let src = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(w, h, |x, y| {
        let v = |k: u32| (900 + x * 811 + y * 997 + k * 3001 + (x * y * 37) % 251) as u16;
        image::Rgb([v(0), v(1), v(2)])
    });
    let png16 = {
        let mut c = std::io::Cursor::new(Vec::new());
        image::DynamicImage::ImageRgb16(src.clone())
            .write_to(&mut c, image::ImageFormat::Png)
            .unwrap();
        c.into_inner()
    };
    let post = |query: &'static str| {
        client()
            .post(s.url(&format!("/v1/correct?frames=3{query}")))
            .multipart(form(png16.clone(), png16.clone()))
            .send()
    };
    let mean_err = |img: &image::DynamicImage| {
        let got = img.to_rgb16().into_raw();
        got.iter()
            .zip(src.as_raw())
            .map(|(&g, &w)| (f64::from(g) - f64::from(w)).abs())
            .sum::<f64>()
            / got.len() as f64
    };
    let resp = post("&format=json&depth=16").await.unwrap();
    assert_eq!(resp.status(), 200);
    let v: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(v["bits"], 16, "{}", v["bits"]);
    for f in v["frames"].as_array().expect("frames") {
        let png = base64::engine::general_purpose::STANDARD
            .decode(f["png_base64"].as_str().unwrap())
            .unwrap();
        let img = image::load_from_memory(&png).unwrap();
        assert_eq!(img.color(), image::ColorType::Rgb16);
        // 8 bits would be off by 64 levels of 65535 on average.
        assert!(mean_err(&img) < 4.0, "{}", mean_err(&img));
    }
    let body = post("&format=zip&depth=16")
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(body.to_vec())).unwrap();
    let manifest: serde_json::Value =
        serde_json::from_reader(zip.by_name("frames.json").unwrap()).unwrap();
    assert_eq!(manifest["bits"], 16);
    let mut png = Vec::new();
    std::io::Read::read_to_end(&mut zip.by_name("frame_001.png").unwrap(), &mut png).unwrap();
    assert_eq!(
        image::load_from_memory(&png).unwrap().color(),
        image::ColorType::Rgb16
    );
    // The default stays 8-bit, whatever the source.
    let v: serde_json::Value = post("&format=json").await.unwrap().json().await.unwrap();
    assert_eq!(v["bits"], 8);
    for query in ["&format=gif&depth=16", "&format=json&depth=12"] {
        let (status, _, message) = json_error(post(query).await.unwrap()).await;
        assert_eq!(status, 400, "{query}");
        assert!(message.contains("depth"), "{query}: {message}");
    }
    s.stop().await;
}
