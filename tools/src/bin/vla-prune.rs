//! `vla-prune`: the offline DWIP pruning tool.
//!
//! ```text
//! vla-prune plan  --recipe configs/recipes/dwip-dlp30-wp32.toml [--config PATH] [--json]
//! vla-prune apply --model DIR --out DIR [--merge 2+3@0.5 ...] [--drop 2,5] [--layers-keep 0,1,3]
//!                 [--width-ratio 0.3 | --width-target-params 4.3e9] [--round-mlp-to 64] [--json]
//! vla-prune apply --model DIR --out DIR --recipe configs/recipes/NAME.toml
//! ```
//!
//! `apply` is data-free: merges and drops are given explicitly (or, with `--recipe`, the recipe's layer
//! counts with the highest non-protected layers removed), and width groups are chosen by the L2 norm of
//! their weights, a placeholder until the Taylor scores (calibration data + backward) exist.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use serde_json::json;
use vla_runtime::policy::open_checkpoint;
use vla_tools::prune::plan::{
    Allocation, AllocatorKind, Protected, WidthAmount, WidthStage, DEFAULT_TOLERANCE, PAPER_TOKENS,
};
use vla_tools::prune::recipe::{Recipe, DEFAULT_ROUND_MLP_TO};
use vla_tools::prune::surgery::{parse_layer_list, ApplyOptions, DepthOp, WriteOptions};
use vla_tools::prune::{apply, apply_options_from_recipe, plan_json, plan_recipe};
use vla_tools::{Error, Result};

#[derive(Parser)]
#[command(
    name = "vla-prune",
    version,
    about = "DWIP pruning of OpenVLA checkpoints: plans, recipes and checkpoint surgery"
)]
struct Cli {
    /// More logging (or set RUST_LOG).
    #[arg(short, long, global = true)]
    verbose: bool,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
#[allow(clippy::large_enum_variant)]
enum Cmd {
    /// Shapes, parameter counts and FLOPs of a recipe, without data or weights.
    Plan {
        /// Recipe file (configs/recipes/*.toml).
        #[arg(long)]
        recipe: PathBuf,
        /// Base config.json (overrides the recipe's `base_config`).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print one JSON object instead of the markdown table.
        #[arg(long)]
        json: bool,
    },
    /// Data-free checkpoint surgery: merges, drops, and width slicing by L2 importance (placeholder).
    Apply {
        /// Input model directory.
        #[arg(long)]
        model: PathBuf,
        /// Output model directory (written under a temporary name, then renamed).
        #[arg(long)]
        out: PathBuf,
        /// Use a recipe's layer counts and width stage (conflicts with the explicit operations).
        #[arg(long, conflicts_with_all = ["merge", "drop", "layers_keep", "width_ratio", "width_target_params"])]
        recipe: Option<PathBuf>,
        /// Merge two adjacent layers, LOWER+UPPER[@ALPHA] in input layer indices: (1−α)·lower + α·upper,
        /// the upper one removed. Repeatable; applied in order (a merged layer is named by its lowest
        /// source layer).
        #[arg(long)]
        merge: Vec<String>,
        /// α of merges that give none.
        #[arg(long, default_value_t = 0.5)]
        alpha: f64,
        /// Merge only the linear weights; the lower layer keeps its RMSNorm gains (LaCo).
        #[arg(long)]
        no_merge_norms: bool,
        /// Layers to remove (input indices, e.g. "2,5" or "20-28").
        #[arg(long)]
        drop: Option<String>,
        /// Layers to keep (after the merges); every other one is removed.
        #[arg(long)]
        layers_keep: Option<String>,
        /// Protected layers for the depth operations ("0,1,-1" = first two and last; "none").
        #[arg(long, default_value = "0,1,-1")]
        protected: String,
        /// Mean width ratio over the non-protected layers of the depth-pruned model.
        #[arg(long)]
        width_ratio: Option<f64>,
        /// Width to a parameter target instead (bisection on the ratio, within --tolerance).
        #[arg(long, conflicts_with = "width_ratio")]
        width_target_params: Option<f64>,
        #[arg(long, default_value_t = DEFAULT_TOLERANCE)]
        tolerance: f64,
        /// Protected layers of the width stage (positions in the depth-pruned model).
        #[arg(long, default_value = "0,1,-1")]
        width_protected: String,
        /// Kept MLP channels rounded to the nearest multiple (1 = the paper's floor rounding).
        #[arg(long, default_value_t = DEFAULT_ROUND_MLP_TO)]
        round_mlp_to: usize,
        /// Largest shard in bytes (default: one file, or 7 GB shards when the input is sharded).
        #[arg(long)]
        shard_bytes: Option<usize>,
        /// Print one JSON object instead of the markdown report.
        #[arg(long)]
        json: bool,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Plan { recipe, config, json } => {
            let r = Recipe::load(&recipe)?;
            let (p, report, cfg) = plan_recipe(&r, config.as_deref())?;
            if json {
                println!("{}", plan_json(&r, &p, &report, &cfg));
            } else {
                print!("{}", report.markdown());
                if let Some(paper) = &r.paper {
                    println!(
                        "\nPaper (Table {}, {}): {} B; computed: {:.3} B.",
                        paper.table,
                        paper.row,
                        paper.params_b,
                        p.pruned.total_params as f64 / 1e9
                    );
                    if let Some(n) = &paper.note {
                        println!("Note: {n}");
                    }
                }
            }
        }
        Cmd::Apply {
            model,
            out,
            recipe,
            merge,
            alpha,
            no_merge_norms,
            drop,
            layers_keep,
            protected,
            width_ratio,
            width_target_params,
            tolerance,
            width_protected,
            round_mlp_to,
            shard_bytes,
            json,
            quiet,
        } => {
            let (opts, recipe_json, title) = match recipe {
                Some(path) => {
                    let r = Recipe::load(&path)?;
                    let (_, spec, _) = open_checkpoint(&model)?;
                    let mut o = apply_options_from_recipe(&r, &spec)?;
                    if no_merge_norms {
                        o.merge_norms = false;
                    }
                    let mut j = r.to_json();
                    j["mode"] = json!(
                        "data-free rendition: placeholder layer choice (highest non-protected) and L2 width importance"
                    );
                    (o, j, format!("vla-prune apply: {} (recipe {}, data-free)", out.display(), r.name))
                }
                None => {
                    let mut ops = Vec::new();
                    for m in &merge {
                        ops.push(DepthOp::parse_merge(m, alpha)?);
                    }
                    if let Some(d) = &drop {
                        ops.extend(parse_layer_list(d)?.into_iter().map(DepthOp::Drop));
                    }
                    if let Some(k) = &layers_keep {
                        ops.push(DepthOp::Keep(parse_layer_list(k)?));
                    }
                    let amount = match (width_ratio, width_target_params) {
                        (Some(r), _) => Some(WidthAmount::Ratio(r)),
                        (_, Some(t)) => Some(WidthAmount::TargetParams { target: t, tolerance }),
                        _ => None,
                    };
                    if round_mlp_to == 0 {
                        return Err(Error::Usage("--round-mlp-to must be at least 1".into()));
                    }
                    let wprot = Protected::parse(&width_protected)?;
                    let width = amount.map(|amount| WidthStage {
                        amount,
                        allocation: Allocation { kind: AllocatorKind::Uniform, ..Allocation::default() },
                        round_mlp_to,
                        protected: wprot,
                        similarities: None,
                    });
                    let o = ApplyOptions {
                        depth_protected: Protected::parse(&protected)?,
                        ops,
                        merge_norms: !no_merge_norms,
                        width,
                        tokens: PAPER_TOKENS,
                    };
                    let j = json!({
                        "mode": "data-free surgery (vla-prune apply): explicit depth operations, L2 width importance (placeholder)",
                        "merge": merge, "alpha": alpha, "merge_norms": !no_merge_norms, "drop": drop,
                        "layers_keep": layers_keep, "protected": protected, "width_ratio": width_ratio,
                        "width_target_params": width_target_params, "width_protected": width_protected,
                        "round_mlp_to": round_mlp_to,
                    });
                    (o, j, format!("vla-prune apply: {}", out.display()))
                }
            };
            let wopts = WriteOptions { shard_bytes, progress: !quiet && !json, title: Some(title), notes: vec![] };
            let o = apply(&model, &out, &opts, recipe_json, &wopts)?;
            if json {
                println!(
                    "{}",
                    json!({"out": o.out, "total_parameters": o.total_parameters, "decoder_layers": o.decoder_layers, "report": o.report.to_json()})
                );
            } else {
                print!("{}", o.report.markdown());
                println!("\nwrote {}", o.out.display());
            }
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    vla_tools::logging::init(cli.verbose);
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
