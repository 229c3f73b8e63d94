//! Per-request correction options over REST and WebSocket: `method` (a corrector the server runs
//! beside its primary one), `rig` (a calibration for b2t: the request's own, the server's
//! `--rig`, or `none`) and `sync_offset` (the cameras' trigger offset).

use crate::common::server::*;
use base64::Engine as _;
use drsc::proto::v1::{self, client_message, server_message, ClientMessage, ServerMessage};
use drsc::rig::{Distortion, Orientation, Rig};
use futures_util::{SinkExt, StreamExt};
use prost::Message as _;
use std::sync::Arc;
use std::time::Duration;
use tokio_tungstenite::tungstenite::{client::IntoClientRequest, Message};

const W: u32 = 48;
const H: u32 = 40;

fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .build()
        .unwrap()
}

fn mirror_rig() -> Rig {
    let mut rig = Rig::identity((W as usize, H as usize));
    rig.orientation = Orientation::FlipHorizontal;
    rig
}

async fn models(s: &TestServer) -> serde_json::Value {
    let r = client().get(s.url("/v1/models")).send().await.unwrap();
    r.json().await.unwrap()
}

/// One `format=json` request: its status, `x-drsc-method`, `x-drsc-rig` and decoded frames
/// (or the error body).
struct Answer {
    status: u16,
    method: String,
    rig: String,
    frames: Vec<Vec<u8>>,
    body: serde_json::Value,
}

async fn correct(s: &TestServer, fields: &[(&str, String)], t2b: &[u8], b2t: &[u8]) -> Answer {
    let mut f = form(t2b.to_vec(), b2t.to_vec());
    for (k, v) in fields {
        f = f.text(k.to_string(), v.clone());
    }
    let resp = client()
        .post(s.url("/v1/correct?frames=3&format=json"))
        .multipart(f)
        .send()
        .await
        .unwrap();
    let status = resp.status().as_u16();
    let header = |k: &str| {
        resp.headers()
            .get(k)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string()
    };
    let (method, rig) = (header("x-drsc-method"), header("x-drsc-rig"));
    let body: serde_json::Value = resp.json().await.unwrap();
    let frames = body["frames"]
        .as_array()
        .map(|fs| {
            fs.iter()
                .map(|f| {
                    let png = base64::engine::general_purpose::STANDARD
                        .decode(f["png_base64"].as_str().unwrap())
                        .unwrap();
                    decode_rgb8(&png).2
                })
                .collect()
        })
        .unwrap_or_default();
    Answer {
        status,
        method,
        rig,
        frames,
        body,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_picks_a_corrector_the_server_runs() {
    let s = TestServer::ready(Opts {
        alternative: true,
        ..Opts::default()
    })
    .await;
    let models = models(&s).await;
    let methods: Vec<&str> = models["methods"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["method"].as_str().unwrap())
        .collect();
    assert_eq!(methods, ["network", "geometric"], "{models}");
    assert_eq!(models["model"]["method"], "network");

    let (a, b) = (png(W, H, 1), png(W, H, 2));
    let primary = correct(&s, &[], &a, &b).await;
    assert_eq!((primary.status, primary.method.as_str()), (200, "network"));
    let auto = correct(&s, &[("method", "auto".into())], &a, &b).await;
    assert_eq!(auto.frames, primary.frames);
    let geo = correct(&s, &[("method", "geometric".into())], &a, &b).await;
    assert_eq!((geo.status, geo.method.as_str()), (200, "geometric"));
    assert_eq!(geo.body["model"]["method"], "geometric", "frames.json");
    // The geometric corrector's frames, not the network's: the same as running it directly.
    let pair = drsc::infer::RsPair::from_images(
        &drsc::imageio::decode(&a, "t2b").unwrap(),
        &drsc::imageio::decode(&b, "b2t").unwrap(),
    )
    .unwrap();
    let direct = drsc::infer::correct_all(
        &drsc::infer::Geometric::default(),
        &pair,
        &drsc::infer::Schedule::uniform(3).unwrap(),
    )
    .unwrap();
    let direct = drsc::engine::batching::to_rgb8(&direct, H as usize, W as usize).unwrap();
    assert_eq!(geo.frames, direct);
    assert_ne!(geo.frames, primary.frames);

    let missing = correct(&s, &[("method", "guided".into())], &a, &b).await;
    assert_eq!(missing.status, 400);
    assert_eq!(missing.body["error"]["code"], "bad_method");
    let msg = missing.body["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("guided") && msg.contains("network, geometric"),
        "{msg}"
    );
    let bad = correct(&s, &[("method", "best".into())], &a, &b).await;
    assert_eq!(bad.status, 400);
    assert!(bad.body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("\"best\""));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rig_calibration_aligns_b2t_per_request_or_server_wide() {
    let s = TestServer::ready(Opts {
        geometric: true,
        ..Opts::default()
    })
    .await;
    let (a, b) = (png(W, H, 3), png(W, H, 4));
    let raw_b = mirrored(&b);
    let rig = serde_json::to_string(&mirror_rig()).unwrap();
    let aligned = correct(&s, &[], &a, &b).await;
    assert_eq!((aligned.status, aligned.rig.as_str()), (200, "none"));
    let calibrated = correct(&s, &[("rig", rig.clone())], &a, &raw_b).await;
    assert_eq!(
        (calibrated.status, calibrated.rig.as_str()),
        (200, "applied")
    );
    assert_eq!(
        calibrated.frames, aligned.frames,
        "the rig undoes the mirror"
    );
    let uncalibrated = correct(&s, &[], &a, &raw_b).await;
    assert_ne!(uncalibrated.frames, aligned.frames);

    // A rig whose lenses differ (a lens-distortion field): the server resamples b2t through
    // the field as the library does, and the field changes the answer.
    let mut lens = mirror_rig();
    let mut field = Distortion::zero(3, 3);
    field.dx = vec![
        vec![1.5, 0.0, -1.0],
        vec![0.5, 0.0, -0.5],
        vec![1.0, 0.0, -1.5],
    ];
    field.dy = vec![
        vec![1.0, 0.8, 1.0],
        vec![0.0, 0.0, 0.0],
        vec![-1.0, -0.8, -1.0],
    ];
    lens.distortion = Some(field);
    let lens_json = serde_json::to_string(&lens).unwrap();
    let through = correct(&s, &[("rig", lens_json)], &a, &raw_b).await;
    assert_eq!((through.status, through.rig.as_str()), (200, "applied"));
    assert_ne!(through.frames, calibrated.frames, "the field was ignored");
    let raw = drsc::imageio::decode_pixels(&raw_b, "b2t").unwrap();
    let by_hand = lens.apply_pixels(&raw).unwrap();
    let drsc::imageio::Samples::U8(rgb) = by_hand.samples else {
        panic!("8-bit in, 8-bit out")
    };
    let by_hand = drsc::imageio::RgbImage::from_rgb8(by_hand.width, by_hand.height, &rgb).unwrap();
    let pre = drsc::imageio::encode_png(&by_hand).unwrap();
    let same = correct(&s, &[], &a, &pre).await;
    assert_eq!(
        through.frames, same.frames,
        "the server's field is the library's"
    );

    // A rig for another frame size, and one that is not a rig.json: 400 naming the problem.
    let other = serde_json::to_string(&Rig::identity((64, 48))).unwrap();
    let wrong = correct(&s, &[("rig", other)], &a, &raw_b).await;
    assert_eq!(wrong.status, 400);
    let msg = wrong.body["error"]["message"].as_str().unwrap();
    assert!(msg.contains("64x48") && msg.contains("48x40"), "{msg}");
    let junk = correct(&s, &[("rig", "{\"version\": 1}".into())], &a, &raw_b).await;
    assert_eq!(junk.status, 400);
    assert_eq!(junk.body["error"]["code"], "bad_rig");
    s.stop().await;

    // The server's --rig applies to every pair unless a request says rig=none.
    let mut opts = Opts {
        geometric: true,
        ..Opts::default()
    };
    opts.server.rig = Some(Arc::new(mirror_rig()));
    let s = TestServer::ready(opts).await;
    let served = correct(&s, &[], &a, &raw_b).await;
    assert_eq!(served.rig, "applied");
    assert_eq!(served.frames, aligned.frames);
    let off = correct(&s, &[("rig", "none".into())], &a, &raw_b).await;
    assert_eq!(off.rig, "none");
    assert_eq!(off.frames, uncalibrated.frames);
    let models = models(&s).await;
    assert_eq!(models["rig"]["orientation"], "flip_horizontal", "{models}");
    s.stop().await;
}

async fn ws_config(s: &TestServer, method: &str, rig: &str) -> (Option<v1::Ready>, WsConn) {
    ws_config_with(s, method, rig, None).await
}

/// A stream configured for 3 raw frames with `method`, `rig` and `sync_offset`: its Ready (or
/// `None` after a `bad_config` error).
async fn ws_config_with(
    s: &TestServer,
    method: &str,
    rig: &str,
    sync_offset: Option<f64>,
) -> (Option<v1::Ready>, WsConn) {
    let cfg = v1::Config {
        timing: Some(v1::config::Timing::Frames(3)),
        encoding: v1::Encoding::RawRgb8 as i32,
        method: method.into(),
        rig: rig.into(),
        sync_offset,
        ..Default::default()
    };
    let (ready, ws) = ws_open(s, cfg).await;
    (ready.ok(), ws)
}

/// A stream configured with `cfg`: its Ready, or the message of its `bad_config` error.
async fn ws_open(s: &TestServer, cfg: v1::Config) -> (Result<v1::Ready, String>, WsConn) {
    let mut req = s.ws_url().into_client_request().unwrap();
    req.headers_mut()
        .insert("sec-websocket-protocol", "drsc.v1".parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    let cfg = ClientMessage {
        msg: Some(client_message::Msg::Config(cfg)),
    };
    ws.send(Message::Binary(cfg.encode_to_vec().into()))
        .await
        .unwrap();
    match next(&mut ws).await.msg {
        Some(server_message::Msg::Ready(r)) => (Ok(r), ws),
        Some(server_message::Msg::Error(e)) => {
            assert_eq!(e.code, "bad_config", "{e:?}");
            (Err(e.message), ws)
        }
        other => panic!("expected Ready or Error, got {other:?}"),
    }
}

type WsConn =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn next(ws: &mut WsConn) -> ServerMessage {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(30), ws.next())
            .await
            .expect("a server message within 30 s")
            .expect("the stream is open")
            .unwrap();
        if let Message::Binary(b) = m {
            return ServerMessage::decode(b.as_ref()).unwrap();
        }
    }
}

/// Sends one pair and returns its frames (raw RGB8).
async fn ws_pair(ws: &mut WsConn, t2b: &[u8], b2t: &[u8]) -> Vec<Vec<u8>> {
    ws_pair_done(ws, 1, (t2b, b2t), &mut None).await.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_config_names_its_method_and_rig() {
    let s = TestServer::ready(Opts {
        alternative: true,
        ..Opts::default()
    })
    .await;
    let (a, b) = (png(W, H, 5), png(W, H, 6));
    let rig = serde_json::to_string(&mirror_rig()).unwrap();
    let (ready, mut plain) = ws_config(&s, "geometric", "").await;
    let ready = ready.expect("Ready");
    assert_eq!((ready.method.as_str(), ready.rig), ("geometric", false));
    let reference = ws_pair(&mut plain, &a, &b).await;
    assert_eq!(reference.len(), 3);

    let (ready, mut calibrated) = ws_config(&s, "geometric", &rig).await;
    assert!(ready.expect("Ready").rig);
    assert_eq!(ws_pair(&mut calibrated, &a, &mirrored(&b)).await, reference);

    let (ready, mut network) = ws_config(&s, "", "").await;
    assert_eq!(ready.expect("Ready").method, "network");
    assert_ne!(ws_pair(&mut network, &a, &b).await, reference);

    assert!(ws_config(&s, "guided", "").await.0.is_none(), "not served");
    assert!(ws_config(&s, "", "{}").await.0.is_none(), "not a rig.json");
    s.stop().await;
}

/// A rig file's trigger offset (`sync_offset`) reaches the geometric corrector through a
/// request's `rig`, or the request's own `sync_offset` (REST field, stream Config), which
/// overrides the rig's; frames.json and Ready report it; the network, which assumes cameras
/// that start together, answers 400 naming the corrector that models it (a stream: bad_config).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rigs_trigger_offset_reaches_the_corrector() {
    let s = TestServer::ready(Opts {
        alternative: true,
        ..Opts::default()
    })
    .await;
    let (a, b) = (png(W, H, 5), png(W, H, 6));
    let mut rig = Rig::identity((W as usize, H as usize));
    let plain = serde_json::to_string(&rig).unwrap();
    rig.sync_offset = 0.1;
    let late = serde_json::to_string(&rig).unwrap();
    let geo = |r: &str| vec![("method", "geometric".to_string()), ("rig", r.to_string())];
    let (p, l) = (
        correct(&s, &geo(&plain), &a, &b).await,
        correct(&s, &geo(&late), &a, &b).await,
    );
    assert_eq!((p.status, l.status), (200, 200), "{}", l.body);
    assert_eq!(p.body.get("sync_offset"), None);
    assert_eq!(l.body["sync_offset"], 0.1);
    assert_ne!(p.frames, l.frames, "the offset changes the frames");
    // /v1/models says which corrector models it.
    let listed = models(&s).await;
    let models_offset = |m: &str| {
        listed["methods"]
            .as_array()
            .unwrap()
            .iter()
            .find(|i| i["method"] == m)
            .map(|i| i["sync_offset"].clone())
    };
    assert_eq!(models_offset("geometric"), Some(true.into()), "{listed}");
    assert_eq!(models_offset("network"), Some(false.into()), "{listed}");
    let net = correct(&s, &[("rig", late.clone())], &a, &b).await;
    assert_eq!(net.status, 400, "{}", net.body);
    let msg = net.body["error"]["message"].as_str().unwrap();
    assert!(
        msg.contains("sync offset") && msg.contains("geometric"),
        "{msg}"
    );

    // The request's own `sync_offset` gives the same frames as the rig's, and overrides it.
    let with = |r: &str, d: &str| {
        let mut f = geo(r);
        f.push(("sync_offset", d.to_string()));
        f
    };
    let given = correct(&s, &with(&plain, "0.1"), &a, &b).await;
    assert_eq!(given.status, 200, "{}", given.body);
    assert_eq!(given.body["sync_offset"], 0.1);
    assert_eq!(given.frames, l.frames);
    let overridden = correct(&s, &with(&late, "0"), &a, &b).await;
    assert_eq!(overridden.body.get("sync_offset"), None);
    assert_eq!(overridden.frames, p.frames);
    for bad in ["0.7", "soon"] {
        let r = correct(&s, &with(&plain, bad), &a, &b).await;
        assert_eq!(r.status, 400, "{bad}: {}", r.body);
        let msg = r.body["error"]["message"].as_str().unwrap();
        assert!(
            msg.starts_with("sync_offset: ") && msg.contains(bad),
            "{msg}"
        );
    }
    let net = correct(&s, &[("sync_offset", "-0.1".into())], &a, &b).await;
    assert_eq!(net.status, 400, "{}", net.body);

    // A stream's Config carries it too: reported in Ready, the same frames as REST's; a
    // corrector that cannot model it, or an out-of-range value, is refused at Config.
    let (ready, mut ws) = ws_config_with(&s, "geometric", &plain, Some(0.1)).await;
    assert_eq!(ready.expect("Ready").sync_offset, 0.1);
    assert_eq!(ws_pair(&mut ws, &a, &b).await, l.frames);
    let (ready, mut ws) = ws_config_with(&s, "geometric", &late, None).await;
    assert_eq!(ready.expect("Ready").sync_offset, 0.1, "the rig's");
    assert_eq!(ws_pair(&mut ws, &a, &b).await, l.frames);
    let (ready, _) = ws_config_with(&s, "geometric", &late, Some(0.0)).await;
    assert_eq!(ready.expect("Ready").sync_offset, 0.0, "overridden");
    assert!(ws_config_with(&s, "", &plain, Some(0.1)).await.0.is_none());
    assert!(ws_config_with(&s, "geometric", "", Some(0.6))
        .await
        .0
        .is_none());
    s.stop().await;
}

/// A stream of 3 raw frames with `method` and `estimate_sync_offset`.
async fn ws_estimating(s: &TestServer, method: &str) -> (Result<v1::Ready, String>, WsConn) {
    let cfg = v1::Config {
        timing: Some(v1::config::Timing::Frames(3)),
        encoding: v1::Encoding::RawRgb8 as i32,
        method: method.into(),
        estimate_sync_offset: true,
        ..Default::default()
    };
    ws_open(s, cfg).await
}

/// Sends one pair and waits for its answer: (frames, PairDone), and any SyncEstimate that
/// arrived meanwhile into `estimate`.
async fn ws_pair_done(
    ws: &mut WsConn,
    seq: u64,
    (t2b, b2t): (&[u8], &[u8]),
    estimate: &mut Option<v1::SyncEstimate>,
) -> (Vec<Vec<u8>>, v1::PairDone) {
    let pair = ClientMessage {
        msg: Some(client_message::Msg::Pair(v1::Pair {
            seq,
            capture_ts_ns: 0,
            t2b: t2b.to_vec(),
            b2t: b2t.to_vec(),
        })),
    };
    ws.send(Message::Binary(pair.encode_to_vec().into()))
        .await
        .unwrap();
    let mut frames = Vec::new();
    loop {
        match next(ws).await.msg {
            Some(server_message::Msg::Frame(f)) => frames.push(f.image),
            Some(server_message::Msg::PairDone(d)) => return (frames, d),
            Some(server_message::Msg::SyncEstimate(e)) => {
                assert!(estimate.replace(e).is_none(), "a second SyncEstimate");
            }
            Some(server_message::Msg::Error(e)) => panic!("pair refused: {e:?}"),
            _ => {}
        }
    }
}

/// Sends End and reads to the Close: the SyncEstimate that arrives before it, if any.
async fn ws_end(ws: &mut WsConn, estimate: &mut Option<v1::SyncEstimate>) -> u16 {
    let end = ClientMessage {
        msg: Some(client_message::Msg::End(v1::End {})),
    };
    ws.send(Message::Binary(end.encode_to_vec().into()))
        .await
        .unwrap();
    loop {
        let m = tokio::time::timeout(Duration::from_secs(60), ws.next())
            .await
            .expect("the server closes within 60 s");
        match m {
            Some(Ok(Message::Binary(b))) => {
                if let Some(server_message::Msg::SyncEstimate(e)) =
                    ServerMessage::decode(b.as_ref()).unwrap().msg
                {
                    assert!(estimate.replace(e).is_none(), "a second SyncEstimate");
                }
            }
            Some(Ok(Message::Close(f))) => return f.map_or(0, |f| u16::from(f.code)),
            Some(Ok(_)) => {}
            other => panic!("stream ended without a Close: {other:?}"),
        }
    }
}

/// `Config.estimate_sync_offset`: on a rig whose b2t camera starts 0.1 readouts late, the
/// server estimates the offset on the stream's pairs, says so once (SyncEstimate), and corrects
/// the pairs that start after it with it, as REST does with that `sync_offset` (PairDone says
/// which offset each pair had); a static stream that cannot tell the offset gets a SyncEstimate
/// that is not adopted when it ends, and keeps 0; only the geometric corrector takes it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_estimates_its_trigger_offset_on_its_pairs() {
    let mut opts = Opts {
        alternative: true,
        ..Opts::default()
    };
    opts.server.limits.max_pixels = 128 * 128;
    opts.server.limits.max_body_bytes = 4 << 20;
    let s = TestServer::ready(opts).await;
    let d = tempfile::tempdir().unwrap();
    crate::rig_sync::synth_rig_of(d.path(), 0.1, 16);
    let mut pairs = Vec::new();
    for split in ["train", "valid", "test"] {
        let data = drsc::data::readers::open(&d.path().join("synth").join(split)).unwrap();
        for p in &data.samples {
            pairs.push((
                std::fs::read(&p.t2b).unwrap(),
                std::fs::read(&p.b2t).unwrap(),
            ));
        }
    }
    assert!(pairs.len() >= 14, "{} pairs", pairs.len());

    let (ready, mut ws) = ws_estimating(&s, "geometric").await;
    assert_eq!(ready.expect("Ready").sync_offset, 0.0);
    let mut estimate = None;
    for (i, (a, b)) in pairs.iter().enumerate().take(14) {
        let (_, done) = ws_pair_done(&mut ws, i as u64, (a, b), &mut estimate).await;
        let had = estimate
            .as_ref()
            .filter(|e| e.adopted)
            .map_or(0.0, |e| e.offset);
        // A pair started before the estimate arrived has 0; one after it, the estimate.
        assert!(
            done.sync_offset == 0.0 || done.sync_offset == had,
            "{done:?}"
        );
    }
    // The sixth kept pair (every second one) starts the first estimate: wait for it.
    let e = loop {
        if let Some(e) = estimate.clone() {
            break e;
        }
        match next(&mut ws).await.msg {
            Some(server_message::Msg::SyncEstimate(e)) => estimate = Some(e),
            Some(server_message::Msg::Credit(_)) => {}
            other => panic!("expected a SyncEstimate, got {other:?}"),
        }
    };
    assert!(e.adopted, "{e:?}");
    assert!((e.offset - 0.1).abs() < 0.03, "{e:?}");
    assert!(e.pairs >= 6 && e.spread >= 0.02, "{e:?}");
    assert!(e.message.contains("trigger offset"), "{e:?}");
    // The next pair is corrected with it, exactly as REST corrects it with that offset.
    let (a, b) = &pairs[0];
    let (frames, done) = ws_pair_done(&mut ws, 99, (a, b), &mut estimate).await;
    assert_eq!(done.sync_offset, e.offset);
    let fields = [
        ("method", "geometric".to_string()),
        ("sync_offset", e.offset.to_string()),
    ];
    let rest = correct(&s, &fields, a, b).await;
    assert_eq!(rest.status, 200, "{}", rest.body);
    assert_eq!(frames, rest.frames);
    let zero = correct(&s, &fields[..1], a, b).await;
    assert_ne!(frames, zero.frames, "the estimate changes the frames");
    assert_eq!(ws_end(&mut ws, &mut estimate).await, 1000);

    // A static scene (both views show the same image) cannot tell the offset: the stream
    // keeps 0 and hears so when it ends.
    let (ready, mut ws) = ws_estimating(&s, "geometric").await;
    assert!(ready.is_ok());
    let still = png(W, H, 5);
    let mut estimate = None;
    for seq in 0..3 {
        let (_, done) = ws_pair_done(&mut ws, seq, (&still, &still), &mut estimate).await;
        assert_eq!(done.sync_offset, 0.0);
    }
    assert_eq!(ws_end(&mut ws, &mut estimate).await, 1000);
    let e = estimate.expect("a SyncEstimate before the Close");
    assert!(!e.adopted, "{e:?}");
    assert!(
        e.message.contains("cannot tell") || e.message.contains("could not"),
        "{e:?}"
    );

    // The network assumes cameras that start together: refused at Config.
    let refused = ws_estimating(&s, "network").await.0.unwrap_err();
    assert!(
        refused.contains("estimate_sync_offset") && refused.contains("geometric"),
        "{refused}"
    );
    s.stop().await;
}
