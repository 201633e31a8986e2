// RMSNorm (HF LLaMA: x * rsqrt(mean(x²) + eps), then * weight) and LayerNorm (two-pass mean and
// variance, then * weight + bias), and RMSNorm's backward. One block per row, statistics in f32.

struct NormParams {
    const float* X;  // input row r at X + r * dim
    const float* W;
    const float* B;  // LayerNorm bias
    float* Y;        // output row r at Y + r * dim; the _bf16 kernels: bf16 row r at Y + r * ld16
    int rows, dim;
    float eps;
    int ld16;        // _bf16 kernels: output row stride (a multiple of 8 ≥ dim, zero padded)
};

// The _bf16 kernels write the normalized rows as the GEMM's bf16 operand (the rounding the
// reference applies before every product), saving the f32 pass and the conversion launch.
VLA_DEVICE void store_norm_row(const NormParams& p, int j, float v, bool b16) {
    if (b16) reinterpret_cast<bf16_t*>(p.Y)[(size_t)blockIdx.x * p.ld16 + j] = f32_to_bf16(v);
    else p.Y[(size_t)blockIdx.x * p.dim + j] = v;
}

VLA_DEVICE void zero_pad_row(const NormParams& p, bool b16) {
    if (b16)
        for (int j = p.dim + threadIdx.x; j < p.ld16; j += blockDim.x)
            reinterpret_cast<bf16_t*>(p.Y)[(size_t)blockIdx.x * p.ld16 + j] = f32_to_bf16(0.0f);
}

// A thread's elements of a row are j = threadIdx.x + i·blockDim.x. The loops below take them NB
// at a time, every load of a batch issued before its first use: with one load per
// iteration, each thread waited for each of its 16 elements of a 4096-wide row in turn (10.6 µs a
// 280-row norm on an H200, run 29, for 1.6 µs of bytes; 5.8 µs with batches of 8). The sums
// still run over j in order, so the bits are those of the one-at-a-time loop. RMSNorm's rows
// (4096 wide, 16 elements a thread) take one batch of 16; LayerNorm's (the towers' 1024 and 1152)
// one of 8, which keeps its registers at about 48 (105 with 16, two blocks a multiprocessor).

// acc = f(acc, x[j]) over the thread's elements, in order of j.
template <int NB, typename F>
VLA_DEVICE float row_fold(const float* x, int dim, float acc, F f) {
    const int bd = blockDim.x;
    for (int j = threadIdx.x; j < dim; j += NB * bd) {
        float v[NB];
#pragma unroll
        for (int u = 0; u < NB; ++u) v[u] = j + u * bd < dim ? x[j + u * bd] : 0.0f;
#pragma unroll
        for (int u = 0; u < NB; ++u)
            if (j + u * bd < dim) acc = f(acc, v[u]);
    }
    return acc;
}

// out(j, x[j], w[j], b[j]) for each of the thread's elements (b null: 0), a batch's loads before
// its stores.
template <int NB, typename F>
VLA_DEVICE void row_map(const float* x, const float* w, const float* b, int dim, F out) {
    const int bd = blockDim.x;
    for (int j = threadIdx.x; j < dim; j += NB * bd) {
        float v[NB], g[NB], c[NB];
#pragma unroll
        for (int u = 0; u < NB; ++u) {
            const bool in = j + u * bd < dim;
            v[u] = in ? x[j + u * bd] : 0.0f;
            g[u] = in ? w[j + u * bd] : 0.0f;
            c[u] = in && b ? b[j + u * bd] : 0.0f;
        }
#pragma unroll
        for (int u = 0; u < NB; ++u)
            if (j + u * bd < dim) out(j + u * bd, v[u], g[u], c[u]);
    }
}

template <bool B16>
VLA_DEVICE void rms_norm_body(const NormParams& p) {
    pdl_trigger();  // the decode products (and Hopper GEMMs) after it start their prologue
    __shared__ float red[32];
    const float* x = p.X + (size_t)blockIdx.x * p.dim;
    float ss = row_fold<16>(x, p.dim, 0.0f, [](float a, float v) { return fmaf(v, v, a); });
    ss = block_sum(ss, red);
    const float inv = 1.0f / sqrtf(ss / (float)p.dim + p.eps);
    row_map<16>(x, p.W, nullptr, p.dim, [&](int j, float v, float g, float) { store_norm_row(p, j, g * (v * inv), B16); });
    zero_pad_row(p, B16);
}

template <bool B16>
VLA_DEVICE void layer_norm_body(const NormParams& p) {
    pdl_trigger();  // the Hopper GEMM after it sets up its stages meanwhile
    __shared__ float red[32];
    const float* x = p.X + (size_t)blockIdx.x * p.dim;
    const float s = row_fold<8>(x, p.dim, 0.0f, [](float a, float v) { return a + v; });
    const float mean = block_sum(s, red) / (float)p.dim;
    const float v = row_fold<8>(x, p.dim, 0.0f, [mean](float a, float e) {
        const float c = e - mean;
        return fmaf(c, c, a);
    });
    const float var = block_sum(v, red) / (float)p.dim;
    const float inv = 1.0f / sqrtf(var + p.eps);
    row_map<8>(x, p.W, p.B, p.dim, [&](int j, float e, float g, float c) { store_norm_row(p, j, ((e - mean) * inv) * g + c, B16); });
    zero_pad_row(p, B16);
}

extern "C" __global__ void __launch_bounds__(256) rms_norm(NormParams p) { rms_norm_body<false>(p); }
extern "C" __global__ void __launch_bounds__(256) rms_norm_bf16(NormParams p) { rms_norm_body<true>(p); }
extern "C" __global__ void __launch_bounds__(256) layer_norm(NormParams p) { layer_norm_body<false>(p); }
extern "C" __global__ void __launch_bounds__(256) layer_norm_bf16(NormParams p) { layer_norm_body<true>(p); }

struct NormBackParams {
    const float* X;   // forward input, dense rows × dim
    const float* W;
    const float* dY;
    float* dX;        // dX += the gradient
    int rows, dim;
    float eps;
    int pad;
};

// RMSNorm backward (one block per row): with r = rsqrt(mean(x²) + eps),
// dx = r·(w ⊙ dy) − x·r³·Σ(w ⊙ dy ⊙ x)/dim, added into dX.
extern "C" __global__ void __launch_bounds__(256) rms_norm_backward(NormBackParams p) {
    __shared__ float red[32];
    const size_t o = (size_t)blockIdx.x * p.dim;
    const float* x = p.X + o;
    const float* dy = p.dY + o;
    float ss = 0.0f, dot = 0.0f;
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) {
        ss = fmaf(x[j], x[j], ss);
        dot = fmaf(p.W[j] * dy[j], x[j], dot);
    }
    ss = block_sum(ss, red);
    dot = block_sum(dot, red);
    const float r = 1.0f / sqrtf(ss / (float)p.dim + p.eps);
    const float c = r * r * r * dot / (float)p.dim;
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) p.dX[o + j] += r * p.W[j] * dy[j] - x[j] * c;
}

// Layouts shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(NormParams) == 48, "NormParams layout");
static_assert(sizeof(NormBackParams) == 48, "NormBackParams layout");
