//! Quality per compute of planner configurations (`hobble plan-quality`): how good a plan each
//! configuration finds from the same states, against the model rows it spends.
//!
//! The states are those the evaluation's own controller meets walking each damage case (the
//! first seed; every `stride`-th control step). From each, every configuration plans once from
//! a cold start (no warm start, no kept elites: the search alone), and the sequence it would
//! execute is scored by the model with fresh particles ([`expected_return`]): the return the
//! model expects of that plan, free of the search's own noise (the planner's best score is a
//! maximum over noisy evaluations, and iCEM executes exactly that maximum). Configurations are
//! presets at several multiples of their candidate counts, so that a table reads both "at equal
//! rows, which plans better" and "how many rows each needs for a given return".

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::runner::{load_model, run_episode, splitmix, ControllerKind, EvaluateSpec};
use crate::plan::{expected_return, DamageSource, MpcPolicy, PlannerConfig};
use crate::report::plot::{plot_curves, CurveSeries};
use crate::sim::{Observation, Policy, RobotEnv, StateSet};

/// What to compare, and from how many states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityOptions {
    /// Planner presets compared (`PlannerConfig::PRESETS`), each with the evaluation's
    /// `planner` overrides applied.
    pub presets: Vec<String>,
    /// Multiples of each preset's candidate count (model rows scale with it).
    pub scales: Vec<f64>,
    /// States per damage case.
    pub states: usize,
    /// Control steps between two states.
    pub stride: usize,
    /// Fresh particles scoring each plan.
    pub audit_particles: usize,
}

impl Default for QualityOptions {
    fn default() -> Self {
        Self {
            // Like for like: iCEM's preset is `walking-sampled` planned by iCEM.
            presets: vec!["walking-sampled".into(), "walking-icem".into()],
            scales: vec![0.25, 0.5, 1.0, 2.0],
            states: 40,
            stride: 5,
            audit_particles: 100,
        }
    }
}

/// One configuration's plan from one state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityRecord {
    pub damage: String,
    /// Index of the state within its case, and its time in the source episode, s.
    pub state: usize,
    pub t: f64,
    pub preset: String,
    pub scale: f64,
    pub candidates: usize,
    pub iterations: usize,
    pub rows_per_plan: usize,
    /// The model's expected return of the executed sequence (fresh particles).
    pub expected_return: f32,
    /// The planner's own best candidate score (biased upwards: a maximum over noisy scores).
    pub planner_best: f32,
    pub plan_ms: f64,
}

/// Mean and spread over states of one (preset, scale, damage); damage "all" pools the cases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualitySummary {
    pub preset: String,
    pub scale: f64,
    pub damage: String,
    pub rows_per_plan: usize,
    pub states: usize,
    pub expected_return_mean: f64,
    pub expected_return_sd: f64,
    /// Standard error of the mean over states.
    pub expected_return_se: f64,
    pub planner_best_mean: f64,
    pub plan_ms_median: f64,
}

/// The preset `name` with the spec's overrides, candidates times `scale` (at least 2), a cold
/// start and the given seed.
fn configuration(spec: &EvaluateSpec, name: &str, scale: f64, seed: u64) -> Result<PlannerConfig> {
    let mut config = PlannerConfig::resolve(Some(name), spec.planner.as_ref())
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("preset `{name}`"))?;
    if !(scale.is_finite() && scale > 0.0) {
        bail!("scale {scale}: must be positive");
    }
    config.candidates = ((config.candidates as f64 * scale).round() as usize).max(2);
    config.warm_start = false;
    config.seed = seed;
    Ok(config)
}

/// Passes control to the evaluation's controller and keeps every `stride`-th observation (with
/// the gait phase it was planned at), up to `limit`.
struct Recorder<'a> {
    inner: &'a mut dyn Policy,
    stride: u64,
    limit: usize,
    taken: Vec<(f64, Observation, u64)>,
    steps: u64,
    dt: f64,
}

impl Policy for Recorder<'_> {
    fn act(&mut self, observation: &Observation, step: u64) -> Vec<f64> {
        if self.steps.is_multiple_of(self.stride) && self.taken.len() < self.limit {
            self.taken
                .push((self.steps as f64 * self.dt, observation.clone(), step));
        }
        self.steps += 1;
        self.inner.act(observation, step)
    }

    fn reset(&mut self, seed: u64) {
        self.inner.reset(seed);
    }
}

/// Every configuration from every state of every case of `spec`.
pub fn run(
    spec: &EvaluateSpec,
    options: &QualityOptions,
    on_case: &mut dyn FnMut(&str, &[QualityRecord]),
) -> Result<Vec<QualityRecord>> {
    if spec.controller != ControllerKind::Mpc {
        bail!(
            "plan-quality takes its states from the mpc controller (the spec's preset and model), not `{}`",
            spec.controller.name()
        );
    }
    if spec.damage_source != DamageSource::True {
        bail!("plan-quality conditions the model on the true damage (damage_source = \"true\")");
    }
    if options.states == 0 || options.stride == 0 || options.audit_particles == 0 {
        bail!("plan-quality needs at least one state, a stride and an audit particle");
    }
    for name in &options.presets {
        configuration(spec, name, 1.0, 0)?;
    }
    let (factory, _) = load_model(spec)?;
    let mut audit_model = factory();
    let cases = spec.cases()?;
    let seed = spec.seeds.first().copied().unwrap_or(0);
    let mut records = Vec::new();
    for (case_index, case) in cases.iter().enumerate() {
        let label = case.damage.to_string();
        let mut env = RobotEnv::new(spec.env.clone())?;
        let dt = env.control_period();
        case.damage
            .check_motors(env.motor_count())
            .with_context(|| format!("damage case `{label}`"))?;
        env.set_damage(case.damage.clone())?;
        // The states: the evaluation's controller walking the case.
        let mut source = MpcPolicy::adaptive(
            PlannerConfig {
                seed: splitmix(seed, 7),
                ..spec.planner_config()?
            },
            factory(),
            &spec.reward,
            env.robot(),
            dt,
        )?;
        let mut recorder = Recorder {
            inner: &mut source,
            stride: options.stride as u64,
            limit: options.states,
            taken: Vec::new(),
            steps: 0,
            dt,
        };
        let seconds = (options.states * options.stride) as f64 * dt;
        let episode_seed = splitmix(seed, 1 + case_index as u64);
        run_episode(
            &mut env,
            &mut recorder,
            seconds,
            episode_seed,
            spec.reward.heading_deg(),
        )?;
        let taken = std::mem::take(&mut recorder.taken);
        // The reward as the walking planner held it under this damage (a dead knee's keys).
        let in_force = source.reward_in_force();
        let reward = in_force
            .compile(dt)
            .map_err(anyhow::Error::msg)
            .context("the evaluation's reward")?;
        let (audit, _) = audit_model.current()?;
        let state_set = StateSet::of_dim(audit.state_dim(), env.motor_count()).unwrap_or_default();
        let first = records.len();
        for (index, (t, observation, step)) in taken.iter().enumerate() {
            let state = observation
                .model_state(state_set)
                .context("the model's state is not in the observation")?;
            let context: Vec<f32> = observation.damage.iter().map(|&v| v as f32).collect();
            for (p, name) in options.presets.iter().enumerate() {
                for (s, &scale) in options.scales.iter().enumerate() {
                    let plan_seed = splitmix(episode_seed, (index * 1000 + p * 100 + s) as u64);
                    let config = configuration(spec, name, scale, plan_seed)?;
                    let rows_per_plan = config.rows_per_plan();
                    let (candidates, iterations) = (config.candidates, config.iterations);
                    let mut policy =
                        MpcPolicy::adaptive(config, factory(), &spec.reward, env.robot(), dt)?;
                    policy.damage_changed(&case.damage);
                    if policy.consults_mirror() {
                        // The audit scores in the robot's frame: it would score a mirrored
                        // plan with the model of another damage.
                        bail!(
                            "plan-quality does not score plans through the mirror: damage case `{label}` is in the planner's `mirror_when_dead`"
                        );
                    }
                    let plan = policy.plan(observation, *step)?;
                    let value = expected_return(
                        audit,
                        &reward,
                        &state,
                        &context,
                        &plan.sequence,
                        options.audit_particles,
                        splitmix(plan_seed, 0xa0d1),
                    )?;
                    records.push(QualityRecord {
                        damage: label.clone(),
                        state: index,
                        t: *t,
                        preset: name.clone(),
                        scale,
                        candidates,
                        iterations,
                        rows_per_plan,
                        expected_return: value,
                        planner_best: plan.best_score,
                        plan_ms: plan.seconds * 1e3,
                    });
                }
            }
        }
        on_case(&label, &records[first..]);
    }
    Ok(records)
}

/// Per (preset, scale, damage), in the order of the options, each case then "all".
pub fn summarise(records: &[QualityRecord], options: &QualityOptions) -> Vec<QualitySummary> {
    let mut damages: Vec<String> = Vec::new();
    for record in records {
        if !damages.contains(&record.damage) {
            damages.push(record.damage.clone());
        }
    }
    damages.push("all".into());
    let mut out = Vec::new();
    for preset in &options.presets {
        for &scale in &options.scales {
            for damage in &damages {
                let chosen: Vec<&QualityRecord> = records
                    .iter()
                    .filter(|r| {
                        &r.preset == preset
                            && r.scale == scale
                            && (damage == "all" || &r.damage == damage)
                    })
                    .collect();
                if chosen.is_empty() {
                    continue;
                }
                let n = chosen.len() as f64;
                let values: Vec<f64> = chosen.iter().map(|r| r.expected_return as f64).collect();
                let mean = values.iter().sum::<f64>() / n;
                let sd = if chosen.len() > 1 {
                    (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
                } else {
                    0.0
                };
                let mut times: Vec<f64> = chosen.iter().map(|r| r.plan_ms).collect();
                times.sort_by(f64::total_cmp);
                out.push(QualitySummary {
                    preset: preset.clone(),
                    scale,
                    damage: damage.clone(),
                    rows_per_plan: chosen[0].rows_per_plan,
                    states: chosen.len(),
                    expected_return_mean: mean,
                    expected_return_sd: sd,
                    expected_return_se: sd / n.sqrt(),
                    planner_best_mean: chosen.iter().map(|r| r.planner_best as f64).sum::<f64>()
                        / n,
                    plan_ms_median: times[times.len() / 2],
                });
            }
        }
    }
    out
}

/// A markdown table of the summaries.
pub fn table(summaries: &[QualitySummary]) -> String {
    let mut out = String::from(
        "| preset | scale | damage | rows/plan | states | expected return, mean ± se (sd) | planner's best score | plan ms, median |\n|---|---|---|---|---|---|---|---|\n",
    );
    for s in summaries {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.2} ± {:.2} ({:.2}) | {:.2} | {:.1} |\n",
            s.preset,
            s.scale,
            s.damage,
            s.rows_per_plan,
            s.states,
            s.expected_return_mean,
            s.expected_return_se,
            s.expected_return_sd,
            s.planner_best_mean,
            s.plan_ms_median
        ));
    }
    out
}

/// plan-quality.json: what was compared, and the summaries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct QualityFile {
    spec: EvaluateSpec,
    options: QualityOptions,
    summaries: Vec<QualitySummary>,
}

const RECORDS: &str = "plan-quality.csv";
const SUMMARY: &str = "plan-quality.json";

/// Writes plan-quality.csv (every record), then the files [`redraw`] makes from it:
/// plan-quality.json (spec, options, summaries), plan-quality.md (the table) and
/// plan-quality.png (expected return against model rows per preset, all cases pooled).
pub fn write(
    dir: &Path,
    spec: &EvaluateSpec,
    options: &QualityOptions,
    records: &[QualityRecord],
) -> Result<Vec<QualitySummary>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    super::csv_rows::write(&dir.join(RECORDS), records)?;
    let file = QualityFile {
        spec: spec.clone(),
        options: options.clone(),
        summaries: Vec::new(),
    };
    write_derived(dir, file, records)
}

/// Whether `dir` holds a `hobble plan-quality` output.
pub fn is_plan_quality(dir: &Path) -> bool {
    dir.join(RECORDS).is_file() && dir.join(SUMMARY).is_file()
}

/// `hobble report DIR` on a plan-quality folder: the summaries, table and figure again from
/// plan-quality.csv and the spec and options in plan-quality.json. Returns the files written.
pub fn redraw(dir: &Path) -> Result<Vec<String>> {
    let path = dir.join(SUMMARY);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let file: QualityFile = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a plan-quality summary", path.display()))?;
    let records: Vec<QualityRecord> = super::csv_rows::read(&dir.join(RECORDS))?;
    write_derived(dir, file, &records)?;
    Ok(vec![
        SUMMARY.into(),
        "plan-quality.md".into(),
        "plan-quality.png".into(),
    ])
}

fn write_derived(
    dir: &Path,
    mut file: QualityFile,
    records: &[QualityRecord],
) -> Result<Vec<QualitySummary>> {
    file.summaries = summarise(records, &file.options);
    let json = serde_json::to_string_pretty(&file)?;
    crate::atomic_file::write(&dir.join(SUMMARY), json.as_bytes())?;
    crate::atomic_file::write(
        &dir.join("plan-quality.md"),
        table(&file.summaries).as_bytes(),
    )?;
    // One curve per preset over its scales: the pooled mean, a band of one standard error.
    let series: Vec<CurveSeries> = file
        .options
        .presets
        .iter()
        .map(|preset| {
            let pooled: Vec<&QualitySummary> = file
                .summaries
                .iter()
                .filter(|s| &s.preset == preset && s.damage == "all")
                .collect();
            CurveSeries {
                label: preset.clone(),
                x: pooled
                    .iter()
                    .map(|s| s.rows_per_plan as f64 / 1e3)
                    .collect(),
                mean: pooled.iter().map(|s| s.expected_return_mean).collect(),
                std: pooled.iter().map(|s| s.expected_return_se).collect(),
            }
        })
        .collect();
    plot_curves(
        &dir.join("plan-quality.png"),
        "The model's expected return of the executed plan (all cases, ± se)",
        "model rows per plan (thousands)",
        "expected return",
        &series,
    )
    .with_context(|| format!("drawing {}", dir.join("plan-quality.png").display()))?;
    Ok(file.summaries)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(preset: &str, scale: f64, damage: &str, value: f32) -> QualityRecord {
        QualityRecord {
            damage: damage.into(),
            state: 0,
            t: 0.0,
            preset: preset.into(),
            scale,
            candidates: 10,
            iterations: 2,
            rows_per_plan: 100,
            expected_return: value,
            planner_best: value + 1.0,
            plan_ms: 1.0,
        }
    }

    #[test]
    fn every_preset_plans_from_the_same_states_and_is_scored() {
        let spec = EvaluateSpec {
            checkpoint: Some("assets/models/quadruped-pe.safetensors".into()),
            damage: vec!["none".parse().unwrap(), "0".parse().unwrap()],
            seeds: vec![0],
            ..EvaluateSpec::default()
        };
        let options = QualityOptions {
            presets: vec!["walking".into(), "walking-icem".into()],
            scales: vec![0.25],
            states: 3,
            stride: 2,
            audit_particles: 10,
        };
        let mut cases = Vec::new();
        let records = run(&spec, &options, &mut |damage, records| {
            cases.push((damage.to_string(), records.len()))
        })
        .unwrap();
        assert_eq!(records.len(), 2 * 3 * 2);
        assert_eq!(cases.iter().map(|(_, n)| *n).collect::<Vec<_>>(), [6, 6]);
        assert_eq!(cases[0].0, "none");
        for pair in records.chunks_exact(2) {
            // The two presets plan from one state, one after the other.
            assert_eq!(
                (&pair[0].damage, pair[0].state),
                (&pair[1].damage, pair[1].state)
            );
            assert_eq!(pair[0].t, pair[1].t);
            assert_eq!((pair[0].rows_per_plan, pair[1].rows_per_plan), (3750, 3825));
            assert!(pair.iter().all(|r| r.expected_return.is_finite()));
        }
        let dt = RobotEnv::new(spec.env.clone()).unwrap().control_period();
        let times: Vec<f64> = records.iter().step_by(2).take(3).map(|r| r.t).collect();
        assert_eq!(times, [0.0, 2.0 * dt, 4.0 * dt]);
        // The states come from the mpc controller, the damage the model sees is the truth, and
        // the model is consulted in the robot's frame.
        for refused in [
            EvaluateSpec {
                controller: ControllerKind::Gait,
                ..spec.clone()
            },
            EvaluateSpec {
                damage_source: DamageSource::None,
                ..spec.clone()
            },
            // Its audit would score a mirrored plan in the robot's frame.
            EvaluateSpec {
                planner: Some(toml::from_str("mirror_when_dead = [[0]]").unwrap()),
                ..spec.clone()
            },
        ] {
            assert!(run(&refused, &options, &mut |_, _| {}).is_err());
        }
    }

    #[test]
    fn summaries_pool_the_cases_and_keep_each() {
        let options = QualityOptions {
            presets: vec!["a".into()],
            scales: vec![1.0],
            ..QualityOptions::default()
        };
        let records = [
            record("a", 1.0, "none", 1.0),
            record("a", 1.0, "none", 3.0),
            record("a", 1.0, "0", 5.0),
            record("b", 1.0, "0", 100.0),
        ];
        let summaries = summarise(&records, &options);
        // Written and redrawn from the files alone: the same summaries, and a figure.
        let dir = tempfile::tempdir().unwrap();
        let written = write(dir.path(), &EvaluateSpec::default(), &options, &records).unwrap();
        assert_eq!(written, summaries);
        std::fs::remove_file(dir.path().join("plan-quality.png")).unwrap();
        std::fs::write(dir.path().join("plan-quality.md"), "stale").unwrap();
        assert!(is_plan_quality(dir.path()));
        redraw(dir.path()).unwrap();
        assert!(dir.path().join("plan-quality.png").is_file());
        assert_eq!(
            std::fs::read_to_string(dir.path().join("plan-quality.md")).unwrap(),
            table(&summaries)
        );
        let pick = |damage: &str| summaries.iter().find(|s| s.damage == damage).unwrap();
        assert_eq!(summaries.len(), 3);
        assert_eq!(pick("none").expected_return_mean, 2.0);
        assert!((pick("none").expected_return_sd - 2f64.sqrt()).abs() < 1e-9);
        assert_eq!(pick("0").states, 1);
        assert_eq!(pick("all").expected_return_mean, 3.0);
        assert_eq!(pick("all").planner_best_mean, 4.0);
        assert!(table(&summaries).contains("| a | 1 | all | 100 | 3 | 3.00 ± 1.15 (2.00)"));
    }
}
