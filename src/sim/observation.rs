//! The robot's state as the paper defines it, and the orientation math derived from it.
//!
//! Layout of [`Observation::state`] for a robot with `n` motors (`10 + 2n` floats; the
//! quadruped's 26): `[0..3]` torso position (world), `[3..7]` torso orientation quaternion (w, x,
//! y, z), `[7..10]` torso linear velocity (world frame), then the `n` joint angles and the `n`
//! joint velocities, joints in motor order ([`StateRanges`] holds the ranges). The damage vector
//! (1 = healthy, one number per motor) is a separate field so that a model may use it or not.
//!
//! The paper's state leaves out the torso's angular velocity. The simulator observes it too
//! ([`Observation::angular_velocity`]), and [`StateSet::AngularVelocity`] appends it (3 more
//! floats) to the state a model sees: with it the planner with a perfect model keeps a robot with
//! a dead knee upright, without it it does not (RESULTS.md, `oracle-observed`).

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

pub use crate::robot::StateRanges;

/// The torso's part of every robot's state: position, orientation, linear velocity.
pub const POS: std::ops::Range<usize> = 0..3;
pub const QUAT: std::ops::Range<usize> = 3..7;
pub const LIN_VEL: std::ops::Range<usize> = 7..10;

/// Which numbers of an observation form the state a dynamics model sees and predicts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateSet {
    /// The paper's numbers ([`Observation::state`]; 26 for the quadruped).
    #[default]
    Paper,
    /// The paper's, then the torso's angular velocity in the torso frame (29 for the quadruped).
    AngularVelocity,
}

impl StateSet {
    /// Length of the model state of a robot with `motors` motors.
    pub fn dim(self, motors: usize) -> usize {
        StateRanges::for_motors(motors).state_dim(self)
    }

    /// The set whose model state has `dim` numbers for a robot with `motors` motors.
    pub fn of_dim(dim: usize, motors: usize) -> Option<Self> {
        [Self::Paper, Self::AngularVelocity]
            .into_iter()
            .find(|set| set.dim(motors) == dim)
    }
}

impl std::fmt::Display for StateSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Paper => "paper",
            Self::AngularVelocity => "angular_velocity",
        })
    }
}

/// One observation: the state (`10 + 2n` floats for `n` motors) plus the damage vector (`n`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub state: Vec<f64>,
    /// 1 = healthy, 0 = dead or locked, k for a motor at fraction k of its torque; one number per
    /// motor, so its length is the robot's motor count.
    pub damage: Vec<f64>,
    /// The torso's angular velocity in the torso frame (rad/s; MuJoCo's free-joint qvel[3..6]),
    /// outside the paper's state. `None` where the source does not carry it (a State message
    /// from a sender that does not observe it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angular_velocity: Option<[f64; 3]>,
}

impl Observation {
    /// The robot's motor count (the damage vector's length).
    pub fn motor_count(&self) -> usize {
        self.damage.len()
    }

    /// Where the parts of this observation's state lie.
    pub fn ranges(&self) -> StateRanges {
        StateRanges::for_motors(self.motor_count())
    }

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
        &self.state[self.ranges().joint_angles]
    }

    pub fn joint_velocities(&self) -> &[f64] {
        &self.state[self.ranges().joint_velocities]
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

    /// The state a model of `set` sees, as f32; `None` when `set` needs the angular velocity and
    /// this observation does not carry it.
    pub fn model_state(&self, set: StateSet) -> Option<Vec<f32>> {
        let paper = self.state.iter().map(|&v| v as f32);
        match set {
            StateSet::Paper => Some(paper.collect()),
            StateSet::AngularVelocity => {
                let omega = self.angular_velocity?;
                Some(paper.chain(omega.iter().map(|&v| v as f32)).collect())
            }
        }
    }

    /// The state with the damage vector appended, as the model sees it when the damage vector is
    /// enabled.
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

    const MOTORS: usize = 8;
    const STATE_DIM: usize = 26;

    fn observation_with(orientation: UnitQuaternion<f64>, velocity: Vector3<f64>) -> Observation {
        let mut state = vec![0.0; STATE_DIM];
        let q = orientation.into_inner();
        state[QUAT].copy_from_slice(&[q.w, q.i, q.j, q.k]);
        state[LIN_VEL].copy_from_slice(velocity.as_slice());
        Observation {
            state,
            damage: vec![1.0; MOTORS],
            angular_velocity: None,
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
            STATE_DIM + MOTORS
        );
    }

    #[test]
    fn the_model_state_appends_the_angular_velocity_only_when_asked_and_carried() {
        let mut obs = observation_with(UnitQuaternion::identity(), Vector3::new(0.5, 0.0, 0.0));
        assert_eq!(obs.model_state(StateSet::Paper).unwrap().len(), STATE_DIM);
        assert_eq!(obs.model_state(StateSet::AngularVelocity), None);
        obs.angular_velocity = Some([0.25, -1.5, 3.0]);
        let extended = obs.model_state(StateSet::AngularVelocity).unwrap();
        assert_eq!(extended.len(), 29);
        assert_eq!(&extended[obs.ranges().angular_velocity], &[0.25, -1.5, 3.0]);
        assert_eq!(extended[LIN_VEL.start], 0.5);
        for motors in [3, 8, 12] {
            for set in [StateSet::Paper, StateSet::AngularVelocity] {
                assert_eq!(StateSet::of_dim(set.dim(motors), motors), Some(set));
            }
        }
        assert_eq!(StateSet::dim(StateSet::Paper, 12), 34);
        assert_eq!(StateSet::of_dim(27, 8), None);
    }
}
