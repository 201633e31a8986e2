//! `OpenVla::generate_phased` (the action split by clock stamps) gives `generate`'s tokens, and its
//! phases tile the device span: vision, projector, prefill and each decode step add up to it, and
//! every tower ends by the end of vision. On the CPU backend the stamps are the host's clock.

mod common;

use vla_runtime::backend::cpu::Cpu;
use vla_runtime::model::Phase;
use vla_tools::tiny::Variant;

#[test]
fn phased_action_gives_the_tokens_and_its_phases_tile_the_span() {
    let common::Tiny { spec, model, mut ws, .. } = common::tiny_on_cpu(Variant::Pruned, 16);
    let be = Cpu;
    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64;
    let pixels: Vec<f32> = (0..model.pixel_len()).map(|i| ((i as u64 ^ seed) % 255) as f32 / 127.0 - 1.0).collect();
    let ids = [1u32, 450, 7 + (seed % 900) as u32, 29871, 13];
    let plain = model.generate(&be, &mut ws, &pixels, &ids, 7, false).unwrap();
    let a = model.generate_phased(&be, &mut ws, &pixels, &ids, 7).unwrap();
    assert_eq!(a.generation.tokens, plain.tokens);
    let of = |p: Phase| a.phases.iter().find(|t| t.phase == p).map(|t| t.seconds);
    let vision = of(Phase::Vision).unwrap();
    for i in 0..spec.towers.len() {
        let end = of(Phase::Tower(i)).unwrap();
        assert!(end > 0.0 && end <= vision, "tower {i} ends at {end} s, vision at {vision} s");
    }
    let tiled: f64 = a.phases.iter().filter(|t| !matches!(t.phase, Phase::Tower(_))).map(|t| t.seconds).sum();
    assert_eq!(a.phases.iter().filter(|t| matches!(t.phase, Phase::Decode(_))).count(), 6);
    assert!((tiled - a.device_seconds).abs() <= 1e-9 * 16.0, "phases {tiled} s, span {} s", a.device_seconds);
    assert!(a.phases.iter().all(|t| t.seconds > 0.0), "{:?}", a.phases);
    assert!(a.wall_seconds >= a.device_seconds);
}
