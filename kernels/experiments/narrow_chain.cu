// An experiment, not part of the runtime: how much of a width-70 % decode layer's time is its
// phase boundaries, and does a shared-memory copy of each warp's first weights, issued a whole
// phase ahead, take it back?
//
// 29 layers of width 70 %'s narrow shape (hidden 4096, 10 heads of 128, MLP 3302 stored 3328
// wide), each a sequence of phases in one persistent launch, as the runtime's decode runs them:
//   q|k|v (RMSNorm of h; q and k as rotation pairs, two rows a warp; v one row), a stand-in for
//   the attention (80 blocks read 2.9 MB of cache and mix q, k, v), o (+= h), RMSNorm + gate|up +
//   SiLU·up, down (+= h).
// Every product is the runtime's one-row FMA GEMV (a warp a row, 4 chunks of 16 bytes a lane in
// flight per matrix, f32 x through L1, balanced task order), with a grid barrier after each phase.
// Modes (bits): 1 barriers (without: phases overlap freely, the streaming bound of this
// structure), 2 shared-memory first round (each warp's first 2 KB of its next phase's first task,
// per matrix, copied by one bulk copy as soon as its slot is free, so it lands during the phase
// before and its barrier), 4 L2 prefetch of the next task's first lines before each barrier (the
// runtime's chain), 256 the runtime's release/acquire grid barrier (common.cuh; run 25 timed a
// copy of it without the timeout) in place of the fenced one it replaced. The GEMV's pieces are
// the runtime's own (gemv.cu). The numbers it prints are µs per layer; bits are not checked (the
// runtime's tests own correctness), only summed into a sink so nothing is optimized away.
//
// Build: nvcc -O3 -arch=sm_90a -o narrow_chain narrow_chain.cu; run: ./narrow_chain [reps].
#include "experiment.cuh"

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <algorithm>
#include <vector>

// The runtime's GEMV pieces (ld_stream16, dot8, load_x8, warp_sum, silu): the phases below are
// its one-row FMA products.
#include "../cu/common.cuh"
#include "../cu/attention_decode.cuh"
#include "../cu/gemv.cu"

constexpr int D = 4096, QW = 1280, F = 3302, FLD = 3328, NL = 29, HD = 128;
constexpr int KV_BLOCKS = 80, KV_FLOATS = 9216;  // 80 × 36 KB: 2.9 MB of f32 cache a layer
constexpr int SLOT = 4096;                       // bytes of shared memory a warp (2 matrices × 2 KB)

struct Layer {
    const bf16_t *q, *k, *v, *o, *g, *u, *dn;
    const float *kv, *nw1, *nw2;
};
struct Args {
    const Layer* L;
    int nl, pf_lines;
    float *h, *qkv, *att, *mlp, *sink;
    unsigned* bar;
};

#define DEV __device__ __forceinline__

DEV uint4 ld_shared16(u32 a) {
    uint4 v;
    asm volatile("ld.shared.v4.u32 {%0,%1,%2,%3}, [%4];\n" : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w) : "r"(a));
    return v;
}
// The runtime's one-atomic grid barrier as it was before run 25 (fences around the atomic, a
// sleep between polls), without its timeout.
template <int SLEEP = 32>
DEV void grid_barrier_fenced(unsigned* bar) {
    __syncthreads();
    if (threadIdx.x == 0) {
        volatile unsigned* word = bar;
        const unsigned add = blockIdx.x == 0 ? 0x80000000u - (gridDim.x - 1) : 1u;
        __threadfence();
        const unsigned old = atomicAdd(bar, add);
        while (((*word ^ old) & 0x80000000u) == 0)
            if (SLEEP) __nanosleep(SLEEP);
        __threadfence();
    }
    __syncthreads();
}

// A two-level barrier: block b arrives on counter b % S (each on its own 128-byte line); the
// block completing a group arrives on the root; the block completing the root bumps every
// group's release word, which that group's blocks poll. Counters only grow (from zero, one grid
// size per buffer); `gen` is the block's count of barriers passed in this launch, from `base`.
constexpr int TREE_S = 16;
DEV void tree_barrier(unsigned* buf, unsigned target) {
    __syncthreads();
    if (threadIdx.x == 0) {
        const int S = TREE_S, g = blockIdx.x % S;
        const unsigned n_g = (gridDim.x - g + S - 1) / S;  // blocks in group g
        unsigned* sub = buf + 32 * g;
        unsigned* rel = buf + 32 * g + 1;
        unsigned* root = buf + 32 * S;
        __threadfence();
        const unsigned old = atomicAdd(sub, 1u);
        if ((old + 1) % n_g == 0) {
            const unsigned r = atomicAdd(root, 1u);
            if ((r + 1) % S == 0) {
                __threadfence();
                for (int i = 0; i < S; ++i) atomicAdd(buf + 32 * i + 1, 1u);
            }
        }
        volatile unsigned* w = rel;
        while ((int)(*w - target) < 0) __nanosleep(32);
        __threadfence();
    }
    __syncthreads();
}

DEV void mbar_init(u32 bar) { asm volatile("mbarrier.init.shared::cta.b64 [%0], 1;\n" ::"r"(bar)); }
DEV void mbar_expect(u32 bar, u32 bytes) {
    asm volatile("mbarrier.arrive.expect_tx.shared::cta.b64 _, [%0], %1;\n" ::"r"(bar), "r"(bytes) : "memory");
}
DEV void mbar_wait(u32 bar, u32 parity) {
    asm volatile(
        "{\n .reg .pred p;\n WAIT_%=:\n mbarrier.try_wait.parity.shared::cta.b64 p, [%0], %1;\n @!p bra WAIT_%=;\n}\n" ::"r"(bar),
        "r"(parity)
        : "memory");
}
DEV void bulk_copy(u32 dst, const void* src, u32 bytes, u32 bar) {
    asm volatile("cp.async.bulk.shared::cluster.global.mbarrier::complete_tx::bytes [%0], [%1], %2, [%3];\n" ::"r"(dst),
                 "l"(src), "r"(bytes), "r"(bar)
                 : "memory");
}

// Phases: 0 q|k|v, 1 attention stand-in, 2 o, 3 gate|up, 4 down.
DEV int ntasks(int ph) { return ph == 0 ? QW / 2 * 2 + QW : ph == 2 ? D : ph == 3 ? F : ph == 4 ? D : 0; }

// Task t of a weighted phase: its rows (w2: the pair's or gate|up's second), K, ldw.
struct Task {
    const bf16_t *w, *w2;
    int K, ldw, n, kind;  // kind: 0 pair (q, k), 1 q|k|v's v, 2 o, 3 gate|up, 4 down
};
DEV Task task_of(const Layer& l, int ph, int t) {
    Task r{};
    if (ph == 0) {
        r.K = D, r.ldw = D;
        if (t < QW) {  // rotation pairs of q, then of k: row (t / 64) · 128 + t % 64 and 64 rows on
            const bf16_t* m = t < QW / 2 ? l.q : l.k;
            const int tt = t % (QW / 2);
            r.n = (tt / 64) * HD + tt % 64 + (t < QW / 2 ? 0 : QW);
            r.w = m + (size_t)((tt / 64) * HD + tt % 64) * D;
            r.w2 = r.w + (size_t)64 * D;
            r.kind = 0;
        } else {
            r.n = 2 * QW + (t - QW);
            r.w = l.v + (size_t)(t - QW) * D;
            r.kind = 1;
        }
    } else if (ph == 2) {
        r.K = QW, r.ldw = QW, r.n = t, r.w = l.o + (size_t)t * QW, r.kind = 2;
    } else if (ph == 3) {
        r.K = D, r.ldw = D, r.n = t, r.w = l.g + (size_t)t * D, r.w2 = l.u + (size_t)t * D, r.kind = 3;
    } else {
        r.K = F, r.ldw = FLD, r.n = t, r.w = l.dn + (size_t)t * FLD, r.kind = 4;
    }
    return r;
}

// One task of one warp. PRE: round 0's weights come from shared memory at `slot` (matrix 0) and
// slot + 2048 (matrix 1), after `ready` is called (the wait on the copy).
template <bool TWO, bool NORM, class After0>
DEV void row_task(const Task& tk, const float* x, const float* nw, bool pre, u32 slot, float& acc, float& acc2,
                  float& sq, After0&& after0) {
    const int lane = threadIdx.x & 31;
    const int K8 = tk.K & ~7;
    for (int k0 = 0; k0 < K8; k0 += 1024) {
        uint4 wv[4], wv2[4];
        const int k = k0 + lane * 8;
        if (pre && k0 == 0) {
#pragma unroll
            for (int u = 0; u < 4; ++u) {
                wv[u] = ld_shared16(slot + lane * 16 + u * 512);
                if (TWO) wv2[u] = ld_shared16(slot + 2048 + lane * 16 + u * 512);
            }
        } else {
#pragma unroll
            for (int u = 0; u < 4; ++u)
                if (k + u * 256 < K8) {
                    wv[u] = ld_stream16(tk.w + k + u * 256);
                    if (TWO) wv2[u] = ld_stream16(tk.w2 + k + u * 256);
                }
        }
#pragma unroll
        for (int u = 0; u < 4; ++u)
            if (k + u * 256 < K8) {
                float xv[8];
                load_x8<true, true>(x + k + u * 256, xv);
                if (NORM) {
                    float g[8];
                    load_x8<true, true>(nw + k + u * 256, g);
#pragma unroll
                    for (int e = 0; e < 8; ++e) {
                        sq = fmaf(xv[e], xv[e], sq);
                        xv[e] *= g[e];
                    }
                }
                acc += dot8(wv[u], xv);
                if (TWO) acc2 += dot8(wv2[u], xv);
            }
        if (k0 == 0) after0();
    }
    for (int kk = K8 + lane; kk < tk.K; kk += 32) acc = fmaf(__uint_as_float((u32)tk.w[kk] << 16), x[kk], acc);
}


struct Prefetcher {
    u32 slot, bar, parity;
};

// Issue this warp's first task of phase (lp, ph) into its slot (lane 0), if it has one there.
DEV void prefetch_first(const Args& a, Prefetcher& pf, int lp, int ph, int t0) {
    while (lp < a.nl && (ph == 1 || t0 >= ntasks(ph))) {  // the next phase with weights for this warp
        if (++ph == 5) ph = 0, ++lp;
    }
    if (lp >= a.nl) return;
    if ((threadIdx.x & 31) == 0) {
        const Task tk = task_of(a.L[lp], ph, t0);
        const bool two = tk.w2 != nullptr;
        asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory");
        mbar_expect(pf.bar, two ? 4096 : 2048);
        bulk_copy(pf.slot, tk.w, 2048, pf.bar);
        if (two) bulk_copy(pf.slot + 2048, tk.w2, 2048, pf.bar);
    }
}

// Finds, for a warp whose slot is free again, the phase after (lp, ph) it prefetches for.
DEV void next_phase(int& lp, int& ph) {
    if (++ph == 5) ph = 0, ++lp;
}

// One weighted phase PH of layer lp for this warp (its one task at most: every phase here has
// fewer tasks than the grid has warps).
template <int MODE, int PH>
DEV void weighted_phase(const Args& a, int lp, Prefetcher& pf, int t0) {
    constexpr bool SMEM = MODE & (2 | 8), EARLY = MODE & 8;
    const int lane = threadIdx.x & 31;
    const Layer& l = a.L[lp];
    if (t0 >= ntasks(PH)) return;
    const Task tk = task_of(l, PH, t0);
    if (SMEM) {
        mbar_wait(pf.bar, pf.parity);
        pf.parity ^= 1;
    }
    // Frees the slot for the next phase's first round: right after round 0 (EARLY), else at the end.
    auto refill = [&] {
        __syncwarp();
        int lq = lp, pq = PH;
        next_phase(lq, pq);
        prefetch_first(a, pf, lq, pq, t0);
    };
    auto after0 = [&] {
        if (SMEM && EARLY) refill();
    };
    float acc = 0.0f, acc2 = 0.0f, sq = 0.0f;
    const float* x = PH == 0 || PH == 3 ? a.h : PH == 2 ? a.att : a.mlp;
    const float* nw = PH == 0 ? l.nw1 : l.nw2;
    if (PH == 0) {
        if (tk.kind == 0) row_task<true, true>(tk, x, nw, SMEM, pf.slot, acc, acc2, sq, after0);
        else row_task<false, true>(tk, x, nw, SMEM, pf.slot, acc, acc2, sq, after0);
    } else if (PH == 3) row_task<true, true>(tk, x, nw, SMEM, pf.slot, acc, acc2, sq, after0);
    else row_task<false, false>(tk, x, nw, SMEM, pf.slot, acc, acc2, sq, after0);
    if (SMEM && !EARLY) refill();
    const float inv = (PH == 0 || PH == 3) ? rsqrtf(warp_sum(sq) / (float)D + 1e-5f) : 1.0f;
    const float s = warp_sum(acc) * inv, s2 = warp_sum(acc2) * inv;
    if (lane == 0) {
        if (tk.kind == 0) a.qkv[tk.n] = s, a.qkv[tk.n + 64] = s2;
        else if (tk.kind == 1) a.qkv[tk.n] = s;
        else if (tk.kind == 3) a.mlp[tk.n] = silu(s) * s2;
        else a.h[tk.n] += s * 1e-3f;
    }
}

// Before the barrier after phase PH of layer lp (MODE & 4): the next weighted phase's first lines.
template <int MODE, int PH>
DEV void l2_prefetch(const Args& a, int lp, int t0) {
    if (!(MODE & 4)) return;
    int lq = lp, pq = PH;
    next_phase(lq, pq);
    if (pq == 1) next_phase(lq, pq);
    if (lq >= a.nl || t0 >= ntasks(pq)) return;
    const Task tk = task_of(a.L[lq], pq, t0);
    for (int i = threadIdx.x & 31; i < a.pf_lines; i += 32) {
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(tk.w + i * 64));
        if (tk.w2) asm volatile("prefetch.global.L2 [%0];\n" ::"l"(tk.w2 + i * 64));
    }
}

template <int MODE>
DEV void sync_grid(const Args& a, unsigned& gen) {
    if (MODE & 32) tree_barrier(a.bar, ++gen);
    else if (MODE & 256) grid_barrier(a.bar);
    else if (MODE & 1) grid_barrier_fenced(a.bar);
}

template <int MODE, int BLOCK = 256>
__global__ void __launch_bounds__(BLOCK, 1024 / BLOCK) chain(Args a) {
    extern __shared__ __align__(1024) unsigned char smem[];
    constexpr bool SMEM = MODE & (2 | 8);
    const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
    const int G = gridDim.x;
    const int t0 = warp * G + blockIdx.x;  // the balanced order
    const u32 base = (u32)__cvta_generic_to_shared(smem);
    Prefetcher pf{base + warp * SLOT, base + (BLOCK / 32) * SLOT + warp * 8, 0};
    if (SMEM) {
        if (lane == 0) mbar_init(pf.bar);
        asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
        __syncwarp();
        prefetch_first(a, pf, 0, 0, t0);
    }
    unsigned gen = 0;
    if (threadIdx.x == 0 && (MODE & 32)) gen = *(volatile unsigned*)(a.bar + 32 * (blockIdx.x % TREE_S) + 1);
    if constexpr ((MODE & 16) != 0) {  // the barriers alone: five a layer, no work
        for (int i = 0; i < 5 * a.nl; ++i) {
            if (MODE & 32) tree_barrier(a.bar, ++gen);
            else if (MODE & 64) grid_barrier_fenced<0>(a.bar);
            else if (MODE & 256) grid_barrier(a.bar);
            else if (MODE & 128) grid_barrier_fenced<256>(a.bar);
            else grid_barrier_fenced(a.bar);
        }
    } else {
        for (int lp = 0; lp < a.nl; ++lp) {
            const Layer& l = a.L[lp];
            weighted_phase<MODE, 0>(a, lp, pf, t0);
            l2_prefetch<MODE, 0>(a, lp, t0);
            sync_grid<MODE>(a, gen);
            // The attention's stand-in: 80 blocks each read 36 KB of cache, then mix q, k, v.
            float s = 0.0f;
            if (blockIdx.x < KV_BLOCKS)
                for (int i = threadIdx.x * 4; i < KV_FLOATS; i += BLOCK * 4) {
                    const float4 v = __ldcs(reinterpret_cast<const float4*>(l.kv + blockIdx.x * KV_FLOATS + i));
                    s += v.x + v.y + v.z + v.w;
                }
            for (int i = blockIdx.x * BLOCK + threadIdx.x; i < QW; i += G * BLOCK)
                a.att[i] = a.qkv[i] * a.qkv[QW + i] * 1e-3f + a.qkv[2 * QW + i] + s * 1e-9f;
            sync_grid<MODE>(a, gen);
            weighted_phase<MODE, 2>(a, lp, pf, t0);
            l2_prefetch<MODE, 2>(a, lp, t0);
            sync_grid<MODE>(a, gen);
            weighted_phase<MODE, 3>(a, lp, pf, t0);
            l2_prefetch<MODE, 3>(a, lp, t0);
            sync_grid<MODE>(a, gen);
            weighted_phase<MODE, 4>(a, lp, pf, t0);
            l2_prefetch<MODE, 4>(a, lp, t0);
            sync_grid<MODE>(a, gen);
        }
    }
}

// The runtime's launch shape (run 25): per layer the attention's stand-in as a kernel of its own
// (80 blocks), then a chain of o, gate|up, down and the next layer's q|k|v (release/acquire
// barriers between them), both launched programmatically with PDL: what two kernel boundaries
// cost against the single launch's two barriers.
template <bool PDL>
__global__ void __launch_bounds__(256) attn_standin(Args a, int lp) {
    if (PDL) asm volatile("griddepcontrol.launch_dependents;\n" ::: "memory");
    const Layer& l = a.L[lp];
    float s = 0.0f;  // the cached rows do not depend on the kernel before
    for (int i = threadIdx.x * 4; i < KV_FLOATS; i += 256 * 4) {
        const float4 v = __ldcs(reinterpret_cast<const float4*>(l.kv + blockIdx.x * KV_FLOATS + i));
        s += v.x + v.y + v.z + v.w;
    }
    if (PDL) asm volatile("griddepcontrol.wait;\n" ::: "memory");
    for (int i = blockIdx.x * 256 + threadIdx.x; i < QW; i += gridDim.x * 256)
        a.att[i] = a.qkv[i] * a.qkv[QW + i] * 1e-3f + a.qkv[2 * QW + i] + s * 1e-9f;
}

template <bool PDL, int BLOCK>
__global__ void __launch_bounds__(BLOCK, 1024 / BLOCK) chain_part(Args a, int lp) {
    const int warp = threadIdx.x >> 5;
    const int t0 = warp * gridDim.x + blockIdx.x;
    Prefetcher pf{0, 0, 0};
    unsigned gen = 0;
    if (PDL) asm volatile("griddepcontrol.launch_dependents;\n" ::: "memory");
    if (PDL) asm volatile("griddepcontrol.wait;\n" ::: "memory");
    weighted_phase<256, 2>(a, lp, pf, t0);
    sync_grid<256>(a, gen);
    weighted_phase<256, 3>(a, lp, pf, t0);
    sync_grid<256>(a, gen);
    weighted_phase<256, 4>(a, lp, pf, t0);
    if (lp + 1 < a.nl) {
        sync_grid<256>(a, gen);
        weighted_phase<256, 0>(a, lp + 1, pf, t0);
    }
}

// The floor: every weight byte of the layers read once, as fast as the card streams.
extern "C" __global__ void __launch_bounds__(256) read_all(const uint4* p, size_t n, float* sink) {
    u32 acc = 0;
    for (size_t i = blockIdx.x * 256 + threadIdx.x; i < n; i += (size_t)gridDim.x * 256) {
        uint4 v;
        asm volatile("ld.global.nc.L1::no_allocate.v4.u32 {%0,%1,%2,%3}, [%4];\n"
                     : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w)
                     : "l"(p + i));
        acc ^= v.x ^ v.y ^ v.z ^ v.w;
    }
    if (acc == 0x12345678u) sink[0] = 1.0f;
}



int main(int argc, char** argv) {
    const int reps = argc > 1 ? atoi(argv[1]) : 10;
    const size_t per_layer = (size_t)3 * QW * D + (size_t)D * QW + (size_t)2 * F * D + (size_t)D * FLD;  // bf16
    const size_t total = per_layer * NL;
    bf16_t* w;
    CK(cudaMalloc(&w, total * 2));
    fill_bf16_pairs<<<1024, 256>>>(reinterpret_cast<u32*>(w), total / 2, 7u, 0x3d00u);
    float *kv, *nw, *act, *sink;
    CK(cudaMalloc(&kv, (size_t)NL * KV_BLOCKS * KV_FLOATS * 4));
    CK(cudaMemset(kv, 0, (size_t)NL * KV_BLOCKS * KV_FLOATS * 4));
    CK(cudaMalloc(&nw, D * 4));
    std::vector<float> ones(D, 1.0f);
    CK(cudaMemcpy(nw, ones.data(), D * 4, cudaMemcpyHostToDevice));
    CK(cudaMalloc(&act, (size_t)(D + 3 * QW + QW + FLD) * 4));
    CK(cudaMemcpy(act, ones.data(), D * 4, cudaMemcpyHostToDevice));
    CK(cudaMemset(act + D, 0, (size_t)(3 * QW + QW + FLD) * 4));
    CK(cudaMalloc(&sink, 4096 * 4));
    unsigned* bar;
    CK(cudaMalloc(&bar, 4096 * 4));
    std::vector<Layer> ls(NL);
    for (int i = 0; i < NL; ++i) {
        bf16_t* b = w + per_layer * i;
        Layer& l = ls[i];
        l.q = b, l.k = b + (size_t)QW * D, l.v = b + (size_t)2 * QW * D, l.o = b + (size_t)3 * QW * D;
        l.g = l.o + (size_t)D * QW, l.u = l.g + (size_t)F * D, l.dn = l.u + (size_t)F * D;
        l.kv = kv + (size_t)i * KV_BLOCKS * KV_FLOATS, l.nw1 = nw, l.nw2 = nw;
    }
    Layer* dl;
    CK(cudaMalloc(&dl, NL * sizeof(Layer)));
    CK(cudaMemcpy(dl, ls.data(), NL * sizeof(Layer), cudaMemcpyHostToDevice));

    int dev = 0, sms = 0;
    CK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, dev));
    const int smem_max = 32 * (SLOT + 8) + 64;
    const double layer_mb = per_layer * 2 / 1e6 + KV_BLOCKS * KV_FLOATS * 4 / 1e6;
    auto timed = [&](auto launch) { return time_us(reps, launch) / NL; };  // µs a layer
    // Floors: a pure read of the layers' weights, and a device copy (bytes read + written).
    const double rd = timed([&] { read_all<<<sms * 8, 256>>>(reinterpret_cast<const uint4*>(w), total * 2 / 16, sink); });
    const size_t cp_bytes = (size_t)1 << 30;
    void *ca, *cb;
    CK(cudaMalloc(&ca, cp_bytes));
    CK(cudaMalloc(&cb, cp_bytes));
    const double cus = time_us(5, [&] { CK(cudaMemcpy(cb, ca, cp_bytes, cudaMemcpyDeviceToDevice)); });
    const double copy_gbs = 2.0 * cp_bytes / (cus * 1e-6) / 1e9;
    const double copy_us = layer_mb * 1e6 / (copy_gbs * 1e9) * 1e6;
    printf("layer: %.1f MB (weights + cache); read floor %.2f us/layer (%.0f GB/s); copy %.0f GB/s -> %.2f us/layer\n",
           layer_mb, rd, per_layer * 2 / (rd * 1e-6) / 1e9, copy_gbs, copy_us);
    auto run = [&](auto kernel, int pf, const char* name, int block = 256, int want_per_sm = 0) {
        CK(cudaMemset(bar, 0, 4096 * 4));
        const int smem_bytes = (block / 32) * (SLOT + 8) + 64;
        CK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, smem_max));
        int per_sm = 0;
        CK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, block, smem_bytes));
        cudaFuncAttributes fa;
        CK(cudaFuncGetAttributes(&fa, kernel));
        per_sm = std::min(per_sm, want_per_sm ? want_per_sm : 1024 / block);
        const int grid = per_sm * sms;
        Args a{dl, NL, pf, act, act + D, act + D + 3 * QW, act + D + 4 * QW, sink, bar};
        const double us = timed([&] { kernel<<<grid, block, smem_bytes>>>(a); });
        CK(cudaGetLastError());
        printf("%-58s %7.2f us/layer  %5.1f %% of copy  (%d regs, %zu B local, grid %d)\n", name, us, 100.0 * copy_us / us,
               fa.numRegs, fa.localSizeBytes, grid);
    };
    for (int pass = 0; pass < 2; ++pass) {
        run(chain<16>, 0, "five barriers alone, 528 blocks");
        run(chain<16>, 0, "five barriers alone, 264 blocks", 256, 2);
        run(chain<16>, 0, "five barriers alone, 132 blocks", 256, 1);
        run(chain<16 | 64>, 0, "five barriers alone, 528 blocks, no sleep");
        run(chain<16 | 128>, 0, "five barriers alone, 528 blocks, sleep 256 ns");
        run(chain<16 | 256>, 0, "five release/acquire barriers alone, 528 blocks");
        run(chain<16 | 256, 1024>, 0, "five release/acquire barriers alone, 1024-thread blocks", 1024);
        run(chain<256, 1024>, 0, "release/acquire barriers, 1024-thread blocks", 1024);
        run(chain<1 | 4, 1024>, 8, "barriers + L2 prefetch 1 KB, 1024-thread blocks", 1024);
        run(chain<16 | 32>, 0, "five tree barriers alone, 528 blocks");
        run(chain<16 | 32>, 0, "five tree barriers alone, 132 blocks", 256, 1);
        run(chain<16, 1024>, 0, "five barriers alone, 1024-thread blocks", 1024);
        run(chain<32>, 0, "tree barriers");
        run(chain<32 | 8>, 0, "tree barriers + smem round 0 a phase ahead");
        run(chain<1, 1024>, 0, "barriers, 1024-thread blocks", 1024);
        run(chain<0, 1024>, 0, "no barriers, 1024-thread blocks", 1024);
        run(chain<1, 512>, 0, "barriers, 512-thread blocks", 512);
        run(chain<1>, 0, "barriers");
        run(chain<1 | 4>, 8, "barriers + L2 prefetch 1 KB (the runtime's chain)");
        run(chain<1 | 2>, 0, "barriers + smem round 0, copied at the task's end");
        run(chain<1 | 8>, 0, "barriers + smem round 0, copied a phase ahead");
        run(chain<1 | 8 | 4>, 8, "barriers + smem round 0 a phase ahead + L2 prefetch");
        run(chain<0>, 0, "no barriers (streaming bound)");
        run(chain<8>, 0, "no barriers + smem round 0 a phase ahead");
    }
    // The runtime's launch shape: two launches a layer.
    auto split = [&](auto attn, auto part, bool pdl, int block, const char* name) {
        CK(cudaMemset(bar, 0, 4096 * 4));
        int per_sm = 0;
        CK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, part, block, 0));
        const int grid = std::min(per_sm, 1024 / block) * sms;
        Args a{dl, NL, 0, act, act + D, act + D + 3 * QW, act + D + 4 * QW, sink, bar};
        cudaLaunchAttribute at[1];
        at[0].id = cudaLaunchAttributeProgrammaticStreamSerialization;
        at[0].val.programmaticStreamSerializationAllowed = pdl ? 1 : 0;
        auto launch = [&](auto k, int g, int b, int lp) {
            cudaLaunchConfig_t cfg{};
            cfg.gridDim = dim3(g);
            cfg.blockDim = dim3(b);
            cfg.attrs = at;
            cfg.numAttrs = 1;
            CK(cudaLaunchKernelEx(&cfg, k, a, lp));
        };
        const double us = timed([&] {
            for (int lp = 0; lp < NL; ++lp) {
                launch(attn, KV_BLOCKS, 256, lp);
                launch(part, grid, block, lp);
            }
        });
        printf("%-58s %7.2f us/layer  %5.1f %% of copy  (grid %d)\n", name, us, 100.0 * copy_us / us, grid);
    };
    for (int pass = 0; pass < 2; ++pass) {
        run(chain<256, 1024>, 0, "one launch, release/acquire barriers, 1024-thread blocks", 1024);
        split(attn_standin<true>, chain_part<true, 1024>, true, 1024, "two launches a layer (PDL), 1024-thread blocks");
        split(attn_standin<false>, chain_part<false, 1024>, false, 1024, "two launches a layer (plain), 1024-thread blocks");
        split(attn_standin<true>, chain_part<true, 256>, true, 256, "two launches a layer (PDL), 256-thread blocks");
    }
    return 0;
}
