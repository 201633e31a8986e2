//! # vla-runtime
//!
//! Loads an OpenVLA-architecture checkpoint (the Hugging Face directory layout, dense or DWIP-pruned
//! with per-layer widths and fewer layers) and turns one camera image plus one instruction into one
//! 7-D end-effector action.
pub mod error;
pub mod image;

pub use error::{Error, Result};
