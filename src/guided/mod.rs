//! The geometry-guided learned corrector: the geometric corrector ([`crate::geometric`]) plus two
//! small networks that learn what it gets wrong.
//!
//! Per pair, the geometric corrector estimates both views' velocity fields; [`net::MotionNet`]
//! adds a bounded residual to each (motion boundaries, occluders, motion that changes within the
//! readout), from both views, both fields and the two mid-readout candidates the fields render
//! (where those disagree, the motion is wrong). Per frame at time `t`, the corrected fields give
//! each view's sample positions (the geometric fixed point), and [`net::BlendHead`] shifts the
//! exposure-time blend between the two candidates (visibility) and adds a bounded RGB residual.
//!
//! Both networks end in zero-initialised layers: an untrained [`GuidedModel`] renders exactly the
//! geometric corrector's frames (tested), and training moves it from there.
//!
//! * [`render`]: the geometric rendering as differentiable tensor ops (training; the head's
//!   low-resolution inputs). Inference renders full-resolution frames with the plain-Rust
//!   sampler ([`crate::geometric::sample::render_corrected`]).
//! * [`net`]: the two networks.
//!
//! Weights files carry `drsc.preset = "guided"` and the config in `drsc.guided`.

pub mod net;
pub mod render;

use crate::geometric::GeometricParams;
use crate::weights::{WeightsFile, META_FORMAT, META_PRESET};
use crate::{Error, Result};
use net::{BlendHead, MotionNet};
use render::{BlendCorrection, Candidates};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use tch::{nn, Device, Kind, Tensor};

/// Value of `drsc.preset` in a guided model's file.
pub const PRESET_NAME: &str = "guided";
/// Metadata key of the [`GuidedConfig`] (JSON).
pub const META_GUIDED: &str = "drsc.guided";
/// Velocities enter the motion network in grid pixels per readout divided by this.
const VEL_SCALE: f64 = 8.0;

/// Widths and bounds of a guided model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GuidedConfig {
    /// Channels of the motion network's three levels (1/2, 1/4, 1/8 of the velocity grid).
    pub widths: [i64; 3],
    /// Channels of the blend head's hidden layer.
    pub head: i64,
    /// Largest velocity residual, in velocity-grid pixels per readout.
    pub max_dv: f64,
    /// Largest blend logit.
    pub max_logit: f64,
    /// Largest RGB residual.
    pub max_residual: f64,
}

impl Default for GuidedConfig {
    fn default() -> Self {
        Self {
            widths: [16, 24, 32],
            head: 8,
            max_dv: 16.0,
            max_logit: 4.0,
            max_residual: 0.25,
        }
    }
}

/// A guided model: its weights, both networks and the geometric corrector's tunables.
#[derive(Debug)]
pub struct GuidedModel {
    pub vs: nn::VarStore,
    pub motion: MotionNet,
    pub head: BlendHead,
    pub cfg: GuidedConfig,
    pub geo: GeometricParams,
}

/// A pair after the motion network, ready for frames at any time.
#[derive(Debug)]
pub struct PairState {
    /// The views `[B, 3, H, W]` RGB in [0, 1].
    pub t2b: Tensor,
    pub b2t: Tensor,
    /// Corrected velocities `[B, 2, hv, wv]`, full-resolution pixels per readout.
    pub v_t2b: Tensor,
    pub v_b2t: Tensor,
    /// The motion network's features `[B, c1, hv/2, wv/2]`.
    pub features: Tensor,
}

impl GuidedModel {
    /// A model with fresh weights (zero last layers: it renders the geometric corrector's
    /// frames). The hidden layers are seeded by libtorch's generator (`tch::manual_seed`).
    pub fn new(cfg: GuidedConfig, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let motion = MotionNet::new(&(vs.root() / "motion"), &cfg);
        let head = BlendHead::new(&(vs.root() / "head"), &cfg);
        Self {
            vs,
            motion,
            head,
            cfg,
            // The motion network corrects the velocities itself, and its training renders
            // through the fixed point alone (tensor path), from the views as they are, with the
            // exposure-time blend: serving renders the same way.
            geo: GeometricParams {
                hypotheses: None,
                match_gain: false,
                agree: 0.0,
                ..GeometricParams::default()
            },
        }
    }

    /// [`GuidedModel::new`] with the hidden layers drawn from per-parameter streams of `seed`
    /// (independent of libtorch's global generator, which other threads may draw from); the
    /// last layers stay zero.
    pub fn seeded(cfg: GuidedConfig, seed: u64, device: Device) -> Self {
        let m = Self::new(cfg, device);
        crate::init::fill_seeded(&m.vs, seed, |name, shape| {
            if name.ends_with(".bias") {
                crate::init::ParamKind::Bias
            } else if shape.len() == 1 {
                crate::init::ParamKind::Prelu
            } else {
                crate::init::ParamKind::Conv
            }
        });
        tch::no_grad(|| {
            for (name, mut t) in m.vs.variables() {
                if name.contains(".out.") {
                    let _ = t.zero_();
                }
            }
        });
        m
    }

    /// Number of parameters.
    pub fn parameters(&self) -> i64 {
        self.vs
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum()
    }

    /// The config a weights file describes, if it is a guided model's file (`None`: it is not).
    ///
    /// # Errors
    /// A guided file whose config metadata does not parse.
    pub fn config_of(w: &WeightsFile) -> Result<Option<GuidedConfig>> {
        if !is_guided(&w.metadata) {
            return Ok(None);
        }
        match w.metadata.get(META_GUIDED) {
            None => Ok(Some(GuidedConfig::default())),
            Some(s) => serde_json::from_str(s)
                .map(Some)
                .map_err(|e| Error::Weights {
                    path: w.label.clone(),
                    problems: format!("bad {META_GUIDED} metadata ({e})"),
                }),
        }
    }

    /// Loads a guided model's weights file.
    ///
    /// # Errors
    /// A file that is not a guided model, or whose tensors do not fit its config.
    pub fn from_weights(w: &WeightsFile, device: Device) -> Result<Self> {
        let cfg = Self::config_of(w)?.ok_or_else(|| Error::Weights {
            path: w.label.clone(),
            problems: "not a guided model (no drsc.preset = \"guided\" metadata); use \
                       --method network for SelfDRSC weights"
                .into(),
        })?;
        let mut m = Self::new(cfg, device);
        w.apply(&m.vs)?;
        m.vs.freeze();
        Ok(m)
    }

    /// The metadata that describes this model in its weights file.
    pub fn metadata(&self) -> HashMap<String, String> {
        let mut m = HashMap::new();
        m.insert(META_FORMAT.into(), crate::weights::FORMAT.into());
        m.insert(META_PRESET.into(), PRESET_NAME.into());
        m.insert(
            META_GUIDED.into(),
            serde_json::to_string(&self.cfg).unwrap_or_default(),
        );
        m
    }

    /// The motion network's input for views `a`, `b` `[B, 3, H, W]` and the geometric
    /// velocities `va`, `vb` `[B, 2, hv, wv]` → `[B, MOTION_INPUTS, hv, wv]`.
    pub fn motion_inputs(&self, a: &Tensor, b: &Tensor, va: &Tensor, vb: &Tensor) -> Tensor {
        let (sa, sv) = (a.size(), va.size());
        let (h, w, hv, wv) = (sa[2], sa[3], sv[2], sv[3]);
        let dev = a.device();
        let half = Tensor::full([sa[0]], 0.5, (Kind::Float, dev));
        let steps = self.geo.steps;
        let da = render::offsets(va, (w, h), (wv, hv), &half, false, steps);
        let db = render::offsets(vb, (w, h), (wv, hv), &half, true, steps);
        let c = render::candidates(a, b, &da, &db, &half, self.geo.blend_tau, (wv, hv));
        let to_grid = Tensor::from_slice(&[
            (wv as f64 / w as f64 / VEL_SCALE) as f32,
            (hv as f64 / h as f64 / VEL_SCALE) as f32,
        ])
        .to_device(dev)
        .view([1, 2, 1, 1]);
        let rows = (Tensor::arange(hv, (Kind::Float, dev)) / ((hv - 1) as f64).max(1.0))
            .view([1, 1, hv, 1])
            .expand([sa[0], 1, hv, wv], true);
        let diff = (&c.t2b - &c.b2t).abs().mean_dim(1, true, Kind::Float);
        Tensor::cat(
            &[
                render::upsample_area(a, (wv, hv)),
                render::upsample_area(b, (wv, hv)),
                va * &to_grid,
                vb * &to_grid,
                c.t2b,
                c.b2t,
                diff,
                rows,
            ],
            1,
        )
    }

    /// Runs the motion network on a pair: the corrected velocities and the features.
    pub fn pair(&self, a: &Tensor, b: &Tensor, va: &Tensor, vb: &Tensor) -> PairState {
        let (sa, sv) = (a.size(), va.size());
        let (h, w, hv, wv) = (sa[2], sa[3], sv[2], sv[3]);
        let x = self.motion_inputs(a, b, va, vb);
        let (dv, features) = self.motion.forward(&x);
        let to_full =
            Tensor::from_slice(&[(w as f64 / wv as f64) as f32, (h as f64 / hv as f64) as f32])
                .to_device(a.device())
                .view([1, 2, 1, 1]);
        PairState {
            t2b: a.shallow_clone(),
            b2t: b.shallow_clone(),
            v_t2b: va + dv.narrow(1, 0, 2) * &to_full,
            v_b2t: vb + dv.narrow(1, 2, 2) * &to_full,
            features,
        }
    }

    /// The offset grid `(gw, gh)` of a `w × h` frame.
    pub fn offset_grid(&self, w: i64, h: i64) -> (i64, i64) {
        let (gw, gh) = self.geo.offset_grid(w as usize, h as usize);
        (gw as i64, gh as i64)
    }

    /// The head's correction for offsets `da`, `db` `[B, 2, gh, gw]` at times `t` `[B]` (one
    /// row of `s` per frame: `s`'s batch is broadcast when it has one pair).
    pub fn correction(
        &self,
        s: &PairState,
        da: &Tensor,
        db: &Tensor,
        t: &Tensor,
    ) -> BlendCorrection {
        let g = da.size();
        let (gh, gw) = (g[2], g[3]);
        let c: Candidates =
            render::candidates(&s.t2b, &s.b2t, da, db, t, self.geo.blend_tau, (gw, gh));
        let n = g[0];
        let feat = s.features.upsample_bilinear2d([gh, gw], false, None, None);
        let feat = if feat.size()[0] != n {
            feat.expand([n, -1, -1, -1], false)
        } else {
            feat
        };
        let tt = t.view([-1, 1, 1, 1]).expand([n, 1, gh, gw], false);
        let diff = (&c.t2b - &c.b2t).abs().mean_dim(1, true, Kind::Float);
        let x = Tensor::cat(
            &[
                c.t2b,
                c.b2t,
                diff,
                c.e_t2b.clamp(-4.0, 4.0) * 0.25,
                c.e_b2t.clamp(-4.0, 4.0) * 0.25,
                tt,
                feat,
            ],
            1,
        );
        let (logit, residual) = self.head.forward(&x);
        BlendCorrection { logit, residual }
    }

    /// Frames at times `t` `[B]` of the pairs of `s` (batch `B`, or one pair for all times),
    /// all in tensor ops (differentiable: training) → `[B, 3, H, W]`.
    pub fn frames_tensor(&self, s: &PairState, t: &Tensor) -> Tensor {
        let sa = s.t2b.size();
        let (h, w) = (sa[2], sa[3]);
        let grid = self.offset_grid(w, h);
        let steps = self.geo.steps;
        let da = render::offsets(&s.v_t2b, (w, h), grid, t, false, steps);
        let db = render::offsets(&s.v_b2t, (w, h), grid, t, true, steps);
        let corr = self.correction(s, &da, &db, t);
        let c = render::candidates(&s.t2b, &s.b2t, &da, &db, t, self.geo.blend_tau, (w, h));
        render::blend(&c, Some(&corr))
    }
}

impl GuidedModel {
    /// Each view re-rendered from the other through the corrected motion, the self-supervised
    /// signal: t2b row `y` was exposed at `y/(H−1)`, so the b2t candidate at those per-row times
    /// should reproduce the t2b image, and the t2b candidate at `1 − y/(H−1)` the b2t one →
    /// (t2b from b2t, b2t from t2b), `[B, 3, H, W]` each.
    pub fn cross_view(&self, s: &PairState) -> (Tensor, Tensor) {
        let sa = s.t2b.size();
        let (n, h, w) = (sa[0], sa[2], sa[3]);
        let grid = self.offset_grid(w, h);
        let steps = self.geo.steps;
        let rows = |(gw, gh): (i64, i64)| {
            let (_, py) = render::grid_positions((w, h), (gw, gh), s.t2b.device());
            render::batch_to(&render::exposure(&py, h, false), n)
        };
        let (ta_grid, ta) = (rows(grid), rows((w, h)));
        let tb_grid: Tensor = 1.0 - &ta_grid;
        let tb: Tensor = 1.0 - &ta;
        let db = render::offsets(&s.v_b2t, (w, h), grid, &ta_grid, true, steps);
        let da = render::offsets(&s.v_t2b, (w, h), grid, &tb_grid, false, steps);
        let tau = self.geo.blend_tau;
        let (a_from_b, _, _) = render::view_candidate(
            &render::batch_to(&s.b2t, n),
            &db,
            &ta.unsqueeze(1),
            true,
            tau,
            (w, h),
        );
        let (b_from_a, _, _) = render::view_candidate(
            &render::batch_to(&s.t2b, n),
            &da,
            &tb.unsqueeze(1),
            false,
            tau,
            (w, h),
        );
        (a_from_b, b_from_a)
    }
}

/// Whether weights metadata describes a guided model.
pub fn is_guided(meta: &HashMap<String, String>) -> bool {
    meta.get(META_PRESET).map(String::as_str) == Some(PRESET_NAME)
}
