//! The combined DWIP pipeline (`vla_tools::prune::dwip`, `vla-prune dwip`) on the tiny model with
//! `configs/recipes/tiny-demo.toml`: DLP merges one adjacent pair, then WP prunes the middle layer with
//! the ratio solved for the recipe's parameter target. Checks that the output loads in the runtime,
//! that its parameter count equals the planned one (and the data-free plan's) and is within the
//! tolerance of the target, that the `dwip` block lists both stages with their decisions, that the
//! written weights are the merge of the original layers sliced to the recorded heads and channels, that
//! no intermediate checkpoint is left behind, that a target the unpruned model already nearly meets caps
//! the depth stage, and that a recipe the pipeline cannot run is refused before anything is written.

use std::path::{Path, PathBuf};

use half::bf16;
use serde_json::{json, Value};
use vla_runtime::policy::open_checkpoint;
use vla_runtime::{Device, Policy};
use vla_tools::prune::calib::{self, CalibSet};
use vla_tools::prune::dwip::{dwip, DwipOptions};
use vla_tools::prune::plan_recipe;
use vla_tools::prune::recipe::Recipe;
use vla_tools::tiny::{write_tiny, Variant};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A calibration set of `n` frames (PNG example frames, 3 tasks, random actions).
fn calib_set(dir: &Path, n: usize) -> CalibSet {
    let m = vla_tools::sample::write_manifest(dir, 8, 64, 48, 5).unwrap();
    let frames = calib::read_manifest(&m, false).unwrap();
    calib::build(&frames, n, 0, 1, json!({"kind": "jsonl"})).unwrap()
}

fn tiny_recipe() -> Recipe {
    Recipe::load(&repo().join("configs/recipes/tiny-demo.toml")).unwrap()
}

/// The tests of this file run one at a time: they share the process id that names temporary folders.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn quiet() -> DwipOptions {
    DwipOptions { progress: false, ..DwipOptions::default() }
}

fn leftover_temp_dirs() -> Vec<String> {
    let prefix = format!("vla-prune-dwip-{}-", std::process::id());
    std::fs::read_dir(std::env::temp_dir())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect()
}

fn f32s(t: &vla_runtime::checkpoint::TensorRef) -> Vec<f32> {
    t.to_f32_vec()
}

#[test]
fn tiny_demo_recipe_prunes_depth_then_width_to_the_target() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("tiny");
    write_tiny(&model, 0, Variant::Dense).unwrap();
    let c = calib_set(tmp.path(), 2);
    let recipe = tiny_recipe();
    let out = tmp.path().join("dwip");
    let r = dwip(&recipe, &model, &c, &out, &quiet()).unwrap();

    // Loads in the runtime and predicts an action.
    let mut p = Policy::load(&out, Device::Cpu).unwrap();
    let a = p.predict(&vla_tools::sample::example_frame(320, 240, 3), "open the top drawer").unwrap();
    assert_eq!(a.tokens.len(), 7);
    assert!(a.values.iter().all(|v| v.is_finite()));

    // Parameter count: written = planned = the data-free plan (one prunable layer, uniform allocator),
    // within 0.5 % of the target.
    let (cfg_out, spec_out, ck_out) = open_checkpoint(&out).unwrap();
    assert_eq!(ck_out.num_params(), r.total_parameters);
    assert_eq!(r.total_parameters, r.planned_parameters);
    let (plan, _, _) = plan_recipe(&recipe, Some(&model.join("config.json"))).unwrap();
    assert_eq!(r.planned_parameters, plan.pruned.total_params);
    assert_eq!(r.data_free_plan_parameters, Some(plan.pruned.total_params));
    let target = recipe.width.as_ref().unwrap().target_params.unwrap();
    assert_eq!(r.target_params, Some(target));
    let err = (r.total_parameters as f64 - target) / target;
    assert!(err.abs() <= 0.005, "{} vs {target}: {err}", r.total_parameters);
    assert!(r.total_parameters < r.base_parameters);

    // Depth then width: 4 → 3 layers, the middle one a merge of original layers 1 and 2 and narrower.
    assert_eq!(spec_out.llm.layers.len(), 3);
    assert_eq!(r.depth.len(), 1);
    assert_eq!((r.depth[0].removed, r.depth[0].layers_after), (1, 3));
    let mid = spec_out.llm.layers[1];
    assert!(mid.num_heads < 4 && mid.intermediate < 344, "{mid:?}");
    assert_eq!((spec_out.llm.layers[0].num_heads, spec_out.llm.layers[2].intermediate), (4, 344));

    // The dwip block lists both stages and their decisions.
    let raw: Value = serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    let dw = &raw["dwip"];
    assert_eq!(dw["recipe"]["name"], "tiny-demo");
    let d = &dw["decisions"];
    assert_eq!(d["pipeline"], "dwip");
    assert_eq!(d["planned_parameters"], r.total_parameters);
    assert_eq!(dw["total_parameters"], r.total_parameters);
    let depth = d["depth"].as_array().unwrap();
    assert_eq!(depth.len(), 1);
    assert_eq!(depth[0]["method"], "dlp");
    assert_eq!(depth[0]["details"]["alpha"], 0.5);
    let merged = depth[0]["details"]["merged"].as_array().unwrap();
    assert_eq!(merged.len(), 1);
    assert_eq!((merged[0]["lower_original"].as_u64(), merged[0]["upper_original"].as_u64()), (Some(1), Some(2)));
    let cos = merged[0]["cos"].as_f64().unwrap();
    assert!(cos.is_finite() && cos <= 1.0 + 1e-9, "{cos}");
    assert_eq!(d["depth_layers"], json!([0, 1, 3]));
    let w = &d["width"];
    assert_eq!(w["method"], "WP");
    let ratios: Vec<f64> = w["per_layer_ratio"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert_eq!(ratios.len(), 3);
    assert_eq!((ratios[0], ratios[2]), (0.0, 0.0));
    assert!(ratios[1] > 0.0 && (ratios[1] - w["ratio_mean"].as_f64().unwrap()).abs() < 1e-12);
    assert!(w["closed_form_ratio"].as_f64().is_some());
    let wl = &w["layers"][1];
    let kept_heads: Vec<usize> = serde_json::from_value(wl["kept_heads"].clone()).unwrap();
    let kept_ch: Vec<usize> = serde_json::from_value(wl["kept_channels"].clone()).unwrap();
    assert_eq!(kept_heads.len(), mid.num_heads);
    assert_eq!(kept_ch.len(), mid.intermediate);
    let dcfg = cfg_out.dwip.as_ref().unwrap();
    let src: Vec<(usize, f64)> = dcfg.layers[1].source.iter().map(|s| (s.layer, s.coef)).collect();
    assert_eq!(src, vec![(1, 0.5), (2, 0.5)]);
    let side: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dwip_kept_indices.json")).unwrap()).unwrap();
    assert_eq!(side["layers"]["dwip.layers.1.kept_heads"], json!(kept_heads));
    assert_eq!(side["layers"]["dwip.layers.1.kept_channels"], json!(kept_ch));

    // The weights: layer 1 = bf16(0.5·W1 + 0.5·W2) restricted to the kept heads / channels.
    let (_, spec_in, ck_in) = open_checkpoint(&model).unwrap();
    let (hd, hidden) = (spec_in.llm.head_dim, spec_in.llm.hidden);
    let l = "language_model.model.layers";
    let merged_of = |suffix: &str| -> Vec<f32> {
        let a = f32s(ck_in.get(&format!("{l}.1.{suffix}")).unwrap());
        let b = f32s(ck_in.get(&format!("{l}.2.{suffix}")).unwrap());
        a.iter().zip(&b).map(|(x, y)| bf16::from_f32(0.5 * x + 0.5 * y).to_f32()).collect()
    };
    let q = merged_of("self_attn.q_proj.weight");
    let q_out = f32s(ck_out.get(&format!("{l}.1.self_attn.q_proj.weight")).unwrap());
    let want: Vec<f32> = kept_heads.iter().flat_map(|&h| q[h * hd * hidden..(h + 1) * hd * hidden].to_vec()).collect();
    assert_eq!(q_out, want);
    let down = merged_of("mlp.down_proj.weight");
    let f = spec_in.llm.layers[1].intermediate;
    let down_out = f32s(ck_out.get(&format!("{l}.1.mlp.down_proj.weight")).unwrap());
    let want: Vec<f32> =
        (0..hidden).flat_map(|r| kept_ch.iter().map(move |&c| (r, c))).map(|(r, c)| down[r * f + c]).collect();
    assert_eq!(down_out, want);
    // Protected layer 2 of the output is the original layer 3, byte for byte.
    assert_eq!(
        ck_out.get(&format!("{l}.2.mlp.up_proj.weight")).unwrap().bytes(),
        ck_in.get(&format!("{l}.3.mlp.up_proj.weight")).unwrap().bytes()
    );

    // The report, and no intermediate checkpoint left behind.
    let rep: Value = serde_json::from_str(&std::fs::read_to_string(out.join("prune_report.json")).unwrap()).unwrap();
    assert_eq!(rep["pruned"]["total_params"], r.total_parameters);
    assert!(std::fs::read_to_string(out.join("prune_report.md")).unwrap().contains("Depth stage 0"));
    assert_eq!(leftover_temp_dirs(), Vec::<String>::new());
}

#[test]
fn a_target_the_model_nearly_meets_caps_the_depth_stage() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("tiny");
    write_tiny(&model, 0, Variant::Dense).unwrap();
    let c = calib_set(tmp.path(), 2);
    // 10.70 M: the unpruned 10,733,472 is already within 0.5 % above it, removing one layer
    // (10,535,584) would overshoot the band below it, so the depth stage removes nothing and WP on the
    // two middle layers closes the gap.
    let text = std::fs::read_to_string(repo().join("configs/recipes/tiny-demo.toml"))
        .unwrap()
        .replace("target_params = 10.44e6", "target_params = 10.70e6");
    let recipe = Recipe::parse(&text, &repo().join("configs/recipes/tiny-capped.toml")).unwrap();
    let out = tmp.path().join("capped");
    let r = dwip(&recipe, &model, &c, &out, &quiet()).unwrap();
    assert!(r.depth[0].capped_by_target);
    assert_eq!((r.depth[0].requested, r.depth[0].removed), (1, 0));
    assert_eq!(r.decoder_layers, 4);
    assert!(r.target_error.unwrap().abs() <= 0.005, "{:?}", r.target_error);
    assert!(r.total_parameters < r.base_parameters, "WP still prunes towards the target");
    Policy::load(&out, Device::Cpu).unwrap();
}

#[test]
fn a_recipe_the_pipeline_cannot_run_writes_nothing() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("tiny");
    write_tiny(&model, 0, Variant::Dense).unwrap();
    let c = calib_set(tmp.path(), 2);
    let text = std::fs::read_to_string(repo().join("configs/recipes/tiny-demo.toml")).unwrap();
    let bad = text.replace("round_mlp_to = 8", "round_mlp_to = 8\nimportance = \"param_mix\"");
    let recipe = Recipe::parse(&bad, Path::new("configs/recipes/bad.toml")).unwrap();
    let out = tmp.path().join("never");
    let e = dwip(&recipe, &model, &c, &out, &quiet()).unwrap_err().to_string();
    assert!(e.contains("width.importance") && e.contains("bad.toml"), "{e}");
    assert!(!out.exists());
    // Iterative WP runs: two steps, both recorded, same parameter count as one shot.
    let two = Recipe::parse(
        &text.replace("round_mlp_to = 8", "round_mlp_to = 8\niterative_steps = 2"),
        Path::new("two.toml"),
    )
    .unwrap();
    let one = Recipe::parse(&text, Path::new("one.toml")).unwrap();
    let (o2, o1) = (tmp.path().join("two"), tmp.path().join("one"));
    let r2 = dwip(&two, &model, &c, &o2, &quiet()).unwrap();
    let r1 = dwip(&one, &model, &c, &o1, &quiet()).unwrap();
    assert_eq!(r2.total_parameters, r1.total_parameters);
    let raw: Value = serde_json::from_str(&std::fs::read_to_string(o2.join("config.json")).unwrap()).unwrap();
    let w = &raw["dwip"]["decisions"]["width"];
    assert_eq!(w["iterative_steps"], 2);
    assert_eq!(w["step_losses"].as_array().map(|a| a.len()), Some(2));
    // A depth-only target that the depth stage cannot reach is refused before writing too.
    let depth_only = "[[depth]]\nmethod = \"dlp\"\ntarget_params = 9.0e6\nprotected = [0, -1]\ntau = 0.0\n";
    let recipe = Recipe::parse(depth_only, Path::new("configs/recipes/depth-only.toml")).unwrap();
    let e = dwip(&recipe, &model, &c, &out, &quiet()).unwrap_err().to_string();
    assert!(e.contains("non-protected") || e.contains("target"), "{e}");
    assert!(!out.exists());
}
