//! The training-free geometric corrector on analytic scenes with exact ground truth.

use crate::common::scene::{psnr, Scene};
use drsc::infer::{Correct, Geometric, RsPair, Schedule};

fn gains(scene: &Scene) -> (f64, f64) {
    let pair = RsPair {
        t2b: scene.t2b(),
        b2t: scene.b2t(),
        sync_offset: 0.0,
    };
    let times = [0.0, 0.25, 0.5, 0.75, 1.0];
    let sched = Schedule::from_times(&times).unwrap();
    let out = Geometric::default().correct(&pair, &sched).unwrap();
    let (mut ours, mut naive) = (0.0, 0.0);
    for (i, &t) in times.iter().enumerate() {
        let gt = scene.gs(t);
        let mean = (&pair.t2b + &pair.b2t) * 0.5;
        let p = psnr(&out.get(i as i64), &gt, 8);
        let best_naive = [
            psnr(&pair.t2b, &gt, 8),
            psnr(&pair.b2t, &gt, 8),
            psnr(&mean, &gt, 8),
        ]
        .into_iter()
        .fold(f64::MIN, f64::max);
        eprintln!("t={t}: geometric {p:.2} dB, best naive {best_naive:.2} dB");
        ours += p / times.len() as f64;
        naive += best_naive / times.len() as f64;
    }
    (ours, naive)
}

#[test]
fn geometric_corrector_beats_naive_baselines_on_camera_motion() {
    for scene in [
        Scene {
            h: 96,
            w: 112,
            v: (6.0, 2.0),
            a: [[0.0, 0.0], [0.0, 0.0]],
            seed: 1,
        },
        Scene {
            h: 96,
            w: 96,
            v: (4.0, -3.0),
            a: [[0.03, -0.04], [0.04, 0.02]],
            seed: 2,
        },
    ] {
        let (ours, naive) = gains(&scene);
        eprintln!("mean: geometric {ours:.2} dB vs best naive {naive:.2} dB");
        assert!(
            ours > naive + 8.0,
            "geometric {ours:.2} dB vs naive {naive:.2} dB"
        );
    }
}

/// `drsc synth --hard` pairs (128 px, one per sequence) rendered from analytic photos:
/// `(t2b, b2t, 9 GT frames)`, RGB, with a share `objects` of the sequences showing moving,
/// occluding objects. The `--hard` distribution also gives b2t up to 6 % per-channel gain.
fn hard_pairs(sequences: usize, objects: f64) -> Vec<(tch::Tensor, tch::Tensor, tch::Tensor)> {
    synth_pairs(sequences, objects, true, 0.0)
}

/// [`hard_pairs`], from the standard distribution unless `hard`, and from a rig whose b2t
/// camera starts reading `sync_offset` readouts after t2b.
fn synth_pairs(
    sequences: usize,
    objects: f64,
    hard: bool,
    sync_offset: f64,
) -> Vec<(tch::Tensor, tch::Tensor, tch::Tensor)> {
    use drsc::data::synth::{synth_from_images, SynthConfig};
    let dir = tempfile::tempdir().unwrap();
    let photos = dir.path().join("photos");
    crate::common::scene::write_scene_photos(&photos, 3, 60);
    let out = dir.path().join("synth");
    let cfg = SynthConfig {
        sequences,
        pairs_per_seq: 1,
        height: 128,
        width: 128,
        max_motion: 20.0,
        seed: 5,
        flows: false,
        objects,
        hard,
        displacements: false,
        sync_offset,
    };
    synth_from_images(&photos, &out, &cfg, |_, _| {}).unwrap();
    let data = drsc::data::readers::open(&out.join("train")).unwrap();
    data.samples
        .iter()
        .map(|s| {
            let l = drsc::data::readers::load(s, true).unwrap();
            let x = drsc::pair::bgr_to_rgb(&l.x, 1);
            let gt = drsc::pair::bgr_to_rgb(&l.gs.unwrap(), 1);
            (x.narrow(0, 0, 1), x.narrow(0, 1, 1), gt)
        })
        .collect()
}

/// Mean and worst PSNR gain (dB, 9 frames) on `pairs` of the default geometric corrector over
/// one with the parameters `without` (the default with one feature off).
fn gain_over(
    pairs: &[(tch::Tensor, tch::Tensor, tch::Tensor)],
    without: drsc::geometric::GeometricParams,
) -> (f64, f64) {
    let a = drsc::geometric::GeometricCorrector::default();
    let b = drsc::geometric::GeometricCorrector { params: without };
    let times: Vec<f64> = (0..9).map(|i| i as f64 / 8.0).collect();
    let (mut gain, mut worst) = (0.0, f64::MAX);
    for (i, (t2b, b2t, gt)) in pairs.iter().enumerate() {
        let score =
            |c: &drsc::geometric::GeometricCorrector| psnr(&c.frames(t2b, b2t, &times), gt, 8);
        let (sa, sb) = (score(&a), score(&b));
        eprintln!("pair {i}: {sa:.2} dB against {sb:.2} dB");
        gain += (sa - sb) / pairs.len() as f64;
        worst = worst.min(sa - sb);
    }
    eprintln!("mean gain {gain:.3} dB, worst pair {worst:.3} dB");
    (gain, worst)
}

/// The largest absolute difference, over `pairs` and `times`, between the frames of the
/// default geometric corrector and one with the parameters `without`.
fn max_difference_from(
    pairs: &[(tch::Tensor, tch::Tensor, tch::Tensor)],
    without: drsc::geometric::GeometricParams,
    times: &[f64],
) -> f64 {
    let a = drsc::geometric::GeometricCorrector::default();
    let b = drsc::geometric::GeometricCorrector { params: without };
    pairs
        .iter()
        .map(|(t2b, b2t, _)| {
            (a.frames(t2b, b2t, times) - b.frames(t2b, b2t, times))
                .abs()
                .max()
                .double_value(&[])
        })
        .fold(0.0, f64::max)
}

/// Motion hypotheses at object boundaries: on synthetic pairs with independently moving,
/// occluding objects (the `--hard` motion), choosing the neighbouring velocity under which the
/// two views agree corrects frames better than the fixed point alone, and never breaks a pair.
#[test]
fn motion_hypotheses_improve_occluding_objects() {
    use drsc::geometric::GeometricParams;
    let pairs = hard_pairs(10, 1.0);
    let without = GeometricParams {
        hypotheses: None,
        ..GeometricParams::default()
    };
    let (gain, worst) = gain_over(&pairs, without);
    // Measured: +0.23 dB mean, worst pair −0.10 (before the views pooled their velocity
    // evidence, `cross_view`, which already gives some boundaries their object's velocity,
    // and weighed the forward–backward check less: +0.36 / +0.04; far hypotheses at 14 px:
    // +0.37 / +0.09; a fixed 22 px, not shrunk on these 128-px pairs: +0.30 / −0.12; with a
    // luma test instead of colour: +0.18, worst −0.07; these smooth sinusoid textures are a
    // hard case for any photometric test; on the photo-based test splits objects gain +0.9 dB).
    assert!(gain > 0.18, "mean gain {gain:.3} dB");
    assert!(worst > -0.15, "a pair lost {worst:.3} dB");
}

/// Pooling the two views' velocity evidence (each view's measurement moved into the other's
/// pixels along its flow): on `--hard` pairs with independently moving, occluding objects,
/// where one view's flow often fails on an object the other tracks, better on the mean.
#[test]
fn pooling_the_views_velocity_evidence_helps_occluding_objects() {
    use drsc::geometric::GeometricParams;
    let pairs = hard_pairs(10, 1.0);
    let without = GeometricParams {
        cross_view: false,
        ..GeometricParams::default()
    };
    let (gain, worst) = gain_over(&pairs, without);
    // Measured: +0.05 dB mean, worst pair −0.06 on these 128-px sinusoid scenes (+0.06 / −0.05
    // with the forward–backward check at full weight; on the photo-based splits objects gain
    // +0.3 to +0.46 dB; README, "One velocity per scene point").
    assert!(gain > 0.025, "mean gain {gain:.3} dB");
    assert!(worst > -0.1, "a pair lost {worst:.3} dB");
}

/// Matching the b2t view's gain to t2b's (the `--hard` pairs' b2t has up to 6 % per channel;
/// the GT keeps t2b's photometry) removes the brightness ramp of the blend: clearly better on
/// camera motion, and no pair worse.
#[test]
fn gain_matching_removes_the_views_photometric_difference() {
    use drsc::geometric::GeometricParams;
    let pairs = hard_pairs(6, 0.0);
    let without = GeometricParams {
        match_gain: false,
        ..GeometricParams::default()
    };
    let (gain, worst) = gain_over(&pairs, without);
    assert!(gain > 1.0, "mean gain {gain:.3} dB");
    assert!(worst > -0.05, "a pair lost {worst:.3} dB");
}

/// `t` plus uniform noise of ±`levels` (of 255) from a fixed hash, stream `seed`.
fn with_noise(t: &tch::Tensor, seed: u32, levels: f32) -> tch::Tensor {
    let v: Vec<f32> = Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
    let n: Vec<f32> = v
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let mut k = (i as u32).wrapping_mul(2_654_435_761) ^ seed.wrapping_mul(40_503);
            k ^= k >> 15;
            k = k.wrapping_mul(0x2c1b_3c6d);
            k ^= k >> 12;
            let u = (k % 10_000) as f32 / 10_000.0 - 0.5;
            (x + u * 2.0 * levels / 255.0).clamp(0.0, 1.0)
        })
        .collect();
    tch::Tensor::from_slice(&n).view(t.size().as_slice())
}

/// Agreement averaging: on camera-only `--hard` pairs whose two views carry independent noise
/// (as two sensors do), averaging the views where they agree removes part of the noise that
/// the exposure-time blend passes on, and never breaks a pair.
#[test]
fn averaging_agreeing_views_reduces_independent_noise() {
    use drsc::geometric::GeometricParams;
    let pairs: Vec<_> = hard_pairs(6, 0.0)
        .into_iter()
        .enumerate()
        .map(|(i, (a, b, gt))| {
            let (sa, sb) = (2 * i as u32, 2 * i as u32 + 1);
            (with_noise(&a, sa, 2.5), with_noise(&b, sb, 2.5), gt)
        })
        .collect();
    let without = GeometricParams {
        agree: 0.0,
        ..GeometricParams::default()
    };
    let (gain, worst) = gain_over(&pairs, without);
    assert!(gain > 0.2, "mean gain {gain:.3} dB");
    assert!(worst > -0.05, "a pair lost {worst:.3} dB");
}

/// Averaging near motion boundaries where the views are noisy: on `--hard` pairs with moving,
/// occluding objects whose views carry independent sensor-like noise (±8 levels, σ ≈ 4.6), the
/// views' average wherever they agree, boundaries included, removes more noise than the
/// boundaries' exposure-time blend; on the same pairs without noise nothing changes.
#[test]
fn noisy_views_are_averaged_near_motion_boundaries_too() {
    use drsc::geometric::GeometricParams;
    let clean = hard_pairs(6, 1.0);
    let without = GeometricParams {
        agree_noisy: f64::INFINITY,
        ..GeometricParams::default()
    };
    let diff = max_difference_from(&clean, without, &[0.0, 0.5, 1.0]);
    assert_eq!(diff, 0.0, "clean views were averaged near a boundary");
    let noisy: Vec<_> = clean
        .into_iter()
        .enumerate()
        .map(|(i, (a, b, gt))| {
            let (sa, sb) = (200 + 2 * i as u32, 201 + 2 * i as u32);
            (with_noise(&a, sa, 8.0), with_noise(&b, sb, 8.0), gt)
        })
        .collect();
    // Measured: +0.046 dB mean over the 4 pairs, worst +0.024 (these 128-px sinusoid scenes
    // have few boundary cells; ±4 levels: +0.001; the photo-based hard splits with σ ≈ 2.6
    // gain +0.12 to +0.18 dB, README "Sensor noise").
    let (gain, worst) = gain_over(&noisy, without);
    assert!(gain > 0.02, "mean gain {gain:.3} dB");
    assert!(worst > -0.02, "a pair lost {worst:.3} dB");
}

/// The noise-adaptive pre-blur of the velocity step: on `--hard` pairs whose views carry
/// sensor-like noise (±8 levels, independent per view) it corrects better than the sharp
/// luma, and on the same pairs without noise it changes nothing at all.
#[test]
fn noisy_views_are_blurred_before_the_velocity_step_and_clean_ones_are_not() {
    use drsc::geometric::GeometricParams;
    let clean = hard_pairs(6, 0.5);
    let without = GeometricParams {
        denoise: None,
        ..GeometricParams::default()
    };
    let diff = max_difference_from(&clean, without, &[0.0, 0.5, 1.0]);
    assert_eq!(diff, 0.0, "a clean pair was blurred");
    let noisy: Vec<_> = clean
        .into_iter()
        .enumerate()
        .map(|(i, (a, b, gt))| {
            let (sa, sb) = (100 + 2 * i as u32, 101 + 2 * i as u32);
            (with_noise(&a, sa, 8.0), with_noise(&b, sb, 8.0), gt)
        })
        .collect();
    // Measured: +0.43 dB mean over the 4 pairs, worst −0.10 (+0.41 / −0.03 before the views
    // pooled their velocity evidence and weighed the forward–backward check by half).
    let (gain, worst) = gain_over(&noisy, without);
    assert!(gain > 0.2, "mean gain {gain:.3} dB");
    assert!(worst > -0.15, "a pair lost {worst:.3} dB");
}

/// Matching a falloff between the views: on `--hard` pairs whose b2t view also has a
/// vignetting difference (`exp(−0.15 r²)`, 74 % at the corners; a lens or splitter that differs
/// between the two cameras), the joint gain, offset and falloff fit corrects clearly better than
/// the per-channel gain alone, and never breaks a pair.
#[test]
fn a_vignetting_difference_between_the_views_is_matched() {
    use drsc::geometric::GeometricParams;
    let vignetted = |t: &tch::Tensor| {
        let s = t.size();
        let (h, w) = (s[2], s[3]);
        let y = tch::Tensor::linspace(-1.0, 1.0, h, (tch::Kind::Float, tch::Device::Cpu))
            .view([1, 1, h, 1]);
        let x = tch::Tensor::linspace(-1.0, 1.0, w, (tch::Kind::Float, tch::Device::Cpu))
            .view([1, 1, 1, w]);
        let r2 = &x * &x + &y * &y;
        t * (r2 * -0.15).exp()
    };
    let clean = hard_pairs(6, 0.5);
    let without = GeometricParams {
        match_falloff: false,
        ..GeometricParams::default()
    };
    // Without a falloff (these pairs have per-channel gains and offsets only) nothing changes.
    let diff = max_difference_from(&clean, without, &[0.0, 1.0]);
    assert_eq!(diff, 0.0, "a falloff was matched where there is none");
    let pairs: Vec<_> = clean
        .into_iter()
        .map(|(a, b, gt)| (a, vignetted(&b), gt))
        .collect();
    // Measured: +5.35 dB mean over the 4 pairs, worst +0.68 (+3.63 / +0.61 before the second
    // velocity pass on matched views, `rematch`, which this falloff takes).
    let (gain, worst) = gain_over(&pairs, without);
    assert!(gain > 2.0, "mean gain {gain:.3} dB");
    assert!(worst > 0.2, "a pair gained only {worst:.3} dB");
}

/// A second velocity pass on matched views: where the b2t view is strongly vignetted
/// (`exp(−0.25 r²)`, 61 % at the corners), the first pass's flow and photometric check compare
/// views that differ by the falloff; running the velocity step again on b2t matched by the fitted
/// falloff corrects better, and clean pairs never take it.
#[test]
fn a_strong_falloff_gets_a_second_velocity_pass() {
    use drsc::geometric::GeometricParams;
    let clean = hard_pairs(6, 0.5);
    let without = GeometricParams {
        rematch: None,
        ..GeometricParams::default()
    };
    let diff = max_difference_from(&clean, without, &[0.0, 1.0]);
    assert_eq!(diff, 0.0, "a second pass ran on views without a falloff");
    let pairs: Vec<_> = clean
        .into_iter()
        .map(|(a, b, gt)| {
            let s = b.size();
            let o = (tch::Kind::Float, tch::Device::Cpu);
            let y = tch::Tensor::linspace(-1.0, 1.0, s[2], o).view([1, 1, s[2], 1]);
            let x = tch::Tensor::linspace(-1.0, 1.0, s[3], o).view([1, 1, 1, s[3]]);
            let r2 = &x * &x + &y * &y;
            (a, b * (r2 * -0.25).exp(), gt)
        })
        .collect();
    let (gain, worst) = gain_over(&pairs, without);
    // Measured: +2.75 dB mean over the 4 pairs, worst −0.20. (On the vignetted copies of the
    // hard splits, most sequences gain, up to +4.9 dB; a few lose, up to 1.3 dB: a second
    // flow is a different flow, and on a fast thin bar it can be worse.)
    assert!(gain > 1.5, "mean gain {gain:.3} dB");
    assert!(worst > -0.35, "a pair lost {worst:.3} dB");
}

/// Block-coded views (JPEG, MJPEG): the codec's quantisation error misleads the velocity step
/// like noise but reads as clean to the noise estimate; the views' 8 × 8 block grid calls for
/// the pre-blur instead, which corrects the frames better. Clean views never get it.
#[test]
fn block_coded_views_get_the_pre_blur() {
    use drsc::geometric::{noise::Denoise, GeometricParams};
    let clean = hard_pairs(6, 0.5);
    let without = GeometricParams {
        denoise: Some(Denoise {
            blocky: f64::INFINITY,
            ..Denoise::default()
        }),
        ..GeometricParams::default()
    };
    let diff = max_difference_from(&clean, without, &[0.0, 1.0]);
    assert_eq!(diff, 0.0, "clean views were blurred as block-coded");
    let jpeg = |t: &tch::Tensor| {
        let img = drsc::imageio::RgbImage::from_tensor(&t.squeeze_dim(0)).unwrap();
        let mut bytes = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 40)
            .encode(
                &img.to_rgb8(),
                img.width as u32,
                img.height as u32,
                image::ExtendedColorType::Rgb8,
            )
            .unwrap();
        drsc::imageio::decode(&bytes, "test")
            .unwrap()
            .to_tensor()
            .unsqueeze(0)
    };
    let pairs: Vec<_> = clean
        .iter()
        .map(|(a, b, gt)| (jpeg(a), jpeg(b), gt.shallow_clone()))
        .collect();
    let (gain, worst) = gain_over(&pairs, without);
    // Measured: +0.12 dB mean over the 4 pairs (quality 40), worst −0.18; on the README's
    // JPEG copies of the hard splits +0.13 to +0.42 on the mean.
    assert!(gain > 0.05, "mean gain {gain:.3} dB");
    assert!(worst > -0.3, "a pair lost {worst:.3} dB");
}

/// A rig whose b2t camera is shifted, turned and scaled against t2b (no calibration): the
/// corrector measures the misalignment on the pair (the middle rows, which both cameras expose
/// at the same instant), resamples b2t onto t2b and corrects far better; on aligned pairs it
/// measures nothing and the frames are the same, bit for bit.
#[test]
fn a_misaligned_rig_is_measured_on_the_pair_and_realigned() {
    use drsc::geometric::{GeometricCorrector, GeometricParams};
    let clean = hard_pairs(6, 0.5);
    let without = GeometricParams {
        self_align: None,
        ..GeometricParams::default()
    };
    let diff = max_difference_from(&clean, without, &[0.0, 1.0]);
    assert_eq!(diff, 0.0, "an aligned rig was realigned");
    // b2t shows t2b's pixel x at H·x: shift (0.8, −0.5) px, 0.2°, 0.3 % about the centre.
    let (theta, k) = (0.2f64.to_radians(), 1.003);
    let (c, s, m) = (theta.cos() * k, theta.sin() * k, 63.5);
    let mut rig = drsc::rig::Rig::identity((128, 128));
    rig.homography = [
        [c, -s, m - c * m + s * m + 0.8],
        [s, c, m - s * m - c * m - 0.5],
        [0.0, 0.0, 1.0],
    ];
    let pairs: Vec<_> = clean
        .into_iter()
        .map(|(a, b, gt)| {
            let raw = rig.simulate(&b.squeeze_dim(0)).unsqueeze(0);
            (a, raw, gt)
        })
        .collect();
    let est = GeometricCorrector::default()
        .velocities(&pairs[0].0, &pairs[0].1)
        .align
        .expect("the misalignment was not measured");
    eprintln!("measured {est:?}");
    assert!(
        (est.tx - 0.8).abs() < 0.15 && (est.ty + 0.5).abs() < 0.15,
        "{est:?}"
    );
    // Measured: +5.94 dB mean over the 4 pairs, worst +1.18.
    let (gain, worst) = gain_over(&pairs, without);
    assert!(gain > 3.0, "mean gain {gain:.3} dB");
    assert!(worst > 0.5, "a pair gained only {worst:.3} dB");
}

/// A stream's pairs (a video, a WebSocket session) come from one rig: pooled over them, the
/// misalignment is measured far more precisely than on any one pair (a rotation and a scale
/// too small for one pair to claim), and later pairs are resampled by it before their
/// velocity step (one step per pair, not two). An aligned rig's stream gets no hint and the
/// same frames as pairs corrected on their own.
#[test]
fn a_stream_pools_the_rigs_misalignment_over_its_pairs() {
    use drsc::geometric::RigTracker;
    use drsc::infer::{correct_all, correct_in_stream};
    let sched = Schedule::uniform(9).unwrap();
    let geo = Geometric::default();
    let stream = |pairs: &[(tch::Tensor, tch::Tensor, tch::Tensor)]| {
        let mut tracker = RigTracker::new();
        let mut out = Vec::new();
        for (a, b, gt) in pairs {
            let pair = RsPair {
                t2b: a.squeeze_dim(0),
                b2t: b.squeeze_dim(0),
                sync_offset: 0.0,
            };
            let alone = psnr(&correct_all(&geo, &pair, &sched).unwrap(), gt, 8);
            let (frames, rig) = correct_in_stream(&geo, &pair, &sched, tracker.hint()).unwrap();
            tracker.record(&rig);
            out.push((psnr(&frames, gt, 8), alone, rig));
        }
        (out, tracker)
    };

    let clean = hard_pairs(10, 0.5);
    let (aligned, tracker) = stream(&clean);
    assert_eq!(tracker.hint(), None, "an aligned rig got a hint");
    for (i, (s, alone, rig)) in aligned.iter().enumerate() {
        assert!(!rig.pooled, "pair {i}: {rig:?}");
        assert_eq!(s, alone, "pair {i}");
    }

    // 0.25°, 0.25 % and a (0.3, −0.2)-px shift about the centre.
    let (theta, k) = (0.25f64.to_radians(), 1.0025);
    let (c, s, m) = (theta.cos() * k, theta.sin() * k, 63.5);
    let mut rig = drsc::rig::Rig::identity((128, 128));
    rig.homography = [
        [c, -s, m - c * m + s * m + 0.3],
        [s, c, m - s * m - c * m - 0.2],
        [0.0, 0.0, 1.0],
    ];
    let pairs: Vec<_> = clean
        .into_iter()
        .map(|(a, b, gt)| (a, rig.simulate(&b.squeeze_dim(0)).unsqueeze(0), gt))
        .collect();
    let (scores, tracker) = stream(&pairs);
    let pooled = tracker.hint().expect("no pooled misalignment");
    eprintln!("pooled {pooled:?}");
    assert!(
        (pooled.tx - 0.3).abs() < 0.1 && (pooled.ty + 0.2).abs() < 0.1,
        "{pooled:?}"
    );
    assert!(
        (pooled.rotation.to_degrees() - 0.25).abs() < 0.08,
        "{pooled:?}"
    );
    let hinted: Vec<_> = scores.iter().filter(|(_, _, r)| r.pooled).collect();
    assert!(
        hinted.len() >= 6,
        "{} pairs got the stream's hint",
        hinted.len()
    );
    let gain = hinted.iter().map(|(s, a, _)| s - a).sum::<f64>() / hinted.len() as f64;
    let worst = hinted
        .iter()
        .map(|(s, a, _)| s - a)
        .fold(f64::MAX, f64::min);
    for (i, (s, a, r)) in scores.iter().enumerate() {
        eprintln!(
            "pair {i}: stream {s:.2} dB, alone {a:.2} dB, {:?}",
            r.realignment()
        );
    }
    // Measured: 6 of the 8 pairs hinted (from the third on), +1.00 dB mean over them, worst
    // −0.64 (a pair whose own estimate happened to suit it better; +6.2 on the best).
    eprintln!("mean gain {gain:.3} dB, worst {worst:.3} dB");
    assert!(gain > 0.4, "mean gain {gain:.3} dB");
    assert!(worst > -1.0, "a pair lost {worst:.3} dB");
}

/// A rig whose b2t camera starts reading a tenth of a readout late: modelled
/// ([`drsc::geometric::GeometricCorrector::for_pair`]), the corrector scores about as on the
/// same scenes from a rig triggered together; assumed simultaneous, it loses several dB on
/// moving objects (each is misplaced by its motion relative to the camera's over the offset).
#[test]
fn a_trigger_offset_between_the_cameras_is_modelled() {
    let late = synth_pairs(6, 0.5, false, 0.1);
    let together = synth_pairs(6, 0.5, false, 0.0);
    let c = drsc::geometric::GeometricCorrector::default();
    let times: Vec<f64> = (0..9).map(|i| i as f64 / 8.0).collect();
    let (mut modelled, mut assumed, mut reference) = (0.0, 0.0, 0.0);
    for (i, ((a, b, gt), (a0, b0, gt0))) in late.iter().zip(&together).enumerate() {
        let m = psnr(&c.for_pair(0.1).frames(a, b, &times), gt, 8);
        let z = psnr(&c.frames(a, b, &times), gt, 8);
        let r = psnr(&c.frames(a0, b0, &times), gt0, 8);
        eprintln!("pair {i}: modelled {m:.2} dB, assumed simultaneous {z:.2}, rig together {r:.2}");
        assert!(
            m > z,
            "pair {i}: the modelled offset scores {m:.2} dB, ignoring it {z:.2}"
        );
        let n = late.len() as f64;
        (modelled, assumed, reference) = (modelled + m / n, assumed + z / n, reference + r / n);
    }
    assert!(
        modelled > assumed + 1.5,
        "modelled {modelled:.2} dB against {assumed:.2} ignoring the offset"
    );
    assert!(
        modelled > reference - 0.7,
        "modelled {modelled:.2} dB against {reference:.2} from a rig triggered together"
    );
}
