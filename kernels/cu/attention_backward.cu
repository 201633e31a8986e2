// Backward of softmax attention (dense rows, GQA: query head h reads KV head h / group), f32, for
// the Taylor importance of width pruning. Two kernels:
//   attn_bwd_dq   per (query tile of 16 rows, head): log-sum-exp over the visible keys, then
//                 P = softmax, dS = P ⊙ (dO·Vᵀ − rowsum(dO ⊙ O)), dQ = scale·dS·K; P and dS go to a
//                 scratch [head][q_row][kv_row] for the second kernel.
//   attn_bwd_dkv  per (key tile of 16 rows, KV head): dV = Σ Pᵀ·dO and dK = scale·Σ dSᵀ·Q over the
//                 query heads of the group and every query row that sees the key.
// Tiles of 16×16 (query, key) pairs, one per thread; rows of head_dim ≤ 128 in shared memory, padded
// by one float so a column walk hits 16 different banks.

struct AttnBwdParams {
    const float* Q;     // [q_rows, heads * hd]
    const float* K;     // [kv_rows, kv_heads * hd]
    const float* V;
    const float* O;     // forward output [q_rows, heads * hd]
    const float* dO;
    float* dQ;
    float* dK;          // [kv_rows, kv_heads * hd]
    float* dV;
    float* P;           // scratch [heads][q_rows][kv_rows]
    float* dS;
    int q_rows, kv_rows, heads, kv_heads, hd;
    int causal;         // 1: query row i sees keys 0..=offset + i
    int offset;
    float scale;
};

#define AB_T 16
#define AB_MAXD 128
#define AB_LD (AB_MAXD + 1)

VLA_DEVICE bool ab_visible(const AttnBwdParams& p, int i, int j) { return !p.causal || j <= p.offset + i; }

// Sum over the 16 lanes of one half-warp.
VLA_DEVICE float half_warp_sum(float v) {
#pragma unroll
    for (int o = 8; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o, 16);
    return v;
}
VLA_DEVICE float half_warp_max(float v) {
#pragma unroll
    for (int o = 8; o > 0; o >>= 1) v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, o, 16));
    return v;
}

// Loads `AB_T` rows of one head (columns h*hd .. h*hd+hd of rows r0.., row width `w`) into `dst`.
VLA_DEVICE void ab_load_rows(float (*dst)[AB_LD], const float* src, int r0, int rows, int w, int col0, int hd) {
    for (int e = threadIdx.x; e < AB_T * hd; e += blockDim.x) {
        const int r = e / hd, d = e % hd;
        dst[r][d] = (r0 + r < rows) ? src[(size_t)(r0 + r) * w + col0 + d] : 0.0f;
    }
}

extern "C" __global__ void __launch_bounds__(256) attn_bwd_dq(AttnBwdParams p) {
    __shared__ float Qs[AB_T][AB_LD], dOs[AB_T][AB_LD], Ks[AB_T][AB_LD], Vs[AB_T][AB_LD];
    __shared__ float DS[AB_T][AB_T + 1];
    __shared__ float lse[AB_T], Dd[AB_T];
    const int h = blockIdx.y, kvh = h / (p.heads / p.kv_heads);
    const int i0 = blockIdx.x * AB_T, hd = p.hd;
    const int qw = p.heads * hd, kw = p.kv_heads * hd;
    const int qi = threadIdx.x >> 4, kj = threadIdx.x & 15;  // this thread's (query, key) pair
    const int gi = i0 + qi;
    ab_load_rows(Qs, p.Q, i0, p.q_rows, qw, h * hd, hd);
    ab_load_rows(dOs, p.dO, i0, p.q_rows, qw, h * hd, hd);
    __syncthreads();
    // D_i = dO_i · O_i (16 lanes per row).
    {
        float s = 0.0f;
        if (gi < p.q_rows)
            for (int d = kj; d < hd; d += AB_T) s += dOs[qi][d] * p.O[(size_t)gi * qw + h * hd + d];
        s = half_warp_sum(s);
        if (kj == 0) Dd[qi] = s;
    }
    // Keys any row of the tile sees.
    const int last_row = min(p.q_rows, i0 + AB_T) - 1;
    const int n_keys = p.causal ? min(p.kv_rows, p.offset + last_row + 1) : p.kv_rows;
    // Pass 1: running max and sum of exp per query row.
    float mx = -VLA_INF, sm = 0.0f;
    for (int j0 = 0; j0 < n_keys; j0 += AB_T) {
        __syncthreads();
        ab_load_rows(Ks, p.K, j0, p.kv_rows, kw, kvh * hd, hd);
        __syncthreads();
        const int gj = j0 + kj;
        float s = -VLA_INF;
        if (gi < p.q_rows && gj < n_keys && ab_visible(p, gi, gj)) {
            float acc = 0.0f;
            for (int d = 0; d < hd; ++d) acc = fmaf(Qs[qi][d], Ks[kj][d], acc);
            s = acc * p.scale;
        }
        const float tmax = half_warp_max(s);
        const float nmx = fmaxf(mx, tmax);
        // Every lane joins the shuffles; rows with no visible key yet keep (−inf, 0).
        const float tsum = half_warp_sum((s > -VLA_INF) ? expf(s - nmx) : 0.0f);
        if (nmx > -VLA_INF) {
            sm = sm * expf(mx - nmx) + tsum;
            mx = nmx;
        }
    }
    if (kj == 0) lse[qi] = mx + logf(sm);
    __syncthreads();
    // Pass 2: P, dS, and dQ (thread: query row qi, dims kj, kj+16, ...).
    float dq[AB_MAXD / AB_T] = {};
    for (int j0 = 0; j0 < n_keys; j0 += AB_T) {
        __syncthreads();
        ab_load_rows(Ks, p.K, j0, p.kv_rows, kw, kvh * hd, hd);
        ab_load_rows(Vs, p.V, j0, p.kv_rows, kw, kvh * hd, hd);
        __syncthreads();
        const int gj = j0 + kj;
        float ds = 0.0f;
        if (gi < p.q_rows && gj < n_keys && ab_visible(p, gi, gj)) {
            float sc = 0.0f, dp = 0.0f;
            for (int d = 0; d < hd; ++d) {
                sc = fmaf(Qs[qi][d], Ks[kj][d], sc);
                dp = fmaf(dOs[qi][d], Vs[kj][d], dp);
            }
            const float pr = expf(sc * p.scale - lse[qi]);
            ds = pr * (dp - Dd[qi]);
            const size_t at = ((size_t)h * p.q_rows + gi) * p.kv_rows + gj;
            p.P[at] = pr;
            p.dS[at] = ds;
        }
        DS[qi][kj] = ds;
        __syncthreads();
#pragma unroll
        for (int c = 0; c < AB_MAXD / AB_T; ++c) {
            const int d = kj + c * AB_T;
            if (d < hd) {
                float a = dq[c];
                for (int j = 0; j < AB_T; ++j) a = fmaf(DS[qi][j], Ks[j][d], a);
                dq[c] = a;
            }
        }
    }
    if (gi < p.q_rows) {
#pragma unroll
        for (int c = 0; c < AB_MAXD / AB_T; ++c) {
            const int d = kj + c * AB_T;
            if (d < hd) p.dQ[(size_t)gi * qw + h * hd + d] = dq[c] * p.scale;
        }
    }
}

extern "C" __global__ void __launch_bounds__(256) attn_bwd_dkv(AttnBwdParams p) {
    __shared__ float Qs[AB_T][AB_LD], dOs[AB_T][AB_LD];
    __shared__ float Ps[AB_T][AB_T + 1], DSs[AB_T][AB_T + 1];
    const int g = blockIdx.y, group = p.heads / p.kv_heads;
    const int j0 = blockIdx.x * AB_T, hd = p.hd;
    const int qw = p.heads * hd, kw = p.kv_heads * hd;
    const int kj = threadIdx.x >> 4, lane = threadIdx.x & 15;  // this thread: key kj, dims lane + 16c
    const int gj = j0 + kj;
    float dk[AB_MAXD / AB_T] = {}, dv[AB_MAXD / AB_T] = {};
    // First query row that sees any key of the tile.
    const int i_first = p.causal ? max(0, j0 - p.offset) : 0;
    for (int h = g * group; h < (g + 1) * group; ++h) {
        for (int i0 = (i_first / AB_T) * AB_T; i0 < p.q_rows; i0 += AB_T) {
            __syncthreads();
            ab_load_rows(Qs, p.Q, i0, p.q_rows, qw, h * hd, hd);
            ab_load_rows(dOs, p.dO, i0, p.q_rows, qw, h * hd, hd);
            {
                // Thread (qi = kj-slot, j = lane) loads P and dS of pair (i0 + kj, j0 + lane).
                const int gi = i0 + kj, gjj = j0 + lane;
                const bool ok = gi < p.q_rows && gjj < p.kv_rows && ab_visible(p, gi, gjj);
                const size_t at = ((size_t)h * p.q_rows + gi) * p.kv_rows + gjj;
                Ps[kj][lane] = ok ? p.P[at] : 0.0f;
                DSs[kj][lane] = ok ? p.dS[at] : 0.0f;
            }
            __syncthreads();
#pragma unroll
            for (int c = 0; c < AB_MAXD / AB_T; ++c) {
                const int d = lane + c * AB_T;
                if (d < hd) {
                    float a = dv[c], b = dk[c];
                    for (int qi = 0; qi < AB_T; ++qi) {
                        a = fmaf(Ps[qi][kj], dOs[qi][d], a);
                        b = fmaf(DSs[qi][kj], Qs[qi][d], b);
                    }
                    dv[c] = a;
                    dk[c] = b;
                }
            }
        }
    }
    if (gj < p.kv_rows) {
#pragma unroll
        for (int c = 0; c < AB_MAXD / AB_T; ++c) {
            const int d = lane + c * AB_T;
            if (d < hd) {
                p.dK[(size_t)gj * kw + g * hd + d] = dk[c] * p.scale;
                p.dV[(size_t)gj * kw + g * hd + d] = dv[c];
            }
        }
    }
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(AttnBwdParams) == 112, "AttnBwdParams layout");
