//! Rig calibration: how the b2t camera's image maps onto the t2b camera's, and applying it.
//!
//! A beam-splitter rig's second camera is usually mounted flipped, sits slightly rotated,
//! shifted or scaled, and sees another brightness and colour (splitters are rarely 50/50). A
//! [`Rig`] (the versioned `rig.json`) holds the correction that turns a raw b2t image into one
//! aligned with t2b:
//!
//! ```text
//! aligned_c(x) = gain_c · O(b2t)_c(H·x) + offset_c
//! ```
//!
//! with `O` the orientation (identity, vertical flip, horizontal flip or 180° rotation), `H` a
//! homography from t2b pixel coordinates to oriented-b2t pixel coordinates (pixel centres at
//! integers, `x = (col, row, 1)`), and a per-channel gain/offset on [0, 1] values. Where the two
//! lenses distort differently, an optional smooth [`Distortion`] field `d` moves the t2b
//! position first: the sample is taken at `H·(x + d(x))`.
//!
//! [`estimate`] recovers it from pairs of a *static* scene (the two views then differ only by the
//! rig): the orientation by normalised cross-correlation, `H` by coarse-to-fine direct alignment
//! (Gauss–Newton on the homography's 8 parameters, on images normalised per channel so that the
//! photometric difference does not bias it), then the gain/offset by least squares. The
//! residual misalignment is measured independently with the optical flow between t2b and the
//! aligned b2t.

mod align;
pub mod distortion;
pub mod sync;
mod warp;

pub use align::{estimate, estimate_with, Calibration, EstimateOptions};
pub use distortion::Distortion;
pub use sync::{estimate_sync_offset, SyncEstimate, SyncPairs};

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// The `rig.json` format version this build reads and writes.
pub const RIG_VERSION: u32 = 1;

/// How the raw b2t image is turned before the homography.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    #[default]
    None,
    /// Upside down (rows reversed).
    FlipVertical,
    /// Mirrored (columns reversed): the usual beam-splitter reflection.
    FlipHorizontal,
    /// Both: rotated by 180°.
    Rotate180,
}

impl Orientation {
    pub const ALL: [Orientation; 4] = [
        Orientation::None,
        Orientation::FlipVertical,
        Orientation::FlipHorizontal,
        Orientation::Rotate180,
    ];

    /// Applies the orientation to `[.., H, W]` (each is its own inverse).
    pub fn apply(self, t: &Tensor) -> Tensor {
        let n = t.dim() as i64;
        match self {
            Orientation::None => t.shallow_clone(),
            Orientation::FlipVertical => t.flip([n - 2]),
            Orientation::FlipHorizontal => t.flip([n - 1]),
            Orientation::Rotate180 => t.flip([n - 2, n - 1]),
        }
    }
}

/// A rig calibration (`rig.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rig {
    /// Format version ([`RIG_VERSION`]).
    pub version: u32,
    /// Frame size `[width, height]` the calibration was made for.
    pub size: [usize; 2],
    pub orientation: Orientation,
    /// Row-major 3×3 homography: t2b pixel → oriented b2t pixel.
    pub homography: [[f64; 3]; 3],
    /// Per-channel (R, G, B) gain and offset applied to the warped b2t values in [0, 1].
    pub gain: [f64; 3],
    pub offset: [f64; 3],
    /// Residual misalignment after calibration (mean optical-flow magnitude, px), if measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_px: Option<f64>,
    /// Free-form note (how it was made).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    /// The cameras' trigger offset, in readouts: b2t starts reading this long after t2b
    /// (negative: before; absent: 0, cameras triggered together). A timing property of the
    /// rig that static pairs cannot show; set it by hand (e.g. a measured trigger delay over
    /// the readout time). The geometric corrector models it
    /// ([`crate::geometric::GeometricParams::sync_offset`]); the learned ones refuse a
    /// non-zero offset.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub sync_offset: f64,
    /// The residual lens distortion between the views (absent: none), added to the t2b position
    /// before the homography.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion: Option<Distortion>,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Rig {
    /// The identity rig for frames of `(width, height)`.
    pub fn identity((width, height): (usize, usize)) -> Self {
        Self {
            version: RIG_VERSION,
            size: [width, height],
            orientation: Orientation::None,
            homography: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            gain: [1.0; 3],
            offset: [0.0; 3],
            residual_px: None,
            note: None,
            sync_offset: 0.0,
            distortion: None,
        }
    }

    /// Reads and validates `rig.json`.
    ///
    /// # Errors
    /// [`Error::Rig`] naming the file and the problem (unreadable, not JSON, missing or unknown
    /// fields, another version, non-finite or degenerate values).
    pub fn load(path: &Path) -> Result<Self> {
        let bad = |problem: String| Error::Rig {
            path: path.display().to_string(),
            problem,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        Self::from_json(&text).map_err(bad)
    }

    /// Parses and validates the JSON text of a rig file (the error is the problem, without the
    /// file name).
    pub fn from_json(text: &str) -> std::result::Result<Self, String> {
        let v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| format!("not valid JSON: {e}"))?;
        match v.get("version").and_then(|v| v.as_u64()) {
            Some(v) if v == u64::from(RIG_VERSION) => {}
            Some(v) => {
                return Err(format!(
                    "version {v} is not supported; this drsc reads version {RIG_VERSION}"
                ))
            }
            None => return Err("no \"version\" field: is this a drsc rig.json?".into()),
        }
        let rig: Rig = serde_json::from_value(v).map_err(|e| e.to_string())?;
        rig.validate()?;
        Ok(rig)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let nums = self
            .homography
            .iter()
            .flatten()
            .chain(&self.gain)
            .chain(&self.offset);
        if nums.into_iter().any(|v| !v.is_finite()) {
            return Err("homography, gain and offset must be finite numbers".into());
        }
        crate::pair::check_sync_offset(self.sync_offset).map_err(|e| e.to_string())?;
        if self.size[0] < 8 || self.size[1] < 8 {
            return Err(format!("size {:?} is too small", self.size));
        }
        if self.gain.iter().any(|&g| g <= 0.0) {
            return Err(format!("gains must be > 0, got {:?}", self.gain));
        }
        let m = self.homography;
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        if det.abs() < 1e-9 {
            return Err("the homography is singular".into());
        }
        if let Some(d) = &self.distortion {
            d.validate((self.size[0], self.size[1]))?;
        }
        Ok(())
    }

    /// Writes `rig.json` (pretty, trailing newline).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text =
            serde_json::to_string_pretty(self).map_err(|e| Error::Internal(e.to_string()))?;
        std::fs::write(path, text + "\n").map_err(|e| Error::io(path, e))
    }

    /// Checks that frames of `(width, height)` match the calibration.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] naming both sizes.
    pub fn check_size(&self, (w, h): (usize, usize)) -> Result<()> {
        if [w, h] != self.size {
            return Err(Error::InvalidArgument(format!(
                "the rig calibration is for {}x{} frames, the input is {w}x{h}",
                self.size[0], self.size[1]
            )));
        }
        Ok(())
    }

    /// Aligns a raw b2t image `[3, H, W]` (RGB, [0, 1]) with t2b. Pixels that fall outside the
    /// b2t view are filled from its nearest border.
    pub fn apply(&self, b2t: &Tensor) -> Tensor {
        let _g = tch::no_grad_guard();
        let s = b2t.size();
        let (h, w) = (s[1], s[2]);
        let o = self.orientation.apply(&b2t.to_kind(Kind::Float));
        let grid = sample_grid(&self.homography, self.distortion.as_ref(), h, w, o.device());
        let warped = o
            .unsqueeze(0)
            .grid_sampler(&grid, 2, 1, true)
            .squeeze_dim(0);
        let gain = Tensor::from_slice(&self.gain.map(|g| g as f32)).view([3, 1, 1]);
        let offset = Tensor::from_slice(&self.offset.map(|g| g as f32)).view([3, 1, 1]);
        (warped * gain.to_device(o.device()) + offset.to_device(o.device())).clamp(0.0, 1.0)
    }

    /// Where t2b pixel position `(x, y)` is sampled in the oriented b2t image: `H·(x + d(x))`.
    pub fn position(&self, x: f64, y: f64) -> (f64, f64) {
        let (dx, dy) = self
            .distortion
            .as_ref()
            .map_or((0.0, 0.0), |d| d.at(x, y, (self.size[0], self.size[1])));
        let (x, y) = (x + dx, y + dy);
        let m = self.homography;
        let d = m[2][0] * x + m[2][1] * y + m[2][2];
        (
            (m[0][0] * x + m[0][1] * y + m[0][2]) / d,
            (m[1][0] * x + m[1][1] * y + m[1][2]) / d,
        )
    }

    /// The inverse of [`Rig::apply`]: what a camera with this rig records of a scene whose
    /// aligned view is `aligned` `[3, H, W]` (synthetic data and tests). Outside the view: zeros.
    pub fn simulate(&self, aligned: &Tensor) -> Tensor {
        let _g = tch::no_grad_guard();
        let s = aligned.size();
        let (h, w) = (s[1], s[2]);
        let gain = Tensor::from_slice(&self.gain.map(|g| g as f32)).view([3, 1, 1]);
        let offset = Tensor::from_slice(&self.offset.map(|g| g as f32)).view([3, 1, 1]);
        let photo = ((aligned.to_kind(Kind::Float) - offset) / gain).clamp(0.0, 1.0);
        let inv = invert3(&self.homography);
        let mut grid = homography_grid(&inv, h, w, aligned.device());
        if let Some(d) = &self.distortion {
            // The t2b position x of the oriented-b2t pixel p solves x + d(x) = H⁻¹·p: a fixed
            // point (d is smooth and small).
            let field = d
                .field((w as usize, h as usize), aligned.device())
                .unsqueeze(0);
            let scale = Tensor::from_slice(&[2.0 / (w - 1) as f32, 2.0 / (h - 1) as f32])
                .to_device(aligned.device())
                .view([1, 1, 1, 2]);
            let base = grid.shallow_clone();
            for _ in 0..4 {
                let at = field.grid_sampler(&grid, 0, 1, true).permute([0, 2, 3, 1]);
                grid = &base - at * &scale;
            }
        }
        let oriented = photo
            .unsqueeze(0)
            .grid_sampler(&grid, 2, 1, true)
            .squeeze_dim(0);
        self.orientation.apply(&oriented)
    }
}

/// `[1, H, W, 2]` sampling grid (normalised, align_corners) of `x ↦ H·x` in pixel coordinates.
pub(crate) fn homography_grid(m: &[[f64; 3]; 3], h: i64, w: i64, dev: Device) -> Tensor {
    sample_grid(m, None, h, w, dev)
}

/// `[1, H, W, 2]` sampling grid (normalised, align_corners) of `x ↦ H·(x + d(x))` in pixel
/// coordinates.
pub(crate) fn sample_grid(
    m: &[[f64; 3]; 3],
    d: Option<&Distortion>,
    h: i64,
    w: i64,
    dev: Device,
) -> Tensor {
    let o = (Kind::Double, dev);
    let xs = Tensor::arange(w, o).view([1, w]).expand([h, w], false);
    let ys = Tensor::arange(h, o).view([h, 1]).expand([h, w], false);
    // (Not in place: the coordinates are expanded views.)
    let (xs, ys) = match d {
        Some(d) => {
            let f = d.field((w as usize, h as usize), dev).to_kind(Kind::Double);
            (&xs + f.get(0), &ys + f.get(1))
        }
        None => (xs, ys),
    };
    let d = &xs * m[2][0] + &ys * m[2][1] + m[2][2];
    let u = (&xs * m[0][0] + &ys * m[0][1] + m[0][2]) / &d;
    let v = (&xs * m[1][0] + &ys * m[1][1] + m[1][2]) / &d;
    let gx = u * (2.0 / (w - 1) as f64) - 1.0;
    let gy = v * (2.0 / (h - 1) as f64) - 1.0;
    Tensor::stack(&[gx, gy], 2)
        .unsqueeze(0)
        .to_kind(Kind::Float)
}

/// Inverse of a 3×3 matrix (adjugate / determinant); the caller ensures it is regular.
pub fn invert3(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let c =
        |r0: usize, r1: usize, c0: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
    let adj = [
        [c(1, 2, 1, 2), -c(0, 2, 1, 2), c(0, 1, 1, 2)],
        [-c(1, 2, 0, 2), c(0, 2, 0, 2), -c(0, 1, 0, 2)],
        [c(1, 2, 0, 1), -c(0, 2, 0, 1), c(0, 1, 0, 1)],
    ];
    let det = m[0][0] * adj[0][0] + m[0][1] * adj[1][0] + m[0][2] * adj[2][0];
    adj.map(|r| r.map(|v| v / det))
}

/// Largest distance, in pixels, between where two homographies send the four image corners.
pub fn corner_error(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3], (w, h): (usize, usize)) -> f64 {
    let map = |m: &[[f64; 3]; 3], x: f64, y: f64| {
        let d = m[2][0] * x + m[2][1] * y + m[2][2];
        (
            (m[0][0] * x + m[0][1] * y + m[0][2]) / d,
            (m[1][0] * x + m[1][1] * y + m[1][2]) / d,
        )
    };
    let (wf, hf) = ((w - 1) as f64, (h - 1) as f64);
    [(0.0, 0.0), (wf, 0.0), (0.0, hf), (wf, hf)]
        .iter()
        .map(|&(x, y)| {
            let (p, q) = (map(a, x, y), map(b, x, y));
            ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt()
        })
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rig_files_are_validated() {
        let r = Rig::identity((64, 48));
        let text = serde_json::to_string(&r).unwrap();
        assert_eq!(Rig::from_json(&text).unwrap(), r);
        assert!(Rig::from_json("{").unwrap_err().contains("not valid JSON"));
        assert!(Rig::from_json("{}").unwrap_err().contains("version"));
        let v2 = text.replace("\"version\":1", "\"version\":2");
        assert!(Rig::from_json(&v2).unwrap_err().contains("version 2"));
        let extra = text.replace("\"version\":1", "\"version\":1,\"colour\":3");
        assert!(Rig::from_json(&extra).unwrap_err().contains("colour"));
        let zero = text.replace("\"gain\":[1.0,1.0,1.0]", "\"gain\":[0.0,1.0,1.0]");
        assert!(Rig::from_json(&zero).unwrap_err().contains("gains"));
        let sing = text.replace("[1.0,0.0,0.0]", "[0.0,0.0,0.0]");
        assert!(Rig::from_json(&sing).unwrap_err().contains("singular"));
        let orient = text.replace("\"none\"", "\"sideways\"");
        assert!(Rig::from_json(&orient).unwrap_err().contains("sideways"));
        let mut d = r.clone();
        d.distortion = Some(Distortion::zero(3, 2));
        d.distortion.as_mut().unwrap().dx[1][2] = 0.25;
        let dt = serde_json::to_string(&d).unwrap();
        assert!(dt.contains("\"distortion\":{\"grid\":[3,2]"), "{dt}");
        assert_eq!(Rig::from_json(&dt).unwrap(), d);
        let short = dt.replace("[0.0,0.0,0.25]", "[0.0,0.25]");
        assert!(Rig::from_json(&short)
            .unwrap_err()
            .contains("dx must be 2 rows of 3"));
    }

    #[test]
    fn simulate_then_apply_is_the_identity_inside_the_view() {
        let (h, w) = (40i64, 56i64);
        let o = (Kind::Float, Device::Cpu);
        let xs = Tensor::arange(w, o).view([1, 1, w]);
        let ys = Tensor::arange(h, o).view([1, h, 1]);
        let img = Tensor::cat(
            &[
                ((&xs * 0.2).sin() * 0.3 + 0.5).expand([1, h, w], false),
                ((&ys * 0.15).cos() * 0.3 + 0.5).expand([1, h, w], false),
                ((&xs * 0.1 + &ys * 0.1).sin() * 0.3 + 0.5),
            ],
            0,
        );
        let mut rig = Rig::identity((w as usize, h as usize));
        rig.orientation = Orientation::FlipHorizontal;
        rig.homography = [[1.01, 0.02, -1.5], [-0.015, 0.99, 2.0], [0.0, 0.0, 1.0]];
        rig.gain = [0.8, 1.1, 0.9];
        rig.offset = [0.02, -0.03, 0.05];
        let m = 6;
        let inner = |t: &Tensor| t.narrow(1, m, h - 2 * m).narrow(2, m, w - 2 * m);
        let round_trip = |rig: &Rig| {
            let back = rig.apply(&rig.simulate(&img));
            f64::try_from((inner(&back) - inner(&img)).abs().max()).unwrap()
        };
        let err = round_trip(&rig);
        assert!(err < 0.02, "{err}");
        // With a lens-distortion field: the same, and the field does move the samples.
        let mut d = Distortion::zero(3, 3);
        d.dx = vec![
            vec![1.5, 0.0, -1.5],
            vec![0.8, 0.0, -0.8],
            vec![1.5, 0.0, -1.5],
        ];
        d.dy = vec![
            vec![1.2, 1.0, 1.2],
            vec![0.0, 0.0, 0.0],
            vec![-1.2, -1.0, -1.2],
        ];
        let plain = rig.apply(&rig.simulate(&img));
        rig.distortion = Some(d);
        let err = round_trip(&rig);
        assert!(err < 0.02, "with a distortion: {err}");
        let other = Rig {
            distortion: None,
            ..rig.clone()
        }
        .apply(&rig.simulate(&img));
        let diff = f64::try_from((inner(&other) - inner(&plain)).abs().max()).unwrap();
        assert!(diff > 0.05, "the field changed nothing: {diff}");
        let (u, v) = rig.position(0.0, 0.0);
        let h0 = Rig {
            distortion: None,
            ..rig.clone()
        };
        let (u0, v0) = h0.position(1.5, 1.2);
        assert!((u - u0).abs() < 1e-12 && (v - v0).abs() < 1e-12);
        let inv = invert3(&rig.homography);
        assert!(corner_error(&invert3(&inv), &rig.homography, (56, 40)) < 1e-9);
    }
}
