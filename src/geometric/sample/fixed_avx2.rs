//! The sample positions' fixed point ([`super::offsets_at`]) for eight grid points of a row at
//! a time with AVX2: the same operations in the same order as the scalar loop (bilinear reads of
//! the velocity field with the same clamps and truncations, no fused multiply–add), so the
//! offsets are the same bit for bit (tested against the scalar loop). Chosen at run time
//! ([`crate::simd::avx2`]).

use crate::flow::dis::Flow;
use std::arch::x86_64::*;

/// What the fixed point of one view needs besides the grid positions.
pub(super) struct FixedPoint<'a> {
    /// The view's velocity field (full-resolution pixels per readout) on its reduced grid.
    pub v: &'a Flow,
    /// Full-resolution pixels per velocity-grid pixel, `(x, y)`.
    pub scale: (f32, f32),
    /// `H − 1` of the frame (at least 1).
    pub hm: f32,
    pub t: f32,
    pub b2t: bool,
    pub steps: usize,
}

/// Whether the planes are small enough for `i32` gather indices.
pub(super) fn fits(v: &Flow) -> bool {
    v.u.data.len() < i32::MAX as usize && v.u.data.len() == v.v.data.len()
}

/// `x` clamped to `[0, n − 1]`. `f32::clamp` keeps a NaN, as `max(lo, x)` then `min(hi, ·)`
/// with `x` second.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn clamp(x: __m256, n: usize) -> __m256 {
    _mm256_min_ps(
        _mm256_set1_ps((n - 1) as f32),
        _mm256_max_ps(_mm256_setzero_ps(), x),
    )
}

/// The bilinear mix of the four taps `g` (`[x0y0, x1y0, x0y1, x1y1]`) with weights `fx`, `fy`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn mix(g: [__m256; 4], fx: __m256, fy: __m256) -> __m256 {
    let top = _mm256_add_ps(g[0], _mm256_mul_ps(fx, _mm256_sub_ps(g[1], g[0])));
    let bot = _mm256_add_ps(g[2], _mm256_mul_ps(fx, _mm256_sub_ps(g[3], g[2])));
    _mm256_add_ps(top, _mm256_mul_ps(fy, _mm256_sub_ps(bot, top)))
}

/// `d[k]` for the four tap indices `k`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn taps(d: &[f32], k: &[__m256i; 4]) -> [__m256; 4] {
    [
        _mm256_i32gather_ps::<4>(d.as_ptr(), k[0]),
        _mm256_i32gather_ps::<4>(d.as_ptr(), k[1]),
        _mm256_i32gather_ps::<4>(d.as_ptr(), k[2]),
        _mm256_i32gather_ps::<4>(d.as_ptr(), k[3]),
    ]
}

/// `v.u` and `v.v` at `(lx, ly)` (velocity-grid pixels), bilinear and clamped to the plane:
/// `Plane::sample2`, eight lanes.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn sample2(v: &Flow, lx: __m256, ly: __m256) -> (__m256, __m256) {
    let (w, h) = (v.u.w, v.u.h);
    let (x, y) = (clamp(lx, w), clamp(ly, h));
    // `as usize` truncates and sends a NaN to 0; the conversion gives i32::MIN there.
    let zero = _mm256_setzero_si256();
    let x0 = _mm256_max_epi32(_mm256_cvttps_epi32(x), zero);
    let y0 = _mm256_max_epi32(_mm256_cvttps_epi32(y), zero);
    let fx = _mm256_sub_ps(x, _mm256_cvtepi32_ps(x0));
    let fy = _mm256_sub_ps(y, _mm256_cvtepi32_ps(y0));
    let one = _mm256_set1_epi32(1);
    let x1 = _mm256_min_epi32(_mm256_add_epi32(x0, one), _mm256_set1_epi32(w as i32 - 1));
    let y1 = _mm256_min_epi32(_mm256_add_epi32(y0, one), _mm256_set1_epi32(h as i32 - 1));
    let wi = _mm256_set1_epi32(w as i32);
    let (r0, r1) = (_mm256_mullo_epi32(y0, wi), _mm256_mullo_epi32(y1, wi));
    let k = [
        _mm256_add_epi32(r0, x0),
        _mm256_add_epi32(r0, x1),
        _mm256_add_epi32(r1, x0),
        _mm256_add_epi32(r1, x1),
    ];
    (
        mix(taps(&v.u.data, &k), fx, fy),
        mix(taps(&v.v.data, &k), fx, fy),
    )
}

/// The offsets `(dx, dy)` of the eight grid points `(px[i], py)` into `du[..8]`, `dv[..8]`.
///
/// # Safety
/// The CPU has AVX2; [`fits`] holds for `p.v`; `px`, `du` and `dv` hold at least eight values.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn offsets8(p: &FixedPoint, px: &[f32], py: f32, du: &mut [f32], dv: &mut [f32]) {
    debug_assert!(px.len() >= 8 && du.len() >= 8 && dv.len() >= 8 && fits(p.v));
    let px = _mm256_loadu_ps(px.as_ptr());
    let py = _mm256_set1_ps(py);
    let half = _mm256_set1_ps(0.5);
    let (sx, sy) = (_mm256_set1_ps(p.scale.0), _mm256_set1_ps(p.scale.1));
    let (hm, t, one) = (
        _mm256_set1_ps(p.hm),
        _mm256_set1_ps(p.t),
        _mm256_set1_ps(1.0),
    );
    let (mut dx, mut dy) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    for _ in 0..p.steps {
        let (qx, qy) = (_mm256_add_ps(px, dx), _mm256_add_ps(py, dy));
        let lx = _mm256_sub_ps(_mm256_div_ps(_mm256_add_ps(qx, half), sx), half);
        let ly = _mm256_sub_ps(_mm256_div_ps(_mm256_add_ps(qy, half), sy), half);
        let a = _mm256_div_ps(qy, hm);
        let a = if p.b2t { _mm256_sub_ps(one, a) } else { a };
        let (vx, vy) = sample2(p.v, lx, ly);
        let at = _mm256_sub_ps(a, t);
        dx = _mm256_mul_ps(vx, at);
        dy = _mm256_mul_ps(vy, at);
    }
    _mm256_storeu_ps(du.as_mut_ptr(), dx);
    _mm256_storeu_ps(dv.as_mut_ptr(), dy);
}
