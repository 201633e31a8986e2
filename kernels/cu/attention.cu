// Softmax attention over f32 Q/K/V rows (heads are contiguous head_dim blocks of each row; GQA by
// integer head groups). Prefill and the towers: the tensor-core flash kernel (`attn_tc_*`, head dims
// up to 128); wider heads: an f32 flash-style kernel, one block per (16 query rows, head), key tiles
// of 32 in shared memory, 4 query rows per warp. Decode (one query row): split over the keys
// (flash-decoding), one block per (head, split), in f32 with the precise expf; head dims 32, 64 and
// 128 take the warp-parallel attn_decode_w* kernels, whose last block per head merges the splits,
// other head dims a combine kernel. The decode's shared part (its parameters, the warp body, the
// splits' merge) is attention_decode.cuh, compiled in front of this file.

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

// Head dims 129..256 only: everything narrower runs on the tensor-core kernel below.
VLA_ATTN(attn_prefill_d256, 8)

// ---- Tensor-core flash attention (prefill and towers, head dims up to 128) ----
// Grid (heads, ceil(q_rows / 64)), 4 warps; each warp owns 16 query rows. Q, K and V tiles are
// rounded to bf16 into shared memory (the reference runs attention in bf16); S = Q·Kᵀ and O = P·V
// on mma.sync m16n8k16 with f32 accumulators; the online softmax keeps f32 row statistics in base 2.
// The S accumulators of two adjacent key n-tiles are exactly the A fragment of P for P·V, so P never
// leaves registers. DP is the head dim padded to a multiple of 16 (zeros beyond hd).

// One 4-column chunk of tile row r (zeros past `valid` rows or `hd` columns).
VLA_DEVICE float4 load_chunk4(const float* src, int ld, int r0, int r, int d, int valid, int hd, bool vec4) {
    float4 x = make_float4(0.0f, 0.0f, 0.0f, 0.0f);
    if (r < valid) {
        const float* sp = src + (size_t)(r0 + r) * ld + d;
        if (vec4 && d + 4 <= hd) {
            x = *reinterpret_cast<const float4*>(sp);
        } else {
            if (d < hd) x.x = sp[0];
            if (d + 1 < hd) x.y = sp[1];
            if (d + 2 < hd) x.z = sp[2];
            if (d + 3 < hd) x.w = sp[3];
        }
    }
    return x;
}

// Rows [r0, r0 + valid) of a head's f32 columns [0, hd) -> 64 bf16 rows of stride SS (zero padded),
// by the block's NTHR threads, 8 loads per thread issued before any is stored: a 128-wide tile in
// one memory latency with 256 threads (two key groups), two with 128.
template <int DP, int NTHR>
VLA_DEVICE void tile_to_bf16(bf16_t* dst, const float* src, int ld, int r0, int valid, int hd, bool vec4) {
    constexpr int SS = DP + 8, CPR = DP / 4, B = 8;
#pragma unroll 1
    for (int c0 = threadIdx.x; c0 < 64 * CPR; c0 += B * NTHR) {
        float4 x[B];
#pragma unroll
        for (int u = 0; u < B; ++u) {
            const int c = c0 + u * NTHR, r = c / CPR, d = (c % CPR) * 4;
            x[u] = c < 64 * CPR ? load_chunk4(src, ld, r0, r, d, valid, hd, vec4) : make_float4(0.0f, 0.0f, 0.0f, 0.0f);
        }
#pragma unroll
        for (int u = 0; u < B; ++u) {
            const int c = c0 + u * NTHR, r = c / CPR, d = (c % CPR) * 4;
            if (c < 64 * CPR)
                *reinterpret_cast<uint2*>(dst + r * SS + d) = make_uint2(pack_bf16x2(x[u].x, x[u].y), pack_bf16x2(x[u].z, x[u].w));
        }
    }
}

// The K and V tiles of one key block together, in batches whose loads are all issued before any is
// converted (K and V interleaved): two memory latencies per tile pair instead of one per four
// chunks of each, which is what bounded the prefill attention.
template <int DP>
VLA_DEVICE void kv_tiles_to_bf16(bf16_t* kd, bf16_t* vd, const float* ks, const float* vs, int ldk, int ldv, int r0, int valid, int hd, bool vk, bool vv, int gt) {
    // The batch loop stays rolled: unrolled, head dim 128 spills.
    constexpr int SS = DP + 8, CPR = DP / 4, N = 64 * CPR / 128, B = N / 2;
    static_assert(N % B == 0, "whole batches");
#pragma unroll 1
    for (int b0 = 0; b0 < N; b0 += B) {
        float4 kx[B], vx[B];
#pragma unroll
        for (int u = 0; u < B; ++u) {
            const int c = gt + (b0 + u) * 128, r = c / CPR, d = (c % CPR) * 4;
            kx[u] = load_chunk4(ks, ldk, r0, r, d, valid, hd, vk);
            vx[u] = load_chunk4(vs, ldv, r0, r, d, valid, hd, vv);
        }
#pragma unroll
        for (int u = 0; u < B; ++u) {
            const int c = gt + (b0 + u) * 128, r = c / CPR, d = (c % CPR) * 4;
            *reinterpret_cast<uint2*>(kd + r * SS + d) = make_uint2(pack_bf16x2(kx[u].x, kx[u].y), pack_bf16x2(kx[u].z, kx[u].w));
            *reinterpret_cast<uint2*>(vd + r * SS + d) = make_uint2(pack_bf16x2(vx[u].x, vx[u].y), pack_bf16x2(vx[u].z, vx[u].w));
        }
    }
}

// The whole K and V tiles of one key block in registers (head dims ≤ 64: 2 × 8 float4 per thread at
// most), so the next block's loads fly while the current block's MMAs run; kv_store_bf16 then
// writes them to shared memory.
template <int DP>
struct KvRegs {
    static constexpr int N = 64 * (DP / 4) / 128;
    float4 k[N], v[N];
};

template <int DP>
VLA_DEVICE void kv_load(KvRegs<DP>& t, const float* ks, const float* vs, int ldk, int ldv, int r0, int valid, int hd, bool vk, bool vv, int gt) {
    constexpr int CPR = DP / 4;
#pragma unroll
    for (int u = 0; u < KvRegs<DP>::N; ++u) {
        const int c = gt + u * 128, r = c / CPR, d = (c % CPR) * 4;
        t.k[u] = load_chunk4(ks, ldk, r0, r, d, valid, hd, vk);
        t.v[u] = load_chunk4(vs, ldv, r0, r, d, valid, hd, vv);
    }
}

template <int DP>
VLA_DEVICE void kv_store_bf16(bf16_t* kd, bf16_t* vd, const KvRegs<DP>& t, int gt) {
    constexpr int SS = DP + 8, CPR = DP / 4;
#pragma unroll
    for (int u = 0; u < KvRegs<DP>::N; ++u) {
        const int c = gt + u * 128, r = c / CPR, d = (c % CPR) * 4;
        *reinterpret_cast<uint2*>(kd + r * SS + d) = make_uint2(pack_bf16x2(t.k[u].x, t.k[u].y), pack_bf16x2(t.k[u].z, t.k[u].w));
        *reinterpret_cast<uint2*>(vd + r * SS + d) = make_uint2(pack_bf16x2(t.v[u].x, t.v[u].y), pack_bf16x2(t.v[u].z, t.v[u].w));
    }
}

// The K and V tiles of one key block from bf16 rows (head dim DP exactly; the host checks the
// 16-byte alignment) as 16-byte cp.async copies, zeros past `valid` rows: nothing passes through
// registers, so the next block's copies fly during this one's MMAs at any head dim, and no thread
// converts. One commit group per call.
template <int DP>
VLA_DEVICE void kv16_tiles_async(bf16_t* kd, bf16_t* vd, const bf16_t* ks, const bf16_t* vs, int ldk, int ldv, int r0, int valid, int gt) {
    constexpr int SS = DP + 8, CPR = DP / 8, N = 64 * CPR / 128;
    static_assert(64 * CPR % 128 == 0, "whole chunks a thread");
    const u32 kb = smem_u32(kd), vb = smem_u32(vd);
#pragma unroll
    for (int u = 0; u < N; ++u) {
        const int c = gt + u * 128, r = c / CPR, d = (c % CPR) * 8;
        const bool ok = r < valid;
        const size_t row = (size_t)r0 + (ok ? r : 0);  // an address inside the rows either way
        cp_async16_u32(kb + 2 * (r * SS + d), ks + row * ldk + d, ok ? 16 : 0);
        cp_async16_u32(vb + 2 * (r * SS + d), vs + row * ldv + d, ok ? 16 : 0);
    }
    cp_async_commit();
}

VLA_DEVICE bool aligned16(const float* p, int ld) { return (((unsigned long long)p | ((unsigned long long)ld * 4)) & 15) == 0; }

// G key groups of 4 warps (G = 2: 256 threads): every group owns the same 64 query rows and takes
// every G-th key tile into its own K and V buffers, synchronizing on its own named barrier, and the
// groups' online softmaxes are merged at the end. A block walks its keys one tile after another, so
// the last causal query tile (or any tower tile) waited for 5 tiles in a row; two groups halve that
// chain and each hides the other's loads.
// KV16 (`attn_tc16_*`, the LLaMA prefill): K and V come as bf16 rows (K16, V16, written with the
// keys' RoPE), copied with cp.async into two stages a group, the next tile's while this one's MMAs
// run. The bits are the f32 kernel's: the same bf16 values, in the same order.
template <int DP, int G, bool KV16 = false>
VLA_DEVICE void attn_tc_body(const AttnParams& p, bf16_t* sm) {
    constexpr int BQ = 64, BKV = 64, SS = DP + 8;  // SS*2 bytes is an odd multiple of 16: conflict-free ldmatrix
    constexpr int KT = DP / 16, NT = DP / 8, ST = BKV / 8, TILES = 2 * BKV * SS, STAGES = KV16 ? 2 : 1;
    static_assert(G == 1 || G == 2, "one or two key groups");
    const int grp = G > 1 ? threadIdx.x >> 7 : 0, gt = threadIdx.x & 127;
    // A group's stages, each [BKV][SS] of K then of V. The Q tile goes before the loop to group
    // 0's first stage (KV16: its second, as the first key tile's copies are in flight by then).
    bf16_t* kst = sm + grp * STAGES * TILES;
    bf16_t* qs = sm + (KV16 ? TILES : 0);
    const int hd = p.hd;
    // Grid (heads, query tiles): the last query tiles first, as the causal ones among them walk
    // the most keys; a grid of more blocks than the GPU holds at once (the 7B prefill's 160 at one
    // block per SM) then leaves the shortest for the second round.
    const int h = blockIdx.x, kvh = h / (p.heads / p.kv_heads);
    const int i0 = (gridDim.y - 1 - blockIdx.y) * BQ;
    const int lane = threadIdx.x & 31, warp = gt >> 5, g = lane >> 2, t = lane & 3;
    // The group's 128 threads (named barrier 1 + grp; barrier 0 is __syncthreads).
    auto group_sync = [&]() {
        if constexpr (G == 1) __syncthreads();
        else asm volatile("bar.sync %0, 128;\n" ::"r"(1 + grp) : "memory");
    };
    const float* qb = p.Q + h * hd;
    const float* kb = p.K + kvh * hd;
    const float* vb = p.V + kvh * hd;
    const bool vq = (hd & 3) == 0 && aligned16(qb, p.ldq);
    const bool vk = (hd & 3) == 0 && aligned16(kb, p.ldk);
    const bool vv = (hd & 3) == 0 && aligned16(vb, p.ldv);

    const bf16_t* kb16 = KV16 ? p.K16 + kvh * hd : nullptr;
    const bf16_t* vb16 = KV16 ? p.V16 + kvh * hd : nullptr;
    // Key splits (blockIdx.z, `chunk` keys each, a multiple of BKV): this block's keys only; its
    // unnormalized rows and their (max, sum) go to the partials, which attn_tc_merge combines.
    const int last = min(i0 + BQ, p.q_rows) - 1;
    const int kv_lo = p.splits > 1 ? blockIdx.z * p.chunk : 0;
    const int kv_hi = p.splits > 1 ? min(p.kv_rows, kv_lo + p.chunk) : p.kv_rows;
    const int kv_end = p.causal ? min(kv_hi, p.causal_off + last + 1) : kv_hi;
    const int first = kv_lo + grp * BKV;
    if constexpr (KV16) {
        if (first < kv_end) kv16_tiles_async<DP>(kst, kst + BKV * SS, kb16, vb16, p.ldk, p.ldv, first, min(BKV, kv_end - first), gt);
        else cp_async_commit();
    }

    tile_to_bf16<DP, 128 * G>(qs, qb, p.ldq, i0, min(BQ, p.q_rows - i0), hd, vq);
    __syncthreads();
    u32 qf[KT][4];
#pragma unroll
    for (int kk = 0; kk < KT; ++kk)
        ldmatrix_x4(qf[kk][0], qf[kk][1], qf[kk][2], qf[kk][3], qs + (warp * 16 + (lane & 15)) * SS + kk * 16 + (lane >> 4) * 8);
    if constexpr (G > 1) __syncthreads();  // group 0 overwrites the Q tile with its keys

    float o[NT][4];
#pragma unroll
    for (int n = 0; n < NT; ++n) o[n][0] = o[n][1] = o[n][2] = o[n][3] = 0.0f;
    float mrow[2] = {-VLA_INF, -VLA_INF}, lrow[2] = {0.0f, 0.0f};
    const int r0 = i0 + warp * 16 + g;
    // Keys j < vis[r] are visible to this thread's rows r0 and r0 + 8.
    const int vis0 = p.causal ? min(kv_end, p.causal_off + r0 + 1) : kv_end;
    const int vis1 = p.causal ? min(kv_end, p.causal_off + r0 + 9) : kv_end;
    const int warp_vis = p.causal ? min(kv_end, p.causal_off + i0 + warp * 16 + 16) : kv_end;
    const float sl2 = p.scale * 1.44269504088896341f;

    // Head dims ≤ 64 (DINOv2, the tiny model) prefetch the next key block into registers during
    // this one's MMAs (255 registers: the tower grids are under one block per SM anyway); wider
    // heads would spill, and load each block after the previous.
    constexpr bool PREFETCH = DP <= 64 && !KV16;
    KvRegs<PREFETCH ? DP : 32> next;
    if constexpr (PREFETCH) {
        if (kv_end > first) kv_load<DP>(next, kb, vb, p.ldk, p.ldv, first, min(BKV, kv_end - first), hd, vk, vv, gt);
    }
    for (int j0 = first, it = 0; j0 < kv_end; j0 += G * BKV, ++it) {
        bf16_t* Ks = kst + (KV16 ? (it & 1) * TILES : 0);  // [BKV][SS]
        bf16_t* Vs = Ks + BKV * SS;                         // [BKV][SS]
        group_sync();  // the previous tile (or the Q tile) is consumed
        if constexpr (KV16) {
            // The next tile's copies into the other stage (read by the tile before), then this
            // tile's own wait: the thread's copies, then the group's barrier.
            const int jn = j0 + G * BKV;
            bf16_t* kn = kst + ((it + 1) & 1) * TILES;
            if (jn < kv_end) kv16_tiles_async<DP>(kn, kn + BKV * SS, kb16, vb16, p.ldk, p.ldv, jn, min(BKV, kv_end - jn), gt);
            else cp_async_commit();
            cp_async_wait<1>();
        } else if constexpr (PREFETCH) {
            kv_store_bf16<DP>(Ks, Vs, next, gt);
        } else {
            kv_tiles_to_bf16<DP>(Ks, Vs, kb, vb, p.ldk, p.ldv, j0, min(BKV, kv_end - j0), hd, vk, vv, gt);
        }
        group_sync();
        if constexpr (PREFETCH) {
            const int jn = j0 + G * BKV;
            if (jn < kv_end) kv_load<DP>(next, kb, vb, p.ldk, p.ldv, jn, min(BKV, kv_end - jn), hd, vk, vv, gt);
        }
        if (j0 >= warp_vis) continue;  // every key of this tile is masked for this warp's rows

        float s[ST][4];
#pragma unroll
        for (int n = 0; n < ST; ++n) s[n][0] = s[n][1] = s[n][2] = s[n][3] = 0.0f;
#pragma unroll
        for (int kk = 0; kk < KT; ++kk) {
#pragma unroll
            for (int n = 0; n < ST; n += 2) {
                u32 b0, b1, b2, b3;
                ldmatrix_x4(b0, b1, b2, b3, Ks + (n * 8 + (lane & 7) + ((lane >> 4) << 3)) * SS + kk * 16 + ((lane >> 3) & 1) * 8);
                mma_bf16_16816(s[n], qf[kk], b0, b1);
                mma_bf16_16816(s[n + 1], qf[kk], b2, b3);
            }
        }
        // Mask, scale to base 2, new row maxima (a row's 64 keys live in the 4 lanes of a quad).
        float mx[2] = {mrow[0], mrow[1]};
#pragma unroll
        for (int n = 0; n < ST; ++n)
#pragma unroll
            for (int e = 0; e < 4; ++e) {
                const int j = j0 + n * 8 + 2 * t + (e & 1);
                const float v = j < ((e < 2) ? vis0 : vis1) ? s[n][e] * sl2 : -VLA_INF;
                s[n][e] = v;
                mx[e >> 1] = fmaxf(mx[e >> 1], v);
            }
        float corr[2];
#pragma unroll
        for (int r = 0; r < 2; ++r) {
            mx[r] = fmaxf(mx[r], __shfl_xor_sync(0xffffffffu, mx[r], 1));
            mx[r] = fmaxf(mx[r], __shfl_xor_sync(0xffffffffu, mx[r], 2));
            corr[r] = mrow[r] == -VLA_INF ? 0.0f : exp2f(mrow[r] - mx[r]);
            mrow[r] = mx[r];
            lrow[r] *= corr[r];  // per-lane partial sums; the quad is summed at the end
        }
#pragma unroll
        for (int n = 0; n < ST; ++n)
#pragma unroll
            for (int e = 0; e < 4; ++e) {
                const float pv = s[n][e] == -VLA_INF ? 0.0f : exp2f(s[n][e] - mx[e >> 1]);
                s[n][e] = pv;
                lrow[e >> 1] += pv;
            }
#pragma unroll
        for (int n = 0; n < NT; ++n) {
            o[n][0] *= corr[0];
            o[n][1] *= corr[0];
            o[n][2] *= corr[1];
            o[n][3] *= corr[1];
        }
        // O += P·V, 16 keys at a time; V rows are keys (k-major), hence ldmatrix.trans.
#pragma unroll
        for (int kc = 0; kc < BKV / 16; ++kc) {
            u32 a[4];
            a[0] = pack_bf16x2(s[2 * kc][0], s[2 * kc][1]);
            a[1] = pack_bf16x2(s[2 * kc][2], s[2 * kc][3]);
            a[2] = pack_bf16x2(s[2 * kc + 1][0], s[2 * kc + 1][1]);
            a[3] = pack_bf16x2(s[2 * kc + 1][2], s[2 * kc + 1][3]);
#pragma unroll
            for (int n = 0; n < NT; n += 2) {
                u32 b0, b1, b2, b3;
                ldmatrix_x4_trans(b0, b1, b2, b3, Vs + (kc * 16 + (lane & 7) + ((lane >> 3) & 1) * 8) * SS + n * 8 + (lane >> 4) * 8);
                mma_bf16_16816(o[n], a, b0, b1);
                mma_bf16_16816(o[n + 1], a, b2, b3);
            }
        }
    }
    if constexpr (G > 1) {
        // Group 1 hands its rows' (o, max, per-lane sum) to group 0 through its own buffers, thread
        // by thread (the same rows and columns), stored column-major: conflict-free. Exactly fits
        // group 1's first stage: 128 × (DP / 2 + 4) floats = 2 × 64 × SS bf16.
        float* xs = reinterpret_cast<float*>(sm + STAGES * TILES);
        if constexpr (KV16) cp_async_wait<0>();  // the empty groups past the last tile
        __syncthreads();  // every group is done with its tiles
        if (grp == 1) {
#pragma unroll
            for (int n = 0; n < NT; ++n)
#pragma unroll
                for (int e = 0; e < 4; ++e) xs[(n * 4 + e) * 128 + gt] = o[n][e];
#pragma unroll
            for (int r = 0; r < 2; ++r) {
                xs[(NT * 4 + r) * 128 + gt] = mrow[r];
                xs[(NT * 4 + 2 + r) * 128 + gt] = lrow[r];
            }
        }
        __syncthreads();
        if (grp == 1) return;
        float c0[2], c1[2];
#pragma unroll
        for (int r = 0; r < 2; ++r) {
            const float m1 = xs[(NT * 4 + r) * 128 + gt], l1 = xs[(NT * 4 + 2 + r) * 128 + gt];
            const float M = fmaxf(mrow[r], m1);
            c0[r] = mrow[r] == -VLA_INF ? 0.0f : exp2f(mrow[r] - M);
            c1[r] = m1 == -VLA_INF ? 0.0f : exp2f(m1 - M);
            lrow[r] = lrow[r] * c0[r] + l1 * c1[r];
            mrow[r] = M;
        }
#pragma unroll
        for (int n = 0; n < NT; ++n)
#pragma unroll
            for (int e = 0; e < 4; ++e) o[n][e] = o[n][e] * c0[e >> 1] + xs[(n * 4 + e) * 128 + gt] * c1[e >> 1];
    }
    float inv[2];
#pragma unroll
    for (int r = 0; r < 2; ++r) {
        float l = lrow[r];
        l += __shfl_xor_sync(0xffffffffu, l, 1);
        l += __shfl_xor_sync(0xffffffffu, l, 2);
        lrow[r] = l;
        inv[r] = p.splits > 1 ? 1.0f : l > 0.0f ? 1.0f / l : 0.0f;
    }
#pragma unroll
    for (int hh = 0; hh < 2; ++hh) {
        const int i = r0 + 8 * hh;
        if (i >= p.q_rows) continue;
        float* orow = p.O + (size_t)i * p.ldo + h * hd;
        if (p.splits > 1) {
            // Partial row (row i, head h) of this split; the max in the exp2 domain of the scores.
            const size_t pr = ((size_t)blockIdx.z * p.q_rows + i) * p.heads + h;
            orow = p.part_o + pr * hd;
            if (t == 0) {
                p.part_ml[2 * pr] = mrow[hh];
                p.part_ml[2 * pr + 1] = lrow[hh];
            }
            // A row that saw no key in this split (causal: the early rows' later splits): the
            // merge skips it by its max, so its partial row is not written.
            if (mrow[hh] == -VLA_INF) continue;
        }
        // One split: also the bf16 rows the o product reads, rounded as to_bf16 rounds O.
        bf16_t* o16 = p.splits == 1 && p.O16 ? p.O16 + (size_t)i * p.ldo + h * hd : nullptr;
#pragma unroll
        for (int n = 0; n < NT; ++n) {
            const int c = n * 8 + 2 * t;
            const float y0 = o[n][2 * hh] * inv[hh], y1 = o[n][2 * hh + 1] * inv[hh];
            if (c < hd) orow[c] = y0;
            if (c + 1 < hd) orow[c + 1] = y1;
            if (o16 && c + 1 < hd) *reinterpret_cast<u32*>(o16 + c) = pack_bf16x2(y0, y1);
            else if (o16 && c < hd) o16[c] = f32_to_bf16(y0);
        }
    }
}

// Combines attn_tc's key splits: row i, head h is Σ_s 2^(m_s − M) o_s / Σ_s 2^(m_s − M) l_s, M the
// largest split max; splits that saw no visible key (m_s = −∞) are skipped.
extern "C" __global__ void __launch_bounds__(256) attn_tc_merge(AttnParams p) {
    const size_t rows_heads = (size_t)p.q_rows * p.heads, total = rows_heads * p.hd;
    for (size_t e = (size_t)blockIdx.x * 256 + threadIdx.x; e < total; e += (size_t)gridDim.x * 256) {
        const size_t rh = e / p.hd;  // row * heads + head
        const int c = (int)(e % p.hd), h = (int)(rh % p.heads), i = (int)(rh / p.heads);
        float m = -VLA_INF;
        for (int s = 0; s < p.splits; ++s) m = fmaxf(m, p.part_ml[2 * (s * rows_heads + rh)]);
        float num = 0.0f, den = 0.0f;
        for (int s = 0; s < p.splits; ++s) {
            const size_t pr = s * rows_heads + rh;
            const float ms = p.part_ml[2 * pr];
            if (ms == -VLA_INF) continue;
            const float w = exp2f(ms - m);
            den += w * p.part_ml[2 * pr + 1];
            num += w * p.part_o[pr * p.hd + c];
        }
        p.O[(size_t)i * p.ldo + h * p.hd + c] = den > 0.0f ? num / den : 0.0f;
    }
}

#define VLA_ATTN_TC(name, DP, G, KV16)                                               \
    extern "C" __global__ void __launch_bounds__(128 * G) name(AttnParams p) {       \
        extern __shared__ __align__(16) bf16_t sm_tc[];                              \
        attn_tc_body<DP, G, KV16>(p, sm_tc);                                         \
    }

VLA_ATTN_TC(attn_tc_d32, 32, 1, false)
VLA_ATTN_TC(attn_tc_d64, 64, 1, false)
VLA_ATTN_TC(attn_tc_d80, 80, 1, false)
VLA_ATTN_TC(attn_tc_d96, 96, 1, false)
VLA_ATTN_TC(attn_tc_d128, 128, 1, false)
VLA_ATTN_TC(attn_tc2_d32, 32, 2, false)
VLA_ATTN_TC(attn_tc2_d64, 64, 2, false)
VLA_ATTN_TC(attn_tc2_d80, 80, 2, false)
VLA_ATTN_TC(attn_tc2_d96, 96, 2, false)
VLA_ATTN_TC(attn_tc2_d128, 128, 2, false)
// bf16 keys and values at the LLaMA head dim, two stages a group: 136 KiB of shared memory.
VLA_ATTN_TC(attn_tc16_d128, 128, 2, true)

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

// Grid (heads, splits). The trigger first: the output projection after it starts its weight prefetch.
#define VLA_ATTN_DECODE_WARP(name, DPL)                                 \
    extern "C" __global__ void __launch_bounds__(128) name(AttnParams p) { \
        pdl_trigger();                                                  \
        attn_decode_warp_task<DPL>(p, blockIdx.x, blockIdx.y);          \
    }
VLA_ATTN_DECODE_WARP(attn_decode_w32, 1)
VLA_ATTN_DECODE_WARP(attn_decode_w64, 2)
VLA_ATTN_DECODE_WARP(attn_decode_w128, 4)

#if __CUDA_ARCH__ >= 900
// Decode with a head's splits as one thread-block cluster (Hopper; grid (splits, heads), clusters
// of `splits` ≤ 8 along x, 8 warps a block: 64 keys a round). Each block stores its partial into
// block 0's shared memory (distributed shared memory) and arrives on a cluster barrier; after it
// the others leave and block 0 merges from its own shared memory and writes O. (The form before
// had block 0 read every split's partial remotely between two cluster barriers: a width-70 %
// layer 0.6 µs slower on an H100, `kernels/experiments/decode_layer.cu`.) The ticket kernels'
// merge instead takes a fence, an atomic and two trips to L2 after the last split, all on the
// layer's serial path. The merge sums over the splits in order, as attn_combine_head does.
// It lets the next kernel launch only after its wait (TRIG): launched at its start, the next
// chain's launch made this wait release 0.3 µs later after the chain before, and a width-70 %
// layer 0.6 µs slower (run 27, `kernels/experiments/decode_layer.cu` on an H100: 57.2 against
// 56.6 µs; at its end, 56.6 too).
template <int DPL>
VLA_DEVICE void attn_decode_cluster(const AttnParams& p) {
    constexpr int HD = DPL * 32, MAXS = 8;
    __shared__ float cl[HD + 2];
    __shared__ float parts[MAXS][HD + 2];  // block 0's: every split's sums, max and denominator
    const int h = blockIdx.y, tid = threadIdx.x;
    // Arrived on now and waited on before the remote stores: block 0 has started by then.
    if (p.splits > 1) asm volatile("barrier.cluster.arrive.relaxed;\n" ::: "memory");
    attn_decode_warp_task<DPL, 8, 8, true, 1, true>(p, h, blockIdx.x, cl);
    if (p.splits == 1) return;
    __syncthreads();  // cl whole
    const u32 rank = cluster_rank();
    asm volatile("barrier.cluster.wait;\n" ::: "memory");
    if (tid < HD + 2) st_cluster_f32(&parts[rank][tid], 0, cl[tid]);
    VLA_STAMP(2);
    cluster_sync();  // every split's partial in block 0's shared memory
    VLA_STAMP(3);
    if (rank == 0 && tid < HD) {
        float m[MAXS], l[MAXS], o[MAXS];
#pragma unroll
        for (int r = 0; r < MAXS; ++r) {
            m[r] = -VLA_INF;
            l[r] = o[r] = 0.0f;
            if (r < p.splits) {
                m[r] = parts[r][HD];
                l[r] = parts[r][HD + 1];
                o[r] = parts[r][tid];
            }
        }
        float M, den, num;
        merge_parts<MAXS>(m, l, o, M, den, num);
        p.O[h * HD + tid] = num / den;
    }
}
#else
// No clusters before sm_90: the host launches these only on Hopper.
template <int DPL>
VLA_DEVICE void attn_decode_cluster(const AttnParams&) { __trap(); }
#endif

#define VLA_ATTN_DECODE_CLUSTER(name, DPL)                              \
    extern "C" __global__ void __launch_bounds__(256) name(AttnParams p) { attn_decode_cluster<DPL>(p); }
VLA_ATTN_DECODE_CLUSTER(attn_decode_cl32, 1)
VLA_ATTN_DECODE_CLUSTER(attn_decode_cl64, 2)
VLA_ATTN_DECODE_CLUSTER(attn_decode_cl128, 4)

// Merges the decode splits of each head (the block decode kernel's second launch). Grid (heads).
extern "C" __global__ void __launch_bounds__(128) attn_combine(AttnParams p) { attn_combine_head(p, blockIdx.x); }

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(AttnParams) == 144, "AttnParams layout");
