//! iceoryx2 interop: `vla-ipc-server` against the official `iceoryx2` Python package of the same
//! release (PyPI `iceoryx2==0.10.0`, crate `=0.10.0`), on the tiny model.
//!
//! Needs `VLA_IPC_PYTHON`: a Python with `iceoryx2==0.10.0` and numpy (`.ci/run` installs them):
//! ```text
//! python3 -m venv .venv && .venv/bin/pip install iceoryx2==0.10.0 numpy==2.4.6
//! VLA_IPC_PYTHON=$PWD/.venv/bin/python cargo test -p vla-serve --features ipc --test ipc_interop -- --nocapture
//! ```
//! Isolation: every test re-runs itself inside `unshare --mount` with a private tmpfs on
//! `/dev/shm` (nothing reaches or stays on the host's), plus a unique iceoryx2 prefix and root
//! path in its temporary directory. Where namespaces are not available the tests fail, unless
//! `VLA_IPC_SHARED_SHM=1` opts into prefix + root-path isolation only (then the test removes
//! `/dev/shm/<prefix>*` afterwards). Every process is bounded in time.
//!
//! Figures (RSS before/after the soak, round-trip benchmark) are printed as `IPC_SOAK`,
//! `IPC_BENCH` lines.
#![cfg(feature = "ipc")]

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use vla_runtime::image::RgbImage;
use vla_runtime::{Device, Policy};
use vla_serve::ipc::{encoding, FrameSpec, IpcClient, Status, ACTION_DIM};

const IN_NS: &str = "VLA_IPC_IN_NAMESPACE";
const DONE: &str = "VLA_IPC_DONE_FILE";
const SERVER: &str = env!("CARGO_BIN_EXE_vla-ipc-server");
static SERIAL: Mutex<()> = Mutex::new(());

fn peer_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peers/ipc/vla_ipc_peer.py")
}

fn python() -> PathBuf {
    match std::env::var_os("VLA_IPC_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => panic!(
            "VLA_IPC_PYTHON is not set: point it at a Python with the official iceoryx2 package of the crate's exact \
             version and numpy, e.g. `python3 -m venv .venv && .venv/bin/pip install iceoryx2==0.10.0 numpy==2.4.6`, \
             then VLA_IPC_PYTHON=$PWD/.venv/bin/python (.ci/run does this)"
        ),
    }
}

/// Runs the calling test's body in a private mount namespace with its own tmpfs `/dev/shm`, by
/// re-executing this test binary for exactly that test under `unshare`.
fn isolated(test: &str, body: impl FnOnce(&Isolation)) {
    let shared = std::env::var("VLA_IPC_SHARED_SHM").is_ok_and(|v| v == "1");
    if std::env::var_os(IN_NS).is_some() || shared {
        let iso = Isolation::new(test, shared);
        body(&iso);
        if let Some(done) = std::env::var_os(DONE) {
            std::fs::write(done, test).unwrap();
        }
        return;
    }
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let root = unsafe { libc_geteuid() } == 0;
    let mut cmd = Command::new("timeout");
    cmd.args(["--kill-after=10", "1500", "unshare", "--mount", "--propagation", "private"]);
    if !root {
        cmd.arg("--map-root-user");
    }
    cmd.args(["--", "sh", "-c", r#"mount -t tmpfs -o size=1g,mode=1777 vla-ipc-shm /dev/shm && exec "$@""#, "sh"]);
    cmd.arg(std::env::current_exe().unwrap());
    cmd.args([test, "--exact", "--include-ignored", "--nocapture", "--test-threads=1"]);
    // The body leaves this file behind when it ran to the end: a filter that matched nothing
    // must not pass.
    let done = std::env::temp_dir().join(format!("vla-ipc-done-{}-{test}", std::process::id()));
    let _ = std::fs::remove_file(&done);
    cmd.env(IN_NS, "1").env(DONE, &done);
    let t0 = Instant::now();
    let status = cmd.status().unwrap_or_else(|e| {
        panic!("cannot run `timeout unshare` ({e}): these tests need util-linux's unshare and mount namespaces (or VLA_IPC_SHARED_SHM=1)")
    });
    assert!(
        status.success(),
        "{test} failed inside its private /dev/shm namespace ({status}, after {:.1} s; see its output above). \
         If `unshare --mount` itself is refused here, VLA_IPC_SHARED_SHM=1 runs with prefix isolation only.",
        t0.elapsed().as_secs_f64()
    );
    assert!(done.exists(), "{test}: the isolated run exited 0 without running the test body");
    let _ = std::fs::remove_file(&done);
}

extern "C" {
    #[link_name = "geteuid"]
    fn libc_geteuid() -> u32;
}

/// One test's private world: temp dir, tiny model, iceoryx2 prefix and root path.
struct Isolation {
    dir: tempfile::TempDir,
    model: PathBuf,
    iox_prefix: String,
    iox_root: PathBuf,
    service_prefix: String,
    shared_shm: bool,
}

impl Isolation {
    fn new(test: &str, shared_shm: bool) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let model = dir.path().join("tiny");
        vla_tools::tiny::write_tiny(&model, 0, vla_tools::tiny::Variant::Dense).unwrap();
        let iox_root = dir.path().join("iox2");
        std::fs::create_dir_all(&iox_root).unwrap();
        let tag: String = test.chars().filter(|c| c.is_ascii_alphanumeric()).take(12).collect();
        let iox_prefix = format!("vlat{}_{tag}_", std::process::id());
        let service_prefix = format!("vla_test/{tag}/{}", std::process::id());
        if !shared_shm {
            let shm: Vec<_> = std::fs::read_dir("/dev/shm").unwrap().flatten().collect();
            assert!(shm.is_empty(), "expected a fresh private /dev/shm, found {} entries", shm.len());
        }
        Isolation { dir, model, iox_prefix, iox_root, service_prefix, shared_shm }
    }

    fn peer(&self, mode: &str, manifest: Option<&Path>) -> Command {
        let mut c = Command::new(python());
        c.arg(peer_script()).arg(mode);
        if let Some(m) = manifest {
            c.arg(m);
        }
        c.args(["--service-prefix", &self.service_prefix, "--iox-prefix", &self.iox_prefix]);
        c.arg("--iox-root").arg(&self.iox_root);
        c.current_dir(self.dir.path());
        c
    }
}

impl Drop for Isolation {
    fn drop(&mut self) {
        if self.shared_shm {
            if let Ok(rd) = std::fs::read_dir("/dev/shm") {
                for e in rd.flatten() {
                    if e.file_name().to_string_lossy().starts_with(&self.iox_prefix) {
                        let _ = std::fs::remove_file(e.path());
                    }
                }
            }
        }
    }
}

/// Runs a command to completion within `limit`, killing it past that. Returns (success, stdout).
fn run_bounded(mut cmd: Command, limit: Duration, what: &str) -> (bool, String) {
    cmd.stdout(Stdio::piped()).stderr(Stdio::inherit());
    let mut child = cmd.spawn().unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
    let mut out = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut out, &mut s).ok();
        s
    });
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break Some(st);
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let stdout = reader.join().unwrap();
    match status {
        None => panic!("{what}: still running after {limit:?}; killed. stdout:\n{stdout}"),
        Some(st) => (st.success(), stdout),
    }
}

/// The server process; killed on drop.
struct ServerProc {
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl ServerProc {
    /// `warm_up`: the server's `--warm-up` instruction.
    fn start(iso: &Isolation, watchdog_ms: u64, warm_up: Option<&str>) -> Self {
        let mut cmd = Command::new(SERVER);
        if let Some(instruction) = warm_up {
            cmd.args(["--warm-up", instruction]);
        }
        let mut child = cmd
            .arg("--model-dir")
            .arg(&iso.model)
            .args(["--device", "cpu", "--service-prefix", &iso.service_prefix, "--iox-prefix", &iso.iox_prefix])
            .arg("--iox-root")
            .arg(&iso.iox_root)
            .args(["--watchdog-ms", &watchdog_ms.to_string(), "--exit-on-stdin-eof"])
            .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()))
            .current_dir(iso.dir.path())
            .stdin(Stdio::piped()) // held open by this process: if it dies, the server stops
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start vla-ipc-server");
        let lines = spawn_line_reader(child.stdout.take().unwrap(), "server");
        let ready = lines.recv_timeout(Duration::from_secs(60));
        match ready {
            Ok(l) if l.starts_with("VLA_IPC_READY") => {}
            other => {
                let _ = child.kill();
                panic!("vla-ipc-server did not get ready: {other:?}");
            }
        }
        ServerProc { child, lines }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn assert_alive(&mut self, when: &str) {
        if let Some(st) = self.child.try_wait().unwrap() {
            panic!("vla-ipc-server exited {when}: {st}");
        }
    }

    /// SIGTERM, then the exit status and the stats line.
    fn stop(mut self) -> String {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let t0 = Instant::now();
        let mut stats = String::new();
        while t0.elapsed() < Duration::from_secs(10) {
            if let Ok(l) = self.lines.recv_timeout(Duration::from_millis(100)) {
                if l.starts_with("VLA_IPC_STATS") {
                    stats = l;
                }
            }
            if let Some(st) = self.child.try_wait().unwrap() {
                while let Ok(l) = self.lines.try_recv() {
                    if l.starts_with("VLA_IPC_STATS") {
                        stats = l;
                    }
                }
                assert!(st.success(), "vla-ipc-server exited with {st} on SIGTERM");
                return stats;
            }
        }
        panic!("vla-ipc-server did not stop within 10 s of SIGTERM");
    }
}

impl Drop for ServerProc {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn spawn_line_reader(out: ChildStdout, label: &'static str) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            println!("[{label}] {line}");
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

fn vm_kib(pid: u32, key: &str) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or_else(|| panic!("no {key} in /proc/{pid}/status"))
}

/// Deterministic test pictures (xorshift; no RNG dependency).
fn picture(w: u32, h: u32, seed: u64, grey: bool) -> RgbImage {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            let n = next();
            let smooth = ((x * 255 / w.max(1)) as u64 + (y * 128 / h.max(1)) as u64) as u8;
            let px = [smooth ^ (n as u8 & 0x3f), (n >> 8) as u8, smooth.wrapping_add((n >> 16) as u8 & 0x1f)];
            if grey {
                data.extend_from_slice(&[px[0]; 3]);
            } else {
                data.extend_from_slice(&px);
            }
        }
    }
    RgbImage::new(w, h, data).unwrap()
}

struct Base {
    name: &'static str,
    image: RgbImage,
    instruction: &'static str,
    values: Vec<f64>,
    tokens: Vec<u32>,
    grey: bool,
}

/// The base pictures with the actions `Policy::predict` gives for them, written as raw RGB files
/// plus a JSON manifest for the Python peer.
fn write_manifest(iso: &Isolation) -> (PathBuf, Vec<Base>) {
    let mut policy = Policy::load(&iso.model, Device::Cpu).unwrap();
    let specs: [(&str, u32, u32, u64, bool, &str); 4] = [
        ("rand224", 224, 224, 1, false, "pick up the black bowl and place it on the plate"),
        ("camera640", 640, 480, 2, false, "open the top drawer"),
        ("odd17x9", 17, 9, 3, false, "Put the Cream Cheese in the Bowl"),
        ("grey64x48", 64, 48, 4, true, "push the red button"),
    ];
    let mut bases = Vec::new();
    let mut entries = Vec::new();
    for (name, w, h, seed, grey, instruction) in specs {
        let image = picture(w, h, seed, grey);
        let a = policy.predict(&image, instruction).unwrap();
        assert_eq!(a.values.len(), ACTION_DIM);
        let file = iso.dir.path().join(format!("{name}.rgb"));
        std::fs::write(&file, &image.data).unwrap();
        entries.push(json!({
            "name": name, "width": w, "height": h, "file": file, "instruction": instruction,
            "values": a.values, "tokens": a.tokens, "grey": grey,
        }));
        bases.push(Base { name, image, instruction, values: a.values, tokens: a.tokens, grey });
    }
    let manifest = iso.dir.path().join("manifest.json");
    std::fs::write(&manifest, serde_json::to_vec_pretty(&json!({ "bases": entries })).unwrap()).unwrap();
    (manifest, bases)
}

fn tagged_json(stdout: &str, tag: &str) -> Value {
    let line = stdout
        .lines()
        .find_map(|l| l.strip_prefix(tag))
        .unwrap_or_else(|| panic!("no `{tag}` line in the peer's output:\n{stdout}"));
    serde_json::from_str(line.trim()).unwrap()
}

fn check_version_and_layout(iso: &Isolation) {
    let mut c = iso.peer("version", None);
    c.args(["--expect", "0.10.0"]);
    let (ok, out) = run_bounded(c, Duration::from_secs(30), "peer version");
    assert!(
        ok,
        "the Python iceoryx2 package must be exactly 0.10.0, the crate's version (iceoryx2 releases refuse each \
         other's shared memory): {out}"
    );
    let (ok, out) = run_bounded(iso.peer("layout", None), Duration::from_secs(30), "peer layout");
    assert!(ok, "{out}");
    let l: Value = serde_json::from_str(out.trim()).unwrap();
    use std::mem::{align_of, offset_of, size_of};
    use vla_serve::ipc::{VlaAction, VlaFrame};
    assert_eq!(l["frame_size"], size_of::<VlaFrame>());
    assert_eq!(l["frame_align"], align_of::<VlaFrame>());
    assert_eq!(l["action_size"], size_of::<VlaAction>());
    assert_eq!(l["action_align"], align_of::<VlaAction>());
    let fo = &l["frame_offsets"];
    for (k, v) in [
        ("request_id", offset_of!(VlaFrame, request_id)),
        ("stamp_ns", offset_of!(VlaFrame, stamp_ns)),
        ("magic", offset_of!(VlaFrame, magic)),
        ("width", offset_of!(VlaFrame, width)),
        ("height", offset_of!(VlaFrame, height)),
        ("encoding", offset_of!(VlaFrame, encoding)),
        ("stride", offset_of!(VlaFrame, stride)),
        ("data_len", offset_of!(VlaFrame, data_len)),
        ("instruction_len", offset_of!(VlaFrame, instruction_len)),
        ("instruction", offset_of!(VlaFrame, instruction)),
        ("data", offset_of!(VlaFrame, data)),
    ] {
        assert_eq!(fo[k], v, "VlaFrame.{k}");
    }
    let ao = &l["action_offsets"];
    for (k, v) in [
        ("request_id", offset_of!(VlaAction, request_id)),
        ("seq", offset_of!(VlaAction, seq)),
        ("inference_ns", offset_of!(VlaAction, inference_ns)),
        ("server_ns", offset_of!(VlaAction, server_ns)),
        ("values", offset_of!(VlaAction, values)),
        ("tokens", offset_of!(VlaAction, tokens)),
        ("status", offset_of!(VlaAction, status)),
        ("action_dim", offset_of!(VlaAction, action_dim)),
        ("message_len", offset_of!(VlaAction, message_len)),
        ("message", offset_of!(VlaAction, message)),
    ] {
        assert_eq!(ao[k], v, "VlaAction.{k}");
    }
}

/// Kills a Python client at a point of its request (`--send`: after sending, while the server
/// works on a full-HD frame; else with a loaned, unsent request).
fn kill_mid_request(iso: &Isolation, manifest: &Path, send: bool) {
    let mut c = iso.peer("hang", Some(manifest));
    if send {
        c.arg("--send");
    }
    c.stdout(Stdio::piped()).stderr(Stdio::inherit());
    let mut child = c.spawn().unwrap();
    let lines = spawn_line_reader(child.stdout.take().unwrap(), "hang peer");
    let want = if send { "SENT" } else { "LOANED" };
    let got = lines.recv_timeout(Duration::from_secs(30));
    let _ = child.kill(); // SIGKILL: no clean-up on the client's side
    let _ = child.wait();
    assert_eq!(got.as_deref(), Ok(want), "hang peer did not reach `{want}`");
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let k = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[k.min(v.len() - 1)]
}

/// Round trips of a 224x224 rgb8 frame: RTT, and transport overhead = RTT minus the server-side
/// inference time the response reports (and minus the whole server-side handling time). Python
/// client (the official package, spinning on the pending response), then the Rust client.
fn round_trip_benchmark(iso: &Isolation, manifest: &Path, b224: &Base, client: &IpcClient, n: usize) {
    assert_eq!((b224.image.width, b224.image.height), (224, 224));
    let mut c = iso.peer("bench", Some(manifest));
    c.args(["--count", &n.to_string(), "--warmup", "10", "--base", b224.name, "--poll-us", "0"]);
    let (ok, out) = run_bounded(c, Duration::from_secs(600), "peer bench");
    assert!(ok, "{out}");
    let b = tagged_json(&out, "BENCH ");
    println!(
        "IPC_BENCH client=python image=224x224/rgb8 n={} rtt_us median={} p99={} inference_us median={} p99={} \
         transport_overhead_us(rtt-inference) median={} p99={} (rtt-server_total) median={} p99={}",
        b["count"],
        b["rtt_us"]["median"],
        b["rtt_us"]["p99"],
        b["inference_us"]["median"],
        b["inference_us"]["p99"],
        b["overhead_us"]["median"],
        b["overhead_us"]["p99"],
        b["overhead_vs_server_total_us"]["median"],
        b["overhead_vs_server_total_us"]["p99"]
    );
    let spec = FrameSpec {
        request_id: 0,
        stamp_ns: 0,
        width: 224,
        height: 224,
        encoding: encoding::RGB8,
        stride: 0,
        data: &b224.image.data,
        instruction: b224.instruction,
    };
    let (mut rtt, mut inf, mut over, mut over_srv) = (vec![], vec![], vec![], vec![]);
    for i in 0..(n as u64 + 10) {
        let t = Instant::now();
        let a = client
            .request(&FrameSpec { request_id: 10_000 + i, ..spec }, Duration::from_secs(30), Duration::ZERO)
            .unwrap();
        let ns = t.elapsed().as_nanos() as f64;
        assert_eq!(a.status(), Some(Status::Ok));
        assert_eq!(&a.values[..], &b224.values[..]);
        if i >= 10 {
            rtt.push(ns / 1e3);
            inf.push(a.inference_ns as f64 / 1e3);
            over.push((ns - a.inference_ns as f64) / 1e3);
            over_srv.push((ns - a.server_ns as f64) / 1e3);
        }
    }
    println!(
        "IPC_BENCH client=rust image=224x224/rgb8 n={} rtt_us median={:.1} p99={:.1} inference_us median={:.1} p99={:.1} \
         transport_overhead_us(rtt-inference) median={:.1} p99={:.1} (rtt-server_total) median={:.1} p99={:.1}",
        rtt.len(),
        percentile(&mut rtt, 50.0),
        percentile(&mut rtt, 99.0),
        percentile(&mut inf, 50.0),
        percentile(&mut inf, 99.0),
        percentile(&mut over, 50.0),
        percentile(&mut over, 99.0),
        percentile(&mut over_srv, 50.0),
        percentile(&mut over_srv, 99.0)
    );
}

/// The benchmark alone, with more samples (for the figures in the docs):
/// `cargo test -p vla-serve --features ipc --test ipc_interop -- --ignored --nocapture benchmark_only`
/// (`VLA_IPC_BENCH_N`, default 500).
#[test]
#[ignore = "benchmark: run by hand on a quiet machine"]
fn benchmark_only() {
    isolated("benchmark_only", |iso| {
        let (manifest, bases) = write_manifest(iso);
        let _server = ServerProc::start(iso, 500, None);
        let client = IpcClient::open(&iso.service_prefix, Some(&iso.iox_prefix), Some(&iso.iox_root)).unwrap();
        let n = std::env::var("VLA_IPC_BENCH_N").ok().and_then(|v| v.parse().ok()).unwrap_or(500);
        round_trip_benchmark(iso, &manifest, &bases[0], &client, n);
    });
}

#[test]
fn request_response_against_python_iceoryx2() {
    isolated("request_response_against_python_iceoryx2", |iso| {
        check_version_and_layout(iso);
        let (manifest, bases) = write_manifest(iso);
        let mut server = ServerProc::start(iso, 500, Some("pick up the black bowl"));

        // 1. Every encoding, exact actions (after a warm-up, which must change none of them); every
        // malformed case answered with its status.
        let results = iso.dir.path().join("client.json");
        let mut c = iso.peer("client", Some(&manifest));
        c.arg("--out").arg(&results);
        let (ok, out) = run_bounded(c, Duration::from_secs(180), "peer client");
        let r: Value = serde_json::from_slice(&std::fs::read(&results).unwrap_or_default()).unwrap_or(Value::Null);
        assert!(ok, "Python client checks failed: {out}\n{:#}", r["failures"]);
        let valid = r["valid"].as_array().unwrap();
        let malformed = r["malformed"].as_array().unwrap();
        assert_eq!(valid.len(), bases.iter().map(|b| if b.grey { 7 } else { 6 }).sum::<usize>());
        assert!(valid.iter().all(|v| v["ok"] == true));
        for m in malformed {
            assert!(m["ok"] == true && m["next_ok"] == true, "{m:#}");
            println!(
                "malformed {:<28} -> {:<22} {}",
                m["case"].as_str().unwrap(),
                m["want"].as_str().unwrap(),
                m["response"]["message"]
            );
        }
        let wanted: std::collections::BTreeSet<&str> = malformed.iter().map(|m| m["want"].as_str().unwrap()).collect();
        for s in [
            Status::BadEncoding,
            Status::SizeMismatch,
            Status::EmptyImage,
            Status::ImageTooLarge,
            Status::EmptyInstruction,
            Status::InstructionTooLong,
            Status::BadInstruction,
            Status::Truncated,
            Status::BadMagic,
        ] {
            assert!(wanted.contains(s.name()), "no malformed case for {s}");
        }
        server.assert_alive("after the malformed cases");

        // 2. Clients killed mid-request: the server keeps serving the next one.
        kill_mid_request(iso, &manifest, true);
        kill_mid_request(iso, &manifest, false);
        server.assert_alive("after the killed clients");
        let client = IpcClient::open(&iso.service_prefix, Some(&iso.iox_prefix), Some(&iso.iox_root)).unwrap();
        for (i, b) in bases.iter().enumerate() {
            let spec = FrameSpec {
                request_id: 5000 + i as u64,
                stamp_ns: 42,
                width: b.image.width,
                height: b.image.height,
                encoding: encoding::RGB8,
                stride: 0,
                data: &b.image.data,
                instruction: b.instruction,
            };
            let a = client.request(&spec, Duration::from_secs(30), Duration::from_micros(20)).unwrap();
            assert_eq!(a.status(), Some(Status::Ok), "{} after the killed clients: {a:?}", b.name);
            assert_eq!((a.request_id, a.stamp_ns), (5000 + i as u64, 42));
            assert_eq!(&a.values[..], &b.values[..], "{}", b.name);
            assert_eq!(&a.tokens[..], &b.tokens[..], "{}", b.name);
        }

        // 3. Soak: 1000 requests from Python; no lost responses; server RSS before and after.
        let mut c = iso.peer("soak", Some(&manifest));
        c.args(["--count", "1000", "--request-timeout-s", "10", "--deadline-s", "900", "--rss-handshake"]);
        c.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::inherit());
        let mut soak = c.spawn().unwrap();
        let mut stdin = soak.stdin.take().unwrap();
        let lines = spawn_line_reader(soak.stdout.take().unwrap(), "soak peer");
        let warm = lines.recv_timeout(Duration::from_secs(60)).expect("soak peer: no WARM line");
        assert!(warm.starts_with("WARM"), "{warm}");
        let (rss0, hwm0) = (vm_kib(server.pid(), "VmRSS:"), vm_kib(server.pid(), "VmHWM:"));
        writeln!(stdin, "go").unwrap();
        stdin.flush().unwrap();
        let t0 = Instant::now();
        let summary = loop {
            match lines.recv_timeout(Duration::from_secs(1)) {
                Ok(l) if l.starts_with("SOAK ") => break l,
                Ok(_) => {}
                Err(mpsc::RecvTimeoutError::Timeout) if t0.elapsed() < Duration::from_secs(900) => {}
                Err(e) => {
                    let _ = soak.kill();
                    panic!("soak peer: no SOAK line ({e:?})");
                }
            }
        };
        let (rss1, hwm1) = (vm_kib(server.pid(), "VmRSS:"), vm_kib(server.pid(), "VmHWM:"));
        drop(stdin); // the peer exits on EOF
        let st = soak.wait().unwrap();
        let s: Value = serde_json::from_str(summary.strip_prefix("SOAK ").unwrap()).unwrap();
        println!(
            "IPC_SOAK requests={} received={} lost={} wrong={} seconds={} req_per_s={} server_VmRSS_kB before={rss0} after={rss1} \
             growth={} server_VmHWM_kB before={hwm0} after={hwm1}",
            s["count"], s["received"], s["lost"], s["wrong"], s["seconds"], s["requests_per_s"], rss1 as i64 - rss0 as i64
        );
        assert!(st.success(), "soak peer failed: {summary}");
        assert_eq!((s["received"].as_u64(), s["lost"].as_u64(), s["wrong"].as_u64()), (Some(1000), Some(0), Some(0)));
        assert!(rss1 <= rss0 + 4096, "server RSS grew by {} kB over 1000 requests ({rss0} -> {rss1} kB)", rss1 - rss0);
        server.assert_alive("after the soak");

        // 4. Round-trip benchmark, 224x224 rgb8: Python client, then the Rust client.
        round_trip_benchmark(iso, &manifest, &bases[0], &client, 150);
        drop(client);

        let stats = server.stop();
        assert!(stats.contains("requests="), "no stats line from the server");
        println!("server: {stats}");
    });
}

#[test]
fn stream_against_python_iceoryx2() {
    isolated("stream_against_python_iceoryx2", |iso| {
        let (manifest, _bases) = write_manifest(iso);
        // The watchdog must exceed one inference even on a loaded machine (the fail-safe turns a
        // late result into a stop; that rule has its own check below).
        let server = ServerProc::start(iso, 2000, None);
        let mut c = iso.peer("stream", Some(&manifest));
        c.args(["--watchdog-ms", "2000", "--deadline-s", "120"]);
        let (ok, out) = run_bounded(c, Duration::from_secs(150), "peer stream");
        let s = tagged_json(&out, "STREAM ");
        println!("IPC_STREAM {s}");
        assert!(ok, "stream peer failed: {:#}", s["failures"]);
        assert!(s["stale"].as_u64().unwrap() >= 2);
        let stats = server.stop();
        println!("server: {stats}");
        assert!(stats.contains("frame_errors=1"), "{stats}");

        // A watchdog shorter than one inference: no late action may reach the arm.
        let server = ServerProc::start(iso, 20, None);
        let mut c = iso.peer("stream-stale", Some(&manifest));
        c.args(["--deadline-s", "60"]);
        let (ok, out) = run_bounded(c, Duration::from_secs(90), "peer stream-stale");
        let s = tagged_json(&out, "STREAM_STALE ");
        assert!(ok, "stale-result check failed: {:#}", s["failures"]);
        println!("server: {}", server.stop());
    });
}
