//! The 1 kHz cycle's runtime: wait for the absolute deadline, take the
//! newest measurement without blocking, run one `ControllerProgram::step`
//! with the real elapsed time, send the command, hand the record and the
//! operator answers to the non-RT side. Every decision is the program's
//! (`shield_program`); this file owns only time, ports and queues. Nothing
//! here allocates, locks, logs or blocks (but the deadline sleep); the
//! allocation test in `tests/` counts every cycle.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crossbeam::queue::ArrayQueue;
use shield_program::{ControllerProgram, CycleRecord, CycleTiming, MAX_REQUESTS_PER_CYCLE, Tick};
use shield_protocol::{OperatorRequest, OperatorResponse, PlantMeasurement, ThrustCommand};
use shield_rt::{Clock, Heartbeat, Schedule};

/// The plant side as the cycle sees it: a non-blocking receive of the
/// newest measurement and a non-blocking send of the command.
pub trait Link {
    /// The newest measurement since the last call, if any.
    fn receive(&mut self) -> Option<PlantMeasurement>;
    /// Publish the command (must not block or allocate).
    fn send(&mut self, cmd: &ThrustCommand);
}

/// Queues and flags shared with the non-real-time threads.
#[derive(Debug)]
pub struct Shared {
    /// Cycle records to the recorder (bounded, lock-free).
    pub records: ArrayQueue<CycleRecord>,
    /// Operator requests to the cycle.
    pub requests: ArrayQueue<OperatorRequest>,
    /// Responses back to the operator server.
    pub responses: ArrayQueue<OperatorResponse>,
    /// Set to stop the cycle (signal, duration).
    pub stop: AtomicBool,
    /// Set by the cycle once it has run a cycle on a good measurement.
    pub first_good_cycle: AtomicBool,
    /// Set by the cycle when it has finished (after the stopping ramp).
    pub finished: AtomicBool,
    /// Bumped once per cycle (the supervisor's watchdog input).
    pub heartbeat: Heartbeat,
    /// Test hook: while non-zero the cycle spins this many ms once
    /// (a stalled cycle on purpose, for watchdog tests).
    pub stall_ms: AtomicU64,
}

impl Shared {
    /// Queues sized for `record_capacity` cycles of buffering.
    pub fn new(record_capacity: usize) -> Arc<Self> {
        Arc::new(Self {
            records: ArrayQueue::new(record_capacity.max(16)),
            requests: ArrayQueue::new(64),
            responses: ArrayQueue::new(64),
            stop: AtomicBool::new(false),
            first_good_cycle: AtomicBool::new(false),
            finished: AtomicBool::new(false),
            heartbeat: Heartbeat::new(),
            stall_ms: AtomicU64::new(0),
        })
    }
}

/// Hooks around each cycle's body (tests count allocations inside it).
pub trait Probe {
    /// Called right after the wake-up.
    fn begin(&mut self) {}
    /// Called right before going to sleep.
    fn end(&mut self) {}
}

/// No hooks.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProbe;
impl Probe for NoProbe {}

/// Run cycles until `shared.stop` is set, then `stop_cycles` more (the
/// stopping ramp). The program's t0 must be the schedule's start.
pub fn run_loop<L: Link, C: Clock, P: Probe>(
    program: &mut ControllerProgram,
    link: &mut L,
    clock: &C,
    mut schedule: Schedule,
    shared: &Shared,
    probe: &mut P,
    stop_cycles: u64,
) {
    debug_assert_eq!(program.t0_ns(), schedule.start_ns());
    let mut stop_left: Option<u64> = None;
    let mut dropped = 0u64;
    let mut requests = [OperatorRequest::default(); MAX_REQUESTS_PER_CYCLE];
    loop {
        let due = schedule.next_deadline();
        shield_rt::sleep_until_ns(due);
        let woke = clock.now_ns();
        probe.begin();
        let tick = schedule.on_wake(woke);
        let stall = shared.stall_ms.swap(0, Ordering::AcqRel);
        if stall > 0 {
            // Deliberate stall for watchdog tests: busy, so nothing beats.
            let until = clock.now_ns() + stall * 1_000_000;
            while clock.now_ns() < until {
                std::hint::spin_loop();
            }
        }
        if stop_left.is_none() && shared.stop.load(Ordering::Acquire) {
            stop_left = Some(stop_cycles);
        }
        let mut n = 0;
        while n < MAX_REQUESTS_PER_CYCLE
            && let Some(r) = shared.requests.pop()
        {
            requests[n] = r;
            n += 1;
        }
        let received = link.receive();
        let out = program.step(
            &Tick {
                index: tick.index,
                deadline_ns: tick.deadline_ns,
                now_ns: woke,
                elapsed_ns: tick.elapsed_ns,
            },
            received,
            &requests[..n],
            stop_left.is_some(),
        );
        link.send(&out.command);
        for r in out.responses.as_slice() {
            // A full response queue drops the oldest answer, never blocks.
            let _ = shared.responses.force_push(*r);
        }
        if program.ran_on_good_sample() {
            shared.first_good_cycle.store(true, Ordering::Release);
        }
        shared.heartbeat.beat();
        let done = clock.now_ns();
        let completion = schedule.on_done(done);
        if completion.overrun {
            program.note_overrun(tick.index);
        }
        let mut record: CycleRecord = out.record;
        record.timing = CycleTiming {
            // Latency against the deadline slept for: after a long stall the
            // schedule runs a later deadline, but the lateness is the stall's.
            wake_latency_ns: woke.saturating_sub(due),
            compute_ns: done.saturating_sub(woke),
            overruns: schedule.overruns(),
            skipped: schedule.skipped(),
            executed: schedule.executed(),
            dropped_records: dropped,
        };
        if shared.records.push(record).is_err() {
            dropped += 1;
        }
        probe.end();
        if let Some(left) = stop_left.as_mut() {
            if *left == 0 {
                break;
            }
            *left -= 1;
        }
    }
    shared.finished.store(true, Ordering::Release);
}
