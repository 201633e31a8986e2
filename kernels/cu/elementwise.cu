// Elementwise block ops on strided f32 windows: add a parameter block (position embeddings),
// set rows from a parameter vector (class and register tokens). Bias, GELU, LayerScale and residual
// adds are fused into the GEMM/GEMV epilogues (common.cuh), SiLU·mul into the DUAL GEMM/GEMV.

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

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(BlockParams) == 32, "BlockParams layout");
