//! `vla-bench`: what each (pruned) configuration costs on this machine, against the machine's floor
//! measured in the same run.
//!
//! For one configuration (a [`ModelSpec`]: a config file, a recipe planned on a base config, or a
//! real model directory):
//!
//! * **latency**: `OpenVla::generate` (the normal fast path: CUDA-graph replay of the decode steps
//!   on the GPU) on random pixels and a prompt of `prompt_tokens` ids, 7 tokens; median and p90 of
//!   `runs` after `warmup`, wall time including the pixel upload and the token read-back;
//! * **phases**: `OpenVla::generate_phased` (the same recorded action with the device's clock
//!   stamped at every phase boundary), medians per phase over `runs` further runs, and what the
//!   call takes outside the device's span (input upload, launch, read-back);
//! * **floor** of one action: Σ reference-GEMM time of every product of the towers, the projector and
//!   the prefill (cached by shape; each the faster of the exact shape and the shape padded to
//!   multiples of 64, because the reference is slow at some pruned widths), plus the bytes that must be read once per decode step (every
//!   linear weight of the decoder, `lm_head`, the KV cache at that step's context) and the one-row
//!   `lm_head` product of the prefill, at the measured copy bandwidth. Attention FLOPs, norms, RoPE,
//!   activations and launch gaps are not in the floor.
//!
//! Synthetic weights are made on the device ([`vla_runtime::model::Synthetic`]); nothing is read
//! from or written to disk.

pub mod gemm;
pub mod paper;
pub mod plot;
pub mod report;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tracing::info;
use vla_runtime::backend::floor::{CopyBandwidth, FloorProbe};
use vla_runtime::backend::Backend;
use vla_runtime::config::{ModelSpec, OpenVlaConfig};
use vla_runtime::image::{PreprocessorConfig, ResolvedPreprocess};
use vla_runtime::model::{OpenVla, Phase, Pixels, Weights};
use vla_runtime::rng::Rng;
use vla_runtime::schema::{model_tensors, Module};

use crate::error::{Error, Result};
use crate::prune::plan::{self, DepthAmount, PruneSpec, WidthAmount, PAPER_TOKENS};
use crate::prune::recipe::Recipe;

/// Tokens generated per action (7 action dims: the prefill gives the first, then 6 decode steps).
pub const ACTION_TOKENS: usize = 7;

/// How each configuration is measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BenchOptions {
    pub runs: usize,
    pub warmup: usize,
    /// Prompt ids including BOS (24: the OpenVLA prompt of a short instruction; 256 patches + 24 =
    /// 280 prefill positions).
    pub prompt_tokens: usize,
    pub seed: u64,
    /// What the action takes as its image.
    pub input: ImageInput,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions { runs: 20, warmup: 3, prompt_tokens: 24, seed: 0, input: ImageInput::Auto }
    }
}

/// The image an action is handed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ImageInput {
    /// What `Policy` hands this backend ([`Backend::image_on_device`]).
    #[default]
    Auto,
    /// The 8-bit RGB image at the towers' size, normalised on the device; normalised f32 values
    /// where the towers' sizes differ.
    Rgb8,
    /// Each tower's normalised f32 planes, made on the host (eight times the bytes to upload for two towers).
    F32,
}

/// Which kind of pruning a row is (the plot's series).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Series {
    Original,
    Depth,
    Width,
    Combined,
    /// A single configuration outside a table.
    Single,
}

/// One configuration to measure.
#[derive(Debug, Clone)]
pub struct Job {
    /// Short name (the recipe's, or the config file's stem).
    pub name: String,
    /// The row label (the paper's, where known).
    pub label: String,
    pub series: Series,
    pub spec: ModelSpec,
    /// The paper's figures for this row (RTX 4090).
    pub paper: Option<paper::Figures>,
    /// A real model directory instead of synthetic weights.
    pub model_dir: Option<PathBuf>,
}

/// Median, p90 and the raw samples (milliseconds).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stats {
    pub median_ms: f64,
    pub p90_ms: f64,
    pub min_ms: f64,
    pub mean_ms: f64,
    pub samples_ms: Vec<f64>,
}

/// Nearest-rank percentile `q` in (0, 1] of `v`.
pub fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    s[rank - 1]
}

impl Stats {
    pub fn of(samples_ms: Vec<f64>) -> Stats {
        let n = samples_ms.len().max(1) as f64;
        Stats {
            median_ms: vla_runtime::backend::floor::median(&samples_ms),
            p90_ms: percentile(&samples_ms, 0.9),
            min_ms: samples_ms.iter().copied().fold(f64::INFINITY, f64::min),
            mean_ms: samples_ms.iter().sum::<f64>() / n,
            samples_ms,
        }
    }
}

/// One product of the floor: `count` GEMMs of `[m×k]·[n×k]ᵀ`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct GemmShape {
    pub m: usize,
    pub n: usize,
    pub k: usize,
}

/// Where a product runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Vision,
    Projector,
    Prefill,
}

/// Every product of the towers, the projector and the prefill of `spec` at `t` prefill positions,
/// with how often each shape occurs.
pub fn floor_gemms(spec: &ModelSpec, t: usize) -> Vec<(Stage, GemmShape, usize)> {
    let mut m: BTreeMap<(Stage, GemmShape), usize> = BTreeMap::new();
    let mut add = |st: Stage, mm: usize, n: usize, k: usize| {
        if mm > 0 && n > 0 && k > 0 {
            *m.entry((st, GemmShape { m: mm, n, k })).or_default() += 1;
        }
    };
    for tw in &spec.towers {
        let (d, np) = (tw.embed_dim, tw.num_patches());
        let rows = np + tw.num_prefix_tokens();
        add(Stage::Vision, np, d, 3 * tw.patch_size * tw.patch_size);
        for _ in 0..=tw.feature_block {
            add(Stage::Vision, rows, 3 * d, d);
            add(Stage::Vision, rows, d, d);
            add(Stage::Vision, rows, tw.mlp_hidden_dim, d);
            add(Stage::Vision, rows, d, tw.mlp_hidden_dim);
        }
    }
    let np = spec.towers.first().map(|t| t.num_patches()).unwrap_or(0);
    for w in spec.projector.dims.windows(2) {
        add(Stage::Projector, np, w[1], w[0]);
    }
    let (d, hd) = (spec.llm.hidden, spec.llm.head_dim);
    for l in &spec.llm.layers {
        let (qw, kw, f) = (l.num_heads * hd, l.num_kv_heads * hd, l.intermediate);
        if qw > 0 {
            add(Stage::Prefill, t, qw, d);
            add(Stage::Prefill, t, kw, d);
            add(Stage::Prefill, t, kw, d);
            add(Stage::Prefill, t, d, qw);
        }
        if f > 0 {
            add(Stage::Prefill, t, f, d);
            add(Stage::Prefill, t, f, d);
            add(Stage::Prefill, t, d, f);
        }
    }
    m.into_iter().map(|((s, g), c)| (s, g, c)).collect()
}

/// Bytes of the decoder's linear weights (`weight_bytes` per element) that every decode step reads.
pub fn decoder_weight_bytes(spec: &ModelSpec, weight_bytes: usize) -> f64 {
    let (d, hd) = (spec.llm.hidden, spec.llm.head_dim);
    let elems: usize = spec
        .llm
        .layers
        .iter()
        .map(|l| {
            let (qw, kw, f) = (l.num_heads * hd, l.num_kv_heads * hd, l.intermediate);
            let attn = if qw > 0 { 2 * qw * d + 2 * kw * d } else { 0 };
            let mlp = if f > 0 { 3 * f * d } else { 0 };
            attn + mlp
        })
        .sum();
    (elems * weight_bytes) as f64
}

/// Bytes of the KV cache (f32) that one decode step at context `ctx` reads.
pub fn kv_bytes(spec: &ModelSpec, ctx: usize, kv_elem_bytes: usize) -> f64 {
    let hd = spec.llm.head_dim;
    let per_pos: usize = spec.llm.layers.iter().filter(|l| l.num_heads > 0).map(|l| 2 * l.num_kv_heads * hd).sum();
    (per_pos * ctx * kv_elem_bytes) as f64
}

/// The floor of one action, by part.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Floor {
    pub vision_gemm_ms: f64,
    pub projector_gemm_ms: f64,
    pub prefill_gemm_ms: f64,
    /// The one-row `lm_head` product at the end of the prefill, as a weight read.
    pub prefill_head_ms: f64,
    /// Bytes read per decode step, averaged over the steps (weights + lm_head + KV cache).
    pub decode_bytes_per_step: f64,
    pub decode_steps: usize,
    pub decode_ms: f64,
    pub total_ms: f64,
    pub distinct_gemm_shapes: usize,
    pub gemms: usize,
    /// FLOPs of every product in the GEMM part (2·m·n·k summed).
    pub gemm_flops: f64,
    /// Bytes read by the weight-streaming part (prefill lm_head + every decode step).
    pub read_bytes: f64,
}

/// The copy bandwidth and the reference GEMM times, measured once per shape per run.
pub struct FloorCache<'p> {
    probe: &'p mut dyn FloorProbe,
    copy: Option<CopyBandwidth>,
    gemm: BTreeMap<GemmShape, f64>,
}

impl<'p> FloorCache<'p> {
    pub fn new(probe: &'p mut dyn FloorProbe) -> Self {
        FloorCache { probe, copy: None, gemm: BTreeMap::new() }
    }

    pub fn gemm_reference(&self) -> String {
        self.probe.gemm_reference()
    }

    pub fn copy_reference(&self) -> String {
        self.probe.copy_reference()
    }

    pub fn copy(&mut self) -> Result<CopyBandwidth> {
        if let Some(c) = self.copy {
            return Ok(c);
        }
        let c = self.probe.copy_bandwidth()?;
        info!(
            gb_per_s = format!("{:.1}", c.bytes_per_s / 1e9),
            copy = %self.probe.copy_reference(),
            "floor: copy bandwidth (bytes read + written)"
        );
        self.copy = Some(c);
        Ok(c)
    }

    pub fn gemm_s(&mut self, g: GemmShape) -> Result<f64> {
        if let Some(t) = self.gemm.get(&g) {
            return Ok(*t);
        }
        let mut t = self.probe.gemm_seconds(g.m, g.n, g.k)?;
        // At some pruned widths the reference library drops to slow kernels (run 9 on an H200:
        // 30 % width's prefill "floor" was 3.2× the original's). The same product padded to the
        // next multiple of 64 is more work, so its time is still a floor: keep the faster.
        let (np, kp) = (g.n.next_multiple_of(64), g.k.next_multiple_of(64));
        if (np, kp) != (g.n, g.k) {
            t = t.min(self.probe.gemm_seconds(g.m, np, kp)?);
        }
        tracing::debug!(m = g.m, n = g.n, k = g.k, us = t * 1e6, "floor: reference GEMM");
        self.gemm.insert(g, t);
        Ok(t)
    }

    /// Every reference GEMM time measured so far, by shape.
    pub fn gemm_table(&self) -> Vec<(GemmShape, f64)> {
        self.gemm.iter().map(|(g, t)| (*g, *t)).collect()
    }

    /// The floor of one action of `spec` at `t` prefill positions and `n` generated tokens.
    pub fn floor(&mut self, spec: &ModelSpec, t: usize, n: usize, weight_bytes: usize) -> Result<Floor> {
        let bw = self.copy()?.bytes_per_s;
        let gemms = floor_gemms(spec, t);
        let mut per = [0.0f64; 3];
        for (stage, g, count) in &gemms {
            let s = self.gemm_s(*g)? * *count as f64;
            per[*stage as usize] += s;
        }
        let head = (spec.llm.vocab * spec.llm.hidden * weight_bytes) as f64;
        let w = decoder_weight_bytes(spec, weight_bytes) + head;
        let steps = n.saturating_sub(1);
        let decode_bytes: f64 = (1..=steps).map(|k| w + kv_bytes(spec, t + k, 4)).sum();
        let ms = |s: f64| s * 1e3;
        let f = Floor {
            vision_gemm_ms: ms(per[0]),
            projector_gemm_ms: ms(per[1]),
            prefill_gemm_ms: ms(per[2]),
            prefill_head_ms: ms(head / bw),
            decode_bytes_per_step: if steps > 0 { decode_bytes / steps as f64 } else { 0.0 },
            decode_steps: steps,
            decode_ms: ms(decode_bytes / bw),
            total_ms: 0.0,
            distinct_gemm_shapes: gemms.iter().map(|g| g.1).collect::<std::collections::BTreeSet<_>>().len(),
            gemms: gemms.iter().map(|g| g.2).sum(),
            gemm_flops: gemms.iter().map(|(_, g, c)| 2.0 * (g.m * g.n * g.k * c) as f64).sum(),
            read_bytes: head + decode_bytes,
        };
        let total = f.vision_gemm_ms + f.projector_gemm_ms + f.prefill_gemm_ms + f.prefill_head_ms + f.decode_ms;
        Ok(Floor { total_ms: total, ..f })
    }
}

/// Per-phase medians (ms) of the stamped runs, on the device's clock.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Phases {
    /// From the action's start to each vision tower's end (the towers overlap on two streams).
    pub towers_ms: Vec<f64>,
    /// From the action's start until every tower is done.
    pub vision_ms: f64,
    pub projector_ms: f64,
    pub prefill_ms: f64,
    /// Decode steps 1..n-1.
    pub decode_ms: Vec<f64>,
    /// Median device span of the action, first op to last (the phases add up to it).
    pub total_ms: f64,
    /// Median of the call's wall time less its device span: the pixel and id upload, the launch
    /// and the token read-back (older reports lack it).
    #[serde(default)]
    pub outside_ms: f64,
    /// Host medians of the call's parts: the input upload, the launch call, the read-back (which
    /// waits for the device to finish).
    #[serde(default)]
    pub upload_ms: f64,
    #[serde(default)]
    pub launch_ms: f64,
    #[serde(default)]
    pub readback_ms: f64,
}

/// Parameter and FLOP counts of a configuration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Counts {
    pub params: usize,
    /// Embedding, decoder layers, final norm, lm_head.
    pub llm_params: usize,
    pub decoder_layers: usize,
    /// The paper's convention (attention + MLP of the decoder layers, `plan::layer_flops`) at 128 tokens.
    pub flops_128: u64,
    /// The same convention at the real prefill length.
    pub flops_seq: u64,
}

pub fn counts(spec: &ModelSpec, seq: usize) -> Counts {
    let t = plan::totals(spec, PAPER_TOKENS);
    let (d, hd) = (spec.llm.hidden, spec.llm.head_dim);
    Counts {
        params: t.total_params,
        llm_params: t.language_params,
        decoder_layers: t.decoder_layers,
        flops_128: t.flops,
        flops_seq: spec.llm.layers.iter().map(|l| plan::layer_flops(l, d, hd, seq)).sum(),
    }
}

/// Everything measured for one configuration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RowResult {
    pub name: String,
    pub label: String,
    pub series: Series,
    pub weights: String,
    #[serde(flatten)]
    pub counts: Counts,
    /// Prefill positions (patches + prompt ids).
    pub seq_len: usize,
    pub tokens: usize,
    pub load_ms: f64,
    pub latency: Stats,
    pub hz: f64,
    pub phases: Phases,
    pub floor: Floor,
    /// Floor time / measured median (1 = at the floor).
    pub fraction_of_floor: f64,
    /// Latency of the table's original row / this row's (filled in by the table).
    pub speedup: Option<f64>,
    pub paper: Option<paper::Figures>,
    /// Tokens of the last run (random weights: only a sanity check that something was decoded).
    pub last_tokens: Vec<u32>,
}

/// Measures one configuration: floor shapes first (before the model takes the memory), then the model
/// (synthetic or from `job.model_dir`), then latency and phases. The model is dropped on return.
pub fn measure<B: Backend>(
    be: &B,
    floor: &mut FloorCache,
    job: &Job,
    weights: &impl Weights,
    weights_label: &str,
    weight_bytes: usize,
    o: &BenchOptions,
) -> Result<RowResult> {
    if o.runs == 0 {
        return Err(Error::Usage("--runs must be at least 1".into()));
    }
    if o.prompt_tokens == 0 {
        return Err(Error::Usage("--prompt-tokens must be at least 1 (BOS)".into()));
    }
    let spec = &job.spec;
    let np = spec.towers.first().map(|t| t.num_patches()).unwrap_or(0);
    let t = np + o.prompt_tokens;
    let fl = floor.floor(spec, t, ACTION_TOKENS, weight_bytes)?;
    let c = counts(spec, t);
    info!(row = %job.name, params = c.params, layers = c.decoder_layers, weights = weights_label, "loading");
    let t0 = Instant::now();
    let model = OpenVla::load_from(be, weights, spec)?;
    let mut ws = model.workspace(be, o.prompt_tokens, ACTION_TOKENS)?;
    be.synchronize()?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut rng = Rng::new(o.seed ^ 0x5eed);
    let pixels: Vec<f32> = rng.vec_f32(model.pixel_len());
    let base_vocab = spec.base_vocab.max(4) as u32;
    let ids: Vec<u32> = std::iter::once(1).chain((1..o.prompt_tokens).map(|_| rng.range(3, base_vocab - 1))).collect();
    let rgb: Vec<u8> = (0..model.rgb_len().unwrap_or(0)).map(|_| rng.byte()).collect();
    // OpenVLA's normalisation (DINOv2, then SigLIP) for two towers, SigLIP's for any other count.
    let norm = match spec.towers.len() {
        2 => PreprocessorConfig::default_openvla().resolve()?,
        n => ResolvedPreprocess { width: 0, height: 0, mean: vec![[0.5; 3]; n], std: vec![[0.5; 3]; n] },
    };
    let rgb8 = match o.input {
        ImageInput::Auto => be.image_on_device(),
        ImageInput::Rgb8 => true,
        ImageInput::F32 => false,
    };
    let input = if rgb8 && model.rgb_len().is_some() {
        Pixels::Rgb8 { data: &rgb, mean: &norm.mean, std: &norm.std }
    } else {
        Pixels::Values(&pixels)
    };

    for _ in 0..o.warmup {
        model.generate(be, &mut ws, input, &ids, ACTION_TOKENS, false)?;
    }
    let mut lat = Vec::with_capacity(o.runs);
    let mut last = Vec::new();
    for _ in 0..o.runs {
        let t0 = Instant::now();
        let g = model.generate(be, &mut ws, input, &ids, ACTION_TOKENS, false)?;
        lat.push(t0.elapsed().as_secs_f64() * 1e3);
        last = g.tokens;
    }
    let latency = Stats::of(lat);
    // Phases: two untimed stamped runs (the first runs eagerly, the second records), then `runs`.
    for _ in 0..2 {
        model.generate_phased(be, &mut ws, input, &ids, ACTION_TOKENS)?;
    }
    let mut by_phase: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let (mut totals, mut outside) = (Vec::new(), Vec::new());
    let mut host: [Vec<f64>; 3] = Default::default();
    for _ in 0..o.runs {
        let a = model.generate_phased(be, &mut ws, input, &ids, ACTION_TOKENS)?;
        totals.push(a.device_seconds * 1e3);
        outside.push((a.wall_seconds - a.device_seconds) * 1e3);
        for (v, x) in host.iter_mut().zip([a.upload_seconds, a.launch_seconds, a.readback_seconds]) {
            v.push(x * 1e3);
        }
        for p in a.phases {
            by_phase.entry(phase_key(p.phase)).or_default().push(p.seconds * 1e3);
        }
    }
    let med = |k: String| by_phase.get(&k).map(|v| vla_runtime::backend::floor::median(v)).unwrap_or(0.0);
    let towers_ms: Vec<f64> = (0..spec.towers.len()).map(|i| med(phase_key(Phase::Tower(i)))).collect();
    let phases = Phases {
        vision_ms: med(phase_key(Phase::Vision)),
        towers_ms,
        projector_ms: med(phase_key(Phase::Projector)),
        prefill_ms: med(phase_key(Phase::Prefill)),
        decode_ms: (1..ACTION_TOKENS).map(|k| med(phase_key(Phase::Decode(k)))).collect(),
        total_ms: vla_runtime::backend::floor::median(&totals),
        outside_ms: vla_runtime::backend::floor::median(&outside),
        upload_ms: vla_runtime::backend::floor::median(&host[0]),
        launch_ms: vla_runtime::backend::floor::median(&host[1]),
        readback_ms: vla_runtime::backend::floor::median(&host[2]),
    };
    let hz = 1e3 / latency.median_ms;
    let fraction = fl.total_ms / latency.median_ms;
    info!(
        row = %job.name,
        median_ms = format!("{:.2}", latency.median_ms),
        p90_ms = format!("{:.2}", latency.p90_ms),
        floor_ms = format!("{:.2}", fl.total_ms),
        of_floor = format!("{:.0} %", 100.0 * fraction),
        "measured"
    );
    Ok(RowResult {
        name: job.name.clone(),
        label: job.label.clone(),
        series: job.series,
        weights: weights_label.to_string(),
        counts: c,
        seq_len: t,
        tokens: ACTION_TOKENS,
        load_ms,
        hz,
        latency,
        phases,
        floor: fl,
        fraction_of_floor: fraction,
        speedup: None,
        paper: job.paper.clone(),
        last_tokens: last,
    })
}

fn phase_key(p: Phase) -> String {
    match p {
        Phase::Tower(i) => format!("0 tower {i:03}"),
        Phase::Vision => "0 vision".into(),
        Phase::Projector => "1 projector".into(),
        Phase::Prefill => "2 prefill".into(),
        Phase::Decode(k) => format!("3 decode {k:03}"),
    }
}

/// Fills in the speed-up of every row against the first row of series `Original`.
pub fn fill_speedups(rows: &mut [RowResult]) {
    if let Some(base) = rows.iter().find(|r| r.series == Series::Original).map(|r| r.latency.median_ms) {
        for r in rows.iter_mut() {
            r.speedup = Some(base / r.latency.median_ms);
        }
    }
}

/// Parameters of the modules of `spec` that a real checkpoint stores (for a `--model` row).
pub fn module_params(spec: &ModelSpec) -> Vec<(Module, usize)> {
    vla_runtime::schema::params_per_module(&model_tensors(spec)).into_iter().map(|(m, n, _)| (m, n)).collect()
}

// ---------------------------------------------------------------------------------------------
// Tables III and IV.

/// Which paper table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Table {
    III,
    IV,
}

impl Table {
    pub fn prefix(&self) -> &'static str {
        match self {
            Table::III => "table3-",
            Table::IV => "table4-",
        }
    }
}

/// The base architecture a table is planned on.
#[derive(Debug, Clone)]
pub enum Base {
    /// Each recipe's own `base_config` (OpenVLA-7B).
    Recipe,
    /// This config file instead.
    Config(PathBuf),
    /// The tiny model's widths with 32 decoder layers (see [`tiny_base_spec`]).
    Tiny,
}

/// The tiny test model's architecture (towers, widths, vocabulary) with the original's 32 decoder
/// layers, so every Table III/IV recipe resolves to the same layer counts as on OpenVLA-7B.
pub fn tiny_base_spec() -> Result<ModelSpec> {
    let mut cfg = crate::tiny::tiny_config(crate::tiny::Variant::Dense)?;
    cfg.text_config.num_hidden_layers = 32;
    Ok(cfg.spec(Path::new("tiny-32-layers/config.json"))?)
}

fn series_of(r: &Recipe) -> Series {
    match (r.depth.is_empty(), r.width.is_none()) {
        (true, true) => Series::Original,
        (false, true) => Series::Depth,
        (true, false) => Series::Width,
        (false, false) => Series::Combined,
    }
}

/// The recipe's stages with every parameter target replaced by what it resolves to on `real` (the
/// layers a depth target removes, the mean ratio a width target needs), so the structure carries over
/// to a base of other widths (the tiny model).
pub fn resolve_targets(spec: &PruneSpec, real: &ModelSpec) -> Result<PruneSpec> {
    let p = plan::plan(real, spec)?;
    let mut out = spec.clone();
    for (st, d) in out.depth.iter_mut().zip(&p.depth) {
        if matches!(st.amount, DepthAmount::TargetParams { .. }) {
            st.amount = DepthAmount::Layers(d.removed);
        }
    }
    if let (Some(w), Some(d)) = (out.width.as_mut(), p.width.as_ref()) {
        if matches!(w.amount, WidthAmount::TargetParams { .. }) {
            w.amount = WidthAmount::Ratio(d.ratio_mean);
        }
    }
    Ok(out)
}

/// Finds the recipes folder: `dir` if given, else `configs/recipes` under the working directory,
/// else the one of the source tree this binary was built from.
pub fn recipes_dir(dir: Option<&Path>) -> Result<PathBuf> {
    if let Some(d) = dir {
        if !d.is_dir() {
            return Err(Error::Usage(format!("--recipes {}: not a directory", d.display())));
        }
        return Ok(d.to_path_buf());
    }
    let cwd = PathBuf::from("configs/recipes");
    if cwd.is_dir() {
        return Ok(cwd);
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/recipes");
    if built.is_dir() {
        return Ok(built);
    }
    Err(Error::Usage("no configs/recipes folder here: run from the repository root or pass --recipes DIR".into()))
}

/// The recipes of `table` in the paper's row order (Table IV starts with the original, Table III's
/// first row), each planned on `base`.
pub fn table_jobs(table: Table, dir: &Path, base: &Base) -> Result<Vec<Job>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|source| Error::Io { path: dir.to_path_buf(), source })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            n.ends_with(".toml") && n.starts_with(table.prefix())
        })
        .collect();
    if table == Table::IV {
        let orig = dir.join("table3-original.toml");
        if orig.exists() {
            files.insert(0, orig);
        }
    }
    if files.is_empty() {
        return Err(Error::Usage(format!("no {}*.toml recipes in {}", table.prefix(), dir.display())));
    }
    let mut recipes: Vec<Recipe> = files.iter().map(|f| Recipe::load(f)).collect::<Result<_>>()?;
    recipes.sort_by_key(|r| (paper::order(table, &r.name), r.name.clone()));
    let tiny = match base {
        Base::Tiny => Some(tiny_base_spec()?),
        _ => None,
    };
    recipes
        .iter()
        .map(|r| {
            let spec = match base {
                Base::Recipe | Base::Config(_) => {
                    let over = if let Base::Config(p) = base { Some(p.as_path()) } else { None };
                    let path = r.base_config_path(over)?;
                    let real = OpenVlaConfig::load(&path)?.spec(&path)?;
                    plan::plan(&real, &r.prune_spec())?.spec().clone()
                }
                Base::Tiny => {
                    let path = r.base_config_path(None)?;
                    let real = OpenVlaConfig::load(&path)?.spec(&path)?;
                    let ps = resolve_targets(&r.prune_spec(), &real)?;
                    plan::plan(tiny.as_ref().unwrap_or(&real), &ps)?.spec().clone()
                }
            };
            let fig = paper::figures(&r.name);
            let label = r
                .paper
                .as_ref()
                .map(|p| p.row.clone())
                .or_else(|| fig.as_ref().map(|f| f.row.to_string()))
                .unwrap_or_else(|| r.name.clone());
            Ok(Job { name: r.name.clone(), label, series: series_of(r), spec, paper: fig, model_dir: None })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reference GEMM that is slow at shapes that are not multiples of 64 (as cuBLAS is at some
    /// pruned widths): 1 ns per 2·m·n·k FLOP, times 50 when unaligned.
    struct SlowUnaligned(Vec<(usize, usize, usize)>);
    impl FloorProbe for SlowUnaligned {
        fn gemm_reference(&self) -> String {
            "test GEMM".into()
        }
        fn copy_reference(&self) -> String {
            "test copy".into()
        }
        fn copy_bandwidth(&mut self) -> vla_runtime::Result<CopyBandwidth> {
            Ok(CopyBandwidth { bytes_per_s: 1e12, bytes: 1 << 20, median_s: 1e-6, reps: 1 })
        }
        fn gemm_seconds(&mut self, m: usize, n: usize, k: usize) -> vla_runtime::Result<f64> {
            self.0.push((m, n, k));
            let t = 2.0 * (m * n * k) as f64 * 1e-9;
            Ok(if n.is_multiple_of(64) && k.is_multiple_of(64) { t } else { 50.0 * t })
        }
    }

    #[test]
    fn floor_gemm_takes_the_padded_shape_where_the_reference_is_slow() {
        let mut probe = SlowUnaligned(Vec::new());
        let mut cache = FloorCache::new(&mut probe);
        // Aligned: one measurement, as is.
        let t = cache.gemm_s(GemmShape { m: 280, n: 4096, k: 4096 }).unwrap();
        assert_eq!(t, 2.0 * (280 * 4096 * 4096usize) as f64 * 1e-9);
        // A pruned width: the padded shape (more work, 50× faster here) bounds it.
        let t = cache.gemm_s(GemmShape { m: 280, n: 7704, k: 4096 }).unwrap();
        assert_eq!(t, 2.0 * (280 * 7744 * 4096usize) as f64 * 1e-9);
        // Cached: no new measurement.
        cache.gemm_s(GemmShape { m: 280, n: 7704, k: 4096 }).unwrap();
        drop(cache);
        assert_eq!(probe.0, vec![(280, 4096, 4096), (280, 7704, 4096), (280, 7744, 4096)]);
    }
}
