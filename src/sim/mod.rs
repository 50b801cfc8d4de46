//! The simulated quadruped: MuJoCo environment, motor damage, observation layout, and simple
//! policies. No bus, async or file-format code lives here.

pub mod damage;
pub mod env;
pub mod mirror;
pub mod observation;
pub mod policy;
pub mod rollout;

pub use damage::{Damage, DamageSets, MotorFault, MOTOR_NAMES, NUM_MOTORS};
pub use env::{EnvConfig, QuadrupedEnv, SimError, StepInfo, StepResult, Termination};
pub use observation::{Observation, StateSet, STATE_DIM};
pub use policy::{NoisyTrot, Policy, RandomPolicy, TrotGait};
pub use rollout::{rollout, rollout_observed, RolloutSummary, Trajectory, TrajectoryPoint};
