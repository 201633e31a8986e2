//! Data-driven depth pruning: DLP (spec §4, top-down sliding-window merges accepted by the final
//! hidden state cosine) and TALP (spec §5, removing the layers whose removal hurts a pluggable task
//! metric least).
//!
//! # How DLP evaluates a candidate
//!
//! Each candidate merge is materialised as a **temporary checkpoint** written with surgery's own writer
//! ([`surgery::write_pruned`], the exact merge arithmetic of the final output: f32 `Σ coef·W`, one bf16
//! rounding), loaded with the runtime's loader, run on the calibration frames and deleted. This is the
//! simplest path that is guaranteed to score exactly what is finally written, and it is fast for the
//! tiny model (milliseconds per candidate). For OpenVLA-7B it costs one ~13 GB write per candidate,
//! which is far too slow: the device-scale path (in-memory merge of the two layers' matrices with
//! `Backend::matrix_from_f32`, suffix-only forwards from a cached residual stream, §4.5) needs the runtime
//! to expose per-layer weight replacement and is **not implemented yet**.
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

use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};

use indicatif::ProgressBar;
use serde::Serialize;
use serde_json::{json, Value};
use tracing::info;
use vla_runtime::model::teacher::Positions;

use crate::error::{io, Error, Result};
use crate::prune::calib::CalibSet;
use crate::prune::proxy::{mean_cosine, Evaluator, FrameResult, Metrics, Prepared};
use crate::prune::surgery::{self, DepthEdit, OutLayer, Outcome, SurgeryPlan, WriteOptions};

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
/// reference h_L.
pub fn reference_hidden(dir: &Path, calib: &CalibSet, prep: &[Prepared], positions: Positions) -> Result<Vec<FrameResult>> {
    Evaluator::for_frames(dir, calib, prep, positions)?.run_all(prep, None)
}

/// DLP with the candidates compared against `reference` (the h_L of an earlier model, e.g. the
/// unpruned one when `input` is already depth-pruned by an earlier stage: Appendix B, "compare DLP
/// candidates against the original model's h_L"); `None`: against `input` itself.
pub fn dlp_against(
    input: &Path,
    calib: &CalibSet,
    prep: &[Prepared],
    o: &DlpOptions,
    bar: &ProgressBar,
    reference: Option<&[FrameResult]>,
) -> Result<DlpResult> {
    if !(0.0..=1.0).contains(&o.alpha) {
        return Err(Error::Usage(format!("--alpha {} must be in [0, 1]", o.alpha)));
    }
    let mut base = Evaluator::for_frames(input, calib, prep, o.positions)?;
    let n = base.num_layers();
    let reference: Vec<FrameResult> = match reference {
        Some(r) if r.len() == prep.len() => r.to_vec(),
        Some(r) => {
            return Err(Error::Usage(format!("DLP reference has {} frames, the calibration set {}", r.len(), prep.len())))
        }
        None => base.run_all(prep, None)?,
    };
    drop(base);
    let k = o.target.layers(n);
    let mut edit = DepthEdit::new(n, o.protected.clone());
    let mut decisions = Vec::new();
    let mut removed = 0usize;
    let mut pass = 0usize;
    let mut stop = "target reached";
    bar.set_length(k as u64);
    bar.set_message("dlp merges");
    let score = |edit: &DepthEdit| -> Result<f64> {
        let tmp = TempDir::new("dlp")?;
        let dir = write_temp(input, edit, o.merge_norms, &tmp)?;
        let mut ev = Evaluator::for_frames(&dir, calib, prep, o.positions)?;
        let res = ev.run_all(prep, None)?;
        Ok(mean_cosine(&reference, &res))
    };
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
            let s = score(&cand)?;
            let ok = s >= o.tau;
            info!(pass, lower = lo, upper = up, cos = s, accepted = ok, "dlp candidate");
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
                edit = cand;
                removed += 1;
                accepted_this_pass += 1;
                bar.inc(1);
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
    pub ev: Evaluator,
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
