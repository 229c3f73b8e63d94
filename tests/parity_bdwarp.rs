//! BDWarping against the reference (fixtures README §6.6): splatting, CFR, the BDWarping warp,
//! the four reconstructions and their Charbonnier terms, with PWC bypassed.

use crate::common::{assert_close, assert_close_scaled, fixture, Get};
use drsc::train::bdwarp::{reconstruct, GsFlows, TimeCodes};
use drsc::train::losses::charbonnier;
use drsc::warp::{cfr, multi_warp_clamped, splat, warp_border_masked, warp_clamped};
use tch::Tensor;

#[test]
fn warp_unit_tests() {
    let f = fixture("bdwarp.safetensors");
    let img = f.t("unit.warp_input");
    let flow = f.t("unit.warp_flow");
    assert_close(
        &warp_border_masked(img, flow),
        f.t("unit.model_warp_out"),
        1e-5,
        "model warp",
    );
    assert_close(
        &warp_clamped(img, flow),
        f.t("unit.warplayer_warp_out"),
        1e-5,
        "warplayer",
    );
    let mw = multi_warp_clamped(img, f.t("unit.multi_warp_flows"));
    assert_close(&mw, f.t("unit.multi_warp_out"), 1e-5, "multi_warp");
    // The two warps really differ on this input (a swapped call site would fail).
    let d = crate::common::max_diff(
        &warp_border_masked(img, flow),
        &warp_clamped(img, flow),
        "x",
    );
    assert!(d > 1e-2, "warps differ by {d}");
}

#[test]
fn splat_unit_test() {
    let f = fixture("bdwarp.safetensors");
    let (o, n) = splat(f.t("unit.fwarp_img"), f.t("unit.fwarp_flow"));
    assert_close(&o, f.t("unit.fwarp_out"), 1e-5, "fwarp out");
    assert_close(&n, f.t("unit.fwarp_norm"), 1e-5, "fwarp norm");
}

#[test]
fn cfr_and_reconstructions_match_reference() {
    let f = fixture("bdwarp.safetensors");
    let e = f.t("in.E");
    let (e0, e1, e2) = (e.select(1, 0), e.select(1, 1), e.select(1, 2));
    let codes = TimeCodes::from_prior(f.t("in.dis_encodings"));
    let flows = GsFlows {
        f02: f.t("in.flow02").shallow_clone(),
        f20: f.t("in.flow20").shallow_clone(),
        f01: f.t("in.flow01").shallow_clone(),
        f10: f.t("in.flow10").shallow_clone(),
        f12: f.t("in.flow12").shallow_clone(),
        f21: f.t("in.flow21").shallow_clone(),
    };
    // Inside the whole-t2b CFR.
    let t = &codes.whole_t2b;
    let (s02, n0) = splat(&flows.f02, &(t * &flows.f02));
    let (s20, n1) = splat(&flows.f20, &((1.0 - t) * &flows.f20));
    assert_close_scaled(&s02, f.t("mid.whole_t2b.fwarp_flow02"), 1e-5, "fwarp02");
    assert_close_scaled(&s20, f.t("mid.whole_t2b.fwarp_flow20"), 1e-5, "fwarp20");
    assert_close_scaled(&n0, f.t("mid.whole_t2b.fwarp_norm0"), 1e-5, "norm0");
    assert_close_scaled(&n1, f.t("mid.whole_t2b.fwarp_norm1"), 1e-5, "norm1");
    let cases: [(&str, &Tensor, &Tensor, &Tensor); 6] = [
        ("whole_t2b", &flows.f02, &flows.f20, &codes.whole_t2b),
        ("whole_b2t", &flows.f02, &flows.f20, &codes.whole_b2t),
        ("mid_t2b_up", &flows.f01, &flows.f10, &codes.up_t2b),
        ("mid_t2b_down", &flows.f12, &flows.f21, &codes.down_t2b),
        ("mid_b2t_up", &flows.f01, &flows.f10, &codes.up_b2t),
        ("mid_b2t_down", &flows.f12, &flows.f21, &codes.down_b2t),
    ];
    for (name, fab, fba, t) in cases {
        let (a, b) = cfr(fab, fba, t);
        assert_close_scaled(&a, f.t(&format!("mid.{name}.ft_a")), 1e-5, name);
        assert_close_scaled(&b, f.t(&format!("mid.{name}.ft_b")), 1e-5, name);
    }
    let (a, b) = cfr(&flows.f02, &flows.f20, &codes.whole_t2b);
    assert_close(
        &warp_border_masked(&e0, &a),
        f.t("mid.whole_t2b.warp_E0"),
        1e-5,
        "warp_E0",
    );
    assert_close(
        &warp_border_masked(&e2, &b),
        f.t("mid.whole_t2b.warp_E2"),
        1e-5,
        "warp_E2",
    );

    let r = reconstruct([&e0, &e1, &e2], &flows, &codes);
    let l = f.t("in.L");
    for (name, got, target) in [
        ("t2b", &r.t2b, l.select(1, 0)),
        ("t2b_mid", &r.t2b_mid, l.select(1, 0)),
        ("b2t", &r.b2t, l.select(1, 1)),
        ("b2t_mid", &r.b2t_mid, l.select(1, 1)),
    ] {
        assert_close(got, f.t(&format!("out.L_{name}")), 1e-5, name);
        let c = f64::try_from(charbonnier(got, &target)).unwrap();
        let want = f64::try_from(f.t(&format!("loss.charbonnier.{name}"))).unwrap();
        assert!(
            (c - want).abs() <= 1e-5 * want.abs(),
            "charbonnier {name}: {c} vs {want}"
        );
    }
}
