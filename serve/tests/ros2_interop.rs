//! Interop tests of `vla-ros2-node` against DDS implementations this project did not write:
//! Eclipse Cyclone DDS (PyPI `cyclonedds==11.0.1`, Python) and eProsima Fast DDS (Debian
//! `libfastrtps-dev` 2.9 + `fastddsgen`, C++), plus malformed inputs, a 1000-request soak and a
//! round-trip benchmark (`#[ignore]`d; run with `--ignored ros2_bench`).
//!
//! Every test re-executes this test binary inside a private network namespace (`unshare --net
//! --mount`) with only loopback up (multicast on, `224.0.0.0/4` routed to `lo`) and a private
//! `/dev/shm`, under a hard `timeout`: nothing leaves loopback, nothing is left behind. Child
//! processes get `PR_SET_PDEATHSIG`, so they die with the test. The tests run one at a time (they
//! measure times on a 2-core machine).
//!
//! Peers: `serve/tests/peers/ros2/` (installed by `serve/tests/peers/setup.sh`). Python with
//! `cyclonedds` is found through `VLA_DDS_PYTHON`, `VLA_REF_PYTHON`, or the CI venv; the Fast DDS
//! peer is built on first use and cached under `target/tmp/`. `VLA_ROS2_SHOW_LOGS=1` prints the
//! node's and the peers' stderr (always printed when a test fails).
#![cfg(feature = "ros2")]

use std::collections::hash_map::DefaultHasher;
use std::fmt::Write as _;
use std::hash::{Hash, Hasher};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use vla_runtime::image::{PixelFormat, RgbImage};
use vla_runtime::{Action, Device, Policy};

const NETNS_ENV: &str = "VLA_ROS2_NETNS_TEST";
const INSTRUCTION: &str = "pick up the black bowl and place it on the plate";

// ---------------------------------------------------------------------------------------------
// Sandbox: re-exec inside a network namespace
// ---------------------------------------------------------------------------------------------

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Figures for the README and the report: written to the real stderr (not captured by libtest).
fn report(line: &str) {
    let _ = writeln!(std::io::stderr(), "[ros2] {line}");
}

/// Runs `body` inside a fresh network + mount namespace, bounded by `timeout_s`. Outside, this
/// spawns the test binary again for `name` and checks that it passed.
fn in_netns(name: &str, timeout_s: u64, body: impl FnOnce()) {
    if std::env::var(NETNS_ENV).as_deref() == Ok(name) {
        setup_namespace();
        body();
        return;
    }
    let _serial = serial();
    assert!(
        Command::new("unshare").arg("--version").output().is_ok_and(|o| o.status.success()),
        "`unshare` (util-linux) is required for the ROS 2 interop tests; never run them outside a namespace"
    );
    let exe = std::env::current_exe().unwrap();
    let mut cmd = Command::new("timeout");
    cmd.args(["--kill-after=5", &timeout_s.to_string(), "unshare"]);
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        cmd.arg("--map-root-user");
    }
    cmd.args(["--net", "--mount", "--propagation", "private", "--"])
        .arg(exe)
        .args([name, "--exact", "--nocapture", "--test-threads=1", "--include-ignored"])
        .env(NETNS_ENV, name);
    let t0 = Instant::now();
    let out = cmd.output().expect("spawning unshare");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    for line in text.lines() {
        match line.strip_prefix("[ros2] ") {
            Some(figure) => report(figure),
            None => println!("{line}"),
        }
    }
    let code = out.status.code();
    assert!(
        out.status.success(),
        "{name} failed inside its network namespace (exit {code:?}{}) after {:.1} s; output above",
        if code == Some(124) || code == Some(137) { ", TIMED OUT" } else { "" },
        t0.elapsed().as_secs_f64()
    );
}

fn sh(cmd: &[&str]) {
    let out = Command::new(cmd[0]).args(&cmd[1..]).output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(out.status.success(), "{cmd:?} failed: {}", String::from_utf8_lossy(&out.stderr));
}

fn setup_namespace() {
    sh(&["ip", "link", "set", "lo", "up"]);
    sh(&["ip", "link", "set", "lo", "multicast", "on"]);
    sh(&["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]);
    let links = Command::new("ip").args(["-o", "link", "show"]).output().unwrap();
    let links = String::from_utf8_lossy(&links.stdout);
    let others: Vec<&str> = links.lines().filter(|l| !l.contains(": lo:")).collect();
    assert!(others.is_empty(), "refusing to run: the namespace has interfaces besides lo: {others:?}");
    // Fast DDS writes its shared-memory transport files to /dev/shm: keep them private.
    sh(&["mount", "-t", "tmpfs", "-o", "size=256m,mode=1777", "vla-ros2-shm", "/dev/shm"]);
}

// ---------------------------------------------------------------------------------------------
// Processes
// ---------------------------------------------------------------------------------------------

/// A child that is killed when dropped, and when this process dies.
struct Proc {
    child: Child,
    name: &'static str,
    log: PathBuf,
}

impl Proc {
    fn spawn(name: &'static str, mut cmd: Command, log: PathBuf) -> Proc {
        let err = std::fs::File::create(&log).unwrap();
        cmd.stderr(err);
        // SAFETY: prctl is async-signal-safe; the closure allocates nothing.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        let child = cmd.spawn().unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Proc { child, name, log }
    }

    fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn signal(&self, sig: i32) {
        // SAFETY: plain kill(2) on our own child.
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// Waits for the exit, at most `limit`.
    fn wait_exit(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let t0 = Instant::now();
        while t0.elapsed() < limit {
            if let Some(s) = self.child.try_wait().unwrap() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    fn rss_kib(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).unwrap();
        let line = status.lines().find(|l| l.starts_with("VmRSS:")).expect("VmRSS in /proc/PID/status");
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        if std::thread::panicking() || std::env::var_os("VLA_ROS2_SHOW_LOGS").is_some() {
            eprintln!("----- {} stderr ({}) -----\n{}", self.name, self.log.display(), self.log_text());
        }
    }
}

/// Lines of a child's stdout, with a per-line deadline.
struct Lines {
    rx: mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Lines {
    fn new(child: &mut Child) -> Lines {
        let out = child.stdout.take().expect("piped stdout");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Lines { rx, seen: Vec::new() }
    }

    fn next(&mut self, limit: Duration) -> String {
        match self.rx.recv_timeout(limit) {
            Ok(line) => {
                if line.starts_with("error") {
                    panic!(
                        "peer reported: {line}\n(previous lines: {:?})",
                        self.seen.iter().rev().take(5).collect::<Vec<_>>()
                    );
                }
                self.seen.push(line.clone());
                line
            }
            Err(e) => panic!(
                "no line from the peer within {limit:?} ({e}); last lines: {:?}",
                self.seen.iter().rev().take(5).collect::<Vec<_>>()
            ),
        }
    }

    fn expect(&mut self, prefix: &str, limit: Duration) -> String {
        let line = self.next(limit);
        assert!(line.starts_with(prefix), "expected a `{prefix}` line from the peer, got {line:?}");
        line
    }
}

fn peers_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/ros2")
}

/// The Python that has `cyclonedds` installed.
fn python() -> PathBuf {
    let mut candidates: Vec<PathBuf> = Vec::new();
    for var in ["VLA_DDS_PYTHON", "VLA_REF_PYTHON"] {
        if let Ok(p) = std::env::var(var) {
            candidates.push(p.into());
        }
    }
    if let Ok(v) = std::env::var("VLA_CI_VENV") {
        candidates.push(Path::new(&v).join("bin/python"));
    }
    if let Ok(h) = std::env::var("HOME") {
        candidates.push(Path::new(&h).join(".cache/vla-edge/ci-venv/bin/python"));
    }
    for p in &candidates {
        let ok = Command::new(p)
            .args([
                "-c",
                "import cyclonedds.domain, importlib.metadata as m; assert m.version('cyclonedds') == '11.0.1'",
            ])
            .output()
            .is_ok_and(|o| o.status.success());
        if ok {
            return p.clone();
        }
    }
    panic!(
        "no Python with cyclonedds==11.0.1 among {candidates:?}: run `bash serve/tests/peers/setup.sh` \
         (or set VLA_DDS_PYTHON)"
    );
}

/// Builds the Fast DDS peer (fastddsgen + g++) once per source version, under target/tmp/.
fn fastdds_peer() -> PathBuf {
    let src = peers_dir().join("fastdds");
    let idl = src.join("ros2_msgs.idl");
    let cpp = src.join("fastdds_peer.cpp");
    let mut h = DefaultHasher::new();
    std::fs::read(&idl).unwrap().hash(&mut h);
    std::fs::read(&cpp).unwrap().hash(&mut h);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("fastdds-peer-{:016x}", h.finish()));
    let exe = dir.join("fastdds_peer");
    if exe.exists() {
        return exe;
    }
    let gen = dir.join("gen");
    std::fs::create_dir_all(&gen).unwrap();
    let run = |cmd: &mut Command, what: &str| {
        let out = cmd.output().unwrap_or_else(|e| {
            panic!("{what}: {e} (install the peers with `bash serve/tests/peers/setup.sh`: libfastrtps-dev fastddsgen g++)")
        });
        assert!(
            out.status.success(),
            "{what} failed:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run(Command::new("fastddsgen").args(["-replace", "-d"]).arg(&gen).arg(&idl), "fastddsgen");
    let tmp = dir.join("fastdds_peer.tmp");
    run(
        Command::new("g++")
            .args(["-O1", "-std=c++17", "-I"])
            .arg(&gen)
            .arg("-o")
            .arg(&tmp)
            .arg(&cpp)
            .arg(gen.join("ros2_msgs.cxx"))
            .arg(gen.join("ros2_msgsPubSubTypes.cxx"))
            .args(["-lfastrtps", "-lfastcdr"]),
        "g++ (Fast DDS peer)",
    );
    std::fs::rename(&tmp, &exe).unwrap();
    exe
}

// ---------------------------------------------------------------------------------------------
// The scenario: model, frames, node, expectations
// ---------------------------------------------------------------------------------------------

struct Topics {
    image: &'static str,
    instruction: &'static str,
    twist: &'static str,
    gripper: &'static str,
    action: &'static str,
}

const TOPICS: Topics = Topics {
    image: "/cam/front/image_raw",
    instruction: "/vla/instruction",
    twist: "/servo_node/delta_twist_cmds",
    gripper: "/vla/gripper_command",
    action: "/vla/action",
};

/// One frame as sent over the wire, and the RGB image the policy should see.
struct TestFrame {
    encoding: &'static str,
    width: u32,
    height: u32,
    step: u32,
    file: PathBuf,
    rgb: RgbImage,
}

impl TestFrame {
    fn step_line(&self, mode: &str) -> String {
        format!("image {} {} {} {} {} {mode}", self.encoding, self.width, self.height, self.step, self.file.display())
    }
}

fn lcg_bytes(seed: u64, n: usize) -> Vec<u8> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 56) as u8
        })
        .collect()
}

fn make_frame(dir: &Path, seed: u64, encoding: &'static str, width: u32, height: u32, pad: u32) -> TestFrame {
    let format = PixelFormat::from_ros_encoding(encoding).unwrap();
    let step = width * format.bytes_per_pixel() as u32 + pad;
    let data = lcg_bytes(seed, (step * height) as usize);
    let rgb = RgbImage::from_raw(width, height, format, step as usize, &data).unwrap();
    let file = dir.join(format!("frame-{seed}-{encoding}-{width}x{height}.raw"));
    std::fs::write(&file, &data).unwrap();
    TestFrame { encoding, width, height, step, file, rgb }
}

/// Tiny model + a few frames of each accepted encoding.
struct Fixture {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    model: PathBuf,
    frames: Vec<TestFrame>,
}

fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    let model = dir.join("tiny");
    vla_tools::tiny::write_tiny(&model, 0, vla_tools::tiny::Variant::Dense).unwrap();
    let frames = vec![
        make_frame(&dir, 1, "rgb8", 224, 224, 0),
        make_frame(&dir, 2, "bgr8", 160, 120, 0),
        make_frame(&dir, 3, "rgba8", 96, 64, 8),
        make_frame(&dir, 4, "rgb8", 320, 240, 4),
    ];
    Fixture { _tmp: tmp, dir, model, frames }
}

/// What the policy gives for each frame, computed here with the public API.
fn expected_actions(model: &Path, frames: &[TestFrame], instruction: &str) -> Vec<Action> {
    let mut policy = Policy::load(model, Device::Cpu).unwrap();
    frames
        .iter()
        .map(|f| {
            let a = policy.predict(&f.rgb, instruction).unwrap();
            assert!(
                a.values[..6].iter().any(|v| *v != 0.0),
                "the peers tell actions from stops by a non-zero twist; this frame's action is all zero"
            );
            a
        })
        .collect()
}

struct NodeConfig {
    period_s: f64,
    watchdog_s: f64,
    scale: f64,
    frame_id: &'static str,
    domain: u16,
    /// Pass the domain as ROS_DOMAIN_ID instead of --domain-id.
    domain_from_env: bool,
    /// Put the parameters into a YAML file passed with --params.
    params_file: bool,
}

impl Default for NodeConfig {
    fn default() -> Self {
        NodeConfig {
            period_s: 0.05,
            // Above the tiny model's inference time even on a loaded 2-core machine: a frame that
            // goes stale during inference is (rightly) never acted on.
            watchdog_s: 1.5,
            scale: 0.5,
            frame_id: "panda_link0",
            domain: 17,
            domain_from_env: false,
            params_file: false,
        }
    }
}

fn spawn_node(fx: &Fixture, cfg: &NodeConfig) -> Proc {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vla-ros2-node"));
    let params: Vec<(&str, String)> = vec![
        ("model_dir", fx.model.display().to_string()),
        ("image_topic", TOPICS.image.into()),
        ("instruction_topic", TOPICS.instruction.into()),
        ("twist_topic", TOPICS.twist.into()),
        ("gripper_topic", TOPICS.gripper.into()),
        ("action_topic", TOPICS.action.into()),
        ("control_period", cfg.period_s.to_string()),
        ("watchdog_timeout", cfg.watchdog_s.to_string()),
        ("velocity_scale", cfg.scale.to_string()),
        ("frame_id", cfg.frame_id.into()),
    ];
    if cfg.params_file {
        let mut yaml = String::from("# written by ros2_interop.rs\nvla_policy:\n  ros__parameters:\n");
        for (k, v) in &params {
            writeln!(yaml, "    {k}: \"{v}\"").unwrap();
        }
        // Numbers as numbers (the strings above would not parse as f64).
        let yaml = yaml
            .lines()
            .map(|l| {
                for k in ["control_period", "watchdog_timeout", "velocity_scale"] {
                    if l.trim_start().starts_with(&format!("{k}:")) {
                        return l.replace('"', "");
                    }
                }
                l.to_string()
            })
            .collect::<Vec<_>>()
            .join("\n");
        let path = fx.dir.join("params.yaml");
        std::fs::write(&path, yaml + "\n").unwrap();
        cmd.arg("--params").arg(path);
    } else {
        for (k, v) in &params {
            cmd.arg(format!("--{}", k.replace('_', "-"))).arg(v);
        }
    }
    if cfg.domain_from_env {
        cmd.env("ROS_DOMAIN_ID", cfg.domain.to_string());
    } else {
        cmd.env_remove("ROS_DOMAIN_ID").arg("--domain-id").arg(cfg.domain.to_string());
    }
    cmd.env("ROS_DISTRO", "jazzy").env("RUST_LOG", "info,rustdds=warn,ros2_client=warn");
    cmd.stdout(Stdio::null());
    Proc::spawn("vla-ros2-node", cmd, fx.dir.join("node.log"))
}

enum PeerKind {
    Cyclone,
    FastDds,
}

fn spawn_peer(kind: PeerKind, fx: &Fixture, domain: u16, script: &str) -> (Proc, Lines) {
    let path = fx.dir.join("peer-script.txt");
    std::fs::write(&path, script).unwrap();
    let (name, mut cmd) = match kind {
        PeerKind::Cyclone => {
            let mut c = Command::new(python());
            c.arg("-u").arg(peers_dir().join("cyclone_peer.py"));
            ("cyclone peer", c)
        }
        PeerKind::FastDds => ("fastdds peer", Command::new(fastdds_peer())),
    };
    cmd.arg(domain.to_string()).arg(&path).stdout(Stdio::piped());
    let mut p = Proc::spawn(name, cmd, fx.dir.join("peer.log"));
    let lines = Lines::new(&mut p.child);
    (p, lines)
}

fn script_header(image_qos: &str) -> String {
    let mut s = String::new();
    for (role, t) in [
        ("image", TOPICS.image),
        ("instruction", TOPICS.instruction),
        ("twist", TOPICS.twist),
        ("gripper", TOPICS.gripper),
        ("action", TOPICS.action),
    ] {
        writeln!(s, "topic {role} {t}").unwrap();
    }
    writeln!(s, "image_qos {image_qos}\nconnect").unwrap();
    s
}

/// A parsed `action` line.
#[derive(Debug)]
struct Reply {
    rtt_ms: f64,
    retries: u32,
    twist: [f64; 6],
    frame: String,
    stamp_sec: i64,
    gripper: f64,
    raw: Vec<f64>,
}

fn parse_reply(line: &str) -> Reply {
    let w: Vec<&str> = line.split_whitespace().collect();
    let at = |key: &str| w.iter().position(|x| *x == key).unwrap_or_else(|| panic!("no `{key}` in {line:?}"));
    let f = |i: usize| -> f64 { w[i].parse().unwrap_or_else(|_| panic!("bad float {:?} in {line:?}", w[i])) };
    let t = at("twist");
    let r = at("raw");
    let n: usize = w[r + 1].parse().unwrap();
    Reply {
        rtt_ms: f(at("rtt_ms") + 1),
        retries: w[at("retries") + 1].parse().unwrap(),
        twist: std::array::from_fn(|k| f(t + 1 + k)),
        frame: w[at("frame") + 1].to_string(),
        stamp_sec: w[at("stamp") + 1].parse().unwrap(),
        gripper: f(at("gripper") + 1),
        raw: (0..n).map(|k| f(r + 2 + k)).collect(),
    }
}

/// Checks one reply against the action computed here: the twist is exactly
/// `delta * scale / period` (f64, same order of operations as the node), the gripper exactly the 7th
/// value, the raw action exactly the values rounded to f32.
fn check_reply(reply: &Reply, want: &Action, cfg: &NodeConfig, what: &str) {
    let period = Duration::from_secs_f64(cfg.period_s).as_secs_f64();
    for k in 0..6 {
        let expect = want.values[k] * cfg.scale / period;
        assert_eq!(reply.twist[k], expect, "{what}: twist component {k}: got {}, want {expect}", reply.twist[k]);
    }
    assert_eq!(reply.gripper, want.values[6], "{what}: gripper");
    assert_eq!(reply.raw.len(), 7, "{what}: raw action length");
    for k in 0..7 {
        assert_eq!(reply.raw[k] as f32, want.values[k] as f32, "{what}: raw action {k}");
        assert_eq!(reply.raw[k], (want.values[k] as f32) as f64, "{what}: raw action {k} is not an f32 value");
    }
    assert_eq!(reply.frame, cfg.frame_id, "{what}: header frame_id");
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs() as i64;
    assert!((reply.stamp_sec - now).abs() <= 60, "{what}: header stamp {} is not the current time", reply.stamp_sec);
}

/// `(frames, actions)` from the node's `stopped` summary line.
fn summary_counts(log: &str) -> (u64, u64) {
    let line = log
        .lines()
        .find(|l| l.contains(" stopped ") && l.contains("actions="))
        .unwrap_or_else(|| panic!("no summary line:\n{log}"));
    let get = |key: &str| -> u64 {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(key))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {key} in {line}"))
    };
    (get("frames="), get("actions="))
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let idx = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[idx.min(sorted.len() - 1)]
}

/// Common closed loop: instruction, every frame twice (exact values), the watchdog stop; then
/// `extra` steps, left to the caller.
fn closed_loop(
    kind: PeerKind,
    label: &str,
    cfg: &NodeConfig,
    image_qos: &str,
    extra: impl Fn(&Fixture) -> String,
) -> (Fixture, Proc, Proc, Lines) {
    let fx = fixture();
    let want = expected_actions(&fx.model, &fx.frames, INSTRUCTION);
    let node = spawn_node(&fx, cfg);
    let mut script = script_header(image_qos);
    writeln!(script, "instruction {INSTRUCTION}").unwrap();
    let order: Vec<usize> = (0..fx.frames.len()).chain(0..fx.frames.len()).collect();
    for &i in &order {
        writeln!(script, "{}", fx.frames[i].step_line("expect")).unwrap();
    }
    writeln!(script, "watchdog 5000").unwrap();
    script.push_str(&extra(&fx));
    let (peer, mut lines) = spawn_peer(kind, &fx, cfg.domain, &script);
    lines.expect("connected", Duration::from_secs(30));
    let mut rtts = Vec::new();
    for (n, &i) in order.iter().enumerate() {
        let reply = parse_reply(&lines.expect("action", Duration::from_secs(45)));
        check_reply(&reply, &want[i], cfg, &format!("{label} reply {n} (frame {i}, {})", fx.frames[i].encoding));
        rtts.push(reply.rtt_ms);
    }
    let wd: f64 =
        lines.expect("watchdog_ms", Duration::from_secs(10)).split_whitespace().nth(1).unwrap().parse().unwrap();
    let (lo, hi) = (cfg.watchdog_s * 1e3 - 50.0, (cfg.watchdog_s + cfg.period_s) * 1e3 + 400.0);
    assert!(
        wd >= lo && wd <= hi,
        "{label}: the zero twist came {wd:.1} ms after the last frame; the watchdog is {} ms (allowed {lo:.0}..{hi:.0})",
        cfg.watchdog_s * 1e3
    );
    rtts.sort_by(f64::total_cmp);
    report(&format!(
        "{label}: {} replies exact; watchdog zero twist {wd:.1} ms after the last frame (watchdog {} ms, period {} ms); \
         peer round trip incl. inference median {:.2} ms",
        order.len(),
        cfg.watchdog_s * 1e3,
        cfg.period_s * 1e3,
        percentile(&rtts, 0.5)
    ));
    (fx, node, peer, lines)
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

/// (a) Cyclone DDS (Python): best-effort camera frames of all three encodings, exact values, the
/// watchdog stop, then SIGTERM while frames stream: the last twist the peer sees is zero.
#[test]
fn ros2_cyclone_closed_loop() {
    in_netns("ros2_cyclone_closed_loop", 120, || {
        let cfg = NodeConfig { params_file: true, ..Default::default() };
        // Then frames at 20 Hz until the node leaves (at most 20 s).
        let stream = |fx: &Fixture| fx.frames[0].step_line("").replacen("image", "stream", 1) + "20 20\n";
        let (_fx, mut node, _peer, mut lines) = closed_loop(PeerKind::Cyclone, "cyclone", &cfg, "best_effort", stream);
        // Shutdown while acting.
        lines.expect("streaming", Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(200));
        node.signal(libc::SIGTERM);
        let status = node.wait_exit(Duration::from_secs(10)).expect("the node did not exit within 10 s of SIGTERM");
        assert!(status.success(), "node exit status after SIGTERM: {status:?}");
        let s = lines.expect("stream", Duration::from_secs(30));
        let w: Vec<&str> = s.split_whitespace().collect();
        let actions: u32 = w[2].parse().unwrap();
        assert!(actions >= 3, "only {actions} actions while streaming: {s}");
        assert_eq!(w[4], "1", "the last twist before the node left must be zero: {s}");
        assert_eq!(w[6], "1", "the peer did not see the node leave: {s}");
        lines.expect("done", Duration::from_secs(10));
        let log = node.log_text();
        assert!(log.contains("shutdown: zero twist published"), "node log:\n{log}");
        report(&format!("cyclone: SIGTERM while streaming ({actions} actions): last twist zero, node exit 0"));
    });
}

/// (b) Fast DDS (C++): reliable frames, domain id from ROS_DOMAIN_ID, exact values, watchdog stop,
/// SIGINT exits cleanly.
#[test]
fn ros2_fastdds_closed_loop() {
    let _ = fastdds_peer(); // build outside the namespace (and outside the time bound)
    in_netns("ros2_fastdds_closed_loop", 120, || {
        let cfg = NodeConfig { domain: 23, domain_from_env: true, ..Default::default() };
        let (_fx, mut node, _peer, mut lines) =
            closed_loop(PeerKind::FastDds, "fastdds", &cfg, "reliable", |_| String::new());
        lines.expect("done", Duration::from_secs(10));
        node.signal(libc::SIGINT);
        let status = node.wait_exit(Duration::from_secs(10)).expect("the node did not exit within 10 s of SIGINT");
        assert!(status.success(), "node exit status after SIGINT: {status:?}");
    });
}

/// Malformed inputs each give a warning and the node keeps serving; stale frames are never acted
/// on; a rejected instruction holds the node until a valid one arrives.
#[test]
fn ros2_malformed_inputs() {
    in_netns("ros2_malformed_inputs", 120, || {
        let cfg = NodeConfig { watchdog_s: 1.0, ..Default::default() };
        let fx = fixture();
        let want = expected_actions(&fx.model, &fx.frames[..1], INSTRUCTION);
        let mut node = spawn_node(&fx, &cfg);
        let good = &fx.frames[0];
        let mut s = script_header("best_effort");
        // No instruction yet: a valid frame gets no action, and goes stale (watchdog 1 s) before
        // the instruction arrives.
        writeln!(s, "{}", good.step_line("none 1300")).unwrap();
        writeln!(s, "instruction {INSTRUCTION}").unwrap();
        writeln!(s, "sleep 200").unwrap();
        // Malformed frames (each: no action, a warning).
        let bad = [
            "image mono8 224 224 224 zeros:50176 none 300",   // encoding not accepted
            "image 16UC1 224 224 448 zeros:100352 none 300",  // encoding not accepted
            "image rgb8 224 224 672 zeros:1000 none 300",     // data shorter than step * height
            "image rgb8 0 0 0 zeros:0 none 300",              // zero-sized
            "image rgb8 8192 8192 24576 zeros:64 none 300",   // huge declared, tiny data
            "image rgb8 16384 16384 49152 zeros:64 none 300", // over the pixel limit
            "image rgb8 224 224 600 zeros:150528 none 300",   // step shorter than a row
        ];
        for b in bad {
            writeln!(s, "{b}").unwrap();
        }
        writeln!(s, "{}", good.step_line("expect")).unwrap(); // still serving
                                                              // An instruction the node accepts (<= 4096 bytes) but the policy cannot take (more prompt
                                                              // tokens than planned): the inference fails, a zero twist follows at once, no action.
        writeln!(s, "instruction_repeat 1300 xy.").unwrap();
        writeln!(s, "sleep 200").unwrap();
        writeln!(s, "{}", good.step_line("none 400")).unwrap();
        // Empty instruction: rejected, the node holds.
        writeln!(s, "instruction ").unwrap();
        writeln!(s, "sleep 200").unwrap();
        writeln!(s, "{}", good.step_line("none 400")).unwrap();
        // 100 kB instruction: rejected, the node holds.
        writeln!(s, "instruction_repeat 100000 x").unwrap();
        writeln!(s, "sleep 200").unwrap();
        writeln!(s, "{}", good.step_line("none 400")).unwrap();
        // The pending frame above goes stale before the next instruction: never acted on.
        writeln!(s, "sleep 1300").unwrap();
        writeln!(s, "instruction {INSTRUCTION}").unwrap();
        writeln!(s, "sleep 500").unwrap();
        writeln!(s, "{}", good.step_line("expect")).unwrap();
        let (_peer, mut lines) = spawn_peer(PeerKind::Cyclone, &fx, cfg.domain, &s);
        lines.expect("connected", Duration::from_secs(30));
        assert!(
            lines.expect("none", Duration::from_secs(10)).starts_with("none 0 ok "),
            "a frame without instruction was acted on"
        );
        for (k, b) in bad.iter().enumerate() {
            let l = lines.expect("none", Duration::from_secs(10));
            assert!(l.starts_with(&format!("none {} ok ", k + 1)), "malformed frame acted on: {b}: {l}");
        }
        check_reply(
            &parse_reply(&lines.expect("action", Duration::from_secs(45))),
            &want[0],
            &cfg,
            "after malformed frames",
        );
        let failed = lines.expect("none", Duration::from_secs(10));
        assert!(failed.starts_with(&format!("none {} ok ", bad.len() + 1)), "acted on a failed inference: {failed}");
        let zero_ms: f64 = failed.rsplit(' ').next().unwrap().parse().unwrap();
        assert!(
            (0.0..cfg.watchdog_s * 1e3).contains(&zero_ms),
            "no zero twist before the watchdog after a failed inference: {failed}"
        );
        assert!(
            lines.expect("none", Duration::from_secs(10)).starts_with(&format!("none {} ok ", bad.len() + 2)),
            "acted after an empty instruction"
        );
        assert!(
            lines.expect("none", Duration::from_secs(10)).starts_with(&format!("none {} ok ", bad.len() + 3)),
            "acted after a 100 kB instruction"
        );
        // The stale frame: the next action line must be the reply to the fresh frame sent after
        // the instruction, not an action on the stale one (which would have shown up as an extra
        // action before, breaking the peer's count; check the node's counters too).
        check_reply(
            &parse_reply(&lines.expect("action", Duration::from_secs(45))),
            &want[0],
            &cfg,
            "after rejected instructions",
        );
        lines.expect("done", Duration::from_secs(10));
        node.signal(libc::SIGTERM);
        assert!(node.wait_exit(Duration::from_secs(10)).is_some_and(|s| s.success()), "node did not exit cleanly");
        let log = node.log_text();
        let rejected_images = log.matches("rejected image").count();
        let rejected_instructions = log.matches("rejected instruction").count();
        assert_eq!(rejected_images, bad.len(), "one warning per malformed frame; node log:\n{log}");
        assert_eq!(rejected_instructions, 2, "one warning per rejected instruction; node log:\n{log}");
        for needle in [
            "unsupported encoding \"mono8\"",
            "unsupported encoding \"16UC1\"",
            "zero-sized",
            "more than",
            "step 600 is shorter",
        ] {
            assert!(log.contains(needle), "no `{needle}` in the node log:\n{log}");
        }
        assert!(log.contains("empty instruction") && log.contains("instruction of 100000 bytes"), "node log:\n{log}");
        assert!(log.contains("inference failed") && log.contains("tokens"), "node log:\n{log}");
        assert!(
            log.lines().any(|l| l.contains(" stopped ") && l.split_whitespace().any(|w| w == "failures=1")),
            "node log:\n{log}"
        );
        let (_, actions) = summary_counts(&log);
        assert_eq!(actions, 2, "exactly two actions (the stale frames were not acted on)");
        report(&format!(
            "malformed: {} bad frames + 2 bad instructions rejected with warnings, a failed inference answered by a zero twist \
             after {zero_ms:.1} ms, stale frames dropped, node kept serving",
            bad.len()
        ));
    });
}

/// 1000 requests over ROS 2 (Cyclone DDS peer): every reply arrives and is exact. The node's RSS
/// is recorded after the warm-up (50), half way (500) and at the end (1000); it must not grow by more
/// than 16 MiB overall, nor by more than 4 MiB over the second half (a leak grows linearly).
#[test]
fn ros2_soak_1000() {
    // ~110 ms a request on an idle 2-core machine (debug build; the tiny model's inference is
    // ~100 ms): about 2 minutes. The bound leaves room for a loaded machine.
    in_netns("ros2_soak_1000", 900, || {
        const N: usize = 1000;
        const WARMUP: usize = 50;
        let cfg = NodeConfig { period_s: 0.002, watchdog_s: 2.0, ..Default::default() };
        let fx = fixture();
        let want = expected_actions(&fx.model, &fx.frames, INSTRUCTION);
        let node = spawn_node(&fx, &cfg);
        let mut s = script_header("best_effort");
        writeln!(s, "instruction {INSTRUCTION}").unwrap();
        for k in 0..N {
            writeln!(s, "{}", fx.frames[k % fx.frames.len()].step_line("expect")).unwrap();
        }
        let (_peer, mut lines) = spawn_peer(PeerKind::Cyclone, &fx, cfg.domain, &s);
        lines.expect("connected", Duration::from_secs(30));
        let t0 = Instant::now();
        let (mut rss_warm, mut rss_half) = (0, 0);
        let mut retries = 0;
        let mut rtts = Vec::with_capacity(N);
        for k in 0..N {
            let reply = parse_reply(&lines.expect("action", Duration::from_secs(45)));
            check_reply(&reply, &want[k % fx.frames.len()], &cfg, &format!("soak reply {k}"));
            retries += reply.retries;
            rtts.push(reply.rtt_ms);
            if k + 1 == WARMUP {
                rss_warm = node.rss_kib();
            }
            if k + 1 == N / 2 {
                rss_half = node.rss_kib();
            }
            if (k + 1) % 100 == 0 {
                println!("soak: {} replies after {:.1} s", k + 1, t0.elapsed().as_secs_f64());
            }
        }
        let rss_end = node.rss_kib();
        lines.expect("done", Duration::from_secs(10));
        rtts.sort_by(f64::total_cmp);
        let growth = rss_end as i64 - rss_warm as i64;
        let growth_2nd = rss_end as i64 - rss_half as i64;
        report(&format!(
            "soak: {N} requests, {N} exact replies, {retries} re-sent frames, {:.1} s; node VmRSS after {WARMUP}: {rss_warm} kB, \
             after {}: {rss_half} kB, after {N}: {rss_end} kB (growth {growth} kB, second half {growth_2nd} kB); \
             round trip incl. inference median {:.2} ms p99 {:.2} ms",
            t0.elapsed().as_secs_f64(),
            N / 2,
            percentile(&rtts, 0.5),
            percentile(&rtts, 0.99)
        ));
        assert!(growth < 16 * 1024, "node RSS grew by {growth} kB over {N} requests ({rss_warm} -> {rss_end} kB)");
        assert!(growth_2nd < 4 * 1024, "node RSS grew by {growth_2nd} kB over the last {} requests", N / 2);
        assert!(retries <= 5, "{retries} frames had to be re-sent (best-effort frames lost on loopback)");
        // No lost responses, from the node's side: every frame it accepted was answered.
        node.signal(libc::SIGTERM);
        let mut node = node;
        assert!(node.wait_exit(Duration::from_secs(10)).is_some_and(|s| s.success()), "node did not exit cleanly");
        let (frames, actions) = summary_counts(&node.log_text());
        assert_eq!(frames, actions, "accepted frames vs published actions");
        assert!(actions >= N as u64 && actions <= (N as u32 + retries) as u64, "{actions} actions for {N} requests");
    });
}

/// Benchmark: ROS 2 loopback round trip for a 224x224 rgb8 frame through the node (in-process,
/// real DDS over loopback UDP, a Rust ros2-client peer), with each request's inference time
/// subtracted. `cargo test -p vla-serve --features ros2 --release --test ros2_interop -- --ignored ros2_bench`
#[test]
#[ignore = "benchmark; run with --ignored"]
fn ros2_bench_round_trip() {
    in_netns("ros2_bench_round_trip", 300, bench::run);
}

mod bench {
    use super::*;
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;

    use ros2_client::qos::{History, Reliability, WhenFull};
    use ros2_client::{Context, ContextOptions, Name, NodeName, NodeOptions, QosProfile};
    use vla_serve::ros2::msgs::{Float32MultiArray, Header, Image, RosType, StringMsg, Time};
    use vla_serve::ros2::{NodeStats, ParamOverrides, RunOptions};

    pub fn run() {
        let n: usize = std::env::var("VLA_BENCH_N").ok().and_then(|s| s.parse().ok()).unwrap_or(500);
        let fx = fixture();
        let frame = &fx.frames[0];
        assert_eq!((frame.width, frame.height, frame.encoding), (224, 224, "rgb8"));
        let data = std::fs::read(&frame.file).unwrap();
        let params = ParamOverrides {
            model_dir: Some(fx.model.clone()),
            image_topic: Some(TOPICS.image.into()),
            action_topic: Some(TOPICS.action.into()),
            instruction_topic: Some(TOPICS.instruction.into()),
            control_period: Some(0.001),
            watchdog_timeout: Some(5.0),
            domain_id: Some(31),
            ..Default::default()
        }
        .resolve(None)
        .unwrap();
        let policy = vla_serve::ros2::load_policy(&params).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(NodeStats::default()));
        let node_thread = {
            let (params, stop, stats) = (params.clone(), stop.clone(), stats.clone());
            std::thread::spawn(move || {
                vla_serve::ros2::run(&params, policy, stop, stats, RunOptions { record_inference_times: true }).unwrap()
            })
        };

        let ctx = Context::with_options(ContextOptions::new().domain_id(31)).unwrap();
        let mut peer = ctx
            .new_node(
                NodeName::new("/bench", "peer").unwrap(),
                NodeOptions::new().enable_rosout(false).start_parameter_services(false),
            )
            .unwrap();
        let reliable = QosProfile::subscription_default()
            .reliability(Reliability::Reliable { when_full: WhenFull::Wait(Duration::from_millis(100)) })
            .history(History::KeepLast { depth: 10 });
        let t_img = peer.create_topic(&Name::parse(TOPICS.image).unwrap(), Image::type_name(), &reliable).unwrap();
        let t_ins =
            peer.create_topic(&Name::parse(TOPICS.instruction).unwrap(), StringMsg::type_name(), &reliable).unwrap();
        let t_act =
            peer.create_topic(&Name::parse(TOPICS.action).unwrap(), Float32MultiArray::type_name(), &reliable).unwrap();
        let p_img = peer.create_publisher::<Image>(&t_img, Some(reliable.clone())).unwrap();
        let p_ins = peer.create_publisher::<StringMsg>(&t_ins, Some(reliable.clone())).unwrap();
        let s_act = peer.create_subscription::<Float32MultiArray>(&t_act, Some(reliable.clone())).unwrap();
        let msg = || Image {
            header: Header { stamp: Time::now(), frame_id: "camera".into() },
            height: 224,
            width: 224,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 224 * 3,
            data: data.clone(),
        };
        let wait_action = |limit: Duration| -> Option<Instant> {
            let t0 = Instant::now();
            while t0.elapsed() < limit {
                if let Ok(Some(_)) = s_act.take() {
                    return Some(Instant::now());
                }
                std::thread::sleep(Duration::from_micros(50));
            }
            None
        };
        // Warm up until a first action arrives (matching both ways), then the grace period.
        let t0 = Instant::now();
        loop {
            p_ins.publish(StringMsg { data: INSTRUCTION.into() }).unwrap();
            p_img.publish(msg()).unwrap();
            if wait_action(Duration::from_millis(300)).is_some() {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(20), "no action within 20 s");
        }
        std::thread::sleep(Duration::from_millis(300));
        while s_act.take().ok().flatten().is_some() {}
        for _ in 0..20 {
            p_img.publish(msg()).unwrap();
            wait_action(Duration::from_secs(5)).expect("warm-up reply");
        }
        let skip = stats.lock().unwrap().inference_ms.len();
        let mut rtt = Vec::with_capacity(n);
        for k in 0..n {
            let m = msg();
            let t = Instant::now();
            p_img.publish(m).unwrap();
            let got = wait_action(Duration::from_secs(5)).unwrap_or_else(|| panic!("request {k}: no reply"));
            rtt.push((got - t).as_secs_f64() * 1e3);
            std::thread::sleep(Duration::from_millis(2)); // keep requests one period apart
        }
        stop.store(true, std::sync::atomic::Ordering::SeqCst);
        node_thread.join().unwrap();
        let infer: Vec<f64> = stats.lock().unwrap().inference_ms[skip..].to_vec();
        assert_eq!(infer.len(), n, "one inference per request");
        let mut over: Vec<f64> = rtt.iter().zip(&infer).map(|(r, i)| r - i).collect();
        let (mut rtt_s, mut inf_s) = (rtt.clone(), infer.clone());
        rtt_s.sort_by(f64::total_cmp);
        inf_s.sort_by(f64::total_cmp);
        over.sort_by(f64::total_cmp);
        let profile = if cfg!(debug_assertions) { "debug" } else { "release" };
        report(&format!(
            "bench ({profile}, {n} requests, 224x224 rgb8, tiny model): round trip median {:.3} ms p99 {:.3} ms; \
             inference median {:.3} ms p99 {:.3} ms; transport overhead (round trip - inference, per request) \
             median {:.3} ms p99 {:.3} ms",
            percentile(&rtt_s, 0.5),
            percentile(&rtt_s, 0.99),
            percentile(&inf_s, 0.5),
            percentile(&inf_s, 0.99),
            percentile(&over, 0.5),
            percentile(&over, 0.99)
        ));
    }
}
