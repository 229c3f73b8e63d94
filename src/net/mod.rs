//! The DRSC network `RSG` of SelfDRSC (Shang et al., ICCV 2023), whose architecture is IFED's
//! (Zhong et al., "Bringing rolling shutter images alive with dual reversed distortion").
//!
//! One forward call maps a dual reversed RS pair and a 6-channel distortion encoding to three GS
//! frames, at the scan times of the encoding's three reference rows (SELFDRSC.md §3).
//! Parameter names are those of the official `state_dict` (`flow_net.*`,
//! `warped_context_net.*`, `ife_net.*`), so converted original checkpoints load unchanged.

pub mod context;
pub mod flownet;
pub mod fusion;
pub mod layers;

use crate::init::ParamKind;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use tch::nn;
use tch::Tensor;

use context::ContextNet;
use flownet::{FlowNet, FlowNetOutput};
use fusion::FusionNet;
use layers::resize;

/// Number of GS frames one forward call produces (`num_frames` of the official code).
pub const SLOTS: usize = 3;

/// Channel widths of the network. The graph is the same for every config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct NetConfig {
    /// IFBlock widths `c` of `flow_net.block0..3`.
    pub flow_channels: [i64; 4],
    /// Base width of `warped_context_net` (levels `c, 2c, 4c, 8c`).
    pub context_channels: i64,
    /// Base width of `ife_net`.
    pub fusion_channels: i64,
}

/// Named configurations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The original SelfDRSC network: 199 tensors, 28,759,160 parameters.
    Official,
    /// The same graph with a third of the flow widths and half the context/fusion widths,
    /// small enough to train on a CPU.
    Lite,
}

impl Preset {
    pub fn config(self) -> NetConfig {
        match self {
            Preset::Official => NetConfig {
                flow_channels: [192, 128, 96, 48],
                context_channels: 32,
                fusion_channels: 32,
            },
            Preset::Lite => NetConfig {
                flow_channels: [64, 48, 32, 16],
                context_channels: 16,
                fusion_channels: 16,
            },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Preset::Official => "official",
            Preset::Lite => "lite",
        }
    }

    /// The preset whose config equals `cfg`, if any.
    pub fn of(cfg: &NetConfig) -> Option<Preset> {
        [Preset::Official, Preset::Lite]
            .into_iter()
            .find(|p| p.config() == *cfg)
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "official" => Ok(Preset::Official),
            "lite" => Ok(Preset::Lite),
            _ => Err(crate::Error::InvalidArgument(format!(
                "unknown preset {s:?} (expected official or lite)"
            ))),
        }
    }
}

/// Network outputs.
#[derive(Debug)]
pub struct DrscOutput {
    /// `[B, 9, H, W]`: GS frames of the three slots (3 channels each), in [0, 1].
    pub gs: Tensor,
    /// `[F1, F2, F3, F4]`, each `[B, 12, H/2, W/2]` (the flow-smoothness loss reads all four).
    pub flows: Vec<Tensor>,
}

/// Outputs plus intermediates, for parity tests against the reference.
#[derive(Debug)]
pub struct DrscTrace {
    pub out: DrscOutput,
    pub flow_net: FlowNetOutput,
    /// Context pyramids of t2b and b2t (4 levels each).
    pub context_t2b: Vec<Tensor>,
    pub context_b2t: Vec<Tensor>,
    /// Full-resolution flows fed to the fusion net, `[B, 6, H, W]` each.
    pub fusion_flow_t2b: Tensor,
    pub fusion_flow_b2t: Tensor,
}

/// The DRSC network. Build on a [`nn::VarStore`] root; load weights with [`crate::weights`].
#[derive(Debug)]
pub struct Drsc {
    cfg: NetConfig,
    flow_net: FlowNet,
    context: ContextNet,
    fusion: FusionNet,
}

impl Drsc {
    pub fn new(root: &nn::Path, cfg: NetConfig) -> Self {
        Self {
            cfg,
            flow_net: FlowNet::new(&(root / "flow_net"), cfg.flow_channels),
            context: ContextNet::new(&(root / "warped_context_net"), cfg.context_channels),
            fusion: FusionNet::new(
                &(root / "ife_net"),
                cfg.fusion_channels,
                cfg.context_channels,
            ),
        }
    }

    pub fn config(&self) -> NetConfig {
        self.cfg
    }

    /// * `x`: `[B, 2, 3, H, W]` = `[t2b, b2t]`, BGR in [0, 1], H and W multiples of 32
    /// * `enc`: `[B, 6, H, W]` distortion encoding (see [`crate::geometry::encoding_tensor`])
    pub fn forward(&self, x: &Tensor, enc: &Tensor) -> DrscOutput {
        self.forward_trace(x, enc).out
    }

    /// The flow net alone (what [`Drsc::forward`] computes first): the four flow estimates of
    /// `x` `[B, 2, 3, H, W]` with `enc` `[B, 6, H, W]`.
    pub fn flows(&self, x: &Tensor, enc: &Tensor) -> FlowNetOutput {
        self.flows_upto(x, enc, 4)
    }

    /// [`Drsc::flows`] through the flow net's first `n` blocks (1..=4): estimates `F1..Fn`.
    pub fn flows_upto(&self, x: &Tensor, enc: &Tensor, n: usize) -> FlowNetOutput {
        self.flow_net
            .forward_blocks(&x.select(1, 0), &x.select(1, 1), enc, n)
    }

    /// [`Drsc::forward`] keeping the intermediates.
    pub fn forward_trace(&self, x: &Tensor, enc: &Tensor) -> DrscTrace {
        let x_t2b = x.select(1, 0);
        let x_b2t = x.select(1, 1);
        let fno = self.flow_net.forward(&x_t2b, &x_b2t, enc);
        let f4 = &fno.flows[3];
        let ft = f4.narrow(1, 0, 6);
        let fb = f4.narrow(1, 6, 6);
        let context_t2b = self.context.forward(&x_t2b, &ft);
        let context_b2t = self.context.forward(&x_b2t, &fb);
        let fusion_flow_t2b = resize(&ft, 2, 1) * 2.0;
        let fusion_flow_b2t = resize(&fb, 2, 1) * 2.0;
        let gs = self.fusion.forward(
            &x_t2b,
            &x_b2t,
            &fusion_flow_t2b,
            &fusion_flow_b2t,
            &context_t2b,
            &context_b2t,
        );
        DrscTrace {
            out: DrscOutput {
                gs,
                flows: fno.flows.iter().map(|t| t.shallow_clone()).collect(),
            },
            flow_net: fno,
            context_t2b,
            context_b2t,
            fusion_flow_t2b,
            fusion_flow_b2t,
        }
    }
}

/// Total number of parameter elements in a var store.
pub fn parameter_count(vs: &nn::VarStore) -> i64 {
    vs.variables().values().map(|t| t.numel() as i64).sum()
}

/// Whether the parameter `name` of the DRSC network is a ConvTranspose2d weight
/// (layout `[in, out, kh, kw]`, which changes its fan-in).
pub fn is_transposed_conv_weight(name: &str) -> bool {
    (name.starts_with("flow_net.block") && name.ends_with(".conv1.weight"))
        || (name.starts_with("ife_net.up") && name.ends_with(".0.weight"))
        || name == "ife_net.conv1.0.weight"
}

/// Classifier of the DRSC network's parameters for [`crate::init`].
pub fn param_kind(name: &str, shape: &[i64]) -> ParamKind {
    if name.ends_with(".bias") {
        ParamKind::Bias
    } else if shape.len() == 1 {
        ParamKind::Prelu
    } else if is_transposed_conv_weight(name) {
        ParamKind::TransposedConv
    } else {
        ParamKind::Conv
    }
}
