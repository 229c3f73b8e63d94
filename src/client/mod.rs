//! Clients of the drsc server, used by `drsc stream` and `drsc loadtest` (and the tests):
//! * [`stream`]: streams a folder of pairs over `GET /v1/stream` and writes the frames.
//! * [`video`]: streams a recorded pair of RS videos (live pacing) and writes the GS video.
//! * [`loadtest`]: concurrent `POST /v1/correct` clients; throughput, latency percentiles and
//!   server overhead.

pub mod loadtest;
pub mod stream;
pub mod video;

use crate::{Error, Result};
use std::net::ToSocketAddrs;

/// Refuses URLs whose host does not resolve to loopback addresses only: the load generator and
/// the stream client are for local servers and test rigs (use them through a tunnel otherwise).
///
/// # Errors
/// [`Error::InvalidArgument`] for unparsable URLs or non-loopback hosts.
pub fn require_loopback(url: &str) -> Result<()> {
    let rest = url.split_once("://").map(|(_, r)| r).ok_or_else(|| {
        Error::InvalidArgument(format!("{url:?} is not a URL (scheme://host:port/…)"))
    })?;
    let hostport = rest.split('/').next().unwrap_or("");
    let with_port = if hostport
        .rsplit_once(':')
        .is_some_and(|(_, p)| p.parse::<u16>().is_ok())
    {
        hostport.to_string()
    } else {
        format!("{hostport}:80")
    };
    let addrs: Vec<_> = with_port
        .to_socket_addrs()
        .map_err(|e| Error::InvalidArgument(format!("cannot resolve {hostport}: {e}")))?
        .collect();
    if addrs.is_empty() || addrs.iter().any(|a| !a.ip().is_loopback()) {
        return Err(Error::InvalidArgument(format!(
            "{hostport} is not a loopback address; this client only targets local servers \
             (127.0.0.1, [::1], localhost)"
        )));
    }
    Ok(())
}

/// Pair files of a folder: `N_t2b.png` / `N_b2t.png` (or another input format), sorted by `N`.
///
/// # Errors
/// Unreadable folder, a t2b without its b2t, or no pairs at all.
pub fn pair_files(
    dir: &std::path::Path,
) -> Result<Vec<(u64, std::path::PathBuf, std::path::PathBuf)>> {
    let mut t2b = std::collections::BTreeMap::new();
    let mut b2t = std::collections::BTreeMap::new();
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in rd {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let path = entry.path();
        let Some(stem) = path.file_stem().and_then(|s| s.to_str()) else {
            continue;
        };
        let Some((n, kind)) = stem.rsplit_once('_') else {
            continue;
        };
        let Ok(n) = n.parse::<u64>() else { continue };
        match kind {
            "t2b" => t2b.insert(n, path),
            "b2t" => b2t.insert(n, path),
            _ => None,
        };
    }
    let mut out = Vec::new();
    for (n, a) in t2b {
        let b = b2t.remove(&n).ok_or_else(|| {
            Error::InvalidArgument(format!("{}: {n}_t2b has no {n}_b2t", dir.display()))
        })?;
        out.push((n, a, b));
    }
    if let Some(n) = b2t.keys().next() {
        return Err(Error::InvalidArgument(format!(
            "{}: {n}_b2t has no {n}_t2b",
            dir.display()
        )));
    }
    if out.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no pairs (expected files N_t2b.png and N_b2t.png)",
            dir.display()
        )));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #[test]
    fn loopback_only() {
        assert!(super::require_loopback("http://127.0.0.1:8080").is_ok());
        assert!(super::require_loopback("ws://localhost:9/v1/stream").is_ok());
        assert!(super::require_loopback("http://[::1]:8080/x").is_ok());
        assert!(super::require_loopback("http://10.0.0.1:8080").is_err());
        assert!(super::require_loopback("nonsense").is_err());
    }
}
