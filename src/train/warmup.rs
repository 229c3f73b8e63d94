//! The supervised warm-up stage of the SelfDRSC network (`stage = "warmup"`,
//! [`super::config::WarmupConfig`]), before the published stages 1 and 2.
//!
//! The BDWarping objective alone leaves a fresh network on its trivial solution (the same
//! blended frame at every time, near-zero flows) for thousands of steps. The warm-up starts the
//! flow heads from motion instead: the network's flows to each RS image are pulled towards the
//! geometric corrector's per-view sample offsets (the same quantity: where the GS pixel at the
//! slot time is found in that RS image), and its frames towards the GT frames of synthetic data.

use super::config::WarmupConfig;
use super::losses::{charbonnier, StructureLoss};
use super::objective::{Batch, LossTerms};
use crate::data::patches::{Patch, GRID};
use crate::geometric::{GeometricCorrector, GeometricParams, Velocities};
use crate::geometry::ref_rows;
use crate::net::Drsc;
use crate::pair::bgr_to_rgb;
use std::collections::HashMap;
use tch::{nn, Kind, Tensor};

/// The warm-up's targets of one batch.
#[derive(Debug)]
pub struct WarmupTargets {
    /// `[B, 9, P, P]`: GT frames at grid indices 0, m, 8 (BGR), like the network's `gs`; `None`
    /// when the frame terms are off ([`WarmupConfig::flows_only`]).
    pub frames: Option<Tensor>,
    /// `[B, 12, P/2, P/2]`: flow targets laid out like the network's flows (t2b slots 0, 1, 2,
    /// then b2t slots 0, 1, 2; `(x, y)` each), in half-resolution pixels.
    pub flows: Tensor,
}

/// The geometric corrector's flow targets, its velocities cached per training pair.
#[derive(Debug)]
pub struct FlowTargets {
    corrector: GeometricCorrector,
    cache: HashMap<usize, Velocities>,
}

impl FlowTargets {
    /// The corrector estimates flow at `max_side` pixels on the long side at most.
    pub fn new(max_side: i64) -> Self {
        Self {
            corrector: GeometricCorrector {
                params: GeometricParams {
                    max_side,
                    ..GeometricParams::default()
                },
            },
            cache: HashMap::new(),
        }
    }

    /// `[12, P/2, P/2]` flow targets (on the CPU) of patch `p` of training pair `i` (full frames
    /// `x` `[2, 3, H, W]`, BGR, on any device; read only on the pair's first use): each view's offsets at the three slot times (rows 0,
    /// `ref_m`, H−1 of the full frame), evaluated at the full-frame positions of the patch's
    /// half-resolution grid and halved.
    pub fn targets(&mut self, i: usize, x: &Tensor, p: &Patch) -> Tensor {
        let s = x.size();
        let (h, w) = (s[2] as usize, s[3] as usize);
        let corrector = &self.corrector;
        let v = self.cache.entry(i).or_insert_with(|| {
            let rgb = bgr_to_rgb(&x.to_device(tch::Device::Cpu), 1);
            corrector.velocities(&rgb.narrow(0, 0, 1), &rgb.narrow(0, 1, 1))
        });
        let half = p.x.size()[3] as usize / 2;
        // Half-resolution pixel j of the patch covers patch pixels 2j, 2j+1 (centre 2j + 0.5).
        let at = |origin: usize| -> Vec<f32> {
            (0..half)
                .map(|j| origin as f32 + 2.0 * j as f32 + 0.5)
                .collect()
        };
        let (xs, ys) = (at(p.left), at(p.top));
        let last = (h - 1).max(1) as f64;
        let rows = ref_rows(h, GRID);
        let mut t2b = Vec::with_capacity(6);
        let mut b2t = Vec::with_capacity(6);
        for k in p.slots() {
            let (a, b) = corrector.offsets_at(v, (w, h), &xs, &ys, rows[k] / last);
            for (dst, f) in [(&mut t2b, a), (&mut b2t, b)] {
                for plane in [f.u, f.v] {
                    dst.push(Tensor::from_slice(&plane.data).view([half as i64, half as i64]));
                }
            }
        }
        t2b.extend(b2t);
        Tensor::stack(&t2b, 0) * 0.5
    }

    /// Pairs whose velocities are cached.
    pub fn cached(&self) -> usize {
        self.cache.len()
    }
}

/// Scale of the output layers' seeded weights in the blend start (see [`start_as_blend`]).
pub const BLEND_SCALE: f64 = 1e-3;

/// `warmup.start = "blend"`: scales the (seeded) weights of the output layers of the four flow
/// blocks (`flow_net.block*.conv1`) and of the fusion net (`ife_net.conv1`) by [`BLEND_SCALE`],
/// zeroes their biases, and sets the 1×1 flow convs (`flow_net.conv*`) to identities. The flows
/// are then near zero and the fusion net's residual near zero with a mask near ½, so the network
/// returns the mean of the two RS images at every slot (to about 1e-4); each block's output is a
/// residual on the estimate before it. The output weights are small rather than zero so that
/// the hidden layers get a gradient from the first step (AdamW's steps do not scale with it).
/// A randomly initialised network instead starts with random flows mixed across channels by
/// the 1×1 convs, which a flow regression first has to undo.
pub fn start_as_blend(vs: &nn::VarStore) {
    tch::no_grad(|| {
        for (name, mut t) in vs.variables() {
            let out = (name.starts_with("flow_net.block") && name.contains(".conv1."))
                || name.starts_with("ife_net.conv1.0.");
            let fuse = name.starts_with("flow_net.conv") && name.contains(".0.");
            if (out || fuse) && name.ends_with("bias") {
                let _ = t.zero_();
            } else if out {
                let _ = t.g_mul_scalar_(BLEND_SCALE);
            } else if fuse {
                let s = t.size();
                let eye = Tensor::eye(s[0], (t.kind(), t.device())).view([s[0], s[1], 1, 1]);
                t.copy_(&eye);
            }
        }
    });
}

/// The warm-up loss of `net` on `b` (see [`WarmupConfig`]). The flow term is reported as
/// `flow` (and `variation` is zero: the smoothness term is stage 1's). Without frame terms only
/// the flow net runs.
pub fn step(
    net: &Drsc,
    b: &Batch,
    t: &WarmupTargets,
    w: &WarmupConfig,
    structure: &StructureLoss,
) -> LossTerms {
    let zero = || Tensor::zeros([], (Kind::Float, b.x.device()));
    let (flows, charb, perc) = match (&t.frames, w.flows_only()) {
        (Some(frames), false) => {
            let out = net.forward(&b.x, &b.enc);
            let charb = charbonnier(&out.gs, frames) * w.frames;
            let perc = if w.census > 0.0 {
                structure.loss(&out.gs, frames) * w.census
            } else {
                zero()
            };
            (out.flows, charb, perc)
        }
        _ => (net.flows_upto(&b.x, &b.enc, w.blocks).flows, zero(), zero()),
    };
    let flow = flows
        .iter()
        .zip(w.levels)
        .filter(|(_, k)| *k > 0.0)
        .map(|(f, k)| (f - &t.flows).abs().mean(Kind::Float) * k)
        .fold(zero(), |a, b| a + b)
        * w.flow;
    let flow_zero =
        t.flows.abs().mean(Kind::Float).detach() * (w.levels.iter().sum::<f64>() * w.flow);
    let total = &charb + &perc + &flow;
    LossTerms {
        charbonnier: charb,
        perceptual: perc,
        variation: zero(),
        distill: None,
        flow: Some(flow),
        flow_zero: Some(flow_zero),
        total,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::patches::patch_at;
    use tch::Device;

    /// A pair whose content moves right by `d` px per readout: t2b row r shows the scene at time
    /// r/(H−1), b2t row r at 1 − r/(H−1).
    fn moving_pair(w: i64, h: i64, d: f64) -> Tensor {
        let xs = Tensor::arange(w, (Kind::Float, Device::Cpu)).view([1, w]);
        let ys = Tensor::arange(h, (Kind::Float, Device::Cpu)).view([h, 1]);
        let rows = &ys / (h - 1) as f64;
        // A 2-D texture (no aperture problem) moving horizontally only.
        let scene = |shift: &Tensor| {
            let u = &xs - shift * d;
            let img = (&u * 0.3).sin() * (&ys * 0.35).cos() * 0.2
                + (&u * 0.17 + &ys * 0.23).sin() * 0.1
                + 0.5;
            img.unsqueeze(0).expand([3, h, w], false)
        };
        let t2b = scene(&rows);
        let b2t = scene(&(-&rows + 1.0));
        Tensor::stack(&[t2b, b2t], 0).contiguous()
    }

    #[test]
    fn the_blend_start_returns_the_mean_of_the_views_and_learns_from_the_first_step() {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Drsc::new(&vs.root(), crate::net::Preset::Lite.config());
        crate::init::fill_seeded(&vs, 3, crate::net::param_kind);
        let x = moving_pair(64, 64, 5.0).unsqueeze(0);
        let enc =
            crate::geometry::encoding_tensor(64, 64, [0.0, 31.5, 63.0], Device::Cpu).unsqueeze(0);
        let mean = (x.select(1, 0) + x.select(1, 1)) * 0.5;
        let want = Tensor::cat(&[&mean, &mean, &mean], 1);
        // A random start: random flows, frames far from the blend.
        let random = net.forward(&x, &enc);
        assert!(f64::try_from(random.flows[3].abs().max()).unwrap() > 1e-3);
        start_as_blend(&vs);
        let out = net.forward(&x, &enc);
        for f in &out.flows {
            let m = f64::try_from(f.abs().max()).unwrap();
            assert!(m < 1e-3, "blend start: flows up to {m} px");
        }
        let err = f64::try_from((&out.gs - &want).abs().max()).unwrap();
        assert!(
            err < 2e-4,
            "blend start differs from the mean of the views by {err}"
        );
        // The hidden layers learn from the first step: a loss on the final flow reaches each
        // block's output layer and the layers below it.
        let target = Tensor::ones([1, 12, 32, 32], (Kind::Float, Device::Cpu));
        (&net.flows(&x, &enc).flows[3] - target)
            .abs()
            .mean(Kind::Float)
            .backward();
        let vars = vs.variables();
        for b in 0..4 {
            for layer in ["conv1.weight", "convblock.5.0.weight", "conv0.0.0.weight"] {
                let g = vars[&format!("flow_net.block{b}.{layer}")].grad();
                let n = f64::try_from(g.abs().sum(Kind::Float)).unwrap();
                assert!(n > 0.0, "block{b}.{layer}: no gradient");
            }
        }
    }

    #[test]
    fn flow_targets_are_the_geometric_offsets_on_the_patch_half_grid() {
        let (w, h, d) = (96, 64, 6.0);
        let x = moving_pair(w, h, d);
        let (top, left) = (0, 16);
        let p = patch_at(&x, 64, 4, top, left);
        let mut ft = FlowTargets::new(96);
        let t = ft.targets(0, &x, &p);
        assert_eq!(t.size(), [12, 32, 32]);
        assert_eq!(ft.cached(), 1);
        // The corrector's own velocity (full-resolution px per readout; here on the full grid).
        let rgb = bgr_to_rgb(&x, 1);
        let v = ft
            .corrector
            .velocities(&rgb.narrow(0, 0, 1), &rgb.narrow(0, 1, 1));
        // Half-res pixel (j, i) = (16, 16) of the patch sits at full-frame (48.5, 32.5): the
        // mean of the 2×2 full-resolution velocities around it.
        let (j, i) = (16i64, 16i64);
        let (xf, yf) = (left as i64 + 2 * j, top as i64 + 2 * i);
        let at = |v: &Tensor, c: i64| {
            f64::try_from(
                v.get(0)
                    .get(c)
                    .narrow(0, yf, 2)
                    .narrow(1, xf, 2)
                    .mean(Kind::Float),
            )
            .unwrap()
        };
        let (vt, vb) = (at(&v.t2b, 0), at(&v.b2t, 0));
        // Uniform horizontal motion to the right: the estimate is close, and vertical ≈ 0.
        assert!(
            (vt - d).abs() < 0.1 * d && (vb - d).abs() < 0.1 * d,
            "{vt} {vb}"
        );
        assert!(at(&v.t2b, 1).abs() < 0.05 * d && at(&v.b2t, 1).abs() < 0.05 * d);
        let rows = ref_rows(h as usize, GRID);
        let last = (h - 1) as f64;
        let y = yf as f64 + 0.5;
        for (slot, k) in [0usize, 4, 8].into_iter().enumerate() {
            let tk = rows[k] / last;
            // Offset = v·(exposure − t), halved; t2b row y is exposed at y/(H−1), b2t at
            // 1 − y/(H−1) (the fixed point moves only vertically, and v_y ≈ 0 here).
            let want_t2b = 0.5 * vt * (y / last - tk);
            let want_b2t = 0.5 * vb * (1.0 - y / last - tk);
            let got_t2b = f64::try_from(t.get(2 * slot as i64).get(i).get(j)).unwrap();
            let got_b2t = f64::try_from(t.get(6 + 2 * slot as i64).get(i).get(j)).unwrap();
            assert!(
                (got_t2b - want_t2b).abs() < 0.03 + 0.02 * want_t2b.abs(),
                "slot {slot}: t2b {got_t2b} vs {want_t2b}"
            );
            assert!(
                (got_b2t - want_b2t).abs() < 0.03 + 0.02 * want_b2t.abs(),
                "slot {slot}: b2t {got_b2t} vs {want_b2t}"
            );
        }
        // Cached: the same targets without recomputing the velocities.
        assert!(ft.targets(0, &x, &p).equal(&t));
        assert_eq!(ft.cached(), 1);
    }
}
