//! [`Decoder`]: one video's frames, decoded by an `ffmpeg` child into raw RGB on a pipe.

use super::probe::{probe, VideoInfo};
use super::process::{ffmpeg_bin, Proc};
use crate::imageio::{Depth, Pixels, Samples};
use crate::{Error, Result};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{ChildStdout, Stdio};

/// Streams the frames of a video's first video stream as interleaved RGB, one at a time
/// (nothing but the frame being read is held in memory; the pipe buffers at most a few): 8-bit,
/// or 16-bit little-endian (`rgb48le`) for a source of more than 8 bits per sample, so that a
/// 10- or 12-bit camera's precision reaches the corrector.
pub struct Decoder {
    path: PathBuf,
    pub info: VideoInfo,
    proc: Option<Proc>,
    out: Option<ChildStdout>,
    frame_bytes: usize,
}

impl std::fmt::Debug for Decoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Decoder")
            .field("path", &self.path)
            .field("info", &self.info)
            .finish()
    }
}

impl Decoder {
    /// Probes `path` and starts decoding at `start` seconds (frame-accurate: ffmpeg decodes
    /// from the preceding key frame and drops what comes before), for at most `duration`
    /// seconds.
    ///
    /// # Errors
    /// [`Error::Video`] when ffmpeg/ffprobe are missing or the file is not a readable video.
    pub fn open(path: &Path, start: Option<f64>, duration: Option<f64>) -> Result<Self> {
        let info = probe(path)?;
        let deep = Depth::keeping(info.bits) == Depth::Sixteen;
        let mut args: Vec<String> = vec!["-nostdin".into(), "-v".into(), "error".into()];
        if let Some(s) = start.filter(|s| *s > 0.0) {
            args.extend(["-ss".into(), format!("{s}")]);
        }
        args.extend(["-i".into(), path.display().to_string()]);
        if let Some(d) = duration {
            args.extend(["-t".into(), format!("{d}")]);
        }
        args.extend(
            [
                "-map",
                "0:v:0",
                "-fps_mode",
                "passthrough",
                "-f",
                "rawvideo",
                "-pix_fmt",
                if deep { "rgb48le" } else { "rgb24" },
                "-",
            ]
            .map(String::from),
        );
        let bin = ffmpeg_bin();
        let mut proc = Proc::spawn(&bin, &args, Stdio::null(), Stdio::piped())?;
        let out = proc.child.stdout.take();
        Ok(Self {
            path: path.to_path_buf(),
            frame_bytes: info.width * info.height * Depth::keeping(info.bits).bytes_per_pixel(),
            info,
            proc: Some(proc),
            out,
        })
    }

    /// The next frame as [`Pixels`] (8- or 16-bit samples, as decoded), `None` at the end.
    ///
    /// # Errors
    /// As [`Decoder::next_frame`].
    pub fn next_pixels(&mut self) -> Result<Option<Pixels>> {
        let (w, h) = (self.info.width, self.info.height);
        Ok(match self.next_frame()? {
            None => None,
            Some(raw) if Depth::keeping(self.info.bits) == Depth::Sixteen => Some(Pixels {
                width: w,
                height: h,
                samples: Samples::U16(
                    raw.chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]]))
                        .collect(),
                ),
            }),
            Some(raw) => Some(Pixels::from_rgb8(w, h, raw)?),
        })
    }

    /// The next frame's raw bytes (`H·W·3`, or `H·W·6` little-endian for a deep source; rows
    /// top to bottom), `None` at the end of the stream.
    ///
    /// # Errors
    /// [`Error::Video`] when ffmpeg fails (with its message) or the stream ends inside a frame.
    pub fn next_frame(&mut self) -> Result<Option<Vec<u8>>> {
        let Some(out) = self.out.as_mut() else {
            return Ok(None);
        };
        let mut buf = vec![0u8; self.frame_bytes];
        let mut got = 0;
        while got < buf.len() {
            match out.read(&mut buf[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(Error::Video(format!(
                        "{}: reading decoded frames: {e}",
                        self.path.display()
                    )))
                }
            }
        }
        if got == buf.len() {
            return Ok(Some(buf));
        }
        self.out = None;
        if let Some(mut p) = self.proc.take() {
            p.wait(&self.path.display().to_string())?;
        }
        if got > 0 {
            return Err(Error::Video(format!(
                "{}: the decoded stream ended inside a frame ({got} of {} bytes)",
                self.path.display(),
                self.frame_bytes
            )));
        }
        Ok(None)
    }

    /// Reads and discards `n` frames; the number actually skipped (fewer at the end).
    pub fn skip(&mut self, n: u64) -> Result<u64> {
        for i in 0..n {
            if self.next_frame()?.is_none() {
                return Ok(i);
            }
        }
        Ok(n)
    }
}
