//! How a state vector becomes model input and how a predicted change becomes the next state.
//!
//! For a legged robot (`robot::RobotDescription::state_layout`; the state is 10 + 2n numbers for
//! n motors, see `sim::observation`): the torso's x and y are left out of the input (walking on
//! flat ground does not depend on where the robot is), the orientation is fed as the raw unit
//! quaternion (4 numbers, continuous along a trajectory because MuJoCo integrates it), and every
//! other state number is fed as is. The model predicts the change of every state number; after
//! adding it the quaternion is renormalised to unit length. With `StateSet::AngularVelocity` the
//! torso's angular velocity follows as 3 more inputs and outputs.

use serde::{Deserialize, Serialize};

use super::error::ModelError;

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateLayout {
    pub state_dim: usize,
    pub action_dim: usize,
    /// Length of the context (damage) vector that a model may or may not see.
    pub context_dim: usize,
    /// State indices left out of the model input.
    pub dropped_inputs: Vec<usize>,
    /// Start index of a unit quaternion in the state, renormalised after each prediction.
    pub quaternion: Option<usize>,
}

impl StateLayout {
    /// A plain vector system: every state number is an input, nothing renormalised.
    pub fn plain(state_dim: usize, action_dim: usize, context_dim: usize) -> Self {
        Self {
            state_dim,
            action_dim,
            context_dim,
            dropped_inputs: Vec::new(),
            quaternion: None,
        }
    }

    /// State indices that feed the model, in order.
    pub fn kept_inputs(&self) -> Vec<usize> {
        (0..self.state_dim)
            .filter(|i| !self.dropped_inputs.contains(i))
            .collect()
    }

    /// Model input width: kept state numbers, then the context if used, then the action.
    pub fn input_dim(&self, use_context: bool) -> usize {
        self.kept_inputs().len() + if use_context { self.context_dim } else { 0 } + self.action_dim
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.state_dim == 0 || self.action_dim == 0 {
            return Err("state and action dimensions must be positive".into());
        }
        if let Some(i) = self.dropped_inputs.iter().find(|&&i| i >= self.state_dim) {
            return Err(format!(
                "dropped input {i} is outside the state (dimension {})",
                self.state_dim
            ));
        }
        if let Some(q) = self.quaternion {
            if q + 4 > self.state_dim {
                return Err(format!(
                    "quaternion at {q} does not fit in a state of dimension {}",
                    self.state_dim
                ));
            }
        }
        Ok(())
    }

    /// Writes one model input row into `out` (length `input_dim`).
    pub fn write_input(
        &self,
        kept: &[usize],
        state: &[f32],
        context: Option<&[f32]>,
        action: &[f32],
        out: &mut [f32],
    ) {
        let mut k = 0;
        for &i in kept {
            out[k] = state[i];
            k += 1;
        }
        if let Some(context) = context {
            out[k..k + context.len()].copy_from_slice(context);
            k += context.len();
        }
        out[k..k + action.len()].copy_from_slice(action);
    }

    /// Checks that `rows` (state, context, action) triples are laid out back to back; the context
    /// only when `use_context`.
    pub fn check_rows(
        &self,
        states: &[f32],
        contexts: &[f32],
        actions: &[f32],
        rows: usize,
        use_context: bool,
    ) -> Result<(), ModelError> {
        let expect = |what: &'static str, got: usize, width: usize| {
            if got != rows * width {
                Err(ModelError::Dimension {
                    what,
                    got,
                    expected: rows * width,
                })
            } else {
                Ok(())
            }
        };
        expect("states", states.len(), self.state_dim)?;
        expect("actions", actions.len(), self.action_dim)?;
        if use_context {
            expect("damage vectors", contexts.len(), self.context_dim)?;
        }
        Ok(())
    }

    /// Writes the model inputs of rows `first..` (as many as `out` holds) of triples laid out back
    /// to back; `kept` is [`Self::kept_inputs`].
    #[allow(clippy::too_many_arguments)]
    pub fn write_input_rows(
        &self,
        kept: &[usize],
        use_context: bool,
        states: &[f32],
        contexts: &[f32],
        actions: &[f32],
        first: usize,
        out: &mut [f32],
    ) {
        let width = kept.len() + if use_context { self.context_dim } else { 0 } + self.action_dim;
        let (s, a, c) = (self.state_dim, self.action_dim, self.context_dim);
        for (k, row) in out.chunks_exact_mut(width).enumerate() {
            let r = first + k;
            let context = use_context.then(|| &contexts[r * c..(r + 1) * c]);
            self.write_input(
                kept,
                &states[r * s..(r + 1) * s],
                context,
                &actions[r * a..(r + 1) * a],
                row,
            );
        }
    }

    /// Renormalises the quaternion slot of a state in place (no-op without one).
    pub fn renormalise(&self, state: &mut [f32]) {
        if let Some(q) = self.quaternion {
            let norm = state[q..q + 4].iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm > 1e-6 {
                state[q..q + 4].iter_mut().for_each(|v| *v /= norm);
            }
        }
    }
}
