//! `hobble report DIR`: reward curves (Fig. 3/4), final trajectories (Fig. 5), seed-level method
//! comparisons (Welch, Mann-Whitney U, bootstrap interval, effect size, detectable difference),
//! the paper's form of Table II and `summary.md`, from the runs that `hobble experiment` wrote.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::plot::{plot_curves, plot_ground_panels, CurveSeries, PathSeries};
use crate::atomic_file;
use crate::experiment::reference::TROT_DIR;
use crate::experiment::stats::{
    bootstrap_mean_difference, hedges_g, mann_whitney_u, minimum_detectable_difference, pooled_std,
    smallest_exact_p, welch_t_test,
};
use crate::experiment::store::{read_metrics, MetricRow};
use crate::experiment::Method;
use crate::sim::TrajectoryPoint;

/// Test splits: the unseen damages.
const TEST_SPLITS: [&str; 2] = ["test_single", "test_pair"];
/// How the open-loop trot reference (`experiment::reference`) is named in the tables.
const TROT_LABEL: &str = "trot (reference)";
/// Table II compares the last this-many evaluated iterations.
const LAST_ITERATIONS: usize = 5;
/// The seed-level comparisons' bootstrap: resamples and the fixed seed that makes a redraw equal.
const BOOTSTRAP_RESAMPLES: usize = 10_000;
const BOOTSTRAP_SEED: u64 = 0x5eed;
/// The detectable difference is stated at this test level and power.
const ALPHA: f64 = 0.05;
const POWER: f64 = 0.8;

/// A quantity compared between methods with one sample per seed.
struct SeedMetric {
    name: &'static str,
    splits: &'static [&'static str],
    value: fn(&MetricRow) -> Option<f64>,
}

const SEED_METRICS: [SeedMetric; 3] = [
    SeedMetric {
        name: "unseen-damage reward",
        splits: &TEST_SPLITS,
        value: |r| Some(r.episode_reward),
    },
    SeedMetric {
        name: "unseen-damage distance before the first fall (m)",
        splits: &TEST_SPLITS,
        value: |r| Some(r.distance_x),
    },
    SeedMetric {
        name: "unseen-damage falls per minute",
        splits: &TEST_SPLITS,
        value: |r| r.falls_per_minute,
    },
];

struct Run {
    /// The method, or `None` for the open-loop trot reference.
    method: Option<Method>,
    /// The method's name, or `trot (reference)`.
    label: String,
    seed: u64,
    dir: PathBuf,
    rows: Vec<MetricRow>,
}

#[derive(Debug, Clone, Serialize)]
pub struct CurvePoint {
    pub method: String,
    pub split: String,
    pub iteration: usize,
    pub mean: f64,
    pub std: f64,
    pub seeds: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct TTestRow {
    pub method: String,
    pub proposed_mean: f64,
    pub other_mean: f64,
    pub t: f64,
    pub df: f64,
    pub p_value: f64,
    pub samples: (usize, usize),
}

/// Mean, standard deviation and count of one method's per-seed samples.
#[derive(Debug, Clone, Serialize)]
pub struct SampleSummary {
    pub mean: f64,
    pub std: f64,
    pub seeds: usize,
}

/// Proposed vs one method on one quantity, one sample per seed (its mean over the last
/// iterations and the test cases).
#[derive(Debug, Clone, Serialize)]
pub struct SeedComparison {
    pub metric: String,
    pub method: String,
    pub proposed: SampleSummary,
    pub other: SampleSummary,
    /// mean(proposed) - mean(other).
    pub difference: f64,
    /// 95% percentile bootstrap interval of the difference.
    pub ci95: Option<(f64, f64)>,
    pub hedges_g: Option<f64>,
    pub welch_p: Option<f64>,
    pub mann_whitney_p: Option<f64>,
    /// The rank test's p came from the exact null distribution (no ties).
    pub mann_whitney_exact: Option<bool>,
    /// The smallest true difference a two-sided t-test at 0.05 detects with 80% power at these
    /// sample sizes and the pooled spread.
    pub detectable_difference: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub curves: Vec<CurvePoint>,
    /// One sample per seed: the comparison to read.
    pub seed_comparisons: Vec<SeedComparison>,
    /// The paper's form of Table II: iterations x seeds as if independent (they are not).
    pub t_tests: Vec<TTestRow>,
    /// Runs left out because they have not reached the last iteration.
    pub unfinished: Vec<UnfinishedRun>,
    pub files: Vec<String>,
}

/// The iterations every run of the experiment in `dir` is meant to finish
/// (`experiment.resolved.toml`'s `run.iterations`); `None` without that file.
fn planned_iterations(dir: &Path) -> Result<Option<usize>> {
    let path = dir.join("experiment.resolved.toml");
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let value: toml::Value =
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let iterations = value
        .get("run")
        .and_then(|run| run.get("iterations"))
        .and_then(toml::Value::as_integer)
        .with_context(|| format!("{} has no integer run.iterations", path.display()))?;
    Ok(Some(usize::try_from(iterations).with_context(|| {
        format!("{}: run.iterations {iterations}", path.display())
    })?))
}

/// A run that has not reached the experiment's last iteration (still running, or cut short):
/// left out of every table and figure, and listed in summary.md.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnfinishedRun {
    pub label: String,
    pub seed: u64,
    /// The last iteration in its metrics.csv (`None`: no rows yet).
    pub last_iteration: Option<usize>,
    pub iterations: usize,
}

/// The runs under `dir`, and those left out because they have not finished.
fn discover(dir: &Path) -> Result<(Vec<Run>, Vec<UnfinishedRun>)> {
    let planned = planned_iterations(dir)?;
    let mut unfinished = Vec::new();
    let mut runs = Vec::new();
    let entries = Method::all()
        .into_iter()
        .map(|m| (Some(m), m.name(), m.to_string()))
        .chain([(None, TROT_DIR, TROT_LABEL.to_string())]);
    for (method, folder, label) in entries {
        let method_dir = dir.join(folder);
        let Ok(entries) = std::fs::read_dir(&method_dir) else {
            continue;
        };
        let mut seeds: Vec<(u64, PathBuf)> = entries
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().to_string();
                name.strip_prefix("seed-")
                    .and_then(|s| s.parse().ok())
                    .map(|seed| (seed, e.path()))
            })
            .collect();
        seeds.sort();
        for (seed, path) in seeds {
            let metrics = path.join("metrics.csv");
            if metrics.exists() {
                let rows = read_metrics(&metrics)?;
                let last_iteration = rows.iter().map(|r| r.iteration).max();
                if let Some(iterations) = planned {
                    if last_iteration.is_none_or(|last| last + 1 < iterations) {
                        unfinished.push(UnfinishedRun {
                            label: label.clone(),
                            seed,
                            last_iteration,
                            iterations,
                        });
                        continue;
                    }
                }
                runs.push(Run {
                    method,
                    label: label.clone(),
                    seed,
                    rows,
                    dir: path,
                });
            }
        }
    }
    if runs.iter().all(|r| r.method.is_none()) {
        bail!("no finished runs under {} (expected <method>/seed-<n>/metrics.csv from `hobble experiment`{})", dir.display(),
            if unfinished.is_empty() { String::new() } else { format!("; {} unfinished", unfinished.len()) });
    }
    Ok((runs, unfinished))
}

/// Mean episode reward per evaluated iteration of one run over the rows of the given splits.
fn per_iteration(rows: &[MetricRow], splits: &[&str]) -> BTreeMap<usize, f64> {
    per_iteration_of(rows, splits, |r| Some(r.episode_reward))
        .into_iter()
        .filter_map(|(i, v)| v.map(|v| (i, v)))
        .collect()
}

/// The mean of `value` per evaluated iteration over the rows of the given splits; `None` for an
/// iteration where a row lacks the value.
fn per_iteration_of(
    rows: &[MetricRow],
    splits: &[&str],
    value: impl Fn(&MetricRow) -> Option<f64>,
) -> BTreeMap<usize, Option<f64>> {
    let mut sums: BTreeMap<usize, Option<(f64, usize)>> = BTreeMap::new();
    for r in rows.iter().filter(|r| splits.contains(&r.split.as_str())) {
        let entry = sums.entry(r.iteration).or_insert(Some((0.0, 0)));
        *entry = match (*entry, value(r)) {
            (Some((sum, n)), Some(v)) => Some((sum + v, n + 1)),
            _ => None,
        };
    }
    sums.into_iter()
        .map(|(i, sum)| (i, sum.map(|(s, n)| s / n as f64)))
        .collect()
}

/// One run's sample for a seed-level comparison: the mean over its last `LAST_ITERATIONS`
/// evaluated iterations of the per-iteration mean over the metric's splits, counting only
/// iterations that evaluated the final iteration's cases (`run.eval_all_cases_last` evaluates
/// every case at the end and fewer before). `None` when an iteration lacks the value (runs made
/// before that metric existed).
fn seed_sample(rows: &[MetricRow], metric: &SeedMetric) -> Option<f64> {
    let in_splits = |r: &&MetricRow| metric.splits.contains(&r.split.as_str());
    let mut cases: BTreeMap<usize, BTreeSet<(&str, &str)>> = BTreeMap::new();
    for r in rows.iter().filter(in_splits) {
        cases
            .entry(r.iteration)
            .or_default()
            .insert((r.split.as_str(), r.damage.as_str()));
    }
    let final_cases = cases.values().next_back()?.clone();
    let per = per_iteration_of(rows, metric.splits, metric.value);
    let last: Vec<Option<f64>> = per
        .into_iter()
        .rev()
        .take_while(|(iteration, _)| cases.get(iteration) == Some(&final_cases))
        .take(LAST_ITERATIONS)
        .map(|(_, value)| value)
        .collect();
    if last.is_empty() {
        return None;
    }
    let known: Vec<f64> = last.iter().copied().collect::<Option<_>>()?;
    Some(known.iter().sum::<f64>() / known.len() as f64)
}

/// Proposed vs `other` on one quantity: every seed of either method one sample.
fn compare_seeds(metric: &str, method: &str, proposed: &[f64], other: &[f64]) -> SeedComparison {
    let summary = |x: &[f64]| {
        let (mean, std) = mean_std(x);
        SampleSummary {
            mean,
            std,
            seeds: x.len(),
        }
    };
    let (p, o) = (summary(proposed), summary(other));
    let rank = mann_whitney_u(proposed, other);
    SeedComparison {
        metric: metric.into(),
        method: method.to_string(),
        difference: p.mean - o.mean,
        ci95: bootstrap_mean_difference(proposed, other, 0.95, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED)
            .map(|ci| (ci.low, ci.high)),
        hedges_g: hedges_g(proposed, other),
        welch_p: welch_t_test(proposed, other).map(|t| t.p_value),
        mann_whitney_p: rank.as_ref().map(|r| r.p_value),
        mann_whitney_exact: rank.map(|r| r.exact),
        detectable_difference: pooled_std(proposed, other).and_then(|sd| {
            minimum_detectable_difference(proposed.len(), other.len(), sd, ALPHA, POWER)
        }),
        proposed: p,
        other: o,
    }
}

/// Every method against proposed on every seed metric that all their runs have.
fn seed_comparisons(runs: &[Run], methods: &[Method]) -> Vec<SeedComparison> {
    let mut rows = Vec::new();
    if !methods.contains(&Method::Proposed) {
        return rows;
    }
    let samples = |label: &str, metric: &SeedMetric| -> Option<Vec<f64>> {
        runs.iter()
            .filter(|r| r.label == label)
            .map(|r| seed_sample(&r.rows, metric))
            .collect()
    };
    for metric in &SEED_METRICS {
        let Some(proposed) = samples(Method::Proposed.name(), metric) else {
            continue;
        };
        let others = methods
            .iter()
            .filter(|m| **m != Method::Proposed)
            .map(|m| m.to_string())
            .chain([TROT_LABEL.to_string()]);
        for label in others {
            if let Some(other) = samples(&label, metric) {
                if !proposed.is_empty() && !other.is_empty() {
                    rows.push(compare_seeds(metric.name, &label, &proposed, &other));
                }
            }
        }
    }
    rows
}

fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

fn write_seed_comparisons(md: &mut String, rows: &[SeedComparison]) -> Result<()> {
    writeln!(md, "\n## Proposed vs each method, one sample per seed\n")?;
    writeln!(md, "A seed's sample is its mean over the last {LAST_ITERATIONS} evaluated iterations and the unseen damage cases. Difference = proposed - method, with a 95% percentile bootstrap interval ({BOOTSTRAP_RESAMPLES} resamples); g = Hedges' g; Welch = Welch's t-test; U = Mann-Whitney U (exact when there are no ties, else normal with tie correction), both two-sided; detectable = the smallest true difference a t-test at {ALPHA} finds with {:.0}% power at these seeds and the pooled spread.\n", POWER * 100.0)?;
    if rows.is_empty() {
        writeln!(md, "No comparison: proposed and at least one other method each need a seed with every metric.")?;
        return Ok(());
    }
    let smallest_rank_p = rows
        .iter()
        .filter(|r| r.mann_whitney_exact == Some(true))
        .map(|r| smallest_exact_p(r.proposed.seeds, r.other.seeds))
        .fold(f64::NAN, f64::min);
    if smallest_rank_p.is_finite() {
        writeln!(
            md,
            "With these seeds the smallest p the rank test can give is {smallest_rank_p:.4}.\n"
        )?;
    }
    writeln!(md, "| quantity | method | proposed (mean ± sd, seeds) | method (mean ± sd, seeds) | difference [95% CI] | g | Welch p | U p | detectable |")?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|")?;
    let opt = |v: Option<f64>, digits: usize| v.map_or("-".into(), |v| format!("{v:.digits$}"));
    for r in rows {
        let ci = r
            .ci95
            .map_or("-".into(), |(lo, hi)| format!("[{lo:.2}, {hi:.2}]"));
        writeln!(
            md,
            "| {} | {} | {:.2} ± {:.2} ({}) | {:.2} ± {:.2} ({}) | {:.2} {ci} | {} | {} | {}{} | {} |",
            r.metric,
            r.method,
            r.proposed.mean,
            r.proposed.std,
            r.proposed.seeds,
            r.other.mean,
            r.other.std,
            r.other.seeds,
            r.difference,
            opt(r.hedges_g, 2),
            opt(r.welch_p, 4),
            opt(r.mann_whitney_p, 4),
            if r.mann_whitney_exact == Some(false) { " (approx.)" } else { "" },
            opt(r.detectable_difference, 2),
        )?;
    }
    Ok(())
}

fn read_trajectory(path: &Path) -> Result<Vec<(f64, f64)>> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let points: Vec<TrajectoryPoint> = reader
        .deserialize()
        .collect::<Result<_, _>>()
        .with_context(|| format!("parsing {}", path.display()))?;
    let (x0, y0) = points.first().map(|p| (p.x, p.y)).unwrap_or_default();
    Ok(points.iter().map(|p| (p.x - x0, p.y - y0)).collect())
}

/// The experiment's resolved config without its `[experiment]` section (which methods and seeds
/// ran): what two folders must share for their runs to be compared.
fn recipe(dir: &Path) -> Result<toml::Value> {
    let path = dir.join("experiment.resolved.toml");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut value: toml::Value =
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if let Some(table) = value.as_table_mut() {
        table.remove("experiment");
    }
    Ok(value)
}

/// The runs under `dir`, then those of methods `dir` lacks from each folder in `include` (the
/// same recipe, e.g. a method run later into its own folder), in `Method::all()` order.
fn discover_with(dir: &Path, include: &[PathBuf]) -> Result<(Vec<Run>, Vec<UnfinishedRun>)> {
    if !include.is_empty() {
        let ours = recipe(dir)?;
        for other in include {
            if recipe(other)? != ours {
                bail!(
                    "{} and {} ran different recipes (their experiment.resolved.toml differ \
                     outside [experiment]); their runs cannot be compared",
                    dir.display(),
                    other.display()
                );
            }
        }
    }
    let (mut runs, mut unfinished) = discover(dir)?;
    for other in include {
        let present: Vec<Option<Method>> = runs.iter().map(|r| r.method).collect();
        let (more, more_unfinished) = discover(other)?;
        let new = |method: Option<Method>| method.is_some() && !present.contains(&method);
        runs.extend(more.into_iter().filter(|r| new(r.method)));
        unfinished.extend(more_unfinished.into_iter().filter(|u| {
            let method = u.label.parse::<Method>().ok();
            new(method)
        }));
    }
    let order = |method: Option<Method>| {
        method.map_or(usize::MAX, |m| {
            Method::all().iter().position(|&x| x == m).unwrap_or(0)
        })
    };
    runs.sort_by_key(|r| (order(r.method), r.seed));
    Ok((runs, unfinished))
}

pub fn write_report(dir: &Path) -> Result<Report> {
    write_report_including(dir, &[])
}

/// [`write_report`] with the runs of methods `dir` lacks taken from the folders in `include`.
pub fn write_report_including(dir: &Path, include: &[PathBuf]) -> Result<Report> {
    let (runs, unfinished) = discover_with(dir, include)?;
    let methods: Vec<Method> = {
        let mut m: Vec<Method> = runs.iter().filter_map(|r| r.method).collect();
        m.dedup();
        m
    };
    let mut files = Vec::new();
    let mut curves = Vec::new();

    // Reward curves: per method, mean +- std over seeds of the per-iteration mean reward.
    for (split_name, splits) in [("train", vec!["train"]), ("test", TEST_SPLITS.to_vec())] {
        let mut series = Vec::new();
        for &method in &methods {
            let per_seed: Vec<BTreeMap<usize, f64>> = runs
                .iter()
                .filter(|r| r.method == Some(method))
                .map(|r| per_iteration(&r.rows, &splits))
                .collect();
            let iterations: Vec<usize> = per_seed
                .first()
                .map(|m| m.keys().copied().collect())
                .unwrap_or_default();
            let mut s = CurveSeries {
                label: method.to_string(),
                x: Vec::new(),
                mean: Vec::new(),
                std: Vec::new(),
            };
            for it in iterations {
                let values: Vec<f64> = per_seed
                    .iter()
                    .filter_map(|m| m.get(&it).copied())
                    .collect();
                let (mean, std) = mean_std(&values);
                s.x.push(it as f64);
                s.mean.push(mean);
                s.std.push(std);
                curves.push(CurvePoint {
                    method: method.to_string(),
                    split: split_name.into(),
                    iteration: it,
                    mean,
                    std,
                    seeds: values.len(),
                });
            }
            series.push(s);
        }
        let name = format!("reward_curves_{split_name}.png");
        let title = if split_name == "train" {
            "Episode reward on training damages (mean +- std over seeds)"
        } else {
            "Episode reward on unseen damages (mean +- std over seeds)"
        };
        plot_curves(
            &dir.join(&name),
            title,
            "iteration",
            "episode reward (sum of x velocity)",
            &series,
        )?;
        files.push(name);
    }
    let mut csv = csv::Writer::from_writer(Vec::new());
    for c in &curves {
        csv.serialize(c)?;
    }
    atomic_file::write(&dir.join("curves.csv"), &csv.into_inner()?)?;
    files.push("curves.csv".into());

    // Fig. 5: the final model under a training damage, an unseen single and an unseen pair.
    for &method in &methods {
        let mut panels = Vec::new();
        for split in ["train", "test_single", "test_pair"] {
            let mut series = Vec::new();
            let mut damage_label = String::new();
            for run in runs.iter().filter(|r| r.method == Some(method)) {
                let Some(last) = run.rows.iter().map(|r| r.iteration).max() else {
                    continue;
                };
                // A damaged case where there is one (the healthy robot is also a training case).
                let cases: Vec<&MetricRow> = run
                    .rows
                    .iter()
                    .filter(|r| r.iteration == last && r.split == split)
                    .collect();
                let Some(row) = cases
                    .iter()
                    .find(|r| r.damage != "none")
                    .or(cases.first())
                    .copied()
                else {
                    continue;
                };
                let damage: crate::sim::Damage =
                    row.damage.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
                let file = run
                    .dir
                    .join("trajectories")
                    .join(format!("iter-{last:03}"))
                    .join(crate::experiment::trainer::trajectory_file_name(
                        split, &damage,
                    ));
                damage_label = row.damage.clone();
                series.push(PathSeries {
                    label: format!("seed {}", run.seed),
                    points: read_trajectory(&file)?,
                    emphasised: false,
                });
            }
            if !series.is_empty() {
                panels.push((format!("{split}: damage {damage_label}"), series));
            }
        }
        if !panels.is_empty() {
            let name = format!("trajectories_{}.png", method.name());
            plot_ground_panels(&dir.join(&name), &panels, (1500, 560))?;
            files.push(name);
        }
    }

    let seed_comparisons = seed_comparisons(&runs, &methods);

    // Table II in the paper's form: Welch t-test of the last five test rewards, every seed and
    // iteration counted as a sample. Iterations of one run are not independent (the same model
    // retrained on a growing data set), so its p-values are too small; kept to compare with the
    // paper, labelled as such.
    let last_test = |method: Method| -> Vec<f64> {
        runs.iter()
            .filter(|r| r.method == Some(method))
            .flat_map(|r| {
                let per = per_iteration(&r.rows, &TEST_SPLITS);
                let n = per.len();
                per.into_values()
                    .skip(n.saturating_sub(LAST_ITERATIONS))
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let mut t_tests = Vec::new();
    if methods.contains(&Method::Proposed) {
        let proposed = last_test(Method::Proposed);
        for &method in methods.iter().filter(|m| **m != Method::Proposed) {
            let other = last_test(method);
            if let Some(test) = welch_t_test(&proposed, &other) {
                t_tests.push(TTestRow {
                    method: method.to_string(),
                    proposed_mean: test.mean_a,
                    other_mean: test.mean_b,
                    t: test.t,
                    df: test.df,
                    p_value: test.p_value,
                    samples: (proposed.len(), other.len()),
                });
            }
        }
    }

    // summary.md
    let mut md = String::new();
    writeln!(md, "# Experiment summary\n")?;
    writeln!(
        md,
        "Runs: {} ({} methods). Regenerate with `hobble report {}{}`.\n",
        runs.iter().filter(|r| r.method.is_some()).count(),
        methods.len(),
        dir.display(),
        include
            .iter()
            .map(|d| format!(" --include {}", d.display()))
            .collect::<String>()
    )?;
    for other in include {
        let taken: Vec<String> = methods
            .iter()
            .filter(|m| {
                runs.iter()
                    .any(|r| r.method == Some(**m) && r.dir.starts_with(other))
            })
            .map(|m| m.to_string())
            .collect();
        writeln!(
            md,
            "Runs of {} are those of {} (the same recipe).\n",
            taken.join(", "),
            other.display()
        )?;
    }
    if !unfinished.is_empty() {
        let list: Vec<String> = unfinished
            .iter()
            .map(|u| match u.last_iteration {
                Some(last) => format!(
                    "{} seed {} (iteration {} of 0-{})",
                    u.label,
                    u.seed,
                    last,
                    u.iterations - 1
                ),
                None => format!("{} seed {} (no iteration yet)", u.label, u.seed),
            })
            .collect();
        writeln!(
            md,
            "**Unfinished, left out of every table and figure:** {}.\n",
            list.join(", ")
        )?;
    }
    writeln!(md, "## Walking with the final model (mean over seeds)\n")?;
    writeln!(md, "Distance is along +x before the first fall; falls per minute count the resets of the whole episode (runs made before these metrics show `-`).\n")?;
    writeln!(md, "| method | damage split | damage | distance before 1st fall m | falls/min | first fall s (runs that fell) | lateral drift m | fell (runs) |")?;
    writeln!(md, "|---|---|---|---|---|---|---|---|")?;
    let mut ratios = Vec::new();
    let labels = methods.iter().map(|m| m.to_string()).chain(
        runs.iter()
            .any(|r| r.method.is_none())
            .then(|| TROT_LABEL.to_string()),
    );
    for method in labels {
        let mut by_case: BTreeMap<(String, String), Vec<&MetricRow>> = BTreeMap::new();
        for run in runs.iter().filter(|r| r.label == method) {
            let Some(last) = run.rows.iter().map(|r| r.iteration).max() else {
                continue;
            };
            for row in run.rows.iter().filter(|r| r.iteration == last) {
                by_case
                    .entry((row.split.clone(), row.damage.clone()))
                    .or_default()
                    .push(row);
            }
        }
        let mut split_distance: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        for ((split, damage), rows) in &by_case {
            let d = rows.iter().map(|r| r.distance_x).sum::<f64>() / rows.len() as f64;
            let y = rows.iter().map(|r| r.lateral_drift).sum::<f64>() / rows.len() as f64;
            let fell = rows.iter().filter(|r| r.fell).count();
            let mean_of = |values: Vec<Option<f64>>| -> String {
                let known: Vec<f64> = values.into_iter().flatten().collect();
                if known.is_empty() {
                    "-".into()
                } else {
                    format!("{:.1}", known.iter().sum::<f64>() / known.len() as f64)
                }
            };
            let falls = mean_of(rows.iter().map(|r| r.falls_per_minute).collect());
            let first_fall = mean_of(rows.iter().map(|r| r.time_to_first_fall_s).collect());
            writeln!(md, "| {method} | {split} | {damage} | {d:.2} | {falls} | {first_fall} | {y:.2} | {fell}/{} |", rows.len())?;
            split_distance
                .entry(if split == "train" {
                    "train".into()
                } else {
                    "unseen".into()
                })
                .or_default()
                .push(d);
        }
        let avg = |k: &str| {
            split_distance
                .get(k)
                .map(|v| v.iter().sum::<f64>() / v.len() as f64)
        };
        if let (Some(train), Some(unseen)) = (avg("train"), avg("unseen")) {
            ratios.push((method, train, unseen));
        }
    }
    writeln!(md, "\n## Unseen vs training damages (the paper: 87.5%)\n")?;
    writeln!(md, "| method | mean distance, training damages (m) | mean distance, unseen damages (m) | unseen / training |")?;
    writeln!(md, "|---|---|---|---|")?;
    for (method, train, unseen) in &ratios {
        let ratio = if train.abs() > 1e-9 {
            format!("{:.1}%", 100.0 * unseen / train)
        } else {
            "n/a".into()
        };
        writeln!(md, "| {method} | {train:.2} | {unseen:.2} | {ratio} |")?;
    }
    write_seed_comparisons(&mut md, &seed_comparisons)?;
    writeln!(md, "\n## Table II in the paper's form: Welch t-test of the last {LAST_ITERATIONS} test rewards, every seed and iteration a sample\n")?;
    writeln!(md, "Iterations of one training run are not independent samples, so these p-values are too small; read the seed-level table above.\n")?;
    writeln!(
        md,
        "| method | proposed mean | method mean | t | df | p (two-sided) | samples |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|")?;
    for t in &t_tests {
        writeln!(
            md,
            "| {} | {:.2} | {:.2} | {:.3} | {:.1} | {:.4} | {} vs {} |",
            t.method, t.proposed_mean, t.other_mean, t.t, t.df, t.p_value, t.samples.0, t.samples.1
        )?;
    }
    writeln!(md, "\n## Figures\n")?;
    for f in files.iter().filter(|f| f.ends_with(".png")) {
        writeln!(md, "![{f}]({f})")?;
    }
    atomic_file::write(&dir.join("summary.md"), md.as_bytes())?;
    files.push("summary.md".into());
    let report = Report {
        curves,
        seed_comparisons,
        t_tests,
        unfinished,
        files,
    };
    atomic_file::write(
        &dir.join("report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(iteration: usize, split: &str, reward: f64, falls: Option<f64>) -> MetricRow {
        MetricRow {
            iteration,
            split: split.into(),
            damage: "0:dead".into(),
            seed: 0,
            episode_reward: reward,
            distance_x: reward / 10.0,
            lateral_drift: 0.0,
            fell: false,
            model_validation_nll: None,
            falls: None,
            falls_per_minute: falls,
            time_to_first_fall_s: None,
            distance_before_first_fall_m: None,
            mean_speed_m_s: None,
            heading_drift_deg: None,
            wall_seconds: 0.0,
        }
    }

    /// A seed's sample averages the test cases of each of its last five iterations, ignores the
    /// training split and older iterations, and is absent when a row lacks the value.
    #[test]
    fn a_seed_sample_is_the_mean_of_its_last_iterations_over_the_test_cases() {
        let mut rows = Vec::new();
        for iteration in 0..8 {
            let base = iteration as f64;
            rows.push(row(iteration, "train", 1000.0, Some(0.0)));
            rows.push(row(iteration, "test_single", base, Some(1.0)));
            rows.push(row(iteration, "test_pair", base + 2.0, Some(3.0)));
        }
        // Iterations 3..=7: per-iteration means 4, 5, 6, 7, 8.
        assert_eq!(seed_sample(&rows, &SEED_METRICS[0]), Some(6.0));
        assert_eq!(seed_sample(&rows, &SEED_METRICS[1]), Some(0.6));
        assert_eq!(seed_sample(&rows, &SEED_METRICS[2]), Some(2.0));
        // Earlier iterations that evaluated other cases do not count: here only 6 and 7 have the
        // final iteration's two cases.
        let mut fewer: Vec<MetricRow> = rows
            .iter()
            .filter(|r| r.iteration >= 6 || r.split != "test_pair")
            .cloned()
            .collect();
        assert_eq!(seed_sample(&fewer, &SEED_METRICS[0]), Some(7.5));
        fewer.retain(|r| r.iteration != 7);
        assert_eq!(seed_sample(&fewer, &SEED_METRICS[0]), Some(7.0));
        rows.push(row(7, "test_pair", 0.0, None));
        assert_eq!(seed_sample(&rows, &SEED_METRICS[2]), None);
        assert_eq!(seed_sample(&[], &SEED_METRICS[0]), None);
    }
}
