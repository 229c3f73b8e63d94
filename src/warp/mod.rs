//! Backward warps (sampling an image at `p + flow(p)`).
//!
//! The official code has several backward warps that differ in their `align_corners` and border
//! handling (SELFDRSC.md §3.1, §5.4 and the PWC-internal one). Each gets its own, distinctly named
//! function here so that no call site can pick the wrong one.

pub mod backward;

pub use backward::{base_grid, multi_warp_clamped, warp_clamped};
