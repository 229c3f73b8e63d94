//! Which frame times a caller asks for, in one validated type shared by `drsc correct`, the REST
//! API and the WebSocket config, and the `frames.json` manifest that describes the result.
//!
//! Each edge maps its raw input ([`RawTiming`]: the flags, the query/form fields, the protobuf
//! `Config`) into a [`TimingSpec`] once, with [`RawTiming::validate`]; error messages name the
//! edge's own parameters ([`Names::CLI`]: `--readout-us`, [`Names::API`]: `readout_us`). A
//! `TimingSpec` is valid by construction: everything that does not depend on the image height
//! is checked when it is built, the rest (how many frames an fps gives) by
//! [`TimingSpec::frame_count`] before any schedule is made.

use crate::geometry::Realignment;
use crate::model_info::ModelInfo;
use crate::schedule::{Schedule, MAX_SCHEDULE_FRAMES};
use crate::{Error, Result};
use serde::Serialize;

/// Default number of frames when nothing is specified.
pub const DEFAULT_FRAMES: usize = 9;

/// Which frames, one of the three ways to ask for them.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameTimes {
    /// N ≥ 2 frames at times k/(N−1).
    Uniform(usize),
    /// Explicit normalised times, each in [0, 1] (at least one).
    Times(Vec<f64>),
    /// Frames 1/fps apart across the readout window (needs the readout time).
    Fps(f64),
}

/// A validated frame-time request: the frames and, optionally, the per-row readout time in µs
/// (required with [`FrameTimes::Fps`]; otherwise it makes frame offsets absolute).
#[derive(Debug, Clone, PartialEq)]
pub struct TimingSpec {
    frames: FrameTimes,
    readout_us: Option<f64>,
    names: Names,
}

/// The parameter names an edge shows in its error messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Names {
    pub frames: &'static str,
    pub times: &'static str,
    pub fps: &'static str,
    pub readout_us: &'static str,
}

impl Names {
    /// `drsc correct` / `drsc stream` flags.
    pub const CLI: Names = Names {
        frames: "--frames",
        times: "--times",
        fps: "--fps",
        readout_us: "--readout-us",
    };
    /// REST query/form fields and WebSocket `Config` fields.
    pub const API: Names = Names {
        frames: "frames",
        times: "times",
        fps: "fps",
        readout_us: "readout_us",
    };
}

/// Timing as an edge received it, before validation: at most one of `frames`, `times`, `fps`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RawTiming {
    pub frames: Option<usize>,
    pub times: Option<Vec<f64>>,
    pub fps: Option<f64>,
    pub readout_us: Option<f64>,
}

fn invalid(m: String) -> Error {
    Error::InvalidArgument(m)
}

impl RawTiming {
    /// The validated request; messages name parameters as `names` spells them.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`]: more than one of frames/times/fps, fewer than 2 frames, no
    /// or out-of-range times, fps or readout not finite and > 0, fps without readout.
    pub fn validate(self, names: Names) -> Result<TimingSpec> {
        let given = [
            self.frames.is_some(),
            self.times.is_some(),
            self.fps.is_some(),
        ];
        if given.iter().filter(|&&g| g).count() > 1 {
            return Err(invalid(format!(
                "give only one of {}, {} and {}",
                names.frames, names.times, names.fps
            )));
        }
        if let Some(r) = self.readout_us {
            if !(r.is_finite() && r > 0.0) {
                return Err(invalid(format!(
                    "{} must be > 0, got {r}",
                    names.readout_us
                )));
            }
        }
        let frames = if let Some(t) = self.times {
            if t.is_empty() {
                return Err(invalid(format!("{}: no frame times given", names.times)));
            }
            if t.len() > MAX_SCHEDULE_FRAMES {
                return Err(invalid(format!(
                    "{}: {} frame times; drsc makes at most {MAX_SCHEDULE_FRAMES} per pair",
                    names.times,
                    t.len()
                )));
            }
            if let Some(bad) = t.iter().find(|x| !(0.0..=1.0).contains(*x)) {
                return Err(invalid(format!(
                    "{}: frame time {bad} is outside [0, 1] (0 = first row of the t2b readout, \
                     1 = last)",
                    names.times
                )));
            }
            FrameTimes::Times(t)
        } else if let Some(f) = self.fps {
            if !(f.is_finite() && f > 0.0) {
                return Err(invalid(format!("{} must be > 0, got {f}", names.fps)));
            }
            if self.readout_us.is_none() {
                return Err(invalid(format!(
                    "{} needs {} (the per-row readout time in µs)",
                    names.fps, names.readout_us
                )));
            }
            FrameTimes::Fps(f)
        } else {
            match self.frames.unwrap_or(DEFAULT_FRAMES) {
                n @ 0..=1 => {
                    return Err(invalid(format!(
                        "{}: need at least 2 frames, got {n}",
                        names.frames
                    )))
                }
                n => FrameTimes::Uniform(n),
            }
        };
        Ok(TimingSpec {
            frames,
            readout_us: self.readout_us,
            names,
        })
    }
}

/// Parses a comma-separated list of times strictly, as `drsc correct --times` does: every item
/// must be a number with nothing around it (`0,,1`, `0,1,`, `,0.5` and `" 0.5"` are errors).
///
/// # Errors
/// [`Error::InvalidArgument`] naming `name` and the bad item.
pub fn parse_times(name: &str, list: &str) -> Result<Vec<f64>> {
    list.split(',')
        .enumerate()
        .map(|(i, item)| {
            item.parse::<f64>().map_err(|_| {
                invalid(format!(
                    "{name}: item {} of {list:?} is {item:?}, not a number (give times as \
                     comma-separated numbers without spaces, e.g. 0,0.5,1)",
                    i + 1
                ))
            })
        })
        .collect()
}

impl Default for TimingSpec {
    /// [`DEFAULT_FRAMES`] uniform frames, no readout time.
    fn default() -> Self {
        Self {
            frames: FrameTimes::Uniform(DEFAULT_FRAMES),
            readout_us: None,
            names: Names::API,
        }
    }
}

impl TimingSpec {
    /// Which frames.
    pub fn frames(&self) -> &FrameTimes {
        &self.frames
    }

    /// Per-row readout time, µs.
    pub fn readout_us(&self) -> Option<f64> {
        self.readout_us
    }

    /// How many frames the schedule for an image of height `h` has, without building it
    /// (limit checks come first).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] when an fps gives fewer than 2 or absurdly many frames in the
    /// readout window of `h` rows.
    pub fn frame_count(&self, h: usize) -> Result<usize> {
        match &self.frames {
            FrameTimes::Uniform(n) => Ok(*n),
            FrameTimes::Times(t) => Ok(t.len()),
            FrameTimes::Fps(fps) => {
                let r = self.readout_us.unwrap_or(0.0);
                let n = self.names;
                let window_us = (h as f64 - 1.0) * r;
                // Frames in the window, as Schedule::fps_frame_count counts them.
                let count = (window_us * fps / 1e6 * (1.0 + 1e-9)).floor() + 1.0;
                if count < 2.0 {
                    return Err(invalid(format!(
                        "{fps} fps gives fewer than 2 frames in the {window_us:.1} µs readout \
                         window ({h} rows × {r} µs); raise {} to at least {:.1}",
                        n.fps,
                        1e6 / window_us
                    )));
                }
                if count > MAX_SCHEDULE_FRAMES as f64 {
                    return Err(invalid(format!(
                        "{} {fps} gives {count} frames in the readout window; drsc makes at \
                         most {MAX_SCHEDULE_FRAMES} per pair",
                        n.fps
                    )));
                }
                Schedule::fps_frame_count(*fps, r, h)
            }
        }
    }

    /// The schedule for an image of height `h`. Call [`TimingSpec::frame_count`] first where
    /// a frame limit applies.
    ///
    /// # Errors
    /// As [`TimingSpec::frame_count`], and [`Error::InvalidArgument`] beyond
    /// [`MAX_SCHEDULE_FRAMES`].
    pub fn schedule(&self, h: usize) -> Result<Schedule> {
        self.frame_count(h)?;
        match &self.frames {
            FrameTimes::Uniform(n) => Schedule::uniform(*n),
            FrameTimes::Times(t) => Schedule::from_times(t),
            FrameTimes::Fps(fps) => Schedule::from_fps(*fps, self.readout_us.unwrap_or(0.0), h),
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
    /// Bits per sample of the frame PNGs (8, or 16 when asked for: `--depth`, `depth=16`).
    pub bits: u8,
    pub frames: Vec<FrameEntry>,
    /// How the pair's b2t image was resampled onto t2b before correction (a misaligned rig),
    /// if it was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub realigned: Option<Realignment>,
    /// The rig's trigger offset the pair was corrected with (readouts; absent: 0). The frames'
    /// times stay on t2b's clock.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sync_offset: Option<f64>,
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
            readout_us: timing.readout_us(),
            model,
            bits: 8,
            frames,
            realigned: None,
            sync_offset: None,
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

    fn raw() -> RawTiming {
        RawTiming::default()
    }

    #[test]
    fn one_source_of_times_and_messages_in_the_edge_names() {
        let both = RawTiming {
            frames: Some(3),
            fps: Some(10.0),
            ..raw()
        };
        let e = both.clone().validate(Names::CLI).unwrap_err().to_string();
        assert!(e.contains("--frames") && e.contains("--fps"), "{e}");
        let e = both.validate(Names::API).unwrap_err().to_string();
        assert!(e.contains("frames") && !e.contains("--"), "{e}");
        let fps = RawTiming {
            fps: Some(10.0),
            ..raw()
        };
        let e = fps.clone().validate(Names::CLI).unwrap_err().to_string();
        assert!(e.contains("--fps needs --readout-us"), "{e}");
        let e = fps.validate(Names::API).unwrap_err().to_string();
        assert!(e.contains("fps needs readout_us"), "{e}");
        assert_eq!(raw().validate(Names::API).unwrap(), TimingSpec::default());
        assert_eq!(TimingSpec::default().schedule(32).unwrap().len(), 9);
        let s = RawTiming {
            times: Some(vec![0.0, 0.5]),
            readout_us: Some(2.0),
            ..raw()
        }
        .validate(Names::API)
        .unwrap();
        assert_eq!(s.schedule(32).unwrap().len(), 2);
        assert_eq!(s.window_us(33), Some(64.0));
        for bad in [
            RawTiming {
                frames: Some(1),
                ..raw()
            },
            RawTiming {
                times: Some(vec![]),
                ..raw()
            },
            RawTiming {
                times: Some(vec![0.0, 1.5]),
                ..raw()
            },
            RawTiming {
                times: Some(vec![f64::NAN]),
                ..raw()
            },
            RawTiming {
                fps: Some(-1.0),
                readout_us: Some(1.0),
                ..raw()
            },
            RawTiming {
                frames: Some(3),
                readout_us: Some(0.0),
                ..raw()
            },
            RawTiming {
                frames: Some(3),
                readout_us: Some(f64::INFINITY),
                ..raw()
            },
        ] {
            assert!(bad.clone().validate(Names::API).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn counts_come_before_schedules() {
        // Absurd requests cost nothing: the count is known without building the schedule.
        let huge = RawTiming {
            frames: Some(1 << 40),
            ..raw()
        }
        .validate(Names::API)
        .unwrap();
        assert_eq!(huge.frame_count(32).unwrap(), 1 << 40);
        assert!(huge.schedule(32).is_err());
        let fast = RawTiming {
            fps: Some(1e300),
            readout_us: Some(10.0),
            ..raw()
        }
        .validate(Names::API)
        .unwrap();
        let e = fast.frame_count(32).unwrap_err().to_string();
        assert!(e.contains("fps") && !e.contains("--"), "{e}");
        let slow = RawTiming {
            fps: Some(1.0),
            readout_us: Some(10.0),
            ..raw()
        }
        .validate(Names::CLI)
        .unwrap();
        let e = slow.frame_count(32).unwrap_err().to_string();
        assert!(e.contains("raise --fps"), "{e}");
        // The count agrees with the schedule it announces.
        let ok = RawTiming {
            fps: Some(120_000.0),
            readout_us: Some(10.0),
            ..raw()
        }
        .validate(Names::API)
        .unwrap();
        assert_eq!(
            ok.frame_count(101).unwrap(),
            ok.schedule(101).unwrap().len()
        );
    }

    #[test]
    fn time_lists_are_parsed_strictly() {
        assert_eq!(
            parse_times("times", "0,0.5,1").unwrap(),
            vec![0.0, 0.5, 1.0]
        );
        assert_eq!(parse_times("times", "0.25").unwrap(), vec![0.25]);
        for bad in ["0,,1", "0,1,", ",0.5", " 0.5", "0.5 ", "", "a", "0;1"] {
            let e = parse_times("times", bad).unwrap_err().to_string();
            assert!(e.starts_with("times:"), "{bad:?}: {e}");
        }
    }
}
