//! The yardstick of walking: `hobble evaluate` runs a controller on damage cases x seeds in
//! process and measures every episode the same way the services' tests and the monitor do.
//!
//! - [`metrics`]: per-episode walking metrics from a stream of poses (falls, time to first fall,
//!   distance before the first fall and in total, speed, heading and lateral drift);
//! - [`runner`]: the evaluation spec, the controllers (`mpc`, `gait`, `stand`) and the episodes;
//! - [`summary`]: statistics over seeds, CSV/JSON/PNG and the printed table;
//! - [`csv_rows`]: records to and from CSV, for the analyses' files and their redraw;
//! - [`judge`]: which of two models walks better under a damage (the model-server's gate);
//! - [`plan_quality`]: how good a plan each planner configuration finds from the same states,
//!   against the model rows it spends (`hobble plan-quality`);
//! - [`objective_mismatch`]: whether the learned model ranks plans as the physics does, from the
//!   states of a walk (`hobble objective-mismatch`).

pub mod csv_rows;
pub mod judge;
pub mod metrics;
pub mod objective_mismatch;
pub mod plan_quality;
pub mod runner;
pub mod summary;

pub use judge::{walk_score, WalkJudgeConfig, WalkScore};
pub use metrics::{Pose, WalkMetrics, WalkTracker};
pub use runner::{
    run_episode, run_episode_keeping_physics, run_episode_with, ControllerKind, EpisodeRecord,
    EvaluateSpec, Evaluation, PhysicsPoint,
};
pub use summary::{
    physics_csv, summarise, table, CaseSummary, EvaluationSummary, PhysicsEpisode, Spread,
};
