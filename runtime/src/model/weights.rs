//! Where a model's weights come from: a [`Checkpoint`] (the mapped safetensors of a model directory)
//! or [`Synthetic`] random weights of the exact shapes, made on the device (benchmarks of any
//! architecture, pruned or not, without writing or reading a checkpoint).
//!
//! The model asks for every tensor by its Hugging Face name and the shape its architecture expects:
//! matrices go straight to the backend ([`Backend::matrix`] for a checkpoint,
//! [`Backend::random_matrix`] for synthetic weights), small tensors (norm weights, biases, position
//! embeddings, class and register tokens) come back as host values.

use crate::backend::Backend;
use crate::checkpoint::Checkpoint;
use crate::error::{Error, Result};
use crate::rng::Rng;

/// A source of model weights, by tensor name.
pub trait Weights {
    /// The weight matrix `name`, expected of `shape` (seen as `[shape[0], product of the rest]`).
    fn matrix<B: Backend>(&self, be: &B, name: &str, shape: &[usize]) -> Result<B::Mat>;
    /// The values of the small tensor `name`, expected of `shape`, on the host.
    fn values(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>>;
}

/// The checkpoint as it has always been read: the expected shapes are not re-checked here
/// ([`Checkpoint::validate`] checks every shape when a model directory is opened).
impl Weights for Checkpoint {
    fn matrix<B: Backend>(&self, be: &B, name: &str, _shape: &[usize]) -> Result<B::Mat> {
        be.matrix(self.get(name)?)
    }
    fn values(&self, name: &str, _shape: &[usize]) -> Result<Vec<f32>> {
        Ok(self.get(name)?.to_f32_vec())
    }
}

/// Random weights of the exact shapes the architecture asks for, generated on the device.
///
/// Matrices are uniform with standard deviation `1/sqrt(cols)` (so every product keeps activations
/// O(1)); the token embedding is uniform in [-1, 1); norm weights are 1 ± 0.05, LayerScale factors
/// 0.5 ± 0.05, biases ± 0.02, position embeddings and class/register tokens ± 0.5. Every tensor's
/// values depend only on the seed and its name.
#[derive(Debug, Clone, Copy, Default)]
pub struct Synthetic {
    pub seed: u64,
}

impl Synthetic {
    pub fn new(seed: u64) -> Self {
        Synthetic { seed }
    }

    /// The generator seed of tensor `name` (FNV-1a of the name, mixed with the seed).
    pub fn tensor_seed(&self, name: &str) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in name.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        h ^ self.seed.rotate_left(17)
    }
}

/// `(rows, cols)` of a matrix of `shape`.
pub fn matrix_dims(shape: &[usize]) -> (usize, usize) {
    let rows = shape.first().copied().unwrap_or(1);
    let cols = shape.iter().skip(1).product::<usize>();
    (rows, if shape.len() < 2 { 1 } else { cols })
}

impl Weights for Synthetic {
    fn matrix<B: Backend>(&self, be: &B, name: &str, shape: &[usize]) -> Result<B::Mat> {
        let (rows, cols) = matrix_dims(shape);
        if rows == 0 && cols == 0 {
            return Err(Error::Input(format!("synthetic weights: tensor `{name}` has the empty shape {shape:?}")));
        }
        let scale = if name.ends_with("embed_tokens.weight") {
            1.0
        } else {
            // Uniform in [-a, a) has standard deviation a/√3.
            (3.0 / cols.max(1) as f32).sqrt()
        };
        be.random_matrix(rows, cols, self.tensor_seed(name), scale)
    }

    fn values(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let n: usize = shape.iter().product();
        let (offset, spread) = if name.ends_with("scale_factor") {
            (0.5, 0.05)
        } else if name.contains("norm") && name.ends_with(".weight") {
            (1.0, 0.05)
        } else if name.ends_with(".bias") {
            (0.0, 0.02)
        } else {
            // pos_embed, cls_token, reg_token
            (0.0, 0.5)
        };
        let mut rng = Rng::new(self.tensor_seed(name));
        Ok((0..n).map(|_| offset + spread * (2.0 * rng.uniform() - 1.0)).collect())
    }
}
