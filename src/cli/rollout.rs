use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::EnvArgs;
use crate::atomic_file::write as write_atomic;
use crate::sim::{rollout, Damage, Gait, Policy, RandomPolicy, RobotEnv, Trajectory};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ControllerKind {
    /// The open-loop trot (Gait defaults).
    Gait,
    /// Uniform random actions.
    Random,
    /// The zero action: hold the stand pose.
    Stand,
}

#[derive(Debug, clap::Args)]
pub struct RolloutArgs {
    #[arg(long, value_enum, default_value_t = ControllerKind::Gait)]
    pub controller: ControllerKind,
    /// Damage spec: `none`, or e.g. `3:dead,5:locked,1:weak=0.5` (a bare index = dead).
    #[arg(long, default_value = "none")]
    pub damage: Damage,
    /// Control steps (0.04 s each with the default environment).
    #[arg(long, default_value_t = 250)]
    pub steps: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub env: EnvArgs,
}

struct Stand;

impl Policy for Stand {
    fn act(&mut self, observation: &crate::sim::Observation, _: u64) -> Vec<f64> {
        vec![0.0; observation.motor_count()]
    }
}

pub fn run(args: RolloutArgs) -> Result<()> {
    let config = args.env.load()?;
    let mut env = RobotEnv::new(config)?;
    env.set_damage(args.damage.clone())?;
    let mut policy: Box<dyn Policy> = match args.controller {
        ControllerKind::Gait => Box::new(Gait::for_env(&env)?),
        ControllerKind::Random => Box::new(RandomPolicy::new(args.seed)),
        ControllerKind::Stand => Box::new(Stand),
    };
    let trajectory = rollout(&mut env, policy.as_mut(), args.steps, args.seed)?;
    write_trajectory(&args.out, &trajectory)?;
    let s = &trajectory.summary;
    tracing::info!(
        damage = %s.damage, distance_x = s.distance_x, lateral_drift = s.lateral_drift, fell = s.fell, steps = s.steps,
        "rollout written to {}", args.out.display()
    );
    println!("{}", serde_json::to_string_pretty(s)?);
    Ok(())
}

/// Writes `trajectory.csv` (t, x, y, z, reward) and `summary.json` into `dir`.
pub fn write_trajectory(dir: &Path, trajectory: &Trajectory) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut csv = csv::Writer::from_writer(Vec::new());
    for point in &trajectory.points {
        csv.serialize(point)?;
    }
    write_atomic(&dir.join("trajectory.csv"), &csv.into_inner()?)?;
    write_atomic(
        &dir.join("summary.json"),
        serde_json::to_string_pretty(&trajectory.summary)?.as_bytes(),
    )?;
    Ok(())
}
