use std::path::PathBuf;

use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};

use crate::experiment::{run_comparison, train, ExperimentConfig, IterationReport, Method};

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Experiment config (TOML): configs/paper.toml, configs/quick.toml, configs/smoke.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Output folder: metrics.csv, checkpoints, replay, trajectories, the resolved config.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue an interrupted run from its last complete iteration.
    #[arg(long)]
    pub resume: bool,
    /// Train this method instead of the config's `method`.
    #[arg(long)]
    pub method: Option<Method>,
    /// Use this seed instead of the config's `run.seed`.
    #[arg(long)]
    pub seed: Option<u64>,
}

#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    #[arg(long)]
    pub config: PathBuf,
    /// Output folder: one run per <method>/seed-<s>; complete runs are kept, others resume.
    #[arg(long)]
    pub out: PathBuf,
    /// Run only the open-loop trot reference (`OUT/trot/`), e.g. beside committed runs made
    /// before it existed (whose folders keep no progress marker, so the methods would retrain).
    #[arg(long)]
    pub references_only: bool,
}

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// A folder written by `hobble experiment`, `hobble evaluate` or `hobble plan-quality`.
    pub dir: PathBuf,
    /// Another experiment folder of the same recipe: its runs of methods DIR lacks join the
    /// tables and tests (e.g. `--include results/standard` beside a method run on its own).
    #[arg(long)]
    pub include: Vec<PathBuf>,
}

fn bar(total: u64) -> ProgressBar {
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise} eta {eta}] {bar:30} {pos}/{len} iterations  {msg}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    bar
}

fn describe(report: &IterationReport) -> String {
    let rewards: Vec<String> = report
        .split_rewards
        .iter()
        .map(|(s, r)| format!("{s} {r:.1}"))
        .collect();
    format!(
        "{} transitions; reward {}",
        report.transitions,
        if rewards.is_empty() {
            "-".into()
        } else {
            rewards.join(", ")
        }
    )
}

pub fn run_train(args: TrainArgs) -> Result<()> {
    let mut config = ExperimentConfig::load(&args.config)?;
    if let Some(method) = args.method {
        config.method = method;
    }
    if let Some(seed) = args.seed {
        config = config.for_run(config.method, seed);
    }
    let bar = bar(config.run.iterations as u64);
    let summary = train(&config, &args.out, args.resume, &mut |report| {
        bar.set_position(report.iteration as u64 + 1);
        bar.set_message(describe(report));
        tracing::info!(
            iteration = report.iteration,
            seconds = report.seconds,
            "{}",
            describe(report)
        );
        std::ops::ControlFlow::Continue(())
    })?;
    bar.finish();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

pub fn run_experiment(args: ExperimentArgs) -> Result<()> {
    let config = ExperimentConfig::load(&args.config)?;
    if args.references_only {
        return crate::experiment::reference::run_trot_reference(&config, &args.out);
    }
    let runs = (config.experiment.methods.len() * config.experiment.seeds.len()) as u64;
    let bar = bar(runs * config.run.iterations as u64);
    let iterations = config.run.iterations as u64;
    let mut done_runs = 0u64;
    run_comparison(&config, &args.out, &mut |method, seed, report| {
        if report.iteration + 1 == report.iterations {
            done_runs += 1;
        }
        bar.set_position(
            done_runs * iterations
                + if report.iteration + 1 == report.iterations {
                    0
                } else {
                    report.iteration as u64 + 1
                },
        );
        bar.set_message(format!("{method} seed {seed}: {}", describe(report)));
        tracing::info!(%method, seed, iteration = report.iteration, "{}", describe(report));
    })?;
    bar.finish();
    Ok(())
}

pub fn run_report(args: ReportArgs) -> Result<()> {
    let plan_quality = crate::evaluate::plan_quality::is_plan_quality(&args.dir);
    let mismatch = crate::evaluate::objective_mismatch::is_objective_mismatch(&args.dir);
    let evaluation = crate::evaluate::summary::is_evaluation(&args.dir);
    if (plan_quality || mismatch || evaluation) && !args.include.is_empty() {
        anyhow::bail!(
            "--include joins experiment folders; {} is an evaluation",
            args.dir.display()
        );
    }
    let files = if plan_quality {
        crate::evaluate::plan_quality::redraw(&args.dir)?
    } else if mismatch {
        crate::evaluate::objective_mismatch::redraw(&args.dir)?
    } else if evaluation {
        crate::evaluate::summary::redraw(&args.dir)?
    } else {
        crate::report::experiment::write_report_including(&args.dir, &args.include)?.files
    };
    for file in &files {
        println!("{}", args.dir.join(file).display());
    }
    Ok(())
}
