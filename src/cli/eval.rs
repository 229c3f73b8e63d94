//! `drsc eval`: PSNR/SSIM with the official protocol, for the learned model and the geometric
//! corrector, next to the naive baselines, per group (camera-only / moving objects) and sequence.

use super::model_args::ModelArgs;
use super::values::MethodArg;
use crate::data::readers;
use crate::eval::report::{evaluate, EvalReport, Subject};
use crate::infer::{Correct, Geometric, RecordedEval, WeightsKind, WeightsSource, META_EVAL};
use crate::weights::{self, WeightsFile};
use crate::{Error, Result};
use indicatif::ProgressBar;
use std::path::PathBuf;

/// A corrector `drsc eval` can score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalMethod {
    /// The learned model (SelfDRSC network or guided): `--model`, else the embedded default.
    Model,
    /// The training-free geometric corrector.
    Geometric,
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Dataset with GT: an RS-GOPRO root (its test/ split is used), a split or one sequence.
    #[arg(long)]
    pub data: PathBuf,
    /// Write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the markdown report here too (it is always printed).
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// Border cropped before scoring (the official test uses 20).
    #[arg(long, default_value_t = crate::eval::metrics::TEST_BORDER)]
    pub border: i64,
    /// Network calls per forward pass.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Correctors to score (the naive baselines are always included).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "model,geometric"
    )]
    pub methods: Vec<EvalMethod>,
    /// More networks to score beside the model, as NAME=WEIGHTS (repeatable), e.g.
    /// `stage1=runs/lite-stage1/best.safetensors`.
    #[arg(long, value_name = "NAME=WEIGHTS")]
    pub compare: Vec<String>,
    /// Record the mean scores in the `--model` file's metadata (`drsc.eval`), where
    /// `--method auto` reads them for the embedded default model.
    #[arg(long, requires = "model")]
    pub record: bool,
    /// Score only the first N pairs.
    #[arg(long)]
    pub limit: Option<usize>,
    /// The pairs come from one rig: correct them in order as one stream, the rig's
    /// misalignment pooled over them as over a video's or a WebSocket session's pairs
    /// (the geometric corrector; without it, each pair measures the rig on its own, as a
    /// single REST request does).
    #[arg(long)]
    pub stream: bool,
    /// The rig's trigger offset for every pair, in readouts (b2t starts reading this long
    /// after t2b; `drsc correct --sync-offset`). Default: each sequence's own, as `drsc synth
    /// --sync-offset` records it in `scene.json`, else 0.
    #[arg(long, allow_hyphen_values = true)]
    pub sync_offset: Option<f64>,
    /// A rig calibration (`drsc calibrate`) that every b2t image is aligned with before it is
    /// corrected, as `drsc correct --rig` does: scores a split recorded through a rig.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    #[command(flatten)]
    pub model: ModelArgs,
}

pub fn run(a: EvalArgs) -> Result<()> {
    crate::alloc::keep_freed_memory();
    if let Some(d) = a.sync_offset {
        crate::pair::check_sync_offset(d)?;
    }
    let mut data = match readers::open_split(&a.data, "test") {
        Some(d) => d?,
        None => readers::open(&a.data)?,
    };
    if let Some(n) = a.limit {
        data.samples.truncate(n);
    }
    a.model.apply_threads()?;
    let device = a.model.device.resolve()?;
    let mut subjects = Vec::new();
    if a.methods.contains(&EvalMethod::Model) {
        subjects.push(Subject::new(
            "model",
            learned(&a, a.model.model.as_deref())?,
        ));
    }
    for c in &a.compare {
        let (name, path) = c.split_once('=').ok_or_else(|| {
            Error::InvalidArgument(format!("--compare {c:?}: expected NAME=WEIGHTS"))
        })?;
        subjects.push(Subject::new(
            name,
            learned(&a, Some(std::path::Path::new(path)))?,
        ));
    }
    if a.methods.contains(&EvalMethod::Geometric) {
        let corrector = crate::geometric::GeometricCorrector {
            params: a.model.geometric.into(),
        };
        let s = Subject::new(
            "geometric",
            Box::new(Geometric::with_corrector(corrector, device)),
        );
        subjects.push(if a.stream { s.in_stream() } else { s });
    }
    let bar = ProgressBar::new(data.len() as u64);
    let rig = a.rig.as_deref().map(crate::rig::Rig::load).transpose()?;
    let rep = evaluate(
        &subjects,
        &data,
        device,
        a.border,
        a.sync_offset,
        rig.as_ref(),
        |i, _| bar.set_position(i as u64),
    )?;
    bar.finish_and_clear();
    for s in &subjects {
        if let Some((pairs, pooled)) = s.stream_rig() {
            tracing::info!(
                corrector = s.name(),
                realigned_pairs = pairs,
                ?pooled,
                "rig misalignment pooled over the stream"
            );
        }
    }
    let md = rep.markdown();
    print!("{md}");
    if let Some(p) = &a.markdown {
        std::fs::write(p, &md).map_err(|e| Error::io(p, e))?;
    }
    if a.record {
        if let Some(path) = &a.model.model {
            record(path, &a.data, &rep)?;
        }
    }
    if let Some(p) = &a.json {
        super::write_json(p, &rep)?;
    }
    Ok(())
}

/// The learned corrector in `path` (else the embedded default model): SelfDRSC network or
/// guided, by the file's metadata.
fn learned(a: &EvalArgs, path: Option<&std::path::Path>) -> Result<Box<dyn Correct>> {
    let mut spec = a.model.spec(MethodArg::Auto);
    spec.weights = path.map_or(WeightsSource::Embedded, |p| WeightsSource::File(p.into()));
    let kind = match path {
        Some(p) => WeightsKind::of(&weights::metadata_of_file(p)?),
        None => WeightsKind::embedded().unwrap_or(WeightsKind::Network),
    };
    spec.method = kind.method();
    spec.max_batch = a.batch;
    spec.build(0)
}

/// Writes the mean scores of `rep` into the metadata of the weights file at `path` (tensors kept
/// as stored).
fn record(path: &std::path::Path, data: &std::path::Path, rep: &EvalReport) -> Result<()> {
    let w = WeightsFile::read(path)?;
    let rec = RecordedEval {
        data: data.display().to_string(),
        pairs: rep.pairs,
        border: rep.border,
        psnr: rep.mean.iter().map(|(k, v)| (k.clone(), v.psnr)).collect(),
        ssim: rep.mean.iter().map(|(k, v)| (k.clone(), v.ssim)).collect(),
    };
    let mut meta = w.metadata.clone();
    meta.insert(
        META_EVAL.to_string(),
        serde_json::to_string(&rec).map_err(|e| Error::Internal(e.to_string()))?,
    );
    weights::write_atomic(path, &weights::to_bytes(&w.tensors, &meta, false)?)?;
    println!("recorded the scores in {}", path.display());
    Ok(())
}
