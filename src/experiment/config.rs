//! The experiment config: one TOML file describes a training run (Algorithm 1) and the comparison
//! of methods over seeds. Unknown keys are errors; every section has documented defaults.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::method::Method;
use crate::model::grbal::GrbalConfig;
use crate::model::rebal::RebalConfig;
use crate::model::{FineTuneOptions, ModelConfig};
use crate::plan::{PlannerConfig, RewardSpec};
use crate::sim::{Damage, DamageSets, EnvConfig};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Algorithm 1 iterations (the paper: 20). Iteration 0 collects with random actions.
    pub iterations: usize,
    /// Robots collecting data per iteration, each with a damage drawn from the training set
    /// (the paper's parallel environments).
    pub robots: usize,
    /// Control steps per collection episode (the paper: 1000).
    pub path_length: u64,
    /// Control steps per evaluation episode.
    pub eval_path_length: u64,
    /// Evaluate every this many iterations (and always after the last).
    pub eval_every: usize,
    /// How many damages of each set to evaluate on (first ones in file order); 0 = all.
    pub eval_cases_per_split: usize,
    /// The last this-many iterations evaluate on every damage of every set, whatever
    /// `eval_cases_per_split` says (0 = off): cheap curves from a few cases, and final
    /// comparisons over all of them.
    pub eval_all_cases_last: usize,
    /// Seed of the run; `experiment` overrides it per seed.
    pub seed: u64,
    /// What collects iteration 0's data, before there is a model.
    pub exploration: Exploration,
    /// `noisy_trot`: the noise's standard deviation, action units.
    pub exploration_std: f64,
    /// Robots per iteration that collect with the exploration policy besides the `robots` that
    /// plan (iteration 0: all explore). Collection by the planner only sees where the planner
    /// goes; exploring robots keep showing the model the trot's neighbourhood under each damage,
    /// where the residual planner searches, at a fraction of a planned episode's cost.
    pub exploration_robots: usize,
    /// Robots per iteration that collect with the simulator itself as the planner's model
    /// (`plan::simulator`: perfect dynamics, a privileged teacher as in teacher-student
    /// locomotion training), on the training set's damaged cases in turn. They show the model
    /// the robot walking under a damage, which neither the planner's own episodes (falls,
    /// standing) nor the exploration around the trot do. Training only: no evaluation and no
    /// service plans with the simulator. About 6x slower than real time on 2 cores with the
    /// `walking` preset.
    pub teacher_robots: usize,
    /// A replay snapshot (e.g. `assets/replay/walking-46k.safetensors`) whose transitions the
    /// run starts with, before iteration 0's.
    pub initial_replay: Option<PathBuf>,
    /// A checkpoint to start from (fine-tuning); iteration 0's planning robots then plan with
    /// it instead of exploring. Its network must be this run's (`model` keys `kind`,
    /// `ensemble_size`, `hidden`, `use_damage`, `state`); the run's other `model` keys, e.g.
    /// `future_steps` or `learning_rate`, then train it.
    pub initial_checkpoint: Option<PathBuf>,
    /// Retrain as the model-server does (`model::fine_tune_with`): keep `initial_checkpoint`'s
    /// input and target normalisers instead of refitting them to each iteration's data, and
    /// optionally train only some weights (`trainable`) or pull them towards where they started
    /// (`anchor`). Absent (default): every iteration refits the normalisers (`model::fit`), which
    /// shifts every input the starting weights were trained on. Needs `initial_checkpoint` and
    /// an ensemble method. Example: `fine_tune = { trainable = "all", anchor = 0.0 }`.
    pub fine_tune: Option<FineTuneOptions>,
    /// Fit on every transition and its left-right mirror image (`sim::mirror`). The training
    /// set's motors mirror onto the unseen ones, so a model fitted this way has seen every single
    /// motor damaged: label its results as such.
    pub mirror_augmentation: bool,
    /// Which evaluations also keep MuJoCo's full state (qpos, qvel, damage) at every control
    /// step, as `<trajectory>.physics.csv` beside each trajectory (the format of `hobble
    /// evaluate --full-state`, so that `hobble render --physics` draws it): `last` (default,
    /// the final iteration's: Fig. 5's episodes), `all`, or `none`. About 40 numbers a step.
    pub full_state: FullState,
}

/// `run.full_state`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FullState {
    None,
    #[default]
    Last,
    All,
}

/// Iteration 0's data collection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Exploration {
    /// Uniform random actions (the paper's Algorithm 1).
    Random,
    /// The trot plus smooth noise (`sim::NoisyGait`, correlation 0.8): data around a gait that
    /// walks, for the walking recipe.
    NoisyTrot,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            iterations: 20,
            robots: 1,
            path_length: 1000,
            eval_path_length: 1000,
            eval_every: 1,
            eval_cases_per_split: 0,
            eval_all_cases_last: 0,
            seed: 0,
            exploration: Exploration::Random,
            exploration_std: 0.3,
            exploration_robots: 0,
            teacher_robots: 0,
            initial_replay: None,
            initial_checkpoint: None,
            fine_tune: None,
            mirror_augmentation: false,
            full_state: FullState::Last,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExperimentSection {
    /// Methods compared by `hobble experiment` (default: all but `oracle`).
    pub methods: Vec<Method>,
    /// Seeds per method (the paper: 3).
    pub seeds: Vec<u64>,
}

impl Default for ExperimentSection {
    fn default() -> Self {
        Self {
            methods: Method::compared(),
            seeds: vec![0, 1, 2],
        }
    }
}

/// Where damage cases come from: the path of a damage-set file (relative to the config file), or
/// inline `train` / `test_single` / `test_pair` lists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct DamageSource(toml::Value);

impl DamageSource {
    fn load(&self, base: &Path) -> Result<DamageSets, String> {
        match &self.0 {
            toml::Value::String(file) => {
                let file = PathBuf::from(file);
                let path = if file.is_absolute() {
                    file
                } else {
                    base.join(file)
                };
                DamageSets::load(&path).map_err(|e| format!("`damage`: {e}"))
            }
            toml::Value::Table(table) => {
                let text = toml::to_string(table).map_err(|e| e.to_string())?;
                DamageSets::from_toml(&text).map_err(|e| format!("`damage`: {e}"))
            }
            other => Err(format!(
                "`damage` must be a file name or a table, not {}",
                other.type_str()
            )),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// The method a plain `hobble train` runs.
    #[serde(default = "default_method")]
    pub method: Method,
    #[serde(default)]
    pub run: RunConfig,
    #[serde(default)]
    pub experiment: ExperimentSection,
    /// Model settings before the method adjusts them (see `Method::model_config`).
    #[serde(default)]
    pub model: ModelConfig,
    /// GrBAL's meta-learning settings (its MLP's shape comes from `[model]`).
    #[serde(default)]
    pub grbal: GrbalConfig,
    /// ReBAL's recurrent model and its training.
    #[serde(default)]
    pub rebal: RebalConfig,
    /// Planner preset name (`paper`, `realtime-cpu`) applied before the `[planner]` keys.
    #[serde(default)]
    pub planner_preset: Option<String>,
    #[serde(default)]
    pub planner: Option<toml::Table>,
    #[serde(default)]
    pub reward: RewardSpec,
    #[serde(default)]
    pub env: EnvConfig,
    pub damage: DamageSource,
}

fn default_method() -> Method {
    Method::Proposed
}

/// A config with everything resolved: damage sets loaded, planner preset applied.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResolvedConfig {
    pub method: Method,
    pub run: RunConfig,
    pub experiment: ExperimentSection,
    /// The `[model]` section as written; the method adjusts it (see [`ResolvedConfig::model_config`]).
    pub model: ModelConfig,
    pub grbal: GrbalConfig,
    pub rebal: RebalConfig,
    pub planner: PlannerConfig,
    pub reward: RewardSpec,
    pub env: EnvConfig,
    pub damage: DamageSets,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid config {path}: {message}")]
    Invalid { path: String, message: String },
}

impl ExperimentConfig {
    pub fn load(path: &Path) -> Result<ResolvedConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        let invalid = |message: String| ConfigError::Invalid {
            path: path.display().to_string(),
            message,
        };
        let config: ExperimentConfig = toml::from_str(&text).map_err(|e| invalid(e.to_string()))?;
        config
            .resolve(path.parent().unwrap_or(Path::new(".")))
            .map_err(invalid)
    }

    /// Loads damage sets, applies the planner preset and the method, and checks every section.
    pub fn resolve(&self, base: &Path) -> Result<ResolvedConfig, String> {
        let damage = self.damage.load(base)?;
        let planner =
            PlannerConfig::resolve(self.planner_preset.as_deref(), self.planner.as_ref())?;
        let resolved = ResolvedConfig {
            method: self.method,
            run: self.run.clone(),
            experiment: self.experiment.clone(),
            model: self.model.clone(),
            grbal: self.grbal.clone(),
            rebal: self.rebal.clone(),
            planner,
            reward: self.reward.clone(),
            env: self.env.clone(),
            damage,
        };
        resolved.validate()?;
        // The damage sets name motors by number: they must be the robot's.
        let robot = crate::sim::env::describe(&resolved.env).map_err(|e| format!("[env]: {e}"))?;
        resolved
            .damage
            .check_motors(robot.motor_count())
            .map_err(|e| format!("damage sets for {}: {e}", robot.source_name))?;
        Ok(resolved)
    }
}

impl ResolvedConfig {
    pub fn validate(&self) -> Result<(), String> {
        let r = &self.run;
        for (key, value) in [
            ("run.iterations", r.iterations),
            ("run.robots", r.robots),
            ("run.eval_every", r.eval_every),
        ] {
            if value == 0 {
                return Err(format!("`{key}` must be at least 1"));
            }
        }
        if !(r.exploration_std.is_finite() && r.exploration_std >= 0.0) {
            return Err("`run.exploration_std` must be finite and non-negative".into());
        }
        if r.path_length == 0 || r.eval_path_length == 0 {
            return Err("`run.path_length` and `run.eval_path_length` must be at least 1".into());
        }
        if let Some(fine_tune) = &r.fine_tune {
            fine_tune
                .validate()
                .map_err(|e| format!("`run.fine_tune`: {e}"))?;
            if r.initial_checkpoint.is_none() {
                return Err(
                    "`run.fine_tune` keeps the normalisers of `run.initial_checkpoint`, \
                     which is not set"
                        .into(),
                );
            }
            if !self.method.fine_tunes() {
                return Err(format!(
                    "`run.fine_tune` is built for the ensemble methods, not `{}`",
                    self.method
                ));
            }
        }
        if self.experiment.methods.is_empty() || self.experiment.seeds.is_empty() {
            return Err("`experiment.methods` and `experiment.seeds` must not be empty".into());
        }
        self.model.validate().map_err(|e| format!("`model`: {e}"))?;
        self.grbal.validate().map_err(|e| format!("`grbal`: {e}"))?;
        self.rebal.validate().map_err(|e| format!("`rebal`: {e}"))?;
        for method in std::iter::once(&self.method).chain(&self.experiment.methods) {
            let members = method.model_config(&self.model).members();
            self.planner
                .validate(members)
                .map_err(|e| format!("`planner` with method {method}: {e}"))?;
        }
        self.reward
            .validate()
            .map_err(|e| format!("`reward`: {e}"))?;
        Ok(())
    }

    /// The model config the run's method trains.
    pub fn model_config(&self) -> ModelConfig {
        let mut config = self.method.model_config(&self.model);
        config.seed = self.run.seed;
        config
    }

    /// The same config for another method and seed.
    pub fn for_run(&self, method: Method, seed: u64) -> ResolvedConfig {
        let mut config = self.clone();
        config.method = method;
        config.planner.seed = seed;
        config.run.seed = seed;
        config
    }

    /// Whether iteration `iteration` evaluates: every `eval_every`, the last, and the last
    /// `eval_all_cases_last`.
    pub fn evaluates(&self, iteration: usize) -> bool {
        let iterations = self.run.iterations;
        iteration + 1 == iterations
            || (iteration + 1).is_multiple_of(self.run.eval_every)
            || iteration + self.run.eval_all_cases_last >= iterations
    }

    /// The evaluation cases of iteration `iteration`: (split name, damage), training cases first;
    /// every case in the last `eval_all_cases_last` iterations.
    pub fn eval_cases_at(&self, iteration: usize) -> Vec<(&'static str, Damage)> {
        let all = iteration + self.run.eval_all_cases_last >= self.run.iterations;
        self.eval_cases_limited(if all {
            0
        } else {
            self.run.eval_cases_per_split
        })
    }

    /// The evaluation cases of the final iteration.
    pub fn final_eval_cases(&self) -> Vec<(&'static str, Damage)> {
        self.eval_cases_at(self.run.iterations.saturating_sub(1))
    }

    /// The first `per_split` cases of each set (0 = all), training cases first.
    fn eval_cases_limited(&self, per_split: usize) -> Vec<(&'static str, Damage)> {
        let take = |cases: &[Damage]| -> Vec<Damage> {
            let n = if per_split == 0 {
                cases.len()
            } else {
                per_split.min(cases.len())
            };
            cases[..n].to_vec()
        };
        let mut out = Vec::new();
        out.extend(take(&self.damage.train).into_iter().map(|d| ("train", d)));
        out.extend(
            take(&self.damage.test_single)
                .into_iter()
                .map(|d| ("test_single", d)),
        );
        out.extend(
            take(&self.damage.test_pair)
                .into_iter()
                .map(|d| ("test_pair", d)),
        );
        out
    }
}
