//! The in-process experiment runner: the paper's Algorithm 1 (`trainer`), the comparison of
//! methods over seeds (`comparison`), and the pieces they share: the config (`config`), the
//! methods as pluggable learners (`method`), run files (`store`) and statistics (`stats`).
//! Built from the same library code as the services; no bus.

pub mod comparison;
pub mod config;
pub mod damage_probe;
pub mod method;
pub mod reference;
pub mod stats;
pub mod store;
pub mod trainer;

pub use comparison::{run_comparison, run_dir};
pub use config::{ExperimentConfig, ResolvedConfig};
pub use method::{Learner, Method};
pub use trainer::{train, IterationReport, RunSummary};

#[cfg(test)]
mod tests;
