//! The offline DWIP pruning tool (`vla-prune`): recipes, planning arithmetic, checkpoint surgery and
//! the report of a pruned model. Algorithms and definitions: `shared/docs/dwip-pruning.md`.
//!
//! * [`plan`]: shapes, parameter counts and FLOPs of a recipe on a base architecture (no data, no
//!   weights).
//! * [`recipe`]: the TOML recipe format (`configs/recipes/*.toml`).
//! * [`surgery`]: merges, drops, renumbering and width slicing of real tensors, and the writer of a
//!   pruned model directory (`dwip` config block, kept-index sidecar, report).
//! * [`report`]: the per-layer table (markdown) of a plan or of a produced model.
//! * [`calib`]: calibration sets (JSONL manifest, deterministic sampling) and action tokenisation.
//! * [`proxy`]: teacher-forced evaluation: h_L at the action positions and the offline proxy metrics.
//! * [`skip`]: the skip-layer study and its PNG heat map.
//! * [`depth`]: DLP and TALP (with the external evaluator protocol).
//! * [`taylor`], [`grad`]: first-order Taylor importance (CPU backward pass) and WP.
//! * [`dwip`]: the combined pipeline (`vla-prune dwip`): depth stages, then WP to a parameter target.
pub mod calib;
pub mod depth;
pub mod dwip;
pub mod grad;
pub mod plan;
pub mod proxy;
pub mod recipe;
pub mod report;
pub mod skip;
pub mod surgery;
pub mod taylor;

/// The progress bar type the long steps take (re-exported so callers need no `indicatif` dependency).
pub use indicatif::ProgressBar;

/// Evaluates `$body` with `$be` bound to the backend `$device` names: the CPU, or a fresh CUDA
/// backend on GPU `N` (in a build without the `cuda` feature, `cuda:N` returns [`no_cuda`]'s error
/// from the enclosing function). `$be` is owned; bodies borrow it or move it.
macro_rules! on_backend {
    ($device:expr, |$be:ident| $body:expr) => {
        match $device {
            vla_runtime::Device::Cpu => {
                let $be = vla_runtime::backend::cpu::Cpu;
                $body
            }
            #[cfg(feature = "cuda")]
            vla_runtime::Device::Cuda(n) => {
                let $be = vla_runtime::backend::cuda::Cuda::new(n)?;
                $body
            }
            #[cfg(not(feature = "cuda"))]
            vla_runtime::Device::Cuda(n) => return Err($crate::prune::no_cuda(n)),
        }
    };
}
pub(crate) use on_backend;

/// The error for `cuda:N` in a build without the `cuda` feature.
#[cfg(not(feature = "cuda"))]
pub(crate) fn no_cuda(n: usize) -> crate::error::Error {
    vla_runtime::Error::Backend {
        backend: "cuda",
        msg: format!("cuda:{n} requested, but vla-tools was built without `--features cuda`"),
    }
    .into()
}

/// Refuses a device this build cannot drive (commands call it before reading any input).
pub fn check_device(device: vla_runtime::Device) -> Result<()> {
    #[cfg(not(feature = "cuda"))]
    if let vla_runtime::Device::Cuda(n) = device {
        return Err(no_cuda(n));
    }
    let _ = device;
    Ok(())
}
use std::path::{Path, PathBuf};

use serde_json::{json, Value};
use vla_runtime::config::{ModelSpec, OpenVlaConfig};
use vla_runtime::policy::open_checkpoint;

use crate::error::Result;
use plan::{Plan, PruneSpec};
use recipe::Recipe;
use report::Report;
use surgery::{ApplyOptions, DepthOp, Outcome, WriteOptions};

/// Notes every plan report carries (what the numbers assume).
fn plan_notes(p: &Plan) -> Vec<String> {
    let mut n = vec![format!(
        "FLOPs: attention + MLP of the decoder layers at {} tokens, 2·T·P_lin + 4·T²·head_dim·heads per layer \
         (OpenVLA-7B: 1.666 T; the paper's Table III prints 1.39 T with an unstated method, so compare ratios).",
        p.pruned.tokens
    )];
    if !p.depth.is_empty() {
        n.push(
            "Which layers a depth stage removes is decided by its method on data; the plan assumes the highest \
             non-protected layers (counts do not depend on it for equal-width layers)."
                .into(),
        );
    }
    if p.width.as_ref().is_some_and(|w| w.allocator_fallback_uniform) {
        n.push(
            "Width: the softmax allocator needs per-layer similarities (data); the plan uses uniform ratios, so \
             per-layer widths (and the total, by rounding) can differ slightly in a real run."
                .into(),
        );
    }
    n
}

/// The plan of a recipe on its base config (or `config`): the plan, its report, the config used.
pub fn plan_recipe(recipe: &Recipe, config: Option<&Path>) -> Result<(Plan, Report, PathBuf)> {
    let path = recipe.base_config_path(config)?;
    let spec = OpenVlaConfig::load(&path)?.spec(&path)?;
    let p = plan::plan(&spec, &recipe.prune_spec())?;
    let title = format!("vla-prune plan: {}", recipe.name);
    let report = Report::from_plan(title, path.display().to_string(), &p, plan_notes(&p));
    Ok((p, report, path))
}

/// JSON of a plan: the recipe, the base config, the decisions, the report, and the paper's number.
pub fn plan_json(recipe: &Recipe, p: &Plan, report: &Report, config: &Path) -> Value {
    json!({
        "recipe": recipe.to_json(),
        "base_config": config.display().to_string(),
        "total_parameters": p.pruned.total_params,
        "decoder_layers": p.pruned.decoder_layers,
        "reduction": p.reduction(),
        "paper_params_b": recipe.paper.as_ref().map(|r| r.params_b),
        "computed_params_b": (p.pruned.total_params as f64 / 1e8).round() / 10.0,
        "depth": p.depth,
        "width": p.width,
        "report": report.to_json(),
    })
}

/// The data-free rendition of a recipe on a model of architecture `spec`: the recipe's shapes, with the
/// depth stages removing the layers the plan assumes (highest non-protected first) and the width stage
/// choosing groups by L2 norm (placeholder importance). Its parameter count equals the plan's.
pub fn apply_options_from_recipe(recipe: &Recipe, spec: &ModelSpec) -> Result<ApplyOptions> {
    let ps = recipe.prune_spec();
    let p = plan::plan(spec, &PruneSpec { depth: ps.depth.clone(), width: None, tokens: ps.tokens })?;
    let ops = p.depth.iter().flat_map(|d| d.removed_layers.iter().map(|&l| DepthOp::Drop(l))).collect();
    let merge_norms = recipe.depth.iter().find_map(|d| d.merge_norms).unwrap_or(true);
    // Without similarities the softmax allocator falls back to uniform ratios, exactly as in the plan.
    let width = ps.width;
    // Protection was enforced by the plan (stage by stage); the drops name base layers.
    Ok(ApplyOptions { depth_protected: plan::Protected::none(), ops, merge_norms, width, tokens: ps.tokens })
}

/// Runs a data-free surgery (`opts`) on the model directory `input` and writes the result to `out`.
pub fn apply(input: &Path, out: &Path, opts: &ApplyOptions, recipe: Value, wopts: &WriteOptions) -> Result<Outcome> {
    let (_, spec, ck) = open_checkpoint(input)?;
    let (sp, decisions) = surgery::plan_surgery(&ck, &spec, opts)?;
    drop(ck);
    surgery::write_pruned(input, out, &sp, recipe, decisions, wopts)
}
