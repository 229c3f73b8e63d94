//! PWC-Net, its correlation and its internal warp against the reference (fixtures README §6.5).

use crate::common::{assert_close, assert_close_scaled, fixture, Get};
use drsc::flow::correlation::correlation;
use drsc::flow::pwc::Pwc;
use drsc::flow::FlowEstimator;
use drsc::net::parameter_count;
use drsc::warp::warp_zeros_masked;
use tch::{Device, Tensor};

#[test]
fn correlation_matches_reference_and_cuda_emulation() {
    let f = fixture("pwcnet_forward.safetensors");
    let c = correlation(f.t("corr.first"), f.t("corr.second"));
    assert_close(&c, f.t("corr.out"), 1e-6, "corr");
    assert_close(
        &c,
        f.t("corr.out_cuda_kernel_emulated"),
        1e-6,
        "corr vs kernel",
    );
}

#[test]
fn internal_warp_matches_reference() {
    let f = fixture("pwcnet_forward.safetensors");
    let out = warp_zeros_masked(f.t("backward_warp.input"), f.t("backward_warp.flow"));
    assert_close(&out, f.t("backward_warp.out"), 1e-5, "pwc backward");
}

#[test]
fn parameter_inventory() {
    let (vs, _) = Pwc::deterministic(Device::Cpu);
    assert_eq!(vs.variables().len(), 126);
    assert_eq!(parameter_count(&vs), 9_374_274);
    // Fixtures README §3 checksums.
    let (mut s, mut a) = (0f64, 0f64);
    for (_, t) in vs.variables() {
        s += f64::try_from(t.to_kind(tch::Kind::Double).sum(tch::Kind::Double)).unwrap();
        a += f64::try_from(t.to_kind(tch::Kind::Double).abs().sum(tch::Kind::Double)).unwrap();
    }
    assert!((s - 34.025463694925236).abs() < 1e-6, "sum {s}");
    assert!((a - 95777.22071681551).abs() < 1e-4, "abs sum {a}");
}

#[test]
fn forward_matches_reference_both_sizes() {
    let f = fixture("pwcnet_forward.safetensors");
    let (_vs, pwc) = Pwc::deterministic(Device::Cpu);
    for key in ["h64_w64", "h50_w70"] {
        let g = |n: &str| f.t(&format!("{key}.{n}"));
        let tr = tch::no_grad(|| pwc.trace(g("in.first"), g("in.second")));
        assert_close(&tr.pre_first, g("pre.first"), 1e-6, "pre.first");
        assert_close(&tr.pre_second, g("pre.second"), 1e-6, "pre.second");
        for (lvl, name) in ["Six", "Fiv", "Fou", "Thr", "Two"].iter().enumerate() {
            assert_close_scaled(
                &tr.decoder_flows[lvl],
                g(&format!("mid.decoder_{name}.tensorFlow")),
                1e-5,
                name,
            );
        }
        assert_close_scaled(&tr.refiner, g("mid.refiner_out"), 1e-5, "refiner");
        assert_close_scaled(&tr.net_out, g("mid.net_out"), 1e-5, "net_out");
        assert_close_scaled(&tr.flow, g("out.flow"), 1e-5, "flow");
        // The batched path (features shared between pairs) gives the same flows.
        let both = tch::no_grad(|| {
            pwc.pairwise(&[g("in.first"), g("in.second")], &[(0, 1), (1, 0), (0, 1)])
        });
        assert_close_scaled(&both[0], g("out.flow"), 1e-5, "pairwise");
        assert_close_scaled(&both[2], g("out.flow"), 1e-5, "pairwise repeat");
        let rev = tch::no_grad(|| pwc.flow(g("in.second"), g("in.first")));
        assert_close_scaled(&both[1], &rev, 1e-5, "pairwise reverse");
    }
}

#[test]
fn gradient_flows_into_both_images() {
    let (_vs, pwc) = Pwc::deterministic(Device::Cpu);
    let a = Tensor::rand([1, 3, 64, 64], (tch::Kind::Float, Device::Cpu)).set_requires_grad(true);
    let b = Tensor::rand([1, 3, 64, 64], (tch::Kind::Float, Device::Cpu)).set_requires_grad(true);
    pwc.flow(&a, &b).square().sum(tch::Kind::Float).backward();
    assert!(crate::common::max_abs(&a.grad()) > 0.0);
    assert!(crate::common::max_abs(&b.grad()) > 0.0);
}
