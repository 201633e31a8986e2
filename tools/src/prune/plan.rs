//! Pure arithmetic on a [`ModelSpec`]: how many layers a depth ratio removes, how many heads and MLP
//! channels a width ratio keeps, per-layer ratio allocation, the width ratio that closes the gap to a
//! parameter target, and the parameter and FLOP counts of the result. No data and no weights.
//!
//! Rules (`shared/docs/dwip-pruning.md` §1, §6.5, §7):
//!
//! * **Depth.** A depth ratio `r_d` is a fraction of *all* layers of the model the recipe starts from:
//!   `k = ceil(r_d · L0)` layers are removed (30 % of 32 → 10, 50 % → 16, 70 % → 23). Protected layers
//!   (default: the first two and the last of the model at that stage) are never removed. A stage may
//!   instead name a layer count, or a parameter target: then `k` is the smallest count whose model has
//!   at most `target · (1 + tolerance)` parameters (a 16-layer OpenVLA has 4.303 B, "4.3 B").
//! * **Width.** A width ratio `R` is the mean of the per-layer ratios `r_i` over the non-protected
//!   layers; protected layers get 0. In a layer with ratio `r` (LLM-Pruner's integer rounding,
//!   `MetaPruner.prune_local`): attention units pruned `= floor((q − floor(q·(1 − r))) / u)` with
//!   `q = heads · head_dim` and `u` the unit (one head for MHA; one KV group for GQA), at least one unit
//!   kept; MLP channels kept `= floor(f · (1 − r))`. With `round_mlp_to = m > 1` the kept channel count is
//!   then rounded to the nearest multiple of `m` (at least `m`, at most `f`); `m = 1` is the paper's
//!   rounding, which the paper-reproduction recipes use so their counts match Tables III–IV exactly.
//!   A layer with `r = 0` is untouched (no rounding), so a ratio of 0 is the identity.
//! * **Target.** With a parameter target `P*`, the closed-form ratio is
//!   `R0 = (P(current) − P*) / Σ_{i∈P} P_lin(i)` (§7.2); the ratio actually used is the smallest `R`
//!   (bisection, §7.3) whose rounded model has at most `P*` parameters, which must then lie within the
//!   tolerance (default 0.5 %) of `P*`.
//! * **FLOPs** at `T` tokens (the paper's convention: attention + MLP of the language module, T = 128):
//!   per layer `2·T·P_lin + 4·T²·head_dim·heads` (every linear weight is one multiply-add per token;
//!   `QKᵀ` and `A·V` are `2·T²·head_dim` each per head). Embeddings, `lm_head`, norms, RoPE, softmax and
//!   activations are not counted. OpenVLA-7B: 1.667 TFLOPs (the paper's Table III prints 1.39; its
//!   counting method is unknown, §1.5, so only ratios against the original are comparable).
//!
//! Which layers a data-driven depth method removes is decided by the method; for the counts it does not
//! matter on a dense model (all layers have the same size). The plan assumes the highest non-protected
//! layers go first (the penultimate layer first, as Fig. 1's sweep does), which only affects the
//! per-layer table of a base model whose layers already differ.

use std::collections::BTreeSet;

use serde::{Deserialize, Serialize};
use vla_runtime::config::{LayerSpec, ModelSpec};
use vla_runtime::schema::{layer_tensors, model_tensors, Module};

use crate::error::{Error, Result};

/// Sequence length of the paper's FLOP counts.
pub const PAPER_TOKENS: usize = 128;

/// Default tolerance of a parameter target (±0.5 %).
pub const DEFAULT_TOLERANCE: f64 = 0.005;

fn usage(msg: impl Into<String>) -> Error {
    Error::Usage(msg.into())
}

/// `ceil(x)` that ignores floating-point noise just above an integer (0.3 · 10 = 3.0000000000000004).
fn ceil_tol(x: f64) -> usize {
    (x - 1e-9).ceil().max(0.0) as usize
}

/// Protected layer positions: non-negative counts from the first layer, negative from the last
/// (`[0, 1, -1]` = the first two and the last, the paper's set).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Protected(pub Vec<i64>);

impl Default for Protected {
    fn default() -> Self {
        Self::paper()
    }
}

impl Protected {
    /// The first two layers and the last one.
    pub fn paper() -> Self {
        Protected(vec![0, 1, -1])
    }
    pub fn none() -> Self {
        Protected(Vec::new())
    }
    /// `"0,1,-1"`, or `"none"` for no protected layer.
    pub fn parse(s: &str) -> Result<Self> {
        let s = s.trim();
        if s.is_empty() || s.eq_ignore_ascii_case("none") {
            return Ok(Self::none());
        }
        s.split(',')
            .map(|p| p.trim().parse::<i64>().map_err(|_| usage(format!("protected layers: `{p}` is not an integer"))))
            .collect::<Result<Vec<_>>>()
            .map(Protected)
    }
    /// The protected indices of a model with `n` layers.
    pub fn resolve(&self, n: usize) -> Result<BTreeSet<usize>> {
        self.0
            .iter()
            .map(|&p| {
                let i = if p < 0 { n as i64 + p } else { p };
                if i < 0 || i >= n as i64 {
                    Err(usage(format!("protected layer {p} is out of range for a model of {n} layers")))
                } else {
                    Ok(i as usize)
                }
            })
            .collect()
    }
}

/// Parameters of one decoder layer (its 9 tensors).
pub fn layer_params(l: &LayerSpec, hidden: usize, head_dim: usize) -> usize {
    layer_tensors(0, l, hidden, head_dim).iter().map(|t| t.numel()).sum()
}

/// Parameters of the 7 linear weights of one decoder layer (no norms).
pub fn layer_linear_params(l: &LayerSpec, hidden: usize, head_dim: usize) -> usize {
    layer_params(l, hidden, head_dim) - 2 * hidden
}

/// FLOPs of one decoder layer's attention and MLP at `tokens` tokens: `2·T·P_lin + 4·T²·head_dim·heads`.
pub fn layer_flops(l: &LayerSpec, hidden: usize, head_dim: usize, tokens: usize) -> u64 {
    let t = tokens as u64;
    2 * t * layer_linear_params(l, hidden, head_dim) as u64 + 4 * t * t * (head_dim * l.num_heads) as u64
}

/// Depth ratio → layers removed: `ceil(r · layers)`.
pub fn depth_layers_removed(ratio: f64, layers: usize) -> usize {
    ceil_tol(ratio * layers as f64)
}

/// Heads and KV heads kept in a layer pruned with ratio `r` (LLM-Pruner's rounding, whole units: a head
/// for MHA, a KV group of `heads / kv_heads` query heads for GQA; at least one unit kept).
pub fn kept_heads(l: &LayerSpec, head_dim: usize, r: f64) -> (usize, usize) {
    if r <= 0.0 || l.num_heads == 0 || l.num_kv_heads == 0 {
        return (l.num_heads, l.num_kv_heads);
    }
    let group = l.num_heads / l.num_kv_heads;
    let q = l.num_heads * head_dim;
    let unit = group * head_dim;
    let kept_dim = (q as f64 * (1.0 - r)).floor() as usize;
    let pruned_units = (q - kept_dim.min(q)) / unit;
    let kept_units = l.num_kv_heads.saturating_sub(pruned_units).max(1);
    (kept_units * group, kept_units)
}

/// MLP channels kept in a layer of `f` channels pruned with ratio `r`: `floor(f·(1 − r))`, then (when
/// `round_to > 1`) the nearest multiple of `round_to`, at least `round_to` and at most `f`.
pub fn kept_channels(f: usize, r: f64, round_to: usize) -> usize {
    if r <= 0.0 || f == 0 {
        return f;
    }
    let raw = (f as f64 * (1.0 - r)).floor().max(0.0) as usize;
    if round_to <= 1 || f < round_to {
        return raw.clamp(1, f);
    }
    let m = round_to;
    (((raw + m / 2) / m) * m).clamp(m, f)
}

/// How per-layer width ratios are derived from the mean ratio.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AllocatorKind {
    /// The same ratio in every non-protected layer.
    Uniform,
    /// SlimLLM's `r_i = R·K·softmax(β·s)_i` from the layers' input/output cosine similarities `s`,
    /// clamped at `r_max` with water-filling (§6.4). Needs the similarities (data); without them the
    /// plan falls back to uniform.
    Softmax,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Allocation {
    pub kind: AllocatorKind,
    pub beta: f64,
    pub r_max: f64,
}

impl Default for Allocation {
    fn default() -> Self {
        Allocation { kind: AllocatorKind::Softmax, beta: 10.0, r_max: 0.9 }
    }
}

/// Per-layer ratios with mean `mean` over the prunable layers (`prunable[i]`), 0 elsewhere.
/// `sims[i]` are the layers' input/output similarities (used by the softmax allocator only).
pub fn allocate(mean: f64, prunable: &[bool], sims: Option<&[f64]>, a: &Allocation) -> Result<Vec<f64>> {
    if !(0.0..1.0).contains(&mean) {
        return Err(usage(format!("width ratio {mean} must be in [0, 1)")));
    }
    let idx: Vec<usize> = (0..prunable.len()).filter(|&i| prunable[i]).collect();
    let mut r = vec![0.0; prunable.len()];
    if idx.is_empty() || mean == 0.0 {
        return Ok(r);
    }
    let k = idx.len() as f64;
    match (a.kind, sims) {
        (AllocatorKind::Softmax, Some(s)) => {
            if s.len() != prunable.len() {
                return Err(usage(format!("{} similarities for {} layers", s.len(), prunable.len())));
            }
            if mean > a.r_max {
                return Err(usage(format!("width ratio {mean} exceeds r_max {}", a.r_max)));
            }
            let top = idx.iter().map(|&i| a.beta * s[i]).fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = idx.iter().map(|&i| (a.beta * s[i] - top).exp()).collect();
            let z: f64 = e.iter().sum();
            let w: Vec<f64> = e.iter().map(|x| x / z).collect();
            // Water-filling: clamp at r_max, spread the excess over the rest in proportion to w.
            let mut clamped = vec![false; idx.len()];
            let mut budget = mean * k;
            loop {
                let free_w: f64 = w.iter().zip(&clamped).filter(|(_, c)| !**c).map(|(w, _)| w).sum();
                let mut changed = false;
                for j in 0..idx.len() {
                    if !clamped[j] && budget * w[j] / free_w > a.r_max {
                        clamped[j] = true;
                        budget -= a.r_max;
                        changed = true;
                    }
                }
                if !changed {
                    for j in 0..idx.len() {
                        r[idx[j]] = if clamped[j] { a.r_max } else { budget * w[j] / free_w };
                    }
                    break;
                }
            }
        }
        _ => idx.iter().for_each(|&i| r[i] = mean),
    }
    Ok(r)
}

/// Widths of every layer for per-layer ratios `r`.
pub fn apply_ratios(layers: &[LayerSpec], head_dim: usize, r: &[f64], round_mlp_to: usize) -> Vec<LayerSpec> {
    layers
        .iter()
        .zip(r)
        .map(|(l, &r)| {
            let (h, kv) = kept_heads(l, head_dim, r);
            LayerSpec { num_heads: h, num_kv_heads: kv, intermediate: kept_channels(l.intermediate, r, round_mlp_to) }
        })
        .collect()
}

/// Parameter totals of a model, split the way the paper reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Totals {
    /// Every stored tensor (what `Checkpoint::num_params` counts).
    pub total_params: usize,
    /// Embeddings, decoder layers, final norm, lm_head (Table I's "language module").
    pub language_params: usize,
    /// Decoder layers only.
    pub layer_params: usize,
    /// Vision towers and projector.
    pub vision_params: usize,
    pub decoder_layers: usize,
    /// Attention + MLP FLOPs of the decoder layers at `tokens` tokens.
    pub flops: u64,
    pub tokens: usize,
}

/// The totals of `spec`.
pub fn totals(spec: &ModelSpec, tokens: usize) -> Totals {
    let t = model_tensors(spec);
    let sum = |f: &dyn Fn(Module) -> bool| t.iter().filter(|t| f(t.module)).map(|t| t.numel()).sum::<usize>();
    let vision = sum(&|m| matches!(m, Module::Featurizer | Module::FusedFeaturizer | Module::Projector));
    let total = sum(&|_| true);
    let llm = &spec.llm;
    Totals {
        total_params: total,
        language_params: total - vision,
        layer_params: sum(&|m| matches!(m, Module::Layer(_))),
        vision_params: vision,
        decoder_layers: llm.layers.len(),
        flops: llm.layers.iter().map(|l| layer_flops(l, llm.hidden, llm.head_dim, tokens)).sum(),
        tokens,
    }
}

/// `spec` with other decoder layers.
pub fn with_layers(spec: &ModelSpec, layers: Vec<LayerSpec>) -> ModelSpec {
    let mut s = spec.clone();
    s.llm.layers = layers;
    s
}

/// Total parameter count of `spec` with decoder layers `layers` (fast: no tensor list).
pub fn params_with_layers(spec: &ModelSpec, base_total: usize, layers: &[LayerSpec]) -> usize {
    let (d, hd) = (spec.llm.hidden, spec.llm.head_dim);
    let base_layers: usize = spec.llm.layers.iter().map(|l| layer_params(l, d, hd)).sum();
    base_total - base_layers + layers.iter().map(|l| layer_params(l, d, hd)).sum::<usize>()
}

/// Depth pruning method of a stage (labels only, for the plan).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthMethod {
    /// Dynamic layer pruning: merge adjacent layers (§4).
    Dlp,
    /// Task-driven adaptive layer pruning: remove layers (§5).
    Talp,
    /// Remove given layers (no selection method).
    Drop,
}

/// How much a depth stage removes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthAmount {
    /// `ceil(ratio · L0)` layers, `L0` = layers of the model the recipe starts from.
    Ratio(f64),
    /// This many layers.
    Layers(usize),
    /// The fewest layers removed that bring the model to at most `target · (1 + tolerance)`.
    TargetParams { target: f64, tolerance: f64 },
}

#[derive(Debug, Clone, PartialEq)]
pub struct DepthStage {
    pub method: DepthMethod,
    pub amount: DepthAmount,
    pub protected: Protected,
}

/// How much the width stage prunes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WidthAmount {
    Ratio(f64),
    /// The smallest mean ratio whose model has at most `target` parameters, within `tolerance`.
    TargetParams {
        target: f64,
        tolerance: f64,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub struct WidthStage {
    pub amount: WidthAmount,
    pub allocation: Allocation,
    pub round_mlp_to: usize,
    pub protected: Protected,
    /// Per-layer input/output similarities of the depth-pruned model (data; `None` in a plan).
    pub similarities: Option<Vec<f64>>,
}

/// Everything a plan needs: the stages, in order (depth stages, then width).
#[derive(Debug, Clone, PartialEq)]
pub struct PruneSpec {
    pub depth: Vec<DepthStage>,
    pub width: Option<WidthStage>,
    pub tokens: usize,
}

/// What a depth stage decided.
#[derive(Debug, Clone, Serialize)]
pub struct DepthDecision {
    pub stage: usize,
    pub method: DepthMethod,
    pub amount: DepthAmount,
    pub removed: usize,
    /// Base-model indices of the removed layers (the plan's assumption: highest non-protected first).
    pub removed_layers: Vec<usize>,
    pub layers_after: usize,
    pub params_after: usize,
}

/// What the width stage decided.
#[derive(Debug, Clone, Serialize)]
pub struct WidthDecision {
    pub amount: WidthAmount,
    /// `(P(current) − P*) / Σ P_lin` for a target (§7.2), before rounding.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub closed_form_ratio: Option<f64>,
    /// The mean ratio used.
    pub ratio_mean: f64,
    pub allocator: AllocatorKind,
    /// True when the softmax allocator had no similarities and the plan used uniform ratios.
    pub allocator_fallback_uniform: bool,
    pub round_mlp_to: usize,
    pub per_layer_ratio: Vec<f64>,
    pub params_after: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_error: Option<f64>,
}

/// One decoder layer of a planned (or produced) model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlannedLayer {
    pub index: usize,
    /// The base-model layer this position holds (a plan's assumption for DLP/TALP stages).
    pub origin: usize,
    pub protected: bool,
    pub ratio: f64,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub intermediate: usize,
    pub params: usize,
    pub flops: u64,
}

/// The result of planning a recipe on a base model.
#[derive(Debug, Clone, Serialize)]
pub struct Plan {
    pub base: Totals,
    pub pruned: Totals,
    pub depth: Vec<DepthDecision>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub width: Option<WidthDecision>,
    pub layers: Vec<PlannedLayer>,
    #[serde(skip)]
    pub spec: Option<ModelSpec>,
}

impl Plan {
    /// The pruned architecture.
    pub fn spec(&self) -> &ModelSpec {
        self.spec.as_ref().unwrap_or_else(|| unreachable!("plans are built with their spec"))
    }
    /// Parameters removed, as a fraction of the base model.
    pub fn reduction(&self) -> f64 {
        1.0 - self.pruned.total_params as f64 / self.base.total_params as f64
    }
}

/// Removes `k` layers from `cur` (highest non-protected first; `prot` holds positions in `cur`).
/// Returns the base indices of the removed layers.
fn remove_top(cur: &mut Vec<(usize, LayerSpec)>, k: usize, prot: &BTreeSet<usize>) -> Vec<usize> {
    let mut victims: Vec<usize> = (0..cur.len()).rev().filter(|i| !prot.contains(i)).take(k).collect();
    victims.sort_unstable();
    let removed = victims.iter().map(|&i| cur[i].0).collect();
    for &i in victims.iter().rev() {
        cur.remove(i);
    }
    removed
}

/// Plans `p` on `base`.
pub fn plan(base: &ModelSpec, p: &PruneSpec) -> Result<Plan> {
    let (d, hd) = (base.llm.hidden, base.llm.head_dim);
    let base_tot = totals(base, p.tokens);
    let l0 = base.llm.layers.len();
    let mut cur: Vec<(usize, LayerSpec)> = base.llm.layers.iter().copied().enumerate().collect();
    let params_of = |cur: &[(usize, LayerSpec)]| {
        params_with_layers(base, base_tot.total_params, &cur.iter().map(|c| c.1).collect::<Vec<_>>())
    };
    let mut depth = Vec::new();
    for (si, st) in p.depth.iter().enumerate() {
        let prot = st.protected.resolve(cur.len())?;
        let free = cur.len() - prot.len();
        let k = match st.amount {
            DepthAmount::Ratio(r) => {
                if !(0.0..1.0).contains(&r) {
                    return Err(usage(format!("depth stage {si}: ratio {r} must be in [0, 1)")));
                }
                depth_layers_removed(r, l0)
            }
            DepthAmount::Layers(n) => n,
            DepthAmount::TargetParams { target, tolerance } => {
                let limit = target * (1.0 + tolerance);
                let fits = |k: usize| {
                    let mut trial = cur.clone();
                    remove_top(&mut trial, k, &prot);
                    params_of(&trial) as f64 <= limit
                };
                match (0..=free).find(|&k| fits(k)) {
                    Some(k) => k,
                    None => {
                        return Err(usage(format!(
                            "depth stage {si}: removing all {free} non-protected layers still leaves more than {target} parameters"
                        )))
                    }
                }
            }
        };
        if k > free {
            return Err(usage(format!(
                "depth stage {si}: {k} layers to remove, but only {free} of {} are not protected",
                cur.len()
            )));
        }
        let removed_layers = remove_top(&mut cur, k, &prot);
        depth.push(DepthDecision {
            stage: si,
            method: st.method,
            amount: st.amount,
            removed: k,
            removed_layers,
            layers_after: cur.len(),
            params_after: params_of(&cur),
        });
    }

    let layers: Vec<LayerSpec> = cur.iter().map(|c| c.1).collect();
    let mut ratios = vec![0.0; layers.len()];
    let mut prot_final = Protected::paper().resolve(layers.len()).unwrap_or_default();
    let mut final_layers = layers.clone();
    let mut width = None;
    if let Some(w) = &p.width {
        let prot = w.protected.resolve(layers.len())?;
        prot_final = prot.clone();
        let prunable: Vec<bool> = (0..layers.len()).map(|i| !prot.contains(&i)).collect();
        let sims = w.similarities.as_deref();
        let fallback = w.allocation.kind == AllocatorKind::Softmax && sims.is_none();
        let build = |r: f64| -> Result<(Vec<f64>, Vec<LayerSpec>, usize)> {
            let rs = allocate(r, &prunable, sims, &w.allocation)?;
            let ls = apply_ratios(&layers, hd, &rs, w.round_mlp_to);
            let n = params_with_layers(base, base_tot.total_params, &ls);
            Ok((rs, ls, n))
        };
        let cur_params = params_with_layers(base, base_tot.total_params, &layers);
        let (mean, closed, err) = match w.amount {
            WidthAmount::Ratio(r) => (r, None, None),
            WidthAmount::TargetParams { target, tolerance } => {
                let lin: usize =
                    layers.iter().zip(&prunable).filter(|(_, p)| **p).map(|(l, _)| layer_linear_params(l, d, hd)).sum();
                if lin == 0 {
                    return Err(usage("width stage: no prunable layer"));
                }
                let closed = (cur_params as f64 - target) / lin as f64;
                // Bisection for the smallest ratio at or below the target. Heads and channels move
                // with the same ratio, so a whole-head step can jump over the tolerance band below
                // the target; then the largest model just above it is taken, if within tolerance.
                let (lo, hi) = if cur_params as f64 <= target {
                    (0.0, 0.0)
                } else {
                    let hi = if w.allocation.kind == AllocatorKind::Softmax { w.allocation.r_max } else { 0.99 };
                    if (build(hi)?.2 as f64) > target {
                        return Err(usage(format!(
                            "width stage: even a mean ratio of {hi} leaves more than the target {target} parameters"
                        )));
                    }
                    let (mut lo, mut hi) = (0.0f64, hi);
                    for _ in 0..64 {
                        let mid = 0.5 * (lo + hi);
                        if build(mid)?.2 as f64 <= target {
                            hi = mid;
                        } else {
                            lo = mid;
                        }
                    }
                    (lo, hi)
                };
                let rel_of = |r: f64| -> Result<f64> { Ok((build(r)?.2 as f64 - target) / target) };
                let (r, rel) = if rel_of(hi)?.abs() <= tolerance {
                    (hi, rel_of(hi)?)
                } else if rel_of(lo)?.abs() <= tolerance {
                    (lo, rel_of(lo)?)
                } else {
                    return Err(usage(format!(
                        "width stage: no mean ratio brings the model within {:.3} % of {target} parameters \
                         (closest: {} below, {} above)",
                        tolerance * 100.0,
                        build(hi)?.2,
                        build(lo)?.2
                    )));
                };
                (r, Some(closed), Some(rel))
            }
        };
        let (rs, ls, n) = build(mean)?;
        ratios = rs.clone();
        final_layers = ls;
        width = Some(WidthDecision {
            amount: w.amount,
            closed_form_ratio: closed,
            ratio_mean: mean,
            allocator: w.allocation.kind,
            allocator_fallback_uniform: fallback,
            round_mlp_to: w.round_mlp_to,
            per_layer_ratio: rs,
            params_after: n,
            target_error: err,
        });
    }
    let spec = with_layers(base, final_layers.clone());
    let pruned = totals(&spec, p.tokens);
    let layers_out = final_layers
        .iter()
        .enumerate()
        .map(|(i, l)| PlannedLayer {
            index: i,
            origin: cur[i].0,
            protected: prot_final.contains(&i),
            ratio: ratios[i],
            num_heads: l.num_heads,
            num_kv_heads: l.num_kv_heads,
            intermediate: l.intermediate,
            params: layer_params(l, d, hd),
            flops: layer_flops(l, d, hd, p.tokens),
        })
        .collect();
    Ok(Plan { base: base_tot, pruned, depth, width, layers: layers_out, spec: Some(spec) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;
    use vla_runtime::config::OpenVlaConfig;

    pub(crate) fn openvla_7b() -> ModelSpec {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/openvla-7b.json");
        OpenVlaConfig::load(&path).unwrap().spec(&path).unwrap()
    }

    fn depth(r: f64) -> DepthStage {
        DepthStage { method: DepthMethod::Dlp, amount: DepthAmount::Ratio(r), protected: Protected::paper() }
    }

    fn width(amount: WidthAmount, round: usize) -> WidthStage {
        WidthStage {
            amount,
            allocation: Allocation { kind: AllocatorKind::Uniform, ..Allocation::default() },
            round_mlp_to: round,
            protected: Protected::paper(),
            similarities: None,
        }
    }

    fn run(depth: Vec<DepthStage>, width: Option<WidthStage>) -> Plan {
        plan(&openvla_7b(), &PruneSpec { depth, width, tokens: PAPER_TOKENS }).unwrap()
    }

    #[test]
    fn layer_accounting_matches_the_spec_table() {
        let s = openvla_7b();
        let l = s.llm.layers[0];
        assert_eq!(layer_params(&l, 4096, 128), 202_383_360);
        assert_eq!(layer_linear_params(&l, 4096, 128), 202_375_168);
        let t = totals(&s, PAPER_TOKENS);
        assert_eq!(t.total_params, 7_541_237_184);
        assert_eq!(t.language_params, 6_738_939_904);
        assert_eq!(t.vision_params, 802_297_280);
        // 32 · (2·128·202,375,168 + 4·128²·128·32)
        assert_eq!(t.flops, 32 * (2 * 128 * 202_375_168 + 4 * 128 * 128 * 128 * 32));
    }

    #[test]
    fn depth_ratios_reproduce_table_iii() {
        assert_eq!([0.3, 0.5, 0.7, 0.15].map(|r| depth_layers_removed(r, 32)), [10, 16, 23, 5]);
        for (r, layers, params, b) in
            [(0.3, 22, 5_517_403_584, "5.5"), (0.5, 16, 4_303_103_424, "4.3"), (0.7, 9, 2_886_419_904, "2.9")]
        {
            let p = run(vec![depth(r)], None);
            assert_eq!(p.pruned.decoder_layers, layers);
            assert_eq!(p.pruned.total_params, params, "depth {r}");
            assert_eq!(format!("{:.1}", params as f64 / 1e9), b);
            // Protected layers stay: the first two and the last of the original.
            assert_eq!(p.layers[0].origin, 0);
            assert_eq!(p.layers[1].origin, 1);
            assert_eq!(p.layers[layers - 1].origin, 31);
        }
        // Table I: the 16-layer language module.
        assert_eq!(run(vec![depth(0.5)], None).pruned.language_params, 3_500_806_144);
        // 29/32 is the most that can go.
        assert!(plan(&openvla_7b(), &PruneSpec { depth: vec![depth(0.95)], width: None, tokens: 128 }).is_err());
    }

    #[test]
    fn width_ratios_reproduce_table_iii_and_iv() {
        for (r, heads, ch, params, b) in [
            (0.30, 23, 7705, 5_816_849_856, "5.8"),
            (0.50, 16, 5504, 4_606_797_248, "4.6"),
            (0.55, 15, 4953, 4_349_629_888, "4.3"),
            (0.70, 10, 3302, 3_457_205_696, "3.5"),
        ] {
            let p = run(vec![], Some(width(WidthAmount::Ratio(r), 1)));
            assert_eq!(p.pruned.total_params, params, "width {r}");
            assert_eq!(format!("{:.1}", params as f64 / 1e9), b);
            let pruned: Vec<_> = p.layers.iter().filter(|l| !l.protected).collect();
            assert_eq!(pruned.len(), 29);
            assert!(pruned.iter().all(|l| l.num_heads == heads && l.num_kv_heads == heads && l.intermediate == ch));
            assert!(p.layers.iter().filter(|l| l.protected).all(|l| l.num_heads == 32 && l.intermediate == 11008));
        }
    }

    #[test]
    fn dlp30_wp32_is_4_3b() {
        let p = run(vec![depth(0.3)], Some(width(WidthAmount::Ratio(0.32), 1)));
        assert_eq!(p.pruned.decoder_layers, 22);
        assert_eq!(p.pruned.total_params, 4_296_422_848);
        let pruned: Vec<_> = p.layers.iter().filter(|l| !l.protected).collect();
        assert_eq!(pruned.len(), 19);
        assert!(pruned.iter().all(|l| l.num_heads == 22 && l.intermediate == 7485));
        // With the kernels' friendly MLP width (multiples of 64): 7488 channels.
        let p = run(vec![depth(0.3)], Some(width(WidthAmount::Ratio(0.32), 64)));
        assert!(p.layers.iter().filter(|l| !l.protected).all(|l| l.intermediate == 7488));
        assert_eq!(p.pruned.total_params, 4_297_123_264);
    }

    #[test]
    fn width_target_closes_the_gap_within_tolerance() {
        let target = WidthAmount::TargetParams { target: 4.3e9, tolerance: DEFAULT_TOLERANCE };
        for round in [1, 64] {
            let p = run(vec![depth(0.3)], Some(width(target, round)));
            let w = p.width.as_ref().unwrap();
            // §1.4: (5.517 B − 4.3 B) / (19 · P_lin) = 0.3166, "32 %".
            assert!((w.closed_form_ratio.unwrap() - 0.3166).abs() < 1e-4, "{w:?}");
            assert!(p.pruned.total_params <= 4_300_000_000, "{}", p.pruned.total_params);
            assert!(p.pruned.total_params as f64 >= 4.3e9 * (1.0 - DEFAULT_TOLERANCE), "{}", p.pruned.total_params);
            assert!((w.ratio_mean - 0.3166).abs() < 0.01, "{}", w.ratio_mean);
        }
        // WP alone to 4.3 B: R ≈ 0.5523 closed form ("55 %").
        // Every model at or below 4.3 B is more than 0.5 % below it: the step from 15 to 14 heads (at
        // R = 1 − 1793/4096 = 0.56226) removes 61 M parameters, so the largest model above the target is
        // taken: 15 heads and floor(11008 · 1793/4096) = 4818 channels, 4,301,522,368 (+0.035 %).
        let p = run(vec![], Some(width(target, 1)));
        assert_eq!(p.pruned.total_params, 4_301_522_368);
        assert!(p.layers.iter().filter(|l| !l.protected).all(|l| l.num_heads == 15 && l.intermediate == 4818));
        let w = p.width.unwrap();
        assert!((w.closed_form_ratio.unwrap() - 0.5523).abs() < 1e-3);
        assert!(w.ratio_mean < 0.56226 && w.ratio_mean > 0.56, "{}", w.ratio_mean);
        // Depth to a target: 16 layers (4.303 B is within 0.5 % of 4.3 B).
        let d = DepthStage {
            method: DepthMethod::Talp,
            amount: DepthAmount::TargetParams { target: 4.3e9, tolerance: DEFAULT_TOLERANCE },
            protected: Protected::paper(),
        };
        assert_eq!(run(vec![d.clone()], None).pruned.decoder_layers, 16);
        // TALP 30 % then DLP to 4.3 B: 10 + 6 layers.
        let p = run(vec![depth(0.3), d], None);
        assert_eq!(p.depth[1].removed, 6);
        assert_eq!(p.pruned.total_params, 4_303_103_424);
    }

    #[test]
    fn rounding_rules() {
        let l = LayerSpec { num_heads: 32, num_kv_heads: 32, intermediate: 11008 };
        assert_eq!(kept_heads(&l, 128, 0.0), (32, 32));
        assert_eq!(kept_heads(&l, 128, 0.32), (22, 22));
        assert_eq!(kept_heads(&l, 128, 0.999), (1, 1));
        // GQA: whole KV groups (4 query heads per KV head).
        let g = LayerSpec { num_heads: 32, num_kv_heads: 8, intermediate: 11008 };
        assert_eq!(kept_heads(&g, 128, 0.3), (24, 6));
        assert_eq!(kept_channels(11008, 0.0, 64), 11008);
        assert_eq!(kept_channels(11008, 0.32, 1), 7485);
        assert_eq!(kept_channels(11008, 0.32, 64), 7488);
        assert_eq!(kept_channels(11008, 0.999, 64), 64);
        assert_eq!(kept_channels(344, 0.3, 64), 256);
        assert_eq!(kept_channels(344, 0.0, 64), 344);
    }

    #[test]
    fn softmax_allocation_keeps_the_mean_and_the_cap() {
        let prunable: Vec<bool> = (0..8).map(|i| (2..7).contains(&i)).collect();
        let sims = [0.5, 0.6, 0.9, 0.95, 0.97, 0.99, 0.999, 0.3];
        let a = Allocation::default();
        let r = allocate(0.5, &prunable, Some(&sims), &a).unwrap();
        let mean: f64 = r.iter().sum::<f64>() / 5.0;
        assert!((mean - 0.5).abs() < 1e-12);
        assert!(r.iter().all(|&x| x <= a.r_max + 1e-12));
        assert_eq!((r[0], r[1], r[7]), (0.0, 0.0, 0.0));
        // More similar → more pruned.
        assert!(r[2] < r[3] && r[3] < r[4] && r[4] <= r[5] && r[5] <= r[6]);
        // A high mean saturates several layers at r_max and still keeps the mean.
        let r = allocate(0.85, &prunable, Some(&sims), &a).unwrap();
        assert!((r.iter().sum::<f64>() / 5.0 - 0.85).abs() < 1e-12);
        assert!(r.iter().filter(|&&x| (x - 0.9).abs() < 1e-12).count() >= 2, "{r:?}");
        // Without similarities: uniform.
        assert_eq!(allocate(0.3, &prunable, None, &a).unwrap()[3], 0.3);
    }

    #[test]
    fn protected_parse_and_resolve() {
        assert_eq!(Protected::parse("0, 1,-1").unwrap(), Protected::paper());
        assert_eq!(Protected::parse("none").unwrap(), Protected::none());
        assert_eq!(Protected::paper().resolve(22).unwrap().into_iter().collect::<Vec<_>>(), vec![0, 1, 21]);
        assert!(Protected(vec![5]).resolve(4).is_err());
        assert!(Protected::parse("a").is_err());
    }
}
