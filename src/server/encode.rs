//! Response formats of `POST /v1/correct`: zip (default), multipart/mixed, APNG, GIF, JSON.

use crate::engine::Output;
use crate::imageio::Depth;
use crate::timing::{FrameEntry, FramesJson};
use crate::{Error, Result};
use base64::Engine as _;
use serde::Serialize;
use std::io::{Cursor, Write};

/// What the client asked for (`format` parameter or `Accept`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `application/zip`: `frame_000.png…` + `frames.json`.
    Zip,
    /// `multipart/mixed`: one PNG part per frame, its index and time in headers.
    Multipart,
    /// `image/apng`: an animated PNG preview.
    Apng,
    /// `image/gif`: an animated GIF preview (256 colours).
    Gif,
    /// `application/json`: the manifest with base64 PNGs.
    Json,
}

impl Format {
    /// From the `format` parameter.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for an unknown name.
    pub fn from_param(s: &str) -> Result<Self> {
        Ok(match s.trim().to_ascii_lowercase().as_str() {
            "zip" => Self::Zip,
            "multipart" | "mixed" => Self::Multipart,
            "apng" | "png" => Self::Apng,
            "gif" => Self::Gif,
            "json" => Self::Json,
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown format {other:?} (expected zip, multipart, apng, gif or json)"
                )))
            }
        })
    }

    /// The first media type of an `Accept` header that drsc produces; zip otherwise.
    pub fn from_accept(accept: &str) -> Self {
        for item in accept.split(',') {
            let mt = item
                .split(';')
                .next()
                .unwrap_or("")
                .trim()
                .to_ascii_lowercase();
            match mt.as_str() {
                "application/zip" => return Self::Zip,
                "multipart/mixed" => return Self::Multipart,
                "image/apng" => return Self::Apng,
                "image/gif" => return Self::Gif,
                "application/json" => return Self::Json,
                _ => {}
            }
        }
        Self::Zip
    }

    pub fn content_type(self) -> &'static str {
        match self {
            Self::Zip => "application/zip",
            Self::Multipart => "multipart/mixed",
            Self::Apng => "image/apng",
            Self::Gif => "image/gif",
            Self::Json => "application/json",
        }
    }
}

/// An encoded response body.
#[derive(Debug)]
pub struct Encoded {
    /// Full `Content-Type` (with the boundary for multipart).
    pub content_type: String,
    pub body: Vec<u8>,
}

/// An encoder failed on frames the engine produced: a server fault (500), never the client's.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
#[error("cannot encode the frames ({what}): {reason}")]
pub struct EncodeError {
    pub what: &'static str,
    pub reason: String,
}

/// `Result` of the encoders.
pub type EncodeResult<T> = std::result::Result<T, EncodeError>;

fn enc_err(what: &'static str, e: impl std::fmt::Display) -> EncodeError {
    EncodeError {
        what,
        reason: e.to_string(),
    }
}

/// One frame (interleaved RGB8) as PNG, fast compression.
pub fn png_frame(rgb: &[u8], w: usize, h: usize) -> EncodeResult<Vec<u8>> {
    png_frame_of(rgb, w, h, Depth::Eight)
}

/// One frame of `depth` (interleaved RGB; 16-bit big-endian) as PNG, fast compression.
pub fn png_frame_of(rgb: &[u8], w: usize, h: usize, depth: Depth) -> EncodeResult<Vec<u8>> {
    crate::imageio::png_interleaved(rgb, w, h, depth, true).map_err(|e| enc_err("png encoder", e))
}

/// Every frame of `out` as PNG of its depth ([`par_frames`]).
pub fn png_frames(out: &Output) -> EncodeResult<Vec<Vec<u8>>> {
    par_frames(&out.frames, |rgb| {
        png_frame_of(rgb, out.width, out.height, out.depth)
    })
}

/// The 8-bit previews (APNG, GIF) refuse 16-bit frames (the API asks for PNG frames first).
fn eight_bit(out: &Output, what: &'static str) -> EncodeResult<()> {
    match out.depth {
        Depth::Eight => Ok(()),
        Depth::Sixteen => Err(enc_err(what, "16-bit frames (an 8-bit preview format)")),
    }
}

/// `encode` of every frame, in order, in parallel on scoped threads, one per available core at
/// most (the frames are independent, so one answer's latency no longer adds up its frames'
/// encodings). Not rayon's pool: its idle threads spin for a while after the work, on the cores
/// the engine's next job needs.
pub fn par_frames<F>(frames: &[Vec<u8>], encode: F) -> EncodeResult<Vec<Vec<u8>>>
where
    F: Fn(&[u8]) -> EncodeResult<Vec<u8>> + Sync,
{
    let n = frames.len();
    let threads = crate::threads::available_cores().clamp(1, n.max(1));
    let per = n.div_ceil(threads).max(1);
    let run = |part: &[Vec<u8>]| -> EncodeResult<Vec<Vec<u8>>> {
        part.iter().map(|rgb| encode(rgb)).collect()
    };
    let mut parts = frames.chunks(per);
    let first = parts.next().unwrap_or(&[]);
    std::thread::scope(|sc| {
        let rest: Vec<_> = parts.map(|c| sc.spawn(|| run(c))).collect();
        let mut all = run(first)?;
        for h in rest {
            let part = h.join().unwrap_or_else(|_| {
                Err(EncodeError {
                    what: "frame encoder",
                    reason: "an encoder thread panicked".into(),
                })
            })?;
            all.extend(part);
        }
        Ok(all)
    })
}

/// One frame as JPEG (quality 90).
pub fn jpeg_frame(rgb: &[u8], w: usize, h: usize) -> EncodeResult<Vec<u8>> {
    let mut out = Vec::new();
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90);
    image::ImageEncoder::write_image(enc, rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| enc_err("jpeg encoder", e))?;
    Ok(out)
}

/// Encodes `out` in `format`; `manifest` describes the frames.
///
/// # Errors
/// Encoder failures (not expected for valid frames).
pub fn encode(out: &Output, manifest: &FramesJson, format: Format) -> EncodeResult<Encoded> {
    let (w, h) = (out.width, out.height);
    let body = match format {
        Format::Zip => zip_body(out, manifest)?,
        Format::Multipart => {
            let boundary = format!("drsc-frames-{:016x}", rand_u64());
            let body = multipart_body(out, manifest, &boundary)?;
            return Ok(Encoded {
                content_type: format!("multipart/mixed; boundary={boundary}"),
                body,
            });
        }
        Format::Apng => apng_body(out)?,
        Format::Gif => gif_body(out)?,
        Format::Json => {
            #[derive(Serialize)]
            struct JsonFrame<'a> {
                #[serde(flatten)]
                entry: &'a FrameEntry,
                png_base64: String,
            }
            #[derive(Serialize)]
            struct JsonBody<'a> {
                width: usize,
                height: usize,
                #[serde(skip_serializing_if = "Option::is_none")]
                readout_us: Option<f64>,
                model: &'a crate::model_info::ModelInfo,
                bits: u8,
                frames: Vec<JsonFrame<'a>>,
                #[serde(skip_serializing_if = "Option::is_none")]
                realigned: Option<crate::geometry::Realignment>,
                #[serde(skip_serializing_if = "Option::is_none")]
                sync_offset: Option<f64>,
            }
            let b64 = base64::engine::general_purpose::STANDARD;
            let frames = manifest
                .frames
                .iter()
                .zip(png_frames(out)?)
                .map(|(entry, png)| JsonFrame {
                    entry,
                    png_base64: b64.encode(png),
                })
                .collect();
            serde_json::to_vec(&JsonBody {
                width: w,
                height: h,
                readout_us: manifest.readout_us,
                model: &manifest.model,
                bits: manifest.bits,
                frames,
                realigned: manifest.realigned,
                sync_offset: manifest.sync_offset,
            })
            .map_err(|e| enc_err("json", e))?
        }
    };
    Ok(Encoded {
        content_type: format.content_type().into(),
        body,
    })
}

fn zip_body(out: &Output, manifest: &FramesJson) -> EncodeResult<Vec<u8>> {
    use zip::write::FileOptions;
    let mut z = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let stored = FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (entry, png) in manifest.frames.iter().zip(png_frames(out)?) {
        z.start_file(entry.file.as_str(), stored)
            .map_err(|e| enc_err("zip", e))?;
        z.write_all(&png).map_err(|e| enc_err("zip", e))?;
    }
    z.start_file(
        "frames.json",
        FileOptions::default().compression_method(zip::CompressionMethod::Deflated),
    )
    .map_err(|e| enc_err("zip", e))?;
    z.write_all(manifest.to_json().as_bytes())
        .map_err(|e| enc_err("zip", e))?;
    Ok(z.finish().map_err(|e| enc_err("zip", e))?.into_inner())
}

fn multipart_body(out: &Output, manifest: &FramesJson, boundary: &str) -> EncodeResult<Vec<u8>> {
    let mut body = Vec::new();
    for (entry, png) in manifest.frames.iter().zip(png_frames(out)?) {
        let mut head = format!(
            "--{boundary}\r\nContent-Type: image/png\r\nContent-Disposition: attachment; \
             filename=\"{}\"\r\nContent-Length: {}\r\nX-Frame-Index: {}\r\nX-Frame-Time: {}\r\n",
            entry.file,
            png.len(),
            entry.index,
            entry.time
        );
        if let Some(us) = entry.offset_us {
            head.push_str(&format!("X-Frame-Offset-Us: {us}\r\n"));
        }
        head.push_str("\r\n");
        body.extend_from_slice(head.as_bytes());
        body.extend_from_slice(&png);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    Ok(body)
}

/// Preview frame delay: 10 frames per second.
const PREVIEW_DELAY_MS: u16 = 100;

fn apng_body(out: &Output) -> EncodeResult<Vec<u8>> {
    eight_bit(out, "apng")?;
    let mut buf = Vec::new();
    let mut enc = png::Encoder::new(&mut buf, out.width as u32, out.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let n = out.frames.len() as u32;
    enc.set_animated(n, 0).map_err(|e| enc_err("apng", e))?;
    enc.set_frame_delay(PREVIEW_DELAY_MS, 1000)
        .map_err(|e| enc_err("apng", e))?;
    let mut wr = enc.write_header().map_err(|e| enc_err("apng", e))?;
    for f in &out.frames {
        wr.write_image_data(f).map_err(|e| enc_err("apng", e))?;
    }
    wr.finish().map_err(|e| enc_err("apng", e))?;
    Ok(buf)
}

fn gif_body(out: &Output) -> EncodeResult<Vec<u8>> {
    use image::codecs::gif::{GifEncoder, Repeat};
    eight_bit(out, "gif")?;
    let mut buf = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut buf, 10);
        enc.set_repeat(Repeat::Infinite)
            .map_err(|e| enc_err("gif", e))?;
        for f in &out.frames {
            let rgba: Vec<u8> = f
                .chunks_exact(3)
                .flat_map(|p| [p[0], p[1], p[2], 255])
                .collect();
            let img = image::RgbaImage::from_raw(out.width as u32, out.height as u32, rgba)
                .ok_or_else(|| enc_err("gif", "frame buffer size"))?;
            let frame = image::Frame::from_parts(
                img,
                0,
                0,
                image::Delay::from_numer_denom_ms(u32::from(PREVIEW_DELAY_MS), 1),
            );
            enc.encode_frame(frame).map_err(|e| enc_err("gif", e))?;
        }
    }
    Ok(buf)
}

/// A boundary salt; uniqueness per response is all that is needed.
fn rand_u64() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64),
    );
    h.finish()
}

#[cfg(test)]
mod tests {
    use super::Format;

    #[test]
    fn accept_negotiation() {
        assert_eq!(Format::from_accept("*/*"), Format::Zip);
        assert_eq!(
            Format::from_accept("text/html, application/json;q=0.9"),
            Format::Json
        );
        assert_eq!(Format::from_accept("image/gif"), Format::Gif);
        assert_eq!(Format::from_param("MIXED").unwrap(), Format::Multipart);
        assert!(Format::from_param("tiff").is_err());
    }

    /// The frames come back in order, each the PNG of its own pixels, however many threads
    /// share them (7 frames: more than the cores here, not a multiple of them).
    #[test]
    fn png_frames_keep_order_and_content() {
        use crate::engine::{Output, Timing};
        use crate::imageio::Depth;
        let (w, h) = (5usize, 3usize);
        let frames: Vec<Vec<u8>> = (0..7u8)
            .map(|k| {
                (0..w * h * 3)
                    .map(|i| (i as u8).wrapping_mul(k + 1))
                    .collect()
            })
            .collect();
        let out = Output {
            width: w,
            height: h,
            frames: frames.clone(),
            depth: Depth::Eight,
            times: (0..7).map(|k| k as f64 / 6.0).collect(),
            timing: Timing::default(),
            rig: Default::default(),
        };
        let pngs = super::png_frames(&out).unwrap();
        assert_eq!(pngs.len(), 7);
        for (png, want) in pngs.iter().zip(&frames) {
            let px = crate::imageio::decode_pixels(png, "frame").unwrap();
            assert_eq!((px.width, px.height), (w, h));
            assert_eq!(&px.to_rgb().to_rgb8(), want);
        }
        let none = Output {
            frames: vec![],
            times: vec![],
            ..out.clone()
        };
        assert!(super::png_frames(&none).unwrap().is_empty());
        // 16-bit frames: 16-bit PNGs of the same samples; no 8-bit preview of them.
        let deep = Output {
            frames: frames.iter().map(|f| f.repeat(2)).collect(),
            depth: Depth::Sixteen,
            ..out.clone()
        };
        for (png, f) in super::png_frames(&deep).unwrap().iter().zip(&deep.frames) {
            let img = image::load_from_memory(png).unwrap();
            assert_eq!(img.color(), image::ColorType::Rgb16);
            let be: Vec<u8> = img
                .to_rgb16()
                .into_raw()
                .iter()
                .flat_map(|v| v.to_be_bytes())
                .collect();
            assert_eq!(&be, f);
        }
        assert!(super::apng_body(&deep).is_err() && super::gif_body(&deep).is_err());
    }
}
