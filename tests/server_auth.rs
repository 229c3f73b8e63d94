//! Bearer tokens on `/v1/*` (`--api-keys-file`): no token, a wrong one, a right one, rotation
//! by rewriting the file, the WebSocket upgrade refused before any work; open health/metrics;
//! cross-origin pages (`--cors-origin`) beside the tokens.

use crate::common::server::*;
use std::time::Duration;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

async fn error_of(resp: reqwest::Response) -> (u16, Option<String>, String) {
    let status = resp.status().as_u16();
    let challenge = resp
        .headers()
        .get("www-authenticate")
        .map(|v| v.to_str().unwrap().to_string());
    let v: serde_json::Value = resp.json().await.expect("JSON error body");
    (
        status,
        challenge,
        v["error"]["code"].as_str().unwrap().to_string(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tokens_are_required_checked_and_rotated() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, "# drsc tokens\nold-token\n").unwrap();
    let s = TestServer::ready(Opts {
        api_keys: Some(keys.clone()),
        ..Opts::default()
    })
    .await;
    let c = reqwest::Client::new();
    let (a, b) = (png(32, 32, 1), png(32, 32, 2));
    let batches = s.gate.entered();
    let correct = |token: Option<&str>| {
        let mut r = c
            .post(s.url("/v1/correct?frames=2"))
            .multipart(form(a.clone(), b.clone()));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        r.send()
    };
    // No token: 401 with a challenge, before any work.
    let (st, ch, code) = error_of(correct(None).await.unwrap()).await;
    assert_eq!((st, code.as_str()), (401, "unauthorized"));
    assert_eq!(ch.as_deref(), Some("Bearer realm=\"drsc\""));
    let (st, ch, _) = error_of(correct(Some("wrong")).await.unwrap()).await;
    assert_eq!(st, 401);
    assert!(ch.unwrap().contains("invalid_token"));
    let r = c.get(s.url("/v1/models")).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(s.gate.entered(), batches, "refused requests did no work");
    // The right token, as a header or as the query parameter.
    let r = correct(Some("old-token")).await.unwrap();
    assert_eq!(r.status(), 200);
    let r = c
        .get(s.url("/v1/models?token=old-token"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["auth_required"], true);
    // Health, metrics, the page stay open.
    for path in ["/v2/health/live", "/v2/health/ready", "/metrics", "/"] {
        assert_eq!(
            c.get(s.url(path)).send().await.unwrap().status(),
            200,
            "{path}"
        );
    }
    // Rotation: the file changes, the new token works and the old one stops working.
    std::fs::write(&keys, "new-token\n").unwrap();
    let mut rotated = false;
    for _ in 0..100 {
        if correct(Some("new-token")).await.unwrap().status() == 200 {
            rotated = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(rotated, "the new token was not picked up");
    assert_eq!(correct(Some("old-token")).await.unwrap().status(), 401);
    // WebSocket: the upgrade without a token is refused with 401 before any session.
    let mut req = s.ws_url().into_client_request().unwrap();
    req.headers_mut()
        .insert("sec-websocket-protocol", "drsc.v1".parse().unwrap());
    match tokio_tungstenite::connect_async(req).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => {
            assert_eq!(resp.status().as_u16(), 401);
            let body: serde_json::Value =
                serde_json::from_slice(resp.body().as_deref().unwrap_or_default()).unwrap();
            assert_eq!(body["error"]["code"], "unauthorized");
        }
        other => panic!("expected 401, got {:?}", other.map(|_| ())),
    }
    assert_eq!(s.state.open_sessions(), 0);
    // With the token (query parameter, as browsers send it) the session opens.
    let mut req = format!("{}?token=new-token", s.ws_url())
        .into_client_request()
        .unwrap();
    req.headers_mut()
        .insert("sec-websocket-protocol", "drsc.v1".parse().unwrap());
    let (ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    drop(ws);
    s.stop().await;
}

/// `--cors-origin`: a listed origin's preflight is answered before the token check (browsers
/// send it without credentials) and names the methods and headers a page may use; its answers,
/// a 401 included, carry `Access-Control-Allow-Origin` and expose the timing headers; another
/// origin gets no CORS headers, nor does any origin without `--cors-origin`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn listed_origins_may_call_the_api_from_a_browser() {
    let dir = tempfile::tempdir().unwrap();
    let keys = dir.path().join("keys");
    std::fs::write(&keys, "page-token\n").unwrap();
    let mut opts = Opts {
        api_keys: Some(keys),
        ..Opts::default()
    };
    opts.server.cors =
        drsc::server::cors::parse_origins(&["https://dash.example.com".into()]).unwrap();
    let s = TestServer::ready(opts).await;
    let http = reqwest::Client::new();
    let preflight = |origin: &'static str| {
        http.request(reqwest::Method::OPTIONS, s.url("/v1/correct?frames=3"))
            .header("origin", origin)
            .header("access-control-request-method", "POST")
            .header("access-control-request-headers", "authorization")
            .send()
    };
    let ok = preflight("https://dash.example.com").await.unwrap();
    assert_eq!(ok.status(), 200);
    let h = ok.headers();
    assert_eq!(h["access-control-allow-origin"], "https://dash.example.com");
    assert!(h["access-control-allow-methods"]
        .to_str()
        .unwrap()
        .contains("POST"));
    assert!(h["access-control-allow-headers"]
        .to_str()
        .unwrap()
        .contains("authorization"));
    let other = preflight("https://evil.example.org").await.unwrap();
    assert!(other.headers().get("access-control-allow-origin").is_none());

    let post = |token: Option<&'static str>| {
        let mut r = http
            .post(s.url("/v1/correct?frames=3&format=json"))
            .header("origin", "https://dash.example.com")
            .multipart(form(png(32, 32, 1), png(32, 32, 2)));
        if let Some(t) = token {
            r = r.bearer_auth(t);
        }
        r.send()
    };
    let denied = post(None).await.unwrap();
    assert_eq!(denied.status(), 401);
    assert_eq!(
        denied.headers()["access-control-allow-origin"],
        "https://dash.example.com",
        "a page can read the JSON error"
    );
    let served = post(Some("page-token")).await.unwrap();
    assert_eq!(served.status(), 200);
    let exposed = served.headers()["access-control-expose-headers"]
        .to_str()
        .unwrap()
        .to_string();
    for h in ["x-drsc-engine-ms", "x-drsc-method", "server-timing"] {
        assert!(exposed.contains(h), "{h} not in {exposed}");
    }
    s.stop().await;

    let plain = TestServer::ready(Opts::default()).await;
    let r = reqwest::Client::new()
        .get(plain.url("/v1/models"))
        .header("origin", "https://dash.example.com")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers().get("access-control-allow-origin").is_none());
    plain.stop().await;
}
