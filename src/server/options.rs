//! Per-request correction options shared by REST and the WebSocket stream: which corrector
//! (`method`), which rig calibration (`rig`) and which trigger offset (`sync_offset`) a pair is
//! corrected with.

use super::ApiError;
use crate::rig::Rig;
use std::sync::Arc;

/// The `method` values a client may send.
pub const METHODS: &str = "auto, geometric, network, guided";

/// Parses a `method` value: `auto` (or empty) is the server's own choice (`None`), the others
/// name a corrector the engine must run.
///
/// # Errors
/// 400 `bad_request` for any other value, listing the accepted ones.
pub fn parse_method(v: &str) -> Result<Option<String>, ApiError> {
    match v.trim() {
        "" | "auto" => Ok(None),
        m @ ("geometric" | "network" | "guided") => Ok(Some(m.to_string())),
        other => Err(ApiError::bad_request(format!(
            "method: {other:?} is not a method (expected one of {METHODS})"
        ))),
    }
}

/// A rig calibration as a request gives it.
#[derive(Debug, Clone, Default)]
pub enum RigChoice {
    /// The server's `--rig`, if it has one.
    #[default]
    ServerDefault,
    /// No calibration, even if the server has one (`rig=none`).
    Off,
    /// This request's own `rig.json`.
    Given(Arc<Rig>),
}

impl RigChoice {
    /// Parses a `rig` value: `none`, or the JSON text of a `rig.json`.
    ///
    /// # Errors
    /// 400 `bad_rig` naming the problem with the JSON.
    pub fn parse(text: &str) -> Result<Self, ApiError> {
        let t = text.trim();
        if t.is_empty() || t == "default" {
            return Ok(Self::ServerDefault);
        }
        if t == "none" {
            return Ok(Self::Off);
        }
        Rig::from_json(t)
            .map(|r| Self::Given(Arc::new(r)))
            .map_err(|problem| {
                ApiError::new(
                    axum::http::StatusCode::BAD_REQUEST,
                    "bad_rig",
                    format!("rig: {problem}"),
                )
            })
    }

    /// The calibration to apply, given the server's default.
    pub fn resolve(&self, server: Option<&Arc<Rig>>) -> Option<Arc<Rig>> {
        match self {
            Self::ServerDefault => server.cloned(),
            Self::Off => None,
            Self::Given(r) => Some(Arc::clone(r)),
        }
    }
}

/// Parses a `sync_offset` value: the cameras' trigger offset in readouts (b2t starts reading
/// this long after t2b; [`crate::pair::RsPair::sync_offset`]).
///
/// # Errors
/// 400 `bad_request` for a value that is not a number or lies outside
/// ±[`crate::pair::MAX_SYNC_OFFSET`].
pub fn parse_sync_offset(v: &str) -> Result<f64, ApiError> {
    let d: f64 = v.trim().parse().map_err(|_| {
        ApiError::bad_request(format!(
            "sync_offset: cannot parse {v:?} as a number (readouts, e.g. 0.05)"
        ))
    })?;
    sync_offset_in_range(d)
}

/// `d` if it is a trigger offset the correctors accept ([`crate::pair::check_sync_offset`]).
///
/// # Errors
/// 400 `bad_request` naming `sync_offset` and the range.
pub fn sync_offset_in_range(d: f64) -> Result<f64, ApiError> {
    crate::pair::check_sync_offset(d)
        .map_err(|e| ApiError::bad_request(format!("sync_offset: {e}")))?;
    Ok(d)
}

/// The trigger offset a pair is corrected with: the request's own, else its rig's
/// ([`Rig::sync_offset`]), else 0 (cameras triggered together).
pub fn resolve_sync_offset(given: Option<f64>, rig: Option<&Rig>) -> f64 {
    given.unwrap_or_else(|| rig.map_or(0.0, |r| r.sync_offset))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_and_rigs_parse_or_name_the_problem() {
        assert_eq!(parse_method("auto").unwrap(), None);
        assert_eq!(parse_method("").unwrap(), None);
        assert_eq!(parse_method("guided").unwrap().as_deref(), Some("guided"));
        let e = parse_method("magic").unwrap_err();
        assert!(e.message.contains("magic") && e.message.contains("geometric"));

        let server = Arc::new(Rig::identity((16, 16)));
        assert!(RigChoice::parse("")
            .unwrap()
            .resolve(Some(&server))
            .is_some());
        assert!(RigChoice::parse("none")
            .unwrap()
            .resolve(Some(&server))
            .is_none());
        let own = serde_json::to_string(&Rig::identity((32, 24))).unwrap();
        let got = RigChoice::parse(&own)
            .unwrap()
            .resolve(Some(&server))
            .unwrap();
        assert_eq!(got.size, [32, 24]);
        let e = RigChoice::parse("{\"version\": 7}").unwrap_err();
        assert_eq!(e.code, "bad_rig");
        assert!(e.message.contains("version 7"), "{}", e.message);
    }

    #[test]
    fn sync_offsets_parse_override_the_rigs_or_name_the_problem() {
        assert_eq!(parse_sync_offset(" -0.08 ").unwrap(), -0.08);
        for bad in ["0.6", "-0.51", "NaN", "inf", "late"] {
            let e = parse_sync_offset(bad).unwrap_err();
            assert_eq!(e.status, axum::http::StatusCode::BAD_REQUEST, "{bad}");
            assert!(e.message.starts_with("sync_offset: "), "{}", e.message);
        }
        let mut rig = Rig::identity((16, 16));
        rig.sync_offset = 0.1;
        assert_eq!(resolve_sync_offset(None, None), 0.0);
        assert_eq!(resolve_sync_offset(None, Some(&rig)), 0.1);
        assert_eq!(resolve_sync_offset(Some(0.0), Some(&rig)), 0.0);
        assert_eq!(resolve_sync_offset(Some(-0.2), None), -0.2);
    }
}
