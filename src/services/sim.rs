//! `hobble sim`: one simulated robot on the bus. [`SimCore`] is the bus-free part (physics,
//! watchdog, episodes, faults); [`run`] wires it to zenoh: State every control step, Transitions
//! for the model-server, a DamageEvent on every change, the fault queryable.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{anyhow, Context, Result};
use prost::Message;
use serde::{Deserialize, Serialize};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use super::{announce, runtime, shutdown_signal, spawn_worker, worker_result};
use crate::bus::codec::{
    check_robot, commands_of, fault_of, motor_statuses, robot_spec_message, state_message,
    FaultChange, StateMeta,
};
use crate::bus::{decode, keys, proto, BusConfig, BusError, ServiceStats, Stamper};
use crate::sim::{Damage, EnvConfig, Gait, Observation, Policy, RobotEnv, SimError};

/// How simulated time advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Clock {
    /// One control step per control period of wall time.
    Realtime,
    /// A step only when the action answering the current state has arrived (or the watchdog
    /// fires): reproducible runs, as fast as the planner answers.
    Lockstep,
}

/// What the robot does when no action arrived for `watchdog_ms`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafeAction {
    /// Servo to the stand pose (action 0) at once.
    Stand,
    /// Bring the walk to a stop: the open-loop trot at the episode's phase (the planner's prior,
    /// without its corrections), its swing shrinking linearly to the stand pose over
    /// `safe_stop_ms`: a gentler stop than the stand pose at once. On its own it changed little
    /// (9 of 46 planner deaths tipped the robot past 45 degrees, against 13 of 44 with `stand`,
    /// results/reliability); the tipping came from the held action before the trip, which the
    /// shorter watchdog cut. Before the first action, and for a robot without a gait, it is
    /// `stand`.
    WindDown,
    /// All motors off.
    ZeroTorque,
}

/// `[sim]` in configs/services.toml.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimServiceConfig {
    /// Robot id: the `<robot>` of its keys.
    pub robot: String,
    pub clock: Clock,
    /// Without an action for this long the sim applies `safe_action` (and says so). Until then
    /// it holds the last action, frozen mid-stride: at 250 ms the robot walking 1.2 m/s tipped
    /// past 45 degrees in 9-13 of ~45 planner deaths, at 100 ms in 2 of 48
    /// (results/reliability/README.md).
    pub watchdog_ms: u64,
    /// Lockstep: how long the sim waits for the action answering its state before it steps
    /// anyway (on the safe action). Longer than the watchdog, so that a slow plan on a loaded
    /// machine is waited for, not replaced.
    pub lockstep_wait_ms: u64,
    pub safe_action: SafeAction,
    /// `wind_down`: how long the trot takes to shrink to the stand pose, ms.
    pub safe_stop_ms: u64,
    /// Damage at start, in the spec syntax (`none`, `3`, `3:dead,5:locked,1:weak=0.5`).
    pub initial_damage: String,
    /// Episode length in control steps (0: episodes end only when the robot falls).
    pub episode_steps: u64,
    /// Publish Transitions for the model-server.
    pub publish_transitions: bool,
    /// Seeds the reset noise of episode k with seed + k.
    pub seed: u64,
    pub env: EnvConfig,
}

impl Default for SimServiceConfig {
    fn default() -> Self {
        Self {
            robot: "r0".into(),
            clock: Clock::Realtime,
            watchdog_ms: 100,
            lockstep_wait_ms: 1000,
            safe_action: SafeAction::WindDown,
            safe_stop_ms: 1000,
            initial_damage: "none".into(),
            episode_steps: 0,
            publish_transitions: true,
            seed: 0,
            env: EnvConfig::default(),
        }
    }
}

/// The newest action the planner sent.
#[derive(Debug, Clone, PartialEq)]
struct PendingAction {
    commands: Vec<f64>,
    state_sequence: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchdogChange {
    /// Actions stopped: the safe action is applied from now on.
    Tripped,
    /// Actions are back.
    Recovered,
}

/// One control step, as the bus side publishes it.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    pub state: Observation,
    pub state_meta: StateMeta,
    pub state_sequence: u64,
    pub action: Vec<f64>,
    /// The action came from the watchdog.
    pub safe: bool,
    /// The state after the step (the terminal state when the episode ended).
    pub next: Observation,
    pub next_meta: StateMeta,
    pub watchdog: Option<WatchdogChange>,
    /// The episode ended and a new one began; the new current state is its first.
    pub reset: bool,
}

/// The simulator side of a sim service, free of bus code.
pub struct SimCore {
    env: RobotEnv,
    config: SimServiceConfig,
    observation: Observation,
    sequence: u64,
    /// Episodes since start (seeds each reset, reproducibly).
    episode: u64,
    /// Added to `episode` in what the sim publishes: ids stay unique across restarts of the sim,
    /// so that the model-server never mixes an old and a new "episode 0" into one segment.
    episode_base: u64,
    episode_step: u64,
    pending: Option<PendingAction>,
    last_action_at: Option<Instant>,
    watchdog_tripped: bool,
    /// The open-loop trot `SafeAction::WindDown` winds down (none for a robot without a gait).
    gait: Option<Gait>,
    /// The sequence at which the watchdog last tripped while the robot was acting.
    wind_down_from: Option<u64>,
}

impl SimCore {
    pub fn new(config: SimServiceConfig) -> Result<Self> {
        keys::validate_name("robot id", &config.robot).map_err(|e| anyhow!("[sim] robot: {e}"))?;
        if config.watchdog_ms == 0 {
            return Err(anyhow!("[sim] watchdog_ms must be positive"));
        }
        if config.lockstep_wait_ms == 0 {
            return Err(anyhow!("[sim] lockstep_wait_ms must be positive"));
        }
        let damage: Damage = config
            .initial_damage
            .parse()
            .map_err(|e| anyhow!("[sim] initial_damage `{}`: {e}", config.initial_damage))?;
        let mut env = RobotEnv::new(config.env.clone()).context("[sim] env")?;
        env.set_damage(damage)
            .with_context(|| format!("[sim] initial_damage `{}`", config.initial_damage))?;
        let observation = env.reset(config.seed);
        let gait = Gait::for_robot(env.robot(), env.control_period()).ok();
        Ok(Self {
            env,
            config,
            observation,
            sequence: 0,
            episode: 0,
            episode_base: 0,
            episode_step: 0,
            pending: None,
            last_action_at: None,
            watchdog_tripped: true,
            gait,
            wind_down_from: None,
        })
    }

    /// Publishes episode ids from `base` on (the service uses its start time in ms since the Unix
    /// epoch: later starts get larger ids). Resets are seeded as before, from the episodes since
    /// start.
    pub fn with_episode_base(mut self, base: u64) -> Self {
        self.episode_base = base;
        self
    }

    /// Episodes begun since start (0 during the first).
    pub fn episodes_since_start(&self) -> u64 {
        self.episode
    }

    /// The robot this sim simulates (its RobotSpec on the bus).
    pub fn robot(&self) -> &crate::robot::RobotDescription {
        self.env.robot()
    }

    pub fn config(&self) -> &SimServiceConfig {
        &self.config
    }

    pub fn control_period(&self) -> Duration {
        Duration::from_secs_f64(self.env.control_period())
    }

    pub fn watchdog(&self) -> Duration {
        Duration::from_millis(self.config.watchdog_ms)
    }

    /// Lockstep: the longest wait for the action answering the current state.
    pub fn lockstep_wait(&self) -> Duration {
        Duration::from_millis(self.config.lockstep_wait_ms)
    }

    pub fn observation(&self) -> &Observation {
        &self.observation
    }

    /// `header.sequence` of the current state.
    pub fn sequence(&self) -> u64 {
        self.sequence
    }

    pub fn damage(&self) -> &Damage {
        self.env.damage()
    }

    pub fn meta(&self) -> StateMeta {
        StateMeta {
            sim_time_s: self.sequence as f64 * self.env.control_period(),
            episode: self.episode_base + self.episode,
            episode_step: self.episode_step,
            fallen: false,
        }
    }

    /// Takes an action from the planner. Refused: one that answers a state not yet published.
    /// Stale and ignored (`Ok(false)`): one answering an older state than the action held, or a
    /// state more than `MAX_ACTION_AGE_STEPS` old. Only a fresh action feeds the watchdog: a
    /// planner that has stopped seeing states (or replays old actions) cannot keep the robot off
    /// its safe action.
    pub fn offer_action(
        &mut self,
        commands: Vec<f64>,
        state_sequence: u64,
        now: Instant,
    ) -> Result<bool, BusError> {
        if commands.len() != self.env.motor_count() {
            return Err(BusError::Dimension {
                field: "commands",
                got: commands.len(),
                expected: self.env.motor_count(),
            });
        }
        if state_sequence > self.sequence {
            return Err(BusError::Invalid(format!(
                "action answers state {state_sequence}, but the newest state is {}",
                self.sequence
            )));
        }
        if self.sequence - state_sequence > MAX_ACTION_AGE_STEPS
            || self
                .pending
                .as_ref()
                .is_some_and(|p| p.state_sequence > state_sequence)
        {
            return Ok(false);
        }
        self.pending = Some(PendingAction {
            commands,
            state_sequence,
        });
        self.last_action_at = Some(now);
        Ok(true)
    }

    /// Lockstep: whether the action for the current state is here.
    pub fn has_action_for_current_state(&self) -> bool {
        self.pending
            .as_ref()
            .is_some_and(|p| p.state_sequence == self.sequence)
    }

    fn actions_silent(&self, now: Instant) -> bool {
        self.last_action_at
            .is_none_or(|t| now.duration_since(t) > self.watchdog())
    }

    /// `SafeAction::WindDown`'s command now: the trot scaled by the share of `safe_stop_ms` left
    /// since the watchdog tripped, the stand pose after it (or without a trip or a gait).
    fn wind_down_action(&mut self) -> Vec<f64> {
        let period = self.env.control_period();
        let stop_s = self.config.safe_stop_ms as f64 / 1e3;
        match (&mut self.gait, self.wind_down_from) {
            (Some(gait), Some(from)) => {
                let elapsed = (self.sequence - from) as f64 * period;
                let left = if stop_s > 0.0 {
                    (1.0 - elapsed / stop_s).max(0.0)
                } else {
                    0.0
                };
                gait.act(&self.observation, self.episode_step)
                    .into_iter()
                    .map(|a| a * left)
                    .collect()
            }
            _ => vec![0.0; self.env.motor_count()],
        }
    }

    /// Advances one control step with the newest action, or the safe action when the planner
    /// has been silent for longer than the watchdog.
    pub fn step(&mut self, now: Instant) -> Result<StepRecord, SimError> {
        let silent = self.actions_silent(now);
        let watchdog = match (silent, self.watchdog_tripped) {
            (true, false) => Some(WatchdogChange::Tripped),
            (false, true) if self.last_action_at.is_some() => Some(WatchdogChange::Recovered),
            _ => None,
        };
        if watchdog.is_some() {
            self.watchdog_tripped = silent;
        }
        self.wind_down_from = match watchdog {
            Some(WatchdogChange::Tripped) => Some(self.sequence),
            _ if !silent => None,
            _ => self.wind_down_from,
        };
        let stand = vec![0.0; self.env.motor_count()];
        let (action, result) = match (silent, &self.pending) {
            (false, Some(pending)) => {
                let result = self.env.step(&pending.commands)?;
                (pending.commands.clone(), result)
            }
            _ => match self.config.safe_action {
                SafeAction::Stand => {
                    let result = self.env.step(&stand)?;
                    (stand, result)
                }
                SafeAction::ZeroTorque => (stand, self.env.step_unpowered()),
                SafeAction::WindDown => {
                    let action = self.wind_down_action();
                    let result = self.env.step(&action)?;
                    (action, result)
                }
            },
        };
        let state = std::mem::replace(&mut self.observation, result.observation.clone());
        let state_meta = self.meta();
        let state_sequence = self.sequence;
        self.sequence += 1;
        self.episode_step += 1;
        let ended = result.done
            || (self.config.episode_steps > 0 && self.episode_step >= self.config.episode_steps);
        let next_meta = StateMeta {
            fallen: result.done,
            ..self.meta()
        };
        if ended {
            self.episode += 1;
            self.episode_step = 0;
            self.observation = self.env.reset(self.config.seed.wrapping_add(self.episode));
        }
        Ok(StepRecord {
            state,
            state_meta,
            state_sequence,
            action,
            safe: silent,
            next: result.observation,
            next_meta,
            watchdog,
            reset: ended,
        })
    }

    /// Applies a fault or heal at once (also mid-step-period); returns the damage after it. A
    /// motor the robot lacks is refused and the damage stays as it was.
    pub fn apply_fault(&mut self, change: FaultChange) -> Result<Damage, SimError> {
        let damage = change.apply(self.env.damage());
        self.env.set_damage(damage.clone())?;
        self.observation.damage = damage.health_vector(self.env.motor_count());
        Ok(damage)
    }
}

/// What the bus side hands the physics thread.
enum SimInput {
    Action {
        commands: Vec<f64>,
        state_sequence: u64,
        received: Instant,
    },
    Fault {
        change: FaultChange,
        sequence: u64,
        reply: Option<tokio::sync::oneshot::Sender<proto::FaultReply>>,
    },
}

struct Publishers {
    state: zenoh::pubsub::Publisher<'static>,
    damage: zenoh::pubsub::Publisher<'static>,
    /// Encoded Transitions for the publisher thread (None: `publish_transitions = false`).
    transition: Option<SyncSender<Vec<u8>>>,
}

/// An action answering a state this many control steps older than the newest is stale (0.12 s).
pub const MAX_ACTION_AGE_STEPS: u64 = 3;

/// Transitions waiting for the publisher thread: 160 s of robot time at 25 Hz.
const TRANSITION_QUEUE: usize = 4096;

/// Inputs (actions, fault commands) waiting for the physics thread: 10 s of actions at 25 Hz.
const INPUT_QUEUE: usize = 256;

/// Runs a sim service until SIGINT / SIGTERM.
pub fn run(config: SimServiceConfig, bus: BusConfig) -> Result<()> {
    let started_ms = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    let core = SimCore::new(config)?.with_episode_base(started_ms);
    runtime()?.block_on(serve(core, bus))
}

async fn serve(core: SimCore, bus: BusConfig) -> Result<()> {
    let robot = core.config().robot.clone();
    // The robot's motor count: what actions and fault commands are checked against.
    let motors = core.env.motor_count();
    let instance = format!("sim-{robot}");
    let session = bus.open().await?;
    let stats = Arc::new(ServiceStats::new("sim", &instance, &robot));
    // Bounded: a flood of actions or fault puts cannot grow the sim's memory. A full queue drops
    // the input and counts it; a fault query is answered with a refusal (nothing acknowledged is
    // dropped).
    let (inputs, input_rx) = std::sync::mpsc::sync_channel::<SimInput>(INPUT_QUEUE);

    let action_key = keys::action(&robot);
    let _action_subscriber = {
        let (inputs, stats, robot, key) = (
            inputs.clone(),
            stats.clone(),
            robot.clone(),
            action_key.clone(),
        );
        session
            .declare_subscriber(&action_key)
            .callback(move |sample| {
                let checked = decode::<proto::Action>(&sample.payload().to_bytes()).and_then(|a| {
                    check_robot(&a.robot_id, &robot)?;
                    Ok((commands_of(&a, motors)?, a.state_sequence))
                });
                match checked {
                    Ok((commands, state_sequence)) => {
                        stats.incr("actions_received");
                        if let Err(TrySendError::Full(_)) = inputs.try_send(SimInput::Action {
                            commands,
                            state_sequence,
                            received: Instant::now(),
                        }) {
                            stats.incr("inputs_dropped");
                        }
                    }
                    Err(e) => stats.reject(&key, &e),
                }
            })
            .await
            .map_err(|e| anyhow!("subscribing to {action_key}: {e}"))?
    };

    let fault_key = keys::fault(&robot);
    // Tools that can only publish put a FaultCommand on the key: applied, errors only logged.
    let _fault_subscriber = {
        let (inputs, stats, robot, key) = (
            inputs.clone(),
            stats.clone(),
            robot.clone(),
            fault_key.clone(),
        );
        session
            .declare_subscriber(&fault_key)
            .callback(move |sample| {
                match parse_fault(&sample.payload().to_bytes(), &robot, motors) {
                    Ok((change, sequence)) => {
                        if let Err(TrySendError::Full(_)) = inputs.try_send(SimInput::Fault {
                            change,
                            sequence,
                            reply: None,
                        }) {
                            stats.incr("inputs_dropped");
                            tracing::warn!("fault command dropped: the sim's input queue is full");
                        }
                    }
                    Err((e, _)) => stats.reject(&key, &e),
                }
            })
            .await
            .map_err(|e| anyhow!("subscribing to {fault_key}: {e}"))?
    };
    let fault_queryable = session
        .declare_queryable(&fault_key)
        .await
        .map_err(|e| anyhow!("declaring the queryable {fault_key}: {e}"))?;
    {
        let (inputs, stats, robot, key) = (
            inputs.clone(),
            stats.clone(),
            robot.clone(),
            fault_key.clone(),
        );
        tokio::spawn(async move {
            let mut stamper = Stamper::new(format!("sim-{robot}"));
            while let Ok(query) = fault_queryable.recv_async().await {
                let bytes = query
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .unwrap_or_default();
                let reply = match parse_fault(&bytes, &robot, motors) {
                    Ok((change, sequence)) => {
                        let (tx, rx) = tokio::sync::oneshot::channel();
                        match inputs.try_send(SimInput::Fault {
                            change,
                            sequence,
                            reply: Some(tx),
                        }) {
                            Err(TrySendError::Full(_)) => {
                                stats.incr("inputs_dropped");
                                refusal(
                                    &mut stamper,
                                    &robot,
                                    sequence,
                                    "the sim is busy (its input queue is full): try again",
                                )
                            }
                            _ => match rx.await {
                                Ok(reply) => reply,
                                Err(_) => {
                                    refusal(&mut stamper, &robot, 0, "the sim is shutting down")
                                }
                            },
                        }
                    }
                    Err((e, sequence)) => {
                        stats.reject(&key, &e);
                        refusal(&mut stamper, &robot, sequence, &e.to_string())
                    }
                };
                if let Err(e) = query
                    .reply(query.key_expr().clone(), reply.encode_to_vec())
                    .await
                {
                    tracing::warn!(error = %e, "could not send a fault reply");
                }
            }
        });
    }

    // The robot's description, for every client that checks its vectors against the robot
    // rather than against constants (any role may ask; only a sim may answer).
    let spec_key = keys::spec(&robot);
    let spec_queryable = session
        .declare_queryable(&spec_key)
        .await
        .map_err(|e| anyhow!("declaring the queryable {spec_key}: {e}"))?;
    {
        let description = core.robot().clone();
        let robot = robot.clone();
        tokio::spawn(async move {
            let mut stamper = Stamper::new(format!("sim-{robot}"));
            while let Ok(query) = spec_queryable.recv_async().await {
                let spec = robot_spec_message(stamper.header(), &robot, &description);
                if let Err(e) = query
                    .reply(query.key_expr().clone(), spec.encode_to_vec())
                    .await
                {
                    tracing::warn!(error = %e, "could not send the robot spec");
                }
            }
        });
    }

    // States: express (no batching) and droppable, the newest is what matters. Damage events and
    // transitions block instead of being dropped when the link is congested: nothing recorded is lost.
    let declare = |key: String, lossless: bool| {
        let session = session.clone();
        async move {
            let builder = session.declare_publisher(key.clone());
            let builder = if lossless {
                builder.congestion_control(CongestionControl::Block)
            } else {
                builder.express(true)
            };
            builder
                .await
                .map_err(|e| anyhow!("declaring the publisher {key}: {e}"))
        }
    };
    // Transitions go out from their own thread: a congested link or a slow model-server blocks
    // that thread (congestion control Block: nothing queued is dropped by zenoh), never a physics
    // step. The queue between them is bounded; when it is full the physics thread drops the
    // transition and counts it (`transitions_dropped`).
    let (transition, transition_publisher) = if core.config().publish_transitions {
        let publisher = declare(keys::transition(&robot), true).await?;
        let (queue, pending) = std::sync::mpsc::sync_channel::<Vec<u8>>(TRANSITION_QUEUE);
        let stats = stats.clone();
        let thread = std::thread::Builder::new()
            .name("transitions".into())
            .spawn(move || {
                // Ends when the physics loop drops its sender, after the queue is drained.
                for bytes in pending {
                    match publisher.put(bytes).wait() {
                        Ok(()) => stats.incr("transitions_published"),
                        Err(e) => tracing::warn!(error = %e, "publishing a transition failed"),
                    }
                }
            })
            .context("starting the transitions thread")?;
        (Some(queue), Some(thread))
    } else {
        (None, None)
    };
    let publishers = Publishers {
        state: declare(keys::state(&robot), false).await?,
        damage: declare(keys::damage(&robot), true).await?,
        transition,
    };
    let _token = announce(&session, stats.clone(), Duration::from_secs(1)).await?;
    tracing::info!(robot, clock = ?core.config().clock, damage = %core.damage(), "sim running");

    let stop = Arc::new(AtomicBool::new(false));
    let mut physics = {
        let (stop, stats) = (stop.clone(), stats.clone());
        spawn_worker("physics", move || {
            physics_loop(core, input_rx, publishers, stats, stop)
        })?
    };
    drop(inputs);
    tokio::select! {
        _ = shutdown_signal() => {
            stop.store(true, Ordering::Relaxed);
            // The loop checks the flag every step: this is quick.
            worker_result((&mut physics).await, "physics")?;
        }
        result = &mut physics => worker_result(result, "physics")?,
    }
    // The physics loop has ended and dropped its sender: the queued transitions go out first.
    if let Some(thread) = transition_publisher {
        let _ = tokio::task::spawn_blocking(move || thread.join()).await;
    }
    session
        .close()
        .await
        .map_err(|e| anyhow!("closing the session: {e}"))?;
    Ok(())
}

/// Decodes a FaultCommand for `robot`; on error also returns the command's sequence if known.
fn parse_fault(
    bytes: &[u8],
    robot: &str,
    motors: usize,
) -> Result<(FaultChange, u64), (BusError, u64)> {
    let command = decode::<proto::FaultCommand>(bytes).map_err(|e| (e, 0))?;
    let sequence = command.header.as_ref().map_or(0, |h| h.sequence);
    if !command.robot_id.is_empty() {
        check_robot(&command.robot_id, robot).map_err(|e| (e, sequence))?;
    }
    fault_of(&command, motors)
        .map(|c| (c, sequence))
        .map_err(|e| (e, sequence))
}

fn refusal(
    stamper: &mut Stamper,
    robot: &str,
    command_sequence: u64,
    error: &str,
) -> proto::FaultReply {
    proto::FaultReply {
        header: Some(stamper.header()),
        robot_id: robot.into(),
        accepted: false,
        error: error.into(),
        damage: Vec::new(),
        command_sequence,
    }
}

struct PhysicsLoop {
    core: SimCore,
    publishers: Publishers,
    stats: Arc<ServiceStats>,
    states: Stamper,
    damage_events: Stamper,
    transitions: Stamper,
    replies: Stamper,
    started: Instant,
}

/// The damage event is repeated this often, in control steps (1 s at the quadruped's 25 Hz).
const DAMAGE_REPEAT_STEPS: u64 = 25;

fn physics_loop(
    core: SimCore,
    inputs: Receiver<SimInput>,
    publishers: Publishers,
    stats: Arc<ServiceStats>,
    stop: Arc<AtomicBool>,
) -> Result<()> {
    let robot = core.config().robot.clone();
    let instance = format!("sim-{robot}");
    let mut sim = PhysicsLoop {
        core,
        publishers,
        stats,
        states: Stamper::new(instance.clone()),
        damage_events: Stamper::new(instance.clone()),
        transitions: Stamper::new(instance.clone()),
        replies: Stamper::new(instance),
        started: Instant::now(),
    };
    sim.publish_damage("startup");
    sim.publish_state();
    let period = sim.core.control_period();
    let lockstep = sim.core.config().clock == Clock::Lockstep;
    let mut next_tick = Instant::now() + period;
    // Lockstep: when the current state went out; the wait for its action counts from there.
    let mut published_at = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        let due = if lockstep {
            sim.core.has_action_for_current_state()
                || now.duration_since(published_at) > sim.core.lockstep_wait()
        } else {
            now >= next_tick
        };
        if due {
            sim.step(now)?;
            published_at = Instant::now();
            if !lockstep {
                next_tick += period;
                if now > next_tick + period {
                    // Fell behind by more than a period (e.g. the machine stalled): resynchronise
                    // instead of bursting steps.
                    sim.stats.incr("overruns");
                    next_tick = now + period;
                }
            }
            continue;
        }
        let wait = if lockstep {
            (published_at + sim.core.lockstep_wait()).saturating_duration_since(now)
        } else {
            next_tick.saturating_duration_since(now)
        };
        match inputs.recv_timeout(wait) {
            Ok(input) => sim.handle(input),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    Ok(())
}

impl PhysicsLoop {
    fn handle(&mut self, input: SimInput) {
        match input {
            SimInput::Action {
                commands,
                state_sequence,
                received,
            } => match self.core.offer_action(commands, state_sequence, received) {
                Ok(true) => {}
                Ok(false) => self.stats.incr("actions_stale"),
                Err(e) => self
                    .stats
                    .reject(&keys::action(&self.core.config().robot), &e),
            },
            SimInput::Fault {
                change,
                sequence,
                reply,
            } => {
                let damage = match self.core.apply_fault(change) {
                    Ok(damage) => damage,
                    Err(e) => {
                        let error = BusError::Invalid(e.to_string());
                        self.stats
                            .reject(&keys::fault(&self.core.config().robot), &error);
                        if let Some(reply) = reply {
                            let _ = reply.send(proto::FaultReply {
                                header: Some(self.replies.header()),
                                robot_id: self.core.config().robot.clone(),
                                accepted: false,
                                error: error.to_string(),
                                damage: self.core.observation.damage.clone(),
                                command_sequence: sequence,
                            });
                        }
                        return;
                    }
                };
                self.stats.incr("faults_applied");
                tracing::info!(damage = %damage, "damage changed by a fault command");
                let cause = if matches!(change, FaultChange::Heal { .. }) {
                    "heal"
                } else {
                    "fault command"
                };
                self.publish_damage(cause);
                if let Some(reply) = reply {
                    let message = proto::FaultReply {
                        header: Some(self.replies.header()),
                        robot_id: self.core.config().robot.clone(),
                        accepted: true,
                        error: String::new(),
                        damage: damage.health_vector(self.core.env.motor_count()),
                        command_sequence: sequence,
                    };
                    let _ = reply.send(message);
                }
            }
        }
    }

    fn step(&mut self, now: Instant) -> Result<()> {
        let record = self.core.step(now).context("stepping the simulation")?;
        let stats = self.stats.clone();
        stats.incr("steps");
        if record.safe {
            stats.incr("safe_steps");
        }
        match record.watchdog {
            Some(WatchdogChange::Tripped) => {
                stats.incr("watchdog_trips");
                tracing::warn!(watchdog_ms = self.core.config().watchdog_ms, safe_action = ?self.core.config().safe_action, "no action in time: applying the safe action");
            }
            Some(WatchdogChange::Recovered) => tracing::info!("actions are back"),
            None => {}
        }
        // A zero-torque step is no sample of the action space (action 0 means "servo to the stand
        // pose"): it would teach the model a wrong consequence, so it is not recorded.
        let recordable = !(record.safe && self.core.config().safe_action == SafeAction::ZeroTorque);
        if let Some(publisher) = self.publishers.transition.as_ref().filter(|_| recordable) {
            let robot = &self.core.config().robot;
            let state = state_message(
                self.transitions.header_at(record.state_sequence),
                robot,
                &record.state,
                record.state_meta,
            );
            let next = state_message(
                self.transitions.header_at(record.state_sequence + 1),
                robot,
                &record.next,
                record.next_meta,
            );
            let message = proto::Transition {
                header: Some(self.transitions.header_at(record.state_sequence)),
                robot_id: robot.clone(),
                state: Some(state),
                action: record.action.to_vec(),
                next_state: Some(next),
                safe_action: record.safe,
            };
            if let Err(TrySendError::Full(_)) = publisher.try_send(message.encode_to_vec()) {
                let dropped = stats.counter("transitions_dropped") + 1;
                stats.incr("transitions_dropped");
                if dropped <= 10 || dropped.is_multiple_of(1000) {
                    tracing::warn!(dropped, "the transition queue is full (a congested link or a slow model-server): transition dropped");
                }
            }
        }
        if record.reset {
            stats.incr("episodes");
            tracing::info!(
                fallen = record.next_meta.fallen,
                episode = self.core.meta().episode,
                "episode ended; robot reset"
            );
        }
        self.publish_state();
        // The startup event goes out before a planner that starts after the sim has subscribed;
        // the repeat tells it which motors are dead or locked (a dead knee changes its reward).
        if self.core.sequence().is_multiple_of(DAMAGE_REPEAT_STEPS) {
            self.publish_damage("periodic");
        }
        let sim_time = self.core.meta().sim_time_s;
        stats.set("sim_time_s", sim_time);
        stats.set(
            "real_time_factor",
            sim_time / self.started.elapsed().as_secs_f64().max(1e-9),
        );
        stats.set("episode", self.core.episodes_since_start() as f64);
        Ok(())
    }

    fn publish_state(&mut self) {
        let message = state_message(
            self.states.header_at(self.core.sequence()),
            &self.core.config().robot,
            self.core.observation(),
            self.core.meta(),
        );
        if let Err(e) = self.publishers.state.put(message.encode_to_vec()).wait() {
            tracing::warn!(error = %e, "publishing a state failed");
        }
    }

    fn publish_damage(&mut self, cause: &str) {
        let damage = self.core.damage();
        let message = proto::DamageEvent {
            header: Some(self.damage_events.header()),
            robot_id: self.core.config().robot.clone(),
            damage: damage.health_vector(self.core.env.motor_count()),
            faults: motor_statuses(damage, &self.core.env.robot().motor_names()),
            cause: cause.into(),
            state_sequence: self.core.sequence(),
        };
        if let Err(e) = self.publishers.damage.put(message.encode_to_vec()).wait() {
            tracing::warn!(error = %e, "publishing a damage event failed");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::MotorFault;
    use crate::test_robots::QUADRUPED_MOTORS;

    fn core(clock: Clock) -> SimCore {
        SimCore::new(SimServiceConfig {
            clock,
            watchdog_ms: 100,
            safe_action: SafeAction::Stand,
            ..SimServiceConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn the_wind_down_shrinks_the_trot_to_the_stand_pose_after_a_trip() {
        let mut sim = SimCore::new(SimServiceConfig {
            watchdog_ms: 100,
            safe_stop_ms: 400,
            ..SimServiceConfig::default()
        })
        .unwrap();
        assert_eq!(
            sim.config().safe_action,
            SafeAction::WindDown,
            "the default"
        );
        let stand = vec![0.0; QUADRUPED_MOTORS];
        let t0 = Instant::now();
        // Before any action the robot stands: there is no walk to wind down.
        assert_eq!(sim.step(t0).unwrap().action, stand);
        sim.offer_action(vec![0.5; QUADRUPED_MOTORS], sim.sequence(), t0)
            .unwrap();
        assert!(!sim.step(t0).unwrap().safe);
        // Silent: the trot of the episode's phase, scaled by the share of the 400 ms left (10
        // control periods of 40 ms), then the stand pose.
        let mut trot = Gait::for_robot(sim.robot(), sim.env.control_period()).unwrap();
        let mut applied = Vec::new();
        for k in 0..14u64 {
            let step = sim.episode_step;
            let expected = trot.act(sim.observation(), step);
            let record = sim.step(t0 + Duration::from_millis(200 + 40 * k)).unwrap();
            assert!(record.safe);
            let left = (1.0 - k as f64 / 10.0).max(0.0);
            for (a, e) in record.action.iter().zip(&expected) {
                assert!(
                    (a - e * left).abs() < 1e-12,
                    "step {k}: {a} against {}",
                    e * left
                );
            }
            applied.push(record.action);
        }
        assert!(applied[0].iter().any(|a| a.abs() > 0.1), "it trots first");
        assert!(applied[10..].iter().all(|a| *a == stand), "then stands");
        // A new action ends the wind-down; the next trip starts another from the full trot.
        let now = t0 + Duration::from_millis(800);
        sim.offer_action(vec![0.5; QUADRUPED_MOTORS], sim.sequence(), now)
            .unwrap();
        assert!(!sim.step(now).unwrap().safe);
        let step = sim.episode_step;
        let expected = trot.act(sim.observation(), step);
        assert_eq!(
            sim.step(now + Duration::from_millis(200)).unwrap().action,
            expected
        );
    }

    #[test]
    fn the_watchdog_applies_the_safe_action_and_recovers() {
        let mut sim = core(Clock::Realtime);
        let t0 = Instant::now();
        // No action yet: safe from the start, without a "tripped" event (nothing was lost).
        let first = sim.step(t0).unwrap();
        assert!(first.safe && first.watchdog.is_none());
        let push = vec![0.8; QUADRUPED_MOTORS];
        assert!(sim.offer_action(push.clone(), sim.sequence(), t0).unwrap());
        let acting = sim.step(t0 + Duration::from_millis(40)).unwrap();
        assert_eq!(
            (acting.safe, acting.action, acting.watchdog),
            (false, push.clone(), Some(WatchdogChange::Recovered))
        );
        // Held while within the watchdog, then the stand pose.
        assert_eq!(
            sim.step(t0 + Duration::from_millis(80)).unwrap().action,
            push
        );
        let tripped = sim.step(t0 + Duration::from_millis(300)).unwrap();
        assert_eq!(
            (tripped.safe, tripped.action, tripped.watchdog),
            (
                true,
                vec![0.0; QUADRUPED_MOTORS],
                Some(WatchdogChange::Tripped)
            )
        );
        assert!(sim
            .step(t0 + Duration::from_millis(340))
            .unwrap()
            .watchdog
            .is_none());
    }

    #[test]
    fn the_zero_torque_safe_action_really_switches_the_motors_off() {
        let mut sim = SimCore::new(SimServiceConfig {
            safe_action: SafeAction::ZeroTorque,
            ..SimServiceConfig::default()
        })
        .unwrap();
        let now = Instant::now();
        sim.offer_action(vec![0.9; QUADRUPED_MOTORS], 0, now)
            .unwrap();
        assert!(!sim.step(now).unwrap().safe);
        assert!(
            sim.env.motor_torques().iter().any(|t| t.abs() > 0.1),
            "the servo pushes while actions arrive"
        );
        let silent = sim.step(now + Duration::from_secs(1)).unwrap();
        assert!(silent.safe);
        assert_eq!(sim.env.motor_torques(), [0.0; QUADRUPED_MOTORS]);
    }

    #[test]
    fn actions_for_future_states_are_refused_and_stale_ones_ignored() {
        let mut sim = core(Clock::Lockstep);
        let now = Instant::now();
        assert!(sim
            .offer_action(vec![0.1; QUADRUPED_MOTORS], 5, now)
            .is_err());
        sim.step(now).unwrap();
        sim.step(now).unwrap();
        assert!(!sim.has_action_for_current_state());
        assert!(sim
            .offer_action(vec![0.1; QUADRUPED_MOTORS], 2, now)
            .unwrap());
        assert!(sim.has_action_for_current_state());
        assert!(!sim
            .offer_action(vec![0.2; QUADRUPED_MOTORS], 1, now)
            .unwrap());
    }

    #[test]
    fn actions_answering_old_states_do_not_feed_the_watchdog() {
        let mut sim = core(Clock::Realtime);
        let t0 = Instant::now();
        assert!(sim
            .offer_action(vec![0.5; QUADRUPED_MOTORS], 0, t0)
            .unwrap());
        for k in 1..=5 {
            sim.step(t0 + Duration::from_millis(40 * k)).unwrap();
        }
        // State 5 is the newest: state 2 is 3 steps old (still fresh), state 1 is 4 (stale).
        assert!(!sim
            .offer_action(
                vec![0.7; QUADRUPED_MOTORS],
                1,
                t0 + Duration::from_millis(200)
            )
            .unwrap());
        assert!(sim
            .offer_action(
                vec![0.6; QUADRUPED_MOTORS],
                2,
                t0 + Duration::from_millis(200)
            )
            .unwrap());
        // A planner that keeps replaying an old state's action: the watchdog trips all the same.
        for k in 6..=12 {
            sim.step(t0 + Duration::from_millis(40 * k)).unwrap();
            assert!(!sim
                .offer_action(
                    vec![0.9; QUADRUPED_MOTORS],
                    2,
                    t0 + Duration::from_millis(40 * k)
                )
                .unwrap());
        }
        let record = sim.step(t0 + Duration::from_millis(40 * 13)).unwrap();
        assert!(record.safe, "old actions kept the watchdog fed: {record:?}");
    }

    #[test]
    fn a_fault_changes_the_published_damage_at_once() {
        let mut sim = core(Clock::Realtime);
        let damage = sim
            .apply_fault(FaultChange::Break {
                motor: 3,
                fault: MotorFault::Dead,
            })
            .unwrap();
        assert_eq!(damage.fault(3), Some(MotorFault::Dead));
        // A motor the robot lacks: refused, the damage as it was.
        let refused = sim.apply_fault(FaultChange::Break {
            motor: 8,
            fault: MotorFault::Dead,
        });
        assert!(refused.is_err(), "{refused:?}");
        assert_eq!(sim.damage(), &damage);
        assert_eq!(sim.observation().damage[3], 0.0);
        let record = sim.step(Instant::now()).unwrap();
        assert_eq!(record.state.damage[3], 0.0);
        assert_eq!(record.next.damage[3], 0.0);
        assert!(sim
            .apply_fault(FaultChange::Heal { motor: None })
            .unwrap()
            .is_healthy());
    }

    #[test]
    fn episodes_restart_after_their_length() {
        let mut sim = SimCore::new(SimServiceConfig {
            episode_steps: 3,
            ..SimServiceConfig::default()
        })
        .unwrap();
        let now = Instant::now();
        let records: Vec<StepRecord> = (0..4).map(|_| sim.step(now).unwrap()).collect();
        assert_eq!(
            records.iter().map(|r| r.reset).collect::<Vec<_>>(),
            [false, false, true, false]
        );
        assert_eq!(records[2].next_meta.episode, 0);
        assert_eq!(records[3].state_meta.episode, 1);
        assert_eq!(sim.sequence(), 4);
    }

    #[test]
    fn a_restarted_sim_publishes_new_episode_ids_and_the_same_resets() {
        // Two starts of the same sim: the second's ids follow the first's, its physics repeats.
        let config = SimServiceConfig {
            episode_steps: 3,
            ..SimServiceConfig::default()
        };
        let now = Instant::now();
        let run = |base: u64| {
            let mut sim = SimCore::new(config.clone())
                .unwrap()
                .with_episode_base(base);
            (0..7)
                .map(|_| sim.step(now).unwrap())
                .map(|r| (r.state_meta.episode, r.next.state))
                .collect::<Vec<_>>()
        };
        let (first, second) = (run(1_000), run(2_000));
        assert_eq!(
            first.iter().map(|(e, _)| *e).collect::<Vec<_>>(),
            [1_000, 1_000, 1_000, 1_001, 1_001, 1_001, 1_002]
        );
        assert!(
            second.iter().all(|(e, _)| *e >= 2_000),
            "no id of the second start repeats one of the first"
        );
        assert!(
            first.iter().zip(&second).all(|((_, a), (_, b))| a == b),
            "resets are seeded by the episodes since start"
        );
    }
}
