// Rotate-half RoPE (HF LLaMA layout: dim i pairs with i + hd/2), in place. cos/sin come from a
// host-computed table (runtime/src/backend/rope.rs, the CPU reference's f32 formula), so the angles
// are bit-identical to the CPU's and no thread evaluates pow/sincos.

struct RopeParams {
    float* X;             // row r at X + r * ldx, `heads` heads
    float* Y;             // rope_qk only: row r at Y + r * ldy, `heads_y` heads (keys)
    const float2* cs;     // (cos, sin) of position p, pair i at cs[p * (hd / 2) + i]
    int rows, heads, heads_y, hd, ldx, ldy, pos0, pad;
    const float* V;       // rope_qk16 only: the values, laid out as Y (not rotated)
    bf16_t* Y16;          // rope_qk16 only: the rotated keys and the values rounded to bf16,
    bf16_t* V16;          //   laid out as Y (the prefill attention's attn_tc16 inputs)
};

// SIGN = -1 rotates by the negative angle: the transpose, for the backward pass. QK: X and Y in one
// launch (a layer's queries and keys share positions). KV16: the keys' threads also write their
// rotated pair and the values' same pair as bf16 (rounded as the attention rounds its f32 tiles).
// The host keeps rows * (heads + heads_y) * (hd / 2) within int range.
template <int SIGN, bool QK, bool KV16 = false>
VLA_DEVICE void rope_body(const RopeParams& p) {
    const int half = p.hd >> 1;
    const int hall = QK ? p.heads + p.heads_y : p.heads;
    const long long total = (long long)p.rows * hall * half;
    for (long long idx = blockIdx.x * (long long)blockDim.x + threadIdx.x; idx < total;
         idx += (long long)gridDim.x * blockDim.x) {
        const int t = (int)idx;
        const int i = t % half;
        const int rh = t / half;
        const int h = rh % hall;
        const int r = rh / hall;
        const float2 cs = p.cs[(size_t)(p.pos0 + r) * half + i];
        const float c = cs.x, s = SIGN * cs.y;
        float* x = (!QK || h < p.heads) ? p.X + (size_t)r * p.ldx + h * p.hd
                                         : p.Y + (size_t)r * p.ldy + (h - p.heads) * p.hd;
        const float x1 = x[i], x2 = x[i + half];
        // Explicitly rounded (no FMA contraction), as the CPU reference computes it: bit-identical.
        const float y1 = __fsub_rn(__fmul_rn(x1, c), __fmul_rn(x2, s));
        const float y2 = __fadd_rn(__fmul_rn(x2, c), __fmul_rn(x1, s));
        x[i] = y1;
        x[i + half] = y2;
        if (KV16 && h >= p.heads) {
            const size_t o = (size_t)r * p.ldy + (h - p.heads) * p.hd + i;
            p.Y16[o] = f32_to_bf16(y1);
            p.Y16[o + half] = f32_to_bf16(y2);
            p.V16[o] = f32_to_bf16(p.V[o]);
            p.V16[o + half] = f32_to_bf16(p.V[o + half]);
        }
    }
}

extern "C" __global__ void __launch_bounds__(256) rope(RopeParams p) { rope_body<1, false>(p); }
extern "C" __global__ void __launch_bounds__(256) rope_qk(RopeParams p) { rope_body<1, true>(p); }
extern "C" __global__ void __launch_bounds__(256) rope_qk16(RopeParams p) { rope_body<1, true, true>(p); }
extern "C" __global__ void __launch_bounds__(256) rope_inverse(RopeParams p) { rope_body<-1, false>(p); }

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(RopeParams) == 80, "RopeParams layout");
