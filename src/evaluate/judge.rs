//! Which of two models walks better: short in-process MPC episodes of each, on the same damage
//! and the same seeds, scored by the walking metrics. The model-server publishes a retrained
//! model only when it walks at least as well as the one in service (issue 12: a model that
//! predicts the replay better can still walk worse, results/adaptation).

use std::sync::Arc;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use super::metrics::WalkMetrics;
use super::runner::{run_episode, splitmix};
use crate::model::{DynamicsModel, FastEnsemble};
use crate::plan::{EnsembleParticles, MpcPolicy, Objective, PlannerConfig, RewardSpec};
use crate::sim::{Damage, EnvConfig, RobotEnv};

/// `[model_server.walk_judge]`: how a candidate model's walking is measured. The planner and the
/// reward should be the planner service's, so that the judge measures the walk it will serve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WalkJudgeConfig {
    /// Seconds per judging episode (a fall resets the robot and the episode goes on).
    pub seconds: f64,
    /// One episode per seed for each model; both models see the same seeds.
    pub seeds: Vec<u64>,
    /// Planner preset (`PlannerConfig::PRESETS`) ...
    pub planner_preset: String,
    /// ... with these keys replaced ...
    pub planner: Option<toml::Table>,
    /// ... and its `mirror_when_dead` this (the planner service's key of that name).
    pub mirror_when_dead: Vec<Vec<usize>>,
    pub reward: RewardSpec,
    /// Metres of progress one fall costs in the score.
    pub fall_cost_m: f64,
}

impl Default for WalkJudgeConfig {
    fn default() -> Self {
        Self {
            seconds: 10.0,
            seeds: vec![0, 1],
            planner_preset: "walking".into(),
            planner: None,
            mirror_when_dead: crate::plan::mirror_frame::shipped_quadruped_mirror_when_dead(),
            reward: RewardSpec::walking(Objective::walking()),
            fall_cost_m: 2.0,
        }
    }
}

impl WalkJudgeConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.seconds.is_finite() && self.seconds > 0.0) {
            return Err("`seconds` must be positive".into());
        }
        if self.seeds.is_empty() {
            return Err("`seeds` must name at least one seed".into());
        }
        if !(self.fall_cost_m.is_finite() && self.fall_cost_m >= 0.0) {
            return Err("`fall_cost_m` must be finite and non-negative".into());
        }
        self.reward.validate()?;
        self.planner_config().map(|_| ())
    }

    pub fn planner_config(&self) -> Result<PlannerConfig, String> {
        let mut config = PlannerConfig::resolve(Some(&self.planner_preset), self.planner.as_ref())?;
        config.mirror_when_dead.clone_from(&self.mirror_when_dead);
        Ok(config)
    }
}

/// A model's walk under one damage, over the judge's seeds.
#[derive(Debug, Clone, PartialEq)]
pub struct WalkScore {
    /// Mean over seeds of the progress along the heading (all segments) minus `fall_cost_m` per
    /// fall, m. Higher is better.
    pub score: f64,
    /// Mean falls per episode.
    pub falls: f64,
    /// Mean progress along the heading, m.
    pub distance_m: f64,
    pub episodes: Vec<WalkMetrics>,
}

impl WalkScore {
    /// At least as good as `other`, the model-server's publishing rule: no more falls, and a
    /// score at least as high. Falls come first because a fall costs a deployed robot far more
    /// than the `fall_cost_m` a score can trade it for: on 2026-12-22 a candidate that fell once
    /// in the judge's 20 s (score 12.4 m against the served model's 11.4 m, no fall) was
    /// published by the score alone, and the robot on the bus then fell twice in 90 s where the
    /// served model had walked 4.5 minutes without a fall.
    pub fn at_least(&self, other: &WalkScore) -> bool {
        self.falls <= other.falls && self.score >= other.score
    }
}

/// Walks `model` under `damage` for the judge's episodes. Deterministic for a given model.
/// `env` is the robot to walk (its MJCF and sidecar).
pub fn walk_score(
    model: &DynamicsModel,
    damage: &Damage,
    config: &WalkJudgeConfig,
    env: &EnvConfig,
) -> Result<WalkScore> {
    config
        .validate()
        .map_err(|e| anyhow::anyhow!("walk judge: {e}"))?;
    let planner = config
        .planner_config()
        .map_err(|e| anyhow::anyhow!("walk judge: {e}"))?;
    let particles: Arc<dyn crate::plan::ParticleModel + Send> =
        Arc::new(EnsembleParticles::new(FastEnsemble::from_model(model)));
    let mut episodes = Vec::with_capacity(config.seeds.len());
    for &seed in &config.seeds {
        let mut env = RobotEnv::new(env.clone()).context("walk judge: making the sim")?;
        env.set_damage(damage.clone())
            .context("walk judge: the damage to judge under")?;
        let episode_seed = splitmix(seed, 0x6a75_6467);
        let mut planner = planner.clone();
        planner.seed = splitmix(episode_seed, 7);
        let mut policy = MpcPolicy::new(
            planner,
            particles.clone(),
            &config.reward,
            env.robot(),
            env.control_period(),
        )?;
        let (metrics, _) = run_episode(
            &mut env,
            &mut policy,
            config.seconds,
            episode_seed,
            config.reward.heading_deg(),
        )?;
        episodes.push(metrics);
    }
    let n = episodes.len() as f64;
    let falls = episodes.iter().map(|m| m.falls as f64).sum::<f64>() / n;
    let distance_m = episodes.iter().map(|m| m.distance_total_m).sum::<f64>() / n;
    Ok(WalkScore {
        score: distance_m - config.fall_cost_m * falls,
        falls,
        distance_m,
        episodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ModelConfig;

    fn scored(distance_m: f64, falls: f64) -> WalkScore {
        let fall_cost_m = WalkJudgeConfig::default().fall_cost_m;
        WalkScore {
            score: distance_m - fall_cost_m * falls,
            falls,
            distance_m,
            episodes: Vec::new(),
        }
    }

    #[test]
    fn a_candidate_that_falls_more_is_refused_however_far_it_walks() {
        // The case seen on the bus: farther by more than the fall's cost, but it fell.
        let served = scored(11.36, 0.0);
        let candidate = scored(13.44, 0.5);
        assert!(candidate.score > served.score);
        assert!(!candidate.at_least(&served));
        // Fewer falls and a higher score wins; equal falls is decided by the score.
        assert!(scored(17.1, 0.0).at_least(&scored(13.4, 0.5)));
        assert!(scored(12.0, 0.5).at_least(&scored(11.0, 0.5)));
        assert!(!scored(10.0, 0.5).at_least(&scored(11.0, 0.5)));
        // Fewer falls but less progress than the fall cost makes up: the score still decides.
        assert!(!scored(5.0, 0.0).at_least(&scored(11.0, 0.5)));
        // Equal is at least as good (the same model again).
        assert!(served.at_least(&served.clone()));
    }

    #[test]
    fn a_model_that_walks_beats_an_untrained_one() {
        let shipped = crate::model::checkpoint::load(std::path::Path::new(
            "assets/models/quadruped-pe.safetensors",
        ))
        .unwrap();
        let untrained = DynamicsModel::new(
            ModelConfig {
                hidden: vec![16],
                weight_decay: vec![0.0; 2],
                ensemble_size: 5,
                ..ModelConfig::default()
            },
            crate::test_robots::quadruped_layout(),
        )
        .unwrap();
        let config = WalkJudgeConfig {
            seconds: 4.0,
            seeds: vec![0],
            ..WalkJudgeConfig::default()
        };
        let healthy = Damage::none();
        let walks = walk_score(&shipped, &healthy, &config, &EnvConfig::default()).unwrap();
        let blind = walk_score(&untrained, &healthy, &config, &EnvConfig::default()).unwrap();
        assert!(
            walks.falls == 0.0 && walks.distance_m > 1.5,
            "the shipped model walks: {walks:?}"
        );
        assert!(
            walks.at_least(&blind) && !blind.at_least(&walks),
            "shipped {walks:?} vs untrained {blind:?}"
        );
        // Same model, same seeds: the same score (the rule compares like with like).
        assert_eq!(
            walk_score(&shipped, &healthy, &config, &EnvConfig::default())
                .unwrap()
                .score,
            walks.score
        );
        assert!(WalkJudgeConfig {
            seeds: vec![],
            ..config.clone()
        }
        .validate()
        .is_err());
        assert!(WalkJudgeConfig {
            seconds: f64::NAN,
            ..config
        }
        .validate()
        .is_err());
    }
}
