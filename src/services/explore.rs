//! Exploration after a fault: for a while after the sim reports a new damage, the planner adds
//! smooth noise to its commands, so that the model-server's replay stream holds the damaged
//! robot's response to actions around the plan, not only the planner's own choices.
//!
//! Why: a fine-tune on the planner's own motion alone fits where the planner already goes and
//! predicts no falls where it would go next; retrained models then drove the robot faster and
//! into falls (results/adaptation-46k, results/adaptation-pair). The training recipe's
//! exploration robots (the noisy trot, `sim::NoisyGait`) are what taught the shipped model each
//! training damage; this is their counterpart on a running robot, around the plan instead of the
//! bare trot so that it keeps walking while it explores.

use serde::{Deserialize, Serialize};

use crate::sim::{Damage, SmoothNoise};

/// `[planner.explore]` in configs/services.toml.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExploreConfig {
    /// Seconds of robot time to explore after each new damage (not after a heal to healthy);
    /// 0: never.
    pub seconds: f64,
    /// Stationary standard deviation of the noise added to every command, in action units (the
    /// training recipe's noisy trot: 0.3).
    pub std: f64,
    /// The noise's step-to-step correlation, in [0, 1) (the noisy trot's: 0.8).
    pub correlation: f64,
    /// Seeds the noise (each fault's exploration gets its own stream).
    pub seed: u64,
}

impl Default for ExploreConfig {
    fn default() -> Self {
        Self {
            seconds: 0.0,
            std: 0.3,
            correlation: 0.8,
            seed: 0,
        }
    }
}

impl ExploreConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.seconds.is_finite() && self.seconds >= 0.0) {
            return Err(format!(
                "seconds must be finite and non-negative, got {}",
                self.seconds
            ));
        }
        if !(self.std.is_finite() && (0.0..=2.0).contains(&self.std)) {
            return Err(format!("std must lie in [0, 2], got {}", self.std));
        }
        if !(self.correlation.is_finite() && (0.0..1.0).contains(&self.correlation)) {
            return Err(format!(
                "correlation must lie in [0, 1), got {}",
                self.correlation
            ));
        }
        Ok(())
    }
}

/// Decides when the planner explores and perturbs its plans meanwhile.
#[derive(Debug, Clone)]
pub struct FaultExploration {
    config: ExploreConfig,
    /// Planned states per second of robot time (the control rate).
    control_hz: f64,
    /// The damage the last exploration was for: a damage event that repeats it starts none.
    explored: Damage,
    /// Planned states left to perturb, with the noise.
    active: Option<(u64, SmoothNoise)>,
    /// Explorations started so far (each one's noise seed).
    started: u64,
}

impl FaultExploration {
    pub fn new(config: ExploreConfig, control_hz: f64) -> Self {
        Self {
            config,
            control_hz,
            explored: Damage::none(),
            active: None,
            started: 0,
        }
    }

    /// The robot's damage changed (a sim damage event, the one at startup included). A new,
    /// non-healthy damage starts an exploration of `seconds`; healthy ends one. Returns whether
    /// one started.
    pub fn damage_changed(&mut self, damage: &Damage, motors: usize) -> bool {
        if damage.is_healthy() {
            self.active = None;
            self.explored = Damage::none();
            return false;
        }
        let steps = (self.config.seconds * self.control_hz).round() as u64;
        if *damage == self.explored || steps == 0 {
            return false;
        }
        self.explored = damage.clone();
        let mut noise = SmoothNoise::new(
            motors,
            self.config.std,
            self.config.correlation,
            self.config.seed,
        );
        noise.restart(self.config.seed ^ self.started.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        self.started += 1;
        self.active = Some((steps, noise));
        true
    }

    /// Whether the next plan will be perturbed.
    pub fn exploring(&self) -> bool {
        self.active.is_some()
    }

    /// Adds this step's noise to every action of a plan (clamped to the action range) and counts
    /// the step; returns whether it did.
    pub fn perturb(&mut self, actions: &mut [Vec<f64>]) -> bool {
        let Some((left, noise)) = self.active.as_mut() else {
            return false;
        };
        let values = noise.step();
        for action in actions.iter_mut() {
            for (a, n) in action.iter_mut().zip(values) {
                *a = (*a + n).clamp(-1.0, 1.0);
            }
        }
        *left -= 1;
        if *left == 0 {
            self.active = None;
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exploring(seconds: f64) -> FaultExploration {
        FaultExploration::new(
            ExploreConfig {
                seconds,
                ..ExploreConfig::default()
            },
            25.0,
        )
    }

    #[test]
    fn a_new_damage_is_explored_for_its_seconds_then_commands_are_the_plans() {
        let mut explore = exploring(2.0);
        assert!(!explore.damage_changed(&Damage::none(), 8));
        assert!(explore.damage_changed(&Damage::dead(&[3]).unwrap(), 8));
        let plan = vec![vec![0.5; 8]; 3];
        let mut perturbed_steps = 0;
        let mut spread = 0.0;
        for _ in 0..100 {
            let mut actions = plan.clone();
            if explore.perturb(&mut actions) {
                perturbed_steps += 1;
                assert!(actions.iter().flatten().all(|a| (-1.0..=1.0).contains(a)));
                // The same noise on every action of the sequence.
                assert_eq!(actions[0], actions[2]);
                spread += actions[0].iter().map(|a| (a - 0.5).powi(2)).sum::<f64>();
            } else {
                assert_eq!(actions, plan);
            }
        }
        assert_eq!(perturbed_steps, 50);
        // About std^2 = 0.09 per motor and step (the clamp at 1 takes a little).
        let variance = spread / (50.0 * 8.0);
        assert!((0.04..0.15).contains(&variance), "variance {variance}");
    }

    #[test]
    fn a_repeated_damage_event_or_zero_seconds_explores_nothing_and_a_heal_stops_it() {
        let dead = Damage::dead(&[3]).unwrap();
        let mut explore = exploring(2.0);
        assert!(explore.damage_changed(&dead, 8));
        explore.perturb(&mut [vec![0.0; 8]]);
        assert!(!explore.damage_changed(&dead, 8), "the same damage again");
        assert!(explore.exploring(), "the running exploration goes on");
        assert!(!explore.damage_changed(&Damage::none(), 8));
        assert!(!explore.exploring());
        assert!(
            explore.damage_changed(&dead, 8),
            "the fault again after a heal"
        );
        assert!(explore.damage_changed(&Damage::dead(&[3, 6]).unwrap(), 8));
        let mut off = exploring(0.0);
        assert!(!off.damage_changed(&dead, 8));
        assert!(!off.perturb(&mut [vec![0.0; 8]]));
    }

    #[test]
    fn bad_settings_are_named() {
        for (config, key) in [
            (
                ExploreConfig {
                    seconds: -1.0,
                    ..ExploreConfig::default()
                },
                "seconds",
            ),
            (
                ExploreConfig {
                    std: f64::NAN,
                    ..ExploreConfig::default()
                },
                "std",
            ),
            (
                ExploreConfig {
                    correlation: 1.0,
                    ..ExploreConfig::default()
                },
                "correlation",
            ),
        ] {
            let error = config.validate().unwrap_err();
            assert!(error.starts_with(key), "{error}");
        }
        assert!(ExploreConfig::default().validate().is_ok());
    }
}
