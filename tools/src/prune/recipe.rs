//! Pruning recipes: TOML files (`configs/recipes/*.toml`) that say what to prune and how much.
//!
//! ```toml
//! name = "dlp30-wp32"                    # defaults to the file name
//! description = "DWIP: DLP 30 % then WP 32 % (Table IV)"
//! base_config = "../openvla-7b.json"     # relative to this file; `--config` overrides it
//! flops_tokens = 128                     # sequence length of the FLOP counts (default 128)
//!
//! [paper]                                # optional: the paper row this recipe reproduces
//! table = "IV"
//! row = "DLP (30%) + WP (32%)"
//! params_b = 4.3                         # as printed in the paper, billions
//! note = "..."
//!
//! [[depth]]                              # zero or more depth stages, run in order
//! method = "dlp"                         # "dlp" | "talp" | "drop"
//! ratio = 0.30                           # k = ceil(ratio · L0) layers, L0 = the base model's layers
//! # layers = 6                           # ... or a layer count
//! # target_params = 4.3e9                # ... or the fewest layers that reach the target
//! # tolerance = 0.005                    # of target_params (default 0.5 %)
//! protected = [0, 1, -1]                 # positions in the model at this stage; negative = from the end
//! label = "DLP (30%)"                    # optional, for reports
//! tau = 0.90                             # dlp: acceptance threshold on the mean final-hidden cosine
//! alpha = 0.5                            # dlp: W[l-1] + alpha·(W[l] − W[l-1])
//! merge_norms = true                     # dlp: merge the two RMSNorm gains too (false: LaCo)
//! hidden_positions = "action"            # dlp: "action" | "all" | "last"
//! # fallback_best = false                # dlp: a pass that accepts nothing applies its best candidate
//! # metric = "proxy"                     # talp: "proxy" | "external"
//! # variant = "static"                   # talp: "static" | "iterative"
//! # evaluator = "cmd ..."                # talp: external evaluator command (metric = "external")
//!
//! [width]                                # optional: one width stage, after the depth stages
//! method = "wp"
//! ratio = 0.32                           # mean ratio over the non-protected layers
//! # target_params = 4.3e9                # ... or the smallest ratio that reaches the target
//! # tolerance = 0.005
//! protected = [0, 1, -1]
//! allocator = "softmax"                  # "softmax" (SlimLLM, needs data) | "uniform"
//! beta = 10.0                            # softmax temperature
//! r_max = 0.9                            # per-layer cap (water-filling)
//! round_mlp_to = 64                      # kept MLP channels: nearest multiple (1 = the paper's floor)
//! importance = "param_first"             # "param_first" | "vectorize" | "param_second" | "param_mix"
//! reduction = "sum"                      # "sum" | "mean" | "max" | "prod"
//! iterative_steps = 1
//!
//! [calibration]
//! n = 30
//! seed = 0
//! suite = "libero_10"                    # optional
//! manifest = "data/libero_10.jsonl"      # optional, relative to this file
//! ```
//!
//! Unknown keys are errors (typos do not pass silently); every error names the file and the field.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::prune::plan::{
    Allocation, AllocatorKind, DepthAmount, DepthMethod, DepthStage, Protected, PruneSpec, WidthAmount, WidthStage,
    DEFAULT_TOLERANCE, PAPER_TOKENS,
};

/// A parsed recipe file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    #[serde(default)]
    pub name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_config: Option<PathBuf>,
    #[serde(default = "d_tokens")]
    pub flops_tokens: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paper: Option<PaperRow>,
    #[serde(default)]
    pub depth: Vec<DepthRecipe>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<WidthRecipe>,
    #[serde(default)]
    pub calibration: CalibrationRecipe,
    /// The file it was read from (not part of the TOML).
    #[serde(skip)]
    pub path: PathBuf,
}

fn d_tokens() -> usize {
    PAPER_TOKENS
}

/// The paper's table row a recipe reproduces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperRow {
    pub table: String,
    pub row: String,
    /// Parameters as printed, in billions.
    pub params_b: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// One depth stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthRecipe {
    pub method: DepthMethod,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ratio: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layers: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_params: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance: Option<f64>,
    #[serde(default)]
    pub protected: Protected,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    // DLP
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tau: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub merge_norms: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hidden_positions: Option<HiddenPositions>,
    /// dlp: when a whole top-down pass accepts nothing, apply its best candidate (§4.4's fallback).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fallback_best: Option<bool>,
    // TALP
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metric: Option<TalpMetric>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variant: Option<TalpVariant>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evaluator: Option<String>,
}

/// Which positions' final hidden states DLP compares (§2.6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HiddenPositions {
    Action,
    All,
    Last,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TalpMetric {
    Proxy,
    External,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TalpVariant {
    Static,
    Iterative,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WidthMethod {
    Wp,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Importance {
    ParamFirst,
    Vectorize,
    ParamSecond,
    ParamMix,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reduction {
    Sum,
    Mean,
    Max,
    Prod,
}

/// The width stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WidthRecipe {
    #[serde(default = "d_wp")]
    pub method: WidthMethod,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ratio: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_params: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance: Option<f64>,
    #[serde(default)]
    pub protected: Protected,
    #[serde(default = "d_alloc")]
    pub allocator: AllocatorKind,
    #[serde(default = "d_beta")]
    pub beta: f64,
    #[serde(default = "d_rmax")]
    pub r_max: f64,
    /// Kept MLP channels rounded to the nearest multiple (1 = LLM-Pruner's floor, the paper's rounding).
    #[serde(default = "d_round")]
    pub round_mlp_to: usize,
    #[serde(default = "d_importance")]
    pub importance: Importance,
    #[serde(default = "d_reduction")]
    pub reduction: Reduction,
    #[serde(default = "d_steps")]
    pub iterative_steps: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
}

fn d_wp() -> WidthMethod {
    WidthMethod::Wp
}
fn d_alloc() -> AllocatorKind {
    AllocatorKind::Softmax
}
fn d_beta() -> f64 {
    10.0
}
fn d_rmax() -> f64 {
    0.9
}
/// New recipes round MLP widths to the kernels' friendly multiple.
pub const DEFAULT_ROUND_MLP_TO: usize = 64;
fn d_round() -> usize {
    DEFAULT_ROUND_MLP_TO
}
fn d_importance() -> Importance {
    Importance::ParamFirst
}
fn d_reduction() -> Reduction {
    Reduction::Sum
}
fn d_steps() -> usize {
    1
}

/// The calibration set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationRecipe {
    #[serde(default = "d_n")]
    pub n: usize,
    #[serde(default)]
    pub seed: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub suite: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub manifest: Option<PathBuf>,
}

fn d_n() -> usize {
    30
}

impl Default for CalibrationRecipe {
    fn default() -> Self {
        CalibrationRecipe { n: d_n(), seed: 0, suite: None, manifest: None }
    }
}

impl Recipe {
    /// Reads, parses and validates a recipe file.
    pub fn load(path: &Path) -> Result<Recipe> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.into(), source })?;
        Self::parse(&text, path)
    }

    /// Parses and validates recipe text; `path` names the file in errors and anchors relative paths.
    pub fn parse(text: &str, path: &Path) -> Result<Recipe> {
        let mut r: Recipe = toml::from_str(text).map_err(|e| {
            let mut msg = e.to_string();
            if msg.contains("invalid type: map, expected a sequence") && text.contains("[depth]") {
                msg += "\n(depth stages are an array of tables: write `[[depth]]`, not `[depth]`)";
            }
            Error::Usage(format!("{}: {}", path.display(), msg.trim_end()))
        })?;
        r.path = path.to_path_buf();
        if r.name.is_empty() {
            r.name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        }
        r.validate()?;
        Ok(r)
    }

    fn err(&self, field: &str, msg: impl std::fmt::Display) -> Error {
        Error::Usage(format!("{}: `{field}`: {msg}", self.path.display()))
    }

    fn validate(&self) -> Result<()> {
        if self.flops_tokens == 0 {
            return Err(self.err("flops_tokens", "must be positive"));
        }
        let check_target = |field: String, t: Option<f64>, tol: Option<f64>| -> Result<()> {
            if let Some(t) = t {
                if !(t.is_finite() && t > 0.0) {
                    return Err(
                        self.err(&format!("{field}.target_params"), format!("must be a positive number, got {t}"))
                    );
                }
            }
            if let Some(tol) = tol {
                if t.is_none() {
                    return Err(self.err(&format!("{field}.tolerance"), "only applies with `target_params`"));
                }
                if !(0.0..0.5).contains(&tol) {
                    return Err(self.err(&format!("{field}.tolerance"), format!("must be in [0, 0.5), got {tol}")));
                }
            }
            Ok(())
        };
        for (i, d) in self.depth.iter().enumerate() {
            let f = format!("depth[{i}]");
            let n = [d.ratio.is_some(), d.layers.is_some(), d.target_params.is_some()].iter().filter(|x| **x).count();
            if n != 1 {
                return Err(self.err(&f, "give exactly one of `ratio`, `layers`, `target_params`"));
            }
            if let Some(r) = d.ratio {
                if !(0.0..1.0).contains(&r) {
                    return Err(self.err(&format!("{f}.ratio"), format!("must be in [0, 1), got {r}")));
                }
            }
            check_target(f.clone(), d.target_params, d.tolerance)?;
            if d.method != DepthMethod::Dlp {
                for (k, set) in [
                    ("tau", d.tau.is_some()),
                    ("alpha", d.alpha.is_some()),
                    ("merge_norms", d.merge_norms.is_some()),
                    ("hidden_positions", d.hidden_positions.is_some()),
                    ("fallback_best", d.fallback_best.is_some()),
                ] {
                    if set {
                        return Err(self
                            .err(&format!("{f}.{k}"), format!("only applies to method \"dlp\", not {:?}", d.method)));
                    }
                }
            }
            if d.method != DepthMethod::Talp {
                for (k, set) in [
                    ("metric", d.metric.is_some()),
                    ("variant", d.variant.is_some()),
                    ("evaluator", d.evaluator.is_some()),
                ] {
                    if set {
                        return Err(self
                            .err(&format!("{f}.{k}"), format!("only applies to method \"talp\", not {:?}", d.method)));
                    }
                }
            }
            if let Some(a) = d.alpha {
                if !(0.0..=1.0).contains(&a) {
                    return Err(self.err(&format!("{f}.alpha"), format!("must be in [0, 1], got {a}")));
                }
            }
            if let Some(t) = d.tau {
                if !(-1.0..=1.0).contains(&t) {
                    return Err(
                        self.err(&format!("{f}.tau"), format!("a cosine threshold must be in [-1, 1], got {t}"))
                    );
                }
            }
            if d.metric == Some(TalpMetric::External) && d.evaluator.is_none() {
                return Err(self.err(&format!("{f}.evaluator"), "metric \"external\" needs an evaluator command"));
            }
        }
        if let Some(w) = &self.width {
            let n = [w.ratio.is_some(), w.target_params.is_some()].iter().filter(|x| **x).count();
            if n != 1 {
                return Err(self.err("width", "give exactly one of `ratio`, `target_params`"));
            }
            if let Some(r) = w.ratio {
                if !(0.0..1.0).contains(&r) {
                    return Err(self.err("width.ratio", format!("must be in [0, 1), got {r}")));
                }
                if w.allocator == AllocatorKind::Softmax && r > w.r_max {
                    return Err(self.err("width.ratio", format!("{r} is above `r_max` {}", w.r_max)));
                }
            }
            check_target("width".into(), w.target_params, w.tolerance)?;
            if !(w.r_max > 0.0 && w.r_max < 1.0) {
                return Err(self.err("width.r_max", format!("must be in (0, 1), got {}", w.r_max)));
            }
            if !w.beta.is_finite() || w.beta < 0.0 {
                return Err(self.err("width.beta", format!("must be a non-negative number, got {}", w.beta)));
            }
            if w.round_mlp_to == 0 {
                return Err(self.err("width.round_mlp_to", "must be at least 1 (1 = no rounding)"));
            }
            if w.iterative_steps == 0 {
                return Err(self.err("width.iterative_steps", "must be at least 1"));
            }
        }
        if self.calibration.n == 0 {
            return Err(self.err("calibration.n", "must be at least 1"));
        }
        Ok(())
    }

    /// The base config: `override_path` if given, else `base_config` relative to the recipe's folder.
    pub fn base_config_path(&self, override_path: Option<&Path>) -> Result<PathBuf> {
        if let Some(p) = override_path {
            return Ok(p.to_path_buf());
        }
        let b = self.base_config.as_ref().ok_or_else(|| {
            self.err("base_config", "missing: name the base model's config.json in the recipe or pass --config")
        })?;
        Ok(normalize(&self.path.parent().map(|d| d.join(b)).unwrap_or_else(|| b.clone())))
    }

    /// The planning view of the recipe.
    pub fn prune_spec(&self) -> PruneSpec {
        let depth = self
            .depth
            .iter()
            .map(|d| DepthStage {
                method: d.method,
                amount: match (d.ratio, d.layers, d.target_params) {
                    (Some(r), _, _) => DepthAmount::Ratio(r),
                    (_, Some(n), _) => DepthAmount::Layers(n),
                    (_, _, t) => DepthAmount::TargetParams {
                        target: t.unwrap_or(0.0),
                        tolerance: d.tolerance.unwrap_or(DEFAULT_TOLERANCE),
                    },
                },
                protected: d.protected.clone(),
            })
            .collect();
        let width = self.width.as_ref().map(|w| WidthStage {
            amount: match w.ratio {
                Some(r) => WidthAmount::Ratio(r),
                None => WidthAmount::TargetParams {
                    target: w.target_params.unwrap_or(0.0),
                    tolerance: w.tolerance.unwrap_or(DEFAULT_TOLERANCE),
                },
            },
            allocation: Allocation { kind: w.allocator, beta: w.beta, r_max: w.r_max },
            round_mlp_to: w.round_mlp_to,
            protected: w.protected.clone(),
            similarities: None,
        });
        PruneSpec { depth, width, tokens: self.flops_tokens }
    }

    /// The recipe as JSON, with the DLP/TALP defaults filled in (for the `dwip` block and reports).
    pub fn to_json(&self) -> serde_json::Value {
        let mut r = self.clone();
        for d in &mut r.depth {
            if d.method == DepthMethod::Dlp {
                d.tau.get_or_insert(0.90);
                d.alpha.get_or_insert(0.5);
                d.merge_norms.get_or_insert(true);
                d.hidden_positions.get_or_insert(HiddenPositions::Action);
                d.fallback_best.get_or_insert(false);
            }
            if d.method == DepthMethod::Talp {
                d.metric.get_or_insert(TalpMetric::Proxy);
                d.variant.get_or_insert(TalpVariant::Static);
            }
        }
        let mut v = serde_json::to_value(&r).unwrap_or_default();
        v["file"] = serde_json::json!(self.path.display().to_string());
        v
    }
}

/// Removes `x/..` pairs lexically (`configs/recipes/../openvla-7b.json` → `configs/openvla-7b.json`).
fn normalize(p: &Path) -> PathBuf {
    use std::path::Component;
    let mut out: Vec<Component> = Vec::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir if matches!(out.last(), Some(Component::Normal(_))) => {
                out.pop();
            }
            c => out.push(c),
        }
    }
    out.iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Recipe> {
        Recipe::parse(s, Path::new("configs/recipes/x.toml"))
    }

    #[test]
    fn minimal_recipe_takes_defaults() {
        let r = parse("[[depth]]\nmethod = \"dlp\"\nratio = 0.3\n[width]\nratio = 0.32\n").unwrap();
        assert_eq!(r.name, "x");
        assert_eq!(r.depth[0].protected, Protected::paper());
        let w = r.width.as_ref().unwrap();
        assert_eq!((w.round_mlp_to, w.allocator, w.iterative_steps), (64, AllocatorKind::Softmax, 1));
        assert_eq!(r.calibration.n, 30);
        let j = r.to_json();
        assert_eq!(j["depth"][0]["tau"], 0.9);
        assert_eq!(j["depth"][0]["alpha"], 0.5);
    }

    #[test]
    fn errors_name_the_file_and_the_field() {
        let e = parse("[[depth]]\nmethod = \"dlp\"\nratoi = 0.3\n").unwrap_err().to_string();
        assert!(e.contains("configs/recipes/x.toml") && e.contains("ratoi"), "{e}");
        let e = parse("[[depth]]\nmethod = \"dlp\"\nratio = 1.3\n").unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("depth[0].ratio"), "{e}");
        let e = parse("[[depth]]\nmethod = \"talp\"\nratio = 0.3\ntau = 0.9\n").unwrap_err().to_string();
        assert!(e.contains("depth[0].tau"), "{e}");
        let e = parse("[[depth]]\nmethod = \"merge\"\nratio = 0.3\n").unwrap_err().to_string();
        assert!(e.contains("merge") && e.contains("x.toml"), "{e}");
        let e = parse("[depth]\nmethod = \"dlp\"\nratio = 0.3\n").unwrap_err().to_string();
        assert!(e.contains("[[depth]]"), "{e}");
        let e = parse("[width]\nratio = 0.3\ntarget_params = 4.3e9\n").unwrap_err().to_string();
        assert!(e.contains("`width`"), "{e}");
        let e = parse("[width]\nratio = 0.3\nround_mlp_to = 0\n").unwrap_err().to_string();
        assert!(e.contains("width.round_mlp_to"), "{e}");
        let e = parse("[width]\nratio = 0.3\n").unwrap().base_config_path(None).unwrap_err().to_string();
        assert!(e.contains("base_config") && e.contains("--config"), "{e}");
    }

    #[test]
    fn base_config_is_relative_to_the_recipe() {
        let r = Recipe::parse("base_config = \"../openvla-7b.json\"\n", Path::new("configs/recipes/a.toml")).unwrap();
        assert_eq!(r.base_config_path(None).unwrap(), Path::new("configs/openvla-7b.json"));
        assert_eq!(r.base_config_path(Some(Path::new("m/config.json"))).unwrap(), Path::new("m/config.json"));
    }
}
