// Softmax attention over f32 Q/K/V rows (heads are contiguous head_dim blocks of each row; GQA by
// integer head groups). Prefill and the towers: flash-style, one block per (16 query rows, head), key
// tiles of 32 in shared memory, online softmax, 4 query rows per warp (a lane per key for Q·Kᵀ, a lane
// per output dim for P·V). Decode (one query row): split over the keys (flash-decoding), one block per
// (head, split), and a combine kernel. Scores and statistics in f32; exp is the precise expf.

struct AttnParams {
    const float* Q;
    const float* K;
    const float* V;
    float* O;        // dense rows of heads * hd
    float* part_o;   // decode splits: [heads][splits][hd]
    float* part_ml;  // decode splits: [heads][splits][2] = (max, sum)
    int q_rows, kv_rows, heads, kv_heads, hd;
    int ldq, ldk, ldv, ldo;
    int causal, causal_off;  // causal: query row i sees keys 0 ..= causal_off + i
    int splits, chunk;
    float scale;
};

template <int DPL>
VLA_DEVICE void attn_prefill_body(const AttnParams& p, float* sm) {
    constexpr int RW = 4, NW = 4, BQ = RW * NW, BKV = 32;
    const int hd = p.hd;
    float* Qs = sm;                  // [BQ][hd]
    float* Ks = Qs + BQ * hd;        // [BKV][hd + 1]
    float* Vs = Ks + BKV * (hd + 1); // [BKV][hd]
    const int h = blockIdx.y, kvh = h / (p.heads / p.kv_heads);
    const int i0 = blockIdx.x * BQ;
    const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;

    for (int idx = tid; idx < BQ * hd; idx += NW * 32) {
        const int r = idx / hd, d = idx - r * hd, i = i0 + r;
        Qs[idx] = i < p.q_rows ? p.Q[(size_t)i * p.ldq + h * hd + d] : 0.0f;
    }
    const int last = min(i0 + BQ, p.q_rows) - 1;
    const int kv_end = p.causal ? min(p.kv_rows, p.causal_off + last + 1) : p.kv_rows;

    float m[RW], l[RW], o[RW][DPL];
#pragma unroll
    for (int r = 0; r < RW; ++r) {
        m[r] = -VLA_INF;
        l[r] = 0.0f;
#pragma unroll
        for (int dd = 0; dd < DPL; ++dd) o[r][dd] = 0.0f;
    }
    const bool vec = (hd & 3) == 0;

    for (int j0 = 0; j0 < kv_end; j0 += BKV) {
        __syncthreads();
        for (int idx = tid; idx < BKV * hd; idx += NW * 32) {
            const int jj = idx / hd, d = idx - jj * hd, j = j0 + jj;
            float kv = 0.0f, vv = 0.0f;
            if (j < kv_end) {
                kv = p.K[(size_t)j * p.ldk + kvh * hd + d];
                vv = p.V[(size_t)j * p.ldv + kvh * hd + d];
            }
            Ks[jj * (hd + 1) + d] = kv;
            Vs[jj * hd + d] = vv;
        }
        __syncthreads();

        const int j = j0 + lane;
        float s[RW];
#pragma unroll
        for (int r = 0; r < RW; ++r) s[r] = 0.0f;
        const float* kr = Ks + lane * (hd + 1);
        const float* qw = Qs + warp * RW * hd;
        if (vec) {
            for (int d = 0; d < hd; d += 4) {
                const float k0 = kr[d], k1 = kr[d + 1], k2 = kr[d + 2], k3 = kr[d + 3];
#pragma unroll
                for (int r = 0; r < RW; ++r) {
                    const float4 q = *reinterpret_cast<const float4*>(qw + r * hd + d);
                    s[r] = fmaf(q.x, k0, s[r]);
                    s[r] = fmaf(q.y, k1, s[r]);
                    s[r] = fmaf(q.z, k2, s[r]);
                    s[r] = fmaf(q.w, k3, s[r]);
                }
            }
        } else {
            for (int d = 0; d < hd; ++d) {
                const float kd = kr[d];
#pragma unroll
                for (int r = 0; r < RW; ++r) s[r] = fmaf(qw[r * hd + d], kd, s[r]);
            }
        }
#pragma unroll
        for (int r = 0; r < RW; ++r) {
            const int i = i0 + warp * RW + r;
            const int vis = p.causal ? p.causal_off + i + 1 : p.kv_rows;
            const float sc = (i < p.q_rows && j < kv_end && j < vis) ? s[r] * p.scale : -VLA_INF;
            const float mnew = fmaxf(m[r], warp_max(sc));
            const float pr = sc == -VLA_INF ? 0.0f : expf(sc - mnew);
            const float corr = m[r] == -VLA_INF ? 0.0f : expf(m[r] - mnew);
            l[r] = l[r] * corr + warp_sum(pr);
            m[r] = mnew;
#pragma unroll
            for (int dd = 0; dd < DPL; ++dd) o[r][dd] *= corr;
            s[r] = pr;
        }
        const int jn = min(BKV, kv_end - j0);
        for (int jj = 0; jj < jn; ++jj) {
            float vr[DPL];
#pragma unroll
            for (int dd = 0; dd < DPL; ++dd) {
                const int d = lane + 32 * dd;
                vr[dd] = d < hd ? Vs[jj * hd + d] : 0.0f;
            }
#pragma unroll
            for (int r = 0; r < RW; ++r) {
                const float pj = __shfl_sync(0xffffffffu, s[r], jj);
#pragma unroll
                for (int dd = 0; dd < DPL; ++dd) o[r][dd] = fmaf(pj, vr[dd], o[r][dd]);
            }
        }
    }
#pragma unroll
    for (int r = 0; r < RW; ++r) {
        const int i = i0 + warp * RW + r;
        if (i < p.q_rows) {
            const float inv = 1.0f / l[r];
#pragma unroll
            for (int dd = 0; dd < DPL; ++dd) {
                const int d = lane + 32 * dd;
                if (d < hd) p.O[(size_t)i * p.ldo + h * hd + d] = o[r][dd] * inv;
            }
        }
    }
}

#define VLA_ATTN(name, DPL)                                                    \
    extern "C" __global__ void __launch_bounds__(128) name(AttnParams p) {    \
        extern __shared__ __align__(16) float sm_attn[];                       \
        attn_prefill_body<DPL>(p, sm_attn);                                    \
    }

VLA_ATTN(attn_prefill_d32, 1)
VLA_ATTN(attn_prefill_d64, 2)
VLA_ATTN(attn_prefill_d96, 3)
VLA_ATTN(attn_prefill_d128, 4)
VLA_ATTN(attn_prefill_d256, 8)

VLA_DEVICE float block_max(float v, float* sh) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nw = blockDim.x >> 5;
    v = warp_max(v);
    __syncthreads();
    if (lane == 0) sh[warp] = v;
    __syncthreads();
    float t = lane < nw ? sh[lane] : -VLA_INF;
    return warp_max(t);
}

// One query row (decode). Grid (heads, splits), 128 threads; dynamic smem: hd + chunk floats.
extern "C" __global__ void __launch_bounds__(128) attn_decode(AttnParams p) {
    extern __shared__ __align__(16) float sm_dec[];
    __shared__ float red[32];
    const int hd = p.hd;
    float* qs = sm_dec;
    float* sc = sm_dec + hd;
    const int h = blockIdx.x, s = blockIdx.y, kvh = h / (p.heads / p.kv_heads);
    const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
    const int vis = p.causal ? min(p.kv_rows, p.causal_off + 1) : p.kv_rows;
    const int jb = s * p.chunk, je = min(vis, jb + p.chunk);
    const int n = max(0, je - jb);
    for (int d = tid; d < hd; d += 128) qs[d] = p.Q[h * hd + d];
    __syncthreads();
    // Each warp takes 4 keys at a time (all their loads in flight before the reductions).
    for (int j0 = 4 * warp; j0 < n; j0 += 16) {
        float a[4];
#pragma unroll
        for (int u = 0; u < 4; ++u) {
            a[u] = 0.0f;
            if (j0 + u < n) {
                const float* kr = p.K + (size_t)(jb + j0 + u) * p.ldk + kvh * hd;
                for (int d = lane; d < hd; d += 32) a[u] = fmaf(qs[d], kr[d], a[u]);
            }
        }
#pragma unroll
        for (int u = 0; u < 4; ++u) {
            const float s = warp_sum(a[u]);
            if (lane == 0 && j0 + u < n) sc[j0 + u] = s * p.scale;
        }
    }
    __syncthreads();
    float mx = -VLA_INF;
    for (int jj = tid; jj < n; jj += 128) mx = fmaxf(mx, sc[jj]);
    mx = block_max(mx, red);
    float sum = 0.0f;
    for (int jj = tid; jj < n; jj += 128) {
        const float e = expf(sc[jj] - mx);
        sc[jj] = e;
        sum += e;
    }
    sum = block_sum(sum, red);  // its barriers also publish sc
    for (int d = tid; d < hd; d += 128) {
        const float* vc = p.V + (size_t)jb * p.ldv + kvh * hd + d;
        float a0 = 0.0f, a1 = 0.0f, a2 = 0.0f, a3 = 0.0f;
        int jj = 0;
        for (; jj + 3 < n; jj += 4) {
            a0 = fmaf(sc[jj], vc[(size_t)jj * p.ldv], a0);
            a1 = fmaf(sc[jj + 1], vc[(size_t)(jj + 1) * p.ldv], a1);
            a2 = fmaf(sc[jj + 2], vc[(size_t)(jj + 2) * p.ldv], a2);
            a3 = fmaf(sc[jj + 3], vc[(size_t)(jj + 3) * p.ldv], a3);
        }
        for (; jj < n; ++jj) a0 = fmaf(sc[jj], vc[(size_t)jj * p.ldv], a0);
        const float acc = (a0 + a1) + (a2 + a3);
        if (p.splits == 1) {
            p.O[h * hd + d] = acc / sum;
        } else {
            p.part_o[((size_t)h * p.splits + s) * hd + d] = acc;
        }
    }
    if (p.splits > 1 && tid == 0) {
        p.part_ml[((size_t)h * p.splits + s) * 2] = n > 0 ? mx : -VLA_INF;
        p.part_ml[((size_t)h * p.splits + s) * 2 + 1] = n > 0 ? sum : 0.0f;
    }
}

// Merges the decode splits of each head. Grid (heads), 128 threads.
extern "C" __global__ void __launch_bounds__(128) attn_combine(AttnParams p) {
    const int h = blockIdx.x, hd = p.hd;
    const float* ml = p.part_ml + (size_t)h * p.splits * 2;
    float M = -VLA_INF;
    for (int s = 0; s < p.splits; ++s)
        if (ml[2 * s + 1] > 0.0f) M = fmaxf(M, ml[2 * s]);
    float den = 0.0f;
    for (int s = 0; s < p.splits; ++s)
        if (ml[2 * s + 1] > 0.0f) den += expf(ml[2 * s] - M) * ml[2 * s + 1];
    for (int d = threadIdx.x; d < hd; d += blockDim.x) {
        float num = 0.0f;
        for (int s = 0; s < p.splits; ++s)
            if (ml[2 * s + 1] > 0.0f) num += expf(ml[2 * s] - M) * p.part_o[((size_t)h * p.splits + s) * hd + d];
        p.O[h * hd + d] = num / den;
    }
}

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(AttnParams) == 104, "AttnParams layout");
