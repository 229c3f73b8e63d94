//! The run-time switch of the hand-vectorised loops (the geometric renderer, the motion
//! hypotheses, the DIS flow): each has an AVX2 version that does the same operations in the
//! same order as its scalar loop (bit-identical results, tested), chosen where the CPU has AVX2
//! so that the binary stays portable. `DRSC_SIMD=off` keeps the scalar loops.

/// Whether the AVX2 loops run: an x86-64 CPU with AVX2, and `DRSC_SIMD` is not `off`
/// (case-insensitive; read once).
pub fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static ON: OnceLock<bool> = OnceLock::new();
        *ON.get_or_init(|| {
            let off = std::env::var("DRSC_SIMD").is_ok_and(|v| v.eq_ignore_ascii_case("off"));
            !off && std::arch::is_x86_feature_detected!("avx2")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
