//! The bf16 CPU path stays close to f32 (regression: bf16 sampling grids gave NaN frames).

use drsc::infer::{Correct, Model, NetworkCorrector, Precision, RsPair, Schedule};
use drsc::net::Preset;
use tch::{Device, Kind, Tensor};

#[test]
fn bf16_frames_are_finite_and_close_to_f32() {
    tch::manual_seed(3);
    let img = Tensor::rand([3, 256, 256], (Kind::Float, Device::Cpu));
    let pair = RsPair {
        t2b: img.shallow_clone(),
        b2t: img.roll([5], [2]),
        sync_offset: 0.0,
    };
    let s = Schedule::uniform(3).unwrap();
    let model = || Model::deterministic(Preset::Lite.config(), 1.0, Device::Cpu);
    let a = NetworkCorrector::new(model()).correct(&pair, &s).unwrap();
    let b = NetworkCorrector::new(model())
        .with_precision(Precision::Bf16)
        .correct(&pair, &s)
        .unwrap();
    assert_eq!(b.kind(), Kind::Float);
    assert_eq!(i64::try_from(b.isnan().sum(Kind::Int64)).unwrap(), 0);
    let mse = f64::try_from((&a - &b).square().mean(Kind::Double)).unwrap();
    let psnr = 10.0 * (1.0 / mse).log10();
    assert!(psnr > 35.0, "bf16 vs f32: {psnr:.1} dB");
}
