//! The planner as a [`Policy`]: replan from every observation and execute the first action.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::adaptive::{EpisodeModel, StaticModel};
use super::cem::{expected_return_from, CemPlanner, Plan, PlanError, PlannerConfig, ScoredStart};
use super::mirror_frame::{self, Mirrored};
use super::particles::ParticleModel;
use super::reward::{DeadJoints, LeggedReward, Reward, RewardSpec};
use crate::identify::{DamageEstimate, DamageEstimator, IdentifyConfig};
use crate::model::FastEnsemble;
use crate::robot::{GaitLeg, RobotDescription};
use crate::sim::mirror::Mirror;
use crate::sim::{Damage, Gait, MotorFault, Observation, Policy, StateSet};

/// Where the damage vector the model is conditioned on comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum DamageSource {
    /// The simulator's truth, from each observation (the paper).
    #[default]
    True,
    /// The damage estimator's (`identify`), from the transitions alone.
    Estimated,
    /// Always healthy: the model is told nothing.
    None,
}

/// What the planner needs to know of the robot it plans for: its motor count and its open-loop
/// gait (the `trot` prior's legs). From a `RobotDescription` in process, from the sim's
/// RobotSpec on the bus (`bus::codec::RobotShape::planned`).
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedRobot {
    /// For messages.
    pub name: String,
    pub motors: usize,
    pub gait: Vec<GaitLeg>,
    /// The robot's left-right mirror (which motor each motor becomes), when it has one
    /// (`mirror_when_dead` needs it).
    pub mirror: Option<Vec<usize>>,
}

impl From<&RobotDescription> for PlannedRobot {
    fn from(robot: &RobotDescription) -> Self {
        Self {
            name: robot.source_name.clone(),
            motors: robot.motor_count(),
            gait: robot.gait.clone(),
            mirror: robot.mirror.clone(),
        }
    }
}

/// The estimator and the model it scores transitions with.
struct Identification {
    estimator: DamageEstimator,
    model: Arc<FastEnsemble>,
}

/// The robot's mirror the model is consulted through (`plan::mirror_frame`), the damages under
/// which it is (each the sorted set of dead motors, from `mirror_when_dead`), and whether it is
/// now.
struct MirrorFrame {
    mirror: Mirror,
    damages: Vec<Vec<usize>>,
    consulted: bool,
}

/// The model as the planner consults it: through the mirror while `frame` is consulted (the
/// wrapper kept in `slot`), else itself.
fn consulted<'a>(
    model: &'a dyn ParticleModel,
    frame: Option<&'a MirrorFrame>,
    slot: &'a mut Option<Mirrored<'a>>,
) -> Result<&'a dyn ParticleModel, PlanError> {
    match frame.filter(|f| f.consulted) {
        None => Ok(model),
        Some(frame) => Ok(slot.insert(Mirrored::new(model, &frame.mirror)?)),
    }
}

/// Model-predictive control with CEM. The model sees the damage vector from each observation
/// and, as a [`Policy`], every transition of the episode (an adaptive model adapts on them); the
/// reward can be swapped between two plans.
pub struct MpcPolicy {
    planner: CemPlanner,
    model: Box<dyn EpisodeModel>,
    /// Which observation numbers the model sees, from its state length (the paper's 26 when the
    /// length is neither set's: the planner then refuses the state with the lengths).
    state_set: StateSet,
    /// The robot's motor count: the action's and the damage vector's length.
    motors: usize,
    /// The last acted-on state and the action returned for it, until the next observation
    /// completes the transition.
    pending: Option<(Vec<f32>, Vec<f32>)>,
    /// The reward as set, and compiled as in force for the damage ([`RewardSpec::in_force`]).
    reward_spec: RewardSpec,
    reward: LeggedReward,
    /// The gait legs' knee and hip motors, and which kinds of them are dead: a dead knee or hip
    /// changes the reward in force (`RewardSpec::dead_knee`, `RewardSpec::dead_hip`).
    knees: Vec<usize>,
    hips: Vec<usize>,
    dead: DeadJoints,
    control_period: f64,
    /// The feed-forward gait the candidates are residuals around (`prior = "trot"`).
    gait: Option<Gait>,
    /// `None` when the planner's `mirror_when_dead` is empty.
    mirror_frame: Option<MirrorFrame>,
    /// The prior of the plan being made, [H, A] (reused buffer).
    prior: Vec<f32>,
    /// The damage vector the last plan was conditioned on: when it changes, the warm start and
    /// the carried gait modulation (`modulated-trot`) are dropped, since they answered another
    /// condition.
    last_context: Vec<f32>,
    /// The last plan's statistics.
    pub last_plan: Option<Plan>,
    /// Plans that failed (the robot then holds the stand pose for that step).
    pub failed_plans: u64,
    damage_source: DamageSource,
    identification: Option<Identification>,
    /// The estimator's latest estimate (`DamageSource::Estimated`).
    pub last_estimate: Option<DamageEstimate>,
}

impl MpcPolicy {
    /// A planner for `robot` (its gait is the `trot` prior) at the given control period.
    pub fn new(
        config: PlannerConfig,
        model: Arc<dyn ParticleModel + Send>,
        reward: &RewardSpec,
        robot: impl Into<PlannedRobot>,
        control_period: f64,
    ) -> Result<Self, PlanError> {
        Self::adaptive(
            config,
            Box::new(StaticModel(model)),
            reward,
            robot,
            control_period,
        )
    }

    /// With a model that adapts along the episode.
    pub fn adaptive(
        config: PlannerConfig,
        mut model: Box<dyn EpisodeModel>,
        reward: &RewardSpec,
        robot: impl Into<PlannedRobot>,
        control_period: f64,
    ) -> Result<Self, PlanError> {
        let robot: PlannedRobot = robot.into();
        let (action_dim, members, state_dim) = {
            let (particles, _) = model.current()?;
            (
                particles.action_dim(),
                particles.members(),
                particles.state_dim(),
            )
        };
        if action_dim != robot.motors {
            return Err(PlanError::Config(format!(
                "the model acts on {action_dim} motors; {} has {}",
                robot.name, robot.motors
            )));
        }
        let gait = if config.prior.is_trot() {
            Some(
                Gait::for_legs(
                    &robot.name,
                    robot.gait.clone(),
                    robot.motors,
                    control_period,
                )
                .map_err(|e| PlanError::Config(e.to_string()))?,
            )
        } else {
            None
        };
        let mirror_frame = if config.mirror_when_dead.is_empty() {
            None
        } else {
            if let Some(&motor) = config
                .mirror_when_dead
                .iter()
                .flatten()
                .find(|&&m| m >= robot.motors)
            {
                return Err(PlanError::Config(format!(
                    "`mirror_when_dead` names motor {motor}; {} has {} motors",
                    robot.name, robot.motors
                )));
            }
            if config.mirror_when_dead.iter().any(Vec::is_empty) {
                return Err(PlanError::Config(
                    "`mirror_when_dead`: an empty set of motors (the healthy robot is its own mirror image)".into(),
                ));
            }
            let map = robot.mirror.clone().ok_or_else(|| {
                PlanError::Config(format!(
                    "`mirror_when_dead`: {} has no mirror (its sidecar lists no `mirror` pairs)",
                    robot.name
                ))
            })?;
            let mirror = Mirror::of_motors(map).map_err(PlanError::Config)?;
            Mirrored::new(model.current()?.0, &mirror)?;
            let damages = config
                .mirror_when_dead
                .iter()
                .map(|set| {
                    let mut set = set.clone();
                    set.sort_unstable();
                    set.dedup();
                    set
                })
                .collect();
            Some(MirrorFrame {
                mirror,
                damages,
                consulted: false,
            })
        };
        let motors = robot.motors;
        let planner = CemPlanner::new(config, action_dim, members)?;
        let reward_spec = reward.clone();
        let reward = reward
            .in_force(DeadJoints::default())
            .compile(control_period)
            .map_err(PlanError::Config)?;
        Ok(Self {
            planner,
            model,
            state_set: StateSet::of_dim(state_dim, motors).unwrap_or_default(),
            motors,
            pending: None,
            reward_spec,
            reward,
            knees: robot.gait.iter().map(|leg| leg.knee).collect(),
            hips: robot.gait.iter().map(|leg| leg.hip).collect(),
            dead: DeadJoints::default(),
            control_period,
            gait,
            mirror_frame,
            prior: Vec::new(),
            last_context: Vec::new(),
            last_plan: None,
            failed_plans: 0,
            damage_source: DamageSource::True,
            identification: None,
            last_estimate: None,
        })
    }

    /// Conditions the model on `source`. `Estimated` needs the probabilistic ensemble the
    /// estimator scores transitions with (usually the one planned with) and starts at healthy.
    pub fn set_damage_source(
        &mut self,
        source: DamageSource,
        estimator: Option<(Arc<FastEnsemble>, IdentifyConfig)>,
    ) -> Result<(), PlanError> {
        self.identification = match (source, estimator) {
            (DamageSource::Estimated, Some((model, config))) => Some(Identification {
                estimator: DamageEstimator::new(config, vec![1.0; self.motors])
                    .map_err(PlanError::Config)?,
                model,
            }),
            (DamageSource::Estimated, None) => {
                return Err(PlanError::Config(
                    "`damage_source = \"estimated\"` needs an ensemble for the estimator".into(),
                ))
            }
            _ => None,
        };
        self.damage_source = source;
        self.last_estimate = None;
        if source != DamageSource::True {
            // Only the sim's damage has fault kinds (`damage_changed`).
            if let Some(frame) = &mut self.mirror_frame {
                frame.consulted = false;
            }
            if self.dead != DeadJoints::default() {
                self.set_dead_joints(DeadJoints::default())?;
            }
        }
        Ok(())
    }

    /// Records which joints are dead and recompiles the reward set as in force for them.
    fn set_dead_joints(&mut self, dead: DeadJoints) -> Result<(), PlanError> {
        self.dead = dead;
        let spec = self.reward_spec.clone();
        self.set_reward(&spec)
    }

    /// Takes effect at the next plan. The warm start is dropped: it was optimised for the old
    /// reward and would only slow the search for the new one.
    pub fn set_reward(&mut self, spec: &RewardSpec) -> Result<(), PlanError> {
        self.reward = spec
            .in_force(self.dead)
            .compile(self.control_period)
            .map_err(PlanError::Config)?;
        self.reward_spec = spec.clone();
        self.planner.reset();
        Ok(())
    }

    /// The reward the planner scores with now: the one set, as in force for the damage.
    pub fn reward_in_force(&self) -> RewardSpec {
        self.reward_spec.in_force(self.dead)
    }

    /// Whether the reward's `dead_knee` keys are in force (a gait leg's knee is dead and the
    /// reward has them).
    pub fn dead_knee_reward_in_force(&self) -> bool {
        self.dead.knee && self.reward_spec.dead_knee.is_some()
    }

    /// Whether the reward's `dead_hip` keys are in force (a gait leg's hip is dead and the
    /// reward has them).
    pub fn dead_hip_reward_in_force(&self) -> bool {
        self.dead.hip && self.reward_spec.dead_hip.is_some()
    }

    /// Whether the model is consulted through the robot's mirror now: the dead motors are one
    /// of the planner's `mirror_when_dead` sets.
    pub fn consults_mirror(&self) -> bool {
        self.mirror_frame.as_ref().is_some_and(|f| f.consulted)
    }

    /// Replaces the model (e.g. after retraining); the warm start is kept.
    pub fn set_model(&mut self, model: Arc<dyn ParticleModel + Send>) -> Result<(), PlanError> {
        self.planner
            .config()
            .validate(model.members())
            .map_err(PlanError::Config)?;
        self.state_set = StateSet::of_dim(model.state_dim(), self.motors).unwrap_or_default();
        self.model = Box::new(StaticModel(model));
        Ok(())
    }

    /// See [`CemPlanner::advance_warm_start`].
    pub fn advance_warm_start(&mut self, steps: usize) {
        self.planner.advance_warm_start(steps);
    }

    /// Plans from `observation`, made `step` control steps into the episode (the gait prior's
    /// phase).
    pub fn plan(&mut self, observation: &Observation, step: u64) -> Result<Plan, PlanError> {
        let state = self.model_state(observation)?;
        let context = self.context(observation);
        self.prior.clear();
        if let Some(gait) = &self.gait {
            for k in 0..self.planner.config().horizon as u64 {
                self.prior
                    .extend(gait.action_at(step + k).iter().map(|&a| a as f32));
            }
        }
        if context != self.last_context {
            // The warm start, the carried gait modulation and the kept elites were all found for
            // the old condition. After a fault mid-stride the old warm start can hold the search
            // in a crouch the robot never leaves (results/fault-mid-walk: hl_hip dead, 1 of 10
            // fault times stood still for 25 s with it). Dropping it does not prevent the other
            // stall measured there, a dead thigh come to rest on its joint limit.
            self.planner.reset();
            self.planner.forget_gait();
            self.last_context.clone_from(&context);
        }
        let (model, latent) = self.model.current()?;
        let mut mirrored = None;
        let model = consulted(model, self.mirror_frame.as_ref(), &mut mirrored)?;
        self.planner
            .plan_around(model, &self.reward, &state, latent, &context, &self.prior)
    }

    /// What this policy's model expects of `sequence` (`[H, A]`, the actions themselves) from
    /// `observation`, scored as its planner scores a candidate: the reward in force, the model
    /// through the mirror when consulted, its recurrent state (the simulator's physics state, for
    /// one), the damage vector it plans with and the planner's sampled noise; over `particles`
    /// fresh particles ([`expected_return_from`]).
    pub fn expected_return(
        &mut self,
        observation: &Observation,
        sequence: &[f32],
        particles: usize,
        seed: u64,
    ) -> Result<f32, PlanError> {
        self.score(None, observation, sequence, particles, seed)
    }

    /// [`Self::expected_return`] under another `reward` (e.g. the distance covered alone).
    pub fn expected_return_under(
        &mut self,
        reward: &dyn Reward,
        observation: &Observation,
        sequence: &[f32],
        particles: usize,
        seed: u64,
    ) -> Result<f32, PlanError> {
        self.score(Some(reward), observation, sequence, particles, seed)
    }

    /// The reward the planner scores with now, compiled.
    pub fn reward(&self) -> &LeggedReward {
        &self.reward
    }

    fn score(
        &mut self,
        reward: Option<&dyn Reward>,
        observation: &Observation,
        sequence: &[f32],
        particles: usize,
        seed: u64,
    ) -> Result<f32, PlanError> {
        let state = self.model_state(observation)?;
        let context = self.context(observation);
        let config = self.planner.config();
        let noise_scale = config.samples_noise().then_some(config.noise_scale as f32);
        let reward = reward.unwrap_or(&self.reward);
        let (model, latent) = self.model.current()?;
        let start = ScoredStart {
            state: &state,
            latent,
            context: &context,
        };
        let mut mirrored = None;
        let model = consulted(model, self.mirror_frame.as_ref(), &mut mirrored)?;
        expected_return_from(
            model,
            reward,
            &start,
            sequence,
            particles,
            noise_scale,
            seed,
        )
    }

    /// The open-loop trot's actions over the planner's horizon from gait phase `step` (`[H, A]`,
    /// the plan's prior); `None` without a trot prior.
    pub fn trot_sequence(&self, step: u64) -> Option<Vec<f32>> {
        let gait = self.gait.as_ref()?;
        Some(
            (0..self.planner.config().horizon as u64)
                .flat_map(|k| gait.action_at(step + k))
                // As the planner composes a zero residual with its prior.
                .map(|a| (a as f32).clamp(-1.0, 1.0))
                .collect(),
        )
    }

    /// The damage vector the model is conditioned on for `observation`.
    fn context(&self, observation: &Observation) -> Vec<f32> {
        match self.damage_source {
            DamageSource::True => observation.damage.iter().map(|&v| v as f32).collect(),
            DamageSource::Estimated => self
                .last_estimate
                .as_ref()
                .map_or(vec![1.0; self.motors], |e| e.vector.to_vec()),
            DamageSource::None => vec![1.0; self.motors],
        }
    }

    /// The state the model sees in `observation`.
    fn model_state(&self, observation: &Observation) -> Result<Vec<f32>, PlanError> {
        observation
            .model_state(self.state_set)
            .ok_or(PlanError::StateUnavailable(self.state_set))
    }

    /// Tells the model the transition that ends in `observation` (when the policy acted before).
    fn observe(&mut self, observation: &Observation) {
        if let Some((state, action)) = self.pending.take() {
            let Ok(next) = self.model_state(observation) else {
                return;
            };
            if let Err(error) = self.model.observe(&state, &action, &next) {
                tracing::warn!(%error, "the model could not take in the last transition");
            }
            if let Some(id) = &mut self.identification {
                match id
                    .estimator
                    .observe(id.model.as_ref(), &state, &action, &next)
                {
                    Ok(estimate) => self.last_estimate = Some(estimate),
                    Err(error) => {
                        tracing::warn!(%error, "the damage estimator could not take in the last transition")
                    }
                }
            }
        }
    }
}

impl Policy for MpcPolicy {
    fn act(&mut self, observation: &Observation, step: u64) -> Vec<f64> {
        self.observe(observation);
        let action = match self.plan(observation, step) {
            Ok(plan) => {
                let action = plan.action.iter().map(|&a| a as f64).collect();
                self.last_plan = Some(plan);
                action
            }
            Err(error) => {
                self.failed_plans += 1;
                tracing::warn!(%error, "planning failed; holding the stand pose for this step");
                vec![0.0; self.motors]
            }
        };
        self.pending = self
            .model_state(observation)
            .ok()
            .map(|state| (state, action.iter().map(|&v| v as f32).collect()));
        action
    }

    /// With the sim's damage (`DamageSource::True`), a dead knee puts the reward's `dead_knee`
    /// keys in force, and a healed or locked one takes them out (a dead hip its `dead_hip`
    /// keys likewise); dead motors that are one of the
    /// planner's `mirror_when_dead` sets have the model consulted through the mirror. An
    /// estimated damage vector has no fault kinds, and `None` tells the planner nothing: both
    /// keep the reward as set and the model in the robot's frame.
    fn damage_changed(&mut self, damage: &Damage) {
        if self.damage_source != DamageSource::True {
            return;
        }
        if let Some(frame) = &mut self.mirror_frame {
            let consults_mirror =
                mirror_frame::consults_mirror(damage, self.motors, &frame.damages);
            if consults_mirror != frame.consulted {
                frame.consulted = consults_mirror;
                // The warm start was planned with the other frame's predictions.
                self.planner.reset();
                tracing::info!(consults_mirror, "the model's frame follows the damage");
            }
        }
        let any_dead = |motors: &[usize]| {
            motors
                .iter()
                .any(|&m| damage.fault(m) == Some(MotorFault::Dead))
        };
        let dead = DeadJoints {
            knee: any_dead(&self.knees),
            hip: any_dead(&self.hips),
        };
        if dead != self.dead {
            let before = self.reward_in_force();
            match self.set_dead_joints(dead) {
                Ok(()) => {
                    let in_force = self.reward_in_force();
                    if in_force != before {
                        tracing::info!(
                            dead_knee = dead.knee,
                            dead_hip = dead.hip,
                            height_target = ?in_force.height_target,
                            heading_cost = in_force.heading_cost,
                            fall_tilt_deg = in_force.fall_tilt_deg,
                            "the reward in force follows the damage"
                        );
                    }
                }
                // Unreachable: the spec compiled when it was set, and its dead-joint keys were
                // validated with it.
                Err(error) => {
                    tracing::warn!(%error, "the reward for the new damage did not compile")
                }
            }
        }
    }

    fn reset(&mut self, _seed: u64) {
        self.planner.reset();
        self.pending = None;
        self.model.reset();
        // A reset (after a fall) stands the robot up, it does not repair it: the estimate is kept,
        // only the window is forgotten (no transition spans the reset).
        if let Some(id) = &mut self.identification {
            id.estimator.forget_window();
        }
    }
}
