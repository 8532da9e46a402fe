//! Coded `u32` fields of the wire messages and their Rust enums.
//!
//! Every coded field travels as a plain `u32` (no Rust enum crosses shared memory, so a
//! peer writing an unknown value can never produce an invalid Rust enum). Decode with
//! `TryFrom<u32>`, encode with `as_u32()`.
//!
//! Numbering rule: codes that *command* or *identify* something (modes, actions, roles,
//! process states) start at 1, so an all-zero (uninitialised or cleared) buffer never decodes
//! to a valid command. Codes where zero is a natural "nothing" (`SafeReason::None`,
//! `ResponseCode::Ok`, `LawKind::Unspecified`) use 0 for that.

use core::fmt;

/// A `u32` on the wire did not map to any variant of the named code enum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UnknownCode {
    /// Name of the code enum that was being decoded (e.g. `"CommandMode"`).
    pub kind: &'static str,
    /// The raw value that was received.
    pub value: u32,
}

impl fmt::Display for UnknownCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "unknown {} code {}", self.kind, self.value)
    }
}

impl std::error::Error for UnknownCode {}

/// Defines a `u32`-coded enum with `as_u32`, `name`, `ALL`, `TryFrom<u32>` and `Display`.
macro_rules! coded_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $value:literal => $text:literal ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
        #[repr(u32)]
        pub enum $name {
            $( $(#[$vmeta])* $variant = $value ),+
        }

        impl $name {
            /// Every variant, in code order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            /// The value as it travels on the wire.
            #[must_use]
            pub const fn as_u32(self) -> u32 {
                self as u32
            }

            /// Human-readable name (for logs and the HMI).
            #[must_use]
            pub const fn name(&self) -> &'static str {
                match self {
                    $( $name::$variant => $text ),+
                }
            }
        }

        impl TryFrom<u32> for $name {
            type Error = UnknownCode;

            fn try_from(value: u32) -> Result<Self, Self::Error> {
                match value {
                    $( $value => Ok($name::$variant), )+
                    _ => Err(UnknownCode { kind: stringify!($name), value }),
                }
            }
        }

        impl From<$name> for u32 {
            fn from(v: $name) -> u32 {
                v.as_u32()
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

coded_enum! {
    /// Mode of a [`ThrustCommand`](crate::ThrustCommand) (and of the controller, in telemetry).
    pub enum CommandMode {
        /// Closed-loop control; `f_u_n` is the control law output (after interlocks).
        Normal = 1 => "normal",
        /// Safe state: hold the current position; `f_u_n` is the holding force.
        SafeHold = 2 => "safe hold",
        /// Safe state: ramp the thrust force down towards zero.
        SafeRamp = 3 => "safe ramp",
        /// Orderly shutdown in progress; the plant side should expect commands to stop.
        Stopping = 4 => "stopping",
    }
}

coded_enum! {
    /// Why the controller is (or last went) in its safe state.
    pub enum SafeReason {
        /// Not in a safe state.
        None = 0 => "none",
        /// A measurement contained NaN or infinity.
        NonFiniteMeasurement = 1 => "non-finite measurement",
        /// A measurement was outside its plausible physical range.
        OutOfRangeMeasurement = 2 => "out-of-range measurement",
        /// The newest measurement is older than the allowed age.
        StaleMeasurement = 3 => "stale measurement",
        /// Too many measurement sequence gaps within the monitoring window.
        SequenceGapStorm = 4 => "sequence gap storm",
        /// The barrier-Lyapunov constraint was violated.
        BarrierEscape = 5 => "barrier escape |eta2| >= kb2",
        /// The control law produced NaN or infinity.
        NonFiniteLawOutput = 6 => "non-finite control law output",
        /// Cycle overruns exceeded the configured budget.
        OverrunBudget = 7 => "cycle overrun budget exceeded",
        /// The operator requested HOLD.
        OperatorHold = 8 => "operator hold",
        /// No measurements from the plant / emulator at all (peer gone).
        PlantLost = 9 => "plant lost (no measurements)",
        /// The controller has not yet received enough valid data to close the loop.
        Startup = 10 => "startup (waiting for valid measurements)",
        /// A peer speaks a different [`SCHEMA_VERSION`](crate::SCHEMA_VERSION).
        SchemaMismatch = 11 => "schema version mismatch with peer",
        /// Displacement jumped further than physics allows in one period.
        MeasurementJump = 12 => "implausible displacement jump",
        /// The service is stopping.
        Shutdown = 13 => "service stopping",
        /// Displacement and velocity disagree over time (frozen or drifting sensor).
        InconsistentMeasurement = 14 => "inconsistent measurement (frozen or drifting sensor)",
        /// A sample older than the last one, or stamped in the future.
        OutOfOrderSample = 15 => "sample out of order or from the future",
    }
}

coded_enum! {
    /// Which control law produced the telemetry.
    pub enum LawKind {
        /// Not specified / not yet known.
        Unspecified = 0 => "unspecified",
        /// The paper's adaptive finite-time backstepping law with its input filter.
        Backstepping = 1 => "backstepping",
        /// The paper's law without the input filter (paper Fig. 8).
        BacksteppingUnfiltered = 2 => "backstepping-unfiltered",
        /// PI on position with friction feed-forward (the baseline).
        PiFf = 3 => "pi-ff",
    }
}

coded_enum! {
    /// Role of the process sending a [`Heartbeat`](crate::Heartbeat).
    pub enum Role {
        /// The real-time controller.
        Controller = 1 => "controller",
        /// The plant emulator.
        Emulator = 2 => "emulator",
        /// An operator HMI.
        Hmi = 3 => "hmi",
        /// A hardware adapter (real plant I/O).
        Adapter = 4 => "adapter",
    }
}

coded_enum! {
    /// Lifecycle state reported in a [`Heartbeat`](crate::Heartbeat).
    pub enum ProcessState {
        /// Initialising; not yet exchanging process data.
        Starting = 1 => "starting",
        /// Operating normally.
        Running = 2 => "running",
        /// Running, but in a safe state (see telemetry for the reason).
        Safe = 3 => "safe state",
        /// Shutting down in an orderly way.
        ShuttingDown = 4 => "shutting down",
    }
}

coded_enum! {
    /// Action requested in an [`OperatorRequest`](crate::OperatorRequest).
    pub enum OperatorAction {
        /// Enter the safe hold state.
        Hold = 1 => "hold",
        /// Leave an operator hold and resume closed-loop control.
        Resume = 2 => "resume",
        /// Set the reference advance velocity to `value_mps`.
        SetVelocity = 3 => "set velocity",
        /// Acknowledge a latched safe state so that a resume becomes possible.
        Acknowledge = 4 => "acknowledge",
    }
}

coded_enum! {
    /// Result code of an [`OperatorResponse`](crate::OperatorResponse).
    pub enum ResponseCode {
        /// Request accepted and applied.
        Ok = 0 => "ok",
        /// The requested value is outside the permitted range.
        OutOfRange = 1 => "value out of range",
        /// The requested value is NaN or infinite.
        NotFinite = 2 => "value not finite",
        /// The request is not allowed while the controller is in a safe state.
        RejectedInSafeState = 3 => "rejected in safe state",
        /// The action code is not known to the controller.
        UnknownAction = 4 => "unknown action",
        /// The request carries a different schema version.
        SchemaMismatch = 5 => "schema version mismatch",
        /// The controller is not ready (e.g. still starting up).
        NotReady = 6 => "controller not ready",
        /// A latched safe-state cause is still present; acknowledge is not possible yet.
        CauseStillPresent = 7 => "safe-state cause still present",
    }
}

/// Bits of [`PlantMeasurement::status`](crate::PlantMeasurement::status).
pub mod measurement_status {
    /// The sensors are healthy; `x1_m` / `x2_mps` are valid.
    pub const SENSOR_OK: u32 = 1 << 0;
    /// The measurement comes from the emulator, not from real hardware.
    pub const EMULATED: u32 = 1 << 1;
    /// The plant side lost commands and applies its own safe behaviour.
    pub const SAFE_BEHAVIOUR: u32 = 1 << 2;
    /// The plant side is driven in lockstep (waits for each command).
    pub const LOCKSTEP: u32 = 1 << 3;
    /// The actuator saturated: `f_u_applied_n` differs from the commanded force.
    pub const ACTUATOR_SATURATED: u32 = 1 << 4;
    /// The plant side rejected the last command (bad schema, non-finite, ...).
    pub const COMMAND_REJECTED: u32 = 1 << 5;
    /// All defined bits.
    pub const ALL: u32 =
        SENSOR_OK | EMULATED | SAFE_BEHAVIOUR | LOCKSTEP | ACTUATOR_SATURATED | COMMAND_REJECTED;
}

/// Bits of [`ControllerTelemetry::rt_flags`](crate::ControllerTelemetry::rt_flags): which
/// real-time measures were successfully applied to the controller process.
pub mod rt_flags {
    /// Running under `SCHED_FIFO`.
    pub const RT_FIFO: u32 = 1 << 0;
    /// Memory locked with `mlockall`.
    pub const RT_MLOCK: u32 = 1 << 1;
    /// Pinned to a CPU (affinity set).
    pub const RT_AFFINITY: u32 = 1 << 2;
    /// `/dev/cpu_dma_latency` held open with a low target.
    pub const RT_DMA_LATENCY: u32 = 1 << 3;
    /// Timer slack reduced (`PR_SET_TIMERSLACK`).
    pub const RT_TIMERSLACK: u32 = 1 << 4;
    /// All defined bits.
    pub const ALL: u32 = RT_FIFO | RT_MLOCK | RT_AFFINITY | RT_DMA_LATENCY | RT_TIMERSLACK;

    /// Names of the set bits, for logs (`"RT_FIFO|RT_MLOCK"`); `"none"` when empty.
    #[must_use]
    pub fn describe(flags: u32) -> String {
        const NAMES: [(u32, &str); 5] = [
            (RT_FIFO, "RT_FIFO"),
            (RT_MLOCK, "RT_MLOCK"),
            (RT_AFFINITY, "RT_AFFINITY"),
            (RT_DMA_LATENCY, "RT_DMA_LATENCY"),
            (RT_TIMERSLACK, "RT_TIMERSLACK"),
        ];
        let parts: Vec<&str> = NAMES
            .iter()
            .filter(|(bit, _)| flags & bit != 0)
            .map(|(_, n)| *n)
            .collect();
        if parts.is_empty() {
            "none".to_owned()
        } else {
            parts.join("|")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip<T>(all: &[T])
    where
        T: Copy + PartialEq + core::fmt::Debug + TryFrom<u32, Error = UnknownCode> + Into<u32>,
    {
        for v in all {
            let raw: u32 = (*v).into();
            assert_eq!(T::try_from(raw), Ok(*v));
        }
    }

    #[test]
    fn all_codes_roundtrip() {
        roundtrip(CommandMode::ALL);
        roundtrip(SafeReason::ALL);
        roundtrip(LawKind::ALL);
        roundtrip(Role::ALL);
        roundtrip(ProcessState::ALL);
        roundtrip(OperatorAction::ALL);
        roundtrip(ResponseCode::ALL);
    }

    #[test]
    fn zero_is_not_a_command() {
        assert!(CommandMode::try_from(0).is_err());
        assert!(OperatorAction::try_from(0).is_err());
        assert!(Role::try_from(0).is_err());
        assert!(ProcessState::try_from(0).is_err());
        assert_eq!(SafeReason::try_from(0), Ok(SafeReason::None));
        assert_eq!(ResponseCode::try_from(0), Ok(ResponseCode::Ok));
    }

    #[test]
    fn unknown_code_is_reported() {
        let e = CommandMode::try_from(99).expect_err("99 is unknown");
        assert_eq!(e.to_string(), "unknown CommandMode code 99");
    }

    #[test]
    fn names() {
        assert_eq!(
            SafeReason::BarrierEscape.name(),
            "barrier escape |eta2| >= kb2"
        );
        assert_eq!(SafeReason::OperatorHold.to_string(), "operator hold");
        assert_eq!(rt_flags::describe(0), "none");
        assert_eq!(
            rt_flags::describe(rt_flags::RT_FIFO | rt_flags::RT_MLOCK),
            "RT_FIFO|RT_MLOCK"
        );
    }
}
