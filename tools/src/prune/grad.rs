//! A self-contained CPU forward and reverse-mode backward of the LLaMA decoder, in `f32` or `f64`,
//! for the first-order Taylor importance of width pruning (`shared/docs/dwip-pruning.md` §2.5, §6.3).
//!
//! The forward mirrors `vla_runtime::model::llama` exactly: HF RMSNorm (`g ⊙ x / sqrt(mean(x²) + eps)`,
//! the mean of squares accumulated in f64 as the runtime's CPU backend does), q/k/v projections,
//! rotate-half RoPE (inverse frequencies and angles in f32, as transformers 4.40.1 and the runtime
//! compute them), causal softmax attention with scale `1/sqrt(head_dim)` (GQA: query head `h` reads KV
//! head `h / (heads / kv_heads)`), o-projection added to the residual, RMSNorm, SwiGLU MLP
//! (`down(silu(gate·a) ⊙ up·a)`) added to the residual; the final RMSNorm and `lm_head` only at the
//! positions that carry a loss. A layer with zero heads (zero channels) keeps only its residual path.
//!
//! The loss is the mean next-token cross-entropy over every (sample, position) pair of the batch (HF's
//! label-masked mean: all tokens of all samples weigh the same). [`Decoder::backward`] runs the forward
//! of every sample, then walks the layers from the top, accumulating one layer's weight gradient over
//! all samples at a time and handing it to a sink (which reduces it to group scores); only one layer's
//! gradient exists at any time, and each layer's saved activations are freed once it is done.
//!
//! Saved activations per sample and layer: the layer input, both norm outputs and inverse RMS, the
//! rotated q and k, v, the attention probabilities (`heads × T × T`), the attention output, the
//! mid-layer residual, gate and up pre-activations and the MLP product. That is fine for the tiny model
//! and for CPU tests; it is not the device path.

use std::iter::Sum;
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

use rayon::prelude::*;
use vla_runtime::checkpoint::Checkpoint;
use vla_runtime::config::{LayerSpec, LlmSpec};
use vla_runtime::schema::LLM;

use crate::error::{Error, Result};

/// The floating-point type of the computation (`f32` or `f64`).
pub trait Real:
    Copy
    + Send
    + Sync
    + Default
    + PartialOrd
    + std::fmt::Debug
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + Sum
{
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
    fn zero() -> Self {
        Self::default()
    }
}

impl Real for f32 {
    fn from_f64(x: f64) -> Self {
        x as f32
    }
    fn to_f64(self) -> f64 {
        self as f64
    }
    fn exp(self) -> Self {
        f32::exp(self)
    }
}

impl Real for f64 {
    fn from_f64(x: f64) -> Self {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
    fn exp(self) -> Self {
        f64::exp(self)
    }
}

// ---------------------------------------------------------------------------------------------
// Dense kernels (row-major).

/// `C[m×n] = A[m×k] · W[n×k]ᵀ` (a linear layer with PyTorch's `weight[out, in]`).
pub fn mm_nt<R: Real>(a: &[R], m: usize, k: usize, w: &[R], n: usize) -> Vec<R> {
    let mut c = vec![R::zero(); m * n];
    if n == 0 || k == 0 {
        return c;
    }
    c.par_chunks_mut(n).zip(a.par_chunks(k)).take(m).for_each(|(crow, arow)| {
        for (j, cj) in crow.iter_mut().enumerate() {
            let wrow = &w[j * k..(j + 1) * k];
            *cj = arow.iter().zip(wrow).map(|(&x, &y)| x * y).sum();
        }
    });
    c
}

/// `C[m×k] = A[m×n] · W[n×k]` (the input gradient of a linear layer: `dX = dY · W`).
pub fn mm_nn<R: Real>(a: &[R], m: usize, n: usize, w: &[R], k: usize) -> Vec<R> {
    let mut c = vec![R::zero(); m * k];
    if n == 0 || k == 0 {
        return c;
    }
    c.par_chunks_mut(k).zip(a.par_chunks(n)).take(m).for_each(|(crow, arow)| {
        for (j, &aj) in arow.iter().enumerate() {
            let wrow = &w[j * k..(j + 1) * k];
            crow.iter_mut().zip(wrow).for_each(|(c, &x)| *c += aj * x);
        }
    });
    c
}

/// `G[n×k] += dYᵀ · X` with `dY: m×n`, `X: m×k` (the weight gradient of a linear layer).
pub fn mm_tn_acc<R: Real>(g: &mut [R], dy: &[R], m: usize, n: usize, x: &[R], k: usize) {
    if n == 0 || k == 0 {
        return;
    }
    g.par_chunks_mut(k).enumerate().take(n).for_each(|(j, grow)| {
        for t in 0..m {
            let d = dy[t * n + j];
            if d == R::zero() {
                continue;
            }
            grow.iter_mut().zip(&x[t * k..(t + 1) * k]).for_each(|(g, &x)| *g += d * x);
        }
    });
}

/// RMSNorm of every row; returns (output, inverse RMS per row).
fn rms_norm<R: Real>(x: &[R], rows: usize, d: usize, gain: &[R], eps: f64) -> (Vec<R>, Vec<R>) {
    let mut y = vec![R::zero(); rows * d];
    let mut inv = vec![R::zero(); rows];
    for r in 0..rows {
        let xr = &x[r * d..(r + 1) * d];
        let ms = xr.iter().map(|v| v.to_f64() * v.to_f64()).sum::<f64>() / d as f64;
        let s = R::from_f64(1.0 / (ms + eps).sqrt());
        inv[r] = s;
        for j in 0..d {
            y[r * d + j] = gain[j] * (xr[j] * s);
        }
    }
    (y, inv)
}

/// Backward of RMSNorm: adds the input gradient into `dx` and the gain gradient into `dgain`.
#[allow(clippy::too_many_arguments)]
fn rms_norm_back<R: Real>(
    x: &[R],
    inv: &[R],
    gain: &[R],
    dy: &[R],
    rows: usize,
    d: usize,
    dx: &mut [R],
    dgain: Option<&mut [R]>,
) {
    let dn = R::from_f64(d as f64);
    let mut dg = dgain;
    for r in 0..rows {
        let (xr, dyr, s) = (&x[r * d..(r + 1) * d], &dy[r * d..(r + 1) * d], inv[r]);
        // y = g ⊙ x·s, s = (mean x² + eps)^(-1/2): dx = s·(g ⊙ dy) − x·s³/d · Σ_j g_j dy_j x_j.
        let dot: R = (0..d).map(|j| gain[j] * dyr[j] * xr[j]).sum();
        let c = s * s * s * dot / dn;
        for j in 0..d {
            dx[r * d + j] += s * gain[j] * dyr[j] - xr[j] * c;
        }
        if let Some(g) = dg.as_deref_mut() {
            for j in 0..d {
                g[j] += dyr[j] * xr[j] * s;
            }
        }
    }
}

fn silu(x: f64) -> f64 {
    x / (1.0 + (-x).exp())
}

/// cos/sin tables (`T × head_dim/2`), in f32 as the runtime computes them.
fn rope_tables<R: Real>(rows: usize, head_dim: usize, theta: f64) -> (Vec<R>, Vec<R>) {
    let half = head_dim / 2;
    let theta = theta as f32;
    let inv_freq: Vec<f32> = (0..half).map(|i| 1.0 / theta.powf((2 * i) as f32 / head_dim as f32)).collect();
    let mut c = Vec::with_capacity(rows * half);
    let mut s = Vec::with_capacity(rows * half);
    for p in 0..rows {
        for &f in &inv_freq {
            let (sn, cs) = (p as f32 * f).sin_cos();
            c.push(R::from_f64(cs as f64));
            s.push(R::from_f64(sn as f64));
        }
    }
    (c, s)
}

/// Rotate-half RoPE in place (`inverse`: the transposed rotation, for the backward pass).
fn rope<R: Real>(x: &mut [R], rows: usize, heads: usize, hd: usize, cos: &[R], sin: &[R], inverse: bool) {
    let half = hd / 2;
    let w = heads * hd;
    for r in 0..rows {
        for h in 0..heads {
            let b = r * w + h * hd;
            for i in 0..half {
                let (c, mut s) = (cos[r * half + i], sin[r * half + i]);
                if inverse {
                    s = -s;
                }
                let (x1, x2) = (x[b + i], x[b + i + half]);
                x[b + i] = x1 * c - x2 * s;
                x[b + i + half] = x2 * c + x1 * s;
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Weights.

/// One decoder layer's weights (`weight[out, in]`, row-major).
#[derive(Debug, Clone)]
pub struct LayerWeights<R> {
    pub spec: LayerSpec,
    pub input_norm: Vec<R>,
    pub q: Vec<R>,
    pub k: Vec<R>,
    pub v: Vec<R>,
    pub o: Vec<R>,
    pub post_norm: Vec<R>,
    pub gate: Vec<R>,
    pub up: Vec<R>,
    pub down: Vec<R>,
}

/// The gradient of the loss with respect to one layer's weights (same shapes as [`LayerWeights`]).
pub type LayerGrads<R> = LayerWeights<R>;

/// Which tensor of a layer (for tests and tools that address single weights).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerTensor {
    InputNorm,
    Q,
    K,
    V,
    O,
    PostNorm,
    Gate,
    Up,
    Down,
}

impl LayerTensor {
    pub const ALL: [LayerTensor; 9] = [
        LayerTensor::InputNorm,
        LayerTensor::Q,
        LayerTensor::K,
        LayerTensor::V,
        LayerTensor::O,
        LayerTensor::PostNorm,
        LayerTensor::Gate,
        LayerTensor::Up,
        LayerTensor::Down,
    ];
}

impl<R: Real> LayerWeights<R> {
    pub fn zeros_like(&self) -> Self {
        let z = |v: &Vec<R>| vec![R::zero(); v.len()];
        LayerWeights {
            spec: self.spec,
            input_norm: z(&self.input_norm),
            q: z(&self.q),
            k: z(&self.k),
            v: z(&self.v),
            o: z(&self.o),
            post_norm: z(&self.post_norm),
            gate: z(&self.gate),
            up: z(&self.up),
            down: z(&self.down),
        }
    }
    pub fn tensor(&self, t: LayerTensor) -> &Vec<R> {
        match t {
            LayerTensor::InputNorm => &self.input_norm,
            LayerTensor::Q => &self.q,
            LayerTensor::K => &self.k,
            LayerTensor::V => &self.v,
            LayerTensor::O => &self.o,
            LayerTensor::PostNorm => &self.post_norm,
            LayerTensor::Gate => &self.gate,
            LayerTensor::Up => &self.up,
            LayerTensor::Down => &self.down,
        }
    }
    pub fn tensor_mut(&mut self, t: LayerTensor) -> &mut Vec<R> {
        match t {
            LayerTensor::InputNorm => &mut self.input_norm,
            LayerTensor::Q => &mut self.q,
            LayerTensor::K => &mut self.k,
            LayerTensor::V => &mut self.v,
            LayerTensor::O => &mut self.o,
            LayerTensor::PostNorm => &mut self.post_norm,
            LayerTensor::Gate => &mut self.gate,
            LayerTensor::Up => &mut self.up,
            LayerTensor::Down => &mut self.down,
        }
    }
}

/// The decoder: its layers, the final norm and `lm_head` (the embeddings are not needed: the input
/// rows are given).
#[derive(Debug, Clone)]
pub struct Decoder<R> {
    pub hidden: usize,
    pub head_dim: usize,
    pub vocab: usize,
    pub rms_eps: f64,
    pub rope_theta: f64,
    pub layers: Vec<LayerWeights<R>>,
    pub final_norm: Vec<R>,
    pub lm_head: Vec<R>,
}

/// One sequence of the batch: its decoder input rows and the positions whose logits are scored.
#[derive(Debug, Clone)]
pub struct Sample<R> {
    /// `rows × hidden` decoder input (embeddings / projected patches), row-major.
    pub x: Vec<R>,
    pub rows: usize,
    /// Positions whose logits predict `targets[k]`.
    pub positions: Vec<usize>,
    pub targets: Vec<u32>,
}

/// What a forward pass returns.
#[derive(Debug, Clone)]
pub struct ForwardOut<R> {
    /// Final-norm hidden state at each scored position (`positions × hidden`).
    pub hidden: Vec<R>,
    /// Mean cross-entropy of this sample's targets.
    pub loss: f64,
    /// Sum (not mean) of the cross-entropies.
    pub loss_sum: f64,
}

struct LayerCache<R> {
    x: Vec<R>,
    inv1: Vec<R>,
    a1: Vec<R>,
    q: Vec<R>,
    k: Vec<R>,
    v: Vec<R>,
    p: Vec<R>,
    att: Vec<R>,
    h: Vec<R>,
    inv2: Vec<R>,
    a2: Vec<R>,
    g: Vec<R>,
    u: Vec<R>,
    m: Vec<R>,
}

struct HeadCache<R> {
    xf: Vec<R>,
    inv: Vec<R>,
    y: Vec<R>,
    probs: Vec<R>,
}

impl<R: Real> Decoder<R> {
    /// Reads the decoder weights of a checkpoint of architecture `spec` (converted to `R`).
    pub fn load(ck: &Checkpoint, spec: &LlmSpec) -> Result<Self> {
        let get = |n: &str| -> Result<Vec<R>> {
            Ok(ck.get(n)?.to_f32_vec().into_iter().map(|x| R::from_f64(x as f64)).collect())
        };
        let layers = spec
            .layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let p = format!("{LLM}.layers.{i}");
                Ok(LayerWeights {
                    spec: *l,
                    input_norm: get(&format!("{p}.input_layernorm.weight"))?,
                    q: get(&format!("{p}.self_attn.q_proj.weight"))?,
                    k: get(&format!("{p}.self_attn.k_proj.weight"))?,
                    v: get(&format!("{p}.self_attn.v_proj.weight"))?,
                    o: get(&format!("{p}.self_attn.o_proj.weight"))?,
                    post_norm: get(&format!("{p}.post_attention_layernorm.weight"))?,
                    gate: get(&format!("{p}.mlp.gate_proj.weight"))?,
                    up: get(&format!("{p}.mlp.up_proj.weight"))?,
                    down: get(&format!("{p}.mlp.down_proj.weight"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Decoder {
            hidden: spec.hidden,
            head_dim: spec.head_dim,
            vocab: spec.vocab,
            rms_eps: spec.rms_eps,
            rope_theta: spec.rope_theta,
            layers,
            final_norm: get(&format!("{LLM}.norm.weight"))?,
            lm_head: get("language_model.lm_head.weight")?,
        })
    }

    fn check(&self, s: &Sample<R>) -> Result<()> {
        if s.x.len() != s.rows * self.hidden {
            return Err(Error::Usage(format!(
                "sample has {} values for {} rows of {}",
                s.x.len(),
                s.rows,
                self.hidden
            )));
        }
        if s.positions.len() != s.targets.len() || s.positions.is_empty() {
            return Err(Error::Usage("a sample needs as many positions as targets (at least one)".into()));
        }
        if let Some(p) = s.positions.iter().find(|&&p| p >= s.rows) {
            return Err(Error::Usage(format!("position {p} beyond the {} rows", s.rows)));
        }
        if let Some(t) = s.targets.iter().find(|&&t| t as usize >= self.vocab) {
            return Err(Error::Usage(format!("target {t} outside the vocabulary")));
        }
        Ok(())
    }

    /// One layer forward on `x` (`rows × hidden`); returns the output and the saved activations.
    fn layer_forward(
        &self,
        l: &LayerWeights<R>,
        x: Vec<R>,
        rows: usize,
        tab: &(Vec<R>, Vec<R>),
    ) -> (Vec<R>, LayerCache<R>) {
        let (d, hd) = (self.hidden, self.head_dim);
        let (nh, nkv, f) = (l.spec.num_heads, l.spec.num_kv_heads, l.spec.intermediate);
        let (qw, kw) = (nh * hd, nkv * hd);
        let mut h = x.clone();
        let mut c = LayerCache {
            x,
            inv1: vec![],
            a1: vec![],
            q: vec![],
            k: vec![],
            v: vec![],
            p: vec![],
            att: vec![],
            h: vec![],
            inv2: vec![],
            a2: vec![],
            g: vec![],
            u: vec![],
            m: vec![],
        };
        if qw > 0 {
            let (a1, inv1) = rms_norm(&c.x, rows, d, &l.input_norm, self.rms_eps);
            let mut q = mm_nt(&a1, rows, d, &l.q, qw);
            let mut k = mm_nt(&a1, rows, d, &l.k, kw);
            let v = mm_nt(&a1, rows, d, &l.v, kw);
            rope(&mut q, rows, nh, hd, &tab.0, &tab.1, false);
            rope(&mut k, rows, nkv, hd, &tab.0, &tab.1, false);
            let group = nh / nkv;
            let scale = R::from_f64(1.0 / (hd as f32).sqrt() as f64);
            // Per head: probabilities (rows × rows, causal) and outputs (rows × hd).
            let per_head: Vec<(Vec<R>, Vec<R>)> = (0..nh)
                .into_par_iter()
                .map(|hh| {
                    let g = hh / group;
                    let mut p = vec![R::zero(); rows * rows];
                    let mut o = vec![R::zero(); rows * hd];
                    for i in 0..rows {
                        let qi = &q[i * qw + hh * hd..i * qw + (hh + 1) * hd];
                        let pr = &mut p[i * rows..i * rows + i + 1];
                        let mut mx = f64::NEG_INFINITY;
                        for (j, pj) in pr.iter_mut().enumerate() {
                            let kj = &k[j * kw + g * hd..j * kw + (g + 1) * hd];
                            let s: R = qi.iter().zip(kj).map(|(&a, &b)| a * b).sum();
                            *pj = s * scale;
                            mx = mx.max(pj.to_f64());
                        }
                        let mx = R::from_f64(mx);
                        let mut z = R::zero();
                        for pj in pr.iter_mut() {
                            *pj = (*pj - mx).exp();
                            z += *pj;
                        }
                        for pj in pr.iter_mut() {
                            *pj = *pj / z;
                        }
                        let oi = &mut o[i * hd..(i + 1) * hd];
                        for (j, &pj) in pr.iter().enumerate() {
                            let vj = &v[j * kw + g * hd..j * kw + (g + 1) * hd];
                            oi.iter_mut().zip(vj).for_each(|(o, &v)| *o += pj * v);
                        }
                    }
                    (p, o)
                })
                .collect();
            let mut att = vec![R::zero(); rows * qw];
            let mut probs = Vec::with_capacity(nh * rows * rows);
            for (hh, (p, o)) in per_head.into_iter().enumerate() {
                for i in 0..rows {
                    att[i * qw + hh * hd..i * qw + (hh + 1) * hd].copy_from_slice(&o[i * hd..(i + 1) * hd]);
                }
                probs.extend(p);
            }
            let y = mm_nt(&att, rows, qw, &l.o, d);
            h.iter_mut().zip(&y).for_each(|(h, &y)| *h += y);
            c.inv1 = inv1;
            c.a1 = a1;
            c.q = q;
            c.k = k;
            c.v = v;
            c.p = probs;
            c.att = att;
        }
        c.h = h.clone();
        let mut out = h;
        if f > 0 {
            let (a2, inv2) = rms_norm(&c.h, rows, d, &l.post_norm, self.rms_eps);
            let g = mm_nt(&a2, rows, d, &l.gate, f);
            let u = mm_nt(&a2, rows, d, &l.up, f);
            let m: Vec<R> = g.iter().zip(&u).map(|(&g, &u)| R::from_f64(silu(g.to_f64())) * u).collect();
            let y = mm_nt(&m, rows, f, &l.down, d);
            out.iter_mut().zip(&y).for_each(|(h, &y)| *h += y);
            c.inv2 = inv2;
            c.a2 = a2;
            c.g = g;
            c.u = u;
            c.m = m;
        }
        (out, c)
    }

    /// Backward of one layer: `dy` is dL/d(output); returns dL/d(input), accumulates weight grads.
    fn layer_backward(
        &self,
        l: &LayerWeights<R>,
        c: &LayerCache<R>,
        dy: Vec<R>,
        rows: usize,
        tab: &(Vec<R>, Vec<R>),
        gr: &mut LayerGrads<R>,
    ) -> Vec<R> {
        let (d, hd) = (self.hidden, self.head_dim);
        let (nh, nkv, f) = (l.spec.num_heads, l.spec.num_kv_heads, l.spec.intermediate);
        let (qw, kw) = (nh * hd, nkv * hd);
        // Residual: d(h) = dy + MLP branch.
        let mut dh = dy.clone();
        if f > 0 {
            let dm = mm_nn(&dy, rows, d, &l.down, f);
            mm_tn_acc(&mut gr.down, &dy, rows, d, &c.m, f);
            let mut dg = vec![R::zero(); rows * f];
            let mut du = vec![R::zero(); rows * f];
            for i in 0..rows * f {
                let g = c.g[i].to_f64();
                let sg = 1.0 / (1.0 + (-g).exp());
                let s = g * sg;
                du[i] = dm[i] * R::from_f64(s);
                dg[i] = dm[i] * c.u[i] * R::from_f64(sg * (1.0 + g * (1.0 - sg)));
            }
            mm_tn_acc(&mut gr.gate, &dg, rows, f, &c.a2, d);
            mm_tn_acc(&mut gr.up, &du, rows, f, &c.a2, d);
            let mut da2 = mm_nn(&dg, rows, f, &l.gate, d);
            da2.iter_mut().zip(mm_nn(&du, rows, f, &l.up, d)).for_each(|(a, b)| *a += b);
            rms_norm_back(&c.h, &c.inv2, &l.post_norm, &da2, rows, d, &mut dh, Some(&mut gr.post_norm));
        }
        let mut dx = dh.clone();
        if qw > 0 {
            let datt = mm_nn(&dh, rows, d, &l.o, qw);
            mm_tn_acc(&mut gr.o, &dh, rows, d, &c.att, qw);
            let group = nh / nkv;
            let scale = R::from_f64(1.0 / (hd as f32).sqrt() as f64);
            // Per head: dq (rows × hd), dk and dv (rows × hd) for its KV head.
            let per_head: Vec<(Vec<R>, Vec<R>, Vec<R>)> = (0..nh)
                .into_par_iter()
                .map(|hh| {
                    let g = hh / group;
                    let p = &c.p[hh * rows * rows..(hh + 1) * rows * rows];
                    let mut dq = vec![R::zero(); rows * hd];
                    let mut dk = vec![R::zero(); rows * hd];
                    let mut dv = vec![R::zero(); rows * hd];
                    let mut ds = vec![R::zero(); rows];
                    for i in 0..rows {
                        let doi = &datt[i * qw + hh * hd..i * qw + (hh + 1) * hd];
                        let pr = &p[i * rows..i * rows + i + 1];
                        let mut dot = R::zero();
                        for (j, &pj) in pr.iter().enumerate() {
                            let vj = &c.v[j * kw + g * hd..j * kw + (g + 1) * hd];
                            let dp: R = doi.iter().zip(vj).map(|(&a, &b)| a * b).sum();
                            ds[j] = dp;
                            dot += pj * dp;
                            dv[j * hd..(j + 1) * hd].iter_mut().zip(doi).for_each(|(v, &o)| *v += pj * o);
                        }
                        let qi = &c.q[i * qw + hh * hd..i * qw + (hh + 1) * hd];
                        for (j, &pj) in pr.iter().enumerate() {
                            let s = pj * (ds[j] - dot) * scale;
                            let kj = &c.k[j * kw + g * hd..j * kw + (g + 1) * hd];
                            dq[i * hd..(i + 1) * hd].iter_mut().zip(kj).for_each(|(q, &k)| *q += s * k);
                            dk[j * hd..(j + 1) * hd].iter_mut().zip(qi).for_each(|(k, &q)| *k += s * q);
                        }
                    }
                    (dq, dk, dv)
                })
                .collect();
            let mut dq = vec![R::zero(); rows * qw];
            let mut dk = vec![R::zero(); rows * kw];
            let mut dv = vec![R::zero(); rows * kw];
            for (hh, (q, k, v)) in per_head.into_iter().enumerate() {
                let g = hh / group;
                for i in 0..rows {
                    dq[i * qw + hh * hd..i * qw + (hh + 1) * hd].copy_from_slice(&q[i * hd..(i + 1) * hd]);
                    let (kd, vd) = (&mut dk[i * kw + g * hd..i * kw + (g + 1) * hd], &k[i * hd..(i + 1) * hd]);
                    kd.iter_mut().zip(vd).for_each(|(a, &b)| *a += b);
                    let (vdst, vs) = (&mut dv[i * kw + g * hd..i * kw + (g + 1) * hd], &v[i * hd..(i + 1) * hd]);
                    vdst.iter_mut().zip(vs).for_each(|(a, &b)| *a += b);
                }
            }
            rope(&mut dq, rows, nh, hd, &tab.0, &tab.1, true);
            rope(&mut dk, rows, nkv, hd, &tab.0, &tab.1, true);
            mm_tn_acc(&mut gr.q, &dq, rows, qw, &c.a1, d);
            mm_tn_acc(&mut gr.k, &dk, rows, kw, &c.a1, d);
            mm_tn_acc(&mut gr.v, &dv, rows, kw, &c.a1, d);
            let mut da1 = mm_nn(&dq, rows, qw, &l.q, d);
            da1.iter_mut().zip(mm_nn(&dk, rows, kw, &l.k, d)).for_each(|(a, b)| *a += b);
            da1.iter_mut().zip(mm_nn(&dv, rows, kw, &l.v, d)).for_each(|(a, b)| *a += b);
            rms_norm_back(&c.x, &c.inv1, &l.input_norm, &da1, rows, d, &mut dx, Some(&mut gr.input_norm));
        }
        dx
    }

    /// Final norm and logits at the scored positions: the saved rows, the softmax probabilities (for
    /// dL/dlogits = softmax − one-hot) and the sum of the cross-entropies.
    fn head(&self, xf: Vec<R>, s: &Sample<R>) -> (HeadCache<R>, f64) {
        let d = self.hidden;
        let n = s.positions.len();
        let mut rows = vec![R::zero(); n * d];
        for (k, &p) in s.positions.iter().enumerate() {
            rows[k * d..(k + 1) * d].copy_from_slice(&xf[p * d..(p + 1) * d]);
        }
        let (y, inv) = rms_norm(&rows, n, d, &self.final_norm, self.rms_eps);
        let logits = mm_nt(&y, n, d, &self.lm_head, self.vocab);
        let mut probs = vec![R::zero(); n * self.vocab];
        let mut loss_sum = 0.0;
        for k in 0..n {
            let lr = &logits[k * self.vocab..(k + 1) * self.vocab];
            let mx = lr.iter().map(|x| x.to_f64()).fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = lr.iter().map(|x| (x.to_f64() - mx).exp()).sum();
            let lse = mx + z.ln();
            loss_sum += lse - lr[s.targets[k] as usize].to_f64();
            for (pv, &x) in probs[k * self.vocab..(k + 1) * self.vocab].iter_mut().zip(lr) {
                *pv = R::from_f64((x.to_f64() - lse).exp());
            }
        }
        (HeadCache { xf: rows, inv, y, probs }, loss_sum)
    }

    fn forward_cached(&self, s: &Sample<R>, keep: bool) -> (Vec<LayerCache<R>>, HeadCache<R>, f64) {
        let tab = rope_tables(s.rows, self.head_dim, self.rope_theta);
        let mut x = s.x.clone();
        let mut caches = Vec::new();
        for l in &self.layers {
            let (out, c) = self.layer_forward(l, x, s.rows, &tab);
            if keep {
                caches.push(c);
            }
            x = out;
        }
        let (hc, loss_sum) = self.head(x, s);
        (caches, hc, loss_sum)
    }

    /// Forward of one sample: final hidden states at its positions and its loss.
    pub fn forward(&self, s: &Sample<R>) -> Result<ForwardOut<R>> {
        self.check(s)?;
        let (_, hc, loss_sum) = self.forward_cached(s, false);
        Ok(ForwardOut { hidden: hc.y, loss: loss_sum / s.targets.len() as f64, loss_sum })
    }

    /// The batch loss: mean cross-entropy over every scored token of every sample.
    pub fn loss(&self, batch: &[Sample<R>]) -> Result<f64> {
        let mut sum = 0.0;
        let mut n = 0;
        for s in batch {
            sum += self.forward(s)?.loss_sum;
            n += s.targets.len();
        }
        Ok(sum / n.max(1) as f64)
    }

    /// Forward and backward of the whole batch. `sink(layer, weights, grads)` is called once per
    /// decoder layer, from the top layer down, with that layer's gradient of the batch loss summed
    /// over all samples; the gradient is dropped afterwards. Returns the batch loss.
    pub fn backward(
        &self,
        batch: &[Sample<R>],
        mut sink: impl FnMut(usize, &LayerWeights<R>, &LayerGrads<R>),
    ) -> Result<f64> {
        for s in batch {
            self.check(s)?;
        }
        let total: usize = batch.iter().map(|s| s.targets.len()).sum();
        let w = R::from_f64(1.0 / total.max(1) as f64);
        let d = self.hidden;
        let mut caches = Vec::with_capacity(batch.len());
        let mut grads_x = Vec::with_capacity(batch.len());
        let mut loss = 0.0;
        for s in batch {
            let (lc, hc, ls) = self.forward_cached(s, true);
            loss += ls;
            // dL/dlogits = w·(softmax − onehot); dy = dlogits · lm_head; then the final norm.
            let n = s.positions.len();
            let mut dlog = hc.probs;
            for k in 0..n {
                dlog[k * self.vocab + s.targets[k] as usize] -= R::from_f64(1.0);
            }
            dlog.iter_mut().for_each(|x| *x *= w);
            let dyn_ = mm_nn(&dlog, n, self.vocab, &self.lm_head, d);
            let mut dxr = vec![R::zero(); n * d];
            rms_norm_back(&hc.xf, &hc.inv, &self.final_norm, &dyn_, n, d, &mut dxr, None);
            let mut dx = vec![R::zero(); s.rows * d];
            for (k, &p) in s.positions.iter().enumerate() {
                dx[p * d..(p + 1) * d].iter_mut().zip(&dxr[k * d..(k + 1) * d]).for_each(|(a, &b)| *a += b);
            }
            caches.push(lc);
            grads_x.push(dx);
        }
        for li in (0..self.layers.len()).rev() {
            let l = &self.layers[li];
            let mut gr = l.zeros_like();
            for (si, s) in batch.iter().enumerate() {
                let tab = rope_tables(s.rows, self.head_dim, self.rope_theta);
                let c = caches[si].pop().expect("one cache per layer");
                let dy = std::mem::take(&mut grads_x[si]);
                grads_x[si] = self.layer_backward(l, &c, dy, s.rows, &tab, &mut gr);
            }
            sink(li, l, &gr);
        }
        Ok(loss / total.max(1) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rope_backward_is_the_transpose() {
        // The tables are f32 (as the runtime's), so the rotation is orthogonal only to f32 precision;
        // the backward must be its exact transpose: <rope(x), y> = <x, ropeᵀ(y)>.
        let (rows, heads, hd) = (5, 2, 8);
        let tab = rope_tables::<f64>(rows, hd, 10000.0);
        let x: Vec<f64> = (0..rows * heads * hd).map(|i| (i as f64 * 0.37).sin()).collect();
        let y: Vec<f64> = (0..rows * heads * hd).map(|i| (i as f64 * 0.11).cos()).collect();
        let (mut rx, mut ty) = (x.clone(), y.clone());
        rope(&mut rx, rows, heads, hd, &tab.0, &tab.1, false);
        rope(&mut ty, rows, heads, hd, &tab.0, &tab.1, true);
        let a: f64 = rx.iter().zip(&y).map(|(a, b)| a * b).sum();
        let b: f64 = x.iter().zip(&ty).map(|(a, b)| a * b).sum();
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }

    #[test]
    fn matmuls_agree_with_naive() {
        let (m, k, n) = (3, 4, 5);
        let a: Vec<f64> = (0..m * k).map(|i| i as f64 * 0.1 - 0.3).collect();
        let w: Vec<f64> = (0..n * k).map(|i| (i as f64).cos()).collect();
        let c = mm_nt(&a, m, k, &w, n);
        for i in 0..m {
            for j in 0..n {
                let e: f64 = (0..k).map(|t| a[i * k + t] * w[j * k + t]).sum();
                assert!((c[i * n + j] - e).abs() < 1e-12);
            }
        }
        let dx = mm_nn(&c, m, n, &w, k);
        for i in 0..m {
            for t in 0..k {
                let e: f64 = (0..n).map(|j| c[i * n + j] * w[j * k + t]).sum();
                assert!((dx[i * k + t] - e).abs() < 1e-12);
            }
        }
        let mut g = vec![0.0; n * k];
        mm_tn_acc(&mut g, &c, m, n, &a, k);
        for j in 0..n {
            for t in 0..k {
                let e: f64 = (0..m).map(|i| c[i * n + j] * a[i * k + t]).sum();
                assert!((g[j * k + t] - e).abs() < 1e-12);
            }
        }
    }
}
