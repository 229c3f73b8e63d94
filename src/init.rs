//! Parameter initialisation shared by every network (DRSC, PWC-Net): the deterministic weights
//! of the fixtures (fixtures README §3) — SplitMix64 streams seeded by the CRC-32 of each
//! parameter name, scaled by module type — used by the parity tests and for small reproducible
//! untrained models (server tests, benchmarks), and the seeded training init.

use tch::{nn, Tensor};

/// What kind of module owns a parameter (decides its scale).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    Conv,
    TransposedConv,
    Bias,
    Prelu,
}

/// SplitMix64 output `z` after advancing `state` once (the standard generator).
pub fn splitmix64_next(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `u = (z >> 40)/2^24·2 − 1 ∈ [−1, 1)`.
pub fn unit(z: u64) -> f64 {
    ((z >> 40) as f64) / 16_777_216.0 * 2.0 - 1.0
}

/// The `n` values of parameter `name` with the given kind and shape, with conv gain `gain`.
pub fn deterministic_values(name: &str, kind: ParamKind, shape: &[i64], gain: f64) -> Vec<f32> {
    let n: i64 = shape.iter().product();
    if kind == ParamKind::Prelu {
        return vec![0.25; n as usize];
    }
    let mut state = crc32fast::hash(name.as_bytes()) as u64;
    let fan_in = match kind {
        ParamKind::Conv => shape[1] * shape[2] * shape[3],
        ParamKind::TransposedConv => shape[0] * shape[2] * shape[3],
        _ => 1,
    } as f64;
    (0..n)
        .map(|_| {
            let u = unit(splitmix64_next(&mut state));
            match kind {
                ParamKind::Bias => (0.01 * u) as f32,
                _ if gain == 1.0 => (u / fan_in.sqrt()) as f32,
                _ => ((gain * u) / fan_in.sqrt()) as f32,
            }
        })
        .collect()
}

/// Fills every variable of `vs` with PyTorch's default initialisation of `nn.Conv2d` /
/// `nn.ConvTranspose2d` / `nn.PReLU` (what the original was trained from; tch's own default is
/// √6 wider): weights and biases `U(−1/√fan_in, 1/√fan_in)`, `fan_in = shape[1]·kh·kw` of the
/// weight, PReLU 0.25;
/// drawn from SplitMix64 streams seeded by `seed` and the parameter name.
/// Unlike libtorch's global generator this does not depend on what other threads draw, so a
/// training run's initialisation is reproducible from its seed alone.
pub fn fill_seeded(vs: &nn::VarStore, seed: u64, kind_of: impl Fn(&str, &[i64]) -> ParamKind) {
    let vars = vs.variables();
    tch::no_grad(|| {
        for (name, t) in vars.iter() {
            let shape = t.size();
            let kind = kind_of(name, &shape);
            let weight_shape = match kind {
                ParamKind::Bias => name
                    .strip_suffix("bias")
                    .and_then(|stem| vars.get(&format!("{stem}weight")))
                    .map(|w| w.size()),
                _ => Some(shape.clone()),
            };
            let fan_in = weight_shape
                .filter(|s| s.len() == 4)
                .map_or(1, |s| s[1] * s[2] * s[3]) as f64;
            let n: i64 = shape.iter().product();
            let vals: Vec<f32> = if kind == ParamKind::Prelu {
                vec![0.25; n as usize]
            } else {
                let mut state = crc32fast::hash(format!("{name}#seed={seed}").as_bytes()) as u64
                    ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
                // PyTorch's default (`kaiming_uniform_(a=√5)` for weights): bound 1/√fan_in
                // for weights and biases alike.
                (0..n)
                    .map(|_| (unit(splitmix64_next(&mut state)) / fan_in.sqrt()) as f32)
                    .collect()
            };
            let src = Tensor::from_slice(&vals)
                .view(shape.as_slice())
                .to_device(t.device());
            let mut t = t.shallow_clone();
            t.copy_(&src.to_kind(t.kind()));
        }
    });
}

/// Fills every variable of `vs` deterministically. `kind_of` classifies parameter names.
pub fn fill_deterministic(
    vs: &nn::VarStore,
    gain: f64,
    kind_of: impl Fn(&str, &[i64]) -> ParamKind,
) {
    tch::no_grad(|| {
        for (name, mut t) in vs.variables() {
            let shape = t.size();
            let vals = deterministic_values(&name, kind_of(&name, &shape), &shape, gain);
            let src = Tensor::from_slice(&vals)
                .view(shape.as_slice())
                .to_device(t.device());
            t.copy_(&src.to_kind(t.kind()));
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_standard_vector() {
        let mut s = 0u64;
        assert_eq!(splitmix64_next(&mut s), 0xE220_A839_7B1D_CDAF);
    }

    #[test]
    fn readme_test_vectors() {
        let name = "flow_net.block0.conv0.0.0.weight";
        assert_eq!(crc32fast::hash(name.as_bytes()), 0x7ce3_9345);
        let v = deterministic_values(name, ParamKind::Conv, &[192, 12, 3, 3], 1.0);
        let bits: Vec<u32> = v[..4].iter().map(|x| x.to_bits()).collect();
        assert_eq!(bits, vec![0x3ca4f8f5, 0x3c0f34a3, 0xbd6ee427, 0x3d9cecbe]);
        let g = deterministic_values(name, ParamKind::Conv, &[192, 12, 3, 3], 2.5);
        let bits: Vec<u32> = g[..4].iter().map(|x| x.to_bits()).collect();
        assert_eq!(bits, vec![0x3d4e3732, 0x3cb301cb, 0xbe154e98, 0x3e4427ed]);
        let b = deterministic_values(
            "flow_net.block0.conv0.0.0.bias",
            ParamKind::Bias,
            &[192],
            1.0,
        );
        let bits: Vec<u32> = b[..4].iter().map(|x| x.to_bits()).collect();
        assert_eq!(bits, vec![0x3b659ebd, 0x3b272b61, 0x3b5c1d00, 0xbc02dc86]);
        let d = deterministic_values(
            "ife_net.up0.0.weight",
            ParamKind::TransposedConv,
            &[1024, 256, 4, 4],
            1.0,
        );
        let bits: Vec<u32> = d[..4].iter().map(|x| x.to_bits()).collect();
        assert_eq!(bits, vec![0xbbb78f50, 0xbbe8938e, 0x3986bf00, 0x3bbc0f1e]);
        let p = deterministic_values(
            "moduleTwo.moduleUpflow.weight",
            ParamKind::TransposedConv,
            &[2, 2, 4, 4],
            1.0,
        );
        let bits: Vec<u32> = p[..4].iter().map(|x| x.to_bits()).collect();
        assert_eq!(bits, vec![0x3dc79792, 0xbdcd6f2b, 0x3e09e8bf, 0xbdfa5e45]);
    }
}
