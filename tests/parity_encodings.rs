//! Encodings against `encodings.safetensors` (fixtures README §6.1), bit for bit.

use crate::common::{fixture, max_diff, Get};
use drsc::geometry::{
    distortion_b2t, distortion_t2b, ref_rows, row_map_tensor, time_map_b2t, time_map_t2b,
};
use tch::{Device, Kind, Tensor};

fn check_size(h: usize, w: usize) {
    let f = fixture("encodings.safetensors");
    let p = format!("h{h}_w{w}");
    // Reference rows (f64 linspace).
    let refs = ref_rows(h, 9);
    let want: Vec<f64> = Vec::try_from(f.t(&format!("{p}.ref_rows"))).unwrap();
    assert_eq!(refs, want, "{p}: ref rows");

    // All 18 distortion maps, exact.
    let mut maps = Vec::new();
    for &r in &refs {
        maps.push(row_map_tensor(&distortion_t2b(h, r), w, Device::Cpu));
    }
    for &r in &refs {
        maps.push(row_map_tensor(&distortion_b2t(h, r), w, Device::Cpu));
    }
    let ours = Tensor::stack(&maps, 0).unsqueeze(1);
    let d = max_diff(&ours, f.t(&format!("{p}.all_time_rsc")), "all_time_rsc");
    assert_eq!(d, 0.0, "{p}: distortion maps differ by {d:e}");

    // All 18 time maps (3 planes each), exact and NaN-aware.
    let mut planes = Vec::new();
    for (k, &r) in refs.iter().chain(refs.iter()).enumerate() {
        let tm = if k < 9 {
            time_map_t2b(h, r)
        } else {
            time_map_b2t(h, r)
        };
        let three = [&tm.forward, &tm.backward, &tm.mask]
            .map(|rows| row_map_tensor(rows, w, Device::Cpu).unsqueeze(0));
        planes.push(Tensor::stack(&three, 0));
    }
    let ours = Tensor::stack(&planes, 0);
    let d = max_diff(&ours, f.t(&format!("{p}.time_encoding")), "time_encoding");
    assert_eq!(d, 0.0, "{p}: time maps differ by {d:e}");

    // The model-side splits for index 3.
    let r3 = refs[3];
    let t3 = time_map_t2b(h, r3);
    let b3 = time_map_b2t(h, r3);
    let whole_t = time_map_t2b(h, refs[8]).forward;
    let whole_b = time_map_b2t(h, refs[8]).forward;
    for (name, rows) in [
        ("mid_mask1", &t3.mask),
        ("mid_mask2", &b3.mask),
        ("mid_time_coding1_up", &t3.forward),
        ("mid_time_coding1_down", &t3.backward),
        ("mid_time_coding2_up", &b3.forward),
        ("mid_time_coding2_down", &b3.backward),
        ("time_coding1", &whole_t),
        ("time_coding2", &whole_b),
    ] {
        let ours = row_map_tensor(rows, w, Device::Cpu).view([1, 1, h as i64, w as i64]);
        let d = max_diff(&ours, f.t(&format!("{p}.idx3.{name}")), name);
        assert_eq!(d, 0.0, "{p}: {name} differs by {d:e}");
    }

    // Index selections used by the loaders: [0, i, 8, 9, 9+i, 17] and [i, 8, 9+i, 17].
    let sel = f.t(&format!("{p}.time_rsc_select")).to_kind(Kind::Int64);
    let prior = f.t(&format!("{p}.prior_select")).to_kind(Kind::Int64);
    for i in 1..=7i64 {
        let row: Vec<i64> = Vec::try_from(sel.get(i - 1)).unwrap();
        assert_eq!(row, vec![0, i, 8, 9, 9 + i, 17]);
        let row: Vec<i64> = Vec::try_from(prior.get(i - 1)).unwrap();
        assert_eq!(row, vec![i, 8, 9 + i, 17]);
    }
}

#[test]
fn encodings_64x64_match_exactly() {
    check_size(64, 64);
}

#[test]
fn encodings_50x70_match_exactly() {
    check_size(50, 70);
}
