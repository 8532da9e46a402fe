//! Monotonic time sources in nanoseconds and the absolute sleep the cycle uses.
//!
//! Everything is `u64` nanoseconds on CLOCK_MONOTONIC: integer arithmetic never
//! drifts, and u64 ns covers ~584 years of uptime.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// A monotonic nanosecond time source.
pub trait Clock {
    /// Current monotonic time in nanoseconds (arbitrary epoch, never goes back).
    fn now_ns(&self) -> u64;
}

impl<C: Clock + ?Sized> Clock for &C {
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }
}

impl<C: Clock + ?Sized> Clock for Arc<C> {
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }
}

/// CLOCK_MONOTONIC, the same clock [`sleep_until_ns`] sleeps on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        // CLOCK_MONOTONIC with a valid pointer cannot fail on Linux; if it ever
        // did, 0 makes the schedule see a huge wake latency rather than panic.
        if rc != 0 {
            return 0;
        }
        timespec_to_ns(&ts)
    }
}

/// Interior-mutable clock for tests: time moves only when told to.
#[derive(Debug, Default)]
pub struct ManualClock {
    ns: AtomicU64,
}

impl ManualClock {
    /// A manual clock reading `start_ns`.
    pub const fn new(start_ns: u64) -> Self {
        Self {
            ns: AtomicU64::new(start_ns),
        }
    }

    /// Set the current time (may go backwards: tests own this clock).
    pub fn set_ns(&self, ns: u64) {
        self.ns.store(ns, Ordering::Relaxed);
    }

    /// Move the time forward by `delta_ns` (saturating), returning the new time.
    pub fn advance_ns(&self, delta_ns: u64) -> u64 {
        // fetch_update rather than fetch_add so the clock saturates instead of wrapping.
        let prev = self
            .ns
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |t| {
                Some(t.saturating_add(delta_ns))
            })
            .unwrap_or_else(|t| t);
        prev.saturating_add(delta_ns)
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.ns.load(Ordering::Relaxed)
    }
}

/// Sleep until CLOCK_MONOTONIC reaches `deadline_ns` (returns at once if it has).
///
/// Uses an absolute deadline (TIMER_ABSTIME) so that time spent computing and
/// waking up is not added to the period: relative sleeps accumulate drift.
/// Signals (EINTR) resume the same absolute sleep.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = ns_to_timespec(deadline_ns);
    loop {
        // SAFETY: `ts` is a valid timespec; the remainder pointer may be null
        // with TIMER_ABSTIME (there is no remainder for absolute sleeps).
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        // clock_nanosleep returns the error number directly, not via errno.
        // The only other errors (EINVAL for a malformed timespec, EFAULT) are
        // excluded by construction; returning lets the caller see the lateness.
        if rc != libc::EINTR {
            return;
        }
    }
}

const NS_PER_SEC: u64 = 1_000_000_000;

/// Nanoseconds as a timespec (pure; split out so it is testable).
fn ns_to_timespec(ns: u64) -> libc::timespec {
    libc::timespec {
        // time_t is i64 on the 64-bit targets we run on; u64 ns / 1e9 fits.
        tv_sec: (ns / NS_PER_SEC) as libc::time_t,
        tv_nsec: (ns % NS_PER_SEC) as libc::c_long,
    }
}

/// A timespec as nanoseconds (pure; negative fields clamp to 0).
fn timespec_to_ns(ts: &libc::timespec) -> u64 {
    let sec = u64::try_from(ts.tv_sec).unwrap_or(0);
    let nsec = u64::try_from(ts.tv_nsec).unwrap_or(0);
    sec.saturating_mul(NS_PER_SEC).saturating_add(nsec)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timespec_round_trip() {
        for ns in [0, 1, 999_999_999, 1_000_000_000, 3_600_000_000_123] {
            assert_eq!(timespec_to_ns(&ns_to_timespec(ns)), ns);
        }
    }

    #[test]
    fn monotonic_clock_does_not_go_back() {
        let c = MonotonicClock;
        let mut prev = c.now_ns();
        assert!(prev > 0);
        for _ in 0..1000 {
            let t = c.now_ns();
            assert!(t >= prev);
            prev = t;
        }
    }

    #[test]
    fn sleep_until_reaches_the_deadline() {
        let c = MonotonicClock;
        let deadline = c.now_ns() + 2_000_000;
        sleep_until_ns(deadline);
        assert!(c.now_ns() >= deadline);
        // A deadline in the past returns immediately.
        let before = c.now_ns();
        sleep_until_ns(before.saturating_sub(1_000_000));
        assert!(c.now_ns() - before < 1_000_000_000);
    }

    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::new(10);
        assert_eq!(c.now_ns(), 10);
        assert_eq!(c.advance_ns(5), 15);
        assert_eq!(c.now_ns(), 15);
        c.set_ns(3);
        assert_eq!(c.now_ns(), 3);
        c.set_ns(u64::MAX - 1);
        assert_eq!(c.advance_ns(10), u64::MAX);
        // Works through references and Arcs, as monitors take `impl Clock`.
        fn read(clock: impl Clock) -> u64 {
            clock.now_ns()
        }
        let shared = Arc::new(ManualClock::new(7));
        assert_eq!(read(&*shared), 7);
        assert_eq!(read(Arc::clone(&shared)), 7);
    }
}
