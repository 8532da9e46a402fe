//! The black box's record format: every executed cycle's inputs and
//! outputs, the configuration and the software version, to MCAP files
//! (`shield-recording` does the files: chunks, rotation, disk budget), and
//! the reader that gives them back. The service's recorder writes it; the
//! workbench replays, what-ifs and exports what the reader gives.
//! docs/RECORDING.md describes the channels.
//!
//! Every message of one cycle carries that cycle's log time (its deadline
//! on the wall clock), and they are written in the order tick,
//! measurement, requests, command, responses, telemetry; a snapshot of the
//! program after a cycle follows that cycle's messages. Each file starts
//! with the run's metadata and a snapshot, so it can be replayed alone.

pub mod export;
pub mod frame;
pub mod reader;
pub mod writer;

use shield_protocol::{
    ControllerTelemetry, OperatorRequest, OperatorResponse, PlantMeasurement, RecordedTick,
    ThrustCommand,
};
use shield_recording::ChannelSpec;

/// The software that writes a recording: package version and commit.
pub const SOFTWARE_VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (",
    env!("SHIELD_BUILD_COMMIT"),
    ")"
);

/// Version of the recording's layout (channels, metadata, snapshot
/// encoding). A reader refuses another. 2: the interlock's snapshot holds
/// the operator hold's standstill thrust and trim band.
pub const RECORDING_FORMAT: u32 = 2;

/// Metadata record written at the start of every file.
pub const META_RUN: &str = "shield.recording";
/// Metadata record written at the end of a recording that was finished.
pub const META_END: &str = "shield.recording.end";

/// The channels, in the order of [`Channel`].
pub const TOPICS: [&str; 7] = [
    "/cycle/tick",
    "/plant/measurement",
    "/operator/request",
    "/controller/command",
    "/operator/response",
    "/controller/telemetry",
    "/controller/snapshot",
];

/// A channel of the recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
pub enum Channel {
    /// [`RecordedTick`], every cycle.
    Tick = 0,
    /// [`PlantMeasurement`] as received, in the cycles that received one.
    Measurement = 1,
    /// [`OperatorRequest`], each request a cycle took.
    Request = 2,
    /// [`ThrustCommand`], every cycle.
    Command = 3,
    /// [`OperatorResponse`], one per request.
    Response = 4,
    /// [`ControllerTelemetry`], every cycle: the cycle record with the
    /// law's state and faults, as the HMI saw it.
    Telemetry = 5,
    /// The program's state (postcard), at the start of each file and every
    /// `recording.snapshot_every_s`.
    Snapshot = 6,
}

impl Channel {
    /// The channel of a topic.
    pub fn of_topic(topic: &str) -> Option<Channel> {
        use Channel::*;
        [
            Tick,
            Measurement,
            Request,
            Command,
            Response,
            Telemetry,
            Snapshot,
        ]
        .into_iter()
        .find(|c| TOPICS[*c as usize] == topic)
    }
}

fn cdr_channel(topic: &str, ros2_name: &str, schema: &str) -> ChannelSpec {
    ChannelSpec {
        topic: topic.to_string(),
        schema_name: ros2_name.to_string(),
        schema_encoding: "ros2msg".to_string(),
        schema: schema.as_bytes().to_vec(),
        message_encoding: "cdr".to_string(),
    }
}

/// The channel specifications, indexed by [`Channel`].
pub fn channels() -> Vec<ChannelSpec> {
    vec![
        cdr_channel(TOPICS[0], RecordedTick::ROS2_NAME, RecordedTick::ROS2MSG),
        cdr_channel(
            TOPICS[1],
            PlantMeasurement::ROS2_NAME,
            PlantMeasurement::ROS2MSG,
        ),
        cdr_channel(
            TOPICS[2],
            OperatorRequest::ROS2_NAME,
            OperatorRequest::ROS2MSG,
        ),
        cdr_channel(TOPICS[3], ThrustCommand::ROS2_NAME, ThrustCommand::ROS2MSG),
        cdr_channel(
            TOPICS[4],
            OperatorResponse::ROS2_NAME,
            OperatorResponse::ROS2MSG,
        ),
        cdr_channel(
            TOPICS[5],
            ControllerTelemetry::ROS2_NAME,
            ControllerTelemetry::ROS2MSG,
        ),
        ChannelSpec {
            topic: TOPICS[6].to_string(),
            schema_name: String::new(),
            schema_encoding: String::new(),
            schema: Vec::new(),
            message_encoding: "postcard".to_string(),
        },
    ]
}
