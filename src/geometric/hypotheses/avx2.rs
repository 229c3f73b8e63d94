//! The hypothesis test's costs ([`super::select`]) eight hypotheses at a time with AVX2.
//!
//! The same operations in the same order as the scalar loop (no fused multiply–add), so the
//! costs, and the frames, are the same (tested against the scalar loop). The neighbours'
//! velocities are read by the caller; here each hypothesis' sample positions in both views,
//! whether they lie inside the frame, the two bilinear reads of the velocity-grid views and
//! their colour difference, and whether the hypothesis moves the samples at all.

use super::super::sample::avx2::bilinear;
use super::super::sample::Packed;
use std::arch::x86_64::*;

/// What the costs of one cell's hypotheses share.
pub(super) struct Cell {
    /// The GS pixel (full-resolution position).
    pub px: f32,
    pub py: f32,
    /// The frame's time on each view's clock ([`super::super::view_times`]).
    pub t: f32,
    pub tb: f32,
    /// `H − 1` (at least 1), `W − 1`, `H − 1`.
    pub hm: f32,
    pub wm: f32,
    pub hmax: f32,
    /// Full-resolution position → velocity grid scale.
    pub kx: f32,
    pub ky: f32,
    /// How far a velocity change moves the samples here, and the least move that counts.
    pub lever: f32,
    pub min_shift: f32,
    /// The velocities the fixed point used in each view.
    pub u0a: (f32, f32),
    pub u0b: (f32, f32),
    /// The fixed point's cost.
    pub c0: f32,
}

/// `out[i]`: the cost of the constant-velocity hypothesis `(ux[i], uy[i])` at the cell `c`,
/// as the scalar loop of [`super::select`] computes it; `ux`, `uy` and `out` have the same
/// length, a multiple of 8.
///
/// # Safety
/// The CPU must have AVX2.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn costs(
    views: (&Packed, &Packed),
    c: &Cell,
    ux: &[f32],
    uy: &[f32],
    out: &mut [f32],
) {
    assert!(ux.len() == uy.len() && ux.len() == out.len() && out.len() % 8 == 0);
    let s = _mm256_set1_ps;
    let zero = _mm256_setzero_ps();
    let (one, half, floor) = (s(1.0), s(0.5), s(0.05));
    let (px, py, t, hm) = (s(c.px), s(c.py), s(c.t), s(c.hm));
    let (wm, hmax) = (s(c.wm), s(c.hmax));
    let (kx, ky) = (s(c.kx), s(c.ky));
    let sign = s(-0.0);
    let abs = |v: __m256| _mm256_andnot_ps(sign, v);
    let (va, vb) = views;
    let (vwm, vhm) = (s((va.size().0 - 1) as f32), s((va.size().1 - 1) as f32));
    let (lever, min_shift, c0) = (s(c.lever), s(c.min_shift), s(c.c0));
    let (later, tb) = (s(1.0 - c.tb), s(c.tb));
    for k in (0..out.len()).step_by(8) {
        let ux = _mm256_loadu_ps(ux.as_ptr().add(k));
        let uy = _mm256_loadu_ps(uy.as_ptr().add(k));
        // `positions`: both views' rows solve a linear equation.
        let ka = _mm256_sub_ps(one, _mm256_div_ps(uy, hm));
        let kb = _mm256_add_ps(one, _mm256_div_ps(uy, hm));
        let qay = _mm256_blendv_ps(
            py,
            _mm256_div_ps(_mm256_sub_ps(py, _mm256_mul_ps(uy, t)), ka),
            _mm256_cmp_ps::<_CMP_GT_OQ>(ka, floor),
        );
        let qby = _mm256_blendv_ps(
            py,
            _mm256_div_ps(_mm256_add_ps(py, _mm256_mul_ps(uy, later)), kb),
            _mm256_cmp_ps::<_CMP_GT_OQ>(kb, floor),
        );
        let a = _mm256_div_ps(qay, hm);
        let b = _mm256_sub_ps(one, _mm256_div_ps(qby, hm));
        let qax = _mm256_add_ps(px, _mm256_mul_ps(ux, _mm256_sub_ps(a, t)));
        let qbx = _mm256_add_ps(px, _mm256_mul_ps(ux, _mm256_sub_ps(b, tb)));
        // Inside the frame, both samples (a sample off it scores a full mismatch).
        let within = |q: __m256, hi: __m256| {
            _mm256_and_ps(
                _mm256_cmp_ps::<_CMP_GE_OQ>(q, zero),
                _mm256_cmp_ps::<_CMP_LE_OQ>(q, hi),
            )
        };
        let inside = _mm256_and_ps(
            _mm256_and_ps(within(qax, wm), within(qay, hmax)),
            _mm256_and_ps(within(qbx, wm), within(qby, hmax)),
        );
        // The velocity grid, clamped as `Packed::sample` clamps.
        let grid = |q: __m256, k: __m256, hi: __m256| {
            let g = _mm256_sub_ps(_mm256_mul_ps(_mm256_add_ps(q, half), k), half);
            _mm256_min_ps(_mm256_max_ps(g, zero), hi)
        };
        let sa = bilinear(va, grid(qax, kx, vwm), grid(qay, ky, vhm));
        let sb = bilinear(vb, grid(qbx, kx, vwm), grid(qby, ky, vhm));
        let diff = _mm256_add_ps(
            _mm256_add_ps(
                abs(_mm256_sub_ps(sa[0], sb[0])),
                abs(_mm256_sub_ps(sa[1], sb[1])),
            ),
            abs(_mm256_sub_ps(sa[2], sb[2])),
        );
        let cost = _mm256_blendv_ps(one, _mm256_mul_ps(diff, s(1.0 / 3.0)), inside);
        // A hypothesis that moves neither sample by `min_shift` costs what the fixed point does.
        let near = |w: (f32, f32)| {
            let d = _mm256_max_ps(
                abs(_mm256_sub_ps(ux, s(w.0))),
                abs(_mm256_sub_ps(uy, s(w.1))),
            );
            _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_mul_ps(d, lever), min_shift)
        };
        let same = _mm256_and_ps(near(c.u0a), near(c.u0b));
        _mm256_storeu_ps(out.as_mut_ptr().add(k), _mm256_blendv_ps(cost, c0, same));
    }
}
