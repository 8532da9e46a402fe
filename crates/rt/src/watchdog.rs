//! Heartbeat supervision: a lock-free counter the RT cycle bumps and a
//! monitor a supervisor thread polls to detect a stalled cycle (pure).
//!
//! The monitor never reads a clock itself; callers pass `now_ns` so the logic
//! is testable with [`crate::ManualClock`] and usable with any time source.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// A monotonically increasing beat counter shared by the RT cycle and a supervisor.
#[derive(Debug, Default)]
pub struct Heartbeat {
    beats: AtomicU64,
}

impl Heartbeat {
    /// A heartbeat that has not beaten yet.
    pub const fn new() -> Self {
        Self {
            beats: AtomicU64::new(0),
        }
    }

    /// Called once per cycle: lock-free, wait-free, no allocation.
    pub fn beat(&self) {
        // Relaxed: the supervisor only needs to see the value change eventually;
        // the counter does not publish any other data.
        self.beats.fetch_add(1, Ordering::Relaxed);
    }

    /// Beats so far (wraps after 2^64, which the monitor tolerates).
    pub fn count(&self) -> u64 {
        self.beats.load(Ordering::Relaxed)
    }
}

/// What the supervisor concluded about the watched cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Liveness {
    /// The counter changed within the stall timeout.
    Alive,
    /// The counter has not changed for at least the stall timeout.
    Stalled {
        /// When the counter was last seen to change (or monitoring started).
        since_ns: u64,
    },
}

impl Liveness {
    /// True for [`Liveness::Alive`].
    pub fn is_alive(&self) -> bool {
        matches!(self, Self::Alive)
    }
}

/// Stall detection over any observed counter value (e.g. a sequence number
/// received from another process), independent of where the counter lives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StallDetector {
    stall_timeout_ns: u64,
    last_count: u64,
    last_change_ns: u64,
}

impl StallDetector {
    /// Start watching with the counter currently at `count` at time `now_ns`;
    /// the first stall is reported no earlier than `now_ns + stall_timeout_ns`.
    pub fn new(stall_timeout_ns: u64, count: u64, now_ns: u64) -> Self {
        Self {
            stall_timeout_ns,
            last_count: count,
            last_change_ns: now_ns,
        }
    }

    /// Feed the counter's current value; any change (even a wrap) counts as alive.
    pub fn observe(&mut self, count: u64, now_ns: u64) -> Liveness {
        if count != self.last_count {
            self.last_count = count;
            self.last_change_ns = now_ns;
            return Liveness::Alive;
        }
        // saturating: a supervisor clock read before the last change must not
        // underflow into a false stall.
        if now_ns.saturating_sub(self.last_change_ns) >= self.stall_timeout_ns {
            Liveness::Stalled {
                since_ns: self.last_change_ns,
            }
        } else {
            Liveness::Alive
        }
    }

    /// The configured stall timeout.
    pub fn stall_timeout_ns(&self) -> u64 {
        self.stall_timeout_ns
    }
}

/// Supervisor-side view of a shared [`Heartbeat`].
#[derive(Debug, Clone)]
pub struct HeartbeatMonitor {
    heartbeat: Arc<Heartbeat>,
    detector: StallDetector,
}

impl HeartbeatMonitor {
    /// Watch `heartbeat`, declaring a stall after `stall_timeout_ns` without a beat.
    pub fn new(heartbeat: Arc<Heartbeat>, stall_timeout_ns: u64, now_ns: u64) -> Self {
        let detector = StallDetector::new(stall_timeout_ns, heartbeat.count(), now_ns);
        Self {
            heartbeat,
            detector,
        }
    }

    /// Poll the heartbeat at time `now_ns`.
    pub fn check(&mut self, now_ns: u64) -> Liveness {
        self.detector.observe(self.heartbeat.count(), now_ns)
    }

    /// The heartbeat being watched.
    pub fn heartbeat(&self) -> &Arc<Heartbeat> {
        &self.heartbeat
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Clock, ManualClock};

    const MS: u64 = 1_000_000;

    #[test]
    fn alive_while_beating_stalled_after_timeout() {
        let clock = ManualClock::new(1_000 * MS);
        let hb = Arc::new(Heartbeat::new());
        let mut mon = HeartbeatMonitor::new(Arc::clone(&hb), 10 * MS, clock.now_ns());
        for _ in 0..100 {
            hb.beat();
            clock.advance_ns(MS);
            assert_eq!(mon.check(clock.now_ns()), Liveness::Alive);
        }
        assert_eq!(hb.count(), 100);
        let last_beat_seen = clock.now_ns();
        clock.advance_ns(10 * MS - 1);
        assert!(mon.check(clock.now_ns()).is_alive());
        clock.advance_ns(1);
        assert_eq!(
            mon.check(clock.now_ns()),
            Liveness::Stalled {
                since_ns: last_beat_seen
            }
        );
        clock.advance_ns(50 * MS);
        assert_eq!(
            mon.check(clock.now_ns()),
            Liveness::Stalled {
                since_ns: last_beat_seen
            }
        );
        // Recovery.
        hb.beat();
        assert_eq!(mon.check(clock.now_ns()), Liveness::Alive);
    }

    #[test]
    fn never_started_stalls_from_monitor_creation() {
        let hb = Arc::new(Heartbeat::new());
        let mut mon = HeartbeatMonitor::new(hb, 5, 100);
        assert!(mon.check(104).is_alive());
        assert_eq!(mon.check(105), Liveness::Stalled { since_ns: 100 });
    }

    #[test]
    fn detector_tolerates_wrap_and_clock_skew() {
        let mut d = StallDetector::new(10, u64::MAX, 50);
        assert!(d.observe(0, 55).is_alive());
        // A supervisor timestamp older than the last change is not a stall.
        assert!(d.observe(0, 20).is_alive());
        assert_eq!(d.observe(0, 65), Liveness::Stalled { since_ns: 55 });
        assert_eq!(d.stall_timeout_ns(), 10);
    }

    #[test]
    fn beats_from_another_thread_are_seen() {
        let hb = Arc::new(Heartbeat::new());
        let writer = {
            let hb = Arc::clone(&hb);
            std::thread::spawn(move || (0..1000).for_each(|_| hb.beat()))
        };
        writer.join().unwrap();
        assert_eq!(hb.count(), 1000);
    }
}
