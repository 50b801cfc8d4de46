//! Bytes from the bus are untrusted: [`decode`] checks the protobuf and the schema version, and the
//! `*_of` functions check dimensions, finiteness and ranges before anything reaches the simulator,
//! the planner or the replay set. Every refusal is a [`BusError`] with a short [`BusError::reason`]
//! that services count per topic.

use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;

use super::proto;
use super::SCHEMA_VERSION;
use crate::identify::DamageEstimate;
use crate::model::StateLayout;
use crate::plan::reward::{DeadJointReward, Objective, RewardSpec};
use crate::plan::PlannedRobot;
use crate::robot::{GaitLeg, RobotDescription, StateRanges};
use crate::sim::mirror::Mirror;
use crate::sim::observation::{LIN_VEL, POS, QUAT};
use crate::sim::{Damage, MotorFault, Observation, StateSet};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BusError {
    #[error("malformed protobuf: {0}")]
    Malformed(String),
    #[error("message has no header")]
    MissingHeader,
    #[error("schema version {got}; this build speaks version {expected}")]
    SchemaVersion { got: u32, expected: u32 },
    #[error("`{field}` has {got} values, expected {expected}")]
    Dimension {
        field: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("`{field}[{index}]` is {value}: values must be finite")]
    NotFinite {
        field: &'static str,
        index: usize,
        value: f64,
    },
    #[error("message is for robot `{got}`, this is robot `{expected}`")]
    WrongRobot { got: String, expected: String },
    #[error("unknown motor {motor}: the robot has motors 0..{max}", max = motors.saturating_sub(1))]
    UnknownMotor { motor: u32, motors: usize },
    #[error("{0}")]
    Invalid(String),
}

impl BusError {
    /// A stable label for counters: `malformed`, `schema_version`, `dimension`, ...
    pub fn reason(&self) -> &'static str {
        match self {
            BusError::Malformed(_) => "malformed",
            BusError::MissingHeader => "missing_header",
            BusError::SchemaVersion { .. } => "schema_version",
            BusError::Dimension { .. } => "dimension",
            BusError::NotFinite { .. } => "not_finite",
            BusError::WrongRobot { .. } => "wrong_robot",
            BusError::UnknownMotor { .. } => "unknown_motor",
            BusError::Invalid(_) => "invalid",
        }
    }
}

/// A message with hobble's header.
pub trait Versioned: Message + Default {
    fn header(&self) -> Option<&proto::Header>;
}

macro_rules! versioned {
    ($($t:ty),*) => {$(
        impl Versioned for $t {
            fn header(&self) -> Option<&proto::Header> {
                self.header.as_ref()
            }
        }
    )*};
}
versioned!(
    proto::State,
    proto::Action,
    proto::Transition,
    proto::DamageEvent,
    proto::DamageEstimate,
    proto::FaultCommand,
    proto::FaultReply,
    proto::RewardSpec,
    proto::ModelUpdate,
    proto::ServiceStats,
    proto::RobotSpec
);

/// Decodes a message and checks its schema version.
pub fn decode<M: Versioned>(bytes: &[u8]) -> Result<M, BusError> {
    let message = M::decode(bytes).map_err(|e| BusError::Malformed(e.to_string()))?;
    let header = message.header().ok_or(BusError::MissingHeader)?;
    if header.schema_version != SCHEMA_VERSION {
        return Err(BusError::SchemaVersion {
            got: header.schema_version,
            expected: SCHEMA_VERSION,
        });
    }
    Ok(message)
}

pub fn unix_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// Headers for one publisher: its source name and a sequence that increases by one per message.
#[derive(Debug, Clone)]
pub struct Stamper {
    source: String,
    next: u64,
}

impl Stamper {
    pub fn new(source: impl Into<String>) -> Self {
        Self {
            source: source.into(),
            next: 0,
        }
    }

    /// Continues at `sequence` (e.g. the sim's step counter).
    pub fn header_at(&mut self, sequence: u64) -> proto::Header {
        self.next = sequence + 1;
        proto::Header {
            schema_version: SCHEMA_VERSION,
            stamp_unix_ns: unix_ns(),
            sequence,
            source: self.source.clone(),
        }
    }

    pub fn header(&mut self) -> proto::Header {
        let sequence = self.next;
        self.header_at(sequence)
    }
}

fn finite_exact(field: &'static str, values: &[f64], expected: usize) -> Result<(), BusError> {
    if values.len() != expected {
        return Err(BusError::Dimension {
            field,
            got: values.len(),
            expected,
        });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(BusError::NotFinite {
            field,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

/// Checks that a message addressed to a robot is for `expected`.
pub fn check_robot(got: &str, expected: &str) -> Result<(), BusError> {
    if got == expected {
        Ok(())
    } else {
        Err(BusError::WrongRobot {
            got: got.into(),
            expected: expected.into(),
        })
    }
}

/// The sim's answer on `hobble/<robot>/spec`: the robot its asset describes.
pub fn robot_spec_message(
    header: proto::Header,
    robot: &str,
    description: &RobotDescription,
) -> proto::RobotSpec {
    proto::RobotSpec {
        header: Some(header),
        robot_id: robot.into(),
        source: description.source_name.clone(),
        torso: description.torso.clone(),
        motor_names: description.motors.iter().map(|m| m.name.clone()).collect(),
        state_dim: description.state_dim(StateSet::Paper) as u32,
        stand_pose: description.motors.iter().map(|m| m.stand).collect(),
        action_scale: description.motors.iter().map(|m| m.action_scale).collect(),
        gait: description
            .gait
            .iter()
            .map(|leg| proto::GaitLeg {
                hip: leg.hip as u32,
                knee: leg.knee as u32,
                phase: leg.phase,
            })
            .collect(),
        mirror: description
            .mirror
            .iter()
            .flatten()
            .map(|&m| m as u32)
            .collect(),
    }
}

/// A robot as a client needs it from its RobotSpec: the motors' names in order and the state's
/// length, checked against each other.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotShape {
    pub robot_id: String,
    pub source: String,
    pub motor_names: Vec<String>,
    /// The paper's model state: 10 + 2 x motors.
    pub state_dim: usize,
    /// The open-loop gait's legs (the planner's `trot` prior); empty: none.
    pub gait: Vec<GaitLeg>,
    /// Which motor each motor becomes in the left-right mirror image; `None`: no mirror.
    pub mirror: Option<Vec<usize>>,
}

impl RobotShape {
    pub fn motors(&self) -> usize {
        self.motor_names.len()
    }

    /// What a planner needs of this robot.
    pub fn planned(&self) -> PlannedRobot {
        PlannedRobot {
            name: format!("robot `{}` ({})", self.robot_id, self.source),
            motors: self.motors(),
            gait: self.gait.clone(),
            mirror: self.mirror.clone(),
        }
    }

    /// Whether a dynamics model of `layout` predicts this robot: its state, action and damage
    /// vector lengths, or what differs.
    pub fn check_model(&self, layout: &StateLayout) -> Result<(), String> {
        let expected = (self.state_dim, self.motors(), self.motors());
        let got = (layout.state_dim, layout.action_dim, layout.context_dim);
        if got == expected {
            return Ok(());
        }
        Err(format!(
            "the model predicts {} state / {} action / {} damage numbers; robot `{}` ({}, {} motors) has {} / {} / {}",
            got.0, got.1, got.2, self.robot_id, self.source, self.motors(), expected.0, expected.1, expected.2
        ))
    }
}

/// The robot in a RobotSpec, with every field checked: named, distinct motors, a state of
/// 10 + 2 x motors numbers, and a finite stand pose and positive action scale per motor.
pub fn robot_spec_of(message: &proto::RobotSpec) -> Result<RobotShape, BusError> {
    let names = &message.motor_names;
    if names.is_empty() {
        return Err(BusError::Invalid("a robot spec with no motors".into()));
    }
    for (index, name) in names.iter().enumerate() {
        if name.is_empty() || name.len() > 64 {
            return Err(BusError::Invalid(format!(
                "motor {index}'s name must have 1 to 64 characters"
            )));
        }
        if names[..index].contains(name) {
            return Err(BusError::Invalid(format!("two motors are named `{name}`")));
        }
    }
    let motors = names.len();
    let state_dim = StateRanges::for_motors(motors).state_dim(StateSet::Paper);
    if message.state_dim as usize != state_dim {
        return Err(BusError::Dimension {
            field: "state_dim",
            got: message.state_dim as usize,
            expected: state_dim,
        });
    }
    finite_exact("stand_pose", &message.stand_pose, motors)?;
    finite_exact("action_scale", &message.action_scale, motors)?;
    if let Some(index) = message.action_scale.iter().position(|&s| s <= 0.0) {
        return Err(BusError::Invalid(format!(
            "`action_scale[{index}]` is {}: it must be positive",
            message.action_scale[index]
        )));
    }
    let mut gait = Vec::with_capacity(message.gait.len());
    let mut used = vec![false; motors];
    for (index, leg) in message.gait.iter().enumerate() {
        for motor in [leg.hip, leg.knee] {
            let motor = motor as usize;
            if motor >= motors {
                return Err(BusError::UnknownMotor {
                    motor: motor as u32,
                    motors,
                });
            }
            if std::mem::replace(&mut used[motor], true) {
                return Err(BusError::Invalid(format!(
                    "`gait[{index}]`: motor {motor} serves more than one leg"
                )));
            }
        }
        if !(0.0..1.0).contains(&leg.phase) {
            return Err(BusError::Invalid(format!(
                "`gait[{index}].phase` is {}: a phase is in cycles, 0 <= phase < 1",
                leg.phase
            )));
        }
        gait.push(GaitLeg {
            hip: leg.hip as usize,
            knee: leg.knee as usize,
            phase: leg.phase,
        });
    }
    let mirror = if message.mirror.is_empty() {
        None
    } else {
        let map: Vec<usize> = message.mirror.iter().map(|&m| m as usize).collect();
        Mirror::of_motors(map.clone())
            .map_err(|why| BusError::Invalid(format!("`mirror`: {why}")))?;
        if map.len() != motors {
            return Err(BusError::Dimension {
                field: "mirror",
                got: map.len(),
                expected: motors,
            });
        }
        Some(map)
    };
    Ok(RobotShape {
        robot_id: message.robot_id.clone(),
        source: message.source.clone(),
        motor_names: names.clone(),
        state_dim,
        gait,
        mirror,
    })
}

/// What the sim knows besides the observation when it publishes a state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateMeta {
    pub sim_time_s: f64,
    pub episode: u64,
    pub episode_step: u64,
    pub fallen: bool,
}

pub fn state_message(
    header: proto::Header,
    robot: &str,
    observation: &Observation,
    meta: StateMeta,
) -> proto::State {
    let s = &observation.state;
    proto::State {
        header: Some(header),
        robot_id: robot.into(),
        sim_time_s: meta.sim_time_s,
        episode: meta.episode,
        episode_step: meta.episode_step,
        position: s[POS].to_vec(),
        orientation_wxyz: s[QUAT].to_vec(),
        linear_velocity: s[LIN_VEL].to_vec(),
        joint_positions: s[observation.ranges().joint_angles].to_vec(),
        joint_velocities: s[observation.ranges().joint_velocities].to_vec(),
        damage: observation.damage.to_vec(),
        fallen: meta.fallen,
        angular_velocity: observation
            .angular_velocity
            .map_or_else(Vec::new, |omega| omega.to_vec()),
    }
}

/// Most motors a message may carry: bounds what a hostile sender can make a receiver allocate
/// (and no legged robot comes near it).
pub const MAX_MOTORS: usize = 256;

/// The motor count a message's damage vector gives (`what`: the message, for the error).
fn motor_count_of(damage: &[f64], what: &str) -> Result<usize, BusError> {
    let motors = damage.len();
    if motors == 0 || motors > MAX_MOTORS {
        return Err(BusError::Invalid(format!(
            "`damage` has {motors} entries: {what} carries one per motor, 1 to {MAX_MOTORS}"
        )));
    }
    Ok(motors)
}

/// The observation in a State, with every field checked. A State carries its robot's motor count
/// (one damage number, joint angle and joint velocity per motor, every list as long); a receiver
/// that knows its robot checks the count against it ([`Observation::motor_count`]).
pub fn observation_of(message: &proto::State) -> Result<Observation, BusError> {
    let motors = motor_count_of(&message.damage, "a state")?;
    let ranges = StateRanges::for_motors(motors);
    let mut state = vec![0.0; ranges.joint_velocities.end];
    for (field, values, range) in [
        ("position", &message.position, POS),
        ("orientation_wxyz", &message.orientation_wxyz, QUAT),
        ("linear_velocity", &message.linear_velocity, LIN_VEL),
        (
            "joint_positions",
            &message.joint_positions,
            ranges.joint_angles,
        ),
        (
            "joint_velocities",
            &message.joint_velocities,
            ranges.joint_velocities,
        ),
    ] {
        finite_exact(field, values, range.len())?;
        state[range].copy_from_slice(values);
    }
    let norm: f64 = message
        .orientation_wxyz
        .iter()
        .map(|v| v * v)
        .sum::<f64>()
        .sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(BusError::Invalid(format!(
            "orientation_wxyz has norm {norm:.4}, expected a unit quaternion"
        )));
    }
    let damage = damage_vector_of("damage", &message.damage, motors)?;
    // Optional: a sender that does not observe it sends none.
    let angular_velocity = if message.angular_velocity.is_empty() {
        None
    } else {
        finite_exact("angular_velocity", &message.angular_velocity, 3)?;
        let omega = &message.angular_velocity;
        Some([omega[0], omega[1], omega[2]])
    };
    Ok(Observation {
        state,
        damage,
        angular_velocity,
    })
}

/// A damage vector of `motors` entries, each finite and in [0, 1].
fn damage_vector_of(
    field: &'static str,
    values: &[f64],
    motors: usize,
) -> Result<Vec<f64>, BusError> {
    finite_exact(field, values, motors)?;
    if let Some(i) = values.iter().position(|v| !(0.0..=1.0).contains(v)) {
        return Err(BusError::Invalid(format!(
            "`{field}[{i}]` is {}: damage entries lie in [0, 1]",
            values[i]
        )));
    }
    Ok(values.to_vec())
}

/// The commands of an Action for a robot with `motors` motors, checked: one finite number per
/// motor (the sim clamps them into [-1, 1]).
pub fn commands_of(message: &proto::Action, motors: usize) -> Result<Vec<f64>, BusError> {
    finite_exact("commands", &message.commands, motors)?;
    Ok(message.commands.clone())
}

/// A checked Transition: (state, action, next state) as the replay set stores them.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedTransition {
    pub robot: String,
    pub episode: u64,
    pub step: u64,
    pub state: Observation,
    pub action: Vec<f64>,
    pub next: Observation,
}

impl CheckedTransition {
    /// The robot's motor count (the action's and each damage vector's length).
    pub fn motor_count(&self) -> usize {
        self.action.len()
    }
}

pub fn transition_of(message: &proto::Transition) -> Result<CheckedTransition, BusError> {
    let state_msg = message
        .state
        .as_ref()
        .ok_or_else(|| BusError::Invalid("transition without `state`".into()))?;
    let next_msg = message
        .next_state
        .as_ref()
        .ok_or_else(|| BusError::Invalid("transition without `next_state`".into()))?;
    let state = observation_of(state_msg)?;
    let next = observation_of(next_msg)?;
    let motors = state.motor_count();
    finite_exact("next_state.damage", &next.damage, motors)?;
    finite_exact("action", &message.action, motors)?;
    if state_msg.episode != next_msg.episode {
        return Err(BusError::Invalid(
            "transition crosses an episode boundary".into(),
        ));
    }
    Ok(CheckedTransition {
        robot: message.robot_id.clone(),
        episode: state_msg.episode,
        step: state_msg.episode_step,
        state,
        action: message.action.clone(),
        next,
    })
}

/// What a FaultCommand asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultChange {
    Break {
        motor: usize,
        fault: MotorFault,
    },
    /// `None`: every motor.
    Heal {
        motor: Option<usize>,
    },
}

impl FaultChange {
    pub fn apply(self, damage: &Damage) -> Damage {
        let mut next = damage.clone();
        match self {
            FaultChange::Break { motor, fault } => next
                .set(motor, Some(fault))
                .expect("set checks only the weak factor, which fault_of checked"),
            FaultChange::Heal { motor: Some(motor) } => {
                next.set(motor, None).expect("healing checks nothing")
            }
            FaultChange::Heal { motor: None } => next = Damage::none(),
        }
        next
    }
}

/// What a FaultCommand for a robot with `motors` motors asks for, checked.
pub fn fault_of(message: &proto::FaultCommand, motors: usize) -> Result<FaultChange, BusError> {
    let motor = match message.motor {
        Some(m) if m as usize >= motors => return Err(BusError::UnknownMotor { motor: m, motors }),
        m => m.map(|m| m as usize),
    };
    let mode = proto::FaultMode::try_from(message.mode)
        .map_err(|_| BusError::Invalid(format!("unknown fault mode {}", message.mode)))?;
    let needs_motor = || {
        motor.ok_or_else(|| {
            BusError::Invalid(format!("fault mode {} needs a motor", mode.as_str_name()))
        })
    };
    Ok(match mode {
        proto::FaultMode::Unspecified => {
            return Err(BusError::Invalid(
                "fault mode is unset (dead, locked, weak or heal)".into(),
            ))
        }
        proto::FaultMode::Dead => FaultChange::Break {
            motor: needs_motor()?,
            fault: MotorFault::Dead,
        },
        proto::FaultMode::Locked => FaultChange::Break {
            motor: needs_motor()?,
            fault: MotorFault::Locked,
        },
        proto::FaultMode::Weak => {
            let k = message.weak_factor;
            if !(k > 0.0 && k < 1.0) {
                return Err(BusError::Invalid(format!(
                    "weak_factor is {k}: a weak motor keeps a fraction in (0, 1) of its torque"
                )));
            }
            FaultChange::Break {
                motor: needs_motor()?,
                fault: MotorFault::Weak(k),
            }
        }
        proto::FaultMode::Heal => FaultChange::Heal { motor },
    })
}

pub fn fault_command(
    header: proto::Header,
    robot: &str,
    change: FaultChange,
) -> proto::FaultCommand {
    let (motor, mode, weak_factor) = match change {
        FaultChange::Break { motor, fault } => {
            let (mode, k) = mode_of(fault);
            (Some(motor as u32), mode, k)
        }
        FaultChange::Heal { motor } => (motor.map(|m| m as u32), proto::FaultMode::Heal, 0.0),
    };
    proto::FaultCommand {
        header: Some(header),
        robot_id: robot.into(),
        motor,
        mode: mode as i32,
        weak_factor,
    }
}

fn mode_of(fault: MotorFault) -> (proto::FaultMode, f64) {
    match fault {
        MotorFault::Dead => (proto::FaultMode::Dead, 0.0),
        MotorFault::Locked => (proto::FaultMode::Locked, 0.0),
        MotorFault::Weak(k) => (proto::FaultMode::Weak, k),
    }
}

/// The broken motors of `damage`, as DamageEvent lists them (`names`: the robot's motors).
pub fn motor_statuses(damage: &Damage, names: &[&str]) -> Vec<proto::MotorStatus> {
    damage
        .faults()
        .map(|(motor, fault)| {
            let (mode, weak_factor) = mode_of(fault);
            proto::MotorStatus {
                motor: motor as u32,
                name: names.get(motor).copied().unwrap_or_default().into(),
                mode: mode as i32,
                weak_factor,
            }
        })
        .collect()
}

/// The damage a DamageEvent describes, rebuilt from its fault list; its damage vector gives the
/// robot's motor count.
pub fn damage_of(message: &proto::DamageEvent) -> Result<Damage, BusError> {
    let motors = motor_count_of(&message.damage, "a damage event")?;
    damage_vector_of("damage", &message.damage, motors)?;
    let mut damage = Damage::none();
    for status in &message.faults {
        if status.motor as usize >= motors {
            return Err(BusError::UnknownMotor {
                motor: status.motor,
                motors,
            });
        }
        let fault = match proto::FaultMode::try_from(status.mode) {
            Ok(proto::FaultMode::Dead) => MotorFault::Dead,
            Ok(proto::FaultMode::Locked) => MotorFault::Locked,
            Ok(proto::FaultMode::Weak) => MotorFault::Weak(status.weak_factor),
            _ => {
                return Err(BusError::Invalid(format!(
                    "motor {} has fault mode {}",
                    status.motor, status.mode
                )))
            }
        };
        damage
            .set(status.motor as usize, Some(fault))
            .map_err(|e| BusError::Invalid(e.to_string()))?;
    }
    Ok(damage)
}

/// What a planner's estimator says about the robot, as it goes on the bus.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimateMeta {
    pub state_sequence: u64,
    pub since_change_s: f64,
    pub model_version: u64,
}

pub fn damage_estimate_message(
    header: proto::Header,
    robot: &str,
    estimate: &DamageEstimate,
    meta: EstimateMeta,
) -> proto::DamageEstimate {
    proto::DamageEstimate {
        header: Some(header),
        robot_id: robot.into(),
        damage: estimate.vector.iter().map(|&v| v as f64).collect(),
        spec: Damage::from_health_vector(
            &estimate
                .vector
                .iter()
                .map(|&v| v as f64)
                .collect::<Vec<_>>(),
        )
        .to_string(),
        motor_damage: estimate.motor_damage.clone(),
        margin_nats: estimate.margin,
        since_change_s: meta.since_change_s,
        changed: estimate.changed,
        state_sequence: meta.state_sequence,
        window_fill: estimate.window_fill as u32,
        model_version: meta.model_version,
    }
}

/// The estimated damage vector of a DamageEstimate, checked like a State's.
pub fn estimated_damage_of(message: &proto::DamageEstimate) -> Result<Vec<f64>, BusError> {
    let motors = motor_count_of(&message.damage, "a damage estimate")?;
    damage_vector_of("damage", &message.damage, motors)
}

pub fn reward_message(header: proto::Header, robot: &str, spec: &RewardSpec) -> proto::RewardSpec {
    let (objective, heading_deg, speed) = match spec.objective {
        Objective::ForwardVelocity => (proto::Objective::ForwardVelocity, 0.0, 0.0),
        Objective::HeadingVelocity { heading_deg } => {
            (proto::Objective::HeadingVelocity, heading_deg, 0.0)
        }
        Objective::TargetSpeed { speed, heading_deg } => {
            (proto::Objective::TargetSpeed, heading_deg, speed)
        }
    };
    proto::RewardSpec {
        header: Some(header),
        robot_id: robot.into(),
        objective: objective as i32,
        heading_deg,
        speed,
        control_cost: spec.control_cost,
        tilt_cost: spec.tilt_cost,
        height_target: spec.height_target,
        height_cost: spec.height_cost,
        heading_cost: spec.heading_cost,
        fall_penalty: spec.fall_penalty,
        fall_height: Some(spec.fall_height),
        fall_tilt_deg: Some(spec.fall_tilt_deg),
        dead_knee_height_target: spec.dead_knee.as_ref().and_then(|d| d.height_target),
        dead_knee_heading_cost: spec.dead_knee.as_ref().and_then(|d| d.heading_cost),
        dead_knee_fall_tilt_deg: spec.dead_knee.as_ref().and_then(|d| d.fall_tilt_deg),
        dead_hip_height_target: spec.dead_hip.as_ref().and_then(|d| d.height_target),
        dead_hip_heading_cost: spec.dead_hip.as_ref().and_then(|d| d.heading_cost),
        dead_hip_fall_tilt_deg: spec.dead_hip.as_ref().and_then(|d| d.fall_tilt_deg),
    }
}

/// A dead joint's keys as the message carries them: `None` when none is set.
fn dead_joint_keys(
    height_target: Option<f64>,
    heading_cost: Option<f64>,
    fall_tilt_deg: Option<f64>,
) -> Option<DeadJointReward> {
    let keys = DeadJointReward {
        height_target,
        heading_cost,
        fall_tilt_deg,
    };
    (keys != DeadJointReward::default()).then_some(keys)
}

pub fn reward_spec_of(message: &proto::RewardSpec) -> Result<RewardSpec, BusError> {
    let objective = match proto::Objective::try_from(message.objective) {
        Ok(proto::Objective::ForwardVelocity) => Objective::ForwardVelocity,
        Ok(proto::Objective::HeadingVelocity) => Objective::HeadingVelocity {
            heading_deg: message.heading_deg,
        },
        Ok(proto::Objective::TargetSpeed) => Objective::TargetSpeed {
            speed: message.speed,
            heading_deg: message.heading_deg,
        },
        _ => {
            return Err(BusError::Invalid(format!(
                "unknown or unset reward objective {}",
                message.objective
            )))
        }
    };
    let defaults = RewardSpec::default();
    let spec = RewardSpec {
        objective,
        control_cost: message.control_cost,
        tilt_cost: message.tilt_cost,
        height_target: message.height_target,
        height_cost: message.height_cost,
        dead_knee: dead_joint_keys(
            message.dead_knee_height_target,
            message.dead_knee_heading_cost,
            message.dead_knee_fall_tilt_deg,
        ),
        dead_hip: dead_joint_keys(
            message.dead_hip_height_target,
            message.dead_hip_heading_cost,
            message.dead_hip_fall_tilt_deg,
        ),
        heading_cost: message.heading_cost,
        fall_penalty: message.fall_penalty,
        fall_height: message.fall_height.unwrap_or(defaults.fall_height),
        fall_tilt_deg: message.fall_tilt_deg.unwrap_or(defaults.fall_tilt_deg),
    };
    spec.validate().map_err(BusError::Invalid)?;
    Ok(spec)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{EnvConfig, RobotEnv};
    use crate::test_robots::{QUADRUPED_MOTORS, QUADRUPED_MOTOR_NAMES};

    fn header() -> proto::Header {
        Stamper::new("test").header()
    }

    #[test]
    fn a_state_survives_the_round_trip_and_bad_states_are_named() {
        let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
        let observation = env.reset(1);
        let meta = StateMeta {
            sim_time_s: 0.0,
            episode: 0,
            episode_step: 0,
            fallen: false,
        };
        let message = state_message(header(), "r0", &observation, meta);
        let decoded: proto::State = decode(&message.encode_to_vec()).unwrap();
        assert_eq!(observation_of(&decoded).unwrap(), observation);

        let mut short = message.clone();
        short.joint_positions.pop();
        assert_eq!(
            observation_of(&short),
            Err(BusError::Dimension {
                field: "joint_positions",
                got: 7,
                expected: 8
            })
        );
        let mut nan = message.clone();
        nan.linear_velocity[1] = f64::NAN;
        assert_eq!(observation_of(&nan).unwrap_err().reason(), "not_finite");
        // The angular velocity is optional, but when sent it is 3 finite numbers.
        assert!(observation.angular_velocity.is_some());
        let mut without = message.clone();
        without.angular_velocity.clear();
        assert_eq!(observation_of(&without).unwrap().angular_velocity, None);
        let mut two = message.clone();
        two.angular_velocity.pop();
        assert_eq!(
            observation_of(&two),
            Err(BusError::Dimension {
                field: "angular_velocity",
                got: 2,
                expected: 3
            })
        );
        let mut spin_nan = message.clone();
        spin_nan.angular_velocity[2] = f64::INFINITY;
        assert_eq!(
            observation_of(&spin_nan).unwrap_err().reason(),
            "not_finite"
        );
        let mut old = message;
        old.header.as_mut().unwrap().schema_version = 0;
        assert_eq!(
            decode::<proto::State>(&old.encode_to_vec()),
            Err(BusError::SchemaVersion {
                got: 0,
                expected: 1
            })
        );
    }

    #[test]
    fn garbage_bytes_are_an_error_not_a_panic() {
        let mut seed = 7u64;
        for len in 0..200 {
            let bytes: Vec<u8> = (0..len)
                .map(|_| {
                    seed = seed
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (seed >> 56) as u8
                })
                .collect();
            // Each decode either fails with a reason or yields a message that the checks refuse.
            if let Ok(state) = decode::<proto::State>(&bytes) {
                assert!(observation_of(&state).is_err());
            }
            if let Ok(action) = decode::<proto::Action>(&bytes) {
                assert!(commands_of(&action, QUADRUPED_MOTORS).is_err());
            }
            let _ = decode::<proto::FaultCommand>(&bytes).map(|f| fault_of(&f, QUADRUPED_MOTORS));
        }
        assert_eq!(decode::<proto::Action>(&[]), Err(BusError::MissingHeader));
    }

    #[test]
    fn fault_commands_are_checked() {
        let cmd = |motor: Option<u32>, mode: proto::FaultMode, k: f64| proto::FaultCommand {
            header: Some(header()),
            robot_id: "r0".into(),
            motor,
            mode: mode as i32,
            weak_factor: k,
        };
        assert_eq!(
            fault_of(&cmd(Some(3), proto::FaultMode::Dead, 0.0), QUADRUPED_MOTORS),
            Ok(FaultChange::Break {
                motor: 3,
                fault: MotorFault::Dead
            })
        );
        assert_eq!(
            fault_of(&cmd(Some(8), proto::FaultMode::Dead, 0.0), QUADRUPED_MOTORS),
            Err(BusError::UnknownMotor {
                motor: 8,
                motors: 8
            })
        );
        assert!(fault_of(&cmd(None, proto::FaultMode::Locked, 0.0), QUADRUPED_MOTORS).is_err());
        assert!(fault_of(&cmd(Some(1), proto::FaultMode::Weak, 1.5), QUADRUPED_MOTORS).is_err());
        assert!(fault_of(
            &cmd(Some(1), proto::FaultMode::Unspecified, 0.0),
            QUADRUPED_MOTORS
        )
        .is_err());
        assert_eq!(
            fault_of(&cmd(None, proto::FaultMode::Heal, 0.0), QUADRUPED_MOTORS),
            Ok(FaultChange::Heal { motor: None })
        );
        let damaged = FaultChange::Break {
            motor: 5,
            fault: MotorFault::Weak(0.5),
        }
        .apply(&Damage::none());
        assert_eq!(damaged.health_vector(QUADRUPED_MOTORS)[5], 0.5);
        let event = proto::DamageEvent {
            header: Some(header()),
            damage: damaged.health_vector(QUADRUPED_MOTORS),
            faults: motor_statuses(&damaged, &QUADRUPED_MOTOR_NAMES),
            ..Default::default()
        };
        assert_eq!(damage_of(&event).unwrap(), damaged);
        assert!(FaultChange::Heal { motor: None }
            .apply(&damaged)
            .is_healthy());
    }

    #[test]
    fn reward_specs_round_trip_and_nan_is_refused() {
        let spec = RewardSpec::heading(90.0);
        assert_eq!(
            reward_spec_of(&reward_message(header(), "r0", &spec)).unwrap(),
            spec
        );
        let walking = RewardSpec::walking(Objective::ForwardVelocity);
        assert!(walking.dead_knee.is_some() && walking.dead_hip.is_some());
        let tilted = Some(DeadJointReward {
            heading_cost: Some(3.0),
            fall_tilt_deg: Some(25.0),
            ..DeadJointReward::default()
        });
        for (dead_knee, dead_hip) in [
            (walking.dead_knee.clone(), walking.dead_hip.clone()),
            (tilted.clone(), None),
            (None, tilted),
            (None, None),
        ] {
            let spec = RewardSpec {
                dead_knee,
                dead_hip,
                ..walking.clone()
            };
            assert_eq!(
                reward_spec_of(&reward_message(header(), "r0", &spec)).unwrap(),
                spec
            );
        }
        let mut message = reward_message(header(), "r0", &walking);
        message.dead_knee_height_target = Some(f64::NAN);
        assert!(reward_spec_of(&message)
            .unwrap_err()
            .to_string()
            .contains("dead_knee.height_target"));
        message.dead_knee_height_target = None;
        message.dead_knee_heading_cost = Some(-1.0);
        assert!(reward_spec_of(&message).is_err());
        message.dead_knee_heading_cost = None;
        message.dead_hip_fall_tilt_deg = Some(f64::NAN);
        assert!(reward_spec_of(&message)
            .unwrap_err()
            .to_string()
            .contains("dead_hip.fall_tilt_deg"));
        let mut bad = reward_message(header(), "r0", &spec);
        bad.heading_deg = f64::NAN;
        assert!(reward_spec_of(&bad).is_err());
        bad.objective = 0;
        assert!(reward_spec_of(&bad).is_err());
    }

    /// The sim's RobotSpec carries its asset's robot; a client reads the sizes from it and refuses a
    /// model of another robot, and a malformed spec is named.
    #[test]
    fn a_robot_spec_carries_the_robot_and_refuses_models_of_another() {
        let quadruped = RobotDescription::quadruped().unwrap();
        let shape = robot_spec_of(&robot_spec_message(header(), "r0", &quadruped)).unwrap();
        assert_eq!(shape.motor_names, QUADRUPED_MOTOR_NAMES.to_vec());
        assert_eq!((shape.state_dim, shape.motors()), (26, QUADRUPED_MOTORS));
        assert_eq!(
            shape.mirror, quadruped.mirror,
            "the mirror reaches the planners"
        );
        assert_eq!(shape.planned().mirror, quadruped.mirror);
        assert!(shape
            .check_model(&crate::test_robots::quadruped_layout())
            .is_ok());

        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml");
        let (model, source) = crate::sim::env::load_model(Some(&path)).unwrap();
        let sidecar = crate::robot::RobotSidecar::read(&path.with_extension("toml")).unwrap();
        let hexapod = RobotDescription::from_model(&model, &source, &sidecar).unwrap();
        let spec = robot_spec_message(header(), "hex", &hexapod);
        let six_legs = robot_spec_of(&decode(&spec.encode_to_vec()).unwrap()).unwrap();
        assert_eq!((six_legs.state_dim, six_legs.motors()), (34, 12));
        let error = six_legs
            .check_model(&crate::test_robots::quadruped_layout())
            .unwrap_err();
        assert!(
            error.contains("26 state / 8 action / 8 damage") && error.contains("34 / 12 / 12"),
            "{error}"
        );

        let refused = |change: &dyn Fn(&mut proto::RobotSpec)| {
            let mut bad = robot_spec_message(header(), "r0", &quadruped);
            change(&mut bad);
            robot_spec_of(&bad).unwrap_err().to_string()
        };
        assert!(refused(&|m| m.motor_names.clear()).contains("no motors"));
        assert!(refused(&|m| m.motor_names[3] = "fl_hip".into()).contains("`fl_hip`"));
        assert!(refused(&|m| m.motor_names[1] = String::new()).contains("motor 1"));
        assert!(refused(&|m| m.state_dim = 29).contains("state_dim"));
        assert!(refused(&|m| m.stand_pose.pop().map(drop).unwrap_or(())).contains("stand_pose"));
        assert!(refused(&|m| m.stand_pose[2] = f64::NAN).contains("stand_pose[2]"));
        assert!(refused(&|m| m.action_scale[5] = 0.0).contains("action_scale[5]"));
        // A mirror swaps motors in pairs, one entry per motor (none: no mirror).
        assert!(refused(&|m| m.mirror[0] = 1).contains("motor 0 becomes 1, which becomes 3"));
        assert!(refused(&|m| m.mirror[7] = 8).contains("not one of the 8 motors"));
        assert!(refused(&|m| m.mirror = vec![1, 0]).contains("mirror"));
        let mut no_mirror = robot_spec_message(header(), "r0", &quadruped);
        no_mirror.mirror.clear();
        assert_eq!(robot_spec_of(&no_mirror).unwrap().mirror, None);
    }
}
