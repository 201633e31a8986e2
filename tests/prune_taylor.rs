//! First-order Taylor importance of WP (`vla_tools::prune::{grad, taylor}`) on the tiny model:
//!
//! 1. the reverse-mode gradient dL/dW of every decoder-layer tensor type (norm gains, q, k, v, o,
//!    gate, up, down) in every layer equals central finite differences on the f64 path
//!    (relative error < 1e-4, step 1e-4);
//! 2. each group's signed Taylor sum Σ W ⊙ dL/dW equals the one-sided finite-difference derivative
//!    of the loss along the group's removal direction, (L(W_g·(1 − ε)) − L) / (−ε), ε = 1e-3
//!    (relative tolerance 1e-2 for the strongest group of each kind per layer; for weak groups the
//!    one-sided difference's own second-order remainder ε/2·f'' is allowed on top), and the central
//!    difference to 1e-3; on two real calibration samples (image, prompt, 7 action targets);
//! 3. the self-contained forward's final hidden states match the runtime's teacher-forced pass
//!    (cosine > 0.99999 at each of the 7 action positions), f64 and f32;
//! 4. the runtime's backend-generic backward (`Llama::taylor_pass` on the CPU backend, f32: the
//!    code path the GPU runs) gives the f64 reference's loss and group scores (every variant's
//!    scores and the signed sums, to 1e-4 of each layer's largest);
//! 5. width ratio 0 keeps every group (and the written model gives the same tokens and hidden
//!    states); ratio 0.5 keeps the highest-scoring groups of the one prunable layer.

use std::path::{Path, PathBuf};

use vla_runtime::backend::cpu::Cpu;
use vla_runtime::image::{pixel_values, PreprocessorConfig};
use vla_runtime::model::teacher::Positions;
use vla_runtime::model::OpenVla;
use vla_runtime::policy::open_checkpoint;
use vla_runtime::prompt::PromptTokenizer;
use vla_runtime::rng::Rng;
use vla_runtime::{Device, Policy};
use vla_tools::prune::grad::{Decoder, LayerTensor, Sample};
use vla_tools::prune::surgery::{top_indices, WriteOptions};
use vla_tools::prune::taylor::{
    grad_sample, taylor_scores, taylor_scores_on, to_sample, width_prune, CalibSample, TaylorVariant, WpOptions,
};
use vla_tools::sample::example_frame;
use vla_tools::tiny::{write_tiny, Variant};

fn cosine(a: &[f64], b: &[f64]) -> f64 {
    let ab: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let aa: f64 = a.iter().map(|x| x * x).sum();
    let bb: f64 = b.iter().map(|x| x * x).sum();
    ab / (aa.sqrt() * bb.sqrt())
}

fn tiny(dir: &Path) -> PathBuf {
    let p = dir.join("tiny");
    write_tiny(&p, 0, Variant::Dense).unwrap();
    p
}

/// Two calibration samples: an image, an instruction, 7 action token ids.
fn calib(dir: &Path) -> Vec<CalibSample> {
    let tok = PromptTokenizer::load(dir).unwrap();
    let pre = PreprocessorConfig::load(dir).unwrap();
    let items = [
        ("put the eggplant in the basket", 5u64, [31872u32, 31900, 31744, 31999, 31800, 31850, 31744]),
        ("open the top drawer", 9, [31750, 31761, 31990, 31801, 31877, 31765, 31999]),
    ];
    items
        .iter()
        .map(|(ins, seed, t)| CalibSample {
            pixels: pixel_values(&example_frame(320, 240, *seed), &pre).unwrap(),
            prompt: tok.prompt_ids(ins).unwrap(),
            targets: t.to_vec(),
        })
        .collect()
}

fn samples(model: &OpenVla<Cpu>, cal: &[CalibSample]) -> Vec<Sample<f64>> {
    let d = model.spec.llm.hidden;
    let mut ws = model.workspace(&Cpu, 64, 8).unwrap();
    cal.iter()
        .map(|s| {
            let x = model.decoder_input(&Cpu, &mut ws, &s.pixels, &s.prompt, &s.targets).unwrap();
            to_sample(&x, d, s.prompt.len(), model.num_patches(), &s.targets)
        })
        .collect()
}

#[test]
fn forward_matches_runtime_teacher_forcing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny(tmp.path());
    let (_, spec, ck) = open_checkpoint(&dir).unwrap();
    let model = OpenVla::load(&Cpu, &ck, &spec).unwrap();
    let cal = calib(&dir);
    let mut ws = model.workspace(&Cpu, 64, 7).unwrap();
    let d = spec.llm.hidden;
    let dec64 = Decoder::<f64>::load(&ck, &spec.llm).unwrap();
    let dec32 = Decoder::<f32>::load(&ck, &spec.llm).unwrap();
    for s in &cal {
        let tf = model
            .teacher_forced(&Cpu, &mut ws, &s.pixels, &s.prompt, &s.targets, Positions::Action(7), None, false)
            .unwrap();
        let x = model.decoder_input(&Cpu, &mut ws, &s.pixels, &s.prompt, &s.targets).unwrap();
        assert_eq!(x.len(), tf.seq_len * d);
        let rt: Vec<f64> = tf.hidden.iter().map(|&v| v as f64).collect();
        let h64 = dec64.forward(&to_sample::<f64>(&x, d, s.prompt.len(), model.num_patches(), &s.targets)).unwrap();
        let h32 = dec32.forward(&to_sample::<f32>(&x, d, s.prompt.len(), model.num_patches(), &s.targets)).unwrap();
        let h32: Vec<f64> = h32.hidden.iter().map(|&v| v as f64).collect();
        for k in 0..7 {
            let r = &rt[k * d..(k + 1) * d];
            let c64 = cosine(&h64.hidden[k * d..(k + 1) * d], r);
            let c32 = cosine(&h32[k * d..(k + 1) * d], r);
            assert!(c64 > 0.99999 && c32 > 0.99999, "position {k}: cosine f64 {c64}, f32 {c32}");
        }
        // The loss agrees with the runtime's logits too.
        let v = spec.llm.vocab;
        let ce: f64 = (0..7)
            .map(|k| {
                let row = &tf.logits[k * v..(k + 1) * v];
                let m = row.iter().fold(f32::MIN, |a, &b| a.max(b)) as f64;
                let z: f64 = row.iter().map(|&x| (x as f64 - m).exp()).sum();
                m + z.ln() - row[s.targets[k] as usize] as f64
            })
            .sum::<f64>()
            / 7.0;
        assert!((ce - h64.loss).abs() < 1e-3 * ce, "loss {} vs runtime {ce}", h64.loss);
    }
}

#[test]
fn gradients_match_central_differences() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny(tmp.path());
    let (_, spec, ck) = open_checkpoint(&dir).unwrap();
    let mut dec = Decoder::<f64>::load(&ck, &spec.llm).unwrap();
    let d = spec.llm.hidden;
    // The head over the first 1024 ids only: `lm_head` dominates the cost of a short forward, and the
    // check is about the decoder layers (the full vocabulary is exercised by the other tests).
    dec.vocab = 1024;
    dec.lm_head.truncate(1024 * d);
    // Two short sequences of random rows with the real weights (the backward does not depend on the
    // length; short keeps the 200+ finite-difference forwards fast), 7 scored positions each.
    let mut rng = Rng::new(7);
    let batch: Vec<Sample<f64>> = [20usize, 13]
        .iter()
        .map(|&rows| Sample {
            x: (0..rows * d).map(|_| (rng.unit() * 2.0 - 1.0) * 0.05).collect(),
            rows,
            positions: (rows - 7..rows).collect(),
            targets: (0..7).map(|_| (rng.next_u64() % 1024) as u32).collect(),
        })
        .collect();
    let n_layers = dec.layers.len();
    let mut grads = vec![None; n_layers];
    dec.backward(&batch, |l, _, g| grads[l] = Some(g.clone())).unwrap();
    let h = 1e-4;
    let mut worst: f64 = 0.0;
    for (l, g) in grads.iter().enumerate() {
        let g = g.as_ref().unwrap();
        for t in LayerTensor::ALL {
            let gt = g.tensor(t);
            // The entry with the largest gradient and two random ones.
            let big = (0..gt.len()).fold(0, |b, i| if gt[i].abs() > gt[b].abs() { i } else { b });
            let picks = [big, (rng.next_u64() as usize) % gt.len(), (rng.next_u64() as usize) % gt.len()];
            for &i in &picks {
                let w0 = dec.layers[l].tensor(t)[i];
                dec.layers[l].tensor_mut(t)[i] = w0 + h;
                let lp = dec.loss(&batch).unwrap();
                dec.layers[l].tensor_mut(t)[i] = w0 - h;
                let lm = dec.loss(&batch).unwrap();
                dec.layers[l].tensor_mut(t)[i] = w0;
                let fd = (lp - lm) / (2.0 * h);
                let rel = (gt[i] - fd).abs() / gt[i].abs().max(fd.abs()).max(1e-6);
                worst = worst.max(rel);
                assert!(
                    rel < 1e-4,
                    "layer {l} {t:?}[{i}]: backward {} vs central difference {fd} (rel {rel:.2e})",
                    gt[i]
                );
            }
        }
    }
    eprintln!("gradient check: worst relative error {worst:.2e}");
}

#[test]
fn taylor_scores_match_removal_direction_derivative() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny(tmp.path());
    let (_, spec, ck) = open_checkpoint(&dir).unwrap();
    let model = OpenVla::load(&Cpu, &ck, &spec).unwrap();
    let batch = samples(&model, &calib(&dir));
    let mut dec = Decoder::<f64>::load(&ck, &spec.llm).unwrap();
    let (scores, loss) = taylor_scores(&dec, &batch, TaylorVariant::ParamFirst).unwrap();
    assert!((loss - dec.loss(&batch).unwrap()).abs() < 1e-9);
    let (hd, d) = (spec.llm.head_dim, spec.llm.hidden);
    let eps = 1e-3;
    // `s` = Σ W·G of the group; `l0`, `lm`, `lp` = the loss at scale 1, 1 − ε, 1 + ε of its weights.
    // With f(ε) = L(W_g·(1 − ε)) = L − ε·s + ε²/2·f'' + O(ε³):
    // * the one-sided derivative (L(1−ε) − L)/(−ε) = s − ε/2·f'' must be within 1e-2 (relative) of
    //   s for the strongest group of each kind in each layer; for any group, within
    //   1e-2·|s| + ε·|f''| (its second-order remainder ε/2·|f''|, with a margin of 2);
    // * the central difference (L(1+ε) − L(1−ε))/(2ε) = s + O(ε²) must be within 1e-3 (relative; its remainder is ε²/6·f''', which weak groups feel).
    let check = |what: &str, s: f64, l0: f64, lm: f64, lp: f64, strongest: bool| {
        let one_sided = (lm - l0) / -eps;
        let central = (lp - lm) / (2.0 * eps);
        let f2 = (lp + lm - 2.0 * l0) / (eps * eps);
        let rel1 = (one_sided - s).abs() / s.abs().max(one_sided.abs());
        let relc = (central - s).abs() / s.abs().max(central.abs());
        eprintln!("{what}: Σ W·G = {s:.6e}, one-sided {one_sided:.6e} (rel {rel1:.1e}), central {central:.6e} (rel {relc:.1e}), f'' {f2:.3e}");
        if strongest {
            assert!(rel1 < 1e-2, "{what}: Taylor {s} vs one-sided finite difference {one_sided}");
        }
        assert!(
            (one_sided - s).abs() <= 1e-2 * s.abs() + eps * f2.abs(),
            "{what}: Taylor {s} vs one-sided {one_sided}"
        );
        assert!(relc < 1e-3, "{what}: Taylor {s} vs central finite difference {central}");
    };
    // Scales the group's weights by `s` (rows of q,k,v / cols of o for a head; rows of gate, up /
    // col of down for a channel).
    fn scale_head(dec: &mut Decoder<f64>, l: usize, h: usize, hd: usize, d: usize, s: f64) {
        let w = &mut dec.layers[l];
        let qw = w.spec.num_heads * hd;
        for m in [&mut w.q, &mut w.k, &mut w.v] {
            m[h * hd * d..(h + 1) * hd * d].iter_mut().for_each(|x| *x *= s);
        }
        for r in 0..d {
            w.o[r * qw + h * hd..r * qw + (h + 1) * hd].iter_mut().for_each(|x| *x *= s);
        }
    }
    fn scale_channel(dec: &mut Decoder<f64>, l: usize, j: usize, d: usize, s: f64) {
        let w = &mut dec.layers[l];
        let f = w.spec.intermediate;
        w.gate[j * d..(j + 1) * d].iter_mut().for_each(|x| *x *= s);
        w.up[j * d..(j + 1) * d].iter_mut().for_each(|x| *x *= s);
        for r in 0..d {
            w.down[r * f + j] *= s;
        }
    }
    let mut checked = 0;
    assert_eq!(scores.len(), dec.layers.len());
    for (l, sc) in scores.iter().enumerate() {
        // param_first scores are Σ|W⊙G| ≥ |Σ W⊙G|.
        for (a, s) in sc.heads.iter().zip(&sc.head_signed).chain(sc.channels.iter().zip(&sc.channel_signed)) {
            assert!(*a >= s.abs() - 1e-15);
        }
        let hmax = top_indices(&sc.head_signed.iter().map(|x| x.abs()).collect::<Vec<_>>(), 1)[0];
        let cmax = top_indices(&sc.channel_signed.iter().map(|x| x.abs()).collect::<Vec<_>>(), 1)[0];
        for h in [hmax, (hmax + 1) % sc.heads.len()] {
            scale_head(&mut dec, l, h, hd, d, 1.0 - eps);
            let lm = dec.loss(&batch).unwrap();
            scale_head(&mut dec, l, h, hd, d, (1.0 + eps) / (1.0 - eps));
            let lp = dec.loss(&batch).unwrap();
            scale_head(&mut dec, l, h, hd, d, 1.0 / (1.0 + eps));
            check(&format!("layer {l} head {h}"), sc.head_signed[h], loss, lm, lp, h == hmax);
            checked += 1;
        }
        for j in [cmax, 17 % sc.channels.len()] {
            scale_channel(&mut dec, l, j, d, 1.0 - eps);
            let lm = dec.loss(&batch).unwrap();
            scale_channel(&mut dec, l, j, d, (1.0 + eps) / (1.0 - eps));
            let lp = dec.loss(&batch).unwrap();
            scale_channel(&mut dec, l, j, d, 1.0 / (1.0 + eps));
            check(&format!("layer {l} channel {j}"), sc.channel_signed[j], loss, lm, lp, j == cmax);
            checked += 1;
        }
    }
    assert_eq!(checked, 4 * dec.layers.len());
}

#[test]
fn width_ratio_zero_keeps_every_group_and_half_keeps_the_top_scores() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny(tmp.path());
    let cal = calib(&dir);
    let (_, spec, _) = open_checkpoint(&dir).unwrap();
    let wopts = WriteOptions { progress: false, ..WriteOptions::default() };

    let out0 = tmp.path().join("wp0");
    let (o0, r0) = width_prune(Device::Cpu, &dir, &out0, &cal, &WpOptions::default(), &wopts).unwrap();
    for (i, l) in spec.llm.layers.iter().enumerate() {
        assert_eq!(r0.kept_heads[i], (0..l.num_heads).collect::<Vec<_>>(), "layer {i} heads");
        assert_eq!(r0.kept_channels[i], (0..l.intermediate).collect::<Vec<_>>(), "layer {i} channels");
        assert_eq!(r0.ratios[i], 0.0);
        assert!(r0.scores[i].heads.iter().chain(&r0.scores[i].channels).all(|x| x.is_finite() && *x >= 0.0));
    }
    assert_eq!(r0.similarities.len(), spec.llm.layers.len());
    let (_, _, ck_in) = open_checkpoint(&dir).unwrap();
    assert_eq!(o0.total_parameters, ck_in.num_params());
    let frame = example_frame(320, 240, 5);
    let mut a = Policy::load(&dir, Device::Cpu).unwrap();
    let mut b = Policy::load(&out0, Device::Cpu).unwrap();
    let pa = a.predict_detailed(&frame, "put the eggplant in the basket", true).unwrap();
    let pb = b.predict_detailed(&frame, "put the eggplant in the basket", true).unwrap();
    assert_eq!(pa.generation.tokens, pb.generation.tokens);
    assert_eq!(pa.generation.hidden, pb.generation.hidden);

    // Ratio 0.5: only layer 2 is prunable (0, 1 and the last are protected) and gets the whole ratio.
    let out5 = tmp.path().join("wp5");
    let opts = WpOptions { ratio: 0.5, ..WpOptions::default() };
    let (o5, r5) = width_prune(Device::Cpu, &dir, &out5, &cal, &opts, &wopts).unwrap();
    assert!((r5.ratios[2] - 0.5).abs() < 1e-12);
    assert_eq!(r5.kept_heads[2], top_indices(&r5.scores[2].heads, 2));
    assert_eq!(r5.kept_channels[2], top_indices(&r5.scores[2].channels, 192), "floor(344·0.5) = 172 → 192");
    for i in [0, 1, 3] {
        assert_eq!(r5.kept_heads[i].len(), 4);
        assert_eq!(r5.kept_channels[i].len(), 344);
    }
    let (_, spec5, _) = open_checkpoint(&out5).unwrap();
    assert_eq!(spec5.llm.layers[2].num_heads, 2);
    assert_eq!(spec5.llm.layers[2].intermediate, 192);
    assert!(o5.total_parameters < o0.total_parameters);
    Policy::load(&out5, Device::Cpu).unwrap().predict(&frame, "open the top drawer").unwrap();
}

/// Largest |a − b| over the largest |b|.
fn rel_max(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let m = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    a.iter().zip(b).fold(0.0f64, |e, (x, y)| e.max((x - y).abs())) / m.max(1e-300)
}

#[test]
fn backend_taylor_pass_matches_the_f64_reference() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny(tmp.path());
    let (_, spec, ck) = open_checkpoint(&dir).unwrap();
    let model = OpenVla::load(&Cpu, &ck, &spec).unwrap();
    let cal = calib(&dir);
    let reference = samples(&model, &cal);
    let dec = Decoder::<f64>::load(&ck, &spec.llm).unwrap();
    let mut ws = model.workspace(&Cpu, 64, 8).unwrap();
    let d = spec.llm.hidden;
    let batch: Vec<_> = cal
        .iter()
        .map(|s| {
            let x = model.decoder_input(&Cpu, &mut ws, &s.pixels, &s.prompt, &s.targets).unwrap();
            grad_sample(x, d, s.prompt.len(), model.num_patches(), &s.targets)
        })
        .collect();
    let mut worst = 0.0f64;
    for variant in [TaylorVariant::ParamFirst, TaylorVariant::Vectorize, TaylorVariant::Group] {
        let (want, loss64) = taylor_scores(&dec, &reference, variant).unwrap();
        let (got, loss32) = taylor_scores_on(&Cpu, &model, &batch, variant).unwrap();
        assert!((loss32 - loss64).abs() < 1e-4 * loss64, "loss {loss32} vs f64 {loss64}");
        for (l, (g, w)) in got.iter().zip(&want).enumerate() {
            for (what, a, b) in [
                ("heads", &g.heads, &w.heads),
                ("channels", &g.channels, &w.channels),
                ("head_signed", &g.head_signed, &w.head_signed),
                ("channel_signed", &g.channel_signed, &w.channel_signed),
            ] {
                let e = rel_max(a, b);
                worst = worst.max(e);
                assert!(e < 1e-4, "{variant:?} layer {l} {what}: relative error {e:.2e}");
            }
        }
    }
    eprintln!("backend Taylor pass vs f64 reference: worst relative error {worst:.2e}");
}

/// Iterative WP (T = 3 steps, §6.6) reaches the one-shot widths and parameter count, scores the
/// survivors again at every step (one loss per step, each on a smaller model), keeps only groups
/// that were still there, and writes a model the runtime runs.
#[test]
fn iterative_wp_reaches_the_one_shot_widths() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tiny(tmp.path());
    let cal = calib(&dir);
    let wopts = WriteOptions { progress: false, ..WriteOptions::default() };
    let one = WpOptions { ratio: 0.6, ..WpOptions::default() };
    let (o1, r1) = width_prune(Device::Cpu, &dir, &tmp.path().join("wp1"), &cal, &one, &wopts).unwrap();
    let three = WpOptions { steps: 3, ..one.clone() };
    let (o3, r3) = width_prune(Device::Cpu, &dir, &tmp.path().join("wp3"), &cal, &three, &wopts).unwrap();
    assert_eq!(r3.step_losses.len(), 3);
    assert_eq!(r3.step_losses[0], r1.loss);
    assert!(r3.step_losses.iter().all(|l| l.is_finite() && *l > 0.0));
    assert_ne!(r3.step_losses[1], r3.step_losses[0], "step 2 scores a pruned model");
    for i in 0..r1.kept_heads.len() {
        assert_eq!(r3.kept_heads[i].len(), r1.kept_heads[i].len(), "layer {i} heads");
        assert_eq!(r3.kept_channels[i].len(), r1.kept_channels[i].len(), "layer {i} channels");
        assert!(r3.kept_channels[i].windows(2).all(|w| w[0] < w[1]), "layer {i}: ascending");
    }
    assert_eq!(o3.total_parameters, o1.total_parameters);
    assert_eq!(r3.planned_params, o3.total_parameters);
    let frame = example_frame(320, 240, 5);
    Policy::load(tmp.path().join("wp3"), Device::Cpu).unwrap().predict(&frame, "open the top drawer").unwrap();
}
