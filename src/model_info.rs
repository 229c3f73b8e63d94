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
}

impl ModelInfo {
    /// The description of the training-free geometric corrector on `device`.
    pub fn geometric(device: Device) -> Self {
        Self {
            method: "geometric".into(),
            preset: "none".into(),
            config: None,
            parameters: 0,
            source: "training-free".into(),
            device: device_name(device),
        }
    }
}
