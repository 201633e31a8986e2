// Patch extraction for the patch-embedding GEMM: `channels` channels of a CHW image (from channel
// c0) into patch rows, row-major over the patch grid, each flattened in (c, ky, kx) order (OIHW).

struct PatchParams {
    const float* px;
    float* out;  // [grid*grid][channels*patch*patch]
    int c0, channels, size, patch;
};

extern "C" __global__ void __launch_bounds__(256) patchify(PatchParams p) {
    const int g = p.size / p.patch;
    const int pl = p.channels * p.patch * p.patch;
    const long long total = (long long)g * g * pl;
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < total; i += (long long)gridDim.x * blockDim.x) {
        const int pi = (int)(i / pl), e = (int)(i % pl);
        const int c = e / (p.patch * p.patch), rem = e % (p.patch * p.patch);
        const int ky = rem / p.patch, kx = rem % p.patch;
        const int py = pi / g, pxx = pi % g;
        p.out[i] = p.px[((size_t)(p.c0 + c) * p.size + py * p.patch + ky) * p.size + pxx * p.patch + kx];
    }
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(PatchParams) == 32, "PatchParams layout");
