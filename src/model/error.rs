//! Everything that can go wrong building, training, running or loading a model.

use super::replay::ReplayError;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("invalid model config: {0}")]
    Config(String),
    #[error("{what} has {got} values, expected {expected}")]
    Dimension {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{what} contains a non-finite value at index {index}")]
    NotFinite { what: &'static str, index: usize },
    #[error(
        "not enough data to train: {windows} windows of {steps} steps, need at least {needed}"
    )]
    NotEnoughData {
        windows: usize,
        steps: usize,
        needed: usize,
    },
    #[error("replay data does not fit the model: {0}")]
    Replay(#[from] ReplayError),
    #[error("training diverged: {0}")]
    Diverged(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("checkpoint {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
}
