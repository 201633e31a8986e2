//! The combined DWIP pipeline (`vla-prune dwip`, spec §7): the recipe's depth stages in order (DLP
//! and/or TALP, each capped so that depth alone never overshoots the parameter target), then the width
//! stage (Taylor WP) with the mean ratio solved by [`plan::plan`]'s bisection so that the final model
//! hits the target within its tolerance, given the per-layer allocation from the depth-pruned model's
//! input/output similarities (§6.4, §7.3). One final model directory is written.
//!
//! # Stages
//!
//! * **Depth amount.** `ratio` = `ceil(ratio · L0)` layers of the *original* model (§1.2), `layers` =
//!   that count, `target_params` = the fewest layers that reach the target (§7.2). With a global
//!   parameter target (the width stage's `target_params`, else the last depth stage's), each depth stage
//!   removes at most what the target still needs: if removing `k_fit` layers reaches the target's
//!   band the stage stops there; if `k_fit` layers overshoot it below the band and a width stage
//!   follows, one layer fewer is removed and the width stage closes the gap (the recipe's depth amount
//!   is the *threshold*, §7.1). `capped_by_target` in the record says when this happened.
//! * **DLP** ([`depth::dlp_against`]): candidates are compared with the h_L of the **original** model
//!   (Appendix B), also when an earlier stage (TALP) already removed layers. If DLP stops short of its
//!   count (no candidate reached τ, see `fallback_best`), the width stage closes the remaining gap.
//! * **TALP** ([`depth::talp`]): the built-in proxy on the calibration file's held-out frames (the
//!   calibration frames when it has none), or the recipe's external evaluator (layer-mask input).
//! * **WP** ([`taylor::wp_decide`]): similarities and Taylor scores on the depth-pruned model, the
//!   recipe's allocator, `r_max`, rounding and protected set; the mean ratio comes from the target.
//!
//! # Checkpoints
//!
//! Every intermediate model (after each depth stage that is followed by more work) is written from the
//! **original** checkpoint with the composed merge coefficients into a temporary directory (removed at
//! the end, also on error). The final model is written once, from the original checkpoint, with
//! surgery's writer (staged directory, validated by the runtime's loader, then renamed): each output
//! layer is `Σ coef · W[original]` in f32, rounded to bf16 once, then sliced to the kept heads and
//! channels. Its `dwip.decisions` block records the whole pipeline (see [`DwipOutcome`] and the
//! `decisions` JSON: per depth stage the merged / removed layers in stage and original indices, α and
//! every candidate's cosine, or the TALP scores; for the width stage the mean and per-layer ratios,
//! similarities and kept heads and channels), and `prune_report.{json,md}` the report.
//!
//! # What a recipe needs
//!
//! [`check_recipe`] returns a [`RecipeError`] for what the pipeline cannot run: no stage at all, a
//! `drop` depth stage (no selection method), `hidden_positions = "all"`, the second-order Taylor
//! variants, group reductions other than `sum`, and DLP stages that disagree on `merge_norms`.
//! Iterative WP (`iterative_steps = T > 1`) runs [`taylor::wp_decide_dir`]'s T steps.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;
use serde_json::{json, Value};
use tracing::{info, warn};
use vla_runtime::config::{LayerSpec, ModelSpec};
use vla_runtime::model::teacher::Positions;
use vla_runtime::policy::open_checkpoint;

use crate::error::{Error, Result};
use crate::prune::calib::CalibSet;
use crate::prune::depth::{
    self, DepthTarget, DlpOptions, EvalInput, ExternalMetric, ProxyMetric, TalpOptions, TaskMetric, TempDir,
};
use crate::prune::plan::{
    self, DepthAmount, DepthMethod, DepthStage, PruneSpec, WidthAmount, DEFAULT_TOLERANCE, PAPER_TOKENS,
};
use crate::prune::proxy::{self, FrameResult, Prepared};
use crate::prune::recipe::{HiddenPositions, Importance, Recipe, Reduction, TalpMetric, TalpVariant};
use crate::prune::report::Report;
use crate::prune::surgery::{self, OutLayer, SurgeryPlan, Term, WriteOptions};
use crate::prune::taylor::{self, CalibSample, TaylorVariant, WpOptions};
use crate::prune::ProgressBar;

/// What keeps a recipe from running through the DWIP pipeline.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RecipeError {
    #[error("{recipe}: the recipe has no `[[depth]]` stage and no `[width]` stage: nothing to prune")]
    NoStages { recipe: String },
    #[error("{recipe}: `{field}` = {value}: {why}")]
    Unsupported { recipe: String, field: String, value: String, why: String },
    #[error(
        "{recipe}: the DLP stages disagree on `merge_norms`; one output checkpoint has one rule for the norm gains"
    )]
    MixedMergeNorms { recipe: String },
}

/// Checks that `r` can run through [`dwip`].
pub fn check_recipe(r: &Recipe) -> std::result::Result<(), RecipeError> {
    let recipe = r.path.display().to_string();
    let unsupported = |field: String, value: &str, why: &str| RecipeError::Unsupported {
        recipe: recipe.clone(),
        field,
        value: value.to_string(),
        why: why.to_string(),
    };
    if r.depth.is_empty() && r.width.is_none() {
        return Err(RecipeError::NoStages { recipe });
    }
    let mut merge_norms = BTreeSet::new();
    for (i, d) in r.depth.iter().enumerate() {
        if d.method == DepthMethod::Drop {
            return Err(unsupported(
                format!("depth[{i}].method"),
                "\"drop\"",
                "the pipeline selects layers with data: use \"dlp\" or \"talp\" (or `vla-prune apply --drop` for explicit layers)",
            ));
        }
        if d.hidden_positions == Some(HiddenPositions::All) {
            return Err(unsupported(
                format!("depth[{i}].hidden_positions"),
                "\"all\"",
                "the runtime's teacher-forced pass returns the action positions or the last one: use \"action\" or \"last\"",
            ));
        }
        if d.method == DepthMethod::Dlp {
            merge_norms.insert(d.merge_norms.unwrap_or(true));
        }
    }
    if merge_norms.len() > 1 {
        return Err(RecipeError::MixedMergeNorms { recipe });
    }
    if let Some(w) = &r.width {
        match w.importance {
            Importance::ParamFirst | Importance::Vectorize => {}
            other => return Err(unsupported(
                "width.importance".into(),
                &format!("{:?}", serde_json::to_value(other).unwrap_or_default()),
                "the second-order variants (diagonal Fisher) are not implemented: use \"param_first\" or \"vectorize\"",
            )),
        }
        if w.reduction != Reduction::Sum {
            return Err(unsupported(
                "width.reduction".into(),
                &format!("{:?}", serde_json::to_value(w.reduction).unwrap_or_default()),
                "only the group reduction \"sum\" is implemented",
            ));
        }
    }
    Ok(())
}

/// How the pipeline runs and writes.
#[derive(Debug, Clone, Default)]
pub struct DwipOptions {
    /// Where every pass runs: DLP's candidates and reference, TALP's proxy, WP's forward and backward.
    pub device: vla_runtime::Device,
    /// Progress bars on stderr.
    pub progress: bool,
    /// Largest shard of the output (default: as the input).
    pub shard_bytes: Option<usize>,
    /// The calibration file's path, for the record.
    pub calib_path: Option<PathBuf>,
}

/// One depth stage as run.
#[derive(Debug, Clone, Serialize)]
pub struct DepthStageOutcome {
    pub stage: usize,
    pub method: DepthMethod,
    pub label: Option<String>,
    /// Layers the recipe's amount asks for.
    pub requested: usize,
    /// Layers the stage was run for (after the cap by the parameter target).
    pub target: usize,
    pub capped_by_target: bool,
    /// Layers actually removed.
    pub removed: usize,
    pub layers_before: usize,
    pub layers_after: usize,
    pub params_after: usize,
    /// Original layer anchors (lowest source layer) of the model after the stage.
    pub layers: Vec<usize>,
    /// Method-specific record (DLP merges and candidates, TALP scores).
    pub details: Value,
}

/// What the pipeline produced.
#[derive(Debug, Clone, Serialize)]
pub struct DwipOutcome {
    pub out: PathBuf,
    pub recipe: String,
    pub base_parameters: usize,
    pub total_parameters: usize,
    /// The parameter count the stages planned (width: the plan's solve with this model's similarities).
    pub planned_parameters: usize,
    /// `vla-prune plan` of the same recipe (data-free: highest layers, uniform allocation).
    pub data_free_plan_parameters: Option<usize>,
    pub target_params: Option<f64>,
    pub tolerance: f64,
    /// (total − target) / target.
    pub target_error: Option<f64>,
    pub decoder_layers: usize,
    pub depth: Vec<DepthStageOutcome>,
    pub width: Option<Value>,
    pub seconds: f64,
    #[serde(skip)]
    pub report: Report,
}

/// `Σ coef · prev[layer]` for every group of `stage` (stage groups name layers of the model `prev`
/// describes in original layers).
fn compose(prev: &[Vec<Term>], stage: &[Vec<Term>]) -> Vec<Vec<Term>> {
    stage
        .iter()
        .map(|g| {
            let mut acc: BTreeMap<usize, f64> = BTreeMap::new();
            for t in g {
                for s in &prev[t.layer] {
                    *acc.entry(s.layer).or_default() += t.coef * s.coef;
                }
            }
            acc.into_iter().map(|(layer, coef)| Term { layer, coef }).collect()
        })
        .collect()
}

fn depth_spec(spec0: &ModelSpec, groups: &[Vec<Term>]) -> ModelSpec {
    plan::with_layers(spec0, groups.iter().map(|g| spec0.llm.layers[g[0].layer]).collect::<Vec<LayerSpec>>())
}

/// Fewest layers removed from `spec` (highest non-protected first, all layers the same size) that
/// bring it to at most `target · (1 + tolerance)`; `None` if even all free layers do not.
fn layers_to_fit(spec: &ModelSpec, stage: &DepthStage, target: f64, tolerance: f64) -> Option<usize> {
    let st = DepthStage { amount: DepthAmount::TargetParams { target, tolerance }, ..stage.clone() };
    plan::plan(spec, &PruneSpec { depth: vec![st], width: None, tokens: PAPER_TOKENS }).ok().map(|p| p.depth[0].removed)
}

fn params_after_removing(spec: &ModelSpec, stage: &DepthStage, k: usize) -> Result<usize> {
    let st = DepthStage { amount: DepthAmount::Layers(k), ..stage.clone() };
    Ok(plan::plan(spec, &PruneSpec { depth: vec![st], width: None, tokens: PAPER_TOKENS })?.pruned.total_params)
}

/// The layers a depth stage removes from `spec`: `requested`, capped by a global parameter target
/// `(target, tolerance)`: at most the fewest layers that reach `target · (1 + tolerance)`, one fewer if
/// that overshoots below `target · (1 − tolerance)` and a width stage follows to close the gap.
pub fn capped_depth(
    spec: &ModelSpec,
    stage: &DepthStage,
    requested: usize,
    target: Option<(f64, f64)>,
    width_follows: bool,
) -> Result<usize> {
    let Some((t, tol)) = target else { return Ok(requested) };
    let Some(mut fit) = layers_to_fit(spec, stage, t, tol) else { return Ok(requested) };
    if width_follows && fit > 0 && (params_after_removing(spec, stage, fit)? as f64) < t * (1.0 - tol) {
        fit -= 1;
    }
    Ok(requested.min(fit))
}

/// Writes the depth-only model `groups` of `input` into a fresh temporary directory.
fn write_intermediate(input: &Path, groups: &[Vec<Term>], merge_norms: bool) -> Result<(TempDir, PathBuf)> {
    let tmp = TempDir::new("dwip")?;
    let dir = tmp.0.join("ckpt");
    let sp = SurgeryPlan {
        layers: groups.iter().map(|g| OutLayer { terms: g.clone(), ..OutLayer::default() }).collect(),
        merge_norms,
    };
    surgery::write_pruned(
        input,
        &dir,
        &sp,
        json!({"mode": "dwip intermediate"}),
        Value::Null,
        &WriteOptions::default(),
    )?;
    Ok((tmp, dir))
}

fn bar(progress: bool) -> ProgressBar {
    if !progress {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(0);
    b.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b
}

/// Runs the DWIP pipeline of `recipe` on the model directory `model` with the calibration set `calib`
/// and writes the pruned model to `out`.
pub fn dwip(recipe: &Recipe, model: &Path, calib: &CalibSet, out: &Path, opts: &DwipOptions) -> Result<DwipOutcome> {
    let t0 = Instant::now();
    check_recipe(recipe).map_err(|e| Error::Usage(e.to_string()))?;
    crate::prune::check_device(opts.device)?;
    let (_, spec0, ck0) = open_checkpoint(model)?;
    let base_total = ck0.num_params();
    drop(ck0);
    let l0 = spec0.llm.layers.len();
    let ps = recipe.prune_spec();
    let data_free = plan::plan(&spec0, &ps).ok().map(|p| p.pruned.total_params);

    // The global parameter target and its tolerance.
    let (target, tolerance) = match (&recipe.width, recipe.depth.last()) {
        (Some(w), _) if w.target_params.is_some() => (w.target_params, w.tolerance.unwrap_or(DEFAULT_TOLERANCE)),
        (_, Some(d)) if d.target_params.is_some() => (d.target_params, d.tolerance.unwrap_or(DEFAULT_TOLERANCE)),
        _ => (None, DEFAULT_TOLERANCE),
    };
    let merge_norms = recipe.depth.iter().find_map(|d| d.merge_norms).unwrap_or(true);
    if calib.samples.len() != recipe.calibration.n {
        warn!(
            file = calib.samples.len(),
            recipe = recipe.calibration.n,
            "calibration set size differs from the recipe's"
        );
    }

    // Frames, prepared once (the tokenizer, preprocessor and statistics are the same in every stage).
    let needs_cal = recipe.width.is_some() || recipe.depth.iter().any(|d| d.method == DepthMethod::Dlp);
    let prep_cal: Vec<Prepared> = if needs_cal { proxy::prepare(model, calib, &calib.samples)? } else { Vec::new() };
    let needs_eval =
        recipe.depth.iter().any(|d| d.method == DepthMethod::Talp && d.metric != Some(TalpMetric::External));
    let (eval_frames, eval_heldout) = calib.eval_frames();
    let prep_eval: Vec<Prepared> = if needs_eval { proxy::prepare(model, calib, eval_frames)? } else { Vec::new() };
    let mut references: Vec<(Positions, Vec<FrameResult>)> = Vec::new();

    let mut groups: Vec<Vec<Term>> = (0..l0).map(|i| vec![Term { layer: i, coef: 1.0 }]).collect();
    let mut cur_dir = model.to_path_buf();
    let mut _cur_tmp: Option<TempDir> = None;
    let mut stages = Vec::new();
    let n_stages = recipe.depth.len();
    for (si, (d, st)) in recipe.depth.iter().zip(&ps.depth).enumerate() {
        let cur_spec = depth_spec(&spec0, &groups);
        let n = cur_spec.llm.layers.len();
        let prot = d.protected.resolve(n)?;
        let free = n - prot.len();
        let requested = match st.amount {
            DepthAmount::Ratio(r) => plan::depth_layers_removed(r, l0),
            DepthAmount::Layers(k) => k,
            DepthAmount::TargetParams { target, tolerance } => layers_to_fit(&cur_spec, st, target, tolerance)
                .ok_or_else(|| {
                    Error::Usage(format!(
                        "depth stage {si}: removing all {free} non-protected layers still leaves more than {target} parameters"
                    ))
                })?,
        };
        if requested > free {
            return Err(Error::Usage(format!(
                "depth stage {si}: {requested} layers to remove, but only {free} of {n} are not protected"
            )));
        }
        let k = capped_depth(&cur_spec, st, requested, target.map(|t| (t, tolerance)), recipe.width.is_some())?;
        let capped = k < requested;
        info!(stage = si, method = ?d.method, requested, k, capped, layers = n, "dwip: depth stage");
        let (edit, details) = if k == 0 {
            (None, json!({"note": "nothing to remove"}))
        } else {
            match d.method {
                DepthMethod::Dlp => {
                    let positions = match d.hidden_positions.unwrap_or(HiddenPositions::Action) {
                        HiddenPositions::Last => Positions::Last,
                        _ => Positions::Action(7),
                    };
                    // While no layer is gone yet, DLP's engine computes the original h_L itself (on the
                    // device); afterwards it comes from the original model, once per position set.
                    let untouched = cur_dir == model;
                    if !untouched && !references.iter().any(|(p, _)| *p == positions) {
                        references.push((
                            positions,
                            depth::reference_hidden(opts.device, model, calib, &prep_cal, positions)?,
                        ));
                    }
                    let reference = references.iter().find(|(p, _)| *p == positions).map(|r| &r.1[..]);
                    let o = DlpOptions {
                        tau: d.tau.unwrap_or(0.9),
                        alpha: d.alpha.unwrap_or(0.5),
                        target: DepthTarget::Remove(k),
                        protected: prot.clone(),
                        merge_norms,
                        positions,
                        fallback_best: d.fallback_best.unwrap_or(false),
                    };
                    let r = depth::dlp_on_device(
                        opts.device,
                        &cur_dir,
                        &prep_cal,
                        &o,
                        &bar(opts.progress),
                        if untouched { None } else { reference },
                    )?;
                    if !r.reached_target {
                        warn!(stage = si, removed = r.removed, target = k, reason = %r.stop_reason, "dlp stopped short");
                    }
                    let orig = |a: usize| groups[a][0].layer;
                    let cand = |x: &depth::DlpDecision| {
                        json!({"pass": x.pass, "lower": x.lower, "upper": x.upper, "lower_original": orig(x.lower),
                            "upper_original": orig(x.upper), "cos": x.cos, "accepted": x.accepted, "fallback": x.fallback})
                    };
                    let details = json!({
                        "method": "DLP", "tau": o.tau, "alpha": o.alpha, "merge_norms": merge_norms,
                        "hidden_positions": d.hidden_positions.unwrap_or(HiddenPositions::Action),
                        "reference": "the original model's h_L", "fallback_best": o.fallback_best,
                        "protected": prot, "reached_target": r.reached_target, "stop_reason": r.stop_reason,
                        "merged": r.decisions.iter().filter(|x| x.accepted).map(cand).collect::<Vec<_>>(),
                        "candidates": r.decisions.iter().map(cand).collect::<Vec<_>>(),
                        "decisions": depth::decision_tuples(&r.decisions),
                    });
                    (Some(r.edit), details)
                }
                DepthMethod::Talp => {
                    let iterative = d.variant == Some(TalpVariant::Iterative);
                    let o = TalpOptions { target: DepthTarget::Remove(k), protected: prot.clone(), iterative };
                    let r = match (d.metric.unwrap_or(TalpMetric::Proxy), &d.evaluator) {
                        (TalpMetric::External, Some(cmd)) => {
                            let mut m = ExternalMetric {
                                command: cmd.clone(),
                                mode: EvalInput::Mask,
                                model: cur_dir.clone(),
                                protected: prot.clone(),
                            };
                            depth::talp(n, &mut m, &o, &bar(opts.progress))?
                        }
                        (TalpMetric::External, None) => {
                            return Err(Error::Usage(format!("depth[{si}]: metric \"external\" needs `evaluator`")))
                        }
                        (TalpMetric::Proxy, _) => {
                            let ev =
                                proxy::evaluator_on(opts.device, &cur_dir, calib, &prep_eval, Positions::Action(7))?;
                            let mut m = ProxyMetric { ev, prep: &prep_eval };
                            let metric: &mut dyn TaskMetric = &mut m;
                            depth::talp(n, metric, &o, &bar(opts.progress))?
                        }
                    };
                    let mut edit = surgery::DepthEdit::new(n, prot.clone());
                    for &l in &r.removed {
                        edit.drop_layer(l)?;
                    }
                    let details = json!({
                        "method": "TALP", "metric": r.metric, "iterative": iterative, "protected": prot,
                        "frames": if d.metric == Some(TalpMetric::External) { json!(null) } else { json!(prep_eval.len()) },
                        "heldout_frames": eval_heldout,
                        "removed_layers": r.removed, "removed_original": r.removed.iter().map(|&l| groups[l][0].layer).collect::<Vec<_>>(),
                        "baseline": r.baseline, "final_score": r.final_score, "scores": r.scores,
                    });
                    (Some(edit), details)
                }
                DepthMethod::Drop => unreachable!("rejected by check_recipe"),
            }
        };
        if let Some(e) = &edit {
            groups = compose(&groups, e.groups());
        }
        let after = depth_spec(&spec0, &groups);
        let removed = n - after.llm.layers.len();
        stages.push(DepthStageOutcome {
            stage: si,
            method: d.method,
            label: d.label.clone(),
            requested,
            target: k,
            capped_by_target: capped,
            removed,
            layers_before: n,
            layers_after: after.llm.layers.len(),
            params_after: plan::params_with_layers(&spec0, base_total, &after.llm.layers),
            layers: groups.iter().map(|g| g[0].layer).collect(),
            details,
        });
        let more = si + 1 < n_stages || recipe.width.is_some();
        if removed > 0 && more {
            let (tmp, dir) = write_intermediate(model, &groups, merge_norms)?;
            cur_dir = dir;
            _cur_tmp = Some(tmp); // the previous intermediate is removed here
        }
    }

    // Width.
    let dspec = depth_spec(&spec0, &groups);
    let nd = dspec.llm.layers.len();
    let mut layers: Vec<OutLayer> =
        groups.iter().map(|g| OutLayer { terms: g.clone(), ..OutLayer::default() }).collect();
    let mut width_record = None;
    let planned;
    if let Some(w) = &recipe.width {
        let amount = match (w.ratio, w.target_params) {
            (Some(r), _) => WidthAmount::Ratio(r),
            (_, Some(t)) => {
                WidthAmount::TargetParams { target: t, tolerance: w.tolerance.unwrap_or(DEFAULT_TOLERANCE) }
            }
            _ => unreachable!("validated by the recipe parser"),
        };
        let variant = match w.importance {
            Importance::Vectorize => TaylorVariant::Vectorize,
            _ => TaylorVariant::ParamFirst,
        };
        let wopts = WpOptions {
            ratio: w.ratio.unwrap_or(0.0),
            amount: Some(amount),
            allocation: plan::Allocation { kind: w.allocator, beta: w.beta, r_max: w.r_max },
            round_mlp_to: w.round_mlp_to,
            protected: w.protected.clone(),
            variant,
            steps: w.iterative_steps,
        };
        let samples: Vec<CalibSample> = prep_cal
            .iter()
            .map(|p| CalibSample { pixels: p.pixels.clone(), prompt: p.prompt.clone(), targets: p.targets.clone() })
            .collect();
        let tw = Instant::now();
        let r = taylor::wp_decide_dir(opts.device, &cur_dir, &samples, &wopts)?;
        info!(s = tw.elapsed().as_secs_f64(), params = r.planned_params, "dwip: width stage decided");
        let prot = w.protected.resolve(nd)?;
        let mut per_layer = Vec::with_capacity(nd);
        for (i, l) in layers.iter_mut().enumerate() {
            let src = dspec.llm.layers[i];
            l.protected = prot.contains(&i);
            l.ratio = r.ratios[i];
            l.kept_heads = (r.kept_heads[i].len() != src.num_heads).then(|| r.kept_heads[i].clone());
            l.kept_channels = (r.kept_channels[i].len() != src.intermediate).then(|| r.kept_channels[i].clone());
            per_layer.push(json!({
                "layer": i, "source_anchor": l.terms[0].layer, "protected": l.protected, "ratio": r.ratios[i],
                "similarity": r.similarities[i], "heads": r.kept_heads[i].len(), "channels": r.kept_channels[i].len(),
                "kept_heads": r.kept_heads[i], "kept_channels": r.kept_channels[i],
            }));
        }
        let dec = r.decision.as_ref();
        width_record = Some(json!({
            "method": "WP",
            "importance": format!("taylor first order ({})", serde_json::to_value(variant).unwrap_or_default().as_str().unwrap_or("")),
            "reduction": "sum",
            "loss": "mean cross-entropy of the teacher-forced action tokens",
            "calibration_loss": r.loss,
            "samples": samples.len(),
            "amount": amount,
            "closed_form_ratio": dec.and_then(|d| d.closed_form_ratio),
            "ratio_mean": dec.map(|d| d.ratio_mean),
            "target_error": dec.and_then(|d| d.target_error),
            "allocator": w.allocator,
            "beta": w.beta,
            "r_max": w.r_max,
            "round_mlp_to": w.round_mlp_to,
            "iterative_steps": w.iterative_steps,
            "step_losses": r.step_losses,
            "protected": w.protected.0,
            "similarities": r.similarities,
            "per_layer_ratio": r.ratios,
            "layers": per_layer,
            "params_after": r.planned_params,
        }));
        planned = r.planned_params;
    } else {
        let last = recipe.depth.last().map(|d| d.protected.clone()).unwrap_or_default();
        let prot = last.resolve(nd).unwrap_or_default();
        for (i, l) in layers.iter_mut().enumerate() {
            l.protected = prot.contains(&i);
        }
        planned = plan::params_with_layers(&spec0, base_total, &dspec.llm.layers);
    }
    if let (Some(t), None) = (target, &recipe.width) {
        let rel = (planned as f64 - t) / t;
        if rel.abs() > tolerance {
            return Err(Error::Usage(format!(
                "the depth stages end at {planned} parameters, {:+.3} % from the target {t} (tolerance {:.3} %); \
                 nothing was written (DLP stopped short? see `fallback_best`, or add a `[width]` stage)",
                rel * 100.0,
                tolerance * 100.0
            )));
        }
    }

    // The record and the final write.
    let depth_json = serde_json::to_value(&stages).unwrap_or_default();
    let decisions = json!({
        "pipeline": "dwip",
        "target_params": target,
        "tolerance": tolerance,
        "planned_parameters": planned,
        "data_free_plan_parameters": data_free,
        "depth": depth_json,
        "depth_layers": groups.iter().map(|g| g[0].layer).collect::<Vec<_>>(),
        "width": width_record,
        "calibration": {
            "file": opts.calib_path.as_ref().map(|p| p.display().to_string()),
            "n": calib.samples.len(), "seed": calib.seed, "source": calib.source,
            "frames": calib.samples.iter().map(|f| f.id).collect::<Vec<_>>(),
            "heldout": calib.heldout.iter().map(|f| f.id).collect::<Vec<_>>(),
        },
    });
    let mut rjson = recipe.to_json();
    rjson["mode"] = json!("vla-prune dwip: depth stages, then WP to the parameter target");
    let mut notes = Vec::new();
    for s in &stages {
        let what = match s.method {
            DepthMethod::Dlp => format!(
                "merges (original anchors lower+upper, cos): {}",
                s.details["merged"]
                    .as_array()
                    .map(|v| v
                        .iter()
                        .map(|m| format!(
                            "{}+{} ({:.4})",
                            m["lower_original"],
                            m["upper_original"],
                            m["cos"].as_f64().unwrap_or(f64::NAN)
                        ))
                        .collect::<Vec<_>>()
                        .join(", "))
                    .unwrap_or_default()
            ),
            _ => format!("removed original layers {}", s.details["removed_original"]),
        };
        notes.push(format!(
            "Depth stage {} ({:?}{}): {} of {} layers removed{}; {}.",
            s.stage,
            s.method,
            s.label.as_ref().map(|l| format!(", {l}")).unwrap_or_default(),
            s.removed,
            s.requested,
            if s.capped_by_target { " (capped by the parameter target)" } else { "" },
            what
        ));
    }
    if let Some(w) = &width_record {
        notes.push(format!(
            "Width (WP, {}): mean ratio {:.4} (closed form {}), allocator {}, MLP widths rounded to {}.",
            w["importance"].as_str().unwrap_or(""),
            w["ratio_mean"].as_f64().unwrap_or(f64::NAN),
            w["closed_form_ratio"].as_f64().map_or("n/a".into(), |x| format!("{x:.4}")),
            w["allocator"].as_str().unwrap_or(""),
            w["round_mlp_to"]
        ));
    }
    if let Some(t) = target {
        notes.push(format!(
            "Target {:.0} parameters ± {:.2} %: planned {planned} ({:+.3} %).",
            t,
            tolerance * 100.0,
            (planned as f64 - t) / t * 100.0
        ));
    }
    let wopts = WriteOptions {
        shard_bytes: opts.shard_bytes,
        progress: opts.progress,
        title: Some(format!("vla-prune dwip: {} (recipe {})", out.display(), recipe.name)),
        notes,
    };
    let sp = SurgeryPlan { layers, merge_norms };
    let oc = surgery::write_pruned(model, out, &sp, rjson, decisions, &wopts)?;
    drop(_cur_tmp);
    if oc.total_parameters != planned {
        return Err(Error::Usage(format!(
            "internal: wrote {} parameters, the plan said {planned} ({} is left in place for inspection)",
            oc.total_parameters,
            oc.out.display()
        )));
    }
    Ok(DwipOutcome {
        out: oc.out,
        recipe: recipe.name.clone(),
        base_parameters: base_total,
        total_parameters: oc.total_parameters,
        planned_parameters: planned,
        data_free_plan_parameters: data_free,
        target_params: target,
        tolerance,
        target_error: target.map(|t| (oc.total_parameters as f64 - t) / t),
        decoder_layers: oc.decoder_layers,
        depth: stages,
        width: width_record,
        seconds: t0.elapsed().as_secs_f64(),
        report: oc.report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Recipe {
        Recipe::parse(s, Path::new("configs/recipes/x.toml")).unwrap()
    }

    #[test]
    fn recipes_the_pipeline_cannot_run_are_typed_errors() {
        assert!(matches!(check_recipe(&parse("name = \"empty\"\n")), Err(RecipeError::NoStages { .. })));
        let e = check_recipe(&parse("[[depth]]\nmethod = \"drop\"\nlayers = 2\n")).unwrap_err();
        assert!(matches!(&e, RecipeError::Unsupported { field, .. } if field == "depth[0].method"), "{e}");
        let e = check_recipe(&parse("[width]\ntarget_params = 4.3e9\nimportance = \"param_mix\"\n")).unwrap_err();
        assert!(matches!(&e, RecipeError::Unsupported { field, .. } if field == "width.importance"), "{e}");
        assert!(e.to_string().contains("x.toml"), "{e}");
        assert!(check_recipe(&parse("[width]\nratio = 0.5\niterative_steps = 4\n")).is_ok(), "iterative WP runs");
        let e = check_recipe(&parse(
            "[[depth]]\nmethod = \"dlp\"\nratio = 0.1\nmerge_norms = false\n[[depth]]\nmethod = \"dlp\"\nratio = 0.1\n",
        ))
        .unwrap_err();
        assert!(matches!(e, RecipeError::MixedMergeNorms { .. }));
        let e =
            check_recipe(&parse("[[depth]]\nmethod = \"dlp\"\nratio = 0.1\nhidden_positions = \"all\"\n")).unwrap_err();
        assert!(matches!(&e, RecipeError::Unsupported { field, .. } if field == "depth[0].hidden_positions"), "{e}");
        // The shipped DWIP recipes run.
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/recipes");
        for f in [
            "dwip-4.3b.toml",
            "tiny-demo.toml",
            "table4-dlp30-wp32.toml",
            "table4-talp15-dlp15-wp32.toml",
            "table4-talp30-dlp30.toml",
            "table3-wp50.toml",
            "table4-wp55.toml",
        ] {
            check_recipe(&Recipe::load(&dir.join(f)).unwrap()).unwrap_or_else(|e| panic!("{f}: {e}"));
        }
    }

    #[test]
    fn the_depth_threshold_is_capped_by_the_target_on_openvla_7b() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/openvla-7b.json");
        let spec = vla_runtime::config::OpenVlaConfig::load(&path).unwrap().spec(&path).unwrap();
        let st = DepthStage {
            method: DepthMethod::Dlp,
            amount: DepthAmount::Ratio(0.3),
            protected: plan::Protected::paper(),
        };
        let t = Some((4.3e9, DEFAULT_TOLERANCE));
        // 4.3 B needs 16 layers (4.303 B): DLP 30 % (10 layers) is the threshold, WP closes the rest.
        assert_eq!(capped_depth(&spec, &st, 10, t, true).unwrap(), 10);
        // Depth 70 % (23 layers) would overshoot: capped at the 16 that reach the target band.
        assert_eq!(capped_depth(&spec, &st, 23, t, true).unwrap(), 16);
        assert_eq!(capped_depth(&spec, &st, 23, t, false).unwrap(), 16);
        // 5.4 B: 11 layers give 5.315 B (−1.6 %, below the band): 10 layers, then WP.
        let t = Some((5.4e9, DEFAULT_TOLERANCE));
        assert_eq!(capped_depth(&spec, &st, 23, t, true).unwrap(), 10);
        assert_eq!(capped_depth(&spec, &st, 23, t, false).unwrap(), 11);
        assert_eq!(capped_depth(&spec, &st, 23, None, true).unwrap(), 23);
    }

    #[test]
    fn composed_merges_multiply_through_stages() {
        // Stage 1 dropped original layer 2 of 5; stage 2 merges its layers 2 and 3 (= original 3, 4).
        let prev = vec![
            vec![Term { layer: 0, coef: 1.0 }],
            vec![Term { layer: 1, coef: 1.0 }],
            vec![Term { layer: 3, coef: 0.5 }, Term { layer: 4, coef: 0.5 }],
            vec![Term { layer: 5, coef: 1.0 }],
        ];
        let stage = vec![
            vec![Term { layer: 0, coef: 1.0 }],
            vec![Term { layer: 1, coef: 0.5 }, Term { layer: 2, coef: 0.5 }],
            vec![Term { layer: 3, coef: 1.0 }],
        ];
        let g = compose(&prev, &stage);
        assert_eq!(g.len(), 3);
        assert_eq!(
            g[1],
            vec![Term { layer: 1, coef: 0.5 }, Term { layer: 3, coef: 0.25 }, Term { layer: 4, coef: 0.25 }]
        );
        assert_eq!(g[2], vec![Term { layer: 5, coef: 1.0 }]);
    }
}
