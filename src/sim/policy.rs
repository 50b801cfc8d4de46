//! Policies that drive the environment without a learned model: the open-loop trot (the paper's
//! Fig. 1 "original forward motion command") and uniform random actions (Algorithm 1's first
//! iteration). The CEM planner implements the same trait.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::damage::NUM_MOTORS;
use super::observation::Observation;

/// Chooses the next action from the current observation.
pub trait Policy {
    /// `step` counts control steps since the episode began.
    fn act(&mut self, observation: &Observation, step: u64) -> [f64; NUM_MOTORS];

    /// Called at the start of each episode.
    fn reset(&mut self, _seed: u64) {}
}

/// A trot: diagonal leg pairs (fore-left + hind-right, fore-right + hind-left) swing in antiphase.
/// Each hip follows a sine; each knee follows the same sine a quarter period ahead, so the leg is
/// long while its foot sweeps backward (stance) and short while it swings forward. It never looks
/// at the observation: damage leaves the commands unchanged, as in the paper's Fig. 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrotGait {
    /// Stride frequency, Hz.
    pub frequency_hz: f64,
    /// Hip swing amplitude, in action units (1 = the full action range).
    pub hip_amplitude: f64,
    /// Knee swing amplitude, in action units.
    pub knee_amplitude: f64,
    /// Knee phase lead over the hip, rad (+pi/2 walks forward, -pi/2 backward).
    pub knee_phase_lead: f64,
    /// Control period of the environment it drives, s.
    pub control_period: f64,
}

impl Default for TrotGait {
    fn default() -> Self {
        Self {
            frequency_hz: 3.0,
            hip_amplitude: 0.3,
            knee_amplitude: 0.35,
            knee_phase_lead: std::f64::consts::FRAC_PI_2,
            control_period: 0.04,
        }
    }
}

/// Phase offset of each leg (fl, fr, hl, hr) in the trot.
const LEG_PHASE: [f64; 4] = [0.0, std::f64::consts::PI, std::f64::consts::PI, 0.0];

impl TrotGait {
    pub fn action_at(&self, step: u64) -> [f64; NUM_MOTORS] {
        let t = step as f64 * self.control_period;
        let base = 2.0 * std::f64::consts::PI * self.frequency_hz * t;
        let mut action = [0.0; NUM_MOTORS];
        for (leg, phase) in LEG_PHASE.iter().enumerate() {
            let phi = base + phase;
            action[2 * leg] = self.hip_amplitude * phi.sin();
            action[2 * leg + 1] = self.knee_amplitude * (phi + self.knee_phase_lead).sin();
        }
        action
    }
}

impl Policy for TrotGait {
    fn act(&mut self, _observation: &Observation, step: u64) -> [f64; NUM_MOTORS] {
        self.action_at(step)
    }
}

/// The trot plus smooth Gaussian noise on every joint target (an AR(1) process, colored noise as
/// in iCEM): exploration around a gait that walks, so that a model trained on it sees walking,
/// turning and stumbling under each damage, not only a robot flailing on the spot.
#[derive(Debug, Clone)]
pub struct NoisyTrot {
    gait: TrotGait,
    /// Stationary standard deviation of the noise, in action units.
    std: f64,
    /// Correlation of the noise from one control step to the next, in [0, 1).
    correlation: f64,
    noise: [f64; NUM_MOTORS],
    rng: ChaCha8Rng,
}

impl NoisyTrot {
    pub fn new(gait: TrotGait, std: f64, correlation: f64, seed: u64) -> Self {
        Self {
            gait,
            std,
            correlation: correlation.clamp(0.0, 0.999),
            noise: [0.0; NUM_MOTORS],
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Policy for NoisyTrot {
    fn act(&mut self, _observation: &Observation, step: u64) -> [f64; NUM_MOTORS] {
        let innovation = (1.0 - self.correlation * self.correlation).sqrt() * self.std;
        let trot = self.gait.action_at(step);
        std::array::from_fn(|i| {
            let z: f64 =
                rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut self.rng);
            self.noise[i] = self.correlation * self.noise[i] + innovation * z;
            (trot[i] + self.noise[i]).clamp(-1.0, 1.0)
        })
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e07_a01c);
        // Start from the stationary distribution.
        for n in &mut self.noise {
            let z: f64 =
                rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut self.rng);
            *n = self.std * z;
        }
    }
}

/// Independent uniform actions in [-1, 1], seeded per episode.
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Policy for RandomPolicy {
    fn act(&mut self, _observation: &Observation, _step: u64) -> [f64; NUM_MOTORS] {
        std::array::from_fn(|_| self.rng.gen_range(-1.0..=1.0))
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_ac71);
    }
}
