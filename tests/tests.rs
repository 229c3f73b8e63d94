//! drsc's integration tests, compiled as one binary (see Cargo.toml `autotests = false`).

mod cli;
mod common;
mod geometric;
mod parity_drsc;
mod parity_encodings;
mod state_dict;
