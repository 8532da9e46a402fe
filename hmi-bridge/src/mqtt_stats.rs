//! The MQTT publisher's connection state and counters: written by the publisher's
//! thread, read by `/metrics` through the shared snapshot (which holds them, so
//! they sit below both).

use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Connection states of the publisher, the `state` label of `shield_mqtt_connection`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConnState {
    /// Trying to connect.
    Connecting,
    /// Connected: birth sent.
    Connected,
    /// The broker answered and refused us (bad user or password, not authorised, ...).
    Refused,
    /// TLS failed (certificate, handshake).
    Tls,
    /// No broker reachable (connection refused, timeout, lost).
    Unreachable,
}

impl ConnState {
    /// Every state, in label order.
    pub const ALL: [ConnState; 5] = [
        ConnState::Connecting,
        ConnState::Connected,
        ConnState::Refused,
        ConnState::Tls,
        ConnState::Unreachable,
    ];

    /// Label value.
    #[must_use]
    pub const fn label(self) -> &'static str {
        match self {
            ConnState::Connecting => "connecting",
            ConnState::Connected => "connected",
            ConnState::Refused => "refused",
            ConnState::Tls => "tls_error",
            ConnState::Unreachable => "unreachable",
        }
    }
}

/// Counters of the publisher, read by `/metrics`.
#[derive(Debug)]
pub struct Stats {
    /// Messages acknowledged by the broker (PUBACK).
    pub published: AtomicU64,
    /// Messages dropped past the spool bound.
    pub dropped: AtomicU64,
    /// Messages in the spool, not yet acknowledged.
    pub queued: AtomicU64,
    /// Connection attempts that failed.
    pub connect_failures: AtomicU64,
    /// Births sent (one per connection).
    pub births: AtomicU64,
    /// Current state.
    pub state: Mutex<ConnState>,
}

impl Default for Stats {
    fn default() -> Self {
        Self {
            published: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            queued: AtomicU64::new(0),
            connect_failures: AtomicU64::new(0),
            births: AtomicU64::new(0),
            state: Mutex::new(ConnState::Connecting),
        }
    }
}

impl Stats {
    /// The current state.
    #[must_use]
    pub fn state(&self) -> ConnState {
        *self
            .state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Sets the state.
    pub fn set_state(&self, s: ConnState) {
        *self
            .state
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = s;
    }

    /// Appends the `shield_mqtt_*` families (Prometheus text format, HELP and TYPE as the
    /// other families of `/metrics`).
    pub fn metrics_text(&self, o: &mut String) {
        let state = self.state();
        let mut family = |name: &str, kind: &str, help: &str, v: u64| {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {v}");
        };
        family(
            "shield_mqtt_connected",
            "gauge",
            "1 while the MQTT publisher is connected to its broker (birth sent), else 0.",
            u64::from(state == ConnState::Connected),
        );
        family(
            "shield_mqtt_queued_messages",
            "gauge",
            "MQTT messages in the store-and-forward spool, not yet acknowledged by the broker.",
            self.queued.load(Ordering::Relaxed),
        );
        family(
            "shield_mqtt_published_total",
            "counter",
            "MQTT data messages acknowledged by the broker (QoS 1 PUBACK).",
            self.published.load(Ordering::Relaxed),
        );
        family(
            "shield_mqtt_dropped_total",
            "counter",
            "MQTT messages dropped, oldest first, because the spool was full (mqtt.spool_max_messages).",
            self.dropped.load(Ordering::Relaxed),
        );
        family(
            "shield_mqtt_connect_failures_total",
            "counter",
            "MQTT connection attempts that failed (refused, TLS, unreachable) or connections lost.",
            self.connect_failures.load(Ordering::Relaxed),
        );
        family(
            "shield_mqtt_births_total",
            "counter",
            "Sparkplug NBIRTH messages sent (one per connection).",
            self.births.load(Ordering::Relaxed),
        );
        let _ = writeln!(
            o,
            "# HELP shield_mqtt_connection MQTT publisher connection state: 1 for the current one, 0 for the others.\n# TYPE shield_mqtt_connection gauge"
        );
        for s in ConnState::ALL {
            let _ = writeln!(
                o,
                "shield_mqtt_connection{{state=\"{}\"}} {}",
                s.label(),
                u32::from(s == state)
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_families() {
        let s = Stats::default();
        s.dropped.store(7, Ordering::Relaxed);
        s.set_state(ConnState::Refused);
        let mut o = String::new();
        s.metrics_text(&mut o);
        assert!(
            o.contains("# TYPE shield_mqtt_dropped_total counter\nshield_mqtt_dropped_total 7\n")
        );
        assert!(o.contains("shield_mqtt_connected 0\n"));
        assert!(o.contains("shield_mqtt_connection{state=\"refused\"} 1\n"));
        assert!(o.contains("shield_mqtt_connection{state=\"connected\"} 0\n"));
    }
}
