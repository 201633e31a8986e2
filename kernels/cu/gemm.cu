// Tensor-core GEMM for prefill and the vision towers: C[m, n] = sum_k A[m, k] * W[n, k].
// A: f32 activations (rounded to bf16 when a fragment is built, as the reference rounds activations
// before every bf16 product); W: bf16 weights [N][ldw] (ldw a multiple of 8, zero-padded past K).
// mma.sync m16n8k16 bf16 -> f32, a 3-stage cp.async pipeline, any M and N, any K (the weight rows are
// padded; the A tile is zero-filled past K and M). Fused epilogue: bias, exact GELU, per-channel scale
// (LayerScale), residual add; or, in the DUAL variant, SiLU(x·Gᵀ) ⊙ (x·Uᵀ) for the LLaMA MLP.

struct GemmParams {
    const float* A;    // row m at A + m * lda
    const bf16_t* W;   // [N][ldw]
    const bf16_t* W2;  // DUAL: the up projection, same shape as W
    float* C;          // row m at C + m * ldc
    Epilogue ep;
    int M, N, K, lda, ldw, ldc;
};

template <int BM, int BN, int WM, int WN, int STAGES, bool DUAL, bool AVEC>
__device__ __forceinline__ void gemm_body(const GemmParams& p, char* smem) {
    constexpr int BK = 32;
    constexpr int AS = BK + 8;  // f32 row stride of the A tile: conflict-free 8-byte fragment loads
    constexpr int BS = BK + 8;  // bf16 row stride of the W tile: conflict-free ldmatrix
    constexpr int WARPS_N = BN / WN;
    constexpr int THREADS = (BM / WM) * WARPS_N * 32;
    constexpr int MI = WM / 16, NI = WN / 8;
    static_assert(NI % 2 == 0, "ldmatrix.x4 loads two n-tiles");
    float* As = reinterpret_cast<float*>(smem);
    bf16_t* Bs = reinterpret_cast<bf16_t*>(smem + STAGES * BM * AS * 4);

    const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
    const int wm = warp / WARPS_N, wn = warp % WARPS_N;
    const int g = lane >> 2, t = lane & 3;
    const int m0 = blockIdx.y * BM;
    const int n0 = blockIdx.x * (DUAL ? BN / 2 : BN);
    const int ktiles = (p.K + BK - 1) / BK;

    auto load_tile = [&](int stage, int kt) {
        const int k0 = kt * BK;
        float* as = As + stage * BM * AS;
        if (AVEC) {
#pragma unroll
            for (int c = tid; c < BM * BK / 4; c += THREADS) {
                const int r = c / (BK / 4), kc = (c % (BK / 4)) * 4;
                const int gm = m0 + r, gk = k0 + kc;
                const float* src = p.A;
                int bytes = 0;
                if (gm < p.M && gk < p.K) {
                    src = p.A + (size_t)gm * p.lda + gk;
                    bytes = 16;
                }
                cp_async16(as + r * AS + kc, src, bytes);
            }
        } else {
            for (int c = tid; c < BM * BK; c += THREADS) {
                const int r = c / BK, kc = c % BK;
                const int gm = m0 + r, gk = k0 + kc;
                const float* src = p.A;
                int bytes = 0;
                if (gm < p.M && gk < p.K) {
                    src = p.A + (size_t)gm * p.lda + gk;
                    bytes = 4;
                }
                cp_async4(as + r * AS + kc, src, bytes);
            }
        }
        bf16_t* bs = Bs + stage * BN * BS;
#pragma unroll
        for (int c = tid; c < BN * BK / 8; c += THREADS) {
            const int r = c / (BK / 8), kc = (c % (BK / 8)) * 8;
            const int gk = k0 + kc;
            int gn;
            const bf16_t* w;
            if (DUAL) {
                // Rows alternate in groups of 8: gate cols, then the same up cols.
                w = ((r >> 3) & 1) ? p.W2 : p.W;
                gn = n0 + (r >> 4) * 8 + (r & 7);
            } else {
                w = p.W;
                gn = n0 + r;
            }
            const bf16_t* src = p.W;
            int bytes = 0;
            if (gn < p.N && gk < p.K) {
                src = w + (size_t)gn * p.ldw + gk;
                bytes = 16;
            }
            cp_async16(bs + r * BS + kc, src, bytes);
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

    for (int kt = 0; kt < ktiles; ++kt) {
        cp_async_wait<STAGES - 2>();
        __syncthreads();
        const int nk = kt + STAGES - 1;
        if (nk < ktiles) load_tile(nk % STAGES, nk);
        cp_async_commit();

        const float* as = As + (kt % STAGES) * BM * AS;
        const bf16_t* bs = Bs + (kt % STAGES) * BN * BS;
#pragma unroll
        for (int kk = 0; kk < BK / 16; ++kk) {
            u32 af[MI][4];
#pragma unroll
            for (int i = 0; i < MI; ++i) {
                const float* a = as + (wm * WM + i * 16 + g) * AS + kk * 16 + 2 * t;
                const float2 x0 = *reinterpret_cast<const float2*>(a);
                const float2 x1 = *reinterpret_cast<const float2*>(a + 8 * AS);
                const float2 x2 = *reinterpret_cast<const float2*>(a + 8);
                const float2 x3 = *reinterpret_cast<const float2*>(a + 8 * AS + 8);
                af[i][0] = pack_bf16x2(x0.x, x0.y);
                af[i][1] = pack_bf16x2(x1.x, x1.y);
                af[i][2] = pack_bf16x2(x2.x, x2.y);
                af[i][3] = pack_bf16x2(x3.x, x3.y);
            }
            u32 bfr[NI][2];
#pragma unroll
            for (int j = 0; j < NI; j += 2) {
                const int nrow = wn * WN + j * 8 + (lane & 7) + ((lane >> 4) << 3);
                const int kcol = kk * 16 + ((lane >> 3) & 1) * 8;
                ldmatrix_x4(bfr[j][0], bfr[j][1], bfr[j + 1][0], bfr[j + 1][1], bs + nrow * BS + kcol);
            }
#pragma unroll
            for (int i = 0; i < MI; ++i)
#pragma unroll
                for (int j = 0; j < NI; ++j) mma_bf16_16816(acc[i][j], af[i], bfr[j][0], bfr[j][1]);
        }
    }
    cp_async_wait<0>();

    // Epilogue straight from the accumulators.
#pragma unroll
    for (int i = 0; i < MI; ++i) {
#pragma unroll
        for (int h = 0; h < 2; ++h) {
            const int row = m0 + wm * WM + i * 16 + g + h * 8;
            if (row >= p.M) continue;
            float* crow = p.C + (size_t)row * p.ldc;
#pragma unroll
            for (int j = 0; j < NI; ++j) {
                if (DUAL) {
                    if (j & 1) continue;
                    const int col = n0 + ((wn * WN + j * 8) >> 4) * 8 + 2 * t;
#pragma unroll
                    for (int e = 0; e < 2; ++e) {
                        if (col + e < p.N) crow[col + e] = silu(acc[i][j][2 * h + e]) * acc[i][j + 1][2 * h + e];
                    }
                } else {
                    const int col = n0 + wn * WN + j * 8 + 2 * t;
#pragma unroll
                    for (int e = 0; e < 2; ++e) {
                        if (col + e < p.N) store_out(p.ep, crow + col + e, apply_epilogue(p.ep, acc[i][j][2 * h + e], col + e));
                    }
                }
            }
        }
    }
}

#define VLA_GEMM(name, BM, BN, WM, WN, DUAL, AVEC)                                                   \
    extern "C" __global__ void __launch_bounds__((BM / WM) * (BN / WN) * 32) name(GemmParams p) {   \
        extern __shared__ __align__(16) char smem[];                                                 \
        gemm_body<BM, BN, WM, WN, 3, DUAL, AVEC>(p, smem);                                           \
    }

// Tile configurations (BM x BN, warp tile WM x WN); the host picks the largest that fills the GPU.
VLA_GEMM(gemm_128x128, 128, 128, 64, 32, false, true)
VLA_GEMM(gemm_64x128, 64, 128, 32, 32, false, true)
VLA_GEMM(gemm_64x64, 64, 64, 32, 32, false, true)
// A not 16-byte aligned (odd strides or offsets): 4-byte copies of A.
VLA_GEMM(gemm_64x64_a4, 64, 64, 32, 32, false, false)
// SiLU(x·Gᵀ) ⊙ (x·Uᵀ): BN/2 output columns per block.
VLA_GEMM(gemm_dual_128x128, 128, 128, 64, 32, true, true)
VLA_GEMM(gemm_dual_64x128, 64, 128, 32, 32, true, true)
VLA_GEMM(gemm_dual_64x64_a4, 64, 64, 32, 32, true, false)
