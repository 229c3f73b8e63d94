//! The REST load generator: `c` concurrent clients post the same pair to `POST /v1/correct`
//! for a fixed number of requests; for each concurrency level it reports throughput, latency
//! percentiles, and the server overhead read from the timing headers.
//!
//! Server overhead (per request, median reported) = (end-to-end latency − decode − encode −
//! queue wait) ÷ engine time: everything the HTTP path adds beyond the engine's own work,
//! excluding image codecs (reported separately) and waiting behind other requests (load, not
//! overhead; reported as queue wait).

use crate::{Error, Result};
use serde::Serialize;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What to send.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// `http://127.0.0.1:8080`.
    pub base_url: String,
    pub t2b: Vec<u8>,
    pub b2t: Vec<u8>,
    /// Query string of the timing parameters, e.g. `frames=9`.
    pub query: String,
    pub concurrency: Vec<usize>,
    /// Requests per concurrency level (after `warmup` unmeasured ones).
    pub requests: usize,
    pub warmup: usize,
    /// `zip`, `json`, …
    pub format: String,
}

#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    e2e: f64,
    engine: f64,
    queue: f64,
    decode: f64,
    encode: f64,
    frames: usize,
}

/// Results at one concurrency level (times in ms).
#[derive(Debug, Clone, Serialize)]
pub struct LevelReport {
    pub concurrency: usize,
    pub requests: usize,
    pub ok: usize,
    pub rejected_429: usize,
    pub failed: usize,
    pub wall_s: f64,
    pub pairs_per_s: f64,
    pub gs_frames_per_s: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub engine_p50_ms: f64,
    pub queue_p50_ms: f64,
    pub decode_p50_ms: f64,
    pub encode_p50_ms: f64,
    /// Median of (e2e − decode − encode − queue) / engine.
    pub overhead_ratio: f64,
    /// Median of e2e / engine, everything included.
    pub e2e_over_engine: f64,
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let i = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[i.min(v.len() - 1)]
}

fn header_ms(h: &reqwest::header::HeaderMap, name: &str) -> f64 {
    h.get(name)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN)
}

enum Answer {
    Ok(Sample),
    Rejected,
    Failed(String),
}

async fn one(client: &reqwest::Client, url: &str, o: &LoadOptions) -> Answer {
    let form = reqwest::multipart::Form::new()
        .part(
            "t2b",
            reqwest::multipart::Part::bytes(o.t2b.clone()).file_name("t2b.png"),
        )
        .part(
            "b2t",
            reqwest::multipart::Part::bytes(o.b2t.clone()).file_name("b2t.png"),
        );
    let t = Instant::now();
    let resp = match client.post(url).multipart(form).send().await {
        Ok(r) => r,
        Err(e) => return Answer::Failed(e.to_string()),
    };
    let status = resp.status();
    let h = resp.headers().clone();
    let body = resp.bytes().await;
    let e2e = t.elapsed().as_secs_f64() * 1e3;
    if status == reqwest::StatusCode::TOO_MANY_REQUESTS {
        return Answer::Rejected;
    }
    if !status.is_success() || body.is_err() {
        return Answer::Failed(format!("status {status}"));
    }
    Answer::Ok(Sample {
        e2e,
        engine: header_ms(&h, "x-drsc-engine-ms"),
        queue: header_ms(&h, "x-drsc-queue-ms"),
        decode: header_ms(&h, "x-drsc-decode-ms"),
        encode: header_ms(&h, "x-drsc-encode-ms"),
        frames: h
            .get("x-drsc-frames")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0),
    })
}

/// Runs every level in turn.
///
/// # Errors
/// A non-loopback URL, or a server that answers none of the warm-up requests.
pub async fn run(o: &LoadOptions) -> Result<Vec<LevelReport>> {
    super::require_loopback(&o.base_url)?;
    let url = format!(
        "{}/v1/correct?{}&format={}",
        o.base_url.trim_end_matches('/'),
        o.query,
        o.format
    );
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(64)
        .timeout(Duration::from_secs(120))
        .build()
        .map_err(|e| Error::InvalidArgument(e.to_string()))?;
    for _ in 0..o.warmup.max(1) {
        if let Answer::Failed(e) = one(&client, &url, o).await {
            return Err(Error::InvalidArgument(format!(
                "warm-up request to {url} failed: {e}"
            )));
        }
    }
    let mut reports = Vec::new();
    for &c in &o.concurrency {
        let c = c.max(1);
        let left = Arc::new(AtomicUsize::new(o.requests));
        let samples = Arc::new(Mutex::new(Vec::new()));
        let counts = Arc::new(Mutex::new((0usize, 0usize)));
        let t0 = Instant::now();
        let mut tasks = Vec::new();
        for _ in 0..c {
            let (client, url, o) = (client.clone(), url.clone(), o.clone());
            let (left, samples, counts) = (left.clone(), samples.clone(), counts.clone());
            tasks.push(tokio::spawn(async move {
                while left
                    .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1))
                    .is_ok()
                {
                    match one(&client, &url, &o).await {
                        Answer::Ok(s) => samples.lock().unwrap_or_else(|p| p.into_inner()).push(s),
                        Answer::Rejected => counts.lock().unwrap_or_else(|p| p.into_inner()).0 += 1,
                        Answer::Failed(e) => {
                            tracing::warn!(error = %e, "request failed");
                            counts.lock().unwrap_or_else(|p| p.into_inner()).1 += 1
                        }
                    }
                }
            }));
        }
        for t in tasks {
            let _ = t.await;
        }
        let wall = t0.elapsed().as_secs_f64();
        let s = samples.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let (rejected, failed) = *counts.lock().unwrap_or_else(|p| p.into_inner());
        let col = |f: fn(&Sample) -> f64| s.iter().map(f).collect::<Vec<f64>>();
        let frames: usize = s.iter().map(|x| x.frames).sum();
        reports.push(LevelReport {
            concurrency: c,
            requests: o.requests,
            ok: s.len(),
            rejected_429: rejected,
            failed,
            wall_s: wall,
            pairs_per_s: s.len() as f64 / wall,
            gs_frames_per_s: frames as f64 / wall,
            p50_ms: pct(&mut col(|x| x.e2e), 50.0),
            p95_ms: pct(&mut col(|x| x.e2e), 95.0),
            p99_ms: pct(&mut col(|x| x.e2e), 99.0),
            engine_p50_ms: pct(&mut col(|x| x.engine), 50.0),
            queue_p50_ms: pct(&mut col(|x| x.queue), 50.0),
            decode_p50_ms: pct(&mut col(|x| x.decode), 50.0),
            encode_p50_ms: pct(&mut col(|x| x.encode), 50.0),
            overhead_ratio: pct(
                &mut col(|x| (x.e2e - x.decode - x.encode - x.queue) / x.engine),
                50.0,
            ),
            e2e_over_engine: pct(&mut col(|x| x.e2e / x.engine), 50.0),
        });
    }
    Ok(reports)
}

/// A markdown table of the reports.
pub fn table(reports: &[LevelReport]) -> String {
    let mut s = String::from(
        "| clients | ok | 429 | failed | pairs/s | GS frames/s | p50 ms | p95 ms | p99 ms | \
         engine p50 ms | queue p50 ms | decode p50 ms | encode p50 ms | overhead | e2e/engine |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in reports {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} | {:.3} | {:.2} |\n",
            r.concurrency, r.ok, r.rejected_429, r.failed, r.pairs_per_s, r.gs_frames_per_s,
            r.p50_ms, r.p95_ms, r.p99_ms, r.engine_p50_ms, r.queue_p50_ms, r.decode_p50_ms,
            r.encode_p50_ms, r.overhead_ratio, r.e2e_over_engine
        ));
    }
    s
}
