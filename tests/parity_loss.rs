//! The loss functions against the reference (fixtures README §6.7).

use crate::common::{assert_close_scaled, fixture, Get};
use drsc::net::parameter_count;
use drsc::train::losses::{charbonnier, perceptual, variation, Vgg19Features};
use tch::{Device, Tensor};

fn scalar(t: &Tensor) -> f64 {
    f64::try_from(t.to_kind(tch::Kind::Double)).unwrap()
}

fn assert_rel(got: f64, want: f64, what: &str) {
    assert!(
        (got - want).abs() <= 1e-5 * want.abs(),
        "{what}: {got:e} vs {want:e}"
    );
}

#[test]
fn charbonnier_matches_reference() {
    let f = fixture("loss.safetensors");
    let c = charbonnier(f.t("charbonnier.x"), f.t("charbonnier.y"));
    assert_rel(scalar(&c), scalar(f.t("charbonnier.value")), "charbonnier");
}

#[test]
fn variation_matches_reference() {
    let f = fixture("loss.safetensors");
    let mut sum = 0.0;
    for k in 0..4 {
        let v = scalar(&variation(f.t(&format!("variation.flows.{k}"))));
        assert_rel(v, scalar(f.t(&format!("variation.value.{k}"))), "variation");
        sum += v;
    }
    assert_rel(sum, scalar(f.t("variation.sum")), "variation sum");
    let v = scalar(&variation(f.t("variation.random_flow")));
    assert_rel(v, scalar(f.t("variation.random_value")), "variation random");
}

#[test]
fn perceptual_matches_reference_with_deterministic_vgg() {
    let f = fixture("loss.safetensors");
    let (vs, vgg) = Vgg19Features::deterministic(Device::Cpu);
    assert_eq!(parameter_count(&vs), 1_735_488);
    let x = f.t("charbonnier.x");
    let y = f.t("charbonnier.y");
    let feat = tch::no_grad(|| vgg.forward(&x.narrow(0, 0, 1).narrow(1, 0, 3)));
    assert_close_scaled(&feat, f.t("perceptual.features_x0"), 1e-5, "vgg features");
    let p = tch::no_grad(|| perceptual(&vgg, x, y));
    assert_rel(scalar(&p), scalar(f.t("perceptual.value")), "perceptual");
}
