//! Calibration data (spec §2): demonstration frames `(image, instruction, 7-D action)`, a deterministic
//! sample of them, and the ground-truth action tokens (the inverse of the runtime's `ActionDecoder`).
//!
//! # Manifest (JSONL, one frame a line)
//!
//! ```json
//! {"image": "frames/ep3_t17.png", "instruction": "put the bowl on the plate", "action": [0.1, 0, 0, 0, 0, 0, 1],
//!  "task": "optional task name (default: the instruction)", "episode": "optional id", "t": 17}
//! ```
//!
//! Relative image paths are resolved against the manifest's folder. Actions are in the dataset's
//! convention (for LIBERO RLDS: gripper 1 = open, 0 = close); `--libero-gripper` converts raw LIBERO
//! HDF5 gripper values (−1 open … +1 close) with §2.4's clip-and-flip.
//!
//! # Calibration file (JSON, read by `skip-layers`, `dlp`, `talp`)
//!
//! `{"schema": "vla-prune-calib/1", "seed", "n", "source": {...}, "samples": [Frame], "heldout": [Frame]}`:
//! `samples` are the N calibration frames (DLP's h_L reference, §2.6), `heldout` the disjoint frames of
//! the offline proxy (§5.3). Every frame records its manifest line (`id`), so the choice is reproducible.
//!
//! # Sampling
//!
//! A Fisher–Yates shuffle of the manifest's line indices with SplitMix64 seeded by `seed`
//! (`vla_runtime::rng::Rng`, identical on every platform); the first N are the calibration frames, the
//! next `heldout` the held-out ones; each list is then sorted by line index.
//!
//! LIBERO HDF5 input is **not implemented yet** (it needs `libhdf5-dev` and the `hdf5-metno` crate);
//! [`read_libero_hdf5`] returns a clear error. Export the frames to PNG + JSONL instead.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vla_runtime::config::OpenVlaConfig;
use vla_runtime::rng::Rng;

use crate::error::{io, Error, Result};

pub const CALIB_SCHEMA: &str = "vla-prune-calib/1";
pub const DEFAULT_N: usize = 30;
pub const DEFAULT_HELDOUT: usize = 500;

/// One demonstration frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// 0-based line of the manifest (non-empty lines only).
    pub id: usize,
    /// Image path (absolute, or as resolved against the manifest's folder).
    pub image: String,
    pub instruction: String,
    /// The 7-D action in the dataset's convention.
    pub action: Vec<f64>,
    /// Task name (grouping of the heat map); the instruction when the manifest has none.
    pub task: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<u64>,
}

/// A calibration set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibSet {
    pub schema: String,
    pub seed: u64,
    pub n: usize,
    /// Where the frames came from: `{"kind": "jsonl", "path", "frames_total"}`.
    pub source: serde_json::Value,
    /// Apply LIBERO's eval-time image transform (§2.3 step 1) before preprocessing.
    #[serde(default)]
    pub libero_image: bool,
    /// Dataset statistics key (`norm_stats`) for the action tokenisation; `None`: the model's only one.
    #[serde(default)]
    pub unnorm_key: Option<String>,
    pub samples: Vec<Frame>,
    pub heldout: Vec<Frame>,
}

impl CalibSet {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(io(path))?;
        let c: CalibSet = serde_json::from_str(&text).map_err(|e| Error::Usage(format!("{}: {e}", path.display())))?;
        if c.schema != CALIB_SCHEMA {
            return Err(Error::Usage(format!("{}: schema `{}`, expected `{CALIB_SCHEMA}`", path.display(), c.schema)));
        }
        Ok(c)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let v = serde_json::to_value(self).map_err(|e| Error::Usage(e.to_string()))?;
        crate::writer::write_json(path, &v)
    }

    /// The held-out frames, or the calibration frames when there are none (with a flag saying so).
    pub fn eval_frames(&self) -> (&[Frame], bool) {
        if self.heldout.is_empty() {
            (&self.samples, false)
        } else {
            (&self.heldout, true)
        }
    }
}

#[derive(Deserialize)]
struct ManifestLine {
    image: String,
    instruction: String,
    action: Vec<f64>,
    #[serde(default)]
    task: Option<String>,
    #[serde(default)]
    episode: Option<serde_json::Value>,
    #[serde(default)]
    t: Option<u64>,
}

/// LIBERO's raw gripper (−1 open … +1 close) → clip to [0, 1] → flip: 1 = open, 0 = close (§2.4).
pub fn libero_raw_gripper(g: f64) -> f64 {
    1.0 - g.clamp(0.0, 1.0)
}

/// Reads a JSONL manifest. `libero_gripper` converts the last action dimension with
/// [`libero_raw_gripper`].
pub fn read_manifest(path: &Path, libero_gripper: bool) -> Result<Vec<Frame>> {
    let text = std::fs::read_to_string(path).map_err(io(path))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    for (lineno, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let m: ManifestLine =
            serde_json::from_str(line).map_err(|e| Error::Usage(format!("{}:{}: {e}", path.display(), lineno + 1)))?;
        if m.action.len() != 7 {
            return Err(Error::Usage(format!(
                "{}:{}: action has {} values, expected 7",
                path.display(),
                lineno + 1,
                m.action.len()
            )));
        }
        let mut action = m.action;
        if libero_gripper {
            action[6] = libero_raw_gripper(action[6]);
        }
        let img = PathBuf::from(&m.image);
        let img = if img.is_absolute() { img } else { base.join(img) };
        out.push(Frame {
            id: out.len(),
            image: img.display().to_string(),
            task: m.task.unwrap_or_else(|| m.instruction.clone()),
            instruction: m.instruction,
            action,
            episode: m.episode.map(|e| match e {
                serde_json::Value::String(s) => s,
                v => v.to_string(),
            }),
            t: m.t,
        });
    }
    Ok(out)
}

/// LIBERO HDF5 demonstrations: not implemented yet.
pub fn read_libero_hdf5(path: &Path) -> Result<Vec<Frame>> {
    Err(Error::Usage(format!(
        "{}: LIBERO HDF5 input is not implemented yet (needs `apt-get install libhdf5-dev` and the hdf5-metno \
         crate); export the frames (data/demo_*/obs/agentview_rgb rotated 180°, actions, the task language) to PNG \
         files and a JSONL manifest and pass --manifest",
        path.display()
    )))
}

/// Deterministic choice of `n` calibration and `heldout` held-out indices out of `total`.
pub fn sample_indices(total: usize, n: usize, heldout: usize, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut idx: Vec<usize> = (0..total).collect();
    let mut rng = Rng::new(seed);
    for i in (1..total).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        idx.swap(i, j);
    }
    let n = n.min(total);
    let mut a = idx[..n].to_vec();
    let mut b = idx[n..(n + heldout).min(total)].to_vec();
    a.sort_unstable();
    b.sort_unstable();
    (a, b)
}

/// Builds a calibration set from manifest frames.
pub fn build(frames: &[Frame], n: usize, heldout: usize, seed: u64, source: serde_json::Value) -> Result<CalibSet> {
    if frames.is_empty() {
        return Err(Error::Usage("the manifest has no frames".into()));
    }
    let (a, b) = sample_indices(frames.len(), n, heldout, seed);
    Ok(CalibSet {
        schema: CALIB_SCHEMA.into(),
        seed,
        n: a.len(),
        source,
        libero_image: false,
        unnorm_key: None,
        samples: a.iter().map(|&i| frames[i].clone()).collect(),
        heldout: b.iter().map(|&i| frames[i].clone()).collect(),
    })
}

/// The inverse of `vla_runtime::action::ActionDecoder` (spec §2.4): normalise with q01/q99 where the
/// mask is set, clip to [−1, 1], digitize with `n_bins` uniform edges on [−1, 1] (numpy's
/// `digitize`, right = false: b ∈ [1, n_bins]), token = `base_vocab − b`.
#[derive(Debug, Clone)]
pub struct ActionTokenizer {
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
    pub mask: Vec<bool>,
    pub edges: Vec<f64>,
    pub base_vocab: u32,
    pub key: String,
}

impl ActionTokenizer {
    pub fn new(cfg: &OpenVlaConfig, key: Option<&str>, n_bins: usize, base_vocab: usize) -> Result<Self> {
        // Reuse the decoder's key resolution and checks.
        let d = vla_runtime::action::ActionDecoder::new(&cfg.norm_stats, key, n_bins, base_vocab)?;
        let dim = d.stats.q01.len();
        let mask = d.stats.mask.clone().unwrap_or_else(|| vec![true; dim]);
        let edges = (0..n_bins).map(|j| -1.0 + 2.0 * j as f64 / (n_bins - 1) as f64).collect();
        Ok(ActionTokenizer {
            q01: d.stats.q01,
            q99: d.stats.q99,
            mask,
            edges,
            base_vocab: base_vocab as u32,
            key: d.key,
        })
    }

    pub fn dim(&self) -> usize {
        self.q01.len()
    }

    /// The normalised, clipped action in [−1, 1] (unmasked dims only clipped).
    pub fn normalize(&self, a: &[f64]) -> Vec<f64> {
        a.iter()
            .enumerate()
            .map(|(j, &x)| {
                let v =
                    if self.mask[j] { 2.0 * (x - self.q01[j]) / (self.q99[j] - self.q01[j] + 1e-8) - 1.0 } else { x };
                v.clamp(-1.0, 1.0)
            })
            .collect()
    }

    /// Bin index b ∈ [1, n_bins] of a normalised value.
    pub fn bin(&self, v: f64) -> usize {
        self.edges.partition_point(|&e| e <= v).max(1)
    }

    /// Ground-truth token ids of an action.
    pub fn tokens(&self, a: &[f64]) -> Vec<u32> {
        self.normalize(a).iter().map(|&v| self.base_vocab - self.bin(v) as u32).collect()
    }
}

/// Frames grouped by task, in order of first appearance.
pub fn tasks_of(frames: &[Frame]) -> Vec<String> {
    let mut seen = BTreeMap::new();
    for f in frames {
        let n = seen.len();
        seen.entry(f.task.clone()).or_insert(n);
    }
    let mut v: Vec<(usize, String)> = seen.into_iter().map(|(k, i)| (i, k)).collect();
    v.sort();
    v.into_iter().map(|x| x.1).collect()
}
