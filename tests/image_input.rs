//! The 8-bit image path: `Backend::normalize_rgb8` gives the host preprocessing's values bit for
//! bit, and an action handed the 8-bit image (`Pixels::Rgb8`) gives the tokens of one handed the
//! host's normalised values, whichever came first.

mod common;

use vla_runtime::backend::{cpu::Cpu, Backend};
use vla_runtime::image::{PreprocessorConfig, RgbImage};
use vla_runtime::model::Pixels;
use vla_runtime::rng::Rng;
use vla_tools::tiny::Variant;

fn seed() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
}

/// Uniform noise: every byte value occurs.
fn noise(rng: &mut Rng, side: u32) -> RgbImage {
    RgbImage::new(side, side, (0..3 * side * side).map(|_| rng.byte()).collect()).unwrap()
}

#[test]
fn device_normalisation_matches_the_host_preprocessing_bits() {
    let pre = PreprocessorConfig::default_openvla().resolve().unwrap();
    let mut rng = Rng::new(seed());
    // An odd side, so the last packed word is partly used.
    for side in [224u32, 15] {
        let img = noise(&mut rng, side);
        let pre = vla_runtime::image::ResolvedPreprocess { width: side, height: side, ..pre.clone() };
        let want = pre.apply(&img).unwrap();
        let hw = (side * side) as usize;
        let mut rgb = Cpu.alloc_ids((3 * hw).div_ceil(4)).unwrap();
        Cpu.write_bytes(&mut rgb, &img.data).unwrap();
        let mut out = vec![f32::NAN; want.len()];
        Cpu.normalize_rgb8(&rgb, hw, &pre.mean, &pre.std, &mut out).unwrap();
        let diff = want.iter().zip(&out).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(diff, 0, "side {side}: {diff} of {} values differ", want.len());
        // Too short an image buffer, or mismatched normalisations, are errors.
        assert!(Cpu.normalize_rgb8(&rgb, hw + 2, &pre.mean, &pre.std, &mut out).is_err());
        assert!(Cpu.normalize_rgb8(&rgb, hw, &pre.mean[..1], &pre.std, &mut out).is_err());
    }
}

#[test]
fn an_action_on_the_8_bit_image_gives_the_tokens_of_its_host_values() {
    let common::Tiny { _tmp, dir, spec, model, mut ws } = common::tiny_on_cpu(Variant::Pruned, 16);
    let be = Cpu;
    let side = spec.towers[0].image_size as u32;
    let pre = PreprocessorConfig::load(&dir).unwrap().resolve().unwrap();
    let mut rng = Rng::new(seed());
    let ids = [1u32, 450, 7 + rng.range(0, 900), 29871, 13];
    let (a, b) = (noise(&mut rng, side), noise(&mut rng, side));
    let (va, vb) = (pre.apply(&a).unwrap(), pre.apply(&b).unwrap());
    let want_a = model.generate(&be, &mut ws, &va, &ids, 7, true).unwrap();
    let want_b = model.generate(&be, &mut ws, &vb, &ids, 7, true).unwrap();
    assert_ne!(want_a.hidden, want_b.hidden, "two random images gave the same hidden states");
    for (img, want) in [(&a, &want_a), (&b, &want_b), (&a, &want_a)] {
        let got = model.generate(&be, &mut ws, Pixels::rgb8(img, &pre), &ids, 7, true).unwrap();
        assert_eq!(got.tokens, want.tokens);
        assert_eq!(got.hidden, want.hidden, "the 8-bit path's hidden states differ from the host values'");
    }
    // Back to host values: the device normalisation no longer applies.
    assert_eq!(model.generate(&be, &mut ws, &vb, &ids, 7, true).unwrap().hidden, want_b.hidden);
    // A wrong size or tower count is an input error.
    assert!(model
        .generate(&be, &mut ws, Pixels::Rgb8 { data: &a.data[3..], mean: &pre.mean, std: &pre.std }, &ids, 7, false)
        .is_err());
    assert!(model
        .generate(
            &be,
            &mut ws,
            Pixels::Rgb8 { data: &a.data, mean: &pre.mean[..1], std: &pre.std[..1] },
            &ids,
            7,
            false
        )
        .is_err());
}
