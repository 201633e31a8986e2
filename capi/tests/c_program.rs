//! Compiles `tests/c/smoke.c` with the system C compiler against the built library, twice (the
//! `staticlib` and the `cdylib` with an rpath), and runs it on the tiny model: it must load,
//! predict exactly what `Policy::predict` gives (plain and with `VLA_LOAD_LIBERO`), and answer
//! every bad call (NULL pointers, bad path, bad device, bad flags, bad encoding, bad image, bad
//! instruction) with its status and a message.
//!
//! The C compiler is `$CC`, else `cc`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use vla_runtime::image::RgbImage;
use vla_runtime::{Action, Device, Policy, PolicyOptions};

const INSTRUCTION: &str = "put the bowl on the plate";

/// The picture smoke.c builds (`pixel()` there).
fn picture(w: u32, h: u32) -> RgbImage {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3u32 {
                data.push(((x * 31 + y * 17 + c * 85 + ((x ^ y) & 15) * 5) & 0xff) as u8);
            }
        }
    }
    RgbImage::new(w, h, data).unwrap()
}

/// target/<profile>: the test executable lives in target/<profile>/deps.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let deps = exe.parent().unwrap();
    if deps.file_name().is_some_and(|n| n == "deps") {
        deps.parent().unwrap().to_path_buf()
    } else {
        deps.to_path_buf()
    }
}

fn find_lib(name: &str) -> PathBuf {
    let dir = profile_dir();
    for cand in [dir.join(name), dir.join("deps").join(name)] {
        if cand.exists() {
            return cand;
        }
    }
    panic!(
        "{name} not found in {} or its deps/: build the vla-capi library first (cargo test -p vla-capi builds it)",
        dir.display()
    );
}

fn run_bounded(cmd: &mut Command, limit: Duration, what: &str) -> std::process::Output {
    let child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{what}: cannot start {:?}: {e}", cmd.get_program()));
    let pid = child.id();
    let t0 = Instant::now();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(limit) {
        Ok(out) => out.unwrap(),
        Err(_) => {
            let _ = Command::new("kill").args(["-KILL", &pid.to_string()]).status();
            panic!("{what}: still running after {:?}; killed", t0.elapsed());
        }
    }
}

fn compile(out: &Path, link: &[String]) {
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut cmd = Command::new(&cc);
    cmd.args(["-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", "-o"])
        .arg(out)
        .arg("-I")
        .arg(root.join("include"))
        .arg(root.join("tests/c/smoke.c"))
        .args(link);
    let o = run_bounded(&mut cmd, Duration::from_secs(120), "cc");
    assert!(
        o.status.success(),
        "compiling smoke.c with `{cc}` failed ({}); a C compiler is required (set CC):\n{}{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// An action as the smoke program's two arguments: values and tokens, comma-separated.
fn action_args(a: &Action) -> [String; 2] {
    [
        a.values.iter().map(|v| format!("{:?}", *v as f32)).collect::<Vec<_>>().join(","),
        a.tokens.iter().map(u32::to_string).collect::<Vec<_>>().join(","),
    ]
}

fn run_smoke(exe: &Path, model: &Path, w: u32, h: u32, plain: &[String; 2], libero: &[String; 2], what: &str) {
    let o = run_bounded(
        Command::new(exe)
            .arg(model)
            .arg(w.to_string())
            .arg(h.to_string())
            .args(&plain[..])
            .arg(INSTRUCTION)
            .args(&libero[..]),
        Duration::from_secs(120),
        what,
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    println!("--- {what} ---\n{stdout}{}", String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success() && stdout.contains("SMOKE OK"), "{what}: {} \n{stdout}", o.status);
}

#[test]
fn c_program_against_static_and_shared_library() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("tiny");
    vla_tools::tiny::write_tiny(&model, 0, vla_tools::tiny::Variant::Dense).unwrap();
    let (w, h) = (97u32, 61u32);
    let mut policy = Policy::load(&model, Device::Cpu).unwrap();
    let a = policy.predict(&picture(w, h), INSTRUCTION).unwrap();
    assert_eq!(a.values.len(), 7);
    let mut libero = Policy::load_with(&model, Device::Cpu, PolicyOptions::default().libero(true)).unwrap();
    let b = libero.predict(&picture(w, h), INSTRUCTION).unwrap();
    // The LIBERO gripper is ±1; the plain one is a de-normalised value, so the C side's check that
    // the flag took effect can fail.
    assert!(b.values[6].abs() == 1.0 && a.values[6].abs() != 1.0, "plain {a:?}, libero {b:?}");
    let (plain, libero) = (action_args(&a), action_args(&b));
    println!("expected {plain:?}, with the LIBERO options {libero:?}");

    let stat = find_lib("libvla_capi.a");
    let exe_static = dir.path().join("smoke_static");
    let mut link = vec![stat.display().to_string(), "-lpthread".into(), "-ldl".into(), "-lm".into(), "-lrt".into()];
    if cfg!(feature = "jpeg") {
        // The static library does not carry its system dependencies.
        link.push("-lturbojpeg".into());
    }
    compile(&exe_static, &link);
    run_smoke(&exe_static, &model, w, h, &plain, &libero, "smoke (staticlib)");

    let shared = find_lib("libvla_capi.so");
    let libdir = shared.parent().unwrap().display().to_string();
    let exe_shared = dir.path().join("smoke_shared");
    compile(&exe_shared, &[format!("-L{libdir}"), format!("-Wl,-rpath,{libdir}"), "-lvla_capi".into()]);
    run_smoke(&exe_shared, &model, w, h, &plain, &libero, "smoke (cdylib)");
}
