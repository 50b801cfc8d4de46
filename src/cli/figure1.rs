use std::path::PathBuf;

use anyhow::{Context, Result};

use super::EnvArgs;
use crate::atomic_file::write as write_atomic;
use crate::report::plot::{plot_ground_paths, PathSeries};
use crate::sim::{rollout, Damage, Gait, RobotEnv, RolloutSummary};

#[derive(Debug, clap::Args)]
pub struct Figure1Args {
    /// Output folder: figure1.png, summaries.json, summaries.csv.
    #[arg(long)]
    pub out: PathBuf,
    /// Control steps per run (250 = 10 s).
    #[arg(long, default_value_t = 250)]
    pub steps: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub env: EnvArgs,
}

/// Runs the healthy robot and each single dead motor under the same open-loop trot, all from the
/// same seeded start, and draws every torso path from (0, 0).
pub fn run(args: Figure1Args) -> Result<()> {
    let mut env = RobotEnv::new(args.env.load()?)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let cases: Vec<(String, Damage)> = std::iter::once(("healthy".to_string(), Damage::none()))
        .chain(env.robot().motors.iter().enumerate().map(|(m, motor)| {
            (
                format!("motor {m} ({}) dead", motor.name),
                Damage::dead(&[m]).expect("valid motor"),
            )
        }))
        .collect();
    let mut series = Vec::new();
    let mut summaries: Vec<RolloutSummary> = Vec::new();
    for (label, damage) in cases {
        env.set_damage(damage.clone())?;
        let mut gait = Gait::for_env(&env)?;
        let trajectory = rollout(&mut env, &mut gait, args.steps, args.seed)?;
        let (x0, y0) = (trajectory.points[0].x, trajectory.points[0].y);
        series.push(PathSeries {
            label: label.clone(),
            points: trajectory
                .points
                .iter()
                .map(|p| (p.x - x0, p.y - y0))
                .collect(),
            emphasised: damage.is_healthy(),
        });
        let s = &trajectory.summary;
        println!(
            "{label:<24} distance_x {:>6.2} m  lateral {:>6.2} m  heading {:>7.1} deg{}",
            s.distance_x,
            s.lateral_drift,
            s.heading_change_deg,
            if s.fell { "  FELL" } else { "" }
        );
        summaries.push(trajectory.summary);
    }
    let png = args.out.join("figure1.png");
    let seconds = args.steps as f64 * env.control_period();
    plot_ground_paths(
        &png,
        &format!("Open-loop trot, {seconds:.0} s: healthy (black) vs one dead motor"),
        &series,
    )?;
    write_atomic(
        &args.out.join("summaries.json"),
        serde_json::to_string_pretty(&summaries)?.as_bytes(),
    )?;
    let mut csv = csv::WriterBuilder::new().from_writer(Vec::new());
    csv.write_record([
        "damage",
        "distance_x",
        "lateral_drift",
        "heading_change_deg",
        "fell",
        "steps",
    ])?;
    for s in &summaries {
        csv.write_record([
            s.damage.clone(),
            format!("{:.4}", s.distance_x),
            format!("{:.4}", s.lateral_drift),
            format!("{:.2}", s.heading_change_deg),
            s.fell.to_string(),
            s.steps.to_string(),
        ])?;
    }
    write_atomic(&args.out.join("summaries.csv"), &csv.into_inner()?)?;
    tracing::info!("figure written to {}", png.display());
    Ok(())
}
