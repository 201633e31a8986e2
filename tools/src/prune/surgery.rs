//! Checkpoint surgery on real tensors and the writer of a pruned model directory.
//!
//! * **Depth** ([`DepthEdit`]): adjacent layers are merged with Eq. 3 of the paper,
//!   `W̃[l−1] = W[l−1] + α·(W[l] − W[l−1]) = (1 − α)·W[l−1] + α·W[l]`, for every linear weight
//!   (q, k, v, o, gate, up, down) **and** the two RMSNorm gains (`input_layernorm`,
//!   `post_attention_layernorm`), with the same α (§4.3's default; `merge_norms = false` keeps the lower
//!   layer's gains, LaCo's behaviour). Merges use the pre-merge values of both layers; a chain of merges
//!   is a fixed linear combination of input layers whose coefficients multiply (α = 0.5 twice gives
//!   `0.5·W28 + 0.25·W29 + 0.25·W30`); α = 0 is exactly "drop the upper layer", α = 1 "drop the lower".
//!   Layers are dropped and the rest renumbered contiguously in their original order.
//! * **Width**: whole coupled groups (§6.2). A head (for GQA: a KV group) is its rows of q (and k, v)
//!   and its columns of o; an MLP channel is its row of gate and up and its column of down. Kept indices
//!   are ascending, so slicing is a gather.
//! * **Numerics**: f32 arithmetic (`Σ coef · W` per row), one rounding to bf16 at the end. A tensor
//!   that is a single input tensor with coefficient 1 and no slicing is copied byte for byte.
//! * **Output**: the same tensor names; every tensor outside the decoder layers is copied byte for byte
//!   (same dtype, same bytes) from the input; decoder tensors are bf16. `config.json` is the input's
//!   with `text_config.num_hidden_layers` and the `dwip` block (§8.2) set; `dwip_kept_indices.json` holds
//!   `dwip.layers.{i}.kept_heads` / `kept_channels`; `prune_report.{json,md}` the report. The directory is
//!   written under a temporary name, loaded back with the runtime's validating loader, then renamed.
//!
//! [`plan_surgery`] builds a surgery from explicit depth operations and a width stage; its width
//! importance is the **L2 norm of each coupled group's weights** — a data-free placeholder until the
//! first-order Taylor scores (§6.3) exist.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use half::bf16;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};
use tracing::info;
use vla_runtime::checkpoint::{Checkpoint, Dtype, TensorRef};
use vla_runtime::config::{LayerSource, LayerSpec, ModelSpec, OpenVlaConfig};
use vla_runtime::policy::open_checkpoint;
use vla_runtime::schema::{model_tensors, Module, TensorSpec, LLM};

use crate::error::{io, Error, Result};
use crate::prune::plan::{self, Protected, PruneSpec, WidthStage};
use crate::prune::report::{LayerRow, Report};
use crate::writer::{write_json, write_text, StagedDir};

/// Name of the sidecar with the kept head and channel indices.
pub const KEPT_INDICES_FILE: &str = "dwip_kept_indices.json";
pub const REPORT_JSON: &str = "prune_report.json";
pub const REPORT_MD: &str = "prune_report.md";

fn usage(msg: impl Into<String>) -> Error {
    Error::Usage(msg.into())
}

/// One input layer's share of an output layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Term {
    /// Index of the layer in the input checkpoint.
    pub layer: usize,
    pub coef: f64,
}

/// One output decoder layer.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OutLayer {
    /// `Σ coef · W[layer]`, lowest input layer first (all terms must have the same widths).
    pub terms: Vec<Term>,
    /// Kept query heads of the input layer, ascending (`None`: all). For GQA, whole KV groups.
    pub kept_heads: Option<Vec<usize>>,
    /// Kept MLP channels, ascending (`None`: all).
    pub kept_channels: Option<Vec<usize>>,
    pub protected: bool,
    /// Width ratio this layer was pruned with (for the record).
    pub ratio: f64,
}

/// A complete surgery: the output layers in order.
#[derive(Debug, Clone, PartialEq)]
pub struct SurgeryPlan {
    pub layers: Vec<OutLayer>,
    /// Merge the RMSNorm gains with the same coefficients (else: the lowest term's gains).
    pub merge_norms: bool,
}

impl SurgeryPlan {
    /// Every layer kept as it is.
    pub fn identity(layers: usize) -> Self {
        SurgeryPlan {
            layers: (0..layers)
                .map(|i| OutLayer { terms: vec![Term { layer: i, coef: 1.0 }], ..OutLayer::default() })
                .collect(),
            merge_norms: true,
        }
    }

    /// The output architecture, checking every index against `input`.
    pub fn out_spec(&self, input: &ModelSpec) -> Result<ModelSpec> {
        let n_in = input.llm.layers.len();
        let mut layers = Vec::with_capacity(self.layers.len());
        for (i, l) in self.layers.iter().enumerate() {
            let first = l.terms.first().ok_or_else(|| usage(format!("output layer {i} has no source layer")))?;
            for t in &l.terms {
                if t.layer >= n_in {
                    return Err(usage(format!(
                        "output layer {i}: source layer {} does not exist ({n_in} layers)",
                        t.layer
                    )));
                }
                if !t.coef.is_finite() {
                    return Err(usage(format!("output layer {i}: coefficient {} of layer {}", t.coef, t.layer)));
                }
                if input.llm.layers[t.layer] != input.llm.layers[first.layer] {
                    return Err(usage(format!(
                        "output layer {i}: layers {} and {} have different widths and cannot be merged",
                        first.layer, t.layer
                    )));
                }
            }
            let src = input.llm.layers[first.layer];
            let group = src.num_heads.checked_div(src.num_kv_heads).unwrap_or(1);
            let (h, kv) = match &l.kept_heads {
                None => (src.num_heads, src.num_kv_heads),
                Some(k) => {
                    check_indices(k, src.num_heads, &format!("output layer {i}: kept heads"))?;
                    let groups: BTreeSet<usize> = k.iter().map(|h| h / group).collect();
                    if groups.len() * group != k.len() {
                        return Err(usage(format!(
                            "output layer {i}: kept heads {k:?} are not whole KV groups of {group} query heads"
                        )));
                    }
                    (k.len(), groups.len())
                }
            };
            let f = match &l.kept_channels {
                None => src.intermediate,
                Some(c) => {
                    check_indices(c, src.intermediate, &format!("output layer {i}: kept channels"))?;
                    c.len()
                }
            };
            layers.push(LayerSpec { num_heads: h, num_kv_heads: kv, intermediate: f });
        }
        Ok(plan::with_layers(input, layers))
    }
}

fn check_indices(k: &[usize], n: usize, what: &str) -> Result<()> {
    if k.windows(2).any(|w| w[0] >= w[1]) {
        return Err(usage(format!("{what} must be strictly ascending")));
    }
    if let Some(&last) = k.last() {
        if last >= n {
            return Err(usage(format!("{what}: index {last} out of range (0..{n})")));
        }
    }
    Ok(())
}

/// Depth operations on a model, in terms of input layer indices: each current layer is a group of
/// input layers (a merge chain) named by its *anchor*, its lowest input layer.
#[derive(Debug, Clone)]
pub struct DepthEdit {
    groups: Vec<Vec<Term>>,
    protected: BTreeSet<usize>,
    /// What was done, in order (for the `dwip` block).
    pub decisions: Vec<Value>,
}

impl DepthEdit {
    /// `n` layers; `protected` input layers may be neither dropped nor merged.
    pub fn new(n: usize, protected: BTreeSet<usize>) -> Self {
        DepthEdit {
            groups: (0..n).map(|i| vec![Term { layer: i, coef: 1.0 }]).collect(),
            protected,
            decisions: Vec::new(),
        }
    }

    pub fn groups(&self) -> &[Vec<Term>] {
        &self.groups
    }

    /// Anchors of the current layers, in order.
    pub fn anchors(&self) -> Vec<usize> {
        self.groups.iter().map(|g| g[0].layer).collect()
    }

    pub fn is_protected(&self, anchor: usize) -> bool {
        self.protected.contains(&anchor)
    }

    fn find(&self, anchor: usize) -> Result<usize> {
        self.groups.iter().position(|g| g[0].layer == anchor).ok_or_else(|| {
            usage(format!(
                "layer {anchor} is not a current layer (current layers, by lowest source: {:?})",
                self.anchors()
            ))
        })
    }

    fn check_free(&self, anchor: usize, what: &str) -> Result<()> {
        if self.is_protected(anchor) {
            return Err(usage(format!("layer {anchor} is protected and cannot be {what}")));
        }
        Ok(())
    }

    /// Merges the current layer anchored at `upper` into the one anchored at `lower` (adjacent):
    /// `(1 − α)·lower + α·upper`; the upper layer disappears.
    pub fn merge(&mut self, lower: usize, upper: usize, alpha: f64) -> Result<()> {
        if !(0.0..=1.0).contains(&alpha) {
            return Err(usage(format!("merge {lower}+{upper}: alpha {alpha} must be in [0, 1]")));
        }
        self.check_free(lower, "merged")?;
        self.check_free(upper, "merged")?;
        let (p, q) = (self.find(lower)?, self.find(upper)?);
        if q != p + 1 {
            return Err(usage(format!(
                "merge {lower}+{upper}: not adjacent (current layers, by lowest source: {:?})",
                self.anchors()
            )));
        }
        let up = self.groups.remove(q);
        let g = &mut self.groups[p];
        g.iter_mut().for_each(|t| t.coef *= 1.0 - alpha);
        g.extend(up.into_iter().map(|t| Term { layer: t.layer, coef: t.coef * alpha }));
        g.sort_by_key(|t| t.layer);
        self.decisions.push(json!({"op": "merge", "lower": lower, "upper": upper, "alpha": alpha}));
        Ok(())
    }

    /// Removes the current layer anchored at `anchor`.
    pub fn drop_layer(&mut self, anchor: usize) -> Result<()> {
        self.check_free(anchor, "removed")?;
        let p = self.find(anchor)?;
        self.groups.remove(p);
        self.decisions.push(json!({"op": "drop", "layer": anchor}));
        Ok(())
    }

    /// Keeps only the current layers anchored at `anchors` (every other one is removed).
    pub fn keep_only(&mut self, anchors: &[usize]) -> Result<()> {
        for &a in anchors {
            self.find(a)?;
        }
        let keep: BTreeSet<usize> = anchors.iter().copied().collect();
        for a in self.anchors() {
            if !keep.contains(&a) {
                self.drop_layer(a)?;
            }
        }
        Ok(())
    }
}

/// One depth operation of `vla-prune apply`, on input layer indices.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthOp {
    Merge { lower: usize, upper: usize, alpha: f64 },
    Drop(usize),
    Keep(Vec<usize>),
}

impl DepthOp {
    /// `"2+3"` or `"2+3@0.25"` (α defaults to `default_alpha`).
    pub fn parse_merge(s: &str, default_alpha: f64) -> Result<DepthOp> {
        let bad = || usage(format!("--merge `{s}`: expected LOWER+UPPER or LOWER+UPPER@ALPHA, e.g. 29+30@0.5"));
        let (pair, alpha) = match s.split_once('@') {
            Some((p, a)) => (p, a.trim().parse::<f64>().map_err(|_| bad())?),
            None => (s, default_alpha),
        };
        let (a, b) = pair.split_once('+').ok_or_else(bad)?;
        Ok(DepthOp::Merge {
            lower: a.trim().parse().map_err(|_| bad())?,
            upper: b.trim().parse().map_err(|_| bad())?,
            alpha,
        })
    }
}

/// Parses `"0,1,3"` (also accepts ranges `"0-3"`).
pub fn parse_layer_list(s: &str) -> Result<Vec<usize>> {
    let mut out = Vec::new();
    for p in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || usage(format!("layer list `{s}`: `{p}` is not a layer index or range"));
        match p.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) =
                    (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
                if a > b {
                    return Err(bad());
                }
                out.extend(a..=b);
            }
            None => out.push(p.parse().map_err(|_| bad())?),
        }
    }
    Ok(out)
}

/// What `plan_surgery` does: depth operations, then (optionally) a width stage.
#[derive(Debug, Clone)]
pub struct ApplyOptions {
    /// Protected layers of the input model for the depth operations.
    pub depth_protected: Protected,
    pub ops: Vec<DepthOp>,
    pub merge_norms: bool,
    /// Width stage on the depth-pruned model (ratios and rounding as in [`plan::plan`]).
    pub width: Option<WidthStage>,
    pub tokens: usize,
}

/// A weight of one input layer, seen through the merge coefficients of an output layer.
struct Merged<'a> {
    srcs: Vec<(&'a TensorRef, f32)>,
    rows: usize,
    cols: usize,
}

impl<'a> Merged<'a> {
    fn new(ck: &'a Checkpoint, terms: &[Term], suffix: &str) -> Result<Self> {
        let mut srcs = Vec::new();
        for t in terms.iter().filter(|t| t.coef != 0.0) {
            srcs.push((ck.get(&format!("{LLM}.layers.{}.{suffix}", t.layer))?, t.coef as f32));
        }
        if srcs.is_empty() {
            // All coefficients zero cannot come from merges (they sum to 1); keep the shape anyway.
            srcs.push((ck.get(&format!("{LLM}.layers.{}.{suffix}", terms[0].layer))?, 0.0));
        }
        let shape = &srcs[0].0.shape;
        let (rows, cols) = match shape.len() {
            1 => (1, shape[0]),
            2 => (shape[0], shape[1]),
            _ => return Err(usage(format!("{}: unexpected shape {shape:?}", srcs[0].0.name))),
        };
        Ok(Merged { srcs, rows, cols })
    }

    /// Row `r` of `Σ coef · W` into `out` (`tmp` is scratch of the same length).
    fn row(&self, r: usize, out: &mut [f32], tmp: &mut [f32]) {
        // `rows_to_f32` sees a 1-D tensor as `n` rows of one value; here it is one row of `n`.
        let read = |t: &TensorRef, o: &mut [f32]| {
            if t.shape.len() == 1 {
                t.rows_to_f32(0, t.shape[0], o)
            } else {
                t.rows_to_f32(r, r + 1, o)
            }
        };
        let (t0, c0) = self.srcs[0];
        read(t0, out);
        if c0 != 1.0 {
            out.iter_mut().for_each(|x| *x *= c0);
        }
        for &(t, c) in &self.srcs[1..] {
            read(t, tmp);
            out.iter_mut().zip(tmp.iter()).for_each(|(o, x)| *o += c * x);
        }
    }

    /// A single input tensor with coefficient 1: its bytes can be copied when nothing is sliced.
    fn passthrough(&self) -> Option<&'a TensorRef> {
        match self.srcs.as_slice() {
            [(t, c)] if *c == 1.0 && t.dtype == Dtype::BF16 => Some(t),
            _ => None,
        }
    }

    /// The merged tensor restricted to `rows` × `cols`, in bf16.
    fn gather(&self, rows: Option<&[usize]>, cols: Option<&[usize]>) -> Vec<bf16> {
        let out_cols = cols.map_or(self.cols, <[usize]>::len);
        let n_rows = rows.map_or(self.rows, <[usize]>::len);
        let mut out = vec![bf16::ZERO; n_rows * out_cols];
        if out_cols == 0 {
            return out;
        }
        out.par_chunks_mut(out_cols).enumerate().for_each_init(
            || (vec![0f32; self.cols], vec![0f32; self.cols]),
            |(buf, tmp), (i, o)| {
                let r = rows.map_or(i, |rs| rs[i]);
                self.row(r, buf, tmp);
                match cols {
                    None => o.iter_mut().zip(buf.iter()).for_each(|(o, x)| *o = bf16::from_f32(*x)),
                    Some(cs) => o.iter_mut().zip(cs).for_each(|(o, &c)| *o = bf16::from_f32(buf[c])),
                }
            },
        );
        out
    }

    /// Σ of squares of each row.
    fn row_sq(&self) -> Vec<f64> {
        (0..self.rows)
            .into_par_iter()
            .map_init(
                || (vec![0f32; self.cols], vec![0f32; self.cols]),
                |(buf, tmp), r| {
                    self.row(r, buf, tmp);
                    buf.iter().map(|&x| (x as f64) * (x as f64)).sum()
                },
            )
            .collect()
    }

    /// Σ of squares of each column.
    fn col_sq(&self) -> Vec<f64> {
        (0..self.rows)
            .into_par_iter()
            .fold(
                || (vec![0f64; self.cols], vec![0f32; self.cols], vec![0f32; self.cols]),
                |(mut acc, mut buf, mut tmp), r| {
                    self.row(r, &mut buf, &mut tmp);
                    acc.iter_mut().zip(buf.iter()).for_each(|(a, &x)| *a += (x as f64) * (x as f64));
                    (acc, buf, tmp)
                },
            )
            .map(|(a, _, _)| a)
            .reduce(
                || vec![0f64; self.cols],
                |mut a, b| {
                    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                    a
                },
            )
    }
}

/// Data-free importance (placeholder for the Taylor scores): the squared L2 norm of each coupled
/// group's weights in the (merged) layer. Returns (per KV-group unit, per MLP channel).
pub fn l2_group_scores(
    ck: &Checkpoint,
    spec: &LayerSpec,
    head_dim: usize,
    terms: &[Term],
) -> Result<(Vec<f64>, Vec<f64>)> {
    let group = spec.num_heads.checked_div(spec.num_kv_heads).unwrap_or(1);
    let unit_rows = group * head_dim;
    let mut units = vec![0f64; spec.num_kv_heads];
    let add_rows = |units: &mut [f64], v: &[f64], per: usize| {
        for (i, x) in v.iter().enumerate() {
            units[i / per] += x;
        }
    };
    add_rows(&mut units, &Merged::new(ck, terms, "self_attn.q_proj.weight")?.row_sq(), unit_rows);
    add_rows(&mut units, &Merged::new(ck, terms, "self_attn.k_proj.weight")?.row_sq(), head_dim);
    add_rows(&mut units, &Merged::new(ck, terms, "self_attn.v_proj.weight")?.row_sq(), head_dim);
    add_rows(&mut units, &Merged::new(ck, terms, "self_attn.o_proj.weight")?.col_sq(), unit_rows);
    let mut ch = Merged::new(ck, terms, "mlp.gate_proj.weight")?.row_sq();
    for (a, b) in ch.iter_mut().zip(Merged::new(ck, terms, "mlp.up_proj.weight")?.row_sq()) {
        *a += b;
    }
    for (a, b) in ch.iter_mut().zip(Merged::new(ck, terms, "mlp.down_proj.weight")?.col_sq()) {
        *a += b;
    }
    Ok((units, ch))
}

/// The `n` highest-scoring indices (ties: lower index first), ascending.
pub fn top_indices(scores: &[f64], n: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    idx.truncate(n);
    idx.sort_unstable();
    idx
}

/// Builds the surgery for `opts` on the checkpoint `ck` of architecture `spec`. Returns the plan and
/// the decisions made (for the `dwip` block).
pub fn plan_surgery(ck: &Checkpoint, spec: &ModelSpec, opts: &ApplyOptions) -> Result<(SurgeryPlan, Value)> {
    let n = spec.llm.layers.len();
    let mut edit = DepthEdit::new(n, opts.depth_protected.resolve(n)?);
    for op in &opts.ops {
        match op {
            DepthOp::Merge { lower, upper, alpha } => edit.merge(*lower, *upper, *alpha)?,
            DepthOp::Drop(a) => edit.drop_layer(*a)?,
            DepthOp::Keep(a) => edit.keep_only(a)?,
        }
    }
    let groups = edit.groups().to_vec();
    let depth_layers: Vec<LayerSpec> = groups.iter().map(|g| spec.llm.layers[g[0].layer]).collect();
    let mut layers: Vec<OutLayer> =
        groups.iter().map(|g| OutLayer { terms: g.clone(), ..OutLayer::default() }).collect();
    let mut width_decision = Value::Null;
    if let Some(w) = &opts.width {
        let dspec = plan::with_layers(spec, depth_layers.clone());
        let p = plan::plan(&dspec, &PruneSpec { depth: vec![], width: Some(w.clone()), tokens: opts.tokens })?;
        let hd = spec.llm.head_dim;
        let mut kept = Vec::new();
        for (i, (pl, src)) in p.layers.iter().zip(&depth_layers).enumerate() {
            layers[i].protected = pl.protected;
            layers[i].ratio = pl.ratio;
            if pl.num_heads == src.num_heads && pl.intermediate == src.intermediate {
                continue;
            }
            let t0 = Instant::now();
            let (units, ch) = l2_group_scores(ck, src, hd, &layers[i].terms)?;
            let group = src.num_heads / src.num_kv_heads.max(1);
            let keep_units = top_indices(&units, pl.num_kv_heads);
            let heads: Vec<usize> = keep_units.iter().flat_map(|u| u * group..(u + 1) * group).collect();
            let channels = top_indices(&ch, pl.intermediate);
            info!(
                layer = i,
                heads = heads.len(),
                channels = channels.len(),
                ms = t0.elapsed().as_secs_f64() * 1e3,
                "width: kept groups"
            );
            kept.push(json!({"layer": i, "heads": heads.len(), "channels": channels.len()}));
            if heads.len() != src.num_heads {
                layers[i].kept_heads = Some(heads);
            }
            if channels.len() != src.intermediate {
                layers[i].kept_channels = Some(channels);
            }
        }
        let wd = p.width.as_ref();
        width_decision = json!({
            "method": "WP",
            "importance": "l2 (data-free placeholder for the Taylor scores)",
            "amount": wd.map(|d| serde_json::to_value(d.amount).unwrap_or_default()),
            "ratio_mean": wd.map(|d| d.ratio_mean),
            "closed_form_ratio": wd.and_then(|d| d.closed_form_ratio),
            "allocator": if wd.is_some_and(|d| d.allocator_fallback_uniform) { json!("uniform (softmax needs similarities)") } else { serde_json::to_value(w.allocation.kind).unwrap_or_default() },
            "round_mlp_to": w.round_mlp_to,
            "protected": w.protected.0,
            "per_layer_ratio": wd.map(|d| d.per_layer_ratio.clone()),
            "pruned_layers": kept,
        });
    } else {
        for l in layers.iter_mut() {
            l.protected = edit.is_protected(l.terms[0].layer);
        }
    }
    let depth_decision = json!({
        "protected": opts.depth_protected.0,
        "merge_norms": opts.merge_norms,
        "removed": n - layers.len(),
        "decisions": edit.decisions,
    });
    Ok((
        SurgeryPlan { layers, merge_norms: opts.merge_norms },
        json!({"depth": depth_decision, "width": width_decision}),
    ))
}

/// How the output is written.
#[derive(Debug, Clone, Default)]
pub struct WriteOptions {
    /// Largest shard in bytes; `None`: one file when the input is one file, else 7 GB shards.
    pub shard_bytes: Option<usize>,
    pub progress: bool,
    /// Title of the report.
    pub title: Option<String>,
    /// Extra notes for the report.
    pub notes: Vec<String>,
}

/// What was written.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub out: PathBuf,
    pub total_parameters: usize,
    pub decoder_layers: usize,
    pub report: Report,
}

enum Job<'a> {
    Copy(&'a TensorRef),
    Layer { merged: Merged<'a>, rows: Option<Vec<usize>>, cols: Option<Vec<usize>> },
}

struct OutTensor<'a> {
    spec: TensorSpec,
    dtype: safetensors::Dtype,
    job: Job<'a>,
    bar: &'a ProgressBar,
}

fn st_dtype(d: Dtype) -> safetensors::Dtype {
    match d {
        Dtype::BF16 => safetensors::Dtype::BF16,
        Dtype::F16 => safetensors::Dtype::F16,
        Dtype::F32 => safetensors::Dtype::F32,
    }
}

impl safetensors::View for &OutTensor<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.spec.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        let out = match &self.job {
            Job::Copy(t) => Cow::Borrowed(t.bytes()),
            Job::Layer { merged, rows, cols } => match (merged.passthrough(), rows, cols) {
                (Some(t), None, None) => Cow::Borrowed(t.bytes()),
                _ => {
                    let v = merged.gather(rows.as_deref(), cols.as_deref());
                    Cow::Owned(bytemuck::cast_slice::<bf16, u8>(&v).to_vec())
                }
            },
        };
        self.bar.inc(out.len() as u64);
        out
    }
    fn data_len(&self) -> usize {
        let es = match self.dtype {
            safetensors::Dtype::F32 => 4,
            _ => 2,
        };
        self.spec.numel() * es
    }
}

/// Rows of the group units `units` (each `unit` rows long).
fn unit_rows(units: &[usize], unit: usize) -> Vec<usize> {
    units.iter().flat_map(|u| u * unit..(u + 1) * unit).collect()
}

/// The input's per-layer sources (original layers of its own base) and kept indices, if it is a DWIP
/// checkpoint itself.
struct InputProvenance {
    sources: Vec<Vec<LayerSource>>,
    kept: Option<serde_json::Map<String, Value>>,
    base: String,
}

fn input_provenance(dir: &Path, cfg: &OpenVlaConfig, n: usize) -> InputProvenance {
    let mut sources: Vec<Vec<LayerSource>> = (0..n).map(|i| vec![LayerSource { layer: i, coef: 1.0 }]).collect();
    let mut base = dir.display().to_string();
    if let Some(d) = &cfg.dwip {
        for (i, l) in d.layers.iter().enumerate().take(n) {
            if !l.source.is_empty() {
                sources[i] = l.source.clone();
            }
        }
        if let Some(b) = d.extra.get("base_checkpoint").and_then(Value::as_str) {
            base = b.to_string();
        }
    }
    let kept = std::fs::read_to_string(dir.join(KEPT_INDICES_FILE))
        .ok()
        .and_then(|t| serde_json::from_str::<Value>(&t).ok())
        .and_then(|v| v.get("layers").and_then(Value::as_object).cloned());
    InputProvenance { sources, kept, base }
}

/// `Σ coef · sources[layer]`, merged by original layer.
fn compose_sources(terms: &[Term], sources: &[Vec<LayerSource>]) -> Vec<LayerSource> {
    let mut acc: BTreeMap<usize, f64> = BTreeMap::new();
    for t in terms {
        for s in &sources[t.layer] {
            *acc.entry(s.layer).or_default() += t.coef * s.coef;
        }
    }
    acc.into_iter().map(|(layer, coef)| LayerSource { layer, coef }).collect()
}

fn is_weight_file(name: &str) -> bool {
    name == "model.safetensors"
        || name == "model.safetensors.index.json"
        || (name.starts_with("model-") && name.ends_with(".safetensors"))
}

/// Writes the pruned model of `plan` applied to the model directory `input` into `out`.
/// `recipe` (and `decisions`) go into the `dwip` block.
pub fn write_pruned(
    input: &Path,
    out: &Path,
    plan: &SurgeryPlan,
    recipe: Value,
    decisions: Value,
    opts: &WriteOptions,
) -> Result<Outcome> {
    let t0 = Instant::now();
    if let (Ok(a), Ok(b)) = (input.canonicalize(), out.canonicalize()) {
        if a == b {
            return Err(usage(format!("--out {} is the input model directory", out.display())));
        }
    }
    let (cfg, spec_in, ck) = open_checkpoint(input)?;
    let out_spec = plan.out_spec(&spec_in)?;
    let (d, hd) = (spec_in.llm.hidden, spec_in.llm.head_dim);
    let cfg_path = input.join("config.json");
    let mut raw: Value = serde_json::from_str(&std::fs::read_to_string(&cfg_path).map_err(io(&cfg_path))?)
        .map_err(|e| Error::Usage(format!("{}: {e}", cfg_path.display())))?;
    let prov = input_provenance(input, &cfg, spec_in.llm.layers.len());

    // The tensors of the output, and how each is produced.
    let tensors = model_tensors(&out_spec);
    let total_bytes: usize = tensors
        .iter()
        .map(|t| match t.module {
            Module::Layer(_) => t.numel() * 2,
            _ => ck.tensors.get(&t.name).map_or(t.numel() * 2, |r| r.bytes().len()),
        })
        .sum();
    let bar = if opts.progress { ProgressBar::new(total_bytes as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {bytes}/{total_bytes} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("writing pruned weights");
    let mut jobs = Vec::with_capacity(tensors.len());
    for t in &tensors {
        let job = match t.module {
            Module::Layer(i) => {
                let l = &plan.layers[i];
                let src = spec_in.llm.layers[l.terms[0].layer];
                let suffix = t.name.rsplit_once(&format!("layers.{i}.")).map(|x| x.1).unwrap_or_default().to_string();
                let is_norm = suffix.ends_with("layernorm.weight");
                let terms: Vec<Term> = if is_norm && !plan.merge_norms {
                    vec![Term { layer: l.terms[0].layer, coef: 1.0 }]
                } else {
                    l.terms.clone()
                };
                let merged = Merged::new(&ck, &terms, &suffix)?;
                let group = src.num_heads / src.num_kv_heads.max(1);
                let q_rows = l.kept_heads.as_ref().map(|h| unit_rows(h, hd));
                let kv_rows = l.kept_heads.as_ref().map(|h| {
                    let units: Vec<usize> = h.iter().step_by(group.max(1)).map(|x| x / group.max(1)).collect();
                    unit_rows(&units, hd)
                });
                let ch = l.kept_channels.clone();
                let (rows, cols) = match suffix.as_str() {
                    "self_attn.q_proj.weight" => (q_rows, None),
                    "self_attn.k_proj.weight" | "self_attn.v_proj.weight" => (kv_rows, None),
                    "self_attn.o_proj.weight" => (None, q_rows),
                    "mlp.gate_proj.weight" | "mlp.up_proj.weight" => (ch, None),
                    "mlp.down_proj.weight" => (None, ch),
                    _ => (None, None),
                };
                OutTensor {
                    spec: t.clone(),
                    dtype: safetensors::Dtype::BF16,
                    job: Job::Layer { merged, rows, cols },
                    bar: &bar,
                }
            }
            _ => {
                let r = ck.get(&t.name)?;
                if r.shape != t.shape {
                    return Err(usage(format!("{}: shape {:?}, expected {:?}", t.name, r.shape, t.shape)));
                }
                OutTensor { spec: t.clone(), dtype: st_dtype(r.dtype), job: Job::Copy(r), bar: &bar }
            }
        };
        jobs.push(job);
    }

    // Shards, in model order.
    let sharded_input = input.join("model.safetensors.index.json").exists();
    let max = opts.shard_bytes.or(if sharded_input { Some(crate::synthetic::HF_SHARD_BYTES) } else { None });
    let mut shards: Vec<Vec<&OutTensor>> = vec![Vec::new()];
    let mut size = 0;
    for j in &jobs {
        let b = safetensors::View::data_len(&j);
        if let Some(m) = max {
            if size + b > m && !shards.last().is_some_and(Vec::is_empty) {
                shards.push(Vec::new());
                size = 0;
            }
        }
        size += b;
        if let Some(s) = shards.last_mut() {
            s.push(j);
        }
    }

    let stage = StagedDir::new(out)?;
    let dir = stage.tmp.clone();
    info!(input = %input.display(), out = %out.display(), layers = out_spec.llm.layers.len(), tensors = tensors.len(), "writing pruned model");
    let n = shards.len();
    let mut weight_map = BTreeMap::new();
    for (i, shard) in shards.iter().enumerate() {
        let name = if n == 1 {
            "model.safetensors".to_string()
        } else {
            format!("model-{:05}-of-{:05}.safetensors", i + 1, n)
        };
        let path = dir.join(&name);
        let views: Vec<(String, &OutTensor)> = shard.iter().map(|t| (t.spec.name.clone(), *t)).collect();
        let meta = Some([("format".to_string(), "pt".to_string())].into_iter().collect());
        safetensors::serialize_to_file(views, meta, &path)
            .map_err(|e| Error::Write { path: path.clone(), msg: e.to_string() })?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).map_err(io(&path))?;
        }
        for t in shard {
            weight_map.insert(t.spec.name.clone(), name.clone());
        }
    }
    bar.finish_and_clear();
    if n > 1 {
        write_json(
            &dir.join("model.safetensors.index.json"),
            &json!({"metadata": {"total_size": total_bytes}, "weight_map": weight_map}),
        )?;
    }
    let total_parameters: usize = tensors.iter().map(TensorSpec::numel).sum();

    // config.json: the input's, with the new depth and the dwip block.
    let layers_json: Vec<Value> = plan
        .layers
        .iter()
        .zip(&out_spec.llm.layers)
        .enumerate()
        .map(|(i, (l, s))| {
            json!({
                "index": i,
                "num_attention_heads": s.num_heads,
                "num_key_value_heads": s.num_kv_heads,
                "intermediate_size": s.intermediate,
                "protected": l.protected,
                "source": compose_sources(&l.terms, &prov.sources),
            })
        })
        .collect();
    let dwip = json!({
        "schema_version": 1,
        "base_checkpoint": prov.base,
        "head_dim": hd,
        "hidden_size": d,
        "num_hidden_layers": out_spec.llm.layers.len(),
        "layers": layers_json,
        "total_parameters": total_parameters,
        "recipe": recipe,
        "decisions": decisions,
        "input_checkpoint": input.display().to_string(),
        "kept_indices_file": KEPT_INDICES_FILE,
        "tool": {"name": "vla-prune", "version": env!("CARGO_PKG_VERSION")},
    });
    let obj = raw.as_object_mut().ok_or_else(|| usage(format!("{}: not a JSON object", cfg_path.display())))?;
    let tc = obj.entry("text_config").or_insert_with(|| json!({}));
    tc["num_hidden_layers"] = json!(out_spec.llm.layers.len());
    obj.insert("dwip".into(), dwip);
    write_json(&dir.join("config.json"), &raw)?;

    // Kept indices, relative to the input's layers (composed with the input's own sidecar if any).
    let mut kept = serde_json::Map::new();
    for (i, (l, s)) in plan.layers.iter().zip(&out_spec.llm.layers).enumerate() {
        let anchor = l.terms[0].layer;
        let src = spec_in.llm.layers[anchor];
        let heads: Vec<usize> = l.kept_heads.clone().unwrap_or_else(|| (0..src.num_heads).collect());
        let ch: Vec<usize> = l.kept_channels.clone().unwrap_or_else(|| (0..src.intermediate).collect());
        let through = |key: &str, local: Vec<usize>| -> Vec<usize> {
            let base = prov
                .kept
                .as_ref()
                .and_then(|m| m.get(&format!("dwip.layers.{anchor}.{key}")))
                .and_then(Value::as_array);
            match base {
                Some(b) => local.iter().map(|&x| b.get(x).and_then(Value::as_u64).map_or(x, |v| v as usize)).collect(),
                None => local,
            }
        };
        debug_assert_eq!(heads.len(), s.num_heads);
        kept.insert(format!("dwip.layers.{i}.kept_heads"), json!(through("kept_heads", heads)));
        kept.insert(format!("dwip.layers.{i}.kept_channels"), json!(through("kept_channels", ch)));
    }
    write_json(&dir.join(KEPT_INDICES_FILE), &json!({"schema_version": 1, "relative_to": prov.base, "layers": kept}))?;

    // Every other file of the input (tokenizer, preprocessor, statistics, ...).
    let skip = ["config.json", KEPT_INDICES_FILE, REPORT_JSON, REPORT_MD];
    for e in std::fs::read_dir(input).map_err(io(input))? {
        let e = e.map_err(io(input))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if skip.contains(&name.as_str()) || is_weight_file(&name) || !e.file_type().map_err(io(e.path()))?.is_file() {
            continue;
        }
        std::fs::copy(e.path(), dir.join(&name)).map_err(io(e.path()))?;
    }

    // The report.
    let rows = plan
        .layers
        .iter()
        .zip(&out_spec.llm.layers)
        .enumerate()
        .map(|(i, (l, s))| LayerRow {
            index: i,
            source: compose_sources(&l.terms, &prov.sources),
            protected: l.protected,
            ratio: l.ratio,
            num_heads: s.num_heads,
            num_kv_heads: s.num_kv_heads,
            intermediate: s.intermediate,
            params: plan::layer_params(s, d, hd),
            flops: plan::layer_flops(s, d, hd, plan::PAPER_TOKENS),
        })
        .collect();
    let title = opts.title.clone().unwrap_or_else(|| format!("vla-prune: {}", out.display()));
    let report = Report::new(
        title,
        input.display().to_string(),
        plan::totals(&spec_in, plan::PAPER_TOKENS),
        plan::totals(&out_spec, plan::PAPER_TOKENS),
        rows,
        opts.notes.clone(),
    );
    write_json(&dir.join(REPORT_JSON), &report.to_json())?;
    write_text(&dir.join(REPORT_MD), &report.markdown())?;

    // Load it back with the runtime's validating loader before it takes the final name.
    let (_, _, back) = open_checkpoint(&dir)?;
    if back.num_params() != total_parameters {
        return Err(usage(format!(
            "written checkpoint has {} parameters, expected {total_parameters}",
            back.num_params()
        )));
    }
    drop(back);
    drop(jobs);
    let out = stage.finish()?;
    info!(out = %out.display(), params = total_parameters, s = t0.elapsed().as_secs_f64(), "pruned model written");
    Ok(Outcome { out, total_parameters, decoder_layers: out_spec.llm.layers.len(), report })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_chains_multiply_coefficients() {
        let mut e = DepthEdit::new(32, Protected::paper().resolve(32).unwrap());
        e.merge(29, 30, 0.5).unwrap();
        e.merge(28, 29, 0.5).unwrap();
        let g = &e.groups()[28];
        assert_eq!(
            g,
            &vec![Term { layer: 28, coef: 0.5 }, Term { layer: 29, coef: 0.25 }, Term { layer: 30, coef: 0.25 }]
        );
        assert_eq!(e.groups().len(), 30);
        assert!(e.merge(30, 31, 0.5).is_err(), "31 is protected (and 30 is gone)");
        assert!(e.merge(1, 2, 0.5).unwrap_err().to_string().contains("protected"));
        assert!(e.merge(5, 7, 0.5).unwrap_err().to_string().contains("adjacent"));
        assert!(e.drop_layer(0).is_err());
        e.keep_only(&[0, 1, 2, 28, 31]).unwrap();
        assert_eq!(e.anchors(), vec![0, 1, 2, 28, 31]);
        assert!(e.keep_only(&[0, 1, 31]).is_err() || e.anchors() == vec![0, 1, 31]);
    }

    #[test]
    fn parsing_of_apply_arguments() {
        assert_eq!(DepthOp::parse_merge("2+3", 0.5).unwrap(), DepthOp::Merge { lower: 2, upper: 3, alpha: 0.5 });
        assert_eq!(
            DepthOp::parse_merge("29 + 30@0.25", 0.5).unwrap(),
            DepthOp::Merge { lower: 29, upper: 30, alpha: 0.25 }
        );
        assert!(DepthOp::parse_merge("2,3", 0.5).is_err());
        assert_eq!(parse_layer_list("0,1, 4-6").unwrap(), vec![0, 1, 4, 5, 6]);
        assert!(parse_layer_list("0,x").is_err());
    }

    #[test]
    fn top_indices_ties_go_to_lower_index() {
        assert_eq!(top_indices(&[1.0, 3.0, 3.0, 0.5, 2.0], 3), vec![1, 2, 4]);
        assert_eq!(top_indices(&[1.0, 1.0, 1.0], 2), vec![0, 1]);
    }

    #[test]
    fn sources_compose_with_the_inputs_provenance() {
        let src = vec![
            vec![LayerSource { layer: 0, coef: 1.0 }],
            vec![LayerSource { layer: 1, coef: 0.5 }, LayerSource { layer: 2, coef: 0.5 }],
            vec![LayerSource { layer: 3, coef: 1.0 }],
        ];
        let c = compose_sources(&[Term { layer: 1, coef: 0.5 }, Term { layer: 2, coef: 0.5 }], &src);
        let got: Vec<(usize, f64)> = c.iter().map(|s| (s.layer, s.coef)).collect();
        assert_eq!(got, vec![(1, 0.25), (2, 0.25), (3, 0.5)]);
    }
}
