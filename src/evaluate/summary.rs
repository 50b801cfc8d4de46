//! What `hobble evaluate` writes: `episodes.csv` (one row per episode), `summary.json` (the spec,
//! per-case statistics over seeds, every episode) and `paths.png`; and the table it prints.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use super::metrics::WalkMetrics;
use super::runner::{EpisodeRecord, EvaluateSpec, PhysicsPoint};
use crate::atomic_file;
use crate::report::plot::{plot_ground_panels, PathSeries};
use crate::sim::TrajectoryPoint;

/// Mean, standard deviation (n - 1), min and max of one metric over seeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    pub mean: f64,
    pub sd: f64,
    pub min: f64,
    pub max: f64,
}

impl Spread {
    pub fn of(values: &[f64]) -> Self {
        let n = values.len().max(1) as f64;
        let mean = values.iter().sum::<f64>() / n;
        let sd = if values.len() > 1 {
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        let min = values.iter().copied().fold(f64::INFINITY, f64::min);
        let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Self { mean, sd, min, max }
    }
}

/// One controller on one damage case, over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaseSummary {
    pub controller: String,
    pub damage: String,
    pub split: String,
    pub episodes: usize,
    /// Episodes in which the robot never fell.
    pub episodes_without_fall: usize,
    pub falls_per_minute: Spread,
    /// Censored at the episode length for episodes without a fall.
    pub time_to_first_fall_s: Spread,
    pub distance_before_first_fall_m: Spread,
    pub distance_total_m: Spread,
    pub mean_speed_m_s: Spread,
    pub heading_drift_deg: Spread,
    pub abs_heading_drift_deg_per_min: Spread,
    pub lateral_drift_m: Spread,
    pub clamped_actions: Spread,
    /// With `fault_after_s`: the walk from the fault on, over the same seeds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub after_fault: Option<AfterFaultSummary>,
}

/// One case's walk after a mid-episode fault, over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AfterFaultSummary {
    /// Time from the fault to the episode's end, s.
    pub seconds: Spread,
    /// Episodes that did not fall after the fault.
    pub episodes_without_fall: usize,
    pub falls_per_minute: Spread,
    pub distance_before_first_fall_m: Spread,
    pub mean_speed_m_s: Spread,
    pub abs_heading_drift_deg_per_min: Spread,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvaluationSummary {
    pub spec: EvaluateSpec,
    pub model: Option<String>,
    pub cases: Vec<CaseSummary>,
    pub episodes: Vec<EpisodeRecord>,
}

pub fn summarise(records: &[EpisodeRecord]) -> Vec<CaseSummary> {
    // Grouped by (controller, damage), in the order the records came.
    let mut groups: Vec<((&str, &str), Vec<&EpisodeRecord>)> = Vec::new();
    for record in records {
        let key = (record.controller.as_str(), record.damage.as_str());
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, episodes)) => episodes.push(record),
            None => groups.push((key, vec![record])),
        }
    }
    groups
        .into_iter()
        .map(|(_, episodes)| {
            let spread = |f: &dyn Fn(&EpisodeRecord) -> f64| {
                Spread::of(&episodes.iter().map(|e| f(e)).collect::<Vec<_>>())
            };
            let first = episodes[0];
            CaseSummary {
                controller: first.controller.clone(),
                damage: first.damage.clone(),
                split: first.split.clone(),
                episodes: episodes.len(),
                episodes_without_fall: episodes.iter().filter(|e| e.metrics.falls == 0).count(),
                falls_per_minute: spread(&|e| e.metrics.falls_per_minute),
                time_to_first_fall_s: spread(&|e| {
                    e.metrics.time_to_first_fall_s.unwrap_or(e.metrics.seconds)
                }),
                distance_before_first_fall_m: spread(&|e| e.metrics.distance_before_first_fall_m),
                distance_total_m: spread(&|e| e.metrics.distance_total_m),
                mean_speed_m_s: spread(&|e| e.metrics.mean_speed_m_s),
                heading_drift_deg: spread(&|e| e.metrics.heading_drift_deg),
                abs_heading_drift_deg_per_min: spread(&|e| e.metrics.heading_drift_deg_per_min),
                lateral_drift_m: spread(&|e| e.metrics.lateral_drift_m),
                clamped_actions: spread(&|e| e.metrics.clamped_actions as f64),
                after_fault: after_fault_summary(&episodes),
            }
        })
        .collect()
}

/// The after-fault figures of a case whose every episode has them.
fn after_fault_summary(episodes: &[&EpisodeRecord]) -> Option<AfterFaultSummary> {
    let after: Vec<_> = episodes
        .iter()
        .map(|e| e.after_fault.as_ref())
        .collect::<Option<_>>()?;
    let spread = |f: &dyn Fn(&WalkMetrics) -> f64| {
        Spread::of(&after.iter().map(|m| f(m)).collect::<Vec<_>>())
    };
    Some(AfterFaultSummary {
        seconds: spread(&|m| m.seconds),
        episodes_without_fall: after.iter().filter(|m| m.falls == 0).count(),
        falls_per_minute: spread(&|m| m.falls_per_minute),
        distance_before_first_fall_m: spread(&|m| m.distance_before_first_fall_m),
        mean_speed_m_s: spread(&|m| m.mean_speed_m_s),
        abs_heading_drift_deg_per_min: spread(&|m| m.heading_drift_deg_per_min),
    })
}

/// A Markdown table: one row per controller and case, mean ± sd over seeds (min-max for falls).
pub fn table(cases: &[CaseSummary]) -> String {
    let mut out = String::from(
        "| controller | damage | split | no-fall eps | falls/min | first fall s | dist. before 1st fall m | speed m/s | heading drift ° | |drift| °/min | lateral m |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let pm = |s: &Spread, digits: usize| format!("{:.*} ± {:.*}", digits, s.mean, digits, s.sd);
    // Falls per minute: the mean and the range over seeds.
    let falls = |s: &Spread| format!("{:.1} ({:.1}-{:.1})", s.mean, s.min, s.max);
    for c in cases {
        out.push_str(&format!(
            "| {} | {} | {} | {}/{} | {} | {} | {} | {} | {} | {} | {} |\n",
            c.controller,
            c.damage,
            c.split,
            c.episodes_without_fall,
            c.episodes,
            falls(&c.falls_per_minute),
            pm(&c.time_to_first_fall_s, 1),
            pm(&c.distance_before_first_fall_m, 2),
            pm(&c.mean_speed_m_s, 3),
            pm(&c.heading_drift_deg, 1),
            pm(&c.abs_heading_drift_deg_per_min, 1),
            pm(&c.lateral_drift_m, 2),
        ));
    }
    let faulted: Vec<_> = cases
        .iter()
        .filter_map(|c| c.after_fault.as_ref().map(|a| (c, a)))
        .collect();
    if !faulted.is_empty() {
        out.push_str(
            "\nFrom the fault on (the whole-episode figures above include the walk before it):\n\n| controller | damage | split | s after the fault | no-fall eps | falls/min | dist. before 1st fall m | speed m/s | |drift| °/min |\n|---|---|---|---|---|---|---|---|---|\n",
        );
        for (c, a) in faulted {
            out.push_str(&format!(
                "| {} | {} | {} | {} | {}/{} | {} | {} | {} | {} |\n",
                c.controller,
                c.damage,
                c.split,
                pm(&a.seconds, 1),
                a.episodes_without_fall,
                c.episodes,
                falls(&a.falls_per_minute),
                pm(&a.distance_before_first_fall_m, 2),
                pm(&a.mean_speed_m_s, 3),
                pm(&a.abs_heading_drift_deg_per_min, 1),
            ));
        }
    }
    out
}

/// Writes episodes.csv, summary.json, table.md, paths.csv and paths.png into `dir`.
pub fn write(dir: &Path, summary: &EvaluationSummary) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    write_paths(&dir.join("paths.csv"), summary)?;
    if summary.episodes.iter().any(|e| !e.physics.is_empty()) {
        write_physics(&dir.join("physics.csv"), summary)?;
    }
    let mut csv = csv::Writer::from_writer(Vec::new());
    for record in &summary.episodes {
        let m = &record.metrics;
        let after = record.after_fault.as_ref();
        csv.serialize(EpisodeRow {
            controller: &record.controller,
            damage: &record.damage,
            split: &record.split,
            seed: record.seed,
            seconds: m.seconds,
            falls: m.falls,
            falls_per_minute: m.falls_per_minute,
            time_to_first_fall_s: m.time_to_first_fall_s,
            distance_before_first_fall_m: m.distance_before_first_fall_m,
            distance_total_m: m.distance_total_m,
            mean_speed_m_s: m.mean_speed_m_s,
            heading_drift_deg: m.heading_drift_deg,
            heading_drift_deg_per_min: m.heading_drift_deg_per_min,
            lateral_drift_m: m.lateral_drift_m,
            clamped_actions: m.clamped_actions,
            failed_plans: record.failed_plans,
            wall_seconds: record.wall_seconds,
            fault_at_s: record.fault_at_s,
            after_fault_falls: after.map(|a| a.falls),
            after_fault_time_to_first_fall_s: after.and_then(|a| a.time_to_first_fall_s),
            after_fault_distance_before_first_fall_m: after.map(|a| a.distance_before_first_fall_m),
            after_fault_mean_speed_m_s: after.map(|a| a.mean_speed_m_s),
            after_fault_heading_drift_deg_per_min: after.map(|a| a.heading_drift_deg_per_min),
        })?;
    }
    atomic_file::write(&dir.join("episodes.csv"), &csv.into_inner()?)?;
    atomic_file::write(
        &dir.join("summary.json"),
        serde_json::to_string_pretty(summary)?.as_bytes(),
    )?;
    atomic_file::write(&dir.join("table.md"), table(&summary.cases).as_bytes())?;
    plot_paths(&dir.join("paths.png"), summary)?;
    Ok(())
}

/// Whether `dir` holds an evaluation (its summary.json is one).
pub fn is_evaluation(dir: &Path) -> bool {
    dir.join("episodes.csv").is_file() && read_summary(dir).is_ok()
}

fn read_summary(dir: &Path) -> Result<EvaluationSummary> {
    let path = dir.join("summary.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not an evaluation summary", path.display()))
}

/// `hobble report DIR` on an evaluation: the statistics and table.md again from summary.json's
/// episodes, and paths.png from paths.csv (folders written before paths.csv keep their PNG).
/// Returns the files written.
pub fn redraw(dir: &Path) -> Result<Vec<String>> {
    let mut summary = read_summary(dir)?;
    summary.cases = summarise(&summary.episodes);
    let mut written = vec!["summary.json".to_string(), "table.md".to_string()];
    atomic_file::write(
        &dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    atomic_file::write(&dir.join("table.md"), table(&summary.cases).as_bytes())?;
    let paths = dir.join("paths.csv");
    if paths.is_file() {
        let mut reader = csv::Reader::from_path(&paths)
            .with_context(|| format!("reading {}", paths.display()))?;
        for row in reader.deserialize::<PathRow>() {
            let row = row.with_context(|| format!("parsing {}", paths.display()))?;
            if let Some(record) = summary.episodes.iter_mut().find(|e| {
                e.controller == row.controller && e.damage == row.damage && e.seed == row.seed
            }) {
                record.path.push(TrajectoryPoint {
                    t: row.t,
                    x: row.x,
                    y: row.y,
                    z: row.z,
                    reward: 0.0,
                });
            }
        }
        plot_paths(&dir.join("paths.png"), &summary)?;
        written.push("paths.png".into());
    }
    Ok(written)
}

#[derive(Serialize, Deserialize)]
struct PathRow {
    controller: String,
    damage: String,
    seed: u64,
    t: f64,
    x: f64,
    y: f64,
    z: f64,
}

/// `full_state`: every episode's physics state at every control step, one row each:
/// controller, damage, seed, t, then `qpos0..` and `qvel0..` (MuJoCo's order), then `health0..7`
/// (the damage in effect, motor order).
fn write_physics(path: &Path, summary: &EvaluationSummary) -> Result<()> {
    let episodes: Vec<PhysicsEpisode> = summary
        .episodes
        .iter()
        .map(|r| PhysicsEpisode {
            controller: &r.controller,
            damage: &r.damage,
            seed: r.seed,
            points: &r.physics,
        })
        .collect();
    if let Some(bytes) = physics_csv(&episodes)? {
        atomic_file::write(path, &bytes)?;
    }
    Ok(())
}

/// One episode's physics for [`physics_csv`].
pub struct PhysicsEpisode<'a> {
    pub controller: &'a str,
    pub damage: &'a str,
    pub seed: u64,
    pub points: &'a [PhysicsPoint],
}

/// physics.csv's bytes (`hobble render --physics` reads them); `None` without any point.
pub fn physics_csv(episodes: &[PhysicsEpisode]) -> Result<Option<Vec<u8>>> {
    let Some(first) = episodes.iter().find_map(|e| e.points.first()) else {
        return Ok(None);
    };
    let mut csv = csv::Writer::from_writer(Vec::new());
    let mut header: Vec<String> = ["controller", "damage", "seed", "t"]
        .map(String::from)
        .to_vec();
    header.extend((0..first.qpos.len()).map(|i| format!("qpos{i}")));
    header.extend((0..first.qvel.len()).map(|i| format!("qvel{i}")));
    header.extend((0..first.health.len()).map(|i| format!("health{i}")));
    csv.write_record(&header)?;
    for episode in episodes {
        for p in episode.points {
            let mut row = vec![
                episode.controller.to_string(),
                episode.damage.to_string(),
                episode.seed.to_string(),
                p.t.to_string(),
            ];
            row.extend(
                p.qpos
                    .iter()
                    .chain(&p.qvel)
                    .chain(&p.health)
                    .map(|v| v.to_string()),
            );
            csv.write_record(&row)?;
        }
    }
    Ok(Some(csv.into_inner()?))
}

/// The first seed's paths until the first fall, every 5th control step (0.2 s), for paths.png.
fn write_paths(path: &Path, summary: &EvaluationSummary) -> Result<()> {
    let mut csv = csv::Writer::from_writer(Vec::new());
    let first_seed = summary.spec.seeds.first().copied();
    for record in summary
        .episodes
        .iter()
        .filter(|r| Some(r.seed) == first_seed)
    {
        let last = record.path.len().saturating_sub(1);
        for (_, p) in record
            .path
            .iter()
            .enumerate()
            .filter(|(i, _)| i % 5 == 0 || *i == last)
        {
            csv.serialize(PathRow {
                controller: record.controller.clone(),
                damage: record.damage.clone(),
                seed: record.seed,
                t: p.t,
                x: p.x,
                y: p.y,
                z: p.z,
            })?;
        }
    }
    atomic_file::write(path, &csv.into_inner()?)
}

#[derive(Serialize)]
struct EpisodeRow<'a> {
    controller: &'a str,
    damage: &'a str,
    split: &'a str,
    seed: u64,
    seconds: f64,
    falls: u32,
    falls_per_minute: f64,
    time_to_first_fall_s: Option<f64>,
    distance_before_first_fall_m: f64,
    distance_total_m: f64,
    mean_speed_m_s: f64,
    heading_drift_deg: f64,
    heading_drift_deg_per_min: f64,
    lateral_drift_m: f64,
    clamped_actions: u64,
    failed_plans: u64,
    wall_seconds: f64,
    // Empty without `fault_after_s`; the after-fault times count from the fault.
    fault_at_s: Option<f64>,
    after_fault_falls: Option<u32>,
    after_fault_time_to_first_fall_s: Option<f64>,
    after_fault_distance_before_first_fall_m: Option<f64>,
    after_fault_mean_speed_m_s: Option<f64>,
    after_fault_heading_drift_deg_per_min: Option<f64>,
}

/// One panel per controller: each case's path up to its first fall, for the first seed.
fn plot_paths(path: &Path, summary: &EvaluationSummary) -> Result<()> {
    let Some(&seed) = summary.spec.seeds.first() else {
        return Ok(());
    };
    let mut panels: Vec<(String, Vec<PathSeries>)> = Vec::new();
    for record in summary.episodes.iter().filter(|r| r.seed == seed) {
        let title = format!("{} (seed {seed}, until the first fall)", record.controller);
        let panel = match panels.iter_mut().position(|(t, _)| *t == title) {
            Some(i) => &mut panels[i].1,
            None => {
                panels.push((title, Vec::new()));
                &mut panels.last_mut().expect("just pushed").1
            }
        };
        let fell = record
            .metrics
            .time_to_first_fall_s
            .map_or(String::new(), |t| format!(", fell at {t:.1} s"));
        panel.push(PathSeries {
            label: format!("{}{fell}", record.damage),
            points: record.path.iter().map(|p| (p.x, p.y)).collect(),
            emphasised: record.damage == "none",
        });
    }
    let width = 700 * panels.len().max(1) as u32;
    plot_ground_panels(path, &panels, (width, 700))
        .with_context(|| format!("drawing {}", path.display()))
}
