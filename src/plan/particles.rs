//! The planner's one view of a dynamics model: "advance a batch of particles one step".

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use std::sync::Mutex;

use crate::model::fast::fast_exp;
use crate::model::{FastEnsemble, ModelError};

/// Rows per chunk of parallel noise sampling; each chunk has its own RNG stream seeded from the
/// call's seed and the chunk index, so results do not depend on the number of threads.
const NOISE_CHUNK_ROWS: usize = 256;

/// One step's input for a batch of particles, rows grouped by ensemble member.
#[derive(Debug, Clone, Copy)]
pub struct ParticleBatch<'a> {
    /// The damage vector, the same for every row.
    pub context: &'a [f32],
    /// [rows, state_dim].
    pub states: &'a [f32],
    /// [rows, latent_dim] (empty for a feed-forward model).
    pub latent: &'a [f32],
    /// [rows, action_dim].
    pub actions: &'a [f32],
    /// Rows `[b * rows_per_member, (b + 1) * rows_per_member)` go through member `b`.
    pub rows_per_member: usize,
    /// Some: sample the next state around each member's predicted mean (aleatoric noise, as
    /// PETS); None: the predicted mean.
    pub noise: Option<Noise>,
}

/// How a [`ParticleBatch`] samples its next states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Noise {
    pub seed: u64,
    /// The sampled deviation is this times the predicted standard deviation (1: the member's
    /// Gaussian, as PETS; between 0 and 1, a narrower one).
    pub scale: f32,
}

impl Noise {
    /// The member's own Gaussian, as PETS samples it.
    pub fn full(seed: u64) -> Self {
        Self { seed, scale: 1.0 }
    }
}

/// Where one step's results go, shaped as the batch's `states` and `latent`.
#[derive(Debug)]
pub struct ParticleStep<'a> {
    pub next: &'a mut [f32],
    pub next_latent: &'a mut [f32],
}

/// A model the planner can roll particles through. Rows are grouped by ensemble member: rows
/// `[b * n, (b + 1) * n)` go through member `b`.
pub trait ParticleModel: Sync {
    fn state_dim(&self) -> usize;
    fn action_dim(&self) -> usize;
    /// Ensemble members; particles are bound to members.
    fn members(&self) -> usize;
    /// Floats of recurrent state each row carries besides the state (0 for a feed-forward model):
    /// the planner starts every particle from the same recurrent state and carries it along.
    fn latent_dim(&self) -> usize {
        0
    }
    /// Whether `noise` makes rows of the same member differ. When it does not, particles
    /// bound to one member are identical and the planner evaluates each only once.
    fn stochastic(&self) -> bool {
        true
    }
    /// Writes the next state of every row of `batch` into `out.next` and its next recurrent
    /// state into `out.next_latent` (both empty for a feed-forward model). Non-finite inputs are
    /// not an error here: they propagate, and the planner scores them as invalid.
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError>;
}

/// [`FastEnsemble`] as a particle model.
pub struct EnsembleParticles {
    model: FastEnsemble,
    buffers: Mutex<(Vec<f32>, Vec<f32>, Vec<f32>)>,
}

impl EnsembleParticles {
    pub fn new(model: FastEnsemble) -> Self {
        Self {
            model,
            buffers: Mutex::new((Vec::new(), Vec::new(), Vec::new())),
        }
    }

    pub fn model(&self) -> &FastEnsemble {
        &self.model
    }
}

impl ParticleModel for EnsembleParticles {
    fn state_dim(&self) -> usize {
        self.model.layout().state_dim
    }

    fn action_dim(&self) -> usize {
        self.model.layout().action_dim
    }

    fn members(&self) -> usize {
        self.model.members()
    }

    fn stochastic(&self) -> bool {
        self.model.probabilistic()
    }

    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let ParticleBatch {
            context,
            states,
            actions,
            rows_per_member,
            noise,
            ..
        } = *batch;
        let next = &mut *out.next;
        let layout = self.model.layout();
        let (s, a, c) = (layout.state_dim, layout.action_dim, layout.context_dim);
        let rows = self.model.members() * rows_per_member;
        if states.len() != rows * s || next.len() != rows * s {
            return Err(ModelError::Dimension {
                what: "particle states",
                got: states.len(),
                expected: rows * s,
            });
        }
        if actions.len() != rows * a {
            return Err(ModelError::Dimension {
                what: "particle actions",
                got: actions.len(),
                expected: rows * a,
            });
        }
        if self.model.uses_context() && context.len() != c {
            return Err(ModelError::Dimension {
                what: "damage vector",
                got: context.len(),
                expected: c,
            });
        }
        let mut guard = self
            .buffers
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        let (inputs, outputs, contexts) = &mut *guard;
        let width_in = self.model.input_dim();
        let width_out = if self.model.probabilistic() { 2 * s } else { s };
        inputs.resize(rows * width_in, 0.0);
        outputs.resize(rows * width_out, 0.0);
        if self.model.uses_context() {
            contexts.clear();
            (0..rows).for_each(|_| contexts.extend_from_slice(context));
        }
        self.model
            .write_inputs(states, contexts, actions, rows, inputs);
        self.model.forward(inputs, rows_per_member, outputs)?;
        let sample = noise.filter(|_| self.model.probabilistic());
        let noise_scale = sample.map_or(0.0, |noise| noise.scale);
        let outputs = &*outputs;
        next.par_chunks_mut(NOISE_CHUNK_ROWS * s)
            .enumerate()
            .for_each(|(chunk, next_chunk)| {
                let mut rng = sample.map(|noise| {
                    Xoshiro256PlusPlus::seed_from_u64(
                        noise.seed ^ (chunk as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
                    )
                });
                let first = chunk * NOISE_CHUNK_ROWS;
                for (k, out_state) in next_chunk.chunks_exact_mut(s).enumerate() {
                    let r = first + k;
                    let out = &outputs[r * width_out..(r + 1) * width_out];
                    let state = &states[r * s..(r + 1) * s];
                    for j in 0..s {
                        let mut delta = out[j];
                        if let Some(rng) = rng.as_mut() {
                            let z: f32 = StandardNormal.sample(rng);
                            delta += noise_scale * fast_exp(0.5 * out[s + j]) * z;
                        }
                        out_state[j] = state[j] + delta;
                    }
                    layout.renormalise(out_state);
                }
            });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{DynamicsModel, ModelConfig, StateLayout};

    /// With one seed, the sampled deviation from each member's mean is `noise_scale` times the
    /// full Gaussian's: a scale of 0.5 halves it, and 0 is the mean itself.
    #[test]
    fn noise_scale_shrinks_the_sampled_deviation_in_proportion() {
        let config = ModelConfig {
            ensemble_size: 2,
            hidden: vec![16, 16],
            weight_decay: vec![1e-4; 3],
            seed: 3,
            ..ModelConfig::default()
        };
        let model = DynamicsModel::new(config, StateLayout::plain(3, 2, 0)).unwrap();
        let particles = EnsembleParticles::new(FastEnsemble::from_model(&model));
        let rows_per_member = 4;
        let rows = 2 * rows_per_member;
        let states: Vec<f32> = (0..rows * 3).map(|i| (i as f32 * 0.37).sin()).collect();
        let actions: Vec<f32> = (0..rows * 2).map(|i| (i as f32 * 0.61).cos()).collect();
        let step = |noise: Option<Noise>| {
            let mut next = vec![0.0; rows * 3];
            particles
                .propagate(
                    &ParticleBatch {
                        context: &[],
                        states: &states,
                        latent: &[],
                        actions: &actions,
                        rows_per_member,
                        noise,
                    },
                    &mut ParticleStep {
                        next: &mut next,
                        next_latent: &mut [],
                    },
                )
                .unwrap();
            next
        };
        let mean = step(None);
        let full = step(Some(Noise::full(11)));
        let half = step(Some(Noise {
            seed: 11,
            scale: 0.5,
        }));
        let none = step(Some(Noise {
            seed: 11,
            scale: 0.0,
        }));
        let spread = full
            .iter()
            .zip(&mean)
            .map(|(f, m)| (f - m).abs())
            .fold(0.0f32, f32::max);
        assert!(
            spread > 1e-2,
            "the full Gaussian barely moved a row: {spread}"
        );
        for j in 0..rows * 3 {
            let (full_dev, half_dev) = (full[j] - mean[j], half[j] - mean[j]);
            assert!(
                (half_dev - 0.5 * full_dev).abs() <= 1e-5 * (1.0 + full_dev.abs()),
                "value {j}: half-scale deviation {half_dev}, full {full_dev}"
            );
            assert_eq!(none[j], mean[j], "value {j}: a zero scale is not the mean");
        }
    }
}
