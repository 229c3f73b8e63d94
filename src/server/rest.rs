//! `POST /v1/correct` (one pair in, GS frames out) and `GET /v1/models`.

use super::admit::{admit, Submission};
use super::encode::{self, Format};
use super::options::{parse_method, parse_sync_offset, resolve_sync_offset, RigChoice};
use super::rig_sessions::parse_session;
use super::{ApiError, AppState};
use crate::engine::{EngineError, EngineInfo};
use crate::imageio::Depth;
use crate::timing::{parse_times, FramesJson, Names, RawTiming};
use axum::error_handling::HandleErrorLayer;
use axum::extract::multipart::{Multipart, MultipartError, MultipartRejection};
use axum::extract::{Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{BoxError, Json, Router};
use serde::Serialize;
use std::time::{Duration, Instant};
use tower::ServiceBuilder;

/// Extra time the tower timeout allows beyond `--request-timeout` (the handler answers 504
/// itself at the deadline; the layer is a backstop for stuck uploads).
const BACKSTOP: Duration = Duration::from_secs(5);

pub fn routes(state: &AppState) -> Router<AppState> {
    let cfg = &state.cfg;
    let limits = ServiceBuilder::new()
        .layer(HandleErrorLayer::new(layer_error))
        .timeout(cfg.request_timeout + BACKSTOP)
        .load_shed()
        .concurrency_limit(cfg.max_concurrent_requests.max(1));
    Router::new()
        .route("/v1/correct", post(correct).route_layer(limits))
        .route("/v1/models", get(models))
}

async fn layer_error(err: BoxError) -> ApiError {
    if err.is::<tower::timeout::error::Elapsed>() {
        ApiError::new(
            StatusCode::GATEWAY_TIMEOUT,
            "timeout",
            "the request took longer than the server allows",
        )
    } else if err.is::<tower::load_shed::error::Overloaded>() {
        ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "overloaded",
            "too many requests in progress; retry later",
        )
        .with_retry_after(1)
    } else {
        ApiError::internal(err.to_string())
    }
}

/// The parameters of `POST /v1/correct`, as query parameters or form fields.
#[derive(Debug, Default, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[allow(dead_code)]
pub struct CorrectParams {
    /// N frames at times k/(N−1) (default 9).
    frames: Option<usize>,
    /// Explicit normalised times in [0, 1], comma-separated.
    times: Option<String>,
    /// Output framerate; needs readout_us.
    fps: Option<f64>,
    /// Per-row readout time in microseconds.
    readout_us: Option<f64>,
    /// zip | multipart | apng | gif | json (overrides Accept).
    format: Option<String>,
    /// auto (default: the server's corrector) | geometric | network | guided; `GET /v1/models`
    /// lists what this server runs (`methods`).
    method: Option<String>,
    /// A rig calibration: the JSON text of a `rig.json` (as a form field or a file part), or
    /// `none` to skip the server's `--rig`.
    rig: Option<String>,
    /// A session id of the client's choice (1–128 characters of `A–Z a–z 0–9 - _ . :`; pick
    /// an unguessable one, e.g. a UUID) for successive pairs of one rig: the rig's
    /// misalignment is pooled over the session's pairs, as over a WebSocket stream's
    /// (`frames.json` `realigned.pooled`). Sessions are forgotten after 15 minutes without a
    /// request.
    session: Option<String>,
    /// Bits per sample of the frame PNGs: 8 (default) or 16 (zip, multipart, json; keeps what
    /// a 16-bit PNG or TIFF source resolves; `frames.json` `bits`).
    depth: Option<u8>,
    /// The cameras' trigger offset in readouts, in [−0.5, 0.5]: b2t starts reading this long
    /// after t2b (negative: before). Overrides the rig's `sync_offset` (default: the rig's,
    /// else 0). Only the geometric corrector models it; the learned ones refuse a non-zero
    /// offset (400). `frames.json` `sync_offset` reports it.
    sync_offset: Option<f64>,
}

/// Parameters as given, before validation.
#[derive(Debug, Default)]
struct RawParams {
    timing: RawTiming,
    format: Option<String>,
    method: Option<Option<String>>,
    rig: Option<RigChoice>,
    session: Option<String>,
    depth: Option<Depth>,
    sync_offset: Option<f64>,
}

fn parse_num<T: std::str::FromStr>(name: &str, v: &str) -> Result<T, ApiError> {
    v.parse()
        .map_err(|_| ApiError::bad_request(format!("{name}: cannot parse {v:?} as a number")))
}

impl RawParams {
    fn set(&mut self, name: &str, value: &str, from_query: bool) -> Result<(), ApiError> {
        let dup = || ApiError::bad_request(format!("parameter {name} given twice"));
        let t = &mut self.timing;
        match name {
            "frames" if t.frames.is_none() => t.frames = Some(parse_num(name, value)?),
            "times" if t.times.is_none() => t.times = Some(parse_times(name, value)?),
            "fps" if t.fps.is_none() => t.fps = Some(parse_num(name, value)?),
            "readout_us" if t.readout_us.is_none() => t.readout_us = Some(parse_num(name, value)?),
            "format" if self.format.is_none() => self.format = Some(value.to_string()),
            "method" if self.method.is_none() => self.method = Some(parse_method(value)?),
            "rig" if self.rig.is_none() => self.rig = Some(RigChoice::parse(value)?),
            "session" if self.session.is_none() => self.session = Some(parse_session(value)?),
            "depth" if self.depth.is_none() => self.depth = Some(Depth::parse(value, name)?),
            "sync_offset" if self.sync_offset.is_none() => {
                self.sync_offset = Some(parse_sync_offset(value)?)
            }
            // The API token (read by the auth layer), accepted here as a query parameter only.
            "token" if from_query => {}
            n if PARAMS.contains(&n) => return Err(dup()),
            other => return Err(unknown_param(other)),
        }
        Ok(())
    }
}

/// The parameters of `POST /v1/correct` besides the image parts.
const PARAMS: [&str; 10] = [
    "frames",
    "times",
    "fps",
    "readout_us",
    "format",
    "method",
    "rig",
    "session",
    "depth",
    "sync_offset",
];

fn unknown_param(name: &str) -> ApiError {
    ApiError::bad_request(format!(
        "unknown parameter {name:?} (expected t2b, b2t, {})",
        PARAMS.join(", ")
    ))
}

fn multipart_error(e: MultipartError) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::too_large(format!("request body too large: {}", e.body_text()))
    } else {
        ApiError::bad_request(format!("malformed multipart body: {}", e.body_text()))
    }
}

/// A body that is not `multipart/form-data` (415, naming what came), or one whose
/// `Content-Type` is but has no usable boundary (400).
fn not_multipart(headers: &HeaderMap, e: MultipartRejection) -> ApiError {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned());
    match ct {
        Some(ct)
            if ct
                .trim()
                .to_ascii_lowercase()
                .starts_with("multipart/form-data") =>
        {
            ApiError::bad_request(format!("malformed multipart body: {}", e.body_text()))
        }
        other => ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!(
                "POST /v1/correct takes a multipart/form-data body with the parts t2b and b2t; \
                 got {}",
                match other {
                    Some(ct) => format!("Content-Type {ct:?}"),
                    None => "no Content-Type".to_string(),
                }
            ),
        ),
    }
}

fn ms(d: Duration) -> String {
    format!("{:.3}", d.as_secs_f64() * 1e3)
}

/// Corrects one dual RS pair.
///
/// Multipart parts `t2b` and `b2t` (PNG, JPEG, TIFF, BMP or WebP, same size); frame times as query parameters
/// or form fields. Timing headers: `X-Drsc-Engine-Ms`, `X-Drsc-Queue-Ms`, `X-Drsc-Decode-Ms`,
/// `X-Drsc-Encode-Ms`.
#[utoipa::path(post, path = "/v1/correct", tag = "correction", params(CorrectParams),
    request_body(content_type = "multipart/form-data",
        description = "parts t2b and b2t (PNG, JPEG, TIFF, BMP or WebP), optional form fields as the parameters"),
    responses(
        (status = 200, description = "GS frames: application/zip (frame_000.png… + frames.json), \
            multipart/mixed, image/apng, image/gif or application/json"),
        (status = 400, description = "bad parameters or image size mismatch", body = super::error::ErrorBody),
        (status = 413, description = "body, pixels or frames over the limits", body = super::error::ErrorBody),
        (status = 415, description = "unsupported image format, or a body that is not multipart/form-data", body = super::error::ErrorBody),
        (status = 422, description = "undecodable image", body = super::error::ErrorBody),
        (status = 429, description = "overloaded (Retry-After)", body = super::error::ErrorBody),
        (status = 503, description = "not ready or shutting down", body = super::error::ErrorBody),
        (status = 504, description = "deadline passed", body = super::error::ErrorBody)))]
pub async fn correct(
    State(state): State<AppState>,
    headers: HeaderMap,
    query: Result<Query<Vec<(String, String)>>, axum::extract::rejection::QueryRejection>,
    multipart: Result<Multipart, MultipartRejection>,
) -> Result<Response, ApiError> {
    let started = Instant::now();
    let deadline = started + state.cfg.request_timeout;
    match tokio::time::timeout_at(
        deadline.into(),
        handle(&state, &headers, query, multipart, started, deadline),
    )
    .await
    {
        Ok(r) => r,
        Err(_) => Err(EngineError::DeadlineExceeded.into()),
    }
}

async fn handle(
    state: &AppState,
    headers: &HeaderMap,
    query: Result<Query<Vec<(String, String)>>, axum::extract::rejection::QueryRejection>,
    multipart: Result<Multipart, MultipartRejection>,
    started: Instant,
    deadline: Instant,
) -> Result<Response, ApiError> {
    let limits = state.cfg.limits;
    if state.is_shutting_down() {
        return Err(EngineError::ShuttingDown.into());
    }
    if !state.engine.health().accepting {
        return Err(EngineError::NotReady.into());
    }
    let too_long = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok())
        .is_some_and(|n| n > limits.max_body_bytes);
    if too_long {
        return Err(ApiError::too_large(format!(
            "request body over the {} byte limit",
            limits.max_body_bytes
        )));
    }
    let mut params = RawParams::default();
    let Query(pairs) = query.map_err(|e| ApiError::bad_request(e.body_text()))?;
    for (k, v) in &pairs {
        params.set(k, v, true)?;
    }
    let mut mp = multipart.map_err(|e| not_multipart(headers, e))?;
    let (mut t2b, mut b2t) = (None, None);
    while let Some(field) = mp.next_field().await.map_err(multipart_error)? {
        let name = field.name().unwrap_or("").to_string();
        let bytes = field.bytes().await.map_err(multipart_error)?;
        match name.as_str() {
            "t2b" if t2b.is_none() => t2b = Some(bytes),
            "b2t" if b2t.is_none() => b2t = Some(bytes),
            "t2b" | "b2t" => return Err(ApiError::bad_request(format!("part {name} given twice"))),
            _ => {
                // An unknown part is named as such, whatever it holds.
                if !PARAMS.contains(&name.as_str()) {
                    return Err(unknown_param(&name));
                }
                let v = std::str::from_utf8(&bytes)
                    .map_err(|_| ApiError::bad_request(format!("field {name} is not text")))?;
                params.set(&name, v, false)?;
            }
        }
    }
    let t2b = t2b.ok_or_else(|| {
        ApiError::bad_request("missing part t2b (the top-to-bottom rolling-shutter image)")
    })?;
    let b2t = b2t.ok_or_else(|| {
        ApiError::bad_request("missing part b2t (the bottom-to-top rolling-shutter image)")
    })?;
    let format = match &params.format {
        Some(f) => Format::from_param(f)?,
        None => Format::from_accept(
            headers
                .get(header::ACCEPT)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("*/*"),
        ),
    };
    let depth = params.depth.unwrap_or_default();
    if depth == Depth::Sixteen && matches!(format, Format::Apng | Format::Gif) {
        return Err(ApiError::bad_request(format!(
            "depth 16 needs PNG frames (format zip, multipart or json); {} previews are 8-bit",
            format.content_type()
        )));
    }
    let timing = std::mem::take(&mut params.timing).validate(Names::API)?;
    let method = params.method.flatten();
    let rig = params
        .rig
        .unwrap_or_default()
        .resolve(state.cfg.rig.as_ref());
    let sync_offset = resolve_sync_offset(params.sync_offset, rig.as_deref());
    // One key's sessions never mix with another's.
    let session = params.session.take().map(|id| {
        match super::auth::token_tag(headers, &pairs).filter(|_| state.keys.is_some()) {
            Some(tag) => format!("{tag}/{id}"),
            None => id,
        }
    });
    let rig_hint = session.as_deref().and_then(|s| state.rig_sessions.hint(s));
    let admitted = admit(
        state,
        Submission {
            t2b,
            b2t,
            timing: timing.clone(),
            expect_size: None,
            deadline,
            method: method.clone(),
            rig: rig.clone(),
            rig_hint,
            depth,
            sync_offset,
        },
    )
    .await?;
    let decode_time = admitted.decode_time;
    // Dropping this future (client gone, deadline) drops the ticket: queued work is freed.
    let out = admitted.ticket.await?;
    if let Some(s) = &session {
        state.rig_sessions.record(s, &out.rig);
    }
    let model = served_model(state, method.as_deref())?;
    let method_name = model.method.clone();
    let mut manifest = FramesJson::new((out.width, out.height), &timing, model, &out.times);
    manifest.realigned = out.rig.realignment();
    manifest.bits = out.depth.bits();
    manifest.sync_offset = Some(sync_offset).filter(|&d| d != 0.0);
    let t = Instant::now();
    let (out, encoded) = tokio::task::spawn_blocking(move || {
        let e = encode::encode(&out, &manifest, format);
        (out, e)
    })
    .await
    .map_err(|e| ApiError::internal(e.to_string()))?;
    let encoded = encoded?;
    // The frames are encoded: the pair's pixels leave the budget.
    drop(admitted.permit);
    let encode_time = t.elapsed();
    let mut resp = (StatusCode::OK, encoded.body).into_response();
    let hs = resp.headers_mut();
    let mut put = |k: &'static str, v: String| {
        if let Ok(v) = HeaderValue::from_str(&v) {
            hs.insert(k, v);
        }
    };
    put("content-type", encoded.content_type);
    if format == Format::Zip {
        put(
            "content-disposition",
            "attachment; filename=\"frames.zip\"".into(),
        );
    }
    put("x-drsc-frames", out.frames.len().to_string());
    put("x-drsc-method", method_name);
    put(
        "x-drsc-rig",
        if rig.is_some() { "applied" } else { "none" }.into(),
    );
    put("x-drsc-engine-ms", ms(out.timing.engine));
    put("x-drsc-queue-ms", ms(out.timing.queue_wait));
    put("x-drsc-decode-ms", ms(decode_time));
    put("x-drsc-encode-ms", ms(encode_time));
    put("x-drsc-batch-jobs", out.timing.batch_jobs.to_string());
    put(
        "server-timing",
        format!(
            "decode;dur={}, queue;dur={}, engine;dur={}, encode;dur={}, total;dur={}",
            ms(decode_time),
            ms(out.timing.queue_wait),
            ms(out.timing.engine),
            ms(encode_time),
            ms(started.elapsed())
        ),
    );
    Ok(resp)
}

/// The corrector that ran a job asking for `method` (`None`: the primary one).
pub(crate) fn served_model(
    state: &AppState,
    method: Option<&str>,
) -> Result<crate::model_info::ModelInfo, ApiError> {
    let info = state.engine.info();
    let found = match method {
        None => info.model,
        Some(m) => info.methods.into_iter().find(|i| i.method == m),
    };
    found.ok_or_else(|| ApiError::internal("engine reports no model"))
}

/// `GET /v1/models`: the engine's [`EngineInfo`] (model, workers, batching, queue) and the
/// server's limits.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ModelsBody {
    /// The loaded model (preset, config, parameter count, source file, device), workers,
    /// threads per worker, max batch, batch delay, queue capacity.
    #[serde(flatten)]
    #[schema(value_type = Object)]
    pub engine: EngineInfo,
    pub max_frames: usize,
    pub max_pixels: usize,
    pub max_body_bytes: usize,
    pub max_inflight_pixels: usize,
    /// Whether `/v1/*` requires an API token.
    pub auth_required: bool,
    /// The server's `--rig` calibration, applied to every b2t image unless a request says
    /// otherwise (`null`: none).
    #[schema(value_type = Object)]
    pub rig: Option<crate::rig::Rig>,
}

/// The loaded model and how it is served.
#[utoipa::path(get, path = "/v1/models", tag = "correction",
    responses((status = 200, body = ModelsBody)))]
pub async fn models(State(state): State<AppState>) -> Json<ModelsBody> {
    let l = state.cfg.limits;
    Json(ModelsBody {
        engine: state.engine.info(),
        max_frames: l.max_frames,
        max_pixels: l.max_pixels,
        max_body_bytes: l.max_body_bytes,
        max_inflight_pixels: state.cfg.max_inflight_pixels,
        auth_required: state.keys.is_some(),
        rig: state.cfg.rig.as_deref().cloned(),
    })
}
