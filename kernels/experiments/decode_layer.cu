// An experiment, not part of the runtime: where a width-70 % decode layer's time goes, with the
// runtime's own kernels. It includes the runtime's sources (common.cuh, attention_decode.cuh,
// attention.cu, gemv.cu) and runs 29 layers of width 70 %'s narrow shape (hidden 4096, 10 heads
// of 128, MLP 3302 stored 3328 wide, 281 keys) as the runtime's decode does: per layer the cluster
// decode attention (attn_decode_cl128's body, 5 splits of 57 keys a head) and then the wide decode
// chain (gemv_chain_qkv_r1_w's body: o, gate|up, down and the next layer's q|k|v, 132 blocks of 32
// warps), both launched with programmatic dependent launch. It prints µs a layer for that and for
// variants (the chain cooperative, the attention without its merge or as a stand-in that only
// reads, no attention at all, the o rows' prefetch), and a timeline of each: every block stamps
// the device clock (%globaltimer) at its start (step 0), its end (9) and the steps the sources
// mark with VLA_STAMP; the timeline gives each step's min / mean / max over the blocks, averaged
// over the layers, relative to the end of the chain before. Steps, attention: 1 after its wait,
// 4 after its first round of keys (thread 0's warp), 5 after its block's warps, 2 partial stored
// in block 0, 3 after the cluster barrier; chain: 1 after its wait, 2/3 o done and its barrier
// passed, 4/5 gate|up, 6/7 down, 9 the next layer's q|k|v. (Run 26 measured the form before
// this one too: the chain cooperative, the merge read remotely between two cluster barriers, the
// balanced order read from the parameters; the attention as the chain's first phase, merged in
// every block, was 9 µs slower; more chunks in flight for o, down or v no faster; o's rows on
// the 82 blocks that start before the attention ends, 2.5 µs slower; the late blocks' o rows
// prefetched by the early ones, 0.4 µs slower; the attention in 16 warps of 4 keys or 32 of 2,
// or in 8 splits of 36 keys, no faster. Run 27: the next attention's cached rows pulled into L2
// by the chain, before its down or its q|k|v phase, plain or evict-last, made the attention
// 0.5 µs shorter and the chain as much longer; the next chain's launch allowed after the
// attention's wait, after its warps, after its cluster barrier or at its end: 56.6, 56.9, 56.7
// and 56.6 µs a layer against 57.2 at its start; then the attention's launch allowed by the chain
// after its second or its last barrier instead of at its start: 57.1 and 57.2 against 57.45 on
// another H100. Run 28, call 1: the first 1200 rows of both gate|up matrices pulled into L2
// whole at the chain's start, spread over the grid, 55.3 against 56.9 µs (400 rows 55.6, 2400
// rows 55.8); the variants now time each warp pulling in the first lines of its own rows. Run 29,
// call 1: its first 1, 2, 3 or 4 KB 56.5, 56.7, 56.4 and 56.7 µs against 56.9, whole rows 57.2,
// with down's or the next q|k|v's first KB no faster, so the runtime's knobs stay off.)
//
// Build (PyPI's nvcc 13.0 is enough): nvcc -O3 -arch=sm_90a -o decode_layer decode_layer.cu;
// run: ./decode_layer [reps].
#include "experiment.cuh"

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <cmath>
#include <vector>

// The stamps: thread 0 of a block writes the clock into its block's row of the launch's trace.
__shared__ unsigned long long* vla_trace_row;
__device__ __forceinline__ void vla_stamp(int point) {
    if (threadIdx.x == 0 && vla_trace_row) {
        unsigned long long t;
        asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
        vla_trace_row[point] = t;
    }
}
#define VLA_STAMP(point) vla_stamp(point)

#include "../cu/common.cuh"
#include "../cu/attention_decode.cuh"
#include "../cu/attention.cu"
#include "../cu/gemv.cu"

constexpr int D = 4096, QW = 1280, F = 3302, FLD = 3328, NL = 29, HD = 128, HEADS = 10;
constexpr int POS = 280, MAXSEQ = 512, SPLITS = 5, CHUNK = 57;
constexpr int PTS = 10;       // stamps a block: 0 start, 1..7 the sources' steps, 9 end
constexpr int MAXBLK = 132;   // trace rows a launch (the chain's grid; the attention's 50)

__device__ __forceinline__ void trace_begin(unsigned long long* tr, int block) {
    if (threadIdx.x == 0) vla_trace_row = tr ? tr + (size_t)block * PTS : nullptr;
    vla_stamp(0);
}

// The runtime's cluster decode attention (attn_decode_cl128).
__global__ void __launch_bounds__(256) attn_cluster(AttnParams p, unsigned long long* tr) {
    trace_begin(tr, blockIdx.y * gridDim.x + blockIdx.x);
    attn_decode_cluster<4>(p);
    vla_stamp(9);
}

// The form before run 27: the next chain's launch allowed at the attention's start.
__global__ void __launch_bounds__(256) attn_cluster_early(AttnParams p, unsigned long long* tr) {
    trace_begin(tr, blockIdx.y * gridDim.x + blockIdx.x);
    pdl_trigger();
    attn_decode_cluster<4>(p);
    vla_stamp(9);
}

// The same splits without the merge: each split's first block writes its unnormalized partial
// as O (wrong values; the same work but the stores into block 0 and the cluster barrier).
__global__ void __launch_bounds__(256) attn_nomerge(AttnParams p, unsigned long long* tr) {
    trace_begin(tr, blockIdx.y * gridDim.x + blockIdx.x);
    pdl_trigger();
    __shared__ float cl[HD + 2];
    attn_decode_warp_task<4, 8, 8, true>(p, blockIdx.y, blockIdx.x, cl);
    __syncthreads();
    if (blockIdx.x == 0 && threadIdx.x < HD) p.O[blockIdx.y * HD + threadIdx.x] = cl[threadIdx.x];
    vla_stamp(9);
}

// A stand-in of the same grid: each block reads its split's cached rows (as the real one does
// before its wait), then q, and writes a mix of them as O: the memory and the launch, no softmax.
__global__ void __launch_bounds__(256) attn_standin(AttnParams p, unsigned long long* tr) {
    trace_begin(tr, blockIdx.y * gridDim.x + blockIdx.x);
    pdl_trigger();
    const int h = blockIdx.y, s = blockIdx.x, j0 = s * p.chunk, je = min(p.kv_rows, j0 + p.chunk);
    float acc = 0.0f;
    for (int j = j0 + (threadIdx.x >> 5); j < je; j += 8) {
        const float4 k = __ldg(reinterpret_cast<const float4*>(p.K + (size_t)j * p.ldk + h * HD) + (threadIdx.x & 31));
        const float4 v = __ldg(reinterpret_cast<const float4*>(p.V + (size_t)j * p.ldv + h * HD) + (threadIdx.x & 31));
        acc += k.x + k.y + k.z + k.w + v.x + v.y + v.z + v.w;
    }
    pdl_wait();
    vla_stamp(1);
    if (s == 0 && threadIdx.x < HD) p.O[h * HD + threadIdx.x] = p.Q[h * HD + threadIdx.x] + acc * 1e-9f;
    vla_stamp(9);
}

// The runtime's wide decode chain with the next layer's q|k|v (gemv_chain_qkv_r1_w).
__global__ void __launch_bounds__(1024, 1) chain_qkv(const __grid_constant__ ChainQkvParams p, unsigned long long* tr) {
    trace_begin(tr, blockIdx.x);
    gemv_chain_body<true, false, 1, true>(p.c, &p.qkv);
    vla_stamp(9);
}

struct LayerW {
    bf16_t *q, *k, *v, *o, *g, *u, *dn;
    float *kc, *vc;
};

int main(int argc, char** argv) {
    const int reps = argc > 1 ? atoi(argv[1]) : 20;
    int sms = 0;
    CK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, 0));
    const size_t per_layer = (size_t)3 * QW * D + (size_t)D * QW + (size_t)2 * F * D + (size_t)D * FLD;
    bf16_t* w;
    CK(cudaMalloc(&w, per_layer * NL * 2));
    fill_bf16_pairs<<<1024, 256>>>(reinterpret_cast<u32*>(w), per_layer * NL / 2, 7u, 0x3c00u);
    float* cache;
    const size_t cache_per = (size_t)MAXSEQ * QW;
    CK(cudaMalloc(&cache, cache_per * 2 * NL * 4));
    fill_f32<<<1024, 256>>>(cache, cache_per * 2 * NL, 3u, 1.0f);
    std::vector<LayerW> L(NL);
    for (int i = 0; i < NL; ++i) {
        bf16_t* b = w + per_layer * i;
        L[i].q = b, L[i].k = b + (size_t)QW * D, L[i].v = b + (size_t)2 * QW * D, L[i].o = b + (size_t)3 * QW * D;
        L[i].g = L[i].o + (size_t)D * QW, L[i].u = L[i].g + (size_t)F * D, L[i].dn = L[i].u + (size_t)F * D;
        L[i].kc = cache + cache_per * 2 * i, L[i].vc = L[i].kc + cache_per;
    }
    float *h, *qb, *att, *mlp, *nw, *cs_f;
    CK(cudaMalloc(&h, D * 4));
    CK(cudaMalloc(&qb, QW * 4));
    CK(cudaMalloc(&att, QW * 4));
    CK(cudaMalloc(&mlp, FLD * 4));
    CK(cudaMalloc(&nw, D * 4));
    CK(cudaMalloc(&cs_f, (size_t)MAXSEQ * HD / 2 * 2 * 4));
    fill_f32<<<64, 256>>>(h, D, 11u, 2.0f);
    fill_f32<<<64, 256>>>(nw, D, 12u, 2.0f);
    fill_f32<<<64, 256>>>(cs_f, (size_t)MAXSEQ * HD, 13u, 2.0f);
    CK(cudaMemset(att, 0, QW * 4));
    CK(cudaMemset(mlp, 0, FLD * 4));
    unsigned* bar;
    CK(cudaMalloc(&bar, 256));
    CK(cudaMemset(bar, 0, 256));
    unsigned long long* trace;
    const size_t trace_n = (size_t)NL * 2 * MAXBLK * PTS;
    CK(cudaMalloc(&trace, trace_n * 8));

    auto gp = [](const float* x, const bf16_t* wt, const bf16_t* w2, float* y, int n, int k, int ldx, int ldw, int ldy,
                 int residual, const float* norm) {
        GemvParams g{};
        g.X = x, g.W = wt, g.W2 = w2, g.Y = y;
        g.ep = Epilogue{nullptr, nullptr, 0, residual};
        g.rows = 1, g.N = n, g.K = k, g.ldx = ldx, g.ldw = ldw, g.ldy = ldy;
        g.NW = norm, g.eps = 1e-5f;
        return g;
    };
    std::vector<ChainQkvParams> chains(NL);
    std::vector<AttnParams> attns(NL);
    for (int i = 0; i < NL; ++i) {
        const LayerW& l = L[i];
        const LayerW& n = L[(i + 1) % NL];
        ChainQkvParams& c = chains[i];
        c = ChainQkvParams{};
        c.c.m[0] = gp(att, l.o, nullptr, h, D, QW, QW, QW, D, 1, nullptr);
        c.c.m[1] = gp(h, l.g, l.u, mlp, F, D, D, D, FLD, 0, nw);
        c.c.m[2] = gp(mlp, l.dn, nullptr, h, D, F, FLD, FLD, D, 1, nullptr);
        c.c.bar = bar, c.c.pf_lines = 4, c.c.balanced = 1, c.c.pf0_lines = 8;
        c.qkv.m[0] = gp(h, n.q, nullptr, qb, QW, D, D, D, QW, 0, nw);
        c.qkv.m[1] = gp(h, n.k, nullptr, n.kc + (size_t)POS * QW, QW, D, D, D, QW, 0, nw);
        c.qkv.m[2] = gp(h, n.v, nullptr, n.vc + (size_t)POS * QW, QW, D, D, D, QW, 0, nw);
        c.qkv.cs = reinterpret_cast<const float2*>(cs_f);
        c.qkv.tasks[0] = QW / 2, c.qkv.tasks[1] = QW / 2, c.qkv.tasks[2] = QW;
        c.qkv.rope = 3, c.qkv.hd = HD, c.qkv.pos0 = POS, c.qkv.balanced = 1;
        AttnParams& a = attns[i];
        a = AttnParams{};
        a.Q = qb, a.K = l.kc, a.V = l.vc, a.O = att;
        a.q_rows = 1, a.kv_rows = POS + 1, a.heads = HEADS, a.kv_heads = HEADS, a.hd = HD;
        a.ldq = QW, a.ldk = QW, a.ldv = QW, a.ldo = QW;
        a.causal = 1, a.causal_off = POS, a.splits = SPLITS, a.chunk = CHUNK;
        a.scale = 0.08838834764831845f, a.kv_ready = POS;
    }

    typedef void (*AttnKernel)(AttnParams, unsigned long long*);
    bool coop = false;  // the chain cooperative (VLA_CHAIN_COOP=1); the runtime's default is not
    auto launch_layer = [&](int i, AttnKernel ak, bool cluster, bool with_attn, unsigned long long* tr) {
        cudaLaunchAttribute at[2];
        at[0].id = cudaLaunchAttributeProgrammaticStreamSerialization;
        at[0].val.programmaticStreamSerializationAllowed = 1;
        if (with_attn) {
            at[1].id = cudaLaunchAttributeClusterDimension;
            at[1].val.clusterDim.x = SPLITS, at[1].val.clusterDim.y = 1, at[1].val.clusterDim.z = 1;
            cudaLaunchConfig_t cfg{};
            cfg.gridDim = dim3(SPLITS, HEADS);
            cfg.blockDim = dim3(256);
            cfg.attrs = at;
            cfg.numAttrs = cluster ? 2 : 1;
            CK(cudaLaunchKernelEx(&cfg, ak, attns[i], tr ? tr + (size_t)(2 * i) * MAXBLK * PTS : nullptr));
        }
        at[1].id = cudaLaunchAttributeCooperative;
        at[1].val.cooperative = 1;
        cudaLaunchConfig_t cfg{};
        cfg.gridDim = dim3(sms);
        cfg.blockDim = dim3(1024);
        cfg.attrs = at;
        cfg.numAttrs = coop ? 2 : 1;
        CK(cudaLaunchKernelEx(&cfg, chain_qkv, chains[i], tr ? tr + (size_t)(2 * i + 1) * MAXBLK * PTS : nullptr));
    };
    auto all_layers = [&](AttnKernel ak, bool cluster, bool with_attn, unsigned long long* tr) {
        for (int i = 0; i < NL; ++i) launch_layer(i, ak, cluster, with_attn, tr);
    };
    auto timed = [&](AttnKernel ak, bool cluster, bool with_attn) {
        return time_us(reps, [&] { all_layers(ak, cluster, with_attn, nullptr); }) / NL;
    };
    // The timeline of one pass: per layer, each step's min / mean / max over the blocks, relative
    // to the previous chain's last block end; printed as the mean over layers 1..NL-1.
    auto timeline = [&](AttnKernel ak, bool cluster, bool with_attn, const char* name) {
        CK(cudaMemset(trace, 0, trace_n * 8));
        all_layers(ak, cluster, with_attn, trace);
        CK(cudaDeviceSynchronize());
        std::vector<unsigned long long> t(trace_n);
        CK(cudaMemcpy(t.data(), trace, trace_n * 8, cudaMemcpyDeviceToHost));
        double sum[2][PTS][3] = {};
        int cnt[2][PTS] = {};
        double span = 0;
        for (int i = 1; i < NL; ++i) {
            // The reference: the end of the chain before (its last block).
            unsigned long long ref = 0;
            for (int b = 0; b < MAXBLK; ++b) ref = std::max(ref, t[((size_t)(2 * i - 1) * MAXBLK + b) * PTS + 9]);
            unsigned long long next_end = 0;
            for (int b = 0; b < MAXBLK; ++b) next_end = std::max(next_end, t[((size_t)(2 * i + 1) * MAXBLK + b) * PTS + 9]);
            span += (double)(next_end - ref);
            for (int k = 0; k < 2; ++k) {
                for (int pt = 0; pt < PTS; ++pt) {
                    double mn = 1e18, mx = -1e18, mean = 0;
                    int n = 0;
                    for (int b = 0; b < MAXBLK; ++b) {
                        const unsigned long long v = t[((size_t)(2 * i + k) * MAXBLK + b) * PTS + pt];
                        if (!v) continue;
                        const double d = (double)((long long)(v - ref));
                        mn = std::min(mn, d), mx = std::max(mx, d), mean += d, ++n;
                    }
                    if (!n) continue;
                    sum[k][pt][0] += mn, sum[k][pt][1] += mean / n, sum[k][pt][2] += mx;
                    ++cnt[k][pt];
                }
            }
        }
        printf("timeline, %s: a layer %.2f us (previous chain's end to this chain's end)\n", name, span / (NL - 1) / 1e3);
        const char* kn[2] = {"attention", "chain"};
        for (int k = 0; k < 2; ++k)
            for (int pt = 0; pt < PTS; ++pt)
                if (cnt[k][pt])
                    printf("  %-9s step %d: min %7.2f  mean %7.2f  max %7.2f us\n", kn[k], pt, sum[k][pt][0] / cnt[k][pt] / 1e3,
                           sum[k][pt][1] / cnt[k][pt] / 1e3, sum[k][pt][2] / cnt[k][pt] / 1e3);
    };
    struct V {
        const char* name;
        AttnKernel k;
        bool cluster, with_attn, coop;
        int pf0;
        int pfm = 0, pfd = 0, pfq = 0;  // lines of each warp's gate|up, down, next q|k|v rows pulled in at the start
    };
    const V vs[] = {
        {"the runtime's (run 27): cluster attention + wide chain", attn_cluster, true, true, false, 8},
        {"the next chain launched at the attention's start (run 26)", attn_cluster_early, true, true, false, 8},
        {"the chain cooperative (VLA_CHAIN_COOP=1)", attn_cluster, true, true, true, 8},
        {"attention without its merge", attn_nomerge, false, true, false, 8},
        {"attention stand-in (cache and q reads only)", attn_standin, false, true, false, 8},
        {"no attention launch (chains back to back)", attn_standin, false, false, false, 8},
        {"o prefetch 0", attn_cluster, true, true, false, 0},
        {"o prefetch 2.5 KB (whole rows)", attn_cluster, true, true, false, 20},
        {"gate|up rows' first 1 KB ahead (6.8 MB)", attn_cluster, true, true, false, 8, 8},
        {"gate|up rows' first 2 KB ahead (13.5 MB)", attn_cluster, true, true, false, 8, 16},
        {"gate|up rows' first 3 KB ahead (20 MB)", attn_cluster, true, true, false, 8, 24},
        {"gate|up rows' first 4 KB ahead (27 MB)", attn_cluster, true, true, false, 8, 32},
        {"gate|up rows whole ahead (54 MB)", attn_cluster, true, true, false, 8, 64},
        {"gate|up 2 KB, down rows' first 1 KB ahead", attn_cluster, true, true, false, 8, 16, 8},
        {"gate|up 2 KB, down 2 KB", attn_cluster, true, true, false, 8, 16, 16},
        {"gate|up 3 KB, o 2.5 KB (whole)", attn_cluster, true, true, false, 20, 24},
        {"gate|up 2 KB, next q|k|v 1 KB", attn_cluster, true, true, false, 8, 16, 0, 8},
        {"gate|up 2 KB, down 1 KB, next q|k|v 1 KB", attn_cluster, true, true, false, 8, 16, 8, 8},
        {"gate|up 2 KB ahead, no attention", attn_standin, false, false, false, 8, 16},
    };
    auto set = [&](const V& v) {
        coop = v.coop;
        for (auto& c : chains) c.c.pf0_lines = v.pf0, c.c.pf_mlp_lines = v.pfm, c.c.pf_down_lines = v.pfd, c.c.pf_qkv_lines = v.pfq;
    };
    for (int pass = 0; pass < 2; ++pass)
        for (const V& v : vs) {
            set(v);
            printf("%-58s %7.2f us/layer\n", v.name, timed(v.k, v.cluster, v.with_attn));
        }
    for (const V& v : vs) {
        set(v);
        timeline(v.k, v.cluster, v.with_attn, v.name);
    }
    return 0;
}
