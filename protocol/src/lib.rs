//! Everything two processes of a run must agree on.
//!
//! - [`config`]: the TOML run configuration every process reads (serde,
//!   unknown keys rejected, errors naming the file and the key).
//!
//! This crate sits at the bottom of the workspace and depends on no other
//! crate of ours.

pub mod config;

pub use config::{Config, ConfigError};
