//! Random-weight checkpoints with the exact names, shapes and shard layout of any config (for
//! OpenVLA-7B: 982 tensors, 15.08 GB in three shards), for memory and speed measurements without the
//! real weights.

use std::path::Path;

use tracing::info;
use vla_runtime::config::OpenVlaConfig;
use vla_runtime::schema::{model_tensors, TensorSpec};

use crate::error::{io, Result};
use crate::init::random_tensor;
use crate::tiny::write_model_files;
use crate::writer::{write_weights, StagedDir};

/// The conversion script's shard size ("7GB", decimal).
pub const HF_SHARD_BYTES: usize = 7_000_000_000;

/// Writes a synthetic checkpoint for `config_path` into `out`.
pub fn write_synthetic(
    config_path: &Path,
    out: &Path,
    seed: u64,
    shard_bytes: Option<usize>,
    progress: bool,
) -> Result<()> {
    let cfg = OpenVlaConfig::load(config_path)?;
    let spec = cfg.spec(config_path)?;
    let tensors = model_tensors(&spec);
    let bytes: usize = tensors.iter().map(|t| t.numel() * 2).sum();
    info!(tensors = tensors.len(), gb = bytes as f64 / 1e9, out = %out.display(), "writing synthetic checkpoint");
    let stage = StagedDir::new(out)?;
    let dir = stage.tmp.clone();
    let src = |t: &TensorSpec| random_tensor(seed, t);
    write_weights(&dir, &tensors, &src, shard_bytes, progress)?;
    write_model_files(&dir, &cfg, seed)?;
    std::fs::metadata(&dir).map_err(io(&dir))?;
    stage.finish()?;
    Ok(())
}
