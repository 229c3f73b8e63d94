//! Conv building blocks with the official parameter layout: in the official `conv()`/`deconv()`
//! sequentials `.0` is the convolution and `.1` the per-channel PReLU.

use tch::nn::{self, Module};
use tch::Tensor;

/// Conv2d (with bias) + optional per-channel PReLU, registered as `p/0` and `p/1/weight`.
#[derive(Debug)]
pub struct ConvAct {
    conv: nn::Conv2D,
    slope: Option<Tensor>,
}

impl ConvAct {
    /// `conv(k, stride, pad) + PReLU(cout)`, the official `conv()` helper.
    pub fn new(p: &nn::Path, cin: i64, cout: i64, k: i64, stride: i64, pad: i64) -> Self {
        let cfg = nn::ConvConfig {
            stride,
            padding: pad,
            ..Default::default()
        };
        let conv = nn::conv2d(p / "0", cin, cout, k, cfg);
        let slope = Some((p / "1").var("weight", &[cout], nn::Init::Const(0.25)));
        Self { conv, slope }
    }

    /// `conv(k, stride, pad)` without activation, still under `p/0` (official `conv_wo_act`).
    pub fn plain(p: &nn::Path, cin: i64, cout: i64, k: i64, stride: i64, pad: i64) -> Self {
        let cfg = nn::ConvConfig {
            stride,
            padding: pad,
            ..Default::default()
        };
        Self {
            conv: nn::conv2d(p / "0", cin, cout, k, cfg),
            slope: None,
        }
    }
}

impl Module for ConvAct {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = self.conv.forward(x);
        match &self.slope {
            Some(s) => y.prelu(s),
            None => y,
        }
    }
}

/// ConvTranspose2d(k4, s2, p1, bias) + PReLU, the official `deconv()` helper (`p/0`, `p/1`).
#[derive(Debug)]
pub struct DeconvAct {
    deconv: nn::ConvTranspose2D,
    slope: Tensor,
}

impl DeconvAct {
    pub fn new(p: &nn::Path, cin: i64, cout: i64) -> Self {
        Self {
            deconv: deconv4x2(&(p / "0"), cin, cout),
            slope: (p / "1").var("weight", &[cout], nn::Init::Const(0.25)),
        }
    }
}

impl Module for DeconvAct {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.deconv.forward(x).prelu(&self.slope)
    }
}

/// A bare ConvTranspose2d(k4, s2, p1, bias) registered directly under `p` (`p/weight`, `p/bias`).
pub fn deconv4x2(p: &nn::Path, cin: i64, cout: i64) -> nn::ConvTranspose2D {
    let cfg = nn::ConvTransposeConfig {
        stride: 2,
        padding: 1,
        ..Default::default()
    };
    nn::conv_transpose2d(p, cin, cout, 4, cfg)
}

/// `ConvDS(a, b)`: conv3×3 s2 + PReLU then conv3×3 s1 + PReLU (`p/conv1`, `p/conv2`).
#[derive(Debug)]
pub struct ConvDs {
    conv1: ConvAct,
    conv2: ConvAct,
}

impl ConvDs {
    pub fn new(p: &nn::Path, cin: i64, cout: i64) -> Self {
        Self {
            conv1: ConvAct::new(&(p / "conv1"), cin, cout, 3, 2, 1),
            conv2: ConvAct::new(&(p / "conv2"), cout, cout, 3, 1, 1),
        }
    }
}

impl Module for ConvDs {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.conv2.forward(&self.conv1.forward(x))
    }
}

/// Bilinear resize by an exact factor (`align_corners=False`, no antialias), `[N,C,H,W]`.
pub fn resize(x: &Tensor, num: i64, den: i64) -> Tensor {
    let s = x.size();
    let (h, w) = (s[2] * num / den, s[3] * num / den);
    x.upsample_bilinear2d([h, w], false, None, None)
}
