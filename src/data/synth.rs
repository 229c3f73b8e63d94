//! Synthetic dual reversed RS data with exact ground truth.
//!
//! **From photos** ([`synth_from_images`]): a camera moves over a photo (pan, rotation and zoom,
//! each with a velocity that varies over time), and independently moving sprites (elliptic cut-outs
//! of other photos, translating and rotating, drawn in depth order so they occlude each other and
//! the background) move on top. A GS frame at time τ renders the scene at τ everywhere; the t2b
//! RS image renders row r at `τ0 + r/(H−1)`, the b2t one at `τ0 + (H−1−r)/(H−1)`; the 9 GT frames
//! are the GS frames at `τ0 + k/8`. The GS→GS flows are exact: each pixel of frame a is followed
//! through the motion of the surface it shows (the topmost sprite or the background) to frame b.
//!
//! **From high-fps GS video** ([`synth_from_video`]): the original's row-averaging synthesis
//! (SELFDRSC.md §1.3, `VideoEdit.gen_rs_video`).
//!
//! Both write the RS-GOPRO layout: `<split>/<seq>/RS/%08d_rs_{t2b,b2t}.png`,
//! `GS/%08d_gs_%03d.png`, and (photos only) `FL/%08d_flow_{a}_{b}.flo` for the GS frame pairs in
//! [`FLOW_PAIRS`] (Middlebury `.flo`, backward convention `I_a(x) ≈ I_b(x + F(x))`).

use crate::imageio::{self, RgbImage};
use crate::{Error, Result};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

/// GS frame pairs `(a, b)` (indices of the 9 GT times k/8) whose exact flows are written.
pub const FLOW_PAIRS: [(usize, usize); 6] = [(0, 8), (8, 0), (0, 4), (4, 0), (4, 8), (8, 4)];

/// Settings of [`synth_from_images`].
#[derive(Debug, Clone, Serialize)]
pub struct SynthConfig {
    /// Sequences in total (split 80/10/10 over train/valid/test, at least one each).
    pub sequences: usize,
    pub pairs_per_seq: usize,
    pub height: usize,
    pub width: usize,
    /// Largest displacement of any pixel during one readout, in pixels.
    pub max_motion: f64,
    pub seed: u64,
    /// Write the exact GS→GS flows.
    pub flows: bool,
    /// Share of the sequences of every split that have independently moving, occluding objects
    /// (the others move the camera only). Striped exactly: of any `n` consecutive sequences of a
    /// split, `⌊n·f⌋` or `⌈n·f⌉` have objects.
    pub objects: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            sequences: 10,
            pairs_per_seq: 8,
            height: 256,
            width: 256,
            max_motion: 16.0,
            seed: 0,
            flows: true,
            objects: 1.0,
        }
    }
}

/// The motion of one sequence: the camera and the sprites, as functions of time τ (one readout
/// lasts 1).
#[derive(Debug, Clone)]
struct Camera {
    /// Photo coordinates of the output centre at τ = 0.
    centre: (f64, f64),
    /// Photo pixels per output pixel at τ = 0.
    scale: f64,
    base_angle: f64,
    /// Pan velocity (photo px per unit τ) and its oscillation (amplitude, period, phase).
    vel: (f64, f64),
    wobble: (f64, f64, f64, f64),
    /// Angular velocity and zoom rate (log-scale per unit τ), each with an oscillation.
    omega: f64,
    omega_wobble: (f64, f64, f64),
    zoom: f64,
}

#[derive(Debug)]
struct Sprite {
    /// `[3, hs, ws]` BGR texture.
    tex: Tensor,
    /// Half axes of the ellipse in texture pixels.
    axes: (f64, f64),
    pos: (f64, f64),
    vel: (f64, f64),
    angle: f64,
    omega: f64,
    /// Output pixels per texture pixel.
    scale: f64,
}

fn osc(a: f64, period: f64, phase: f64, t: &Tensor) -> Tensor {
    (t * (2.0 * PI / period) + phase).sin() * a
}

impl Camera {
    /// `(angle, log-zoom, dx, dy)` at times `t` (photo px), each shaped like `t`.
    fn pose(&self, t: &Tensor) -> (Tensor, Tensor, Tensor, Tensor) {
        let ang = t * self.omega
            + self.base_angle
            + osc(
                self.omega_wobble.0,
                self.omega_wobble.1,
                self.omega_wobble.2,
                t,
            );
        let z = t * self.zoom;
        let (a, p, ph, ph2) = self.wobble;
        let dx = t * self.vel.0 + osc(a, p, ph, t);
        let dy = t * self.vel.1 + osc(a, p, ph2, t);
        (ang, z, dx, dy)
    }

    /// Photo coordinates of output pixels `(x, y)` at times `t` (all the same shape).
    fn to_photo(&self, x: &Tensor, y: &Tensor, t: &Tensor, out: (f64, f64)) -> (Tensor, Tensor) {
        let (ang, z, dx, dy) = self.pose(t);
        let s = z.exp() * self.scale;
        let (c, sn) = (ang.cos(), ang.sin());
        let (ux, uy) = (x - out.0, y - out.1);
        let qx = &s * (&c * &ux - &sn * &uy) + self.centre.0 + dx;
        let qy = &s * (&sn * &ux + &c * &uy) + self.centre.1 + dy;
        (qx, qy)
    }

    /// Output coordinates of photo points `(qx, qy)` at times `t` (inverse of `to_photo`).
    fn to_output(&self, qx: &Tensor, qy: &Tensor, t: &Tensor, out: (f64, f64)) -> (Tensor, Tensor) {
        let (ang, z, dx, dy) = self.pose(t);
        let s = z.exp() * self.scale;
        let (c, sn) = (ang.cos(), ang.sin());
        let vx = (qx - self.centre.0 - dx) / &s;
        let vy = (qy - self.centre.1 - dy) / &s;
        let x = &c * &vx + &sn * &vy + out.0;
        let y = -&sn * &vx + &c * &vy + out.1;
        (x, y)
    }
}

impl Sprite {
    /// Texture-centred coordinates of output pixels at times `t`.
    fn to_local(&self, x: &Tensor, y: &Tensor, t: &Tensor) -> (Tensor, Tensor) {
        let px = t * self.vel.0 + self.pos.0;
        let py = t * self.vel.1 + self.pos.1;
        let a = t * self.omega + self.angle;
        let (c, s) = (a.cos(), a.sin());
        let (ux, uy) = ((x - px) / self.scale, (y - py) / self.scale);
        (&c * &ux + &s * &uy, -&s * &ux + &c * &uy)
    }

    fn to_output(&self, lx: &Tensor, ly: &Tensor, t: &Tensor) -> (Tensor, Tensor) {
        let px = t * self.vel.0 + self.pos.0;
        let py = t * self.vel.1 + self.pos.1;
        let a = t * self.omega + self.angle;
        let (c, s) = (a.cos(), a.sin());
        let x = (&c * lx - &s * ly) * self.scale + px;
        let y = (&s * lx + &c * ly) * self.scale + py;
        (x, y)
    }

    /// Soft coverage in [0, 1] (about one output pixel of anti-aliasing).
    fn coverage(&self, lx: &Tensor, ly: &Tensor) -> Tensor {
        let r = ((lx / self.axes.0).square() + (ly / self.axes.1).square()).sqrt();
        let dist: Tensor = (1.0 - r) * (self.axes.0.min(self.axes.1) * self.scale);
        (dist + 0.5).clamp(0.0, 1.0)
    }
}

/// Bilinear sampling of `tex` `[3, h, w]` at pixel coordinates `(qx, qy)` `[H, W]`
/// (reflection outside).
fn sample(tex: &Tensor, qx: &Tensor, qy: &Tensor) -> Tensor {
    let s = tex.size();
    let (h, w) = (s[1] as f64, s[2] as f64);
    let gx = qx * (2.0 / (w - 1.0)) - 1.0;
    let gy = qy * (2.0 / (h - 1.0)) - 1.0;
    let grid = Tensor::stack(&[gx, gy], 2)
        .unsqueeze(0)
        .to_kind(Kind::Float);
    tex.unsqueeze(0)
        .grid_sampler(&grid, 0, 2, true)
        .squeeze_dim(0)
}

/// A scene: one photo, a camera path, sprites.
#[derive(Debug)]
struct Scene {
    photo: Tensor,
    cam: Camera,
    sprites: Vec<Sprite>,
    h: usize,
    w: usize,
}

impl Scene {
    fn grid(&self) -> (Tensor, Tensor) {
        let (h, w) = (self.h as i64, self.w as i64);
        let o = (Kind::Double, Device::Cpu);
        let x = Tensor::arange(w, o).view([1, w]).expand([h, w], true);
        let y = Tensor::arange(h, o).view([h, 1]).expand([h, w], true);
        (x, y)
    }

    fn centre(&self) -> (f64, f64) {
        ((self.w as f64 - 1.0) / 2.0, (self.h as f64 - 1.0) / 2.0)
    }

    /// Renders with per-pixel times `t` `[H, W]` → `[3, H, W]` BGR.
    fn render(&self, t: &Tensor) -> Tensor {
        let (x, y) = self.grid();
        let (qx, qy) = self.cam.to_photo(&x, &y, t, self.centre());
        let mut img = sample(&self.photo, &qx, &qy);
        for sp in &self.sprites {
            let (lx, ly) = sp.to_local(&x, &y, t);
            let ts = sp.tex.size();
            let (cx, cy) = ((ts[2] as f64 - 1.0) / 2.0, (ts[1] as f64 - 1.0) / 2.0);
            let col = sample(&sp.tex, &(&lx + cx), &(&ly + cy));
            let m = sp.coverage(&lx, &ly).to_kind(Kind::Float).unsqueeze(0);
            img = &m * col + (1.0 - &m) * img;
        }
        img.clamp(0.0, 1.0)
    }

    /// Exact flow `[2, H, W]` from the GS frame at `ta` to the one at `tb`: the displacement of
    /// the surface each pixel of frame `ta` shows (topmost sprite with coverage ≥ ½, else the
    /// background).
    fn flow(&self, ta: f64, tb: f64) -> Tensor {
        let (x, y) = self.grid();
        let tat = Tensor::full(
            [self.h as i64, self.w as i64],
            ta,
            (Kind::Double, Device::Cpu),
        );
        let tbt = Tensor::full(
            [self.h as i64, self.w as i64],
            tb,
            (Kind::Double, Device::Cpu),
        );
        let c = self.centre();
        let (qx, qy) = self.cam.to_photo(&x, &y, &tat, c);
        let (mut bx, mut by) = self.cam.to_output(&qx, &qy, &tbt, c);
        for sp in &self.sprites {
            let (lx, ly) = sp.to_local(&x, &y, &tat);
            let on = sp.coverage(&lx, &ly).ge(0.5);
            let (sx, sy) = sp.to_output(&lx, &ly, &tbt);
            bx = sx.where_self(&on, &bx);
            by = sy.where_self(&on, &by);
        }
        Tensor::stack(&[bx - &x, by - &y], 0).to_kind(Kind::Float)
    }
}

/// Loads a photo as `[3, h, w]` BGR, downscaled (antialiased) so that its shorter side is about
/// `target` pixels when larger.
fn load_photo(path: &Path, target: u32) -> Result<Tensor> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = image::load_from_memory(&bytes).map_err(|e| Error::Decode {
        what: path.display().to_string(),
        reason: e.to_string(),
    })?;
    let short = img.width().min(img.height());
    let img = if short > target {
        let f = target as f64 / short as f64;
        img.resize(
            ((img.width() as f64 * f).round() as u32).max(1),
            ((img.height() as f64 * f).round() as u32).max(1),
            image::imageops::FilterType::Triangle,
        )
    } else {
        img
    };
    let rgb = img.to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    Ok(RgbImage::from_rgb8(w, h, rgb.as_raw())?
        .to_tensor()
        .flip([0]))
}

/// The image files (PNG, JPEG, WebP) of a folder, recursively, sorted.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))?;
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                matches!(
                    x.to_ascii_lowercase().as_str(),
                    "png" | "jpg" | "jpeg" | "webp"
                )
            }) {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn write_bgr(t: &Tensor, path: &Path) -> Result<()> {
    imageio::write_png(&RgbImage::from_tensor(&t.flip([0]))?, path)
}

/// Writes a Middlebury `.flo` file from a `[2, H, W]` flow.
pub fn write_flo(flow: &Tensor, path: &Path) -> Result<()> {
    let s = flow.size();
    let (h, w) = (s[1] as usize, s[2] as usize);
    let hwc: Vec<f32> = Vec::try_from(
        flow.to_kind(Kind::Float)
            .permute([1, 2, 0])
            .contiguous()
            .view([-1]),
    )?;
    let mut bytes = Vec::with_capacity(12 + hwc.len() * 4);
    bytes.extend_from_slice(&202021.25f32.to_le_bytes());
    bytes.extend_from_slice(&(w as i32).to_le_bytes());
    bytes.extend_from_slice(&(h as i32).to_le_bytes());
    for v in hwc {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// Reads a Middlebury `.flo` file as `[2, H, W]`.
pub fn read_flo(path: &Path) -> Result<Tensor> {
    let b = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = || Error::InvalidArgument(format!("{}: not a .flo file", path.display()));
    if b.len() < 12 || f32::from_le_bytes([b[0], b[1], b[2], b[3]]) != 202021.25 {
        return Err(bad());
    }
    let w = i32::from_le_bytes([b[4], b[5], b[6], b[7]]);
    let h = i32::from_le_bytes([b[8], b[9], b[10], b[11]]);
    if w <= 0 || h <= 0 || b.len() != 12 + (w as usize) * (h as usize) * 8 {
        return Err(bad());
    }
    let v: Vec<f32> = b[12..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(Tensor::from_slice(&v)
        .view([h as i64, w as i64, 2])
        .permute([2, 0, 1])
        .contiguous())
}

/// Draws a scene's motion for output size `(h, w)` over `span` units of time, bounded so that no
/// pixel moves more than `max_motion` output pixels during one unit (one readout).
fn random_scene(
    photo: Tensor,
    sprite_src: &[Tensor],
    h: usize,
    w: usize,
    max_motion: f64,
    span: f64,
    rng: &mut impl Rng,
) -> Scene {
    let ps = photo.size();
    let (ph, pw) = (ps[1] as f64, ps[2] as f64);
    let (hf, wf) = (h as f64, w as f64);
    let radius = 0.5 * (hf * hf + wf * wf).sqrt();
    // Budget shares of the motion: pan, rotation, zoom (random, summing to ≤ 1).
    let mut shares = [
        rng.gen::<f64>() + 0.2,
        rng.gen::<f64>() * 0.7,
        rng.gen::<f64>() * 0.5,
    ];
    let tot: f64 = shares.iter().sum();
    let total = max_motion * rng.gen_range(0.4..1.0);
    for s in shares.iter_mut() {
        *s *= total / tot;
    }
    // Output pixels per unit time → photo pixels via the scale.
    let scale = rng.gen_range(0.55..0.95)
        * (pw / (wf + 2.0 * (max_motion * span + radius - wf / 2.0).max(0.0)))
            .min(ph / (hf + 2.0 * (max_motion * span)))
            .min(1.4);
    let scale = scale.max(0.25);
    let dir = rng.gen_range(0.0..2.0 * PI);
    let wob_frac = rng.gen_range(0.0..0.4);
    let pan = shares[0] * scale;
    let wob_period = rng.gen_range(2.0..6.0);
    // A sinusoid of amplitude A and period P moves at most 2πA/P per unit time.
    let wob_amp = wob_frac * pan * wob_period / (2.0 * PI);
    let vel = (
        (1.0 - wob_frac) * pan * dir.cos(),
        (1.0 - wob_frac) * pan * dir.sin(),
    );
    let rot = shares[1] / radius * if rng.gen() { 1.0 } else { -1.0 };
    let rot_wob = rng.gen_range(0.0..0.5);
    let rot_period = rng.gen_range(2.0..6.0);
    let zoom = shares[2] / radius * if rng.gen() { 1.0 } else { -1.0 };
    let cam = Camera {
        centre: (pw / 2.0, ph / 2.0),
        scale,
        base_angle: rng.gen_range(-0.2..0.2),
        vel,
        wobble: (
            wob_amp,
            wob_period,
            rng.gen_range(0.0..2.0 * PI),
            rng.gen_range(0.0..2.0 * PI),
        ),
        omega: rot * (1.0 - rot_wob),
        omega_wobble: (
            rot * rot_wob * rot_period / (2.0 * PI),
            rot_period,
            rng.gen_range(0.0..2.0 * PI),
        ),
        zoom,
    };
    let n_sprites = if sprite_src.is_empty() {
        0
    } else {
        rng.gen_range(1..=3)
    };
    let mut sprites = Vec::new();
    for _ in 0..n_sprites {
        let src = &sprite_src[rng.gen_range(0..sprite_src.len())];
        let ss = src.size();
        let side = (hf.min(wf) * rng.gen_range(0.18..0.4)).round().max(8.0);
        let (sh, sw) = (side as i64, (side * rng.gen_range(0.7..1.4)).round() as i64);
        if ss[1] < sh || ss[2] < sw {
            continue;
        }
        let top = rng.gen_range(0..=ss[1] - sh);
        let left = rng.gen_range(0..=ss[2] - sw);
        let tex = src.narrow(1, top, sh).narrow(2, left, sw).contiguous();
        let axes = (sw as f64 / 2.0 - 1.0, sh as f64 / 2.0 - 1.0);
        let r = axes.0.max(axes.1);
        // Rotating part or translating object: split this sprite's budget.
        let spin = rng.gen_range(0.0..1.0f64).powi(2);
        let speed = max_motion * rng.gen_range(0.3..1.0);
        let d = rng.gen_range(0.0..2.0 * PI);
        let v = speed * (1.0 - spin);
        let pos = (
            rng.gen_range(0.15..0.85) * wf - v * d.cos() * span / 2.0,
            rng.gen_range(0.15..0.85) * hf - v * d.sin() * span / 2.0,
        );
        sprites.push(Sprite {
            tex,
            axes,
            pos,
            vel: (v * d.cos(), v * d.sin()),
            angle: rng.gen_range(0.0..2.0 * PI),
            omega: speed * spin / r * if rng.gen() { 1.0 } else { -1.0 },
            scale: 1.0,
        });
    }
    Scene {
        photo,
        cam,
        sprites,
        h,
        w,
    }
}

/// Row times `[H, W]`: t2b row r at `τ0 + r/(H−1)`, b2t at `τ0 + (H−1−r)/(H−1)`.
fn rs_times(h: usize, w: usize, t0: f64, reverse: bool) -> Tensor {
    let hl = h as i64;
    let r = Tensor::arange(hl, (Kind::Double, Device::Cpu)) / (h as f64 - 1.0);
    let r = if reverse { 1.0 - r } else { r };
    (r + t0).view([hl, 1]).expand([hl, w as i64], true)
}

/// The per-sequence description [`synth_from_images`] writes as `<seq>/scene.json`; `drsc eval`
/// reports scores per `group`.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct SceneInfo {
    /// `camera` (camera motion only) or `objects` (independently moving, occluding objects too).
    pub group: String,
    /// Number of moving objects.
    pub objects: usize,
    /// The background photo's file name.
    pub photo: String,
}

/// File name of [`SceneInfo`] in a sequence folder.
pub const SCENE_FILE: &str = "scene.json";

/// Reads `<seq_dir>/scene.json` when present (sequences from other sources have none).
pub fn read_scene_info(seq_dir: &Path) -> Option<SceneInfo> {
    let text = std::fs::read_to_string(seq_dir.join(SCENE_FILE)).ok()?;
    serde_json::from_str(&text).ok()
}

/// What [`synth_from_images`] wrote.
#[derive(Debug, Clone, Serialize)]
pub struct SynthSummary {
    /// `(split, sequences, pairs, source images)`.
    pub splits: Vec<(String, usize, usize, usize)>,
    pub config: SynthConfig,
}

/// Time between the starts of consecutive pairs (readout 1 plus dead time).
const PAIR_PERIOD: f64 = 1.25;

/// Renders dual RS pairs with exact GT from the photos in `images` into `out/{train,valid,test}`.
/// Source photos are split 80/10/10 so that no photo appears in two splits.
pub fn synth_from_images(
    images: &Path,
    out: &Path,
    cfg: &SynthConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<SynthSummary> {
    if cfg.height < 8 || cfg.width < 8 || cfg.pairs_per_seq == 0 || cfg.sequences == 0 {
        return Err(Error::InvalidArgument(
            "synth: size ≥ 8×8, sequences and pairs ≥ 1".into(),
        ));
    }
    let mut files = list_images(images)?;
    if files.len() < 3 {
        return Err(Error::InvalidArgument(format!(
            "{}: need at least 3 photos (train/valid/test use disjoint ones), found {}",
            images.display(),
            files.len()
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    files.shuffle(&mut rng);
    let n = files.len();
    let n_valid = (n / 10).max(1);
    let n_test = (n / 10).max(1);
    let n_train = n - n_valid - n_test;
    let groups = [
        ("train", files[..n_train].to_vec()),
        ("valid", files[n_train..n_train + n_valid].to_vec()),
        ("test", files[n_train + n_valid..].to_vec()),
    ];
    let s_valid = (cfg.sequences / 10).max(1);
    let s_test = (cfg.sequences / 10).max(1);
    let s_train = cfg.sequences.saturating_sub(s_valid + s_test).max(1);
    let counts = [s_train, s_valid, s_test];
    let total_pairs = counts.iter().sum::<usize>() * cfg.pairs_per_seq;
    let target = (cfg.height.max(cfg.width) as f64 * 1.6) as u32;
    let span = cfg.pairs_per_seq as f64 * PAIR_PERIOD;
    let mut done = 0;
    let mut summary = Vec::new();
    for ((split, srcs), &nseq) in groups.iter().zip(counts.iter()) {
        let photos: Vec<Tensor> = srcs
            .iter()
            .map(|p| load_photo(p, target))
            .collect::<Result<_>>()?;
        for s in 0..nseq {
            let bg = rng.gen_range(0..photos.len());
            let others: Vec<Tensor> = photos
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != bg || photos.len() == 1)
                .map(|(_, p)| p.shallow_clone())
                .collect();
            let f = cfg.objects.clamp(0.0, 1.0);
            let with_objects = ((s + 1) as f64 * f).floor() > (s as f64 * f).floor();
            // Camera-only sequences get no sprite sources.
            let sprite_src: &[Tensor] = if with_objects { &others } else { &[] };
            let scene = random_scene(
                photos[bg].shallow_clone(),
                sprite_src,
                cfg.height,
                cfg.width,
                cfg.max_motion,
                span,
                &mut rng,
            );
            let dir = out.join(split).join(format!("seq_{s:03}"));
            for sub in ["RS", "GS", "FL"] {
                if sub == "FL" && !cfg.flows {
                    continue;
                }
                std::fs::create_dir_all(dir.join(sub)).map_err(|e| Error::io(dir.join(sub), e))?;
            }
            let info = SceneInfo {
                group: if scene.sprites.is_empty() {
                    "camera".into()
                } else {
                    "objects".into()
                },
                objects: scene.sprites.len(),
                photo: srcs[bg]
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
            };
            let text =
                serde_json::to_string_pretty(&info).map_err(|e| Error::Internal(e.to_string()))?;
            std::fs::write(dir.join(SCENE_FILE), text)
                .map_err(|e| Error::io(dir.join(SCENE_FILE), e))?;
            for i in 0..cfg.pairs_per_seq {
                let t0 = i as f64 * PAIR_PERIOD;
                let (h, w) = (cfg.height, cfg.width);
                write_bgr(
                    &scene.render(&rs_times(h, w, t0, false)),
                    &dir.join(format!("RS/{i:08}_rs_t2b.png")),
                )?;
                write_bgr(
                    &scene.render(&rs_times(h, w, t0, true)),
                    &dir.join(format!("RS/{i:08}_rs_b2t.png")),
                )?;
                for k in 0..9 {
                    let t = Tensor::full(
                        [h as i64, w as i64],
                        t0 + k as f64 / 8.0,
                        (Kind::Double, Device::Cpu),
                    );
                    write_bgr(
                        &scene.render(&t),
                        &dir.join(format!("GS/{i:08}_gs_{k:03}.png")),
                    )?;
                }
                if cfg.flows {
                    for (a, b) in FLOW_PAIRS {
                        let f = scene.flow(t0 + a as f64 / 8.0, t0 + b as f64 / 8.0);
                        write_flo(&f, &dir.join(format!("FL/{i:08}_flow_{a}_{b}.flo")))?;
                    }
                }
                done += 1;
                progress(done, total_pairs);
            }
        }
        summary.push((
            split.to_string(),
            nseq,
            nseq * cfg.pairs_per_seq,
            srcs.len(),
        ));
    }
    let s = SynthSummary {
        splits: summary,
        config: cfg.clone(),
    };
    let text = serde_json::to_string_pretty(&s).map_err(|e| Error::Internal(e.to_string()))?;
    std::fs::write(out.join("synth.json"), text)
        .map_err(|e| Error::io(out.join("synth.json"), e))?;
    Ok(s)
}

/// Settings of the row-averaging synthesis (SELFDRSC.md §1.3; SelfDRSC's script defaults).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct VideoSynthConfig {
    pub src_fps: f64,
    pub dst_fps: f64,
    /// `S`: exposure of a row, in source frames.
    pub row_syn_frames: usize,
    /// `G`: readout delay between rows, in source frames.
    pub row_gap_frames: usize,
}

impl Default for VideoSynthConfig {
    fn default() -> Self {
        Self {
            src_fps: 15360.0,
            dst_fps: 24.0,
            row_syn_frames: 10,
            row_gap_frames: 1,
        }
    }
}

/// The original's synthesis from a high-fps GS sequence (sorted frames in `frames`): each pair
/// consumes `⌊src_fps/dst_fps⌋` frames of which the first `Nv = (H−1)·G + S` are used; t2b row r
/// averages rows r of frames `r·G … r·G+S−1`, b2t row r those of frames `(H−1−r)·G …`; GT j
/// averages frames `s_j … s_j+S−1`, `s_j = ⌊j·(H−1)·G/8⌋`. Frames are streamed (one in memory).
/// Writes `seq_dir/RS` and `seq_dir/GS`; returns the number of pairs.
pub fn synth_from_video(
    frames: &[PathBuf],
    seq_dir: &Path,
    cfg: &VideoSynthConfig,
) -> Result<usize> {
    let per_pair = (cfg.src_fps / cfg.dst_fps).floor() as usize;
    let (s_len, g) = (cfg.row_syn_frames.max(1), cfg.row_gap_frames);
    let first = frames
        .first()
        .ok_or_else(|| Error::InvalidArgument("no frames".into()))?;
    let h = imageio::read(first)?.height;
    let nv = (h - 1) * g + s_len;
    if per_pair < nv {
        return Err(Error::InvalidArgument(format!(
            "each pair needs (H−1)·G + S = {nv} frames but src_fps/dst_fps gives {per_pair}"
        )));
    }
    let pairs = frames.len() / per_pair;
    for sub in ["RS", "GS"] {
        std::fs::create_dir_all(seq_dir.join(sub)).map_err(|e| Error::io(seq_dir.join(sub), e))?;
    }
    let starts: Vec<usize> = (0..9).map(|j| j * (h - 1) * g / 8).collect();
    for p in 0..pairs {
        let mut t2b: Option<Tensor> = None;
        let mut b2t: Option<Tensor> = None;
        let mut gts: Vec<Option<Tensor>> = (0..9).map(|_| None).collect();
        for f in 0..nv {
            let img = imageio::read(&frames[p * per_pair + f])?
                .to_tensor()
                .to_kind(Kind::Double);
            if img.size()[1] as usize != h {
                return Err(Error::InvalidImage("frames differ in size".into()));
            }
            let t = t2b.get_or_insert_with(|| img.zeros_like());
            let b = b2t.get_or_insert_with(|| img.zeros_like());
            // Rows r with r·G ≤ f < r·G + S (t2b) and ρ = H−1−r likewise (b2t).
            for r in 0..h {
                let rho_t = r;
                let rho_b = h - 1 - r;
                for (acc, rho) in [(&mut *t, rho_t), (&mut *b, rho_b)] {
                    if rho * g <= f && f < rho * g + s_len {
                        let mut row = acc.narrow(1, r as i64, 1);
                        let _ = row.g_add_(&img.narrow(1, r as i64, 1));
                    }
                }
            }
            for (j, &sj) in starts.iter().enumerate() {
                if sj <= f && f < sj + s_len {
                    let acc = gts[j].get_or_insert_with(|| img.zeros_like());
                    let _ = acc.g_add_(&img);
                }
            }
        }
        let k = s_len as f64;
        let save = |t: &Option<Tensor>, path: PathBuf| -> Result<()> {
            match t {
                Some(t) => imageio::write_png(
                    &RgbImage::from_tensor(&(t / k).to_kind(Kind::Float))?,
                    &path,
                ),
                None => Err(Error::InvalidArgument("no frames averaged".into())),
            }
        };
        save(&t2b, seq_dir.join(format!("RS/{p:08}_rs_t2b.png")))?;
        save(&b2t, seq_dir.join(format!("RS/{p:08}_rs_b2t.png")))?;
        for (j, gt) in gts.iter().enumerate() {
            save(gt, seq_dir.join(format!("GS/{p:08}_gs_{j:03}.png")))?;
        }
    }
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn test_scene(max_motion: f64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let photo = Tensor::rand([1, 3, 12, 14], (Kind::Float, Device::Cpu))
            .upsample_bilinear2d([120, 140], false, None, None)
            .squeeze_dim(0);
        let spr = Tensor::rand([1, 3, 6, 6], (Kind::Float, Device::Cpu))
            .upsample_bilinear2d([60, 60], false, None, None)
            .squeeze_dim(0);
        random_scene(photo, &[spr], 48, 64, max_motion, 2.0, &mut rng)
    }

    #[test]
    fn rs_rows_equal_gs_rows_at_their_times() {
        let s = test_scene(6.0);
        let t2b = s.render(&rs_times(48, 64, 0.0, false));
        let b2t = s.render(&rs_times(48, 64, 0.0, true));
        for r in [0i64, 17, 47] {
            let tr = r as f64 / 47.0;
            let g = s.render(&Tensor::full([48, 64], tr, (Kind::Double, Device::Cpu)));
            assert!(t2b
                .narrow(1, r, 1)
                .allclose(&g.narrow(1, r, 1), 1e-6, 1e-6, false));
            let gb = s.render(&Tensor::full(
                [48, 64],
                1.0 - tr,
                (Kind::Double, Device::Cpu),
            ));
            assert!(b2t
                .narrow(1, r, 1)
                .allclose(&gb.narrow(1, r, 1), 1e-6, 1e-6, false));
        }
    }

    #[test]
    fn flow_is_exact_and_bounded() {
        let s = test_scene(6.0);
        let f = s.flow(0.0, 1.0);
        let maxd = f64::try_from(
            f.square()
                .sum_dim_intlist(0, false, Kind::Float)
                .sqrt()
                .max(),
        )
        .unwrap();
        assert!(maxd <= 6.0 * 1.05 + 0.5, "max displacement {maxd}");
        // Warping frame 1 back with the exact flow reproduces frame 0 (away from occlusions).
        let g0 = s.render(&Tensor::zeros([48, 64], (Kind::Double, Device::Cpu)));
        let g1 = s.render(&Tensor::ones([48, 64], (Kind::Double, Device::Cpu)));
        let w = crate::warp::warp_clamped(&g1.unsqueeze(0), &f.unsqueeze(0)).squeeze_dim(0);
        let err = (w - &g0).abs().mean_dim(0, false, Kind::Float);
        let median = f64::try_from(err.flatten(0, -1).median()).unwrap();
        assert!(median < 0.02, "median warp error {median}");
    }

    /// Row averaging (§1.3) on frames whose value encodes their index: t2b row r averages
    /// frames r·G … r·G+S−1, b2t row r frames (H−1−r)·G …, GT j frames ⌊j(H−1)G/8⌋ ….
    #[test]
    fn video_row_averaging_follows_the_original() {
        let dir = std::env::temp_dir().join(format!("drsc-video-{}", std::process::id()));
        let (h, w, s_len) = (9usize, 5usize, 2usize);
        let nv = (h - 1) + s_len; // G = 1
        let frames: Vec<PathBuf> = (0..2 * nv)
            .map(|f| {
                let v = (f % nv) as f64 * 20.0 / 255.0;
                let t = Tensor::full([3, h as i64, w as i64], v, (Kind::Float, Device::Cpu));
                let p = dir.join(format!("src/{f:04}.png"));
                std::fs::create_dir_all(p.parent().unwrap()).unwrap();
                imageio::write_png(&RgbImage::from_tensor(&t).unwrap(), &p).unwrap();
                p
            })
            .collect();
        let cfg = VideoSynthConfig {
            src_fps: nv as f64 * 10.0,
            dst_fps: 10.0,
            row_syn_frames: s_len,
            row_gap_frames: 1,
        };
        let out = dir.join("seq");
        assert_eq!(synth_from_video(&frames, &out, &cfg).unwrap(), 2);
        let level = |p: &str, row: i64| -> f64 {
            let t = imageio::read(&out.join(p)).unwrap().to_tensor();
            f64::try_from(t.get(0).get(row).get(0)).unwrap() * 255.0 / 20.0
        };
        for r in [0i64, 3, 8] {
            let t2b = (r as f64) + 0.5;
            let b2t = (h as f64 - 1.0 - r as f64) + 0.5;
            assert!(
                (level("RS/00000001_rs_t2b.png", r) - t2b).abs() < 0.05,
                "t2b row {r}"
            );
            assert!(
                (level("RS/00000001_rs_b2t.png", r) - b2t).abs() < 0.05,
                "b2t row {r}"
            );
        }
        for j in [0usize, 3, 8] {
            let sj = (j * (h - 1) / 8) as f64;
            assert!((level(&format!("GS/00000000_gs_{j:03}.png"), 4) - (sj + 0.5)).abs() < 0.05);
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn flo_round_trip() {
        let dir = std::env::temp_dir().join(format!("drsc-flo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = Tensor::randn([2, 5, 7], (Kind::Float, Device::Cpu));
        let p = dir.join("a.flo");
        write_flo(&f, &p).unwrap();
        assert!(read_flo(&p).unwrap().equal(&f));
        std::fs::remove_dir_all(&dir).ok();
    }
}
