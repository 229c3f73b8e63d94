//! The command line's spellings of library choices. Library types stay free of `clap`; each
//! flag value maps to its library type here.

use crate::device::DeviceChoice;
use crate::infer::{Method, Precision};
use crate::net::Preset;
use crate::video_correct::SyncOffset;

/// `--preset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PresetArg {
    /// The original SelfDRSC network: 199 tensors, 28,759,160 parameters.
    Official,
    /// The same graph with a third of the flow widths and half the context/fusion widths,
    /// small enough to train on a CPU.
    Lite,
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Official => Preset::Official,
            PresetArg::Lite => Preset::Lite,
        }
    }
}

/// `--device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum DeviceArg {
    /// The CPU (default).
    #[default]
    Cpu,
    /// The first CUDA device; an error if none is available.
    Cuda,
    /// CUDA if available, else the CPU.
    Auto,
}

impl From<DeviceArg> for DeviceChoice {
    fn from(d: DeviceArg) -> Self {
        match d {
            DeviceArg::Cpu => DeviceChoice::Cpu,
            DeviceArg::Cuda => DeviceChoice::Cuda,
            DeviceArg::Auto => DeviceChoice::Auto,
        }
    }
}

impl DeviceArg {
    /// The device, or a clear error when CUDA was asked for and is absent.
    pub fn resolve(self) -> crate::Result<tch::Device> {
        DeviceChoice::from(self).resolve()
    }
}

/// `--precision`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum PrecisionArg {
    /// float32: matches the reference.
    #[default]
    F32,
    /// bfloat16 weights and activations (warps in f32): faster on CPUs with AVX-512 BF16/AMX
    /// and on GPUs, at a small loss of accuracy.
    Bf16,
}

impl From<PrecisionArg> for Precision {
    fn from(p: PrecisionArg) -> Self {
        match p {
            PrecisionArg::F32 => Precision::F32,
            PrecisionArg::Bf16 => Precision::Bf16,
        }
    }
}

/// `--geometric`: how much the geometric corrector does per frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum GeometricArg {
    /// Everything: motion hypotheses at object boundaries and agreement averaging of the views.
    #[default]
    Full,
    /// The fixed point and the exposure-time blend alone: about 1.6× faster for 9 frames at
    /// 640×480, as good on camera motion, 1.2–1.6 dB lower on moving objects.
    Fast,
}

impl From<GeometricArg> for crate::geometric::GeometricParams {
    fn from(g: GeometricArg) -> Self {
        match g {
            GeometricArg::Full => Self::default(),
            GeometricArg::Fast => Self::fast(),
        }
    }
}

/// `--method`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    /// The model in `--model` (SelfDRSC or guided, by its metadata; or demo weights); without
    /// one, the embedded default model unless its recorded evaluation (models/README.md) scored
    /// it below the geometric corrector, in which case the geometric corrector.
    Auto,
    /// The learned SelfDRSC network (`--model`, else the embedded SelfDRSC model).
    Network,
    /// The geometry-guided learned corrector (`--model`, else the embedded default).
    Guided,
    /// The training-free geometric corrector (no weights).
    Geometric,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Auto => Method::Auto,
            MethodArg::Network => Method::Network,
            MethodArg::Guided => Method::Guided,
            MethodArg::Geometric => Method::Geometric,
        }
    }
}

/// Bits per sample of the frames `drsc correct` and `drsc correct-video` write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum DepthArg {
    /// 16-bit PNGs when either input has more than 8 bits per sample (16-bit PNG or TIFF,
    /// float TIFF), else 8-bit: a deep source keeps its precision.
    #[default]
    Auto,
    /// 8-bit PNGs.
    #[value(name = "8")]
    Eight,
    /// 16-bit PNGs.
    #[value(name = "16")]
    Sixteen,
}

impl DepthArg {
    /// The depth asked for; `None` for `auto`.
    pub fn fixed(self) -> Option<crate::imageio::Depth> {
        match self {
            Self::Auto => None,
            other => Some(other.resolve(8)),
        }
    }

    /// The depth for inputs of `bits` per sample (the deeper of the two).
    pub fn resolve(self, bits: u8) -> crate::imageio::Depth {
        use crate::imageio::Depth;
        match self {
            Self::Auto => Depth::keeping(bits),
            Self::Eight => Depth::Eight,
            Self::Sixteen => Depth::Sixteen,
        }
    }
}

/// `--sync-offset` of `correct-video` and `stream`: `auto` (estimated on the pairs) or a number
/// of readouts.
pub fn parse_sync(s: &str) -> std::result::Result<SyncOffset, String> {
    if s == "auto" {
        return Ok(SyncOffset::Estimate);
    }
    s.parse::<f64>()
        .map(SyncOffset::Fixed)
        .map_err(|_| format!("{s:?} is neither `auto` nor a number of readouts"))
}
