//! What several integration tests share: the tiny model written into a fresh directory and loaded
//! on the CPU backend.
// Each test crate compiles this module and uses only part of it.
#![allow(dead_code)]

use std::path::PathBuf;

use vla_runtime::backend::cpu::Cpu;
use vla_runtime::config::ModelSpec;
use vla_runtime::model::{OpenVla, Workspace};
use vla_runtime::policy::open_checkpoint;
use vla_tools::tiny::{write_tiny, Variant};

/// A tiny model on the CPU with a workspace; `dir` lives as long as `_tmp`.
pub struct Tiny {
    pub _tmp: tempfile::TempDir,
    pub dir: PathBuf,
    pub spec: ModelSpec,
    pub model: OpenVla<Cpu>,
    pub ws: Workspace<Cpu>,
}

/// Writes the tiny model of `variant` (seed 0) and loads it, planned for prompts of `max_text`
/// ids and 7 generated tokens.
pub fn tiny_on_cpu(variant: Variant, max_text: usize) -> Tiny {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    write_tiny(&dir, 0, variant).unwrap();
    let (_, spec, ck) = open_checkpoint(&dir).unwrap();
    let model = OpenVla::load(&Cpu, &ck, &spec).unwrap();
    let ws = model.workspace(&Cpu, max_text, 7).unwrap();
    Tiny { _tmp: tmp, dir, spec, model, ws }
}
