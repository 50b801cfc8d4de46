//! Rewards are data: a [`RewardSpec`] (serde, swappable between two plans) is compiled into a
//! [`Reward`] that scores a batch of predicted transitions.

use serde::{Deserialize, Serialize};

use crate::sim::observation::{LIN_VEL, QUAT};

/// Scores predicted transitions. Implementations must be pure functions of their inputs.
pub trait Reward: Sync {
    /// `states`, `next_states`: [rows, S]; `actions`: [rows, A]; adds each row's reward to `out`.
    fn accumulate(&self, states: &[f32], actions: &[f32], next_states: &[f32], out: &mut [f32]);

    /// Whether a predicted state ends the episode (the robot fell). The planner then charges
    /// [`Self::termination_penalty`] once and counts no later reward of that particle.
    fn terminal(&self, _next_state: &[f32]) -> bool {
        false
    }

    fn termination_penalty(&self) -> f32 {
        0.0
    }
}

/// What the robot should do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Objective {
    /// Torso velocity along world +x, m/s (the paper's reward).
    ForwardVelocity,
    /// Torso velocity along a commanded heading, degrees counter-clockwise from +x.
    HeadingVelocity { heading_deg: f64 },
    /// Hold a speed along a heading: reward = -(v - speed)^2.
    TargetSpeed { speed: f64, heading_deg: f64 },
}

impl Objective {
    /// The walking recipe's objective: hold 0.8 m/s along +x. Planned at half the sampled
    /// noise (`PlannerConfig::walking`), maximising the speed instead walked faster where it
    /// stayed up and fell 1-4 times a minute with a locked fr_knee (results/walking-noise-scale);
    /// holding 0.8 m/s, 2 of 95 episodes of 60 s fell, both with the fl_knee locked
    /// (results/walking-shipped-speed).
    pub fn walking() -> Self {
        Objective::TargetSpeed {
            speed: WALKING_SPEED_M_S,
            heading_deg: 0.0,
        }
    }
}

/// The speed the walking recipe holds, m/s ([`Objective::walking`]).
pub const WALKING_SPEED_M_S: f64 = 0.8;

/// What a dead joint (a gait leg's knee, or its hip) changes in a [`RewardSpec`]: each key set
/// replaces the spec's.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeadJointReward {
    /// Torso height to hold, m (at the spec's `height_cost`).
    pub height_target: Option<f64>,
    pub heading_cost: Option<f64>,
    /// Tilt beyond which a predicted state is a fall, degrees.
    pub fall_tilt_deg: Option<f64>,
}

/// Which of a gait leg's joints are dead, as far as the reward follows the damage
/// ([`RewardSpec::in_force`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeadJoints {
    pub knee: bool,
    pub hip: bool,
}

/// A reward: one objective plus optional penalties. Defaults: forward velocity, no penalties, no
/// termination (the paper's reward).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardSpec {
    pub objective: Objective,
    /// Weight of the control effort penalty, times the sum of squared actions.
    pub control_cost: f64,
    /// Weight of the tilt penalty, times (1 - cos tilt) of the torso.
    pub tilt_cost: f64,
    /// Torso height to hold, m; penalised as height_cost * (z - height)^2 when set.
    pub height_target: Option<f64>,
    pub height_cost: f64,
    /// Keys replaced while a leg's knee motor is dead (not locked): a knee that folds cannot
    /// hold its leg's length, and the robot with one walks only crouched and free to yaw within
    /// its stride (results/walking-dead-knee). `None`: the reward does not follow the damage.
    /// Applied by [`RewardSpec::in_force`] where the fault's kind is known (the sim's damage
    /// events, or the damage an evaluation sets); the damage vector says 0 for dead and locked
    /// alike.
    pub dead_knee: Option<DeadJointReward>,
    /// Keys replaced while a leg's hip motor is dead (not locked): the walking recipe counts a
    /// prediction tilted 30° as a fall instead of 45°, under which the dead front hips fall far
    /// less (results/walking-dead-hip). Applied as `dead_knee` is; with a dead knee too, the
    /// knee's keys win where both set one.
    pub dead_hip: Option<DeadJointReward>,
    /// Weight of the heading penalty, times (1 - cos(yaw - objective heading)): keeps the torso
    /// pointing where it should walk (a dead motor turns the trot off course).
    pub heading_cost: f64,
    /// Charged once when a predicted state is a fall (below `fall_height` or tilted beyond
    /// `fall_tilt_deg`); that particle earns nothing afterwards. 0: falls are not predicted.
    pub fall_penalty: f64,
    /// Torso height below which a predicted state is a fall, m (the sim resets at 0.12).
    pub fall_height: f64,
    /// Tilt beyond which a predicted state is a fall, degrees (the sim resets at 74.5).
    pub fall_tilt_deg: f64,
}

impl Default for RewardSpec {
    fn default() -> Self {
        Self {
            objective: Objective::ForwardVelocity,
            control_cost: 0.0,
            tilt_cost: 0.0,
            height_target: None,
            height_cost: 0.0,
            dead_knee: None,
            dead_hip: None,
            heading_cost: 0.0,
            fall_penalty: 0.0,
            fall_height: 0.15,
            fall_tilt_deg: 45.0,
        }
    }
}

impl RewardSpec {
    /// The walking recipe (the services' default, `hobble evaluate`'s and the shipped model's):
    /// `objective` plus an upright posture, the commanded heading, and predicted falls charged.
    /// The torso is held at the walking height (0.34-0.35 m healthy) firmly enough that sinking
    /// 6 cm costs twice what a step of forward speed earns: a robot that settles onto a dead leg
    /// lets that thigh swing onto its joint limit, and there it stalls for good
    /// (results/fault-mid-walk, hl_hip dead mid-walk: with 0.3 m at 20 one of 10 fault times
    /// stalled; at 0.34 m and 300 none of 30, each walking 1.5-2.5 m farther on average).
    /// The heading is held at 100: at 10 a dead fr_hip turns the robot 127°/min, a locked
    /// fr_knee 56 and a dead hr_hip keeps it turning on the spot; at 100 they drift 17, 2 and
    /// 1°/min and meet the walking targets (12 of the 19 cases instead of 8). The price is speed
    /// on the straight walks: healthy 0.82 m/s instead of 1.17 (results/walking against
    /// results/walking-heading-10, the same cases and seeds).
    /// Of the rewards tried, a dead knee walks only crouched at 0.28 m with the heading held
    /// loosely: at 5 a dead fr_knee walks 0.171 m/s and a dead hr_knee 0.152, neither falling
    /// (at 10 0.149 and 0.136; at 3 they drift more, at 30 they slow); at 0.34 m and 100 both
    /// stand, and at 0.28 m and 100 the fr_knee stands and the hr_knee creeps at 0.05 m/s
    /// (results/walking-dead-knee). A locked knee keeps its leg's length and walks best at the
    /// default height (results/walking-crouch). With a dead hip a predicted tilt of 30° counts as
    /// a fall: the dead front hips fell 2 times in 20 episodes of 60 s instead of 15 (a fall
    /// penalty of 100 or a risk-averse score helped less), the hind hips walk as before
    /// (results/walking-dead-hip).
    pub fn walking(objective: Objective) -> Self {
        Self {
            objective,
            tilt_cost: 1.0,
            height_target: Some(0.34),
            height_cost: 300.0,
            dead_knee: Some(DeadJointReward {
                height_target: Some(0.28),
                heading_cost: Some(5.0),
                ..DeadJointReward::default()
            }),
            dead_hip: Some(DeadJointReward {
                fall_tilt_deg: Some(30.0),
                ..DeadJointReward::default()
            }),
            heading_cost: 100.0,
            fall_penalty: 20.0,
            ..Self::default()
        }
    }

    /// Velocity along a heading (the `hobble reward --heading` shortcut).
    pub fn heading(heading_deg: f64) -> Self {
        Self {
            objective: Objective::HeadingVelocity { heading_deg },
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        let finite = |name: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(format!("`{name}` must be finite"))
            }
        };
        let non_negative = |name: &str, v: f64| {
            finite(name, v)?;
            if v < 0.0 {
                return Err(format!("`{name}` must not be negative"));
            }
            Ok(())
        };
        let fall_tilt = |name: &str, degrees: f64| {
            if degrees > 0.0 && degrees <= 180.0 {
                Ok(())
            } else {
                Err(format!("`{name}` must lie in (0, 180]"))
            }
        };
        match &self.objective {
            Objective::ForwardVelocity => {}
            Objective::HeadingVelocity { heading_deg } => finite("heading_deg", *heading_deg)?,
            Objective::TargetSpeed { speed, heading_deg } => {
                finite("speed", *speed)?;
                finite("heading_deg", *heading_deg)?;
            }
        }
        for (name, weight) in [
            ("control_cost", self.control_cost),
            ("tilt_cost", self.tilt_cost),
            ("height_cost", self.height_cost),
            ("heading_cost", self.heading_cost),
            ("fall_penalty", self.fall_penalty),
            ("fall_height", self.fall_height),
        ] {
            non_negative(name, weight)?;
        }
        if let Some(h) = self.height_target {
            finite("height_target", h)?;
        }
        fall_tilt("fall_tilt_deg", self.fall_tilt_deg)?;
        for (joint, keys) in [("dead_knee", &self.dead_knee), ("dead_hip", &self.dead_hip)] {
            let Some(keys) = keys else { continue };
            if let Some(w) = keys.heading_cost {
                non_negative(&format!("{joint}.heading_cost"), w)?;
            }
            if let Some(h) = keys.height_target {
                finite(&format!("{joint}.height_target"), h)?;
            }
            if let Some(tilt) = keys.fall_tilt_deg {
                fall_tilt(&format!("{joint}.fall_tilt_deg"), tilt)?;
            }
        }
        Ok(())
    }

    /// The spec the planner scores with while the robot's gait legs have the joints `dead`:
    /// with the keys [`Self::dead_hip`] sets replaced while a hip is dead, then those
    /// [`Self::dead_knee`] sets while a knee is.
    pub fn in_force(&self, dead: DeadJoints) -> RewardSpec {
        let mut spec = self.clone();
        for (is_dead, keys) in [(dead.hip, &self.dead_hip), (dead.knee, &self.dead_knee)] {
            if let (true, Some(replaced)) = (is_dead, keys) {
                spec.height_target = replaced.height_target.or(spec.height_target);
                spec.heading_cost = replaced.heading_cost.unwrap_or(spec.heading_cost);
                spec.fall_tilt_deg = replaced.fall_tilt_deg.unwrap_or(spec.fall_tilt_deg);
            }
        }
        spec
    }

    /// The commanded heading, degrees counter-clockwise from +x.
    pub fn heading_deg(&self) -> f64 {
        match self.objective {
            Objective::ForwardVelocity => 0.0,
            Objective::HeadingVelocity { heading_deg }
            | Objective::TargetSpeed { heading_deg, .. } => heading_deg,
        }
    }

    /// The reward for hobble's quadruped state layout and a control period of `dt` seconds.
    pub fn compile(&self, dt: f64) -> Result<LeggedReward, String> {
        self.validate()?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err("the control period must be positive".into());
        }
        let (direction, target) = match self.objective {
            Objective::ForwardVelocity => ((1.0, 0.0), None),
            Objective::HeadingVelocity { heading_deg } => (unit(heading_deg), None),
            Objective::TargetSpeed { speed, heading_deg } => {
                (unit(heading_deg), Some(speed as f32))
            }
        };
        Ok(LeggedReward {
            direction: (direction.0 as f32, direction.1 as f32),
            target_speed: target,
            inverse_dt: (1.0 / dt) as f32,
            control_cost: self.control_cost as f32,
            tilt_cost: self.tilt_cost as f32,
            height: self
                .height_target
                .map(|h| (h as f32, self.height_cost as f32)),
            heading_cost: self.heading_cost as f32,
            fall_penalty: self.fall_penalty as f32,
            fall_height: self.fall_height as f32,
            fall_cos_tilt: self.fall_tilt_deg.to_radians().cos() as f32,
        })
    }
}

fn unit(heading_deg: f64) -> (f64, f64) {
    let h = heading_deg.to_radians();
    (h.cos(), h.sin())
}

/// A compiled [`RewardSpec`] for any legged robot's state (it reads only the torso's part).
#[derive(Debug, Clone, PartialEq)]
pub struct LeggedReward {
    direction: (f32, f32),
    target_speed: Option<f32>,
    inverse_dt: f32,
    control_cost: f32,
    tilt_cost: f32,
    height: Option<(f32, f32)>,
    heading_cost: f32,
    fall_penalty: f32,
    fall_height: f32,
    /// cos of the fall tilt: a state whose cos(tilt) is below this has fallen.
    fall_cos_tilt: f32,
}

/// cos(tilt) of a (possibly off-norm) predicted quaternion w, x, y, z: the world-z component of
/// the torso's up axis, 1 - 2 (qx^2 + qy^2) / |q|^2.
fn cos_tilt(q: &[f32]) -> f32 {
    let norm2 = q.iter().map(|v| v * v).sum::<f32>().max(1e-12);
    1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]) / norm2
}

/// The torso's heading direction (cos yaw, sin yaw), unnormalised: the ground-plane projection of
/// its forward axis.
fn forward_axis(q: &[f32]) -> (f32, f32) {
    let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
    (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z))
}

impl Reward for LeggedReward {
    fn accumulate(&self, states: &[f32], actions: &[f32], next_states: &[f32], out: &mut [f32]) {
        let action_dim = actions.len() / out.len().max(1);
        // The torso's position, orientation and velocity lead every robot's model state
        // (`sim::observation`); the reward reads only those, so it serves any legged robot.
        let state_dim = states.len() / out.len().max(1);
        debug_assert!(state_dim >= LIN_VEL.end);
        for (r, reward) in out.iter_mut().enumerate() {
            let s = &states[r * state_dim..(r + 1) * state_dim];
            let n = &next_states[r * state_dim..(r + 1) * state_dim];
            // Mean velocity over the control period, as the environment's own reward.
            let speed = ((n[0] - s[0]) * self.direction.0 + (n[1] - s[1]) * self.direction.1)
                * self.inverse_dt;
            let mut value = match self.target_speed {
                None => speed,
                Some(target) => -(speed - target).powi(2),
            };
            if self.control_cost > 0.0 {
                let a = &actions[r * action_dim..(r + 1) * action_dim];
                value -= self.control_cost * a.iter().map(|v| v * v).sum::<f32>();
            }
            if self.tilt_cost > 0.0 {
                value -= self.tilt_cost * (1.0 - cos_tilt(&n[QUAT]));
            }
            if self.heading_cost > 0.0 {
                let (fx, fy) = forward_axis(&n[QUAT]);
                let length = (fx * fx + fy * fy).sqrt().max(1e-6);
                let cos_error = (fx * self.direction.0 + fy * self.direction.1) / length;
                value -= self.heading_cost * (1.0 - cos_error);
            }
            if let Some((height, weight)) = self.height {
                value -= weight * (n[2] - height).powi(2);
            }
            *reward += value;
        }
    }

    fn terminal(&self, next_state: &[f32]) -> bool {
        self.fall_penalty > 0.0
            && (next_state[2] < self.fall_height
                || cos_tilt(&next_state[QUAT]) < self.fall_cos_tilt
                || !next_state[2].is_finite())
    }

    fn termination_penalty(&self) -> f32 {
        self.fall_penalty
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(x: f32, y: f32, z: f32, quat: [f32; 4]) -> Vec<f32> {
        let mut s = vec![0.0; 26];
        s[0] = x;
        s[1] = y;
        s[2] = z;
        s[3..7].copy_from_slice(&quat);
        s
    }

    #[test]
    fn the_angular_velocity_after_the_paper_state_does_not_change_the_reward() {
        let tilted = [0.95, 0.2, 0.1, 0.2];
        let rows = [
            (
                state(0.0, 0.0, 0.35, [1.0, 0.0, 0.0, 0.0]),
                state(0.03, 0.01, 0.33, tilted),
            ),
            (
                state(0.5, 0.2, 0.3, tilted),
                state(0.49, 0.25, 0.2, [0.7, 0.7, 0.1, 0.0]),
            ),
        ];
        let extend = |s: &[f32], omega: f32| {
            let mut e = s.to_vec();
            e.extend([omega, -omega, 2.0 * omega]);
            e
        };
        let reward = RewardSpec::walking(Objective::ForwardVelocity)
            .compile(0.04)
            .unwrap();
        let actions = vec![0.1; 16];
        let (mut paper, mut extended) = ([0.0; 2], [0.0; 2]);
        let flat = |f: &dyn Fn(usize) -> Vec<f32>| (0..2).flat_map(f).collect::<Vec<f32>>();
        reward.accumulate(
            &flat(&|r| rows[r].0.clone()),
            &actions,
            &flat(&|r| rows[r].1.clone()),
            &mut paper,
        );
        reward.accumulate(
            &flat(&|r| extend(&rows[r].0, 3.0)),
            &actions,
            &flat(&|r| extend(&rows[r].1, -5.0)),
            &mut extended,
        );
        assert_eq!(paper, extended);
        assert!(paper[0] != paper[1]);
    }

    #[test]
    fn objectives_score_motion_along_their_heading() {
        let upright = [1.0, 0.0, 0.0, 0.0];
        let before = state(0.0, 0.0, 0.35, upright);
        let after = state(0.04, 0.0, 0.35, upright); // 1 m/s along +x over 0.04 s
        let action = vec![0.0; 8];
        let score = |spec: RewardSpec| {
            let mut out = [0.0];
            spec.compile(0.04)
                .unwrap()
                .accumulate(&before, &action, &after, &mut out);
            out[0]
        };
        assert!((score(RewardSpec::default()) - 1.0).abs() < 1e-5);
        assert!((score(RewardSpec::heading(180.0)) + 1.0).abs() < 1e-5);
        assert!(score(RewardSpec::heading(90.0)).abs() < 1e-5);
        let hold = RewardSpec {
            objective: Objective::TargetSpeed {
                speed: 0.5,
                heading_deg: 0.0,
            },
            ..RewardSpec::default()
        };
        assert!((score(hold) + 0.25).abs() < 1e-5);

        let tilted = state(0.04, 0.0, 0.35, [0.9238795, 0.3826834, 0.0, 0.0]); // rolled 45 degrees
        let penalised = RewardSpec {
            tilt_cost: 1.0,
            ..RewardSpec::default()
        };
        let mut out = [0.0];
        penalised
            .compile(0.04)
            .unwrap()
            .accumulate(&before, &action, &tilted, &mut out);
        assert!((out[0] - (1.0 - (1.0 - std::f32::consts::FRAC_1_SQRT_2))).abs() < 1e-4);
    }

    #[test]
    fn specs_round_trip_through_toml_and_reject_bad_values() {
        let spec = RewardSpec {
            objective: Objective::HeadingVelocity { heading_deg: 90.0 },
            control_cost: 0.01,
            ..RewardSpec::default()
        };
        let text = toml::to_string(&spec).unwrap();
        assert_eq!(toml::from_str::<RewardSpec>(&text).unwrap(), spec);
        let walking = RewardSpec::walking(Objective::ForwardVelocity);
        let text = toml::to_string(&walking).unwrap();
        assert_eq!(toml::from_str::<RewardSpec>(&text).unwrap(), walking);
        let inline = "height_target = 0.34\ndead_knee = { height_target = 0.28 }";
        let parsed: RewardSpec = toml::from_str(inline).unwrap();
        let knee = DeadJoints {
            knee: true,
            hip: false,
        };
        assert_eq!(parsed.in_force(knee).height_target, Some(0.28));
        assert_eq!(
            parsed.in_force(DeadJoints::default()).height_target,
            Some(0.34)
        );
        // With a hip and a knee dead both sets apply, the knee's winning where both set a key.
        let both = RewardSpec {
            dead_hip: Some(DeadJointReward {
                height_target: Some(0.30),
                fall_tilt_deg: Some(30.0),
                ..DeadJointReward::default()
            }),
            ..parsed.clone()
        };
        let hip = DeadJoints {
            knee: false,
            hip: true,
        };
        let in_force = both.in_force(DeadJoints {
            knee: true,
            hip: true,
        });
        assert_eq!(
            (in_force.height_target, in_force.fall_tilt_deg),
            (Some(0.28), 30.0)
        );
        let in_force = both.in_force(hip);
        assert_eq!(
            (in_force.height_target, in_force.fall_tilt_deg),
            (Some(0.30), 30.0)
        );
        assert_eq!(both.in_force(knee).fall_tilt_deg, 45.0);
        let tilted = RewardSpec {
            dead_hip: Some(DeadJointReward {
                fall_tilt_deg: Some(0.0),
                ..DeadJointReward::default()
            }),
            ..RewardSpec::default()
        };
        assert!(tilted
            .compile(0.04)
            .unwrap_err()
            .contains("dead_hip.fall_tilt_deg"));
        assert!(toml::from_str::<RewardSpec>("dead_knee = { crouch = 1 }").is_err());
        let bad = RewardSpec {
            control_cost: -1.0,
            ..RewardSpec::default()
        };
        assert!(bad.compile(0.04).unwrap_err().contains("control_cost"));
        let nan = RewardSpec::heading(f64::NAN);
        assert!(nan.compile(0.04).unwrap_err().contains("heading_deg"));
        assert!(toml::from_str::<RewardSpec>("speed_bonus = 3").is_err());
    }
}
