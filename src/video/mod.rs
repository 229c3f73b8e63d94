//! Video in and out through ffmpeg: [`probe`] reads a stream's size, rate and length with
//! `ffprobe`, [`Decoder`] streams decoded frames as raw RGB from an `ffmpeg` child, [`Encoder`]
//! feeds raw RGB frames to another one.
//!
//! Why spawned processes and not bindings: ffmpeg is the field's codec layer and every rig's
//! recordings open with it, but the Rust bindings (`ffmpeg-next`, `ffmpeg-sys`) tie the build to
//! one libav* major version and its headers (`libavcodec-dev` & co., clang for bindgen). A pipe
//! of raw `rgb24` frames costs one copy per frame — nothing next to a correction — and needs only
//! the `ffmpeg` binary at run time, whichever version the system ships. Children run in their
//! own process group, so a Ctrl-C reaches drsc only, which then closes the encoder's stdin
//! cleanly (a playable file) instead of having ffmpeg killed mid-write.
//!
//! `DRSC_FFMPEG` and `DRSC_FFPROBE` name other binaries (default `ffmpeg`, `ffprobe` on `PATH`).

mod decode;
mod encode;
mod probe;
mod process;

pub use decode::Decoder;
pub use encode::{Codec, Encoder};
pub use probe::{probe, Rational, VideoInfo};
pub use process::{ffmpeg_bin, ffprobe_bin};
