//! The robot a benchmark sizes its model and planner for: the shipped quadruped unless `--asset`
//! names another MJCF (with its sidecar beside it). Sizes and the standing state come from the
//! robot's own description and stand keyframe, so no benchmark knows a robot's constants.

use std::path::Path;

use anyhow::{Context, Result};

use crate::model::StateLayout;
use crate::robot::RobotDescription;
use crate::sim::{EnvConfig, RobotEnv, StateSet};

/// What a benchmark needs of a robot.
#[derive(Debug, Clone)]
pub struct BenchRobot {
    /// Its name in reports: the MJCF's file stem.
    pub name: String,
    /// What its MJCF and sidecar say of it.
    pub description: RobotDescription,
    /// Its state standing still in the stand pose, as a planner sees it.
    pub standing_state: Vec<f32>,
}

impl BenchRobot {
    /// The robot at `asset` (`None`: the quadruped compiled into hobble).
    pub fn load(asset: Option<&Path>) -> Result<Self> {
        let config = EnvConfig {
            asset: asset.map(Path::to_path_buf),
            ..EnvConfig::default()
        };
        let mut env = RobotEnv::new(config).with_context(|| match asset {
            Some(path) => format!("loading the robot {} for the benchmark", path.display()),
            None => "loading the shipped quadruped for the benchmark".to_string(),
        })?;
        let standing = env.reset(0);
        let name = asset
            .and_then(Path::file_stem)
            .map_or("quadruped".to_string(), |stem| {
                stem.to_string_lossy().into_owned()
            });
        Ok(Self {
            name,
            description: env.robot().clone(),
            standing_state: standing.state.iter().map(|&v| v as f32).collect(),
        })
    }

    /// How its paper state feeds a model.
    pub fn layout(&self) -> StateLayout {
        self.description.state_layout(StateSet::Paper)
    }

    /// Number of motors: the action's and the damage vector's length.
    pub fn motors(&self) -> usize {
        self.description.motor_count()
    }

    /// A healthy robot's damage vector.
    pub fn healthy(&self) -> Vec<f32> {
        vec![1.0; self.motors()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_quadruped_and_the_hexapod_size_their_benchmarks() {
        let quadruped = BenchRobot::load(None).unwrap();
        assert_eq!((quadruped.motors(), quadruped.layout().state_dim), (8, 26));
        assert_eq!(quadruped.standing_state.len(), 26);
        // Standing: the torso above the floor, upright (w of the quaternion near 1).
        assert!(quadruped.standing_state[2] > 0.2 && quadruped.standing_state[3] > 0.99);
        let asset = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml");
        let hexapod = BenchRobot::load(Some(&asset)).unwrap();
        assert_eq!((hexapod.motors(), hexapod.layout().state_dim), (12, 34));
        assert_eq!(
            (quadruped.name.as_str(), hexapod.name.as_str()),
            ("quadruped", "hexapod")
        );
        assert_eq!(hexapod.healthy().len(), 12);
        let missing = BenchRobot::load(Some(Path::new("no/such.xml"))).unwrap_err();
        assert!(
            format!("{missing:#}").contains("no/such.xml"),
            "{missing:#}"
        );
    }
}
