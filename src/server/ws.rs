//! `GET /v1/stream`: live correction over WebSocket (subprotocol `drsc.v1`, binary protobuf
//! messages of [`crate::proto::v1`]).
//!
//! A session: Config → Ready; then pairs in, frames out in pair order, each pair closed by
//! PairDone (or an Error with its seq, or Dropped) and one Credit. Pairs go through the same
//! admission as REST requests ([`super::admit`]). At most `window` pairs are in flight: policy
//! `block` refuses a pair beyond it (`window_exceeded`); `drop-oldest` discards the oldest
//! pair no worker has started, and when every pair in flight has started it keeps the new
//! pair as the one waiting pair (a newer one replaces it, reported Dropped): a live stream
//! always keeps its newest pair. After `End`, new pairs are refused (`ended`). Per-pair
//! errors keep the session open.
//!
//! Reading, the work on pairs and writing run apart: a writer sends queued messages while
//! the reader keeps reading, pinging and admitting, and pairs decode, wait for the engine and
//! encode concurrently (answered in pair order). Bounds: `--max-ws-sessions` server-wide (503
//! before the upgrade beyond it), `--ws-max-session-mb` per session (encoded pairs not yet
//! answered plus encoded frames not yet sent; a pair beyond it gets `overloaded`, and finished
//! pairs wait to be encoded while the client is not reading), and the server-wide pixel
//! budget.
//!
//! Keepalive: pongs (and any message) prove the peer alive; a peer silent for two and a half
//! ping intervals is dropped. The idle timeout counts application messages only: a session
//! silent for `idle_timeout` with nothing in flight is closed (1000). On shutdown, outstanding
//! pairs are finished, new ones refused, and the socket closed with 1001.

use super::admit::{admit, Admitted, PixelPermit, Submission};
use super::encode::EncodeResult;
use super::options::{parse_method, resolve_sync_offset, sync_offset_in_range, RigChoice};
use super::sync_probe::SyncProbe;
use super::{ApiError, AppState};
use crate::engine::{EngineError, Output};
use crate::geometric::RigTracker;
use crate::imageio::Depth;
use crate::proto::v1::{self, client_message, config, server_message, ServerMessage};
use crate::proto::SUBPROTOCOL_V1;
use crate::rig::Rig;
use crate::timing::{Names, RawTiming, TimingSpec};
use axum::body::Bytes;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use futures_util::future::BoxFuture;
use futures_util::{Sink, SinkExt, Stream, StreamExt};
use prost::Message as _;
use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;
use tokio::sync::{mpsc, Notify};
use tokio::task::JoinHandle;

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
    let Some(guard) = state.session_guard() else {
        return ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "too_many_sessions",
            format!(
                "{} WebSocket sessions are open, the most this server allows; retry later",
                state.cfg.ws.max_sessions
            ),
        )
        .with_retry_after(1)
        .into_response();
    };
    ws.on_upgrade(move |socket: WebSocket| async move {
        let _guard = guard;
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
    /// The corrector by method (`None`: the server's).
    method: Option<String>,
    rig: Option<Arc<Rig>>,
    /// The trigger offset, resolved against the rig's (once a stream's own estimate is
    /// adopted: that).
    sync_offset: f64,
    /// Estimate the offset on the stream's pairs ([`SyncProbe`]).
    estimate_sync_offset: bool,
}

/// Where a pair in flight stands.
enum Stage {
    /// Probing, decoding, submitting.
    Admitting(BoxFuture<'static, Result<Admitted, ApiError>>),
    /// In the engine (queued or running).
    Queued(Admitted),
    /// Frames ready, waiting for room in the session's byte bound to be encoded.
    Finished(Output, PixelPermit),
    /// Frames being encoded on the blocking pool.
    Encoding(JoinHandle<EncodeResult<Vec<Vec<u8>>>>, Output, PixelPermit),
    /// The answer, to send when the pairs before it are answered.
    Done(Vec<ServerMessage>),
}

/// What [`Session::poll_progress`] found a pair's stage ready for.
// A value that lives for one poll, on the stack; boxing the engine's output would cost an
// allocation per pair for nothing.
#[allow(clippy::large_enum_variant)]
enum Step {
    Admitted(Result<Admitted, ApiError>),
    Ran(Result<Output, EngineError>),
    Encode,
    Encoded(Result<EncodeResult<Vec<Vec<u8>>>, tokio::task::JoinError>),
}

/// A pair in flight.
struct Pending {
    seq: u64,
    capture_ts_ns: i64,
    /// The trigger offset it was submitted with (PairDone reports it).
    sync_offset: f64,
    /// Encoded size of the pair as received.
    bytes: usize,
    stage: Stage,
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

fn dropped(seq: u64, reason: &str) -> ServerMessage {
    ServerMessage {
        msg: Some(server_message::Msg::Dropped(v1::Dropped {
            seq,
            reason: reason.into(),
        })),
    }
}

/// A pair's refusal: the error (same code and message as REST) and its credit.
fn refusal(seq: u64, e: &ApiError) -> Vec<ServerMessage> {
    vec![err_msg(Some(seq), e.code, e.message.clone()), credit()]
}

/// Messages to the writer, with the bytes the session counts for them.
struct Outbox {
    tx: mpsc::UnboundedSender<(Message, usize)>,
    queued: Arc<AtomicUsize>,
    sent: Arc<Notify>,
}

impl Outbox {
    /// Queues a message; false once the writer is gone.
    fn send(&self, m: &ServerMessage) -> bool {
        let b = m.encode_to_vec();
        let n = b.len();
        self.queued.fetch_add(n, Ordering::SeqCst);
        self.tx.send((Message::Binary(b.into()), n)).is_ok()
    }

    fn control(&self, m: Message) -> bool {
        self.tx.send((m, 0)).is_ok()
    }

    /// Encoded bytes queued and not yet written.
    fn queued(&self) -> usize {
        self.queued.load(Ordering::SeqCst)
    }
}

/// Sends what the session queues until it stops (after a Close) or the peer is gone.
async fn write_loop<S>(
    mut sink: S,
    mut rx: mpsc::UnboundedReceiver<(Message, usize)>,
    queued: Arc<AtomicUsize>,
    sent: Arc<Notify>,
) where
    S: Sink<Message> + Unpin,
{
    while let Some((m, n)) = rx.recv().await {
        let close = matches!(m, Message::Close(_));
        let ok = sink.send(m).await.is_ok();
        queued.fetch_sub(n, Ordering::SeqCst);
        sent.notify_waiters();
        if !ok || close {
            break;
        }
    }
    let _ = sink.close().await;
}

struct Session {
    state: AppState,
    cfg: Option<StreamConfig>,
    /// `(W, H)` of the first pair: the stream keeps it.
    size: Option<(usize, usize)>,
    outstanding: VecDeque<Pending>,
    /// drop-oldest: the newest pair, held while every pair in flight has started.
    waiting: Option<v1::Pair>,
    out: Outbox,
    /// The rig's misalignment pooled over the stream's corrected pairs (one rig per stream).
    rig: RigTracker,
    /// The trigger offset's estimate on the stream's pairs (`Config.estimate_sync_offset`).
    sync: Option<SyncProbe>,
}

/// Runs one session until the client leaves, ends, idles out, or the server shuts down.
/// Generic over the socket halves so tests can drive it with channels.
pub async fn run_session<S, R, E>(sink: S, stream: R, state: AppState)
where
    S: Sink<Message> + Unpin,
    R: Stream<Item = Result<Message, E>> + Unpin,
    E: std::fmt::Display,
{
    let (tx, rx) = mpsc::unbounded_channel();
    let queued = Arc::new(AtomicUsize::new(0));
    let sent = Arc::new(Notify::new());
    let linger = state.cfg.drain_timeout;
    let writer = write_loop(sink, rx, Arc::clone(&queued), Arc::clone(&sent));
    let out = Outbox { tx, queued, sent };
    let reader = read_loop(stream, state, out);
    tokio::pin!(writer, reader);
    tokio::select! {
        // The session ended: let the writer send what is queued (the Close last).
        _ = &mut reader => {
            let _ = tokio::time::timeout(linger, writer).await;
        }
        // The peer is gone: dropping the reader drops its tickets, freeing queued work.
        _ = &mut writer => {}
    }
}

async fn read_loop<R, E>(mut stream: R, state: AppState, out: Outbox)
where
    R: Stream<Item = Result<Message, E>> + Unpin,
    E: std::fmt::Display,
{
    let ws = state.cfg.ws;
    let mut shutdown = state.shutdown_signal();
    let sent = Arc::clone(&out.sent);
    let mut s = Session {
        state,
        cfg: None,
        size: None,
        outstanding: VecDeque::new(),
        waiting: None,
        out,
        rig: RigTracker::new(),
        sync: None,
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
        if !s.flush() {
            return;
        }
        if let Some((code, reason)) = closing {
            // The client ended (or idled out): it hears what its pairs told of the trigger
            // offset before the Close. A server shutting down does not wait for that.
            let ended = code == CLOSE_NORMAL;
            if let Some(p) = s.sync.as_mut().filter(|_| ended) {
                p.finish();
            }
            let probing = ended && s.sync.as_ref().is_some_and(SyncProbe::pending);
            if s.outstanding.is_empty() && s.waiting.is_none() && !probing {
                let frame = CloseFrame {
                    code,
                    reason: reason.into(),
                };
                s.out.control(Message::Close(Some(frame)));
                return;
            }
        }
        let probing = s.sync.as_ref().is_some_and(SyncProbe::pending);
        let idle = s.outstanding.is_empty() && s.waiting.is_none() && !probing;
        let idle_at = tokio::time::Instant::from_std(last_active + ws.idle_timeout);
        let blocked = s.blocked_on_writer();
        let room = sent.notified();
        tokio::select! {
            biased;
            _ = std::future::poll_fn(|cx| s.poll_progress(cx)), if !s.outstanding.is_empty() || probing => {}
            _ = room, if blocked => {}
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
                            s.on_message(&b, &mut closing);
                        }
                        Message::Text(_) => {
                            s.out.send(&err_msg(None, "bad_message",
                                "send binary protobuf messages (drsc.v1 ClientMessage)"));
                        }
                        Message::Close(_) => return,
                        Message::Ping(_) | Message::Pong(_) => {}
                    }
                }
            },
            r = shutdown.changed(), if closing.is_none() => {
                let _ = r;
                closing = Some((CLOSE_GOING_AWAY, "server shutting down"));
            }
            _ = ping.tick() => {
                // A peer that answered none of the last two pings is gone.
                if last_heard.elapsed() > 2 * ws.ping_interval + ws.ping_interval / 2 {
                    tracing::info!("websocket peer stopped answering pings; ending session");
                    return;
                }
                if !s.out.control(Message::Ping(Default::default())) {
                    return;
                }
            }
            _ = tokio::time::sleep_until(idle_at), if idle && closing.is_none() => {
                closing = Some((CLOSE_NORMAL, "idle timeout"));
            }
        }
    }
}

impl Session {
    /// Bytes the session holds: pairs in flight (and the waiting one) plus unsent frames.
    fn held_bytes(&self) -> usize {
        let pairs: usize = self.outstanding.iter().map(|p| p.bytes).sum();
        let waiting = self
            .waiting
            .as_ref()
            .map_or(0, |p| p.t2b.len() + p.b2t.len());
        pairs + waiting + self.out.queued()
    }

    /// Whether a finished pair waits for the writer to make room.
    fn blocked_on_writer(&self) -> bool {
        self.outstanding
            .iter()
            .any(|p| matches!(p.stage, Stage::Finished(..)))
            && self.out.queued() >= self.state.cfg.ws.max_session_bytes
    }

    /// Sends the answers of the leading finished pairs, then admits the waiting pair if the
    /// window has room. False once the writer is gone.
    fn flush(&mut self) -> bool {
        while matches!(
            self.outstanding.front(),
            Some(Pending {
                stage: Stage::Done(_),
                ..
            })
        ) {
            let Some(p) = self.outstanding.pop_front() else {
                break;
            };
            if let Stage::Done(msgs) = p.stage {
                for m in &msgs {
                    if !self.out.send(m) {
                        return false;
                    }
                }
            }
        }
        let window = self.cfg.as_ref().map_or(0, |c| c.window as usize);
        if self.outstanding.len() < window {
            if let Some(p) = self.waiting.take() {
                self.start(p);
            }
        }
        true
    }

    /// Advances every pair as far as it can go; ready when any moved.
    fn poll_progress(&mut self, cx: &mut Context<'_>) -> Poll<()> {
        let estimated = self.poll_sync(cx);
        let room = self.out.queued() < self.state.cfg.ws.max_session_bytes;
        let cfg = self.cfg.as_ref();
        let encoding = cfg.map_or(v1::Encoding::Png, |c| c.encoding);
        let mut moved = false;
        let rig = &mut self.rig;
        // Only pairs corrected with the stream's current offset measure its rig.
        let offset = cfg.map(|c| c.sync_offset);
        for p in self.outstanding.iter_mut() {
            loop {
                let step = match &mut p.stage {
                    Stage::Admitting(f) => match f.as_mut().poll(cx) {
                        Poll::Ready(r) => Step::Admitted(r),
                        Poll::Pending => break,
                    },
                    Stage::Queued(a) => match Pin::new(&mut a.ticket).poll(cx) {
                        Poll::Ready(r) => Step::Ran(r),
                        Poll::Pending => break,
                    },
                    Stage::Finished(..) if room => Step::Encode,
                    Stage::Encoding(job, ..) => match Pin::new(job).poll(cx) {
                        Poll::Ready(r) => Step::Encoded(r),
                        Poll::Pending => break,
                    },
                    Stage::Finished(..) | Stage::Done(_) => break,
                };
                let old = std::mem::replace(&mut p.stage, Stage::Done(vec![]));
                p.stage = match (old, step) {
                    (_, Step::Admitted(Ok(a))) => Stage::Queued(a),
                    (_, Step::Admitted(Err(e))) => Stage::Done(refusal(p.seq, &e)),
                    (Stage::Queued(a), Step::Ran(Ok(o))) => {
                        if offset == Some(p.sync_offset) {
                            rig.record(&o.rig);
                        }
                        Stage::Finished(o, a.permit)
                    }
                    (_, Step::Ran(Err(e))) => Stage::Done(refusal(p.seq, &ApiError::from(e))),
                    (Stage::Finished(mut o, permit), Step::Encode) => {
                        let (frames, w, h) = (std::mem::take(&mut o.frames), o.width, o.height);
                        let job = tokio::task::spawn_blocking(move || {
                            encode_frames(frames, w, h, encoding)
                        });
                        Stage::Encoding(job, o, permit)
                    }
                    (Stage::Encoding(_, o, permit), Step::Encoded(r)) => {
                        let msgs = match r {
                            Ok(Ok(images)) => answer(p, &o, images, cfg),
                            Ok(Err(e)) => refusal(p.seq, &ApiError::from(e)),
                            Err(e) => refusal(
                                p.seq,
                                &ApiError::internal(format!("encoding stopped: {e}")),
                            ),
                        };
                        // Encoded: the pair's pixels leave the budget.
                        drop(permit);
                        Stage::Done(msgs)
                    }
                    (other, _) => other,
                };
                moved = true;
            }
        }
        let front_done = matches!(
            self.outstanding.front(),
            Some(Pending {
                stage: Stage::Done(_),
                ..
            })
        );
        if moved || front_done || estimated {
            Poll::Ready(())
        } else {
            Poll::Pending
        }
    }

    /// Sends the trigger offset's estimate once it is made, and adopts it for the pairs that
    /// start from now on where it is confident. True when it was sent.
    fn poll_sync(&mut self, cx: &mut Context<'_>) -> bool {
        let Some(probe) = self.sync.as_mut() else {
            return false;
        };
        let Poll::Ready(o) = probe.poll_outcome(cx) else {
            return false;
        };
        match (o.adopted, o.offset, self.cfg.as_mut()) {
            (true, Some(d), Some(cfg)) => {
                tracing::info!(
                    offset = d,
                    pairs = o.pairs,
                    spread = o.spread,
                    "stream: {}",
                    o.message
                );
                cfg.sync_offset = d;
                // What the pairs corrected with the old offset measured of the rig: a wrong
                // offset shows at the middle rows as a misalignment that is not there.
                self.rig = RigTracker::new();
            }
            _ => tracing::warn!(pairs = o.pairs, spread = o.spread, "stream: {}", o.message),
        }
        self.out.send(&ServerMessage {
            msg: Some(server_message::Msg::SyncEstimate(v1::SyncEstimate {
                offset: o.offset.unwrap_or(0.0),
                adopted: o.adopted,
                pairs: o.pairs as u32,
                spread: o.spread,
                message: o.message,
            })),
        });
        true
    }

    fn on_message(&mut self, bytes: &[u8], closing: &mut Option<(u16, &'static str)>) {
        let msg = match v1::ClientMessage::decode(bytes) {
            Ok(m) => m,
            Err(e) => {
                self.out.send(&err_msg(
                    None,
                    "bad_message",
                    format!("not a drsc.v1 ClientMessage: {e}"),
                ));
                return;
            }
        };
        match msg.msg {
            Some(client_message::Msg::Config(c)) => {
                let m = self.on_config(c);
                self.out.send(&m);
            }
            Some(client_message::Msg::Pair(p)) => {
                for m in self.on_pair(p, *closing) {
                    self.out.send(&m);
                }
            }
            Some(client_message::Msg::End(_)) => {
                closing.get_or_insert((CLOSE_NORMAL, "end of stream"));
            }
            None => {
                self.out
                    .send(&err_msg(None, "bad_message", "empty ClientMessage"));
            }
        }
    }

    fn on_config(&mut self, c: v1::Config) -> ServerMessage {
        if self.cfg.is_some() {
            return err_msg(None, "bad_config", "the stream is already configured");
        }
        match self.validate(c) {
            Ok(cfg) => {
                let window = cfg.window;
                let served = super::rest::served_model(&self.state, cfg.method.as_deref()).ok();
                let rig = cfg.rig.is_some();
                let sync_offset = cfg.sync_offset;
                if cfg.estimate_sync_offset {
                    let budget = self.state.cfg.ws.max_session_bytes;
                    self.sync = Some(SyncProbe::new(cfg.rig.clone(), budget));
                }
                self.cfg = Some(cfg);
                let (model, method) = served
                    .map(|m| (format!("{} ({})", m.source, m.preset), m.method))
                    .unwrap_or_default();
                ServerMessage {
                    msg: Some(server_message::Msg::Ready(v1::Ready {
                        window,
                        model,
                        max_frames: self.state.cfg.limits.max_frames as u32,
                        method,
                        rig,
                        sync_offset,
                    })),
                }
            }
            Err(m) => err_msg(None, "bad_config", m),
        }
    }

    fn validate(&self, c: v1::Config) -> Result<StreamConfig, String> {
        let ws = self.state.cfg.ws;
        let mut raw = RawTiming {
            readout_us: (c.readout_us != 0.0).then_some(c.readout_us),
            ..RawTiming::default()
        };
        match c.timing {
            Some(config::Timing::Frames(n)) => raw.frames = Some(n as usize),
            Some(config::Timing::Times(t)) => raw.times = Some(t.times),
            Some(config::Timing::Fps(f)) => raw.fps = Some(f),
            None => {}
        }
        let timing = raw.validate(Names::API).map_err(|e| e.to_string())?;
        // Height-independent limits now; fps spacing is checked against the first pair.
        if !matches!(timing.frames(), crate::timing::FrameTimes::Fps(_)) {
            let n = timing.frame_count(2).map_err(|e| e.to_string())?;
            if n > self.state.cfg.limits.max_frames {
                return Err(format!(
                    "{n} frames requested; this server returns at most {} per pair",
                    self.state.cfg.limits.max_frames
                ));
            }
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
        let method = parse_method(&c.method).map_err(|e| e.message)?;
        if let Some(m) = &method {
            crate::engine::find_method(&self.state.engine.info().methods, m)
                .map_err(|e| e.to_string())?;
        }
        let rig = RigChoice::parse(&c.rig)
            .map_err(|e| e.message)?
            .resolve(self.state.cfg.rig.as_ref());
        let given = c
            .sync_offset
            .map(sync_offset_in_range)
            .transpose()
            .map_err(|e| e.message)?;
        let sync_offset = resolve_sync_offset(given, rig.as_deref());
        if sync_offset != 0.0 || c.estimate_sync_offset {
            // Refused now rather than on every pair.
            let served =
                super::rest::served_model(&self.state, method.as_deref()).map_err(|e| e.message)?;
            if !served.sync_offset {
                let what = if sync_offset != 0.0 {
                    format!("sync offset {sync_offset}")
                } else {
                    "estimate_sync_offset".to_string()
                };
                return Err(format!(
                    "{what}: the {} corrector assumes cameras that start reading together; \
                     only the geometric corrector models a trigger offset (method \"geometric\")",
                    served.method
                ));
            }
        }
        Ok(StreamConfig {
            timing,
            encoding,
            policy,
            window,
            method,
            rig,
            sync_offset,
            estimate_sync_offset: c.estimate_sync_offset,
        })
    }

    /// Takes a new pair: refuses it, holds it, makes room for it, or starts it.
    fn on_pair(&mut self, p: v1::Pair, closing: Option<(u16, &str)>) -> Vec<ServerMessage> {
        let seq = p.seq;
        let Some(cfg) = self.cfg.clone() else {
            return vec![
                err_msg(Some(seq), "no_config", "send a Config first"),
                credit(),
            ];
        };
        if let Some((code, _)) = closing {
            let (c, m) = if code == CLOSE_GOING_AWAY {
                ("shutting_down", "the server is shutting down")
            } else {
                (
                    "ended",
                    "the stream has ended (End was sent); no new pairs are taken",
                )
            };
            return vec![err_msg(Some(seq), c, m), credit()];
        }
        let bytes = p.t2b.len() + p.b2t.len();
        let max = self.state.cfg.ws.max_session_bytes;
        if self.held_bytes() + bytes > max {
            return vec![
                err_msg(
                    Some(seq),
                    "overloaded",
                    format!(
                        "this session holds {} bytes in flight; with this pair ({bytes}) it \
                         would exceed its {max} bytes; read the answers or wait for a Credit",
                        self.held_bytes()
                    ),
                ),
                credit(),
            ];
        }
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
            // drop-oldest: the oldest pair no worker has started yet makes room.
            // A pair still decoding has not started either: dropping it drops its admission.
            let victim = self
                .outstanding
                .iter_mut()
                .position(|q| match &mut q.stage {
                    Stage::Admitting(_) => true,
                    Stage::Queued(a) => a.ticket.cancel(),
                    _ => false,
                });
            match victim.and_then(|i| self.outstanding.remove(i)) {
                Some(old) => {
                    out.push(dropped(old.seq, "drop-oldest: a newer pair arrived"));
                    out.push(credit());
                }
                None => {
                    // Every pair in flight has started: keep the newest as the waiting pair.
                    if let Some(old) = self.waiting.replace(p) {
                        out.push(dropped(old.seq, "drop-oldest: a newer pair arrived"));
                        out.push(credit());
                    }
                    return out;
                }
            }
        }
        self.start(p);
        out
    }

    /// Starts admitting a pair (in the window).
    fn start(&mut self, p: v1::Pair) {
        let Some(cfg) = &self.cfg else { return };
        let state = self.state.clone();
        let bytes = p.t2b.len() + p.b2t.len();
        if self.size.is_none() {
            // The stream's size is that of its first usable pair; taken from the headers now
            // so that later pairs are checked against it while this one is still decoding.
            let max = state.cfg.limits.max_pixels;
            let probe = |b: &[u8], what| super::admit::probe(b, what, max).ok();
            if let (Some(a), Some(b)) = (probe(&p.t2b, "t2b"), probe(&p.b2t, "b2t")) {
                if a == b && crate::pair::check_size(a.1, a.0).is_ok() {
                    self.size = Some(a);
                }
            }
        }
        let (t2b, b2t): (Bytes, Bytes) = (p.t2b.into(), p.b2t.into());
        if let Some(probe) = self.sync.as_mut() {
            probe.offer(&t2b, &b2t);
        }
        let sub = Submission {
            t2b,
            b2t,
            timing: cfg.timing.clone(),
            expect_size: self.size,
            deadline: Instant::now() + state.cfg.request_timeout,
            method: cfg.method.clone(),
            rig: cfg.rig.clone(),
            rig_hint: self.rig.hint(),
            depth: depth_of(cfg.encoding),
            sync_offset: cfg.sync_offset,
        };
        let fut = async move { admit(&state, sub).await };
        let pending = Pending {
            seq: p.seq,
            capture_ts_ns: p.capture_ts_ns,
            sync_offset: cfg.sync_offset,
            bytes,
            stage: Stage::Admitting(Box::pin(fut)),
        };
        self.outstanding.push_back(pending);
    }
}

/// Bits per sample of the frames an encoding carries (the engine renders them at that depth).
fn depth_of(enc: v1::Encoding) -> Depth {
    match enc {
        v1::Encoding::Png | v1::Encoding::Jpeg | v1::Encoding::RawRgb8 => Depth::Eight,
        v1::Encoding::Png16 | v1::Encoding::RawRgb16 => Depth::Sixteen,
    }
}

/// Encodes the frames of a pair (rendered at [`depth_of`] `enc`) as the stream asked.
fn encode_frames(
    frames: Vec<Vec<u8>>,
    w: usize,
    h: usize,
    enc: v1::Encoding,
) -> EncodeResult<Vec<Vec<u8>>> {
    let depth = depth_of(enc);
    match enc {
        v1::Encoding::Png | v1::Encoding::Png16 => {
            super::encode::par_frames(&frames, |rgb| super::encode::png_frame_of(rgb, w, h, depth))
        }
        v1::Encoding::Jpeg => {
            super::encode::par_frames(&frames, |rgb| super::encode::jpeg_frame(rgb, w, h))
        }
        v1::Encoding::RawRgb8 | v1::Encoding::RawRgb16 => Ok(frames),
    }
}

/// The messages answering a corrected pair: its frames, PairDone, a Credit.
fn answer(
    p: &Pending,
    o: &Output,
    images: Vec<Vec<u8>>,
    cfg: Option<&StreamConfig>,
) -> Vec<ServerMessage> {
    let (seq, capture_ts_ns) = (p.seq, p.capture_ts_ns);
    let enc = cfg.map_or(v1::Encoding::Png, |c| c.encoding);
    let window_us = cfg.and_then(|c| c.timing.window_us(o.height));
    let n = images.len();
    let (w, h) = (o.width, o.height);
    let mut msgs: Vec<ServerMessage> = images
        .into_iter()
        .zip(&o.times)
        .enumerate()
        .map(|(i, (image, &time))| {
            let offset_us = window_us.map_or(0.0, |w| time * w);
            ServerMessage {
                msg: Some(server_message::Msg::Frame(v1::Frame {
                    seq,
                    index: i as u32,
                    time,
                    timestamp_ns: capture_ts_ns + (offset_us * 1e3).round() as i64,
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
            seq,
            frames: n as u32,
            engine_ms: o.timing.engine.as_secs_f64() * 1e3,
            realigned: o.rig.realignment().map(|r| v1::Realignment {
                tx_px: r.tx_px,
                ty_px: r.ty_px,
                scale: r.scale,
                rotation_deg: r.rotation_deg,
                pooled: r.pooled,
            }),
            sync_offset: p.sync_offset,
        })),
    });
    msgs.push(credit());
    msgs
}
