//! The hardware floor a benchmark compares against, measured on the machine itself: the device's
//! copy bandwidth (bytes read + written per second) and the time a reference GEMM library takes for
//! a product of a given shape. `vla-bench` combines them into the floor of one action.
//!
//! * CPU ([`CpuFloor`]): a parallel `copy_from_slice` of a 256 MiB buffer, and the `gemm` crate's
//!   f32 product (all rayon threads) at each shape: the same library the CPU backend uses.
//! * CUDA (`cuda::floor::CudaFloor`): a 1 GiB device-to-device copy, and cuBLAS bf16 GEMMs
//!   (tensor cores), weights rotated over copies larger than L2 together.

use std::time::Instant;

use rayon::prelude::*;

use crate::error::Result;

/// A measured copy bandwidth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CopyBandwidth {
    /// Bytes read + written per second.
    pub bytes_per_s: f64,
    /// Bytes copied per repetition (each is read once and written once).
    pub bytes: usize,
    /// Median seconds of one copy.
    pub median_s: f64,
    pub reps: usize,
}

/// What a backend's floor is measured with.
pub trait FloorProbe {
    /// The reference GEMM, e.g. "cuBLAS bf16 GEMM (tensor cores)".
    fn gemm_reference(&self) -> String;
    /// The copy, e.g. "cuMemcpyDtoD of 1 GiB".
    fn copy_reference(&self) -> String;
    /// Copy bandwidth, median of the repetitions.
    fn copy_bandwidth(&mut self) -> Result<CopyBandwidth>;
    /// Median seconds of one product `C[m×n] = A[m×k]·W[n×k]ᵀ` with the reference GEMM.
    fn gemm_seconds(&mut self, m: usize, n: usize, k: usize) -> Result<f64>;
}

/// Median of `v` (upper median for even lengths); 0 for an empty slice.
pub fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

/// The CPU floor: memcpy bandwidth and the `gemm` crate's f32 rate.
#[derive(Debug, Clone)]
pub struct CpuFloor {
    /// Floats per copy buffer (default 64 Mi floats = 256 MiB).
    pub copy_floats: usize,
    pub copy_reps: usize,
    /// Stop repeating a GEMM after this many seconds (at least 3 repetitions).
    pub gemm_budget_s: f64,
}

impl Default for CpuFloor {
    fn default() -> Self {
        CpuFloor { copy_floats: 64 << 20, copy_reps: 20, gemm_budget_s: 0.25 }
    }
}

impl CpuFloor {
    pub fn new() -> Self {
        Self::default()
    }
}

impl FloorProbe for CpuFloor {
    fn gemm_reference(&self) -> String {
        format!("gemm crate f32 GEMM ({} threads)", rayon::current_num_threads())
    }

    fn copy_reference(&self) -> String {
        format!("parallel memcpy of {} MiB", (self.copy_floats * 4) >> 20)
    }

    fn copy_bandwidth(&mut self) -> Result<CopyBandwidth> {
        let n = self.copy_floats.max(1 << 16);
        let src: Vec<f32> = (0..n).map(|i| i as f32).collect();
        let mut dst = vec![0.0f32; n];
        const CHUNK: usize = 1 << 18;
        let copy = |dst: &mut [f32]| {
            dst.par_chunks_mut(CHUNK).zip(src.par_chunks(CHUNK)).for_each(|(d, s)| d.copy_from_slice(s));
        };
        copy(&mut dst);
        let mut v = Vec::new();
        for _ in 0..self.copy_reps.max(1) {
            let t0 = Instant::now();
            copy(&mut dst);
            v.push(t0.elapsed().as_secs_f64());
            std::hint::black_box(&dst);
        }
        let m = median(&v);
        Ok(CopyBandwidth { bytes_per_s: 2.0 * 4.0 * n as f64 / m, bytes: 4 * n, median_s: m, reps: v.len() })
    }

    fn gemm_seconds(&mut self, m: usize, n: usize, k: usize) -> Result<f64> {
        if m == 0 || n == 0 || k == 0 {
            return Ok(0.0);
        }
        let mut rng = crate::rng::Rng::new((m * 31 + n * 17 + k) as u64);
        let a = rng.vec_f32(m * k);
        let w = rng.vec_f32(n * k);
        let mut c = vec![0.0f32; m * n];
        let threads = rayon::current_num_threads().max(1);
        let mut run = || {
            // SAFETY: a is m×k, w is n×k (read as its transpose k×n), c is m×n, all dense row-major.
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    c.as_mut_ptr(),
                    1,
                    n as isize,
                    false,
                    a.as_ptr(),
                    1,
                    k as isize,
                    w.as_ptr(),
                    k as isize,
                    1,
                    0.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None },
                );
            }
        };
        run();
        let mut v = Vec::new();
        let t_all = Instant::now();
        while v.len() < 3 || (v.len() < 20 && t_all.elapsed().as_secs_f64() < self.gemm_budget_s) {
            let t0 = Instant::now();
            run();
            v.push(t0.elapsed().as_secs_f64());
        }
        std::hint::black_box(&c);
        Ok(median(&v))
    }
}
