//! One product shape timed under every GEMM tile and against cuBLAS (`vla-bench gemm`): which tile
//! the backend takes, what each tile reaches, and how far the reference is, as the floor times it
//! (weights rotating over copies that do not all fit in L2, `batch` products back to back per timed
//! sample). Also the driver for a profiler: with one timed sample and no warm-up, each tile
//! launches `batch` times.

use super::floor::{random_matrix_any, time_s, CudaFloor};
use super::{err, tiles, Cuda, CudaBuf, CudaMat, Switch};
use crate::backend::floor::FloorProbe;
use crate::backend::{Activation, Backend, Layout};
use crate::error::Result;
use crate::rng::Rng;

/// A product `C[m×n] = A[m×k]·Wᵀ`; `dual`: the gate|up product (two `n × k` weights, SiLU·mul).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmCase {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub dual: bool,
}

impl GemmCase {
    /// Floating-point operations of one product (both halves of a dual one).
    pub fn flops(&self) -> f64 {
        2.0 * (self.m * self.n * self.k) as f64 * if self.dual { 2.0 } else { 1.0 }
    }
}

/// What one tile took (`None`: the device refused its launch, e.g. a cluster it cannot place).
#[derive(Debug, Clone)]
pub struct TileTime {
    pub tile: &'static str,
    /// Split-K factor the cost model gives this tile at this shape.
    pub split_k: usize,
    pub seconds: Option<f64>,
}

/// One shape's sweep.
#[derive(Debug, Clone)]
pub struct GemmSweep {
    pub case: GemmCase,
    /// The backend's own choice (measured on first use, as a model's products get it).
    pub ours_s: f64,
    pub ours_tile: &'static str,
    pub ours_split_k: usize,
    /// cuBLAS (a dual product: two products).
    pub cublas_s: f64,
    pub tiles: Vec<TileTime>,
}

/// Timing of a sweep: untimed runs, timed samples, products per sample.
#[derive(Debug, Clone, Copy)]
pub struct SweepTiming {
    pub warm: usize,
    pub reps: usize,
    pub batch: usize,
}

/// The tiles a sweep times: those named (with or without the `gemm_` prefix), else every tile
/// this device runs (the cluster tiles with [`Switch::GemmCluster`] on).
fn sweep_tiles(g: &Cuda, names: &[String]) -> Result<Vec<usize>> {
    if names.is_empty() {
        let clusters = g.switch(Switch::GemmCluster);
        let runs = |t: &tiles::GemmTile| (clusters || t.cluster == 1) && (!t.tma || g.info().sm90a);
        return Ok((0..tiles::GEMM_TILES.len()).filter(|&i| runs(&tiles::GEMM_TILES[i])).collect());
    }
    names
        .iter()
        .map(|t| {
            tiles::tile_index(t).or_else(|| tiles::tile_index(&format!("gemm_{t}"))).ok_or_else(|| {
                let all: Vec<&str> = tiles::GEMM_TILES.iter().map(|t| t.plain).collect();
                err(format!("unknown GEMM tile `{t}` (tiles: {})", all.join(", ")))
            })
        })
        .collect()
}

/// Times `case` with the backend's choice, under each of `tile_names` (see [`sweep_tiles`]), and
/// with cuBLAS through `floor` (on `g`), whose sample counts it sets to `timing`'s.
pub fn gemm_sweep(
    g: &Cuda,
    floor: &mut CudaFloor,
    case: GemmCase,
    tile_names: &[String],
    timing: SweepTiming,
) -> Result<GemmSweep> {
    let GemmCase { m, n, k, dual } = case;
    if m == 0 || n == 0 || k == 0 {
        return Err(err(format!("GEMM sweep {m}×{n}×{k}: every dimension positive")));
    }
    let chosen = sweep_tiles(g, tile_names)?;
    let SweepTiming { warm, reps, batch } = timing;
    let batch = batch.max(1);
    let halves = if dual { 2 } else { 1 };
    // Our products, in a scope of their own: their weights are freed before cuBLAS's are made.
    let (ours_s, times) = {
        let copies = (256usize << 20).div_ceil(2 * n * k * halves).clamp(1, 8);
        let ws: Vec<[CudaMat; 2]> = (0..copies)
            .map(|i| {
                let s = 1.0 / (k as f32).sqrt();
                let w = |seed| random_matrix_any(g, n, k, seed, s);
                Ok([w(100 + 2 * i as u64)?, w(101 + 2 * i as u64)?])
            })
            .collect::<Result<_>>()?;
        let mut x = g.alloc(m * k)?;
        g.write(&mut x, 0, &Rng::new(7).vec_f32(m * k))?;
        let mut out: CudaBuf = g.alloc(m * n)?;
        let mut product = |i: usize| -> Result<()> {
            let w = &ws[i % copies];
            if dual {
                g.gate_up_silu(&x, m, &w[0], &w[1], &mut out)
            } else {
                let (xl, ol) = (Layout::rows(k, 0), Layout::rows(n, 0));
                g.linear(&x, xl, m, &w[0], None, Activation::None, None, false, &mut out, ol)
            }
        };
        let mut sample = |i: usize| (0..batch).try_for_each(|j| product(i * batch + j));
        // The first run tunes the shape (outside the timed samples).
        g.force_gemm_tile(None)?;
        sample(0)?;
        let ours_s = time_s(g, warm, reps, &mut sample)? / batch as f64;
        let mut times = Vec::new();
        for i in chosen {
            let t = &tiles::GEMM_TILES[i];
            g.force_gemm_tile(Some(t.plain))?;
            let (_, split_k) = g.pick_gemm(m, n, k, dual, Some(i));
            let timed = time_s(g, warm, reps, &mut sample);
            g.force_gemm_tile(None)?;
            let seconds = match timed {
                Ok(s) => Some(s / batch as f64),
                // A cluster the device cannot place is refused at launch: not a figure.
                Err(e) if t.cluster > 1 => {
                    tracing::warn!(tile = t.plain, error = %e, "cluster tile refused");
                    None
                }
                Err(e) => return Err(e),
            };
            times.push(TileTime { tile: t.plain, split_k, seconds });
        }
        (ours_s, times)
    };
    let (oi, ours_split_k) = g.gemm_choice(m, n, k, dual)?;
    floor.gemm_batch = batch;
    floor.gemm_warm = warm;
    floor.gemm_reps = reps;
    let cublas_s = floor.gemm_seconds(m, n, k)? * halves as f64;
    Ok(GemmSweep { case, ours_s, ours_tile: tiles::GEMM_TILES[oi].plain, ours_split_k, cublas_s, tiles: times })
}
