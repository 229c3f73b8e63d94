//! Bearer-token access control for `/v1/*` (`--api-keys-file`, `DRSC_API_KEYS_FILE`).
//!
//! The key file holds one token per line (blank lines and lines starting with `#` are
//! ignored; surrounding whitespace is trimmed). Tokens are kept only as SHA-256 digests and a
//! presented token is compared against every digest in constant time, so neither the memory
//! of the process nor response timing reveals them. The file is re-read on SIGHUP and when it
//! changes (checked every [`WATCH_INTERVAL`]; this also follows Kubernetes Secret updates); a
//! file that cannot be read keeps the previous tokens.
//!
//! A request carries its token as `Authorization: Bearer TOKEN` or, for browsers' WebSocket
//! API which cannot set headers, as the `token` query parameter (less safe: URLs end up in
//! logs and histories). Without a valid token `/v1/*` answers 401 with `WWW-Authenticate`
//! before any work; health, metrics, the web page and the OpenAPI document stay open.

use super::{ApiError, AppState};
use crate::{Error, Result};
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::{Arc, PoisonError, RwLock};
use std::time::{Duration, SystemTime};
use subtle::ConstantTimeEq;

/// How often the key file is checked for changes.
pub const WATCH_INTERVAL: Duration = Duration::from_secs(2);

type Digests = Vec<[u8; 32]>;

/// What identifies one version of the key file (a change of any part triggers a reload).
type Stamp = (Option<SystemTime>, u64);

/// The accepted tokens, as digests, and the file they come from.
#[derive(Debug)]
pub struct ApiKeys {
    path: PathBuf,
    digests: RwLock<Digests>,
    stamp: RwLock<Stamp>,
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

fn stamp_of(path: &Path) -> Stamp {
    // metadata follows symlinks: a Secret volume swapping its `..data` link changes it.
    std::fs::metadata(path).map_or((None, 0), |m| (m.modified().ok(), m.len()))
}

fn read(path: &Path) -> Result<Digests> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    Ok(text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(digest)
        .collect())
}

impl ApiKeys {
    /// Reads the key file.
    ///
    /// # Errors
    /// [`Error::Io`] if it cannot be read; [`Error::InvalidArgument`] if it holds no token
    /// (every request would be refused).
    pub fn load(path: impl Into<PathBuf>) -> Result<Self> {
        let path = path.into();
        let stamp = stamp_of(&path);
        let digests = read(&path)?;
        if digests.is_empty() {
            return Err(Error::InvalidArgument(format!(
                "--api-keys-file {}: no token in the file (one per line)",
                path.display()
            )));
        }
        Ok(Self {
            path,
            digests: RwLock::new(digests),
            stamp: RwLock::new(stamp),
        })
    }

    /// The key file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Tokens accepted now.
    pub fn len(&self) -> usize {
        self.digests
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    /// Always false for a loaded file (it holds at least one token at load).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether `token` is one of the accepted tokens: compares its digest with every
    /// accepted digest in constant time.
    pub fn accepts(&self, token: &str) -> bool {
        let d = digest(token);
        let digests = self.digests.read().unwrap_or_else(PoisonError::into_inner);
        let mut found = subtle::Choice::from(0u8);
        for k in digests.iter() {
            found |= k.ct_eq(&d);
        }
        bool::from(found)
    }

    /// Re-reads the file. An unreadable file keeps the previous tokens; an empty one refuses
    /// everything (that is what it says).
    ///
    /// # Errors
    /// [`Error::Io`] if the file cannot be read.
    pub fn reload(&self) -> Result<usize> {
        let stamp = stamp_of(&self.path);
        let digests = read(&self.path)?;
        let n = digests.len();
        *self.digests.write().unwrap_or_else(PoisonError::into_inner) = digests;
        *self.stamp.write().unwrap_or_else(PoisonError::into_inner) = stamp;
        Ok(n)
    }

    /// Reloads if the file's modification time or size changed since the last read.
    pub fn reload_if_changed(&self) {
        let now = stamp_of(&self.path);
        if *self.stamp.read().unwrap_or_else(PoisonError::into_inner) != now {
            self.reload_logged("key file changed");
        }
    }

    fn reload_logged(&self, why: &str) {
        match self.reload() {
            Ok(0) => {
                tracing::warn!(file = %self.path.display(), "{why}: API key file holds no token; every /v1 request is refused")
            }
            Ok(n) => {
                tracing::info!(file = %self.path.display(), tokens = n, "{why}: API keys reloaded")
            }
            Err(e) => {
                tracing::error!(error = %e, "{why}: cannot reload API keys; keeping the previous ones")
            }
        }
    }

    /// Reloads on SIGHUP and when the file changes, until the runtime stops.
    pub fn watch(self: &Arc<Self>) {
        let keys = Arc::clone(self);
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(WATCH_INTERVAL);
            #[cfg(unix)]
            let mut hup =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
            loop {
                #[cfg(unix)]
                let sighup = async {
                    match hup.as_mut() {
                        Some(s) => {
                            s.recv().await;
                        }
                        None => std::future::pending::<()>().await,
                    }
                };
                #[cfg(not(unix))]
                let sighup = std::future::pending::<()>();
                tokio::select! {
                    _ = tick.tick() => keys.reload_if_changed(),
                    _ = sighup => keys.reload_logged("SIGHUP"),
                }
            }
        });
    }
}

/// The token a request presents: `Authorization: Bearer …`, else the `token` query parameter
/// (`query_token` looks it up in whatever form the caller holds the query). An Authorization
/// header of another scheme presents no token.
fn token_of(
    headers: &axum::http::HeaderMap,
    query_token: impl FnOnce() -> Option<String>,
) -> Option<String> {
    if let Some(v) = headers.get(header::AUTHORIZATION) {
        let (scheme, token) = v.to_str().ok()?.split_once(' ')?;
        return scheme
            .eq_ignore_ascii_case("bearer")
            .then(|| token.trim().to_string());
    }
    query_token()
}

/// The token a request presents, from the raw request (the middleware's view).
fn presented(req: &Request) -> Option<String> {
    token_of(req.headers(), || {
        form_urlencoded::parse(req.uri().query()?.as_bytes())
            .find(|(k, _)| k == "token")
            .map(|(_, v)| v.into_owned())
    })
}

/// A short tag of the token a REST request presents (the first 8 bytes of its SHA-256, hex;
/// `None` without one), from its headers and parsed query parameters: what keeps one key's
/// [`super::rig_sessions`] apart from another's. The token is found as
/// [`require_token`] finds it.
pub fn token_tag(headers: &axum::http::HeaderMap, query: &[(String, String)]) -> Option<String> {
    let token = token_of(headers, || {
        query
            .iter()
            .find(|(k, _)| k == "token")
            .map(|(_, v)| v.clone())
    })?;
    let d = Sha256::digest(token.as_bytes());
    Some(d[..8].iter().map(|b| format!("{b:02x}")).collect())
}

fn unauthorized(message: &str, challenge: &'static str) -> Response {
    let mut resp = ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", message).into_response();
    resp.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        HeaderValue::from_static(challenge),
    );
    resp
}

/// Middleware on `/v1/*`: 401 unless the request presents an accepted token (no-op when the
/// server has no key file).
pub async fn require_token(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let Some(keys) = &state.keys else {
        return next.run(req).await;
    };
    match presented(&req) {
        None => unauthorized(
            "this server requires an API token: send Authorization: Bearer TOKEN \
             (or the token query parameter)",
            "Bearer realm=\"drsc\"",
        ),
        Some(t) if keys.accepts(&t) => next.run(req).await,
        Some(_) => unauthorized(
            "the API token is not valid",
            "Bearer realm=\"drsc\", error=\"invalid_token\"",
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tokens_tag_is_the_same_by_header_or_query_and_differs_between_tokens() {
        let mut h = axum::http::HeaderMap::new();
        assert_eq!(token_tag(&h, &[]), None);
        let q = |t: &str| vec![("token".to_string(), t.to_string())];
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer alpha"),
        );
        let a = token_tag(&h, &[]).expect("a tag");
        assert_eq!(a.len(), 16);
        assert_eq!(
            token_tag(&axum::http::HeaderMap::new(), &q("alpha")),
            Some(a.clone())
        );
        assert_ne!(
            token_tag(&axum::http::HeaderMap::new(), &q("beta")),
            Some(a)
        );
        // As the middleware: a header of another scheme presents no token, and the header
        // wins over the query.
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Basic YWxwaGE="),
        );
        assert_eq!(token_tag(&h, &q("alpha")), None);
    }

    #[test]
    fn tokens_are_matched_by_digest_and_reloaded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("keys");
        std::fs::write(&path, "# ops\n  alpha  \n\nbeta\n").unwrap();
        let keys = ApiKeys::load(&path).unwrap();
        assert_eq!(keys.len(), 2);
        assert!(keys.accepts("alpha") && keys.accepts("beta"));
        assert!(!keys.accepts("alph") && !keys.accepts("") && !keys.accepts("# ops"));
        std::fs::write(&path, "gamma\n").unwrap();
        assert_eq!(keys.reload().unwrap(), 1);
        assert!(keys.accepts("gamma") && !keys.accepts("alpha"));
        std::fs::remove_file(&path).unwrap();
        assert!(keys.reload().is_err());
        assert!(
            keys.accepts("gamma"),
            "an unreadable file keeps the previous tokens"
        );
        std::fs::write(&path, "# nothing\n").unwrap();
        assert!(ApiKeys::load(&path).is_err());
    }
}
