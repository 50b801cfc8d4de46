//! `hobble planner`: CEM model-predictive control of one robot over the bus.
//!
//! Two loops, decoupled: the planning thread runs CEM on the newest state with the newest model
//! and leaves a whole action sequence in a slot; the control loop, at a fixed rate, publishes the
//! action of the current plan for the newest state. When a plan is late, control goes on with the
//! previous plan's next action; a plan that finishes more than one control period after its state
//! arrived counts as a deadline miss. In lockstep (with `hobble sim --clock lockstep`) the
//! planning thread answers every state itself and there is no control loop.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use prost::Message;
use serde::{Deserialize, Serialize};
use zenoh::Wait;

use super::mailbox::Mailbox;
use super::sim::Clock;
use super::{announce, runtime, shutdown_signal, spawn_worker, worker_result};
use crate::bus::codec::{check_robot, damage_of, observation_of, reward_spec_of};
use crate::bus::{decode, keys, proto, BusConfig, BusError, Percentiles, ServiceStats, Stamper};
use crate::model::{checkpoint, DynamicsModel, FastEnsemble, StateLayout};
use crate::plan::{EnsembleParticles, MpcPolicy, Objective, ParticleModel, PlannerConfig, RewardSpec};
use crate::sim::{Observation, Policy, NUM_MOTORS};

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
    /// The control loop ticks this long after a state arrives, so that the plan started on that
    /// state is usually done (the loop keeps its fixed rate and re-aligns its phase when the sim's
    /// clock drifts). Negative: free-running, no alignment.
    pub control_phase_ms: f64,
}

impl Default for PlannerServiceConfig {
    fn default() -> Self {
        Self {
            robot: "r0".into(),
            preset: "walking".into(),
            overrides: None,
            control_hz: 25.0,
            clock: Clock::Realtime,
            reward: RewardSpec::walking(Objective::ForwardVelocity),
            checkpoint: None,
            model_query_period_s: 1.0,
            plan_delay_ms: 0,
            control_phase_ms: 20.0,
        }
    }
}

impl PlannerServiceConfig {
    pub fn planner_config(&self) -> Result<PlannerConfig> {
        PlannerConfig::resolve(Some(&self.preset), self.overrides.as_ref()).map_err(|e| anyhow!("[planner] {e}"))
    }

    fn validate(&self) -> Result<()> {
        keys::validate_name("robot id", &self.robot).map_err(|e| anyhow!("[planner] robot: {e}"))?;
        if !(self.control_hz.is_finite() && self.control_hz > 0.0 && self.control_hz <= 1000.0) {
            return Err(anyhow!("[planner] control_hz must lie in (0, 1000], got {}", self.control_hz));
        }
        if !(self.model_query_period_s.is_finite() && self.model_query_period_s > 0.0) {
            return Err(anyhow!("[planner] model_query_period_s must be positive"));
        }
        self.reward.validate().map_err(|e| anyhow!("[planner] reward: {e}"))?;
        if !(self.control_phase_ms.is_finite() && self.control_phase_ms * self.control_hz < 1000.0) {
            return Err(anyhow!("[planner] control_phase_ms must be finite and shorter than a control period"));
        }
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
    pub actions: Vec<[f64; NUM_MOTORS]>,
    pub model_version: u64,
}

/// What the control loop publishes for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlDecision {
    pub commands: [f64; NUM_MOTORS],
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
    ControlDecision { commands: plan.actions.get(index).copied().unwrap_or([0.0; NUM_MOTORS]), offset, beyond_horizon: offset as usize > last }
}

/// How far (seconds, in [-period/2, period/2)) a tick at `since_arrival` seconds after the newest
/// state's arrival is from the wanted `phase` after it.
pub fn phase_error(since_arrival: f64, phase: f64, period: f64) -> f64 {
    (since_arrival - phase + period / 2.0).rem_euclid(period) - period / 2.0
}

/// Phase errors below this are left alone (scheduling noise).
const PHASE_TOLERANCE_S: f64 = 0.003;

/// A model ready for planning, with the version the model-server gave it.
#[derive(Clone)]
pub struct VersionedModel {
    pub version: u64,
    pub particles: Arc<dyn ParticleModel + Send>,
}

/// Decodes a ModelUpdate's checkpoint and checks that it fits hobble's quadruped.
pub fn model_of_update(update: &proto::ModelUpdate) -> Result<VersionedModel, BusError> {
    let model = checkpoint::from_bytes(&update.checkpoint).map_err(|e| BusError::Invalid(format!("checkpoint of model version {}: {e}", update.version)))?;
    versioned(model, update.version)
}

fn versioned(model: DynamicsModel, version: u64) -> Result<VersionedModel, BusError> {
    let expected = StateLayout::quadruped();
    let got = &model.layout;
    if (got.state_dim, got.action_dim, got.context_dim) != (expected.state_dim, expected.action_dim, expected.context_dim) {
        return Err(BusError::Invalid(format!(
            "the model predicts {} state / {} action / {} damage numbers; the quadruped has {} / {} / {}",
            got.state_dim, got.action_dim, got.context_dim, expected.state_dim, expected.action_dim, expected.context_dim
        )));
    }
    Ok(VersionedModel { version, particles: Arc::new(EnsembleParticles::new(FastEnsemble::from_model(&model))) })
}

/// Shared between the bus tasks, the planning thread and the control loop.
struct Shared {
    config: PlannerServiceConfig,
    states: Mailbox<ReceivedState>,
    models: Mailbox<VersionedModel>,
    rewards: Mailbox<RewardSpec>,
    /// Bumped when the damage changes: the warm start belongs to the old robot.
    damage_changes: Mailbox<()>,
    plans: Mailbox<CurrentPlan>,
    stats: Arc<ServiceStats>,
    plan_latency: Mutex<(Percentiles, Percentiles)>,
    /// Serialises model offers, so that an older version can never replace a newer one.
    model_swap: Mutex<()>,
    stop: AtomicBool,
}

pub fn run(config: PlannerServiceConfig, bus: BusConfig) -> Result<()> {
    config.validate()?;
    let initial = match &config.checkpoint {
        Some(path) => {
            let model = checkpoint::load(path).with_context(|| format!("[planner] checkpoint {}", path.display()))?;
            Some(versioned(model, 0).map_err(|e| anyhow!("[planner] checkpoint {}: {e}", path.display()))?)
        }
        None => None,
    };
    runtime()?.block_on(serve(config, bus, initial))
}

async fn serve(config: PlannerServiceConfig, bus: BusConfig, initial: Option<VersionedModel>) -> Result<()> {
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
        plans: Mailbox::new(),
        stats: stats.clone(),
        plan_latency: Mutex::new((Percentiles::new(500), Percentiles::new(500))),
        model_swap: Mutex::new(()),
        stop: AtomicBool::new(false),
    });
    shared.rewards.put(config.reward.clone());
    if let Some(model) = initial {
        shared.models.put(model);
    }

    let subscribe = |key: String, handle: Box<dyn Fn(&[u8]) -> Result<(), BusError> + Send + Sync>| {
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
                shared.states.put(ReceivedState { sequence, episode: message.episode, episode_step: message.episode_step, observation, arrived: Instant::now() });
                Ok(())
            }),
        )
        .await?
    };
    let _damage_subscriber = {
        let (shared, robot) = (shared.clone(), robot.clone());
        subscribe(
            keys::damage(&robot),
            Box::new(move |bytes| {
                let message: proto::DamageEvent = decode(bytes)?;
                check_robot(&message.robot_id, &robot)?;
                let damage = damage_of(&message)?;
                tracing::info!(damage = %damage, cause = message.cause, "damage event");
                shared.damage_changes.put(());
                Ok(())
            }),
        )
        .await?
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
                // also delivers the states.
                let shared = shared.clone();
                std::thread::spawn(move || {
                    if let Err(e) = offer_model(&shared, update) {
                        shared.stats.reject(keys::MODEL_UPDATE, &e);
                    }
                });
                Ok(())
            }),
        )
        .await?
    };

    let _token = announce(&session, stats.clone(), Duration::from_secs(1)).await?;
    let action_publisher = session.declare_publisher(keys::action(&robot)).express(true).await.map_err(|e| anyhow!("declaring the action publisher: {e}"))?;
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
                                Ok(sample) => decode(&sample.payload().to_bytes()).and_then(|update| offer_model(&shared, update)),
                                Err(e) => Err(BusError::Invalid(format!("model-server replied with an error: {}", String::from_utf8_lossy(&e.payload().to_bytes())))),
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

    tracing::info!(robot, preset = config.preset, clock = ?config.clock, control_hz = config.control_hz, "planner running");
    let mut planning = {
        let (shared, publisher) = (shared.clone(), action_publisher.clone());
        spawn_worker("planning", move || planning_loop(&shared, &publisher))?
    };
    let control = (config.clock == Clock::Realtime).then(|| tokio::spawn(control_loop(shared.clone(), action_publisher.clone())));
    tokio::select! {
        _ = shutdown_signal() => {}
        result = &mut planning => {
            worker_result(result, "planning")?;
            return Err(anyhow!("the planning thread stopped"));
        }
    }
    shared.stop.store(true, Ordering::Relaxed);
    if let Some(control) = control {
        control.abort();
    }
    // Not waiting for a plan in progress (a paper-preset plan takes ~1 s): nothing of it is kept.
    drop(planning);
    session.close().await.map_err(|e| anyhow!("closing the session: {e}"))?;
    Ok(())
}

fn offer_model(shared: &Shared, update: proto::ModelUpdate) -> Result<(), BusError> {
    let _one_at_a_time = shared.model_swap.lock().unwrap_or_else(|p| p.into_inner());
    let current = shared.models.latest().map(|(_, m)| m.version);
    if current.is_some_and(|v| update.version <= v) {
        shared.stats.incr("model_updates_ignored");
        return Ok(());
    }
    let model = model_of_update(&update)?;
    tracing::info!(version = update.version, mse = update.validation.as_ref().map(|v| v.mse), "new model");
    shared.stats.incr("model_updates");
    shared.stats.set("model_version", update.version as f64);
    shared.models.put(model);
    Ok(())
}

fn actions_of(sequence: &[f32]) -> Vec<[f64; NUM_MOTORS]> {
    sequence.chunks_exact(NUM_MOTORS).map(|a| std::array::from_fn(|i| a[i] as f64)).collect()
}

fn planning_loop(shared: &Shared, publisher: &zenoh::pubsub::Publisher<'static>) -> Result<()> {
    let planner_config = shared.config.planner_config()?;
    let period = 1.0 / shared.config.control_hz;
    let deadline = Duration::from_secs_f64(period);
    let lockstep = shared.config.clock == Clock::Lockstep;
    let mut stamper = Stamper::new(format!("planner-{}", shared.config.robot));
    let (mut policy, mut model_seen, mut reward_seen, mut damage_seen, mut state_seen) = (None::<MpcPolicy>, 0, 0, 0, 0);
    let mut model_version = 0;
    let mut last_planned: Option<(u64, u64)> = None;
    while !shared.stop.load(Ordering::Relaxed) {
        let Some((version, state)) = shared.states.wait_newer(state_seen, Duration::from_millis(100)) else { continue };
        state_seen = version;
        if let Some((v, model)) = shared.models.latest().filter(|(v, _)| *v > model_seen) {
            model_seen = v;
            model_version = model.version;
            match policy.as_mut() {
                Some(p) => p.set_model(model.particles.clone()).map_err(|e| anyhow!("model version {}: {e}", model.version))?,
                None => {
                    let reward = shared.rewards.latest().map(|(_, r)| r).unwrap_or_default();
                    policy = Some(MpcPolicy::new(planner_config.clone(), model.particles.clone(), &reward, period).map_err(|e| anyhow!("starting the planner: {e}"))?);
                    reward_seen = shared.rewards.latest().map_or(0, |(v, _)| v);
                }
            }
        }
        let Some(policy) = policy.as_mut() else {
            shared.stats.incr("states_without_model");
            continue;
        };
        if let Some((v, reward)) = shared.rewards.latest().filter(|(v, _)| *v > reward_seen) {
            reward_seen = v;
            if let Err(e) = policy.set_reward(&reward) {
                tracing::warn!(error = %e, "reward refused by the planner");
            }
        }
        match last_planned {
            Some((episode, _)) if episode != state.episode => policy.reset(state.episode),
            Some((_, sequence)) if state.sequence > sequence + 1 => policy.advance_warm_start((state.sequence - sequence - 1) as usize),
            _ => {}
        }
        if let Some((v, ())) = shared.damage_changes.latest().filter(|(v, _)| *v > damage_seen) {
            damage_seen = v;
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
            let mut latency = shared.plan_latency.lock().unwrap_or_else(|p| p.into_inner());
            latency.0.push(plan.seconds * 1e3);
            latency.1.push(age.as_secs_f64() * 1e3);
            for (name, p) in [("plan_ms", &latency.0), ("state_to_plan_ms", &latency.1)] {
                shared.stats.set(&format!("{name}_p50"), p.quantile(0.5).unwrap_or(0.0));
                shared.stats.set(&format!("{name}_p99"), p.quantile(0.99).unwrap_or(0.0));
            }
        }
        let current = CurrentPlan { state_sequence: state.sequence, episode: state.episode, actions: actions_of(&plan.sequence), model_version };
        if lockstep {
            let decision = control_decision(&current, state.sequence);
            count_published(shared, publisher.put(action_message(shared, &mut stamper, &current, state.sequence, decision.commands)).wait());
        }
        shared.plans.put(current);
    }
    Ok(())
}

/// The Action for `state_sequence` taken from `plan`.
fn action_message(shared: &Shared, stamper: &mut Stamper, plan: &CurrentPlan, state_sequence: u64, commands: [f64; NUM_MOTORS]) -> Vec<u8> {
    proto::Action {
        header: Some(stamper.header()),
        robot_id: shared.config.robot.clone(),
        state_sequence,
        commands: commands.to_vec(),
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
            jitter.push((now.duration_since(last).as_secs_f64() - period.as_secs_f64()).abs() * 1e3);
        }
        last = Some(now);
        ticks += 1;
        if ticks % 25 == 0 {
            shared.stats.set("control_jitter_ms_p50", jitter.quantile(0.5).unwrap_or(0.0));
            shared.stats.set("control_jitter_ms_p99", jitter.quantile(0.99).unwrap_or(0.0));
        }
        let (Some((_, state)), Some((_, plan))) = (shared.states.latest(), shared.plans.latest()) else {
            shared.stats.incr("idle_ticks");
            continue;
        };
        if plan.episode != state.episode || plan.state_sequence > state.sequence {
            // The robot was reset: the plan belongs to the last episode.
            shared.stats.incr("idle_ticks");
            continue;
        }
        if shared.config.control_phase_ms >= 0.0 {
            let error = phase_error(now.duration_since(state.arrived).as_secs_f64(), shared.config.control_phase_ms / 1e3, period.as_secs_f64());
            if error.abs() > PHASE_TOLERANCE_S {
                // Move the next tick by -error; the rate stays fixed.
                let next = now + period;
                let next = if error > 0.0 { next - Duration::from_secs_f64(error) } else { next + Duration::from_secs_f64(-error) };
                tick = tokio::time::interval_at(next.into(), period);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                shared.stats.incr("phase_adjustments");
            }
        }
        let decision = control_decision(&plan, state.sequence);
        if decision.offset > 0 {
            shared.stats.incr("ticks_on_older_plan");
        }
        if decision.beyond_horizon {
            shared.stats.incr("ticks_beyond_horizon");
        }
        let message = action_message(&shared, &mut stamper, &plan, state.sequence, decision.commands);
        count_published(&shared, publisher.put(message).await);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_walks_along_the_plan_and_holds_its_end() {
        let plan = CurrentPlan { state_sequence: 10, episode: 0, actions: (0..3).map(|i| [i as f64; NUM_MOTORS]).collect(), model_version: 1 };
        assert_eq!(control_decision(&plan, 10).commands[0], 0.0);
        let late = control_decision(&plan, 12);
        assert_eq!((late.commands[0], late.offset, late.beyond_horizon), (2.0, 2, false));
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
    fn config_errors_name_the_key() {
        let bad = PlannerServiceConfig { control_hz: 0.0, ..PlannerServiceConfig::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("control_hz"));
        let bad = PlannerServiceConfig { preset: "warp".into(), ..PlannerServiceConfig::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("warp"));
        assert!(PlannerServiceConfig::default().validate().is_ok());
    }
}
