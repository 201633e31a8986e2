//! The command lines, run as a user would: `vla inspect`, `vla run --json`, `vla demo` (with its DWIP part),
//! `vla-tools make-tiny` and `make-llama-tokenizer`, `vla-prune dwip` (a recipe it cannot run),
//! `vla run --device cuda` without a GPU.

use std::path::Path;
use std::process::Command;

fn vla() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vla"))
}

fn stdout_of(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run binary");
    assert!(out.status.success(), "{:?} failed: {}", cmd, String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("utf-8 stdout")
}

/// The tiny model written by `vla-tools make-tiny` into `dir/tiny`.
fn make_tiny(dir: &Path) -> std::path::PathBuf {
    let model = dir.join("tiny");
    let st = Command::new(env!("CARGO_BIN_EXE_vla-tools")).args(["make-tiny", "--out"]).arg(&model).status().unwrap();
    assert!(st.success());
    model
}

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("workspace root")
}

#[test]
fn inspect_openvla_7b_config_counts_every_parameter() {
    let cfg = repo().join("configs/openvla-7b.json");
    let text = stdout_of(vla().args(["inspect", "--config"]).arg(&cfg));
    assert!(text.contains("7,541,237,184"), "{text}");
    let v: serde_json::Value =
        serde_json::from_str(&stdout_of(vla().args(["inspect", "--json", "--config"]).arg(&cfg))).unwrap();
    assert_eq!(v["total_params"], 7_541_237_184u64);
    assert_eq!(v["decoder_layers"], 32);
    let m = v["modules"].as_array().unwrap();
    let get = |name: &str| m.iter().find(|r| r["module"] == name).unwrap()["params"].as_u64().unwrap();
    assert_eq!(get("vision_backbone.featurizer"), 303_230_976);
    assert_eq!(get("vision_backbone.fused_featurizer"), 427_680_704);
    assert_eq!(get("projector"), 71_385_600);
    assert_eq!(get("language_model.model.layers.17"), 202_383_360);
}

#[test]
fn run_json_prints_exactly_one_object_and_demo_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let model = make_tiny(tmp.path());
    let image = repo().join("tests/golden/images/scene_256.png");
    let out = stdout_of(
        vla()
            .args(["run", "--json", "--instruction", "open the top drawer of the cabinet", "--model"])
            .arg(&model)
            .arg("--image")
            .arg(&image),
    );
    assert_eq!(out.trim().lines().count(), 1, "{out}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["tokens"].as_array().unwrap().len(), 7);
    assert_eq!(v["action"].as_array().unwrap().len(), 7);
    assert!(v["action"].as_array().unwrap().iter().all(|x| x.as_f64().is_some_and(f64::is_finite)));

    // A wrong key is a clean error listing the available ones, with a non-zero exit.
    let bad = vla()
        .args(["run", "--unnorm-key", "bridge_orig", "--instruction", "x", "--model"])
        .arg(&model)
        .arg("--image")
        .arg(&image)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("bridge_orig") && err.contains("libero_spatial"), "{err}");

    let demo = stdout_of(vla().args(["demo", "--json", "--cache"]).arg(tmp.path().join("cache")));
    assert_eq!(demo.trim().lines().count(), 1, "{demo}");
    let v: serde_json::Value = serde_json::from_str(demo.trim()).unwrap();
    assert_eq!(v["tokens"].as_array().unwrap().len(), 7);
    // The demo also prunes the tiny model with the tiny-demo recipe (DLP, then WP to the target).
    let p = &v["pruned"];
    assert_eq!(p["recipe"], "tiny-demo");
    assert_eq!(p["cached"], false);
    assert_eq!(p["tokens"].as_array().unwrap().len(), 7);
    assert_eq!(p["action"].as_array().unwrap().len(), 7);
    assert_eq!((p["original_decoder_layers"].as_u64(), p["decoder_layers"].as_u64()), (Some(4), Some(3)));
    let (n0, n1, t) = (
        p["original_parameters"].as_f64().unwrap(),
        p["parameters"].as_f64().unwrap(),
        p["target_params"].as_f64().unwrap(),
    );
    assert!(n1 < n0 && ((n1 - t) / t).abs() <= 0.005, "{p}");
    assert!(p["time_per_action_ms"].as_f64().unwrap() > 0.0);
    let pruned_dir = std::path::PathBuf::from(p["model"].as_str().unwrap());
    assert!(pruned_dir.join("config.json").exists() && pruned_dir.starts_with(tmp.path().join("cache")));
    // A second run reuses the pruned model.
    let again: serde_json::Value =
        serde_json::from_str(stdout_of(vla().args(["demo", "--json", "--cache"]).arg(tmp.path().join("cache"))).trim())
            .unwrap();
    assert_eq!(again["pruned"]["cached"], true);
    assert_eq!(again["pruned"]["tokens"], p["tokens"]);
}

/// `vla run --device cuda` where there is no usable GPU (CI, a laptop) is a clear error with a
/// non-zero exit, never a panic; without the `cuda` feature it names the feature. Where a GPU is
/// there (a `--features cuda` build on the device machine) the run must succeed instead.
#[test]
fn run_on_a_missing_gpu_is_a_clean_error() {
    let tmp = tempfile::tempdir().unwrap();
    let model = make_tiny(tmp.path());
    let image = repo().join("tests/golden/images/scene_256.png");
    for dev in ["cuda", "cuda:4096"] {
        let out = vla()
            .args(["run", "--json", "--device", dev, "--instruction", "open the drawer", "--model"])
            .arg(&model)
            .arg("--image")
            .arg(&image)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{dev}: {err}");
        if out.status.success() {
            // Only a real GPU may succeed, and only at ordinal 0.
            assert!(cfg!(feature = "cuda") && dev == "cuda", "{dev} succeeded: {err}");
            let v: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
            assert_eq!(v["tokens"].as_array().map(Vec::len), Some(7));
            continue;
        }
        assert_eq!(out.status.code(), Some(1), "{dev}: {err}");
        assert!(out.stdout.is_empty(), "{dev}: an error prints no action");
        let want = if cfg!(feature = "cuda") {
            if dev == "cuda" {
                "cuda:0"
            } else {
                "cuda:4096"
            }
        } else {
            "--features cuda"
        };
        assert!(err.contains(want), "{dev}: {err}");
    }
}

/// `vla-tools make-llama-tokenizer` on a missing or foreign file: a clear error naming the file (and
/// the constant it looked for), exit 1, no panic, nothing written.
#[test]
fn make_llama_tokenizer_rejects_a_foreign_file() {
    let tmp = tempfile::tempdir().unwrap();
    let foreign = tmp.path().join("other.js");
    std::fs::write(&foreign, "export default {}\n").unwrap();
    let out_dir = tmp.path().join("tok");
    for (input, want) in [(tmp.path().join("missing.js"), "missing.js"), (foreign, "llama_vocab_base64")] {
        let out = Command::new(env!("CARGO_BIN_EXE_vla-tools"))
            .args(["make-llama-tokenizer", "--from-js"])
            .arg(&input)
            .arg("--out")
            .arg(&out_dir)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(!err.contains("panicked") && err.contains(want), "{err}");
        assert!(!out_dir.exists(), "nothing is written on an error");
    }
}

fn vla_prune() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vla-prune"))
}

#[test]
fn dwip_refuses_a_recipe_it_cannot_run() {
    let tmp = tempfile::tempdir().unwrap();
    let recipe = tmp.path().join("empty.toml");
    std::fs::write(&recipe, "name = \"empty\"\n").unwrap();
    let calib = tmp.path().join("calib.json");
    std::fs::write(
        &calib,
        r#"{"schema": "vla-prune-calib/1", "seed": 0, "n": 0, "source": {}, "samples": [], "heldout": []}"#,
    )
    .unwrap();
    let out = vla_prune()
        .args(["dwip", "--recipe"])
        .arg(&recipe)
        .arg("--model")
        .arg(tmp.path().join("no-model"))
        .arg("--calib")
        .arg(&calib)
        .arg("--out")
        .arg(tmp.path().join("out"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("empty.toml") && err.contains("nothing to prune"), "{err}");
    assert!(!tmp.path().join("out").exists());
}

#[test]
fn dlp_rejects_an_unknown_device_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let out = vla_prune()
        .args(["dlp", "--device", "gpu7", "--model"])
        .arg(tmp.path().join("no-model"))
        .arg("--calib")
        .arg(tmp.path().join("no-calib.json"))
        .arg("--out")
        .arg(tmp.path().join("out"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("gpu7"), "{err}");
    assert!(!tmp.path().join("out").exists());
}

/// `wp` and `dwip` check `--device` before reading anything; without the `cuda` feature, `cuda`
/// is refused with the reason.
#[test]
fn wp_and_dwip_check_the_device_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let recipe = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/recipes/tiny-demo.toml");
    for (args, want) in [
        (vec!["wp", "--ratio", "0.3", "--device", "tpu"], "tpu"),
        (vec!["dwip", "--device", "gpu7", "--recipe", recipe.to_str().unwrap()], "gpu7"),
        #[cfg(not(feature = "cuda"))]
        (vec!["dwip", "--device", "cuda", "--recipe", recipe.to_str().unwrap()], "--features cuda"),
    ] {
        let out = vla_prune()
            .args(&args)
            .arg("--model")
            .arg(tmp.path().join("no-model"))
            .arg("--calib")
            .arg(tmp.path().join("no-calib.json"))
            .arg("--out")
            .arg(tmp.path().join("out"))
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!tmp.path().join("out").exists());
    }
}

/// `dwip --fallback-best`: with τ = 1 no merge of the random tiny model is accepted, so DLP stops
/// short of its depth; the flag makes every pass apply its best candidate instead (how the 7B run
/// on synthetic weights reaches its target).
#[test]
fn dwip_fallback_best_reaches_the_depth_tau_alone_refuses() {
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("tiny");
    let tools = || Command::new(env!("CARGO_BIN_EXE_vla-tools"));
    assert!(tools().args(["make-tiny", "--out"]).arg(&model).status().unwrap().success());
    assert!(tools()
        .args(["make-manifest", "--n", "3", "--out"])
        .arg(tmp.path().join("frames"))
        .status()
        .unwrap()
        .success());
    let calib = tmp.path().join("calib.json");
    assert!(vla_prune()
        .args(["calib", "--n", "2", "--heldout", "1", "--manifest"])
        .arg(tmp.path().join("frames/manifest.jsonl"))
        .arg("--out")
        .arg(&calib)
        .status()
        .unwrap()
        .success());
    let recipe = tmp.path().join("strict.toml");
    std::fs::write(
        &recipe,
        "name = \"strict\"\n[[depth]]\nmethod = \"dlp\"\nlayers = 1\nprotected = [0, -1]\ntau = 1.0\nalpha = 0.5\n",
    )
    .unwrap();
    let removed = |extra: &[&str], out: &str| -> (u64, serde_json::Value) {
        let text = stdout_of(
            vla_prune()
                .args(["dwip", "--json", "--recipe"])
                .arg(&recipe)
                .arg("--model")
                .arg(&model)
                .arg("--calib")
                .arg(&calib)
                .arg("--out")
                .arg(tmp.path().join(out))
                .args(extra),
        );
        let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
        (v["depth"][0]["removed"].as_u64().unwrap(), v)
    };
    let (strict, _) = removed(&[], "strict-out");
    assert_eq!(strict, 0, "τ = 1 accepted a merge of random layers");
    let (fallback, v) = removed(&["--fallback-best"], "fallback-out");
    assert_eq!(fallback, 1, "{v}");
    assert_eq!(v["decoder_layers"], 3, "{v}");
}

/// `vla-tools make-kernel-cache`: an unknown architecture is a clean error; a known one compiles
/// every module into the folder without a GPU (libnvrtc from `VLA_NVRTC_LIB`, as CI installs it),
/// and a second run finds them all cached. Needs the `cuda` feature and libnvrtc: CI runs it.
#[cfg(feature = "cuda")]
#[test]
fn make_kernel_cache_fills_a_cache_without_a_gpu() {
    let tmp = tempfile::tempdir().unwrap();
    let tools = || Command::new(env!("CARGO_BIN_EXE_vla-tools"));
    let out = tools().args(["make-kernel-cache", "--arch", "sm_99", "--out"]).arg(tmp.path()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("unknown architecture sm_99") && err.contains("sm_87"), "{err}");
    let first = stdout_of(tools().args(["make-kernel-cache", "--arch", "sm_80", "--out"]).arg(tmp.path()));
    let modules: usize = first.split_whitespace().nth(1).and_then(|n| n.parse().ok()).unwrap_or(0);
    assert!(modules > 0 && first.contains("(0 already cached)"), "{first}");
    let cubins = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter(|e| e.as_ref().is_ok_and(|e| e.path().extension().is_some_and(|x| x == "cubin")))
        .count();
    assert_eq!(cubins, modules, "{first}");
    let again = stdout_of(tools().args(["make-kernel-cache", "--arch", "sm_80", "--out"]).arg(tmp.path()));
    assert!(again.contains(&format!("({modules} already cached)")), "{again}");
}
