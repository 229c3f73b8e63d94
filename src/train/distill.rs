//! Stage 2, self-distillation (SELFDRSC.md §7; `model_srsc_rsflow_multi_distillv2.py`): a teacher
//! (the stage-1 model, frozen when the momentum `c = 1`) sees the full patch, the student its
//! central crop, and the student's three frames are pulled towards the teacher's crop.

use super::objective::{Batch, Objective, StepTrace};
use crate::net::Drsc;
use tch::{nn, Tensor};

/// The teacher's frames on the full patch, cropped to the student's view: `[B, 9, H−2p, W−2p]`,
/// without gradient.
pub fn teacher_targets(teacher: &Drsc, full: &Batch, p: i64) -> Tensor {
    tch::no_grad(|| {
        let gs = teacher.forward(&full.x, &full.enc).gs;
        let s = gs.size();
        gs.narrow(2, p, s[2] - 2 * p).narrow(3, p, s[3] - 2 * p)
    })
}

/// One stage-2 objective: the student runs on `full.crop(p)` with the cropped full-frame maps,
/// BDWarping compares with the cropped inputs, and the distillation terms with the teacher.
pub fn step(obj: &Objective, student: &Drsc, teacher: &Drsc, full: &Batch, p: i64) -> StepTrace {
    let target = teacher_targets(teacher, full, p);
    obj.step(student, &full.crop(p), Some(&target))
}

/// Momentum update of the teacher, `θ_E ← c·θ_E + (1 − c)·θ_G` (the official `update_E`).
/// `c = 1` keeps it frozen (the published setting); `c = 0` copies the student.
pub fn momentum_update(teacher: &nn::VarStore, student: &nn::VarStore, c: f64) {
    if c >= 1.0 {
        return;
    }
    let sv = student.variables();
    tch::no_grad(|| {
        for (name, mut t) in teacher.variables() {
            if let Some(s) = sv.get(&name) {
                let new = &t * c + s * (1.0 - c);
                t.copy_(&new);
            }
        }
    });
}
