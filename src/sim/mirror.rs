//! A robot's left-right mirror symmetry. When every joint pitches about the body's y axis and
//! the MJCF is symmetric about the body's x-z plane (as assets/quadruped.xml and
//! assets/hexapod.xml are), reflecting a transition across that plane gives another transition the
//! physics allows: y, roll and yaw change sign, the left and right legs trade places, and every
//! joint angle keeps its value. Which motor becomes which is the sidecar's `mirror` (pairs of
//! motor names). Training on mirror images shows the model each damage of the training set on the
//! other side of the body too.
//!
//! The quadruped's training set (`configs/damage_sets.toml`: motors 1, 2, 4, 7) mirrors onto
//! exactly the unseen single motors (3, 0, 6, 5): with mirror images, no single motor is unseen
//! any more, and a result measured with them tests the symmetry, not the paper's generalisation.

use super::observation::{StateRanges, StateSet, LIN_VEL, POS, QUAT};
use crate::robot::RobotDescription;

/// Why a robot has no mirror image.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{robot} has no mirror symmetry: its sidecar TOML lists no `mirror` pairs of motors, which mirror augmentation needs")]
pub struct NoMirror {
    pub robot: String,
}

/// The mirror map of a robot: which motor each motor becomes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mirror {
    motor: Vec<usize>,
    /// Each motor's joint angle in MuJoCo's qpos, and its velocity in qvel (known when made
    /// from the robot's description; `physics_state` needs them).
    joints: Option<(Vec<usize>, Vec<usize>)>,
}

impl Mirror {
    /// The robot's mirror (its sidecar's `mirror` pairs).
    pub fn for_robot(robot: &RobotDescription) -> Result<Self, NoMirror> {
        let motor = robot.mirror.clone().ok_or_else(|| NoMirror {
            robot: robot.source_name.clone(),
        })?;
        Ok(Self {
            motor,
            joints: Some((
                robot.motors.iter().map(|m| m.qpos).collect(),
                robot.motors.iter().map(|m| m.dof).collect(),
            )),
        })
    }

    /// The mirror of a robot known by its motor map alone (a RobotSpec's `mirror`): enough for
    /// model states, actions and damage vectors. The map must swap motors in pairs: each motor
    /// becomes a motor, and that one becomes it again.
    pub fn of_motors(motor: Vec<usize>) -> Result<Self, String> {
        let motors = motor.len();
        if let Some((index, to)) = motor.iter().enumerate().find(|(_, &to)| to >= motors) {
            return Err(format!(
                "motor {index} becomes {to}, which is not one of the {motors} motors"
            ));
        }
        if let Some((index, to)) = motor.iter().enumerate().find(|(i, &to)| motor[to] != *i) {
            return Err(format!(
                "motor {index} becomes {to}, which becomes {}, not {index}: a mirror swaps motors in pairs",
                motor[*to]
            ));
        }
        Ok(Self {
            motor,
            joints: None,
        })
    }

    /// The motor `motor` becomes in the mirror image.
    pub fn motor(&self, motor: usize) -> usize {
        self.motor[motor]
    }

    /// The robot's motor count.
    pub fn motor_count(&self) -> usize {
        self.motor.len()
    }

    /// Per-motor values (actions, the damage vector) of the mirror image.
    pub fn motor_values<T: Copy>(&self, values: &[T]) -> Vec<T> {
        assert_eq!(values.len(), self.motor.len(), "one value per motor");
        self.motor.iter().map(|&m| values[m]).collect()
    }

    /// [`Self::motor_values`] written into `out` (as long as `values`).
    pub fn motor_values_into<T: Copy>(&self, values: &[T], out: &mut [T]) {
        assert_eq!(values.len(), self.motor.len(), "one value per motor");
        assert_eq!(out.len(), values.len(), "one value per motor");
        for (o, &m) in out.iter_mut().zip(&self.motor) {
            *o = values[m];
        }
    }

    /// The mirror image of a model state (layout: `sim::observation`): the paper's values, or
    /// with the torso's angular velocity appended.
    pub fn state<T: Copy + std::ops::Neg<Output = T>>(&self, state: &[T]) -> Vec<T> {
        let mut out = state.to_vec();
        self.state_into(state, &mut out);
        out
    }

    /// [`Self::state`] written into `out` (as long as `state`): the planner mirrors every
    /// particle at every step, without an allocation per row.
    pub fn state_into<T: Copy + std::ops::Neg<Output = T>>(&self, state: &[T], out: &mut [T]) {
        let n = self.motor.len();
        let set = StateSet::of_dim(state.len(), n).expect("a full model state");
        assert_eq!(out.len(), state.len(), "a state's length");
        let ranges = StateRanges::for_motors(n);
        out.copy_from_slice(state);
        out[POS.start + 1] = -state[POS.start + 1];
        // Under a reflection the rotation axis, a pseudovector, becomes (-x, y, -z): roll and yaw
        // reverse, pitch stays.
        out[QUAT.start + 1] = -state[QUAT.start + 1];
        out[QUAT.start + 3] = -state[QUAT.start + 3];
        out[LIN_VEL.start + 1] = -state[LIN_VEL.start + 1];
        if set == StateSet::AngularVelocity {
            let omega = ranges.angular_velocity.start;
            out[omega] = -state[omega];
            out[omega + 2] = -state[omega + 2];
        }
        let (angles, velocities) = (ranges.joint_angles.start, ranges.joint_velocities.start);
        for (motor, &from) in self.motor.iter().enumerate() {
            out[angles + motor] = state[angles + from];
            out[velocities + motor] = state[velocities + from];
        }
    }

    /// MuJoCo's full (qpos, qvel) of the mirror image: the free joint's position and orientation
    /// as in [`Self::state`], its angular velocity (a pseudovector) as (-x, y, -z), hinges
    /// swapped. The free joint comes first (`robot::RobotDescription` requires one torso, and
    /// every other joint is a motor's). Needs a mirror made [`Self::for_robot`].
    pub fn physics_state(&self, qpos: &[f64], qvel: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let (joint_qpos, joint_dof) = self
            .joints
            .as_ref()
            .expect("the physics state's mirror needs the joints: Mirror::for_robot");
        let n = self.motor.len();
        assert_eq!(qpos.len(), 7 + n);
        assert_eq!(qvel.len(), 6 + n);
        let mut q = qpos.to_vec();
        q[1] = -qpos[1];
        q[4] = -qpos[4];
        q[6] = -qpos[6];
        let mut v = qvel.to_vec();
        v[1] = -qvel[1];
        v[3] = -qvel[3];
        v[5] = -qvel[5];
        for (motor, &from) in self.motor.iter().enumerate() {
            q[joint_qpos[motor]] = qpos[joint_qpos[from]];
            v[joint_dof[motor]] = qvel[joint_dof[from]];
        }
        (q, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{Damage, EnvConfig, MotorFault, RobotEnv};
    use crate::test_robots::QUADRUPED_MOTORS;

    fn quadruped() -> Mirror {
        Mirror::for_robot(&RobotDescription::quadruped().unwrap()).unwrap()
    }

    /// The symmetry the augmentation relies on, checked on the physics: the mirror image of a
    /// damaged robot's start, driven by the mirrored actions, follows the mirror image of the
    /// original path.
    #[test]
    fn the_mirrored_robot_follows_the_mirror_image() {
        the_mirrored_robot_follows_the_mirror_image_on(EnvConfig::default());
        let asset = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml");
        the_mirrored_robot_follows_the_mirror_image_on(EnvConfig {
            asset: Some(asset),
            ..EnvConfig::default()
        });
    }

    fn the_mirrored_robot_follows_the_mirror_image_on(config: EnvConfig) {
        let mut robot = RobotEnv::new(config.clone()).unwrap();
        let mut twin = RobotEnv::new(config).unwrap();
        let mirror = Mirror::for_robot(robot.robot()).unwrap();
        let motors = robot.motor_count();
        robot.reset(11);
        let mut damage = Damage::none();
        damage.set(1, Some(MotorFault::Dead)).unwrap();
        robot.set_damage(damage).unwrap();
        let mut mirrored = Damage::none();
        mirrored
            .set(mirror.motor(1), Some(MotorFault::Dead))
            .unwrap();
        twin.set_damage(mirrored).unwrap();
        // Some steps first, so that the robot rolls, yaws and moves sideways.
        for t in 0..10 {
            let action: Vec<f64> = (0..motors)
                .map(|m| ((t * 5 + m * 3) as f64 * 0.41).sin())
                .collect();
            robot.step(&action).unwrap();
        }
        let (qpos, qvel) = robot.physics_state();
        let (mq, mv) = mirror.physics_state(&qpos, &qvel);
        twin.set_physics_state(&mq, &mv).unwrap();
        let start = robot.observe().state;
        assert!(start[1].abs() > 1e-4 && start[QUAT.start + 3].abs() > 1e-4);
        let mut worst: f64 = 0.0;
        for t in 0..25 {
            let action: Vec<f64> = (0..motors)
                .map(|m| ((t * 7 + m) as f64 * 0.37).sin())
                .collect();
            let original = robot.step(&action).unwrap().observation;
            let image = twin
                .step(&mirror.motor_values(&action))
                .unwrap()
                .observation;
            // The extended state (with the torso's angular velocity) mirrors as the physics does.
            let set = crate::sim::StateSet::AngularVelocity;
            let expected = mirror.state(&original.model_state(set).unwrap());
            let got = image.model_state(set).unwrap();
            for (i, (a, b)) in got.iter().zip(&expected).enumerate() {
                let error = f64::from((a - b).abs());
                worst = worst.max(error);
                assert!(error < 1e-5, "step {t}, state {i}: {a} vs {b}");
            }
            assert_eq!(image.damage, mirror.motor_values(&original.damage));
        }
        assert!(worst < 1e-5);
    }

    #[test]
    fn mirroring_twice_is_the_identity() {
        let mirror = quadruped();
        for dim in [26, 29] {
            let state: Vec<f32> = (0..dim).map(|i| i as f32 * 0.5 - 3.0).collect();
            assert_eq!(mirror.state(&mirror.state(&state)), state);
        }
        let motors: Vec<f32> = (0..QUADRUPED_MOTORS).map(|i| i as f32).collect();
        assert_eq!(mirror.motor_values(&mirror.motor_values(&motors)), motors);
        // The left front hip (0) becomes the right front hip (2), the left hind knee (5) the
        // right hind knee (7).
        assert_eq!(
            (0..8).map(|m| mirror.motor(m)).collect::<Vec<_>>(),
            [2, 3, 0, 1, 6, 7, 4, 5]
        );
    }
}
