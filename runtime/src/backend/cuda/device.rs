//! Opening a GPU: driver probe, context and stream, kernel compilation (NVRTC, disk cache) and the
//! table of loaded kernels. Every failure is a typed [`Error::Backend`], never a panic: cudarc panics
//! when a library or symbol is missing, so the driver is probed first and the first calls into it
//! run under `catch_unwind`.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::Instant;

use cudarc::driver::sys::{CUdevice_attribute, CUfunction_attribute};
use cudarc::driver::{CudaContext, CudaFunction, CudaStream};
use cudarc::nvrtc::Ptx;
use tracing::{debug, info};
use vla_kernels::nvrtc::{self, CompileOptions};

use super::err;
use crate::error::Result;

/// What the backend knows about its GPU.
#[derive(Debug, Clone)]
pub struct DeviceInfo {
    pub ordinal: usize,
    pub name: String,
    /// e.g. `sm_90`.
    pub arch: String,
    pub sms: usize,
    pub smem_optin: usize,
    pub total_mem: usize,
    /// Where libnvrtc came from, and how many modules came from the disk cache.
    pub nvrtc: String,
    pub cached_modules: usize,
    /// Kernel modules (source files) loaded.
    pub modules: usize,
    /// Whether the sm_90a modules (the Hopper GEMM) are loaded.
    pub sm90a: bool,
    pub compile_ms: f64,
}

impl DeviceInfo {
    /// How reports name the device, e.g. `cuda:0 (NVIDIA H100 80GB HBM3, sm_90, 132 SMs)`.
    pub fn label(&self) -> String {
        format!("cuda:{} ({}, {}, {} SMs)", self.ordinal, self.name, self.arch, self.sms)
    }
}

pub(super) struct Opened {
    pub ctx: Arc<CudaContext>,
    pub stream: Arc<CudaStream>,
    pub funcs: HashMap<&'static str, CudaFunction>,
    pub info: DeviceInfo,
}

fn guarded<T>(what: &str, f: impl FnOnce() -> std::result::Result<T, cudarc::driver::DriverError>) -> Result<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(err(format!("{what}: {e}"))),
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "panic in the CUDA bindings".into());
            Err(err(format!("{what}: {msg}")))
        }
    }
}

/// Dynamic shared memory each kernel may need beyond the default 48 KB (`sm90a`: with the Hopper
/// tiles).
fn smem_needs(sm90a: bool) -> Vec<(&'static str, usize)> {
    let mut v: Vec<(&'static str, usize)> = super::tiles::GEMM_TILES
        .iter()
        .filter(|t| sm90a || !t.tma)
        .flat_map(|t| [(t.plain, t.smem()), (t.dual, t.smem())])
        .collect();
    v.push(("attn_prefill_d256", super::attn_prefill_smem(256)));
    v.extend(super::ATTN_TC.iter().map(|&(_, two, dp)| (two, 2 * super::attn_tc_smem(dp))));
    v.push(("attn_tc16_d128", super::kv16::KV16_SMEM));
    v.push(("attn_decode", 48 * 1024));
    if sm90a {
        for (dual, norm) in [(false, false), (true, false), (true, true)] {
            for ring in super::GEMV_TMA_RINGS_KB {
                let k = super::gemv_tma_kernel(dual, norm, ring);
                v.push((k, super::gemv_tma_smem(dual, ring, super::GEMV_TMA_MAX_K)));
            }
        }
        for ring in super::GEMV_TMA_RINGS_KB {
            for attn in [false, true] {
                v.push((super::tma_chain_kernel(ring, attn), super::tma_chain_smem(ring, super::GEMV_TMA_MAX_K)));
            }
        }
    }
    for qkv in [false, true] {
        let wide = super::wide_chain_kernel(qkv);
        v.push((wide.name, wide.smem));
        for mma in [false, true] {
            v.extend(
                super::CHAIN_RING_DEPTHS.iter().map(|&d| super::chain_kernel(qkv, d, mma)).map(|c| (c.name, c.smem)),
            );
        }
    }
    // The FMA ring takes depth 8 for 16: its kernels came twice.
    v.sort_unstable();
    v.dedup();
    v
}

pub(super) fn open(ordinal: usize) -> Result<Opened> {
    // SAFETY: only dlopen()s the driver by cudarc's candidate names.
    if !unsafe { cudarc::driver::sys::is_culib_present() } {
        return Err(err(format!(
            "cuda:{ordinal}: the NVIDIA driver library (libcuda.so.1) was not found: no NVIDIA driver on this \
             machine, or its folder is not on LD_LIBRARY_PATH / in the ld.so cache"
        )));
    }
    let count = guarded("cuInit / cuDeviceGetCount", CudaContext::device_count)?;
    if count <= 0 {
        return Err(err(format!("cuda:{ordinal}: the driver reports no CUDA device")));
    }
    if ordinal >= count as usize {
        return Err(err(format!(
            "cuda:{ordinal} requested, but the driver reports {count} device(s) (cuda:0..{})",
            count - 1
        )));
    }
    let ctx = guarded(&format!("cuda:{ordinal}: creating the context"), || CudaContext::new(ordinal))?;
    // One stream, ordered by hand: no per-slice event bookkeeping (keeps launches and graph capture lean).
    // SAFETY: called before any allocation of this backend; all its work goes to one stream.
    unsafe { ctx.disable_event_tracking() };
    let stream = guarded("creating a stream", || ctx.new_stream())?;
    let name = guarded("device name", || ctx.name())?;
    let (maj, min) = guarded("compute capability", || ctx.compute_capability())?;
    if maj < 8 {
        return Err(err(format!(
            "cuda:{ordinal} ({name}) has compute capability {maj}.{min}; the kernels need 8.0 or newer (Ampere+)"
        )));
    }
    let arch = format!("sm_{maj}{min}");
    let sms =
        guarded("SM count", || ctx.attribute(CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT))? as usize;
    let smem_optin = guarded("shared memory", || {
        ctx.attribute(CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MAX_SHARED_MEMORY_PER_BLOCK_OPTIN)
    })? as usize;
    let total_mem = guarded("memory size", || ctx.total_mem())?;

    let nvrtc_from = nvrtc::load_nvrtc().map_err(|e| err(format!("NVRTC: {e}")))?;
    let t0 = Instant::now();
    let sm90a = has_sm90a(&arch);
    let jobs = module_jobs(&arch);
    let compiled = compile_jobs(&jobs, nvrtc::default_cache_dir());
    let compile_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut funcs = HashMap::new();
    let mut cached = 0;
    for ((src, arch), c) in jobs.iter().zip(compiled) {
        let c = c.map_err(|e| err(format!("compiling kernels for {arch}: {e}")))?;
        cached += c.cached as usize;
        for k in nvrtc::parse_ptxas(&c.log) {
            debug!(kernel = %k.name, regs = k.registers, spill_st = k.spill_stores, spill_ld = k.spill_loads, stack = k.stack_bytes, "ptxas");
        }
        let module =
            guarded(&format!("loading module {} ({arch})", src.name), || ctx.load_module(Ptx::from_binary(c.cubin)))?;
        for k in src.kernels {
            let f = guarded(&format!("kernel {k}"), || module.load_function(k))?;
            funcs.insert(*k, f);
        }
    }
    for (k, need) in smem_needs(sm90a) {
        if need > 48 * 1024 {
            let f = funcs.get(k).ok_or_else(|| err(format!("kernel {k} missing")))?;
            let v = need.min(smem_optin) as i32;
            guarded(&format!("{k}: shared memory limit"), || {
                f.set_attribute(CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, v)
            })?;
        }
    }
    let info = DeviceInfo {
        ordinal,
        name,
        arch,
        sms,
        smem_optin,
        total_mem,
        nvrtc: nvrtc_from,
        cached_modules: cached,
        modules: jobs.len(),
        sm90a,
        compile_ms,
    };
    info!(device = %info.name, arch = %info.arch, sms, cached, ms = compile_ms, "CUDA backend ready");
    Ok(Opened { ctx, stream, funcs, info })
}

/// Whether a device of `arch` also loads the sm_90a sources (wgmma, TMA): Hopper.
fn has_sm90a(arch: &str) -> bool {
    arch == "sm_90"
}

/// The modules a device of `arch` loads: every source for its architecture, and on Hopper also the
/// sm_90a ones.
fn module_jobs(arch: &str) -> Vec<(&'static vla_kernels::Source, String)> {
    vla_kernels::SOURCES
        .iter()
        .map(|s| (s, arch.to_string()))
        .chain(vla_kernels::SM90A_SOURCES.iter().filter(|_| has_sm90a(arch)).map(|s| (s, "sm_90a".to_string())))
        .collect()
}

/// Compiles the modules in parallel (NVRTC programs are independent), each through the disk cache,
/// with the options the backend loads them with (they are part of the cache key).
fn compile_jobs(
    jobs: &[(&'static vla_kernels::Source, String)],
    cache_dir: Option<std::path::PathBuf>,
) -> Vec<std::result::Result<nvrtc::Compiled, String>> {
    let opts = CompileOptions { ptxas_verbose: true, line_info: true, cache_dir };
    std::thread::scope(|s| {
        let handles: Vec<_> = jobs
            .iter()
            .map(|(src, arch)| {
                let opts = &opts;
                s.spawn(move || nvrtc::compile(src, arch, opts).map_err(|e| e.to_string()))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err("NVRTC thread panicked".to_string()))).collect()
    })
}

/// What [`precompile_kernels`] did.
#[derive(Debug, Clone)]
pub struct Precompiled {
    pub cache_dir: std::path::PathBuf,
    pub modules: usize,
    /// Of them, already in the cache.
    pub cached: usize,
}

/// Compiles every module a GPU of `arch` (e.g. `sm_87` for a Jetson Orin) loads into the kernel
/// cache at `cache_dir` (default: the backend's, `VLA_KERNEL_CACHE` or the user cache folder),
/// without a GPU: only libnvrtc is needed, and it must be the version the target runs (its
/// major.minor is in the cache key). A backend opened on that cache then starts without compiling.
pub fn precompile_kernels(arch: &str, cache_dir: Option<&std::path::Path>) -> Result<Precompiled> {
    if !vla_kernels::TARGET_ARCHS.contains(&arch) {
        return Err(err(format!(
            "unknown architecture {arch}: the kernels target {}",
            vla_kernels::TARGET_ARCHS.join(", ")
        )));
    }
    let cache_dir = cache_dir.map(|p| p.to_path_buf()).or_else(nvrtc::default_cache_dir).ok_or_else(|| {
        err("no kernel cache folder: VLA_KERNEL_CACHE is off and HOME is unset; name one".to_string())
    })?;
    nvrtc::load_nvrtc().map_err(|e| err(format!("NVRTC: {e}")))?;
    let jobs = module_jobs(arch);
    let mut cached = 0;
    for ((src, arch), c) in jobs.iter().zip(compile_jobs(&jobs, Some(cache_dir.clone()))) {
        let c = c.map_err(|e| err(format!("compiling {} for {arch}: {e}", src.name)))?;
        cached += c.cached as usize;
        info!(module = src.name, arch = %arch, cached = c.cached, "compiled");
    }
    Ok(Precompiled { cache_dir, modules: jobs.len(), cached })
}
