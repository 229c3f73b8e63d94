//! `ffprobe`: size, frame rate, length and codec of a video's first video stream.

use super::process::{ffprobe_bin, Proc};
use crate::{Error, Result};
use serde::Serialize;
use std::io::Read;
use std::path::Path;
use std::process::Stdio;

/// A frame rate as ffmpeg states it (`30000/1001`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Rational {
    pub num: u64,
    pub den: u64,
}

impl Rational {
    /// Parses `"30000/1001"` or `"25"`; `None` for `0/0` and malformed text.
    pub fn parse(s: &str) -> Option<Self> {
        let (n, d) = match s.split_once('/') {
            Some((n, d)) => (n.trim().parse().ok()?, d.trim().parse().ok()?),
            None => (s.trim().parse().ok()?, 1),
        };
        (n > 0 && d > 0).then_some(Self { num: n, den: d })
    }

    /// The closest rational with denominator ≤ 1001·1000 to a positive rate (e.g. `--fps`).
    pub fn from_f64(v: f64) -> Option<Self> {
        if !(v.is_finite() && v > 0.0 && v < 1e9) {
            return None;
        }
        let den = 1000u64;
        let num = (v * den as f64).round() as u64;
        (num > 0).then(|| {
            let g = gcd(num, den);
            Self {
                num: num / g,
                den: den / g,
            }
        })
    }

    pub fn as_f64(self) -> f64 {
        self.num as f64 / self.den as f64
    }

    /// `self · k`.
    pub fn times(self, k: u64) -> Self {
        let g = gcd(self.num * k, self.den);
        Self {
            num: self.num * k / g,
            den: self.den / g,
        }
    }
}

impl std::fmt::Display for Rational {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.den == 1 {
            write!(f, "{}", self.num)
        } else {
            write!(f, "{}/{}", self.num, self.den)
        }
    }
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 {
        a.max(1)
    } else {
        gcd(b, a % b)
    }
}

/// What [`probe`] found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VideoInfo {
    pub width: usize,
    pub height: usize,
    /// The stream's frame rate (`r_frame_rate`, else `avg_frame_rate`).
    pub fps: Rational,
    /// Frames in the stream (packets counted by ffprobe).
    pub frames: u64,
    pub codec: String,
    /// Bits per sample of the decoded pictures (8; 10, 12 or 16 for deep sources such as
    /// `yuv420p10le` or FFV1 `gbrp16le`), from `bits_per_raw_sample`, else the pixel format.
    pub bits: u8,
}

#[derive(serde::Deserialize)]
struct Probe {
    #[serde(default)]
    streams: Vec<ProbeStream>,
}

#[derive(serde::Deserialize)]
struct ProbeStream {
    codec_name: Option<String>,
    width: Option<usize>,
    height: Option<usize>,
    r_frame_rate: Option<String>,
    avg_frame_rate: Option<String>,
    nb_read_packets: Option<String>,
    nb_frames: Option<String>,
    pix_fmt: Option<String>,
    bits_per_raw_sample: Option<String>,
}

/// Bits per sample of an ffmpeg pixel format name: the depth it states (`yuv420p10le` 10,
/// `gbrp16le` and `gray16be` 16, `rgb48be` and `rgba64le` 16, `p010le` 10), else 8 (`nv12`,
/// `nv16`, `rgb24` name chroma layouts or bits per pixel, not per sample).
fn pix_fmt_bits(name: &str) -> u8 {
    let n = name.trim_end_matches("le").trim_end_matches("be");
    if ["rgb48", "bgr48", "rgba64", "bgra64"]
        .iter()
        .any(|p| n.starts_with(p))
    {
        return 16;
    }
    if n.starts_with("nv") {
        return if n == "nv20" { 10 } else { 8 };
    }
    let digits = n.len() - n.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    let tail = &n[n.len() - digits..];
    // Semi-planar p010 / p016 / p210 / p416: the last two digits.
    let tail = if n.len() == 4 && n.starts_with('p') {
        &tail[1..]
    } else {
        tail
    };
    match tail.parse::<u8>() {
        Ok(b) if (9..=16).contains(&b) => b,
        _ => 8,
    }
}

/// Probes the first video stream of `path` (any container ffmpeg reads).
///
/// # Errors
/// [`Error::Video`] when ffprobe is missing, the file cannot be read, has no video stream or
/// no usable frame rate.
pub fn probe(path: &Path) -> Result<VideoInfo> {
    if !path.is_file() {
        return Err(Error::Video(format!(
            "{}: no such video file",
            path.display()
        )));
    }
    let args: Vec<String> = [
        "-v",
        "error",
        "-select_streams",
        "v:0",
        "-count_packets",
        "-show_entries",
        "stream=codec_name,width,height,r_frame_rate,avg_frame_rate,nb_read_packets,nb_frames,\
         pix_fmt,bits_per_raw_sample",
        "-of",
        "json",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([path.display().to_string()])
    .collect();
    let bin = ffprobe_bin();
    let mut p = Proc::spawn(&bin, &args, Stdio::null(), Stdio::piped())?;
    let mut out = String::new();
    if let Some(mut s) = p.child.stdout.take() {
        s.read_to_string(&mut out)
            .map_err(|e| Error::Video(format!("{}: reading ffprobe: {e}", path.display())))?;
    }
    p.wait(&path.display().to_string())?;
    parse(&out).map_err(|m| Error::Video(format!("{}: {m}", path.display())))
}

fn parse(json: &str) -> std::result::Result<VideoInfo, String> {
    let p: Probe =
        serde_json::from_str(json).map_err(|e| format!("unreadable ffprobe output ({e})"))?;
    let s = p
        .streams
        .into_iter()
        .next()
        .ok_or("no video stream (is it an audio file or an image?)")?;
    let (width, height) = match (s.width, s.height) {
        (Some(w), Some(h)) if w > 0 && h > 0 => (w, h),
        _ => return Err("the video stream has no frame size".into()),
    };
    let fps = [&s.r_frame_rate, &s.avg_frame_rate]
        .into_iter()
        .flatten()
        .find_map(|r| Rational::parse(r))
        .ok_or("the video stream states no frame rate")?;
    let frames = [&s.nb_read_packets, &s.nb_frames]
        .into_iter()
        .flatten()
        .find_map(|n| n.parse::<u64>().ok())
        .unwrap_or(0);
    let bits = s
        .bits_per_raw_sample
        .as_deref()
        .and_then(|b| b.parse::<u8>().ok())
        .filter(|b| (1..=32).contains(b))
        .unwrap_or_else(|| s.pix_fmt.as_deref().map_or(8, pix_fmt_bits));
    Ok(VideoInfo {
        width,
        height,
        fps,
        frames,
        codec: s.codec_name.unwrap_or_default(),
        bits,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rationals() {
        assert_eq!(
            Rational::parse("30000/1001"),
            Some(Rational {
                num: 30000,
                den: 1001
            })
        );
        assert_eq!(
            Rational::parse("25").map(|r| r.to_string()),
            Some("25".into())
        );
        assert_eq!(Rational::parse("0/0"), None);
        assert_eq!(Rational::parse("x"), None);
        assert_eq!(
            Rational::from_f64(29.97).map(|r| r.to_string()),
            Some("2997/100".into())
        );
        assert_eq!(
            Rational::parse("30").map(|r| r.times(9).to_string()),
            Some("270".into())
        );
        assert_eq!(Rational::from_f64(-1.0), None);
    }

    #[test]
    fn parses_ffprobe_json() {
        let j = r#"{"streams":[{"codec_name":"h264","width":64,"height":48,
            "r_frame_rate":"30/1","avg_frame_rate":"30/1","nb_read_packets":"12"}]}"#;
        let v = parse(j).unwrap();
        assert_eq!((v.width, v.height, v.frames, v.bits), (64, 48, 12, 8));
        let deep = r#"{"streams":[{"width":64,"height":48,"r_frame_rate":"30/1",
            "pix_fmt":"yuv420p10le","bits_per_raw_sample":"10"}]}"#;
        assert_eq!(parse(deep).unwrap().bits, 10);
        let deep = r#"{"streams":[{"width":64,"height":48,"r_frame_rate":"30/1",
            "pix_fmt":"rgb48be"}]}"#;
        assert_eq!(parse(deep).unwrap().bits, 16);
        for (f, b) in [
            ("yuv420p", 8),
            ("gray", 8),
            ("bgr0", 8),
            ("yuv444p12le", 12),
            ("gbrp16le", 16),
            ("gray16be", 16),
            ("rgba64le", 16),
            ("p010le", 10),
            ("rgb24", 8),
            ("nv12", 8),
        ] {
            assert_eq!(pix_fmt_bits(f), b, "{f}");
        }
        assert_eq!(v.fps.as_f64(), 30.0);
        assert!(parse(r#"{"streams":[]}"#)
            .unwrap_err()
            .contains("no video stream"));
        let no_rate = r#"{"streams":[{"width":64,"height":48,"r_frame_rate":"0/0"}]}"#;
        assert!(parse(no_rate).unwrap_err().contains("frame rate"));
    }
}
