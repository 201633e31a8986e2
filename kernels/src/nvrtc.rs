//! NVRTC through cudarc: find and load libnvrtc, compile a [`Source`] to a CUBIN for one
//! architecture, cache the CUBIN on disk, and read the resource report of `ptxas -v`.
//!
//! cudarc's dynamic loading only `dlopen`s bare library names (LD_LIBRARY_PATH, the ld.so cache),
//! and panics when nothing is found. [`load_nvrtc`] therefore looks in the usual places first
//! (`VLA_NVRTC_LIB`, the CUDA toolkit, pip wheels `nvidia/cu13/lib`), preloads the library by full
//! path with `RTLD_GLOBAL` (so cudarc's later bare-name lookup finds it), and returns an error, never
//! a panic, when there is none.

use std::ffi::CString;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use cudarc::nvrtc::{result, sys};

use crate::{fnv1a64, Source};

/// An NVRTC failure, with the compiler log when there is one.
#[derive(Debug, Clone)]
pub struct KernelError(pub String);

impl fmt::Display for KernelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for KernelError {}

fn kerr(msg: impl Into<String>) -> KernelError {
    KernelError(msg.into())
}

/// Libraries opened by full path, kept loaded for the life of the process.
static KEPT: Mutex<Vec<libloading::os::unix::Library>> = Mutex::new(Vec::new());
static LOADED: OnceLock<Result<String, String>> = OnceLock::new();

const NVRTC_NAMES: &[&str] = &["libnvrtc.so.13", "libnvrtc.so.12", "libnvrtc.so"];

fn open_global(path: &Path) -> Result<(), String> {
    let flags = libloading::os::unix::RTLD_NOW | libloading::os::unix::RTLD_GLOBAL;
    // SAFETY: loading NVIDIA's NVRTC (or its builtins) runs only their initialisers.
    let lib = unsafe { libloading::os::unix::Library::open(Some(path), flags) }
        .map_err(|e| format!("{}: {e}", path.display()))?;
    if let Ok(mut k) = KEPT.lock() {
        k.push(lib);
    }
    Ok(())
}

/// Preloads `libnvrtc-builtins` (NVRTC dlopens it by name) and then libnvrtc from `dir`.
fn load_from_dir(dir: &Path) -> Option<Result<String, String>> {
    let nvrtc = NVRTC_NAMES.iter().map(|n| dir.join(n)).find(|p| p.is_file())?;
    if let Ok(rd) = std::fs::read_dir(dir) {
        let mut builtins: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("libnvrtc-builtins.so") && !n.contains(".alt."))
            })
            .collect();
        builtins.sort();
        for b in builtins.iter().rev().take(1) {
            if let Err(e) = open_global(b) {
                return Some(Err(e));
            }
        }
    }
    Some(open_global(&nvrtc).map(|_| nvrtc.display().to_string()))
}

/// Folders that may hold libnvrtc, most specific first.
fn candidate_dirs() -> Vec<PathBuf> {
    let mut v = Vec::new();
    for var in ["CUDA_PATH", "CUDA_HOME", "CUDA_ROOT"] {
        if let Some(p) = std::env::var_os(var) {
            let p = PathBuf::from(p);
            for sub in
                ["lib64", "lib", "targets/x86_64-linux/lib", "targets/sbsa-linux/lib", "targets/aarch64-linux/lib"]
            {
                v.push(p.join(sub));
            }
        }
    }
    v.push(PathBuf::from("/usr/local/cuda/lib64"));
    v.push(PathBuf::from("/usr/local/cuda/targets/aarch64-linux/lib"));
    if let Ok(rd) = std::fs::read_dir("/usr/local") {
        let mut cudas: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("cuda-")))
            .collect();
        cudas.sort();
        for c in cudas.into_iter().rev() {
            v.push(c.join("lib64"));
        }
    }
    v.push(PathBuf::from("/opt/cuda/lib64"));
    v.push(PathBuf::from("/usr/lib/x86_64-linux-gnu"));
    v.push(PathBuf::from("/usr/lib/aarch64-linux-gnu"));
    // pip wheels (nvidia-cuda-nvrtc): <prefix>/lib/python3.*/site-packages/nvidia/cu13/lib
    let mut prefixes: Vec<PathBuf> = Vec::new();
    if let Some(p) = std::env::var_os("VIRTUAL_ENV") {
        prefixes.push(PathBuf::from(p));
    }
    if let Some(h) = std::env::var_os("HOME") {
        prefixes.push(PathBuf::from(h).join(".local"));
    }
    prefixes.push(PathBuf::from("/usr/local"));
    prefixes.push(PathBuf::from("/usr"));
    if let Ok(rd) = std::fs::read_dir("/opt") {
        for e in rd.flatten() {
            prefixes.push(e.path().join(".venv"));
        }
    }
    for pre in prefixes {
        let Ok(rd) = std::fs::read_dir(pre.join("lib")) else { continue };
        let mut pys: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("python3")))
            .collect();
        pys.sort();
        for py in pys.into_iter().rev() {
            for sp in ["site-packages", "dist-packages"] {
                v.push(py.join(sp).join("nvidia/cu13/lib"));
                v.push(py.join(sp).join("nvidia/cuda_nvrtc/lib"));
            }
        }
    }
    v
}

/// Makes libnvrtc available to cudarc. Order: `VLA_NVRTC_LIB` (a file or a folder; an error if it
/// is set and does not load), a library the dynamic loader already finds, then [`candidate_dirs`].
/// Returns where it came from. Idempotent.
pub fn load_nvrtc() -> Result<String, KernelError> {
    LOADED
        .get_or_init(|| {
            if let Some(p) = std::env::var_os("VLA_NVRTC_LIB") {
                let p = PathBuf::from(p);
                let r = if p.is_dir() {
                    load_from_dir(&p)
                        .unwrap_or_else(|| Err(format!("{}: no libnvrtc.so.* in this folder", p.display())))
                } else {
                    match p.parent().map(load_from_dir) {
                        Some(Some(Ok(_))) | Some(None) | None => open_global(&p).map(|_| p.display().to_string()),
                        Some(Some(Err(e))) => Err(e),
                    }
                };
                return r.map_err(|e| format!("VLA_NVRTC_LIB: {e}"));
            }
            // SAFETY: probes dlopen with cudarc's bare names; no symbol is called.
            if unsafe { sys::is_culib_present() } {
                return Ok("libnvrtc (found by the dynamic loader)".to_string());
            }
            for d in candidate_dirs() {
                if let Some(r) = load_from_dir(&d) {
                    return r;
                }
            }
            Err("libnvrtc not found: install the CUDA toolkit or `pip install nvidia-cuda-nvrtc==13.0.*`, \
                 or point VLA_NVRTC_LIB at libnvrtc.so.13 (or its folder)"
                .to_string())
        })
        .clone()
        .and_then(|src| {
            // SAFETY: as above.
            if unsafe { sys::is_culib_present() } {
                Ok(src)
            } else {
                Err(format!("{src} was loaded, but cudarc cannot open libnvrtc by name (SONAME mismatch?)"))
            }
        })
        .map_err(KernelError)
}

/// NVRTC's version, e.g. (13, 0).
pub fn version() -> Result<(i32, i32), KernelError> {
    load_nvrtc()?;
    let (mut a, mut b) = (0, 0);
    // SAFETY: libnvrtc is loaded; the pointers are valid.
    unsafe { sys::nvrtcVersion(&mut a, &mut b) }.result().map_err(|e| kerr(format!("nvrtcVersion: {e:?}")))?;
    Ok((a, b))
}

/// The architectures this NVRTC can compile for (e.g. 75, 80, ..., 121).
pub fn supported_archs() -> Result<Vec<i32>, KernelError> {
    load_nvrtc()?;
    let mut n = 0;
    // SAFETY: libnvrtc is loaded; the buffer has room for `n` entries.
    unsafe {
        sys::nvrtcGetNumSupportedArchs(&mut n)
            .result()
            .map_err(|e| kerr(format!("nvrtcGetNumSupportedArchs: {e:?}")))?;
        let mut v = vec![0i32; n.max(0) as usize];
        sys::nvrtcGetSupportedArchs(v.as_mut_ptr())
            .result()
            .map_err(|e| kerr(format!("nvrtcGetSupportedArchs: {e:?}")))?;
        Ok(v)
    }
}

/// Where compiled kernels are cached: `VLA_KERNEL_CACHE` (`off` disables), else
/// `$XDG_CACHE_HOME/vla-edge/kernels`, else `~/.cache/vla-edge/kernels`.
pub fn default_cache_dir() -> Option<PathBuf> {
    if let Some(v) = std::env::var_os("VLA_KERNEL_CACHE") {
        if v == "off" || v == "0" || v.is_empty() {
            return None;
        }
        return Some(PathBuf::from(v));
    }
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME") {
        return Some(PathBuf::from(x).join("vla-edge").join("kernels"));
    }
    std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache").join("vla-edge").join("kernels"))
}

/// How to compile.
#[derive(Debug, Clone, Default)]
pub struct CompileOptions {
    /// Ask ptxas for its resource report (registers, spills, stack) in the log.
    pub ptxas_verbose: bool,
    /// Line info for compute-sanitizer / profilers (does not change the code).
    pub line_info: bool,
    /// Disk cache folder; `None` compiles every time.
    pub cache_dir: Option<PathBuf>,
}

/// A compiled module.
#[derive(Debug, Clone)]
pub struct Compiled {
    pub cubin: Vec<u8>,
    /// NVRTC's log (ptxas' report with `ptxas_verbose`).
    pub log: String,
    /// Whether it came from the disk cache.
    pub cached: bool,
}

fn options(arch: &str, o: &CompileOptions) -> Vec<String> {
    let mut v = vec![format!("--gpu-architecture={arch}"), "--std=c++17".to_string()];
    if o.line_info {
        v.push("--generate-line-info".to_string());
    }
    if o.ptxas_verbose {
        v.push("--ptxas-options=-v".to_string());
    }
    v
}

fn log_of(prog: sys::nvrtcProgram) -> String {
    // SAFETY: `prog` is a live program.
    match unsafe { result::get_program_log(prog) } {
        Ok(l) => {
            let bytes: Vec<u8> = l.iter().map(|&c| c as u8).take_while(|&c| c != 0).collect();
            String::from_utf8_lossy(&bytes).into_owned()
        }
        Err(e) => format!("(no log: {e:?})"),
    }
}

/// Compiles `src` to a CUBIN for `arch` (e.g. `sm_90`), or takes it from the disk cache, keyed by
/// the full source text, the options, the architecture and the NVRTC version.
pub fn compile(src: &Source, arch: &str, o: &CompileOptions) -> Result<Compiled, KernelError> {
    load_nvrtc()?;
    let (va, vb) = version()?;
    let text = src.full_text();
    let opts = options(arch, o);
    let key =
        fnv1a64(&[text.as_bytes(), opts.join(" ").as_bytes(), arch.as_bytes(), format!("nvrtc {va}.{vb}").as_bytes()]);
    let stem = format!("{}-{arch}-{key:016x}", src.name);
    if let Some(dir) = &o.cache_dir {
        let cubin = dir.join(format!("{stem}.cubin"));
        if let Ok(bytes) = std::fs::read(&cubin) {
            if !bytes.is_empty() {
                let log = std::fs::read_to_string(dir.join(format!("{stem}.log"))).unwrap_or_default();
                return Ok(Compiled { cubin: bytes, log, cached: true });
            }
        }
    }
    let c_src = CString::new(text).map_err(|_| kerr(format!("{}.cu: NUL byte in source", src.name)))?;
    let c_name = CString::new(format!("{}.cu", src.name)).map_err(|_| kerr("bad name"))?;
    let prog = result::create_program(&c_src, Some(&c_name))
        .map_err(|e| kerr(format!("{}.cu: nvrtcCreateProgram: {e:?}", src.name)))?;
    // SAFETY: `prog` is live until destroyed below; options are plain strings without NUL bytes.
    let compiled = unsafe { result::compile_program(prog, &opts) };
    let log = log_of(prog);
    let out = match compiled {
        Err(e) => Err(kerr(format!("{}.cu for {arch}: {e:?}\n{log}", src.name))),
        Ok(()) => {
            let mut size = 0usize;
            // SAFETY: `prog` compiled; the buffer is `size` bytes.
            unsafe {
                sys::nvrtcGetCUBINSize(prog, &mut size)
                    .result()
                    .map_err(|e| kerr(format!("{}.cu: nvrtcGetCUBINSize: {e:?}", src.name)))
                    .and_then(|_| {
                        let mut buf = vec![0u8; size];
                        sys::nvrtcGetCUBIN(prog, buf.as_mut_ptr() as *mut _)
                            .result()
                            .map_err(|e| kerr(format!("{}.cu: nvrtcGetCUBIN: {e:?}", src.name)))
                            .map(|_| buf)
                    })
            }
        }
    };
    // SAFETY: created above, destroyed once.
    let _ = unsafe { result::destroy_program(prog) };
    let cubin = out?;
    if cubin.is_empty() {
        return Err(kerr(format!("{}.cu for {arch}: NVRTC returned an empty CUBIN", src.name)));
    }
    if let Some(dir) = &o.cache_dir {
        // Best effort: a read-only or full disk only costs a recompile next time.
        if std::fs::create_dir_all(dir).is_ok() {
            let tmp = dir.join(format!("{stem}.{}.tmp", std::process::id()));
            if std::fs::write(&tmp, &cubin).is_ok() {
                let _ = std::fs::write(dir.join(format!("{stem}.log")), &log);
                let _ = std::fs::rename(&tmp, dir.join(format!("{stem}.cubin")));
            }
        }
    }
    Ok(Compiled { cubin, log, cached: false })
}

/// One kernel's resources as ptxas reported them.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct KernelInfo {
    pub name: String,
    pub arch: String,
    pub registers: u32,
    pub stack_bytes: u32,
    pub spill_stores: u32,
    pub spill_loads: u32,
    pub smem_bytes: u32,
}

fn num_before(s: &str, word: &str) -> Option<u32> {
    let i = s.find(word)?;
    s[..i].split(|c: char| !c.is_ascii_digit()).rfind(|t| !t.is_empty())?.parse().ok()
}

/// Parses `ptxas -v` output (in an NVRTC log) into one entry per kernel.
pub fn parse_ptxas(log: &str) -> Vec<KernelInfo> {
    let mut out: Vec<KernelInfo> = Vec::new();
    for line in log.lines() {
        let l = line.trim();
        if let Some(rest) = l.split("Compiling entry function '").nth(1) {
            let mut it = rest.splitn(2, '\'');
            let name = it.next().unwrap_or_default().to_string();
            let arch = it.next().and_then(|r| r.split('\'').nth(1)).unwrap_or_default().to_string();
            out.push(KernelInfo { name, arch, ..Default::default() });
        } else if let Some(k) = out.last_mut() {
            if l.contains("bytes stack frame") {
                k.stack_bytes = num_before(l, "bytes stack frame").unwrap_or(0);
                k.spill_stores = num_before(l, "bytes spill stores").unwrap_or(0);
                k.spill_loads = num_before(l, "bytes spill loads").unwrap_or(0);
            } else if l.contains("Used") && l.contains("registers") {
                k.registers = num_before(l, "registers").unwrap_or(0);
                if let Some(i) = l.find("bytes smem") {
                    k.smem_bytes = num_before(&l[..i + "bytes smem".len()], "bytes smem").unwrap_or(0);
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_a_ptxas_report() {
        let log = "ptxas info    : 0 bytes gmem\n\
                   ptxas info    : Compiling entry function 'gemm_64x64' for 'sm_90'\n\
                   ptxas info    : Function properties for gemm_64x64\n\
                   \x20   16 bytes stack frame, 8 bytes spill stores, 4 bytes spill loads\n\
                   ptxas info    : Used 128 registers, used 1 barriers, 32 bytes smem, 400 bytes cmem[0]\n";
        let k = parse_ptxas(log);
        assert_eq!(k.len(), 1);
        assert_eq!(
            k[0],
            KernelInfo {
                name: "gemm_64x64".into(),
                arch: "sm_90".into(),
                registers: 128,
                stack_bytes: 16,
                spill_stores: 8,
                spill_loads: 4,
                smem_bytes: 32
            }
        );
    }
}
