//! `vla-bench gemm`: product shapes timed under every tensor-core tile of the CUDA backend and
//! against cuBLAS, the same way the floor times its reference (weights rotating, products back to
//! back). The shapes parse and print everywhere; the timing needs the `cuda` feature and a GPU.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A product shape to sweep: `M×N×K`, plain or the dual gate|up one.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shape {
    pub name: String,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub dual: bool,
}

/// OpenVLA-7B's prefill products at 280 positions and the two towers' (DINOv2 ViT-L at 261 tokens,
/// SigLIP So400m at 256).
pub fn default_shapes() -> Vec<Shape> {
    let s = |name: &str, m, n, k, dual| Shape { name: name.into(), m, n, k, dual };
    vec![
        s("prefill q/k/v/o", 280, 4096, 4096, false),
        s("prefill gate|up", 280, 11008, 4096, true),
        s("prefill down", 280, 4096, 11008, false),
        s("DINOv2 qkv", 261, 3072, 1024, false),
        s("DINOv2 fc1", 261, 4096, 1024, false),
        s("DINOv2 fc2", 261, 1024, 4096, false),
        s("SigLIP qkv", 256, 3456, 1152, false),
        s("SigLIP fc1", 256, 4304, 1152, false),
        s("SigLIP fc2", 256, 1152, 4304, false),
    ]
}

/// `M×N×K` (or `MxNxK`), with `:dual` for a gate|up product of two N-row weights.
pub fn parse_shape(text: &str) -> Result<Shape> {
    let bad = || {
        Error::Usage(format!("--shape {text}: expected M×N×K or MxNxK, optionally :dual (e.g. 280x11008x4096:dual)"))
    };
    let (dims, dual) = match text.split_once(':') {
        Some((d, "dual")) => (d, true),
        Some(_) => return Err(bad()),
        None => (text, false),
    };
    let v: Vec<usize> =
        dims.split(['x', '×']).map(|p| p.trim().parse::<usize>().map_err(|_| bad())).collect::<Result<_>>()?;
    let [m, n, k] = v[..] else { return Err(bad()) };
    if m == 0 || n == 0 || k == 0 {
        return Err(Error::Usage(format!("--shape {text}: every dimension positive")));
    }
    Ok(Shape { name: text.to_string(), m, n, k, dual })
}

/// One tile's figure in the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TileRow {
    pub tile: String,
    pub split_k: usize,
    /// `None`: the device refused the launch.
    pub us: Option<f64>,
    pub pct_of_cublas: Option<f64>,
}

/// One shape's figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ShapeRow {
    pub shape: Shape,
    pub ours_us: f64,
    pub ours_tile: String,
    pub ours_split_k: usize,
    pub ours_tflops: f64,
    pub cublas_us: f64,
    pub cublas_tflops: f64,
    pub pct_of_cublas: f64,
    pub tiles: Vec<TileRow>,
}

/// The whole sweep.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GemmReport {
    pub device: String,
    pub runs: usize,
    pub warmup: usize,
    pub batch: usize,
    pub rows: Vec<ShapeRow>,
}

/// The report as markdown: one line per shape, then its tiles.
pub fn markdown(r: &GemmReport) -> String {
    let mut s = format!(
        "# vla-bench gemm: {}\n\nMedian of {} samples after {} warm-up, {} products back to back per sample, weights rotating.\n\n",
        r.device, r.runs, r.warmup, r.batch
    );
    s += "| shape | M×N×K | ours µs | tile (split-K) | TFLOP/s | cuBLAS µs | TFLOP/s | % of cuBLAS |\n|---|---|---|---|---|---|---|---|\n";
    for row in &r.rows {
        let sh = &row.shape;
        s += &format!(
            "| {} | {}×{}{}×{} | {:.1} | {} ({}) | {:.0} | {:.1} | {:.0} | {:.0} |\n",
            sh.name,
            sh.m,
            sh.n,
            if sh.dual { "×2" } else { "" },
            sh.k,
            row.ours_us,
            row.ours_tile.trim_start_matches("gemm_"),
            row.ours_split_k,
            row.ours_tflops,
            row.cublas_us,
            row.cublas_tflops,
            row.pct_of_cublas
        );
    }
    s += "\nEach tile, % of cuBLAS (split-K):\n\n";
    for row in &r.rows {
        let tiles: Vec<String> = row
            .tiles
            .iter()
            .map(|t| match t.pct_of_cublas {
                Some(p) => format!("{} {p:.0} % ({})", t.tile.trim_start_matches("gemm_"), t.split_k),
                None => format!("{} refused", t.tile.trim_start_matches("gemm_")),
            })
            .collect();
        s += &format!("- {}: {}\n", row.shape.name, tiles.join(", "));
    }
    s
}

/// Sweeps every shape on GPU `n`.
#[cfg(feature = "cuda")]
pub fn run_cuda(
    n: usize,
    shapes: &[Shape],
    tiles: &[String],
    runs: usize,
    warmup: usize,
    batch: usize,
) -> Result<GemmReport> {
    use vla_runtime::backend::cuda::floor::CudaFloor;
    use vla_runtime::backend::cuda::sweep::{gemm_sweep, GemmCase, SweepTiming};
    use vla_runtime::backend::cuda::Cuda;
    let g = Cuda::new(n)?;
    let device = g.info().label();
    // One cuBLAS handle for every shape's reference.
    let mut floor = CudaFloor::new(&g)?;
    let timing = SweepTiming { warm: warmup, reps: runs.max(1), batch: batch.max(1) };
    let bar = indicatif::ProgressBar::new(shapes.len() as u64);
    let mut rows = Vec::new();
    for sh in shapes {
        bar.set_message(sh.name.clone());
        let case = GemmCase { m: sh.m, n: sh.n, k: sh.k, dual: sh.dual };
        let w = gemm_sweep(&g, &mut floor, case, tiles, timing)?;
        let fl = case.flops();
        let tiles = w
            .tiles
            .iter()
            .map(|t| TileRow {
                tile: t.tile.to_string(),
                split_k: t.split_k,
                us: t.seconds.map(|s| s * 1e6),
                pct_of_cublas: t.seconds.map(|s| 100.0 * w.cublas_s / s),
            })
            .collect();
        rows.push(ShapeRow {
            shape: sh.clone(),
            ours_us: w.ours_s * 1e6,
            ours_tile: w.ours_tile.to_string(),
            ours_split_k: w.ours_split_k,
            ours_tflops: fl / w.ours_s / 1e12,
            cublas_us: w.cublas_s * 1e6,
            cublas_tflops: fl / w.cublas_s / 1e12,
            pct_of_cublas: 100.0 * w.cublas_s / w.ours_s,
            tiles,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(GemmReport { device, runs, warmup, batch, rows })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_parse_and_refuse() {
        let s = parse_shape("280x11008x4096:dual").unwrap();
        assert_eq!((s.m, s.n, s.k, s.dual), (280, 11008, 4096, true));
        let s = parse_shape("261×1024×4096").unwrap();
        assert_eq!((s.m, s.n, s.k, s.dual), (261, 1024, 4096, false));
        assert_eq!(parse_shape("280x4096x3302").unwrap().k, 3302, "pruned widths: any K");
        for bad in ["280x4096", "0x8x8", "1x2x8:triple", "axbxc"] {
            assert!(matches!(parse_shape(bad), Err(Error::Usage(_))), "{bad}");
        }
    }

    #[test]
    fn markdown_lists_every_shape_and_tile() {
        let sh = default_shapes().remove(0);
        let r = GemmReport {
            device: "test".into(),
            runs: 5,
            warmup: 1,
            batch: 8,
            rows: vec![ShapeRow {
                shape: sh,
                ours_us: 36.0,
                ours_tile: "gemm_tma_64x192".into(),
                ours_split_k: 1,
                ours_tflops: 260.0,
                cublas_us: 21.0,
                cublas_tflops: 440.0,
                pct_of_cublas: 58.3,
                tiles: vec![
                    TileRow { tile: "gemm_tma_64x192".into(), split_k: 1, us: Some(36.0), pct_of_cublas: Some(58.3) },
                    TileRow { tile: "gemm_tma_64x192_c5".into(), split_k: 1, us: None, pct_of_cublas: None },
                ],
            }],
        };
        let md = markdown(&r);
        assert!(md.contains("| prefill q/k/v/o | 280×4096×4096 | 36.0 | tma_64x192 (1) |"), "{md}");
        assert!(md.contains("tma_64x192 58 % (1), tma_64x192_c5 refused"), "{md}");
        // The JSON reads back (what `vla-bench render` does), and the heat map is a PNG.
        let back: GemmReport = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(markdown(&back), md);
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("gemm.png");
        crate::bench::plot::write_gemm_plot(&back, &png).unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert!(bytes.len() > 1000 && bytes.starts_with(b"\x89PNG"), "{} bytes", bytes.len());
        let empty = GemmReport { rows: vec![], ..back };
        assert!(matches!(crate::bench::plot::write_gemm_plot(&empty, &png), Err(Error::Usage(_))));
    }
}
