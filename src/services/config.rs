//! configs/services.toml: one file for every service, `[bus]`, `[sim]`, `[planner]`,
//! `[model_server]`; every key optional, unknown keys are errors.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use super::model_server::ModelServerConfig;
use super::planner::PlannerServiceConfig;
use super::sim::SimServiceConfig;
use crate::bus::BusConfig;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServicesConfig {
    pub bus: BusConfig,
    pub sim: SimServiceConfig,
    pub planner: PlannerServiceConfig,
    pub model_server: ModelServerConfig,
}

impl ServicesConfig {
    /// Reads the file; `None` gives the defaults.
    pub fn load(path: Option<&Path>) -> Result<Self> {
        let Some(path) = path else {
            return Ok(Self::default());
        };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading services config {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("invalid services config {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_file_states_the_defaults_and_typos_are_errors() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/services.toml");
        assert_eq!(
            ServicesConfig::load(Some(&path)).unwrap(),
            ServicesConfig::default(),
            "configs/services.toml must document the real defaults"
        );
        let bad = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(bad.path(), "[sim]\nwatchdog = 3\n").unwrap();
        let error = format!("{:#}", ServicesConfig::load(Some(bad.path())).unwrap_err());
        assert!(error.contains("watchdog"), "{error}");
        assert!(ServicesConfig::load(Some(Path::new("/nonexistent.toml")))
            .unwrap_err()
            .to_string()
            .contains("/nonexistent.toml"));
    }
}
