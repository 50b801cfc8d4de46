//! The TOML beside a robot's MJCF: what the MJCF cannot say. Motors are named, never numbered, so
//! the file stays right when actuators are reordered.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::RobotError;

/// The quadruped's sidecar, compiled into hobble beside its MJCF.
pub const EMBEDDED_QUADRUPED_SIDECAR: &str = include_str!("../../assets/quadruped.toml");

/// A robot's sidecar TOML (`assets/quadruped.toml` documents every key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSidecar {
    /// Where this sidecar was read from, for messages (not a key of the file).
    #[serde(skip)]
    pub source_name: String,
    /// The MJCF keyframe whose joint angles are the stand pose (the zero action's joint targets).
    #[serde(default = "default_stand_keyframe")]
    pub stand_keyframe: String,
    /// Joint-target change for an action of +-1, rad: one number for every motor, or a table by
    /// motor name.
    pub action_scale: PerMotor,
    /// The open-loop gait's legs (`sim::Gait`), each a hip and a knee motor by name and a phase
    /// in cycles; empty: the robot has no gait.
    #[serde(default)]
    pub gait: Vec<SidecarLeg>,
    /// The left-right mirror (`sim::mirror`): pairs of motors that trade places in the mirror
    /// image; a motor in no pair stays itself. Absent: the robot has no mirror image.
    #[serde(default)]
    pub mirror: Option<Vec<[String; 2]>>,
}

/// One leg of the gait, as the sidecar names it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SidecarLeg {
    /// The motor that swings the leg fore and aft.
    pub hip: String,
    /// The motor that shortens the leg.
    pub knee: String,
    /// When in the stride the leg swings, in cycles (0 <= phase < 1); legs with the same phase
    /// swing together.
    pub phase: f64,
}

fn default_stand_keyframe() -> String {
    "stand".into()
}

/// One number for every motor, or one per motor by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerMotor {
    All(f64),
    Each(BTreeMap<String, f64>),
}

impl RobotSidecar {
    /// Parses a sidecar; `source_name` names it in errors.
    pub fn parse(text: &str, source_name: &str) -> Result<Self, RobotError> {
        let mut sidecar: Self = toml::from_str(text).map_err(|e| RobotError::Sidecar {
            sidecar: source_name.to_string(),
            message: e.to_string(),
        })?;
        sidecar.source_name = source_name.to_string();
        Ok(sidecar)
    }

    /// Reads and parses a sidecar file.
    pub fn read(path: &Path) -> Result<Self, RobotError> {
        let source_name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| RobotError::Sidecar {
            sidecar: source_name.clone(),
            message: format!("cannot read it: {e}"),
        })?;
        Self::parse(&text, &source_name)
    }

    /// The quadruped's sidecar compiled into hobble.
    pub fn embedded_quadruped() -> Result<Self, RobotError> {
        Self::parse(
            EMBEDDED_QUADRUPED_SIDECAR,
            "the embedded assets/quadruped.toml",
        )
    }

    /// The action scale of each of `motors`, in their order. A table must name every motor and
    /// nothing else; every scale must be finite and positive.
    pub(super) fn action_scale_for(&self, motors: &[&str]) -> Result<Vec<f64>, RobotError> {
        let table = "action_scale";
        let scales: Vec<f64> = match &self.action_scale {
            PerMotor::All(scale) => vec![*scale; motors.len()],
            PerMotor::Each(by_name) => {
                if let Some(name) = by_name.keys().find(|name| !motors.contains(&name.as_str())) {
                    return Err(RobotError::UnknownMotor {
                        sidecar: self.source_name.clone(),
                        table: table.into(),
                        name: name.clone(),
                        motors: motors.join(", "),
                    });
                }
                motors
                    .iter()
                    .map(|motor| {
                        by_name
                            .get(*motor)
                            .copied()
                            .ok_or_else(|| RobotError::MissingMotor {
                                sidecar: self.source_name.clone(),
                                table: table.into(),
                                motor: motor.to_string(),
                            })
                    })
                    .collect::<Result<_, _>>()?
            }
        };
        if let Some((motor, &value)) = motors
            .iter()
            .zip(&scales)
            .find(|(_, v)| !(v.is_finite() && **v > 0.0))
        {
            return Err(RobotError::BadActionScale {
                sidecar: self.source_name.clone(),
                table: table.into(),
                motor: motor.to_string(),
                value,
            });
        }
        Ok(scales)
    }

    /// The index of motor `name` among `motors`, or the error naming `table` and the motors.
    fn motor_index(&self, table: &str, name: &str, motors: &[&str]) -> Result<usize, RobotError> {
        motors
            .iter()
            .position(|m| *m == name)
            .ok_or_else(|| RobotError::UnknownMotor {
                sidecar: self.source_name.clone(),
                table: table.into(),
                name: name.to_string(),
                motors: motors.join(", "),
            })
    }

    /// The mirror map as motor indices (which motor each motor becomes), when the sidecar has one:
    /// every name a motor, no motor in two pairs.
    pub(super) fn mirror_for(&self, motors: &[&str]) -> Result<Option<Vec<usize>>, RobotError> {
        let Some(pairs) = &self.mirror else {
            return Ok(None);
        };
        let mut map: Vec<usize> = (0..motors.len()).collect();
        let mut paired = std::collections::BTreeSet::new();
        for [left, right] in pairs {
            let mut index = |name: &String| {
                let index = self.motor_index("mirror", name, motors)?;
                if !paired.insert(index) {
                    return Err(RobotError::Sidecar {
                        sidecar: self.source_name.clone(),
                        message: format!("mirror: motor `{name}` is in more than one pair"),
                    });
                }
                Ok(index)
            };
            let (l, r) = (index(left)?, index(right)?);
            map[l] = r;
            map[r] = l;
        }
        Ok(Some(map))
    }

    /// The gait's legs as motor indices into `motors`. Every name must be a motor, no motor may
    /// serve two legs (or be a leg's hip and knee), and every phase must lie in [0, 1).
    pub(super) fn gait_for(&self, motors: &[&str]) -> Result<Vec<super::GaitLeg>, RobotError> {
        let mut used = std::collections::BTreeSet::new();
        let mut legs = Vec::with_capacity(self.gait.len());
        for leg in &self.gait {
            let (hip, knee) = (
                self.motor_index("gait", &leg.hip, motors)?,
                self.motor_index("gait", &leg.knee, motors)?,
            );
            for (motor, name) in [(hip, &leg.hip), (knee, &leg.knee)] {
                if !used.insert(motor) {
                    return Err(RobotError::Sidecar {
                        sidecar: self.source_name.clone(),
                        message: format!("gait: motor `{name}` serves more than one leg"),
                    });
                }
            }
            if !(0.0..1.0).contains(&leg.phase) {
                return Err(RobotError::Sidecar {
                    sidecar: self.source_name.clone(),
                    message: format!(
                        "gait: the leg of `{}` has phase {}; a phase is in cycles, 0 <= phase < 1",
                        leg.hip, leg.phase
                    ),
                });
            }
            legs.push(super::GaitLeg {
                hip,
                knee,
                phase: leg.phase,
            });
        }
        Ok(legs)
    }
}
