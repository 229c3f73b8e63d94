//! Reference rows, distortion maps D (network input), BDWarping time maps T and mask U.
//!
//! Every map is constant along a row, so the builders return one `f32` per row; expand with
//! [`row_map_tensor`]. The arithmetic follows the official `data/distortion_prior.py` in `f32`
//! with the same operation order, so the maps match the reference bit for bit.

use tch::{Device, Kind, Tensor};

/// The `n` reference rows `linspace(0, H−1, n)` (f64, like numpy), `ref_k = k(H−1)/(n−1)`.
pub fn ref_rows(h: usize, n: usize) -> Vec<f64> {
    match n {
        0 => vec![],
        1 => vec![0.0],
        _ => {
            let last = (h as f64) - 1.0;
            let step = last / ((n - 1) as f64);
            // numpy linspace: start + k*step, with the endpoint set exactly.
            (0..n)
                .map(|k| if k == n - 1 { last } else { k as f64 * step })
                .collect()
        }
    }
}

/// `m(y) = y/(H−1)` in f32, as torch computes `arange(H).float() / (h-1)`.
fn row_fraction(h: usize) -> Vec<f32> {
    let d = (h as f32) - 1.0;
    (0..h).map(|y| y as f32 / d).collect()
}

/// t2b distortion map `D_t(y) ≈ (y − ref)/(H−1)`: the signed scan-time offset of row `y` from the
/// reference row, per row (length `h`). Requires `h ≥ 2` and `0 ≤ ref ≤ h−1`.
pub fn distortion_t2b(h: usize, ref_row: f64) -> Vec<f32> {
    let m = row_fraction(h);
    let fl = ref_row.floor();
    let base = m[fl as usize];
    let frac = ((ref_row - fl) * (1.0 / ((h as f64) - 1.0))) as f32;
    m.iter().map(|&v| (v - base) - frac).collect()
}

/// b2t distortion map `D_b(y) ≈ ((H−1−y) − ref)/(H−1)`, per row.
pub fn distortion_b2t(h: usize, ref_row: f64) -> Vec<f32> {
    let m: Vec<f32> = row_fraction(h).into_iter().map(|v| -v).collect();
    let q = (h as f64) - 1.0 - ref_row;
    let fl = q.floor();
    let base = m[fl as usize];
    let frac = ((q - fl) * (1.0 / ((h as f64) - 1.0))) as f32;
    m.iter().map(|&v| (v - base) + frac).collect()
}

/// The three BDWarping planes of one reference row (SELFDRSC.md §2.3), per row.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeMap {
    /// `Tf = min(ρ/ref, 1)`: time from the start frame towards the reference frame.
    pub forward: Vec<f32>,
    /// `Tb = (ρ − ref)/(H−1−ref)` below the reference row, 0 above it.
    pub backward: Vec<f32>,
    /// `U = 1` where `ρ ≤ ref`, else 0.
    pub mask: Vec<f32>,
}

fn time_map_raw(h: usize, ref_row: f64, reverse: bool) -> TimeMap {
    let r = ref_row as f32;
    let m: Vec<f32> = (0..h).map(|y| y as f32 / r).collect();
    let forward: Vec<f32> = m.iter().map(|&v| if v > 1.0 { 1.0 } else { v }).collect();
    let mask: Vec<f32> = m
        .iter()
        .map(|&v| match v {
            v if v.is_nan() => v,
            v if v <= 1.0 => 1.0,
            _ => 0.0,
        })
        .collect();
    let below = if reverse { -1.0 } else { 0.0 };
    let raw: Vec<f32> = m
        .iter()
        .map(|&v| {
            if v < 1.0 {
                below
            } else if v >= 1.0 {
                v - 1.0
            } else {
                v // NaN stays NaN, as in torch's masked assignments
            }
        })
        .collect();
    // torch's max() propagates NaN.
    let max = if raw.iter().any(|v| v.is_nan()) {
        f32::NAN
    } else {
        raw.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    };
    let mut backward: Vec<f32> = raw.iter().map(|&v| v / max).collect();
    if reverse {
        for v in backward.iter_mut() {
            if *v < 0.0 {
                *v = 0.0;
            }
        }
    }
    let mut tm = TimeMap {
        forward,
        backward,
        mask,
    };
    if reverse {
        tm.forward.reverse();
        tm.backward.reverse();
        tm.mask.reverse();
    }
    tm
}

/// t2b time maps for reference row `ref` (ρ = r). `ref = 0` or `ref = H−1` yield the NaN planes
/// the official code also builds (never consumed; see SELFDRSC.md §2.3).
pub fn time_map_t2b(h: usize, ref_row: f64) -> TimeMap {
    time_map_raw(h, ref_row, false)
}

/// b2t time maps (ρ = H−1−r): the t2b maps flipped vertically.
pub fn time_map_b2t(h: usize, ref_row: f64) -> TimeMap {
    time_map_raw(h, ref_row, true)
}

/// Expands per-row values to a `[H, W]` f32 tensor (constant along each row).
pub fn row_map_tensor(rows: &[f32], w: usize, device: Device) -> Tensor {
    Tensor::from_slice(rows)
        .to_device(device)
        .view([rows.len() as i64, 1])
        .expand([rows.len() as i64, w as i64], false)
        .contiguous()
}

/// The network's 6-channel encoding `[Dt(ref0), Dt(ref_m), Dt(ref_last), Db(ref0), Db(ref_m),
/// Db(ref_last)]` for slot reference rows `refs = [ref0, ref_m, ref_last]`, as `[6, H, W]`.
pub fn encoding_tensor(h: usize, w: usize, refs: [f64; 3], device: Device) -> Tensor {
    let mut maps = Vec::with_capacity(6);
    for r in refs {
        maps.push(row_map_tensor(&distortion_t2b(h, r), w, device));
    }
    for r in refs {
        maps.push(row_map_tensor(&distortion_b2t(h, r), w, device));
    }
    Tensor::stack(&maps, 0).to_kind(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ref_rows_match_linspace() {
        let r = ref_rows(64, 9);
        assert_eq!(r.len(), 9);
        assert_eq!(r[0], 0.0);
        assert_eq!(r[3], 23.625);
        assert_eq!(r[8], 63.0);
    }

    #[test]
    fn distortion_is_scan_offset() {
        let h = 540;
        for &r in &[0.0, 134.75, 539.0] {
            let t = distortion_t2b(h, r);
            let b = distortion_b2t(h, r);
            for y in [0usize, 17, 539] {
                let et = ((y as f64) - r) / 539.0;
                let eb = ((539.0 - y as f64) - r) / 539.0;
                assert!((t[y] as f64 - et).abs() < 1e-6, "t2b r={r} y={y}");
                assert!((b[y] as f64 - eb).abs() < 1e-6, "b2t r={r} y={y}");
            }
        }
    }

    #[test]
    fn time_maps_follow_closed_form() {
        let h = 540;
        let r = 200.0;
        let t = time_map_t2b(h, r);
        for y in [0usize, 100, 200, 201, 539] {
            let yf = y as f64;
            assert!((t.forward[y] as f64 - (yf / r).min(1.0)).abs() < 1e-6);
            let tb = if yf >= r { (yf - r) / (539.0 - r) } else { 0.0 };
            assert!((t.backward[y] as f64 - tb).abs() < 1e-6);
            assert_eq!(t.mask[y], if yf <= r { 1.0 } else { 0.0 });
        }
        let b = time_map_b2t(h, r);
        for y in 0..h {
            assert_eq!(b.forward[y], t.forward[h - 1 - y]);
            assert_eq!(b.mask[y], t.mask[h - 1 - y]);
            assert!((b.backward[y] - t.backward[h - 1 - y]).abs() < 1e-6);
        }
    }
}
