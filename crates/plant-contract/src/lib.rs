//! `shield-plant-contract`: the plant end's side of the contract of `docs/ADAPTER.md`, pure.
//! Every plant end uses it: `shield-plant-link` (the emulator, the test plants, hardware
//! adapters) around its iceoryx2 ports, and the loopback of `shield-program` on simulated
//! time, which must not link port code.
//!
//! * [`gate`]: command validation (schema, monotonic seq, time of validity, finite, range
//!   (0, P_max], mode), the missing-command timeout and the safe behaviour.
//! * [`stamp`]: measurements with a strictly increasing seq (from 1 at every start) and
//!   time of validity, the applied command and the status bits.
//! * [`rules`]: what a plant end promises ([`Contract`]), the rules every measurement it
//!   publishes obeys ([`rules::check_stream`]) and the commands the cases send, shared by
//!   the conformance suite over iceoryx2 (`shield_plant_link::conformance`) and the cases
//!   on simulated time ([`sim`]).
//! * [`sim`]: the conformance cases for a plant end driven tick by tick on simulated time
//!   ([`sim::SimPlant`]), deterministic, for a plant end that has no process of its own.
//!
//! Deliberately lacks: clocks, threads, iceoryx2 ports, plant physics.

// Tests may unwrap (the workspace warns on it for production code paths).
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod gate;
pub mod rules;
pub mod sim;
pub mod stamp;

pub use gate::{CommandGate, GateCounts, GateSettings, Offer, Rejection, SettingsError, Verdict};
pub use rules::{Contract, Received, Violation};
pub use stamp::{Flags, Sample, StampError, Stamper};

/// How a plant end is paced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// Waits for each command and integrates one period per command (simulation only).
    /// The missing-command timeout is armed by the first accepted command: before it the
    /// plant is frozen, which is already safe.
    Lockstep,
    /// Runs in real time at its own period (hardware, or a free-running simulation). The
    /// timeout is armed at start: a missing controller matters from the first period.
    Periodic,
}
