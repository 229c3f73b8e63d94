//! `drsc calibrate`: a rig file from pairs of a static scene.

use crate::imageio;
use crate::rig::estimate;
use crate::{Error, Result};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// t2b image(s) of a static scene (repeat the flag for several pairs).
    #[arg(long, required = true)]
    pub t2b: Vec<PathBuf>,
    /// The b2t image(s), in the same order, as the b2t camera records them (unflipped).
    #[arg(long, required = true)]
    pub b2t: Vec<PathBuf>,
    /// Output rig file.
    #[arg(long, default_value = "rig.json")]
    pub out: PathBuf,
}

pub fn run(a: CalibrateArgs) -> Result<()> {
    if a.t2b.len() != a.b2t.len() {
        return Err(Error::InvalidArgument(format!(
            "{} --t2b images but {} --b2t images: give them in pairs",
            a.t2b.len(),
            a.b2t.len()
        )));
    }
    let mut pairs = Vec::new();
    for (t, b) in a.t2b.iter().zip(&a.b2t) {
        let (ti, bi) = (imageio::read(t)?, imageio::read(b)?);
        if (ti.width, ti.height) != (bi.width, bi.height) {
            return Err(Error::InvalidImage(format!(
                "{} is {}x{} but {} is {}x{}",
                t.display(),
                ti.width,
                ti.height,
                b.display(),
                bi.width,
                bi.height
            )));
        }
        pairs.push((ti.to_tensor(), bi.to_tensor()));
    }
    let cal = estimate(&pairs)?;
    cal.rig.save(&a.out)?;
    let m = cal.rig.homography;
    println!(
        "wrote {}: orientation {:?}, homography [{:.5} {:.5} {:.3}; {:.5} {:.5} {:.3}; {:.2e} {:.2e} 1], \
         gain {:.3?}, offset {:.3?}; residual misalignment {:.3} px, photometric RMSE {:.2} (8-bit)",
        a.out.display(),
        cal.rig.orientation,
        m[0][0],
        m[0][1],
        m[0][2],
        m[1][0],
        m[1][1],
        m[1][2],
        m[2][0],
        m[2][1],
        cal.rig.gain,
        cal.rig.offset,
        cal.residual_px,
        cal.photometric_rmse
    );
    for w in &cal.warnings {
        tracing::warn!("{w}");
        eprintln!("drsc calibrate: warning: {w}");
    }
    Ok(())
}
