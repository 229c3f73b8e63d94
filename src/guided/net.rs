//! The guided model's two small networks:
//!
//! * [`MotionNet`], once per pair on the velocity grid: a three-level encoder–decoder that reads
//!   both views, both velocity fields and what the geometric corrector renders from each view at
//!   mid-readout, and predicts a bounded residual of each view's velocity (the geometric field
//!   is too smooth across motion boundaries: this is where the gain is). Its decoder's last
//!   features also go to the head.
//! * [`BlendHead`], once per frame on the offset grid: reads the two corrected candidates at `t`,
//!   their mismatch in exposure time and the motion features, and predicts a logit that shifts
//!   the blend between the views (visibility) and a bounded RGB residual (what neither view
//!   shows).
//!
//! Both end in a zero-initialised convolution, so an untrained model renders exactly the
//! geometric corrector's frames.

use super::GuidedConfig;
use tch::nn::{self, Module};
use tch::Tensor;

/// Input channels of [`MotionNet`]: both views (6), both velocities (4), both mid-readout
/// candidates (6), their absolute difference (1), the row time of t2b (1).
pub const MOTION_INPUTS: i64 = 18;
/// Input channels of [`BlendHead`] besides the motion features: both candidates (6), their
/// absolute difference (1), both exposure mismatches (2), `t` (1).
pub const HEAD_INPUTS: i64 = 10;

fn conv(p: nn::Path, cin: i64, cout: i64, stride: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        stride,
        padding: 1,
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, 3, cfg)
}

fn zero_conv(p: nn::Path, cin: i64, cout: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        padding: 1,
        ws_init: nn::Init::Const(0.0),
        bs_init: nn::Init::Const(0.0),
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, 3, cfg)
}

fn act(x: Tensor) -> Tensor {
    x.leaky_relu()
}

fn resize(x: &Tensor, like: &Tensor) -> Tensor {
    let (s, t) = (x.size(), like.size());
    if (s[2], s[3]) == (t[2], t[3]) {
        return x.shallow_clone();
    }
    x.upsample_bilinear2d([t[2], t[3]], false, None, None)
}

/// The per-pair motion network.
#[derive(Debug)]
pub struct MotionNet {
    e1: nn::Conv2D,
    e1b: nn::Conv2D,
    e2: nn::Conv2D,
    e2b: nn::Conv2D,
    e3: nn::Conv2D,
    e3b: nn::Conv2D,
    d2: nn::Conv2D,
    d1: nn::Conv2D,
    out: nn::Conv2D,
    max_dv: f64,
}

impl MotionNet {
    pub fn new(p: &nn::Path, cfg: &GuidedConfig) -> Self {
        let [c1, c2, c3] = cfg.widths;
        Self {
            e1: conv(p / "e1", MOTION_INPUTS, c1, 2),
            e1b: conv(p / "e1b", c1, c1, 1),
            e2: conv(p / "e2", c1, c2, 2),
            e2b: conv(p / "e2b", c2, c2, 1),
            e3: conv(p / "e3", c2, c3, 2),
            e3b: conv(p / "e3b", c3, c3, 1),
            d2: conv(p / "d2", c3 + c2, c2, 1),
            d1: conv(p / "d1", c2 + c1, c1, 1),
            out: zero_conv(p / "out", c1, 4),
            max_dv: cfg.max_dv,
        }
    }

    /// `x`: `[B, MOTION_INPUTS, h, w]` on the velocity grid → (velocity residuals `[B, 4, h, w]`
    /// (t2b u, v, b2t u, v; grid pixels per readout, within ±`max_dv`), features
    /// `[B, c1, h/2, w/2]`).
    pub fn forward(&self, x: &Tensor) -> (Tensor, Tensor) {
        let e1 = act(self.e1b.forward(&act(self.e1.forward(x))));
        let e2 = act(self.e2b.forward(&act(self.e2.forward(&e1))));
        let e3 = act(self.e3b.forward(&act(self.e3.forward(&e2))));
        let d2 = act(self.d2.forward(&Tensor::cat(&[resize(&e3, &e2), e2], 1)));
        let d1 = act(self.d1.forward(&Tensor::cat(&[resize(&d2, &e1), e1], 1)));
        let raw = self.out.forward(&d1);
        let dv = resize(&raw, x).tanh() * self.max_dv;
        (dv, d1)
    }
}

/// The per-frame blend head.
#[derive(Debug)]
pub struct BlendHead {
    h1: nn::Conv2D,
    out: nn::Conv2D,
    max_logit: f64,
    max_residual: f64,
}

impl BlendHead {
    pub fn new(p: &nn::Path, cfg: &GuidedConfig) -> Self {
        let c1 = cfg.widths[0];
        Self {
            h1: conv(p / "h1", HEAD_INPUTS + c1, cfg.head, 1),
            out: zero_conv(p / "out", cfg.head, 4),
            max_logit: cfg.max_logit,
            max_residual: cfg.max_residual,
        }
    }

    /// `x`: `[B, HEAD_INPUTS + c1, gh, gw]` → (logit `[B, 1, gh, gw]`, residual `[B, 3, gh, gw]`).
    pub fn forward(&self, x: &Tensor) -> (Tensor, Tensor) {
        let raw = self.out.forward(&act(self.h1.forward(x)));
        let logit = raw.narrow(1, 0, 1).tanh() * self.max_logit;
        let res = raw.narrow(1, 1, 3).tanh() * self.max_residual;
        (logit, res)
    }
}
