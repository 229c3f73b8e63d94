//! Device selection, decided at run time (CI has no GPU; CUDA builds pick it up when present).

use crate::{Error, Result};
use std::str::FromStr;
use tch::Device;

/// What the user asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// The CPU (default).
    #[default]
    Cpu,
    /// The first CUDA device; an error if none is available.
    Cuda,
    /// CUDA if available, else the CPU.
    Auto,
}

impl DeviceChoice {
    /// Resolves the choice to a device, failing clearly if CUDA was asked for and is absent.
    pub fn resolve(self) -> Result<Device> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Cuda => {
                if tch::Cuda::is_available() {
                    Ok(Device::Cuda(0))
                } else {
                    Err(Error::Device(
                        "--device cuda: no CUDA device is available to libtorch (this build or \
                         machine is CPU-only); use --device cpu or auto"
                            .into(),
                    ))
                }
            }
            DeviceChoice::Auto => Ok(Device::cuda_if_available()),
        }
    }
}

impl FromStr for DeviceChoice {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            "auto" => Ok(Self::Auto),
            _ => Err(Error::InvalidArgument(format!(
                "unknown device {s:?} (expected cpu, cuda or auto)"
            ))),
        }
    }
}

/// A short name for logs and APIs.
pub fn device_name(d: Device) -> String {
    match d {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        Device::Mps => "mps".into(),
        Device::Vulkan => "vulkan".into(),
    }
}
