//! The training losses (SELFDRSC.md §6; official `models/loss.py`): Charbonnier, the perceptual
//! term (VGG19 conv3_3 pre-ReLU) or its weights-free substitute (census/ternary), and the flow
//! smoothness ("Variation") term.

use crate::weights::WeightsFile;
use crate::{Error, Result};
use std::path::Path;
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// `ε` of the Charbonnier loss, *inside* the square root (the official class, not the commented
/// 1e-6 variant).
pub const CHARBONNIER_EPS: f64 = 1e-9;

/// `mean(sqrt((x − y)² + 1e-9))` over all elements. `x`, `y`: any equal shapes → scalar.
pub fn charbonnier(x: &Tensor, y: &Tensor) -> Tensor {
    let d = x - y;
    ((&d * &d) + CHARBONNIER_EPS).sqrt().mean(Kind::Float)
}

/// Flow smoothness `mean(dx² + dy²)` (official `VariationLoss(nc=2)`, mean=True).
///
/// * `flow`: `[B, 2K, h, w]` (a DRSC flow `[B, 12, H/2, W/2]`), reshaped to `[B·K, 2, h, w]` and
///   replicate-padded by one on the right and bottom, so the last column's `dx` and the last
///   row's `dy` are 0.
pub fn variation(flow: &Tensor) -> Tensor {
    let s = flow.size();
    let f = flow.reshape([-1, 2, s[2], s[3]]);
    let p = f.pad([0, 1, 0, 1], "replicate", None);
    let (h, w) = (s[2], s[3]);
    let dx = &f - p.narrow(2, 0, h).narrow(3, 1, w);
    let dy = &f - p.narrow(2, 1, h).narrow(3, 0, w);
    (dx.square() + dy.square()).mean(Kind::Float)
}

/// VGG19 `features[0..14]` (conv1_1 … conv3_3, output before the last ReLU), parameters under
/// torchvision's names `features.{0,2,5,7,10,12,14}.{weight,bias}`.
#[derive(Debug)]
pub struct Vgg19Features {
    convs: Vec<nn::Conv2D>,
}

/// Indices of the convs in torchvision's `vgg19().features`.
pub const VGG_CONV_INDICES: [usize; 7] = [0, 2, 5, 7, 10, 12, 14];

impl Vgg19Features {
    /// Registers the 14 parameters under `root / "features"`.
    pub fn new(root: &nn::Path) -> Self {
        let ch = [
            (3, 64),
            (64, 64),
            (64, 128),
            (128, 128),
            (128, 256),
            (256, 256),
            (256, 256),
        ];
        let p = root / "features";
        let cfg = nn::ConvConfig {
            padding: 1,
            ..Default::default()
        };
        let convs = VGG_CONV_INDICES
            .iter()
            .zip(ch)
            .map(|(&i, (a, b))| nn::conv2d(&p / i, a, b, 3, cfg))
            .collect();
        Self { convs }
    }

    /// A frozen VGG from a safetensors file converted from torchvision's `vgg19` state dict
    /// (`features.N.weight/bias`; other keys such as the classifier are ignored).
    pub fn load(path: &Path, device: Device) -> Result<(nn::VarStore, Self)> {
        let mut w = WeightsFile::read(path)?;
        w.tensors.retain(|(n, _)| {
            n.strip_prefix("features.")
                .and_then(|r| r.split('.').next())
                .and_then(|i| i.parse::<usize>().ok())
                .is_some_and(|i| i <= 14)
        });
        if w.tensors.is_empty() {
            return Err(Error::Weights {
                path: path.display().to_string(),
                problems: "no features.N.weight tensors (expected torchvision vgg19 names)".into(),
            });
        }
        let mut vs = nn::VarStore::new(device);
        let net = Self::new(&vs.root());
        w.apply(&vs)?;
        vs.freeze();
        Ok((vs, net))
    }

    /// A frozen VGG with the fixtures' deterministic weights (parity tests only: not a
    /// perceptual metric).
    pub fn deterministic(device: Device) -> (nn::VarStore, Self) {
        use crate::init::{fill_deterministic, ParamKind};
        let mut vs = nn::VarStore::new(device);
        let net = Self::new(&vs.root());
        fill_deterministic(&vs, 1.0, |n, _| {
            if n.ends_with(".bias") {
                ParamKind::Bias
            } else {
                ParamKind::Conv
            }
        });
        vs.freeze();
        (vs, net)
    }

    /// `[N, 3, H, W]` → conv3_3 pre-ReLU features `[N, 256, H/4, W/4]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut y = x.shallow_clone();
        for (k, c) in self.convs.iter().enumerate() {
            y = c.forward(&y);
            if k + 1 < self.convs.len() {
                y = y.relu();
            }
            if k == 1 || k == 3 {
                y = y.max_pool2d([2, 2], [2, 2], [0, 0], [1, 1], false);
            }
        }
        y
    }
}

/// Reshapes `[B, 3k, H, W]` to `[B·k, 3, H, W]`.
fn as_images(x: &Tensor) -> Tensor {
    let s = x.size();
    x.reshape([-1, 3, s[2], s[3]])
}

/// The official perceptual loss: `mean|φ(x) − φ(y)|` with `φ(y)` detached, on BGR [0, 1] input
/// without ImageNet normalisation (as the original). `x`, `y`: `[B, 3k, H, W]`.
pub fn perceptual(vgg: &Vgg19Features, x: &Tensor, y: &Tensor) -> Tensor {
    let fx = vgg.forward(&as_images(x));
    let fy = vgg.forward(&as_images(y)).detach();
    (fx - fy).abs().mean(Kind::Float)
}

/// Radius of the census window (7×7, as UnFlow's census loss).
pub const CENSUS_RADIUS: i64 = 3;

/// Soft ternary census transform of the BGR image's luma: for every offset of the 7×7 window,
/// `d/sqrt(0.81 + d²)` with `d` the intensity difference (0–255 scale). `[N, 3, H, W]` →
/// `[N, 49, H, W]`.
fn ternary(x: &Tensor) -> Tensor {
    let dev = x.device();
    let k = 2 * CENSUS_RADIUS + 1;
    // BGR luma weights (ITU-R BT.601), on the 0–255 scale.
    let wl = Tensor::from_slice(&[0.1140f32, 0.5870, 0.2989])
        .to_device(dev)
        .to_kind(x.kind())
        .view([1, 3, 1, 1]);
    let gray = (x * wl).sum_dim_intlist(1, true, x.kind()) * 255.0;
    let eye = Tensor::eye(k * k, (x.kind(), dev)).view([k * k, 1, k, k]);
    let patches = gray.conv2d(
        &eye,
        None::<Tensor>,
        [1, 1],
        [CENSUS_RADIUS, CENSUS_RADIUS],
        [1, 1],
        1,
    );
    let d = patches - &gray;
    &d / (d.square() + 0.81).sqrt()
}

/// Census (ternary) loss, the weights-free substitute for the perceptual term: the mean soft
/// Hamming distance `Σ (t₁−t₂)²/(0.1 + (t₁−t₂)²) / 49` between the ternary transforms, the target's
/// detached, ignoring a 3-pixel border. `x`, `y`: `[B, 3k, H, W]` → scalar.
pub fn census(x: &Tensor, y: &Tensor) -> Tensor {
    let (x, y) = (as_images(x), as_images(y));
    let tx = ternary(&x);
    let ty = ternary(&y).detach();
    let d = (tx - ty).square();
    let dist = (&d / (&d + 0.1)).mean_dim(1, true, x.kind());
    let s = dist.size();
    let r = CENSUS_RADIUS;
    dist.narrow(2, r, s[2] - 2 * r)
        .narrow(3, r, s[3] - 2 * r)
        .mean(Kind::Float)
}

/// The structural term of the loss: the original perceptual loss when VGG19 weights are given,
/// else the census substitute.
#[derive(Debug)]
pub enum StructureLoss {
    /// VGG19 conv3_3 perceptual loss (the original).
    Perceptual {
        _vs: nn::VarStore,
        vgg: Vgg19Features,
    },
    /// Census/ternary loss (no weights needed).
    Census,
}

impl StructureLoss {
    /// VGG from `path`, or the census substitute when `path` is `None`.
    pub fn new(vgg_weights: Option<&Path>, device: Device) -> Result<Self> {
        Ok(match vgg_weights {
            Some(p) => {
                let (vs, vgg) = Vgg19Features::load(p, device)?;
                Self::Perceptual { _vs: vs, vgg }
            }
            None => Self::Census,
        })
    }

    /// The loss between `x` and the (detached) target `y`, both `[B, 3k, H, W]`.
    pub fn loss(&self, x: &Tensor, y: &Tensor) -> Tensor {
        match self {
            Self::Perceptual { vgg, .. } => perceptual(vgg, x, y),
            Self::Census => census(x, y),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::Perceptual { .. } => "perceptual-vgg19",
            Self::Census => "census",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn census_is_zero_for_equal_and_brightness_invariant() {
        let x = Tensor::rand([1, 3, 16, 16], (Kind::Float, Device::Cpu));
        assert!(f64::try_from(census(&x, &x)).unwrap() < 1e-7);
        let brighter = &x * 0.8 + 0.1;
        let shifted = x.roll([2], [3]);
        let a = f64::try_from(census(&brighter, &x)).unwrap();
        let b = f64::try_from(census(&shifted, &x)).unwrap();
        assert!(a < b / 4.0, "brightness {a} vs shift {b}");
    }

    #[test]
    fn variation_of_a_ramp() {
        // dx = −1 everywhere but the last column, dy = 0: mean = (w−1)/w.
        let ramp = Tensor::arange(8, (Kind::Float, Device::Cpu))
            .view([1, 1, 1, 8])
            .expand([1, 2, 4, 8], true)
            .contiguous();
        let v = f64::try_from(variation(&ramp)).unwrap();
        assert!((v - 7.0 / 8.0).abs() < 1e-6);
    }
}
