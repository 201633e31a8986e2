//! Safetensors checkpoints, single-file or sharded (`model.safetensors.index.json`), memory-mapped so
//! weights are read in place (zero copy) and only the pages that are used become resident.
//!
//! Every header is parsed and validated here, with errors that name the shard and the tensor: a
//! truncated shard, offsets that do not match dtype × shape ("lying header"), overlapping or
//! out-of-range data, an index that points at a missing file or tensor.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use half::{bf16, f16};
use memmap2::Mmap;
use serde::Deserialize;

use crate::error::{Error, Result};
use crate::schema::TensorSpec;

/// Element type of a stored tensor (the ones the runtime reads).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    BF16,
    F16,
    F32,
}

impl Dtype {
    pub fn size(self) -> usize {
        match self {
            Dtype::BF16 | Dtype::F16 => 2,
            Dtype::F32 => 4,
        }
    }
    fn parse(s: &str) -> Option<Dtype> {
        match s {
            "BF16" => Some(Dtype::BF16),
            "F16" => Some(Dtype::F16),
            "F32" => Some(Dtype::F32),
            _ => None,
        }
    }
}

/// One mapped shard.
#[derive(Debug)]
pub struct Shard {
    pub path: PathBuf,
    map: Mmap,
    data_start: usize,
}

/// A tensor in a mapped shard: dtype, shape and where its bytes are.
#[derive(Debug, Clone)]
pub struct TensorRef {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    shard: Arc<Shard>,
    begin: usize,
    end: usize,
}

impl TensorRef {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn file(&self) -> &Path {
        &self.shard.path
    }
    /// The raw little-endian bytes, straight from the mapping.
    pub fn bytes(&self) -> &[u8] {
        &self.shard.map[self.shard.data_start + self.begin..self.shard.data_start + self.end]
    }
    /// Zero-copy bf16 view when the tensor is bf16 and aligned.
    pub fn as_bf16(&self) -> Option<&[bf16]> {
        match self.dtype {
            Dtype::BF16 => bytemuck::try_cast_slice(self.bytes()).ok(),
            _ => None,
        }
    }
    /// Zero-copy f32 view when the tensor is f32 and aligned.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match self.dtype {
            Dtype::F32 => bytemuck::try_cast_slice(self.bytes()).ok(),
            _ => None,
        }
    }
    /// Converts rows `r0..r1` (of the tensor seen as `[shape[0], rest]`) to f32 into `out`.
    pub fn rows_to_f32(&self, r0: usize, r1: usize, out: &mut [f32]) {
        let cols = if self.shape.is_empty() { 1 } else { self.numel() / self.shape[0].max(1) };
        let (a, b) = (r0 * cols, r1 * cols);
        debug_assert_eq!(out.len(), b - a);
        let bytes = self.bytes();
        let es = self.dtype.size();
        match self.dtype {
            Dtype::BF16 => match self.as_bf16() {
                Some(s) => out.iter_mut().zip(&s[a..b]).for_each(|(o, v)| *o = v.to_f32()),
                None => decode_unaligned(&bytes[a * es..b * es], out, |x| bf16::from_le_bytes(x).to_f32()),
            },
            Dtype::F16 => decode_unaligned(&bytes[a * es..b * es], out, |x| f16::from_le_bytes(x).to_f32()),
            Dtype::F32 => match self.as_f32() {
                Some(s) => out.copy_from_slice(&s[a..b]),
                None => out.iter_mut().zip(bytes[a * 4..b * 4].chunks_exact(4)).for_each(|(o, c)| {
                    *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                }),
            },
        }
    }
    /// The whole tensor as an owned f32 vector (used for small tensors: norms, biases, embeddings).
    pub fn to_f32_vec(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.numel()];
        let rows = self.shape.first().copied().unwrap_or(1);
        if !self.shape.is_empty() {
            self.rows_to_f32(0, rows, &mut v);
        } else {
            self.rows_to_f32(0, 1, &mut v);
        }
        v
    }
}

fn decode_unaligned(bytes: &[u8], out: &mut [f32], f: impl Fn([u8; 2]) -> f32) {
    out.iter_mut().zip(bytes.chunks_exact(2)).for_each(|(o, c)| *o = f([c[0], c[1]]));
}

#[derive(Deserialize)]
struct RawInfo {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: (usize, usize),
}

#[derive(Deserialize)]
struct Index {
    weight_map: BTreeMap<String, String>,
}

/// All tensors of a model directory.
#[derive(Debug)]
pub struct Checkpoint {
    pub dir: PathBuf,
    pub tensors: HashMap<String, TensorRef>,
    pub shards: Vec<Arc<Shard>>,
}

/// Largest header we accept (the real shards have ~100 kB headers).
const MAX_HEADER: usize = 100 << 20;

impl Checkpoint {
    /// Maps `model.safetensors` or the shards named by `model.safetensors.index.json`.
    pub fn open(dir: &Path) -> Result<Self> {
        let index_path = dir.join("model.safetensors.index.json");
        let single = dir.join("model.safetensors");
        let mut tensors = HashMap::new();
        let mut shards = Vec::new();
        if index_path.exists() {
            let text = std::fs::read_to_string(&index_path).map_err(|e| Error::io(&index_path, e))?;
            let index: Index =
                serde_json::from_str(&text).map_err(|source| Error::Json { path: index_path.clone(), source })?;
            let mut by_file: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
            for (name, file) in &index.weight_map {
                by_file.entry(file.as_str()).or_default().push(name.as_str());
            }
            // Every named shard must exist before any is opened: otherwise a missing shard would be
            // reported as "tensor in this shard but not mapped here" by a shard opened before it.
            for file in by_file.keys() {
                if file.contains('/') || file.contains("..") {
                    return Err(Error::config(&index_path, format!("shard name `{file}` must be a plain file name")));
                }
                let path = dir.join(file);
                if !path.exists() {
                    return Err(Error::MissingFile { path, what: "safetensors shard named by the index" });
                }
            }
            for (file, names) in by_file {
                let path = dir.join(file);
                let (shard, found) = open_shard(&path)?;
                for n in &names {
                    if !found.contains_key(*n) {
                        return Err(Error::st(
                            &path,
                            format!("the index maps tensor `{n}` to this shard, but its header does not contain it"),
                        ));
                    }
                }
                for (name, t) in found {
                    if index.weight_map.get(&name).map(String::as_str) != Some(file) {
                        return Err(Error::st(
                            &path,
                            format!("tensor `{name}` is in this shard but the index does not map it here"),
                        ));
                    }
                    tensors.insert(name, t);
                }
                shards.push(shard);
            }
        } else if single.exists() {
            let (shard, found) = open_shard(&single)?;
            tensors.extend(found);
            shards.push(shard);
        } else {
            return Err(Error::MissingFile {
                path: dir.join("model.safetensors[.index.json]"),
                what: "weights (model.safetensors or model.safetensors.index.json)",
            });
        }
        Ok(Checkpoint { dir: dir.to_path_buf(), tensors, shards })
    }

    /// Checks the checkpoint holds exactly `expected`: no tensor missing, none extra, shapes equal.
    pub fn validate(&self, expected: &[TensorSpec]) -> Result<()> {
        for e in expected {
            let t = self
                .tensors
                .get(&e.name)
                .ok_or_else(|| Error::MissingTensor { dir: self.dir.clone(), tensor: e.name.clone() })?;
            if t.shape != e.shape {
                return Err(Error::ShapeMismatch {
                    file: t.file().to_path_buf(),
                    tensor: e.name.clone(),
                    expected: e.shape.clone(),
                    found: t.shape.clone(),
                });
            }
        }
        if self.tensors.len() != expected.len() {
            let known: std::collections::HashSet<&str> = expected.iter().map(|e| e.name.as_str()).collect();
            let mut extra: Vec<&TensorRef> =
                self.tensors.values().filter(|t| !known.contains(t.name.as_str())).collect();
            extra.sort_by(|a, b| a.name.cmp(&b.name));
            if let Some(t) = extra.first() {
                return Err(Error::UnexpectedTensor { file: t.file().to_path_buf(), tensor: t.name.clone() });
            }
        }
        Ok(())
    }

    /// A tensor by name; `MissingTensor` when absent.
    pub fn get(&self, name: &str) -> Result<&TensorRef> {
        self.tensors.get(name).ok_or_else(|| Error::MissingTensor { dir: self.dir.clone(), tensor: name.to_string() })
    }

    /// Total number of stored parameters.
    pub fn num_params(&self) -> usize {
        self.tensors.values().map(TensorRef::numel).sum()
    }
}

/// Maps one shard and validates its header against the file.
fn open_shard(path: &Path) -> Result<(Arc<Shard>, HashMap<String, TensorRef>)> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    // SAFETY: the mapping is read-only; a checkpoint being rewritten while mapped is outside what
    // the runtime can defend against (as for every mmap-based loader).
    let map = unsafe { memmap2::MmapOptions::new().map(&file) }.map_err(|e| Error::io(path, e))?;
    let len = map.len();
    if len < 8 {
        return Err(Error::st(path, format!("truncated: {len} bytes, shorter than the 8-byte header length")));
    }
    let n = u64::from_le_bytes(map[..8].try_into().map_err(|_| Error::st(path, "unreadable header length"))?);
    let n = usize::try_from(n).unwrap_or(usize::MAX);
    if n > MAX_HEADER || 8 + n > len {
        return Err(Error::st(
            path,
            format!("header length {n} does not fit the file ({len} bytes): truncated shard or corrupt header"),
        ));
    }
    let header: BTreeMap<String, serde_json::Value> = serde_json::from_slice(&map[8..8 + n])
        .map_err(|e| Error::st(path, format!("header is not valid JSON: {e}")))?;
    let data_start = 8 + n;
    let data_len = len - data_start;
    let shard = Arc::new(Shard { path: path.to_path_buf(), map, data_start });
    let mut out = HashMap::new();
    let mut spans = Vec::new();
    for (name, v) in header {
        if name == "__metadata__" {
            continue;
        }
        let info: RawInfo = serde_json::from_value(v)
            .map_err(|e| Error::st(path, format!("tensor `{name}`: malformed header entry: {e}")))?;
        let dtype = Dtype::parse(&info.dtype).ok_or_else(|| Error::DtypeUnsupported {
            file: path.to_path_buf(),
            tensor: name.clone(),
            found: info.dtype.clone(),
        })?;
        let (b, e) = info.data_offsets;
        let numel = info.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let want = numel.and_then(|n| n.checked_mul(dtype.size()));
        if e < b || Some(e - b) != want {
            return Err(Error::st(
                path,
                format!(
                    "tensor `{name}`: header declares {} {:?} ({} bytes) but its data_offsets [{b}, {e}] span {} bytes",
                    info.dtype,
                    info.shape,
                    want.map_or("overflowing".to_string(), |w| w.to_string()),
                    e.wrapping_sub(b) as isize
                ),
            ));
        }
        if e > data_len {
            return Err(Error::st(
                path,
                format!(
                    "truncated shard: tensor `{name}` needs data bytes up to {e}, but the file holds only {data_len} after the header"
                ),
            ));
        }
        spans.push((b, e, name.clone()));
        out.insert(name.clone(), TensorRef { name, dtype, shape: info.shape, shard: shard.clone(), begin: b, end: e });
    }
    spans.sort();
    for w in spans.windows(2) {
        if w[1].0 < w[0].1 {
            return Err(Error::st(path, format!("tensors `{}` and `{}` overlap in the data region", w[0].2, w[1].2)));
        }
    }
    Ok((shard, out))
}
