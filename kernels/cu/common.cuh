// Shared prelude of every kernel source (prepended by vla-kernels before NVRTC compiles a file).
// No CUDA headers: bf16 is an `unsigned short` handled with bit operations and inline PTX, so NVRTC
// needs no include path. All activations are f32 in device memory; weights are bf16.
#pragma once

typedef unsigned short bf16_t;
typedef unsigned int u32;
typedef unsigned long long u64;

#define VLA_INF __int_as_float(0x7f800000)
#define VLA_DEVICE __device__ __forceinline__

// A timeline stamp at step `point` of a kernel (the decode chain's and the decode attention's
// steps): nothing here. An experiment that includes these sources (kernels/experiments) defines it
// first, to record the device clock there.
#ifndef VLA_STAMP
#define VLA_STAMP(point)
#endif

VLA_DEVICE float bf16_to_f32(bf16_t b) { return __uint_as_float(((u32)b) << 16); }

// Two packed bf16 (low half = element 0) to two floats.
VLA_DEVICE float bf16lo(u32 w) { return __uint_as_float(w << 16); }
VLA_DEVICE float bf16hi(u32 w) { return __uint_as_float(w & 0xffff0000u); }

// Round-to-nearest-even f32 -> packed bf16x2: `lo` goes to the low half (the lower k index).
VLA_DEVICE u32 pack_bf16x2(float lo, float hi) {
    u32 r;
    asm("cvt.rn.bf16x2.f32 %0, %1, %2;" : "=r"(r) : "f"(hi), "f"(lo));
    return r;
}

VLA_DEVICE bf16_t f32_to_bf16(float v) { return (bf16_t)(pack_bf16x2(v, 0.0f) & 0xffffu); }

VLA_DEVICE float gelu_erf(float x) { return 0.5f * x * (1.0f + erff(x * 0.70710678118654752440f)); }
VLA_DEVICE float silu(float x) { return x / (1.0f + expf(-x)); }

VLA_DEVICE float warp_sum(float v) {
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
    return v;
}
VLA_DEVICE float warp_max(float v) {
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, o));
    return v;
}

// Block-wide sum (MAX: maximum) for blockDim.x a multiple of 32 (<= 1024); `sh` holds 32 floats.
// All threads get it.
template <bool MAX>
VLA_DEVICE float block_reduce(float v, float* sh) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nw = blockDim.x >> 5;
    v = MAX ? warp_max(v) : warp_sum(v);
    __syncthreads();
    if (lane == 0) sh[warp] = v;
    __syncthreads();
    const float t = lane < nw ? sh[lane] : (MAX ? -VLA_INF : 0.0f);
    return MAX ? warp_max(t) : warp_sum(t);
}
VLA_DEVICE float block_sum(float v, float* sh) { return block_reduce<false>(v, sh); }
VLA_DEVICE float block_max(float v, float* sh) { return block_reduce<true>(v, sh); }

// Epilogue shared by the GEMM and GEMV kernels: y = act(acc + bias) * scale; out = y or out += y.
// act: 0 none, 1 exact GELU.
struct Epilogue {
    const float* bias;   // [N] or null
    const float* scale;  // [N] or null
    int act;
    int residual;
};

VLA_DEVICE float apply_epilogue(const Epilogue& e, float acc, int col) {
    if (e.bias) acc += e.bias[col];
    if (e.act == 1) acc = gelu_erf(acc);
    if (e.scale) acc *= e.scale[col];
    return acc;
}

VLA_DEVICE void store_out(const Epilogue& e, float* p, float v) {
    if (e.residual) *p += v; else *p = v;
}

// ---- Programmatic dependent launch (Hopper; no-ops before sm_90) ----
// A kernel launched with programmatic stream serialization may start while the kernel before it
// still runs; `pdl_wait` blocks until that kernel has finished and its writes are visible, so
// whatever precedes it must not read the predecessor's outputs. `pdl_trigger` lets the next
// kernel's blocks be scheduled once every block of this one has started.
VLA_DEVICE void pdl_wait() {
#if __CUDA_ARCH__ >= 900
    asm volatile("griddepcontrol.wait;\n" ::: "memory");
#endif
}
VLA_DEVICE void pdl_trigger() {
#if __CUDA_ARCH__ >= 900
    asm volatile("griddepcontrol.launch_dependents;\n" ::: "memory");
#endif
}

// ---- The grid barrier of the persistent decode chains (gemv.cu, gemv_sm90.cu) ----
// Every block of the grid arrives, then all leave; memory written before is visible after. One
// atomic a block and nothing else on the way out: block 0 adds 2^31 - (n - 1) and the others 1, so
// the word gains exactly 2^31 once all n have arrived. Its top bit flips, its low bits come back to
// where they were (for the next barrier and the next launch, of any grid), and each block waits
// for the flip against the value its own atomic returned. The form before read a generation
// first, and the last block reset the count (its round trip) before bumping that generation: two
// trips to L2 more on the path from the slowest block to the rest. Bounded: a block that never
// arrives (a grid the GPU could not hold at once) traps after 4 s, a launch error the host
// reports, instead of hanging the GPU. The atomic carries the release and each poll the acquire
// (PTX's gpu scope), where a fence before the atomic and after the wait did the same at more cost:
// an experiment's five barriers of 132 blocks took 5.31 against 6.76 µs on an H100, of 528 blocks
// 9.69 against 12.17 (`kernels/experiments/narrow_chain.cu`).
VLA_DEVICE void grid_barrier(unsigned* bar) {
    __syncthreads();
    if (threadIdx.x == 0) {
        const unsigned add = blockIdx.x == 0 ? 0x80000000u - (gridDim.x - 1) : 1u;
        unsigned old, cur;
        asm volatile("atom.add.release.gpu.global.u32 %0, [%1], %2;\n" : "=r"(old) : "l"(bar), "r"(add) : "memory");
        u64 t0 = 0;
        for (u32 i = 0;; ++i) {
            asm volatile("ld.acquire.gpu.global.u32 %0, [%1];\n" : "=r"(cur) : "l"(bar) : "memory");
            if ((cur ^ old) & 0x80000000u) break;
            if ((i & 1023) == 1023) {  // no timer read in a wait that ends sooner
                u64 t;
                asm volatile("mov.u64 %0, %%globaltimer;\n" : "=l"(t));
                if (t0 == 0) t0 = t;
                else if (t - t0 > 4000000000ull) __trap();
            }
        }
    }
    __syncthreads();
}

// ---- Ampere+ asynchronous copies and tensor-core primitives (inline PTX) ----
VLA_DEVICE u32 smem_u32(const void* p) { return (u32)__cvta_generic_to_shared(p); }

// 16-byte global -> shared copy; `src_bytes` < 16 zero-fills the rest (0 = all zeros).
// The shared address comes already converted, so address arithmetic stays in 32 bits.
VLA_DEVICE void cp_async16_u32(u32 smem, const void* gmem, int src_bytes) {
    asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(smem), "l"(gmem), "r"(src_bytes));
}
VLA_DEVICE void cp_async4(void* smem, const void* gmem, int src_bytes) {
    asm volatile("cp.async.ca.shared.global [%0], [%1], 4, %2;\n" ::"r"(smem_u32(smem)), "l"(gmem), "r"(src_bytes));
}
VLA_DEVICE void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::); }
template <int N>
VLA_DEVICE void cp_async_wait() { asm volatile("cp.async.wait_group %0;\n" ::"n"(N)); }

VLA_DEVICE void ldmatrix_x4(u32& r0, u32& r1, u32& r2, u32& r3, const void* smem) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
                 : "r"(smem_u32(smem)));
}

// Four transposed 8x8 b16 matrices: for B operands stored k-major (rows = k), e.g. V in P·V.
VLA_DEVICE void ldmatrix_x4_trans(u32& r0, u32& r1, u32& r2, u32& r3, const void* smem) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
                 : "r"(smem_u32(smem)));
}

// D = A(16x16 bf16, row) * B(16x8 bf16, col) + D, f32 accumulators.
VLA_DEVICE void mma_bf16_16816(float* d, const u32* a, u32 b0, u32 b1) {
    // Not volatile: a pure register operation, which the compiler may then schedule between the
    // next fragment loads.
    asm(
        "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, "
        "{%0,%1,%2,%3};\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
        : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

// ---- Thread-block clusters (Hopper; absent before sm_90) ----
#if __CUDA_ARCH__ >= 900
VLA_DEVICE u32 cluster_rank() {
    u32 r;
    asm volatile("mov.u32 %0, %%cluster_ctarank;\n" : "=r"(r));
    return r;
}
// Every thread of every block of the cluster (not .aligned: the producer warp arrives diverged).
VLA_DEVICE void cluster_sync() { asm volatile("barrier.cluster.arrive.release;\nbarrier.cluster.wait.acquire;\n" ::: "memory"); }
// Stores v at `p` (this block's shared memory) in the shared memory of the cluster's block `cta`.
VLA_DEVICE void st_cluster_f32(const float* p, u32 cta, float v) {
    asm volatile("{\n.reg .b32 ra;\nmapa.shared::cluster.u32 ra, %0, %1;\nst.shared::cluster.f32 [ra], %2;\n}\n" ::"r"(
                     smem_u32(p)),
                 "r"(cta), "f"(v)
                 : "memory");
}
#endif
