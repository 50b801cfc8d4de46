//! The planner on models whose optimum is known in closed form, and on the real simulator.

use std::sync::Arc;

use super::*;
use crate::model::ModelError;

/// A quadruped-shaped point mass: action components 0 and 1 are the torso's x and y velocity for
/// the step (m/s); nothing else moves. Optionally returns NaN when action 0 exceeds a threshold.
struct ToyWalker {
    members: usize,
    dt: f32,
    nan_above: Option<f32>,
}

impl ParticleModel for ToyWalker {
    fn state_dim(&self) -> usize {
        26
    }
    fn action_dim(&self) -> usize {
        8
    }
    fn members(&self) -> usize {
        self.members
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let ParticleBatch {
            states, actions, ..
        } = *batch;
        let next = &mut *out.next;
        next.copy_from_slice(states);
        for (n, a) in next.chunks_exact_mut(26).zip(actions.chunks_exact(8)) {
            n[0] += self.dt * a[0];
            n[1] += self.dt * a[1];
            if self.nan_above.is_some_and(|limit| a[0] > limit) {
                n[0] = f32::NAN;
            }
        }
        Ok(())
    }
}

/// A double integrator, state [x, v], one action: v' = v + dt a, x' = x + dt v'.
struct DoubleIntegrator {
    dt: f32,
}

impl ParticleModel for DoubleIntegrator {
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn members(&self) -> usize {
        2
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let ParticleBatch {
            states, actions, ..
        } = *batch;
        let next = &mut *out.next;
        for ((n, s), a) in next
            .chunks_exact_mut(2)
            .zip(states.chunks_exact(2))
            .zip(actions)
        {
            n[1] = s[1] + self.dt * a;
            n[0] = s[0] + self.dt * n[1];
        }
        Ok(())
    }
}

/// Reward = x velocity over the step.
struct Velocity {
    dt: f32,
}

impl Reward for Velocity {
    fn accumulate(&self, states: &[f32], _: &[f32], next: &[f32], out: &mut [f32]) {
        for (r, o) in out.iter_mut().enumerate() {
            *o += (next[2 * r] - states[2 * r]) / self.dt;
        }
    }
}

fn small(horizon: usize, iterations: usize, seed: u64) -> PlannerConfig {
    PlannerConfig {
        horizon,
        candidates: 100,
        particles: 2,
        iterations,
        seed,
        ..PlannerConfig::paper()
    }
}

/// Summed reward of always pushing with a = 1 from rest: sum over t of (t + 1) dt.
fn analytic_optimum(horizon: usize, dt: f32) -> f32 {
    (1..=horizon).map(|t| t as f32 * dt).sum()
}

#[test]
fn reaches_the_analytic_optimum_of_a_double_integrator() {
    let model = DoubleIntegrator { dt: 0.1 };
    let reward = Velocity { dt: 0.1 };
    let mut planner = CemPlanner::new(small(10, 15, 1), 1, 2).unwrap();
    let plan = planner.plan(&model, &reward, &[0.0, 0.0], &[]).unwrap();
    let optimum = analytic_optimum(10, 0.1);
    // The optimum (full thrust throughout) sits on the action bound, which CEM approaches only
    // asymptotically: PETS's variance cap shrinks the search as the mean nears a bound.
    assert!(
        plan.best_score > 0.8 * optimum,
        "best {} vs optimum {optimum}",
        plan.best_score
    );
    assert!(
        plan.action[0] > 0.7,
        "first action {} should push near full thrust",
        plan.action[0]
    );
    assert_eq!(plan.invalid_scores, 0);
    assert_eq!(plan.model_rows, 100 * 2 * 10 * plan.iterations);
}

#[test]
fn warm_start_converges_in_fewer_iterations_and_seeds_repeat() {
    let model = DoubleIntegrator { dt: 0.1 };
    let reward = Velocity { dt: 0.1 };
    let optimum = analytic_optimum(10, 0.1);
    // Iterations until the elites' mean score is within 20% of the optimum from that state.
    let first_good = |plan: &Plan, v: f32| {
        plan.elite_scores
            .iter()
            .position(|s| *s > 0.8 * (optimum + 10.0 * v))
            .map(|i| i + 1)
            .unwrap_or(usize::MAX)
    };

    let mut warm = CemPlanner::new(small(10, 12, 2), 1, 2).unwrap();
    warm.plan(&model, &reward, &[0.0, 0.0], &[]).unwrap();
    // One step later (pushed at full thrust), plan again from the warm start ...
    let warm_plan = warm.plan(&model, &reward, &[0.01, 0.1], &[]).unwrap();
    // ... and from scratch.
    let mut cold = CemPlanner::new(
        PlannerConfig {
            warm_start: false,
            ..small(10, 12, 2)
        },
        1,
        2,
    )
    .unwrap();
    let cold_plan = cold.plan(&model, &reward, &[0.01, 0.1], &[]).unwrap();
    let (w, c) = (first_good(&warm_plan, 0.1), first_good(&cold_plan, 0.1));
    assert!(
        c < usize::MAX,
        "the cold start never got within 20%: {:?}",
        cold_plan.elite_scores
    );
    assert!(
        w < c,
        "warm start took {w} iterations, cold {c} (elite scores {:?} vs {:?})",
        warm_plan.elite_scores,
        cold_plan.elite_scores
    );

    let again = CemPlanner::new(small(10, 5, 2), 1, 2)
        .unwrap()
        .plan(&model, &reward, &[0.0, 0.0], &[])
        .unwrap();
    let first = CemPlanner::new(small(10, 5, 2), 1, 2)
        .unwrap()
        .plan(&model, &reward, &[0.0, 0.0], &[])
        .unwrap();
    assert_eq!(again.sequence, first.sequence, "same seed, same plan");
}

#[test]
fn changing_the_reward_spec_between_plans_reverses_the_motion() {
    use crate::sim::{Observation, Policy};
    let model: Arc<dyn ParticleModel + Send> = Arc::new(ToyWalker {
        members: 2,
        dt: 0.04,
        nan_above: None,
    });
    let mut mpc = MpcPolicy::new(
        small(8, 10, 3),
        model,
        &RewardSpec::heading(0.0),
        &crate::robot::RobotDescription::quadruped().unwrap(),
        0.04,
    )
    .unwrap();
    let mut observation = Observation {
        state: vec![0.0; 26],
        damage: vec![1.0; 8],
        angular_velocity: None,
    };
    observation.state[2] = 0.35;
    observation.state[3] = 1.0;
    let forward = mpc.act(&observation, 0);
    mpc.set_reward(&RewardSpec::heading(180.0)).unwrap();
    let backward = mpc.act(&observation, 1);
    mpc.set_reward(&RewardSpec::heading(90.0)).unwrap();
    let left = mpc.act(&observation, 2);
    assert!(forward[0] > 0.5, "+x heading: x command {}", forward[0]);
    assert!(backward[0] < -0.5, "-x heading: x command {}", backward[0]);
    assert!(
        left[1] > 0.5 && left[0].abs() < 0.5,
        "+y heading: commands {:?}",
        &left[..2]
    );
    assert_eq!(mpc.failed_plans, 0);
}

#[test]
fn actions_that_make_the_model_return_nan_are_never_chosen() {
    let model = ToyWalker {
        members: 2,
        dt: 0.04,
        nan_above: Some(0.3),
    };
    let mut state = vec![0.0f32; 26];
    state[3] = 1.0;
    let forward = RewardSpec::default().compile(0.04).unwrap();
    for propagation in [Propagation::TsInf, Propagation::Ts1] {
        let mut planner = CemPlanner::new(
            PlannerConfig {
                propagation,
                ..small(6, 8, 4)
            },
            8,
            2,
        )
        .unwrap();
        for _ in 0..3 {
            let plan = planner.plan(&model, &forward, &state, &[1.0; 8]).unwrap();
            assert!(
                plan.invalid_scores > 0,
                "the sampler should have tried the forbidden region"
            );
            assert!(
                plan.action[0] <= 0.3,
                "chose {} where the model returns NaN",
                plan.action[0]
            );
            assert!(plan.sequence.iter().step_by(8).all(|a| *a <= 0.3));
            assert!(plan.best_score.is_finite());
            // It still pushes as hard as the model allows.
            assert!(plan.action[0] > 0.05, "first action {}", plan.action[0]);
        }
    }
}

#[test]
fn bad_configs_and_states_are_clear_errors() {
    let err = CemPlanner::new(
        PlannerConfig {
            particles: 7,
            ..PlannerConfig::paper()
        },
        8,
        5,
    )
    .err()
    .unwrap();
    assert!(
        err.to_string().contains("multiple of the ensemble size"),
        "{err}"
    );
    let err = CemPlanner::new(
        PlannerConfig {
            horizon: 0,
            ..PlannerConfig::paper()
        },
        8,
        5,
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("horizon"), "{err}");
    let model = DoubleIntegrator { dt: 0.1 };
    let mut planner = CemPlanner::new(small(5, 1, 0), 1, 2).unwrap();
    assert!(matches!(
        planner.plan(&model, &Velocity { dt: 0.1 }, &[0.0], &[]),
        Err(PlanError::StateDimension {
            got: 1,
            expected: 2
        })
    ));
    assert!(matches!(
        planner.plan(&model, &Velocity { dt: 0.1 }, &[f32::NAN, 0.0], &[]),
        Err(PlanError::StateNotFinite(0))
    ));
    assert!(
        PlannerConfig::preset("realtime-cpu").is_some() && PlannerConfig::preset("fast").is_none()
    );
}

/// The whole loop on the real simulator, at a small budget: random-action data, two rounds of
/// planning and retraining, then the healthy robot must walk forward clearly more than random.
#[test]
fn learned_model_plus_cem_walks_the_real_quadruped_forward() {
    use crate::model::{fit, DynamicsModel, FastEnsemble, ModelConfig, ReplayBuffer};
    use crate::sim::{rollout, rollout_observed, EnvConfig, Policy, RandomPolicy, RobotEnv};

    let layout = crate::test_robots::quadruped_layout();
    let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
    let dt = env.control_period();
    let mut replay = ReplayBuffer::new(layout.state_dim, layout.action_dim, layout.context_dim);
    let mut episode = 0u64;
    let mut record =
        |env: &mut RobotEnv, policy: &mut dyn Policy, steps: u64, replay: &mut ReplayBuffer| {
            let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            let trajectory =
                rollout_observed(env, policy, steps, episode, &mut |obs, action, result| {
                    replay
                        .push(
                            episode,
                            &f(&obs.state),
                            &f(action),
                            &f(&result.observation.state),
                            &f(&obs.damage),
                        )
                        .unwrap();
                })
                .unwrap();
            episode += 1;
            trajectory.summary.distance_x
        };
    for seed in 0..12 {
        record(&mut env, &mut RandomPolicy::new(seed), 200, &mut replay);
    }
    let config = ModelConfig {
        ensemble_size: 2,
        hidden: vec![200, 200],
        weight_decay: vec![2.5e-5, 5e-5, 1e-4],
        future_steps: 1,
        epochs: 30,
        patience: 0,
        batch_size: 128,
        seed: 1,
        ..ModelConfig::default()
    };
    let mut model = DynamicsModel::new(config, layout).unwrap();
    let planner = PlannerConfig {
        horizon: 15,
        candidates: 200,
        particles: 2,
        iterations: 5,
        seed: 2,
        ..PlannerConfig::paper()
    };
    let mut walked = 0.0;
    for round in 0..3 {
        fit(&mut model, &replay).unwrap();
        let particles: Arc<dyn ParticleModel + Send> =
            Arc::new(EnsembleParticles::new(FastEnsemble::from_model(&model)));
        let mut mpc = MpcPolicy::new(
            planner.clone(),
            particles,
            &RewardSpec::default(),
            env.robot(),
            dt,
        )
        .unwrap();
        walked = record(&mut env, &mut mpc, 100, &mut replay);
        eprintln!(
            "round {round}: MPC walked {walked:.2} m in 100 steps ({} transitions)",
            replay.len()
        );
    }
    let random = rollout(&mut env, &mut RandomPolicy::new(99), 100, 99)
        .unwrap()
        .summary
        .distance_x;
    eprintln!("random actions: {random:.2} m");
    assert!(
        walked > 0.5 && walked > random + 0.5,
        "MPC walked {walked:.2} m, random {random:.2} m"
    );
}

/// The double integrator's position moved by `gain * a` per step, where the gain is each row's
/// recurrent state (carried unchanged): the plan must follow the recurrent state it is given.
struct GainFromLatent {
    dt: f32,
}

impl ParticleModel for GainFromLatent {
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn members(&self) -> usize {
        1
    }
    fn latent_dim(&self) -> usize {
        1
    }
    fn stochastic(&self) -> bool {
        false
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let ParticleBatch {
            states,
            latent,
            actions,
            ..
        } = *batch;
        let (next, next_latent) = (&mut *out.next, &mut *out.next_latent);
        for (((n, s), a), gain) in next
            .chunks_exact_mut(2)
            .zip(states.chunks_exact(2))
            .zip(actions)
            .zip(latent)
        {
            n[0] = s[0] + self.dt * gain * a;
            n[1] = 0.0;
        }
        next_latent.copy_from_slice(latent);
        Ok(())
    }
}

#[test]
fn every_particle_starts_from_the_given_recurrent_state() {
    let model = GainFromLatent { dt: 0.1 };
    let reward = Velocity { dt: 0.1 };
    let config = PlannerConfig {
        particles: 4,
        ..small(6, 4, 5)
    };
    let forward = CemPlanner::new(config.clone(), 1, 1)
        .unwrap()
        .plan_from(&model, &reward, &[0.0, 0.0], &[1.0], &[])
        .unwrap();
    let reverse = CemPlanner::new(config.clone(), 1, 1)
        .unwrap()
        .plan_from(&model, &reward, &[0.0, 0.0], &[-1.0], &[])
        .unwrap();
    assert!(
        forward.action[0] > 0.5 && reverse.action[0] < -0.5,
        "{} / {}",
        forward.action[0],
        reverse.action[0]
    );
    // A deterministic single-member model: one particle per candidate stands for all four.
    assert_eq!(forward.model_rows, 100 * 6 * forward.iterations);
    let wrong =
        CemPlanner::new(config, 1, 1)
            .unwrap()
            .plan_from(&model, &reward, &[0.0, 0.0], &[], &[]);
    assert!(wrong.unwrap_err().to_string().contains("recurrent state"));
}

/// [`DoubleIntegrator`] that may declare itself deterministic.
struct DeclaredIntegrator {
    stochastic: bool,
}

impl ParticleModel for DeclaredIntegrator {
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn members(&self) -> usize {
        2
    }
    fn stochastic(&self) -> bool {
        self.stochastic
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        DoubleIntegrator { dt: 0.1 }.propagate(batch, out)
    }
}

#[test]
fn identical_particles_are_evaluated_once_with_the_same_plan() {
    let reward = Velocity { dt: 0.1 };
    let config = PlannerConfig {
        particles: 6,
        ..small(8, 3, 9)
    };
    let all = CemPlanner::new(config.clone(), 1, 2)
        .unwrap()
        .plan(
            &DeclaredIntegrator { stochastic: true },
            &reward,
            &[0.0, 0.0],
            &[],
        )
        .unwrap();
    let once = CemPlanner::new(config, 1, 2)
        .unwrap()
        .plan(
            &DeclaredIntegrator { stochastic: false },
            &reward,
            &[0.0, 0.0],
            &[],
        )
        .unwrap();
    assert_eq!(
        all.model_rows,
        3 * once.model_rows,
        "6 particles on 2 members are 2 distinct paths"
    );
    for (a, b) in all.sequence.iter().zip(&once.sequence) {
        assert!(
            (a - b).abs() < 1e-5,
            "{:?} vs {:?}",
            all.sequence,
            once.sequence
        );
    }
}

/// Records what the policy tells it.
struct Recorder {
    inner: StaticModel,
    seen: Arc<std::sync::Mutex<Vec<(f32, f32, f32)>>>,
}

impl EpisodeModel for Recorder {
    fn reset(&mut self) {
        self.seen.lock().unwrap().clear();
    }
    fn observe(&mut self, state: &[f32], action: &[f32], next: &[f32]) -> Result<(), ModelError> {
        self.seen
            .lock()
            .unwrap()
            .push((state[0], action[0], next[0]));
        Ok(())
    }
    fn current(&mut self) -> Result<(&dyn ParticleModel, &[f32]), ModelError> {
        self.inner.current()
    }
}

#[test]
fn the_policy_tells_an_episode_model_every_transition_and_the_start_of_each_episode() {
    use crate::sim::{Observation, Policy};
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let inner = StaticModel(Arc::new(ToyWalker {
        members: 2,
        dt: 0.04,
        nan_above: None,
    }));
    let mut mpc = MpcPolicy::adaptive(
        small(4, 2, 3),
        Box::new(Recorder {
            inner,
            seen: seen.clone(),
        }),
        &RewardSpec::default(),
        &crate::robot::RobotDescription::quadruped().unwrap(),
        0.04,
    )
    .unwrap();
    let mut observation = Observation {
        state: vec![0.0; 26],
        damage: vec![1.0; 8],
        angular_velocity: None,
    };
    observation.state[3] = 1.0;
    let mut actions = Vec::new();
    for step in 0..5 {
        observation.state[0] = step as f64;
        actions.push(mpc.act(&observation, step)[0] as f32);
    }
    let transitions = seen.lock().unwrap().clone();
    assert_eq!(
        transitions.len(),
        4,
        "the first observation ends no transition"
    );
    for (k, (state, action, next)) in transitions.iter().enumerate() {
        assert_eq!((*state, *next), (k as f32, k as f32 + 1.0));
        assert_eq!(*action, actions[k], "the executed action of step {k}");
    }
    mpc.reset(1);
    assert!(
        seen.lock().unwrap().is_empty(),
        "reset starts a new episode"
    );
    mpc.act(&observation, 0);
    assert!(
        seen.lock().unwrap().is_empty(),
        "no transition across episodes"
    );
}

/// A new damage vector drops the warm start, as a new reward does: the plan after a fault is
/// the one a planner with no warm start makes, not a refinement of the healthy robot's plan.
#[test]
fn a_damage_change_drops_the_warm_start() {
    use crate::sim::{Observation, Policy};
    let policy = || {
        MpcPolicy::new(
            small(6, 2, 11),
            Arc::new(ToyWalker {
                members: 2,
                dt: 0.04,
                nan_above: None,
            }),
            &RewardSpec::default(),
            &crate::robot::RobotDescription::quadruped().unwrap(),
            0.04,
        )
        .unwrap()
    };
    let mut observation = Observation {
        state: vec![0.0; 26],
        damage: vec![1.0; 8],
        angular_velocity: None,
    };
    observation.state[3] = 1.0;
    let (mut changed, mut reset_by_hand) = (policy(), policy());
    for step in 0..3 {
        observation.state[0] = 0.1 * step as f64;
        let a = changed.act(&observation, step);
        assert_eq!(
            a,
            reset_by_hand.act(&observation, step),
            "same seed, same plans"
        );
    }
    // The warm start matters here: the next healthy plan differs from a cold one.
    let (mut warm, mut cold) = (policy(), policy());
    for step in 0..3 {
        observation.state[0] = 0.1 * step as f64;
        warm.act(&observation, step);
        cold.act(&observation, step);
    }
    cold.set_reward(&RewardSpec::default()).unwrap();
    observation.state[0] = 0.3;
    assert_ne!(warm.act(&observation, 3), cold.act(&observation, 3));

    observation.damage[4] = 0.0;
    reset_by_hand.set_reward(&RewardSpec::default()).unwrap();
    assert_eq!(
        changed.act(&observation, 3),
        reset_by_hand.act(&observation, 3),
        "the first plan under the new damage starts cold"
    );
}

/// [`ToyWalker`] whose torso drops to the ground (a fall) when action 0 exceeds `fall_above`.
struct FallingWalker {
    fall_above: f32,
}

impl ParticleModel for FallingWalker {
    fn state_dim(&self) -> usize {
        26
    }
    fn action_dim(&self) -> usize {
        8
    }
    fn members(&self) -> usize {
        2
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        ToyWalker {
            members: 2,
            dt: 0.04,
            nan_above: None,
        }
        .propagate(batch, out)?;
        for (next, action) in out
            .next
            .chunks_exact_mut(26)
            .zip(batch.actions.chunks_exact(8))
        {
            if action[0] > self.fall_above {
                next[2] = 0.05;
            }
        }
        Ok(())
    }
}

fn upright_state() -> Vec<f32> {
    let mut state = vec![0.0f32; 26];
    state[2] = 0.3;
    state[3] = 1.0;
    state
}

#[test]
fn predicted_falls_are_charged_once_and_end_the_particle() {
    let model = FallingWalker { fall_above: 0.4 };
    let state = upright_state();
    let plan_with = |fall_penalty: f64, propagation: Propagation| {
        let reward = RewardSpec {
            fall_penalty,
            ..RewardSpec::default()
        }
        .compile(0.04)
        .unwrap();
        let mut planner = CemPlanner::new(
            PlannerConfig {
                propagation,
                ..small(6, 8, 4)
            },
            8,
            2,
        )
        .unwrap();
        planner.plan(&model, &reward, &state, &[1.0; 8]).unwrap()
    };
    for propagation in [Propagation::TsInf, Propagation::Ts1] {
        // Without fall awareness the fastest push wins although the model says it falls ...
        let blind = plan_with(0.0, propagation);
        assert!(
            blind.action[0] > 0.5,
            "{propagation:?}: blind planner pushed only {}",
            blind.action[0]
        );
        // ... with it, the planner pushes as hard as it can without falling.
        let aware = plan_with(10.0, propagation);
        assert!(
            aware.action[0] <= 0.4 && aware.action[0] > 0.1,
            "{propagation:?}: fall-aware first action {}",
            aware.action[0]
        );
        assert!(
            aware.sequence.iter().step_by(8).all(|a| *a <= 0.4),
            "{propagation:?}: {:?}",
            aware.sequence
        );
        // A fall costs the penalty once, not once per later step: the best return is bounded
        // below by one penalty plus what was earned before.
        assert!(aware.best_score > 0.0);
    }
    let reward = RewardSpec {
        fall_penalty: 10.0,
        ..RewardSpec::default()
    }
    .compile(0.04)
    .unwrap();
    let mut fallen = state.clone();
    fallen[2] = 0.1;
    assert!(reward.terminal(&fallen) && !reward.terminal(&state));
    let mut tilted = state.clone();
    tilted[3..7].copy_from_slice(&[0.9, 0.3826834, 0.0, 0.0]); // rolled ~46 degrees (off-norm)
    assert!(reward.terminal(&tilted), "beyond 45 degrees is a fall");
    tilted[3] = 0.95; // ~44 degrees
    assert!(!reward.terminal(&tilted), "within 45 degrees is upright");
    let off = RewardSpec::default().compile(0.04).unwrap();
    assert!(!off.terminal(&fallen), "no penalty: no termination");
}

/// A torso on the ground that rises 0.07 m a step while action 2 pushes past 0.35, and moves with
/// action 0 only once it is up (at the reward's fall height, 0.15 m, or higher).
struct ProneWalker;

impl ParticleModel for ProneWalker {
    fn state_dim(&self) -> usize {
        26
    }
    fn action_dim(&self) -> usize {
        8
    }
    fn members(&self) -> usize {
        2
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        out.next.copy_from_slice(batch.states);
        for (n, a) in out
            .next
            .chunks_exact_mut(26)
            .zip(batch.actions.chunks_exact(8))
        {
            if a[2] > 0.35 {
                n[2] = (n[2] + 0.07).min(0.3);
            }
            if n[2] >= 0.15 {
                n[0] += 0.04 * a[0];
            }
        }
        Ok(())
    }
}

#[test]
fn a_robot_that_is_down_plans_to_get_up_over_the_whole_horizon() {
    // Two steps of pushing get the torso from 0.02 m past the fall height. Were staying down
    // charged, every particle would end at the first step with the same penalty: the plan
    // would be blind to what getting up earns, and its first action arbitrary.
    let mut state = upright_state();
    state[2] = 0.02;
    let reward = RewardSpec {
        fall_penalty: 10.0,
        ..RewardSpec::default()
    }
    .compile(0.04)
    .unwrap();
    assert!(reward.terminal(&state), "the start is in the fall region");
    for propagation in [Propagation::TsInf, Propagation::Ts1] {
        let mut planner = CemPlanner::new(
            PlannerConfig {
                propagation,
                ..small(8, 8, 5)
            },
            8,
            2,
        )
        .unwrap();
        let plan = planner
            .plan(&ProneWalker, &reward, &state, &[1.0; 8])
            .unwrap();
        assert!(
            plan.action[2] > 0.35,
            "{propagation:?}: the first action does not push up ({})",
            plan.action[2]
        );
        // Not charged for the steps spent down: the return is what walking earns once up.
        assert!(
            plan.best_score > 0.0,
            "{propagation:?}: best score {}",
            plan.best_score
        );
    }
}

#[test]
fn a_prior_centres_the_search_and_the_plan_returns_prior_plus_residual() {
    // The reward wants action 0 at 0.7; the search is too narrow to get there from 0 alone.
    let model = ToyWalker {
        members: 2,
        dt: 0.04,
        nan_above: None,
    };
    let reward = RewardSpec {
        objective: Objective::TargetSpeed {
            speed: 0.7,
            heading_deg: 0.0,
        },
        ..RewardSpec::default()
    }
    .compile(0.04)
    .unwrap();
    let config = PlannerConfig {
        initial_std: 0.02,
        ..small(5, 4, 6)
    };
    let state = upright_state();
    let bare = CemPlanner::new(config.clone(), 8, 2)
        .unwrap()
        .plan(&model, &reward, &state, &[1.0; 8])
        .unwrap();
    assert!(
        bare.action[0].abs() < 0.15,
        "without a prior the narrow search stays near 0: {}",
        bare.action[0]
    );
    let mut prior = vec![0.0f32; 5 * 8];
    prior.iter_mut().step_by(8).for_each(|p| *p = 0.7);
    prior[1] = 0.95; // action 1 of step 0, near the bound: prior + residual is clamped to [-1, 1]
    let mut planner = CemPlanner::new(config.clone(), 8, 2).unwrap();
    let around = planner
        .plan_around(&model, &reward, &state, &[], &[1.0; 8], &prior)
        .unwrap();
    assert!(
        (around.action[0] - 0.7).abs() < 0.05,
        "with the prior the plan sits at it: {}",
        around.action[0]
    );
    assert!(around.sequence.iter().all(|a| (-1.0..=1.0).contains(a)));
    assert!(
        (around.action[1] - 0.95).abs() < 0.06,
        "action 1 follows its prior: {}",
        around.action[1]
    );
    // The warm start keeps the residual, not the sum: the next plan around a new prior is centred on it.
    prior.iter_mut().step_by(8).for_each(|p| *p = 0.5);
    let next = planner
        .plan_around(&model, &reward, &state, &[], &[1.0; 8], &prior)
        .unwrap();
    assert!(
        next.action[0] > 0.45 && next.action[0] < 0.75,
        "{}",
        next.action[0]
    );
    let wrong = CemPlanner::new(config, 8, 2).unwrap().plan_around(
        &model,
        &reward,
        &state,
        &[],
        &[1.0; 8],
        &[0.0; 7],
    );
    assert!(matches!(
        wrong,
        Err(PlanError::PriorLength {
            got: 7,
            expected: 40
        })
    ));
}

#[test]
fn the_walking_preset_plans_around_the_trot() {
    use crate::sim::{Gait, Observation, Policy};
    // A model in which actions do nothing: every candidate scores the same, so the executed
    // action is the trot's own (up to the residual mean's noise).
    struct Inert;
    impl ParticleModel for Inert {
        fn state_dim(&self) -> usize {
            26
        }
        fn action_dim(&self) -> usize {
            8
        }
        fn members(&self) -> usize {
            5
        }
        fn propagate(
            &self,
            batch: &ParticleBatch<'_>,
            out: &mut ParticleStep<'_>,
        ) -> Result<(), ModelError> {
            let ParticleBatch { states: s, .. } = *batch;
            let n = &mut *out.next;
            n.copy_from_slice(s);
            Ok(())
        }
    }
    let walking = PlannerConfig::preset("walking").unwrap();
    assert_eq!(walking.prior, ActionPrior::Trot);
    // Every candidate an elite, one iteration: the residual mean is the candidates' sample mean,
    // within ~0.03 of zero; the trot's own swing is 0.3-0.35.
    let config = PlannerConfig {
        iterations: 1,
        elite_fraction: 1.0,
        ..walking
    };
    let mut observation = Observation {
        state: vec![0.0; 26],
        damage: vec![1.0; 8],
        angular_velocity: None,
    };
    observation.state[2] = 0.3;
    observation.state[3] = 1.0;
    let gait =
        Gait::for_robot(&crate::robot::RobotDescription::quadruped().unwrap(), 0.04).unwrap();
    for step in [0, 3, 10] {
        let mut mpc = MpcPolicy::new(
            config.clone(),
            Arc::new(Inert),
            &RewardSpec::walking(Objective::ForwardVelocity),
            &crate::robot::RobotDescription::quadruped().unwrap(),
            0.04,
        )
        .unwrap();
        let action = mpc.act(&observation, step);
        let trot = gait.action_at(step);
        let gap = action
            .iter()
            .zip(&trot)
            .map(|(a, t)| (a - t).abs())
            .fold(0.0, f64::max);
        assert!(gap < 0.12, "step {step}: {action:?} vs the trot {trot:?}");
    }
}

#[test]
fn a_residual_cost_holds_the_plan_at_its_prior() {
    // The reward wants action 0 at 0.7; a high enough residual cost keeps it at the prior (0).
    let model = ToyWalker {
        members: 2,
        dt: 0.04,
        nan_above: None,
    };
    let reward = RewardSpec {
        objective: Objective::TargetSpeed {
            speed: 0.7,
            heading_deg: 0.0,
        },
        ..RewardSpec::default()
    }
    .compile(0.04)
    .unwrap();
    let state = upright_state();
    let plan = |residual_cost: f64| {
        let config = PlannerConfig {
            residual_cost,
            ..small(5, 8, 7)
        };
        CemPlanner::new(config, 8, 2)
            .unwrap()
            .plan_around(&model, &reward, &state, &[], &[1.0; 8], &[0.0; 40])
            .unwrap()
    };
    let free = plan(0.0);
    let held = plan(10.0);
    assert!(
        free.action[0] > 0.4,
        "without a residual cost the plan moves towards 0.7: {}",
        free.action[0]
    );
    assert!(
        held.action[0].abs() < 0.15,
        "a residual cost of 10 holds it near the prior: {}",
        held.action[0]
    );
    assert!(PlannerConfig {
        residual_cost: -1.0,
        ..PlannerConfig::paper()
    }
    .validate(5)
    .unwrap_err()
    .contains("residual_cost"));
}

#[test]
fn a_modulated_prior_learns_a_gait_offset_that_persists_across_plans() {
    // The reward wants action 0 at 0.7 for good; the prior swings it around 0. With residuals too
    // narrow to get there (std 0.02), only the gait modulation's offset of joint 0 can: it must
    // grow plan after plan, stay inside its bound, and be what the plan executes.
    let model = ToyWalker {
        members: 2,
        dt: 0.04,
        nan_above: None,
    };
    let reward = RewardSpec {
        objective: Objective::TargetSpeed {
            speed: 0.7,
            heading_deg: 0.0,
        },
        ..RewardSpec::default()
    }
    .compile(0.04)
    .unwrap();
    let state = upright_state();
    let config = PlannerConfig {
        prior: ActionPrior::ModulatedTrot,
        initial_std: 0.02,
        min_std: 0.0,
        ..small(5, 3, 11)
    };
    let mut planner = CemPlanner::new(config, 8, 2).unwrap();
    assert_eq!(
        planner.gait_modulation(),
        &[0.0; 16],
        "no modulation before the first plan"
    );
    let swing = |step: usize| 0.3 * (step as f32 * 0.75).sin();
    let prior_at = |start: usize| {
        (0..5)
            .flat_map(|t| std::iter::once(swing(start + t)).chain(std::iter::repeat_n(0.0, 7)))
            .collect::<Vec<f32>>()
    };
    let mut offsets = Vec::new();
    let mut last = None;
    for step in 0..40 {
        let prior = prior_at(step);
        let plan = planner
            .plan_around(&model, &reward, &state, &[], &[1.0; 8], &prior)
            .unwrap();
        assert_eq!(
            plan.gait_modulation,
            planner.gait_modulation(),
            "the plan reports the carried modulation"
        );
        let (scale, offset) = (plan.gait_modulation[0], plan.gait_modulation[8]);
        assert!(
            scale.abs() <= 1.0 && offset.abs() <= 0.5,
            "modulation out of bounds: scale {scale}, offset {offset}"
        );
        // The executed action is the modulated prior plus a residual of at most ~2 x 0.02 x 40 plans of warm start.
        let modulated = prior[0] * (1.0 + scale) + offset;
        assert!(
            (plan.action[0] - modulated).abs() < 0.25,
            "step {step}: action {} vs modulated prior {modulated}",
            plan.action[0]
        );
        offsets.push(offset);
        last = Some(plan);
    }
    assert!(
        offsets[4] < offsets[39],
        "the offset grows across plans: {offsets:?}"
    );
    assert!(
        offsets[39] > 0.3,
        "after 40 plans the offset carries most of the way to 0.7 - swing (bound 0.5): {}",
        offsets[39]
    );
    assert!(last.unwrap().action[0] > 0.3);
    // Forgetting it (a new damage vector) goes back to the bare prior; a reset keeps it.
    planner.reset();
    assert!(
        planner.gait_modulation()[8] > 0.3,
        "a reset keeps the modulation"
    );
    planner.forget_gait();
    assert_eq!(planner.gait_modulation(), &[0.0; 16]);
    assert!(PlannerConfig {
        gait_momentum: 1.0,
        ..PlannerConfig::paper()
    }
    .validate(5)
    .unwrap_err()
    .contains("gait_momentum"));
    assert!(PlannerConfig {
        gait_std: 0.0,
        ..PlannerConfig::paper()
    }
    .validate(5)
    .unwrap_err()
    .contains("gait_std"));
    // The preset keeps the walking budget.
    let modulated = PlannerConfig::preset("walking-modulated").unwrap();
    assert_eq!(
        (modulated.prior, modulated.rows_per_plan()),
        (
            ActionPrior::ModulatedTrot,
            PlannerConfig::walking().rows_per_plan()
        )
    );
}

/// Two members that disagree about pushing hard: member 0 says an action above 0.5 triples the
/// push, member 1 says it does nothing. State [x, v], one action.
struct Disagreeing;

impl ParticleModel for Disagreeing {
    fn state_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn members(&self) -> usize {
        2
    }
    fn stochastic(&self) -> bool {
        false
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let dt = 0.1;
        for (r, ((n, s), &a)) in out
            .next
            .chunks_exact_mut(2)
            .zip(batch.states.chunks_exact(2))
            .zip(batch.actions)
            .enumerate()
        {
            let member = r / batch.rows_per_member;
            let push = match (member, a > 0.5) {
                (_, false) => a,
                (0, true) => 3.0 * a,
                (_, true) => 0.0,
            };
            n[1] = s[1] + dt * push;
            n[0] = s[0] + dt * n[1];
        }
        Ok(())
    }
}

#[test]
fn a_score_quantile_below_one_plans_for_the_worst_members() {
    let reward = Velocity { dt: 0.1 };
    let first_action = |score_quantile: f64| {
        let config = PlannerConfig {
            score_quantile,
            ..small(6, 4, 3)
        };
        CemPlanner::new(config, 1, 2)
            .unwrap()
            .plan(&Disagreeing, &reward, &[0.0, 0.0], &[])
            .unwrap()
            .action[0]
    };
    // The mean over members (the paper's score) follows the optimistic member ...
    let mean = first_action(1.0);
    assert!(mean > 0.7, "mean score: {mean}");
    // ... the worst of the two (CVaR at 0.5) stays where both agree pushing helps.
    let worst = first_action(0.5);
    assert!((0.3..=0.55).contains(&worst), "worst-member score: {worst}");
    assert!(PlannerConfig {
        score_quantile: 0.0,
        ..PlannerConfig::paper()
    }
    .validate(2)
    .unwrap_err()
    .contains("score_quantile"));
}

/// A 29-number (`StateSet::AngularVelocity`) point mass whose x velocity is action 0 times the
/// sign of the state's angular-velocity x: only a planner that feeds the model the observed
/// angular velocity can tell which way to push.
struct SpinSteeredWalker;

impl ParticleModel for SpinSteeredWalker {
    fn state_dim(&self) -> usize {
        29
    }
    fn action_dim(&self) -> usize {
        8
    }
    fn members(&self) -> usize {
        1
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let ParticleBatch {
            states, actions, ..
        } = *batch;
        out.next.copy_from_slice(states);
        for (n, a) in out.next.chunks_exact_mut(29).zip(actions.chunks_exact(8)) {
            n[0] += 0.04 * a[0] * n[26].signum();
        }
        Ok(())
    }
}

#[test]
fn a_model_of_the_extended_state_plans_from_the_observed_angular_velocity() {
    use crate::sim::{Observation, Policy, StateSet};
    let mut mpc = MpcPolicy::new(
        small(4, 4, 5),
        Arc::new(SpinSteeredWalker),
        &RewardSpec::default(),
        &crate::robot::RobotDescription::quadruped().unwrap(),
        0.04,
    )
    .unwrap();
    let mut observation = Observation {
        state: vec![0.0; 26],
        damage: vec![1.0; 8],
        angular_velocity: None,
    };
    observation.state[3] = 1.0;
    match mpc.plan(&observation, 0) {
        Err(PlanError::StateUnavailable(StateSet::AngularVelocity)) => {}
        other => panic!("a state without the angular velocity must be refused, got {other:?}"),
    }
    observation.angular_velocity = Some([1.0, 0.0, 0.0]);
    let forward = mpc.plan(&observation, 0).unwrap().action[0];
    mpc.reset(0);
    observation.angular_velocity = Some([-1.0, 0.0, 0.0]);
    let backward = mpc.plan(&observation, 0).unwrap().action[0];
    assert!(
        forward > 0.3 && backward < -0.3,
        "the push follows the spin's sign: {forward} and {backward}"
    );
}

/// The double integrator's summed velocity reward of `sequence` from rest (what `Velocity`
/// scores on `DoubleIntegrator`).
fn double_integrator_return(sequence: &[f32], dt: f32) -> f32 {
    let (mut x, mut v, mut total) = (0.0f32, 0.0f32, 0.0f32);
    for a in sequence {
        v += dt * a;
        let x_next = x + dt * v;
        total += (x_next - x) / dt;
        x = x_next;
    }
    total
}

/// iCEM's options on top of `base`, the paper's values (noise exponent 2).
fn icem(base: PlannerConfig) -> PlannerConfig {
    PlannerConfig {
        noise_beta: 2.0,
        keep_elites: 0.3,
        population_decay: 1.25,
        execute_best: true,
        ..base
    }
}

#[test]
fn the_icem_preset_spends_the_walking_presets_model_rows() {
    let (walking, preset) = (PlannerConfig::walking(), PlannerConfig::walking_icem());
    assert_eq!(
        (0..3).map(|i| preset.candidates_at(i)).collect::<Vec<_>>(),
        vec![82, 66, 52]
    );
    assert_eq!(preset.rows_per_plan(), walking.rows_per_plan());
    assert_eq!(walking.rows_per_plan(), 100 * 5 * 15 * 2);
    // Never below twice the elites.
    let steep = PlannerConfig {
        population_decay: 4.0,
        ..preset.clone()
    };
    assert_eq!(steep.candidates_at(2), 2 * steep.elites());
    // What a plan evaluates is what `rows_per_plan` says.
    let model = DoubleIntegrator { dt: 0.1 };
    let config = PlannerConfig {
        min_std: 0.0,
        ..icem(small(10, 4, 3))
    };
    let plan = CemPlanner::new(config.clone(), 1, 2)
        .unwrap()
        .plan(&model, &Velocity { dt: 0.1 }, &[0.0, 0.0], &[])
        .unwrap();
    assert_eq!(plan.iterations, 4);
    assert_eq!(plan.model_rows, config.rows_per_plan());
    assert!(config.rows_per_plan() < small(10, 4, 3).rows_per_plan());
    for (key, bad) in [
        (
            "noise_beta",
            PlannerConfig {
                noise_beta: -1.0,
                ..config.clone()
            },
        ),
        (
            "noise_beta",
            PlannerConfig {
                noise_beta: f64::NAN,
                ..config.clone()
            },
        ),
        (
            "noise_scale",
            PlannerConfig {
                noise_scale: 1.5,
                ..config.clone()
            },
        ),
        (
            "noise_scale",
            PlannerConfig {
                noise_scale: f64::NAN,
                ..config.clone()
            },
        ),
        (
            "keep_elites",
            PlannerConfig {
                keep_elites: 1.5,
                ..config.clone()
            },
        ),
        (
            "population_decay",
            PlannerConfig {
                population_decay: 0.5,
                ..config.clone()
            },
        ),
    ] {
        let error = bad.validate(2).unwrap_err();
        assert!(error.contains(key), "{key}: {error}");
    }
}

#[test]
fn executing_the_best_candidate_runs_the_sequence_that_scored_best() {
    // A deterministic model: the executed sequence's return is its score.
    let model = DoubleIntegrator { dt: 0.1 };
    let reward = Velocity { dt: 0.1 };
    for seed in 0..4 {
        let plan = CemPlanner::new(icem(small(10, 3, seed)), 1, 2)
            .unwrap()
            .plan(&model, &reward, &[0.0, 0.0], &[])
            .unwrap();
        let executed = double_integrator_return(&plan.sequence, 0.1);
        assert!(
            (executed - plan.best_score).abs() < 1e-4,
            "seed {seed}: executed {executed}, best score {}",
            plan.best_score
        );
    }
}

#[test]
fn colored_noise_samples_smoother_sequences() {
    // One iteration, one elite, a reward that scores nothing: the plan is (0.9 times) one sampled
    // candidate, so its roughness is the sampler's.
    let model = ToyWalker {
        members: 1,
        dt: 0.04,
        nan_above: None,
    };
    struct Nothing;
    impl Reward for Nothing {
        fn accumulate(&self, _: &[f32], _: &[f32], _: &[f32], _: &mut [f32]) {}
    }
    let roughness = |beta: f64| {
        (0..8)
            .map(|seed| {
                let config = PlannerConfig {
                    horizon: 30,
                    candidates: 10,
                    particles: 1,
                    iterations: 1,
                    elite_fraction: 0.01,
                    noise_beta: beta,
                    seed,
                    ..PlannerConfig::paper()
                };
                let plan = CemPlanner::new(config, 8, 1)
                    .unwrap()
                    .plan(&model, &Nothing, &[0.0; 26], &[])
                    .unwrap();
                let steps: Vec<&[f32]> = plan.sequence.chunks_exact(8).collect();
                let jumps: f32 = steps
                    .windows(2)
                    .flat_map(|w| w[0].iter().zip(w[1]).map(|(a, b)| (a - b).powi(2)))
                    .sum();
                let spread: f32 = plan.sequence.iter().map(|a| a * a).sum();
                jumps / spread
            })
            .sum::<f32>()
            / 8.0
    };
    let (white, red) = (roughness(0.0), roughness(2.0));
    // White noise: E(a_t - a_t+1)^2 = 2 E a^2; red noise moves far less from step to step.
    assert!((1.6..2.4).contains(&white), "white roughness {white}");
    assert!(
        red < 0.25 * white,
        "red roughness {red} against white {white}"
    );
}

#[test]
fn icem_plans_better_than_cem_at_equal_model_rows() {
    // The double integrator's optimum, full thrust throughout, is a constant sequence: what red
    // noise samples. At a small budget (~1,200 rows) iCEM's executed plan earns more on average.
    let model = DoubleIntegrator { dt: 0.1 };
    let reward = Velocity { dt: 0.1 };
    let cem = PlannerConfig {
        candidates: 20,
        min_std: 0.0,
        ..small(10, 3, 0)
    };
    let icem = PlannerConfig {
        candidates: 25,
        ..icem(cem.clone())
    };
    assert!(icem.rows_per_plan().abs_diff(cem.rows_per_plan()) <= cem.rows_per_plan() / 20);
    let mean_return = |config: &PlannerConfig| {
        (0..16)
            .map(|seed| {
                let plan = CemPlanner::new(
                    PlannerConfig {
                        seed,
                        ..config.clone()
                    },
                    1,
                    2,
                )
                .unwrap()
                .plan(&model, &reward, &[0.0, 0.0], &[])
                .unwrap();
                double_integrator_return(&plan.sequence, 0.1)
            })
            .sum::<f32>()
            / 16.0
    };
    let optimum = analytic_optimum(10, 0.1);
    let (c, i) = (mean_return(&cem), mean_return(&icem));
    println!("optimum {optimum}, CEM {c}, iCEM {i}");
    // Measured: CEM 2.18, iCEM 3.83 of 5.5.
    assert!(
        i > c + 0.2 * optimum,
        "iCEM {i} against CEM {c} (optimum {optimum})"
    );
}

#[test]
fn kept_elites_are_carried_shifted_into_the_next_plan_and_a_reset_drops_them() {
    let model = DoubleIntegrator { dt: 0.1 };
    let reward = Velocity { dt: 0.1 };
    // 100 candidates, 20 elites, half of them kept: 10 sequences of 10 steps.
    let mut planner = CemPlanner::new(
        PlannerConfig {
            keep_elites: 0.5,
            ..small(10, 3, 5)
        },
        1,
        2,
    )
    .unwrap();
    assert!(planner.kept_elites().is_empty());
    planner.plan(&model, &reward, &[0.0, 0.0], &[]).unwrap();
    let kept = planner.kept_elites().to_vec();
    assert_eq!(kept.len(), 10 * 10);
    for elite in kept.chunks_exact(10) {
        assert_eq!(elite[9], 0.0, "shifted: the new last step is the centre");
        // Elites that push (the early steps, which count most), shifted.
        assert!(elite[..5].iter().sum::<f32>() / 5.0 > 0.2, "{elite:?}");
    }
    // Shifting the warm start shifts them too.
    planner.advance_warm_start(2);
    for (before, after) in kept
        .chunks_exact(10)
        .zip(planner.kept_elites().chunks_exact(10))
    {
        assert_eq!(&after[..7], &before[2..9]);
        assert!(after[7..].iter().all(|&a| a == 0.0));
    }
    // Without keeping, nothing is carried; a reset forgets them.
    planner.reset();
    assert!(planner.kept_elites().is_empty());
    let mut none = CemPlanner::new(small(10, 3, 5), 1, 2).unwrap();
    none.plan(&model, &reward, &[0.0, 0.0], &[]).unwrap();
    assert!(none.kept_elites().is_empty());
}

#[test]
fn expected_return_scores_a_sequence_as_a_plan_scores_it() {
    let model = DoubleIntegrator { dt: 0.1 };
    let reward = Velocity { dt: 0.1 };
    let sequence: Vec<f32> = (0..10).map(|t| (t as f32 / 3.0).sin()).collect();
    let scored = expected_return(&model, &reward, &[0.0, 0.0], &[], &sequence, 6, 0).unwrap();
    let exact = double_integrator_return(&sequence, 0.1);
    assert!((scored - exact).abs() < 1e-5, "{scored} against {exact}");
    // A deterministic plan's best score is its sequence's return.
    let plan = CemPlanner::new(icem(small(10, 2, 1)), 1, 2)
        .unwrap()
        .plan(&model, &reward, &[0.0, 0.0], &[])
        .unwrap();
    let scored = expected_return(&model, &reward, &[0.0, 0.0], &[], &plan.sequence, 2, 0).unwrap();
    assert!((scored - plan.best_score).abs() < 1e-4);
    for bad in [
        expected_return(&model, &reward, &[0.0], &[], &sequence, 2, 0),
        expected_return(&model, &reward, &[f32::NAN, 0.0], &[], &sequence, 2, 0),
        expected_return(&model, &reward, &[0.0, 0.0], &[], &[], 2, 0),
    ] {
        assert!(bad.is_err());
    }
}

#[test]
fn a_dead_knee_or_hip_puts_its_keys_in_force_and_a_locked_one_or_a_blind_planner_does_not() {
    use crate::sim::{Damage, Policy};
    let spec = RewardSpec::walking(Objective::ForwardVelocity);
    let quadruped = crate::robot::RobotDescription::quadruped().unwrap();
    let toy = || {
        Arc::new(ToyWalker {
            members: 2,
            dt: 0.04,
            nan_above: None,
        })
    };
    let mut mpc = MpcPolicy::new(small(6, 2, 11), toy(), &spec, &quadruped, 0.04).unwrap();
    let height = |mpc: &MpcPolicy| mpc.reward_in_force().height_target;
    let heading = |mpc: &MpcPolicy| mpc.reward_in_force().heading_cost;
    let fall_tilt = |mpc: &MpcPolicy| mpc.reward_in_force().fall_tilt_deg;
    let damage = |text: &str| text.parse::<Damage>().unwrap();
    assert_eq!(height(&mpc), Some(0.34), "healthy: the walking height");
    // The quadruped's knees are its odd motors (fl, fr, hl, hr), its hips the even ones.
    for (case, dead_knee, dead_hip) in [
        ("3", true, false),
        ("3:locked", false, false),
        ("2", false, true),
        ("2:locked", false, false),
        ("2,7", true, true),
        ("6", false, true),
        ("1:weak=0.5", false, false),
        ("none", false, false),
    ] {
        mpc.damage_changed(&damage(case));
        let (expected_height, expected_heading) = if dead_knee {
            (0.28, 5.0)
        } else {
            (0.34, 100.0)
        };
        let expected_tilt = if dead_hip { 30.0 } else { 45.0 };
        assert_eq!(
            (height(&mpc), heading(&mpc), fall_tilt(&mpc)),
            (Some(expected_height), expected_heading, expected_tilt),
            "damage {case}"
        );
        assert_eq!(mpc.dead_knee_reward_in_force(), dead_knee, "damage {case}");
        assert_eq!(mpc.dead_hip_reward_in_force(), dead_hip, "damage {case}");
    }
    // A reward set while a knee is dead is in force with the dead knee's keys, those it leaves
    // unset kept; without them the damage changes nothing.
    mpc.damage_changed(&damage("5"));
    let crouch_only = RewardSpec {
        heading_cost: 30.0,
        dead_knee: Some(DeadJointReward {
            height_target: Some(0.3),
            ..DeadJointReward::default()
        }),
        ..spec.clone()
    };
    mpc.set_reward(&crouch_only).unwrap();
    assert_eq!((height(&mpc), heading(&mpc)), (Some(0.3), 30.0));
    let unchanged = RewardSpec {
        dead_knee: None,
        ..spec.clone()
    };
    mpc.set_reward(&unchanged).unwrap();
    assert_eq!((height(&mpc), heading(&mpc)), (Some(0.34), 100.0));
    mpc.damage_changed(&damage("4"));
    assert_eq!(fall_tilt(&mpc), 30.0);
    let upright_only = RewardSpec {
        dead_hip: None,
        ..spec.clone()
    };
    mpc.set_reward(&upright_only).unwrap();
    assert!(!mpc.dead_hip_reward_in_force());
    assert_eq!(fall_tilt(&mpc), 45.0);
    // A planner told nothing of the damage (`None`; an estimated vector has no fault kinds
    // either) does not read the sim's.
    let mut blind = MpcPolicy::new(small(6, 2, 11), toy(), &spec, &quadruped, 0.04).unwrap();
    blind.damage_changed(&damage("3"));
    assert_eq!(height(&blind), Some(0.28));
    blind.set_damage_source(DamageSource::None, None).unwrap();
    assert_eq!(
        height(&blind),
        Some(0.34),
        "switching the source forgets it"
    );
    blind.damage_changed(&damage("7"));
    assert_eq!(height(&blind), Some(0.34));
}

/// A point-mass quadruped that walks only with its fr_hip (motor 2) dead: then action 2 is its x
/// velocity and action 3 its y velocity; under any other damage nothing moves.
struct WalksOnlyWithFrHipDead;

impl ParticleModel for WalksOnlyWithFrHipDead {
    fn state_dim(&self) -> usize {
        26
    }
    fn action_dim(&self) -> usize {
        8
    }
    fn members(&self) -> usize {
        2
    }
    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        out.next.copy_from_slice(batch.states);
        if batch.context[2] == 0.0 {
            for (n, a) in out
                .next
                .chunks_exact_mut(26)
                .zip(batch.actions.chunks_exact(8))
            {
                n[0] += 0.04 * a[2];
                n[1] += 0.04 * a[3];
            }
        }
        Ok(())
    }
}

/// With `mirror_when_dead`, a dead fl_hip is planned with what the model knows of a dead fr_hip,
/// reflected: the fl_hip's mirror partner's action drives x, and the +y the model predicts is the
/// robot's -y. The frame follows the set of dead motors: a locked fl_hip, another dead motor
/// beside it or healing puts the robot's frame back.
#[test]
fn a_dead_motor_of_mirror_when_dead_is_planned_with_its_mirror_partners_knowledge() {
    use crate::sim::{Damage, Observation, Policy};
    let quadruped = crate::robot::RobotDescription::quadruped().unwrap();
    let config = PlannerConfig {
        mirror_when_dead: vec![vec![0], vec![5, 3]],
        ..small(8, 10, 3)
    };
    let mut mpc = MpcPolicy::new(
        config.clone(),
        Arc::new(WalksOnlyWithFrHipDead),
        &RewardSpec::heading(0.0),
        &quadruped,
        0.04,
    )
    .unwrap();
    let mut observation = Observation {
        state: vec![0.0; 26],
        damage: vec![1.0; 8],
        angular_velocity: None,
    };
    observation.state[2] = 0.35;
    observation.state[3] = 1.0;
    observation.damage[0] = 0.0;
    let damage = |text: &str| text.parse::<Damage>().unwrap();

    // In the robot's frame the model knows nothing of a dead fl_hip: every candidate stands, and
    // the plan is CEM's noise around zero.
    let mut robot_frame = MpcPolicy::new(
        config.clone(),
        Arc::new(WalksOnlyWithFrHipDead),
        &RewardSpec::heading(0.0),
        &quadruped,
        0.04,
    )
    .unwrap();
    let unknowing = robot_frame.act(&observation, 0);
    assert!(!robot_frame.consults_mirror());
    assert!(unknowing[0].abs() < 0.3, "{unknowing:?}");

    mpc.damage_changed(&damage("0"));
    assert!(mpc.consults_mirror());
    let forward = mpc.act(&observation, 1);
    assert!(
        forward[0] > 0.5,
        "the fl_hip's action drives x: {forward:?}"
    );
    mpc.set_reward(&RewardSpec::heading(90.0)).unwrap();
    let left = mpc.act(&observation, 1);
    assert!(left[1] < -0.5, "+y is the mirror image's -y: {left:?}");
    assert_eq!(mpc.failed_plans, 0);

    for (case, mirrored) in [
        ("0:locked", false),
        ("0,5", false),
        ("1", false),
        ("3,5", true),
        ("0,3:locked,5:locked", true),
        ("0:weak=0.5", false),
        ("none", false),
    ] {
        mpc.damage_changed(&damage(case));
        assert_eq!(mpc.consults_mirror(), mirrored, "damage {case}");
    }

    // A robot without a mirror, or a motor it does not have, is refused by name.
    let refused = |config: PlannerConfig, robot: PlannedRobot| {
        MpcPolicy::new(
            config,
            Arc::new(WalksOnlyWithFrHipDead),
            &RewardSpec::heading(0.0),
            robot,
            0.04,
        )
        .err()
        .unwrap()
        .to_string()
    };
    let without_mirror = PlannedRobot {
        mirror: None,
        ..PlannedRobot::from(&quadruped)
    };
    assert!(refused(config.clone(), without_mirror).contains("has no mirror"));
    let ninth = PlannerConfig {
        mirror_when_dead: vec![vec![1, 8]],
        ..config.clone()
    };
    assert!(refused(ninth, PlannedRobot::from(&quadruped)).contains("motor 8"));
    let healthy = PlannerConfig {
        mirror_when_dead: vec![vec![]],
        ..config
    };
    assert!(refused(healthy, PlannedRobot::from(&quadruped)).contains("empty set"));
}
