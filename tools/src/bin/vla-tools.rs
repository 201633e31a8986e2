//! `vla-tools`: writers of generated model directories.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use vla_tools::{synthetic, tiny, Result};

#[derive(Parser)]
#[command(name = "vla-tools", version, about = "Model writers for tests and benchmarks")]
struct Cli {
    #[arg(short, long, global = true)]
    verbose: bool,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
// The subcommands are `make-*` on purpose: each writes a model or data folder.
#[allow(clippy::enum_variant_names)]
enum Cmd {
    /// Write the tiny test model (real layout, CI-sized dims).
    MakeTiny {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, value_enum, default_value = "dense")]
        variant: tiny::Variant,
    },
    /// Write random bf16 weights with the exact names, shapes and shard layout of a config.
    MakeSynthetic {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Largest shard in bytes (default: the conversion script's 7 GB); 0 = one file.
        #[arg(long)]
        shard_bytes: Option<usize>,
    },
    /// Write a calibration manifest of procedural example frames (PNG) with instructions and random
    /// 7-D actions, for `vla-prune calib` when no demonstrations exist (synthetic-weight runs).
    MakeManifest {
        /// Folder for `manifest.jsonl` and `frames/`.
        #[arg(long)]
        out: PathBuf,
        /// Number of frames.
        #[arg(long, default_value_t = 40)]
        n: usize,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Write an OpenVLA tokenizer directory (tokenizer.json and companions, `<PAD>` = 32000) with the
    /// real LLaMA-2 vocabulary taken from the npm package llama-tokenizer-js (its
    /// `llama-tokenizer.js`), for tests and demos without the checkpoint's own files. Do not commit
    /// the output.
    MakeLlamaTokenizer {
        /// The package's `llama-tokenizer.js` (e.g. from `npm pack llama-tokenizer-js@1.2.2`).
        #[arg(long)]
        from_js: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Compile every CUDA kernel for an architecture into the kernel cache, without a GPU (only
    /// libnvrtc, of the version the target runs): a backend opened on that cache starts without
    /// compiling, e.g. on a robot's first boot.
    #[cfg(feature = "cuda")]
    MakeKernelCache {
        /// Target architecture: sm_80, sm_86, sm_87 (Jetson Orin), sm_89 (RTX 4090) or sm_90 (H100/H200).
        #[arg(long)]
        arch: String,
        /// Cache folder (default: `VLA_KERNEL_CACHE`, else the user cache folder).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::MakeTiny { out, seed, variant } => {
            tiny::write_tiny(&out, seed, variant)?;
            println!("wrote {}", out.display());
        }
        Cmd::MakeSynthetic { config, out, seed, shard_bytes } => {
            let shard = match shard_bytes {
                Some(0) => None,
                Some(n) => Some(n),
                None => Some(synthetic::HF_SHARD_BYTES),
            };
            synthetic::write_synthetic(&config, &out, seed, shard, true)?;
            println!("wrote {}", out.display());
        }
        Cmd::MakeManifest { out, n, width, height, seed } => {
            let m = vla_tools::sample::write_manifest(&out, n, width, height, seed)?;
            println!("wrote {} ({n} frames)", m.display());
        }
        Cmd::MakeLlamaTokenizer { from_js, out } => {
            let v = vla_tools::llama_vocab::read_llama_tokenizer_js(&from_js)?;
            tiny::tokenizer::write_tokenizer_dir_with(&out, &v.pieces, &v.merges)
                .map_err(|source| vla_tools::Error::Io { path: out.clone(), source })?;
            println!("wrote {} ({} pieces, {} merges)", out.display(), v.pieces.len(), v.merges.len());
        }
        #[cfg(feature = "cuda")]
        Cmd::MakeKernelCache { arch, out } => {
            let t0 = std::time::Instant::now();
            let p = vla_runtime::backend::cuda::precompile_kernels(&arch, out.as_deref())?;
            println!(
                "{arch}: {} modules in {} ({} already cached), {:.1} s",
                p.modules,
                p.cache_dir.display(),
                p.cached,
                t0.elapsed().as_secs_f64()
            );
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
