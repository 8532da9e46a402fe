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

/// The wire code of a law.
pub fn law_code(l: LawKind) -> shield_protocol::LawKind {
    match l {
        LawKind::Backstepping => shield_protocol::LawKind::Backstepping,
        LawKind::BacksteppingUnfiltered => shield_protocol::LawKind::BacksteppingUnfiltered,
        LawKind::PiFf => shield_protocol::LawKind::PiFf,
    }
}

/// The command mode of a cycle in the safe state with `action`.
pub fn safe_mode(action: SafeAction) -> CommandMode {
    match action {
        SafeAction::Hold { .. } => CommandMode::SafeHold,
        SafeAction::Ramp { .. } => CommandMode::SafeRamp,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_fault_has_its_own_code() {
        use std::collections::HashSet;
        let all = [
            Fault::NonFiniteMeasurement,
            Fault::OutOfRangeMeasurement,
            Fault::MeasurementJump,
            Fault::StaleMeasurement,
            Fault::SequenceGapStorm,
            Fault::PlantLost,
            Fault::BarrierEscape,
            Fault::NonFiniteLawOutput,
            Fault::OverrunBudget,
            Fault::OperatorHold,
            Fault::Shutdown,
            Fault::InconsistentMeasurement,
            Fault::OutOfOrderSample,
            Fault::SchemaMismatch,
        ];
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
}
