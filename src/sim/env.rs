//! The environment of any robot hobble can drive (`robot::RobotDescription`: a free-floating torso,
//! torque motors on hinge joints): MuJoCo physics, a joint-target servo at physics rate, motor
//! damage, and the paper's observation and reward. The shipped quadruped is the default robot.
//!
//! An action is one number in [-1, 1] per motor, a joint target: `target = stand + scale * a`, so
//! the zero action holds the stand pose. Each physics step a PD servo turns the target into a motor
//! torque (as a motor driver would), the motor's damage scales that torque (dead/locked: 0,
//! weak(k): k), and MuJoCo integrates. A control step is `frame_skip` physics steps.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::damage::{Damage, MotorFault};
use super::observation::Observation;
use crate::robot::{RobotDescription, RobotError, RobotSidecar};

/// The quadruped MJCF shipped with hobble, compiled into the binary so that it always loads.
pub const EMBEDDED_QUADRUPED_XML: &str = include_str!("../../assets/quadruped.xml");

/// Environment settings. Defaults suit the robots in `assets/`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// MJCF file to load; `None` uses the quadruped compiled into hobble.
    pub asset: Option<PathBuf>,
    /// The robot's sidecar TOML (`robot::RobotSidecar`); `None`: the file beside `asset` with the
    /// extension `.toml` (e.g. `assets/hexapod.toml`), or the embedded quadruped's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sidecar: Option<PathBuf>,
    /// Physics steps per control step (timestep 0.004 s x 10 = 0.04 s control period).
    pub frame_skip: usize,
    /// Servo stiffness, N m per rad of target error.
    pub servo_kp: f64,
    /// Servo damping, N m s per rad.
    pub servo_kd: f64,
    /// Joint targets for the zero action (the stand pose), rad, motor order; `None`: the robot's
    /// (its stand keyframe).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stand_pose: Option<Vec<f64>>,
    /// Joint-target change for an action of +-1, rad, motor order; `None`: the robot's (its
    /// sidecar's `action_scale`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_scale: Option<Vec<f64>>,
    /// Half-width of the uniform noise added to the stand pose's joint angles at reset, rad.
    pub reset_joint_noise: f64,
    /// Half-width of the uniform noise on the initial joint and torso velocities.
    pub reset_velocity_noise: f64,
    /// The episode ends when the torso centre drops below this height, m.
    pub min_torso_height: f64,
    /// The episode ends when the torso tilts more than this from upright, rad.
    pub max_tilt: f64,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            asset: None,
            sidecar: None,
            frame_skip: 10,
            servo_kp: 30.0,
            servo_kd: 0.8,
            stand_pose: None,
            action_scale: None,
            reset_joint_noise: 0.05,
            reset_velocity_noise: 0.05,
            min_torso_height: 0.12,
            max_tilt: 1.3,
        }
    }
}

/// Why the environment refused to load or to step.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("asset file {0} does not exist")]
    AssetMissing(PathBuf),
    #[error("MuJoCo could not load {source_name}: {message}")]
    AssetInvalid {
        source_name: String,
        message: String,
    },
    #[error("{source_name} does not describe a robot hobble can simulate: {message}")]
    AssetMismatch {
        source_name: String,
        message: String,
    },
    #[error("{asset} has no sidecar: expected {sidecar} beside it (what the MJCF cannot say: the stand keyframe, the action scale, the gait), or name one with the environment's `sidecar` key")]
    SidecarMissing { asset: PathBuf, sidecar: PathBuf },
    #[error("action has {got} values, expected {expected} (one per motor)")]
    ActionLength { got: usize, expected: usize },
    #[error("action value for motor {motor} ({name}) is {value}: actions must be finite")]
    ActionNotFinite {
        motor: usize,
        name: String,
        value: f64,
    },
    #[error(transparent)]
    Damage(#[from] super::damage::DamageSpecError),
    #[error("invalid environment config: {0}")]
    Config(String),
    #[error(transparent)]
    Robot(#[from] RobotError),
}

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The torso dropped below `min_torso_height`.
    Fell,
    /// The torso tilted beyond `max_tilt`.
    Flipped,
    /// The physics produced non-finite numbers.
    Diverged,
}

/// Side information of one control step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepInfo {
    /// Simulation time after the step, s.
    pub time: f64,
    /// Action values clamped into [-1, 1] in this step.
    pub clamped_actions: usize,
    /// Set when `done` is true.
    pub termination: Option<Termination>,
}

/// What [`RobotEnv::step`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    pub observation: Observation,
    /// Torso x velocity averaged over the control period (x displacement / period), m/s.
    pub reward: f64,
    pub done: bool,
    pub info: StepInfo,
}

/// Indices of one motor's joint in MuJoCo's arrays.
#[derive(Debug, Clone, Copy)]
struct MotorSlots {
    qpos: usize,
    dof: usize,
    lock_constraint: usize,
    gear: f64,
}

pub struct RobotEnv {
    data: MjData<Box<MjModel>>,
    config: EnvConfig,
    motors: Vec<MotorSlots>,
    /// Joint targets of the zero action, rad, per motor (the config's or the robot's).
    stand_pose: Vec<f64>,
    /// Joint-target change for an action of +-1, rad, per motor.
    action_scale: Vec<f64>,
    /// The servo's torque commands of the current physics step (kept to spare an allocation).
    ctrl: Vec<f64>,
    /// The MJCF keyframe an episode starts from (the sidecar's `stand_keyframe`).
    stand_keyframe: usize,
    /// What the asset says about the robot (announced on the bus as its RobotSpec).
    robot: RobotDescription,
    damage: Damage,
    rng: ChaCha8Rng,
    clamped_total: u64,
    steps: u64,
    /// When `Some`, every physics step's motor commands (MuJoCo ctrl) are appended here.
    motor_command_log: Option<Vec<Vec<f64>>>,
}

impl RobotEnv {
    pub fn new(config: EnvConfig) -> Result<Self, SimError> {
        validate_config(&config)?;
        let (model, source_name) = load_model(config.asset.as_deref())?;
        let sidecar = load_sidecar(&config)?;
        let (motors, robot) = locate_motors(&model, &source_name, &sidecar)?;
        let per_motor = |key: &str, values: &Option<Vec<f64>>, robots: Vec<f64>| match values {
            Some(values) if values.len() != motors.len() => Err(SimError::Config(format!(
                "`{key}` has {} values; {source_name} has {} motors",
                values.len(),
                motors.len()
            ))),
            Some(values) => Ok(values.clone()),
            None => Ok(robots),
        };
        let stand_pose = per_motor(
            "stand_pose",
            &config.stand_pose,
            robot.motors.iter().map(|m| m.stand).collect(),
        )?;
        let action_scale = per_motor(
            "action_scale",
            &config.action_scale,
            robot.motors.iter().map(|m| m.action_scale).collect(),
        )?;
        let data = MjData::new(Box::new(model));
        let mut env = Self {
            data,
            config,
            ctrl: vec![0.0; motors.len()],
            motors,
            stand_pose,
            action_scale,
            stand_keyframe: robot.stand_keyframe,
            robot,
            damage: Damage::none(),
            rng: ChaCha8Rng::seed_from_u64(0),
            clamped_total: 0,
            steps: 0,
            motor_command_log: None,
        };
        env.reset(0);
        Ok(env)
    }

    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// The robot this environment simulates, as its asset and sidecar describe it.
    pub fn robot(&self) -> &RobotDescription {
        &self.robot
    }

    /// Number of motors: the action's and the damage vector's length.
    pub fn motor_count(&self) -> usize {
        self.motors.len()
    }

    /// Joint targets of the zero action, rad, per motor.
    pub fn stand_pose(&self) -> &[f64] {
        &self.stand_pose
    }

    /// Seconds of simulated time per control step.
    pub fn control_period(&self) -> f64 {
        self.data.model().opt().timestep * self.config.frame_skip as f64
    }

    pub fn physics_timestep(&self) -> f64 {
        self.data.model().opt().timestep
    }

    pub fn damage(&self) -> &Damage {
        &self.damage
    }

    /// Action values clamped into range since the environment was made.
    pub fn clamped_actions_total(&self) -> u64 {
        self.clamped_total
    }

    /// Control steps since the last reset.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Starts an episode from the stand pose with a small seeded perturbation. The damage persists
    /// across resets (a broken motor stays broken); locked joints are held at their reset angle.
    pub fn reset(&mut self, seed: u64) -> Observation {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.data
            .reset_keyframe(self.stand_keyframe)
            .expect("asset validated to have the stand keyframe");
        let joint_noise = self.config.reset_joint_noise;
        let velocity_noise = self.config.reset_velocity_noise;
        for motor in 0..self.motors.len() {
            let slots = self.motors[motor];
            let offset = self.rng.gen_range(-1.0..=1.0) * joint_noise;
            self.data.qpos_mut()[slots.qpos] = self.stand_pose[motor] + offset;
            self.data.qvel_mut()[slots.dof] = self.rng.gen_range(-1.0..=1.0) * velocity_noise;
        }
        for dof in 0..6 {
            self.data.qvel_mut()[dof] = self.rng.gen_range(-1.0..=1.0) * velocity_noise;
        }
        self.steps = 0;
        let damage = std::mem::take(&mut self.damage);
        self.apply_locks(&Damage::none(), &damage);
        self.damage = damage;
        self.data.forward();
        self.observe()
    }

    /// Changes the damage, also mid-episode. A newly locked joint is held at its current angle.
    /// A damage to a motor the robot lacks is refused and nothing changes.
    pub fn set_damage(&mut self, damage: Damage) -> Result<(), SimError> {
        damage.check_motors(self.motors.len())?;
        let previous = std::mem::replace(&mut self.damage, damage);
        let current = self.damage.clone();
        self.apply_locks(&previous, &current);
        Ok(())
    }

    fn apply_locks(&mut self, previous: &Damage, current: &Damage) {
        for motor in 0..self.motors.len() {
            let was_locked = previous.fault(motor) == Some(MotorFault::Locked);
            let is_locked = current.fault(motor) == Some(MotorFault::Locked);
            let slots = self.motors[motor];
            if is_locked && !was_locked {
                let angle = self.data.qpos()[slots.qpos];
                let reference = self.data.model().qpos0()[slots.qpos];
                // SAFETY: only the numeric offset of a joint equality constraint changes; no size,
                // index or address table of the model is touched.
                unsafe {
                    self.data.model_mut().eq_data_mut()[slots.lock_constraint][0] =
                        angle - reference
                };
                self.data.eq_active_mut()[slots.lock_constraint] = true;
            } else if was_locked && !is_locked {
                self.data.eq_active_mut()[slots.lock_constraint] = false;
            }
        }
    }

    /// Applies one action for one control period. Out-of-range values are clamped and counted;
    /// a wrong length or a non-finite value is an error and the simulation is left untouched.
    pub fn step(&mut self, action: &[f64]) -> Result<StepResult, SimError> {
        if action.len() != self.motors.len() {
            return Err(SimError::ActionLength {
                got: action.len(),
                expected: self.motors.len(),
            });
        }
        if let Some((motor, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(SimError::ActionNotFinite {
                motor,
                name: self.robot.motors[motor].name.clone(),
                value,
            });
        }
        let mut clamped_actions = 0;
        let mut targets = vec![0.0; self.motors.len()];
        for (motor, target) in targets.iter_mut().enumerate() {
            let a = action[motor];
            let clamped = a.clamp(-1.0, 1.0);
            if clamped != a {
                clamped_actions += 1;
            }
            *target = self.stand_pose[motor] + self.action_scale[motor] * clamped;
        }
        self.clamped_total += clamped_actions as u64;
        Ok(self.advance(Some(&targets), clamped_actions))
    }

    /// One control period with every motor unpowered (zero torque): the safe action of a robot
    /// whose controller went silent.
    pub fn step_unpowered(&mut self) -> StepResult {
        self.advance(None, 0)
    }

    /// Servoes to `targets` (or applies no torque) for one control period.
    fn advance(&mut self, targets: Option<&[f64]>, clamped_actions: usize) -> StepResult {
        let torque_scale = self.torque_scales();
        let x_before = self.data.qpos()[0];
        for _ in 0..self.config.frame_skip {
            match targets {
                Some(targets) => self.apply_servo(targets, &torque_scale),
                None => self.data.ctrl_mut().iter_mut().for_each(|c| *c = 0.0),
            }
            self.data.step();
        }
        self.steps += 1;

        let observation = self.observe();
        let reward = (observation.state[0] - x_before) / self.control_period();
        let termination = self.termination(&observation);
        StepResult {
            observation,
            reward,
            done: termination.is_some(),
            info: StepInfo {
                time: self.data.time(),
                clamped_actions,
                termination,
            },
        }
    }

    fn torque_scales(&self) -> Vec<f64> {
        let mut scale = vec![1.0; self.motors.len()];
        for (motor, fault) in self.damage.faults() {
            scale[motor] = fault.torque_scale();
        }
        scale
    }

    fn apply_servo(&mut self, targets: &[f64], torque_scale: &[f64]) {
        let (kp, kd) = (self.config.servo_kp, self.config.servo_kd);
        {
            let qpos = self.data.qpos();
            let qvel = self.data.qvel();
            for (motor, ctrl) in self.ctrl.iter_mut().enumerate() {
                let slots = self.motors[motor];
                let torque = kp * (targets[motor] - qpos[slots.qpos]) - kd * qvel[slots.dof];
                // The motor saturates at its peak torque first; damage then scales what it delivers.
                *ctrl = (torque / slots.gear).clamp(-1.0, 1.0) * torque_scale[motor];
            }
        }
        self.data.ctrl_mut().copy_from_slice(&self.ctrl);
        if let Some(log) = self.motor_command_log.as_mut() {
            log.push(self.ctrl.clone());
        }
    }

    /// Starts (or stops) recording the motor commands of every physics step, so that the physics
    /// can be replayed without the environment (see `hobble bench sim`).
    pub fn record_motor_commands(&mut self, on: bool) {
        self.motor_command_log = on.then(Vec::new);
    }

    /// The motor commands recorded since `record_motor_commands(true)`.
    pub fn take_motor_command_log(&mut self) -> Vec<Vec<f64>> {
        self.motor_command_log
            .as_mut()
            .map(std::mem::take)
            .unwrap_or_default()
    }

    /// MuJoCo's full position and velocity vectors (free joint first), for replay and checks.
    pub fn physics_state(&self) -> (Vec<f64>, Vec<f64>) {
        (self.data.qpos().to_vec(), self.data.qvel().to_vec())
    }

    /// Puts the robot in the physics state `(qpos, qvel)` (MuJoCo's full vectors, as
    /// [`Self::physics_state`] gives them): the simulator as a planning model
    /// (`plan::simulator`) rolls copies of the robot forward from the real one's state. The
    /// damage is not touched; see [`Self::copy_condition_from`].
    pub fn set_physics_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), SimError> {
        let (nq, nv) = (self.data.qpos().len(), self.data.qvel().len());
        if qpos.len() != nq || qvel.len() != nv {
            return Err(SimError::Config(format!(
                "a physics state needs {nq} positions and {nv} velocities, got {} and {}",
                qpos.len(),
                qvel.len()
            )));
        }
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        Ok(())
    }

    /// Gives this robot `other`'s damage, with its locked joints held at the same angles.
    pub fn copy_condition_from(&mut self, other: &RobotEnv) {
        self.damage = other.damage.clone();
        for motor in 0..self.motors.len() {
            let lock = self.motors[motor].lock_constraint;
            let offset = other.data.model().eq_data()[lock][0];
            // SAFETY: as in `apply_locks`: only a joint constraint's numeric offset changes.
            unsafe { self.data.model_mut().eq_data_mut()[lock][0] = offset };
            self.data.eq_active_mut()[lock] = other.data.eq_active()[lock];
        }
    }

    /// The current observation. Reads only MuJoCo's state (qpos, qvel), never derived quantities,
    /// so it is valid straight after `step()` without a `forward()`.
    pub fn observe(&self) -> Observation {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let n = self.motors.len();
        let mut state = vec![0.0; 10 + 2 * n];
        state[0..7].copy_from_slice(&qpos[0..7]);
        state[7..10].copy_from_slice(&qvel[0..3]);
        for (motor, slots) in self.motors.iter().enumerate() {
            state[10 + motor] = qpos[slots.qpos];
            state[10 + n + motor] = qvel[slots.dof];
        }
        Observation {
            state,
            damage: self.damage.health_vector(n),
            angular_velocity: Some([qvel[3], qvel[4], qvel[5]]),
        }
    }

    /// The torque each motor put on its joint during the last physics step, N m (MuJoCo's
    /// `qfrc_actuator` at the joint's degree of freedom).
    pub fn motor_torques(&self) -> Vec<f64> {
        let force = self.data.qfrc_actuator();
        self.motors.iter().map(|slots| force[slots.dof]).collect()
    }

    fn termination(&self, observation: &Observation) -> Option<Termination> {
        if observation.state.iter().any(|v| !v.is_finite()) {
            return Some(Termination::Diverged);
        }
        if observation.tilt() > self.config.max_tilt {
            return Some(Termination::Flipped);
        }
        if observation.state[2] < self.config.min_torso_height {
            return Some(Termination::Fell);
        }
        None
    }
}

fn validate_config(config: &EnvConfig) -> Result<(), SimError> {
    if config.frame_skip == 0 {
        return Err(SimError::Config("frame_skip must be at least 1".into()));
    }
    let finite = [
        config.servo_kp,
        config.servo_kd,
        config.reset_joint_noise,
        config.reset_velocity_noise,
    ]
    .iter()
    .chain(config.stand_pose.iter().flatten())
    .chain(config.action_scale.iter().flatten())
    .all(|v| v.is_finite());
    if !finite || config.servo_kp < 0.0 || config.servo_kd < 0.0 {
        return Err(SimError::Config(
            "servo gains, poses and noise must be finite, gains non-negative".into(),
        ));
    }
    Ok(())
}

/// The MJCF at `asset` (`None`: the embedded quadruped) and a name for it in errors.
pub(crate) fn load_model(asset: Option<&Path>) -> Result<(MjModel, String), SimError> {
    match asset {
        None => {
            let name = "the embedded assets/quadruped.xml".to_string();
            MjModel::from_xml_string(EMBEDDED_QUADRUPED_XML)
                .map(|m| (m, name.clone()))
                .map_err(|e| SimError::AssetInvalid {
                    source_name: name,
                    message: e.to_string(),
                })
        }
        Some(path) => {
            if !path.is_file() {
                return Err(SimError::AssetMissing(path.to_path_buf()));
            }
            let name = path.display().to_string();
            MjModel::from_xml(path)
                .map(|m| (m, name.clone()))
                .map_err(|e| SimError::AssetInvalid {
                    source_name: name,
                    message: e.to_string(),
                })
        }
    }
}

/// The robot `config` simulates (its asset and sidecar), without making an environment: what
/// sizes a model or a damage set for it.
pub fn describe(config: &EnvConfig) -> Result<RobotDescription, SimError> {
    Ok(compile_robot(config)?.1)
}

/// The MJCF at `asset` (`None`: the embedded quadruped) compiled, with the robot it describes
/// (its sidecar the TOML beside it): what draws the robot without simulating it.
pub(crate) fn load_robot(asset: Option<&Path>) -> Result<(MjModel, RobotDescription), SimError> {
    compile_robot(&EnvConfig {
        asset: asset.map(Path::to_path_buf),
        ..EnvConfig::default()
    })
}

/// `config`'s MJCF compiled and the robot it and its sidecar describe.
fn compile_robot(config: &EnvConfig) -> Result<(MjModel, RobotDescription), SimError> {
    let (model, source_name) = load_model(config.asset.as_deref())?;
    let sidecar = load_sidecar(config)?;
    let robot = locate_motors(&model, &source_name, &sidecar)?.1;
    Ok((model, robot))
}

/// The sidecar of the robot `config` simulates: the named file, the one beside the asset, or
/// the embedded quadruped's.
fn load_sidecar(config: &EnvConfig) -> Result<RobotSidecar, SimError> {
    let path = match (&config.sidecar, &config.asset) {
        (Some(path), _) => path.clone(),
        (None, Some(asset)) => {
            let beside = asset.with_extension("toml");
            if !beside.is_file() {
                return Err(SimError::SidecarMissing {
                    asset: asset.clone(),
                    sidecar: beside,
                });
            }
            beside
        }
        (None, None) => return Ok(RobotSidecar::embedded_quadruped()?),
    };
    Ok(RobotSidecar::read(&path)?)
}

/// Reads the asset as a robot ([`RobotDescription`]: a free-floating torso, one torque actuator
/// per hinge, a stand keyframe) and checks what the environment needs beyond that: every motor
/// can be locked. Returns each motor's slots and the description.
fn locate_motors(
    model: &MjModel,
    source_name: &str,
    sidecar: &RobotSidecar,
) -> Result<(Vec<MotorSlots>, RobotDescription), SimError> {
    let mismatch = |message: String| SimError::AssetMismatch {
        source_name: source_name.to_string(),
        message,
    };
    let robot = RobotDescription::from_model(model, source_name, sidecar)?;
    let slots = robot
        .motors
        .iter()
        .map(|motor| {
            let lock_constraint = motor.lock_constraint.ok_or_else(|| {
                mismatch(format!(
                    "no disabled joint equality constraint holds joint `{}` alone; a locked \
                     motor `{}` is simulated by enabling one",
                    motor.joint, motor.name
                ))
            })?;
            Ok(MotorSlots {
                qpos: motor.qpos,
                dof: motor.dof,
                lock_constraint,
                gear: motor.gear,
            })
        })
        .collect::<Result<_, SimError>>()?;
    Ok((slots, robot))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_robots::{QUADRUPED_MOTORS, QUADRUPED_MOTOR_NAMES};

    /// The quadruped's joint angles in its state.
    const JOINT_POS: std::ops::Range<usize> = 10..18;
    const STATE_DIM: usize = 26;

    fn env() -> RobotEnv {
        RobotEnv::new(EnvConfig::default()).unwrap()
    }

    fn random_actions(seed: u64, steps: usize) -> Vec<Vec<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..steps)
            .map(|_| {
                (0..QUADRUPED_MOTORS)
                    .map(|_| rng.gen_range(-1.0..=1.0))
                    .collect()
            })
            .collect()
    }

    #[test]
    fn loads_with_eight_motors_and_the_documented_observation() {
        let mut env = env();
        let obs = env.reset(1);
        assert_eq!(env.data.model().nu(), 8);
        assert_eq!(obs.state.len(), STATE_DIM);
        assert_eq!(obs.state.len(), 26);
        assert_eq!(obs.damage, [1.0; QUADRUPED_MOTORS]);
        assert_eq!(env.robot().motor_names(), QUADRUPED_MOTOR_NAMES);
        assert!((env.control_period() - 0.04).abs() < 1e-12);
        // Standing upright near the stand pose, the stand keyframe's.
        assert_eq!(
            env.stand_pose(),
            [0.6, -1.2, 0.6, -1.2, 0.6, -1.2, 0.6, -1.2]
        );
        assert!(obs.tilt() < 0.1 && obs.state[2] > 0.3);
        for (angle, stand) in obs.joint_angles().iter().zip(env.stand_pose()) {
            assert!((angle - stand).abs() <= 0.05 + 1e-12);
        }
    }

    #[test]
    fn zero_action_stands_still() {
        let mut env = env();
        env.reset(3);
        let mut last = None;
        for _ in 0..100 {
            let r = env.step(&[0.0; QUADRUPED_MOTORS]).unwrap();
            assert!(
                !r.done,
                "robot fell while standing: {:?}",
                r.info.termination
            );
            last = Some(r.observation);
        }
        let obs = last.unwrap();
        assert!(
            obs.state[0].abs() < 0.05 && obs.state[1].abs() < 0.05,
            "drifted: {:?}",
            &obs.state[0..3]
        );
    }

    #[test]
    fn dead_motor_delivers_exactly_zero_torque() {
        let mut env = env();
        env.reset(4);
        env.set_damage("3".parse().unwrap()).unwrap();
        assert_eq!(env.observe().damage[3], 0.0);
        // A motor the quadruped lacks is refused, and the damage stays as it was.
        let err = env.set_damage("2,8".parse().unwrap()).unwrap_err();
        assert!(err.to_string().contains("unknown motor index 8"), "{err}");
        assert_eq!(env.damage().to_string(), "3:dead");
        let mut other_torque = 0.0;
        for action in random_actions(5, 50) {
            // Drive the dead motor hard: its command must not matter.
            let mut action = action;
            action[3] = 1.0;
            env.step(&action).unwrap();
            let torques = env.motor_torques();
            assert_eq!(torques[3], 0.0, "dead motor 3 delivered torque");
            assert_eq!(env.data.actuator_force()[3], 0.0);
            other_torque += torques[2].abs();
        }
        assert!(
            other_torque > 1.0,
            "healthy motors should deliver torque, got {other_torque}"
        );
    }

    #[test]
    fn weak_motor_delivers_its_fraction() {
        let mut healthy = env();
        let mut weak = env();
        healthy.reset(6);
        weak.reset(6);
        weak.set_damage("0:weak=0.25".parse().unwrap()).unwrap();
        let action = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        healthy.step(&action).unwrap();
        weak.step(&action).unwrap();
        // The very first physics step starts from the same state, so only the torque differs; later
        // steps diverge, so compare the saturated torque bound instead.
        let gear = weak.motors[0].gear;
        assert!(weak.motor_torques()[0].abs() <= 0.25 * gear + 1e-9);
        assert!(healthy.motor_torques()[0].abs() > 0.25 * gear);
    }

    #[test]
    fn locked_joint_keeps_its_angle() {
        let mut env = env();
        env.reset(7);
        for action in random_actions(8, 10) {
            env.step(&action).unwrap();
        }
        env.set_damage("5:locked".parse().unwrap()).unwrap();
        let locked_angle = env.observe().state[JOINT_POS][5];
        let mut worst = 0.0f64;
        for action in random_actions(9, 100) {
            let r = env.step(&action).unwrap();
            worst = worst.max((r.observation.state[JOINT_POS][5] - locked_angle).abs());
            assert_eq!(env.motor_torques()[5], 0.0);
        }
        assert!(worst < 0.02, "locked joint moved {worst} rad");
        // Healing releases it.
        env.set_damage(Damage::none()).unwrap();
        let mut moved = 0.0f64;
        for action in random_actions(10, 30) {
            let r = env.step(&action).unwrap();
            moved = moved.max((r.observation.state[JOINT_POS][5] - locked_angle).abs());
        }
        assert!(
            moved > 0.05,
            "healed joint should move again, moved {moved}"
        );
    }

    #[test]
    fn same_seed_same_trajectory_and_damage_changes_it() {
        let run = |damage: &str| {
            let mut env = env();
            env.set_damage(damage.parse().unwrap()).unwrap();
            env.reset(11);
            random_actions(12, 60)
                .iter()
                .map(|a| env.step(a).unwrap().observation.state)
                .collect::<Vec<_>>()
        };
        let a = run("none");
        let b = run("none");
        assert_eq!(
            a, b,
            "same seed and actions must give the identical trajectory"
        );
        let damaged = run("2");
        let gap: f64 = a
            .last()
            .unwrap()
            .iter()
            .zip(damaged.last().unwrap())
            .map(|(x, y)| (x - y).abs())
            .sum();
        assert!(
            gap > 0.1,
            "a dead motor should change the trajectory, gap {gap}"
        );
        let mut env = env();
        let first = env.reset(1);
        let other = env.reset(2);
        assert_ne!(
            first.state, other.state,
            "different seeds perturb differently"
        );
    }

    #[test]
    fn bad_actions_are_errors_and_out_of_range_is_clamped() {
        let mut env = env();
        env.reset(0);
        let before = env.observe();
        assert!(matches!(
            env.step(&[0.0; 7]),
            Err(SimError::ActionLength {
                got: 7,
                expected: 8
            })
        ));
        let mut nan = [0.0; QUADRUPED_MOTORS];
        nan[4] = f64::NAN;
        let err = env.step(&nan).unwrap_err();
        assert!(matches!(err, SimError::ActionNotFinite { motor: 4, .. }));
        assert!(err.to_string().contains("hl_hip"), "{err}");
        nan[4] = f64::INFINITY;
        assert!(env.step(&nan).is_err());
        assert_eq!(
            env.observe(),
            before,
            "a rejected action must not advance the simulation"
        );
        let r = env
            .step(&[2.0, -3.0, 0.5, 0.0, 0.0, 0.0, 0.0, 1.0])
            .unwrap();
        assert_eq!(r.info.clamped_actions, 2);
        assert_eq!(env.clamped_actions_total(), 2);
    }

    #[test]
    fn missing_or_invalid_assets_are_clear_errors() {
        // The error of an environment on `asset`, which must not load.
        let refusal = |asset: PathBuf| {
            RobotEnv::new(EnvConfig {
                asset: Some(asset),
                ..EnvConfig::default()
            })
            .err()
            .expect("the asset must be refused")
        };
        let err = refusal("/nonexistent/robot.xml".into());
        assert!(matches!(err, SimError::AssetMissing(_)), "{err}");
        assert!(err.to_string().contains("/nonexistent/robot.xml"));

        let dir = tempfile::tempdir().unwrap();
        let broken = dir.path().join("broken.xml");
        std::fs::write(&broken, "<mujoco><worldbody><body></mujoco>").unwrap();
        let err = refusal(broken);
        assert!(matches!(err, SimError::AssetInvalid { .. }), "{err}");

        // An MJCF without its sidecar: refused, naming the file it looked for.
        let lonely = dir.path().join("lonely.xml");
        std::fs::write(&lonely, EMBEDDED_QUADRUPED_XML).unwrap();
        let err = refusal(lonely);
        assert!(matches!(err, SimError::SidecarMissing { .. }), "{err}");
        assert!(err.to_string().contains("lonely.toml"), "{err}");

        let sidecar = |xml: &Path| std::fs::write(xml.with_extension("toml"), "action_scale = 0.5");
        let other = dir.path().join("other.xml");
        sidecar(&other).unwrap();
        std::fs::write(
            &other,
            "<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body></worldbody></mujoco>",
        )
        .unwrap();
        let err = refusal(other);
        assert!(
            matches!(err, SimError::Robot(RobotError::NoActuators { .. })),
            "{err}"
        );
        assert!(err.to_string().contains("actuators"), "{err}");

        // A robot whose motor cannot be locked: refused, naming the motor.
        let one_leg = dir.path().join("one-leg.xml");
        sidecar(&one_leg).unwrap();
        std::fs::write(
            &one_leg,
            "<mujoco><worldbody><body name='torso'><freejoint/><geom size='0.1'/>\
             <body name='leg'><joint name='hip' type='hinge'/><geom size='0.05'/></body>\
             </body></worldbody><actuator><motor name='hip_motor' joint='hip'/></actuator>\
             <keyframe><key name='stand'/></keyframe></mujoco>",
        )
        .unwrap();
        let err = refusal(one_leg);
        assert!(matches!(err, SimError::AssetMismatch { .. }), "{err}");
        assert!(err.to_string().contains("`hip_motor`"), "{err}");

        // The quadruped without its lock on fr_knee: it could not simulate a locked motor.
        let unlockable = dir.path().join("unlockable.xml");
        let xml = EMBEDDED_QUADRUPED_XML.replace(
            r#"<joint name="lock_fr_knee" joint1="fr_knee" active="false"/>"#,
            "",
        );
        assert_ne!(xml, EMBEDDED_QUADRUPED_XML);
        std::fs::write(&unlockable, xml).unwrap();
        sidecar(&unlockable).unwrap();
        let err = refusal(unlockable);
        assert!(err.to_string().contains("`fr_knee`"), "{err}");

        let bad = EnvConfig {
            frame_skip: 0,
            ..EnvConfig::default()
        };
        assert!(matches!(RobotEnv::new(bad), Err(SimError::Config(_))));
        let short = EnvConfig {
            stand_pose: Some(vec![0.0; 7]),
            ..EnvConfig::default()
        };
        let err = RobotEnv::new(short).err().unwrap();
        assert!(
            err.to_string().contains("`stand_pose` has 7 values"),
            "{err}"
        );
    }
}
