// RMSNorm (HF LLaMA: x * rsqrt(mean(x²) + eps), then * weight) and LayerNorm (two-pass mean and
// variance, then * weight + bias). One block per row, statistics in f32.

struct NormParams {
    const float* X;  // input row r at X + r * dim
    const float* W;
    const float* B;  // LayerNorm bias
    float* Y;        // output row r at Y + r * dim
    int rows, dim;
    float eps;
};

extern "C" __global__ void __launch_bounds__(256) rms_norm(NormParams p) {
    __shared__ float red[32];
    const float* x = p.X + (size_t)blockIdx.x * p.dim;
    float* y = p.Y + (size_t)blockIdx.x * p.dim;
    float ss = 0.0f;
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) ss = fmaf(x[j], x[j], ss);
    ss = block_sum(ss, red);
    const float inv = 1.0f / sqrtf(ss / (float)p.dim + p.eps);
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) y[j] = p.W[j] * (x[j] * inv);
}

extern "C" __global__ void __launch_bounds__(256) layer_norm(NormParams p) {
    __shared__ float red[32];
    const float* x = p.X + (size_t)blockIdx.x * p.dim;
    float* y = p.Y + (size_t)blockIdx.x * p.dim;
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
    for (int j = threadIdx.x; j < p.dim; j += blockDim.x) y[j] = ((x[j] - mean) * inv) * p.W[j] + p.B[j];
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(NormParams) == 48, "NormParams layout");
