//! Rolling-shutter geometry: which row is exposed when, the maps the network and the
//! self-supervised losses read (SELFDRSC.md §2), and padding to the network's size grid.
//!
//! Time convention used throughout drsc: a *normalised scan time* `t ∈ [0, 1]` is measured on the
//! t2b readout: `t = 0` is the moment the first (top) row of the t2b image is exposed, `t = 1` the
//! moment its last row is. The b2t camera reads the same instants bottom-up, so its row `r` is
//! exposed at `1 − r/(H−1)`. A GS frame at time `t` corresponds to the *reference row*
//! `ref = t·(H−1)` (a real number, not an integer row).

pub mod encodings;
pub mod padding;
pub mod realignment;

pub use encodings::{
    distortion_b2t, distortion_t2b, encoding_tensor, ref_rows, row_map_tensor, time_map_b2t,
    time_map_t2b, TimeMap,
};
pub use padding::{crop_hw, pad_hw, padded_size, PadMode, SIZE_MULTIPLE};
pub use realignment::Realignment;
