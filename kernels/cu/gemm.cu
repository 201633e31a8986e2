// Tensor-core GEMM for prefill and the vision towers: C[m, n] = sum_k A[m, k] * W[n, k].
// A: bf16 activations [M][lda] (the host converts the f32 activations once per product with
// `to_bf16`, which is also where the reference rounds activations to bf16); W: bf16 weights
// [N][ldw]. Both row strides are multiples of 8 and zero padded past K, so every tile row is
// 16-byte aligned. mma.sync m16n8k16 bf16 -> f32 with ldmatrix fragments, 64-deep K tiles in a
// 3-stage cp.async pipeline, any M and N. Fused epilogue: bias, exact GELU, per-channel scale
// (LayerScale), residual add; or, in the DUAL variant, SiLU(x·Gᵀ) ⊙ (x·Uᵀ) for the LLaMA MLP. Split-K (gridDim.z > 1)
// writes raw partial sums to `partial` ([z][M][N]); `splitk_reduce` then sums and applies the epilogue.

struct GemmParams {
    const bf16_t* A;   // row m at A + m * lda
    const bf16_t* W;   // [N][ldw]
    const bf16_t* W2;  // DUAL: the up projection, same shape as W
    float* C;          // row m at C + m * ldc
    float* partial;    // split-K partial sums, or null
    Epilogue ep;
    int M, N, K, lda, ldw, ldc;
    int k_split;       // K range of one split (a multiple of 64, the K tile)
    int c_bf16;        // C holds bf16 rows of ldc (the next product's A operand, as to_bf16 leaves
                       // it: rounded alike, columns N .. ldc zero); no partials, no residual
};

// Whether gemm_store2 may write its pairs as one access: the destination's base and row stride
// keep every even column on an 8-byte (f32) or 4-byte (bf16) boundary.
VLA_DEVICE bool gemm_vec2(const GemmParams& p) {
    if (p.partial) return p.N % 2 == 0 && reinterpret_cast<u64>(p.partial) % 8 == 0;
    if (p.c_bf16) return p.ldc % 2 == 0 && reinterpret_cast<u64>(p.C) % 4 == 0;
    return p.ldc % 2 == 0 && reinterpret_cast<u64>(p.C) % 8 == 0;
}

// C's elements (row, col) and (row, col + 1), col even, from the accumulators a0, a1 (DUAL: the
// gate's, with b0, b1 the up's): the split-K partial, the fused epilogue into f32 (or added to the
// residual) or bf16 rows (whose padding columns N .. ldc get zeros), or SiLU(gate) ⊙ up. Where
// `vec` (gemm_vec2) and both columns lie inside N, one 8-byte (f32) or 4-byte (bf16) access each:
// element stores touched each 32-byte sector several times over (run 14's profiles).
template <bool DUAL>
VLA_DEVICE void gemm_store2(const GemmParams& p, bool vec, int row, int col, float a0, float a1, float b0, float b1) {
    auto value = [&](int e) {
        const float a = e ? a1 : a0;
        if constexpr (DUAL) return silu(a) * (e ? b1 : b0);
        else return p.partial ? a : apply_epilogue(p.ep, a, col + e);
    };
    if (vec && col + 2 <= p.N) {
        const float y0 = value(0), y1 = value(1);
        if (!DUAL && p.partial) {
            *reinterpret_cast<float2*>(p.partial + ((size_t)blockIdx.z * p.M + row) * p.N + col) = make_float2(y0, y1);
        } else if (p.c_bf16) {
            *reinterpret_cast<u32*>(reinterpret_cast<bf16_t*>(p.C) + (size_t)row * p.ldc + col) = pack_bf16x2(y0, y1);
        } else {
            float2* c = reinterpret_cast<float2*>(p.C + (size_t)row * p.ldc + col);
            if (!DUAL && p.ep.residual) {
                const float2 o = *c;
                *c = make_float2(o.x + y0, o.y + y1);
            } else {
                *c = make_float2(y0, y1);
            }
        }
        return;
    }
#pragma unroll
    for (int e = 0; e < 2; ++e) {
        const int cc = col + e;
        if (!DUAL && p.partial) {
            if (cc < p.N) p.partial[((size_t)blockIdx.z * p.M + row) * p.N + cc] = value(e);
        } else if (p.c_bf16) {
            // The tiles cover N rounded up to 8 columns, so they write the padding too.
            bf16_t* c = reinterpret_cast<bf16_t*>(p.C) + (size_t)row * p.ldc + cc;
            if (cc < p.N) *c = f32_to_bf16(value(e));
            else if (cc < p.ldc) *c = 0;
        } else if (cc < p.N) {
            if constexpr (DUAL) p.C[(size_t)row * p.ldc + cc] = value(e);
            else store_out(p.ep, p.C + (size_t)row * p.ldc + cc, value(e));
        }
    }
}

// Writes a thread's accumulators (the m16n8 fragment layout, which mma.sync and wgmma share):
// acc[i][j] covers rows row0 + i·rstep + g (+ 8) and the n-tile j of the thread's columns, which
// start at tile column `cb` (n0: the block's first output column). Fused epilogue, split-K partials
// or, in DUAL, SiLU(gate) ⊙ up from the interleaved 8-column groups.
template <int MI, int NI, bool DUAL>
VLA_DEVICE void gemm_store(const GemmParams& p, float (&acc)[MI][NI][4], int row0, int rstep, int n0, int cb) {
    const int lane = threadIdx.x & 31, g = lane >> 2, t = lane & 3;
    const bool vec = gemm_vec2(p);
#pragma unroll
    for (int i = 0; i < MI; ++i) {
#pragma unroll
        for (int h = 0; h < 2; ++h) {
            const int row = row0 + i * rstep + g + h * 8;
            if (row >= p.M) continue;
#pragma unroll
            for (int j = 0; j < NI; ++j) {
                const float* a = &acc[i][j][2 * h];
                if constexpr (DUAL) {
                    if (j & 1) continue;
                    const float* b = &acc[i][j + 1][2 * h];
                    gemm_store2<true>(p, vec, row, n0 + ((cb + j * 8) >> 4) * 8 + 2 * t, a[0], a[1], b[0], b[1]);
                } else {
                    gemm_store2<false>(p, vec, row, n0 + cb + j * 8 + 2 * t, a[0], a[1], 0.0f, 0.0f);
                }
            }
        }
    }
}

template <int BM, int BN, int WM, int WN, int STAGES, bool DUAL>
__device__ __forceinline__ void gemm_body(const GemmParams& p, char* smem) {
    constexpr int BK = 64;
    constexpr int SS = BK + 8;  // bf16 row stride of both tiles (144 B): conflict-free ldmatrix
    constexpr int WARPS_N = BN / WN;
    constexpr int THREADS = (BM / WM) * WARPS_N * 32;
    constexpr int MI = WM / 16, NI = WN / 8;
    // Each thread copies 16-byte chunks at one fixed k offset of the tile, in rows `ROWSTEP` apart:
    // its global addresses are one base pointer plus constants, so the copy loop has no division,
    // no per-chunk address arithmetic beyond an add, and no branches.
    constexpr int CPR = BK / 8;              // chunks per tile row
    constexpr int ROWSTEP = THREADS / CPR;   // rows between a thread's chunks
    constexpr int A_CHUNKS = BM / ROWSTEP, B_CHUNKS = BN / ROWSTEP;
    static_assert(NI % 2 == 0, "ldmatrix.x4 loads two n-tiles");
    static_assert(BM % ROWSTEP == 0 && BN % ROWSTEP == 0, "whole chunks per thread");
    static_assert(!DUAL || ROWSTEP % 16 == 0, "DUAL: a thread stays on gate or up rows");
    bf16_t* As = reinterpret_cast<bf16_t*>(smem);
    bf16_t* Bs = As + STAGES * BM * SS;

    const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
    const int wm = warp / WARPS_N, wn = warp % WARPS_N;
    const int m0 = blockIdx.y * BM;
    const int n0 = blockIdx.x * (DUAL ? BN / 2 : BN);
    const int kb = blockIdx.z * p.k_split;
    const int ke = min(p.K, kb + p.k_split);
    const int ktiles = ke > kb ? (ke - kb + BK - 1) / BK : 0;

    const int crow = tid / CPR, kc = (tid % CPR) * 8;
    // A: rows m0 + crow + i·ROWSTEP.
    const bf16_t* a_src = p.A + (size_t)min(m0 + crow, p.M - 1) * p.lda + kb + kc;
    const int a_rows_ok = p.M - m0 - crow;  // chunk i is inside M when i·ROWSTEP < a_rows_ok
    // B: tile row r = crow + i·ROWSTEP -> weight row gn (DUAL: groups of 8 rows alternate gate, up).
    const bf16_t* wmat = (DUAL && ((crow >> 3) & 1)) ? p.W2 : p.W;
    const int gn0 = DUAL ? n0 + (crow >> 4) * 8 + (crow & 7) : n0 + crow;
    constexpr int GN_STEP = DUAL ? ROWSTEP / 2 : ROWSTEP;
    const bf16_t* b_src = wmat + (size_t)min(gn0, p.N - 1) * p.ldw + kb + kc;
    const int b_rows_ok = p.N - gn0;
    const u32 as_dst = smem_u32(As + crow * SS + kc);
    const u32 bs_dst = smem_u32(Bs + crow * SS + kc);

    auto load_tile = [&](int stage, int kt) {
        const int kofs = kt * BK;
        const bool k_ok = kb + kofs + kc < ke;
#pragma unroll
        for (int i = 0; i < A_CHUNKS; ++i) {
            const bool ok = k_ok && i * ROWSTEP < a_rows_ok;
            const bf16_t* src = ok ? a_src + (size_t)i * ROWSTEP * p.lda + kofs : p.A;
            cp_async16_u32(as_dst + 2 * (stage * BM * SS + i * ROWSTEP * SS), src, ok ? 16 : 0);
        }
#pragma unroll
        for (int i = 0; i < B_CHUNKS; ++i) {
            const bool ok = k_ok && i * GN_STEP < b_rows_ok;
            const bf16_t* src = ok ? b_src + (size_t)i * GN_STEP * p.ldw + kofs : p.W;
            cp_async16_u32(bs_dst + 2 * (stage * BN * SS + i * ROWSTEP * SS), src, ok ? 16 : 0);
        }
    };

    float acc[MI][NI][4];
#pragma unroll
    for (int i = 0; i < MI; ++i)
#pragma unroll
        for (int j = 0; j < NI; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) acc[i][j][e] = 0.0f;

#pragma unroll
    for (int s = 0; s < STAGES - 1; ++s) {
        if (s < ktiles) load_tile(s, s);
        cp_async_commit();
    }

    int rd = 0, wr = STAGES - 1;  // stage read this iteration, stage loaded this iteration
    for (int kt = 0; kt < ktiles; ++kt) {
        cp_async_wait<STAGES - 2>();
        __syncthreads();
        const int nk = kt + STAGES - 1;
        if (nk < ktiles) load_tile(wr, nk);
        cp_async_commit();
        wr = wr == STAGES - 1 ? 0 : wr + 1;

        const bf16_t* as = As + rd * BM * SS;
        const bf16_t* bs = Bs + rd * BN * SS;
        rd = rd == STAGES - 1 ? 0 : rd + 1;
#pragma unroll
        for (int kk = 0; kk < BK / 16; ++kk) {
            u32 af[MI][4];
#pragma unroll
            for (int i = 0; i < MI; ++i) {
                const int arow = wm * WM + i * 16 + (lane & 15);
                const int acol = kk * 16 + (lane >> 4) * 8;
                ldmatrix_x4(af[i][0], af[i][1], af[i][2], af[i][3], as + arow * SS + acol);
            }
            u32 bfr[NI][2];
#pragma unroll
            for (int j = 0; j < NI; j += 2) {
                const int nrow = wn * WN + j * 8 + (lane & 7) + ((lane >> 4) << 3);
                const int kcol = kk * 16 + ((lane >> 3) & 1) * 8;
                ldmatrix_x4(bfr[j][0], bfr[j][1], bfr[j + 1][0], bfr[j + 1][1], bs + nrow * SS + kcol);
            }
#pragma unroll
            for (int i = 0; i < MI; ++i)
#pragma unroll
                for (int j = 0; j < NI; ++j) mma_bf16_16816(acc[i][j], af[i], bfr[j][0], bfr[j][1]);
        }
    }
    cp_async_wait<0>();

    gemm_store<MI, NI, DUAL>(p, acc, m0 + wm * WM, 16, n0, wn * WN);
}

#define VLA_GEMM(name, BM, BN, WM, WN, DUAL)                                                         \
    extern "C" __global__ void __launch_bounds__((BM / WM) * (BN / WN) * 32) name(GemmParams p) {   \
        extern __shared__ __align__(16) char smem[];                                                 \
        gemm_body<BM, BN, WM, WN, 3, DUAL>(p, smem);                                                 \
    }

// Tile configurations (BM x BN, warp tile WM x WN), all 4 warps: large warp tiles keep the
// ldmatrix:mma ratio low (64x64: 8 ldmatrix.x4 per 32 mma). The host picks per shape with a cost
// model (tile waste at the M edge, waves over the SMs, split-K traffic). 96 rows fits the prompt
// lengths (261 tower tokens, ~280 prefill positions) in three row tiles with little padding.
VLA_GEMM(gemm_128x128, 128, 128, 64, 64, false)
VLA_GEMM(gemm_96x128, 96, 128, 48, 64, false)
VLA_GEMM(gemm_64x128, 64, 128, 32, 64, false)
VLA_GEMM(gemm_64x64, 64, 64, 32, 32, false)
// 8 warps per block (two blocks per SM at 128×128): more warps in flight to hide the
// ldmatrix → mma latency that one 4-warp block per SM leaves exposed. Candidates of the tile sweep
// (`Cuda::force_gemm_tile`), outside the cost model until a GPU run measures them.
VLA_GEMM(gemm_w8_128x128, 128, 128, 64, 32, false)
VLA_GEMM(gemm_w8_128x256, 128, 256, 64, 64, false)
// SiLU(x·Gᵀ) ⊙ (x·Uᵀ): BN/2 output columns per block.
VLA_GEMM(gemm_dual_128x128, 128, 128, 64, 64, true)
VLA_GEMM(gemm_dual_96x128, 96, 128, 48, 64, true)
VLA_GEMM(gemm_dual_64x128, 64, 128, 32, 64, true)
VLA_GEMM(gemm_dual_64x64, 64, 64, 32, 32, true)
VLA_GEMM(gemm_dual_w8_128x128, 128, 128, 64, 32, true)
VLA_GEMM(gemm_dual_w8_128x256, 128, 256, 64, 64, true)

// Sums the split-K partials and applies the epilogue. One thread per output element.
struct ReduceParams {
    const float* partial;  // [splits][M][N]
    float* C;
    Epilogue ep;
    int M, N, ldc, splits;
};

extern "C" __global__ void __launch_bounds__(256) splitk_reduce(ReduceParams p) {
    pdl_trigger();  // a Hopper GEMM after it sets up its stages meanwhile
    const long long total = (long long)p.M * p.N;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < total; i += (long long)gridDim.x * blockDim.x) {
        float s = 0.0f;
        for (int z = 0; z < p.splits; ++z) s += p.partial[(size_t)z * total + i];
        const int row = (int)(i / p.N), col = (int)(i % p.N);
        store_out(p.ep, p.C + (size_t)row * p.ldc + col, apply_epilogue(p.ep, s, col));
    }
}

// f32 activations (any stride and alignment) -> bf16 rows of `ldd` (a multiple of 8), zero padded
// past `cols`: the GEMM's A operand. One thread per 8 output elements (one 16-byte store).
struct ToBf16Params {
    const float* S;  // row r at S + r * lds
    bf16_t* D;       // row r at D + r * ldd
    int rows, cols, lds, ldd;
};

extern "C" __global__ void __launch_bounds__(256) to_bf16(ToBf16Params p) {
    pdl_trigger();  // the Hopper GEMM after it sets up its stages meanwhile
    const int per_row = p.ldd >> 3;
    const long long total = (long long)p.rows * per_row;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < total; i += (long long)gridDim.x * blockDim.x) {
        const int r = (int)(i / per_row), c0 = (int)(i % per_row) * 8;
        const float* s = p.S + (size_t)r * p.lds;
        float v[8];
#pragma unroll
        for (int e = 0; e < 8; ++e) v[e] = c0 + e < p.cols ? s[c0 + e] : 0.0f;
        uint4 o;
        o.x = pack_bf16x2(v[0], v[1]);
        o.y = pack_bf16x2(v[2], v[3]);
        o.z = pack_bf16x2(v[4], v[5]);
        o.w = pack_bf16x2(v[6], v[7]);
        *reinterpret_cast<uint4*>(p.D + (size_t)r * p.ldd + c0) = o;
    }
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(GemmParams) == 96, "GemmParams layout");
static_assert(sizeof(Epilogue) == 24, "Epilogue layout");
static_assert(sizeof(ReduceParams) == 56, "ReduceParams layout");
static_assert(sizeof(ToBf16Params) == 32, "ToBf16Params layout");
