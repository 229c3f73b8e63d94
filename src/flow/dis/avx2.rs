//! The DIS flow's three hottest loops eight lanes at a time with AVX2: the patch search's
//! warp-and-moments of an 8 × 8 patch (one row per register), the densification of a patch's
//! row segment, and the interior pixels of a Jacobi sweep of the refinement.
//!
//! Each does the same operations in the same order as its scalar loop in [`super`] (no fused
//! multiply–add; a lane per pixel, so every pixel's sums keep their order), so the flow is the
//! same bit for bit (tested against the scalar loops). Chosen at run time
//! ([`crate::simd::avx2`]); the callers keep the scalar loops for other patch sizes and at the
//! image borders.

use super::{JacobiSystem, Plane, Template};
use std::arch::x86_64::*;

/// The patch side the search kernel handles (one AVX2 register per patch row).
pub(super) const N: usize = 8;

/// `acc + a·b`, two rounded operations (as the scalar code).
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn add_mul(acc: __m256, a: __m256, b: __m256) -> __m256 {
    _mm256_add_ps(acc, _mm256_mul_ps(a, b))
}

/// `a + f·(b − a)`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn lerp(a: __m256, b: __m256, f: __m256) -> __m256 {
    _mm256_add_ps(a, _mm256_mul_ps(f, _mm256_sub_ps(b, a)))
}

/// Eight bilinear samples of `b` from `p = &b.data[iy·w + ix]` with fixed weights: the scalar
/// `bilinear_row`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn bilinear8(p: *const f32, w: usize, fx: __m256, fy: __m256) -> __m256 {
    let (q0, q1) = (_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(1)));
    let (s0, s1) = (_mm256_loadu_ps(p.add(w)), _mm256_loadu_ps(p.add(w + 1)));
    let top = lerp(q0, q1, fx);
    let bot = lerp(s0, s1, fx);
    lerp(top, bot, fy)
}

/// `p[k..k + 8]`, unchecked.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn ld(p: &[f32], k: usize) -> __m256 {
    _mm256_loadu_ps(p.as_ptr().add(k))
}

/// The eight lanes of `v`, summed left to right as `Iterator::sum` does.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn lane_sum(v: __m256) -> f32 {
    let mut a = [0.0f32; 8];
    _mm256_storeu_ps(a.as_mut_ptr(), v);
    a.iter().sum::<f32>()
}

/// [`Template::moments`] of the 8 × 8 patch of `b` at `(ix + fx, iy + fy)` (`fx`, `fy` in
/// [0, 1)), without the intermediate buffer.
///
/// # Safety
/// The CPU has AVX2; `ix + 8 < b.w`, `iy + 8 < b.h` (the scalar in-image test) and the
/// template is 8 × 8.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn moments8(
    b: &Plane,
    (ix, iy): (usize, usize),
    (fx, fy): (f32, f32),
    tpl: &Template,
) -> [f32; 4] {
    debug_assert!(ix + N < b.w && iy + N < b.h && tpl.t.len() == N * N);
    let (vfx, vfy) = (_mm256_set1_ps(fx), _mm256_set1_ps(fy));
    let mut acc = [_mm256_setzero_ps(); 4];
    let base = b.data.as_ptr().add(iy * b.w + ix);
    for j in 0..N {
        let w = bilinear8(base.add(j * b.w), b.w, vfx, vfy);
        let d = _mm256_sub_ps(w, _mm256_loadu_ps(tpl.t.as_ptr().add(j * N)));
        acc[0] = _mm256_add_ps(acc[0], d);
        acc[1] = add_mul(acc[1], d, d);
        acc[2] = add_mul(acc[2], _mm256_loadu_ps(tpl.gx.as_ptr().add(j * N)), d);
        acc[3] = add_mul(acc[3], _mm256_loadu_ps(tpl.gy.as_ptr().add(j * N)), d);
    }
    [
        lane_sum(acc[0]),
        lane_sum(acc[1]),
        lane_sum(acc[2]),
        lane_sum(acc[3]),
    ]
}

/// One patch's contribution to eight pixels of a densified row: `b` sampled from
/// `&b.data[iy·w + ix]` with weights `(fx, fy)` against `a_row` (the first image's pixels),
/// the patch's brightness offset `off` and flow `f`, added to the sums `u`, `v`, `sw` (the
/// scalar loop of `densify`).
///
/// # Safety
/// The CPU has AVX2; `ix + 8 < b.w`, `iy + 1 < b.h`; `a_row`, `u`, `v` and `sw` hold at least
/// eight values.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn densify8(
    b: &Plane,
    (ix, iy): (usize, usize),
    (fx, fy): (f32, f32),
    a_row: &[f32],
    off: f32,
    f: [f32; 2],
    (u, v, sw): (&mut [f32], &mut [f32], &mut [f32]),
) {
    debug_assert!(ix + N < b.w && iy + 1 < b.h);
    debug_assert!(a_row.len() >= N && u.len() >= N && v.len() >= N && sw.len() >= N);
    let val = bilinear8(
        b.data.as_ptr().add(iy * b.w + ix),
        b.w,
        _mm256_set1_ps(fx),
        _mm256_set1_ps(fy),
    );
    let d = _mm256_sub_ps(
        _mm256_sub_ps(val, _mm256_loadu_ps(a_row.as_ptr())),
        _mm256_set1_ps(off),
    );
    let abs = _mm256_andnot_ps(_mm256_set1_ps(-0.0), d);
    // `f32::max(x, 1)` is 1 for a NaN `x`, as `max_ps` with the 1 second.
    let den = _mm256_max_ps(
        _mm256_mul_ps(_mm256_set1_ps(255.0), abs),
        _mm256_set1_ps(1.0),
    );
    let wt = _mm256_div_ps(_mm256_set1_ps(1.0), den);
    let (pu, pv, ps) = (u.as_mut_ptr(), v.as_mut_ptr(), sw.as_mut_ptr());
    _mm256_storeu_ps(pu, add_mul(_mm256_loadu_ps(pu), wt, _mm256_set1_ps(f[0])));
    _mm256_storeu_ps(pv, add_mul(_mm256_loadu_ps(pv), wt, _mm256_set1_ps(f[1])));
    _mm256_storeu_ps(ps, _mm256_add_ps(_mm256_loadu_ps(ps), wt));
}

/// The Jacobi update of the pixels `k0 .. k0 + 8·⌊len/8⌋` (indices into the whole plane), all of
/// them interior (four neighbours), from the increments `du`, `dv` into `ou`, `ov` (the row's
/// outputs, `ou[0]` is pixel `k0`). Returns how many pixels it did; the caller does the rest.
///
/// # Safety
/// The CPU has AVX2; every pixel in the range has its four neighbours inside the planes.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn jacobi_interior(
    s: &JacobiSystem,
    k0: usize,
    len: usize,
    (du, dv): (&[f32], &[f32]),
    (ou, ov): (&mut [f32], &mut [f32]),
) -> usize {
    let w = s.w;
    let done = len / 8 * 8;
    debug_assert!(k0 > w && k0 + done + w <= du.len() && ou.len() >= done);
    for i in (0..done).step_by(8) {
        let k = k0 + i;
        let (mut su, mut sv) = (ld(s.cu, k), ld(s.cv, k));
        // Left, right, up, down: the scalar order.
        let e = ld(s.er, k - 1);
        su = add_mul(su, e, ld(du, k - 1));
        sv = add_mul(sv, e, ld(dv, k - 1));
        let e = ld(s.er, k);
        su = add_mul(su, e, ld(du, k + 1));
        sv = add_mul(sv, e, ld(dv, k + 1));
        let e = ld(s.ed, k - w);
        su = add_mul(su, e, ld(du, k - w));
        sv = add_mul(sv, e, ld(dv, k - w));
        let e = ld(s.ed, k);
        su = add_mul(su, e, ld(du, k + w));
        sv = add_mul(sv, e, ld(dv, k + w));
        let (i11, i12, i22) = (ld(s.i11, k), ld(s.i12, k), ld(s.i22, k));
        let nu = _mm256_add_ps(_mm256_mul_ps(i11, su), _mm256_mul_ps(i12, sv));
        let nv = _mm256_add_ps(_mm256_mul_ps(i12, su), _mm256_mul_ps(i22, sv));
        _mm256_storeu_ps(ou.as_mut_ptr().add(i), nu);
        _mm256_storeu_ps(ov.as_mut_ptr().add(i), nv);
    }
    done
}
