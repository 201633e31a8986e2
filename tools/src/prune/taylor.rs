//! First-order Taylor importance of the coupled width groups and the width-pruning stage (WP) on the
//! CPU (`shared/docs/dwip-pruning.md` §2.5, §2.7, §6).
//!
//! * **Loss** (§2.5): mean next-token cross-entropy over the scored positions of every calibration
//!   sample (HF's label-masked mean). [`CalibSample::targets`] are the teacher-forced target ids; the
//!   decoder is fed `[BOS, image, prompt[1..], targets[..n-1]]` and the logits at the `n` positions
//!   from the last prompt token on predict `targets[0..n]`. The brief of this stage scores the 7
//!   action tokens; §2.5 also scores the EOS (pass 8 targets, the 8th being 2, to get that).
//! * **Gradients**: [`grad::Decoder::backward`], the whole calibration set as one batch, layer by
//!   layer from the top; each layer's gradient G (of the *batch-mean* loss) is reduced to group scores
//!   right away and dropped.
//! * **Groups** (§6.2): head (for GQA: KV group) `u` = rows `R_u` of q (all query heads of the group),
//!   k and v, and columns `R_u` of o; MLP channel `j` = row `j` of gate and up, column `j` of down.
//! * **Scores** (§6.3, `s = W ⊙ G`, group reduction `sum`):
//!   * [`TaylorVariant::ParamFirst`] (default, LLM-Pruner's `param_first` = Element¹):
//!     `I = Σ_{member rows} Σ_c |s_rc| + Σ_{member cols} Σ_r |s_rc|`;
//!   * [`TaylorVariant::Vectorize`] (LLM-Pruner's `vectorize`): `I = Σ_rows |Σ_c s_rc| + Σ_cols |Σ_r s_rc|`;
//!   * [`TaylorVariant::Group`]: `I = |Σ_{group} s|`, the absolute first-order change of the loss
//!     when the whole group is removed (LLM-Pruner's paper, group level).
//!
//!   Every variant also yields the signed sum `Σ_{group} W ⊙ G` ([`LayerScores::head_signed`],
//!   [`LayerScores::channel_signed`]): the derivative of the loss along the group's removal direction,
//!   `d/dε L(W_group·(1 − ε))|₀ = −Σ W ⊙ G`; the tests check it against finite differences.
//! * **WP** ([`width_prune`]): per-layer input/output cosines from the runtime's teacher-forced pass
//!   (mean over samples), the allocation and rounding of [`plan::plan`] (softmax allocator of §6.4,
//!   protected layers, whole heads, MLP widths rounded to `round_mlp_to`), kept groups = the highest
//!   scores (ties: lower index), ascending; written with [`surgery::write_pruned`]. One shot (T = 1).

use std::path::Path;
use std::time::Instant;

use serde::Serialize;
use serde_json::{json, Value};
use tracing::info;
use vla_runtime::backend::backward::{Backward, Salience};
use vla_runtime::config::{LayerSpec, ModelSpec};
use vla_runtime::model::backward::{GradSample, LayerSalience};
use vla_runtime::model::teacher::Positions;
use vla_runtime::model::OpenVla;
use vla_runtime::policy::open_checkpoint;
use vla_runtime::Device;

use crate::error::{Error, Result};
use crate::prune::depth::TempDir;
use crate::prune::grad::{Decoder, LayerGrads, LayerWeights, Real, Sample};
use crate::prune::on_backend;
use crate::prune::plan::{self, Allocation, Protected, PruneSpec, WidthAmount, WidthStage, PAPER_TOKENS};
use crate::prune::surgery::{self, OutLayer, SurgeryPlan, Term, WriteOptions};

/// How the element saliences `W ⊙ G` are reduced to a group score (§6.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TaylorVariant {
    /// Σ |W ⊙ G| over the group's elements (LLM-Pruner `param_first`, reduction `sum`).
    #[default]
    ParamFirst,
    /// Σ over the group's rows/columns of |Σ along the row/column of W ⊙ G| (LLM-Pruner `vectorize`).
    Vectorize,
    /// |Σ over the whole group of W ⊙ G|.
    Group,
}

/// Group scores of one layer.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LayerScores {
    /// Per KV unit (= per head for MHA).
    pub heads: Vec<f64>,
    /// Per MLP channel.
    pub channels: Vec<f64>,
    /// Σ W ⊙ G over each head group (signed).
    pub head_signed: Vec<f64>,
    /// Σ W ⊙ G over each channel group (signed).
    pub channel_signed: Vec<f64>,
}

impl LayerScores {
    fn add(&mut self, o: &LayerScores) {
        let add = |a: &mut Vec<f64>, b: &[f64]| {
            if a.is_empty() {
                *a = b.to_vec();
            } else {
                a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
            }
        };
        add(&mut self.heads, &o.heads);
        add(&mut self.channels, &o.channels);
        add(&mut self.head_signed, &o.head_signed);
        add(&mut self.channel_signed, &o.channel_signed);
    }
}

/// The row and column reductions of `W ⊙ G` (`rows × cols`) on the host, in f64.
fn salience_of<R: Real>(w: &[R], g: &[R], rows: usize, cols: usize) -> Salience {
    let mut out = Salience {
        row_sum: vec![0.0; rows],
        row_abs: vec![0.0; rows],
        col_sum: vec![0.0; cols],
        col_abs: vec![0.0; cols],
    };
    for r in 0..rows {
        for c in 0..cols {
            let x = w[r * cols + c].to_f64() * g[r * cols + c].to_f64();
            out.row_sum[r] += x;
            out.row_abs[r] += x.abs();
            out.col_sum[c] += x;
            out.col_abs[c] += x.abs();
        }
    }
    out
}

/// The group scores of one layer from its weights and the gradient of the loss (the f64 path).
pub fn layer_scores<R: Real>(
    w: &LayerWeights<R>,
    g: &LayerGrads<R>,
    hidden: usize,
    head_dim: usize,
    variant: TaylorVariant,
) -> LayerScores {
    let (qw, kw, f) = (w.spec.num_heads * head_dim, w.spec.num_kv_heads * head_dim, w.spec.intermediate);
    let heads = qw > 0;
    let mlp = f > 0;
    let sal = LayerSalience {
        q: heads.then(|| salience_of(&w.q, &g.q, qw, hidden)),
        k: heads.then(|| salience_of(&w.k, &g.k, kw, hidden)),
        v: heads.then(|| salience_of(&w.v, &g.v, kw, hidden)),
        o: heads.then(|| salience_of(&w.o, &g.o, hidden, qw)),
        gate: mlp.then(|| salience_of(&w.gate, &g.gate, f, hidden)),
        up: mlp.then(|| salience_of(&w.up, &g.up, f, hidden)),
        down: mlp.then(|| salience_of(&w.down, &g.down, hidden, f)),
    };
    scores_from_salience(w.spec, head_dim, &sal, variant)
}

/// The group scores of one layer from the saliences of its matrices: a head group owns rows of q,
/// k, v and columns of o; a channel owns a row of gate and up and a column of down.
pub fn scores_from_salience(
    spec: LayerSpec,
    head_dim: usize,
    s: &LayerSalience,
    variant: TaylorVariant,
) -> LayerScores {
    let (nh, nkv, f) = (spec.num_heads, spec.num_kv_heads, spec.intermediate);
    let group = nh.checked_div(nkv).unwrap_or(1);
    let unit_q = group * head_dim;
    // Per-vector score of the variant, and the signed sum.
    let score = |s: f64, a: f64| match variant {
        TaylorVariant::ParamFirst => a,
        TaylorVariant::Vectorize => s.abs(),
        TaylorVariant::Group => s,
    };
    let mut heads = vec![0.0; nkv];
    let mut hs = vec![0.0; nkv];
    let mut put = |sum: &[f64], abs: &[f64], per: usize| {
        for (i, (s, a)) in sum.iter().zip(abs).enumerate() {
            heads[i / per] += score(*s, *a);
            hs[i / per] += s;
        }
    };
    if nh > 0 {
        if let Some(q) = &s.q {
            put(&q.row_sum, &q.row_abs, unit_q);
        }
        for m in [&s.k, &s.v].into_iter().flatten() {
            put(&m.row_sum, &m.row_abs, head_dim);
        }
        if let Some(o) = &s.o {
            put(&o.col_sum, &o.col_abs, unit_q);
        }
    }
    let mut channels = vec![0.0; f];
    let mut cs = vec![0.0; f];
    if f > 0 {
        fn rows(m: &Option<Salience>) -> Option<(&[f64], &[f64])> {
            m.as_ref().map(|m| (&m.row_sum[..], &m.row_abs[..]))
        }
        let vecs = [rows(&s.gate), rows(&s.up), s.down.as_ref().map(|m| (&m.col_sum[..], &m.col_abs[..]))];
        for (sum, abs) in vecs.into_iter().flatten() {
            for (j, (s, a)) in sum.iter().zip(abs).enumerate() {
                channels[j] += score(*s, *a);
                cs[j] += s;
            }
        }
    }
    if variant == TaylorVariant::Group {
        heads.iter_mut().for_each(|x| *x = x.abs());
        channels.iter_mut().for_each(|x| *x = x.abs());
    }
    LayerScores { heads, channels, head_signed: hs, channel_signed: cs }
}

/// Taylor scores of every layer over a batch (one forward/backward; the gradient is that of the
/// batch-mean loss). Returns (scores per layer, batch loss).
pub fn taylor_scores<R: Real>(
    dec: &Decoder<R>,
    batch: &[Sample<R>],
    variant: TaylorVariant,
) -> Result<(Vec<LayerScores>, f64)> {
    let mut scores = vec![LayerScores::default(); dec.layers.len()];
    let (d, hd) = (dec.hidden, dec.head_dim);
    let loss = dec.backward(batch, |l, w, g| scores[l].add(&layer_scores(w, g, d, hd, variant)))?;
    Ok((scores, loss))
}

/// Taylor scores of every layer on the runtime's model and backend (f32; on the GPU with the CUDA
/// backend): [`vla_runtime::model::Llama::taylor_pass`] reduces each layer's gradient to saliences as
/// soon as the batch has gone through it. Returns (scores per layer, batch loss).
pub fn taylor_scores_on<B: Backward>(
    be: &B,
    model: &OpenVla<B>,
    batch: &[GradSample],
    variant: TaylorVariant,
) -> Result<(Vec<LayerScores>, f64)> {
    let specs = model.llm.spec.layers.clone();
    let hd = model.llm.spec.head_dim;
    let mut scores = vec![LayerScores::default(); specs.len()];
    let loss = model.llm.taylor_pass(be, batch, |l, sal| {
        scores[l] = scores_from_salience(specs[l], hd, &sal, variant);
        Ok(())
    })?;
    Ok((scores, loss))
}

/// The decoder-side sample of a calibration sample for [`taylor_scores_on`] (`x` from
/// `OpenVla::decoder_input`).
pub fn grad_sample(x: Vec<f32>, hidden: usize, prompt_len: usize, num_patches: usize, targets: &[u32]) -> GradSample {
    let rows = x.len() / hidden.max(1);
    GradSample { x, rows, first: num_patches + prompt_len - 1, targets: targets.to_vec() }
}

/// One calibration sample: preprocessed pixels, prompt ids (BOS first, 29871 last) and the
/// teacher-forced targets (the 7 action token ids, optionally followed by EOS).
#[derive(Debug, Clone)]
pub struct CalibSample {
    pub pixels: Vec<f32>,
    pub prompt: Vec<u32>,
    pub targets: Vec<u32>,
}

/// The decoder-side sample of a calibration sample (`x` from `OpenVla::decoder_input`).
pub fn to_sample<R: Real>(
    x: &[f32],
    hidden: usize,
    prompt_len: usize,
    num_patches: usize,
    targets: &[u32],
) -> Sample<R> {
    let rows = x.len() / hidden;
    let first = num_patches + prompt_len - 1;
    Sample {
        x: x.iter().map(|&v| R::from_f64(v as f64)).collect(),
        rows,
        positions: (0..targets.len()).map(|k| first + k).collect(),
        targets: targets.to_vec(),
    }
}

/// Options of the WP stage.
#[derive(Debug, Clone)]
pub struct WpOptions {
    /// Mean width ratio over the prunable layers.
    pub ratio: f64,
    /// When set, replaces `ratio`: e.g. a parameter target, solved by [`plan::plan`]'s bisection on the
    /// mean ratio with this model's similarities and allocator (§7.3).
    pub amount: Option<WidthAmount>,
    pub allocation: Allocation,
    pub round_mlp_to: usize,
    pub protected: Protected,
    pub variant: TaylorVariant,
    /// Pruning steps T (§6.6; 1 = one shot).
    pub steps: usize,
}

impl Default for WpOptions {
    fn default() -> Self {
        WpOptions {
            ratio: 0.0,
            amount: None,
            allocation: Allocation::default(),
            round_mlp_to: 64,
            protected: Protected::paper(),
            variant: TaylorVariant::default(),
            steps: 1,
        }
    }
}

/// What the WP stage decided.
#[derive(Debug, Clone, Serialize)]
pub struct WpResult {
    pub similarities: Vec<f64>,
    pub ratios: Vec<f64>,
    /// Calibration loss of the input model.
    pub loss: f64,
    /// Calibration loss at the start of each step (the model the step scores).
    pub step_losses: Vec<f64>,
    /// Group scores of the last step, indexed by the groups of the model that step scored.
    pub scores: Vec<LayerScores>,
    /// Per layer: kept query heads and kept channels (ascending).
    pub kept_heads: Vec<Vec<usize>>,
    pub kept_channels: Vec<Vec<usize>>,
    /// The allocation the plan made: mean ratio used, closed-form ratio and target error for a target.
    pub decision: Option<plan::WidthDecision>,
    /// Parameters of the pruned model (exact, from the plan's widths).
    pub planned_params: usize,
}

/// Per-layer similarities (mean over samples of the per-token input/output cosine, §2.7; only when
/// `with_similarities`), the Taylor scores and the calibration loss of a model on the backend `be`.
fn measure<B: Backward>(
    be: &B,
    model: &OpenVla<B>,
    spec: &ModelSpec,
    samples: &[CalibSample],
    variant: TaylorVariant,
    with_similarities: bool,
) -> Result<(Vec<f64>, Vec<LayerScores>, f64)> {
    if samples.is_empty() {
        return Err(Error::Usage("WP needs at least one calibration sample".into()));
    }
    let n = spec.llm.layers.len();
    let max_text = samples.iter().map(|s| s.prompt.len()).max().unwrap_or(1);
    let max_new = samples.iter().map(|s| s.targets.len()).max().unwrap_or(1).max(1);
    let mut ws = model.workspace(be, max_text, max_new)?;
    let mut sims = vec![0.0; n];
    let mut batch: Vec<GradSample> = Vec::with_capacity(samples.len());
    let t0 = Instant::now();
    for s in samples {
        if with_similarities {
            let tf =
                model.teacher_forced(be, &mut ws, &s.pixels, &s.prompt, &s.targets, Positions::Last, None, true)?;
            sims.iter_mut().zip(&tf.layer_cosine).for_each(|(a, b)| *a += b / samples.len() as f64);
        }
        let x = model.decoder_input(be, &mut ws, &s.pixels, &s.prompt, &s.targets)?;
        batch.push(grad_sample(x, spec.llm.hidden, s.prompt.len(), model.num_patches(), &s.targets));
    }
    drop(ws);
    info!(ms = t0.elapsed().as_secs_f64() * 1e3, "wp: similarities and decoder inputs");
    let t1 = Instant::now();
    let (scores, loss) = taylor_scores_on(be, model, &batch, variant)?;
    info!(ms = t1.elapsed().as_secs_f64() * 1e3, loss, backend = be.name(), "wp: Taylor scores");
    Ok((sims, scores, loss))
}

/// Scores, allocation and kept groups of one-shot WP on a model loaded on the backend `be` (the
/// forward and backward passes run there: CPU for tests, CUDA for OpenVLA-7B).
pub fn wp_decide<B: Backward>(
    be: &B,
    model: &OpenVla<B>,
    spec: &ModelSpec,
    samples: &[CalibSample],
    opts: &WpOptions,
) -> Result<WpResult> {
    let n = spec.llm.layers.len();
    let (sims, scores, loss) = measure(be, model, spec, samples, opts.variant, true)?;
    let stage = WidthStage {
        amount: opts.amount.unwrap_or(WidthAmount::Ratio(opts.ratio)),
        allocation: opts.allocation,
        round_mlp_to: opts.round_mlp_to,
        protected: opts.protected.clone(),
        similarities: Some(sims.clone()),
    };
    let p = plan::plan(spec, &PruneSpec { depth: vec![], width: Some(stage), tokens: PAPER_TOKENS })?;
    let mut kept_heads = Vec::with_capacity(n);
    let mut kept_channels = Vec::with_capacity(n);
    let mut ratios = Vec::with_capacity(n);
    for (i, pl) in p.layers.iter().enumerate() {
        let src = spec.llm.layers[i];
        let group = src.num_heads.checked_div(src.num_kv_heads).unwrap_or(1);
        let units = surgery::top_indices(&scores[i].heads, pl.num_kv_heads);
        kept_heads.push(units.iter().flat_map(|u| u * group..(u + 1) * group).collect());
        kept_channels.push(surgery::top_indices(&scores[i].channels, pl.intermediate));
        ratios.push(pl.ratio);
    }
    Ok(WpResult {
        similarities: sims,
        ratios,
        loss,
        step_losses: vec![loss],
        scores,
        kept_heads,
        kept_channels,
        decision: p.width.clone(),
        planned_params: p.pruned.total_params,
    })
}

/// [`measure`] on the model directory `dir`, loaded on `device`.
fn measure_dir(
    device: Device,
    dir: &Path,
    samples: &[CalibSample],
    variant: TaylorVariant,
) -> Result<(Vec<LayerScores>, f64)> {
    let (_, spec, ck) = open_checkpoint(dir)?;
    let (_, scores, loss) =
        on_backend!(device, |be| measure(&be, &OpenVla::load(&be, &ck, &spec)?, &spec, samples, variant, false)?);
    Ok((scores, loss))
}

/// WP of `opts.steps` steps (§6.6) on the model directory `input`, every pass on `device`. Step 1
/// measures the similarities, allocates the per-layer ratios r_i (for a parameter target: solved
/// once, as in one shot) and scores the groups; step t keeps, in each layer, the best-scoring of the
/// groups still there down to the widths of ratio r_i·t/T (relative to the original widths, rounded
/// as in one shot), and steps t < T write that model to a temporary directory so the next step
/// scores the survivors on it. The last step reaches exactly the one-shot widths, so the plan's
/// parameter count holds for any T. Kept indices are those of `input`, ascending.
pub fn wp_decide_dir(device: Device, input: &Path, samples: &[CalibSample], opts: &WpOptions) -> Result<WpResult> {
    let (_, spec, ck) = open_checkpoint(input)?;
    let mut r = on_backend!(device, |be| wp_decide(&be, &OpenVla::load(&be, &ck, &spec)?, &spec, samples, opts)?);
    drop(ck);
    let steps = opts.steps.max(1);
    if steps == 1 {
        return Ok(r);
    }
    let layers = &spec.llm.layers;
    let hd = spec.llm.head_dim;
    // Surviving KV units and channels of every layer, in `input`'s numbering.
    let mut units: Vec<Vec<usize>> = layers.iter().map(|l| (0..l.num_kv_heads).collect()).collect();
    let mut channels: Vec<Vec<usize>> = layers.iter().map(|l| (0..l.intermediate).collect()).collect();
    let mut scores = r.scores.clone();
    let mut step_model: Option<TempDir> = None;
    for t in 1..=steps {
        if let Some(dir) = &step_model {
            let (sc, loss) = measure_dir(device, &dir.0.join("ckpt"), samples, opts.variant)?;
            info!(step = t, steps, loss, "wp: step scores");
            r.step_losses.push(loss);
            scores = sc;
        }
        let frac: Vec<f64> = r.ratios.iter().map(|x| x * t as f64 / steps as f64).collect();
        let widths = plan::apply_ratios(layers, hd, &frac, opts.round_mlp_to);
        for i in 0..layers.len() {
            let keep_u = widths[i].num_kv_heads.min(units[i].len());
            let keep_c = widths[i].intermediate.min(channels[i].len());
            let mut u: Vec<usize> =
                surgery::top_indices(&scores[i].heads, keep_u).into_iter().map(|p| units[i][p]).collect();
            let mut c: Vec<usize> =
                surgery::top_indices(&scores[i].channels, keep_c).into_iter().map(|p| channels[i][p]).collect();
            u.sort_unstable();
            c.sort_unstable();
            units[i] = u;
            channels[i] = c;
        }
        r.kept_heads = (0..layers.len())
            .map(|i| {
                let group = layers[i].num_heads.checked_div(layers[i].num_kv_heads).unwrap_or(1);
                units[i].iter().flat_map(|u| u * group..(u + 1) * group).collect()
            })
            .collect();
        r.kept_channels = channels.clone();
        if t < steps {
            let tmp = TempDir::new("wp-step")?;
            let sp = wp_surgery(&spec, &r, &opts.protected)?;
            let rec = json!({"mode": "iterative WP step", "step": t, "steps": steps});
            let quiet = WriteOptions { progress: false, ..WriteOptions::default() };
            surgery::write_pruned(input, &tmp.0.join("ckpt"), &sp, rec, Value::Null, &quiet)?;
            step_model = Some(tmp); // the previous step's model is removed here
        }
    }
    r.scores = scores;
    Ok(r)
}

/// The surgery of a WP result on a model of architecture `spec` (no depth change).
pub fn wp_surgery(spec: &ModelSpec, r: &WpResult, protected: &Protected) -> Result<SurgeryPlan> {
    let n = spec.llm.layers.len();
    let prot = protected.resolve(n)?;
    let layers = (0..n)
        .map(|i| {
            let src = spec.llm.layers[i];
            OutLayer {
                terms: vec![Term { layer: i, coef: 1.0 }],
                kept_heads: (r.kept_heads[i].len() != src.num_heads).then(|| r.kept_heads[i].clone()),
                kept_channels: (r.kept_channels[i].len() != src.intermediate).then(|| r.kept_channels[i].clone()),
                protected: prot.contains(&i),
                ratio: r.ratios[i],
            }
        })
        .collect();
    Ok(SurgeryPlan { layers, merge_norms: true })
}

/// WP on the model directory `input` with the calibration `samples`, its passes on `device`; writes
/// the pruned model to `out`.
pub fn width_prune(
    device: Device,
    input: &Path,
    out: &Path,
    samples: &[CalibSample],
    opts: &WpOptions,
    wopts: &WriteOptions,
) -> Result<(surgery::Outcome, WpResult)> {
    let (_, spec, _) = open_checkpoint(input)?;
    let r = wp_decide_dir(device, input, samples, opts)?;
    let sp = wp_surgery(&spec, &r, &opts.protected)?;
    let decisions: Vec<Value> = (0..spec.llm.layers.len())
        .map(|i| json!({"layer": i, "heads": r.kept_heads[i].len(), "channels": r.kept_channels[i].len(), "ratio": r.ratios[i], "similarity": r.similarities[i]}))
        .collect();
    let width = json!({
        "method": "WP",
        "importance": format!("taylor first order ({})", serde_json::to_value(opts.variant).unwrap_or_default().as_str().unwrap_or("")),
        "loss": "mean cross-entropy of the teacher-forced targets",
        "calibration_loss": r.loss,
        "samples": samples.len(),
        "ratio_mean": r.decision.as_ref().map_or(opts.ratio, |d| d.ratio_mean),
        "allocator": serde_json::to_value(opts.allocation.kind).unwrap_or_default(),
        "beta": opts.allocation.beta,
        "r_max": opts.allocation.r_max,
        "round_mlp_to": opts.round_mlp_to,
        "protected": opts.protected.0,
        "similarities": r.similarities,
        "per_layer_ratio": r.ratios,
        "pruned_layers": decisions,
    });
    let recipe = json!({"name": "wp", "width": {"ratio": opts.ratio, "round_mlp_to": opts.round_mlp_to}});
    let outcome = surgery::write_pruned(input, out, &sp, recipe, json!({"depth": Value::Null, "width": width}), wopts)?;
    Ok((outcome, r))
}
