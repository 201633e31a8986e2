//! # vla-tools
//!
//! Offline tools around the runtime: the tiny and synthetic model writers, and the command line.
pub mod tiny;
