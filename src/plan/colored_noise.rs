//! Gaussian noise with a power-law spectrum along the planning horizon (iCEM's colored noise,
//! Pinneri et al. 2020): power ~ 1 / f^beta, so that beta = 0 is white noise and larger betas
//! put the variance into slow components. A sampled action sequence is then a smooth correction
//! held over several steps rather than a twitch at each step, which is what a gait needs.
//!
//! The construction is the one of the `colorednoise` package iCEM uses (`powerlaw_psd_gaussian`:
//! Timmer and Koenig 1995): independent Gaussian Fourier coefficients scaled by f^(-beta / 2),
//! frequencies below 1 / n held at 1 / n and an inverse real DFT; the normalisation here is exact
//! (unit variance at every step). The inverse DFT is written out over precomputed cosines and sines: a horizon has
//! at most a few dozen steps, where O(n^2) is a few hundred multiply-adds per sequence and an FFT
//! (and a crate for it) buys nothing.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

/// A sampler of unit-variance sequences of one length with one spectral exponent.
#[derive(Debug, Clone)]
pub struct ColoredNoise {
    len: usize,
    /// Standard deviation of each frequency's coefficients, f^(-beta / 2), scaled so that every
    /// step has unit variance: [len / 2 + 1].
    scales: Vec<f32>,
    /// cos and sin of 2 pi k t / len, [t][k].
    cos: Vec<f32>,
    sin: Vec<f32>,
}

impl ColoredNoise {
    /// `beta` must be finite and non-negative; `len` at least 1.
    pub fn new(len: usize, beta: f64) -> Self {
        assert!(len >= 1, "colored noise needs at least one step");
        assert!(
            beta.is_finite() && beta >= 0.0,
            "colored noise exponent must be finite and non-negative, got {beta}"
        );
        let n = len as f64;
        let bins = len / 2 + 1;
        // Frequencies k / n; below the lowest resolvable one (1 / n), the DC bin takes its scale.
        let mut scales: Vec<f64> = (0..bins)
            .map(|k| (k.max(1) as f64 / n).powf(-beta / 2.0))
            .collect();
        // Each step's variance of the sum below, sum_k Re(X_k e^{i theta}) doubled for the complex
        // bins: 2 s_0^2 (the real DC bin, sqrt(2) larger), 4 s_k^2 per complex bin, 2 s_{n/2}^2 for
        // an even length's real Nyquist bin; the same at every step (the process is circular).
        // The coefficients are scaled so that it is 1. (`colorednoise` divides by the spectrum
        // without its DC bin, which leaves white noise 7-10% above unit variance at these lengths
        // and red noise further above.)
        let nyquist = len.is_multiple_of(2).then_some(bins - 1);
        let variance: f64 = scales
            .iter()
            .enumerate()
            .map(|(k, s)| match k {
                0 => 2.0 * s * s,
                k if Some(k) == nyquist => 2.0 * s * s,
                _ => 4.0 * s * s,
            })
            .sum();
        let norm = 1.0 / variance.sqrt();
        scales.iter_mut().for_each(|s| *s *= norm);
        let mut cos = Vec::with_capacity(len * bins);
        let mut sin = Vec::with_capacity(len * bins);
        for t in 0..len {
            for k in 0..bins {
                let theta = 2.0 * std::f64::consts::PI * (k * t) as f64 / n;
                cos.push(theta.cos() as f32);
                sin.push(theta.sin() as f32);
            }
        }
        Self {
            len,
            scales: scales.into_iter().map(|s| s as f32).collect(),
            cos,
            sin,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Writes one sequence into `out[t * stride]`, t < len (a column of a [len, stride] array).
    pub fn sample_into(&self, rng: &mut impl Rng, out: &mut [f32], stride: usize) {
        let (n, bins) = (self.len, self.scales.len());
        if n == 1 {
            // One step has no spectrum: white noise.
            out[0] = StandardNormal.sample(rng);
            return;
        }
        // Bin by bin, in order: its Gaussian coefficients, then its share of every step of the
        // inverse DFT. The DC bin (and an even length's Nyquist bin) is real, its real part
        // sqrt(2) larger so that it carries its share of the variance; the complex bins count
        // twice (their mirror images).
        let nyquist = n.is_multiple_of(2).then_some(bins - 1);
        for k in 0..bins {
            let (re, im): (f32, f32) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
            let (mut real, mut imag) = (re * self.scales[k], im * self.scales[k]);
            let one_sided = k == 0 || Some(k) == nyquist;
            if one_sided {
                imag = 0.0;
                real *= std::f32::consts::SQRT_2;
            }
            for t in 0..n {
                let y = &mut out[t * stride];
                if k == 0 {
                    *y = real;
                    continue;
                }
                let term = real * self.cos[t * bins + k] - imag * self.sin[t * bins + k];
                *y += if one_sided { term } else { 2.0 * term };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Variance per step and correlation of neighbouring steps over many sequences.
    fn statistics(len: usize, beta: f64) -> (Vec<f64>, f64) {
        let noise = ColoredNoise::new(len, beta);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let draws = 20_000;
        let mut sums = vec![0.0f64; len];
        let mut squares = vec![0.0f64; len];
        let (mut cross, mut norm) = (0.0f64, 0.0f64);
        let mut sequence = vec![0.0f32; len];
        for _ in 0..draws {
            noise.sample_into(&mut rng, &mut sequence, 1);
            for (t, &y) in sequence.iter().enumerate() {
                sums[t] += y as f64;
                squares[t] += (y as f64).powi(2);
            }
            for pair in sequence.windows(2) {
                cross += (pair[0] * pair[1]) as f64;
                norm += (pair[0] * pair[0]) as f64;
            }
        }
        let variances = sums
            .iter()
            .zip(&squares)
            .map(|(s, q)| q / draws as f64 - (s / draws as f64).powi(2))
            .collect();
        (variances, cross / norm)
    }

    #[test]
    fn white_noise_is_uncorrelated_with_unit_variance() {
        for len in [15, 16, 30] {
            let (variances, lag1) = statistics(len, 0.0);
            for v in &variances {
                assert!((v - 1.0).abs() < 0.05, "len {len}: variance {v}");
            }
            assert!(lag1.abs() < 0.03, "len {len}: lag-1 correlation {lag1}");
        }
    }

    #[test]
    fn redder_noise_has_unit_variance_on_average_and_smoother_sequences() {
        let mut previous = 0.0;
        for beta in [1.0, 2.0, 3.0] {
            let (variances, lag1) = statistics(15, beta);
            let mean = variances.iter().sum::<f64>() / variances.len() as f64;
            assert!(
                (mean - 1.0).abs() < 0.05,
                "beta {beta}: mean variance {mean}"
            );
            assert!(
                lag1 > previous + 0.05,
                "beta {beta}: lag-1 correlation {lag1} not above {previous}"
            );
            previous = lag1;
        }
        assert!(previous > 0.8, "beta 3: lag-1 correlation {previous}");
    }

    #[test]
    fn a_column_is_written_with_its_stride_and_one_step_is_white() {
        let noise = ColoredNoise::new(4, 2.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut grid = [f32::NAN; 4 * 3];
        noise.sample_into(&mut rng, &mut grid[1..], 3);
        for (i, v) in grid.iter().enumerate() {
            assert_eq!(v.is_nan(), i % 3 != 1, "entry {i}: {v}");
        }
        let single = ColoredNoise::new(1, 2.0);
        let mut one = [f32::NAN];
        single.sample_into(&mut rng, &mut one, 1);
        assert!(one[0].is_finite());
    }
}
