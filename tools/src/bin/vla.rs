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
        /// LIBERO eval conventions: 180° rotation + center crop of the image, ±1 gripper.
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
    /// Make the tiny model (once, in a cache folder), run it on an example frame, print the action.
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
            let dir = cache.unwrap_or_else(cache_dir).join("tiny-seed0");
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
            }
            print_action(&policy, &a.tokens, &a.values, json, json!({"model": dir, "load_ms": load_ms}));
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

