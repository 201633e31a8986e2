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
//! # LIBERO HDF5 input (`--libero-hdf5`, cargo feature `hdf5`)
//!
//! Raw LIBERO demonstration files (robomimic layout) are read with the `hdf5-metno` crate, which links
//! the system libhdf5 (Debian: `apt-get install libhdf5-dev`, found through pkg-config). The feature is
//! off by default; without it [`read_libero_hdf5_files`] returns an error saying to rebuild with
//! `--features hdf5`. Per file:
//!
//! * frames: `data/demo_<i>/obs/agentview_rgb` (uint8 `[T, H, W, 3]`, 128×128 in LIBERO) and
//!   `data/demo_<i>/actions` (float `[T, 7]`), demos in the order of `<i>`, every file in the order given
//!   (a folder stands for its `*.hdf5` files sorted by name);
//! * instruction: `language_instruction` of the JSON attribute `data.problem_info`, else the file name
//!   (`LIVING_ROOM_SCENE2_put_the_black_bowl_on_the_plate_demo.hdf5` → "put the black bowl on the plate":
//!   the `_demo` suffix and a leading upper-case scene prefix dropped, `_` → space); task = instruction;
//! * actions: the raw LIBERO gripper (−1 open … +1 close) is always converted with
//!   [`libero_raw_gripper`] (the RLDS convention the checkpoints' tokens use, §2.4);
//! * no-op filter (dwip-pruning.md §2.1, OpenVLA's `regenerate_libero_dataset.py`): unless disabled,
//!   a step whose arm delta has L2 norm < 1e-4 and whose gripper equals the last *kept* step's (the
//!   first step of a demo: the norm test alone) is not a candidate, as in the `*_no_noops` sets;
//! * orientation: LIBERO stores images upside down. The PNGs keep the file's pixels **as stored** (the
//!   orientation of the simulator's `agentview_image`) and the calibration set gets
//!   `libero_image = true`, so the consumers (`skip-layers`, `dlp`, `talp`, `wp`, `dwip`) apply
//!   `vla_runtime::image::libero_eval_transform`, whose first step is OpenVLA's LIBERO-eval rotation
//!   `img[::-1, ::-1]` (openvla-inference.md §3.3 step 1), then the resize to 224 and the 90%-area
//!   centre crop. The rotation happens exactly once, where the eval does it; writing rotated PNGs as
//!   well would rotate twice. (The RLDS `*_no_noops` sets were re-rendered at 256×256; raw files are
//!   128×128 and are upscaled by that resize.)
//!
//! Sampling uses the same seeded shuffle over all candidate frames of all files ([`build`]); only the
//! chosen frames (calibration + held-out) are decoded and written as PNG into `<out stem>.frames/`
//! beside the calibration file (absolute paths in `image`). Each frame records `episode` =
//! `<file name>/demo_<i>` and `t`, and `source.frames` lists `{id, file, demo, t, image}` of every chosen
//! frame, so the choice is reproducible and traceable to the file.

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

/// Options of the LIBERO HDF5 reader.
#[derive(Debug, Clone)]
pub struct LiberoOptions {
    /// Drop no-op steps like OpenVLA's `*_no_noops` conversion (see the module docs). Default: true.
    pub skip_noops: bool,
}

impl Default for LiberoOptions {
    fn default() -> Self {
        LiberoOptions { skip_noops: true }
    }
}

/// Where a LIBERO HDF5 frame comes from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LiberoOrigin {
    pub file: PathBuf,
    /// The demo group's name (`demo_<i>`).
    pub demo: String,
    /// Step within the demo (index into `agentview_rgb` / `actions`, before no-op filtering).
    pub t: usize,
}

/// The candidate frames of LIBERO HDF5 files: `frames[i]` comes from `origins[i]`; images are decoded
/// only for the chosen frames ([`libero_calib`]).
#[derive(Debug, Clone)]
pub struct LiberoDemos {
    pub frames: Vec<Frame>,
    pub origins: Vec<LiberoOrigin>,
    /// `{"kind": "libero_hdf5", "files": [...], "frames_total", ...}`.
    pub source: serde_json::Value,
}

/// The instruction LIBERO's file naming implies: `[SCENE_PREFIX_]words_of_the_task_demo.hdf5`.
pub fn instruction_from_file_name(path: &Path) -> String {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let stem = stem.strip_suffix("_demo").unwrap_or(&stem);
    let words: Vec<&str> = stem.split('_').filter(|w| !w.is_empty()).collect();
    // LIBERO-10/90 prefix the scene in capitals (`LIVING_ROOM_SCENE2_...`); the task words are lower case.
    let scene = |w: &str| w.chars().any(|c| c.is_ascii_uppercase()) && !w.chars().any(|c| c.is_ascii_lowercase());
    let first = words.iter().position(|w| !scene(w)).unwrap_or(0);
    words[first..].join(" ").to_lowercase()
}

/// OpenVLA's `is_noop` (threshold 1e-4): arm delta ≈ 0 and, unless first, the same gripper command as
/// the last kept step.
pub fn is_noop(action: &[f64], prev_kept: Option<&[f64]>) -> bool {
    let arm = action[..action.len() - 1].iter().map(|x| x * x).sum::<f64>().sqrt();
    match prev_kept {
        None => arm < 1e-4,
        Some(p) => arm < 1e-4 && action[action.len() - 1] == p[p.len() - 1],
    }
}

/// The HDF5 files named by `paths`: files as given, a folder as its `*.hdf5` files sorted by name.
pub fn libero_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(io(p))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|q| q.is_file() && q.extension().is_some_and(|x| x == "hdf5" || x == "h5"))
                .collect();
            if v.is_empty() {
                return Err(Error::Usage(format!("{}: no .hdf5 files in this folder", p.display())));
            }
            v.sort();
            out.extend(v);
        } else {
            out.push(p.clone());
        }
    }
    if out.is_empty() {
        return Err(Error::Usage("no LIBERO HDF5 file given".into()));
    }
    Ok(out)
}

/// One LIBERO HDF5 file with the default options (see [`read_libero_hdf5_files`]).
pub fn read_libero_hdf5(path: &Path) -> Result<LiberoDemos> {
    read_libero_hdf5_files(&[path.to_path_buf()], &LiberoOptions::default())
}

/// The candidate frames of LIBERO HDF5 files (module docs: layout, instruction, gripper, no-ops).
#[cfg(feature = "hdf5")]
pub fn read_libero_hdf5_files(paths: &[PathBuf], opts: &LiberoOptions) -> Result<LiberoDemos> {
    libero_h5::read(&libero_files(paths)?, opts)
}

/// Without the `hdf5` feature: a clear error.
#[cfg(not(feature = "hdf5"))]
pub fn read_libero_hdf5_files(paths: &[PathBuf], _opts: &LiberoOptions) -> Result<LiberoDemos> {
    let p = paths.first().map(|p| p.display().to_string()).unwrap_or_default();
    Err(Error::Usage(format!("{p}: {HDF5_FEATURE_OFF}")))
}

/// The error text of a build without the `hdf5` feature.
pub const HDF5_FEATURE_OFF: &str = "LIBERO HDF5 input is not implemented yet in this build: it was built without the \
     `hdf5` cargo feature. Rebuild with `cargo build -p vla-tools --features hdf5` (links the system libhdf5: \
     `apt-get install libhdf5-dev`), or export the frames to PNG files and a JSONL manifest and pass --manifest";

/// `--libero-hdf5`: reads the files, samples `n` + `heldout` frames with `seed` ([`build`]), writes the
/// chosen frames as PNG into `<out stem>.frames/` beside `out` and returns the calibration set (not yet
/// saved) and the number of candidate frames.
pub fn libero_calib(
    paths: &[PathBuf],
    opts: &LiberoOptions,
    n: usize,
    heldout: usize,
    seed: u64,
    out: &Path,
) -> Result<(CalibSet, usize)> {
    let demos = read_libero_hdf5_files(paths, opts)?;
    if demos.frames.is_empty() {
        let p = paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ");
        return Err(Error::Usage(format!("{p}: no frames left (every step is a no-op?)")));
    }
    let mut c = build(&demos.frames, n, heldout, seed, demos.source.clone())?;
    let dir = frames_dir(out)?;
    #[cfg(feature = "hdf5")]
    let picks = libero_h5::write_frames(&mut c, &demos, &dir)?;
    #[cfg(not(feature = "hdf5"))]
    let picks: Vec<serde_json::Value> = unreachable_without_hdf5(&dir);
    c.source["frames_dir"] = serde_json::json!(dir.display().to_string());
    c.source["frames"] = serde_json::Value::Array(picks);
    c.libero_image = true;
    Ok((c, demos.frames.len()))
}

#[cfg(not(feature = "hdf5"))]
fn unreachable_without_hdf5(_: &Path) -> Vec<serde_json::Value> {
    unreachable!("read_libero_hdf5_files fails without the hdf5 feature")
}

/// `<out folder>/<out stem>.frames`, created, absolute.
fn frames_dir(out: &Path) -> Result<PathBuf> {
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "calib".into());
    let dir = parent.join(format!("{stem}.frames"));
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    std::fs::canonicalize(&dir).map_err(io(&dir))
}

#[cfg(feature = "hdf5")]
mod libero_h5 {
    use super::*;
    use hdf5::types::{FixedAscii, FixedUnicode, VarLenAscii, VarLenUnicode};
    use vla_runtime::image::RgbImage;

    fn h5(path: &Path, what: &str) -> impl FnOnce(hdf5::Error) -> Error {
        let p = path.display().to_string();
        let what = what.to_string();
        move |e| {
            let e = e.to_string();
            // HDF5 locks the files it opens; locks fail on some network file systems, or while
            // another process writes the file.
            let hint = if e.contains("lock") {
                " (if no other process is writing it, HDF5_USE_FILE_LOCKING=FALSE turns HDF5's file locks off)"
            } else {
                ""
            };
            Error::Usage(format!("{p}: {what}: {e}{hint}"))
        }
    }

    fn read_string(a: &hdf5::Attribute) -> Option<String> {
        if let Ok(s) = a.read_scalar::<VarLenUnicode>() {
            return Some(s.as_str().to_string());
        }
        if let Ok(s) = a.read_scalar::<VarLenAscii>() {
            return Some(s.as_str().to_string());
        }
        if let Ok(s) = a.read_scalar::<FixedUnicode<16384>>() {
            return Some(s.as_str().to_string());
        }
        a.read_scalar::<FixedAscii<16384>>().ok().map(|s| s.as_str().to_string())
    }

    /// `language_instruction` of `data.problem_info` (a string, or a list of strings joined as LIBERO's
    /// own scripts do), if present.
    fn problem_info_instruction(path: &Path, data: &hdf5::Group) -> Result<Option<String>> {
        if !data.attr_names().map(|v| v.iter().any(|n| n == "problem_info")).unwrap_or(false) {
            return Ok(None);
        }
        let a = data.attr("problem_info").map_err(h5(path, "data.problem_info"))?;
        let text = read_string(&a)
            .ok_or_else(|| Error::Usage(format!("{}: data.problem_info: not a string attribute", path.display())))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::Usage(format!("{}: data.problem_info: not JSON: {e}", path.display())))?;
        let li = match &v["language_instruction"] {
            serde_json::Value::String(s) => s.clone(),
            serde_json::Value::Array(a) => a.iter().filter_map(|x| x.as_str()).collect::<String>(),
            _ => return Ok(None),
        };
        let li = li.trim().to_string();
        Ok(if li.is_empty() { None } else { Some(li) })
    }

    pub(super) fn read(files: &[PathBuf], opts: &LiberoOptions) -> Result<LiberoDemos> {
        let mut frames = Vec::new();
        let mut origins = Vec::new();
        let mut file_info = Vec::new();
        for path in files {
            if !path.is_file() {
                return Err(Error::Usage(format!("{}: no such LIBERO HDF5 file", path.display())));
            }
            let f = hdf5::File::open(path).map_err(h5(path, "opening as HDF5"))?;
            if !f.link_exists("data") {
                return Err(Error::Usage(format!(
                    "{}: no group `data` (not a LIBERO/robomimic demonstration file)",
                    path.display()
                )));
            }
            let data = f.group("data").map_err(h5(path, "data"))?;
            let (instruction, from) = match problem_info_instruction(path, &data)? {
                Some(s) => (s, "problem_info"),
                None => (instruction_from_file_name(path), "file name"),
            };
            if instruction.is_empty() {
                return Err(Error::Usage(format!(
                    "{}: no task language (no data.problem_info and nothing in the file name)",
                    path.display()
                )));
            }
            let mut demos: Vec<(u64, String)> = data
                .member_names()
                .map_err(h5(path, "data"))?
                .into_iter()
                .filter_map(|n| n.strip_prefix("demo_").and_then(|i| i.parse().ok()).map(|i| (i, n)))
                .collect();
            demos.sort();
            if demos.is_empty() {
                return Err(Error::Usage(format!("{}: no data/demo_<i> groups", path.display())));
            }
            let fname = path.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let (mut steps, mut noops) = (0usize, 0usize);
            for (_, demo) in &demos {
                let g = data.group(demo).map_err(h5(path, &format!("data/{demo}")))?;
                let missing =
                    |ds: &str| Error::Usage(format!("{}: missing dataset `data/{demo}/{ds}`", path.display()));
                if !g.link_exists("actions") {
                    return Err(missing("actions"));
                }
                if !g.link_exists("obs") || !g.group("obs").is_ok_and(|o| o.link_exists("agentview_rgb")) {
                    return Err(missing("obs/agentview_rgb"));
                }
                let act = g.dataset("actions").map_err(h5(path, &format!("data/{demo}/actions")))?;
                let img =
                    g.dataset("obs/agentview_rgb").map_err(h5(path, &format!("data/{demo}/obs/agentview_rgb")))?;
                let (ashape, ishape) = (act.shape(), img.shape());
                if ashape.len() != 2 || ashape[1] != 7 {
                    return Err(Error::Usage(format!(
                        "{}: data/{demo}/actions has shape {ashape:?}, expected [T, 7]",
                        path.display()
                    )));
                }
                if ishape.len() != 4 || ishape[3] != 3 || ishape[0] != ashape[0] {
                    return Err(Error::Usage(format!(
                        "{}: data/{demo}/obs/agentview_rgb has shape {ishape:?}, expected [{}, H, W, 3]",
                        path.display(),
                        ashape[0]
                    )));
                }
                let raw: Vec<f64> = act.read_raw::<f64>().map_err(h5(path, &format!("data/{demo}/actions")))?;
                let mut prev: Option<Vec<f64>> = None;
                for (t, a) in raw.chunks_exact(7).enumerate() {
                    steps += 1;
                    if opts.skip_noops && is_noop(a, prev.as_deref()) {
                        noops += 1;
                        continue;
                    }
                    prev = Some(a.to_vec());
                    let mut action = a.to_vec();
                    action[6] = libero_raw_gripper(action[6]);
                    frames.push(Frame {
                        id: frames.len(),
                        image: format!("{}#data/{demo}/obs/agentview_rgb[{t}]", path.display()),
                        instruction: instruction.clone(),
                        action,
                        task: instruction.clone(),
                        episode: Some(format!("{fname}/{demo}")),
                        t: Some(t as u64),
                    });
                    origins.push(LiberoOrigin { file: path.clone(), demo: demo.clone(), t });
                }
            }
            file_info.push(serde_json::json!({
                "path": path.display().to_string(), "instruction": instruction, "instruction_from": from,
                "demos": demos.len(), "steps": steps, "noops_skipped": noops, "frames": steps - noops,
            }));
        }
        let source = serde_json::json!({
            "kind": "libero_hdf5",
            "files": file_info,
            "frames_total": frames.len(),
            "noop_filter": opts.skip_noops,
            "gripper": "raw LIBERO (-1 open .. +1 close) clipped to [0, 1] and flipped: 1 = open",
            "image": "PNG = data/demo_<i>/obs/agentview_rgb[t] as stored (upside down); libero_image = true \
                      rotates it 180 degrees (img[::-1, ::-1]) at use, then resize + centre crop",
        });
        Ok(LiberoDemos { frames, origins, source })
    }

    fn png_name(o: &LiberoOrigin) -> String {
        let stem = o.file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let stem: String =
            stem.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '_' }).collect();
        format!("{stem}__{}__t{:05}.png", o.demo, o.t)
    }

    /// Decodes the chosen frames (samples and held-out), writes them as PNG into `dir`, points their
    /// `image` there and returns their provenance records.
    pub(super) fn write_frames(c: &mut CalibSet, demos: &LiberoDemos, dir: &Path) -> Result<Vec<serde_json::Value>> {
        // Group the reads by file so each file is opened once.
        let mut by_file: BTreeMap<PathBuf, Vec<usize>> = BTreeMap::new();
        for f in c.samples.iter().chain(c.heldout.iter()) {
            by_file.entry(demos.origins[f.id].file.clone()).or_default().push(f.id);
        }
        let mut written: BTreeMap<usize, PathBuf> = BTreeMap::new();
        for (path, ids) in &by_file {
            let file = hdf5::File::open(path).map_err(h5(path, "opening as HDF5"))?;
            for &id in ids {
                let o = &demos.origins[id];
                let what = format!("data/{}/obs/agentview_rgb[{}]", o.demo, o.t);
                let ds = file.dataset(&format!("data/{}/obs/agentview_rgb", o.demo)).map_err(h5(path, &what))?;
                let a: ndarray::Array3<u8> = ds.read_slice((o.t, .., .., ..)).map_err(h5(path, &what))?;
                let (h, w, _) = a.dim();
                let img = RgbImage::new(w as u32, h as u32, a.iter().copied().collect())?;
                let png = dir.join(png_name(o));
                img.save_png(&png)?;
                written.insert(id, png);
            }
        }
        let mut picks = Vec::new();
        for (set, list) in [("samples", &mut c.samples), ("heldout", &mut c.heldout)] {
            for f in list.iter_mut() {
                let o = &demos.origins[f.id];
                f.image = written[&f.id].display().to_string();
                picks.push(serde_json::json!({
                    "set": set, "id": f.id, "file": o.file.display().to_string(), "demo": o.demo, "t": o.t,
                    "image": f.image,
                }));
            }
        }
        Ok(picks)
    }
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
