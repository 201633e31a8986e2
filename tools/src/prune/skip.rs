//! The skip-layer study (spec §3.2, the paper's Fig. 2) with the offline proxy: each decoder layer is
//! bypassed alone (residual only) and the change of the proxy metric (teacher-forced action L1 error
//! and token accuracy vs the ground-truth tokens) and the cosine of the final hidden states vs the
//! unpruned model are recorded, overall and per task; plus a PNG heat map (layers × tasks).

use std::collections::BTreeMap;
use std::path::Path;

use indicatif::ProgressBar;
use plotters::prelude::*;
use serde::Serialize;
use tracing::{info, warn};

use crate::error::{Error, Result};
use crate::prune::proxy::{cosine, FrameEval, FrameResult, Metrics, Prepared};

/// One layer's row of the study.
#[derive(Debug, Clone, Serialize)]
pub struct SkipRow {
    pub layer: usize,
    pub protected_by_default: bool,
    pub metrics: Metrics,
    /// Skipped minus baseline (positive = worse for L1, negative = worse for acc).
    pub delta_acc: f64,
    pub delta_l1_arm: f64,
    pub delta_l1_gripper: f64,
    /// ΔL1_arm + ΔL1_gripper (the TALP proxy score; higher = more harmful to skip).
    pub score: f64,
    /// Mean over frames of cos(h_L unpruned, h_L skipped) at the action positions.
    pub hidden_cos: f64,
    /// Per task: score and hidden cosine.
    pub per_task: BTreeMap<String, TaskCell>,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct TaskCell {
    pub score: f64,
    pub delta_acc: f64,
    pub hidden_cos: f64,
    pub frames: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct SkipStudy {
    pub frames: usize,
    pub heldout: bool,
    pub tasks: Vec<String>,
    pub baseline: Metrics,
    pub layers: Vec<SkipRow>,
}

/// Runs the study on `prep` (`tasks` per frame in `prep[i].task`).
pub fn skip_study(ev: &mut dyn FrameEval, prep: &[Prepared], heldout: bool, bar: &ProgressBar) -> Result<SkipStudy> {
    let n = ev.num_layers();
    let tasks = tasks_of_prepared(prep);
    let base = ev.run_all(prep, None)?;
    let base_m = Metrics::mean(&base.iter().map(|r| r.metrics).collect::<Vec<_>>());
    bar.set_length(n as u64);
    bar.set_message("skip-layers");
    let mut rows = Vec::with_capacity(n);
    for l in 0..n {
        let mut mask = vec![false; n];
        mask[l] = true;
        let res = ev.run_all(prep, Some(&mask))?;
        let m = Metrics::mean(&res.iter().map(|r| r.metrics).collect::<Vec<_>>());
        let cos = frame_cos(&base, &res);
        let mut per_task = BTreeMap::new();
        for t in &tasks {
            let idx: Vec<usize> = (0..prep.len()).filter(|&i| &prep[i].task == t).collect();
            let mb = Metrics::mean(&idx.iter().map(|&i| base[i].metrics).collect::<Vec<_>>());
            let ms = Metrics::mean(&idx.iter().map(|&i| res[i].metrics).collect::<Vec<_>>());
            let c = idx.iter().map(|&i| cos[i]).sum::<f64>() / idx.len().max(1) as f64;
            per_task.insert(
                t.clone(),
                TaskCell { score: ms.l1() - mb.l1(), delta_acc: ms.acc - mb.acc, hidden_cos: c, frames: idx.len() },
            );
        }
        let row = SkipRow {
            layer: l,
            protected_by_default: l < 2 || l + 1 == n,
            metrics: m,
            delta_acc: m.acc - base_m.acc,
            delta_l1_arm: m.l1_arm - base_m.l1_arm,
            delta_l1_gripper: m.l1_gripper - base_m.l1_gripper,
            score: m.l1() - base_m.l1(),
            hidden_cos: cos.iter().sum::<f64>() / cos.len().max(1) as f64,
            per_task,
        };
        info!(layer = l, score = row.score, delta_acc = row.delta_acc, hidden_cos = row.hidden_cos, "skip-layers");
        rows.push(row);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(SkipStudy { frames: prep.len(), heldout, tasks, baseline: base_m, layers: rows })
}

fn frame_cos(a: &[FrameResult], b: &[FrameResult]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| cosine(&x.hidden, &y.hidden)).collect()
}

fn tasks_of_prepared(prep: &[Prepared]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for p in prep {
        if !out.contains(&p.task) {
            out.push(p.task.clone());
        }
    }
    out
}

/// Registers a TrueType font for plotters' `sans-serif` (ab_glyph backend): `VLA_PRUNE_FONT`, else a
/// few common system paths. Returns whether one was found (without, the heat map has no text).
pub fn register_font() -> bool {
    use std::sync::OnceLock;
    static FOUND: OnceLock<bool> = OnceLock::new();
    *FOUND.get_or_init(|| {
        let mut cands: Vec<String> = std::env::var("VLA_PRUNE_FONT").ok().into_iter().collect();
        cands.extend(
            [
                "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/TTF/DejaVuSans.ttf",
                "/usr/share/fonts/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
                "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
                "/System/Library/Fonts/Supplemental/Arial.ttf",
                "C:\\Windows\\Fonts\\arial.ttf",
            ]
            .map(String::from),
        );
        for c in cands {
            if let Ok(bytes) = std::fs::read(&c) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    info!(font = %c, "heat map font");
                    return true;
                }
            }
        }
        warn!("no TrueType font found (set VLA_PRUNE_FONT=/path/font.ttf): the heat map has no labels");
        false
    })
}

/// What a heat-map panel shows for (layer row, task).
type CellValue = Box<dyn Fn(&SkipRow, &str) -> f64>;

fn colour(v: f64, max: f64) -> RGBColor {
    let t = if max > 0.0 { (v / max).clamp(-1.0, 1.0) } else { 0.0 };
    let mix = |a: u8, b: u8, t: f64| (a as f64 + (b as f64 - a as f64) * t).round() as u8;
    if t >= 0.0 {
        RGBColor(mix(255, 178, t), mix(255, 24, t), mix(255, 43, t)) // white → red
    } else {
        RGBColor(mix(255, 33, -t), mix(255, 102, -t), mix(255, 172, -t)) // white → blue
    }
}

/// Writes the heat map: two panels (layers × tasks): the proxy score ΔL1 (arm + gripper) and the
/// hidden-state change 1 − cos(h_L, h_L'). Tasks are labelled T1…Tk with a legend underneath.
pub fn write_heatmap(study: &SkipStudy, path: &Path, title: &str) -> Result<()> {
    let text = register_font();
    let nl = study.layers.len();
    let nt = study.tasks.len().max(1);
    let cell_w = 64i32;
    let cell_h = 26i32;
    let left = 70i32;
    let top = 70i32;
    let gap = 60i32;
    let panel_w = cell_w * nt as i32;
    let legend_h = 18 * (study.tasks.len() as i32 + 1) + 20;
    let width = (left + 2 * panel_w + gap + 30).max(520);
    let height = top + cell_h * nl as i32 + 30 + legend_h;
    let err = |e: String| Error::Usage(format!("{}: writing the heat map: {e}", path.display()));
    {
        let root = BitMapBackend::new(path, (width as u32, height as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let font = |s: i32| ("sans-serif", s).into_font();
        let draw_text = |s: &str, x: i32, y: i32, size: i32, c: &RGBColor| -> Result<()> {
            if text {
                root.draw(&Text::new(s.to_string(), (x, y), font(size).color(c))).map_err(|e| err(e.to_string()))?;
            }
            Ok(())
        };
        draw_text(title, 10, 8, 18, &BLACK)?;
        let panels: [(&str, CellValue); 2] = [
            (
                "ΔL1 (arm+gripper) when skipped",
                Box::new(|r: &SkipRow, t: &str| r.per_task.get(t).map_or(0.0, |c| c.score)),
            ),
            (
                "1 − cos(h_L) when skipped",
                Box::new(|r: &SkipRow, t: &str| r.per_task.get(t).map_or(0.0, |c| 1.0 - c.hidden_cos)),
            ),
        ];
        for (p, (name, f)) in panels.iter().enumerate() {
            let x0 = left + p as i32 * (panel_w + gap);
            let max =
                study.layers.iter().flat_map(|r| study.tasks.iter().map(move |t| f(r, t).abs())).fold(0.0f64, f64::max);
            draw_text(name, x0, 36, 14, &BLACK)?;
            for (j, _) in study.tasks.iter().enumerate() {
                draw_text(&format!("T{}", j + 1), x0 + j as i32 * cell_w + cell_w / 2 - 8, top - 18, 13, &BLACK)?;
            }
            for (i, r) in study.layers.iter().enumerate() {
                let y = top + i as i32 * cell_h;
                if p == 0 {
                    let tag = if r.protected_by_default { "*" } else { "" };
                    draw_text(&format!("L{}{tag}", r.layer), 10, y + cell_h / 2 - 7, 13, &BLACK)?;
                }
                for (j, t) in study.tasks.iter().enumerate() {
                    let x = x0 + j as i32 * cell_w;
                    let v = f(r, t);
                    root.draw(&Rectangle::new([(x, y), (x + cell_w, y + cell_h)], colour(v, max).filled()))
                        .map_err(|e| err(e.to_string()))?;
                    root.draw(&Rectangle::new([(x, y), (x + cell_w, y + cell_h)], RGBColor(200, 200, 200)))
                        .map_err(|e| err(e.to_string()))?;
                    let ink = if max > 0.0 && v.abs() / max > 0.6 { WHITE } else { BLACK };
                    draw_text(&format!("{v:.3}"), x + 8, y + cell_h / 2 - 7, 12, &ink)?;
                }
            }
            draw_text(&format!("max |v| = {max:.4}"), x0, top + cell_h * nl as i32 + 6, 12, &RGBColor(90, 90, 90))?;
        }
        let ly = top + cell_h * nl as i32 + 30;
        draw_text(
            "red = worse when skipped, blue = better; * protected by default (first two, last).  Tasks:",
            10,
            ly,
            12,
            &RGBColor(60, 60, 60),
        )?;
        for (j, t) in study.tasks.iter().enumerate() {
            let name: String = t.chars().take(90).collect();
            draw_text(&format!("T{} = {name}", j + 1), 10, ly + 18 * (j as i32 + 1), 12, &RGBColor(60, 60, 60))?;
        }
        root.present().map_err(|e| err(e.to_string()))?;
    }
    Ok(())
}
