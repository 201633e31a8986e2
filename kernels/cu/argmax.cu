// Greedy token choice on the device: ids[slot] = argmax(x[0..n]); ties go to the lowest id and NaN
// never wins (unless every value is NaN: then id 0), as the CPU backend and torch.argmax do.

struct ArgmaxParams {
    const float* X;
    u32* ids;
    int n, slot;
};

VLA_DEVICE bool better(float av, int ai, float bv, int bi) {
    const bool an = av != av, bn = bv != bv;
    if (an != bn) return bn;
    if (!an && av != bv) return av > bv;
    return ai < bi;
}

extern "C" __global__ void __launch_bounds__(1024) argmax(ArgmaxParams p) {
    __shared__ float sv[32];
    __shared__ int si[32];
    float bv = __int_as_float(0x7fc00000);
    int bi = 0x7fffffff;
    // Sixteen loads in flight a thread (32000 logits: 31 a thread, waited on one at a time before,
    // 10 µs a step on an H200 in run 29). `better` is a strict order on (value, id), so the winner
    // does not depend on the order the candidates are compared in.
    constexpr int NB = 16;
    const int bd = blockDim.x;
    for (int i = threadIdx.x; i < p.n; i += NB * bd) {
        float v[NB];
#pragma unroll
        for (int u = 0; u < NB; ++u) v[u] = i + u * bd < p.n ? p.X[i + u * bd] : 0.0f;
#pragma unroll
        for (int u = 0; u < NB; ++u)
            if (i + u * bd < p.n && better(v[u], i + u * bd, bv, bi)) { bv = v[u]; bi = i + u * bd; }
    }
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) {
        const float ov = __shfl_xor_sync(0xffffffffu, bv, o);
        const int oi = __shfl_xor_sync(0xffffffffu, bi, o);
        if (better(ov, oi, bv, bi)) { bv = ov; bi = oi; }
    }
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nw = blockDim.x >> 5;
    if (lane == 0) { sv[warp] = bv; si[warp] = bi; }
    __syncthreads();
    if (warp == 0) {
        bv = lane < nw ? sv[lane] : __int_as_float(0x7fc00000);
        bi = lane < nw ? si[lane] : 0x7fffffff;
#pragma unroll
        for (int o = 16; o > 0; o >>= 1) {
            const float ov = __shfl_xor_sync(0xffffffffu, bv, o);
            const int oi = __shfl_xor_sync(0xffffffffu, bi, o);
            if (better(ov, oi, bv, bi)) { bv = ov; bi = oi; }
        }
        if (lane == 0) p.ids[p.slot] = bi == 0x7fffffff ? 0u : (u32)bi;
    }
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(ArgmaxParams) == 24, "ArgmaxParams layout");
