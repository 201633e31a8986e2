// Embedding gather from token ids held on the device: out row (row0 + r) = table[ids[i0 + r]] (bf16
// -> f32). An id outside the vocabulary writes NaN and raises bit 0 of *err (checked by the host
// when it next reads results), so a bad id can never pass silently.

struct EmbedParams {
    const bf16_t* table;  // [vocab][ldw]
    const u32* ids;
    float* out;           // row r at out + r * dim (already offset to row0)
    u32* err;
    int n, i0, dim, ldw, vocab;
};

extern "C" __global__ void __launch_bounds__(128) embed(EmbedParams p) {
    const int r = blockIdx.x;
    if (r >= p.n) return;
    const u32 id = p.ids[p.i0 + r];
    float* o = p.out + (size_t)r * p.dim;
    if (id >= (u32)p.vocab) {
        if (threadIdx.x == 0) atomicOr(p.err, 1u);
        for (int c = threadIdx.x; c < p.dim; c += blockDim.x) o[c] = __int_as_float(0x7fc00000);
        return;
    }
    const bf16_t* row = p.table + (size_t)id * p.ldw;
    // Sixteen loads in flight a thread before the stores: one at a time, a decode step's single
    // 4096-wide row took 13.5 µs on an H200 (run 29), each of a thread's 32 loads waited on in turn.
    constexpr int NB = 16;
    const int bd = blockDim.x;
    for (int c = threadIdx.x; c < p.dim; c += NB * bd) {
        float v[NB];
#pragma unroll
        for (int u = 0; u < NB; ++u) v[u] = c + u * bd < p.dim ? bf16_to_f32(row[c + u * bd]) : 0.0f;
#pragma unroll
        for (int u = 0; u < NB; ++u)
            if (c + u * bd < p.dim) o[c + u * bd] = v[u];
    }
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(EmbedParams) == 56, "EmbedParams layout");
