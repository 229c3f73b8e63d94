//! Cross-origin access (`--cors-origin`): the web origins besides the server's own whose pages
//! may call the API from a browser (a dashboard on another host or port). Off by default: the
//! embedded web page is same-origin and needs none.
//!
//! Preflights (`OPTIONS` with `Access-Control-Request-Method`) are answered before the token
//! check, as browsers send them without credentials; every other answer, errors included, carries
//! the CORS headers, so that a page can read the JSON error and the timing headers.

use crate::{Error, Result};
use axum::http::{header, HeaderName, HeaderValue, Method};
use std::time::Duration;
use tower_http::cors::{AllowOrigin, CorsLayer};

/// Which origins may call the API cross-origin.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CorsOrigins {
    /// Any origin (`*`): a public API whose tokens, if any, travel in the `Authorization`
    /// header (never cookies, so `*` is allowed).
    Any,
    /// These origins (`scheme://host[:port]`, lowercase).
    List(Vec<HeaderValue>),
}

/// The response headers a cross-origin page may read.
const EXPOSED: [&str; 13] = [
    "x-drsc-method",
    "x-drsc-rig",
    "x-drsc-frames",
    "x-drsc-engine-ms",
    "x-drsc-queue-ms",
    "x-drsc-decode-ms",
    "x-drsc-encode-ms",
    "x-drsc-batch-jobs",
    "x-request-id",
    "server-timing",
    "retry-after",
    "www-authenticate",
    "content-disposition",
];

/// Checks one origin as a browser sends it in `Origin`: `http` or `https`, a host, an optional
/// port, nothing else. Returns it lowercased.
fn origin(v: &str) -> std::result::Result<String, String> {
    let lower = v.to_ascii_lowercase();
    let rest = lower
        .strip_prefix("https://")
        .or_else(|| lower.strip_prefix("http://"))
        .ok_or("it must start with http:// or https://")?;
    // An IPv6 literal is bracketed: `[::1]:8080`.
    let (host, port) = match rest.find(']').filter(|_| rest.starts_with('[')) {
        Some(end) => match &rest[end + 1..] {
            "" => (rest, None),
            tail => (
                &rest[..=end],
                Some(
                    tail.strip_prefix(':')
                        .ok_or("junk after the IPv6 address")?,
                ),
            ),
        },
        None => match rest.rsplit_once(':') {
            Some((h, p)) => (h, Some(p)),
            None => (rest, None),
        },
    };
    if host.is_empty() {
        return Err("it has no host".into());
    }
    let extra = if host.starts_with('[') { "-.[]:" } else { "-." };
    let host_ok = host
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || extra.contains(c));
    if !host_ok {
        return Err(
            "an origin is scheme://host[:port] only (no path, query, user or spaces)".into(),
        );
    }
    if let Some(p) = port {
        if p.parse::<u16>().map_or(true, |p| p == 0) {
            return Err(format!("port {p:?} is not a port number"));
        }
    }
    Ok(lower)
}

/// Parses `--cors-origin` values (each may hold several, comma-separated, as
/// `DRSC_CORS_ORIGINS` does): `*`, or origins such as `https://dash.example.com:8443`.
/// `None` when none is given.
///
/// # Errors
/// [`Error::InvalidArgument`] naming the value that is not an origin, or `*` mixed with
/// origins.
pub fn parse_origins(values: &[String]) -> Result<Option<CorsOrigins>> {
    let items: Vec<&str> = values
        .iter()
        .flat_map(|v| v.split(','))
        .map(str::trim)
        .filter(|v| !v.is_empty())
        .collect();
    if items.is_empty() {
        return Ok(None);
    }
    if items.contains(&"*") {
        if items.len() > 1 {
            return Err(Error::InvalidArgument(
                "--cors-origin: `*` (any origin) cannot be combined with listed origins".into(),
            ));
        }
        return Ok(Some(CorsOrigins::Any));
    }
    let mut list = Vec::new();
    for v in items {
        let o = origin(v).map_err(|why| {
            Error::InvalidArgument(format!("--cors-origin {v:?} is not an origin: {why}"))
        })?;
        let hv = HeaderValue::from_str(&o)
            .map_err(|_| Error::InvalidArgument(format!("--cors-origin {v:?}: not a header")))?;
        if !list.contains(&hv) {
            list.push(hv);
        }
    }
    Ok(Some(CorsOrigins::List(list)))
}

/// The layer answering preflights and adding the CORS headers for `origins`.
pub fn layer(origins: &CorsOrigins) -> CorsLayer {
    let allow = match origins {
        CorsOrigins::Any => AllowOrigin::any(),
        CorsOrigins::List(l) => AllowOrigin::list(l.iter().cloned()),
    };
    CorsLayer::new()
        .allow_origin(allow)
        .allow_methods([Method::GET, Method::POST])
        .allow_headers([
            header::AUTHORIZATION,
            header::CONTENT_TYPE,
            header::ACCEPT,
            HeaderName::from_static("x-request-id"),
        ])
        .expose_headers(EXPOSED.map(HeaderName::from_static))
        .max_age(Duration::from_secs(600))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(v: &[&str]) -> Result<Option<CorsOrigins>> {
        parse_origins(&v.iter().map(|s| s.to_string()).collect::<Vec<_>>())
    }

    #[test]
    fn origins_parse_or_name_the_bad_one() {
        assert_eq!(parse(&[]).unwrap(), None);
        assert_eq!(parse(&[" , "]).unwrap(), None);
        assert_eq!(parse(&["*"]).unwrap(), Some(CorsOrigins::Any));
        let got = parse(&[
            "HTTPS://Dash.Example.com:8443, http://localhost:3000",
            "http://[::1]:80",
            "http://[::1]",
        ])
        .unwrap();
        let want: Vec<HeaderValue> = [
            "https://dash.example.com:8443",
            "http://localhost:3000",
            "http://[::1]:80",
            "http://[::1]",
        ]
        .iter()
        .map(|s| HeaderValue::from_static(s))
        .collect();
        assert_eq!(got, Some(CorsOrigins::List(want)));
        for bad in [
            "dash.example.com",
            "ftp://x",
            "https://",
            "https://x.com/app",
            "https://x.com:99999",
            "https://u@x.com",
            "https://a:b:80",
            "http://[::1]x",
        ] {
            let e = parse(&[bad]).unwrap_err().to_string();
            assert!(e.contains(bad), "{bad}: {e}");
        }
        let e = parse(&["*", "https://x.com"]).unwrap_err().to_string();
        assert!(e.contains("*"), "{e}");
    }
}
