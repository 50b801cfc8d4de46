//! What the damage vector tells a trained model: its prediction errors on fresh data under each
//! damage case, once with the true vector and once with the all-healthy vector.
//!
//! Why it is worth measuring: a motor never damaged in training has a constant entry (1, healthy)
//! in every training input. The normaliser gives a constant feature std 1 and centres it at 0, so
//! that entry's first-layer weights never see a non-zero input and get no gradient from the data
//! (weight decay alone moves them). When that motor dies the entry becomes -1 in normalised units
//! and drives the model through weights nobody fitted. For a training damage, the healthy vector
//! should predict worse than the true one (the vector carries information); for an unseen motor
//! the difference says whether the vector is inert, helps, or injects noise.
//!
//! The data are the experiments' exploration episodes (the noisy trot) under each case, seeded,
//! so every model is scored on the same transitions, in the same unit (the pooled per-dimension
//! std of the state change).

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

use super::trainer::{collect_episode, mix};
use crate::model::evaluate::{delta_scale, holdout_error, rollout_error};
use crate::model::fast::PlainNet;
use crate::model::{DynamicsModel, ReplayBuffer};
use crate::sim::{Damage, DamageSets, EnvConfig, Gait, NoisyGait, RobotEnv, StateSet};

/// How much data to collect and how far to roll out.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeSpec {
    /// Exploration episodes per damage case.
    pub episodes: usize,
    /// Episode length, s (an episode ends early when the robot falls).
    pub seconds: f64,
    /// The noisy trot's noise std, action units (the standard experiment's 0.3).
    pub exploration_std: f64,
    /// Open-loop horizon of the rollout error, steps.
    pub horizon: usize,
    pub seed: u64,
}

impl Default for ProbeSpec {
    fn default() -> Self {
        Self {
            episodes: 2,
            seconds: 10.0,
            exploration_std: 0.3,
            horizon: 10,
            seed: 0,
        }
    }
}

/// Fresh transitions under one damage case.
#[derive(Debug, Clone)]
pub struct ProbeCase {
    pub split: &'static str,
    pub damage: Damage,
    pub data: ReplayBuffer,
}

/// One model on one case. Errors are per state dimension in the pooled unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProbeRow {
    pub model: String,
    pub split: String,
    pub damage: String,
    pub transitions: usize,
    /// One-step MSE of the ensemble mean with the true damage vector ...
    pub mse_true: f64,
    /// ... and with the all-healthy vector.
    pub mse_healthy: f64,
    pub nll_true: f64,
    pub nll_healthy: f64,
    /// `horizon`-step open-loop MSE (each member on its own predictions), true vector ...
    pub rollout_mse_true: f64,
    /// ... and all-healthy vector.
    pub rollout_mse_healthy: f64,
}

impl ProbeRow {
    /// How much worse the healthy vector predicts one step ahead, as a fraction of the true
    /// vector's error: > 0 means the true vector helps.
    pub fn one_step_gain(&self) -> f64 {
        self.mse_healthy / self.mse_true - 1.0
    }

    /// The same over the rollout horizon.
    pub fn rollout_gain(&self) -> f64 {
        self.rollout_mse_healthy / self.rollout_mse_true - 1.0
    }
}

/// The cases probed: every damage of `sets` (training damages first, the healthy robot among
/// them when the set has it), then the unseen singles and pairs.
pub fn probe_cases(sets: &DamageSets) -> Vec<(&'static str, Damage)> {
    let train = sets.train.iter().map(|d| ("train", d.clone()));
    let single = sets.test_single.iter().map(|d| ("test_single", d.clone()));
    let pair = sets.test_pair.iter().map(|d| ("test_pair", d.clone()));
    train.chain(single).chain(pair).collect()
}

/// Collects `spec.episodes` noisy-trot episodes under each case, in the model state `state`.
pub fn collect_probe_data(
    env: &EnvConfig,
    cases: &[(&'static str, Damage)],
    state: StateSet,
    spec: &ProbeSpec,
) -> Result<Vec<ProbeCase>> {
    let mut sim = RobotEnv::new(env.clone())?;
    let dt = sim.control_period();
    let steps = (spec.seconds / dt).round();
    ensure!(
        spec.episodes > 0 && steps >= 2.0,
        "the probe needs at least one episode of two control steps ({} s given)",
        spec.seconds
    );
    let steps = steps as u64;
    let layout = sim.robot().state_layout(state);
    let mut out = Vec::with_capacity(cases.len());
    for (index, (split, damage)) in cases.iter().enumerate() {
        sim.set_damage(damage.clone())?;
        let mut data = ReplayBuffer::new(layout.state_dim, layout.action_dim, layout.context_dim);
        for episode in 0..spec.episodes {
            let id = (index * spec.episodes + episode) as u64;
            let seed = mix(spec.seed, id, 7);
            let mut explorer =
                NoisyGait::new(Gait::for_env(&sim)?, spec.exploration_std, 0.8, seed);
            collect_episode(&mut sim, &mut explorer, steps, seed, &mut data, id)
                .with_context(|| format!("collecting probe data under {damage}"))?;
        }
        out.push(ProbeCase {
            split,
            damage: damage.clone(),
            data,
        });
    }
    Ok(out)
}

/// Every case's transitions in one buffer.
pub fn pooled_data(cases: &[ProbeCase]) -> Result<ReplayBuffer> {
    let Some(first) = cases.first() else {
        bail!("no probe data");
    };
    let mut pooled = first.data.clone();
    for case in &cases[1..] {
        pooled.extend(&case.data)?;
    }
    Ok(pooled)
}

/// The unit every model's errors are measured in: the per-dimension std of the state change over
/// all cases' data pooled.
pub fn pooled_scale(cases: &[ProbeCase]) -> Result<Vec<f32>> {
    Ok(delta_scale(&pooled_data(cases)?))
}

/// Scores `model` on every case with the true and the all-healthy damage vector.
pub fn probe_model(
    model: &DynamicsModel,
    label: &str,
    cases: &[ProbeCase],
    scale: &[f32],
    horizon: usize,
) -> Result<Vec<ProbeRow>> {
    let mut rows = Vec::with_capacity(cases.len());
    for case in cases {
        ensure!(
            case.data.state_dim == model.layout.state_dim,
            "{label} models {} state numbers; the probe data hold {}",
            model.layout.state_dim,
            case.data.state_dim
        );
        let healthy = case
            .data
            .with_context_replaced(&vec![1.0; case.data.context_dim])?;
        let context = |what: &str| format!("scoring {label} under {} ({what})", case.damage);
        let one_true = holdout_error(model, &case.data, scale).with_context(|| context("true"))?;
        let one_healthy =
            holdout_error(model, &healthy, scale).with_context(|| context("healthy"))?;
        let roll_true =
            rollout_error(model, &case.data, scale, horizon).with_context(|| context("true"))?;
        let roll_healthy =
            rollout_error(model, &healthy, scale, horizon).with_context(|| context("healthy"))?;
        rows.push(ProbeRow {
            model: label.to_string(),
            split: case.split.to_string(),
            damage: case.damage.to_string(),
            transitions: one_true.samples,
            mse_true: one_true.mse,
            mse_healthy: one_healthy.mse,
            nll_true: one_true.nll,
            nll_healthy: one_healthy.nll,
            rollout_mse_true: roll_true.mse,
            rollout_mse_healthy: roll_healthy.mse,
        });
    }
    Ok(rows)
}

/// Per model and split: the mean over the split's cases of the one-step and rollout gains, and
/// the number of cases in which the true vector predicts better one step ahead.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitGain {
    pub model: String,
    pub split: String,
    pub rows: usize,
    pub mean_one_step_gain: f64,
    pub mean_rollout_gain: f64,
    pub true_better_one_step: usize,
}

pub fn split_gains(rows: &[ProbeRow]) -> Vec<SplitGain> {
    let mut groups: Vec<(&str, &str)> = Vec::new();
    for row in rows {
        let key = (row.model.as_str(), row.split.as_str());
        if !groups.contains(&key) {
            groups.push(key);
        }
    }
    groups
        .into_iter()
        .map(|(model, split)| {
            let of: Vec<&ProbeRow> = rows
                .iter()
                .filter(|r| r.model == model && r.split == split)
                .collect();
            let n = of.len() as f64;
            SplitGain {
                model: model.to_string(),
                split: split.to_string(),
                rows: of.len(),
                mean_one_step_gain: of.iter().map(|r| r.one_step_gain()).sum::<f64>() / n,
                mean_rollout_gain: of.iter().map(|r| r.rollout_gain()).sum::<f64>() / n,
                true_better_one_step: of.iter().filter(|r| r.mse_true < r.mse_healthy).count(),
            }
        })
        .collect()
}

/// One motor's damage entry in a model's input: whether it varied in the training data, and the
/// norm of its first-layer weight column (mean over members, in normalised units). An entry that
/// never varied was left to the optimiser's weight decay alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DamageInput {
    pub model: String,
    pub motor: usize,
    pub varied_in_training: bool,
    pub first_layer_norm: f64,
}

/// [`DamageInput`] for every motor of a model that reads the damage vector (none otherwise).
pub fn damage_inputs(model: &DynamicsModel, label: &str) -> Vec<DamageInput> {
    if !model.config.use_damage {
        return Vec::new();
    }
    let net = PlainNet::of(&model.net);
    let Some(first) = net.layers.first() else {
        return Vec::new();
    };
    // Input order (`StateLayout::write_input`): kept state numbers, the context, the action.
    let offset = model.layout.kept_inputs().len();
    (0..model.layout.context_dim)
        .map(|motor| {
            let input = offset + motor;
            let norm = (0..net.members)
                .map(|b| {
                    let column = (0..first.output).map(|o| {
                        first.weights[(b * first.input + input) * first.output + o] as f64
                    });
                    column.map(|w| w * w).sum::<f64>().sqrt()
                })
                .sum::<f64>()
                / net.members as f64;
            DamageInput {
                model: label.to_string(),
                motor,
                // The normaliser gives a feature that never varied std exactly 1; a 0/1 entry that
                // varied has std at most 0.5.
                varied_in_training: model.input_norm.std[input] != 1.0,
                first_layer_norm: norm,
            }
        })
        .collect()
}
