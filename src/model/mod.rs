//! The dynamics model: a probabilistic ensemble of Gaussian MLPs (PETS) predicting the change of
//! the state from (state, damage vector, action), trained with the paper's future-trajectory
//! enhancement; plus the Vanilla DM baseline. Pure math: no bus code, file I/O only for
//! checkpoints.
//!
//! - [`config`]: settings with the paper's defaults;
//! - [`layout`]: which state numbers feed the model and how a prediction becomes a state;
//! - [`replay`]: experience grouped in segments of constant episode and damage;
//! - [`ensemble`]: the burn network (batched [B, in, out] weights);
//! - [`train`]: the NLL / M-step loss, bootstrap, Adam, early stopping;
//! - [`backprop`]: that loss's gradients by hand over gemm, and Adam (the training path; burn's
//!   autodiff is its reference);
//! - [`dynamics`]: the trained artifact and its reference prediction;
//! - [`fast`]: the gemm-based inference path the planner uses;
//! - [`checkpoint`]: safetensors save / load;
//! - [`grbal`]: the GrBAL baseline (MAML meta-training, run-time SGD adaptation);
//! - [`rebal`]: the ReBAL baseline (LSTM dynamics, truncated BPTT, plain-array cell).

pub mod backprop;
pub mod checkpoint;
pub mod config;
pub mod dynamics;
pub mod ensemble;
pub mod error;
pub mod evaluate;
pub mod fast;
pub mod grbal;
pub mod layout;
pub mod normalizer;
pub mod rebal;
pub mod replay;
pub mod train;

pub use config::{ModelConfig, ModelKind};
pub use dynamics::{DynamicsModel, Prediction};
pub use error::ModelError;
pub use fast::FastEnsemble;
pub use layout::StateLayout;
pub use normalizer::Normalizer;
pub use replay::{ReplayBuffer, ReplayError, Segment};
pub use train::{fine_tune, fine_tune_with, fit, FineTuneOptions, TrainReport, Trainable};

#[cfg(test)]
mod adaptive_tests;
#[cfg(test)]
mod tests;
