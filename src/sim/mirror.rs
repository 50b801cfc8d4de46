//! The quadruped's left-right mirror symmetry. Every joint pitches about the body's y axis and
//! assets/quadruped.xml is symmetric about the body's x-z plane, so reflecting a transition across
//! that plane gives another transition the physics allows: y, roll and yaw change sign, the left
//! and right legs trade places, and every joint angle keeps its value. Training on mirror images
//! shows the model each damage of the training set on the other side of the body too.
//!
//! The training set (`configs/damage_sets.toml`: motors 1, 2, 4, 7) mirrors onto exactly the
//! unseen single motors (3, 0, 6, 5): with mirror images, no single motor is unseen any more, and
//! a result measured with them tests the symmetry, not the paper's generalisation.

use super::damage::NUM_MOTORS;
use super::observation::{StateSet, ANG_VEL, JOINT_POS, JOINT_VEL, LIN_VEL, POS, QUAT};

/// The motor each motor becomes in the mirror image (fl <-> fr, hl <-> hr).
pub const MIRROR_MOTOR: [usize; NUM_MOTORS] = [2, 3, 0, 1, 6, 7, 4, 5];

/// Per-motor values (actions, the damage vector) of the mirror image.
pub fn mirror_motor_values<T: Copy>(values: &[T]) -> Vec<T> {
    assert_eq!(values.len(), NUM_MOTORS, "one value per motor");
    MIRROR_MOTOR.iter().map(|&m| values[m]).collect()
}

/// The mirror image of a model state (layout: `sim::observation`): the paper's 26 values, or 29
/// with the torso's angular velocity.
pub fn mirror_state<T: Copy + std::ops::Neg<Output = T>>(state: &[T]) -> Vec<T> {
    let set = StateSet::of_dim(state.len()).expect("a full model state");
    let mut out = state.to_vec();
    out[POS.start + 1] = -state[POS.start + 1];
    // Under a reflection the rotation axis, a pseudovector, becomes (-x, y, -z): roll and yaw
    // reverse, pitch stays.
    out[QUAT.start + 1] = -state[QUAT.start + 1];
    out[QUAT.start + 3] = -state[QUAT.start + 3];
    out[LIN_VEL.start + 1] = -state[LIN_VEL.start + 1];
    if set == StateSet::AngularVelocity {
        out[ANG_VEL.start] = -state[ANG_VEL.start];
        out[ANG_VEL.start + 2] = -state[ANG_VEL.start + 2];
    }
    for (motor, &from) in MIRROR_MOTOR.iter().enumerate() {
        out[JOINT_POS.start + motor] = state[JOINT_POS.start + from];
        out[JOINT_VEL.start + motor] = state[JOINT_VEL.start + from];
    }
    out
}

/// MuJoCo's full (qpos, qvel) of the mirror image: the free joint's position and orientation as
/// in [`mirror_state`], its angular velocity (a pseudovector) as (-x, y, -z), hinges swapped.
pub fn mirror_physics_state(qpos: &[f64], qvel: &[f64]) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(qpos.len(), 7 + NUM_MOTORS);
    assert_eq!(qvel.len(), 6 + NUM_MOTORS);
    let mut q = qpos.to_vec();
    q[1] = -qpos[1];
    q[4] = -qpos[4];
    q[6] = -qpos[6];
    let mut v = qvel.to_vec();
    v[1] = -qvel[1];
    v[3] = -qvel[3];
    v[5] = -qvel[5];
    for (motor, &from) in MIRROR_MOTOR.iter().enumerate() {
        q[7 + motor] = qpos[7 + from];
        v[6 + motor] = qvel[6 + from];
    }
    (q, v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::observation::STATE_DIM;
    use crate::sim::{Damage, EnvConfig, MotorFault, QuadrupedEnv};

    /// The symmetry the augmentation relies on, checked on the physics: the mirror image of a
    /// damaged robot's start, driven by the mirrored actions, follows the mirror image of the
    /// original path.
    #[test]
    fn the_mirrored_robot_follows_the_mirror_image() {
        let mut robot = QuadrupedEnv::new(EnvConfig::default()).unwrap();
        let mut twin = QuadrupedEnv::new(EnvConfig::default()).unwrap();
        robot.reset(11);
        let mut damage = Damage::none();
        damage.set(1, Some(MotorFault::Dead)).unwrap();
        robot.set_damage(damage);
        let mut mirrored = Damage::none();
        mirrored
            .set(MIRROR_MOTOR[1], Some(MotorFault::Dead))
            .unwrap();
        twin.set_damage(mirrored);
        // Some steps first, so that the robot rolls, yaws and moves sideways.
        for t in 0..10 {
            let action: Vec<f64> = (0..NUM_MOTORS)
                .map(|m| ((t * 5 + m * 3) as f64 * 0.41).sin())
                .collect();
            robot.step(&action).unwrap();
        }
        let (qpos, qvel) = robot.physics_state();
        let (mq, mv) = mirror_physics_state(&qpos, &qvel);
        twin.set_physics_state(&mq, &mv).unwrap();
        let start = robot.observe().state;
        assert!(start[1].abs() > 1e-4 && start[QUAT.start + 3].abs() > 1e-4);
        let mut worst: f64 = 0.0;
        for t in 0..25 {
            let action: Vec<f64> = (0..NUM_MOTORS)
                .map(|m| ((t * 7 + m) as f64 * 0.37).sin())
                .collect();
            let original = robot.step(&action).unwrap().observation;
            let image = twin
                .step(&mirror_motor_values(&action))
                .unwrap()
                .observation;
            // The extended state (with the torso's angular velocity) mirrors as the physics does.
            let set = crate::sim::StateSet::AngularVelocity;
            let expected = mirror_state(&original.model_state(set).unwrap());
            let got = image.model_state(set).unwrap();
            for (i, (a, b)) in got.iter().zip(&expected).enumerate() {
                let error = f64::from((a - b).abs());
                worst = worst.max(error);
                assert!(error < 1e-5, "step {t}, state {i}: {a} vs {b}");
            }
            assert_eq!(image.damage.to_vec(), mirror_motor_values(&original.damage));
        }
        assert!(worst < 1e-5);
    }

    #[test]
    fn mirroring_twice_is_the_identity() {
        for dim in [STATE_DIM, ANG_VEL.end] {
            let state: Vec<f32> = (0..dim).map(|i| i as f32 * 0.5 - 3.0).collect();
            assert_eq!(mirror_state(&mirror_state(&state)), state);
        }
        let motors: Vec<f32> = (0..NUM_MOTORS).map(|i| i as f32).collect();
        assert_eq!(mirror_motor_values(&mirror_motor_values(&motors)), motors);
        // The left front hip (0) becomes the right front hip (2), the left hind knee (5) the
        // right hind knee (7).
        assert_eq!(MIRROR_MOTOR[0], 2);
        assert_eq!(MIRROR_MOTOR[5], 7);
    }
}
