//! `hobble model-server`: keeps the replay set of every robot, retrains the ensemble in the
//! background and publishes a new model when it walks at least as well as the one in service
//! (`judge = "walk"`: short in-process MPC episodes of both under the damage the stream shows), or,
//! with `judge = "rollout"`, when it predicts the held-out transitions better over the planner's
//! horizon.
//!
//! Ingestion never waits for training: the subscriber appends to the [`ReplayStore`] under a short
//! lock; the training thread works on a snapshot. Versions are strictly increasing and survive a
//! restart (`<data_dir>/model/current.json`).

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use prost::Message;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use zenoh::Wait;

use super::replay_store::{replay_buffers, ReplayStore};
use super::{announce, runtime, shutdown_signal, spawn_worker, worker_result};
use crate::atomic_file;
use crate::bus::codec::{damage_of, transition_of, CheckedTransition};
use crate::bus::{decode, keys, proto, BusConfig, BusError, Percentiles, ServiceStats, Stamper};
use crate::evaluate::{walk_score, WalkJudgeConfig, WalkScore};
use crate::experiment::store::load_replay;
use crate::model::evaluate::{delta_scale, holdout_error, rollout_error};
use crate::model::{
    checkpoint, fine_tune_with, fit, DynamicsModel, FineTuneOptions, ModelConfig, ReplayBuffer,
    Trainable,
};
use crate::plan::mirror_frame::{consults_mirror, in_planner_frame};
use crate::robot::RobotDescription;
use crate::sim::mirror::Mirror;
use crate::sim::{Damage, EnvConfig, StateSet};

/// What decides whether a retrained model replaces the one in service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Judge {
    /// It walks at least as well under the stream's current damage (`[model_server.walk_judge]`):
    /// no more falls, and a score at least as high (`WalkScore::at_least`).
    Walk,
    /// Its open-loop error over `judge_horizon` held-out steps beats the served model's. Cheap,
    /// but a better predictor can walk worse (results/adaptation-rollout-judge).
    Rollout,
    /// Every retrained model is published. For chaos and soak runs (`hobble bench chaos`), where
    /// a steady stream of new versions is what is tested; never a deployment's choice.
    Always,
}

/// In which frame a fine-tune fits the stream's transitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitFrame {
    /// As the planner consults the model: transitions under a damage of
    /// `walk_judge.mirror_when_dead` (the planner's list) are fitted as their mirror images
    /// (`plan::mirror_frame::in_planner_frame`), since that planner asks the model only about
    /// the mirror image there.
    Planner,
    /// As the robot recorded them, whatever frame the planner consults the model in (how every
    /// fine-tune before 2026-12-25 fitted).
    Robot,
}

/// `[model_server]` in configs/services.toml.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelServerConfig {
    /// Replay segments go to `<data_dir>/replay`, the model in service to `<data_dir>/model`.
    pub data_dir: PathBuf,
    /// The model to serve before the first retrain (ignored once `<data_dir>/model` has one).
    /// The default is the shipped quadruped's; another robot names its own, or starts untrained.
    pub initial_checkpoint: Option<PathBuf>,
    /// Start from an untrained `model` of the robot's layout (version 0: planners wait for the
    /// first retrain), whatever `initial_checkpoint` says. TOML has no "none", so this is how a
    /// config starts a robot that has no trained model yet.
    pub start_untrained: bool,
    /// The model to start from without any checkpoint (untrained).
    pub model: ModelConfig,
    /// Transitions kept (memory and disk); the oldest segments go first.
    pub capacity: usize,
    /// Transitions per segment file.
    pub segment_records: usize,
    /// Retrain after this many new transitions ...
    pub retrain_every_transitions: usize,
    /// ... or after this many seconds, if anything new arrived.
    pub retrain_every_s: f64,
    /// No training below this many transitions.
    pub min_transitions: usize,
    /// One 50-step chunk in this many is held out to compare the new model with the old.
    pub holdout_every: u64,
    /// Epochs per retrain (replaces the checkpoint's setting; online retrains start from the
    /// weights in service, so few are needed). 0, allowed only with `judge = "always"`,
    /// publishes the served weights as each new version: the update path exercised with the
    /// model unchanged (`hobble bench chaos`).
    pub epochs: usize,
    /// Adam's learning rate in a fine-tune (replaces the served model's own; unset: keep it,
    /// 1e-3 for the shipped checkpoint). Each fine-tune starts Adam afresh, and Adam's first
    /// steps move every weight by about the learning rate whatever its gradient's size: with a
    /// few hundred transitions (a handful of steps) that perturbation is most of what a
    /// fine-tune does.
    pub learning_rate: Option<f64>,
    /// What a fine-tune may change: `all` (default) or `damage_inputs`, the first layer's
    /// weights from the damage vector alone (a per-damage shift of the first layer; the rest of
    /// the served model stays exactly as it is).
    pub trainable: Trainable,
    /// Pull of a fine-tune's weights towards the served model's, `anchor ||theta - theta_served||^2
    /// / 2` added to the loss (L2-SP); 0 (default): none. The NLL's gradients are large: on the
    /// shipped model 10 restrains a fine-tune little and 1e4 keeps its walk
    /// (results/adaptation-hold).
    pub anchor: f64,
    /// Threads for training: leave cores to the sim and the planner.
    pub train_threads: usize,
    /// Steps of the held-out open-loop rollout error (the walking planner's horizon): reported
    /// with every update, and the publishing rule under `judge = "rollout"`.
    pub judge_horizon: usize,
    /// What a retrained model must beat to be published.
    pub judge: Judge,
    /// How `judge = "walk"` walks both models.
    pub walk_judge: WalkJudgeConfig,
    /// The frame a fine-tune fits the stream in (default `planner`). The held-out errors are
    /// taken in the same frame; the prior replay is fitted as it was recorded.
    pub fit_frame: FitFrame,
    /// The robot the models are for, as the sim's `[sim] env` names it (its MJCF and sidecar;
    /// default: the quadruped): the stream's sizes, an untrained model's layout, what the walk
    /// judge simulates. A checkpoint or a transition of another robot is refused.
    pub env: EnvConfig,
    /// Keep every retrained model, published or not, in `<data_dir>/model/candidates`
    /// (for `deploy/adapt`, which walks the rejected ones too).
    pub keep_candidates: bool,
    /// Older training data rehearsed in every fine-tune: a `replay.safetensors` of `hobble
    /// train` (e.g. the served model's own training set). Without it a fine-tune sees only the
    /// stream, the planner's own actions under one damage, and the planner then exploits the
    /// model off that band (RESULTS.md, "Online retraining under a fault").
    pub prior_replay: Option<PathBuf>,
    /// Prior transitions drawn per stream transition into each fine-tune's training set (whole
    /// episodes, at random, a new draw per retrain).
    pub prior_per_new: f64,
}

impl Default for ModelServerConfig {
    fn default() -> Self {
        Self {
            data_dir: "runs/model-server".into(),
            initial_checkpoint: Some("assets/models/quadruped-pe.safetensors".into()),
            start_untrained: false,
            model: ModelConfig::default(),
            capacity: 100_000,
            segment_records: 2_000,
            retrain_every_transitions: 2_000,
            retrain_every_s: 300.0,
            min_transitions: 500,
            holdout_every: 5,
            epochs: 5,
            learning_rate: None,
            trainable: Trainable::All,
            anchor: 0.0,
            train_threads: 1,
            judge_horizon: 15,
            judge: Judge::Walk,
            walk_judge: WalkJudgeConfig::default(),
            fit_frame: FitFrame::Planner,
            env: EnvConfig::default(),
            keep_candidates: false,
            prior_replay: None,
            prior_per_new: 1.0,
        }
    }
}

impl ModelServerConfig {
    fn fine_tune_options(&self) -> FineTuneOptions {
        FineTuneOptions {
            trainable: self.trainable,
            anchor: self.anchor,
        }
    }

    fn validate(&self) -> Result<()> {
        let positive = [
            ("capacity", self.capacity),
            ("segment_records", self.segment_records),
            ("retrain_every_transitions", self.retrain_every_transitions),
            ("train_threads", self.train_threads),
            ("judge_horizon", self.judge_horizon),
        ];
        for (key, value) in positive {
            if value == 0 {
                return Err(anyhow!("[model_server] {key} must be positive"));
            }
        }
        if self.epochs == 0 && self.judge != Judge::Always {
            return Err(anyhow!(
                "[model_server] epochs must be positive (0 only with judge = \"always\")"
            ));
        }
        if self.holdout_every < 2 {
            return Err(anyhow!("[model_server] holdout_every must be at least 2"));
        }
        if !(self.retrain_every_s.is_finite() && self.retrain_every_s > 0.0) {
            return Err(anyhow!("[model_server] retrain_every_s must be positive"));
        }
        if self
            .learning_rate
            .is_some_and(|rate| !(rate.is_finite() && rate > 0.0))
        {
            return Err(anyhow!(
                "[model_server] learning_rate must be a positive number"
            ));
        }
        self.fine_tune_options()
            .validate()
            .map_err(|e| anyhow!("[model_server] {e}"))?;
        if !(self.prior_per_new.is_finite() && self.prior_per_new >= 0.0) {
            return Err(anyhow!(
                "[model_server] prior_per_new must be a finite number >= 0, not {}",
                self.prior_per_new
            ));
        }
        self.walk_judge
            .validate()
            .map_err(|e| anyhow!("[model_server.walk_judge] {e}"))?;
        self.model
            .validate()
            .map_err(|e| anyhow!("[model_server] model: {e}"))
    }
}

/// The model in service: what `hobble/model/latest` answers.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ServedRecord {
    /// The server's epoch (see [`now_epoch`]); 0 in records written before epochs existed.
    #[serde(default)]
    epoch: u64,
    version: u64,
    holdout_mse: Option<f64>,
    /// File name of the checkpoint in `<data_dir>/model`.
    checkpoint: String,
}

struct Served {
    model: DynamicsModel,
    update: proto::ModelUpdate,
}

struct Server {
    config: ModelServerConfig,
    /// The robot's motor count: every transition's action and damage vector length.
    motors: usize,
    /// Every update this process publishes carries it (kept in `current.json`).
    epoch: u64,
    store: Mutex<ReplayStore>,
    served: Mutex<Served>,
    stats: Arc<ServiceStats>,
    /// Transitions received since the last retrain began.
    new_transitions: Mutex<(usize, Instant)>,
    /// The robot and damage vector of the latest transition: what the walk judge walks under.
    latest_damage: Mutex<Option<(String, Vec<f64>)>>,
    /// Each robot's damage as its sim's latest DamageEvent names it, with the faults' kinds: a
    /// damage vector reads a locked motor as dead.
    announced_damage: Mutex<HashMap<String, Damage>>,
    /// The served model's walk under a damage, until either changes: (version, damage, score).
    served_walk: Mutex<Option<(u64, Damage, WalkScore)>>,
    /// Retrains done, published or not (names the kept candidates).
    attempts: Mutex<u64>,
    /// `prior_replay`, loaded once.
    prior: Option<ReplayBuffer>,
    /// The robot's mirror, with `fit_frame = "planner"` and a planner that consults the model
    /// through it under some damages.
    planner_mirror: Option<Mirror>,
    stop: AtomicBool,
}

/// A new epoch: unix milliseconds now. Planners order updates by (epoch, version), so a
/// model-server that starts again on an empty folder (versions from 1 again) is heard.
fn now_epoch() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_millis() as u64)
}

fn model_dir(config: &ModelServerConfig) -> PathBuf {
    config.data_dir.join("model")
}

/// `prior_replay`, checked against the robot's dimensions (the stream's).
fn load_prior(config: &ModelServerConfig, motors: usize) -> Result<Option<ReplayBuffer>> {
    let Some(path) = &config.prior_replay else {
        return Ok(None);
    };
    let prior = load_replay(path, usize::MAX)
        .with_context(|| format!("[model_server] prior_replay {}", path.display()))?;
    let dims = (prior.state_dim, prior.action_dim, prior.context_dim);
    let stream = (StateSet::Paper.dim(motors), motors, motors);
    if dims != stream {
        return Err(anyhow!(
            "[model_server] prior_replay {}: state, action and damage dimensions {dims:?}, the stream's are {stream:?}",
            path.display(),
        ));
    }
    Ok(Some(prior))
}

/// The model to serve at start (see [`initial_model_of`]), refused when it does not fit `robot`.
fn initial_model(
    config: &ModelServerConfig,
    robot: &RobotDescription,
) -> Result<(DynamicsModel, ServedRecord)> {
    let (model, record) = initial_model_of(config, robot)?;
    let expected = robot.state_layout(model.config.state);
    let got = &model.layout;
    if (got.state_dim, got.action_dim, got.context_dim)
        != (
            expected.state_dim,
            expected.action_dim,
            expected.context_dim,
        )
    {
        return Err(anyhow!(
            "[model_server] the model to serve predicts {} state / {} action / {} damage numbers; \
             {} ({} motors) has {} / {} / {} (set `initial_checkpoint` to a model of this robot, \
             or `start_untrained = true`, `--untrained` on the command line)",
            got.state_dim,
            got.action_dim,
            got.context_dim,
            robot.source_name,
            robot.motor_count(),
            expected.state_dim,
            expected.action_dim,
            expected.context_dim
        ));
    }
    Ok((model, record))
}

/// The model to serve at start: the one this server last published, else the initial
/// checkpoint, else an untrained one of the robot's layout (version 0: planners wait for
/// version 1).
fn initial_model_of(
    config: &ModelServerConfig,
    robot: &RobotDescription,
) -> Result<(DynamicsModel, ServedRecord)> {
    let dir = model_dir(config);
    let record_path = dir.join("current.json");
    if record_path.exists() {
        let mut record: ServedRecord = serde_json::from_slice(&std::fs::read(&record_path)?)
            .with_context(|| format!("reading {}", record_path.display()))?;
        if record.epoch == 0 {
            // Written before epochs: any epoch orders after the planners' 0.
            record.epoch = now_epoch();
        }
        let model = checkpoint::load(&dir.join(&record.checkpoint))
            .context("loading the model this server last published")?;
        return Ok((model, record));
    }
    match config
        .initial_checkpoint
        .as_ref()
        .filter(|_| !config.start_untrained)
    {
        Some(path) => {
            let model = checkpoint::load(path)
                .with_context(|| format!("[model_server] initial_checkpoint {}", path.display()))?;
            Ok((
                model,
                ServedRecord {
                    epoch: now_epoch(),
                    version: 1,
                    holdout_mse: None,
                    checkpoint: String::new(),
                },
            ))
        }
        None => Ok((
            DynamicsModel::new(config.model.clone(), robot.state_layout(config.model.state))?,
            ServedRecord {
                epoch: now_epoch(),
                version: 0,
                holdout_mse: None,
                checkpoint: String::new(),
            },
        )),
    }
}

fn update_message(
    stamper: &mut Stamper,
    model: &DynamicsModel,
    record: &ServedRecord,
    validation: Option<proto::ValidationMetrics>,
    transitions: u64,
    train_seconds: f64,
) -> Result<proto::ModelUpdate> {
    Ok(proto::ModelUpdate {
        header: Some(stamper.header()),
        version: record.version,
        epoch: record.epoch,
        checkpoint: checkpoint::to_bytes(model)?,
        validation,
        transitions,
        train_seconds,
    })
}

/// A Transition from `key`, decoded and checked (sizes, finiteness, and the robot it names is the
/// key's): what the bus subscriber and a recording's import both store.
fn checked_transition(
    key: &str,
    payload: &[u8],
    motors: usize,
) -> Result<(proto::Transition, CheckedTransition), BusError> {
    let message = decode::<proto::Transition>(payload)?;
    let checked = transition_of(&message)?;
    if checked.motor_count() != motors {
        return Err(BusError::Dimension {
            field: "action",
            got: checked.motor_count(),
            expected: motors,
        });
    }
    if keys::robot_of(key) != Some(checked.robot.as_str()) {
        return Err(BusError::WrongRobot {
            got: checked.robot.clone(),
            expected: keys::robot_of(key).unwrap_or("?").into(),
        });
    }
    Ok((message, checked))
}

/// Robots whose announced damage the model-server keeps: a bus of more sims than this is not
/// one deployment, and the map must not grow without bound on hostile input.
const MAX_ANNOUNCING_ROBOTS: usize = 64;

/// A sim's DamageEvent on `key`, checked: the robot it names is the key's, the damage is the
/// robot's size, and its faults are known modes of known motors.
fn checked_damage_event(
    key: &str,
    payload: &[u8],
    motors: usize,
) -> Result<(String, Damage), BusError> {
    let message = decode::<proto::DamageEvent>(payload)?;
    if keys::robot_of(key) != Some(message.robot_id.as_str()) {
        return Err(BusError::WrongRobot {
            got: message.robot_id.clone(),
            expected: keys::robot_of(key).unwrap_or("?").into(),
        });
    }
    if message.damage.len() != motors {
        return Err(BusError::Dimension {
            field: "damage",
            got: message.damage.len(),
            expected: motors,
        });
    }
    let damage = damage_of(&message)?;
    Ok((message.robot_id, damage))
}

/// The damage a damage vector stands for: a sim's announced damage while it has this vector (so a
/// locked motor reads locked), `robot`'s alone when named, else any robot's; otherwise as the
/// vector reads (`Damage::from_health_vector`: a 0 is a dead motor).
fn damage_read(
    announced: &HashMap<String, Damage>,
    robot: Option<&str>,
    vector: &[f64],
    motors: usize,
) -> Damage {
    let matches = |damage: &&Damage| damage.health_vector(motors) == vector;
    match robot {
        Some(robot) => announced.get(robot).filter(matches).cloned(),
        None => announced.values().find(matches).cloned(),
    }
    .unwrap_or_else(|| Damage::from_health_vector(vector))
}

/// Adds the transitions of MCAP recordings (`hobble record`) to the replay set, as if they had
/// just arrived on the bus: training on yesterday's data. Returns (added, refused).
fn import_recordings(
    store: &mut ReplayStore,
    files: &[PathBuf],
    motors: usize,
) -> Result<(usize, usize)> {
    let (mut total_added, mut total_refused) = (0, 0);
    for file in files {
        let (mut added, mut refused) = (0, 0);
        let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
        let recording = crate::record::read_recording(&bytes)
            .with_context(|| format!("{} is not a readable MCAP recording", file.display()))?;
        if let Some(reason) = &recording.truncated {
            tracing::warn!(file = %file.display(), reason, "the recording ends early: importing what it holds");
        }
        for message in recording
            .messages
            .iter()
            .filter(|m| m.message_type == "hobble.v1.Transition")
        {
            match checked_transition(&message.key, &message.payload, motors) {
                Ok((transition, checked)) => {
                    store.append(&transition, checked)?;
                    added += 1;
                }
                Err(e) => {
                    refused += 1;
                    tracing::debug!(error = %e, key = %message.key, "recorded transition refused");
                }
            }
        }
        tracing::info!(file = %file.display(), added, refused, "recording imported");
        total_added += added;
        total_refused += refused;
    }
    Ok((total_added, total_refused))
}

/// Runs the model-server; `recordings` are MCAP files whose transitions join the replay set first.
pub fn run(config: ModelServerConfig, bus: BusConfig, recordings: &[PathBuf]) -> Result<()> {
    config.validate()?;
    let robot = crate::sim::env::describe(&config.env).context("[model_server] env: the robot")?;
    let (model, record) = initial_model(&config, &robot)?;
    let prior = load_prior(&config, robot.motor_count())?;
    let planner_mirror = planner_mirror(&config, &robot)?;
    let (mut store, recovery) = ReplayStore::open(
        &config.data_dir.join("replay"),
        config.segment_records,
        config.capacity,
    )?;
    let (imported, import_refused) =
        import_recordings(&mut store, recordings, robot.motor_count())?;
    tracing::info!(
        segments = recovery.segments,
        transitions = recovery.records,
        cut_bytes = recovery.truncated_bytes,
        invalid = recovery.invalid_records,
        skipped_spans = recovery.skipped_spans,
        skipped_bytes = recovery.skipped_bytes,
        version = record.version,
        prior_transitions = prior.as_ref().map_or(0, ReplayBuffer::len),
        imported,
        import_refused,
        "replay set and model loaded"
    );
    runtime()?.block_on(serve(
        config,
        bus,
        model,
        record,
        store,
        prior,
        planner_mirror,
    ))
}

/// The mirror a fine-tune fits the stream through (`FitFrame::Planner`): none when the planner
/// never consults the model through one.
fn planner_mirror(config: &ModelServerConfig, robot: &RobotDescription) -> Result<Option<Mirror>> {
    if config.fit_frame != FitFrame::Planner || config.walk_judge.mirror_when_dead.is_empty() {
        return Ok(None);
    }
    Mirror::for_robot(robot).map(Some).with_context(|| {
        "[model_server] fit_frame = \"planner\" with a non-empty walk_judge.mirror_when_dead \
         needs the robot's mirror (set fit_frame = \"robot\", or mirror_when_dead = [])"
    })
}

/// A subscriber on `key_expr` whose callback hands each sample's key and payload to `handle`;
/// what `handle` refuses is counted under the sample's key and the reason (`ServiceStats::reject`).
async fn subscribe_checked(
    session: &zenoh::Session,
    key_expr: &'static str,
    stats: Arc<ServiceStats>,
    handle: impl Fn(&str, &[u8]) -> Result<(), BusError> + Send + Sync + 'static,
) -> Result<zenoh::pubsub::Subscriber<()>> {
    session
        .declare_subscriber(key_expr)
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            if let Err(e) = handle(key, &sample.payload().to_bytes()) {
                stats.reject(key, &e);
            }
        })
        .await
        .map_err(|e| anyhow!("subscribing to {key_expr}: {e}"))
}

async fn serve(
    config: ModelServerConfig,
    bus: BusConfig,
    model: DynamicsModel,
    record: ServedRecord,
    store: ReplayStore,
    prior: Option<ReplayBuffer>,
    planner_mirror: Option<Mirror>,
) -> Result<()> {
    let session = bus.open().await?;
    // The robot's motor count (`initial_model` checked the model against the robot).
    let motors = model.layout.action_dim;
    let stats = Arc::new(ServiceStats::new("model-server", "model-server", ""));
    let mut stamper = Stamper::new("model-server");
    let update = update_message(&mut stamper, &model, &record, None, store.len() as u64, 0.0)?;
    stats.set("model_version", record.version as f64);
    stats.set("replay_transitions", store.len() as f64);
    // What the folder held when this process started (recovered + imported): a restart's
    // measure of what survived (`hobble bench chaos`).
    stats.set("replay_at_start", store.len() as f64);
    let server = Arc::new(Server {
        config,
        motors,
        epoch: record.epoch,
        store: Mutex::new(store),
        served: Mutex::new(Served { model, update }),
        stats: stats.clone(),
        new_transitions: Mutex::new((0, Instant::now())),
        latest_damage: Mutex::new(None),
        announced_damage: Mutex::new(HashMap::new()),
        served_walk: Mutex::new(None),
        attempts: Mutex::new(0),
        prior,
        planner_mirror,
        stop: AtomicBool::new(false),
    });

    // Ingestion (disk writes, a segment's fsync, the store's lock that a retrain holds while it
    // takes its snapshot) runs on a writer thread of its own: zenoh's callback only checks and
    // queues. A full queue drops the transition and counts it (`transitions_dropped`).
    let (queue, pending) = sync_channel::<(proto::Transition, CheckedTransition)>(INGEST_QUEUE);
    let writer = {
        let server = server.clone();
        std::thread::Builder::new()
            .name("replay-writer".into())
            .spawn(move || server.writer_loop(&pending))
            .context("starting the replay writer thread")?
    };
    let transitions = {
        let server = server.clone();
        subscribe_checked(
            &session,
            keys::ALL_TRANSITIONS,
            stats.clone(),
            move |key, bytes| {
                let received = checked_transition(key, bytes, motors)?;
                if let Err(TrySendError::Full(_)) = queue.try_send(received) {
                    server.stats.incr("transitions_dropped");
                }
                Ok(())
            },
        )
        .await?
    };
    // The sims' damage events: the kinds of their faults, which the stream's damage vectors do
    // not carry (the walk judge walks a locked motor locked, not dead).
    let damage_events = {
        let server = server.clone();
        subscribe_checked(
            &session,
            keys::ALL_DAMAGE,
            stats.clone(),
            move |key, bytes| {
                let (robot, damage) = checked_damage_event(key, bytes, motors)?;
                let mut announced = server
                    .announced_damage
                    .lock()
                    .unwrap_or_else(|p| p.into_inner());
                if announced.len() < MAX_ANNOUNCING_ROBOTS || announced.contains_key(&robot) {
                    announced.insert(robot, damage);
                } else {
                    server.stats.incr("damage_events_dropped");
                }
                Ok(())
            },
        )
        .await?
    };
    let latest = session
        .declare_queryable(keys::MODEL_LATEST)
        .await
        .map_err(|e| anyhow!("declaring {}: {e}", keys::MODEL_LATEST))?;
    {
        let server = server.clone();
        tokio::spawn(async move {
            while let Ok(query) = latest.recv_async().await {
                let bytes = server
                    .served
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .update
                    .encode_to_vec();
                server.stats.incr("latest_queries");
                if let Err(e) = query.reply(keys::MODEL_LATEST, bytes).await {
                    tracing::warn!(error = %e, "could not answer a model query");
                }
            }
        });
    }
    let publisher = session
        .declare_publisher(keys::MODEL_UPDATE)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(|e| anyhow!("declaring {}: {e}", keys::MODEL_UPDATE))?;
    let _token = announce(&session, stats.clone(), Duration::from_secs(1)).await?;
    tracing::info!(
        epoch = server.epoch,
        version = server
            .served
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .update
            .version,
        "model-server running"
    );

    let mut trainer = {
        let server = server.clone();
        spawn_worker("training", move || {
            server.training_loop(&publisher, stamper)
        })?
    };
    tokio::select! {
        _ = shutdown_signal() => {}
        result = &mut trainer => worker_result(result, "training")?,
    }
    // A fit in progress is abandoned: the served model and every stored transition are on disk.
    // No more transitions come in; those queued are written before the process ends.
    drop(trainer);
    drop(transitions);
    drop(damage_events);
    server.stop.store(true, Ordering::Relaxed);
    let _ = tokio::task::spawn_blocking(move || writer.join()).await;
    session
        .close()
        .await
        .map_err(|e| anyhow!("closing the session: {e}"))?;
    Ok(())
}

/// Transitions checked and waiting for the replay writer: 80 s of one robot at 25 Hz.
const INGEST_QUEUE: usize = 2000;

/// Publish stamp -> now, in ms. The stamp is the sender's: saturating, so that a hostile or
/// skewed one (i64::MIN, far in the future) gives an extreme sample instead of an overflow panic
/// on the writer thread.
fn ingest_latency_ms(stamp_unix_ns: i64, now_unix_ns: i64) -> f64 {
    now_unix_ns.saturating_sub(stamp_unix_ns) as f64 / 1e6
}

impl Server {
    /// Writes queued transitions until the server stops, then what is left in the queue.
    fn writer_loop(&self, pending: &Receiver<(proto::Transition, CheckedTransition)>) {
        // The sim's publish stamp -> written: how long a transition waits to be acknowledged
        // (the sim and the model-server share a clock on one host; across hosts it includes
        // their clock offset).
        let mut latency = Percentiles::new(2048);
        let mut written = 0u64;
        let mut write = |message: &proto::Transition, transition| {
            self.ingest(message, transition);
            let stamp = message.header.as_ref().map_or(0, |h| h.stamp_unix_ns);
            latency.push(ingest_latency_ms(stamp, crate::bus::codec::unix_ns()));
            written += 1;
            if written.is_multiple_of(64) {
                for (name, q) in [
                    ("ingest_latency_ms_p50", 0.5),
                    ("ingest_latency_ms_p99", 0.99),
                ] {
                    self.stats.set(name, latency.quantile(q).unwrap_or(0.0));
                }
            }
        };
        loop {
            match pending.recv_timeout(Duration::from_millis(100)) {
                Ok((message, transition)) => write(&message, transition),
                Err(RecvTimeoutError::Timeout) if self.stop.load(Ordering::Relaxed) => break,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        while let Ok((message, transition)) = pending.try_recv() {
            write(&message, transition);
        }
    }

    fn ingest(&self, message: &proto::Transition, transition: CheckedTransition) {
        let damage = (transition.robot.clone(), transition.next.damage.clone());
        let mut store = self.store.lock().unwrap_or_else(|p| p.into_inner());
        match store.append(message, transition) {
            Ok(()) => self.stats.incr("transitions_stored"),
            Err(e) => {
                // Still in memory; the disk problem is loud, not silent.
                self.stats.incr("store_errors");
                tracing::error!(error = %format!("{e:#}"), "could not write a transition to disk");
            }
        }
        self.stats.set("replay_transitions", store.len() as f64);
        drop(store);
        *self.latest_damage.lock().unwrap_or_else(|p| p.into_inner()) = Some(damage);
        self.new_transitions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .0 += 1;
    }

    fn due(&self) -> bool {
        let (new, since) = *self
            .new_transitions
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let enough = self.store.lock().unwrap_or_else(|p| p.into_inner()).len()
            >= self.config.min_transitions;
        enough
            && (new >= self.config.retrain_every_transitions
                || (new > 0 && since.elapsed().as_secs_f64() >= self.config.retrain_every_s))
    }

    fn training_loop(
        &self,
        publisher: &zenoh::pubsub::Publisher<'static>,
        mut stamper: Stamper,
    ) -> Result<()> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(self.config.train_threads)
            .thread_name(|i| format!("train-{i}"))
            .build()?;
        while !self.stop.load(Ordering::Relaxed) {
            if !self.due() {
                std::thread::sleep(Duration::from_millis(200));
                continue;
            }
            *self
                .new_transitions
                .lock()
                .unwrap_or_else(|p| p.into_inner()) = (0, Instant::now());
            match pool.install(|| self.retrain(&mut stamper)) {
                Ok(Some(update)) => {
                    let version = update.version;
                    match publisher.put(update.encode_to_vec()).wait() {
                        Ok(()) => self.stats.incr("updates_published"),
                        Err(e) => {
                            tracing::warn!(error = %e, version, "publishing a model update failed")
                        }
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    self.stats.incr("retrain_errors");
                    tracing::error!(error = %format!("{e:#}"), "retraining failed; the model in service stays");
                }
            }
        }
        Ok(())
    }

    /// One retrain: fit a copy of the served model on the training chunks, judge both (walking
    /// under the stream's damage, or predicting the held-out chunks), and serve the new one if it
    /// is at least as good.
    fn retrain(&self, stamper: &mut Stamper) -> Result<Option<proto::ModelUpdate>> {
        let began = Instant::now();
        let snapshot = self
            .store
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .snapshot();
        let (mut train, mut holdout) =
            replay_buffers(&snapshot, self.config.holdout_every, self.motors);
        if holdout.is_empty() {
            tracing::info!("no held-out chunk yet: waiting for more data before retraining");
            return Ok(None);
        }
        let mut mirrored = 0;
        if let Some(mirror) = &self.planner_mirror {
            // The segments carry no robot id: each vector is read with any robot's kinds.
            let sets = &self.config.walk_judge.mirror_when_dead;
            let consulted_mirrored = |context: &[f32]| {
                let vector: Vec<f64> = context.iter().map(|&h| f64::from(h)).collect();
                consults_mirror(&self.damage_read(None, &vector), self.motors, sets)
            };
            (train, mirrored) = in_planner_frame(&train, mirror, consulted_mirrored)
                .context("the stream in the planner's frame")?;
            (holdout, _) = in_planner_frame(&holdout, mirror, consulted_mirrored)
                .context("the held-out stream in the planner's frame")?;
        }
        let (mut candidate, version) = {
            let served = self.served.lock().unwrap_or_else(|p| p.into_inner());
            (served.model.clone(), served.update.version)
        };
        let stream_transitions = train.len();
        if let Some(prior) = &self.prior {
            // A new draw per retrain, reproducible from the served version and the attempt.
            let attempt = *self.attempts.lock().unwrap_or_else(|p| p.into_inner());
            let mut rng = ChaCha8Rng::seed_from_u64((version << 20) ^ attempt);
            let wanted = (stream_transitions as f64 * self.config.prior_per_new).round() as usize;
            train
                .extend(&prior.sample_segments(wanted, &mut rng))
                .context("adding the prior replay")?;
        }
        // The served model's scores, taken from its copy before that copy trains.
        let scale = delta_scale(&holdout);
        let horizon = self.config.judge_horizon;
        let before = holdout_error(&candidate, &holdout, &scale)?;
        // The judge needs held-out segments at least one horizon long; shorter ones judge one step.
        let rollout_before = rollout_error(&candidate, &holdout, &scale, horizon).ok();
        let judged_damage = match self
            .latest_damage
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
        {
            Some((robot, vector)) => self.damage_read(Some(&robot), &vector),
            None => Damage::none(),
        };
        // An untrained model (version 0) has nothing to defend: any trained one replaces it.
        let walk_before = match (self.config.judge, version) {
            (Judge::Walk, 1..) => Some(self.served_walk(&candidate, version, &judged_damage)?),
            _ => None,
        };
        // A trained model keeps its input statistics; an untrained one (version 0) gets them from the data.
        let (epochs_run, fit_seconds) = if self.config.epochs == 0 {
            // `judge = "always"` with 0 epochs: the served weights (and config) again, as a new
            // version.
            (0, 0.0)
        } else {
            candidate.config.epochs = self.config.epochs;
            if let Some(rate) = self.config.learning_rate {
                candidate.config.learning_rate = rate;
            }
            let report = if version == 0 {
                fit(&mut candidate, &train)
            } else {
                fine_tune_with(&mut candidate, &train, &self.config.fine_tune_options())
            }
            .context("fitting")?;
            (report.epochs_run, report.wall_seconds)
        };
        let after = holdout_error(&candidate, &holdout, &scale)?;
        let rollout_after =
            rollout_before.and_then(|_| rollout_error(&candidate, &holdout, &scale, horizon).ok());
        let attempt = {
            let mut attempts = self.attempts.lock().unwrap_or_else(|p| p.into_inner());
            *attempts += 1;
            *attempts
        };
        if self.config.keep_candidates {
            let dir = model_dir(&self.config).join("candidates");
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            atomic_file::write(
                &dir.join(format!("retrain-{attempt:04}.safetensors")),
                &checkpoint::to_bytes(&candidate)?,
            )?;
        }
        let (judged_before, judged_after) = match (rollout_before, rollout_after) {
            (Some(b), Some(a)) => (b.mse, a.mse),
            _ => (before.mse, after.mse),
        };
        let walk_after = match walk_before {
            Some(_) => Some(
                walk_score(
                    &candidate,
                    &judged_damage,
                    &self.config.walk_judge,
                    &self.config.env,
                )
                .context("walking the retrained model")?,
            ),
            None => None,
        };
        let seconds = began.elapsed().as_secs_f64();
        self.stats.incr("retrains");
        self.stats.set("last_retrain_s", seconds);
        // The fit alone: the rest of a retrain is the judge (walking episodes or held-out rollouts).
        self.stats.set("last_fit_s", fit_seconds);
        self.stats.set("holdout_mse", after.mse);
        self.stats.set("holdout_rollout_mse", judged_after);
        if let Some(walk) = &walk_after {
            self.stats.set("candidate_walk_score", walk.score);
        }
        let damage_spec = judged_damage.to_string();
        tracing::info!(
            attempt, train = train.len(), stream = stream_transitions, mirrored, prior = train.len() - stream_transitions, holdout = holdout.len(), epochs = epochs_run, mse_before = before.mse, mse_after = after.mse,
            rollout_mse_before = judged_before, rollout_mse_after = judged_after, horizon,
            walk_before = walk_before.as_ref().map(|w| w.score), walk_after = walk_after.as_ref().map(|w| w.score),
            falls_before = walk_before.as_ref().map(|w| w.falls), falls_after = walk_after.as_ref().map(|w| w.falls),
            damage = %damage_spec, seconds, "retrained"
        );
        let accepted = match (&walk_before, &walk_after) {
            (Some(served), Some(candidate)) => candidate.at_least(served),
            _ if matches!(self.config.judge, Judge::Walk | Judge::Always) => true,
            _ => judged_after < judged_before,
        };
        if !accepted {
            self.stats.incr("updates_rejected");
            match self.config.judge {
                Judge::Walk => tracing::info!(version, damage = %damage_spec, "the retrained model walks worse than the served one: version {version} stays"),
                Judge::Rollout => tracing::info!(version, "the retrained model does not predict the held-out data better over the horizon: version {version} stays"),
                Judge::Always => unreachable!("`always` accepts every model"),
            }
            return Ok(None);
        }
        let version = version + 1;
        let validation = proto::ValidationMetrics {
            mse: after.mse,
            nll: after.nll,
            previous_mse: before.mse,
            samples: after.samples as u64,
            rollout_mse: rollout_after.map_or(0.0, |r| r.mse),
            previous_rollout_mse: rollout_before.map_or(0.0, |r| r.mse),
            rollout_horizon: rollout_after.map_or(0, |r| r.horizon as u32),
            walk_score: walk_after.as_ref().map(|w| w.score),
            previous_walk_score: walk_before.as_ref().map(|w| w.score),
            walk_damage: walk_after
                .as_ref()
                .map(|_| damage_spec.clone())
                .unwrap_or_default(),
        };
        let record = ServedRecord {
            epoch: self.epoch,
            version,
            holdout_mse: Some(after.mse),
            checkpoint: format!("model-v{version:06}.safetensors"),
        };
        let update = update_message(
            stamper,
            &candidate,
            &record,
            Some(validation),
            snapshot.len() as u64,
            seconds,
        )?;
        self.persist(&candidate, &record)?;
        if let Some(walk) = walk_after {
            *self.served_walk.lock().unwrap_or_else(|p| p.into_inner()) =
                Some((version, judged_damage, walk));
        }
        *self.served.lock().unwrap_or_else(|p| p.into_inner()) = Served {
            model: candidate,
            update: update.clone(),
        };
        self.stats.set("model_version", version as f64);
        Ok(Some(update))
    }

    /// The served model's walk under `damage` (`judged_damage` is what that vector stands for),
    /// measured once per (version, damage).
    fn served_walk(
        &self,
        served: &DynamicsModel,
        version: u64,
        judged_damage: &Damage,
    ) -> Result<WalkScore> {
        if let Some((v, d, score)) = self
            .served_walk
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
        {
            if *v == version && d == judged_damage {
                return Ok(score.clone());
            }
        }
        let score = walk_score(
            served,
            judged_damage,
            &self.config.walk_judge,
            &self.config.env,
        )
        .context("walking the served model")?;
        self.stats.set("served_walk_score", score.score);
        *self.served_walk.lock().unwrap_or_else(|p| p.into_inner()) =
            Some((version, judged_damage.clone(), score.clone()));
        Ok(score)
    }

    /// See [`damage_read`], with the damages announced so far.
    fn damage_read(&self, robot: Option<&str>, vector: &[f64]) -> Damage {
        damage_read(
            &self
                .announced_damage
                .lock()
                .unwrap_or_else(|p| p.into_inner()),
            robot,
            vector,
            self.motors,
        )
    }

    /// The versioned checkpoint first, then the record naming it (each written atomically): a
    /// crash between the two serves the old version again, never a record without its model.
    fn persist(&self, model: &DynamicsModel, record: &ServedRecord) -> Result<()> {
        let dir = model_dir(&self.config);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        atomic_file::write(&dir.join(&record.checkpoint), &checkpoint::to_bytes(model)?)?;
        let previous: Option<ServedRecord> = std::fs::read(dir.join("current.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        atomic_file::write(
            &dir.join("current.json"),
            &serde_json::to_vec_pretty(record)?,
        )?;
        if let Some(previous) =
            previous.filter(|p| !p.checkpoint.is_empty() && p.checkpoint != record.checkpoint)
        {
            let _ = std::fs::remove_file(dir.join(previous.checkpoint));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hostile_publish_stamp_gives_an_extreme_latency_not_a_panic() {
        assert_eq!(ingest_latency_ms(1_000_000, 3_500_000), 2.5);
        assert_eq!(ingest_latency_ms(i64::MIN, 0), i64::MAX as f64 / 1e6);
        assert_eq!(ingest_latency_ms(i64::MAX, -1), i64::MIN as f64 / 1e6);
    }

    #[test]
    fn the_fine_tune_settings_parse_and_bad_ones_are_named() {
        let held: ModelServerConfig =
            toml::from_str("trainable = \"damage_inputs\"\nanchor = 10.0\n").unwrap();
        held.validate().unwrap();
        assert_eq!(
            held.fine_tune_options(),
            FineTuneOptions {
                trainable: Trainable::DamageInputs,
                anchor: 10.0
            }
        );
        let error = toml::from_str::<ModelServerConfig>("trainable = \"first_layer\"\n")
            .unwrap_err()
            .to_string();
        assert!(error.contains("damage_inputs"), "{error}");
        let negative = ModelServerConfig {
            anchor: -1.0,
            ..ModelServerConfig::default()
        };
        let error = negative.validate().unwrap_err().to_string();
        assert!(error.contains("[model_server] `anchor`"), "{error}");
    }

    /// A sim's damage event names the kinds the stream's vectors cannot: a locked motor is read
    /// locked while the robot's vector is the announced one, and dead otherwise. A hostile event
    /// is refused with its reason.
    #[test]
    fn an_announced_lock_is_read_as_a_lock_and_a_hostile_damage_event_is_refused() {
        let motors = 8;
        let locked: Damage = "1:locked".parse().unwrap();
        let mut announced = HashMap::new();
        announced.insert("r0".to_string(), locked.clone());
        let vector = locked.health_vector(motors);
        assert_eq!(damage_read(&announced, Some("r0"), &vector, motors), locked);
        assert_eq!(damage_read(&announced, None, &vector, motors), locked);
        let dead: Damage = "1:dead".parse().unwrap();
        assert_eq!(damage_read(&announced, Some("r1"), &vector, motors), dead);
        let other = "2:dead".parse::<Damage>().unwrap().health_vector(motors);
        assert_eq!(
            damage_read(&announced, Some("r0"), &other, motors),
            "2:dead".parse().unwrap()
        );

        let event = |robot: &str, damage: &Damage, motors: usize| {
            proto::DamageEvent {
                header: Some(Stamper::new("sim-r0").header()),
                robot_id: robot.into(),
                damage: damage.health_vector(motors),
                faults: crate::bus::codec::motor_statuses(
                    damage,
                    &["m0", "m1", "m2", "m3", "m4", "m5", "m6", "m7", "m8", "m9"][..motors],
                ),
                ..Default::default()
            }
            .encode_to_vec()
        };
        let key = keys::damage("r0");
        assert_eq!(
            checked_damage_event(&key, &event("r0", &locked, motors), motors).unwrap(),
            ("r0".to_string(), locked.clone())
        );
        let refused = |payload: &[u8]| {
            checked_damage_event(&key, payload, motors)
                .unwrap_err()
                .to_string()
        };
        assert!(refused(&event("r1", &locked, motors)).contains("r1"));
        assert!(refused(&event("r0", &locked, 10)).contains("10"));
        assert!(!refused(&[0xff, 0xff, 0xff]).is_empty());
    }

    /// The stream is fitted in the planner's frame by default, through the robot's mirror;
    /// `robot` fits it as recorded, and a robot without a mirror is refused with what to change.
    #[test]
    fn the_fit_frame_follows_the_planner_s_mirror_and_a_robot_without_one_is_named() {
        let quadruped = RobotDescription::quadruped().unwrap();
        let default = ModelServerConfig::default();
        assert_eq!(default.fit_frame, FitFrame::Planner);
        assert!(planner_mirror(&default, &quadruped).unwrap().is_some());
        let robot: ModelServerConfig = toml::from_str("fit_frame = \"robot\"\n").unwrap();
        assert!(planner_mirror(&robot, &quadruped).unwrap().is_none());
        let never_mirrored: ModelServerConfig =
            toml::from_str("[walk_judge]\nmirror_when_dead = []\n").unwrap();
        assert!(planner_mirror(&never_mirrored, &quadruped)
            .unwrap()
            .is_none());
        let mut no_mirror = quadruped.clone();
        no_mirror.mirror = None;
        let error = format!("{:#}", planner_mirror(&default, &no_mirror).unwrap_err());
        assert!(error.contains("fit_frame = \"robot\""), "{error}");
        let error = toml::from_str::<ModelServerConfig>("fit_frame = \"mirror\"\n")
            .unwrap_err()
            .to_string();
        assert!(error.contains("planner"), "{error}");
    }

    #[test]
    fn a_fresh_data_folder_gets_a_new_epoch_and_a_kept_one_keeps_its_own() {
        let dir = tempfile::tempdir().unwrap();
        let config = ModelServerConfig {
            data_dir: dir.path().to_path_buf(),
            initial_checkpoint: None,
            model: ModelConfig {
                hidden: vec![8],
                weight_decay: vec![0.0; 2],
                ..ModelConfig::default()
            },
            ..ModelServerConfig::default()
        };
        let before = now_epoch();
        let quadruped = RobotDescription::quadruped().unwrap();
        let (model, fresh) = initial_model(&config, &quadruped).unwrap();
        // The quadruped's model is no hexapod's: refused, naming both.
        let hexapod = crate::sim::env::describe(&EnvConfig {
            asset: Some(
                std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml"),
            ),
            ..EnvConfig::default()
        })
        .unwrap();
        let shipped = ModelServerConfig {
            initial_checkpoint: Some(
                std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("assets/models/quadruped-pe.safetensors"),
            ),
            ..config.clone()
        };
        let error = format!("{:#}", initial_model(&shipped, &hexapod).unwrap_err());
        assert!(error.contains("26 state / 8 action / 8 damage"), "{error}");
        assert!(error.contains("has 34 / 12 / 12"), "{error}");
        assert!(error.contains("start_untrained"), "{error}");
        // A TOML config cannot say "no checkpoint"; `start_untrained` can, for any robot.
        let untrained: ModelServerConfig = toml::from_str(&format!(
            "data_dir = {:?}\nstart_untrained = true\n[model]\nhidden = [8]\nweight_decay = [0.0, 0.0]\n",
            dir.path().join("hexapod")
        ))
        .unwrap();
        assert!(
            untrained.initial_checkpoint.is_some(),
            "the default stays the quadruped's"
        );
        let (hexapod_model, record) = initial_model(&untrained, &hexapod).unwrap();
        assert_eq!(record.version, 0);
        assert_eq!(
            hexapod_model.layout,
            hexapod.state_layout(hexapod_model.config.state)
        );
        assert!(fresh.epoch >= before && fresh.version == 0, "{fresh:?}");
        // A published model: the record names its epoch, and a restart serves under it.
        let model_dir = model_dir(&config);
        std::fs::create_dir_all(&model_dir).unwrap();
        std::fs::write(
            model_dir.join("model-v000002.safetensors"),
            checkpoint::to_bytes(&model).unwrap(),
        )
        .unwrap();
        let record = |epoch: Option<u64>| {
            let epoch = epoch.map_or(String::new(), |e| format!(r#""epoch": {e}, "#));
            format!(
                r#"{{{epoch}"version": 2, "holdout_mse": null, "checkpoint": "model-v000002.safetensors"}}"#
            )
        };
        std::fs::write(model_dir.join("current.json"), record(Some(42))).unwrap();
        let (_, kept) = initial_model(&config, &quadruped).unwrap();
        assert_eq!((kept.epoch, kept.version), (42, 2));
        // A record from before epochs: a new epoch, which orders after the planners' 0.
        std::fs::write(model_dir.join("current.json"), record(None)).unwrap();
        let (_, old) = initial_model(&config, &quadruped).unwrap();
        assert!(old.epoch >= before && old.version == 2, "{old:?}");
    }
}
