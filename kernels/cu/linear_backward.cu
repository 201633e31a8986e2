// Backward of a linear layer y = x·Wᵀ for the Taylor importance of width pruning: the input gradient
// dX = dY·W, the weight gradient G += dYᵀ·X (over the tokens of one sample, accumulated across
// samples), and the row/column sums of W ⊙ G that the group scores are made of.
//
// The products are f32 SIMT (64×64 output tile, 16-deep K slices in shared memory, 4×4 outputs per
// thread): the gradients stay f32 end to end, and the whole calibration pass is a few hundred TFLOP
// at most, so tensor cores would buy seconds, not minutes. Operands are addressed through (row,
// column) strides, so one kernel body serves dY·W (A row-major) and dYᵀ·X (A transposed).

struct MmParams {
    const float* A;   // element (i, t) at A[i * a_rs + t * a_cs]
    const void* B;    // element (t, j) at B[t * b_rs + j * b_cs]; bf16 (mm_grad_input) or f32
    float* C;         // element (i, j) at C[i * ldc + j]
    long long a_rs, a_cs, b_rs, b_cs;
    int m, n, k, ldc;
    int accumulate;   // C += A·B instead of C = A·B
    int pad;
};

#define MM_BM 64
#define MM_BN 64
#define MM_BK 16

template <typename TB>
VLA_DEVICE float load_b(const void* b, long long idx);
template <>
VLA_DEVICE float load_b<float>(const void* b, long long idx) { return ((const float*)b)[idx]; }
template <>
VLA_DEVICE float load_b<bf16_t>(const void* b, long long idx) { return bf16_to_f32(((const bf16_t*)b)[idx]); }

template <typename TB>
VLA_DEVICE void mm_body(const MmParams& p) {
    __shared__ float As[MM_BK][MM_BM + 4];
    __shared__ float Bs[MM_BK][MM_BN + 4];
    const int tid = threadIdx.x, tx = tid & 15, ty = tid >> 4;
    const int i0 = blockIdx.y * MM_BM, j0 = blockIdx.x * MM_BN;
    float acc[4][4] = {};
    for (int t0 = 0; t0 < p.k; t0 += MM_BK) {
        // 1024 elements of each tile, 4 per thread; walk along whichever index is contiguous in memory.
#pragma unroll
        for (int r = 0; r < 4; ++r) {
            const int e = tid + r * 256;
            int i, t;
            if (p.a_cs == 1) { i = e / MM_BK; t = e % MM_BK; } else { t = e / MM_BM; i = e % MM_BM; }
            const int gi = i0 + i, gt = t0 + t;
            As[t][i] = (gi < p.m && gt < p.k) ? p.A[gi * p.a_rs + gt * p.a_cs] : 0.0f;
            int j;
            if (p.b_cs == 1) { t = e / MM_BN; j = e % MM_BN; } else { j = e / MM_BK; t = e % MM_BK; }
            const int gj = j0 + j, gt2 = t0 + t;
            Bs[t][j] = (gj < p.n && gt2 < p.k) ? load_b<TB>(p.B, gt2 * p.b_rs + gj * p.b_cs) : 0.0f;
        }
        __syncthreads();
#pragma unroll
        for (int t = 0; t < MM_BK; ++t) {
            float a[4], b[4];
#pragma unroll
            for (int r = 0; r < 4; ++r) a[r] = As[t][ty * 4 + r];
#pragma unroll
            for (int c = 0; c < 4; ++c) b[c] = Bs[t][tx * 4 + c];
#pragma unroll
            for (int r = 0; r < 4; ++r)
#pragma unroll
                for (int c = 0; c < 4; ++c) acc[r][c] = fmaf(a[r], b[c], acc[r][c]);
        }
        __syncthreads();
    }
#pragma unroll
    for (int r = 0; r < 4; ++r) {
        const int gi = i0 + ty * 4 + r;
        if (gi >= p.m) continue;
#pragma unroll
        for (int c = 0; c < 4; ++c) {
            const int gj = j0 + tx * 4 + c;
            if (gj >= p.n) continue;
            float* dst = p.C + (size_t)gi * p.ldc + gj;
            *dst = p.accumulate ? *dst + acc[r][c] : acc[r][c];
        }
    }
}

// dX = dY·W (W bf16 [n_out, ld]).
extern "C" __global__ void __launch_bounds__(256) mm_grad_input(MmParams p) { mm_body<bf16_t>(p); }
// G += dYᵀ·X (both f32).
extern "C" __global__ void __launch_bounds__(256) mm_grad_weight(MmParams p) { mm_body<float>(p); }

struct SalienceParams {
    const bf16_t* W;  // row r at W + r * ldw
    const float* G;   // dense rows × cols
    float* row_sum;   // [rows] (salience_rows writes them)
    float* row_abs;
    float* col_sum;   // [cols], zeroed by the host; salience_cols adds into them
    float* col_abs;
    int rows, cols, ldw, rows_per_block;
};

// One block per row: Σ_c W⊙G and Σ_c |W⊙G|.
extern "C" __global__ void __launch_bounds__(256) salience_rows(SalienceParams p) {
    __shared__ float red[32];
    const int r = blockIdx.x;
    const bf16_t* w = p.W + (size_t)r * p.ldw;
    const float* g = p.G + (size_t)r * p.cols;
    float s = 0.0f, a = 0.0f;
    for (int c = threadIdx.x; c < p.cols; c += blockDim.x) {
        const float x = bf16_to_f32(w[c]) * g[c];
        s += x;
        a += fabsf(x);
    }
    s = block_sum(s, red);
    a = block_sum(a, red);
    if (threadIdx.x == 0) {
        p.row_sum[r] = s;
        p.row_abs[r] = a;
    }
}

// A thread per column over `rows_per_block` rows (coalesced along the row), added atomically.
extern "C" __global__ void __launch_bounds__(256) salience_cols(SalienceParams p) {
    const int c = blockIdx.x * blockDim.x + threadIdx.x;
    if (c >= p.cols) return;
    const int r0 = blockIdx.y * p.rows_per_block;
    const int r1 = min(p.rows, r0 + p.rows_per_block);
    float s = 0.0f, a = 0.0f;
    for (int r = r0; r < r1; ++r) {
        const float x = bf16_to_f32(p.W[(size_t)r * p.ldw + c]) * p.G[(size_t)r * p.cols + c];
        s += x;
        a += fabsf(x);
    }
    atomicAdd(p.col_sum + c, s);
    atomicAdd(p.col_abs + c, a);
}

// Layouts shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(MmParams) == 80, "MmParams layout");
static_assert(sizeof(SalienceParams) == 64, "SalienceParams layout");
