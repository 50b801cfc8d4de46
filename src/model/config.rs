//! Model settings. Defaults are the paper's / PETS's; every key is documented here and checked by
//! [`ModelConfig::validate`].

use serde::{Deserialize, Serialize};

/// Which dynamics model to train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// Probabilistic ensemble: B Gaussian MLPs on bootstrap resamples, Gaussian NLL (PETS, the paper).
    Pe,
    /// One deterministic MLP on one-step (or M-step) MSE: the paper's "Vanilla DM".
    Vanilla,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// `pe` (default) or `vanilla`.
    pub kind: ModelKind,
    /// Ensemble members B (forced to 1 for `vanilla`). Default 5.
    pub ensemble_size: usize,
    /// Hidden layer widths. Default [200, 200, 200, 200], swish (SiLU) after each.
    pub hidden: Vec<usize>,
    /// Feed the motors' damage vector to the model (the paper's contribution). Default true.
    pub use_damage: bool,
    /// The state the model sees and predicts: `paper` (default, 26 numbers) or
    /// `angular_velocity` (the paper's 26, then the torso's angular velocity: 29).
    pub state: crate::sim::StateSet,
    /// M of the future-trajectory loss (Eq. 2): windows of M steps rolled out on the model's own
    /// predicted means. 1 = the plain one-step model. Default 5.
    pub future_steps: usize,
    /// Adam learning rate. Default 1e-3.
    pub learning_rate: f64,
    /// Windows per member per gradient step. Default 256.
    pub batch_size: usize,
    /// L2 weight decay per layer (hidden layers then output), PETS's values by default:
    /// [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4]. Its length must be `hidden.len() + 1`.
    pub weight_decay: Vec<f64>,
    /// Share of the data held out for validation / early stopping. Default 0.1.
    pub validation_fraction: f64,
    /// Training epochs per `fit` call (the paper retrains 20 per iteration). Default 20.
    pub epochs: usize,
    /// Stop after this many epochs without a better validation loss; 0 disables. Default 5.
    pub patience: usize,
    /// Initial upper soft bound of the log-variance (learned). Default 0.5.
    pub max_logvar_init: f64,
    /// Initial lower soft bound of the log-variance (learned). Default -10.
    pub min_logvar_init: f64,
    /// Weight of the bound penalty 0.01 * (sum max_logvar - sum min_logvar). Default 0.01.
    pub logvar_bound_penalty: f64,
    /// Seed of initialisation, bootstrap and shuffling.
    pub seed: u64,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            kind: ModelKind::Pe,
            ensemble_size: 5,
            hidden: vec![200; 4],
            use_damage: true,
            state: crate::sim::StateSet::Paper,
            future_steps: 5,
            learning_rate: 1e-3,
            batch_size: 256,
            weight_decay: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            validation_fraction: 0.1,
            epochs: 20,
            patience: 5,
            max_logvar_init: 0.5,
            min_logvar_init: -10.0,
            logvar_bound_penalty: 0.01,
            seed: 0,
        }
    }
}

impl ModelConfig {
    /// Members actually trained: `ensemble_size`, or 1 for the vanilla model.
    pub fn members(&self) -> usize {
        match self.kind {
            ModelKind::Pe => self.ensemble_size,
            ModelKind::Vanilla => 1,
        }
    }

    pub fn probabilistic(&self) -> bool {
        self.kind == ModelKind::Pe
    }

    /// The keys a checkpoint's weights depend on where `other` differs: the network's shape and
    /// what it reads and predicts. The rest (the loss's M, the optimiser, batches, weight decay,
    /// validation, early stopping, where the log-variance bounds start, the seed) say only how
    /// the weights are trained, so a fine-tune from a checkpoint may change them.
    pub fn architecture_differences(&self, other: &ModelConfig) -> Vec<&'static str> {
        [
            ("kind", self.kind != other.kind),
            ("ensemble_size", self.members() != other.members()),
            ("hidden", self.hidden != other.hidden),
            ("use_damage", self.use_damage != other.use_damage),
            ("state", self.state != other.state),
        ]
        .into_iter()
        .filter_map(|(key, differs)| differs.then_some(key))
        .collect()
    }

    /// Checks every key; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("ensemble_size", self.ensemble_size),
            ("future_steps", self.future_steps),
            ("batch_size", self.batch_size),
            ("epochs", self.epochs),
        ];
        for (key, value) in positive {
            if value == 0 {
                return Err(format!("`{key}` must be at least 1"));
            }
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err("`hidden` must list at least one layer, each wider than 0".into());
        }
        if self.weight_decay.len() != self.hidden.len() + 1 {
            return Err(format!(
                "`weight_decay` has {} entries; it needs one per layer, hidden.len() + 1 = {}",
                self.weight_decay.len(),
                self.hidden.len() + 1
            ));
        }
        if self.weight_decay.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err("`weight_decay` entries must be finite and non-negative".into());
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err("`learning_rate` must be a positive number".into());
        }
        if !(self.validation_fraction >= 0.0 && self.validation_fraction < 1.0) {
            return Err("`validation_fraction` must be in [0, 1)".into());
        }
        if !(self.min_logvar_init.is_finite()
            && self.max_logvar_init.is_finite()
            && self.min_logvar_init < self.max_logvar_init)
        {
            return Err("`min_logvar_init` must be below `max_logvar_init`".into());
        }
        if !(self.logvar_bound_penalty.is_finite() && self.logvar_bound_penalty >= 0.0) {
            return Err("`logvar_bound_penalty` must be finite and non-negative".into());
        }
        Ok(())
    }
}
