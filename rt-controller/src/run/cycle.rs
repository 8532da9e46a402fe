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
use shield_protocol::{
    OperatorRequest, OperatorResponse, PlantMeasurement, RecordedTick, ThrustCommand,
};
use shield_rt::{Clock, Heartbeat, Schedule};

use crate::blackbox::frame::{CycleFrame, OperatorExchange, Snapshot};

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
    /// Cycle frames to the recorder (bounded, lock-free).
    pub records: ArrayQueue<CycleFrame>,
    /// Frames the full `records` queue could not take.
    pub records_dropped: AtomicU64,
    /// Operator requests taken and answered, to the recorder.
    pub operator_log: ArrayQueue<OperatorExchange>,
    /// Operator exchanges the full `operator_log` could not take.
    pub operator_log_dropped: AtomicU64,
    /// Snapshots of the program, to the recorder.
    pub snapshots: ArrayQueue<Box<Snapshot>>,
    /// Empty snapshot slots, back from the recorder.
    pub snapshot_slots: ArrayQueue<Box<Snapshot>>,
    /// Snapshots not taken because no slot was free.
    pub snapshots_missed: AtomicU64,
    /// A snapshot every this many executed cycles (0 = none).
    pub snapshot_every: AtomicU64,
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
    /// Test hook (feature `test-hooks`, never in a production build): while
    /// non-zero the cycle spins this many ms once (a stalled cycle on
    /// purpose, for watchdog tests).
    #[cfg(feature = "test-hooks")]
    pub stall_ms: AtomicU64,
}

impl Shared {
    /// Queues sized for `record_capacity` cycles of buffering.
    pub fn new(record_capacity: usize) -> Arc<Self> {
        Arc::new(Self {
            records: ArrayQueue::new(record_capacity.max(16)),
            operator_log: ArrayQueue::new(256),
            records_dropped: AtomicU64::new(0),
            operator_log_dropped: AtomicU64::new(0),
            snapshots: ArrayQueue::new(SNAPSHOT_SLOTS),
            snapshot_slots: ArrayQueue::new(SNAPSHOT_SLOTS),
            snapshots_missed: AtomicU64::new(0),
            snapshot_every: AtomicU64::new(0),
            requests: ArrayQueue::new(64),
            responses: ArrayQueue::new(64),
            stop: AtomicBool::new(false),
            first_good_cycle: AtomicBool::new(false),
            finished: AtomicBool::new(false),
            heartbeat: Heartbeat::new(),
            #[cfg(feature = "test-hooks")]
            stall_ms: AtomicU64::new(0),
        })
    }
}

/// Snapshot slots in circulation between the cycle and the recorder.
pub const SNAPSHOT_SLOTS: usize = 4;

impl Shared {
    /// Take a snapshot of `program` every `every` executed cycles (0 =
    /// none), starting with one of its state now (before the first cycle).
    /// Allocates the slots: call before the cycle starts.
    pub fn enable_snapshots(&self, program: &ControllerProgram, every: u64) {
        self.snapshot_every.store(every, Ordering::Release);
        if every == 0 {
            return;
        }
        while self.snapshot_slots.len() + 1 < SNAPSHOT_SLOTS {
            let _ = self.snapshot_slots.push(Snapshot::slot(program));
        }
        let _ = self.snapshots.push(Snapshot::slot(program));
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
    let snapshot_every = shared.snapshot_every.load(Ordering::Acquire);
    let mut wake = crate::telemetry::wake_counts();
    loop {
        let due = schedule.next_deadline();
        shield_rt::sleep_until_ns(due);
        let woke = clock.now_ns();
        probe.begin();
        let tick = schedule.on_wake(woke);
        #[cfg(feature = "test-hooks")]
        if let stall @ 1.. = shared.stall_ms.swap(0, Ordering::AcqRel) {
            // Deliberate stall for watchdog tests: busy, so nothing beats.
            let until = clock.now_ns() + stall * 1_000_000;
            while clock.now_ns() < until {
                std::hint::spin_loop();
            }
        }
        if stop_left.is_none() && shared.stop.load(Ordering::Acquire) {
            stop_left = Some(stop_cycles);
        }
        let stopping = stop_left.is_some();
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
            stopping,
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
        // Latency against the deadline slept for: after a long stall the
        // schedule runs a later deadline, but the lateness is the stall's.
        let wake_latency_ns = woke.saturating_sub(due);
        wake.record(wake_latency_ns);
        record.timing = CycleTiming {
            wake_latency_ns,
            compute_ns: done.saturating_sub(woke),
            overruns: schedule.overruns(),
            skipped: schedule.skipped(),
            executed: schedule.executed(),
            dropped_records: dropped,
        };
        let executed = schedule.executed();
        for (request, response) in requests[..n].iter().zip(out.responses.as_slice()) {
            let exchange = OperatorExchange {
                executed,
                request: *request,
                response: *response,
            };
            if shared.operator_log.push(exchange).is_err() {
                shared.operator_log_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
        // The snapshot goes first: once the recorder holds this cycle's
        // frame, the state after it is already queued.
        if snapshot_every > 0 && executed.is_multiple_of(snapshot_every) {
            match shared.snapshot_slots.pop() {
                Some(mut slot) => {
                    slot.fill(program, executed, tick.index, tick.deadline_ns);
                    if let Err(slot) = shared.snapshots.push(slot) {
                        let _ = shared.snapshot_slots.push(slot);
                        shared.snapshots_missed.fetch_add(1, Ordering::Relaxed);
                    }
                }
                None => {
                    shared.snapshots_missed.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        let frame = CycleFrame {
            tick: RecordedTick {
                index: tick.index,
                deadline_ns: tick.deadline_ns,
                now_ns: woke,
                elapsed_ns: tick.elapsed_ns,
                executed,
                dropped_before: dropped,
                stopping: u32::from(stopping),
                overrun: u32::from(completion.overrun),
                measurement: u32::from(received.is_some()),
                requests: n as u32,
            },
            received,
            command: out.command,
            record,
            wake,
        };
        if shared.records.push(frame).is_err() {
            dropped += 1;
            shared.records_dropped.store(dropped, Ordering::Relaxed);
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
