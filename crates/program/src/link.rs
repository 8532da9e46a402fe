//! Link supervision, pure: which measurement the cycle may use and which
//! link fault it reports (stale, lost, gap storm, out of order, from the
//! future, schema). No clock, no I/O: every call takes `now_ns`; all
//! storage is allocated at construction. The overrun budget is not a link
//! fault and lives in the program (`crate::program`).

use shield_control::Fault;
use shield_protocol::{PlantMeasurement, SCHEMA_VERSION};

/// Counts events and says when `n` of them fell within a window of `w`
/// cycles (a fixed ring of the last `n` event indices).
#[derive(Debug, Clone)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct WindowCounter {
    ring: Vec<u64>,
    next: usize,
    filled: usize,
    window: u64,
    total: u64,
}

impl WindowCounter {
    /// `n` events within `window` cycles trip the counter.
    pub fn new(n: u32, window: u32) -> Self {
        Self {
            ring: vec![0; n.max(1) as usize],
            next: 0,
            filled: 0,
            window: u64::from(window),
            total: 0,
        }
    }

    /// Record one event at cycle `index`; true when the budget is exceeded.
    pub fn record(&mut self, index: u64) -> bool {
        self.total += 1;
        let n = self.ring.len();
        self.ring[self.next] = index;
        self.next = (self.next + 1) % n;
        self.filled = (self.filled + 1).min(n);
        // The oldest of the last n events is at `next` once the ring is full.
        self.filled == n && index.saturating_sub(self.ring[self.next % n]) < self.window
    }

    /// Events recorded so far.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// Copy into `dst`; no allocation when its ring has the same length.
    pub fn snapshot_into(&self, dst: &mut WindowCounter) {
        let WindowCounter {
            ring,
            next,
            filled,
            window,
            total,
        } = self;
        dst.ring.clone_from(ring);
        dst.next = *next;
        dst.filled = *filled;
        dst.window = *window;
        dst.total = *total;
    }
}

/// Settings of the link supervision, in nanoseconds and counts.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LinkLimits {
    /// No new measurement for this many executed cycles: stale.
    pub stale_periods: u64,
    /// A new measurement already older than this at the previous cycle is
    /// stale (a frozen clock upstream) [ns].
    pub stale_ns: u64,
    /// No new measurement for this long: plant lost [ns].
    pub lost_ns: u64,
    /// Tolerated clock skew for a timestamp ahead of now [ns].
    pub future_tolerance_ns: u64,
    /// Sequence gaps that make a storm ...
    pub gap_storm_gaps: u32,
    /// ... within this many cycles.
    pub gap_storm_window: u32,
}

/// What the cycle gets from the link this time.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LinkView {
    /// The newest accepted measurement (None before the first one).
    pub measurement: Option<PlantMeasurement>,
    /// True when `measurement` arrived in this cycle.
    pub fresh: bool,
    /// Fault to report this cycle.
    pub fault: Option<Fault>,
    /// Age of the measurement at this cycle [ns] (0 before the first).
    pub age_ns: u64,
}

/// Why a received measurement was not accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Rejection {
    /// Sequence number not above the last accepted one.
    OutOfOrder,
    /// Time of validity ahead of the controller's clock.
    FromTheFuture,
    /// Peer speaks another schema version.
    Schema(u32),
}

/// The supervisor.
#[derive(Debug, Clone)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LinkMonitor {
    limits: LinkLimits,
    last: Option<PlantMeasurement>,
    last_arrival_ns: u64,
    last_fresh_index: u64,
    prev_deadline_ns: u64,
    gaps: WindowCounter,
    rejected: u64,
    gap_total: u64,
    last_rejection: Option<Rejection>,
}

impl LinkMonitor {
    /// Monitor with the given limits; `now_ns` is the start time.
    pub fn new(limits: LinkLimits, now_ns: u64) -> Self {
        Self {
            limits,
            last: None,
            last_arrival_ns: now_ns,
            last_fresh_index: 0,
            prev_deadline_ns: now_ns,
            gaps: WindowCounter::new(limits.gap_storm_gaps, limits.gap_storm_window),
            rejected: 0,
            gap_total: 0,
            last_rejection: None,
        }
    }

    /// Copy into `dst`; no allocation when built with the same limits.
    pub fn snapshot_into(&self, dst: &mut LinkMonitor) {
        let LinkMonitor {
            limits,
            last,
            last_arrival_ns,
            last_fresh_index,
            prev_deadline_ns,
            gaps,
            rejected,
            gap_total,
            last_rejection,
        } = self;
        dst.limits = *limits;
        dst.last = *last;
        dst.last_arrival_ns = *last_arrival_ns;
        dst.last_fresh_index = *last_fresh_index;
        dst.prev_deadline_ns = *prev_deadline_ns;
        gaps.snapshot_into(&mut dst.gaps);
        dst.rejected = *rejected;
        dst.gap_total = *gap_total;
        dst.last_rejection = *last_rejection;
    }

    /// Measurements rejected so far (out of order, future, schema).
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Sequence gaps seen so far.
    pub fn gaps(&self) -> u64 {
        self.gap_total
    }

    /// The most recent rejection.
    pub fn last_rejection(&self) -> Option<Rejection> {
        self.last_rejection
    }

    /// Forget the previous peer (a restarted emulator starts at seq 1).
    pub fn peer_restarted(&mut self) {
        self.last = None;
    }

    /// Take this cycle's receive result at cycle `index` (counted in
    /// executed cycles: staleness and the gap-storm window are measured in
    /// cycles the controller ran), for the deadline `deadline_ns`, executed
    /// at time `now_ns`.
    pub fn update(
        &mut self,
        index: u64,
        deadline_ns: u64,
        now_ns: u64,
        received: Option<PlantMeasurement>,
    ) -> LinkView {
        self.update_after(index, 1, deadline_ns, now_ns, received)
    }

    /// [`LinkMonitor::update`] for a cycle that runs `deadlines` deadlines
    /// after the previous executed one (more than 1 after deadlines the
    /// controller itself skipped). A periodic plant published a sample at
    /// each of them: a sequence jump of up to `deadlines` is the controller's
    /// own lateness, not samples the link lost, and does not count towards
    /// the gap storm (as a stall of ours is not a stale plant). The
    /// sequence numbers missed are counted all the same.
    pub fn update_after(
        &mut self,
        index: u64,
        deadlines: u64,
        deadline_ns: u64,
        now_ns: u64,
        received: Option<PlantMeasurement>,
    ) -> LinkView {
        let mut fresh = false;
        let mut fault = None;
        if self.last.is_some() && now_ns.saturating_sub(self.last_arrival_ns) > self.limits.lost_ns
        {
            // The plant was lost: whatever arrives next is a new peer (a
            // restarted emulator or adapter starts its sequence anew).
            self.last = None;
        }
        if let Some(m) = received {
            match self.check(&m, now_ns) {
                Ok(()) => {
                    if let Some(prev) = self.last {
                        // m.seq > prev.seq (checked): the numbers skipped,
                        // 0 for the next one.
                        self.gap_total += m.seq - prev.seq - 1;
                        if m.seq > prev.seq + deadlines.max(1) && self.gaps.record(index) {
                            fault = Some(Fault::SequenceGapStorm);
                        }
                    }
                    self.last = Some(m);
                    self.last_arrival_ns = now_ns;
                    self.last_fresh_index = index;
                    fresh = true;
                }
                Err(r) => {
                    self.rejected += 1;
                    self.last_rejection = Some(r);
                    fault = Some(match r {
                        Rejection::Schema(_) => Fault::SchemaMismatch,
                        Rejection::OutOfOrder | Rejection::FromTheFuture => Fault::OutOfOrderSample,
                    });
                }
            }
        }
        let age_ns = self.last.map_or(0, |m| now_ns.saturating_sub(m.t_valid_ns));
        // Stale: no new sample for too many executed cycles, or a new sample
        // that was already too old at the previous cycle's deadline. Measured
        // this way a stall of the controller itself is not mistaken for a
        // stale plant: neither the sample waiting for it (old only because
        // we are late) nor a lockstep plant's answer to a command sent late
        // (valid one period after that command's deadline, however late the
        // cycle that sent it woke).
        let stale = self.last.is_some_and(|m| {
            index.saturating_sub(self.last_fresh_index) > self.limits.stale_periods
                || (fresh
                    && self.prev_deadline_ns.saturating_sub(m.t_valid_ns) > self.limits.stale_ns)
        });
        self.prev_deadline_ns = deadline_ns;
        if fault.is_none() {
            fault = if now_ns.saturating_sub(self.last_arrival_ns) > self.limits.lost_ns {
                Some(Fault::PlantLost)
            } else if stale {
                Some(Fault::StaleMeasurement)
            } else if self.last.is_none() {
                Some(Fault::PlantLost)
            } else {
                None
            };
        }
        LinkView {
            measurement: self.last,
            fresh,
            fault,
            age_ns,
        }
    }

    fn check(&self, m: &PlantMeasurement, now_ns: u64) -> Result<(), Rejection> {
        if m.schema_version != SCHEMA_VERSION {
            return Err(Rejection::Schema(m.schema_version));
        }
        if m.t_valid_ns > now_ns.saturating_add(self.limits.future_tolerance_ns) {
            return Err(Rejection::FromTheFuture);
        }
        if let Some(prev) = self.last
            && m.seq <= prev.seq
        {
            return Err(Rejection::OutOfOrder);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const L: LinkLimits = LinkLimits {
        stale_periods: 5,
        stale_ns: 5 * MS,
        lost_ns: 50 * MS,
        future_tolerance_ns: MS,
        gap_storm_gaps: 3,
        gap_storm_window: 100,
    };

    fn m(seq: u64, t: u64) -> PlantMeasurement {
        PlantMeasurement {
            seq,
            t_valid_ns: t,
            ..PlantMeasurement::default()
        }
    }

    #[test]
    fn fresh_data_has_no_fault_and_staleness_is_detected() {
        let mut l = LinkMonitor::new(L, 0);
        assert_eq!(
            l.update(0, 0, 0, None).fault,
            Some(Fault::PlantLost),
            "no data yet"
        );
        let v = l.update(1, MS, MS, Some(m(1, MS)));
        assert!(v.fresh && v.fault.is_none());
        assert_eq!(l.update(2, 3 * MS, 3 * MS, None).fault, None);
        assert_eq!(
            l.update(7, 7 * MS, 7 * MS, None).fault,
            Some(Fault::StaleMeasurement)
        );
        assert_eq!(
            l.update(60, 60 * MS, 60 * MS, None).fault,
            Some(Fault::PlantLost)
        );
    }

    #[test]
    fn out_of_order_future_and_schema_are_rejected() {
        let mut l = LinkMonitor::new(L, 0);
        l.update(1, MS, MS, Some(m(5, MS)));
        assert_eq!(
            l.update(2, 2 * MS, 2 * MS, Some(m(4, 2 * MS))).fault,
            Some(Fault::OutOfOrderSample)
        );
        assert_eq!(l.last_rejection(), Some(Rejection::OutOfOrder));
        assert_eq!(
            l.update(3, 3 * MS, 3 * MS, Some(m(6, 10 * MS))).fault,
            Some(Fault::OutOfOrderSample)
        );
        assert_eq!(l.last_rejection(), Some(Rejection::FromTheFuture));
        let mut bad = m(7, 4 * MS);
        bad.schema_version = 99;
        l.update(4, 4 * MS, 4 * MS, Some(bad));
        assert_eq!(l.last_rejection(), Some(Rejection::Schema(99)));
        assert_eq!(l.rejected(), 3);
        assert_eq!(
            l.update(5, 5 * MS, 5 * MS, None).measurement.map(|x| x.seq),
            Some(5)
        );
    }

    #[test]
    fn a_controller_stall_is_not_a_stale_plant_but_a_frozen_clock_is() {
        let mut l = LinkMonitor::new(L, 0);
        l.update(0, 0, 0, Some(m(1, 0)));
        assert_eq!(
            l.update(5, 5 * MS, 5 * MS, None).fault,
            None,
            "5 deadlines without data"
        );
        assert_eq!(
            l.update(6, 6 * MS, 6 * MS, None).fault,
            Some(Fault::StaleMeasurement)
        );
        let mut l = LinkMonitor::new(L, 0);
        l.update(0, 0, 0, Some(m(1, 0)));
        // We slept 9 ms; the sample waiting for us was made right after our
        // last cycle: new, old only because we are late.
        let v = l.update(9, 9 * MS, 9 * MS + 100, Some(m(2, 100_000)));
        assert_eq!(v.fault, None, "{v:?}");
        // Upstream clock frozen: new samples keep an old timestamp.
        for k in 10..20u64 {
            let v = l.update(k, k * MS, k * MS, Some(m(k, 100_000)));
            if k >= 16 {
                assert_eq!(v.fault, Some(Fault::StaleMeasurement), "cycle {k}");
            }
        }
    }

    #[test]
    fn a_lockstep_answer_to_a_command_sent_late_is_not_stale() {
        // A lockstep plant stamps its answer one period after the deadline of
        // the command it answers. Cycle 1 (deadline 1 ms) woke 6.5 ms late,
        // sent its command, and the schedule skipped to deadline 8 ms; the
        // answer waiting there is valid at 2 ms, 5.5 ms before the late
        // wake, but after the deadline of the cycle that asked for it.
        let mut l = LinkMonitor::new(L, 0);
        assert_eq!(l.update(1, 0, 0, Some(m(1, 0))).fault, None);
        let late = l.update(2, MS, MS + 6_500_000, Some(m(2, MS)));
        assert_eq!(late.fault, None, "{late:?}");
        let v = l.update(3, 8 * MS, 8 * MS + 20_000, Some(m(3, 2 * MS)));
        assert!(v.fresh, "{v:?}");
        assert_eq!(v.fault, None, "{v:?}");
        // The next answer is back on the clock.
        let v = l.update(4, 9 * MS, 9 * MS, Some(m(4, 9 * MS)));
        assert_eq!(v.fault, None, "{v:?}");
        // But a sample already older than stale_ns at the previous deadline
        // is stale, late wake or not.
        let v = l.update(5, 10 * MS, 16 * MS, Some(m(5, 3 * MS)));
        assert_eq!(v.fault, Some(Fault::StaleMeasurement), "{v:?}");
    }

    #[test]
    fn a_restarted_peer_is_accepted_after_the_plant_was_lost() {
        let mut l = LinkMonitor::new(L, 0);
        l.update(0, 0, 0, Some(m(500, 0)));
        assert_eq!(
            l.update(1, MS, MS, Some(m(1, MS))).fault,
            Some(Fault::OutOfOrderSample),
            "while alive: out of order"
        );
        assert_eq!(
            l.update(60, 60 * MS, 60 * MS, None).fault,
            Some(Fault::PlantLost)
        );
        let v = l.update(61, 61 * MS, 61 * MS, Some(m(1, 61 * MS)));
        assert!(v.fresh && v.fault.is_none(), "{v:?}");
        assert_eq!(
            l.update(62, 62 * MS, 62 * MS, Some(m(2, 62 * MS))).fault,
            None
        );
    }

    #[test]
    fn gap_storm_needs_n_gaps_in_the_window() {
        let mut l = LinkMonitor::new(L, 0);
        let mut seq = 1;
        l.update(0, 0, 0, Some(m(seq, 0)));
        for k in 1..=2 {
            seq += 2;
            assert_eq!(
                l.update(k, k * MS, k * MS, Some(m(seq, k * MS))).fault,
                None
            );
        }
        seq += 2;
        assert_eq!(
            l.update(3, 3 * MS, 3 * MS, Some(m(seq, 3 * MS))).fault,
            Some(Fault::SequenceGapStorm)
        );
        assert_eq!(l.gaps(), 3);
    }

    #[test]
    fn window_counter_wraps() {
        let mut w = WindowCounter::new(2, 10);
        assert!(!w.record(0));
        assert!(w.record(5));
        assert!(!w.record(20));
        assert!(w.record(25));
        assert_eq!(w.total(), 4);
    }

    // The edges of each limit, found missing by a mutation run of this file
    // (docs/TESTING.md): the limits are "more than", so exactly at one is inside.

    #[test]
    fn lost_is_more_than_lost_ns_without_a_sample() {
        let mut l = LinkMonitor::new(L, 0);
        l.update(1, MS, MS, Some(m(10, MS)));
        // Exactly lost_ns after the last arrival: not lost yet (the same
        // peer: a lower sequence number is out of order).
        let v = l.update(2, 51 * MS, 51 * MS, Some(m(3, 51 * MS)));
        assert_eq!(v.fault, Some(Fault::OutOfOrderSample));
        assert_eq!(l.last_rejection(), Some(Rejection::OutOfOrder));
        // Stale by now (cycles), but not lost.
        assert_eq!(
            l.update(9, 51 * MS, 51 * MS, None).fault,
            Some(Fault::StaleMeasurement)
        );
        // One nanosecond more: lost, and what comes next is a new peer.
        assert_eq!(
            l.update(10, 51 * MS + 1, 51 * MS + 1, None).fault,
            Some(Fault::PlantLost)
        );
        let v = l.update(11, 52 * MS, 52 * MS, Some(m(1, 52 * MS)));
        assert!(v.fresh && v.fault.is_none(), "{v:?}");
        assert_eq!(l.gaps(), 0, "a new peer's first sample is no gap");
    }

    #[test]
    fn a_restarted_peer_starts_its_sequence_anew() {
        let mut l = LinkMonitor::new(L, 0);
        l.update(1, MS, MS, Some(m(500, MS)));
        l.peer_restarted();
        let v = l.update(2, 2 * MS, 2 * MS, Some(m(1, 2 * MS)));
        assert!(v.fresh && v.fault.is_none(), "{v:?}");
        assert_eq!(v.measurement.map(|x| x.seq), Some(1));
    }

    #[test]
    fn a_fresh_sample_older_than_stale_ns_at_the_previous_deadline_is_stale() {
        let mut l = LinkMonitor::new(L, 0);
        l.update(1, 10 * MS, 10 * MS, Some(m(1, 10 * MS)));
        // At the deadline before, 10 ms: a sample valid at 5 ms is exactly
        // 5 ms old there (not stale); at the next, the deadline before is
        // 12 ms, and one valid at 7 ms - 1 ns is 1 ns older than that.
        let v = l.update(2, 12 * MS, 12 * MS, Some(m(2, 5 * MS)));
        assert!(v.fresh);
        assert_eq!(v.fault, None, "exactly stale_ns old is not stale");
        let v = l.update(3, 13 * MS, 13 * MS, Some(m(3, 7 * MS - 1)));
        assert!(v.fresh);
        assert_eq!(v.fault, Some(Fault::StaleMeasurement));
        assert_eq!(v.age_ns, 13 * MS - (7 * MS - 1));
    }

    #[test]
    fn a_sample_up_to_the_tolerance_ahead_is_accepted() {
        let mut l = LinkMonitor::new(L, 0);
        let v = l.update(1, 10 * MS, 10 * MS, Some(m(1, 11 * MS)));
        assert!(v.fresh && v.fault.is_none(), "{v:?}");
        let v = l.update(2, 11 * MS, 11 * MS, Some(m(2, 12 * MS + 1)));
        assert_eq!(v.fault, Some(Fault::OutOfOrderSample));
        assert_eq!(l.last_rejection(), Some(Rejection::FromTheFuture));
    }

    #[test]
    fn after_own_skips_only_the_numbers_beyond_them_count_toward_a_storm() {
        let mut l = LinkMonitor::new(
            LinkLimits {
                gap_storm_gaps: 2,
                ..L
            },
            0,
        );
        l.update(1, MS, MS, Some(m(1000, MS)));
        // Late by one deadline (deadlines = 2): a jump of 2 is our lateness.
        let v = l.update_after(2, 2, 3 * MS, 3 * MS, Some(m(1002, 3 * MS)));
        assert_eq!(v.fault, None);
        assert_eq!(l.gaps(), 1, "the number skipped is counted all the same");
        // Late by one deadline, jump of 4: samples lost beyond our lateness,
        // twice within the window: a storm.
        let v = l.update_after(3, 2, 5 * MS, 5 * MS, Some(m(1006, 5 * MS)));
        assert_eq!(v.fault, None, "one gap is not a storm");
        let v = l.update_after(4, 2, 7 * MS, 7 * MS, Some(m(1010, 7 * MS)));
        assert_eq!(v.fault, Some(Fault::SequenceGapStorm));
        assert_eq!(l.gaps(), 1 + 3 + 3);
        // On time, consecutive: nothing.
        let v = l.update(5, 8 * MS, 8 * MS, Some(m(1011, 8 * MS)));
        assert_eq!(v.fault, None);
        assert_eq!(l.gaps(), 7);
    }

    #[test]
    fn a_snapshot_continues_exactly_where_the_original_is() {
        let mut a = LinkMonitor::new(L, 0);
        a.update(1, MS, MS, Some(m(1, MS)));
        a.update(2, 2 * MS, 2 * MS, Some(m(3, 2 * MS)));
        a.update(3, 3 * MS, 3 * MS, Some(m(2, 3 * MS)));
        let mut b = LinkMonitor::new(
            LinkLimits {
                stale_periods: 1,
                lost_ns: MS,
                ..L
            },
            0,
        );
        a.snapshot_into(&mut b);
        assert_eq!(
            (b.gaps(), b.rejected(), b.last_rejection()),
            (1, 1, Some(Rejection::OutOfOrder))
        );
        let steps = [
            (4, 4 * MS, Some(m(5, 4 * MS))),
            (5, 5 * MS, None),
            (9, 9 * MS, None),
            (10, 10 * MS, Some(m(6, 10 * MS))),
            (11, 30 * MS, None),
        ];
        // (The view compared without the measurement's NaN truth field.)
        let key = |v: LinkView| {
            (
                v.fresh,
                v.fault,
                v.age_ns,
                v.measurement.map(|x| (x.seq, x.t_valid_ns)),
            )
        };
        for (index, t, rx) in steps {
            assert_eq!(
                key(b.update(index, t, t, rx)),
                key(a.update(index, t, t, rx)),
                "cycle {index}"
            );
        }
    }
}
