//! Running one batch: the network calls of several same-size jobs go through
//! [`Corrector::forward_batch`] together, `max_batch` calls at a time, and the output rows are
//! split back to their jobs.

use super::queue::Entry;
use super::stats::EngineMetrics;
use super::{EngineError, Output, Timing};
use crate::geometry::{self, SIZE_MULTIPLE};
use crate::infer::{assemble, Corrector, Prepared, RsPair};
use crate::{Error, Result};
use std::time::Instant;
use tch::{Kind, Tensor};

/// Padded `(Hp, Wp)` of an image: the batching key.
pub fn batch_key(h: usize, w: usize) -> (i64, i64) {
    (
        geometry::padded_size(h as i64, SIZE_MULTIPLE),
        geometry::padded_size(w as i64, SIZE_MULTIPLE),
    )
}

/// One forward batch: runs of consecutive calls of one job, `(job, first call, count)`.
pub fn plan_chunks(calls_per_job: &[usize], max_batch: usize) -> Vec<Vec<(usize, usize, usize)>> {
    let max_batch = max_batch.max(1);
    let mut chunks = Vec::new();
    let mut cur: Vec<(usize, usize, usize)> = Vec::new();
    let mut room = max_batch;
    for (j, &k) in calls_per_job.iter().enumerate() {
        let mut start = 0;
        while start < k {
            let n = room.min(k - start);
            cur.push((j, start, n));
            start += n;
            room -= n;
            if room == 0 {
                chunks.push(std::mem::take(&mut cur));
                room = max_batch;
            }
        }
    }
    if !cur.is_empty() {
        chunks.push(cur);
    }
    chunks
}

/// Runs the jobs of `entries` (all of the same batch key) and returns one result per entry.
///
/// Errors of one job's inputs are that job's; a libtorch error fails the whole batch (`Err`),
/// and the caller rebuilds the worker.
pub(crate) fn run_batch(
    corrector: &Corrector,
    entries: &[Entry],
    max_batch: usize,
    metrics: &EngineMetrics,
) -> Result<Vec<Result<Output, EngineError>>> {
    let started = Instant::now();
    let mut results: Vec<Option<Result<Output, EngineError>>> =
        entries.iter().map(|_| None).collect();
    let mut preps: Vec<Option<Prepared>> = Vec::with_capacity(entries.len());
    for (i, e) in entries.iter().enumerate() {
        let prep = RsPair::from_images(&e.job.t2b, &e.job.b2t)
            .and_then(|pair| corrector.prepare(&pair, &e.job.schedule.calls));
        match prep {
            Ok(p) => preps.push(Some(p)),
            Err(err @ (Error::InvalidImage(_) | Error::InvalidArgument(_))) => {
                results[i] = Some(Err(EngineError::Invalid(err.to_string())));
                preps.push(None);
            }
            Err(err) => return Err(err),
        }
    }
    let calls: Vec<usize> = preps
        .iter()
        .map(|p| p.as_ref().map_or(0, |p| p.enc.size()[0] as usize))
        .collect();
    let total_calls: usize = calls.iter().sum();
    let mut rows: Vec<Vec<Tensor>> = entries.iter().map(|_| Vec::new()).collect();
    for chunk in plan_chunks(&calls, max_batch) {
        let mut xs = Vec::with_capacity(chunk.len());
        let mut encs = Vec::with_capacity(chunk.len());
        for &(j, c0, n) in &chunk {
            // `plan_chunks` only yields jobs with calls, which all have a preparation.
            let Some(p) = preps[j].as_ref() else { continue };
            let s = p.x.size();
            xs.push(p.x.expand([n as i64, s[1], s[2], s[3], s[4]], false));
            encs.push(p.enc.narrow(0, c0 as i64, n as i64));
        }
        let (x, enc) = (Tensor::f_cat(&xs, 0)?, Tensor::f_cat(&encs, 0)?);
        let t = Instant::now();
        let out = corrector.forward_batch(&x, &enc);
        metrics.network_call.observe(t.elapsed().as_secs_f64());
        metrics.batch_size.observe(x.size()[0] as f64);
        let mut row = 0i64;
        for &(j, _, n) in &chunk {
            rows[j].push(out.narrow(0, row, n as i64));
            row += n as i64;
        }
    }
    let picked = started;
    for (i, e) in entries.iter().enumerate() {
        if results[i].is_some() {
            continue;
        }
        let Some(p) = preps[i].as_ref() else { continue };
        let out = Tensor::f_cat(&rows[i], 0)?;
        let frames = assemble(&out, &e.job.schedule, p.size);
        let (h, w) = p.size;
        let frames = to_rgb8(&frames, h, w)?;
        metrics.gs_frames.inc_by(frames.len() as u64);
        results[i] = Some(Ok(Output {
            width: w,
            height: h,
            frames,
            times: e.job.schedule.times.clone(),
            timing: Timing {
                queue_wait: picked.saturating_duration_since(e.enqueued),
                engine: started.elapsed(),
                batch_calls: total_calls,
                batch_jobs: entries.len(),
            },
        }));
    }
    Ok(results
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(EngineError::WorkerFailed("no result".into()))))
        .collect())
}

/// `[N, 3, H, W]` RGB in [0, 1] → N interleaved 8-bit RGB buffers (`round(255·v)`, clamped).
pub fn to_rgb8(frames: &Tensor, h: usize, w: usize) -> Result<Vec<Vec<u8>>> {
    let n = frames.size()[0] as usize;
    let bytes = frames
        .clamp(0.0, 1.0)
        .f_mul_scalar(255.0)?
        .round()
        .to_kind(Kind::Uint8)
        .permute([0, 2, 3, 1])
        .to_device(tch::Device::Cpu)
        .contiguous();
    let flat = Vec::<u8>::try_from(bytes.view([-1]))?;
    let per = h * w * 3;
    Ok((0..n)
        .map(|i| flat[i * per..(i + 1) * per].to_vec())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::plan_chunks;

    #[test]
    fn chunks_fill_batches_across_jobs() {
        assert_eq!(
            plan_chunks(&[3, 2, 4], 4),
            vec![
                vec![(0, 0, 3), (1, 0, 1)],
                vec![(1, 1, 1), (2, 0, 3)],
                vec![(2, 3, 1)]
            ]
        );
        assert_eq!(plan_chunks(&[0, 1], 8), vec![vec![(1, 0, 1)]]);
        assert!(plan_chunks(&[], 2).is_empty());
    }
}
