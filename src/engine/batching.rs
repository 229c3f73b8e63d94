//! Running one batch of queued jobs through a [`Correct`] replica: each job is prepared, its
//! units run `max_units` at a time (units of several same-size jobs share a run when the
//! corrector batches across pairs), and its frames are assembled and turned into 8-bit RGB.
//!
//! Between runs, every job is checked: a job whose requester went away, whose deadline passed,
//! or whose engine is stopping leaves the batch at once (its remaining units never run).

use super::queue::Entry;
use super::stats::EngineMetrics;
use super::{EngineError, Output, Timing};
use crate::geometry::{self, SIZE_MULTIPLE};
use crate::imageio::Depth;
use crate::infer::correct::one_per_part;
use crate::infer::{Correct, Prepared};
use crate::pair::RsPair;
use crate::{Error, Result};
use std::time::Instant;
use tch::{Kind, Tensor};

/// What jobs must share to run together: the corrector (index among the engine's correctors,
/// 0 = the primary) and the padded `(Hp, Wp)` of the images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BatchKey {
    pub corrector: usize,
    pub size: (i64, i64),
}

/// The batching key of an `h`×`w` job for corrector `corrector`.
pub fn batch_key(corrector: usize, h: usize, w: usize) -> BatchKey {
    BatchKey {
        corrector,
        size: (
            geometry::padded_size(h as i64, SIZE_MULTIPLE),
            geometry::padded_size(w as i64, SIZE_MULTIPLE),
        ),
    }
}

/// One run: consecutive units of one job each, `(job, first unit, count)`, at most
/// `max_units` in all, filled across jobs.
pub fn plan_chunks(units_per_job: &[usize], max_units: usize) -> Vec<Vec<(usize, usize, usize)>> {
    let max_units = max_units.max(1);
    let mut chunks = Vec::new();
    let mut cur: Vec<(usize, usize, usize)> = Vec::new();
    let mut room = max_units;
    for (j, &k) in units_per_job.iter().enumerate() {
        let mut start = 0;
        while start < k {
            let n = room.min(k - start);
            cur.push((j, start, n));
            start += n;
            room -= n;
            if room == 0 {
                chunks.push(std::mem::take(&mut cur));
                room = max_units;
            }
        }
    }
    if !cur.is_empty() {
        chunks.push(cur);
    }
    chunks
}

/// [`plan_chunks`] for a corrector that does not batch across pairs: each run holds units of
/// one job only.
pub fn plan_per_job(units_per_job: &[usize], max_units: usize) -> Vec<Vec<(usize, usize, usize)>> {
    let max_units = max_units.max(1);
    let mut chunks = Vec::new();
    for (j, &k) in units_per_job.iter().enumerate() {
        let mut start = 0;
        while start < k {
            let n = max_units.min(k - start);
            chunks.push(vec![(j, start, n)]);
            start += n;
        }
    }
    chunks
}

fn job_error(err: Error) -> std::result::Result<EngineError, Error> {
    match err {
        Error::InvalidImage(_) | Error::InvalidArgument(_) => {
            Ok(EngineError::Invalid(err.to_string()))
        }
        other => Err(other),
    }
}

/// Runs the jobs of `entries` (all of the same batch key) and returns one result per entry.
/// `stopping` is asked between runs (the engine's drain deadline passed).
///
/// Errors of one job's inputs are that job's; a libtorch error fails the whole batch (`Err`),
/// and the caller rebuilds the worker.
pub(crate) fn run_batch(
    corrector: &dyn Correct,
    entries: &[Entry],
    max_units: usize,
    metrics: &EngineMetrics,
    stopping: &dyn Fn() -> bool,
) -> Result<Vec<Result<Output, EngineError>>> {
    let started = Instant::now();
    let mut results: Vec<Option<Result<Output, EngineError>>> =
        entries.iter().map(|_| None).collect();
    let mut preps: Vec<Option<Prepared>> = Vec::with_capacity(entries.len());
    for (i, e) in entries.iter().enumerate() {
        if let Some(why) = e.stop_reason(Instant::now()) {
            results[i] = Some(Err(why));
            preps.push(None);
            continue;
        }
        let prep = RsPair::from_pixels(&e.job.t2b, &e.job.b2t)
            .and_then(|pair| pair.with_sync_offset(e.job.sync_offset))
            .and_then(|pair| corrector.prepare_hinted(&pair, &e.job.schedule, e.job.rig_hint));
        match prep {
            Ok(p) => preps.push(Some(p)),
            Err(err) => {
                results[i] = Some(Err(job_error(err)?));
                preps.push(None);
            }
        }
    }
    let units: Vec<usize> = preps
        .iter()
        .map(|p| p.as_ref().map_or(0, |p| p.units))
        .collect();
    let batching = corrector.batching();
    let max_units = max_units.min(batching.max_units).max(1);
    let plan = if batching.across_pairs {
        plan_chunks(&units, max_units)
    } else {
        plan_per_job(&units, max_units)
    };
    let total_units: usize = units.iter().sum();
    let mut rows: Vec<Vec<Tensor>> = entries.iter().map(|_| Vec::new()).collect();
    // Correctors that render 8-bit frames themselves: the frames of each job, as they come
    // (a batch with a 16-bit job takes the float path for all).
    let rgb8 = corrector.renders_rgb8() && entries.iter().all(|e| e.job.depth == Depth::Eight);
    let mut bytes: Vec<Vec<Vec<u8>>> = entries.iter().map(|_| Vec::new()).collect();
    for chunk in plan {
        let now = Instant::now();
        let stop = stopping();
        for &(j, _, _) in &chunk {
            if results[j].is_some() {
                continue;
            }
            let why = if stop {
                Some(EngineError::ShuttingDown)
            } else {
                entries[j].stop_reason(now)
            };
            if let Some(why) = why {
                metrics.jobs_cancelled.inc();
                tracing::debug!(job = entries[j].id, reason = %why, "stopping a running job");
                results[j] = Some(Err(why));
                preps[j] = None;
                rows[j].clear();
                bytes[j].clear();
            }
        }
        let parts: Vec<(&Prepared, std::ops::Range<usize>)> = chunk
            .iter()
            .filter_map(|&(j, u0, n)| preps[j].as_ref().map(|p| (p, u0..u0 + n)))
            .collect();
        if parts.is_empty() {
            continue;
        }
        let owners: Vec<usize> = chunk
            .iter()
            .filter(|&&(j, _, _)| preps[j].is_some())
            .map(|&(j, _, _)| j)
            .collect();
        let t = Instant::now();
        if rgb8 {
            let outs = corrector.run_rgb8(&parts)?;
            one_per_part(outs.len(), parts.len())?;
            for (j, o) in owners.into_iter().zip(outs) {
                bytes[j].extend(o);
            }
        } else {
            let outs = corrector.run(&parts)?;
            one_per_part(outs.len(), parts.len())?;
            for (j, o) in owners.into_iter().zip(outs) {
                rows[j].push(o);
            }
        }
        metrics.network_call.observe(t.elapsed().as_secs_f64());
        metrics
            .batch_size
            .observe(parts.iter().map(|(_, r)| r.len()).sum::<usize>() as f64);
    }
    for (i, e) in entries.iter().enumerate() {
        if results[i].is_some() {
            continue;
        }
        let Some(p) = preps[i].as_ref() else { continue };
        let (h, w) = p.size;
        let frames = if rgb8 {
            let frames = std::mem::take(&mut bytes[i]);
            if frames.len() != e.job.schedule.len() || frames.iter().any(|f| f.len() != h * w * 3) {
                return Err(Error::Internal(format!(
                    "the corrector rendered {} frames for a {}-frame schedule",
                    frames.len(),
                    e.job.schedule.len()
                )));
            }
            frames
        } else {
            let frames = corrector.assemble(p, &rows[i], &e.job.schedule)?;
            match e.job.depth {
                Depth::Eight => to_rgb8(&frames, h, w)?,
                Depth::Sixteen => to_rgb16_be(&frames, h, w)?,
            }
        };
        metrics.gs_frames.inc_by(frames.len() as u64);
        results[i] = Some(Ok(Output {
            width: w,
            height: h,
            frames,
            depth: e.job.depth,
            times: e.job.schedule.times.clone(),
            timing: Timing {
                queue_wait: started.saturating_duration_since(e.enqueued),
                engine: started.elapsed(),
                batch_calls: total_units,
                batch_jobs: entries.len(),
            },
            rig: p.rig,
        }));
    }
    Ok(results
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(EngineError::WorkerFailed("no result".into()))))
        .collect())
}

/// `[N, 3, H, W]` RGB in [0, 1] → N interleaved 8-bit RGB buffers (`round(255·v)`, clamped).
///
/// One copy out of the tensor and one pass per frame in plain Rust (rows in parallel on the
/// calling thread's pool): libtorch's clamp, scale, round, cast and permute were five passes
/// over the frames, a fifth of the geometric corrector's time per pair.
pub fn to_rgb8(frames: &Tensor, h: usize, w: usize) -> Result<Vec<Vec<u8>>> {
    interleave(frames, h, w, 1, |v, out| {
        out[0] = crate::geometric::sample::to_byte(v)
    })
}

/// `[N, 3, H, W]` RGB in [0, 1] → N interleaved 16-bit RGB buffers, big-endian (PNG's order),
/// `round(65535·v)`, clamped.
pub fn to_rgb16_be(frames: &Tensor, h: usize, w: usize) -> Result<Vec<Vec<u8>>> {
    interleave(frames, h, w, 2, |v, out| {
        out.copy_from_slice(&crate::imageio::to_u16(v).to_be_bytes())
    })
}

/// `[N, 3, H, W]` → N interleaved RGB buffers of `bytes` per sample, each sample written by
/// `put`.
fn interleave(
    frames: &Tensor,
    h: usize,
    w: usize,
    bytes: usize,
    put: impl Fn(f32, &mut [u8]) + Sync,
) -> Result<Vec<Vec<u8>>> {
    use rayon::prelude::*;
    let s = frames.size();
    if s.len() != 4 || s[1] != 3 || s[2] as usize != h || s[3] as usize != w {
        return Err(Error::Internal(format!(
            "frames of shape {s:?}, expected [N, 3, {h}, {w}]"
        )));
    }
    let n = s[0] as usize;
    let per = h * w;
    let mut planar = vec![0.0f32; n * 3 * per];
    frames
        .to_device(tch::Device::Cpu)
        .to_kind(Kind::Float)
        .contiguous()
        .f_copy_data(&mut planar, n * 3 * per)?;
    let px_bytes = 3 * bytes;
    let mut out: Vec<Vec<u8>> = (0..n).map(|_| vec![0u8; per * px_bytes]).collect();
    crate::flow::par::install(|| {
        out.iter_mut()
            .zip(planar.chunks(3 * per))
            .for_each(|(rgb, src)| {
                let (r, gb) = src.split_at(per);
                let (g, b) = gb.split_at(per);
                rgb.par_chunks_mut(px_bytes * w.max(1))
                    .enumerate()
                    .for_each(|(y, row)| {
                        let o = y * w;
                        for (x, px) in row.chunks_exact_mut(px_bytes).enumerate() {
                            let (pr, pgb) = px.split_at_mut(bytes);
                            let (pg, pb) = pgb.split_at_mut(bytes);
                            put(r[o + x], pr);
                            put(g[o + x], pg);
                            put(b[o + x], pb);
                        }
                    });
            });
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::{plan_chunks, plan_per_job};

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

    #[test]
    fn per_job_chunks_never_mix_jobs() {
        assert_eq!(
            plan_per_job(&[3, 0, 2], 2),
            vec![vec![(0, 0, 2)], vec![(0, 2, 1)], vec![(2, 0, 2)]]
        );
    }

    #[test]
    fn frames_to_rgb8_interleave_and_round() {
        use tch::{Device, Kind, Tensor};
        // Two 2×3 frames: channel c of pixel i is (i + 10c + 30n)/60, one value above 1.
        let v: Vec<f32> = (0..36).map(|k| k as f32 / 34.0).collect();
        let t = Tensor::from_slice(&v).view([2, 3, 2, 3]);
        let out = super::to_rgb8(&t, 2, 3).unwrap();
        assert_eq!(out.len(), 2);
        for n in 0..2 {
            for i in 0..6 {
                for c in 0..3 {
                    let x = v[n * 18 + c * 6 + i];
                    assert_eq!(out[n][3 * i + c], (x.clamp(0.0, 1.0) * 255.0).round() as u8);
                }
            }
        }
        let bad = Tensor::zeros([1, 3, 4, 4], (Kind::Float, Device::Cpu));
        assert!(super::to_rgb8(&bad, 4, 5).is_err());
        // 16 bits: two big-endian bytes a sample, round(65535·v).
        let out = super::to_rgb16_be(&t, 2, 3).unwrap();
        for n in 0..2 {
            for i in 0..6 {
                for c in 0..3 {
                    let x = f64::from(v[n * 18 + c * 6 + i].clamp(0.0, 1.0));
                    let got =
                        u16::from_be_bytes([out[n][6 * i + 2 * c], out[n][6 * i + 2 * c + 1]]);
                    assert_eq!(got, (x * 65535.0).round() as u16);
                }
            }
        }
        assert!(super::to_rgb16_be(&bad, 4, 5).is_err());
    }
}
