//! The geometry-guided corrector: an untrained model is the geometric corrector exactly; the
//! tensor (training) and plain-Rust (serving) renderings agree; weights files say what they are.

use crate::common::scene::Scene;
use drsc::geometric::GeometricCorrector;
use drsc::guided::{GuidedConfig, GuidedModel};
use drsc::infer::{Correct, Geometric, GuidedCorrector, RsPair, Schedule};
use tch::{nn, Device, Kind, Tensor};

fn scene_pair(h: i64, w: i64) -> RsPair {
    let s = Scene {
        h,
        w,
        v: (7.0, -3.0),
        a: [[0.05, -0.03], [0.02, 0.04]],
        seed: 3,
    };
    RsPair {
        t2b: s.t2b(),
        b2t: s.b2t(),
        sync_offset: 0.0,
    }
}

/// Fills every parameter (the zero-initialised last layers included) with small seeded noise,
/// so the corrections are far from zero.
fn perturb(vs: &nn::VarStore, scale: f64) {
    tch::manual_seed(11);
    tch::no_grad(|| {
        for (_, mut v) in vs.variables() {
            let n = Tensor::randn(v.size(), (Kind::Float, Device::Cpu)) * scale;
            let _ = v.f_add_(&n).unwrap();
        }
    });
}

#[test]
fn an_untrained_guided_model_renders_the_geometric_frames_exactly() {
    let pair = scene_pair(72, 88);
    let sched = Schedule::from_times(&[0.0, 0.3, 0.5, 0.875, 1.0]).unwrap();
    // The guided model's base: the geometric corrector without motion hypotheses (its motion
    // network takes their place).
    let mut base = Geometric::default();
    base.corrector.params = GuidedModel::new(GuidedConfig::default(), Device::Cpu).geo;
    assert!(base.corrector.params.hypotheses.is_none());
    let geo = base.correct(&pair, &sched).unwrap();
    for model in [
        GuidedModel::new(GuidedConfig::default(), Device::Cpu),
        GuidedModel::seeded(GuidedConfig::default(), 7, Device::Cpu),
    ] {
        let guided = GuidedCorrector::new(model, "untrained");
        let out = guided.correct(&pair, &sched).unwrap();
        assert_eq!(out.size(), geo.size());
        let diff = (&out - &geo).abs().max().double_value(&[]);
        assert_eq!(diff, 0.0, "untrained guided vs geometric: max |Δ| = {diff}");
        assert_eq!(guided.info().method, "guided");
        assert!(guided.info().parameters > 10_000);
    }
    // Seeded weights do not depend on libtorch's global generator.
    let a = GuidedModel::seeded(GuidedConfig::default(), 7, Device::Cpu);
    tch::manual_seed(123);
    let b = GuidedModel::seeded(GuidedConfig::default(), 7, Device::Cpu);
    let vb = b.vs.variables();
    for (n, x) in a.vs.variables() {
        assert!(x.equal(&vb[&n]), "{n} differs between two seeded models");
    }
}

#[test]
fn a_perturbed_model_changes_the_frames_and_both_renderings_agree() {
    let pair = scene_pair(64, 80);
    let times = [0.1, 0.5, 0.9];
    let sched = Schedule::from_times(&times).unwrap();
    let model = GuidedModel::new(GuidedConfig::default(), Device::Cpu);
    perturb(&model.vs, 0.05);
    // The tensor path (training).
    let a = pair.t2b.unsqueeze(0);
    let b = pair.b2t.unsqueeze(0);
    let v = GeometricCorrector { params: model.geo }.velocities(&a, &b);
    let t = Tensor::from_slice(&times.map(|t| t as f32));
    let tensor_frames = tch::no_grad(|| {
        let s = model.pair(&a, &b, &v.t2b, &v.b2t);
        // The perturbation must move the velocities (else this test checks nothing).
        let dv = (&s.v_t2b - &v.t2b)
            .abs()
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(dv > 0.05, "velocity residual {dv}");
        model.frames_tensor(&s, &t)
    });
    // The served path (plain-Rust sampler).
    let guided = GuidedCorrector::new(model, "perturbed");
    let served = guided.correct(&pair, &sched).unwrap();
    let geo = Geometric::default().correct(&pair, &sched).unwrap();
    let moved = (&served - &geo).abs().mean(Kind::Float).double_value(&[]);
    assert!(moved > 1e-3, "the corrections changed nothing ({moved})");
    let d = (&served - &tensor_frames).abs();
    let (max, mean) = (
        d.max().double_value(&[]),
        d.mean(Kind::Float).double_value(&[]),
    );
    eprintln!("served vs tensor rendering: max {max:.2e}, mean {mean:.2e}; moved {moved:.4}");
    assert!(mean < 1e-5 && max < 1e-4, "max {max}, mean {mean}");
}

#[test]
fn gradients_reach_every_layer_once_the_last_layers_move() {
    let pair = scene_pair(64, 64);
    let model = GuidedModel::new(GuidedConfig::default(), Device::Cpu);
    perturb(&model.vs, 0.02);
    let a = pair.t2b.unsqueeze(0);
    let b = pair.b2t.unsqueeze(0);
    let v = GeometricCorrector { params: model.geo }.velocities(&a, &b);
    let s = model.pair(&a, &b, &v.t2b, &v.b2t);
    let f = model.frames_tensor(&s, &Tensor::from_slice(&[0.25f32, 0.75]));
    let (x, y) = model.cross_view(&s);
    (f.mean(Kind::Float) + x.mean(Kind::Float) + y.mean(Kind::Float)).backward();
    for (name, t) in model.vs.variables() {
        let g = t.grad();
        assert!(g.defined(), "{name}: no gradient");
        let n = g.abs().sum(Kind::Float).double_value(&[]);
        assert!(n > 0.0 && n.is_finite(), "{name}: gradient {n}");
    }
}

#[test]
fn model_files_say_what_they_hold() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("g.safetensors");
    let m = GuidedModel::new(GuidedConfig::default(), Device::Cpu);
    drsc::weights::save_var_store(&m.vs, &path, &m.metadata(), true).unwrap();
    let w = drsc::weights::WeightsFile::read(&path).unwrap();
    let back = GuidedModel::from_weights(&w, Device::Cpu).unwrap();
    assert_eq!(back.cfg, m.cfg);
    // As SelfDRSC weights: a clear error, not a shape panic.
    let e = drsc::infer::Model::load(&path, Some(drsc::net::Preset::Official), Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("guided") && e.contains("--method guided"), "{e}");
    let spec = drsc::infer::CorrectorSpec {
        weights: drsc::infer::WeightsSource::File(path.clone()),
        ..Default::default()
    };
    assert_eq!(spec.resolved_method(), drsc::infer::Method::Guided);
    assert_eq!(spec.build(0).unwrap().info().method, "guided");
}

/// What the server sends (`run_rgb8`, in the engine's chunks) is the 8-bit rounding of what
/// `correct` returns, for the geometric corrector and for a guided model whose corrections are
/// far from zero.
#[test]
fn eight_bit_frames_are_the_rounded_float_frames() {
    let pair = scene_pair(64, 80);
    let sched = Schedule::from_times(&[0.0, 0.2, 0.5, 0.7, 1.0]).unwrap();
    let model = GuidedModel::new(GuidedConfig::default(), Device::Cpu);
    perturb(&model.vs, 0.05);
    let guided = GuidedCorrector::new(model, "perturbed");
    let geo = Geometric::default();
    for c in [&geo as &dyn Correct, &guided] {
        assert!(c.renders_rgb8(), "{}", c.info().method);
        let prep = c.prepare(&pair, &sched).unwrap();
        let mut frames = Vec::new();
        for r in [0..2, 2..5] {
            let mut parts = c.run_rgb8(&[(&prep, r)]).unwrap();
            assert_eq!(parts.len(), 1);
            frames.append(&mut parts[0]);
        }
        let float = c.correct(&pair, &sched).unwrap();
        let want = drsc::engine::batching::to_rgb8(&float, 64, 80).unwrap();
        assert_eq!(frames.len(), 5);
        assert!(frames == want, "{}: 8-bit frames differ", c.info().method);
        // And the frames are not trivially equal (a blank or copied frame would be caught).
        assert_ne!(frames[0], frames[4]);
    }
}
