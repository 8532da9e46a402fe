//! MQTT fleet telemetry: the controller's telemetry as Sparkplug B (`spBv1.0/<group>/
//! NBIRTH|NDATA|NDEATH/<edge node>`) to a site or fleet broker, through an on-disk
//! store-and-forward queue.
//!
//! Pure parts (no broker, no clock): [`spool`] (the queue), [`payload`] (the protobuf
//! messages and the metric set), [`events`] (edge detection). The I/O: [`publisher`] (its
//! own thread and tokio runtime: a broker that is away or refuses us never touches the
//! iceoryx2 thread or the web server).
//!
//! The host side, `hmi-bridge fleet`: [`fleet`] (pure: the state of every edge node of a
//! group, fed decoded messages) and [`fleet_server`] (the subscriber and its web page).

pub mod events;
pub mod fleet;
pub mod fleet_server;
pub mod payload;
pub mod publisher;
pub mod spool;

pub use crate::mqtt_stats::{ConnState, Stats};

/// Milliseconds since the Unix epoch (Sparkplug timestamps).
#[must_use]
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}
