//! Pseudo-targets for stage 1 from the training-free geometric corrector ([`super::config::PseudoConfig`]):
//! for a training patch, the geometric corrector's GS frames of the **full** pair at the times of
//! the network's three outputs (reference rows 0, `ref_m`, H−1), cropped to the patch. Only the
//! two RS inputs are used — never GT. The frames come through the one correction path
//! ([`Correct`]): each pair is prepared once (its velocity fields, cached), and each patch runs
//! the three units it needs.

use crate::data::patches::{Patch, GRID};
use crate::geometric::{GeometricCorrector, GeometricParams};
use crate::geometry::ref_rows;
use crate::infer::{Correct, Geometric, Prepared};
use crate::pair::{rgb_to_bgr, RsPair};
use crate::schedule::Schedule;
use crate::Result;
use std::collections::HashMap;
use tch::Tensor;

/// The geometric corrector and its prepared pairs (computed once per training pair).
#[derive(Debug)]
pub struct PseudoTargets {
    corrector: Geometric,
    cache: HashMap<usize, (Prepared, Schedule)>,
}

impl PseudoTargets {
    /// Flow is estimated at `max_side` pixels on the long side at most.
    pub fn new(max_side: i64) -> Self {
        let g = GeometricCorrector {
            params: GeometricParams {
                max_side,
                ..GeometricParams::default()
            },
        };
        Self {
            corrector: Geometric::with_corrector(g, tch::Device::Cpu),
            cache: HashMap::new(),
        }
    }

    /// The targets of patch `p` of training pair `i` (full frames `x` `[2, 3, H, W]`, BGR):
    /// `[9, P, P]` = three BGR frames at the times of rows 0, `ref_m`, H−1, like the network's
    /// `gs` output.
    ///
    /// # Errors
    /// A pair the corrector cannot prepare (too small).
    pub fn targets(&mut self, i: usize, x: &Tensor, p: &Patch) -> Result<Tensor> {
        let h = x.size()[2] as usize;
        if !self.cache.contains_key(&i) {
            // Units = frames at times 0, ref_1 … ref_7, 1 (the grid's reference rows).
            let last = (h - 1) as f64;
            let times: Vec<f64> = ref_rows(h, GRID).iter().map(|r| r / last).collect();
            let sched = Schedule::from_times(&times)?;
            let prep = self.corrector.prepare(&RsPair::from_bgr(x)?, &sched)?;
            self.cache.insert(i, (prep, sched));
        }
        let Some((prep, _)) = self.cache.get(&i) else {
            return Err(crate::Error::Internal(
                "pseudo-target cache lost a pair".into(),
            ));
        };
        let side = p.x.size()[3];
        let mut frames = Vec::with_capacity(3);
        for unit in p.slots() {
            let f = self.corrector.run(&[(prep, unit..unit + 1)])?;
            let f = rgb_to_bgr(&f[0].squeeze_dim(0), 0)
                .narrow(1, p.top as i64, side)
                .narrow(2, p.left as i64, side);
            frames.push(f);
        }
        Ok(Tensor::cat(&frames, 0))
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
    use tch::{Device, Kind};

    #[test]
    fn targets_are_the_geometric_frames_cropped_to_the_patch() {
        tch::manual_seed(0);
        let x = Tensor::rand([2, 3, 96, 80], (Kind::Float, Device::Cpu));
        let p = patch_at(&x, 64, 3, 10, 7);
        let mut pt = PseudoTargets::new(64);
        let t = pt.targets(0, &x, &p).unwrap();
        assert_eq!(t.size(), [9, 64, 64]);
        assert_eq!(pt.cached(), 1);
        // The middle frame is the full-frame geometric frame at ref row 3's time, cropped.
        let g = &pt.corrector.corrector;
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
        assert!(pt.targets(0, &x, &p).unwrap().equal(&t));
        assert_eq!(pt.cached(), 1);
    }
}
