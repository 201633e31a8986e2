//! The CUDA backend (feature `cuda`): the kernels of `vla-kernels`, compiled with NVRTC for the
//! GPU's own architecture at construction (CUBINs cached on disk), launched on one stream.
//!
//! Storage: weight matrices are bf16 on the device, uploaded once, rows padded with zeros to
//! `bf16_row_stride` (128 bytes by default) so every weight row is aligned; activations, parameter vectors and the KV
//! cache are f32, like the CPU reference, so every elementwise op, norm and softmax matches it to
//! f32 rounding. Products round their activation operand to bf16 on the tensor-core path (rows > 8,
//! as the reference's bf16 activations are) and keep it f32 on the GEMV path (decode, rows ≤ 8).
//!
//! Every buffer comes from [`Backend::alloc`] (the model plans them at load); the ops themselves
//! never allocate, except the attention split scratch, which grows once to the largest decode shape
//! seen, and the RoPE (cos, sin) tables, made at the first use of a (theta, head dim) and grown when a
//! call needs more positions (both stream-ordered, before any graph capture).

mod backward;
mod device;
pub mod floor;
mod kv16;
pub mod params;
pub mod sweep;
pub mod switches;
pub mod tiles;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use cudarc::driver::sys::{CUgraphInstantiate_flags, CUlaunchAttributeID, CUlaunchAttributeValue, CUstreamCaptureMode};
use cudarc::driver::{
    CudaContext, CudaEvent, CudaFunction, CudaGraph, CudaSlice, CudaStream, DevicePtr, DeviceRepr, LaunchConfig,
    PushKernelArg,
};
use half::bf16;
use tracing::{debug, warn};

/// The cudarc this backend is built on (benchmarks and tests use its events, graphs and cuBLAS).
pub use cudarc;
pub use device::{precompile_kernels, DeviceInfo, Precompiled};
use params::*;
pub use switches::Switch;
use switches::Switches;

use super::rope::RopeFreqs;
use super::{extent, Activation, AttentionShape, AttnInputs, Backend, Layout, NextQkv, RopeSpec};
use crate::checkpoint::{Dtype, TensorRef};
use crate::error::{Error, Result};

pub(crate) fn err(msg: impl Into<String>) -> Error {
    Error::Backend { backend: "cuda", msg: msg.into() }
}

/// Dynamic shared memory of the prefill attention kernel for head dim `hd` (Q, K, V tiles).
pub(crate) const fn attn_prefill_smem(hd: usize) -> usize {
    (16 * hd + 32 * (hd + 1) + 32 * hd) * 4
}

/// The tensor-core attention kernels by the (padded) head dim each handles: one key group per
/// block, and two (`attn_tc2_*`: each group its own K and V tiles, twice the shared memory).
pub(crate) const ATTN_TC: &[(&str, &str, usize)] = &[
    ("attn_tc_d32", "attn_tc2_d32", 32),
    ("attn_tc_d64", "attn_tc2_d64", 64),
    ("attn_tc_d80", "attn_tc2_d80", 80),
    ("attn_tc_d96", "attn_tc2_d96", 96),
    ("attn_tc_d128", "attn_tc2_d128", 128),
];

/// Dynamic shared memory of the tensor-core attention kernel (per key group): K and V tiles of
/// 64 bf16 rows of `dp + 8` (the Q tile reuses group 0's K tile before the key loop).
pub(crate) const fn attn_tc_smem(dp: usize) -> usize {
    2 * 64 * (dp + 8) * 2
}

/// Rows up to which a product runs as a GEMV (decode) instead of the tensor-core GEMM.
pub const GEMV_MAX_ROWS: usize = 8;

/// Activations: f32 on the device.
pub struct CudaBuf {
    data: CudaSlice<f32>,
    len: usize,
}

impl CudaBuf {
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// A weight matrix `[rows, cols]` in bf16, row stride `ld` (`bf16_row_stride`, zero padded).
pub struct CudaMat {
    pub rows: usize,
    pub cols: usize,
    pub ld: usize,
    data: CudaSlice<u16>,
}

impl CudaMat {
    /// The device storage (bf16 bits, `rows × ld`), e.g. to hand to cuBLAS as a yardstick.
    pub fn raw(&self) -> &CudaSlice<u16> {
        &self.data
    }
}

/// A parameter vector (bias, norm weight, position embedding) in f32.
pub struct CudaVector {
    data: CudaSlice<f32>,
    len: usize,
}

/// Token ids on the device.
pub struct CudaIds {
    data: CudaSlice<u32>,
    len: usize,
}

/// The CUDA backend on one GPU.
pub struct Cuda {
    ctx: Arc<CudaContext>,
    stream: Arc<CudaStream>,
    funcs: HashMap<&'static str, CudaFunction>,
    info: DeviceInfo,
    /// Bit 0: an embedding id was outside the vocabulary (set by the embed kernel).
    err_flag: CudaSlice<u32>,
    /// Decode attention split partials; grows only for very long contexts, and never while a graph
    /// is being recorded. Replaced buffers are kept alive (recorded graphs may point at them).
    scratch: Mutex<Scratch<f32>>,
    /// bf16 copy of a GEMM's activation operand (rows × K padded to [`bf16_row_stride`]), and split-K partial sums.
    a16: Mutex<Scratch<u16>>,
    /// An MLP's activations as its second product's bf16 operand ([`Cuda::mlp_rows`],
    /// [`Backend::layer_norm_mlp`]).
    act16: Mutex<Scratch<u16>>,
    partial: Mutex<Scratch<f32>>,
    /// Recorded decode graphs by key, most recent last.
    graphs: Mutex<Vec<(u64, Graph)>>,
    capturing: AtomicBool,
    /// Index into [`tiles::GEMM_TILES`] of a forced GEMM tile (`usize::MAX`: the cost model).
    gemm_force: AtomicUsize,
    /// Measured GEMM choices (tile index, split-K) by [`GemmShape`]: each shape is timed on every
    /// tile the first time it runs outside graph recording (`VLA_GEMM_AUTOTUNE=0`: the cost model
    /// only).
    gemm_tuned: Mutex<HashMap<GemmShape, (usize, usize)>>,
    /// Measured choices for three products of one operand ([`Cuda::gemm3_a16`]) by (rows bucket,
    /// the three widths, K): a TMA tile for one grouped launch, or `None` for three launches.
    gemm3_tuned: Mutex<HashMap<Gemm3Shape, Option<usize>>>,
    /// Grouped launches made ([`Cuda::grouped_launches`]), and those of them that rotated their
    /// q and k ([`Cuda::rope_in_gemm_launches`]), for tests.
    grouped: AtomicUsize,
    rope_in_gemm: AtomicUsize,
    gemm_autotune: bool,
    /// Output of the tuning runs (a product's real output may be accumulated into).
    tune_out: Mutex<Scratch<f32>>,
    /// Per-head split counters of the warp decode attention ([`ATTN_TICKETS`] heads; each launch
    /// leaves them at zero).
    attn_tickets: CudaSlice<u32>,
    /// The on/off switches ([`Switch`]).
    switches: Switches,
    /// Blocks of each cluster GEMM tile that run at once ([`Cuda::gemm_slots`]), by tile index.
    cluster_slots: Mutex<HashMap<usize, usize>>,
    /// RoPE (cos, sin) tables by (theta bits, head dim): `float2` `[pos][head_dim / 2]`, from
    /// [`RopeFreqs::table`]. Grown (never rewritten) outside graph recording; replaced tables are
    /// kept alive because recorded graphs point at them.
    rope_tables: Mutex<HashMap<(u32, usize), Scratch<f32>>>,
    /// 128-byte lines of each of the next phase's rows the decode chain pulls into L2 before a
    /// barrier (`VLA_CHAIN_PREFETCH` in bytes, default 512, or [`Cuda::set_chain_prefetch`]).
    chain_prefetch: AtomicUsize,
    /// The same for the o rows, which the chain pulls in while the attention before it still runs
    /// (`VLA_CHAIN_PREFETCH_O` in bytes, default 1024, or [`Cuda::set_chain_prefetch_o`]).
    chain_prefetch_o: AtomicUsize,
    /// 128-byte lines of each warp's first gate|up rows (both matrices), of its first down row
    /// and of its first row of the next layer's q|k|v that the chain pulls into L2 at its start,
    /// while the attention before it and the o phase leave memory mostly idle
    /// ([`CHAIN_PREFETCH_START_KNOBS`] in bytes a row, [`CHAIN_PREFETCH_MLP_BYTES`] by default).
    chain_prefetch_start: [AtomicUsize; 3],
    /// The decode chain's weights streamed through shared memory, this many 2-KB pieces ahead per
    /// warp (`gemv_ring_*`; `VLA_CHAIN_RING`: 0 (default) for the L2-prefetching `gemv_chain_*`,
    /// 4, 8 or 16 (the tensor-core chain's); [`Cuda::set_chain_ring`]).
    chain_ring: AtomicUsize,
    /// The TMA GEMV's ring (KB a block, [`GEMV_TMA_RINGS_KB`]) and its grid (blocks per
    /// multiprocessor): `VLA_GEMV_TMA_RING`, `VLA_GEMV_TMA_BLOCKS`, or [`Cuda::set_gemv_tma`].
    gemv_tma_ring: AtomicUsize,
    gemv_tma_blocks: AtomicUsize,
    /// Blocks of a kernel (at its launches' block size) a multiprocessor holds at once, by kernel name.
    resident: Mutex<HashMap<&'static str, u32>>,
    /// The second stream of [`Backend::fork_join`], made at the first fork.
    side: Mutex<Option<Arc<Side>>>,
    /// Streams the prefill's q, k and v products may take (`VLA_STREAMS`, 1–3; default 2: q on
    /// one, k then v on the second; 3: v on the second stream's own side stream; 1 keeps
    /// everything on one stream). Run 13 (H100, three machines) timed the 7B prefill graph at
    /// 12.28–12.95 ms on 2 against 12.35–13.03 ms on 3, 2 ahead each time by 0.03–0.10 ms.
    streams: AtomicUsize,
    /// Whether this backend's launches are in a branch of [`Backend::fork_join`] now (a tower,
    /// which replays beside the other; see [`Switch::BranchSwapped`]).
    branch: AtomicBool,
    /// Decode attention blocks (heads × key splits) per multiprocessor that the split count aims
    /// for (`VLA_ATTN_DECODE_FILL`, 1–8, default [`ATTN_DECODE_FILL`]).
    attn_decode_fill: usize,
    /// Keys a cluster decode attention split aims for (`VLA_ATTN_CLUSTER_KEYS`, 8–128, default
    /// [`ATTN_CLUSTER_KEYS`]).
    attn_cluster_keys: usize,
    /// The chains' grid barrier word (its top bit flips at each barrier), one per stream.
    chain_bar: CudaSlice<u32>,
    /// The chain's grid when a test sets one ([`Cuda::set_chain_grid`]; 0: every block the GPU
    /// holds at once).
    chain_grid: AtomicUsize,
    /// Whether the chain launches cooperatively: 0 untried, 1 yes, 2 refused (then plainly,
    /// relying on its grid fitting the GPU).
    chain_coop: AtomicUsize,
    /// Layers whose attention ran inside a decode chain's launch ([`Cuda::fused_attention_layers`]).
    attn_in_chain: AtomicUsize,
    /// Of those, the layers whose launch also ran the next layer's q|k|v
    /// ([`Cuda::fused_layer_launches`]).
    layer_in_chain: AtomicUsize,
    /// Decode attentions launched as clusters ([`Cuda::attn_cluster_launches`]).
    attn_cluster_launches: AtomicUsize,
    /// Prefill attentions that wrote the o product's operand ([`Cuda::attn_operand_launches`]).
    attn_operand_launches: AtomicUsize,
    /// The prefill's keys and values as bf16 ([`Switch::AttnKv16`], `kv16.rs`).
    kv16: kv16::Kv16,
}

/// A second stream's backend and the two events that order it against the first stream.
struct Side {
    be: Cuda,
    fork: CudaEvent,
    join: CudaEvent,
}

/// Positions a RoPE table covers at least (a decode context is rarely longer: it then grows once).
const ROPE_TABLE_MIN: usize = 1024;

/// Heads the decode attention's fused split merge covers (more heads: a separate merge launch).
const ATTN_TICKETS: usize = 1024;
/// Most decode-attention splits of one head: `attn_combine_head` gives each split one of its 128
/// threads.
const ATTN_MAX_SPLITS: usize = 128;

/// A product's shape for the tuning table: row bucket (rows / 32, rounded up), output columns, K,
/// whether dual (SiLU·mul).
type GemmShape = (usize, usize, usize, bool, bool);

/// The tuning key of a product: rows in buckets of 32, so that prompts of nearby lengths share one
/// measurement and a new instruction length rarely costs a tuning pass (the choice hardly moves
/// within a bucket); and whether it runs in a branch of [`Backend::fork_join`] (its candidates
/// differ there).
fn gemm_key(m: usize, n_out: usize, k: usize, dual: bool, branch: bool) -> GemmShape {
    (m.div_ceil(32), n_out, k, dual, branch)
}

/// Three products of one operand: (rows in buckets of 32, the three widths, K).
type Gemm3Shape = (usize, [usize; 3], usize);
/// Three outputs (buffer, layout) of three products.
type Outs3<'o> = [(&'o mut CudaBuf, Layout); 3];

struct Scratch<T> {
    live: CudaSlice<T>,
    retired: Vec<CudaSlice<T>>,
}

/// A recorded graph. cudarc's `CudaGraph` is not `Send` because graph objects must not be used
/// from two threads at once; here every use goes through the `graphs` mutex.
struct Graph(CudaGraph);
// SAFETY: see above: all access is serialised by `Cuda::graphs`.
unsafe impl Send for Graph {}

/// Recorded graphs kept per backend (one per prompt length in use).
const MAX_GRAPHS: usize = 16;

/// Floats of attention split scratch allocated up front: heads × splits × (head_dim + 2) for
/// heads × splits ≤ 2·SMs + heads, head_dim ≤ 256 — far more than any decode shape up to 12k keys.
const SCRATCH_FLOATS: usize = 1 << 20;

fn ptr<T>(s: &CudaSlice<T>, st: &CudaStream) -> u64 {
    // Event tracking is off: the guard records nothing.
    let (p, _guard) = s.device_ptr(st);
    p
}

/// The tensor map of a row-major bf16 `rows × cols` matrix at `addr` (row stride `ld` elements) for
/// boxes of 64 columns × `box_rows` rows in the 128-byte swizzle (the TMA GEMM tiles). Boxes reaching
/// past the edges read zeros.
fn tensor_map(addr: u64, rows: usize, cols: usize, ld: usize, box_rows: usize) -> Result<TensorMap> {
    use cudarc::driver::sys::{
        cuTensorMapEncodeTiled, CUresult, CUtensorMap, CUtensorMapDataType, CUtensorMapFloatOOBfill,
        CUtensorMapInterleave, CUtensorMapL2promotion, CUtensorMapSwizzle,
    };
    let dims = [cols as u64, rows as u64];
    let strides = [(ld * 2) as u64];
    let boxes = [tiles::K_TILE as u32, box_rows as u32];
    let unit = [1u32, 1];
    let mut map = CUtensorMap { opaque: [0; 16] };
    // SAFETY: every array holds the rank (2) entries the call reads (strides: rank − 1), and `map`
    // is a properly aligned CUtensorMap the call writes; the address is only encoded, not accessed.
    let r = unsafe {
        cuTensorMapEncodeTiled(
            &mut map,
            CUtensorMapDataType::CU_TENSOR_MAP_DATA_TYPE_BFLOAT16,
            2,
            addr as *mut std::ffi::c_void,
            dims.as_ptr(),
            strides.as_ptr(),
            boxes.as_ptr(),
            unit.as_ptr(),
            CUtensorMapInterleave::CU_TENSOR_MAP_INTERLEAVE_NONE,
            CUtensorMapSwizzle::CU_TENSOR_MAP_SWIZZLE_128B,
            CUtensorMapL2promotion::CU_TENSOR_MAP_L2_PROMOTION_L2_256B,
            CUtensorMapFloatOOBfill::CU_TENSOR_MAP_FLOAT_OOB_FILL_NONE,
        )
    };
    if r != CUresult::CUDA_SUCCESS {
        return Err(err(format!(
            "tensor map of a {rows}×{cols} bf16 matrix (stride {ld}, box {box_rows} rows): {r:?}"
        )));
    }
    Ok(TensorMap(map.opaque))
}

/// The RoPE and bf16 rows a grouped q|k|v launch may do in its store ([`Switch::RopeInGemm`]).
#[derive(Debug, Clone, Copy)]
struct GroupRope {
    /// Head dim (a divisor of 128, a multiple of 8) and the (cos, sin) table from position 0
    /// (the prefill's rows start there).
    hd: usize,
    cs: u64,
    /// bf16 rows of the keys and the values, as wide as their f32 rows.
    k16: u64,
    v16: u64,
}

impl GroupRope {
    /// Whether the launch's tile can: a swapped tile, whose warps each hold 128 columns of one
    /// row from a multiple of 128, stored four columns a lane (16-byte rows and bases). The
    /// rotated products' widths are multiples of 128 too, so no warp's lanes straddle their end
    /// (a lane past it leaves before the shuffles).
    fn fits(&self, t: &tiles::GemmTile, ws: [&CudaMat; 3], ys: [(u64, usize); 3]) -> bool {
        t.tma
            && t.swap
            && t.cluster == 1
            && self.hd.is_multiple_of(8)
            && 128 % self.hd.max(1) == 0
            && ws[..2].iter().all(|w| w.rows.is_multiple_of(128))
            && ws.iter().all(|w| w.rows.is_multiple_of(4))
            && ys.iter().all(|&(y, ld)| y.is_multiple_of(16) && ld.is_multiple_of(4))
            && [self.k16, self.v16].iter().all(|a| a.is_multiple_of(8))
    }
}

fn i32_of(v: usize, what: &str) -> Result<i32> {
    i32::try_from(v).map_err(|_| err(format!("{what} = {v} does not fit the kernels' 32-bit indices")))
}

/// Bytes of each next row the decode chain pulls into L2 before a barrier, by default. Run 12
/// (H100, graph replay): 1024 B took a 7B decode step from 5.12 to 5.02 ms and a width-70 % layer
/// from 65.3 to 62.3 µs against 2048 B (4096 and 8192 B were slower still: 5.27 and 5.50 ms);
/// 512 B a little further in run 12 (5.012 against 5.034 ms) and run 13 (5.098 against 5.115 ms;
/// a width-70 % layer 63.5 against 63.7 µs, width 50 % equal).
pub const CHAIN_PREFETCH_BYTES: usize = 512;

/// Bytes of each o row the chain pulls into L2 while the attention before it runs, by default.
/// Run 13 (H100): no gain over none on the 7B step (5.115 ms both), 4096 and 16384 B slower.
pub const CHAIN_PREFETCH_O_BYTES: usize = 1024;

/// Bytes of each gate|up row (of both matrices), down row and next q|k|v row the chain pulls into
/// L2 at its start, by default: off until timed in the runtime (run 28's experiment, H100: the
/// first 1200 gate|up rows whole, 1.7 µs off a width-70 % layer).
pub const CHAIN_PREFETCH_MLP_BYTES: usize = 0;

/// The knobs of the chain's prefetch at its start: gate|up, down, the next layer's q|k|v.
const CHAIN_PREFETCH_START_KNOBS: [&str; 3] =
    ["VLA_CHAIN_PREFETCH_MLP", "VLA_CHAIN_PREFETCH_DOWN", "VLA_CHAIN_PREFETCH_QKV"];

/// Decode attention blocks per multiprocessor the key splits aim for, by default: 2 (a width-70 %
/// layer's 10 heads then take 26 splits of 11 keys at 281 keys).
pub const ATTN_DECODE_FILL: usize = 2;

/// The streamed decode chain's depth by default (0: the L2-prefetching chain).
pub const CHAIN_RING_DEPTH: usize = 0;

/// The streamed chain's depths (pieces in flight per warp) that have kernels: 4 and 8 with 8 warps
/// a block; 16 (the tensor-core chain's only, with 4 warps; the FMA ring takes 8 for it).
pub const CHAIN_RING_DEPTHS: [usize; 3] = [4, 8, 16];

/// A requested ring depth -> one that has kernels: 0 (off), or the deepest of
/// [`CHAIN_RING_DEPTHS`] not above it (4 for 1–7, 8 for 8–15, else 16).
fn ring_depth(d: usize) -> usize {
    CHAIN_RING_DEPTHS.iter().rev().find(|&&k| k <= d).copied().unwrap_or(if d > 0 { CHAIN_RING_DEPTHS[0] } else { 0 })
}

/// Bytes of x the tensor-core chain stages after its ring (`MMA_XS_MAX_K` bf16 in `gemv.cu`).
const CHAIN_MMA_X_BYTES: usize = 32 * 1024;

/// The widest input (K) the tensor-core chain stages in shared memory; wider layers take the
/// one-row chain.
pub const CHAIN_MMA_MAX_K: usize = CHAIN_MMA_X_BYTES / 2;

/// A decode chain kernel: its name, dynamic shared memory and threads a block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct ChainKernel {
    pub name: &'static str,
    pub smem: usize,
    pub threads: u32,
}

/// The decode chain's kernel (`qkv`: with the next layer's q|k|v) for ring depth `depth`
/// ([`ring_depth`] first; 0: the L2-prefetching chain; the FMA ring has no depth 16 and takes
/// 8): 8 warps × depth × 2 KB of shared memory. With `mma` (tensor cores, `gemv_mma_*`), the
/// ring at `depth` (8 for 0; 4 warps at 16) plus x's 32 KB.
pub(super) fn chain_kernel(qkv: bool, depth: usize, mma: bool) -> ChainKernel {
    let depth = match (ring_depth(depth), mma) {
        (0, true) => 8,
        (16, false) => 8,
        (d, _) => d,
    };
    let name = match (mma, qkv, depth) {
        (false, false, 0) => "gemv_chain_r1",
        (false, true, 0) => "gemv_chain_qkv_r1",
        (false, false, 4) => "gemv_ring_r1_d4",
        (false, true, 4) => "gemv_ring_qkv_r1_d4",
        (false, false, _) => "gemv_ring_r1_d8",
        (false, true, _) => "gemv_ring_qkv_r1_d8",
        (true, false, 4) => "gemv_mma_r1_d4",
        (true, true, 4) => "gemv_mma_qkv_r1_d4",
        (true, false, 8) => "gemv_mma_r1_d8",
        (true, true, 8) => "gemv_mma_qkv_r1_d8",
        (true, false, _) => "gemv_mma_r1_d16",
        (true, true, _) => "gemv_mma_qkv_r1_d16",
    };
    let warps = if depth == 16 { 4 } else { 8 };
    let x = if mma { CHAIN_MMA_X_BYTES } else { 0 };
    ChainKernel { name, smem: warps * depth * 2048 + x, threads: 32 * warps as u32 }
}

/// The one-row chain in one 32-warp block a multiprocessor (`Switch::ChainWide`).
pub(super) fn wide_chain_kernel(qkv: bool) -> ChainKernel {
    ChainKernel { name: if qkv { "gemv_chain_qkv_r1_w" } else { "gemv_chain_r1_w" }, smem: 0, threads: 1024 }
}

/// The widest input (K) the TMA GEMV (`gemv_sm90.cu`) stages as bf16 in shared memory.
pub const GEMV_TMA_MAX_K: usize = 16384;

/// Threads of a TMA GEMV block: 4 warps, each issuing and summing its own stages.
const GEMV_TMA_THREADS: u32 = 128;

/// The TMA GEMV's ring sizes (KB a block) that have kernels (`_k32`, `_k64`).
pub const GEMV_TMA_RINGS_KB: [usize; 2] = [32, 64];

/// The TMA GEMV's ring by default (KB a block; `VLA_GEMV_TMA_RING`), and its blocks per
/// multiprocessor (`VLA_GEMV_TMA_BLOCKS`): run 18 (H100) found 64 KB × 2 the fastest of its four
/// settings on most shapes.
pub const GEMV_TMA_RING_KB: usize = 64;
pub const GEMV_TMA_BLOCKS: usize = 2;

/// The ring of [`GEMV_TMA_RINGS_KB`] a requested size takes: 32 KB for 32 or less, else 64.
const fn gemv_tma_ring(ring_kb: usize) -> usize {
    if ring_kb <= GEMV_TMA_RINGS_KB[0] {
        GEMV_TMA_RINGS_KB[0]
    } else {
        GEMV_TMA_RINGS_KB[1]
    }
}

/// The TMA GEMV kernel (`dual`: gate|up, `norm`: of the RMSNorm) with the ring `ring_kb` takes
/// ([`gemv_tma_ring`]).
pub(super) fn gemv_tma_kernel(dual: bool, norm: bool, ring_kb: usize) -> &'static str {
    match (dual, norm, gemv_tma_ring(ring_kb) == GEMV_TMA_RINGS_KB[0]) {
        (false, _, true) => "gemv_tma_r1_k32",
        (false, _, false) => "gemv_tma_r1_k64",
        (true, false, true) => "gemv_dual_tma_r1_k32",
        (true, false, false) => "gemv_dual_tma_r1_k64",
        (true, true, true) => "gemv_dual_tma_r1_rn_k32",
        (true, true, false) => "gemv_dual_tma_r1_rn_k64",
    }
}

/// Dynamic shared memory of a TMA GEMV launch at K (`gemv_sm90.cu`): up to 1 KB to align the
/// base, the ring (of [`GEMV_TMA_RINGS_KB`], stages of 4 KB, or 8 KB for gate|up) with a barrier
/// a stage, the norm's 4 partial sums, the 4 warps' partial sums of a group's 32 rows (two
/// buffers, twice for gate|up), and x as bf16 padded to a multiple of 64.
pub(super) const fn gemv_tma_smem(dual: bool, ring_kb: usize, k: usize) -> usize {
    let ring = gemv_tma_ring(ring_kb) * 1024;
    let (depth, matrices) = if dual { (ring / 8192, 2) } else { (ring / 4096, 1) };
    1024 + ring + 8 * depth + 16 * 4 + 2 * 4 * 32 * 4 * matrices + 2 * k.div_ceil(64) * 64
}

/// The decode chain on the TMA GEMV (`gemv_tma_chain_*`) for the ring `ring_kb` takes
/// ([`gemv_tma_ring`]: 8 or 16 stages of 4 KB); `attn`: the one that runs the attention first.
pub(super) fn tma_chain_kernel(ring_kb: usize, attn: bool) -> &'static str {
    match (gemv_tma_ring(ring_kb) == GEMV_TMA_RINGS_KB[0], attn) {
        (true, false) => "gemv_tma_chain_k32",
        (false, false) => "gemv_tma_chain_k64",
        (true, true) => "gemv_tma_chain_attn_k32",
        (false, true) => "gemv_tma_chain_attn_k64",
    }
}

/// Dynamic shared memory of a TMA chain launch whose widest input is `kmax` (`gemv_sm90.cu`'s
/// `gemv_tma_chain_body`): up to 1 KB to align the base, the ring with a barrier a 4-KB stage, the
/// norm's 4 partial sums, the 4 warps' partial sums of a group (two buffers of 4 × 32 floats), and
/// x as bf16 padded to a multiple of 64.
pub(super) const fn tma_chain_smem(ring_kb: usize, kmax: usize) -> usize {
    let ring = gemv_tma_ring(ring_kb) * 1024;
    1024 + ring + 8 * (ring / 4096) + 16 * 4 + 2 * 4 * 32 * 4 + 2 * kmax.div_ceil(64) * 64
}

/// Bytes of each row the decode chain prefetches -> 128-byte lines (0: no prefetch).
fn prefetch_lines(bytes: usize) -> usize {
    bytes.div_ceil(128)
}

/// A knob's number (`default` when unset or not a number).
fn env_usize(knob: &str, default: usize) -> usize {
    std::env::var(knob).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// The prefetch lines a knob gives in bytes (`default` when unset or not a number).
fn prefetch_bytes_env(knob: &str, default: usize) -> usize {
    prefetch_lines(env_usize(knob, default))
}

/// Whether the copy engine can load these operands: 16-byte aligned bases and row strides (in
/// bf16 elements, multiples of 8) of the activations and of a weight.
fn tma_aligned(a16: u64, lda: usize, wp: u64, ldw: usize) -> bool {
    a16.is_multiple_of(16) && lda.is_multiple_of(8) && wp.is_multiple_of(16) && ldw.is_multiple_of(8)
}

fn check(len: usize, need: usize, what: &str) -> Result<()> {
    if need > len {
        return Err(err(format!("{what}: needs {need} elements, buffer holds {len}")));
    }
    Ok(())
}

/// The shapes of a SwiGLU product: gate and up alike, `rows` dense input and output rows.
fn check_gate_up(x: &CudaBuf, rows: usize, gate: &CudaMat, up: &CudaMat, out: &CudaBuf, what: &str) -> Result<()> {
    let (f, k) = (gate.rows, gate.cols);
    if up.rows != f || up.cols != k || up.ld != gate.ld {
        return Err(err(format!("{what}: gate and up shapes differ")));
    }
    check(x.len, rows * k, &format!("{what} input"))?;
    check(out.len, rows * f, &format!("{what} output"))
}

/// Row stride (elements) of every bf16 matrix and activation operand of `cols` columns: `cols`
/// rounded up to `VLA_ROW_ALIGN` elements (a multiple of 8 up to 256; default 64: 128-byte rows;
/// 8 would give the 16-byte rows the copy engine needs at least). The columns past `cols` hold
/// zeros where a kernel may read them (up to the next multiple of 8). At a pruned width such as
/// 3302, 16-byte rows start off the 32-byte sectors: run 22 (H200) timed the prefill's down
/// product of width 70 % (280 × 4096 × 3302) at 40.7 µs with them and 25.6 µs with 128-byte rows,
/// and table3's width-70 % row 0.6–0.7 ms faster, the other rows within noise.
pub(crate) fn bf16_row_stride(cols: usize) -> usize {
    const DEFAULT: usize = 64;
    static ALIGN: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let align = *ALIGN.get_or_init(|| {
        let a = env_usize("VLA_ROW_ALIGN", DEFAULT);
        if a.is_multiple_of(8) && (8..=256).contains(&a) {
            a
        } else {
            warn!(value = a, "VLA_ROW_ALIGN must be a multiple of 8 from 8 to 256: using {DEFAULT}");
            DEFAULT
        }
    });
    cols.div_ceil(align).max(1) * align
}

/// The GEMV's 16-byte input loads need 4-float alignment of every input row.
fn gemv_x_aligned(xl: Layout, rows: usize) -> bool {
    xl.offset.is_multiple_of(4) && (rows == 1 || xl.stride.is_multiple_of(4))
}

/// The launch attribute of programmatic dependent launch.
fn pdl_attribute() -> (CUlaunchAttributeID, CUlaunchAttributeValue) {
    let mut value = CUlaunchAttributeValue { pad: [0; 64] };
    value.programmaticStreamSerializationAllowed = 1;
    (CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_PROGRAMMATIC_STREAM_SERIALIZATION, value)
}

/// Whether the warp decode kernels' vector loads (head dim / 32 floats) fit the q, k and v rows:
/// every offset and stride a multiple of the vector.
fn warp_rows_aligned(hd: usize, layouts: [Layout; 3]) -> bool {
    let vec = (hd / 32).max(1);
    layouts.iter().all(|l| l.offset % vec == 0 && l.stride % vec == 0)
}

/// Keys a cluster decode attention split aims for, by default (`VLA_ATTN_CLUSTER_KEYS`): one
/// 64-key round of an 8-warp block.
pub const ATTN_CLUSTER_KEYS: usize = 64;

/// The cluster decode attention's splits and keys a split for `vis` visible keys: as many splits
/// of about `keys` keys as it takes, at most 8 (a portable cluster), every one non-empty; None past
/// 1024 keys (more than two 64-key rounds a block, where the ticket kernels' more splits are shorter).
fn cluster_splits(vis: usize, keys: usize) -> Option<(usize, usize)> {
    const MAX_KEYS: usize = 1024;
    if vis == 0 || vis > MAX_KEYS {
        return None;
    }
    let chunk = vis.div_ceil(vis.div_ceil(keys.max(1)).min(8));
    Some((vis.div_ceil(chunk), chunk))
}

fn grid1d(total: usize, block: usize) -> u32 {
    total.div_ceil(block).clamp(1, 1 << 16) as u32
}

impl Cuda {
    /// Opens GPU `ordinal`: probes the driver, creates the context and stream, compiles (or loads
    /// from the disk cache) every kernel for the GPU's architecture. Errors if there is no driver, no
    /// GPU, no such ordinal, no NVRTC, or a kernel does not compile.
    pub fn new(ordinal: usize) -> Result<Cuda> {
        let c = Cuda::on_stream(device::open(ordinal)?)?;
        // An experiment knob: every tensor-core product on one tile (see `tiles`).
        if let Ok(t) = std::env::var("VLA_GEMM_TILE") {
            c.force_gemm_tile(Some(&t))?;
        }
        Ok(c)
    }

    /// A backend on the opened context and stream, with its own scratch buffers.
    fn on_stream(o: device::Opened) -> Result<Cuda> {
        let err_flag = o.stream.alloc_zeros::<u32>(1).map_err(|e| err(format!("allocating the error flag: {e}")))?;
        let live = o
            .stream
            .alloc_zeros::<f32>(SCRATCH_FLOATS)
            .map_err(|e| err(format!("allocating attention scratch: {e}")))?;
        let a16 = o.stream.alloc_zeros::<u16>(1 << 16).map_err(|e| err(format!("allocating GEMM scratch: {e}")))?;
        let act16 = o.stream.alloc_zeros::<u16>(1 << 16).map_err(|e| err(format!("allocating GEMM scratch: {e}")))?;
        let partial = o.stream.alloc_zeros::<f32>(1 << 16).map_err(|e| err(format!("allocating GEMM scratch: {e}")))?;
        let tune_out =
            o.stream.alloc_zeros::<f32>(1 << 16).map_err(|e| err(format!("allocating GEMM scratch: {e}")))?;
        let attn_tickets = o
            .stream
            .alloc_zeros::<u32>(ATTN_TICKETS)
            .map_err(|e| err(format!("allocating attention counters: {e}")))?;
        let chain_bar =
            o.stream.alloc_zeros::<u32>(1).map_err(|e| err(format!("allocating the decode chain barrier: {e}")))?;
        let kv16 = o.stream.alloc_zeros::<u16>(1 << 10).map_err(|e| err(format!("allocating bf16 key rows: {e}")))?;
        Ok(Cuda {
            ctx: o.ctx,
            stream: o.stream,
            funcs: o.funcs,
            info: o.info,
            err_flag,
            scratch: Mutex::new(Scratch { live, retired: Vec::new() }),
            a16: Mutex::new(Scratch { live: a16, retired: Vec::new() }),
            act16: Mutex::new(Scratch { live: act16, retired: Vec::new() }),
            partial: Mutex::new(Scratch { live: partial, retired: Vec::new() }),
            graphs: Mutex::new(Vec::new()),
            capturing: AtomicBool::new(false),
            gemm_force: AtomicUsize::new(usize::MAX),
            gemm_tuned: Mutex::new(HashMap::new()),
            gemm3_tuned: Mutex::new(HashMap::new()),
            grouped: AtomicUsize::new(0),
            rope_in_gemm: AtomicUsize::new(0),
            gemm_autotune: std::env::var("VLA_GEMM_AUTOTUNE").map(|v| v != "0").unwrap_or(true),
            tune_out: Mutex::new(Scratch { live: tune_out, retired: Vec::new() }),
            attn_tickets,
            switches: Switches::from_env(),
            cluster_slots: Mutex::new(HashMap::new()),
            rope_tables: Mutex::new(HashMap::new()),
            side: Mutex::new(None),
            streams: AtomicUsize::new(
                std::env::var("VLA_STREAMS").ok().and_then(|v| v.parse().ok()).unwrap_or(2usize).clamp(1, 3),
            ),
            branch: AtomicBool::new(false),
            attn_decode_fill: std::env::var("VLA_ATTN_DECODE_FILL")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(ATTN_DECODE_FILL)
                .clamp(1, 8),
            attn_cluster_keys: env_usize("VLA_ATTN_CLUSTER_KEYS", ATTN_CLUSTER_KEYS).clamp(8, 128),
            chain_prefetch: AtomicUsize::new(prefetch_bytes_env("VLA_CHAIN_PREFETCH", CHAIN_PREFETCH_BYTES)),
            chain_prefetch_o: AtomicUsize::new(prefetch_bytes_env("VLA_CHAIN_PREFETCH_O", CHAIN_PREFETCH_O_BYTES)),
            chain_prefetch_start: CHAIN_PREFETCH_START_KNOBS
                .map(|k| AtomicUsize::new(prefetch_bytes_env(k, CHAIN_PREFETCH_MLP_BYTES))),
            chain_ring: AtomicUsize::new(ring_depth(env_usize("VLA_CHAIN_RING", CHAIN_RING_DEPTH))),
            gemv_tma_ring: AtomicUsize::new(env_usize("VLA_GEMV_TMA_RING", GEMV_TMA_RING_KB)),
            gemv_tma_blocks: AtomicUsize::new(env_usize("VLA_GEMV_TMA_BLOCKS", GEMV_TMA_BLOCKS).clamp(1, 8)),
            resident: Mutex::new(HashMap::new()),
            chain_bar,
            chain_grid: AtomicUsize::new(0),
            chain_coop: AtomicUsize::new(0),
            attn_in_chain: AtomicUsize::new(0),
            attn_cluster_launches: AtomicUsize::new(0),
            attn_operand_launches: AtomicUsize::new(0),
            layer_in_chain: AtomicUsize::new(0),
            kv16: kv16::Kv16::new(kv16),
        })
    }

    /// The second stream of [`Backend::fork_join`]: a backend of its own (scratch, tuning table) on
    /// the same context and kernels, made at the first fork, which runs outside graph recording.
    fn side(&self) -> Result<Arc<Side>> {
        let mut side = self.side.lock().map_err(|_| err("side stream lock poisoned"))?;
        if let Some(s) = side.as_ref() {
            return Ok(s.clone());
        }
        if self.capturing.load(Ordering::Acquire) {
            return Err(err(
                "fork_join: the second stream is made outside graph recording: run the same work once eagerly first",
            ));
        }
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        let stream = self.ctx.new_stream().map_err(|e| err(format!("creating the second stream: {e}")))?;
        let event = || {
            self.ctx
                .new_event(Some(cudarc::driver::sys::CUevent_flags::CU_EVENT_DISABLE_TIMING))
                .map_err(|e| err(format!("creating a stream event: {e}")))
        };
        let (fork, join) = (event()?, event()?);
        let be = Cuda::on_stream(device::Opened {
            ctx: self.ctx.clone(),
            stream,
            funcs: self.funcs.clone(),
            info: self.info.clone(),
        })?;
        be.gemm_force.store(self.gemm_force.load(Ordering::Relaxed), Ordering::Relaxed);
        be.switches.copy_from(&self.switches);
        be.chain_prefetch.store(self.chain_prefetch.load(Ordering::Relaxed), Ordering::Relaxed);
        be.chain_prefetch_o.store(self.chain_prefetch_o.load(Ordering::Relaxed), Ordering::Relaxed);
        for (b, a) in be.chain_prefetch_start.iter().zip(&self.chain_prefetch_start) {
            b.store(a.load(Ordering::Relaxed), Ordering::Relaxed);
        }
        be.streams.store(self.streams.load(Ordering::Relaxed), Ordering::Relaxed);
        let s = Arc::new(Side { be, fork, join });
        *side = Some(s.clone());
        Ok(s)
    }

    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    pub fn stream(&self) -> &Arc<CudaStream> {
        &self.stream
    }

    pub fn context(&self) -> &Arc<CudaContext> {
        &self.ctx
    }

    /// Waits for all queued work; reports asynchronous kernel faults.
    pub fn synchronize(&self) -> Result<()> {
        self.stream.synchronize().map_err(|e| err(format!("synchronize: {e}")))
    }

    /// Fills a buffer with a bit pattern (tests poison outputs with NaN this way).
    pub fn fill_bits(&self, buf: &mut CudaBuf, bits: u32) -> Result<()> {
        let p = FillParams { d: ptr(&buf.data, &self.stream), n: buf.len as i64, value: bits };
        self.launch("fill_u32", (grid1d(buf.len, 256), 1, 1), 256, 0, p)
    }

    /// Device address of a buffer (for benchmarks that drive kernels directly).
    pub fn buf_ptr(&self, b: &CudaBuf) -> u64 {
        ptr(&b.data, &self.stream)
    }

    /// A bf16 matrix from raw bf16 bits (`rows × cols`, dense).
    pub fn matrix_from_bf16(&self, data: &[u16], rows: usize, cols: usize) -> Result<CudaMat> {
        check(data.len(), rows * cols, "matrix")?;
        let ld = bf16_row_stride(cols);
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        let dev = if ld == cols && rows > 0 {
            self.stream.clone_htod(&data[..rows * cols])
        } else {
            let mut padded = vec![0u16; rows.max(1) * ld];
            for r in 0..rows {
                padded[r * ld..r * ld + cols].copy_from_slice(&data[r * cols..(r + 1) * cols]);
            }
            self.stream.clone_htod(&padded)
        }
        .map_err(|e| err(format!("uploading a {rows}×{cols} matrix: {e}")))?;
        Ok(CudaMat { rows, cols, ld, data: dev })
    }

    /// The device address of the RoPE table of (`theta`, `head_dim`) covering positions
    /// `0..positions`, grown to the next power of two (at least [`ROPE_TABLE_MIN`] positions) when
    /// short. A table is never rewritten: a larger one replaces it and the old one stays alive.
    fn rope_table(&self, theta: f32, head_dim: usize, positions: usize) -> Result<u64> {
        let per_pos = head_dim / 2 * 2;
        let mut tables = self.rope_tables.lock().map_err(|_| err("RoPE table lock poisoned"))?;
        let have = tables.get(&(theta.to_bits(), head_dim)).map_or(0, |t| t.live.len() / per_pos);
        if have < positions {
            if self.capturing.load(Ordering::Acquire) {
                return Err(err(format!(
                    "RoPE table (theta {theta}, head_dim {head_dim}) holds {have} positions, {positions} needed, while \
                     recording a graph: run the same shape once outside recording first"
                )));
            }
            let n = positions.next_power_of_two().max(ROPE_TABLE_MIN);
            let host = RopeFreqs::new(head_dim, theta).table(n);
            self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
            let live = self
                .stream
                .clone_htod(&host)
                .map_err(|e| err(format!("uploading the RoPE table (head_dim {head_dim}, {n} positions): {e}")))?;
            match tables.get_mut(&(theta.to_bits(), head_dim)) {
                Some(t) => t.retired.push(std::mem::replace(&mut t.live, live)),
                None => {
                    tables.insert((theta.to_bits(), head_dim), Scratch { live, retired: Vec::new() });
                }
            }
        }
        let t = tables.get(&(theta.to_bits(), head_dim)).ok_or_else(|| err("RoPE table missing after upload"))?;
        Ok(ptr(&t.live, &self.stream))
    }

    /// RoPE (`rope`, `rope_qk`) or its inverse (`rope_inverse`) in place: `heads` heads on dense rows
    /// `row0..row0+rows` of `x` and, for `rope_qk`, `y.2` heads on rows from `y.1` of `y.0`, all at
    /// positions `pos0..pos0+rows`.
    #[allow(clippy::too_many_arguments)]
    fn rope_kernel(
        &self,
        kernel: &'static str,
        x: &mut CudaBuf,
        row0: usize,
        heads: usize,
        y: Option<(&mut CudaBuf, usize, usize)>,
        rows: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()> {
        let y = y.map(|(b, r, h)| (&*b, r, h));
        match self.rope_params(kernel, x, row0, heads, y, rows, head_dim, pos0, theta)? {
            Some(p) => self.launch_rope(kernel, p),
            None => Ok(()),
        }
    }

    /// [`Cuda::rope_kernel`]'s parameters after its checks; None where there is nothing to rotate.
    #[allow(clippy::too_many_arguments)]
    fn rope_params(
        &self,
        kernel: &str,
        x: &CudaBuf,
        row0: usize,
        heads: usize,
        y: Option<(&CudaBuf, usize, usize)>,
        rows: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<Option<RopeParams>> {
        let width = heads * head_dim;
        check(x.len, (row0 + rows) * width, kernel)?;
        let (y, heads_y) = match y {
            Some((y, y_row0, heads_y)) => {
                let width_y = heads_y * head_dim;
                check(y.len, (y_row0 + rows) * width_y, kernel)?;
                (ptr(&y.data, &self.stream) + 4 * (y_row0 * width_y) as u64, heads_y)
            }
            None => (0, 0),
        };
        let total = rows * (heads + heads_y) * (head_dim / 2);
        if total == 0 {
            return Ok(None);
        }
        i32_of(total, "rope elements")?;
        let cs = self.rope_table(theta, head_dim, pos0 + rows)?;
        Ok(Some(RopeParams {
            x: ptr(&x.data, &self.stream) + 4 * (row0 * width) as u64,
            y,
            cs,
            rows: i32_of(rows, "rows")?,
            heads: i32_of(heads, "heads")?,
            heads_y: i32_of(heads_y, "kv heads")?,
            hd: i32_of(head_dim, "head_dim")?,
            ldx: i32_of(width, "width")?,
            ldy: i32_of(heads_y * head_dim, "kv width")?,
            pos0: {
                i32_of(pos0 + rows, "position")?;
                pos0 as i32
            },
            ..RopeParams::default()
        }))
    }

    fn launch_rope(&self, kernel: &'static str, p: RopeParams) -> Result<()> {
        let total = p.rows as usize * (p.heads + p.heads_y) as usize * (p.hd as usize / 2);
        self.launch(kernel, (grid1d(total, 256), 1, 1), 256, 0, p)
    }

    fn func(&self, k: &str) -> Result<&CudaFunction> {
        self.funcs.get(k).ok_or_else(|| err(format!("kernel {k} is not loaded")))
    }

    fn launch<P: DeviceRepr>(
        &self,
        k: &'static str,
        grid: (u32, u32, u32),
        block: u32,
        smem: usize,
        p: P,
    ) -> Result<()> {
        let f = self.func(k)?;
        let mut b = self.stream.launch_builder(f);
        b.arg(&p);
        let cfg = LaunchConfig { grid_dim: grid, block_dim: (block, 1, 1), shared_mem_bytes: smem as u32 };
        // SAFETY: every kernel takes exactly one parameter struct, mirrored in `params`; the host
        // checked that each pointer + extent lies inside its allocation before building `p`.
        unsafe { b.launch(cfg) }.map(|_| ()).map_err(|e| err(format!("{k}: launch {grid:?}×{block}: {e}")))
    }

    /// [`Self::launch`] with programmatic stream serialization on Hopper (unless `VLA_PDL=0`): the
    /// kernel may start while the previous one finishes (it must `pdl_wait` before reading that
    /// kernel's outputs: the GEMV family, which prefetches its weights first). Else a plain launch.
    fn launch_early<P: DeviceRepr>(&self, k: &'static str, grid: (u32, u32, u32), block: u32, p: P) -> Result<()> {
        if !self.info.sm90a || !self.switch(Switch::Pdl) {
            return self.launch(k, grid, block, 0, p);
        }
        self.launch_with(k, grid, block, 0, p, &[pdl_attribute()])
    }

    /// The grid of decode chain kernel `ck`: as many blocks as the GPU holds at once (its grid
    /// barrier needs every block resident), from the driver's occupancy calculator, or the one a
    /// test set if that is fewer (the wide chain's blocks are a whole multiprocessor each).
    fn chain_grid(&self, ck: ChainKernel) -> Result<u32> {
        let full = self.resident_per_sm(ck.name, ck.threads, ck.smem)? as usize * self.info.sms.max(1);
        let g = match self.chain_grid.load(Ordering::Relaxed) {
            0 => full,
            set => set.min(full),
        };
        u32::try_from(g).map_err(|_| err("decode chain: grid too large"))
    }

    /// Blocks of `threads` threads of kernel `k` (with `smem` bytes of dynamic shared memory, the
    /// same at every launch of it) that one multiprocessor holds at once (the driver's occupancy
    /// calculator, asked once per kernel).
    fn resident_per_sm(&self, k: &'static str, threads: u32, smem: usize) -> Result<u32> {
        let mut cache = self.resident.lock().map_err(|_| err("occupancy cache lock poisoned"))?;
        if let Some(&n) = cache.get(k) {
            return Ok(n);
        }
        let n = self
            .func(k)?
            .occupancy_max_active_blocks_per_multiprocessor(threads, smem, None)
            .map_err(|e| err(format!("{k}: occupancy: {e}")))?;
        if n == 0 {
            return Err(err(format!("{k}: no block fits a multiprocessor")));
        }
        debug!(kernel = k, smem, per_sm = n, "resident blocks");
        cache.insert(k, n);
        Ok(n)
    }

    /// A grid for `blocks` 8-warp blocks of work in the balanced task order: a whole number of
    /// blocks per multiprocessor (so that none holds a block more than another), as few rounds as
    /// hold the work, at most what `per_sm` allows at once.
    fn balanced_grid(&self, blocks: usize, per_sm: u32) -> usize {
        let sms = self.info.sms.max(1);
        sms * blocks.div_ceil(sms).clamp(1, per_sm.max(1) as usize)
    }

    /// Launches the decode chain ([`Self::launch_coop`]).
    /// The grid: [`Self::chain_grid`], or fewer blocks where the widest phase has fewer 8-warp blocks
    /// (in the balanced task order: the fewest whole blocks per multiprocessor that hold them).
    /// The kernel: [`chain_kernel`] for `qkv` (the next layer's q|k|v as a fourth phase) at the
    /// ring depth of the moment, on tensor cores with `Switch::ChainMma` where every input is at
    /// most [`CHAIN_MMA_MAX_K`] wide (`kmax`). Those take 4 or 8 rows a warp in the balanced
    /// order and the whole resident grid: their few warps with work need every multiprocessor.
    fn launch_chain<P: DeviceRepr + Copy>(
        &self,
        qkv: bool,
        c: &ChainParams,
        widest: usize,
        kmax: usize,
        p: P,
    ) -> Result<()> {
        let mma = self.chain_mma(kmax);
        let ck = if self.chain_wide(kmax) {
            wide_chain_kernel(qkv)
        } else {
            chain_kernel(qkv, self.chain_ring.load(Ordering::Relaxed), mma)
        };
        self.launch_chain_kernel(ck, mma, c.balanced != 0, widest, p)
    }

    /// Whether the decode chain takes its 32-warp form ([`Switch::ChainWide`]) at widest input
    /// `kmax`: the one-row chain's (no ring, not on tensor cores).
    fn chain_wide(&self, kmax: usize) -> bool {
        self.switch(Switch::ChainWide) && self.chain_ring.load(Ordering::Relaxed) == 0 && !self.chain_mma(kmax)
    }

    /// Whether the decode chain walks its tasks in the balanced order (`gemv_task0` in `gemv.cu`)
    /// when its widest phase has `tasks` rows: always under [`Switch::GemvBalance`] (with the
    /// q|k|v GEMV's) or [`Switch::ChainBalance`] (the chain's alone), and under
    /// [`Switch::ChainBalanceRounds`] where those rows take more than one round of the plain
    /// chain's resident warps and at most two (a partial second round, which the consecutive order
    /// puts on the first blocks alone).
    fn chain_balanced(&self, tasks: usize) -> Result<bool> {
        if self.switch(Switch::GemvBalance) || self.switch(Switch::ChainBalance) {
            return Ok(true);
        }
        if !self.switch(Switch::ChainBalanceRounds) {
            return Ok(false);
        }
        let warps = 8 * self.chain_grid(chain_kernel(false, 0, false))? as usize;
        Ok(tasks > warps && tasks <= 2 * warps)
    }

    /// Whether the decode chain takes its tensor-core form at widest input `kmax`.
    fn chain_mma(&self, kmax: usize) -> bool {
        self.switch(Switch::ChainMma) && kmax <= CHAIN_MMA_MAX_K
    }

    /// Whether the one-row chain takes the layer's decode attention as its first phase
    /// ([`Switch::ChainAttn`]) at widest input `kmax`: not in its ring or tensor-core form
    /// (neither has the phase).
    fn chain_attn_applies(&self, kmax: usize) -> bool {
        self.switch(Switch::ChainAttn) && self.chain_ring.load(Ordering::Relaxed) == 0 && !self.chain_mma(kmax)
    }

    /// The one-row chain with the layer's decode attention `att` as its first phase
    /// (`gemv_chain_attn_r1`), and with `qkv` the next layer's q|k|v as its last
    /// (`gemv_chain_qkv_attn_r1`), on the plain chain's grid, where [`Cuda::chain_attn_applies`].
    /// With `wide` ([`Cuda::chain_wide`]), their 32-warp forms (`_w`).
    fn launch_chain_attn(
        &self,
        widest: usize,
        c: ChainParams,
        att: AttnParams,
        qkv: Option<Gemv3Params>,
        wide: bool,
    ) -> Result<()> {
        let threads = if wide { 1024 } else { 256 };
        match qkv {
            None => {
                let name = if wide { "gemv_chain_attn_r1_w" } else { "gemv_chain_attn_r1" };
                let ck = ChainKernel { name, smem: 0, threads };
                self.launch_chain_kernel(ck, false, c.balanced != 0, widest, ChainAttnParams { c, att })
            }
            Some(qkv) => {
                let name = if wide { "gemv_chain_qkv_attn_r1_w" } else { "gemv_chain_qkv_attn_r1" };
                let ck = ChainKernel { name, smem: 0, threads };
                let widest = widest.max(qkv.blocks());
                self.launch_chain_kernel(ck, false, c.balanced != 0, widest, ChainQkvAttnParams { c, qkv, att })
            }
        }
    }

    /// A decode chain kernel's cooperative launch on the grid the GPU holds at once (the plain
    /// chain: at most one block per 8 rows of its widest phase, or in the `balanced` task order
    /// the balanced grid).
    fn launch_chain_kernel<P: DeviceRepr + Copy>(
        &self,
        ck: ChainKernel,
        mma: bool,
        balanced: bool,
        widest: usize,
        p: P,
    ) -> Result<()> {
        let (k, smem) = (ck.name, ck.smem);
        let (full, sms) = (self.chain_grid(ck)? as usize, self.info.sms.max(1));
        let grid = if mma {
            full
        } else if balanced && full.is_multiple_of(sms) {
            self.balanced_grid(widest, (full / sms) as u32)
        } else {
            full.min(widest)
        };
        let grid = u32::try_from(grid).map_err(|_| err("decode chain: grid too large"))?;
        self.launch_coop(k, grid, ck.threads, smem, p)
    }

    /// The attention's parameter block after its shape checks (splits unset), or None where there
    /// is nothing to compute.
    fn attn_params(
        &self,
        (q, ql): (&CudaBuf, Layout),
        (k, kl): (&CudaBuf, Layout),
        (v, vl): (&CudaBuf, Layout),
        s: AttentionShape,
        out: &CudaBuf,
    ) -> Result<Option<AttnParams>> {
        let hd = s.head_dim;
        s.group("cuda", "attention")?;
        let qw = s.num_heads * hd;
        let kw = s.num_kv_heads * hd;
        check(q.len, extent(ql, s.q_rows, qw), "attention q")?;
        check(k.len, extent(kl, s.kv_rows, kw), "attention k")?;
        check(v.len, extent(vl, s.kv_rows, kw), "attention v")?;
        check(out.len, s.q_rows * qw, "attention output")?;
        if let Some(p) = s.causal_offset {
            if p + s.q_rows > s.kv_rows {
                return Err(err("attention: causal queries beyond the keys"));
            }
        }
        if s.q_rows == 0 || qw == 0 {
            return Ok(None);
        }
        if hd > 256 {
            return Err(err(format!("attention: head dim {hd} > 256 is not supported")));
        }
        if s.kv_rows == 0 {
            return Err(err("attention: no keys"));
        }
        Ok(Some(AttnParams {
            q: ptr(&q.data, &self.stream) + 4 * ql.offset as u64,
            k: ptr(&k.data, &self.stream) + 4 * kl.offset as u64,
            v: ptr(&v.data, &self.stream) + 4 * vl.offset as u64,
            o: ptr(&out.data, &self.stream),
            part_o: 0,
            part_ml: 0,
            ticket: 0,
            q_rows: i32_of(s.q_rows, "q rows")?,
            kv_rows: i32_of(s.kv_rows, "kv rows")?,
            heads: i32_of(s.num_heads, "heads")?,
            kv_heads: i32_of(s.num_kv_heads, "kv heads")?,
            hd: hd as i32,
            ldq: i32_of(ql.stride, "q stride")?,
            ldk: i32_of(kl.stride, "k stride")?,
            ldv: i32_of(vl.stride, "v stride")?,
            ldo: qw as i32,
            causal: s.causal_offset.is_some() as i32,
            causal_off: i32_of(s.causal_offset.unwrap_or(0), "causal offset")?,
            splits: 1,
            chunk: 0,
            scale: s.scale,
            kv_ready: if self.switch(Switch::AttnEarlyKv) {
                i32_of(s.kv_ready.min(s.kv_rows), "ready kv rows")?
            } else {
                0
            },
            ..AttnParams::default()
        }))
    }

    /// The cluster decode attention's kernel and plan for one query row, into `p`
    /// ([`Switch::AttnCluster`], Hopper): a head's splits, at most 8 of 64 keys or more each, as one
    /// cluster merged through distributed shared memory. None (nothing set) where it does not
    /// apply: the switch off, another card, a head dim without a warp kernel, rows not aligned to
    /// its vectors, or more than 1024 visible keys (more than two rounds a block: the ticket
    /// kernels' more splits are shorter there).
    fn decode_cluster(&self, p: &mut AttnParams, s: AttentionShape, layouts: [Layout; 3]) -> Option<&'static str> {
        if !self.switch(Switch::AttnCluster) || !self.info.sm90a || !warp_rows_aligned(s.head_dim, layouts) {
            return None;
        }
        let k = match s.head_dim {
            32 => "attn_decode_cl32",
            64 => "attn_decode_cl64",
            128 => "attn_decode_cl128",
            _ => return None,
        };
        let (splits, chunk) = cluster_splits(s.causal_offset.map_or(s.kv_rows, |o| o + 1), self.attn_cluster_keys)?;
        // Both fit i32: at most 1024 keys and 8 splits.
        (p.splits, p.chunk) = (splits as i32, chunk as i32);
        (p.part_o, p.part_ml, p.ticket) = (0, 0, 0);
        Some(k)
    }

    /// How many decode attentions have launched as clusters so far ([`Switch::AttnCluster`];
    /// eager launches and graph recordings count, replays do not).
    pub fn attn_cluster_launches(&self) -> usize {
        self.attn_cluster_launches.load(Ordering::Relaxed)
    }

    /// How many prefill attentions have also written the o product's bf16 operand so far
    /// ([`Switch::AttnOperand`]; eager launches and graph recordings count, replays do not).
    pub fn attn_operand_launches(&self) -> usize {
        self.attn_operand_launches.load(Ordering::Relaxed)
    }

    /// Whether a layer of `rows` rows takes the prefill attention that writes o's operand.
    fn attn_operand_applies(&self, rows: usize) -> bool {
        rows > GEMV_MAX_ROWS && self.switch(Switch::AttnOperand) && self.switch(Switch::MlpHandoff)
    }

    /// Flash-decoding's plan for one query row, into `p`: the splits of the visible keys (so that
    /// heads × splits fills the GPU), their scratch and the merge's counters. Returns the
    /// warp-parallel kernel where the head dim and the alignment allow one (None: the block kernel)
    /// and whether its last block per head merges the splits (else `attn_combine` must).
    fn decode_splits(
        &self,
        p: &mut AttnParams,
        s: AttentionShape,
        [ql, kl, vl]: [Layout; 3],
    ) -> Result<(Option<&'static str>, bool)> {
        let hd = s.head_dim;
        let vis = match s.causal_offset {
            Some(o) => o + 1,
            None => s.kv_rows,
        };
        // The warp-parallel kernel for the usual head dims (any chunk; its rows are read in
        // vectors of hd / 32 floats, so every row start must be aligned to that); else the
        // block kernel, whose chunk of scores must fit its shared memory.
        let aligned = warp_rows_aligned(hd, [ql, kl, vl]);
        let warp_kernel = match hd {
            32 => Some("attn_decode_w32"),
            64 => Some("attn_decode_w64"),
            128 => Some("attn_decode_w128"),
            _ => None,
        }
        .filter(|_| aligned);
        // The block kernel keeps its chunk's scores and q in dynamic shared memory, next to a
        // static 32-float reduction buffer, within the default 48 KB.
        let max_chunk = if warp_kernel.is_some() { usize::MAX } else { (48 * 1024 - 128) / 4 - hd };
        // Enough blocks to fill the GPU `attn_decode_fill` times, at most 64 splits, and about
        // 64 keys per block for the warp kernel (16 per warp), 16 for the block kernel (short
        // dependency chains).
        let keys = if warp_kernel.is_some() { 64 } else { 16 };
        let want = (self.attn_decode_fill * self.info.sms).div_ceil(s.num_heads).max(1);
        let mut splits = want.max(vis.div_ceil(keys)).min(64).min(vis).max(1);
        splits = splits.max(vis.div_ceil(max_chunk));
        let chunk = vis.div_ceil(splits);
        let splits = vis.div_ceil(chunk);
        if splits > ATTN_MAX_SPLITS {
            // Only the block kernel gets here, at more than a million keys (its chunk must fit
            // its shared memory).
            return Err(err(format!(
                "attention: {vis} keys at head dim {hd} need {splits} splits, more than {ATTN_MAX_SPLITS}"
            )));
        }
        p.splits = i32_of(splits, "splits")?;
        p.chunk = i32_of(chunk, "chunk")?;
        if splits > 1 {
            let n_o = s.num_heads * splits * hd;
            let base = self.scratch_ptr(n_o + 2 * s.num_heads * splits)?;
            p.part_o = base;
            p.part_ml = base + 4 * n_o as u64;
        }
        // The warp kernels merge the splits in the last block of each head; the block kernel
        // (and more heads than counters) takes a second launch.
        let fused = warp_kernel.is_some() && s.num_heads <= ATTN_TICKETS;
        if fused {
            p.ticket = ptr(&self.attn_tickets, &self.stream);
        }
        Ok((warp_kernel, fused))
    }

    /// The decode chain `c` on the TMA GEMV (`Switch::ChainTma`, Hopper): its three products'
    /// weights as tensor maps, the grid every block the GPU holds at once up to the TMA GEMV's
    /// blocks per multiprocessor (or the test's [`Self::set_chain_grid`]). Returns false, launching
    /// nothing, where it does not apply: another card, the switch off, an odd or too wide input,
    /// inputs not 8-byte aligned, or weights the copy engine cannot load.
    fn launch_tma_chain(&self, c: &ChainParams, att: Option<AttnParams>) -> Result<bool> {
        if !self.info.sm90a || !self.switch(Switch::ChainTma) {
            return Ok(false);
        }
        // x and the norm's weights are staged in pairs (8-byte loads).
        let fits = |m: &GemvParams| {
            m.k > 0
                && m.k % 2 == 0
                && m.k as usize <= GEMV_TMA_MAX_K
                && tma_aligned(0, 8, m.w, m.ldw as usize)
                && m.x.is_multiple_of(8)
                && m.nw.is_multiple_of(8)
        };
        if !c.m.iter().all(fits) || !tma_aligned(0, 8, c.m[1].w2, c.m[1].ldw as usize) {
            return Ok(false);
        }
        let map = |w: u64, m: &GemvParams| tensor_map(w, m.n as usize, m.k as usize, m.ldw as usize, 8);
        let tp = |m: &GemvParams| -> Result<GemvTmaParams> {
            Ok(GemvTmaParams {
                w: map(m.w, m)?,
                w2: if m.w2 != 0 { map(m.w2, m)? } else { TensorMap::default() },
                x: m.x,
                y: m.y,
                nw: m.nw,
                ep: m.ep,
                n: m.n,
                k: m.k,
                eps: m.eps,
                pad: 0,
            })
        };
        let p = GemvTmaChainParams {
            m: [tp(&c.m[0])?, tp(&c.m[1])?, tp(&c.m[2])?],
            bar: c.bar,
            att: att.unwrap_or_default(),
        };
        let (ring_kb, blocks) = self.gemv_tma_setting();
        let name = tma_chain_kernel(ring_kb, att.is_some());
        let smem = tma_chain_smem(ring_kb, c.m.iter().map(|m| m.k as usize).max().unwrap_or(0));
        let grid = match self.chain_grid.load(Ordering::Relaxed) {
            0 => {
                // Asked at the widest x (the answer is cached by kernel): a grid that fits then
                // fits every launch of it.
                let widest = tma_chain_smem(ring_kb, GEMV_TMA_MAX_K);
                let per_sm = self.resident_per_sm(name, GEMV_TMA_THREADS, widest)? as usize;
                per_sm.min(blocks) * self.info.sms.max(1)
            }
            g => g,
        };
        let grid = u32::try_from(grid).map_err(|_| err("TMA decode chain: grid too large"))?;
        self.launch_coop(name, grid, GEMV_TMA_THREADS, smem, p)?;
        Ok(true)
    }

    /// A persistent chain kernel's launch: programmatic on Hopper, cooperative elsewhere (the
    /// driver then guarantees that its blocks are resident together; on Hopper too with
    /// [`Switch::ChainCoop`]). A driver that refuses the cooperative attribute at the first, eager
    /// launch gets plain (or programmatic) launches from then on, whose grid, sized by the
    /// occupancy, still fits the GPU.
    fn launch_coop<P: DeviceRepr + Copy>(
        &self,
        k: &'static str,
        grid: u32,
        threads: u32,
        smem: usize,
        p: P,
    ) -> Result<()> {
        let mut coop_value = CUlaunchAttributeValue { pad: [0; 64] };
        coop_value.cooperative = 1;
        // PDL first, so that dropping the last attribute drops the cooperative one.
        let all = [pdl_attribute(), (CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_COOPERATIVE, coop_value)];
        let pdl = self.info.sm90a && self.switch(Switch::Pdl);
        if pdl && !self.switch(Switch::ChainCoop) {
            // Programmatic alone (`Switch::ChainCoop`): the blocks start before the kernel
            // before ends, on the multiprocessors it leaves free.
            return self.launch_with(k, (grid, 1, 1), threads, smem, p, &all[..1]);
        }
        let attrs = if pdl { &all[..] } else { &all[1..] };
        let coop = self.chain_coop.load(Ordering::Relaxed);
        let without_coop = &attrs[..attrs.len() - 1];
        let r = self.launch_with(k, (grid, 1, 1), threads, smem, p, if coop == 2 { without_coop } else { attrs });
        match r {
            Err(e) if coop == 0 && !self.capturing.load(Ordering::Acquire) => {
                debug!(error = %e, "the decode chain launches without the cooperative attribute");
                self.chain_coop.store(2, Ordering::Relaxed);
                self.launch_with(k, (grid, 1, 1), threads, smem, p, without_coop)
            }
            Ok(()) => {
                if coop == 0 {
                    self.chain_coop.store(1, Ordering::Relaxed);
                }
                Ok(())
            }
            Err(e) => Err(e),
        }
    }

    /// Turns switch `s` on or off ([`Switch`]: the alternative paths kept for timing and testing
    /// both; each starts as its environment variable says).
    pub fn set_switch(&self, s: Switch, on: bool) {
        self.switches.set(s, on);
    }

    /// Whether switch `s` is on.
    pub fn switch(&self, s: Switch) -> bool {
        self.switches.get(s)
    }

    /// Sets how many streams the prefill's q, k and v products may take (1–3, as `VLA_STREAMS`),
    /// for timing them side by side. Graphs recorded before keep the streams they were recorded
    /// with.
    pub fn set_streams(&self, n: usize) {
        self.streams.store(n.clamp(1, 3), Ordering::Relaxed);
    }

    /// Streams the prefill's q, k and v products may take (1–3).
    pub fn streams(&self) -> usize {
        self.streams.load(Ordering::Relaxed)
    }

    /// Sets how much of each of its next rows the decode chain pulls into L2 before a barrier, in
    /// bytes (rounded up to 128-byte lines, 0 for none; [`CHAIN_PREFETCH_BYTES`] by default or
    /// `VLA_CHAIN_PREFETCH`), for timing.
    pub fn set_chain_prefetch(&self, bytes: usize) {
        self.chain_prefetch.store(prefetch_lines(bytes), Ordering::Relaxed);
    }

    /// Sets the decode chain's ring depth (pieces of 2 KB each warp streams ahead through shared
    /// memory: 0 for the L2-prefetching chain, else 4, 8 or 16 (16: the tensor-core chain's; the
    /// FMA ring takes 8), as `VLA_CHAIN_RING`), for timing and testing both.
    pub fn set_chain_ring(&self, depth: usize) {
        self.chain_ring.store(ring_depth(depth), Ordering::Relaxed);
    }

    /// The decode chain's ring depth (0: off).
    pub fn chain_ring(&self) -> usize {
        self.chain_ring.load(Ordering::Relaxed)
    }

    /// The TMA GEMV's ring (KB a block: 32 or less takes 32, more 64) and blocks per
    /// multiprocessor (1–8), as `VLA_GEMV_TMA_RING` and `VLA_GEMV_TMA_BLOCKS` set them, for timing.
    pub fn set_gemv_tma(&self, ring_kb: usize, blocks: usize) {
        self.gemv_tma_ring.store(ring_kb, Ordering::Relaxed);
        self.gemv_tma_blocks.store(blocks.clamp(1, 8), Ordering::Relaxed);
    }

    /// The TMA GEMV's ring (KB) and blocks per multiprocessor ([`Self::set_gemv_tma`]).
    pub fn gemv_tma_setting(&self) -> (usize, usize) {
        (self.gemv_tma_ring.load(Ordering::Relaxed), self.gemv_tma_blocks.load(Ordering::Relaxed))
    }

    /// Bytes of each next row the decode chain prefetches (whole 128-byte lines).
    pub fn chain_prefetch(&self) -> usize {
        128 * self.chain_prefetch.load(Ordering::Relaxed)
    }

    /// Sets how much of each o row the decode chain pulls into L2 while the attention before it
    /// still runs, in bytes (as [`Self::set_chain_prefetch`]; `VLA_CHAIN_PREFETCH_O`).
    pub fn set_chain_prefetch_o(&self, bytes: usize) {
        self.chain_prefetch_o.store(prefetch_lines(bytes), Ordering::Relaxed);
    }

    /// Bytes of each o row the decode chain prefetches (whole 128-byte lines).
    pub fn chain_prefetch_o(&self) -> usize {
        128 * self.chain_prefetch_o.load(Ordering::Relaxed)
    }

    /// Whether [`Backend::rms_qkv_rope`] runs as one GEMV launch with the norm and the rotation
    /// folded in (`gemv3_r1_rn`): one row, whole heads, matrices as wide as the input.
    fn qkv_in_gemv(&self, rows: usize, dim: usize, norm: &CudaVector, ws: [&CudaMat; 3], rope: RopeSpec) -> bool {
        let hd = rope.head_dim;
        self.switch(Switch::RopeInGemv)
            && Self::gemv_fuses_norm(rows, dim, norm)
            && ws.iter().all(|w| w.cols == dim && w.rows > 0)
            && hd > 0
            && hd.is_multiple_of(2)
            && ws[0].rows == rope.heads * hd
            && ws[1].rows == rope.kv_heads * hd
    }

    /// The decode chain's parameters for [`Backend::attn_out_mlp`], the widest phase's 8-warp
    /// blocks and the widest input (K) of its products, or None where the chain does not apply
    /// (more rows, pruned-away parts, other shapes, the chain off).
    #[allow(clippy::too_many_arguments)]
    fn chain_params(
        &self,
        attn: &CudaBuf,
        rows: usize,
        (qw, dim, f): (usize, usize, usize),
        o: &CudaMat,
        norm: (&CudaVector, f32),
        [gate, up, down]: [&CudaMat; 3],
        mlp: &mut CudaBuf,
        h: &mut CudaBuf,
    ) -> Result<Option<(ChainParams, usize, usize)>> {
        let shapes = (o.rows, o.cols, gate.rows, gate.cols, down.rows, down.cols) == (dim, qw, f, dim, dim, f);
        let chain = rows == 1
            && qw > 0
            && f > 0
            && shapes
            && self.switch(Switch::DecodeChain)
            && Self::gemv_fuses_norm(rows, dim, norm.0);
        if !chain {
            return Ok(None);
        }
        check(attn.len, qw, "attn_out_mlp attention rows")?;
        check(h.len, dim, "attn_out_mlp hidden state")?;
        check_gate_up(h, rows, gate, up, mlp, "attn_out_mlp")?;
        let (ap, hp, mp) = (ptr(&attn.data, &self.stream), ptr(&h.data, &self.stream), ptr(&mlp.data, &self.stream));
        let residual = self.epilogue(None, None, Activation::None, true);
        let gu = GemvParams {
            nw: ptr(&norm.0.data, &self.stream),
            eps: norm.1,
            ..self.gemv_params(
                hp,
                Layout::rows(dim, 0),
                1,
                gate,
                ptr(&up.data, &self.stream),
                Epilogue::default(),
                mp,
                f,
            )?
        };
        let start_lines =
            self.chain_prefetch_start.each_ref().map(|a| i32::try_from(a.load(Ordering::Relaxed)).unwrap_or(i32::MAX));
        let p = ChainParams {
            m: [
                self.gemv_params(ap, Layout::rows(qw, 0), 1, o, 0, residual, hp, dim)?,
                gu,
                self.gemv_params(mp, Layout::rows(f, 0), 1, down, 0, residual, hp, dim)?,
            ],
            bar: ptr(&self.chain_bar, &self.stream),
            pf_lines: i32::try_from(self.chain_prefetch.load(Ordering::Relaxed)).unwrap_or(i32::MAX),
            // The wide chain's 32 warps a block take their rows in the balanced order: in the
            // consecutive one a phase of fewer rows than warps would leave whole multiprocessors idle.
            balanced: i32::from(self.chain_wide(qw.max(dim).max(f)) || self.chain_balanced(dim.max(f))?),
            pf0_lines: i32::try_from(self.chain_prefetch_o.load(Ordering::Relaxed)).unwrap_or(i32::MAX),
            pf_mlp_lines: start_lines[0],
            pf_down_lines: start_lines[1],
            pf_qkv_lines: start_lines[2],
        };
        Ok(Some((p, dim.max(f).div_ceil(8), qw.max(dim).max(f))))
    }

    /// How many layers' attention has run inside a decode chain's launch so far
    /// ([`Backend::attention_out_mlp`] under [`Switch::ChainTmaAttn`] or [`Switch::ChainAttn`];
    /// eager launches and graph recordings count, replays do not), so that a test can tell the
    /// fused path from its fallback (whose bits may be the same).
    pub fn fused_attention_layers(&self) -> usize {
        self.attn_in_chain.load(Ordering::Relaxed)
    }

    /// Of [`Cuda::fused_attention_layers`], how many launches also ran the next layer's q|k|v
    /// (`gemv_chain_qkv_attn_r1`: [`Switch::ChainAttn`] with [`Switch::ChainQkv`]), counted the
    /// same way.
    pub fn fused_layer_launches(&self) -> usize {
        self.layer_in_chain.load(Ordering::Relaxed)
    }

    /// Sets the decode chain's grid to `blocks` (0: as many as the GPU holds at once), for
    /// testing a grid with several blocks of each phase per block.
    pub fn set_chain_grid(&self, blocks: usize) {
        self.chain_grid.store(blocks, Ordering::Relaxed);
    }

    /// [`Self::launch`] in clusters of `cluster` blocks along x (the grid's x a multiple of it).
    fn launch_cluster<P: DeviceRepr>(
        &self,
        k: &'static str,
        grid: (u32, u32, u32),
        block: u32,
        smem: usize,
        cluster: u32,
        p: P,
    ) -> Result<()> {
        let mut value = CUlaunchAttributeValue { pad: [0; 64] };
        value.clusterDim.x = cluster;
        value.clusterDim.y = 1;
        value.clusterDim.z = 1;
        self.launch_with(
            k,
            grid,
            block,
            smem,
            p,
            &[(CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_CLUSTER_DIMENSION, value)],
        )
    }

    /// One launch through `cuLaunchKernelEx` with the launch attributes `attrs`.
    fn launch_with<P: DeviceRepr>(
        &self,
        k: &'static str,
        grid: (u32, u32, u32),
        block: u32,
        smem: usize,
        p: P,
        attrs: &[(CUlaunchAttributeID, CUlaunchAttributeValue)],
    ) -> Result<()> {
        use cudarc::driver::sys::{cuLaunchKernelEx, CUlaunchAttribute, CUlaunchConfig, CUresult};
        let f = self.func(k)?;
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        // On the stack: this is every programmatic decode launch's path.
        const MAX_ATTRS: usize = 2;
        if attrs.len() > MAX_ATTRS {
            return Err(err(format!("{k}: {} launch attributes, at most {MAX_ATTRS}", attrs.len())));
        }
        let ignore = CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_IGNORE;
        let mut attr =
            [CUlaunchAttribute { id: ignore, pad: [0; 4], value: CUlaunchAttributeValue { pad: [0; 64] } }; MAX_ATTRS];
        for (a, &(id, value)) in attr.iter_mut().zip(attrs) {
            *a = CUlaunchAttribute { id, pad: [0; 4], value };
        }
        let cfg = CUlaunchConfig {
            gridDimX: grid.0,
            gridDimY: grid.1,
            gridDimZ: grid.2,
            blockDimX: block,
            blockDimY: 1,
            blockDimZ: 1,
            sharedMemBytes: smem as u32,
            hStream: self.stream.cu_stream(),
            attrs: attr.as_mut_ptr(),
            numAttrs: attrs.len() as u32,
        };
        let mut args = [&p as *const P as *mut std::ffi::c_void];
        // SAFETY: as in `launch` (one parameter struct mirrored in `params`, pointers checked), and
        // `cfg`, `attr` and `p` outlive the call, which copies them.
        let r = unsafe { cuLaunchKernelEx(&cfg, f.cu_function(), args.as_mut_ptr(), std::ptr::null_mut()) };
        if r != CUresult::CUDA_SUCCESS {
            let ids: Vec<CUlaunchAttributeID> = attrs.iter().map(|a| a.0).collect();
            return Err(err(format!("{k}: launch {grid:?}×{block} ({ids:?}): {r:?}")));
        }
        Ok(())
    }

    fn check_device_errors(&self) -> Result<()> {
        let mut f = [0u32];
        // SAFETY: `f` has room for the 1-element flag; synchronised right after.
        unsafe {
            cudarc::driver::result::memcpy_dtoh_async(
                &mut f,
                ptr(&self.err_flag, &self.stream),
                self.stream.cu_stream(),
            )
        }
        .map_err(|e| err(format!("reading the error flag: {e}")))?;
        self.synchronize()?;
        if f[0] != 0 {
            let z = [0u32];
            // SAFETY: 4 bytes into the 1-element flag.
            unsafe {
                cudarc::driver::result::memcpy_htod_async(
                    ptr(&self.err_flag, &self.stream),
                    &z,
                    self.stream.cu_stream(),
                )
            }
            .map_err(|e| err(format!("clearing the error flag: {e}")))?;
            return Err(Error::Input(
                "a token id outside the vocabulary reached the embedding (detected on the GPU)".into(),
            ));
        }
        Ok(())
    }

    /// Host → device: `data` into elements `offset..` of `dst` (`len` of them usable).
    fn upload<T: DeviceRepr>(
        &self,
        dst: &CudaSlice<T>,
        len: usize,
        offset: usize,
        data: &[T],
        what: &str,
    ) -> Result<()> {
        check(len, offset + data.len(), what)?;
        if data.is_empty() {
            return Ok(());
        }
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        let at = ptr(dst, &self.stream) + (std::mem::size_of::<T>() * offset) as u64;
        // SAFETY: the destination range was checked against the allocation; a pageable source is
        // staged by the driver before the call returns.
        unsafe { cudarc::driver::result::memcpy_htod_async(at, data, self.stream.cu_stream()) }
            .map_err(|e| err(format!("{what}: copy of {} elements: {e}", data.len())))
    }

    /// Device → host: elements `offset..offset + n` of `src` (`len` of them usable), after the
    /// stream's work so far.
    fn download<T: DeviceRepr + Default + Clone>(
        &self,
        src: &CudaSlice<T>,
        len: usize,
        offset: usize,
        n: usize,
        what: &str,
    ) -> Result<Vec<T>> {
        check(len, offset + n, what)?;
        let mut out = vec![T::default(); n];
        if n > 0 {
            self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
            let at = ptr(src, &self.stream) + (std::mem::size_of::<T>() * offset) as u64;
            // SAFETY: checked range; check_device_errors synchronises before `out` is used.
            unsafe { cudarc::driver::result::memcpy_dtoh_async(&mut out, at, self.stream.cu_stream()) }
                .map_err(|e| err(format!("{what}: copy of {n} elements: {e}")))?;
        }
        self.check_device_errors()?;
        Ok(out)
    }

    fn alloc_f32(&self, len: usize) -> Result<CudaSlice<f32>> {
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        self.stream.alloc_zeros::<f32>(len.max(1)).map_err(|e| err(format!("allocating {len} floats: {e}")))
    }

    /// A scratch buffer of at least `need` elements (grown outside graph recording; replaced
    /// buffers stay alive because recorded graphs may point at them).
    fn grow<T: DeviceRepr + cudarc::driver::ValidAsZeroBits>(
        &self,
        m: &Mutex<Scratch<T>>,
        need: usize,
        what: &str,
    ) -> Result<u64> {
        let mut g = m.lock().map_err(|_| err(format!("{what} lock poisoned")))?;
        if g.live.len() < need {
            if self.capturing.load(Ordering::Acquire) {
                return Err(err(format!(
                    "{what} of {} elements too small ({need}) while recording a graph",
                    g.live.len()
                )));
            }
            self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
            let new = self
                .stream
                .alloc_zeros::<T>(need.next_power_of_two())
                .map_err(|e| err(format!("allocating {what} of {need} elements: {e}")))?;
            let old = std::mem::replace(&mut g.live, new);
            g.retired.push(old);
        }
        Ok(ptr(&g.live, &self.stream))
    }

    /// The attention split scratch, at least `need` floats.
    fn scratch_ptr(&self, need: usize) -> Result<u64> {
        self.grow(&self.scratch, need, "attention scratch")
    }

    /// A `rows × cols` bf16 matrix of uniform random values in `[-scale, scale)`, generated on the
    /// device (benchmarks with real model shapes; `cols` must be a multiple of 8).
    pub fn random_matrix(&self, rows: usize, cols: usize, seed: u64, scale: f32) -> Result<CudaMat> {
        if !cols.is_multiple_of(8) {
            return Err(err(format!("random_matrix: {cols} columns is not a multiple of 8")));
        }
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        // SAFETY: every element is written by the kernel below before any use.
        let data = unsafe { self.stream.alloc::<u16>((rows * cols).max(1)) }
            .map_err(|e| err(format!("allocating a {rows}×{cols} matrix: {e}")))?;
        let p = RandParams { d: ptr(&data, &self.stream), n: (rows * cols) as i64, seed, scale };
        self.launch("fill_random_bf16", (grid1d(rows * cols, 256), 1, 1), 256, 0, p)?;
        Ok(CudaMat { rows, cols, ld: cols, data })
    }

    /// The cost model's tile and split-K factor for an `m × n_out × k` product ([`tiles::pick`]),
    /// among every modelled tile or only tile `only`.
    pub(crate) fn pick_gemm(
        &self,
        m: usize,
        n_out: usize,
        k: usize,
        dual: bool,
        only: Option<usize>,
    ) -> (usize, usize) {
        let smem_max = self.info.smem_optin.max(48 * 1024);
        let slots = only.map_or(self.info.sms, |i| self.gemm_slots(i));
        tiles::pick(m, n_out, k, dual, slots, smem_max, self.info.sm90a, only)
    }

    /// How many blocks of tile `ti` run at once, for the cost model's waves: the SMs; for a cluster
    /// tile, the clusters the device holds at once times the cluster (a cluster's blocks share a
    /// GPC, so a GPC of 16 SMs holds three clusters of five one-block-per-SM tiles, not 3.2).
    fn gemm_slots(&self, ti: usize) -> usize {
        use cudarc::driver::sys::{cuOccupancyMaxActiveClusters, CUlaunchAttribute, CUlaunchConfig, CUresult};
        let t = &tiles::GEMM_TILES[ti];
        if t.cluster <= 1 || !self.info.sm90a {
            return self.info.sms;
        }
        let Ok(mut cache) = self.cluster_slots.lock() else { return self.info.sms };
        if let Some(&n) = cache.get(&ti) {
            return n;
        }
        let Ok(f) = self.func(t.plain) else { return self.info.sms };
        if self.ctx.bind_to_thread().is_err() {
            return self.info.sms;
        }
        let mut value = CUlaunchAttributeValue { pad: [0; 64] };
        value.clusterDim.x = t.cluster as u32;
        value.clusterDim.y = 1;
        value.clusterDim.z = 1;
        let mut attr =
            CUlaunchAttribute { id: CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_CLUSTER_DIMENSION, pad: [0; 4], value };
        let cfg = CUlaunchConfig {
            gridDimX: t.cluster as u32,
            gridDimY: 1,
            gridDimZ: 1,
            blockDimX: t.threads(),
            blockDimY: 1,
            blockDimZ: 1,
            sharedMemBytes: t.smem() as u32,
            hStream: self.stream.cu_stream(),
            attrs: &mut attr,
            numAttrs: 1,
        };
        let mut clusters = 0i32;
        // SAFETY: `cfg` and `attr` outlive the call, which only reads them and writes `clusters`.
        let r = unsafe { cuOccupancyMaxActiveClusters(&mut clusters, f.cu_function(), &cfg) };
        let n = if r == CUresult::CUDA_SUCCESS && clusters > 0 { clusters as usize * t.cluster } else { self.info.sms };
        debug!(tile = t.plain, clusters, slots = n, "cluster occupancy");
        cache.insert(ti, n);
        n
    }

    /// The tile and split-K of a product: the forced tile; else the measured choice for this
    /// shape, timing every available tile (at its modelled split-K) through `run` the first time
    /// the shape is seen outside graph recording; else the cost model.
    fn choose_gemm(
        &self,
        m: usize,
        n_out: usize,
        k: usize,
        dual: bool,
        run: &mut dyn FnMut(usize, usize) -> Result<()>,
    ) -> Result<(usize, usize)> {
        if let Some(c) = self.gemm_settled(m, n_out, k, dual)? {
            return Ok(c);
        }
        let key = gemm_key(m, n_out, k, dual, self.branch.load(Ordering::Relaxed));
        if !self.gemm_autotune || self.capturing.load(Ordering::Acquire) {
            return Ok(self.pick_gemm(m, n_out, k, dual, None));
        }
        let clusters = self.switch(Switch::GemmCluster);
        // Beside another branch the unswapped Hopper tiles lose what their timing alone cannot
        // show (see `Switch::BranchSwapped`).
        let swapped_only = self.branch.load(Ordering::Relaxed) && self.info.sm90a && self.switch(Switch::BranchSwapped);
        let mut cands: Vec<(usize, usize)> = (0..tiles::GEMM_TILES.len())
            .filter(|&i| clusters || tiles::GEMM_TILES[i].cluster == 1)
            .filter(|&i| !swapped_only || !tiles::GEMM_TILES[i].tma || tiles::GEMM_TILES[i].swap)
            .map(|i| self.pick_gemm(m, n_out, k, dual, Some(i)))
            .collect();
        // Tiles this device lacks all map to the same fallback: time each choice once.
        cands.sort_unstable();
        cands.dedup();
        let mut best = (self.pick_gemm(m, n_out, k, dual, None), f64::INFINITY);
        for &(i, splits) in &cands {
            // Three launches per sample keep the host's launch cost off the device clock.
            let t = match floor::time_s(self, 1, 3, &mut |_| (0..3).try_for_each(|_| run(i, splits))) {
                Ok(t) => t,
                // A cluster shape the device cannot schedule is refused at launch: not a candidate.
                Err(e) if tiles::GEMM_TILES[i].cluster > 1 => {
                    debug!(tile = tiles::GEMM_TILES[i].plain, error = %e, "GEMM cluster tile refused");
                    continue;
                }
                Err(e) => return Err(e),
            };
            if t < best.1 {
                best = ((i, splits), t);
            }
        }
        let ((i, splits), t) = best;
        debug!(m, n_out, k, dual, tile = tiles::GEMM_TILES[i].plain, splits, us = t / 3.0 * 1e6, "GEMM tuned");
        self.gemm_tuned.lock().map_err(|_| err("GEMM tuning lock poisoned"))?.insert(key, (i, splits));
        Ok((i, splits))
    }

    /// The forced tile (at its modelled split-K), else the measured choice of this shape, if any.
    fn gemm_settled(&self, m: usize, n_out: usize, k: usize, dual: bool) -> Result<Option<(usize, usize)>> {
        let forced = self.gemm_force.load(Ordering::Relaxed);
        if forced < tiles::GEMM_TILES.len() {
            return Ok(Some(self.pick_gemm(m, n_out, k, dual, Some(forced))));
        }
        let key = gemm_key(m, n_out, k, dual, self.branch.load(Ordering::Relaxed));
        Ok(self.gemm_tuned.lock().map_err(|_| err("GEMM tuning lock poisoned"))?.get(&key).copied())
    }

    /// The (tile index, split-K) a product of this shape gets now: the forced tile, the measured
    /// choice, else the cost model's.
    pub fn gemm_choice(&self, m: usize, n_out: usize, k: usize, dual: bool) -> Result<(usize, usize)> {
        Ok(self.gemm_settled(m, n_out, k, dual)?.unwrap_or_else(|| self.pick_gemm(m, n_out, k, dual, None)))
    }

    /// Makes every tensor-core product use the tile whose plain kernel is `name` (`None`: back to
    /// the cost model). For timing and testing each tile; errors for an unknown name.
    pub fn force_gemm_tile(&self, name: Option<&str>) -> Result<()> {
        let i = match name {
            None => usize::MAX,
            Some(n) => tiles::tile_index(n).ok_or_else(|| {
                let names: Vec<&str> = tiles::GEMM_TILES.iter().map(|t| t.plain).collect();
                err(format!("unknown GEMM tile `{n}` (tiles: {})", names.join(", ")))
            })?,
        };
        self.gemm_force.store(i, Ordering::Relaxed);
        Ok(())
    }

    /// The fused epilogue of a product: optional bias and per-channel scale, the activation, and
    /// whether the result is added to the output.
    fn epilogue(
        &self,
        bias: Option<&CudaVector>,
        scale: Option<&CudaVector>,
        act: Activation,
        residual: bool,
    ) -> Epilogue {
        Epilogue {
            bias: bias.map(|b| ptr(&b.data, &self.stream)).unwrap_or(0),
            scale: scale.map(|s| ptr(&s.data, &self.stream)).unwrap_or(0),
            act: (act == Activation::Gelu) as i32,
            residual: residual as i32,
        }
    }

    /// `add_block` / `set_rows`: a `rows × cols` window of `x` combined with a dense parameter block.
    fn block_op(
        &self,
        kernel: &'static str,
        x: &mut CudaBuf,
        xl: Layout,
        rows: usize,
        cols: usize,
        p: &CudaVector,
    ) -> Result<()> {
        check(x.len, extent(xl, rows, cols), kernel)?;
        if p.len < rows * cols {
            return Err(err(format!("{kernel} parameter: needs {} elements, buffer holds {}", rows * cols, p.len)));
        }
        if rows == 0 || cols == 0 {
            return Ok(());
        }
        let prm = BlockParams {
            x: ptr(&x.data, &self.stream) + 4 * xl.offset as u64,
            p: ptr(&p.data, &self.stream),
            rows: i32_of(rows, "rows")?,
            cols: i32_of(cols, "cols")?,
            ld: i32_of(xl.stride, "stride")?,
        };
        self.launch(kernel, (grid1d(rows * cols, 256), 1, 1), 256, 0, prm)
    }

    /// The GEMV parameters of `out = x·Wᵀ` (x and out as device addresses of their first element).
    #[allow(clippy::too_many_arguments)]
    fn gemv_params(
        &self,
        x: u64,
        xl: Layout,
        rows: usize,
        w: &CudaMat,
        w2: u64,
        ep: Epilogue,
        out: u64,
        ldo: usize,
    ) -> Result<GemvParams> {
        Ok(GemvParams {
            x,
            w: ptr(&w.data, &self.stream),
            w2,
            y: out,
            ep,
            rows: i32_of(rows, "rows")?,
            n: i32_of(w.rows, "N")?,
            k: i32_of(w.cols, "K")?,
            ldx: i32_of(xl.stride, "input stride")?,
            ldw: i32_of(w.ld, "weight stride")?,
            ldy: i32_of(ldo, "output stride")?,
            nw: 0,
            eps: 0.0,
            pad: 0,
        })
    }

    /// One row through the TMA GEMV (`Switch::GemvTma`, Hopper): `out = x·Wᵀ` with the epilogue,
    /// or with `w2` SiLU(x·Wᵀ)·(x·W2ᵀ), of RMSNorm(x) with `norm`. Returns false, launching
    /// nothing, where it does not apply: another card, the switch off, K past
    /// [`GEMV_TMA_MAX_K`], or operands the copy engine cannot load.
    #[allow(clippy::too_many_arguments)]
    fn gemv_tma(
        &self,
        x: u64,
        w: &CudaMat,
        w2: Option<&CudaMat>,
        norm: Option<(&CudaVector, f32)>,
        ep: Epilogue,
        out: u64,
    ) -> Result<bool> {
        if !self.info.sm90a || !self.switch(Switch::GemvTma) {
            return Ok(false);
        }
        let (n, k) = (w.rows, w.cols);
        let wp = ptr(&w.data, &self.stream);
        let up = w2.map(|m| (m, ptr(&m.data, &self.stream)));
        let loadable = |p: u64, m: &CudaMat| tma_aligned(0, 8, p, m.ld) && m.rows == n && m.cols == k;
        if k > GEMV_TMA_MAX_K
            || !k.is_multiple_of(8)
            || !loadable(wp, w)
            || up.is_some_and(|(m, p)| !loadable(p, m))
            || norm.is_some_and(|(nw, _)| nw.len != k || w2.is_none())
        {
            return Ok(false);
        }
        let (ring_kb, blocks) = self.gemv_tma_setting();
        let name = gemv_tma_kernel(w2.is_some(), norm.is_some(), ring_kb);
        let smem = gemv_tma_smem(w2.is_some(), ring_kb, k);
        // No grid barrier: blocks past what the GPU holds at once just wait for a place.
        let grid = n.div_ceil(8).min(blocks * self.info.sms.max(1));
        let p = GemvTmaParams {
            w: tensor_map(wp, n, k, w.ld, 8)?,
            w2: match up {
                Some((m, p)) => tensor_map(p, n, k, m.ld, 8)?,
                None => TensorMap::default(),
            },
            x,
            y: out,
            nw: norm.map(|(nw, _)| ptr(&nw.data, &self.stream)).unwrap_or(0),
            ep,
            n: i32_of(n, "N")?,
            k: i32_of(k, "K")?,
            eps: norm.map(|(_, e)| e).unwrap_or(0.0),
            pad: 0,
        };
        let grid = (u32::try_from(grid).map_err(|_| err("TMA GEMV: grid too large"))?, 1, 1);
        if self.switch(Switch::Pdl) {
            self.launch_with(name, grid, GEMV_TMA_THREADS, smem, p, &[pdl_attribute()])?;
        } else {
            self.launch(name, grid, GEMV_TMA_THREADS, smem, p)?;
        }
        Ok(true)
    }

    /// Whether the decode GEMV can fold an RMSNorm of `rows` dense rows of `dim` into its products.
    fn gemv_fuses_norm(rows: usize, dim: usize, norm: &CudaVector) -> bool {
        (1..=GEMV_MAX_ROWS).contains(&rows) && gemv_x_aligned(Layout::rows(dim, 0), rows) && norm.len == dim
    }

    #[allow(clippy::too_many_arguments)]
    fn product(
        &self,
        x: u64,
        xl: Layout,
        rows: usize,
        w: &CudaMat,
        w2: Option<&CudaMat>,
        ep: Epilogue,
        out: u64,
        ldo: usize,
    ) -> Result<()> {
        let (n, k) = (w.rows, w.cols);
        let dual = w2.is_some();
        if rows == 1 && self.gemv_tma(x, w, w2, None, ep, out)? {
            return Ok(());
        }
        if rows <= GEMV_MAX_ROWS {
            let w2p = w2.map(|m| ptr(&m.data, &self.stream)).unwrap_or(0);
            let name = match (dual, rows == 1, gemv_x_aligned(xl, rows)) {
                (false, true, true) if self.switch(Switch::GemvU8) => "gemv_r1_u8",
                (false, true, true) => "gemv_r1",
                (false, true, false) => "gemv_r1_xs",
                (false, false, true) => "gemv_r8",
                (false, false, false) => "gemv_r8_xs",
                (true, true, true) => "gemv_dual_r1",
                (true, false, true) => "gemv_dual_r8",
                (true, _, false) => "gemv_dual_r8_xs",
            };
            let p = self.gemv_params(x, xl, rows, w, w2p, ep, out, ldo)?;
            return self.launch_early(name, (n.div_ceil(8) as u32, 1, 1), 256, p);
        }
        let (a16, lda) = self.to_a16(x, xl, rows, k)?;
        self.gemm_a16(a16, lda, rows, w, w2, ep, out, ldo)
    }

    /// The tensor cores' activation operand: `rows × k` of `x` as bf16 rows padded with zeros to
    /// [`bf16_row_stride`] (this is where activations are rounded to bf16, as the reference rounds them
    /// before every product), in the shared scratch. Returns its address and row stride.
    fn to_a16(&self, x: u64, xl: Layout, rows: usize, k: usize) -> Result<(u64, usize)> {
        let lda = bf16_row_stride(k);
        let a16 = self.grow(&self.a16, rows * lda, "GEMM activation scratch")?;
        let conv = ToBf16Params {
            s: x,
            d: a16,
            rows: i32_of(rows, "rows")?,
            cols: i32_of(k, "K")?,
            lds: i32_of(xl.stride, "input stride")?,
            ldd: i32_of(lda, "K")?,
        };
        self.launch("to_bf16", (grid1d(rows * lda / 8, 256), 1, 1), 256, 0, conv)?;
        Ok((a16, lda))
    }

    /// A normalization of `rows` dense rows of `x` (RMSNorm, or LayerNorm with the bias `b`)
    /// written straight into the tensor cores' operand, as [`Self::to_a16`] leaves it.
    fn norm_to_a16(
        &self,
        x: &CudaBuf,
        rows: usize,
        dim: usize,
        w: &CudaVector,
        b: Option<&CudaVector>,
        eps: f32,
    ) -> Result<(u64, usize)> {
        let kernel = if b.is_some() { "layer_norm_bf16" } else { "rms_norm_bf16" };
        check(x.len, rows * dim, kernel)?;
        check(w.len, dim, "norm weight")?;
        if let Some(b) = b {
            check(b.len, dim, "norm bias")?;
        }
        let lda = bf16_row_stride(dim);
        let a16 = self.grow(&self.a16, rows * lda, "GEMM activation scratch")?;
        let p = NormParams {
            x: ptr(&x.data, &self.stream),
            w: ptr(&w.data, &self.stream),
            b: b.map(|b| ptr(&b.data, &self.stream)).unwrap_or(0),
            y: a16,
            rows: i32_of(rows, "rows")?,
            dim: i32_of(dim, "dim")?,
            eps,
            ld16: i32_of(lda, "dim")?,
        };
        self.launch(kernel, (rows as u32, 1, 1), 256, 0, p)?;
        Ok((a16, lda))
    }

    /// Three one-row products of one input in one launch (the decoder's q, k, v), with the input's
    /// RMSNorm folded in when `norm` is given and the first two stored rotated when `rope` is (whole
    /// heads, checked here); the blocks go to the matrices in order.
    #[allow(clippy::too_many_arguments)]
    fn gemv3(
        &self,
        xp: u64,
        xl: Layout,
        rows: usize,
        ws: [&CudaMat; 3],
        outs: [(&mut CudaBuf, Layout); 3],
        norm: Option<(&CudaVector, f32)>,
        rope: Option<RopeSpec>,
    ) -> Result<()> {
        let p = self.gemv3_params(xp, xl, rows, ws, outs, norm, rope)?;
        let blocks = p.blocks();
        let name = match (rows, norm.is_some(), self.switch(Switch::GemvU8)) {
            (1, false, true) => "gemv3_r1_u8",
            (1, false, false) => "gemv3_r1",
            (_, false, _) => "gemv3_r8",
            (1, true, true) => "gemv3_r1_rn_u8",
            (1, true, false) => "gemv3_r1_rn",
            (_, true, _) => "gemv3_r8_rn",
        };
        let grid =
            if p.balanced != 0 { self.balanced_grid(blocks, self.resident_per_sm(name, 256, 0)?) } else { blocks };
        self.launch_early(name, (u32::try_from(grid).map_err(|_| err("gemv3: grid too large"))?, 1, 1), 256, p)
    }

    /// [`Self::gemv3`]'s parameters (also the decode chain's fourth phase).
    #[allow(clippy::too_many_arguments)]
    fn gemv3_params(
        &self,
        xp: u64,
        xl: Layout,
        rows: usize,
        ws: [&CudaMat; 3],
        outs: [(&mut CudaBuf, Layout); 3],
        norm: Option<(&CudaVector, f32)>,
        rope: Option<RopeSpec>,
    ) -> Result<Gemv3Params> {
        let mut p = Gemv3Params::default();
        if let Some(r) = rope {
            // The rotated products' rows must be whole heads from a row start.
            super::rope_row0(outs[0].1, r.heads, r.head_dim, "q")?;
            super::rope_row0(outs[1].1, r.kv_heads, r.head_dim, "k")?;
            p.cs = self.rope_table(r.theta, r.head_dim, r.pos0 + rows)?;
            p.rope = 0b011;
            p.hd = i32_of(r.head_dim, "head_dim")?;
            i32_of(r.pos0 + rows, "position")?;
            p.pos0 = r.pos0 as i32;
        }
        for (i, (w, (out, ol))) in ws.iter().zip(outs).enumerate() {
            check(out.len, extent(ol, rows, w.rows), "linear3 output")?;
            let y = ptr(&out.data, &self.stream) + 4 * ol.offset as u64;
            p.m[i] = self.gemv_params(xp, xl, rows, w, 0, Epilogue::default(), y, ol.stride)?;
            if let Some((nw, eps)) = norm {
                (p.m[i].nw, p.m[i].eps) = (ptr(&nw.data, &self.stream), eps);
            }
            // A rotated matrix's warps compute two rows each.
            let tasks = if (p.rope >> i) & 1 == 1 { w.rows / 2 } else { w.rows };
            p.tasks[i] = i32_of(tasks, "tasks")?;
        }
        p.balanced = i32::from(self.switch(Switch::GemvBalance) || self.switch(Switch::QkvBalance));
        Ok(p)
    }

    /// Three plain products of one bf16 operand (`linear3` on the tensor cores, the prefill's q, k
    /// and v), which at prefill lengths each fill only part of the GPU, the more so at pruned
    /// widths: one grouped launch where measured faster ([`Self::choose_gemm3`]), else three
    /// launches side by side on the streams ([`Self::gemm3_each`]).
    fn gemm3_a16(
        &self,
        a16: u64,
        lda: usize,
        rows: usize,
        ws: [&CudaMat; 3],
        outs: [(&mut CudaBuf, Layout); 3],
        rope: Option<GroupRope>,
    ) -> Result<bool> {
        for (w, (out, ol)) in ws.iter().zip(&outs) {
            check(out.len, extent(*ol, rows, w.rows), "linear3 output")?;
        }
        let ys =
            [0, 1, 2].map(|i| (ptr(&outs[i].0.data, &self.stream) + 4 * outs[i].1.offset as u64, outs[i].1.stride));
        match self.choose_gemm3(a16, lda, rows, ws, ys, outs)? {
            (Some(ti), _) => {
                let rope = rope.filter(|r| r.fits(&tiles::GEMM_TILES[ti], ws, ys));
                self.launch_gemm3(ti, a16, lda, rows, ws, ys, rope.as_ref())?;
                Ok(rope.is_some())
            }
            (None, outs) => self.gemm3_each(a16, lda, rows, ws, outs).map(|_| false),
        }
    }

    /// The grouped launch's tile for these three products, measured the first time their shape
    /// runs outside graph recording against three launches on the streams; `None`: three launches
    /// (no Hopper TMA tiles, `VLA_GEMM_GROUPED=0`, a forced tile that is not a TMA one, or slower).
    /// Hands the outputs back: the measurement writes them, the caller then writes them for real.
    fn choose_gemm3<'o>(
        &self,
        a16: u64,
        lda: usize,
        rows: usize,
        ws: [&CudaMat; 3],
        ys: [(u64, usize); 3],
        outs: Outs3<'o>,
    ) -> Result<(Option<usize>, Outs3<'o>)> {
        let groupable = |i: usize| {
            let t = &tiles::GEMM_TILES[i];
            t.tma && t.cluster == 1
        };
        let aligned = || ws.iter().all(|w| tma_aligned(a16, lda, ptr(&w.data, &self.stream), w.ld));
        if !self.info.sm90a || !self.switch(Switch::GemmGrouped) || ws.iter().any(|w| w.rows == 0) || !aligned() {
            return Ok((None, outs));
        }
        let (k, n) = (ws[0].cols, ws.map(|w| w.rows));
        let forced = self.gemm_force.load(Ordering::Relaxed);
        if forced < tiles::GEMM_TILES.len() {
            return Ok((groupable(forced).then_some(forced), outs));
        }
        let key = (rows.div_ceil(32), n, k);
        if let Some(c) = self.gemm3_tuned.lock().map_err(|_| err("GEMM tuning lock poisoned"))?.get(&key) {
            return Ok((*c, outs));
        }
        if !self.gemm_autotune || self.capturing.load(Ordering::Acquire) {
            // The cost model's tile for the three widths side by side, if it is a TMA one.
            let (i, _) = self.pick_gemm(rows, n.iter().sum(), k, false, None);
            return Ok((groupable(i).then_some(i), outs));
        }
        let [(o0, l0), (o1, l1), (o2, l2)] = outs;
        // Three runs per sample, as choose_gemm times a product, to keep the host's launch cost
        // off the device clock.
        let mut best = (
            None,
            floor::time_s(self, 1, 3, &mut |_| {
                (0..3).try_for_each(|_| {
                    self.gemm3_each(a16, lda, rows, ws, [(&mut *o0, l0), (&mut *o1, l1), (&mut *o2, l2)])
                })
            })?,
        );
        for i in (0..tiles::GEMM_TILES.len()).filter(|&i| groupable(i)) {
            let t = floor::time_s(self, 1, 3, &mut |_| {
                (0..3).try_for_each(|_| self.launch_gemm3(i, a16, lda, rows, ws, ys, None))
            })?;
            if t < best.1 {
                best = (Some(i), t);
            }
        }
        debug!(
            rows,
            ?n,
            k,
            tile = best.0.map(|i| tiles::GEMM_TILES[i].plain),
            us = best.1 / 3.0 * 1e6,
            "grouped GEMM tuned"
        );
        self.gemm3_tuned.lock().map_err(|_| err("GEMM tuning lock poisoned"))?.insert(key, best.0);
        Ok((best.0, [(o0, l0), (o1, l1), (o2, l2)]))
    }

    /// Three products of one bf16 operand in one launch of the TMA tile `ti`: the grid's column
    /// tiles take `ws[0]`'s product, then `ws[1]`'s, then `ws[2]`'s, each into its output
    /// (address, row stride). One K range, the plain epilogue.
    #[allow(clippy::too_many_arguments)]
    fn launch_gemm3(
        &self,
        ti: usize,
        a16: u64,
        lda: usize,
        rows: usize,
        ws: [&CudaMat; 3],
        ys: [(u64, usize); 3],
        rope: Option<&GroupRope>,
    ) -> Result<()> {
        let tile = tiles::GEMM_TILES[ti];
        let k = ws[0].cols;
        let col_tiles: usize = ws.iter().map(|w| w.rows.div_ceil(tile.bn)).sum();
        let grid = (tile.row_tiles(rows) as u32, col_tiles as u32, 1);
        if grid.1 > 65535 {
            return Err(err(format!(
                "grouped GEMM of {rows} rows and {col_tiles} column tiles exceeds the grid limit"
            )));
        }
        let (ri, ki) = (i32_of(rows, "rows")?, i32_of(k, "K")?);
        let map = |w: &CudaMat| tensor_map(ptr(&w.data, &self.stream), w.rows, k, w.ld, tile.w_box_rows(false));
        let tp = TmaGemmParams {
            a: tensor_map(a16, rows, k, lda, tile.bm)?,
            w: map(ws[0])?,
            w2: map(ws[1])?,
            w3: map(ws[2])?,
            g: GemmParams {
                a: a16,
                w: ptr(&ws[0].data, &self.stream),
                c: ys[0].0,
                m: ri,
                n: i32_of(ws[0].rows, "N")?,
                k: ki,
                lda: i32_of(lda, "K")?,
                ldw: i32_of(ws[0].ld, "weight stride")?,
                ldc: i32_of(ys[0].1, "output stride")?,
                k_split: i32_of(k.div_ceil(tiles::K_TILE) * tiles::K_TILE, "K split")?,
                ..GemmParams::default()
            },
            grp: TmaGroup {
                c: [ys[1].0, ys[2].0],
                n: [i32_of(ws[1].rows, "N")?, i32_of(ws[2].rows, "N")?],
                ldc: [i32_of(ys[1].1, "output stride")?, i32_of(ys[2].1, "output stride")?],
                on: 1,
                rope_hd: rope.map_or(0, |r| r.hd as i32),
                cs: rope.map_or(0, |r| r.cs),
                k16: rope.map_or(0, |r| r.k16),
                v16: rope.map_or(0, |r| r.v16),
            },
            ..TmaGemmParams::default()
        };
        self.launch_tma(tile.plain, grid, &tile, tp)?;
        self.grouped.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    /// Grouped launches of three products ([`Switch::GemmGrouped`]) this backend has made.
    pub fn grouped_launches(&self) -> usize {
        self.grouped.load(Ordering::Relaxed)
    }

    /// Launches a TMA tile (a cluster, programmatically, or plainly, as the switches say).
    fn launch_tma(
        &self,
        name: &'static str,
        grid: (u32, u32, u32),
        tile: &tiles::GemmTile,
        tp: TmaGemmParams,
    ) -> Result<()> {
        if tile.cluster > 1 {
            self.launch_cluster(name, grid, tile.threads(), tile.smem(), tile.cluster as u32, tp)
        } else if self.info.sm90a && self.switch(Switch::Pdl) && self.switch(Switch::PdlGemm) {
            let tp = TmaGemmParams { early_w: 1, ..tp };
            self.launch_with(name, grid, tile.threads(), tile.smem(), tp, &[pdl_attribute()])
        } else {
            self.launch(name, grid, tile.threads(), tile.smem(), tp)
        }
    }

    /// Three products of one bf16 operand as three launches: q here, k on the second stream and,
    /// where allowed, v on a third (the second stream's own side stream).
    fn gemm3_each(
        &self,
        a16: u64,
        lda: usize,
        rows: usize,
        ws: [&CudaMat; 3],
        outs: [(&mut CudaBuf, Layout); 3],
    ) -> Result<()> {
        let one = |be: &Cuda, w: &CudaMat, out: &mut CudaBuf, ol: Layout| -> Result<()> {
            if w.rows == 0 {
                return Ok(());
            }
            let y = ptr(&out.data, &be.stream) + 4 * ol.offset as u64;
            be.gemm_a16(a16, lda, rows, w, None, Epilogue::default(), y, ol.stride)
        };
        let [(o0, l0), (o1, l1), (o2, l2)] = outs;
        // A pruned layer's three products are each a fraction of a wave.
        let three = self.streams.load(Ordering::Relaxed) >= 3;
        self.fork_join(&mut |be| one(be, ws[0], o0, l0), &mut |be| {
            if three {
                be.fork_join(&mut |be| one(be, ws[1], &mut *o1, l1), &mut |be| one(be, ws[2], &mut *o2, l2))
            } else {
                one(be, ws[1], &mut *o1, l1)?;
                one(be, ws[2], &mut *o2, l2)
            }
        })
    }

    /// A tensor-core product of the bf16 operand at `a16` (from [`Self::to_a16`]): the tuned tile
    /// and split, then the product into `out`.
    #[allow(clippy::too_many_arguments)]
    fn gemm_a16(
        &self,
        a16: u64,
        lda: usize,
        rows: usize,
        w: &CudaMat,
        w2: Option<&CudaMat>,
        ep: Epilogue,
        out: u64,
        ldo: usize,
    ) -> Result<()> {
        self.gemm_a16_into(a16, lda, rows, w, w2, ep, out, ldo, false)
    }

    /// The MLP of `rows` dense rows (more than the GEMV takes): `h += (SiLU(n·Gᵀ) ⊙ (n·Uᵀ))·Dᵀ`,
    /// `n` the RMSNorm of `h`. The gate|up product's epilogue writes the activations as the down
    /// product's bf16 operand, rounded as [`Self::to_a16`] rounds them (so the bits of the two-step
    /// path), instead of f32 rows that a conversion pass reads again: one launch and, at the 7B
    /// prefill's 280 rows, about 25 MB of traffic fewer per layer.
    fn mlp_rows(
        &self,
        h: &mut CudaBuf,
        rows: usize,
        dim: usize,
        norm: (&CudaVector, f32),
        [gate, up, down]: [&CudaMat; 3],
    ) -> Result<()> {
        let f = gate.rows;
        let shapes = (gate.cols, up.rows, up.cols, down.rows, down.cols) == (dim, f, dim, dim, f);
        if !shapes || f == 0 {
            return Err(err(format!(
                "mlp: gate {}×{}, up {}×{}, down {}×{} do not fit a {dim}-wide layer",
                gate.rows, gate.cols, up.rows, up.cols, down.rows, down.cols
            )));
        }
        check(h.len, rows * dim, "mlp hidden state")?;
        check(norm.0.len, dim, "mlp norm weight")?;
        let a = self.norm_to_a16(h, rows, dim, norm.0, None, norm.1)?;
        let residual = self.epilogue(None, None, Activation::None, true);
        self.handoff_pair(a, rows, (gate, Some(up), Epilogue::default()), (down, residual), h)
    }

    /// Two products, the activations handed over in bf16: `first` (with the dual product's
    /// second matrix and its epilogue) from the operand `a` (address, row stride) into the
    /// activation scratch as bf16 rows, then `second` from there into `h` with its epilogue.
    fn handoff_pair(
        &self,
        (a16, lda): (u64, usize),
        rows: usize,
        (w, w2, ep): (&CudaMat, Option<&CudaMat>, Epilogue),
        (next, next_ep): (&CudaMat, Epilogue),
        h: &CudaBuf,
    ) -> Result<()> {
        let ld16 = bf16_row_stride(w.rows);
        let act = self.grow(&self.act16, rows * ld16, "MLP activation scratch")?;
        self.gemm_a16_into(a16, lda, rows, w, w2, ep, act, ld16, true)?;
        self.gemm_a16(act, ld16, rows, next, None, next_ep, ptr(&h.data, &self.stream), next.rows)
    }

    /// [`Self::gemm_a16`]; with `c_bf16` `out` takes bf16 rows of `ldo`, the next product's
    /// operand as [`Self::to_a16`] leaves it (no residual; one K range, as the epilogue is then
    /// the product's own, not a split-K reduce's).
    #[allow(clippy::too_many_arguments)]
    fn gemm_a16_into(
        &self,
        a16: u64,
        lda: usize,
        rows: usize,
        w: &CudaMat,
        w2: Option<&CudaMat>,
        ep: Epilogue,
        out: u64,
        ldo: usize,
        c_bf16: bool,
    ) -> Result<()> {
        let (n, k) = (w.rows, w.cols);
        let dual = w2.is_some();
        if c_bf16 && (ep.residual != 0 || ldo != bf16_row_stride(n)) {
            return Err(err("GEMM: bf16 output takes no residual and rows padded to the bf16 row stride"));
        }
        let w2p = w2.map(|m| ptr(&m.data, &self.stream)).unwrap_or(0);
        let wp = ptr(&w.data, &self.stream);
        let (ti, splits) = self.choose_gemm(rows, n, k, dual, &mut |ti, splits| {
            let tune = self.grow(&self.tune_out, rows * n, "GEMM tuning output")?;
            self.launch_gemm(
                ti,
                splits,
                a16,
                lda,
                wp,
                w.ld,
                w2p,
                (tune, n, false),
                Epilogue::default(),
                rows,
                n,
                k,
                dual,
            )
        })?;
        let splits = if c_bf16 { 1 } else { splits };
        self.launch_gemm(ti, splits, a16, lda, wp, w.ld, w2p, (out, ldo, c_bf16), ep, rows, n, k, dual)
    }

    /// One tensor-core product on tile `ti` with `splits` K ranges (bf16 activations at `a16`, row
    /// stride `lda`), and its split-K reduce.
    #[allow(clippy::too_many_arguments)]
    fn launch_gemm(
        &self,
        ti: usize,
        splits: usize,
        a16: u64,
        lda: usize,
        wp: u64,
        ldw: usize,
        w2p: u64,
        (out, ldo, c_bf16): (u64, usize, bool),
        ep: Epilogue,
        rows: usize,
        n: usize,
        k: usize,
        dual: bool,
    ) -> Result<()> {
        let mut tile = tiles::GEMM_TILES[ti];
        // The copy engine needs 16-byte aligned rows and bases; the weight views here always are
        // (K is a multiple of 8), so this fallback is a guard, not a path.
        if tile.tma && !(tma_aligned(a16, lda, wp, ldw) && w2p.is_multiple_of(16)) {
            debug!(tile = tile.plain, "operands not 16-byte aligned for TMA: the mma.sync 64×64 tile instead");
            tile = tiles::GEMM_TILES[3];
        }
        let (bm, bn) = (tile.bm, tile.bn);
        let name = if dual { tile.dual } else { tile.plain };
        let bn_out = if dual { bn / 2 } else { bn };
        let k_split = k.div_ceil(splits).div_ceil(tiles::K_TILE) * tiles::K_TILE;
        let splits = k.div_ceil(k_split.max(1)).max(1);
        let (row_tiles, col_tiles) = (tile.row_tiles(rows) as u32, n.div_ceil(bn_out) as u32);
        let grid = if tile.tma { (row_tiles, col_tiles, splits as u32) } else { (col_tiles, row_tiles, splits as u32) };
        if grid.1 > 65535 {
            return Err(err(format!("GEMM of {rows} rows and {n} columns exceeds the grid limit")));
        }
        let partial = if splits > 1 { self.grow(&self.partial, splits * rows * n, "split-K scratch")? } else { 0 };
        let (ri, ni, ki) = (i32_of(rows, "rows")?, i32_of(n, "N")?, i32_of(k, "K")?);
        let ldy = i32_of(ldo, "output stride")?;
        let p = GemmParams {
            a: a16,
            w: wp,
            w2: w2p,
            c: out,
            partial,
            ep,
            m: ri,
            n: ni,
            k: ki,
            lda: i32_of(lda, "K")?,
            ldw: i32_of(ldw, "weight stride")?,
            ldc: ldy,
            k_split: i32_of(k_split.max(tiles::K_TILE), "K split")?,
            c_bf16: i32::from(c_bf16),
        };
        if tile.tma {
            let (w_box, w_last) = (tile.w_box_rows(dual), tile.w_box_rows_last(dual));
            let clustered = tile.cluster > 1;
            let map = |addr: u64, on: bool, box_rows: usize| {
                if on {
                    tensor_map(addr, n, k, ldw, box_rows)
                } else {
                    Ok(TensorMap::default())
                }
            };
            let tp = TmaGemmParams {
                a: tensor_map(a16, rows, k, lda, bm)?,
                w: tensor_map(wp, n, k, ldw, w_box)?,
                w2: map(w2p, dual, w_box)?,
                wl: map(wp, clustered, w_last)?,
                w2l: map(w2p, clustered && dual, w_last)?,
                g: p,
                ..TmaGemmParams::default()
            };
            self.launch_tma(name, grid, &tile, tp)?;
        } else {
            self.launch(name, grid, tile.threads(), tile.smem(), p)?;
        }
        if splits > 1 {
            let r = ReduceParams { partial, c: out, ep, m: ri, n: ni, ldc: ldy, splits: splits as i32 };
            self.launch("splitk_reduce", (grid1d(rows * n, 256), 1, 1), 256, 0, r)?;
        }
        Ok(())
    }

    /// [`Backend::attention`], and with `o16` (a bf16 operand of `q_rows` rows of the output's width)
    /// the output also rounded into those rows where the tensor-core kernel runs it in one split.
    /// Returns whether it wrote them.
    fn attention_to(
        &self,
        (q, ql): (&CudaBuf, Layout),
        (k, kl): (&CudaBuf, Layout),
        (v, vl): (&CudaBuf, Layout),
        s: AttentionShape,
        out: &mut CudaBuf,
        o16: Option<u64>,
    ) -> Result<bool> {
        let hd = s.head_dim;
        let qw = s.num_heads * hd;
        let Some(mut p) = self.attn_params((q, ql), (k, kl), (v, vl), s, out)? else {
            return Ok(false);
        };
        if s.q_rows == 1 {
            if let Some(k) = self.decode_cluster(&mut p, s, [ql, kl, vl]) {
                let mut cluster = CUlaunchAttributeValue { pad: [0; 64] };
                (cluster.clusterDim.x, cluster.clusterDim.y, cluster.clusterDim.z) = (p.splits as u32, 1, 1);
                let attrs = [(CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_CLUSTER_DIMENSION, cluster), pdl_attribute()];
                let n = if self.switch(Switch::Pdl) { 2 } else { 1 };
                self.launch_with(k, (p.splits as u32, s.num_heads as u32, 1), 256, 0, p, &attrs[..n])?;
                self.attn_cluster_launches.fetch_add(1, Ordering::Relaxed);
                return Ok(false);
            }
            let (warp_kernel, fused) = self.decode_splits(&mut p, s, [ql, kl, vl])?;
            let (heads, splits) = (s.num_heads as u32, p.splits as u32);
            match warp_kernel {
                Some(k) => self.launch_early(k, (heads, splits, 1), 128, p)?,
                None => self.launch("attn_decode", (heads, splits, 1), 128, (hd + p.chunk as usize) * 4, p)?,
            }
            if splits > 1 && !fused {
                self.launch("attn_combine", (heads, 1, 1), 128, 0, p)?;
            }
            return Ok(false);
        }
        // Tensor cores for head dims up to 128 (every OpenVLA and tiny-model shape): the head dim
        // is padded to the next instantiated width.
        let kv16 = self.kv16_attention(&mut p, (kl, vl), s)?;
        if let Some(&(one, two, dp)) = ATTN_TC.iter().find(|&&(_, _, dp)| hd <= dp) {
            let q_tiles = s.q_rows.div_ceil(64);
            let blocks = q_tiles * s.num_heads;
            let key_tiles = s.kv_rows.div_ceil(64);
            // Too few blocks for the GPU (the prefill: 5 query tiles × 32 heads; DINOv2 5 × 16):
            // each block walks its keys one tile after another, so split them (whole 64-key tiles)
            // until there are about 4 blocks per SM, and merge.
            let target = 4 * self.info.sms;
            let mut splits = 1;
            if self.switch(Switch::AttnSplit) && key_tiles > 1 && blocks < target {
                let chunk = s.kv_rows.div_ceil(target.div_ceil(blocks).min(key_tiles)).div_ceil(64) * 64;
                splits = s.kv_rows.div_ceil(chunk);
                if splits > 1 {
                    let n_o = splits * s.q_rows * qw;
                    let base = self.scratch_ptr(n_o + 2 * splits * s.q_rows * s.num_heads)?;
                    (p.part_o, p.part_ml) = (base, base + 4 * n_o as u64);
                    p.splits = i32_of(splits, "splits")?;
                    p.chunk = i32_of(chunk, "chunk")?;
                }
            }
            let (name, groups) = if self.switch(Switch::AttnTwoGroups) { (two, 2) } else { (one, 1) };
            let (name, smem) = kv16.unwrap_or((name, groups * attn_tc_smem(dp)));
            if let Some(o16) = o16.filter(|_| splits == 1) {
                p.o16 = o16;
            }
            self.launch(name, (s.num_heads as u32, q_tiles as u32, splits as u32), 128 * groups as u32, smem, p)?;
            if splits > 1 {
                self.launch("attn_tc_merge", (grid1d(s.q_rows * qw, 256), 1, 1), 256, 0, p)?;
            }
            return Ok(p.o16 != 0);
        }
        // Wider heads (up to 256): the f32 CUDA-core kernel.
        let name = "attn_prefill_d256";
        let smem = attn_prefill_smem(hd);
        if smem > self.info.smem_optin.max(48 * 1024) {
            return Err(err(format!("attention: head dim {hd} needs {smem} B of shared memory")));
        }
        let grid = (s.q_rows.div_ceil(16) as u32, s.num_heads as u32, 1);
        self.launch(name, grid, 128, smem, p)?;
        Ok(false)
    }
}

impl Backend for Cuda {
    type Buf = CudaBuf;
    type Mat = CudaMat;
    type Vector = CudaVector;
    type Ids = CudaIds;

    fn name(&self) -> &'static str {
        "cuda"
    }

    fn random_matrix(&self, rows: usize, cols: usize, seed: u64, scale: f32) -> Result<CudaMat> {
        floor::random_matrix_any(self, rows, cols, seed, scale)
    }

    fn synchronize(&self) -> Result<()> {
        Cuda::synchronize(self)
    }

    fn matrix(&self, t: &TensorRef) -> Result<CudaMat> {
        let rows = t.shape.first().copied().unwrap_or(1);
        let cols = t.numel().checked_div(rows).unwrap_or_else(|| t.shape.iter().skip(1).product());
        match t.dtype {
            Dtype::BF16 => match t.as_bf16() {
                Some(s) => self.matrix_from_bf16(bytemuck::cast_slice::<bf16, u16>(s), rows, cols),
                None => {
                    let v: Vec<u16> = t.bytes().chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
                    self.matrix_from_bf16(&v, rows, cols)
                }
            },
            // Converted once to bf16 (the GPU computes with bf16 weights).
            Dtype::F16 | Dtype::F32 => self.matrix_from_f32(&t.to_f32_vec(), rows, cols),
        }
        .map_err(|e| match e {
            Error::Backend { backend, msg } => Error::Backend { backend, msg: format!("tensor `{}`: {msg}", t.name) },
            e => e,
        })
    }

    fn matrix_from_f32(&self, data: &[f32], rows: usize, cols: usize) -> Result<CudaMat> {
        check(data.len(), rows * cols, "matrix")?;
        let bits: Vec<u16> = data[..rows * cols].iter().map(|&v| bf16::from_f32(v).to_bits()).collect();
        self.matrix_from_bf16(&bits, rows, cols)
    }

    fn vector(&self, data: &[f32]) -> Result<CudaVector> {
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        let d = if data.is_empty() { self.stream.alloc_zeros::<f32>(1) } else { self.stream.clone_htod(data) }
            .map_err(|e| err(format!("uploading a vector of {}: {e}", data.len())))?;
        Ok(CudaVector { data: d, len: data.len() })
    }

    fn alloc(&self, len: usize) -> Result<CudaBuf> {
        Ok(CudaBuf { data: self.alloc_f32(len)?, len })
    }

    fn alloc_ids(&self, len: usize) -> Result<CudaIds> {
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        let d = self.stream.alloc_zeros::<u32>(len.max(1)).map_err(|e| err(format!("allocating {len} ids: {e}")))?;
        Ok(CudaIds { data: d, len })
    }

    fn write(&self, dst: &mut CudaBuf, offset: usize, data: &[f32]) -> Result<()> {
        self.upload(&dst.data, dst.len, offset, data, "write")
    }

    fn read(&self, src: &CudaBuf, offset: usize, len: usize) -> Result<Vec<f32>> {
        self.download(&src.data, src.len, offset, len, "read")
    }

    fn write_ids(&self, dst: &mut CudaIds, offset: usize, ids: &[u32]) -> Result<()> {
        self.upload(&dst.data, dst.len, offset, ids, "write_ids")
    }

    fn write_bytes(&self, dst: &mut CudaIds, data: &[u8]) -> Result<()> {
        check(4 * dst.len, data.len(), "write_bytes")?;
        if data.is_empty() {
            return Ok(());
        }
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        // SAFETY: the destination's bytes were checked against the allocation; a pageable source
        // is staged by the driver before the call returns.
        unsafe {
            cudarc::driver::result::memcpy_htod_async(ptr(&dst.data, &self.stream), data, self.stream.cu_stream())
        }
        .map_err(|e| err(format!("write_bytes: copy of {} bytes: {e}", data.len())))
    }

    fn read_ids(&self, src: &CudaIds, offset: usize, len: usize) -> Result<Vec<u32>> {
        self.download(&src.data, src.len, offset, len, "read_ids")
    }

    fn linear(
        &self,
        x: &CudaBuf,
        xl: Layout,
        rows: usize,
        w: &CudaMat,
        bias: Option<&CudaVector>,
        act: Activation,
        scale: Option<&CudaVector>,
        residual: bool,
        out: &mut CudaBuf,
        ol: Layout,
    ) -> Result<()> {
        let (n, k) = (w.rows, w.cols);
        check(x.len, extent(xl, rows, k), "linear input")?;
        check(out.len, extent(ol, rows, n), "linear output")?;
        if bias.is_some_and(|b| b.len != n) || scale.is_some_and(|s| s.len != n) {
            return Err(err(format!("linear: bias/scale length differs from {n} outputs")));
        }
        if rows == 0 || n == 0 {
            return Ok(());
        }
        let ep = self.epilogue(bias, scale, act, residual);
        let xp = ptr(&x.data, &self.stream) + 4 * xl.offset as u64;
        let op = ptr(&out.data, &self.stream) + 4 * ol.offset as u64;
        self.product(xp, xl, rows, w, None, ep, op, ol.stride)
    }

    fn linear3(
        &self,
        x: &CudaBuf,
        xl: Layout,
        rows: usize,
        ws: [&CudaMat; 3],
        outs: [(&mut CudaBuf, Layout); 3],
    ) -> Result<()> {
        let k = ws[0].cols;
        if rows > GEMV_MAX_ROWS && ws.iter().all(|w| w.cols == k) {
            // One bf16 operand for the three products.
            check(x.len, extent(xl, rows, k), "linear3 input")?;
            let (a16, lda) = self.to_a16(ptr(&x.data, &self.stream) + 4 * xl.offset as u64, xl, rows, k)?;
            return self.gemm3_a16(a16, lda, rows, ws, outs, None).map(|_| ());
        }
        let one_launch = (1..=GEMV_MAX_ROWS).contains(&rows)
            && gemv_x_aligned(xl, rows)
            && ws.iter().all(|w| w.cols == k && w.rows > 0);
        if !one_launch {
            return super::linear3_each(self, x, xl, rows, ws, outs);
        }
        check(x.len, extent(xl, rows, k), "linear3 input")?;
        self.gemv3(ptr(&x.data, &self.stream) + 4 * xl.offset as u64, xl, rows, ws, outs, None, None)
    }

    fn rms_linear3(
        &self,
        x: &CudaBuf,
        rows: usize,
        dim: usize,
        norm: (&CudaVector, f32),
        normed: &mut CudaBuf,
        ws: [&CudaMat; 3],
        outs: [(&mut CudaBuf, Layout); 3],
    ) -> Result<()> {
        if rows > GEMV_MAX_ROWS && ws.iter().all(|w| w.cols == dim) {
            // Prefill: the norm writes the products' bf16 operand directly.
            let (a16, lda) = self.norm_to_a16(x, rows, dim, norm.0, None, norm.1)?;
            return self.gemm3_a16(a16, lda, rows, ws, outs, None).map(|_| ());
        }
        if !Self::gemv_fuses_norm(rows, dim, norm.0) || ws.iter().any(|w| w.cols != dim || w.rows == 0) {
            self.rms_norm(x, 0, rows, dim, norm.0, norm.1, normed)?;
            return self.linear3(normed, Layout::rows(dim, 0), rows, ws, outs);
        }
        check(x.len, rows * dim, "rms_linear3 input")?;
        self.gemv3(ptr(&x.data, &self.stream), Layout::rows(dim, 0), rows, ws, outs, Some(norm), None)
    }

    fn rms_qkv_rope(
        &self,
        x: &CudaBuf,
        rows: usize,
        dim: usize,
        norm: (&CudaVector, f32),
        normed: &mut CudaBuf,
        ws: [&CudaMat; 3],
        outs: [(&mut CudaBuf, Layout); 3],
        rope: RopeSpec,
    ) -> Result<()> {
        self.kv16_forget()?;
        if !self.qkv_in_gemv(rows, dim, norm.0, ws, rope) {
            let mut outs = outs;
            if rows > GEMV_MAX_ROWS && self.rms_qkv_rope16(x, rows, dim, norm, normed, ws, &mut outs, rope)? {
                return Ok(());
            }
            return super::rms_qkv_rope_each(self, x, rows, dim, norm, normed, ws, outs, rope);
        }
        check(x.len, rows * dim, "rms_qkv_rope input")?;
        self.gemv3(ptr(&x.data, &self.stream), Layout::rows(dim, 0), rows, ws, outs, Some(norm), Some(rope))
    }

    fn layer_norm_linear(
        &self,
        x: &CudaBuf,
        rows: usize,
        dim: usize,
        norm: (&CudaVector, &CudaVector, f32),
        normed: &mut CudaBuf,
        w: &CudaMat,
        bias: Option<&CudaVector>,
        act: Activation,
        out: &mut CudaBuf,
        ol: Layout,
    ) -> Result<()> {
        let n = w.rows;
        if rows <= GEMV_MAX_ROWS || w.cols != dim || n == 0 {
            self.layer_norm(x, rows, dim, norm.0, norm.1, norm.2, normed)?;
            return self.linear(normed, Layout::rows(dim, 0), rows, w, bias, act, None, false, out, ol);
        }
        check(out.len, extent(ol, rows, n), "layer_norm_linear output")?;
        if bias.is_some_and(|b| b.len != n) {
            return Err(err(format!("layer_norm_linear: bias length differs from {n} outputs")));
        }
        let (a16, lda) = self.norm_to_a16(x, rows, dim, norm.0, Some(norm.1), norm.2)?;
        let ep = self.epilogue(bias, None, act, false);
        let op = ptr(&out.data, &self.stream) + 4 * ol.offset as u64;
        self.gemm_a16(a16, lda, rows, w, None, ep, op, ol.stride)
    }

    fn layer_norm_mlp(
        &self,
        h: &mut CudaBuf,
        (rows, dim, hidden): (usize, usize, usize),
        norm: (&CudaVector, &CudaVector, f32),
        normed: &mut CudaBuf,
        fc1: (&CudaMat, Option<&CudaVector>),
        act: Activation,
        fc2: (&CudaMat, Option<&CudaVector>),
        scale: Option<&CudaVector>,
        mid: &mut CudaBuf,
    ) -> Result<()> {
        let shapes = (fc1.0.rows, fc1.0.cols, fc2.0.rows, fc2.0.cols) == (hidden, dim, dim, hidden);
        if rows <= GEMV_MAX_ROWS || !shapes || hidden == 0 || !self.switch(Switch::MlpHandoff) {
            return super::layer_norm_mlp_each(self, h, (rows, dim, hidden), norm, normed, fc1, act, fc2, scale, mid);
        }
        // The activations go from fc1's epilogue straight into fc2's bf16 operand (as `mlp_rows`).
        check(h.len, rows * dim, "layer_norm_mlp hidden state")?;
        for (v, n, what) in [(fc1.1, hidden, "fc1 bias"), (fc2.1, dim, "fc2 bias"), (scale, dim, "layer scale")] {
            if let Some(v) = v {
                check(v.len, n, what)?;
            }
        }
        let a = self.norm_to_a16(h, rows, dim, norm.0, Some(norm.1), norm.2)?;
        let ep1 = self.epilogue(fc1.1, None, act, false);
        let ep2 = self.epilogue(fc2.1, scale, Activation::None, true);
        self.handoff_pair(a, rows, (fc1.0, None, ep1), (fc2.0, ep2), h)
    }

    fn rms_gate_up_silu(
        &self,
        x: &CudaBuf,
        rows: usize,
        dim: usize,
        norm: (&CudaVector, f32),
        normed: &mut CudaBuf,
        gate: &CudaMat,
        up: &CudaMat,
        out: &mut CudaBuf,
    ) -> Result<()> {
        let (f, k) = (gate.rows, gate.cols);
        if k != dim || f == 0 || !(rows > GEMV_MAX_ROWS || Self::gemv_fuses_norm(rows, dim, norm.0)) {
            self.rms_norm(x, 0, rows, dim, norm.0, norm.1, normed)?;
            return self.gate_up_silu(normed, rows, gate, up, out);
        }
        check_gate_up(x, rows, gate, up, out, "rms_gate_up_silu")?;
        if rows > GEMV_MAX_ROWS {
            let (a16, lda) = self.norm_to_a16(x, rows, dim, norm.0, None, norm.1)?;
            return self.gemm_a16(a16, lda, rows, gate, Some(up), Epilogue::default(), ptr(&out.data, &self.stream), f);
        }
        let (xp, op) = (ptr(&x.data, &self.stream), ptr(&out.data, &self.stream));
        if rows == 1 && self.gemv_tma(xp, gate, Some(up), Some(norm), Epilogue::default(), op)? {
            return Ok(());
        }
        let p = GemvParams {
            nw: ptr(&norm.0.data, &self.stream),
            eps: norm.1,
            ..self.gemv_params(
                xp,
                Layout::rows(k, 0),
                rows,
                gate,
                ptr(&up.data, &self.stream),
                Epilogue::default(),
                op,
                f,
            )?
        };
        let name = if rows == 1 { "gemv_dual_r1_rn" } else { "gemv_dual_r8_rn" };
        self.launch_early(name, (f.div_ceil(8) as u32, 1, 1), 256, p)
    }

    fn attn_out_mlp(
        &self,
        attn: &CudaBuf,
        rows: usize,
        (qw, dim, f): (usize, usize, usize),
        o: &CudaMat,
        norm: (&CudaVector, f32),
        normed: &mut CudaBuf,
        [gate, up, down]: [&CudaMat; 3],
        mlp: &mut CudaBuf,
        h: &mut CudaBuf,
    ) -> Result<()> {
        match self.chain_params(attn, rows, (qw, dim, f), o, norm, [gate, up, down], mlp, h)? {
            Some((p, _, _)) if self.launch_tma_chain(&p, None)? => Ok(()),
            Some((p, widest, kmax)) => self.launch_chain(false, &p, widest, kmax, p),
            None if rows > GEMV_MAX_ROWS && self.switch(Switch::MlpHandoff) => {
                self.linear(
                    attn,
                    Layout::rows(qw, 0),
                    rows,
                    o,
                    None,
                    Activation::None,
                    None,
                    true,
                    h,
                    Layout::rows(dim, 0),
                )?;
                self.mlp_rows(h, rows, dim, norm, [gate, up, down])
            }
            None => super::attn_out_mlp_each(self, attn, rows, (qw, dim, f), o, norm, normed, [gate, up, down], mlp, h),
        }
    }

    fn fuses_attention(&self, rows: usize) -> bool {
        let tma = self.info.sm90a && self.switch(Switch::ChainTma) && self.switch(Switch::ChainTmaAttn);
        let decode = rows == 1 && self.switch(Switch::DecodeChain) && (tma || self.switch(Switch::ChainAttn));
        decode || self.attn_operand_applies(rows)
    }

    fn attention_out_mlp(
        &self,
        att: AttnInputs<'_, Self>,
        attn: &mut CudaBuf,
        rows: usize,
        dims: (usize, usize, usize),
        o: &CudaMat,
        norm: (&CudaVector, f32),
        normed: &mut CudaBuf,
        mats: [&CudaMat; 3],
        mlp: &mut CudaBuf,
        h: &mut CudaBuf,
        mut next: Option<NextQkv<'_, Self>>,
    ) -> Result<()> {
        let AttnInputs { q, k, v, shape } = att;
        let dim = dims.1;
        // The chains' attention phase is the warp kernel's body at head dim 128, whose splits
        // the last block of each head merges (the tickets): O is whole at the chain's barrier.
        // The TMA chain's where it runs, else the one-row chain's (`Switch::ChainAttn`), which
        // also takes the next layer's q|k|v as a last phase under `Switch::ChainQkv`.
        if self.fuses_attention(rows) && shape.q_rows == 1 && shape.head_dim == 128 {
            if let Some((c, widest, kmax)) = self.chain_params(attn, rows, dims, o, norm, mats, mlp, h)? {
                if let Some(mut ap) = self.attn_params(q, k, v, shape, attn)? {
                    let (warp, merged) = self.decode_splits(&mut ap, shape, [q.1, k.1, v.1])?;
                    let mut fused = false;
                    if warp.is_some() && (ap.splits == 1 || merged) {
                        if self.switch(Switch::ChainTmaAttn) && self.launch_tma_chain(&c, Some(ap))? {
                            fused = true;
                        } else if self.chain_attn_applies(kmax) {
                            let qkv_last = self.switch(Switch::ChainQkv)
                                && next.as_ref().is_some_and(|n| self.qkv_in_gemv(rows, dim, n.norm.0, n.ws, n.rope));
                            let qkv = match next.take_if(|_| qkv_last) {
                                Some(NextQkv { norm, ws, outs, rope }) => {
                                    let hp = ptr(&h.data, &self.stream);
                                    Some(self.gemv3_params(
                                        hp,
                                        Layout::rows(dim, 0),
                                        1,
                                        ws,
                                        outs,
                                        Some(norm),
                                        Some(rope),
                                    )?)
                                }
                                None => None,
                            };
                            let whole = qkv.is_some();
                            self.launch_chain_attn(widest, c, ap, qkv, self.chain_wide(kmax))?;
                            if whole {
                                self.layer_in_chain.fetch_add(1, Ordering::Relaxed);
                            }
                            fused = true;
                        }
                    }
                    if fused {
                        self.attn_in_chain.fetch_add(1, Ordering::Relaxed);
                        return match next {
                            Some(n) => self.rms_qkv_rope(h, rows, dim, n.norm, normed, n.ws, n.outs, n.rope),
                            None => Ok(()),
                        };
                    }
                }
            }
        }
        // The prefill: the attention also writes o's bf16 operand, where its rows are dense (no
        // padding columns to zero) and o takes the attention's width; then the rest as
        // `attn_out_mlp`'s hand-off path without the conversion.
        let (qw, _, f) = dims;
        let lda = bf16_row_stride(qw);
        let operand = self.attn_operand_applies(rows)
            && shape.q_rows == rows
            && lda == qw
            && (o.rows, o.cols) == (dim, qw)
            && f > 0;
        let a16 = if operand { Some(self.grow(&self.a16, rows * lda, "GEMM activation scratch")?) } else { None };
        let wrote = self.attention_to(q, k, v, shape, attn, a16)?;
        if let Some(a16) = a16.filter(|_| wrote) {
            self.attn_operand_launches.fetch_add(1, Ordering::Relaxed);
            check(h.len, rows * dim, "attention_out_mlp hidden state")?;
            let ep = self.epilogue(None, None, Activation::None, true);
            self.gemm_a16(a16, lda, rows, o, None, ep, ptr(&h.data, &self.stream), dim)?;
            self.mlp_rows(h, rows, dim, norm, mats)?;
            return match next {
                Some(n) => self.rms_qkv_rope(h, rows, dim, n.norm, normed, n.ws, n.outs, n.rope),
                None => Ok(()),
            };
        }
        match next {
            Some(n) => self.attn_out_mlp_qkv(attn, rows, dims, o, norm, normed, mats, mlp, h, n),
            None => self.attn_out_mlp(attn, rows, dims, o, norm, normed, mats, mlp, h),
        }
    }

    fn attn_out_mlp_qkv(
        &self,
        attn: &CudaBuf,
        rows: usize,
        (qw, dim, f): (usize, usize, usize),
        o: &CudaMat,
        norm: (&CudaVector, f32),
        normed: &mut CudaBuf,
        mats: [&CudaMat; 3],
        mlp: &mut CudaBuf,
        h: &mut CudaBuf,
        next: NextQkv<'_, Self>,
    ) -> Result<()> {
        let NextQkv { norm: next_norm, ws, outs, rope } = next;
        // The TMA chain, where its switch is on, takes the layer (it has no q|k|v phase: that
        // runs apart).
        let tma = self.info.sm90a && self.switch(Switch::ChainTma);
        let fused = self.switch(Switch::ChainQkv) && !tma && self.qkv_in_gemv(rows, dim, next_norm.0, ws, rope);
        let chain = if fused { self.chain_params(attn, rows, (qw, dim, f), o, norm, mats, mlp, h)? } else { None };
        let Some((c, widest, kmax)) = chain else {
            self.attn_out_mlp(attn, rows, (qw, dim, f), o, norm, normed, mats, mlp, h)?;
            return self.rms_qkv_rope(h, rows, dim, next_norm, normed, ws, outs, rope);
        };
        let hp = ptr(&h.data, &self.stream);
        let qkv = self.gemv3_params(hp, Layout::rows(dim, 0), 1, ws, outs, Some(next_norm), Some(rope))?;
        let widest = widest.max(qkv.blocks());
        self.launch_chain(true, &c, widest, kmax, ChainQkvParams { c, qkv })
    }

    fn gate_up_silu(&self, x: &CudaBuf, rows: usize, gate: &CudaMat, up: &CudaMat, out: &mut CudaBuf) -> Result<()> {
        let (f, k) = (gate.rows, gate.cols);
        check_gate_up(x, rows, gate, up, out, "gate_up_silu")?;
        if rows == 0 || f == 0 {
            return Ok(());
        }
        let xp = ptr(&x.data, &self.stream);
        let op = ptr(&out.data, &self.stream);
        self.product(xp, Layout::rows(k, 0), rows, gate, Some(up), Epilogue::default(), op, f)
    }

    fn layer_norm(
        &self,
        x: &CudaBuf,
        rows: usize,
        dim: usize,
        w: &CudaVector,
        b: &CudaVector,
        eps: f32,
        out: &mut CudaBuf,
    ) -> Result<()> {
        check(x.len, rows * dim, "layer_norm input")?;
        check(out.len, rows * dim, "layer_norm output")?;
        check(w.len, dim, "layer_norm weight")?;
        check(b.len, dim, "layer_norm bias")?;
        if rows == 0 || dim == 0 {
            return Ok(());
        }
        let p = NormParams {
            x: ptr(&x.data, &self.stream),
            w: ptr(&w.data, &self.stream),
            b: ptr(&b.data, &self.stream),
            y: ptr(&out.data, &self.stream),
            rows: i32_of(rows, "rows")?,
            dim: i32_of(dim, "dim")?,
            eps,
            ld16: 0,
        };
        self.launch("layer_norm", (rows as u32, 1, 1), 256, 0, p)
    }

    fn rms_norm(
        &self,
        x: &CudaBuf,
        row0: usize,
        rows: usize,
        dim: usize,
        w: &CudaVector,
        eps: f32,
        out: &mut CudaBuf,
    ) -> Result<()> {
        check(x.len, (row0 + rows) * dim, "rms_norm input")?;
        check(out.len, rows * dim, "rms_norm output")?;
        check(w.len, dim, "rms_norm weight")?;
        if rows == 0 || dim == 0 {
            return Ok(());
        }
        let p = NormParams {
            x: ptr(&x.data, &self.stream) + 4 * (row0 * dim) as u64,
            w: ptr(&w.data, &self.stream),
            b: 0,
            y: ptr(&out.data, &self.stream),
            rows: i32_of(rows, "rows")?,
            dim: i32_of(dim, "dim")?,
            eps,
            ld16: 0,
        };
        self.launch("rms_norm", (rows as u32, 1, 1), 256, 0, p)
    }

    fn rope_qk(
        &self,
        q: &mut CudaBuf,
        q_row0: usize,
        k: &mut CudaBuf,
        k_row0: usize,
        rows: usize,
        heads: usize,
        kv_heads: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()> {
        self.rope_kernel("rope_qk", q, q_row0, heads, Some((k, k_row0, kv_heads)), rows, head_dim, pos0, theta)
    }

    fn rope(
        &self,
        x: &mut CudaBuf,
        row0: usize,
        rows: usize,
        heads: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()> {
        self.rope_kernel("rope", x, row0, heads, None, rows, head_dim, pos0, theta)
    }

    fn attention(
        &self,
        q: &CudaBuf,
        ql: Layout,
        k: &CudaBuf,
        kl: Layout,
        v: &CudaBuf,
        vl: Layout,
        s: AttentionShape,
        out: &mut CudaBuf,
    ) -> Result<()> {
        self.attention_to((q, ql), (k, kl), (v, vl), s, out, None).map(|_| ())
    }

    fn copy(&self, src: &CudaBuf, sl: Layout, rows: usize, cols: usize, dst: &mut CudaBuf, dl: Layout) -> Result<()> {
        check(src.len, extent(sl, rows, cols), "copy source")?;
        check(dst.len, extent(dl, rows, cols), "copy destination")?;
        if rows == 0 || cols == 0 {
            return Ok(());
        }
        let p = CopyParams {
            s: ptr(&src.data, &self.stream) + 4 * sl.offset as u64,
            d: ptr(&dst.data, &self.stream) + 4 * dl.offset as u64,
            rows: i32_of(rows, "rows")?,
            cols: i32_of(cols, "cols")?,
            lds: i32_of(sl.stride, "stride")?,
            ldd: i32_of(dl.stride, "stride")?,
        };
        self.launch("copy2d", (grid1d(rows * cols, 256), 1, 1), 256, 0, p)
    }

    fn add_block(&self, x: &mut CudaBuf, xl: Layout, rows: usize, cols: usize, p: &CudaVector) -> Result<()> {
        self.block_op("add_block", x, xl, rows, cols, p)
    }

    fn set_rows(&self, x: &mut CudaBuf, xl: Layout, rows: usize, cols: usize, p: &CudaVector) -> Result<()> {
        self.block_op("set_rows", x, xl, rows, cols, p)
    }

    fn patchify(
        &self,
        pixels: &CudaBuf,
        c0: usize,
        channels: usize,
        size: usize,
        patch: usize,
        out: &mut CudaBuf,
    ) -> Result<()> {
        if patch == 0 {
            return Err(err("patchify: patch size 0"));
        }
        let g = size / patch;
        let pl = channels * patch * patch;
        check(pixels.len, (c0 + channels) * size * size, "patchify input")?;
        check(out.len, g * g * pl, "patchify output")?;
        if g == 0 || pl == 0 {
            return Ok(());
        }
        let p = PatchParams {
            px: ptr(&pixels.data, &self.stream),
            out: ptr(&out.data, &self.stream),
            c0: i32_of(c0, "c0")?,
            channels: i32_of(channels, "channels")?,
            size: i32_of(size, "size")?,
            patch: i32_of(patch, "patch")?,
        };
        self.launch("patchify", (grid1d(g * g * pl, 256), 1, 1), 256, 0, p)
    }

    fn image_on_device(&self) -> bool {
        self.switch(Switch::ImageOnDevice)
    }

    fn normalize_rgb8(
        &self,
        rgb: &CudaIds,
        hw: usize,
        mean: &[[f32; 3]],
        std: &[[f32; 3]],
        out: &mut CudaBuf,
    ) -> Result<()> {
        let towers = mean.len();
        if towers != std.len() || towers > NORM_MAX_TOWERS {
            return Err(err(format!(
                "normalize_rgb8: {towers} means and {} stds (at most {NORM_MAX_TOWERS} towers)",
                std.len()
            )));
        }
        check(4 * rgb.len, 3 * hw, "normalize_rgb8 image")?;
        check(out.len, 3 * towers * hw, "normalize_rgb8 output")?;
        if hw == 0 || towers == 0 {
            return Ok(());
        }
        let mut p = NormRgbParams {
            rgb: ptr(&rgb.data, &self.stream),
            out: ptr(&out.data, &self.stream),
            hw: i32_of(hw, "pixels")?,
            towers: towers as i32,
            ..Default::default()
        };
        for (t, (m, s)) in mean.iter().zip(std).enumerate() {
            p.mean[3 * t..3 * t + 3].copy_from_slice(m);
            p.std[3 * t..3 * t + 3].copy_from_slice(s);
        }
        self.launch("normalize_rgb8", (grid1d(hw, 256), 1, 1), 256, 0, p)
    }

    fn embed(&self, table: &CudaMat, ids: &CudaIds, i0: usize, n: usize, out: &mut CudaBuf, row0: usize) -> Result<()> {
        let d = table.cols;
        check(out.len, (row0 + n) * d, "embed output")?;
        if i0 + n > ids.len {
            return Err(err("embed: id range out of bounds"));
        }
        if n == 0 || d == 0 {
            return Ok(());
        }
        let p = EmbedParams {
            table: ptr(&table.data, &self.stream),
            ids: ptr(&ids.data, &self.stream),
            out: ptr(&out.data, &self.stream) + 4 * (row0 * d) as u64,
            err: ptr(&self.err_flag, &self.stream),
            n: i32_of(n, "n")?,
            i0: i32_of(i0, "i0")?,
            dim: i32_of(d, "dim")?,
            ldw: i32_of(table.ld, "ld")?,
            vocab: i32_of(table.rows, "vocab")?,
        };
        self.launch("embed", (n as u32, 1, 1), 128, 0, p)
    }

    fn argmax(&self, logits: &CudaBuf, n: usize, ids: &mut CudaIds, slot: usize) -> Result<()> {
        check(logits.len, n, "argmax")?;
        if slot >= ids.len || n == 0 {
            return Err(err("argmax: slot out of range or empty logits"));
        }
        let p = ArgmaxParams {
            x: ptr(&logits.data, &self.stream),
            ids: ptr(&ids.data, &self.stream),
            n: i32_of(n, "n")?,
            slot: i32_of(slot, "slot")?,
        };
        self.launch("argmax", (1, 1, 1), 1024, 0, p)
    }

    fn stamp(&self, ids: &mut CudaIds, slot: usize) -> Result<()> {
        if 2 * slot + 1 >= ids.len {
            return Err(err(format!("stamp: slot {slot} needs {} ids, the buffer holds {}", 2 * slot + 2, ids.len)));
        }
        let p = StampParams { d: ptr(&ids.data, &self.stream), slot: i32_of(slot, "slot")?, pad: 0 };
        self.launch("stamp_clock", (1, 1, 1), 1, 0, p)
    }

    fn graph_replay(&self, key: u64) -> Result<bool> {
        let g = self.graphs.lock().map_err(|_| err("graph table lock poisoned"))?;
        match g.iter().find(|(k, _)| *k == key) {
            Some((_, gr)) => {
                gr.0.launch().map_err(|e| err(format!("replaying the decode graph: {e}")))?;
                Ok(true)
            }
            None => Ok(false),
        }
    }

    fn fork_join(&self, a: &mut dyn FnMut(&Self) -> Result<()>, b: &mut dyn FnMut(&Self) -> Result<()>) -> Result<()> {
        if self.streams.load(Ordering::Relaxed) < 2 {
            a(self)?;
            return b(self);
        }
        let side = self.side()?;
        let capturing = self.capturing.load(Ordering::Acquire);
        // Both sides are branches (the replays run them beside each other).
        let outer = self.branch.swap(true, Ordering::Relaxed);
        side.be.branch.store(true, Ordering::Relaxed);
        let r = (|| {
            // Eagerly the side stream starts when `a` is done: each runs alone, so the GEMM tuner
            // times its shapes undisturbed. While recording it starts with `a`, and the replays
            // overlap them.
            if !capturing {
                a(self)?;
            }
            side.fork.record(&self.stream).map_err(|e| err(format!("fork_join: recording the fork: {e}")))?;
            side.be.stream.wait(&side.fork).map_err(|e| err(format!("fork_join: waiting for the fork: {e}")))?;
            let ra = if capturing { a(self) } else { Ok(()) };
            side.be.capturing.store(capturing, Ordering::Release);
            let rb = if ra.is_ok() { b(&side.be) } else { Ok(()) };
            side.be.capturing.store(false, Ordering::Release);
            // Always joined: a recording must not end with the side stream still in it.
            side.join.record(&side.be.stream).map_err(|e| err(format!("fork_join: recording the join: {e}")))?;
            self.stream.wait(&side.join).map_err(|e| err(format!("fork_join: waiting for the join: {e}")))?;
            ra.and(rb)
        })();
        self.branch.store(outer, Ordering::Relaxed);
        side.be.branch.store(false, Ordering::Relaxed);
        r
    }

    fn graph_begin(&self, _key: u64) -> Result<bool> {
        if std::env::var_os("VLA_CUDA_GRAPHS").is_some_and(|v| v == "0" || v == "off") {
            return Ok(false);
        }
        if self.capturing.swap(true, Ordering::AcqRel) {
            return Err(err("graph_begin: already recording"));
        }
        self.ctx.bind_to_thread().map_err(|e| err(format!("binding the context: {e}")))?;
        if let Err(e) = self.stream.begin_capture(CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL) {
            self.capturing.store(false, Ordering::Release);
            return Err(err(format!("starting graph capture: {e}")));
        }
        Ok(true)
    }

    fn graph_end(&self, key: u64) -> Result<()> {
        let ended = self.stream.end_capture(CUgraphInstantiate_flags(0));
        self.capturing.store(false, Ordering::Release);
        let graph = ended
            .map_err(|e| err(format!("ending graph capture: {e}")))?
            .ok_or_else(|| err("graph capture recorded nothing"))?;
        graph.upload().map_err(|e| err(format!("uploading the decode graph: {e}")))?;
        let mut g = self.graphs.lock().map_err(|_| err("graph table lock poisoned"))?;
        g.retain(|(k, _)| *k != key);
        if g.len() >= MAX_GRAPHS {
            g.remove(0);
        }
        g.push((key, Graph(graph)));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cluster decode attention's plan: 1 to 8 splits covering the keys, none empty, at most
    /// two 64-key rounds of an 8-warp block each, and nothing past 1024 keys.
    #[test]
    fn cluster_splits_cover_the_keys_in_at_most_8() {
        for keys in [8, 16, 32, 48, ATTN_CLUSTER_KEYS, 128] {
            for vis in 1..=1024 {
                let (splits, chunk) = cluster_splits(vis, keys).unwrap();
                assert!((1..=8).contains(&splits) && chunk <= 128, "{vis}, {keys}: {splits} × {chunk}");
                assert!(splits * chunk >= vis && (splits - 1) * chunk < vis, "{vis}, {keys}: {splits} × {chunk}");
                if keys <= 64 && vis <= 8 * keys {
                    assert!(chunk <= keys, "{vis}, {keys}: splits of at most the keys asked for");
                }
            }
        }
        assert_eq!(cluster_splits(281, ATTN_CLUSTER_KEYS), Some((5, 57)));
        assert_eq!(cluster_splits(281, 32), Some((8, 36)));
        assert_eq!(cluster_splits(0, 64), None);
        assert_eq!(cluster_splits(1025, 64), None);
    }

    /// The bf16 row stride: every row padded to the same multiple of 8 (64 unless `VLA_ROW_ALIGN`
    /// says otherwise), by less than one multiple, and at least one element wide.
    #[test]
    fn bf16_rows_pad_to_the_row_alignment() {
        let align = bf16_row_stride(1);
        assert!(align.is_multiple_of(8) && (8..=256).contains(&align), "{align}");
        for cols in 1..=5000 {
            let s = bf16_row_stride(cols);
            assert!(s >= cols && s.is_multiple_of(align) && s - cols < align, "{cols}: {s}");
        }
        assert_eq!(bf16_row_stride(0), align);
        if std::env::var("VLA_ROW_ALIGN").is_err() {
            assert_eq!([bf16_row_stride(3302), bf16_row_stride(4096), bf16_row_stride(7705)], [3328, 4096, 7744]);
        }
    }

    /// The TMA GEMV's shared memory (the ring and x at the widest K) leaves room for two blocks a
    /// Hopper multiprocessor (228 KB, 1 KB of it reserved per block), and its kernels are in the
    /// sm_90a source's list (the backend opens only if every kernel it names is).
    #[test]
    fn tma_gemv_fits_two_blocks_a_multiprocessor() {
        for dual in [false, true] {
            for norm in [false, dual] {
                for ring in [1, 32, 33, 64, 100] {
                    let k = gemv_tma_kernel(dual, norm, ring);
                    let kb = if ring <= 32 { 32 } else { 64 };
                    assert!(k.ends_with(&format!("_k{kb}")) && k.contains("_dual_") == dual, "{k}");
                    assert_eq!(k.contains("_rn_"), norm, "{k}");
                    assert!(vla_kernels::GEMM_SM90.kernels.contains(&k), "{k} missing from vla-kernels' sm_90a list");
                    let widest = gemv_tma_smem(dual, ring, GEMV_TMA_MAX_K);
                    assert!(2 * (widest + 1024) <= 228 * 1024, "{k}: {widest} B");
                    // x padded to whole 64-column steps: K = 4096 and 4033..4096 take the same.
                    assert_eq!(gemv_tma_smem(dual, ring, 4033), gemv_tma_smem(dual, ring, 4096));
                    assert_eq!(gemv_tma_smem(dual, ring, 4097), gemv_tma_smem(dual, ring, 4096) + 128);
                }
            }
        }
        // With the small ring, two blocks of a 4096-wide launch fit beside two of the one before.
        assert!(4 * (gemv_tma_smem(true, 32, 4096) + 1024) <= 228 * 1024);
    }

    #[test]
    fn tma_chain_fits_two_blocks_a_multiprocessor() {
        for (ring, kb) in [(1, 32), (32, 32), (33, 64), (64, 64), (100, 64)] {
            for (attn, name) in [(false, ""), (true, "attn_")] {
                let k = tma_chain_kernel(ring, attn);
                assert_eq!(k, format!("gemv_tma_chain_{name}k{kb}"));
                assert!(vla_kernels::GEMM_SM90.kernels.contains(&k), "{k} missing from vla-kernels' sm_90a list");
            }
            // Two blocks at the widest x (the grid's occupancy question) on a 228-KB multiprocessor,
            // with the attention phase's static buffers (about 3.2 KB at head dim 128).
            let widest = tma_chain_smem(ring, GEMV_TMA_MAX_K);
            assert!(2 * (widest + 4 * 1024 + 1024) <= 228 * 1024, "{ring} KB: {widest} B");
            assert_eq!(tma_chain_smem(ring, 4033), tma_chain_smem(ring, 4096));
            assert_eq!(tma_chain_smem(ring, 4096), 1024 + kb * 1024 + 8 * (kb / 4) + 64 + 1024 + 8192);
        }
    }

    #[test]
    fn every_ring_depth_gets_the_kernel_its_shared_memory_is_sized_for() {
        let plain = chain_kernel(false, 0, false);
        assert_eq!((plain.name, plain.smem, plain.threads), ("gemv_chain_r1", 0, 256));
        for qkv in [false, true] {
            let wide = wide_chain_kernel(qkv);
            assert_eq!((wide.smem, wide.threads), (0, 1024));
            assert!(vla_kernels::GEMV.kernels.contains(&wide.name), "{} missing from the GEMV list", wide.name);
        }
        let mma = chain_kernel(true, 0, true);
        assert_eq!((mma.name, mma.smem), ("gemv_mma_qkv_r1_d8", 8 * 8 * 2048 + CHAIN_MMA_X_BYTES));
        for d in 1..=20 {
            for qkv in [false, true] {
                for mma in [false, true] {
                    let ck = chain_kernel(qkv, d, mma);
                    let depth = match ring_depth(d) {
                        16 if !mma => 8,
                        r => r,
                    };
                    let x = if mma { CHAIN_MMA_X_BYTES } else { 0 };
                    let warps = ck.threads as usize / 32;
                    assert!(CHAIN_RING_DEPTHS.contains(&depth), "{d} -> {depth}");
                    assert_eq!(warps, if depth == 16 { 4 } else { 8 }, "{ck:?}");
                    assert!(ck.name.ends_with(&format!("_d{depth}")), "{d}: {ck:?}");
                    assert_eq!(ck.smem, warps * depth * 2048 + x, "{d}: {ck:?}");
                    assert_eq!(ck.name.contains("_mma_"), mma, "{ck:?}");
                    assert_eq!(ck.name.contains("_qkv_"), qkv, "{ck:?}");
                    // The backend opens only if every kernel it names is in a source's list.
                    assert!(
                        vla_kernels::GEMV.kernels.contains(&ck.name),
                        "{} missing from vla-kernels' GEMV list",
                        ck.name
                    );
                }
            }
        }
    }
}
