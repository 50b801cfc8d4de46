//! Does the learned model rank plans as the physics does? (`hobble objective-mismatch`)
//!
//! A planner that walks with a perfect model and stands with a learned one (the unseen pair 3+6,
//! results/walking-pair-3+6) fails either in its search (the learned model would score a walking
//! plan higher, and the search does not find it) or in the model's ranking (the model scores
//! what the planner finds above the walk: objective mismatch, Lambert et al. 2020). This tells
//! the two apart from the same states.
//!
//! The states are those of one walk of each damage case driven by the `source` controller (by
//! default the planner with the simulator as its model: the states of a robot that walks the
//! case), with the other planner beside it planning from every state too, unexecuted. Both
//! are the spec's planner, warm-started from their own last plans as when they drive; the
//! simulator's has the mirror list cleared (the physics needs no mirror). At every `stride`-th
//! control step from `from_s` on, three action sequences over the planner's horizon:
//! - the learned model's plan;
//! - the simulator's plan;
//! - the open-loop trot (the plan's prior with no residual).
//!
//! Each is scored twice, as a planner scores a candidate under the reward in force for the
//! damage: by the learned model (fresh particles, its planner's sampled noise, through the
//! mirror where its planner consults it) and by the simulator (the sequence executed open loop
//! from the robot's exact physics state, with its damage: the true return of that sequence).

use std::collections::BTreeMap;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::runner::{
    load_model, run_episode_measured_from, splitmix, ControllerKind, EvaluateSpec,
};
use crate::plan::{
    DamageSource, LeggedReward, MpcPolicy, PlannerConfig, Reward, SimulatorEpisode, SimulatorModel,
};
use crate::report::plot::{plot_curves, CurveSeries};
use crate::sim::{Damage, Observation, Policy, RobotEnv};

/// From how many states, walked by what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MismatchOptions {
    /// The controller whose walk gives the states: `oracle` (the planner on the simulator) or
    /// `mpc` (the learned model's own).
    pub source: ControllerKind,
    /// The first state this far into the walk, s: both planners' warm starts settled.
    pub from_s: f64,
    /// States per damage case.
    pub states: usize,
    /// Control steps between two states.
    pub stride: usize,
    /// Fresh particles the learned model scores each sequence with.
    pub audit_particles: usize,
}

impl Default for MismatchOptions {
    fn default() -> Self {
        Self {
            source: ControllerKind::Oracle,
            from_s: 1.0,
            states: 40,
            stride: 5,
            audit_particles: 100,
        }
    }
}

/// The three sequences from one state, each scored by the learned model and by the simulator:
/// its return under the reward in force, the distance it covers along the commanded heading
/// over the horizon (m) and the share of particles the reward counts as fallen (the simulator's
/// 0 or 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MismatchRecord {
    pub damage: String,
    /// Index of the state within its case, and its time in the source walk, s.
    pub state: usize,
    pub t: f64,
    pub model_plan_by_model: f32,
    pub model_plan_by_simulator: f32,
    pub simulator_plan_by_model: f32,
    pub simulator_plan_by_simulator: f32,
    pub trot_by_model: f32,
    pub trot_by_simulator: f32,
    pub model_plan_m_by_model: f32,
    pub model_plan_m_by_simulator: f32,
    pub simulator_plan_m_by_model: f32,
    pub simulator_plan_m_by_simulator: f32,
    pub trot_m_by_model: f32,
    pub trot_m_by_simulator: f32,
    pub model_plan_falls_by_model: f32,
    pub model_plan_falls_by_simulator: f32,
    pub simulator_plan_falls_by_model: f32,
    pub simulator_plan_falls_by_simulator: f32,
    pub trot_falls_by_model: f32,
    pub trot_falls_by_simulator: f32,
    /// Each planner's own best candidate score (a maximum over its noisy evaluations).
    pub model_planner_best: f32,
    pub simulator_planner_best: f32,
}

/// A record's figure.
type Column = fn(&MismatchRecord) -> f32;

/// The summarised figures, in the tables' order: per quantity, the three sequences each by the
/// learned model then by the simulator.
const COLUMNS: [(&str, Column); 18] = [
    ("model_plan_by_model", |r| r.model_plan_by_model),
    ("model_plan_by_simulator", |r| r.model_plan_by_simulator),
    ("simulator_plan_by_model", |r| r.simulator_plan_by_model),
    ("simulator_plan_by_simulator", |r| {
        r.simulator_plan_by_simulator
    }),
    ("trot_by_model", |r| r.trot_by_model),
    ("trot_by_simulator", |r| r.trot_by_simulator),
    ("model_plan_m_by_model", |r| r.model_plan_m_by_model),
    ("model_plan_m_by_simulator", |r| r.model_plan_m_by_simulator),
    ("simulator_plan_m_by_model", |r| r.simulator_plan_m_by_model),
    ("simulator_plan_m_by_simulator", |r| {
        r.simulator_plan_m_by_simulator
    }),
    ("trot_m_by_model", |r| r.trot_m_by_model),
    ("trot_m_by_simulator", |r| r.trot_m_by_simulator),
    ("model_plan_falls_by_model", |r| r.model_plan_falls_by_model),
    ("model_plan_falls_by_simulator", |r| {
        r.model_plan_falls_by_simulator
    }),
    ("simulator_plan_falls_by_model", |r| {
        r.simulator_plan_falls_by_model
    }),
    ("simulator_plan_falls_by_simulator", |r| {
        r.simulator_plan_falls_by_simulator
    }),
    ("trot_falls_by_model", |r| r.trot_falls_by_model),
    ("trot_falls_by_simulator", |r| r.trot_falls_by_simulator),
];

/// The distance a rollout covers along `direction` (unit, ground plane), m: its return under
/// this reward. No fall ends it.
struct Progress {
    direction: (f32, f32),
}

impl Reward for Progress {
    fn accumulate(&self, states: &[f32], _: &[f32], next_states: &[f32], out: &mut [f32]) {
        let dim = states.len() / out.len().max(1);
        for (r, gained) in out.iter_mut().enumerate() {
            let (s, n) = (&states[r * dim..], &next_states[r * dim..]);
            *gained += (n[0] - s[0]) * self.direction.0 + (n[1] - s[1]) * self.direction.1;
        }
    }
}

/// Minus one for a rollout the reward in force counts as fallen (once, as a plan charges a
/// fall), zero else: minus the share of particles that fall, as a return.
struct Falls<'a>(&'a LeggedReward);

impl Reward for Falls<'_> {
    fn accumulate(&self, _: &[f32], _: &[f32], _: &[f32], _: &mut [f32]) {}

    fn terminal(&self, next_state: &[f32]) -> bool {
        self.0.terminal(next_state)
    }

    fn termination_penalty(&self) -> f32 {
        1.0
    }
}

/// A mean over states and its standard error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanSe {
    pub mean: f64,
    pub se: f64,
}

impl MeanSe {
    fn of(values: &[f64]) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let se = if values.len() > 1 {
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
            (var / n).sqrt()
        } else {
            0.0
        };
        Self { mean, se }
    }
}

/// One damage case's states (damage "all" pools the cases).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MismatchSummary {
    pub damage: String,
    pub states: usize,
    /// Mean and standard error of each of [`MismatchRecord`]'s figures, by its name.
    pub means: BTreeMap<String, MeanSe>,
    /// Share of states at which the learned model scores the simulator's plan above its own
    /// planner's: there its search missed a plan it would have preferred.
    pub model_prefers_simulator_plan: f64,
    /// ... at which the simulator does: the simulator's plan is truly the better one.
    pub simulator_prefers_simulator_plan: f64,
    /// ... at which the learned model prefers its own plan and the simulator the other:
    /// objective mismatch.
    pub ranked_against_the_physics: f64,
}

impl MismatchSummary {
    /// The summary of the figure `name` (a [`MismatchRecord`] field of [`COLUMNS`]).
    pub fn of(&self, name: &str) -> MeanSe {
        self.means.get(name).copied().unwrap_or(MeanSe {
            mean: f64::NAN,
            se: f64::NAN,
        })
    }
}

/// Both planners side by side on one walk: each plans from every state, warm-started from its
/// own last plan as when it drives; `drives` says whose action the robot executes. At every
/// `stride`-th control step from `first_step` on (up to `states`), both plans and the trot are
/// scored by both models before the robot moves.
struct SideBySide<'a> {
    learned: MpcPolicy,
    physics: MpcPolicy,
    drives: ControllerKind,
    options: &'a MismatchOptions,
    first_step: u64,
    progress: Progress,
    label: String,
    seed: u64,
    dt: f64,
    steps: u64,
    records: Vec<MismatchRecord>,
    failure: Option<anyhow::Error>,
}

impl SideBySide<'_> {
    fn record(&mut self, observation: &Observation, phase: u64) -> Result<()> {
        let (Some(model_plan), Some(simulator_plan)) =
            (&self.learned.last_plan, &self.physics.last_plan)
        else {
            bail!("a planner failed at {:.2} s", self.steps as f64 * self.dt);
        };
        let (model_plan, simulator_plan) = (model_plan.clone(), simulator_plan.clone());
        let trot = self
            .learned
            .trot_sequence(phase)
            .context("objective-mismatch needs the planner's trot prior (`prior = \"trot\"`)")?;
        let index = self.records.len();
        let seed = splitmix(self.seed, 1000 + index as u64);
        let particles = self.options.audit_particles;
        // Both policies hold the same reward in force: the spec's, for this damage.
        let in_force = self.learned.reward().clone();
        let falls = Falls(&in_force);
        let (learned, physics, progress) = (&mut self.learned, &mut self.physics, &self.progress);
        // Return, m and fall share by the learned model, then by the simulator.
        let mut score = |sequence: &[f32]| -> Result<[f32; 6]> {
            let o = observation;
            Ok([
                learned.expected_return(o, sequence, particles, seed)?,
                physics.expected_return(o, sequence, 1, seed)?,
                learned.expected_return_under(progress, o, sequence, particles, seed)?,
                physics.expected_return_under(progress, o, sequence, 1, seed)?,
                // (+ 0.0: no fall is 0, not -0.)
                -learned.expected_return_under(&falls, o, sequence, particles, seed)? + 0.0,
                -physics.expected_return_under(&falls, o, sequence, 1, seed)? + 0.0,
            ])
        };
        let m = score(&model_plan.sequence)?;
        let p = score(&simulator_plan.sequence)?;
        let g = score(&trot)?;
        self.records.push(MismatchRecord {
            damage: self.label.clone(),
            state: index,
            t: self.steps as f64 * self.dt,
            model_plan_by_model: m[0],
            model_plan_by_simulator: m[1],
            simulator_plan_by_model: p[0],
            simulator_plan_by_simulator: p[1],
            trot_by_model: g[0],
            trot_by_simulator: g[1],
            model_plan_m_by_model: m[2],
            model_plan_m_by_simulator: m[3],
            simulator_plan_m_by_model: p[2],
            simulator_plan_m_by_simulator: p[3],
            trot_m_by_model: g[2],
            trot_m_by_simulator: g[3],
            model_plan_falls_by_model: m[4],
            model_plan_falls_by_simulator: m[5],
            simulator_plan_falls_by_model: p[4],
            simulator_plan_falls_by_simulator: p[5],
            trot_falls_by_model: g[4],
            trot_falls_by_simulator: g[5],
            model_planner_best: model_plan.best_score,
            simulator_planner_best: simulator_plan.best_score,
        });
        Ok(())
    }
}

impl Policy for SideBySide<'_> {
    fn act(&mut self, observation: &Observation, step: u64) -> Vec<f64> {
        let failed_before = self.learned.failed_plans + self.physics.failed_plans;
        let learned = self.learned.act(observation, step);
        let physics = self.physics.act(observation, step);
        let due = self.steps >= self.first_step
            && (self.steps - self.first_step).is_multiple_of(self.options.stride as u64)
            && self.records.len() < self.options.states;
        if due && self.failure.is_none() {
            // A failed plan leaves the last one in place: it would be scored from this state.
            self.failure = if self.learned.failed_plans + self.physics.failed_plans > failed_before
            {
                Some(anyhow::anyhow!(
                    "a planner failed at {:.2} s (the log says why)",
                    self.steps as f64 * self.dt
                ))
            } else {
                self.record(observation, step).err()
            };
        }
        self.steps += 1;
        match self.drives {
            ControllerKind::Oracle => physics,
            _ => learned,
        }
    }

    fn reset(&mut self, seed: u64) {
        self.learned.reset(seed);
        self.physics.reset(seed);
    }

    fn damage_changed(&mut self, damage: &Damage) {
        self.learned.damage_changed(damage);
        self.physics.damage_changed(damage);
    }
}

/// The source controller's walk of `damage` with the other planner beside it, and the records
/// of [`SideBySide`].
fn case_records(
    spec: &EvaluateSpec,
    options: &MismatchOptions,
    damage: &Damage,
    label: &str,
    episode_seed: u64,
    simulator: &Arc<SimulatorModel>,
    factory: &super::runner::ModelFactory,
) -> Result<Vec<MismatchRecord>> {
    let mut env = RobotEnv::new(spec.env.clone())?;
    let dt = env.control_period();
    damage
        .check_motors(env.motor_count())
        .with_context(|| format!("damage case `{label}`"))?;
    env.set_damage(damage.clone())?;
    // Both plan as the evaluation's controller does (warm-started), with the same seed.
    let planner = PlannerConfig {
        seed: splitmix(episode_seed, 7),
        ..spec.planner_config()?
    };
    let learned = MpcPolicy::adaptive(planner.clone(), factory(), &spec.reward, env.robot(), dt)?;
    // The physics needs no mirror (and a recurrent model cannot be mirrored).
    let physics = MpcPolicy::adaptive(
        PlannerConfig {
            mirror_when_dead: Vec::new(),
            ..planner
        },
        Box::new(SimulatorEpisode::new(simulator.clone())),
        &spec.reward,
        env.robot(),
        dt,
    )?;
    let heading = spec.reward.heading_deg().to_radians();
    let first_step = (options.from_s / dt).round() as u64;
    let mut side_by_side = SideBySide {
        learned,
        physics,
        drives: options.source,
        options,
        first_step,
        progress: Progress {
            direction: (heading.cos() as f32, heading.sin() as f32),
        },
        label: label.to_string(),
        seed: episode_seed,
        dt,
        steps: 0,
        records: Vec::new(),
        failure: None,
    };
    // Every plan of a step, and its scoring on the simulator, starts from this robot.
    let mut before_step = |_: u64, env: &mut RobotEnv| simulator.observe_robot(env);
    let steps = first_step + (options.states * options.stride) as u64;
    run_episode_measured_from(
        &mut env,
        &mut side_by_side,
        steps as f64 * dt,
        episode_seed,
        spec.reward.heading_deg(),
        None,
        &mut before_step,
    )?;
    if let Some(error) = side_by_side.failure {
        return Err(error.context(format!("damage case `{label}`")));
    }
    Ok(side_by_side.records)
}

/// Every state of every case of `spec`; `on_case` hears each case's records when it is done.
pub fn run(
    spec: &EvaluateSpec,
    options: &MismatchOptions,
    on_case: &mut dyn FnMut(&str, &[MismatchRecord]),
) -> Result<Vec<MismatchRecord>> {
    if spec.damage_source != DamageSource::True {
        bail!(
            "objective-mismatch conditions the model on the true damage (damage_source = \"true\")"
        );
    }
    if !(options.from_s.is_finite() && options.from_s >= 0.0) {
        bail!(
            "objective-mismatch: from_s {} must be 0 or more",
            options.from_s
        );
    }
    if options.states == 0 || options.stride == 0 || options.audit_particles == 0 {
        bail!("objective-mismatch needs at least one state, a stride and an audit particle");
    }
    if !matches!(options.source, ControllerKind::Oracle | ControllerKind::Mpc) {
        bail!(
            "objective-mismatch takes its states from `oracle` or `mpc`, not `{}`",
            options.source.name()
        );
    }
    let (factory, _) = load_model(spec)?;
    let simulator = Arc::new(SimulatorModel::new(
        &spec.env,
        rayon::current_num_threads(),
    )?);
    let seed = spec.seeds.first().copied().unwrap_or(0);
    let mut records = Vec::new();
    for (case_index, case) in spec.cases()?.iter().enumerate() {
        let label = case.damage.to_string();
        let episode_seed = splitmix(seed, 1 + case_index as u64);
        let taken = case_records(
            spec,
            options,
            &case.damage,
            &label,
            episode_seed,
            &simulator,
            &factory,
        )?;
        on_case(&label, &taken);
        records.extend(taken);
    }
    Ok(records)
}

/// Per case in the order met, then "all".
pub fn summarise(records: &[MismatchRecord]) -> Vec<MismatchSummary> {
    let mut damages: Vec<&str> = Vec::new();
    for record in records {
        if !damages.contains(&record.damage.as_str()) {
            damages.push(&record.damage);
        }
    }
    if damages.len() > 1 {
        damages.push("all");
    }
    damages
        .into_iter()
        .map(|damage| {
            let chosen: Vec<&MismatchRecord> = records
                .iter()
                .filter(|r| damage == "all" || r.damage == damage)
                .collect();
            let share = |test: fn(&MismatchRecord) -> bool| {
                chosen.iter().filter(|r| test(r)).count() as f64 / chosen.len() as f64
            };
            MismatchSummary {
                damage: damage.to_string(),
                states: chosen.len(),
                means: COLUMNS
                    .iter()
                    .map(|(name, value)| {
                        let values: Vec<f64> = chosen.iter().map(|r| value(r) as f64).collect();
                        (name.to_string(), MeanSe::of(&values))
                    })
                    .collect(),
                model_prefers_simulator_plan: share(|r| {
                    r.simulator_plan_by_model > r.model_plan_by_model
                }),
                simulator_prefers_simulator_plan: share(|r| {
                    r.simulator_plan_by_simulator > r.model_plan_by_simulator
                }),
                ranked_against_the_physics: share(|r| {
                    r.model_plan_by_model >= r.simulator_plan_by_model
                        && r.simulator_plan_by_simulator > r.model_plan_by_simulator
                }),
            }
        })
        .collect()
}

/// Three markdown tables (return, distance, fall share: each sequence by the learned model |
/// by the simulator), then the shares of states ranked each way.
pub fn table(summaries: &[MismatchSummary]) -> String {
    let mut out = String::new();
    for (quantity, infix, digits) in [
        ("return under the reward in force", "", 2),
        ("distance along the heading over the horizon, m", "_m", 3),
        ("share of particles counted as fallen", "_falls", 2),
    ] {
        out.push_str(&format!(
            "Mean {quantity} over the states (± se), by the learned model | by the simulator:\n\n\
             | damage | states | learned model's plan | simulator's plan | open-loop trot |\n\
             |---|---|---|---|---|\n"
        ));
        for s in summaries {
            let cell = |plan: &str| {
                let [by_model, by_simulator] = ["model", "simulator"]
                    .map(|scorer| s.of(&format!("{plan}{infix}_by_{scorer}")));
                format!(
                    "{:.digits$} ± {:.digits$} \\| {:.digits$} ± {:.digits$}",
                    by_model.mean, by_model.se, by_simulator.mean, by_simulator.se
                )
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                s.damage,
                s.states,
                cell("model_plan"),
                cell("simulator_plan"),
                cell("trot")
            ));
        }
        out.push('\n');
    }
    out.push_str(
        "Share of states at which the simulator's plan is preferred to the learned model's (by return):\n\n\
         | damage | by the learned model (its search missed it) | by the simulator (truly better) | learned model prefers its own, simulator the other (mismatch) |\n\
         |---|---|---|---|\n",
    );
    for s in summaries {
        out.push_str(&format!(
            "| {} | {:.0}% | {:.0}% | {:.0}% |\n",
            s.damage,
            100.0 * s.model_prefers_simulator_plan,
            100.0 * s.simulator_prefers_simulator_plan,
            100.0 * s.ranked_against_the_physics,
        ));
    }
    out
}

/// objective-mismatch.json: what was compared, and the summaries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct MismatchFile {
    spec: EvaluateSpec,
    options: MismatchOptions,
    summaries: Vec<MismatchSummary>,
}

const RECORDS: &str = "objective-mismatch.csv";
const SUMMARY: &str = "objective-mismatch.json";
const TABLE: &str = "objective-mismatch.md";

/// The figure of case `index` (in the order of the cases).
fn figure_name(index: usize) -> String {
    format!("objective-mismatch-{index}.png")
}

/// Writes objective-mismatch.csv (every record), then what [`redraw`] makes from it: the json
/// (spec, options, summaries), the md tables and one PNG per case (each sequence's two scores
/// along the source walk).
pub fn write(
    dir: &std::path::Path,
    spec: &EvaluateSpec,
    options: &MismatchOptions,
    records: &[MismatchRecord],
) -> Result<Vec<MismatchSummary>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    super::csv_rows::write(&dir.join(RECORDS), records)?;
    let file = MismatchFile {
        spec: spec.clone(),
        options: options.clone(),
        summaries: Vec::new(),
    };
    Ok(write_derived(dir, file, records)?.0)
}

/// Whether `dir` holds a `hobble objective-mismatch` output.
pub fn is_objective_mismatch(dir: &std::path::Path) -> bool {
    dir.join(RECORDS).is_file() && dir.join(SUMMARY).is_file()
}

/// `hobble report DIR` on an objective-mismatch folder: the summaries, tables and figures again
/// from the csv and the spec and options in the json. Returns the files written.
pub fn redraw(dir: &std::path::Path) -> Result<Vec<String>> {
    let path = dir.join(SUMMARY);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let file: MismatchFile = serde_json::from_str(&text)
        .with_context(|| format!("{} is not an objective-mismatch summary", path.display()))?;
    let records: Vec<MismatchRecord> = super::csv_rows::read(&dir.join(RECORDS))?;
    let (_, figures) = write_derived(dir, file, &records)?;
    Ok([SUMMARY.to_string(), TABLE.to_string()]
        .into_iter()
        .chain(figures)
        .collect())
}

fn write_derived(
    dir: &std::path::Path,
    mut file: MismatchFile,
    records: &[MismatchRecord],
) -> Result<(Vec<MismatchSummary>, Vec<String>)> {
    file.summaries = summarise(records);
    let json = serde_json::to_string_pretty(&file)?;
    crate::atomic_file::write(&dir.join(SUMMARY), json.as_bytes())?;
    crate::atomic_file::write(&dir.join(TABLE), table(&file.summaries).as_bytes())?;
    let mut figures = Vec::new();
    let cases = file.summaries.iter().filter(|s| s.damage != "all");
    for (index, case) in cases.enumerate() {
        let chosen: Vec<&MismatchRecord> =
            records.iter().filter(|r| r.damage == case.damage).collect();
        let curve = |label: &str, value: fn(&MismatchRecord) -> f32| CurveSeries {
            label: label.into(),
            x: chosen.iter().map(|r| r.t).collect(),
            mean: chosen.iter().map(|r| value(r) as f64).collect(),
            std: vec![0.0; chosen.len()],
        };
        let series = [
            curve("learned model's plan, by the learned model", |r| {
                r.model_plan_by_model
            }),
            curve("learned model's plan, by the simulator", |r| {
                r.model_plan_by_simulator
            }),
            curve("simulator's plan, by the learned model", |r| {
                r.simulator_plan_by_model
            }),
            curve("simulator's plan, by the simulator", |r| {
                r.simulator_plan_by_simulator
            }),
        ];
        let name = figure_name(index);
        plot_curves(
            &dir.join(&name),
            &format!(
                "Each plan's return from the states of the walk, damage {}",
                case.damage
            ),
            "time in the source walk, s",
            "return over the horizon",
            &series,
        )
        .with_context(|| format!("drawing {}", dir.join(&name).display()))?;
        figures.push(name);
    }
    Ok((file.summaries, figures))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(damage: &str, model_plan: [f32; 2], simulator_plan: [f32; 2]) -> MismatchRecord {
        MismatchRecord {
            damage: damage.into(),
            state: 0,
            t: 0.0,
            model_plan_by_model: model_plan[0],
            model_plan_by_simulator: model_plan[1],
            simulator_plan_by_model: simulator_plan[0],
            simulator_plan_by_simulator: simulator_plan[1],
            trot_by_model: 0.0,
            trot_by_simulator: 0.0,
            model_plan_m_by_model: model_plan[0] / 10.0,
            model_plan_m_by_simulator: model_plan[1] / 10.0,
            simulator_plan_m_by_model: simulator_plan[0] / 10.0,
            simulator_plan_m_by_simulator: simulator_plan[1] / 10.0,
            trot_m_by_model: 0.0,
            trot_m_by_simulator: 0.0,
            model_plan_falls_by_model: 0.5,
            model_plan_falls_by_simulator: 1.0,
            simulator_plan_falls_by_model: 0.25,
            simulator_plan_falls_by_simulator: 0.0,
            trot_falls_by_model: 0.0,
            trot_falls_by_simulator: 0.0,
            model_planner_best: model_plan[0] + 1.0,
            simulator_planner_best: simulator_plan[1],
        }
    }

    /// Along a walk, both planners plan from every state and at the chosen ones every sequence
    /// is scored by both models (that the simulator's score is the true return is
    /// `plan::simulator`'s test), reproducibly.
    #[test]
    fn both_planners_plan_from_the_walks_states_and_the_simulator_scores_the_truth() {
        let spec = EvaluateSpec {
            checkpoint: Some("assets/models/quadruped-pe.safetensors".into()),
            damage: vec!["3,6".parse().unwrap()],
            seeds: vec![0],
            planner: Some(toml::from_str("candidates = 20\niterations = 2\nhorizon = 8").unwrap()),
            ..EvaluateSpec::default()
        };
        let options = MismatchOptions {
            from_s: 0.2,
            states: 3,
            stride: 4,
            audit_particles: 10,
            ..MismatchOptions::default()
        };
        let mut heard = Vec::new();
        let records = run(&spec, &options, &mut |damage, records| {
            heard.push((damage.to_string(), records.len()))
        })
        .unwrap();
        assert_eq!(heard, [("3:dead,6:dead".to_string(), 3)]);
        let dt = RobotEnv::new(spec.env.clone()).unwrap().control_period();
        let times: Vec<f64> = records.iter().map(|r| r.t).collect();
        assert_eq!(times, [5.0 * dt, 9.0 * dt, 13.0 * dt]);
        for r in &records {
            let all = [
                r.model_plan_by_model,
                r.model_plan_by_simulator,
                r.simulator_plan_by_model,
                r.simulator_plan_by_simulator,
                r.trot_by_model,
                r.trot_by_simulator,
            ];
            assert!(all.iter().all(|v| v.is_finite()), "{r:?}");
            // Fall shares are shares; the simulator's are whole: one deterministic rollout.
            let by_model = [
                r.model_plan_falls_by_model,
                r.simulator_plan_falls_by_model,
                r.trot_falls_by_model,
            ];
            assert!(by_model.iter().all(|v| (0.0..=1.0).contains(v)), "{r:?}");
            let by_simulator = [
                r.model_plan_falls_by_simulator,
                r.simulator_plan_falls_by_simulator,
                r.trot_falls_by_simulator,
            ];
            assert!(by_simulator.iter().all(|v| *v == 0.0 || *v == 1.0), "{r:?}");
            // Within a horizon of 8 steps (0.32 s) nothing moves more than a metre.
            let metres = [
                r.model_plan_m_by_model,
                r.model_plan_m_by_simulator,
                r.simulator_plan_m_by_simulator,
                r.trot_m_by_simulator,
            ];
            assert!(metres.iter().all(|v| v.abs() < 1.0), "{r:?}");
            // Two scorers, two answers: the learned model's score is not the truth.
            assert_ne!(r.model_plan_by_model, r.model_plan_by_simulator);
        }
        // Reproducible from the seed.
        let again = run(&spec, &options, &mut |_, _| {}).unwrap();
        assert_eq!(again, records);
        // Driven by the learned model's planner instead, the robot meets other states.
        let driven = MismatchOptions {
            source: ControllerKind::Mpc,
            ..options.clone()
        };
        let other = run(&spec, &driven, &mut |_, _| {}).unwrap();
        assert_eq!(other.len(), 3);
        assert_eq!(other[0].t, records[0].t);
        assert_ne!(other[2], records[2]);
        // The states come from the oracle or the mpc controller, with the true damage.
        for (refused_spec, refused_options) in [
            (
                spec.clone(),
                MismatchOptions {
                    source: ControllerKind::Gait,
                    ..options.clone()
                },
            ),
            (
                EvaluateSpec {
                    damage_source: DamageSource::None,
                    ..spec.clone()
                },
                options.clone(),
            ),
            (
                spec.clone(),
                MismatchOptions {
                    states: 0,
                    ..options.clone()
                },
            ),
        ] {
            assert!(run(&refused_spec, &refused_options, &mut |_, _| {}).is_err());
        }
    }

    #[test]
    fn summaries_count_the_states_ranked_against_the_physics_and_redraw_from_the_files() {
        let records = [
            // The model prefers its own plan, the physics the other: mismatch.
            record("3:dead", [5.0, -2.0], [1.0, 4.0]),
            // The model would have preferred the other plan: its search missed it.
            record("3:dead", [1.0, 0.0], [2.0, 3.0]),
            // Both prefer the model's plan.
            record("0:dead", [3.0, 3.0], [1.0, 1.0]),
        ];
        let summaries = summarise(&records);
        let pick = |damage: &str| summaries.iter().find(|s| s.damage == damage).unwrap();
        assert_eq!(summaries.len(), 3);
        let knee = pick("3:dead");
        assert_eq!(knee.states, 2);
        assert_eq!(knee.of("model_plan_by_model").mean, 3.0);
        assert!((knee.of("model_plan_by_model").se - 2.0).abs() < 1e-9);
        assert!((knee.of("simulator_plan_m_by_simulator").mean - 0.35).abs() < 1e-6);
        assert_eq!(knee.of("model_plan_falls_by_simulator").mean, 1.0);
        assert!(knee.of("no such figure").mean.is_nan());
        assert_eq!(knee.model_prefers_simulator_plan, 0.5);
        assert_eq!(knee.simulator_prefers_simulator_plan, 1.0);
        assert_eq!(knee.ranked_against_the_physics, 0.5);
        let all = pick("all");
        assert_eq!(all.states, 3);
        assert!((all.ranked_against_the_physics - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(pick("0:dead").simulator_prefers_simulator_plan, 0.0);
        assert!(table(&summaries).contains("| 3:dead | 50% | 100% | 50% |"));

        let dir = tempfile::tempdir().unwrap();
        let options = MismatchOptions::default();
        let written = write(dir.path(), &EvaluateSpec::default(), &options, &records).unwrap();
        assert_eq!(written, summaries);
        std::fs::remove_file(dir.path().join(figure_name(1))).unwrap();
        std::fs::write(dir.path().join(TABLE), "stale").unwrap();
        assert!(is_objective_mismatch(dir.path()));
        let files = redraw(dir.path()).unwrap();
        assert_eq!(files.len(), 4, "{files:?}");
        assert!(dir.path().join(figure_name(1)).is_file());
        assert_eq!(
            std::fs::read_to_string(dir.path().join(TABLE)).unwrap(),
            table(&summaries)
        );
    }
}
