//! The methods compared in the paper's experiments, each a pluggable [`Learner`]: how it builds
//! and trains its dynamics model, and what particle model it hands the planner.

use std::fmt;
use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::model::{checkpoint, fit, DynamicsModel, FastEnsemble, ModelConfig, ModelError, ModelKind, ReplayBuffer, StateLayout};
use crate::plan::{EnsembleParticles, ParticleModel};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Probabilistic ensemble + damage vector + future-trajectory enhancement (the paper's method).
    Proposed,
    /// Ablation: one-step loss (M = 1).
    NoFuture,
    /// Ablation: the model does not see the damage vector.
    NoDamageInfo,
    /// Baseline: one deterministic MLP trained on one-step MSE (it sees the damage vector, so the
    /// comparison isolates the probabilistic ensemble and the future-trajectory loss).
    VanillaDm,
}

impl Method {
    pub fn all() -> [Method; 4] {
        [Method::Proposed, Method::NoFuture, Method::NoDamageInfo, Method::VanillaDm]
    }

    pub fn name(self) -> &'static str {
        match self {
            Method::Proposed => "proposed",
            Method::NoFuture => "no-future",
            Method::NoDamageInfo => "no-damage-info",
            Method::VanillaDm => "vanilla-dm",
        }
    }

    /// The model config this method trains, derived from the experiment's `[model]` section.
    pub fn model_config(self, base: &ModelConfig) -> ModelConfig {
        let mut config = base.clone();
        match self {
            Method::Proposed => {
                config.kind = ModelKind::Pe;
                config.use_damage = true;
            }
            Method::NoFuture => {
                config.kind = ModelKind::Pe;
                config.use_damage = true;
                config.future_steps = 1;
            }
            Method::NoDamageInfo => {
                config.kind = ModelKind::Pe;
                config.use_damage = false;
            }
            Method::VanillaDm => {
                config.kind = ModelKind::Vanilla;
                config.use_damage = true;
                config.future_steps = 1;
            }
        }
        config
    }

    /// A fresh learner for this method.
    pub fn learner(self, config: ModelConfig, layout: StateLayout) -> Result<Box<dyn Learner>, ModelError> {
        Ok(Box::new(EnsembleLearner { model: DynamicsModel::new(config, layout)? }))
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::all()
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| format!("unknown method `{s}` (known: {})", Method::all().map(|m| m.name()).join(", ")))
    }
}

/// What one retraining did, for the metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitSummary {
    pub validation_nll: Option<f64>,
    pub validation_mse: Option<f64>,
    pub epochs: usize,
    pub seconds: f64,
}

/// A method's model side: trained on the replay set, consulted by the planner.
pub trait Learner: Send {
    fn fit(&mut self, replay: &ReplayBuffer) -> Result<FitSummary, ModelError>;
    /// The model as the planner sees it, with the current weights.
    fn particles(&self) -> Arc<dyn ParticleModel + Send>;
    fn save(&self, path: &Path) -> Result<(), ModelError>;
    fn load(&mut self, path: &Path) -> Result<(), ModelError>;
}

/// The ensemble-based methods (proposed, ablations, Vanilla DM): `model::fit` + the fast path.
struct EnsembleLearner {
    model: DynamicsModel,
}

impl Learner for EnsembleLearner {
    fn fit(&mut self, replay: &ReplayBuffer) -> Result<FitSummary, ModelError> {
        let report = fit(&mut self.model, replay)?;
        Ok(FitSummary {
            validation_nll: report.validation_nll,
            validation_mse: report.validation_mse,
            epochs: report.epochs_run,
            seconds: report.wall_seconds,
        })
    }

    fn particles(&self) -> Arc<dyn ParticleModel + Send> {
        Arc::new(EnsembleParticles::new(FastEnsemble::from_model(&self.model)))
    }

    fn save(&self, path: &Path) -> Result<(), ModelError> {
        checkpoint::save(&self.model, path)
    }

    fn load(&mut self, path: &Path) -> Result<(), ModelError> {
        let loaded = checkpoint::load(path)?;
        if loaded.config != self.model.config || loaded.layout != self.model.layout {
            return Err(ModelError::Checkpoint {
                path: path.display().to_string(),
                message: "its model config differs from this run's".into(),
            });
        }
        self.model = loaded;
        Ok(())
    }
}
