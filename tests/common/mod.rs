//! Helpers shared by the integration tests: fixture loading and the fixtures' tolerances.
#![allow(dead_code)]

pub mod fake;
pub mod scene;
pub mod server;

use std::collections::HashMap;
use std::path::PathBuf;
use tch::{Kind, Tensor};

/// `../shared/fixtures` beside the checkout (override with `DRSC_FIXTURES`).
pub fn fixtures_dir() -> PathBuf {
    if let Ok(d) = std::env::var("DRSC_FIXTURES") {
        return PathBuf::from(d);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures")
}

/// `../shared/design`.
pub fn design_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/design")
}

/// All tensors of a fixture file, by name. Panics (failing the test) if the file is absent:
/// parity tests must never pass vacuously.
pub fn fixture(name: &str) -> HashMap<String, Tensor> {
    let path = fixtures_dir().join(name);
    assert!(
        path.exists(),
        "fixture {} not found (set DRSC_FIXTURES to the fixtures folder)",
        path.display()
    );
    Tensor::read_safetensors(&path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
        .into_iter()
        .collect()
}

pub trait Get {
    fn t(&self, name: &str) -> &Tensor;
}

impl Get for HashMap<String, Tensor> {
    fn t(&self, name: &str) -> &Tensor {
        self.get(name)
            .unwrap_or_else(|| panic!("fixture tensor {name} missing"))
    }
}

pub fn max_abs(t: &Tensor) -> f64 {
    f64::try_from(t.to_kind(Kind::Double).abs().max()).unwrap()
}

/// Max |a − b| over elements where `b` is finite; asserts both have NaN at the same places.
pub fn max_diff(a: &Tensor, b: &Tensor, what: &str) -> f64 {
    assert_eq!(a.size(), b.size(), "{what}: shape");
    let a = a.to_kind(Kind::Double);
    let b = b.to_kind(Kind::Double);
    assert!(a.isnan().equal(&b.isnan()), "{what}: NaN positions differ");
    let fin = b.isfinite().logical_and(&a.isfinite());
    let d = (&a - &b).abs().where_self(&fin, &Tensor::zeros_like(&a));
    f64::try_from(d.max()).unwrap()
}

/// `|a − b| ≤ atol` elementwise.
pub fn assert_close(a: &Tensor, b: &Tensor, atol: f64, what: &str) {
    let d = max_diff(a, b, what);
    assert!(d <= atol, "{what}: max abs diff {d:e} > {atol:e}");
}

/// The fixtures' rule for flows/features: `|a − b| ≤ rel · max(1, max|b|)`.
pub fn assert_close_scaled(a: &Tensor, b: &Tensor, rel: f64, what: &str) {
    let tol = rel * max_abs(b).max(1.0);
    assert_close(a, b, tol, what);
}

/// Writes `n` smooth random "photos" `p{i}.png` of `h`×`w` into `dir` (bicubic upsampling of a
/// `grid`×`grid` random image, plus uniform noise of amplitude `noise`), seeded by `seed`.
pub fn write_photos(
    dir: &std::path::Path,
    n: usize,
    (h, w): (i64, i64),
    grid: i64,
    noise: f64,
    seed: i64,
) {
    std::fs::create_dir_all(dir).unwrap();
    tch::manual_seed(seed);
    for i in 0..n {
        let t = Tensor::rand([1, 3, grid, grid], (Kind::Float, tch::Device::Cpu))
            .upsample_bicubic2d([h, w], false, None, None)
            .clamp(0.0, 1.0)
            .squeeze_dim(0);
        let n = Tensor::rand([3, h, w], (Kind::Float, tch::Device::Cpu)) * noise;
        let img = drsc::imageio::RgbImage::from_tensor(&(t * (1.0 - noise) + n)).unwrap();
        drsc::imageio::write_png(&img, &dir.join(format!("p{i}.png"))).unwrap();
    }
}
