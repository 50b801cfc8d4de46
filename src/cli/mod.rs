//! The `hobble` command line: one binary, one subcommand per job. Each subcommand parses its
//! arguments here and calls into the library; nothing below this layer reads argv or prints.

mod bench;
mod figure1;
mod rollout;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use crate::sim::EnvConfig;

#[derive(Debug, Parser)]
#[command(name = "hobble", version, about = "Keeps a damaged quadruped walking: model-based RL damage recovery on MuJoCo")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run one episode with a fixed controller and write trajectory.csv + summary.json.
    Rollout(rollout::RolloutArgs),
    /// Reproduce the paper's Fig. 1: the open-loop gait, healthy and with each single dead motor.
    Figure1(figure1::Figure1Args),
    /// Measure a hot path against this machine's ceiling.
    Bench(bench::BenchArgs),
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Rollout(args) => rollout::run(args),
        Command::Figure1(args) => figure1::run(args),
        Command::Bench(args) => bench::run(args),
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
                let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                toml::from_str(&text).with_context(|| format!("invalid environment config {}", path.display()))?
            }
            None => EnvConfig::default(),
        };
        if self.asset.is_some() {
            config.asset = self.asset.clone();
        }
        Ok(config)
    }
}

/// Writes `bytes` to `path` atomically (temp file + rename), so a reader never sees half a file.
pub(crate) fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!(
        "{}.part",
        path.extension().and_then(|e| e.to_str()).unwrap_or("tmp")
    ));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}
