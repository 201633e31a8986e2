//! The operations the model needs, behind one trait so the same model code runs on every device.
//!
//! Buffers hold activations as rows of a row-major matrix; ops address them by element offset and
//! row stride, so the model can write straight into KV-cache rows or into one tower's columns of the
//! fused feature matrix without copies. Everything the model needs is allocated when it is built, so a
//! decode step allocates nothing (the CUDA backend captures it as a graph).

pub mod backward;
pub mod cpu;
#[cfg(feature = "cuda")]
pub mod cuda;
pub mod floor;
pub mod rope;

use crate::checkpoint::TensorRef;
use crate::error::{Error, Result};

/// The environment variables that change how the CUDA backend computes or launches (see the
/// README's performance section), so a benchmark can record the ones a run was made with.
pub const ENGINE_KNOBS: &[&str] = &[
    "VLA_PDL",
    "VLA_PDL_GEMM",
    "VLA_MLP_HANDOFF",
    "VLA_GEMM_GROUPED",
    "VLA_GEMV_U8",
    "VLA_GEMM_CLUSTER",
    "VLA_ATTN_SPLIT",
    "VLA_ATTN_GROUPS",
    "VLA_ATTN_KV16",
    "VLA_ATTN_OPERAND",
    "VLA_DECODE_CHAIN",
    "VLA_CHAIN_QKV",
    "VLA_CHAIN_PREFETCH",
    "VLA_CHAIN_PREFETCH_O",
    "VLA_CHAIN_PREFETCH_MLP",
    "VLA_CHAIN_PREFETCH_DOWN",
    "VLA_CHAIN_PREFETCH_QKV",
    "VLA_CHAIN_RING",
    "VLA_CHAIN_MMA",
    "VLA_GEMV_TMA",
    "VLA_GEMV_TMA_RING",
    "VLA_GEMV_TMA_BLOCKS",
    "VLA_CHAIN_TMA",
    "VLA_CHAIN_TMA_ATTN",
    "VLA_CHAIN_ATTN",
    "VLA_ATTN_DECODE_FILL",
    "VLA_ATTN_EARLY_KV",
    "VLA_ATTN_CLUSTER",
    "VLA_ATTN_CLUSTER_KEYS",
    "VLA_BRANCH_SWAPPED",
    "VLA_CHAIN_WIDE",
    "VLA_CHAIN_COOP",
    "VLA_ROW_ALIGN",
    "VLA_GEMV_BALANCE",
    "VLA_CHAIN_BALANCE",
    "VLA_QKV_BALANCE",
    "VLA_CHAIN_BALANCE_ROUNDS",
    "VLA_STREAMS",
    "VLA_ROPE_IN_GEMV",
    "VLA_ROPE_IN_GEMM",
    "VLA_IMAGE_ON_DEVICE",
    "VLA_GEMM_TILE",
    "VLA_GEMM_AUTOTUNE",
    "VLA_CUDA_GRAPHS",
];

/// The [`ENGINE_KNOBS`] set in this process, as `NAME=value`.
pub fn engine_knobs() -> Vec<String> {
    ENGINE_KNOBS.iter().filter_map(|k| std::env::var(k).ok().map(|v| format!("{k}={v}"))).collect()
}

/// What happens to `x·Wᵀ (+ bias)` before it lands in the output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Activation {
    #[default]
    None,
    /// Exact (erf) GELU, as timm and the projector use.
    Gelu,
}

/// A strided window on a buffer: row `r`, column `c` is element `offset + r·stride + c`.
#[derive(Debug, Clone, Copy)]
pub struct Layout {
    pub offset: usize,
    pub stride: usize,
}

impl Layout {
    /// Dense rows of `cols` elements, starting at row `row0`.
    pub fn rows(cols: usize, row0: usize) -> Layout {
        Layout { offset: row0 * cols, stride: cols }
    }
    /// Columns starting at `col0` of a matrix whose rows are `stride` wide.
    pub fn cols(col0: usize, stride: usize) -> Layout {
        Layout { offset: col0, stride }
    }
}

/// The rotary embedding of a decoder layer's queries and keys: `heads` and `kv_heads` heads of
/// `head_dim`, at positions `pos0..pos0+rows`.
#[derive(Debug, Clone, Copy)]
pub struct RopeSpec {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub pos0: usize,
    pub theta: f32,
}

/// The next decoder layer's RMSNorm + q|k|v + RoPE ([`Backend::rms_qkv_rope`] of the hidden
/// state), handed to [`Backend::attn_out_mlp_qkv`] so that a backend may run it with the layer
/// before.
pub struct NextQkv<'a, B: Backend + ?Sized> {
    pub norm: (&'a B::Vector, f32),
    pub ws: [&'a B::Mat; 3],
    pub outs: [(&'a mut B::Buf, Layout); 3],
    pub rope: RopeSpec,
}

/// One layer's attention inputs (q, the key and value caches, each with its layout, and the
/// shape), handed to [`Backend::attention_out_mlp`] so that a backend may run the attention with
/// the rest of the layer.
pub struct AttnInputs<'a, B: Backend + ?Sized> {
    pub q: (&'a B::Buf, Layout),
    pub k: (&'a B::Buf, Layout),
    pub v: (&'a B::Buf, Layout),
    pub shape: AttentionShape,
}

/// Shape of one attention call.
#[derive(Debug, Clone, Copy)]
pub struct AttentionShape {
    /// Query rows.
    pub q_rows: usize,
    /// Key/value rows visible to the last query row.
    pub kv_rows: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
    /// `Some(p)`: causal, query row `i` sits at position `p + i` and sees keys `0..=p + i`.
    pub causal_offset: Option<usize>,
    pub scale: f32,
    /// Key/value rows already written before the current decode step began (its earlier
    /// positions): a backend may read them while the work that computes this call's queries and
    /// newest rows still runs. 0: none.
    pub kv_ready: usize,
}

impl AttentionShape {
    /// Query heads per key/value head (grouped-query attention), or an error of `backend`'s `op`
    /// when the heads do not group evenly.
    pub fn group(&self, backend: &'static str, op: &str) -> Result<usize> {
        if self.num_kv_heads == 0 || !self.num_heads.is_multiple_of(self.num_kv_heads) {
            let msg = format!("{op}: {} heads over {} kv heads", self.num_heads, self.num_kv_heads);
            return Err(Error::Backend { backend, msg });
        }
        Ok(self.num_heads / self.num_kv_heads)
    }
}

/// Operations of one device. `Buf` holds activations (f32 on the CPU), `Mat` a weight matrix
/// `[out, in]`, `Vector` a small parameter vector (bias, norm weight), `Ids` token ids on the device.
pub trait Backend {
    type Buf;
    type Mat;
    type Vector;
    type Ids;

    /// Short name for errors and logs.
    fn name(&self) -> &'static str;

    /// A weight matrix from a stored tensor, seen as `[shape[0], rest]`.
    fn matrix(&self, t: &TensorRef) -> Result<Self::Mat>;
    /// A weight matrix from host values (`rows × cols`), for merged or generated weights.
    fn matrix_from_f32(&self, data: &[f32], rows: usize, cols: usize) -> Result<Self::Mat>;
    fn vector(&self, data: &[f32]) -> Result<Self::Vector>;

    /// A `rows × cols` matrix of uniform random values in `[-scale, scale)`, reproducible per
    /// `seed` (synthetic weights for benchmarks). The default generates on the host and uploads
    /// with [`matrix_from_f32`](Self::matrix_from_f32); the CUDA backend generates on the device.
    fn random_matrix(&self, rows: usize, cols: usize, seed: u64, scale: f32) -> Result<Self::Mat> {
        use rayon::prelude::*;
        const CHUNK: usize = 1 << 16;
        let mut v = vec![0.0f32; rows * cols];
        v.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
            let mut rng = crate::rng::Rng::new(seed.wrapping_add((c as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)));
            chunk.iter_mut().for_each(|x| *x = scale * (2.0 * rng.uniform() - 1.0));
        });
        self.matrix_from_f32(&v, rows, cols)
    }

    /// Waits until every queued operation has finished (phase timing). The default (a backend whose
    /// ops run synchronously, like the CPU) returns at once.
    fn synchronize(&self) -> Result<()> {
        Ok(())
    }

    /// A buffer of `len` zeros.
    fn alloc(&self, len: usize) -> Result<Self::Buf>;
    fn alloc_ids(&self, len: usize) -> Result<Self::Ids>;

    /// Host → device, at element `offset`.
    fn write(&self, dst: &mut Self::Buf, offset: usize, data: &[f32]) -> Result<()>;
    /// Device → host.
    fn read(&self, src: &Self::Buf, offset: usize, len: usize) -> Result<Vec<f32>>;
    fn write_ids(&self, dst: &mut Self::Ids, offset: usize, ids: &[u32]) -> Result<()>;
    /// Host → device: bytes into an id buffer from its start, packed four to a word
    /// (little-endian; the last word's unused bytes are left as they were).
    fn write_bytes(&self, dst: &mut Self::Ids, data: &[u8]) -> Result<()>;
    fn read_ids(&self, src: &Self::Ids, offset: usize, len: usize) -> Result<Vec<u32>>;

    /// `y = act(x·Wᵀ + bias) ⊙ scale`, then `out = y` or, with `residual`, `out += y`.
    #[allow(clippy::too_many_arguments)]
    fn linear(
        &self,
        x: &Self::Buf,
        xl: Layout,
        rows: usize,
        w: &Self::Mat,
        bias: Option<&Self::Vector>,
        act: Activation,
        scale: Option<&Self::Vector>,
        residual: bool,
        out: &mut Self::Buf,
        ol: Layout,
    ) -> Result<()>;

    /// Three plain products of one input, `outs[i] = x·Wᵢᵀ` (the decoder's q, k and v). A backend
    /// may run them as one launch; the default runs three [`Backend::linear`]s.
    fn linear3(
        &self,
        x: &Self::Buf,
        xl: Layout,
        rows: usize,
        ws: [&Self::Mat; 3],
        outs: [(&mut Self::Buf, Layout); 3],
    ) -> Result<()> {
        linear3_each(self, x, xl, rows, ws, outs)
    }

    /// SwiGLU: `out = SiLU(x·Gᵀ) ⊙ (x·Uᵀ)`, dense rows.
    fn gate_up_silu(
        &self,
        x: &Self::Buf,
        rows: usize,
        gate: &Self::Mat,
        up: &Self::Mat,
        out: &mut Self::Buf,
    ) -> Result<()>;

    /// [`Backend::rms_norm`] of dense rows `0..rows` of `x` (`dim` wide) into `normed`, then
    /// [`Backend::linear3`] of the normalized rows. A backend may fold the norm into the products
    /// (CUDA: into the decode GEMV, or straight into the GEMM's bf16 operand), leaving `normed`
    /// unwritten.
    #[allow(clippy::too_many_arguments)]
    fn rms_linear3(
        &self,
        x: &Self::Buf,
        rows: usize,
        dim: usize,
        norm: (&Self::Vector, f32),
        normed: &mut Self::Buf,
        ws: [&Self::Mat; 3],
        outs: [(&mut Self::Buf, Layout); 3],
    ) -> Result<()> {
        self.rms_norm(x, 0, rows, dim, norm.0, norm.1, normed)?;
        self.linear3(normed, Layout::rows(dim, 0), rows, ws, outs)
    }

    /// [`Backend::rms_linear3`] into a layer's queries, keys and values, then [`Backend::rope_qk`]
    /// of the queries and keys. q and k are whole dense rows (`Layout::rows`) of `heads × head_dim`
    /// and `kv_heads × head_dim`. A backend may rotate inside the products (CUDA: the decode GEMV
    /// stores each rotation pair rotated).
    #[allow(clippy::too_many_arguments)]
    fn rms_qkv_rope(
        &self,
        x: &Self::Buf,
        rows: usize,
        dim: usize,
        norm: (&Self::Vector, f32),
        normed: &mut Self::Buf,
        ws: [&Self::Mat; 3],
        outs: [(&mut Self::Buf, Layout); 3],
        rope: RopeSpec,
    ) -> Result<()> {
        rms_qkv_rope_each(self, x, rows, dim, norm, normed, ws, outs, rope)
    }

    /// Runs `a`, then `b` (only if `a` succeeded); neither may touch the other's outputs, because
    /// a backend may run them at the same time (CUDA: `b` on a second stream, overlapping `a` in
    /// recorded graphs: each vision tower fills only part of the GPU).
    fn fork_join(&self, a: &mut dyn FnMut(&Self) -> Result<()>, b: &mut dyn FnMut(&Self) -> Result<()>) -> Result<()> {
        a(self)?;
        b(self)
    }

    /// [`Backend::layer_norm`] of dense rows `0..rows` of `x` into `normed`, then a
    /// [`Backend::linear`] of them (no scale, no residual) into `out`. A backend may feed the norm
    /// straight into the product (the CUDA GEMM operand), leaving `normed` unwritten.
    #[allow(clippy::too_many_arguments)]
    fn layer_norm_linear(
        &self,
        x: &Self::Buf,
        rows: usize,
        dim: usize,
        norm: (&Self::Vector, &Self::Vector, f32),
        normed: &mut Self::Buf,
        w: &Self::Mat,
        bias: Option<&Self::Vector>,
        act: Activation,
        out: &mut Self::Buf,
        ol: Layout,
    ) -> Result<()> {
        self.layer_norm(x, rows, dim, norm.0, norm.1, norm.2, normed)?;
        self.linear(normed, Layout::rows(dim, 0), rows, w, bias, act, None, false, out, ol)
    }

    /// A vision block's MLP on dense rows `0..rows` of `h`: `h += s ⊙ (act(n·W1ᵀ + b1)·W2ᵀ + b2)`,
    /// `n` the LayerNorm of `h` (into `normed`), the `hidden`-wide activations into `mid`, `s` the
    /// LayerScale when given. A backend may hand the activations from one product to the next in
    /// a scratch of its own (CUDA), leaving `normed` and `mid` unwritten.
    #[allow(clippy::too_many_arguments)]
    fn layer_norm_mlp(
        &self,
        h: &mut Self::Buf,
        (rows, dim, hidden): (usize, usize, usize),
        norm: (&Self::Vector, &Self::Vector, f32),
        normed: &mut Self::Buf,
        fc1: (&Self::Mat, Option<&Self::Vector>),
        act: Activation,
        fc2: (&Self::Mat, Option<&Self::Vector>),
        scale: Option<&Self::Vector>,
        mid: &mut Self::Buf,
    ) -> Result<()> {
        layer_norm_mlp_each(self, h, (rows, dim, hidden), norm, normed, fc1, act, fc2, scale, mid)
    }

    /// [`Backend::rms_norm`] then [`Backend::gate_up_silu`], fusable the same way.
    #[allow(clippy::too_many_arguments)]
    fn rms_gate_up_silu(
        &self,
        x: &Self::Buf,
        rows: usize,
        dim: usize,
        norm: (&Self::Vector, f32),
        normed: &mut Self::Buf,
        gate: &Self::Mat,
        up: &Self::Mat,
        out: &mut Self::Buf,
    ) -> Result<()> {
        self.rms_norm(x, 0, rows, dim, norm.0, norm.1, normed)?;
        self.gate_up_silu(normed, rows, gate, up, out)
    }

    /// The rest of a decoder layer after its attention, on dense rows: `h += attn·Oᵀ` (attn `qw`
    /// wide, h `dim` wide), then `h += (SiLU(n·Gᵀ) ⊙ (n·Uᵀ))·Dᵀ` with `n` the RMSNorm of the new
    /// `h` (into `normed`) and the SwiGLU activations (`f` wide) into `mlp`. A backend may run it
    /// as one launch (CUDA, one row: the decode chain), leaving `normed` unwritten, or keep the
    /// activations in a scratch of its own (CUDA, prefill rows), leaving `mlp` unwritten.
    #[allow(clippy::too_many_arguments)]
    fn attn_out_mlp(
        &self,
        attn: &Self::Buf,
        rows: usize,
        (qw, dim, f): (usize, usize, usize),
        o: &Self::Mat,
        norm: (&Self::Vector, f32),
        normed: &mut Self::Buf,
        [gate, up, down]: [&Self::Mat; 3],
        mlp: &mut Self::Buf,
        h: &mut Self::Buf,
    ) -> Result<()> {
        attn_out_mlp_each(self, attn, rows, (qw, dim, f), o, norm, normed, [gate, up, down], mlp, h)
    }

    /// Whether [`Backend::attention_out_mlp`] may run a layer's attention and the rest of it as
    /// one launch at `rows` rows; then the model calls it (with the next layer's q|k|v) rather
    /// than [`Backend::attn_out_mlp_qkv`].
    fn fuses_attention(&self, _rows: usize) -> bool {
        false
    }

    /// [`Backend::attention`] of `att` into `attn`, then [`Backend::attn_out_mlp`] of it, or
    /// [`Backend::attn_out_mlp_qkv`] with `next`. A backend may run them as one launch (CUDA, one
    /// row: a decode chain with the attention as its first phase, and the one-row chain with the
    /// next layer's q|k|v as its last too).
    #[allow(clippy::too_many_arguments)]
    fn attention_out_mlp(
        &self,
        att: AttnInputs<'_, Self>,
        attn: &mut Self::Buf,
        rows: usize,
        dims: (usize, usize, usize),
        o: &Self::Mat,
        norm: (&Self::Vector, f32),
        normed: &mut Self::Buf,
        mats: [&Self::Mat; 3],
        mlp: &mut Self::Buf,
        h: &mut Self::Buf,
        next: Option<NextQkv<'_, Self>>,
    ) -> Result<()> {
        let AttnInputs { q, k, v, shape } = att;
        self.attention(q.0, q.1, k.0, k.1, v.0, v.1, shape, attn)?;
        match next {
            Some(next) => self.attn_out_mlp_qkv(attn, rows, dims, o, norm, normed, mats, mlp, h, next),
            None => self.attn_out_mlp(attn, rows, dims, o, norm, normed, mats, mlp, h),
        }
    }

    /// [`Backend::attn_out_mlp`], then the next layer's [`Backend::rms_qkv_rope`] of the new `h`
    /// (`normed` again its scratch). A backend may run both as one launch (CUDA, one row: the
    /// decode chain with a fourth phase).
    #[allow(clippy::too_many_arguments)]
    fn attn_out_mlp_qkv(
        &self,
        attn: &Self::Buf,
        rows: usize,
        (qw, dim, f): (usize, usize, usize),
        o: &Self::Mat,
        norm: (&Self::Vector, f32),
        normed: &mut Self::Buf,
        mats: [&Self::Mat; 3],
        mlp: &mut Self::Buf,
        h: &mut Self::Buf,
        next: NextQkv<'_, Self>,
    ) -> Result<()> {
        self.attn_out_mlp(attn, rows, (qw, dim, f), o, norm, normed, mats, mlp, h)?;
        self.rms_qkv_rope(h, rows, dim, next.norm, normed, next.ws, next.outs, next.rope)
    }

    /// LayerNorm over dense rows of `dim`.
    #[allow(clippy::too_many_arguments)]
    fn layer_norm(
        &self,
        x: &Self::Buf,
        rows: usize,
        dim: usize,
        w: &Self::Vector,
        b: &Self::Vector,
        eps: f32,
        out: &mut Self::Buf,
    ) -> Result<()>;

    /// RMSNorm (HF LLaMA semantics) of rows `row0..row0+rows` into dense rows of `out`.
    #[allow(clippy::too_many_arguments)]
    fn rms_norm(
        &self,
        x: &Self::Buf,
        row0: usize,
        rows: usize,
        dim: usize,
        w: &Self::Vector,
        eps: f32,
        out: &mut Self::Buf,
    ) -> Result<()>;

    /// Rotate-half RoPE in place on `rows` rows (`heads × head_dim` wide, dense from row `row0`),
    /// the first at position `pos0`.
    #[allow(clippy::too_many_arguments)]
    fn rope(
        &self,
        x: &mut Self::Buf,
        row0: usize,
        rows: usize,
        heads: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()>;

    /// [`Backend::rope`] on a layer's queries (`heads` heads, dense from row `q_row0` of `q`) and
    /// keys (`kv_heads` heads, dense from row `k_row0` of `k`), both at positions `pos0..pos0+rows`.
    /// The default runs `rope` twice; the CUDA backend rotates both in one launch (decode is launch-bound).
    #[allow(clippy::too_many_arguments)]
    fn rope_qk(
        &self,
        q: &mut Self::Buf,
        q_row0: usize,
        k: &mut Self::Buf,
        k_row0: usize,
        rows: usize,
        heads: usize,
        kv_heads: usize,
        head_dim: usize,
        pos0: usize,
        theta: f32,
    ) -> Result<()> {
        self.rope(q, q_row0, rows, heads, head_dim, pos0, theta)?;
        self.rope(k, k_row0, rows, kv_heads, head_dim, pos0, theta)
    }

    /// Softmax attention; heads are contiguous `head_dim` blocks of each row. Output: dense rows of
    /// `num_heads × head_dim`.
    #[allow(clippy::too_many_arguments)]
    fn attention(
        &self,
        q: &Self::Buf,
        ql: Layout,
        k: &Self::Buf,
        kl: Layout,
        v: &Self::Buf,
        vl: Layout,
        shape: AttentionShape,
        out: &mut Self::Buf,
    ) -> Result<()>;

    /// Copies a `rows × cols` block between strided windows.
    fn copy(
        &self,
        src: &Self::Buf,
        sl: Layout,
        rows: usize,
        cols: usize,
        dst: &mut Self::Buf,
        dl: Layout,
    ) -> Result<()>;

    /// Adds a parameter block (`rows × cols`, e.g. position embeddings) into `x`.
    fn add_block(&self, x: &mut Self::Buf, xl: Layout, rows: usize, cols: usize, p: &Self::Vector) -> Result<()>;

    /// Copies a parameter vector into rows of `x` (class and register tokens).
    fn set_rows(&self, x: &mut Self::Buf, xl: Layout, rows: usize, cols: usize, p: &Self::Vector) -> Result<()>;

    /// Cuts `channels` channels of a CHW image (from channel `c0`) into `patch × patch` patches,
    /// row-major over the patch grid, each flattened in (c, ky, kx) order.
    fn patchify(
        &self,
        pixels: &Self::Buf,
        c0: usize,
        channels: usize,
        size: usize,
        patch: usize,
        out: &mut Self::Buf,
    ) -> Result<()>;

    /// Whether [`Policy`](crate::Policy) hands this backend the 8-bit frame
    /// ([`Pixels::Rgb8`](crate::model::Pixels::Rgb8), normalised by [`Self::normalize_rgb8`])
    /// rather than the host's normalised values. Both give the same bits.
    fn image_on_device(&self) -> bool {
        true
    }

    /// An 8-bit RGB image of `hw` pixels (HWC, as [`Self::write_bytes`] packs it into `rgb`) into
    /// each tower's normalised CHW planes, stacked: plane `3 t + c` of `out` holds
    /// [`normalize_u8`](crate::image::normalize_u8)`(byte, mean[t][c], std[t][c])`, the host
    /// preprocessing's values.
    fn normalize_rgb8(
        &self,
        rgb: &Self::Ids,
        hw: usize,
        mean: &[[f32; 3]],
        std: &[[f32; 3]],
        out: &mut Self::Buf,
    ) -> Result<()>;

    /// Gathers rows of `table` for the ids `ids[i0..i0+n]` into dense rows of `out` starting at `row0`.
    fn embed(
        &self,
        table: &Self::Mat,
        ids: &Self::Ids,
        i0: usize,
        n: usize,
        out: &mut Self::Buf,
        row0: usize,
    ) -> Result<()>;

    /// `ids[slot] = argmax(logits[0..n])`, ties to the lowest id, on the device.
    fn argmax(&self, logits: &Self::Buf, n: usize, ids: &mut Self::Ids, slot: usize) -> Result<()>;

    /// Writes the device's clock (nanoseconds, as the low and high halves at `ids[2·slot]` and
    /// `ids[2·slot + 1]`) when the work before it on this stream is done, eagerly or inside a
    /// recording, so a replayed action can be split into its phases. The default, for backends that
    /// run every op before returning, writes the host's clock.
    fn stamp(&self, ids: &mut Self::Ids, slot: usize) -> Result<()> {
        let ns = host_epoch().elapsed().as_nanos() as u64;
        self.write_ids(ids, 2 * slot, &[ns as u32, (ns >> 32) as u32])
    }

    /// Replays the work recorded under `key` (a CUDA graph of the decode steps). `Ok(false)` when
    /// nothing is recorded under `key`; the default backend records nothing.
    fn graph_replay(&self, _key: u64) -> Result<bool> {
        Ok(false)
    }

    /// Starts recording the ops that follow under `key` instead of running them; `Ok(false)` when
    /// this backend does not record (then the caller runs the ops eagerly).
    fn graph_begin(&self, _key: u64) -> Result<bool> {
        Ok(false)
    }

    /// Ends the recording begun by [`graph_begin`](Self::graph_begin). The recorded work has not
    /// run yet: replay it with [`graph_replay`](Self::graph_replay).
    fn graph_end(&self, _key: u64) -> Result<()> {
        Ok(())
    }
}

/// The instant the host clock of [`Backend::stamp`] counts from.
fn host_epoch() -> std::time::Instant {
    static EPOCH: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    *EPOCH.get_or_init(std::time::Instant::now)
}

/// Last element touched by a `rows × cols` window, plus one (buffer-length checks of every backend).
pub(crate) fn extent(l: Layout, rows: usize, cols: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        l.offset + (rows - 1) * l.stride + cols
    }
}

/// [`Backend::layer_norm_mlp`] as its two steps.
#[allow(clippy::too_many_arguments)]
pub(crate) fn layer_norm_mlp_each<B: Backend + ?Sized>(
    be: &B,
    h: &mut B::Buf,
    (rows, dim, hidden): (usize, usize, usize),
    norm: (&B::Vector, &B::Vector, f32),
    normed: &mut B::Buf,
    fc1: (&B::Mat, Option<&B::Vector>),
    act: Activation,
    fc2: (&B::Mat, Option<&B::Vector>),
    scale: Option<&B::Vector>,
    mid: &mut B::Buf,
) -> Result<()> {
    let ml = Layout::rows(hidden, 0);
    be.layer_norm_linear(h, rows, dim, norm, normed, fc1.0, fc1.1, act, mid, ml)?;
    be.linear(mid, ml, rows, fc2.0, fc2.1, Activation::None, scale, true, h, Layout::rows(dim, 0))
}

/// [`Backend::attn_out_mlp`] as its three steps.
#[allow(clippy::too_many_arguments)]
pub(crate) fn attn_out_mlp_each<B: Backend + ?Sized>(
    be: &B,
    attn: &B::Buf,
    rows: usize,
    (qw, dim, f): (usize, usize, usize),
    o: &B::Mat,
    norm: (&B::Vector, f32),
    normed: &mut B::Buf,
    [gate, up, down]: [&B::Mat; 3],
    mlp: &mut B::Buf,
    h: &mut B::Buf,
) -> Result<()> {
    let dense = Layout::rows(dim, 0);
    be.linear(attn, Layout::rows(qw, 0), rows, o, None, Activation::None, None, true, h, dense)?;
    be.rms_gate_up_silu(h, rows, dim, norm, normed, gate, up, mlp)?;
    be.linear(mlp, Layout::rows(f, 0), rows, down, None, Activation::None, None, true, h, dense)
}

/// [`Backend::rms_qkv_rope`] as its two steps.
#[allow(clippy::too_many_arguments)]
pub(crate) fn rms_qkv_rope_each<B: Backend + ?Sized>(
    be: &B,
    x: &B::Buf,
    rows: usize,
    dim: usize,
    norm: (&B::Vector, f32),
    normed: &mut B::Buf,
    ws: [&B::Mat; 3],
    outs: [(&mut B::Buf, Layout); 3],
    rope: RopeSpec,
) -> Result<()> {
    let [(q, ql), (k, kl), (v, vl)] = outs;
    let (q0, k0) = (rope_row0(ql, rope.heads, rope.head_dim, "q")?, rope_row0(kl, rope.kv_heads, rope.head_dim, "k")?);
    be.rms_linear3(x, rows, dim, norm, normed, ws, [(&mut *q, ql), (&mut *k, kl), (v, vl)])?;
    be.rope_qk(q, q0, k, k0, rows, rope.heads, rope.kv_heads, rope.head_dim, rope.pos0, rope.theta)
}

/// The first row of a rotated tensor's layout, which must be whole dense rows of `heads × head_dim`.
pub(crate) fn rope_row0(l: Layout, heads: usize, head_dim: usize, what: &str) -> Result<usize> {
    let width = heads * head_dim;
    if l.stride != width || !l.offset.is_multiple_of(width.max(1)) {
        return Err(crate::error::Error::Input(format!(
            "rotated {what}: rows must be dense {heads} × {head_dim} = {width} wide from a row start (offset {}, stride {})",
            l.offset, l.stride
        )));
    }
    Ok(l.offset.checked_div(width).unwrap_or(0))
}

/// [`Backend::linear3`] as three plain [`Backend::linear`]s (the default, and a backend's fallback).
pub(crate) fn linear3_each<B: Backend + ?Sized>(
    be: &B,
    x: &B::Buf,
    xl: Layout,
    rows: usize,
    ws: [&B::Mat; 3],
    outs: [(&mut B::Buf, Layout); 3],
) -> Result<()> {
    for (w, (out, ol)) in ws.into_iter().zip(outs) {
        be.linear(x, xl, rows, w, None, Activation::None, None, false, out, ol)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape(num_heads: usize, num_kv_heads: usize) -> AttentionShape {
        AttentionShape {
            q_rows: 1,
            kv_rows: 1,
            num_heads,
            num_kv_heads,
            head_dim: 8,
            causal_offset: None,
            scale: 1.0,
            kv_ready: 0,
        }
    }

    #[test]
    fn heads_group_evenly_or_the_op_says_why() {
        assert_eq!(shape(32, 32).group("cpu", "attention").unwrap(), 1);
        assert_eq!(shape(12, 4).group("cpu", "attention").unwrap(), 3);
        for (h, kv) in [(12, 5), (4, 0), (3, 6)] {
            let e = shape(h, kv).group("cuda", "attention_backward").unwrap_err().to_string();
            assert!(
                e.contains("cuda") && e.contains(&format!("attention_backward: {h} heads over {kv} kv heads")),
                "{e}"
            );
        }
    }
}
