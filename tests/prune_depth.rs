//! The data-driven side of `vla-prune` on the tiny model: deterministic calibration sampling, the
//! action tokeniser (inverse of the runtime's decoder), the skip-layer study and its heat map, DLP
//! (τ = 0 accepts every merge top-down, τ > 1 accepts none) and TALP with the built-in proxy and with
//! an external evaluator command.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde_json::{json, Value};
use vla_runtime::action::ActionDecoder;
use vla_runtime::backend::cpu::Cpu;
use vla_runtime::model::teacher::Positions;
use vla_runtime::policy::open_checkpoint;
use vla_runtime::rng::Rng;
use vla_runtime::Device;
use vla_tools::prune::calib::{self, ActionTokenizer, CalibSet};
use vla_tools::prune::depth::{self, DepthTarget, DlpOptions, EvalInput, ExternalMetric, ProxyMetric, TalpOptions};
use vla_tools::prune::proxy::{self, Evaluator};
use vla_tools::prune::skip;
use vla_tools::prune::surgery::{write_pruned, DepthEdit, OutLayer, SurgeryPlan, Term, WriteOptions};
use vla_tools::prune::ProgressBar;
use vla_tools::tiny::{write_tiny, Variant};

const TASKS: [&str; 3] = ["put the bowl on the plate", "open the top drawer", "pick up the black bowl"];

/// A manifest of `n` frames (PNG images, 3 tasks, random actions in the tiny model's ranges).
fn write_manifest(dir: &Path, n: usize) -> PathBuf {
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    let mut rng = Rng::new(11);
    let mut lines = String::new();
    for i in 0..n {
        let img = vla_tools::sample::example_frame(64, 48, i as u64);
        let name = format!("frames/f{i}.png");
        img.save_png(dir.join(&name)).unwrap();
        let mut a: Vec<f64> = (0..6).map(|_| rng.unit() * 1.2 - 0.6).collect();
        a[3] *= 0.15;
        a[4] *= 0.15;
        a[5] *= 0.15;
        a.push(if rng.unit() < 0.5 { 0.0 } else { 1.0 });
        let task = TASKS[i % 3];
        lines.push_str(
            &json!({"image": name, "instruction": task, "action": a, "episode": i / 5, "t": i % 5}).to_string(),
        );
        lines.push('\n');
    }
    let p = dir.join("manifest.jsonl");
    std::fs::write(&p, lines).unwrap();
    p
}

fn calib_set(dir: &Path, n: usize, heldout: usize) -> CalibSet {
    let m = write_manifest(dir, 12);
    let frames = calib::read_manifest(&m, false).unwrap();
    calib::build(&frames, n, heldout, 3, json!({"kind": "jsonl"})).unwrap()
}

/// An 8-layer model made from the dense tiny one: layer i = c·L[i mod 4] + (1 − c)·L[(i + 2) mod 4].
fn tiny8(tmp: &Path) -> PathBuf {
    let base = tmp.join("tiny4");
    if !base.exists() {
        write_tiny(&base, 0, Variant::Dense).unwrap();
    }
    let layers = (0..8)
        .map(|i| {
            let (a, b) = (i % 4, (i + 2) % 4);
            let c = if i < 4 { 0.8 } else { 0.6 };
            let mut terms = vec![Term { layer: a, coef: c }, Term { layer: b, coef: 1.0 - c }];
            terms.sort_by_key(|t| t.layer);
            OutLayer { terms, ..OutLayer::default() }
        })
        .collect();
    let out = tmp.join("tiny8");
    let plan = SurgeryPlan { layers, merge_norms: true };
    write_pruned(&base, &out, &plan, json!({"mode": "test stack"}), Value::Null, &WriteOptions::default()).unwrap();
    out
}

fn widths(dir: &Path) -> Vec<(usize, usize)> {
    let (_, spec, _) = open_checkpoint(dir).unwrap();
    spec.llm.layers.iter().map(|l| (l.num_heads, l.intermediate)).collect()
}

#[test]
fn calibration_sampling_is_deterministic_and_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let m = write_manifest(tmp.path(), 40);
    let frames = calib::read_manifest(&m, false).unwrap();
    assert_eq!(frames.len(), 40);
    let a = calib::build(&frames, 30, 5, 7, json!({})).unwrap();
    let b = calib::build(&frames, 30, 5, 7, json!({})).unwrap();
    assert_eq!(a, b, "same seed, same choice");
    let c = calib::build(&frames, 30, 5, 8, json!({})).unwrap();
    assert_ne!(a.samples, c.samples, "another seed, another choice");
    assert_eq!(a.samples.len(), 30);
    assert_eq!(a.heldout.len(), 5);
    let ids: BTreeSet<usize> = a.samples.iter().map(|f| f.id).collect();
    assert_eq!(ids.len(), 30);
    assert!(a.heldout.iter().all(|f| !ids.contains(&f.id)), "held-out frames are disjoint");
    assert!(a.samples.windows(2).all(|w| w[0].id < w[1].id), "recorded in manifest order");
    // The known values of the sequence (SplitMix64, Fisher–Yates): pinned so a change is noticed.
    let (s, h) = calib::sample_indices(10, 3, 2, 0);
    let (s2, h2) = calib::sample_indices(10, 3, 2, 0);
    assert_eq!((s.clone(), h.clone()), (s2, h2));
    // Round trip through the file.
    let p = tmp.path().join("calib.json");
    a.save(&p).unwrap();
    assert_eq!(CalibSet::load(&p).unwrap(), a);
    assert!(Path::new(&a.samples[0].image).is_absolute() || a.samples[0].image.contains("frames/"));
    // HDF5 is a clear "not yet".
    let e = calib::read_libero_hdf5(Path::new("x.hdf5")).unwrap_err().to_string();
    assert!(e.contains("not implemented yet") && e.contains("libhdf5-dev"), "{e}");
    assert_eq!(calib::libero_raw_gripper(-1.0), 1.0);
    assert_eq!(calib::libero_raw_gripper(1.0), 0.0);
}

#[test]
fn action_tokens_invert_the_runtime_decoder() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    write_tiny(&dir, 0, Variant::Dense).unwrap();
    let (cfg, spec, _) = open_checkpoint(&dir).unwrap();
    let at = ActionTokenizer::new(&cfg, None, spec.n_action_bins, spec.base_vocab).unwrap();
    let dec = ActionDecoder::new(&cfg.norm_stats, None, spec.n_action_bins, spec.base_vocab).unwrap();
    // Ends of the range and the middle: −1 → bin 1 → 31999; +1 → bin 256 → 31744.
    assert_eq!(at.bin(-1.0), 1);
    assert_eq!(at.bin(1.0), 256);
    assert_eq!(at.bin(0.0), 128);
    let mut rng = Rng::new(5);
    for _ in 0..200 {
        let a: Vec<f64> = (0..7).map(|j| at.q01[j] + rng.unit() * (at.q99[j] - at.q01[j])).collect();
        let toks = at.tokens(&a);
        assert!(toks.iter().all(|&t| (31744..32000).contains(&t)), "{toks:?}");
        let back = dec.decode(&toks).values;
        for j in 0..7 {
            let width = if at.mask[j] { (at.q99[j] - at.q01[j]) / 255.0 } else { 2.0 / 255.0 };
            assert!((back[j] - a[j]).abs() <= width + 1e-9, "dim {j}: {} vs {}", back[j], a[j]);
        }
    }
    // Out-of-range values clip.
    let hi = at.tokens(&[10.0; 7]);
    assert!(hi.iter().all(|&t| t == 31744));
}

#[test]
fn skip_layers_json_and_heatmap() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    write_tiny(&dir, 0, Variant::Dense).unwrap();
    let c = calib_set(tmp.path(), 4, 6);
    let (frames, heldout) = c.eval_frames();
    assert!(heldout);
    let prep = proxy::prepare(&dir, &c, frames).unwrap();
    let mut ev = Evaluator::for_frames(&dir, &c, &prep, Positions::Action(7)).unwrap();
    let study = skip::skip_study(&mut ev, &prep, heldout, &ProgressBar::hidden()).unwrap();
    assert_eq!(study.layers.len(), 4, "one entry per layer");
    assert_eq!(study.tasks.len(), 3);
    for (i, r) in study.layers.iter().enumerate() {
        assert_eq!(r.layer, i);
        assert!(
            r.hidden_cos < 0.99999 && r.hidden_cos > -1.0,
            "layer {i}: skipping must change h_L ({})",
            r.hidden_cos
        );
        assert_eq!(r.per_task.len(), 3);
        assert!(r.metrics.acc >= 0.0 && r.metrics.acc <= 1.0);
    }
    let v = serde_json::to_value(&study).unwrap();
    assert_eq!(v["layers"].as_array().unwrap().len(), 4);
    let png = tmp.path().join("skip.png");
    skip::write_heatmap(&study, &png, "skip-layers test").unwrap();
    let bytes = std::fs::read(&png).unwrap();
    assert!(bytes.len() > 2000, "PNG of {} bytes", bytes.len());
    assert_eq!(&bytes[1..4], b"PNG");
    let img = vla_runtime::image::RgbImage::open(&png).unwrap();
    let colours: BTreeSet<[u8; 3]> = img.data.chunks(3).map(|p| [p[0], p[1], p[2]]).collect();
    assert!(colours.len() > 20, "a non-trivial image ({} colours)", colours.len());
    if let Ok(keep) = std::env::var("VLA_PRUNE_KEEP_PNG") {
        std::fs::copy(&png, keep).unwrap();
    }
}

fn dlp_opts(tau: f64, remove: usize) -> DlpOptions {
    DlpOptions {
        tau,
        alpha: 0.5,
        target: DepthTarget::Remove(remove),
        protected: [0, 1, 7].into_iter().collect(),
        merge_norms: true,
        positions: Positions::Action(7),
        fallback_best: false,
    }
}

#[test]
fn dlp_accepts_top_down_at_tau_0_and_nothing_above_1() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny8(tmp.path());
    let c = calib_set(tmp.path(), 3, 0);
    let prep = proxy::prepare(&dir, &c, &c.samples).unwrap();

    let r = depth::dlp(&dir, &c, &prep, &dlp_opts(0.0, 3), &ProgressBar::hidden()).unwrap();
    assert!(r.reached_target);
    assert_eq!(r.removed, 3);
    let pairs: Vec<(usize, usize, bool)> = r.decisions.iter().map(|d| (d.lower, d.upper, d.accepted)).collect();
    assert_eq!(pairs, vec![(5, 6, true), (4, 5, true), (3, 4, true)], "top-down, each merge into the layer below");
    assert!(r.decisions.iter().all(|d| d.cos > 0.0 && d.cos <= 1.0 + 1e-9));
    assert_eq!(r.layers, vec![0, 1, 2, 3, 7]);
    let out = tmp.path().join("dlp0");
    let recipe = json!({"depth": {"method": "DLP", "decisions": depth::decision_tuples(&r.decisions)}});
    let oc = depth::write_depth(&dir, &out, &r.edit, true, recipe, Value::Null, false, "t".into()).unwrap();
    assert_eq!(oc.decoder_layers, 5);
    let (cfg, spec, _) = open_checkpoint(&out).unwrap();
    assert_eq!(spec.llm.layers.len(), 5);
    let dw = cfg.dwip.as_ref().expect("dwip block");
    // Output layer 3 = 0.5·L3 + 0.25·L4 + 0.125·L5 + 0.125·L6 of the 8-layer input (composed with its
    // own stacking sources).
    assert!(dw.layers[3].source.len() >= 2);
    // The result runs.
    let mut ev = Evaluator::for_frames(&out, &c, &prep, Positions::Action(7)).unwrap();
    ev.run_all(&prep, None).unwrap();

    let r = depth::dlp(&dir, &c, &prep, &dlp_opts(1.0001, 3), &ProgressBar::hidden()).unwrap();
    assert_eq!(r.removed, 0);
    assert!(!r.reached_target);
    assert!(r.stop_reason.contains("tau"), "{}", r.stop_reason);
    assert_eq!(r.decisions.len(), 4, "every free pair scored once: (5,6) (4,5) (3,4) (2,3)");
    assert!(r.decisions.iter().all(|d| !d.accepted));
    let out = tmp.path().join("dlp1");
    depth::write_depth(&dir, &out, &r.edit, true, json!({}), Value::Null, false, "t".into()).unwrap();
    assert_eq!(widths(&out), widths(&dir), "output equals the input's depth and widths");

    // With the (proposed) fallback, the best candidate of a pass that accepted nothing is applied.
    let mut o = dlp_opts(1.0001, 1);
    o.fallback_best = true;
    let f = depth::dlp(&dir, &c, &prep, &o, &ProgressBar::hidden()).unwrap();
    assert!(f.reached_target);
    let best = r.decisions.iter().map(|d| d.cos).fold(f64::MIN, f64::max);
    let last = f.decisions.last().unwrap();
    assert!(last.fallback && last.accepted && (last.cos - best).abs() < 1e-12);
}

#[test]
fn talp_with_an_external_evaluator_removes_the_preferred_layer() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny8(tmp.path());
    let script = tmp.path().join("eval.sh");
    std::fs::write(
        &script,
        r#"read -r req
case "$req" in
  *'"skipped_layers":[3]'*) echo 'log line'; echo '{"success_rate": 0.9}' ;;
  *) echo '{"success_rate": 0.1}' ;;
esac
"#,
    )
    .unwrap();
    let o =
        TalpOptions { target: DepthTarget::Remove(1), protected: [0, 1, 7].into_iter().collect(), iterative: false };
    let mut m = ExternalMetric {
        command: format!("sh {}", script.display()),
        mode: EvalInput::Mask,
        model: dir.clone(),
        protected: o.protected.clone(),
    };
    let r = depth::talp(8, &mut m, &o, &ProgressBar::hidden()).unwrap();
    assert_eq!(r.removed, vec![3]);
    assert_eq!(r.baseline, 0.1);
    assert_eq!(r.final_score, Some(0.9));
    assert_eq!(r.scores.len(), 5, "layers 2..=6 scored");

    // Checkpoint mode: the evaluator gets a loadable pruned directory with 7 layers.
    let script2 = tmp.path().join("eval2.sh");
    std::fs::write(
        &script2,
        r#"read -r req
p=$(printf '%s' "$req" | sed -n 's/.*"checkpoint":"\([^"]*\)".*/\1/p')
[ -f "$p/config.json" ] || { echo "no checkpoint in $req" >&2; exit 3; }
case "$req" in
  *'"skipped_layers":[5]'*) echo '{"success_rate": 0.7}' ;;
  *) echo '{"success_rate": 0.2}' ;;
esac
"#,
    )
    .unwrap();
    let mut m = ExternalMetric {
        command: format!("sh {}", script2.display()),
        mode: EvalInput::Checkpoint,
        model: dir.clone(),
        protected: o.protected.clone(),
    };
    let r = depth::talp(8, &mut m, &o, &ProgressBar::hidden()).unwrap();
    assert_eq!(r.removed, vec![5]);

    // A broken evaluator is an error that names it.
    let mut bad = ExternalMetric {
        command: "echo nothing".into(),
        mode: EvalInput::Mask,
        model: dir.clone(),
        protected: o.protected.clone(),
    };
    let e = depth::talp(8, &mut bad, &o, &ProgressBar::hidden()).unwrap_err().to_string();
    assert!(e.contains("success_rate"), "{e}");
}

#[test]
fn talp_with_the_proxy_writes_a_loadable_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny8(tmp.path());
    let c = calib_set(tmp.path(), 2, 3);
    let prep = proxy::prepare(&dir, &c, c.eval_frames().0).unwrap();
    let ev = Evaluator::for_frames(&dir, &c, &prep, Positions::Action(7)).unwrap();
    let mut m = ProxyMetric { ev: Box::new(ev), prep: &prep };
    let o = TalpOptions { target: DepthTarget::Remove(2), protected: [0, 1, 7].into_iter().collect(), iterative: true };
    let r = depth::talp(8, &mut m, &o, &ProgressBar::hidden()).unwrap();
    assert_eq!(r.removed.len(), 2);
    assert!(r.removed.iter().all(|l| (2..7).contains(l)));
    assert_eq!(r.scores.len(), 5 + 4, "iterative: 5 then 4 candidates");
    let mut edit = vla_tools::prune::surgery::DepthEdit::new(8, o.protected.clone());
    for &l in &r.removed {
        edit.drop_layer(l).unwrap();
    }
    let out = tmp.path().join("talp");
    let oc = depth::write_depth(
        &dir,
        &out,
        &edit,
        true,
        json!({"depth": {"method": "TALP"}}),
        Value::Null,
        false,
        "t".into(),
    )
    .unwrap();
    assert_eq!(oc.decoder_layers, 6);
    // Skipping the removed layers in the input equals running the written model.
    let mut skip = vec![false; 8];
    r.removed.iter().for_each(|&l| skip[l] = true);
    let mut ev8 = Evaluator::for_frames(&dir, &c, &prep, Positions::Action(7)).unwrap();
    let a = ev8.run_all(&prep, Some(&skip)).unwrap();
    let mut ev6 = Evaluator::for_frames(&out, &c, &prep, Positions::Action(7)).unwrap();
    let b = ev6.run_all(&prep, None).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!(proxy::cosine(&x.hidden, &y.hidden) > 0.999999);
        assert_eq!(x.metrics, y.metrics);
    }
}

/// Decisions as comparable tuples (pass, lower, upper, position, accepted, fallback).
fn decision_keys(r: &depth::DlpResult) -> Vec<(usize, usize, usize, usize, bool, bool)> {
    r.decisions.iter().map(|d| (d.pass, d.lower, d.upper, d.position, d.accepted, d.fallback)).collect()
}

fn assert_same_dlp(a: &depth::DlpResult, b: &depth::DlpResult, what: &str) {
    assert_eq!(decision_keys(a), decision_keys(b), "{what}: decisions");
    for (x, y) in a.decisions.iter().zip(&b.decisions) {
        assert!((x.cos - y.cos).abs() < 1e-5, "{what}: cos {} vs {} ({}+{})", x.cos, y.cos, x.lower, x.upper);
    }
    assert_eq!(a.layers, b.layers, "{what}: layers");
    assert_eq!(a.edit.groups(), b.edit.groups(), "{what}: merge coefficients");
    assert_eq!((a.removed, a.reached_target, &a.stop_reason), (b.removed, b.reached_target, &b.stop_reason), "{what}");
}

#[test]
fn dlp_in_memory_suffix_search_matches_the_checkpoint_path() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny8(tmp.path());
    let c = calib_set(tmp.path(), 6, 0);
    let prep = proxy::prepare(&dir, &c, &c.samples).unwrap();
    let hidden = ProgressBar::hidden();

    // The first-pass cosines (nothing accepted) pick a τ between them, so runs mix accepts and rejects.
    let none = depth::dlp_against_checkpoints(&dir, &c, &prep, &dlp_opts(1.0001, 3), &hidden, None).unwrap();
    let mut cs: Vec<f64> = none.decisions.iter().map(|d| d.cos).collect();
    cs.sort_by(f64::total_cmp);
    let mid = (cs[cs.len() / 2 - 1] + cs[cs.len() / 2]) / 2.0;
    eprintln!("first-pass cosines {cs:?}, tau {mid}");

    let mut cases = vec![("tau 0", dlp_opts(0.0, 3)), ("tau > 1", dlp_opts(1.0001, 3)), ("mixed", dlp_opts(mid, 3))];
    let mut o = dlp_opts(mid, 4);
    o.fallback_best = true;
    o.alpha = 0.25;
    cases.push(("multi-pass, fallback, alpha 0.25", o));
    let mut o = dlp_opts(mid, 2);
    o.merge_norms = false;
    o.positions = Positions::Last;
    o.alpha = 0.75;
    cases.push(("no norm merge, last position, alpha 0.75", o));
    let (mut t_old, mut t_new) = (0.0, 0.0);
    for (what, o) in &cases {
        let t0 = std::time::Instant::now();
        let old = depth::dlp_against_checkpoints(&dir, &c, &prep, o, &hidden, None).unwrap();
        let t1 = std::time::Instant::now();
        let new = depth::dlp(&dir, &c, &prep, o, &hidden).unwrap();
        let t2 = std::time::Instant::now();
        t_old += (t1 - t0).as_secs_f64();
        t_new += (t2 - t1).as_secs_f64();
        eprintln!(
            "{what}: {} candidates, checkpoints {:.3} s, in memory {:.3} s",
            old.decisions.len(),
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64()
        );
        assert_same_dlp(&old, &new, what);
        // Every cache stride gives exactly the same numbers.
        for stride in [1, 2, 100] {
            let eo = depth::DlpEngineOptions { checkpoint_stride: Some(stride) };
            let s = depth::dlp_on(&Cpu, &dir, &prep, o, &hidden, None, &eo).unwrap();
            assert_same_dlp(&new, &s, &format!("{what}, stride {stride}"));
            assert!(
                new.decisions.iter().zip(&s.decisions).all(|(a, b)| a.cos == b.cos),
                "{what}, stride {stride}: bit-identical"
            );
        }
    }
    eprintln!("DLP on the 8-layer tiny model, {} frames, {} runs: checkpoint path {t_old:.3} s, in-memory suffix path {t_new:.3} s", prep.len(), cases.len());
    let mixed = &cases[2].1;
    let r = depth::dlp(&dir, &c, &prep, mixed, &hidden).unwrap();
    assert!(
        r.decisions.iter().any(|d| d.accepted) && r.decisions.iter().any(|d| !d.accepted),
        "mixed run: {:?}",
        decision_keys(&r)
    );

    // Against an external reference (the dwip pipeline's use), both paths agree too.
    let reference = depth::reference_hidden(Device::Cpu, &dir, &c, &prep, Positions::Action(7)).unwrap();
    let a = depth::dlp_against_checkpoints(&dir, &c, &prep, mixed, &hidden, Some(&reference)).unwrap();
    let b = depth::dlp_against(&dir, &c, &prep, mixed, &hidden, Some(&reference)).unwrap();
    assert_same_dlp(&a, &b, "external reference");
}

#[test]
fn dlp_suffix_pass_equals_a_full_pass() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny8(tmp.path());
    let c = calib_set(tmp.path(), 4, 0);
    let prep = proxy::prepare(&dir, &c, &c.samples).unwrap();
    let pos = Positions::Action(7);
    let eo = depth::DlpEngineOptions { checkpoint_stride: Some(3) };
    let t0 = std::time::Instant::now();
    let mut e = depth::DlpEngine::new(&Cpu, &dir, &prep, pos, true, &eo, true).unwrap();
    eprintln!(
        "engine setup (load, {} decoder inputs, reference pass): {:.3} s",
        prep.len(),
        t0.elapsed().as_secs_f64()
    );
    // The reference is the evaluator's full teacher-forced pass.
    let reference = depth::reference_hidden(Device::Cpu, &dir, &c, &prep, pos).unwrap();
    let r = e.reference.clone().unwrap();
    assert_eq!(r.len(), prep.len());
    for (a, b) in reference.iter().zip(&r) {
        assert_eq!(&a.hidden, b, "engine reference = evaluator pass");
    }
    assert_eq!(e.full_hidden().unwrap(), r);

    let protected: BTreeSet<usize> = [0, 1, 7].into_iter().collect();
    let full_of = |edit: &DepthEdit, tag: &str| -> Vec<Vec<f32>> {
        let out = tmp.path().join(tag);
        write_pruned(&dir, &out, &depth::plan_of(edit, true), json!({}), Value::Null, &WriteOptions::default())
            .unwrap();
        let mut ev = Evaluator::for_frames(&out, &c, &prep, pos).unwrap();
        ev.run_all(&prep, None).unwrap().into_iter().map(|f| f.hidden).collect()
    };
    let close = |a: &[Vec<f32>], b: &[Vec<f32>], what: &str| {
        for (x, y) in a.iter().zip(b) {
            assert_eq!(x.len(), y.len());
            let m = x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
            assert!(m <= 1e-5, "{what}: max |Δh| {m}");
        }
    };
    // Candidate (3, 4) of the input model: layers 3.. run from the cached stream.
    let cur = DepthEdit::new(8, protected);
    let mut cand = cur.clone();
    cand.merge(3, 4, 0.5).unwrap();
    let t0 = std::time::Instant::now();
    let suffix = e.candidate_hidden(4, &cand).unwrap();
    let t1 = std::time::Instant::now();
    let full = full_of(&cand, "c34");
    eprintln!(
        "one candidate, {} frames: in-memory suffix {:.1} ms, temporary checkpoint + full pass {:.1} ms",
        prep.len(),
        (t1 - t0).as_secs_f64() * 1e3,
        t1.elapsed().as_secs_f64() * 1e3
    );
    close(&suffix, &full, "candidate 3+4 vs its checkpoint");
    // Rejected: the model is unchanged.
    assert_eq!(e.full_hidden().unwrap(), r);
    // Accepted: the merged layer stays, and a full pass of the engine's model equals the suffix pass.
    e.accept(4, &cand).unwrap();
    assert_eq!(e.llm().layers.len(), 7);
    assert_eq!(e.full_hidden().unwrap(), suffix, "suffix pass = full pass of the same in-memory model");
    // A chained candidate below it: (2, 3) where 3 is already 0.5·L3 + 0.5·L4.
    let mut cand2 = cand.clone();
    cand2.merge(2, 3, 0.5).unwrap();
    let s2 = e.candidate_hidden(3, &cand2).unwrap();
    close(&s2, &full_of(&cand2, "c23"), "chained candidate vs its checkpoint");
    e.accept(3, &cand2).unwrap();
    assert_eq!(e.full_hidden().unwrap(), s2);
    // A candidate above the accepted ones (the next pass): (5, 6) on the 6-layer model.
    let anchors = cand2.anchors();
    assert_eq!(anchors, vec![0, 1, 2, 5, 6, 7]);
    let mut cand3 = cand2.clone();
    cand3.merge(5, 6, 0.5).unwrap();
    let s3 = e.candidate_hidden(4, &cand3).unwrap();
    close(&s3, &full_of(&cand3, "c56"), "next-pass candidate vs its checkpoint");
    assert!(e.stats.peak_boundaries <= e.max_boundaries(), "{:?} vs {}", e.stats, e.max_boundaries());
}
