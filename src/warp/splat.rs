//! Gaussian forward splatting and complementary flow reversal (CFR), SELFDRSC.md §5.3
//! (`fwarp`, `sample_one` and `CFR_flow_t_align` of the official `network_rsgenerator.py`).
//!
//! Both are differentiable with respect to the splatted values *and* the Gaussian weights (hence
//! the displacement's fractional part); `floor` itself has no gradient. Accumulation uses
//! `index_put(accumulate=true)`, deterministic on the CPU and atomic (not bit-reproducible) on
//! CUDA, like the official `put_`.

use tch::{Kind, Tensor};

/// The four footprint corners `(row offset a, column offset b)` in the official summation order.
const CORNERS: [(i64, i64); 4] = [(0, 0), (0, 1), (1, 0), (1, 1)];

/// Forward-splats `values` by `disp`.
///
/// Every source pixel `(i, j)` with displacement `(du, dv) = disp[:, 0..2]` (column, row) is sent
/// to the four targets `(i + ⌊dv⌋ + a, j + ⌊du⌋ + b)`, `a, b ∈ {0, 1}`, with the weight
/// `exp(−((dv − ⌊dv⌋ − a)² + (du − ⌊du⌋ − b)²))`. Targets outside the image are dropped.
///
/// * `values`: `[N, C, H, W]`
/// * `disp`: `[N, 2, H, W]` in pixels
/// * returns `(Σ w·values, Σ w)`, both `[N, C, H, W]` (the weight sum is the same for every
///   channel, as in the official code)
pub fn splat(values: &Tensor, disp: &Tensor) -> (Tensor, Tensor) {
    let s = values.size();
    let (n, c, h, w) = (s[0], s[1], s[2], s[3]);
    let dev = values.device();
    let kind = values.kind();
    let du = disp.narrow(1, 0, 1);
    let dv = disp.narrow(1, 1, 1);
    let fu = du.detach().floor();
    let fv = dv.detach().floor();
    let rows = Tensor::arange(h, (Kind::Int64, dev)).view([1, 1, h, 1]);
    let cols = Tensor::arange(w, (Kind::Int64, dev)).view([1, 1, 1, w]);
    // Offset of each (n, c) plane in the flattened output.
    let plane = (Tensor::arange(n * c, (Kind::Int64, dev)) * (h * w)).view([n, c, 1, 1]);
    let mut out: Option<Tensor> = None;
    let mut norm: Option<Tensor> = None;
    for (a, b) in CORNERS {
        let tv = &fv + a as f64;
        let tu = &fu + b as f64;
        let wgt = (-((&dv - &tv).square() + (&du - &tu).square())).exp();
        let r = tv.to_kind(Kind::Int64) + &rows;
        let q = tu.to_kind(Kind::Int64) + &cols;
        let valid = r
            .ge(0)
            .logical_and(&r.lt(h))
            .logical_and(&q.ge(0))
            .logical_and(&q.lt(w))
            .expand([n, c, h, w], false);
        let ids = (&plane + r * w + q).expand([n, c, h, w], false);
        let ids = ids.masked_select(&valid);
        let wgt_c = wgt.expand([n, c, h, w], false);
        let v = (values * &wgt_c).masked_select(&valid);
        let wv = wgt_c.masked_select(&valid);
        let zeros = Tensor::zeros([n * c * h * w], (kind, dev));
        let o = zeros.index_put(&[Some(&ids)], &v, true).view([n, c, h, w]);
        let z = zeros.index_put(&[Some(&ids)], &wv, true).view([n, c, h, w]);
        out = Some(match out {
            None => o,
            Some(acc) => acc + o,
        });
        norm = Some(match norm {
            None => z,
            Some(acc) => acc + z,
        });
    }
    // CORNERS is non-empty, so both are set.
    (
        out.unwrap_or_else(|| Tensor::zeros([n, c, h, w], (kind, dev))),
        norm.unwrap_or_else(|| Tensor::zeros([n, c, h, w], (kind, dev))),
    )
}

/// Complementary flow reversal `CFR(F_ab, F_ba, t)` → `(f_t→a, f_t→b)` (SELFDRSC.md §5.3).
///
/// `F_ab` is splatted by `t·F_ab` and `F_ba` by `(1−t)·F_ba` (t at the source pixel); at each
/// target, with t at the target, `f_t→a = (−(1−t)t·S_a + t²·S_b)/den` and
/// `f_t→b = ((1−t)²·S_a − t(1−t)·S_b)/den`, `den = (1−t)N_a + t·N_b`. Holes (`den = 0`) keep the
/// numerator, which is 0 there. The hole mask has no gradient.
///
/// * `f_ab`, `f_ba`: `[N, 2, H, W]` backward flows in pixels
/// * `t`: `[N, 1, H, W]` time map in [0, 1]
pub fn cfr(f_ab: &Tensor, f_ba: &Tensor, t: &Tensor) -> (Tensor, Tensor) {
    let (s_a, n_a) = splat(f_ab, &(t * f_ab));
    let one_t = 1.0 - t;
    let (s_b, n_b) = splat(f_ba, &(&one_t * f_ba));
    // Same operation order as the official code.
    let ft_a = (-&one_t) * t * &s_a + t * t * &s_b;
    let ft_b = &one_t * &one_t * &s_a - t * &one_t * &s_b;
    let norm = &one_t * n_a + t * n_b;
    let m = norm.detach().gt(0.0).to_kind(norm.kind());
    let inv = 1.0 - &m;
    let den = &norm + &inv;
    let fa = &inv * &ft_a + &m * (&ft_a / &den);
    let fb = &inv * &ft_b + &m * (&ft_b / &den);
    (fa, fb)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn zero_displacement_weight_pattern() {
        let v = Tensor::ones([1, 1, 4, 5], (Kind::Float, Device::Cpu));
        let d = Tensor::zeros([1, 2, 4, 5], (Kind::Float, Device::Cpu));
        let (_, norm) = splat(&v, &d);
        let at = |i: i64, j: i64| f64::try_from(norm.get(0).get(0).get(i).get(j)).unwrap();
        assert!((at(0, 0) - 1.0).abs() < 1e-6);
        assert!((at(0, 2) - (1.0 + (-1f64).exp())).abs() < 1e-6);
        assert!((at(2, 2) - (1.0 + 2.0 * (-1f64).exp() + (-2f64).exp())).abs() < 1e-6);
    }

    #[test]
    fn gradient_reaches_values_and_weights() {
        let v = Tensor::rand([1, 2, 6, 7], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let d = (Tensor::rand([1, 2, 6, 7], (Kind::Float, Device::Cpu)) * 3.0 - 1.5)
            .set_requires_grad(true);
        let (o, n) = splat(&v, &d);
        (o.sum(Kind::Float) + n.sum(Kind::Float)).backward();
        assert!(f64::try_from(v.grad().abs().sum(Kind::Float)).unwrap() > 0.0);
        assert!(f64::try_from(d.grad().abs().sum(Kind::Float)).unwrap() > 0.0);
    }

    /// Brute-force loop splat against the tensor one.
    #[test]
    fn matches_brute_force() {
        let (h, w) = (5i64, 6i64);
        let v = Tensor::rand([1, 1, h, w], (Kind::Float, Device::Cpu));
        let d = Tensor::rand([1, 2, h, w], (Kind::Float, Device::Cpu)) * 5.0 - 2.5;
        let (o, n) = splat(&v, &d);
        let vv: Vec<f32> = Vec::try_from(v.flatten(0, -1)).unwrap();
        let dd: Vec<f32> = Vec::try_from(d.flatten(0, -1)).unwrap();
        let mut so = vec![0f64; (h * w) as usize];
        let mut sn = vec![0f64; (h * w) as usize];
        for i in 0..h {
            for j in 0..w {
                let k = (i * w + j) as usize;
                let (du, dv) = (dd[k] as f64, dd[(h * w) as usize + k] as f64);
                for (a, b) in CORNERS {
                    let (r, q) = (i + dv.floor() as i64 + a, j + du.floor() as i64 + b);
                    if r < 0 || r >= h || q < 0 || q >= w {
                        continue;
                    }
                    let g = (-((dv - dv.floor() - a as f64).powi(2)
                        + (du - du.floor() - b as f64).powi(2)))
                    .exp();
                    so[(r * w + q) as usize] += g * vv[k] as f64;
                    sn[(r * w + q) as usize] += g;
                }
            }
        }
        let oo: Vec<f32> = Vec::try_from(o.flatten(0, -1)).unwrap();
        let on: Vec<f32> = Vec::try_from(n.flatten(0, -1)).unwrap();
        for k in 0..so.len() {
            assert!((oo[k] as f64 - so[k]).abs() < 1e-5);
            assert!((on[k] as f64 - sn[k]).abs() < 1e-5);
        }
    }
}
