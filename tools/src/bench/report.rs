//! The report of one `vla-bench` run: JSON (everything) and markdown (the tables).

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};
use vla_runtime::backend::floor::CopyBandwidth;

use super::{BenchOptions, GemmShape, ImageInput, RowResult, Series};

/// Everything one run measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BenchReport {
    pub title: String,
    /// "cpu" or "cuda:N (name)".
    pub device: String,
    /// True when the rows are the tiny model's shapes (CPU tables).
    pub tiny_shapes: bool,
    pub weights: String,
    pub options: BenchOptions,
    pub copy_reference: String,
    pub copy_bandwidth: CopyBandwidth,
    pub gemm_reference: String,
    /// Every reference GEMM measured: (shape, µs).
    pub gemm_floor_us: Vec<(GemmShape, f64)>,
    /// The engine knobs set for the run (`vla_runtime::backend::ENGINE_KNOBS`, `NAME=value`);
    /// empty: the defaults. `None` in reports written before they were recorded.
    #[serde(default)]
    pub knobs: Option<Vec<String>>,
    pub rows: Vec<RowResult>,
    pub notes: Vec<String>,
}

/// The notes every report carries (what the numbers mean).
pub fn standard_notes(o: &BenchOptions, tiny: bool) -> Vec<String> {
    let mut n = vec![
        format!(
            "latency: wall time of one action (OpenVla::generate: image upload, towers, projector, prefill, 6 decode \
             steps, token read-back), a random image ({}) and {} prompt ids, median and p90 of {} runs after {} warm-up \
             runs",
            match o.input {
                ImageInput::Auto => {
                    "as a policy hands it: 8-bit RGB normalised on the device (on the GPU unless \
                     VLA_IMAGE_ON_DEVICE=0; then normalised f32 planes made on the host)"
                }
                ImageInput::Rgb8 => "8-bit RGB, normalised on the device",
                ImageInput::F32 => "normalised f32 planes made on the host",
            },
            o.prompt_tokens,
            o.runs,
            o.warmup
        ),
        "phases: OpenVla::generate_phased (the same recorded action with the device's clock stamped at every phase \
         boundary: towers from the action's start to each tower's end, overlapping; vision until both are done), \
         medians of the same number of runs; outside = the call's wall time less the device span (input upload, \
         launch, read-back)"
            .into(),
        "floor = Σ reference-GEMM time of every product of the towers, projector and prefill (each the faster of \
         its exact shape and the shape padded to multiples of 64, where the reference is slow at a pruned width) + \
         (bytes of every \
         decoder linear weight + lm_head + the f32 KV cache at that step's context, per decode step, and lm_head once \
         for the prefill's last row) / copy bandwidth. Attention FLOPs, norms, RoPE, activations, embedding and \
         launch gaps are not in the floor; % of floor = floor / median latency"
            .into(),
        "FLOPs: the paper's convention (attention + MLP of the decoder layers, 2·T·P_lin + 4·T²·head_dim·heads per \
         layer) at T = 128 and at the real prefill length; OpenVLA-7B gives 1.667 T at 128 where the paper prints \
         1.39, so compare ratios"
            .into(),
    ];
    if tiny {
        n.push(
            "TINY SHAPES: these rows are the recipes applied to the tiny test model's widths (hidden 128, 4 heads, \
             MLP 344, vocab 32064, tiny towers) with 32 decoder layers; parameter targets are first resolved on \
             OpenVLA-7B (layers removed, width ratio). They exercise the tool; they are not OpenVLA-7B figures"
                .into(),
        );
    }
    n
}

fn b(x: usize) -> String {
    if x >= 100_000_000 {
        format!("{:.3}", x as f64 / 1e9)
    } else {
        format!("{:.4}", x as f64 / 1e9)
    }
}

fn opt(x: Option<f64>, prec: usize) -> String {
    x.map(|v| format!("{v:.prec$}")).unwrap_or_else(|| "–".into())
}

/// A card to project onto: dense bf16 tensor rate with f32 accumulation, and memory bandwidth.
pub struct Card {
    pub name: &'static str,
    pub tflops: f64,
    pub gb_s: f64,
}

/// RTX 4090 (Ada datasheet: 165.2 TFLOP/s bf16 dense with f32 accumulate, 1008 GB/s) and Jetson AGX
/// Orin 64 GB (204.8 GB/s; about 42.5 TFLOP/s dense fp16/bf16 tensor, a quarter of the GPU's 170
/// sparse INT8 TOPS).
pub const CARDS: &[Card] =
    &[Card { name: "RTX 4090", tflops: 165.2, gb_s: 1008.0 }, Card { name: "AGX Orin", tflops: 42.5, gb_s: 204.8 }];

/// (floor on `c`, projected latency on `c`) of one row, in ms.
pub fn project(x: &RowResult, c: &Card) -> (f64, f64) {
    let floor = 1e3 * (x.floor.gemm_flops / (c.tflops * 1e12) + x.floor.read_bytes / (c.gb_s * 1e9));
    let frac = if x.fraction_of_floor > 0.0 { x.fraction_of_floor } else { 1.0 };
    (floor, floor / frac)
}

/// The report as markdown: the main table, phases, floor parts, projections, notes.
pub fn markdown(r: &BenchReport) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "## {}\n", r.title);
    let _ = writeln!(
        s,
        "Device: {}. Weights: {}. Copy bandwidth: {:.1} GB/s ({}, bytes read + written). GEMM floor: {}. Knobs: {}.{}\n",
        r.device,
        r.weights,
        r.copy_bandwidth.bytes_per_s / 1e9,
        r.copy_reference,
        r.gemm_reference,
        match &r.knobs {
            None => "not recorded".to_string(),
            Some(k) if k.is_empty() => "defaults".to_string(),
            Some(k) => k.join(" "),
        },
        if r.tiny_shapes { " **Tiny shapes** (see notes)." } else { "" }
    );
    let paper = r.rows.iter().any(|x| x.paper.is_some());
    let _ = write!(
        s,
        "| row | params (B) | LLM params (B) | layers | latency ms (median) | p90 ms | Hz | TFLOPs @128 | TFLOPs @{} | speed-up | floor ms | % of floor |",
        r.rows.first().map(|x| x.seq_len).unwrap_or(0)
    );
    if paper {
        let _ = write!(s, " paper params (B) | paper ms (RTX 4090) | paper Hz | paper speed-up |");
    }
    let _ = writeln!(s);
    let _ = write!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    if paper {
        let _ = write!(s, "---|---|---|---|");
    }
    let _ = writeln!(s);
    for x in &r.rows {
        let _ = write!(
            s,
            "| {} | {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.4} | {:.4} | {} | {:.2} | {:.1} |",
            x.label,
            b(x.counts.params),
            b(x.counts.llm_params),
            x.counts.decoder_layers,
            x.latency.median_ms,
            x.latency.p90_ms,
            x.hz,
            x.counts.flops_128 as f64 / 1e12,
            x.counts.flops_seq as f64 / 1e12,
            x.speedup.map(|v| format!("{v:.2}x")).unwrap_or_else(|| "–".into()),
            x.floor.total_ms,
            100.0 * x.fraction_of_floor
        );
        if paper {
            match &x.paper {
                Some(p) => {
                    let _ = write!(
                        s,
                        " {:.1} | {:.1} | {:.2}{} | {:.2}x{} |",
                        p.params_b,
                        p.latency_ms,
                        p.hz,
                        if p.derived { "*" } else { "" },
                        p.speedup,
                        if p.derived { "*" } else { "" }
                    );
                }
                None => {
                    let _ = write!(s, " – | – | – | – |");
                }
            }
        }
        let _ = writeln!(s);
    }
    if r.rows.iter().any(|x| x.paper.as_ref().is_some_and(|p| p.derived)) {
        let _ = writeln!(
            s,
            "\n\\* derived from the paper's latency (1000 / ms, 338.3 / ms): Table IV prints latency only."
        );
    }

    let _ = writeln!(s, "\n### Phases (medians, ms on the device's clock, inside the recorded action)\n");
    let nd = r.rows.iter().map(|x| x.phases.decode_ms.len()).max().unwrap_or(0);
    let nt = r.rows.iter().map(|x| x.phases.towers_ms.len()).max().unwrap_or(0);
    let _ = write!(s, "| row |");
    for i in 0..nt {
        let _ = write!(s, " tower {i} ends |");
    }
    let _ = write!(s, " vision | projector | prefill |");
    for k in 1..=nd {
        let _ = write!(s, " decode {k} |");
    }
    let _ = writeln!(s, " device span | outside | host: upload / launch / read-back | fast path (median) |");
    let _ = writeln!(s, "|---|{}", "---|".repeat(nt + 3 + nd + 4));
    for x in &r.rows {
        let p = &x.phases;
        let _ = write!(s, "| {} |", x.label);
        for i in 0..nt {
            let _ = write!(s, " {} |", opt(p.towers_ms.get(i).copied(), 2));
        }
        let _ = write!(s, " {:.2} | {:.2} | {:.2} |", p.vision_ms, p.projector_ms, p.prefill_ms);
        for k in 0..nd {
            let _ = write!(s, " {} |", opt(p.decode_ms.get(k).copied(), 3));
        }
        let _ = writeln!(
            s,
            " {:.2} | {:.2} | {:.3} / {:.3} / {:.2} | {:.2} |",
            p.total_ms, p.outside_ms, p.upload_ms, p.launch_ms, p.readback_ms, x.latency.median_ms
        );
    }

    let _ = writeln!(s, "\n### Floor of one action (ms)\n");
    let _ = writeln!(
        s,
        "| row | towers GEMM | projector GEMM | prefill GEMM (T = {}) | prefill lm_head read | decode: MB read / step | decode × {} | floor | GEMMs (distinct shapes) |",
        r.rows.first().map(|x| x.seq_len).unwrap_or(0),
        r.rows.first().map(|x| x.floor.decode_steps).unwrap_or(0)
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for x in &r.rows {
        let f = &x.floor;
        let _ = writeln!(
            s,
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} | {:.3} | {:.3} | {} ({}) |",
            x.label,
            f.vision_gemm_ms,
            f.projector_gemm_ms,
            f.prefill_gemm_ms,
            f.prefill_head_ms,
            f.decode_bytes_per_step / 1e6,
            f.decode_ms,
            f.total_ms,
            f.gemms,
            f.distinct_gemm_shapes
        );
    }
    let ours: Vec<_> = r.rows.iter().map(|x| (x.label.as_str(), x.series, x.counts.params as f64, x.speedup)).collect();
    let cmp = width_vs_depth(&ours);
    if !cmp.is_empty() {
        let _ = writeln!(s, "\n### Width against depth at equal parameters\n");
        let _ = writeln!(
            s,
            "Each width row's speed-up, against the depth series' at the same parameter count: its latency \
             interpolated linearly in parameters (the original row included), as latency that follows bytes is \
             linear in them. Such latency gives a ratio of 1. The floor's ratio is the same comparison of the rows' \
             floors (each row's floor against the original's): what this card's reference products and bytes give, \
             where the narrow prefill products already run below the rate of the wide ones.\n"
        );
        let _ = writeln!(
            s,
            "| row | params (B) | width speed-up | depth speed-up at equal params | ratio | floor's ratio | paper ratio |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|");
        let floors = floor_speedups(r);
        let floor_cmp = width_vs_depth(&floors);
        let paper: Vec<_> = r
            .rows
            .iter()
            .filter_map(|x| x.paper.as_ref().map(|p| (x.label.as_str(), x.series, p.params_b * 1e9, Some(p.speedup))))
            .collect();
        let paper = width_vs_depth(&paper);
        for c in &cmp {
            let ratio_of = |v: &[WidthVsDepth]| {
                v.iter().find(|p| p.label == c.label).map_or_else(|| "–".into(), |p| format!("{:.3}", p.ratio))
            };
            let _ = writeln!(
                s,
                "| {} | {:.3} | {:.2}x | {:.2}x | {:.3} | {} | {} |",
                c.label,
                c.params / 1e9,
                c.width_speedup,
                c.depth_speedup,
                c.ratio,
                ratio_of(&floor_cmp),
                ratio_of(&paper)
            );
        }
    }
    if !cmp.is_empty() {
        layer_cost_section(&mut s, r);
    }
    if !r.tiny_shapes {
        let _ = writeln!(s, "\n### Projection to other cards (ms)\n");
        let _ = writeln!(
            s,
            "Floor on the card from its datasheet rates (GEMM FLOPs / tensor rate + bytes read / memory bandwidth), \
             divided by the fraction of the floor this run reached: what the same kernels would give if they reach \
             the same fraction there. Rates: {}.\n",
            CARDS
                .iter()
                .map(|c| format!("{} {} TFLOP/s, {} GB/s", c.name, c.tflops, c.gb_s))
                .collect::<Vec<_>>()
                .join("; ")
        );
        let _ = write!(s, "| row |");
        for c in CARDS {
            let _ = write!(s, " {} floor | {} projected | {} Hz |", c.name, c.name, c.name);
        }
        let _ = writeln!(s, "\n|---|{}", "---|---|---|".repeat(CARDS.len()));
        for x in &r.rows {
            let _ = write!(s, "| {} |", x.label);
            for c in CARDS {
                let (floor, proj) = project(x, c);
                let _ = write!(s, " {floor:.1} | {proj:.1} | {:.2} |", 1e3 / proj);
            }
            let _ = writeln!(s);
        }
    }
    let _ = writeln!(s, "\nNotes:\n");
    for n in &r.notes {
        let _ = writeln!(s, "- {n}");
    }
    s
}

/// Each row's floor as a speed-up (the original row's floor over its own), for [`width_vs_depth`]:
/// the ratio the floor itself gives at equal parameters. Rows without a positive floor, or a table
/// without an original row, give none.
fn floor_speedups(r: &BenchReport) -> Vec<(&str, Series, f64, Option<f64>)> {
    let base = r.rows.iter().find(|x| x.series == Series::Original).map(|x| x.floor.total_ms);
    r.rows
        .iter()
        .map(|x| {
            let f = x.floor.total_ms;
            let v = base.filter(|b| *b > 0.0 && f > 0.0).map(|b| b / f);
            (x.label.as_str(), x.series, x.counts.params as f64, v)
        })
        .collect()
}

/// One width row set against the depth series at its parameter count.
#[derive(Debug, Clone, PartialEq)]
pub struct WidthVsDepth {
    pub label: String,
    pub params: f64,
    pub width_speedup: f64,
    /// The depth series' speed-up at `params` (its latency interpolated linearly).
    pub depth_speedup: f64,
    /// width_speedup / depth_speedup.
    pub ratio: f64,
}

/// Sets every width row against the depth series (original row included) at equal parameters,
/// interpolating the depth latency (1 / speed-up) linearly between the two depth rows that bracket
/// it: latency that follows bytes is linear in parameters, a speed-up is not (interpolating the
/// speed-up itself would put the depth series above its own line between rows, and a width row
/// whose latency follows bytes exactly below 1). Each point is (label, series, parameters,
/// speed-up); width rows outside the depth series' range, or without a speed-up, are left out.
pub fn width_vs_depth(points: &[(&str, Series, f64, Option<f64>)]) -> Vec<WidthVsDepth> {
    let mut depth: Vec<(f64, f64)> = points
        .iter()
        .filter(|x| matches!(x.1, Series::Original | Series::Depth))
        .filter_map(|&(_, _, p, v)| Some((p, v?)))
        .filter(|(p, v)| p.is_finite() && v.is_finite() && *v > 0.0)
        .map(|(p, v)| (p, 1.0 / v))
        .collect();
    depth.sort_by(|a, b| a.0.total_cmp(&b.0));
    let at = |p: f64| bracket(&depth, |d| d.0, p).map(|(a, b, t)| 1.0 / (a.1 + (b.1 - a.1) * t));
    points
        .iter()
        .filter(|x| x.1 == Series::Width)
        .filter_map(|&(label, _, p, w)| {
            let (w, d) = (w?, at(p)?);
            Some(WidthVsDepth { label: label.to_string(), params: p, width_speedup: w, depth_speedup: d, ratio: w / d })
        })
        .collect()
}

/// Where each width row's latency exceeds the depth series' at its parameter count: the fit over
/// the table's rows, then, per width row, the gap split into what its floor adds and what its
/// extra layers cost at the fitted per-layer cost.
fn layer_cost_section(s: &mut String, r: &BenchReport) {
    let pts: Vec<RowPoint> = r
        .rows
        .iter()
        .map(|x| RowPoint {
            series: x.series,
            params: x.counts.params as f64,
            latency_ms: x.latency.median_ms,
            floor_ms: x.floor.total_ms,
            layers: x.counts.decoder_layers as f64,
        })
        .collect();
    let Some(fit) = fit_layer_cost(&pts) else { return };
    let worst = pts.iter().map(|p| (p.latency_ms - fit.predict(p)).abs()).fold(0.0, f64::max);
    let _ = writeln!(s, "\n### Where width trails depth: the cost of a layer\n");
    let _ = writeln!(
        s,
        "A least-squares fit over this table's rows: latency ≈ {:.2} ms + {:.3} × floor + {:.1} µs × decoder \
         layers (every row within {:.2} ms of it). The last term is what a layer costs whatever its width: its \
         launches, grid barriers, attention and each phase's ramp, once in the prefill and once in each decode \
         step. At equal parameters a width row has more layers than the depth series (interpolated as above); its \
         latency gap splits into what its floor adds (the reference's narrow products are slower too) and what \
         those layers cost. The last column takes the per-layer term off both sides.\n",
        fit.fixed_ms,
        fit.floor_scale,
        fit.per_layer_ms * 1e3,
        worst
    );
    let _ = writeln!(
        s,
        "| row | layers (depth at equal params) | latency gap ms | from the floor | from the layers | rest | ratio without the per-layer term |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for (x, p) in r.rows.iter().zip(&pts).filter(|(_, p)| p.series == Series::Width) {
        let Some(d) = depth_at(&pts, p.params) else { continue };
        let g = fit.gap(p, &d);
        let _ = writeln!(
            s,
            "| {} | {:.0} ({:.1}) | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} |",
            x.label, p.layers, d.layers, g.total_ms, g.floor_ms, g.layers_ms, g.rest_ms, g.ratio_without_layers
        );
    }
}

/// One row as the layer-cost fit sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowPoint {
    pub series: Series,
    pub params: f64,
    pub latency_ms: f64,
    pub floor_ms: f64,
    pub layers: f64,
}

/// latency ≈ fixed_ms + floor_scale · floor + per_layer_ms · layers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerCostFit {
    pub fixed_ms: f64,
    pub floor_scale: f64,
    pub per_layer_ms: f64,
}

/// A width row's latency less the depth series' at its parameter count, in parts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthGap {
    pub total_ms: f64,
    /// floor_scale × the floors' difference.
    pub floor_ms: f64,
    /// per_layer_ms × the layer counts' difference.
    pub layers_ms: f64,
    pub rest_ms: f64,
    /// The width/depth ratio at equal parameters with the per-layer term taken off both latencies.
    pub ratio_without_layers: f64,
}

impl LayerCostFit {
    pub fn predict(&self, p: &RowPoint) -> f64 {
        self.fixed_ms + self.floor_scale * p.floor_ms + self.per_layer_ms * p.layers
    }

    /// `w` against the depth point `d` at its parameter count.
    pub fn gap(&self, w: &RowPoint, d: &RowPoint) -> DepthGap {
        let total_ms = w.latency_ms - d.latency_ms;
        let floor_ms = self.floor_scale * (w.floor_ms - d.floor_ms);
        let layers_ms = self.per_layer_ms * (w.layers - d.layers);
        let off = |p: &RowPoint| p.latency_ms - self.per_layer_ms * p.layers;
        DepthGap {
            total_ms,
            floor_ms,
            layers_ms,
            rest_ms: total_ms - floor_ms - layers_ms,
            ratio_without_layers: off(d) / off(w),
        }
    }
}

/// Fits latency to (1, floor, layers) by least squares over the rows; `None` with fewer than four
/// rows or where the three do not vary independently (one layer count everywhere).
pub fn fit_layer_cost(pts: &[RowPoint]) -> Option<LayerCostFit> {
    if pts.len() < 4 {
        return None;
    }
    // The normal equations AᵀA x = Aᵀy, solved by Cramer's rule.
    let cols = |p: &RowPoint| [1.0, p.floor_ms, p.layers];
    let mut m = [[0.0f64; 3]; 3];
    let mut v = [0.0f64; 3];
    for p in pts {
        let c = cols(p);
        for i in 0..3 {
            v[i] += c[i] * p.latency_ms;
            for j in 0..3 {
                m[i][j] += c[i] * c[j];
            }
        }
    }
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    let scale: f64 = m.iter().flatten().map(|x| x.abs()).fold(0.0, f64::max);
    if !d.is_finite() || d.abs() <= 1e-9 * scale.powi(3) {
        return None;
    }
    let solve = |k: usize| {
        let mut mk = m;
        for (row, vi) in mk.iter_mut().zip(v) {
            row[k] = vi;
        }
        det(&mk) / d
    };
    Some(LayerCostFit { fixed_ms: solve(0), floor_scale: solve(1), per_layer_ms: solve(2) })
}

/// The depth series (original row included) at `params`: latency, floor and layers interpolated
/// linearly between the two rows that bracket it, as [`width_vs_depth`] interpolates latency.
pub fn depth_at(pts: &[RowPoint], params: f64) -> Option<RowPoint> {
    let mut d: Vec<&RowPoint> =
        pts.iter().filter(|p| matches!(p.series, Series::Original | Series::Depth) && p.params.is_finite()).collect();
    d.sort_by(|a, b| a.params.total_cmp(&b.params));
    bracket(&d, |p| p.params, params).map(|(a, b, t)| {
        let lerp = |x: f64, y: f64| x + (y - x) * t;
        RowPoint {
            series: Series::Depth,
            params,
            latency_ms: lerp(a.latency_ms, b.latency_ms),
            floor_ms: lerp(a.floor_ms, b.floor_ms),
            layers: lerp(a.layers, b.layers),
        }
    })
}

/// The two neighbours of `sorted` (by `key`, ascending) whose keys bracket `p`, and how far `p`
/// lies from the first to the second (0 where their keys are equal).
fn bracket<T>(sorted: &[T], key: impl Fn(&T) -> f64, p: f64) -> Option<(&T, &T, f64)> {
    sorted.windows(2).find(|w| key(&w[0]) <= p && p <= key(&w[1])).map(|w| {
        let (a, b) = (key(&w[0]), key(&w[1]));
        (&w[0], &w[1], if b == a { 0.0 } else { (p - a) / (b - a) })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_floors_ratio_compares_each_rows_floor_against_the_originals() {
        // Run 29's H100 table (call 5): the floors, compared as the latencies are.
        let text = include_str!("../../../docs/bench/h100-2026-12-25-run29/t3-1-call5.json");
        let r: BenchReport = serde_json::from_str(text).unwrap();
        let floors = floor_speedups(&r);
        assert_eq!(floors.len(), r.rows.len());
        let orig = r.rows.iter().find(|x| x.series == Series::Original).unwrap().floor.total_ms;
        for (f, x) in floors.iter().zip(&r.rows) {
            assert_eq!((f.0, f.1), (x.label.as_str(), x.series));
            assert!((f.3.unwrap() - orig / x.floor.total_ms).abs() < 1e-12, "{f:?}");
        }
        let c = width_vs_depth(&floors);
        let ratios: Vec<f64> = c.iter().map(|x| (x.ratio * 1e3).round() / 1e3).collect();
        assert_eq!(ratios, [0.950, 0.971, 0.928], "{c:?}");
        // No original row: no floor speed-ups.
        let mut none = r.clone();
        none.rows.retain(|x| x.series != Series::Original);
        assert!(floor_speedups(&none).iter().all(|f| f.3.is_none()));
    }

    fn point(series: Series, params: f64, floor_ms: f64, layers: f64, fit: &LayerCostFit) -> RowPoint {
        let mut p = RowPoint { series, params, latency_ms: 0.0, floor_ms, layers };
        p.latency_ms = fit.predict(&p);
        p
    }

    #[test]
    fn the_fit_recovers_a_per_layer_cost_and_splits_the_gap() {
        let truth = LayerCostFit { fixed_ms: 1.1, floor_scale: 1.05, per_layer_ms: 0.072 };
        let mut pts = vec![
            point(Series::Original, 7.5, 36.6, 32.0, &truth),
            point(Series::Depth, 5.5, 26.0, 22.0, &truth),
            point(Series::Depth, 4.3, 19.7, 16.0, &truth),
            point(Series::Depth, 2.9, 12.3, 9.0, &truth),
            point(Series::Width, 3.46, 16.5, 32.0, &truth),
        ];
        // Off the model by 0.2 ms: the rest of the gap.
        pts[4].latency_ms += 0.2;
        let fit = fit_layer_cost(&pts).expect("five rows, three layer counts");
        // The width row's 0.2 ms pulls the fit a little; every part still adds up.
        assert!((fit.per_layer_ms - 0.072).abs() < 0.02, "{fit:?}");
        let d = depth_at(&pts, 3.46).expect("between depth 70 and depth 50");
        assert!((d.layers - (9.0 + 7.0 * (3.46 - 2.9) / (4.3 - 2.9))).abs() < 1e-12, "{d:?}");
        let g = fit.gap(&pts[4], &d);
        assert!((g.floor_ms + g.layers_ms + g.rest_ms - g.total_ms).abs() < 1e-12, "{g:?}");
        assert!(g.layers_ms > 1.0 && g.floor_ms > 0.0, "{g:?}");
        // Exact data: the fit is the truth and nothing is left over.
        pts[4].latency_ms -= 0.2;
        let exact = fit_layer_cost(&pts).unwrap();
        for (a, b) in [
            (exact.fixed_ms, truth.fixed_ms),
            (exact.floor_scale, truth.floor_scale),
            (exact.per_layer_ms, truth.per_layer_ms),
        ] {
            assert!((a - b).abs() < 1e-9, "{exact:?}");
        }
        assert!(exact.gap(&pts[4], &d).rest_ms.abs() < 1e-9);
    }

    #[test]
    fn one_layer_count_or_too_few_rows_give_no_fit() {
        let f = LayerCostFit { fixed_ms: 1.0, floor_scale: 1.0, per_layer_ms: 0.1 };
        let same: Vec<_> = (0..5).map(|i| point(Series::Width, 3.0 + i as f64, 10.0 + i as f64, 32.0, &f)).collect();
        assert_eq!(fit_layer_cost(&same), None);
        let few: Vec<_> = (0..3).map(|i| point(Series::Depth, 3.0 + i as f64, 10.0, 8.0 * i as f64, &f)).collect();
        assert_eq!(fit_layer_cost(&few), None);
    }

    #[test]
    fn width_rows_meet_the_depth_series_at_their_parameter_count() {
        let pts = [
            ("original", Series::Original, 7.0, Some(1.0)),
            ("depth 50", Series::Depth, 4.0, Some(1.8)),
            ("depth 30", Series::Depth, 5.5, Some(1.4)),
            ("width 50", Series::Width, 4.6, Some(1.5)),
            // Below every depth row: no bracket, left out.
            ("width 90", Series::Width, 1.0, Some(4.0)),
            // No speed-up measured: left out.
            ("width 70", Series::Width, 5.0, None),
            ("combined", Series::Combined, 4.3, Some(1.7)),
        ];
        let c = width_vs_depth(&pts);
        assert_eq!(c.len(), 1, "{c:?}");
        assert_eq!(c[0].label, "width 50");
        // 4.6 lies 0.4 of the way from 4.0 (latency 1 / 1.8) to 5.5 (1 / 1.4).
        let d = 1.0 / (1.0 / 1.8 + (1.0 / 1.4 - 1.0 / 1.8) * (0.6 / 1.5));
        assert!((c[0].depth_speedup - d).abs() < 1e-12, "{c:?}");
        assert!((c[0].ratio - 1.5 / d).abs() < 1e-12);
    }

    #[test]
    fn latency_linear_in_parameters_gives_a_ratio_of_one() {
        // Latency = fixed part + per-parameter part, for every row of both series.
        let ms = |p: f64| 10.0 + 5.0 * p;
        let s = |p: f64| Some(ms(7.0) / ms(p));
        let pts = [
            ("original", Series::Original, 7.0, s(7.0)),
            ("depth 30", Series::Depth, 5.0, s(5.0)),
            ("depth 70", Series::Depth, 2.0, s(2.0)),
            ("width 50", Series::Width, 3.3, s(3.3)),
            ("width 30", Series::Width, 6.1, s(6.1)),
        ];
        let c = width_vs_depth(&pts);
        assert_eq!(c.len(), 2, "{c:?}");
        for x in &c {
            assert!((x.ratio - 1.0).abs() < 1e-12, "{x:?}");
        }
    }
}
