//! The simulator itself as the planner's model: every candidate is rolled out on a copy of the
//! MuJoCo robot, started from the real robot's full physics state, with its damage. It is a
//! perfect model of the evaluation's physics, so MPC with it answers a question a learned model
//! cannot: can this planner, reward and action prior walk under this damage at all? What it
//! cannot do is what the learned model's predictions lack.
//!
//! The particles' recurrent state ([`ParticleModel::latent_dim`]) carries MuJoCo's full position
//! and velocity vectors (f32), since the 26-value observation leaves out the torso's angular
//! velocity. The damage vector in a batch is ignored: the copies take the real robot's
//! condition (dead, weak and locked motors, the lock angles) from [`SimulatorModel::observe_robot`].

use std::sync::{Arc, Mutex, PoisonError};

use rayon::prelude::*;

use super::adaptive::EpisodeModel;
use super::particles::{ParticleBatch, ParticleModel, ParticleStep};
use crate::model::ModelError;
use crate::sim::{EnvConfig, RobotEnv, SimError, StateSet};

/// Copies of the robot the candidates are rolled out on, one per worker thread.
pub struct SimulatorModel {
    copies: Vec<Mutex<RobotEnv>>,
    /// The real robot's physics state at the last [`Self::observe_robot`], qpos then qvel.
    robot_state: Mutex<Vec<f32>>,
    physics_dim: usize,
    /// The robot's motor count (the action's length) and state length.
    motors: usize,
    state_dim: usize,
    /// Start the particles with the torso's angular velocity at zero: from what the paper's
    /// 26-value state holds, which leaves it out.
    hide_angular_velocity: bool,
}

impl SimulatorModel {
    /// `workers` copies of the robot `config` describes (at least one).
    pub fn new(config: &EnvConfig, workers: usize) -> Result<Self, SimError> {
        let copies = (0..workers.max(1))
            .map(|_| RobotEnv::new(config.clone()).map(Mutex::new))
            .collect::<Result<Vec<_>, _>>()?;
        let (qpos, qvel) = copies[0].lock().unwrap().physics_state();
        let physics_dim = qpos.len() + qvel.len();
        let motors = copies[0].lock().unwrap().motor_count();
        Ok(Self {
            copies,
            robot_state: Mutex::new(vec![0.0; physics_dim]),
            physics_dim,
            motors,
            state_dim: StateSet::Paper.dim(motors),
            hide_angular_velocity: false,
        })
    }

    /// Particles start with the torso's angular velocity at zero (the rest of the physics state
    /// as the robot's): a probe of what the 26-value state leaves out.
    pub fn hiding_angular_velocity(mut self) -> Self {
        self.hide_angular_velocity = true;
        self
    }

    /// Reads the real robot before a plan: its physics state (the particles' start) and its
    /// condition (every copy's damage and lock angles).
    pub fn observe_robot(&self, robot: &RobotEnv) {
        for copy in &self.copies {
            copy.lock()
                .unwrap_or_else(PoisonError::into_inner)
                .copy_condition_from(robot);
        }
        let (qpos, mut qvel) = robot.physics_state();
        if self.hide_angular_velocity {
            qvel[3..6].iter_mut().for_each(|w| *w = 0.0);
        }
        let mut state = self
            .robot_state
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        state.clear();
        state.extend(qpos.iter().chain(&qvel).map(|&v| v as f32));
    }

    /// The physics state of the last observed robot: every particle's recurrent start.
    pub fn robot_state(&self) -> Vec<f32> {
        self.robot_state
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }
}

impl ParticleModel for SimulatorModel {
    fn state_dim(&self) -> usize {
        self.state_dim
    }

    fn action_dim(&self) -> usize {
        self.motors
    }

    /// One "member": the physics has no epistemic spread.
    fn members(&self) -> usize {
        1
    }

    fn latent_dim(&self) -> usize {
        self.physics_dim
    }

    /// Deterministic: particles of one candidate would all follow the same path.
    fn stochastic(&self) -> bool {
        false
    }

    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let (s, l, a) = (self.state_dim, self.physics_dim, self.motors);
        let rows = batch.actions.len() / a;
        for (what, got, expected) in [
            ("state batch", batch.states.len(), rows * s),
            ("recurrent state batch", batch.latent.len(), rows * l),
            ("next-state output", out.next.len(), rows * s),
            (
                "next recurrent state output",
                out.next_latent.len(),
                rows * l,
            ),
        ] {
            if got != expected {
                return Err(ModelError::Dimension {
                    what,
                    got,
                    expected,
                });
            }
        }
        let per_copy = rows.div_ceil(self.copies.len()).max(1);
        let nq = l - (self.motors + 6);
        out.next
            .par_chunks_mut(per_copy * s)
            .zip(out.next_latent.par_chunks_mut(per_copy * l))
            .enumerate()
            .for_each(|(chunk, (next, next_latent))| {
                let mut copy = self.copies[chunk]
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner);
                let mut qpos = vec![0.0f64; nq];
                let mut qvel = vec![0.0f64; l - nq];
                let first = chunk * per_copy;
                for (i, (next, next_latent)) in next
                    .chunks_exact_mut(s)
                    .zip(next_latent.chunks_exact_mut(l))
                    .enumerate()
                {
                    let row = first + i;
                    let physics = &batch.latent[row * l..(row + 1) * l];
                    let action = &batch.actions[row * a..(row + 1) * a];
                    let finite = physics.iter().chain(action).all(|v| v.is_finite());
                    if !finite {
                        next.fill(f32::NAN);
                        next_latent.fill(f32::NAN);
                        continue;
                    }
                    qpos.iter_mut()
                        .zip(&physics[..nq])
                        .for_each(|(q, &v)| *q = v as f64);
                    qvel.iter_mut()
                        .zip(&physics[nq..])
                        .for_each(|(q, &v)| *q = v as f64);
                    let action: Vec<f64> = action.iter().map(|&v| v as f64).collect();
                    let stepped = copy
                        .set_physics_state(&qpos, &qvel)
                        .and_then(|()| copy.step(&action));
                    match stepped {
                        Ok(result) => {
                            next.iter_mut()
                                .zip(&result.observation.state)
                                .for_each(|(n, &v)| *n = v as f32);
                            let (qpos, qvel) = copy.physics_state();
                            next_latent
                                .iter_mut()
                                .zip(qpos.iter().chain(&qvel))
                                .for_each(|(n, &v)| *n = v as f32);
                        }
                        Err(_) => {
                            next.fill(f32::NAN);
                            next_latent.fill(f32::NAN);
                        }
                    }
                }
            });
        Ok(())
    }
}

/// [`SimulatorModel`] over an episode: it plans from the real robot's state that the episode
/// runner hands to the shared model before every step (`observe_robot`).
pub struct SimulatorEpisode {
    model: Arc<SimulatorModel>,
    start: Vec<f32>,
}

impl SimulatorEpisode {
    pub fn new(model: Arc<SimulatorModel>) -> Self {
        Self {
            start: model.robot_state(),
            model,
        }
    }
}

impl EpisodeModel for SimulatorEpisode {
    fn reset(&mut self) {}

    fn observe(&mut self, _: &[f32], _: &[f32], _: &[f32]) -> Result<(), ModelError> {
        Ok(())
    }

    fn current(&mut self) -> Result<(&dyn ParticleModel, &[f32]), ModelError> {
        self.start = self.model.robot_state();
        Ok((self.model.as_ref(), &self.start))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{Damage, MotorFault};
    use crate::test_robots::QUADRUPED_MOTORS;

    /// The quadruped's state length.
    const STATE_DIM: usize = 26;

    /// A rollout on the model from the robot's state is the robot's own future, step for step,
    /// also with a dead and a locked motor.
    #[test]
    fn a_rollout_on_the_simulator_model_is_the_robots_future() {
        let config = EnvConfig::default();
        let mut robot = RobotEnv::new(config.clone()).unwrap();
        robot.reset(3);
        let mut damage = Damage::none();
        damage.set(2, Some(MotorFault::Dead)).unwrap();
        damage.set(5, Some(MotorFault::Locked)).unwrap();
        robot.set_damage(damage).unwrap();
        for _ in 0..5 {
            robot.step(&[0.3; QUADRUPED_MOTORS]).unwrap();
        }
        let model = SimulatorModel::new(&config, 2).unwrap();
        model.observe_robot(&robot);
        let mut latent = model.robot_state();
        let mut state: Vec<f32> = robot.observe().state.iter().map(|&v| v as f32).collect();
        // Three identical rows, so that each copy gets work and all must agree.
        let rows = 3;
        let mut states = state.repeat(rows);
        let mut latents = latent.repeat(rows);
        let l = model.latent_dim();
        for t in 0..20 {
            let action: Vec<f32> = (0..QUADRUPED_MOTORS)
                .map(|m| ((t * 7 + m) as f32 * 0.37).sin())
                .collect();
            let actions = action.repeat(rows);
            let (mut next, mut next_latent) = (vec![0.0; rows * STATE_DIM], vec![0.0; rows * l]);
            model
                .propagate(
                    &ParticleBatch {
                        context: &[1.0; QUADRUPED_MOTORS],
                        states: &states,
                        latent: &latents,
                        actions: &actions,
                        rows_per_member: rows,
                        noise: None,
                    },
                    &mut ParticleStep {
                        next: &mut next,
                        next_latent: &mut next_latent,
                    },
                )
                .unwrap();
            let truth = robot
                .step(&action.iter().map(|&v| v as f64).collect::<Vec<_>>())
                .unwrap()
                .observation;
            for row in 0..rows {
                for (i, (&predicted, &real)) in next[row * STATE_DIM..(row + 1) * STATE_DIM]
                    .iter()
                    .zip(&truth.state)
                    .enumerate()
                {
                    // f32 round trips of the state each step; the physics itself is the same.
                    assert!(
                        (predicted as f64 - real).abs() < 1e-3,
                        "step {t}, row {row}, state {i}: {predicted} vs {real}"
                    );
                }
            }
            states = next;
            latents = next_latent;
            state.copy_from_slice(&states[..STATE_DIM]);
            latent.copy_from_slice(&latents[..l]);
        }
        // The locked hind knee stayed where it was locked; the copy held it there too.
        assert!((states[10 + 5] as f64 - robot.observe().state[10 + 5]).abs() < 1e-3);

        // The `oracle-observed` probe's copy starts with the torso's angular velocity at zero
        // (qvel[3..6], after the 15 positions), the rest as the robot's.
        let observed = SimulatorModel::new(&config, 1)
            .unwrap()
            .hiding_angular_velocity();
        observed.observe_robot(&robot);
        let (full, hidden) = (model_state_of(&robot), observed.robot_state());
        assert!(full[15 + 3..15 + 6].iter().any(|w| w.abs() > 1e-4));
        assert_eq!(&hidden[15 + 3..15 + 6], &[0.0; 3]);
        assert_eq!(&hidden[..15 + 3], &full[..15 + 3]);
        assert_eq!(&hidden[15 + 6..], &full[15 + 6..]);
    }

    /// A sequence scored on the simulator model from the robot's state is worth what the same
    /// actions earn the robot itself: the true return `hobble objective-mismatch` compares the
    /// learned model's scores against.
    #[test]
    fn a_sequence_scored_on_the_simulator_earns_its_true_return() {
        use crate::plan::cem::{expected_return_from, ScoredStart};
        use crate::plan::reward::{Objective, Reward, RewardSpec};
        let config = EnvConfig::default();
        let mut robot = RobotEnv::new(config.clone()).unwrap();
        robot.reset(5);
        let mut damage = Damage::none();
        damage.set(3, Some(MotorFault::Dead)).unwrap();
        robot.set_damage(damage).unwrap();
        let reward = RewardSpec::walking(Objective::walking())
            .compile(robot.control_period())
            .unwrap();
        let model = SimulatorModel::new(&config, 1).unwrap();
        model.observe_robot(&robot);
        let latent = model.robot_state();
        let mut state: Vec<f32> = robot.observe().state.iter().map(|&v| v as f32).collect();
        let sequence: Vec<f32> = (0..12 * QUADRUPED_MOTORS)
            .map(|i| (i as f32 * 0.29).sin() * 0.5)
            .collect();
        let start = ScoredStart {
            state: &state.clone(),
            latent: &latent,
            context: &robot
                .observe()
                .damage
                .iter()
                .map(|&v| v as f32)
                .collect::<Vec<_>>(),
        };
        let scored = expected_return_from(&model, &reward, &start, &sequence, 1, None, 0).unwrap();
        let mut truth = 0.0f32;
        for action in sequence.chunks_exact(QUADRUPED_MOTORS) {
            let next: Vec<f32> = robot
                .step(&action.iter().map(|&v| v as f64).collect::<Vec<_>>())
                .unwrap()
                .observation
                .state
                .iter()
                .map(|&v| v as f32)
                .collect();
            let mut gained = [0.0f32];
            reward.accumulate(&state, action, &next, &mut gained);
            assert!(
                !reward.terminal(&next),
                "the robot fell: pick other actions"
            );
            truth += gained[0];
            state = next;
        }
        assert!(
            (scored - truth).abs() < 1e-3 * truth.abs().max(1.0),
            "{scored} against {truth}"
        );
    }

    fn model_state_of(robot: &RobotEnv) -> Vec<f32> {
        let (qpos, qvel) = robot.physics_state();
        qpos.iter().chain(&qvel).map(|&v| v as f32).collect()
    }

    #[test]
    fn wrong_sizes_and_non_finite_rows_are_refused_or_marked() {
        let model = SimulatorModel::new(&EnvConfig::default(), 1).unwrap();
        let l = model.latent_dim();
        let states = vec![0.0; STATE_DIM];
        let latent = model.robot_state();
        let mut actions = vec![0.0; QUADRUPED_MOTORS];
        let (mut next, mut next_latent) = (vec![0.0f32; STATE_DIM], vec![0.0f32; l]);
        let short = vec![0.0; l - 1];
        let mut step = |latent: &[f32], actions: &[f32], next: &mut [f32]| {
            model.propagate(
                &ParticleBatch {
                    context: &[],
                    states: &states,
                    latent,
                    actions,
                    rows_per_member: 1,
                    noise: None,
                },
                &mut ParticleStep {
                    next,
                    next_latent: &mut next_latent,
                },
            )
        };
        let error = step(&short, &actions, &mut next).unwrap_err();
        assert!(error.to_string().contains("recurrent state"), "{error}");
        actions[3] = f32::NAN;
        step(&latent, &actions, &mut next).unwrap();
        assert!(next.iter().all(|v| v.is_nan()));
    }
}
