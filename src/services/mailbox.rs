//! A slot holding the newest value of something (a state, a model, a reward), with a version
//! number so that a thread can wait for something newer than what it last took.

use std::sync::{Condvar, Mutex};
use std::time::Duration;

#[derive(Debug)]
pub struct Mailbox<T> {
    slot: Mutex<(u64, Option<T>)>,
    changed: Condvar,
}

impl<T: Clone> Default for Mailbox<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Clone> Mailbox<T> {
    pub fn new() -> Self {
        Self {
            slot: Mutex::new((0, None)),
            changed: Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, (u64, Option<T>)> {
        self.slot
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Replaces the value; returns its version (1 for the first value).
    pub fn put(&self, value: T) -> u64 {
        let mut slot = self.lock();
        slot.0 += 1;
        slot.1 = Some(value);
        self.changed.notify_all();
        slot.0
    }

    /// The newest value and its version.
    pub fn latest(&self) -> Option<(u64, T)> {
        let slot = self.lock();
        slot.1.clone().map(|v| (slot.0, v))
    }

    /// Waits up to `timeout` for a value newer than `seen`.
    pub fn wait_newer(&self, seen: u64, timeout: Duration) -> Option<(u64, T)> {
        let slot = self.lock();
        let (slot, _) = self
            .changed
            .wait_timeout_while(slot, timeout, |s| s.0 <= seen)
            .unwrap_or_else(|p| p.into_inner());
        (slot.0 > seen)
            .then(|| slot.1.clone().map(|v| (slot.0, v)))
            .flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn waits_for_a_newer_value() {
        let mailbox = Arc::new(Mailbox::new());
        assert!(mailbox.wait_newer(0, Duration::from_millis(5)).is_none());
        let writer = {
            let m = mailbox.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(20));
                m.put(7)
            })
        };
        assert_eq!(mailbox.wait_newer(0, Duration::from_secs(5)), Some((1, 7)));
        writer.join().unwrap();
        assert!(mailbox.wait_newer(1, Duration::from_millis(5)).is_none());
        assert_eq!(mailbox.latest(), Some((1, 7)));
    }
}
