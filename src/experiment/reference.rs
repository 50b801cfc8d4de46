//! A reference row the paper lacks: the open-loop trot (`Gait` defaults) on the same
//! evaluation cases and reset seeds as the methods, measured the same way. It is what doing
//! nothing smart gives, so a method that does not beat it has learned nothing useful about
//! walking. (The other reference, the oracle ensemble, trains, so it is a method:
//! [`Method::Oracle`](super::Method::Oracle).)
//!
//! Written to `OUT/trot/seed-<s>/metrics.csv` (and its paths under `trajectories/`), in the same
//! format as a method's run, with the rows at the last iteration's index so that the report's
//! final-model tables hold them beside the methods'.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::config::ResolvedConfig;
use super::store::{self, MetricRow};
use super::trainer::evaluation_seed;
use crate::evaluate::run_episode;
use crate::sim::{Damage, Gait, RobotEnv, TrajectoryPoint};

/// The reference's folder under an experiment's output, beside the methods' folders.
pub const TROT_DIR: &str = "trot";

pub fn trot_dir(out: &Path, seed: u64) -> PathBuf {
    out.join(TROT_DIR).join(format!("seed-{seed}"))
}

/// The trot on every final evaluation case of `config` (its `run.seed`): per case its row, its
/// damage and its path until the first fall.
pub fn trot_rows(
    config: &ResolvedConfig,
) -> Result<Vec<(MetricRow, Damage, Vec<TrajectoryPoint>)>> {
    let mut env = RobotEnv::new(config.env.clone())?;
    let dt = env.control_period();
    let seconds = config.run.eval_path_length as f64 * dt;
    let last_iteration = config.run.iterations.saturating_sub(1);
    let seed = config.run.seed;
    let mut rows = Vec::new();
    for (case, (split, damage)) in config.final_eval_cases().iter().enumerate() {
        env.set_damage(damage.clone())?;
        let mut trot = Gait::for_env(&env)?;
        let (walk, path) = run_episode(
            &mut env,
            &mut trot,
            seconds,
            evaluation_seed(seed, case),
            config.reward.heading_deg(),
        )
        .with_context(|| format!("the trot reference under {damage}"))?;
        rows.push((
            MetricRow::of_walk(last_iteration, split, damage, seed, &walk, dt, None),
            damage.clone(),
            path,
        ));
    }
    Ok(rows)
}

/// Runs the trot reference for every seed of the experiment into `out`, keeping seeds already
/// written.
pub fn run_trot_reference(config: &ResolvedConfig, out: &Path) -> Result<()> {
    for &seed in &config.experiment.seeds {
        let run_dir = trot_dir(out, seed);
        let metrics = run_dir.join("metrics.csv");
        if metrics.exists() {
            continue;
        }
        let mut run_config = config.clone();
        run_config.run.seed = seed;
        let rows = trot_rows(&run_config)?;
        let dir = store::trajectories_dir(&run_dir, run_config.run.iterations.saturating_sub(1));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for (row, damage, path) in &rows {
            store::write_trajectory(&dir, &row.split, damage, path)?;
        }
        // The metrics last: their presence marks the seed complete.
        let rows: Vec<MetricRow> = rows.into_iter().map(|(row, _, _)| row).collect();
        store::write_metrics(&metrics, &rows)?;
    }
    Ok(())
}
