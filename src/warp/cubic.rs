//! Bicubic interpolation weights, shared by the rig warp (`crate::rig`) and the geometric
//! corrector's realignment (`crate::geometric::align`).

/// The four bicubic convolution weights (Keys, a = −0.75, as libtorch's `grid_sampler`) of
/// the taps at −1, 0, 1, 2 around a sample at fraction `t` ∈ [0, 1).
pub fn cubic_weights(t: f64) -> [f64; 4] {
    const A: f64 = -0.75;
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_are_symmetric() {
        for k in 0..10 {
            let t = k as f64 / 10.0;
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            // Symmetric: the sample at 1 − t weighs the taps in reverse.
            let mut m = cubic_weights(1.0 - t);
            m.reverse();
            assert!(w.iter().zip(&m).all(|(a, b)| (a - b).abs() < 1e-12), "{t}");
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }
}
