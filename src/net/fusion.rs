//! `IFEDNet` (parameters `ife_net.*`): the U-Net that fuses the warped RS images, flows and
//! context features into the three GS frames (SELFDRSC.md §3.5).

use super::layers::{ConvDs, DeconvAct};
use crate::warp::multi_warp_clamped;
use tch::nn::{self, Module};
use tch::Tensor;

#[derive(Debug)]
pub struct FusionNet {
    conv0: ConvDs,
    down: Vec<ConvDs>,
    up: Vec<DeconvAct>,
    conv1: DeconvAct,
}

impl FusionNet {
    /// `c`: base width (official 32); `cc`: the context net's base width (official 32).
    pub fn new(p: &nn::Path, c: i64, cc: i64) -> Self {
        let conv0 = ConvDs::new(&(p / "conv0"), 30, c);
        let down = vec![
            ConvDs::new(&(p / "down0"), c, 2 * c),
            ConvDs::new(&(p / "down1"), 2 * c + 2 * cc, 4 * c),
            ConvDs::new(&(p / "down2"), 4 * c + 4 * cc, 8 * c),
            ConvDs::new(&(p / "down3"), 8 * c + 8 * cc, 16 * c),
        ];
        let up = vec![
            DeconvAct::new(&(p / "up0"), 16 * c + 16 * cc, 8 * c),
            DeconvAct::new(&(p / "up1"), 16 * c, 4 * c),
            DeconvAct::new(&(p / "up2"), 8 * c, 2 * c),
            DeconvAct::new(&(p / "up3"), 4 * c, c),
        ];
        let conv1 = DeconvAct::new(&(p / "conv1"), c, 12);
        Self {
            conv0,
            down,
            up,
            conv1,
        }
    }

    /// * `img_t2b`, `img_b2t`: `[B, 3, H, W]`
    /// * `flow_t2b`, `flow_b2t`: `[B, 6, H, W]` full-resolution flows
    /// * `c_t2b`, `c_b2t`: context pyramids from [`super::context::ContextNet`]
    /// * returns `[B, 9, H, W]`: GS frames for the three slots, each clamped to [0, 1]
    pub fn forward(
        &self,
        img_t2b: &Tensor,
        img_b2t: &Tensor,
        flow_t2b: &Tensor,
        flow_b2t: &Tensor,
        c_t2b: &[Tensor],
        c_b2t: &[Tensor],
    ) -> Tensor {
        let wt = multi_warp_clamped(img_t2b, flow_t2b);
        let wb = multi_warp_clamped(img_b2t, flow_b2t);
        let d0 = self.down[0].forward(
            &self
                .conv0
                .forward(&Tensor::cat(&[&wt, &wb, flow_t2b, flow_b2t], 1)),
        );
        let d1 = self.down[1].forward(&Tensor::cat(&[&d0, &c_t2b[0], &c_b2t[0]], 1));
        let d2 = self.down[2].forward(&Tensor::cat(&[&d1, &c_t2b[1], &c_b2t[1]], 1));
        let d3 = self.down[3].forward(&Tensor::cat(&[&d2, &c_t2b[2], &c_b2t[2]], 1));
        let o = self.up[0].forward(&Tensor::cat(&[&d3, &c_t2b[3], &c_b2t[3]], 1));
        let o = self.up[1].forward(&Tensor::cat(&[&o, &d2], 1));
        let o = self.up[2].forward(&Tensor::cat(&[&o, &d1], 1));
        let o = self.up[3].forward(&Tensor::cat(&[&o, &d0], 1));
        let o = self.conv1.forward(&o);
        let res = o.narrow(1, 0, 9).sigmoid() * 2.0 - 1.0;
        let s = wt.size();
        let (n, h, w) = (s[0], s[2], s[3]);
        let mask = o.narrow(1, 9, 3).sigmoid().reshape([n, 3, 1, h, w]);
        let wt = wt.reshape([n, 3, 3, h, w]);
        let wb = wb.reshape([n, 3, 3, h, w]);
        let blend = (&mask * wt + (-&mask + 1.0) * wb).reshape([n, 9, h, w]);
        (blend + res).clamp(0.0, 1.0)
    }
}
