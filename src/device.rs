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

/// Whether this CPU computes bfloat16 natively (x86-64: AVX-512 BF16, which AMX CPUs have too,
/// or AVX-NE-CONVERT; aarch64: the BF16 extension). Without it libtorch emulates bf16
/// convolutions, measured 15× slower than f32 on an AVX2-only EPYC (lite preset, 128×128).
pub fn cpu_has_native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
            || std::arch::is_x86_feature_detected!("avxneconvert")
    }
    #[cfg(target_arch = "aarch64")]
    {
        std::arch::is_aarch64_feature_detected!("bf16")
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// Warns (once per process) when bf16 is asked for on a CPU that only emulates it.
pub fn warn_if_emulated_bf16(device: Device) {
    static WARNED: std::sync::Once = std::sync::Once::new();
    if device == Device::Cpu && !cpu_has_native_bf16() {
        WARNED.call_once(|| {
            tracing::warn!(
                "bf16 on this CPU is emulated (no AVX-512 BF16, AMX or AVX-NE-CONVERT): expect the \
                 network to run many times slower than with --precision f32"
            );
        });
    }
}
