//! Command gate: decides which thrust the emulated actuator applies. Owns command
//! validation (schema, finite, range, mode), the "is this command new" rule and the
//! missing-command timeout with its safe behaviour.
//!
//! Pure: time enters as `now_ns` arguments (CLOCK_MONOTONIC in the process, anything in
//! tests), no I/O.

use core::fmt;

use shield_protocol::{
    CommandMode, SchemaMismatch, ThrustCommand, check_schema, measurement_status,
};

/// Why a command's thrust was not applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rejection {
    /// `f_u_n` is NaN or infinite.
    NotFinite(f64),
    /// `f_u_n` is outside [0, P_max].
    OutOfRange {
        /// The commanded thrust [N].
        f_u_n: f64,
        /// The largest thrust allowed [N].
        p_max_n: f64,
    },
    /// `mode` is not a [`CommandMode`] code.
    UnknownMode(u32),
}

impl fmt::Display for Rejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Rejection::NotFinite(v) => write!(f, "thrust {v} N is not finite"),
            Rejection::OutOfRange { f_u_n, p_max_n } => {
                write!(f, "thrust {f_u_n} N is outside [0, {p_max_n}] N")
            }
            Rejection::UnknownMode(m) => write!(f, "mode code {m} is not a CommandMode"),
        }
    }
}

/// Result of offering the current board value to the gate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Not newer than the last command seen: nothing changes.
    NotNew,
    /// A new valid command: its thrust is now applied.
    Accepted,
    /// A new command whose thrust is not applied (the previous thrust stays).
    Rejected(Rejection),
    /// The peer speaks another schema: the link must be refused (the gate is unchanged).
    SchemaMismatch(SchemaMismatch),
}

impl Verdict {
    /// A new command arrived (accepted or rejected): the controller is alive.
    #[must_use]
    pub fn is_new(&self) -> bool {
        matches!(self, Verdict::Accepted | Verdict::Rejected(_))
    }
}

/// What [`CommandGate::offer`] found, plus the safe-behaviour exit it caused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Offer {
    /// The verdict on the command.
    pub verdict: Verdict,
    /// `Some(ns spent in safe behaviour)` if this command ended the safe behaviour.
    pub resumed_after_ns: Option<u64>,
}

/// Counters for the exit log line.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GateCounts {
    /// Commands whose thrust was applied.
    pub applied: u64,
    /// New commands that were rejected.
    pub rejected: u64,
    /// Entries into the safe behaviour.
    pub safe_entries: u64,
}

/// The command gate (see the module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct CommandGate {
    /// Largest admissible thrust [N].
    p_max_n: f64,
    /// No new command for this long enters the safe behaviour [ns].
    timeout_ns: u64,
    /// Thrust applied in the safe behaviour [N].
    safe_thrust_n: f64,
    /// Thrust in effect [N].
    f_u_n: f64,
    /// `seq` of the command whose thrust is in effect (0 = none).
    applied_seq: u64,
    /// Largest `seq` seen (accepted or rejected); newer means larger than this.
    seen_seq: u64,
    /// Time the last new command arrived; `None` while the timeout is not armed.
    last_new_ns: Option<u64>,
    /// `Some(entry time)` while in the safe behaviour.
    safe_since_ns: Option<u64>,
    /// The last new command was rejected.
    last_rejected: bool,
    /// Any command was ever seen.
    ever_commanded: bool,
    counts: GateCounts,
}

impl CommandGate {
    /// A gate applying `safe_thrust_n` until the first command.
    ///
    /// `armed_at_ns`: `Some(now)` starts the missing-command timeout immediately (free
    /// running: the plant moves in real time, so a missing controller matters from the
    /// start); `None` arms it with the first command (lockstep: the plant is frozen until
    /// its driver starts).
    #[must_use]
    pub fn new(p_max_n: f64, timeout_s: f64, safe_thrust_n: f64, armed_at_ns: Option<u64>) -> Self {
        Self {
            p_max_n,
            timeout_ns: (timeout_s * 1e9).round().max(1.0) as u64,
            safe_thrust_n,
            f_u_n: safe_thrust_n,
            applied_seq: 0,
            seen_seq: 0,
            last_new_ns: armed_at_ns,
            safe_since_ns: None,
            last_rejected: false,
            ever_commanded: false,
            counts: GateCounts::default(),
        }
    }

    /// Validate a command's contents (not its novelty, not its schema).
    pub fn validate(&self, cmd: &ThrustCommand) -> Result<f64, Rejection> {
        let f = cmd.f_u_n;
        if !f.is_finite() {
            return Err(Rejection::NotFinite(f));
        }
        if !(0.0..=self.p_max_n).contains(&f) {
            return Err(Rejection::OutOfRange {
                f_u_n: f,
                p_max_n: self.p_max_n,
            });
        }
        if CommandMode::try_from(cmd.mode).is_err() {
            return Err(Rejection::UnknownMode(cmd.mode));
        }
        Ok(f)
    }

    /// Offer the current command-board value at time `now_ns`.
    pub fn offer(&mut self, cmd: &ThrustCommand, now_ns: u64) -> Offer {
        let not_new = Offer {
            verdict: Verdict::NotNew,
            resumed_after_ns: None,
        };
        if cmd.seq <= self.seen_seq {
            return not_new;
        }
        if let Err(e) = check_schema(cmd.schema_version) {
            return Offer {
                verdict: Verdict::SchemaMismatch(e),
                resumed_after_ns: None,
            };
        }
        self.seen_seq = cmd.seq;
        self.last_new_ns = Some(now_ns);
        self.ever_commanded = true;
        let resumed_after_ns = self
            .safe_since_ns
            .take()
            .map(|since| now_ns.saturating_sub(since));
        let verdict = match self.validate(cmd) {
            Ok(f) => {
                self.f_u_n = f;
                self.applied_seq = cmd.seq;
                self.last_rejected = false;
                self.counts.applied += 1;
                Verdict::Accepted
            }
            Err(r) => {
                self.last_rejected = true;
                self.counts.rejected += 1;
                Verdict::Rejected(r)
            }
        };
        Offer {
            verdict,
            resumed_after_ns,
        }
    }

    /// Check the missing-command timeout at `now_ns`; returns `Some(silence in ns)` when
    /// this call entered the safe behaviour (the safe thrust is then applied).
    pub fn poll_timeout(&mut self, now_ns: u64) -> Option<u64> {
        if self.safe_since_ns.is_some() {
            return None;
        }
        let last = self.last_new_ns?;
        let silent = now_ns.saturating_sub(last);
        if silent < self.timeout_ns {
            return None;
        }
        self.safe_since_ns = Some(now_ns);
        self.f_u_n = self.safe_thrust_n;
        self.counts.safe_entries += 1;
        Some(silent)
    }

    /// The command board was (re)opened and holds `cmd`: decide whether it counts as new.
    ///
    /// A first connection takes everything with `seq > 0` as new (the controller may have
    /// answered the initial measurement before the board was opened here). A re-connection
    /// during the safe behaviour takes the value as new only if it was computed after the
    /// safe behaviour began (a restarted controller's first command), never a stale one
    /// left on the board by a controller that went silent.
    pub fn on_board_opened(&mut self, cmd: &ThrustCommand) {
        self.seen_seq = match self.safe_since_ns {
            Some(since) if self.ever_commanded && cmd.t_valid_ns <= since => cmd.seq,
            // A restarted controller's board restarts its seq at 1: anything on it is new.
            _ => 0,
        };
    }

    /// Thrust in effect [N].
    #[must_use]
    pub fn f_u_n(&self) -> f64 {
        self.f_u_n
    }

    /// `seq` of the command whose thrust is in effect (0 = none).
    #[must_use]
    pub fn applied_seq(&self) -> u64 {
        self.applied_seq
    }

    /// In the safe behaviour (commands missing).
    #[must_use]
    pub fn is_safe(&self) -> bool {
        self.safe_since_ns.is_some()
    }

    /// Any new command was ever seen.
    #[must_use]
    pub fn ever_commanded(&self) -> bool {
        self.ever_commanded
    }

    /// The missing-command timeout [ns].
    #[must_use]
    pub fn timeout_ns(&self) -> u64 {
        self.timeout_ns
    }

    /// Status bits this gate contributes (`SAFE_BEHAVIOUR`, `COMMAND_REJECTED`).
    #[must_use]
    pub fn status_bits(&self) -> u32 {
        let mut s = 0;
        if self.is_safe() {
            s |= measurement_status::SAFE_BEHAVIOUR;
        }
        if self.last_rejected {
            s |= measurement_status::COMMAND_REJECTED;
        }
        s
    }

    /// Counters so far.
    #[must_use]
    pub fn counts(&self) -> GateCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shield_protocol::SCHEMA_VERSION;

    const MS: u64 = 1_000_000;

    fn cmd(seq: u64, f: f64) -> ThrustCommand {
        ThrustCommand {
            seq,
            t_valid_ns: seq * MS,
            f_u_n: f,
            mode: CommandMode::Normal.as_u32(),
            ..ThrustCommand::default()
        }
    }

    fn gate() -> CommandGate {
        CommandGate::new(1.28e7, 0.05, 8.5e6, None)
    }

    #[test]
    fn new_commands_apply_old_ones_do_not() {
        let mut g = gate();
        assert_eq!(g.f_u_n(), 8.5e6);
        assert_eq!(g.offer(&cmd(0, 1e7), 0).verdict, Verdict::NotNew);
        assert_eq!(g.offer(&cmd(1, 1e7), 0).verdict, Verdict::Accepted);
        assert_eq!((g.f_u_n(), g.applied_seq()), (1e7, 1));
        assert_eq!(g.offer(&cmd(1, 2e6), 0).verdict, Verdict::NotNew);
        assert_eq!(g.f_u_n(), 1e7);
        assert_eq!(g.offer(&cmd(5, 2e6), 0).verdict, Verdict::Accepted);
        assert_eq!((g.f_u_n(), g.applied_seq()), (2e6, 5));
        assert_eq!(g.counts().applied, 2);
    }

    #[test]
    fn bad_thrust_is_rejected_and_the_previous_one_kept() {
        let mut g = gate();
        g.offer(&cmd(1, 1e7), 0);
        for (seq, f) in [(2, f64::NAN), (3, f64::INFINITY), (4, -1.0), (5, 1.3e7)] {
            assert!(
                matches!(g.offer(&cmd(seq, f), 0).verdict, Verdict::Rejected(_)),
                "{f}"
            );
            assert_eq!((g.f_u_n(), g.applied_seq()), (1e7, 1));
            assert_ne!(g.status_bits() & measurement_status::COMMAND_REJECTED, 0);
        }
        let mut m = cmd(6, 1e7);
        m.mode = 0;
        assert_eq!(
            g.offer(&m, 0).verdict,
            Verdict::Rejected(Rejection::UnknownMode(0))
        );
        assert_eq!(g.offer(&cmd(7, 0.0), 0).verdict, Verdict::Accepted);
        assert_eq!(g.offer(&cmd(8, 1.28e7), 0).verdict, Verdict::Accepted);
        assert_eq!(g.status_bits() & measurement_status::COMMAND_REJECTED, 0);
        assert_eq!(g.counts().rejected, 5);
    }

    #[test]
    fn schema_mismatch_is_reported_and_changes_nothing() {
        let mut g = gate();
        let mut c = cmd(1, 1e7);
        c.schema_version = 99;
        let v = g.offer(&c, 0).verdict;
        assert_eq!(
            v,
            Verdict::SchemaMismatch(SchemaMismatch {
                peer: 99,
                ours: SCHEMA_VERSION
            })
        );
        assert_eq!(
            (g.f_u_n(), g.applied_seq(), g.ever_commanded()),
            (8.5e6, 0, false)
        );
    }

    #[test]
    fn lockstep_gate_arms_with_the_first_command() {
        let mut g = gate();
        assert_eq!(
            g.poll_timeout(10_000 * MS),
            None,
            "not armed before the first command"
        );
        g.offer(&cmd(1, 1e7), 10_000 * MS);
        assert_eq!(g.poll_timeout(10_049 * MS), None);
        assert_eq!(g.poll_timeout(10_050 * MS), Some(50 * MS));
        assert!(g.is_safe());
        assert_eq!(g.f_u_n(), 8.5e6);
        assert_ne!(g.status_bits() & measurement_status::SAFE_BEHAVIOUR, 0);
        assert_eq!(g.poll_timeout(10_100 * MS), None, "entered once");
        let o = g.offer(&cmd(2, 9e6), 10_120 * MS);
        assert_eq!(o.verdict, Verdict::Accepted);
        assert_eq!(o.resumed_after_ns, Some(70 * MS));
        assert!(!g.is_safe());
        assert_eq!(g.f_u_n(), 9e6);
        assert_eq!(g.counts().safe_entries, 1);
    }

    #[test]
    fn free_running_gate_is_armed_from_the_start() {
        let mut g = CommandGate::new(1.28e7, 0.05, 8.5e6, Some(0));
        assert_eq!(g.poll_timeout(49 * MS), None);
        assert_eq!(g.poll_timeout(50 * MS), Some(50 * MS));
        assert!(!g.ever_commanded());
        // the first controller appears during the safe behaviour
        let c = cmd(1, 1e7);
        g.on_board_opened(&c);
        assert_eq!(g.offer(&c, 60 * MS).verdict, Verdict::Accepted);
    }

    #[test]
    fn a_rejected_command_still_proves_the_controller_alive() {
        let mut g = gate();
        g.offer(&cmd(1, 1e7), 0);
        g.offer(&cmd(2, f64::NAN), 40 * MS);
        assert_eq!(g.poll_timeout(80 * MS), None);
        assert_eq!(g.poll_timeout(90 * MS), Some(50 * MS));
    }

    #[test]
    fn reopened_board_ignores_a_stale_command_but_takes_a_restarted_controller() {
        let mut g = gate();
        g.offer(&cmd(100, 1e7), 100 * MS);
        g.poll_timeout(150 * MS);
        // same controller, still silent: its last value is stale
        let stale = cmd(100, 1e7);
        g.on_board_opened(&stale);
        assert_eq!(g.offer(&stale, 160 * MS).verdict, Verdict::NotNew);
        // a restarted controller's board: seq starts again at 1, written after the loss
        let mut fresh = cmd(1, 9e6);
        fresh.t_valid_ns = 170 * MS;
        g.on_board_opened(&fresh);
        let o = g.offer(&fresh, 171 * MS);
        assert_eq!(o.verdict, Verdict::Accepted);
        assert_eq!(o.resumed_after_ns, Some(21 * MS));
        assert_eq!((g.f_u_n(), g.applied_seq()), (9e6, 1));
        // a restarted controller that has not written yet (seq 0 default)
        g.poll_timeout(300 * MS);
        g.on_board_opened(&ThrustCommand::default());
        assert_eq!(g.offer(&cmd(1, 8e6), 301 * MS).verdict, Verdict::Accepted);
    }
}
