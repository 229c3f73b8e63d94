//! Pseudo-targets for stage 1 from the training-free geometric corrector ([`super::config::PseudoConfig`]):
//! for a training patch, the geometric corrector's GS frames of the **full** pair at the times of
//! the network's three outputs (reference rows 0, `ref_m`, H−1), cropped to the patch. Only the
//! two RS inputs are used — never GT.

use crate::data::patches::{Patch, GRID};
use crate::geometric::{GeometricCorrector, GeometricParams, Velocities};
use crate::geometry::ref_rows;
use std::collections::HashMap;
use tch::{Kind, Tensor};

/// The geometric corrector and its per-pair velocity fields (computed once per training pair).
#[derive(Debug)]
pub struct PseudoTargets {
    corrector: GeometricCorrector,
    cache: HashMap<usize, Velocities>,
}

impl PseudoTargets {
    /// Flow is estimated at `max_side` pixels on the long side at most.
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

    /// The targets of patch `p` of training pair `i` (full frames `x` `[2, 3, H, W]`, BGR):
    /// `[9, P, P]` = three BGR frames at the times of rows 0, `ref_m`, H−1, like the network's
    /// `gs` output.
    pub fn targets(&mut self, i: usize, x: &Tensor, p: &Patch) -> Tensor {
        let s = x.size();
        let h = s[2] as usize;
        let rgb = x.to_kind(Kind::Float).flip([1]);
        let (a, b) = (rgb.narrow(0, 0, 1), rgb.narrow(0, 1, 1));
        let corrector = &self.corrector;
        let v = self
            .cache
            .entry(i)
            .or_insert_with(|| corrector.velocities(&a, &b));
        let refs = ref_rows(h, GRID);
        let last = (h - 1) as f64;
        let side = p.x.size()[3];
        let frames: Vec<Tensor> = [0.0, refs[p.m] / last, 1.0]
            .iter()
            .map(|&t| {
                corrector
                    .frame(&a, &b, v, t)
                    .squeeze_dim(0)
                    .flip([0])
                    .narrow(1, p.top as i64, side)
                    .narrow(2, p.left as i64, side)
            })
            .collect();
        Tensor::cat(&frames, 0)
    }

    /// Pairs whose velocities are cached.
    pub fn cached(&self) -> usize {
        self.cache.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::patches::patch_at;
    use tch::Device;

    #[test]
    fn targets_are_the_geometric_frames_cropped_to_the_patch() {
        tch::manual_seed(0);
        let x = Tensor::rand([2, 3, 96, 80], (Kind::Float, Device::Cpu));
        let p = patch_at(&x, 64, 3, 10, 7);
        let mut pt = PseudoTargets::new(64);
        let t = pt.targets(0, &x, &p);
        assert_eq!(t.size(), [9, 64, 64]);
        assert_eq!(pt.cached(), 1);
        // The middle frame is the full-frame geometric frame at ref row 3's time, cropped.
        let g = &pt.corrector;
        let rgb = x.flip([1]);
        let (a, b) = (rgb.narrow(0, 0, 1), rgb.narrow(0, 1, 1));
        let v = g.velocities(&a, &b);
        let t3 = ref_rows(96, GRID)[3] / 95.0;
        let want = g
            .frame(&a, &b, &v, t3)
            .squeeze_dim(0)
            .flip([0])
            .narrow(1, 10, 64)
            .narrow(2, 7, 64);
        assert!(t.narrow(0, 3, 3).allclose(&want, 1e-6, 1e-6, false));
        // Cached: the same targets again without recomputing the velocities.
        assert!(pt.targets(0, &x, &p).equal(&t));
        assert_eq!(pt.cached(), 1);
    }
}
