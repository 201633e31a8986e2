// Hopper one-row GEMV for decode (appended to gemm.cu and gemm_sm90.cu: it reuses the tensor maps,
// the mbarrier ring and the epilogue): y[n] = sum_k x[k] W[n, k], bf16 W streamed by the Tensor
// Memory Accelerator into a ring of shared-memory stages and summed on tensor cores.
//
// Why: the per-lane GEMV (gemv.cu) spends about two instructions per weight, so it needs 32 warps a
// multiprocessor to keep memory busy, and a product of few rows pays a ramp and a tail of several
// µs (run 14's sweep, H100: 4096 × 4096 at 69 % of copy, 16384 × 4096 at 98 %). Here a box copy
// brings 8 rows × 64 columns (1 KB), and a warp reads it with two ldmatrix and four mma.sync: about
// 20 instructions per KB. The weights do not depend on the kernel before, so each warp issues its
// first stages before the programmatic wait: a launch's first bytes are in flight while the kernel
// before it finishes.
//
// The MMA: x is the A side (16 equal rows, rounded to bf16 as the prefill rounds activations), a
// box's 8 weight rows the B side (`ldmatrix` on the 128-byte swizzled layout the copy engine
// writes), so each mma.m16n8k16 sums 16 columns of 8 rows. Lanes 0–3 hold rows 2t, 2t + 1 of the
// tile at the end. Bits differ from the f32-x GEMV (bf16 x, the tensor cores' summation order).
//
// Work: tiles of 8 rows; block b takes tiles [b·T/G, (b+1)·T/G) (every block within one tile of
// the mean), in groups of up to CW tiles. A stage holds one group's boxes at one K step (KT = ⌈K /
// 64⌉ steps a group), and the K steps are split over the warps: warp w sums steps w, w + CW, ...
// of every tile of the group, in stages of its own (D / CW of the ring), which it also issues: it
// refills a stage as soon as it has read it. Run 18 timed two earlier forms. With one warp per
// tile walking K in step, a block had one stage in flight through its waits, loads and MMAs. With
// the K steps split but one producer thread for the block, a block still moved about 1 KB per
// 150–200 ns whatever its ring depth: one issuing thread was the bound. The warps' partial sums
// meet in shared memory, added in warp order, so the bits do not depend on timing.
// Rows past N and columns past K come in as zeros (the tensor map's extents), and x is staged with
// zeros up to KT · 64.
// DUAL: gate and up boxes of the same 8 channels, SiLU(gate)·up out. NORM: x is the raw residual
// row, staged as x ⊙ nw, and the sums are scaled by 1 / rms(x) (gemv.cu's NORM).
// The stage waits are the bounded ones of the cluster tiles (a protocol error traps after 4 s).

struct GemvTmaParams {
    TensorMap w;        // W [N][K] (DUAL: gate), boxes of 64 columns × 8 rows
    TensorMap w2;       // DUAL: up
    const float* X;     // x [K]
    float* Y;           // y [N]
    const float* NW;    // NORM: the RMSNorm weights [K]
    Epilogue ep;
    int N, K;
    float eps;
    int pad;
};

constexpr int GEMV_TMA_CW = 4;       // warps, each its own stages' producer and consumer
constexpr int GEMV_TMA_BOX = 1024;   // 8 rows × 64 bf16

// Dynamic shared memory (the host's `gemv_tma_smem` mirrors it): up to 1 KB to align the base,
// D stages, D barriers (8·D bytes), the norm's partial sums (16·CW), the warps' partial sums
// of a group, double-buffered (2 · CW · 32 floats, twice for gate|up), x as bf16 (2·64·KT), so a
// launch takes what its K needs.

// K steps of a group that warp w sums (w, w + CW, ... below kt_n).
VLA_DEVICE int gemv_tma_warp_steps(int kt_n, int w) { return kt_n > w ? (kt_n - 1 - w) / GEMV_TMA_CW + 1 : 0; }

// The x fragments of K step k, x[h][q] for its 16-column steps 2h + q: a = {x0, x0, x1, x1} of
// the MMA (16 equal rows). x is staged as bf16 pairs; xbase is the lane's pair at k = 2t.
VLA_DEVICE void gemv_tma_x_step(u32 xbase, int k, u32 (&xa)[2][2][2]) {
#pragma unroll
    for (int h = 0; h < 2; ++h)
#pragma unroll
        for (int q = 0; q < 2; ++q) {
            const u32 xk = xbase + (k * 64 + h * 32 + q * 16) * 2;
            asm volatile("ld.shared.u32 %0, [%1];\n" : "=r"(xa[h][q][0]) : "r"(xk));
            asm volatile("ld.shared.u32 %0, [%1];\n" : "=r"(xa[h][q][1]) : "r"(xk + 16));
        }
}

// Block b's 8-row tiles of an N-row product: [b·T/G, (b+1)·T/G), every block within one tile of
// the mean.
VLA_DEVICE void gemv_tma_range(int N, int& tb, int& te) {
    const int tiles = (N + 7) >> 3;
    tb = (int)((long long)blockIdx.x * tiles / gridDim.x);
    te = (int)((long long)(blockIdx.x + 1) * tiles / gridDim.x);
}

template <int D, bool DUAL, bool NORM>
VLA_DEVICE void gemv_tma_body(const GemvTmaParams& p, char* smem) {
    constexpr int CW = GEMV_TMA_CW, NB = DUAL ? 2 : 1, STAGE = CW * NB * GEMV_TMA_BOX, DW = D / CW;
    static_assert(D % CW == 0, "each warp owns D / CW stages of the ring");
    const int tid = threadIdx.x, warp = tid >> 5, lane = tid & 31;
    const int kt_n = (p.K + 63) >> 6;
    int tb, te;
    gemv_tma_range(p.N, tb, te);
    const int groups = (te - tb + CW - 1) / CW;
    // The swizzle is a function of address bits 4–9: stages start on 1024-byte boundaries.
    const u32 base = (smem_u32(smem) + 1023u) & ~1023u;
    const u32 full = base + D * STAGE;
    char* gen = smem + (base - smem_u32(smem));
    float* red = reinterpret_cast<float*>(gen + D * STAGE + 8 * D);
    float* part = reinterpret_cast<float*>(gen + D * STAGE + 8 * D + 16 * CW);
    u32* xs = reinterpret_cast<u32*>(gen + D * STAGE + 8 * D + 16 * CW + 2 * CW * 32 * NB * 4);

    if (tid == 0) {
#pragma unroll
        for (int s = 0; s < D; ++s) mbar_init(full + 8 * s, 1);
        asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
    }
    __syncthreads();
    pdl_trigger();

    // This warp's stage jj: group jj / nw, K step warp + (jj % nw) · CW, slot warp · DW + jj % DW.
    const int nw = gemv_tma_warp_steps(kt_n, warp), total = groups * nw;
    auto issue = [&](int jj) {
        const int gi = jj / nw, k = warp + (jj % nw) * CW;
        const int t0 = tb + gi * CW, nt = min(CW, te - t0);
        const int s = warp * DW + jj % DW;
        const u32 st = base + s * STAGE, bar = full + 8 * s;
        mbar_expect_tx(bar, nt * NB * GEMV_TMA_BOX);
        for (int q = 0; q < nt; ++q) {
            tma_load_2d(st + q * NB * GEMV_TMA_BOX, &p.w, k * 64, (t0 + q) * 8, bar);
            if (DUAL) tma_load_2d(st + (q * NB + 1) * GEMV_TMA_BOX, &p.w2, k * 64, (t0 + q) * 8, bar);
        }
    };
    // The weights are no kernel's output: the first stages go out before the programmatic wait.
    if (lane == 0)
        for (int jj = 0; jj < min(DW, total); ++jj) issue(jj);

    pdl_wait();  // x comes from the kernel before
    // x (NORM: x ⊙ nw) as bf16 pairs, zeros past K (K is even: the contract's multiple of 8).
    float sq = 0.0f;
    for (int k = 2 * tid; k < kt_n * 64; k += 2 * CW * 32) {
        float a = 0.0f, b = 0.0f;
        if (k < p.K) {
            a = p.X[k];
            b = p.X[k + 1];
            if (NORM) {
                sq = fmaf(a, a, sq);
                sq = fmaf(b, b, sq);
                a *= p.NW[k];
                b *= p.NW[k + 1];
            }
        }
        xs[k >> 1] = pack_bf16x2(a, b);
    }
    if (NORM) {
        sq = warp_sum(sq);
        if (lane == 0) red[warp] = sq;
    }
    asm volatile("bar.sync 1, %0;\n" ::"n"(CW * 32) : "memory");
    float inv = 1.0f;
    if (NORM) {
        float t = 0.0f;
#pragma unroll
        for (int w = 0; w < CW; ++w) t += red[w];  // the same order in every warp
        inv = 1.0f / sqrtf(t / (float)p.K + p.eps);
    }

    const int g = lane >> 2, t = lane & 3;
    const u32 xbase = smem_u32(xs) + 4 * t;  // lane's pair at k = 2t of each 16-column step
    // ldmatrix.x4 of chunks 4h .. 4h + 3 (lanes 8m .. 8m + 7 address chunk 4h + m of rows 0–7, at
    // chunk ^ row in the swizzle): b0, b1 of 16-column steps 2h and 2h + 1.
    const int r = lane & 7, m = lane >> 3;
    int j = 0;  // this warp's stages so far
    for (int gi = 0; gi < groups; ++gi) {
        const int t0 = tb + gi * CW, nt = min(CW, te - t0);
        float acc[CW][4] = {}, acc2[CW][4] = {};
        for (int k = warp; k < kt_n; k += CW, ++j) {
            const int s = warp * DW + j % DW;
            mbar_wait_cluster(full + 8 * s, (j / DW) & 1);
            // The step's x, shared by the group's tiles.
            u32 xa[2][2][2];
            gemv_tma_x_step(xbase, k, xa);
#pragma unroll
            for (int q = 0; q < CW; ++q) {
                if (q < nt) {
                    const u32 box = base + s * STAGE + q * NB * GEMV_TMA_BOX;
#pragma unroll
                    for (int h = 0; h < 2; ++h) {
                        const u32 off = r * 128 + (((4 * h + m) ^ r) << 4);
                        u32 b[4], b2[4];
                        asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                                     : "=r"(b[0]), "=r"(b[1]), "=r"(b[2]), "=r"(b[3])
                                     : "r"(box + off));
                        if (DUAL)
                            asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                                         : "=r"(b2[0]), "=r"(b2[1]), "=r"(b2[2]), "=r"(b2[3])
                                         : "r"(box + GEMV_TMA_BOX + off));
#pragma unroll
                        for (int c = 0; c < 2; ++c) {
                            const u32 a[4] = {xa[h][c][0], xa[h][c][0], xa[h][c][1], xa[h][c][1]};
                            mma_bf16_16816(acc[q], a, b[2 * c], b[2 * c + 1]);
                            if (DUAL) mma_bf16_16816(acc2[q], a, b2[2 * c], b2[2 * c + 1]);
                        }
                    }
                }
            }
            // Every lane has read the stage: the copy engine may overwrite it (the proxy fence
            // orders those reads before the bulk copy's writes).
            __syncwarp();
            if (lane == 0 && j + DW < total) {
                asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory");
                issue(j + DW);
            }
        }
        // Lanes 0–3 hold rows 2t, 2t + 1 of each tile; the warps' sums meet in the buffer of this
        // group's parity. Warp 0 reads it after the barrier and before the next one, so the group
        // after next may write it again.
        float* pb = part + (gi & 1) * CW * 32 * NB;
        if (g == 0) {
#pragma unroll
            for (int q = 0; q < CW; ++q)
#pragma unroll
                for (int e = 0; e < 2; ++e) {
                    pb[warp * 32 * NB + q * 8 + 2 * t + e] = acc[q][e];
                    if (DUAL) pb[warp * 32 * NB + 32 + q * 8 + 2 * t + e] = acc2[q][e];
                }
        }
        asm volatile("bar.sync 1, %0;\n" ::"n"(CW * 32) : "memory");
        if (warp == 0) {
            const int q = lane >> 3, n = (t0 + q) * 8 + (lane & 7);
            float sum = 0.0f, sum2 = 0.0f;
#pragma unroll
            for (int w = 0; w < CW; ++w) {
                sum += pb[w * 32 * NB + lane];
                if (DUAL) sum2 += pb[w * 32 * NB + 32 + lane];
            }
            if (q < nt && n < p.N) {
                if (DUAL) p.Y[n] = silu(sum * inv) * (sum2 * inv);
                else store_out(p.ep, p.Y + n, apply_epilogue(p.ep, sum * inv, n));
            }
        }
    }
}

#define VLA_GEMV_TMA(name, D, DUAL, NORM)                                                          \
    extern "C" __global__ void __launch_bounds__(GEMV_TMA_CW * 32, 1) name(const __grid_constant__ GemvTmaParams p) { \
        extern __shared__ __align__(1024) char smem[];                                            \
        gemv_tma_body<D, DUAL, NORM>(p, smem);                                                    \
    }
// Rings of 32 or 64 KB a block (`_k32`, `_k64`): stages of 4 KB (one matrix) or 8 KB (gate|up).
// With 32 KB and x at K = 4096, a block takes about 41 KB, so two blocks of the next launch fit a
// multiprocessor beside two of this one and fill their rings while it runs; with 64 KB the ring
// holds twice the bytes in flight. Which pays is for the timing (VLA_GEMV_TMA_RING).
VLA_GEMV_TMA(gemv_tma_r1_k32, 8, false, false)
VLA_GEMV_TMA(gemv_tma_r1_k64, 16, false, false)
VLA_GEMV_TMA(gemv_dual_tma_r1_k32, 4, true, false)
VLA_GEMV_TMA(gemv_dual_tma_r1_k64, 8, true, false)
VLA_GEMV_TMA(gemv_dual_tma_r1_rn_k32, 4, true, true)
VLA_GEMV_TMA(gemv_dual_tma_r1_rn_k64, 8, true, true)

// ---- The decode chain on the TMA GEMV: o, RMSNorm + gate|up, down in one persistent launch ----
// The phases of gemv.cu's decode chain (o + residual into h, the post-attention RMSNorm with
// gate|up and SiLU·mul, down + residual into h), each a TMA GEMV, with grid barriers between them.
// Why: a warp of the FMA chain loads only what it is about to sum, so memory idles at each grid
// barrier until the slowest block arrives, three times a layer (run 17: a quarter of a width-70 %
// chain's stalls at its barriers). Here each warp's list of stages runs on across the phases: the
// weights are no phase's output, so the refill after a warp's last stage of one phase already
// issues the next phase's first, and those land while the grid waits. Likewise the first stages
// (up to 64 KB a block, at 2 blocks a multiprocessor about 17 MB on 132: all of a narrow layer's o)
// go out before the programmatic wait, while the attention still runs. Only x waits for a barrier:
// it is staged after it through L2 (other blocks wrote it in this launch).
// Stages are 4 KB (4 boxes) in every phase. A group is up to 4 tiles of one matrix, or 2 of
// gate|up (a gate and an up box each); where a group has fewer boxes, a stage holds several of its
// K steps (a chunk), so a block with one or two tiles of a phase still keeps 4 KB a stage in
// flight, the stand-alone kernel's weak spot at few rows. Warp w sums chunks w, w + 4, ... of each
// group; the warps' partial sums meet in shared memory in warp order, as in gemv_tma_body, so the
// bits depend on the grid (each block's tiles) but not on timing.
// The `_attn` kernels run the layer's decode attention first (attention_decode.cuh's warp task,
// head dim 128): its (head, split) tasks spread over the grid, the last split of a head merges
// them (the tickets), and a grid barrier makes O whole before the o phase stages it as x. That is
// one launch fewer a layer, and o's first stages, issued at the start, land during the attention.
struct GemvTmaChainParams {
    GemvTmaParams m[3];  // o (residual), gate|up (w2: up; NW: the norm), down (residual)
    unsigned* bar;       // the grid barrier's word, as ChainParams.bar
    AttnParams att;      // `_attn` kernels: the attention, whose O is o's x
};

constexpr int TMA_CHAIN_STAGE = 4 * GEMV_TMA_BOX;

// Phase ph's matrices a tile (gate|up: 2).
VLA_DEVICE int tma_chain_nb(int ph) { return ph == 1 ? 2 : 1; }

// A group of a block's tiles in one phase: tiles t0 .. t0 + nt, na boxes a K step (nt · matrices),
// s K steps a stage, ch chunks of s steps.
struct TmaChainGroup {
    int t0, nt, na, s, ch;
};

// Groups of tiles tb .. te at nb matrices a tile (4 / nb tiles a group).
VLA_DEVICE int tma_chain_groups(int tb, int te, int nb) { return (te - tb + 4 / nb - 1) / (4 / nb); }

VLA_DEVICE TmaChainGroup tma_chain_group(const GemvTmaParams& m, int nb, int tb, int te, int gi) {
    TmaChainGroup g;
    g.t0 = tb + gi * (4 / nb);
    g.nt = min(4 / nb, te - g.t0);
    g.na = g.nt * nb;
    g.s = 4 / g.na;
    g.ch = (((m.K + 63) >> 6) + g.s - 1) / g.s;
    return g;
}

// A warp's producer cursor: the next stage it issues is chunk c of group gi of phase ph (ph = 3:
// none left). Every lane keeps it (the same values); lane 0 issues.
struct TmaChainCursor {
    int ph, gi, c, tb, te, groups;
    TmaChainGroup g;
};

VLA_DEVICE void tma_chain_phase(const GemvTmaChainParams& p, TmaChainCursor& c, int ph) {
    c.ph = ph;
    c.gi = 0;
    c.c = threadIdx.x >> 5;
    c.groups = 0;
    if (ph < 3) {
        gemv_tma_range(p.m[ph].N, c.tb, c.te);
        c.groups = tma_chain_groups(c.tb, c.te, tma_chain_nb(ph));
    }
}

// From group gi of the cursor's phase on, to the first group with a chunk for this warp (c), across
// phases; the group's shape is computed here, once a group.
VLA_DEVICE void tma_chain_seek(const GemvTmaChainParams& p, TmaChainCursor& c) {
    while (c.ph < 3) {
        if (c.gi >= c.groups) {
            tma_chain_phase(p, c, c.ph + 1);
            continue;
        }
        c.g = tma_chain_group(p.m[c.ph], tma_chain_nb(c.ph), c.tb, c.te, c.gi);
        if (c.c < c.g.ch) return;
        ++c.gi;
        c.c = threadIdx.x >> 5;
    }
}

// Lane 0: the cursor's stage into `st` (box (s, q, matrix) at (s·na + q·nb + matrix) KB), then the
// cursor moves on (every lane).
VLA_DEVICE void tma_chain_issue(const GemvTmaChainParams& p, TmaChainCursor& c, u32 st, u32 bar) {
    if ((threadIdx.x & 31) == 0) {
        const GemvTmaParams& m = p.m[c.ph];
        const int nb = tma_chain_nb(c.ph), k0 = c.c * c.g.s, ns = min(c.g.s, ((m.K + 63) >> 6) - k0);
        mbar_expect_tx(bar, ns * c.g.na * GEMV_TMA_BOX);
        for (int s = 0; s < ns; ++s)
            for (int q = 0; q < c.g.nt; ++q) {
                const u32 d = st + (s * c.g.na + q * nb) * GEMV_TMA_BOX;
                tma_load_2d(d, &m.w, (k0 + s) * 64, (c.g.t0 + q) * 8, bar);
                if (nb == 2) tma_load_2d(d + GEMV_TMA_BOX, &m.w2, (k0 + s) * 64, (c.g.t0 + q) * 8, bar);
            }
    }
    c.c += GEMV_TMA_CW;
    if (c.c >= c.g.ch) {
        ++c.gi;
        c.c = threadIdx.x >> 5;
        tma_chain_seek(p, c);
    }
}

// Shared memory of the chain (the host's `tma_chain_smem` mirrors it).
struct TmaChainSmem {
    u32 base, full;  // the ring's first stage (1024-aligned) and its barriers
    float *red, *part;
    u32* xs;
};

// One phase (ph: its matrices, DUAL for gate|up with NORM's scale): stage x, then every group of
// this block's tiles from the ring; j counts this warp's stages, gp the block's groups (the
// partial sums' buffer parity), both across phases.
template <int D, bool DUAL>
VLA_DEVICE void tma_chain_run(const GemvTmaChainParams& p, int ph, const TmaChainSmem& sm, TmaChainCursor& pc,
                              int& j, int& gp) {
    constexpr int CW = GEMV_TMA_CW, DW = D / CW, NB = DUAL ? 2 : 1;
    const GemvTmaParams& m = p.m[ph];
    const int tid = threadIdx.x, warp = tid >> 5, lane = tid & 31;
    const int kt = (m.K + 63) >> 6;
    // x (gate|up: x ⊙ nw) as bf16 pairs, zeros past K (the host checks that K is even and x and
    // nw 8-byte aligned). This is the one wait on the grid after a barrier (the weights are in
    // flight already), so each thread issues XB pairs' loads before it uses any: one trip to L2
    // for up to 4096 columns, not one per pair.
    constexpr int XB = 16;
    float sq = 0.0f;
    for (int k0 = 2 * tid; k0 < kt * 64; k0 += XB * 2 * CW * 32) {
        float2 v[XB], g[XB];
#pragma unroll
        for (int i = 0; i < XB; ++i) {
            const int k = k0 + i * 2 * CW * 32;
            v[i] = k < m.K ? __ldcg(reinterpret_cast<const float2*>(m.X + k)) : make_float2(0.0f, 0.0f);
            if (DUAL) g[i] = k < m.K ? __ldg(reinterpret_cast<const float2*>(m.NW + k)) : make_float2(0.0f, 0.0f);
        }
#pragma unroll
        for (int i = 0; i < XB; ++i) {
            const int k = k0 + i * 2 * CW * 32;
            if (k < kt * 64) {
                if (DUAL) {
                    sq = fmaf(v[i].x, v[i].x, sq);
                    sq = fmaf(v[i].y, v[i].y, sq);
                    v[i].x *= g[i].x;
                    v[i].y *= g[i].y;
                }
                sm.xs[k >> 1] = pack_bf16x2(v[i].x, v[i].y);
            }
        }
    }
    if (DUAL) {
        sq = warp_sum(sq);
        if (lane == 0) sm.red[warp] = sq;
    }
    asm volatile("bar.sync 1, %0;\n" ::"n"(CW * 32) : "memory");
    float inv = 1.0f;
    if (DUAL) {
        float t = 0.0f;
#pragma unroll
        for (int w = 0; w < CW; ++w) t += sm.red[w];  // the same order in every warp and block
        inv = 1.0f / sqrtf(t / (float)m.K + m.eps);
    }
    int tb, te;
    gemv_tma_range(m.N, tb, te);
    const int groups = tma_chain_groups(tb, te, NB);
    const int g8 = lane >> 2, t = lane & 3, r = lane & 7, mq = lane >> 3;
    const u32 xbase = smem_u32(sm.xs) + 4 * t;
    for (int gi = 0; gi < groups; ++gi, ++gp) {
        const TmaChainGroup g = tma_chain_group(m, NB, tb, te, gi);
        float acc[4][4] = {};
        for (int c = warp; c < g.ch; c += CW, ++j) {
            const int slot = warp * DW + j % DW;
            const u32 st = sm.base + slot * TMA_CHAIN_STAGE;
            mbar_wait_cluster(sm.full + 8 * slot, (j / DW) & 1);
            const int k0 = c * g.s, ns = min(g.s, kt - k0);
            for (int s = 0; s < ns; ++s) {
                const int k = k0 + s;
                u32 xa[2][2][2];
                gemv_tma_x_step(xbase, k, xa);
#pragma unroll
                for (int a = 0; a < 4; ++a) {
                    if (a < g.na) {
                        const u32 box = st + (s * g.na + a) * GEMV_TMA_BOX;
#pragma unroll
                        for (int h = 0; h < 2; ++h) {
                            u32 b[4];
                            asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                                         : "=r"(b[0]), "=r"(b[1]), "=r"(b[2]), "=r"(b[3])
                                         : "r"(box + r * 128 + (((4 * h + mq) ^ r) << 4)));
#pragma unroll
                            for (int cc = 0; cc < 2; ++cc) {
                                const u32 fa[4] = {xa[h][cc][0], xa[h][cc][0], xa[h][cc][1], xa[h][cc][1]};
                                mma_bf16_16816(acc[a], fa, b[2 * cc], b[2 * cc + 1]);
                            }
                        }
                    }
                }
            }
            // Every lane has read the stage: refill it with the warp's next one, which may be
            // the next phase's (the proxy fence orders the reads before the copy's writes).
            __syncwarp();
            if (pc.ph < 3) {
                if (lane == 0) asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory");
                tma_chain_issue(p, pc, st, sm.full + 8 * slot);
            }
        }
        // Lanes 0–3 hold rows 2t, 2t + 1 of each box column a (tile a / NB, matrix a % NB).
        float* pb = sm.part + (gp & 1) * CW * 32;
        if (g8 == 0) {
#pragma unroll
            for (int a = 0; a < 4; ++a) {
                pb[warp * 32 + a * 8 + 2 * t] = acc[a][0];
                pb[warp * 32 + a * 8 + 2 * t + 1] = acc[a][1];
            }
        }
        asm volatile("bar.sync 1, %0;\n" ::"n"(CW * 32) : "memory");
        if (warp == 0) {
            // Non-DUAL: lane = (tile q, row); DUAL: lanes 0–15 = (tile q, row), gate and up.
            const int q = lane >> 3, n = (g.t0 + q) * 8 + r;
            if (q < g.nt && n < m.N) {
                float sum = 0.0f, sum2 = 0.0f;
#pragma unroll
                for (int w = 0; w < CW; ++w) {
                    if (DUAL) {
                        sum += pb[w * 32 + (2 * q) * 8 + r];
                        sum2 += pb[w * 32 + (2 * q + 1) * 8 + r];
                    } else {
                        sum += pb[w * 32 + lane];
                    }
                }
                if (DUAL) m.Y[n] = silu(sum * inv) * (sum2 * inv);
                else store_out(m.ep, m.Y + n, apply_epilogue(m.ep, sum, n));
            }
        }
    }
}

template <int D, bool ATT>
VLA_DEVICE void gemv_tma_chain_body(const GemvTmaChainParams& p, char* smem) {
    constexpr int CW = GEMV_TMA_CW, DW = D / CW;
    static_assert(D % CW == 0, "each warp owns D / CW stages of the ring");
    const int tid = threadIdx.x, warp = tid >> 5;
    TmaChainSmem sm;
    sm.base = (smem_u32(smem) + 1023u) & ~1023u;
    sm.full = sm.base + D * TMA_CHAIN_STAGE;
    char* gen = smem + (sm.base - smem_u32(smem));
    sm.red = reinterpret_cast<float*>(gen + D * TMA_CHAIN_STAGE + 8 * D);
    sm.part = sm.red + 4 * CW;
    sm.xs = reinterpret_cast<u32*>(sm.part + 2 * CW * 32);
    if (tid == 0) {
#pragma unroll
        for (int s = 0; s < D; ++s) mbar_init(sm.full + 8 * s, 1);
        asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
    }
    __syncthreads();
    pdl_trigger();
    TmaChainCursor pc;
    tma_chain_phase(p, pc, 0);
    tma_chain_seek(p, pc);
    // The weights are no kernel's output: the first stages go out before the programmatic wait.
    for (int s = 0; s < DW && pc.ph < 3; ++s) {
        const int slot = warp * DW + s;
        tma_chain_issue(p, pc, sm.base + slot * TMA_CHAIN_STAGE, sm.full + 8 * slot);
    }
    pdl_wait();  // the attention's inputs (or its output) come from the kernel before
    if (ATT) {
        attn_decode_tasks<4, 4, 8>(p.att);
        grid_barrier(p.bar);
    }
    int j = 0, gp = 0;
    tma_chain_run<D, false>(p, 0, sm, pc, j, gp);
    grid_barrier(p.bar);
    tma_chain_run<D, true>(p, 1, sm, pc, j, gp);
    grid_barrier(p.bar);
    tma_chain_run<D, false>(p, 2, sm, pc, j, gp);
}

// Rings of 32 and 64 KB a block (8 and 16 stages of 4 KB), as the stand-alone kernels'.
#define VLA_GEMV_TMA_CHAIN(name, D, ATT)                                                           \
    extern "C" __global__ void __launch_bounds__(GEMV_TMA_CW * 32, 1) name(const __grid_constant__ GemvTmaChainParams p) { \
        extern __shared__ __align__(1024) char smem[];                                             \
        gemv_tma_chain_body<D, ATT>(p, smem);                                                      \
    }
VLA_GEMV_TMA_CHAIN(gemv_tma_chain_k32, 8, false)
VLA_GEMV_TMA_CHAIN(gemv_tma_chain_k64, 16, false)
VLA_GEMV_TMA_CHAIN(gemv_tma_chain_attn_k32, 8, true)
VLA_GEMV_TMA_CHAIN(gemv_tma_chain_attn_k64, 16, true)

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(GemvTmaParams) == 384, "GemvTmaParams layout");
static_assert(sizeof(GemvTmaChainParams) == 1408, "GemvTmaChainParams layout");
static_assert(3 * sizeof(GemvTmaParams) + sizeof(unsigned*) == 1160 && alignof(AttnParams) == 8, "GemvTmaChainParams layout: att at 1160");
