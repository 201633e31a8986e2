//! The tiny test model: a complete OpenVLA model directory in the real layout (real tensor names,
//! bf16 safetensors, `config.json` with a `vision_towers` block, tokenizer, preprocessor config,
//! dataset statistics), with dims small enough for CI. Its SigLIP-like tower has head dim 72, as
//! OpenVLA's does. The pruned variant drops a decoder layer and gives the rest different widths,
//! sliced from the dense weights, with the `dwip` block describing it.

pub mod tokenizer;

use std::collections::HashMap;
use std::path::Path;

use half::bf16;
use serde_json::json;
use vla_runtime::config::{DwipConfig, DwipLayer, LayerSource, OpenVlaConfig, TowerConfig};
use vla_runtime::image::PreprocessorConfig;
use vla_runtime::schema::{model_tensors, TensorSpec, LLM};

use crate::error::{io, Error, Result};
use crate::init::random_tensor;
use crate::writer::{write_json, write_text, write_weights, StagedDir};

/// Which tiny model to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Variant {
    /// Uniform widths, 4 decoder layers.
    Dense,
    /// 3 decoder layers with per-layer heads and MLP widths (a DWIP-style checkpoint).
    Pruned,
}

pub const TINY_LAYERS: usize = 4;
pub const TINY_HIDDEN: usize = 128;
pub const TINY_HEADS: usize = 4;
pub const TINY_INTERMEDIATE: usize = 344;

/// The pruned variant: (original layer, kept heads, kept MLP channels: first n).
const PRUNED: [(usize, &[usize], usize); 3] = [(0, &[0, 1, 2, 3], 344), (1, &[0, 2], 200), (3, &[1, 2, 3], 256)];

/// LIBERO-Spatial's action statistics (q01/q99 from the released checkpoint), so the tiny model's
/// actions have realistic ranges.
fn tiny_norm_stats() -> serde_json::Value {
    let zeros = [0.0f64; 7];
    json!({
        "libero_spatial": {
            "action": {
                "mask": [true, true, true, true, true, true, false],
                "q01": [-0.7454732114076613, -0.6616071462631226, -0.9375, -0.1071428582072258, -0.20678570866584778, -0.1842857152223587, 0.0],
                "q99": [0.9375, 0.8758928775787354, 0.9321428537368774, 0.1039285734295845, 0.17678570747375488, 0.14571428298950195, 1.0],
                "min": [-0.9375, -0.9375, -0.9375, -0.1875, -0.3675, -0.36, 0.0],
                "max": [0.9375, 0.9375, 0.9375, 0.1971, 0.3375, 0.375, 1.0],
                "mean": [0.15, 0.13, -0.15, -0.005, -0.01, 0.0, 0.5],
                "std": [0.41, 0.35, 0.50, 0.04, 0.07, 0.08, 0.49]
            },
            "proprio": {"max": zeros, "mean": zeros, "min": zeros, "q01": zeros, "q99": zeros, "std": zeros},
            "num_trajectories": 432,
            "num_transitions": 52970
        }
    })
}

fn tiny_towers() -> Vec<TowerConfig> {
    vec![
        TowerConfig {
            name: "tiny_dinov2_reg4".into(),
            embed_dim: 128,
            depth: 3,
            num_heads: 2,
            mlp_hidden_dim: 256,
            patch_size: 14,
            image_size: 224,
            class_token: true,
            num_registers: 4,
            layerscale: true,
            layer_norm_eps: 1e-6,
            feature_block: 1,
            attn_pool: false,
        },
        TowerConfig {
            name: "tiny_siglip".into(),
            embed_dim: 144,
            depth: 3,
            num_heads: 2,
            mlp_hidden_dim: 272,
            patch_size: 14,
            image_size: 224,
            class_token: false,
            num_registers: 0,
            layerscale: false,
            layer_norm_eps: 1e-6,
            feature_block: 1,
            attn_pool: true,
        },
    ]
}

/// The config of the tiny model (dense or pruned), as the real conversion script would write it
/// plus the `vision_towers` (and for the pruned variant `dwip`) block.
pub fn tiny_config(variant: Variant) -> Result<OpenVlaConfig> {
    let mut v = json!({
        "model_type": "openvla",
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {
            "AutoConfig": "configuration_prismatic.OpenVLAConfig",
            "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"
        },
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "use_fused_vision_backbone": true,
        "image_resize_strategy": "resize-naive",
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [null, null],
        "image_sizes": [224, 224],
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "llm_max_length": 2048,
        "n_action_bins": 256,
        "pad_token_id": 32000,
        "pad_to_multiple_of": 64,
        "output_projector_states": false,
        "torch_dtype": "bfloat16",
        "transformers_version": "4.40.1",
        "norm_stats": tiny_norm_stats(),
        "text_config": {
            "model_type": "llama",
            "pad_token_id": 32000,
            "torch_dtype": "bfloat16",
            "vocab_size": 32064,
            "hidden_size": TINY_HIDDEN,
            "intermediate_size": TINY_INTERMEDIATE,
            "num_hidden_layers": TINY_LAYERS,
            "num_attention_heads": TINY_HEADS,
            "num_key_value_heads": TINY_HEADS
        },
        "vision_towers": tiny_towers(),
    });
    if variant == Variant::Pruned {
        let head_dim = TINY_HIDDEN / TINY_HEADS;
        let layers = PRUNED
            .iter()
            .enumerate()
            .map(|(i, (src, heads, f))| DwipLayer {
                index: Some(i),
                num_attention_heads: heads.len(),
                num_key_value_heads: heads.len(),
                intermediate_size: *f,
                protected: i == 0 || i == PRUNED.len() - 1,
                source: vec![LayerSource { layer: *src, coef: 1.0 }],
            })
            .collect();
        let dwip = DwipConfig {
            schema_version: 1,
            head_dim,
            hidden_size: TINY_HIDDEN,
            num_hidden_layers: PRUNED.len(),
            layers,
            extra: [("base_checkpoint".to_string(), json!("tiny-dense"))].into_iter().collect(),
        };
        v["text_config"]["num_hidden_layers"] = json!(PRUNED.len());
        v["dwip"] = serde_json::to_value(dwip).map_err(|e| Error::Usage(e.to_string()))?;
    }
    serde_json::from_value(v).map_err(|e| Error::Usage(format!("tiny config: {e}")))
}

/// Dense tiny weights: every tensor of the dense architecture, by name.
fn dense_weights(seed: u64) -> Result<HashMap<String, Vec<bf16>>> {
    let cfg = tiny_config(Variant::Dense)?;
    let spec = cfg.spec(Path::new("config.json"))?;
    let base_vocab = spec.base_vocab;
    let mut out = HashMap::new();
    for t in model_tensors(&spec) {
        let mut v = random_tensor(seed, &t);
        if t.name == "language_model.lm_head.weight" {
            // Make the action tokens (the 256 ids below the base vocabulary) the likely argmax, so the
            // tiny model's actions vary with the input instead of clamping to one end.
            let d = t.shape[1];
            for row in base_vocab - spec.n_action_bins..base_vocab {
                for x in &mut v[row * d..(row + 1) * d] {
                    *x = bf16::from_f32(x.to_f32() * 4.0);
                }
            }
        }
        out.insert(t.name.clone(), v);
    }
    Ok(out)
}

fn take_rows(v: &[bf16], cols: usize, rows: impl IntoIterator<Item = usize>) -> Vec<bf16> {
    rows.into_iter().flat_map(|r| v[r * cols..(r + 1) * cols].iter().copied()).collect()
}

fn take_cols(v: &[bf16], cols: usize, keep: &[usize]) -> Vec<bf16> {
    v.chunks(cols).flat_map(|row| keep.iter().map(move |&c| row[c])).collect()
}

/// Pruned tiny weights, sliced from the dense ones.
fn pruned_weights(seed: u64) -> Result<HashMap<String, Vec<bf16>>> {
    let mut dense = dense_weights(seed)?;
    let hd = TINY_HIDDEN / TINY_HEADS;
    let d = TINY_HIDDEN;
    let mut out: HashMap<String, Vec<bf16>> = dense
        .iter()
        .filter(|(k, _)| !k.starts_with(&format!("{LLM}.layers.")))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    for (i, (src, heads, f)) in PRUNED.iter().enumerate() {
        let s = format!("{LLM}.layers.{src}");
        let o = format!("{LLM}.layers.{i}");
        let head_rows: Vec<usize> = heads.iter().flat_map(|h| h * hd..(h + 1) * hd).collect();
        let mut get =
            |n: &str| dense.remove(&format!("{s}.{n}")).ok_or_else(|| Error::Usage(format!("tiny: no {s}.{n}")));
        for n in ["self_attn.q_proj.weight", "self_attn.k_proj.weight", "self_attn.v_proj.weight"] {
            let w = get(n)?;
            out.insert(format!("{o}.{n}"), take_rows(&w, d, head_rows.iter().copied()));
        }
        let w = get("self_attn.o_proj.weight")?;
        out.insert(format!("{o}.self_attn.o_proj.weight"), take_cols(&w, heads.len().max(TINY_HEADS) * hd, &head_rows));
        for n in ["mlp.gate_proj.weight", "mlp.up_proj.weight"] {
            let w = get(n)?;
            out.insert(format!("{o}.{n}"), take_rows(&w, d, 0..*f));
        }
        let w = get("mlp.down_proj.weight")?;
        let keep: Vec<usize> = (0..*f).collect();
        out.insert(format!("{o}.mlp.down_proj.weight"), take_cols(&w, TINY_INTERMEDIATE, &keep));
        for n in ["input_layernorm.weight", "post_attention_layernorm.weight"] {
            out.insert(format!("{o}.{n}"), get(n)?);
        }
    }
    Ok(out)
}

/// Writes the tiny model directory (atomically: staged, then renamed).
pub fn write_tiny(out: &Path, seed: u64, variant: Variant) -> Result<()> {
    let cfg = tiny_config(variant)?;
    let spec = cfg.spec(Path::new("config.json"))?;
    let tensors = model_tensors(&spec);
    let weights = match variant {
        Variant::Dense => dense_weights(seed)?,
        Variant::Pruned => pruned_weights(seed)?,
    };
    for t in &tensors {
        match weights.get(&t.name) {
            Some(v) if v.len() == t.numel() => {}
            _ => {
                return Err(Error::Usage(format!(
                    "tiny generator: tensor {} has no data of shape {:?}",
                    t.name, t.shape
                )))
            }
        }
    }
    let stage = StagedDir::new(out)?;
    let dir = stage.tmp.clone();
    let src = |t: &TensorSpec| weights.get(&t.name).cloned().unwrap_or_default();
    write_weights(&dir, &tensors, &src, None, false)?;
    write_model_files(&dir, &cfg, seed)?;
    stage.finish()?;
    Ok(())
}

/// Everything in a model directory but the weights: config, generation config, tokenizer,
/// preprocessor config and dataset statistics.
pub fn write_model_files(dir: &Path, cfg: &OpenVlaConfig, tokenizer_seed: u64) -> Result<()> {
    write_json(&dir.join("config.json"), &serde_json::to_value(cfg).map_err(|e| Error::Usage(e.to_string()))?)?;
    write_json(
        &dir.join("generation_config.json"),
        &json!({"_from_model_config": true, "bos_token_id": 1, "eos_token_id": 2, "pad_token_id": 32000, "transformers_version": "4.40.1"}),
    )?;
    write_text(&dir.join("preprocessor_config.json"), &PreprocessorConfig::default_openvla().to_json())?;
    write_json(
        &dir.join("processor_config.json"),
        &json!({"auto_map": {"AutoProcessor": "processing_prismatic.PrismaticProcessor"}, "processor_class": "PrismaticProcessor"}),
    )?;
    write_json(
        &dir.join("dataset_statistics.json"),
        &serde_json::to_value(&cfg.norm_stats).map_err(|e| Error::Usage(e.to_string()))?,
    )?;
    tokenizer::write_tokenizer_dir(dir, tokenizer_seed).map_err(io(dir))?;
    Ok(())
}
