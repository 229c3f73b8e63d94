//! [`ModelInfo`]: what a corrector reports about itself (`/v1/models`, `frames.json`, logs).

use crate::device::device_name;
use crate::net::NetConfig;
use serde::Serialize;
use tch::Device;

/// Which corrector serves and where its weights came from.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ModelInfo {
    /// `network` (the learned DRSC model) or `geometric` (training-free, no weights).
    pub method: String,
    /// Preset name, `custom`, or `none` for the geometric corrector.
    pub preset: String,
    /// The network's widths (absent for the geometric corrector).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub config: Option<NetConfig>,
    pub parameters: i64,
    /// File path, `embedded:<name>`, or `deterministic` (untrained test weights).
    pub source: String,
    pub device: String,
    /// The geometric corrector's mode: `full`, `fast` or `custom` (absent for the others).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    /// Whether it models the cameras' trigger offset (REST `sync_offset`, a stream's
    /// `Config.sync_offset` and `estimate_sync_offset`); a corrector that does not assumes
    /// cameras that start reading together and refuses a non-zero offset.
    pub sync_offset: bool,
}

impl ModelInfo {
    /// The description of the training-free geometric corrector (default mode) on `device`.
    pub fn geometric(device: Device) -> Self {
        Self::geometric_mode(device, "full")
    }

    /// … in `mode` ([`crate::geometric::GeometricParams::mode_name`]).
    pub fn geometric_mode(device: Device, mode: &str) -> Self {
        Self {
            method: "geometric".into(),
            preset: "none".into(),
            config: None,
            parameters: 0,
            source: "training-free".into(),
            device: device_name(device),
            mode: Some(mode.into()),
            sync_offset: true,
        }
    }
}
