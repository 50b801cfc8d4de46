//! `hobble experiment`: every method x seed as its own training run, in `OUT/<method>/seed-<s>/`.
//! Runs already complete are kept; interrupted ones resume. The open-loop trot reference runs on
//! the same cases and seeds into `OUT/trot/seed-<s>/`.

use std::path::{Path, PathBuf};

use anyhow::Result;

use super::config::ResolvedConfig;
use super::method::Method;
use super::store::{self, RunFiles};
use super::trainer::{train, IterationReport};

pub fn run_dir(out: &Path, method: Method, seed: u64) -> PathBuf {
    out.join(method.name()).join(format!("seed-{seed}"))
}

/// Runs the comparison; `on_iteration` sees (method, seed, report) after every iteration.
pub fn run_comparison(
    config: &ResolvedConfig,
    out: &Path,
    on_iteration: &mut dyn FnMut(Method, u64, &IterationReport),
) -> Result<()> {
    std::fs::create_dir_all(out)?;
    crate::atomic_file::write(
        &out.join("experiment.resolved.toml"),
        toml::to_string(config)?.as_bytes(),
    )?;
    // The trot first: it takes seconds, and a long comparison cut short already has it.
    super::reference::run_trot_reference(config, out)?;
    for &method in &config.experiment.methods {
        for &seed in &config.experiment.seeds {
            let dir = run_dir(out, method, seed);
            let files = RunFiles::new(&dir)?;
            let progress = files.read_progress()?;
            if progress
                .as_ref()
                .is_some_and(|p| p.completed_iterations >= config.run.iterations)
            {
                tracing::info!(%method, seed, "already complete, kept");
                continue;
            }
            let run_config = config.for_run(method, seed);
            // Committed results keep metrics, config and trajectories but not the progress
            // marker, replay or checkpoints: such a run is complete by its metrics. (One whose
            // metrics stop short cannot be resumed; `train` refuses to overwrite it.)
            if progress.is_none() && store::complete_by_metrics(&files, &run_config)? {
                tracing::info!(%method, seed, "complete by its metrics.csv (no progress marker), kept");
                continue;
            }
            train(&run_config, &dir, progress.is_some(), &mut |report| {
                on_iteration(method, seed, report);
                std::ops::ControlFlow::Continue(())
            })?;
        }
    }
    Ok(())
}
