//! Teacher-forced passes (used by the pruning tools) agree with greedy generation: feeding the
//! generated tokens back as targets gives the same hidden states and the same argmax at each
//! deciding position; skipping a layer changes them.

mod common;

use vla_runtime::backend::cpu::Cpu;
use vla_runtime::image::{pixel_values, PreprocessorConfig};
use vla_runtime::model::teacher::Positions;
use vla_runtime::prompt::PromptTokenizer;
use vla_tools::tiny::Variant;

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let ab: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let aa: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum();
    let bb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum();
    ab / (aa.sqrt() * bb.sqrt())
}

#[test]
fn teacher_forcing_reproduces_generation_and_skips_change_it() {
    let common::Tiny { _tmp, dir, spec, model, mut ws } = common::tiny_on_cpu(Variant::Pruned, 64);
    let be = Cpu;
    let tok = PromptTokenizer::load(&dir).unwrap();
    let ids = tok.prompt_ids("put the eggplant in the basket").unwrap();
    let frame = vla_tools::sample::example_frame(320, 240, 5);
    let pixels = pixel_values(&frame, &PreprocessorConfig::load(&dir).unwrap()).unwrap();

    let gen = model.generate(&be, &mut ws, &pixels, &ids, 7, true).unwrap();
    let tf = model.teacher_forced(&be, &mut ws, &pixels, &ids, &gen.tokens, Positions::Action(7), None, true).unwrap();
    let (d, v) = (spec.llm.hidden, spec.llm.vocab);
    assert_eq!(tf.seq_len, gen.seq_len + 6);
    assert_eq!(tf.layer_cosine.len(), spec.llm.layers.len());
    assert!(tf.layer_cosine.iter().all(|c| (-1.0..=1.0).contains(c)));
    for k in 0..7 {
        let c = cosine(&tf.hidden[k * d..(k + 1) * d], &gen.hidden[k * d..(k + 1) * d]);
        assert!(c > 0.999999, "position {k}: cosine {c}");
        let row = &tf.logits[k * v..(k + 1) * v];
        let best = (0..v).fold(0, |b, i| if row[i] > row[b] { i } else { b });
        assert_eq!(best as u32, gen.tokens[k], "position {k}");
    }

    let x = model.decoder_input(&be, &mut ws, &pixels, &ids, &gen.tokens).unwrap();
    assert_eq!(x.len(), tf.seq_len * d);

    let none = vec![false; spec.llm.layers.len()];
    let same = model
        .teacher_forced(&be, &mut ws, &pixels, &ids, &gen.tokens, Positions::Action(7), Some(&none), false)
        .unwrap();
    assert_eq!(same.hidden, tf.hidden);
    let mut skip = none.clone();
    skip[1] = true;
    let skipped = model
        .teacher_forced(&be, &mut ws, &pixels, &ids, &gen.tokens, Positions::Action(7), Some(&skip), false)
        .unwrap();
    assert!(cosine(&skipped.hidden, &tf.hidden) < 0.9999, "skipping a layer must change the hidden states");
}
