//! Parity with OpenVLA's own Hugging Face code: the golden files in `tests/golden/` were written by
//! `tools/reference/golden.py` from the tiny models that `vla-tools make-tiny --seed 0` writes (dense
//! and pruned). The CPU engine must give the same prompt ids, pixel statistics, 7 tokens, actions
//! (to 1e-5) and final hidden states (cosine ≥ 0.99999) as the float32 reference.

use std::path::{Path, PathBuf};

use serde_json::Value;
use sha2::{Digest, Sha256};
use vla_runtime::image::RgbImage;
use vla_runtime::{Device, Policy};
use vla_tools::tiny::{write_tiny, Variant};

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

fn sha256(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap();
    Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn cosine(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let x = *x as f64;
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    ab / (aa.sqrt() * bb.sqrt())
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn check_variant(variant: Variant, file: &str) {
    let golden: Value = serde_json::from_str(&std::fs::read_to_string(golden_dir().join(file)).unwrap()).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("model");
    write_tiny(&dir, 0, variant).unwrap();
    assert_eq!(
        sha256(&dir.join("model.safetensors")),
        golden["weights_sha256"].as_str().unwrap(),
        "the tiny generator no longer writes the weights the golden file was made from: regenerate it (README)"
    );
    let mut policy = Policy::load(&dir, Device::Cpu).unwrap();
    let cases = golden["cases"].as_array().unwrap();
    assert!(cases.len() >= 3);
    // A warm-up leaves nothing behind that changes an action (every case below must still match).
    let took = policy.warm_up(cases[0]["instruction"].as_str().unwrap()).unwrap();
    assert!(took.as_nanos() > 0 && policy.last_timings().total_ms == 0.0);
    for (i, case) in cases.iter().enumerate() {
        let img = RgbImage::open(golden_dir().join(case["image"].as_str().unwrap())).unwrap();
        let p = policy.predict_detailed(&img, case["instruction"].as_str().unwrap(), true).unwrap();
        let want_ids: Vec<u32> =
            case["prompt_ids"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
        assert_eq!(p.prompt_ids, want_ids, "{file} case {i}: prompt ids");

        // Pixel statistics per channel (6 = 2 towers × RGB).
        let plane = p.pixel_values.len() / 6;
        let stats = &case["pixel_stats"];
        for c in 0..6 {
            let x = &p.pixel_values[c * plane..(c + 1) * plane];
            let mean = x.iter().map(|&v| v as f64).sum::<f64>() / plane as f64;
            let min = x.iter().cloned().fold(f32::INFINITY, f32::min) as f64;
            let max = x.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
            assert!((mean - floats(&stats["mean"])[c]).abs() < 1e-6, "{file} case {i} channel {c}: mean {mean}");
            assert!((min - floats(&stats["min"])[c]).abs() < 1e-6, "{file} case {i} channel {c}: min");
            assert!((max - floats(&stats["max"])[c]).abs() < 1e-6, "{file} case {i} channel {c}: max");
        }

        let f32_ref = &case["f32"];
        let want_tokens: Vec<u32> =
            f32_ref["tokens"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u32).collect();
        assert_eq!(p.action.tokens, want_tokens, "{file} case {i}: tokens");
        for (a, b) in p.action.values.iter().zip(floats(&f32_ref["actions"])) {
            assert!((a - b).abs() <= 1e-5, "{file} case {i}: action {a} vs {b}");
        }
        let cos = cosine(&p.generation.hidden, &floats(&f32_ref["hidden"]));
        assert!(cos >= 0.99999, "{file} case {i}: final hidden state cosine {cos}");
        eprintln!("{file} case {i}: tokens match, hidden cosine {cos:.9}");
    }
}

#[test]
fn cpu_engine_matches_reference_dense() {
    check_variant(Variant::Dense, "tiny-dense.json");
}

#[test]
fn cpu_engine_matches_reference_pruned() {
    check_variant(Variant::Pruned, "tiny-pruned.json");
}
