//! The CUDA floor (see [`crate::backend::floor`]): device copy bandwidth and cuBLAS bf16 GEMM times,
//! timed with CUDA events on the backend's stream exactly as `tests/cuda_backend.rs` (`mod timing`)
//! does: a 1 GiB `cuMemcpyDtoD` (bytes read + written), median of 20 after 3 warm-up copies; a
//! cuBLAS bf16 GEMM `C = A·Wᵀ` per shape, median of 20 after 3 warm-up products, with the weight
//! rotated over enough copies (up to 8) that they do not all sit in L2, as a model's layers do not.
//! The medians are not steady from run to run: on one H200 (2026-12-21) the full model's floor
//! came out between 31.2 and 33.5 ms in five runs a minute apart, mostly through the towers' and
//! the prefill's GEMMs; the fastest of the 20 sat 25–35 % below the median, so one GEMM between two
//! events is a noisy sample. So each sample times 8 back-to-back products (the weights still
//! rotating) and divides, as a recorded graph runs them (`VLA_FLOOR_BATCH=N` for N; 1 for one
//! product between two events, the floor of the runs before run 13). Run 13 (H100, 2026-12-22):
//! the full model's floor 36.12 ms with 8 against 40.01 ms with 1, nearly all of it in the towers'
//! and the prefill's GEMMs, whose event and launch gaps the single samples counted.
//!
//! Also [`random_matrix_any`]: the device-generated random matrix for any column count (the
//! inherent [`Cuda::random_matrix`] needs a multiple of 8), which `Backend::random_matrix` uses.

use cudarc::cublas::sys::cublasOperation_t;
use cudarc::cublas::{CudaBlas, Gemm, GemmConfig};
use cudarc::driver::sys::CUevent_flags;
use cudarc::driver::DevicePtr;
use half::bf16;

use super::{err, Cuda, CudaMat};
use crate::backend::floor::{median, CopyBandwidth, FloorProbe};
use crate::backend::Backend;
use crate::error::Result;

/// A `rows × cols` bf16 matrix, uniform in `[-scale, scale)`, generated on the device. Rows are
/// padded with zeros to the backend's bf16 row stride, as [`Cuda::matrix_from_bf16`] pads them.
pub fn random_matrix_any(g: &Cuda, rows: usize, cols: usize, seed: u64, scale: f32) -> Result<CudaMat> {
    let ld = super::bf16_row_stride(cols);
    if ld == cols {
        return g.random_matrix(rows, cols, seed, scale);
    }
    let mut m = g.random_matrix(rows, ld, seed, scale)?;
    m.cols = cols;
    if rows > 0 {
        let (p, _guard) = m.raw().device_ptr(g.stream());
        // SAFETY: the allocation holds rows × ld bf16 values; the 2D set covers columns cols..ld of
        // every row (pitch ld·2 bytes).
        let r = unsafe {
            cudarc::driver::sys::cuMemsetD2D16Async(
                p + 2 * cols as u64,
                2 * ld,
                0,
                ld - cols,
                rows,
                g.stream().cu_stream(),
            )
        };
        if r != cudarc::driver::sys::CUresult::CUDA_SUCCESS {
            return Err(err(format!("zeroing the row padding of a {rows}×{cols} matrix: {r:?}")));
        }
    }
    Ok(m)
}

/// Median device time (seconds) of `f`, after `warm` untimed calls; `f` gets the repetition index.
pub(super) fn time_s(g: &Cuda, warm: usize, reps: usize, f: &mut dyn FnMut(usize) -> Result<()>) -> Result<f64> {
    let ctx = g.context();
    for i in 0..warm {
        f(i)?;
    }
    let ev =
        || ctx.new_event(Some(CUevent_flags::CU_EVENT_DEFAULT)).map_err(|e| err(format!("creating an event: {e}")));
    let mut v = Vec::new();
    for i in 0..reps {
        let (e0, e1) = (ev()?, ev()?);
        e0.record(g.stream()).map_err(|e| err(format!("recording an event: {e}")))?;
        f(warm + i)?;
        e1.record(g.stream()).map_err(|e| err(format!("recording an event: {e}")))?;
        v.push(e0.elapsed_ms(&e1).map_err(|e| err(format!("event time: {e}")))? as f64 * 1e-3);
    }
    g.synchronize()?;
    Ok(median(&v))
}

/// Reference GEMMs per timed floor sample by default.
pub const FLOOR_BATCH: usize = 8;

/// The floor of one GPU: copy bandwidth and cuBLAS bf16 GEMMs on the backend's stream.
pub struct CudaFloor<'a> {
    g: &'a Cuda,
    blas: CudaBlas,
    /// Bytes per copy (default 1 GiB).
    pub copy_bytes: usize,
    /// Reference GEMMs per timed sample, back to back on rotating weights (`VLA_FLOOR_BATCH`,
    /// default [`FLOOR_BATCH`]); the sample's time is divided by it.
    pub gemm_batch: usize,
    /// Untimed samples, then timed samples (their median), per reference GEMM (3 and 20).
    pub gemm_warm: usize,
    pub gemm_reps: usize,
}

impl<'a> CudaFloor<'a> {
    pub fn new(g: &'a Cuda) -> Result<Self> {
        g.context().bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        let blas = CudaBlas::new(g.stream().clone()).map_err(|e| err(format!("creating a cuBLAS handle: {e}")))?;
        let gemm_batch =
            std::env::var("VLA_FLOOR_BATCH").ok().and_then(|v| v.parse().ok()).unwrap_or(FLOOR_BATCH).max(1);
        Ok(CudaFloor { g, blas, copy_bytes: 1 << 30, gemm_batch, gemm_warm: 3, gemm_reps: 20 })
    }

    /// A bf16 device buffer of at least `n` random values (a 1-row random matrix).
    fn random(&self, n: usize, seed: u64) -> Result<CudaMat> {
        self.g.random_matrix(1, n.div_ceil(8).max(1) * 8, seed, 1.0)
    }
}

impl FloorProbe for CudaFloor<'_> {
    fn gemm_reference(&self) -> String {
        let batch = match self.gemm_batch {
            1 => String::new(),
            b => format!(", {b} back to back per timed sample"),
        };
        format!("cuBLAS bf16 GEMM (f32 accumulation, tensor cores{batch})")
    }

    fn copy_reference(&self) -> String {
        format!("cuMemcpyDtoD of {} MiB", self.copy_bytes >> 20)
    }

    fn copy_bandwidth(&mut self) -> Result<CopyBandwidth> {
        let g = self.g;
        let n = (self.copy_bytes / 4).max(1 << 16);
        let src = g.alloc(n)?;
        let dst = g.alloc(n)?;
        let (sp, dp) = (g.buf_ptr(&src), g.buf_ptr(&dst));
        let st = g.stream().clone();
        let reps = 20;
        let t = time_s(g, 3, reps, &mut |_| {
            // SAFETY: both allocations hold n floats.
            unsafe { cudarc::driver::result::memcpy_dtod_async(dp, sp, 4 * n, st.cu_stream()) }
                .map_err(|e| err(format!("device copy: {e}")))
        })?;
        drop((src, dst));
        Ok(CopyBandwidth { bytes_per_s: 8.0 * n as f64 / t, bytes: 4 * n, median_s: t, reps })
    }

    fn gemm_seconds(&mut self, m: usize, n: usize, k: usize) -> Result<f64> {
        if m == 0 || n == 0 || k == 0 {
            return Ok(0.0);
        }
        let g = self.g;
        let w_bytes = 2 * n * k;
        let copies = (256usize << 20).div_ceil(w_bytes).clamp(1, 8);
        let ws: Vec<CudaMat> = (0..copies).map(|i| self.random(n * k, 7 + i as u64)).collect::<Result<_>>()?;
        let a = self.random(m * k, 3)?;
        let mut c =
            g.stream().alloc_zeros::<bf16>(m * n).map_err(|e| err(format!("allocating {m}×{n} outputs: {e}")))?;
        // SAFETY: `transmute` reinterprets the u16 bits as bf16 over at most the allocated length.
        let av = unsafe { a.raw().transmute::<bf16>(m * k) }.ok_or_else(|| err("GEMM operand view"))?;
        let (blas, batch, warm, reps) = (&self.blas, self.gemm_batch, self.gemm_warm, self.gemm_reps.max(1));
        let mut gemm = |w: &CudaMat| -> Result<()> {
            let wv = unsafe { w.raw().transmute::<bf16>(n * k) }.ok_or_else(|| err("GEMM weight view"))?;
            // Column-major view: C'[n×m] = W'[k×n]ᵀ · A'[k×m], i.e. C = A·Wᵀ in row-major terms.
            let cfg = GemmConfig {
                transa: cublasOperation_t::CUBLAS_OP_T,
                transb: cublasOperation_t::CUBLAS_OP_N,
                m: n as i32,
                n: m as i32,
                k: k as i32,
                alpha: bf16::ONE,
                lda: k as i32,
                ldb: k as i32,
                beta: bf16::ZERO,
                ldc: n as i32,
            };
            // SAFETY: W is n×k, A is m×k, C is m×n, dense, as the config says.
            unsafe { blas.gemm(cfg, &wv, &av, &mut c) }.map_err(|e| err(format!("cuBLAS GEMM {m}×{n}×{k}: {e}")))
        };
        let t = time_s(g, warm, reps, &mut |i| (0..batch).try_for_each(|j| gemm(&ws[(i * batch + j) % copies])))?;
        Ok(t / batch as f64)
    }
}
