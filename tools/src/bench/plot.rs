//! The PNG of a table run: latency against parameters, the depth and width series as separate lines
//! (both starting at the original), the combined rows as points, and the floor of every row. And
//! the PNG of a GEMM sweep (`vla-bench gemm`): a map of each tile's percentage of cuBLAS per shape.

use std::path::Path;

use plotters::prelude::*;

use super::gemm::GemmReport;
use super::report::BenchReport;
use super::Series;
use crate::error::{Error, Result};

fn err(e: impl std::fmt::Display) -> Error {
    Error::Usage(format!("plot: {e}"))
}

/// Writes the plot of `r` to `path` (PNG, 1000 × 700).
pub fn write_plot(r: &BenchReport, path: &Path) -> Result<()> {
    if r.rows.is_empty() {
        return Err(Error::Usage("plot: no rows to plot".into()));
    }
    let text = crate::prune::skip::register_font();
    let pts = |f: &dyn Fn(Series) -> bool, y: &dyn Fn(&super::RowResult) -> f64| -> Vec<(f64, f64)> {
        let mut v: Vec<(f64, f64)> =
            r.rows.iter().filter(|x| f(x.series)).map(|x| (x.counts.params as f64 / 1e9, y(x))).collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        v
    };
    let lat = |x: &super::RowResult| x.latency.median_ms;
    let flo = |x: &super::RowResult| x.floor.total_ms;
    let depth = pts(&|s| matches!(s, Series::Original | Series::Depth), &lat);
    let width = pts(&|s| matches!(s, Series::Original | Series::Width), &lat);
    let combined = pts(&|s| matches!(s, Series::Combined | Series::Single), &lat);
    let floor = pts(&|_| true, &flo);
    let all: Vec<(f64, f64)> = depth.iter().chain(&width).chain(&combined).chain(&floor).copied().collect();
    let (x0, x1) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let y1 = all.iter().map(|p| p.1).fold(0.0f64, f64::max);
    let pad = ((x1 - x0) * 0.08).max(x1.abs() * 0.02).max(1e-6);
    let (xr, yr) = ((x0 - pad)..(x1 + pad), 0.0..(y1 * 1.12).max(1e-6));

    let root = BitMapBackend::new(path, (1000, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut b = ChartBuilder::on(&root);
    b.margin(20);
    if text {
        let title = format!("{} — {}", r.title, r.device);
        b.caption(title, ("sans-serif", 22)).x_label_area_size(50).y_label_area_size(70);
    } else {
        b.x_label_area_size(10).y_label_area_size(10);
    }
    let mut chart = b.build_cartesian_2d(xr, yr).map_err(err)?;
    {
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc(if r.tiny_shapes { "parameters (B, tiny shapes)" } else { "parameters (B)" })
                .y_desc("latency of one action (ms, median)");
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(err)?;
    }
    let series = [
        ("depth pruning", &depth, RGBColor(31, 119, 180), true),
        ("width pruning", &width, RGBColor(214, 39, 40), true),
        ("depth + width / other", &combined, RGBColor(44, 160, 44), false),
        ("floor (same run)", &floor, RGBColor(110, 110, 110), true),
    ];
    for (name, v, c, line) in series {
        if v.is_empty() {
            continue;
        }
        if line && v.len() > 1 {
            let s = chart.draw_series(std::iter::once(PathElement::new(v.clone(), c.stroke_width(2)))).map_err(err)?;
            if text {
                s.label(name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            }
            chart.draw_series(v.iter().map(|&p| Circle::new(p, 4, c.filled()))).map_err(err)?;
        } else {
            let s = chart.draw_series(v.iter().map(|&p| TriangleMarker::new(p, 7, c.filled()))).map_err(err)?;
            if text {
                s.label(name).legend(move |(x, y)| TriangleMarker::new((x + 10, y), 6, c.filled()));
            }
        }
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Writes the GEMM sweep `r` to `path` (PNG): one row per shape, one column per tile and a last one
/// for the backend's own choice, each cell coloured by its percentage of cuBLAS (0 to 100 %, and
/// above) and labelled with it where a font is found; a tile the device refused stays blank.
pub fn write_gemm_plot(r: &GemmReport, path: &Path) -> Result<()> {
    let tiles: Vec<&str> =
        r.rows.first().map(|x| x.tiles.iter().map(|t| t.tile.as_str()).collect()).unwrap_or_default();
    if r.rows.is_empty() || tiles.is_empty() {
        return Err(Error::Usage("plot: no shapes or tiles to plot".into()));
    }
    let text = crate::prune::skip::register_font();
    let (cols, rows) = (tiles.len() + 1, r.rows.len());
    let (cell_w, cell_h) = (54u32, 34u32);
    let (left, top, bottom) = (if text { 260 } else { 10 }, if text { 50 } else { 10 }, if text { 130 } else { 10 });
    let size = (left + cols as u32 * cell_w + 20, top + rows as u32 * cell_h + bottom);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    // 0 % white through yellow to red at 100 %; above (faster than cuBLAS) dark red.
    let colour = |pct: f64| {
        let x = (pct / 100.0).clamp(0.0, 1.2);
        if x <= 0.5 {
            RGBColor(255, 255, (255.0 * (1.0 - 2.0 * x)) as u8)
        } else if x <= 1.0 {
            RGBColor(255, (255.0 * (2.0 - 2.0 * x)) as u8, 0)
        } else {
            RGBColor((255.0 * (1.0 - (x - 1.0) * 2.0)) as u8, 0, 0)
        }
    };
    for (i, row) in r.rows.iter().enumerate() {
        let y = (top + i as u32 * cell_h) as i32;
        let cells = row.tiles.iter().map(|t| t.pct_of_cublas).chain(std::iter::once(Some(row.pct_of_cublas)));
        for (j, pct) in cells.enumerate() {
            let x = (left + j as u32 * cell_w) as i32;
            let rect = [(x, y), (x + cell_w as i32 - 2, y + cell_h as i32 - 2)];
            match pct {
                Some(p) => {
                    root.draw(&Rectangle::new(rect, colour(p).filled())).map_err(err)?;
                    if text {
                        let style = ("sans-serif", 14).into_font().color(if p > 75.0 { &WHITE } else { &BLACK });
                        root.draw(&Text::new(format!("{p:.0}"), (x + 14, y + 9), style)).map_err(err)?;
                    }
                }
                None => root.draw(&Rectangle::new(rect, RGBColor(200, 200, 200).stroke_width(1))).map_err(err)?,
            }
        }
        if text {
            let sh = &row.shape;
            let label = format!("{} ({}×{}{}×{})", sh.name, sh.m, sh.n, if sh.dual { "×2" } else { "" }, sh.k);
            root.draw(&Text::new(label, (8, y + 9), ("sans-serif", 14).into_font())).map_err(err)?;
        }
    }
    if text {
        let title = format!("vla-bench gemm: % of cuBLAS per tile — {}", r.device);
        root.draw(&Text::new(title, (8, 14), ("sans-serif", 18).into_font())).map_err(err)?;
        let names = tiles.iter().map(|t| t.trim_start_matches("gemm_")).chain(std::iter::once("tuned"));
        for (j, name) in names.enumerate() {
            let x = (left + j as u32 * cell_w) as i32 + cell_w as i32 / 2;
            let y = (top + rows as u32 * cell_h) as i32 + 6;
            let style = ("sans-serif", 13).into_font().transform(FontTransform::Rotate90);
            root.draw(&Text::new(name.to_string(), (x + 6, y), style)).map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}
