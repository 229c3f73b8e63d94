//! `WarpedContextNet` (parameters `warped_context_net.*`, shared by both RS images): a feature
//! pyramid whose levels are warped to the three GS slots by the (downscaled) flows (§3.4).

use super::layers::{resize, ConvAct, ConvDs};
use crate::warp::multi_warp_clamped;
use tch::nn::{self, Module};
use tch::Tensor;

#[derive(Debug)]
pub struct ContextNet {
    down: Vec<ConvDs>,
    fuse: Vec<ConvAct>,
}

impl ContextNet {
    /// `c`: base width (official 32). Levels have `c, 2c, 4c, 8c` channels.
    pub fn new(p: &nn::Path, c: i64) -> Self {
        let down = vec![
            ConvDs::new(&(p / "conv0_0"), 3, c),
            ConvDs::new(&(p / "conv1_0"), c, c),
            ConvDs::new(&(p / "conv2_0"), c, 2 * c),
            ConvDs::new(&(p / "conv3_0"), 2 * c, 4 * c),
            ConvDs::new(&(p / "conv4_0"), 4 * c, 8 * c),
        ];
        let fuse = (1..=4)
            .map(|l| {
                let cl = c << (l - 1);
                ConvAct::new(&(p / format!("conv{l}_1")), 3 * cl, cl, 1, 1, 0)
            })
            .collect();
        Self { down, fuse }
    }

    /// * `img`: `[B, 3, H, W]`
    /// * `flow`: `[B, 6, H/2, W/2]` (three flow pairs of this image)
    /// * returns `[c1 [B,c,H/4], c2 [B,2c,H/8], c3 [B,4c,H/16], c4 [B,8c,H/32]]`
    pub fn forward(&self, img: &Tensor, flow: &Tensor) -> Vec<Tensor> {
        let mut x = self.down[1].forward(&self.down[0].forward(img));
        let mut f = flow.shallow_clone();
        let mut out = Vec::with_capacity(4);
        for level in 0..4 {
            if level > 0 {
                x = self.down[level + 1].forward(&x);
            }
            f = resize(&f, 1, 2) * 0.5;
            out.push(self.fuse[level].forward(&multi_warp_clamped(&x, &f)));
        }
        out
    }
}
