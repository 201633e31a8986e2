//! `vla`: run a policy on an image, inspect a checkpoint, or try the whole thing on the tiny model.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use serde_json::json;
use vla_runtime::config::OpenVlaConfig;
use vla_runtime::image::RgbImage;
use vla_runtime::policy::open_checkpoint;
use vla_runtime::{Device, Policy, PolicyOptions};
use vla_tools::{inspect, sample, tiny, Error, Result};

#[derive(Parser)]
#[command(name = "vla", version, about = "Edge runtime for (pruned) OpenVLA policies")]
struct Cli {
    /// More logging (or set RUST_LOG).
    #[arg(short, long, global = true)]
    verbose: bool,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Predict one action for one image and instruction.
    Run {
        /// Model directory (Hugging Face OpenVLA layout).
        #[arg(long)]
        model: PathBuf,
        /// Camera frame (PNG or JPEG, any size; resized to the towers' input).
        #[arg(long)]
        image: PathBuf,
        /// What the robot should do, e.g. "put the eggplant in the basket".
        #[arg(long)]
        instruction: String,
        /// Dataset whose statistics un-normalize the action (required if the model has several).
        #[arg(long)]
        unnorm_key: Option<String>,
        /// LIBERO eval conventions: 180° rotation, JPEG round trip (with feature `jpeg`), resize and
        /// center crop of the image, ±1 gripper.
        #[arg(long)]
        libero: bool,
        /// cpu, cuda or cuda:N.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Print exactly one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Shapes and parameter counts per module and per decoder layer.
    Inspect {
        /// Model directory (its tensors are validated too).
        #[arg(long, conflicts_with = "config", required_unless_present = "config")]
        model: Option<PathBuf>,
        /// A config.json alone (no weights needed).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Make the tiny model (once, in a cache folder), run it on an example frame, print the action;
    /// then prune it with the tiny-demo DWIP recipe (once, cached) and compare original and pruned.
    Demo {
        /// Where the tiny model is kept.
        #[arg(long)]
        cache: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

fn cache_dir() -> PathBuf {
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(x).join("vla-edge");
    }
    match std::env::var_os("HOME") {
        Some(h) => PathBuf::from(h).join(".cache").join("vla-edge"),
        None => std::env::temp_dir().join("vla-edge"),
    }
}

fn print_action(policy: &Policy, tokens: &[u32], values: &[f64], json_out: bool, extra: serde_json::Value) {
    if json_out {
        let mut o = json!({
            "tokens": tokens,
            "action": values,
            "unnorm_key": policy.unnorm_key(),
            "timings_ms": policy.last_timings(),
        });
        if let (Some(o), Some(e)) = (o.as_object_mut(), extra.as_object()) {
            o.extend(e.clone());
        }
        println!("{o}");
    } else {
        let names = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"];
        for (i, v) in values.iter().enumerate() {
            println!("{:>8} {:>+10.5}   (token {})", names.get(i).unwrap_or(&"?"), v, tokens[i]);
        }
        let t = policy.last_timings();
        println!("time: {:.1} ms (preprocess {:.1} ms, model {:.1} ms)", t.total_ms, t.preprocess_ms, t.model_ms);
    }
}

/// The small DWIP recipe, built in (so `vla demo` needs no checkout).
const TINY_RECIPE: &str = include_str!("../../../configs/recipes/tiny-demo.toml");
const TINY_RECIPE_PATH: &str = "configs/recipes/tiny-demo.toml";

/// Median time per action of `policy` over three predictions (each policy has predicted once before).
fn time_per_action(policy: &mut Policy, frame: &RgbImage, instruction: &str) -> Result<f64> {
    let mut t: Vec<f64> = (0..3)
        .map(|_| policy.predict(frame, instruction).map(|_| policy.last_timings().total_ms))
        .collect::<std::result::Result<_, _>>()?;
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

/// The DWIP part of the demo: a calibration set of the tiny model's own actions on example frames,
/// `vla-prune dwip` with the tiny-demo recipe (cached next to the tiny model), then original vs pruned.
fn demo_dwip(
    cache: &std::path::Path,
    model: &std::path::Path,
    policy: &mut Policy,
    frame: &RgbImage,
    instruction: &str,
    original: &vla_runtime::Action,
    json_out: bool,
) -> Result<serde_json::Value> {
    use vla_tools::prune::{calib, dwip, recipe::Recipe};
    let recipe = Recipe::parse(TINY_RECIPE, std::path::Path::new(TINY_RECIPE_PATH))?;
    let out = cache.join("tiny-seed0-dwip");
    let stamp = cache.join("tiny-seed0-dwip.recipe.toml");
    let cached = out.join("config.json").exists() && std::fs::read_to_string(&stamp).is_ok_and(|s| s == TINY_RECIPE);
    let t0 = Instant::now();
    let mut made = None;
    if !cached {
        if !json_out {
            eprintln!("pruning the tiny model with the {} recipe into {}", recipe.name, out.display());
        }
        // Calibration: example frames and the unpruned model's own actions (self-distillation).
        let cdir = cache.join("tiny-seed0-calib");
        std::fs::create_dir_all(&cdir).map_err(|e| Error::Usage(format!("{}: {e}", cdir.display())))?;
        let tasks =
            ["pick up the black bowl and place it on the plate", "open the top drawer", "put the bowl on the stove"];
        let mut frames = Vec::new();
        for i in 0..recipe.calibration.n {
            let img = sample::example_frame(160, 120, 100 + i as u64);
            let path = cdir.join(format!("frame{i}.png"));
            img.save_png(&path)?;
            let task = tasks[i % tasks.len()];
            let a = policy.predict(&img, task)?;
            frames.push(calib::Frame {
                id: i,
                image: path.display().to_string(),
                instruction: task.to_string(),
                action: a.values,
                task: task.to_string(),
                episode: None,
                t: None,
            });
        }
        let c = calib::build(
            &frames,
            recipe.calibration.n,
            0,
            recipe.calibration.seed,
            json!({"kind": "vla demo: the tiny model's own actions on example frames"}),
        )?;
        let r = dwip::dwip(&recipe, model, &c, &out, &dwip::DwipOptions::default())?;
        std::fs::write(&stamp, TINY_RECIPE).map_err(|e| Error::Usage(format!("{}: {e}", stamp.display())))?;
        made = Some(r);
    }
    let prune_s = t0.elapsed().as_secs_f64();
    let mut pruned = Policy::load(&out, Device::Cpu)?;
    let b = pruned.predict(frame, instruction)?;
    let (n0, n1) = (open_checkpoint(model)?.2.num_params(), open_checkpoint(&out)?.2.num_params());
    let (l0, l1) = (open_checkpoint(model)?.1.llm.layers.len(), open_checkpoint(&out)?.1.llm.layers.len());
    let t_orig = time_per_action(policy, frame, instruction)?;
    let t_pruned = time_per_action(&mut pruned, frame, instruction)?;
    let target = recipe.width.as_ref().and_then(|w| w.target_params);
    if !json_out {
        println!("\nDWIP on the tiny model, recipe {}: {}", recipe.name, recipe.description.as_deref().unwrap_or(""));
        match &made {
            Some(r) => println!("pruned model: {} (made in {prune_s:.1} s)", r.out.display()),
            None => println!("pruned model: {} (cached)", out.display()),
        }
        println!("\n{:>16} {:>22} {:>22}", "", "original", "pruned");
        println!("{:>16} {:>22} {:>22}", "decoder layers", l0, l1);
        println!(
            "{:>16} {:>22} {:>22}",
            "parameters",
            vla_tools::inspect::commas(n0),
            format!("{} ({:+.2} %)", vla_tools::inspect::commas(n1), (n1 as f64 / n0 as f64 - 1.0) * 100.0)
        );
        if let Some(t) = target {
            println!(
                "{:>16} {:>22} {:>22}",
                "target",
                "",
                format!("{} ({:+.3} %)", vla_tools::inspect::commas(t as usize), (n1 as f64 - t) / t * 100.0)
            );
        }
        let names = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"];
        for i in 0..original.values.len() {
            println!(
                "{:>16} {:>22} {:>22}",
                names.get(i).unwrap_or(&"?"),
                format!("{:+.5} ({})", original.values[i], original.tokens[i]),
                format!("{:+.5} ({})", b.values[i], b.tokens[i])
            );
        }
        println!("{:>16} {:>22} {:>22}", "time per action", format!("{t_orig:.1} ms"), format!("{t_pruned:.1} ms"));
        println!(
            "(action values with their tokens; time: median of 3 predictions on the CPU. No recovery fine-tuning,\n \
             and the tiny model's weights are random, so the pruned model's actions differ.)\n"
        );
    }
    Ok(json!({
        "model": out,
        "recipe": recipe.name,
        "cached": made.is_none(),
        "prune_s": made.as_ref().map(|_| prune_s),
        "tokens": b.tokens,
        "action": b.values,
        "decoder_layers": l1,
        "parameters": n1,
        "original_decoder_layers": l0,
        "original_parameters": n0,
        "target_params": target,
        "time_per_action_ms": t_pruned,
        "original_time_per_action_ms": t_orig,
    }))
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Run { model, image, instruction, unnorm_key, libero, device, json } => {
            let device: Device = device.parse()?;
            let opts = PolicyOptions { unnorm_key, ..PolicyOptions::default() }.libero(libero);
            let mut policy = Policy::load_with(&model, device, opts)?;
            let img = RgbImage::open(&image)?;
            let a = policy.predict(&img, &instruction)?;
            print_action(&policy, &a.tokens, &a.values, json, json!({"device": format!("{device:?}").to_lowercase()}));
        }
        Cmd::Inspect { model, config, json } => {
            let (spec, source) = match (model, config) {
                (Some(dir), _) => (open_checkpoint(&dir)?.1, dir),
                (None, Some(path)) => (OpenVlaConfig::load(&path)?.spec(&path)?, path),
                (None, None) => return Err(Error::Usage("give --model DIR or --config FILE".into())),
            };
            let r = inspect::report(&spec, &source);
            if json {
                println!("{}", serde_json::to_string(&r).map_err(|e| Error::Usage(e.to_string()))?);
            } else {
                print!("{}", inspect::render(&r));
            }
        }
        Cmd::Demo { cache, json } => {
            let cache_root = cache.unwrap_or_else(cache_dir);
            let dir = cache_root.join("tiny-seed0");
            if !dir.join("config.json").exists() {
                eprintln!("making the tiny model in {}", dir.display());
                tiny::write_tiny(&dir, 0, tiny::Variant::Dense)?;
            }
            let t0 = Instant::now();
            let mut policy = Policy::load(&dir, Device::Cpu)?;
            let load_ms = t0.elapsed().as_secs_f64() * 1e3;
            let frame = sample::example_frame(640, 480, 0);
            let instruction = "pick up the black bowl and place it on the plate";
            let a = policy.predict(&frame, instruction)?;
            if !json {
                println!("tiny model: {} (loaded in {load_ms:.0} ms)", dir.display());
                println!("instruction: {instruction:?}, example frame 640x480\n");
                print_action(&policy, &a.tokens, &a.values, false, json!({}));
            }
            let pruned = demo_dwip(&cache_root, &dir, &mut policy, &frame, instruction, &a, json)?;
            if json {
                print_action(
                    &policy,
                    &a.tokens,
                    &a.values,
                    true,
                    json!({"model": dir, "load_ms": load_ms, "pruned": pruned}),
                );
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
            vla_tools::logging::report(&e);
            ExitCode::FAILURE
        }
    }
}
