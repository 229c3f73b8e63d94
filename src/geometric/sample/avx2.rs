//! The renderer's row loop ([`super::Frame::row`]) eight pixels at a time with AVX2.
//!
//! The same operations in the same order as the scalar loop (no fused multiply–add, the same
//! truncations and clamps), so the frames are the same (tested against the scalar loop):
//! gathers read the offsets and the exposure-weight tables, and each bilinear tap is one 16-byte
//! load of a packed pixel. Chosen at run time where the CPU has AVX2 (`DRSC_SIMD=off` keeps the scalar loop);
//! frames with a learned correction ([`super::BlendPlanes`]) keep the scalar loop.

use super::{Frame, Packed, RowOffsets, RowOut, RowWeights, NEGLIGIBLE};
use std::arch::x86_64::*;

/// The per-column tables of a frame, as eight-lane loads: the offset grid's two columns and
/// weight of each output column, and its nearest grid column.
pub(super) struct Columns {
    x0: Vec<i32>,
    x1: Vec<i32>,
    fx: Vec<f32>,
    near: Vec<usize>,
}

impl Columns {
    /// The tables for the horizontal upsampling table `tx`, where the AVX2 loop runs: the CPU
    /// has AVX2, `plain` (no learned correction), and the views' float indices fit in `i32`.
    pub(super) fn new(tx: &[(usize, usize, f32)], view: &Packed, plain: bool) -> Option<Self> {
        let fits = view
            .px
            .len()
            .checked_mul(4)
            .is_some_and(|n| n < i32::MAX as usize);
        if !(plain && fits && crate::simd::avx2()) {
            return None;
        }
        Some(Self {
            x0: tx.iter().map(|c| c.0 as i32).collect(),
            x1: tx.iter().map(|c| c.1 as i32).collect(),
            fx: tx.iter().map(|c| c.2).collect(),
            near: tx
                .iter()
                .map(|&(a, b, f)| if f < 0.5 { a } else { b })
                .collect(),
        })
    }
}

/// `r[idx]`, eight lanes.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn gather(r: *const f32, idx: __m256i) -> __m256 {
    _mm256_i32gather_ps::<4>(r, idx)
}

/// `r[x0] + fx·(r[x1] − r[x0])`: a row of the offset grid at eight output columns.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn lerp(r: &[f32], x0: __m256i, x1: __m256i, fx: __m256) -> __m256 {
    let (a, b) = (gather(r.as_ptr(), x0), gather(r.as_ptr(), x1));
    _mm256_add_ps(a, _mm256_mul_ps(fx, _mm256_sub_ps(b, a)))
}

/// [`RowWeights::at`] of eight rows `y` ∈ [0, H − 1].
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn weight(wt: &RowWeights, y: __m256) -> __m256 {
    let s = _mm256_mul_ps(y, _mm256_set1_ps(wt.per_row));
    let last = _mm256_set1_epi32(wt.lut.len() as i32 - 2);
    let i = _mm256_min_epi32(_mm256_cvttps_epi32(s), last);
    let f = _mm256_sub_ps(s, _mm256_cvtepi32_ps(i));
    let (l0, l1) = (
        gather(wt.lut.as_ptr(), i),
        gather(wt.lut.as_ptr().add(1), i),
    );
    _mm256_add_ps(l0, _mm256_mul_ps(f, _mm256_sub_ps(l1, l0)))
}

/// [`Packed::at`] at eight positions already clamped to the image: `[R, G, B]`.
///
/// Each tap is one 16-byte load of a packed pixel, two pixels (`i`, `i + 4`) per register,
/// interpolated there, and the four registers are transposed to channels at the end.
///
/// # Safety
/// The CPU must have AVX2, and `qx`, `qy` must lie in `[0, W − 1]`, `[0, H − 1]`.
#[inline]
#[target_feature(enable = "avx2")]
pub(in crate::geometric) unsafe fn bilinear(v: &Packed, qx: __m256, qy: __m256) -> [__m256; 3] {
    let (ix, iy) = (_mm256_cvttps_epi32(qx), _mm256_cvttps_epi32(qy));
    let sx = _mm256_sub_ps(qx, _mm256_cvtepi32_ps(ix));
    let sy = _mm256_sub_ps(qy, _mm256_cvtepi32_ps(iy));
    let w = _mm256_set1_epi32(v.w as i32);
    let k0 = _mm256_add_epi32(_mm256_mullo_epi32(iy, w), ix);
    // The next row and column where they exist (all-ones lanes where they do).
    let down = _mm256_cmpgt_epi32(_mm256_set1_epi32(v.h as i32 - 1), iy);
    let right = _mm256_cmpgt_epi32(_mm256_set1_epi32(v.w as i32 - 1), ix);
    let k1 = _mm256_add_epi32(k0, _mm256_and_si256(down, w));
    let dx = _mm256_and_si256(right, _mm256_set1_epi32(1));
    let mut idx = [[0i32; 8]; 3];
    for (o, k) in idx.iter_mut().zip([k0, k1, dx]) {
        _mm256_storeu_si256(o.as_mut_ptr().cast(), k);
    }
    let [k0, k1, dx] = idx;
    let px = v.px.as_ptr().cast::<f32>();
    // Pixel `k`'s `[r, g, b, 0]` in the low half, pixel `l`'s in the high half.
    let pair = |k: i32, l: i32| _mm256_loadu2_m128(px.add(4 * l as usize), px.add(4 * k as usize));
    // Each lane's weights, spread over its pixel's four channels.
    let spread = |s: __m256, i: i32| {
        _mm256_permutevar8x32_ps(s, _mm256_setr_epi32(i, i, i, i, i + 4, i + 4, i + 4, i + 4))
    };
    let mut two = [_mm256_setzero_ps(); 4];
    for (i, o) in two.iter_mut().enumerate() {
        let j = i + 4;
        let p00 = pair(k0[i], k0[j]);
        let p01 = pair(k0[i] + dx[i], k0[j] + dx[j]);
        let p10 = pair(k1[i], k1[j]);
        let p11 = pair(k1[i] + dx[i], k1[j] + dx[j]);
        let (fx, fy) = (spread(sx, i as i32), spread(sy, i as i32));
        let top = _mm256_add_ps(p00, _mm256_mul_ps(fx, _mm256_sub_ps(p01, p00)));
        let bot = _mm256_add_ps(p10, _mm256_mul_ps(fx, _mm256_sub_ps(p11, p10)));
        *o = _mm256_add_ps(top, _mm256_mul_ps(fy, _mm256_sub_ps(bot, top)));
    }
    // In-lane 4×4 transpose: lane halves hold pixels 0–3 and 4–7.
    let t0 = _mm256_unpacklo_ps(two[0], two[1]); // r0 r1 g0 g1
    let t1 = _mm256_unpackhi_ps(two[0], two[1]); // b0 b1 0 0
    let t2 = _mm256_unpacklo_ps(two[2], two[3]); // r2 r3 g2 g3
    let t3 = _mm256_unpackhi_ps(two[2], two[3]); // b2 b3 0 0
    let r = _mm256_castpd_ps(_mm256_unpacklo_pd(
        _mm256_castps_pd(t0),
        _mm256_castps_pd(t2),
    ));
    let g = _mm256_castpd_ps(_mm256_unpackhi_pd(
        _mm256_castps_pd(t0),
        _mm256_castps_pd(t2),
    ));
    let b = _mm256_castpd_ps(_mm256_unpacklo_pd(
        _mm256_castps_pd(t1),
        _mm256_castps_pd(t3),
    ));
    [r, g, b]
}

/// [`super::to_byte`] of eight values, as `i32` lanes.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn to_byte(v: __m256) -> __m256i {
    let x = _mm256_mul_ps(
        _mm256_min_ps(_mm256_max_ps(v, _mm256_setzero_ps()), _mm256_set1_ps(1.0)),
        _mm256_set1_ps(255.0),
    );
    let k = _mm256_cvttps_epi32(_mm256_add_ps(x, _mm256_set1_ps(0.5)));
    let half_below = _mm256_sub_ps(_mm256_cvtepi32_ps(k), _mm256_set1_ps(0.5));
    // −1 where the sum was rounded up.
    let up = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(x, half_below));
    _mm256_add_epi32(k, up)
}

/// Renders the pixels of row `y` eight at a time, as many as fit; returns how many.
///
/// # Safety
/// The CPU must have AVX2 (`cols` exists only then: [`Columns::new`]).
#[target_feature(enable = "avx2")]
pub(super) unsafe fn row(
    f: &Frame<'_>,
    cols: &Columns,
    y: usize,
    ro: &RowOffsets,
    out: &mut RowOut<'_>,
) -> usize {
    let (a, b) = (f.a, f.b);
    let (w, h) = (a.w, a.h);
    let zero = _mm256_setzero_ps();
    let one = _mm256_set1_ps(1.0);
    let half = _mm256_set1_ps(0.5);
    let (wm, hm) = (
        _mm256_set1_ps((w - 1) as f32),
        _mm256_set1_ps((h - 1) as f32),
    );
    let yf = _mm256_set1_ps(y as f32);
    let lanes = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
    let negligible = _mm256_set1_ps(NEGLIGIBLE);
    let agree_k = _mm256_set1_ps(f.inv_agree / 3.0);
    let sign = _mm256_set1_ps(-0.0);
    let [au, av, bu, bv] = &ro.uv;
    let mut x = 0;
    while x + 8 <= w {
        let x0 = _mm256_loadu_si256(cols.x0.as_ptr().add(x).cast());
        let x1 = _mm256_loadu_si256(cols.x1.as_ptr().add(x).cast());
        let fx = _mm256_loadu_ps(cols.fx.as_ptr().add(x));
        // `x as f32` per lane, exact below 2²⁴.
        let xf = _mm256_add_ps(_mm256_set1_ps(x as f32), lanes);
        let clamp = |v: __m256, hi: __m256| _mm256_min_ps(_mm256_max_ps(v, zero), hi);
        let qax = clamp(_mm256_add_ps(xf, lerp(au, x0, x1, fx)), wm);
        let qay = clamp(_mm256_add_ps(yf, lerp(av, x0, x1, fx)), hm);
        let qbx = clamp(_mm256_add_ps(xf, lerp(bu, x0, x1, fx)), wm);
        let qby = clamp(_mm256_add_ps(yf, lerp(bv, x0, x1, fx)), hm);
        let (wa, wb) = (weight(&f.wt_a, qay), weight(&f.wt_b, qby));
        let take_a = _mm256_cmp_ps::<_CMP_GE_OQ>(wa, _mm256_mul_ps(negligible, wb));
        let take_b = _mm256_cmp_ps::<_CMP_GE_OQ>(wb, _mm256_mul_ps(negligible, wa));
        // All-ones lanes where the views are averaged by agreement.
        let averaged = if f.inv_agree > 0.0 {
            match f.except {
                None => _mm256_castsi256_ps(_mm256_set1_epi32(-1)),
                Some(e) => {
                    let m: [i32; 8] =
                        std::array::from_fn(|i| -i32::from(!e[ro.except_row + cols.near[x + i]]));
                    _mm256_castsi256_ps(_mm256_loadu_si256(m.as_ptr().cast()))
                }
            }
        } else {
            zero
        };
        let any = |m: __m256| _mm256_movemask_ps(_mm256_or_ps(m, averaged)) != 0;
        let sa = if any(take_a) {
            bilinear(a, qax, qay)
        } else {
            [zero; 3]
        };
        let sb = if any(take_b) {
            bilinear(b, qbx, qby)
        } else {
            [zero; 3]
        };
        // The exposure-time blend, as the scalar loop sums it.
        let (ka, kb) = (_mm256_and_ps(take_a, wa), _mm256_and_ps(take_b, wb));
        let inv = _mm256_div_ps(one, _mm256_add_ps(_mm256_add_ps(zero, ka), kb));
        let mut rgb = [zero; 3];
        for c in 0..3 {
            let acc = _mm256_add_ps(
                _mm256_add_ps(zero, _mm256_mul_ps(ka, sa[c])),
                _mm256_mul_ps(kb, sb[c]),
            );
            rgb[c] = _mm256_mul_ps(acc, inv);
        }
        if _mm256_movemask_ps(averaged) != 0 {
            let abs = |v: __m256| _mm256_andnot_ps(sign, v);
            let diff = _mm256_add_ps(
                _mm256_add_ps(
                    abs(_mm256_sub_ps(sa[0], sb[0])),
                    abs(_mm256_sub_ps(sa[1], sb[1])),
                ),
                abs(_mm256_sub_ps(sa[2], sb[2])),
            );
            let d = _mm256_mul_ps(diff, agree_k);
            let d2 = _mm256_mul_ps(d, d);
            let gate = _mm256_div_ps(
                one,
                _mm256_add_ps(
                    _mm256_add_ps(one, d2),
                    _mm256_mul_ps(_mm256_mul_ps(half, d2), d2),
                ),
            );
            let p = _mm256_add_ps(
                _mm256_mul_ps(
                    _mm256_sub_ps(one, gate),
                    _mm256_div_ps(wa, _mm256_add_ps(wa, wb)),
                ),
                _mm256_mul_ps(half, gate),
            );
            for c in 0..3 {
                let mixed = _mm256_add_ps(sb[c], _mm256_mul_ps(p, _mm256_sub_ps(sa[c], sb[c])));
                // The scalar loop divides the mix by its weight sum, 1.
                rgb[c] = _mm256_blendv_ps(rgb[c], _mm256_mul_ps(mixed, one), averaged);
            }
        }
        // `+ 0.0`: the scalar loop adds the (absent) residual before clamping.
        let rgb = rgb.map(|v| clamp(_mm256_add_ps(v, zero), one));
        match out {
            RowOut::Planar(rows) => {
                for (row, v) in rows.iter_mut().zip(rgb) {
                    _mm256_storeu_ps(row[x..x + 8].as_mut_ptr(), v);
                }
            }
            RowOut::Rgb8(row) => {
                let mut bytes = [[0i32; 8]; 3];
                for (o, v) in bytes.iter_mut().zip(rgb) {
                    _mm256_storeu_si256(o.as_mut_ptr().cast(), to_byte(v));
                }
                for (i, px) in row[3 * x..3 * x + 24].chunks_exact_mut(3).enumerate() {
                    for (c, o) in px.iter_mut().enumerate() {
                        *o = bytes[c][i] as u8;
                    }
                }
            }
        }
        x += 8;
    }
    x
}
