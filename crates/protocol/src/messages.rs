//! Wire messages exchanged over iceoryx2 shared memory.
//!
//! Layout rules (checked at compile time by the `message!` macro):
//! * `#[repr(C)]`, only `u64` / `f64` / `u32` fields, 8-byte fields first, then 4-byte fields,
//!   an explicit `reserved` field (always 0) where the number of 4-byte fields is odd: the size of every message is
//!   exactly the sum of its field sizes, so there are no (uninitialised) padding bytes.
//! * No `bool`: a peer could write any byte and an invalid `bool` is undefined behaviour.
//!   Flags are `u32` (0 = false, anything else = true, writers write 0/1).
//! * Coded fields are `u32`; decode with the enums in [`crate::codes`].
//! * Physical quantities carry their unit in the name (`_m`, `_mps`, `_n`, `_ns`, `_s`).

use iceoryx2::prelude::ZeroCopySend;

use crate::SCHEMA_VERSION;
use crate::codes::{CommandMode, OperatorAction};

/// Common accessors of all wire messages.
pub trait Message: Copy + Default + core::fmt::Debug {
    /// The `#[type_name]` under which the type is registered with iceoryx2.
    const TYPE_NAME: &'static str;
    /// Sequence number (for request/response messages: the request id).
    fn seq(&self) -> u64;
    /// Monotonic time (ns) at which the content was valid.
    fn t_valid_ns(&self) -> u64;
    /// Schema version the writer speaks.
    fn schema_version(&self) -> u32;
}

/// One field's value, for generic readers of a message (export, replay
/// reports).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FieldValue {
    /// A `u64` field.
    U64(u64),
    /// An `f64` field.
    F64(f64),
    /// A `u32` field.
    U32(u32),
}

/// A message's bytes could not be decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CdrError {
    /// The message type.
    pub type_name: &'static str,
    /// Bytes expected (4-byte encapsulation header plus the fields).
    pub expected: usize,
    /// Bytes found.
    pub found: usize,
    /// True when the length was right but the encapsulation header was not
    /// little-endian plain CDR.
    pub bad_header: bool,
}

impl core::fmt::Display for CdrError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        if self.bad_header {
            write!(
                f,
                "{}: not little-endian CDR (encapsulation header)",
                self.type_name
            )
        } else {
            write!(
                f,
                "{}: {} bytes, expected {}",
                self.type_name, self.found, self.expected
            )
        }
    }
}

impl std::error::Error for CdrError {}

/// The encapsulation header of little-endian plain CDR (ROS 2's encoding).
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// The ROS 2 `.msg` type of a field type.
macro_rules! ros2_type {
    (u64) => {
        "uint64"
    };
    (f64) => {
        "float64"
    };
    (u32) => {
        "uint32"
    };
}

/// Defines a wire struct and asserts at compile time that it has no padding.
///
/// The same field list gives its recording encoding: ROS 2 CDR, little
/// endian, with the `.msg` schema text in `ROS2MSG` (what MCAP readers such
/// as Foxglove decode). With 8-byte fields first and an even number of
/// 4-byte fields, CDR's alignment adds no padding, so the encoding is the
/// 4-byte header followed by the fields in order.
macro_rules! message {
    (
        $(#[$meta:meta])*
        pub struct $name:ident : $type_name:literal {
            $( $(#[$fmeta:meta])* pub $field:ident : $ty:ident ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
        #[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
        #[type_name($type_name)]
        #[repr(C)]
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $ty ),+
        }

        const _: () = assert!(
            core::mem::size_of::<$name>() == 0 $(+ core::mem::size_of::<$ty>())+,
            concat!(stringify!($name), " has padding bytes")
        );
        const _: () = assert!(core::mem::align_of::<$name>() == 8);

        impl $name {
            /// The `#[type_name]` under which iceoryx2 registers this type.
            pub const TYPE_NAME: &'static str = $type_name;
            /// The ROS 2 type name of the recording encoding
            /// (`package/msg/Type`, as ROS 2 tools and Foxglove expect).
            pub const ROS2_NAME: &'static str = concat!("shield/msg/", stringify!($name));
            /// The ROS 2 `.msg` definition of the recording encoding.
            pub const ROS2MSG: &'static str =
                concat!($( ros2_type!($ty), " ", stringify!($field), "\n" ),+);
            /// Field names, in order.
            pub const FIELDS: &'static [&'static str] = &[$( stringify!($field) ),+];
            /// Length of the CDR encoding [bytes].
            pub const CDR_LEN: usize = 4 + core::mem::size_of::<$name>();

            /// Append the CDR encoding (little endian) to `out`.
            pub fn encode_cdr(&self, out: &mut Vec<u8>) {
                out.extend_from_slice(&CDR_LE_HEADER);
                $( out.extend_from_slice(&self.$field.to_le_bytes()); )+
            }

            /// Decode a CDR encoding written by [`Self::encode_cdr`].
            pub fn decode_cdr(b: &[u8]) -> Result<Self, CdrError> {
                let err = |bad_header| CdrError {
                    type_name: $type_name,
                    expected: Self::CDR_LEN,
                    found: b.len(),
                    bad_header,
                };
                if b.len() != Self::CDR_LEN {
                    return Err(err(false));
                }
                if b[..4] != CDR_LE_HEADER {
                    return Err(err(true));
                }
                let mut at = 4;
                $(
                    let n = core::mem::size_of::<$ty>();
                    let mut raw = [0u8; core::mem::size_of::<$ty>()];
                    raw.copy_from_slice(&b[at..at + n]);
                    let $field = <$ty>::from_le_bytes(raw);
                    at += n;
                )+
                debug_assert_eq!(at, Self::CDR_LEN);
                Ok(Self { $( $field ),+ })
            }

            /// Visit every field with its name, in order.
            pub fn for_each_field(&self, mut f: impl FnMut(&'static str, FieldValue)) {
                $( f(stringify!($field), field_value!($ty, self.$field)); )+
            }
        }
    };
}

/// Wrap a field in its [`FieldValue`] variant.
macro_rules! field_value {
    (u64, $e:expr) => {
        FieldValue::U64($e)
    };
    (f64, $e:expr) => {
        FieldValue::F64($e)
    };
    (u32, $e:expr) => {
        FieldValue::U32($e)
    };
}

message! {
    /// Plant state published by the emulator or a hardware adapter every cycle.
    pub struct PlantMeasurement: "shield::PlantMeasurement" {
        /// Sequence number, incremented by one per published measurement.
        pub seq: u64,
        /// Monotonic time (ns, `CLOCK_MONOTONIC`) at which the state was sampled.
        pub t_valid_ns: u64,
        /// `seq` of the [`ThrustCommand`] currently applied to the actuator (0 = none yet).
        pub cmd_seq_applied: u64,
        /// Shield position (m).
        pub x1_m: f64,
        /// Shield advance velocity (m/s).
        pub x2_mps: f64,
        /// Emulator ground truth of the LuGre bristle deflection z (m); NaN from hardware.
        pub truth_z_m: f64,
        /// Thrust force actually applied to the plant (N), after actuator limits.
        pub f_u_applied_n: f64,
        /// Schema version the writer speaks (see [`SCHEMA_VERSION`]).
        pub schema_version: u32,
        /// Status bitfield, see [`crate::codes::measurement_status`].
        pub status: u32,
        /// 1 when the `truth_*` fields are valid (emulator), 0 otherwise (hardware).
        pub truth_valid: u32,
        /// Explicit padding, always 0.
        pub reserved: u32,
    }
}

impl Default for PlantMeasurement {
    /// All zero except the schema version; the truth is marked invalid (`truth_z_m` = NaN).
    fn default() -> Self {
        Self {
            seq: 0,
            t_valid_ns: 0,
            cmd_seq_applied: 0,
            x1_m: 0.0,
            x2_mps: 0.0,
            truth_z_m: f64::NAN,
            f_u_applied_n: 0.0,
            schema_version: SCHEMA_VERSION,
            status: 0,
            truth_valid: 0,
            reserved: 0,
        }
    }
}

impl PlantMeasurement {
    /// What a controller holds before its first measurement: `seq` 0 and
    /// every measured quantity NaN (unknown, not zero: a display, a metric or
    /// a recording of this must not read as a shield at rest at x1 = 0 with no
    /// thrust on the cylinders).
    #[must_use]
    pub fn none() -> Self {
        Self {
            x1_m: f64::NAN,
            x2_mps: f64::NAN,
            f_u_applied_n: f64::NAN,
            ..Self::default()
        }
    }
}

message! {
    /// Thrust force command published by the controller every cycle.
    pub struct ThrustCommand: "shield::ThrustCommand" {
        /// Sequence number, incremented by one per published command.
        pub seq: u64,
        /// Monotonic time (ns) at which the command was computed.
        pub t_valid_ns: u64,
        /// `seq` of the [`PlantMeasurement`] this command was computed from.
        pub answers_measurement_seq: u64,
        /// Commanded thrust force (N).
        pub f_u_n: f64,
        /// Schema version the writer speaks.
        pub schema_version: u32,
        /// Command mode, a [`CommandMode`] code.
        pub mode: u32,
    }
}

impl Default for ThrustCommand {
    /// Zero force in [`CommandMode::SafeHold`] (zero is not a valid mode code).
    fn default() -> Self {
        Self {
            seq: 0,
            t_valid_ns: 0,
            answers_measurement_seq: 0,
            f_u_n: 0.0,
            schema_version: SCHEMA_VERSION,
            mode: CommandMode::SafeHold.as_u32(),
        }
    }
}

message! {
    /// Controller internals published every cycle for HMI, logging and tests.
    pub struct ControllerTelemetry: "shield::ControllerTelemetry" {
        /// Sequence number, incremented by one per published telemetry sample.
        pub seq: u64,
        /// Monotonic time (ns) of the controller cycle this sample describes.
        pub t_valid_ns: u64,
        /// Number of controller cycles executed since start.
        pub cycles: u64,
        /// Number of cycles whose compute finished after the next deadline.
        pub overruns: u64,
        /// Number of periods skipped entirely (missed wake-ups).
        pub skipped_cycles: u64,
        /// Wake-up latency of this cycle (ns): actual wake time minus scheduled time.
        pub wake_latency_ns: u64,
        /// Compute time of this cycle (ns).
        pub compute_ns: u64,
        /// Running 99th percentile of the wake-up latency (ns).
        pub wake_latency_p99_ns: u64,
        /// Maximum wake-up latency since start (ns).
        pub wake_latency_max_ns: u64,
        /// Age of the measurement used in this cycle (ns): cycle time minus its `t_valid_ns`.
        pub measurement_age_ns: u64,
        /// Number of measurements rejected by validation since start.
        pub rejected_measurements: u64,
        /// Number of transitions into the safe state since start.
        pub safe_state_entries: u64,
        /// `seq` of the measurement used in this cycle (0 before the first).
        pub measurement_seq: u64,
        /// Time of validity of the measurement used in this cycle (ns, monotonic).
        pub measurement_t_valid_ns: u64,
        /// Controller time since start (s).
        pub t_s: f64,
        /// Measured position used by the law (m).
        pub x1_m: f64,
        /// Measured velocity used by the law (m/s).
        pub x2_mps: f64,
        /// Observer estimate of the LuGre bristle deflection z (m).
        pub z_hat_m: f64,
        /// The emulator's true bristle deflection z of that measurement (m); NaN from
        /// hardware.
        pub truth_z_m: f64,
        /// Thrust the plant reported applied in that measurement (N).
        pub f_u_applied_n: f64,
        /// Reference position (m).
        pub x1d_m: f64,
        /// Reference velocity (m/s).
        pub x2d_mps: f64,
        /// Actuated thrust force actually commanded (N), after interlocks.
        pub f_u_n: f64,
        /// Control law output before interlocks / saturation (N).
        pub f_u_law_n: f64,
        /// Law-internal virtual input u (N).
        pub u_n: f64,
        /// Backstepping error coordinate 1 (position error, m).
        pub eta1: f64,
        /// Backstepping error coordinate 2 (velocity-level error, constrained by `kb2`).
        pub eta2: f64,
        /// Backstepping error coordinate 3 (force-level error).
        pub eta3: f64,
        /// Adaptive parameter estimate 1.
        pub theta1: f64,
        /// Adaptive parameter estimate 2.
        pub theta2: f64,
        /// Adaptive parameter estimate 3.
        pub theta3: f64,
        /// Disturbance estimate d_hat (N).
        pub d_hat: f64,
        /// LuGre bristle stiffness estimate sigma0_hat (N/m).
        pub sigma0_hat: f64,
        /// LuGre bristle damping estimate sigma1_hat (N s/m).
        pub sigma1_hat: f64,
        /// Inertia-related estimate j2_hat.
        pub j2_hat: f64,
        /// Barrier bound on |eta2|; the HMI shows |eta2| / kb2.
        pub kb2: f64,
        /// Maximum admissible thrust force (N).
        pub p_max_n: f64,
        /// Reference advance velocity setpoint (m/s).
        pub v_set_mps: f64,
        /// Estimate of the earth-pressure load F from measured motion and thrust (N); NaN
        /// while unknown (or with the load observer off).
        pub f_hat_n: f64,
        /// Highest speed the ground allows within the thrust range at that load (m/s); NaN
        /// while unknown.
        pub v_limit_mps: f64,
        /// Cycles since start whose wake-up latency was at most 10 us (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_10us_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 20 us (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_20us_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 50 us (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_50us_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 100 us (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_100us_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 200 us (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_200us_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 500 us (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_500us_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 1 ms (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_1ms_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 2 ms (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_2ms_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 5 ms (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_5ms_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 10 ms (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_10ms_cycles: u64,
        /// Cycles since start whose wake-up latency was at most 20 ms (cumulative
        /// over the run; every executed cycle, counted by the cycle itself).
        pub wake_le_20ms_cycles: u64,
        /// Sum of the wake-up latency of every executed cycle since start (ns).
        pub wake_latency_sum_ns: u64,
        /// Schema version the writer speaks.
        pub schema_version: u32,
        /// 1 while the controller is in a safe state, 0 otherwise.
        pub safe: u32,
        /// Reason of the (last) safe state, a [`SafeReason`](crate::SafeReason) code.
        pub safe_reason: u32,
        /// Active control law, a [`LawKind`](crate::LawKind) code.
        pub law_kind: u32,
        /// Current command mode, a [`CommandMode`] code.
        pub mode: u32,
        /// Applied real-time measures, see [`crate::codes::rt_flags`].
        pub rt_flags: u32,
        /// Every active fault: bit `c` set for [`SafeReason`](crate::SafeReason) code `c`
        /// (`safe_reason` is the first of them, the primary reason).
        pub active_faults: u32,
        /// 1 while the advance is thrust-limited (the ground is too hard for the setpoint, or
        /// the thrust is at a bound): reported, not a fault.
        pub thrust_limited: u32,
    }
}

impl Default for ControllerTelemetry {
    /// All zero except the schema version and `mode` = [`CommandMode::SafeHold`].
    fn default() -> Self {
        Self {
            seq: 0,
            t_valid_ns: 0,
            cycles: 0,
            overruns: 0,
            skipped_cycles: 0,
            wake_latency_ns: 0,
            compute_ns: 0,
            wake_latency_p99_ns: 0,
            wake_latency_max_ns: 0,
            measurement_age_ns: 0,
            rejected_measurements: 0,
            safe_state_entries: 0,
            measurement_seq: 0,
            measurement_t_valid_ns: 0,
            t_s: 0.0,
            x1_m: 0.0,
            x2_mps: 0.0,
            z_hat_m: 0.0,
            truth_z_m: f64::NAN,
            f_u_applied_n: 0.0,
            x1d_m: 0.0,
            x2d_mps: 0.0,
            f_u_n: 0.0,
            f_u_law_n: 0.0,
            u_n: 0.0,
            eta1: 0.0,
            eta2: 0.0,
            eta3: 0.0,
            theta1: 0.0,
            theta2: 0.0,
            theta3: 0.0,
            d_hat: 0.0,
            sigma0_hat: 0.0,
            sigma1_hat: 0.0,
            j2_hat: 0.0,
            kb2: 0.0,
            p_max_n: 0.0,
            v_set_mps: 0.0,
            f_hat_n: f64::NAN,
            v_limit_mps: f64::NAN,
            wake_le_10us_cycles: 0,
            wake_le_20us_cycles: 0,
            wake_le_50us_cycles: 0,
            wake_le_100us_cycles: 0,
            wake_le_200us_cycles: 0,
            wake_le_500us_cycles: 0,
            wake_le_1ms_cycles: 0,
            wake_le_2ms_cycles: 0,
            wake_le_5ms_cycles: 0,
            wake_le_10ms_cycles: 0,
            wake_le_20ms_cycles: 0,
            wake_latency_sum_ns: 0,
            schema_version: SCHEMA_VERSION,
            safe: 0,
            safe_reason: 0,
            law_kind: 0,
            mode: CommandMode::SafeHold.as_u32(),
            rt_flags: 0,
            active_faults: 0,
            thrust_limited: 0,
        }
    }
}

/// Upper bounds of the wake-up latency buckets the controller counts [ns]
/// (`ControllerTelemetry::wake_le_*_cycles`, in this order; `+Inf` is `cycles`).
pub const WAKE_LATENCY_BOUNDS_NS: [u64; 11] = [
    10_000, 20_000, 50_000, 100_000, 200_000, 500_000, 1_000_000, 2_000_000, 5_000_000, 10_000_000,
    20_000_000,
];

impl ControllerTelemetry {
    /// The cumulative wake-latency bucket counts, in [`WAKE_LATENCY_BOUNDS_NS`] order.
    #[must_use]
    pub fn wake_latency_le(&self) -> [u64; 11] {
        [
            self.wake_le_10us_cycles,
            self.wake_le_20us_cycles,
            self.wake_le_50us_cycles,
            self.wake_le_100us_cycles,
            self.wake_le_200us_cycles,
            self.wake_le_500us_cycles,
            self.wake_le_1ms_cycles,
            self.wake_le_2ms_cycles,
            self.wake_le_5ms_cycles,
            self.wake_le_10ms_cycles,
            self.wake_le_20ms_cycles,
        ]
    }

    /// Sets the cumulative wake-latency bucket counts ([`WAKE_LATENCY_BOUNDS_NS`] order).
    pub fn set_wake_latency_le(&mut self, le: &[u64; 11]) {
        [
            self.wake_le_10us_cycles,
            self.wake_le_20us_cycles,
            self.wake_le_50us_cycles,
            self.wake_le_100us_cycles,
            self.wake_le_200us_cycles,
            self.wake_le_500us_cycles,
            self.wake_le_1ms_cycles,
            self.wake_le_2ms_cycles,
            self.wake_le_5ms_cycles,
            self.wake_le_10ms_cycles,
            self.wake_le_20ms_cycles,
        ] = *le;
    }
}

message! {
    /// Liveness signal, published periodically by every process on its role's service.
    pub struct Heartbeat: "shield::Heartbeat" {
        /// Sequence number, incremented by one per heartbeat.
        pub seq: u64,
        /// Monotonic time (ns) at which the heartbeat was sent.
        pub t_valid_ns: u64,
        /// Schema version the writer speaks.
        pub schema_version: u32,
        /// Sender role, a [`Role`](crate::Role) code.
        pub role: u32,
        /// Process id of the sender.
        pub pid: u32,
        /// Lifecycle state of the sender, a [`ProcessState`](crate::ProcessState) code.
        pub state: u32,
    }
}

impl Default for Heartbeat {
    /// All zero except the schema version (role 0 / state 0 are invalid codes).
    fn default() -> Self {
        Self {
            seq: 0,
            t_valid_ns: 0,
            schema_version: SCHEMA_VERSION,
            role: 0,
            pid: 0,
            state: 0,
        }
    }
}

message! {
    /// The keys every process of a stack must agree on, published by the
    /// controller (latest value, re-sent with its heartbeat) before it opens
    /// the plant link. The emulator (or an adapter) and the HMI compare
    /// their own on connect and refuse a controller that differs
    /// ([`LinkParams::check_peer`]).
    pub struct LinkParams: "shield::LinkParams" {
        /// Sequence number, incremented by one per publication.
        pub seq: u64,
        /// Monotonic time (ns) at which the parameters were published.
        pub t_valid_ns: u64,
        /// Control period `cycle.period_s` in whole nanoseconds.
        pub period_ns: u64,
        /// Largest thrust `actuator.p_max_n` [N].
        pub p_max_n: f64,
        /// Largest operator speed `reference.velocity_max_mps` (V_max) [m/s].
        pub velocity_max_mps: f64,
        /// `machine.id`, bytes 0-7 (ASCII, little-endian, zero-padded to 32 bytes:
        /// [`LinkParams::machine_id`]).
        pub machine_id_0: u64,
        /// `machine.id`, bytes 8-15.
        pub machine_id_1: u64,
        /// `machine.id`, bytes 16-23.
        pub machine_id_2: u64,
        /// `machine.id`, bytes 24-31.
        pub machine_id_3: u64,
        /// Schema version the writer speaks.
        pub schema_version: u32,
        /// Process id of the writer.
        pub pid: u32,
    }
}

impl Default for LinkParams {
    /// All zero except the schema version.
    fn default() -> Self {
        Self {
            seq: 0,
            t_valid_ns: 0,
            period_ns: 0,
            p_max_n: 0.0,
            velocity_max_mps: 0.0,
            machine_id_0: 0,
            machine_id_1: 0,
            machine_id_2: 0,
            machine_id_3: 0,
            schema_version: SCHEMA_VERSION,
            pid: 0,
        }
    }
}

/// The longest `machine.id` the link parameters carry [bytes].
pub const MACHINE_ID_BYTES: usize = 32;

impl LinkParams {
    /// This process's parameters (this build's schema, this pid). A machine
    /// id longer than [`MACHINE_ID_BYTES`] is cut there (the configuration
    /// refuses one).
    #[must_use]
    pub fn ours(period_ns: u64, p_max_n: f64, velocity_max_mps: f64, machine_id: &str) -> Self {
        let mut bytes = [0u8; MACHINE_ID_BYTES];
        let n = machine_id.len().min(MACHINE_ID_BYTES);
        bytes[..n].copy_from_slice(&machine_id.as_bytes()[..n]);
        let word = |i: usize| {
            let mut w = [0u8; 8];
            w.copy_from_slice(&bytes[8 * i..8 * i + 8]);
            u64::from_le_bytes(w)
        };
        Self {
            period_ns,
            p_max_n,
            velocity_max_mps,
            machine_id_0: word(0),
            machine_id_1: word(1),
            machine_id_2: word(2),
            machine_id_3: word(3),
            pid: std::process::id(),
            ..Self::default()
        }
    }

    /// `machine.id` as published (lossy for bytes that are not UTF-8).
    #[must_use]
    pub fn machine_id(&self) -> String {
        let mut bytes = Vec::with_capacity(MACHINE_ID_BYTES);
        for w in [
            self.machine_id_0,
            self.machine_id_1,
            self.machine_id_2,
            self.machine_id_3,
        ] {
            bytes.extend_from_slice(&w.to_le_bytes());
        }
        let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
        String::from_utf8_lossy(&bytes[..end]).into_owned()
    }

    /// Compare a peer's parameters (`peer`, published by `peer_role`) with
    /// ours (`self`): every key must be equal, exactly (both sides read the
    /// same decimal text; a difference is a different file).
    pub fn check_peer(
        &self,
        peer: &LinkParams,
        peer_role: &'static str,
    ) -> Result<(), LinkMismatch> {
        let mut differences = Vec::new();
        let mut differ = |key: &'static str, theirs: String, ours: String| {
            differences.push(LinkDifference { key, theirs, ours });
        };
        if peer.schema_version != self.schema_version {
            differ(
                "schema version",
                peer.schema_version.to_string(),
                self.schema_version.to_string(),
            );
        }
        if peer.period_ns != self.period_ns {
            differ(
                "cycle.period_s",
                format!("{} s", peer.period_ns as f64 * 1e-9),
                format!("{} s", self.period_ns as f64 * 1e-9),
            );
        }
        if peer.p_max_n.to_bits() != self.p_max_n.to_bits() {
            differ(
                "actuator.p_max_n",
                format!("{} N", peer.p_max_n),
                format!("{} N", self.p_max_n),
            );
        }
        if peer.velocity_max_mps.to_bits() != self.velocity_max_mps.to_bits() {
            differ(
                "reference.velocity_max_mps",
                format!("{} m/s", peer.velocity_max_mps),
                format!("{} m/s", self.velocity_max_mps),
            );
        }
        let (theirs_id, ours_id) = (peer.machine_id(), self.machine_id());
        if theirs_id != ours_id {
            differ(
                "machine.id",
                format!("{theirs_id:?}"),
                format!("{ours_id:?}"),
            );
        }
        if differences.is_empty() {
            Ok(())
        } else {
            Err(LinkMismatch {
                peer_role,
                peer_pid: peer.pid,
                differences,
            })
        }
    }
}

/// One key on which two processes disagree.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkDifference {
    /// The config key (or "schema version").
    pub key: &'static str,
    /// The peer's value, with its unit.
    pub theirs: String,
    /// Ours, with its unit.
    pub ours: String,
}

/// A peer's [`LinkParams`] differ from ours: the connection is refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkMismatch {
    /// Who published them ("controller").
    pub peer_role: &'static str,
    /// The peer's process id.
    pub peer_pid: u32,
    /// Every key that differs.
    pub differences: Vec<LinkDifference>,
}

impl core::fmt::Display for LinkMismatch {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "refusing the {} (pid {}): its link parameters differ from ours: ",
            self.peer_role, self.peer_pid
        )?;
        for (i, d) in self.differences.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(
                f,
                "{}: {} {}, ours {}",
                d.key, self.peer_role, d.theirs, d.ours
            )?;
        }
        Ok(())
    }
}

impl std::error::Error for LinkMismatch {}

message! {
    /// Operator request (iceoryx2 request-response, client = HMI, server = controller).
    pub struct OperatorRequest: "shield::OperatorRequest" {
        /// Client-chosen id, echoed in the response; unique per client session.
        pub request_id: u64,
        /// Monotonic time (ns) at which the request was issued.
        pub t_valid_ns: u64,
        /// Value for [`OperatorAction::SetVelocity`] (m/s); ignored by other actions.
        pub value_mps: f64,
        /// Requested action, an [`OperatorAction`] code.
        pub action: u32,
        /// Schema version the writer speaks.
        pub schema_version: u32,
    }
}

impl Default for OperatorRequest {
    /// All zero except the schema version and `action` = [`OperatorAction::Hold`] (the
    /// harmless action).
    fn default() -> Self {
        Self {
            request_id: 0,
            t_valid_ns: 0,
            value_mps: 0.0,
            action: OperatorAction::Hold.as_u32(),
            schema_version: SCHEMA_VERSION,
        }
    }
}

message! {
    /// Controller's answer to an [`OperatorRequest`].
    pub struct OperatorResponse: "shield::OperatorResponse" {
        /// `request_id` of the request this answers.
        pub request_id: u64,
        /// Monotonic time (ns) at which the response was produced.
        pub t_valid_ns: u64,
        /// Value now in effect (m/s), e.g. the clamped/accepted velocity setpoint.
        pub applied_value_mps: f64,
        /// 1 when the request was accepted, 0 when rejected.
        pub accepted: u32,
        /// Result, a [`ResponseCode`](crate::ResponseCode) code.
        pub code: u32,
        /// Schema version the writer speaks.
        pub schema_version: u32,
        /// Explicit padding, always 0.
        pub reserved: u32,
    }
}

impl Default for OperatorResponse {
    /// All zero (not accepted, code OK) except the schema version.
    fn default() -> Self {
        Self {
            request_id: 0,
            t_valid_ns: 0,
            applied_value_mps: 0.0,
            accepted: 0,
            code: 0,
            schema_version: SCHEMA_VERSION,
            reserved: 0,
        }
    }
}

message! {
    /// One cycle of the controller as its black box records it: the tick the
    /// runtime saw and what reached the cycle (a measurement or none, the
    /// number of operator requests), so a replay can run the same program
    /// step. Not sent over IPC.
    #[derive(Default)]
    pub struct RecordedTick: "shield::RecordedTick" {
        /// Deadline index since the start of the schedule.
        pub index: u64,
        /// The deadline the cycle ran for (ns, monotonic).
        pub deadline_ns: u64,
        /// When the cycle woke (ns, monotonic).
        pub now_ns: u64,
        /// Time since the previous executed deadline (ns).
        pub elapsed_ns: u64,
        /// Executed cycles including this one (consecutive in a complete recording).
        pub executed: u64,
        /// Records the cycle could not queue before this one (a full recorder queue).
        pub dropped_before: u64,
        /// 1 when the service was stopping (the stopping ramp).
        pub stopping: u32,
        /// 1 when this cycle finished after the next deadline (counted towards the
        /// overrun budget after the step).
        pub overrun: u32,
        /// 1 when a measurement was received this cycle (recorded beside the tick).
        pub measurement: u32,
        /// Operator requests handed to this cycle (recorded beside the tick).
        pub requests: u32,
    }
}

macro_rules! impl_message {
    ($name:ident, $seq:ident) => {
        impl Message for $name {
            const TYPE_NAME: &'static str = $name::TYPE_NAME;
            fn seq(&self) -> u64 {
                self.$seq
            }
            fn t_valid_ns(&self) -> u64 {
                self.t_valid_ns
            }
            fn schema_version(&self) -> u32 {
                self.schema_version
            }
        }
    };
}

impl_message!(PlantMeasurement, seq);
impl_message!(ThrustCommand, seq);
impl_message!(ControllerTelemetry, seq);
impl_message!(Heartbeat, seq);
impl_message!(LinkParams, seq);
impl_message!(OperatorRequest, request_id);
impl_message!(OperatorResponse, request_id);

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::size_of;

    #[test]
    fn sizes_are_stable() {
        // Changing a size is a wire change: bump SCHEMA_VERSION and update these.
        assert_eq!(size_of::<PlantMeasurement>(), 72);
        assert_eq!(size_of::<ThrustCommand>(), 40);
        // Schema 2 added f_hat_n, v_limit_mps, active_faults, thrust_limited; schema 4
        // the used measurement's seq, time of validity, truth z and applied thrust;
        // schema 5 the 11 wake-latency bucket counts and their sum.
        assert_eq!(
            size_of::<ControllerTelemetry>(),
            14 * 8 + 26 * 8 + 12 * 8 + 8 * 4
        );
        assert_eq!(size_of::<Heartbeat>(), 32);
        // Schema 5: LinkParams carries machine.id (32 bytes).
        assert_eq!(size_of::<LinkParams>(), 80);
        assert_eq!(size_of::<OperatorRequest>(), 32);
        assert_eq!(size_of::<OperatorResponse>(), 40);
    }

    #[test]
    fn cdr_round_trips_every_bit_and_refuses_wrong_lengths_and_headers() {
        let m = PlantMeasurement {
            seq: u64::MAX - 3,
            t_valid_ns: 123_456_789,
            x1_m: -0.0,
            x2_mps: f64::from_bits(0x7ff8_dead_beef_0001), // a NaN with a payload
            truth_z_m: f64::INFINITY,
            f_u_applied_n: 1.2569e7,
            status: 5,
            ..PlantMeasurement::default()
        };
        let mut b = Vec::new();
        m.encode_cdr(&mut b);
        assert_eq!(b.len(), PlantMeasurement::CDR_LEN);
        assert_eq!(b.len(), 4 + size_of::<PlantMeasurement>());
        let back = PlantMeasurement::decode_cdr(&b).unwrap();
        assert_eq!(back.seq, m.seq);
        assert_eq!(back.x1_m.to_bits(), m.x1_m.to_bits());
        assert_eq!(back.x2_mps.to_bits(), m.x2_mps.to_bits());
        assert_eq!(back.truth_z_m, m.truth_z_m);
        assert_eq!(back.status, 5);
        // Little endian, fields in declaration order right after the header.
        assert_eq!(&b[4..12], &m.seq.to_le_bytes());
        assert_eq!(&b[12..20], &m.t_valid_ns.to_le_bytes());
        let short = PlantMeasurement::decode_cdr(&b[..b.len() - 1]).unwrap_err();
        assert_eq!((short.expected, short.found), (76, 75));
        let mut be = b.clone();
        be[1] = 0x00; // big-endian CDR
        assert!(PlantMeasurement::decode_cdr(&be).unwrap_err().bad_header);
        let t = ControllerTelemetry {
            f_hat_n: 3.5e6,
            thrust_limited: 1,
            ..ControllerTelemetry::default()
        };
        b.clear();
        t.encode_cdr(&mut b);
        let back = ControllerTelemetry::decode_cdr(&b).unwrap();
        assert_eq!(back.f_hat_n, 3.5e6);
        assert_eq!(back.thrust_limited, 1);
        assert!(back.truth_z_m.is_nan());
    }

    #[test]
    fn the_ros2_schema_lists_every_field_with_its_type_in_order() {
        assert_eq!(
            ThrustCommand::ROS2MSG,
            "uint64 seq\nuint64 t_valid_ns\nuint64 answers_measurement_seq\nfloat64 f_u_n\n\
             uint32 schema_version\nuint32 mode\n"
        );
        let lines = ControllerTelemetry::ROS2MSG.lines().count();
        assert_eq!(lines, ControllerTelemetry::FIELDS.len());
        let mut names = Vec::new();
        ControllerTelemetry::default().for_each_field(|n, _| names.push(n));
        assert_eq!(names, ControllerTelemetry::FIELDS);
        assert_eq!(size_of::<RecordedTick>() + 4, RecordedTick::CDR_LEN);
        assert_eq!(ThrustCommand::ROS2_NAME, "shield/msg/ThrustCommand");
    }

    #[test]
    fn type_names_match_iceoryx2() {
        // The derive registers the literal from #[type_name]; it must be what TYPE_NAME says.
        unsafe {
            assert_eq!(
                <PlantMeasurement as ZeroCopySend>::type_name(),
                PlantMeasurement::TYPE_NAME
            );
            assert_eq!(
                <ThrustCommand as ZeroCopySend>::type_name(),
                ThrustCommand::TYPE_NAME
            );
            assert_eq!(
                <ControllerTelemetry as ZeroCopySend>::type_name(),
                ControllerTelemetry::TYPE_NAME
            );
            assert_eq!(
                <Heartbeat as ZeroCopySend>::type_name(),
                Heartbeat::TYPE_NAME
            );
            assert_eq!(
                <LinkParams as ZeroCopySend>::type_name(),
                LinkParams::TYPE_NAME
            );
            assert_eq!(
                <OperatorRequest as ZeroCopySend>::type_name(),
                OperatorRequest::TYPE_NAME
            );
            assert_eq!(
                <OperatorResponse as ZeroCopySend>::type_name(),
                OperatorResponse::TYPE_NAME
            );
        }
    }

    #[test]
    fn defaults_carry_schema_version() {
        assert_eq!(PlantMeasurement::default().schema_version(), SCHEMA_VERSION);
        assert!(PlantMeasurement::default().truth_z_m.is_nan());
        assert_eq!(ThrustCommand::default().schema_version, SCHEMA_VERSION);
        assert_eq!(
            CommandMode::try_from(ThrustCommand::default().mode),
            Ok(CommandMode::SafeHold)
        );
        assert_eq!(
            ControllerTelemetry::default().schema_version,
            SCHEMA_VERSION
        );
        assert_eq!(Heartbeat::default().schema_version, SCHEMA_VERSION);
        assert_eq!(OperatorRequest::default().schema_version, SCHEMA_VERSION);
        assert_eq!(OperatorResponse::default().schema_version, SCHEMA_VERSION);
        assert_eq!(OperatorRequest::default().seq(), 0);
        assert_eq!(LinkParams::default().schema_version, SCHEMA_VERSION);
    }

    #[test]
    fn link_params_agree_or_name_both_values() {
        let ours = LinkParams::ours(1_000_000, 1.28e7, 0.005, "shield-1");
        let mut peer = LinkParams {
            pid: 4242,
            seq: 9,
            t_valid_ns: 123,
            ..ours
        };
        // seq, time and pid are not parameters.
        assert_eq!(ours.check_peer(&peer, "controller"), Ok(()));
        peer.period_ns = 2_000_000;
        let e = ours.check_peer(&peer, "controller").unwrap_err();
        assert_eq!(
            e.to_string(),
            "refusing the controller (pid 4242): its link parameters differ from ours: \
             cycle.period_s: controller 0.002 s, ours 0.001 s"
        );
        peer.p_max_n = 1.2e7;
        peer.velocity_max_mps = 0.004;
        peer.schema_version = SCHEMA_VERSION + 1;
        let other = LinkParams::ours(1, 1.0, 1.0, "TBM-S1229-west-drive-0123456789ab");
        assert_eq!(other.machine_id(), "TBM-S1229-west-drive-0123456789a");
        peer.machine_id_1 = other.machine_id_1;
        let e = ours.check_peer(&peer, "controller").unwrap_err();
        let keys: Vec<_> = e.differences.iter().map(|d| d.key).collect();
        assert_eq!(
            keys,
            [
                "schema version",
                "cycle.period_s",
                "actuator.p_max_n",
                "reference.velocity_max_mps",
                "machine.id"
            ]
        );
        let line = e.to_string();
        assert!(!line.contains('\n'), "{line}");
        assert!(
            line.contains("actuator.p_max_n: controller 12000000 N, ours 12800000 N")
                && line
                    .contains("reference.velocity_max_mps: controller 0.004 m/s, ours 0.005 m/s")
                && line.contains("machine.id: controller \"shield-19-west-d\", ours \"shield-1\""),
            "{line}"
        );
    }
}
