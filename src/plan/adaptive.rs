//! Models that adapt along an episode. The planner asks an [`EpisodeModel`] for the model to plan
//! each step with; it tells it every real transition as it happens.
//!
//! - [`StaticModel`]: a trained model used as is (the ensembles, Vanilla DM);
//! - [`GrbalEpisode`]: GrBAL, adapted by SGD on the episode's last K transitions before every plan;
//! - [`RebalEpisode`]: ReBAL, whose LSTM state runs along the episode and is copied to every
//!   particle of every candidate.

use std::collections::VecDeque;
use std::sync::Arc;

use super::particles::{EnsembleParticles, ParticleBatch, ParticleModel, ParticleStep};
use crate::model::grbal::GrbalAdapter;
use crate::model::rebal::FastRecurrent;
use crate::model::ModelError;

/// The planner's view of a model over one episode.
pub trait EpisodeModel: Send {
    /// A new episode starts: forget what the last one showed.
    fn reset(&mut self);
    /// A real transition of this episode: `state`, the executed `action`, the observed `next_state`.
    fn observe(
        &mut self,
        state: &[f32],
        action: &[f32],
        next_state: &[f32],
    ) -> Result<(), ModelError>;
    /// The model to plan the next step with, and the recurrent state every particle starts from
    /// (empty for a feed-forward model).
    fn current(&mut self) -> Result<(&dyn ParticleModel, &[f32]), ModelError>;
}

/// A model that does not change along an episode.
pub struct StaticModel(pub Arc<dyn ParticleModel + Send>);

impl EpisodeModel for StaticModel {
    fn reset(&mut self) {}

    fn observe(&mut self, _: &[f32], _: &[f32], _: &[f32]) -> Result<(), ModelError> {
        Ok(())
    }

    fn current(&mut self) -> Result<(&dyn ParticleModel, &[f32]), ModelError> {
        Ok((self.0.as_ref(), &[]))
    }
}

/// GrBAL at run time: keeps the episode's last K transitions; before a plan that follows a new
/// transition, adapts the meta weights on them (from the meta weights, never from the last
/// adaptation). With no transition yet (the episode's first step) it plans with the meta weights.
pub struct GrbalEpisode {
    adapter: Arc<GrbalAdapter>,
    window: usize,
    recent: VecDeque<(Vec<f32>, Vec<f32>, Vec<f32>)>,
    adapted: Option<EnsembleParticles>,
}

impl GrbalEpisode {
    pub fn new(adapter: Arc<GrbalAdapter>, window: usize) -> Self {
        Self {
            adapter,
            window,
            recent: VecDeque::with_capacity(window + 1),
            adapted: None,
        }
    }
}

impl EpisodeModel for GrbalEpisode {
    fn reset(&mut self) {
        self.recent.clear();
        self.adapted = None;
    }

    fn observe(
        &mut self,
        state: &[f32],
        action: &[f32],
        next_state: &[f32],
    ) -> Result<(), ModelError> {
        self.recent
            .push_back((state.to_vec(), action.to_vec(), next_state.to_vec()));
        while self.recent.len() > self.window {
            self.recent.pop_front();
        }
        self.adapted = None;
        Ok(())
    }

    fn current(&mut self) -> Result<(&dyn ParticleModel, &[f32]), ModelError> {
        if self.adapted.is_none() {
            let (mut states, mut actions, mut next) = (Vec::new(), Vec::new(), Vec::new());
            for (s, a, n) in &self.recent {
                states.extend_from_slice(s);
                actions.extend_from_slice(a);
                next.extend_from_slice(n);
            }
            let model = self
                .adapter
                .adapt(&states, &actions, &next, self.recent.len())?;
            self.adapted = Some(EnsembleParticles::new(model));
        }
        Ok((self.adapted.as_ref().expect("adapted just above"), &[]))
    }
}

/// ReBAL's model as particles: each row carries its (h, c).
pub struct RecurrentParticles(pub FastRecurrent);

impl ParticleModel for RecurrentParticles {
    fn state_dim(&self) -> usize {
        self.0.layout().state_dim
    }

    fn action_dim(&self) -> usize {
        self.0.layout().action_dim
    }

    fn members(&self) -> usize {
        1
    }

    fn latent_dim(&self) -> usize {
        self.0.latent_dim()
    }

    fn stochastic(&self) -> bool {
        false
    }

    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let ParticleBatch {
            states,
            latent,
            actions,
            rows_per_member,
            ..
        } = *batch;
        let (next, next_latent) = (&mut *out.next, &mut *out.next_latent);
        self.0
            .step(states, latent, actions, rows_per_member, next, next_latent)
    }
}

/// ReBAL at run time: the LSTM state after reading every (state, action) of the episode so far.
pub struct RebalEpisode {
    model: Arc<RecurrentParticles>,
    latent: Vec<f32>,
    scratch: (Vec<f32>, Vec<f32>),
}

impl RebalEpisode {
    pub fn new(model: Arc<RecurrentParticles>) -> Self {
        let latent = vec![0.0; model.latent_dim()];
        let scratch = (vec![0.0; model.state_dim()], vec![0.0; model.latent_dim()]);
        Self {
            model,
            latent,
            scratch,
        }
    }

    pub fn latent(&self) -> &[f32] {
        &self.latent
    }
}

impl EpisodeModel for RebalEpisode {
    fn reset(&mut self) {
        self.latent.iter_mut().for_each(|v| *v = 0.0);
    }

    fn observe(
        &mut self,
        state: &[f32],
        action: &[f32],
        _next_state: &[f32],
    ) -> Result<(), ModelError> {
        let (next, next_latent) = &mut self.scratch;
        self.model
            .0
            .step(state, &self.latent, action, 1, next, next_latent)?;
        if let Some(index) = next_latent.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::NotFinite {
                what: "recurrent state",
                index,
            });
        }
        std::mem::swap(&mut self.latent, next_latent);
        Ok(())
    }

    fn current(&mut self) -> Result<(&dyn ParticleModel, &[f32]), ModelError> {
        Ok((self.model.as_ref(), &self.latent))
    }
}
