//! The LLaMA decoder with per-layer widths: layer `i` has its own number of attention heads, KV heads
//! and MLP channels (a DWIP-pruned checkpoint), and a layer with zero heads or zero channels keeps
//! only its residual path. The KV cache is sized per layer by that layer's KV heads.

use crate::backend::{Activation, AttentionShape, AttnInputs, Backend, Layout, NextQkv, RopeSpec};
use crate::config::{LayerSpec, LlmSpec};
use crate::error::{Error, Result};
use crate::model::weights::Weights;
use crate::schema::LLM;

pub struct Layer<B: Backend> {
    pub spec: LayerSpec,
    pub(crate) input_norm: B::Vector,
    pub(crate) q: B::Mat,
    pub(crate) k: B::Mat,
    pub(crate) v: B::Mat,
    pub(crate) o: B::Mat,
    pub(crate) post_norm: B::Vector,
    pub(crate) gate: B::Mat,
    pub(crate) up: B::Mat,
    pub(crate) down: B::Mat,
}

/// One decoder layer's weights on the host, row-major `[out, in]` like the checkpoint.
#[derive(Debug, Clone, Default)]
pub struct HostLayer {
    pub input_norm: Vec<f32>,
    pub q: Vec<f32>,
    pub k: Vec<f32>,
    pub v: Vec<f32>,
    pub o: Vec<f32>,
    pub post_norm: Vec<f32>,
    pub gate: Vec<f32>,
    pub up: Vec<f32>,
    pub down: Vec<f32>,
}

impl HostLayer {
    /// Checkpoint name suffixes (after `layers.{i}.`) of the nine tensors, in field order.
    pub const SUFFIXES: [&'static str; 9] = [
        "input_layernorm.weight",
        "self_attn.q_proj.weight",
        "self_attn.k_proj.weight",
        "self_attn.v_proj.weight",
        "self_attn.o_proj.weight",
        "post_attention_layernorm.weight",
        "mlp.gate_proj.weight",
        "mlp.up_proj.weight",
        "mlp.down_proj.weight",
    ];

    /// The tensors in [`SUFFIXES`](Self::SUFFIXES) order.
    pub fn from_tensors(t: [Vec<f32>; 9]) -> Self {
        let [input_norm, q, k, v, o, post_norm, gate, up, down] = t;
        HostLayer { input_norm, q, k, v, o, post_norm, gate, up, down }
    }
}

pub struct Llama<B: Backend> {
    pub spec: LlmSpec,
    pub embed: B::Mat,
    pub layers: Vec<Layer<B>>,
    pub(crate) final_norm: B::Vector,
    pub(crate) lm_head: B::Mat,
}

/// Buffers of the decoder, sized for `max_seq` positions.
pub struct LlmState<B: Backend> {
    pub max_seq: usize,
    /// Residual stream, `max_rows × hidden` (prefill rows, then one decode row).
    pub h: B::Buf,
    a: B::Buf,
    q: B::Buf,
    /// The next layer's q where a layer's rest writes it (one call may still read this layer's
    /// `q`: [`Backend::attention_out_mlp`] with the next q|k|v); then the two swap.
    q_next: B::Buf,
    /// Whether `q` and `q_next` are swapped: `forward` swaps them back at its end, so every
    /// step starts on the same buffers (a recorded graph replays the first step's).
    q_swapped: bool,
    o: B::Buf,
    mlp: B::Buf,
    /// Final-norm output of the last row and its logits.
    pub y: B::Buf,
    pub logits: B::Buf,
    k_cache: Vec<B::Buf>,
    v_cache: Vec<B::Buf>,
}

impl<B: Backend> Llama<B> {
    pub fn load<W: Weights + ?Sized>(be: &B, w: &W, spec: &LlmSpec) -> Result<Self> {
        let (d, vocab) = (spec.hidden, spec.vocab);
        let vec = |n: &str| -> Result<B::Vector> { be.vector(&w.values(n, &[d])?) };
        let mat = |n: &str, rows: usize, cols: usize| -> Result<B::Mat> { w.matrix(be, n, &[rows, cols]) };
        let layers = (0..spec.layers.len()).map(|i| Self::load_layer(be, w, spec, i)).collect::<Result<Vec<_>>>()?;
        Ok(Llama {
            spec: spec.clone(),
            embed: mat(&format!("{LLM}.embed_tokens.weight"), vocab, d)?,
            layers,
            final_norm: vec(&format!("{LLM}.norm.weight"))?,
            lm_head: mat("language_model.lm_head.weight", vocab, d)?,
        })
    }

    /// Decoder layer `i` of `spec` from the weight source `w` (what [`load`](Self::load) does for
    /// every layer).
    pub fn load_layer<W: Weights + ?Sized>(be: &B, w: &W, spec: &LlmSpec, i: usize) -> Result<Layer<B>> {
        let (d, hd) = (spec.hidden, spec.head_dim);
        let l = spec
            .layers
            .get(i)
            .ok_or_else(|| Error::Input(format!("layer {i} of a {}-layer decoder", spec.layers.len())))?;
        let vec = |n: &str| -> Result<B::Vector> { be.vector(&w.values(n, &[d])?) };
        let mat = |n: &str, rows: usize, cols: usize| -> Result<B::Mat> { w.matrix(be, n, &[rows, cols]) };
        let p = format!("{LLM}.layers.{i}");
        let (qw, kw, f) = (l.num_heads * hd, l.num_kv_heads * hd, l.intermediate);
        Ok(Layer {
            spec: *l,
            input_norm: vec(&format!("{p}.input_layernorm.weight"))?,
            q: mat(&format!("{p}.self_attn.q_proj.weight"), qw, d)?,
            k: mat(&format!("{p}.self_attn.k_proj.weight"), kw, d)?,
            v: mat(&format!("{p}.self_attn.v_proj.weight"), kw, d)?,
            o: mat(&format!("{p}.self_attn.o_proj.weight"), d, qw)?,
            post_norm: vec(&format!("{p}.post_attention_layernorm.weight"))?,
            gate: mat(&format!("{p}.mlp.gate_proj.weight"), f, d)?,
            up: mat(&format!("{p}.mlp.up_proj.weight"), f, d)?,
            down: mat(&format!("{p}.mlp.down_proj.weight"), d, f)?,
        })
    }

    /// A decoder layer of widths `ls` from host values (merged weights: depth pruning evaluates
    /// candidate merges in memory). Matrices are uploaded with [`Backend::matrix_from_f32`].
    pub fn layer_from_host(&self, be: &B, ls: LayerSpec, w: &HostLayer) -> Result<Layer<B>> {
        let (d, hd) = (self.spec.hidden, self.spec.head_dim);
        let (qw, kw, f) = (ls.num_heads * hd, ls.num_kv_heads * hd, ls.intermediate);
        let shapes: [(&str, &[f32], usize); 9] = [
            ("input_layernorm", &w.input_norm, d),
            ("q_proj", &w.q, qw * d),
            ("k_proj", &w.k, kw * d),
            ("v_proj", &w.v, kw * d),
            ("o_proj", &w.o, d * qw),
            ("post_attention_layernorm", &w.post_norm, d),
            ("gate_proj", &w.gate, f * d),
            ("up_proj", &w.up, f * d),
            ("down_proj", &w.down, d * f),
        ];
        for (name, v, n) in shapes {
            if v.len() != n {
                return Err(Error::Input(format!(
                    "host layer: {name} has {} values, the layer's widths need {n}",
                    v.len()
                )));
            }
        }
        Ok(Layer {
            spec: ls,
            input_norm: be.vector(&w.input_norm)?,
            q: be.matrix_from_f32(&w.q, qw, d)?,
            k: be.matrix_from_f32(&w.k, kw, d)?,
            v: be.matrix_from_f32(&w.v, kw, d)?,
            o: be.matrix_from_f32(&w.o, d, qw)?,
            post_norm: be.vector(&w.post_norm)?,
            gate: be.matrix_from_f32(&w.gate, f, d)?,
            up: be.matrix_from_f32(&w.up, f, d)?,
            down: be.matrix_from_f32(&w.down, d, f)?,
        })
    }

    /// Replaces the layers `range` by `with` (their specs too) and returns the removed ones, in
    /// order. Buffers planned by [`state`](Self::state) before stay valid as long as no new layer is
    /// wider than the widest planned one and the layer count does not grow.
    pub fn replace_layers(&mut self, range: std::ops::Range<usize>, with: Vec<Layer<B>>) -> Result<Vec<Layer<B>>> {
        if range.start > range.end || range.end > self.layers.len() {
            return Err(Error::Input(format!("layers {range:?} of a {}-layer decoder", self.layers.len())));
        }
        let specs: Vec<LayerSpec> = with.iter().map(|l| l.spec).collect();
        self.spec.layers.splice(range.clone(), specs);
        Ok(self.layers.splice(range, with).collect())
    }

    /// The final norm of row `row` of `st.h` into `st.y` (the final hidden state, no logits).
    pub fn final_norm(&self, be: &B, st: &mut LlmState<B>, row: usize) -> Result<()> {
        let d = self.spec.hidden;
        be.rms_norm(&st.h, row, 1, d, &self.final_norm, self.spec.rms_eps as f32, &mut st.y)
    }

    /// Plans every buffer for sequences of up to `max_seq` positions.
    pub fn state(&self, be: &B, max_seq: usize) -> Result<LlmState<B>> {
        let s = &self.spec;
        let hd = s.head_dim;
        let max_q = s.layers.iter().map(|l| l.num_heads * hd).max().unwrap_or(0).max(1);
        let max_f = s.layers.iter().map(|l| l.intermediate).max().unwrap_or(0).max(1);
        let mut k_cache = Vec::new();
        let mut v_cache = Vec::new();
        for l in &s.layers {
            let w = (l.num_kv_heads * hd).max(1);
            k_cache.push(be.alloc(max_seq * w)?);
            v_cache.push(be.alloc(max_seq * w)?);
        }
        Ok(LlmState {
            max_seq,
            h: be.alloc(max_seq * s.hidden)?,
            a: be.alloc(max_seq * s.hidden)?,
            q: be.alloc(max_seq * max_q)?,
            q_next: be.alloc(max_seq * max_q)?,
            q_swapped: false,
            o: be.alloc(max_seq * max_q)?,
            mlp: be.alloc(max_seq * max_f)?,
            y: be.alloc(s.hidden)?,
            logits: be.alloc(s.vocab)?,
            k_cache,
            v_cache,
        })
    }

    /// Runs all layers on `rows` rows of `st.h` (dense from row 0) at positions `pos0..pos0+rows`,
    /// appending their keys and values to the cache; then the final norm and the logits of the last row.
    pub fn forward(&self, be: &B, st: &mut LlmState<B>, rows: usize, pos0: usize) -> Result<()> {
        if pos0 + rows > st.max_seq {
            return Err(Error::Input(format!(
                "sequence of {} positions exceeds the planned maximum of {}",
                pos0 + rows,
                st.max_seq
            )));
        }
        // Each layer's rest may run the next layer's q|k|v with it (the CUDA decode chain).
        let mut qkv_done = false;
        for i in 0..self.layers.len() {
            if !qkv_done {
                self.layer_qkv(be, st, i, rows, pos0)?;
            }
            qkv_done = self.layer_rest(be, st, i, rows, pos0, i + 1 < self.layers.len())?;
        }
        if st.q_swapped {
            std::mem::swap(&mut st.q, &mut st.q_next);
            st.q_swapped = false;
        }
        self.head(be, st, rows - 1)
    }

    /// One decoder layer (public so tools can run layers one at a time).
    pub fn layer_forward(&self, be: &B, st: &mut LlmState<B>, i: usize, rows: usize, pos0: usize) -> Result<()> {
        self.layer_qkv(be, st, i, rows, pos0)?;
        self.layer_rest(be, st, i, rows, pos0, false).map(|_| ())
    }

    /// Layer i's RMSNorm + q|k|v + RoPE of `st.h` into `st.q` and its cache rows at `pos0`.
    fn layer_qkv(&self, be: &B, st: &mut LlmState<B>, i: usize, rows: usize, pos0: usize) -> Result<()> {
        let l = &self.layers[i];
        if l.spec.num_heads == 0 {
            return Ok(());
        }
        let (ws, outs, rope) = self.qkv_args(i, &mut st.q, &mut st.k_cache[i], &mut st.v_cache[i], pos0);
        be.rms_qkv_rope(
            &st.h,
            rows,
            self.spec.hidden,
            (&l.input_norm, self.spec.rms_eps as f32),
            &mut st.a,
            ws,
            outs,
            rope,
        )
    }

    /// Layer i's q|k|v matrices, outputs (`q`, and the cache rows at `pos0`) and rotation.
    #[allow(clippy::type_complexity)]
    fn qkv_args<'a>(
        &'a self,
        i: usize,
        q: &'a mut B::Buf,
        kc: &'a mut B::Buf,
        vc: &'a mut B::Buf,
        pos0: usize,
    ) -> ([&'a B::Mat; 3], [(&'a mut B::Buf, Layout); 3], RopeSpec) {
        let hd = self.spec.head_dim;
        let l = &self.layers[i];
        let (qw, kw) = (l.spec.num_heads * hd, l.spec.num_kv_heads * hd);
        let rope = RopeSpec {
            heads: l.spec.num_heads,
            kv_heads: l.spec.num_kv_heads,
            head_dim: hd,
            pos0,
            theta: self.spec.rope_theta as f32,
        };
        (
            [&l.q, &l.k, &l.v],
            [(q, Layout::rows(qw, 0)), (kc, Layout::rows(kw, pos0)), (vc, Layout::rows(kw, pos0))],
            rope,
        )
    }

    /// Layer i after its q|k|v: the attention, the output projection and the MLP; with `fuse_next`,
    /// layer i + 1's q|k|v too where the backend can run it in the same call. Returns whether it did.
    fn layer_rest(
        &self,
        be: &B,
        st: &mut LlmState<B>,
        i: usize,
        rows: usize,
        pos0: usize,
        fuse_next: bool,
    ) -> Result<bool> {
        let s = &self.spec;
        let (d, hd) = (s.hidden, s.head_dim);
        let eps = s.rms_eps as f32;
        let l = &self.layers[i];
        let (qw, kw, f) = (l.spec.num_heads * hd, l.spec.num_kv_heads * hd, l.spec.intermediate);
        let dense = Layout::rows(d, 0);
        if qw > 0 {
            let shape = AttentionShape {
                q_rows: rows,
                kv_rows: pos0 + rows,
                num_heads: l.spec.num_heads,
                num_kv_heads: l.spec.num_kv_heads,
                head_dim: hd,
                causal_offset: Some(pos0),
                scale: 1.0 / (hd as f32).sqrt(),
                // The cache rows of earlier positions, written by earlier steps or the prefill.
                kv_ready: pos0,
            };
            let mats = [&l.gate, &l.up, &l.down];
            let next_layer = fuse_next.then(|| &self.layers[i + 1]).filter(|n| n.spec.num_heads > 0);
            // This layer's cache is read, and the next one's may be written in the same call.
            let (kc, kc_next) = st.k_cache.split_at_mut(i + 1);
            let (vc, vc_next) = st.v_cache.split_at_mut(i + 1);
            let att = AttnInputs {
                q: (&st.q, Layout::rows(qw, 0)),
                k: (&kc[i], Layout::rows(kw, 0)),
                v: (&vc[i], Layout::rows(kw, 0)),
                shape,
            };
            if f > 0 {
                // The output projection, the MLP and the next layer's q|k|v (one launch per decode
                // step on CUDA, the attention in it too where the backend fuses it). The next q
                // goes to the other buffer, as a fused call reads this layer's `q`; then they swap.
                let next = match (next_layer, kc_next, vc_next) {
                    (Some(n), [kn, ..], [vn, ..]) => {
                        let (ws, outs, rope) = self.qkv_args(i + 1, &mut st.q_next, kn, vn, pos0);
                        Some(NextQkv { norm: (&n.input_norm, eps), ws, outs, rope })
                    }
                    _ => None,
                };
                let qkv_done = next.is_some();
                let (dims, norm) = ((qw, d, f), (&l.post_norm, eps));
                let (o, a, mlp, h) = (&mut st.o, &mut st.a, &mut st.mlp, &mut st.h);
                if be.fuses_attention(rows) {
                    be.attention_out_mlp(att, o, rows, dims, &l.o, norm, a, mats, mlp, h, next)?;
                } else {
                    let AttnInputs { q, k, v, shape } = att;
                    be.attention(q.0, q.1, k.0, k.1, v.0, v.1, shape, o)?;
                    match next {
                        Some(n) => be.attn_out_mlp_qkv(o, rows, dims, &l.o, norm, a, mats, mlp, h, n)?,
                        None => be.attn_out_mlp(o, rows, dims, &l.o, norm, a, mats, mlp, h)?,
                    }
                }
                if qkv_done {
                    std::mem::swap(&mut st.q, &mut st.q_next);
                    st.q_swapped = !st.q_swapped;
                }
                return Ok(qkv_done);
            }
            let AttnInputs { q, k, v, shape } = att;
            be.attention(q.0, q.1, k.0, k.1, v.0, v.1, shape, &mut st.o)?;
            be.linear(&st.o, Layout::rows(qw, 0), rows, &l.o, None, Activation::None, None, true, &mut st.h, dense)?;
        }
        if f > 0 {
            be.rms_gate_up_silu(&st.h, rows, d, (&l.post_norm, eps), &mut st.a, &l.gate, &l.up, &mut st.mlp)?;
            be.linear(
                &st.mlp,
                Layout::rows(f, 0),
                rows,
                &l.down,
                None,
                Activation::None,
                None,
                true,
                &mut st.h,
                dense,
            )?;
        }
        Ok(false)
    }

    /// Final norm of row `row` into `st.y`, and its logits into `st.logits`.
    pub fn head(&self, be: &B, st: &mut LlmState<B>, row: usize) -> Result<()> {
        let d = self.spec.hidden;
        be.rms_norm(&st.h, row, 1, d, &self.final_norm, self.spec.rms_eps as f32, &mut st.y)?;
        be.linear(
            &st.y,
            Layout::rows(d, 0),
            1,
            &self.lm_head,
            None,
            Activation::None,
            None,
            false,
            &mut st.logits,
            Layout::rows(self.spec.vocab, 0),
        )
    }
}
