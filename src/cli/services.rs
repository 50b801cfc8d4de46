//! The service subcommands (sim, planner, model-server) and the operator tools (fault, reward,
//! monitor). Each reads configs/services.toml (or defaults) and applies its flags on top.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};

use crate::bus::access::Role;
use crate::bus::codec::FaultChange;
use crate::bus::BusConfig;
use crate::plan::reward::Objective;
use crate::plan::{RewardSpec, WALKING_SPEED_M_S};
use crate::services::config::ServicesConfig;
use crate::services::sim::Clock;
use crate::services::{self, client, monitor};
use crate::sim::MotorFault;

/// Where to meet the bus (replaces the config file's `[bus]` keys that are given).
#[derive(Debug, Clone, clap::Args)]
pub struct BusArgs {
    /// Services config (TOML: [bus], [sim], [planner], [model_server]); defaults without it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// zenoh json5 config (default: deploy/zenoh.json5 as compiled in).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Endpoint to connect to (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
    /// Credentials file (`user:password` lines, mode 0600; `deploy/setup` writes
    /// deploy/credentials): authenticate and enforce the role ACL (ARCHITECTURE.md, "Access").
    #[arg(long)]
    pub credentials: Option<PathBuf>,
    /// TLS folder (`deploy/make-tls DIR`: ca.pem, node.pem, node.key): mutual TLS on `tls/`
    /// endpoints (ARCHITECTURE.md, "Access").
    #[arg(long)]
    pub tls: Option<PathBuf>,
    /// The role to authenticate as (default: the command's own: sim, planner, model-server;
    /// operator for fault and reward; monitor for monitor and record; sim for replay).
    #[arg(long, value_enum)]
    pub role: Option<Role>,
}

impl BusArgs {
    fn load(&self, role: Role) -> Result<(ServicesConfig, BusConfig)> {
        let config = ServicesConfig::load(self.config.as_deref())?;
        let mut bus = config.bus.clone();
        bus.role = Some(self.role.unwrap_or(role));
        if self.credentials.is_some() {
            bus.credentials = self.credentials.clone();
        }
        if self.zenoh_config.is_some() {
            bus.zenoh_config = self.zenoh_config.clone();
        }
        if self.tls.is_some() {
            bus.tls = self.tls.clone();
        }
        if !self.listen.is_empty() {
            bus.listen = self.listen.clone();
        }
        if !self.connect.is_empty() {
            bus.connect = self.connect.clone();
        }
        Ok((config, bus))
    }
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ClockArg {
    Realtime,
    Lockstep,
}

impl From<ClockArg> for Clock {
    fn from(c: ClockArg) -> Self {
        match c {
            ClockArg::Realtime => Clock::Realtime,
            ClockArg::Lockstep => Clock::Lockstep,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    #[arg(long)]
    pub robot: Option<String>,
    #[arg(long, value_enum)]
    pub clock: Option<ClockArg>,
    /// Damage at start (`none`, `3`, `3:dead,5:locked,1:weak=0.5`).
    #[arg(long)]
    pub damage: Option<String>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// The robot to simulate: an MJCF with its sidecar TOML beside it (e.g. assets/hexapod.xml;
    /// default: the quadruped). Its RobotSpec tells the other services.
    #[arg(long)]
    pub asset: Option<PathBuf>,
}

pub fn run_sim(args: SimArgs) -> Result<()> {
    let (config, bus) = args.bus.load(Role::Sim)?;
    let mut sim = config.sim;
    if let Some(robot) = args.robot {
        sim.robot = robot;
    }
    if let Some(clock) = args.clock {
        sim.clock = clock.into();
    }
    if let Some(damage) = args.damage {
        sim.initial_damage = damage;
    }
    if let Some(seed) = args.seed {
        sim.seed = seed;
    }
    if args.asset.is_some() {
        sim.env.asset = args.asset;
    }
    services::sim::run(sim, bus)
}

#[derive(Debug, clap::Args)]
pub struct PlannerArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    #[arg(long)]
    pub robot: Option<String>,
    #[arg(long, value_enum)]
    pub clock: Option<ClockArg>,
    /// CEM preset: walking, walking-sampled, walking-icem, walking-modulated, realtime-cpu, paper.
    #[arg(long)]
    pub preset: Option<String>,
    /// The damage vector the model sees: the sim's truth, the planner's estimate from the
    /// transitions (published on hobble/<robot>/damage_estimate), or none.
    #[arg(long, value_enum)]
    pub damage_source: Option<crate::plan::DamageSource>,
    /// Plan with this checkpoint instead of asking the model-server.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Make every plan this much slower (tests of the control loop's decoupling).
    #[arg(long)]
    pub plan_delay_ms: Option<u64>,
}

pub fn run_planner(args: PlannerArgs) -> Result<()> {
    let (config, bus) = args.bus.load(Role::Planner)?;
    let mut planner = config.planner;
    if let Some(robot) = args.robot {
        planner.robot = robot;
    }
    if let Some(clock) = args.clock {
        planner.clock = clock.into();
    }
    if let Some(preset) = args.preset {
        planner.preset = preset;
    }
    if args.checkpoint.is_some() {
        planner.checkpoint = args.checkpoint;
    }
    if let Some(source) = args.damage_source {
        planner.damage_source = source;
    }
    if let Some(delay) = args.plan_delay_ms {
        planner.plan_delay_ms = delay;
    }
    services::planner::run(planner, bus)
}

#[derive(Debug, clap::Args)]
pub struct ModelServerArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// Replay segments and served models go here.
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Model to serve before the first retrain.
    #[arg(long, conflicts_with = "untrained")]
    pub checkpoint: Option<PathBuf>,
    /// Start from an untrained model of the robot (`start_untrained`): planners wait for the
    /// first retrain.
    #[arg(long)]
    pub untrained: bool,
    /// The robot the models are for, as the sim's --asset (an MJCF with its sidecar beside it;
    /// default: the quadruped): the stream's sizes and what the walk judge simulates.
    #[arg(long)]
    pub asset: Option<PathBuf>,
    /// Retrain after this many new transitions.
    #[arg(long)]
    pub retrain_every: Option<usize>,
    /// Minimum transitions before the first retrain.
    #[arg(long)]
    pub min_transitions: Option<usize>,
    /// Epochs per retrain.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Adam's learning rate per fine-tune (default: the served model's own).
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// What a retrained model must beat to be published.
    #[arg(long, value_enum)]
    pub judge: Option<services::model_server::Judge>,
    /// Seconds per episode of the walk judge.
    #[arg(long)]
    pub judge_seconds: Option<f64>,
    /// Keep every retrained model in <data-dir>/model/candidates.
    #[arg(long)]
    pub keep_candidates: bool,
    /// Older training data (a `hobble train` replay.safetensors) rehearsed in every fine-tune.
    #[arg(long)]
    pub prior_replay: Option<PathBuf>,
    /// Prior transitions per stream transition in each fine-tune.
    #[arg(long)]
    pub prior_per_new: Option<f64>,
    /// MCAP recordings (`hobble record`) whose transitions join the replay set at start
    /// (repeatable): train from yesterday's data.
    #[arg(long)]
    pub replay: Vec<PathBuf>,
}

pub fn run_model_server(args: ModelServerArgs) -> Result<()> {
    let (config, bus) = args.bus.load(Role::ModelServer)?;
    let mut server = config.model_server;
    if let Some(dir) = args.data_dir {
        server.data_dir = dir;
    }
    if args.checkpoint.is_some() {
        server.initial_checkpoint = args.checkpoint;
        server.start_untrained = false;
    }
    if args.untrained {
        server.start_untrained = true;
    }
    if args.asset.is_some() {
        server.env.asset = args.asset;
    }
    if let Some(n) = args.retrain_every {
        server.retrain_every_transitions = n;
    }
    if let Some(n) = args.min_transitions {
        server.min_transitions = n;
    }
    if let Some(n) = args.epochs {
        server.epochs = n;
    }
    if args.learning_rate.is_some() {
        server.learning_rate = args.learning_rate;
    }
    if let Some(judge) = args.judge {
        server.judge = judge;
    }
    if let Some(seconds) = args.judge_seconds {
        server.walk_judge.seconds = seconds;
    }
    server.keep_candidates |= args.keep_candidates;
    if args.prior_replay.is_some() {
        server.prior_replay = args.prior_replay;
    }
    if let Some(ratio) = args.prior_per_new {
        server.prior_per_new = ratio;
    }
    services::model_server::run(server, bus, &args.replay)
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FaultModeArg {
    Dead,
    Locked,
    Weak,
}

#[derive(Debug, clap::Args)]
pub struct FaultArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    #[arg(long, default_value = "r0")]
    pub robot: String,
    /// Motor index (from 0) or name, checked against the robot's spec (the quadruped's: fl_hip,
    /// fl_knee, fr_hip, fr_knee, hl_hip, hl_knee, hr_hip, hr_knee).
    #[arg(long)]
    pub motor: Option<String>,
    #[arg(long, value_enum)]
    pub mode: Option<FaultModeArg>,
    /// Torque fraction kept by a weak motor, in (0, 1).
    #[arg(long)]
    pub factor: Option<f64>,
    /// Repair the motor (every motor without --motor).
    #[arg(long, conflicts_with = "mode")]
    pub heal: bool,
    #[arg(long, default_value_t = 5.0)]
    pub timeout_s: f64,
}

/// A motor given as an index or a name; a name is looked up in the robot's spec, which its sim
/// answers. Range checks stay with the sim, which answers them.
fn motor_of(text: &str, bus: &BusConfig, robot: &str, timeout: Duration) -> Result<usize> {
    if let Ok(index) = text.parse::<usize>() {
        return Ok(index);
    }
    let spec = services::runtime()?
        .block_on(client::robot_spec(bus, robot, timeout))
        .with_context(|| format!("looking up motor `{text}` in robot {robot}'s spec"))?;
    spec.motor_names
        .iter()
        .position(|n| n == text)
        .ok_or_else(|| {
            anyhow!(
                "unknown motor `{text}`: robot {robot} has motors 0..{} ({})",
                spec.motors().saturating_sub(1),
                spec.motor_names.join(", ")
            )
        })
}

pub fn run_fault(args: FaultArgs) -> Result<()> {
    let (_, bus) = args.bus.load(Role::Operator)?;
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let motor = args
        .motor
        .as_deref()
        .map(|text| motor_of(text, &bus, &args.robot, timeout))
        .transpose()?;
    let change = if args.heal {
        FaultChange::Heal { motor }
    } else {
        let motor = motor.ok_or_else(|| anyhow!("--motor is required (or --heal)"))?;
        let fault = match args
            .mode
            .ok_or_else(|| anyhow!("--mode dead|locked|weak is required (or --heal)"))?
        {
            FaultModeArg::Dead => MotorFault::Dead,
            FaultModeArg::Locked => MotorFault::Locked,
            FaultModeArg::Weak => MotorFault::Weak(
                args.factor
                    .ok_or_else(|| anyhow!("--mode weak needs --factor in (0, 1)"))?,
            ),
        };
        FaultChange::Break { motor, fault }
    };
    let reply =
        services::runtime()?.block_on(client::inject_fault(&bus, &args.robot, change, timeout))?;
    if !reply.accepted {
        bail!(
            "robot {} refused the fault command: {}",
            args.robot,
            reply.error
        );
    }
    let damage: Vec<String> = reply.damage.iter().map(|v| format!("{v}")).collect();
    println!(
        "robot {} accepted; damage vector (1 = healthy) now [{}]",
        reply.robot_id,
        damage.join(", ")
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct RewardArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    #[arg(long, default_value = "r0")]
    pub robot: String,
    /// Walk along this heading, degrees counter-clockwise from +x.
    #[arg(long)]
    pub heading: Option<f64>,
    /// Hold this speed (m/s) along --heading (default 0°); default: the walking recipe's 0.8.
    #[arg(long, conflicts_with = "fastest")]
    pub speed: Option<f64>,
    /// Maximise the speed along --heading instead of holding one (the paper's reward; with the
    /// walking planner it walks faster and falls more under damage, results/walking-noise-scale).
    #[arg(long)]
    pub fastest: bool,
    /// Penalty weights and fall limits; each left out keeps the walking recipe's value
    /// (`RewardSpec::walking`, documented in configs/services.toml).
    #[arg(long)]
    pub control_cost: Option<f64>,
    /// Penalty weight times (1 - cos tilt).
    #[arg(long)]
    pub tilt_cost: Option<f64>,
    /// Torso height to hold, m (penalised as height_cost * (z - height)^2).
    #[arg(long)]
    pub height_target: Option<f64>,
    #[arg(long)]
    pub height_cost: Option<f64>,
    /// Torso height to hold instead while a knee motor is dead (not locked), m.
    #[arg(long)]
    pub dead_knee_height_target: Option<f64>,
    /// Heading penalty weight instead while a knee motor is dead.
    #[arg(long)]
    pub dead_knee_heading_cost: Option<f64>,
    /// Tilt beyond which a predicted state counts as a fall instead while a hip motor is dead
    /// (not locked), degrees.
    #[arg(long)]
    pub dead_hip_fall_tilt_deg: Option<f64>,
    /// Penalty weight times (1 - cos(yaw - heading)).
    #[arg(long)]
    pub heading_cost: Option<f64>,
    /// Charged once per predicted fall in the planner's rollouts (0: off).
    #[arg(long)]
    pub fall_penalty: Option<f64>,
    #[arg(long, default_value_t = 5.0)]
    pub timeout_s: f64,
}

pub fn run_reward(args: RewardArgs) -> Result<()> {
    let (_, bus) = args.bus.load(Role::Operator)?;
    let spec = reward_spec_of(&args);
    services::runtime()?.block_on(client::set_reward(
        &bus,
        &args.robot,
        &spec,
        Duration::from_secs_f64(args.timeout_s),
    ))?;
    println!("robot {}: reward set to {:?}", args.robot, spec);
    Ok(())
}

/// The walking reward with the flags' objective and each weight given replaced.
fn reward_spec_of(args: &RewardArgs) -> RewardSpec {
    let objective = match (args.fastest, args.heading) {
        (true, Some(heading_deg)) => Objective::HeadingVelocity { heading_deg },
        (true, None) => Objective::ForwardVelocity,
        (false, heading) => Objective::TargetSpeed {
            speed: args.speed.unwrap_or(WALKING_SPEED_M_S),
            heading_deg: heading.unwrap_or(0.0),
        },
    };
    let mut spec = RewardSpec::walking(objective);
    spec.control_cost = args.control_cost.unwrap_or(spec.control_cost);
    spec.tilt_cost = args.tilt_cost.unwrap_or(spec.tilt_cost);
    spec.height_target = args.height_target.or(spec.height_target);
    spec.height_cost = args.height_cost.unwrap_or(spec.height_cost);
    if let Some(dead_knee) = spec.dead_knee.as_mut() {
        dead_knee.height_target = args.dead_knee_height_target.or(dead_knee.height_target);
        dead_knee.heading_cost = args.dead_knee_heading_cost.or(dead_knee.heading_cost);
    }
    if let Some(dead_hip) = spec.dead_hip.as_mut() {
        dead_hip.fall_tilt_deg = args.dead_hip_fall_tilt_deg.or(dead_hip.fall_tilt_deg);
    }
    spec.heading_cost = args.heading_cost.unwrap_or(spec.heading_cost);
    spec.fall_penalty = args.fall_penalty.unwrap_or(spec.fall_penalty);
    spec
}

#[derive(Debug, clap::Args)]
pub struct MonitorArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    #[arg(long, default_value_t = 500)]
    pub refresh_ms: u64,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    pub for_s: Option<f64>,
    /// Print one view after another instead of redrawing the screen.
    #[arg(long)]
    pub plain: bool,
    /// Also show every service's counters, gauges and dropped-message counts.
    #[arg(long)]
    pub stats: bool,
}

pub fn run_monitor(args: MonitorArgs) -> Result<()> {
    let (_, bus) = args.bus.load(Role::Monitor)?;
    let duration = args.for_s.map(Duration::from_secs_f64);
    services::runtime()?.block_on(monitor::run(
        &bus,
        Duration::from_millis(args.refresh_ms.max(50)),
        duration,
        args.plain,
        args.stats,
    ))
}

/// A `--{name}` flag's seconds as a Duration; zero, negative or not finite is refused.
fn seconds(name: &str, s: f64) -> Result<Duration> {
    if s.is_finite() && s > 0.0 {
        Ok(Duration::from_secs_f64(s))
    } else {
        bail!("--{name} must be a positive number of seconds, not {s}")
    }
}

#[cfg(feature = "viewer")]
#[derive(Debug, clap::Args)]
pub struct ViewArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The robot to show.
    #[arg(long, default_value = "r0")]
    pub robot: String,
    /// The MJCF the sim runs (default: the quadruped compiled into hobble).
    #[arg(long)]
    pub asset: Option<PathBuf>,
    /// Close the window after this many seconds (default: when it is closed).
    #[arg(long)]
    pub for_s: Option<f64>,
    /// Frames drawn per second, at most. Under a software GL (Xvfb or no GPU: Mesa's llvmpipe)
    /// a 1280x720 frame costs about 0.2 CPU-seconds; lower it on a small machine that also runs
    /// the planner.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
}

#[cfg(feature = "viewer")]
pub fn run_view(args: ViewArgs) -> Result<()> {
    let (_, bus) = args.bus.load(Role::Monitor)?;
    let duration = args.for_s.map(|s| seconds("for-s", s)).transpose()?;
    // The report is logged by the viewer itself.
    services::view::run(
        &bus,
        &services::view::ViewOptions {
            robot: args.robot,
            asset: args.asset,
            duration,
            fps: args.fps,
        },
    )?;
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The MCAP file to write (replaced if it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// What to record: a zenoh key expression.
    #[arg(long, default_value = "hobble/**")]
    pub keys: String,
    /// Stop after this many seconds (default: at Ctrl-C or SIGTERM).
    #[arg(long)]
    pub for_s: Option<f64>,
    /// Close and flush a chunk this often: what a killed recorder loses at most.
    #[arg(long, default_value_t = 1.0)]
    pub flush_s: f64,
}

pub fn run_record(args: RecordArgs) -> Result<()> {
    let (_, bus) = args.bus.load(Role::Monitor)?;
    let options = services::record::RecordOptions {
        out: args.out.clone(),
        keys: args.keys,
        duration: args.for_s.map(|s| seconds("for-s", s)).transpose()?,
        flush_every: seconds("flush-s", args.flush_s)?,
    };
    let report = services::record::record(&bus, options)?;
    report.print(&args.out);
    if let Some(error) = report.write_error {
        anyhow::bail!(
            "the recording stopped early: {error}; {} is readable up to its last flushed chunk",
            args.out.display()
        );
    }
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// An MCAP recording of `hobble record`.
    pub file: PathBuf,
    /// Playback speed (2 = twice as fast as recorded).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Only the keys that intersect this key expression.
    #[arg(long, default_value = "hobble/**")]
    pub keys: String,
    /// Seconds between joining the bus and the first message (subscribers discover the replayer).
    #[arg(long, default_value_t = 1.0)]
    pub delay_s: f64,
}

pub fn run_replay(args: ReplayArgs) -> Result<()> {
    let (_, bus) = args.bus.load(Role::Sim)?;
    let report = services::record::replay(
        &bus,
        services::record::ReplayOptions {
            file: args.file.clone(),
            speed: args.speed,
            keys: args.keys,
            delay: Duration::try_from_secs_f64(args.delay_s)
                .map_err(|e| anyhow!("--delay-s {}: {e}", args.delay_s))?,
        },
    )?;
    println!(
        "replayed {} messages from {}",
        report.values().sum::<u64>(),
        args.file.display()
    );
    for (key, n) in &report {
        println!("  {key}: {n}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn objective(flags: &[&str]) -> Result<Objective, clap::Error> {
        let cli = crate::cli::Cli::try_parse_from(["hobble", "reward"].iter().chain(flags))?;
        match cli.command {
            crate::cli::Command::Reward(args) => Ok(reward_spec_of(&args).objective),
            other => panic!("parsed as {other:?}"),
        }
    }

    /// The operator's reward keeps the walking recipe's speed unless told otherwise: a new
    /// heading alone is 0.8 m/s along it, and `--fastest` is the paper's objective.
    #[test]
    fn the_reward_flags_hold_the_walking_speed_unless_told_to_go_fastest() {
        let target = |speed, heading_deg| Objective::TargetSpeed { speed, heading_deg };
        assert_eq!(objective(&[]).unwrap(), target(0.8, 0.0));
        assert_eq!(objective(&[]).unwrap(), Objective::walking());
        assert_eq!(objective(&["--heading", "90"]).unwrap(), target(0.8, 90.0));
        assert_eq!(objective(&["--speed", "0.4"]).unwrap(), target(0.4, 0.0));
        assert_eq!(
            objective(&["--fastest", "--heading", "90"]).unwrap(),
            Objective::HeadingVelocity { heading_deg: 90.0 }
        );
        assert_eq!(
            objective(&["--fastest"]).unwrap(),
            Objective::ForwardVelocity
        );
        let both = objective(&["--fastest", "--speed", "0.4"]).unwrap_err();
        assert_eq!(both.kind(), clap::error::ErrorKind::ArgumentConflict);
    }
}
