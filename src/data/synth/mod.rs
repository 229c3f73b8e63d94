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
//! [`FLOW_PAIRS`] (Middlebury `.flo`, backward convention `I_a(x) ≈ I_b(x + F(x))`) and
//! `FL/%08d_vel_{t2b,b2t}.flo`, each RS view's exact velocity in its own coordinates (output
//! pixels per readout: the displacement over the pair's readout of the surface each RS pixel
//! shows; the geometric corrector's velocity field, [`crate::geometric`], without its errors),
//! and on request ([`SynthConfig::displacements`]) `FL/%08d_disp_{t2b,b2t}_{k}.flo`, each RS
//! pixel's exact displacement to GT time k/8 (the true motion, where the velocity is its secant).

use crate::{Error, Result};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::Path;
use tch::{Device, Kind, Tensor};

mod flo;
mod photos;
mod scene;
mod video;

pub use flo::{read_flo, write_flo};
pub use photos::list_images;
use photos::{load_photo, write_bgr};
pub use scene::Hardness;
use scene::{random_scene, rs_times};
pub use video::{synth_from_video, VideoSynthConfig};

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
    /// Write the exact GS→GS flows and RS-view velocities (`FL/`).
    pub flows: bool,
    /// Share of the sequences of every split that have independently moving, occluding objects
    /// (the others move the camera only). Striped exactly: of any `n` consecutive sequences of a
    /// split, `⌊n·f⌋` or `⌈n·f⌉` have objects.
    pub objects: f64,
    /// Harder motion, more and thinner occluders, view gain differences (`--hard`).
    pub hard: bool,
    /// Also write, with the flows, each RS pixel's exact displacement to each GT time
    /// (`FL/%08d_disp_{t2b,b2t}_{k}.flo`: 18 flows per pair, for motion ceilings such as
    /// `examples/motion_ceiling.rs`).
    pub displacements: bool,
    /// Sub-frame trigger offset of the rig: the b2t readout starts this many readouts after
    /// t2b's (negative: before). Row `y` of b2t is exposed at `1 − y/(H−1) + sync_offset` on
    /// t2b's clock; the GT times stay t2b's (`k/8`).
    pub sync_offset: f64,
}

impl SynthConfig {
    /// The motion distribution these settings ask for.
    pub fn hardness(&self) -> Hardness {
        if self.hard {
            Hardness::hard(self.max_motion)
        } else {
            Hardness::standard(self.max_motion)
        }
    }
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
            hard: false,
            displacements: false,
            sync_offset: 0.0,
        }
    }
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
    /// The simulated rig's trigger offset ([`SynthConfig::sync_offset`]); `drsc eval`
    /// corrects the sequence's pairs with it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub sync_offset: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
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
    let hard = cfg.hardness();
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
                (cfg.height, cfg.width),
                cfg.max_motion,
                span,
                &hard,
                &mut rng,
            );
            // A splitter that is not 50/50: b2t's per-channel gain and offset (hard scenes).
            let view_gain: Option<Tensor> = (hard.view_gain > 0.0).then(|| {
                let g = hard.view_gain;
                let mut v: Vec<f32> = (0..3).map(|_| 1.0 + rng.gen_range(-g..g) as f32).collect();
                v.extend((0..3).map(|_| rng.gen_range(-g / 3.0..g / 3.0) as f32));
                Tensor::from_slice(&v).view([2, 3, 1, 1])
            });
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
                sync_offset: cfg.sync_offset,
            };
            let text =
                serde_json::to_string_pretty(&info).map_err(|e| Error::Internal(e.to_string()))?;
            std::fs::write(dir.join(SCENE_FILE), text)
                .map_err(|e| Error::io(dir.join(SCENE_FILE), e))?;
            for i in 0..cfg.pairs_per_seq {
                let t0 = i as f64 * PAIR_PERIOD;
                let (h, w) = (cfg.height, cfg.width);
                let (t2b_times, b2t_times) = (
                    rs_times(h, w, t0, false),
                    rs_times(h, w, t0 + cfg.sync_offset, true),
                );
                write_bgr(
                    &scene.render(&t2b_times),
                    &dir.join(format!("RS/{i:08}_rs_t2b.png")),
                )?;
                let b2t = scene.render(&b2t_times);
                let b2t = match &view_gain {
                    Some(g) => (b2t * g.get(0) + g.get(1)).clamp(0.0, 1.0),
                    None => b2t,
                };
                write_bgr(&b2t, &dir.join(format!("RS/{i:08}_rs_b2t.png")))?;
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
                    for (name, times) in [("t2b", &t2b_times), ("b2t", &b2t_times)] {
                        let v = scene.rs_velocity(times, t0);
                        write_flo(&v, &dir.join(format!("FL/{i:08}_vel_{name}.flo")))?;
                    }
                    if cfg.displacements {
                        for (name, times) in [("t2b", &t2b_times), ("b2t", &b2t_times)] {
                            for k in 0..9 {
                                let d = scene.rs_displacement(times, t0 + k as f64 / 8.0);
                                let p = dir.join(format!("FL/{i:08}_disp_{name}_{k}.flo"));
                                write_flo(&d, &p)?;
                            }
                        }
                    }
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

#[cfg(test)]
mod tests {
    use super::scene::*;
    use super::*;
    use crate::imageio::{self, RgbImage};
    use std::path::PathBuf;

    fn test_scene(max_motion: f64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let photo = Tensor::rand([1, 3, 12, 14], (Kind::Float, Device::Cpu))
            .upsample_bilinear2d([120, 140], false, None, None)
            .squeeze_dim(0);
        let spr = Tensor::rand([1, 3, 6, 6], (Kind::Float, Device::Cpu))
            .upsample_bilinear2d([60, 60], false, None, None)
            .squeeze_dim(0);
        random_scene(
            photo,
            &[spr],
            (48, 64),
            max_motion,
            2.0,
            &Hardness::standard(max_motion),
            &mut rng,
        )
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

    /// The RS views' exact motion: sampling the GS frame at time t where each RS pixel's
    /// surface is at t (its displacement) gives back the RS image; the velocity is the
    /// displacement's difference over the readout, and on a pure pan it is the pan.
    #[test]
    fn rs_displacements_and_velocities_are_exact() {
        let s = test_scene(6.0);
        let (h, w) = (48, 64);
        for reverse in [false, true] {
            let times = rs_times(h, w, 0.0, reverse);
            let rs = s.render(&times).unsqueeze(0);
            for t in [0.0, 0.5, 1.0] {
                let gs = s.render(&Tensor::full([48, 64], t, (Kind::Double, Device::Cpu)));
                let d = s.rs_displacement(&times, t).unsqueeze(0);
                let err = |disp: &Tensor| {
                    let warped = crate::warp::warp_clamped(&gs.unsqueeze(0), disp);
                    let e = (warped - &rs).abs().mean_dim(1, false, Kind::Float);
                    f64::try_from(e.flatten(0, -1).median()).unwrap()
                };
                let (exact, none) = (err(&d), err(&d.zeros_like()));
                assert!(exact < 0.01, "t {t}: median error {exact}");
                if t != 0.5 {
                    assert!(exact * 4.0 < none, "t {t}: {exact} vs zero motion {none}");
                }
            }
            let v = s.rs_velocity(&times, 0.0);
            let secant = s.rs_displacement(&times, 1.0) - s.rs_displacement(&times, 0.0);
            assert!(v.allclose(&secant, 1e-5, 1e-4, false));
        }
        // A pure pan: every pixel of both views moves by −vel/scale output pixels per readout.
        let mut pan = test_scene(6.0);
        pan.sprites.clear();
        pan.cam.omega = 0.0;
        pan.cam.omega_wobble = (0.0, 1.0, 0.0);
        pan.cam.zoom = 0.0;
        pan.cam.zoom_wobble = (0.0, 1.0, 0.0);
        pan.cam.wobble = (0.0, 1.0, 0.0, 0.0);
        pan.cam.base_angle = 0.0;
        pan.cam.vel = (3.0, -1.5);
        let v = pan.rs_velocity(&rs_times(h, w, 2.0, true), 2.0);
        let (vx, vy) = (-3.0 / pan.cam.scale, 1.5 / pan.cam.scale);
        for (c, want) in [(0, vx), (1, vy)] {
            let got = v.get(c);
            let dev = f64::try_from((&got - want).abs().max()).unwrap();
            assert!(dev < 1e-4, "channel {c}: {dev} from {want}");
        }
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
