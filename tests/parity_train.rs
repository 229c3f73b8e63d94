//! Full training steps against the reference (fixtures README §6.8–§6.9): DRSC forward, six PWC
//! calls, reconstructions, every loss term, and the gradients (through the frozen PWC-Net into the
//! predicted frames) with the pre-clipping norm.

use crate::common::{assert_close, assert_close_scaled, fixture, max_abs, Get};
use drsc::flow::pwc::Pwc;
use drsc::init;
use drsc::net::{param_kind, Drsc, Preset};
use drsc::train::losses::{StructureLoss, Vgg19Features};
use drsc::train::optim::grad_norm;
use drsc::train::{distill, Batch, LossWeights, Objective, StepTrace};
use std::collections::{BTreeMap, HashMap};
use tch::{nn, Device, Tensor};

fn objective() -> Objective {
    // The modules hold (reference-counted) handles to their tensors; the stores may go.
    let (_, pwc) = Pwc::deterministic(Device::Cpu);
    let (vvs, vgg) = Vgg19Features::deterministic(Device::Cpu);
    Objective {
        flow: Box::new(pwc),
        structure: StructureLoss::Perceptual { _vs: vvs, vgg },
        weights: LossWeights::default(),
    }
}

fn network() -> (nn::VarStore, Drsc) {
    let vs = nn::VarStore::new(Device::Cpu);
    let net = Drsc::new(&vs.root(), Preset::Official.config());
    init::fill_deterministic(&vs, 1.0, param_kind);
    (vs, net)
}

fn batch(f: &HashMap<String, Tensor>) -> Batch {
    let s = f.t("in.L").size();
    Batch {
        x: f.t("in.L").shallow_clone(),
        enc: f.t("in.time_rsc").reshape([1, 6, s[3], s[4]]),
        prior: f.t("in.dis_encodings").shallow_clone(),
    }
}

fn scalar(t: &Tensor) -> f64 {
    f64::try_from(t.detach().to_kind(tch::Kind::Double)).unwrap()
}

fn check_outputs(tr: &StepTrace, f: &HashMap<String, Tensor>) {
    let e = &tr.out.gs;
    let s = e.size();
    assert_close(&e.view([1, 3, 3, s[2], s[3]]), f.t("out.E"), 1e-5, "out.E");
    for k in 0..4 {
        assert_close_scaled(
            &tr.out.flows[k],
            f.t(&format!("out.flows.{k}")),
            1e-5,
            "drsc flows",
        );
    }
    let fl = &tr.flows;
    for (name, t) in [
        ("01", &fl.f01),
        ("02", &fl.f02),
        ("10", &fl.f10),
        ("12", &fl.f12),
        ("20", &fl.f20),
        ("21", &fl.f21),
    ] {
        assert_close_scaled(t, f.t(&format!("out.flow{name}")), 1e-5, name);
    }
    for (name, t) in [
        ("t2b", &tr.recon.t2b),
        ("t2b_mid", &tr.recon.t2b_mid),
        ("b2t", &tr.recon.b2t),
        ("b2t_mid", &tr.recon.b2t_mid),
    ] {
        assert_close(t, f.t(&format!("out.L_{name}")), 1e-5, name);
    }
    let l = &tr.losses;
    for (name, t) in [
        ("Charbonnier", &l.charbonnier),
        ("Perceptual", &l.perceptual),
        ("Variation", &l.variation),
        ("G_loss", &l.total),
    ] {
        let (got, want) = (scalar(t), scalar(f.t(&format!("loss.{name}"))));
        assert!(
            (got - want).abs() <= 1e-5 * want.abs(),
            "loss {name}: {got:e} vs {want:e}"
        );
    }
}

fn check_grads(vs: &nn::VarStore, f: &HashMap<String, Tensor>, rel: f64) {
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    for name in [
        "flow_net.conv3.0.bias",
        "flow_net.conv3.0.weight",
        "ife_net.conv1.0.bias",
        "ife_net.conv1.1.weight",
    ] {
        let want = f.t(&format!("grad.{name}"));
        let tol = rel * max_abs(want);
        assert_close(&vars[name].grad(), want, tol, name);
    }
    let norm = grad_norm(&vars);
    let want = scalar(f.t("grad.total_norm_preclip"));
    assert!(
        (norm - want).abs() <= rel * want,
        "grad norm {norm:e} vs {want:e}"
    );
}

#[test]
fn stage1_step_matches_reference() {
    let f = fixture("train_step_stage1.safetensors");
    let (vs, net) = network();
    let obj = objective();
    let tr = obj.step(&net, &batch(&f), None);
    check_outputs(&tr, &f);
    tr.losses.total.backward();
    check_grads(&vs, &f, 1e-3);
}

/// The gradients reach the network through the frozen flow estimator as well (as in the
/// original). With the fixtures' deterministic PWC-Net the flow hardly depends on the images
/// (bias-dominated, |flow| ≤ 0.45 px), so that path changes the fixture's gradients by only
/// ~1e-9: the fixture cannot tell a detached PWC apart, and this test checks the path exists.
#[test]
fn stage1_gradients_include_the_flow_path() {
    #[derive(Debug)]
    struct Detached(Pwc);
    impl drsc::flow::FlowEstimator for Detached {
        fn name(&self) -> &str {
            "detached"
        }
        fn flow(&self, a: &Tensor, b: &Tensor) -> Tensor {
            self.0.flow(&a.detach(), &b.detach())
        }
    }
    let f = fixture("train_step_stage1.safetensors");
    let (vs, net) = network();
    let (_, pwc) = Pwc::deterministic(Device::Cpu);
    let (vvs, vgg) = Vgg19Features::deterministic(Device::Cpu);
    let obj = Objective {
        flow: Box::new(Detached(pwc)),
        structure: StructureLoss::Perceptual { _vs: vvs, vgg },
        weights: LossWeights::default(),
    };
    obj.step(&net, &batch(&f), None).losses.total.backward();
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let want = f.t("grad.flow_net.conv3.0.weight");
    let d = crate::common::max_diff(&vars["flow_net.conv3.0.weight"].grad(), want, "g");
    assert!(
        d > 0.0,
        "detaching the flows did not change the gradient at all"
    );
}

#[test]
fn stage2_step_matches_reference() {
    let f = fixture("train_step_stage2.safetensors");
    let (vs, student) = network();
    let (tvs, teacher) = network();
    let mut tvs = tvs;
    tvs.freeze();
    let obj = objective();
    let full = batch(&f);
    let target = distill::teacher_targets(&teacher, &full, 32);
    assert_close(&target, f.t("out.E_ori"), 1e-5, "E_ori");
    let tr = distill::step(&obj, &student, &teacher, &full, 32);
    check_outputs(&tr, &f);
    tr.losses.total.backward();
    // Stage-2 gradients are noise-dominated at G = E (fixtures README §8.10): 2e-2 rule.
    check_grads(&vs, &f, 2e-2);
}

/// The training patch's maps equal what the official loader delivered for index 3 (crop at the
/// origin), and a crop elsewhere is a crop of the full-frame maps (never rebuilt per patch).
#[test]
fn training_patch_maps_match_the_loader() {
    use drsc::data::patches::{patch_at, prior_crop};
    for (file, h) in [
        ("train_step_stage1.safetensors", 64usize),
        ("train_step_stage2.safetensors", 128),
    ] {
        let f = fixture(file);
        let p = patch_at(&f.t("in.L").get(0), h, 3, 0, 0);
        let hh = h as i64;
        assert_close(
            &p.enc,
            &f.t("in.time_rsc").view([6, hh, hh]),
            0.0,
            "time_rsc",
        );
        assert_close(&p.prior, &f.t("in.dis_encodings").get(0), 0.0, "prior");
    }
    let e = fixture("encodings.safetensors");
    let te = e.t("h50_w70.time_encoding");
    let rows = Tensor::from_slice(&[3i64, 8, 12, 17]);
    let want = te.index_select(0, &rows).narrow(3, 10, 20);
    let got = prior_crop(50, 3, 10, 20, 70, Device::Cpu);
    assert_close(&got, &want, 0.0, "cropped prior");
}
