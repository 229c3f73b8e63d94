//! Wire schemas generated from `proto/` at build time (protox + prost-build).
//!
//! [`v1`]: the WebSocket live-correction messages of `GET /v1/stream` (`drsc.v1`).

/// `proto/drsc/v1/stream.proto`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/drsc.v1.rs"));
}

/// The WebSocket subprotocol of [`v1`].
pub const SUBPROTOCOL_V1: &str = "drsc.v1";
