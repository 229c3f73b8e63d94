//! The WebSocket stream client: Config → Ready, pairs sent within the granted credits (policy
//! `block`) or paced freely (`drop-oldest`), frames collected per pair, End, close.

use crate::geometric::align_stream::Realignment;
use crate::proto::v1::{self, client_message, server_message, ClientMessage, ServerMessage};
use crate::proto::SUBPROTOCOL_V1;
use crate::timing::{FrameTimes, TimingSpec};
use crate::{Error, Result};
use futures_util::{SinkExt, StreamExt};
use prost::Message as _;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

/// One pair to send.
#[derive(Debug, Clone)]
pub struct PairBytes {
    pub seq: u64,
    pub capture_ts_ns: i64,
    pub t2b: Vec<u8>,
    pub b2t: Vec<u8>,
}

/// Stream settings.
#[derive(Debug, Clone)]
pub struct StreamOptions {
    pub timing: TimingSpec,
    pub encoding: v1::Encoding,
    pub policy: v1::DropPolicy,
    /// Window asked for (0: server default).
    pub window: u32,
    /// Pause between pairs (a live source); `None` sends as fast as credits allow.
    pub pace: Option<Duration>,
    /// API token, sent as `Authorization: Bearer` (servers with `--api-keys-file`).
    pub token: Option<String>,
    /// The server corrector by method (`geometric`, `network`, `guided`); `None`: the server's.
    pub method: Option<String>,
    /// Rig calibration: `none`, or the JSON text of a rig.json; `None`: the server's `--rig`.
    pub rig: Option<String>,
    /// The cameras' trigger offset in readouts; `None`: the rig's.
    pub sync_offset: Option<f64>,
    /// Ask the server to estimate the offset on the stream's pairs (`Config.estimate_sync_offset`).
    pub estimate_sync_offset: bool,
}

/// The server's estimate of the trigger offset on the stream's pairs (`SyncEstimate`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SyncEstimateOut {
    pub offset: f64,
    /// Whether the pairs after it were corrected with it.
    pub adopted: bool,
    pub pairs: u32,
    pub spread: f64,
    pub message: String,
}

/// A received frame.
#[derive(Debug, Clone, Serialize)]
pub struct FrameOut {
    pub index: u32,
    pub time: f64,
    pub timestamp_ns: i64,
    pub offset_us: f64,
    pub width: u32,
    pub height: u32,
    #[serde(skip)]
    pub image: Vec<u8>,
}

/// How one pair ended.
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(rename_all = "snake_case", tag = "outcome")]
pub enum Outcome {
    Done {
        engine_ms: f64,
        /// The trigger offset the pair was corrected with (readouts).
        sync_offset: f64,
        /// How the server resampled the pair's b2t image onto t2b (a misaligned rig).
        #[serde(skip_serializing_if = "Option::is_none")]
        realigned: Option<Realignment>,
    },
    Dropped {
        reason: String,
    },
    Error {
        code: String,
        message: String,
    },
}

/// Everything about one pair.
#[derive(Debug, Clone, Serialize)]
pub struct PairResult {
    pub seq: u64,
    #[serde(flatten)]
    pub outcome: Outcome,
    pub frames: Vec<FrameOut>,
    /// Sent → answered, ms.
    pub latency_ms: f64,
}

/// The whole stream.
#[derive(Debug, Clone, Serialize)]
pub struct StreamReport {
    pub window: u32,
    /// The trigger offset the server corrects the stream's pairs with (readouts; Ready).
    pub sync_offset: f64,
    /// The server's estimate of it on the stream's pairs, when one was asked for and made.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sync_estimate: Option<SyncEstimateOut>,
    /// Pairs in the order their answers completed.
    pub pairs: Vec<PairResult>,
    /// Connection-level errors (no seq).
    pub errors: Vec<String>,
    /// Every message kind in arrival order, for ordering checks (`frame:seq:index`,
    /// `done:seq`, `dropped:seq`, `error:seq`).
    #[serde(skip)]
    pub events: Vec<String>,
    pub close_code: Option<u16>,
    pub wall_s: f64,
}

fn encode(m: client_message::Msg) -> Message {
    Message::Binary(ClientMessage { msg: Some(m) }.encode_to_vec().into())
}

/// Streams `pairs` to `url` (`ws://host:port/v1/stream`) and collects every answer.
///
/// # Errors
/// Connection failures, protocol violations by the server, a refused config.
pub async fn run(url: &str, pairs: Vec<PairBytes>, opts: &StreamOptions) -> Result<StreamReport> {
    run_source(url, pairs.into_iter().map(Ok), opts, true, |_| Ok(())).await
}

/// Streams the pairs `source` yields (read only when a pair may be sent, so a source that
/// decodes video holds one pair at a time) and hands every answered pair to `on_pair` as it
/// completes. With `keep_frames` false the report keeps each pair's outcome but not its
/// frames (flat memory for any length).
///
/// # Errors
/// As [`run`], plus the source's and `on_pair`'s errors (which end the stream).
pub async fn run_source(
    url: &str,
    source: impl Iterator<Item = Result<PairBytes>>,
    opts: &StreamOptions,
    keep_frames: bool,
    mut on_pair: impl FnMut(&PairResult) -> Result<()>,
) -> Result<StreamReport> {
    let net =
        |e: tokio_tungstenite::tungstenite::Error| Error::InvalidArgument(format!("{url}: {e}"));
    let mut req = url.into_client_request().map_err(net)?;
    req.headers_mut().insert(
        "sec-websocket-protocol",
        SUBPROTOCOL_V1
            .parse()
            .map_err(|_| Error::InvalidArgument("subprotocol".into()))?,
    );
    if let Some(token) = &opts.token {
        let v = format!("Bearer {token}").parse().map_err(|_| {
            Error::InvalidArgument("the API token is not a valid header value".into())
        })?;
        req.headers_mut().insert("authorization", v);
    }
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await.map_err(net)?;
    let t0 = Instant::now();
    let t = &opts.timing;
    let timing = Some(match t.frames() {
        FrameTimes::Times(times) => v1::config::Timing::Times(v1::Times {
            times: times.clone(),
        }),
        FrameTimes::Fps(fps) => v1::config::Timing::Fps(*fps),
        FrameTimes::Uniform(n) => v1::config::Timing::Frames(*n as u32),
    });
    ws.send(encode(client_message::Msg::Config(v1::Config {
        timing,
        readout_us: t.readout_us().unwrap_or(0.0),
        encoding: opts.encoding as i32,
        drop_policy: opts.policy as i32,
        window: opts.window,
        method: opts.method.clone().unwrap_or_default(),
        rig: opts.rig.clone().unwrap_or_default(),
        sync_offset: opts.sync_offset,
        estimate_sync_offset: opts.estimate_sync_offset,
    })))
    .await
    .map_err(net)?;
    let mut report = StreamReport {
        window: 0,
        sync_offset: 0.0,
        sync_estimate: None,
        pairs: Vec::new(),
        errors: Vec::new(),
        events: Vec::new(),
        close_code: None,
        wall_s: 0.0,
    };
    // Wait for Ready.
    let mut credits: i64 = loop {
        match ws.next().await {
            Some(Ok(Message::Binary(b))) => {
                let m = ServerMessage::decode(b.as_ref())
                    .map_err(|e| Error::InvalidArgument(format!("bad server message: {e}")))?;
                match m.msg {
                    Some(server_message::Msg::Ready(r)) => {
                        report.window = r.window;
                        report.sync_offset = r.sync_offset;
                        break i64::from(r.window);
                    }
                    Some(server_message::Msg::Error(e)) => {
                        return Err(Error::InvalidArgument(format!(
                            "server refused the config: {} ({})",
                            e.message, e.code
                        )))
                    }
                    _ => continue,
                }
            }
            Some(Ok(_)) => continue,
            Some(Err(e)) => return Err(net(e)),
            None => return Err(Error::InvalidArgument("server closed before Ready".into())),
        }
    };
    let mut total = 0usize;
    let mut queue = source.peekable();
    let mut sent_at: BTreeMap<u64, Instant> = BTreeMap::new();
    let mut frames: BTreeMap<u64, Vec<FrameOut>> = BTreeMap::new();
    let mut answered = 0usize;
    let mut ended = false;
    let mut next_send = tokio::time::Instant::now();
    // The event log is for ordering checks on short streams; long (video) streams skip it.
    let event = |report: &mut StreamReport, e: String| {
        if keep_frames {
            report.events.push(e);
        }
    };
    loop {
        let may_send = !ended
            && (opts.policy == v1::DropPolicy::DropOldest || credits > 0)
            && queue.peek().is_some();
        if !ended && queue.peek().is_none() {
            ws.send(encode(client_message::Msg::End(v1::End {})))
                .await
                .map_err(net)?;
            ended = true;
        }
        tokio::select! {
            _ = tokio::time::sleep_until(next_send), if may_send => {
                if let Some(p) = queue.next() {
                    let p = p?;
                    total += 1;
                    sent_at.insert(p.seq, Instant::now());
                    credits -= 1;
                    ws.send(encode(client_message::Msg::Pair(v1::Pair {
                        seq: p.seq,
                        capture_ts_ns: p.capture_ts_ns,
                        t2b: p.t2b,
                        b2t: p.b2t,
                    })))
                    .await
                    .map_err(net)?;
                    next_send = tokio::time::Instant::now() + opts.pace.unwrap_or_default();
                }
            }
            m = ws.next() => {
                let msg = match m {
                    None => break,
                    Some(Err(e)) => return Err(net(e)),
                    Some(Ok(Message::Close(f))) => {
                        report.close_code = f.map(|f| u16::from(f.code));
                        break;
                    }
                    Some(Ok(Message::Binary(b))) => ServerMessage::decode(b.as_ref())
                        .map_err(|e| Error::InvalidArgument(format!("bad server message: {e}")))?,
                    Some(Ok(_)) => continue,
                };
                let latency = |seq: u64, sent_at: &mut BTreeMap<u64, Instant>| {
                    sent_at.remove(&seq).map_or(0.0, |t| t.elapsed().as_secs_f64() * 1e3)
                };
                let mut done = |r: PairResult, report: &mut StreamReport| -> Result<()> {
                    on_pair(&r)?;
                    let r = if keep_frames { r } else { PairResult { frames: vec![], ..r } };
                    report.pairs.push(r);
                    Ok(())
                };
                match msg.msg {
                    Some(server_message::Msg::Frame(f)) => {
                        event(&mut report, format!("frame:{}:{}", f.seq, f.index));
                        frames.entry(f.seq).or_default().push(FrameOut {
                            index: f.index,
                            time: f.time,
                            timestamp_ns: f.timestamp_ns,
                            offset_us: f.offset_us,
                            width: f.width,
                            height: f.height,
                            image: f.image,
                        });
                    }
                    Some(server_message::Msg::PairDone(d)) => {
                        event(&mut report, format!("done:{}", d.seq));
                        answered += 1;
                        done(PairResult {
                            seq: d.seq,
                            outcome: Outcome::Done {
                                engine_ms: d.engine_ms,
                                sync_offset: d.sync_offset,
                                realigned: d.realigned.map(|r| Realignment {
                                    tx_px: r.tx_px,
                                    ty_px: r.ty_px,
                                    scale: r.scale,
                                    rotation_deg: r.rotation_deg,
                                    pooled: r.pooled,
                                }),
                            },
                            frames: frames.remove(&d.seq).unwrap_or_default(),
                            latency_ms: latency(d.seq, &mut sent_at),
                        }, &mut report)?;
                    }
                    Some(server_message::Msg::Dropped(d)) => {
                        event(&mut report, format!("dropped:{}", d.seq));
                        answered += 1;
                        done(PairResult {
                            seq: d.seq,
                            outcome: Outcome::Dropped { reason: d.reason },
                            frames: vec![],
                            latency_ms: latency(d.seq, &mut sent_at),
                        }, &mut report)?;
                    }
                    Some(server_message::Msg::Error(e)) => match e.seq {
                        Some(seq) => {
                            event(&mut report, format!("error:{seq}"));
                            answered += 1;
                            done(PairResult {
                                seq,
                                outcome: Outcome::Error { code: e.code, message: e.message },
                                frames: frames.remove(&seq).unwrap_or_default(),
                                latency_ms: latency(seq, &mut sent_at),
                            }, &mut report)?;
                        }
                        None => report.errors.push(format!("{}: {}", e.code, e.message)),
                    },
                    Some(server_message::Msg::Credit(c)) => credits += i64::from(c.credits),
                    Some(server_message::Msg::SyncEstimate(e)) => {
                        event(&mut report, "sync_estimate".into());
                        report.sync_estimate = Some(SyncEstimateOut {
                            offset: e.offset,
                            adopted: e.adopted,
                            pairs: e.pairs,
                            spread: e.spread,
                            message: e.message,
                        });
                    }
                    Some(server_message::Msg::Ready(_)) | None => {}
                }
            }
        }
    }
    if answered < total {
        report.errors.push(format!(
            "{} of {total} pairs got no answer before the connection closed",
            total - answered
        ));
    }
    report.wall_s = t0.elapsed().as_secs_f64();
    Ok(report)
}
