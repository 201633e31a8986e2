//! The decoder's backward pass on any [`Backward`] backend, for the first-order Taylor importance of
//! width pruning: the gradient of the mean next-token cross-entropy over a batch of teacher-forced
//! sequences, reduced layer by layer into the row and column saliences of each weight matrix.
//!
//! Memory: the input of every layer for every sample is kept (the activation checkpoints, `samples ×
//! (layers + 1) × rows × hidden` floats: 4.5 GB for OpenVLA-7B with 30 samples of 280 rows); each
//! layer's forward is recomputed from its checkpoint, one sample at a time, when the backward walk
//! reaches it. One layer's weight gradients exist at a time, accumulated over the batch, then
//! reduced to [`Salience`]s and freed.

use crate::backend::backward::{Backward, Salience};
use crate::backend::{Activation, AttentionShape, Layout};
use crate::error::{Error, Result};
use crate::model::Llama;

/// One teacher-forced sequence: the decoder input (`rows × hidden` embeddings) and the target ids
/// predicted at the consecutive positions `first, first + 1, …` (the logits at position `p` predict
/// `targets[p - first]`).
#[derive(Debug, Clone)]
pub struct GradSample {
    pub x: Vec<f32>,
    pub rows: usize,
    pub first: usize,
    pub targets: Vec<u32>,
}

/// The saliences of one layer's matrices (`None` for a layer without heads, or without channels).
#[derive(Debug, Clone, Default)]
pub struct LayerSalience {
    pub q: Option<Salience>,
    pub k: Option<Salience>,
    pub v: Option<Salience>,
    pub o: Option<Salience>,
    pub gate: Option<Salience>,
    pub up: Option<Salience>,
    pub down: Option<Salience>,
}

/// The intermediates of one layer's forward on one sample.
struct Acts<B: Backward> {
    n1: B::Buf,
    q: B::Buf,
    k: B::Buf,
    v: B::Buf,
    attn: B::Buf,
    mid: B::Buf,
    n2: B::Buf,
    gate: B::Buf,
    up: B::Buf,
    h: B::Buf,
}

/// Gradient buffers of one backward step on one sample.
struct Grads<B: Backward> {
    dn: B::Buf,
    dq: B::Buf,
    dk: B::Buf,
    dv: B::Buf,
    dattn: B::Buf,
    dh: B::Buf,
    da: B::Buf,
    db: B::Buf,
}

/// One layer's weight gradients, accumulated over the batch.
struct LayerGrad<B: Backward> {
    q: B::Buf,
    k: B::Buf,
    v: B::Buf,
    o: B::Buf,
    gate: B::Buf,
    up: B::Buf,
    down: B::Buf,
}

impl<B: Backward> Llama<B> {
    /// Runs the forward of every sample (keeping each layer's input), the loss and its gradient,
    /// then walks the layers from the top, handing `sink` each layer's saliences as soon as the
    /// whole batch has gone through it. Returns the mean cross-entropy over every scored position.
    pub fn taylor_pass(
        &self,
        be: &B,
        batch: &[GradSample],
        mut sink: impl FnMut(usize, LayerSalience) -> Result<()>,
    ) -> Result<f64> {
        let s = &self.spec;
        let d = s.hidden;
        let total: usize = batch.iter().map(|b| b.targets.len()).sum();
        if total == 0 {
            return Err(Error::Input("the Taylor pass needs at least one target".into()));
        }
        for (i, b) in batch.iter().enumerate() {
            if b.x.len() != b.rows * d {
                return Err(Error::Input(format!("sample {i}: {} values for {} rows of {d}", b.x.len(), b.rows)));
            }
            if b.first + b.targets.len() > b.rows {
                return Err(Error::Input(format!(
                    "sample {i}: targets at {}..{} beyond its {} rows",
                    b.first,
                    b.first + b.targets.len(),
                    b.rows
                )));
            }
            if let Some(t) = b.targets.iter().find(|&&t| t as usize >= s.vocab) {
                return Err(Error::Input(format!("sample {i}: target id {t} outside the vocabulary of {}", s.vocab)));
            }
        }
        let max_rows = batch.iter().map(|b| b.rows).max().unwrap_or(0);
        let mut acts = self.acts(be, max_rows)?;
        let mut gr = self.grads(be, max_rows)?;
        let n_layers = self.layers.len();

        // Forward: checkpoints[sample][l] is the input of layer l (l = n_layers: the last output).
        let mut checkpoints: Vec<Vec<B::Buf>> = Vec::with_capacity(batch.len());
        let mut dres: Vec<B::Buf> = Vec::with_capacity(batch.len());
        let mut loss = 0.0f64;
        for b in batch {
            let mut xs = Vec::with_capacity(n_layers + 1);
            let mut x = be.alloc(b.rows * d)?;
            be.write(&mut x, 0, &b.x)?;
            xs.push(x);
            for l in 0..n_layers {
                let mut out = be.alloc(b.rows * d)?;
                self.layer_acts(be, l, &xs[l], b.rows, &mut acts, &mut out)?;
                xs.push(out);
            }
            let (ls, g) = self.head_backward(be, &xs[n_layers], b, total, &mut gr.dn)?;
            loss += ls;
            checkpoints.push(xs);
            dres.push(g);
        }

        // Backward, one layer at a time from the top.
        let mut recomputed = be.alloc(max_rows * d)?;
        for l in (0..n_layers).rev() {
            let mut lg = self.layer_grad(be, l)?;
            for (si, b) in batch.iter().enumerate() {
                let x_in = &checkpoints[si][l];
                self.layer_acts(be, l, x_in, b.rows, &mut acts, &mut recomputed)?;
                self.layer_backward(be, l, x_in, b.rows, &acts, &mut gr, &mut lg, &mut dres[si])?;
            }
            // The checkpoints above layer l are no longer needed.
            for xs in checkpoints.iter_mut() {
                xs.truncate(l + 1);
            }
            let sal = self.layer_salience(be, l, &lg)?;
            drop(lg);
            sink(l, sal)?;
        }
        be.synchronize()?;
        Ok(loss / total as f64)
    }

    /// The widest q, k/v and MLP widths over the layers (at least 1: buffers are never empty).
    fn max_widths(&self) -> (usize, usize, usize) {
        let s = &self.spec;
        let widest = |f: &dyn Fn(&crate::config::LayerSpec) -> usize| s.layers.iter().map(f).max().unwrap_or(0).max(1);
        (widest(&|l| l.num_heads * s.head_dim), widest(&|l| l.num_kv_heads * s.head_dim), widest(&|l| l.intermediate))
    }

    fn acts(&self, be: &B, rows: usize) -> Result<Acts<B>> {
        let d = self.spec.hidden;
        let (max_q, max_kv, max_f) = self.max_widths();
        Ok(Acts {
            n1: be.alloc(rows * d)?,
            q: be.alloc(rows * max_q)?,
            k: be.alloc(rows * max_kv)?,
            v: be.alloc(rows * max_kv)?,
            attn: be.alloc(rows * max_q)?,
            mid: be.alloc(rows * d)?,
            n2: be.alloc(rows * d)?,
            gate: be.alloc(rows * max_f)?,
            up: be.alloc(rows * max_f)?,
            h: be.alloc(rows * max_f)?,
        })
    }

    fn grads(&self, be: &B, rows: usize) -> Result<Grads<B>> {
        let d = self.spec.hidden;
        let (max_q, max_kv, max_f) = self.max_widths();
        Ok(Grads {
            dn: be.alloc(rows * d)?,
            dq: be.alloc(rows * max_q)?,
            dk: be.alloc(rows * max_kv)?,
            dv: be.alloc(rows * max_kv)?,
            dattn: be.alloc(rows * max_q)?,
            dh: be.alloc(rows * max_f)?,
            da: be.alloc(rows * max_f)?,
            db: be.alloc(rows * max_f)?,
        })
    }

    fn layer_grad(&self, be: &B, l: usize) -> Result<LayerGrad<B>> {
        let ls = self.layers[l].spec;
        let (d, hd) = (self.spec.hidden, self.spec.head_dim);
        let (qw, kw, f) = (ls.num_heads * hd, ls.num_kv_heads * hd, ls.intermediate);
        Ok(LayerGrad {
            q: be.alloc(qw * d)?,
            k: be.alloc(kw * d)?,
            v: be.alloc(kw * d)?,
            o: be.alloc(d * qw)?,
            gate: be.alloc(f * d)?,
            up: be.alloc(f * d)?,
            down: be.alloc(d * f)?,
        })
    }

    /// Layer `l` on dense rows `x` (positions 0..rows), keeping its intermediates; output into `out`.
    fn layer_acts(&self, be: &B, l: usize, x: &B::Buf, rows: usize, a: &mut Acts<B>, out: &mut B::Buf) -> Result<()> {
        let s = &self.spec;
        let (d, hd) = (s.hidden, s.head_dim);
        let eps = s.rms_eps as f32;
        let layer = &self.layers[l];
        let ls = layer.spec;
        let (qw, kw, f) = (ls.num_heads * hd, ls.num_kv_heads * hd, ls.intermediate);
        let dense = Layout::rows(d, 0);
        be.copy(x, dense, rows, d, &mut a.mid, dense)?;
        if qw > 0 {
            be.rms_norm(x, 0, rows, d, &layer.input_norm, eps, &mut a.n1)?;
            be.linear3(
                &a.n1,
                dense,
                rows,
                [&layer.q, &layer.k, &layer.v],
                [(&mut a.q, Layout::rows(qw, 0)), (&mut a.k, Layout::rows(kw, 0)), (&mut a.v, Layout::rows(kw, 0))],
            )?;
            let theta = s.rope_theta as f32;
            be.rope_qk(&mut a.q, 0, &mut a.k, 0, rows, ls.num_heads, ls.num_kv_heads, hd, 0, theta)?;
            let shape = self.attn_shape(l, rows);
            be.attention(
                &a.q,
                Layout::rows(qw, 0),
                &a.k,
                Layout::rows(kw, 0),
                &a.v,
                Layout::rows(kw, 0),
                shape,
                &mut a.attn,
            )?;
            be.linear(
                &a.attn,
                Layout::rows(qw, 0),
                rows,
                &layer.o,
                None,
                Activation::None,
                None,
                true,
                &mut a.mid,
                dense,
            )?;
        }
        be.copy(&a.mid, dense, rows, d, out, dense)?;
        if f > 0 {
            be.rms_norm(&a.mid, 0, rows, d, &layer.post_norm, eps, &mut a.n2)?;
            let fl = Layout::rows(f, 0);
            be.linear(&a.n2, dense, rows, &layer.gate, None, Activation::None, None, false, &mut a.gate, fl)?;
            be.linear(&a.n2, dense, rows, &layer.up, None, Activation::None, None, false, &mut a.up, fl)?;
            be.gate_up_silu(&a.n2, rows, &layer.gate, &layer.up, &mut a.h)?;
            be.linear(&a.h, fl, rows, &layer.down, None, Activation::None, None, true, out, dense)?;
        }
        Ok(())
    }

    fn attn_shape(&self, l: usize, rows: usize) -> AttentionShape {
        let ls = self.layers[l].spec;
        let hd = self.spec.head_dim;
        AttentionShape {
            q_rows: rows,
            kv_rows: rows,
            num_heads: ls.num_heads,
            num_kv_heads: ls.num_kv_heads,
            head_dim: hd,
            causal_offset: Some(0),
            scale: 1.0 / (hd as f32).sqrt(),
            kv_ready: 0,
        }
    }

    /// Final norm, logits and cross-entropy at the scored rows of the last layer's output `xf`; the
    /// loss summed over them, and the gradient of the batch-mean loss with respect to `xf`.
    fn head_backward(
        &self,
        be: &B,
        xf: &B::Buf,
        b: &GradSample,
        total: usize,
        tmp: &mut B::Buf,
    ) -> Result<(f64, B::Buf)> {
        let s = &self.spec;
        let (d, vocab, n) = (s.hidden, s.vocab, b.targets.len());
        let eps = s.rms_eps as f32;
        let mut dx = be.alloc(b.rows * d)?;
        if n == 0 {
            return Ok((0.0, dx));
        }
        let mut xs = be.alloc(n * d)?;
        be.copy(xf, Layout::rows(d, b.first), n, d, &mut xs, Layout::rows(d, 0))?;
        let mut y = be.alloc(n * d)?;
        be.rms_norm(&xs, 0, n, d, &self.final_norm, eps, &mut y)?;
        let mut logits = be.alloc(n * vocab)?;
        be.linear(
            &y,
            Layout::rows(d, 0),
            n,
            &self.lm_head,
            None,
            Activation::None,
            None,
            false,
            &mut logits,
            Layout::rows(vocab, 0),
        )?;
        let mut lg = be.read(&logits, 0, n * vocab)?;
        let mut loss = 0.0f64;
        for (row, &t) in lg.chunks_mut(vocab).zip(&b.targets) {
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) as f64;
            let sum: f64 = row.iter().map(|&v| (v as f64 - max).exp()).sum();
            let lse = max + sum.ln();
            loss += lse - row[t as usize] as f64;
            // d(mean loss)/d logit = (softmax − onehot) / total.
            for (j, v) in row.iter_mut().enumerate() {
                let p = (*v as f64 - lse).exp();
                *v = ((p - if j == t as usize { 1.0 } else { 0.0 }) / total as f64) as f32;
            }
        }
        be.write(&mut logits, 0, &lg)?;
        be.linear_backward(&logits, n, &self.lm_head, false, &mut y)?;
        // tmp = ∂/∂xs, then into the scored rows of dx.
        be.write(tmp, 0, &vec![0.0; n * d])?;
        be.rms_norm_backward(&xs, n, d, &self.final_norm, eps, &y, tmp)?;
        be.copy(tmp, Layout::rows(d, 0), n, d, &mut dx, Layout::rows(d, b.first))?;
        Ok((loss, dx))
    }

    /// Backward of layer `l` on one sample: `dres` holds the gradient at the layer's output and
    /// becomes the gradient at its input; the weight gradients are added into `lg`.
    #[allow(clippy::too_many_arguments)]
    fn layer_backward(
        &self,
        be: &B,
        l: usize,
        x: &B::Buf,
        rows: usize,
        a: &Acts<B>,
        g: &mut Grads<B>,
        lg: &mut LayerGrad<B>,
        dres: &mut B::Buf,
    ) -> Result<()> {
        let s = &self.spec;
        let (d, hd) = (s.hidden, s.head_dim);
        let eps = s.rms_eps as f32;
        let layer = &self.layers[l];
        let ls = layer.spec;
        let (qw, kw, f) = (ls.num_heads * hd, ls.num_kv_heads * hd, ls.intermediate);
        if f > 0 {
            be.weight_grad(dres, &a.h, rows, d, f, &mut lg.down)?;
            be.linear_backward(dres, rows, &layer.down, false, &mut g.dh)?;
            be.swiglu_backward(&a.gate, &a.up, &g.dh, rows * f, &mut g.da, &mut g.db)?;
            be.weight_grad(&g.da, &a.n2, rows, f, d, &mut lg.gate)?;
            be.weight_grad(&g.db, &a.n2, rows, f, d, &mut lg.up)?;
            be.linear_backward(&g.da, rows, &layer.gate, false, &mut g.dn)?;
            be.linear_backward(&g.db, rows, &layer.up, true, &mut g.dn)?;
            be.rms_norm_backward(&a.mid, rows, d, &layer.post_norm, eps, &g.dn, dres)?;
        }
        if qw > 0 {
            be.weight_grad(dres, &a.attn, rows, d, qw, &mut lg.o)?;
            be.linear_backward(dres, rows, &layer.o, false, &mut g.dattn)?;
            let shape = self.attn_shape(l, rows);
            be.attention_backward(&a.q, &a.k, &a.v, &a.attn, &g.dattn, shape, &mut g.dq, &mut g.dk, &mut g.dv)?;
            let theta = s.rope_theta as f32;
            be.rope_backward(&mut g.dq, rows, ls.num_heads, hd, 0, theta)?;
            be.rope_backward(&mut g.dk, rows, ls.num_kv_heads, hd, 0, theta)?;
            be.weight_grad(&g.dq, &a.n1, rows, qw, d, &mut lg.q)?;
            be.weight_grad(&g.dk, &a.n1, rows, kw, d, &mut lg.k)?;
            be.weight_grad(&g.dv, &a.n1, rows, kw, d, &mut lg.v)?;
            be.linear_backward(&g.dq, rows, &layer.q, false, &mut g.dn)?;
            be.linear_backward(&g.dk, rows, &layer.k, true, &mut g.dn)?;
            be.linear_backward(&g.dv, rows, &layer.v, true, &mut g.dn)?;
            be.rms_norm_backward(x, rows, d, &layer.input_norm, eps, &g.dn, dres)?;
        }
        Ok(())
    }

    fn layer_salience(&self, be: &B, l: usize, lg: &LayerGrad<B>) -> Result<LayerSalience> {
        let layer = &self.layers[l];
        let (heads, mlp) = (layer.spec.num_heads > 0, layer.spec.intermediate > 0);
        let sal = |on: bool, w: &B::Mat, g: &B::Buf| -> Result<Option<Salience>> {
            on.then(|| be.salience(w, g)).transpose()
        };
        Ok(LayerSalience {
            q: sal(heads, &layer.q, &lg.q)?,
            k: sal(heads, &layer.k, &lg.k)?,
            v: sal(heads, &layer.v, &lg.v)?,
            o: sal(heads, &layer.o, &lg.o)?,
            gate: sal(mlp, &layer.gate, &lg.gate)?,
            up: sal(mlp, &layer.up, &lg.up)?,
            down: sal(mlp, &layer.down, &lg.down)?,
        })
    }
}
