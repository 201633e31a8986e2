//! The paper's efficiency figures (RTX 4090), from `shared/docs/dwip-pruning.md` §10 (Tables III and
//! IV), keyed by the recipe that reproduces each row. Table IV prints latency only: its Hz and
//! speed-up are derived here as 1000 / latency and 338.3 / latency (the paper's own definitions,
//! §1.5).

use serde::{Deserialize, Serialize};

use super::Table;

/// One row of the paper's tables.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Figures {
    pub table: String,
    pub row: String,
    pub params_b: f64,
    pub latency_ms: f64,
    pub hz: f64,
    /// Table III only (the paper's own FLOP count, method unknown: compare ratios only).
    pub tflops: Option<f64>,
    pub speedup: f64,
    /// Table IV: task success rate on LIBERO-Long (%).
    pub tsr_long: Option<f64>,
    /// True when Hz and speed-up are derived from the latency (Table IV).
    pub derived: bool,
}

/// The original's latency (ms), the denominator of every speed-up.
pub const ORIGINAL_MS: f64 = 338.3;

#[allow(clippy::type_complexity)]
const ROWS: &[(&str, &str, &str, f64, f64, Option<f64>, Option<f64>, Option<f64>, Option<f64>)] = &[
    // (recipe, table, row, params B, latency ms, Hz, TFLOPs, speed-up, TSR Long)
    ("table3-original", "III", "original", 7.5, 338.3, Some(2.96), Some(1.39), Some(1.00), Some(52.0)),
    ("table3-wp30", "III", "30% width", 5.8, 267.1, Some(3.74), Some(1.10), Some(1.27), None),
    ("table3-wp50", "III", "50% width", 4.6, 222.9, Some(4.49), Some(0.90), Some(1.52), None),
    ("table3-wp70", "III", "70% width", 3.5, 186.1, Some(5.37), Some(0.71), Some(1.82), None),
    ("table3-depth30", "III", "30% depth", 5.6, 233.8, Some(4.28), Some(0.96), Some(1.45), None),
    ("table3-depth50", "III", "50% depth", 4.3, 174.8, Some(5.72), Some(0.70), Some(1.94), None),
    ("table3-depth70", "III", "70% depth", 2.9, 109.6, Some(9.12), Some(0.39), Some(3.09), None),
    ("table4-talp50", "IV", "TALP (50%)", 4.3, 176.5, None, None, None, Some(46.4)),
    ("table4-dlp50", "IV", "DLP (50%)", 4.3, 174.8, None, None, None, Some(47.4)),
    ("table4-wp55", "IV", "WP (55%)", 4.3, 218.7, None, None, None, Some(49.4)),
    ("table4-talp30-dlp30", "IV", "TALP (30%) + DLP (30%)", 4.3, 173.3, None, None, None, Some(47.7)),
    ("table4-talp30-wp32", "IV", "TALP (30%) + WP (32%)", 4.3, 186.9, None, None, None, Some(46.8)),
    ("table4-dlp30-wp32", "IV", "DLP (30%) + WP (32%)", 4.3, 185.7, None, None, None, Some(51.0)),
    ("table4-talp15-dlp15-wp32", "IV", "TALP (15%) + DLP (15%) + WP (32%)", 4.3, 186.0, None, None, None, Some(48.8)),
];

/// The paper's figures for the row `recipe` reproduces.
pub fn figures(recipe: &str) -> Option<Figures> {
    ROWS.iter().find(|r| r.0 == recipe).map(|&(_, table, row, params_b, latency_ms, hz, tflops, speedup, tsr)| {
        Figures {
            table: table.into(),
            row: row.into(),
            params_b,
            latency_ms,
            hz: hz.unwrap_or(1e3 / latency_ms),
            tflops,
            speedup: speedup.unwrap_or(ORIGINAL_MS / latency_ms),
            tsr_long: tsr,
            derived: hz.is_none(),
        }
    })
}

/// Position of `recipe` in `table`'s printed order (unknown recipes last).
pub fn order(table: Table, recipe: &str) -> usize {
    let t = match table {
        Table::III => "III",
        Table::IV => "IV",
    };
    if recipe == "table3-original" {
        return 0;
    }
    ROWS.iter().filter(|r| r.1 == t).position(|r| r.0 == recipe).map(|p| p + 1).unwrap_or(usize::MAX)
}
