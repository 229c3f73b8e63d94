//! Which frame times a caller asks for, in one type shared by `drsc correct`, the REST API and
//! the WebSocket config: `frames` | `times` | `fps` + `readout_us`, and the `frames.json`
//! manifest that describes the result.

use crate::model_info::ModelInfo;
use crate::schedule::Schedule;
use crate::{Error, Result};
use serde::Serialize;

/// Default number of frames when nothing is specified.
pub const DEFAULT_FRAMES: usize = 9;

/// A frame-time request. At most one of `frames`, `times`, `fps`; `readout_us` is required with
/// `fps` and optional otherwise (it makes frame offsets absolute, in microseconds).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TimingSpec {
    /// N frames at times k/(N−1).
    pub frames: Option<usize>,
    /// Explicit normalised times in [0, 1].
    pub times: Option<Vec<f64>>,
    /// Output framerate (frames 1/fps apart across the readout window).
    pub fps: Option<f64>,
    /// Per-row readout time, µs; the readout window is (H−1)·readout_us.
    pub readout_us: Option<f64>,
}

impl TimingSpec {
    /// The schedule for an image of height `h`.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for conflicting or out-of-range values (messages name the
    /// `drsc correct` flags, which are also the REST parameter names).
    pub fn schedule(&self, h: usize) -> Result<Schedule> {
        self.check()?;
        if let Some(t) = &self.times {
            return Schedule::from_times(t);
        }
        if let Some(fps) = self.fps {
            let r = self
                .readout_us
                .ok_or_else(|| Error::InvalidArgument("--fps needs --readout-us".into()))?;
            return Schedule::from_fps(fps, r, h);
        }
        Schedule::uniform(self.frames.unwrap_or(DEFAULT_FRAMES))
    }

    fn check(&self) -> Result<()> {
        let given = [
            self.frames.is_some(),
            self.times.is_some(),
            self.fps.is_some(),
        ];
        if given.iter().filter(|&&g| g).count() > 1 {
            return Err(Error::InvalidArgument(
                "give only one of --frames, --times and --fps".into(),
            ));
        }
        if let Some(r) = self.readout_us {
            if !(r.is_finite() && r > 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "--readout-us must be > 0, got {r}"
                )));
            }
        }
        Ok(())
    }

    /// How many frames [`TimingSpec::schedule`] makes for height `h`, without building the
    /// schedule (limit checks come first).
    ///
    /// # Errors
    /// The same as [`TimingSpec::schedule`].
    pub fn frame_count(&self, h: usize) -> Result<usize> {
        self.check()?;
        if let Some(t) = &self.times {
            return Ok(t.len());
        }
        if let Some(fps) = self.fps {
            let r = self
                .readout_us
                .ok_or_else(|| Error::InvalidArgument("--fps needs --readout-us".into()))?;
            return Schedule::fps_frame_count(fps, r, h);
        }
        match self.frames.unwrap_or(DEFAULT_FRAMES) {
            n @ 0..=1 => Err(Error::InvalidArgument(format!(
                "need at least 2 frames, got {n}"
            ))),
            n => Ok(n),
        }
    }

    /// The readout window `(H−1)·readout_us` in µs, when the readout is known.
    pub fn window_us(&self, h: usize) -> Option<f64> {
        self.readout_us.map(|r| (h as f64 - 1.0) * r)
    }
}

/// One entry of `frames.json`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FrameEntry {
    pub index: usize,
    pub file: String,
    /// Normalised scan time in [0, 1].
    pub time: f64,
    /// Microseconds after the first t2b row's exposure, when the readout is known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offset_us: Option<f64>,
}

/// `frames.json`, written by `drsc correct` and inside the REST zip.
#[derive(Debug, Clone, Serialize)]
pub struct FramesJson {
    pub width: usize,
    pub height: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub readout_us: Option<f64>,
    pub model: ModelInfo,
    pub frames: Vec<FrameEntry>,
}

impl FramesJson {
    /// The manifest for frames at `times` (files `frame_000.png`, …).
    pub fn new(
        (width, height): (usize, usize),
        timing: &TimingSpec,
        model: ModelInfo,
        times: &[f64],
    ) -> Self {
        let window = timing.window_us(height);
        let frames = times
            .iter()
            .enumerate()
            .map(|(index, &time)| FrameEntry {
                index,
                file: frame_file_name(index),
                time,
                offset_us: window.map(|w| time * w),
            })
            .collect();
        Self {
            width,
            height,
            readout_us: timing.readout_us,
            model,
            frames,
        }
    }

    /// Pretty JSON with a trailing newline.
    pub fn to_json(&self) -> String {
        // Serialising plain structs of numbers and strings cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default() + "\n"
    }
}

/// `frame_007.png`.
pub fn frame_file_name(index: usize) -> String {
    format!("frame_{index:03}.png")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_source_of_times() {
        let s = TimingSpec {
            frames: Some(3),
            fps: Some(10.0),
            ..Default::default()
        };
        assert!(s.schedule(32).is_err());
        let s = TimingSpec {
            fps: Some(10.0),
            ..Default::default()
        };
        assert!(s
            .schedule(32)
            .unwrap_err()
            .to_string()
            .contains("--readout-us"));
        assert_eq!(TimingSpec::default().schedule(32).unwrap().len(), 9);
        let s = TimingSpec {
            times: Some(vec![0.0, 0.5]),
            readout_us: Some(2.0),
            ..Default::default()
        };
        assert_eq!(s.schedule(32).unwrap().len(), 2);
        assert_eq!(s.window_us(33), Some(64.0));
        // Counts come before schedules, so absurd requests cost nothing.
        let huge = TimingSpec {
            frames: Some(1 << 40),
            ..Default::default()
        };
        assert_eq!(huge.frame_count(32).unwrap(), 1 << 40);
        assert!(huge.schedule(32).is_err());
        let fast = TimingSpec {
            fps: Some(1e300),
            readout_us: Some(10.0),
            ..Default::default()
        };
        assert!(fast.frame_count(32).is_err());
        let one = TimingSpec {
            frames: Some(1),
            ..Default::default()
        };
        assert!(one.frame_count(32).is_err());
    }
}
