//! hobble keeps a damaged quadruped walking by model-based RL: a probabilistic-ensemble dynamics
//! model that sees the motors' damage vector, and a CEM model-predictive planner.
//!
//! Layers, dependencies pointing downward: `cli` -> `bench`, `report` -> `sim`.
//! See ARCHITECTURE.md.

pub mod atomic_file;
pub mod bench;
pub mod bus;
pub mod cli;
pub mod evaluate;
pub mod experiment;
pub mod identify;
pub mod model;
pub mod plan;
pub mod record;
pub mod render;
pub mod report;
pub mod robot;
pub mod services;
pub mod sim;
#[cfg(test)]
mod test_robots;
