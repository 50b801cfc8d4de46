//! A legged robot as hobble sees it, read from its MJCF: the free-floating torso, the motors (one
//! torque actuator per hinge joint, in actuator order), and the sizes that follow from them, the
//! state layout and the damage vector's length. What an MJCF cannot say (which keyframe is the
//! stand pose, how far an action moves a joint target) comes from a small TOML beside it
//! ([`RobotSidecar`], e.g. `assets/quadruped.toml`), as do the open-loop gait's legs and the
//! left-right mirror.
//!
//! Issue 18 ("any legged robot from its MJCF"): the environment, the planner, the experiment
//! runner, `hobble evaluate`, the bus and the services, the renderer and the benchmarks take
//! their sizes and indices from this description; no quadruped constant is left outside
//! `assets/` (the unit tests' own knowledge of the quadruped, `test_robots`, is pinned against
//! this description by the tests below).
//!
//! No file or bus I/O beyond reading the sidecar lives here; [`RobotDescription::from_model`] takes
//! a compiled MuJoCo model.

mod sidecar;

use mujoco_rs::prelude::*;

pub use sidecar::{PerMotor, RobotSidecar, SidecarLeg, EMBEDDED_QUADRUPED_SIDECAR};

use crate::model::StateLayout;
use crate::sim::env::load_model;
use crate::sim::observation::{LIN_VEL, POS, QUAT};
use crate::sim::{SimError, StateSet};

/// Why an MJCF (with its sidecar) does not describe a robot hobble can drive. Every variant names
/// the element at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobotError {
    #[error("{source_name}: no joint is a free joint; hobble needs a free-floating torso (a <freejoint/> on a body directly under <worldbody>)")]
    NoFreeJoint { source_name: String },
    #[error("{source_name}: free joints {joints:?} make several floating bodies; hobble drives one robot with one free-floating torso")]
    SeveralFreeJoints {
        source_name: String,
        joints: Vec<String>,
    },
    #[error(
        "{source_name}: it has no actuators; hobble's motors are torque actuators on hinge joints"
    )]
    NoActuators { source_name: String },
    #[error("{source_name}: actuator #{index} has no name; motors are named by their actuators (damage specs, logs and the wire format use the names)")]
    UnnamedActuator { source_name: String, index: usize },
    #[error("{source_name}: actuator `{actuator}` drives a {transmission} instead of a joint; hobble's motors act on hinge joints")]
    NotAJointActuator {
        source_name: String,
        actuator: String,
        transmission: String,
    },
    #[error("{source_name}: actuator `{actuator}` drives joint `{joint}`, a {kind} joint; hobble's motors drive hinge joints")]
    NotAHinge {
        source_name: String,
        actuator: String,
        joint: String,
        kind: String,
    },
    #[error("{source_name}: actuators `{first}` and `{second}` both drive joint `{joint}`; one motor per joint")]
    SharedJoint {
        source_name: String,
        joint: String,
        first: String,
        second: String,
    },
    #[error("{source_name}: joint `{joint}` has no actuator; every joint but the torso's must be a motor's (the state holds one angle and one velocity per motor)")]
    PassiveJoint { source_name: String, joint: String },
    #[error("{source_name}: actuator `{actuator}` has gear {gear}; a motor needs a positive, finite torque scale")]
    BadGear {
        source_name: String,
        actuator: String,
        gear: f64,
    },
    #[error("{source_name}: no keyframe named `{keyframe}` (the sidecar's stand_keyframe); the stand pose comes from it")]
    MissingKeyframe {
        source_name: String,
        keyframe: String,
    },
    #[error("{source_name}: keyframe `{keyframe}` puts joint `{joint}` at {angle} rad: {reason}")]
    BadStandPose {
        source_name: String,
        keyframe: String,
        joint: String,
        angle: f64,
        reason: String,
    },
    #[error("{sidecar}: {table} names `{name}`, which is not a motor of the MJCF (its motors: {motors})")]
    UnknownMotor {
        sidecar: String,
        table: String,
        name: String,
        motors: String,
    },
    #[error("{sidecar}: {table} has no entry for motor `{motor}`")]
    MissingMotor {
        sidecar: String,
        table: String,
        motor: String,
    },
    #[error("{sidecar}: {table} for motor `{motor}` is {value}; it must be finite and positive")]
    BadActionScale {
        sidecar: String,
        table: String,
        motor: String,
        value: f64,
    },
    #[error("{sidecar}: {message}")]
    Sidecar { sidecar: String, message: String },
}

/// One motor: a torque actuator on a hinge joint.
#[derive(Debug, Clone, PartialEq)]
pub struct Motor {
    /// The actuator's name, which is the motor's name everywhere in hobble.
    pub name: String,
    /// The hinge joint it drives.
    pub joint: String,
    /// Index of the joint's angle in MuJoCo's `qpos`.
    pub qpos: usize,
    /// Index of the joint's degree of freedom in `qvel` and `qfrc_*`.
    pub dof: usize,
    /// Torque per unit of control.
    pub gear: f64,
    /// The joint's limits, rad, when it has them.
    pub range: Option<(f64, f64)>,
    /// A joint equality constraint on this joint alone, disabled in the MJCF: enabling it holds
    /// the joint, which is how a locked motor is simulated. `None`: this motor cannot be locked.
    pub lock_constraint: Option<usize>,
    /// Joint target for the zero action, rad (from the stand keyframe).
    pub stand: f64,
    /// Joint-target change for an action of +-1, rad (from the sidecar).
    pub action_scale: f64,
}

/// A legged robot: its torso and its motors, and the sizes that follow from them.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotDescription {
    /// Where it was read from, for messages.
    pub source_name: String,
    /// The body with the free joint.
    pub torso: String,
    /// The motors in actuator order, which is the order of actions, damage vectors and joint
    /// numbers in the state.
    pub motors: Vec<Motor>,
    /// Index of the stand keyframe among the MJCF's keyframes.
    pub stand_keyframe: usize,
    /// The open-loop gait's legs (from the sidecar); empty when the robot has none.
    pub gait: Vec<GaitLeg>,
    /// Which motor each motor becomes in the left-right mirror image (from the sidecar); `None`
    /// when the robot has no mirror symmetry.
    pub mirror: Option<Vec<usize>>,
}

/// One leg of the open-loop gait (`sim::Gait`): two motors and when in the stride they swing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaitLeg {
    /// Index of the motor that swings the leg fore and aft.
    pub hip: usize,
    /// Index of the motor that shortens the leg.
    pub knee: usize,
    /// Phase in cycles, in [0, 1).
    pub phase: f64,
}

/// Where the parts of a robot's state vector lie (the paper's state: torso position,
/// orientation quaternion, linear velocity, then every joint's angle, then every joint's
/// velocity; with [`StateSet::AngularVelocity`] the torso's angular velocity follows).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StateRanges {
    pub position: std::ops::Range<usize>,
    pub quaternion: std::ops::Range<usize>,
    pub linear_velocity: std::ops::Range<usize>,
    pub joint_angles: std::ops::Range<usize>,
    pub joint_velocities: std::ops::Range<usize>,
    /// Only in the model state of [`StateSet::AngularVelocity`].
    pub angular_velocity: std::ops::Range<usize>,
}

impl StateRanges {
    /// The ranges of a robot with `motors` motors: the torso's part is every robot's, the joints
    /// follow it.
    pub fn for_motors(motors: usize) -> Self {
        let (joints, n) = (LIN_VEL.end, motors);
        StateRanges {
            position: POS,
            quaternion: QUAT,
            linear_velocity: LIN_VEL,
            joint_angles: joints..joints + n,
            joint_velocities: joints + n..joints + 2 * n,
            angular_velocity: joints + 2 * n..joints + 2 * n + 3,
        }
    }

    /// Length of the model state of `set`.
    pub fn state_dim(&self, set: StateSet) -> usize {
        match set {
            StateSet::Paper => self.joint_velocities.end,
            StateSet::AngularVelocity => self.angular_velocity.end,
        }
    }
}

impl RobotDescription {
    /// Reads the robot from a compiled MJCF and its sidecar. `source_name` names the MJCF in
    /// errors.
    pub fn from_model(
        model: &MjModel,
        source_name: &str,
        sidecar: &RobotSidecar,
    ) -> Result<Self, RobotError> {
        let source = || source_name.to_string();
        let joint_name = |joint: usize| {
            model
                .id_to_name(MjtObjBase::mjOBJ_JOINT, joint)
                .map(str::to_string)
                .unwrap_or_else(|| format!("#{joint}"))
        };
        let body_name = |body: usize| {
            model
                .id_to_name(MjtObjBase::mjOBJ_BODY, body)
                .map(str::to_string)
                .unwrap_or_else(|| format!("#{body}"))
        };

        // The torso: exactly one free joint. (MuJoCo itself refuses a free joint below the top
        // level, so its body is a root body.)
        let joint_types = model.jnt_type();
        let free: Vec<usize> = (0..joint_types.len())
            .filter(|&j| joint_types[j] == MjtJoint::mjJNT_FREE)
            .collect();
        let torso_joint = match free.as_slice() {
            [] => {
                return Err(RobotError::NoFreeJoint {
                    source_name: source(),
                })
            }
            [joint] => *joint,
            several => {
                return Err(RobotError::SeveralFreeJoints {
                    source_name: source(),
                    joints: several.iter().map(|&j| joint_name(j)).collect(),
                })
            }
        };
        let torso_body = model.jnt_bodyid()[torso_joint] as usize;

        // The motors: every actuator, in order, a named torque source on its own hinge.
        let actuators = model.nu() as usize;
        if actuators == 0 {
            return Err(RobotError::NoActuators {
                source_name: source(),
            });
        }
        let mut driven_by: Vec<Option<String>> = vec![None; joint_types.len()];
        let mut motors = Vec::with_capacity(actuators);
        for index in 0..actuators {
            let name = model
                .id_to_name(MjtObjBase::mjOBJ_ACTUATOR, index)
                .filter(|name| !name.is_empty())
                .ok_or_else(|| RobotError::UnnamedActuator {
                    source_name: source(),
                    index,
                })?
                .to_string();
            let transmission = model.actuator_trntype()[index];
            if transmission != MjtTrn::mjTRN_JOINT {
                return Err(RobotError::NotAJointActuator {
                    source_name: source(),
                    actuator: name,
                    transmission: transmission_name(transmission).to_string(),
                });
            }
            let joint = model.actuator_trnid()[index][0] as usize;
            let kind = joint_types[joint];
            if kind != MjtJoint::mjJNT_HINGE {
                return Err(RobotError::NotAHinge {
                    source_name: source(),
                    actuator: name,
                    joint: joint_name(joint),
                    kind: joint_kind_name(kind).to_string(),
                });
            }
            if let Some(first) = driven_by[joint].replace(name.clone()) {
                return Err(RobotError::SharedJoint {
                    source_name: source(),
                    joint: joint_name(joint),
                    first,
                    second: name,
                });
            }
            let gear = model.actuator_gear()[index][0];
            if !(gear.is_finite() && gear > 0.0) {
                return Err(RobotError::BadGear {
                    source_name: source(),
                    actuator: name,
                    gear,
                });
            }
            let range = model.jnt_limited()[joint].then(|| {
                let [low, high] = model.jnt_range()[joint];
                (low, high)
            });
            motors.push(Motor {
                name,
                joint: joint_name(joint),
                qpos: model.jnt_qposadr()[joint] as usize,
                dof: model.jnt_dofadr()[joint] as usize,
                gear,
                range,
                lock_constraint: lock_constraint(model, joint),
                stand: 0.0,
                action_scale: 0.0,
            });
        }
        if let Some(joint) =
            (0..joint_types.len()).find(|&j| j != torso_joint && driven_by[j].is_none())
        {
            return Err(RobotError::PassiveJoint {
                source_name: source(),
                joint: joint_name(joint),
            });
        }

        // The stand pose: the joints' angles in the sidecar's keyframe.
        let keyframe = &sidecar.stand_keyframe;
        let stand_keyframe = model
            .name_to_id(MjtObjBase::mjOBJ_KEY, keyframe)
            .ok_or_else(|| RobotError::MissingKeyframe {
                source_name: source(),
                keyframe: keyframe.clone(),
            })?;
        let nq = model.nq() as usize;
        let key_qpos = &model.key_qpos()[stand_keyframe * nq..(stand_keyframe + 1) * nq];
        for motor in &mut motors {
            let angle = key_qpos[motor.qpos];
            let reason = if !angle.is_finite() {
                Some("not a finite angle".to_string())
            } else {
                motor
                    .range
                    .filter(|&(low, high)| !(low..=high).contains(&angle))
                    .map(|(low, high)| format!("outside the joint's range [{low}, {high}]"))
            };
            if let Some(reason) = reason {
                return Err(RobotError::BadStandPose {
                    source_name: source(),
                    keyframe: keyframe.clone(),
                    joint: motor.joint.clone(),
                    angle,
                    reason,
                });
            }
            motor.stand = angle;
        }

        let names: Vec<&str> = motors.iter().map(|m| m.name.as_str()).collect();
        let scales = sidecar.action_scale_for(&names)?;
        let gait = sidecar.gait_for(&names)?;
        let mirror = sidecar.mirror_for(&names)?;
        for (motor, scale) in motors.iter_mut().zip(scales) {
            motor.action_scale = scale;
        }

        Ok(Self {
            source_name: source_name.to_string(),
            torso: body_name(torso_body),
            motors,
            stand_keyframe,
            gait,
            mirror,
        })
    }

    /// The shipped quadruped: `assets/quadruped.xml` (compiled into hobble) with
    /// `assets/quadruped.toml`.
    pub fn quadruped() -> Result<Self, SimError> {
        let (model, source_name) = load_model(None)?;
        let sidecar = RobotSidecar::embedded_quadruped()?;
        Ok(Self::from_model(&model, &source_name, &sidecar)?)
    }

    /// Number of motors: the action's and the damage vector's length.
    pub fn motor_count(&self) -> usize {
        self.motors.len()
    }

    /// The motors' names in order.
    pub fn motor_names(&self) -> Vec<&str> {
        self.motors.iter().map(|m| m.name.as_str()).collect()
    }

    /// Where each part of the state lies.
    pub fn state_ranges(&self) -> StateRanges {
        StateRanges::for_motors(self.motor_count())
    }

    /// Length of the model state of `set`.
    pub fn state_dim(&self, set: StateSet) -> usize {
        self.state_ranges().state_dim(set)
    }

    /// How this robot's state becomes model input: the torso's x and y are left out (walking on
    /// flat ground does not depend on where the robot is) and the quaternion is renormalised
    /// after each prediction; one damage number per motor.
    pub fn state_layout(&self, set: StateSet) -> StateLayout {
        let ranges = self.state_ranges();
        StateLayout {
            state_dim: self.state_dim(set),
            action_dim: self.motor_count(),
            context_dim: self.motor_count(),
            dropped_inputs: vec![ranges.position.start, ranges.position.start + 1],
            quaternion: Some(ranges.quaternion.start),
        }
    }
}

/// The joint equality constraint that holds `joint` alone (no second joint), disabled at load.
fn lock_constraint(model: &MjModel, joint: usize) -> Option<usize> {
    let types = model.eq_type();
    (0..types.len()).find(|&eq| {
        types[eq] == MjtEq::mjEQ_JOINT
            && model.eq_obj1id()[eq] as usize == joint
            && model.eq_obj2id()[eq] < 0
            && !model.eq_active0()[eq]
    })
}

fn joint_kind_name(kind: MjtJoint) -> &'static str {
    match kind {
        MjtJoint::mjJNT_FREE => "free",
        MjtJoint::mjJNT_BALL => "ball",
        MjtJoint::mjJNT_SLIDE => "slide",
        MjtJoint::mjJNT_HINGE => "hinge",
    }
}

fn transmission_name(transmission: MjtTrn) -> &'static str {
    match transmission {
        MjtTrn::mjTRN_JOINT => "joint",
        MjtTrn::mjTRN_JOINTINPARENT => "joint in its parent's frame",
        MjtTrn::mjTRN_TENDON => "tendon",
        MjtTrn::mjTRN_SITE => "site",
        MjtTrn::mjTRN_BODY => "body (adhesion)",
        MjtTrn::mjTRN_SLIDERCRANK => "slider-crank",
        MjtTrn::mjTRN_SO3 => "ball joint's orientation (so3)",
        MjtTrn::mjTRN_UNDEFINED => "undefined transmission",
    }
}

#[cfg(test)]
mod tests;
