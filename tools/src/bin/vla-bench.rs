//! `vla-bench`: latency of (pruned) OpenVLA configurations on this machine against the machine's
//! floor, measured in the same run. Synthetic weights of the exact shapes are made on the device, so
//! no checkpoint is needed (or pass `--model DIR` for a real one).
//!
//! ```text
//! vla-bench synthetic configs/openvla-7b.json          # one configuration (or --synthetic CONFIG)
//! vla-bench table3 --json out.json --plot out.png      # every row of the paper's Table III
//! vla-bench table4 --markdown out.md                   # Table IV (4.3 B budget)
//! vla-bench --model models/openvla-7b-dlp30-wp32       # a real model directory
//! vla-bench gemm --shape 280x4096x4096                 # one product on every GEMM tile vs cuBLAS
//! ```

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use tracing::info;
use vla_runtime::backend::floor::{CpuFloor, FloorProbe};
use vla_runtime::backend::Backend;
use vla_runtime::config::OpenVlaConfig;
use vla_runtime::model::Synthetic;
use vla_runtime::policy::open_checkpoint;
use vla_runtime::Device;
use vla_tools::bench::report::{markdown, standard_notes, BenchReport};
use vla_tools::bench::{self, Base, BenchOptions, FloorCache, ImageInput, Job, RowResult, Series, Table};
use vla_tools::{Error, Result};

#[derive(Parser)]
#[command(
    name = "vla-bench",
    version,
    about = "Latency of (pruned) OpenVLA configurations against this machine's floor"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// Benchmark one config.json with synthetic weights (same as `vla-bench synthetic CONFIG`).
    #[arg(long, global = true, value_name = "CONFIG")]
    synthetic: Option<PathBuf>,
    /// Benchmark a real model directory (Hugging Face OpenVLA layout, dense or pruned) instead of
    /// synthetic weights.
    #[arg(long, global = true, value_name = "DIR")]
    model: Option<PathBuf>,
    /// cpu, cuda or cuda:N (default: cuda when this build has the CUDA backend and a GPU opens, else cpu).
    #[arg(long, global = true)]
    device: Option<String>,
    /// Timed runs per configuration (and as many phase-observed runs).
    #[arg(long, global = true, default_value_t = 20)]
    runs: usize,
    /// Untimed runs first (the first one records the decode graph on the GPU).
    #[arg(long, global = true, default_value_t = 3)]
    warmup: usize,
    /// Prompt length in token ids, BOS included (24: a short instruction; 280 prefill positions).
    #[arg(long, global = true, default_value_t = 24)]
    prompt_tokens: usize,
    /// Seed of the synthetic weights and inputs.
    #[arg(long, global = true, default_value_t = 0)]
    seed: u64,
    /// The image each action is handed: auto, what a policy hands this backend
    /// (`VLA_IMAGE_ON_DEVICE` on the GPU); rgb8, the 8-bit image normalised on the device; or
    /// f32, each tower's normalised planes made on the host (8× the bytes for two towers).
    #[arg(long, global = true, value_enum, default_value_t = ImageInput::Auto)]
    input: ImageInput,
    /// Write the full report as JSON to PATH (`-`: stdout, and the tables go to stderr).
    #[arg(long, global = true, value_name = "PATH|-")]
    json: Option<String>,
    /// Write a PNG plot (latency vs parameters: depth and width series, the floor).
    #[arg(long, global = true, value_name = "PATH.png")]
    plot: Option<PathBuf>,
    /// Write the tables as markdown to PATH.
    #[arg(long, global = true, value_name = "PATH")]
    markdown: Option<PathBuf>,
    /// The recipes folder (default: configs/recipes).
    #[arg(long, global = true, value_name = "DIR")]
    recipes: Option<PathBuf>,
    /// Tables: plan the recipes on this config instead of their base_config.
    #[arg(long, global = true, value_name = "CONFIG")]
    base: Option<PathBuf>,
    /// Tables: use the tiny model's shapes (32 layers) even on the GPU (always on the CPU unless --base).
    #[arg(long, global = true)]
    tiny: bool,
    /// More logging (or set RUST_LOG).
    #[arg(short, long, global = true)]
    verbose: bool,
}

#[derive(Subcommand)]
enum Cmd {
    /// One configuration (config.json) with synthetic weights of its exact shapes.
    Synthetic {
        /// OpenVLA config.json (dense, or pruned with a `dwip` block).
        config: PathBuf,
    },
    /// Every row of the paper's Table III (original; width 30/50/70 %; depth 30/50/70 %).
    Table3,
    /// Every row of the paper's Table IV (the 4.3 B budget), after the original.
    Table4,
    /// A real model directory (same as `--model DIR`).
    Model { dir: PathBuf },
    /// Times product shapes (default: the 7B prefill's and the towers') on every tensor-core tile
    /// of the CUDA backend and with cuBLAS; --runs samples of --batch products each (with
    /// `--runs 1 --warmup 0`, e.g. under a profiler, each tile launches --batch times). --plot
    /// writes a PNG map of each tile's percentage of cuBLAS.
    Gemm {
        /// M×N×K (or MxNxK), `:dual` for the gate|up product; repeatable.
        #[arg(long = "shape", value_name = "MxNxK[:dual]")]
        shapes: Vec<String>,
        /// Only these tiles (e.g. tma_64x192; repeatable). Default: every tile, the cluster tiles
        /// with VLA_GEMM_CLUSTER=1.
        #[arg(long = "tile", value_name = "NAME")]
        tiles: Vec<String>,
        /// Products back to back per timed sample.
        #[arg(long, default_value_t = 8)]
        batch: usize,
    },
    /// Re-renders an earlier run's `--json` report (a table's or `gemm`'s) as markdown (stdout or
    /// --markdown) and, with --plot, as a PNG (e.g. on a machine with a TrueType font when the GPU
    /// machine had none).
    Render {
        /// A report written by `--json`.
        report: PathBuf,
    },
}

enum What {
    // Boxed: a Job holds a whole model spec, a Table one byte.
    One(Box<Job>),
    Table(Table),
}

fn job_from_config(path: &Path) -> Result<Job> {
    if !path.exists() {
        return Err(Error::Usage(format!("{}: no such config file (vla-bench synthetic CONFIG.json)", path.display())));
    }
    if path.is_dir() {
        return Err(Error::Usage(format!(
            "{}: is a directory; give a config.json, or --model DIR for a model directory",
            path.display()
        )));
    }
    let spec = OpenVlaConfig::load(path)?.spec(path)?;
    let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "config".into());
    Ok(Job { name: name.clone(), label: name, series: Series::Single, spec, paper: None, model_dir: None })
}

fn job_from_model(dir: &Path) -> Result<Job> {
    if !dir.is_dir() {
        return Err(Error::Usage(format!("--model {}: not a model directory", dir.display())));
    }
    let (_, spec, _) = open_checkpoint(dir)?;
    let name = dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "model".into());
    Ok(Job {
        name: name.clone(),
        label: name,
        series: Series::Single,
        spec,
        paper: None,
        model_dir: Some(dir.to_path_buf()),
    })
}

/// Measures every job on one backend; `synthetic_weight_bytes` is what a synthetic weight element
/// occupies there (bf16 on the GPU, f32 on the CPU).
fn run_jobs<B: Backend>(
    be: &B,
    probe: &mut dyn FloorProbe,
    jobs: &[Job],
    o: &BenchOptions,
    synthetic_weight_bytes: usize,
    cuda: bool,
) -> Result<(Vec<RowResult>, FloorSummary)> {
    let mut fc = FloorCache::new(probe);
    fc.copy()?;
    let mut rows = Vec::new();
    for (i, job) in jobs.iter().enumerate() {
        info!(row = %job.name, "{}/{}", i + 1, jobs.len());
        let r = match &job.model_dir {
            Some(dir) => {
                let (_, _, ck) = open_checkpoint(dir)?;
                let wb =
                    if cuda { 2 } else { ck.get("language_model.lm_head.weight").map(|t| t.dtype.size()).unwrap_or(2) };
                bench::measure(be, &mut fc, job, &ck, &format!("checkpoint {}", dir.display()), wb, o)?
            }
            None => {
                let w = Synthetic::new(o.seed);
                let label = if cuda { "synthetic (bf16, made on the GPU)" } else { "synthetic (f32 on the host)" };
                bench::measure(be, &mut fc, job, &w, label, synthetic_weight_bytes, o)?
            }
        };
        rows.push(r);
    }
    let s = FloorSummary {
        copy: fc.copy()?,
        copy_reference: fc.copy_reference(),
        gemm_reference: fc.gemm_reference(),
        gemm_us: fc.gemm_table().into_iter().map(|(g, t)| (g, t * 1e6)).collect(),
    };
    Ok((rows, s))
}

struct FloorSummary {
    copy: vla_runtime::backend::floor::CopyBandwidth,
    copy_reference: String,
    gemm_reference: String,
    gemm_us: Vec<(bench::GemmShape, f64)>,
}

/// Opens the device: `--device`, or the default (CUDA when built with it and a GPU opens).
fn choose_device(arg: Option<&str>) -> Result<Device> {
    match arg {
        Some(s) => {
            let d: Device = s.parse()?;
            eprintln!("device: {}", device_name(d));
            Ok(d)
        }
        None => {
            #[cfg(feature = "cuda")]
            {
                match vla_runtime::backend::cuda::Cuda::new(0) {
                    Ok(_) => {
                        eprintln!("device: cuda:0 (default: this build has the CUDA backend and a GPU opened)");
                        return Ok(Device::Cuda(0));
                    }
                    Err(e) => eprintln!("device: cpu (default: no GPU opened: {e})"),
                }
            }
            #[cfg(not(feature = "cuda"))]
            eprintln!("device: cpu (default: this build has no CUDA backend; build with --features cuda)");
            Ok(Device::Cpu)
        }
    }
}

fn device_name(d: Device) -> String {
    match d {
        Device::Cpu => "cpu".into(),
        Device::Cuda(n) => format!("cuda:{n}"),
    }
}

/// `vla-bench render REPORT.json`: the markdown and plot of a saved report, nothing measured.
fn render(cli: &Cli, path: &Path) -> Result<()> {
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
    // A `vla-bench gemm` report (its rows carry `shape`), else a table's.
    if let Ok(g) = serde_json::from_str::<bench::gemm::GemmReport>(&text) {
        return emit(cli, &bench::gemm::markdown(&g), None, &|p| bench::plot::write_gemm_plot(&g, p));
    }
    let report: BenchReport = serde_json::from_str(&text)
        .map_err(|e| Error::Usage(format!("{}: not a vla-bench --json report: {e}", path.display())))?;
    write_outputs(cli, &report, None)
}

/// A table report's outputs ([`emit`]).
fn write_outputs(cli: &Cli, report: &BenchReport, json: Option<String>) -> Result<()> {
    emit(cli, &markdown(report), json, &|p| bench::plot::write_plot(report, p))
}

/// Markdown to stdout (or to stderr when the JSON goes to stdout), the JSON where --json says,
/// the markdown file where --markdown says, the plot where --plot says.
fn emit(cli: &Cli, md: &str, json: Option<String>, plot: &dyn Fn(&Path) -> Result<()>) -> Result<()> {
    match (cli.json.as_deref(), json) {
        (Some("-"), Some(json)) => {
            eprint!("{md}");
            println!("{json}");
        }
        (Some(p), Some(json)) => {
            std::fs::write(p, json + "\n").map_err(|source| Error::Io { path: p.into(), source })?;
            print!("{md}");
        }
        _ => print!("{md}"),
    }
    if let Some(p) = &cli.markdown {
        std::fs::write(p, md).map_err(|source| Error::Io { path: p.clone(), source })?;
    }
    if let Some(p) = &cli.plot {
        plot(p)?;
        eprintln!("plot: {}", p.display());
    }
    Ok(())
}

/// `vla-bench gemm`: the tile sweep, written as [`emit`] says.
fn gemm(cli: &Cli, shapes: &[String], tiles: &[String], batch: usize) -> Result<()> {
    let shapes = if shapes.is_empty() {
        bench::gemm::default_shapes()
    } else {
        shapes.iter().map(|s| bench::gemm::parse_shape(s)).collect::<Result<_>>()?
    };
    let n = match cli.device.as_deref().map(str::parse::<Device>).transpose()? {
        None => 0,
        Some(Device::Cuda(n)) => n,
        Some(Device::Cpu) => {
            return Err(Error::Usage("vla-bench gemm times the CUDA backend's tiles: use --device cuda[:N]".into()))
        }
    };
    #[cfg(feature = "cuda")]
    {
        let report = bench::gemm::run_cuda(n, &shapes, tiles, cli.runs, cli.warmup, batch)?;
        let json = serde_json::to_string_pretty(&report).map_err(|e| Error::Usage(e.to_string()))?;
        emit(cli, &bench::gemm::markdown(&report), Some(json), &|p| bench::plot::write_gemm_plot(&report, p))
    }
    #[cfg(not(feature = "cuda"))]
    {
        let _ = (n, tiles, batch);
        Err(Error::Usage(format!(
            "vla-bench gemm times the CUDA backend's tiles ({} shapes asked), and this build has none: build with --features cuda",
            shapes.len()
        )))
    }
}

fn run(cli: Cli) -> Result<()> {
    if let Some(Cmd::Render { report }) = &cli.cmd {
        return render(&cli, report);
    }
    if let Some(Cmd::Gemm { shapes, tiles, batch }) = &cli.cmd {
        return gemm(&cli, shapes, tiles, *batch);
    }
    let what =
        match (&cli.cmd, &cli.synthetic, &cli.model) {
            (Some(Cmd::Synthetic { config }), None, None) => What::One(Box::new(job_from_config(config)?)),
            (Some(Cmd::Model { dir }), None, None) => What::One(Box::new(job_from_model(dir)?)),
            (Some(Cmd::Table3), None, None) => What::Table(Table::III),
            (Some(Cmd::Table4), None, None) => What::Table(Table::IV),
            (None, Some(c), None) => What::One(Box::new(job_from_config(c)?)),
            (None, None, Some(d)) => What::One(Box::new(job_from_model(d)?)),
            (None, None, None) => return Err(Error::Usage(
                "nothing to measure: give `synthetic CONFIG`, `table3`, `table4`, --synthetic CONFIG or --model DIR \
                 (see --help)"
                    .into(),
            )),
            _ => return Err(Error::Usage("give one of: a subcommand, --synthetic CONFIG, --model DIR".into())),
        };
    let o = BenchOptions {
        runs: cli.runs,
        warmup: cli.warmup,
        prompt_tokens: cli.prompt_tokens,
        seed: cli.seed,
        input: cli.input,
    };
    if o.runs == 0 {
        return Err(Error::Usage("--runs must be at least 1".into()));
    }
    let device = choose_device(cli.device.as_deref())?;
    let (jobs, tiny, title) = match what {
        What::One(j) => {
            let t = format!("vla-bench: {}", j.name);
            (vec![*j], false, t)
        }
        What::Table(t) => {
            let dir = bench::recipes_dir(cli.recipes.as_deref())?;
            let base = match (&cli.base, cli.tiny, device) {
                (Some(p), _, _) => Base::Config(p.clone()),
                (None, true, _) | (None, false, Device::Cpu) => Base::Tiny,
                (None, false, Device::Cuda(_)) => Base::Recipe,
            };
            let tiny = matches!(base, Base::Tiny);
            if tiny {
                eprintln!(
                    "tables on tiny shapes: the recipes applied to the tiny test model's widths with 32 layers (not OpenVLA-7B figures)"
                );
            }
            let name = match t {
                Table::III => "Table III (efficiency)",
                Table::IV => "Table IV (4.3 B budget)",
            };
            (bench::table_jobs(t, &dir, &base)?, tiny, format!("vla-bench: {name}"))
        }
    };
    let (mut rows, fs, dev_label) = match device {
        Device::Cpu => {
            let be = vla_runtime::backend::cpu::Cpu;
            let mut probe = CpuFloor::new();
            let (r, s) = run_jobs(&be, &mut probe, &jobs, &o, 4, false)?;
            (r, s, format!("cpu ({} threads)", rayon::current_num_threads()))
        }
        #[cfg(feature = "cuda")]
        Device::Cuda(n) => {
            let be = vla_runtime::backend::cuda::Cuda::new(n)?;
            let label = be.info().label();
            let mut probe = vla_runtime::backend::cuda::floor::CudaFloor::new(&be)?;
            let (r, s) = run_jobs(&be, &mut probe, &jobs, &o, 2, true)?;
            (r, s, label)
        }
        #[cfg(not(feature = "cuda"))]
        Device::Cuda(n) => {
            return Err(Error::Runtime(vla_runtime::Error::Backend {
                backend: "cuda",
                msg: format!("device cuda:{n} requested, but this build has no CUDA backend (build with `--features cuda`); use --device cpu"),
            }))
        }
    };
    bench::fill_speedups(&mut rows);
    let weights = rows.first().map(|r| r.weights.clone()).unwrap_or_default();
    let report = BenchReport {
        title,
        device: dev_label,
        tiny_shapes: tiny,
        weights,
        notes: standard_notes(&o, tiny),
        options: o,
        copy_reference: fs.copy_reference,
        copy_bandwidth: fs.copy,
        gemm_reference: fs.gemm_reference,
        gemm_floor_us: fs.gemm_us,
        knobs: Some(vla_runtime::backend::engine_knobs()),
        rows,
    };
    let json = serde_json::to_string_pretty(&report).map_err(|e| Error::Usage(e.to_string()))?;
    write_outputs(&cli, &report, Some(json))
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
