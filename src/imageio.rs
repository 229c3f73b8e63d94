//! Image decoding and encoding at the edges of drsc.
//!
//! Inputs: PNG (8- or 16-bit, gray, gray+alpha, RGB, RGBA), JPEG, TIFF (8-, 16-bit or float
//! samples: what machine-vision camera software writes), BMP and WebP. Everything becomes a
//! planar RGB `f32` image in [0, 1] (alpha is dropped, gray is replicated; 16-bit and float
//! sources keep 16 bits). Outputs are 8-bit RGB, or 16-bit PNG ([`Depth::Sixteen`]) so that a
//! 16-bit source's precision reaches the frames.
//! The network works in BGR internally; that convention lives in [`crate::pair`], not here.

use crate::{Error, Result};
use image::{DynamicImage, ImageFormat};
use std::io::Cursor;
use std::path::Path;
use tch::{Kind, Tensor};

/// A decoded image: planar RGB `f32` in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    /// `[3, H, W]` row-major planes R, G, B.
    pub data: Vec<f32>,
    /// Bits per sample of the source (8 or 16).
    pub source_bits: u8,
}

impl RgbImage {
    /// As a `[3, H, W]` f32 tensor on the CPU (RGB).
    pub fn to_tensor(&self) -> Tensor {
        Tensor::from_slice(&self.data).view([3, self.height as i64, self.width as i64])
    }

    /// From a `[3, H, W]` tensor (RGB, values clamped to [0, 1]).
    pub fn from_tensor(t: &Tensor) -> Result<Self> {
        let s = t.size();
        if s.len() != 3 || s[0] != 3 {
            return Err(Error::InvalidImage(format!(
                "expected a [3, H, W] image tensor, got {s:?}"
            )));
        }
        let data: Vec<f32> = Vec::<f32>::try_from(
            t.to_device(tch::Device::Cpu)
                .to_kind(Kind::Float)
                .clamp(0.0, 1.0)
                .contiguous()
                .view([-1]),
        )?;
        Ok(Self {
            width: s[2] as usize,
            height: s[1] as usize,
            data,
            source_bits: 8,
        })
    }

    /// Interleaved 8-bit RGB (`round(255·v)`), the official uint8 conversion.
    pub fn to_rgb8(&self) -> Vec<u8> {
        let n = self.width * self.height;
        let mut out = vec![0u8; n * 3];
        for c in 0..3 {
            for i in 0..n {
                out[i * 3 + c] = (self.data[c * n + i].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        out
    }

    /// Builds from interleaved 8-bit RGB.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Self> {
        let n = width * height;
        if rgb.len() != n * 3 {
            return Err(Error::InvalidImage(format!(
                "{width}x{height} RGB needs {} bytes, got {}",
                n * 3,
                rgb.len()
            )));
        }
        let mut data = vec![0f32; n * 3];
        for i in 0..n {
            for c in 0..3 {
                data[c * n + i] = rgb[i * 3 + c] as f32 / 255.0;
            }
        }
        Ok(Self {
            width,
            height,
            data,
            source_bits: 8,
        })
    }
}

/// Samples of a [`Pixels`] image, interleaved RGB.
#[derive(Debug, Clone, PartialEq)]
pub enum Samples {
    U8(Vec<u8>),
    /// 16-bit sources keep their precision until a worker converts them.
    U16(Vec<u16>),
}

/// A decoded image in its compact source form: interleaved RGB, 8 or 16 bits per sample. What
/// the engine queues (a quarter of the memory of [`RgbImage`]'s f32 planes for 8-bit inputs);
/// converted to f32 only on the worker, by [`Pixels::to_tensor`].
#[derive(Debug, Clone, PartialEq)]
pub struct Pixels {
    pub width: usize,
    pub height: usize,
    pub samples: Samples,
}

impl Pixels {
    /// From interleaved 8-bit RGB.
    pub fn from_rgb8(width: usize, height: usize, rgb: Vec<u8>) -> Result<Self> {
        if rgb.len() != width * height * 3 {
            return Err(Error::InvalidImage(format!(
                "{width}x{height} RGB needs {} bytes, got {}",
                width * height * 3,
                rgb.len()
            )));
        }
        Ok(Self {
            width,
            height,
            samples: Samples::U8(rgb),
        })
    }

    /// Memory held by the samples, bytes.
    pub fn bytes(&self) -> usize {
        match &self.samples {
            Samples::U8(v) => v.len(),
            Samples::U16(v) => v.len() * 2,
        }
    }

    /// Bits per sample of the source (8 or 16).
    pub fn source_bits(&self) -> u8 {
        match self.samples {
            Samples::U8(_) => 8,
            Samples::U16(_) => 16,
        }
    }

    /// As a `[3, H, W]` f32 RGB tensor in [0, 1] on the CPU (`v/255` or `v/65535`, exactly as
    /// [`decode`] computes [`RgbImage`]).
    pub fn to_tensor(&self) -> Tensor {
        // Converted here rather than by libtorch ops (cast, divide, permute): one pass, and no
        // intra-op thread pool woken for the geometric corrector, which runs on its own.
        self.to_rgb().to_tensor()
    }

    /// As planar f32 ([`RgbImage`]).
    pub fn to_rgb(&self) -> RgbImage {
        let n = self.width * self.height;
        let mut data = vec![0f32; 3 * n];
        match &self.samples {
            Samples::U8(v) => {
                for i in 0..n {
                    for c in 0..3 {
                        data[c * n + i] = v[i * 3 + c] as f32 / 255.0;
                    }
                }
            }
            Samples::U16(v) => {
                for i in 0..n {
                    for c in 0..3 {
                        data[c * n + i] = v[i * 3 + c] as f32 / 65535.0;
                    }
                }
            }
        }
        RgbImage {
            width: self.width,
            height: self.height,
            data,
            source_bits: self.source_bits(),
        }
    }
}

/// Decodes image bytes ([`INPUT_EXTENSIONS`]) into the compact [`Pixels`] form. `what` names
/// the input in errors.
pub fn decode_pixels(bytes: &[u8], what: &str) -> Result<Pixels> {
    let img = decode_dynamic(bytes, what)?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let samples = if is_deep(&img) {
        Samples::U16(img.to_rgb16().into_raw())
    } else {
        Samples::U8(img.to_rgb8().into_raw())
    };
    Ok(Pixels {
        width,
        height,
        samples,
    })
}

/// The input formats, as named in errors.
const READS: &str = "PNG, JPEG, TIFF, BMP and WebP";

/// File extensions of the input formats (lower case), for folders of pairs.
pub const INPUT_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "tif", "tiff", "bmp", "webp"];

/// Input formats drsc accepts, from the bytes' signature (not the file name).
pub fn sniff_format(bytes: &[u8]) -> Result<ImageFormat> {
    match image::guess_format(bytes) {
        Ok(
            f @ (ImageFormat::Png
            | ImageFormat::Jpeg
            | ImageFormat::Tiff
            | ImageFormat::Bmp
            | ImageFormat::WebP),
        ) => Ok(f),
        Ok(f) => Err(Error::UnsupportedFormat(format!(
            "{f:?} (drsc reads {READS})"
        ))),
        Err(_) => Err(Error::UnsupportedFormat(format!(
            "unrecognised signature (drsc reads {READS})"
        ))),
    }
}

/// More than 8 bits per sample (16-bit integer or float): kept at 16 bits.
fn is_deep(img: &DynamicImage) -> bool {
    matches!(
        img,
        DynamicImage::ImageLuma16(_)
            | DynamicImage::ImageLumaA16(_)
            | DynamicImage::ImageRgb16(_)
            | DynamicImage::ImageRgba16(_)
            | DynamicImage::ImageRgb32F(_)
            | DynamicImage::ImageRgba32F(_)
    )
}

/// Decodes image bytes ([`INPUT_EXTENSIONS`]). `what` names the input in error messages.
pub fn decode(bytes: &[u8], what: &str) -> Result<RgbImage> {
    Ok(from_dynamic(decode_dynamic(bytes, what)?))
}

fn decode_dynamic(bytes: &[u8], what: &str) -> Result<DynamicImage> {
    let format = sniff_format(bytes).map_err(|e| match e {
        Error::UnsupportedFormat(m) => Error::UnsupportedFormat(format!("{what}: {m}")),
        other => other,
    })?;
    image::load_from_memory_with_format(bytes, format).map_err(|e| Error::Decode {
        what: what.to_string(),
        reason: e.to_string(),
    })
}

fn from_dynamic(img: DynamicImage) -> RgbImage {
    let bits = if is_deep(&img) { 16 } else { 8 };
    let (w, h) = (img.width() as usize, img.height() as usize);
    let n = w * h;
    let mut data = vec![0f32; 3 * n];
    if bits == 16 {
        let rgb = img.to_rgb16();
        for (i, p) in rgb.pixels().enumerate() {
            for c in 0..3 {
                data[c * n + i] = p.0[c] as f32 / 65535.0;
            }
        }
    } else {
        let rgb = img.to_rgb8();
        for (i, p) in rgb.pixels().enumerate() {
            for c in 0..3 {
                data[c * n + i] = p.0[c] as f32 / 255.0;
            }
        }
    }
    RgbImage {
        width: w,
        height: h,
        data,
        source_bits: bits,
    }
}

/// Reads and decodes an image file.
pub fn read(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode(&bytes, &path.display().to_string())
}

/// Encodes 8-bit RGB as PNG.
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>> {
    encode(img, ImageFormat::Png)
}

/// Bits per sample of output frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Depth {
    /// 8-bit RGB (`round(255·v)`): every format.
    #[default]
    Eight,
    /// 16-bit RGB (`round(65535·v)`): PNG only; keeps what a 16-bit source resolves.
    Sixteen,
}

impl Depth {
    /// 8 or 16.
    pub fn bits(self) -> u8 {
        match self {
            Self::Eight => 8,
            Self::Sixteen => 16,
        }
    }

    /// Bytes of one interleaved RGB pixel (3 or 6).
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Eight => 3,
            Self::Sixteen => 6,
        }
    }

    /// The depth that keeps a source of `bits` per sample: 16 above 8.
    pub fn keeping(bits: u8) -> Self {
        if bits > 8 {
            Self::Sixteen
        } else {
            Self::Eight
        }
    }

    /// From `8` or `16` (`what` names the parameter in the error).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for anything else.
    pub fn parse(s: &str, what: &str) -> Result<Self> {
        match s.trim() {
            "8" => Ok(Self::Eight),
            "16" => Ok(Self::Sixteen),
            other => Err(Error::InvalidArgument(format!(
                "{what} {other:?}: expected 8 or 16 (bits per sample of the frames)"
            ))),
        }
    }
}

/// A sample in [0, 1] as 16 bits, `round(65535·v)` (clamped).
#[inline]
pub fn to_u16(v: f32) -> u16 {
    (f64::from(v.clamp(0.0, 1.0)) * 65535.0).round() as u16
}

impl RgbImage {
    /// Interleaved 16-bit RGB, big-endian (PNG's byte order), `round(65535·v)`.
    pub fn to_rgb16_be(&self) -> Vec<u8> {
        let n = self.width * self.height;
        let mut out = vec![0u8; n * 6];
        for c in 0..3 {
            for i in 0..n {
                let b = to_u16(self.data[c * n + i]).to_be_bytes();
                out[i * 6 + c * 2..i * 6 + c * 2 + 2].copy_from_slice(&b);
            }
        }
        out
    }
}

/// Interleaved RGB `rgb` (8-bit, or 16-bit big-endian for [`Depth::Sixteen`]) of a `w × h`
/// frame as PNG; `fast` trades size for speed (the server's choice).
///
/// # Errors
/// [`Error::InvalidImage`] if `rgb` is not `w·h` pixels of that depth; encoder failures.
pub fn png_interleaved(
    rgb: &[u8],
    w: usize,
    h: usize,
    depth: Depth,
    fast: bool,
) -> Result<Vec<u8>> {
    if rgb.len() != w * h * depth.bytes_per_pixel() {
        return Err(Error::InvalidImage(format!(
            "a {w}x{h} {}-bit RGB frame needs {} bytes, got {}",
            depth.bits(),
            w * h * depth.bytes_per_pixel(),
            rgb.len()
        )));
    }
    let fail = |e: png::EncodingError| Error::Decode {
        what: "png encoder".into(),
        reason: e.to_string(),
    };
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(match depth {
        Depth::Eight => png::BitDepth::Eight,
        Depth::Sixteen => png::BitDepth::Sixteen,
    });
    if fast {
        enc.set_compression(png::Compression::Fast);
    }
    let mut wr = enc.write_header().map_err(fail)?;
    wr.write_image_data(rgb).map_err(fail)?;
    wr.finish().map_err(fail)?;
    Ok(out)
}

/// Writes a frame as a PNG file of `depth` bits per sample.
pub fn write_png_depth(img: &RgbImage, path: &Path, depth: Depth) -> Result<()> {
    let bytes = match depth {
        Depth::Eight => encode_png(img)?,
        Depth::Sixteen => png_interleaved(&img.to_rgb16_be(), img.width, img.height, depth, false)?,
    };
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// Encodes 8-bit RGB as JPEG (quality 90).
pub fn encode_jpeg(img: &RgbImage) -> Result<Vec<u8>> {
    let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.to_rgb8())
        .ok_or_else(|| Error::InvalidImage("frame buffer size mismatch".into()))?;
    let mut out = Vec::new();
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90);
    buf.write_with_encoder(enc).map_err(|e| Error::Decode {
        what: "jpeg encoder".into(),
        reason: e.to_string(),
    })?;
    Ok(out)
}

fn encode(img: &RgbImage, format: ImageFormat) -> Result<Vec<u8>> {
    let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.to_rgb8())
        .ok_or_else(|| Error::InvalidImage("frame buffer size mismatch".into()))?;
    let mut out = Cursor::new(Vec::new());
    buf.write_to(&mut out, format).map_err(|e| Error::Decode {
        what: format!("{format:?} encoder"),
        reason: e.to_string(),
    })?;
    Ok(out.into_inner())
}

/// Writes a frame as a PNG file.
pub fn write_png(img: &RgbImage, path: &Path) -> Result<()> {
    let bytes = encode_png(img)?;
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_bytes(img: DynamicImage) -> Vec<u8> {
        let mut c = Cursor::new(Vec::new());
        img.write_to(&mut c, ImageFormat::Png).unwrap();
        c.into_inner()
    }

    #[test]
    fn decodes_gray_16bit_and_rgba() {
        let g = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(4, 3, |x, _| {
            image::Luma([(x * 20000) as u16])
        });
        let img = decode(&png_bytes(DynamicImage::ImageLuma16(g)), "g16").unwrap();
        assert_eq!((img.width, img.height, img.source_bits), (4, 3, 16));
        let n = 12;
        assert!((img.data[1] - 20000.0 / 65535.0).abs() < 1e-7);
        assert_eq!(img.data[1], img.data[n + 1]);
        assert_eq!(img.data[1], img.data[2 * n + 1]);
        let rgba = image::RgbaImage::from_fn(2, 2, |_, _| image::Rgba([255, 0, 51, 7]));
        let img = decode(&png_bytes(DynamicImage::ImageRgba8(rgba)), "rgba").unwrap();
        assert_eq!(img.data[0], 1.0);
        assert_eq!(img.data[4], 0.0);
        assert_eq!(img.data[8], 0.2);
    }

    fn encoded(img: &DynamicImage, format: ImageFormat) -> Vec<u8> {
        let mut c = Cursor::new(Vec::new());
        img.write_to(&mut c, format).unwrap();
        c.into_inner()
    }

    /// TIFF (8-, 16-bit and float), BMP and WebP decode to exactly what the same pixels give
    /// as PNG, with their depth; the format comes from the signature.
    #[test]
    fn decodes_tiff_bmp_and_webp_like_png() {
        let rgb16 = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(7, 5, |x, y| {
            image::Rgb([
                (x * 9000) as u16,
                (y * 13000 + 1) as u16,
                65535 - (x * y) as u16,
            ])
        });
        let deep = DynamicImage::ImageRgb16(rgb16);
        let rgb8 = DynamicImage::ImageRgb8(deep.to_rgb8());
        let gray8 = DynamicImage::ImageLuma8(deep.to_luma8());
        let cases = [
            (&deep, ImageFormat::Tiff, 16),
            (&rgb8, ImageFormat::Tiff, 8),
            (&gray8, ImageFormat::Tiff, 8),
            (&rgb8, ImageFormat::Bmp, 8),
            (&rgb8, ImageFormat::WebP, 8),
        ];
        for (img, format, bits) in cases {
            let bytes = encoded(img, format);
            assert_eq!(sniff_format(&bytes).unwrap(), format);
            let got = decode(&bytes, "x").unwrap();
            let want = decode(&png_bytes(img.clone()), "png").unwrap();
            assert_eq!(got, want, "{format:?}");
            assert_eq!(got.source_bits, bits, "{format:?}");
            assert_eq!(
                decode_pixels(&bytes, "x").unwrap().to_rgb(),
                want,
                "{format:?}"
            );
        }
        // Float samples (scientific TIFFs) keep 16 bits.
        let f = DynamicImage::ImageRgb32F(deep.to_rgb32f());
        let got = decode_pixels(&encoded(&f, ImageFormat::Tiff), "f32").unwrap();
        assert_eq!(got.source_bits(), 16);
        let want = decode(&png_bytes(deep.clone()), "png").unwrap();
        let err = got
            .to_rgb()
            .data
            .iter()
            .zip(&want.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(err <= 1.0 / 65535.0, "float TIFF off by {err}");
    }

    #[test]
    fn rejects_other_formats_and_garbage() {
        match decode(b"GIF89a....", "x") {
            Err(Error::UnsupportedFormat(m)) => assert!(m.contains("TIFF"), "{m}"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            decode(b"hello", "x"),
            Err(Error::UnsupportedFormat(_))
        ));
        let mut png = png_bytes(DynamicImage::ImageRgb8(image::RgbImage::new(8, 8)));
        png.truncate(40);
        assert!(matches!(decode(&png, "x"), Err(Error::Decode { .. })));
        // Truncated TIFF, BMP and WebP files: a decode error naming the input, never a panic.
        let img = DynamicImage::ImageRgb8(image::RgbImage::from_fn(16, 12, |x, y| {
            image::Rgb([(x * 15) as u8, (y * 20) as u8, 7])
        }));
        for format in [ImageFormat::Tiff, ImageFormat::Bmp, ImageFormat::WebP] {
            let mut bytes = encoded(&img, format);
            bytes.truncate(bytes.len() / 2);
            for r in [
                decode(&bytes, "cam0").map(|_| ()),
                decode_pixels(&bytes, "cam0").map(|_| ()),
            ] {
                match r {
                    Err(Error::Decode { what, .. }) => assert_eq!(what, "cam0", "{format:?}"),
                    other => panic!("{format:?}: {other:?}"),
                }
            }
        }
    }

    #[test]
    fn decodes_jpeg() {
        let rgb: Vec<u8> = (0..16 * 8 * 3).map(|i| (i % 7 * 30) as u8).collect();
        let img = RgbImage::from_rgb8(16, 8, &rgb).unwrap();
        let jpg = encode_jpeg(&img).unwrap();
        assert_eq!(sniff_format(&jpg).unwrap(), ImageFormat::Jpeg);
        let back = decode(&jpg, "jpg").unwrap();
        assert_eq!((back.width, back.height, back.source_bits), (16, 8, 8));
        let err: f32 = back
            .data
            .iter()
            .zip(&img.data)
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / img.data.len() as f32;
        assert!(err < 0.1, "mean JPEG error {err}");
    }

    #[test]
    fn pixels_convert_exactly_like_the_planar_decode() {
        let g = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(5, 3, |x, y| {
            image::Rgb([(x * 9000) as u16, (y * 20000) as u16, 65535])
        });
        let bytes = png_bytes(DynamicImage::ImageRgb16(g));
        let px = decode_pixels(&bytes, "g16").unwrap();
        assert_eq!(
            (px.width, px.height, px.source_bits(), px.bytes()),
            (5, 3, 16, 90)
        );
        let planar = decode(&bytes, "g16").unwrap();
        assert_eq!(px.to_rgb(), planar);
        assert!(px.to_tensor().equal(&planar.to_tensor()));
        let rgb: Vec<u8> = (0..4 * 2 * 3).map(|i| (i * 11) as u8).collect();
        let px = decode_pixels(
            &png_bytes(DynamicImage::ImageRgb8(
                image::RgbImage::from_raw(4, 2, rgb.clone()).unwrap(),
            )),
            "rgb",
        )
        .unwrap();
        assert_eq!(px.samples, Samples::U8(rgb.clone()));
        assert!(px
            .to_tensor()
            .equal(&RgbImage::from_rgb8(4, 2, &rgb).unwrap().to_tensor()));
        assert!(Pixels::from_rgb8(4, 2, vec![0; 5]).is_err());
    }

    #[test]
    fn rgb8_round_trip() {
        let rgb: Vec<u8> = (0..2 * 3 * 3).map(|i| (i * 13) as u8).collect();
        let img = RgbImage::from_rgb8(3, 2, &rgb).unwrap();
        assert_eq!(img.to_rgb8(), rgb);
        let back = decode(&encode_png(&img).unwrap(), "png").unwrap();
        assert_eq!(back.to_rgb8(), rgb);
    }

    /// A 16-bit source written at [`Depth::Sixteen`] reads back sample for sample; at 8 bits
    /// it would lose the low byte.
    #[test]
    fn sixteen_bit_frames_round_trip_through_png() {
        let rgb16 = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(5, 3, |x, y| {
            image::Rgb([
                (x * 13001 + y) as u16,
                (y * 20001 + 7) as u16,
                65535 - x as u16,
            ])
        });
        let img = decode(&png_bytes(DynamicImage::ImageRgb16(rgb16.clone())), "rgb16").unwrap();
        assert_eq!(Depth::keeping(img.source_bits), Depth::Sixteen);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.png");
        write_png_depth(&img, &path, Depth::Sixteen).unwrap();
        let back = image::open(&path).unwrap();
        assert_eq!(back.color(), image::ColorType::Rgb16);
        assert_eq!(back.to_rgb16().into_raw(), rgb16.into_raw());
        write_png_depth(&img, &path, Depth::Eight).unwrap();
        assert_eq!(image::open(&path).unwrap().color(), image::ColorType::Rgb8);
        assert!(png_interleaved(&[0; 10], 5, 3, Depth::Sixteen, true).is_err());
        assert_eq!(Depth::parse(" 16", "depth").unwrap(), Depth::Sixteen);
        let e = Depth::parse("12", "depth").unwrap_err().to_string();
        assert!(e.contains("depth") && e.contains("8 or 16"), "{e}");
    }
}
