//! # iceoryx2 zero-copy service (feature `ipc`)
//!
//! A controller on the same machine hands camera frames to the policy through shared memory and
//! gets actions back, in any language iceoryx2 speaks (Rust, Python, C, C++):
//!
//! - **request-response** `<prefix>/policy`: request [`VlaFrame`], response [`VlaAction`];
//! - **publish-subscribe** for streaming controllers: frames on `<prefix>/frames`, actions on
//!   `<prefix>/actions` (sequence-numbered; a zero action with status `stale` when no frame arrived
//!   within the watchdog, and on shutdown).
//!
//! Both payloads are fixed-layout `#[repr(C)]` structs ([`wire`]): peers must mirror them exactly
//! and use the **same iceoryx2 release** (crate `=0.10.0`, PyPI `iceoryx2==0.10.0`): the
//! shared-memory format is versioned and releases refuse each other.
//!
//! Binary: `vla-ipc-server` (`cargo run -p vla-serve --features ipc --bin vla-ipc-server -- --help`).
pub mod client;
pub mod server;
pub mod wire;

pub use client::{write_frame, FrameSpec, IpcClient, IpcStreamClient};
pub use server::{handle_frame, iox_config, IpcError, IpcOptions, IpcServer, Predict, ServerStats, ServiceNames};
pub use wire::{
    decode_frame, encoding, Status, VlaAction, VlaFrame, ACTION_DIM, FRAME_MAGIC, MAX_IMAGE_BYTES,
    MAX_INSTRUCTION_BYTES, MAX_MESSAGE_BYTES,
};
