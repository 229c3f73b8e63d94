//! The original optimiser and schedule (SELFDRSC.md §8): PyTorch's AdamW (decoupled weight decay,
//! 0.01 by default: the JSON's `G_optimizer_wd: 0` never reaches it), `clip_grad_norm_` at 20,
//! and `CosineAnnealingWarmRestarts` stepped before every iteration.
//!
//! AdamW is implemented here rather than with libtorch's optimiser so that its state (moments and
//! step count) can be saved and restored exactly by `train --resume`.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use tch::{Kind, Tensor};

/// AdamW hyper-parameters (PyTorch defaults except `lr`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

/// AdamW over named parameters, with the arithmetic of `torch.optim.AdamW` (single-tensor path).
#[derive(Debug)]
pub struct AdamW {
    pub cfg: AdamWConfig,
    /// Number of steps taken.
    pub step: i64,
    /// First and second moments by parameter name.
    exp_avg: BTreeMap<String, Tensor>,
    exp_avg_sq: BTreeMap<String, Tensor>,
}

impl AdamW {
    pub fn new(cfg: AdamWConfig) -> Self {
        Self {
            cfg,
            step: 0,
            exp_avg: BTreeMap::new(),
            exp_avg_sq: BTreeMap::new(),
        }
    }

    /// One update of every parameter of `params` that has a gradient.
    pub fn step(&mut self, params: &BTreeMap<String, Tensor>, lr: f64) {
        self.step += 1;
        let c = self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for (name, p) in params {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let mut p = p.shallow_clone();
                let g = g.to_kind(Kind::Float);
                let m = self
                    .exp_avg
                    .entry(name.clone())
                    .or_insert_with(|| g.zeros_like());
                let v = self
                    .exp_avg_sq
                    .entry(name.clone())
                    .or_insert_with(|| g.zeros_like());
                // p ← p·(1 − lr·wd); m ← β1·m + (1−β1)·g; v ← β2·v + (1−β2)·g²
                let _ = p.g_mul_scalar_(1.0 - lr * c.weight_decay);
                let _ = m.lerp_(&g, 1.0 - c.beta1);
                let _ = v.g_mul_scalar_(c.beta2);
                let _ = v.addcmul_(&g, &(&g * (1.0 - c.beta2)));
                let denom = v.sqrt() / bc2.sqrt() + c.eps;
                let upd = (&*m / denom) * (lr / bc1);
                let _ = p.g_sub_(&upd.to_kind(p.kind()));
            }
        });
    }

    /// The state as named tensors (`exp_avg.NAME`, `exp_avg_sq.NAME`) plus the step count.
    pub fn state(&self) -> (i64, Vec<(String, Tensor)>) {
        let mut v = Vec::new();
        for (n, t) in &self.exp_avg {
            v.push((format!("exp_avg.{n}"), t.shallow_clone()));
        }
        for (n, t) in &self.exp_avg_sq {
            v.push((format!("exp_avg_sq.{n}"), t.shallow_clone()));
        }
        (self.step, v)
    }

    /// Restores a state written by [`AdamW::state`] (tensors moved to `device`).
    pub fn load_state(&mut self, step: i64, tensors: Vec<(String, Tensor)>, device: tch::Device) {
        self.step = step;
        self.exp_avg.clear();
        self.exp_avg_sq.clear();
        for (n, t) in tensors {
            let t = t.to_device(device).to_kind(Kind::Float);
            if let Some(rest) = n.strip_prefix("exp_avg_sq.") {
                self.exp_avg_sq.insert(rest.to_string(), t);
            } else if let Some(rest) = n.strip_prefix("exp_avg.") {
                self.exp_avg.insert(rest.to_string(), t);
            }
        }
    }
}

/// The global L2 norm of all gradients (`clip_grad_norm_`'s `total_norm`).
pub fn grad_norm(params: &BTreeMap<String, Tensor>) -> f64 {
    let sq: f64 = params
        .values()
        .map(|p| p.grad())
        .filter(|g| g.defined())
        .map(|g| {
            let n = f64::try_from(g.norm().to_kind(Kind::Double)).unwrap_or(f64::NAN);
            n * n
        })
        .sum();
    sq.sqrt()
}

/// Zeroes the accumulated gradient of every parameter that has one (before a backward pass).
pub fn zero_grad(params: &BTreeMap<String, Tensor>) {
    for p in params.values() {
        let mut g = p.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
}

/// `clip_grad_norm_(params, max_norm)`: scales every gradient by `min(1, max/(norm + 1e-6))`.
/// Returns the norm before clipping.
pub fn clip_grad_norm(params: &BTreeMap<String, Tensor>, max_norm: f64) -> f64 {
    let total = grad_norm(params);
    let coef = (max_norm / (total + 1e-6)).min(1.0);
    if coef < 1.0 {
        tch::no_grad(|| {
            for p in params.values() {
                let mut g = p.grad();
                if g.defined() {
                    let _ = g.g_mul_scalar_(coef);
                }
            }
        });
    }
    total
}

/// `CosineAnnealingWarmRestarts(T0, T_mult = 1, eta_min)` at the 1-based global step `n`:
/// `η_min + ½(lr0 − η_min)(1 + cos(π·(n mod T0)/T0))`.
pub fn cosine_lr(lr0: f64, eta_min: f64, period: u64, n: u64) -> f64 {
    let period = period.max(1);
    let phase = (n % period) as f64 / period as f64;
    eta_min + 0.5 * (lr0 - eta_min) * (1.0 + (std::f64::consts::PI * phase).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn cosine_values_of_the_spec() {
        // §8: at n = 205000 (stage 1) lr ≈ 2.29e-5 (exactly 2.2845e-5); at n = 110000
        // (stage 2) ≈ 3.55e-5.
        let a = cosine_lr(1e-4, 1e-7, 300_000, 205_000);
        assert!((a - 2.2845280201e-5).abs() < 1e-14, "{a}");
        assert!((a - 2.29e-5).abs() < 1e-7, "{a}");
        let b = cosine_lr(5e-5, 1e-6, 300_000, 110_000);
        assert!((b - 3.55e-5).abs() < 5e-8, "{b}");
        assert_eq!(cosine_lr(1e-4, 1e-7, 300_000, 0), 1e-4);
    }

    /// Two AdamW steps against values computed by hand with PyTorch's formulas.
    #[test]
    fn adamw_matches_pytorch_formula() {
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let mut params = BTreeMap::new();
        params.insert("p".to_string(), p.shallow_clone());
        let mut opt = AdamW::new(AdamWConfig::default());
        let (lr, wd, b1, b2, eps) = (0.1f64, 0.01, 0.9, 0.999, 1e-8);
        let mut want = [1.0f64, -2.0];
        let (mut m, mut v) = ([0f64; 2], [0f64; 2]);
        for step in 1..=2 {
            let g = [0.5f64 * step as f64, -0.25];
            let gt = Tensor::from_slice(&[g[0] as f32, g[1] as f32]);
            let mut pg = p.grad();
            if pg.defined() {
                let _ = pg.zero_();
            }
            (&p * &gt).sum(Kind::Float).backward();
            opt.step(&params, lr);
            for i in 0..2 {
                want[i] *= 1.0 - lr * wd;
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let bc1 = 1.0 - b1.powi(step);
                let bc2 = 1.0 - b2.powi(step);
                want[i] -= lr / bc1 * m[i] / (v[i].sqrt() / bc2.sqrt() + eps);
            }
        }
        let got: Vec<f32> = Vec::try_from(p.detach()).unwrap();
        for i in 0..2 {
            assert!(
                (got[i] as f64 - want[i]).abs() < 1e-5,
                "{got:?} vs {want:?}"
            );
        }
    }

    #[test]
    fn clipping_scales_to_max_norm() {
        let p = Tensor::from_slice(&[3.0f32, 4.0]).set_requires_grad(true);
        (&p * &p).sum(Kind::Float).backward(); // grad = (6, 8), norm 10
        let mut params = BTreeMap::new();
        params.insert("p".to_string(), p.shallow_clone());
        let n = clip_grad_norm(&params, 5.0);
        assert!((n - 10.0).abs() < 1e-6);
        assert!((grad_norm(&params) - 5.0).abs() < 1e-4);
    }
}
