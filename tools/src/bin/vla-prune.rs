//! `vla-prune`: the offline DWIP pruning tool.
//!
//! ```text
//! vla-prune plan  --recipe configs/recipes/dwip-dlp30-wp32.toml [--config PATH] [--json]
//! vla-prune apply --model DIR --out DIR [--merge 2+3@0.5 ...] [--drop 2,5] [--layers-keep 0,1,3]
//!                 [--width-ratio 0.3 | --width-target-params 4.3e9] [--round-mlp-to 64] [--json]
//! vla-prune apply --model DIR --out DIR --recipe configs/recipes/NAME.toml
//! vla-prune calib --manifest frames.jsonl --out calib.json [-n 30] [--heldout 500] [--seed 0]
//! vla-prune calib --libero-hdf5 DEMO.hdf5|DIR ... --out calib.json [-n 30] [--seed 0] [--keep-noops]  (feature hdf5)
//! vla-prune skip-layers --model DIR --calib calib.json --out-json skip.json --png skip.png
//! vla-prune dlp  --model DIR --calib calib.json --out DIR [--ratio 0.3 | --remove K] [--tau 0.9] [--alpha 0.5]
//! vla-prune talp --model DIR --calib calib.json --out DIR [--ratio 0.3 | --remove K]
//!                [--evaluator 'CMD' [--evaluator-input mask|checkpoint]] [--iterative]
//! vla-prune wp   --model DIR --calib calib.json --out DIR --ratio 0.3 [--round-mlp-to 64]
//! vla-prune dwip --recipe configs/recipes/NAME.toml --model DIR --calib calib.json --out DIR [--device cuda] [--fallback-best] [--json]
//! ```
//!
//! `dwip` is the whole pipeline of a recipe (`vla_tools::prune::dwip`): its depth stages (DLP / TALP, each
//! capped by the parameter target), then WP with the mean ratio solved for the target, one output model.
//!
//! `calib`, `skip-layers`, `dlp` and `talp` run the model on the CPU backend (teacher forcing, spec §2);
//! the external evaluator protocol of `talp` is documented in `vla_tools::prune::depth`.
//!
//! `apply` is data-free: merges and drops are given explicitly (or, with `--recipe`, the recipe's layer
//! counts with the highest non-protected layers removed), and width groups are chosen by the L2 norm of
//! their weights, a placeholder until the Taylor scores (calibration data + backward) exist.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use std::time::Instant;
use vla_runtime::model::teacher::Positions;
use vla_runtime::policy::open_checkpoint;
use vla_tools::prune::calib::{self, CalibSet};
use vla_tools::prune::depth::{
    self, DepthTarget, DlpOptions, EvalInput, ExternalMetric, ProxyMetric, TalpOptions, TaskMetric,
};
use vla_tools::prune::dwip;
use vla_tools::prune::plan::{
    Allocation, AllocatorKind, DepthMethod, Protected, WidthAmount, WidthStage, DEFAULT_TOLERANCE, PAPER_TOKENS,
};
use vla_tools::prune::proxy;
use vla_tools::prune::recipe::{Recipe, DEFAULT_ROUND_MLP_TO};
use vla_tools::prune::skip;
use vla_tools::prune::surgery::DepthEdit;
use vla_tools::prune::surgery::{parse_layer_list, ApplyOptions, DepthOp, WriteOptions};
use vla_tools::prune::taylor::{width_prune, CalibSample, WpOptions};
use vla_tools::prune::{apply, apply_options_from_recipe, plan_json, plan_recipe};
use vla_tools::{Error, Result};

#[derive(Parser)]
#[command(
    name = "vla-prune",
    version,
    about = "DWIP pruning of OpenVLA checkpoints: plans, recipes, checkpoint surgery, calibration, skip-layer study, DLP, TALP, WP and the combined pipeline"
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
    /// Calibration set from demonstrations: N frames (and disjoint held-out frames) with a fixed seed.
    Calib {
        /// JSONL manifest: {"image", "instruction", "action": [7], "task"?, "episode"?, "t"?} per line.
        #[arg(long)]
        manifest: Option<PathBuf>,
        /// LIBERO HDF5 demonstration files (robomimic layout) or folders of them; needs a build with
        /// `--features hdf5`. The chosen frames are written as PNG into `<out stem>.frames/`; implies
        /// --libero-image and the raw-gripper conversion.
        #[arg(long, visible_alias = "hdf5", num_args = 1..)]
        libero_hdf5: Vec<PathBuf>,
        /// With --libero-hdf5: keep the no-op steps (default: dropped like OpenVLA's `*_no_noops` sets).
        #[arg(long)]
        keep_noops: bool,
        /// Calibration file to write (JSON).
        #[arg(long)]
        out: PathBuf,
        #[arg(short, long, default_value_t = calib::DEFAULT_N)]
        n: usize,
        /// Held-out frames for the proxy metric (disjoint from the N).
        #[arg(long, default_value_t = calib::DEFAULT_HELDOUT)]
        heldout: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The manifest's gripper is raw LIBERO (−1 open … +1 close): clip to [0, 1] and flip.
        #[arg(long)]
        libero_gripper: bool,
        /// Apply LIBERO's eval-time image transform (center crop 0.9 area) before preprocessing.
        #[arg(long)]
        libero_image: bool,
        /// Dataset statistics key for the action tokens (default: the model's only one).
        #[arg(long)]
        unnorm_key: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Skip each decoder layer alone: proxy metric change and final hidden state cosine (Fig. 2).
    SkipLayers {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        calib: PathBuf,
        /// JSON result file.
        #[arg(long)]
        out_json: Option<PathBuf>,
        /// PNG heat map (layers × tasks).
        #[arg(long)]
        png: Option<PathBuf>,
        /// Use the calibration frames instead of the held-out ones.
        #[arg(long)]
        use_calib: bool,
        /// Where the teacher-forced passes run: cpu or cuda[:N] (`cuda` needs `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        quiet: bool,
    },
    /// Dynamic layer pruning: top-down merges of adjacent layers accepted when mean cos(h_L) ≥ τ.
    Dlp {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        calib: PathBuf,
        /// Output model directory.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0.9)]
        tau: f64,
        #[arg(long, default_value_t = 0.5)]
        alpha: f64,
        /// Depth ratio: ceil(ratio · layers) merges.
        #[arg(long, default_value_t = 0.3)]
        ratio: f64,
        /// Number of merges (overrides --ratio).
        #[arg(long)]
        remove: Option<usize>,
        #[arg(long, default_value = "0,1,-1")]
        protected: String,
        #[arg(long)]
        no_merge_norms: bool,
        /// h_L positions: action (the 7 deciding positions) or last.
        #[arg(long, default_value = "action")]
        positions: String,
        /// When a pass accepts nothing, apply its best candidate instead of stopping.
        #[arg(long)]
        fallback_best: bool,
        /// Where the candidate passes run: cpu or cuda[:N] (`cuda` needs a build with `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        quiet: bool,
    },
    /// Width pruning: Taylor importance of heads and MLP channels from the calibration set's action
    /// cross-entropy (gradients on --device), per-layer ratios from input/output similarity.
    Wp {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        calib: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Mean width ratio over the prunable layers.
        #[arg(long)]
        ratio: f64,
        /// MLP widths are rounded to a multiple of this (1 = the paper's floor rounding).
        #[arg(long, default_value_t = DEFAULT_ROUND_MLP_TO)]
        round_mlp_to: usize,
        #[arg(long, default_value = "0,1,-1")]
        protected: String,
        /// Pruning steps: each re-scores the surviving groups and prunes to ratio·t/steps (1 = one shot).
        #[arg(long, default_value_t = 1)]
        steps: usize,
        /// Where the forward and backward passes run: cpu or cuda[:N] (`cuda` needs a build with
        /// `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        quiet: bool,
    },
    /// Task-driven layer pruning: removes the layers whose removal hurts the metric least.
    Talp {
        #[arg(long)]
        model: PathBuf,
        /// Calibration file (held-out frames for the built-in proxy).
        #[arg(long)]
        calib: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0.3)]
        ratio: f64,
        #[arg(long)]
        remove: Option<usize>,
        #[arg(long, default_value = "0,1,-1")]
        protected: String,
        /// External evaluator command (sh -c): JSON request on stdin, {"success_rate": x} on stdout.
        #[arg(long)]
        evaluator: Option<String>,
        /// What the evaluator receives: mask (layer mask + base model) or checkpoint (a pruned temp dir).
        #[arg(long, default_value = "mask")]
        evaluator_input: String,
        /// Re-score the remaining layers after each removal.
        #[arg(long)]
        iterative: bool,
        /// Where the built-in proxy's passes run: cpu or cuda[:N] (`cuda` needs `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        quiet: bool,
    },
    /// The DWIP pipeline of a recipe: depth stages (DLP/TALP), then Taylor WP with the width ratio
    /// solved for the recipe's parameter target; one output model with the whole record.
    Dwip {
        /// Recipe file (configs/recipes/*.toml).
        #[arg(long)]
        recipe: PathBuf,
        #[arg(long)]
        model: PathBuf,
        /// Calibration file (`vla-prune calib`).
        #[arg(long)]
        calib: PathBuf,
        /// Output model directory (written under a temporary name, then renamed).
        #[arg(long)]
        out: PathBuf,
        /// Largest shard in bytes (default: one file, or 7 GB shards when the input is sharded).
        #[arg(long)]
        shard_bytes: Option<usize>,
        /// Where the passes run (DLP's candidates, TALP's proxy, WP's forward and backward): cpu or
        /// cuda[:N] (`cuda` needs a build with `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Every DLP stage applies a pass's best candidate when none reaches τ (the recipe's
        /// `fallback_best = true`): for weights without the trained model's redundant layers, such
        /// as `vla-tools make-synthetic` checkpoints, where no merge keeps the cosine above τ.
        #[arg(long)]
        fallback_best: bool,
        /// Print one JSON summary on stdout instead of the report.
        #[arg(long)]
        json: bool,
        #[arg(long)]
        quiet: bool,
    },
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

fn bar(quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(0);
    b.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b
}

fn target(remove: Option<usize>, ratio: f64) -> DepthTarget {
    remove.map_or(DepthTarget::Ratio(ratio), DepthTarget::Remove)
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Calib {
            manifest,
            libero_hdf5,
            keep_noops,
            out,
            n,
            heldout,
            seed,
            libero_gripper,
            libero_image,
            unnorm_key,
            json,
        } => {
            let (mut c, frames_total) = match (manifest, libero_hdf5.is_empty()) {
                (Some(m), true) => {
                    let f = calib::read_manifest(&m, libero_gripper)?;
                    let src = json!({"kind": "jsonl", "path": m.display().to_string(), "frames_total": f.len()});
                    let mut c = calib::build(&f, n, heldout, seed, src)?;
                    c.libero_image = libero_image;
                    (c, f.len())
                }
                (None, false) => {
                    // Raw LIBERO: gripper conversion and the eval image transform are implied.
                    let opts = calib::LiberoOptions { skip_noops: !keep_noops };
                    calib::libero_calib(&libero_hdf5, &opts, n, heldout, seed, &out)?
                }
                _ => return Err(Error::Usage("give exactly one of --manifest and --libero-hdf5".into())),
            };
            c.unnorm_key = unnorm_key;
            c.save(&out)?;
            let summary = json!({
                "out": out.display().to_string(), "seed": seed, "n": c.samples.len(), "heldout": c.heldout.len(),
                "frames_total": frames_total, "samples": c.samples.iter().map(|f| f.id).collect::<Vec<_>>(),
                "tasks": calib::tasks_of(&c.samples).len(),
            });
            if json {
                println!("{summary}");
            } else {
                println!(
                    "calibration: {} frames (+{} held out) of {} sampled with seed {seed} → {}\nmanifest lines: {:?}",
                    c.samples.len(),
                    c.heldout.len(),
                    frames_total,
                    out.display(),
                    c.samples.iter().map(|f| f.id).collect::<Vec<_>>()
                );
            }
        }
        Cmd::SkipLayers { model, calib: cpath, out_json, png, use_calib, device, json, quiet } => {
            let device: vla_runtime::Device = device.parse()?;
            vla_tools::prune::check_device(device)?;
            let c = CalibSet::load(&cpath)?;
            let (frames, heldout) = if use_calib { (&c.samples[..], false) } else { c.eval_frames() };
            let t0 = Instant::now();
            let prep = proxy::prepare(&model, &c, frames)?;
            let mut ev = proxy::evaluator_on(device, &model, &c, &prep, Positions::Action(7))?;
            let study = skip::skip_study(ev.as_mut(), &prep, heldout, &bar(quiet || json))?;
            let mut v = serde_json::to_value(&study).map_err(|e| Error::Usage(e.to_string()))?;
            v["model"] = json!(model.display().to_string());
            v["calib"] = json!(cpath.display().to_string());
            v["metric"] = json!("teacher-forced proxy (spec §5.3): score = ΔL1_arm + ΔL1_gripper (normalised space), Δacc; hidden_cos = mean cos(h_L) at the 7 action positions vs the unpruned model");
            if let Some(p) = &png {
                skip::write_heatmap(&study, p, &format!("skip-layers: {} ({} frames)", model.display(), study.frames))?;
                v["png"] = json!(p.display().to_string());
            }
            v["seconds"] = json!(t0.elapsed().as_secs_f64());
            if let Some(o) = &out_json {
                vla_tools::writer::write_json(o, &v)?;
            }
            if json {
                println!("{v}");
            } else {
                println!(
                    "baseline: acc {:.3}, L1 arm {:.4}, L1 gripper {:.4} ({} frames{})",
                    study.baseline.acc,
                    study.baseline.l1_arm,
                    study.baseline.l1_gripper,
                    study.frames,
                    if heldout { ", held out" } else { ", calibration set" }
                );
                println!("| layer | Δacc | ΔL1 arm | ΔL1 grip | score | cos h_L |\n|---|---|---|---|---|---|");
                for r in &study.layers {
                    println!(
                        "| {}{} | {:+.3} | {:+.4} | {:+.4} | {:+.4} | {:.5} |",
                        r.layer,
                        if r.protected_by_default { "*" } else { "" },
                        r.delta_acc,
                        r.delta_l1_arm,
                        r.delta_l1_gripper,
                        r.score,
                        r.hidden_cos
                    );
                }
            }
        }
        Cmd::Dlp {
            model,
            calib: cpath,
            out,
            tau,
            alpha,
            ratio,
            remove,
            protected,
            no_merge_norms,
            positions,
            fallback_best,
            device,
            json,
            quiet,
        } => {
            let device: vla_runtime::Device = device.parse()?;
            vla_tools::prune::check_device(device)?;
            let c = CalibSet::load(&cpath)?;
            let t0 = Instant::now();
            let prep = proxy::prepare(&model, &c, &c.samples)?;
            let (_, spec, _) = open_checkpoint(&model)?;
            let n = spec.llm.layers.len();
            let o = DlpOptions {
                tau,
                alpha,
                target: target(remove, ratio),
                protected: Protected::parse(&protected)?.resolve(n)?,
                merge_norms: !no_merge_norms,
                positions: proxy::parse_positions(&positions)?,
                fallback_best,
            };
            let r = depth::dlp_on_device(device, &model, &prep, &o, &bar(quiet || json), None)?;
            let recipe = json!({"depth": {
                "method": "DLP", "removed": r.removed, "target_removed": r.target_removed, "reached_target": r.reached_target, "stop_reason": r.stop_reason,
                "tau": tau, "alpha": alpha, "hidden_positions": positions, "merge_norms": !no_merge_norms,
                "protected": protected, "fallback_best": fallback_best,
                "decisions": depth::decision_tuples(&r.decisions),
            }, "calibration": {"file": cpath.display().to_string(), "n": c.samples.len(), "seed": c.seed,
                "frames": c.samples.iter().map(|f| f.id).collect::<Vec<_>>()}});
            let decisions = json!({"depth": {"dlp": r.decisions}});
            let oc = depth::write_depth(
                &model,
                &out,
                &r.edit,
                !no_merge_norms,
                recipe,
                decisions,
                !(quiet || json),
                format!("vla-prune dlp: {}", out.display()),
            )?;
            let v = json!({"out": oc.out, "decoder_layers": oc.decoder_layers, "total_parameters": oc.total_parameters,
                "removed": r.removed, "target_removed": r.target_removed, "reached_target": r.reached_target, "stop_reason": r.stop_reason,
                "layers": r.layers, "decisions": r.decisions, "seconds": t0.elapsed().as_secs_f64()});
            if json {
                println!("{v}");
            } else {
                for d in &r.decisions {
                    println!(
                        "pass {} merge {}+{}: cos {:.6} {}{}",
                        d.pass,
                        d.lower,
                        d.upper,
                        d.cos,
                        if d.accepted { "accepted" } else { "rejected" },
                        if d.fallback { " (fallback)" } else { "" }
                    );
                }
                if !r.reached_target {
                    println!(
                        "note: {} of {} merges made: {}{}",
                        r.removed,
                        r.target_removed,
                        r.stop_reason,
                        if r.stop_reason.contains("tau") {
                            " (--fallback-best applies the best candidate instead)"
                        } else {
                            ""
                        }
                    );
                }
                print!("{}", oc.report.markdown());
                println!("\nwrote {}", oc.out.display());
            }
        }
        Cmd::Wp { model, calib: cpath, out, ratio, round_mlp_to, protected, steps, device, json, quiet } => {
            let device: vla_runtime::Device = device.parse()?;
            vla_tools::prune::check_device(device)?;
            let c = CalibSet::load(&cpath)?;
            let t0 = Instant::now();
            let samples: Vec<CalibSample> = proxy::prepare(&model, &c, &c.samples)?
                .into_iter()
                .map(|p| CalibSample { pixels: p.pixels, prompt: p.prompt, targets: p.targets })
                .collect();
            if steps == 0 {
                return Err(Error::Usage("--steps must be at least 1".into()));
            }
            let opts = WpOptions {
                ratio,
                round_mlp_to,
                protected: Protected::parse(&protected)?,
                steps,
                ..WpOptions::default()
            };
            let wopts = WriteOptions { progress: !(quiet || json), ..WriteOptions::default() };
            let (oc, r) = width_prune(device, &model, &out, &samples, &opts, &wopts)?;
            if json {
                let v = json!({"out": oc.out, "decoder_layers": oc.decoder_layers, "total_parameters": oc.total_parameters,
                    "loss": r.loss, "step_losses": r.step_losses, "similarities": r.similarities, "ratios": r.ratios,
                    "seconds": t0.elapsed().as_secs_f64()});
                println!("{v}");
            } else {
                print!("{}", oc.report.markdown());
                println!("\nwrote {} ({:.1} s)", oc.out.display(), t0.elapsed().as_secs_f64());
            }
        }
        Cmd::Talp {
            model,
            calib: cpath,
            out,
            ratio,
            remove,
            protected,
            evaluator,
            evaluator_input,
            iterative,
            device,
            json,
            quiet,
        } => {
            let device: vla_runtime::Device = device.parse()?;
            vla_tools::prune::check_device(device)?;
            let t0 = Instant::now();
            let (_, spec, _) = open_checkpoint(&model)?;
            let n = spec.llm.layers.len();
            let prot = Protected::parse(&protected)?.resolve(n)?;
            let o = TalpOptions { target: target(remove, ratio), protected: prot.clone(), iterative };
            let c = cpath.as_deref().map(CalibSet::load).transpose()?;
            let prep;
            let mut metric: Box<dyn TaskMetric> = match &evaluator {
                Some(cmd) => {
                    let mode = match evaluator_input.as_str() {
                        "mask" => EvalInput::Mask,
                        "checkpoint" => EvalInput::Checkpoint,
                        m => return Err(Error::Usage(format!("--evaluator-input `{m}`: expected mask or checkpoint"))),
                    };
                    Box::new(ExternalMetric {
                        command: cmd.clone(),
                        mode,
                        model: model.clone(),
                        protected: prot.clone(),
                    })
                }
                None => {
                    let c = c
                        .as_ref()
                        .ok_or_else(|| Error::Usage("the built-in proxy needs --calib (or give --evaluator)".into()))?;
                    prep = proxy::prepare(&model, c, c.eval_frames().0)?;
                    let ev = proxy::evaluator_on(device, &model, c, &prep, Positions::Action(7))?;
                    Box::new(ProxyMetric { ev, prep: &prep })
                }
            };
            let r = depth::talp(n, metric.as_mut(), &o, &bar(quiet || json))?;
            drop(metric);
            let mut edit = DepthEdit::new(n, prot);
            for &l in &r.removed {
                edit.drop_layer(l)?;
            }
            let recipe = json!({"depth": {"method": "TALP", "removed": r.removed.len(), "layers_removed": r.removed,
                "metric": r.metric, "iterative": iterative, "protected": protected, "baseline": r.baseline,
                "final_score": r.final_score}});
            let decisions = json!({"depth": {"talp": r.scores}});
            let oc = depth::write_depth(
                &model,
                &out,
                &edit,
                true,
                recipe,
                decisions,
                !(quiet || json),
                format!("vla-prune talp: {}", out.display()),
            )?;
            let v = json!({"out": oc.out, "decoder_layers": oc.decoder_layers, "total_parameters": oc.total_parameters,
                "removed": r.removed, "kept": r.kept, "metric": r.metric, "baseline": r.baseline, "final_score": r.final_score,
                "scores": r.scores, "seconds": t0.elapsed().as_secs_f64()});
            if json {
                println!("{v}");
            } else {
                println!(
                    "metric: {}\nbaseline {:.4}; removed {:?}; final {:?}",
                    r.metric, r.baseline, r.removed, r.final_score
                );
                print!("{}", oc.report.markdown());
                println!("\nwrote {}", oc.out.display());
            }
        }
        Cmd::Dwip { recipe, model, calib: cpath, out, shard_bytes, device, fallback_best, json, quiet } => {
            let device: vla_runtime::Device = device.parse()?;
            vla_tools::prune::check_device(device)?;
            let mut r = Recipe::load(&recipe)?;
            if fallback_best {
                // Recorded in the output's recipe copy, so the checkpoint says how it was made.
                for d in r.depth.iter_mut().filter(|d| d.method == DepthMethod::Dlp) {
                    d.fallback_best = Some(true);
                }
            }
            let c = CalibSet::load(&cpath)?;
            let o =
                dwip::DwipOptions { progress: !(quiet || json), shard_bytes, calib_path: Some(cpath.clone()), device };
            let res = dwip::dwip(&r, &model, &c, &out, &o)?;
            if json {
                let mut v = serde_json::to_value(&res).map_err(|e| Error::Usage(e.to_string()))?;
                v["report"] = res.report.to_json();
                println!("{v}");
            } else {
                for s in &res.depth {
                    println!(
                        "depth stage {} ({:?}): {} → {} layers ({} of {} requested{})",
                        s.stage,
                        s.method,
                        s.layers_before,
                        s.layers_after,
                        s.removed,
                        s.requested,
                        if s.capped_by_target { ", capped by the target" } else { "" }
                    );
                }
                if let Some(w) = &res.width {
                    println!(
                        "width (WP): mean ratio {:.4}, per layer {}",
                        w["ratio_mean"].as_f64().unwrap_or(f64::NAN),
                        w["per_layer_ratio"]
                    );
                }
                if let (Some(t), Some(e)) = (res.target_params, res.target_error) {
                    println!(
                        "parameters: {} (target {t:.0}, {:+.3} %, tolerance {:.2} %)",
                        res.total_parameters,
                        e * 100.0,
                        res.tolerance * 100.0
                    );
                }
                print!("\n{}", res.report.markdown());
                println!("\nwrote {} ({:.1} s)", res.out.display(), res.seconds);
            }
        }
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
