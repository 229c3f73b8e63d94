//! The network's parameters against `selfdrsc_state_dict.tsv` and the fixtures' checksums.

use crate::common::design_dir;
use drsc::init;
use drsc::net::{param_kind, Drsc, Preset};
use tch::{nn, Device, Kind};

fn tsv() -> Vec<(String, Vec<i64>)> {
    let path = design_dir().join("selfdrsc_state_dict.tsv");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .filter_map(|l| {
            let cols: Vec<&str> = l.split('\t').collect();
            let shape: Option<Vec<i64>> = cols
                .get(1)?
                .split(['x', ',', ' '])
                .filter(|s| !s.is_empty())
                .map(|s| s.trim_matches(|c| c == '(' || c == ')').parse().ok())
                .collect();
            Some((cols[0].to_string(), shape?))
        })
        .collect()
}

#[test]
fn official_names_and_shapes_match_the_reference_state_dict() {
    let want = tsv();
    assert_eq!(want.len(), 199, "the TSV lists 199 tensors");
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = Drsc::new(&vs.root(), Preset::Official.config());
    let vars = vs.variables();
    assert_eq!(vars.len(), 199);
    for (name, shape) in &want {
        let v = vars
            .get(name)
            .unwrap_or_else(|| panic!("missing parameter {name}"));
        assert_eq!(&v.size(), shape, "{name}");
    }
    assert_eq!(drsc::net::parameter_count(&vs), 28_759_160);
}

#[test]
fn deterministic_weights_match_the_fixture_checksums() {
    for (gain, sum, sum_abs) in [
        (1.0, 2736.1002099209945, 261004.88079623485),
        (2.5, 2737.3682883405613, 648327.0655982393),
    ] {
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = Drsc::new(&vs.root(), Preset::Official.config());
        init::fill_deterministic(&vs, gain, param_kind);
        let (mut s, mut a) = (0f64, 0f64);
        for (_, t) in vs.variables() {
            let t = t.to_kind(Kind::Double);
            s += f64::try_from(t.sum(Kind::Double)).unwrap();
            a += f64::try_from(t.abs().sum(Kind::Double)).unwrap();
        }
        assert!(
            (s - sum).abs() <= 1e-9 * sum_abs,
            "gain {gain}: sum {s} vs {sum}"
        );
        assert!(
            (a - sum_abs).abs() <= 1e-9 * sum_abs,
            "gain {gain}: abs sum {a} vs {sum_abs}"
        );
    }
}

#[test]
fn lite_preset_has_the_same_graph_and_fewer_parameters() {
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = Drsc::new(&vs.root(), Preset::Lite.config());
    let vars = vs.variables();
    assert_eq!(vars.len(), 199);
    let names: std::collections::BTreeSet<_> = tsv().into_iter().map(|(n, _)| n).collect();
    assert!(vars.keys().all(|k| names.contains(k)));
    let n = drsc::net::parameter_count(&vs);
    assert!(n < 28_759_160 / 4, "lite has {n} parameters");
}
