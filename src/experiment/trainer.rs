//! Algorithm 1 in process: each iteration, robots with damages drawn from the training set collect
//! an episode (the exploration policy in iteration 0, the CEM planner after, the exploration
//! policy again for `exploration_robots` more, and MPC on the simulator for `teacher_robots`), the
//! model retrains on all data (with their mirror images under `mirror_augmentation`), and the
//! planner with the current model is evaluated on training and unseen damages. A run may start
//! from another's transitions and weights (`initial_replay`, `initial_checkpoint`).
//!
//! Every random choice derives from (seed, iteration, robot or case), so an iteration does the same
//! whether it follows its predecessor in the same process or in a resumed one.

use std::ops::ControlFlow;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::config::{Exploration, FullState, ResolvedConfig};
use super::store::{self, MetricRow, Progress, RunFiles};
use crate::atomic_file;
use crate::evaluate::{physics_csv, run_episode, run_episode_keeping_physics, PhysicsEpisode};
use crate::identify::IdentifyConfig;
use crate::model::ReplayBuffer;
use crate::plan::mirror_frame::mirrored_segment;
use crate::plan::{DamageSource, MpcPolicy, SimulatorEpisode, SimulatorModel};
use crate::sim::mirror::Mirror;
use crate::sim::{
    rollout_observed, Damage, Gait, NoisyGait, Observation, Policy, RandomPolicy, RobotEnv,
    StateSet, StepResult,
};

/// Reported after each finished iteration.
#[derive(Debug, Clone)]
pub struct IterationReport {
    pub iteration: usize,
    pub iterations: usize,
    pub transitions: usize,
    /// Mean evaluation reward per split, when this iteration evaluated.
    pub split_rewards: Vec<(String, f64)>,
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunSummary {
    /// Iterations complete when the call returned.
    pub iterations: usize,
    pub transitions: usize,
    pub resumed_from: Option<usize>,
}

/// The reset seed of evaluation case `case` in a run with this seed: the same in every iteration
/// and for every method, and for the trot reference (`experiment::reference`).
pub(crate) fn evaluation_seed(seed: u64, case: usize) -> u64 {
    mix(seed, 2_000_000, case as u64)
}

pub(crate) fn mix(seed: u64, a: u64, b: u64) -> u64 {
    let mut rng = ChaCha8Rng::seed_from_u64(
        seed ^ a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.wrapping_mul(0xc2b2_ae3d_27d4_eb4f),
    );
    rng.gen()
}

/// Runs (or, with `resume`, continues) a training run into `out`. After each iteration (whose files
/// are then complete) `on_iteration` may return `Break` to stop the run there.
pub fn train(
    config: &ResolvedConfig,
    out: &Path,
    resume: bool,
    on_iteration: &mut dyn FnMut(&IterationReport) -> ControlFlow<()>,
) -> Result<RunSummary> {
    config.validate().map_err(anyhow::Error::msg)?;
    let files = RunFiles::new(out)?;
    let resolved_toml = toml::to_string(config).context("serialising the resolved config")?;
    let described = crate::sim::env::describe(&config.env)?;
    config
        .damage
        .check_motors(described.motor_count())
        .map_err(|e| anyhow::anyhow!("damage sets for {}: {e}", described.source_name))?;
    let layout = described.state_layout(config.model.state);
    let mut learner = config.method.learner(
        config.model_config(),
        &config.grbal,
        &config.rebal,
        layout.clone(),
    )?;
    let mut replay = ReplayBuffer::new(layout.state_dim, layout.action_dim, layout.context_dim);
    let mut rows: Vec<MetricRow> = Vec::new();
    let mut start = 0;
    let mut resumed_from = None;
    match (resume, files.read_progress()?) {
        (true, Some(progress)) => {
            let previous = std::fs::read_to_string(files.config())
                .context("reading the run's resolved config")?;
            if previous != resolved_toml {
                bail!(
                    "cannot resume {}: its config differs from this one (see {})",
                    out.display(),
                    files.config().display()
                );
            }
            // Files newer than the progress marker (a crash between the writes) are rolled back:
            // the replay to the marker's transition count, the model to that iteration's checkpoint.
            replay = store::load_replay(&files.replay(), progress.transitions)?;
            if progress.completed_iterations > 0 {
                learner.load(&files.checkpoint(progress.completed_iterations - 1))?;
            }
            rows = store::read_metrics(&files.metrics())?;
            rows.retain(|r| r.iteration < progress.completed_iterations);
            start = progress.completed_iterations;
            resumed_from = Some(start);
        }
        (false, Some(_)) => bail!(
            "{} already holds a run; pass --resume to continue it or choose another folder",
            out.display()
        ),
        (_, None) if files.metrics().exists() => bail!(
            "{} holds metrics.csv but no progress marker (progress.json): results of an earlier \
             run (committed results keep no marker, replay or checkpoints) that cannot be \
             resumed and that this run would overwrite; move the folder away to run it again",
            out.display()
        ),
        _ => {
            atomic_file::write(&files.config(), resolved_toml.as_bytes())?;
            if let Some(path) = &config.run.initial_replay {
                let initial = store::load_replay(path, usize::MAX)
                    .with_context(|| format!("loading `run.initial_replay` {}", path.display()))?;
                if (initial.state_dim, initial.action_dim, initial.context_dim)
                    != (layout.state_dim, layout.action_dim, layout.context_dim)
                {
                    bail!(
                        "`run.initial_replay` {} holds transitions of another shape",
                        path.display()
                    );
                }
                replay = initial;
            }
            if let Some(path) = &config.run.initial_checkpoint {
                learner.load(path).with_context(|| {
                    format!("loading `run.initial_checkpoint` {}", path.display())
                })?;
            }
        }
    }

    let mut env = RobotEnv::new(config.env.clone())?;
    let description = env.robot().clone();
    let dt = env.control_period();
    let seed = config.run.seed;
    let collection_damages = config.method.collection_damages(&config.damage);
    for iteration in start..config.run.iterations {
        let began = Instant::now();
        // Collect.
        let robots = config.run.robots + config.run.exploration_robots;
        for robot in 0..robots {
            // Episode ids of the planning robots are those of a run without exploring robots, so
            // that adding them leaves those robots' damages and seeds as they were.
            let episode = if robot < config.run.robots {
                iteration * config.run.robots + robot
            } else {
                1_000_000 + iteration * config.run.exploration_robots + robot - config.run.robots
            } as u64;
            let pick = mix(seed, episode, 1) as usize % collection_damages.len();
            env.set_damage(collection_damages[pick].clone())?;
            let episode_seed = mix(seed, episode, 2);
            let have_model = iteration > 0 || config.run.initial_checkpoint.is_some();
            if !have_model || robot >= config.run.robots {
                let mut explorer: Box<dyn Policy> = match config.run.exploration {
                    Exploration::Random => Box::new(RandomPolicy::new(episode_seed)),
                    Exploration::NoisyTrot => Box::new(NoisyGait::new(
                        Gait::for_robot(&description, dt)?,
                        config.run.exploration_std,
                        0.8,
                        episode_seed,
                    )),
                };
                collect_episode(
                    &mut env,
                    explorer.as_mut(),
                    config.run.path_length,
                    episode_seed,
                    &mut replay,
                    episode,
                )?;
            } else {
                let mut planner = config.planner.clone();
                planner.seed = mix(seed, episode, 3);
                let mut mpc = MpcPolicy::adaptive(
                    planner,
                    learner.episode_model(),
                    &config.reward,
                    &description,
                    dt,
                )?;
                collect_episode(
                    &mut env,
                    &mut mpc,
                    config.run.path_length,
                    episode_seed,
                    &mut replay,
                    episode,
                )?;
            }
        }
        let damaged: Vec<&Damage> = collection_damages
            .iter()
            .filter(|d| !d.is_healthy())
            .collect();
        for teacher in 0..config.run.teacher_robots {
            let episode = (2_000_000 + iteration * config.run.teacher_robots + teacher) as u64;
            let Some(&damage) = damaged.get((episode as usize) % damaged.len().max(1)) else {
                bail!("`run.teacher_robots` needs a damaged case in the training set");
            };
            env.set_damage(damage.clone())?;
            let episode_seed = mix(seed, episode, 2);
            let simulator = Arc::new(SimulatorModel::new(
                &config.env,
                rayon::current_num_threads(),
            )?);
            let mut planner = config.planner.clone();
            planner.seed = mix(seed, episode, 3);
            let mut mpc = MpcPolicy::adaptive(
                planner,
                Box::new(SimulatorEpisode::new(simulator.clone())),
                &config.reward,
                &description,
                dt,
            )?;
            collect_teacher_episode(
                &mut env,
                &mut mpc,
                &simulator,
                config.run.path_length,
                episode_seed,
                &mut replay,
                episode,
            )?;
        }
        // Retrain on everything.
        let mirrored;
        let fit_data = if config.run.mirror_augmentation || config.method.fits_mirror_images() {
            mirrored = with_mirror_images(&replay, &Mirror::for_robot(&description)?)?;
            &mirrored
        } else {
            &replay
        };
        let fit = match &config.run.fine_tune {
            Some(options) => learner.fine_tune(fit_data, options),
            None => learner.fit(fit_data),
        }
        .with_context(|| format!("retraining in iteration {iteration}"))?;
        // Evaluate.
        let last = iteration + 1 == config.run.iterations;
        let mut new_rows = Vec::new();
        let mut trajectories = Vec::new();
        if config.evaluates(iteration) {
            for (case, (split, damage)) in config.eval_cases_at(iteration).iter().enumerate() {
                env.set_damage(damage.clone())?;
                let mut planner = config.planner.clone();
                planner.seed = mix(seed, 1_000_000 + iteration as u64, case as u64);
                let mut mpc = MpcPolicy::adaptive(
                    planner,
                    learner.episode_model(),
                    &config.reward,
                    &description,
                    dt,
                )?;
                let source = config.method.evaluation_damage_source();
                if source == DamageSource::Estimated {
                    let estimator = learner
                        .ensemble()
                        .map(|ensemble| (ensemble, IdentifyConfig::default()));
                    mpc.set_damage_source(source, estimator)?;
                }
                let eval_seed = evaluation_seed(seed, case);
                // Measured as `hobble evaluate` measures: a fall resets the robot and the
                // episode goes on.
                let seconds = config.run.eval_path_length as f64 * dt;
                let keep_physics = match config.run.full_state {
                    FullState::All => true,
                    FullState::Last => last,
                    FullState::None => false,
                };
                let (walk, points, physics) = if keep_physics {
                    run_episode_keeping_physics(
                        &mut env,
                        &mut mpc,
                        seconds,
                        eval_seed,
                        config.reward.heading_deg(),
                    )?
                } else {
                    let (walk, points) = run_episode(
                        &mut env,
                        &mut mpc,
                        seconds,
                        eval_seed,
                        config.reward.heading_deg(),
                    )?;
                    (walk, points, Vec::new())
                };
                new_rows.push(MetricRow::of_walk(
                    iteration,
                    split,
                    damage,
                    seed,
                    &walk,
                    dt,
                    fit.validation_nll,
                ));
                trajectories.push((split.to_string(), damage.clone(), points, physics));
            }
        }
        let seconds = began.elapsed().as_secs_f64();
        new_rows.iter_mut().for_each(|r| r.wall_seconds = seconds);
        rows.extend(new_rows.iter().cloned());

        // Persist: artefacts first, the progress marker last.
        learner.save(&files.checkpoint(iteration))?;
        learner.save(&files.model())?;
        store::save_replay(&files.replay(), &replay)?;
        store::write_metrics(&files.metrics(), &rows)?;
        if !trajectories.is_empty() {
            let dir = files.trajectories(iteration);
            std::fs::create_dir_all(&dir)?;
            for (split, damage, points, physics) in &trajectories {
                let name = store::write_trajectory(&dir, split, damage, points)?;
                let episode = PhysicsEpisode {
                    controller: config.method.name(),
                    damage: &damage.to_string(),
                    seed,
                    points: physics,
                };
                if let Some(bytes) = physics_csv(std::slice::from_ref(&episode))? {
                    let stem = name.trim_end_matches(".csv");
                    atomic_file::write(&dir.join(format!("{stem}.physics.csv")), &bytes)?;
                }
            }
        }
        files.write_progress(&Progress {
            completed_iterations: iteration + 1,
            iterations: config.run.iterations,
            transitions: replay.len(),
        })?;

        let mut split_rewards = Vec::new();
        for split in ["train", "test_single", "test_pair"] {
            let values: Vec<f64> = new_rows
                .iter()
                .filter(|r| r.split == split)
                .map(|r| r.episode_reward)
                .collect();
            if !values.is_empty() {
                split_rewards.push((
                    split.to_string(),
                    values.iter().sum::<f64>() / values.len() as f64,
                ));
            }
        }
        let report = IterationReport {
            iteration,
            iterations: config.run.iterations,
            transitions: replay.len(),
            split_rewards,
            seconds,
        };
        if on_iteration(&report).is_break() {
            return Ok(RunSummary {
                iterations: iteration + 1,
                transitions: replay.len(),
                resumed_from,
            });
        }
    }
    Ok(RunSummary {
        iterations: config.run.iterations,
        transitions: replay.len(),
        resumed_from,
    })
}

/// One episode of `policy` from a seeded reset, recorded into `replay` as episode `episode`.
pub(crate) fn collect_episode(
    env: &mut RobotEnv,
    policy: &mut dyn Policy,
    steps: u64,
    seed: u64,
    replay: &mut ReplayBuffer,
    episode: u64,
) -> Result<()> {
    let mut pushed = Ok(());
    rollout_observed(
        env,
        policy,
        steps,
        seed,
        &mut |observation, action, result| {
            if pushed.is_ok() {
                pushed = push_transition(replay, episode, observation, action, result);
            }
        },
    )?;
    pushed
}

/// One control step of a collecting robot into `replay`, as the model trains on it (f32): the
/// model state whose length the replay holds (`StateSet`).
fn push_transition(
    replay: &mut ReplayBuffer,
    episode: u64,
    observation: &Observation,
    action: &[f64],
    result: &StepResult,
) -> Result<()> {
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let set = StateSet::of_dim(replay.state_dim, replay.action_dim)
        .with_context(|| format!("no model state has {} numbers", replay.state_dim))?;
    let model_state = |o: &Observation| {
        o.model_state(set)
            .with_context(|| format!("the observation lacks the `{set}` state"))
    };
    replay.push(
        episode,
        &model_state(observation)?,
        &f32s(action),
        &model_state(&result.observation)?,
        &f32s(&observation.damage),
    )?;
    Ok(())
}

/// As [`collect_episode`], with MPC on the simulator: before each plan the simulator copies
/// take the robot's physics state and condition.
fn collect_teacher_episode(
    env: &mut RobotEnv,
    mpc: &mut MpcPolicy,
    simulator: &SimulatorModel,
    steps: u64,
    seed: u64,
    replay: &mut ReplayBuffer,
    episode: u64,
) -> Result<()> {
    let mut observation = env.reset(seed);
    let start_x = observation.state[0];
    mpc.reset(seed);
    let mut fell = false;
    for step in 0..steps {
        simulator.observe_robot(env);
        let action = mpc.act(&observation, step);
        let result = env.step(&action)?;
        push_transition(replay, episode, &observation, &action, &result)?;
        observation = result.observation;
        if result.done {
            fell = true;
            break;
        }
    }
    tracing::info!(
        damage = %env.damage(),
        steps = env.steps(),
        distance_x_m = format!("{:.2}", observation.state[0] - start_x),
        fell,
        "teacher episode collected"
    );
    Ok(())
}

/// Every segment of `replay`, then its mirror image (`sim::mirror`) under the episode id with the
/// top bit set.
pub(crate) fn with_mirror_images(replay: &ReplayBuffer, mirror: &Mirror) -> Result<ReplayBuffer> {
    let (s, a) = (replay.state_dim, replay.action_dim);
    if a != mirror.motor_count() {
        bail!(
            "the replay's actions have {a} numbers; the mirror is a {}-motor robot's",
            mirror.motor_count()
        );
    }
    let mut out = replay.clone();
    for segment in replay.segments() {
        let image = mirrored_segment(segment, mirror, s, a, segment.episode | (1 << 63));
        for (t, action) in image.actions.chunks_exact(a).enumerate() {
            out.push(
                image.episode,
                &image.states[t * s..(t + 1) * s],
                action,
                &image.states[(t + 1) * s..(t + 2) * s],
                &image.context,
            )?;
        }
    }
    Ok(out)
}

/// A damage's evaluation-file name stem, as `train` writes it.
pub fn trajectory_file_name(split: &str, damage: &Damage) -> String {
    format!(
        "{split}-{}.csv",
        damage.to_string().replace([',', ':', '='], "_")
    )
}
