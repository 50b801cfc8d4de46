//! Runs a policy in the environment for one episode and records where the torso went.

use serde::{Deserialize, Serialize};

use super::env::{RobotEnv, SimError, StepResult, Termination};
use super::observation::Observation;
use super::policy::Policy;

/// One control step of a recorded episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryPoint {
    /// Simulated time after the step, s.
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub reward: f64,
}

/// What an episode achieved. The first five keys are the stable interface of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutSummary {
    /// Final minus initial torso x, m.
    pub distance_x: f64,
    /// Final minus initial torso y, m (positive = drifted left).
    pub lateral_drift: f64,
    pub total_reward: f64,
    /// True when the episode ended early because the robot fell, flipped or diverged.
    pub fell: bool,
    /// Control steps taken.
    pub steps: u64,
    pub termination: Option<Termination>,
    /// Final heading minus initial heading, degrees.
    pub heading_change_deg: f64,
    pub damage: String,
    pub seed: u64,
    pub control_period_s: f64,
    pub clamped_actions: u64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The start (t = 0, reward 0) followed by one point per control step.
    pub points: Vec<TrajectoryPoint>,
    pub summary: RolloutSummary,
}

/// Resets `env` with `seed` (keeping its damage) and runs `policy` for up to `steps` control steps,
/// stopping early when the episode is done.
pub fn rollout(
    env: &mut RobotEnv,
    policy: &mut dyn Policy,
    steps: u64,
    seed: u64,
) -> Result<Trajectory, SimError> {
    rollout_observed(env, policy, steps, seed, &mut |_, _, _| {})
}

/// As [`rollout`], calling `on_step(observation, action, result)` after every control step (to
/// record transitions, for instance).
pub fn rollout_observed(
    env: &mut RobotEnv,
    policy: &mut dyn Policy,
    steps: u64,
    seed: u64,
    on_step: &mut dyn FnMut(&Observation, &[f64], &StepResult),
) -> Result<Trajectory, SimError> {
    let mut observation = env.reset(seed);
    policy.reset(seed);
    let start = observation.clone();
    let clamped_before = env.clamped_actions_total();
    let mut points = vec![TrajectoryPoint {
        t: 0.0,
        x: start.state[0],
        y: start.state[1],
        z: start.state[2],
        reward: 0.0,
    }];
    let mut total_reward = 0.0;
    let mut termination = None;
    for step in 0..steps {
        let action = policy.act(&observation, step);
        let result = env.step(&action)?;
        on_step(&observation, &action, &result);
        total_reward += result.reward;
        let s = &result.observation.state;
        points.push(TrajectoryPoint {
            t: result.info.time,
            x: s[0],
            y: s[1],
            z: s[2],
            reward: result.reward,
        });
        observation = result.observation;
        if result.done {
            termination = result.info.termination;
            break;
        }
    }
    let heading_change = (observation.heading() - start.heading()).to_degrees();
    let heading_change_deg = (heading_change + 540.0).rem_euclid(360.0) - 180.0;
    let summary = RolloutSummary {
        distance_x: observation.state[0] - start.state[0],
        lateral_drift: observation.state[1] - start.state[1],
        total_reward,
        fell: termination.is_some(),
        steps: env.steps(),
        termination,
        heading_change_deg,
        damage: env.damage().to_string(),
        seed,
        control_period_s: env.control_period(),
        clamped_actions: env.clamped_actions_total() - clamped_before,
    };
    Ok(Trajectory { points, summary })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::env::EnvConfig;
    use crate::sim::policy::{Gait, RandomPolicy};

    /// The healthy robot under the open-loop trot: 250 steps = 10 s.
    const GAIT_STEPS: u64 = 250;
    /// It must cover at least this much ground on +x in that time.
    const MIN_HEALTHY_DISTANCE_M: f64 = 3.0;

    #[test]
    fn healthy_gait_walks_forward_roughly_straight() {
        let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
        let mut gait = Gait::for_env(&env).unwrap();
        let trajectory = rollout(&mut env, &mut gait, GAIT_STEPS, 0).unwrap();
        let s = &trajectory.summary;
        assert!(!s.fell, "healthy robot fell: {s:?}");
        assert!(
            s.distance_x > MIN_HEALTHY_DISTANCE_M,
            "walked only {} m on +x",
            s.distance_x
        );
        assert!(
            s.lateral_drift.abs() < 0.25 * s.distance_x,
            "veered {} m over {} m",
            s.lateral_drift,
            s.distance_x
        );
        assert_eq!(trajectory.points.len() as u64, GAIT_STEPS + 1);
        // total_reward is the summed x velocity: it times the period is the distance.
        assert!((s.total_reward * s.control_period_s - s.distance_x).abs() < 1e-9);
    }

    #[test]
    fn random_actions_do_not_walk() {
        let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
        let mut trot = Gait::for_env(&env).unwrap();
        let gait = rollout(&mut env, &mut trot, GAIT_STEPS, 0).unwrap();
        let random = rollout(&mut env, &mut RandomPolicy::new(1), GAIT_STEPS, 0).unwrap();
        assert!(random.summary.distance_x.abs() < 0.5 * gait.summary.distance_x);
    }

    #[test]
    fn dead_motors_hurt_the_open_loop_gait() {
        let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
        let mut gait = Gait::for_env(&env).unwrap();
        let healthy = rollout(&mut env, &mut gait, GAIT_STEPS, 0).unwrap().summary;
        // Under the same commands, a dead motor makes the robot veer, turn or lose ground.
        let mut hurt = 0;
        for motor in 0..8 {
            env.set_damage(crate::sim::damage::Damage::dead(&[motor]).unwrap())
                .unwrap();
            let s = rollout(&mut env, &mut gait, GAIT_STEPS, 0).unwrap().summary;
            let veered = (s.lateral_drift - healthy.lateral_drift).abs() > 0.3
                || (s.heading_change_deg - healthy.heading_change_deg).abs() > 20.0;
            let lost = s.distance_x < 0.7 * healthy.distance_x;
            if veered || lost || s.fell {
                hurt += 1;
            }
        }
        assert!(
            hurt >= 6,
            "only {hurt} of 8 dead motors visibly changed the walk"
        );
    }

    /// The hexapod (assets/hexapod.xml + .toml) through the same environment and rollout: 12
    /// motors, a 34-number state, and its sidecar's tripod gait walks it forward. Measured: see the
    /// thresholds' comments.
    #[test]
    fn the_hexapod_walks_its_tripod_gait_through_the_environment() {
        let asset = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml");
        let mut env = RobotEnv::new(EnvConfig {
            asset: Some(asset),
            ..EnvConfig::default()
        })
        .unwrap();
        assert_eq!(env.motor_count(), 12);
        let observation = env.reset(0);
        assert_eq!(
            (observation.state.len(), observation.damage.len()),
            (34, 12)
        );
        let mut gait = Gait::for_env(&env).unwrap();
        assert_eq!(gait.action_at(3).len(), 12);
        let healthy = rollout(&mut env, &mut gait, GAIT_STEPS, 0).unwrap().summary;
        assert!(!healthy.fell, "the healthy hexapod fell: {healthy:?}");
        assert!(
            healthy.distance_x > 4.0 && healthy.lateral_drift.abs() < 0.5,
            "the tripod walked {:.2} m, drifting {:.2} m",
            healthy.distance_x,
            healthy.lateral_drift
        );
        // Its motors are 0..12 for damage too; a thirteenth is refused.
        env.set_damage("11:locked,4".parse().unwrap()).unwrap();
        assert!(env.set_damage("12".parse().unwrap()).is_err());
        let hurt = rollout(&mut env, &mut gait, GAIT_STEPS, 0).unwrap().summary;
        assert_eq!(hurt.damage, "4:dead,11:locked");
        assert_ne!(hurt.distance_x, healthy.distance_x);
    }
}
