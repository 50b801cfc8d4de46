//! Model-predictive control by the Cross-Entropy Method over action sequences, each candidate
//! scored by Monte-Carlo particles (the paper's Eq. 4: mean over particles of the summed reward).
//!
//! Particles are bound to ensemble members (TS-inf: particle p uses member p mod B for the whole
//! horizon; TS1 reshuffles the binding every step). All candidates x particles go through the
//! model together, one horizon step at a time. Candidates come from a normal truncated at 2 std
//! whose variance is capped by the distance to the action bounds (PETS); elites refit the mean and
//! variance with momentum; the first action of the final mean is executed and the mean, shifted
//! one step, warm-starts the next plan.
//!
//! Two additions to PETS, both off in the paper's preset:
//! - an **action prior**: candidates are residuals around a feed-forward sequence the caller
//!   supplies (the open-loop trot at the plan's phase: a trajectory generator, as the paper's
//!   refs [18, 19] use on real quadrupeds). The search then starts from a gait that walks instead
//!   of from the stand pose, and the model only has to tell which corrections help.
//! - **termination**: a particle whose predicted state the reward calls terminal (a fall) takes a
//!   penalty once and earns nothing afterwards, as mbrl-lib's termination functions do. A robot
//!   that is already down (tilted or low, short of the sim's reset) is charged only for falling
//!   again once up, so that the plan to get up still sees the whole horizon.
//! - a **modulated prior** (`prior = "modulated-trot"`): besides the per-step residuals, each
//!   candidate carries a gait modulation held over the whole horizon, a scale and an offset per
//!   joint (`action = prior * (1 + scale) + offset + residual`), as a policy modulating a
//!   trajectory generator does (PMTG, the paper's ref. [19]). A damaged robot needs a different
//!   gait, not a different twitch at each step: 16 numbers that persist are a far smaller search
//!   than 8 x H residuals, and the modulation is carried from plan to plan (smoothed), so the
//!   search for the gait goes on across replans while the damage vector stays the same. With the
//!   shipped model it walks worse than `walking`, healthy most of all: the carried modulation
//!   integrates the model's errors (results/walking-probes). An option, not the recipe.
//!
//! And **iCEM** (Pinneri et al. 2020, "Sample-efficient Cross-Entropy Method for Real-time
//! Planning"), four options, each off at its neutral value (`walking-icem` turns them on):
//! colored noise along the horizon (`noise_beta`, `plan::colored_noise`), a share of the elites
//! carried into the next iteration and, shifted, into the next plan (`keep_elites`), fewer
//! candidates in later iterations (`population_decay`), and the best candidate seen executed
//! instead of the final mean (`execute_best`, with the mean itself a candidate of the last
//! iteration). Two differences from the paper's algorithm, both to keep the model rows of a plan
//! what `rows_per_plan` says: carried elites and the mean take candidate slots instead of being
//! added to them, and a shifted elite's new last step is the prior (residual 0), as the shifted
//! mean's is, not a fresh sample.

use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::colored_noise::ColoredNoise;
use super::particles::{Noise, ParticleBatch, ParticleModel, ParticleStep};
use super::reward::Reward;
use crate::model::ModelError;

/// What the sampled action sequences are relative to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionPrior {
    /// Candidates are the joint targets themselves (PETS, the paper).
    #[default]
    None,
    /// Candidates are residuals added to the open-loop trot (`sim::Gait` defaults) at each
    /// planned step's phase; the executed action is their sum, clamped to [-1, 1].
    Trot,
    /// As `Trot`, with a per-joint scale and offset of the trot held over the horizon and searched
    /// with the residuals: `clamp(trot * (1 + scale) + offset + residual, -1, 1)`.
    ModulatedTrot,
}

impl ActionPrior {
    /// Whether candidates are residuals around the trot.
    pub fn is_trot(self) -> bool {
        matches!(self, Self::Trot | Self::ModulatedTrot)
    }
}

/// Past this exponent colored noise over a horizon is a constant offset and a slope; iCEM's
/// largest is 3.5.
const MAX_NOISE_BETA: f64 = 6.0;

/// Bounds of a gait modulation's scale (times the prior) and offset (action units).
const GAIT_SCALE_BOUND: f32 = 1.0;
const GAIT_OFFSET_BOUND: f32 = 0.5;

/// A particle's standing in a rollout (see `plan`): still upright, fallen (charged once, earns
/// nothing after), or down from the start (not yet up, not charged).
const ALIVE: f32 = 1.0;
const FALLEN: f32 = 0.0;
const DOWN: f32 = 2.0;

/// How particles are bound to ensemble members.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Propagation {
    /// Each particle keeps its member for the whole horizon (the paper's choice).
    TsInf,
    /// Members are reshuffled among a candidate's particles every step.
    Ts1,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// Steps planned ahead (H).
    pub horizon: usize,
    /// Action sequences sampled per iteration (N).
    pub candidates: usize,
    /// Particles per candidate (P); a multiple of the ensemble size.
    pub particles: usize,
    /// CEM iterations per plan (I).
    pub iterations: usize,
    /// Share of candidates kept as elites.
    pub elite_fraction: f64,
    /// Momentum: new = alpha * old + (1 - alpha) * elite statistic.
    pub alpha: f64,
    /// Standard deviation of the first iteration's sampling distribution.
    pub initial_std: f64,
    /// Stop iterating once every std falls below this.
    pub min_std: f64,
    pub propagation: Propagation,
    /// Sample each member's predicted Gaussian (true, PETS) or propagate means only.
    pub sample_noise: bool,
    /// With `sample_noise`: each sample deviates from the member's mean by this times the
    /// predicted standard deviation, in [0, 1]. 1 is PETS (the paper); 0 is the same as
    /// `sample_noise = false`. Between them the particles still spread, so a fall that one noisy
    /// rollout predicts still lowers the score, but less of the return is noise the elites chase.
    pub noise_scale: f64,
    /// Start each plan from the previous plan's mean shifted by one step.
    pub warm_start: bool,
    /// Plan joint targets (`none`) or residuals around the trot (`trot`).
    pub prior: ActionPrior,
    /// Subtracted from a candidate's score: this times the sum of its squared residuals over the
    /// horizon (the sampled values themselves: residuals with a prior, actions without). Keeps
    /// the plan at the prior unless the model predicts a clear gain, so that the search does not
    /// chase the model's errors. A gait modulation's values count `horizon` times (they act at
    /// every step).
    pub residual_cost: f64,
    /// `modulated-trot`: standard deviation of each plan's first sampling of the gait modulation.
    pub gait_std: f64,
    /// `modulated-trot`: the modulation carried to the next plan is `gait_momentum * carried +
    /// (1 - gait_momentum) * this plan's`; it is what the robot executes. Averages the elites'
    /// sampling noise over ~1 / (1 - gait_momentum) plans.
    pub gait_momentum: f64,
    /// A candidate's score is the mean return of its worst `score_quantile` share of particles
    /// (a CVaR); 1 is the paper's Eq. 4, the mean over all particles. Below 1 the planner is
    /// risk-averse: with 5 members and 0.2, a candidate on which one member predicts a fall
    /// scores as that fall, so the search stays where the members agree the robot stands.
    pub score_quantile: f64,
    /// iCEM: the exponent of the residuals' noise spectrum along the horizon, power ~ 1 / f^beta
    /// (`plan::colored_noise`): 0 samples every step independently (PETS, the paper); 1 is pink
    /// noise, 2 red (the slow components carry most of the variance). A gait modulation's values
    /// have no time axis and stay white.
    pub noise_beta: f64,
    /// iCEM: this share of each iteration's elites is carried into the next iteration's
    /// candidates (evaluated again, with new noise), and the last iteration's, shifted a step,
    /// into the next plan's first. 0: none (CEM).
    pub keep_elites: f64,
    /// iCEM: iteration i samples `max(candidates / population_decay^i, 2 x elites)` candidates,
    /// the elite count being that of `candidates`. 1: `candidates` every iteration (CEM).
    pub population_decay: f64,
    /// iCEM: the plan executes the best-scored candidate seen in any iteration, and the final
    /// iteration evaluates the mean as one of its candidates; false: it executes the final mean
    /// (CEM). The next plan starts from the shifted mean either way.
    pub execute_best: bool,
    /// Damages (each a set of motor indices) under which the model is consulted through the
    /// robot's left-right mirror (`plan::mirror_frame`): while exactly the motors of one set are
    /// dead, the model predicts the mirror image, where each dead motor is its mirror partner.
    /// For a model that knows a damage's mirror image better than the damage itself
    /// (results/walking-mirror-frame); needs a robot with a mirror, a feed-forward model and the
    /// sim's damage (`damage_source = "true"`). Empty (the default, the paper): never.
    pub mirror_when_dead: Vec<Vec<usize>>,
    pub seed: u64,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl PlannerConfig {
    /// The paper's Table I: 200 candidates, 20 particles, horizon 30, 5 iterations.
    pub fn paper() -> Self {
        Self {
            horizon: 30,
            candidates: 200,
            particles: 20,
            iterations: 5,
            elite_fraction: 0.2,
            alpha: 0.1,
            initial_std: 0.5,
            min_std: 0.01,
            propagation: Propagation::TsInf,
            sample_noise: true,
            noise_scale: 1.0,
            warm_start: true,
            prior: ActionPrior::None,
            residual_cost: 0.0,
            gait_std: 0.2,
            gait_momentum: 0.8,
            score_quantile: 1.0,
            noise_beta: 0.0,
            keep_elites: 0.0,
            population_decay: 1.0,
            execute_best: false,
            mirror_when_dead: Vec::new(),
            seed: 0,
        }
    }

    /// Sized so that one replan fits in a 0.04 s control period on this repository's 2-core
    /// reference machine with the paper's 5 x 4x200 ensemble (see BENCHMARKS.md for the numbers).
    pub fn realtime_cpu() -> Self {
        Self {
            horizon: 10,
            candidates: 100,
            particles: 5,
            iterations: 2,
            ..Self::paper()
        }
    }

    /// The services' walking recipe: `walking-sampled` with each particle sampled at half its
    /// member's predicted standard deviation. With the walking reward's 0.8 m/s speed target
    /// (`Objective::walking`), 14 of the 16 single dead or locked motors walk farther on each of
    /// 5 seeds than `walking-sampled` with the speed maximised, the dead knees 0.27-0.35 m/s
    /// against 0.19-0.21; the locked fl_knee falls twice in 5 minutes
    /// (results/walking-shipped-speed). At this noise with the speed maximised a locked fr_knee
    /// fell 1-4 times a minute (results/walking-noise-scale).
    pub fn walking() -> Self {
        Self {
            noise_scale: 0.5,
            ..Self::walking_sampled()
        }
    }

    /// The walking recipe shipped until 2026-12-24: residuals around the trot, a 0.6 s horizon,
    /// sized like `realtime-cpu` to plan inside the 40 ms control period on 2 cores
    /// (BENCHMARKS.md), each particle sampled from its member's full predicted Gaussian (PETS).
    pub fn walking_sampled() -> Self {
        Self {
            horizon: 15,
            candidates: 100,
            particles: 5,
            iterations: 2,
            initial_std: 0.15,
            prior: ActionPrior::Trot,
            ..Self::paper()
        }
    }

    /// `walking-sampled` with the trot's per-joint scale and offset searched too
    /// (`modulated-trot`), at the same model budget.
    pub fn walking_modulated() -> Self {
        Self {
            prior: ActionPrior::ModulatedTrot,
            ..Self::walking_sampled()
        }
    }

    /// `walking-sampled` planned by iCEM at the same model rows per plan (15,000): 82, 66 and 52
    /// candidates in three iterations instead of 100 in two, red noise (beta 2) along the
    /// horizon, 30% of the elites kept, the best candidate executed. The paper's decay (1.25) and
    /// kept share (0.3); its beta ranges 2-3.5 over its tasks.
    pub fn walking_icem() -> Self {
        Self {
            candidates: 82,
            iterations: 3,
            noise_beta: 2.0,
            keep_elites: 0.3,
            population_decay: 1.25,
            execute_best: true,
            ..Self::walking_sampled()
        }
    }

    pub const PRESETS: [&'static str; 6] = [
        "paper",
        "realtime-cpu",
        "walking",
        "walking-sampled",
        "walking-modulated",
        "walking-icem",
    ];

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "realtime-cpu" => Some(Self::realtime_cpu()),
            "walking" => Some(Self::walking()),
            "walking-sampled" => Some(Self::walking_sampled()),
            "walking-modulated" => Some(Self::walking_modulated()),
            "walking-icem" => Some(Self::walking_icem()),
            _ => None,
        }
    }

    /// A preset (default `paper`) with some of its keys replaced; the keys are checked.
    pub fn resolve(preset: Option<&str>, overrides: Option<&toml::Table>) -> Result<Self, String> {
        let mut planner = match preset {
            None => Self::paper(),
            Some(name) => Self::preset(name).ok_or_else(|| {
                format!(
                    "`planner_preset`: unknown preset `{name}` ({})",
                    Self::PRESETS.join(", ")
                )
            })?,
        };
        if let Some(overrides) = overrides {
            let mut table = toml::Table::try_from(&planner).map_err(|e| e.to_string())?;
            for (key, value) in overrides {
                table.insert(key.clone(), value.clone());
            }
            planner = table
                .try_into()
                .map_err(|e: toml::de::Error| format!("`planner`: {}", e.message()))?;
        }
        Ok(planner)
    }

    pub fn elites(&self) -> usize {
        ((self.candidates as f64 * self.elite_fraction).round() as usize).clamp(1, self.candidates)
    }

    /// Candidates sampled in iteration `iteration` (from 0): `candidates` shrunk by
    /// `population_decay` per iteration, never below twice the elites (nor above `candidates`).
    pub fn candidates_at(&self, iteration: usize) -> usize {
        let floor = (2 * self.elites()).min(self.candidates);
        let decayed = self.candidates as f64 / self.population_decay.powi(iteration as i32);
        (decayed.round() as usize).clamp(floor, self.candidates)
    }

    /// Whether rollouts sample the members' Gaussians at all.
    pub fn samples_noise(&self) -> bool {
        self.sample_noise && self.noise_scale > 0.0
    }

    /// Model rows (one member, one particle, one step) per plan at the full iteration budget.
    pub fn rows_per_plan(&self) -> usize {
        (0..self.iterations)
            .map(|i| self.candidates_at(i))
            .sum::<usize>()
            * self.particles
            * self.horizon
    }

    /// Checks the config against an ensemble of `members`; the error names the key.
    pub fn validate(&self, members: usize) -> Result<(), String> {
        for (key, value) in [
            ("horizon", self.horizon),
            ("candidates", self.candidates),
            ("particles", self.particles),
            ("iterations", self.iterations),
        ] {
            if value == 0 {
                return Err(format!("`{key}` must be at least 1"));
            }
        }
        if members == 0 || !self.particles.is_multiple_of(members) {
            return Err(format!(
                "`particles` ({}) must be a multiple of the ensemble size ({members})",
                self.particles
            ));
        }
        if !(self.elite_fraction > 0.0 && self.elite_fraction <= 1.0) {
            return Err("`elite_fraction` must be in (0, 1]".into());
        }
        if !(0.0..1.0).contains(&self.alpha) {
            return Err("`alpha` must be in [0, 1)".into());
        }
        if !(self.initial_std.is_finite()
            && self.initial_std > 0.0
            && self.min_std.is_finite()
            && self.min_std >= 0.0)
        {
            return Err("`initial_std` must be positive and `min_std` non-negative".into());
        }
        if !(self.residual_cost.is_finite() && self.residual_cost >= 0.0) {
            return Err("`residual_cost` must be finite and non-negative".into());
        }
        if !(self.score_quantile > 0.0 && self.score_quantile <= 1.0) {
            return Err("`score_quantile` must be in (0, 1]".into());
        }
        if !(self.gait_std.is_finite() && self.gait_std > 0.0) {
            return Err("`gait_std` must be positive".into());
        }
        if !(0.0..1.0).contains(&self.gait_momentum) {
            return Err("`gait_momentum` must be in [0, 1)".into());
        }
        if !(0.0..=MAX_NOISE_BETA).contains(&self.noise_beta) {
            return Err(format!("`noise_beta` must be in [0, {MAX_NOISE_BETA}]"));
        }
        if !(0.0..=1.0).contains(&self.noise_scale) {
            return Err("`noise_scale` must be in [0, 1]".into());
        }
        if !(0.0..=1.0).contains(&self.keep_elites) {
            return Err("`keep_elites` must be in [0, 1]".into());
        }
        if !(self.population_decay.is_finite() && self.population_decay >= 1.0) {
            return Err("`population_decay` must be finite and at least 1".into());
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("invalid planner config: {0}")]
    Config(String),
    #[error("state has {got} values, the model expects {expected}")]
    StateDimension { got: usize, expected: usize },
    #[error("the model sees the `{0}` state, which the observation does not carry")]
    StateUnavailable(crate::sim::StateSet),
    #[error("state contains a non-finite value at index {0}")]
    StateNotFinite(usize),
    #[error("action prior has {got} values, expected {expected} (horizon x action size) or none")]
    PriorLength { got: usize, expected: usize },
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// The outcome of one plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The action to execute now: the first step of the final mean.
    pub action: Vec<f32>,
    /// The whole final mean sequence, [H, A].
    pub sequence: Vec<f32>,
    pub iterations: usize,
    /// Mean score of the elites after each iteration.
    pub elite_scores: Vec<f32>,
    /// Best candidate score seen.
    pub best_score: f32,
    /// Candidates whose score was NaN or infinite (treated as -infinity).
    pub invalid_scores: usize,
    /// Model rows evaluated.
    pub model_rows: usize,
    pub seconds: f64,
    /// `modulated-trot`: the executed gait modulation, per joint scales then offsets (empty
    /// otherwise).
    pub gait_modulation: Vec<f32>,
}

pub struct CemPlanner {
    config: PlannerConfig,
    action_dim: usize,
    mean: Vec<f32>,
    /// `modulated-trot`: the carried gait modulation, [scales (A), offsets (A)].
    gait: Vec<f32>,
    /// iCEM (`keep_elites`): the previous plan's kept elites, shifted, [k, gait + H x A].
    kept: Vec<f32>,
    rng: ChaCha8Rng,
}

impl CemPlanner {
    pub fn new(
        config: PlannerConfig,
        action_dim: usize,
        members: usize,
    ) -> Result<Self, PlanError> {
        config.validate(members).map_err(PlanError::Config)?;
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        let gait = vec![
            0.0;
            if config.prior == ActionPrior::ModulatedTrot {
                2 * action_dim
            } else {
                0
            }
        ];
        Ok(Self {
            mean: vec![0.0; config.horizon * action_dim],
            gait,
            kept: Vec::new(),
            config,
            action_dim,
            rng,
        })
    }

    pub fn config(&self) -> &PlannerConfig {
        &self.config
    }

    /// Forgets the warm start (e.g. at the start of an episode). The carried gait modulation is
    /// kept: it answers the robot's condition, which a reset does not repair; see
    /// [`Self::forget_gait`].
    pub fn reset(&mut self) {
        self.mean.iter_mut().for_each(|m| *m = 0.0);
        self.kept.clear();
    }

    /// Back to the unmodulated prior (e.g. when the damage vector changes); kept elites, found
    /// for the old condition, are dropped too.
    pub fn forget_gait(&mut self) {
        self.gait.iter_mut().for_each(|g| *g = 0.0);
        self.kept.clear();
    }

    /// The elites carried into the next plan (`keep_elites`), shifted, back to back.
    #[cfg(test)]
    pub(crate) fn kept_elites(&self) -> &[f32] {
        &self.kept
    }

    /// The carried gait modulation (`modulated-trot`), scales then offsets; empty otherwise.
    pub fn gait_modulation(&self) -> &[f32] {
        &self.gait
    }

    /// Shifts the warm start by `steps` control steps beyond the one `plan` already shifts: for a
    /// plan that starts later than one step after the previous one (asynchronous planning).
    pub fn advance_warm_start(&mut self, steps: usize) {
        shift_residuals(&mut self.mean, steps * self.action_dim);
        let (g, dim) = (self.gait.len(), self.gait.len() + self.mean.len());
        for candidate in self.kept.chunks_exact_mut(dim) {
            shift_residuals(&mut candidate[g..], steps * self.action_dim);
        }
    }

    /// Plans from `state` with the damage vector `context`, for a feed-forward model.
    pub fn plan(
        &mut self,
        model: &dyn ParticleModel,
        reward: &dyn Reward,
        state: &[f32],
        context: &[f32],
    ) -> Result<Plan, PlanError> {
        self.plan_from(model, reward, state, &[], context)
    }

    /// Plans from `state` with the damage vector `context`; every particle starts from the
    /// recurrent state `latent` (length `model.latent_dim()`, empty for a feed-forward model).
    pub fn plan_from(
        &mut self,
        model: &dyn ParticleModel,
        reward: &dyn Reward,
        state: &[f32],
        latent: &[f32],
        context: &[f32],
    ) -> Result<Plan, PlanError> {
        self.plan_around(model, reward, state, latent, context, &[])
    }

    /// As [`Self::plan_from`], with candidates taken as residuals around `prior` ([H, A], the
    /// feed-forward actions of the planned steps; empty: no prior). The mean, the warm start and
    /// the sampling distribution live in residual space; the actions the model sees, and those the
    /// plan returns, are `clamp(prior + residual, -1, 1)`.
    #[allow(clippy::too_many_arguments)]
    pub fn plan_around(
        &mut self,
        model: &dyn ParticleModel,
        reward: &dyn Reward,
        state: &[f32],
        latent: &[f32],
        context: &[f32],
        prior: &[f32],
    ) -> Result<Plan, PlanError> {
        let began = Instant::now();
        let cfg = self.config.clone();
        cfg.validate(model.members()).map_err(PlanError::Config)?;
        let (s_dim, a_dim, l_dim) = (model.state_dim(), self.action_dim, model.latent_dim());
        check_state(state, s_dim)?;
        if latent.len() != l_dim {
            return Err(PlanError::Model(ModelError::Dimension {
                what: "recurrent state",
                got: latent.len(),
                expected: l_dim,
            }));
        }
        if !prior.is_empty() && prior.len() != cfg.horizon * self.action_dim {
            return Err(PlanError::PriorLength {
                got: prior.len(),
                expected: cfg.horizon * self.action_dim,
            });
        }
        if !cfg.warm_start {
            self.reset();
        }
        let (n, h, b) = (cfg.candidates, cfg.horizon, model.members());
        // Residual j may range over [-1 - prior_j, 1 - prior_j]: the executed action's bounds.
        let prior_at = |j: usize| prior.get(j).copied().unwrap_or(0.0);
        // Without noise, TS-inf particles bound to one member follow the same path: one of them
        // stands for all (the score, a mean over particles, is unchanged).
        let identical =
            cfg.propagation == Propagation::TsInf && !(cfg.samples_noise() && model.stochastic());
        let p = if identical { b } else { cfg.particles };
        let rows = n * p;
        let seq_len = h * a_dim;
        // A candidate is [gait modulation (g values, modulated-trot only) | residuals (H x A)].
        let g = self.gait.len();
        let dim = g + seq_len;
        let mut mean = [self.gait.as_slice(), self.mean.as_slice()].concat();
        let mut var: Vec<f32> = (0..dim)
            .map(|j| if j < g { cfg.gait_std } else { cfg.initial_std })
            .map(|sd| (sd * sd) as f32)
            .collect();
        let bounds = |j: usize| match j {
            j if j < a_dim && j < g => (-GAIT_SCALE_BOUND, GAIT_SCALE_BOUND),
            j if j < g => (-GAIT_OFFSET_BOUND, GAIT_OFFSET_BOUND),
            j => (-1.0 - prior_at(j - g), 1.0 - prior_at(j - g)),
        };
        let elites = cfg.elites();
        // iCEM's options (all neutral in CEM): colored noise, kept elites, the best executed.
        let colored = (cfg.noise_beta > 0.0).then(|| ColoredNoise::new(h, cfg.noise_beta));
        let keep = ((cfg.keep_elites * elites as f64).round() as usize).min(elites);
        // The candidates carried into the coming iteration: the previous plan's kept elites,
        // shifted (already, at its end), then each iteration's best `keep`.
        let mut carried: Vec<f32> = std::mem::take(&mut self.kept);
        if !carried.len().is_multiple_of(dim) {
            carried.clear();
        }
        carried.truncate(keep * dim);
        let mut best: Vec<f32> = Vec::new();

        let mut candidates = vec![0.0f32; n * dim];
        let mut scores = vec![0.0f32; n];
        let mut returns = vec![0.0f32; rows];
        let mut states = vec![0.0f32; rows * s_dim];
        let mut next = vec![0.0f32; rows * s_dim];
        let mut latents = vec![0.0f32; rows * l_dim];
        let mut next_latents = vec![0.0f32; rows * l_dim];
        let mut actions = vec![0.0f32; rows * a_dim];
        let mut rewards = vec![0.0f32; rows];
        // Per particle: ALIVE, FALLEN (charged, earns nothing more) or DOWN (f32 so that TS1 can
        // move it with the states). A robot already in the fall region, tilted or low but short
        // of the sim's reset (a watchdog stop at speed, a dead knee), starts every particle DOWN:
        // one is charged only for falling again after it has got up. Charged for staying down,
        // every particle would end at its first step with the same penalty, and the plan would
        // look one step ahead exactly when the robot most needs the horizon.
        let start = if reward.terminal(state) { DOWN } else { ALIVE };
        let mut alive = vec![start; rows];
        let mut next_alive = vec![start; rows];
        let penalty = reward.termination_penalty();
        // Row r holds a particle of candidate `candidate_of[r]`: member-major, then candidate,
        // then slot (filled per iteration: the candidate count may shrink).
        let slots = p / b;
        let mut candidate_of: Vec<usize> = Vec::with_capacity(rows);
        let mut plan = Plan {
            action: Vec::new(),
            sequence: Vec::new(),
            iterations: 0,
            elite_scores: Vec::new(),
            best_score: f32::NEG_INFINITY,
            invalid_scores: 0,
            model_rows: 0,
            seconds: 0.0,
            gait_modulation: Vec::new(),
        };
        let worst_particles = ((cfg.score_quantile * p as f64).ceil() as usize).clamp(1, p);
        let mut by_candidate = vec![0.0f32; if worst_particles < p { n * p } else { 0 }];
        let mut filled = vec![0usize; if worst_particles < p { n } else { 0 }];
        let mut order: Vec<usize> = (0..n).collect();
        let mut permutation: Vec<usize> = (0..p).collect();
        // TS1: each candidate's permutation of its particle slots for the next step, back to back.
        let mut draws: Vec<usize> = Vec::with_capacity(if cfg.propagation == Propagation::Ts1 {
            n * p
        } else {
            0
        });

        for iteration in 0..cfg.iterations {
            // This iteration's candidates (all of them in CEM), rows and layout.
            let n = cfg.candidates_at(iteration);
            let (rows, per_member) = (n * p, n * slots);
            if candidate_of.len() != rows {
                candidate_of.clear();
                candidate_of.extend((0..rows).map(|r| (r % per_member) / slots));
            }
            // Carried elites first, then (iCEM's last iteration) the mean, then samples.
            let mut fixed = carried.len() / dim;
            candidates[..carried.len()].copy_from_slice(&carried);
            if cfg.execute_best && iteration + 1 == cfg.iterations && fixed < n {
                candidates[fixed * dim..(fixed + 1) * dim].copy_from_slice(&mean);
                fixed += 1;
            }
            // Sample candidates from the truncated normal, variance capped by the bounds (with
            // colored noise: the residuals' noise along the horizon, clamped to the bounds).
            for (j, (m, v)) in mean.iter().zip(&var).enumerate() {
                if colored.is_some() && j >= g {
                    continue;
                }
                let (low, high) = bounds(j);
                let sd = capped_sd(*m, *v, low, high);
                for c in fixed..n {
                    let z = loop {
                        let z: f32 = StandardNormal.sample(&mut self.rng);
                        if z.abs() <= 2.0 {
                            break z;
                        }
                    };
                    candidates[c * dim + j] = (m + sd * z).clamp(low, high);
                }
            }
            if let Some(noise) = &colored {
                for c in fixed..n {
                    let residuals = &mut candidates[c * dim + g..(c + 1) * dim];
                    for joint in 0..a_dim {
                        noise.sample_into(&mut self.rng, &mut residuals[joint..], a_dim);
                    }
                    for (k, z) in residuals.iter_mut().enumerate() {
                        let j = g + k;
                        let (low, high) = bounds(j);
                        let sd = capped_sd(mean[j], var[j], low, high);
                        *z = (mean[j] + sd * *z).clamp(low, high);
                    }
                }
            }

            // Roll every candidate's particles through the model.
            for row in states[..rows * s_dim].chunks_exact_mut(s_dim) {
                row.copy_from_slice(state);
            }
            if l_dim > 0 {
                for row in latents[..rows * l_dim].chunks_exact_mut(l_dim) {
                    row.copy_from_slice(latent);
                }
            }
            returns.iter_mut().for_each(|r| *r = 0.0);
            alive.iter_mut().for_each(|a| *a = start);
            for t in 0..h {
                let step_prior = prior.get(t * a_dim..(t + 1) * a_dim);
                for (r, a) in actions[..rows * a_dim].chunks_exact_mut(a_dim).enumerate() {
                    let candidate = &candidates[candidate_of[r] * dim..(candidate_of[r] + 1) * dim];
                    let (gait, residuals) = candidate.split_at(g);
                    compose(step_prior, gait, &residuals[t * a_dim..(t + 1) * a_dim], a);
                }
                let noise = cfg.samples_noise().then(|| Noise {
                    seed: self.rng.gen::<u64>(),
                    scale: cfg.noise_scale as f32,
                });
                let batch = ParticleBatch {
                    context,
                    states: &states[..rows * s_dim],
                    latent: &latents[..rows * l_dim],
                    actions: &actions[..rows * a_dim],
                    rows_per_member: per_member,
                    noise,
                };
                model.propagate(
                    &batch,
                    &mut ParticleStep {
                        next: &mut next[..rows * s_dim],
                        next_latent: &mut next_latents[..rows * l_dim],
                    },
                )?;
                rewards.iter_mut().for_each(|r| *r = 0.0);
                reward.accumulate(
                    &states[..rows * s_dim],
                    &actions[..rows * a_dim],
                    &next[..rows * s_dim],
                    &mut rewards[..rows],
                );
                settle(
                    &mut returns[..rows],
                    &rewards[..rows],
                    &mut alive[..rows],
                    &next[..rows * s_dim],
                    reward,
                    penalty,
                );
                std::mem::swap(&mut states, &mut next);
                std::mem::swap(&mut latents, &mut next_latents);
                if cfg.propagation == Propagation::Ts1 && t + 1 < h {
                    draws.clear();
                    for _ in 0..n {
                        permutation.shuffle(&mut self.rng);
                        draws.extend_from_slice(&permutation);
                    }
                    reshuffle_members(&mut states, &mut next, &draws, n, p, b, s_dim);
                    reshuffle_members(&mut latents, &mut next_latents, &draws, n, p, b, l_dim);
                    reshuffle_members(&mut alive, &mut next_alive, &draws, n, p, b, 1);
                }
                plan.model_rows += rows;
            }

            // Score = mean over particles of the summed reward; non-finite scores never win.
            let scores = &mut scores[..n];
            scores.iter_mut().for_each(|s| *s = 0.0);
            if worst_particles == p {
                for (r, total) in returns[..rows].iter().enumerate() {
                    scores[candidate_of[r]] += total / p as f32;
                }
            } else {
                // CVaR: each candidate's p returns side by side, the worst ones averaged; a
                // non-finite return makes the score non-finite (invalid), as in the mean.
                filled.iter_mut().for_each(|f| *f = 0);
                for (r, &total) in returns[..rows].iter().enumerate() {
                    let c = candidate_of[r];
                    by_candidate[c * p + filled[c]] = total;
                    filled[c] += 1;
                }
                for (score, particle_returns) in
                    scores.iter_mut().zip(by_candidate.chunks_exact_mut(p))
                {
                    *score = if particle_returns.iter().all(|v| v.is_finite()) {
                        particle_returns.sort_unstable_by(f32::total_cmp);
                        particle_returns[..worst_particles].iter().sum::<f32>()
                            / worst_particles as f32
                    } else {
                        f32::NAN
                    };
                }
            }
            if cfg.residual_cost > 0.0 {
                let weight = cfg.residual_cost as f32;
                for (score, candidate) in scores.iter_mut().zip(candidates.chunks_exact(dim)) {
                    let (gait, residuals) = candidate.split_at(g);
                    let squares = h as f32 * gait.iter().map(|x| x * x).sum::<f32>()
                        + residuals.iter().map(|r| r * r).sum::<f32>();
                    *score -= weight * squares;
                }
            }
            for s in scores.iter_mut() {
                if !s.is_finite() {
                    *s = f32::NEG_INFINITY;
                    plan.invalid_scores += 1;
                }
            }
            if order.len() != n {
                order.clear();
                order.extend(0..n);
            }
            order.sort_unstable_by(|&x, &y| scores[y].total_cmp(&scores[x]));
            let valid = order
                .iter()
                .take(elites)
                .filter(|&&c| scores[c].is_finite())
                .count();
            plan.iterations += 1;
            if valid == 0 {
                plan.elite_scores.push(f32::NEG_INFINITY);
                continue;
            }
            if best.is_empty() || scores[order[0]] > plan.best_score {
                best.clear();
                best.extend_from_slice(&candidates[order[0] * dim..(order[0] + 1) * dim]);
            }
            plan.best_score = plan.best_score.max(scores[order[0]]);
            let elite = &order[..valid];
            carried.clear();
            for &c in elite.iter().take(keep) {
                carried.extend_from_slice(&candidates[c * dim..(c + 1) * dim]);
            }
            plan.elite_scores
                .push(elite.iter().map(|&c| scores[c]).sum::<f32>() / valid as f32);
            let alpha = cfg.alpha as f32;
            for j in 0..dim {
                let mu = elite.iter().map(|&c| candidates[c * dim + j]).sum::<f32>() / valid as f32;
                let v = elite
                    .iter()
                    .map(|&c| (candidates[c * dim + j] - mu).powi(2))
                    .sum::<f32>()
                    / valid as f32;
                mean[j] = alpha * mean[j] + (1.0 - alpha) * mu;
                var[j] = alpha * var[j] + (1.0 - alpha) * v;
            }
            if var.iter().all(|v| v.sqrt() < cfg.min_std as f32) {
                break;
            }
        }

        // What runs: the final mean (CEM) or the best candidate seen (iCEM).
        let executed: &[f32] = if cfg.execute_best && best.len() == dim {
            &best
        } else {
            &mean
        };
        // The carried modulation moves a step towards this plan's; it is the one executed.
        let momentum = cfg.gait_momentum as f32;
        for (carried, planned) in self.gait.iter_mut().zip(&executed[..g]) {
            *carried = momentum * *carried + (1.0 - momentum) * planned;
        }
        let residuals = &executed[g..];
        plan.sequence = vec![0.0; seq_len];
        for (t, step) in plan.sequence.chunks_exact_mut(a_dim).enumerate() {
            compose(
                prior.get(t * a_dim..(t + 1) * a_dim),
                &self.gait,
                &residuals[t * a_dim..(t + 1) * a_dim],
                step,
            );
        }
        plan.action = plan.sequence[..a_dim].to_vec();
        plan.gait_modulation = self.gait.clone();
        // Warm start: the mean shifted by one step, the new last step at the centre of the range;
        // the kept elites likewise.
        self.mean.copy_from_slice(&mean[g..]);
        shift_residuals(&mut self.mean, a_dim);
        for candidate in carried.chunks_exact_mut(dim) {
            shift_residuals(&mut candidate[g..], a_dim);
        }
        self.kept = carried;
        plan.seconds = began.elapsed().as_secs_f64();
        Ok(plan)
    }
}

/// A state to plan from: the model's length, every value finite.
fn check_state(state: &[f32], s_dim: usize) -> Result<(), PlanError> {
    if state.len() != s_dim {
        return Err(PlanError::StateDimension {
            got: state.len(),
            expected: s_dim,
        });
    }
    match state.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(PlanError::StateNotFinite(i)),
        None => Ok(()),
    }
}

/// Adds one step's rewards to the particles' returns, as a plan scores them: a particle that has
/// fallen earns nothing more; one that falls now is charged `penalty` once; one that started
/// down is charged only once it has got up and falls again. `next`: the step's predicted states.
fn settle(
    returns: &mut [f32],
    rewards: &[f32],
    alive: &mut [f32],
    next: &[f32],
    reward: &dyn Reward,
    penalty: f32,
) {
    let s_dim = next.len() / returns.len().max(1);
    for (r, ((total, gained), alive)) in returns
        .iter_mut()
        .zip(rewards)
        .zip(alive.iter_mut())
        .enumerate()
    {
        if *alive == FALLEN {
            continue;
        }
        *total += gained;
        let down = reward.terminal(&next[r * s_dim..(r + 1) * s_dim]);
        if *alive == DOWN {
            if !down {
                *alive = ALIVE;
            }
        } else if down {
            *total -= penalty;
            *alive = FALLEN;
        }
    }
}

/// What one action sequence (`[H, A]`, the actions themselves) is worth to `model` from
/// `state`: its return averaged over `particles` fresh particles (at least one per member, bound
/// to members as TS-inf, each member's Gaussian sampled when the model is stochastic), scored as
/// a plan scores a candidate (rewards, falls charged once). A planner's own best score is a
/// maximum over noisy evaluations and so biased upwards; this is the unbiased figure to compare
/// planners by. Feed-forward models, each member's full Gaussian; [`expected_return_from`] for
/// the rest.
pub fn expected_return(
    model: &dyn ParticleModel,
    reward: &dyn Reward,
    state: &[f32],
    context: &[f32],
    sequence: &[f32],
    particles: usize,
    seed: u64,
) -> Result<f32, PlanError> {
    let start = ScoredStart {
        state,
        latent: &[],
        context,
    };
    expected_return_from(model, reward, &start, sequence, particles, Some(1.0), seed)
}

/// Where [`expected_return_from`] starts a scored sequence.
#[derive(Debug, Clone, Copy)]
pub struct ScoredStart<'a> {
    pub state: &'a [f32],
    /// The model's recurrent state (`latent_dim` values; empty for a feed-forward model): the
    /// simulator's physics state, for one.
    pub latent: &'a [f32],
    /// The damage vector the model is conditioned on.
    pub context: &'a [f32],
}

/// [`expected_return`] from a start that may carry a recurrent state, with each sampled deviation
/// `noise_scale` times the member's predicted standard deviation (as a planner's
/// `noise_scale`; `None`: the members' means).
pub fn expected_return_from(
    model: &dyn ParticleModel,
    reward: &dyn Reward,
    start: &ScoredStart<'_>,
    sequence: &[f32],
    particles: usize,
    noise_scale: Option<f32>,
    seed: u64,
) -> Result<f32, PlanError> {
    let (s_dim, a_dim, l_dim, b) = (
        model.state_dim(),
        model.action_dim(),
        model.latent_dim(),
        model.members(),
    );
    let (state, context) = (start.state, start.context);
    check_state(state, s_dim)?;
    if start.latent.len() != l_dim {
        return Err(PlanError::Config(format!(
            "expected_return: a recurrent state of {} values; the model carries {l_dim}",
            start.latent.len()
        )));
    }
    if a_dim == 0 || sequence.is_empty() || !sequence.len().is_multiple_of(a_dim) {
        return Err(PlanError::PriorLength {
            got: sequence.len(),
            expected: a_dim,
        });
    }
    let per_member = particles.div_ceil(b.max(1)).max(1);
    let rows = per_member * b;
    let mut states: Vec<f32> = state.repeat(rows);
    let mut next = vec![0.0f32; rows * s_dim];
    let mut latents: Vec<f32> = start.latent.repeat(rows);
    let mut next_latents = vec![0.0f32; rows * l_dim];
    let mut actions = vec![0.0f32; rows * a_dim];
    let mut rewards = vec![0.0f32; rows];
    let mut returns = vec![0.0f32; rows];
    let start = if reward.terminal(state) { DOWN } else { ALIVE };
    let mut alive = vec![start; rows];
    let penalty = reward.termination_penalty();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for step in sequence.chunks_exact(a_dim) {
        for action in actions.chunks_exact_mut(a_dim) {
            action.copy_from_slice(step);
        }
        let noise_seed = rng.gen::<u64>();
        let batch = ParticleBatch {
            context,
            states: &states,
            latent: &latents,
            actions: &actions,
            rows_per_member: per_member,
            noise: noise_scale.filter(|&scale| scale > 0.0).map(|scale| Noise {
                seed: noise_seed,
                scale,
            }),
        };
        model.propagate(
            &batch,
            &mut ParticleStep {
                next: &mut next,
                next_latent: &mut next_latents,
            },
        )?;
        rewards.iter_mut().for_each(|r| *r = 0.0);
        reward.accumulate(&states, &actions, &next, &mut rewards);
        settle(&mut returns, &rewards, &mut alive, &next, reward, penalty);
        std::mem::swap(&mut states, &mut next);
        std::mem::swap(&mut latents, &mut next_latents);
    }
    Ok(returns.iter().sum::<f32>() / rows as f32)
}

/// The standard deviation of a sample around `mean` of variance `var`, capped so that two of them
/// stay inside [low, high] (PETS's truncated normal).
fn capped_sd(mean: f32, var: f32, low: f32, high: f32) -> f32 {
    let to_bound = (mean - low).min(high - mean).max(0.0);
    var.min((to_bound / 2.0).powi(2)).sqrt()
}

/// Moves a residual sequence `shift` values earlier (whole steps), filling the end with 0 (the
/// prior, or the centre of the range without one).
fn shift_residuals(sequence: &mut [f32], shift: usize) {
    let len = sequence.len();
    let shift = shift.min(len);
    sequence.copy_within(shift.., 0);
    sequence[len - shift..].iter_mut().for_each(|m| *m = 0.0);
}

/// One step's action from its prior (none: zeros), the gait modulation ([scales | offsets], or
/// empty) and the residuals: `clamp(prior * (1 + scale) + offset + residual, -1, 1)`. Without a
/// prior the residuals are the actions (already inside the bounds).
fn compose(prior: Option<&[f32]>, gait: &[f32], residuals: &[f32], action: &mut [f32]) {
    action.copy_from_slice(residuals);
    let Some(prior) = prior else { return };
    let a_dim = action.len();
    for (i, (a, p)) in action.iter_mut().zip(prior).enumerate() {
        let modulated = if gait.is_empty() {
            *p
        } else {
            p * (1.0 + gait[i]) + gait[a_dim + i]
        };
        *a = (*a + modulated).clamp(-1.0, 1.0);
    }
}

/// TS1: moves each candidate's particles to a permutation of its slots (candidate c's is
/// `draws[c * p..(c + 1) * p]`), so that each particle meets a random member at the next step.
/// `width` floats per row.
fn reshuffle_members(
    rows: &mut Vec<f32>,
    scratch: &mut Vec<f32>,
    draws: &[usize],
    n: usize,
    p: usize,
    b: usize,
    width: usize,
) {
    if width == 0 {
        return;
    }
    let slots = p / b;
    let per_member = n * slots;
    let row_of = |c: usize, k: usize| (k / slots) * per_member + c * slots + k % slots;
    for (c, permutation) in draws.chunks_exact(p).enumerate() {
        for (k, &to) in permutation.iter().enumerate() {
            let (from, to) = (row_of(c, k), row_of(c, to));
            scratch[to * width..(to + 1) * width]
                .copy_from_slice(&rows[from * width..(from + 1) * width]);
        }
    }
    std::mem::swap(rows, scratch);
}
