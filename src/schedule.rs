//! Which network calls produce which GS frames (SELFDRSC.md §4).
//!
//! One network call produces three frames: slot 0 at scan time 0, slot 1 at the call's middle
//! time, slot 2 at time 1. The official N-frame loop makes N−2 calls with middle times
//! `k/(N−1)`, k = 1..N−2; frame 0 comes from the first call's slot 0, frame N−1 from the last
//! call's slot 2, and every interior frame from the slot 1 of its own call. Explicit times follow
//! the same rule: each distinct interior time is the middle slot of one call.

use crate::{Error, Result};

/// The middle time of a call. Grid times are kept as fractions so that the reference row is
/// computed exactly like numpy's `linspace` (bit parity with the reference).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MidTime {
    /// `k/(n−1)`: reference row `k·((H−1)/(n−1))`.
    Grid { k: usize, n: usize },
    /// An arbitrary time in (0, 1): reference row `t·(H−1)`.
    Free(f64),
}

impl MidTime {
    /// Normalised time in [0, 1].
    pub fn time(self) -> f64 {
        match self {
            MidTime::Grid { k, n } => k as f64 / (n - 1) as f64,
            MidTime::Free(t) => t,
        }
    }

    /// Reference row for an image of height `h`.
    pub fn ref_row(self, h: usize) -> f64 {
        let last = h as f64 - 1.0;
        match self {
            MidTime::Grid { k, n } if k == n - 1 => last,
            MidTime::Grid { k, n } => k as f64 * (last / (n - 1) as f64),
            MidTime::Free(t) => t * last,
        }
    }
}

/// The most frames any schedule may have (a sanity bound against absurd requests; servers
/// impose their own, lower `--max-frames`).
pub const MAX_SCHEDULE_FRAMES: usize = 10_000;

fn too_many(n: f64) -> Error {
    Error::InvalidArgument(format!(
        "{n} frames requested; drsc makes at most {MAX_SCHEDULE_FRAMES} per pair"
    ))
}

/// One network call and the outputs it feeds.
#[derive(Debug, Clone, PartialEq)]
pub struct Call {
    pub mid: MidTime,
    /// `(slot, output frame index)` pairs.
    pub take: Vec<(usize, usize)>,
}

/// A full plan: output times and the calls that produce them.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    /// Normalised time of each output frame, in output order.
    pub times: Vec<f64>,
    pub calls: Vec<Call>,
}

impl Schedule {
    /// `n` frames at times `k/(n−1)` (the official loop for n ≥ 4; one call for n = 2, 3).
    pub fn uniform(n: usize) -> Result<Self> {
        if n > MAX_SCHEDULE_FRAMES {
            return Err(too_many(n as f64));
        }
        if n < 2 {
            return Err(Error::InvalidArgument(format!(
                "need at least 2 frames, got {n}"
            )));
        }
        let times: Vec<f64> = (0..n).map(|k| k as f64 / (n - 1) as f64).collect();
        let mids: Vec<Option<MidTime>> = (0..n)
            .map(|k| (k > 0 && k < n - 1).then_some(MidTime::Grid { k, n }))
            .collect();
        Ok(Self::build(times, mids))
    }

    /// Frames at explicit normalised times (any order, duplicates allowed), each in [0, 1].
    pub fn from_times(times: &[f64]) -> Result<Self> {
        if times.is_empty() {
            return Err(Error::InvalidArgument("no frame times given".into()));
        }
        if times.len() > MAX_SCHEDULE_FRAMES {
            return Err(too_many(times.len() as f64));
        }
        for &t in times {
            if !(0.0..=1.0).contains(&t) {
                return Err(Error::InvalidArgument(format!(
                    "frame time {t} is outside [0, 1] (0 = first row of the t2b readout, 1 = last)"
                )));
            }
        }
        let mids = times
            .iter()
            .map(|&t| (t > 0.0 && t < 1.0).then_some(MidTime::Free(t)))
            .collect();
        Ok(Self::build(times.to_vec(), mids))
    }

    /// Frames spaced `1/fps` seconds across the readout window `(H−1)·readout_us` µs, from 0.
    pub fn from_fps(fps: f64, readout_us: f64, h: usize) -> Result<Self> {
        let n = Self::fps_frame_count(fps, readout_us, h)?;
        let window_us = (h as f64 - 1.0) * readout_us;
        let step_us = 1e6 / fps;
        let times: Vec<f64> = (0..n)
            .map(|k| (k as f64 * step_us / window_us).min(1.0))
            .collect();
        Self::from_times(&times)
    }

    /// How many frames [`Schedule::from_fps`] makes, computed without building them (servers
    /// check their frame limit first).
    pub fn fps_frame_count(fps: f64, readout_us: f64, h: usize) -> Result<usize> {
        if !(fps.is_finite() && fps > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "--fps must be > 0, got {fps}"
            )));
        }
        if !(readout_us.is_finite() && readout_us > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "--readout-us must be > 0, got {readout_us}"
            )));
        }
        let window_us = (h as f64 - 1.0) * readout_us;
        let step_us = 1e6 / fps;
        // A tolerance of 1e-9 of a step lets the last frame land exactly on the window's end.
        let n = (window_us / step_us * (1.0 + 1e-9)).floor() + 1.0;
        if n > MAX_SCHEDULE_FRAMES as f64 {
            return Err(too_many(n));
        }
        let n = n as usize;
        if n < 2 {
            return Err(Error::InvalidArgument(format!(
                "{fps} fps gives fewer than 2 frames in the {:.1} µs readout window \
                 ({h} rows × {readout_us} µs); raise --fps to at least {:.1}",
                window_us,
                1e6 / window_us
            )));
        }
        Ok(n)
    }

    /// Groups frames into calls: one call per distinct interior time; times 0 and 1 come from
    /// the first and last call (a single call at 1/2 when there is no interior time).
    fn build(times: Vec<f64>, mids: Vec<Option<MidTime>>) -> Self {
        let mut calls: Vec<Call> = Vec::new();
        let mut order: Vec<(f64, usize)> = Vec::new(); // (time, call index)
        for (i, m) in mids.iter().enumerate() {
            if let Some(m) = m {
                let t = m.time();
                let ci = match order.iter().find(|(u, _)| *u == t) {
                    Some(&(_, ci)) => ci,
                    None => {
                        calls.push(Call {
                            mid: *m,
                            take: vec![],
                        });
                        order.push((t, calls.len() - 1));
                        calls.len() - 1
                    }
                };
                calls[ci].take.push((1, i));
            }
        }
        if calls.is_empty() {
            calls.push(Call {
                mid: MidTime::Grid { k: 1, n: 3 },
                take: vec![],
            });
            order.push((0.5, 0));
        }
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        let first = order[0].1;
        let last = order[order.len() - 1].1;
        for (i, m) in mids.iter().enumerate() {
            if m.is_none() {
                if times[i] == 0.0 {
                    calls[first].take.push((0, i));
                } else {
                    calls[last].take.push((2, i));
                }
            }
        }
        // Calls in time order, slots in slot order: deterministic plans.
        calls.sort_by(|a, b| a.mid.time().total_cmp(&b.mid.time()));
        for c in &mut calls {
            c.take.sort();
        }
        Self { times, calls }
    }

    /// Number of output frames.
    pub fn len(&self) -> usize {
        self.times.len()
    }

    pub fn is_empty(&self) -> bool {
        self.times.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_nine_frame_loop() {
        let s = Schedule::uniform(9).unwrap();
        assert_eq!(s.calls.len(), 7);
        // (call idx, slot) of each output frame, fixtures `frame_source`.
        let want = [
            (1, 0),
            (1, 1),
            (2, 1),
            (3, 1),
            (4, 1),
            (5, 1),
            (6, 1),
            (7, 1),
            (7, 2),
        ];
        for (frame, &(idx, slot)) in want.iter().enumerate() {
            let c = &s.calls[idx - 1];
            assert_eq!(c.mid, MidTime::Grid { k: idx, n: 9 });
            assert!(c.take.contains(&(slot, frame)), "frame {frame}");
        }
        assert_eq!(s.calls.iter().map(|c| c.take.len()).sum::<usize>(), 9);
    }

    #[test]
    fn two_and_three_frames_use_one_call() {
        let s = Schedule::uniform(3).unwrap();
        assert_eq!(s.calls.len(), 1);
        assert_eq!(s.calls[0].take, vec![(0, 0), (1, 1), (2, 2)]);
        let s = Schedule::uniform(2).unwrap();
        assert_eq!(s.calls.len(), 1);
        assert_eq!(s.calls[0].take, vec![(0, 0), (2, 1)]);
        assert!(Schedule::uniform(1).is_err());
    }

    #[test]
    fn explicit_times_each_interior_time_is_a_middle_slot() {
        let s = Schedule::from_times(&[0.3, 0.0, 1.0, 0.3, 0.7]).unwrap();
        assert_eq!(s.calls.len(), 2);
        assert_eq!(s.calls[0].mid, MidTime::Free(0.3));
        assert_eq!(s.calls[0].take, vec![(0, 1), (1, 0), (1, 3)]);
        assert_eq!(s.calls[1].take, vec![(1, 4), (2, 2)]);
        assert!(Schedule::from_times(&[1.2]).is_err());
        assert!(Schedule::from_times(&[f64::NAN]).is_err());
        assert!(Schedule::from_times(&[]).is_err());
    }

    #[test]
    fn fps_spacing() {
        // 65 rows x 10 us = 640 us window; 12.5 kfps = 80 us steps -> 9 frames k/8.
        let s = Schedule::from_fps(12_500.0, 10.0, 65).unwrap();
        assert_eq!(s.len(), 9);
        assert!((s.times[3] - 3.0 / 8.0).abs() < 1e-12);
        assert_eq!(s.times[8], 1.0);
        assert!(Schedule::from_fps(100.0, 10.0, 65).is_err());
        assert!(Schedule::from_fps(-1.0, 10.0, 65).is_err());
    }
}
