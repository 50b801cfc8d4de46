//! How well a model predicts transitions it was not trained on: the yardstick the model-server
//! uses to decide whether a retrained model replaces the one in service.

use super::replay::ReplayBuffer;
use super::{DynamicsModel, FastEnsemble, ModelError};

/// Rows per prediction batch.
const BATCH: usize = 2048;

/// One-step errors of the ensemble-mean prediction on held-out transitions, in units of `scale`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoldoutError {
    /// Mean squared error per state dimension.
    pub mse: f64,
    /// Gaussian negative log-likelihood per dimension of the mixture's moment-matched Gaussian
    /// (for the deterministic model: unit variance).
    pub nll: f64,
    pub samples: usize,
}

/// Per-dimension standard deviation of the state change in `replay` (floor 1e-6): the shared
/// unit that makes two models' errors comparable.
pub fn delta_scale(replay: &ReplayBuffer) -> Vec<f32> {
    let s = replay.state_dim;
    let (mut sum, mut sum_sq, mut n) = (vec![0.0f64; s], vec![0.0f64; s], 0usize);
    for_each_transition(replay, |state, _, _, next| {
        for j in 0..s {
            let d = (next[j] - state[j]) as f64;
            sum[j] += d;
            sum_sq[j] += d * d;
        }
        n += 1;
    });
    (0..s)
        .map(|j| {
            let mean = sum[j] / n.max(1) as f64;
            ((sum_sq[j] / n.max(1) as f64 - mean * mean).max(0.0).sqrt() as f32).max(1e-6)
        })
        .collect()
}

fn for_each_transition(
    replay: &ReplayBuffer,
    mut visit: impl FnMut(&[f32], &[f32], &[f32], &[f32]),
) {
    for (index, segment) in replay.segments().iter().enumerate() {
        for step in 0..segment.len(replay.action_dim) {
            visit(
                replay.state(index, step),
                replay.context(index),
                replay.action(index, step),
                replay.state(index, step + 1),
            );
        }
    }
}

/// One recorded transition: state, context, action, next state.
type Row = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>);

pub fn holdout_error(
    model: &DynamicsModel,
    replay: &ReplayBuffer,
    scale: &[f32],
) -> Result<HoldoutError, ModelError> {
    let s = replay.state_dim;
    if scale.len() != s {
        return Err(ModelError::Dimension {
            what: "error scale",
            got: scale.len(),
            expected: s,
        });
    }
    let fast = FastEnsemble::from_model(model);
    let members = fast.members();
    let mut rows: Vec<Row> = Vec::new();
    for_each_transition(replay, |state, context, action, next| {
        rows.push((
            state.to_vec(),
            context.to_vec(),
            action.to_vec(),
            next.to_vec(),
        ))
    });
    let (mut squared, mut nll, mut samples) = (0.0f64, 0.0f64, 0usize);
    for batch in rows.chunks(BATCH) {
        let n = batch.len();
        let replicate = |pick: &dyn Fn(&Row) -> &Vec<f32>| -> Vec<f32> {
            (0..members)
                .flat_map(|_| batch.iter().flat_map(|row| pick(row).iter().copied()))
                .collect()
        };
        let states = replicate(&|r| &r.0);
        let contexts = replicate(&|r| &r.1);
        let actions = replicate(&|r| &r.2);
        let prediction = fast.predict(&states, &contexts, &actions, n)?;
        for (i, row) in batch.iter().enumerate() {
            for j in 0..s {
                let per_member = |b: usize| prediction.mean_next[(b * n + i) * s + j] as f64;
                let mean = (0..members).map(per_member).sum::<f64>() / members as f64;
                let spread = (0..members)
                    .map(|b| (per_member(b) - mean).powi(2))
                    .sum::<f64>()
                    / members as f64;
                let aleatoric = prediction.variance.as_ref().map_or(0.0, |v| {
                    (0..members)
                        .map(|b| v[(b * n + i) * s + j] as f64)
                        .sum::<f64>()
                        / members as f64
                });
                let unit = scale[j] as f64;
                let error = (mean - row.3[j] as f64) / unit;
                let variance = if prediction.variance.is_some() {
                    ((spread + aleatoric) / (unit * unit)).max(1e-8)
                } else {
                    1.0
                };
                squared += error * error;
                nll += 0.5
                    * (error * error / variance
                        + variance.ln()
                        + (2.0 * std::f64::consts::PI).ln());
            }
            samples += 1;
        }
    }
    if samples == 0 {
        return Err(ModelError::NotEnoughData {
            windows: 0,
            steps: 1,
            needed: 1,
        });
    }
    let cells = (samples * s) as f64;
    Ok(HoldoutError {
        mse: squared / cells,
        nll: nll / cells,
        samples,
    })
}

/// Open-loop errors of each member over `horizon` steps of held-out data, in units of `scale`:
/// what the planner's TS-inf particles live on. A model can be better one step ahead and worse
/// over a plan's horizon (its errors compound), and the horizon is what decides whether the
/// robot walks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutError {
    /// Mean squared error per state dimension, over every step of every window and member.
    pub mse: f64,
    /// Mean squared error at the last step of the horizon only.
    pub final_mse: f64,
    pub windows: usize,
    pub horizon: usize,
}

/// Rolls every member from the true state of each window (non-overlapping windows of `horizon`
/// steps inside the held-out segments) through the recorded actions on its own predicted means,
/// and scores the predicted states against the recorded ones.
pub fn rollout_error(
    model: &DynamicsModel,
    replay: &ReplayBuffer,
    scale: &[f32],
    horizon: usize,
) -> Result<RolloutError, ModelError> {
    let s = replay.state_dim;
    if scale.len() != s {
        return Err(ModelError::Dimension {
            what: "error scale",
            got: scale.len(),
            expected: s,
        });
    }
    let horizon = horizon.max(1);
    let windows: Vec<_> = replay
        .windows(horizon)
        .into_iter()
        .filter(|w| w.step % horizon == 0)
        .collect();
    if windows.is_empty() {
        return Err(ModelError::NotEnoughData {
            windows: 0,
            steps: horizon,
            needed: 1,
        });
    }
    let fast = FastEnsemble::from_model(model);
    let members = fast.members();
    let (mut squared, mut final_squared) = (0.0f64, 0.0f64);
    for batch in windows.chunks(BATCH) {
        let n = batch.len();
        let per_row = |pick: &dyn Fn(usize) -> Vec<f32>| -> Vec<f32> {
            (0..members).flat_map(|_| (0..n).flat_map(pick)).collect()
        };
        let contexts = per_row(&|i| replay.context(batch[i].segment).to_vec());
        let mut states = per_row(&|i| replay.state(batch[i].segment, batch[i].step).to_vec());
        for k in 0..horizon {
            let actions = per_row(&|i| replay.action(batch[i].segment, batch[i].step + k).to_vec());
            states = match fast.predict(&states, &contexts, &actions, n) {
                Ok(prediction) => prediction.mean_next,
                // A rollout that leaves the finite numbers is as wrong as it gets.
                Err(ModelError::NotFinite { .. }) => {
                    return Ok(RolloutError {
                        mse: f64::INFINITY,
                        final_mse: f64::INFINITY,
                        windows: windows.len(),
                        horizon,
                    })
                }
                Err(e) => return Err(e),
            };
            for b in 0..members {
                for (i, w) in batch.iter().enumerate() {
                    let truth = replay.state(w.segment, w.step + k + 1);
                    let predicted = &states[(b * n + i) * s..(b * n + i + 1) * s];
                    let error: f64 = predicted
                        .iter()
                        .zip(truth)
                        .zip(scale)
                        .map(|((p, t), u)| (((p - t) / u) as f64).powi(2))
                        .sum();
                    squared += error;
                    if k + 1 == horizon {
                        final_squared += error;
                    }
                }
            }
        }
    }
    let cells = (windows.len() * members * s) as f64;
    Ok(RolloutError {
        mse: squared / (cells * horizon as f64),
        final_mse: final_squared / cells,
        windows: windows.len(),
        horizon,
    })
}
