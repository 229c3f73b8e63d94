//! `drsc synth`: synthetic dual reversed RS data with exact GT, in the RS-GOPRO layout.

use crate::data::synth::{
    list_images, synth_from_images, synth_from_video, SynthConfig, VideoSynthConfig,
};
use crate::data::synth_video::{synth_video, SynthVideoConfig};
use crate::{Error, Result};
use indicatif::ProgressBar;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Folder of photos (PNG, JPEG, TIFF, BMP, WebP; searched recursively) to render scenes from.
    #[arg(long, required_unless_present_any = ["video", "video_out"], conflicts_with_all = ["video", "video_out"])]
    pub images: Option<PathBuf>,
    /// Instead: a high-fps GS video, as a folder of frames or a folder of such folders (one per
    /// sequence); uses the original row-averaging synthesis.
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// Instead: render a synthetic dual RS *video* pair with GT into --out (`t2b.mkv`,
    /// `b2t.mkv`, `gt.mkv` = the GS frames at mid-readout, `scene.json`), from a procedural
    /// texture (no photos needed). Uses --size, --max-motion (px per readout), --seed.
    #[arg(long, conflicts_with = "video")]
    pub video_out: bool,
    /// Video out: number of frames (pairs).
    #[arg(long, default_value_t = 48)]
    pub video_frames: usize,
    /// Video out: frame rate.
    #[arg(long, default_value_t = 24.0)]
    pub video_fps: f64,
    /// Video out: readout time as a share of the frame period, in (0, 1].
    #[arg(long, default_value_t = 0.5)]
    pub readout_fraction: f64,
    /// Video out: codec (ffv1 lossless by default; h264 for small files).
    #[arg(long, value_enum, default_value = "ffv1")]
    pub codec: crate::video::Codec,
    /// Video out: H.264 quality.
    #[arg(long, default_value_t = 18)]
    pub crf: u8,
    /// Output root (train/, valid/, test/ are created below it).
    #[arg(long)]
    pub out: PathBuf,
    /// Sequences in total (split 80/10/10).
    #[arg(long, default_value_t = 10)]
    pub sequences: usize,
    /// RS pairs per sequence.
    #[arg(long, default_value_t = 8)]
    pub pairs_per_seq: usize,
    /// Frame size as HxW.
    #[arg(long, default_value = "256x256")]
    pub size: String,
    /// Largest displacement of any pixel during one readout, in pixels.
    #[arg(long, default_value_t = 16.0)]
    pub max_motion: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Do not write the exact GS→GS flows and RS-view velocities (FL/).
    #[arg(long)]
    pub no_flows: bool,
    /// Also write each RS pixel's exact displacement to each of the 9 GT times
    /// (`FL/%08d_disp_{t2b,b2t}_{k}.flo`, 18 flows per pair: large), for motion ceilings
    /// (`examples/motion_ceiling.rs`).
    #[arg(long, conflicts_with = "no_flows")]
    pub displacements: bool,
    /// Share of sequences (in every split) with independently moving, occluding objects; the
    /// others move the camera only. `drsc eval` reports the two groups separately.
    #[arg(long, default_value_t = 1.0)]
    pub objects: f64,
    /// Harder scenes, closer to real rigs: objects up to 3× --max-motion, up to 5 of them (a
    /// third thin bars), rotation and zoom that change within the readout, and up to 6 % gain
    /// difference between the two views (the GT keeps t2b's photometry).
    #[arg(long)]
    pub hard: bool,
    /// Sub-frame trigger offset of the simulated rig, in readouts: the b2t camera starts
    /// reading this long after t2b (negative: before); `drsc correct --sync-offset` takes the
    /// same value.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub sync_offset: f64,
    /// Video: source framerate.
    #[arg(long, default_value_t = 15360.0)]
    pub src_fps: f64,
    /// Video: RS framerate.
    #[arg(long, default_value_t = 24.0)]
    pub dst_fps: f64,
    /// Video: row exposure S in source frames.
    #[arg(long, default_value_t = 10)]
    pub row_syn: usize,
    /// Video: row readout gap G in source frames.
    #[arg(long, default_value_t = 1)]
    pub row_gap: usize,
    /// Video: the split the sequences go to.
    #[arg(long, default_value = "train")]
    pub split: String,
}

fn parse_hw(s: &str) -> Result<(usize, usize)> {
    let bad = || Error::InvalidArgument(format!("bad --size {s:?} (expected HxW, e.g. 256x256)"));
    let (h, w) = s.split_once('x').ok_or_else(bad)?;
    Ok((h.parse().map_err(|_| bad())?, w.parse().map_err(|_| bad())?))
}

pub fn run(a: SynthArgs) -> Result<()> {
    crate::pair::check_sync_offset(a.sync_offset)?;
    if a.video_out {
        let (height, width) = parse_hw(&a.size)?;
        let cfg = SynthVideoConfig {
            width,
            height,
            frames: a.video_frames,
            fps: a.video_fps,
            readout_fraction: a.readout_fraction,
            motion: a.max_motion,
            seed: a.seed,
            codec: a.codec,
            crf: a.crf,
            sync_offset: a.sync_offset,
            ..Default::default()
        };
        let bar = ProgressBar::new(cfg.frames as u64);
        let s = synth_video(&a.out, &cfg, |i, _| bar.set_position(i as u64))?;
        bar.finish_and_clear();
        println!(
            "wrote {}, {} and {} ({} frames of {width}x{height} at {} fps; readout {:.3} µs per row)",
            s.t2b.display(),
            s.b2t.display(),
            s.gt.display(),
            cfg.frames,
            cfg.fps,
            s.readout_us
        );
        return Ok(());
    }
    if let Some(video) = &a.video {
        let cfg = VideoSynthConfig {
            src_fps: a.src_fps,
            dst_fps: a.dst_fps,
            row_syn_frames: a.row_syn,
            row_gap_frames: a.row_gap,
        };
        let subdirs: Vec<PathBuf> = {
            let mut v: Vec<PathBuf> = std::fs::read_dir(video)
                .map_err(|e| Error::io(video, e))?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect();
            v.sort();
            if v.is_empty() {
                vec![video.clone()]
            } else {
                v
            }
        };
        for d in subdirs {
            let frames = list_images(&d)?;
            let name = d
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let n = synth_from_video(&frames, &a.out.join(&a.split).join(&name), &cfg)?;
            println!("{name}: {n} pairs from {} frames", frames.len());
        }
        return Ok(());
    }
    let images = a
        .images
        .as_ref()
        .ok_or_else(|| Error::InvalidArgument("--images or --video is required".into()))?;
    let (height, width) = parse_hw(&a.size)?;
    if !(0.0..=1.0).contains(&a.objects) {
        return Err(Error::InvalidArgument(format!(
            "--objects {} must lie in [0, 1] (the share of sequences with moving objects)",
            a.objects
        )));
    }
    let cfg = SynthConfig {
        sequences: a.sequences,
        pairs_per_seq: a.pairs_per_seq,
        height,
        width,
        max_motion: a.max_motion,
        seed: a.seed,
        flows: !a.no_flows,
        objects: a.objects,
        hard: a.hard,
        displacements: a.displacements,
        sync_offset: a.sync_offset,
    };
    let bar = ProgressBar::new(0);
    let s = synth_from_images(images, &a.out, &cfg, |i, n| {
        bar.set_length(n as u64);
        bar.set_position(i as u64);
    })?;
    bar.finish_and_clear();
    for (split, seqs, pairs, photos) in &s.splits {
        println!("{split}: {seqs} sequences, {pairs} pairs, from {photos} photos");
    }
    Ok(())
}
