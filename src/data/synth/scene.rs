//! The scene model of the photo synthesis: a camera moving over a photo and sprites moving
//! on top, as functions of time τ (one readout lasts 1), rendered at any per-pixel time map.

use rand::Rng;
use std::f64::consts::PI;
use tch::{Device, Kind, Tensor};

/// The motion of one sequence: the camera and the sprites, as functions of time τ (one readout
/// lasts 1).
#[derive(Debug, Clone)]
pub(crate) struct Camera {
    /// Photo coordinates of the output centre at τ = 0.
    pub(crate) centre: (f64, f64),
    /// Photo pixels per output pixel at τ = 0.
    pub(crate) scale: f64,
    pub(crate) base_angle: f64,
    /// Pan velocity (photo px per unit τ) and its oscillation (amplitude, period, phase).
    pub(crate) vel: (f64, f64),
    pub(crate) wobble: (f64, f64, f64, f64),
    /// Angular velocity and zoom rate (log-scale per unit τ), each with an oscillation.
    pub(crate) omega: f64,
    pub(crate) omega_wobble: (f64, f64, f64),
    pub(crate) zoom: f64,
    /// Oscillation of the zoom rate (amplitude of the log-zoom, period, phase).
    pub(crate) zoom_wobble: (f64, f64, f64),
}

/// How hard a scene's motion is (`drsc synth --hard` raises every knob).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Hardness {
    /// Largest object displacement per readout (px); the camera's is `max_motion`.
    pub object_motion: f64,
    /// Most moving objects per scene.
    pub max_objects: usize,
    /// Share of objects that are thin bars (poles, wires) rather than ellipses.
    pub thin: f64,
    /// Share of the rotation and zoom budget that oscillates, and the shortest period of the
    /// oscillation (readouts): short periods change the motion within one readout.
    pub wobble: f64,
    pub min_period: f64,
    /// Largest per-channel gain difference of the b2t view (a splitter that is not 50/50),
    /// applied to the b2t RS image only (the GT keeps t2b's photometry).
    pub view_gain: f64,
}

impl Hardness {
    /// The original distribution with camera motion up to `max_motion` px per readout.
    pub fn standard(max_motion: f64) -> Self {
        Self {
            object_motion: max_motion,
            max_objects: 3,
            thin: 0.0,
            wobble: 0.5,
            min_period: 2.0,
            view_gain: 0.0,
        }
    }

    /// Harder scenes, closer to real rigs: objects three times faster than the camera bound,
    /// up to five of them, a third thin, rotation and zoom that change within the readout, and
    /// up to 6 % gain difference between the views.
    pub fn hard(max_motion: f64) -> Self {
        Self {
            object_motion: 3.0 * max_motion,
            max_objects: 5,
            thin: 0.35,
            wobble: 0.9,
            min_period: 1.0,
            view_gain: 0.06,
        }
    }
}

#[derive(Debug)]
pub(crate) struct Sprite {
    /// `[3, hs, ws]` BGR texture.
    pub(crate) tex: Tensor,
    /// Half axes of the ellipse in texture pixels.
    pub(crate) axes: (f64, f64),
    pub(crate) pos: (f64, f64),
    pub(crate) vel: (f64, f64),
    pub(crate) angle: f64,
    pub(crate) omega: f64,
    /// Output pixels per texture pixel.
    pub(crate) scale: f64,
}

pub(crate) fn osc(a: f64, period: f64, phase: f64, t: &Tensor) -> Tensor {
    (t * (2.0 * PI / period) + phase).sin() * a
}

impl Camera {
    /// `(angle, log-zoom, dx, dy)` at times `t` (photo px), each shaped like `t`.
    pub(crate) fn pose(&self, t: &Tensor) -> (Tensor, Tensor, Tensor, Tensor) {
        let ang = t * self.omega
            + self.base_angle
            + osc(
                self.omega_wobble.0,
                self.omega_wobble.1,
                self.omega_wobble.2,
                t,
            );
        let z = t * self.zoom
            + osc(
                self.zoom_wobble.0,
                self.zoom_wobble.1,
                self.zoom_wobble.2,
                t,
            );
        let (a, p, ph, ph2) = self.wobble;
        let dx = t * self.vel.0 + osc(a, p, ph, t);
        let dy = t * self.vel.1 + osc(a, p, ph2, t);
        (ang, z, dx, dy)
    }

    /// Photo coordinates of output pixels `(x, y)` at times `t` (all the same shape).
    pub(crate) fn to_photo(
        &self,
        x: &Tensor,
        y: &Tensor,
        t: &Tensor,
        out: (f64, f64),
    ) -> (Tensor, Tensor) {
        let (ang, z, dx, dy) = self.pose(t);
        let s = z.exp() * self.scale;
        let (c, sn) = (ang.cos(), ang.sin());
        let (ux, uy) = (x - out.0, y - out.1);
        let qx = &s * (&c * &ux - &sn * &uy) + self.centre.0 + dx;
        let qy = &s * (&sn * &ux + &c * &uy) + self.centre.1 + dy;
        (qx, qy)
    }

    /// Output coordinates of photo points `(qx, qy)` at times `t` (inverse of `to_photo`).
    pub(crate) fn to_output(
        &self,
        qx: &Tensor,
        qy: &Tensor,
        t: &Tensor,
        out: (f64, f64),
    ) -> (Tensor, Tensor) {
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
    pub(crate) fn to_local(&self, x: &Tensor, y: &Tensor, t: &Tensor) -> (Tensor, Tensor) {
        let px = t * self.vel.0 + self.pos.0;
        let py = t * self.vel.1 + self.pos.1;
        let a = t * self.omega + self.angle;
        let (c, s) = (a.cos(), a.sin());
        let (ux, uy) = ((x - px) / self.scale, (y - py) / self.scale);
        (&c * &ux + &s * &uy, -&s * &ux + &c * &uy)
    }

    pub(crate) fn to_output(&self, lx: &Tensor, ly: &Tensor, t: &Tensor) -> (Tensor, Tensor) {
        let px = t * self.vel.0 + self.pos.0;
        let py = t * self.vel.1 + self.pos.1;
        let a = t * self.omega + self.angle;
        let (c, s) = (a.cos(), a.sin());
        let x = (&c * lx - &s * ly) * self.scale + px;
        let y = (&s * lx + &c * ly) * self.scale + py;
        (x, y)
    }

    /// Soft coverage in [0, 1] (about one output pixel of anti-aliasing).
    pub(crate) fn coverage(&self, lx: &Tensor, ly: &Tensor) -> Tensor {
        let r = ((lx / self.axes.0).square() + (ly / self.axes.1).square()).sqrt();
        let dist: Tensor = (1.0 - r) * (self.axes.0.min(self.axes.1) * self.scale);
        (dist + 0.5).clamp(0.0, 1.0)
    }
}

/// Bilinear sampling of `tex` `[3, h, w]` at pixel coordinates `(qx, qy)` `[H, W]`
/// (reflection outside).
pub(crate) fn sample(tex: &Tensor, qx: &Tensor, qy: &Tensor) -> Tensor {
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
pub(crate) struct Scene {
    pub(crate) photo: Tensor,
    pub(crate) cam: Camera,
    pub(crate) sprites: Vec<Sprite>,
    pub(crate) h: usize,
    pub(crate) w: usize,
}

impl Scene {
    pub(crate) fn grid(&self) -> (Tensor, Tensor) {
        let (h, w) = (self.h as i64, self.w as i64);
        let o = (Kind::Double, Device::Cpu);
        let x = Tensor::arange(w, o).view([1, w]).expand([h, w], true);
        let y = Tensor::arange(h, o).view([h, 1]).expand([h, w], true);
        (x, y)
    }

    pub(crate) fn centre(&self) -> (f64, f64) {
        ((self.w as f64 - 1.0) / 2.0, (self.h as f64 - 1.0) / 2.0)
    }

    /// Renders with per-pixel times `t` `[H, W]` → `[3, H, W]` BGR.
    pub(crate) fn render(&self, t: &Tensor) -> Tensor {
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
    pub(crate) fn flow(&self, ta: f64, tb: f64) -> Tensor {
        let full = |t: f64| {
            Tensor::full(
                [self.h as i64, self.w as i64],
                t,
                (Kind::Double, Device::Cpu),
            )
        };
        self.flow_between(&full(ta), &full(tb)).to_kind(Kind::Float)
    }

    /// Exact displacement `[2, H, W]` (f64) of the surface that each pixel shows at its own time
    /// `ta` `[H, W]` to where that surface is at time `tb` `[H, W]` (per pixel, so `ta` may be an
    /// RS image's row times).
    fn flow_between(&self, ta: &Tensor, tb: &Tensor) -> Tensor {
        let (x, y) = self.grid();
        let c = self.centre();
        let (qx, qy) = self.cam.to_photo(&x, &y, ta, c);
        let (mut bx, mut by) = self.cam.to_output(&qx, &qy, tb, c);
        for sp in &self.sprites {
            let (lx, ly) = sp.to_local(&x, &y, ta);
            let on = sp.coverage(&lx, &ly).ge(0.5);
            let (sx, sy) = sp.to_output(&lx, &ly, tb);
            bx = sx.where_self(&on, &bx);
            by = sy.where_self(&on, &by);
        }
        Tensor::stack(&[bx - &x, by - &y], 0)
    }

    /// Exact displacement `[2, H, W]` of the surface each pixel of an RS image (row times
    /// `times`) shows, from its row time to time `t` (output pixels).
    pub(crate) fn rs_displacement(&self, times: &Tensor, t: f64) -> Tensor {
        self.flow_between(times, &times.full_like(t))
            .to_kind(Kind::Float)
    }

    /// Exact velocity `[2, H, W]` of an RS image (row times `times`, from [`rs_times`] of the
    /// pair starting at `t0`): for each pixel, the displacement over the pair's readout of the
    /// surface it shows, from where that surface is at `t0` to where it is at `t0 + 1` (output
    /// pixels per readout). This is the geometric corrector's velocity (per view, in the view's
    /// coordinates; constant over the readout), measured on the secant of the true motion.
    pub(crate) fn rs_velocity(&self, times: &Tensor, t0: f64) -> Tensor {
        let at = |t: f64| times.full_like(t);
        (self.flow_between(times, &at(t0 + 1.0)) - self.flow_between(times, &at(t0)))
            .to_kind(Kind::Float)
    }
}

/// Draws a scene's motion for output size `(h, w)` over `span` units of time, bounded so that no
/// pixel moves more than `max_motion` output pixels during one unit (one readout).
pub(crate) fn random_scene(
    photo: Tensor,
    sprite_src: &[Tensor],
    (h, w): (usize, usize),
    max_motion: f64,
    span: f64,
    hard: &Hardness,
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
    let hi_period = hard.min_period.max(0.1) * 3.0;
    let rot_wob = rng.gen_range(0.0..hard.wobble.max(1e-6));
    let rot_period = rng.gen_range(hard.min_period..hi_period);
    let zoom = shares[2] / radius * if rng.gen() { 1.0 } else { -1.0 };
    // The standard distribution keeps its constant zoom rate (and its random stream).
    let zoom_wobble = if hard.wobble > 0.5 {
        let f = rng.gen_range(0.0..hard.wobble);
        let period = rng.gen_range(hard.min_period..hi_period);
        (
            f * zoom.abs() * period / (2.0 * PI),
            period,
            rng.gen_range(0.0..2.0 * PI),
        )
    } else {
        (0.0, 1.0, 0.0)
    };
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
        zoom_wobble,
    };
    let n_sprites = if sprite_src.is_empty() {
        0
    } else {
        rng.gen_range(1..=hard.max_objects.max(1))
    };
    let mut sprites = Vec::new();
    for _ in 0..n_sprites {
        let src = &sprite_src[rng.gen_range(0..sprite_src.len())];
        let ss = src.size();
        let thin = hard.thin > 0.0 && rng.gen_bool(hard.thin.clamp(0.0, 1.0));
        let side = (hf.min(wf) * rng.gen_range(0.18..0.4)).round().max(8.0);
        let (sh, sw) = if thin {
            // A bar: long, 3–8 % of the frame wide, upright or lying.
            let long = (hf.min(wf) * rng.gen_range(0.4..0.8)).round().max(8.0) as i64;
            let narrow = (hf.min(wf) * rng.gen_range(0.03..0.08)).round().max(3.0) as i64;
            if rng.gen() {
                (long, narrow)
            } else {
                (narrow, long)
            }
        } else {
            (side as i64, (side * rng.gen_range(0.7..1.4)).round() as i64)
        };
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
        let speed = hard.object_motion * rng.gen_range(0.3..1.0);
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
pub(crate) fn rs_times(h: usize, w: usize, t0: f64, reverse: bool) -> Tensor {
    let hl = h as i64;
    let r = Tensor::arange(hl, (Kind::Double, Device::Cpu)) / (h as f64 - 1.0);
    let r = if reverse { 1.0 - r } else { r };
    (r + t0).view([hl, 1]).expand([hl, w as i64], true)
}
