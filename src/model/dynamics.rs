//! The trained dynamics model: network, normalisers, configuration and state layout, with a burn
//! reference prediction. Planning uses the faster [`FastEnsemble`](super::fast::FastEnsemble)
//! built from the same weights.

use burn::prelude::*;

use super::config::ModelConfig;
use super::ensemble::{tensor_values, EnsembleNet, NetShape};
use super::error::ModelError;
use super::layout::StateLayout;
use super::normalizer::Normalizer;

/// Burn's device for the model: the Flex pure-Rust CPU backend (measured fastest on this machine;
/// see BENCHMARKS.md).
pub fn cpu_device() -> Device {
    Device::flex()
}

#[derive(Debug, Clone)]
pub struct DynamicsModel {
    pub config: ModelConfig,
    pub layout: StateLayout,
    /// On the plain (non-autodiff) device.
    pub net: EnsembleNet,
    /// Over model inputs: kept state numbers, damage (if used), action.
    pub input_norm: Normalizer,
    /// Over the predicted change of the state.
    pub target_norm: Normalizer,
    /// Completed `fit` calls (also salts the next fit's random split and bootstrap).
    pub fits: u64,
}

/// A batch prediction: per member and row, the mean next state and the variance of its change.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// [B, N, S] mean next states (quaternion renormalised).
    pub mean_next: Vec<f32>,
    /// [B, N, S] predicted variance (real units); `None` for a deterministic model.
    pub variance: Option<Vec<f32>>,
}

impl DynamicsModel {
    /// A fresh, untrained model with identity normalisers.
    pub fn new(config: ModelConfig, layout: StateLayout) -> Result<Self, ModelError> {
        config.validate().map_err(ModelError::Config)?;
        layout.validate().map_err(ModelError::Config)?;
        let shape = Self::net_shape(&config, &layout);
        let net = EnsembleNet::init(
            &shape,
            config.max_logvar_init,
            config.min_logvar_init,
            config.seed,
            &cpu_device(),
        );
        Ok(Self {
            input_norm: Normalizer::identity(shape.input_dim),
            target_norm: Normalizer::identity(layout.state_dim),
            config,
            layout,
            net,
            fits: 0,
        })
    }

    pub fn net_shape(config: &ModelConfig, layout: &StateLayout) -> NetShape {
        NetShape {
            members: config.members(),
            input_dim: layout.input_dim(config.use_damage),
            hidden: config.hidden.clone(),
            output_dim: layout.state_dim,
            probabilistic: config.probabilistic(),
        }
    }

    pub fn members(&self) -> usize {
        self.net.members()
    }

    pub fn input_dim(&self) -> usize {
        self.net.input_dim()
    }

    /// Builds the model input rows for `rows` (state, context, action) triples laid out back to back.
    pub fn inputs(
        &self,
        states: &[f32],
        contexts: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Result<Vec<f32>, ModelError> {
        let l = &self.layout;
        l.check_rows(states, contexts, actions, rows, self.config.use_damage)?;
        let mut out = vec![0.0; rows * self.input_dim()];
        l.write_input_rows(
            &l.kept_inputs(),
            self.config.use_damage,
            states,
            contexts,
            actions,
            0,
            &mut out,
        );
        Ok(out)
    }

    /// Reference prediction through burn for `rows` rows per member, inputs laid out
    /// [B, rows, ...]. `contexts` is ignored when the model does not use the damage vector.
    pub fn predict(
        &self,
        states: &[f32],
        contexts: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Result<Prediction, ModelError> {
        let b = self.members();
        let s_dim = self.layout.state_dim;
        let mut inputs = self.inputs(states, contexts, actions, b * rows)?;
        if let Some(index) = inputs.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::NotFinite {
                what: "model input",
                index,
            });
        }
        let width = self.input_dim();
        for row in inputs.chunks_exact_mut(width) {
            for ((v, m), s) in row
                .iter_mut()
                .zip(&self.input_norm.mean)
                .zip(&self.input_norm.std)
            {
                *v = (*v - m) / s;
            }
        }
        let device = cpu_device();
        let x = Tensor::<3>::from_data(TensorData::new(inputs, [b, rows, width]), &device);
        let (mean, logvar) = self.net.forward(x);
        let (mean, _) = tensor_values(&mean);
        let mut mean_next = states.to_vec();
        for (r, next) in mean_next.chunks_exact_mut(s_dim).enumerate() {
            for j in 0..s_dim {
                next[j] += mean[r * s_dim + j] * self.target_norm.std[j] + self.target_norm.mean[j];
            }
            self.layout.renormalise(next);
        }
        let variance = logvar.map(|lv| {
            let (lv, _) = tensor_values(&lv);
            lv.iter()
                .enumerate()
                .map(|(i, v)| v.exp() * self.target_norm.std[i % s_dim].powi(2))
                .collect()
        });
        Ok(Prediction {
            mean_next,
            variance,
        })
    }
}
