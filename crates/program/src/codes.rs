//! The one mapping from the control core's concepts onto the wire codes of
//! the protocol (telemetry, commands, HMI): fault -> `SafeReason`, law ->
//! `LawKind`, safe action -> `CommandMode`.

use shield_control::{Fault, FaultSet, LawKind, SafeAction};
use shield_protocol::{CommandMode, SafeReason};

/// The wire code of a fault (`None` = not in a safe state).
pub fn safe_reason(f: Option<Fault>) -> SafeReason {
    match f {
        None => SafeReason::None,
        Some(Fault::NonFiniteMeasurement) => SafeReason::NonFiniteMeasurement,
        Some(Fault::OutOfRangeMeasurement) => SafeReason::OutOfRangeMeasurement,
        Some(Fault::MeasurementJump) => SafeReason::MeasurementJump,
        Some(Fault::StaleMeasurement) => SafeReason::StaleMeasurement,
        Some(Fault::SequenceGapStorm) => SafeReason::SequenceGapStorm,
        Some(Fault::PlantLost) => SafeReason::PlantLost,
        Some(Fault::BarrierEscape) => SafeReason::BarrierEscape,
        Some(Fault::NonFiniteLawOutput) => SafeReason::NonFiniteLawOutput,
        Some(Fault::OverrunBudget) => SafeReason::OverrunBudget,
        Some(Fault::OperatorHold) => SafeReason::OperatorHold,
        Some(Fault::Shutdown) => SafeReason::Shutdown,
        Some(Fault::InconsistentMeasurement) => SafeReason::InconsistentMeasurement,
        Some(Fault::OutOfOrderSample) => SafeReason::OutOfOrderSample,
        Some(Fault::SchemaMismatch) => SafeReason::SchemaMismatch,
    }
}

/// The telemetry bitmask of a fault set: bit `c` for `SafeReason` code `c`.
pub fn fault_bits(faults: FaultSet) -> u32 {
    faults
        .iter()
        .fold(0, |bits, f| bits | 1 << safe_reason(Some(f)).as_u32())
}

/// The wire code of a law: the one mapping between the core's law and the
/// protocol's code, whose name is the law's name everywhere (config files,
/// the command line, logs, summaries, telemetry, the HMI).
pub fn law_code(l: LawKind) -> shield_protocol::LawKind {
    match l {
        LawKind::Backstepping => shield_protocol::LawKind::Backstepping,
        LawKind::BacksteppingUnfiltered => shield_protocol::LawKind::BacksteppingUnfiltered,
        LawKind::PiFf => shield_protocol::LawKind::PiFf,
    }
}

/// The name of a law (`law.kind`, `--law`, `summary.json`, the HMI).
pub trait LawName {
    /// The protocol code's name of this law.
    fn name(self) -> &'static str;
}

impl LawName for LawKind {
    fn name(self) -> &'static str {
        law_code(self).name()
    }
}

/// A law name that is not one of [`law_names`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown law {name:?}: must be one of {}", law_names_quoted())]
pub struct UnknownLaw {
    /// The name as given.
    pub name: String,
}

/// Every law's name, in code order.
pub fn law_names() -> impl Iterator<Item = &'static str> {
    LawKind::ALL.into_iter().map(LawName::name)
}

/// `"a", "b", "c"`: the allowed names for error messages.
pub fn law_names_quoted() -> String {
    law_names()
        .map(|n| format!("\"{n}\""))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The law of a name (the inverse of [`LawName::name`]).
pub fn law_from_name(name: &str) -> Result<LawKind, UnknownLaw> {
    LawKind::ALL
        .into_iter()
        .find(|l| l.name() == name)
        .ok_or_else(|| UnknownLaw {
            name: name.to_string(),
        })
}

/// The command mode of a cycle in the safe state with `action` and the active
/// `faults`. An operator HOLD commands the standstill holding thrust whatever
/// the configured fault action is (the interlock's stop wins), so it is a hold.
pub fn safe_mode(action: SafeAction, faults: FaultSet) -> CommandMode {
    if faults.contains(Fault::OperatorHold) {
        return CommandMode::SafeHold;
    }
    match action {
        SafeAction::Hold { .. } => CommandMode::SafeHold,
        SafeAction::Ramp { .. } => CommandMode::SafeRamp,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn law_names_are_the_protocol_codes_and_round_trip() {
        let names: Vec<_> = law_names().collect();
        assert_eq!(names, ["backstepping", "backstepping-unfiltered", "pi-ff"]);
        for l in LawKind::ALL {
            assert_eq!(law_from_name(l.name()), Ok(l));
            assert_ne!(law_code(l), shield_protocol::LawKind::Unspecified);
        }
        // Every law code but "unspecified" is a law of the core.
        assert_eq!(shield_protocol::LawKind::ALL.len(), LawKind::ALL.len() + 1);
        assert_eq!(
            law_from_name("rk4").unwrap_err().to_string(),
            "unknown law \"rk4\": must be one of \"backstepping\", \"backstepping-unfiltered\", \"pi-ff\""
        );
    }

    #[test]
    fn every_fault_has_its_own_code() {
        use std::collections::HashSet;
        // Fault::ALL is exhaustive: `Fault::index` is a match over every variant.
        let all = Fault::ALL;
        let codes: HashSet<u32> = all.iter().map(|&f| safe_reason(Some(f)).as_u32()).collect();
        assert_eq!(codes.len(), all.len());
        assert!(!codes.contains(&SafeReason::None.as_u32()));
        assert_eq!(safe_reason(None), SafeReason::None);
        let set: FaultSet = [Fault::OperatorHold, Fault::BarrierEscape]
            .into_iter()
            .collect();
        assert_eq!(
            fault_bits(set),
            1 << SafeReason::OperatorHold.as_u32() | 1 << SafeReason::BarrierEscape.as_u32()
        );
        assert!(SafeReason::ALL.iter().all(|c| c.as_u32() < 32));
    }

    #[test]
    fn an_operator_hold_is_a_hold_whatever_the_fault_action() {
        let hold = SafeAction::Hold { rate_n_per_s: 1e6 };
        let ramp = SafeAction::Ramp {
            target_n: 1e5,
            rate_n_per_s: 1e6,
        };
        let stale = FaultSet::only(Fault::StaleMeasurement);
        assert_eq!(safe_mode(hold, stale), CommandMode::SafeHold);
        assert_eq!(safe_mode(ramp, stale), CommandMode::SafeRamp);
        for action in [hold, ramp] {
            assert_eq!(
                safe_mode(action, FaultSet::only(Fault::OperatorHold)),
                CommandMode::SafeHold
            );
            let both: FaultSet = [Fault::StaleMeasurement, Fault::OperatorHold]
                .into_iter()
                .collect();
            assert_eq!(safe_mode(action, both), CommandMode::SafeHold);
        }
    }
}
