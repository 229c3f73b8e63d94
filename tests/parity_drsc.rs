//! The DRSC network and the inference loop against the reference (fixtures README §6.2–§6.4).

use crate::common::{assert_close, assert_close_scaled, fixture, Get};
use drsc::geometry::PadMode;
use drsc::infer::{Correct, Model, NetworkCorrector, RsPair, Schedule};
use drsc::net::Preset;
use tch::{Device, Kind, Tensor};

fn check_forward(file: &str, gain: f64) {
    let f = fixture(file);
    let model = Model::deterministic(Preset::Official.config(), gain, Device::Cpu);
    let tr = tch::no_grad(|| model.net.forward_trace(f.t("in.x"), f.t("in.encoding")));
    assert_close(&tr.out.gs, f.t("out.gs"), 1e-5, "out.gs");
    for k in 0..4 {
        assert_close_scaled(
            &tr.out.flows[k],
            f.t(&format!("out.flows.{k}")),
            1e-5,
            "flows",
        );
        assert_close_scaled(
            &tr.flow_net.blocks[k],
            f.t(&format!("mid.flow_net.block{k}.out")),
            1e-5,
            "block out",
        );
        assert_close_scaled(
            &tr.context_t2b[k],
            f.t(&format!("mid.context_t2b.{k}")),
            1e-5,
            "ctx t2b",
        );
        assert_close_scaled(
            &tr.context_b2t[k],
            f.t(&format!("mid.context_b2t.{k}")),
            1e-5,
            "ctx b2t",
        );
    }
    assert_close_scaled(&tr.flow_net.velocity, f.t("out.velocity"), 1e-5, "velocity");
    // The flow net cut after two blocks (the coarse flow warm-up) gives the same F1, F2.
    let part = tch::no_grad(|| model.net.flows_upto(f.t("in.x"), f.t("in.encoding"), 2));
    assert_eq!(part.flows.len(), 2);
    for k in 0..2 {
        assert_close_scaled(
            &part.flows[k],
            f.t(&format!("out.flows.{k}")),
            1e-5,
            "cut flows",
        );
    }
    assert_close_scaled(
        &tr.fusion_flow_t2b,
        f.t("mid.ife_net.in.flow_t2b"),
        1e-5,
        "ife flow t2b",
    );
    assert_close_scaled(
        &tr.fusion_flow_b2t,
        f.t("mid.ife_net.in.flow_b2t"),
        1e-5,
        "ife flow b2t",
    );
}

#[test]
fn forward_matches_reference_gain1() {
    check_forward("drsc_forward.safetensors", 1.0);
}

#[test]
fn forward_matches_reference_gain2p5() {
    check_forward("drsc_forward_gain2p5.safetensors", 2.5);
}

/// Without the in-place aliasing of §3.3 the output would differ; make sure the fixture would
/// catch a port that drops it (the gain-2.5 flows are large enough).
#[test]
fn aliasing_is_observable_in_the_fixture() {
    let f = fixture("drsc_forward_gain2p5.safetensors");
    let model = Model::deterministic(Preset::Official.config(), 2.5, Device::Cpu);
    let tr = tch::no_grad(|| model.net.forward_trace(f.t("in.x"), f.t("in.encoding")));
    // Recompute F2 the non-aliased way from the block outputs: C1(Drep ⊙ (V0 + V1)).
    let v0 = &tr.flow_net.blocks[0];
    let v1 = &tr.flow_net.blocks[1];
    let enc_ds = f
        .t("in.encoding")
        .upsample_bilinear2d([32, 32], false, None, None);
    let drep = enc_ds
        .unsqueeze(2)
        .expand([1, 6, 2, 32, 32], false)
        .reshape([1, 12, 32, 32]);
    let naive = (v0 + v1) * &drep;
    let aliased = (v0 * &drep + v1) * &drep;
    let diff = f64::try_from((naive - aliased).abs().max()).unwrap();
    assert!(diff > 1e-4, "aliasing changes the pre-conv sum by {diff}");
}

/// `in.L` is BGR; the public API is RGB.
fn pair_from_bgr(l: &Tensor) -> RsPair {
    let rgb = Tensor::from_slice(&[2i64, 1, 0]);
    RsPair {
        t2b: l.get(0).get(0).index_select(0, &rgb),
        b2t: l.get(0).get(1).index_select(0, &rgb),
        sync_offset: 0.0,
    }
}

fn to_bgr_stack(frames: &Tensor) -> Tensor {
    frames
        .index_select(1, &Tensor::from_slice(&[2i64, 1, 0]))
        .unsqueeze(0)
}

fn check_uint8(frames: &Tensor, want: &Tensor) {
    // [N,3,H,W] RGB → [N,H,W,3] BGR uint8, round(clamp·255).
    let ours = (frames.index_select(1, &Tensor::from_slice(&[2i64, 1, 0])) * 255.0)
        .round()
        .permute([0, 2, 3, 1])
        .to_kind(Kind::Int64);
    let diff = (ours - want.to_kind(Kind::Int64)).abs();
    let max = i64::try_from(diff.max()).unwrap();
    let over = i64::try_from(diff.gt(0).sum(Kind::Int64)).unwrap();
    assert!(max <= 1, "uint8 frames differ by {max}");
    assert!(
        (over as f64) <= 0.001 * want.numel() as f64,
        "{over} uint8 values differ"
    );
}

#[test]
fn nine_frame_loop_matches_reference_64x64() {
    let f = fixture("drsc_test9_64x64.safetensors");
    let model = Model::deterministic(Preset::Official.config(), 1.0, Device::Cpu);
    let c = NetworkCorrector::new(model);
    let frames = c
        .correct(&pair_from_bgr(f.t("in.L")), &Schedule::uniform(9).unwrap())
        .unwrap();
    assert_eq!(frames.size(), vec![9, 3, 64, 64]);
    assert_close(&to_bgr_stack(&frames), f.t("out.E9"), 1e-5, "E9");
    check_uint8(&frames, f.t("out.E9_uint8_hwc"));
}

#[test]
fn nine_frame_loop_matches_reference_50x70_both_paddings() {
    let f = fixture("drsc_test9_50x70.safetensors");
    let pair = pair_from_bgr(f.t("in.L"));
    let sched = Schedule::uniform(9).unwrap();
    for (pad, key) in [
        (PadMode::Circular, "out.E9_circular"),
        (PadMode::Replicate, "out.E9_replicate"),
    ] {
        let model = Model::deterministic(Preset::Official.config(), 1.0, Device::Cpu);
        let c = NetworkCorrector::new(model)
            .with_padding(pad)
            .with_max_batch(3);
        let frames = c.correct(&pair, &sched).unwrap();
        assert_eq!(frames.size(), vec![9, 3, 50, 70]);
        assert_close(&to_bgr_stack(&frames), f.t(key), 1e-5, key);
    }
    // The padded inputs themselves.
    let model = Model::deterministic(Preset::Official.config(), 1.0, Device::Cpu);
    let c = NetworkCorrector::new(model);
    let (x, enc) = c.padded_inputs(&pair, &sched.calls).unwrap();
    assert_close(&x, f.t("in.L_pad_circular"), 0.0, "L_pad_circular");
    let all = f.t("in.all_time_rsc_pad_circular");
    // Call idx (1..7) encodes rows [0, idx, 8, 9, 9+idx, 17] of all_time_rsc.
    for idx in 1..=7i64 {
        let rows = Tensor::from_slice(&[0, idx, 8, 9, 9 + idx, 17]);
        let want = all.get(0).index_select(0, &rows).squeeze_dim(1);
        assert_close(&enc.get(idx - 1), &want, 0.0, "padded encoding");
    }
}

#[test]
fn explicit_interior_time_equals_the_middle_slot_of_its_call() {
    // Frame 3 of the 9-frame loop is the middle slot of the call with ref row r_3: asking for
    // time 3/8 directly must give the same frame as drsc_forward's out.gs[:, 3:6].
    let f = fixture("drsc_forward.safetensors");
    let model = Model::deterministic(Preset::Official.config(), 1.0, Device::Cpu);
    let c = NetworkCorrector::new(model);
    let pair = pair_from_bgr(f.t("in.x"));
    let frames = c
        .correct(&pair, &Schedule::from_times(&[0.375]).unwrap())
        .unwrap();
    let want = f.t("out.gs").narrow(1, 3, 3);
    assert_close(&to_bgr_stack(&frames).squeeze_dim(0), &want, 1e-5, "t=3/8");
}
