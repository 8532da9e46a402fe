//! What the cycle hands the black box: one frame per executed cycle, the
//! operator exchanges beside it, and now and then a snapshot of the whole
//! controller program. All plain data, moved through bounded queues.

use shield_program::{ControllerProgram, CycleRecord};
use shield_protocol::{
    OperatorRequest, OperatorResponse, PlantMeasurement, RecordedTick, ThrustCommand,
};

/// One executed cycle: its inputs (the tick, the measurement as received)
/// and outputs (the command, the cycle record).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleFrame {
    /// The tick, whether the service was stopping, the overrun, and how many
    /// measurements and operator requests reached the cycle.
    pub tick: RecordedTick,
    /// The measurement as received (before validation), if any.
    pub received: Option<PlantMeasurement>,
    /// The command sent.
    pub command: ThrustCommand,
    /// The cycle record.
    pub record: CycleRecord,
    /// Every executed cycle's wake latency up to this one, bucketed (the
    /// telemetry's histogram: a frame the full queue drops loses no count).
    pub wake: crate::telemetry::WakeCounts,
}

/// One operator request a cycle took and the program's answer to it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorExchange {
    /// `RecordedTick::executed` of the cycle that answered it.
    pub executed: u64,
    /// The request as received.
    pub request: OperatorRequest,
    /// The answer sent back.
    pub response: OperatorResponse,
}

/// The controller program's whole state after executed cycle
/// `after_executed` (0 = before the first cycle): a replay or a seek starts
/// here and runs the cycles that follow.
#[derive(Debug, Clone)]
pub struct Snapshot {
    /// Executed cycles the state includes.
    pub after_executed: u64,
    /// Deadline index of that cycle (0 before the first).
    pub index: u64,
    /// Its deadline [ns, monotonic] (the schedule's start before the first).
    pub deadline_ns: u64,
    /// The program.
    pub program: ControllerProgram,
}

impl Snapshot {
    /// A snapshot slot holding a copy of `program` (allocates: made before
    /// the cycle starts; the cycle refills slots with `fill`).
    pub fn slot(program: &ControllerProgram) -> Box<Snapshot> {
        Box::new(Snapshot {
            after_executed: 0,
            index: 0,
            deadline_ns: program.t0_ns(),
            program: program.clone(),
        })
    }

    /// Overwrite with `program`'s state after cycle `after_executed`;
    /// allocation-free.
    pub fn fill(
        &mut self,
        program: &ControllerProgram,
        after_executed: u64,
        index: u64,
        deadline_ns: u64,
    ) {
        program.snapshot_into(&mut self.program);
        self.after_executed = after_executed;
        self.index = index;
        self.deadline_ns = deadline_ns;
    }
}
