// Elementwise block ops on strided f32 windows: add a parameter block (position embeddings),
// set rows from a parameter vector (class and register tokens). Bias, GELU, LayerScale and residual
// adds are fused into the GEMM/GEMV epilogues (common.cuh), SiLU·mul into the DUAL GEMM/GEMV.
// And SwiGLU's backward (width pruning's Taylor pass).

struct BlockParams {
    float* X;        // row r at X + r * ld
    const float* P;  // dense rows x cols
    int rows, cols, ld;
};

extern "C" __global__ void __launch_bounds__(256) add_block(BlockParams p) {
    const long long total = (long long)p.rows * p.cols;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < total; i += (long long)gridDim.x * blockDim.x) {
        const int r = (int)(i / p.cols), c = (int)(i % p.cols);
        p.X[(size_t)r * p.ld + c] += p.P[i];
    }
}

extern "C" __global__ void __launch_bounds__(256) set_rows(BlockParams p) {
    const long long total = (long long)p.rows * p.cols;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < total; i += (long long)gridDim.x * blockDim.x) {
        const int r = (int)(i / p.cols), c = (int)(i % p.cols);
        p.X[(size_t)r * p.ld + c] = p.P[i];
    }
}

struct SwigluBackParams {
    const float* A;   // gate pre-activation
    const float* B;   // up pre-activation
    const float* dH;  // gradient of h = SiLU(a) * b
    float* dA;
    float* dB;
    long long n;
};

// SwiGLU backward: da = dh·b·σ(a)·(1 + a·(1 − σ(a))), db = dh·SiLU(a).
extern "C" __global__ void __launch_bounds__(256) swiglu_backward(SwigluBackParams p) {
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < p.n; i += (long long)gridDim.x * blockDim.x) {
        const float a = p.A[i], b = p.B[i], g = p.dH[i];
        const float sg = 1.0f / (1.0f + expf(-a));
        p.dA[i] = g * b * sg * (1.0f + a * (1.0f - sg));
        p.dB[i] = g * a * sg;
    }
}

// Layouts shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(BlockParams) == 32, "BlockParams layout");
static_assert(sizeof(SwigluBackParams) == 48, "SwigluBackParams layout");
