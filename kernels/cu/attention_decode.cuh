// The decode attention's shared part (one query row, split over the keys): the parameter block,
// the splits' merge and the warp-parallel body. Compiled in front of attention.cu, and in front of
// gemv_sm90.cu, whose TMA decode chain runs the attention as its first phase (one launch fewer a
// layer). The body takes its (head, split) as arguments, so a persistent kernel can walk the tasks.

struct AttnParams {
    const float* Q;
    const float* K;
    const float* V;
    float* O;        // dense rows of heads * hd
    float* part_o;   // decode splits: [heads][splits][hd]; attn_tc key splits: [splits][q_rows][heads][hd]
    float* part_ml;  // decode splits: [heads][splits][2] = (max, sum); attn_tc: [splits][q_rows][heads][2]
    unsigned int* ticket;  // warp decode kernels: per-head count of finished splits (0 between launches), or null
    int q_rows, kv_rows, heads, kv_heads, hd;
    int ldq, ldk, ldv, ldo;
    int causal, causal_off;  // causal: query row i sees keys 0 ..= causal_off + i
    int splits, chunk;
    float scale;
    int kv_ready;  // warp decode kernels: key/value rows complete before the kernel before started
    int pad;
    const bf16_t* K16;  // attn_tc16_*: K and V rounded to bf16 (row strides ldk, ldv), else null
    const bf16_t* V16;
    bf16_t* O16;  // attn_tc*, one split: O also as bf16 rows of ldo (the o product's operand), else null
};

// A block of G groups of NT threads (G = 1: the whole block) synchronizes group g alone: a named
// barrier of its own (1 + g; 0 is __syncthreads'), so one group's task does not wait for another's.
template <int G, int NT>
VLA_DEVICE void group_sync(int g) {
    if (G == 1) __syncthreads();
    else asm volatile("bar.sync %0, %1;\n" ::"r"(1 + g), "n"(NT) : "memory");
}

// Merges the decode splits of head h (the threads of group g of G, NT each, over the head dims).
// The partials may come from other blocks of the same launch: read through L2 (__ldcg), never a
// stale L1 line.
template <int G = 1, int NT = 0>
VLA_DEVICE void attn_combine_head(const AttnParams& p, int h, int g = 0) {
    const int nt = G == 1 ? (int)blockDim.x : NT;
    const int hd = p.hd, tid = threadIdx.x - g * nt;
    const float* ml = p.part_ml + (size_t)h * p.splits * 2;
    const float* po = p.part_o + (size_t)h * p.splits * hd;
    // One split per thread (the host allows at most 128 splits, the warp kernels 64): every
    // split's (max, denominator) is loaded at once and its weight computed once, then each dim
    // sums over the splits with 8 loads in flight. A loop that loaded and used one split at a time
    // made a chain of dependent L2 reads as long as the splits (27 for a 10-head layer at ctx 281).
    __shared__ float se_[G][128], sl_[G][128], red_[G][32];
    float *se = se_[g], *sl = sl_[g], *red = red_[g];
    float m = -VLA_INF, l = 0.0f;
    if (tid < p.splits) {
        m = __ldcg(ml + 2 * tid);
        l = __ldcg(ml + 2 * tid + 1);
    }
    float M;
    if (G == 1) {
        M = block_max(l > 0.0f ? m : -VLA_INF, red);
    } else {  // block_max over the group
        const int lane = tid & 31, warp = tid >> 5;
        const float v = warp_max(l > 0.0f ? m : -VLA_INF);
        if (lane == 0) red[warp] = v;
        group_sync<G, NT>(g);
        M = warp_max(lane < NT / 32 ? red[lane] : -VLA_INF);
    }
    if (tid < p.splits) {
        se[tid] = l > 0.0f ? expf(m - M) : 0.0f;
        sl[tid] = l;
    }
    group_sync<G, NT>(g);
    float den = 0.0f;
    for (int s = 0; s < p.splits; ++s)
        if (sl[s] > 0.0f) den += se[s] * sl[s];
    for (int d = tid; d < hd; d += nt) {
        float num = 0.0f;
        int s = 0;
        for (; s + 8 <= p.splits; s += 8) {
            float o[8];
#pragma unroll
            for (int u = 0; u < 8; ++u) o[u] = __ldcg(po + (size_t)(s + u) * hd + d);
#pragma unroll
            for (int u = 0; u < 8; ++u)
                if (sl[s + u] > 0.0f) num += se[s + u] * o[u];
        }
        for (; s < p.splits; ++s)
            if (sl[s] > 0.0f) num += se[s] * __ldcg(po + (size_t)s * hd + d);
        p.O[h * hd + d] = num / den;
    }
}

// DPL consecutive floats (one 4-, 8- or 16-byte load; the host checks the alignment).
template <int DPL>
VLA_DEVICE void ld_dpl(const float* p, float* v) {
    if (DPL == 4) {
        const float4 a = __ldg(reinterpret_cast<const float4*>(p));
        v[0] = a.x; v[1] = a.y; v[2] = a.z; v[3] = a.w;
    } else if (DPL == 2) {
        const float2 a = __ldg(reinterpret_cast<const float2*>(p));
        v[0] = a.x; v[1] = a.y;
    } else {
#pragma unroll
        for (int d = 0; d < DPL; ++d) v[d] = __ldg(p + d);
    }
}

// ld_dpl where `on`, into the same registers (which keep their value where not): a row loaded in
// one of two passes then needs no second set of registers to choose from.
template <int DPL>
VLA_DEVICE void ld_dpl_if(bool on, const float* p, float* v) {
    const unsigned o = on;
    if (DPL == 4) {
        asm volatile("{\n.reg .pred q;\nsetp.ne.u32 q, %4, 0;\n@q ld.global.nc.v4.f32 {%0, %1, %2, %3}, [%5];\n}\n"
                     : "+f"(v[0]), "+f"(v[1]), "+f"(v[2]), "+f"(v[3])
                     : "r"(o), "l"(p));
    } else if (DPL == 2) {
        asm volatile("{\n.reg .pred q;\nsetp.ne.u32 q, %2, 0;\n@q ld.global.nc.v2.f32 {%0, %1}, [%3];\n}\n"
                     : "+f"(v[0]), "+f"(v[1])
                     : "r"(o), "l"(p));
    } else {
#pragma unroll
        for (int d = 0; d < DPL; ++d)
            asm volatile("{\n.reg .pred q;\nsetp.ne.u32 q, %1, 0;\n@q ld.global.nc.f32 %0, [%2];\n}\n"
                         : "+f"(v[d])
                         : "r"(o), "l"(p + d));
    }
}

// Rows j0 .. j0 + KU - 1 of K and V (lane l: its DPL dims) into kv and vv: the first pass (`early`)
// zeros every row and loads those below `ready` (and je), the second loads the rest below je.
// (asm volatile: the first pass's loads stay ahead of the wait between the passes.)
template <int DPL, int KU>
VLA_DEVICE void attn_decode_rows(const AttnParams& p, int j0, int je, int ready, bool early, int kvh, int d0,
                                 float (&kv)[KU][DPL], float (&vv)[KU][DPL]) {
    constexpr int HD = DPL * 32;
#pragma unroll
    for (int u = 0; u < KU; ++u) {
        const int j = j0 + u;
        if (early) {
#pragma unroll
            for (int d = 0; d < DPL; ++d) kv[u][d] = vv[u][d] = 0.0f;
        }
        const bool on = j < je && (early ? j < ready : j >= ready);
        const size_t r = on ? (size_t)j : 0;  // no address past the rows is formed
        ld_dpl_if<DPL>(on, p.K + r * p.ldk + kvh * HD + d0, kv[u]);
        ld_dpl_if<DPL>(on, p.V + r * p.ldv + kvh * HD + d0, vv[u]);
    }
}

// The softmax merge of N partial results in order (each a maximum m, a denominator l and an
// unnormalized sum o; l = 0: no key): the common maximum M, the denominator and the sum over it.
template <int N>
VLA_DEVICE void merge_parts(const float (&m)[N], const float (&l)[N], const float (&o)[N], float& M, float& den,
                            float& num) {
    M = -VLA_INF;
#pragma unroll
    for (int i = 0; i < N; ++i)
        if (l[i] > 0.0f) M = fmaxf(M, m[i]);
    den = num = 0.0f;
#pragma unroll
    for (int i = 0; i < N; ++i) {
        if (l[i] > 0.0f) {
            const float e = expf(m[i] - M);
            den = fmaf(e, l[i], den);
            num = fmaf(e, o[i], num);
        }
    }
}

// Split s of head h of one query row (decode), head dim 32·DPL (≤ 128), by a block of NW warps,
// each an online softmax over every NW-th group of KU keys of the split's chunk, lane l holding
// dims DPL·l .. DPL·l + DPL - 1 (one vector load per key row and lane, a warp reads whole rows;
// 2·KU loads in flight per lane; the stand-alone kernels' 4 × 8 take a typical split's 32 keys in
// one round); the warps merge in shared memory. O when splits = 1; else each split's unnormalized
// sum and (max, denominator), merged into O by the head's last block (`ticket` set) or by
// attn_combine; with CL, into `cl` instead (HD sums, then max and denominator: this block's shared
// memory, which the cluster kernel's merge reads). A block that runs several tasks needs a
// __syncthreads between them (their shared buffers are reused). The bits depend on NW and KU (the
// order of the sums).
// With G > 1 the block is G groups of NW warps, group g running this task on its own (its own
// shared buffers and named barrier): the bits are the NW-warp block's. TRIG: the block lets the
// next kernel launch right after its wait.
template <int DPL, int NW = 4, int KU = 8, bool CL = false, int G = 1, bool TRIG = false>
VLA_DEVICE void attn_decode_warp_task(const AttnParams& p, int h, int s, float* cl = nullptr, int g = 0) {
    constexpr int HD = DPL * 32;
    static_assert(NW * 32 >= HD, "the merge takes one thread a dim");
    static_assert(G == 1 || !CL, "the cluster kernel's merge reads the whole block's buffer");
    __shared__ float wm_[G][NW], wl_[G][NW];
    __shared__ float wacc_[G][NW][HD];
    float *wm = wm_[g], *wl = wl_[g];
    float(*wacc)[HD] = wacc_[g];
    const int kvh = h / (p.heads / p.kv_heads);
    const int tid = threadIdx.x - g * NW * 32, lane = tid & 31, warp = tid >> 5;
    const int vis = p.causal ? min(p.kv_rows, p.causal_off + 1) : p.kv_rows;
    const int jb = s * p.chunk, je = min(vis, jb + p.chunk);
    const int d0 = lane * DPL;
    float q[DPL], acc[DPL];
#pragma unroll
    for (int d = 0; d < DPL; ++d) acc[d] = 0.0f;
    float m = -VLA_INF, l = 0.0f;
    // One round: the online softmax over keys j0 .. j0 + KU - 1 (those below je).
    auto round = [&](int j0, const float (&kv)[KU][DPL], const float (&vv)[KU][DPL]) {
        float sc[KU];
#pragma unroll
        for (int u = 0; u < KU; ++u) {
            float a = 0.0f;
#pragma unroll
            for (int d = 0; d < DPL; ++d) a = fmaf(q[d], kv[u][d], a);
            sc[u] = a;
        }
#pragma unroll
        for (int u = 0; u < KU; ++u) sc[u] = warp_sum(sc[u]) * p.scale;
        float mx = m;
#pragma unroll
        for (int u = 0; u < KU; ++u)
            if (j0 + u < je) mx = fmaxf(mx, sc[u]);
        const float corr = expf(m - mx);  // j0 < je: mx is finite; m = -inf gives 0
        l *= corr;
#pragma unroll
        for (int d = 0; d < DPL; ++d) acc[d] *= corr;
#pragma unroll
        for (int u = 0; u < KU; ++u) {
            if (j0 + u < je) {
                const float e = expf(sc[u] - mx);
                l += e;
#pragma unroll
                for (int d = 0; d < DPL; ++d) acc[d] = fmaf(e, vv[u][d], acc[d]);
            }
        }
        m = mx;
    };
    // The first round's cached rows (complete before the kernel before, which is still writing
    // q, k and v) load before the wait, so their memory latency overlaps that kernel's tail; q and
    // the newer rows after it (launched programmatically on Hopper).
    const int j1 = jb + warp * KU;
    {
        float kv[KU][DPL], vv[KU][DPL];
        attn_decode_rows<DPL, KU>(p, j1, je, p.kv_ready, true, kvh, d0, kv, vv);
        pdl_wait();
        if (TRIG) pdl_trigger();
        VLA_STAMP(1);
        ld_dpl<DPL>(p.Q + h * HD + d0, q);
        attn_decode_rows<DPL, KU>(p, j1, je, p.kv_ready, false, kvh, d0, kv, vv);
        if (j1 < je) round(j1, kv, vv);
        VLA_STAMP(4);
    }
    for (int j0 = j1 + NW * KU; j0 < je; j0 += NW * KU) {
        float kv[KU][DPL], vv[KU][DPL];
        attn_decode_rows<DPL, KU>(p, j0, je, je, true, kvh, d0, kv, vv);
        round(j0, kv, vv);
    }
    if (lane == 0) {
        wm[warp] = m;
        wl[warp] = l;
    }
#pragma unroll
    for (int d = 0; d < DPL; ++d) wacc[warp][d0 + d] = acc[d];
    group_sync<G, NW * 32>(g);
    VLA_STAMP(5);
    if (tid < HD) {
        float pm[NW], pl[NW], po[NW], M, den, num;
#pragma unroll
        for (int w = 0; w < NW; ++w) {
            pm[w] = wm[w];
            pl[w] = wl[w];
            po[w] = wacc[w][tid];
        }
        merge_parts<NW>(pm, pl, po, M, den, num);
        if (p.splits == 1) {
            p.O[h * HD + tid] = num / den;
        } else {
            // The split's partial: the sums, then (max, denominator).
            float* po = CL ? cl : p.part_o + ((size_t)h * p.splits + s) * HD;
            float* pml = CL ? cl + HD : p.part_ml + ((size_t)h * p.splits + s) * 2;
            po[tid] = num;
            if (tid == 0) {
                pml[0] = den > 0.0f ? M : -VLA_INF;
                pml[1] = den;
            }
        }
    }
    if (CL || p.splits == 1 || !p.ticket) return;
    // The head's last split to finish merges all of them (no second launch): each block publishes
    // its partial before taking a ticket; the last one resets the count for the next launch.
    __shared__ bool last_[G];
    __threadfence();
    group_sync<G, NW * 32>(g);
    if (tid == 0) {
        last_[g] = atomicAdd(p.ticket + h, 1u) == (unsigned)p.splits - 1;
        if (last_[g]) p.ticket[h] = 0;
    }
    group_sync<G, NW * 32>(g);
    if (!last_[g]) return;
    __threadfence();
    attn_combine_head<G, NW * 32>(p, h, g);
}

// Every (head, split) task of `p`, walked over a persistent grid's blocks (the decode chains'
// attention phase); the caller's grid barrier after it makes O whole.
// With G groups of NW warps a block (the wide chain's 4 × 8), each group walks its own tasks.
template <int DPL, int NW, int KU, int G = 1>
VLA_DEVICE void attn_decode_tasks(const AttnParams& p) {
    const int tasks = p.heads * p.splits;
    const int g = G == 1 ? 0 : (int)threadIdx.x / (NW * 32);
    for (int t = blockIdx.x * G + g; t < tasks; t += gridDim.x * G) {
        group_sync<G, NW * 32>(g);  // the task's shared buffers, reused
        attn_decode_warp_task<DPL, NW, KU, false, G>(p, t / p.splits, t % p.splits, nullptr, g);
    }
}
