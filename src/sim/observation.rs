//! The robot's state as the paper defines it, and the orientation math derived from it.
//!
//! Layout of [`Observation::state`] (26 floats):
//! `[0..3]` torso position (world), `[3..7]` torso orientation quaternion (w, x, y, z),
//! `[7..10]` torso linear velocity (world frame), `[10..18]` joint angles, `[18..26]` joint
//! velocities, joints in motor order. The damage vector (1 = healthy) is a separate field so that a
//! model may use it or not.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::damage::NUM_MOTORS;

/// Length of the state vector.
pub const STATE_DIM: usize = 26;
pub const POS: std::ops::Range<usize> = 0..3;
pub const QUAT: std::ops::Range<usize> = 3..7;
pub const LIN_VEL: std::ops::Range<usize> = 7..10;
pub const JOINT_POS: std::ops::Range<usize> = 10..18;
pub const JOINT_VEL: std::ops::Range<usize> = 18..26;

/// One observation: the 26-float state plus the damage vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub state: [f64; STATE_DIM],
    /// 1 = healthy, 0 = dead or locked, k for a motor at fraction k of its torque.
    pub damage: [f64; NUM_MOTORS],
}

impl Observation {
    pub fn position(&self) -> Vector3<f64> {
        Vector3::new(self.state[0], self.state[1], self.state[2])
    }

    pub fn orientation(&self) -> UnitQuaternion<f64> {
        orientation_of(&self.state)
    }

    pub fn linear_velocity(&self) -> Vector3<f64> {
        Vector3::new(self.state[7], self.state[8], self.state[9])
    }

    pub fn joint_angles(&self) -> &[f64] {
        &self.state[JOINT_POS]
    }

    pub fn joint_velocities(&self) -> &[f64] {
        &self.state[JOINT_VEL]
    }

    /// Heading (yaw) of the torso's forward axis in the ground plane, radians, 0 = +x.
    pub fn heading(&self) -> f64 {
        heading_of(&self.orientation())
    }

    /// Angle between the torso's up axis and the world's up axis, radians.
    pub fn tilt(&self) -> f64 {
        tilt_of(&self.orientation())
    }

    /// Torso linear velocity expressed in the torso frame (x forward, y left, z up).
    pub fn body_velocity(&self) -> Vector3<f64> {
        self.orientation()
            .inverse_transform_vector(&self.linear_velocity())
    }

    /// The state with the damage vector appended (34 floats), as the model sees it when the damage
    /// vector is enabled.
    pub fn state_with_damage(&self) -> Vec<f64> {
        self.state
            .iter()
            .chain(self.damage.iter())
            .copied()
            .collect()
    }
}

/// The torso orientation from a state vector's quaternion slot (normalised, so that a slightly
/// off-norm predicted quaternion still gives a rotation).
pub fn orientation_of(state: &[f64]) -> UnitQuaternion<f64> {
    let q = &state[QUAT];
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

pub fn heading_of(orientation: &UnitQuaternion<f64>) -> f64 {
    let forward = orientation * Vector3::x();
    forward.y.atan2(forward.x)
}

pub fn tilt_of(orientation: &UnitQuaternion<f64>) -> f64 {
    let up = orientation * Vector3::z();
    up.z.clamp(-1.0, 1.0).acos()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn observation_with(orientation: UnitQuaternion<f64>, velocity: Vector3<f64>) -> Observation {
        let mut state = [0.0; STATE_DIM];
        let q = orientation.into_inner();
        state[QUAT].copy_from_slice(&[q.w, q.i, q.j, q.k]);
        state[LIN_VEL].copy_from_slice(velocity.as_slice());
        Observation {
            state,
            damage: [1.0; NUM_MOTORS],
        }
    }

    #[test]
    fn heading_tilt_and_body_velocity_follow_the_quaternion() {
        let yaw90 = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let obs = observation_with(yaw90, Vector3::new(0.0, 1.0, 0.0));
        assert!((obs.heading() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!(obs.tilt().abs() < 1e-7);
        // Moving along world +y while facing +y is moving forward in the body frame.
        let body = obs.body_velocity();
        assert!((body.x - 1.0).abs() < 1e-12 && body.y.abs() < 1e-12);

        let rolled = UnitQuaternion::from_euler_angles(0.5, 0.0, 0.0);
        assert!((observation_with(rolled, Vector3::zeros()).tilt() - 0.5).abs() < 1e-12);
        assert_eq!(
            observation_with(rolled, Vector3::zeros())
                .state_with_damage()
                .len(),
            STATE_DIM + NUM_MOTORS
        );
    }
}
