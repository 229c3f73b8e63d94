//! Bidirectional distortion warping (SELFDRSC.md §5): the four RS reconstructions from the three
//! predicted GS frames, with GS→GS flows, complementary flow reversal and the BDWarping warp.

use crate::flow::FlowEstimator;
use crate::warp::{cfr, warp_border_masked};
use tch::Tensor;

/// The BDWarping time codes of a batch (SELFDRSC.md §2.3), each `[B, 1, H, W]`.
#[derive(Debug)]
pub struct TimeCodes {
    /// `T_t2b = r/(H−1)` (forward map of ref row H−1).
    pub whole_t2b: Tensor,
    /// `T_b2t = (H−1−r)/(H−1)`.
    pub whole_b2t: Tensor,
    /// `Tsm`, `Tme` and `U` of ref_m for t2b.
    pub up_t2b: Tensor,
    pub down_t2b: Tensor,
    pub mask_t2b: Tensor,
    /// The same for b2t.
    pub up_b2t: Tensor,
    pub down_b2t: Tensor,
    pub mask_b2t: Tensor,
}

impl TimeCodes {
    /// Splits the dataset's `prior_imgs` `[B, 4, 3, 1, H, W]` = `[TM_t2b(ref_m), TM_t2b(ref8),
    /// TM_b2t(ref_m), TM_b2t(ref8)]` (planes forward, backward, mask) the way `netG_forward` does.
    /// The NaN backward planes of ref8 are not read.
    pub fn from_prior(prior: &Tensor) -> Self {
        let g = |i: i64, k: i64| prior.select(1, i).select(1, k);
        Self {
            whole_t2b: g(1, 0),
            whole_b2t: g(3, 0),
            up_t2b: g(0, 0),
            down_t2b: g(0, 1),
            mask_t2b: g(0, 2),
            up_b2t: g(2, 0),
            down_b2t: g(2, 1),
            mask_b2t: g(2, 2),
        }
    }
}

/// The six GS→GS flows of §5.1, each `[B, 2, H, W]` (`f_ab`: backward flow from frame a to b).
#[derive(Debug)]
pub struct GsFlows {
    pub f02: Tensor,
    pub f20: Tensor,
    pub f01: Tensor,
    pub f10: Tensor,
    pub f12: Tensor,
    pub f21: Tensor,
}

impl GsFlows {
    /// Estimates the six flows between `e = [E0, E1, E2]` (each `[B, 3, H, W]`) in one batched
    /// call, in the official order 02, 20, 01, 10, 12, 21.
    pub fn estimate(est: &dyn FlowEstimator, e: [&Tensor; 3]) -> Self {
        let pairs = [(0, 2), (2, 0), (0, 1), (1, 0), (1, 2), (2, 1)];
        let mut f = est.pairwise(&e, &pairs).into_iter();
        let mut next = || f.next().unwrap_or_else(Tensor::new);
        Self {
            f02: next(),
            f20: next(),
            f01: next(),
            f10: next(),
            f12: next(),
            f21: next(),
        }
    }
}

/// The four reconstructions, each `[B, 3, H, W]`.
#[derive(Debug)]
pub struct Reconstructions {
    /// `R̂_t2b` from E0/E2, compared with the t2b input.
    pub t2b: Tensor,
    /// `R̂^m_t2b` via E1.
    pub t2b_mid: Tensor,
    pub b2t: Tensor,
    pub b2t_mid: Tensor,
}

/// Start/end reconstruction `(1−T)⊙B(E0, g0) + T⊙B(E2, g2)`, `(g0, g2) = CFR(F02, F20, T)`.
pub fn whole(e0: &Tensor, e2: &Tensor, f02: &Tensor, f20: &Tensor, t: &Tensor) -> Tensor {
    let (a, b) = cfr(f02, f20, t);
    (1.0 - t) * warp_border_masked(e0, &a) + t * warp_border_masked(e2, &b)
}

/// Intermediate reconstruction `U⊙[(1−Tsm)⊙B(E0,a0) + Tsm⊙B(E1,a1)] +
/// (1−U)⊙[(1−Tme)⊙B(E1,b1) + Tme⊙B(E2,b2)]`.
pub fn intermediate(
    e: [&Tensor; 3],
    f: &GsFlows,
    up: &Tensor,
    down: &Tensor,
    mask: &Tensor,
) -> Tensor {
    let (a0, a1) = cfr(&f.f01, &f.f10, up);
    let (b1, b2) = cfr(&f.f12, &f.f21, down);
    let lower = (1.0 - down) * warp_border_masked(e[1], &b1) + down * warp_border_masked(e[2], &b2);
    let upper = (1.0 - up) * warp_border_masked(e[0], &a0) + up * warp_border_masked(e[1], &a1);
    (1.0 - mask) * lower + mask * upper
}

/// All four reconstructions of §5.5 from `e = [E0, E1, E2]`.
pub fn reconstruct(e: [&Tensor; 3], f: &GsFlows, c: &TimeCodes) -> Reconstructions {
    Reconstructions {
        t2b: whole(e[0], e[2], &f.f02, &f.f20, &c.whole_t2b),
        t2b_mid: intermediate(e, f, &c.up_t2b, &c.down_t2b, &c.mask_t2b),
        b2t: whole(e[0], e[2], &f.f02, &f.f20, &c.whole_b2t),
        b2t_mid: intermediate(e, f, &c.up_b2t, &c.down_b2t, &c.mask_b2t),
    }
}
