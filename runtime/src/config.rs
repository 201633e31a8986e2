//! `config.json` of an OpenVLA model directory, resolved into the concrete architecture the runtime
//! builds: the vision towers, the projector, and a LLaMA decoder whose layers may each have their own
//! width (the optional `dwip` block) and whose depth may be reduced.
//!
//! Unknown fields are ignored, so the real 60 kB OpenVLA config loads as it is; what `text_config`
//! omits takes the LLaMA-2-7B defaults that transformers 4.40.1 fills in.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The raw `config.json`, as written by the OpenVLA conversion script plus the two optional blocks
/// (`vision_towers`, `dwip`) this project adds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OpenVlaConfig {
    #[serde(default = "default_model_type")]
    pub model_type: String,
    #[serde(default)]
    pub timm_model_ids: Vec<String>,
    #[serde(default = "default_image_sizes")]
    pub image_sizes: Vec<usize>,
    #[serde(default = "default_true")]
    pub use_fused_vision_backbone: bool,
    #[serde(default = "default_arch_specifier")]
    pub arch_specifier: String,
    #[serde(default = "default_n_action_bins")]
    pub n_action_bins: usize,
    #[serde(default = "default_pad_to_multiple_of")]
    pub pad_to_multiple_of: usize,
    #[serde(default)]
    pub text_config: TextConfig,
    #[serde(default)]
    pub norm_stats: BTreeMap<String, DatasetStats>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vision_towers: Option<Vec<TowerConfig>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dwip: Option<DwipConfig>,
    /// Everything else (auto_map, hf_llm_id, ...), kept so a rewritten config stays complete.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn default_model_type() -> String {
    "openvla".into()
}
fn default_image_sizes() -> Vec<usize> {
    vec![224, 224]
}
fn default_true() -> bool {
    true
}
fn default_arch_specifier() -> String {
    "no-align+fused-gelu-mlp".into()
}
fn default_n_action_bins() -> usize {
    256
}
fn default_pad_to_multiple_of() -> usize {
    64
}

/// LLaMA fields of `text_config`; omitted ones take the `LlamaConfig()` defaults (LLaMA-2-7B).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TextConfig {
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    #[serde(default = "d_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "d_theta")]
    pub rope_theta: f64,
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_act")]
    pub hidden_act: String,
    #[serde(default)]
    pub rope_scaling: Option<serde_json::Value>,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn d_hidden() -> usize {
    4096
}
fn d_inter() -> usize {
    11008
}
fn d_layers() -> usize {
    32
}
fn d_heads() -> usize {
    32
}
fn d_eps() -> f64 {
    1e-6
}
fn d_theta() -> f64 {
    10000.0
}
fn d_vocab() -> usize {
    32000
}
fn d_act() -> String {
    "silu".into()
}

impl Default for TextConfig {
    fn default() -> Self {
        // serde's defaults are the single source of truth for the LLaMA-2 values.
        serde_json::from_str("{}").unwrap_or_else(|_| unreachable!("empty object always parses"))
    }
}

/// One vision tower (timm VisionTransformer), as in the optional `vision_towers` block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TowerConfig {
    pub name: String,
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_hidden_dim: usize,
    pub patch_size: usize,
    pub image_size: usize,
    pub class_token: bool,
    pub num_registers: usize,
    pub layerscale: bool,
    #[serde(default = "d_ln_eps")]
    pub layer_norm_eps: f64,
    /// Index of the block whose output is taken (timm `get_intermediate_layers(n={depth-2})`).
    pub feature_block: usize,
    /// Whether the checkpoint carries a (unused) MAP attention-pool head, as SigLIP does.
    #[serde(default)]
    pub attn_pool: bool,
}

fn d_ln_eps() -> f64 {
    1e-6
}

impl TowerConfig {
    pub fn head_dim(&self) -> usize {
        self.embed_dim / self.num_heads
    }
    pub fn num_patches(&self) -> usize {
        let g = self.image_size / self.patch_size;
        g * g
    }
    /// Tokens in front of the patches (class token and registers).
    pub fn num_prefix_tokens(&self) -> usize {
        usize::from(self.class_token) + self.num_registers
    }

    /// The towers that the timm ids of OpenVLA name; other ids need a `vision_towers` block.
    pub fn from_timm_id(id: &str, image_size: usize) -> Option<TowerConfig> {
        let t = match id {
            "vit_large_patch14_reg4_dinov2.lvd142m" | "vit_large_patch14_reg4_dinov2" => TowerConfig {
                name: id.into(),
                embed_dim: 1024,
                depth: 24,
                num_heads: 16,
                mlp_hidden_dim: 4096,
                patch_size: 14,
                image_size,
                class_token: true,
                num_registers: 4,
                layerscale: true,
                layer_norm_eps: 1e-6,
                feature_block: 22,
                attn_pool: false,
            },
            "vit_so400m_patch14_siglip_224" => TowerConfig {
                name: id.into(),
                embed_dim: 1152,
                depth: 27,
                num_heads: 16,
                mlp_hidden_dim: 4304,
                patch_size: 14,
                image_size,
                class_token: false,
                num_registers: 0,
                layerscale: false,
                layer_norm_eps: 1e-6,
                feature_block: 25,
                attn_pool: true,
            },
            _ => return None,
        };
        Some(t)
    }
}

/// The `dwip` block of a pruned checkpoint (schema version 1).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DwipConfig {
    #[serde(default = "d_schema")]
    pub schema_version: u32,
    pub head_dim: usize,
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub layers: Vec<DwipLayer>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn d_schema() -> u32 {
    1
}

/// Widths of one kept decoder layer and where it came from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DwipLayer {
    #[serde(default)]
    pub index: Option<usize>,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub intermediate_size: usize,
    #[serde(default)]
    pub protected: bool,
    #[serde(default)]
    pub source: Vec<LayerSource>,
}

/// One original layer contributing to a kept layer, with its merge coefficient.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LayerSource {
    pub layer: usize,
    pub coef: f64,
}

/// Statistics of one dataset key in `norm_stats` (only the action part is needed).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DatasetStats {
    pub action: ActionStats,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// Per-dimension action statistics used to un-normalize the decoded bins.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ActionStats {
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<Vec<bool>>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// The architecture of one decoder layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerSpec {
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub intermediate: usize,
}

/// The language model, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct LlmSpec {
    pub hidden: usize,
    pub head_dim: usize,
    pub vocab: usize,
    pub rms_eps: f64,
    pub rope_theta: f64,
    pub layers: Vec<LayerSpec>,
}

/// The projector: dims of its linears, in order (input of the first first).
#[derive(Debug, Clone, PartialEq)]
pub struct ProjectorSpec {
    pub dims: Vec<usize>,
}

/// Everything needed to build the model and to validate a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    pub towers: Vec<TowerConfig>,
    pub projector: ProjectorSpec,
    pub llm: LlmSpec,
    pub n_action_bins: usize,
    /// Size of the base vocabulary (32000): action token ids are `base_vocab - k`.
    pub base_vocab: usize,
}

impl OpenVlaConfig {
    /// Reads and parses `config.json`.
    pub fn load(path: &Path) -> Result<Self> {
        if !path.exists() {
            return Err(Error::MissingFile { path: path.into(), what: "OpenVLA config.json" });
        }
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text).map_err(|source| Error::Json { path: path.into(), source })
    }

    /// Resolves the architecture, checking every field that must agree. `path` names the file in
    /// errors.
    pub fn spec(&self, path: &Path) -> Result<ModelSpec> {
        let bad = |msg: String| Error::config(path, msg);
        let towers = self.towers(path)?;
        for t in &towers {
            if t.num_heads == 0 || t.embed_dim % t.num_heads != 0 {
                return Err(bad(format!(
                    "vision tower `{}`: embed_dim {} is not a multiple of num_heads {}",
                    t.name, t.embed_dim, t.num_heads
                )));
            }
            if t.patch_size == 0 || t.image_size % t.patch_size != 0 {
                return Err(bad(format!(
                    "vision tower `{}`: image_size {} is not a multiple of patch_size {}",
                    t.name, t.image_size, t.patch_size
                )));
            }
            if t.feature_block >= t.depth {
                return Err(bad(format!(
                    "vision tower `{}`: feature_block {} must be below depth {}",
                    t.name, t.feature_block, t.depth
                )));
            }
            if t.num_patches() != towers[0].num_patches() {
                return Err(bad("vision towers disagree on the number of patches".into()));
            }
        }
        let llm = self.llm(path)?;
        let vision_dim: usize = towers.iter().map(|t| t.embed_dim).sum();
        let projector = if self.arch_specifier.ends_with("fused-gelu-mlp") {
            ProjectorSpec { dims: vec![vision_dim, 4 * vision_dim, llm.hidden, llm.hidden] }
        } else if self.arch_specifier.ends_with("gelu-mlp") {
            ProjectorSpec { dims: vec![vision_dim, llm.hidden, llm.hidden] }
        } else {
            return Err(bad(format!(
                "arch_specifier `{}` is not supported (expected `...fused-gelu-mlp` or `...gelu-mlp`)",
                self.arch_specifier
            )));
        };
        if self.text_config.vocab_size < self.pad_to_multiple_of {
            return Err(bad(format!(
                "text_config.vocab_size {} is smaller than pad_to_multiple_of {}",
                self.text_config.vocab_size, self.pad_to_multiple_of
            )));
        }
        let base_vocab = self.text_config.vocab_size - self.pad_to_multiple_of;
        if self.n_action_bins == 0 || self.n_action_bins > base_vocab {
            return Err(bad(format!("n_action_bins {} is out of range", self.n_action_bins)));
        }
        Ok(ModelSpec { towers, projector, llm, n_action_bins: self.n_action_bins, base_vocab })
    }

    fn towers(&self, path: &Path) -> Result<Vec<TowerConfig>> {
        if let Some(t) = &self.vision_towers {
            if t.is_empty() || t.len() > 2 {
                return Err(Error::config(path, "`vision_towers` must hold one or two towers"));
            }
            return Ok(t.clone());
        }
        let n = if self.use_fused_vision_backbone { 2 } else { 1 };
        if self.timm_model_ids.len() < n {
            return Err(Error::config(
                path,
                format!("expected {n} entries in `timm_model_ids`, found {}", self.timm_model_ids.len()),
            ));
        }
        (0..n)
            .map(|i| {
                let size = self.image_sizes.get(i).copied().unwrap_or(224);
                TowerConfig::from_timm_id(&self.timm_model_ids[i], size).ok_or_else(|| {
                    Error::config(
                        path,
                        format!(
                            "unknown vision tower `{}`: describe it in a `vision_towers` block",
                            self.timm_model_ids[i]
                        ),
                    )
                })
            })
            .collect()
    }

    fn llm(&self, path: &Path) -> Result<LlmSpec> {
        let tc = &self.text_config;
        let bad = |msg: String| Error::config(path, msg);
        if tc.hidden_act != "silu" {
            return Err(bad(format!("text_config.hidden_act `{}` is not supported (silu)", tc.hidden_act)));
        }
        if tc.rope_scaling.as_ref().is_some_and(|v| !v.is_null()) {
            return Err(bad("text_config.rope_scaling is not supported".into()));
        }
        if tc.attention_bias {
            return Err(bad("text_config.attention_bias = true is not supported".into()));
        }
        if tc.tie_word_embeddings {
            return Err(bad("text_config.tie_word_embeddings = true is not supported".into()));
        }
        if tc.num_attention_heads == 0 || !tc.hidden_size.is_multiple_of(tc.num_attention_heads) {
            return Err(bad(format!(
                "text_config.hidden_size {} is not a multiple of num_attention_heads {}",
                tc.hidden_size, tc.num_attention_heads
            )));
        }
        let head_dim = tc.hidden_size / tc.num_attention_heads;
        if !head_dim.is_multiple_of(2) {
            return Err(bad(format!("head dim {head_dim} must be even for RoPE")));
        }
        let kv = tc.num_key_value_heads.unwrap_or(tc.num_attention_heads);
        let layers = match &self.dwip {
            None => vec![
                LayerSpec {
                    num_heads: tc.num_attention_heads,
                    num_kv_heads: kv,
                    intermediate: tc.intermediate_size
                };
                tc.num_hidden_layers
            ],
            Some(d) => {
                if d.head_dim != head_dim || d.hidden_size != tc.hidden_size {
                    return Err(bad(format!(
                        "dwip block (head_dim {}, hidden_size {}) disagrees with text_config (head_dim {}, hidden_size {})",
                        d.head_dim, d.hidden_size, head_dim, tc.hidden_size
                    )));
                }
                if d.layers.len() != d.num_hidden_layers || d.num_hidden_layers != tc.num_hidden_layers {
                    return Err(bad(format!(
                        "dwip.layers has {} entries, dwip.num_hidden_layers is {}, text_config.num_hidden_layers is {}: all three must agree",
                        d.layers.len(),
                        d.num_hidden_layers,
                        tc.num_hidden_layers
                    )));
                }
                d.layers
                    .iter()
                    .enumerate()
                    .map(|(i, l)| {
                        if l.num_key_value_heads == 0 && l.num_attention_heads != 0
                            || l.num_key_value_heads != 0 && l.num_attention_heads % l.num_key_value_heads != 0
                        {
                            return Err(bad(format!(
                                "dwip.layers[{i}]: num_attention_heads {} is not a multiple of num_key_value_heads {}",
                                l.num_attention_heads, l.num_key_value_heads
                            )));
                        }
                        Ok(LayerSpec {
                            num_heads: l.num_attention_heads,
                            num_kv_heads: l.num_key_value_heads,
                            intermediate: l.intermediate_size,
                        })
                    })
                    .collect::<Result<Vec<_>>>()?
            }
        };
        if kv == 0 || !tc.num_attention_heads.is_multiple_of(kv) {
            return Err(bad(format!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {kv}",
                tc.num_attention_heads
            )));
        }
        Ok(LlmSpec {
            hidden: tc.hidden_size,
            head_dim,
            vocab: tc.vocab_size,
            rms_eps: tc.rms_norm_eps,
            rope_theta: tc.rope_theta,
            layers,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_config_defaults_are_llama2_7b() {
        let c: OpenVlaConfig = serde_json::from_str(
            r#"{"timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
                "text_config": {"model_type": "llama", "pad_token_id": 32000, "vocab_size": 32064}}"#,
        )
        .unwrap();
        let s = c.spec(Path::new("config.json")).unwrap();
        assert_eq!(s.llm.hidden, 4096);
        assert_eq!(s.llm.layers.len(), 32);
        assert_eq!(s.llm.layers[7], LayerSpec { num_heads: 32, num_kv_heads: 32, intermediate: 11008 });
        assert_eq!(s.llm.head_dim, 128);
        assert_eq!(s.llm.rms_eps, 1e-6);
        assert_eq!(s.llm.vocab, 32064);
        assert_eq!(s.base_vocab, 32000);
        assert_eq!(s.projector.dims, vec![2176, 8704, 4096, 4096]);
        assert_eq!(s.towers[1].head_dim(), 72);
    }

    #[test]
    fn unknown_tower_and_bad_dwip_are_named() {
        let c: OpenVlaConfig =
            serde_json::from_str(r#"{"timm_model_ids": ["vit_tiny", "vit_so400m_patch14_siglip_224"]}"#).unwrap();
        let e = c.spec(Path::new("/m/config.json")).unwrap_err().to_string();
        assert!(e.contains("/m/config.json") && e.contains("vit_tiny") && e.contains("vision_towers"), "{e}");

        let c: OpenVlaConfig = serde_json::from_str(
            r#"{"timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
                "text_config": {"num_hidden_layers": 2},
                "dwip": {"head_dim": 128, "hidden_size": 4096, "num_hidden_layers": 2,
                         "layers": [{"num_attention_heads": 3, "num_key_value_heads": 2, "intermediate_size": 64},
                                    {"num_attention_heads": 4, "num_key_value_heads": 4, "intermediate_size": 64}]}}"#,
        )
        .unwrap();
        let e = c.spec(Path::new("config.json")).unwrap_err().to_string();
        assert!(e.contains("dwip.layers[0]"), "{e}");
    }
}
