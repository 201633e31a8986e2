//! The report of a plan or of a produced model: totals and one row per decoder layer (heads, KV heads,
//! MLP width, parameters, FLOPs at the paper's 128 tokens), as JSON and as a markdown table.

use serde::Serialize;
use vla_runtime::config::LayerSource;

use crate::inspect::commas;
use crate::prune::plan::{Plan, Totals};

/// One decoder layer of the report.
#[derive(Debug, Clone, Serialize)]
pub struct LayerRow {
    pub index: usize,
    /// Layers of the base model this layer is made of, with coefficients.
    pub source: Vec<LayerSource>,
    pub protected: bool,
    /// Width ratio applied to this layer.
    pub ratio: f64,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub intermediate: usize,
    pub params: usize,
    pub flops: u64,
}

/// Totals and per-layer rows.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub title: String,
    pub base_source: String,
    pub base: Totals,
    pub pruned: Totals,
    /// Fraction of the base model's parameters removed.
    pub reduction: f64,
    /// Pruned FLOPs / base FLOPs.
    pub flops_ratio: f64,
    pub layers: Vec<LayerRow>,
    pub notes: Vec<String>,
}

impl Report {
    pub fn new(
        title: String,
        base_source: String,
        base: Totals,
        pruned: Totals,
        layers: Vec<LayerRow>,
        notes: Vec<String>,
    ) -> Self {
        Report {
            title,
            base_source,
            reduction: 1.0 - pruned.total_params as f64 / base.total_params as f64,
            flops_ratio: pruned.flops as f64 / base.flops.max(1) as f64,
            base,
            pruned,
            layers,
            notes,
        }
    }

    /// The report of a plan (sources are the plan's assumed base layers).
    pub fn from_plan(title: String, base_source: String, p: &Plan, notes: Vec<String>) -> Self {
        let layers = p
            .layers
            .iter()
            .map(|l| LayerRow {
                index: l.index,
                source: vec![LayerSource { layer: l.origin, coef: 1.0 }],
                protected: l.protected,
                ratio: l.ratio,
                num_heads: l.num_heads,
                num_kv_heads: l.num_kv_heads,
                intermediate: l.intermediate,
                params: l.params,
                flops: l.flops,
            })
            .collect();
        Report::new(title, base_source, p.base, p.pruned, layers, notes)
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    /// Markdown: a summary and the per-layer table.
    pub fn markdown(&self) -> String {
        let (b, p) = (&self.base, &self.pruned);
        let tf = |f: u64| fmt_flops(f);
        let mut s = format!("# {}\n\n", self.title);
        s += &format!(
            "| | base | pruned |\n|---|---:|---:|\n\
             | decoder layers | {} | {} |\n\
             | parameters | {} | {} ({:+.1} %) |\n\
             | language module | {} | {} |\n\
             | vision + projector | {} | {} |\n\
             | FLOPs @{} tokens (attention + MLP) | {} | {} ({:.1} %) |\n\n",
            b.decoder_layers,
            p.decoder_layers,
            commas(b.total_params),
            commas(p.total_params),
            -100.0 * self.reduction,
            commas(b.language_params),
            commas(p.language_params),
            commas(b.vision_params),
            commas(p.vision_params),
            p.tokens,
            tf(b.flops),
            tf(p.flops),
            100.0 * self.flops_ratio,
        );
        s += &format!("Base: `{}`.\n\n", self.base_source);
        s += &format!(
            "| layer | source | protected | ratio | heads | kv heads | MLP | parameters | GFLOPs @{} |\n\
             |---:|---|:---:|---:|---:|---:|---:|---:|---:|\n",
            p.tokens
        );
        for l in &self.layers {
            let src = l
                .source
                .iter()
                .map(|t| if t.coef == 1.0 { t.layer.to_string() } else { format!("{}·{}", fmt_coef(t.coef), t.layer) })
                .collect::<Vec<_>>()
                .join(" + ");
            s += &format!(
                "| {} | {} | {} | {:.4} | {} | {} | {} | {} | {:.2} |\n",
                l.index,
                src,
                if l.protected { "yes" } else { "" },
                l.ratio,
                l.num_heads,
                l.num_kv_heads,
                l.intermediate,
                commas(l.params),
                l.flops as f64 / 1e9
            );
        }
        let lp: usize = self.layers.iter().map(|l| l.params).sum();
        let lf: u64 = self.layers.iter().map(|l| l.flops).sum();
        s += &format!("| **all** | | | | | | | {} | {:.2} |\n", commas(lp), lf as f64 / 1e9);
        if !self.notes.is_empty() {
            s += "\n";
            for n in &self.notes {
                s += &format!("- {n}\n");
            }
        }
        s
    }
}

fn fmt_coef(c: f64) -> String {
    let s = format!("{c:.6}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// `1.666 T`, `236 G`, `12.3 M`.
pub fn fmt_flops(f: u64) -> String {
    let x = f as f64;
    if x >= 1e12 {
        format!("{:.3} T", x / 1e12)
    } else if x >= 1e9 {
        format!("{:.2} G", x / 1e9)
    } else {
        format!("{:.2} M", x / 1e6)
    }
}
