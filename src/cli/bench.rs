use anyhow::Result;

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub target: BenchTarget,
}

#[derive(Debug, clap::Subcommand)]
pub enum BenchTarget {
    /// Environment steps/s against raw mj_step on the same model and physics.
    Sim {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Control steps per timed episode.
        #[arg(long, default_value_t = 2000)]
        steps: u64,
        /// Timed repetitions; the best is reported.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
    },
}

pub fn run(args: BenchArgs) -> Result<()> {
    match args.target {
        BenchTarget::Sim { json, steps, repeats } => {
            let report = crate::bench::sim::run(steps, repeats)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!("hobble bench sim ({} control steps x {} physics steps, best of {})", report.control_steps, report.frame_skip, report.repeats);
                println!("  environment      {:>10.0} control steps/s = {:>10.0} physics steps/s", report.env_steps_per_s, report.env_physics_steps_per_s);
                println!("  raw mj_step      {:>10.0} physics steps/s (same model, same commands)", report.raw_mj_steps_per_s);
                println!("  overhead         {:>10.1} % of raw", 100.0 * report.overhead_fraction);
                println!("  real-time factor {:>10.0} x", report.realtime_factor);
            }
            Ok(())
        }
    }
}
