//! Two-sample statistics for comparing methods across seeds: Welch's t-test (unequal variances,
//! the paper's Table II), the Mann-Whitney U rank test, a bootstrap confidence interval of the
//! difference of means, Hedges' g, and the smallest difference a study of this size can detect.
//!
//! Every function takes one value per independent sample. In `hobble report` that is one value
//! per seed: iterations of one training run are not independent of each other.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use statrs::distribution::{ContinuousCDF, Normal, StudentsT};

#[derive(Debug, Clone, PartialEq)]
pub struct WelchTest {
    pub t: f64,
    /// Welch-Satterthwaite degrees of freedom.
    pub df: f64,
    /// Two-sided p-value.
    pub p_value: f64,
    pub mean_a: f64,
    pub mean_b: f64,
}

fn mean_var(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var)
}

/// `None` when either sample has fewer than two values or both have zero variance.
pub fn welch_t_test(a: &[f64], b: &[f64]) -> Option<WelchTest> {
    if a.len() < 2 || b.len() < 2 {
        return None;
    }
    let (ma, va) = mean_var(a);
    let (mb, vb) = mean_var(b);
    let (sa, sb) = (va / a.len() as f64, vb / b.len() as f64);
    let se2 = sa + sb;
    if se2 <= 0.0 {
        return None;
    }
    let t = (ma - mb) / se2.sqrt();
    let df =
        se2.powi(2) / (sa.powi(2) / (a.len() as f64 - 1.0) + sb.powi(2) / (b.len() as f64 - 1.0));
    let dist = StudentsT::new(0.0, 1.0, df).ok()?;
    let p_value = 2.0 * (1.0 - dist.cdf(t.abs()));
    Some(WelchTest {
        t,
        df,
        p_value,
        mean_a: ma,
        mean_b: mb,
    })
}

#[derive(Debug, Clone, PartialEq)]
pub struct MannWhitney {
    /// U of the first sample: the number of (a, b) pairs with a > b, ties counting one half.
    pub u_a: f64,
    /// Two-sided p-value.
    pub p_value: f64,
    /// The exact null distribution was used (no ties, small samples); otherwise the normal
    /// approximation with tie and continuity corrections.
    pub exact: bool,
}

/// Samples up to this size (each) get the exact null distribution when there are no ties. At 5
/// seeds the normal approximation is poor, and the exact count is cheap.
const EXACT_MAX_SIZE: usize = 50;

/// The Mann-Whitney U test (two-sided), as `scipy.stats.mannwhitneyu` computes it with
/// `method="exact"` (no ties) or `method="asymptotic"` (ties). `None` when a sample is empty or a
/// value is not finite.
pub fn mann_whitney_u(a: &[f64], b: &[f64]) -> Option<MannWhitney> {
    if a.is_empty() || b.is_empty() || a.iter().chain(b).any(|v| !v.is_finite()) {
        return None;
    }
    let (n1, n2) = (a.len(), b.len());
    // Midranks of the pooled sample.
    let mut pooled: Vec<(f64, bool)> = a
        .iter()
        .map(|&v| (v, true))
        .chain(b.iter().map(|&v| (v, false)))
        .collect();
    pooled.sort_by(|x, y| x.0.total_cmp(&y.0));
    let mut rank_sum_a = 0.0;
    let mut tie_term = 0.0; // sum of t^3 - t over tie groups
    let mut i = 0;
    while i < pooled.len() {
        let mut j = i;
        while j + 1 < pooled.len() && pooled[j + 1].0 == pooled[i].0 {
            j += 1;
        }
        let midrank = (i + j) as f64 / 2.0 + 1.0;
        let group = (j - i + 1) as f64;
        tie_term += group.powi(3) - group;
        rank_sum_a += midrank * pooled[i..=j].iter().filter(|p| p.1).count() as f64;
        i = j + 1;
    }
    let u_a = rank_sum_a - (n1 * (n1 + 1)) as f64 / 2.0;
    let (m, n) = (n1 as f64, n2 as f64);
    let mean_u = m * n / 2.0;
    if tie_term == 0.0 && n1 <= EXACT_MAX_SIZE && n2 <= EXACT_MAX_SIZE {
        let counts = u_null_counts(n1, n2);
        let total: f64 = counts.iter().sum();
        let u = u_a.round() as usize;
        let cdf: f64 = counts[..=u].iter().sum::<f64>() / total;
        let sf: f64 = counts[u..].iter().sum::<f64>() / total;
        return Some(MannWhitney {
            u_a,
            p_value: (2.0 * cdf.min(sf)).min(1.0),
            exact: true,
        });
    }
    let variance = m * n / 12.0 * ((m + n + 1.0) - tie_term / ((m + n) * (m + n - 1.0)));
    if variance <= 0.0 {
        // Every value equal: no evidence either way.
        return Some(MannWhitney {
            u_a,
            p_value: 1.0,
            exact: false,
        });
    }
    let z = ((u_a - mean_u).abs() - 0.5).max(0.0) / variance.sqrt();
    let normal = Normal::new(0.0, 1.0).ok()?;
    Some(MannWhitney {
        u_a,
        p_value: (2.0 * (1.0 - normal.cdf(z))).min(1.0),
        exact: false,
    })
}

/// The smallest two-sided p the exact Mann-Whitney test can give for samples of sizes m and n
/// (no ties): both extreme orderings out of C(m+n, m), so at 5 vs 5 it is 2 / 252, whatever the
/// data.
pub fn smallest_exact_p(m: usize, n: usize) -> f64 {
    let (m, n) = (m as u64, n as u64);
    let orderings = (0..m.min(n)).fold(1.0, |acc, i| acc * (m + n - i) as f64 / (i + 1) as f64);
    (2.0 / orderings).min(1.0)
}

/// How many of the C(m+n, m) orderings of m and n distinct values give U = 0, 1, ..., m*n:
/// the recursion f(m, n, u) = f(m-1, n, u-n) + f(m, n-1, u), built up over n.
fn u_null_counts(m: usize, n: usize) -> Vec<f64> {
    // table[i][j] holds the counts for sizes (i, j); only the previous j is kept.
    let mut previous: Vec<Vec<f64>> = (0..=m).map(|_| vec![1.0]).collect(); // n = 0: U = 0 only
    for j in 1..=n {
        let mut current: Vec<Vec<f64>> = Vec::with_capacity(m + 1);
        current.push(vec![1.0]); // m = 0
        for i in 1..=m {
            let mut counts = vec![0.0; i * j + 1];
            // The largest value belongs to the first sample: it beats all j values of the second.
            for (u, c) in current[i - 1].iter().enumerate() {
                counts[u + j] += c;
            }
            // The largest value belongs to the second sample: it adds nothing to U.
            for (u, c) in previous[i].iter().enumerate() {
                counts[u] += c;
            }
            current.push(counts);
        }
        previous = current;
    }
    previous.swap_remove(m)
}

/// A percentile bootstrap confidence interval of mean(a) - mean(b): each sample resampled with
/// replacement on its own, `resamples` times, from a fixed seed so the report redraws the same.
#[derive(Debug, Clone, PartialEq)]
pub struct BootstrapInterval {
    pub difference: f64,
    pub low: f64,
    pub high: f64,
    pub level: f64,
}

pub fn bootstrap_mean_difference(
    a: &[f64],
    b: &[f64],
    level: f64,
    resamples: usize,
    seed: u64,
) -> Option<BootstrapInterval> {
    if a.is_empty() || b.is_empty() || resamples == 0 || !(0.0..1.0).contains(&level) {
        return None;
    }
    let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let resample_mean = |x: &[f64], rng: &mut ChaCha8Rng| {
        (0..x.len())
            .map(|_| x[rng.gen_range(0..x.len())])
            .sum::<f64>()
            / x.len() as f64
    };
    let mut differences: Vec<f64> = (0..resamples)
        .map(|_| resample_mean(a, &mut rng) - resample_mean(b, &mut rng))
        .collect();
    differences.sort_by(f64::total_cmp);
    let quantile = |q: f64| {
        let position = q * (differences.len() - 1) as f64;
        let (lo, hi) = (position.floor() as usize, position.ceil() as usize);
        let w = position - lo as f64;
        differences[lo] * (1.0 - w) + differences[hi] * w
    };
    let tail = (1.0 - level) / 2.0;
    Some(BootstrapInterval {
        difference: mean(a) - mean(b),
        low: quantile(tail),
        high: quantile(1.0 - tail),
        level,
    })
}

/// Hedges' g: Cohen's d over the pooled standard deviation with the small-sample correction
/// J = 1 - 3 / (4 (n_a + n_b) - 9). `None` when a sample has fewer than two values or the pooled
/// deviation is zero.
pub fn hedges_g(a: &[f64], b: &[f64]) -> Option<f64> {
    let pooled = pooled_std(a, b)?;
    if pooled <= 0.0 {
        return None;
    }
    let (ma, _) = mean_var(a);
    let (mb, _) = mean_var(b);
    let correction = 1.0 - 3.0 / (4.0 * (a.len() + b.len()) as f64 - 9.0);
    Some((ma - mb) / pooled * correction)
}

/// The pooled standard deviation of two samples, each with at least two values.
pub fn pooled_std(a: &[f64], b: &[f64]) -> Option<f64> {
    if a.len() < 2 || b.len() < 2 {
        return None;
    }
    let (_, va) = mean_var(a);
    let (_, vb) = mean_var(b);
    let (na, nb) = (a.len() as f64, b.len() as f64);
    Some((((na - 1.0) * va + (nb - 1.0) * vb) / (na + nb - 2.0)).sqrt())
}

/// The smallest true difference of means that a two-sided t-test at `alpha` detects with
/// probability `power`, for samples of these sizes with this common standard deviation:
/// (t_{1-alpha/2, df} + t_{power, df}) * sd * sqrt(1/n_a + 1/n_b), df = n_a + n_b - 2 (the usual
/// approximation of the noncentral t; at 5 vs 5 it gives d = 2.02, as power tables do).
pub fn minimum_detectable_difference(
    n_a: usize,
    n_b: usize,
    std: f64,
    alpha: f64,
    power: f64,
) -> Option<f64> {
    if n_a < 2 || n_b < 2 || !std.is_finite() || std < 0.0 {
        return None;
    }
    let df = (n_a + n_b - 2) as f64;
    let t = StudentsT::new(0.0, 1.0, df).ok()?;
    let critical = t.inverse_cdf(1.0 - alpha / 2.0) + t.inverse_cdf(power);
    Some(critical * std * (1.0 / n_a as f64 + 1.0 / n_b as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The worked example of Welch's test on Wikipedia ("Welch's t-test", example 1): two samples
    /// of 15 with t = -2.46, df = 24.99, two-sided p = 0.021.
    #[test]
    fn matches_the_textbook_example() {
        let a = [
            27.5, 21.0, 19.0, 23.6, 17.0, 17.9, 16.9, 20.1, 21.9, 22.6, 23.1, 19.6, 19.0, 21.7,
            21.4,
        ];
        let b = [
            27.1, 22.0, 20.8, 23.4, 23.4, 23.5, 25.8, 22.0, 24.8, 20.2, 21.9, 22.1, 22.9, 20.5,
            24.4,
        ];
        let test = welch_t_test(&a, &b).unwrap();
        assert!((test.t - (-2.46)).abs() < 0.01, "t = {}", test.t);
        assert!((test.df - 24.99).abs() < 0.05, "df = {}", test.df);
        assert!((test.p_value - 0.021).abs() < 0.001, "p = {}", test.p_value);
        assert!(welch_t_test(&[1.0], &b).is_none());
        assert!(welch_t_test(&[1.0, 1.0], &[2.0, 2.0]).is_none());
    }

    /// Reference values from scipy 1.17.1: `mannwhitneyu(a, b, method="exact")` and, with ties,
    /// `method="asymptotic"` (continuity-corrected).
    #[test]
    fn mann_whitney_matches_scipy() {
        let exact = mann_whitney_u(&[3.1, 4.2, 5.0, 2.8, 6.3], &[1.2, 2.5, 0.9, 3.0, 1.8]).unwrap();
        assert!(exact.exact);
        assert_eq!(exact.u_a, 24.0);
        assert!(
            (exact.p_value - 0.015873015873015872).abs() < 1e-12,
            "{exact:?}"
        );
        let unequal = mann_whitney_u(
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0],
            &[2.5, 3.5, 8.0, 9.0, 10.0, 11.0],
        )
        .unwrap();
        assert_eq!(unequal.u_a, 9.0);
        assert!(
            (unequal.p_value - 0.10139860139860139).abs() < 1e-12,
            "{unequal:?}"
        );
        let ties = mann_whitney_u(
            &[1.0, 2.0, 2.0, 3.0, 4.0, 5.0],
            &[2.0, 3.0, 3.0, 6.0, 7.0, 7.0, 8.0],
        )
        .unwrap();
        assert!(!ties.exact);
        assert_eq!(ties.u_a, 9.0);
        assert!((ties.p_value - 0.0962020408864322).abs() < 1e-9, "{ties:?}");
        // At 5 vs 5 the smallest two-sided p is 2 / C(10, 5) = 0.0079: a rank test cannot reach
        // the paper's p < 1e-4 with 5 seeds, whatever the data.
        let apart = mann_whitney_u(&[10.0, 11.0, 12.0, 13.0, 14.0], &[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert!((apart.unwrap().p_value - 2.0 / 252.0).abs() < 1e-12);
        let same = mann_whitney_u(&[1.0, 1.0], &[1.0, 1.0]).unwrap();
        assert_eq!(same.p_value, 1.0);
        assert!(mann_whitney_u(&[], &[1.0]).is_none());
        assert!(mann_whitney_u(&[f64::NAN], &[1.0]).is_none());
    }

    #[test]
    fn u_null_counts_sum_to_the_number_of_orderings() {
        let counts = u_null_counts(5, 5);
        assert_eq!(counts.len(), 26);
        assert_eq!(counts.iter().sum::<f64>(), 252.0);
        assert_eq!((counts[0], counts[1], counts[2]), (1.0, 1.0, 2.0));
        assert_eq!(
            counts,
            counts.iter().rev().copied().collect::<Vec<_>>(),
            "symmetric"
        );
        assert_eq!(u_null_counts(3, 0), vec![1.0]);
        assert_eq!(smallest_exact_p(5, 5), 2.0 / 252.0);
        assert_eq!(smallest_exact_p(3, 3), 0.1);
        assert_eq!(smallest_exact_p(4, 0), 1.0);
    }

    /// Effect size and power: Hedges' g as numpy computes it by hand; the detectable difference at
    /// 5 vs 5 as power tables give it (d = 2.02 at alpha 0.05, power 0.8; the exact noncentral-t
    /// answer from scipy is 2.0244).
    #[test]
    fn effect_size_and_detectable_difference() {
        let g = hedges_g(&[2.1, 3.4, 1.9, 2.8, 3.0], &[1.0, 1.5, 0.7, 1.9, 1.2]).unwrap();
        assert!((g - 2.2644050233849216).abs() < 1e-9, "g = {g}");
        assert!(hedges_g(&[1.0, 1.0], &[1.0, 1.0]).is_none());
        let d = minimum_detectable_difference(5, 5, 1.0, 0.05, 0.8).unwrap();
        assert!((d - 2.0206281650809057).abs() < 1e-6, "d = {d}");
        assert!((d - 2.0244).abs() < 0.01);
        let d3 = minimum_detectable_difference(3, 3, 2.0, 0.05, 0.8).unwrap();
        assert!((d3 - 2.0 * 3.035252295614148).abs() < 1e-6, "d3 = {d3}");
        assert!(minimum_detectable_difference(1, 5, 1.0, 0.05, 0.8).is_none());
    }

    /// The percentile interval is reproducible from its seed and covers the true difference about
    /// as often as its level says (normal samples of 30; a percentile bootstrap undercovers a
    /// little at small n).
    #[test]
    fn bootstrap_interval_is_seeded_and_covers() {
        use rand_distr::{Distribution, Normal};
        let a = [2.0, 2.5, 3.1, 2.2, 2.9];
        let b = [1.0, 0.8, 1.4, 1.1, 0.6];
        let first = bootstrap_mean_difference(&a, &b, 0.95, 4000, 7).unwrap();
        assert_eq!(
            first,
            bootstrap_mean_difference(&a, &b, 0.95, 4000, 7).unwrap()
        );
        assert!((first.difference - 1.56).abs() < 1e-12);
        assert!(first.low > 0.0 && first.low < first.difference && first.difference < first.high);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let normal = Normal::new(0.0, 1.0).unwrap();
        let trials = 300;
        let covered = (0..trials)
            .filter(|&trial| {
                let a: Vec<f64> = (0..30).map(|_| normal.sample(&mut rng) + 0.5).collect();
                let b: Vec<f64> = (0..30).map(|_| normal.sample(&mut rng)).collect();
                let ci = bootstrap_mean_difference(&a, &b, 0.95, 1000, trial).unwrap();
                ci.low <= 0.5 && 0.5 <= ci.high
            })
            .count();
        let coverage = covered as f64 / trials as f64;
        assert!((0.89..=0.99).contains(&coverage), "coverage {coverage}");
        assert!(bootstrap_mean_difference(&[], &b, 0.95, 100, 0).is_none());
    }
}
