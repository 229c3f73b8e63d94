//! drsc's integration tests, compiled as one binary (see Cargo.toml `autotests = false`).

mod cli;
mod cli_serve;
mod common;
mod convert_aux;
mod data_layouts;
mod default_model;
mod engine;
mod eval_cli;
mod geometric;
mod layering;
mod parity_bdwarp;
mod parity_drsc;
mod parity_encodings;
mod parity_loss;
mod parity_pwc;
mod parity_train;
mod precision;
mod rig;
mod server_auth;
mod server_memory;
mod server_rest;
mod server_ws;
mod state_dict;
mod train_smoke;
mod video;
mod web_e2e;
