//! Data-driven depth pruning: DLP (spec §4, top-down sliding-window merges accepted by the final
//! hidden state cosine) and TALP (spec §5, removing the layers whose removal hurts a pluggable task
//! metric least).
//!
//! # How DLP evaluates a candidate
//!
//! [`DlpEngine`] keeps **one** model in memory (any [`Backend`]; the tools use the CPU) whose layer
//! list is the current, already-accepted model. A candidate merge of the current layers
//! `(pos − 1, pos)` is built as one layer: every tensor is `Σ coef · W` over the candidate group's input
//! layers, computed on the host from the (bf16) source tensors of the mapped input checkpoint with
//! exactly surgery's arithmetic (f32, the same term order, one rounding to bf16, so the scored layer
//! is bit-identical to what [`surgery::write_pruned`] would write), uploaded with
//! [`Backend::matrix_from_f32`] and substituted for the pair ([`Llama::replace_layers`]); no other layer
//! is reloaded and no checkpoint is written. On reject the pair is put back; on accept the merged
//! layer stays and the two originals are dropped (device memory never exceeds the input model plus
//! one layer).
//!
//! Only the **suffix** runs: the residual stream entering layer `pos − 1` does not depend on the
//! candidate, so it is cached per calibration frame and a candidate runs layers `pos − 1 ..` of the
//! candidate model plus the final norm at the h_L rows (no vision towers, no embedding, no lm_head);
//! the unpruned reference h_L is computed once.
//!
//! ## Residual-stream cache and its memory bound
//!
//! Boundary `b` = the stream entering current layer `b`, for every frame (`4 · d · Σ_i T_i` bytes;
//! `T_i` = frame i's sequence length). The cache keeps boundary 0 (the decoder input), a
//! *checkpoint* every `K` layers (`K = ceil(√L)` by default, [`DlpEngineOptions::checkpoint_stride`])
//! and the boundaries of the one stride segment `[⌊j/K⌋·K, ⌊j/K⌋·K + K)` the window is in. A request
//! for boundary `j` runs the layers from the nearest cached boundary below it, storing the checkpoints
//! and the segment on the way; as the window slides down inside a segment every input is a hit, and
//! entering the next segment down costs at most `K − 1` layer runs per frame. An accept at `pos`
//! changes only layers `≥ pos − 1`, so it invalidates boundaries `> pos − 1` and nothing below the
//! window. At most
//!
//! ```text
//!   B_max = ceil(L / K) + K − 1   boundaries   →   B_max · 4 · d · Σ_i T_i  bytes (host)
//! ```
//!
//! are held (plus the reference h_L, `4 · d · rows · N`, and one candidate layer on the device). For
//! OpenVLA-7B (L = 32, K = 6, d = 4096) and N = 30 frames of T ≈ 280: 11 × 138 MB ≈ 1.5 GB of host
//! memory, against 4.4 GB for caching all 32 boundaries. Per top-down pass the cache costs at most
//! about one extra full forward (re-filling the checkpoints above the previous pass's accepts, and
//! one segment fill of at most `K − 1` layers per stride).
//!
//! The original implementation (a **temporary checkpoint** per candidate, loaded and run in full) is
//! kept as [`dlp_against_checkpoints`] so tests can check that both make the same decisions.
//!
//! # TALP metrics and the external evaluator protocol
//!
//! A [`TaskMetric`] maps a set of kept layers to a score (higher = better):
//!
//! * [`ProxyMetric`]: the offline demonstration proxy of §5.3 on the held-out frames, with the removed
//!   layers skipped (residual only, which is exactly what deleting them does):
//!   score = −(L1_arm + L1_gripper), ties broken by token accuracy.
//! * [`ExternalMetric`]: a command run through `sh -c` once per query. It receives **one JSON line on
//!   stdin** and must print **a JSON object on stdout** (the last non-empty line that parses is used):
//!
//!   ```json
//!   request  (mode "mask"):       {"protocol": "vla-prune-eval/1", "model": "/path/base", "num_layers": 32,
//!                                  "layer_mask": [true, ...], "skipped_layers": [5, 20]}
//!   request  (mode "checkpoint"): {"protocol": "vla-prune-eval/1", "checkpoint": "/tmp/…/ckpt", "num_layers": 32,
//!                                  "layer_mask": [...], "skipped_layers": [...]}
//!   response:                     {"success_rate": 0.84}
//!   ```
//!
//!   `layer_mask[i]` is `true` when layer `i` of the input model is **kept**; `skipped_layers` lists the
//!   removed ones. In `checkpoint` mode the tool first writes a temporary pruned checkpoint (the removed
//!   layers deleted, the rest renumbered) that the evaluator can load with the runtime; it is deleted
//!   after the response. A non-zero exit status or a response without a numeric `success_rate` is an error.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use indicatif::ProgressBar;
use rayon::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};
use tracing::info;
use vla_runtime::backend::cpu::Cpu;
use vla_runtime::backend::Backend;
use vla_runtime::checkpoint::{Checkpoint, Dtype};
use vla_runtime::config::{LayerSpec, ModelSpec};
use vla_runtime::model::llama::{HostLayer, Layer, Llama};
use vla_runtime::model::teacher::Positions;
use vla_runtime::model::{OpenVla, Workspace};
use vla_runtime::policy::open_checkpoint;
use vla_runtime::schema::LLM;

use crate::error::{io, Error, Result};
use crate::prune::calib::CalibSet;
use crate::prune::proxy::{cosine, mean_cosine, Evaluator, FrameEval, FrameResult, Metrics, Prepared};
use crate::prune::surgery::{self, DepthEdit, OutLayer, Outcome, SurgeryPlan, Term, WriteOptions};

/// A temporary directory (removed on drop).
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Result<Self> {
        static N: AtomicU64 = AtomicU64::new(0);
        let p = std::env::temp_dir().join(format!(
            "vla-prune-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        if p.exists() {
            std::fs::remove_dir_all(&p).map_err(io(&p))?;
        }
        std::fs::create_dir_all(&p).map_err(io(&p))?;
        Ok(TempDir(p))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The surgery of a depth edit (no width change).
pub fn plan_of(edit: &DepthEdit, merge_norms: bool) -> SurgeryPlan {
    SurgeryPlan {
        layers: edit
            .groups()
            .iter()
            .map(|g| OutLayer { terms: g.clone(), protected: edit.is_protected(g[0].layer), ..OutLayer::default() })
            .collect(),
        merge_norms,
    }
}

/// Writes `edit` applied to `input` to a temporary checkpoint `tmp/ckpt`.
fn write_temp(input: &Path, edit: &DepthEdit, merge_norms: bool, tmp: &TempDir) -> Result<PathBuf> {
    let out = tmp.0.join("ckpt");
    let wopts = WriteOptions { shard_bytes: None, progress: false, title: None, notes: vec![] };
    surgery::write_pruned(
        input,
        &out,
        &plan_of(edit, merge_norms),
        json!({"mode": "temporary candidate"}),
        Value::Null,
        &wopts,
    )?;
    Ok(out)
}

/// How many layers a depth stage removes.
#[derive(Debug, Clone, Copy)]
pub enum DepthTarget {
    Remove(usize),
    /// ceil(ratio · L) (spec §1.2).
    Ratio(f64),
}

impl DepthTarget {
    pub fn layers(&self, n: usize) -> usize {
        match *self {
            DepthTarget::Remove(k) => k,
            DepthTarget::Ratio(r) => crate::prune::plan::depth_layers_removed(r, n),
        }
    }
}

/// DLP settings.
#[derive(Debug, Clone)]
pub struct DlpOptions {
    pub tau: f64,
    pub alpha: f64,
    pub target: DepthTarget,
    /// Input layer indices that are never merged.
    pub protected: BTreeSet<usize>,
    pub merge_norms: bool,
    pub positions: Positions,
    /// When a whole top-down pass accepts nothing: apply its best candidate (§4.4's fallback,
    /// [PROPOSED]) instead of stopping short of the target.
    pub fallback_best: bool,
}

/// One DLP candidate.
#[derive(Debug, Clone, Serialize)]
pub struct DlpDecision {
    pub pass: usize,
    /// Anchors (lowest input layer) of the merged pair: the upper one disappears.
    pub lower: usize,
    pub upper: usize,
    /// Position of the upper layer in the current model.
    pub position: usize,
    pub cos: f64,
    pub accepted: bool,
    /// Accepted by the best-candidate fallback although below τ.
    pub fallback: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct DlpResult {
    pub target_removed: usize,
    pub removed: usize,
    pub reached_target: bool,
    /// Why the search ended: `target reached`, `no mergeable pair left` (protected layers) or
    /// `no candidate reached tau in a pass` (see `fallback_best`).
    pub stop_reason: String,
    pub decisions: Vec<DlpDecision>,
    /// Final layers as input-layer anchors.
    pub layers: Vec<usize>,
    #[serde(skip)]
    pub edit: DepthEdit,
}

/// Runs DLP on the model directory `input` with the calibration frames `prep`.
pub fn dlp(input: &Path, calib: &CalibSet, prep: &[Prepared], o: &DlpOptions, bar: &ProgressBar) -> Result<DlpResult> {
    dlp_against(input, calib, prep, o, bar, None)
}

/// The final hidden states (at `positions`) of the model directory `dir` on the frames `prep`: DLP's
/// reference h_L, computed on `device`.
pub fn reference_hidden(
    device: vla_runtime::Device,
    dir: &Path,
    calib: &CalibSet,
    prep: &[Prepared],
    positions: Positions,
) -> Result<Vec<FrameResult>> {
    crate::prune::proxy::evaluator_on(device, dir, calib, prep, positions)?.run_all(prep, None)
}

/// DLP with the candidates compared against `reference` (the h_L of an earlier model, e.g. the
/// unpruned one when `input` is already depth-pruned by an earlier stage: Appendix B, "compare DLP
/// candidates against the original model's h_L"); `None`: against `input` itself. Runs on the CPU
/// backend with the in-memory, suffix-only evaluation (module docs).
pub fn dlp_against(
    input: &Path,
    calib: &CalibSet,
    prep: &[Prepared],
    o: &DlpOptions,
    bar: &ProgressBar,
    reference: Option<&[FrameResult]>,
) -> Result<DlpResult> {
    let _ = calib;
    dlp_on(&Cpu, input, prep, o, bar, reference, &DlpEngineOptions::default())
}

/// [`dlp_against`] on the device `device` names (`cuda:N` needs the `cuda` feature).
pub fn dlp_on_device(
    device: vla_runtime::Device,
    input: &Path,
    prep: &[Prepared],
    o: &DlpOptions,
    bar: &ProgressBar,
    reference: Option<&[FrameResult]>,
) -> Result<DlpResult> {
    let eo = DlpEngineOptions::default();
    crate::prune::on_backend!(device, |be| dlp_on(&be, input, prep, o, bar, reference, &eo))
}

/// [`dlp_against`] on any backend, with explicit cache settings.
pub fn dlp_on<B: Backend>(
    be: &B,
    input: &Path,
    prep: &[Prepared],
    o: &DlpOptions,
    bar: &ProgressBar,
    reference: Option<&[FrameResult]>,
    eo: &DlpEngineOptions,
) -> Result<DlpResult> {
    check_alpha(o)?;
    let t0 = Instant::now();
    let mut engine = DlpEngine::new(be, input, prep, o.positions, o.merge_norms, eo, reference.is_none())?;
    let reference: Vec<Vec<f32>> = match reference {
        Some(r) if r.len() == prep.len() => r.iter().map(|f| f.hidden.clone()).collect(),
        Some(r) => {
            return Err(Error::Usage(format!(
                "DLP reference has {} frames, the calibration set {}",
                r.len(),
                prep.len()
            )))
        }
        None => engine.reference.take().unwrap_or_default(),
    };
    info!(
        frames = prep.len(),
        layers = engine.num_layers(),
        stride = engine.stride,
        boundary_mb = engine.boundary_bytes() as f64 / 1e6,
        max_cache_mb = (engine.max_boundaries() * engine.boundary_bytes()) as f64 / 1e6,
        setup_s = t0.elapsed().as_secs_f64(),
        "dlp: in-memory engine ready"
    );
    let n = engine.num_layers();
    let mut scorer = EngineScorer { engine: &mut engine, reference: &reference };
    let r = search(n, o, bar, &mut scorer)?;
    info!(
        candidates = engine.stats.candidates,
        layer_runs = engine.stats.layer_runs,
        cache_fill_layer_runs = engine.stats.fill_layer_runs,
        peak_cache_mb = engine.stats.peak_cache_bytes as f64 / 1e6,
        seconds = t0.elapsed().as_secs_f64(),
        "dlp: done"
    );
    Ok(r)
}

/// The original DLP evaluation, kept as the reference implementation for tests: every candidate is
/// written as a temporary checkpoint with surgery's writer, loaded and run in full (vision towers,
/// every layer, lm_head). Same search, same decisions as [`dlp_against`] (to float tolerance), but
/// one checkpoint write per candidate: only usable on small models.
#[doc(hidden)]
pub fn dlp_against_checkpoints(
    input: &Path,
    calib: &CalibSet,
    prep: &[Prepared],
    o: &DlpOptions,
    bar: &ProgressBar,
    reference: Option<&[FrameResult]>,
) -> Result<DlpResult> {
    check_alpha(o)?;
    let mut base = Evaluator::for_frames(input, calib, prep, o.positions)?;
    let n = base.num_layers();
    let reference: Vec<FrameResult> = match reference {
        Some(r) if r.len() == prep.len() => r.to_vec(),
        Some(r) => {
            return Err(Error::Usage(format!(
                "DLP reference has {} frames, the calibration set {}",
                r.len(),
                prep.len()
            )))
        }
        None => base.run_all(prep, None)?,
    };
    drop(base);
    let mut scorer = CheckpointScorer { input, calib, prep, o, reference: &reference };
    search(n, o, bar, &mut scorer)
}

fn check_alpha(o: &DlpOptions) -> Result<()> {
    if !(0.0..=1.0).contains(&o.alpha) {
        return Err(Error::Usage(format!("--alpha {} must be in [0, 1]", o.alpha)));
    }
    Ok(())
}

/// How the DLP search scores a candidate and applies an accepted one.
trait CandidateScorer {
    /// s̄ of `cand`: the current model `cur` with its layers `(pos − 1, pos)` merged.
    fn score(&mut self, cur: &DepthEdit, pos: usize, cand: &DepthEdit) -> Result<f64>;
    /// `cand` (scored at `pos` on the current model `cur`) becomes the current model.
    fn accept(&mut self, cur: &DepthEdit, pos: usize, cand: &DepthEdit) -> Result<()>;
}

struct CheckpointScorer<'a> {
    input: &'a Path,
    calib: &'a CalibSet,
    prep: &'a [Prepared],
    o: &'a DlpOptions,
    reference: &'a [FrameResult],
}

impl CandidateScorer for CheckpointScorer<'_> {
    fn score(&mut self, _cur: &DepthEdit, _pos: usize, cand: &DepthEdit) -> Result<f64> {
        let tmp = TempDir::new("dlp")?;
        let dir = write_temp(self.input, cand, self.o.merge_norms, &tmp)?;
        let mut ev = Evaluator::for_frames(&dir, self.calib, self.prep, self.o.positions)?;
        let res = ev.run_all(self.prep, None)?;
        Ok(mean_cosine(self.reference, &res))
    }
    fn accept(&mut self, _cur: &DepthEdit, _pos: usize, _cand: &DepthEdit) -> Result<()> {
        Ok(())
    }
}

struct EngineScorer<'e, 'b, B: Backend> {
    engine: &'e mut DlpEngine<'b, B>,
    reference: &'e [Vec<f32>],
}

impl<B: Backend> CandidateScorer for EngineScorer<'_, '_, B> {
    fn score(&mut self, cur: &DepthEdit, pos: usize, cand: &DepthEdit) -> Result<f64> {
        self.engine.check_current(cur)?;
        let hidden = self.engine.candidate_hidden(pos, cand)?;
        Ok(mean_cos(self.reference, &hidden))
    }
    fn accept(&mut self, cur: &DepthEdit, pos: usize, cand: &DepthEdit) -> Result<()> {
        self.engine.check_current(cur)?;
        self.engine.accept(pos, cand)
    }
}

/// [`mean_cosine`] on bare hidden states (same order of summation).
fn mean_cos(reference: &[Vec<f32>], other: &[Vec<f32>]) -> f64 {
    let n = reference.len().max(1) as f64;
    reference.iter().zip(other).map(|(a, b)| cosine(a, b)).sum::<f64>() / n
}

/// The top-down sliding-window search of §4.4 (shared by both evaluations).
fn search(n: usize, o: &DlpOptions, bar: &ProgressBar, scorer: &mut dyn CandidateScorer) -> Result<DlpResult> {
    let k = o.target.layers(n);
    let mut edit = DepthEdit::new(n, o.protected.clone());
    let mut decisions = Vec::new();
    let mut removed = 0usize;
    let mut pass = 0usize;
    let mut stop = "target reached";
    let mut scored = 0usize;
    bar.set_length(k as u64);
    bar.set_message("dlp merges");
    while removed < k {
        pass += 1;
        let mut accepted_this_pass = 0usize;
        let mut best: Option<(f64, usize, usize, usize, DepthEdit)> = None;
        let anchors = edit.anchors();
        // Highest position whose pair (pos-1, pos) is free of protected layers.
        let mut pos = anchors.len().saturating_sub(1);
        let mut any = false;
        while pos >= 1 && removed < k {
            let anchors = edit.anchors();
            if pos >= anchors.len() {
                pos = anchors.len() - 1;
                continue;
            }
            let (lo, up) = (anchors[pos - 1], anchors[pos]);
            if edit.is_protected(lo) || edit.is_protected(up) {
                pos -= 1;
                continue;
            }
            any = true;
            let mut cand = edit.clone();
            cand.merge(lo, up, o.alpha)?;
            bar.set_message(format!("dlp pass {pass}: scoring {lo}+{up} (candidate {})", scored + 1));
            let t0 = Instant::now();
            let s = scorer.score(&edit, pos, &cand)?;
            scored += 1;
            let ok = s >= o.tau;
            info!(
                pass,
                lower = lo,
                upper = up,
                position = pos,
                cos = s,
                accepted = ok,
                ms = t0.elapsed().as_secs_f64() * 1e3,
                scored,
                "dlp candidate"
            );
            decisions.push(DlpDecision {
                pass,
                lower: lo,
                upper: up,
                position: pos,
                cos: s,
                accepted: ok,
                fallback: false,
            });
            if best.as_ref().is_none_or(|b| s > b.0) {
                best = Some((s, lo, up, pos, cand.clone()));
            }
            if ok {
                scorer.accept(&edit, pos, &cand)?;
                edit = cand;
                removed += 1;
                accepted_this_pass += 1;
                bar.inc(1);
            } else {
                bar.tick();
            }
            pos -= 1;
        }
        if !any {
            stop = "no mergeable pair left";
            break;
        }
        if removed < k && accepted_this_pass == 0 {
            match (o.fallback_best, best) {
                (true, Some((s, lo, up, bpos, cand))) => {
                    info!(pass, lower = lo, upper = up, cos = s, "dlp fallback: best candidate of the pass");
                    decisions.push(DlpDecision {
                        pass,
                        lower: lo,
                        upper: up,
                        position: bpos,
                        cos: s,
                        accepted: true,
                        fallback: true,
                    });
                    scorer.accept(&edit, bpos, &cand)?;
                    edit = cand;
                    removed += 1;
                    bar.inc(1);
                }
                _ => {
                    stop = "no candidate reached tau in a pass";
                    break;
                }
            }
        }
    }
    bar.finish_and_clear();
    if removed >= k {
        stop = "target reached";
    }
    Ok(DlpResult {
        target_removed: k,
        removed,
        reached_target: removed >= k,
        stop_reason: stop.into(),
        decisions,
        layers: edit.anchors(),
        edit,
    })
}

/// Settings of [`DlpEngine`]'s residual-stream cache.
#[derive(Debug, Clone, Copy, Default)]
pub struct DlpEngineOptions {
    /// Checkpoint every `K` layer boundaries (module docs); `None`: `ceil(√L)`. `1` caches every
    /// boundary (fastest, `L` boundaries of memory); `≥ L` only the decoder input (least memory,
    /// each candidate re-runs the layers below the window from it).
    pub checkpoint_stride: Option<usize>,
}

/// Counters of a [`DlpEngine`] (for logs and tests).
#[derive(Debug, Clone, Copy, Default)]
pub struct EngineStats {
    pub candidates: usize,
    /// Decoder layer runs of one frame, all kinds.
    pub layer_runs: usize,
    /// Of which: re-filling cached boundaries.
    pub fill_layer_runs: usize,
    pub peak_cache_bytes: usize,
    pub peak_boundaries: usize,
}

/// One calibration frame's fixed inputs.
struct FrameIn {
    /// Sequence length.
    t: usize,
    /// h_L rows (sequence coordinates).
    rows: Vec<usize>,
}

/// The in-memory DLP evaluator (module docs): one model whose layers are the current DLP model, the
/// mapped input checkpoint as the host source of every merge, and the residual-stream cache.
pub struct DlpEngine<'b, B: Backend> {
    be: &'b B,
    ck: Checkpoint,
    spec_in: ModelSpec,
    model: OpenVla<B>,
    ws: Workspace<B>,
    merge_norms: bool,
    frames: Vec<FrameIn>,
    /// Checkpoint stride K.
    pub stride: usize,
    /// Boundary b → per frame, the `t × d` stream entering current layer b. Key 0 always present.
    cache: BTreeMap<usize, Vec<Vec<f32>>>,
    /// Groups (input-layer terms) of the current layers.
    groups: Vec<Vec<Term>>,
    /// The last scored candidate's merged layer, reused if it is accepted.
    pending: Option<(usize, Vec<Term>, Layer<B>)>,
    /// The unpruned model's h_L per frame, when asked for at construction.
    pub reference: Option<Vec<Vec<f32>>>,
    pub stats: EngineStats,
}

/// `Σ coef · W` of the input layers `terms` for the tensor `suffix`, with surgery's arithmetic (f32,
/// terms in order, zero coefficients skipped, one rounding to bf16), as f32 values.
fn merged_tensor(ck: &Checkpoint, terms: &[Term], suffix: &str) -> Result<(Vec<f32>, Vec<usize>)> {
    let name = |l: usize| format!("{LLM}.layers.{l}.{suffix}");
    let mut srcs = Vec::new();
    for t in terms.iter().filter(|t| t.coef != 0.0) {
        srcs.push((ck.get(&name(t.layer))?, t.coef as f32));
    }
    if srcs.is_empty() {
        srcs.push((ck.get(&name(terms[0].layer))?, 0.0));
    }
    let shape = srcs[0].0.shape.clone();
    for (t, _) in &srcs[1..] {
        if t.shape != shape {
            return Err(Error::Usage(format!(
                "cannot merge {} {:?} with {} {:?}: different widths",
                srcs[0].0.name, shape, t.name, t.shape
            )));
        }
    }
    let (rows, cols) = match shape.len() {
        1 => (1, shape[0]),
        2 => (shape[0], shape[1]),
        _ => return Err(Error::Usage(format!("{}: unexpected shape {shape:?}", srcs[0].0.name))),
    };
    let mut out = vec![0f32; rows * cols];
    if cols == 0 {
        return Ok((out, shape));
    }
    out.par_chunks_mut(cols).enumerate().for_each_init(
        || vec![0f32; cols],
        |tmp, (r, o)| {
            let read = |t: &vla_runtime::checkpoint::TensorRef, o: &mut [f32]| {
                if t.shape.len() == 1 {
                    t.rows_to_f32(0, t.shape[0], o)
                } else {
                    t.rows_to_f32(r, r + 1, o)
                }
            };
            let (t0, c0) = srcs[0];
            read(t0, o);
            if c0 != 1.0 {
                o.iter_mut().for_each(|x| *x *= c0);
            }
            for &(t, c) in &srcs[1..] {
                read(t, tmp);
                o.iter_mut().zip(tmp.iter()).for_each(|(o, x)| *o += c * x);
            }
            o.iter_mut().for_each(|x| *x = half::bf16::from_f32(*x).to_f32());
        },
    );
    Ok((out, shape))
}

impl<'b, B: Backend> DlpEngine<'b, B> {
    /// Loads `input` on `be`, computes every frame's decoder input (the only use of the vision towers)
    /// and, with `want_reference`, the h_L of the input model itself (stored in `reference`).
    pub fn new(
        be: &'b B,
        input: &Path,
        prep: &[Prepared],
        positions: Positions,
        merge_norms: bool,
        eo: &DlpEngineOptions,
        want_reference: bool,
    ) -> Result<Self> {
        let (_, spec_in, ck) = open_checkpoint(input)?;
        let model = OpenVla::load(be, &ck, &spec_in)?;
        let max_text = prep.iter().map(|p| p.prompt.len()).max().unwrap_or(1).max(1);
        let max_new = prep.iter().map(|p| p.targets.len()).max().unwrap_or(1).max(1);
        let mut ws = model.workspace(be, max_text, max_new)?;
        let n = spec_in.llm.layers.len();
        let d = spec_in.llm.hidden;
        let mut frames = Vec::with_capacity(prep.len());
        let mut h0 = Vec::with_capacity(prep.len());
        for p in prep {
            let h = model.decoder_input(be, &mut ws, &p.pixels, &p.prompt, &p.targets)?;
            // The evaluator's rows: the action positions of all targets, the first `m` of them
            // (`Last` is the first action position).
            let all = model.position_rows(p.prompt.len(), p.targets.len(), Positions::Action(p.targets.len()))?;
            let m = match positions {
                Positions::Action(m) => m.min(all.len()),
                Positions::Last => 1,
            };
            frames.push(FrameIn { t: h.len() / d, rows: all[..m].to_vec() });
            h0.push(h);
        }
        let stride = eo.checkpoint_stride.unwrap_or_else(|| (n as f64).sqrt().ceil() as usize).max(1);
        let mut e = DlpEngine {
            be,
            groups: (0..n).map(|i| vec![Term { layer: i, coef: 1.0 }]).collect(),
            ck,
            spec_in,
            model,
            ws,
            merge_norms,
            frames,
            stride,
            cache: BTreeMap::from([(0, h0)]),
            pending: None,
            reference: None,
            stats: EngineStats::default(),
        };
        e.note_cache();
        if want_reference {
            // The input model as loaded (what `Evaluator` runs), seeding the checkpoints.
            e.reference = Some(e.run_from(0, true)?);
        }
        // A candidate checkpoint stores every decoder tensor in bf16: a layer whose tensors are not
        // bf16 is scored rounded, as the checkpoint path would (only for non-bf16 inputs).
        let mut rebuilt = false;
        for i in 0..n {
            let all_bf16 = HostLayer::SUFFIXES
                .iter()
                .all(|s| e.ck.get(&format!("{LLM}.layers.{i}.{s}")).is_ok_and(|t| t.dtype == Dtype::BF16));
            if !all_bf16 {
                let l = e.build_layer(&[Term { layer: i, coef: 1.0 }])?;
                e.model.llm.replace_layers(i..i + 1, vec![l])?;
                rebuilt = true;
            }
        }
        if rebuilt {
            e.invalidate_above(0);
        }
        Ok(e)
    }

    pub fn num_layers(&self) -> usize {
        self.model.llm.layers.len()
    }

    /// Bytes of one cached boundary (all frames).
    pub fn boundary_bytes(&self) -> usize {
        self.frames.iter().map(|f| f.t).sum::<usize>() * self.spec_in.llm.hidden * 4
    }

    /// The most boundaries the cache holds for the input model: `ceil(L / K) + K − 1` (module docs).
    pub fn max_boundaries(&self) -> usize {
        let l = self.spec_in.llm.layers.len().max(1);
        l.div_ceil(self.stride) + self.stride - 1
    }

    fn note_cache(&mut self) {
        let nb = self.cache.len();
        self.stats.peak_boundaries = self.stats.peak_boundaries.max(nb);
        self.stats.peak_cache_bytes = self.stats.peak_cache_bytes.max(nb * self.boundary_bytes());
    }

    /// Errors unless the engine's layers are those of `cur`.
    fn check_current(&self, cur: &DepthEdit) -> Result<()> {
        if cur.groups() != self.groups.as_slice() {
            return Err(Error::Usage("internal: DLP engine out of step with the search".into()));
        }
        Ok(())
    }

    /// The layer `Σ coef · layer[term]` of the input model, built on the host and uploaded.
    fn build_layer(&self, terms: &[Term]) -> Result<Layer<B>> {
        let ls: LayerSpec = self.spec_in.llm.layers[terms[0].layer];
        if let Some(t) = terms.iter().find(|t| self.spec_in.llm.layers[t.layer] != ls) {
            return Err(Error::Usage(format!(
                "cannot merge layers {} and {}: different widths ({ls:?} vs {:?})",
                terms[0].layer, t.layer, self.spec_in.llm.layers[t.layer]
            )));
        }
        let mut tensors: [Vec<f32>; 9] = Default::default();
        for (slot, suffix) in tensors.iter_mut().zip(HostLayer::SUFFIXES) {
            let own = [Term { layer: terms[0].layer, coef: 1.0 }];
            let ts: &[Term] = if suffix.ends_with("layernorm.weight") && !self.merge_norms { &own } else { terms };
            *slot = merged_tensor(&self.ck, ts, suffix)?.0;
        }
        Ok(self.model.llm.layer_from_host(self.be, ls, &HostLayer::from_tensors(tensors))?)
    }

    /// Drops every cached boundary above `b`.
    fn invalidate_above(&mut self, b: usize) {
        self.cache.retain(|&k, _| k <= b);
    }

    /// Makes sure boundary `j` is cached (module docs).
    fn ensure_input(&mut self, j: usize) -> Result<()> {
        if self.cache.contains_key(&j) {
            return Ok(());
        }
        let kk = self.stride;
        let seg = j / kk * kk;
        // Segment boundaries of other segments go; checkpoints and boundary 0 stay.
        self.cache.retain(|&b, _| b % kk == 0 || (b >= seg && b < seg + kk));
        let from = *self.cache.range(..=j).next_back().map(|x| x.0).unwrap_or(&0);
        let mut fresh: BTreeMap<usize, Vec<Vec<f32>>> = (from + 1..=j)
            .filter(|b| b % kk == 0 || *b >= seg)
            .map(|b| (b, Vec::with_capacity(self.frames.len())))
            .collect();
        let d = self.spec_in.llm.hidden;
        let (be, model, ws, cache) = (self.be, &self.model, &mut self.ws, &self.cache);
        for (i, f) in self.frames.iter().enumerate() {
            let h = &cache[&from][i];
            model.run_layers(be, ws, h, f.t, from..j, &mut |l, ws| {
                if let Some(v) = fresh.get_mut(&(l + 1)) {
                    v.push(be.read(&ws.llm.h, 0, f.t * d)?);
                }
                Ok(())
            })?;
        }
        let runs = (j - from) * self.frames.len();
        self.stats.layer_runs += runs;
        self.stats.fill_layer_runs += runs;
        self.cache.extend(fresh);
        self.note_cache();
        Ok(())
    }

    /// h_L of every frame for the current layers, from boundary `first` (which must be cached); with
    /// `store`, the checkpoints above `first` are cached on the way.
    fn run_from(&mut self, first: usize, store: bool) -> Result<Vec<Vec<f32>>> {
        let n = self.model.llm.layers.len();
        let kk = self.stride;
        let d = self.spec_in.llm.hidden;
        let mut fresh: BTreeMap<usize, Vec<Vec<f32>>> = if store {
            (first + 1..n).filter(|b| b % kk == 0 && !self.cache.contains_key(b)).map(|b| (b, Vec::new())).collect()
        } else {
            BTreeMap::new()
        };
        let (be, model, ws, cache) = (self.be, &self.model, &mut self.ws, &self.cache);
        let mut out = Vec::with_capacity(self.frames.len());
        for (i, f) in self.frames.iter().enumerate() {
            let h = &cache[&first][i];
            model.run_layers(be, ws, h, f.t, first..n, &mut |l, ws| {
                if let Some(v) = fresh.get_mut(&(l + 1)) {
                    v.push(be.read(&ws.llm.h, 0, f.t * d)?);
                }
                Ok(())
            })?;
            let st = &mut ws.llm;
            let mut hid = Vec::with_capacity(f.rows.len() * d);
            for &r in &f.rows {
                model.llm.final_norm(be, st, r)?;
                hid.extend(be.read(&st.y, 0, d)?);
            }
            out.push(hid);
        }
        self.stats.layer_runs += (n - first) * self.frames.len();
        self.cache.extend(fresh);
        self.note_cache();
        Ok(out)
    }

    /// h_L of every frame for the current model, a full pass from the decoder input (tests).
    pub fn full_hidden(&mut self) -> Result<Vec<Vec<f32>>> {
        self.run_from(0, false)
    }

    /// h_L of every frame for `cand` = the current model with layers `(pos − 1, pos)` merged as in
    /// `cand`: only layers `pos − 1 ..` run, from the cached stream entering layer `pos − 1`.
    pub fn candidate_hidden(&mut self, pos: usize, cand: &DepthEdit) -> Result<Vec<Vec<f32>>> {
        let n = self.model.llm.layers.len();
        if pos == 0 || pos >= n || cand.groups().len() + 1 != n {
            return Err(Error::Usage(format!("DLP candidate at position {pos} of {n} layers")));
        }
        self.pending = None;
        let group = cand.groups()[pos - 1].clone();
        self.ensure_input(pos - 1)?;
        let layer = self.build_layer(&group)?;
        let pair = self.model.llm.replace_layers(pos - 1..pos + 1, vec![layer])?;
        let res = self.run_from(pos - 1, false);
        let mut back = self.model.llm.replace_layers(pos - 1..pos, pair)?;
        self.stats.candidates += 1;
        if let Some(l) = back.pop() {
            self.pending = Some((pos, group, l));
        }
        res
    }

    /// `cand` (scored at `pos`) becomes the current model: its merged layer replaces the pair.
    pub fn accept(&mut self, pos: usize, cand: &DepthEdit) -> Result<()> {
        let group = cand.groups()[pos - 1].clone();
        let layer = match self.pending.take() {
            Some((p, g, l)) if p == pos && g == group => l,
            _ => self.build_layer(&group)?,
        };
        drop(self.model.llm.replace_layers(pos - 1..pos + 1, vec![layer])?);
        self.groups = cand.groups().to_vec();
        self.invalidate_above(pos - 1);
        Ok(())
    }

    /// The decoder (its current layers), for tests.
    pub fn llm(&self) -> &Llama<B> {
        &self.model.llm
    }
}

/// The `[[upper, cos, accepted], ...]` form of the decisions (spec §8.2).
pub fn decision_tuples(d: &[DlpDecision]) -> Value {
    Value::Array(d.iter().map(|x| json!([x.upper, x.cos, x.accepted])).collect())
}

/// Writes the result of a depth edit with surgery's writer.
#[allow(clippy::too_many_arguments)]
pub fn write_depth(
    input: &Path,
    out: &Path,
    edit: &DepthEdit,
    merge_norms: bool,
    recipe: Value,
    decisions: Value,
    progress: bool,
    title: String,
) -> Result<Outcome> {
    let wopts = WriteOptions { shard_bytes: None, progress, title: Some(title), notes: vec![] };
    surgery::write_pruned(input, out, &plan_of(edit, merge_norms), recipe, decisions, &wopts)
}

/// A task metric over kept-layer masks (higher = better).
pub trait TaskMetric {
    fn name(&self) -> String;
    /// Score and a tie-breaker (higher = better) of the model with `keep[i] = false` layers removed.
    fn evaluate(&mut self, keep: &[bool]) -> Result<(f64, f64, Value)>;
}

/// The offline proxy (§5.3) on prepared held-out frames.
pub struct ProxyMetric<'a> {
    pub ev: Box<dyn FrameEval>,
    pub prep: &'a [Prepared],
}

impl TaskMetric for ProxyMetric<'_> {
    fn name(&self) -> String {
        format!("proxy: −(L1_arm + L1_gripper) on {} frames, teacher forced; ties: token accuracy", self.prep.len())
    }
    fn evaluate(&mut self, keep: &[bool]) -> Result<(f64, f64, Value)> {
        let skip: Vec<bool> = keep.iter().map(|k| !k).collect();
        let res = self.ev.run_all(self.prep, Some(&skip))?;
        let m = Metrics::mean(&res.iter().map(|r| r.metrics).collect::<Vec<_>>());
        Ok((-m.l1(), m.acc, serde_json::to_value(m).unwrap_or_default()))
    }
}

/// What an external evaluator receives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EvalInput {
    Mask,
    Checkpoint,
}

/// An external evaluator command (protocol in the module docs).
pub struct ExternalMetric {
    pub command: String,
    pub mode: EvalInput,
    pub model: PathBuf,
    pub protected: BTreeSet<usize>,
}

impl ExternalMetric {
    fn query(&self, req: &Value) -> Result<f64> {
        let mut child = Command::new("sh")
            .arg("-c")
            .arg(&self.command)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| Error::Usage(format!("evaluator `{}`: cannot start: {e}", self.command)))?;
        if let Some(mut stdin) = child.stdin.take() {
            let line = format!("{req}\n");
            // An evaluator that does not read its input is allowed (broken pipe ignored).
            let _ = stdin.write_all(line.as_bytes());
        }
        let out = child.wait_with_output().map_err(|e| Error::Usage(format!("evaluator `{}`: {e}", self.command)))?;
        if !out.status.success() {
            return Err(Error::Usage(format!("evaluator `{}` failed ({})", self.command, out.status)));
        }
        let text = String::from_utf8_lossy(&out.stdout);
        for line in text.lines().rev().map(str::trim).filter(|l| !l.is_empty()) {
            if let Ok(v) = serde_json::from_str::<Value>(line) {
                if let Some(x) = v.get("success_rate").and_then(Value::as_f64) {
                    return Ok(x);
                }
            }
        }
        Err(Error::Usage(format!(
            "evaluator `{}`: no JSON object with a numeric `success_rate` on stdout (got {:?})",
            self.command,
            text.chars().take(200).collect::<String>()
        )))
    }
}

impl TaskMetric for ExternalMetric {
    fn name(&self) -> String {
        format!("external evaluator `{}` ({:?} input): success_rate", self.command, self.mode)
    }
    fn evaluate(&mut self, keep: &[bool]) -> Result<(f64, f64, Value)> {
        let skipped: Vec<usize> = (0..keep.len()).filter(|&i| !keep[i]).collect();
        let mut req = json!({
            "protocol": "vla-prune-eval/1",
            "num_layers": keep.len(),
            "layer_mask": keep,
            "skipped_layers": skipped,
        });
        let sr = match self.mode {
            EvalInput::Mask => {
                req["model"] = json!(self.model.display().to_string());
                self.query(&req)?
            }
            EvalInput::Checkpoint => {
                let tmp = TempDir::new("talp")?;
                let mut edit = DepthEdit::new(keep.len(), BTreeSet::new());
                for &l in &skipped {
                    edit.drop_layer(l)?;
                }
                let dir = write_temp(&self.model, &edit, true, &tmp)?;
                req["checkpoint"] = json!(dir.display().to_string());
                self.query(&req)?
            }
        };
        Ok((sr, 0.0, json!({"success_rate": sr})))
    }
}

/// TALP settings.
#[derive(Debug, Clone)]
pub struct TalpOptions {
    pub target: DepthTarget,
    pub protected: BTreeSet<usize>,
    /// Re-measure the remaining layers after each removal (else: one static ranking).
    pub iterative: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct TalpScore {
    pub round: usize,
    pub layer: usize,
    pub score: f64,
    pub tiebreak: f64,
    /// Score of the current model minus the score with this layer also removed (lower = less important).
    pub delta: f64,
    pub details: Value,
}

#[derive(Debug, Clone, Serialize)]
pub struct TalpResult {
    pub metric: String,
    pub baseline: f64,
    pub target_removed: usize,
    /// Removed input layers, in removal order.
    pub removed: Vec<usize>,
    pub kept: Vec<usize>,
    pub scores: Vec<TalpScore>,
    pub final_score: Option<f64>,
}

/// Runs TALP on a model of `n` layers with `metric`.
pub fn talp(n: usize, metric: &mut dyn TaskMetric, o: &TalpOptions, bar: &ProgressBar) -> Result<TalpResult> {
    let k = o.target.layers(n);
    let free: Vec<usize> = (0..n).filter(|l| !o.protected.contains(l)).collect();
    if k > free.len() {
        return Err(Error::Usage(format!("cannot remove {k} layers: only {} are not protected", free.len())));
    }
    let mut keep = vec![true; n];
    let (base, _, _) = metric.evaluate(&keep)?;
    let mut cur = base;
    let mut removed = Vec::new();
    let mut scores = Vec::new();
    let rounds = if o.iterative { k } else { usize::from(k > 0) };
    bar.set_length((if o.iterative { (0..k).map(|r| free.len() - r).sum() } else { free.len() }) as u64);
    bar.set_message("talp evaluations");
    for round in 1..=rounds {
        let mut cands = Vec::new();
        for &l in free.iter().filter(|&&l| keep[l]) {
            let mut m = keep.clone();
            m[l] = false;
            let (s, t, d) = metric.evaluate(&m)?;
            info!(round, layer = l, score = s, delta = cur - s, "talp");
            scores.push(TalpScore { round, layer: l, score: s, tiebreak: t, delta: cur - s, details: d });
            cands.push((cur - s, -t, l));
            bar.inc(1);
        }
        // Least harmful first; ties: better tie-breaker, then higher layer index.
        cands.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)).then(b.2.cmp(&a.2)));
        let take = if o.iterative { 1 } else { k };
        for &(_, _, l) in cands.iter().take(take) {
            keep[l] = false;
            removed.push(l);
        }
        if o.iterative {
            cur = scores
                .iter()
                .rev()
                .find(|s| s.round == round && s.layer == removed[removed.len() - 1])
                .map_or(cur, |s| s.score);
        }
    }
    bar.finish_and_clear();
    let final_score = if k > 0 && !o.iterative {
        Some(metric.evaluate(&keep)?.0)
    } else if k > 0 {
        Some(cur)
    } else {
        None
    };
    Ok(TalpResult {
        metric: metric.name(),
        baseline: base,
        target_removed: k,
        removed,
        kept: (0..n).filter(|&l| keep[l]).collect(),
        scores,
        final_score,
    })
}
