//! Backward warps (sampling an image at `p + flow(p)`) and forward splatting.
//!
//! The official code has several backward warps that differ in their `align_corners` and border
//! handling (SELFDRSC.md §3.1, §5.4 and the PWC-internal one). Each gets its own, distinctly named
//! function here so that no call site can pick the wrong one:
//!
//! | function | used by | grid | padding | mask |
//! |---|---|---|---|---|
//! | [`warp_clamped`] | the DRSC network (§3.1) | clamped, `align_corners=true` | (border) | none |
//! | [`warp_border_masked`] | BDWarping losses (§5.4) | `align_corners=false` | border | ones > 0.999 |
//! | [`warp_zeros_masked`] | PWC-Net (§5.2) | `align_corners=false` | zeros | ones > 0.999 |
//!
//! [`splat`](mod@splat) holds the Gaussian forward splatting and the complementary flow reversal (§5.3);
//! [`cubic`] the bicubic weights of the plain-Rust resampling (rig warp, realignment).

pub mod backward;
pub mod cubic;
pub mod splat;

pub use backward::{
    base_grid, multi_warp_clamped, warp_border_masked, warp_clamped, warp_zeros_masked,
};
pub use splat::{cfr, splat};
