//! `vla-ros2-node`: serves an OpenVLA policy as a ROS 2 node (see `vla_serve::ros2`).
//!
//! ```text
//! vla-ros2-node --model-dir models/openvla-7b --unnorm-key bridge_orig --image-topic /camera/color/image_raw
//! vla-ros2-node --params vla_policy.yaml --domain-id 3
//! ```
//! SIGINT or SIGTERM publishes a zero twist and exits 0. Logging: `RUST_LOG` (default
//! `info,rustdds=warn,ros2_client=warn`).
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, LazyLock, Mutex};

use clap::Parser;
use tracing::{error, info};
use vla_serve::ros2::{self, ParamOverrides, RunOptions};

#[derive(Parser, Debug)]
#[command(name = "vla-ros2-node", version, about = "Serve an OpenVLA policy as a ROS 2 node (MoveIt Servo twists)")]
struct Cli {
    /// Parameters file (YAML or JSON; flat, or `<node>: ros__parameters: ...`). Flags override it.
    #[arg(long, value_name = "FILE")]
    params: Option<PathBuf>,
    #[command(flatten)]
    overrides: ParamOverrides,
}

static STOP: LazyLock<Arc<AtomicBool>> = LazyLock::new(|| Arc::new(AtomicBool::new(false)));

extern "C" fn on_signal(_: libc::c_int) {
    // Only an atomic store: async-signal-safe (STOP is initialised before the handler is installed).
    if let Some(flag) = LazyLock::get(&STOP) {
        flag.store(true, Ordering::SeqCst);
    }
}

fn install_signal_handlers() {
    LazyLock::force(&STOP);
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only performs an atomic store.
        unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, std::ptr::null_mut());
        }
    }
}

fn main() -> ExitCode {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,rustdds=warn,ros2_client=warn"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let cli = Cli::parse();
    let file = match &cli.params {
        Some(path) => match ParamOverrides::from_file(path) {
            Ok(o) => o,
            Err(e) => {
                error!("{e}");
                return ExitCode::from(2);
            }
        },
        None => ParamOverrides::default(),
    };
    let params = match file.merged(cli.overrides).resolve(std::env::var("ROS_DOMAIN_ID").ok().as_deref()) {
        Ok(p) => p,
        Err(e) => {
            error!("{e}");
            return ExitCode::from(2);
        }
    };
    install_signal_handlers();
    let policy = match ros2::load_policy(&params) {
        Ok(p) => p,
        Err(e) => {
            error!("{e}");
            return ExitCode::from(1);
        }
    };
    info!(model = %params.model_dir.display(), device = %params.device, unnorm_key = policy.unnorm_key(), "policy ready");
    let stats = Arc::new(Mutex::new(ros2::NodeStats::default()));
    match ros2::run(&params, policy, STOP.clone(), stats.clone(), RunOptions::default()) {
        Ok(()) => {
            let s = stats.lock().unwrap();
            info!(
                frames = s.frames_accepted,
                rejected = s.frames_rejected,
                inferences = s.inferences,
                failures = s.inference_failures,
                actions = s.actions_published,
                stops = s.stops_published,
                "stopped"
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            error!("{e}");
            ExitCode::from(1)
        }
    }
}
