//! `shield-plant-link`: the plant end of the shield-protocol link, used by the emulator,
//! the test plants and every hardware adapter, plus the [`conformance`] suite each of them
//! must pass. The contract it implements is written out in `docs/ADAPTER.md`.
//!
//! Pure (no clock, no I/O, no allocation), defined in `shield-plant-contract` (which the
//! loopback of `shield-program` uses too, without this crate's ports) and re-exported here:
//! * [`gate`]: command validation (schema, monotonic seq, time of validity, finite, range
//!   (0, P_max], mode), the missing-command timeout and the safe behaviour.
//! * [`stamp`]: measurements with a strictly increasing seq (from 1 at every start) and
//!   time of validity, the applied command and the status bits.
//!
//! Edges (iceoryx2; time still enters as `now_ns`):
//! * [`ports`]: the node and ports, opened exactly as the controller expects.
//! * [`end`]: [`PlantEnd`], the ports + gate + stamper + command-board life cycle +
//!   heartbeat as one object.
//!
//! Runtime:
//! * [`driver`]: the periodic and lockstep loops around a [`PlantIo`] ("write the
//!   actuator, read the sensors"), so an adapter writes nothing else.
//!
//! Tests of an implementation:
//! * [`conformance`]: the controller's end played over iceoryx2 and the contract's cases,
//!   generic over the plant end ([`conformance::PlantUnderTest`],
//!   [`plant_conformance_tests!`]).
//!
//! Deliberately lacks: any plant physics, any controller logic, configuration files.

// Tests may unwrap (the workspace warns on it for production code paths).
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod conformance;
pub mod driver;
pub mod end;
pub mod ports;

pub use shield_plant_contract::{gate, stamp};

pub use driver::{PlantIo, RunError, RunOptions, Summary, run, serve};
pub use end::{EndCounts, Pacing, PlantEnd, PlantEndSettings, Polled, PublishError};
pub use gate::{CommandGate, GateCounts, GateSettings, Offer, Rejection, SettingsError, Verdict};
pub use ports::{
    BoardError, CommandBoard, OpenError, Ports, SendFailure, WaitError, remove_stale_nodes,
};
pub use stamp::{Flags, Sample, StampError, Stamper};
