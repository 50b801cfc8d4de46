//! What a service counts about itself, published once a second as `ServiceStats`.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Mutex;
use std::time::Instant;

use super::codec::BusError;
use super::proto;

/// The newest `capacity` samples of a latency (or any value), with percentiles over them.
#[derive(Debug, Clone)]
pub struct Percentiles {
    samples: VecDeque<f64>,
    capacity: usize,
}

impl Percentiles {
    pub fn new(capacity: usize) -> Self {
        Self {
            samples: VecDeque::with_capacity(capacity),
            capacity: capacity.max(1),
        }
    }

    pub fn push(&mut self, value: f64) {
        if self.samples.len() == self.capacity {
            self.samples.pop_front();
        }
        self.samples.push_back(value);
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The `q`-quantile (0..=1) by the nearest-rank method; `None` without samples.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.samples.is_empty() {
            return None;
        }
        let mut sorted: Vec<f64> = self.samples.iter().copied().collect();
        sorted.sort_by(f64::total_cmp);
        let rank =
            ((q.clamp(0.0, 1.0) * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
        Some(sorted[rank - 1])
    }
}

#[derive(Debug, Default)]
struct Tallies {
    counters: BTreeMap<String, u64>,
    gauges: BTreeMap<String, f64>,
    errors: BTreeMap<String, u64>,
}

/// Counters, gauges and per-topic error counts of one service instance; shared by its threads.
#[derive(Debug)]
pub struct ServiceStats {
    pub service: String,
    pub instance: String,
    pub robot: String,
    started: Instant,
    tallies: Mutex<Tallies>,
}

/// Rejections logged at warn level per topic and reason before only every thousandth one is: a
/// flood of garbage must not flood the log too.
const LOGGED_REJECTIONS: u64 = 10;

/// Distinct error labels kept; beyond, rejections count under `other/<reason>`. The key of a
/// wildcard subscription is the sender's choice: without a bound, one label per invented robot id.
pub const MAX_ERROR_LABELS: usize = 64;

impl ServiceStats {
    pub fn new(service: &str, instance: &str, robot: &str) -> Self {
        Self {
            service: service.into(),
            instance: instance.into(),
            robot: robot.into(),
            started: Instant::now(),
            tallies: Mutex::default(),
        }
    }

    fn tallies(&self) -> std::sync::MutexGuard<'_, Tallies> {
        // A panic elsewhere while holding the lock leaves plain numbers behind: still usable.
        self.tallies
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    pub fn add(&self, counter: &str, by: u64) {
        *self.tallies().counters.entry(counter.into()).or_default() += by;
    }

    pub fn incr(&self, counter: &str) {
        self.add(counter, 1);
    }

    pub fn set(&self, gauge: &str, value: f64) {
        self.tallies().gauges.insert(gauge.into(), value);
    }

    pub fn counter(&self, counter: &str) -> u64 {
        self.tallies().counters.get(counter).copied().unwrap_or(0)
    }

    pub fn gauge(&self, gauge: &str) -> Option<f64> {
        self.tallies().gauges.get(gauge).copied()
    }

    /// Counts and logs a message refused on `key`; the message is dropped by the caller.
    pub fn reject(&self, key: &str, error: &BusError) {
        let mut label = format!("{key}/{}", error.reason());
        let count = {
            let mut tallies = self.tallies();
            if tallies.errors.len() >= MAX_ERROR_LABELS && !tallies.errors.contains_key(&label) {
                label = format!("other/{}", error.reason());
            }
            let count = tallies.errors.entry(label).or_default();
            *count += 1;
            *count
        };
        if count <= LOGGED_REJECTIONS || count % 1000 == 0 {
            tracing::warn!(key, error = %error, count, "dropped a message");
        }
    }

    pub fn errors_total(&self) -> u64 {
        self.tallies().errors.values().sum()
    }

    pub fn snapshot(&self, header: proto::Header) -> proto::ServiceStats {
        let tallies = self.tallies();
        proto::ServiceStats {
            header: Some(header),
            service: self.service.clone(),
            instance: self.instance.clone(),
            robot_id: self.robot.clone(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            counters: tallies.counters.clone().into_iter().collect(),
            gauges: tallies.gauges.clone().into_iter().collect(),
            errors: tallies.errors.clone().into_iter().collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_the_newest_samples() {
        let mut p = Percentiles::new(100);
        assert_eq!(p.quantile(0.5), None);
        for v in 1..=200 {
            p.push(v as f64);
        }
        assert_eq!(p.len(), 100);
        assert_eq!(p.quantile(0.5), Some(150.0));
        assert_eq!(p.quantile(0.99), Some(199.0));
        assert_eq!(p.quantile(1.0), Some(200.0));
        assert_eq!(p.quantile(0.0), Some(101.0));
    }

    #[test]
    fn rejections_are_counted_per_key_and_reason() {
        let stats = ServiceStats::new("sim", "sim-r0", "r0");
        stats.reject("hobble/r0/action", &BusError::MissingHeader);
        stats.reject("hobble/r0/action", &BusError::MissingHeader);
        stats.reject(
            "hobble/r0/fault",
            &BusError::UnknownMotor {
                motor: 9,
                motors: 8,
            },
        );
        let snapshot = stats.snapshot(super::super::Stamper::new("t").header());
        assert_eq!(snapshot.errors["hobble/r0/action/missing_header"], 2);
        assert_eq!(snapshot.errors["hobble/r0/fault/unknown_motor"], 1);
        assert_eq!(stats.errors_total(), 3);
    }

    #[test]
    fn invented_keys_cannot_grow_the_error_labels_without_bound() {
        let stats = ServiceStats::new("model-server", "model-server", "");
        for robot in 0..1000 {
            stats.reject(
                &format!("hobble/robot{robot}/transition"),
                &BusError::MissingHeader,
            );
        }
        let snapshot = stats.snapshot(super::super::Stamper::new("t").header());
        assert!(
            snapshot.errors.len() <= MAX_ERROR_LABELS + 1,
            "{} labels",
            snapshot.errors.len()
        );
        assert_eq!(
            snapshot.errors["other/missing_header"],
            1000 - (MAX_ERROR_LABELS as u64)
        );
        assert_eq!(
            stats.errors_total(),
            1000,
            "every rejection is still counted"
        );
    }
}
