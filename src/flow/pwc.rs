//! PWC-Net (Sun et al., CVPR 2018) as the original uses it: sniklaus' `pytorch-pwc` `Network`
//! wrapped by SelfDRSC's `Flow_PWC` (SELFDRSC.md §5.2). Parameter names are the keys of the
//! pretrained `network-default.pytorch` (`moduleExtractor.moduleOne.0.weight`, …,
//! `moduleRefiner.moduleMain.12.bias`; 126 tensors, 9,374,274 parameters), so converted weights
//! load unchanged. The network is frozen but differentiable with respect to its inputs.

use super::correlation::correlation;
use super::FlowEstimator;
use crate::init::{fill_deterministic, ParamKind};
use crate::warp::warp_zeros_masked;
use crate::weights::WeightsFile;
use crate::Result;
use std::path::Path;
use tch::nn::{self, Module};
use tch::{Device, Tensor};

const SLOPE: f64 = 0.1;

/// `leaky_relu(x, 0.1)`: `x` where `x > 0`, else `0.1·x` (tch's `leaky_relu` has no slope).
fn lrelu(x: &Tensor) -> Tensor {
    x.where_self(&x.gt(0.0), &(x * SLOPE))
}

fn conv(p: nn::Path, cin: i64, cout: i64, dilation: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        padding: dilation,
        dilation,
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, 3, cfg)
}

fn conv_s2(p: nn::Path, cin: i64, cout: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        stride: 2,
        padding: 1,
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, 3, cfg)
}

fn deconv(p: nn::Path, cin: i64, cout: i64) -> nn::ConvTranspose2D {
    let cfg = nn::ConvTransposeConfig {
        stride: 2,
        padding: 1,
        ..Default::default()
    };
    nn::conv_transpose2d(p, cin, cout, 4, cfg)
}

/// Six levels of [conv s2, conv, conv] with LeakyReLU(0.1) (`moduleExtractor`).
#[derive(Debug)]
struct Extractor {
    levels: Vec<[nn::Conv2D; 3]>,
}

const LEVEL_NAMES: [&str; 6] = [
    "moduleOne",
    "moduleTwo",
    "moduleThr",
    "moduleFou",
    "moduleFiv",
    "moduleSix",
];

impl Extractor {
    fn new(p: &nn::Path) -> Self {
        let ch = [3, 16, 32, 64, 96, 128, 196];
        let levels = (0..6)
            .map(|i| {
                let q = p / LEVEL_NAMES[i];
                [
                    conv_s2(&q / "0", ch[i], ch[i + 1]),
                    conv(&q / "2", ch[i + 1], ch[i + 1], 1),
                    conv(&q / "4", ch[i + 1], ch[i + 1], 1),
                ]
            })
            .collect();
        Self { levels }
    }

    /// `[N, 3, H, W]` → the six feature maps at 1/2 … 1/64.
    fn forward(&self, x: &Tensor) -> Vec<Tensor> {
        let mut out = Vec::with_capacity(6);
        let mut y = x.shallow_clone();
        for l in &self.levels {
            for c in l {
                y = lrelu(&c.forward(&y));
            }
            out.push(y.shallow_clone());
        }
        out
    }
}

/// One decoder level L ∈ {6, …, 2} (`moduleSix` … `moduleTwo`).
#[derive(Debug)]
struct Decoder {
    /// `(moduleUpflow, moduleUpfeat, backward scale)` for L < 6.
    up: Option<(nn::ConvTranspose2D, nn::ConvTranspose2D, f64)>,
    dense: Vec<nn::Conv2D>,
    out: nn::Conv2D,
}

/// Input channels of decoder level L: `[_, _, 117, 149, 181, 213, 81][L]`.
fn decoder_channels(level: usize) -> i64 {
    [
        0,
        0,
        81 + 32 + 4,
        81 + 64 + 4,
        81 + 96 + 4,
        81 + 128 + 4,
        81,
    ][level]
}

const DENSE: [i64; 5] = [128, 128, 96, 64, 32];

impl Decoder {
    fn new(p: &nn::Path, level: usize) -> Self {
        let cur = decoder_channels(level);
        let up = (level < 6).then(|| {
            let prev = decoder_channels(level + 1) + DENSE.iter().sum::<i64>();
            let scale = [0.0, 0.0, 5.0, 2.5, 1.25, 0.625][level];
            (
                deconv(p / "moduleUpflow", 2, 2),
                deconv(p / "moduleUpfeat", prev, 2),
                scale,
            )
        });
        let names = [
            "moduleOne",
            "moduleTwo",
            "moduleThr",
            "moduleFou",
            "moduleFiv",
        ];
        let mut cin = cur;
        let mut dense = Vec::new();
        for (name, n) in names.iter().zip(DENSE) {
            dense.push(conv(p / *name / "0", cin, n, 1));
            cin += n;
        }
        let out = conv(p / "moduleSix" / "0", cin, 2, 1);
        Self { up, dense, out }
    }

    /// Returns `(flow, feat)` in network units (× 20 = pixels of the pre-processed image).
    fn forward(
        &self,
        f1: &Tensor,
        f2: &Tensor,
        prev: Option<&(Tensor, Tensor)>,
    ) -> (Tensor, Tensor) {
        let mut feat = match (prev, &self.up) {
            (Some((pflow, pfeat)), Some((upflow, upfeat, scale))) => {
                let flow = upflow.forward(pflow);
                let upf = upfeat.forward(pfeat);
                let vol = lrelu(&correlation(f1, &warp_zeros_masked(f2, &(&flow * *scale))));
                Tensor::cat(&[&vol, f1, &flow, &upf], 1)
            }
            _ => lrelu(&correlation(f1, f2)),
        };
        for c in &self.dense {
            feat = Tensor::cat(&[&lrelu(&c.forward(&feat)), &feat], 1);
        }
        (self.out.forward(&feat), feat)
    }
}

/// The context network (`moduleRefiner`): 7 dilated convs.
#[derive(Debug)]
struct Refiner {
    convs: Vec<nn::Conv2D>,
}

impl Refiner {
    fn new(p: &nn::Path) -> Self {
        let q = p / "moduleMain";
        let spec = [
            (565, 128, 1),
            (128, 128, 2),
            (128, 128, 4),
            (128, 96, 8),
            (96, 64, 16),
            (64, 32, 1),
            (32, 2, 1),
        ];
        let convs = spec
            .iter()
            .enumerate()
            .map(|(i, &(a, b, d))| conv(&q / (2 * i), a, b, d))
            .collect();
        Self { convs }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let mut y = x.shallow_clone();
        let last = self.convs.len() - 1;
        for (i, c) in self.convs.iter().enumerate() {
            y = c.forward(&y);
            if i < last {
                y = lrelu(&y);
            }
        }
        y
    }
}

/// Intermediates of one PWC call, for the parity tests.
#[derive(Debug)]
pub struct PwcTrace {
    /// Inputs resized to multiples of 64, `[N, 3, H', W']`.
    pub pre_first: Tensor,
    pub pre_second: Tensor,
    /// Decoder flows of levels 6, 5, 4, 3, 2 (network units).
    pub decoder_flows: Vec<Tensor>,
    /// `moduleRefiner` output, `[N, 2, H'/4, W'/4]`.
    pub refiner: Tensor,
    /// Decoder-2 flow + refiner.
    pub net_out: Tensor,
    /// Final flow in pixels of the input, `[N, 2, H, W]`.
    pub flow: Tensor,
}

/// PWC-Net. Build on a frozen var store; see [`Pwc::load`].
#[derive(Debug)]
pub struct Pwc {
    extractor: Extractor,
    /// Levels 6, 5, 4, 3, 2.
    decoders: Vec<Decoder>,
    refiner: Refiner,
}

impl Pwc {
    /// Registers the 126 parameters under `root` with the `network-default.pytorch` names.
    pub fn new(root: &nn::Path) -> Self {
        let decoders = (2..=6)
            .rev()
            .map(|l| Decoder::new(&(root / LEVEL_NAMES[l - 1]), l))
            .collect();
        Self {
            extractor: Extractor::new(&(root / "moduleExtractor")),
            decoders,
            refiner: Refiner::new(&(root / "moduleRefiner")),
        }
    }

    /// A frozen PWC-Net with the weights of a safetensors file (converted from
    /// `network-default.pytorch`; a `moduleNetwork.` prefix is accepted).
    pub fn load(path: &Path, device: Device) -> Result<(nn::VarStore, Self)> {
        let mut w = WeightsFile::read(path)?;
        for (n, _) in w.tensors.iter_mut() {
            if let Some(rest) = n.strip_prefix("moduleNetwork.") {
                *n = rest.to_string();
            }
        }
        let mut vs = nn::VarStore::new(device);
        let net = Self::new(&vs.root());
        w.apply(&vs)?;
        vs.freeze();
        Ok((vs, net))
    }

    /// Features of every level for a batch of images already resized to multiples of 64.
    fn features(&self, x: &Tensor) -> Vec<Tensor> {
        self.extractor.forward(x)
    }

    /// The network proper on pre-extracted features: returns `(decoder flows, refiner, out)`.
    fn decode(&self, f1: &[Tensor], f2: &[Tensor]) -> (Vec<Tensor>, Tensor, Tensor) {
        let mut est: Option<(Tensor, Tensor)> = None;
        let mut flows = Vec::with_capacity(5);
        for (i, d) in self.decoders.iter().enumerate() {
            let lvl = 5 - i; // index into the feature list: 5 = 1/64 … 1 = 1/4
            let e = d.forward(&f1[lvl], &f2[lvl], est.as_ref());
            flows.push(e.0.shallow_clone());
            est = Some(e);
        }
        // Five decoders ran, so `est` is set.
        let (flow, feat) = est.unwrap_or_else(|| (Tensor::new(), Tensor::new()));
        let refined = self.refiner.forward(&feat);
        let out = &flow + &refined;
        (flows, refined, out)
    }

    /// `Flow_PWC.estimate_flow` with intermediates.
    ///
    /// * `first`, `second`: `[N, 3, H, W]` BGR in [0, 1]
    pub fn trace(&self, first: &Tensor, second: &Tensor) -> PwcTrace {
        let (a, b) = (preprocess(first), preprocess(second));
        let (fa, fb) = (self.features(&a), self.features(&b));
        let (decoder_flows, refiner, net_out) = self.decode(&fa, &fb);
        let s = first.size();
        let flow = postprocess(&net_out, s[2], s[3], a.size()[2], a.size()[3]);
        PwcTrace {
            pre_first: a,
            pre_second: b,
            decoder_flows,
            refiner,
            net_out,
            flow,
        }
    }
}

/// Bilinear resize (`align_corners=false`) to `(⌈H/64⌉·64, ⌈W/64⌉·64)`.
fn preprocess(x: &Tensor) -> Tensor {
    let s = x.size();
    let (h, w) = ((s[2] + 63) / 64 * 64, (s[3] + 63) / 64 * 64);
    x.upsample_bilinear2d([h, w], false, None, None)
}

/// `20 · resize(out, (H, W))`, then `u ×= W/W'`, `v ×= H/H'`.
fn postprocess(out: &Tensor, h: i64, w: i64, hp: i64, wp: i64) -> Tensor {
    let f = out.upsample_bilinear2d([h, w], false, None, None) * 20.0;
    let u = f.narrow(1, 0, 1) * (w as f64 / wp as f64);
    let v = f.narrow(1, 1, 1) * (h as f64 / hp as f64);
    Tensor::cat(&[u, v], 1)
}

impl FlowEstimator for Pwc {
    fn name(&self) -> &str {
        "pwc"
    }

    fn flow(&self, first: &Tensor, second: &Tensor) -> Tensor {
        self.trace(first, second).flow
    }

    fn pairwise(&self, frames: &[&Tensor], pairs: &[(usize, usize)]) -> Vec<Tensor> {
        if pairs.is_empty() || frames.is_empty() {
            return vec![];
        }
        let s = frames[0].size();
        let (n, h, w) = (s[0], s[2], s[3]);
        // Each frame's pyramid is extracted once for all pairs.
        let pre = preprocess(&Tensor::cat(frames, 0));
        let (hp, wp) = (pre.size()[2], pre.size()[3]);
        let feats = self.features(&pre);
        let dev = pre.device();
        let index = |sel: &dyn Fn(&(usize, usize)) -> usize| {
            let idx: Vec<i64> = pairs
                .iter()
                .flat_map(|p| {
                    let f = sel(p) as i64;
                    (0..n).map(move |i| f * n + i)
                })
                .collect();
            Tensor::from_slice(&idx).to_device(dev)
        };
        let (ia, ib) = (index(&|p| p.0), index(&|p| p.1));
        let fa: Vec<Tensor> = feats.iter().map(|f| f.index_select(0, &ia)).collect();
        let fb: Vec<Tensor> = feats.iter().map(|f| f.index_select(0, &ib)).collect();
        let (_, _, out) = self.decode(&fa, &fb);
        postprocess(&out, h, w, hp, wp).split(n, 0)
    }
}

/// Classifier of PWC-Net parameter names for [`crate::init::fill_deterministic`].
pub fn pwc_param_kind(name: &str, _shape: &[i64]) -> ParamKind {
    if name.ends_with(".bias") {
        ParamKind::Bias
    } else if name.contains("moduleUpflow") || name.contains("moduleUpfeat") {
        ParamKind::TransposedConv
    } else {
        ParamKind::Conv
    }
}

impl Pwc {
    /// A frozen PWC-Net with the fixtures' deterministic weights (parity tests; untrained).
    pub fn deterministic(device: Device) -> (nn::VarStore, Self) {
        let mut vs = nn::VarStore::new(device);
        let net = Self::new(&vs.root());
        fill_deterministic(&vs, 1.0, pwc_param_kind);
        vs.freeze();
        (vs, net)
    }
}
