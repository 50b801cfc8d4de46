//! Benchmarks behind `hobble bench`: each measures one hot path against this machine's own ceiling.

pub mod baselines;
pub mod chaos;
pub mod fuzz;
pub mod load;
pub mod model;
pub mod peak;
pub mod plan;
pub mod robot;
pub mod services;
pub mod sim;
