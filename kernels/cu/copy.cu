// Strided 2-D copy of f32 rows (tower features into the fused matrix, projector output into the
// decoder sequence), a fill used to poison buffers in tests, and the clock stamps that split a
// replayed action into its phases.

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

struct StampParams {
    u32* D;  // the stamp's low half at D[2 * slot], its high half after it
    int slot, pad;
};

// One thread: the global nanosecond clock, once the work before this launch is done.
extern "C" __global__ void stamp_clock(StampParams p) {
    u64 t;
    asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
    p.D[2 * p.slot] = (u32)t;
    p.D[2 * p.slot + 1] = (u32)(t >> 32);
}

// Uniform random bf16 values in [-scale, scale) from a counter hash (benchmark weights made on the
// device: no 13 GB upload).
struct RandParams {
    bf16_t* D;
    long long n;
    u64 seed;
    float scale;
};

VLA_DEVICE u32 mix32(u64 x) {
    x ^= x >> 33;
    x *= 0xff51afd7ed558ccdULL;
    x ^= x >> 33;
    x *= 0xc4ceb9fe1a85ec53ULL;
    x ^= x >> 33;
    return (u32)x;
}

extern "C" __global__ void __launch_bounds__(256) fill_random_bf16(RandParams p) {
    for (long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x; i < p.n; i += (long long)gridDim.x * blockDim.x) {
        const float u = (float)(mix32(p.seed + (u64)i * 0x9E3779B97F4A7C15ULL) >> 8) * (1.0f / 16777216.0f);
        const float v = (2.0f * u - 1.0f) * p.scale;
        bf16_t r;
        asm("cvt.rn.bf16.f32 %0, %1;" : "=h"(r) : "f"(v));
        p.D[i] = r;
    }
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(CopyParams) == 32, "CopyParams layout");
static_assert(sizeof(FillParams) == 24, "FillParams layout");
static_assert(sizeof(RandParams) == 32, "RandParams layout");
static_assert(sizeof(StampParams) == 16, "StampParams layout");
