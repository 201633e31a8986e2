//! The OpenVLA model, written once against [`Backend`]: vision towers, projector, LLaMA decoder and
//! greedy decoding of the action tokens.

pub mod backward;
pub mod llama;
pub mod projector;
pub mod teacher;
pub mod vision;
pub mod weights;

use crate::backend::{Backend, Layout};
use crate::checkpoint::Checkpoint;
use crate::config::ModelSpec;
use crate::error::{Error, Result};
use crate::schema::tower_prefix;

pub use llama::{Llama, LlmState};
pub use projector::Projector;
pub use vision::{Tower, TowerScratch};
pub use weights::{Synthetic, Weights};

/// A phase of one generation, as [`OpenVla::generate_phased`] observes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Phase {
    /// Vision tower `i` (tower 0 includes the upload of the pixels).
    Tower(usize),
    Projector,
    /// Embedding, assembly of `[BOS, patches, prompt]`, all decoder layers, the first token.
    Prefill,
    /// Decode step `k` (1-based): one position through every layer, the next token.
    Decode(usize),
}

impl Phase {
    pub fn label(&self) -> String {
        match self {
            Phase::Tower(i) => format!("tower {i}"),
            Phase::Projector => "projector".into(),
            Phase::Prefill => "prefill".into(),
            Phase::Decode(k) => format!("decode {k}"),
        }
    }
}

/// Wall time of one phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseTime {
    pub phase: Phase,
    pub seconds: f64,
}

/// Marks phase boundaries: waits for the device ([`Backend::synchronize`]) and records the time
/// since the previous mark.
struct PhaseClock {
    last: std::time::Instant,
    times: Vec<PhaseTime>,
}

impl PhaseClock {
    fn start<B: Backend>(be: &B) -> Result<Self> {
        be.synchronize()?;
        Ok(PhaseClock { last: std::time::Instant::now(), times: Vec::new() })
    }
    fn mark<B: Backend>(&mut self, be: &B, phase: Phase) -> Result<()> {
        be.synchronize()?;
        let now = std::time::Instant::now();
        self.times.push(PhaseTime { phase, seconds: (now - self.last).as_secs_f64() });
        self.last = now;
        Ok(())
    }
}

/// Marks `phase` when a clock is running.
fn mark<B: Backend>(clock: &mut Option<&mut PhaseClock>, be: &B, phase: Phase) -> Result<()> {
    match clock {
        Some(c) => c.mark(be, phase),
        None => Ok(()),
    }
}

/// The result of one greedy generation.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    pub tokens: Vec<u32>,
    /// Final-norm hidden state at each position whose logits chose a token (`tokens.len() × hidden`).
    pub hidden: Vec<f32>,
    /// Length of the multimodal prefill sequence.
    pub seq_len: usize,
}

/// Every buffer of one forward pass, planned at load.
pub struct Workspace<B: Backend> {
    pixels: B::Buf,
    towers: Vec<TowerScratch<B>>,
    features: B::Buf,
    proj_a: B::Buf,
    proj_b: B::Buf,
    ids: B::Ids,
    pub llm: LlmState<B>,
    max_text: usize,
    max_new: usize,
    /// Identifies this workspace's buffers in graph keys (a recorded graph holds their addresses).
    id: u64,
    /// Graph keys that already ran once eagerly (their scratch buffers are sized).
    warmed: Vec<u64>,
}

static NEXT_WORKSPACE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

pub struct OpenVla<B: Backend> {
    pub spec: ModelSpec,
    pub towers: Vec<Tower<B>>,
    pub projector: Projector<B>,
    pub llm: Llama<B>,
}

impl<B: Backend> OpenVla<B> {
    /// Builds the model from a validated checkpoint.
    pub fn load(be: &B, ck: &Checkpoint, spec: &ModelSpec) -> Result<Self> {
        Self::load_from(be, ck, spec)
    }

    /// Builds the model from any weight source (a checkpoint, or [`Synthetic`] random weights of
    /// the exact shapes of `spec`).
    pub fn load_from<W: Weights + ?Sized>(be: &B, w: &W, spec: &ModelSpec) -> Result<Self> {
        let towers = spec
            .towers
            .iter()
            .enumerate()
            .map(|(i, t)| Tower::load(be, w, t, tower_prefix(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(OpenVla {
            spec: spec.clone(),
            towers,
            projector: Projector::load(be, w, &spec.projector)?,
            llm: Llama::load(be, w, &spec.llm)?,
        })
    }

    pub fn num_patches(&self) -> usize {
        self.spec.towers[0].num_patches()
    }

    /// Number of pixel values one image needs (3 channels per tower, CHW).
    pub fn pixel_len(&self) -> usize {
        self.spec.towers.iter().map(|t| 3 * t.image_size * t.image_size).sum()
    }

    /// Plans the buffers for prompts of up to `max_text` token ids and `new_tokens` generated ones.
    pub fn workspace(&self, be: &B, max_text: usize, new_tokens: usize) -> Result<Workspace<B>> {
        let np = self.num_patches();
        let vision_dim = self.spec.projector.dims[0];
        let widest = self.spec.projector.dims.iter().copied().max().unwrap_or(0);
        Ok(Workspace {
            pixels: be.alloc(self.pixel_len())?,
            towers: self.towers.iter().map(|t| t.scratch(be)).collect::<Result<Vec<_>>>()?,
            features: be.alloc(np * vision_dim)?,
            proj_a: be.alloc(np * widest)?,
            proj_b: be.alloc(np * widest)?,
            ids: be.alloc_ids(max_text + new_tokens)?,
            llm: self.llm.state(be, np + max_text + new_tokens)?,
            max_text,
            max_new: new_tokens,
            id: NEXT_WORKSPACE.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            warmed: Vec::new(),
        })
    }

    /// The image half: pixels (CHW per tower, stacked) → one embedding per patch, left in `ws.proj_a`
    /// or `ws.proj_b` (the returned flag says which: true = `proj_a`).
    fn image_embeddings(&self, be: &B, ws: &mut Workspace<B>, pixels: &[f32]) -> Result<bool> {
        self.write_pixels(be, ws, pixels)?;
        self.image_embeddings_observed(be, ws, None)
    }

    /// Checks and uploads one image's pixel values into the workspace.
    fn write_pixels(&self, be: &B, ws: &mut Workspace<B>, pixels: &[f32]) -> Result<()> {
        if pixels.len() != self.pixel_len() {
            return Err(Error::Input(format!(
                "expected {} pixel values ({} towers × 3 × H × W), got {}",
                self.pixel_len(),
                self.towers.len(),
                pixels.len()
            )));
        }
        be.write(&mut ws.pixels, 0, pixels)
    }

    /// The towers and the projector over the pixels already in `ws.pixels`.
    fn image_embeddings_observed(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        mut clock: Option<&mut PhaseClock>,
    ) -> Result<bool> {
        let vision_dim = self.spec.projector.dims[0];
        let overlap = clock.is_none() && self.towers.len() > 1;
        if overlap {
            // The first tower alongside the others (the backend may overlap them), then the features.
            let (t0, rest) = self.towers.split_at(1);
            let (s0, srest) = ws.towers.split_at_mut(1);
            let pixels = &ws.pixels;
            be.fork_join(&mut |be| t0[0].forward_hidden(be, pixels, 0, &mut s0[0]), &mut |be| {
                rest.iter()
                    .zip(srest.iter_mut())
                    .enumerate()
                    .try_for_each(|(i, (t, s))| t.forward_hidden(be, pixels, 3 * (i + 1), s))
            })?;
        }
        let mut col = 0;
        for (i, (t, s)) in self.towers.iter().zip(ws.towers.iter_mut()).enumerate() {
            if !overlap {
                t.forward_hidden(be, &ws.pixels, 3 * i, s)?;
            }
            t.write_features(be, s, &mut ws.features, col, vision_dim)?;
            col += t.cfg.embed_dim;
            mark(&mut clock, be, Phase::Tower(i))?;
        }
        let in_a = self.projector.forward(be, &ws.features, self.num_patches(), &mut ws.proj_a, &mut ws.proj_b)?;
        mark(&mut clock, be, Phase::Projector)?;
        Ok(in_a)
    }

    /// Greedy generation of `n` tokens for one image and one tokenized prompt (`ids[0]` is BOS; the
    /// image embeddings go right after it). With `keep_hidden`, the final-norm hidden state of every
    /// deciding position is read back too (tests and pruning tools); otherwise only the tokens are.
    pub fn generate(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        pixels: &[f32],
        ids: &[u32],
        n: usize,
        keep_hidden: bool,
    ) -> Result<Generation> {
        self.check_request(ws, ids, n)?;
        // Host inputs first: a recorded graph reads them from the workspace.
        self.write_pixels(be, ws, pixels)?;
        be.write_ids(&mut ws.ids, 0, ids)?;
        let base = ids.len();
        let t = base + self.num_patches();
        let mut hidden = Vec::new();
        if keep_hidden || n == 1 {
            self.action(be, ws, base, n, keep_hidden.then_some(&mut hidden))?;
        } else {
            // The whole action (towers, projector, prefill, decode steps) needs nothing more from
            // the host: where the backend can, it is recorded once per (workspace, prompt length,
            // tokens) as a graph and replayed. The first call of a key runs eagerly so every scratch
            // buffer reaches its size before a recording (which must not allocate).
            let key = (ws.id << 32) ^ ((t as u64) << 8) ^ n as u64;
            if !be.graph_replay(key)? {
                if ws.warmed.contains(&key) && be.graph_begin(key)? {
                    let recorded = self.action(be, ws, base, n, None);
                    let ended = be.graph_end(key);
                    recorded?;
                    ended?;
                    if !be.graph_replay(key)? {
                        return Err(Error::Backend {
                            backend: be.name(),
                            msg: "recorded action graph is missing".into(),
                        });
                    }
                } else {
                    self.action(be, ws, base, n, None)?;
                    if !ws.warmed.contains(&key) {
                        ws.warmed.push(key);
                    }
                }
            }
        }
        let tokens = be.read_ids(&ws.ids, base, n)?;
        Ok(Generation { tokens, hidden, seq_len: t })
    }

    /// One action from the inputs already in the workspace: image embeddings, prefill, the first
    /// token and the decode steps, all on the device; with `hidden`, each deciding position's
    /// final-norm hidden state is read back too.
    fn action(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        base: usize,
        n: usize,
        mut hidden: Option<&mut Vec<f32>>,
    ) -> Result<()> {
        let in_a = self.image_embeddings_observed(be, ws, None)?;
        let t = self.prefill(be, ws, base, in_a)?;
        if let Some(h) = hidden.as_deref_mut() {
            h.extend(be.read(&ws.llm.y, 0, self.spec.llm.hidden)?);
        }
        be.argmax(&ws.llm.logits, self.spec.llm.vocab, &mut ws.ids, base)?;
        self.decode_steps(be, ws, base, t, n, hidden)
    }

    /// Checks a generation request against the workspace's plan.
    fn check_request(&self, ws: &Workspace<B>, ids: &[u32], n: usize) -> Result<()> {
        if ids.is_empty() {
            return Err(Error::Input("empty prompt: at least the BOS token is needed".into()));
        }
        if ids.len() > ws.max_text {
            return Err(Error::Input(format!(
                "prompt has {} tokens, more than the {} this policy was planned for",
                ids.len(),
                ws.max_text
            )));
        }
        if n == 0 || n > ws.max_new {
            return Err(Error::Input(format!("cannot generate {n} tokens (planned for 1..={})", ws.max_new)));
        }
        Ok(())
    }

    /// Writes `[BOS, image patches, rest of the prompt]` into the residual stream and runs every
    /// decoder layer on it (logits of the last position in `ws.llm.logits`). Returns its length.
    fn prefill(&self, be: &B, ws: &mut Workspace<B>, n_ids: usize, in_a: bool) -> Result<usize> {
        let d = self.spec.llm.hidden;
        let np = self.num_patches();
        let t = n_ids + np;
        let st = &mut ws.llm;
        be.embed(&self.llm.embed, &ws.ids, 0, 1, &mut st.h, 0)?;
        let z = if in_a { &ws.proj_a } else { &ws.proj_b };
        be.copy(z, Layout::rows(d, 0), np, d, &mut st.h, Layout::rows(d, 1))?;
        be.embed(&self.llm.embed, &ws.ids, 1, n_ids - 1, &mut st.h, 1 + np)?;
        self.llm.forward(be, st, t, 0)?;
        Ok(t)
    }

    /// [`generate`](Self::generate) with its phases observed: the backend is synchronized
    /// ([`Backend::synchronize`]) at every phase boundary (each vision tower, the projector, the
    /// prefill with its first token, each decode step) and the wall time of each phase is returned.
    /// The decode steps run eagerly, one at a time (no graph replay), so the sum of the phases is
    /// an upper bound of what `generate` takes; time `generate` itself for the headline figure.
    pub fn generate_phased(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        pixels: &[f32],
        ids: &[u32],
        n: usize,
    ) -> Result<(Generation, Vec<PhaseTime>)> {
        self.check_request(ws, ids, n)?;
        self.write_pixels(be, ws, pixels)?;
        be.write_ids(&mut ws.ids, 0, ids)?;
        let mut clock = PhaseClock::start(be)?;
        let in_a = self.image_embeddings_observed(be, ws, Some(&mut clock))?;
        let t = self.prefill(be, ws, ids.len(), in_a)?;
        let base = ids.len();
        be.argmax(&ws.llm.logits, self.spec.llm.vocab, &mut ws.ids, base)?;
        clock.mark(be, Phase::Prefill)?;
        self.decode_steps_observed(be, ws, base, t, n, None, Some(&mut clock))?;
        let tokens = be.read_ids(&ws.ids, base, n)?;
        Ok((Generation { tokens, hidden: Vec::new(), seq_len: t }, clock.times))
    }

    /// Decode steps 1..n after a prefill of `t` positions: the token chosen at step k-1 is embedded
    /// on the device (no host round trip), so the steps can be recorded as one graph.
    fn decode_steps(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        base: usize,
        t: usize,
        n: usize,
        hidden: Option<&mut Vec<f32>>,
    ) -> Result<()> {
        self.decode_steps_observed(be, ws, base, t, n, hidden, None)
    }

    #[allow(clippy::too_many_arguments)]
    fn decode_steps_observed(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        base: usize,
        t: usize,
        n: usize,
        mut hidden: Option<&mut Vec<f32>>,
        mut clock: Option<&mut PhaseClock>,
    ) -> Result<()> {
        let d = self.spec.llm.hidden;
        let st = &mut ws.llm;
        for k in 1..n {
            be.embed(&self.llm.embed, &ws.ids, base + k - 1, 1, &mut st.h, 0)?;
            self.llm.forward(be, st, 1, t + k - 1)?;
            if let Some(h) = hidden.as_deref_mut() {
                h.extend(be.read(&st.y, 0, d)?);
            }
            be.argmax(&st.logits, self.spec.llm.vocab, &mut ws.ids, base + k)?;
            mark(&mut clock, be, Phase::Decode(k))?;
        }
        Ok(())
    }
}
