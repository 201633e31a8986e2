//! Teacher-forced evaluation of a model on calibration / held-out frames (any backend): the final
//! hidden states at the action positions (DLP's h_L, spec §2.6) and the offline demonstration proxy
//! of §5.3 (token accuracy and L1 error of the de-tokenised argmax actions in the normalised space,
//! arm dims 0–5 and the gripper dim separately), all under teacher forcing with the ground-truth tokens.

use std::path::Path;

use serde::Serialize;
use vla_runtime::action::ActionDecoder;
use vla_runtime::backend::cpu::Cpu;
use vla_runtime::backend::Backend;
use vla_runtime::image::{libero_eval_transform, pixel_values, PreprocessorConfig, RgbImage};
use vla_runtime::model::teacher::{Positions, TeacherOutput};
use vla_runtime::model::{OpenVla, Workspace};
use vla_runtime::policy::open_checkpoint;
use vla_runtime::prompt::PromptTokenizer;
use vla_runtime::Device;

use crate::error::{Error, Result};
use crate::prune::calib::{ActionTokenizer, CalibSet, Frame};

/// One frame, ready for the model.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub pixels: Vec<f32>,
    pub prompt: Vec<u32>,
    /// Ground-truth action tokens (teacher-forcing targets).
    pub targets: Vec<u32>,
    /// Ground-truth action, normalised and clipped to [−1, 1].
    pub norm: Vec<f64>,
    pub task: String,
}

/// Prepares frames with the tokenizer / preprocessor of the model directory `dir`.
pub fn prepare(dir: &Path, calib: &CalibSet, frames: &[Frame]) -> Result<Vec<Prepared>> {
    let (cfg, spec, _) = open_checkpoint(dir)?;
    let tok = PromptTokenizer::load(dir)?;
    let pre = PreprocessorConfig::load(dir)?;
    let at = ActionTokenizer::new(&cfg, calib.unnorm_key.as_deref(), spec.n_action_bins, spec.base_vocab)?;
    frames
        .iter()
        .map(|f| {
            if f.action.len() != at.dim() {
                return Err(Error::Usage(format!(
                    "frame {}: {}-D action, the model has {}",
                    f.id,
                    f.action.len(),
                    at.dim()
                )));
            }
            let img = RgbImage::open(&f.image)?;
            let img = if calib.libero_image { libero_eval_transform(&img)? } else { img };
            Ok(Prepared {
                pixels: pixel_values(&img, &pre)?,
                prompt: tok.prompt_ids(&f.instruction)?,
                targets: at.tokens(&f.action),
                norm: at.normalize(&f.action),
                task: f.task.clone(),
            })
        })
        .collect()
}

/// Proxy metrics of one or several frames.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Metrics {
    /// Fraction of action tokens whose argmax over the full vocabulary equals the ground truth.
    pub acc: f64,
    /// Mean |predicted − ground truth| of dims 0–5, normalised space.
    pub l1_arm: f64,
    /// |predicted − ground truth| of the gripper dim, normalised space.
    pub l1_gripper: f64,
}

impl Metrics {
    /// The TALP proxy degradation score (lower is better): L1 arm + L1 gripper.
    pub fn l1(&self) -> f64 {
        self.l1_arm + self.l1_gripper
    }

    pub fn mean(ms: &[Metrics]) -> Metrics {
        let n = ms.len().max(1) as f64;
        Metrics {
            acc: ms.iter().map(|m| m.acc).sum::<f64>() / n,
            l1_arm: ms.iter().map(|m| m.l1_arm).sum::<f64>() / n,
            l1_gripper: ms.iter().map(|m| m.l1_gripper).sum::<f64>() / n,
        }
    }
}

/// Cosine of two vectors in f64 (1 when both are zero).
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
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

/// A model loaded on a backend (the CPU by default) and its workspace.
pub struct Evaluator<B: Backend = Cpu> {
    be: B,
    pub model: OpenVla<B>,
    ws: Workspace<B>,
    decoder: ActionDecoder,
    pub positions: Positions,
}

/// What the depth stages need of an [`Evaluator`], whatever its backend.
pub trait FrameEval {
    fn num_layers(&self) -> usize;
    /// The teacher-forced pass of one frame (see [`Evaluator::run`]).
    fn run(&mut self, p: &Prepared, skip: Option<&[bool]>, layer_cosine: bool) -> Result<(FrameResult, TeacherOutput)>;
    /// Every frame, in order.
    fn run_all(&mut self, prep: &[Prepared], skip: Option<&[bool]>) -> Result<Vec<FrameResult>> {
        prep.iter().map(|p| self.run(p, skip, false).map(|r| r.0)).collect()
    }
}

/// An evaluator of the model directory `dir` for the frames `prep` on `device`.
pub fn evaluator_on(
    device: Device,
    dir: &Path,
    calib: &CalibSet,
    prep: &[Prepared],
    positions: Positions,
) -> Result<Box<dyn FrameEval>> {
    let max_text = prep.iter().map(|p| p.prompt.len()).max().unwrap_or(1);
    let key = calib.unnorm_key.as_deref();
    Ok(crate::prune::on_backend!(device, |be| Box::new(Evaluator::load_on(be, dir, key, max_text, positions)?)
        as Box<dyn FrameEval>))
}

/// One frame's teacher-forced result.
#[derive(Debug, Clone)]
pub struct FrameResult {
    /// Final-norm hidden states at the chosen positions, concatenated.
    pub hidden: Vec<f32>,
    pub metrics: Metrics,
}

impl Evaluator<Cpu> {
    /// Loads `dir` on the CPU; prompts up to `max_text` tokens.
    pub fn load(dir: &Path, unnorm_key: Option<&str>, max_text: usize, positions: Positions) -> Result<Self> {
        Self::load_on(Cpu, dir, unnorm_key, max_text, positions)
    }

    /// For the frames `prep`, on the CPU.
    pub fn for_frames(dir: &Path, calib: &CalibSet, prep: &[Prepared], positions: Positions) -> Result<Self> {
        let max_text = prep.iter().map(|p| p.prompt.len()).max().unwrap_or(1);
        Self::load(dir, calib.unnorm_key.as_deref(), max_text, positions)
    }
}

impl<B: Backend> Evaluator<B> {
    /// Loads `dir` on the backend `be`; prompts up to `max_text` tokens.
    pub fn load_on(be: B, dir: &Path, unnorm_key: Option<&str>, max_text: usize, positions: Positions) -> Result<Self> {
        let (cfg, spec, ck) = open_checkpoint(dir)?;
        let decoder = ActionDecoder::new(&cfg.norm_stats, unnorm_key, spec.n_action_bins, spec.base_vocab)?;
        let model = OpenVla::load(&be, &ck, &spec)?;
        let ws = model.workspace(&be, max_text.max(1), decoder.dim())?;
        Ok(Evaluator { be, model, ws, decoder, positions })
    }

    pub fn num_layers(&self) -> usize {
        self.model.llm.layers.len()
    }

    /// The teacher-forced pass of one frame (always 7 action positions for the metrics; the hidden
    /// states are those of `self.positions`).
    pub fn run(
        &mut self,
        p: &Prepared,
        skip: Option<&[bool]>,
        layer_cosine: bool,
    ) -> Result<(FrameResult, TeacherOutput)> {
        let n = self.decoder.dim();
        let out = self.model.teacher_forced(
            &self.be,
            &mut self.ws,
            &p.pixels,
            &p.prompt,
            &p.targets,
            Positions::Action(n),
            skip,
            layer_cosine,
        )?;
        let v = self.model.spec.llm.vocab;
        let d = self.model.spec.llm.hidden;
        let mut correct = 0usize;
        let (mut arm, mut grip) = (0.0, 0.0);
        for k in 0..n {
            let row = &out.logits[k * v..(k + 1) * v];
            let best = (0..v).fold(0, |b, i| if row[i] > row[b] { i } else { b }) as u32;
            if best == p.targets[k] {
                correct += 1;
            }
            let e = (self.decoder.normalized(best) - p.norm[k]).abs();
            if k + 1 == n {
                grip += e;
            } else {
                arm += e;
            }
        }
        let metrics = Metrics { acc: correct as f64 / n as f64, l1_arm: arm / (n - 1).max(1) as f64, l1_gripper: grip };
        let hidden = match self.positions {
            Positions::Action(m) => out.hidden[..m.min(n) * d].to_vec(),
            Positions::Last => out.hidden[..d].to_vec(),
        };
        Ok((FrameResult { hidden, metrics }, out))
    }

    /// Every frame, in order.
    pub fn run_all(&mut self, prep: &[Prepared], skip: Option<&[bool]>) -> Result<Vec<FrameResult>> {
        prep.iter().map(|p| self.run(p, skip, false).map(|r| r.0)).collect()
    }
}

impl<B: Backend> FrameEval for Evaluator<B> {
    fn num_layers(&self) -> usize {
        Evaluator::num_layers(self)
    }
    fn run(&mut self, p: &Prepared, skip: Option<&[bool]>, layer_cosine: bool) -> Result<(FrameResult, TeacherOutput)> {
        Evaluator::run(self, p, skip, layer_cosine)
    }
}

/// Mean over frames of cos(reference hidden, hidden) (DLP's s̄, Eq. 1–2).
pub fn mean_cosine(reference: &[FrameResult], other: &[FrameResult]) -> f64 {
    let n = reference.len().max(1) as f64;
    reference.iter().zip(other).map(|(a, b)| cosine(&a.hidden, &b.hidden)).sum::<f64>() / n
}

/// Parses `action` / `last` (the h_L positions of §2.6).
pub fn parse_positions(s: &str) -> Result<Positions> {
    match s {
        "action" => Ok(Positions::Action(7)),
        "last" => Ok(Positions::Last),
        _ => Err(Error::Usage(format!(
            "--positions `{s}`: expected `action` or `last` (`all` is not supported by the runtime's teacher pass)"
        ))),
    }
}
