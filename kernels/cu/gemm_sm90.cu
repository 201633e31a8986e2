// Hopper GEMM (compiled for sm_90a only, appended to gemm.cu so it shares GemmParams and
// gemm_store): warpgroup MMA (wgmma.mma_async m64n128k16, bf16 -> f32) reading both operands from
// shared memory through matrix descriptors. Same contract as gemm_body: C[m, n] = sum_k A[m, k] W[n, k],
// any M and N, K tiles of 64, split-K partials, the fused epilogue, the DUAL SiLU·mul.
//
// One warpgroup (128 threads) per block computes BM × 128 (BM = 64 or 128: one or two m64 row
// tiles). The operands sit in shared memory in the 128-byte swizzled K-major layout (see wg_desc; the
// unswizzled core-matrix layout measured at half the speed, docs/performance.md, run 8). cp.async
// fills them (a warp's copy touches every bank four times: no conflicts); `fence.proxy.async` makes
// those writes visible to the tensor cores' async proxy before the barrier.

// Descriptor of a K-major operand in the 128-byte swizzle: rows of 128 B (64 bf16), 8-row atoms of
// 1024 B (SBO) in which the 16-byte chunk c of row r sits at chunk c ^ r; LBO unused (1 by convention),
// swizzle mode 1 in bits 62–63.
VLA_DEVICE u64 wg_desc(u32 saddr) {
    return (u64)((saddr & 0x3FFFF) >> 4) | (1ull << 16) | ((u64)(1024 >> 4) << 32) | (1ull << 62);
}
VLA_DEVICE void wg_fence() { asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory"); }
VLA_DEVICE void wg_commit() { asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory"); }
VLA_DEVICE void wg_wait0() { asm volatile("wgmma.wait_group.sync.aligned 0;\n" ::: "memory"); }
VLA_DEVICE void fence_proxy_async() { asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory"); }

// d[0..63] += A(64 × 16) · B(16 × 128), both K-major in shared memory.
VLA_DEVICE void wgmma_m64n128k16(float* d, u64 da, u64 db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n128k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63}, %64, %65, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63])
        : "l"(da), "l"(db));
}

template <int BM, int STAGES, bool DUAL>
VLA_DEVICE void gemm_wg_body(const GemmParams& p, char* smem) {
    constexpr int BN = 128, BK = 64;  // 128 threads: one warpgroup
    constexpr int MT = BM / 64;                       // m64 row tiles
    constexpr int A_BYTES = BM * BK * 2, B_BYTES = BN * BK * 2;
    constexpr u32 KSTEP = 32;  // bytes from one k16 slice to the next (inside the swizzled row)
    constexpr int ROWSTEP = 16;                        // rows between a thread's chunks
    constexpr int A_CHUNKS = BM / ROWSTEP, B_CHUNKS = BN / ROWSTEP;
    static_assert(BM % 64 == 0, "m64 row tiles");
    const int tid = threadIdx.x, warp = tid >> 5;
    const int m0 = blockIdx.y * BM;
    const int n0 = blockIdx.x * (DUAL ? BN / 2 : BN);
    const int kb = blockIdx.z * p.k_split;
    const int ke = min(p.K, kb + p.k_split);
    const int ktiles = ke > kb ? (ke - kb + BK - 1) / BK : 0;

    // Copy mapping: tile row r0 + i·16 (r0 = 8·(tid / 64) + tid % 8), 16-byte chunk kc = (tid / 8) % 8.
    const int r0 = (tid >> 6) * 8 + (tid & 7), kc = (tid >> 3) & 7;
    // Chunk i (16 rows, two 1024-byte atoms on) lands 2048 B further.
    const u32 soff = (r0 >> 3) * 1024 + (r0 & 7) * 128 + ((kc ^ (r0 & 7)) * 16);
    const bf16_t* a_src = p.A + (size_t)min(m0 + r0, p.M - 1) * p.lda + kb + kc * 8;
    const int a_rows_ok = p.M - m0 - r0;
    // DUAL: tile rows alternate in groups of 8 between gate (W) and up (W2) rows.
    const bf16_t* wmat = (DUAL && ((r0 >> 3) & 1)) ? p.W2 : p.W;
    const int gn0 = DUAL ? n0 + (r0 & 7) : n0 + r0;
    constexpr int GN_STEP = DUAL ? 8 : 16;
    const bf16_t* b_src = wmat + (size_t)min(gn0, p.N - 1) * p.ldw + kb + kc * 8;
    const int b_rows_ok = p.N - gn0;
    const u32 As = smem_u32(smem), Bs = As + STAGES * A_BYTES;

    auto load_tile = [&](int stage, int kt) {
        const int kofs = kt * BK;
        const bool k_ok = kb + kofs + kc * 8 < ke;
#pragma unroll
        for (int i = 0; i < A_CHUNKS; ++i) {
            const bool ok = k_ok && i * ROWSTEP < a_rows_ok;
            const bf16_t* src = ok ? a_src + (size_t)i * ROWSTEP * p.lda + kofs : p.A;
            cp_async16_u32(As + stage * A_BYTES + soff + i * 2048, src, ok ? 16 : 0);
        }
#pragma unroll
        for (int i = 0; i < B_CHUNKS; ++i) {
            const bool ok = k_ok && i * GN_STEP < b_rows_ok;
            const bf16_t* src = ok ? b_src + (size_t)i * GN_STEP * p.ldw + kofs : p.W;
            cp_async16_u32(Bs + stage * B_BYTES + soff + i * 2048, src, ok ? 16 : 0);
        }
    };

    float acc[MT][16][4];
#pragma unroll
    for (int h = 0; h < MT; ++h)
#pragma unroll
        for (int j = 0; j < 16; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) acc[h][j][e] = 0.0f;

    // Stages in two halves of HALF tiles: while the MMAs run on one half, the copies fill the
    // other. The proxy fence waits for every copy the thread has in flight, so it runs once per
    // half, when the next half's copies have had a whole half of MMAs to land (a per-tile fence
    // would drain the pipeline every tile).
    constexpr int HALF = STAGES / 2;
    static_assert(STAGES % 2 == 0, "two halves");
#pragma unroll
    for (int t = 0; t < HALF; ++t)
        if (t < ktiles) load_tile(t, t);
    cp_async_commit();
    for (int b = 0; b * HALF < ktiles; ++b) {
        cp_async_wait<0>();
        fence_proxy_async();
        __syncthreads();
        // The other half was read by the previous batch's MMAs, all finished (wait 0) before every
        // thread passed the barrier above.
        const int cur = (b & 1) * HALF, nxt = HALF - cur;
#pragma unroll
        for (int t = 0; t < HALF; ++t) {
            const int nk = (b + 1) * HALF + t;
            if (nk < ktiles) load_tile(nxt + t, nk);
        }
        cp_async_commit();
        wg_fence();
#pragma unroll
        for (int t = 0; t < HALF; ++t) {
            if (b * HALF + t >= ktiles) break;
            const u32 a_st = As + (cur + t) * A_BYTES, b_st = Bs + (cur + t) * B_BYTES;
#pragma unroll
            for (int s = 0; s < BK / 16; ++s) {
                const u64 db = wg_desc(b_st + s * KSTEP);
#pragma unroll
                for (int h = 0; h < MT; ++h)
                    wgmma_m64n128k16(&acc[h][0][0], wg_desc(a_st + h * 8192 + s * KSTEP), db);
            }
        }
        wg_commit();
        wg_wait0();
    }
    cp_async_wait<0>();
    gemm_store<MT, 16, DUAL>(p, acc, m0 + warp * 16, 64, n0, 0);
}

// Every stage is a multiple of 1024 B, so with a 1024-aligned base every swizzle atom is aligned.
#define VLA_GEMM_WG(name, BM, STAGES, DUAL)                                   \
    extern "C" __global__ void __launch_bounds__(128) name(GemmParams p) {    \
        extern __shared__ __align__(1024) char smem[];                        \
        gemm_wg_body<BM, STAGES, DUAL>(p, smem);                              \
    }

VLA_GEMM_WG(gemm_wgs_128x128, 128, 4, false)
VLA_GEMM_WG(gemm_wgs_64x128, 64, 4, false)
VLA_GEMM_WG(gemm_dual_wgs_128x128, 128, 4, true)
VLA_GEMM_WG(gemm_dual_wgs_64x128, 64, 4, true)
