//! drsc: dual reversed rolling-shutter correction (SelfDRSC, ICCV 2023) as a library, a CLI and
//! a service. A rig of two rolling-shutter cameras, one reading top-to-bottom (t2b) and one
//! bottom-to-top (b2t), yields pairs from which the network reconstructs global-shutter frames at
//! any scan time inside the readout.
//!
//! # Layout
//! * [`geometry`]: scan-time conventions, distortion/time maps, padding to the size grid.
//! * [`init`]: deterministic and seeded parameter initialisation shared by the networks.
//! * [`net`]: the DRSC network with the official parameter names, presets, deterministic init.
//! * [`warp`]: backward warps (each official variant under its own name).
//! * [`data`]: dataset readers (RS-GOPRO, real rig), training patches, synthetic data.
//! * [`eval`]: PSNR/SSIM with the official protocol, baselines, reports.
//! * [`flow`]: optical flow estimators for the training losses (PWC-Net, weights-free).
//! * [`train`]: self-supervised training (BDWarping, losses, distillation, the loop).
//! * [`geometric`]: the training-free geometric corrector (baseline and weights-free fallback).
//! * [`weights`]: safetensors load/save with self-describing metadata; `.pth` conversion.
//! * [`infer`]: the one correction path: the [`infer::Correct`] trait (prepare a pair, run
//!   batches of units, assemble frames) implemented by the network and the geometric
//!   corrector, and which corrector a request builds.
//! * [`pair`], [`schedule`], [`model_info`]: plain types below `infer` — the RS pair and the
//!   RGB/BGR convention, which calls make which frames, what a corrector reports.
//! * [`imageio`]: decoding (8/16-bit PNG, JPEG, gray or RGB) and encoding frames.
//! * [`device`]: run-time CPU/CUDA selection.
//! * [`simd`]: the run-time switch of the AVX2 loops (`DRSC_SIMD=off`).
//! * [`threads`]: thread budgets (cores from cgroup quotas, split across workers).
//! * [`alloc`]: allocator tunables for the tensor-heavy commands (serve, correct, train, eval, bench).
//! * [`timing`]: frame-time requests (`frames | times | fps + readout_us`) and `frames.json`.
//! * [`video`]: video in and out through ffmpeg (probe, streaming decoder and encoder).
//! * [`rig`]: rig calibration (`rig.json`: orientation, homography, gain/offset), estimation
//!   from static pairs and applying it to b2t images.
//! * [`video_correct`]: two RS videos → a GS video through the engine, in constant memory.
//! * [`engine`]: the worker pool behind the server — one model replica per OS thread, a bounded
//!   queue with cancellation, dynamic batching of same-size calls.
//! * [`server`]: REST, WebSocket, health, metrics and the web page (axum); sees only
//!   [`engine::Infer`]. [`proto`]: the WebSocket protobuf schema. [`client`]: the stream client
//!   and the load generator behind `drsc stream` and `drsc loadtest`.
//! * [`cli`]: the `drsc` command line (thin; all logic lives in the modules above).

pub mod alloc;
pub mod cli;
pub mod client;
pub mod data;
pub mod device;
pub mod engine;
pub mod error;
pub mod eval;
pub mod flow;
pub mod geometric;
pub mod geometry;
pub mod guided;
pub mod imageio;
pub mod infer;
pub mod init;
pub mod model_info;
pub mod net;
pub mod pair;
pub mod proto;
pub mod rig;
pub mod schedule;
pub mod server;
pub mod simd;
pub mod threads;
pub mod timing;
pub mod train;
pub mod video;
pub mod video_correct;
pub mod warp;
pub mod weights;

pub use error::{Error, Result};
