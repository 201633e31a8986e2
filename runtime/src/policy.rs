//! The public entry point: a loaded policy that turns (image, instruction) into an action.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tracing::{debug, info};

use crate::action::{libero_gripper, Action, ActionDecoder};
use crate::backend::{cpu::Cpu, Backend};
use crate::checkpoint::Checkpoint;
use crate::config::{ModelSpec, OpenVlaConfig};
use crate::error::{Error, Result};
use crate::image::{self, PreprocessorConfig, ResolvedPreprocess, RgbImage};
use crate::model::{Generation, OpenVla, Pixels, Workspace};
use crate::prompt::PromptTokenizer;
use crate::schema::model_tensors;

/// Where the policy runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// The multi-threaded f32 reference backend.
    #[default]
    Cpu,
    /// An NVIDIA GPU by ordinal (the CUDA backend).
    Cuda(usize),
}

impl std::str::FromStr for Device {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda(0)),
            _ => match s.strip_prefix("cuda:").map(str::parse) {
                Some(Ok(n)) => Ok(Device::Cuda(n)),
                _ => Err(Error::Input(format!("unknown device `{s}` (expected cpu, cuda or cuda:N)"))),
            },
        }
    }
}

/// Options of [`Policy::load_with`].
#[derive(Debug, Clone)]
pub struct PolicyOptions {
    /// Dataset whose statistics un-normalize the action; required when the model holds several.
    pub unnorm_key: Option<String>,
    /// Apply the LIBERO eval-time image transform (180° rotation, JPEG round trip with feature `jpeg`,
    /// resize to 224, 90 %-area center crop).
    pub libero_image: bool,
    /// Apply LIBERO's gripper post-processing (binarize to ±1, −1 = open).
    pub libero_gripper: bool,
    /// Longest prompt, in tokens, the buffers are planned for.
    pub max_prompt_tokens: usize,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        PolicyOptions { unnorm_key: None, libero_image: false, libero_gripper: false, max_prompt_tokens: 256 }
    }
}

impl PolicyOptions {
    /// Both LIBERO options on.
    pub fn libero(mut self, on: bool) -> Self {
        self.libero_image = on;
        self.libero_gripper = on;
        self
    }
}

/// Wall time of the phases of the last prediction.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Timings {
    pub preprocess_ms: f64,
    pub model_ms: f64,
    pub total_ms: f64,
}

/// Everything one prediction computed, for tests, tools and diagnostics.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub action: Action,
    pub prompt_ids: Vec<u32>,
    /// The normalised pixel values, as the reference processor makes them: always with
    /// `keep_hidden`; otherwise empty where the action normalised the 8-bit image on the device
    /// ([`Backend::image_on_device`]).
    pub pixel_values: Vec<f32>,
    pub generation: Generation,
}

trait Engine: Send {
    fn generate(&mut self, pixels: Pixels<'_>, ids: &[u32], n: usize, keep_hidden: bool) -> Result<Generation>;
    /// Whether the model takes the 8-bit image ([`Pixels::Rgb8`]) at `w × h` on this backend.
    fn takes_rgb8(&self, w: u32, h: u32) -> bool;
}

struct BackendEngine<B: Backend> {
    be: B,
    model: OpenVla<B>,
    ws: Workspace<B>,
}

impl<B: Backend> Engine for BackendEngine<B>
where
    BackendEngine<B>: Send,
{
    fn generate(&mut self, pixels: Pixels<'_>, ids: &[u32], n: usize, keep_hidden: bool) -> Result<Generation> {
        self.model.generate(&self.be, &mut self.ws, pixels, ids, n, keep_hidden)
    }

    fn takes_rgb8(&self, w: u32, h: u32) -> bool {
        self.be.image_on_device() && w == h && self.model.rgb_len() == Some(3 * w as usize * h as usize)
    }
}

/// A loaded OpenVLA-architecture policy.
///
/// ```no_run
/// use vla_runtime::{Device, Policy, image::RgbImage};
/// # fn main() -> vla_runtime::Result<()> {
/// let mut policy = Policy::load("models/openvla-7b-finetuned-libero-spatial", Device::Cpu)?;
/// let frame = RgbImage::open("frame.png")?;
/// let action = policy.predict(&frame, "pick up the black bowl and place it on the plate")?;
/// println!("Δxyz {:?}, gripper {}", &action.values[..3], action.values[6]);
/// # Ok(()) }
/// ```
pub struct Policy {
    pub dir: PathBuf,
    pub config: OpenVlaConfig,
    pub spec: ModelSpec,
    pub options: PolicyOptions,
    tokenizer: PromptTokenizer,
    /// `preprocessor_config.json` resolved: the towers' size and normalisation.
    resolved: ResolvedPreprocess,
    decoder: ActionDecoder,
    engine: Box<dyn Engine>,
    last: Timings,
}

/// Opens and validates everything in a model directory except the weights' values: config,
/// tokenizer, preprocessor config, and every tensor's name, dtype and shape.
pub fn open_checkpoint(dir: &Path) -> Result<(OpenVlaConfig, ModelSpec, Checkpoint)> {
    let cfg_path = dir.join("config.json");
    let config = OpenVlaConfig::load(&cfg_path)?;
    let spec = config.spec(&cfg_path)?;
    let ck = Checkpoint::open(dir)?;
    ck.validate(&model_tensors(&spec))?;
    Ok((config, spec, ck))
}

impl Policy {
    /// Loads a model directory with default options.
    pub fn load(dir: impl AsRef<Path>, device: Device) -> Result<Self> {
        Self::load_with(dir, device, PolicyOptions::default())
    }

    pub fn load_with(dir: impl AsRef<Path>, device: Device, options: PolicyOptions) -> Result<Self> {
        let dir = dir.as_ref();
        let t0 = Instant::now();
        let tokenizer = PromptTokenizer::load(dir)?;
        let resolved = PreprocessorConfig::load(dir)?.resolve()?;
        let (config, spec, ck) = open_checkpoint(dir)?;
        let decoder =
            ActionDecoder::new(&config.norm_stats, options.unnorm_key.as_deref(), spec.n_action_bins, spec.base_vocab)?;
        let n_new = decoder.dim();
        let engine: Box<dyn Engine> = match device {
            Device::Cpu => {
                let be = Cpu;
                let model = OpenVla::load(&be, &ck, &spec)?;
                let ws = model.workspace(&be, options.max_prompt_tokens, n_new)?;
                Box::new(BackendEngine { be, model, ws })
            }
            #[cfg(feature = "cuda")]
            Device::Cuda(n) => {
                let be = crate::backend::cuda::Cuda::new(n)?;
                let model = OpenVla::load(&be, &ck, &spec)?;
                let ws = model.workspace(&be, options.max_prompt_tokens, n_new)?;
                Box::new(BackendEngine { be, model, ws })
            }
            #[cfg(not(feature = "cuda"))]
            Device::Cuda(n) => {
                return Err(Error::Backend {
                    backend: "cuda",
                    msg: format!(
                        "device cuda:{n} requested, but this build has no CUDA backend (build with `--features cuda`); \
                         use --device cpu"
                    ),
                })
            }
        };
        info!(
            dir = %dir.display(),
            layers = spec.llm.layers.len(),
            params = ck.num_params(),
            unnorm_key = %decoder.key,
            ms = t0.elapsed().as_secs_f64() * 1e3,
            "policy loaded"
        );
        Ok(Policy {
            dir: dir.to_path_buf(),
            config,
            spec,
            options,
            tokenizer,
            resolved,
            decoder,
            engine,
            last: Timings::default(),
        })
    }

    /// The action for one camera frame and one instruction.
    pub fn predict(&mut self, image: &RgbImage, instruction: &str) -> Result<Action> {
        Ok(self.predict_detailed(image, instruction, false)?.action)
    }

    /// Like [`predict`](Self::predict), returning the intermediate results too (`keep_hidden` reads
    /// back the final hidden states).
    pub fn predict_detailed(&mut self, image: &RgbImage, instruction: &str, keep_hidden: bool) -> Result<Prediction> {
        let t0 = Instant::now();
        image.validate()?;
        let prompt_ids = self.tokenizer.prompt_ids(instruction)?;
        let frame;
        let img = if self.options.libero_image {
            frame = image::libero_eval_transform(image)?;
            &frame
        } else {
            image
        };
        let pre = &self.resolved;
        let sized = pre.resized(img)?;
        let rgb8 = self.engine.takes_rgb8(pre.width, pre.height);
        let pixel_values = if keep_hidden || !rgb8 { pre.apply(&sized)? } else { Vec::new() };
        let pixels = if rgb8 { Pixels::rgb8(&sized, pre) } else { Pixels::Values(&pixel_values) };
        let t1 = Instant::now();
        let generation = self.engine.generate(pixels, &prompt_ids, self.decoder.dim(), keep_hidden)?;
        let mut action = self.decoder.decode(&generation.tokens);
        if self.options.libero_gripper {
            libero_gripper(&mut action);
        }
        let t2 = Instant::now();
        self.last = Timings {
            preprocess_ms: (t1 - t0).as_secs_f64() * 1e3,
            model_ms: (t2 - t1).as_secs_f64() * 1e3,
            total_ms: (t2 - t0).as_secs_f64() * 1e3,
        };
        debug!(tokens = ?generation.tokens, ms = self.last.total_ms, "predicted");
        Ok(Prediction { action, prompt_ids, pixel_values, generation })
    }

    /// Runs two actions on a gray frame with `instruction`, so that a control loop's first real
    /// frame runs at full speed: the first compiles the kernels (or loads them from the disk cache)
    /// and tunes each product's GEMM tile; the second records the action for this prompt length as
    /// a CUDA graph where the backend records graphs. A prompt of another token length still runs
    /// eagerly once and is recorded on its second action. Returns how long the warm-up took; the
    /// warm-up's actions are not kept (`last_timings` is reset).
    pub fn warm_up(&mut self, instruction: &str) -> Result<Duration> {
        let t0 = Instant::now();
        let frame = RgbImage::filled(224, 224, [128, 128, 128])?;
        for _ in 0..2 {
            self.predict(&frame, instruction)?;
        }
        let took = t0.elapsed();
        self.last = Timings::default();
        info!(ms = took.as_secs_f64() * 1e3, "policy warmed up");
        Ok(took)
    }

    /// Timings of the last prediction.
    pub fn last_timings(&self) -> &Timings {
        &self.last
    }

    /// The dataset key whose statistics un-normalize actions.
    pub fn unnorm_key(&self) -> &str {
        &self.decoder.key
    }

    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }
}
