//! `GET /v1/stream`: live correction over WebSocket (subprotocol `drsc.v1`, binary protobuf
//! messages of [`crate::proto::v1`]).
//!
//! Keepalive: pongs (and any message) prove the peer alive; a peer silent for two and a half
//! ping intervals is dropped. The idle timeout counts application messages only.
//!
//! A session: Config → Ready; then pairs in, frames out in pair order, each pair closed by
//! PairDone (or an Error with its seq, or Dropped) and one Credit. At most `window` pairs are
//! outstanding: policy `block` refuses a pair beyond it (`window_exceeded`), `drop-oldest`
//! discards the oldest pair no worker has started and reports it. Per-pair errors keep the
//! session open. The server pings every `ping_interval`; a session silent for `idle_timeout`
//! with nothing in flight is closed (1000). On shutdown, outstanding pairs are finished, new
//! ones refused, and the socket closed with 1001.

use super::{ApiError, AppState};
use crate::engine::{EngineError, Job, Ticket};
use crate::imageio;
use crate::pair::check_size;
use crate::proto::v1::{self, client_message, config, server_message, ServerMessage};
use crate::proto::SUBPROTOCOL_V1;
use crate::schedule::Schedule;
use crate::timing::TimingSpec;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use futures_util::{Sink, SinkExt, Stream, StreamExt};
use prost::Message as _;
use std::collections::VecDeque;
use std::time::Instant;

pub fn routes() -> Router<AppState> {
    Router::new().route("/v1/stream", get(upgrade))
}

/// Close codes.
pub const CLOSE_NORMAL: u16 = 1000;
pub const CLOSE_GOING_AWAY: u16 = 1001;

async fn upgrade(State(state): State<AppState>, ws: WebSocketUpgrade) -> Response {
    if state.is_shutting_down() {
        return ApiError::from(EngineError::ShuttingDown).into_response();
    }
    let ws = ws
        .protocols([SUBPROTOCOL_V1])
        .max_message_size(state.cfg.limits.max_body_bytes);
    if ws.selected_protocol().is_none() {
        return ApiError::new(
            StatusCode::BAD_REQUEST,
            "bad_request",
            format!("request the WebSocket subprotocol {SUBPROTOCOL_V1}"),
        )
        .into_response();
    }
    ws.on_upgrade(move |socket: WebSocket| async move {
        let (sink, stream) = socket.split();
        run_session(sink, stream, state).await;
    })
}

/// A validated stream config.
#[derive(Debug, Clone)]
struct StreamConfig {
    timing: TimingSpec,
    encoding: v1::Encoding,
    policy: v1::DropPolicy,
    window: u32,
}

/// A pair handed to the engine, waiting for its frames.
struct Pending {
    seq: u64,
    capture_ts_ns: i64,
    ticket: Ticket,
}

fn err_msg(seq: Option<u64>, code: &str, message: impl Into<String>) -> ServerMessage {
    ServerMessage {
        msg: Some(server_message::Msg::Error(v1::Error {
            seq,
            code: code.into(),
            message: message.into(),
        })),
    }
}

fn credit() -> ServerMessage {
    ServerMessage {
        msg: Some(server_message::Msg::Credit(v1::Credit { credits: 1 })),
    }
}

fn engine_code(e: &EngineError) -> &'static str {
    match e {
        EngineError::QueueFull { .. } => "overloaded",
        EngineError::NotReady => "not_ready",
        EngineError::ShuttingDown => "shutting_down",
        EngineError::DeadlineExceeded => "timeout",
        EngineError::Cancelled => "cancelled",
        EngineError::Invalid(_) => "invalid_image",
        EngineError::WorkerFailed(_) => "internal",
    }
}

fn lib_code(e: &crate::Error) -> &'static str {
    match e {
        crate::Error::UnsupportedFormat(_) => "unsupported_format",
        crate::Error::Decode { .. } => "decode",
        crate::Error::InvalidImage(_) => "invalid_image",
        crate::Error::InvalidArgument(_) => "bad_config",
        _ => "internal",
    }
}

struct Session {
    state: AppState,
    cfg: Option<StreamConfig>,
    /// `(H, W)` of the first pair, and its schedule.
    geometry: Option<((usize, usize), Schedule)>,
    outstanding: VecDeque<Pending>,
}

/// Runs one session until the client leaves, ends, idles out, or the server shuts down.
/// Generic over the socket halves so tests can drive it with channels.
pub async fn run_session<S, R, E>(mut sink: S, mut stream: R, state: AppState)
where
    S: Sink<Message> + Unpin,
    R: Stream<Item = Result<Message, E>> + Unpin,
    E: std::fmt::Display,
{
    let _guard = state.session_guard();
    let ws = state.cfg.ws;
    let mut shutdown = state.shutdown_signal();
    let mut s = Session {
        state,
        cfg: None,
        geometry: None,
        outstanding: VecDeque::new(),
    };
    let mut ping = tokio::time::interval_at(
        tokio::time::Instant::now() + ws.ping_interval,
        ws.ping_interval,
    );
    // Application messages (idle timeout) and anything at all, pongs included (liveness).
    let mut last_active = Instant::now();
    let mut last_heard = Instant::now();
    let mut closing: Option<(u16, &'static str)> =
        (*shutdown.borrow()).then_some((CLOSE_GOING_AWAY, "server shutting down"));
    loop {
        if let Some((code, reason)) = closing {
            if s.outstanding.is_empty() {
                let frame = CloseFrame {
                    code,
                    reason: reason.into(),
                };
                let _ = sink.send(Message::Close(Some(frame))).await;
                return;
            }
        }
        let idle_at = tokio::time::Instant::from_std(last_active + ws.idle_timeout);
        let out: Vec<ServerMessage> = tokio::select! {
            biased;
            r = front(&mut s.outstanding), if !s.outstanding.is_empty() => {
                let Some(p) = s.outstanding.pop_front() else { continue };
                s.finish(p, r).await
            }
            m = stream.next() => match m {
                None => return,
                Some(Err(e)) => {
                    tracing::debug!(error = %e, "websocket read failed; ending session");
                    return;
                }
                Some(Ok(msg)) => {
                    last_heard = Instant::now();
                    match msg {
                        Message::Binary(b) => {
                            last_active = last_heard;
                            s.on_message(&b, &mut closing).await
                        }
                        Message::Text(_) => vec![err_msg(None, "bad_message",
                            "send binary protobuf messages (drsc.v1 ClientMessage)")],
                        Message::Close(_) => return,
                        Message::Ping(_) | Message::Pong(_) => vec![],
                    }
                }
            },
            r = shutdown.changed(), if closing.is_none() => {
                let _ = r;
                closing = Some((CLOSE_GOING_AWAY, "server shutting down"));
                vec![]
            }
            _ = ping.tick() => {
                // A peer that answered none of the last two pings is gone.
                if last_heard.elapsed() > 2 * ws.ping_interval + ws.ping_interval / 2 {
                    tracing::info!("websocket peer stopped answering pings; ending session");
                    return;
                }
                if sink.send(Message::Ping(Default::default())).await.is_err() {
                    return;
                }
                vec![]
            }
            _ = tokio::time::sleep_until(idle_at), if s.outstanding.is_empty() && closing.is_none() => {
                closing = Some((CLOSE_NORMAL, "idle timeout"));
                vec![]
            }
        };
        for m in out {
            if sink
                .send(Message::Binary(m.encode_to_vec().into()))
                .await
                .is_err()
            {
                // Client gone: dropping `s` drops the tickets, freeing queued work.
                return;
            }
        }
    }
}

async fn front(q: &mut VecDeque<Pending>) -> Result<crate::engine::Output, EngineError> {
    match q.front_mut() {
        Some(p) => (&mut p.ticket).await,
        None => std::future::pending().await,
    }
}

impl Session {
    async fn on_message(
        &mut self,
        bytes: &[u8],
        closing: &mut Option<(u16, &'static str)>,
    ) -> Vec<ServerMessage> {
        let msg = match v1::ClientMessage::decode(bytes) {
            Ok(m) => m,
            Err(e) => {
                return vec![err_msg(
                    None,
                    "bad_message",
                    format!("not a drsc.v1 ClientMessage: {e}"),
                )]
            }
        };
        match msg.msg {
            Some(client_message::Msg::Config(c)) => self.on_config(c),
            Some(client_message::Msg::Pair(p)) => self.on_pair(p).await,
            Some(client_message::Msg::End(_)) => {
                closing.get_or_insert((CLOSE_NORMAL, "end of stream"));
                vec![]
            }
            None => vec![err_msg(None, "bad_message", "empty ClientMessage")],
        }
    }

    fn on_config(&mut self, c: v1::Config) -> Vec<ServerMessage> {
        if self.cfg.is_some() {
            return vec![err_msg(
                None,
                "bad_config",
                "the stream is already configured",
            )];
        }
        match self.validate(c) {
            Ok(cfg) => {
                let window = cfg.window;
                self.cfg = Some(cfg);
                let model = self
                    .state
                    .engine
                    .info()
                    .model
                    .map(|m| format!("{} ({})", m.source, m.preset))
                    .unwrap_or_default();
                vec![ServerMessage {
                    msg: Some(server_message::Msg::Ready(v1::Ready {
                        window,
                        model,
                        max_frames: self.state.cfg.limits.max_frames as u32,
                    })),
                }]
            }
            Err(m) => vec![err_msg(None, "bad_config", m)],
        }
    }

    fn validate(&self, c: v1::Config) -> Result<StreamConfig, String> {
        let ws = self.state.cfg.ws;
        let readout_us = (c.readout_us != 0.0).then_some(c.readout_us);
        let mut timing = TimingSpec {
            readout_us,
            ..Default::default()
        };
        match c.timing {
            Some(config::Timing::Frames(n)) => timing.frames = Some(n as usize),
            Some(config::Timing::Times(t)) => timing.times = Some(t.times),
            Some(config::Timing::Fps(f)) => timing.fps = Some(f),
            None => {}
        }
        // Height-independent checks now; fps spacing is checked against the first pair.
        let probe_h = 1 << 12;
        let n = timing.frame_count(probe_h).map_err(|e| e.to_string())?;
        if timing.fps.is_none() && n > self.state.cfg.limits.max_frames {
            return Err(format!(
                "{n} frames requested; this server returns at most {} per pair",
                self.state.cfg.limits.max_frames
            ));
        }
        if timing.fps.is_none() {
            timing.schedule(probe_h).map_err(|e| e.to_string())?;
        }
        let encoding = v1::Encoding::try_from(c.encoding)
            .map_err(|_| format!("unknown encoding {}", c.encoding))?;
        let policy = v1::DropPolicy::try_from(c.drop_policy)
            .map_err(|_| format!("unknown drop policy {}", c.drop_policy))?;
        let window = match c.window {
            0 => ws.default_window,
            w => w.min(ws.max_window),
        }
        .max(1);
        Ok(StreamConfig {
            timing,
            encoding,
            policy,
            window,
        })
    }

    async fn on_pair(&mut self, p: v1::Pair) -> Vec<ServerMessage> {
        let seq = p.seq;
        let Some(cfg) = self.cfg.clone() else {
            return vec![
                err_msg(Some(seq), "no_config", "send a Config first"),
                credit(),
            ];
        };
        let mut out = Vec::new();
        if self.outstanding.len() >= cfg.window as usize {
            if cfg.policy == v1::DropPolicy::Block {
                return vec![
                    err_msg(
                        Some(seq),
                        "window_exceeded",
                        format!(
                            "{} pairs are in flight (window {}); wait for a Credit",
                            self.outstanding.len(),
                            cfg.window
                        ),
                    ),
                    credit(),
                ];
            }
            // drop-oldest: the oldest pair no worker has started yet.
            let victim = self.outstanding.iter_mut().position(|p| p.ticket.cancel());
            match victim.and_then(|i| self.outstanding.remove(i)) {
                Some(old) => {
                    out.push(dropped(old.seq, "drop-oldest: a newer pair arrived"));
                    out.push(credit());
                }
                None => {
                    return vec![
                        dropped(seq, "drop-oldest: every pair in flight is already running"),
                        credit(),
                    ]
                }
            }
        }
        match self.admit(&cfg, p).await {
            Ok(pending) => self.outstanding.push_back(pending),
            Err((code, message)) => {
                out.push(err_msg(Some(seq), code, message));
                out.push(credit());
            }
        }
        out
    }

    /// Decodes and checks a pair and submits it to the engine.
    async fn admit(
        &mut self,
        cfg: &StreamConfig,
        p: v1::Pair,
    ) -> Result<Pending, (&'static str, String)> {
        let limits = self.state.cfg.limits;
        let (seq, capture_ts_ns) = (p.seq, p.capture_ts_ns);
        // Header checks before decoding (format, pixel limit: no decompression bombs).
        for (bytes, what) in [(&p.t2b, "t2b"), (&p.b2t, "b2t")] {
            if let Err(e) = super::rest::probe(bytes, what, limits.max_pixels) {
                return Err((e.code, e.message));
            }
        }
        let decoded = tokio::task::spawn_blocking(move || {
            Ok::<_, crate::Error>((
                imageio::decode_pixels(&p.t2b, "t2b")?,
                imageio::decode_pixels(&p.b2t, "b2t")?,
            ))
        })
        .await
        .map_err(|e| ("internal", e.to_string()))?;
        let (t2b, b2t) = decoded.map_err(|e| (lib_code(&e), e.to_string()))?;
        let (w, h) = (t2b.width, t2b.height);
        if (b2t.width, b2t.height) != (w, h) {
            return Err((
                "invalid_image",
                format!(
                    "t2b is {w}x{h} but b2t is {}x{}: the two images of a pair must have the same size",
                    b2t.width, b2t.height
                ),
            ));
        }
        check_size(h, w).map_err(|e| ("invalid_image", e.to_string()))?;
        let schedule = match &self.geometry {
            Some((size, sched)) if *size == (h, w) => sched.clone(),
            Some((size, _)) => {
                return Err((
                    "size_changed",
                    format!(
                    "pair is {w}x{h} but the stream started at {}x{}; the size must stay the same",
                    size.1, size.0
                ),
                ))
            }
            None => {
                let n = cfg
                    .timing
                    .frame_count(h)
                    .map_err(|e| ("bad_config", e.to_string()))?;
                if n > limits.max_frames {
                    return Err((
                        "too_large",
                        format!(
                            "{n} frames per pair; this server returns at most {}",
                            limits.max_frames
                        ),
                    ));
                }
                let sched = cfg
                    .timing
                    .schedule(h)
                    .map_err(|e| ("bad_config", e.to_string()))?;
                self.geometry = Some(((h, w), sched.clone()));
                sched
            }
        };
        let deadline = Some(Instant::now() + self.state.cfg.request_timeout);
        let ticket = self
            .state
            .engine
            .submit(Job {
                t2b,
                b2t,
                schedule,
                deadline,
            })
            .map_err(|e| (engine_code(&e), e.to_string()))?;
        Ok(Pending {
            seq,
            capture_ts_ns,
            ticket,
        })
    }

    /// The messages answering a finished pair.
    async fn finish(
        &mut self,
        p: Pending,
        r: Result<crate::engine::Output, EngineError>,
    ) -> Vec<ServerMessage> {
        let out = match r {
            Ok(o) => o,
            Err(e) => {
                return vec![
                    err_msg(Some(p.seq), engine_code(&e), e.to_string()),
                    credit(),
                ]
            }
        };
        let Some(cfg) = self.cfg.clone() else {
            return vec![];
        };
        let window_us = cfg.timing.window_us(out.height);
        let engine_ms = out.timing.engine.as_secs_f64() * 1e3;
        let enc = cfg.encoding;
        let (w, h) = (out.width, out.height);
        let encoded = tokio::task::spawn_blocking(move || {
            out.frames
                .into_iter()
                .map(|rgb| match enc {
                    v1::Encoding::Png => super::encode::png_frame(&rgb, w, h),
                    v1::Encoding::Jpeg => super::encode::jpeg_frame(&rgb, w, h),
                    v1::Encoding::RawRgb8 => Ok(rgb),
                })
                .collect::<crate::Result<Vec<_>>>()
                .map(|f| (f, out.times))
        })
        .await;
        let (images, times) = match encoded {
            Ok(Ok(x)) => x,
            Ok(Err(e)) => return vec![err_msg(Some(p.seq), "internal", e.to_string()), credit()],
            Err(e) => return vec![err_msg(Some(p.seq), "internal", e.to_string()), credit()],
        };
        let n = images.len();
        let mut msgs: Vec<ServerMessage> = images
            .into_iter()
            .zip(times)
            .enumerate()
            .map(|(i, (image, time))| {
                let offset_us = window_us.map_or(0.0, |w| time * w);
                ServerMessage {
                    msg: Some(server_message::Msg::Frame(v1::Frame {
                        seq: p.seq,
                        index: i as u32,
                        time,
                        timestamp_ns: p.capture_ts_ns + (offset_us * 1e3).round() as i64,
                        offset_us,
                        width: w as u32,
                        height: h as u32,
                        encoding: enc as i32,
                        image,
                    })),
                }
            })
            .collect();
        msgs.push(ServerMessage {
            msg: Some(server_message::Msg::PairDone(v1::PairDone {
                seq: p.seq,
                frames: n as u32,
                engine_ms,
            })),
        });
        msgs.push(credit());
        msgs
    }
}

fn dropped(seq: u64, reason: &str) -> ServerMessage {
    ServerMessage {
        msg: Some(server_message::Msg::Dropped(v1::Dropped {
            seq,
            reason: reason.into(),
        })),
    }
}
