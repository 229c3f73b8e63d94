//! [`Encoder`]: raw RGB frames into an `ffmpeg` child that writes a video file.

use super::probe::Rational;
use super::process::{ffmpeg_bin, Proc};
use crate::imageio::Depth;
use crate::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{ChildStdin, Stdio};

/// The output codec.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Codec {
    /// H.264 (libx264, yuv420p, `--crf`): plays everywhere; lossy. 16-bit frames are stored
    /// as 10-bit High 10 (yuv420p10le), which fewer players decode.
    #[default]
    H264,
    /// FFV1: lossless RGB (`.mkv`, `.avi`, `.nut`).
    Ffv1,
    /// PNG frames in a container: lossless RGB (`.mkv`, `.mov`, `.avi`, `.nut`).
    Png,
}

impl Codec {
    /// Containers (file extensions) this codec can be written to.
    fn containers(self) -> &'static [&'static str] {
        match self {
            Codec::H264 => &["mp4", "mkv", "mov", "avi", "nut"],
            Codec::Ffv1 => &["mkv", "avi", "nut"],
            Codec::Png => &["mkv", "mov", "avi", "nut"],
        }
    }

    fn name(self) -> &'static str {
        match self {
            Codec::H264 => "h264",
            Codec::Ffv1 => "ffv1",
            Codec::Png => "png",
        }
    }

    /// The depth the GS frames of a source of `bits` per sample get in this codec unless asked
    /// otherwise: a deep source stays 16-bit where the codec stores 16 bits (FFV1 and PNG);
    /// H.264 stores at most 10 ([`Codec::stored_bits`]) and stays 8-bit unless asked, for the
    /// players that lack High 10.
    pub fn default_depth(self, bits: u8) -> Depth {
        match self {
            Codec::H264 => Depth::Eight,
            Codec::Ffv1 | Codec::Png => Depth::keeping(bits),
        }
    }

    /// Bits per sample the file holds for frames of `depth`: 10 for 16-bit frames in H.264.
    pub fn stored_bits(self, depth: Depth) -> u8 {
        match (self, depth) {
            (Codec::H264, Depth::Sixteen) => 10,
            _ => depth.bits(),
        }
    }

    /// ffmpeg output options.
    fn args(self, crf: u8, (w, h): (usize, usize), mp4: bool, depth: Depth) -> Vec<String> {
        let deep = depth == Depth::Sixteen;
        let mut a: Vec<String> = match self {
            Codec::H264 => {
                let mut a: Vec<String> = vec![
                    "-c:v".into(),
                    "libx264".into(),
                    "-preset".into(),
                    "medium".into(),
                    "-crf".into(),
                    crf.to_string(),
                    "-pix_fmt".into(),
                    if deep { "yuv420p10le" } else { "yuv420p" }.into(),
                ];
                if deep {
                    a.extend(["-profile:v".into(), "high10".into()]);
                }
                a
            }
            Codec::Ffv1 => [
                "-c:v",
                "ffv1",
                "-level",
                "3",
                "-pix_fmt",
                if deep { "gbrp16le" } else { "bgr0" },
            ]
            .map(String::from)
            .to_vec(),
            Codec::Png => [
                "-c:v",
                "png",
                "-pix_fmt",
                if deep { "rgb48be" } else { "rgb24" },
            ]
            .map(String::from)
            .to_vec(),
        };
        // 4:2:0 needs even sides: pad one black row/column rather than rescale.
        if self == Codec::H264 && (w % 2 == 1 || h % 2 == 1) {
            a.extend(["-vf".into(), "pad=ceil(iw/2)*2:ceil(ih/2)*2".into()]);
        }
        if mp4 {
            a.extend(["-movflags".into(), "+faststart".into()]);
        }
        a
    }
}

/// Writes frames of one size to a video file through ffmpeg. Call [`Encoder::finish`]: it
/// closes ffmpeg's input and waits for it to write the trailer (the file is playable after it).
pub struct Encoder {
    path: PathBuf,
    proc: Option<Proc>,
    stdin: Option<ChildStdin>,
    frame_bytes: usize,
    written: u64,
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoder")
            .field("path", &self.path)
            .field("written", &self.written)
            .finish()
    }
}

impl Encoder {
    /// Starts ffmpeg writing `path` (overwritten) at `fps`, `width`×`height` 8-bit RGB input.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for a codec the container cannot hold or a CRF above 51,
    /// [`Error::Video`] when ffmpeg is missing.
    pub fn create(
        path: &Path,
        size: (usize, usize),
        fps: Rational,
        codec: Codec,
        crf: u8,
    ) -> Result<Self> {
        Self::create_with_depth(path, size, fps, codec, crf, Depth::Eight)
    }

    /// [`Encoder::create`] for frames of `depth`: 16-bit frames are big-endian `rgb48be`
    /// (the engine's [`crate::engine::Output`]) and stored at 16 bits (FFV1 `gbrp16le`, PNG
    /// `rgb48be`) or, in H.264, at 10 (High 10, `yuv420p10le`).
    ///
    /// # Errors
    /// As [`Encoder::create`].
    pub fn create_with_depth(
        path: &Path,
        (width, height): (usize, usize),
        fps: Rational,
        codec: Codec,
        crf: u8,
        depth: Depth,
    ) -> Result<Self> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        if !codec.containers().contains(&ext.as_str()) {
            return Err(Error::InvalidArgument(format!(
                "{}: codec {} cannot be written to a .{ext} file; use one of: {}",
                path.display(),
                codec.name(),
                codec
                    .containers()
                    .iter()
                    .map(|c| format!(".{c}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        if crf > 51 {
            return Err(Error::InvalidArgument(format!(
                "--crf {crf}: H.264 quality goes from 0 (lossless) to 51"
            )));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let input = match depth {
            Depth::Eight => "rgb24",
            Depth::Sixteen => "rgb48be",
        };
        let mut args: Vec<String> = [
            "-nostdin", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", input,
        ]
        .map(String::from)
        .to_vec();
        args.extend([
            "-s".into(),
            format!("{width}x{height}"),
            "-framerate".into(),
            fps.to_string(),
            "-i".into(),
            "-".into(),
        ]);
        args.extend(codec.args(crf, (width, height), ext == "mp4" || ext == "mov", depth));
        args.push(path.display().to_string());
        let bin = ffmpeg_bin();
        let mut proc = Proc::spawn(&bin, &args, Stdio::piped(), Stdio::null())?;
        let stdin = proc.child.stdin.take();
        Ok(Self {
            path: path.to_path_buf(),
            proc: Some(proc),
            stdin,
            frame_bytes: width * height * depth.bytes_per_pixel(),
            written: 0,
        })
    }

    /// Appends one frame (interleaved RGB: `H·W·3` bytes, or `H·W·6` big-endian at 16 bits).
    ///
    /// # Errors
    /// [`Error::InvalidImage`] for a frame of another size; [`Error::Video`] when ffmpeg has
    /// failed (with its message).
    pub fn write_frame(&mut self, rgb: &[u8]) -> Result<()> {
        if rgb.len() != self.frame_bytes {
            return Err(Error::InvalidImage(format!(
                "{}: frame of {} bytes, the video's frames have {}",
                self.path.display(),
                rgb.len(),
                self.frame_bytes
            )));
        }
        let Some(stdin) = self.stdin.as_mut() else {
            return Err(Error::Video(format!(
                "{}: the encoder is already finished",
                self.path.display()
            )));
        };
        if let Err(e) = stdin.write_all(rgb) {
            // ffmpeg exited: its message says why.
            self.stdin = None;
            if let Some(mut p) = self.proc.take() {
                p.wait(&self.path.display().to_string())?;
            }
            return Err(Error::Video(format!(
                "{}: writing to ffmpeg: {e}",
                self.path.display()
            )));
        }
        self.written += 1;
        Ok(())
    }

    /// Frames written so far.
    pub fn written(&self) -> u64 {
        self.written
    }

    /// Closes ffmpeg's input and waits until the file is complete.
    ///
    /// # Errors
    /// [`Error::Video`] when ffmpeg fails.
    pub fn finish(mut self) -> Result<u64> {
        drop(self.stdin.take());
        if let Some(mut p) = self.proc.take() {
            p.wait(&self.path.display().to_string())?;
        }
        Ok(self.written)
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        // Dropped without finish (an error elsewhere): still close the input and let ffmpeg
        // finalise what it has, so that the partial file is playable.
        drop(self.stdin.take());
        if let Some(mut p) = self.proc.take() {
            let _ = p.child.wait();
        }
    }
}
