// Few-row GEMV for decode (rows <= 8): y[r, n] = sum_k x[r, k] * W[n, k], f32 x, bf16 W [N][ldw].
// One warp per output column n: each lane streams 16-byte chunks of the weight row (4 in flight),
// x is read through L1 (it is small and shared by every warp). Blocks of 8 warps, so N / 8 blocks:
// 512 for a 4096-wide layer. The fused epilogue matches the GEMM's; DUAL computes SiLU(gate)·up.

struct GemvParams {
    const float* X;    // row r at X + r * ldx
    const bf16_t* W;   // [N][ldw]
    const bf16_t* W2;  // DUAL: up projection
    float* Y;          // row r at Y + r * ldy
    Epilogue ep;
    int rows, N, K, ldx, ldw, ldy;
};

VLA_DEVICE uint4 ld_stream16(const bf16_t* p) {
    uint4 v;
    asm volatile("ld.global.nc.L1::no_allocate.v4.u32 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w)
                 : "l"(p));
    return v;
}

template <bool XVEC>
VLA_DEVICE void load_x8(const float* x, float* v) {
    if (XVEC) {
        const float4 a = __ldg(reinterpret_cast<const float4*>(x));
        const float4 b = __ldg(reinterpret_cast<const float4*>(x + 4));
        v[0] = a.x; v[1] = a.y; v[2] = a.z; v[3] = a.w;
        v[4] = b.x; v[5] = b.y; v[6] = b.z; v[7] = b.w;
    } else {
#pragma unroll
        for (int e = 0; e < 8; ++e) v[e] = __ldg(x + e);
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

template <int R, bool DUAL, bool XVEC>
VLA_DEVICE void gemv_body(const GemvParams& p, int block) {
    constexpr int U = 4;  // 16-byte chunks in flight per lane
    const int lane = threadIdx.x & 31;
    const int n = block * (blockDim.x >> 5) + (threadIdx.x >> 5);
    if (n >= p.N) return;
    const bf16_t* w = p.W + (size_t)n * p.ldw;
    const bf16_t* w2 = DUAL ? p.W2 + (size_t)n * p.ldw : nullptr;
    // Launched programmatically on Hopper: the weights do not depend on the previous kernel, so
    // the warp pulls the part of its row its first loads read (2 KB) into L2 while that kernel
    // finishes, then waits for x. (Prefetching whole rows overflowed L2 with the rows of every
    // early block: decode ran 25 % slower on an H200.)
    pdl_trigger();
    if (lane < 16 && lane * 64 < p.K) {
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(w + lane * 64));
        if (DUAL) asm volatile("prefetch.global.L2 [%0];\n" ::"l"(w2 + lane * 64));
    }
    pdl_wait();
    float acc[R], acc2[R];
#pragma unroll
    for (int r = 0; r < R; ++r) acc[r] = acc2[r] = 0.0f;

    const int K8 = p.K & ~7;
    int k = lane * 8;
    for (; k + (U - 1) * 256 < K8; k += U * 256) {
        uint4 wv[U], wv2[U];
#pragma unroll
        for (int u = 0; u < U; ++u) {
            wv[u] = ld_stream16(w + k + u * 256);
            if (DUAL) wv2[u] = ld_stream16(w2 + k + u * 256);
        }
#pragma unroll
        for (int r = 0; r < R; ++r) {
            if (r < p.rows) {
#pragma unroll
                for (int u = 0; u < U; ++u) {
                    float xv[8];
                    load_x8<XVEC>(p.X + (size_t)r * p.ldx + k + u * 256, xv);
                    acc[r] += dot8(wv[u], xv);
                    if (DUAL) acc2[r] += dot8(wv2[u], xv);
                }
            }
        }
    }
    for (; k < K8; k += 256) {
        const uint4 wv = ld_stream16(w + k);
        uint4 wv2;
        if (DUAL) wv2 = ld_stream16(w2 + k);
#pragma unroll
        for (int r = 0; r < R; ++r) {
            if (r < p.rows) {
                float xv[8];
                load_x8<XVEC>(p.X + (size_t)r * p.ldx + k, xv);
                acc[r] += dot8(wv, xv);
                if (DUAL) acc2[r] += dot8(wv2, xv);
            }
        }
    }
    // K not a multiple of 8: the last few columns one by one.
    for (int kk = K8 + lane; kk < p.K; kk += 32) {
        const float wf = bf16_to_f32(w[kk]);
        const float wf2 = DUAL ? bf16_to_f32(w2[kk]) : 0.0f;
#pragma unroll
        for (int r = 0; r < R; ++r) {
            if (r < p.rows) {
                const float xv = p.X[(size_t)r * p.ldx + kk];
                acc[r] = fmaf(wf, xv, acc[r]);
                if (DUAL) acc2[r] = fmaf(wf2, xv, acc2[r]);
            }
        }
    }
#pragma unroll
    for (int r = 0; r < R; ++r) {
        if (r < p.rows) {
            const float s = warp_sum(acc[r]);
            const float s2 = DUAL ? warp_sum(acc2[r]) : 0.0f;
            if (lane == 0) {
                float* y = p.Y + (size_t)r * p.ldy + n;
                if (DUAL) *y = silu(s) * s2;
                else store_out(p.ep, y, apply_epilogue(p.ep, s, n));
            }
        }
    }
}

#define VLA_GEMV(name, R, DUAL, XVEC) \
    extern "C" __global__ void __launch_bounds__(256) name(GemvParams p) { gemv_body<R, DUAL, XVEC>(p, blockIdx.x); }

VLA_GEMV(gemv_r1, 1, false, true)
VLA_GEMV(gemv_r8, 8, false, true)
VLA_GEMV(gemv_r1_xs, 1, false, false)
VLA_GEMV(gemv_r8_xs, 8, false, false)
VLA_GEMV(gemv_dual_r1, 1, true, true)
VLA_GEMV(gemv_dual_r8, 8, true, true)
VLA_GEMV(gemv_dual_r8_xs, 8, true, false)

// Three products of one input in one launch (decode's q, k, v): the blocks are split between the
// matrices in order, `blocks[i]` each, so the tail of one overlaps the start of the next.
struct Gemv3Params {
    GemvParams m[3];
    int blocks[3];
    int pad;
};

template <int R>
VLA_DEVICE void gemv3_body(const Gemv3Params& p) {
    int b = blockIdx.x, i = 0;
    while (i < 2 && b >= p.blocks[i]) {
        b -= p.blocks[i];
        ++i;
    }
    gemv_body<R, false, true>(p.m[i], b);
}

extern "C" __global__ void __launch_bounds__(256) gemv3_r1(Gemv3Params p) { gemv3_body<1>(p); }
extern "C" __global__ void __launch_bounds__(256) gemv3_r8(Gemv3Params p) { gemv3_body<8>(p); }

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(Gemv3Params) == 256, "Gemv3Params layout");
static_assert(sizeof(GemvParams) == 80, "GemvParams layout");
