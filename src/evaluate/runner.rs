//! `hobble evaluate`'s runs: a controller on damage cases x seeds, episodes of a fixed length in
//! which a fallen robot is reset and goes on (as in the services), measured by [`WalkTracker`].
//! In process, no bus; every random choice derives from (seed, case), so a run reproduces.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::metrics::{Pose, WalkMetrics, WalkTracker};
use crate::experiment::store::RunFiles;
use crate::experiment::{Learner, Method, ResolvedConfig};
use crate::identify::{same_motors_broken, IdentifyConfig};
use crate::model::{checkpoint, FastEnsemble};
use crate::plan::{
    DamageSource, EnsembleParticles, EpisodeModel, MpcPolicy, Objective, PlannerConfig, RewardSpec,
    SimulatorEpisode, SimulatorModel, StaticModel,
};
use crate::sim::{
    Damage, DamageSets, EnvConfig, Gait, Observation, Policy, RobotEnv, TrajectoryPoint,
};

/// Which controller drives the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// CEM model-predictive control with a learned model.
    Mpc,
    /// The robot's open-loop gait (`sim::Gait`; the quadruped trots): what doing nothing smart
    /// gives.
    Gait,
    /// The zero action: hold the stand pose.
    Stand,
    /// CEM model-predictive control with the simulator itself as the model (perfect dynamics,
    /// `plan::simulator`): what the planner, reward and prior can do when the model is not the
    /// limit. A probe, not a controller a robot could run.
    Oracle,
    /// `oracle` started each plan from what the paper's 26-value state holds: the torso's angular
    /// velocity, which the state leaves out, taken as zero. A probe of what a learned model of
    /// that state cannot know.
    OracleObserved,
}

impl ControllerKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Mpc => "mpc",
            Self::Gait => "gait",
            Self::Stand => "stand",
            Self::Oracle => "oracle",
            Self::OracleObserved => "oracle-observed",
        }
    }
}

/// An evaluation, as a TOML file (configs/evaluate-*.toml) or flags. Paths are relative to the
/// working directory. Every key has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluateSpec {
    pub controller: ControllerKind,
    /// The model: a checkpoint file ...
    pub checkpoint: Option<PathBuf>,
    /// ... or a training run's folder (its method's model is loaded from `iteration`'s
    /// checkpoint; default: its last completed iteration).
    pub run: Option<PathBuf>,
    pub iteration: Option<usize>,
    /// Planner preset (`walking`, `realtime-cpu`, `paper`) ...
    pub planner_preset: String,
    /// ... with these keys replaced.
    pub planner: Option<toml::Table>,
    /// Default: the walking recipe (`RewardSpec::walking`, 0.8 m/s along +x).
    pub reward: RewardSpec,
    /// Damage cases in the spec syntax (`none`, `3`, `0,5`, `3:locked`) ...
    pub damage: Vec<Damage>,
    /// ... and/or every case of these splits (`train`, `test_single`, `test_pair`) of
    /// `damage_sets`.
    pub splits: Vec<String>,
    pub damage_sets: PathBuf,
    /// One episode per (case, seed).
    pub seeds: Vec<u64>,
    /// Episode length, s of simulated time.
    pub seconds: f64,
    /// Also run the open-loop trot on the same cases and seeds (always on in `hobble evaluate`
    /// for another controller; the flag exists for the trot's own run).
    pub with_gait: bool,
    pub env: EnvConfig,
    /// The damage vector the model is conditioned on: the sim's truth (`true`, the paper), the
    /// estimator's (`estimated`, needs `checkpoint`) or none (always healthy).
    pub damage_source: DamageSource,
    /// The estimator, for `damage_source = "estimated"`.
    pub identify: IdentifyConfig,
    /// `[a, b]`: the robot starts healthy and the case's damage begins at a time drawn uniformly
    /// in [a, b] s per episode (from its seed); unset: damaged from the first step.
    pub fault_after_s: Option<[f64; 2]>,
    /// Also keep MuJoCo's full qpos and qvel at every control step of every episode
    /// (`physics.csv`): what a renderer or an exact replay needs, which paths.csv's torso
    /// positions are not.
    pub full_state: bool,
}

impl Default for EvaluateSpec {
    fn default() -> Self {
        Self {
            controller: ControllerKind::Mpc,
            checkpoint: None,
            run: None,
            iteration: None,
            planner_preset: "walking".into(),
            planner: None,
            reward: RewardSpec::walking(Objective::walking()),
            damage: Vec::new(),
            splits: Vec::new(),
            damage_sets: "configs/damage_sets.toml".into(),
            seeds: vec![0, 1, 2, 3, 4],
            seconds: 60.0,
            with_gait: true,
            env: EnvConfig::default(),
            damage_source: DamageSource::True,
            identify: IdentifyConfig::default(),
            fault_after_s: None,
            full_state: false,
        }
    }
}

/// One damage case: its label and which split it belongs to (`custom` when listed by hand).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Case {
    pub damage: Damage,
    pub split: String,
}

impl EvaluateSpec {
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("invalid evaluation spec {}", path.display()))
    }

    pub fn planner_config(&self) -> Result<PlannerConfig> {
        PlannerConfig::resolve(Some(&self.planner_preset), self.planner.as_ref())
            .map_err(anyhow::Error::msg)
    }

    /// The cases: `damage` first, then the splits' (training cases are labelled `train`); a case
    /// listed twice is run once. No case at all means the healthy robot.
    pub fn cases(&self) -> Result<Vec<Case>> {
        let mut cases: Vec<Case> = Vec::new();
        // The sets label the cases (train / test_single / test_pair) whenever the file is there;
        // the default file is the quadruped's, so another robot's cases take labels only from
        // sets named for it.
        let default_sets = self.damage_sets == EvaluateSpec::default().damage_sets;
        let sets = if self.splits.is_empty()
            && (!self.damage_sets.is_file() || (default_sets && self.env.asset.is_some()))
        {
            None
        } else {
            Some(DamageSets::load(&self.damage_sets)?)
        };
        let split_of = |damage: &Damage| -> String {
            let Some(sets) = &sets else {
                return "custom".into();
            };
            for (name, list) in [
                ("train", &sets.train),
                ("test_single", &sets.test_single),
                ("test_pair", &sets.test_pair),
            ] {
                if list.contains(damage) {
                    return name.into();
                }
            }
            "custom".into()
        };
        let mut push = |damage: Damage, split: String| {
            if !cases.iter().any(|c| c.damage == damage) {
                cases.push(Case { damage, split });
            }
        };
        for damage in &self.damage {
            push(damage.clone(), split_of(damage));
        }
        if let Some(sets) = &sets {
            for split in &self.splits {
                let list = match split.as_str() {
                    "train" => &sets.train,
                    "test_single" => &sets.test_single,
                    "test_pair" => &sets.test_pair,
                    other => bail!("unknown split `{other}` (train, test_single, test_pair)"),
                };
                for damage in list {
                    push(damage.clone(), split.clone());
                }
            }
        }
        if cases.is_empty() {
            cases.push(Case {
                damage: Damage::none(),
                split: "custom".into(),
            });
        }
        Ok(cases)
    }

    pub fn validate(&self) -> Result<()> {
        if !(self.seconds.is_finite() && self.seconds > 0.0) {
            bail!("`seconds` must be positive, got {}", self.seconds);
        }
        if self.seeds.is_empty() {
            bail!("`seeds` must list at least one seed");
        }
        self.reward
            .validate()
            .map_err(|e| anyhow::anyhow!("`reward`: {e}"))?;
        self.planner_config()?;
        if self.controller == ControllerKind::Mpc && self.checkpoint.is_none() == self.run.is_none()
        {
            bail!("the mpc controller needs exactly one of `checkpoint` and `run`");
        }
        if self.damage_source == DamageSource::Estimated && self.checkpoint.is_none() {
            bail!("`damage_source = \"estimated\"` needs a `checkpoint` (the ensemble the estimator scores with)");
        }
        self.identify
            .validate()
            .map_err(|e| anyhow::anyhow!("`identify`: {e}"))?;
        if let Some([a, b]) = self.fault_after_s {
            if !(a.is_finite() && b.is_finite() && 0.0 <= a && a <= b && b < self.seconds) {
                bail!(
                    "`fault_after_s` = [{a}, {b}] must satisfy 0 <= a <= b < seconds ({})",
                    self.seconds
                );
            }
        }
        Ok(())
    }
}

/// Makes the model for one episode (fresh adaptive state each time).
pub type ModelFactory = Box<dyn Fn() -> Box<dyn EpisodeModel>>;

/// Loads the model an evaluation plans with, and says what it is.
pub fn load_model(spec: &EvaluateSpec) -> Result<(ModelFactory, String)> {
    if let Some(path) = &spec.checkpoint {
        let model = checkpoint::load(path)
            .with_context(|| format!("loading checkpoint {}", path.display()))?;
        let particles: Arc<dyn crate::plan::ParticleModel + Send> =
            Arc::new(EnsembleParticles::new(FastEnsemble::from_model(&model)));
        return Ok((
            Box::new(move || Box::new(StaticModel(particles.clone())) as Box<dyn EpisodeModel>),
            path.display().to_string(),
        ));
    }
    let Some(dir) = &spec.run else {
        bail!("no model: give a checkpoint or a run folder")
    };
    if !dir.is_dir() {
        bail!("run folder {} does not exist", dir.display());
    }
    let files = RunFiles::new(dir)?;
    let text = std::fs::read_to_string(files.config())
        .with_context(|| format!("reading {}", files.config().display()))?;
    let config: ResolvedConfig =
        toml::from_str(&text).with_context(|| format!("parsing {}", files.config().display()))?;
    let iteration = match spec.iteration {
        Some(i) => i,
        None => {
            let progress = files
                .read_progress()?
                .with_context(|| format!("{} holds no finished iteration", dir.display()))?;
            progress
                .completed_iterations
                .checked_sub(1)
                .with_context(|| format!("{} holds no finished iteration", dir.display()))?
        }
    };
    let method: Method = config.method;
    let model_config = config.model_config();
    let layout = crate::sim::env::describe(&config.env)?.state_layout(model_config.state);
    let mut learner = method.learner(model_config, &config.grbal, &config.rebal, layout)?;
    let path = files.checkpoint(iteration);
    learner
        .load(&path)
        .with_context(|| format!("loading {}", path.display()))?;
    let learner: Arc<std::sync::Mutex<Box<dyn Learner>>> = Arc::new(std::sync::Mutex::new(learner));
    let label = format!("{} ({method}, iteration {iteration})", dir.display());
    Ok((
        Box::new(move || {
            learner
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .episode_model()
        }),
        label,
    ))
}

/// One episode's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub controller: String,
    pub damage: String,
    pub split: String,
    pub seed: u64,
    #[serde(flatten)]
    pub metrics: WalkMetrics,
    /// With `fault_after_s`: when the motors broke, s into the episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fault_at_s: Option<f64>,
    /// With `fault_after_s`: the walk from the fault to the episode's end alone (the whole
    /// episode's figures above include the healthy walk before it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub after_fault: Option<WalkMetrics>,
    /// Plans that failed (the robot held the stand pose for that step).
    pub failed_plans: u64,
    /// Wall seconds the episode took.
    pub wall_seconds: f64,
    /// With `damage_source = "estimated"`: how the estimate did against the truth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub identification: Option<IdentificationRecord>,
    /// The torso's path until the first fall, one point per control step.
    #[serde(skip)]
    pub path: Vec<TrajectoryPoint>,
    /// `full_state`: the physics state before every control step and after the last.
    #[serde(skip)]
    pub physics: Vec<PhysicsPoint>,
}

/// MuJoCo's full state at one time of an episode (free joint first, then the hinges in motor
/// order), as `RobotEnv::physics_state` gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct PhysicsPoint {
    pub t: f64,
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    /// The damage in effect from this time on (1 healthy, 0 dead or locked): with
    /// `fault_after_s` it changes mid-episode.
    pub health: Vec<f64>,
}

impl PhysicsPoint {
    /// `env`'s state and damage now, at episode time `t`.
    pub fn of(env: &RobotEnv, t: f64) -> Self {
        let (qpos, qvel) = env.physics_state();
        Self {
            t,
            qpos,
            qvel,
            health: env.damage().health_vector(env.motor_count()),
        }
    }
}

/// [`run_episode`] keeping the physics state before every control step and after the last.
pub fn run_episode_keeping_physics(
    env: &mut RobotEnv,
    policy: &mut dyn Policy,
    seconds: f64,
    seed: u64,
    heading_deg: f64,
) -> Result<(WalkMetrics, Vec<TrajectoryPoint>, Vec<PhysicsPoint>)> {
    let dt = env.control_period();
    let mut physics = Vec::new();
    let (metrics, path) =
        run_episode_with(env, policy, seconds, seed, heading_deg, &mut |step, env| {
            physics.push(PhysicsPoint::of(env, (step - 1) as f64 * dt));
        })?;
    physics.push(PhysicsPoint::of(env, (seconds / dt).round() * dt));
    Ok((metrics, path, physics))
}

/// The damage estimator over one episode. Times count from the fault (`fault_after_s`; else
/// from the start, the damage present from the first step).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdentificationRecord {
    /// When the fault began, s into the episode (0 without `fault_after_s`).
    #[serde(default)]
    pub fault_at_s: f64,
    /// Changes of the held estimate before the fault: false alarms.
    #[serde(default)]
    pub false_alarms: u64,
    /// First time after the fault the held estimate equalled the true damage vector, s; `None`:
    /// never.
    pub correct_after_s: Option<f64>,
    /// Share of control steps after the fault at which it did.
    pub correct_share: f64,
    /// The same for naming the right motors, whatever their level (e.g. weak=0.3 for a dead one).
    pub motors_correct_after_s: Option<f64>,
    pub motors_correct_share: f64,
    /// The held estimate at the end, spec syntax (0 read as dead).
    pub final_estimate: String,
    /// Changes of the held estimate.
    pub changes: u64,
}

/// Watches an estimating [`MpcPolicy`] step by step against the truth, which is healthy until
/// `fault_step` and the case's damage from then on.
struct Identified<'a> {
    policy: &'a mut MpcPolicy,
    truth: Vec<f32>,
    fault_step: u64,
    false_alarms: u64,
    dt: f64,
    steps: u64,
    correct_steps: u64,
    first_correct: Option<f64>,
    motor_steps: u64,
    first_motors: Option<f64>,
    changes: u64,
}

impl Policy for Identified<'_> {
    fn act(&mut self, observation: &Observation, step: u64) -> Vec<f64> {
        let action = self.policy.act(observation, step);
        self.steps += 1;
        // The estimate after this act saw the transitions up to the current observation, made
        // with `steps - 1` actions: the fault (applied before action `fault_step`) shows from
        // the transition that action makes.
        let before_fault = self.steps <= self.fault_step;
        if let Some(estimate) = &self.policy.last_estimate {
            if before_fault {
                self.false_alarms += estimate.changed as u64;
                return action;
            }
            self.changes += estimate.changed as u64;
            let t = (self.steps - self.fault_step) as f64 * self.dt;
            if estimate.vector == self.truth {
                self.correct_steps += 1;
                self.first_correct.get_or_insert(t);
            }
            if same_motors_broken(&estimate.vector, &self.truth) {
                self.motor_steps += 1;
                self.first_motors.get_or_insert(t);
            }
        }
        action
    }

    fn reset(&mut self, seed: u64) {
        self.policy.reset(seed);
    }
}

impl<'a> Identified<'a> {
    fn new(policy: &'a mut MpcPolicy, truth: Vec<f32>, fault_step: u64, dt: f64) -> Self {
        Self {
            policy,
            truth,
            fault_step,
            false_alarms: 0,
            dt,
            steps: 0,
            correct_steps: 0,
            first_correct: None,
            motor_steps: 0,
            first_motors: None,
            changes: 0,
        }
    }

    fn record(&self) -> IdentificationRecord {
        let held = self
            .policy
            .last_estimate
            .as_ref()
            .map_or_else(|| vec![1.0; self.truth.len()], |e| e.vector.clone());
        let steps = self.steps.saturating_sub(self.fault_step).max(1) as f64;
        // Candidate levels are f32: round them back to what the config said (0.3, not 0.30000001).
        let held: Vec<f64> = held
            .iter()
            .map(|&h| (h as f64 * 1e4).round() / 1e4)
            .collect();
        IdentificationRecord {
            fault_at_s: self.fault_step.saturating_sub(1) as f64 * self.dt,
            false_alarms: self.false_alarms,
            correct_after_s: self.first_correct,
            correct_share: self.correct_steps as f64 / steps,
            motors_correct_after_s: self.first_motors,
            motors_correct_share: self.motor_steps as f64 / steps,
            final_estimate: Damage::from_health_vector(&held).to_string(),
            changes: self.changes,
        }
    }
}

struct Stand;

impl Policy for Stand {
    fn act(&mut self, observation: &Observation, _: u64) -> Vec<f64> {
        vec![0.0; observation.motor_count()]
    }
}

pub fn splitmix(seed: u64, salt: u64) -> u64 {
    let mut z = seed ^ salt.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Runs `policy` for `seconds` on `env` (already damaged): a fall resets the robot and the
/// episode goes on. `act` gets the steps since the last reset, as the gait prior's phase.
/// Returns the metrics and the path until the first fall.
pub fn run_episode(
    env: &mut RobotEnv,
    policy: &mut dyn Policy,
    seconds: f64,
    seed: u64,
    heading_deg: f64,
) -> Result<(WalkMetrics, Vec<TrajectoryPoint>)> {
    run_episode_with(env, policy, seconds, seed, heading_deg, &mut |_, _| {})
}

/// [`run_episode`] with `before_step(step, env)` called before each control step (1-based): e.g.
/// to break a motor mid-episode.
pub fn run_episode_with(
    env: &mut RobotEnv,
    policy: &mut dyn Policy,
    seconds: f64,
    seed: u64,
    heading_deg: f64,
    before_step: &mut dyn FnMut(u64, &mut RobotEnv),
) -> Result<(WalkMetrics, Vec<TrajectoryPoint>)> {
    let run =
        run_episode_measured_from(env, policy, seconds, seed, heading_deg, None, before_step)?;
    Ok((run.metrics, run.path))
}

/// One episode's figures: the whole episode's, and with a fault mid-episode those from the fault
/// on alone.
#[derive(Debug, Clone)]
pub struct EpisodeRun {
    pub metrics: WalkMetrics,
    /// Measured from control step `measure_from` on: the robot's walk after a fault, which the
    /// whole episode's figures mix with the healthy walk before it.
    pub after: Option<WalkMetrics>,
    pub path: Vec<TrajectoryPoint>,
}

/// [`run_episode_with`], also measuring from control step `measure_from` (1-based, the step
/// whose `before_step` breaks the motors) to the end, as a second, separate walk.
pub fn run_episode_measured_from(
    env: &mut RobotEnv,
    policy: &mut dyn Policy,
    seconds: f64,
    seed: u64,
    heading_deg: f64,
    measure_from: Option<u64>,
    before_step: &mut dyn FnMut(u64, &mut RobotEnv),
) -> Result<EpisodeRun> {
    let dt = env.control_period();
    let steps = (seconds / dt).round() as u64;
    let mut tracker = WalkTracker::new(heading_deg);
    let mut resets = 0u64;
    let mut observation = env.reset(seed);
    policy.reset(seed);
    // The policy hears of the damage as a planner hears the sim's damage events: at the start
    // and whenever `before_step` changes it.
    let mut damage = env.damage().clone();
    policy.damage_changed(&damage);
    let pose = |o: &Observation| Pose {
        x: o.state[0],
        y: o.state[1],
        yaw: o.heading(),
    };
    tracker.observe(0.0, pose(&observation), false);
    let point = |t: f64, o: &Observation, reward: f64| TrajectoryPoint {
        t,
        x: o.state[0],
        y: o.state[1],
        z: o.state[2],
        reward,
    };
    let mut path = vec![point(0.0, &observation, 0.0)];
    let mut since_reset = 0u64;
    let mut after: Option<WalkTracker> = None;
    for step in 1..=steps {
        before_step(step, env);
        if *env.damage() != damage {
            damage = env.damage().clone();
            policy.damage_changed(&damage);
        }
        if Some(step) == measure_from {
            let mut from_here = WalkTracker::new(heading_deg);
            from_here.observe((step - 1) as f64 * dt, pose(&observation), false);
            after = Some(from_here);
        }
        let action = policy.act(&observation, since_reset);
        let result = env.step(&action)?;
        let t = step as f64 * dt;
        for tracker in std::iter::once(&mut tracker).chain(after.as_mut()) {
            tracker.clamped(result.info.clamped_actions as u64);
            tracker.observe(t, pose(&result.observation), result.done);
        }
        // Up to and with the first fall.
        if tracker.falls() == 0 || (result.done && tracker.falls() == 1) {
            path.push(point(t, &result.observation, result.reward));
        }
        if result.done {
            resets += 1;
            let reset_seed = splitmix(seed, resets);
            observation = env.reset(reset_seed);
            policy.reset(reset_seed);
            since_reset = 0;
            for tracker in std::iter::once(&mut tracker).chain(after.as_mut()) {
                tracker.observe(t, pose(&observation), false);
            }
        } else {
            observation = result.observation;
            since_reset += 1;
        }
    }
    Ok(EpisodeRun {
        metrics: tracker.metrics(),
        after: after.map(|tracker| tracker.metrics()),
        path,
    })
}

/// Everything an evaluation needs, loaded once.
pub struct Evaluation {
    pub spec: EvaluateSpec,
    pub cases: Vec<Case>,
    pub model: Option<(ModelFactory, String)>,
    pub planner: PlannerConfig,
    /// The ensemble the damage estimator scores with (`damage_source = "estimated"`).
    estimator_model: Option<Arc<FastEnsemble>>,
}

impl Evaluation {
    pub fn new(spec: EvaluateSpec) -> Result<Self> {
        spec.validate()?;
        let cases = spec.cases()?;
        let planner = spec.planner_config()?;
        let model = if spec.controller == ControllerKind::Mpc {
            Some(load_model(&spec)?)
        } else {
            None
        };
        let estimator_model = match (&spec.damage_source, &spec.checkpoint) {
            (DamageSource::Estimated, Some(path)) => {
                let model = checkpoint::load(path)
                    .with_context(|| format!("loading checkpoint {}", path.display()))?;
                Some(Arc::new(FastEnsemble::from_model(&model)))
            }
            _ => None,
        };
        Ok(Self {
            spec,
            cases,
            model,
            planner,
            estimator_model,
        })
    }

    /// The controllers run: the chosen one, then the trot beside it.
    pub fn controllers(&self) -> Vec<ControllerKind> {
        let mut out = vec![self.spec.controller];
        if self.spec.with_gait && self.spec.controller != ControllerKind::Gait {
            out.push(ControllerKind::Gait);
        }
        out
    }

    /// Runs one episode of `controller` on case `case` with `seed`.
    pub fn episode(
        &self,
        controller: ControllerKind,
        case: usize,
        seed: u64,
    ) -> Result<EpisodeRecord> {
        let began = std::time::Instant::now();
        let Case { damage, split } = &self.cases[case];
        let mut env = RobotEnv::new(self.spec.env.clone())?;
        let dt = env.control_period();
        damage
            .check_motors(env.motor_count())
            .with_context(|| format!("damage case `{damage}`"))?;
        let episode_seed = splitmix(seed, 1 + case as u64);
        let heading = self.spec.reward.heading_deg();
        // Damaged from the start, or from the control step (1-based) drawn from the episode seed.
        let fault_step = self.spec.fault_after_s.map(|[a, b]| {
            let u = (splitmix(episode_seed, 0xfa17) >> 11) as f64 / (1u64 << 53) as f64;
            ((a + (b - a) * u) / dt).round() as u64 + 1
        });
        if fault_step.is_none() {
            env.set_damage(damage.clone())?;
        }
        let fault = damage.clone();
        let mut physics = Vec::new();
        let full_state = self.spec.full_state;
        // Before each control step: break the motors at the fault step, keep the physics state.
        let mut break_motors = |step: u64, env: &mut RobotEnv| {
            if Some(step) == fault_step {
                env.set_damage(fault.clone())
                    .expect("the case's motors were checked against this robot above");
            }
            if full_state {
                physics.push(PhysicsPoint::of(env, (step - 1) as f64 * dt));
            }
        };
        let mut identification = None;
        let (run, failed_plans) = match controller {
            ControllerKind::Mpc => {
                let (factory, _) = self
                    .model
                    .as_ref()
                    .context("no model loaded for the mpc controller")?;
                let mut planner = self.planner.clone();
                planner.seed = splitmix(episode_seed, 7);
                let mut policy =
                    MpcPolicy::adaptive(planner, factory(), &self.spec.reward, env.robot(), dt)?;
                policy.set_damage_source(
                    self.spec.damage_source,
                    self.estimator_model
                        .clone()
                        .map(|m| (m, self.spec.identify.clone())),
                )?;
                let run = if self.spec.damage_source == DamageSource::Estimated {
                    let mut watched = Identified::new(
                        &mut policy,
                        damage
                            .health_vector(env.motor_count())
                            .iter()
                            .map(|&h| h as f32)
                            .collect(),
                        fault_step.unwrap_or(0),
                        dt,
                    );
                    let out = run_episode_measured_from(
                        &mut env,
                        &mut watched,
                        self.spec.seconds,
                        episode_seed,
                        heading,
                        fault_step,
                        &mut break_motors,
                    )?;
                    identification = Some(watched.record());
                    out
                } else {
                    run_episode_measured_from(
                        &mut env,
                        &mut policy,
                        self.spec.seconds,
                        episode_seed,
                        heading,
                        fault_step,
                        &mut break_motors,
                    )?
                };
                (run, policy.failed_plans)
            }
            ControllerKind::Oracle | ControllerKind::OracleObserved => {
                let mut model = SimulatorModel::new(&self.spec.env, rayon::current_num_threads())?;
                if controller == ControllerKind::OracleObserved {
                    model = model.hiding_angular_velocity();
                }
                let model = Arc::new(model);
                let mut planner = self.planner.clone();
                planner.seed = splitmix(episode_seed, 7);
                let mut policy = MpcPolicy::adaptive(
                    planner,
                    Box::new(SimulatorEpisode::new(model.clone())),
                    &self.spec.reward,
                    env.robot(),
                    dt,
                )?;
                let mut before_step = |step: u64, env: &mut RobotEnv| {
                    break_motors(step, env);
                    model.observe_robot(env);
                };
                let run = run_episode_measured_from(
                    &mut env,
                    &mut policy,
                    self.spec.seconds,
                    episode_seed,
                    heading,
                    fault_step,
                    &mut before_step,
                )?;
                (run, policy.failed_plans)
            }
            ControllerKind::Gait => {
                let mut gait = Gait::for_env(&env)?;
                let run = run_episode_measured_from(
                    &mut env,
                    &mut gait,
                    self.spec.seconds,
                    episode_seed,
                    heading,
                    fault_step,
                    &mut break_motors,
                )?;
                (run, 0)
            }
            ControllerKind::Stand => {
                let run = run_episode_measured_from(
                    &mut env,
                    &mut Stand,
                    self.spec.seconds,
                    episode_seed,
                    heading,
                    fault_step,
                    &mut break_motors,
                )?;
                (run, 0)
            }
        };
        if full_state {
            let steps = (self.spec.seconds / dt).round();
            physics.push(PhysicsPoint::of(&env, steps * dt));
        }
        Ok(EpisodeRecord {
            physics,
            controller: controller.name().into(),
            damage: damage.to_string(),
            split: split.clone(),
            seed,
            metrics: run.metrics,
            fault_at_s: fault_step.map(|step| (step - 1) as f64 * dt),
            after_fault: run.after,
            failed_plans,
            wall_seconds: began.elapsed().as_secs_f64(),
            identification,
            path: run.path,
        })
    }

    /// Every controller x case x seed, in that order; `on_episode` sees each as it finishes.
    pub fn run(&self, on_episode: &mut dyn FnMut(&EpisodeRecord)) -> Result<Vec<EpisodeRecord>> {
        let mut records = Vec::new();
        for controller in self.controllers() {
            for case in 0..self.cases.len() {
                for &seed in &self.spec.seeds {
                    let record = self.episode(controller, case, seed)?;
                    on_episode(&record);
                    records.push(record);
                }
            }
        }
        Ok(records)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The trot with the front right hip dead, for `seconds`, alone.
    fn trot_with_dead_fr_hip(seconds: f64) -> EvaluateSpec {
        EvaluateSpec {
            controller: ControllerKind::Gait,
            damage: vec![Damage::dead(&[2]).unwrap()],
            seeds: vec![0],
            seconds,
            with_gait: false,
            ..EvaluateSpec::default()
        }
    }

    /// `record` written as `hobble evaluate` writes it, into a new folder.
    fn written(
        spec: &EvaluateSpec,
        record: EpisodeRecord,
    ) -> (tempfile::TempDir, crate::evaluate::EvaluationSummary) {
        let dir = tempfile::tempdir().unwrap();
        let summary = crate::evaluate::EvaluationSummary {
            model: None,
            cases: crate::evaluate::summarise(std::slice::from_ref(&record)),
            spec: spec.clone(),
            episodes: vec![record],
        };
        crate::evaluate::summary::write(dir.path(), &summary).unwrap();
        (dir, summary)
    }

    /// `full_state` keeps the physics before every control step and after the last: the torso's
    /// position in it is the path's, and a fresh robot put in a kept state and stepped with the
    /// trot's action lands on the next kept state.
    #[test]
    fn full_state_keeps_every_step_s_physics() {
        let spec = EvaluateSpec {
            full_state: true,
            ..trot_with_dead_fr_hip(1.0)
        };
        let evaluation = Evaluation::new(spec).unwrap();
        let record = evaluation.episode(ControllerKind::Gait, 0, 0).unwrap();
        assert_eq!(record.physics.len(), 26, "25 control steps and the end");
        assert_eq!(record.metrics.falls, 0);
        for (point, physics) in record.path.iter().zip(&record.physics) {
            assert!((point.t - physics.t).abs() < 1e-9);
            assert_eq!(point.x, physics.qpos[0]);
            assert_eq!(point.y, physics.qpos[1]);
        }
        let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
        env.set_damage(Damage::dead(&[2]).unwrap()).unwrap();
        let k = 10;
        let (before, after) = (&record.physics[k], &record.physics[k + 1]);
        env.set_physics_state(&before.qpos, &before.qvel).unwrap();
        let gait = Gait::for_env(&env).unwrap();
        env.step(&gait.action_at(k as u64)).unwrap();
        let (qpos, _) = env.physics_state();
        for (a, b) in qpos.iter().zip(&after.qpos) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }

        let (dir, summary) = written(&evaluation.spec, record);
        let text = std::fs::read_to_string(dir.path().join("physics.csv")).unwrap();
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        assert_eq!(header.len(), 4 + 15 + 14 + 8);
        assert_eq!((header[4], header[40]), ("qpos0", "health7"));
        assert_eq!(lines.count(), 26);
        // `hobble render` reads it back pose for pose.
        let clips = crate::render::sources::physics_clips(
            &dir.path().join("physics.csv"),
            &crate::render::sources::EpisodeFilter::default(),
            8,
        )
        .unwrap();
        assert_eq!((clips.len(), clips[0].poses.len()), (1, 26));
        assert_eq!(clips[0].poses[7].qpos, summary.episodes[0].physics[7].qpos);
        assert_eq!(clips[0].poses[7].health[2], 0.0);

        // A fault mid-episode shows in the damage kept with each step's physics.
        let spec = EvaluateSpec {
            fault_after_s: Some([0.4, 0.4]),
            ..evaluation.spec.clone()
        };
        let record = Evaluation::new(spec)
            .unwrap()
            .episode(ControllerKind::Gait, 0, 0)
            .unwrap();
        let motor_2: Vec<f64> = record.physics.iter().map(|p| p.health[2]).collect();
        assert_eq!(motor_2[..10], [1.0; 10], "healthy until 0.4 s");
        assert!(motor_2[10..].iter().all(|&h| h == 0.0), "dead from 0.4 s");
    }

    /// With a fault mid-episode the walk after it is measured apart: from the robot's pose at the
    /// fault, for the rest of the episode; the whole episode's distance is the walk before plus
    /// the walk after. Episodes without a fault have no after-fault figures.
    #[test]
    fn a_fault_mid_episode_is_measured_from_the_fault_on() {
        let spec = EvaluateSpec {
            fault_after_s: Some([1.0, 1.0]),
            ..trot_with_dead_fr_hip(3.0)
        };
        let evaluation = Evaluation::new(spec).unwrap();
        let record = evaluation.episode(ControllerKind::Gait, 0, 0).unwrap();
        assert_eq!(record.fault_at_s, Some(1.0));
        let after = record.after_fault.clone().expect("a fault mid-episode");
        assert_eq!(record.metrics.falls, 0, "the trot does not fall in 3 s");
        assert!((after.seconds - 2.0).abs() < 1e-9, "{}", after.seconds);
        let x = |t: f64| {
            record
                .path
                .iter()
                .find(|p| (p.t - t).abs() < 1e-9)
                .expect("a point at every control step")
                .x
        };
        assert!((after.distance_before_first_fall_m - (x(3.0) - x(1.0))).abs() < 1e-9);
        let before = x(1.0) - x(0.0);
        assert!(
            (record.metrics.distance_total_m - before - after.distance_total_m).abs() < 1e-9,
            "whole {} = before {before} + after {}",
            record.metrics.distance_total_m,
            after.distance_total_m
        );
        assert!(
            before.abs() > 0.05,
            "the trot moved before the fault: {before}"
        );

        let (dir, summary) = written(&evaluation.spec, record);
        let case = summary.cases[0].after_fault.as_ref().expect("summarised");
        assert_eq!(case.episodes_without_fall, 1);
        let table = std::fs::read_to_string(dir.path().join("table.md")).unwrap();
        assert!(table.contains("From the fault on"), "{table}");
        let csv = std::fs::read_to_string(dir.path().join("episodes.csv")).unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
        let column = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
        assert_eq!(column("fault_at_s"), "1.0");
        assert_eq!(column("after_fault_falls"), "0");

        let healthy = EvaluateSpec {
            fault_after_s: None,
            ..evaluation.spec.clone()
        };
        let record = Evaluation::new(healthy)
            .unwrap()
            .episode(ControllerKind::Gait, 0, 0)
            .unwrap();
        assert!(record.fault_at_s.is_none() && record.after_fault.is_none());
    }

    /// The episode tells the policy the robot's damage, fault kinds included, as the sim's
    /// damage events tell a planner: at the start, and at each change made before a step.
    #[test]
    fn the_policy_hears_the_damage_at_the_start_and_at_each_change() {
        struct Listening(Vec<(u64, String)>, u64);
        impl Policy for Listening {
            fn act(&mut self, _: &Observation, _: u64) -> Vec<f64> {
                self.1 += 1;
                vec![0.0; 8]
            }
            fn damage_changed(&mut self, damage: &Damage) {
                self.0.push((self.1, damage.to_string()));
            }
        }
        let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
        env.set_damage("5:locked".parse().unwrap()).unwrap();
        let mut policy = Listening(Vec::new(), 0);
        run_episode_with(
            &mut env,
            &mut policy,
            0.4,
            3,
            0.0,
            &mut |step, env| match step {
                4 => env.set_damage("3".parse().unwrap()).unwrap(),
                6 => env.set_damage("3".parse().unwrap()).unwrap(), // the same: no news
                8 => env.set_damage(Damage::none()).unwrap(),
                _ => {}
            },
        )
        .unwrap();
        let heard: Vec<(u64, &str)> = policy.0.iter().map(|(t, d)| (*t, d.as_str())).collect();
        assert_eq!(
            heard,
            [(0, "5:locked"), (3, "3:dead"), (7, "none")],
            "(steps acted before, damage)"
        );
    }
}
