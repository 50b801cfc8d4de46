//! Planner speed at the `paper`, `realtime-cpu` and `walking` presets with the paper's 5 x 4x200
//! ensemble on the quadruped (or the robot `--asset` names): ms per replan, model rows/s, and the
//! share of the machine's GEMM ceiling (on the same layer shapes at the preset's rows per member)
//! reached inside the whole CEM loop, and of the machine's fp32 FMA peak (`bench::peak`).

use std::time::Instant;

use anyhow::Result;
use serde::Serialize;

use super::model::{fma_peak, gemm_ceiling_gflops};
use super::robot::BenchRobot;
use crate::model::{DynamicsModel, FastEnsemble, ModelConfig};
use crate::plan::mirror_frame::Mirrored;
use crate::plan::{CemPlanner, EnsembleParticles, ParticleModel, PlannerConfig, RewardSpec};

/// The frame the bench's planner consults its model in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Frame {
    /// The robot's own.
    Robot,
    /// Through the robot's mirror (`plan::mirror_frame`, the path `mirror_when_dead` takes).
    Mirror,
}

impl Frame {
    /// As `--frames` and the JSON report spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Robot => "robot",
            Self::Mirror => "mirror",
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct PlanBenchReport {
    /// The robot planned for ([`BenchRobot::name`]).
    pub robot: String,
    pub preset: String,
    pub frame: Frame,
    pub candidates: usize,
    pub particles: usize,
    pub horizon: usize,
    pub iterations: usize,
    /// Median wall time of one replan.
    pub replan_ms: f64,
    pub replan_ms_best: f64,
    pub replans: usize,
    /// Model rows (one member, one particle, one step) per second inside the CEM loop.
    pub rows_per_s: f64,
    /// Over all timed replans (mean throughput).
    pub gflops: f64,
    /// In the fastest replan, comparable with the best-of ceiling below.
    pub gflops_best_replan: f64,
    /// Best of 10 GEMM passes on the same layer shapes.
    pub ceiling_gflops: f64,
    pub fraction_of_ceiling: f64,
    pub fraction_of_ceiling_best_replan: f64,
    /// The machine's fp32 FMA peak on all threads (`bench::peak`), above any GEMM.
    pub fma_peak_gflops: f64,
    /// The widest FMA the peak ran: avx512f, avx2+fma or scalar.
    pub fma_peak_instruction_set: String,
    /// The fastest replan's GFLOP/s over the FMA peak.
    pub fraction_of_fma_peak_best_replan: f64,
    /// The control period the realtime preset must fit, ms.
    pub control_period_ms: f64,
}

pub fn run(
    robot: &BenchRobot,
    preset: &str,
    replans: usize,
    frame: Frame,
) -> Result<PlanBenchReport> {
    let config = PlannerConfig::preset(preset).ok_or_else(|| {
        anyhow::anyhow!(
            "unknown preset `{preset}` ({})",
            PlannerConfig::PRESETS.join(", ")
        )
    })?;
    let model = DynamicsModel::new(ModelConfig::default(), robot.layout())?;
    let shape = DynamicsModel::net_shape(&model.config, &model.layout);
    let particles = EnsembleParticles::new(FastEnsemble::from_model(&model));
    let mirror = if frame == Frame::Mirror {
        Some(crate::sim::mirror::Mirror::for_robot(&robot.description)?)
    } else {
        None
    };
    let mirrored = match &mirror {
        Some(mirror) => Some(Mirrored::new(&particles, mirror)?),
        None => None,
    };
    let particles: &dyn ParticleModel = match &mirrored {
        Some(mirrored) => mirrored,
        None => &particles,
    };
    let reward = RewardSpec::default()
        .compile(0.04)
        .map_err(anyhow::Error::msg)?;
    let mut planner = CemPlanner::new(config.clone(), robot.motors(), shape.members)?;
    let state = robot.standing_state.clone();
    let context = robot.healthy();
    planner.plan(particles, &reward, &state, &context)?; // warm-up
    let mut times = Vec::new();
    let mut rows = 0;
    for _ in 0..replans.max(1) {
        let began = Instant::now();
        let plan = planner.plan(particles, &reward, &state, &context)?;
        times.push(began.elapsed().as_secs_f64());
        rows += plan.model_rows;
    }
    let total: f64 = times.iter().sum();
    times.sort_by(f64::total_cmp);
    let rows_per_s = rows as f64 / total;
    let gflops = rows_per_s * shape.flops_per_row() / 1e9;
    let rows_per_plan = rows as f64 / times.len() as f64;
    let gflops_best_replan = rows_per_plan / times[0] * shape.flops_per_row() / 1e9;
    let rows_per_member = config.candidates * config.particles / shape.members;
    let ceiling_gflops = gemm_ceiling_gflops(&shape, rows_per_member, 10);
    let peak = fma_peak();
    Ok(PlanBenchReport {
        robot: robot.name.clone(),
        preset: preset.to_string(),
        frame,
        candidates: config.candidates,
        particles: config.particles,
        horizon: config.horizon,
        iterations: config.iterations,
        replan_ms: 1e3 * times[times.len() / 2],
        replan_ms_best: 1e3 * times[0],
        replans: times.len(),
        rows_per_s,
        gflops,
        gflops_best_replan,
        ceiling_gflops,
        fraction_of_ceiling: gflops / ceiling_gflops,
        fraction_of_ceiling_best_replan: gflops_best_replan / ceiling_gflops,
        fma_peak_gflops: peak.gflops,
        fma_peak_instruction_set: peak.instruction_set.to_string(),
        fraction_of_fma_peak_best_replan: gflops_best_replan / peak.gflops,
        control_period_ms: 40.0,
    })
}
