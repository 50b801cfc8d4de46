//! The simulated robot (any `robot::RobotDescription`; the quadruped by default): MuJoCo
//! environment, motor damage, observation layout, and simple policies. No bus, async or file-format code lives here.

pub mod damage;
pub mod env;
pub mod mirror;
pub mod observation;
pub mod policy;
pub mod rollout;

pub use damage::{Damage, DamageSets, MotorFault};
pub use env::{EnvConfig, RobotEnv, SimError, StepInfo, StepResult, Termination};
pub use observation::{Observation, StateRanges, StateSet};
pub use policy::{Gait, NoGait, NoisyGait, Policy, RandomPolicy, SmoothNoise};
pub use rollout::{rollout, rollout_observed, RolloutSummary, Trajectory, TrajectoryPoint};
