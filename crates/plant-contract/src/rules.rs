//! What a plant end promises and the rules every measurement it publishes obeys: one
//! definition for the conformance suite over iceoryx2 and for the cases on simulated time.

use shield_protocol::{
    PlantMeasurement, PrefixError, Role, SCHEMA_VERSION, ThrustCommand, measurement_status as st,
};

use crate::Pacing;
use crate::gate::GateSettings;

/// What an implementation promises; the cases hold it to exactly this.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contract {
    /// Largest admissible thrust P_max [N]; the range is (0, P_max].
    pub p_max_n: f64,
    /// Missing-command timeout [ns].
    pub command_timeout_ns: u64,
    /// Thrust of the safe behaviour [N].
    pub safe_thrust_n: f64,
    /// Largest difference between the reported `f_u_applied_n` and the thrust in effect
    /// [N] (0 for a simulation; a real actuator's feedback differs). Below P_max only: a
    /// reported thrust above P_max is refused whatever the tolerance.
    pub thrust_tolerance_n: f64,
    /// The plant's period [ns] (a lockstep plant: the controller's).
    pub period_ns: u64,
    /// Lockstep (one measurement per command) or periodic.
    pub pacing: Pacing,
    /// Heartbeat role.
    pub role: Role,
    /// The plant says it is simulated (`EMULATED`).
    pub emulated: bool,
}

impl Contract {
    /// The contract of a plant end whose gate has `gate`, at `period_ns`, reporting the
    /// thrust in effect exactly (a simulation).
    #[must_use]
    pub fn of_gate(
        gate: &GateSettings,
        pacing: Pacing,
        role: Role,
        emulated: bool,
        period_ns: u64,
    ) -> Self {
        Self {
            p_max_n: gate.p_max_n(),
            command_timeout_ns: gate.timeout_ns(),
            safe_thrust_n: gate.safe_thrust_n(),
            thrust_tolerance_n: 0.0,
            period_ns,
            pacing,
            role,
            emulated,
        }
    }
}

/// A measurement as the controller's end received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received {
    /// The measurement.
    pub m: PlantMeasurement,
    /// When it was received [ns, the clock of every `t_valid_ns`].
    pub at_ns: u64,
    /// Which life of the plant sent it (0, then +1 per restart of the plant).
    pub life: u32,
}

/// A broken rule of the contract, as found by a case.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct Violation(pub String);

impl From<std::io::Error> for Violation {
    fn from(e: std::io::Error) -> Self {
        Violation(format!("cannot start the plant: {e}"))
    }
}

impl From<PrefixError> for Violation {
    fn from(e: PrefixError) -> Self {
        Violation(format!("prefix tag: {e}"))
    }
}

/// `Ok` or the [`Violation`] of a case.
pub type Check = Result<(), Violation>;

/// `return Err(Violation(format!(..)))` unless the condition holds.
#[macro_export]
#[doc(hidden)]
macro_rules! ensure {
    ($cond:expr, $($fmt:tt)+) => {
        let holds: bool = $cond;
        if !holds {
            return Err($crate::rules::Violation(format!($($fmt)+)));
        }
    };
}
pub use crate::ensure;

/// `ns` in milliseconds, for messages.
#[must_use]
pub fn ms(ns: u64) -> f64 {
    ns as f64 * 1e-6
}

/// Two distinct thrusts inside (safe, P_max] (or below the safe thrust if that is P_max).
#[must_use]
pub fn thrusts(c: &Contract) -> (f64, f64) {
    if c.p_max_n - c.safe_thrust_n > 0.01 * c.p_max_n {
        let span = c.p_max_n - c.safe_thrust_n;
        (c.safe_thrust_n + 0.5 * span, c.safe_thrust_n + 0.25 * span)
    } else {
        (0.9 * c.safe_thrust_n, 0.8 * c.safe_thrust_n)
    }
}

/// The reported thrust `a` is the thrust `b` within the contract's tolerance.
#[must_use]
pub fn near(c: &Contract, a: f64, b: f64) -> bool {
    (a - b).abs() <= c.thrust_tolerance_n + 1e-9 * b.abs()
}

/// In the plant's own safe behaviour.
#[must_use]
pub fn safe(r: &Received) -> bool {
    r.m.status & st::SAFE_BEHAVIOUR != 0
}

/// Flagged `COMMAND_REJECTED`.
#[must_use]
pub fn rejected(r: &Received) -> bool {
    r.m.status & st::COMMAND_REJECTED != 0
}

/// One line describing a received measurement.
#[must_use]
pub fn show(r: &Received) -> String {
    format!(
        "seq {} t_valid {} (received {:+.3} ms later) applied cmd {} f_u {} N status {:#x}",
        r.m.seq,
        r.m.t_valid_ns,
        (r.at_ns as f64 - r.m.t_valid_ns as f64) * 1e-6,
        r.m.cmd_seq_applied,
        r.m.f_u_applied_n,
        r.m.status
    )
}

/// The newest of `received`, described.
#[must_use]
pub fn show_last(received: &[Received]) -> String {
    received.last().map_or("nothing received".into(), show)
}

/// The invariants every measurement of every case must hold.
pub fn check_stream(c: &Contract, received: &[Received]) -> Check {
    for r in received {
        let m = &r.m;
        ensure!(
            m.schema_version == SCHEMA_VERSION,
            "measurement of schema {} (ours {SCHEMA_VERSION}): {}",
            m.schema_version,
            show(r)
        );
        ensure!(
            m.t_valid_ns <= r.at_ns.saturating_add(c.period_ns),
            "time of validity more than one period ahead of its receipt: {}",
            show(r)
        );
        ensure!(
            m.f_u_applied_n.is_finite() && m.f_u_applied_n > 0.0 && m.f_u_applied_n <= c.p_max_n,
            "applied thrust outside (0, P_max = {} N]: {}",
            c.p_max_n,
            show(r)
        );
        ensure!(
            m.status & !st::ALL == 0,
            "undefined status bits: {}",
            show(r)
        );
        ensure!(
            (m.status & st::EMULATED != 0) == c.emulated,
            "EMULATED is {} for a plant that is {}: {}",
            m.status & st::EMULATED != 0,
            if c.emulated { "simulated" } else { "hardware" },
            show(r)
        );
        let lockstep = c.pacing == Pacing::Lockstep && !safe(r);
        ensure!(
            (m.status & st::LOCKSTEP != 0) == lockstep,
            "LOCKSTEP must be set exactly when a lockstep plant follows commands: {}",
            show(r)
        );
        if safe(r) {
            ensure!(
                near(c, m.f_u_applied_n, c.safe_thrust_n) && m.cmd_seq_applied == 0,
                "in the safe behaviour the plant applies its safe thrust {} N and no command: {}",
                c.safe_thrust_n,
                show(r)
            );
        }
        ensure!(
            m.truth_valid <= 1 && (m.truth_valid == 0 || m.truth_z_m.is_finite()),
            "truth_valid {} with z {}: {}",
            m.truth_valid,
            m.truth_z_m,
            show(r)
        );
    }
    for w in received.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        if a.life == b.life {
            ensure!(
                b.m.seq > a.m.seq,
                "seq not strictly increasing: {} then {}",
                show(a),
                show(b)
            );
        }
        ensure!(
            b.m.t_valid_ns > a.m.t_valid_ns,
            "time of validity not strictly increasing: {} then {}",
            show(a),
            show(b)
        );
    }
    Ok(())
}

/// The bad commands of the case `invalid_commands_are_rejected`.
pub const BAD: [&str; 11] = [
    "NaN",
    "+inf",
    "-inf",
    "zero",
    "negative",
    "above P_max",
    "mode 0",
    "mode 99",
    "seq going back",
    "seq repeated",
    "from the future",
];

/// A bad command's seq does not come from the controller's counter (it repeats or goes
/// back from the seq applied last).
#[must_use]
pub fn bad_kind_reuses_seq(kind: &str) -> bool {
    matches!(kind, "seq going back" | "seq repeated")
}

/// Turn `cmd` (a command as the controller writes it at `now_ns`) into the bad command
/// `kind` of [`BAD`]; `applied_seq` is the seq of the command applied last.
pub fn spoil(c: &Contract, kind: &str, cmd: &mut ThrustCommand, applied_seq: u64, now_ns: u64) {
    match kind {
        "NaN" => cmd.f_u_n = f64::NAN,
        "+inf" => cmd.f_u_n = f64::INFINITY,
        "-inf" => cmd.f_u_n = f64::NEG_INFINITY,
        "zero" => cmd.f_u_n = 0.0,
        "negative" => cmd.f_u_n = -0.5 * c.p_max_n,
        "above P_max" => cmd.f_u_n = c.p_max_n * (1.0 + 1e-6) + 1.0,
        "mode 0" => cmd.mode = 0,
        "mode 99" => cmd.mode = 99,
        "seq repeated" => cmd.seq = applied_seq,
        "seq going back" => cmd.seq = applied_seq.saturating_sub(1),
        "from the future" => cmd.t_valid_ns = now_ns + 1_000_000_000,
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn contract(pacing: Pacing) -> Contract {
        Contract {
            p_max_n: 1.28e7,
            command_timeout_ns: 100_000_000,
            safe_thrust_n: 8.5e6,
            thrust_tolerance_n: 0.0,
            period_ns: 1_000_000,
            pacing,
            role: Role::Emulator,
            emulated: true,
        }
    }

    fn rec(seq: u64, t: u64, status: u32, f: f64, applied: u64) -> Received {
        Received {
            m: PlantMeasurement {
                seq,
                t_valid_ns: t,
                cmd_seq_applied: applied,
                f_u_applied_n: f,
                status: status | st::EMULATED | st::SENSOR_OK,
                ..PlantMeasurement::default()
            },
            at_ns: t,
            life: 0,
        }
    }

    #[test]
    fn the_stream_check_catches_each_broken_rule() {
        let c = contract(Pacing::Periodic);
        let good = [rec(1, 10, 0, 8.5e6, 0), rec(2, 20, 0, 1e7, 3)];
        assert!(check_stream(&c, &good).is_ok());
        let cases: Vec<(&str, Vec<Received>)> = vec![
            ("seq", vec![rec(2, 10, 0, 1e7, 1), rec(2, 20, 0, 1e7, 1)]),
            ("time", vec![rec(1, 10, 0, 1e7, 1), rec(2, 10, 0, 1e7, 1)]),
            ("thrust", vec![rec(1, 10, 0, 0.0, 1)]),
            ("lockstep bit", vec![rec(1, 10, st::LOCKSTEP, 1e7, 1)]),
            ("safe thrust", vec![rec(1, 10, st::SAFE_BEHAVIOUR, 1e7, 0)]),
            (
                "safe applied",
                vec![rec(1, 10, st::SAFE_BEHAVIOUR, 8.5e6, 4)],
            ),
            ("bits", vec![rec(1, 10, 1 << 20, 1e7, 1)]),
        ];
        for (what, s) in cases {
            assert!(check_stream(&c, &s).is_err(), "{what}");
        }
        let mut future = rec(1, 10, 0, 1e7, 1);
        future.at_ns = 10 - 1;
        future.m.t_valid_ns = 10 + 1_000_000;
        assert!(check_stream(&c, &[future]).is_err());
        let mut other_schema = rec(1, 10, 0, 1e7, 1);
        other_schema.m.schema_version = 7;
        assert!(check_stream(&c, &[other_schema]).is_err());
        // a lockstep plant sets LOCKSTEP while it follows commands
        let l = contract(Pacing::Lockstep);
        assert!(check_stream(&l, &[rec(1, 10, st::LOCKSTEP, 1e7, 1)]).is_ok());
        assert!(check_stream(&l, &[rec(1, 10, 0, 1e7, 1)]).is_err());
        assert!(check_stream(&l, &[rec(1, 10, st::SAFE_BEHAVIOUR, 8.5e6, 0)]).is_ok());
        // a restarted plant may start its seq anew, its time still increases
        let mut again = rec(1, 30, 0, 1e7, 1);
        again.life = 1;
        assert!(check_stream(&c, &[good[0], good[1], again]).is_ok());
    }

    #[test]
    fn feedback_above_p_max_is_refused_whatever_the_tolerance() {
        let mut c = contract(Pacing::Periodic);
        c.thrust_tolerance_n = 5e4;
        // below P_max the feedback may differ from the setpoint by the tolerance
        assert!(near(&c, 1e7 + 4e4, 1e7));
        assert!(check_stream(&c, &[rec(1, 10, 0, c.p_max_n, 1)]).is_ok());
        // above it nothing is tolerated
        let above = c.p_max_n + 1.0;
        assert!(check_stream(&c, &[rec(1, 10, 0, above, 1)]).is_err());
    }

    #[test]
    fn thrusts_are_distinct_and_valid() {
        let c = contract(Pacing::Periodic);
        let (a, b) = thrusts(&c);
        assert!(a != b && a > c.safe_thrust_n && b > c.safe_thrust_n && a <= c.p_max_n);
        let mut full = c;
        full.safe_thrust_n = full.p_max_n;
        let (a, b) = thrusts(&full);
        assert!(a != b && a > 0.0 && a < full.p_max_n);
    }
}
