//! `shield-protocol`: the contract between the processes of the shield thrust soft-PLC.
//!
//! * [`messages`]: `#[repr(C)]`, padding-free, `ZeroCopySend` wire types exchanged over
//!   iceoryx2 shared memory.
//! * [`codes`]: Rust enums for every `u32`-coded field, and the bitfield constants.
//! * [`ipc`]: service names, per-stack isolation prefix and the agreed iceoryx2 QoS.
//! * [`SCHEMA_VERSION`] / [`check_schema`]: every message carries the writer's schema
//!   version; readers reject messages from a different version.
//!
//! The crate defines data only; validation of contents lives with the consumers.

pub mod codes;
pub mod ipc;
pub mod messages;

use core::fmt;

pub use codes::{
    CommandMode, LawKind, OperatorAction, ProcessState, ResponseCode, Role, SafeReason,
    UnknownCode, measurement_status, rt_flags,
};
pub use ipc::*;
pub use messages::{
    CDR_LE_HEADER, CdrError, ControllerTelemetry, FieldValue, Heartbeat, LinkDifference,
    LinkMismatch, LinkParams, Message, OperatorRequest, OperatorResponse, PlantMeasurement,
    RecordedTick, ThrustCommand, WAKE_LATENCY_BOUNDS_NS,
};

/// Version of the wire schema. Bump on any change of a message layout or code meaning.
///
/// 3: `LinkParams` on [`SERVICE_LINK_PARAMS`] (peers of version 2 would not
/// check the link parameters).
/// 4: `ControllerTelemetry` carries the used measurement's seq, time of
/// validity, truth z and applied thrust (the recording's cycle record).
/// 5: `ControllerTelemetry` carries the cumulative wake-latency bucket counts
/// of every cycle (`wake_le_*_cycles`, `wake_latency_sum_ns`).
/// 6: `LinkParams` carries `machine.id` (the site file's machine).
pub const SCHEMA_VERSION: u32 = 6;

/// A peer speaks a different [`SCHEMA_VERSION`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SchemaMismatch {
    /// Version found in the peer's message.
    pub peer: u32,
    /// Version this build speaks ([`SCHEMA_VERSION`]).
    pub ours: u32,
}

impl fmt::Display for SchemaMismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "schema mismatch: peer speaks version {}, this build speaks version {}",
            self.peer, self.ours
        )
    }
}

impl std::error::Error for SchemaMismatch {}

/// Checks a peer's schema version against ours.
pub fn check_schema(peer: u32) -> Result<(), SchemaMismatch> {
    if peer == SCHEMA_VERSION {
        Ok(())
    } else {
        Err(SchemaMismatch {
            peer,
            ours: SCHEMA_VERSION,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_check() {
        assert!(check_schema(SCHEMA_VERSION).is_ok());
        let e = check_schema(7).expect_err("7 is not ours");
        assert_eq!(
            e.to_string(),
            format!(
                "schema mismatch: peer speaks version 7, this build speaks version {SCHEMA_VERSION}"
            )
        );
    }
}
