//! # vla-tools
//!
//! Offline tools around the runtime: the tiny and synthetic model writers, the inspection report,
//! and the `vla` / `vla-tools` command lines.
pub mod bench;
pub mod error;
pub mod init;
pub mod inspect;
pub mod llama_vocab;
pub mod logging;
pub mod prune;
pub mod sample;
pub mod synthetic;
pub mod tiny;
pub mod writer;

pub use error::{Error, Result};
