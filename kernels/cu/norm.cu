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

template <bool B16>
VLA_DEVICE void rms_norm_body(const NormParams& p) {
    pdl_trigger();  // the decode products (and Hopper GEMMs) after it start their prologue
    __shared__ float red[32];
    const float* x = p.X + (size_t)blockIdx.x * p.dim;
    float ss = 0.0f;
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) ss = fmaf(x[j], x[j], ss);
    ss = block_sum(ss, red);
    const float inv = 1.0f / sqrtf(ss / (float)p.dim + p.eps);
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) store_norm_row(p, j, p.W[j] * (x[j] * inv), B16);
    zero_pad_row(p, B16);
}

template <bool B16>
VLA_DEVICE void layer_norm_body(const NormParams& p) {
    pdl_trigger();  // the Hopper GEMM after it sets up its stages meanwhile
    __shared__ float red[32];
    const float* x = p.X + (size_t)blockIdx.x * p.dim;
    float s = 0.0f;
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) s += x[j];
    const float mean = block_sum(s, red) / (float)p.dim;
    float v = 0.0f;
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) {
        const float c = x[j] - mean;
        v = fmaf(c, c, v);
    }
    const float var = block_sum(v, red) / (float)p.dim;
    const float inv = 1.0f / sqrtf(var + p.eps);
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) store_norm_row(p, j, ((x[j] - mean) * inv) * p.W[j] + p.B[j], B16);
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
