//! Draining unread request bodies, so that an answer given before the upload finished (401,
//! 413 by `Content-Length`, 400 for a bad query, 429 from the concurrency limit) reaches the
//! client.
//!
//! A server that answers and closes while the client is still sending makes the kernel reset
//! the connection, and the client sees a broken pipe instead of the JSON error. So after the
//! handler answers, [`drain_unread`] reads and discards what is left of the body, at most
//! [`drain_budget`] bytes within [`DRAIN_TIME`], then sends the answer; past either bound (or
//! when `Content-Length` already announces more) it answers with `Connection: close` after
//! reading what the bound allows. Discarded bytes are never held: memory stays bounded.

use super::AppState;
use axum::body::{Body, HttpBody};
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue};
use axum::middleware::Next;
use axum::response::Response;
use futures_util::StreamExt;
use std::pin::Pin;
use std::sync::{Arc, Mutex, PoisonError};
use std::task::Poll;
use std::time::Duration;

/// Longest time spent discarding the rest of a body.
pub const DRAIN_TIME: Duration = Duration::from_secs(10);

/// Bytes discarded at most after an early answer: the body limit again, at least 1 MiB, so
/// that a body just over the limit is still read to its end.
pub fn drain_budget(max_body_bytes: usize) -> usize {
    max_body_bytes.saturating_add(max_body_bytes.max(1 << 20))
}

/// Middleware on `/v1/*`: runs the handler on a body it can give back, then discards what the
/// handler left unread (see the module doc).
pub async fn drain_unread(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let budget = drain_budget(state.cfg.limits.max_body_bytes);
    let announced = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let (parts, body) = req.into_parts();
    let inner = Arc::new(Mutex::new(body));
    let tap = Arc::clone(&inner);
    let stream = futures_util::stream::poll_fn(move |cx| {
        let mut b = tap.lock().unwrap_or_else(PoisonError::into_inner);
        loop {
            return match Pin::new(&mut *b).poll_frame(cx) {
                Poll::Ready(Some(Ok(frame))) => match frame.into_data() {
                    Ok(d) => Poll::Ready(Some(Ok(d))),
                    Err(_trailers) => continue,
                },
                Poll::Ready(Some(Err(e))) => Poll::Ready(Some(Err(e))),
                Poll::Ready(None) => Poll::Ready(None),
                Poll::Pending => Poll::Pending,
            };
        }
    });
    let mut resp = next
        .run(Request::from_parts(parts, Body::from_stream(stream)))
        .await;
    let rest = std::mem::take(&mut *inner.lock().unwrap_or_else(PoisonError::into_inner));
    if rest.is_end_stream() {
        return resp;
    }
    let complete = if announced.is_some_and(|n| n > budget as u64) {
        false
    } else {
        tokio::time::timeout(DRAIN_TIME, discard(rest, budget))
            .await
            .unwrap_or(false)
    };
    if !complete {
        resp.headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    resp
}

/// Reads and drops up to `budget` bytes; true if the body ended within them.
async fn discard(body: Body, budget: usize) -> bool {
    let mut left = budget;
    let mut data = body.into_data_stream();
    while let Some(chunk) = data.next().await {
        match chunk {
            Ok(c) if c.len() <= left => left -= c.len(),
            _ => return false,
        }
    }
    true
}
