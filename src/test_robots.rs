//! What the unit tests know of the shipped quadruped (`assets/quadruped.xml` with
//! `assets/quadruped.toml`), written out so that a test can size an array or state an expectation
//! by it: its motor count, motor names and state layout. `robot::tests` pins these against the
//! quadruped's description, so they cannot drift from the asset. Library code never uses them: it
//! takes its sizes from the robot it drives (`robot::RobotDescription`).

use crate::model::StateLayout;
use crate::sim::StateSet;

/// The shipped quadruped's motors: 4 legs of hip and knee.
pub const QUADRUPED_MOTORS: usize = 8;

/// Its motors' names in actuator order.
pub const QUADRUPED_MOTOR_NAMES: [&str; QUADRUPED_MOTORS] = [
    "fl_hip", "fl_knee", "fr_hip", "fr_knee", "hl_hip", "hl_knee", "hr_hip", "hr_knee",
];

/// Its paper-state layout: 26 numbers (x, y left out of the input; the quaternion at 3), 8
/// actions, an 8-long damage vector.
pub fn quadruped_layout() -> StateLayout {
    quadruped_layout_with(StateSet::Paper)
}

/// Its layout with the model state `set` (26 or 29 numbers).
pub fn quadruped_layout_with(set: StateSet) -> StateLayout {
    StateLayout {
        state_dim: set.dim(QUADRUPED_MOTORS),
        action_dim: QUADRUPED_MOTORS,
        context_dim: QUADRUPED_MOTORS,
        dropped_inputs: vec![0, 1],
        quaternion: Some(3),
    }
}
