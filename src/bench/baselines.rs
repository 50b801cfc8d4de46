//! The meta-learning baselines' costs inside the control loop, on the quadruped's shapes (or
//! those of the robot `--asset` names):
//! GrBAL's adaptation before every plan (inner SGD steps on the last K transitions, then the
//! fast-path model built from the adapted weights) and ReBAL's recurrent step (the LSTM cell and
//! head on every planner row, and on the one real transition per control step), each with the
//! replan it serves, against the machine's GEMM ceiling on the same shapes.

use std::time::Instant;

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::robot::BenchRobot;
use crate::model::fast::{matmul_with, FastEnsemble};
use crate::model::grbal::{GrbalAdapter, GrbalConfig};
use crate::model::rebal::{FastRecurrent, RebalConfig, RecurrentModel};
use crate::model::{DynamicsModel, ModelConfig, StateLayout};
use crate::plan::{
    CemPlanner, EnsembleParticles, EpisodeModel, PlannerConfig, RebalEpisode, RecurrentParticles,
    RewardSpec,
};

#[derive(Debug, Clone, Serialize)]
pub struct BaselineBenchReport {
    /// The robot planned for ([`BenchRobot::name`]).
    pub robot: String,
    pub preset: String,
    pub threads: usize,
    pub grbal_hidden: Vec<usize>,
    pub adaptation_window: usize,
    pub inner_steps: usize,
    /// Median time of one adaptation (inner steps + building the fast model), ms.
    pub grbal_adapt_ms: f64,
    /// Forward + backward FLOPs of the inner steps over the adaptation time.
    pub grbal_adapt_gflops: f64,
    /// Median replan with the adapted model, ms.
    pub grbal_replan_ms: f64,
    pub rebal_units: usize,
    /// Planner rows per model step (candidates: one particle each, the model is deterministic).
    pub rebal_rows: usize,
    /// Median time of one recurrent step over the planner's rows, ms.
    pub rebal_step_ms: f64,
    pub rebal_step_gflops: f64,
    /// Best-of GEMM on the cell's and head's shapes at the same rows.
    pub rebal_ceiling_gflops: f64,
    pub rebal_fraction_of_ceiling: f64,
    /// Median time of reading one real transition into the episode's hidden state, ms.
    pub rebal_observe_ms: f64,
    /// Median replan, ms.
    pub rebal_replan_ms: f64,
    pub control_period_ms: f64,
}

fn median(mut times: Vec<f64>) -> f64 {
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn timed(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    f()?; // warm-up
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let began = Instant::now();
        f()?;
        times.push(began.elapsed().as_secs_f64());
    }
    Ok(times)
}

pub fn run(robot: &BenchRobot, preset: &str, repeats: usize) -> Result<BaselineBenchReport> {
    let planner_config = PlannerConfig::preset(preset)
        .ok_or_else(|| anyhow::anyhow!("unknown preset `{preset}` (paper, realtime-cpu)"))?;
    let layout = robot.layout();
    let motors = robot.motors();
    let reward = RewardSpec::default()
        .compile(0.04)
        .map_err(anyhow::Error::msg)?;
    let state = robot.standing_state.clone();
    let context = robot.healthy();
    let mut rng = ChaCha8Rng::seed_from_u64(4);

    // GrBAL: the paper's 4 x 200 MLP, K transitions near the stand pose.
    let grbal = GrbalConfig::default();
    let model_config = GrbalConfig::model_config(&ModelConfig::default());
    let meta = DynamicsModel::new(model_config.clone(), layout.clone())?;
    let adapter = GrbalAdapter::new(&meta, &grbal);
    let k = grbal.adaptation_window;
    let jitter = |rng: &mut ChaCha8Rng, n: usize, base: &[f32]| -> Vec<f32> {
        (0..n)
            .flat_map(|_| {
                base.iter()
                    .map(|v| v + rng.gen_range(-0.05..0.05))
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let states = jitter(&mut rng, k, &state);
    let next = jitter(&mut rng, k, &state);
    let actions: Vec<f32> = (0..k * motors).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let mut adapted: Option<FastEnsemble> = None;
    let adapt_times = timed(repeats * 20, || {
        adapted = Some(adapter.adapt(&states, &actions, &next, k)?);
        Ok(())
    })?;
    let grbal_adapt_ms = 1e3 * median(adapt_times.clone());
    let shape = DynamicsModel::net_shape(&model_config, &layout);
    // Forward, backward to the activations and to the weights: three passes' worth.
    let adapt_flops = 3.0 * shape.flops_per_row() * (k * grbal.inner_steps) as f64;
    let grbal_adapt_gflops = adapt_flops / (grbal_adapt_ms * 1e-3) / 1e9;
    let particles = EnsembleParticles::new(adapted.expect("adapted in the warm-up"));
    let mut planner = CemPlanner::new(planner_config.clone(), motors, 1)?;
    let grbal_replan_ms = 1e3
        * median(timed(repeats, || {
            Ok(planner
                .plan(&particles, &reward, &state, &context)
                .map(|_| ())?)
        })?);

    // ReBAL: the paper's LSTM of 256 units and a 200-unit head.
    let rebal = RebalConfig::default();
    let recurrent = FastRecurrent::from_model(&RecurrentModel::new(rebal.clone(), layout.clone())?);
    let rows = planner_config.candidates;
    let l = recurrent.latent_dim();
    let row_states: Vec<f32> = (0..rows).flat_map(|_| state.iter().copied()).collect();
    let row_actions: Vec<f32> = (0..rows * motors)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    let latent: Vec<f32> = (0..rows * l).map(|_| rng.gen_range(-0.5..0.5)).collect();
    let (mut next_states, mut next_latent) =
        (vec![0.0; rows * layout.state_dim], vec![0.0; rows * l]);
    let step_times = timed(repeats * 20, || {
        Ok(recurrent.step(
            &row_states,
            &latent,
            &row_actions,
            rows,
            &mut next_states,
            &mut next_latent,
        )?)
    })?;
    let rebal_step_ms = 1e3 * median(step_times);
    let rebal_step_gflops = recurrent.flops_per_row() * rows as f64 / (rebal_step_ms * 1e-3) / 1e9;
    let rebal_ceiling_gflops = recurrent_ceiling(&layout, &rebal, rows, repeats * 20);
    let particles = std::sync::Arc::new(RecurrentParticles(recurrent));
    let mut episode = RebalEpisode::new(particles.clone());
    let observe_times = timed(repeats * 20, || {
        Ok(episode.observe(&state, &row_actions[..motors], &state)?)
    })?;
    let mut planner = CemPlanner::new(planner_config.clone(), motors, 1)?;
    let start_latent = episode.latent().to_vec();
    let rebal_replan_ms = 1e3
        * median(timed(repeats, || {
            Ok(planner
                .plan_from(particles.as_ref(), &reward, &state, &start_latent, &context)
                .map(|_| ())?)
        })?);

    Ok(BaselineBenchReport {
        robot: robot.name.clone(),
        preset: preset.to_string(),
        threads: rayon::current_num_threads(),
        grbal_hidden: model_config.hidden.clone(),
        adaptation_window: k,
        inner_steps: grbal.inner_steps,
        grbal_adapt_ms,
        grbal_adapt_gflops,
        grbal_replan_ms,
        rebal_units: rebal.hidden_units,
        rebal_rows: rows,
        rebal_step_ms,
        rebal_step_gflops,
        rebal_ceiling_gflops,
        rebal_fraction_of_ceiling: rebal_step_gflops / rebal_ceiling_gflops,
        rebal_observe_ms: 1e3 * median(observe_times),
        rebal_replan_ms,
        control_period_ms: 40.0,
    })
}

/// Best-of GEMM GFLOP/s on the recurrent step's products ([rows, in + H] x [in + H, 4H] and the
/// head) with gemm's own threading.
fn recurrent_ceiling(
    layout: &StateLayout,
    config: &RebalConfig,
    rows: usize,
    repeats: usize,
) -> f64 {
    let (input, h) = (layout.input_dim(false), config.hidden_units);
    let mut dims = vec![(input + h, 4 * h)];
    let mut width = h + input;
    for &out in config
        .head_hidden
        .iter()
        .chain(std::iter::once(&layout.state_dim))
    {
        dims.push((width, out));
        width = out;
    }
    let flops: f64 = dims.iter().map(|&(i, o)| 2.0 * (rows * i * o) as f64).sum();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let weights: Vec<Vec<f32>> = dims
        .iter()
        .map(|&(i, o)| (0..i * o).map(|_| rng.gen_range(-0.1..0.1)).collect())
        .collect();
    let widest = dims.iter().map(|&(i, o)| i.max(o)).max().unwrap_or(0);
    let a: Vec<f32> = (0..rows * widest)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    let mut c = vec![0.0f32; rows * widest];
    let threads = rayon::current_num_threads();
    let mut best = f64::INFINITY;
    for _ in 0..repeats.max(1) {
        let began = Instant::now();
        for (w, &(i, o)) in weights.iter().zip(&dims) {
            matmul_with(rows, o, i, &a, w, &mut c, gemm::Parallelism::Rayon(threads));
        }
        best = best.min(began.elapsed().as_secs_f64());
    }
    flops / best / 1e9
}
