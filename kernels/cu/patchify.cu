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

// An 8-bit RGB image (HWC, already at the towers' size) to each tower's normalised CHW planes,
// stacked: what the host's preprocessing writes (image/preprocess.rs), so that only the bytes
// cross the bus (a quarter of one tower's floats). The same IEEE operations in the same order,
// to-tensor's u8 / 255 then normalize's (x - mean) / std, give the host's bits.
constexpr int NORM_MAX_TOWERS = 4;
struct NormRgbParams {
    const unsigned char* rgb;  // hw * 3 bytes
    float* out;                // [towers * 3][hw]
    int hw, towers;
    float mean[NORM_MAX_TOWERS * 3], std[NORM_MAX_TOWERS * 3];
};

extern "C" __global__ void __launch_bounds__(256) normalize_rgb8(NormRgbParams p) {
    for (int i = blockIdx.x * blockDim.x + threadIdx.x; i < p.hw; i += gridDim.x * blockDim.x) {
        float x[3];
#pragma unroll
        for (int c = 0; c < 3; ++c) x[c] = __fdiv_rn((float)p.rgb[(size_t)i * 3 + c], 255.0f);
        // Unrolled over the most towers, so the parameters are indexed statically (no local copy).
#pragma unroll
        for (int t = 0; t < NORM_MAX_TOWERS; ++t)
#pragma unroll
            for (int c = 0; c < 3; ++c)
                if (t < p.towers)
                    p.out[(size_t)(t * 3 + c) * p.hw + i] = __fdiv_rn(__fsub_rn(x[c], p.mean[t * 3 + c]), p.std[t * 3 + c]);
    }
}

// Layouts shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(PatchParams) == 32, "PatchParams layout");
static_assert(sizeof(NormRgbParams) == 120, "NormRgbParams layout");
