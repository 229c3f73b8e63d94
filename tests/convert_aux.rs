//! `drsc convert --network pwc|vgg19`: the tensors of the frozen loss networks' PyTorch
//! checkpoints are renamed, checked and saved so that [`Pwc`] and [`Vgg19Features`] load them
//! with identical outputs. (`.pth` reading itself is libtorch's, shared with `--network drsc`.)

use drsc::cli::convert::{aux_var_store, Network};
use drsc::flow::pwc::Pwc;
use drsc::flow::FlowEstimator;
use drsc::train::losses::Vgg19Features;
use drsc::weights::save_var_store;
use std::collections::HashMap;
use tch::{Device, Kind, Tensor};

#[test]
fn pwc_checkpoint_with_module_prefix_converts_and_loads() {
    let tmp = tempfile::tempdir().unwrap();
    let (vs, pwc) = Pwc::deterministic(Device::Cpu);
    let named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| (format!("moduleNetwork.{n}"), t))
        .collect();
    let conv = aux_var_store(Network::Pwc, named, "test").unwrap();
    let st = tmp.path().join("pwc.safetensors");
    save_var_store(&conv, &st, &HashMap::new(), false).unwrap();
    let (_, loaded) = Pwc::load(&st, Device::Cpu).unwrap();
    let a = Tensor::rand([1, 3, 64, 64], (Kind::Float, Device::Cpu));
    let b = a.roll([2], [3]);
    let (f1, f2) = tch::no_grad(|| (pwc.flow(&a, &b), loaded.flow(&a, &b)));
    assert!(f1.equal(&f2));
    // A checkpoint of another network is refused, naming the problem.
    let (vvs, _) = Vgg19Features::deterministic(Device::Cpu);
    let e = aux_var_store(
        Network::Pwc,
        vvs.variables().into_iter().collect(),
        "vgg.pth",
    );
    assert!(e.unwrap_err().to_string().contains("missing"));
}

#[test]
fn torchvision_vgg19_keeps_features_0_to_14() {
    let tmp = tempfile::tempdir().unwrap();
    let (vs, vgg) = Vgg19Features::deterministic(Device::Cpu);
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    // Later layers and the classifier of the full torchvision model are dropped.
    let z = |s: &[i64]| Tensor::zeros(s, (Kind::Float, Device::Cpu));
    named.push(("features.16.weight".into(), z(&[256, 256, 3, 3])));
    named.push(("classifier.0.weight".into(), z(&[4, 4])));
    let conv = aux_var_store(Network::Vgg19, named, "test").unwrap();
    let st = tmp.path().join("vgg19.safetensors");
    save_var_store(&conv, &st, &HashMap::new(), false).unwrap();
    let (_, loaded) = Vgg19Features::load(&st, Device::Cpu).unwrap();
    let x = Tensor::rand([1, 3, 32, 32], (Kind::Float, Device::Cpu));
    assert!(tch::no_grad(|| vgg.forward(&x).equal(&loaded.forward(&x))));
}

#[test]
fn training_checkpoint_resaves_as_float16_keeping_its_metadata() {
    let tmp = tempfile::tempdir().unwrap();
    let m = drsc::infer::Model::deterministic(drsc::net::Preset::Lite.config(), 1.0, Device::Cpu);
    let mut meta = drsc::weights::config_metadata(&m.net.config());
    meta.insert("drsc.step".into(), "1234".into());
    let (full, half) = (
        tmp.path().join("last.safetensors"),
        tmp.path().join("half.safetensors"),
    );
    save_var_store(&m.vs, &full, &meta, false).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_drsc"))
        .arg("convert")
        .arg(&full)
        .arg(&half)
        .arg("--half")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (a, b) = (
        std::fs::metadata(&full).unwrap().len(),
        std::fs::metadata(&half).unwrap().len(),
    );
    assert!(b * 10 < a * 6, "{b} vs {a} bytes");
    let w = drsc::weights::WeightsFile::read(&half).unwrap();
    assert_eq!(w.metadata["drsc.step"], "1234");
    let back = drsc::infer::Model::from_weights(&w, None, Device::Cpu).unwrap();
    assert_eq!(back.info.preset, "lite");
    let loaded = back.vs.variables();
    for (n, x) in m.vs.variables() {
        let y = &loaded[&n];
        let d = f64::try_from((&x - y).abs().max()).unwrap();
        let scale = f64::try_from(x.abs().max()).unwrap().max(1e-3);
        assert!(d <= scale * 1e-3, "{n}: {d}");
    }
    // A preset that contradicts the file is refused.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_drsc"))
        .arg("convert")
        .arg(&full)
        .arg(tmp.path().join("x.safetensors"))
        .args(["--preset", "official"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&out.stderr).contains("drop --preset"));
}
