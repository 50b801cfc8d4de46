//! Per-feature standardisation fitted on training data and stored with the model.

use serde::{Deserialize, Serialize};

/// `x_normalised = (x - mean) / std`. A feature that never varies gets std 1, so it passes through
/// shifted but never divides by zero.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl Normalizer {
    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    /// Fits on rows of width `dim` stored back to back in `data` (accumulated in f64).
    pub fn fit(data: &[f32], dim: usize) -> Self {
        let rows = data.len() / dim;
        if rows == 0 {
            return Self::identity(dim);
        }
        let mut mean = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for (m, &v) in mean.iter_mut().zip(row) {
                *m += v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= rows as f64);
        let mut var = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
                *s += (v as f64 - m).powi(2);
            }
        }
        let std = var
            .iter()
            .map(|s| {
                let sd = (s / rows as f64).sqrt();
                if sd < 1e-6 {
                    1.0
                } else {
                    sd as f32
                }
            })
            .collect();
        Self {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standardises_and_survives_constant_features() {
        let data = [1.0, 5.0, 3.0, 5.0, 5.0, 5.0];
        let n = Normalizer::fit(&data, 2);
        assert!((n.mean[0] - 3.0).abs() < 1e-6 && (n.mean[1] - 5.0).abs() < 1e-6);
        assert!((n.std[0] - (8.0f32 / 3.0).sqrt()).abs() < 1e-5);
        assert_eq!(n.std[1], 1.0);
    }
}
