//! drsc's integration tests, compiled as one binary (see Cargo.toml `autotests = false`).

mod common;
mod convert_aux;
mod data_layouts;
mod parity_bdwarp;
mod parity_drsc;
mod parity_encodings;
mod parity_loss;
mod parity_pwc;
mod parity_train;
mod state_dict;
mod train_smoke;
