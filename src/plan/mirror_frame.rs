//! A model consulted through the robot's left-right mirror (`sim::mirror`). The physics is
//! symmetric, so "the mirror image of what the model predicts for the mirror image" is as valid a
//! prediction as the model's own; a learned model is not symmetric, though, and it can know a
//! damage's mirror image better than the damage itself (results/walking-mirror-frame). The
//! planner keeps planning real actions for real states with the real reward: only the model's
//! inputs and outputs cross the mirror.

use super::particles::{ParticleBatch, ParticleModel, ParticleStep};
use crate::model::{ModelError, ReplayBuffer, ReplayError, Segment};
use crate::sim::mirror::Mirror;
use crate::sim::{Damage, MotorFault, StateSet};

/// The damages under which the services and `hobble evaluate`'s walking recipe consult the
/// shipped quadruped checkpoint (assets/models/quadruped-pe.safetensors) through the mirror: a
/// dead fl_hip, fl_knee, hl_knee or hr_hip, the four single dead motors whose mirror image the
/// checkpoint shipped before walked better than the motor itself (results/walking-mirror-frame),
/// and the unseen pair fl_hip + hl_knee, whose mirror image fr_hip + hr_knee the shipped one was
/// fine-tuned on (results/walking-pairs, results/walking-shipped-pairs). Motor indices of the
/// quadruped; another robot or model needs its own list (or none).
pub fn shipped_quadruped_mirror_when_dead() -> Vec<Vec<usize>> {
    vec![vec![0], vec![1], vec![5], vec![6], vec![0, 5]]
}

/// A segment's mirror image (states, actions and damage vector mirrored together), under
/// `episode`. `state_dim` and `action_dim` are its replay's.
pub fn mirrored_segment(
    segment: &Segment,
    mirror: &Mirror,
    state_dim: usize,
    action_dim: usize,
    episode: u64,
) -> Segment {
    Segment {
        episode,
        states: segment
            .states
            .chunks_exact(state_dim)
            .flat_map(|state| mirror.state(state))
            .collect(),
        actions: segment
            .actions
            .chunks_exact(action_dim)
            .flat_map(|action| mirror.motor_values(action))
            .collect(),
        context: mirror.motor_values(&segment.context),
    }
}

/// Whether a planner with these `mirror_when_dead` sets consults the model through the mirror
/// under `damage`: its dead motors (not locked or weak ones) are exactly one of the sets.
pub fn consults_mirror(damage: &Damage, motors: usize, mirror_when_dead: &[Vec<usize>]) -> bool {
    let dead: Vec<usize> = (0..motors)
        .filter(|&motor| damage.fault(motor) == Some(MotorFault::Dead))
        .collect();
    mirror_when_dead.iter().any(|set| {
        let mut set = set.clone();
        set.sort_unstable();
        set.dedup();
        set == dead
    })
}

/// The transitions as a planner consults the model on them: every segment whose damage vector
/// `mirrored` picks (the planner consults the model through the mirror under it) replaced by
/// its mirror image (same episode), the rest as they are. Such a planner never asks the model
/// about those damages in the robot's own frame, so a fine-tune that fits the robot's own
/// transitions there teaches the model what is never asked and moves what is asked only through
/// shared weights; this one fits what is asked. A damage vector cannot tell a locked motor from
/// a dead one (both read 0): `mirrored` is where the fault's kind is looked up. Also returns how
/// many transitions were mirrored.
pub fn in_planner_frame(
    replay: &ReplayBuffer,
    mirror: &Mirror,
    mirrored: impl Fn(&[f32]) -> bool,
) -> Result<(ReplayBuffer, usize), ReplayError> {
    let (s, a, c) = (replay.state_dim, replay.action_dim, replay.context_dim);
    if a != mirror.motor_count() || c != a {
        return Err(ReplayError::Dimension {
            what: "replay's actions and damage vectors (the mirror's motors)",
            got: if a != mirror.motor_count() { a } else { c },
            expected: mirror.motor_count(),
        });
    }
    if StateSet::of_dim(s, a).is_none() {
        return Err(ReplayError::Dimension {
            what: "replay's states (a model state of the mirror's robot)",
            got: s,
            expected: StateSet::Paper.dim(a),
        });
    }
    let mut out = ReplayBuffer::new(s, a, c);
    let mut count = 0;
    for segment in replay.segments() {
        if mirrored(&segment.context) {
            count += segment.len(a);
            out.push_segment(mirrored_segment(segment, mirror, s, a, segment.episode))?;
        } else {
            out.push_segment(segment.clone())?;
        }
    }
    Ok((out, count))
}

/// `inner` seen through `mirror`: states, actions and the damage vector go in mirrored, and the
/// predicted next states come back mirrored (the mirror is its own inverse).
pub struct Mirrored<'a> {
    inner: &'a dyn ParticleModel,
    mirror: &'a Mirror,
}

impl<'a> Mirrored<'a> {
    /// Refuses a model whose state or action is not the mirror's robot's, and a recurrent one,
    /// whose carried state was built from unmirrored transitions.
    pub fn new(inner: &'a dyn ParticleModel, mirror: &'a Mirror) -> Result<Self, ModelError> {
        let motors = mirror.motor_count();
        if inner.action_dim() != motors {
            return Err(ModelError::Dimension {
                what: "mirrored model's actions",
                got: inner.action_dim(),
                expected: motors,
            });
        }
        if StateSet::of_dim(inner.state_dim(), motors).is_none() {
            return Err(ModelError::Dimension {
                what: "mirrored model's state",
                got: inner.state_dim(),
                expected: StateSet::Paper.dim(motors),
            });
        }
        if inner.latent_dim() != 0 {
            return Err(ModelError::Dimension {
                what: "mirrored model's recurrent state",
                got: inner.latent_dim(),
                expected: 0,
            });
        }
        Ok(Self { inner, mirror })
    }
}

/// Each `width`-long row of `rows` through `image` (which writes a row's image into its second
/// argument), or which length is wrong.
fn mirrored_rows(
    rows: &[f32],
    width: usize,
    what: &'static str,
    image: impl Fn(&[f32], &mut [f32]),
) -> Result<Vec<f32>, ModelError> {
    if !rows.len().is_multiple_of(width) {
        return Err(ModelError::Dimension {
            what,
            got: rows.len(),
            expected: rows.len() / width * width,
        });
    }
    let mut out = vec![0.0; rows.len()];
    for (row, image_row) in rows.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
        image(row, image_row);
    }
    Ok(out)
}

impl ParticleModel for Mirrored<'_> {
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }

    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    fn members(&self) -> usize {
        self.inner.members()
    }

    fn stochastic(&self) -> bool {
        self.inner.stochastic()
    }

    fn propagate(
        &self,
        batch: &ParticleBatch<'_>,
        out: &mut ParticleStep<'_>,
    ) -> Result<(), ModelError> {
        let (s, a) = (self.state_dim(), self.action_dim());
        let states = mirrored_rows(batch.states, s, "particle states", |row, out| {
            self.mirror.state_into(row, out)
        })?;
        let actions = mirrored_rows(batch.actions, a, "particle actions", |row, out| {
            self.mirror.motor_values_into(row, out)
        })?;
        // A model that takes no damage vector is handed an empty one.
        let context = if batch.context.len() == a {
            self.mirror.motor_values(batch.context)
        } else {
            batch.context.to_vec()
        };
        let mut next = vec![0.0; out.next.len()];
        self.inner.propagate(
            &ParticleBatch {
                context: &context,
                states: &states,
                actions: &actions,
                ..*batch
            },
            &mut ParticleStep {
                next: &mut next,
                next_latent: out.next_latent,
            },
        )?;
        for (dst, row) in out.next.chunks_exact_mut(s).zip(next.chunks_exact(s)) {
            self.mirror.state_into(row, dst);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::RobotDescription;
    use crate::sim::observation::POS;
    use crate::sim::StateRanges;
    use crate::test_robots::QUADRUPED_MOTORS;

    const STATE: usize = 26;

    /// A model that knows one damage: with motor 0 (fl_hip) dead the torso drifts left (+y) by
    /// 1 cm a step; otherwise it stays. Each joint angle moves by its motor's action.
    struct KnowsOneSide;

    impl ParticleModel for KnowsOneSide {
        fn state_dim(&self) -> usize {
            STATE
        }
        fn action_dim(&self) -> usize {
            QUADRUPED_MOTORS
        }
        fn members(&self) -> usize {
            1
        }
        fn propagate(
            &self,
            batch: &ParticleBatch<'_>,
            out: &mut ParticleStep<'_>,
        ) -> Result<(), ModelError> {
            let angles = StateRanges::for_motors(QUADRUPED_MOTORS).joint_angles.start;
            out.next.copy_from_slice(batch.states);
            for (next, action) in out
                .next
                .chunks_exact_mut(STATE)
                .zip(batch.actions.chunks_exact(QUADRUPED_MOTORS))
            {
                if batch.context[0] == 0.0 {
                    next[POS.start + 1] += 0.01;
                }
                for (motor, a) in action.iter().enumerate() {
                    next[angles + motor] += a;
                }
            }
            Ok(())
        }
    }

    fn quadruped_mirror() -> Mirror {
        Mirror::for_robot(&RobotDescription::quadruped().unwrap()).unwrap()
    }

    fn step(model: &dyn ParticleModel, damage: &[f32], actions: &[f32]) -> Vec<f32> {
        let mut state = vec![0.0; STATE];
        state[POS.start + 2] = 0.34;
        state[3] = 1.0; // the identity quaternion
        let mut next = vec![0.0; STATE];
        model
            .propagate(
                &ParticleBatch {
                    context: damage,
                    states: &state,
                    latent: &[],
                    actions,
                    rows_per_member: 1,
                    noise: None,
                },
                &mut ParticleStep {
                    next: &mut next,
                    next_latent: &mut [],
                },
            )
            .unwrap();
        next
    }

    /// Through the mirror, what the model knows of the left front hip answers for the right one,
    /// reflected: a dead fr_hip drifts right, and the fr_hip's action moves the fr_hip's joint.
    #[test]
    fn the_mirror_answers_for_the_other_side_reflected() {
        let mirror = quadruped_mirror();
        let mirrored = Mirrored::new(&KnowsOneSide, &mirror).unwrap();
        let angles = StateRanges::for_motors(QUADRUPED_MOTORS).joint_angles.start;
        let mut fr_hip_dead = vec![1.0; QUADRUPED_MOTORS];
        fr_hip_dead[2] = 0.0;
        let mut fr_hip_action = vec![0.0; QUADRUPED_MOTORS];
        fr_hip_action[2] = 0.5;

        let next = step(&mirrored, &fr_hip_dead, &fr_hip_action);
        assert!(
            (next[POS.start + 1] + 0.01).abs() < 1e-6,
            "drifts right: {next:?}"
        );
        assert_eq!(next[angles + 2], 0.5);
        assert_eq!(next[angles], 0.0);
        // The model itself knows nothing of the fr_hip; through the mirror it knows nothing of the
        // fl_hip.
        assert_eq!(
            step(&KnowsOneSide, &fr_hip_dead, &fr_hip_action)[POS.start + 1],
            0.0
        );
        let mut fl_hip_dead = vec![1.0; QUADRUPED_MOTORS];
        fl_hip_dead[0] = 0.0;
        assert_eq!(
            step(&mirrored, &fl_hip_dead, &fr_hip_action)[POS.start + 1],
            0.0
        );
        // Twice through the mirror is the model itself.
        let twice = Mirrored::new(&mirrored, &mirror).unwrap();
        assert_eq!(
            step(&twice, &fl_hip_dead, &fr_hip_action),
            step(&KnowsOneSide, &fl_hip_dead, &fr_hip_action)
        );
    }

    /// A recurrent model's carried state was built from unmirrored transitions, and a model of
    /// another robot cannot be mirrored with this one's map.
    #[test]
    fn a_recurrent_or_mismatched_model_is_refused() {
        struct Recurrent;
        impl ParticleModel for Recurrent {
            fn state_dim(&self) -> usize {
                STATE
            }
            fn action_dim(&self) -> usize {
                QUADRUPED_MOTORS
            }
            fn members(&self) -> usize {
                1
            }
            fn latent_dim(&self) -> usize {
                4
            }
            fn propagate(
                &self,
                _: &ParticleBatch<'_>,
                _: &mut ParticleStep<'_>,
            ) -> Result<(), ModelError> {
                unreachable!()
            }
        }
        let mirror = quadruped_mirror();
        let refused =
            |model: &dyn ParticleModel| Mirrored::new(model, &mirror).err().unwrap().to_string();
        assert!(
            refused(&Recurrent).contains("recurrent"),
            "{}",
            refused(&Recurrent)
        );
        let asset = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml");
        let env = crate::sim::RobotEnv::new(crate::sim::EnvConfig {
            asset: Some(asset),
            ..crate::sim::EnvConfig::default()
        })
        .unwrap();
        let hexapod = Mirror::for_robot(env.robot()).unwrap();
        let message = Mirrored::new(&KnowsOneSide, &hexapod)
            .err()
            .unwrap()
            .to_string();
        assert!(message.contains("actions"), "{message}");
    }

    /// A fine-tune in the planner's frame fits the stream under a mirrored damage as its mirror
    /// image, and every other damage's stream as recorded.
    #[test]
    fn only_the_stream_under_a_mirrored_damage_is_fitted_as_its_mirror_image() {
        let mirror = quadruped_mirror();
        let state = |t: f32| -> Vec<f32> {
            let mut s: Vec<f32> = (0..STATE).map(|i| t + i as f32 * 0.01).collect();
            s[POS.start + 1] = 0.1 + t; // y: its sign tells the frame
            s
        };
        let action: Vec<f32> = (0..QUADRUPED_MOTORS).map(|m| m as f32 * 0.1).collect();
        let damage = |dead: &[usize]| -> Vec<f32> {
            let mut d = vec![1.0; QUADRUPED_MOTORS];
            for &m in dead {
                d[m] = 0.0;
            }
            d
        };
        let mut replay = ReplayBuffer::new(STATE, QUADRUPED_MOTORS, QUADRUPED_MOTORS);
        // Episode 0 healthy, 1 with fl_hip (0) dead, 2 with fr_hip (2) dead, 3 with hl_knee +
        // fl_hip (5, 0) dead: two steps each.
        for (episode, dead) in [(0, vec![]), (1, vec![0]), (2, vec![2]), (3, vec![5, 0])] {
            for t in 0..2 {
                let t = t as f32;
                replay
                    .push(episode, &state(t), &action, &state(t + 1.0), &damage(&dead))
                    .unwrap();
            }
        }
        let sets = vec![vec![0], vec![5, 0]];
        // Read as the damage vector says: a 0 is a dead motor.
        let as_dead = |context: &[f32]| {
            let health: Vec<f64> = context.iter().map(|&h| f64::from(h)).collect();
            consults_mirror(
                &Damage::from_health_vector(&health),
                QUADRUPED_MOTORS,
                &sets,
            )
        };
        let (fitted, mirrored) = in_planner_frame(&replay, &mirror, as_dead).unwrap();
        assert_eq!(mirrored, 4, "the two mirrored episodes' transitions");
        assert_eq!(fitted.len(), replay.len());
        assert_eq!(fitted.segments().len(), 4);
        for (original, fitted) in replay.segments().iter().zip(fitted.segments()) {
            assert_eq!(fitted.episode, original.episode);
            let expected = if [1, 3].contains(&original.episode) {
                mirrored_segment(original, &mirror, STATE, QUADRUPED_MOTORS, original.episode)
            } else {
                original.clone()
            };
            assert_eq!(fitted, &expected, "episode {}", original.episode);
        }
        // The dead fl_hip is fitted as a dead fr_hip, on the other side of the body.
        let image = &fitted.segments()[1];
        assert_eq!(image.context, damage(&[2]));
        assert!(image.states[POS.start + 1] < 0.0);
        assert_eq!(
            &image.actions[..QUADRUPED_MOTORS],
            mirror.motor_values(&action).as_slice()
        );
        // No mirrored damage: the stream as recorded.
        assert_eq!(
            in_planner_frame(&replay, &mirror, |_| false).unwrap().0,
            replay
        );
        // A locked fl_hip is not consulted through the mirror; a dead one is.
        let locked: Damage = "0:locked".parse().unwrap();
        assert!(!consults_mirror(&locked, QUADRUPED_MOTORS, &sets));
        assert!(consults_mirror(
            &"0:dead".parse().unwrap(),
            QUADRUPED_MOTORS,
            &sets
        ));
        assert!(!consults_mirror(
            &"0:dead,2:dead".parse().unwrap(),
            QUADRUPED_MOTORS,
            &sets
        ));
        // Another robot's mirror does not fit the quadruped's stream.
        let hexapod = Mirror::of_motors((0..12).map(|m| m ^ 1).collect()).unwrap();
        assert!(in_planner_frame(&replay, &hexapod, as_dead).is_err());
        // Nor does a replay whose states are not a model state.
        let short = ReplayBuffer::new(STATE - 1, QUADRUPED_MOTORS, QUADRUPED_MOTORS);
        assert!(in_planner_frame(&short, &mirror, as_dead).is_err());
    }
}
