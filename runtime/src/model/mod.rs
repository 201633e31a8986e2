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
    /// From the action's start to the end of vision tower `i`. The towers overlap where the
    /// backend runs them on two streams, so these do not add up.
    Tower(usize),
    /// Every tower, from the action's start until the last one is done.
    Vision,
    /// The towers' features into one matrix, and the projector.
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
            Phase::Vision => "vision".into(),
            Phase::Projector => "projector".into(),
            Phase::Prefill => "prefill".into(),
            Phase::Decode(k) => format!("decode {k}"),
        }
    }
}

/// Device time of one phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseTime {
    pub phase: Phase,
    pub seconds: f64,
}

/// An action split into its phases by [`OpenVla::generate_phased`].
#[derive(Debug, Clone, PartialEq)]
pub struct PhasedAction {
    pub generation: Generation,
    pub phases: Vec<PhaseTime>,
    /// Device time from the action's first op to its last.
    pub device_seconds: f64,
    /// Wall time of the whole call (inputs uploaded, the action launched, the tokens read back).
    pub wall_seconds: f64,
    /// Host time of the call's parts: the pixel and id upload, the action's launch (a graph
    /// replay returns once queued; an eager action once its ops are), the tokens' read-back (which
    /// waits for the device).
    pub upload_seconds: f64,
    pub launch_seconds: f64,
    pub readback_seconds: f64,
}

/// Stamp slots of [`Workspace::stamps`]: the start, then the end of each phase.
const STAMP_START: usize = 0;
const STAMP_VISION: usize = 1;
const STAMP_PROJECTOR: usize = 2;
const STAMP_PREFILL: usize = 3;

/// Stamps `slot` of `ids` when stamping (see [`Backend::stamp`]).
fn stamp_if<B: Backend>(on: bool, be: &B, ids: &mut B::Ids, slot: usize) -> Result<()> {
    if on {
        be.stamp(ids, slot)
    } else {
        Ok(())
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
    /// An 8-bit image's bytes ([`Pixels::Rgb8`]), four to a word, and how the action normalises
    /// them into `pixels` (None: `pixels` was written directly).
    rgb: B::Ids,
    rgb_norm: Option<DeviceNorm>,
    towers: Vec<TowerScratch<B>>,
    features: B::Buf,
    proj_a: B::Buf,
    proj_b: B::Buf,
    ids: B::Ids,
    /// Phase stamps of [`OpenVla::generate_phased`] (two ids each): the start, vision, projector,
    /// prefill, then each decode step.
    stamps: B::Ids,
    /// The end of each tower, stamped on the stream that ran it.
    tower_stamps: Vec<B::Ids>,
    pub llm: LlmState<B>,
    max_text: usize,
    max_new: usize,
    /// Identifies this workspace's buffers in graph keys (a recorded graph holds their addresses).
    id: u64,
    /// Graph keys that already ran once eagerly (their scratch buffers are sized).
    warmed: Vec<u64>,
}

/// One camera image as an action takes it.
#[derive(Debug, Clone, Copy)]
pub enum Pixels<'a> {
    /// Each tower's normalised CHW planes, stacked ([`OpenVla::pixel_len`] values, as
    /// [`ResolvedPreprocess::apply`](crate::image::ResolvedPreprocess::apply) writes them).
    Values(&'a [f32]),
    /// The 8-bit RGB image already at the towers' (common) size, HWC, with each tower's
    /// normalisation: the device normalises it ([`Backend::normalize_rgb8`], the host's bits), so
    /// an eighth of two towers' values' bytes cross the bus and the host does no per-pixel work.
    Rgb8 { data: &'a [u8], mean: &'a [[f32; 3]], std: &'a [[f32; 3]] },
}

impl<'a> From<&'a [f32]> for Pixels<'a> {
    fn from(v: &'a [f32]) -> Self {
        Pixels::Values(v)
    }
}

impl<'a> From<&'a Vec<f32>> for Pixels<'a> {
    fn from(v: &'a Vec<f32>) -> Self {
        Pixels::Values(v)
    }
}

impl<'a> Pixels<'a> {
    /// An image at the preprocessor's size (see
    /// [`ResolvedPreprocess::resized`](crate::image::ResolvedPreprocess::resized)) with its
    /// normalisation.
    pub fn rgb8(img: &'a crate::image::RgbImage, pre: &'a crate::image::ResolvedPreprocess) -> Self {
        Pixels::Rgb8 { data: &img.data, mean: &pre.mean, std: &pre.std }
    }
}

/// The normalisation the device applies to the image in the workspace, for graph keys.
#[derive(Debug, Clone, PartialEq)]
struct DeviceNorm {
    mean: Vec<[f32; 3]>,
    std: Vec<[f32; 3]>,
}

impl DeviceNorm {
    /// A key for recorded graphs (the values are baked into the recorded launch).
    fn key(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for v in self.mean.iter().chain(&self.std).flatten() {
            h = (h ^ v.to_bits() as u64).wrapping_mul(0x0100_0000_01b3);
        }
        h | 1
    }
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

    /// Bytes of the 8-bit RGB image that [`Pixels::Rgb8`] takes: every tower's size, which must be
    /// one (None where the towers' sizes differ).
    pub fn rgb_len(&self) -> Option<usize> {
        let s = self.spec.towers.first()?.image_size;
        self.spec.towers.iter().all(|t| t.image_size == s).then_some(3 * s * s)
    }

    /// Plans the buffers for prompts of up to `max_text` token ids and `new_tokens` generated ones.
    pub fn workspace(&self, be: &B, max_text: usize, new_tokens: usize) -> Result<Workspace<B>> {
        let np = self.num_patches();
        let vision_dim = self.spec.projector.dims[0];
        let widest = self.spec.projector.dims.iter().copied().max().unwrap_or(0);
        Ok(Workspace {
            pixels: be.alloc(self.pixel_len())?,
            rgb: be.alloc_ids(self.rgb_len().unwrap_or(0).div_ceil(4))?,
            rgb_norm: None,
            towers: self.towers.iter().map(|t| t.scratch(be)).collect::<Result<Vec<_>>>()?,
            features: be.alloc(np * vision_dim)?,
            proj_a: be.alloc(np * widest)?,
            proj_b: be.alloc(np * widest)?,
            ids: be.alloc_ids(max_text + new_tokens)?,
            stamps: be.alloc_ids(2 * (STAMP_PREFILL + new_tokens))?,
            tower_stamps: self.towers.iter().map(|_| be.alloc_ids(2)).collect::<Result<Vec<_>>>()?,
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
        self.write_pixels(be, ws, Pixels::Values(pixels))?;
        self.image_embeddings_stamped(be, ws, false)
    }

    /// Checks and uploads one image into the workspace.
    fn write_pixels(&self, be: &B, ws: &mut Workspace<B>, pixels: Pixels<'_>) -> Result<()> {
        match pixels {
            Pixels::Values(v) => {
                if v.len() != self.pixel_len() {
                    return Err(Error::Input(format!(
                        "expected {} pixel values ({} towers × 3 × H × W), got {}",
                        self.pixel_len(),
                        self.towers.len(),
                        v.len()
                    )));
                }
                ws.rgb_norm = None;
                be.write(&mut ws.pixels, 0, v)
            }
            Pixels::Rgb8 { data, mean, std } => {
                let Some(len) = self.rgb_len() else {
                    return Err(Error::Input(
                        "an 8-bit image needs towers of one size; these differ (pass normalised pixel values)".into(),
                    ));
                };
                if data.len() != len {
                    return Err(Error::Input(format!(
                        "expected an 8-bit RGB image of {len} bytes (the towers' {} × {} × 3), got {}",
                        self.spec.towers[0].image_size,
                        self.spec.towers[0].image_size,
                        data.len()
                    )));
                }
                if mean.len() != self.towers.len() || std.len() != self.towers.len() {
                    return Err(Error::Input(format!(
                        "{} means and {} stds for {} towers",
                        mean.len(),
                        std.len(),
                        self.towers.len()
                    )));
                }
                // Kept across actions with the same normalisation: no allocation per frame.
                if ws.rgb_norm.as_ref().is_none_or(|n| (n.mean.as_slice(), n.std.as_slice()) != (mean, std)) {
                    ws.rgb_norm = Some(DeviceNorm { mean: mean.to_vec(), std: std.to_vec() });
                }
                be.write_bytes(&mut ws.rgb, data)
            }
        }
    }

    /// The towers and the projector over the pixels already in `ws.pixels`; with `stamped`, the
    /// end of each tower, of vision and of the projector are stamped.
    fn image_embeddings_stamped(&self, be: &B, ws: &mut Workspace<B>, stamped: bool) -> Result<bool> {
        if let Some(n) = &ws.rgb_norm {
            let s = self.spec.towers[0].image_size;
            be.normalize_rgb8(&ws.rgb, s * s, &n.mean, &n.std, &mut ws.pixels)?;
        }
        let vision_dim = self.spec.projector.dims[0];
        let pixels = &ws.pixels;
        if self.towers.len() > 1 {
            // The first tower alongside the others (the backend may overlap them), then the features.
            let (t0, rest) = self.towers.split_at(1);
            let (s0, srest) = ws.towers.split_at_mut(1);
            let (st0, strest) = ws.tower_stamps.split_at_mut(1);
            be.fork_join(
                &mut |be| {
                    t0[0].forward_hidden(be, pixels, 0, &mut s0[0])?;
                    stamp_if(stamped, be, &mut st0[0], 0)
                },
                &mut |be| {
                    rest.iter().zip(srest.iter_mut()).zip(strest.iter_mut()).enumerate().try_for_each(
                        |(i, ((t, s), st))| {
                            t.forward_hidden(be, pixels, 3 * (i + 1), s)?;
                            stamp_if(stamped, be, st, 0)
                        },
                    )
                },
            )?;
        } else {
            for (t, (s, st)) in self.towers.iter().zip(ws.towers.iter_mut().zip(ws.tower_stamps.iter_mut())) {
                t.forward_hidden(be, pixels, 0, s)?;
                stamp_if(stamped, be, st, 0)?;
            }
        }
        stamp_if(stamped, be, &mut ws.stamps, STAMP_VISION)?;
        let mut col = 0;
        for (t, s) in self.towers.iter().zip(ws.towers.iter_mut()) {
            t.write_features(be, s, &mut ws.features, col, vision_dim)?;
            col += t.cfg.embed_dim;
        }
        let in_a = self.projector.forward(be, &ws.features, self.num_patches(), &mut ws.proj_a, &mut ws.proj_b)?;
        stamp_if(stamped, be, &mut ws.stamps, STAMP_PROJECTOR)?;
        Ok(in_a)
    }

    /// Greedy generation of `n` tokens for one image and one tokenized prompt (`ids[0]` is BOS; the
    /// image embeddings go right after it). With `keep_hidden`, the final-norm hidden state of every
    /// deciding position is read back too (tests and pruning tools); otherwise only the tokens are.
    pub fn generate<'p>(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        pixels: impl Into<Pixels<'p>>,
        ids: &[u32],
        n: usize,
        keep_hidden: bool,
    ) -> Result<Generation> {
        self.check_request(ws, ids, n)?;
        // Host inputs first: a recorded graph reads them from the workspace.
        self.write_pixels(be, ws, pixels.into())?;
        be.write_ids(&mut ws.ids, 0, ids)?;
        let base = ids.len();
        let t = base + self.num_patches();
        let mut hidden = Vec::new();
        if keep_hidden || n == 1 {
            self.action(be, ws, base, n, keep_hidden.then_some(&mut hidden), false)?;
        } else {
            self.recorded_action(be, ws, base, n, false)?;
        }
        let tokens = be.read_ids(&ws.ids, base, n)?;
        Ok(Generation { tokens, hidden, seq_len: t })
    }

    /// The whole action (towers, projector, prefill, decode steps) from the inputs in the
    /// workspace. It needs nothing more from the host, so where the backend can, it is recorded
    /// once per (workspace, prompt length, tokens, stamped) as a graph and replayed. The first call
    /// of a key runs eagerly so every scratch buffer reaches its size before a recording (which
    /// must not allocate).
    fn recorded_action(&self, be: &B, ws: &mut Workspace<B>, base: usize, n: usize, stamped: bool) -> Result<()> {
        let t = base + self.num_patches();
        let norm = ws.rgb_norm.as_ref().map_or(0, DeviceNorm::key);
        let key = (ws.id << 32) ^ ((t as u64) << 8) ^ n as u64 ^ ((stamped as u64) << 63) ^ norm.rotate_left(20);
        if be.graph_replay(key)? {
            return Ok(());
        }
        if ws.warmed.contains(&key) && be.graph_begin(key)? {
            let recorded = self.action(be, ws, base, n, None, stamped);
            let ended = be.graph_end(key);
            recorded?;
            ended?;
            if !be.graph_replay(key)? {
                return Err(Error::Backend { backend: be.name(), msg: "recorded action graph is missing".into() });
            }
            return Ok(());
        }
        self.action(be, ws, base, n, None, stamped)?;
        if !ws.warmed.contains(&key) {
            ws.warmed.push(key);
        }
        Ok(())
    }

    /// One action from the inputs already in the workspace: image embeddings, prefill, the first
    /// token and the decode steps, all on the device; with `hidden`, each deciding position's
    /// final-norm hidden state is read back too; with `stamped`, every phase boundary is stamped
    /// into `ws.stamps`.
    fn action(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        base: usize,
        n: usize,
        mut hidden: Option<&mut Vec<f32>>,
        stamped: bool,
    ) -> Result<()> {
        stamp_if(stamped, be, &mut ws.stamps, STAMP_START)?;
        let in_a = self.image_embeddings_stamped(be, ws, stamped)?;
        let t = self.prefill(be, ws, base, in_a)?;
        if let Some(h) = hidden.as_deref_mut() {
            h.extend(be.read(&ws.llm.y, 0, self.spec.llm.hidden)?);
        }
        be.argmax(&ws.llm.logits, self.spec.llm.vocab, &mut ws.ids, base)?;
        stamp_if(stamped, be, &mut ws.stamps, STAMP_PREFILL)?;
        let d = self.spec.llm.hidden;
        let st = &mut ws.llm;
        for k in 1..n {
            // The token chosen at step k-1 is embedded on the device (no host round trip).
            be.embed(&self.llm.embed, &ws.ids, base + k - 1, 1, &mut st.h, 0)?;
            self.llm.forward(be, st, 1, t + k - 1)?;
            if let Some(h) = hidden.as_deref_mut() {
                h.extend(be.read(&st.y, 0, d)?);
            }
            be.argmax(&st.logits, self.spec.llm.vocab, &mut ws.ids, base + k)?;
            stamp_if(stamped, be, &mut ws.stamps, STAMP_PREFILL + k)?;
        }
        Ok(())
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

    /// [`generate`](Self::generate) split into its phases: the same action, recorded and replayed
    /// the same way, with the device's clock stamped ([`Backend::stamp`]) at its start and after
    /// each tower (on the tower's stream), all of vision, the projector, the prefill with its first
    /// token and each decode step. The stamps are single-thread launches between phases, so the
    /// phases add up to what the action takes on the device; the wall time adds the input upload,
    /// the launch and the token read-back.
    pub fn generate_phased<'p>(
        &self,
        be: &B,
        ws: &mut Workspace<B>,
        pixels: impl Into<Pixels<'p>>,
        ids: &[u32],
        n: usize,
    ) -> Result<PhasedAction> {
        self.check_request(ws, ids, n)?;
        let t0 = std::time::Instant::now();
        self.write_pixels(be, ws, pixels.into())?;
        be.write_ids(&mut ws.ids, 0, ids)?;
        let t1 = std::time::Instant::now();
        let base = ids.len();
        self.recorded_action(be, ws, base, n, true)?;
        let t2 = std::time::Instant::now();
        let tokens = be.read_ids(&ws.ids, base, n)?;
        let t3 = std::time::Instant::now();
        let wall_seconds = (t3 - t0).as_secs_f64();
        let clock = |v: Vec<u32>| -> Vec<u64> { v.chunks(2).map(|c| c[0] as u64 | (c[1] as u64) << 32).collect() };
        let at = clock(be.read_ids(&ws.stamps, 0, 2 * (STAMP_PREFILL + n))?);
        let mut phases = Vec::with_capacity(self.towers.len() + 2 + n);
        let span = |a: u64, b: u64| b.saturating_sub(a) as f64 * 1e-9;
        for (i, st) in ws.tower_stamps.iter().enumerate() {
            let end = clock(be.read_ids(st, 0, 2)?)[0];
            phases.push(PhaseTime { phase: Phase::Tower(i), seconds: span(at[STAMP_START], end) });
        }
        let bounds =
            [(Phase::Vision, STAMP_VISION), (Phase::Projector, STAMP_PROJECTOR), (Phase::Prefill, STAMP_PREFILL)];
        for (phase, slot) in bounds.into_iter().chain((1..n).map(|k| (Phase::Decode(k), STAMP_PREFILL + k))) {
            phases.push(PhaseTime { phase, seconds: span(at[slot - 1], at[slot]) });
        }
        let device_seconds = span(at[STAMP_START], at[STAMP_PREFILL + n - 1]);
        Ok(PhasedAction {
            generation: Generation { tokens, hidden: Vec::new(), seq_len: base + self.num_patches() },
            phases,
            device_seconds,
            wall_seconds,
            upload_seconds: (t1 - t0).as_secs_f64(),
            launch_seconds: (t2 - t1).as_secs_f64(),
            readback_seconds: (t3 - t2).as_secs_f64(),
        })
    }
}
