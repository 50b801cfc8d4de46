use anyhow::{Context, Result};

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
    /// Dynamics-model training steps/s, inference GFLOP/s, and the machine's GEMM ceiling.
    Model {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Rows per ensemble member in the inference pass (200 candidates x 20 particles / 5 members = 800).
        #[arg(long, default_value_t = 800)]
        rows: usize,
        /// Timed repetitions; the best is reported.
        #[arg(long, default_value_t = 20)]
        repeats: usize,
        /// Timed gradient steps per M = 1 training measurement (a quarter of them at M).
        #[arg(long, default_value_t = 20)]
        train_steps: usize,
        /// Time only the hand-written training path (for a profiler: `perf record -g hobble
        /// bench model --train-only --train-steps 400`).
        #[arg(long)]
        train_only: bool,
        /// The robot's MJCF (its sidecar TOML beside it); the default is the shipped quadruped.
        #[arg(long)]
        asset: Option<std::path::PathBuf>,
    },
    /// CEM replan time and throughput at the paper, realtime-cpu and walking presets.
    Plan {
        /// Print one JSON object per preset (one per line) instead of a table.
        #[arg(long)]
        json: bool,
        /// Presets to measure.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "paper,realtime-cpu,walking"
        )]
        presets: Vec<String>,
        /// Replans timed per preset (the real-time presets run 20x as many).
        #[arg(long, default_value_t = 5)]
        replans: usize,
        /// The robot's MJCF (its sidecar TOML beside it); the default is the shipped quadruped.
        #[arg(long)]
        asset: Option<std::path::PathBuf>,
        /// Frames to plan in, each preset in turn: `robot`, and `mirror` (the model consulted
        /// through the robot's mirror, `mirror_when_dead`'s path).
        #[arg(long, value_delimiter = ',', default_value = "robot")]
        frames: Vec<crate::bench::plan::Frame>,
        /// Times the presets x frames sequence runs: 2 with two frames is A B A B per preset.
        #[arg(long, default_value_t = 1)]
        rounds: usize,
    },
    /// GrBAL's adaptation and ReBAL's recurrent step inside the control loop, with the replans
    /// they serve.
    Baselines {
        /// Print one JSON object per preset (one per line) instead of a table.
        #[arg(long)]
        json: bool,
        /// Presets to measure.
        #[arg(long, value_delimiter = ',', default_value = "realtime-cpu,paper")]
        presets: Vec<String>,
        /// Timed replans per preset (steps and adaptations: 20x as many).
        #[arg(long, default_value_t = 10)]
        repeats: usize,
        /// The robot's MJCF (its sidecar TOML beside it); the default is the shipped quadruped.
        #[arg(long)]
        asset: Option<std::path::PathBuf>,
    },
    /// Every bus message type, random and mutated, through the services' decode-and-check path:
    /// no input may panic (a panic fails the command); refusals counted by reason.
    Fuzz {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Inputs per message type.
        #[arg(long, default_value_t = 1_000_000)]
        inputs: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The robot the messages are sized for: its MJCF (its sidecar TOML beside it); the
        /// default is the shipped quadruped.
        #[arg(long)]
        asset: Option<std::path::PathBuf>,
    },
    /// The three services on loopback: state->action latency, jitter, real-time factor,
    /// lockstep speed, model-update turnaround.
    Services {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Seconds measured in the real-time and in the lockstep phase.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Transitions fed to the model-server before it must retrain.
        #[arg(long, default_value_t = 1000)]
        transitions: usize,
        /// Model the services plan with.
        #[arg(long, default_value = "assets/models/quadruped-pe.safetensors")]
        checkpoint: std::path::PathBuf,
    },
    /// N lockstep sims on scripted actions feed one model-server while a robot runs in real
    /// time with its planner: ingestion rate and latency, transitions lost, the real-time
    /// robot's action rate and jitter, memory at the start and end (a soak with --minutes 30).
    Load {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        #[arg(long, default_value_t = 8)]
        sims: usize,
        #[arg(long, default_value_t = 2.0)]
        minutes: f64,
        #[arg(long, default_value = "assets/models/quadruped-pe.safetensors")]
        checkpoint: std::path::PathBuf,
    },
    /// The three services killed with SIGKILL at random moments and restarted, for N minutes:
    /// watchdog delay, recovery times, transitions lost, bad commands applied.
    Chaos {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        #[arg(long, default_value_t = 5.0)]
        minutes: f64,
        /// Seeds which service dies when.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The services to kill, in turn.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "planner,model-server,sim"
        )]
        services: Vec<String>,
        #[arg(long, default_value = "assets/models/quadruped-pe.safetensors")]
        checkpoint: std::path::PathBuf,
    },
}

pub fn run(args: BenchArgs) -> Result<()> {
    match args.target {
        BenchTarget::Fuzz {
            json,
            inputs,
            seed,
            asset,
        } => {
            let robot = crate::bench::robot::BenchRobot::load(asset.as_deref())?;
            let report = crate::bench::fuzz::run(&robot, inputs, seed);
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "hobble bench fuzz ({}, {} motors; seed {seed}, {inputs} inputs per type, {:.0} s)",
                    report.robot, report.motors, report.seconds
                );
                for (name, t) in &report.types {
                    let refused: Vec<String> =
                        t.refused.iter().map(|(r, n)| format!("{r} {n}")).collect();
                    println!(
                        "  {name:<15} {:>9} inputs  {:>8} accepted  {} panics  refused: {}",
                        t.inputs,
                        t.accepted,
                        t.panics,
                        refused.join(", ")
                    );
                }
            }
            if report.panics() > 0 {
                anyhow::bail!("{} inputs made a handler panic", report.panics());
            }
            Ok(())
        }
        BenchTarget::Load {
            json,
            sims,
            minutes,
            checkpoint,
        } => {
            let options = crate::bench::load::LoadOptions {
                binary: std::env::current_exe()?,
                checkpoint,
                sims,
                duration: std::time::Duration::from_secs_f64(minutes * 60.0),
                warm_up: std::time::Duration::from_secs(60),
            };
            let r = crate::bench::load::run(&options)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print_load(&r);
            }
            Ok(())
        }
        BenchTarget::Chaos {
            json,
            minutes,
            seed,
            services,
            checkpoint,
        } => {
            let victims = services
                .iter()
                .map(|name| {
                    crate::bench::chaos::slot_of(name).with_context(|| {
                        format!("--services: `{name}` is not planner, model-server or sim")
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            let options = crate::bench::chaos::ChaosOptions {
                victims,
                binary: std::env::current_exe()?,
                checkpoint,
                duration: std::time::Duration::from_secs_f64(minutes * 60.0),
                seed,
                pause_s: (2.0, 6.0),
            };
            let r = crate::bench::chaos::run(&options)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print_chaos(&r);
            }
            if !r.violations.is_empty() || r.slow_recoveries > 0 {
                anyhow::bail!(
                    "{} bounds did not hold, {} recoveries slower than {} s",
                    r.violations.len(),
                    r.slow_recoveries,
                    crate::bench::chaos::WALK_AGAIN_BOUND_S
                );
            }
            Ok(())
        }
        BenchTarget::Services {
            json,
            seconds,
            transitions,
            checkpoint,
        } => {
            let binary = std::env::current_exe()?;
            let r = crate::bench::services::run(&binary, &checkpoint, seconds, transitions)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                let ms = |v: f64| format!("{v:.1} ms");
                println!(
                    "hobble bench services ({} s per phase, control period {} ms, loopback zenoh)",
                    r.seconds, r.control_period_ms
                );
                println!(
                    "  state -> action       p50 {:>9}  p99 {:>9}  ({} states answered)",
                    ms(r.state_to_action_ms_p50),
                    ms(r.state_to_action_ms_p99),
                    r.latency_samples
                );
                println!("  state -> fresh plan   p50 {:>9}  p99 {:>9}  (first action planned from that state)", ms(r.state_to_fresh_action_ms_p50), ms(r.state_to_fresh_action_ms_p99));
                println!(
                    "  action interval error p50 {:>9}  p99 {:>9}  (at the probe)",
                    ms(r.action_interval_jitter_ms_p50),
                    ms(r.action_interval_jitter_ms_p99)
                );
                println!(
                    "  control period error  p50 {:>9}  p99 {:>9}  (the planner's own clock)",
                    ms(r.control_jitter_ms_p50),
                    ms(r.control_jitter_ms_p99)
                );
                println!(
                    "  plan                  p50 {:>9}  p99 {:>9}  ({} plans, {} deadline misses)",
                    ms(r.plan_ms_p50),
                    ms(r.plan_ms_p99),
                    r.plans,
                    r.deadline_misses
                );
                println!("  actions               {:.1} /s", r.actions_per_s);
                println!(
                    "  sim real-time factor  {:.3} (realtime clock)",
                    r.sim_realtime_factor
                );
                println!("  lockstep              {:.1} steps/s = {:.2}x real time (sim waits for each action)", r.lockstep_steps_per_s, r.lockstep_realtime_factor);
                match r.model_update_turnaround_s {
                    Some(s) => println!("  model update          {:.1} s from the last of {} transitions to the new version (retrain {:.1} s, of which the fit {:.2} s)", s, r.turnaround_transitions, r.retrain_s, r.fit_s),
                    None => println!("  model update          none: the retrained model was not better (retrain {:.1} s, of which the fit {:.2} s, on {} transitions)", r.retrain_s, r.fit_s, r.turnaround_transitions),
                }
            }
            Ok(())
        }
        BenchTarget::Sim {
            json,
            steps,
            repeats,
        } => {
            let report = crate::bench::sim::run(steps, repeats)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "hobble bench sim ({} control steps x {} physics steps, best of {})",
                    report.control_steps, report.frame_skip, report.repeats
                );
                println!(
                    "  environment      {:>10.0} control steps/s = {:>10.0} physics steps/s",
                    report.env_steps_per_s, report.env_physics_steps_per_s
                );
                println!(
                    "  raw mj_step      {:>10.0} physics steps/s (same model, same commands)",
                    report.raw_mj_steps_per_s
                );
                println!(
                    "  overhead         {:>10.1} % of raw",
                    100.0 * report.overhead_fraction
                );
                println!("  real-time factor {:>10.0} x", report.realtime_factor);
            }
            Ok(())
        }
        BenchTarget::Model {
            json,
            rows,
            repeats,
            train_steps,
            train_only,
            asset,
        } => {
            if train_steps < 4 {
                anyhow::bail!("--train-steps must be at least 4 (a quarter of them run at M > 1)");
            }
            let robot = crate::bench::robot::BenchRobot::load(asset.as_deref())?;
            let r = crate::bench::model::run(&robot, rows, repeats, train_steps, train_only)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "hobble bench model ({}: {} members x {} rows, hidden {:?}, input {}, {} threads)",
                    r.robot,
                    r.members, r.rows_per_member, r.hidden, r.input_dim, r.threads
                );
                let t = &r.training;
                let line = |what: &str, m: usize, rate: &crate::model::train::StepRate| {
                    println!(
                        "  training {what:<6} M = {m}      {:>8.1} steps/s, {:>8.1} steps/s without gathering the batch",
                        rate.steps_per_s, rate.raw_steps_per_s
                    )
                };
                line("plain", 1, &t.plain_one_step);
                line("plain", t.future_steps, &t.plain_future);
                if let (Some(one), Some(future)) = (&t.burn_one_step, &t.burn_future) {
                    line("burn", 1, one);
                    line("burn", t.future_steps, future);
                }
                println!(
                    "  training plain, M = 1        {:>8.1} GFLOP/s (3x the forward FLOPs per step)",
                    t.plain_one_step_gflops
                );
                if let Some(i) = &r.inference {
                    println!(
                        "  inference, fast path         {:>8.0} rows/s = {:>6.1} GFLOP/s",
                        i.infer_rows_per_s, i.infer_gflops
                    );
                    println!(
                        "  inference, burn (Flex)       {:>8.1} GFLOP/s",
                        i.burn_infer_gflops
                    );
                    println!(
                        "  GEMM ceiling, same shapes    {:>8.1} GFLOP/s   (1024^3: {:.1} GFLOP/s)",
                        i.ceiling_gflops, i.gemm_1024_gflops
                    );
                    println!(
                        "  fast path / ceiling          {:>8.1} %",
                        100.0 * i.infer_fraction_of_ceiling
                    );
                }
                let peak = &r.fma_peak;
                println!(
                    "  fp32 FMA peak ({}, {} threads) {:>6.1} GFLOP/s: training M = 1 at {:.1} %{}",
                    peak.instruction_set,
                    peak.threads,
                    peak.gflops,
                    100.0 * t.plain_one_step_gflops / peak.gflops,
                    r.inference.as_ref().map_or(String::new(), |i| format!(
                        ", inference at {:.1} %, the GEMM ceiling at {:.1} %",
                        100.0 * i.infer_gflops / peak.gflops,
                        100.0 * i.ceiling_gflops / peak.gflops
                    ))
                );
            }
            Ok(())
        }
        BenchTarget::Baselines {
            json,
            presets,
            repeats,
            asset,
        } => {
            let robot = crate::bench::robot::BenchRobot::load(asset.as_deref())?;
            for preset in presets {
                let r = crate::bench::baselines::run(&robot, &preset, repeats)?;
                if json {
                    println!("{}", serde_json::to_string(&r)?);
                    continue;
                }
                println!(
                    "hobble bench baselines --presets {} ({}, {} threads, control period {} ms)",
                    r.preset, r.robot, r.threads, r.control_period_ms
                );
                println!(
                    "  GrBAL adaptation   {:>8.3} ms per control step ({} SGD step(s) on K = {} transitions, MLP {:?}: {:.1} GFLOP/s)",
                    r.grbal_adapt_ms, r.inner_steps, r.adaptation_window, r.grbal_hidden, r.grbal_adapt_gflops
                );
                println!(
                    "  GrBAL replan       {:>8.1} ms median with the adapted model",
                    r.grbal_replan_ms
                );
                println!(
                    "  ReBAL step         {:>8.3} ms for {} rows (LSTM {}: {:.1} GFLOP/s; GEMM ceiling {:.1} -> {:.1} %)",
                    r.rebal_step_ms,
                    r.rebal_rows,
                    r.rebal_units,
                    r.rebal_step_gflops,
                    r.rebal_ceiling_gflops,
                    100.0 * r.rebal_fraction_of_ceiling
                );
                println!(
                    "  ReBAL observe      {:>8.3} ms per real transition (1 row)",
                    r.rebal_observe_ms
                );
                println!("  ReBAL replan       {:>8.1} ms median", r.rebal_replan_ms);
            }
            Ok(())
        }
        BenchTarget::Plan {
            json,
            presets,
            replans,
            asset,
            frames,
            rounds,
        } => {
            let robot = crate::bench::robot::BenchRobot::load(asset.as_deref())?;
            let runs = (0..rounds.max(1)).flat_map(|_| {
                presets
                    .iter()
                    .flat_map(|preset| frames.iter().map(move |&frame| (preset.clone(), frame)))
            });
            for (preset, frame) in runs.collect::<Vec<_>>() {
                let count = if preset == "paper" {
                    replans
                } else {
                    20 * replans
                };
                let r = crate::bench::plan::run(&robot, &preset, count, frame)?;
                if json {
                    println!("{}", serde_json::to_string(&r)?);
                } else {
                    println!(
                        "hobble bench plan --preset {} ({}, {} frame): {} candidates x {} particles x horizon {} x {} iterations",
                        r.preset,
                        r.robot, r.frame.name(), r.candidates, r.particles, r.horizon, r.iterations
                    );
                    println!("  replan            {:>8.1} ms median, {:.1} ms best, over {} replans (control period {} ms)", r.replan_ms, r.replan_ms_best, r.replans, r.control_period_ms);
                    println!(
                        "  model rows        {:>8.0} rows/s = {:.1} GFLOP/s",
                        r.rows_per_s, r.gflops
                    );
                    println!("  fastest replan    {:>8.1} GFLOP/s", r.gflops_best_replan);
                    println!(
                        "  GEMM ceiling      {:>8.1} GFLOP/s  -> {:.1} % inside the CEM loop ({:.1} % in the fastest replan)",
                        r.ceiling_gflops,
                        100.0 * r.fraction_of_ceiling,
                        100.0 * r.fraction_of_ceiling_best_replan
                    );
                    println!(
                        "  fp32 FMA peak     {:>8.1} GFLOP/s ({}) -> {:.1} % in the fastest replan",
                        r.fma_peak_gflops,
                        r.fma_peak_instruction_set,
                        100.0 * r.fraction_of_fma_peak_best_replan
                    );
                }
            }
            Ok(())
        }
    }
}

fn print_chaos(r: &crate::bench::chaos::ChaosReport) {
    use crate::bench::chaos::{STOP_COMMANDING_BOUND_MS, WALK_AGAIN_BOUND_S, WATCHDOG_BOUND_MS};
    let kills: Vec<String> = r.kills.iter().map(|(k, n)| format!("{k} {n}")).collect();
    println!(
        "hobble bench chaos ({:.0} s, seed {}): {} kills survived ({})",
        r.seconds,
        r.seed,
        r.kills_total(),
        kills.join(", ")
    );
    println!(
        "  commands applied      {} seen, {} non-finite or outside [-1, 1]",
        r.commands_seen, r.bad_commands
    );
    println!(
        "  watchdog              worst {:.0} ms after the planner's death (bound {WATCHDOG_BOUND_MS}), {} kills",
        r.worst_watchdog_ms(),
        r.watchdog_delay_ms.len()
    );
    println!(
        "  planner back          worst {:.1} s to its first action; walking again worst {:.2} s after it, {} of {} within {WALK_AGAIN_BOUND_S} s",
        r.worst_restart_s(),
        r.worst_walk_again_s(),
        r.walk_again_s.len() as u32 - r.slow_recoveries,
        r.walk_again_s.len()
    );
    for slow in r
        .returns
        .iter()
        .filter(|back| back.walk_again_s > WALK_AGAIN_BOUND_S)
    {
        println!(
            "    slow return          {:.2} s after {:.1} s away: {} falls; at the return heading {:+.0} deg, tilt {:.0} deg, height {:.2} m, {:+.2} m/s, step {}; heading {:+.0} deg at the end; {} of {} transitions safe, {} actions",
            slow.walk_again_s,
            slow.planner_absent_s,
            slow.falls,
            slow.heading_at_return_deg,
            slow.tilt_at_return_deg,
            slow.height_at_return_m,
            slow.forward_speed_at_return,
            slow.episode_step_at_return,
            slow.heading_when_walking_deg,
            slow.safe_actions,
            slow.transitions,
            slow.actions
        );
    }
    println!(
        "  sim dead              the planner's last action worst {:.0} ms after (bound {STOP_COMMANDING_BOUND_MS})",
        r.worst_actions_after_sim_death_ms()
    );
    println!(
        "  model-server back     {} restarts, {} transitions lost, planner on its model after {} of them",
        r.acknowledged.len(),
        r.transitions_lost,
        r.model_pickups
    );
    println!(
        "  replay folder         {} transitions in {} episodes, {} interleaved, {} duplicated",
        r.stored_transitions, r.stored_episodes, r.interleaved_episodes, r.duplicate_steps
    );
    println!(
        "  models                {} updates published; at the end the server serves version {}, the planner plans with {}",
        r.model_updates, r.final_server_version, r.final_planner_version
    );
    for v in &r.violations {
        println!("  VIOLATED: {v}");
    }
}

fn print_load(r: &crate::bench::load::LoadReport) {
    println!(
        "hobble bench load ({:.0} s measured, {} lockstep sims + 1 real-time robot, one model-server)",
        r.seconds, r.lockstep_sims
    );
    println!(
        "  ingestion             {:.0} transitions/s stored, publish -> written p50 {:.1} ms p99 {:.1} ms",
        r.ingest_per_s, r.ingest_latency_ms_p50, r.ingest_latency_ms_p99
    );
    println!(
        "  lost                  {} steps missing in {} stored episodes ({} transitions on disk); queues dropped: sims {}, model-server {}",
        r.transitions_lost, r.stored_episodes, r.transitions_stored, r.transitions_dropped_by_sims, r.transitions_dropped_by_server
    );
    println!(
        "  lockstep sims         {:.0} steps/s together",
        r.lockstep_steps_per_s
    );
    println!(
        "  real-time robot       {:.1} actions/s, |interval - 40 ms| p50 {:.1} ms p99 {:.1} ms; planner's control jitter p99 {:.1} ms, {} missed deadlines, {} watchdog trips",
        r.realtime_actions_per_s, r.action_jitter_ms_p50, r.action_jitter_ms_p99, r.control_jitter_ms_p99, r.deadline_misses, r.watchdog_trips
    );
    let mut names: Vec<&String> = r.rss_mib_start.keys().collect();
    names.sort();
    for name in names {
        println!(
            "  memory {:<15} {:.0} MiB after the warm-up, {:.0} MiB at the end",
            name,
            r.rss_mib_start[name],
            r.rss_mib_end.get(name).copied().unwrap_or(f64::NAN)
        );
    }
}
