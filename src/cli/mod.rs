//! The `hobble` command line: one binary, one subcommand per job. Each subcommand parses its
//! arguments here and calls into the library; nothing below this layer reads argv or prints.

mod bench;
mod damage_probe;
mod evaluate;
mod figure1;
mod render;
mod robot;
mod rollout;
mod services;
mod train;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use crate::sim::EnvConfig;

#[derive(Debug, Parser)]
#[command(
    name = "hobble",
    version,
    about = "Keeps a damaged quadruped walking: model-based RL damage recovery on MuJoCo"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Measure walking: a controller on damage cases x seeds, falls and distance per episode,
    /// the open-loop trot beside it (episodes.csv, summary.json, paths.png, a table).
    Evaluate(evaluate::EvaluateArgs),
    /// Quality per compute of planner presets: from the states an evaluation's controller meets,
    /// each preset (at several candidate counts) plans once, and the model scores its plan with
    /// fresh particles (plan-quality.csv/json/md, a table).
    PlanQuality(evaluate::PlanQualityArgs),
    /// Search or model? From the states of a walk (the planner on the simulator, by default),
    /// the learned model's plan, the simulator's plan and the trot, each scored by the learned
    /// model and by the simulator (objective-mismatch.csv/json/md, a table).
    ObjectiveMismatch(evaluate::ObjectiveMismatchArgs),
    /// Run one episode with a fixed controller and write trajectory.csv + summary.json.
    Rollout(rollout::RolloutArgs),
    /// What hobble reads from a robot's MJCF and sidecar TOML (torso, motors, state layout), or
    /// the element that stops it.
    Robot(robot::RobotArgs),
    /// What the damage vector tells trained models: one-step and rollout errors on fresh data
    /// under every damage case, with the true and the all-healthy vector.
    DamageProbe(damage_probe::DamageProbeArgs),
    /// Reproduce the paper's Fig. 1: the open-loop gait, healthy and with each single dead motor.
    Figure1(figure1::Figure1Args),
    /// Measure a hot path against this machine's ceiling.
    Bench(bench::BenchArgs),
    /// Algorithm 1: collect with damaged robots, retrain, evaluate on training and unseen damages.
    Train(train::TrainArgs),
    /// Every method x seed of a config, each a training run.
    Experiment(train::ExperimentArgs),
    /// Curves, trajectories, t-tests and summary.md for an experiment folder; an evaluation,
    /// plan-quality or objective-mismatch folder redrawn from its files.
    Report(train::ReportArgs),
    /// Service: one simulated robot on the bus (states, transitions, damage events, faults).
    Sim(services::SimArgs),
    /// Service: CEM planning and a fixed-rate control loop for one robot.
    Planner(services::PlannerArgs),
    /// Service: replay set, background retraining, model updates.
    ModelServer(services::ModelServerArgs),
    /// Inject (or heal) a motor fault on a running robot and print the sim's reply.
    Fault(services::FaultArgs),
    /// Change a running robot's reward (heading, speed, penalties).
    Reward(services::RewardArgs),
    /// Live view of every robot and service on the bus.
    Monitor(services::MonitorArgs),
    /// Record the bus to an MCAP file (Foxglove and any MCAP reader decode it from the file).
    Record(services::RecordArgs),
    /// Republish an MCAP recording with its original timing.
    Replay(services::ReplayArgs),
    /// A video of a run (physics.csv or an MCAP recording): GIF, or MP4/WebM through ffmpeg.
    Render(render::RenderArgs),
    /// A MuJoCo viewer window showing one robot live from its states on the bus, broken
    /// motors red (feature `viewer`).
    #[cfg(feature = "viewer")]
    View(services::ViewArgs),
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Evaluate(args) => evaluate::run(args),
        Command::PlanQuality(args) => evaluate::run_plan_quality(args),
        Command::ObjectiveMismatch(args) => evaluate::run_objective_mismatch(args),
        Command::Rollout(args) => rollout::run(args),
        Command::Robot(args) => robot::run(args),
        Command::DamageProbe(args) => damage_probe::run(args),
        Command::Figure1(args) => figure1::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Train(args) => train::run_train(args),
        Command::Experiment(args) => train::run_experiment(args),
        Command::Report(args) => train::run_report(args),
        Command::Sim(args) => services::run_sim(args),
        Command::Planner(args) => services::run_planner(args),
        Command::ModelServer(args) => services::run_model_server(args),
        Command::Fault(args) => services::run_fault(args),
        Command::Reward(args) => services::run_reward(args),
        Command::Monitor(args) => services::run_monitor(args),
        Command::Record(args) => services::run_record(args),
        Command::Replay(args) => services::run_replay(args),
        Command::Render(args) => render::run(args),
        #[cfg(feature = "viewer")]
        Command::View(args) => services::run_view(args),
    }
}

/// Environment settings shared by the subcommands that simulate.
#[derive(Debug, Clone, clap::Args)]
pub struct EnvArgs {
    /// TOML file with environment settings (keys of `EnvConfig`; unknown keys are an error).
    #[arg(long)]
    pub env_config: Option<PathBuf>,
    /// MJCF file to simulate instead of the built-in quadruped.
    #[arg(long)]
    pub asset: Option<PathBuf>,
}

impl EnvArgs {
    pub fn load(&self) -> Result<EnvConfig> {
        let mut config = match &self.env_config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                toml::from_str(&text)
                    .with_context(|| format!("invalid environment config {}", path.display()))?
            }
            None => EnvConfig::default(),
        };
        if self.asset.is_some() {
            config.asset = self.asset.clone();
        }
        Ok(config)
    }
}
