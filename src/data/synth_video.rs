//! Synthetic dual reversed RS *videos* with ground truth, for trying `drsc correct-video`
//! without a rig (and for its tests).
//!
//! A procedural texture (sums of sinusoids, no photos needed) seen by a camera that pans and
//! rotates about the image centre with a velocity that drifts over time. Time τ is measured in
//! readouts (one readout lasts 1); pair `k` starts at `τ_k = k·P` with the frame period
//! `P = 1/readout_fraction`. The t2b image of pair k renders row r at `τ_k + r/(H−1)`, the b2t
//! one at `τ_k + (H−1−r)/(H−1)`, the GT frame the whole image at `τ_k + gt_time` (default ½: the
//! GS video `correct-video --time 0.5` reconstructs). Frames are rendered one at a time straight
//! into three ffmpeg encoders (`t2b`, `b2t`, `gt`), so any length costs the same memory.

use crate::video::{Codec, Encoder, Rational};
use crate::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

/// Settings of [`synth_video`].
#[derive(Debug, Clone, Serialize)]
pub struct SynthVideoConfig {
    pub width: usize,
    pub height: usize,
    /// Pairs (frames of each video).
    pub frames: usize,
    /// Frame rate of the videos.
    pub fps: f64,
    /// Readout time as a share of the frame period, in (0, 1].
    pub readout_fraction: f64,
    /// Typical displacement of a pixel during one readout, in pixels.
    pub motion: f64,
    /// Scan time of the GT frames, normalised to the readout.
    pub gt_time: f64,
    pub seed: u64,
    pub codec: Codec,
    /// H.264 quality when `codec` is h264.
    pub crf: u8,
    /// The rig's trigger offset: each b2t frame's readout starts this many readouts after
    /// its t2b frame's (`drsc synth --sync-offset`).
    pub sync_offset: f64,
}

impl Default for SynthVideoConfig {
    fn default() -> Self {
        Self {
            width: 160,
            height: 120,
            frames: 48,
            fps: 24.0,
            readout_fraction: 0.5,
            motion: 8.0,
            gt_time: 0.5,
            seed: 0,
            codec: Codec::Ffv1,
            crf: 18,
            sync_offset: 0.0,
        }
    }
}

/// What [`synth_video`] wrote (also saved as `scene.json` beside the videos).
#[derive(Debug, Clone, Serialize)]
pub struct SynthVideoSummary {
    pub t2b: PathBuf,
    pub b2t: PathBuf,
    pub gt: PathBuf,
    /// Per-row readout time in µs implied by the frame rate and readout fraction.
    pub readout_us: f64,
    pub config: SynthVideoConfig,
}

/// The camera and texture of a synthetic video.
#[derive(Debug)]
struct VideoScene {
    /// Per channel: `(amplitude, fx, fy, phase)` of each sinusoid (cycles per pixel).
    waves: Vec<Vec<(f64, f64, f64, f64)>>,
    /// Mean pan velocity (px per readout), its slow drift (amplitude, period in readouts,
    /// phases), angular velocity (rad per readout) and its oscillation.
    vel: (f64, f64),
    drift: (f64, f64, f64, f64),
    omega: f64,
    omega_osc: (f64, f64),
    h: i64,
    w: i64,
}

impl VideoScene {
    fn random(h: usize, w: usize, motion: f64, rng: &mut impl Rng) -> Self {
        let waves = (0..3)
            .map(|_| {
                (0..7)
                    .map(|_| {
                        let f = rng.gen_range(0.012..0.09);
                        let a = rng.gen_range(0.0..TAU);
                        (
                            rng.gen_range(0.3..1.0),
                            f * a.cos(),
                            f * a.sin(),
                            rng.gen_range(0.0..TAU),
                        )
                    })
                    .collect()
            })
            .collect();
        let radius = 0.5 * ((h * h + w * w) as f64).sqrt();
        let dir = rng.gen_range(0.0..TAU);
        let pan = 0.75 * motion;
        let rot = 0.25 * motion / radius * if rng.gen() { 1.0 } else { -1.0 };
        let period = rng.gen_range(40.0..80.0);
        Self {
            waves,
            vel: (pan * dir.cos(), pan * dir.sin()),
            // The slow drift reaches ±½ of the mean speed (2πA/P = speed/2).
            drift: (
                pan * 0.5 * period / TAU,
                period,
                rng.gen_range(0.0..TAU),
                rng.gen_range(0.0..TAU),
            ),
            omega: rot,
            omega_osc: (rot * 0.5 * period / TAU, rng.gen_range(0.0..TAU)),
            h: h as i64,
            w: w as i64,
        }
    }

    fn texture(&self, x: &Tensor, y: &Tensor) -> Tensor {
        let chans: Vec<Tensor> = self
            .waves
            .iter()
            .map(|ws| {
                let total: f64 = ws.iter().map(|w| w.0).sum();
                let mut acc = Tensor::zeros_like(x);
                for &(a, fx, fy, ph) in ws {
                    acc += ((x * (TAU * fx) + y * (TAU * fy)) + ph).sin() * a;
                }
                acc * (0.4 / total) + 0.5
            })
            .collect();
        Tensor::stack(&chans, 0).clamp(0.0, 1.0)
    }

    /// `[3, H, W]` RGB where row r shows the scene at time `t[r]` (`t`: `[H]` readouts).
    fn render_rows(&self, t: &Tensor) -> Tensor {
        let o = (Kind::Double, Device::Cpu);
        let (h, w) = (self.h, self.w);
        let t = t.to_kind(Kind::Double).view([h, 1]);
        let (amp, per, ph1, ph2) = self.drift;
        let dx = &t * self.vel.0 + ((&t * (TAU / per)) + ph1).sin() * amp;
        let dy = &t * self.vel.1 + ((&t * (TAU / per)) + ph2).sin() * amp;
        let ang =
            &t * self.omega + ((&t * (TAU / per)) + self.omega_osc.1).sin() * self.omega_osc.0;
        let (cx, cy) = ((w - 1) as f64 / 2.0, (h - 1) as f64 / 2.0);
        let ux = Tensor::arange(w, o).view([1, w]) - cx;
        let uy = Tensor::arange(h, o).view([h, 1]) - cy;
        let (c, s) = (ang.cos(), ang.sin());
        let x0 = &c * &ux + &s * &uy + cx + dx;
        let y0 = -&s * &ux + &c * &uy + cy + dy;
        self.texture(&x0, &y0).to_kind(Kind::Float)
    }

    fn frame_rows(&self, t0: f64, reverse: bool) -> Tensor {
        let r = Tensor::arange(self.h, (Kind::Double, Device::Cpu)) / (self.h - 1) as f64;
        let r = if reverse { -r + 1.0 } else { r };
        self.render_rows(&(r + t0))
    }
}

/// `[3, H, W]` in [0, 1] → interleaved RGB bytes.
pub fn to_rgb8(t: &Tensor) -> Result<Vec<u8>> {
    let u = (t.clamp(0.0, 1.0) * 255.0)
        .round()
        .to_kind(Kind::Uint8)
        .permute([1, 2, 0])
        .contiguous()
        .view([-1]);
    Ok(Vec::<u8>::try_from(u)?)
}

/// Renders `t2b.mkv`, `b2t.mkv`, `gt.mkv` and `scene.json` into `out`. `progress(i, n)` is
/// called after each pair.
///
/// # Errors
/// [`Error::InvalidArgument`] for out-of-range settings, [`Error::Video`] when ffmpeg fails.
pub fn synth_video(
    out: &Path,
    cfg: &SynthVideoConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<SynthVideoSummary> {
    if cfg.width < 8 || cfg.height < 8 || cfg.frames == 0 {
        return Err(Error::InvalidArgument(
            "synth --video-out: size ≥ 8×8 and at least one frame".into(),
        ));
    }
    if !(cfg.readout_fraction > 0.0 && cfg.readout_fraction <= 1.0) {
        return Err(Error::InvalidArgument(format!(
            "--readout-fraction {} must lie in (0, 1]",
            cfg.readout_fraction
        )));
    }
    if !((0.0..=1.0).contains(&cfg.gt_time) && cfg.motion.is_finite() && cfg.motion >= 0.0) {
        return Err(Error::InvalidArgument(
            "the GT time must lie in [0, 1] and the motion be ≥ 0".into(),
        ));
    }
    let fps = Rational::from_f64(cfg.fps)
        .ok_or_else(|| Error::InvalidArgument(format!("--fps {} must be > 0", cfg.fps)))?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let scene = VideoScene::random(cfg.height, cfg.width, cfg.motion, &mut rng);
    let size = (cfg.width, cfg.height);
    let paths = ["t2b", "b2t", "gt"].map(|n| out.join(format!("{n}.mkv")));
    let mut encs = Vec::new();
    for p in &paths {
        encs.push(Encoder::create(p, size, fps, cfg.codec, cfg.crf)?);
    }
    let period = 1.0 / cfg.readout_fraction;
    let _guard = tch::no_grad_guard();
    for k in 0..cfg.frames {
        let t0 = k as f64 * period;
        let gs = scene.render_rows(&Tensor::full(
            [scene.h],
            t0 + cfg.gt_time,
            (Kind::Double, Device::Cpu),
        ));
        let imgs = [
            scene.frame_rows(t0, false),
            scene.frame_rows(t0 + cfg.sync_offset, true),
            gs,
        ];
        for (enc, img) in encs.iter_mut().zip(&imgs) {
            enc.write_frame(&to_rgb8(img)?)?;
        }
        progress(k + 1, cfg.frames);
    }
    for enc in encs {
        enc.finish()?;
    }
    let [t2b, b2t, gt] = paths;
    let summary = SynthVideoSummary {
        t2b,
        b2t,
        gt,
        readout_us: 1e6 * cfg.readout_fraction / cfg.fps / (cfg.height as f64 - 1.0),
        config: cfg.clone(),
    };
    let path = out.join("scene.json");
    let text = serde_json::to_string_pretty(&summary)
        .map_err(|e| Error::InvalidArgument(e.to_string()))?;
    std::fs::write(&path, text + "\n").map_err(|e| Error::io(&path, e))?;
    Ok(summary)
}
