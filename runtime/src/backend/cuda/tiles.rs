//! The tensor-core GEMM's tile configurations (`kernels/cu/gemm.cu`, and `gemm_sm90.cu` on Hopper)
//! and the cost model among them.
//!
//! The backend normally measures: the first time a product shape (rows in buckets of 32) runs
//! outside graph recording, it times every available tile (each at the split-K [`pick`] gives it)
//! and keeps the fastest (`Cuda::choose_gemm`). The cost model decides when tuning is off
//! (`VLA_GEMM_AUTOTUNE=0`) or a shape first appears while a graph is recorded: it picks the tile and
//! split-K factor with the lowest estimated time: waves of output tiles over the SMs (padding at the
//! M and N edges counted), a per-tile efficiency (smaller warp tiles feed the tensor cores worse),
//! and, for split-K, the partial-sum traffic and the reduce launch. Tiles with `modelled = false`
//! stay outside the model (the tuner and [`super::Cuda::force_gemm_tile`] / `VLA_GEMM_TILE=name`
//! still use them).

/// K depth of one shared-memory tile (`BK` in `gemm.cu` and `gemm_sm90.cu`): split-K ranges are
/// multiples of it.
pub const K_TILE: usize = 64;

/// One tile configuration.
#[derive(Debug, Clone, Copy)]
pub struct GemmTile {
    /// Kernel of the plain product, and of the SiLU·mul dual product.
    pub plain: &'static str,
    pub dual: &'static str,
    pub bm: usize,
    pub bn: usize,
    pub warps: usize,
    /// Pipeline stages, and shared-memory bytes per tile row of one stage (K_TILE bf16 plus the
    /// layout's padding).
    pub stages: usize,
    pub row_bytes: usize,
    /// Relative tensor-core efficiency in the cost model.
    pub eff: f64,
    /// Whether the cost model considers it.
    pub modelled: bool,
    /// Hopper only (`gemm_tma_*` of `gemm_sm90.cu`, compiled for sm_90a): operands loaded by the
    /// Tensor Memory Accelerator into `wgmma` tiles. The kernel takes `TmaGemmParams` (tensor maps
    /// of A and W), its row tiles vary fastest in the grid, and its shared memory holds the stage
    /// barriers and the 1 KB alignment slack as well.
    pub tma: bool,
    /// TMA tiles launched as clusters of this many blocks along M (1: no cluster): each block loads
    /// 1/cluster of every weight box and the copy engine multicasts it to the cluster's blocks, so
    /// a weight tile crosses L2 once per cluster. The grid's row tiles round up to a multiple.
    /// Opt-in (`VLA_GEMM_CLUSTER=1`, [`super::Switch::GemmCluster`]): slower than the best
    /// unclustered tile in runs 10 and 14.
    pub cluster: usize,
    /// Swapped TMA tiles (`gemm_tmat_*`): the weights on the MMA's M side (`bn` rows, 128 or 256,
    /// half per consumer; dual: `bn / 2` gate and `bn / 2` up rows of `bn / 2` channels) and `bm`
    /// activation rows on its N side, which any multiple of 8 can be (72 covers 280 rows as 288).
    pub swap: bool,
}

impl GemmTile {
    pub const fn threads(&self) -> u32 {
        (self.warps * 32) as u32
    }
    /// Dynamic shared memory: `stages` × (BM + BN) rows of `row_bytes` (TMA tiles: plus two
    /// 8-byte barriers per stage and 1 KB to align the base).
    pub const fn smem(&self) -> usize {
        let tiles = self.stages * (self.bm + self.bn) * self.row_bytes;
        if self.tma {
            tiles + 16 * self.stages + 1024
        } else {
            tiles
        }
    }
    /// TMA tiles: rows of one weight box (`gemm_tma_body`: the whole BN, or in the dual product a
    /// consumer's gate or up half; a consumer owns all BN columns at BM = 128, half at BM = 64).
    /// In a cluster, one block's share of them: whole 8-row swizzle atoms, the last block taking
    /// the rest ([`Self::w_box_rows_last`]).
    pub const fn w_box_rows(&self, dual: bool) -> usize {
        let rows = self.w_tile_rows(dual);
        if self.cluster > 1 {
            rows / self.cluster / 8 * 8
        } else {
            rows
        }
    }
    /// The last block of a cluster's share of a weight box (without a cluster: all of it).
    pub const fn w_box_rows_last(&self, dual: bool) -> usize {
        self.w_tile_rows(dual) - (self.cluster - 1) * self.w_box_rows(dual)
    }
    const fn w_tile_rows(&self, dual: bool) -> usize {
        if self.swap {
            return if dual { self.bn / 2 } else { self.bn };
        }
        let per_consumer = if self.bm == 128 { self.bn } else { self.bn / 2 };
        if dual {
            per_consumer / 2
        } else {
            self.bn
        }
    }
    /// Row tiles of the grid for `m` rows (a multiple of the cluster).
    pub const fn row_tiles(&self, m: usize) -> usize {
        m.div_ceil(self.bm).div_ceil(self.cluster) * self.cluster
    }
}

/// An mma.sync tile of `gemm.cu` (3 stages, rows padded by 8 bf16 for conflict-free ldmatrix).
const fn mma(
    plain: &'static str,
    dual: &'static str,
    bm: usize,
    bn: usize,
    warps: usize,
    eff: f64,
    modelled: bool,
) -> GemmTile {
    GemmTile {
        plain,
        dual,
        bm,
        bn,
        warps,
        stages: 3,
        row_bytes: (K_TILE + 8) * 2,
        eff,
        modelled,
        tma: false,
        cluster: 1,
        swap: false,
    }
}

/// A TMA tile of `gemm_sm90.cu` (two consumer warpgroups and a producer warp, swizzled rows of
/// 128 B, `stages` deep). In the cost model at twice the best mma.sync tile's efficiency (run 9 on
/// an H200: 1.5–2.3× at the prefill and tower shapes).
const fn tma(plain: &'static str, dual: &'static str, bm: usize, bn: usize, stages: usize) -> GemmTile {
    GemmTile {
        plain,
        dual,
        bm,
        bn,
        warps: 9,
        stages,
        row_bytes: K_TILE * 2,
        eff: 2.0,
        modelled: true,
        tma: true,
        cluster: 1,
        swap: false,
    }
}

/// A TMA tile launched as clusters of `cluster` blocks along M; outside the cost model.
const fn tma_cluster(
    plain: &'static str,
    dual: &'static str,
    bm: usize,
    bn: usize,
    stages: usize,
    cluster: usize,
) -> GemmTile {
    GemmTile { modelled: false, cluster, ..tma(plain, dual, bm, bn, stages) }
}

/// A swapped TMA tile of `rows` activation rows (the wgmma N) and 128 weight rows (or `bn` set
/// to 256); outside the cost model, so the tuner's timing decides where it runs.
const fn tma_swap(plain: &'static str, dual: &'static str, rows: usize, stages: usize) -> GemmTile {
    GemmTile { modelled: false, swap: true, ..tma(plain, dual, rows, 128, stages) }
}

/// Every tile, largest first.
pub const GEMM_TILES: &[GemmTile] = &[
    mma("gemm_128x128", "gemm_dual_128x128", 128, 128, 4, 1.0, true),
    mma("gemm_96x128", "gemm_dual_96x128", 96, 128, 4, 0.97, true),
    mma("gemm_64x128", "gemm_dual_64x128", 64, 128, 4, 0.9, true),
    mma("gemm_64x64", "gemm_dual_64x64", 64, 64, 4, 0.7, true),
    mma("gemm_w8_128x256", "gemm_dual_w8_128x256", 128, 256, 8, 1.0, false),
    mma("gemm_w8_128x128", "gemm_dual_w8_128x128", 128, 128, 8, 1.0, false),
    tma("gemm_tma_128x256", "gemm_dual_tma_128x256", 128, 256, 4),
    tma("gemm_tma_128x192", "gemm_dual_tma_128x192", 128, 192, 5),
    tma("gemm_tma_128x128", "gemm_dual_tma_128x128", 128, 128, 6),
    tma("gemm_tma_128x96", "gemm_dual_tma_128x96", 128, 96, 7),
    tma("gemm_tma_64x256", "gemm_dual_tma_64x256", 64, 256, 5),
    tma("gemm_tma_64x192", "gemm_dual_tma_64x192", 64, 192, 6),
    tma_cluster("gemm_tma_128x192_c2", "gemm_dual_tma_128x192_c2", 128, 192, 5, 2),
    tma_cluster("gemm_tma_128x192_c3", "gemm_dual_tma_128x192_c3", 128, 192, 5, 3),
    tma_cluster("gemm_tma_128x96_c3", "gemm_dual_tma_128x96_c3", 128, 96, 7, 3),
    tma_cluster("gemm_tma_64x192_c5", "gemm_dual_tma_64x192_c5", 64, 192, 6, 5),
    tma_swap("gemm_tmat_64", "gemm_dual_tmat_64", 64, 9),
    tma_swap("gemm_tmat_72", "gemm_dual_tmat_72", 72, 8),
    tma_swap("gemm_tmat_96", "gemm_dual_tmat_96", 96, 8),
    tma_swap("gemm_tmat_128", "gemm_dual_tmat_128", 128, 7),
    tma_swap("gemm_tmat_144", "gemm_dual_tmat_144", 144, 6),
    // 256 weight rows (dual: 128 channels a tile): half the column tiles.
    GemmTile { bn: 256, ..tma_swap("gemm_tmatw_96", "gemm_dual_tmatw_96", 96, 5) },
    GemmTile { cluster: 2, ..tma_swap("gemm_tmat_72_c2", "gemm_dual_tmat_72_c2", 72, 8) },
    GemmTile { cluster: 4, ..tma_swap("gemm_tmat_72_c4", "gemm_dual_tmat_72_c4", 72, 8) },
    GemmTile { cluster: 2, ..tma_swap("gemm_tmat_144_c2", "gemm_dual_tmat_144_c2", 144, 6) },
];

/// The tile named `name` (its plain kernel's name), as an index into [`GEMM_TILES`].
pub fn tile_index(name: &str) -> Option<usize> {
    GEMM_TILES.iter().position(|t| t.plain == name)
}

/// The best (tile index, split-K factor) for an `m × n_out × k` product on `sms` SMs with
/// `smem_max` bytes of shared memory per block (`sm90a`: the Hopper tiles are loaded); only tile
/// `only` when given (and available: else the smallest tile).
#[allow(clippy::too_many_arguments)]
pub fn pick(
    m: usize,
    n_out: usize,
    k: usize,
    dual: bool,
    sms: usize,
    smem_max: usize,
    sm90a: bool,
    only: Option<usize>,
) -> (usize, usize) {
    // Rough H100-class rates; only their ratio to each other matters for the choice.
    const SM_RATE: f64 = 3.0e12; // tensor FLOP/s of one SM with mma.sync
    const BW: f64 = 2.5e12; // bytes/s for the split-K partials
    let sms = sms.max(1);
    let mut best = (3, 1usize);
    let mut best_t = f64::INFINITY;
    for (i, t) in GEMM_TILES.iter().enumerate() {
        let allowed = match only {
            Some(o) => o == i,
            None => t.modelled,
        };
        if !allowed || t.smem() > smem_max || (t.tma && !sm90a) {
            continue;
        }
        let bn_out = if dual { t.bn / 2 } else { t.bn };
        let tiles = t.row_tiles(m) * n_out.div_ceil(bn_out);
        let max_split = if dual || k < 1024 { 1 } else { (k / 512).min(8) };
        for splits in 1..=max_split {
            let ks = k.div_ceil(splits).div_ceil(K_TILE) * K_TILE;
            let waves = (tiles * splits).div_ceil(sms);
            let mut est = waves as f64 * 2.0 * (t.bm * t.bn * ks) as f64 / (SM_RATE * t.eff);
            if splits > 1 {
                est += (2 * splits * m * n_out * 4) as f64 / BW + 2e-6;
            }
            if est < best_t * 0.98 {
                best_t = est;
                best = (i, splits);
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_tile_kernel_is_in_the_gemm_source() {
        for t in GEMM_TILES {
            let src = if t.tma { &vla_kernels::GEMM_SM90 } else { &vla_kernels::GEMM };
            assert!(src.kernels.contains(&t.plain) && src.kernels.contains(&t.dual), "{t:?}");
        }
        assert_eq!(GEMM_TILES.iter().filter(|t| t.modelled).count(), 10);
    }

    #[test]
    fn cluster_tiles_split_their_weight_boxes_on_swizzle_atoms() {
        let clustered: Vec<_> = GEMM_TILES.iter().filter(|t| t.cluster > 1).collect();
        assert_eq!(clustered.len(), 7);
        for t in clustered {
            // `gemm_tma_body`: shares of whole 8-row swizzle atoms, of the whole tile (plain) or of a
            // consumer's gate or up half (dual; a consumer has all BN columns at BM = 128, half at 64;
            // a swapped tile's 128 weight rows are 64 gate and 64 up rows).
            assert!(t.tma && !t.modelled, "{t:?}");
            let consumer = if t.bm == 128 { t.bn } else { t.bn / 2 };
            for dual in [false, true] {
                let (share, last) = (t.w_box_rows(dual), t.w_box_rows_last(dual));
                let whole = match (t.swap, dual) {
                    (true, true) => t.bn / 2,
                    (false, true) => consumer / 2,
                    (_, false) => t.bn,
                };
                assert!(share >= 8 && share % 8 == 0 && last >= share && last % 8 == 0, "{t:?} dual {dual}");
                assert_eq!(share * (t.cluster - 1) + last, whole, "{t:?} dual {dual}");
            }
            assert_eq!(t.row_tiles(280) % t.cluster, 0);
            assert!(t.row_tiles(280) * t.bm >= 280 && t.row_tiles(1) == t.cluster);
        }
        let c3 = &GEMM_TILES[tile_index("gemm_tma_128x192_c3").unwrap()];
        assert_eq!((c3.row_tiles(261), c3.row_tiles(385), c3.w_box_rows(false), c3.w_box_rows(true)), (3, 6, 64, 32));
        let c5 = &GEMM_TILES[tile_index("gemm_tma_64x192_c5").unwrap()];
        assert_eq!(
            (c5.row_tiles(280), c5.row_tiles(17), c5.w_box_rows(false), c5.w_box_rows_last(false)),
            (5, 5, 32, 64)
        );
        assert_eq!((c5.w_box_rows(true), c5.w_box_rows_last(true)), (8, 16));
        let plain = &GEMM_TILES[tile_index("gemm_tma_64x192").unwrap()];
        assert_eq!((plain.w_box_rows(true), plain.w_box_rows_last(true)), (48, 48));
    }

    #[test]
    fn swapped_tiles_box_the_weights_in_128_rows_and_the_activations_in_their_own() {
        let swapped: Vec<_> = GEMM_TILES.iter().filter(|t| t.swap).collect();
        assert_eq!(swapped.len(), 9);
        for t in swapped {
            // `gemm_tmat_body`: 128 or 256 weight rows (dual: half gate and half up rows), clusters
            // only at 128, and `bm` activation rows, a wgmma N (a multiple of 8 up to 256).
            assert!(t.tma && !t.modelled && t.bm % 8 == 0 && t.bm <= 256, "{t:?}");
            assert!(t.bn == 128 || (t.bn == 256 && t.cluster == 1), "{t:?}");
            assert_eq!(t.w_box_rows(false) * t.cluster, t.bn, "{t:?}");
            assert_eq!(t.w_box_rows(true) * t.cluster, t.bn / 2, "{t:?}");
            assert!(t.smem() <= 227 * 1024, "{t:?}: {} B of shared memory", t.smem());
        }
        let t72 = &GEMM_TILES[tile_index("gemm_tmat_72").unwrap()];
        // The prefill's 280 rows in four tiles of 72 (288), the towers' 261 and 256 alike.
        assert_eq!((t72.row_tiles(280), t72.row_tiles(261), t72.row_tiles(256)), (4, 4, 4));
        let c4 = &GEMM_TILES[tile_index("gemm_tmat_72_c4").unwrap()];
        assert_eq!((c4.row_tiles(280), c4.row_tiles(17), c4.w_box_rows(false), c4.w_box_rows(true)), (4, 4, 32, 16));
    }

    #[test]
    fn the_model_uses_modelled_tiles_and_a_forced_tile_is_kept() {
        let (i, _) = pick(280, 4096, 4096, false, 132, 227 * 1024, true, None);
        assert!(GEMM_TILES[i].modelled && GEMM_TILES[i].tma, "Hopper: a TMA tile");
        let (i, _) = pick(280, 4096, 4096, false, 132, 227 * 1024, false, None);
        assert!(GEMM_TILES[i].modelled && !GEMM_TILES[i].tma, "elsewhere: an mma.sync tile");
        let w8 = tile_index("gemm_w8_128x128").unwrap();
        assert_eq!(pick(280, 4096, 4096, false, 132, 227 * 1024, true, Some(w8)).0, w8);
        // A forced tile that does not fit the shared memory falls back to the smallest.
        let big = tile_index("gemm_w8_128x256").unwrap();
        assert_eq!(pick(280, 4096, 4096, false, 132, 99 * 1024, true, Some(big)).0, 3);
        // A Hopper tile is only taken where its module is loaded.
        let tma = tile_index("gemm_tma_128x128").unwrap();
        assert_eq!(pick(280, 4096, 4096, false, 132, 227 * 1024, true, Some(tma)).0, tma);
        assert_eq!(pick(280, 4096, 4096, false, 132, 227 * 1024, false, Some(tma)).0, 3);
    }
}
