//! drsc's integration tests, compiled as one binary (see Cargo.toml `autotests = false`).

mod cli;
mod cli_serve;
mod common;
mod geometric;
mod parity_drsc;
mod parity_encodings;
mod server_rest;
mod server_ws;
mod state_dict;
mod web_e2e;
