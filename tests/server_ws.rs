//! WebSocket live correction (`GET /v1/stream`) over a real listener with the real engine.

use crate::common::server::*;
use drsc::client::stream::{self, Outcome, PairBytes, StreamOptions};
use drsc::engine::Infer;
use drsc::proto::v1::{self, client_message, server_message, ServerMessage};
use drsc::timing::{Names, RawTiming};
use futures_util::{SinkExt, StreamExt};
use prost::Message as _;
use std::time::Duration;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A hand-driven protocol client, for flows the library client would not produce.
struct Raw {
    ws: Ws,
}

impl Raw {
    async fn connect(url: &str) -> Self {
        let mut req = url.into_client_request().unwrap();
        req.headers_mut()
            .insert("sec-websocket-protocol", "drsc.v1".parse().unwrap());
        let (ws, resp) = tokio_tungstenite::connect_async(req).await.unwrap();
        assert_eq!(resp.headers()["sec-websocket-protocol"], "drsc.v1");
        Self { ws }
    }

    async fn send(&mut self, m: client_message::Msg) {
        let bytes = v1::ClientMessage { msg: Some(m) }.encode_to_vec();
        self.ws.send(Message::Binary(bytes.into())).await.unwrap();
    }

    async fn config(&mut self, frames: u32, window: u32, policy: v1::DropPolicy) -> v1::Ready {
        self.send(client_message::Msg::Config(v1::Config {
            timing: Some(v1::config::Timing::Frames(frames)),
            readout_us: 10.0,
            encoding: v1::Encoding::RawRgb8 as i32,
            drop_policy: policy as i32,
            window,
            ..Default::default()
        }))
        .await;
        match self.recv().await {
            server_message::Msg::Ready(r) => r,
            other => panic!("expected Ready, got {other:?}"),
        }
    }

    async fn pair(&mut self, seq: u64, t2b: Vec<u8>, b2t: Vec<u8>) {
        self.send(client_message::Msg::Pair(v1::Pair {
            seq,
            capture_ts_ns: seq as i64 * 1_000_000,
            t2b,
            b2t,
        }))
        .await;
    }

    /// The next protobuf message (pings skipped); panics after 20 s or on close.
    async fn recv(&mut self) -> server_message::Msg {
        loop {
            let m = tokio::time::timeout(Duration::from_secs(20), self.ws.next())
                .await
                .expect("no message within 20 s")
                .expect("connection closed")
                .unwrap();
            match m {
                Message::Binary(b) => {
                    return ServerMessage::decode(b.as_ref()).unwrap().msg.unwrap()
                }
                Message::Close(f) => panic!("closed: {f:?}"),
                _ => continue,
            }
        }
    }

    /// Messages until the answer of `seq` (PairDone / Error / Dropped) and its Credit.
    async fn answer(&mut self, seq: u64) -> (Vec<v1::Frame>, server_message::Msg) {
        let mut frames = Vec::new();
        loop {
            match self.recv().await {
                server_message::Msg::Frame(f) => {
                    assert_eq!(f.seq, seq, "frames arrive in pair order");
                    frames.push(f);
                }
                server_message::Msg::Credit(_) => {}
                m @ server_message::Msg::PairDone(_) => {
                    return (frames, self.credit_after(m).await)
                }
                server_message::Msg::Error(e) if e.seq == Some(seq) => {
                    return (
                        frames,
                        self.credit_after(server_message::Msg::Error(e)).await,
                    )
                }
                server_message::Msg::Dropped(d) if d.seq == seq => {
                    return (
                        frames,
                        self.credit_after(server_message::Msg::Dropped(d)).await,
                    )
                }
                other => panic!("waiting for pair {seq}: unexpected {other:?}"),
            }
        }
    }

    async fn credit_after(&mut self, m: server_message::Msg) -> server_message::Msg {
        match self.recv().await {
            server_message::Msg::Credit(c) => assert_eq!(c.credits, 1),
            other => panic!("expected a Credit after {m:?}, got {other:?}"),
        }
        m
    }

    /// Waits for the close frame; returns its code.
    async fn close_code(&mut self) -> u16 {
        loop {
            match tokio::time::timeout(Duration::from_secs(20), self.ws.next())
                .await
                .expect("close within 20 s")
            {
                Some(Ok(Message::Close(f))) => return f.map_or(0, |f| u16::from(f.code)),
                Some(Ok(_)) => continue,
                other => panic!("expected a close frame, got {other:?}"),
            }
        }
    }
}

fn done_seq(m: &server_message::Msg) -> Option<u64> {
    match m {
        server_message::Msg::PairDone(d) => Some(d.seq),
        _ => None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_come_in_order_with_absolute_timestamps() {
    let s = TestServer::ready(Opts::default()).await;
    let (w, h) = (32u32, 32u32);
    let pairs: Vec<PairBytes> = (0..24u64)
        .map(|i| PairBytes {
            seq: 100 + i,
            capture_ts_ns: 5_000_000_000 + i as i64 * 33_333_000,
            t2b: png(w, h, i as u32),
            b2t: png(w, h, i as u32 + 50),
        })
        .collect();
    let opts = StreamOptions {
        timing: RawTiming {
            frames: Some(3),
            readout_us: Some(10.0),
            ..Default::default()
        }
        .validate(Names::API)
        .unwrap(),
        encoding: v1::Encoding::Png,
        policy: v1::DropPolicy::Block,
        window: 3,
        pace: None,
        token: None,
        method: None,
        rig: None,
        sync_offset: None,
        estimate_sync_offset: false,
    };
    let r = stream::run(&s.ws_url(), pairs.clone(), &opts)
        .await
        .unwrap();
    assert_eq!(r.window, 3);
    assert!(r.errors.is_empty(), "{:?}", r.errors);
    assert_eq!(r.close_code, Some(1000));
    assert_eq!(r.pairs.len(), 24);
    let mut expected_events = Vec::new();
    for (i, p) in r.pairs.iter().enumerate() {
        let sent = &pairs[i];
        assert_eq!(p.seq, sent.seq, "pairs answered in order");
        assert!(matches!(p.outcome, Outcome::Done { .. }));
        assert_eq!(p.frames.len(), 3);
        for (k, f) in p.frames.iter().enumerate() {
            let t = k as f64 / 2.0;
            assert_eq!(f.index, k as u32);
            assert_eq!((f.width, f.height), (w, h));
            assert!((f.time - t).abs() < 1e-12);
            // capture + t · (H − 1) · readout_us, in ns
            let want = sent.capture_ts_ns + (t * 31.0 * 10.0 * 1e3).round() as i64;
            assert_eq!(f.timestamp_ns, want);
            let (fw, fh, _) = decode_rgb8(&f.image);
            assert_eq!((fw, fh), (w, h));
            expected_events.push(format!("frame:{}:{k}", sent.seq));
        }
        expected_events.push(format!("done:{}", sent.seq));
    }
    assert_eq!(r.events, expected_events);
    // Content: the first pair's middle frame equals the corrector's.
    let want = expected_frames(
        &pairs[0].t2b,
        &pairs[0].b2t,
        &drsc::infer::Schedule::uniform(3).unwrap(),
    );
    let (_, _, rgb) = decode_rgb8(&r.pairs[0].frames[1].image);
    assert!(max_u8_diff(&rgb, &want[1]) <= 1);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn block_policy_refuses_pairs_beyond_the_window() {
    let s = TestServer::ready(Opts::default()).await;
    s.gate.close();
    let mut c = Raw::connect(&s.ws_url()).await;
    let ready = c.config(3, 2, v1::DropPolicy::Block).await;
    assert_eq!(ready.window, 2);
    let (a, b) = (png(32, 32, 1), png(32, 32, 2));
    c.pair(0, a.clone(), b.clone()).await;
    c.pair(1, a.clone(), b.clone()).await;
    c.pair(2, a.clone(), b.clone()).await;
    match c.recv().await {
        server_message::Msg::Error(e) => {
            assert_eq!((e.seq, e.code.as_str()), (Some(2), "window_exceeded"))
        }
        other => panic!("expected window_exceeded, got {other:?}"),
    }
    s.gate.open();
    assert!(matches!(c.recv().await, server_message::Msg::Credit(_)));
    for seq in 0..2 {
        let (frames, m) = c.answer(seq).await;
        assert_eq!(done_seq(&m), Some(seq));
        assert_eq!(frames.len(), 3);
        assert_eq!(frames[0].image.len(), 32 * 32 * 3, "raw rgb8");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drop_oldest_discards_stale_queued_pairs_and_reports_them() {
    let s = TestServer::ready(Opts::default()).await;
    s.gate.close();
    let mut c = Raw::connect(&s.ws_url()).await;
    c.config(3, 2, v1::DropPolicy::DropOldest).await;
    let (a, b) = (png(32, 32, 1), png(32, 32, 2));
    c.pair(0, a.clone(), b.clone()).await;
    s.gate.wait_entered(1).await; // pair 0 is running
    c.pair(1, a.clone(), b.clone()).await;
    let e = s.engine.clone();
    wait_until(|| e.health().queue_depth == 1, "pair 1 queued").await;
    for seq in 2..5u64 {
        c.pair(seq, a.clone(), b.clone()).await;
        // The oldest pair not yet started (seq − 1) makes room for the new one.
        let (_, m) = c.answer(seq - 1).await;
        match m {
            server_message::Msg::Dropped(d) => assert_eq!(d.seq, seq - 1),
            other => panic!("expected Dropped({}), got {other:?}", seq - 1),
        }
    }
    s.gate.open();
    for seq in [0, 4] {
        let (frames, m) = c.answer(seq).await;
        assert_eq!(done_seq(&m), Some(seq));
        assert_eq!(frames.len(), 3);
    }
    // Only pairs 0 and 4 ran: the dropped ones were freed before a worker took them.
    assert_eq!(s.gate.entered(), 2);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_pair_mid_stream_is_reported_and_the_stream_goes_on() {
    let s = TestServer::ready(Opts::default()).await;
    let mut c = Raw::connect(&s.ws_url()).await;
    c.config(3, 4, v1::DropPolicy::Block).await;
    let good = || (png(32, 32, 1), png(32, 32, 2));
    let (a, b) = good();
    c.pair(0, a, b).await;
    assert_eq!(done_seq(&c.answer(0).await.1), Some(0));
    let cases: Vec<(u64, Vec<u8>, Vec<u8>, &str)> = vec![
        (1, png(32, 32, 1)[..60].to_vec(), png(32, 32, 2), "decode"),
        (
            2,
            b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec(),
            png(32, 32, 2),
            "unsupported_format",
        ),
        (3, png(40, 32, 1), png(40, 32, 2), "size_changed"),
        (4, png(32, 32, 1), png(40, 32, 2), "invalid_image"),
        (5, png(80, 64, 1), png(80, 64, 2), "too_large"),
    ];
    for (seq, t2b, b2t, code) in cases {
        c.pair(seq, t2b, b2t).await;
        match c.answer(seq).await.1 {
            server_message::Msg::Error(e) => assert_eq!(e.code, code, "pair {seq}: {}", e.message),
            other => panic!("pair {seq}: expected error {code}, got {other:?}"),
        }
    }
    let (a, b) = good();
    c.pair(6, a, b).await;
    let (frames, m) = c.answer(6).await;
    assert_eq!((done_seq(&m), frames.len()), (Some(6), 3));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn config_errors_subprotocol_and_idle_timeout() {
    let mut opts = Opts::default();
    opts.server.ws.idle_timeout = Duration::from_millis(300);
    let s = TestServer::ready(opts).await;
    // Without the subprotocol the upgrade is refused.
    let err = tokio_tungstenite::connect_async(s.ws_url())
        .await
        .unwrap_err();
    assert!(err.to_string().contains("400"), "{err}");
    let mut c = Raw::connect(&s.ws_url()).await;
    c.pair(0, png(32, 32, 1), png(32, 32, 2)).await;
    match c.answer(0).await.1 {
        server_message::Msg::Error(e) => assert_eq!(e.code, "no_config"),
        other => panic!("{other:?}"),
    }
    c.send(client_message::Msg::Config(v1::Config {
        timing: Some(v1::config::Timing::Frames(1)),
        ..Default::default()
    }))
    .await;
    match c.recv().await {
        server_message::Msg::Error(e) => assert_eq!((e.seq, e.code.as_str()), (None, "bad_config")),
        other => panic!("{other:?}"),
    }
    c.send(client_message::Msg::Config(v1::Config {
        timing: Some(v1::config::Timing::Fps(100.0)),
        ..Default::default()
    }))
    .await;
    match c.recv().await {
        server_message::Msg::Error(e) => {
            // Messages name the API's parameters, not the CLI's flags.
            assert!(
                e.message.contains("fps needs readout_us") && !e.message.contains("--"),
                "{}",
                e.message
            )
        }
        other => panic!("{other:?}"),
    }
    // A valid config after errors is accepted; then silence closes the session (1000).
    c.config(3, 0, v1::DropPolicy::Block).await;
    assert_eq!(c.close_code().await, 1000);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_disconnect_mid_stream_frees_its_queued_pairs() {
    let s = TestServer::ready(Opts::default()).await;
    s.gate.close();
    let mut c = Raw::connect(&s.ws_url()).await;
    c.config(3, 4, v1::DropPolicy::Block).await;
    for seq in 0..3 {
        c.pair(seq, png(32, 32, 1), png(32, 32, 2)).await;
    }
    s.gate.wait_entered(1).await;
    let e = s.engine.clone();
    wait_until(|| e.health().queue_depth == 2, "two queued pairs").await;
    drop(c);
    let (e, st) = (s.engine.clone(), s.state.clone());
    wait_until(
        || e.health().queue_depth == 0 && st.open_sessions() == 0,
        "the session to end and its queued pairs to be freed",
    )
    .await;
    s.gate.open();
    // A new session is served; the freed pairs never ran (one batch each: first + new).
    let mut c = Raw::connect(&s.ws_url()).await;
    c.config(3, 4, v1::DropPolicy::Block).await;
    c.pair(7, png(32, 32, 1), png(32, 32, 2)).await;
    assert_eq!(done_seq(&c.answer(7).await.1), Some(7));
    assert_eq!(s.gate.entered(), 2);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_outstanding_pairs_then_closes_1001() {
    let mut s = TestServer::ready(Opts::default()).await;
    s.gate.close();
    let mut c = Raw::connect(&s.ws_url()).await;
    c.config(3, 4, v1::DropPolicy::Block).await;
    c.pair(0, png(32, 32, 1), png(32, 32, 2)).await;
    c.pair(1, png(32, 32, 1), png(32, 32, 2)).await;
    s.gate.wait_entered(1).await;
    let e = s.engine.clone();
    wait_until(|| e.health().queue_depth == 1, "pair 1 queued").await;
    s.trigger_shutdown();
    let st = s.state.clone();
    wait_until(|| st.is_shutting_down(), "shutdown").await;
    s.gate.open();
    for seq in 0..2 {
        let (frames, m) = c.answer(seq).await;
        assert_eq!((done_seq(&m), frames.len()), (Some(seq), 3));
    }
    assert_eq!(c.close_code().await, 1001);
    let h = s.handle.take().unwrap();
    tokio::time::timeout(Duration::from_secs(20), h)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drop_oldest_keeps_the_newest_pair_when_every_pair_has_started() {
    let s = TestServer::ready(Opts::default()).await;
    s.gate.close();
    let before = s.gate.entered();
    let mut c = Raw::connect(&s.ws_url()).await;
    c.config(3, 1, v1::DropPolicy::DropOldest).await;
    let (a, b) = (png(32, 32, 1), png(32, 32, 2));
    c.pair(0, a.clone(), b.clone()).await;
    s.gate.wait_entered(before + 1).await; // pair 0 is running: the window is full
    c.pair(1, a.clone(), b.clone()).await; // kept as the waiting pair
    c.pair(2, a.clone(), b.clone()).await; // newer: replaces pair 1
    let (_, m) = c.answer(1).await;
    match m {
        server_message::Msg::Dropped(d) => assert_eq!(d.seq, 1),
        other => panic!("expected Dropped(1), got {other:?}"),
    }
    s.gate.open();
    for seq in [0, 2] {
        let (frames, m) = c.answer(seq).await;
        assert_eq!(done_seq(&m), Some(seq), "the newest pair is answered");
        assert_eq!(frames.len(), 3);
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_beyond_the_limit_get_503_before_the_upgrade() {
    let mut opts = Opts::default();
    opts.server.ws.max_sessions = 1;
    let s = TestServer::ready(opts).await;
    let first = Raw::connect(&s.ws_url()).await;
    let mut req = s.ws_url().into_client_request().unwrap();
    req.headers_mut()
        .insert("sec-websocket-protocol", "drsc.v1".parse().unwrap());
    match tokio_tungstenite::connect_async(req).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => {
            assert_eq!(resp.status().as_u16(), 503);
            let body: serde_json::Value =
                serde_json::from_slice(resp.body().as_deref().unwrap_or_default()).unwrap();
            assert_eq!(body["error"]["code"], "too_many_sessions");
        }
        other => panic!("expected 503, got {:?}", other.map(|_| ())),
    }
    drop(first);
    wait_until(
        || s.state.open_sessions() == 0,
        "the first session to close",
    )
    .await;
    let _again = Raw::connect(&s.ws_url()).await;
    s.stop().await;
}

/// The next protobuf message the in-memory session sent.
async fn next_msg(
    rx: &mut tokio::sync::mpsc::UnboundedReceiver<axum::extract::ws::Message>,
) -> server_message::Msg {
    use axum::extract::ws::Message as AxMessage;
    match tokio::time::timeout(Duration::from_secs(20), rx.recv()).await {
        Ok(Some(AxMessage::Binary(b))) => ServerMessage::decode(&b[..]).unwrap().msg.unwrap(),
        Ok(Some(AxMessage::Close(c))) => panic!("closed early: {c:?}"),
        other => panic!("no message: {other:?}"),
    }
}

/// The session loop over in-memory channels with the fake engine: reads go on while a pair
/// is in the engine, pairs after End are refused, answers come in order, the session closes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_loop_over_channels_with_a_fake_engine() {
    use crate::common::fake::{fake_value, FakeEngine};
    use axum::extract::ws::Message as AxMessage;
    use std::sync::Arc;
    let engine = Arc::new(FakeEngine::default());
    let state = drsc::server::AppState::new(
        engine.clone(),
        Opts::default().server,
        drsc::server::metrics::Metrics::new().unwrap(),
    );
    let (to_server, from_client) = tokio::sync::mpsc::unbounded_channel::<AxMessage>();
    let (to_client, mut from_server) = tokio::sync::mpsc::unbounded_channel::<AxMessage>();
    let stream = Box::pin(futures_util::stream::unfold(
        from_client,
        |mut rx| async move { rx.recv().await.map(|m| (Ok::<_, std::io::Error>(m), rx)) },
    ));
    let sink = Box::pin(futures_util::sink::unfold(
        to_client,
        |tx, m: AxMessage| async move {
            tx.send(m)
                .map_err(|_| std::io::Error::other("client gone"))?;
            Ok::<_, std::io::Error>(tx)
        },
    ));
    let session = tokio::spawn(drsc::server::ws::run_session(sink, stream, state));
    let send = |m: client_message::Msg| {
        let bytes = v1::ClientMessage { msg: Some(m) }.encode_to_vec();
        to_server.send(AxMessage::Binary(bytes.into())).unwrap();
    };
    let config = v1::Config {
        timing: Some(v1::config::Timing::Frames(3)),
        readout_us: 0.0,
        encoding: v1::Encoding::RawRgb8 as i32,
        drop_policy: v1::DropPolicy::Block as i32,
        window: 2,
        ..Default::default()
    };
    send(client_message::Msg::Config(config.clone()));
    assert!(matches!(
        next_msg(&mut from_server).await,
        server_message::Msg::Ready(_)
    ));
    engine.gate.close();
    send(client_message::Msg::Pair(v1::Pair {
        seq: 7,
        capture_ts_ns: 0,
        t2b: png(32, 32, 1),
        b2t: png(32, 32, 2),
    }));
    wait_until(
        || engine.submitted.load(std::sync::atomic::Ordering::SeqCst) == 1,
        "the pair to reach the engine",
    )
    .await;
    // The pair is held in the engine; the session still reads and answers.
    send(client_message::Msg::Config(config));
    match next_msg(&mut from_server).await {
        server_message::Msg::Error(e) => assert_eq!(e.code, "bad_config"),
        other => panic!("expected bad_config, got {other:?}"),
    }
    send(client_message::Msg::End(v1::End {}));
    send(client_message::Msg::Pair(v1::Pair {
        seq: 8,
        capture_ts_ns: 0,
        t2b: png(32, 32, 1),
        b2t: png(32, 32, 2),
    }));
    match next_msg(&mut from_server).await {
        server_message::Msg::Error(e) => assert_eq!((e.seq, e.code.as_str()), (Some(8), "ended")),
        other => panic!("expected ended, got {other:?}"),
    }
    assert!(matches!(
        next_msg(&mut from_server).await,
        server_message::Msg::Credit(_)
    ));
    engine.gate.open();
    for (k, t) in [0.0, 0.5, 1.0].into_iter().enumerate() {
        match next_msg(&mut from_server).await {
            server_message::Msg::Frame(f) => {
                assert_eq!((f.seq, f.index), (7, k as u32));
                assert_eq!(f.image.len(), 32 * 32 * 3);
                assert!(f.image.iter().all(|&v| v == fake_value(t)));
            }
            other => panic!("expected frame {k}, got {other:?}"),
        }
    }
    assert!(
        matches!(next_msg(&mut from_server).await, server_message::Msg::PairDone(d) if d.seq == 7)
    );
    assert!(matches!(
        next_msg(&mut from_server).await,
        server_message::Msg::Credit(_)
    ));
    match tokio::time::timeout(Duration::from_secs(20), from_server.recv()).await {
        Ok(Some(AxMessage::Close(Some(c)))) => assert_eq!(c.code, 1000),
        other => panic!("expected a close, got {other:?}"),
    }
    tokio::time::timeout(Duration::from_secs(20), session)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        engine.submitted.load(std::sync::atomic::Ordering::SeqCst),
        1
    );
}

/// A WebSocket stream from a rig whose b2t camera is shifted by 0.8 px: each pair's
/// `PairDone` says how b2t was resampled, the first from that pair alone, the later ones from
/// the misalignment pooled over the stream's pairs (and all near the true shift).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_reports_the_rig_realignment_pooled_over_its_pairs() {
    use crate::common::scene::Scene;
    let s = geometric_server(96).await;
    let rig = shifted_rig(96, 0.8);
    let png = tensor_png;
    let pairs: Vec<PairBytes> = (0..8u64)
        .map(|i| {
            let scene = Scene {
                h: 96,
                w: 96,
                v: (2.0 + i as f64, 1.0 - 0.5 * i as f64),
                a: [[0.0, 0.0], [0.0, 0.0]],
                seed: 40 + i,
            };
            PairBytes {
                seq: i,
                capture_ts_ns: i as i64 * 33_333_000,
                t2b: png(&scene.t2b()),
                b2t: png(&rig.simulate(&scene.b2t())),
            }
        })
        .collect();
    let opts = StreamOptions {
        timing: RawTiming {
            frames: Some(2),
            ..Default::default()
        }
        .validate(Names::API)
        .unwrap(),
        encoding: v1::Encoding::RawRgb8,
        policy: v1::DropPolicy::Block,
        // One pair at a time: each pair starts after the one before it is measured.
        window: 1,
        pace: None,
        token: None,
        method: None,
        rig: None,
        sync_offset: None,
        estimate_sync_offset: false,
    };
    let r = stream::run(&s.ws_url(), pairs, &opts).await.unwrap();
    assert!(r.errors.is_empty(), "{:?}", r.errors);
    let realigned: Vec<_> = r
        .pairs
        .iter()
        .map(|p| match &p.outcome {
            Outcome::Done { realigned, .. } => *realigned,
            other => panic!("pair {}: {other:?}", p.seq),
        })
        .collect();
    for (i, m) in realigned.iter().enumerate() {
        eprintln!("pair {i}: {m:?}");
        let m = m.unwrap_or_else(|| panic!("pair {i} was not realigned"));
        assert!(
            (m.tx_px - 0.8).abs() < 0.15 && m.ty_px.abs() < 0.15,
            "pair {i}: {m:?}"
        );
    }
    assert!(
        !realigned[0].unwrap().pooled,
        "the first pair had nothing to pool"
    );
    assert!(
        realigned[3..].iter().all(|m| m.unwrap().pooled),
        "later pairs did not use the stream's estimate"
    );
    s.stop().await;
}

/// The 16-bit encodings (`ENCODING_PNG16`, `ENCODING_RAW_RGB16`, big-endian) carry what REST
/// `depth=16` answers for the same 16-bit pair, sample for sample; `ENCODING_PNG` stays 8-bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_in_16_bits_gets_what_rest_depth_16_answers() {
    use base64::Engine as _;
    let (w, h) = (48u32, 40u32);
    let s = geometric_server(48).await;
    let (t2b, b2t) = (png16(w, h, 1), png16(w, h, 4));
    let v: serde_json::Value = reqwest::Client::new()
        .post(s.url("/v1/correct?frames=3&format=json&depth=16"))
        .multipart(form(t2b.clone(), b2t.clone()))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let rgb16 = |png: &[u8]| {
        let img = image::load_from_memory(png).unwrap();
        assert_eq!(img.color(), image::ColorType::Rgb16);
        img.to_rgb16().into_raw()
    };
    let want: Vec<Vec<u16>> = v["frames"]
        .as_array()
        .expect("frames")
        .iter()
        .map(|f| {
            rgb16(
                &base64::engine::general_purpose::STANDARD
                    .decode(f["png_base64"].as_str().unwrap())
                    .unwrap(),
            )
        })
        .collect();
    assert_eq!(want.len(), 3);
    assert!(
        want[1].iter().filter(|&&x| x % 257 != 0).count() > 1000,
        "the reference holds more than 8 bits"
    );
    for enc in [
        v1::Encoding::Png16,
        v1::Encoding::RawRgb16,
        v1::Encoding::Png,
    ] {
        let mut c = Raw::connect(&s.ws_url()).await;
        c.send(client_message::Msg::Config(v1::Config {
            timing: Some(v1::config::Timing::Frames(3)),
            encoding: enc as i32,
            ..Default::default()
        }))
        .await;
        assert!(matches!(c.recv().await, server_message::Msg::Ready(_)));
        c.pair(1, t2b.clone(), b2t.clone()).await;
        for (k, want) in want.iter().enumerate() {
            let server_message::Msg::Frame(f) = c.recv().await else {
                panic!("{enc:?}: expected frame {k}");
            };
            assert_eq!((f.index as usize, f.encoding), (k, enc as i32));
            match enc {
                v1::Encoding::Png16 => assert_eq!(&rgb16(&f.image), want, "{enc:?} {k}"),
                v1::Encoding::RawRgb16 => {
                    assert_eq!(f.image.len(), (w * h * 6) as usize);
                    let got: Vec<u16> = f
                        .image
                        .chunks_exact(2)
                        .map(|b| u16::from_be_bytes([b[0], b[1]]))
                        .collect();
                    assert_eq!(&got, want, "{enc:?} {k}");
                }
                _ => {
                    let img = image::load_from_memory(&f.image).unwrap();
                    assert_eq!(img.color(), image::ColorType::Rgb8, "{enc:?}");
                }
            }
        }
        assert!(matches!(c.recv().await, server_message::Msg::PairDone(_)));
    }
    s.stop().await;
}
