// An experiment, not part of the runtime: the LLaMA prefill's RoPE and attention at width 70 %'s
// shape (280 rows, 10 heads of 128, causal) and at the 7B's (32 heads), with the runtime's own
// kernels (rope.cu and attention.cu included): rope_qk then attn_tc2_d128 on the f32 cache rows,
// against rope_qk16 (which also writes the rotated keys and the values as bf16) then
// attn_tc16_d128 (those bf16 rows copied with cp.async, two stages a key group). It checks that
// both give the same bits and prints µs a launch of each kernel and of each pair.
//
// Build (PyPI's nvcc 13.0 is enough): nvcc -O3 -arch=sm_90a -o prefill_attention prefill_attention.cu;
// run: ./prefill_attention [reps].
#include "experiment.cuh"

#include <cstring>
#include <vector>

#include "../cu/common.cuh"
#include "../cu/attention_decode.cuh"
#include "../cu/attention.cu"
#include "../cu/rope.cu"

constexpr int T = 280, HD = 128;

struct Case {
    int heads;
    float *q, *k, *v, *q2, *k2, *o1, *o2;
    bf16_t *k16, *v16;
    float2* cs;
};

// (cos, sin) of random angles: rotations keep the rows' norms over repeated passes.
__global__ void fill_cs(float2* cs, size_t n) {
    for (size_t i = blockIdx.x * 256 + threadIdx.x; i < n; i += (size_t)gridDim.x * 256) {
        const float a = (float)(experiment_hash(i, 9u) & 0xffff) * (6.2831853f / 65536.0f);
        cs[i] = make_float2(cosf(a), sinf(a));
    }
}

int main(int argc, char** argv) {
    const int reps = argc > 1 ? atoi(argv[1]) : 200;
    constexpr int SMEM2 = 2 * 2 * 64 * (HD + 8) * 2, SMEM16 = 2 * SMEM2;
    CK(cudaFuncSetAttribute(attn_tc2_d128, cudaFuncAttributeMaxDynamicSharedMemorySize, SMEM2));
    CK(cudaFuncSetAttribute(attn_tc16_d128, cudaFuncAttributeMaxDynamicSharedMemorySize, SMEM16));
    for (int heads : {10, 32}) {
        const size_t w = (size_t)heads * HD, n = (size_t)T * w;
        Case c{heads};
        for (float** b : {&c.q, &c.k, &c.v, &c.q2, &c.k2, &c.o1, &c.o2}) CK(cudaMalloc(b, n * 4));
        CK(cudaMalloc(&c.k16, n * 2));
        CK(cudaMalloc(&c.v16, n * 2));
        CK(cudaMalloc(&c.cs, (size_t)T * HD / 2 * sizeof(float2)));
        fill_f32<<<256, 256>>>(c.q, n, 1u, 4.0f);
        fill_f32<<<256, 256>>>(c.k, n, 2u, 4.0f);
        fill_f32<<<256, 256>>>(c.v, n, 3u, 4.0f);
        fill_cs<<<64, 256>>>(c.cs, (size_t)T * HD / 2);
        CK(cudaMemcpy(c.q2, c.q, n * 4, cudaMemcpyDeviceToDevice));
        CK(cudaMemcpy(c.k2, c.k, n * 4, cudaMemcpyDeviceToDevice));
        CK(cudaMemset(c.o1, 0xff, n * 4));  // poison: NaN until written
        CK(cudaMemset(c.o2, 0xff, n * 4));

        RopeParams r{};
        r.X = c.q, r.Y = c.k, r.cs = c.cs, r.rows = T, r.heads = heads, r.heads_y = heads, r.hd = HD;
        r.ldx = (int)w, r.ldy = (int)w, r.pos0 = 0;
        RopeParams r16 = r;
        r16.X = c.q2, r16.Y = c.k2, r16.V = c.v, r16.Y16 = c.k16, r16.V16 = c.v16;
        const int rope_grid = (int)((size_t)T * 2 * heads * HD / 2 / 256 + 1);

        AttnParams a{};
        a.Q = c.q, a.K = c.k, a.V = c.v, a.O = c.o1;
        a.q_rows = T, a.kv_rows = T, a.heads = heads, a.kv_heads = heads, a.hd = HD;
        a.ldq = (int)w, a.ldk = (int)w, a.ldv = (int)w, a.ldo = (int)w;
        a.causal = 1, a.causal_off = 0, a.splits = 1, a.scale = 0.08838834764831845f;
        AttnParams a16 = a;
        a16.Q = c.q2, a16.K = c.k2, a16.O = c.o2, a16.K16 = c.k16, a16.V16 = c.v16;
        const dim3 grid(heads, (T + 63) / 64);

        // One pass of each for the bits (RoPE once: it rotates in place).
        rope_qk<<<rope_grid, 256>>>(r);
        rope_qk16<<<rope_grid, 256>>>(r16);
        attn_tc2_d128<<<grid, 256, SMEM2>>>(a);
        attn_tc16_d128<<<grid, 256, SMEM16>>>(a16);
        CK(cudaDeviceSynchronize());
        std::vector<float> h1(n), h2(n), hq(n), hq2(n);
        CK(cudaMemcpy(h1.data(), c.o1, n * 4, cudaMemcpyDeviceToHost));
        CK(cudaMemcpy(h2.data(), c.o2, n * 4, cudaMemcpyDeviceToHost));
        CK(cudaMemcpy(hq.data(), c.k, n * 4, cudaMemcpyDeviceToHost));
        CK(cudaMemcpy(hq2.data(), c.k2, n * 4, cudaMemcpyDeviceToHost));
        size_t diff = 0, nan = 0;
        for (size_t i = 0; i < n; ++i) {
            diff += memcmp(&h1[i], &h2[i], 4) != 0;
            nan += h1[i] != h1[i];
        }
        const bool keys_same = memcmp(hq.data(), hq2.data(), n * 4) == 0;
        printf("%d heads: outputs differing in bits %zu of %zu (NaN in the f32 path's: %zu); rotated keys the same: %s\n",
               heads, diff, n, nan, keys_same ? "yes" : "no");

        const double t_rope = time_us(reps, [&] { rope_qk<<<rope_grid, 256>>>(r); });
        const double t_rope16 = time_us(reps, [&] { rope_qk16<<<rope_grid, 256>>>(r16); });
        const double t_att = time_us(reps, [&] { attn_tc2_d128<<<grid, 256, SMEM2>>>(a); });
        const double t_att16 = time_us(reps, [&] { attn_tc16_d128<<<grid, 256, SMEM16>>>(a16); });
        const double t_pair = time_us(reps, [&] {
            rope_qk<<<rope_grid, 256>>>(r);
            attn_tc2_d128<<<grid, 256, SMEM2>>>(a);
        });
        const double t_pair16 = time_us(reps, [&] {
            rope_qk16<<<rope_grid, 256>>>(r16);
            attn_tc16_d128<<<grid, 256, SMEM16>>>(a16);
        });
        printf("%d heads, µs a launch: rope_qk %.2f, rope_qk16 %.2f, attn_tc2_d128 %.2f, attn_tc16_d128 %.2f; "
               "pairs: f32 %.2f, bf16 %.2f\n",
               heads, t_rope, t_rope16, t_att, t_att16, t_pair, t_pair16);
    }
    return 0;
}
