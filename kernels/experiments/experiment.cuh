// What the experiments in this folder share: the check of a CUDA call and random bf16 weights.
#pragma once
#include <cuda_runtime.h>

#include <cstdio>
#include <cstdlib>

#define CK(x)                                                                                 \
    do {                                                                                      \
        cudaError_t e = (x);                                                                  \
        if (e != cudaSuccess) {                                                               \
            fprintf(stderr, "%s:%d %s: %s\n", __FILE__, __LINE__, #x, cudaGetErrorString(e)); \
            exit(1);                                                                          \
        }                                                                                     \
    } while (0)

// A hash of element i's index and a seed: the experiments' random values.
__device__ __forceinline__ unsigned experiment_hash(size_t i, unsigned seed) {
    unsigned x = (unsigned)i * 2654435761u ^ seed;
    x ^= x >> 13;
    x *= 0x5bd1e995u;
    x ^= x >> 15;
    return x;
}

// n words of two bf16 each, with random signs and mantissas and the exponent bits `expo` (0x3d00:
// magnitudes under 2^-4, 0x3c00: under 2^-7).
__global__ void fill_bf16_pairs(unsigned* p, size_t n, unsigned seed, unsigned expo) {
    for (size_t i = blockIdx.x * 256 + threadIdx.x; i < n; i += (size_t)gridDim.x * 256) {
        const unsigned x = experiment_hash(i, seed);
        const unsigned lo = expo | (x & 0x80ffu), hi = expo | ((x >> 16) & 0x80ffu);
        p[i] = lo | (hi << 16);
    }
}

// µs a repetition of `f` (launches on the default stream): one pass untimed, then `reps` passes
// between two events.
template <class F>
double time_us(int reps, const F& f) {
    cudaEvent_t e0, e1;
    CK(cudaEventCreate(&e0));
    CK(cudaEventCreate(&e1));
    f();
    CK(cudaDeviceSynchronize());
    CK(cudaEventRecord(e0));
    for (int r = 0; r < reps; ++r) f();
    CK(cudaEventRecord(e1));
    CK(cudaEventSynchronize(e1));
    CK(cudaGetLastError());
    float ms;
    CK(cudaEventElapsedTime(&ms, e0, e1));
    CK(cudaEventDestroy(e0));
    CK(cudaEventDestroy(e1));
    return ms * 1000.0 / reps;
}

// n uniform random floats in [-scale / 2, scale / 2).
__global__ void fill_f32(float* p, size_t n, unsigned seed, float scale) {
    for (size_t i = blockIdx.x * 256 + threadIdx.x; i < n; i += (size_t)gridDim.x * 256)
        p[i] = ((float)(experiment_hash(i, seed) & 0xffffff) / 16777216.0f - 0.5f) * scale;
}
