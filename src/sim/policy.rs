//! Policies that drive the environment without a learned model: the open-loop trot (the paper's
//! Fig. 1 "original forward motion command") and uniform random actions (Algorithm 1's first
//! iteration). The CEM planner implements the same trait.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::damage::Damage;
use super::observation::Observation;
use crate::robot::{GaitLeg, RobotDescription};

/// Chooses the next action from the current observation.
pub trait Policy {
    /// `step` counts control steps since the episode began. The action has one number per motor.
    fn act(&mut self, observation: &Observation, step: u64) -> Vec<f64>;

    /// Called at the start of each episode.
    fn reset(&mut self, _seed: u64) {}

    /// The robot's damage with each fault's kind, at the start and whenever it changes (an
    /// evaluation's case, the sim's damage events). The observation's damage vector says 0 for a
    /// dead motor and a locked one alike; this tells them apart. The default ignores it.
    fn damage_changed(&mut self, _damage: &Damage) {}
}

/// The open-loop gait: each leg's hip follows a sine and its knee the same sine a quarter period
/// ahead, so the leg is long while its foot sweeps backward (stance) and short while it swings
/// forward; legs with the same phase swing together (the quadruped trots, its diagonal pairs in
/// antiphase; the hexapod walks a tripod). Which motors form a leg and each leg's phase come from
/// the robot's sidecar (`gait`). It never looks at the observation: damage leaves the commands
/// unchanged, as in the paper's Fig. 1.
#[derive(Debug, Clone, PartialEq)]
pub struct Gait {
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
    /// The legs: their hip and knee motors and phases.
    pub legs: Vec<GaitLeg>,
    /// The robot's motor count (the action's length); motors in no leg hold their stand pose.
    pub motors: usize,
}

/// Why a robot has no open-loop gait.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{robot} has no gait: its sidecar TOML lists no `gait` legs (hip, knee, phase), which the open-loop gait, gait exploration and the planner's gait prior need")]
pub struct NoGait {
    pub robot: String,
}

impl Gait {
    /// The robot's gait (its sidecar's legs) at 3 Hz, hip amplitude 0.3, knee 0.35 a quarter
    /// period ahead, for an environment with the given control period.
    pub fn for_robot(robot: &RobotDescription, control_period: f64) -> Result<Self, NoGait> {
        Self::for_legs(
            &robot.source_name,
            robot.gait.clone(),
            robot.motor_count(),
            control_period,
        )
    }

    /// The gait of these legs of a robot with `motors` motors (`robot` names it in the error
    /// when there are no legs).
    pub fn for_legs(
        robot: &str,
        legs: Vec<GaitLeg>,
        motors: usize,
        control_period: f64,
    ) -> Result<Self, NoGait> {
        if legs.is_empty() {
            return Err(NoGait {
                robot: robot.to_string(),
            });
        }
        Ok(Self {
            frequency_hz: 3.0,
            hip_amplitude: 0.3,
            knee_amplitude: 0.35,
            knee_phase_lead: std::f64::consts::FRAC_PI_2,
            control_period,
            legs,
            motors,
        })
    }

    /// The gait of the robot `env` simulates, at its control period.
    pub fn for_env(env: &super::RobotEnv) -> Result<Self, NoGait> {
        Self::for_robot(env.robot(), env.control_period())
    }

    pub fn action_at(&self, step: u64) -> Vec<f64> {
        let t = step as f64 * self.control_period;
        let base = 2.0 * std::f64::consts::PI * self.frequency_hz * t;
        let mut action = vec![0.0; self.motors];
        for leg in &self.legs {
            let phi = base + 2.0 * std::f64::consts::PI * leg.phase;
            action[leg.hip] = self.hip_amplitude * phi.sin();
            action[leg.knee] = self.knee_amplitude * (phi + self.knee_phase_lead).sin();
        }
        action
    }
}

impl Policy for Gait {
    fn act(&mut self, _observation: &Observation, step: u64) -> Vec<f64> {
        self.action_at(step)
    }
}

/// Smooth Gaussian noise, one number per motor: a stationary AR(1) process (colored noise as in
/// iCEM) with a given standard deviation and step-to-step correlation. The exploration around
/// the trot (`NoisyGait`) and the planner service's exploration after a fault share it.
#[derive(Debug, Clone)]
pub struct SmoothNoise {
    /// Stationary standard deviation, in action units.
    std: f64,
    /// Correlation from one control step to the next, in [0, 1).
    correlation: f64,
    values: Vec<f64>,
    rng: ChaCha8Rng,
}

impl SmoothNoise {
    /// `len` numbers, all starting at 0.
    pub fn new(len: usize, std: f64, correlation: f64, seed: u64) -> Self {
        Self {
            values: vec![0.0; len],
            std,
            correlation: correlation.clamp(0.0, 0.999),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Reseeds and draws the values from the stationary distribution.
    pub fn restart(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        for v in &mut self.values {
            let z: f64 =
                rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut self.rng);
            *v = self.std * z;
        }
    }

    /// Advances one control step and returns the new values.
    pub fn step(&mut self) -> &[f64] {
        let innovation = (1.0 - self.correlation * self.correlation).sqrt() * self.std;
        for v in &mut self.values {
            let z: f64 =
                rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut self.rng);
            *v = self.correlation * *v + innovation * z;
        }
        &self.values
    }
}

/// The gait plus smooth Gaussian noise on every joint target (`SmoothNoise`): exploration around
/// a gait that walks, so that a model trained on it sees walking, turning and stumbling under
/// each damage, not only a robot flailing on the spot.
#[derive(Debug, Clone)]
pub struct NoisyGait {
    gait: Gait,
    noise: SmoothNoise,
}

impl NoisyGait {
    pub fn new(gait: Gait, std: f64, correlation: f64, seed: u64) -> Self {
        Self {
            noise: SmoothNoise::new(gait.motors, std, correlation, seed),
            gait,
        }
    }
}

impl Policy for NoisyGait {
    fn act(&mut self, _observation: &Observation, step: u64) -> Vec<f64> {
        let gait = self.gait.action_at(step);
        let noise = self.noise.step();
        gait.iter()
            .zip(noise)
            .map(|(g, n)| (g + n).clamp(-1.0, 1.0))
            .collect()
    }

    fn reset(&mut self, seed: u64) {
        self.noise.restart(seed ^ 0x7e07_a01c);
    }
}

/// Independent uniform actions in [-1, 1], one per motor of the observed robot, seeded per
/// episode.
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
    fn act(&mut self, observation: &Observation, _step: u64) -> Vec<f64> {
        (0..observation.motor_count())
            .map(|_| self.rng.gen_range(-1.0..=1.0))
            .collect()
    }

    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_ac71);
    }
}
