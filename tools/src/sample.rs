//! A procedural example camera frame (640×480): a table, a bowl, a plate and a gripper shadow,
//! smooth enough to compress well and structured enough that the resize path is exercised; and a
//! calibration manifest of such frames (`vla-tools make-manifest`), for pruning runs on synthetic
//! weights where no demonstrations exist.

use std::path::{Path, PathBuf};

use serde_json::json;
use vla_runtime::image::RgbImage;
use vla_runtime::rng::Rng;

use crate::error::{io, Result};

/// Instructions the manifest cycles through.
pub const TASKS: [&str; 3] = ["put the bowl on the plate", "open the top drawer", "pick up the black bowl"];

/// Writes `n` example frames (`width × height` PNG under `dir/frames/`) and `dir/manifest.jsonl`: one
/// line per frame with its instruction and a 7-D action (six values in [−0.6, 0.6], gripper 0 or 1),
/// reproducible per `seed`. Returns the manifest's path.
pub fn write_manifest(dir: &Path, n: usize, width: u32, height: u32, seed: u64) -> Result<PathBuf> {
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).map_err(io(&frames))?;
    let mut rng = Rng::new(seed);
    let mut lines = String::new();
    for i in 0..n {
        let name = format!("frames/f{i}.png");
        example_frame(width, height, i as u64).save_png(dir.join(&name))?;
        let mut a: Vec<f64> = (0..6).map(|_| rng.unit() * 1.2 - 0.6).collect();
        a.push(if rng.unit() < 0.5 { 0.0 } else { 1.0 });
        lines.push_str(&json!({"image": name, "instruction": TASKS[i % TASKS.len()], "action": a}).to_string());
        lines.push('\n');
    }
    let m = dir.join("manifest.jsonl");
    std::fs::write(&m, lines).map_err(io(&m))?;
    Ok(m)
}

pub fn example_frame(width: u32, height: u32, seed: u64) -> RgbImage {
    let mut rng = crate::init::Rng::new(seed);
    let (bx, by) = (0.3 + 0.4 * rng.uniform(), 0.4 + 0.3 * rng.uniform());
    let (px, py) = (0.2 + 0.6 * rng.uniform(), 0.5 + 0.3 * rng.uniform());
    let mut data = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            let (u, v) = (x as f32 / width as f32, y as f32 / height as f32);
            // wall above, wooden table below
            let mut c = if v < 0.35 {
                [200.0 - 60.0 * v, 205.0 - 50.0 * v, 215.0 - 40.0 * v]
            } else {
                let grain = (u * 60.0 + (v * 7.0).sin() * 3.0).sin() * 8.0;
                [150.0 + grain, 105.0 + grain * 0.7, 60.0 + grain * 0.4]
            };
            let d_bowl = ((u - bx) * 1.33).hypot(v - by);
            if d_bowl < 0.08 {
                let shade = 1.0 - d_bowl / 0.08 * 0.4;
                c = [30.0 * shade, 30.0 * shade, 35.0 * shade];
            }
            let d_plate = ((u - px) * 1.33).hypot((v - py) * 1.6);
            if d_plate < 0.1 && d_bowl >= 0.08 {
                c = [235.0, 235.0, 228.0];
            }
            if (u - 0.5).abs() < 0.03 && v < 0.3 {
                c = [90.0, 90.0, 100.0];
            }
            data.extend(c.iter().map(|&x| x.clamp(0.0, 255.0) as u8));
        }
    }
    RgbImage { width, height, data }
}
