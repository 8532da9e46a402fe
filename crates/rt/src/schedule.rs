//! Absolute-deadline cycle schedule: which deadline runs, how late it is,
//! what dt the law integrates with, and overrun/skip accounting (pure).
//!
//! Deadline `i` is always `start + i * period`, computed in u64 ns from the
//! index — never by accumulating periods — so the schedule cannot drift.
//!
//! Policy, chosen for a control loop rather than a media player:
//! * A late wake runs the *newest* deadline that has passed; the older ones are
//!   skipped (a law fed stale, back-to-back cycles gains nothing).
//! * A cycle that finishes at or after its next deadline is an overrun; the next
//!   deadline becomes the first one strictly in the future, so a late cycle is
//!   never followed by a burst of catch-up cycles.
//! * `executed + skipped` always equals the number of deadlines accounted for,
//!   i.e. `(last_deadline - start) / period + 1`.

use std::fmt;

/// Why a schedule could not be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScheduleError {
    /// A zero period would make every instant a deadline.
    ZeroPeriod,
}

impl fmt::Display for ScheduleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ZeroPeriod => f.write_str("cycle period must be greater than zero"),
        }
    }
}

impl std::error::Error for ScheduleError {}

/// What the cycle that just woke should do, returned by [`Schedule::on_wake`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Deadline index being executed (counts skipped deadlines, starts at 0).
    pub index: u64,
    /// The deadline being executed: `start + index * period`.
    pub deadline_ns: u64,
    /// How late the wake was: `now - deadline`, 0 if woken early.
    pub wake_latency_ns: u64,
    /// dt for the law: deadline-to-deadline time since the previous executed
    /// cycle, i.e. `(skipped + 1) * period`. Deadline-based so it is jitter-free.
    /// The first tick reports as if deadline `-1` had run: `(index + 1) * period`.
    pub elapsed_ns: u64,
    /// Deadlines skipped since the previous executed cycle (late wake or
    /// overrun); for the first tick, the deadlines before it.
    pub skipped: u64,
}

/// How the cycle ended, returned by [`Schedule::on_done`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Completion {
    /// The cycle finished at or after its next deadline.
    pub overrun: bool,
    /// Deadlines skipped because of this overrun (0 if none).
    pub skipped: u64,
    /// The deadline to sleep until next (always strictly after `now`).
    pub next_deadline_ns: u64,
}

/// Absolute-deadline schedule with overrun/skip counters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schedule {
    start_ns: u64,
    period_ns: u64,
    /// Index of the next deadline not yet accounted for (executed or skipped);
    /// equals `executed + skipped` by construction.
    next_index: u64,
    /// Index of the last executed deadline, for deadline-to-deadline dt.
    last_executed: Option<u64>,
    executed: u64,
    skipped: u64,
    overruns: u64,
}

impl Schedule {
    /// Schedule with deadline 0 at `start_ns` and one every `period_ns`.
    pub fn new(start_ns: u64, period_ns: u64) -> Result<Self, ScheduleError> {
        if period_ns == 0 {
            return Err(ScheduleError::ZeroPeriod);
        }
        Ok(Self {
            start_ns,
            period_ns,
            next_index: 0,
            last_executed: None,
            executed: 0,
            skipped: 0,
            overruns: 0,
        })
    }

    /// The time of deadline 0.
    pub fn start_ns(&self) -> u64 {
        self.start_ns
    }

    /// The cycle period.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Deadline of index `index` (saturating; u64 ns overflows after ~584 years).
    pub fn deadline_of(&self, index: u64) -> u64 {
        self.start_ns
            .saturating_add(index.saturating_mul(self.period_ns))
    }

    /// The deadline the cycle should sleep until next.
    pub fn next_deadline(&self) -> u64 {
        self.deadline_of(self.next_index)
    }

    /// Call right after waking: picks the deadline to execute and accounts skips.
    pub fn on_wake(&mut self, now_ns: u64) -> Tick {
        let due = self.next_index;
        let due_deadline = self.deadline_of(due);
        // Woken at least a full period after the due deadline: run the newest
        // passed deadline instead (floor division), skipping the ones between.
        // An early wake (spurious or `now < start`) still runs the due deadline.
        let index = if now_ns >= due_deadline.saturating_add(self.period_ns) {
            (now_ns - self.start_ns) / self.period_ns
        } else {
            due
        };
        self.skipped += index - due;

        // Deadlines between the previous executed one and this one; the first
        // tick behaves as if deadline -1 had been executed.
        let skipped_since = match self.last_executed {
            Some(prev) => index - prev - 1,
            None => index,
        };
        let deadline_ns = self.deadline_of(index);
        self.executed += 1;
        self.last_executed = Some(index);
        self.next_index = index + 1;
        Tick {
            index,
            deadline_ns,
            wake_latency_ns: now_ns.saturating_sub(deadline_ns),
            elapsed_ns: (skipped_since + 1).saturating_mul(self.period_ns),
            skipped: skipped_since,
        }
    }

    /// Call when the cycle's work is done: detects overruns and moves the next
    /// deadline strictly into the future, skipping (not bursting) missed ones.
    pub fn on_done(&mut self, now_ns: u64) -> Completion {
        let next = self.next_deadline();
        if now_ns < next {
            return Completion {
                overrun: false,
                skipped: 0,
                next_deadline_ns: next,
            };
        }
        self.overruns += 1;
        // now >= next >= start here, so the subtraction cannot underflow.
        let first_future = (now_ns - self.start_ns) / self.period_ns + 1;
        let skipped = first_future - self.next_index;
        self.skipped += skipped;
        self.next_index = first_future;
        Completion {
            overrun: true,
            skipped,
            next_deadline_ns: self.next_deadline(),
        }
    }

    /// Cycles executed so far.
    pub fn executed(&self) -> u64 {
        self.executed
    }

    /// Deadlines skipped so far (late wakes plus overruns).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// Cycles that finished at or after their next deadline.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// The latest deadline accounted for (executed or skipped), if any.
    pub fn last_deadline_ns(&self) -> Option<u64> {
        self.next_index.checked_sub(1).map(|i| self.deadline_of(i))
    }

    /// Index of the last executed deadline, if any.
    pub fn last_executed_index(&self) -> Option<u64> {
        self.last_executed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 1_000_000; // 1 kHz

    /// Tiny deterministic PRNG (xorshift64*), so the property test needs no deps.
    struct XorShift(u64);
    impl XorShift {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
    }

    fn invariant(s: &Schedule) {
        let accounted = s
            .last_deadline_ns()
            .map_or(0, |d| (d - s.start_ns()) / s.period_ns() + 1);
        assert_eq!(s.executed() + s.skipped(), accounted);
    }

    #[test]
    fn zero_period_is_rejected() {
        assert_eq!(Schedule::new(0, 0), Err(ScheduleError::ZeroPeriod));
        assert!(!ScheduleError::ZeroPeriod.to_string().is_empty());
    }

    #[test]
    fn on_time_cycles() {
        let mut s = Schedule::new(5_000, P).unwrap();
        invariant(&s);
        assert_eq!(s.last_deadline_ns(), None);
        for i in 0..10 {
            assert_eq!(s.next_deadline(), 5_000 + i * P);
            let t = s.on_wake(s.next_deadline() + 20_000);
            assert_eq!(
                t,
                Tick {
                    index: i,
                    deadline_ns: 5_000 + i * P,
                    wake_latency_ns: 20_000,
                    elapsed_ns: P,
                    skipped: 0
                }
            );
            let c = s.on_done(t.deadline_ns + 300_000);
            assert!(!c.overrun);
            assert_eq!(c.next_deadline_ns, 5_000 + (i + 1) * P);
            invariant(&s);
        }
        assert_eq!((s.executed(), s.skipped(), s.overruns()), (10, 0, 0));
    }

    #[test]
    fn early_wake_has_zero_latency() {
        let mut s = Schedule::new(10 * P, P).unwrap();
        let t = s.on_wake(3 * P);
        assert_eq!((t.index, t.wake_latency_ns, t.elapsed_ns), (0, 0, P));
    }

    #[test]
    fn late_wake_runs_newest_deadline() {
        let mut s = Schedule::new(0, P).unwrap();
        let _ = s.on_wake(0);
        let _ = s.on_done(100);
        // Deadline 1 is due; we wake 3.5 periods later: deadlines 1..=3 are
        // missed and 4 runs, slightly late.
        let t = s.on_wake(P + 3 * P + P / 2);
        assert_eq!(t.index, 4);
        assert_eq!(t.deadline_ns, 4 * P);
        assert_eq!(t.wake_latency_ns, P / 2);
        assert_eq!(t.skipped, 3);
        assert_eq!(t.elapsed_ns, 4 * P);
        assert_eq!(s.skipped(), 3);
        invariant(&s);
        // Less than a full period late is just latency, no skip.
        let _ = s.on_done(4 * P + P / 2 + 1);
        let t = s.on_wake(5 * P + P - 1);
        assert_eq!((t.index, t.skipped, t.wake_latency_ns), (5, 0, P - 1));
    }

    #[test]
    fn overrun_skips_to_the_future_without_burst() {
        let mut s = Schedule::new(0, P).unwrap();
        let _ = s.on_wake(0);
        // Finishing exactly on the next deadline is an overrun.
        let c = s.on_done(P);
        assert_eq!(
            c,
            Completion {
                overrun: true,
                skipped: 1,
                next_deadline_ns: 2 * P
            }
        );
        invariant(&s);
        let t = s.on_wake(2 * P);
        assert_eq!((t.index, t.skipped, t.elapsed_ns), (2, 1, 2 * P));
        // A cycle taking 2.5 periods.
        let c = s.on_done(2 * P + 5 * P / 2);
        assert_eq!(
            c,
            Completion {
                overrun: true,
                skipped: 2,
                next_deadline_ns: 5 * P
            }
        );
        assert_eq!((s.executed(), s.skipped(), s.overruns()), (2, 3, 2));
        invariant(&s);
    }

    #[test]
    fn first_tick_after_late_start() {
        let mut s = Schedule::new(P, P).unwrap();
        let t = s.on_wake(P + 2 * P + 7);
        assert_eq!(
            (t.index, t.skipped, t.elapsed_ns, t.wake_latency_ns),
            (2, 2, 3 * P, 7)
        );
        invariant(&s);
    }

    /// One simulated hour at 1 kHz with random wake and compute delays.
    #[test]
    fn property_one_hour_random_delays() {
        const CYCLES: u64 = 3_600_000;
        let start = 123_456_789;
        let mut s = Schedule::new(start, P).unwrap();
        let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
        let mut now = 0u64;
        let mut prev: Option<Tick> = None;
        for _ in 0..CYCLES {
            // Sleep until the deadline (clock_nanosleep never returns early)...
            now = now.max(s.next_deadline());
            // ...then wake with mostly small latency, occasionally several periods.
            now += match rng.below(1000) {
                0 => rng.below(5 * P),
                1..=9 => rng.below(P),
                _ => rng.below(50_000),
            };
            let t = s.on_wake(now);
            assert_eq!(
                t.deadline_ns,
                start + t.index * P,
                "deadline is an exact multiple"
            );
            assert!(
                t.deadline_ns <= now && now - t.deadline_ns < P,
                "runs the newest deadline"
            );
            assert_eq!(t.wake_latency_ns, now - t.deadline_ns);
            match prev {
                Some(p) => {
                    assert!(t.index > p.index, "no deadline executed twice");
                    assert!(t.deadline_ns > p.deadline_ns, "strictly increasing");
                    assert_eq!(t.skipped, t.index - p.index - 1);
                    assert_eq!(t.elapsed_ns, t.deadline_ns - p.deadline_ns);
                }
                None => assert_eq!(t.elapsed_ns, (t.index + 1) * P),
            }
            invariant(&s);

            now += match rng.below(1000) {
                0 => rng.below(4 * P),
                1..=19 => rng.below(P + P / 2),
                _ => rng.below(P / 2),
            };
            let c = s.on_done(now);
            assert!(c.next_deadline_ns > now, "never a catch-up burst");
            assert_eq!(c.next_deadline_ns, s.next_deadline());
            assert_eq!((c.next_deadline_ns - start) % P, 0);
            invariant(&s);
            prev = Some(t);
        }
        let last = prev.unwrap();
        assert_eq!(s.executed(), CYCLES);
        assert!(
            s.skipped() > 0 && s.overruns() > 0,
            "the test exercised lateness"
        );
        // No drift: the last executed deadline is exactly index * period after start,
        // and the index covers the simulated time (over an hour of deadlines).
        assert_eq!(last.deadline_ns, start + last.index * P);
        assert_eq!(s.last_executed_index(), Some(last.index));
        assert!(last.index >= CYCLES - 1);
        assert!(last.index <= (now - start) / P);
    }
}
