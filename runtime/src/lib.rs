//! # vla-runtime
//!
//! Loads an OpenVLA-architecture checkpoint (the Hugging Face directory layout, dense or DWIP-pruned
//! with per-layer widths and fewer layers) and turns one camera image plus one instruction into one
//! 7-D end-effector action.
//!
//! ```no_run
//! use vla_runtime::{Device, Policy, image::RgbImage};
//! # fn main() -> vla_runtime::Result<()> {
//! let mut policy = Policy::load("openvla-7b", Device::Cpu)?;
//! let action = policy.predict(&RgbImage::open("frame.png")?, "put the eggplant in the basket")?;
//! assert_eq!(action.values.len(), 7);
//! # Ok(()) }
//! ```
pub mod action;
pub mod backend;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod image;
pub mod model;
pub mod policy;
pub mod prompt;
pub mod rng;
pub mod schema;

pub use action::Action;
pub use error::{Error, Result};
pub use policy::{Device, Policy, PolicyOptions, Prediction};
