//! The exact list of tensors (Hugging Face names and shapes) that a model of a given architecture
//! holds. The loader validates checkpoints against it; `vla inspect` and the writers use it too.

use crate::config::{LayerSpec, ModelSpec, TowerConfig};

/// Which part of the model a tensor belongs to (for per-module reports).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Module {
    Featurizer,
    FusedFeaturizer,
    Projector,
    Embedding,
    /// Decoder layer `i`.
    Layer(usize),
    FinalNorm,
    LmHead,
}

impl Module {
    pub fn label(&self) -> String {
        match self {
            Module::Featurizer => "vision_backbone.featurizer".into(),
            Module::FusedFeaturizer => "vision_backbone.fused_featurizer".into(),
            Module::Projector => "projector".into(),
            Module::Embedding => "language_model.model.embed_tokens".into(),
            Module::Layer(i) => format!("language_model.model.layers.{i}"),
            Module::FinalNorm => "language_model.model.norm".into(),
            Module::LmHead => "language_model.lm_head".into(),
        }
    }
}

/// One tensor the checkpoint must contain.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub module: Module,
    /// False for tensors that are stored but never read at inference (last ViT blocks, final ViT
    /// norms, SigLIP's attention-pool head).
    pub used: bool,
}

impl TensorSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

pub const FEATURIZER: &str = "vision_backbone.featurizer";
pub const FUSED_FEATURIZER: &str = "vision_backbone.fused_featurizer";
pub const LLM: &str = "language_model.model";

/// Prefix of tower `i` (0 = featurizer, 1 = fused_featurizer).
pub fn tower_prefix(i: usize) -> &'static str {
    if i == 0 {
        FEATURIZER
    } else {
        FUSED_FEATURIZER
    }
}

fn tower_tensors(t: &TowerConfig, prefix: &str, module: Module, out: &mut Vec<TensorSpec>) {
    let d = t.embed_dim;
    let mut push = |name: String, shape: Vec<usize>, used: bool| {
        out.push(TensorSpec { name: format!("{prefix}.{name}"), shape, module, used })
    };
    if t.class_token {
        push("cls_token".into(), vec![1, 1, d], true);
    }
    if t.num_registers > 0 {
        push("reg_token".into(), vec![1, t.num_registers, d], true);
    }
    push("pos_embed".into(), vec![1, t.num_patches(), d], true);
    push("patch_embed.proj.weight".into(), vec![d, 3, t.patch_size, t.patch_size], true);
    push("patch_embed.proj.bias".into(), vec![d], true);
    for i in 0..t.depth {
        let used = i <= t.feature_block;
        let b = format!("blocks.{i}");
        push(format!("{b}.norm1.weight"), vec![d], used);
        push(format!("{b}.norm1.bias"), vec![d], used);
        push(format!("{b}.attn.qkv.weight"), vec![3 * d, d], used);
        push(format!("{b}.attn.qkv.bias"), vec![3 * d], used);
        push(format!("{b}.attn.proj.weight"), vec![d, d], used);
        push(format!("{b}.attn.proj.bias"), vec![d], used);
        if t.layerscale {
            push(format!("{b}.ls1.scale_factor"), vec![d], used);
        }
        push(format!("{b}.norm2.weight"), vec![d], used);
        push(format!("{b}.norm2.bias"), vec![d], used);
        push(format!("{b}.mlp.fc1.weight"), vec![t.mlp_hidden_dim, d], used);
        push(format!("{b}.mlp.fc1.bias"), vec![t.mlp_hidden_dim], used);
        push(format!("{b}.mlp.fc2.weight"), vec![d, t.mlp_hidden_dim], used);
        push(format!("{b}.mlp.fc2.bias"), vec![d], used);
        if t.layerscale {
            push(format!("{b}.ls2.scale_factor"), vec![d], used);
        }
    }
    push("norm.weight".into(), vec![d], false);
    push("norm.bias".into(), vec![d], false);
    if t.attn_pool {
        let m = t.mlp_hidden_dim;
        push("attn_pool.latent".into(), vec![1, 1, d], false);
        push("attn_pool.q.weight".into(), vec![d, d], false);
        push("attn_pool.q.bias".into(), vec![d], false);
        push("attn_pool.kv.weight".into(), vec![2 * d, d], false);
        push("attn_pool.kv.bias".into(), vec![2 * d], false);
        push("attn_pool.proj.weight".into(), vec![d, d], false);
        push("attn_pool.proj.bias".into(), vec![d], false);
        push("attn_pool.norm.weight".into(), vec![d], false);
        push("attn_pool.norm.bias".into(), vec![d], false);
        push("attn_pool.mlp.fc1.weight".into(), vec![m, d], false);
        push("attn_pool.mlp.fc1.bias".into(), vec![m], false);
        push("attn_pool.mlp.fc2.weight".into(), vec![d, m], false);
        push("attn_pool.mlp.fc2.bias".into(), vec![d], false);
    }
}

/// The tensors of decoder layer `i` with widths `l`.
pub fn layer_tensors(i: usize, l: &LayerSpec, hidden: usize, head_dim: usize) -> Vec<TensorSpec> {
    let p = format!("{LLM}.layers.{i}");
    let q = l.num_heads * head_dim;
    let kv = l.num_kv_heads * head_dim;
    let f = l.intermediate;
    let m = Module::Layer(i);
    let t = |n: &str, shape: Vec<usize>| TensorSpec { name: format!("{p}.{n}"), shape, module: m, used: true };
    vec![
        t("input_layernorm.weight", vec![hidden]),
        t("self_attn.q_proj.weight", vec![q, hidden]),
        t("self_attn.k_proj.weight", vec![kv, hidden]),
        t("self_attn.v_proj.weight", vec![kv, hidden]),
        t("self_attn.o_proj.weight", vec![hidden, q]),
        t("post_attention_layernorm.weight", vec![hidden]),
        t("mlp.gate_proj.weight", vec![f, hidden]),
        t("mlp.up_proj.weight", vec![f, hidden]),
        t("mlp.down_proj.weight", vec![hidden, f]),
    ]
}

/// Every tensor of the model, in a stable order (towers, projector, LLM).
pub fn model_tensors(spec: &ModelSpec) -> Vec<TensorSpec> {
    let mut out = Vec::new();
    for (i, t) in spec.towers.iter().enumerate() {
        let module = if i == 0 { Module::Featurizer } else { Module::FusedFeaturizer };
        tower_tensors(t, tower_prefix(i), module, &mut out);
    }
    for (i, w) in spec.projector.dims.windows(2).enumerate() {
        let n = i + 1;
        let used = true;
        out.push(TensorSpec {
            name: format!("projector.fc{n}.weight"),
            shape: vec![w[1], w[0]],
            module: Module::Projector,
            used,
        });
        out.push(TensorSpec {
            name: format!("projector.fc{n}.bias"),
            shape: vec![w[1]],
            module: Module::Projector,
            used,
        });
    }
    let llm = &spec.llm;
    out.push(TensorSpec {
        name: format!("{LLM}.embed_tokens.weight"),
        shape: vec![llm.vocab, llm.hidden],
        module: Module::Embedding,
        used: true,
    });
    for (i, l) in llm.layers.iter().enumerate() {
        out.extend(layer_tensors(i, l, llm.hidden, llm.head_dim));
    }
    out.push(TensorSpec {
        name: format!("{LLM}.norm.weight"),
        shape: vec![llm.hidden],
        module: Module::FinalNorm,
        used: true,
    });
    out.push(TensorSpec {
        name: "language_model.lm_head.weight".into(),
        shape: vec![llm.vocab, llm.hidden],
        module: Module::LmHead,
        used: true,
    });
    out
}

/// Parameter count per module, in model order.
pub fn params_per_module(tensors: &[TensorSpec]) -> Vec<(Module, usize, usize)> {
    let mut out: Vec<(Module, usize, usize)> = Vec::new();
    for t in tensors {
        let used = if t.used { t.numel() } else { 0 };
        match out.last_mut() {
            Some((m, total, u)) if *m == t.module => {
                *total += t.numel();
                *u += used;
            }
            _ => out.push((t.module, t.numel(), used)),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::OpenVlaConfig;
    use std::path::Path;

    fn openvla_7b() -> ModelSpec {
        let c: OpenVlaConfig = serde_json::from_str(
            r#"{"timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
                "text_config": {"vocab_size": 32064}}"#,
        )
        .unwrap();
        c.spec(Path::new("config.json")).unwrap()
    }

    #[test]
    fn openvla_7b_counts_match_the_spec() {
        let t = model_tensors(&openvla_7b());
        assert_eq!(t.len(), 982);
        let total: usize = t.iter().map(|t| t.numel()).sum();
        assert_eq!(total, 7_541_237_184);
        let per = params_per_module(&t);
        let get = |m: Module| per.iter().find(|p| p.0 == m).map(|p| (p.1, p.2)).unwrap();
        assert_eq!(get(Module::Featurizer), (303_230_976, 290_630_656));
        assert_eq!(get(Module::FusedFeaturizer), (427_680_704, 397_200_544));
        assert_eq!(get(Module::Projector).0, 71_385_600);
        assert_eq!(get(Module::Layer(0)).0, 202_383_360);
        assert_eq!(
            t.iter().filter(|t| t.name.starts_with(FEATURIZER) && !t.name.starts_with(FUSED_FEATURIZER)).count(),
            343
        );
        assert_eq!(t.iter().filter(|t| t.name.starts_with(FUSED_FEATURIZER)).count(), 342);
    }
}
