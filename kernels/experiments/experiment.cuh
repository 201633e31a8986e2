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

// n words of two bf16 each, with random signs and mantissas and the exponent bits `expo` (0x3d00:
// magnitudes under 2^-4, 0x3c00: under 2^-7).
__global__ void fill_bf16_pairs(unsigned* p, size_t n, unsigned seed, unsigned expo) {
    for (size_t i = blockIdx.x * 256 + threadIdx.x; i < n; i += (size_t)gridDim.x * 256) {
        unsigned x = (unsigned)i * 2654435761u ^ seed;
        x ^= x >> 13;
        x *= 0x5bd1e995u;
        x ^= x >> 15;
        const unsigned lo = expo | (x & 0x80ffu), hi = expo | ((x >> 16) & 0x80ffu);
        p[i] = lo | (hi << 16);
    }
}
