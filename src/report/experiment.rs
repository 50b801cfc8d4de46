//! `hobble report DIR`: reward curves (Fig. 3/4), final trajectories (Fig. 5), Welch t-tests of the
//! last five test rewards (Table II) and `summary.md`, from the runs that `hobble experiment` wrote.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::plot::{plot_curves, plot_ground_panels, CurveSeries, PathSeries};
use crate::atomic_file;
use crate::experiment::stats::welch_t_test;
use crate::experiment::store::{read_metrics, MetricRow};
use crate::experiment::Method;
use crate::sim::TrajectoryPoint;

/// Test splits: the unseen damages.
const TEST_SPLITS: [&str; 2] = ["test_single", "test_pair"];
/// Table II compares the last this-many evaluated iterations.
const LAST_ITERATIONS: usize = 5;

struct Run {
    method: Method,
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

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub curves: Vec<CurvePoint>,
    pub t_tests: Vec<TTestRow>,
    pub files: Vec<String>,
}

fn discover(dir: &Path) -> Result<Vec<Run>> {
    let mut runs = Vec::new();
    for method in Method::all() {
        let method_dir = dir.join(method.name());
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
                runs.push(Run {
                    method,
                    seed,
                    rows: read_metrics(&metrics)?,
                    dir: path,
                });
            }
        }
    }
    if runs.is_empty() {
        bail!("no runs found under {} (expected <method>/seed-<n>/metrics.csv from `hobble experiment`)", dir.display());
    }
    Ok(runs)
}

/// Mean episode reward per evaluated iteration of one run over the rows of the given splits.
fn per_iteration(rows: &[MetricRow], splits: &[&str]) -> BTreeMap<usize, f64> {
    let mut sums: BTreeMap<usize, (f64, usize)> = BTreeMap::new();
    for r in rows.iter().filter(|r| splits.contains(&r.split.as_str())) {
        let e = sums.entry(r.iteration).or_default();
        e.0 += r.episode_reward;
        e.1 += 1;
    }
    sums.into_iter()
        .map(|(i, (s, n))| (i, s / n as f64))
        .collect()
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

pub fn write_report(dir: &Path) -> Result<Report> {
    let runs = discover(dir)?;
    let methods: Vec<Method> = {
        let mut m: Vec<Method> = runs.iter().map(|r| r.method).collect();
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
                .filter(|r| r.method == method)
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
            for run in runs.iter().filter(|r| r.method == method) {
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

    // Table II: Welch t-test of the last five test rewards (per seed and iteration), proposed vs each.
    let last_test = |method: Method| -> Vec<f64> {
        runs.iter()
            .filter(|r| r.method == method)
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
        "Runs: {} ({} methods). Regenerate with `hobble report {}`.\n",
        runs.len(),
        methods.len(),
        dir.display()
    )?;
    writeln!(md, "## Walking with the final model (mean over seeds)\n")?;
    writeln!(md, "Distance is along +x before the first fall; falls per minute count the resets of the whole episode (runs made before these metrics show `-`).\n")?;
    writeln!(md, "| method | damage split | damage | distance before 1st fall m | falls/min | first fall s (runs that fell) | lateral drift m | fell (runs) |")?;
    writeln!(md, "|---|---|---|---|---|---|---|---|")?;
    let mut ratios = Vec::new();
    for &method in &methods {
        let mut by_case: BTreeMap<(String, String), Vec<&MetricRow>> = BTreeMap::new();
        for run in runs.iter().filter(|r| r.method == method) {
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
    writeln!(md, "\n## Welch t-test, last {LAST_ITERATIONS} test rewards (per seed and iteration), proposed vs each (Table II)\n")?;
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
        t_tests,
        files,
    };
    atomic_file::write(
        &dir.join("report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    Ok(report)
}
