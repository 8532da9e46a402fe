//! Edge detection on the telemetry stream: the events that leave at once as NDATA
//! (safe-state entry and exit with the reason, a fault appearing or clearing,
//! thrust-limited start and end, the controller connecting and going silent). Pure: fed
//! with successive samples.

use shield_protocol::{ControllerTelemetry, SafeReason};

use super::payload::reason_name;

/// What is compared between samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
struct Observed {
    connected: bool,
    safe: bool,
    reason: u32,
    faults: u32,
    thrust_limited: bool,
}

/// The detector: the previous observation.
#[derive(Debug, Default)]
pub struct Detector {
    last: Option<Observed>,
}

impl Detector {
    /// A detector that has seen nothing (the first observation is the baseline: no event).
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// The events between the previous observation and this one, as `Fleet/event` texts
    /// (`safe_state_entry: operator_hold`, `fault_cleared: stale_measurement`, ...).
    pub fn observe(&mut self, tel: Option<&ControllerTelemetry>, connected: bool) -> Vec<String> {
        let now = match tel {
            Some(t) if connected => Observed {
                connected,
                safe: t.safe != 0,
                reason: t.safe_reason,
                faults: t.active_faults,
                thrust_limited: t.thrust_limited != 0,
            },
            // Silent controller: only the connection changes; the rest is kept as last seen.
            _ => Observed {
                connected: false,
                ..self.last.unwrap_or_default()
            },
        };
        let Some(prev) = self.last.replace(now) else {
            return Vec::new();
        };
        let mut out = Vec::new();
        if prev.connected != now.connected {
            out.push(if now.connected {
                "controller_connected".to_owned()
            } else {
                "controller_lost".to_owned()
            });
        }
        if !now.connected {
            return out;
        }
        match (prev.safe, now.safe) {
            (false, true) => out.push(format!("safe_state_entry: {}", reason_name(now.reason))),
            (true, false) => out.push(format!("safe_state_exit: {}", reason_name(prev.reason))),
            _ => {}
        }
        for code in SafeReason::ALL
            .iter()
            .map(|c| c.as_u32())
            .filter(|&c| c < 32)
        {
            let bit = 1u32 << code;
            match (prev.faults & bit != 0, now.faults & bit != 0) {
                (false, true) => out.push(format!("fault_active: {}", reason_name(code))),
                (true, false) => out.push(format!("fault_cleared: {}", reason_name(code))),
                _ => {}
            }
        }
        match (prev.thrust_limited, now.thrust_limited) {
            (false, true) => out.push("thrust_limited_start".to_owned()),
            (true, false) => out.push("thrust_limited_end".to_owned()),
            _ => {}
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(
        safe: bool,
        reason: SafeReason,
        faults: &[SafeReason],
        limited: bool,
    ) -> ControllerTelemetry {
        ControllerTelemetry {
            safe: u32::from(safe),
            safe_reason: reason.as_u32(),
            active_faults: faults.iter().fold(0, |m, f| m | (1 << f.as_u32())),
            thrust_limited: u32::from(limited),
            ..Default::default()
        }
    }

    #[test]
    fn edges_only() {
        let mut d = Detector::new();
        let ok = t(false, SafeReason::None, &[], false);
        assert!(d.observe(Some(&ok), true).is_empty(), "baseline");
        assert!(d.observe(Some(&ok), true).is_empty(), "no change");
        let hold = t(
            true,
            SafeReason::OperatorHold,
            &[SafeReason::OperatorHold],
            false,
        );
        assert_eq!(
            d.observe(Some(&hold), true),
            vec![
                "safe_state_entry: operator hold",
                "fault_active: operator hold"
            ]
        );
        assert!(d.observe(Some(&hold), true).is_empty());
        assert_eq!(
            d.observe(Some(&ok), true),
            vec![
                "safe_state_exit: operator hold",
                "fault_cleared: operator hold"
            ]
        );
        let lim = t(false, SafeReason::None, &[], true);
        assert_eq!(d.observe(Some(&lim), true), vec!["thrust_limited_start"]);
        assert_eq!(d.observe(Some(&ok), true), vec!["thrust_limited_end"]);
    }

    #[test]
    fn controller_loss_and_return() {
        let mut d = Detector::new();
        let hold = t(
            true,
            SafeReason::OperatorHold,
            &[SafeReason::OperatorHold],
            false,
        );
        let _ = d.observe(Some(&hold), true);
        assert_eq!(d.observe(Some(&hold), false), vec!["controller_lost"]);
        assert!(d.observe(None, false).is_empty());
        // Back in the same state: only the connection.
        assert_eq!(d.observe(Some(&hold), true), vec!["controller_connected"]);
        // Before any sample: the baseline is "not connected".
        let mut d = Detector::new();
        assert!(d.observe(None, false).is_empty());
        assert_eq!(
            d.observe(Some(&hold), true),
            vec![
                "controller_connected",
                "safe_state_entry: operator hold",
                "fault_active: operator hold"
            ]
        );
    }
}
