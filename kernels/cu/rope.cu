// Rotate-half RoPE (HF LLaMA layout: dim i pairs with i + hd/2), in place, f32 angles as
// transformers 4.40 computes them: inv_freq = 1 / theta^(2i/hd), angle = pos * inv_freq.
// The first row's position is `pos0`, plus `*pos_dev` when `pos_dev` is set (decode graphs).

struct RopeParams {
    float* X;            // row r at X + r * ld
    const int* pos_dev;  // optional device-side position offset
    int rows, heads, hd, ld, pos0;
    float theta;
};

// SIGN = -1 rotates by the negative angle: the transpose, for the backward pass.
template <int SIGN>
VLA_DEVICE void rope_body(const RopeParams& p) {
    const int half = p.hd >> 1;
    const long long total = (long long)p.rows * p.heads * half;
    for (long long idx = blockIdx.x * (long long)blockDim.x + threadIdx.x; idx < total;
         idx += (long long)gridDim.x * blockDim.x) {
        const int i = (int)(idx % half);
        const long long rh = idx / half;
        const int h = (int)(rh % p.heads);
        const int r = (int)(rh / p.heads);
        const int pos = p.pos0 + r + (p.pos_dev ? *p.pos_dev : 0);
        // theta^e and sin/cos in double, rounded once to f32: the correctly rounded f32 values the
        // CPU reference's libm gives (CUDA's powf/sincosf are 1-2 ulp off, which at positions in the
        // thousands moves angles by ~1e-4). A few thousand calls per step: the cost is noise.
        const float e = (float)(2 * i) / (float)p.hd;
        const float inv_freq = 1.0f / (float)pow((double)p.theta, (double)e);
        const float ang = (float)pos * inv_freq;
        double sd, cd;
        sincos((double)ang, &sd, &cd);
        const float s = SIGN * (float)sd, c = (float)cd;
        float* x = p.X + (size_t)r * p.ld + h * p.hd;
        const float x1 = x[i], x2 = x[i + half];
        x[i] = x1 * c - x2 * s;
        x[i + half] = x2 * c + x1 * s;
    }
}

extern "C" __global__ void __launch_bounds__(256) rope(RopeParams p) { rope_body<1>(p); }
extern "C" __global__ void __launch_bounds__(256) rope_inverse(RopeParams p) { rope_body<-1>(p); }

// Layout shared with runtime/src/backend/cuda/params.rs.
static_assert(sizeof(RopeParams) == 40, "RopeParams layout");
