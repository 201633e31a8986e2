//! Kernel parameter blocks, `#[repr(C)]` mirrors of the structs in `kernels/cu/*.cu` (each kernel
//! takes one struct by value). Pointers are raw device addresses, already offset to the window.

use cudarc::driver::DeviceRepr;

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue {
    pub bias: u64,
    pub scale: u64,
    pub act: i32,
    pub residual: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct GemmParams {
    pub a: u64,
    pub w: u64,
    pub w2: u64,
    pub c: u64,
    pub partial: u64,
    pub ep: Epilogue,
    pub m: i32,
    pub n: i32,
    pub k: i32,
    pub lda: i32,
    pub ldw: i32,
    pub ldc: i32,
    pub k_split: i32,
    /// The product stores bf16 rows of `ldc` (the next product's operand), padding zeroed.
    pub c_bf16: i32,
}

/// `TmaGemmParams` of `gemm_sm90.cu`: the tensor maps (opaque `CUtensorMap`s, 128-byte aligned)
/// of A, W and W2 (the dual product's up projection, or a grouped launch's second weight; unused
/// otherwise), of the last block's share of W and W2 (cluster tiles; unused otherwise), the GEMM's
/// own block, and a grouped launch's third weight and outputs.
#[repr(C, align(128))]
#[derive(Debug, Clone, Copy, Default)]
pub struct TmaGemmParams {
    pub a: TensorMap,
    pub w: TensorMap,
    pub w2: TensorMap,
    pub wl: TensorMap,
    pub w2l: TensorMap,
    pub g: GemmParams,
    pub w3: TensorMap,
    pub grp: TmaGroup,
    /// Launched programmatically: the producer issues its first stages' weights before the wait.
    pub early_w: i32,
}

/// `TmaGroup` of `gemm_sm90.cu`: with `on`, the grid's column tiles take W's product (`g`'s N, C
/// and ldc), then W2's, then W3's, whose N, output and stride are here.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct TmaGroup {
    pub c: [u64; 2],
    pub n: [i32; 2],
    pub ldc: [i32; 2],
    pub on: i32,
    /// A prefill's q|k|v in swapped tiles: head dim of the RoPE of the first two products (0:
    /// none; row r at position r), its (cos, sin) table, and bf16 rows of the second and third
    /// (0: none).
    pub rope_hd: i32,
    pub cs: u64,
    pub k16: u64,
    pub v16: u64,
}

#[repr(C, align(128))]
#[derive(Debug, Clone, Copy, Default)]
pub struct TensorMap(pub [u64; 16]);

/// `GemvTmaParams` of `gemv_sm90.cu`: one row through the TMA GEMV. `w` (and the dual product's
/// up projection `w2`) in boxes of 64 columns × 8 rows; `nw`: the `_rn` kernel's RMSNorm weights.
#[repr(C, align(128))]
#[derive(Debug, Clone, Copy, Default)]
pub struct GemvTmaParams {
    pub w: TensorMap,
    pub w2: TensorMap,
    pub x: u64,
    pub y: u64,
    pub nw: u64,
    pub ep: Epilogue,
    pub n: i32,
    pub k: i32,
    pub eps: f32,
    pub pad: i32,
}

/// `GemvTmaChainParams` of `gemv_sm90.cu`: the decode chain on the TMA GEMV, o (residual into
/// h), RMSNorm + gate|up (`w2`: up, `nw`: the norm), down (residual into h), with the chain's grid
/// barrier; the `_attn` kernels run the layer's decode attention `att` first.
#[repr(C, align(128))]
#[derive(Debug, Clone, Copy, Default)]
pub struct GemvTmaChainParams {
    pub m: [GemvTmaParams; 3],
    /// The grid barrier's one u32 word (`grid_barrier` in `common.cuh`).
    pub bar: u64,
    pub att: AttnParams,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct ReduceParams {
    pub partial: u64,
    pub c: u64,
    pub ep: Epilogue,
    pub m: i32,
    pub n: i32,
    pub ldc: i32,
    pub splits: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct ToBf16Params {
    pub s: u64,
    pub d: u64,
    pub rows: i32,
    pub cols: i32,
    pub lds: i32,
    pub ldd: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct GemvParams {
    pub x: u64,
    pub w: u64,
    pub w2: u64,
    pub y: u64,
    pub ep: Epilogue,
    pub rows: i32,
    pub n: i32,
    pub k: i32,
    pub ldx: i32,
    pub ldw: i32,
    pub ldy: i32,
    /// The `_rn` kernels: RMSNorm weights applied to x first (0 otherwise).
    pub nw: u64,
    pub eps: f32,
    pub pad: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct Gemv3Params {
    pub m: [GemvParams; 3],
    /// The RoPE (cos, sin) table when `rope` is not 0.
    pub cs: u64,
    /// Each matrix's warp tasks: its rows, or a rotated matrix's row pairs.
    pub tasks: [i32; 3],
    /// Bit i: matrix i's rows are heads of `hd`, stored rotated at positions `pos0 + r`.
    pub rope: i32,
    pub hd: i32,
    pub pos0: i32,
    /// 1: the balanced task order (`gemv_task0` in `gemv.cu`).
    pub balanced: i32,
    pub pad: i32,
}

impl Gemv3Params {
    /// 8-warp blocks of its warp tasks (one block per 8 tasks of the three matrices).
    pub fn blocks(&self) -> usize {
        self.tasks.iter().map(|&t| t.max(0) as usize).sum::<usize>().div_ceil(8)
    }
}

/// `gemv_chain_r1`: o, gate|up (RMSNorm folded in), down, with a grid barrier between them.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct ChainParams {
    pub m: [GemvParams; 3],
    /// The grid barrier's one u32 word (`grid_barrier` in `common.cuh`).
    pub bar: u64,
    /// 128-byte lines of each next row pulled into L2 before a barrier.
    pub pf_lines: i32,
    /// 1: the balanced task order (`gemv_task0` in `gemv.cu`).
    pub balanced: i32,
    /// 128-byte lines of each o row pulled into L2 while the attention before still runs.
    pub pf0_lines: i32,
    /// 128-byte lines of each warp's first gate|up rows (both matrices) pulled into L2 at the
    /// chain's start.
    pub pf_mlp_lines: i32,
    /// The same for each warp's first down row.
    pub pf_down_lines: i32,
    /// The same for each warp's first row of the next layer's q|k|v (the chains with that phase).
    pub pf_qkv_lines: i32,
}

/// `gemv_chain_qkv_r1`: the chain, then the next layer's RMSNorm + q|k|v + RoPE after a fourth
/// barrier.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct ChainQkvParams {
    pub c: ChainParams,
    pub qkv: Gemv3Params,
}

/// `gemv_chain_attn_r1`: the layer's decode attention, a grid barrier, then the chain.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct ChainAttnParams {
    pub c: ChainParams,
    pub att: AttnParams,
}

/// `gemv_chain_qkv_attn_r1`: the attention, the chain, then the next layer's q|k|v.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct ChainQkvAttnParams {
    pub c: ChainParams,
    pub qkv: Gemv3Params,
    pub att: AttnParams,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct AttnParams {
    pub q: u64,
    pub k: u64,
    pub v: u64,
    pub o: u64,
    pub part_o: u64,
    pub part_ml: u64,
    /// Per-head split counters of the warp decode kernels (zero between launches), or 0.
    pub ticket: u64,
    pub q_rows: i32,
    pub kv_rows: i32,
    pub heads: i32,
    pub kv_heads: i32,
    pub hd: i32,
    pub ldq: i32,
    pub ldk: i32,
    pub ldv: i32,
    pub ldo: i32,
    pub causal: i32,
    pub causal_off: i32,
    pub splits: i32,
    pub chunk: i32,
    pub scale: f32,
    /// Key/value rows the warp decode kernels may load before waiting on the kernel before.
    pub kv_ready: i32,
    pub pad: i32,
    /// `attn_tc16_*`: the keys and values as bf16 rows of the f32 ones' strides (else 0).
    pub k16: u64,
    pub v16: u64,
    /// `attn_tc*` with one split: the output also as bf16 rows of `ldo` (else 0).
    pub o16: u64,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct NormParams {
    pub x: u64,
    pub w: u64,
    pub b: u64,
    pub y: u64,
    pub rows: i32,
    pub dim: i32,
    pub eps: f32,
    /// `_bf16` kernels: the bf16 output's row stride.
    pub ld16: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct RopeParams {
    pub x: u64,
    /// `rope_qk`'s second tensor (0 otherwise).
    pub y: u64,
    /// The (cos, sin) table, `float2` `[pos][hd / 2]`.
    pub cs: u64,
    pub rows: i32,
    pub heads: i32,
    pub heads_y: i32,
    pub hd: i32,
    pub ldx: i32,
    pub ldy: i32,
    pub pos0: i32,
    pub pad: i32,
    /// `rope_qk16`: the values (laid out as `y`), and where the rotated keys and the values go
    /// as bf16 (laid out as `y` too); 0 otherwise.
    pub v: u64,
    pub y16: u64,
    pub v16: u64,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct BlockParams {
    pub x: u64,
    pub p: u64,
    pub rows: i32,
    pub cols: i32,
    pub ld: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct CopyParams {
    pub s: u64,
    pub d: u64,
    pub rows: i32,
    pub cols: i32,
    pub lds: i32,
    pub ldd: i32,
}

/// `stamp_clock`: the device clock into `d[2 * slot]` (low) and `d[2 * slot + 1]` (high).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct StampParams {
    pub d: u64,
    pub slot: i32,
    pub pad: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct FillParams {
    pub d: u64,
    pub n: i64,
    pub value: u32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct RandParams {
    pub d: u64,
    pub n: i64,
    pub seed: u64,
    pub scale: f32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct EmbedParams {
    pub table: u64,
    pub ids: u64,
    pub out: u64,
    pub err: u64,
    pub n: i32,
    pub i0: i32,
    pub dim: i32,
    pub ldw: i32,
    pub vocab: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct PatchParams {
    pub px: u64,
    pub out: u64,
    pub c0: i32,
    pub channels: i32,
    pub size: i32,
    pub patch: i32,
}

/// Towers `normalize_rgb8` normalises for at once (`NORM_MAX_TOWERS` in `patchify.cu`).
pub const NORM_MAX_TOWERS: usize = 4;

/// `normalize_rgb8`: an 8-bit HWC image to each tower's normalised CHW planes.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct NormRgbParams {
    pub rgb: u64,
    pub out: u64,
    pub hw: i32,
    pub towers: i32,
    pub mean: [f32; NORM_MAX_TOWERS * 3],
    pub std: [f32; NORM_MAX_TOWERS * 3],
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct ArgmaxParams {
    pub x: u64,
    pub ids: u64,
    pub n: i32,
    pub slot: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct MmParams {
    pub a: u64,
    pub b: u64,
    pub c: u64,
    pub a_rs: i64,
    pub a_cs: i64,
    pub b_rs: i64,
    pub b_cs: i64,
    pub m: i32,
    pub n: i32,
    pub k: i32,
    pub ldc: i32,
    pub accumulate: i32,
    pub pad: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct SalienceParams {
    pub w: u64,
    pub g: u64,
    pub row_sum: u64,
    pub row_abs: u64,
    pub col_sum: u64,
    pub col_abs: u64,
    pub rows: i32,
    pub cols: i32,
    pub ldw: i32,
    pub rows_per_block: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct AttnBwdParams {
    pub q: u64,
    pub k: u64,
    pub v: u64,
    pub o: u64,
    pub d_o: u64,
    pub dq: u64,
    pub dk: u64,
    pub dv: u64,
    pub p: u64,
    pub ds: u64,
    pub q_rows: i32,
    pub kv_rows: i32,
    pub heads: i32,
    pub kv_heads: i32,
    pub hd: i32,
    pub causal: i32,
    pub offset: i32,
    pub scale: f32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct NormBackParams {
    pub x: u64,
    pub w: u64,
    pub dy: u64,
    pub dx: u64,
    pub rows: i32,
    pub dim: i32,
    pub eps: f32,
    pub pad: i32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct SwigluBackParams {
    pub a: u64,
    pub b: u64,
    pub dh: u64,
    pub da: u64,
    pub db: u64,
    pub n: i64,
}

// SAFETY: plain-old-data `#[repr(C)]` structs of integers, floats and device addresses, laid out as
// the CUDA structs they mirror (checked by the size test below).
unsafe impl DeviceRepr for GemmParams {}
unsafe impl DeviceRepr for TmaGemmParams {}
unsafe impl DeviceRepr for ReduceParams {}
unsafe impl DeviceRepr for ToBf16Params {}
unsafe impl DeviceRepr for GemvParams {}
unsafe impl DeviceRepr for GemvTmaParams {}
unsafe impl DeviceRepr for GemvTmaChainParams {}
unsafe impl DeviceRepr for Gemv3Params {}
unsafe impl DeviceRepr for ChainParams {}
unsafe impl DeviceRepr for ChainQkvParams {}
unsafe impl DeviceRepr for ChainAttnParams {}
unsafe impl DeviceRepr for ChainQkvAttnParams {}
unsafe impl DeviceRepr for AttnParams {}
unsafe impl DeviceRepr for NormParams {}
unsafe impl DeviceRepr for RopeParams {}
unsafe impl DeviceRepr for BlockParams {}
unsafe impl DeviceRepr for CopyParams {}
unsafe impl DeviceRepr for FillParams {}
unsafe impl DeviceRepr for StampParams {}
unsafe impl DeviceRepr for RandParams {}
unsafe impl DeviceRepr for EmbedParams {}
unsafe impl DeviceRepr for PatchParams {}
unsafe impl DeviceRepr for NormRgbParams {}
unsafe impl DeviceRepr for ArgmaxParams {}
unsafe impl DeviceRepr for MmParams {}
unsafe impl DeviceRepr for SalienceParams {}
unsafe impl DeviceRepr for AttnBwdParams {}
unsafe impl DeviceRepr for NormBackParams {}
unsafe impl DeviceRepr for SwigluBackParams {}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::size_of;

    /// Sizes as the CUDA compiler lays out the same structs (x86-64 / aarch64, LP64).
    #[test]
    fn layouts_match_the_cuda_structs() {
        assert_eq!(size_of::<Epilogue>(), 24);
        assert_eq!(size_of::<GemmParams>(), 96);
        assert_eq!(size_of::<TmaGemmParams>(), 1024);
        assert_eq!(std::mem::offset_of!(TmaGemmParams, g), 640);
        assert_eq!(std::mem::offset_of!(TmaGemmParams, w3), 768);
        assert_eq!(std::mem::offset_of!(TmaGemmParams, grp), 896);
        assert_eq!(size_of::<TmaGroup>(), 64);
        assert_eq!(size_of::<ReduceParams>(), 56);
        assert_eq!(size_of::<ToBf16Params>(), 32);
        assert_eq!(size_of::<GemvParams>(), 96);
        assert_eq!(size_of::<GemvTmaParams>(), 384);
        assert_eq!(std::mem::offset_of!(GemvTmaParams, ep), 280);
        assert_eq!(size_of::<GemvTmaChainParams>(), 1408);
        assert_eq!(std::mem::offset_of!(GemvTmaChainParams, bar), 1152);
        assert_eq!(std::mem::offset_of!(GemvTmaChainParams, att), 1160);
        assert_eq!(size_of::<Gemv3Params>(), 328);
        assert_eq!(size_of::<ChainParams>(), 320);
        assert_eq!(size_of::<ChainQkvParams>(), 648);
        assert_eq!(size_of::<ChainAttnParams>(), 464);
        assert_eq!(size_of::<ChainQkvAttnParams>(), 792);
        assert_eq!(size_of::<AttnParams>(), 144);
        assert_eq!(size_of::<NormParams>(), 48);
        assert_eq!(size_of::<RopeParams>(), 80);
        assert_eq!(size_of::<BlockParams>(), 32);
        assert_eq!(size_of::<CopyParams>(), 32);
        assert_eq!(size_of::<FillParams>(), 24);
        assert_eq!(size_of::<StampParams>(), 16);
        assert_eq!(size_of::<RandParams>(), 32);
        assert_eq!(size_of::<EmbedParams>(), 56);
        assert_eq!(size_of::<PatchParams>(), 32);
        assert_eq!(size_of::<NormRgbParams>(), 120);
        assert_eq!(size_of::<ArgmaxParams>(), 24);
        assert_eq!(size_of::<MmParams>(), 80);
        assert_eq!(size_of::<SalienceParams>(), 64);
        assert_eq!(size_of::<AttnBwdParams>(), 112);
        assert_eq!(size_of::<NormBackParams>(), 48);
        assert_eq!(size_of::<SwigluBackParams>(), 48);
    }
}
