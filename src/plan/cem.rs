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

use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::particles::{ParticleBatch, ParticleModel, ParticleStep};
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
            warm_start: true,
            prior: ActionPrior::None,
            residual_cost: 0.0,
            gait_std: 0.2,
            gait_momentum: 0.8,
            score_quantile: 1.0,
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

    /// The services' walking recipe: residuals around the trot, a 0.6 s horizon, sized like
    /// `realtime-cpu` to plan inside the 40 ms control period on 2 cores (BENCHMARKS.md).
    pub fn walking() -> Self {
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

    /// `walking` with the trot's per-joint scale and offset searched too (`modulated-trot`), at
    /// the same model budget.
    pub fn walking_modulated() -> Self {
        Self {
            prior: ActionPrior::ModulatedTrot,
            ..Self::walking()
        }
    }

    pub const PRESETS: [&'static str; 4] =
        ["paper", "realtime-cpu", "walking", "walking-modulated"];

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "realtime-cpu" => Some(Self::realtime_cpu()),
            "walking" => Some(Self::walking()),
            "walking-modulated" => Some(Self::walking_modulated()),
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

    /// Model rows (one member, one particle, one step) per plan at the full iteration budget.
    pub fn rows_per_plan(&self) -> usize {
        self.candidates * self.particles * self.horizon * self.iterations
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
    }

    /// Back to the unmodulated prior (e.g. when the damage vector changes).
    pub fn forget_gait(&mut self) {
        self.gait.iter_mut().for_each(|g| *g = 0.0);
    }

    /// The carried gait modulation (`modulated-trot`), scales then offsets; empty otherwise.
    pub fn gait_modulation(&self) -> &[f32] {
        &self.gait
    }

    /// Shifts the warm start by `steps` control steps beyond the one `plan` already shifts: for a
    /// plan that starts later than one step after the previous one (asynchronous planning).
    pub fn advance_warm_start(&mut self, steps: usize) {
        let a = self.action_dim;
        let len = self.mean.len();
        let shift = (steps * a).min(len);
        self.mean.copy_within(shift.., 0);
        self.mean[len - shift..].iter_mut().for_each(|m| *m = 0.0);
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
        if state.len() != s_dim {
            return Err(PlanError::StateDimension {
                got: state.len(),
                expected: s_dim,
            });
        }
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            return Err(PlanError::StateNotFinite(i));
        }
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
            cfg.propagation == Propagation::TsInf && !(cfg.sample_noise && model.stochastic());
        let p = if identical { b } else { cfg.particles };
        let per_member = n * p / b;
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
        // Row r holds a particle of candidate `candidate_of[r]`: member-major, then candidate, then slot.
        let slots = p / b;
        let candidate_of: Vec<usize> = (0..rows).map(|r| (r % per_member) / slots).collect();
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

        for _ in 0..cfg.iterations {
            // Sample candidates from the truncated normal, variance capped by the bounds.
            for (j, (m, v)) in mean.iter().zip(&var).enumerate() {
                let (low, high) = bounds(j);
                let to_bound = (m - low).min(high - m).max(0.0);
                let sd = v.min((to_bound / 2.0).powi(2)).sqrt();
                for c in 0..n {
                    let z = loop {
                        let z: f32 = StandardNormal.sample(&mut self.rng);
                        if z.abs() <= 2.0 {
                            break z;
                        }
                    };
                    candidates[c * dim + j] = (m + sd * z).clamp(low, high);
                }
            }

            // Roll every candidate's particles through the model.
            for row in states.chunks_exact_mut(s_dim) {
                row.copy_from_slice(state);
            }
            if l_dim > 0 {
                for row in latents.chunks_exact_mut(l_dim) {
                    row.copy_from_slice(latent);
                }
            }
            returns.iter_mut().for_each(|r| *r = 0.0);
            alive.iter_mut().for_each(|a| *a = start);
            for t in 0..h {
                let step_prior = prior.get(t * a_dim..(t + 1) * a_dim);
                for (r, a) in actions.chunks_exact_mut(a_dim).enumerate() {
                    let candidate = &candidates[candidate_of[r] * dim..(candidate_of[r] + 1) * dim];
                    let (gait, residuals) = candidate.split_at(g);
                    compose(step_prior, gait, &residuals[t * a_dim..(t + 1) * a_dim], a);
                }
                let seed = cfg.sample_noise.then(|| self.rng.gen::<u64>());
                let batch = ParticleBatch {
                    context,
                    states: &states,
                    latent: &latents,
                    actions: &actions,
                    rows_per_member: per_member,
                    noise_seed: seed,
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
                for (r, ((total, gained), alive)) in returns
                    .iter_mut()
                    .zip(&rewards)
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
            scores.iter_mut().for_each(|s| *s = 0.0);
            if worst_particles == p {
                for (r, total) in returns.iter().enumerate() {
                    scores[candidate_of[r]] += total / p as f32;
                }
            } else {
                // CVaR: each candidate's p returns side by side, the worst ones averaged; a
                // non-finite return makes the score non-finite (invalid), as in the mean.
                filled.iter_mut().for_each(|f| *f = 0);
                for (r, &total) in returns.iter().enumerate() {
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
            plan.best_score = plan.best_score.max(scores[order[0]]);
            let elite = &order[..valid];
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

        // The carried modulation moves a step towards this plan's; it is the one executed.
        let momentum = cfg.gait_momentum as f32;
        for (carried, planned) in self.gait.iter_mut().zip(&mean[..g]) {
            *carried = momentum * *carried + (1.0 - momentum) * planned;
        }
        let residuals = &mean[g..];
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
        // Warm start: shift by one step, the new last step at the centre of the range.
        self.mean[..seq_len - a_dim].copy_from_slice(&residuals[a_dim..]);
        self.mean[seq_len - a_dim..]
            .iter_mut()
            .for_each(|m| *m = 0.0);
        plan.seconds = began.elapsed().as_secs_f64();
        Ok(plan)
    }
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
