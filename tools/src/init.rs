//! Deterministic random weights for generated models (the tiny test model and synthetic
//! OpenVLA-shaped checkpoints): each tensor's values depend only on the seed and its name, with
//! scales chosen so activations stay O(1) through every block.

use half::bf16;
use rayon::prelude::*;
use vla_runtime::schema::TensorSpec;

pub use vla_runtime::rng::Rng;

/// FNV-1a of a tensor name, mixed with the seed.
pub fn name_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h ^ seed.rotate_left(17)
}

/// How a tensor is filled: `offset + scale · N(0, 1)`.
pub fn init_rule(t: &TensorSpec) -> (f32, f32) {
    let n = &t.name;
    let fan_in = if t.shape.len() >= 2 { t.shape[1..].iter().product::<usize>() } else { 1 };
    if n.ends_with("scale_factor") {
        (0.5, 0.1)
    } else if n.contains("norm") && n.ends_with(".weight") {
        (1.0, 0.1)
    } else if n.ends_with(".bias") {
        (0.0, 0.02)
    } else if n.ends_with("pos_embed") || n.ends_with("cls_token") || n.ends_with("reg_token") || n.ends_with("latent")
    {
        (0.0, 0.5)
    } else if n.ends_with("embed_tokens.weight") {
        (0.0, 1.0)
    } else {
        (0.0, 1.0 / (fan_in.max(1) as f32).sqrt())
    }
}

/// Values of a tensor: Gaussian, generated in parallel chunks (each chunk seeded by its index so the
/// result does not depend on the thread count).
pub fn random_tensor(seed: u64, t: &TensorSpec) -> Vec<bf16> {
    let (offset, scale) = init_rule(t);
    let base = name_seed(seed, &t.name);
    const CHUNK: usize = 1 << 16;
    let mut out = vec![bf16::ZERO; t.numel()];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
        let mut rng = Rng::new(base.wrapping_add((c as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)));
        for v in chunk.iter_mut() {
            *v = bf16::from_f32(offset + scale * rng.normal());
        }
    });
    out
}
