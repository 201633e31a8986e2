//! `vla-bench` as a user runs it, on the CPU: Table III on the tiny shapes (7 rows, parameter counts
//! equal to the plan's), the PNG plot, and clear errors for a bad config path and for `gemm` without a GPU.

use std::path::Path;
use std::process::Command;

use vla_runtime::config::OpenVlaConfig;
use vla_tools::bench::{resolve_targets, tiny_base_spec};
use vla_tools::prune::plan;
use vla_tools::prune::recipe::Recipe;

fn bench() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vla-bench"))
}

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("workspace root")
}

/// The plan's total parameter count of a recipe on the tiny base (targets resolved on OpenVLA-7B).
fn planned_params(recipe: &str) -> u64 {
    let r = Recipe::load(&repo().join("configs/recipes").join(format!("{recipe}.toml"))).unwrap();
    let real_path = r.base_config_path(None).unwrap();
    let real = OpenVlaConfig::load(&real_path).unwrap().spec(&real_path).unwrap();
    let ps = resolve_targets(&r.prune_spec(), &real).unwrap();
    plan::plan(&tiny_base_spec().unwrap(), &ps).unwrap().pruned.total_params as u64
}

#[test]
fn table3_on_cpu_gives_seven_sane_rows_and_a_png() {
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("t3.png");
    let mut cmd = bench();
    // The report records the engine knobs it ran with (here one, whatever the caller's environment).
    for k in vla_runtime::backend::ENGINE_KNOBS {
        cmd.env_remove(k);
    }
    let out = cmd
        .env("VLA_STREAMS", "1")
        .args(["table3", "--device", "cpu", "--runs", "3", "--warmup", "1", "--json", "-", "--recipes"])
        .arg(repo().join("configs/recipes"))
        .arg("--plot")
        .arg(&png)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "vla-bench failed: {stderr}");
    assert!(stderr.contains("tiny"), "the output must say these are tiny shapes: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("stdout is one JSON document");
    assert_eq!(v["tiny_shapes"], true);
    assert_eq!(v["knobs"], serde_json::json!(["VLA_STREAMS=1"]));
    assert!(v["copy_bandwidth"]["bytes_per_s"].as_f64().unwrap() > 0.0);
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 7, "{rows:?}");
    let names: Vec<&str> = rows.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "table3-original",
            "table3-wp30",
            "table3-wp50",
            "table3-wp70",
            "table3-depth30",
            "table3-depth50",
            "table3-depth70"
        ]
    );
    let params: Vec<u64> = rows.iter().map(|r| r["params"].as_u64().unwrap()).collect();
    for (n, p) in names.iter().zip(&params) {
        assert_eq!(*p, planned_params(n), "{n}: params must equal the plan's count");
    }
    // Pruned rows are smaller than the original, and each series decreases with the ratio.
    assert!(params[1..].iter().all(|&p| p < params[0]), "{params:?}");
    assert!(params[1] > params[2] && params[2] > params[3], "{params:?}");
    assert!(params[4] > params[5] && params[5] > params[6], "{params:?}");
    assert_eq!(rows[6]["decoder_layers"], 9);
    for r in rows {
        let name = r["name"].as_str().unwrap();
        let lat = r["latency"]["median_ms"].as_f64().unwrap();
        let p90 = r["latency"]["p90_ms"].as_f64().unwrap();
        assert!(lat > 0.0 && p90 >= lat, "{name}: {lat} / {p90}");
        assert_eq!(r["latency"]["samples_ms"].as_array().unwrap().len(), 3);
        assert!((r["hz"].as_f64().unwrap() - 1e3 / lat).abs() < 1e-6);
        let floor = r["floor"]["total_ms"].as_f64().unwrap();
        assert!(floor > 0.0, "{name}: floor {floor}");
        let f = r["fraction_of_floor"].as_f64().unwrap();
        assert!(f > 0.0 && f < 1.5, "{name}: fraction of floor {f}");
        assert!(
            r["flops_128"].as_u64().unwrap() > 0 && r["flops_seq"].as_u64().unwrap() > r["flops_128"].as_u64().unwrap()
        );
        assert_eq!(r["phases"]["decode_ms"].as_array().unwrap().len(), 6);
        assert!(r["phases"]["prefill_ms"].as_f64().unwrap() > 0.0);
        assert!(r["speedup"].as_f64().unwrap() > 0.0);
        assert_eq!(r["last_tokens"].as_array().unwrap().len(), 7);
        assert!(r["paper"]["latency_ms"].as_f64().unwrap() > 100.0, "{name}: the paper's figures");
    }
    assert_eq!(rows[0]["speedup"].as_f64().unwrap(), 1.0);

    let bytes = std::fs::read(&png).expect("the plot was written");
    assert!(bytes.len() > 1000, "PNG of {} bytes", bytes.len());
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn synthetic_on_a_bad_path_is_a_clear_error() {
    let out = bench().args(["synthetic", "/nonexistent/config.json", "--device", "cpu"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("error:") && err.contains("/nonexistent/config.json"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    // The flag form, and a directory instead of a file.
    let tmp = tempfile::tempdir().unwrap();
    let out = bench().arg("--synthetic").arg(tmp.path()).args(["--device", "cpu"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("directory") && !err.contains("panicked"), "{err}");
    // Nothing to do.
    let out = bench().output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing to measure"));
}

/// `vla-bench gemm` times the CUDA tiles: on the CPU, or with a malformed shape, a clear error.
#[test]
fn gemm_refuses_the_cpu_and_bad_shapes_clearly() {
    for (args, want) in [
        (&["gemm", "--device", "cpu"][..], "--device cuda"),
        (&["gemm", "--shape", "280x4096", "--device", "cuda"][..], "--shape 280x4096"),
        (&["gemm", "--shape", "280x4096x4096:triple"][..], "optionally :dual"),
    ] {
        let out = bench().args(args).output().unwrap();
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("error:") && err.contains(want) && !err.contains("panicked"), "{args:?}: {err}");
    }
}

#[test]
fn synthetic_tiny_config_runs_on_cpu() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("tiny.json");
    let c = vla_tools::tiny::tiny_config(vla_tools::tiny::Variant::Pruned).unwrap();
    std::fs::write(&cfg, serde_json::to_string(&c).unwrap()).unwrap();
    let md = tmp.path().join("out.md");
    let out = bench()
        .args(["--device", "cpu", "--runs", "2", "--warmup", "0", "--json", "-", "--synthetic"])
        .arg(&cfg)
        .arg("--markdown")
        .arg(&md)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let r = &v["rows"][0];
    assert_eq!(r["decoder_layers"], 3);
    assert_eq!(r["seq_len"], 256 + 24);
    assert!(r["floor"]["total_ms"].as_f64().unwrap() > 0.0);
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(text.contains("% of floor") && text.contains("decode 6"), "{text}");
}
