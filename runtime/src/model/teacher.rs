//! Teacher-forced passes for the pruning tools: the whole sequence (prompt plus the ground-truth
//! action tokens) in one prefill, with any decoder layers skipped, reading back the final hidden
//! states and logits at chosen positions and, optionally, each layer's input/output similarity.

use super::{OpenVla, Workspace};
use crate::backend::{Backend, Layout};
use crate::error::{Error, Result};

/// What a teacher-forced pass returns.
#[derive(Debug, Clone, Default)]
pub struct TeacherOutput {
    /// Length of the multimodal sequence that was run.
    pub seq_len: usize,
    /// Final-norm hidden state at each requested position (`positions × hidden`).
    pub hidden: Vec<f32>,
    /// Logits at each requested position (`positions × vocab`).
    pub logits: Vec<f32>,
    /// Per decoder layer, the mean over positions of cos(input row, output row); empty unless asked.
    pub layer_cosine: Vec<f64>,
}

/// Which decoder positions to read, in sequence coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Positions {
    /// The positions whose logits predict the `n` tokens after the prompt (DLP's `action` choice).
    Action(usize),
    /// Only the last prompt position (what inference reads first).
    Last,
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (*x as f64, *y as f64);
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    if aa == 0.0 || bb == 0.0 {
        return if aa == bb { 1.0 } else { 0.0 };
    }
    ab / (aa.sqrt() * bb.sqrt())
}

impl<B: Backend> OpenVla<B> {
    /// Writes the decoder input `[BOS, image, prompt[1..], targets[..n-1]]` into the residual stream
    /// and returns its length.
    fn assemble(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        pixels: &[f32],
        prompt: &[u32],
        targets: &[u32],
    ) -> Result<usize> {
        if prompt.is_empty() || prompt.len() > ws.max_text {
            return Err(Error::Input(format!("prompt of {} tokens (1..={} allowed)", prompt.len(), ws.max_text)));
        }
        if targets.len() > ws.max_new {
            return Err(Error::Input(format!("{} target tokens, more than the {} planned", targets.len(), ws.max_new)));
        }
        let d = self.spec.llm.hidden;
        let np = self.num_patches();
        let in_a = self.image_embeddings(be, ws, pixels)?;
        let fed: Vec<u32> =
            prompt.iter().chain(targets.iter().take(targets.len().saturating_sub(1))).copied().collect();
        be.write_ids(&mut ws.ids, 0, &fed)?;
        let st = &mut ws.llm;
        be.embed(&self.llm.embed, &ws.ids, 0, 1, &mut st.h, 0)?;
        let z = if in_a { &ws.proj_a } else { &ws.proj_b };
        be.copy(z, Layout::rows(d, 0), np, d, &mut st.h, Layout::rows(d, 1))?;
        be.embed(&self.llm.embed, &ws.ids, 1, fed.len() - 1, &mut st.h, 1 + np)?;
        Ok(np + fed.len())
    }

    /// The decoder input rows (`T × hidden`) of a teacher-forced pass, for tools that run their own
    /// decoder (the gradient pass of width pruning).
    pub fn decoder_input(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        pixels: &[f32],
        prompt: &[u32],
        targets: &[u32],
    ) -> Result<Vec<f32>> {
        let t = self.assemble(be, ws, pixels, prompt, targets)?;
        be.read(&ws.llm.h, 0, t * self.spec.llm.hidden)
    }

    /// The sequence rows that `positions` reads for a prompt of `prompt_len` ids and `n_targets`
    /// teacher-forcing targets.
    pub fn position_rows(&self, prompt_len: usize, n_targets: usize, positions: Positions) -> Result<Vec<usize>> {
        let np = self.num_patches();
        Ok(match positions {
            Positions::Action(n) => {
                if n == 0 || n > n_targets.max(1) {
                    return Err(Error::Input(format!("{n} action positions need at least {n} targets")));
                }
                (0..n).map(|k| np + prompt_len - 1 + k).collect()
            }
            Positions::Last => vec![np + prompt_len - 1],
        })
    }

    /// The suffix of a teacher-forced pass: `h` (`t × hidden`, the residual stream entering decoder
    /// layer `first`, e.g. cached from an earlier pass) is written to the residual stream, layers
    /// `first..` run, and the final-norm hidden states of `rows` are returned (`rows × hidden`, no
    /// logits). With `first = 0` and `h` = [`decoder_input`](Self::decoder_input) this is exactly
    /// the hidden-state part of [`teacher_forced`](Self::teacher_forced).
    pub fn teacher_suffix(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        h: &[f32],
        t: usize,
        first: usize,
        rows: &[usize],
    ) -> Result<Vec<f32>> {
        let d = self.spec.llm.hidden;
        self.run_layers(be, ws, h, t, first..self.llm.layers.len(), &mut |_, _| Ok(()))?;
        let st = &mut ws.llm;
        let mut out = Vec::with_capacity(rows.len() * d);
        for &r in rows {
            if r >= t {
                return Err(Error::Input(format!("row {r} of a {t}-row sequence")));
            }
            self.llm.final_norm(be, st, r)?;
            out.extend(be.read(&st.y, 0, d)?);
        }
        Ok(out)
    }

    /// Writes `h` (`t × hidden`) to the residual stream and runs the decoder layers `layers` on it;
    /// `after(i, ws)` is called after layer `i` (e.g. to read the stream entering layer `i + 1`).
    pub fn run_layers(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        h: &[f32],
        t: usize,
        layers: std::ops::Range<usize>,
        after: &mut dyn FnMut(usize, &mut Workspace<B>) -> Result<()>,
    ) -> Result<()> {
        let d = self.spec.llm.hidden;
        if h.len() != t * d || t == 0 || t > ws.llm.max_seq {
            return Err(Error::Input(format!(
                "residual stream of {} values for {t} rows × {d} (at most {} rows planned)",
                h.len(),
                ws.llm.max_seq
            )));
        }
        if layers.end > self.llm.layers.len() {
            return Err(Error::Input(format!("layers {layers:?} of a {}-layer decoder", self.llm.layers.len())));
        }
        be.write(&mut ws.llm.h, 0, h)?;
        for i in layers {
            self.llm.layer_forward(be, &mut ws.llm, i, t, 0)?;
            after(i, ws)?;
        }
        Ok(())
    }

    /// Runs `[BOS, image, prompt[1..], targets[..n-1]]` through the decoder in one pass. `skip[i]`
    /// skips decoder layer `i` (residual only); `None` runs every layer.
    #[allow(clippy::too_many_arguments)]
    pub fn teacher_forced(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        pixels: &[f32],
        prompt: &[u32],
        targets: &[u32],
        positions: Positions,
        skip: Option<&[bool]>,
        layer_cosine: bool,
    ) -> Result<TeacherOutput> {
        let n_layers = self.llm.layers.len();
        if skip.is_some_and(|s| s.len() != n_layers) {
            return Err(Error::Input(format!("skip mask must have {n_layers} entries")));
        }
        let d = self.spec.llm.hidden;
        let t = self.assemble(be, ws, pixels, prompt, targets)?;
        let st = &mut ws.llm;
        let mut cos = Vec::new();
        for i in 0..n_layers {
            if skip.is_some_and(|s| s[i]) {
                if layer_cosine {
                    cos.push(1.0);
                }
                continue;
            }
            let before = if layer_cosine { be.read(&st.h, 0, t * d)? } else { Vec::new() };
            self.llm.layer_forward(be, st, i, t, 0)?;
            if layer_cosine {
                let after = be.read(&st.h, 0, t * d)?;
                let mean = (0..t).map(|r| cosine(&before[r * d..(r + 1) * d], &after[r * d..(r + 1) * d])).sum::<f64>()
                    / t as f64;
                cos.push(mean);
            }
        }
        let rows = self.position_rows(prompt.len(), targets.len(), positions)?;
        let vocab = self.spec.llm.vocab;
        let mut out = TeacherOutput { seq_len: t, layer_cosine: cos, ..Default::default() };
        for r in rows {
            self.llm.head(be, st, r)?;
            out.hidden.extend(be.read(&st.y, 0, d)?);
            out.logits.extend(be.read(&st.logits, 0, vocab)?);
        }
        Ok(out)
    }
}
