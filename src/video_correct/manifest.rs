//! The manifest of a corrected video, written as the frames come (flat memory for any length):
//! the `frames.json` of `drsc correct` extended with the pair each frame comes from and its
//! time in the source video.

use crate::geometric::align_stream::Realignment;
use crate::{Error, Result};
use serde::Serialize;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// One output frame.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct VideoFrameEntry {
    /// Index in the output (video frame number or PNG file number).
    pub index: u64,
    /// The PNG file (frames-folder output only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    /// The input pair (0 = the first pair processed).
    pub pair: u64,
    /// Normalised scan time inside that pair's readout, in [0, 1].
    pub time: f64,
    /// Presentation time of the pair's t2b frame in the t2b video, seconds.
    pub pair_time_s: f64,
    /// Microseconds after the pair's first t2b row, when the readout is known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offset_us: Option<f64>,
    /// `pair_time_s + offset_us/10⁶`: when this GS frame shows the scene, in the t2b video's
    /// clock (when the readout is known).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_s: Option<f64>,
    /// How the pair's b2t frame was resampled onto t2b (a misaligned rig), if it was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub realigned: Option<Realignment>,
}

/// Streams `{ header…, "frames": [ … ], trailer… }` to a file.
#[derive(Debug)]
pub struct ManifestWriter {
    path: PathBuf,
    out: BufWriter<std::fs::File>,
    first: bool,
}

impl ManifestWriter {
    /// Creates the file and writes `header`'s fields (a JSON object) and the opening of the
    /// frame list.
    pub fn create(path: &Path, header: &impl Serialize) -> Result<Self> {
        let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
        let mut w = Self {
            path: path.to_path_buf(),
            out: BufWriter::new(file),
            first: true,
        };
        let head = object_body(header)?;
        let head = if head.is_empty() {
            String::new()
        } else {
            head + ",\n"
        };
        w.put(&format!("{{\n{head}  \"frames\": ["))?;
        Ok(w)
    }

    fn put(&mut self, s: &str) -> Result<()> {
        self.out
            .write_all(s.as_bytes())
            .map_err(|e| Error::io(&self.path, e))
    }

    /// Appends one frame.
    pub fn frame(&mut self, e: &VideoFrameEntry) -> Result<()> {
        let j = serde_json::to_string(e).map_err(|e| Error::InvalidArgument(e.to_string()))?;
        let sep = if self.first { "\n    " } else { ",\n    " };
        self.first = false;
        self.put(&format!("{sep}{j}"))
    }

    /// Closes the frame list, writes `trailer`'s fields and flushes.
    pub fn finish(mut self, trailer: &impl Serialize) -> Result<()> {
        let tail = object_body(trailer)?;
        let close = if self.first { "]" } else { "\n  ]" };
        let tail = if tail.is_empty() {
            "\n".to_string()
        } else {
            format!(",\n{tail}\n")
        };
        self.put(&format!("{close}{tail}}}\n"))?;
        self.out.flush().map_err(|e| Error::io(&self.path, e))
    }
}

/// The fields of a serialised object, pretty-printed and indented, without the braces and
/// the last newline (`""` for an empty object).
fn object_body(v: &impl Serialize) -> Result<String> {
    let s = serde_json::to_string_pretty(v).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    let inner = s
        .trim()
        .strip_prefix('{')
        .and_then(|s| s.strip_suffix('}'))
        .ok_or_else(|| Error::InvalidArgument("manifest header must be an object".into()))?
        .trim_matches('\n');
    if inner.trim().is_empty() {
        return Ok(String::new());
    }
    Ok(inner.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streamed_manifest_is_valid_json() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.json");
        let mut w =
            ManifestWriter::create(&p, &serde_json::json!({"width": 4, "fps": "30"})).unwrap();
        for i in 0..3 {
            w.frame(&VideoFrameEntry {
                index: i,
                file: None,
                pair: i,
                time: 0.5,
                pair_time_s: i as f64 / 30.0,
                offset_us: None,
                time_s: None,
                realigned: None,
            })
            .unwrap();
        }
        w.finish(&serde_json::json!({"pairs": 3, "interrupted": false}))
            .unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        assert_eq!(v["width"], 4);
        assert_eq!(v["frames"].as_array().unwrap().len(), 3);
        assert_eq!(v["frames"][2]["pair"], 2);
        assert_eq!(v["interrupted"], false);
        // No frames and an empty trailer are still valid.
        let q = dir.path().join("e.json");
        let w = ManifestWriter::create(&q, &serde_json::json!({})).unwrap();
        w.finish(&serde_json::json!({})).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&q).unwrap()).unwrap();
        assert_eq!(v["frames"].as_array().unwrap().len(), 0);
    }
}
