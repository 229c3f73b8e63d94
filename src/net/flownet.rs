//! `FlowNetMulCatFusion` (parameters `flow_net.*`): four IFBlocks that estimate, for each of the
//! two RS images, the flows to the three GS slot frames (SELFDRSC.md §3.2–§3.3).

use super::layers::{deconv4x2, resize, ConvAct};
use crate::warp::multi_warp_clamped;
use tch::nn::{self, Module};
use tch::Tensor;

/// `IFBlock(in, s, c)`: works at 1/(4s) of its input, returns 12 flow channels at H/2.
#[derive(Debug)]
pub struct IfBlock {
    scale: i64,
    conv0: [ConvAct; 2],
    convblock: Vec<ConvAct>,
    conv1: nn::ConvTranspose2D,
}

impl IfBlock {
    pub fn new(p: &nn::Path, cin: i64, scale: i64, c: i64) -> Self {
        let p0 = p / "conv0";
        let conv0 = [
            ConvAct::new(&(&p0 / "0"), cin, c, 3, 2, 1),
            ConvAct::new(&(&p0 / "1"), c, 2 * c, 3, 2, 1),
        ];
        let pb = p / "convblock";
        let convblock = (0..6)
            .map(|i| ConvAct::new(&(&pb / i), 2 * c, 2 * c, 3, 1, 1))
            .collect();
        let conv1 = deconv4x2(&(p / "conv1"), 2 * c, 12);
        Self {
            scale,
            conv0,
            convblock,
            conv1,
        }
    }

    /// `x`: `[B, in, H, W]` → `[B, 12, H/2, W/2]`. Flow values are *not* rescaled by `s`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut y = if self.scale != 1 {
            resize(x, 1, self.scale)
        } else {
            x.shallow_clone()
        };
        for c in &self.conv0 {
            y = c.forward(&y);
        }
        for c in &self.convblock {
            y = c.forward(&y);
        }
        let f = self.conv1.forward(&y);
        if self.scale != 1 {
            resize(&f, self.scale, 1)
        } else {
            f
        }
    }
}

/// Everything the flow net computes, for parity tests and training.
#[derive(Debug)]
pub struct FlowNetOutput {
    /// `[F1, F2, F3, F4]`, each `[B, 12, H/2, W/2]`; F4 is the final flow.
    pub flows: Vec<Tensor>,
    /// Raw block outputs `V0..V3` (`V0` before the encoding multiplication), `[B, 12, H/2, W/2]`.
    pub blocks: Vec<Tensor>,
    /// `Drep⊙V0 + V1 + V2 + V3` (the official `velocity`).
    pub velocity: Tensor,
}

#[derive(Debug)]
pub struct FlowNet {
    blocks: Vec<IfBlock>,
    fuse: Vec<ConvAct>,
}

impl FlowNet {
    /// `channels`: the IFBlock widths `c` (official 192, 128, 96, 48).
    pub fn new(p: &nn::Path, channels: [i64; 4]) -> Self {
        let scales = [8, 4, 2, 1];
        let mut blocks = Vec::new();
        let mut fuse = Vec::new();
        for i in 0..4 {
            let cin = if i == 0 { 12 } else { 36 };
            blocks.push(IfBlock::new(
                &(p / format!("block{i}")),
                cin,
                scales[i],
                channels[i],
            ));
            fuse.push(ConvAct::plain(&(p / format!("conv{i}")), 12, 12, 1, 1, 0));
        }
        Self { blocks, fuse }
    }

    /// * `x_t2b`, `x_b2t`: `[B, 3, H, W]`
    /// * `enc`: `[B, 6, H, W]` distortion encoding
    pub fn forward(&self, x_t2b: &Tensor, x_b2t: &Tensor, enc: &Tensor) -> FlowNetOutput {
        self.forward_blocks(x_t2b, x_b2t, enc, 4)
    }

    /// [`FlowNet::forward`] through the first `n` blocks only (1..=4): `flows` and `blocks`
    /// hold `n` entries (training the coarse blocks alone is cheaper: block3 is the one at full
    /// resolution).
    pub fn forward_blocks(
        &self,
        x_t2b: &Tensor,
        x_b2t: &Tensor,
        enc: &Tensor,
        n: usize,
    ) -> FlowNetOutput {
        let s = enc.size();
        let (b, hh, wh) = (s[0], s[2] / 2, s[3] / 2);
        let enc_ds = resize(enc, 1, 2);
        // Drep: encoding channel k multiplies flow pair k (channels 2k, 2k+1).
        let drep = enc_ds
            .unsqueeze(2)
            .expand([b, 6, 2, hh, wh], false)
            .reshape([b, 12, hh, wh]);
        let x = Tensor::cat(&[x_t2b, x_b2t], 1);
        let v0 = self.blocks[0].forward(&Tensor::cat(&[&x, enc], 1));
        // The official `_mul_encoding` multiplies block0's output in place, so every later use of
        // "flow0" sees Drep⊙V0 (SELFDRSC.md §3.3): reproduce the aliasing.
        let a = &v0 * &drep;
        let mut flows = vec![self.fuse[0].forward(&a)];
        let mut acc = a.shallow_clone();
        let mut blocks = vec![v0];
        for eta in 1..n.clamp(1, 4) {
            let prev = &flows[eta - 1];
            let up = resize(prev, 2, 1) * 2.0;
            let wt = multi_warp_clamped(x_t2b, &up.narrow(1, 0, 6));
            let wb = multi_warp_clamped(x_b2t, &up.narrow(1, 6, 6));
            let v = self.blocks[eta].forward(&Tensor::cat(&[&wt, &wb, enc, &up], 1));
            acc = &acc + &v;
            flows.push(self.fuse[eta].forward(&(&acc * &drep)));
            blocks.push(v);
        }
        FlowNetOutput {
            flows,
            blocks,
            velocity: acc,
        }
    }
}
