//! The methods compared in the paper's experiments, each a pluggable [`Learner`]: how it builds
//! and trains its dynamics model, and what particle model it hands the planner.

use std::fmt;
use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::model::grbal::{self, GrbalAdapter, GrbalConfig};
use crate::model::rebal::{self, FastRecurrent, RebalConfig, RecurrentModel};
use crate::model::{
    checkpoint, fine_tune_with, fit, DynamicsModel, FastEnsemble, FineTuneOptions, ModelConfig,
    ModelError, ModelKind, ReplayBuffer, StateLayout,
};
use crate::plan::{
    DamageSource, EnsembleParticles, EpisodeModel, GrbalEpisode, RebalEpisode, RecurrentParticles,
    StaticModel,
};
use crate::sim::{Damage, DamageSets};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Probabilistic ensemble + damage vector + future-trajectory enhancement (the paper's method).
    Proposed,
    /// The proposed model, trained the same way (collecting robots are told their damage), but
    /// evaluated without the truth: the planner conditions the model on the damage estimator's
    /// vector (`identify`, from the episode's transitions alone, starting healthy). With the
    /// same seed it trains exactly `proposed`'s model, so the comparison isolates the estimate.
    ProposedEstimated,
    /// Ablation: one-step loss (M = 1).
    NoFuture,
    /// Ablation: the model does not see the damage vector.
    NoDamageInfo,
    /// Baseline: one deterministic MLP trained on one-step MSE (it sees the damage vector, so the
    /// comparison isolates the probabilistic ensemble and the future-trajectory loss).
    VanillaDm,
    /// Baseline: a deterministic MLP meta-trained with MAML, adapted by SGD on the episode's last
    /// K transitions before every plan (no damage vector).
    Grbal,
    /// Baseline: an LSTM dynamics model whose hidden state runs along the episode (no damage
    /// vector).
    Rebal,
    /// Reference: the proposed method with the unseen damages among its collecting robots'
    /// damages, so nothing it is evaluated on is unseen: the upper bound of generalisation.
    Oracle,
    /// Beyond the paper: the proposed method fitted on every transition and its left-right
    /// mirror image (`sim::mirror`: state, action and damage vector mirrored together). The
    /// training motors {1, 2, 4, 7} mirror onto the unseen {3, 0, 6, 5}, so this uses known
    /// morphology: its "unseen" single motors are seen in mirror, and it is reported apart.
    ProposedMirror,
}

impl Method {
    pub fn all() -> [Method; 9] {
        [
            Method::Proposed,
            Method::ProposedEstimated,
            Method::NoFuture,
            Method::NoDamageInfo,
            Method::VanillaDm,
            Method::Grbal,
            Method::Rebal,
            Method::Oracle,
            Method::ProposedMirror,
        ]
    }

    /// The methods `hobble experiment` compares when the config names none: every method but the
    /// oracle reference and the mirror variant, which a config asks for by name (neither is a
    /// test of generalisation to unseen damage).
    pub fn compared() -> Vec<Method> {
        Method::all()
            .into_iter()
            .filter(|m| !matches!(m, Method::Oracle | Method::ProposedMirror))
            .collect()
    }

    /// Whether this method fits its model on the data and their mirror images (as
    /// `run.mirror_augmentation` asks of any method).
    pub fn fits_mirror_images(self) -> bool {
        self == Method::ProposedMirror
    }

    /// Whether this method's learner can fine-tune with its normalisers kept
    /// (`run.fine_tune`): the ensemble methods; GrBAL and ReBAL train otherwise.
    pub fn fine_tunes(self) -> bool {
        !matches!(self, Method::Grbal | Method::Rebal)
    }

    /// The damages this method's collecting robots draw from: the training set, and for the
    /// oracle the unseen singles and pairs as well.
    pub fn collection_damages(self, sets: &DamageSets) -> Vec<Damage> {
        let mut damages = sets.train.clone();
        if self == Method::Oracle {
            damages.extend(sets.test_single.iter().cloned());
            damages.extend(sets.test_pair.iter().cloned());
        }
        damages
    }

    pub fn name(self) -> &'static str {
        match self {
            Method::Proposed => "proposed",
            Method::ProposedEstimated => "proposed-estimated",
            Method::NoFuture => "no-future",
            Method::NoDamageInfo => "no-damage-info",
            Method::VanillaDm => "vanilla-dm",
            Method::Grbal => "grbal",
            Method::Rebal => "rebal",
            Method::Oracle => "oracle",
            Method::ProposedMirror => "proposed-mirror",
        }
    }

    /// The model config this method trains, derived from the experiment's `[model]` section
    /// (ReBAL's LSTM is configured by `[rebal]` alone; this is then only its seed's carrier).
    pub fn model_config(self, base: &ModelConfig) -> ModelConfig {
        let mut config = base.clone();
        match self {
            Method::Proposed
            | Method::ProposedEstimated
            | Method::Oracle
            | Method::ProposedMirror => {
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
            Method::Grbal => config = GrbalConfig::model_config(&config),
            Method::Rebal => {
                config.kind = ModelKind::Vanilla;
                config.use_damage = false;
            }
        }
        config
    }

    /// Where the evaluation episodes' planner takes the damage vector from (collection always
    /// uses the truth, as the paper's training robots are told their damage).
    pub fn evaluation_damage_source(self) -> DamageSource {
        match self {
            Method::ProposedEstimated => DamageSource::Estimated,
            _ => DamageSource::True,
        }
    }

    /// A fresh learner for this method. `model` comes from [`Method::model_config`]; GrBAL and
    /// ReBAL take their own settings from `grbal` / `rebal`.
    pub fn learner(
        self,
        model: ModelConfig,
        grbal: &GrbalConfig,
        rebal: &RebalConfig,
        layout: StateLayout,
    ) -> Result<Box<dyn Learner>, ModelError> {
        Ok(match self {
            Method::Grbal => {
                grbal.validate().map_err(ModelError::Config)?;
                Box::new(GrbalLearner {
                    model: DynamicsModel::new(model, layout)?,
                    config: grbal.clone(),
                })
            }
            Method::Rebal => {
                let config = RebalConfig {
                    seed: model.seed,
                    ..rebal.clone()
                };
                Box::new(RebalLearner {
                    model: RecurrentModel::new(config, layout)?,
                })
            }
            Method::Proposed
            | Method::ProposedEstimated
            | Method::NoFuture
            | Method::NoDamageInfo
            | Method::VanillaDm
            | Method::Oracle
            | Method::ProposedMirror => Box::new(EnsembleLearner {
                model: DynamicsModel::new(model, layout)?,
            }),
        })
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
            .ok_or_else(|| {
                format!(
                    "unknown method `{s}` (known: {})",
                    Method::all().map(|m| m.name()).join(", ")
                )
            })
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
    /// Like `fit`, but keeps the model's normalisers and holds it as `options` say
    /// (`run.fine_tune`). Only the methods of [`Method::fine_tunes`] implement it.
    fn fine_tune(
        &mut self,
        _replay: &ReplayBuffer,
        _options: &FineTuneOptions,
    ) -> Result<FitSummary, ModelError> {
        Err(ModelError::Config(
            "this method's learner cannot fine-tune with kept normalisers".into(),
        ))
    }
    /// The model as the planner sees it over one episode, with the current weights.
    fn episode_model(&self) -> Box<dyn EpisodeModel>;
    fn save(&self, path: &Path) -> Result<(), ModelError>;
    fn load(&mut self, path: &Path) -> Result<(), ModelError>;
    /// The probabilistic ensemble with the current weights, for the damage estimator (None for
    /// models that are not one).
    fn ensemble(&self) -> Option<Arc<FastEnsemble>> {
        None
    }
}

/// `keys`: the model config's keys that differ, where known.
fn config_mismatch(path: &Path, keys: &[&str]) -> ModelError {
    let message = if keys.is_empty() {
        "its model config or state layout differs from this run's".into()
    } else {
        format!(
            "its model config differs from this run's in `{}`",
            keys.join("`, `")
        )
    };
    ModelError::Checkpoint {
        path: path.display().to_string(),
        message,
    }
}

/// The ensemble-based methods (proposed, ablations, Vanilla DM): `model::fit` + the fast path.
struct EnsembleLearner {
    model: DynamicsModel,
}

fn ensemble_fit_summary(report: crate::model::TrainReport) -> FitSummary {
    FitSummary {
        validation_nll: report.validation_nll,
        validation_mse: report.validation_mse,
        epochs: report.epochs_run,
        seconds: report.wall_seconds,
    }
}

impl Learner for EnsembleLearner {
    fn fit(&mut self, replay: &ReplayBuffer) -> Result<FitSummary, ModelError> {
        fit(&mut self.model, replay).map(ensemble_fit_summary)
    }

    fn fine_tune(
        &mut self,
        replay: &ReplayBuffer,
        options: &FineTuneOptions,
    ) -> Result<FitSummary, ModelError> {
        fine_tune_with(&mut self.model, replay, options).map(ensemble_fit_summary)
    }

    fn episode_model(&self) -> Box<dyn EpisodeModel> {
        Box::new(StaticModel(Arc::new(EnsembleParticles::new(
            FastEnsemble::from_model(&self.model),
        ))))
    }

    fn ensemble(&self) -> Option<Arc<FastEnsemble>> {
        Some(Arc::new(FastEnsemble::from_model(&self.model)))
    }

    fn save(&self, path: &Path) -> Result<(), ModelError> {
        checkpoint::save(&self.model, path)
    }

    fn load(&mut self, path: &Path) -> Result<(), ModelError> {
        self.model = load_matching(&self.model, path)?;
        Ok(())
    }
}

fn load_matching(current: &DynamicsModel, path: &Path) -> Result<DynamicsModel, ModelError> {
    let mut loaded = checkpoint::load(path)?;
    let differs = current.config.architecture_differences(&loaded.config);
    if !differs.is_empty() || loaded.layout != current.layout {
        return Err(config_mismatch(path, &differs));
    }
    // The checkpoint's weights, trained from here on with this run's settings (another M of the
    // future-trajectory loss, learning rate or epochs): none of those shapes the weights.
    loaded.config = current.config.clone();
    Ok(loaded)
}

/// GrBAL: MAML meta-training; at run time SGD on the episode's last K transitions.
struct GrbalLearner {
    model: DynamicsModel,
    config: GrbalConfig,
}

impl Learner for GrbalLearner {
    fn fit(&mut self, replay: &ReplayBuffer) -> Result<FitSummary, ModelError> {
        let report = grbal::meta_fit(&mut self.model, &self.config, replay)?;
        if let (Some(before), Some(adapted)) =
            (report.validation_mse_before, report.validation_mse_adapted)
        {
            tracing::info!(
                before,
                adapted,
                epochs = report.epochs_run,
                "GrBAL validation one-step MSE (normalised) before and after adapting on K steps"
            );
        }
        Ok(FitSummary {
            validation_nll: None,
            validation_mse: report.validation_mse_adapted,
            epochs: report.epochs_run,
            seconds: report.wall_seconds,
        })
    }

    fn episode_model(&self) -> Box<dyn EpisodeModel> {
        Box::new(GrbalEpisode::new(
            Arc::new(GrbalAdapter::new(&self.model, &self.config)),
            self.config.adaptation_window,
        ))
    }

    fn save(&self, path: &Path) -> Result<(), ModelError> {
        checkpoint::save(&self.model, path)
    }

    fn load(&mut self, path: &Path) -> Result<(), ModelError> {
        self.model = load_matching(&self.model, path)?;
        Ok(())
    }
}

/// ReBAL: truncated BPTT; at run time the LSTM state runs along the episode.
struct RebalLearner {
    model: RecurrentModel,
}

impl Learner for RebalLearner {
    fn fit(&mut self, replay: &ReplayBuffer) -> Result<FitSummary, ModelError> {
        let report = rebal::fit(&mut self.model, replay)?;
        Ok(FitSummary {
            validation_nll: None,
            validation_mse: report.validation_mse,
            epochs: report.epochs_run,
            seconds: report.wall_seconds,
        })
    }

    fn episode_model(&self) -> Box<dyn EpisodeModel> {
        Box::new(RebalEpisode::new(Arc::new(RecurrentParticles(
            FastRecurrent::from_model(&self.model),
        ))))
    }

    fn save(&self, path: &Path) -> Result<(), ModelError> {
        self.model.save(path)
    }

    fn load(&mut self, path: &Path) -> Result<(), ModelError> {
        let loaded = RecurrentModel::load(path)?;
        if loaded.config != self.model.config || loaded.layout != self.model.layout {
            return Err(config_mismatch(path, &[]));
        }
        self.model = loaded;
        Ok(())
    }
}
