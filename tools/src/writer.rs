//! Writes a model directory in the Hugging Face OpenVLA layout: bf16 safetensors (one file, or
//! shards plus `model.safetensors.index.json`), tensor data produced lazily one tensor at a time so
//! a 15 GB checkpoint never has to fit in memory. The directory is written under a temporary name and
//! renamed at the end, so an interrupted run leaves no half-written model.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use half::bf16;
use indicatif::{ProgressBar, ProgressStyle};
use safetensors::{Dtype, View};
use vla_runtime::schema::TensorSpec;

use crate::error::{io, Error, Result};

/// Produces the bf16 values of one tensor.
pub trait TensorSource: Sync {
    fn values(&self, t: &TensorSpec) -> Vec<bf16>;
}

impl<F: Fn(&TensorSpec) -> Vec<bf16> + Sync> TensorSource for F {
    fn values(&self, t: &TensorSpec) -> Vec<bf16> {
        self(t)
    }
}

struct Lazy<'a> {
    spec: &'a TensorSpec,
    src: &'a dyn TensorSource,
    bar: &'a ProgressBar,
}

impl View for Lazy<'_> {
    fn dtype(&self) -> Dtype {
        Dtype::BF16
    }
    fn shape(&self) -> &[usize] {
        &self.spec.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        let v = self.src.values(self.spec);
        self.bar.inc(self.data_len() as u64);
        let mut bytes = Vec::with_capacity(v.len() * 2);
        for x in v {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        Cow::Owned(bytes)
    }
    fn data_len(&self) -> usize {
        self.spec.numel() * 2
    }
}

/// Splits tensors (in model order) into shards of at most `max_shard_bytes` each.
pub fn plan_shards(tensors: &[TensorSpec], max_shard_bytes: Option<usize>) -> Vec<Vec<&TensorSpec>> {
    let Some(max) = max_shard_bytes else { return vec![tensors.iter().collect()] };
    let mut shards: Vec<Vec<&TensorSpec>> = vec![Vec::new()];
    let mut size = 0;
    for t in tensors {
        let b = t.numel() * 2;
        if size + b > max && !shards.last().is_some_and(Vec::is_empty) {
            shards.push(Vec::new());
            size = 0;
        }
        size += b;
        if let Some(s) = shards.last_mut() {
            s.push(t);
        }
    }
    shards
}

/// Writes the weights of `tensors` into `dir` (which must exist). With one shard the file is
/// `model.safetensors`; with more, `model-0000i-of-0000n.safetensors` plus the index.
pub fn write_weights(
    dir: &Path,
    tensors: &[TensorSpec],
    src: &dyn TensorSource,
    max_shard_bytes: Option<usize>,
    progress: bool,
) -> Result<()> {
    let shards = plan_shards(tensors, max_shard_bytes);
    let total: usize = tensors.iter().map(|t| t.numel() * 2).sum();
    let bar = if progress { ProgressBar::new(total as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {bytes}/{total_bytes} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("writing weights");
    let n = shards.len();
    let mut weight_map = BTreeMap::new();
    for (i, shard) in shards.iter().enumerate() {
        let name = if n == 1 {
            "model.safetensors".to_string()
        } else {
            format!("model-{:05}-of-{:05}.safetensors", i + 1, n)
        };
        let path = dir.join(&name);
        let views: Vec<(String, Lazy)> =
            shard.iter().map(|t| (t.name.clone(), Lazy { spec: t, src, bar: &bar })).collect();
        let meta = Some([("format".to_string(), "pt".to_string())].into_iter().collect());
        safetensors::serialize_to_file(views, meta, &path)
            .map_err(|e| Error::Write { path: path.clone(), msg: e.to_string() })?;
        set_readable(&path)?;
        for t in shard {
            weight_map.insert(t.name.clone(), name.clone());
        }
    }
    bar.finish_and_clear();
    if n > 1 {
        let index = serde_json::json!({ "metadata": { "total_size": total }, "weight_map": weight_map });
        write_json(&dir.join("model.safetensors.index.json"), &index)?;
    }
    Ok(())
}

/// safetensors writes files with mode 0600; model directories are meant to be shared.
fn set_readable(path: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o644)).map_err(io(path))?;
    }
    Ok(())
}

pub fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| Error::Usage(e.to_string()))?;
    std::fs::write(path, text + "\n").map_err(io(path))
}

pub fn write_text(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).map_err(io(path))
}

/// A directory written under a temporary sibling name and moved into place by [`finish`](Self::finish).
pub struct StagedDir {
    pub tmp: PathBuf,
    out: PathBuf,
}

impl StagedDir {
    pub fn new(out: &Path) -> Result<Self> {
        let name = out.file_name().ok_or_else(|| Error::Usage(format!("{}: not a directory name", out.display())))?;
        let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(io(parent))?;
        let tmp = parent.join(format!(".{}.partial-{}", name.to_string_lossy(), std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        Ok(StagedDir { tmp, out: out.to_path_buf() })
    }

    /// Replaces `out` with the finished directory.
    pub fn finish(self) -> Result<PathBuf> {
        if self.out.exists() {
            std::fs::remove_dir_all(&self.out).map_err(io(&self.out))?;
        }
        std::fs::rename(&self.tmp, &self.out).map_err(io(&self.out))?;
        Ok(self.out.clone())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if self.tmp.exists() {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}
