//! Model speed: (a) ensemble gradient steps/s at batch 256 per member on the hand-written
//! gradient path and on burn's autodiff, each with and without gathering the batch, (b) inference rows/s and
//! GFLOP/s at the planning shape (B members x 800 rows through the whole MLP) on the fast path and,
//! for comparison, through burn, and (c) this machine's fp32 GEMM ceiling on the same layer shapes
//! through the `gemm` crate with its AVX-512 kernels and threads, taking the best of two ways of
//! using it (one threaded GEMM per member and layer, or single-threaded GEMMs over row blocks spread
//! on all cores, which is how the fast path runs).

use std::time::Instant;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use super::peak::{fp32_fma_peak, FmaPeak};
use super::robot::BenchRobot;
use crate::model::ensemble::NetShape;
use crate::model::fast::{block_rows, matmul, matmul_with};
use crate::model::train::{GradientPath, StepRate};
use crate::model::{train, DynamicsModel, FastEnsemble, ModelConfig, ReplayBuffer, StateLayout};

#[derive(Debug, Clone, Serialize)]
pub struct ModelBenchReport {
    /// The robot the model is shaped for ([`BenchRobot::name`]).
    pub robot: String,
    pub members: usize,
    pub rows_per_member: usize,
    pub hidden: Vec<usize>,
    pub input_dim: usize,
    pub flops_per_row: f64,
    pub training: TrainingBench,
    /// Inference and the GEMM ceiling; absent with `--train-only`.
    pub inference: Option<InferenceBench>,
    /// The machine's fp32 FMA peak on all threads: no GEMM can beat it.
    pub fma_peak: FmaPeak,
    pub threads: usize,
}

/// Training speed, batch 256 per member, the paper's network.
#[derive(Debug, Clone, Serialize)]
pub struct TrainingBench {
    /// The hand-written path (what `fit` runs), one-step loss (M = 1).
    pub plain_one_step: StepRate,
    /// The hand-written path with the future-trajectory loss at the configured default M.
    pub plain_future: StepRate,
    /// burn's autodiff, the reference, M = 1 and M = future_steps (not run with `--train-only`).
    pub burn_one_step: Option<StepRate>,
    pub burn_future: Option<StepRate>,
    pub future_steps: usize,
    /// The plain path's raw one-step rate in GFLOP/s, counting a step as 3x the forward pass's
    /// FLOPs (forward, weight gradients, input gradients) over every member's batch.
    pub plain_one_step_gflops: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct InferenceBench {
    /// Fast-path inference: model rows (one member, one row) per second.
    pub infer_rows_per_s: f64,
    pub infer_gflops: f64,
    /// The same pass through burn (Flex backend).
    pub burn_infer_gflops: f64,
    /// Best measured GEMM throughput on the same layer shapes.
    pub ceiling_gflops: f64,
    /// infer_gflops / ceiling_gflops.
    pub infer_fraction_of_ceiling: f64,
    /// GEMM throughput on a square 1024^3 product (the machine's large-matrix peak).
    pub gemm_1024_gflops: f64,
}

fn best_of<F: FnMut()>(repeats: usize, mut f: F) -> f64 {
    f();
    (0..repeats)
        .map(|_| {
            let began = Instant::now();
            f();
            began.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Random transitions shaped as `layout`'s robot, enough for full batches.
fn synthetic_replay(layout: &StateLayout, transitions: usize) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut replay = ReplayBuffer::new(layout.state_dim, layout.action_dim, layout.context_dim);
    let healthy = vec![1.0; layout.context_dim];
    let mut state: Vec<f32> = (0..layout.state_dim)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    for t in 0..transitions {
        let action: Vec<f32> = (0..layout.action_dim)
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        let next: Vec<f32> = state
            .iter()
            .map(|s| s * 0.9 + rng.gen_range(-0.1..0.1))
            .collect();
        replay
            .push((t / 500) as u64, &state, &action, &next, &healthy)
            .expect("finite synthetic data");
        state = next;
    }
    replay
}

/// Training and (unless `train_only`) inference speed; `train_steps` timed steps per M = 1
/// measurement (a quarter of them at M), long enough for a profiler with `--train-only`.
pub fn run(
    robot: &BenchRobot,
    rows_per_member: usize,
    repeats: usize,
    train_steps: usize,
    train_only: bool,
) -> Result<ModelBenchReport> {
    let config = ModelConfig::default();
    let layout = robot.layout();
    let shape: NetShape = DynamicsModel::net_shape(&config, &layout);
    let members = shape.members;
    let threads = rayon::current_num_threads();

    // (a) training.
    let replay = synthetic_replay(&layout, 4000);
    let one_step = DynamicsModel::new(
        ModelConfig {
            future_steps: 1,
            ..config.clone()
        },
        layout.clone(),
    )?;
    let future = DynamicsModel::new(config.clone(), layout.clone())?;
    let rate = |model: &DynamicsModel, steps: usize, path: GradientPath| {
        train::gradient_step_rate(model, &replay, steps, path).with_context(|| {
            format!(
                "timing {} training at M = {}",
                path.name(),
                model.config.future_steps
            )
        })
    };
    let plain_one_step = rate(&one_step, train_steps, GradientPath::Plain)?;
    let plain_future = rate(&future, train_steps / 4, GradientPath::Plain)?;
    let (burn_one_step, burn_future) = if train_only {
        (None, None)
    } else {
        (
            Some(rate(&one_step, train_steps, GradientPath::Burn)?),
            Some(rate(&future, train_steps / 4, GradientPath::Burn)?),
        )
    };
    let step_flops = 3.0 * shape.flops_per_row() * (members * config.batch_size) as f64;
    let training = TrainingBench {
        plain_one_step,
        plain_future,
        burn_one_step,
        burn_future,
        future_steps: config.future_steps,
        plain_one_step_gflops: step_flops * plain_one_step.raw_steps_per_s / 1e9,
    };
    let inference = if train_only {
        None
    } else {
        Some(inference(&shape, &future, rows_per_member, repeats))
    };
    Ok(ModelBenchReport {
        robot: robot.name.clone(),
        members,
        rows_per_member,
        hidden: shape.hidden.clone(),
        input_dim: shape.input_dim,
        flops_per_row: shape.flops_per_row(),
        training,
        inference,
        fma_peak: fma_peak(),
        threads,
    })
}

/// The FMA peak as every bench reports it: best of 5 passes of ~0.1 s.
pub fn fma_peak() -> FmaPeak {
    fp32_fma_peak(20_000_000, 5)
}

fn inference(
    shape: &NetShape,
    future: &DynamicsModel,
    rows_per_member: usize,
    repeats: usize,
) -> InferenceBench {
    let members = shape.members;
    let threads = rayon::current_num_threads();
    // (b) inference at the planning shape.
    let fast = FastEnsemble::from_model(future);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let inputs: Vec<f32> = (0..members * rows_per_member * shape.input_dim)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    let out_width = shape.layer_dims().last().expect("layers").1;
    let mut outputs = vec![0.0; members * rows_per_member * out_width];
    let fast_seconds = best_of(repeats, || {
        fast.forward(&inputs, rows_per_member, &mut outputs)
            .expect("shapes match")
    });
    let total_rows = (members * rows_per_member) as f64;
    let flops = total_rows * shape.flops_per_row();

    let burn_seconds = {
        use burn::prelude::*;
        let device = crate::model::dynamics::cpu_device();
        let x = Tensor::<3>::from_data(
            TensorData::new(inputs.clone(), [members, rows_per_member, shape.input_dim]),
            &device,
        );
        best_of(repeats.min(5), || {
            let (mean, logvar) = future.net.forward(x.clone());
            let _ = mean.into_data();
            let _ = logvar.map(|lv| lv.into_data());
        })
    };

    // (c) the GEMM ceiling on the same layer shapes.
    let ceiling_gflops = gemm_ceiling_gflops(shape, rows_per_member, repeats);

    let n = 1024;
    let a: Vec<f32> = (0..n * n).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let mut c = vec![0.0f32; n * n];
    let square = best_of(repeats.min(5), || {
        matmul_with(n, n, n, &a, &a, &mut c, gemm::Parallelism::Rayon(threads))
    });

    let infer_gflops = flops / fast_seconds / 1e9;
    InferenceBench {
        infer_rows_per_s: total_rows / fast_seconds,
        infer_gflops,
        burn_infer_gflops: flops / burn_seconds / 1e9,
        ceiling_gflops,
        infer_fraction_of_ceiling: infer_gflops / ceiling_gflops,
        gemm_1024_gflops: 2.0 * (n * n * n) as f64 / square / 1e9,
    }
}

/// The best fp32 GEMM throughput this machine gives on the network's layer shapes for
/// `rows_per_member` rows per member: the better of one threaded GEMM per member and layer, and
/// single-threaded GEMMs over row blocks spread on all cores.
pub fn gemm_ceiling_gflops(shape: &NetShape, rows_per_member: usize, repeats: usize) -> f64 {
    let members = shape.members;
    let threads = rayon::current_num_threads();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let flops = (members * rows_per_member) as f64 * shape.flops_per_row();
    let dims = shape.layer_dims();
    let weights: Vec<Vec<f32>> = dims
        .iter()
        .map(|&(i, o)| (0..i * o).map(|_| rng.gen_range(-0.1..0.1)).collect())
        .collect();
    let widest = dims.iter().map(|&(i, o)| i.max(o)).max().unwrap_or(0);
    let block = block_rows(rows_per_member, members);
    let activations: Vec<f32> = (0..rows_per_member.max(block) * widest)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    let mut scratch = vec![0.0f32; rows_per_member * widest];
    let threaded = best_of(repeats, || {
        for _ in 0..members {
            for (l, &(i, o)) in dims.iter().enumerate() {
                matmul_with(
                    rows_per_member,
                    o,
                    i,
                    &activations,
                    &weights[l],
                    &mut scratch,
                    gemm::Parallelism::Rayon(threads),
                );
            }
        }
    });
    let blocks: Vec<usize> = (0..members * rows_per_member.div_ceil(block)).collect();
    let blocked = best_of(repeats, || {
        blocks.par_iter().for_each(|_| {
            let mut out = vec![0.0f32; block * widest];
            for (l, &(i, o)) in dims.iter().enumerate() {
                matmul(block, o, i, &activations, &weights[l], &mut out);
            }
        });
    });
    let blocked_flops = (blocks.len() * block) as f64 * shape.flops_per_row();
    (flops / threaded).max(blocked_flops / blocked) / 1e9
}
