use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use crate::evaluate::objective_mismatch::{self, MismatchOptions};
use crate::evaluate::plan_quality::{self, QualityOptions};
use crate::evaluate::{
    summarise, table, ControllerKind, EvaluateSpec, Evaluation, EvaluationSummary,
};
use crate::sim::Damage;

#[derive(Debug, clap::Args)]
pub struct EvaluateArgs {
    /// Evaluation spec (TOML, keys of `EvaluateSpec`, e.g. configs/evaluate-walking.toml); the
    /// flags below replace its keys.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long, value_enum)]
    pub controller: Option<ControllerKind>,
    /// Model checkpoint (safetensors) for the mpc controller.
    #[arg(long, conflicts_with = "run")]
    pub checkpoint: Option<PathBuf>,
    /// A training run's folder: its method's model at --iteration (default: the last).
    #[arg(long)]
    pub run: Option<PathBuf>,
    #[arg(long, requires = "run")]
    pub iteration: Option<usize>,
    /// Planner preset: walking, walking-sampled, walking-icem, walking-modulated, realtime-cpu,
    /// paper.
    #[arg(long)]
    pub preset: Option<String>,
    /// Planner key to replace, as TOML: `--planner horizon=20 --planner prior='"none"'`.
    #[arg(long = "planner", value_name = "KEY=VALUE")]
    pub planner: Vec<String>,
    /// Reward spec (TOML file with `RewardSpec` keys) instead of the walking recipe.
    #[arg(long)]
    pub reward: Option<PathBuf>,
    /// Damage cases separated by `;`: `none;3;0,5;3:locked`.
    #[arg(long)]
    pub damage: Option<String>,
    /// Add every case of these splits of --damage-sets (comma list: train,test_single,test_pair).
    #[arg(long)]
    pub splits: Option<String>,
    #[arg(long)]
    pub damage_sets: Option<PathBuf>,
    /// Seeds: a count (`5` = 0..4) or a comma list (`0,3,7`; `3,` for seed 3 alone).
    #[arg(long)]
    pub seeds: Option<String>,
    /// Episode length, s.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Do not run the open-loop trot beside the controller.
    #[arg(long)]
    pub no_gait: bool,
    /// The damage vector the model sees: the sim's truth, the estimator's, or none.
    #[arg(long, value_enum)]
    pub damage_source: Option<crate::plan::DamageSource>,
    /// Start healthy and break the case's motors at a random time in A..B s: `--fault-after 3,8`.
    #[arg(long, value_name = "A,B")]
    pub fault_after: Option<String>,
    /// Also write physics.csv: MuJoCo's full qpos and qvel at every control step of every
    /// episode (for rendering or an exact replay).
    #[arg(long)]
    pub full_state: bool,
    /// The robot: an MJCF with its sidecar TOML beside it (e.g. assets/hexapod.xml) instead of
    /// the built-in quadruped (the spec's `env.asset`).
    #[arg(long)]
    pub asset: Option<PathBuf>,
    /// Output folder: episodes.csv, summary.json, paths.png.
    #[arg(long)]
    pub out: PathBuf,
}

fn seeds_of(text: &str) -> Result<Vec<u64>> {
    // A comma list (`0,3,7`, or `3,` for seed 3 alone); else a count (`5`: seeds 0-4).
    if text.contains(',') {
        return text
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|s| {
                s.trim()
                    .parse::<u64>()
                    .with_context(|| format!("seed `{s}` is not a number"))
            })
            .collect();
    }
    let count: u64 = text
        .trim()
        .parse()
        .with_context(|| format!("--seeds `{text}`: a count or a comma list"))?;
    if count == 0 {
        // `--seeds 0` reads as "seed 0" but counts no seeds; the commands that use only the first
        // seed would quietly fall back to seed 0 and the others refuse an empty list.
        bail!("--seeds `{text}` is a count of no seeds: a count N means seeds 0..N-1; for seed 0 alone write `0,`");
    }
    Ok((0..count).collect())
}

pub fn spec_of(args: &EvaluateArgs) -> Result<EvaluateSpec> {
    let mut spec = match &args.config {
        Some(path) => EvaluateSpec::load(path)?,
        None => EvaluateSpec::default(),
    };
    if let Some(controller) = args.controller {
        spec.controller = controller;
    }
    if let Some(path) = &args.checkpoint {
        spec.checkpoint = Some(path.clone());
        spec.run = None;
    }
    if let Some(dir) = &args.run {
        spec.run = Some(dir.clone());
        spec.checkpoint = None;
        spec.iteration = args.iteration;
    }
    if let Some(preset) = &args.preset {
        spec.planner_preset = preset.clone();
    }
    for assignment in &args.planner {
        let (key, value) = assignment
            .split_once('=')
            .with_context(|| format!("--planner `{assignment}`: expected KEY=VALUE"))?;
        let value: toml::Value = format!("v = {value}")
            .parse::<toml::Table>()
            .with_context(|| format!("--planner {key}: `{value}` is not a TOML value"))?
            .remove("v")
            .expect("parsed");
        spec.planner
            .get_or_insert_with(toml::Table::new)
            .insert(key.trim().to_string(), value);
    }
    if let Some(path) = &args.reward {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        spec.reward = toml::from_str(&text)
            .with_context(|| format!("invalid reward spec {}", path.display()))?;
    }
    if let Some(cases) = &args.damage {
        spec.damage = cases
            .split(';')
            .map(|c| c.trim().parse::<Damage>().map_err(anyhow::Error::from))
            .collect::<Result<_>>()?;
    }
    if let Some(splits) = &args.splits {
        spec.splits = splits.split(',').map(|s| s.trim().to_string()).collect();
    }
    if let Some(path) = &args.damage_sets {
        spec.damage_sets = path.clone();
    }
    if let Some(seeds) = &args.seeds {
        spec.seeds = seeds_of(seeds)?;
    }
    if let Some(seconds) = args.seconds {
        spec.seconds = seconds;
    }
    if args.full_state {
        spec.full_state = true;
    }
    if let Some(asset) = &args.asset {
        spec.env.asset = Some(asset.clone());
    }
    if args.no_gait {
        spec.with_gait = false;
    }
    if let Some(source) = args.damage_source {
        spec.damage_source = source;
    }
    if let Some(range) = &args.fault_after {
        let parse = |v: &str| {
            v.trim()
                .parse::<f64>()
                .with_context(|| format!("--fault-after `{range}`: expected A,B in seconds"))
        };
        let (a, b) = range
            .split_once(',')
            .with_context(|| format!("--fault-after `{range}`: expected A,B in seconds"))?;
        spec.fault_after_s = Some([parse(a)?, parse(b)?]);
    }
    Ok(spec)
}

pub fn run(args: EvaluateArgs) -> Result<()> {
    let spec = spec_of(&args)?;
    let evaluation = Evaluation::new(spec)?;
    let total =
        evaluation.controllers().len() * evaluation.cases.len() * evaluation.spec.seeds.len();
    let mut done = 0;
    let records = evaluation.run(&mut |record| {
        done += 1;
        let m = &record.metrics;
        tracing::info!(
            controller = record.controller,
            damage = record.damage,
            seed = record.seed,
            falls = m.falls,
            distance_before_first_fall_m = format!("{:.2}", m.distance_before_first_fall_m),
            speed_m_s = format!("{:.3}", m.mean_speed_m_s),
            heading_drift_deg = format!("{:.1}", m.heading_drift_deg),
            wall_s = format!("{:.1}", record.wall_seconds),
            "episode {done}/{total}"
        );
        if let (Some(at), Some(after)) = (record.fault_at_s, &record.after_fault) {
            tracing::info!(
                fault_at_s = format!("{at:.2}"),
                falls = after.falls,
                distance_before_first_fall_m = format!("{:.2}", after.distance_before_first_fall_m),
                speed_m_s = format!("{:.3}", after.mean_speed_m_s),
                heading_drift_deg = format!("{:.1}", after.heading_drift_deg),
                "from the fault on"
            );
        }
        if let Some(id) = &record.identification {
            tracing::info!(
                fault_at_s = format!("{:.2}", id.fault_at_s),
                false_alarms = id.false_alarms,
                correct_after_s = ?id.correct_after_s,
                correct_share = format!("{:.2}", id.correct_share),
                motors_correct_after_s = ?id.motors_correct_after_s,
                motors_correct_share = format!("{:.2}", id.motors_correct_share),
                final_estimate = id.final_estimate,
                changes = id.changes,
                "damage estimate"
            );
        }
    })?;
    let summary = EvaluationSummary {
        model: evaluation.model.as_ref().map(|(_, label)| label.clone()),
        cases: summarise(&records),
        spec: evaluation.spec.clone(),
        episodes: records,
    };
    crate::evaluate::summary::write(&args.out, &summary)?;
    println!("{}", table(&summary.cases));
    println!(
        "written to {} (episodes.csv, summary.json, paths.png)",
        args.out.display()
    );
    Ok(())
}

/// Which states of a walk the plan analyses take, and how a plan is scored from each.
#[derive(Debug, clap::Args)]
pub struct SampledStates {
    /// States per damage case.
    #[arg(long, default_value_t = 40)]
    pub states: usize,
    /// Control steps between two states.
    #[arg(long, default_value_t = 5)]
    pub stride: usize,
    /// Fresh particles the learned model scores each plan with.
    #[arg(long, default_value_t = 100)]
    pub audit_particles: usize,
}

#[derive(Debug, clap::Args)]
pub struct PlanQualityArgs {
    /// The evaluation whose model, reward, cases and controller (the source of the states) are
    /// used; its --seeds' first seed walks each case.
    #[command(flatten)]
    pub evaluation: EvaluateArgs,
    /// Planner presets compared (comma list).
    #[arg(long, value_delimiter = ',', default_value = "walking,walking-icem")]
    pub presets: Vec<String>,
    /// Multiples of each preset's candidate count (comma list).
    #[arg(long, value_delimiter = ',', default_value = "0.25,0.5,1,2")]
    pub scales: Vec<f64>,
    #[command(flatten)]
    pub sampled: SampledStates,
}

pub fn run_plan_quality(args: PlanQualityArgs) -> Result<()> {
    let spec = spec_of(&args.evaluation)?;
    let options = QualityOptions {
        presets: args.presets,
        scales: args.scales,
        states: args.sampled.states,
        stride: args.sampled.stride,
        audit_particles: args.sampled.audit_particles,
    };
    let records = plan_quality::run(&spec, &options, &mut |damage, records| {
        let line: Vec<String> = plan_quality::summarise(records, &options)
            .iter()
            .filter(|s| s.damage == damage)
            .map(|s| format!("{} x{}: {:.2}", s.preset, s.scale, s.expected_return_mean))
            .collect();
        tracing::info!(damage, "expected returns: {}", line.join(", "));
    })?;
    let out = &args.evaluation.out;
    let summaries = plan_quality::write(out, &spec, &options, &records)?;
    println!("{}", plan_quality::table(&summaries));
    println!(
        "written to {} (plan-quality.csv, plan-quality.json, plan-quality.md)",
        out.display()
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct ObjectiveMismatchArgs {
    /// The evaluation whose model, planner, reward and cases are used; its --seeds' first seed
    /// walks each case (its --controller is not: see --source).
    #[command(flatten)]
    pub evaluation: EvaluateArgs,
    /// The controller whose walk gives the states: `oracle` (the planner on the simulator) or
    /// `mpc` (the learned model's planner).
    #[arg(long, value_enum, default_value = "oracle")]
    pub source: ControllerKind,
    /// The first state this far into the walk, s (both planners' warm starts settled).
    #[arg(long, default_value_t = 1.0)]
    pub from_s: f64,
    #[command(flatten)]
    pub sampled: SampledStates,
}

pub fn run_objective_mismatch(args: ObjectiveMismatchArgs) -> Result<()> {
    let spec = spec_of(&args.evaluation)?;
    let options = MismatchOptions {
        source: args.source,
        from_s: args.from_s,
        states: args.sampled.states,
        stride: args.sampled.stride,
        audit_particles: args.sampled.audit_particles,
    };
    let records = objective_mismatch::run(&spec, &options, &mut |damage, records| {
        for summary in objective_mismatch::summarise(records) {
            let both = |plan: &str| {
                format!(
                    "{:.2} by the model, {:.2} by the simulator ({:.3} m, {:.3} m)",
                    summary.of(&format!("{plan}_by_model")).mean,
                    summary.of(&format!("{plan}_by_simulator")).mean,
                    summary.of(&format!("{plan}_m_by_model")).mean,
                    summary.of(&format!("{plan}_m_by_simulator")).mean,
                )
            };
            tracing::info!(
                damage,
                states = summary.states,
                model_plan = both("model_plan"),
                simulator_plan = both("simulator_plan"),
                ranked_against_the_physics =
                    format!("{:.0}%", 100.0 * summary.ranked_against_the_physics),
                "objective mismatch"
            );
        }
    })?;
    let out = &args.evaluation.out;
    let summaries = objective_mismatch::write(out, &spec, &options, &records)?;
    println!("{}", objective_mismatch::table(&summaries));
    println!(
        "written to {} (objective-mismatch.csv, objective-mismatch.json, objective-mismatch.md, a PNG per case)",
        out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::seeds_of;

    #[test]
    fn seeds_are_a_count_or_a_comma_list_and_a_count_of_none_is_refused() {
        assert_eq!(seeds_of("3").unwrap(), vec![0, 1, 2]);
        assert_eq!(seeds_of("7,").unwrap(), vec![7]);
        assert_eq!(seeds_of("0, 3,9").unwrap(), vec![0, 3, 9]);
        let none = format!("{:#}", seeds_of("0").unwrap_err());
        assert!(none.contains("`0,`"), "{none}");
        let garbage = format!("{:#}", seeds_of("x").unwrap_err());
        assert!(garbage.contains("a count or a comma list"), "{garbage}");
    }
}
