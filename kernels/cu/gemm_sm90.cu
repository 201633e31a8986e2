// Hopper GEMM (compiled for sm_90a only, appended to gemm.cu so it shares GemmParams and
// gemm_store): warpgroup MMA (wgmma.mma_async m64nNk16, bf16 -> f32) reading both operands from
// shared memory through matrix descriptors, the operands brought in by the Tensor Memory
// Accelerator. Same contract as gemm_body: C[m, n] = sum_k A[m, k] W[n, k], any M and N, K tiles of
// 64, split-K partials, the fused epilogue, the DUAL SiLU·mul. (Run 8's tiles, one warpgroup fed by
// cp.async behind a block barrier, reached 20–54 % of cuBLAS; these 39–80 %: docs/performance.md.)

// Descriptor of a K-major operand in the 128-byte swizzle: rows of 128 B (64 bf16), 8-row atoms of
// 1024 B (SBO) in which the 16-byte chunk c of row r sits at chunk c ^ r; LBO unused (1 by convention),
// swizzle mode 1 in bits 62–63.
VLA_DEVICE u64 wg_desc(u32 saddr) {
    return (u64)((saddr & 0x3FFFF) >> 4) | (1ull << 16) | ((u64)(1024 >> 4) << 32) | (1ull << 62);
}
VLA_DEVICE void wg_fence() { asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory"); }
VLA_DEVICE void wg_commit() { asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory"); }
VLA_DEVICE void wg_wait0() { asm volatile("wgmma.wait_group.sync.aligned 0;\n" ::: "memory"); }

// d[0..63] += A(64 × 16) · B(16 × 128), both K-major in shared memory.
VLA_DEVICE void wgmma_m64n128k16(float* d, u64 da, u64 db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n128k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63}, %64, %65, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63])
        : "l"(da), "l"(db));
}

// d[0..31] += A(64 × 16) · B(16 × 64), both K-major in shared memory.
VLA_DEVICE void wgmma_m64n64k16(float* d, u64 da, u64 db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n64k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31}, %32, %33, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31])
        : "l"(da), "l"(db));
}

// d[0..35] += A(64 × 16) · B(16 × 72), both K-major in shared memory.
VLA_DEVICE void wgmma_m64n72k16(float* d, u64 da, u64 db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n72k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35}, %36, %37, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35])
        : "l"(da), "l"(db));
}

// d[0..47] += A(64 × 16) · B(16 × 96), both K-major in shared memory.
VLA_DEVICE void wgmma_m64n96k16(float* d, u64 da, u64 db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n96k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47}, %48, %49, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47])
        : "l"(da), "l"(db));
}

// d[0..95] += A(64 × 16) · B(16 × 192), both K-major in shared memory.
VLA_DEVICE void wgmma_m64n192k16(float* d, u64 da, u64 db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n192k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63, %64, %65, %66, %67, %68, %69, %70, %71, %72, %73, %74, %75, %76, %77, %78, %79, %80, %81, %82, %83, %84, %85, %86, %87, %88, %89, %90, %91, %92, %93, %94, %95}, %96, %97, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63]), "+f"(d[64]), "+f"(d[65]), "+f"(d[66]), "+f"(d[67]), "+f"(d[68]), "+f"(d[69]), "+f"(d[70]), "+f"(d[71]), "+f"(d[72]), "+f"(d[73]), "+f"(d[74]), "+f"(d[75]), "+f"(d[76]), "+f"(d[77]), "+f"(d[78]), "+f"(d[79]), "+f"(d[80]), "+f"(d[81]), "+f"(d[82]), "+f"(d[83]), "+f"(d[84]), "+f"(d[85]), "+f"(d[86]), "+f"(d[87]), "+f"(d[88]), "+f"(d[89]), "+f"(d[90]), "+f"(d[91]), "+f"(d[92]), "+f"(d[93]), "+f"(d[94]), "+f"(d[95])
        : "l"(da), "l"(db));
}

// d[0..71] += A(64 × 16) · B(16 × 144), both K-major in shared memory.
VLA_DEVICE void wgmma_m64n144k16(float* d, u64 da, u64 db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n144k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63, %64, %65, %66, %67, %68, %69, %70, %71}, %72, %73, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63]), "+f"(d[64]), "+f"(d[65]), "+f"(d[66]), "+f"(d[67]), "+f"(d[68]), "+f"(d[69]), "+f"(d[70]), "+f"(d[71])
        : "l"(da), "l"(db));
}

// d[0..127] += A(64 × 16) · B(16 × 256), both K-major in shared memory.
VLA_DEVICE void wgmma_m64n256k16(float* d, u64 da, u64 db) {
    asm volatile(
        "{\n.reg .pred p;\nsetp.ne.b32 p, 1, 0;\n"
        "wgmma.mma_async.sync.aligned.m64n256k16.f32.bf16.bf16 {%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, %16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31, %32, %33, %34, %35, %36, %37, %38, %39, %40, %41, %42, %43, %44, %45, %46, %47, %48, %49, %50, %51, %52, %53, %54, %55, %56, %57, %58, %59, %60, %61, %62, %63, %64, %65, %66, %67, %68, %69, %70, %71, %72, %73, %74, %75, %76, %77, %78, %79, %80, %81, %82, %83, %84, %85, %86, %87, %88, %89, %90, %91, %92, %93, %94, %95, %96, %97, %98, %99, %100, %101, %102, %103, %104, %105, %106, %107, %108, %109, %110, %111, %112, %113, %114, %115, %116, %117, %118, %119, %120, %121, %122, %123, %124, %125, %126, %127}, %128, %129, p, 1, 1, 0, 0;\n}\n"
        : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3]), "+f"(d[4]), "+f"(d[5]), "+f"(d[6]), "+f"(d[7]), "+f"(d[8]), "+f"(d[9]), "+f"(d[10]), "+f"(d[11]), "+f"(d[12]), "+f"(d[13]), "+f"(d[14]), "+f"(d[15]), "+f"(d[16]), "+f"(d[17]), "+f"(d[18]), "+f"(d[19]), "+f"(d[20]), "+f"(d[21]), "+f"(d[22]), "+f"(d[23]), "+f"(d[24]), "+f"(d[25]), "+f"(d[26]), "+f"(d[27]), "+f"(d[28]), "+f"(d[29]), "+f"(d[30]), "+f"(d[31]), "+f"(d[32]), "+f"(d[33]), "+f"(d[34]), "+f"(d[35]), "+f"(d[36]), "+f"(d[37]), "+f"(d[38]), "+f"(d[39]), "+f"(d[40]), "+f"(d[41]), "+f"(d[42]), "+f"(d[43]), "+f"(d[44]), "+f"(d[45]), "+f"(d[46]), "+f"(d[47]), "+f"(d[48]), "+f"(d[49]), "+f"(d[50]), "+f"(d[51]), "+f"(d[52]), "+f"(d[53]), "+f"(d[54]), "+f"(d[55]), "+f"(d[56]), "+f"(d[57]), "+f"(d[58]), "+f"(d[59]), "+f"(d[60]), "+f"(d[61]), "+f"(d[62]), "+f"(d[63]), "+f"(d[64]), "+f"(d[65]), "+f"(d[66]), "+f"(d[67]), "+f"(d[68]), "+f"(d[69]), "+f"(d[70]), "+f"(d[71]), "+f"(d[72]), "+f"(d[73]), "+f"(d[74]), "+f"(d[75]), "+f"(d[76]), "+f"(d[77]), "+f"(d[78]), "+f"(d[79]), "+f"(d[80]), "+f"(d[81]), "+f"(d[82]), "+f"(d[83]), "+f"(d[84]), "+f"(d[85]), "+f"(d[86]), "+f"(d[87]), "+f"(d[88]), "+f"(d[89]), "+f"(d[90]), "+f"(d[91]), "+f"(d[92]), "+f"(d[93]), "+f"(d[94]), "+f"(d[95]), "+f"(d[96]), "+f"(d[97]), "+f"(d[98]), "+f"(d[99]), "+f"(d[100]), "+f"(d[101]), "+f"(d[102]), "+f"(d[103]), "+f"(d[104]), "+f"(d[105]), "+f"(d[106]), "+f"(d[107]), "+f"(d[108]), "+f"(d[109]), "+f"(d[110]), "+f"(d[111]), "+f"(d[112]), "+f"(d[113]), "+f"(d[114]), "+f"(d[115]), "+f"(d[116]), "+f"(d[117]), "+f"(d[118]), "+f"(d[119]), "+f"(d[120]), "+f"(d[121]), "+f"(d[122]), "+f"(d[123]), "+f"(d[124]), "+f"(d[125]), "+f"(d[126]), "+f"(d[127])
        : "l"(da), "l"(db));
}


// ---------------------------------------------------------------------------------------------
// TMA tiles: one thread issues a 2-D box copy per operand and stage (the copy engine writes the
// 128-byte swizzled layout wg_desc describes), and an mbarrier ring orders copies and MMAs:
// `full[s]` completes when stage s's bytes have landed, `empty[s]` when both consumer warpgroups'
// MMAs that read it are done.
// Block: warps 0–7 are two consumer warpgroups, warp 8 the producer (288 threads: up to 224
// registers each, enough for a 64 × 256 f32 accumulator per consumer thread). Each consumer keeps
// one batch of MMAs in flight (`wgmma.wait_group 1`) while it waits for the next stage.
//
// BM = 128: the consumers take the two m64 row halves, each over all BN columns; BM = 64: both take
// the 64 rows, each over half of the columns (less padding at M = 261 or 280). Row tiles vary
// fastest in the grid (blockIdx.x), so the blocks that read one weight tile run together and the
// weights come from HBM once. Ragged M, N and K are zero-filled by the copy engine (the tensor maps
// carry the real extents); split-K ranges are multiples of 64, so no box crosses into the next.

// A CUtensorMap (opaque, 128 bytes; CUDA 13 aligns it to 128).
struct __align__(128) TensorMap {
    unsigned long long v[16];
};

// A grouped launch (`on`): three products of one A, such as a prefill's q, k and v, in one grid.
// Its column tiles take W's product (g's N, C, ldc), then W2's, then W3's (n, c, ldc below), so
// that three products of a fraction of a wave each fill one wave together. No split-K, and only
// the plain epilogue (no bias, residual or bf16 output).
struct TmaGroup {
    long long c[2];  // float* outputs of the second and third products
    int n[2], ldc[2];
    int on;
    // A prefill's q|k|v (swapped tiles, `tmat_store`): with rope_hd, the first two products are
    // rotated (RoPE, head dim rope_hd, row r at position r) as `rope_qk` rotates them, and with
    // k16 the second and third are also stored as bf16 rows of their width (`rope_qk16`'s).
    int rope_hd;
    const float2* cs;  // (cos, sin) of position p, pair i at cs[p * (rope_hd / 2) + i]
    bf16_t *k16, *v16;
};

// `a`: A [M][K] in boxes of 64 (K) × BM rows; `w`, `w2`: W [N][K] (DUAL: gate and up; grouped: the
// first and second products) in boxes of 64 × (BN, or a DUAL consumer's half of its columns) rows;
// in a cluster, of one block's share of them, and `wl`, `w2l` of the last block's (larger) share;
// `w3`: a grouped launch's third weight.
struct __align__(128) TmaGemmParams {
    TensorMap a, w, w2, wl, w2l;
    GemmParams g;
    TensorMap w3;
    TmaGroup grp;
    int early_w;  // launched programmatically: the first stages' weights go out before the wait
};

VLA_DEVICE void mbar_init(u32 bar, u32 count) {
    asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;\n" ::"r"(bar), "r"(count) : "memory");
}
VLA_DEVICE void mbar_expect_tx(u32 bar, u32 bytes) {
    asm volatile("mbarrier.arrive.expect_tx.shared::cta.b64 _, [%0], %1;\n" ::"r"(bar), "r"(bytes) : "memory");
}
VLA_DEVICE void mbar_arrive(u32 bar) {
    asm volatile("mbarrier.arrive.shared::cta.b64 _, [%0];\n" ::"r"(bar) : "memory");
}
VLA_DEVICE void mbar_wait(u32 bar, u32 parity) {
    asm volatile(
        "{\n.reg .pred done;\nWAIT:\n"
        "mbarrier.try_wait.parity.shared::cta.b64 done, [%0], %1;\n"
        "@!done bra WAIT;\n}\n" ::"r"(bar),
        "r"(parity)
        : "memory");
}
// Starts fetching a tensor map (a kernel parameter) into the copy engine's descriptor cache, so
// the first box copy does not wait for it.
VLA_DEVICE void tma_prefetch_map(const TensorMap* map) {
    asm volatile("prefetch.tensormap [%0];\n" ::"l"(reinterpret_cast<u64>(map)) : "memory");
}
VLA_DEVICE void tma_load_2d(u32 dst, const TensorMap* map, int c0, int c1, u32 bar) {
    asm volatile(
        "cp.async.bulk.tensor.2d.shared::cluster.global.mbarrier::complete_tx::bytes [%0], [%1, {%2, %3}], [%4];\n" ::"r"(dst),
        "l"(reinterpret_cast<u64>(map)), "r"(c0), "r"(c1), "r"(bar)
        : "memory");
}
VLA_DEVICE void wg_wait1() { asm volatile("wgmma.wait_group.sync.aligned 1;\n" ::: "memory"); }

// Clusters (the `_c2` / `_c3` tiles): CM blocks along M share each weight tile. Each loads 1/CM of
// its rows and the copy engine multicasts them into every block of the cluster, so a weight tile
// crosses L2 once per cluster instead of once per row tile (at M = 280 three times with 128-row
// tiles; by run 9's figures the prefill products are bound by that L2 traffic, not by the MMAs).
// (cluster_rank and cluster_sync: common.cuh.)
// Arrive on the barrier at offset `bar` of the cluster's block `cta`.
VLA_DEVICE void mbar_arrive_cluster(u32 bar, u32 cta) {
    asm volatile(
        "{\n.reg .b32 ra;\nmapa.shared::cluster.u32 ra, %0, %1;\n"
        "mbarrier.arrive.shared::cluster.b64 _, [ra];\n}\n" ::"r"(bar),
        "r"(cta)
        : "memory");
}
// A box copied into the same offset `dst` of every block in `mask`, completing bytes on each one's
// barrier at offset `bar`.
VLA_DEVICE void tma_load_2d_multicast(u32 dst, const TensorMap* map, int c0, int c1, u32 bar, unsigned short mask) {
    asm volatile(
        "cp.async.bulk.tensor.2d.shared::cluster.global.mbarrier::complete_tx::bytes.multicast::cluster [%0], [%1, {%2, %3}], [%4], %5;\n" ::"r"(dst),
        "l"(reinterpret_cast<u64>(map)), "r"(c0), "r"(c1), "r"(bar), "h"(mask)
        : "memory");
}
// mbar_wait where the arrivals come from other blocks too, bounded: a protocol error traps after
// 4 s (a launch error the host reports) instead of hanging the GPU. Default (CTA-scope) semantics,
// as for the remote arrivals: the data behind these barriers moves through the copy engine, whose
// transaction counts order it, not through generic memory. With `.acquire.cluster` and
// `.release.cluster` every poll and arrival was a cluster-scope fence: the cluster tiles ran at
// 7–33 % of cuBLAS, with L2 traffic out of proportion to their work (Nsight Compute, 2026-12-22).
VLA_DEVICE void mbar_wait_cluster(u32 bar, u32 parity) {
    u64 t0 = 0;
    for (u32 i = 0;; ++i) {
        u32 done;
        asm volatile(
            "{\n.reg .pred p;\nmbarrier.try_wait.parity.shared::cta.b64 p, [%1], %2;\nselp.u32 %0, 1, 0, p;\n}\n"
            : "=r"(done)
            : "r"(bar), "r"(parity)
            : "memory");
        if (done) return;
        // The clock from the 1024th failed poll on, so a short wait reads no timer (run 18: no
        // change it could measure either way).
        if ((i & 1023) == 1023) {
            u64 t;
            asm volatile("mov.u64 %0, %%globaltimer;\n" : "=l"(t));
            if (t0 == 0) t0 = t;
            else if (t - t0 > 4000000000ull) __trap();
        }
    }
}

template <int NC>
VLA_DEVICE void wgmma_k16(float* d, u64 da, u64 db) {
    if constexpr (NC == 64) wgmma_m64n64k16(d, da, db);
    else if constexpr (NC == 72) wgmma_m64n72k16(d, da, db);
    else if constexpr (NC == 96) wgmma_m64n96k16(d, da, db);
    else if constexpr (NC == 144) wgmma_m64n144k16(d, da, db);
    else if constexpr (NC == 128) wgmma_m64n128k16(d, da, db);
    else if constexpr (NC == 192) wgmma_m64n192k16(d, da, db);
    else wgmma_m64n256k16(d, da, db);
}

// A grouped launch: column tile `by` (of `bn` columns) past the first product's tiles belongs to the
// second or third product, whose output, width, stride and weight map replace the first's; `by`
// becomes the tile within its product. Returns the weight map to load.
VLA_DEVICE const TensorMap* tma_group_select(const TmaGemmParams& P, GemmParams& p, int& by, int bn, int* which = nullptr) {
    if (!P.grp.on) return &P.w;
    const int t0 = (p.N + bn - 1) / bn, t1 = (P.grp.n[0] + bn - 1) / bn;
    const int gi = by < t0 ? 0 : (by < t0 + t1 ? 1 : 2);
    if (which) *which = gi;
    if (gi == 0) return &P.w;
    by -= gi == 1 ? t0 : t0 + t1;
    p.C = reinterpret_cast<float*>(P.grp.c[gi - 1]);
    p.N = P.grp.n[gi - 1];
    p.ldc = P.grp.ldc[gi - 1];
    return gi == 1 ? &P.w2 : &P.w3;
}

// The stage barriers of a TMA tile (thread 256, the producer's first lane, initializes them):
// `full[s]` takes the producer's arrival and the stage's bytes, `empty[s]` lane 0 of each consumer
// warp of the cluster. Then, in a cluster, every block's are initialized before any is written.
template <int STAGES, int CM>
VLA_DEVICE void tma_barriers_init(u32 full, u32 empty) {
    if (threadIdx.x == 256) {
#pragma unroll
        for (int s = 0; s < STAGES; ++s) {
            mbar_init(full + 8 * s, 1);
            mbar_init(empty + 8 * s, 8 * CM);
        }
        asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
    }
    __syncthreads();
    // Launched programmatically on Hopper (not in clusters): the launch and the setup above overlap
    // the kernel before. Every access to what that kernel may still read or write (A, the
    // epilogue's bias, residual and output) comes after the wait. The producer lane of a tile
    // outside a cluster waits in tma_produce instead, after its first stages' weights.
    pdl_trigger();
    if (CM > 1 || threadIdx.x != 256) pdl_wait();
    if constexpr (CM > 1) cluster_sync();
}

template <int CM>
VLA_DEVICE void tma_stage_wait(u32 bar, u32 parity) {
    if constexpr (CM > 1) mbar_wait_cluster(bar, parity);
    else mbar_wait(bar, parity);
}

// The producer lane's loop: per K tile, once the consumers have handed its stage back, the stage
// expects STAGE bytes and gets the activation box (`load_act(kt, stage, bar)`) and the weight boxes
// (`load_w`). With `early` (a programmatic launch outside a cluster) the first STAGES tiles'
// weights go out before the programmatic wait: weights are no kernel's output, so they stream in
// while the kernel before (a norm, the attention's conversion) still runs, and the first MMAs wait
// only for the activations. A stage's barrier completes once both its arrival and all its bytes
// are in, in whatever order they land.
template <int STAGES, int STAGE, int CM, typename LA, typename LW>
VLA_DEVICE void tma_produce(u32 base, u32 full, u32 empty, int ktiles, bool early, LA load_act, LW load_w) {
    const int pre = CM == 1 && early ? min(STAGES, ktiles) : 0;
    for (int kt = 0; kt < pre; ++kt) {
        mbar_expect_tx(full + 8 * kt, STAGE);
        load_w(kt, base + kt * STAGE, full + 8 * kt);
    }
    if constexpr (CM == 1) pdl_wait();
    for (int kt = 0; kt < ktiles; ++kt) {
        const int s = kt % STAGES;
        if (kt >= STAGES) tma_stage_wait<CM>(empty + 8 * s, ((kt / STAGES) - 1) & 1);
        const u32 st = base + s * STAGE, bar = full + 8 * s;
        // All STAGE bytes land here (in a cluster, the weight shares from every block).
        if (kt >= pre) mbar_expect_tx(bar, STAGE);
        load_act(kt, st, bar);
        if (kt >= pre) load_w(kt, st, bar);
    }
}

// A consumer warpgroup's main loop: per K tile, its stage's MMAs (A at `a_off`, B at `b_off` in
// the stage) with one batch kept in flight, then the stage before handed back to the producer (in
// a cluster, to every block's: each writes a share of the stage everywhere).
// MT: m64 row blocks of A per consumer (64 rows apart in the stage), each with its NC / 2
// accumulators after the one before.
template <int NC, int STAGES, int STAGE, int CM, int MT = 1>
VLA_DEVICE void tma_mma_loop(float* acc, u32 base, u32 full, u32 empty, u32 a_off, u32 b_off, int ktiles) {
    for (int kt = 0; kt < ktiles; ++kt) {
        const int s = kt % STAGES;
        tma_stage_wait<CM>(full + 8 * s, (kt / STAGES) & 1);
        const u32 st = base + s * STAGE;
        wg_fence();
#pragma unroll
        for (int ks = 0; ks < 64 / 16; ++ks)  // the K tile: 64 columns, 4 MMAs of 16
#pragma unroll
            for (int mi = 0; mi < MT; ++mi)
                wgmma_k16<NC>(acc + mi * (NC / 2), wg_desc(st + a_off + mi * 64 * 128 + ks * 32), wg_desc(st + b_off + ks * 32));
        wg_commit();
        // The previous stage's MMAs are done: its buffers go back to the producer.
        wg_wait1();
        if (kt > 0 && (threadIdx.x & 31) == 0) {
            const u32 e = empty + 8 * ((kt - 1) % STAGES);
            if constexpr (CM > 1) {
#pragma unroll
                for (int b = 0; b < CM; ++b) mbar_arrive_cluster(e, b);
            } else {
                mbar_arrive(e);
            }
        }
    }
    wg_wait0();
}

template <int BM, int BN, int STAGES, bool DUAL, int CM = 1>
VLA_DEVICE void gemm_tma_body(const TmaGemmParams& P, char* smem) {
    constexpr int BK = 64;
    constexpr bool MSPLIT = BM == 128;
    constexpr int NC = MSPLIT ? BN : BN / 2;  // one consumer's columns (the wgmma N)
    constexpr int NI = NC / 8;
    constexpr int A_BYTES = BM * BK * 2, B_BYTES = BN * BK * 2, STAGE = A_BYTES + B_BYTES;
    static_assert(BM == 64 || BM == 128, "one m64 tile per consumer, or one shared");
    static_assert(NC == 96 || NC == 128 || NC == 192 || NC == 256, "wgmma widths instantiated");
    static_assert(!DUAL || (NC / 2) % 8 == 0, "DUAL halves start on a swizzle atom");
    // Rows of one weight box (a tile, or a consumer's gate or up half), and in a cluster each
    // block's share of them in whole 8-row swizzle atoms, the last block taking the rest.
    constexpr int WR = DUAL ? NC / 2 : BN;
    constexpr int WS = CM > 1 ? (WR / CM) & ~7 : WR;
    constexpr int WLAST = WR - (CM - 1) * WS;
    static_assert(WS >= 8 && WLAST >= WS && WLAST % 8 == 0, "cluster shares of whole swizzle atoms");
    GemmParams p = P.g;
    // The product this block's column tile belongs to (a grouped launch), and the tile within it.
    const TensorMap* wmap = &P.w;
    int by = blockIdx.y;
    if constexpr (!DUAL && CM == 1) wmap = tma_group_select(P, p, by, BN);
    const int tid = threadIdx.x, warp = tid >> 5, lane = tid & 31;
    const int m0 = blockIdx.x * BM;
    const int nb = by * (DUAL ? BN / 2 : BN);
    const int kb = blockIdx.z * p.k_split;
    const int ke = min(p.K, kb + p.k_split);
    const int ktiles = ke > kb ? (ke - kb + BK - 1) / BK : 0;
    // The swizzle is a function of address bits 4–9: stages start on 1024-byte boundaries.
    const u32 base = (smem_u32(smem) + 1023u) & ~1023u;
    const u32 full = base + STAGES * STAGE, empty = full + STAGES * 8;

    if (tid == 256) {  // the producer lane, which issues the copies
        tma_prefetch_map(&P.a);
        tma_prefetch_map(wmap);
        if constexpr (DUAL) tma_prefetch_map(&P.w2);
    }
    tma_barriers_init<STAGES, CM>(full, empty);

    if (warp == 8) {
        if (lane == 0) {
            // This block's share of each weight box (CM = 1: all of it, copied to itself alone).
            const u32 r = CM > 1 ? cluster_rank() : 0;
            const bool last_share = CM > 1 && r == CM - 1;
            const u32 share = r * WS * 128;
            auto load_act = [&](int kt, u32 st, u32 bar) { tma_load_2d(st, &P.a, kb + kt * BK, m0, bar); };
            auto load_ws = [&](int kt, u32 st, u32 bar) {
                const int k = kb + kt * BK;
                auto load_w = [&](u32 d, const TensorMap* map, const TensorMap* map_last, int row) {
                    if constexpr (CM > 1)
                        tma_load_2d_multicast(d + share, last_share ? map_last : map, k, row + r * WS, bar, (1u << CM) - 1);
                    else tma_load_2d(d, map, k, row, bar);
                };
                if (!DUAL) {
                    load_w(st + A_BYTES, wmap, &P.wl, nb);
                } else {
                    // Per consumer column range: its gate rows, then its up rows.
#pragma unroll
                    for (int q = 0; q < BN / NC; ++q) {
                        const u32 d = st + A_BYTES + q * NC * 128;
                        load_w(d, &P.w, &P.wl, nb + q * NC / 2);
                        load_w(d + NC / 2 * 128, &P.w2, &P.w2l, nb + q * NC / 2);
                    }
                }
            };
            tma_produce<STAGES, STAGE, CM>(base, full, empty, ktiles, P.early_w != 0, load_act, load_ws);
        }
        // No block may leave while the cluster's others can still reach its shared memory.
        if constexpr (CM > 1) cluster_sync();
        return;
    }

    const int c = warp >> 2;  // consumer warpgroup
    const u32 a_off = MSPLIT ? c * 64 * 128 : 0;
    const u32 b_off = A_BYTES + (MSPLIT ? 0 : c * NC * 128);
    float acc[NI][4];
#pragma unroll
    for (int j = 0; j < NI; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) acc[j][e] = 0.0f;

    tma_mma_loop<NC, STAGES, STAGE, CM>(&acc[0][0], base, full, empty, a_off, b_off, ktiles);

    const int row0 = m0 + (MSPLIT ? c * 64 : 0) + (warp & 3) * 16;
    if (DUAL) {
        // gemm_store pairs gate and up in alternating 8-column groups; here a consumer's gate
        // columns come first, then its up columns.
        float out[1][NI][4];
#pragma unroll
        for (int j = 0; j < NI / 2; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) {
                out[0][2 * j][e] = acc[j][e];
                out[0][2 * j + 1][e] = acc[j + NI / 2][e];
            }
        gemm_store<1, NI, true>(p, out, row0, 64, nb + (MSPLIT ? 0 : c * NC / 2), 0);
    } else {
        float (&out)[1][NI][4] = *reinterpret_cast<float (*)[1][NI][4]>(&acc);
        gemm_store<1, NI, false>(p, out, row0, 64, nb + (MSPLIT ? 0 : c * NC), 0);
    }
    if constexpr (CM > 1) cluster_sync();
}

// ---------------------------------------------------------------------------------------------
// Swapped TMA tiles (`gemm_tmat_*`): the weights are the MMA's A side (64 rows per consumer
// warpgroup, 128 per tile; `gemm_tmatw_*`: 128 and 256) and the activations its N side, BT rows. The wgmma N may be any
// multiple of 8, so BT = 72 covers the prefill's 280 rows as 4 × 72 = 288 (64-row tiles: 320, 128-row
// tiles: 384), and at N = 4096 the grid is 4 × 32 = 128 blocks, one wave. DUAL: consumer 0 takes
// the gate rows and consumer 1 the up rows of the same 64 (or 128) channels. The accumulators (weight rows
// × activation rows) go through shared memory (the drained stages) to be written as C's rows.
// Same parameters, barriers, producer, clusters and grouped launch as gemm_tma_body.

// Whether tmat_store may use vector accesses: the destination's base and row stride keep every
// 4-column group on a 16-byte (f32) or 8-byte (bf16) boundary.
VLA_DEVICE bool gemm_vec4(const GemmParams& p) {
    if (p.partial) return p.N % 4 == 0 && reinterpret_cast<u64>(p.partial) % 16 == 0;
    if (p.c_bf16) return p.ldc % 4 == 0 && reinterpret_cast<u64>(p.C) % 8 == 0;
    return p.ldc % 4 == 0 && reinterpret_cast<u64>(p.C) % 16 == 0;
}

// A swapped tile's C rows from the transposed accumulators S (BT rows of BWO columns, row stride
// `lds`; DUAL: the gate's BWO columns, then the up's), with gemm_store2's bits. Each thread keeps
// one group of four columns over rows r0, r0 + RS, ...: where the destination allows (gemm_vec4)
// and the group lies inside N, its bias and scale are read once, its residual rows all before the
// first store (in a loop of load, add, store, each row's read would wait for the store before it,
// which may alias it), and each row goes out as one 16-byte (f32) or 8-byte (bf16) access. Else
// gemm_store2's pairs. One 4-byte store per element touched each 32-byte sector four times: Nsight
// Compute counted 3.5 times the output's sectors written (run 14, call 8), where cuBLAS writes
// each once.
// What a grouped q|k|v launch's store does beyond the plain epilogue (TmaGroup's fields for the
// product being stored): rotate its pairs, and copy its values as bf16 rows.
struct TmatRope {
    int hd;            // 0: no rotation
    const float2* cs;  // (cos, sin) by position (the row) and pair
    bf16_t* y16;       // bf16 rows of ldc columns, or null
};

template <int BT, int BWO, bool DUAL>
VLA_DEVICE void tmat_store(const GemmParams& p, const float* S, int lds, int m0, int nb, TmatRope rp = TmatRope{0, nullptr, nullptr}) {
    constexpr int Q = BWO / 4, RS = 256 / Q, IT = (BT + RS - 1) / RS;
    static_assert(256 % Q == 0, "a thread's columns stay fixed");
    const int tid = threadIdx.x, cq = (tid % Q) * 4, r0 = tid / Q, col = nb + cq;
    auto xs = [&](int r, int off, float (&x)[4]) {
        const float4 v = *reinterpret_cast<const float4*>(S + r * lds + off + cq);
        x[0] = v.x, x[1] = v.y, x[2] = v.z, x[3] = v.w;
    };
    if (!gemm_vec4(p) || col + 4 > p.N) {
        const bool vec2 = gemm_vec2(p);
        for (int it = 0; it < IT; ++it) {
            const int r = r0 + it * RS, row = m0 + r;
            if (r >= BT || row >= p.M) break;
            float x[4], u[4] = {0.0f, 0.0f, 0.0f, 0.0f};
            xs(r, 0, x);
            if constexpr (DUAL) xs(r, BWO, u);
            gemm_store2<DUAL>(p, vec2, row, col, x[0], x[1], u[0], u[1]);
            gemm_store2<DUAL>(p, vec2, row, col + 2, x[2], x[3], u[2], u[3]);
        }
        return;
    }
    // The rows this thread writes: IT, or fewer at the grid's (or a ragged M's) last tile.
    const int rows = min(IT, (min(BT, p.M - m0) - r0 + RS - 1) / RS);
    float b[4] = {0.0f, 0.0f, 0.0f, 0.0f}, sc[4] = {1.0f, 1.0f, 1.0f, 1.0f};
    const bool epi = !DUAL && !p.partial;
    if (epi && p.ep.bias)
#pragma unroll
        for (int e = 0; e < 4; ++e) b[e] = p.ep.bias[col + e];
    if (epi && p.ep.scale)
#pragma unroll
        for (int e = 0; e < 4; ++e) sc[e] = p.ep.scale[col + e];
    float4 old[IT];
    const bool res = epi && !p.c_bf16 && p.ep.residual;
    if (res)
#pragma unroll
        for (int it = 0; it < IT; ++it)
            if (it < rows) old[it] = *reinterpret_cast<const float4*>(p.C + (size_t)(m0 + r0 + it * RS) * p.ldc + col);
#pragma unroll
    for (int it = 0; it < IT; ++it) {
        if (it >= rows) break;
        const int row = m0 + r0 + it * RS;
        float y[4];
        xs(r0 + it * RS, 0, y);
        if constexpr (DUAL) {
            float u[4];
            xs(r0 + it * RS, BWO, u);
#pragma unroll
            for (int e = 0; e < 4; ++e) y[e] = silu(y[e]) * u[e];
        } else if (epi) {
            // apply_epilogue's steps, with this thread's bias and scale.
#pragma unroll
            for (int e = 0; e < 4; ++e) {
                if (p.ep.bias) y[e] += b[e];
                if (p.ep.act == 1) y[e] = gelu_erf(y[e]);
                if (p.ep.scale) y[e] *= sc[e];
            }
        }
        if (!DUAL && p.partial) {
            *reinterpret_cast<float4*>(p.partial + ((size_t)blockIdx.z * p.M + row) * p.N + col) = make_float4(y[0], y[1], y[2], y[3]);
        } else if (p.c_bf16) {
            bf16_t* c = reinterpret_cast<bf16_t*>(p.C) + (size_t)row * p.ldc + col;
            *reinterpret_cast<uint2*>(c) = make_uint2(pack_bf16x2(y[0], y[1]), pack_bf16x2(y[2], y[3]));
        } else if (!DUAL && (rp.hd || rp.y16)) {
            // A warp holds one row's BWO columns, 4 a lane, so a head's pair partner (hd / 2 columns
            // on) is the lane hd / 8 away. Explicitly rounded, as rope_body: the same bits.
            if (rp.hd) {
                const int half = rp.hd >> 1, i = (col % rp.hd) % half;
                const bool first = (col % rp.hd) < half;
                const float2* cs = rp.cs + (size_t)row * half + i;
                float z[4];
#pragma unroll
                for (int e = 0; e < 4; ++e) {
                    const float q = __shfl_xor_sync(0xffffffffu, y[e], rp.hd >> 3);
                    const float2 c = cs[e];
                    z[e] = first ? __fsub_rn(__fmul_rn(y[e], c.x), __fmul_rn(q, c.y))
                                 : __fadd_rn(__fmul_rn(y[e], c.x), __fmul_rn(q, c.y));
                }
#pragma unroll
                for (int e = 0; e < 4; ++e) y[e] = z[e];
            }
            *reinterpret_cast<float4*>(p.C + (size_t)row * p.ldc + col) = make_float4(y[0], y[1], y[2], y[3]);
            if (rp.y16) {
                bf16_t* c = rp.y16 + (size_t)row * p.ldc + col;
                *reinterpret_cast<uint2*>(c) = make_uint2(pack_bf16x2(y[0], y[1]), pack_bf16x2(y[2], y[3]));
            }
        } else {
            if (res) {
                const float4 o = old[it];
                y[0] = o.x + y[0], y[1] = o.y + y[1], y[2] = o.z + y[2], y[3] = o.w + y[3];
            }
            *reinterpret_cast<float4*>(p.C + (size_t)row * p.ldc + col) = make_float4(y[0], y[1], y[2], y[3]);
        }
    }
}

template <int BT, int STAGES, bool DUAL, int CM = 1, int BW = 128>
VLA_DEVICE void gemm_tmat_body(const TmaGemmParams& P, char* smem) {
    // BW weight rows a tile (128, or 256: two m64 row blocks a consumer, MT), BWO columns of C.
    constexpr int BK = 64, MW = BW / 2, MT = MW / 64;
    constexpr int BWO = DUAL ? BW / 2 : BW;
    static_assert(BW == 128 || (BW == 256 && CM == 1), "128 or 256 weight rows, clusters at 128");
    // Rows of one weight box (the tile; DUAL: its gate or its up rows) and, in a cluster, each
    // block's share of them in whole 8-row swizzle atoms (gemm_tma_body's scheme).
    constexpr int WR = DUAL ? BW / 2 : BW;
    constexpr int WS = CM > 1 ? (WR / CM) & ~7 : WR;
    static_assert(WS >= 8 && WR - (CM - 1) * WS >= WS, "cluster shares of whole swizzle atoms");
    constexpr int NI = BT / 8;
    constexpr int A_BYTES = BW * BK * 2, B_BYTES = BT * BK * 2, STAGE = A_BYTES + B_BYTES;
    constexpr int LDS = BW + 4;  // f32 stride of the transposed tile: its writes hit 32 banks
    static_assert(BT % 8 == 0 && BT >= 64 && BT <= 256, "a wgmma N");
    static_assert(BT * LDS * 4 <= STAGES * STAGE, "the transposed tile fits the drained stages");
    GemmParams p = P.g;
    const TensorMap* wmap = &P.w;
    int by = blockIdx.y;
    int gi = 0;
    if constexpr (!DUAL && CM == 1) wmap = tma_group_select(P, p, by, BWO, &gi);
    const int tid = threadIdx.x, warp = tid >> 5, lane = tid & 31;
    const int m0 = blockIdx.x * BT;
    const int nb = by * BWO;
    const int kb = blockIdx.z * p.k_split;
    const int ke = min(p.K, kb + p.k_split);
    const int ktiles = ke > kb ? (ke - kb + BK - 1) / BK : 0;
    const u32 base = (smem_u32(smem) + 1023u) & ~1023u;
    const u32 full = base + STAGES * STAGE, empty = full + STAGES * 8;

    if (tid == 256) {  // the producer lane, which issues the copies
        tma_prefetch_map(&P.a);
        tma_prefetch_map(wmap);
        if constexpr (DUAL) tma_prefetch_map(&P.w2);
    }
    tma_barriers_init<STAGES, CM>(full, empty);

    if (warp == 8) {
        if (lane == 0) {
            const u32 r = CM > 1 ? cluster_rank() : 0;
            const bool last_share = CM > 1 && r == CM - 1;
            auto load_act = [&](int kt, u32 st, u32 bar) { tma_load_2d(st + A_BYTES, &P.a, kb + kt * BK, m0, bar); };
            auto load_ws = [&](int kt, u32 st, u32 bar) {
                const int k = kb + kt * BK;
                auto load_w = [&](u32 d, const TensorMap* map, const TensorMap* map_last) {
                    if constexpr (CM > 1)
                        tma_load_2d_multicast(d + r * WS * 128, last_share ? map_last : map, k, nb + r * WS, bar, (1u << CM) - 1);
                    else tma_load_2d(d, map, k, nb, bar);
                };
                if (!DUAL) {
                    load_w(st, wmap, &P.wl);
                } else {
                    load_w(st, &P.w, &P.wl);
                    load_w(st + WR * 128, &P.w2, &P.w2l);
                }
            };
            tma_produce<STAGES, STAGE, CM>(base, full, empty, ktiles, P.early_w != 0, load_act, load_ws);
        }
        // No block may leave while the cluster's others can still reach its shared memory.
        if constexpr (CM > 1) cluster_sync();
        return;
    }

    const int c = warp >> 2;  // consumer warpgroup: weight rows MW·c .. MW·c + MW − 1 of the tile
    const u32 a_off = c * MW * 128;
    float acc[MT][NI][4];
#pragma unroll
    for (int mi = 0; mi < MT; ++mi)
#pragma unroll
        for (int j = 0; j < NI; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) acc[mi][j][e] = 0.0f;

    tma_mma_loop<BT, STAGES, STAGE, CM, MT>(&acc[0][0][0], base, full, empty, a_off, A_BYTES, ktiles);

    // Both consumers' MMAs have read their last stage before it holds the transposed tile.
    asm volatile("bar.sync 1, 256;\n" ::: "memory");
    float* S = reinterpret_cast<float*>(smem + (base - smem_u32(smem)));
    const int g = lane >> 2, t = lane & 3;
    const int wr = c * MW + (warp & 3) * 16 + g;
#pragma unroll
    for (int mi = 0; mi < MT; ++mi)
#pragma unroll
        for (int j = 0; j < NI; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) S[(8 * j + 2 * t + (e & 1)) * LDS + wr + mi * 64 + (e >> 1) * 8] = acc[mi][j][e];
    asm volatile("bar.sync 1, 256;\n" ::: "memory");
    TmatRope rp{0, nullptr, nullptr};
    if (!DUAL && CM == 1 && P.grp.on) {
        rp.hd = gi < 2 ? P.grp.rope_hd : 0;
        rp.cs = P.grp.cs;
        rp.y16 = gi == 1 ? P.grp.k16 : gi == 2 ? P.grp.v16 : nullptr;
    }
    tmat_store<BT, BWO, DUAL>(p, S, LDS, m0, nb, rp);
    if constexpr (CM > 1) cluster_sync();
}

#define VLA_GEMM_TMAT_W(name, BT, STAGES, DUAL, CM, BW)                                     \
    extern "C" __global__ void __launch_bounds__(288, 1) name(const __grid_constant__ TmaGemmParams p) { \
        extern __shared__ __align__(1024) char smem[];                                     \
        gemm_tmat_body<BT, STAGES, DUAL, CM, BW>(p, smem);                                 \
    }
#define VLA_GEMM_TMAT_C(name, BT, STAGES, DUAL, CM) VLA_GEMM_TMAT_W(name, BT, STAGES, DUAL, CM, 128)
#define VLA_GEMM_TMAT(name, BT, STAGES, DUAL) VLA_GEMM_TMAT_C(name, BT, STAGES, DUAL, 1)
// Stages: as many as 227 KB hold (tiles.rs: `GemmTile::smem`).
VLA_GEMM_TMAT(gemm_tmat_64, 64, 9, false)
VLA_GEMM_TMAT(gemm_tmat_72, 72, 8, false)
VLA_GEMM_TMAT(gemm_tmat_96, 96, 8, false)
VLA_GEMM_TMAT(gemm_tmat_128, 128, 7, false)
VLA_GEMM_TMAT(gemm_tmat_144, 144, 6, false)
VLA_GEMM_TMAT(gemm_dual_tmat_64, 64, 9, true)
VLA_GEMM_TMAT(gemm_dual_tmat_72, 72, 8, true)
VLA_GEMM_TMAT(gemm_dual_tmat_96, 96, 8, true)
VLA_GEMM_TMAT(gemm_dual_tmat_128, 128, 7, true)
VLA_GEMM_TMAT(gemm_dual_tmat_144, 144, 6, true)
// 256 weight rows (dual: 128 gate and 128 up rows of 128 channels): half the column tiles, for
// widths whose 64-channel tiles make a wave and a bit (width 50 %'s 5504 channels: 86 × 3 = 258
// blocks of 96 rows at 64 channels, 43 × 3 = 129 at 128).
VLA_GEMM_TMAT_W(gemm_tmatw_96, 96, 5, false, 1, 256)
VLA_GEMM_TMAT_W(gemm_dual_tmatw_96, 96, 5, true, 1, 256)
// In clusters along the activation rows, which share each weight tile (each block loads a share and
// the copy engine multicasts it): 4 × 72 = 288 rows in one cluster of 4 (32 of them at N = 4096, one
// wave: an H100's GPCs of 16–18 SMs hold four clusters of four), or two of 2.
VLA_GEMM_TMAT_C(gemm_tmat_72_c2, 72, 8, false, 2)
VLA_GEMM_TMAT_C(gemm_tmat_72_c4, 72, 8, false, 4)
VLA_GEMM_TMAT_C(gemm_tmat_144_c2, 144, 6, false, 2)
VLA_GEMM_TMAT_C(gemm_dual_tmat_72_c2, 72, 8, true, 2)
VLA_GEMM_TMAT_C(gemm_dual_tmat_72_c4, 72, 8, true, 4)
VLA_GEMM_TMAT_C(gemm_dual_tmat_144_c2, 144, 6, true, 2)

// Dynamic shared memory: STAGES × (BM + BN) × 128 B, the 2 × STAGES barriers, and up to 1 KB to
// align the base (tiles.rs: `GemmTile::smem`).
#define VLA_GEMM_TMA_C(name, BM, BN, STAGES, DUAL, CM)                                \
    extern "C" __global__ void __launch_bounds__(288, 1) name(const __grid_constant__ TmaGemmParams p) { \
        extern __shared__ __align__(1024) char smem[];                                \
        gemm_tma_body<BM, BN, STAGES, DUAL, CM>(p, smem);                             \
    }
#define VLA_GEMM_TMA(name, BM, BN, STAGES, DUAL) VLA_GEMM_TMA_C(name, BM, BN, STAGES, DUAL, 1)

VLA_GEMM_TMA(gemm_tma_128x256, 128, 256, 4, false)
VLA_GEMM_TMA(gemm_tma_128x128, 128, 128, 6, false)
VLA_GEMM_TMA(gemm_tma_128x192, 128, 192, 5, false)
VLA_GEMM_TMA(gemm_tma_128x96, 128, 96, 7, false)
VLA_GEMM_TMA(gemm_tma_64x256, 64, 256, 5, false)
VLA_GEMM_TMA(gemm_tma_64x192, 64, 192, 6, false)
VLA_GEMM_TMA(gemm_dual_tma_128x256, 128, 256, 4, true)
VLA_GEMM_TMA(gemm_dual_tma_128x128, 128, 128, 6, true)
VLA_GEMM_TMA(gemm_dual_tma_128x192, 128, 192, 5, true)
VLA_GEMM_TMA(gemm_dual_tma_128x96, 128, 96, 7, true)
VLA_GEMM_TMA(gemm_dual_tma_64x256, 64, 256, 5, true)
VLA_GEMM_TMA(gemm_dual_tma_64x192, 64, 192, 6, true)
// Cluster tiles (launched with a cluster of 2, 3 or 5 blocks along M, the grid's row tiles rounded
// up to a multiple of it): M = 129–256 and 257–384 on 128-row tiles; 64 × 192 in fives covers the
// prefill's 280 rows and the towers' 261 with 320 (less padding than 384). At N = 4096 its 22
// clusters fit one wave: an H100 holds 24 clusters of five such blocks (eight GPCs of 16–18 SMs).
VLA_GEMM_TMA_C(gemm_tma_128x192_c2, 128, 192, 5, false, 2)
VLA_GEMM_TMA_C(gemm_tma_128x192_c3, 128, 192, 5, false, 3)
VLA_GEMM_TMA_C(gemm_tma_128x96_c3, 128, 96, 7, false, 3)
VLA_GEMM_TMA_C(gemm_dual_tma_128x192_c2, 128, 192, 5, true, 2)
VLA_GEMM_TMA_C(gemm_dual_tma_128x192_c3, 128, 192, 5, true, 3)
VLA_GEMM_TMA_C(gemm_dual_tma_128x96_c3, 128, 96, 7, true, 3)
VLA_GEMM_TMA_C(gemm_tma_64x192_c5, 64, 192, 6, false, 5)
VLA_GEMM_TMA_C(gemm_dual_tma_64x192_c5, 64, 192, 6, true, 5)

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(TmaGemmParams) == 1024, "TmaGemmParams layout");
static_assert(sizeof(TmaGroup) == 64, "TmaGroup layout");
