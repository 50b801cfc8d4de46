//! Planning: CEM model-predictive control over a particle model, with rewards as data. Pure math:
//! no bus or file code, so the experiment runner and the planner service share it.
//!
//! - [`particles`]: the seam to the model ("advance a batch of particles one step");
//! - [`adaptive`]: models that adapt along an episode (GrBAL, ReBAL) behind one trait;
//! - [`reward`]: reward specs and their compiled, batched form;
//! - [`simulator`]: the simulator itself as the model (perfect dynamics, a probe of the planner);
//! - [`cem`]: the Cross-Entropy Method planner (TS-inf / TS1 particles, warm start; iCEM's
//!   options);
//! - [`colored_noise`]: power-law noise along the horizon, iCEM's sampler;
//! - [`mirror_frame`]: a model consulted through the robot's left-right mirror;
//! - [`mpc`]: the planner as a `sim::Policy`.

pub mod adaptive;
pub mod cem;
pub mod colored_noise;
pub mod mirror_frame;
pub mod mpc;
pub mod particles;
pub mod reward;
pub mod simulator;

pub use adaptive::{EpisodeModel, GrbalEpisode, RebalEpisode, RecurrentParticles, StaticModel};
pub use cem::{
    expected_return, expected_return_from, ActionPrior, CemPlanner, Plan, PlanError, PlannerConfig,
    Propagation, ScoredStart,
};
pub use mpc::{DamageSource, MpcPolicy, PlannedRobot};
pub use particles::{EnsembleParticles, Noise, ParticleBatch, ParticleModel, ParticleStep};
pub use reward::{
    DeadJointReward, DeadJoints, LeggedReward, Objective, Reward, RewardSpec, WALKING_SPEED_M_S,
};
pub use simulator::{SimulatorEpisode, SimulatorModel};

#[cfg(test)]
mod tests;
