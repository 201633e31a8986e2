// Few-row GEMV for decode (rows <= 8): y[r, n] = sum_k x[r, k] * W[n, k], f32 x, bf16 W [N][ldw].
// One warp per output column n: each lane streams 16-byte chunks of the weight row (4 per matrix in
// flight, 8 in the `_u8` kernels),
// x is read through L1 (it is small and shared by every warp). Blocks of 8 warps, so N / 8 blocks:
// 512 for a 4096-wide layer. The fused epilogue matches the GEMM's; DUAL computes SiLU(gate)·up.
// NORM (decode): x is the raw residual row and the product is of its RMSNorm, nw ⊙ x / rms(x):
// every warp reads the whole row anyway, so it sums the squares along the way and scales its dot
// product by 1 / rms at the end, which saves the norm's launch and its output pass.
// ROPE (decode's q and k in gemv3): each warp computes the two rows of one rotation pair, n and
// n + hd/2 of a head, the way DUAL computes gate and up, and stores them rotated: one launch and
// one pass over q and k fewer than a separate `rope_qk`.

struct GemvParams {
    const float* X;    // row r at X + r * ldx
    const bf16_t* W;   // [N][ldw]
    const bf16_t* W2;  // DUAL: up projection
    float* Y;          // row r at Y + r * ldy
    Epilogue ep;
    int rows, N, K, ldx, ldw, ldy;
    const float* NW;   // NORM: the RMSNorm weights [K]
    float eps;         // NORM: the RMSNorm epsilon
    int pad;
};

VLA_DEVICE uint4 ld_stream16(const bf16_t* p) {
    uint4 v;
    asm volatile("ld.global.nc.L1::no_allocate.v4.u32 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w)
                 : "l"(p));
    return v;
}

// COH (the decode chain): x was written earlier in the same launch by other blocks, so it is read
// with plain loads, which the barrier's fences keep coherent, not through the read-only path.
template <bool XVEC, bool COH = false>
VLA_DEVICE void load_x8(const float* x, float* v) {
    if (XVEC && COH) {
        const float4 a = *reinterpret_cast<const float4*>(x);
        const float4 b = *reinterpret_cast<const float4*>(x + 4);
        v[0] = a.x; v[1] = a.y; v[2] = a.z; v[3] = a.w;
        v[4] = b.x; v[5] = b.y; v[6] = b.z; v[7] = b.w;
    } else if (XVEC) {
        const float4 a = __ldg(reinterpret_cast<const float4*>(x));
        const float4 b = __ldg(reinterpret_cast<const float4*>(x + 4));
        v[0] = a.x; v[1] = a.y; v[2] = a.z; v[3] = a.w;
        v[4] = b.x; v[5] = b.y; v[6] = b.z; v[7] = b.w;
    } else {
#pragma unroll
        for (int e = 0; e < 8; ++e) v[e] = COH ? x[e] : __ldg(x + e);
    }
}

VLA_DEVICE float dot8(const uint4& w, const float* x) {
    float s = bf16lo(w.x) * x[0];
    s = fmaf(bf16hi(w.x), x[1], s);
    s = fmaf(bf16lo(w.y), x[2], s);
    s = fmaf(bf16hi(w.y), x[3], s);
    s = fmaf(bf16lo(w.z), x[4], s);
    s = fmaf(bf16hi(w.z), x[5], s);
    s = fmaf(bf16lo(w.w), x[6], s);
    s = fmaf(bf16hi(w.w), x[7], s);
    return s;
}

// x ⊙ nw for NORM (sq += x² first), else x.
template <bool NORM>
VLA_DEVICE void norm_x8(const float* nw, float* xv, float& sq) {
    if (NORM) {
        float g[8];
        load_x8<true>(nw, g);
#pragma unroll
        for (int e = 0; e < 8; ++e) {
            sq = fmaf(xv[e], xv[e], sq);
            xv[e] *= g[e];
        }
    }
}

// One round of a lane: its chunks k, k + 256, ... (the first `nc` of U), every load issued
// before any is used.
template <int R, int U, bool DUAL, bool XVEC, bool NORM, bool COH>
VLA_DEVICE void gemv_round(const GemvParams& p, const bf16_t* w, const bf16_t* w2, int k, int nc,
                           float* acc, float* acc2, float* sq) {
    uint4 wv[U], wv2[U];
#pragma unroll
    for (int u = 0; u < U; ++u) {
        if (u < nc) {
            wv[u] = ld_stream16(w + k + u * 256);
            if (DUAL) wv2[u] = ld_stream16(w2 + k + u * 256);
        }
    }
#pragma unroll
    for (int r = 0; r < R; ++r) {
        if (r < p.rows) {
#pragma unroll
            for (int u = 0; u < U; ++u) {
                if (u < nc) {
                    float xv[8];
                    load_x8<XVEC, COH>(p.X + (size_t)r * p.ldx + k + u * 256, xv);
                    norm_x8<NORM>(p.NW + k + u * 256, xv, sq[r]);
                    acc[r] += dot8(wv[u], xv);
                    if (DUAL) acc2[r] += dot8(wv2[u], xv);
                }
            }
        }
    }
}

// U: 16-byte chunks in flight per lane and matrix. 4 by default; the `_u8` kernels (one row, one
// matrix) take 8, a 4096-wide row in two rounds. Which is faster is measured (VLA_GEMV_U8).
// ROPE's table and positions: (cos, sin) of position pos0 + r, pair i at cs[(pos0 + r) * hd/2 + i].
struct RopeArgs {
    const float2* cs;
    int hd, pos0;
};

// A warp's work is a task: one output row, or ROPE's rotation pair. A stand-alone launch gives warp
// w of block b task 8b + w. A loop over a phase or a persistent grid of G blocks (`gemv_tasks`)
// gives warp w of block b its tasks t0, t0 + 8G, t0 + 16G, ..., from t0 = 8b + w (consecutive: a
// block's warps read neighbouring rows) or, balanced, t0 = wG + b: block b then takes tasks b,
// b + G, b + 2G, ..., the same number to within one in every block. With consecutive tasks, a phase
// smaller than the grid leaves its last blocks idle and puts up to a whole block of rows more on
// some multiprocessors (a width-70 % layer's gate|up: 413 busy blocks of 512; its q|k|v: 320).
// Blocks of any number of warps W (the wide chain's 32): consecutive t0 = Wb + w, step WG.
VLA_DEVICE int gemv_task0(bool balanced) {
    const int w = threadIdx.x >> 5;
    return balanced ? w * gridDim.x + blockIdx.x : blockIdx.x * (blockDim.x >> 5) + w;
}
#define gemv_tasks(t, n, balanced) \
    for (int t = gemv_task0(balanced); t < (n); t += (blockDim.x >> 5) * gridDim.x)

// Tasks of one matrix: rows, or ROPE's pairs.
template <bool ROPE>
VLA_DEVICE int gemv_ntasks(const GemvParams& p) { return ROPE ? p.N >> 1 : p.N; }

// The output row n of task `task` and its weight rows (w2: DUAL's second matrix, or ROPE's partner
// row); false past the last task.
template <bool DUAL, bool ROPE>
VLA_DEVICE bool gemv_row(const GemvParams& p, int task, const RopeArgs& ra, int& n, const bf16_t*& w,
                         const bf16_t*& w2) {
    // ROPE: task t takes pair t % (hd/2) of head t / (hd/2); its second row is half a head on.
    const int half = ROPE ? ra.hd >> 1 : 0;
    if (task >= gemv_ntasks<ROPE>(p)) return false;
    n = ROPE ? (task / half) * ra.hd + task % half : task;
    w = p.W + (size_t)n * p.ldw;
    w2 = ROPE ? w + (size_t)half * p.ldw : DUAL ? p.W2 + (size_t)n * p.ldw : nullptr;
    return true;
}

// Pulls the first `lines` 128-byte lines of the warp's weight rows (16: the 2 KB its first loads
// read) into L2: the weights do not depend on the kernel or phase before, so this runs while that
// one finishes. (Prefetching whole rows in the stand-alone kernels overflowed L2 with the rows of
// every early block: decode ran 25 % slower on an H200. The chain's phases take `lines` from the
// host, VLA_CHAIN_PREFETCH, so the timing can sweep it.)
template <bool DUAL, bool ROPE>
VLA_DEVICE void gemv_prefetch(const GemvParams& p, int task, int lines = 16, RopeArgs ra = RopeArgs{nullptr, 0, 0}) {
    const int lane = threadIdx.x & 31;
    int n;
    const bf16_t *w, *w2;
    if (!gemv_row<DUAL, ROPE>(p, task, ra, n, w, w2)) return;
    for (int l = lane; l < lines && l * 64 < p.K; l += 32) {
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(w + l * 64));
        if (DUAL) asm volatile("prefetch.global.L2 [%0];\n" ::"l"(w2 + l * 64));
    }
}

// What a one-row chain task loads at its start instead of after its sums (gemv_body), so that
// the trips to L2 overlap the row's loads: a phase's tasks are about one a warp, and each trip
// after the sums was on the phase's path. The bits stay: the values are the same, used as before.
// (Loading the columns past the last multiple of 8 early too was no faster: run 26, H200.)
struct GemvEarly {
    float old;  // the residual output's value before (only this warp writes it in the phase)
    float2 cs;  // ROPE: row 0's (cos, sin), from a table nothing writes
};

// The end of a task: the columns past the last multiple of 8 one by one, then the sums across the
// warp and the epilogue (shared by gemv_body and the streamed chain's tasks). `e`: what the task
// loaded early (one row), or null.
template <int R, bool DUAL, bool NORM, bool ROPE>
VLA_DEVICE void gemv_finish(const GemvParams& p, int n, const bf16_t* w, const bf16_t* w2, const RopeArgs& ra,
                            float* acc, float* acc2, float* sq, const GemvEarly* e = nullptr) {
    const int lane = threadIdx.x & 31;
    const int half = ROPE ? ra.hd >> 1 : 0;
    const int K8 = p.K & ~7;
    for (int kk = K8 + lane; kk < p.K; kk += 32) {
        const float wf = bf16_to_f32(w[kk]);
        const float wf2 = DUAL ? bf16_to_f32(w2[kk]) : 0.0f;
#pragma unroll
        for (int r = 0; r < R; ++r) {
            if (r < p.rows) {
                float xv = p.X[(size_t)r * p.ldx + kk];
                if (NORM) {
                    sq[r] = fmaf(xv, xv, sq[r]);
                    xv *= p.NW[kk];
                }
                acc[r] = fmaf(wf, xv, acc[r]);
                if (DUAL) acc2[r] = fmaf(wf2, xv, acc2[r]);
            }
        }
    }
#pragma unroll
    for (int r = 0; r < R; ++r) {
        if (r < p.rows) {
            // The norm's scale as rms_norm computes it, applied to the finished dot products.
            const float inv = NORM ? 1.0f / sqrtf(warp_sum(sq[r]) / (float)p.K + p.eps) : 1.0f;
            const float s = warp_sum(acc[r]) * inv;
            const float s2 = DUAL ? warp_sum(acc2[r]) * inv : 0.0f;
            if (lane == 0) {
                float* y = p.Y + (size_t)r * p.ldy + n;
                if (ROPE) {
                    // Explicitly rounded, as `rope` and the CPU reference rotate: the same bits.
                    const float2 cs = e ? e->cs : ra.cs[(size_t)(ra.pos0 + r) * half + (n % ra.hd)];
                    y[0] = __fsub_rn(__fmul_rn(s, cs.x), __fmul_rn(s2, cs.y));
                    y[half] = __fadd_rn(__fmul_rn(s2, cs.x), __fmul_rn(s, cs.y));
                } else if (DUAL) *y = silu(s) * s2;
                else if (e && p.ep.residual) *y = e->old + apply_epilogue(p.ep, s, n);  // store_out's sum
                else store_out(p.ep, y, apply_epilogue(p.ep, s, n));
            }
        }
    }
}

// CHAIN: a phase of the decode chain (x written earlier in the same launch, read coherently; the
// chain prefetches and waits itself). Else, with SELF, a kernel of its own, launched
// programmatically on Hopper: it prefetches, lets the next kernel start, then waits for x; without
// SELF, one task of a kernel that did that already.
template <int R, int U, bool DUAL, bool XVEC, bool NORM, bool REST_ROUND, bool ROPE = false, bool CHAIN = false,
          bool SELF = !CHAIN>
VLA_DEVICE void gemv_body(const GemvParams& p, int task, RopeArgs ra = RopeArgs{nullptr, 0, 0}) {
    static_assert(!ROPE || DUAL, "ROPE computes its pairs on the DUAL path");
    static_assert(!(CHAIN && SELF), "a chain phase does not wait on its own");
    const int lane = threadIdx.x & 31;
    int n;
    const bf16_t *w, *w2;
    if (SELF) {
        pdl_trigger();
        gemv_prefetch<DUAL, ROPE>(p, task, 16, ra);
        pdl_wait();
    }
    // The row again rather than kept from the prefetch: holding it across the wait took 8 more
    // registers in gemv_r1 and gemv_dual_r1_rn (an occupancy step each).
    if (!gemv_row<DUAL, ROPE>(p, task, ra, n, w, w2)) return;
    float acc[R], acc2[R], sq[R];
#pragma unroll
    for (int r = 0; r < R; ++r) acc[r] = acc2[r] = sq[r] = 0.0f;
    // A chain phase's task (one row) loads what its end needs now (GemvEarly): run 26 (H200, an
    // experiment) a width-70 % layer 50.1 → 48.9 µs. What wrote the residual output did so before
    // a barrier or before the launch.
    constexpr bool EARLY = CHAIN && R == 1;
    GemvEarly early{};
    if (EARLY && lane == 0) {
        if (!DUAL && !ROPE && p.ep.residual) early.old = p.Y[n];
        if (ROPE) early.cs = ra.cs[(size_t)ra.pos0 * (ra.hd >> 1) + (n % ra.hd)];
    }

    // Full rounds of U chunks, then the rest of the row (fewer than U chunks): with REST_ROUND as
    // one predicated round, so a pruned K (o and down) costs at most one more round, not one per
    // leftover chunk; else chunk by chunk. The products of the hidden state (q|k|v, gate|up) have
    // K = hidden, a multiple of 1024 in every LLaMA, and keep the predicated round's registers
    // (an occupancy step) out.
    const int K8 = p.K & ~7;
    int k = lane * 8;
    for (; k + (U - 1) * 256 < K8; k += U * 256) gemv_round<R, U, DUAL, XVEC, NORM, CHAIN>(p, w, w2, k, U, acc, acc2, sq);
    if (!REST_ROUND) {
        for (; k < K8; k += 256) gemv_round<R, 1, DUAL, XVEC, NORM, CHAIN>(p, w, w2, k, 1, acc, acc2, sq);
    } else if (k < K8) {
        gemv_round<R, U, DUAL, XVEC, NORM, CHAIN>(p, w, w2, k, (K8 - k + 255) / 256, acc, acc2, sq);
    }
    gemv_finish<R, DUAL, NORM, ROPE>(p, n, w, w2, ra, acc, acc2, sq, EARLY ? &early : nullptr);
}

#define VLA_GEMV(name, R, U, DUAL, XVEC, NORM)                                 \
    extern "C" __global__ void __launch_bounds__(256) name(GemvParams p) { \
        gemv_body<R, U, DUAL, XVEC, NORM, !DUAL>(p, gemv_task0(false));            \
    }

VLA_GEMV(gemv_r1, 1, 4, false, true, false)
VLA_GEMV(gemv_r1_u8, 1, 8, false, true, false)
VLA_GEMV(gemv_r8, 8, 4, false, true, false)
VLA_GEMV(gemv_r1_xs, 1, 4, false, false, false)
VLA_GEMV(gemv_r8_xs, 8, 4, false, false, false)
VLA_GEMV(gemv_dual_r1, 1, 4, true, true, false)
VLA_GEMV(gemv_dual_r8, 8, 4, true, true, false)
VLA_GEMV(gemv_dual_r8_xs, 8, 4, true, false, false)
VLA_GEMV(gemv_dual_r1_rn, 1, 4, true, true, true)
VLA_GEMV(gemv_dual_r8_rn, 8, 4, true, true, true)

// Three products of one input in one launch (decode's q, k, v): the tasks are the matrices' in
// order, `tasks[i]` each, so the tail of one overlaps the start of the next. Matrices with bit i of
// `rope` set (q and k) are heads of `hd` rows rotated at positions pos0 + r. The grid may hold
// fewer warps than tasks (balanced: a whole number of blocks per multiprocessor); then each warp
// loops over its tasks (`gemv_tasks`).
struct Gemv3Params {
    GemvParams m[3];
    const float2* cs;  // rope: the (cos, sin) table
    int tasks[3];
    int rope, hd, pos0;
    int balanced;  // the balanced task order
    int pad;
};

// Task t of a gemv3 launch (or chain phase) -> its matrix i and its task within that matrix.
VLA_DEVICE int gemv3_matrix(const Gemv3Params& p, int& t) {
    int i = 0;
    while (i < 2 && t >= p.tasks[i]) {
        t -= p.tasks[i];
        ++i;
    }
    return i;
}

VLA_DEVICE int gemv3_ntasks(const Gemv3Params& p) { return p.tasks[0] + p.tasks[1] + p.tasks[2]; }

// One task (the kernel or the chain has waited for x already).
template <int R, int U, bool NORM, bool CHAIN>
VLA_DEVICE void gemv3_task(const Gemv3Params& p, int t) {
    const int i = gemv3_matrix(p, t);
    // Rotated matrices take 4 chunks in flight whatever U is: they stream two rows per warp.
    if ((p.rope >> i) & 1)
        gemv_body<R, 4, true, true, NORM, false, true, CHAIN, false>(p.m[i], t, RopeArgs{p.cs, p.hd, p.pos0});
    else gemv_body<R, U, false, true, NORM, false, false, CHAIN, false>(p.m[i], t);
}

VLA_DEVICE void gemv3_prefetch(const Gemv3Params& p, int t, int lines) {
    if (t >= gemv3_ntasks(p)) return;
    const int i = gemv3_matrix(p, t);
    if ((p.rope >> i) & 1) gemv_prefetch<true, true>(p.m[i], t, lines, RopeArgs{p.cs, p.hd, p.pos0});
    else gemv_prefetch<false, false>(p.m[i], t, lines);
}

// A kernel of its own (launched programmatically on Hopper): prefetch the first task's rows, let
// the next kernel start, wait for x, then every task of this warp.
template <int R, int U, bool NORM>
VLA_DEVICE void gemv3_body(const Gemv3Params& p) {
    pdl_trigger();
    gemv3_prefetch(p, gemv_task0(p.balanced), 16);
    pdl_wait();
    gemv_tasks(t, gemv3_ntasks(p), p.balanced) gemv3_task<R, U, NORM, false>(p, t);
}

#define VLA_GEMV3(name, R, U, NORM) \
    extern "C" __global__ void __launch_bounds__(256) name(Gemv3Params p) { gemv3_body<R, U, NORM>(p); }
VLA_GEMV3(gemv3_r1, 1, 4, false)
VLA_GEMV3(gemv3_r1_u8, 1, 8, false)
VLA_GEMV3(gemv3_r8, 8, 4, false)
VLA_GEMV3(gemv3_r1_rn, 1, 4, true)
VLA_GEMV3(gemv3_r1_rn_u8, 1, 8, true)
VLA_GEMV3(gemv3_r8_rn, 8, 4, true)

// ---- The decode chain: a layer's products after its attention in one launch ----
// o (+ residual into h), then RMSNorm + gate|up + SiLU·mul, then down (+ residual into h), for one
// row. Between separate launches each product pays a ramp and a tail, which a narrow pruned
// layer's short products cannot hide (run 10, H100: a width-70 % layer's four products at 69 % of
// copy bandwidth, against 103 % for the 131 MB lm_head). Here a grid barrier stands in for two of
// the kernel boundaries, and before each barrier every block pulls the first loads of its share
// of the next product into L2, so memory stays busy while the slowest block finishes. The phases
// are the stand-alone kernels' bodies (gemv_r1, gemv_dual_r1_rn, gemv_r1), so the bits are theirs.
// Each block's warps take the phase's tasks in either order (`gemv_task0`); the whole grid must be
// resident at once (the host sizes it by the occupancy and launches it cooperatively where it can).
struct ChainParams {
    GemvParams m[3];  // o, gate|up (W2 = up, NW = the post-attention norm), down
    unsigned* bar;    // the grid barrier's word (common.cuh)
    int pf_lines;     // 128-byte lines of each next row pulled into L2 before a barrier
    int balanced;     // the balanced task order (gemv_task0)
    int pf0_lines;    // the same for the o rows, pulled in while the attention still runs
    int pf_mlp_lines; // the same for each warp's first gate|up rows (both matrices), at the start
    int pf_down_lines;  // the same for each warp's first down row, at the start
    int pf_qkv_lines;   // the same for each warp's first row of the next layer's q|k|v (QKV chains)
};

// The chain with the next layer's RMSNorm + q|k|v + RoPE (gemv3_r1_rn's body) as a fourth phase,
// on the h the down product has just written: one kernel boundary fewer per layer.
struct ChainQkvParams {
    ChainParams c;
    Gemv3Params qkv;
};

// The chain with the layer's decode attention as a first phase (attention_decode.cuh's task, head
// dim 128, in 8 warps of 4 keys a round, which fits the chain's 64 registers): (head, split)
// tasks over the grid, each head merged by its last split, then a grid barrier that makes O whole
// before o reads it. One launch fewer a layer; o's rows are prefetched during the attention.
struct ChainAttnParams {
    ChainParams c;
    AttnParams att;
};

// Both: the attention, o, gate|up, down, then the next layer's q|k|v: a whole decode layer (and
// the next one's first product) in one launch.
struct ChainQkvAttnParams {
    ChainParams c;
    Gemv3Params qkv;
    AttnParams att;
};

// AG: the groups of 8 warps a block that each run their own (head, split) tasks of the attention
// phase (1, or the wide chain's 4): the same bits either way. WIDE: the wide chain, always in the
// balanced order, known here at compile time (run 26, an experiment on an H100: a width-70 %
// layer 0.5 µs faster than with the order read from the parameters).
template <bool QKV, bool ATT = false, int AG = 1, bool WIDE = false>
VLA_DEVICE void gemv_chain_body(const ChainParams& p, const Gemv3Params* qkv, const AttnParams* att = nullptr) {
    const bool bal = WIDE || p.balanced;
    const int t0 = gemv_task0(bal);
    // The attention before reads little but its cache, so memory has room for more of o here than
    // before a barrier, where the prefetch competes with the slowest blocks' loads.
    gemv_prefetch<false, false>(p.m[0], t0, p.pf0_lines);
    // Memory is mostly idle through the attention and the o phase (about 13 µs of a width-70 %
    // layer for 4.5 µs of bytes): each warp's later rows start in L2 too. A warp takes its row
    // in rounds, each a trip to memory, so the first lines of every row (each warp's first
    // rounds) shorten every warp's path, where whole rows for some warps shorten only theirs.
    gemv_prefetch<true, false>(p.m[1], t0, p.pf_mlp_lines);
    gemv_prefetch<false, false>(p.m[2], t0, p.pf_down_lines);
    if constexpr (QKV) gemv3_prefetch(*qkv, t0, p.pf_qkv_lines);
    pdl_wait();  // the attention output (ATT: its inputs) comes from the kernel before
    VLA_STAMP(1);
    if constexpr (ATT) {
        attn_decode_tasks<4, 8, 4, AG>(*att);
        grid_barrier(p.bar);
    }
    gemv_tasks(t, p.m[0].N, bal) gemv_body<1, 4, false, true, false, true, false, true>(p.m[0], t);
    gemv_prefetch<true, false>(p.m[1], t0, p.pf_lines);
    VLA_STAMP(2);
    grid_barrier(p.bar);
    VLA_STAMP(3);
    gemv_tasks(t, p.m[1].N, bal) gemv_body<1, 4, true, true, true, false, false, true>(p.m[1], t);
    gemv_prefetch<false, false>(p.m[2], t0, p.pf_lines);
    VLA_STAMP(4);
    grid_barrier(p.bar);
    // The next kernel (the attention) launches from here, not from the start: its pending launch
    // made the chain 0.3 µs slower a width-70 % layer (run 27, `kernels/experiments/decode_layer.cu`
    // on an H100: 57.45 against 57.11 µs; after the last barrier, 57.17). Its blocks land as this
    // grid's leave either way.
    pdl_trigger();
    VLA_STAMP(5);
    gemv_tasks(t, p.m[2].N, bal) gemv_body<1, 4, false, true, false, true, false, true>(p.m[2], t);
    if constexpr (QKV) {
        gemv3_prefetch(*qkv, t0, p.pf_lines);
        VLA_STAMP(6);
        grid_barrier(p.bar);
        VLA_STAMP(7);
        gemv_tasks(t, gemv3_ntasks(*qkv), bal) gemv3_task<1, 4, true, true>(*qkv, t);
    }
}

// At most 64 registers, so that 4 blocks fit a multiprocessor and a 4096-wide product's 512
// 8-warp blocks run in one round on 132 multiprocessors (unbounded, the union of the three
// phases takes 80, and 3 blocks: a second round for a quarter of them); sm_90 spills 12 bytes
// for it (NVRTC 13.0; the chain with the q|k|v phase: 16 to 24 bytes on every target).
extern "C" __global__ void __launch_bounds__(256, 4) gemv_chain_r1(ChainParams p) { gemv_chain_body<false>(p, nullptr); }
extern "C" __global__ void __launch_bounds__(256, 4) gemv_chain_qkv_r1(const __grid_constant__ ChainQkvParams p) {
    gemv_chain_body<true>(p.c, &p.qkv);
}
// The same in one 32-warp block a multiprocessor (`Switch::ChainWide`, always in the balanced
// order): a grid barrier of 132 blocks on an H100 instead of 528 (an experiment's barrier alone,
// `kernels/experiments/narrow_chain.cu`: 1.33 against 2.43 µs), and every multiprocessor holds
// exactly its share of each phase whatever the block scheduler does. A row's sum is its warp's,
// so the bits are the 8-warp chain's.
extern "C" __global__ void __launch_bounds__(1024, 1) gemv_chain_r1_w(ChainParams p) {
    gemv_chain_body<false, false, 1, true>(p, nullptr);
}
extern "C" __global__ void __launch_bounds__(1024, 1) gemv_chain_qkv_r1_w(const __grid_constant__ ChainQkvParams p) {
    gemv_chain_body<true, false, 1, true>(p.c, &p.qkv);
}
extern "C" __global__ void __launch_bounds__(256, 4) gemv_chain_attn_r1(const __grid_constant__ ChainAttnParams p) {
    gemv_chain_body<false, true>(p.c, nullptr, &p.att);
}
extern "C" __global__ void __launch_bounds__(256, 4) gemv_chain_qkv_attn_r1(const __grid_constant__ ChainQkvAttnParams p) {
    gemv_chain_body<true, true>(p.c, &p.qkv, &p.att);
}
// Both in the wide chain's blocks, whose four 8-warp groups each take their own attention tasks
// (run 25, call 5: the tasks on all 32 warps of a block made a width-70 % layer 9 µs slower).
extern "C" __global__ void __launch_bounds__(1024, 1) gemv_chain_attn_r1_w(const __grid_constant__ ChainAttnParams p) {
    gemv_chain_body<false, true, 4, true>(p.c, nullptr, &p.att);
}
extern "C" __global__ void __launch_bounds__(1024, 1) gemv_chain_qkv_attn_r1_w(const __grid_constant__ ChainQkvAttnParams p) {
    gemv_chain_body<true, true, 4, true>(p.c, &p.qkv, &p.att);
}

// ---- The streamed decode chain: the chain's phases with the weights read through shared memory ----
// Every lane copies the 16-byte weight chunks it will read into its own slots of shared memory
// (cp.async), D pieces ahead of their use, along its warp's whole sequence of tasks across the
// phases. The weights do not depend on the activations, so these copies run on through the grid
// barriers and, before pdl_wait, through the end of the kernel before: memory stays busy while
// the slowest block finishes a phase, which the L2 prefetch of gemv_chain_r1 only partly achieves
// (run 14, H100: a quarter of a width-70 % chain's stalls at its barriers). A piece is 2 KB of a
// task's rows: 1024 columns of a one-row task, 512 of each row of a two-row task (gate|up, a RoPE
// pair). A lane reads its chunks in the order gemv_body reads them, so the sums, and the bits, are
// the chain's. A lane reads only the slots it filled, so waiting on its own copies
// (cp.async.wait_group) orders everything: no barrier inside a warp or block.
// Off by default (VLA_CHAIN_RING): run 15 (H100) timed it slower than gemv_chain_r1 on every row.
// With one or two blocks a multiprocessor it has too few warps to issue its ~200 instructions per
// 2-KB piece at the memory's rate (1.66 TB/s at depth 8); a consumer on tensor cores would need
// far fewer.
constexpr int RING_PIECE_BYTES = 2048;  // one slot of a warp: 4 chunks × 32 lanes × 16 bytes

// The weight rows of task t of phase ph (0: o, 1: gate|up, 2: down, 3: the next q|k|v) and their
// whole 8-column chunks; false past the phase's last task.
VLA_DEVICE bool ring_rows(const ChainParams& p, const Gemv3Params* qkv, int ph, int t, const bf16_t*& w,
                          const bf16_t*& w2, int& k8) {
    if (ph < 3) {
        const GemvParams& m = p.m[ph];
        if (t >= m.N) return false;
        w = m.W + (size_t)t * m.ldw;
        w2 = ph == 1 ? m.W2 + (size_t)t * m.ldw : nullptr;
        k8 = m.K & ~7;
        return true;
    }
    if (t >= gemv3_ntasks(*qkv)) return false;
    const int i = gemv3_matrix(*qkv, t);
    const GemvParams& m = qkv->m[i];
    k8 = m.K & ~7;
    w2 = nullptr;
    if ((qkv->rope >> i) & 1) {
        int n;
        gemv_row<true, true>(m, t, RopeArgs{qkv->cs, qkv->hd, qkv->pos0}, n, w, w2);
    } else {
        w = m.W + (size_t)t * m.ldw;
    }
    return true;
}

VLA_DEVICE int ring_pieces(bool two, int k8) { return two ? (k8 + 511) >> 9 : (k8 + 1023) >> 10; }

// A lane's ring: the consumer's next slot, and the producer's cursor (phase, task, piece) with
// the rows of the task it is at. The producer always fills the slot the consumer has just read.
struct Ring {
    u32 base;  // this lane's chunk 0 of slot 0
    int slot;
    int ph, t, pc, np, k8;
    const bf16_t *w, *w2;
    int t0, stride, nph;
};

// A ring (Ring or MmaRing) at the start of a warp's tasks: from task t0 in steps of `warps` × the
// grid, over `nph` phases; its slots are the warp's D pieces of `smem`, a lane's 16 bytes each.
template <class R>
VLA_DEVICE void ring_start(R& r, int t0, int warps, int nph, u32 smem, int D) {
    r.t0 = t0;
    r.stride = warps * gridDim.x;
    r.nph = nph;
    r.base = smem + (threadIdx.x >> 5) * D * RING_PIECE_BYTES + (threadIdx.x & 31) * 16;
    r.slot = 0;
    r.ph = 0;
    r.t = t0;
    r.pc = 0;
}

// Moves the producer's cursor to the first task at or after (ph, t) that has a piece.
VLA_DEVICE void ring_seek(Ring& r, const ChainParams& p, const Gemv3Params* qkv) {
    while (r.ph < r.nph) {
        if (!ring_rows(p, qkv, r.ph, r.t, r.w, r.w2, r.k8)) {
            ++r.ph;
            r.t = r.t0;
            continue;
        }
        r.np = ring_pieces(r.w2 != nullptr, r.k8);
        if (r.np > 0) return;
        r.t += r.stride;
    }
}

// Copies the producer's next piece into `slot` (nothing past the last one) as one commit group.
VLA_DEVICE void ring_issue(Ring& r, const ChainParams& p, const Gemv3Params* qkv, int slot) {
    if (r.ph < r.nph) {
        const int lane = threadIdx.x & 31;
        const u32 dst = r.base + slot * RING_PIECE_BYTES;
        if (r.w2) {
#pragma unroll
            for (int u = 0; u < 2; ++u) {
                const int k = r.pc * 512 + lane * 8 + u * 256;
                if (k < r.k8) {
                    cp_async16_u32(dst + u * 512, r.w + k, 16);
                    cp_async16_u32(dst + (2 + u) * 512, r.w2 + k, 16);
                }
            }
        } else {
#pragma unroll
            for (int u = 0; u < 4; ++u) {
                const int k = r.pc * 1024 + lane * 8 + u * 256;
                if (k < r.k8) cp_async16_u32(dst + u * 512, r.w + k, 16);
            }
        }
        if (++r.pc == r.np) {
            r.pc = 0;
            r.t += r.stride;
            ring_seek(r, p, qkv);
        }
    }
    cp_async_commit();
}

VLA_DEVICE uint4 lds16(u32 a) {
    uint4 v;
    asm volatile("ld.shared.v4.u32 {%0,%1,%2,%3}, [%4];\n" : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w) : "r"(a));
    return v;
}

// One task of a phase from the ring: a row (o, down, v) or two (gate|up: TWO; a RoPE pair: TWO and
// ROPE), the sums in gemv_body's order, then its tail and epilogue.
template <int D, bool TWO, bool NORM, bool ROPE>
VLA_DEVICE void ring_task(Ring& r, const ChainParams& cp, const Gemv3Params* qkv, const GemvParams& p, int task,
                          RopeArgs ra = RopeArgs{nullptr, 0, 0}) {
    const int lane = threadIdx.x & 31;
    int n;
    const bf16_t *w, *w2;
    if (!gemv_row<TWO && !ROPE, ROPE>(p, task, ra, n, w, w2)) return;
    float acc = 0.0f, acc2 = 0.0f, sq = 0.0f;
    const int k8 = p.K & ~7, np = ring_pieces(TWO, k8);
    for (int pc = 0; pc < np; ++pc) {
        // The D groups in flight are this piece and the D - 1 after it.
        asm volatile("cp.async.wait_group %0;\n" ::"n"(D - 1) : "memory");
        const u32 src = r.base + r.slot * RING_PIECE_BYTES;
#pragma unroll
        for (int u = 0; u < (TWO ? 2 : 4); ++u) {
            const int k = pc * (TWO ? 512 : 1024) + lane * 8 + u * 256;
            if (k < k8) {
                float xv[8];
                load_x8<true, true>(p.X + k, xv);
                norm_x8<NORM>(p.NW + k, xv, sq);
                acc += dot8(lds16(src + u * 512), xv);
                if (TWO) acc2 += dot8(lds16(src + (2 + u) * 512), xv);
            }
        }
        ring_issue(r, cp, qkv, r.slot);
        r.slot = r.slot + 1 == D ? 0 : r.slot + 1;
    }
    gemv_finish<1, TWO, NORM, ROPE>(p, n, w, w2, ra, &acc, &acc2, &sq);
}

// The chain (QKV: with the next layer's q|k|v) with its weights streamed: the ring of each lane
// starts filling before pdl_wait, while the attention before still runs.
template <int D, bool QKV>
VLA_DEVICE void gemv_ring_body(const ChainParams& p, const Gemv3Params* qkv) {
    extern __shared__ __align__(16) unsigned char ring_smem[];
    const bool bal = p.balanced;
    Ring r;
    ring_start(r, gemv_task0(bal), 8, QKV ? 4 : 3, smem_u32(ring_smem), D);
    ring_seek(r, p, qkv);
    pdl_trigger();
#pragma unroll
    for (int s = 0; s < D; ++s) ring_issue(r, p, qkv, s);
    pdl_wait();  // the attention output comes from the kernel before
    gemv_tasks(t, p.m[0].N, bal) ring_task<D, false, false, false>(r, p, qkv, p.m[0], t);
    grid_barrier(p.bar);
    gemv_tasks(t, p.m[1].N, bal) ring_task<D, true, true, false>(r, p, qkv, p.m[1], t);
    grid_barrier(p.bar);
    gemv_tasks(t, p.m[2].N, bal) ring_task<D, false, false, false>(r, p, qkv, p.m[2], t);
    if constexpr (QKV) {
        grid_barrier(p.bar);
        gemv_tasks(t, gemv3_ntasks(*qkv), bal) {
            int tt = t;
            const int i = gemv3_matrix(*qkv, tt);
            if ((qkv->rope >> i) & 1)
                ring_task<D, true, true, true>(r, p, qkv, qkv->m[i], tt, RopeArgs{qkv->cs, qkv->hd, qkv->pos0});
            else ring_task<D, false, true, false>(r, p, qkv, qkv->m[i], tt);
        }
    }
    cp_async_wait<0>();  // the empty groups past the last piece
}

// Shared memory: 8 warps × D slots of 2 KB (D = 4: 64 KB, two blocks a multiprocessor; D = 8:
// 128 KB, one). Layout: [warp][slot][chunk u][lane] × 16 bytes, so a warp's 16-byte reads of one
// chunk are conflict-free.
extern "C" __global__ void __launch_bounds__(256, 2) gemv_ring_r1_d4(ChainParams p) { gemv_ring_body<4, false>(p, nullptr); }
extern "C" __global__ void __launch_bounds__(256, 2) gemv_ring_qkv_r1_d4(const __grid_constant__ ChainQkvParams p) {
    gemv_ring_body<4, true>(p.c, &p.qkv);
}
extern "C" __global__ void __launch_bounds__(256, 1) gemv_ring_r1_d8(ChainParams p) { gemv_ring_body<8, false>(p, nullptr); }
extern "C" __global__ void __launch_bounds__(256, 1) gemv_ring_qkv_r1_d8(const __grid_constant__ ChainQkvParams p) {
    gemv_ring_body<8, true>(p.c, &p.qkv);
}

// ---- The decode chain on tensor cores: the ring's weights consumed by mma.sync ----
// The ring above streams the weights with few warps, but its FMA consumer issues ~200
// instructions per 2-KB piece, more than 9 warps a multiprocessor can issue at the memory's rate
// (run 15). Here a warp's task is 8 weight rows, the B operand of mma.m16n8k16 (n = the row), and
// x, staged once per phase in shared memory as bf16, is the A operand broadcast to all 16 of its
// rows; so a 16-byte chunk of a row feeds two MMAs. The sum over k is the MMA's, in f32; x is
// rounded to bf16 as the prefill's products round their activations, so the bits are not the
// f32-x chain's: its own CPU comparison checks it.
// Off by default (VLA_CHAIN_MMA): run 16 (H100) timed it slower than gemv_chain_r1 at every depth
// (a width-70 % layer 67.7 µs against 63.7). Nsight Compute: ~150 instructions per piece (the
// copies' addressing, not the MMAs), and phases too coarse for the grid: 8-row tasks leave half of
// a block's warps idle in o and down, and gate|up's 826 tasks give some multiprocessors 12 % more.
// Fragments: lane (g, t) = (lane / 4, lane % 4) copies 16 bytes of row g at column 8t of each
// 32-column step, which make b0 b1 of one MMA (columns 8t .. 8t+3) and of the next (8t+4 .. 8t+7),
// and reads x at the same columns for a0..a3 (rows g and g + 8 alike). The MMA sums over k in any
// order, so that permutation of k (logical 2t, 2t+1, 2t+8, 2t+9 -> 8t .. 8t+3) is the same in A and
// B, and C's column 2t, 2t+1 (in every row) are rows 2t, 2t+1 of the task.
// Tasks: 8 rows (o, down, v); 4 channels of gate|up (rows gate c, up c interleaved, so that lane t
// gets c's gate and up); 4 RoPE pairs (rows n, n + hd/2). Always in the balanced order, since a
// phase has a quarter of the tasks of the one-row chain (consecutive, they would fill a quarter of
// the blocks).
constexpr int MMA_PIECE_K = 128;      // columns of a piece: 8 rows × 128 × 2 bytes = 2 KB
constexpr int MMA_XS_MAX_K = 16384;   // x staged as bf16: 32 KB after the ring (the host checks K)

// Kinds of task: 0 eight rows, 1 four gate|up channels, 2 four RoPE pairs.
VLA_DEVICE int mma_ntasks(const GemvParams& m, int kind) {
    return kind == 0 ? (m.N + 7) >> 3 : kind == 1 ? (m.N + 3) >> 2 : ((m.N >> 1) + 3) >> 2;
}

struct MmaTask {
    const GemvParams* m;
    int kind, tt;  // the kind and the task within matrix m
};

// Task t of phase ph (0: o, 1: gate|up, 2: down, 3: the next q|k|v); false past the last one.
VLA_DEVICE bool mma_task(const ChainParams& p, const Gemv3Params* qkv, int ph, int t, MmaTask& r) {
    if (ph < 3) {
        r = MmaTask{&p.m[ph], ph == 1 ? 1 : 0, t};
        return t < mma_ntasks(p.m[ph], r.kind);
    }
#pragma unroll
    for (int i = 0; i < 3; ++i) {
        const int kind = ((qkv->rope >> i) & 1) ? 2 : 0, n = mma_ntasks(qkv->m[i], kind);
        if (t < n) {
            r = MmaTask{&qkv->m[i], kind, t};
            return true;
        }
        t -= n;
    }
    return false;
}

// Weight row j (0..7) of a task, or null past the matrix's rows (then its copies zero-fill).
VLA_DEVICE const bf16_t* mma_row(const MmaTask& k, int j, int hd) {
    const GemvParams& m = *k.m;
    if (k.kind == 0) {
        const int n = 8 * k.tt + j;
        return n < m.N ? m.W + (size_t)n * m.ldw : nullptr;
    }
    const int c = 4 * k.tt + (j >> 1);
    if (k.kind == 1) return c < m.N ? ((j & 1) ? m.W2 : m.W) + (size_t)c * m.ldw : nullptr;
    const int half = hd >> 1;
    if (c >= (m.N >> 1)) return nullptr;
    return m.W + (size_t)((c / half) * hd + c % half + (j & 1) * half) * m.ldw;
}

// A lane's ring (as Ring, for 8-row tasks): the consumer's next slot; the producer's cursor
// (phase, task, piece), the lane's row in that task (null: zeros) and a valid address to name
// when it copies nothing.
struct MmaRing {
    u32 base;
    int slot;
    int ph, t, pc, np, K;
    const bf16_t *w, *any;
    int t0, stride, nph, hd;
};

VLA_DEVICE void mma_seek(MmaRing& r, const ChainParams& p, const Gemv3Params* qkv) {
    while (r.ph < r.nph) {
        MmaTask tk;
        if (!mma_task(p, qkv, r.ph, r.t, tk)) {
            ++r.ph;
            r.t = r.t0;
            continue;
        }
        r.K = tk.m->K;
        r.np = (r.K + MMA_PIECE_K - 1) / MMA_PIECE_K;
        r.w = mma_row(tk, (threadIdx.x & 31) >> 2, r.hd);
        r.any = tk.m->W;
        if (r.np > 0) return;
        r.t += r.stride;
    }
}

// Copies the producer's next piece into `slot` as one commit group: per 32-column step u, 16
// bytes of the lane's row at column 8t, zeros past K (where x is zero too, but stale slots could
// hold anything).
VLA_DEVICE void mma_issue(MmaRing& r, const ChainParams& p, const Gemv3Params* qkv, int slot) {
    if (r.ph < r.nph) {
        const u32 dst = r.base + slot * RING_PIECE_BYTES;
#pragma unroll
        for (int u = 0; u < 4; ++u) {
            const int k = r.pc * MMA_PIECE_K + u * 32 + (threadIdx.x & 3) * 8;
            const int bytes = r.w && k < r.K ? min(16, 2 * (r.K - k)) : 0;
            cp_async16_u32(dst + u * 512, bytes ? r.w + k : r.any, bytes);
        }
        if (++r.pc == r.np) {
            r.pc = 0;
            r.t += r.stride;
            mma_seek(r, p, qkv);
        }
    }
    cp_async_commit();
}

// A phase's x into shared memory as bf16 (NORM: x ⊙ nw), zeros from K to the next piece boundary;
// returns NORM's 1 / rms(x) (else 1). Every thread of the block calls it; x is read coherently
// (other blocks wrote it before the barrier).
template <bool NORM>
VLA_DEVICE float mma_stage_x(const GemvParams& m, u32* xs, float* red) {
    const int K = m.K, kp = (K + MMA_PIECE_K - 1) / MMA_PIECE_K * MMA_PIECE_K;
    const bool vec = ((size_t)m.X & 15) == 0 && (!NORM || ((size_t)m.NW & 15) == 0);
    float sq = 0.0f;
#pragma unroll 4
    for (int k = 4 * threadIdx.x; k < kp; k += 4 * blockDim.x) {
        float v[4], g[4] = {1.0f, 1.0f, 1.0f, 1.0f};
        if (vec && k + 3 < K) {
            const float4 a = *reinterpret_cast<const float4*>(m.X + k);
            v[0] = a.x; v[1] = a.y; v[2] = a.z; v[3] = a.w;
            if (NORM) {
                const float4 b = *reinterpret_cast<const float4*>(m.NW + k);
                g[0] = b.x; g[1] = b.y; g[2] = b.z; g[3] = b.w;
            }
        } else {
#pragma unroll
            for (int e = 0; e < 4; ++e) {
                v[e] = k + e < K ? m.X[k + e] : 0.0f;
                if (NORM) g[e] = k + e < K ? m.NW[k + e] : 0.0f;
            }
        }
        if (NORM) {
#pragma unroll
            for (int e = 0; e < 4; ++e) {
                sq = fmaf(v[e], v[e], sq);
                v[e] *= g[e];
            }
        }
        xs[k >> 1] = pack_bf16x2(v[0], v[1]);
        xs[(k >> 1) + 1] = pack_bf16x2(v[2], v[3]);
    }
    const float inv = NORM ? 1.0f / sqrtf(block_sum(sq, red) / (float)K + m.eps) : 1.0f;
    __syncthreads();
    return inv;
}

// One task from the ring: two chains of MMAs (even and odd k of each chunk), then lanes 0..3
// store rows 2t and 2t + 1 through the task's epilogue (NORM's 1 / rms applied first, as the
// one-row chain applies it).
template <int D>
VLA_DEVICE void mma_run(MmaRing& r, const ChainParams& cp, const Gemv3Params* qkv, const MmaTask& tk, u32 xs,
                        float inv, const RopeArgs& ra) {
    const int lane = threadIdx.x & 31;
    const GemvParams& p = *tk.m;
    float c0[4] = {0.0f, 0.0f, 0.0f, 0.0f}, c1[4] = {0.0f, 0.0f, 0.0f, 0.0f};
    const int np = (p.K + MMA_PIECE_K - 1) / MMA_PIECE_K;
    const u32 xl = xs + (lane & 3) * 16;
    __syncwarp();  // the MMAs need the whole warp: the last task's epilogue ran on 4 lanes
    for (int pc = 0; pc < np; ++pc) {
        asm volatile("cp.async.wait_group %0;\n" ::"n"(D - 1) : "memory");
        const u32 src = r.base + r.slot * RING_PIECE_BYTES;
#pragma unroll
        for (int u = 0; u < 4; ++u) {
            const uint4 w = lds16(src + u * 512);
            const uint4 x = lds16(xl + 2 * (pc * MMA_PIECE_K + u * 32));
            const u32 a0[4] = {x.x, x.x, x.y, x.y}, a1[4] = {x.z, x.z, x.w, x.w};
            mma_bf16_16816(c0, a0, w.x, w.y);
            mma_bf16_16816(c1, a1, w.z, w.w);
        }
        mma_issue(r, cp, qkv, r.slot);
        r.slot = r.slot + 1 == D ? 0 : r.slot + 1;
    }
    if (lane >= 4) return;
    const float s0 = (c0[0] + c1[0]) * inv, s1 = (c0[1] + c1[1]) * inv;
    if (tk.kind == 0) {
        const int n = 8 * tk.tt + 2 * lane;
        if (n < p.N) store_out(p.ep, p.Y + n, apply_epilogue(p.ep, s0, n));
        if (n + 1 < p.N) store_out(p.ep, p.Y + n + 1, apply_epilogue(p.ep, s1, n + 1));
        return;
    }
    const int c = 4 * tk.tt + lane;
    if (tk.kind == 1) {
        if (c < p.N) p.Y[c] = silu(s0) * s1;
        return;
    }
    const int half = ra.hd >> 1;
    if (c >= (p.N >> 1)) return;
    const int n = (c / half) * ra.hd + c % half;
    // Rounded as `rope` and gemv_finish rotate.
    const float2 cs = ra.cs[(size_t)ra.pos0 * half + c % half];
    p.Y[n] = __fsub_rn(__fmul_rn(s0, cs.x), __fmul_rn(s1, cs.y));
    p.Y[n + half] = __fadd_rn(__fmul_rn(s1, cs.x), __fmul_rn(s0, cs.y));
}

template <int NW, int D, bool QKV>
VLA_DEVICE void gemv_mma_body(const ChainParams& p, const Gemv3Params* qkv) {
    extern __shared__ __align__(16) unsigned char ring_smem[];
    __shared__ float red[32];
    u32* xsp = reinterpret_cast<u32*>(ring_smem + NW * D * RING_PIECE_BYTES);
    const u32 xs = smem_u32(xsp);
    MmaRing r;
    ring_start(r, gemv_task0(true), NW, QKV ? 4 : 3, smem_u32(ring_smem), D);
    r.hd = QKV ? qkv->hd : 0;
    mma_seek(r, p, qkv);
    pdl_trigger();
#pragma unroll
    for (int s = 0; s < D; ++s) mma_issue(r, p, qkv, s);
    const RopeArgs none{nullptr, 0, 0};
    pdl_wait();  // the attention output comes from the kernel before
    float inv = mma_stage_x<false>(p.m[0], xsp, red);
    for (int t = r.t0; t < mma_ntasks(p.m[0], 0); t += r.stride) mma_run<D>(r, p, qkv, MmaTask{&p.m[0], 0, t}, xs, inv, none);
    grid_barrier(p.bar);
    inv = mma_stage_x<true>(p.m[1], xsp, red);
    for (int t = r.t0; t < mma_ntasks(p.m[1], 1); t += r.stride) mma_run<D>(r, p, qkv, MmaTask{&p.m[1], 1, t}, xs, inv, none);
    grid_barrier(p.bar);
    inv = mma_stage_x<false>(p.m[2], xsp, red);
    for (int t = r.t0; t < mma_ntasks(p.m[2], 0); t += r.stride) mma_run<D>(r, p, qkv, MmaTask{&p.m[2], 0, t}, xs, inv, none);
    if constexpr (QKV) {
        grid_barrier(p.bar);
        // One x for the three (the same h, the same norm).
        inv = mma_stage_x<true>(qkv->m[0], xsp, red);
        const RopeArgs ra{qkv->cs, qkv->hd, qkv->pos0};
        const int n = mma_ntasks(qkv->m[0], qkv->rope & 1 ? 2 : 0) + mma_ntasks(qkv->m[1], qkv->rope & 2 ? 2 : 0) +
                      mma_ntasks(qkv->m[2], qkv->rope & 4 ? 2 : 0);
        for (int t = r.t0; t < n; t += r.stride) {
            MmaTask tk;
            if (mma_task(p, qkv, 3, t, tk)) mma_run<D>(r, p, qkv, tk, xs, inv, ra);
        }
    }
    cp_async_wait<0>();
}

// Shared memory: the ring (NW warps × D × 2 KB), then x (32 KB): 8 warps at D = 4 is 96 KB (two
// blocks a multiprocessor), 8 at D = 8 and 4 at D = 16 are 160 KB (one). 4 warps at D = 16 keep
// 128 KB in flight in every phase, where 8 at D = 8 keep 64 KB in o and down (half of them idle);
// run 16 (H100) timed D = 16 slower still (a width-70 % layer 72.0 µs against 67.7 at D = 8).
extern "C" __global__ void __launch_bounds__(256, 2) gemv_mma_r1_d4(ChainParams p) { gemv_mma_body<8, 4, false>(p, nullptr); }
extern "C" __global__ void __launch_bounds__(256, 2) gemv_mma_qkv_r1_d4(const __grid_constant__ ChainQkvParams p) {
    gemv_mma_body<8, 4, true>(p.c, &p.qkv);
}
extern "C" __global__ void __launch_bounds__(256, 1) gemv_mma_r1_d8(ChainParams p) { gemv_mma_body<8, 8, false>(p, nullptr); }
extern "C" __global__ void __launch_bounds__(256, 1) gemv_mma_qkv_r1_d8(const __grid_constant__ ChainQkvParams p) {
    gemv_mma_body<8, 8, true>(p.c, &p.qkv);
}
extern "C" __global__ void __launch_bounds__(128, 1) gemv_mma_r1_d16(ChainParams p) { gemv_mma_body<4, 16, false>(p, nullptr); }
extern "C" __global__ void __launch_bounds__(128, 1) gemv_mma_qkv_r1_d16(const __grid_constant__ ChainQkvParams p) {
    gemv_mma_body<4, 16, true>(p.c, &p.qkv);
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(Gemv3Params) == 328, "Gemv3Params layout");
static_assert(sizeof(GemvParams) == 96, "GemvParams layout");
static_assert(sizeof(ChainParams) == 320, "ChainParams layout");
static_assert(sizeof(ChainQkvParams) == 648, "ChainQkvParams layout");
static_assert(sizeof(ChainAttnParams) == 464, "ChainAttnParams layout");
static_assert(sizeof(ChainQkvAttnParams) == 792, "ChainQkvAttnParams layout");
