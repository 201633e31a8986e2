//! CI without a GPU: every kernel source compiles with NVRTC for every target architecture, and the
//! resource report (registers, spills, stack) of every kernel is printed. libnvrtc comes from PyPI
//! (`pip install nvidia-cuda-nvrtc==13.0.*`); point `VLA_NVRTC_LIB` at it or activate its venv
//! (`VIRTUAL_ENV`). Not finding libnvrtc is a failure, not a skip.
//!
//!     VLA_NVRTC_LIB=$VENV/lib/python3.11/site-packages/nvidia/cu13/lib \
//!         cargo test -p vla-kernels --features cuda --release -- --nocapture
//!
//! While working on one file, `VLA_KERNEL_SOURCES=gemm_sm90,gemv` compiles only those sources (CI
//! leaves it unset).
#![cfg(feature = "cuda")]

use vla_kernels::nvrtc::{self, CompileOptions};
use vla_kernels::{SM90A_SOURCES, SOURCES, TARGET_ARCHS};

#[test]
fn every_source_compiles_for_every_target() {
    let from = nvrtc::load_nvrtc().unwrap_or_else(|e| panic!("{e}"));
    let (a, b) = nvrtc::version().unwrap();
    let archs = nvrtc::supported_archs().unwrap();
    eprintln!("NVRTC {a}.{b} from {from}; supported archs {archs:?}");
    assert_eq!((a, b), (13, 0), "the project pins NVRTC 13.0");
    // No cache: this test is about the compiler, and it must see every source compile.
    let opts = CompileOptions { ptxas_verbose: true, line_info: false, cache_dir: None };
    let mut failures = Vec::new();
    let mut rows = Vec::new();
    let only = std::env::var("VLA_KERNEL_SOURCES").ok();
    let wanted = |name: &str| only.as_deref().is_none_or(|o| o.split(',').any(|n| n == name));
    let jobs = TARGET_ARCHS
        .iter()
        .flat_map(|a| SOURCES.iter().map(move |s| (*a, s)))
        .chain(SM90A_SOURCES.iter().map(|s| ("sm_90a", s)))
        .filter(|(_, s)| wanted(s.name));
    for (arch, src) in jobs {
        let t0 = std::time::Instant::now();
        match nvrtc::compile(src, arch, &opts) {
            Ok(c) => {
                let infos = nvrtc::parse_ptxas(&c.log);
                for k in src.kernels {
                    if !infos.iter().any(|i| i.name == *k) {
                        failures.push(format!("{arch} {}: kernel {k} missing from the ptxas report", src.name));
                    }
                }
                for i in &infos {
                    rows.push(format!(
                        "{arch:6} {:12} {:22} regs {:3}  stack {:4} B  spill st/ld {:4}/{:4} B  smem {:5} B",
                        src.name, i.name, i.registers, i.stack_bytes, i.spill_stores, i.spill_loads, i.smem_bytes
                    ));
                    if i.spill_stores > 0 || i.spill_loads > 0 {
                        eprintln!("warning: {arch} {} spills {}/{} bytes", i.name, i.spill_stores, i.spill_loads);
                    }
                }
                eprintln!(
                    "{arch} {:12} {:6} bytes CUBIN in {:.2} s",
                    src.name,
                    c.cubin.len(),
                    t0.elapsed().as_secs_f64()
                );
            }
            Err(e) => failures.push(format!("{arch} {}: {e}", src.name)),
        }
    }
    eprintln!("\n{}", rows.join("\n"));
    assert!(failures.is_empty(), "NVRTC failures:\n{}", failures.join("\n"));
}
