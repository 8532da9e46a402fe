//! What an operator reads from a telemetry sample, the same on every edge (the
//! page, `/metrics`, OPC UA, Sparkplug): the names of its coded fields (command
//! mode, safe-state reason, law, the active faults), the barrier ratio, and when
//! a sample is too old to be shown as the machine's state.

use std::borrow::Cow;

use shield_protocol::{CommandMode, ControllerTelemetry, LawKind, SafeReason};

/// Telemetry older than this counts as "no data" (controller disconnected) [s].
pub const STALE_AFTER_S: f64 = 0.5;

/// |eta2| / kb2, NaN when kb2 is not a positive finite number.
#[must_use]
pub fn barrier_ratio(t: &ControllerTelemetry) -> f64 {
    if t.kb2.is_finite() && t.kb2 > 0.0 {
        t.eta2.abs() / t.kb2
    } else {
        f64::NAN
    }
}

/// The name of code `v` of the coded enum `T`, or `unknown (v)`.
pub fn code_name<T>(v: u32) -> Cow<'static, str>
where
    T: TryFrom<u32> + NameOf,
{
    match T::try_from(v) {
        Ok(c) => Cow::Borrowed(c.name_of()),
        Err(_) => Cow::Owned(format!("unknown ({v})")),
    }
}

/// `name()` of the coded enums, as a trait so [`code_name`] can be generic.
pub trait NameOf {
    /// The code's name.
    fn name_of(&self) -> &'static str;
}
impl NameOf for CommandMode {
    fn name_of(&self) -> &'static str {
        self.name()
    }
}
impl NameOf for SafeReason {
    fn name_of(&self) -> &'static str {
        self.name()
    }
}
impl NameOf for LawKind {
    fn name_of(&self) -> &'static str {
        self.name()
    }
}

/// The name of a command mode code.
#[must_use]
pub fn mode_name(code: u32) -> Cow<'static, str> {
    code_name::<CommandMode>(code)
}

/// The name of a safe-state reason code.
#[must_use]
pub fn safe_reason_name(code: u32) -> Cow<'static, str> {
    code_name::<SafeReason>(code)
}

/// Names of every active fault of `t`, the primary reason first.
pub fn active_fault_names(t: &ControllerTelemetry) -> Vec<Cow<'static, str>> {
    let primary = (t.safe_reason != SafeReason::None.as_u32()
        && t.active_faults & (1 << t.safe_reason.min(31)) != 0)
        .then_some(t.safe_reason);
    primary
        .into_iter()
        .chain(
            SafeReason::ALL
                .iter()
                .map(|c| c.as_u32())
                .filter(|&c| Some(c) != primary && c < 32 && t.active_faults & (1 << c) != 0),
        )
        .map(code_name::<SafeReason>)
        .collect()
}
