// Strided 2-D copy of f32 rows (tower features into the fused matrix, projector output into the
// decoder sequence), and a fill used to poison buffers in tests.

struct CopyParams {
    const float* S;  // row r at S + r * lds
    float* D;        // row r at D + r * ldd
    int rows, cols, lds, ldd;
};

extern "C" __global__ void __launch_bounds__(256) copy2d(CopyParams p) {
    const long long total = (long long)p.rows * p.cols;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < total; i += (long long)gridDim.x * blockDim.x) {
        const int r = (int)(i / p.cols), c = (int)(i % p.cols);
        p.D[(size_t)r * p.ldd + c] = p.S[(size_t)r * p.lds + c];
    }
}

struct FillParams {
    u32* D;
    long long n;
    u32 value;
};

extern "C" __global__ void __launch_bounds__(256) fill_u32(FillParams p) {
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < p.n; i += (long long)gridDim.x * blockDim.x)
        p.D[i] = p.value;
}
