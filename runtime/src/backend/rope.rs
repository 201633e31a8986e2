//! RoPE angles, defined once for every backend: the CPU reference rotates with [`RopeFreqs::cos_sin`]
//! and the CUDA backend uploads a [`RopeFreqs::table`] of the same values, so both rotate by
//! bit-identical cos/sin (GPU `sinf`/`powf` are 1-2 ulp off libm, which at positions in the thousands
//! moves angles by ~1e-4).

use rayon::prelude::*;

/// The inverse frequencies of one (head dim, theta), in f32 as transformers 4.40.1 computes them:
/// `inv_freq[i] = 1 / theta^(2i / head_dim)` for `i < head_dim / 2`.
#[derive(Debug, Clone)]
pub struct RopeFreqs {
    inv_freq: Vec<f32>,
}

impl RopeFreqs {
    pub fn new(head_dim: usize, theta: f32) -> RopeFreqs {
        let inv_freq = (0..head_dim / 2).map(|i| 1.0 / theta.powf((2 * i) as f32 / head_dim as f32)).collect();
        RopeFreqs { inv_freq }
    }

    /// Rotated pairs per head (`head_dim / 2`).
    pub fn half(&self) -> usize {
        self.inv_freq.len()
    }

    /// `(cos, sin)` of pair `i` at position `pos`: the angle `pos · inv_freq[i]` in f32 (`i < half`).
    #[inline]
    pub fn cos_sin(&self, pos: usize, i: usize) -> (f32, f32) {
        let (s, c) = (pos as f32 * self.inv_freq[i]).sin_cos();
        (c, s)
    }

    /// `(cos, sin)` of positions `0..positions`, laid out `[pos][i]` with the pair interleaved
    /// (`2 · half` floats per position: a CUDA `float2` array).
    pub fn table(&self, positions: usize) -> Vec<f32> {
        let half = self.half();
        let mut t = vec![0.0f32; positions * 2 * half];
        t.par_chunks_mut((2 * half).max(1)).enumerate().for_each(|(pos, row)| {
            for (i, cs) in row.chunks_exact_mut(2).enumerate() {
                (cs[0], cs[1]) = self.cos_sin(pos, i);
            }
        });
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rope_table_matches_cos_sin() {
        for hd in [2, 32, 34, 128] {
            let f = RopeFreqs::new(hd, 10000.0);
            let t = f.table(3000);
            assert_eq!(t.len(), 3000 * hd);
            for pos in [0, 1, 7, 2047, 2999] {
                for i in 0..hd / 2 {
                    let (c, s) = f.cos_sin(pos, i);
                    let k = (pos * (hd / 2) + i) * 2;
                    let (got, want) = ((t[k].to_bits(), t[k + 1].to_bits()), (c.to_bits(), s.to_bits()));
                    assert_eq!(got, want, "hd {hd} pos {pos} i {i}");
                }
            }
        }
        assert!(RopeFreqs::new(0, 10000.0).table(5).is_empty());
    }
}
