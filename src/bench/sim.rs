//! Environment overhead: control steps/s of `RobotEnv` against raw `mj_step` on the same model
//! and the very same physics. The environment drives the trot while recording the motor commands of
//! every physics step; the raw loop then replays those commands from the same initial state with
//! nothing but `mj_step`, so both loops integrate identical contacts and the difference is exactly
//! what the environment adds (servo, damage, validation, observation, bookkeeping).

use std::time::Instant;

use anyhow::{ensure, Context, Result};
use mujoco_rs::prelude::*;
use serde::Serialize;

use crate::sim::env::EMBEDDED_QUADRUPED_XML;
use crate::sim::{EnvConfig, Gait, Policy, RobotEnv};

#[derive(Debug, Clone, Serialize)]
pub struct SimBenchReport {
    /// Control steps per episode timed.
    pub control_steps: u64,
    pub frame_skip: usize,
    /// Environment control steps per second (best of `repeats`).
    pub env_steps_per_s: f64,
    /// The same, counted in physics steps.
    pub env_physics_steps_per_s: f64,
    /// Raw `mj_step` calls per second replaying the same motor commands (best of `repeats`).
    pub raw_mj_steps_per_s: f64,
    /// 1 - env_physics_steps_per_s / raw_mj_steps_per_s: the share of time the environment adds.
    pub overhead_fraction: f64,
    /// Simulated seconds per wall second in the environment.
    pub realtime_factor: f64,
    pub repeats: usize,
}

pub fn run(control_steps: u64, repeats: usize) -> Result<SimBenchReport> {
    ensure!(
        control_steps > 0 && repeats > 0,
        "control_steps and repeats must be positive"
    );
    let config = EnvConfig::default();
    let mut env = RobotEnv::new(config.clone()).context("loading the quadruped")?;
    let mut gait = Gait::for_env(&env)?;

    let mut best_env = f64::INFINITY;
    let mut commands = Vec::new();
    let mut start_state = (Vec::new(), Vec::new());
    let mut end_state = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        let mut observation = env.reset(0);
        start_state = env.physics_state();
        env.record_motor_commands(true);
        let began = Instant::now();
        for step in 0..control_steps {
            let action = gait.act(&observation, step);
            observation = env.step(&action)?.observation;
        }
        best_env = best_env.min(began.elapsed().as_secs_f64());
        commands = env.take_motor_command_log();
        env.record_motor_commands(false);
        end_state = env.physics_state();
    }

    let model =
        MjModel::from_xml_string(EMBEDDED_QUADRUPED_XML).context("loading the raw model")?;
    let mut data = MjData::new(&model);
    let mut best_raw = f64::INFINITY;
    for _ in 0..repeats {
        data.reset();
        data.qpos_mut().copy_from_slice(&start_state.0);
        data.qvel_mut().copy_from_slice(&start_state.1);
        data.forward();
        let began = Instant::now();
        for ctrl in &commands {
            data.ctrl_mut().copy_from_slice(ctrl);
            data.step();
        }
        best_raw = best_raw.min(began.elapsed().as_secs_f64());
    }
    ensure!(
        data.qpos() == end_state.0.as_slice() && data.qvel() == end_state.1.as_slice(),
        "the raw replay diverged from the environment: the comparison would not be like for like"
    );

    let physics_steps = commands.len() as f64;
    let env_physics_steps_per_s = physics_steps / best_env;
    let raw_mj_steps_per_s = physics_steps / best_raw;
    Ok(SimBenchReport {
        control_steps,
        frame_skip: config.frame_skip,
        env_steps_per_s: control_steps as f64 / best_env,
        env_physics_steps_per_s,
        raw_mj_steps_per_s,
        overhead_fraction: 1.0 - env_physics_steps_per_s / raw_mj_steps_per_s,
        realtime_factor: control_steps as f64 * env.control_period() / best_env,
        repeats,
    })
}
