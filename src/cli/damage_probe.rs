use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::evaluate::csv_rows;
use crate::experiment::damage_probe::{
    collect_probe_data, damage_inputs, pooled_scale, probe_cases, probe_model, split_gains,
    DamageInput, ProbeRow, ProbeSpec,
};
use crate::model::checkpoint;
use crate::sim::{DamageSets, EnvConfig};

#[derive(Debug, clap::Args)]
pub struct DamageProbeArgs {
    /// Model checkpoints (safetensors), e.g. a run's model.safetensors; repeat the flag for more.
    /// Each is labelled by its path's last three folders (`standard/proposed/seed-0`).
    #[arg(long = "checkpoint", required = true)]
    pub checkpoints: Vec<PathBuf>,
    #[arg(long, default_value = "configs/damage_sets.toml")]
    pub damage_sets: PathBuf,
    /// Noisy-trot episodes per damage case.
    #[arg(long, default_value_t = ProbeSpec::default().episodes)]
    pub episodes: usize,
    /// Episode length, s.
    #[arg(long, default_value_t = ProbeSpec::default().seconds)]
    pub seconds: f64,
    /// Open-loop horizon of the rollout error, steps.
    #[arg(long, default_value_t = ProbeSpec::default().horizon)]
    pub horizon: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder: probe.csv (model x case), gains.csv (model x split) and damage_inputs.csv
    /// (model x motor: did its entry vary in training, its first-layer weight norm).
    #[arg(long)]
    pub out: PathBuf,
}

/// A model's label: its path's last three folders (`standard/proposed/seed-0`), or the whole path
/// when that is shorter or would name two checkpoints alike.
fn labels(paths: &[PathBuf]) -> Vec<String> {
    let short = |path: &Path| -> Option<String> {
        let parent = path.parent()?;
        let parts: Vec<String> = parent
            .iter()
            .rev()
            .take(3)
            .map(|s| s.to_string_lossy().into_owned())
            .collect();
        (parts.len() == 3).then(|| parts.into_iter().rev().collect::<Vec<_>>().join("/"))
    };
    let shorts: Vec<Option<String>> = paths.iter().map(|p| short(p)).collect();
    paths
        .iter()
        .zip(&shorts)
        .map(|(path, label)| match label {
            Some(l) if shorts.iter().filter(|o| o.as_ref() == Some(l)).count() == 1 => l.clone(),
            _ => path.display().to_string(),
        })
        .collect()
}

pub fn run(args: DamageProbeArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        bail!("--seconds must be a positive number, not {}", args.seconds);
    }
    let env = EnvConfig::default();
    let spec = ProbeSpec {
        episodes: args.episodes,
        seconds: args.seconds,
        horizon: args.horizon,
        seed: args.seed,
        ..ProbeSpec::default()
    };
    let sets = DamageSets::load(&args.damage_sets)?;
    let models = args
        .checkpoints
        .iter()
        .zip(labels(&args.checkpoints))
        .map(|(path, label)| {
            checkpoint::load(path)
                .with_context(|| format!("loading checkpoint {}", path.display()))
                .map(|model| (label, model))
        })
        .collect::<Result<Vec<_>>>()?;
    let state = models[0].1.config.state;
    if let Some((label, _)) = models.iter().find(|(_, m)| m.config.state != state) {
        bail!(
            "{label} models another state than {}: probe them apart",
            models[0].0
        );
    }
    let cases = collect_probe_data(&env, &probe_cases(&sets), state, &spec)?;
    let scale = pooled_scale(&cases)?;
    let mut rows: Vec<ProbeRow> = Vec::new();
    let mut inputs: Vec<DamageInput> = Vec::new();
    for (label, model) in &models {
        inputs.extend(damage_inputs(model, label));
        if !model.config.use_damage {
            tracing::warn!(%label, "this model does not read the damage vector: its gains are 0");
        }
        rows.extend(probe_model(model, label, &cases, &scale, spec.horizon)?);
    }
    let gains = split_gains(&rows);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    csv_rows::write(&args.out.join("probe.csv"), &rows)?;
    csv_rows::write(&args.out.join("gains.csv"), &gains)?;
    csv_rows::write(&args.out.join("damage_inputs.csv"), &inputs)?;

    println!(
        "One-step and {}-step MSE (pooled std units) with the true and the all-healthy damage \
         vector; gain = healthy / true - 1 (> 0: the true vector helps).",
        spec.horizon
    );
    println!(
        "{:<40} {:<12} {:<16} {:>9} {:>9} {:>8} {:>9} {:>9} {:>8}",
        "model", "split", "damage", "1-step T", "1-step H", "gain", "roll T", "roll H", "gain"
    );
    for r in &rows {
        println!(
            "{:<40} {:<12} {:<16} {:>9.4} {:>9.4} {:>+8.3} {:>9.4} {:>9.4} {:>+8.3}",
            r.model,
            r.split,
            r.damage,
            r.mse_true,
            r.mse_healthy,
            r.one_step_gain(),
            r.rollout_mse_true,
            r.rollout_mse_healthy,
            r.rollout_gain()
        );
    }
    println!();
    for g in &gains {
        println!(
            "{:<40} {:<12} mean gain one-step {:+.3}, rollout {:+.3}; true vector better in {}/{} cases",
            g.model, g.split, g.mean_one_step_gain, g.mean_rollout_gain, g.true_better_one_step, g.rows
        );
    }
    println!();
    for (label, _) in &models {
        let of: Vec<&DamageInput> = inputs.iter().filter(|i| &i.model == label).collect();
        if of.is_empty() {
            continue;
        }
        let list = |varied: bool| {
            of.iter()
                .filter(|i| i.varied_in_training == varied)
                .map(|i| format!("{}:{:.2}", i.motor, i.first_layer_norm))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!(
            "{label:<40} first-layer weight norm of the damage entries: varied in training [{}], \
             constant in training [{}]",
            list(true),
            list(false)
        );
    }
    println!("Wrote {}", args.out.display());
    Ok(())
}
