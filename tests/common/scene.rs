//! Analytic dual reversed RS scenes with exact GS ground truth (smooth sinusoidal texture under
//! an affine motion `p(t) = p0 + t·(v + A(p0 − c))`, as the fixtures' generator does).

use tch::{Device, Kind, Tensor};

/// A scene: texture seed, motion, size.
pub struct Scene {
    pub h: i64,
    pub w: i64,
    pub v: (f64, f64),
    pub a: [[f64; 2]; 2],
    pub seed: u64,
}

impl Scene {
    fn texture(&self, x: &Tensor, y: &Tensor) -> Tensor {
        // 3 channels x 6 sinusoids with deterministic pseudo-random parameters.
        let mut s = self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut chans = Vec::new();
        for _ in 0..3 {
            let mut acc = Tensor::zeros_like(x);
            let mut total = 0.0;
            for _ in 0..6 {
                let amp = 0.3 + rnd();
                let fx = (rnd() - 0.5) * 0.16;
                let fy = (rnd() - 0.5) * 0.16;
                let ph = rnd() * std::f64::consts::TAU;
                acc += ((x * (std::f64::consts::TAU * fx) + y * (std::f64::consts::TAU * fy)) + ph)
                    .sin()
                    * amp;
                total += amp;
            }
            chans.push(acc / total * 0.32 + 0.5);
        }
        Tensor::stack(&chans, 0).clamp(0.0, 1.0)
    }

    /// The image where pixel `(x, y)` shows the scene at time `t(y)` (`t`: `[H]`), `[3, H, W]`.
    fn render_rows(&self, t: &Tensor) -> Tensor {
        let opts = (Kind::Double, Device::Cpu);
        let xs = Tensor::arange(self.w, opts)
            .view([1, self.w])
            .expand([self.h, self.w], false);
        let ys = Tensor::arange(self.h, opts)
            .view([self.h, 1])
            .expand([self.h, self.w], false);
        let t = t.to_kind(Kind::Double).view([self.h, 1]);
        let (cx, cy) = ((self.w - 1) as f64 / 2.0, (self.h - 1) as f64 / 2.0);
        let [[a, b], [c, d]] = self.a;
        // (I + tA) p0 = p − t v + t A c
        let rx = &xs - &t * self.v.0 + &t * (a * cx + b * cy);
        let ry = &ys - &t * self.v.1 + &t * (c * cx + d * cy);
        let m00 = &t * a + 1.0;
        let m01 = &t * b;
        let m10 = &t * c;
        let m11 = &t * d + 1.0;
        let det = &m00 * &m11 - &m01 * &m10;
        let x0 = (&m11 * &rx - &m01 * &ry) / &det;
        let y0 = (-&m10 * &rx + &m00 * &ry) / &det;
        self.texture(&x0, &y0).to_kind(Kind::Float)
    }

    /// The GS frame at time `t`, `[3, H, W]` RGB.
    pub fn gs(&self, t: f64) -> Tensor {
        self.render_rows(&Tensor::full([self.h], t, (Kind::Double, Device::Cpu)))
    }

    /// The t2b RS image (row y at y/(H−1)).
    pub fn t2b(&self) -> Tensor {
        self.render_rows(
            &(Tensor::arange(self.h, (Kind::Double, Device::Cpu)) / (self.h - 1) as f64),
        )
    }

    /// The b2t RS image (row y at 1 − y/(H−1)).
    pub fn b2t(&self) -> Tensor {
        self.render_rows(
            &(-(Tensor::arange(self.h, (Kind::Double, Device::Cpu)) / (self.h - 1) as f64) + 1.0),
        )
    }
}

/// PSNR of `[.., H, W]` images in [0, 1] with a `border`-pixel crop.
pub fn psnr(a: &Tensor, b: &Tensor, border: i64) -> f64 {
    let s = a.size();
    let n = s.len();
    let (h, w) = (s[n - 2], s[n - 1]);
    let crop = |t: &Tensor| {
        t.narrow(n as i64 - 2, border, h - 2 * border)
            .narrow(n as i64 - 1, border, w - 2 * border)
    };
    let mse = f64::try_from((crop(a) - crop(b)).square().mean(Kind::Double)).unwrap();
    10.0 * (1.0 / mse.max(1e-12)).log10()
}

/// Writes `n` still frames of analytic scenes (200 × 200, seeds `seed`, `seed + 1`, …) into
/// `dir` as `p{i}.png`: photos for `drsc synth`.
pub fn write_scene_photos(dir: &std::path::Path, n: u64, seed: u64) {
    std::fs::create_dir_all(dir).unwrap();
    for i in 0..n {
        let s = Scene {
            h: 200,
            w: 200,
            v: (0.0, 0.0),
            a: [[0.0, 0.0], [0.0, 0.0]],
            seed: seed + i,
        };
        let img = drsc::imageio::RgbImage::from_tensor(&s.gs(0.0)).unwrap();
        drsc::imageio::write_png(&img, &dir.join(format!("p{i}.png"))).unwrap();
    }
}
