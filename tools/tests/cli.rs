//! The command lines, run as a user would: `vla inspect`, `vla run --json`, `vla demo`, `vla-tools make-tiny`.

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

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("workspace root")
}

#[test]
fn inspect_openvla_7b_config_counts_every_parameter() {
    let cfg = repo().join("configs/openvla-7b.json");
    let text = stdout_of(vla().args(["inspect", "--config"]).arg(&cfg));
    assert!(text.contains("7,541,237,184"), "{text}");
    let v: serde_json::Value = serde_json::from_str(&stdout_of(vla().args(["inspect", "--json", "--config"]).arg(&cfg))).unwrap();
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
    let model = tmp.path().join("tiny");
    let st = Command::new(env!("CARGO_BIN_EXE_vla-tools")).args(["make-tiny", "--out"]).arg(&model).status().unwrap();
    assert!(st.success());
    let image = repo().join("tests/golden/images/scene_256.png");
    let out = stdout_of(
        vla().args(["run", "--json", "--instruction", "open the top drawer of the cabinet", "--model"]).arg(&model).arg("--image").arg(&image),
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
    let v: serde_json::Value = serde_json::from_str(demo.trim()).unwrap();
    assert_eq!(v["tokens"].as_array().unwrap().len(), 7);
}
