//! The pruning tool's checkpoint surgery on the tiny model, and its plans on OpenVLA-7B shapes.
//!
//! * a merge with α = 0 is exactly "drop the upper layer" (same tensors, tokens and hidden states);
//!   α = 1 is "drop the lower layer";
//! * width ratio 0 (and no depth operation) is the identity;
//! * every output loads in the runtime (`open_checkpoint` + `Policy::load`), its parameter count
//!   equals the plan's, its tensors outside the decoder layers are byte-identical to the input's;
//! * explicit head/channel slicing reproduces the tiny generator's own pruned variant byte for byte;
//! * a failed surgery leaves no output and no temporary folder;
//! * the recipes of `configs/recipes/` plan to the paper's parameter counts (Tables I, III, IV).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use half::bf16;
use serde_json::{json, Value};
use vla_runtime::checkpoint::Checkpoint;
use vla_runtime::policy::open_checkpoint;
use vla_runtime::schema::LLM;
use vla_runtime::{Device, Policy};
use vla_tools::prune::plan::{Allocation, AllocatorKind, Protected, WidthAmount, WidthStage, PAPER_TOKENS};
use vla_tools::prune::recipe::Recipe;
use vla_tools::prune::surgery::{
    write_pruned, ApplyOptions, DepthOp, OutLayer, SurgeryPlan, Term, WriteOptions, KEPT_INDICES_FILE, REPORT_JSON,
    REPORT_MD,
};
use vla_tools::prune::{apply, apply_options_from_recipe, plan_recipe};
use vla_tools::sample::example_frame;
use vla_tools::tiny::{write_tiny, Variant};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tiny(dir: &Path, variant: Variant) -> PathBuf {
    let p = dir.join(format!("tiny-{variant:?}").to_lowercase());
    write_tiny(&p, 0, variant).unwrap();
    p
}

fn quiet() -> WriteOptions {
    WriteOptions { progress: false, ..WriteOptions::default() }
}

fn ops(protected: Protected, ops: Vec<DepthOp>, width: Option<WidthStage>) -> ApplyOptions {
    ApplyOptions { depth_protected: protected, ops, merge_norms: true, width, tokens: PAPER_TOKENS }
}

fn uniform_width(r: f64, round: usize, protected: Protected) -> WidthStage {
    WidthStage {
        amount: WidthAmount::Ratio(r),
        allocation: Allocation { kind: AllocatorKind::Uniform, ..Allocation::default() },
        round_mlp_to: round,
        protected,
        similarities: None,
    }
}

/// Every tensor's bytes, by name.
fn tensor_bytes(dir: &Path) -> BTreeMap<String, (String, Vec<usize>, Vec<u8>)> {
    let ck = Checkpoint::open(dir).unwrap();
    ck.tensors
        .values()
        .map(|t| (t.name.clone(), (format!("{:?}", t.dtype), t.shape.clone(), t.bytes().to_vec())))
        .collect()
}

fn config(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap()
}

const INSTRUCTIONS: [&str; 3] =
    ["pick up the black bowl and place it on the plate", "open the top drawer", "put the cream cheese in the bowl"];

/// Tokens and final hidden states of a model on three frames.
fn outputs(dir: &Path) -> Vec<(Vec<u32>, Vec<f32>)> {
    let mut p = Policy::load(dir, Device::Cpu).unwrap();
    INSTRUCTIONS
        .iter()
        .enumerate()
        .map(|(i, instr)| {
            let img = example_frame(320, 240, i as u64);
            let r = p.predict_detailed(&img, instr, true).unwrap();
            assert_eq!(r.action.tokens.len(), 7);
            (r.action.tokens, r.generation.hidden)
        })
        .collect()
}

fn assert_same_outputs(a: &Path, b: &Path) {
    let (x, y) = (outputs(a), outputs(b));
    for (i, ((ta, ha), (tb, hb))) in x.iter().zip(&y).enumerate() {
        assert_eq!(ta, tb, "frame {i}: tokens of {} vs {}", a.display(), b.display());
        assert_eq!(ha.len(), hb.len());
        let max = ha.iter().zip(hb).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(max == 0.0, "frame {i}: hidden states differ by up to {max}");
    }
}

fn bf16s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(2).map(|c| bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
}

fn is_layer(name: &str) -> bool {
    name.starts_with(&format!("{LLM}.layers."))
}

/// The tensors of output layer `out` equal those of input layer `inp`, byte for byte.
fn layer_equals(
    a: &BTreeMap<String, (String, Vec<usize>, Vec<u8>)>,
    out: usize,
    b: &BTreeMap<String, (String, Vec<usize>, Vec<u8>)>,
    inp: usize,
) {
    let pa = format!("{LLM}.layers.{out}.");
    let pb = format!("{LLM}.layers.{inp}.");
    let mut n = 0;
    for (k, v) in a.iter().filter(|(k, _)| k.starts_with(&pa)) {
        let kb = format!("{pb}{}", &k[pa.len()..]);
        assert_eq!(Some(v), b.get(&kb), "{k} vs {kb}");
        n += 1;
    }
    assert_eq!(n, 9);
}

#[test]
fn merge_with_alpha_zero_equals_dropping_the_upper_layer() {
    let tmp = tempfile::tempdir().unwrap();
    let base = tiny(tmp.path(), Variant::Dense);
    // The tiny model has 4 layers; with {0, 1, last} protected no adjacent pair is free, so this test
    // protects only the first and the last layer.
    let prot = Protected(vec![0, -1]);
    let merged = tmp.path().join("merged");
    let dropped = tmp.path().join("dropped");
    let m = apply(
        &base,
        &merged,
        &ops(prot.clone(), vec![DepthOp::Merge { lower: 1, upper: 2, alpha: 0.0 }], None),
        json!({}),
        &quiet(),
    )
    .unwrap();
    let d = apply(&base, &dropped, &ops(prot.clone(), vec![DepthOp::Drop(2)], None), json!({}), &quiet()).unwrap();
    assert_eq!((m.decoder_layers, d.decoder_layers), (3, 3));
    assert_eq!(m.total_parameters, d.total_parameters);

    let (tb, tm, td) = (tensor_bytes(&base), tensor_bytes(&merged), tensor_bytes(&dropped));
    assert_eq!(tm, td, "α = 0 merge and drop must write the same tensors");
    // ... and "dropping it" means: layers 0, 1, 3 of the input, renumbered 0, 1, 2.
    for (out, inp) in [(0, 0), (1, 1), (2, 3)] {
        layer_equals(&td, out, &tb, inp);
    }
    assert_same_outputs(&merged, &dropped);

    // The provenance says what happened: layer 1 = 1.0·L1 + 0.0·L2.
    let c = config(&merged);
    assert_eq!(c["text_config"]["num_hidden_layers"], 3);
    assert_eq!(c["dwip"]["layers"][1]["source"], json!([{"layer": 1, "coef": 1.0}, {"layer": 2, "coef": 0.0}]));
    assert_eq!(c["dwip"]["layers"][2]["source"], json!([{"layer": 3, "coef": 1.0}]));
    assert_eq!(
        c["dwip"]["decisions"]["depth"]["decisions"][0],
        json!({"op": "merge", "lower": 1, "upper": 2, "alpha": 0.0})
    );
    assert_eq!(config(&dropped)["dwip"]["layers"][1]["source"], json!([{"layer": 1, "coef": 1.0}]));

    // α = 1 is "drop the lower layer" (norms merged too, so the upper layer's gains come along).
    let m1 = tmp.path().join("merged-a1");
    apply(
        &base,
        &m1,
        &ops(prot.clone(), vec![DepthOp::Merge { lower: 1, upper: 2, alpha: 1.0 }], None),
        json!({}),
        &quiet(),
    )
    .unwrap();
    let t1 = tensor_bytes(&m1);
    for (out, inp) in [(0, 0), (1, 2), (2, 3)] {
        layer_equals(&t1, out, &tb, inp);
    }

    // Default protection refuses to touch layers 0, 1 and the last.
    let e = apply(
        &base,
        &tmp.path().join("x"),
        &ops(Protected::paper(), vec![DepthOp::Merge { lower: 2, upper: 3, alpha: 0.5 }], None),
        json!({}),
        &quiet(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("layer 3 is protected"), "{e}");
    assert!(!tmp.path().join("x").exists());
}

#[test]
fn merge_interpolates_linears_and_norms_in_f32() {
    let tmp = tempfile::tempdir().unwrap();
    let base = tiny(tmp.path(), Variant::Dense);
    let prot = Protected(vec![0, -1]);
    let tb = tensor_bytes(&base);
    for merge_norms in [true, false] {
        let out = tmp.path().join(format!("m-{merge_norms}"));
        let mut o = ops(prot.clone(), vec![DepthOp::Merge { lower: 1, upper: 2, alpha: 0.25 }], None);
        o.merge_norms = merge_norms;
        apply(&base, &out, &o, json!({}), &quiet()).unwrap();
        let t = tensor_bytes(&out);
        for suffix in [
            "self_attn.q_proj.weight",
            "mlp.down_proj.weight",
            "input_layernorm.weight",
            "post_attention_layernorm.weight",
        ] {
            let lo = bf16s(&tb[&format!("{LLM}.layers.1.{suffix}")].2);
            let up = bf16s(&tb[&format!("{LLM}.layers.2.{suffix}")].2);
            let got = bf16s(&t[&format!("{LLM}.layers.1.{suffix}")].2);
            let norm = suffix.ends_with("layernorm.weight");
            for i in 0..got.len() {
                let want =
                    if norm && !merge_norms { lo[i] } else { bf16::from_f32(0.75 * lo[i] + 0.25 * up[i]).to_f32() };
                assert_eq!(got[i], want, "{suffix}[{i}] (merge_norms {merge_norms})");
            }
        }
        let c = config(&out);
        assert_eq!(c["dwip"]["layers"][1]["source"], json!([{"layer": 1, "coef": 0.75}, {"layer": 2, "coef": 0.25}]));
        Policy::load(&out, Device::Cpu).unwrap();
    }
    // Chains multiply coefficients (no protection, to have room for a chain in 4 layers): 3 into 2,
    // then the merged layer into 1.
    let out = tmp.path().join("chain");
    apply(
        &base,
        &out,
        &ops(
            Protected::none(),
            vec![DepthOp::Merge { lower: 2, upper: 3, alpha: 0.5 }, DepthOp::Merge { lower: 1, upper: 2, alpha: 0.5 }],
            None,
        ),
        json!({}),
        &quiet(),
    )
    .unwrap();
    let c = config(&out);
    assert_eq!(c["text_config"]["num_hidden_layers"], 2);
    assert_eq!(
        c["dwip"]["layers"][1]["source"],
        json!([{"layer": 1, "coef": 0.5}, {"layer": 2, "coef": 0.25}, {"layer": 3, "coef": 0.25}])
    );
    outputs(&out);
}

#[test]
fn width_ratio_zero_is_the_identity() {
    let tmp = tempfile::tempdir().unwrap();
    for variant in [Variant::Dense, Variant::Pruned] {
        let base = tiny(tmp.path(), variant);
        let out = tmp.path().join(format!("{variant:?}-w0"));
        let o = apply(
            &base,
            &out,
            &ops(Protected::paper(), vec![], Some(uniform_width(0.0, 64, Protected::paper()))),
            json!({}),
            &quiet(),
        )
        .unwrap();
        assert_eq!(tensor_bytes(&out), tensor_bytes(&base), "{variant:?}: every tensor must be unchanged");
        assert_eq!(o.total_parameters, Checkpoint::open(&base).unwrap().num_params());
        assert_same_outputs(&base, &out);
        let c = config(&out);
        let b = config(&base);
        assert_eq!(c["text_config"], b["text_config"]);
        assert_eq!(c["norm_stats"], b["norm_stats"]);
        assert_eq!(c["vision_towers"], b["vision_towers"]);
        // Provenance composes with the input's own dwip block (the pruned variant skips layer 2).
        if variant == Variant::Pruned {
            assert_eq!(c["dwip"]["layers"][2]["source"], json!([{"layer": 3, "coef": 1.0}]));
            assert_eq!(c["dwip"]["base_checkpoint"], "tiny-dense");
        }
        // Every non-weight file of the input comes along.
        for f in ["tokenizer.json", "preprocessor_config.json", "dataset_statistics.json", "generation_config.json"] {
            assert_eq!(std::fs::read(out.join(f)).unwrap(), std::fs::read(base.join(f)).unwrap(), "{f}");
        }
    }
}

#[test]
fn recipe_output_loads_matches_the_plan_and_keeps_non_decoder_tensors() {
    let tmp = tempfile::tempdir().unwrap();
    let base = tiny(tmp.path(), Variant::Dense);
    let recipe = Recipe::load(&repo().join("configs/recipes/tiny-demo.toml")).unwrap();
    let (plan, _, _) = plan_recipe(&recipe, Some(&base.join("config.json"))).unwrap();
    assert_eq!(plan.pruned.decoder_layers, 3);
    let (_, spec, _) = open_checkpoint(&base).unwrap();
    let opts = apply_options_from_recipe(&recipe, &spec).unwrap();
    let out = tmp.path().join("tiny-demo");
    let o = apply(&base, &out, &opts, recipe.to_json(), &quiet()).unwrap();

    // Loads in the runtime; its parameter count is the plan's.
    let (_, out_spec, ck) = open_checkpoint(&out).unwrap();
    assert_eq!(ck.num_params(), plan.pruned.total_params);
    assert_eq!(o.total_parameters, plan.pruned.total_params);
    assert_eq!(out_spec.llm.layers, plan.spec().llm.layers);
    let l1 = out_spec.llm.layers[1];
    // The recipe's target (10.44 M) solves to a ratio just under 50 %: 2 of 4 heads; floor(344·(1 − r)) → 176 (×8).
    assert!((plan.layers[1].ratio - 0.5).abs() < 0.02, "{}", plan.layers[1].ratio);
    assert_eq!((l1.num_heads, l1.num_kv_heads, l1.intermediate), (2, 2, 176));
    outputs(&out);

    // Everything outside the decoder layers is byte-identical to the input.
    let (tb, to) = (tensor_bytes(&base), tensor_bytes(&out));
    let outside: Vec<_> = tb.keys().filter(|k| !is_layer(k)).collect();
    assert!(outside.len() > 50);
    for k in outside {
        assert_eq!(to.get(k), tb.get(k), "{k}");
    }
    assert_eq!(to.keys().filter(|k| !is_layer(k)).count(), tb.keys().filter(|k| !is_layer(k)).count());

    // The dwip block: widths, protection, sources, totals, recipe, decisions.
    let c = config(&out);
    let d = &c["dwip"];
    assert_eq!(c["text_config"]["num_hidden_layers"], 3);
    assert_eq!(d["num_hidden_layers"], 3);
    assert_eq!(d["total_parameters"], plan.pruned.total_params);
    assert_eq!(d["layers"][1]["num_attention_heads"], 2);
    assert_eq!(d["layers"][1]["num_key_value_heads"], 2);
    assert_eq!(d["layers"][1]["intermediate_size"], 176);
    assert_eq!(d["layers"][1]["protected"], false);
    assert_eq!(d["layers"][0]["protected"], true);
    assert_eq!(d["layers"][2]["source"], json!([{"layer": 3, "coef": 1.0}]), "the plan removes layer 2");
    assert_eq!(d["recipe"]["name"], "tiny-demo");
    assert_eq!(d["decisions"]["depth"]["decisions"][0], json!({"op": "drop", "layer": 2}));
    assert!(d["decisions"]["width"]["importance"].as_str().unwrap().contains("l2"));

    // Kept indices sidecar: ascending, the right count, and the slices are those rows/columns.
    let k: Value = serde_json::from_str(&std::fs::read_to_string(out.join(KEPT_INDICES_FILE)).unwrap()).unwrap();
    let heads: Vec<usize> = serde_json::from_value(k["layers"]["dwip.layers.1.kept_heads"].clone()).unwrap();
    let ch: Vec<usize> = serde_json::from_value(k["layers"]["dwip.layers.1.kept_channels"].clone()).unwrap();
    assert_eq!(heads.len(), 2);
    assert_eq!(ch.len(), 176);
    assert!(ch.windows(2).all(|w| w[0] < w[1]));
    let (q_in, q_out) = (
        &tb[&format!("{LLM}.layers.1.self_attn.q_proj.weight")].2,
        &to[&format!("{LLM}.layers.1.self_attn.q_proj.weight")].2,
    );
    let row = 128 * 2; // bytes per row
    for (j, &h) in heads.iter().enumerate() {
        assert_eq!(&q_out[j * 32 * row..(j + 1) * 32 * row], &q_in[h * 32 * row..(h + 1) * 32 * row], "head {h}");
    }
    let (d_in, d_out) = (
        &tb[&format!("{LLM}.layers.1.mlp.down_proj.weight")].2,
        &to[&format!("{LLM}.layers.1.mlp.down_proj.weight")].2,
    );
    for r in [0, 77, 127] {
        for (j, &c) in ch.iter().enumerate() {
            assert_eq!(d_out[(r * 176 + j) * 2..(r * 176 + j) * 2 + 2], d_in[(r * 344 + c) * 2..(r * 344 + c) * 2 + 2]);
        }
    }
    // The kept heads are the two with the largest L2 norm of their q, k, v rows and o columns.
    let sq = |name: &str, rows: bool, h: usize| -> f64 {
        let (_, shape, b) = &tb[&format!("{LLM}.layers.1.{name}")];
        let v = bf16s(b);
        let cols = shape[1];
        v.iter()
            .enumerate()
            .filter(|(i, _)| if rows { i / cols / 32 == h } else { i % cols / 32 == h })
            .map(|(_, x)| (*x as f64) * (*x as f64))
            .sum()
    };
    let score = |h: usize| {
        sq("self_attn.q_proj.weight", true, h)
            + sq("self_attn.k_proj.weight", true, h)
            + sq("self_attn.v_proj.weight", true, h)
            + sq("self_attn.o_proj.weight", false, h)
    };
    let mut order: Vec<usize> = (0..4).collect();
    order.sort_by(|&a, &b| score(b).total_cmp(&score(a)));
    let mut top: Vec<usize> = order[..2].to_vec();
    top.sort_unstable();
    assert_eq!(heads, top);

    // The report.
    let r: Value = serde_json::from_str(&std::fs::read_to_string(out.join(REPORT_JSON)).unwrap()).unwrap();
    assert_eq!(r["pruned"]["total_params"], plan.pruned.total_params);
    assert_eq!(r["layers"][1]["intermediate"], 176);
    let md = std::fs::read_to_string(out.join(REPORT_MD)).unwrap();
    assert!(
        md.contains("| layer | source | protected |")
            && md.contains(&format!("| 1 | 1 |  | {:.4} | 2 | 2 | 176 |", plan.layers[1].ratio)),
        "{md}"
    );
}

#[test]
fn explicit_slicing_reproduces_the_tiny_pruned_variant() {
    let tmp = tempfile::tempdir().unwrap();
    let dense = tiny(tmp.path(), Variant::Dense);
    let pruned = tiny(tmp.path(), Variant::Pruned);
    // tools/src/tiny: layers (0: all heads, 344), (1: heads 0 and 2, first 200 channels), (3: heads 1-3, first 256).
    let layer = |src: usize, heads: Option<Vec<usize>>, f: Option<usize>, protected: bool| OutLayer {
        terms: vec![Term { layer: src, coef: 1.0 }],
        kept_heads: heads,
        kept_channels: f.map(|f| (0..f).collect()),
        protected,
        ratio: 0.0,
    };
    let plan = SurgeryPlan {
        layers: vec![
            layer(0, None, None, true),
            layer(1, Some(vec![0, 2]), Some(200), false),
            layer(3, Some(vec![1, 2, 3]), Some(256), true),
        ],
        merge_norms: true,
    };
    let out = tmp.path().join("sliced");
    write_pruned(&dense, &out, &plan, json!({}), json!({}), &quiet()).unwrap();
    assert_eq!(tensor_bytes(&out), tensor_bytes(&pruned));
    let (c, p) = (config(&out), config(&pruned));
    for i in 0..3 {
        for k in ["num_attention_heads", "num_key_value_heads", "intermediate_size", "source"] {
            assert_eq!(c["dwip"]["layers"][i][k], p["dwip"]["layers"][i][k], "layer {i} {k}");
        }
    }
    assert_same_outputs(&out, &pruned);
}

#[test]
fn failed_surgery_leaves_no_output_and_no_partial_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let base = tiny(tmp.path(), Variant::Dense);
    let parent = tmp.path().join("outs");
    std::fs::create_dir_all(&parent).unwrap();
    let out = parent.join("bad");
    let mut plan = SurgeryPlan::identity(4);
    plan.layers[1].kept_heads = Some(vec![2, 1]);
    let e = write_pruned(&base, &out, &plan, json!({}), json!({}), &quiet()).unwrap_err().to_string();
    assert!(e.contains("ascending"), "{e}");
    plan.layers[1].kept_heads = Some(vec![0, 9]);
    let e = write_pruned(&base, &out, &plan, json!({}), json!({}), &quiet()).unwrap_err().to_string();
    assert!(e.contains("out of range"), "{e}");
    assert!(std::fs::read_dir(&parent).unwrap().next().is_none(), "nothing may be left in {}", parent.display());
    // Writing onto the input is refused.
    assert!(write_pruned(&base, &base, &SurgeryPlan::identity(4), json!({}), json!({}), &quiet()).is_err());
    Policy::load(&base, Device::Cpu).unwrap();
}

#[test]
fn recipes_plan_to_the_paper_parameter_counts() {
    // Exact counts (dwip-pruning.md §1) for every recipe of the paper's Tables III and IV.
    let want: BTreeMap<&str, (usize, usize)> = [
        ("table3-original", (7_541_237_184, 32)),
        ("table3-wp30", (5_816_849_856, 32)),
        ("table3-wp50", (4_606_797_248, 32)),
        ("table3-wp70", (3_457_205_696, 32)),
        ("table3-depth30", (5_517_403_584, 22)),
        ("table3-depth50", (4_303_103_424, 16)),
        ("table3-depth70", (2_886_419_904, 9)),
        ("table4-wp55", (4_349_629_888, 32)),
        ("table4-dlp50", (4_303_103_424, 16)),
        ("table4-talp50", (4_303_103_424, 16)),
        ("table4-dlp30-wp32", (4_296_422_848, 22)),
        ("table4-talp30-wp32", (4_296_422_848, 22)),
        ("table4-talp15-dlp15-wp32", (4_296_422_848, 22)),
        ("table4-talp30-dlp30", (4_303_103_424, 16)),
        ("dwip-4.3b", (4_297_123_264, 22)),
    ]
    .into_iter()
    .collect();
    let dir = repo().join("configs/recipes");
    let mut seen = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        if path.extension().is_none_or(|x| x != "toml") {
            continue;
        }
        let r = Recipe::load(&path).unwrap();
        if r.base_config.is_none() {
            continue; // tiny-demo: needs --config
        }
        let (p, report, _) = plan_recipe(&r, None).unwrap();
        let (params, layers) =
            want.get(r.name.as_str()).copied().unwrap_or_else(|| panic!("no expectation for {}", r.name));
        assert_eq!((p.pruned.total_params, p.pruned.decoder_layers), (params, layers), "{}", r.name);
        if let Some(paper) = &r.paper {
            let b = format!("{:.1}", params as f64 / 1e9);
            // The paper prints 5.6 B for depth 30 %; 22 layers give 5.52 B (§1.2).
            if r.name == "table3-depth30" {
                assert_eq!((b.as_str(), paper.params_b), ("5.5", 5.6));
            } else {
                assert_eq!(b, format!("{:.1}", paper.params_b), "{}", r.name);
            }
        }
        assert!(report.markdown().contains("| layer |"));
        seen += 1;
    }
    assert_eq!(seen, want.len());
    // Table I: the 16-layer language module.
    let r = Recipe::load(&dir.join("table3-depth50.toml")).unwrap();
    assert_eq!(plan_recipe(&r, None).unwrap().0.pruned.language_params, 3_500_806_144);
}

#[test]
fn gqa_width_pruning_keeps_whole_kv_groups() {
    use vla_runtime::schema::{model_tensors, TensorSpec};
    use vla_tools::init::random_tensor;
    use vla_tools::tiny::{tiny_config, write_model_files};
    use vla_tools::writer::write_weights;
    // A tiny GQA model: 4 query heads sharing 2 KV heads (groups {0, 1} and {2, 3}), 5 layers.
    let tmp = tempfile::tempdir().unwrap();
    let base = tmp.path().join("gqa");
    let mut cfg = tiny_config(Variant::Dense).unwrap();
    cfg.text_config.num_key_value_heads = Some(2);
    cfg.text_config.num_hidden_layers = 5;
    let spec = cfg.spec(Path::new("config.json")).unwrap();
    std::fs::create_dir_all(&base).unwrap();
    let src = |t: &TensorSpec| random_tensor(7, t);
    write_weights(&base, &model_tensors(&spec), &src, None, false).unwrap();
    write_model_files(&base, &cfg, 0).unwrap();
    outputs(&base);

    let out = tmp.path().join("gqa-w50");
    let o = apply(
        &base,
        &out,
        &ops(Protected::paper(), vec![DepthOp::Drop(3)], Some(uniform_width(0.5, 8, Protected::paper()))),
        json!({}),
        &quiet(),
    )
    .unwrap();
    let (_, s, ck) = open_checkpoint(&out).unwrap();
    assert_eq!(o.decoder_layers, 4);
    // 4 layers, protected {0, 1, 3}: layer 2 keeps one of its two KV groups (2 query heads).
    let l = s.llm.layers[2];
    assert_eq!((l.num_heads, l.num_kv_heads, l.intermediate), (2, 1, 176));
    assert_eq!(ck.num_params(), o.total_parameters);
    let k: Value = serde_json::from_str(&std::fs::read_to_string(out.join(KEPT_INDICES_FILE)).unwrap()).unwrap();
    let heads: Vec<usize> = serde_json::from_value(k["layers"]["dwip.layers.2.kept_heads"].clone()).unwrap();
    assert!(heads == vec![0, 1] || heads == vec![2, 3], "{heads:?}");
    let g = heads[0] / 2;
    let (tb, to) = (tensor_bytes(&base), tensor_bytes(&out));
    let row = 128 * 2;
    for n in ["k_proj", "v_proj"] {
        let a = &tb[&format!("{LLM}.layers.2.self_attn.{n}.weight")].2;
        let b = &to[&format!("{LLM}.layers.2.self_attn.{n}.weight")].2;
        assert_eq!(&b[..], &a[g * 32 * row..(g + 1) * 32 * row], "{n}: the kept KV head's rows");
    }
    let q_in = &tb[&format!("{LLM}.layers.2.self_attn.q_proj.weight")].2;
    let q_out = &to[&format!("{LLM}.layers.2.self_attn.q_proj.weight")].2;
    assert_eq!(&q_out[..], &q_in[heads[0] * 32 * row..(heads[1] + 1) * 32 * row]);
    // Layer 3 of the output is input layer 4 (layer 3 was dropped).
    layer_equals(&to, 3, &tb, 4);
    outputs(&out);
}
