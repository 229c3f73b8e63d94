//! The training-free geometric corrector on analytic scenes with exact ground truth.

use crate::common::scene::{psnr, Scene};
use drsc::infer::{Correct, Geometric, RsPair, Schedule};

fn gains(scene: &Scene) -> (f64, f64) {
    let pair = RsPair {
        t2b: scene.t2b(),
        b2t: scene.b2t(),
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
