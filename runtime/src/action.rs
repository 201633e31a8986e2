//! From the 7 generated token ids to a 7-D end-effector action: token → bin → normalized value in
//! [-1, 1] → un-normalized with the dataset's q01/q99 (BOUNDS_Q99), as OpenVLA's action tokenizer does.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::config::{ActionStats, DatasetStats};
use crate::error::{Error, Result};

/// One predicted action.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Action {
    /// `[Δx, Δy, Δz, Δroll, Δpitch, Δyaw, gripper]` in the units of the chosen dataset.
    pub values: Vec<f64>,
    /// The generated token ids, one per action dimension.
    pub tokens: Vec<u32>,
}

/// Decodes token ids into actions for one set of dataset statistics.
#[derive(Debug, Clone)]
pub struct ActionDecoder {
    /// Size of the base vocabulary: action tokens are `base_vocab - 1 - bin`.
    pub base_vocab: u32,
    centers: Vec<f64>,
    pub stats: ActionStats,
    pub key: String,
}

impl ActionDecoder {
    /// Picks the statistics for `unnorm_key`; a missing key is only allowed when there is exactly one.
    pub fn new(
        norm_stats: &BTreeMap<String, DatasetStats>,
        unnorm_key: Option<&str>,
        n_bins: usize,
        base_vocab: usize,
    ) -> Result<Self> {
        let keys: Vec<&str> = norm_stats.keys().map(String::as_str).collect();
        let key = match unnorm_key {
            Some(k) => {
                if !norm_stats.contains_key(k) {
                    return Err(Error::Stats(format!(
                        "unnorm_key `{k}` is not in the statistics; available keys: {}",
                        keys.join(", ")
                    )));
                }
                k.to_string()
            }
            None if keys.len() == 1 => keys[0].to_string(),
            None if keys.is_empty() => {
                return Err(Error::Stats("the model has no action statistics (norm_stats)".into()))
            }
            None => {
                return Err(Error::Stats(format!(
                    "the model holds statistics for {} datasets; choose one with unnorm_key: {}",
                    keys.len(),
                    keys.join(", ")
                )))
            }
        };
        let stats = norm_stats[&key].action.clone();
        let dim = stats.q01.len();
        if dim == 0 || stats.q99.len() != dim || stats.mask.as_ref().is_some_and(|m| m.len() != dim) {
            return Err(Error::Stats(format!(
                "statistics `{key}`: q01, q99 and mask must have the same non-zero length"
            )));
        }
        if n_bins < 2 || base_vocab < n_bins {
            return Err(Error::Stats(format!("{n_bins} bins do not fit a base vocabulary of {base_vocab}")));
        }
        // edges = linspace(-1, 1, n_bins); centers = midpoints (n_bins - 1 of them), in f64 as numpy.
        let edges: Vec<f64> = (0..n_bins).map(|j| -1.0 + 2.0 * j as f64 / (n_bins - 1) as f64).collect();
        let centers = edges.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
        Ok(ActionDecoder { base_vocab: base_vocab as u32, centers, stats, key })
    }

    /// Number of action dimensions (= tokens to generate).
    pub fn dim(&self) -> usize {
        self.stats.q01.len()
    }

    /// Normalized value in [-1, 1] of one token id (ids outside the action range clamp to the ends).
    pub fn normalized(&self, token: u32) -> f64 {
        let k = self.base_vocab as i64 - token as i64;
        let idx = (k - 1).clamp(0, self.centers.len() as i64 - 1) as usize;
        self.centers[idx]
    }

    /// Un-normalized action for the generated ids.
    pub fn decode(&self, tokens: &[u32]) -> Action {
        let values = tokens
            .iter()
            .enumerate()
            .map(|(j, &t)| {
                let n = self.normalized(t);
                let masked = self.stats.mask.as_ref().is_none_or(|m| m[j]);
                if masked {
                    let (lo, hi) = (self.stats.q01[j], self.stats.q99[j]);
                    0.5 * (n + 1.0) * (hi - lo) + lo
                } else {
                    n
                }
            })
            .collect();
        Action { values, tokens: tokens.to_vec() }
    }
}

/// LIBERO's gripper convention: the model's [0, 1] (1 = open) becomes ±1 with −1 = open.
pub fn libero_gripper(action: &mut Action) {
    if let Some(g) = action.values.last_mut() {
        let s = 2.0 * *g - 1.0;
        *g = -(if s > 0.0 {
            1.0
        } else if s < 0.0 {
            -1.0
        } else {
            0.0
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(keys: &[&str]) -> BTreeMap<String, DatasetStats> {
        keys.iter()
            .map(|k| {
                let s: DatasetStats = serde_json::from_str(
                    r#"{"action": {"q01": [-1.0, 0.0, 0.5, 0, 0, 0, 0], "q99": [1.0, 2.0, 0.5, 1, 1, 1, 1],
                                   "mask": [true, true, true, true, true, true, false]}}"#,
                )
                .unwrap();
                (k.to_string(), s)
            })
            .collect()
    }

    #[test]
    fn bins_centers_and_clamping() {
        let d = ActionDecoder::new(&stats(&["a"]), None, 256, 32000).unwrap();
        assert!((d.normalized(31999) + 0.996078431372549).abs() < 1e-12);
        assert_eq!(d.normalized(31872), 0.0);
        assert_eq!(d.normalized(31745), d.normalized(31744));
        assert_eq!(d.normalized(5), d.normalized(31744));
        assert_eq!(d.normalized(32050), d.normalized(31999));
        let a = d.decode(&[31872, 31872, 31000, 31872, 31872, 31872, 31999]);
        assert!((a.values[0] - 0.0).abs() < 1e-12);
        assert!((a.values[1] - 1.0).abs() < 1e-12);
        assert_eq!(a.values[2], 0.5); // q01 == q99 gives lo
        assert!((a.values[6] + 0.996078431372549).abs() < 1e-12); // unmasked: raw center
    }

    #[test]
    fn several_keys_need_a_choice() {
        let e = ActionDecoder::new(&stats(&["bridge_orig", "kuka"]), None, 256, 32000).unwrap_err().to_string();
        assert!(e.contains("bridge_orig") && e.contains("kuka") && e.contains("unnorm_key"), "{e}");
        let e = ActionDecoder::new(&stats(&["bridge_orig"]), Some("libero"), 256, 32000).unwrap_err().to_string();
        assert!(e.contains("libero") && e.contains("bridge_orig"), "{e}");
        assert!(ActionDecoder::new(&stats(&["bridge_orig", "kuka"]), Some("kuka"), 256, 32000).is_ok());
    }

    #[test]
    fn libero_gripper_flips_and_binarizes() {
        let mut a = Action { values: vec![0.0; 6].into_iter().chain([0.9]).collect(), tokens: vec![] };
        libero_gripper(&mut a);
        assert_eq!(a.values[6], -1.0);
        let mut a = Action { values: vec![0.1], tokens: vec![] };
        libero_gripper(&mut a);
        assert_eq!(a.values[0], 1.0);
    }
}
