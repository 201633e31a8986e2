//! `vla-ipc-server`: serves a policy over iceoryx2 (request-response and frame streaming).
//!
//! Prints one line `VLA_IPC_READY pid=<pid> prefix=<service prefix>` on stdout once the services
//! exist, so scripts and tests can wait for it. Stops on SIGINT/SIGTERM, publishing a last zero
//! action on the stream.
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Parser;
use vla_runtime::{Device, Policy, PolicyOptions};
use vla_serve::ipc::{IpcOptions, IpcServer};

#[derive(Parser, Debug)]
#[command(name = "vla-ipc-server", version, about = "Serve an OpenVLA policy over iceoryx2 shared memory")]
struct Args {
    /// Model directory (config.json, tokenizer.json, safetensors shards).
    #[arg(long)]
    model_dir: PathBuf,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Dataset statistics that un-normalize actions (required when the model holds several).
    #[arg(long)]
    unnorm_key: Option<String>,
    /// LIBERO eval-time image transform and gripper post-processing.
    #[arg(long)]
    libero: bool,
    /// Before serving, run two actions on a gray frame with this instruction (kernels compiled,
    /// GEMM tiles tuned, on CUDA the action graph recorded for its prompt length), so the first
    /// request is served at full speed.
    #[arg(long, value_name = "INSTRUCTION")]
    warm_up: Option<String>,
    /// Service names are <prefix>/policy, <prefix>/frames, <prefix>/actions.
    #[arg(long, default_value = "vla")]
    service_prefix: String,
    /// iceoryx2 resource prefix (`global.prefix`, an iceoryx2 "domain"); default: $VLA_IOX2_PREFIX,
    /// else the config's.
    #[arg(long)]
    iox_prefix: Option<String>,
    /// iceoryx2 root path for service and node records; default: $VLA_IOX2_ROOT, else the config's.
    #[arg(long)]
    iox_root: Option<PathBuf>,
    /// Stream watchdog: a zero `stale` action after this many ms without a frame.
    #[arg(long, default_value_t = 500)]
    watchdog_ms: u64,
    /// Idle poll interval in µs (0: spin). Bounds the added latency of a request that arrives
    /// while the server is idle; each poll costs a few µs of CPU.
    #[arg(long, default_value_t = 100)]
    poll_us: u64,
    /// Stop when standard input reaches end of file (for supervisors and tests: the server goes
    /// away with the process that holds the other end of the pipe).
    #[arg(long)]
    exit_on_stdin_eof: bool,
    /// Serve only the request-response service.
    #[arg(long, conflicts_with = "no_request_response")]
    no_stream: bool,
    /// Serve only the frame stream.
    #[arg(long)]
    no_request_response: bool,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let args = Args::parse();
    let device: Device = match args.device.parse() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("vla-ipc-server: {e}");
            return ExitCode::from(2);
        }
    };
    let options = PolicyOptions { unnorm_key: args.unnorm_key.clone(), ..PolicyOptions::default() }.libero(args.libero);
    let mut policy = match Policy::load_with(&args.model_dir, device, options) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("vla-ipc-server: loading the policy failed: {e}");
            return ExitCode::from(1);
        }
    };
    if let Some(instruction) = args.warm_up.as_deref().filter(|s| !s.trim().is_empty()) {
        if let Err(e) = policy.warm_up(instruction) {
            eprintln!("vla-ipc-server: the warm-up failed: {e}");
            return ExitCode::from(1);
        }
    }
    let opts = IpcOptions {
        service_prefix: args.service_prefix.clone(),
        iox_prefix: args.iox_prefix.clone().or_else(|| std::env::var("VLA_IOX2_PREFIX").ok().filter(|s| !s.is_empty())),
        iox_root: args
            .iox_root
            .clone()
            .or_else(|| std::env::var_os("VLA_IOX2_ROOT").filter(|s| !s.is_empty()).map(PathBuf::from)),
        watchdog: Duration::from_millis(args.watchdog_ms),
        poll: Duration::from_micros(args.poll_us),
        request_response: !args.no_request_response,
        publish_subscribe: !args.no_stream,
    };
    let mut server = match IpcServer::bind(opts) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("vla-ipc-server: {e}");
            return ExitCode::from(1);
        }
    };
    static STOP: AtomicBool = AtomicBool::new(false);
    if args.exit_on_stdin_eof {
        std::thread::spawn(|| {
            let _ = std::io::copy(&mut std::io::stdin().lock(), &mut std::io::sink());
            tracing::info!("standard input closed; stopping");
            STOP.store(true, Ordering::Relaxed);
        });
    }
    let mut out = std::io::stdout();
    let _ = writeln!(out, "VLA_IPC_READY pid={} prefix={}", std::process::id(), args.service_prefix);
    let _ = out.flush();
    let stats = server.run(&mut policy, &STOP);
    // The reader of stdout may be gone at shutdown: never panic on a closed pipe.
    let _ = writeln!(
        out,
        "VLA_IPC_STATS requests={} request_errors={} frames={} frame_errors={} frames_dropped={} stale_published={} send_failures={} receive_failures={}",
        stats.requests,
        stats.request_errors,
        stats.frames,
        stats.frame_errors,
        stats.frames_dropped,
        stats.stale_published,
        stats.send_failures,
        stats.receive_failures
    );
    let _ = out.flush();
    ExitCode::SUCCESS
}
