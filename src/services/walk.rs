//! Walking measured from the bus: the States a sim publishes fed into the same
//! [`WalkTracker`] as `hobble evaluate`'s (falls, distance before the first fall, drift).

use crate::bus::codec::observation_of;
use crate::bus::proto;
use crate::evaluate::{Pose, WalkMetrics, WalkTracker};

/// Follows one robot's States. A state flagged `fallen` ends a segment with a fall; so does a
/// change of episode whose fallen state was not seen (a lost message): with the services'
/// default `episode_steps = 0` an episode ends only by a fall.
#[derive(Debug, Clone)]
pub struct StateWalk {
    tracker: WalkTracker,
    last: Option<(u64, bool)>,
}

impl StateWalk {
    pub fn new(heading_deg: f64) -> Self {
        Self {
            tracker: WalkTracker::new(heading_deg),
            last: None,
        }
    }

    /// Takes in the next State (in publication order); a malformed one is skipped.
    pub fn observe(&mut self, state: &proto::State) {
        let Ok(observation) = observation_of(state) else {
            return;
        };
        if let Some((episode, fallen)) = self.last {
            if episode != state.episode && !fallen {
                // The fall itself was not seen: end the segment where it was last seen.
                self.tracker.end_segment_as_fall();
            }
        }
        let pose = Pose {
            x: observation.state[0],
            y: observation.state[1],
            yaw: observation.heading(),
        };
        self.tracker.observe(state.sim_time_s, pose, state.fallen);
        self.last = Some((state.episode, state.fallen));
    }

    pub fn metrics(&self) -> WalkMetrics {
        self.tracker.metrics()
    }

    /// Progress along the heading in the episode under way, m.
    pub fn episode_distance(&self) -> f64 {
        self.tracker.segment_distance()
    }
}

impl Default for StateWalk {
    /// Along +x, the services' default heading.
    fn default() -> Self {
        Self::new(0.0)
    }
}

/// The walk of a sequence of States.
pub fn walk_of<'a>(
    states: impl IntoIterator<Item = &'a proto::State>,
    heading_deg: f64,
) -> WalkMetrics {
    let mut walk = StateWalk::new(heading_deg);
    states.into_iter().for_each(|s| walk.observe(s));
    walk.metrics()
}
