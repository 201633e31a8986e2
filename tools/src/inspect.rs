//! `vla inspect`: per-module and per-layer shapes and parameter counts, from a config alone or from a
//! model directory (whose tensors are then validated too).

use std::path::Path;

use serde::Serialize;
use vla_runtime::config::ModelSpec;
use vla_runtime::schema::{model_tensors, params_per_module, Module};

#[derive(Debug, Serialize)]
pub struct ModuleRow {
    pub module: String,
    pub tensors: usize,
    pub params: usize,
    pub params_used: usize,
    /// For decoder layers: heads, KV heads, MLP channels.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub widths: Option<(usize, usize, usize)>,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub source: String,
    pub total_params: usize,
    pub used_params: usize,
    pub bf16_bytes: usize,
    pub decoder_layers: usize,
    pub modules: Vec<ModuleRow>,
}

pub fn report(spec: &ModelSpec, source: &Path) -> Report {
    let tensors = model_tensors(spec);
    let modules = params_per_module(&tensors)
        .into_iter()
        .map(|(m, total, used)| ModuleRow {
            module: m.label(),
            tensors: tensors.iter().filter(|t| t.module == m).count(),
            params: total,
            params_used: used,
            widths: match m {
                Module::Layer(i) => spec.llm.layers.get(i).map(|l| (l.num_heads, l.num_kv_heads, l.intermediate)),
                _ => None,
            },
        })
        .collect::<Vec<_>>();
    let total: usize = modules.iter().map(|m| m.params).sum();
    Report {
        source: source.display().to_string(),
        total_params: total,
        used_params: modules.iter().map(|m| m.params_used).sum(),
        bf16_bytes: total * 2,
        decoder_layers: spec.llm.layers.len(),
        modules,
    }
}

/// Thousands separators, as the spec writes counts.
pub fn commas(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

pub fn render(r: &Report) -> String {
    let mut s = format!(
        "{}\n\n{:<40} {:>8} {:>16} {:>16}  widths (heads/kv/mlp)\n",
        r.source, "module", "tensors", "params", "used"
    );
    for m in &r.modules {
        let w = m.widths.map(|(h, kv, f)| format!("{h}/{kv}/{f}")).unwrap_or_default();
        s +=
            &format!("{:<40} {:>8} {:>16} {:>16}  {w}\n", m.module, m.tensors, commas(m.params), commas(m.params_used));
    }
    s += &format!(
        "\ntotal: {} parameters ({} used at inference), {:.2} GB in bf16, {} decoder layers\n",
        commas(r.total_params),
        commas(r.used_params),
        r.bf16_bytes as f64 / 1e9,
        r.decoder_layers
    );
    s
}
