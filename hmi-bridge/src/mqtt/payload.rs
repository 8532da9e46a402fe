//! The Sparkplug B payload: the `Payload` message of the Eclipse Tahu `sparkplug_b.proto`
//! (proto2) written out as prost messages with the official field numbers (no protoc, no
//! build script), and the metric set of this machine: names, datatypes, units.
//!
//! Only what an edge node of this product sends is modelled (scalar metrics with
//! properties); data sets, templates and extensions are left out, which protobuf decoders
//! of the full schema read without complaint (absent optional fields).

use prost::Message as _;
use shield_protocol::ControllerTelemetry;

/// Sparkplug B datatype codes (`DataType` enum of sparkplug_b.proto).
pub mod datatype {
    /// Unsigned 32-bit integer.
    pub const UINT32: u32 = 7;
    /// Unsigned 64-bit integer.
    pub const UINT64: u32 = 8;
    /// 64-bit float.
    pub const DOUBLE: u32 = 10;
    /// Boolean.
    pub const BOOLEAN: u32 = 11;
    /// UTF-8 string.
    pub const STRING: u32 = 12;
}

/// `Payload` (fields 1-5).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Payload {
    /// Time of the message [ms since the Unix epoch].
    #[prost(uint64, optional, tag = "1")]
    pub timestamp: Option<u64>,
    /// The metrics.
    #[prost(message, repeated, tag = "2")]
    pub metrics: Vec<Metric>,
    /// Sparkplug sequence 0-255 (absent in NDEATH).
    #[prost(uint64, optional, tag = "3")]
    pub seq: Option<u64>,
    /// Unused.
    #[prost(string, optional, tag = "4")]
    pub uuid: Option<String>,
    /// Unused.
    #[prost(bytes = "vec", optional, tag = "5")]
    pub body: Option<Vec<u8>>,
}

/// `Payload.Metric`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Metric {
    /// Metric name.
    #[prost(string, optional, tag = "1")]
    pub name: Option<String>,
    /// Alias (not used: names are sent every time).
    #[prost(uint64, optional, tag = "2")]
    pub alias: Option<u64>,
    /// Time of the value [ms since the Unix epoch].
    #[prost(uint64, optional, tag = "3")]
    pub timestamp: Option<u64>,
    /// [`datatype`] code.
    #[prost(uint32, optional, tag = "4")]
    pub datatype: Option<u32>,
    /// Sent later than it was taken (store and forward).
    #[prost(bool, optional, tag = "5")]
    pub is_historical: Option<bool>,
    /// Not to be stored by the host.
    #[prost(bool, optional, tag = "6")]
    pub is_transient: Option<bool>,
    /// No value.
    #[prost(bool, optional, tag = "7")]
    pub is_null: Option<bool>,
    /// Properties (`engUnit`).
    #[prost(message, optional, tag = "9")]
    pub properties: Option<PropertySet>,
    /// The value.
    #[prost(oneof = "Value", tags = "10, 11, 12, 13, 14, 15")]
    pub value: Option<Value>,
}

/// The value oneof of `Payload.Metric`.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum Value {
    /// Int8..UInt32.
    #[prost(uint32, tag = "10")]
    IntValue(u32),
    /// Int64, UInt64, DateTime.
    #[prost(uint64, tag = "11")]
    LongValue(u64),
    /// Float.
    #[prost(float, tag = "12")]
    FloatValue(f32),
    /// Double.
    #[prost(double, tag = "13")]
    DoubleValue(f64),
    /// Boolean.
    #[prost(bool, tag = "14")]
    BooleanValue(bool),
    /// String, Text.
    #[prost(string, tag = "15")]
    StringValue(String),
}

/// `Payload.PropertySet`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct PropertySet {
    /// Keys.
    #[prost(string, repeated, tag = "1")]
    pub keys: Vec<String>,
    /// Values, one per key.
    #[prost(message, repeated, tag = "2")]
    pub values: Vec<PropertyValue>,
}

/// `Payload.PropertyValue` (scalar values only).
#[derive(Clone, PartialEq, prost::Message)]
pub struct PropertyValue {
    /// [`datatype`] code.
    #[prost(uint32, optional, tag = "1")]
    pub r#type: Option<u32>,
    /// No value.
    #[prost(bool, optional, tag = "2")]
    pub is_null: Option<bool>,
    /// The value.
    #[prost(oneof = "PropValue", tags = "3, 4, 5, 6, 7, 8")]
    pub value: Option<PropValue>,
}

/// The value oneof of `Payload.PropertyValue`.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum PropValue {
    /// Int8..UInt32.
    #[prost(uint32, tag = "3")]
    IntValue(u32),
    /// Int64, UInt64.
    #[prost(uint64, tag = "4")]
    LongValue(u64),
    /// Float.
    #[prost(float, tag = "5")]
    FloatValue(f32),
    /// Double.
    #[prost(double, tag = "6")]
    DoubleValue(f64),
    /// Boolean.
    #[prost(bool, tag = "7")]
    BooleanValue(bool),
    /// String.
    #[prost(string, tag = "8")]
    StringValue(String),
}

/// Name of the product-level message sequence metric (UInt64, never wraps).
pub const MESSAGE_SEQ: &str = "Fleet/message_seq";
/// Name of the event metric (String: what happened; "" in summaries).
pub const EVENT: &str = "Fleet/event";
/// Name of the birth-death sequence metric.
pub const BDSEQ: &str = "bdSeq";

/// One metric of the machine: name, datatype, engineering unit ("" for none).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MetricDef {
    /// Sparkplug metric name.
    pub name: &'static str,
    /// [`datatype`] code.
    pub datatype: u32,
    /// `engUnit` property ("" = none).
    pub unit: &'static str,
    /// Meaning.
    pub help: &'static str,
}

const fn def(
    name: &'static str,
    datatype: u32,
    unit: &'static str,
    help: &'static str,
) -> MetricDef {
    MetricDef {
        name,
        datatype,
        unit,
        help,
    }
}

/// Every metric of NBIRTH and NDATA, in message order (README lists the same table).
pub const METRICS: [MetricDef; 28] = [
    def(
        MESSAGE_SEQ,
        datatype::UINT64,
        "",
        "product message sequence (1, 2, 3, ... never wraps)",
    ),
    def(
        EVENT,
        datatype::STRING,
        "",
        "event of an event message (\"\" in a summary)",
    ),
    def(
        "Controller/connected",
        datatype::BOOLEAN,
        "",
        "telemetry arrived within 0.5 s",
    ),
    def(
        "Controller/t_valid_ns",
        datatype::UINT64,
        "ns",
        "CLOCK_MONOTONIC time of the sample at the controller",
    ),
    def(
        "Thrust/actual",
        datatype::DOUBLE,
        "N",
        "thrust F_u commanded after interlocks",
    ),
    def(
        "Thrust/demand",
        datatype::DOUBLE,
        "N",
        "control law output before interlocks",
    ),
    def(
        "Thrust/p_max",
        datatype::DOUBLE,
        "N",
        "largest admissible thrust P_max",
    ),
    def(
        "Thrust/limited",
        datatype::BOOLEAN,
        "",
        "advancing thrust-limited",
    ),
    def(
        "Motion/displacement",
        datatype::DOUBLE,
        "m",
        "measured position x1",
    ),
    def(
        "Motion/displacement_reference",
        datatype::DOUBLE,
        "m",
        "reference position x1d",
    ),
    def(
        "Motion/velocity",
        datatype::DOUBLE,
        "m/s",
        "measured velocity x2",
    ),
    def(
        "Motion/velocity_reference",
        datatype::DOUBLE,
        "m/s",
        "reference velocity x2d",
    ),
    def(
        "Motion/velocity_setpoint",
        datatype::DOUBLE,
        "m/s",
        "operator velocity setpoint",
    ),
    def("Motion/tracking_error", datatype::DOUBLE, "m", "x1 - x1d"),
    def(
        "Control/barrier_ratio",
        datatype::DOUBLE,
        "",
        "|eta2| / kb2 (1 = constraint reached)",
    ),
    def(
        "Control/load_estimate",
        datatype::DOUBLE,
        "N",
        "earth-pressure load estimate (NaN: unknown)",
    ),
    def("Control/mode", datatype::STRING, "", "command mode"),
    def("Safety/safe", datatype::BOOLEAN, "", "in a safe state"),
    def(
        "Safety/reason",
        datatype::STRING,
        "",
        "reason of the (last) safe state",
    ),
    def(
        "Safety/active_faults",
        datatype::STRING,
        "",
        "active faults, primary first, comma-separated",
    ),
    def(
        "Safety/active_faults_mask",
        datatype::UINT32,
        "",
        "active faults, bit c for reason code c",
    ),
    def(
        "Safety/entries",
        datatype::UINT64,
        "",
        "safe-state entries since controller start",
    ),
    def(
        "Cycle/count",
        datatype::UINT64,
        "",
        "controller cycles since start",
    ),
    def(
        "Cycle/overruns",
        datatype::UINT64,
        "",
        "cycles that overran their deadline",
    ),
    def(
        "Cycle/skipped",
        datatype::UINT64,
        "",
        "periods skipped (missed wake-ups)",
    ),
    def(
        "Cycle/wake_latency_p99",
        datatype::DOUBLE,
        "s",
        "running p99 of the wake-up latency",
    ),
    def(
        "Cycle/wake_latency_max",
        datatype::DOUBLE,
        "s",
        "largest wake-up latency since start",
    ),
    def(
        BDSEQ,
        datatype::UINT64,
        "",
        "birth-death sequence of this connection (NBIRTH, NDEATH)",
    ),
];

/// Every active fault, the primary reason first (the web's and OPC UA's list).
fn fault_names(t: &ControllerTelemetry) -> String {
    crate::readout::active_fault_names(t).join(",")
}

/// The name of a safe-reason code ("unknown (n)" for a code this build does not know).
#[must_use]
pub fn reason_name(code: u32) -> String {
    crate::readout::safe_reason_name(code).into_owned()
}

/// The name of a command-mode code.
#[must_use]
pub fn mode_name(code: u32) -> String {
    crate::readout::mode_name(code).into_owned()
}

/// The value of metric `name` from a telemetry sample (None: not a telemetry metric).
fn value_of(name: &str, t: &ControllerTelemetry, connected: bool) -> Option<Value> {
    use Value::{
        BooleanValue as B, DoubleValue as D, IntValue as I, LongValue as L, StringValue as S,
    };
    Some(match name {
        "Controller/connected" => B(connected),
        "Controller/t_valid_ns" => L(t.t_valid_ns),
        "Thrust/actual" => D(t.f_u_n),
        "Thrust/demand" => D(t.f_u_law_n),
        "Thrust/p_max" => D(t.p_max_n),
        "Thrust/limited" => B(t.thrust_limited != 0),
        "Motion/displacement" => D(t.x1_m),
        "Motion/displacement_reference" => D(t.x1d_m),
        "Motion/velocity" => D(t.x2_mps),
        "Motion/velocity_reference" => D(t.x2d_mps),
        "Motion/velocity_setpoint" => D(t.v_set_mps),
        "Motion/tracking_error" => D(t.x1_m - t.x1d_m),
        "Control/barrier_ratio" => D(crate::readout::barrier_ratio(t)),
        "Control/load_estimate" => D(t.f_hat_n),
        "Control/mode" => S(mode_name(t.mode)),
        "Safety/safe" => B(t.safe != 0),
        "Safety/reason" => S(reason_name(t.safe_reason)),
        "Safety/active_faults" => S(fault_names(t)),
        "Safety/active_faults_mask" => I(t.active_faults),
        "Safety/entries" => L(t.safe_state_entries),
        "Cycle/count" => L(t.cycles),
        "Cycle/overruns" => L(t.overruns),
        "Cycle/skipped" => L(t.skipped_cycles),
        "Cycle/wake_latency_p99" => D(t.wake_latency_p99_ns as f64 * 1e-9),
        "Cycle/wake_latency_max" => D(t.wake_latency_max_ns as f64 * 1e-9),
        _ => return None,
    })
}

fn metric(d: &MetricDef, ts: u64, value: Option<Value>, with_unit: bool) -> Metric {
    let properties = (with_unit && !d.unit.is_empty()).then(|| PropertySet {
        keys: vec!["engUnit".into()],
        values: vec![PropertyValue {
            r#type: Some(datatype::STRING),
            is_null: None,
            value: Some(PropValue::StringValue(d.unit.into())),
        }],
    });
    Metric {
        name: Some(d.name.into()),
        timestamp: Some(ts),
        datatype: Some(d.datatype),
        is_null: value.is_none().then_some(true),
        properties,
        value,
        ..Default::default()
    }
}

/// What a data message reports: the newest sample (None before the first) and whether it
/// is fresh.
#[derive(Debug, Clone, Copy)]
pub struct Sample<'a> {
    /// Newest telemetry.
    pub tel: Option<&'a ControllerTelemetry>,
    /// Telemetry arrived within the staleness limit.
    pub connected: bool,
}

fn metrics_of(
    s: Sample<'_>,
    ts: u64,
    message_seq: u64,
    event: &str,
    bdseq: Option<u64>,
    birth: bool,
) -> Vec<Metric> {
    METRICS
        .iter()
        .filter_map(|d| {
            let v = match d.name {
                MESSAGE_SEQ => Some(Value::LongValue(message_seq)),
                EVENT => Some(Value::StringValue(event.into())),
                BDSEQ => Some(Value::LongValue(bdseq?)),
                "Controller/connected" => Some(Value::BooleanValue(s.connected)),
                n => s.tel.and_then(|t| value_of(n, t, s.connected)),
            };
            Some(metric(d, ts, v, birth))
        })
        .collect()
}

/// An NDATA payload (summary when `event` is empty), without `seq` (set when sent).
#[must_use]
pub fn data(s: Sample<'_>, ts: u64, message_seq: u64, event: &str) -> Payload {
    Payload {
        timestamp: Some(ts),
        metrics: metrics_of(s, ts, message_seq, event, None, false),
        ..Default::default()
    }
}

/// The NBIRTH payload: every metric with its datatype and `engUnit`, `bdSeq`, Sparkplug
/// `seq` 0, and `Fleet/message_seq` = the newest message generated so far (what follows
/// in this session, historical first, continues from the host's last one up to it).
#[must_use]
pub fn birth(s: Sample<'_>, ts: u64, newest_message_seq: u64, bdseq: u64) -> Payload {
    Payload {
        timestamp: Some(ts),
        metrics: metrics_of(s, ts, newest_message_seq, "", Some(bdseq), true),
        seq: Some(0),
        ..Default::default()
    }
}

/// The NDEATH payload (the MQTT last will): `bdSeq` only, no `seq`.
#[must_use]
pub fn death(ts: u64, bdseq: u64) -> Payload {
    Payload {
        timestamp: Some(ts),
        metrics: vec![Metric {
            name: Some(BDSEQ.into()),
            timestamp: Some(ts),
            datatype: Some(datatype::UINT64),
            value: Some(Value::LongValue(bdseq)),
            ..Default::default()
        }],
        ..Default::default()
    }
}

/// A spooled NDATA payload as sent: Sparkplug `seq` set, every metric marked historical
/// when it is sent later than live (generated before this session).
#[must_use]
pub fn for_sending(stored: &[u8], seq: u8, historical: bool) -> Option<Vec<u8>> {
    let mut p = Payload::decode(stored).ok()?;
    p.seq = Some(u64::from(seq));
    if historical {
        for m in &mut p.metrics {
            m.is_historical = Some(true);
        }
    }
    Some(p.encode_to_vec())
}

/// Reads a metric by name.
#[must_use]
pub fn find<'a>(p: &'a Payload, name: &str) -> Option<&'a Metric> {
    p.metrics.iter().find(|m| m.name.as_deref() == Some(name))
}

/// The topic of a message type: `spBv1.0/<group>/<type>/<edge node>`.
#[must_use]
pub fn topic(group: &str, kind: &str, edge_node: &str) -> String {
    format!("spBv1.0/{group}/{kind}/{edge_node}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use shield_protocol::{CommandMode, SafeReason};

    fn tel() -> ControllerTelemetry {
        ControllerTelemetry {
            t_valid_ns: 123_456_789,
            f_u_n: 1.2e7,
            f_u_law_n: 1.25e7,
            p_max_n: 2e7,
            x1_m: 3.5,
            x1d_m: 3.6,
            x2_mps: 0.002,
            eta2: 0.005,
            kb2: 0.01,
            safe: 1,
            safe_reason: SafeReason::OperatorHold.as_u32(),
            active_faults: 1 << SafeReason::OperatorHold.as_u32(),
            wake_latency_p99_ns: 45_000,
            cycles: 77,
            f_hat_n: 5e6,
            v_limit_mps: 0.004,
            mode: CommandMode::SafeHold.as_u32(),
            ..Default::default()
        }
    }

    #[test]
    fn names_are_unique_and_values_cover_every_metric() {
        let mut names: Vec<_> = METRICS.iter().map(|d| d.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), METRICS.len());
        let t = tel();
        for d in &METRICS {
            if ![MESSAGE_SEQ, EVENT, BDSEQ].contains(&d.name) {
                assert!(value_of(d.name, &t, true).is_some(), "{}", d.name);
            }
        }
    }

    #[test]
    fn birth_round_trips_with_units_and_bdseq() {
        let t = tel();
        let p = birth(
            Sample {
                tel: Some(&t),
                connected: true,
            },
            1_700_000_000_000,
            41,
            7,
        );
        let bytes = p.encode_to_vec();
        let q = Payload::decode(bytes.as_slice()).unwrap();
        assert_eq!(p, q);
        assert_eq!(q.seq, Some(0));
        assert_eq!(q.metrics.len(), METRICS.len());
        let thrust = find(&q, "Thrust/actual").unwrap();
        assert_eq!(thrust.datatype, Some(datatype::DOUBLE));
        assert_eq!(thrust.value, Some(Value::DoubleValue(1.2e7)));
        let props = thrust.properties.as_ref().unwrap();
        assert_eq!(props.keys, vec!["engUnit"]);
        assert_eq!(
            props.values[0].value,
            Some(PropValue::StringValue("N".into()))
        );
        assert_eq!(find(&q, BDSEQ).unwrap().value, Some(Value::LongValue(7)));
        assert_eq!(
            find(&q, MESSAGE_SEQ).unwrap().value,
            Some(Value::LongValue(41))
        );
        assert_eq!(
            find(&q, "Safety/active_faults").unwrap().value,
            Some(Value::StringValue("operator hold".into()))
        );
        assert_eq!(
            find(&q, "Control/barrier_ratio").unwrap().value,
            Some(Value::DoubleValue(0.5))
        );
        // No unit, no property set.
        assert!(find(&q, "Safety/safe").unwrap().properties.is_none());
    }

    #[test]
    fn data_has_no_properties_and_sending_sets_seq_and_historical() {
        let t = tel();
        let p = data(
            Sample {
                tel: Some(&t),
                connected: true,
            },
            5,
            9,
            "safe_state_entry",
        );
        assert!(p.seq.is_none());
        assert!(p.metrics.iter().all(|m| m.properties.is_none()));
        assert!(find(&p, BDSEQ).is_none());
        let stored = p.encode_to_vec();
        let live = Payload::decode(for_sending(&stored, 3, false).unwrap().as_slice()).unwrap();
        assert_eq!(live.seq, Some(3));
        assert!(live.metrics.iter().all(|m| m.is_historical.is_none()));
        let old = Payload::decode(for_sending(&stored, 200, true).unwrap().as_slice()).unwrap();
        assert_eq!(old.seq, Some(200));
        assert!(old.metrics.iter().all(|m| m.is_historical == Some(true)));
        assert_eq!(
            find(&old, EVENT).unwrap().value,
            Some(Value::StringValue("safe_state_entry".into()))
        );
        assert!(for_sending(&[0xFF, 0xFF], 0, false).is_none());
    }

    #[test]
    fn without_telemetry_the_values_are_null() {
        let p = data(
            Sample {
                tel: None,
                connected: false,
            },
            5,
            1,
            "",
        );
        assert_eq!(
            find(&p, "Controller/connected").unwrap().value,
            Some(Value::BooleanValue(false))
        );
        let m = find(&p, "Thrust/actual").unwrap();
        assert_eq!(m.is_null, Some(true));
        assert!(m.value.is_none());
    }

    #[test]
    fn death_is_bdseq_only_without_seq() {
        let d = Payload::decode(death(9, 12).encode_to_vec().as_slice()).unwrap();
        assert!(d.seq.is_none());
        assert_eq!(d.metrics.len(), 1);
        assert_eq!(d.metrics[0].value, Some(Value::LongValue(12)));
    }

    /// The wire bytes of a small message, against a hand encoding of the official schema.
    #[test]
    fn wire_format_matches_the_field_numbers() {
        let p = Payload {
            timestamp: Some(1),
            seq: Some(2),
            metrics: vec![Metric {
                name: Some("a".into()),
                datatype: Some(datatype::BOOLEAN),
                value: Some(Value::BooleanValue(true)),
                ..Default::default()
            }],
            ..Default::default()
        };
        // 08 01 (timestamp), 12 len (metric: 0a 01 'a', 20 0b datatype, 70 01 boolean), 18 02 (seq)
        assert_eq!(
            p.encode_to_vec(),
            vec![0x08, 1, 0x12, 7, 0x0a, 1, b'a', 0x20, 11, 0x70, 1, 0x18, 2]
        );
    }
}
