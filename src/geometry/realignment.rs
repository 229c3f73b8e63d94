//! How a pair's b2t view was resampled onto t2b (a misaligned rig), as clients are told it.

/// How a pair's b2t view was resampled onto t2b before its correction (`frames.json`, the
/// WebSocket `PairDone`): b2t showed t2b's pixel `(x, y)` at `(x, y) + (tx + scale·dx −
/// rotation·dy, ty + rotation·dx + scale·dy)`, `(dx, dy)` from the frame's centre.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Realignment {
    pub tx_px: f64,
    pub ty_px: f64,
    /// Relative scale minus one.
    pub scale: f64,
    pub rotation_deg: f64,
    /// From the stream's pooled estimate (else from this pair alone).
    pub pooled: bool,
}
