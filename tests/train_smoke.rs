//! End-to-end training on tiny synthetic data: `configs/smoke.toml` trains and its loss falls;
//! logs and checkpoints are written; `--resume` continues bit for bit; `eval` scores the result.

use drsc::data::synth::{synth_from_images, SynthConfig};
use drsc::eval::report::{evaluate, Subject};
use drsc::infer::{Geometric, Model, NetworkCorrector};
use drsc::train::optim::{zero_grad, AdamW};
use drsc::train::trainer::Targets;
use drsc::train::{TrainConfig, Trainer};
use std::path::{Path, PathBuf};
use tch::Device;

/// A few smooth random "photos" and a synthetic RS-GOPRO dataset rendered from them.
fn dataset(dir: &Path) -> PathBuf {
    let photos = dir.join("photos");
    crate::common::write_photos(&photos, 4, (160, 160), 9, 0.15, 11);
    let out = dir.join("synth");
    let cfg = SynthConfig {
        sequences: 3,
        pairs_per_seq: 2,
        height: 96,
        width: 104,
        max_motion: 4.0,
        seed: 5,
        flows: false,
        objects: 1.0,
        hard: false,
        displacements: false,
        sync_offset: 0.0,
    };
    synth_from_images(&photos, &out, &cfg, |_, _| {}).unwrap();
    out
}

fn smoke_config(data: &Path) -> TrainConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    let mut cfg = TrainConfig::read(&path).unwrap();
    cfg.data.path = data.to_path_buf();
    cfg.threads = Some(1);
    cfg
}

fn totals(log: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            Some((v["step"].as_u64()?, v.get("total")?.as_f64()?))
        })
        .collect()
}

#[test]
fn smoke_config_trains_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());

    // 10 steps in one go: the loss falls, logs and checkpoints exist.
    let a = tmp.path().join("a");
    let mut cfg = smoke_config(&data);
    cfg.validate_every = 10;
    cfg.checkpoint_every = 5;
    // A fixed probe batch (from another trainer, so the run's sampler is untouched): the loss
    // on it falls.
    let mut probe_cfg = cfg.clone();
    probe_cfg.seed = 99;
    let probe = Trainer::new(probe_cfg, &tmp.path().join("probe"), false)
        .unwrap()
        .sample_batch()
        .unwrap();
    let probe_loss = |t: &Trainer| f64::try_from(tch::no_grad(|| t.losses(&probe).total)).unwrap();
    let mut t = Trainer::new(cfg.clone(), &a, false).unwrap();
    let before = probe_loss(&t);
    t.run(Some(10), |_| {}).unwrap();
    let after = probe_loss(&t);
    eprintln!("probe loss {before} -> {after}");
    assert!(
        after < 0.93 * before,
        "loss did not fall: {before} -> {after}"
    );
    let log = totals(&a.join("log.jsonl"));
    assert_eq!(log.len(), 10);
    let text = std::fs::read_to_string(a.join("log.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    for key in [
        "step",
        "stage",
        "charbonnier",
        "perceptual",
        "variation",
        "total",
        "lr",
        "secs",
    ] {
        assert!(line.get(key).is_some(), "log.jsonl lacks {key}");
    }
    assert!(text.contains("valid_psnr"), "no validation line");
    for f in [
        "last.safetensors",
        "best.safetensors",
        "state.json",
        "last.optim.safetensors",
    ] {
        assert!(a.join(f).exists(), "{f} missing");
    }
    // Self-describing checkpoint: loads without a preset.
    let m = Model::load(&a.join("last.safetensors"), None, Device::Cpu).unwrap();
    assert_eq!(m.info.preset, "lite");

    // 6 steps, then resume for 4 more: the same losses and weights as the 10-step run.
    let b = tmp.path().join("b");
    let mut t = Trainer::new(cfg.clone(), &b, false).unwrap();
    t.run(Some(6), |_| {}).unwrap();
    drop(t);
    let mut t = Trainer::new(cfg, &b, true).unwrap();
    assert_eq!(t.step, 6);
    t.run(Some(4), |_| {}).unwrap();
    let lb = totals(&b.join("log.jsonl"));
    assert_eq!(lb.len(), 10);
    for (x, y) in log.iter().zip(lb.iter()) {
        assert_eq!(x.0, y.0);
        assert!(
            (x.1 - y.1).abs() <= 1e-6 * x.1.abs(),
            "step {}: {} vs {}",
            x.0,
            x.1,
            y.1
        );
    }
    let wa = drsc::weights::WeightsFile::read(&a.join("last.safetensors")).unwrap();
    let wb = drsc::weights::WeightsFile::read(&b.join("last.safetensors")).unwrap();
    for ((na, ta), (nb, tb)) in wa.tensors.iter().zip(wb.tensors.iter()) {
        assert_eq!(na, nb);
        let d = f64::try_from((ta - tb).abs().max()).unwrap();
        assert!(d <= 1e-6, "{na} differs by {d} after resume");
    }

    // Stage 2 from that checkpoint: distillation terms appear in the log, a momentum teacher
    // (c < 1) is saved for --resume.
    let c2 = tmp.path().join("c");
    let mut cfg2 = smoke_config(&data);
    cfg2.stage = drsc::train::Stage::Two;
    cfg2.distill.teacher = Some(a.join("last.safetensors"));
    cfg2.data.patch = 96;
    cfg2.distill.crop = 16;
    cfg2.distill.momentum = 0.5;
    cfg2.validate_every = 0;
    let mut t = Trainer::new(cfg2, &c2, false).unwrap();
    t.run(Some(2), |l| assert!(l.losses["distill"].is_finite()))
        .unwrap();
    assert!(c2.join("last.teacher.safetensors").exists());
    let text = std::fs::read_to_string(c2.join("log.jsonl")).unwrap();
    assert!(text.contains("\"distill\"") && text.contains("\"stage\":2"));

    // Stage 1 from those weights with geometric pseudo-targets: the pseudo term is logged and
    // pulls the network towards the geometric corrector's frames (its value falls).
    let p = tmp.path().join("p");
    let mut cfg3 = smoke_config(&data);
    cfg3.init = Some(a.join("last.safetensors"));
    cfg3.pseudo.weight = 1.0;
    cfg3.pseudo.max_side = 64;
    cfg3.validate_every = 0;
    cfg3.optim.lr = 1e-3;
    let mut t = Trainer::new(cfg3.clone(), &p, false).unwrap();
    let mut pseudo = vec![];
    t.run(Some(12), |l| pseudo.push(l.losses["distill"]))
        .unwrap();
    assert!(
        pseudo.iter().all(|v| v.is_finite() && *v > 0.0),
        "{pseudo:?}"
    );
    let (head, tail) = (
        pseudo[..3].iter().sum::<f64>(),
        pseudo[9..].iter().sum::<f64>(),
    );
    assert!(tail < head, "pseudo-target loss did not fall: {pseudo:?}");
    // The init weights were used: the first step's loss differs from a fresh start's.
    let q = tmp.path().join("q");
    cfg3.init = None;
    let mut t = Trainer::new(cfg3, &q, false).unwrap();
    let mut fresh = vec![];
    t.run(Some(1), |l| fresh.push(l.losses["distill"])).unwrap();
    assert!(
        (fresh[0] - pseudo[0]).abs() > 1e-6,
        "{fresh:?} vs {pseudo:?}"
    );

    // The trained model evaluates with the official protocol next to the baselines.
    let test = drsc::data::open(&data.join("test")).unwrap();
    let subjects = [
        Subject::new(
            "model",
            Box::new(NetworkCorrector::new(m).with_max_batch(7)),
        ),
        Subject::new("geometric", Box::new(Geometric::default())),
    ];
    let rep = evaluate(&subjects, &test, Device::Cpu, 4, None, None, |_, _| {}).unwrap();
    assert_eq!(rep.pairs, 2);
    assert_eq!(rep.methods, ["model", "geometric", "t2b", "b2t", "mean"]);
    // Every synthetic sequence here has moving objects: one group, the same pairs as the mean.
    assert_eq!(rep.per_group["geometric"]["objects"].pairs, 2);
    for k in ["model", "geometric", "t2b", "b2t", "mean"] {
        let s = &rep.mean[k];
        assert!(
            s.psnr.is_finite() && s.psnr > 5.0 && s.ssim > 0.0,
            "{k}: {s:?}"
        );
    }
    assert!(rep.markdown().contains("**mean**"));
}

/// `n` AdamW steps (lr 1e-3) of `t`'s loss on one fixed batch: each step's loss terms.
fn fixed_batch_steps(
    t: &Trainer,
    batch: &drsc::train::Batch,
    targets: &Targets,
    n: usize,
) -> Vec<std::collections::HashMap<&'static str, f64>> {
    let params: std::collections::BTreeMap<String, tch::Tensor> =
        t.model.vs.variables().into_iter().collect();
    let mut opt = AdamW::new(t.cfg.optim.adamw);
    (0..n)
        .map(|_| {
            zero_grad(&params);
            let l = t.losses_with(batch, targets);
            l.total.backward();
            opt.step(&params, 1e-3);
            l.values().into_iter().collect()
        })
        .collect()
}

/// The warm-up's flow targets and GT frames come from the same patch: warping the patch's RS
/// images by the targets (as the network's fusion does with its own flows) lands nearer the GT
/// slot frames than the mean of the pair does.
#[test]
fn warmup_flow_targets_warp_the_patch_onto_its_gt_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let mut cfg = smoke_config(&data);
    cfg.stage = drsc::train::Stage::Warmup;
    cfg.warmup.max_side = 128;
    cfg.data.batch = 6;
    let mut t = Trainer::new(cfg, &tmp.path().join("w"), false).unwrap();
    let (b, targets) = t.sample_batch_with_targets().unwrap();
    let Targets::Warmup(w) = targets else {
        panic!("warm-up targets expected")
    };
    let gt = w.frames.unwrap();
    let full = drsc::net::layers::resize(&w.flows, 2, 1) * 2.0;
    let warped = tch::Tensor::cat(
        &[
            drsc::warp::multi_warp_clamped(&b.x.select(1, 0), &full.narrow(1, 0, 6)),
            drsc::warp::multi_warp_clamped(&b.x.select(1, 1), &full.narrow(1, 6, 6)),
        ],
        1,
    );
    let mean = (b.x.select(1, 0) + b.x.select(1, 1)) * 0.5;
    let mean = tch::Tensor::cat(&[&mean, &mean, &mean], 1);
    // Both views warped, averaged per slot: [B, 9, P, P] like the GT.
    let s = warped.size();
    let blend = warped
        .view([s[0], 2, 9, s[2], s[3]])
        .mean_dim(1, false, tch::Kind::Float);
    let mse = |a: &tch::Tensor| f64::try_from((a - &gt).square().mean(tch::Kind::Float)).unwrap();
    let (m_warp, m_mean) = (mse(&blend), mse(&mean));
    eprintln!("MSE to GT: warped by the targets {m_warp:.3e}, mean of the pair {m_mean:.3e}");
    assert!(m_warp < 0.5 * m_mean, "warped {m_warp} vs mean {m_mean}");
}

#[test]
fn warmup_stage_pulls_the_flows_to_the_geometric_offsets_and_needs_gt() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset(tmp.path());
    let mut cfg = smoke_config(&data);
    cfg.stage = drsc::train::Stage::Warmup;
    cfg.warmup.max_side = 64;
    cfg.validate_every = 0;
    cfg.optim.lr = 1e-3;
    let out = tmp.path().join("w");
    let mut t = Trainer::new(cfg.clone(), &out, false).unwrap();
    t.run(Some(4), |l| {
        assert!(l.losses["flow"].is_finite() && l.losses["flow"] > 0.0);
        assert!(l.losses["charbonnier"].is_finite());
    })
    .unwrap();
    // On one fixed batch, optimiser steps on the warm-up loss pull the network's flows towards
    // the geometric targets and its frames towards the GT (the gradient path of both terms).
    let (batch, targets) = t.sample_batch_with_targets().unwrap();
    assert!(matches!(targets, Targets::Warmup(_)));
    let terms: Vec<(f64, f64)> = fixed_batch_steps(&t, &batch, &targets, 40)
        .iter()
        .map(|v| (v["flow"], v["charbonnier"]))
        .collect();
    let (f0, c0) = terms[0];
    let (f1, c1) = terms[terms.len() - 1];
    eprintln!("fixed batch: flow {f0} -> {f1}, frames {c0} -> {c1}");
    assert!(f1 < 0.85 * f0, "flow term did not fall: {terms:?}");
    assert!(c1 < c0, "GT frame term did not fall: {terms:?}");
    let text = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    assert!(text.contains("\"flow\"") && text.contains("\"stage\":0"));
    // The warm-up checkpoint starts stage 1 (the published objective, no flow term).
    let mut c1 = smoke_config(&data);
    c1.init = Some(out.join("last.safetensors"));
    c1.validate_every = 0;
    let mut t = Trainer::new(c1, &tmp.path().join("s1"), false).unwrap();
    t.run(Some(1), |l| assert!(!l.losses.contains_key("flow")))
        .unwrap();

    // Data without GT frames: a clear error naming the folder, before any step.
    let seq = std::fs::read_dir(data.join("train"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.join("GS").is_dir())
        .unwrap();
    std::fs::remove_dir_all(seq.join("GS")).unwrap();
    let e = Trainer::new(cfg.clone(), &tmp.path().join("nogt"), false).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("GT") && msg.contains("warmup"), "{msg}");

    // The flow-only warm-up reads no GT (the geometric targets come from the RS pair), so it
    // runs on the same folder; it runs the flow net alone and logs what zero flows would score.
    cfg.warmup.frames = 0.0;
    cfg.warmup.census = 0.0;
    cfg.warmup.flow = 1.0;
    cfg.warmup.levels = [0.0, 0.25, 0.5, 1.0];
    cfg.warmup.start = drsc::train::config::WarmupStart::Blend;
    let out = tmp.path().join("flows");
    let mut t = Trainer::new(cfg, &out, false).unwrap();
    let (batch, targets) = t.sample_batch_with_targets().unwrap();
    let Targets::Warmup(w) = &targets else {
        panic!("warm-up targets expected")
    };
    assert!(w.frames.is_none());
    // The blend start: near-zero flows, so the flow term is the zero-flow one.
    let v: std::collections::HashMap<_, _> = t
        .losses_with(&batch, &targets)
        .values()
        .into_iter()
        .collect();
    assert_eq!(v["charbonnier"], 0.0);
    assert!(
        v["flow_zero"] > 0.0 && (v["flow"] - v["flow_zero"]).abs() < 1e-3 * v["flow_zero"],
        "{v:?}"
    );
    // Its gradient reaches the flow blocks from the blend start: the term falls on that batch.
    let flows: Vec<f64> = fixed_batch_steps(&t, &batch, &targets, 30)
        .iter()
        .map(|v| v["flow"])
        .collect();
    assert!(
        flows[29] < 0.9 * flows[0],
        "flow-only term did not fall: {flows:?}"
    );
    t.run(Some(3), |l| {
        assert!(l.losses["flow"].is_finite() && l.losses["flow_zero"] > 0.0);
        assert_eq!(l.losses["perceptual"], 0.0);
    })
    .unwrap();
    assert!(out.join("last.safetensors").is_file());
}
