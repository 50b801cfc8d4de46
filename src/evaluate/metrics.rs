//! Walking measured per episode, the same way everywhere (`hobble evaluate`, the experiment's
//! evaluation, the services' tests and the monitor).
//!
//! An episode runs for a fixed time. When the robot falls it is reset to the start and the episode
//! goes on, as in the services; each stretch between two resets is a *segment*. Distance is
//! progress along the commanded heading. What matters most is what happened before the first
//! fall: distance summed over segments is reported too, but a robot that lunges and falls ten
//! times can pile up distance without walking, so it is never the only figure.

use serde::{Deserialize, Serialize};

/// Where the torso is: ground-plane position (m) and heading (yaw, rad, 0 = +x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// What one episode achieved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WalkMetrics {
    /// Time observed, s.
    pub seconds: f64,
    pub falls: u32,
    pub falls_per_minute: f64,
    /// Time of the first fall, s; `None` when the robot never fell.
    pub time_to_first_fall_s: Option<f64>,
    /// Progress along the commanded heading from the start to the first fall (or to the end), m.
    pub distance_before_first_fall_m: f64,
    /// Progress along the heading summed over all segments, m.
    pub distance_total_m: f64,
    /// `distance_total_m / seconds`, m/s.
    pub mean_speed_m_s: f64,
    /// The first segment's final heading minus the commanded heading, degrees (unwrapped: a full
    /// turn counts 360).
    pub heading_drift_deg: f64,
    /// `|heading_drift_deg|` per minute of the first segment.
    pub heading_drift_deg_per_min: f64,
    /// The first segment's final displacement across the heading, m (positive = to the left).
    pub lateral_drift_m: f64,
    /// Action values clamped into [-1, 1].
    pub clamped_actions: u64,
}

/// Turns a stream of poses into [`WalkMetrics`].
#[derive(Debug, Clone)]
pub struct WalkTracker {
    direction: (f64, f64),
    heading: f64,
    started_at: Option<f64>,
    now: f64,
    segment: Option<Segment>,
    falls: u32,
    first_fall: Option<f64>,
    /// Distance of the finished segments.
    finished_distance: f64,
    /// The first segment's figures, frozen when it ends.
    first_segment: Option<SegmentFigures>,
    clamped: u64,
}

/// The stretch between two resets, under way.
#[derive(Debug, Clone, Copy)]
struct Segment {
    start: Pose,
    started_at: f64,
    latest: Pose,
    /// Yaw followed through every step, so that a full turn counts 360 degrees.
    unwrapped_yaw: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct SegmentFigures {
    distance: f64,
    heading_drift_deg: f64,
    lateral: f64,
    seconds: f64,
}

fn wrap(angle: f64) -> f64 {
    (angle + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

impl WalkTracker {
    /// `heading_deg`: the commanded heading, degrees counter-clockwise from +x.
    pub fn new(heading_deg: f64) -> Self {
        let heading = heading_deg.to_radians();
        Self {
            direction: (heading.cos(), heading.sin()),
            heading,
            started_at: None,
            now: 0.0,
            segment: None,
            falls: 0,
            first_fall: None,
            finished_distance: 0.0,
            first_segment: None,
            clamped: 0,
        }
    }

    /// The robot is at `pose` at time `t` (s). `fallen`: this pose ends the segment; the next
    /// pose (after the reset) starts a new one.
    pub fn observe(&mut self, t: f64, pose: Pose, fallen: bool) {
        let began = *self.started_at.get_or_insert(t);
        self.now = t;
        match &mut self.segment {
            None => {
                self.segment = Some(Segment {
                    start: pose,
                    started_at: t,
                    latest: pose,
                    unwrapped_yaw: pose.yaw,
                })
            }
            Some(segment) => {
                segment.unwrapped_yaw += wrap(pose.yaw - segment.latest.yaw);
                segment.latest = pose;
            }
        }
        if fallen {
            self.falls += 1;
            self.first_fall.get_or_insert(t - began);
            let figures = self
                .segment
                .take()
                .map(|segment| self.figures(&segment))
                .unwrap_or_default();
            self.finished_distance += figures.distance;
            self.first_segment.get_or_insert(figures);
        }
    }

    /// Ends the segment under way as a fall at its last pose (a fall that was not observed).
    pub fn end_segment_as_fall(&mut self) {
        if let Some(segment) = self.segment {
            self.observe(self.now, segment.latest, true);
        }
    }

    /// Counts clamped action values.
    pub fn clamped(&mut self, count: u64) {
        self.clamped += count;
    }

    pub fn falls(&self) -> u32 {
        self.falls
    }

    /// Progress along the heading of the segment under way, m (0 right after a reset).
    pub fn segment_distance(&self) -> f64 {
        self.segment
            .map_or(0.0, |segment| self.figures(&segment).distance)
    }

    fn figures(&self, segment: &Segment) -> SegmentFigures {
        let (dx, dy) = (
            segment.latest.x - segment.start.x,
            segment.latest.y - segment.start.y,
        );
        // Heading error from the commanded heading: the start's error (wrapped) plus the turn
        // made since (unwrapped).
        let start_error = wrap(segment.start.yaw - self.heading);
        SegmentFigures {
            distance: dx * self.direction.0 + dy * self.direction.1,
            heading_drift_deg: (start_error + segment.unwrapped_yaw - segment.start.yaw)
                .to_degrees(),
            lateral: -dx * self.direction.1 + dy * self.direction.0,
            seconds: self.now - segment.started_at,
        }
    }

    pub fn metrics(&self) -> WalkMetrics {
        let seconds = self.now - self.started_at.unwrap_or(self.now);
        let current = self.segment.map(|segment| self.figures(&segment));
        let first = self.first_segment.or(current).unwrap_or_default();
        let total = self.finished_distance + current.map_or(0.0, |c| c.distance);
        let per_minute = |value: f64, over: f64| if over > 0.0 { value * 60.0 / over } else { 0.0 };
        WalkMetrics {
            seconds,
            falls: self.falls,
            falls_per_minute: per_minute(self.falls as f64, seconds),
            time_to_first_fall_s: self.first_fall,
            distance_before_first_fall_m: first.distance,
            distance_total_m: total,
            mean_speed_m_s: if seconds > 0.0 { total / seconds } else { 0.0 },
            heading_drift_deg: first.heading_drift_deg,
            heading_drift_deg_per_min: per_minute(first.heading_drift_deg.abs(), first.seconds),
            lateral_drift_m: first.lateral,
            clamped_actions: self.clamped,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64, y: f64, yaw_deg: f64) -> Pose {
        Pose {
            x,
            y,
            yaw: yaw_deg.to_radians(),
        }
    }

    #[test]
    fn a_straight_walk_without_falls() {
        let mut tracker = WalkTracker::new(0.0);
        for step in 0..=100 {
            let t = step as f64 * 0.1;
            tracker.observe(t, pose(0.4 * t, 0.01 * t, 0.5 * t), false);
        }
        let m = tracker.metrics();
        assert_eq!((m.falls, m.time_to_first_fall_s), (0, None));
        assert!((m.seconds - 10.0).abs() < 1e-9);
        assert!(
            (m.distance_before_first_fall_m - 4.0).abs() < 1e-9
                && (m.distance_total_m - 4.0).abs() < 1e-9
        );
        assert!((m.mean_speed_m_s - 0.4).abs() < 1e-9);
        assert!((m.heading_drift_deg - 5.0).abs() < 1e-9);
        assert!((m.heading_drift_deg_per_min - 30.0).abs() < 1e-9);
        assert!((m.lateral_drift_m - 0.1).abs() < 1e-9);
    }

    #[test]
    fn lunges_that_fall_pile_up_distance_but_not_before_the_first_fall() {
        // Ten lunges of 0.5 m in 1 s, each ending in a fall and a reset to the origin.
        let mut tracker = WalkTracker::new(0.0);
        let mut t = 0.0;
        for _ in 0..10 {
            for step in 0..=10 {
                tracker.observe(t, pose(0.05 * step as f64, 0.0, 0.0), step == 10);
                t += 0.1;
            }
        }
        let m = tracker.metrics();
        assert_eq!(m.falls, 10);
        assert!((m.distance_total_m - 5.0).abs() < 1e-9, "{m:?}");
        assert!((m.distance_before_first_fall_m - 0.5).abs() < 1e-9);
        assert!((m.time_to_first_fall_s.unwrap() - 1.0).abs() < 1e-9);
        assert!(m.falls_per_minute > 50.0, "{m:?}");
    }

    #[test]
    fn distance_runs_along_the_commanded_heading_and_turns_unwrap() {
        let mut tracker = WalkTracker::new(90.0);
        // Walks 1 m along +y while spinning through one and a half turns.
        for step in 0..=60 {
            let f = step as f64 / 60.0;
            tracker.observe(step as f64, pose(0.2 * f, f, 90.0 + 540.0 * f), false);
        }
        let m = tracker.metrics();
        assert!((m.distance_before_first_fall_m - 1.0).abs() < 1e-9);
        assert!(
            (m.lateral_drift_m + 0.2).abs() < 1e-9,
            "moving +x is to the right of +y: {m:?}"
        );
        assert!((m.heading_drift_deg - 540.0).abs() < 1e-6, "{m:?}");
    }
}
