//! `hobble planner`: CEM model-predictive control of one robot over the bus.
//!
//! Two loops, decoupled: the planning thread runs CEM on the newest state with the newest model
//! and leaves a whole action sequence in a slot; the control loop, at a fixed rate, publishes the
//! action of the current plan for the newest state. When a plan is late, control goes on with the
//! previous plan's next action; a plan that finishes more than one control period after its state
//! arrived counts as a deadline miss. In lockstep (with `hobble sim --clock lockstep`) the
//! planning thread answers every state itself and there is no control loop.
//!
//! With `damage_source = "estimated"` a third thread scores every transition of the robot with the
//! served ensemble (`identify::DamageEstimator`), publishes the estimate on
//! `hobble/<robot>/damage_estimate`, and the planning thread conditions the model on it. The sim's
//! damage (its DamageEvents and the vector inside States and Transitions) is then never read.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use prost::Message;
use serde::{Deserialize, Serialize};
use zenoh::Wait;

use super::client::query_robot_spec;
use super::explore::{ExploreConfig, FaultExploration};
use super::mailbox::Mailbox;
use super::sim::Clock;
use super::{announce, runtime, shutdown_signal, spawn_worker, worker_result};
use crate::bus::codec::{
    check_robot, damage_estimate_message, damage_of, observation_of, reward_spec_of, transition_of,
    CheckedTransition, EstimateMeta, RobotShape,
};
use crate::bus::{decode, keys, proto, BusConfig, BusError, Percentiles, ServiceStats, Stamper};
use crate::identify::{DamageEstimator, IdentifyConfig};
use crate::model::{checkpoint, DynamicsModel, FastEnsemble, StateLayout};
use crate::plan::{
    DamageSource, EnsembleParticles, MpcPolicy, Objective, ParticleModel, PlannerConfig, RewardSpec,
};
use crate::sim::{Damage, Observation, Policy};

/// `[planner]` in configs/services.toml.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerServiceConfig {
    pub robot: String,
    /// CEM preset (`walking`: residuals around the trot, inside the 40 ms period on 2 cores;
    /// `realtime-cpu`: joint targets, ~20 ms; `paper`: ~0.9 s).
    pub preset: String,
    /// Keys of the preset to replace (candidates, particles, horizon, iterations, ...).
    pub overrides: Option<toml::Table>,
    /// The damages (sets of motor indices) under which the model is consulted through the
    /// robot's mirror (`PlannerConfig::mirror_when_dead`; replaces the preset's and the
    /// overrides'). Default: the shipped quadruped checkpoint's
    /// (`plan::mirror_frame::shipped_quadruped_mirror_when_dead`); `[]` for another model.
    pub mirror_when_dead: Vec<Vec<usize>>,
    /// Control loop rate, Hz (the sim's control period is 0.04 s: 25 Hz).
    pub control_hz: f64,
    /// Must match the sim's clock.
    pub clock: Clock,
    /// The reward at start; `hobble reward` changes it at run time.
    pub reward: RewardSpec,
    /// Load the model from this checkpoint at start instead of asking the model-server.
    pub checkpoint: Option<PathBuf>,
    /// Seconds between asks for `hobble/model/latest` while the planner has no model.
    pub model_query_period_s: f64,
    /// Adds this much to every plan: makes the planner artificially slow (tests, benchmarks).
    pub plan_delay_ms: u64,
    /// The control loop ticks this long after a state arrives (the loop keeps its fixed rate and
    /// re-aligns its phase when the sim's clock drifts); a plan started on that state and not
    /// done by then is waited for up to `plan_wait_ms`. Negative: free-running, no alignment.
    pub control_phase_ms: f64,
    /// A tick whose state's own plan is not done yet waits up to this long for it, then sends
    /// the previous plan's next action. The sim applies the action answering a state at its next
    /// step, one period after the state, so a plan done within that period acts exactly as in
    /// lockstep; without the wait a plan that missed the tick by a few milliseconds (the walking
    /// preset's p50 is ~30 ms against a 20 ms phase) gave way to one planned a period earlier.
    /// `control_phase_ms` + this should leave a few ms of the period for delivery. 0: no wait.
    pub plan_wait_ms: f64,
    /// The damage vector the model is conditioned on: the sim's, from each State (`true`, the
    /// paper); the planner's own estimate from the robot's transitions (`estimated`); or always
    /// healthy (`none`).
    pub damage_source: DamageSource,
    /// `estimated`: the estimator's candidates and change test.
    pub identify: IdentifyConfig,
    /// After each new damage the sim reports, add smooth noise to the commands for a while, so
    /// that the model-server's stream shows the damaged robot's response around the plan
    /// (`services::explore`). Off by default (`seconds = 0`).
    pub explore: ExploreConfig,
}

impl Default for PlannerServiceConfig {
    fn default() -> Self {
        Self {
            robot: "r0".into(),
            preset: "walking".into(),
            overrides: None,
            mirror_when_dead: crate::plan::mirror_frame::shipped_quadruped_mirror_when_dead(),
            control_hz: 25.0,
            clock: Clock::Realtime,
            reward: RewardSpec::walking(Objective::walking()),
            checkpoint: None,
            model_query_period_s: 1.0,
            plan_delay_ms: 0,
            control_phase_ms: 20.0,
            plan_wait_ms: 14.0,
            damage_source: DamageSource::True,
            identify: IdentifyConfig::default(),
            explore: ExploreConfig::default(),
        }
    }
}

impl PlannerServiceConfig {
    pub fn planner_config(&self) -> Result<PlannerConfig> {
        let mut config = PlannerConfig::resolve(Some(&self.preset), self.overrides.as_ref())
            .map_err(|e| anyhow!("[planner] {e}"))?;
        config.mirror_when_dead.clone_from(&self.mirror_when_dead);
        Ok(config)
    }

    fn validate(&self) -> Result<()> {
        keys::validate_name("robot id", &self.robot)
            .map_err(|e| anyhow!("[planner] robot: {e}"))?;
        if !(self.control_hz.is_finite() && self.control_hz > 0.0 && self.control_hz <= 1000.0) {
            return Err(anyhow!(
                "[planner] control_hz must lie in (0, 1000], got {}",
                self.control_hz
            ));
        }
        if !(self.model_query_period_s.is_finite() && self.model_query_period_s > 0.0) {
            return Err(anyhow!("[planner] model_query_period_s must be positive"));
        }
        self.reward
            .validate()
            .map_err(|e| anyhow!("[planner] reward: {e}"))?;
        if !(self.control_phase_ms.is_finite() && self.control_phase_ms * self.control_hz < 1000.0)
        {
            return Err(anyhow!(
                "[planner] control_phase_ms must be finite and shorter than a control period"
            ));
        }
        if !(self.plan_wait_ms.is_finite()
            && self.plan_wait_ms >= 0.0
            && (self.control_phase_ms.max(0.0) + self.plan_wait_ms) * self.control_hz < 1000.0)
        {
            return Err(anyhow!(
                "[planner] plan_wait_ms must be non-negative, and with control_phase_ms shorter than a control period"
            ));
        }
        self.identify
            .validate()
            .map_err(|e| anyhow!("[planner.identify] {e}"))?;
        self.explore
            .validate()
            .map_err(|e| anyhow!("[planner.explore] {e}"))?;
        self.planner_config()?;
        Ok(())
    }
}

/// A state as the planner received it.
#[derive(Debug, Clone)]
pub struct ReceivedState {
    pub sequence: u64,
    pub episode: u64,
    /// Control steps since the episode began (the gait prior's phase).
    pub episode_step: u64,
    pub observation: Observation,
    pub arrived: Instant,
}

/// The newest finished plan: actions for states `state_sequence`, `state_sequence + 1`, ...
#[derive(Debug, Clone, PartialEq)]
pub struct CurrentPlan {
    pub state_sequence: u64,
    pub episode: u64,
    pub actions: Vec<Vec<f64>>,
    pub model_version: u64,
}

/// What the control loop publishes for one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlDecision {
    pub commands: Vec<f64>,
    /// How many steps into its plan (0: the plan was made from the newest state).
    pub offset: u64,
    /// The plan ran out: its last action is held.
    pub beyond_horizon: bool,
}

/// The action for state `newest` from `plan` (made from an older or the same state).
pub fn control_decision(plan: &CurrentPlan, newest: u64) -> ControlDecision {
    let offset = newest.saturating_sub(plan.state_sequence);
    let last = plan.actions.len().saturating_sub(1);
    let index = (offset as usize).min(last);
    ControlDecision {
        commands: plan.actions.get(index).cloned().unwrap_or_default(),
        offset,
        beyond_horizon: offset as usize > last,
    }
}

/// How far (seconds, in [-period/2, period/2)) a tick at `since_arrival` seconds after the newest
/// state's arrival is from the wanted `phase` after it.
pub fn phase_error(since_arrival: f64, phase: f64, period: f64) -> f64 {
    (since_arrival - phase + period / 2.0).rem_euclid(period) - period / 2.0
}

/// Phase errors below this are left alone (scheduling noise).
const PHASE_TOLERANCE_S: f64 = 0.003;

/// No model-server publishes 2^53 models: a larger version is forged or corrupt, and accepting
/// it would make every later honest update look old.
pub const MAX_MODEL_VERSION: u64 = 1 << 53;
/// A model-server's epoch is its start time (unix ms): one more than an hour ahead of this
/// planner's clock is forged or from a broken clock, and would hide every later epoch.
pub const MAX_EPOCH_AHEAD_MS: u64 = 3_600_000;

/// Whether `update` replaces the model held, `held` = (epoch, version) (None: no model yet).
/// Updates are ordered by epoch, then version: a model-server restarted on an empty folder (a
/// new epoch, versions from 1) is heard; within an epoch only a newer version counts. Versions and
/// epochs no honest model-server can send are refused with an error.
pub fn update_is_newer(
    held: Option<(u64, u64)>,
    update: &proto::ModelUpdate,
    now_ms: u64,
) -> Result<bool, BusError> {
    if update.version > MAX_MODEL_VERSION {
        return Err(BusError::Invalid(format!(
            "model version {} is beyond any model-server's count (at most 2^53)",
            update.version
        )));
    }
    if update.epoch > now_ms.saturating_add(MAX_EPOCH_AHEAD_MS) {
        return Err(BusError::Invalid(format!(
            "model epoch {} ms is more than an hour ahead of this planner's clock ({now_ms} ms)",
            update.epoch
        )));
    }
    Ok(held.is_none_or(|held| (update.epoch, update.version) > held))
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// A model ready for planning, with the epoch and version the model-server gave it.
#[derive(Clone)]
pub struct VersionedModel {
    /// The publishing model-server's epoch (0: a checkpoint loaded from a file).
    pub epoch: u64,
    pub version: u64,
    pub particles: Arc<dyn ParticleModel + Send>,
    /// The same ensemble, for the damage estimator's likelihoods.
    pub ensemble: Arc<FastEnsemble>,
    /// The sizes it predicts, checked against the robot's spec.
    pub layout: StateLayout,
}

/// Decodes a ModelUpdate's checkpoint and checks that it fits hobble's quadruped and `planner`
/// (its particles must be a multiple of the ensemble's members): a model the planner could not
/// plan with is refused here, and the served one stays.
pub fn model_of_update(
    update: &proto::ModelUpdate,
    planner: &PlannerConfig,
) -> Result<VersionedModel, BusError> {
    let model = checkpoint::from_bytes(&update.checkpoint).map_err(|e| {
        BusError::Invalid(format!(
            "checkpoint of model version {}: {e}",
            update.version
        ))
    })?;
    let mut model = versioned(model, update.version)?;
    model.epoch = update.epoch;
    planner.validate(model.particles.members()).map_err(|e| {
        BusError::Invalid(format!(
            "model version {} does not fit the planner: {e}",
            update.version
        ))
    })?;
    Ok(model)
}

fn versioned(model: DynamicsModel, version: u64) -> Result<VersionedModel, BusError> {
    // Any robot's model, of the paper's state: one damage number per motor, and a state of
    // 10 + 2 x motors. A model of `StateSet::AngularVelocity` is refused here: the State message
    // carries the angular velocity, but the replay store and the model-server's retraining keep
    // the paper's numbers only. Whether the model fits the robot on the bus is the RobotSpec's to
    // say (`offer_model`, the planning loop).
    let got = &model.layout;
    let motors = got.action_dim;
    let paper = crate::sim::StateSet::Paper.dim(motors);
    if (got.state_dim, got.context_dim) != (paper, motors) {
        return Err(BusError::Invalid(format!(
            "the model predicts {} state / {} action / {} damage numbers; a {motors}-motor robot's model on the bus has {paper} / {motors} / {motors} (the services train and serve models of the paper's state only)",
            got.state_dim, got.action_dim, got.context_dim
        )));
    }
    let ensemble = FastEnsemble::from_model(&model);
    Ok(VersionedModel {
        layout: model.layout.clone(),
        epoch: 0,
        version,
        particles: Arc::new(EnsembleParticles::new(ensemble.clone())),
        ensemble: Arc::new(ensemble),
    })
}

/// What a subscription does with each payload; an error is counted and the message dropped.
type Handler = Box<dyn Fn(&[u8]) -> Result<(), BusError> + Send + Sync>;

/// Shared between the bus tasks, the planning thread and the control loop.
struct Shared {
    config: PlannerServiceConfig,
    states: Mailbox<ReceivedState>,
    models: Mailbox<VersionedModel>,
    rewards: Mailbox<RewardSpec>,
    /// The sim's damage, with its faults' kinds, put when it changes: the warm start belongs to
    /// the old robot, and a dead knee changes the reward in force (`RewardSpec::in_force`).
    damage_changes: Mailbox<Damage>,
    /// `estimated`: the estimator's held damage vector, put when it changes.
    estimates: Mailbox<Vec<f64>>,
    plans: Mailbox<CurrentPlan>,
    stats: Arc<ServiceStats>,
    plan_latency: Mutex<(Percentiles, Percentiles)>,
    /// Serialises model offers, so that an older version can never replace a newer one.
    model_swap: Mutex<()>,
    /// ModelUpdates from the bus waiting to be decoded: the newest only (a burst costs one load).
    pending_updates: Mailbox<proto::ModelUpdate>,
    /// The preset with its overrides, checked at start.
    planner_config: PlannerConfig,
    /// The robot as its sim describes it (`hobble/<robot>/spec`), once it has answered.
    robot_spec: Mailbox<RobotShape>,
    stop: AtomicBool,
}

pub fn run(config: PlannerServiceConfig, bus: BusConfig) -> Result<()> {
    config.validate()?;
    let initial = match &config.checkpoint {
        Some(path) => {
            let model = checkpoint::load(path)
                .with_context(|| format!("[planner] checkpoint {}", path.display()))?;
            Some(
                versioned(model, 0)
                    .map_err(|e| anyhow!("[planner] checkpoint {}: {e}", path.display()))?,
            )
        }
        None => None,
    };
    runtime()?.block_on(serve(config, bus, initial))
}

async fn serve(
    config: PlannerServiceConfig,
    bus: BusConfig,
    initial: Option<VersionedModel>,
) -> Result<()> {
    let robot = config.robot.clone();
    let instance = format!("planner-{robot}");
    let session = bus.open().await?;
    let stats = Arc::new(ServiceStats::new("planner", &instance, &robot));
    let shared = Arc::new(Shared {
        config: config.clone(),
        states: Mailbox::new(),
        models: Mailbox::new(),
        rewards: Mailbox::new(),
        damage_changes: Mailbox::new(),
        estimates: Mailbox::new(),
        plans: Mailbox::new(),
        stats: stats.clone(),
        plan_latency: Mutex::new((Percentiles::new(500), Percentiles::new(500))),
        model_swap: Mutex::new(()),
        pending_updates: Mailbox::new(),
        planner_config: config.planner_config()?,
        robot_spec: Mailbox::new(),
        stop: AtomicBool::new(false),
    });
    shared.rewards.put(config.reward.clone());
    if let Some(model) = initial {
        shared.models.put(model);
    }

    let subscribe = |key: String, handle: Handler| {
        let (session, stats) = (session.clone(), stats.clone());
        async move {
            let k = key.clone();
            session
                .declare_subscriber(&key)
                .callback(move |sample| {
                    if let Err(e) = handle(&sample.payload().to_bytes()) {
                        stats.reject(&k, &e);
                    }
                })
                .await
                .map_err(|e| anyhow!("subscribing to {key}: {e}"))
        }
    };
    let _state_subscriber = {
        let (shared, robot) = (shared.clone(), robot.clone());
        subscribe(
            keys::state(&robot),
            Box::new(move |bytes| {
                let message: proto::State = decode(bytes)?;
                check_robot(&message.robot_id, &robot)?;
                let observation = observation_of(&message)?;
                let sequence = message.header.as_ref().map_or(0, |h| h.sequence);
                shared.stats.incr("states_received");
                shared.states.put(ReceivedState {
                    sequence,
                    episode: message.episode,
                    episode_step: message.episode_step,
                    observation,
                    arrived: Instant::now(),
                });
                Ok(())
            }),
        )
        .await?
    };
    // Estimated or no damage: the sim's damage events are not listened to.
    let _damage_subscriber = if config.damage_source != DamageSource::True {
        None
    } else {
        let (shared, robot) = (shared.clone(), robot.clone());
        let subscriber = subscribe(
            keys::damage(&robot),
            Box::new(move |bytes| {
                let message: proto::DamageEvent = decode(bytes)?;
                check_robot(&message.robot_id, &robot)?;
                let damage = damage_of(&message)?;
                if message.cause == "periodic" {
                    tracing::debug!(damage = %damage, "damage event repeated");
                } else {
                    tracing::info!(damage = %damage, cause = message.cause, "damage event");
                }
                shared.damage_changes.put(damage);
                Ok(())
            }),
        )
        .await?;
        Some(subscriber)
    };
    // The estimator's input: every transition, through a bounded queue (a full queue drops and
    // counts; the estimate then misses one transition of its window, nothing else).
    let (transitions_in, transitions_out) =
        sync_channel::<(CheckedTransition, u64)>(TRANSITION_QUEUE);
    let _transition_subscriber = if config.damage_source != DamageSource::Estimated {
        None
    } else {
        let (shared, robot) = (shared.clone(), robot.clone());
        let subscriber = subscribe(
            keys::transition(&robot),
            Box::new(move |bytes| {
                let message: proto::Transition = decode(bytes)?;
                check_robot(&message.robot_id, &robot)?;
                let transition = transition_of(&message)?;
                let next_sequence = message
                    .next_state
                    .as_ref()
                    .and_then(|s| s.header.as_ref())
                    .map_or(0, |h| h.sequence);
                match transitions_in.try_send((transition, next_sequence)) {
                    Ok(()) => shared.stats.incr("transitions_received"),
                    Err(TrySendError::Full(_)) => shared.stats.incr("transitions_dropped"),
                    Err(TrySendError::Disconnected(_)) => {}
                }
                Ok(())
            }),
        )
        .await?;
        Some(subscriber)
    };
    let _reward_subscriber = {
        let (shared, robot) = (shared.clone(), robot.clone());
        let period = 1.0 / config.control_hz;
        subscribe(
            keys::reward(&robot),
            Box::new(move |bytes| {
                let message: proto::RewardSpec = decode(bytes)?;
                if !message.robot_id.is_empty() {
                    check_robot(&message.robot_id, &robot)?;
                }
                let spec = reward_spec_of(&message)?;
                spec.compile(period).map_err(BusError::Invalid)?;
                tracing::info!(reward = ?spec, "new reward");
                shared.stats.incr("reward_changes");
                shared.rewards.put(spec);
                Ok(())
            }),
        )
        .await?
    };
    let _model_subscriber = {
        let shared = shared.clone();
        subscribe(
            keys::MODEL_UPDATE.into(),
            Box::new(move |bytes| {
                let update: proto::ModelUpdate = decode(bytes)?;
                // Loading a checkpoint takes tens of ms: not on zenoh's receive thread, which
                // also delivers the states, but on the one loader thread.
                shared.pending_updates.put(update);
                Ok(())
            }),
        )
        .await?
    };

    let _token = announce(&session, stats.clone(), Duration::from_secs(1)).await?;
    let action_publisher = session
        .declare_publisher(keys::action(&robot))
        .express(true)
        .await
        .map_err(|e| anyhow!("declaring the action publisher: {e}"))?;
    let action_publisher = Arc::new(action_publisher);

    // Ask the model-server until a model is here (a ModelUpdate may also arrive first).
    {
        let (shared, session) = (shared.clone(), session.clone());
        tokio::spawn(async move {
            let period = Duration::from_secs_f64(shared.config.model_query_period_s);
            while shared.models.latest().is_none() && !shared.stop.load(Ordering::Relaxed) {
                match session.get(keys::MODEL_LATEST).timeout(period).await {
                    Ok(replies) => {
                        while let Ok(reply) = replies.recv_async().await {
                            let result = match reply.result() {
                                Ok(sample) => decode(&sample.payload().to_bytes())
                                    .and_then(|update| offer_model(&shared, update)),
                                Err(e) => Err(BusError::Invalid(format!(
                                    "model-server replied with an error: {}",
                                    String::from_utf8_lossy(&e.payload().to_bytes())
                                ))),
                            };
                            if let Err(e) = result {
                                shared.stats.reject(keys::MODEL_LATEST, &e);
                            }
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "asking for the latest model failed"),
                }
                if shared.models.latest().is_none() {
                    tracing::info!("no model yet: waiting for the model-server");
                    tokio::time::sleep(period).await;
                }
            }
        });
    }

    // Ask the sim which robot it simulates until it answers: models are then checked against
    // the robot's sizes, not against this build's constants.
    {
        let (shared, session, robot) = (shared.clone(), session.clone(), robot.clone());
        tokio::spawn(async move {
            let period = Duration::from_secs_f64(shared.config.model_query_period_s);
            while !shared.stop.load(Ordering::Relaxed) {
                match query_robot_spec(&session, &robot, period).await {
                    Ok(shape) => {
                        tracing::info!(
                            source = shape.source,
                            motors = shape.motors(),
                            state_dim = shape.state_dim,
                            "robot spec"
                        );
                        shared.stats.set("robot_motors", shape.motors() as f64);
                        shared.robot_spec.put(shape);
                        break;
                    }
                    Err(e) => {
                        tracing::info!(error = %e, "no robot spec yet: waiting for the sim");
                        tokio::time::sleep(period).await;
                    }
                }
            }
        });
    }

    let _loader = {
        let shared = shared.clone();
        spawn_worker("model-loader", move || {
            let mut seen = 0;
            while !shared.stop.load(Ordering::Relaxed) {
                let Some((version, update)) = shared
                    .pending_updates
                    .wait_newer(seen, Duration::from_millis(100))
                else {
                    continue;
                };
                seen = version;
                if let Err(e) = offer_model(&shared, update) {
                    shared.stats.reject(keys::MODEL_UPDATE, &e);
                }
            }
            Ok(())
        })?
    };

    tracing::info!(robot, preset = config.preset, clock = ?config.clock, control_hz = config.control_hz, "planner running");
    let mut planning = {
        let (shared, publisher) = (shared.clone(), action_publisher.clone());
        spawn_worker("planning", move || planning_loop(&shared, &publisher))?
    };
    let control = (config.clock == Clock::Realtime)
        .then(|| tokio::spawn(control_loop(shared.clone(), action_publisher.clone())));
    let mut identification = match config.damage_source {
        DamageSource::Estimated => {
            let publisher = session
                .declare_publisher(keys::damage_estimate(&robot))
                .await
                .map_err(|e| anyhow!("declaring the damage estimate publisher: {e}"))?;
            let shared = shared.clone();
            spawn_worker("identify", move || {
                identify_loop(&shared, &transitions_out, &publisher)
            })?
        }
        // No estimator: a receiver whose sender is already gone. The select! branch below is off
        // unless the damage is estimated, so it is never polled.
        _ => tokio::sync::oneshot::channel().1,
    };
    tokio::select! {
        _ = shutdown_signal() => {}
        result = &mut planning => {
            worker_result(result, "planning")?;
            return Err(anyhow!("the planning thread stopped"));
        }
        result = &mut identification, if config.damage_source == DamageSource::Estimated => {
            worker_result(result, "identify")?;
            return Err(anyhow!("the identify thread stopped"));
        }
    }
    shared.stop.store(true, Ordering::Relaxed);
    if let Some(control) = control {
        control.abort();
    }
    // Not waiting for a plan in progress (a paper-preset plan takes ~1 s): nothing of it is kept.
    drop(planning);
    session
        .close()
        .await
        .map_err(|e| anyhow!("closing the session: {e}"))?;
    Ok(())
}

fn offer_model(shared: &Shared, update: proto::ModelUpdate) -> Result<(), BusError> {
    let _one_at_a_time = shared.model_swap.lock().unwrap_or_else(|p| p.into_inner());
    let held = shared.models.latest().map(|(_, m)| (m.epoch, m.version));
    if !update_is_newer(held, &update, unix_ms())? {
        shared.stats.incr("model_updates_ignored");
        return Ok(());
    }
    let model = model_of_update(&update, &shared.planner_config)?;
    if let Some((_, shape)) = shared.robot_spec.latest() {
        shape
            .check_model(&model.layout)
            .map_err(|e| BusError::Invalid(format!("model version {}: {e}", update.version)))?;
    }
    tracing::info!(
        epoch = update.epoch,
        version = update.version,
        mse = update.validation.as_ref().map(|v| v.mse),
        "new model"
    );
    shared.stats.incr("model_updates");
    shared.stats.set("model_version", update.version as f64);
    shared.models.put(model);
    Ok(())
}

/// A plan's action sequence ([H, motors], flat) as one action per step.
fn actions_of(sequence: &[f32], motors: usize) -> Vec<Vec<f64>> {
    sequence
        .chunks_exact(motors.max(1))
        .map(|a| a.iter().map(|&v| v as f64).collect())
        .collect()
}

fn planning_loop(shared: &Shared, publisher: &zenoh::pubsub::Publisher<'static>) -> Result<()> {
    let planner_config = shared.planner_config.clone();
    let period = 1.0 / shared.config.control_hz;
    let deadline = Duration::from_secs_f64(period);
    let lockstep = shared.config.clock == Clock::Lockstep;
    let mut stamper = Stamper::new(format!("planner-{}", shared.config.robot));
    let (mut policy, mut model_seen, mut reward_seen, mut damage_seen, mut state_seen) =
        (None::<MpcPolicy>, 0, 0, 0, 0);
    let mut model_version = 0;
    let mut estimate_seen = 0;
    let mut last_planned: Option<(u64, u64)> = None;
    let mut model_layout: Option<StateLayout> = None;
    let mut damage_in_force: Option<Damage> = None;
    let mut exploration =
        FaultExploration::new(shared.config.explore.clone(), shared.config.control_hz);
    // The robot's spec once the sim has answered, and whether the installed model fits it:
    // decided when either changes, not on every state.
    let (mut robot, mut spec_seen, mut misfit) = (None::<RobotShape>, 0, None::<String>);
    while !shared.stop.load(Ordering::Relaxed) {
        let Some((version, mut state)) = shared
            .states
            .wait_newer(state_seen, Duration::from_millis(100))
        else {
            continue;
        };
        state_seen = version;
        // The damage the model is told: the State's (the sim's truth), the estimate, or none.
        match shared.config.damage_source {
            DamageSource::True => {}
            DamageSource::Estimated => {
                let healthy = vec![1.0; state.observation.motor_count()];
                state.observation.damage = shared
                    .estimates
                    .latest()
                    .map_or(healthy, |(_, vector)| vector)
            }
            DamageSource::None => {
                state.observation.damage = vec![1.0; state.observation.motor_count()]
            }
        }
        // The robot the sim announced: its motors and gait are what the planner plans for, so
        // nothing is planned before it is known; a new spec (another robot) starts the planner
        // afresh with the model it has.
        if let Some((v, shape)) = shared.robot_spec.wait_newer(spec_seen, Duration::ZERO) {
            spec_seen = v;
            if robot
                .as_ref()
                .is_some_and(|known| known.planned() != shape.planned())
            {
                // A fresh planner has seen no model and no damage event yet.
                policy = None;
                model_seen = 0;
                damage_seen = 0;
                damage_in_force = None;
            }
            misfit = model_layout
                .as_ref()
                .and_then(|layout| shape.check_model(layout).err());
            if let Some(e) = policy.as_ref().and(misfit.as_ref()) {
                tracing::error!(error = %e, "not planning: the model does not fit the robot");
            }
            robot = Some(shape);
        }
        let Some(shape) = robot.as_ref() else {
            shared.stats.incr("states_without_robot_spec");
            continue;
        };
        if let Some((v, model)) = shared.models.latest().filter(|(v, _)| *v > model_seen) {
            model_seen = v;
            // `offer_model` checked the fit; should a model still be refused here, the planner
            // goes on with the one it has (or waits for another) instead of stopping.
            let installed = match policy.as_mut() {
                Some(p) => p.set_model(model.particles.clone()),
                None => {
                    let reward = shared.rewards.latest().map(|(_, r)| r).unwrap_or_default();
                    MpcPolicy::new(
                        planner_config.clone(),
                        model.particles.clone(),
                        &reward,
                        shape.planned(),
                        period,
                    )
                    .map(|p| {
                        policy = Some(p);
                        reward_seen = shared.rewards.latest().map_or(0, |(v, _)| v);
                    })
                }
            };
            match installed {
                Ok(()) => {
                    model_version = model.version;
                    misfit = shape.check_model(&model.layout).err();
                    model_layout = Some(model.layout.clone());
                    if let Some(e) = &misfit {
                        tracing::error!(error = %e, "not planning: the model does not fit the robot");
                    }
                }
                Err(e) => {
                    shared.stats.incr("models_refused");
                    tracing::warn!(error = %e, version = model.version, "model refused by the planner; keeping the one in use");
                }
            }
        }
        let Some(policy) = policy.as_mut() else {
            shared.stats.incr("states_without_model");
            continue;
        };
        // A model that does not fit the robot its sim announced plans nothing (a checkpoint
        // loaded before the spec arrived; updates are refused in `offer_model`).
        if misfit.is_some() {
            shared.stats.incr("states_model_misfits_robot");
            continue;
        }
        if let Some((v, reward)) = shared.rewards.latest().filter(|(v, _)| *v > reward_seen) {
            reward_seen = v;
            if let Err(e) = policy.set_reward(&reward) {
                tracing::warn!(error = %e, "reward refused by the planner");
            }
        }
        match last_planned {
            Some((episode, _)) if episode != state.episode => policy.reset(state.episode),
            Some((_, sequence)) if state.sequence > sequence + 1 => {
                policy.advance_warm_start((state.sequence - sequence - 1) as usize)
            }
            _ => {}
        }
        if let Some((v, damage)) = shared
            .damage_changes
            .latest()
            .filter(|(v, _)| *v > damage_seen)
        {
            damage_seen = v;
            // The sim repeats its damage event every second: only a damage other than the one
            // in force changes anything.
            if damage_in_force.as_ref() != Some(&damage) {
                policy.damage_changed(&damage);
                policy.reset(state.episode);
                if exploration.damage_changed(&damage, state.observation.motor_count()) {
                    tracing::info!(damage = %damage, seconds = shared.config.explore.seconds, std = shared.config.explore.std, "exploring around the plan under the new damage");
                }
                shared.stats.set(
                    "reward_dead_knee",
                    f64::from(u8::from(policy.dead_knee_reward_in_force())),
                );
                shared.stats.set(
                    "reward_dead_hip",
                    f64::from(u8::from(policy.dead_hip_reward_in_force())),
                );
                shared.stats.set(
                    "model_mirrored",
                    f64::from(u8::from(policy.consults_mirror())),
                );
                damage_in_force = Some(damage);
            }
        }
        if let Some((v, _)) = shared
            .estimates
            .latest()
            .filter(|(v, _)| *v > estimate_seen)
        {
            estimate_seen = v;
            policy.reset(state.episode);
        }
        if shared.config.plan_delay_ms > 0 {
            std::thread::sleep(Duration::from_millis(shared.config.plan_delay_ms));
        }
        let plan = match policy.plan(&state.observation, state.episode_step) {
            Ok(plan) => plan,
            Err(e) => {
                shared.stats.incr("plan_errors");
                tracing::warn!(error = %e, sequence = state.sequence, "planning failed");
                continue;
            }
        };
        last_planned = Some((state.episode, state.sequence));
        let finished = Instant::now();
        let age = finished.duration_since(state.arrived);
        shared.stats.incr("plans");
        if age > deadline {
            shared.stats.incr("deadline_misses");
        }
        {
            let mut latency = shared
                .plan_latency
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            latency.0.push(plan.seconds * 1e3);
            latency.1.push(age.as_secs_f64() * 1e3);
            for (name, p) in [("plan_ms", &latency.0), ("state_to_plan_ms", &latency.1)] {
                shared
                    .stats
                    .set(&format!("{name}_p50"), p.quantile(0.5).unwrap_or(0.0));
                shared
                    .stats
                    .set(&format!("{name}_p99"), p.quantile(0.99).unwrap_or(0.0));
            }
        }
        let mut current = CurrentPlan {
            state_sequence: state.sequence,
            episode: state.episode,
            actions: actions_of(&plan.sequence, plan.action.len()),
            model_version,
        };
        // The plan's warm start keeps the unperturbed sequence; only the commands explore.
        if exploration.perturb(&mut current.actions) {
            shared.stats.incr("explored_plans");
            if !exploration.exploring() {
                tracing::info!("exploration after the fault done");
            }
        }
        if lockstep {
            let decision = control_decision(&current, state.sequence);
            count_published(
                shared,
                publisher
                    .put(action_message(
                        shared,
                        &mut stamper,
                        &current,
                        state.sequence,
                        decision.commands,
                    ))
                    .wait(),
            );
        }
        shared.plans.put(current);
    }
    Ok(())
}

/// The control loop stops publishing when the newest state arrived more than this many control
/// periods ago (the sim's `MAX_ACTION_AGE_STEPS`).
const STALE_STATE_PERIODS: u32 = 3;

/// Transitions waiting for the estimator (4 s of robot time).
const TRANSITION_QUEUE: usize = 100;

/// `estimated`: scores each transition with the served ensemble, keeps the estimate, publishes it.
/// The transitions' own damage vectors (the sim's truth) are never read.
fn identify_loop(
    shared: &Shared,
    transitions: &Receiver<(CheckedTransition, u64)>,
    publisher: &zenoh::pubsub::Publisher<'static>,
) -> Result<()> {
    // Checked now; made for the robot's motor count when its first transition arrives (and made
    // again, healthy, should the robot change).
    shared
        .config
        .identify
        .validate()
        .map_err(|e| anyhow!("[planner.identify] {e}"))?;
    let mut estimator: Option<DamageEstimator> = None;
    let mut stamper = Stamper::new(format!("planner-{}", shared.config.robot));
    let period = 1.0 / shared.config.control_hz;
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let mut last: Option<(u64, u64)> = None;
    while !shared.stop.load(Ordering::Relaxed) {
        let (transition, next_sequence) = match transitions.recv_timeout(Duration::from_millis(100))
        {
            Ok(received) => received,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => continue,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let Some((_, model)) = shared.models.latest() else {
            shared.stats.incr("transitions_without_model");
            continue;
        };
        let motors = transition.motor_count();
        if estimator.as_ref().is_none_or(|e| e.motor_count() != motors) {
            estimator = Some(
                DamageEstimator::new(shared.config.identify.clone(), vec![1.0; motors])
                    .map_err(|e| anyhow!("[planner.identify] {e}"))?,
            );
            last = None;
        }
        let estimator = estimator.as_mut().expect("made above");
        // No transition spans a reset or a gap: the window starts again (the estimate is kept).
        if last.is_some_and(|(episode, step)| {
            episode != transition.episode || transition.step != step + 1
        }) {
            estimator.forget_window();
        }
        last = Some((transition.episode, transition.step));
        let estimate = match estimator.observe(
            model.ensemble.as_ref(),
            &f32s(&transition.state.state),
            &f32s(&transition.action),
            &f32s(&transition.next.state),
        ) {
            Ok(estimate) => estimate,
            Err(error) => {
                shared.stats.incr("estimate_errors");
                tracing::warn!(%error, "the damage estimator could not score a transition");
                continue;
            }
        };
        let vector: Vec<f64> = estimate.vector.iter().map(|&v| v as f64).collect();
        if estimate.changed || shared.estimates.latest().is_none() {
            if estimate.changed {
                shared.stats.incr("damage_estimate_changes");
                tracing::info!(estimate = %crate::sim::Damage::from_health_vector(&vector), margin_nats = estimate.margin, "damage estimate changed");
            }
            shared.estimates.put(vector);
        }
        shared
            .stats
            .set("damage_estimate_margin_nats", estimate.margin);
        let meta = EstimateMeta {
            state_sequence: next_sequence,
            since_change_s: estimate.steps_since_change as f64 * period,
            model_version: model.version,
        };
        let message =
            damage_estimate_message(stamper.header(), &shared.config.robot, &estimate, meta);
        match publisher.put(message.encode_to_vec()).wait() {
            Ok(()) => shared.stats.incr("damage_estimates_published"),
            Err(e) => {
                shared.stats.incr("publish_errors");
                tracing::warn!(error = %e, "publishing the damage estimate failed");
            }
        }
    }
    Ok(())
}

/// The Action for `state_sequence` taken from `plan`.
fn action_message(
    shared: &Shared,
    stamper: &mut Stamper,
    plan: &CurrentPlan,
    state_sequence: u64,
    commands: Vec<f64>,
) -> Vec<u8> {
    proto::Action {
        header: Some(stamper.header()),
        robot_id: shared.config.robot.clone(),
        state_sequence,
        commands,
        model_version: plan.model_version,
        plan_state_sequence: plan.state_sequence,
    }
    .encode_to_vec()
}

fn count_published(shared: &Shared, result: zenoh::Result<()>) {
    match result {
        Ok(()) => shared.stats.incr("actions_published"),
        Err(e) => tracing::warn!(error = %e, "publishing an action failed"),
    }
}

/// The plan started on `state`, if it is done within `plan_wait_ms` of this tick and no newer
/// state arrives meanwhile.
async fn wait_for_plan_of(shared: &Shared, state: &ReceivedState) -> Option<CurrentPlan> {
    let until = Instant::now() + Duration::from_secs_f64(shared.config.plan_wait_ms / 1e3);
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_millis(1)).await;
        if shared
            .states
            .latest()
            .is_some_and(|(_, newest)| newest.sequence != state.sequence)
        {
            return None;
        }
        if let Some((_, plan)) = shared.plans.latest() {
            if plan.episode == state.episode && plan.state_sequence == state.sequence {
                return Some(plan);
            }
        }
    }
    None
}

async fn control_loop(shared: Arc<Shared>, publisher: Arc<zenoh::pubsub::Publisher<'static>>) {
    let period = Duration::from_secs_f64(1.0 / shared.config.control_hz);
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut stamper = Stamper::new(format!("planner-{}", shared.config.robot));
    let mut jitter = Percentiles::new(500);
    let mut last: Option<Instant> = None;
    let mut ticks = 0u64;
    loop {
        tick.tick().await;
        let now = Instant::now();
        if let Some(last) = last {
            jitter
                .push((now.duration_since(last).as_secs_f64() - period.as_secs_f64()).abs() * 1e3);
        }
        last = Some(now);
        ticks += 1;
        if ticks.is_multiple_of(25) {
            shared
                .stats
                .set("control_jitter_ms_p50", jitter.quantile(0.5).unwrap_or(0.0));
            shared.stats.set(
                "control_jitter_ms_p99",
                jitter.quantile(0.99).unwrap_or(0.0),
            );
        }
        let (Some((_, state)), Some((_, plan))) = (shared.states.latest(), shared.plans.latest())
        else {
            shared.stats.incr("idle_ticks");
            continue;
        };
        if plan.episode != state.episode || plan.state_sequence > state.sequence {
            // The robot was reset: the plan belongs to the last episode.
            shared.stats.incr("idle_ticks");
            continue;
        }
        if now.duration_since(state.arrived) > period * STALE_STATE_PERIODS {
            // States stopped coming: commanding on would drive a robot the planner cannot see.
            // The sim's watchdog takes over (it also ignores actions for states this old).
            shared.stats.incr("ticks_on_stale_state");
            continue;
        }
        if shared.config.control_phase_ms >= 0.0 {
            let error = phase_error(
                now.duration_since(state.arrived).as_secs_f64(),
                shared.config.control_phase_ms / 1e3,
                period.as_secs_f64(),
            );
            if error.abs() > PHASE_TOLERANCE_S {
                // Move the next tick by -error; the rate stays fixed.
                let next = now + period;
                let next = if error > 0.0 {
                    next - Duration::from_secs_f64(error)
                } else {
                    next + Duration::from_secs_f64(-error)
                };
                tick = tokio::time::interval_at(next.into(), period);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                shared.stats.incr("phase_adjustments");
            }
        }
        let mut plan = plan;
        if plan.state_sequence < state.sequence && shared.config.plan_wait_ms > 0.0 {
            if let Some(fresh) = wait_for_plan_of(&shared, &state).await {
                plan = fresh;
                shared.stats.incr("ticks_waited_for_plan");
            }
        }
        let decision = control_decision(&plan, state.sequence);
        if decision.offset > 0 {
            shared.stats.incr("ticks_on_older_plan");
        }
        if decision.beyond_horizon {
            shared.stats.incr("ticks_beyond_horizon");
        }
        let message = action_message(
            &shared,
            &mut stamper,
            &plan,
            state.sequence,
            decision.commands,
        );
        count_published(&shared, publisher.put(message).await);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_walks_along_the_plan_and_holds_its_end() {
        let plan = CurrentPlan {
            state_sequence: 10,
            episode: 0,
            actions: (0..3)
                .map(|i| vec![i as f64; crate::test_robots::QUADRUPED_MOTORS])
                .collect(),
            model_version: 1,
        };
        assert_eq!(control_decision(&plan, 10).commands[0], 0.0);
        let late = control_decision(&plan, 12);
        assert_eq!(
            (late.commands[0], late.offset, late.beyond_horizon),
            (2.0, 2, false)
        );
        let beyond = control_decision(&plan, 20);
        assert_eq!((beyond.commands[0], beyond.beyond_horizon), (2.0, true));
    }

    #[test]
    fn the_phase_error_wraps_around_the_period() {
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(phase_error(0.020, 0.020, 0.040), 0.0));
        assert!(close(phase_error(0.025, 0.020, 0.040), 0.005));
        assert!(close(phase_error(0.015, 0.020, 0.040), -0.005));
        // A tick just after the next state's arrival is 20 ms early for that state, not 20 ms late.
        assert!(close(phase_error(0.001, 0.020, 0.040), -0.019));
        assert!(close(phase_error(0.059, 0.020, 0.040), -0.001));
    }

    #[test]
    fn a_model_update_the_planner_cannot_plan_with_is_refused() {
        use crate::model::ModelConfig;
        let update = |members: usize, version: u64| {
            let config = ModelConfig {
                ensemble_size: members,
                hidden: vec![8, 8],
                weight_decay: vec![0.0; 3],
                ..ModelConfig::default()
            };
            let model = DynamicsModel::new(config, crate::test_robots::quadruped_layout()).unwrap();
            proto::ModelUpdate {
                version,
                checkpoint: checkpoint::to_bytes(&model).unwrap(),
                ..Default::default()
            }
        };
        let walking = PlannerConfig::walking();
        // 5 particles: a 3-member ensemble cannot bind them; a 5-member one can.
        let refused = model_of_update(&update(3, 7), &walking)
            .err()
            .expect("3 members must be refused");
        assert!(
            matches!(&refused, BusError::Invalid(m) if m.contains("version 7") && m.contains("particles")),
            "{refused}"
        );
        assert_eq!(model_of_update(&update(5, 8), &walking).unwrap().version, 8);
        let garbage = proto::ModelUpdate {
            version: 9,
            checkpoint: vec![1, 2, 3],
            ..Default::default()
        };
        assert!(model_of_update(&garbage, &walking).is_err());
    }

    #[test]
    fn updates_are_ordered_by_epoch_then_version_and_forged_ones_are_refused() {
        let now = 1_765_000_000_000u64;
        let update = |epoch: u64, version: u64| proto::ModelUpdate {
            epoch,
            version,
            ..Default::default()
        };
        let newer = |held, u: &proto::ModelUpdate| update_is_newer(held, u, now).unwrap();
        // Nothing held: anything honest is taken.
        assert!(newer(None, &update(now, 1)));
        // The same server: only a newer version.
        assert!(newer(Some((now, 3)), &update(now, 4)));
        assert!(!newer(Some((now, 3)), &update(now, 3)));
        assert!(!newer(Some((now, 3)), &update(now, 2)));
        // A model-server restarted on an empty folder: version 1 again, a later epoch. Before
        // epochs, every planner ignored it for good.
        assert!(newer(Some((now - 60_000, 41)), &update(now, 1)));
        // An older server still publishing is not heard over the newer one.
        assert!(!newer(Some((now, 1)), &update(now - 60_000, 41)));
        // A checkpoint from a file (epoch 0) gives way to any model-server.
        assert!(newer(Some((0, 0)), &update(now, 1)));
        // Forged: u64::MAX would make every later honest version look old; an epoch far in the
        // future would hide every later model-server.
        for forged in [
            update(now, u64::MAX),
            update(u64::MAX, 2),
            update(now + 7_200_000, 2),
        ] {
            let error = update_is_newer(Some((now, 3)), &forged, now).unwrap_err();
            assert!(matches!(error, BusError::Invalid(_)), "{error}");
        }
        assert!(
            newer(Some((now, 3)), &update(now + 60_000, 1)),
            "a minute of clock skew is fine"
        );
    }

    #[test]
    fn config_errors_name_the_key() {
        let bad = PlannerServiceConfig {
            control_hz: 0.0,
            ..PlannerServiceConfig::default()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("control_hz"));
        let bad = PlannerServiceConfig {
            preset: "warp".into(),
            ..PlannerServiceConfig::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("warp"));
        assert!(PlannerServiceConfig::default().validate().is_ok());
    }
}
