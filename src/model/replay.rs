//! Recorded experience, grouped so that an M-step training window never crosses an episode
//! boundary or a change of damage.

use serde::{Deserialize, Serialize};

/// A run of consecutive transitions of one episode under one damage: states s_0..s_n, actions
/// a_0..a_{n-1}, and the damage (context) vector that held throughout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub episode: u64,
    /// (len + 1) states back to back.
    pub states: Vec<f32>,
    /// len actions back to back.
    pub actions: Vec<f32>,
    pub context: Vec<f32>,
}

impl Segment {
    pub fn len(&self, action_dim: usize) -> usize {
        self.actions.len() / action_dim
    }
}

/// The start of an M-step window: segment index and step within it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowStart {
    pub segment: usize,
    pub step: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplayError {
    #[error("{what} has {got} values, expected {expected}")]
    Dimension {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{what} contains a non-finite value at index {index}: training data must be finite")]
    NotFinite { what: &'static str, index: usize },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayBuffer {
    pub state_dim: usize,
    pub action_dim: usize,
    pub context_dim: usize,
    segments: Vec<Segment>,
    transitions: usize,
}

fn check(what: &'static str, values: &[f32], expected: usize) -> Result<(), ReplayError> {
    if values.len() != expected {
        return Err(ReplayError::Dimension {
            what,
            got: values.len(),
            expected,
        });
    }
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(ReplayError::NotFinite { what, index });
    }
    Ok(())
}

impl ReplayBuffer {
    pub fn new(state_dim: usize, action_dim: usize, context_dim: usize) -> Self {
        Self {
            state_dim,
            action_dim,
            context_dim,
            segments: Vec::new(),
            transitions: 0,
        }
    }

    /// Appends one transition. It continues the last segment when it belongs to the same episode,
    /// has the same context and starts where the last one ended; otherwise it opens a new segment.
    pub fn push(
        &mut self,
        episode: u64,
        state: &[f32],
        action: &[f32],
        next_state: &[f32],
        context: &[f32],
    ) -> Result<(), ReplayError> {
        check("state", state, self.state_dim)?;
        check("action", action, self.action_dim)?;
        check("next state", next_state, self.state_dim)?;
        check("context", context, self.context_dim)?;
        let s = self.state_dim;
        let continues = self.segments.last().is_some_and(|seg| {
            seg.episode == episode
                && seg.context == context
                && seg.states[seg.states.len() - s..] == *state
        });
        if !continues {
            self.segments.push(Segment {
                episode,
                states: state.to_vec(),
                actions: Vec::new(),
                context: context.to_vec(),
            });
        }
        let seg = self
            .segments
            .last_mut()
            .expect("a segment was just ensured");
        seg.actions.extend_from_slice(action);
        seg.states.extend_from_slice(next_state);
        self.transitions += 1;
        Ok(())
    }

    /// Appends a whole segment as it is (not merged with the last one), checked as `push`
    /// checks a transition.
    pub fn push_segment(&mut self, segment: Segment) -> Result<(), ReplayError> {
        let len = segment.len(self.action_dim);
        check("segment actions", &segment.actions, len * self.action_dim)?;
        check(
            "segment states",
            &segment.states,
            (len + 1) * self.state_dim,
        )?;
        check("segment context", &segment.context, self.context_dim)?;
        if len == 0 {
            return Ok(());
        }
        self.transitions += len;
        self.segments.push(segment);
        Ok(())
    }

    /// Transitions stored.
    pub fn len(&self) -> usize {
        self.transitions
    }

    pub fn is_empty(&self) -> bool {
        self.transitions == 0
    }

    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// Every window of `m` consecutive transitions inside one segment.
    pub fn windows(&self, m: usize) -> Vec<WindowStart> {
        let mut out = Vec::new();
        for (index, seg) in self.segments.iter().enumerate() {
            let len = seg.len(self.action_dim);
            if len >= m {
                out.extend((0..=len - m).map(|step| WindowStart {
                    segment: index,
                    step,
                }));
            }
        }
        out
    }

    /// State `i` of a segment.
    pub fn state(&self, segment: usize, i: usize) -> &[f32] {
        let s = self.state_dim;
        &self.segments[segment].states[i * s..(i + 1) * s]
    }

    pub fn action(&self, segment: usize, i: usize) -> &[f32] {
        let a = self.action_dim;
        &self.segments[segment].actions[i * a..(i + 1) * a]
    }

    pub fn context(&self, segment: usize) -> &[f32] {
        &self.segments[segment].context
    }

    /// The same transitions, in the same segments, with every segment's context replaced by
    /// `context` (e.g. the all-healthy damage vector, to ask what the model makes of the truth).
    pub fn with_context_replaced(&self, context: &[f32]) -> Result<Self, ReplayError> {
        check("context", context, self.context_dim)?;
        let mut out = self.clone();
        for segment in &mut out.segments {
            segment.context = context.to_vec();
        }
        Ok(out)
    }

    /// Adds all of `other`'s segments (same dimensions required).
    pub fn extend(&mut self, other: &ReplayBuffer) -> Result<(), ReplayError> {
        if (other.state_dim, other.action_dim, other.context_dim)
            != (self.state_dim, self.action_dim, self.context_dim)
        {
            return Err(ReplayError::Dimension {
                what: "replay buffer",
                got: other.state_dim,
                expected: self.state_dim,
            });
        }
        self.segments.extend(other.segments.iter().cloned());
        self.transitions += other.transitions;
        Ok(())
    }

    /// Whole segments drawn at random without replacement until they hold at least
    /// `transitions` (all of them if there are fewer): a rehearsal sample of older data that keeps
    /// every M-step window intact.
    pub fn sample_segments(&self, transitions: usize, rng: &mut impl rand::Rng) -> ReplayBuffer {
        use rand::seq::SliceRandom;
        let mut order: Vec<usize> = (0..self.segments.len()).collect();
        order.shuffle(rng);
        let mut out = ReplayBuffer::new(self.state_dim, self.action_dim, self.context_dim);
        for index in order {
            if out.transitions >= transitions {
                break;
            }
            let segment = &self.segments[index];
            out.transitions += segment.len(self.action_dim);
            out.segments.push(segment.clone());
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_split_at_episode_and_damage_changes() {
        let mut replay = ReplayBuffer::new(1, 1, 1);
        // Episode 0: 3 steps healthy, then 2 steps damaged.
        for t in 0..3 {
            replay
                .push(0, &[t as f32], &[0.0], &[t as f32 + 1.0], &[1.0])
                .unwrap();
        }
        for t in 3..5 {
            replay
                .push(0, &[t as f32], &[0.0], &[t as f32 + 1.0], &[0.0])
                .unwrap();
        }
        // Episode 1 starts where episode 0 ended, but is another episode.
        replay.push(1, &[5.0], &[0.0], &[6.0], &[0.0]).unwrap();
        assert_eq!(replay.len(), 6);
        assert_eq!(replay.segments().len(), 3);
        // 3-step windows fit only in the first segment; 2-step windows in the first two.
        assert_eq!(
            replay.windows(3),
            vec![WindowStart {
                segment: 0,
                step: 0
            }]
        );
        assert_eq!(replay.windows(2).len(), 2 + 1);
        assert_eq!(replay.windows(1).len(), 6);
        assert_eq!(replay.state(1, 2), &[5.0]);
    }

    #[test]
    fn a_segment_sample_keeps_whole_segments_and_reaches_the_count() {
        use rand::SeedableRng;
        let mut replay = ReplayBuffer::new(1, 1, 1);
        // Ten episodes of 1..=10 steps: 55 transitions.
        for episode in 0..10u64 {
            for t in 0..=episode {
                let x = (episode * 100 + t) as f32;
                replay
                    .push(episode, &[x], &[0.0], &[x + 1.0], &[1.0])
                    .unwrap();
            }
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let sample = replay.sample_segments(20, &mut rng);
        let counted: usize = sample.segments().iter().map(|s| s.len(1)).sum();
        assert_eq!(counted, sample.len());
        // At least the count, and no more than one segment (at most 10 steps) beyond it.
        assert!((20..30).contains(&sample.len()), "{}", sample.len());
        for segment in sample.segments() {
            assert!(
                replay.segments().contains(segment),
                "a segment was cut or altered"
            );
        }
        let mut episodes: Vec<u64> = sample.segments().iter().map(|s| s.episode).collect();
        episodes.sort();
        episodes.dedup();
        assert_eq!(
            episodes.len(),
            sample.segments().len(),
            "drawn without replacement"
        );
        assert_eq!(replay.sample_segments(1000, &mut rng).len(), 55);
        assert!(replay.sample_segments(0, &mut rng).is_empty());
    }

    #[test]
    fn rejects_wrong_sizes_and_nan() {
        let mut replay = ReplayBuffer::new(2, 1, 0);
        assert_eq!(
            replay.push(0, &[0.0], &[0.0], &[0.0, 0.0], &[]),
            Err(ReplayError::Dimension {
                what: "state",
                got: 1,
                expected: 2
            })
        );
        let err = replay
            .push(0, &[0.0, 0.0], &[f32::NAN], &[0.0, 0.0], &[])
            .unwrap_err();
        assert_eq!(
            err,
            ReplayError::NotFinite {
                what: "action",
                index: 0
            }
        );
        assert!(err.to_string().contains("non-finite"));
        assert!(replay.is_empty());
    }
}
