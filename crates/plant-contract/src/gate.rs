//! Command gate: decides which thrust the actuator applies. Owns command validation
//! (schema, monotonic seq, time of validity, finite, range (0, P_max], mode), the "is this
//! board value new" rule and the missing-command timeout with its safe behaviour.
//!
//! Pure: time enters as `now_ns` arguments (CLOCK_MONOTONIC in a process, anything in
//! tests), no I/O, no allocation.

use shield_protocol::{
    CommandMode, SchemaMismatch, ThrustCommand, check_schema, measurement_status,
};

/// A gate setting outside what the contract allows.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SettingsError {
    /// P_max must be finite and positive.
    #[error("P_max = {0} N: must be finite and > 0")]
    PMax(f64),
    /// The missing-command timeout must be finite, positive and at most an hour.
    #[error("command timeout = {0} s: must be finite, > 0 and <= 3600 s")]
    Timeout(f64),
    /// The safe thrust must be a thrust the actuator may apply.
    #[error("safe thrust = {safe_thrust_n} N: must be in (0, P_max = {p_max_n}] N")]
    SafeThrust {
        /// The safe thrust asked for [N].
        safe_thrust_n: f64,
        /// P_max [N].
        p_max_n: f64,
    },
}

/// What the gate enforces, valid by construction ([`GateSettings::new`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateSettings {
    p_max_n: f64,
    timeout_ns: u64,
    safe_thrust_n: f64,
}

impl GateSettings {
    /// Checks every value: `p_max_n` finite > 0, `command_timeout_s` in (0, 3600] s,
    /// `safe_thrust_n` in (0, P_max].
    pub fn new(
        p_max_n: f64,
        command_timeout_s: f64,
        safe_thrust_n: f64,
    ) -> Result<Self, SettingsError> {
        if !(p_max_n.is_finite() && p_max_n > 0.0) {
            return Err(SettingsError::PMax(p_max_n));
        }
        if !(command_timeout_s.is_finite()
            && command_timeout_s > 0.0
            && command_timeout_s <= 3600.0)
        {
            return Err(SettingsError::Timeout(command_timeout_s));
        }
        if !(safe_thrust_n > 0.0 && safe_thrust_n <= p_max_n) {
            return Err(SettingsError::SafeThrust {
                safe_thrust_n,
                p_max_n,
            });
        }
        Ok(Self {
            p_max_n,
            timeout_ns: (command_timeout_s * 1e9).round().max(1.0) as u64,
            safe_thrust_n,
        })
    }

    /// Largest admissible thrust P_max [N].
    #[must_use]
    pub fn p_max_n(&self) -> f64 {
        self.p_max_n
    }

    /// Missing-command timeout [ns].
    #[must_use]
    pub fn timeout_ns(&self) -> u64 {
        self.timeout_ns
    }

    /// Thrust of the safe behaviour [N].
    #[must_use]
    pub fn safe_thrust_n(&self) -> f64 {
        self.safe_thrust_n
    }
}

/// Why a new command's thrust was not applied.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// `seq` is not larger than the largest seq seen on this board.
    #[error("seq {seq} is not above the last command's seq {last_seq}")]
    StaleSeq {
        /// The command's seq.
        seq: u64,
        /// The largest seq seen before.
        last_seq: u64,
    },
    /// `t_valid_ns` lies after the time the command was read (same host, same clock).
    #[error("t_valid_ns {t_valid_ns} is in the future (read at {now_ns})")]
    FromTheFuture {
        /// The command's time of validity [ns].
        t_valid_ns: u64,
        /// When the gate read it [ns].
        now_ns: u64,
    },
    /// `f_u_n` is NaN or infinite.
    #[error("thrust {0} N is not finite")]
    NotFinite(f64),
    /// `f_u_n` is outside (0, P_max].
    #[error("thrust {f_u_n} N is outside (0, {p_max_n}] N")]
    OutOfRange {
        /// The commanded thrust [N].
        f_u_n: f64,
        /// The largest thrust allowed [N].
        p_max_n: f64,
    },
    /// `mode` is not a [`CommandMode`] code.
    #[error("mode code {0} is not a CommandMode")]
    UnknownMode(u32),
}

/// Result of offering the current board value to the gate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// The value read before (or an unwritten board, seq 0): nothing changes.
    NotNew,
    /// A new valid command: its thrust is now applied.
    Accepted,
    /// A new command whose thrust is not applied (the previous thrust stays).
    Rejected(Rejection),
    /// The peer speaks another schema: the link must be refused (the gate is unchanged).
    SchemaMismatch(SchemaMismatch),
}

impl Verdict {
    /// A new board value (accepted or rejected): a lockstep plant answers it.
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
///
/// Liveness: only an *accepted* command restarts the missing-command timeout and ends the
/// safe behaviour. A controller whose commands are all rejected is not controlling the
/// machine; holding its last good thrust for ever would be a hold nobody decided.
#[derive(Debug, Clone, PartialEq)]
pub struct CommandGate {
    settings: GateSettings,
    /// Thrust in effect [N].
    f_u_n: f64,
    /// `seq` of the command whose thrust is in effect (0 = none: before the first command
    /// and in the safe behaviour).
    applied_seq: u64,
    /// Largest `seq` seen on this board (accepted or rejected); new means larger.
    seen_seq: u64,
    /// (seq, t_valid_ns) of the board value offered last: reading it again is not new.
    last_read: Option<(u64, u64)>,
    /// Time the last command was accepted; `None` while the timeout is not armed.
    last_accepted_ns: Option<u64>,
    /// `Some(entry time)` while in the safe behaviour.
    safe_since_ns: Option<u64>,
    /// The last new command was rejected.
    last_rejected: bool,
    /// Any command was ever accepted.
    ever_commanded: bool,
    counts: GateCounts,
}

impl CommandGate {
    /// A gate applying the safe thrust until the first command.
    ///
    /// `armed_at_ns`: `Some(now)` starts the missing-command timeout immediately (a plant
    /// that moves in real time: a missing controller matters from the start); `None` arms
    /// it with the first accepted command (a lockstep plant is frozen until its driver
    /// starts).
    #[must_use]
    pub fn new(settings: GateSettings, armed_at_ns: Option<u64>) -> Self {
        Self {
            settings,
            f_u_n: settings.safe_thrust_n,
            applied_seq: 0,
            seen_seq: 0,
            last_read: None,
            last_accepted_ns: armed_at_ns,
            safe_since_ns: None,
            last_rejected: false,
            ever_commanded: false,
            counts: GateCounts::default(),
        }
    }

    /// Validate a command's contents and time (not its novelty, not its schema).
    pub fn validate(&self, cmd: &ThrustCommand, now_ns: u64) -> Result<f64, Rejection> {
        if cmd.t_valid_ns > now_ns {
            return Err(Rejection::FromTheFuture {
                t_valid_ns: cmd.t_valid_ns,
                now_ns,
            });
        }
        let f = cmd.f_u_n;
        if !f.is_finite() {
            return Err(Rejection::NotFinite(f));
        }
        if !(f > 0.0 && f <= self.settings.p_max_n) {
            return Err(Rejection::OutOfRange {
                f_u_n: f,
                p_max_n: self.settings.p_max_n,
            });
        }
        if CommandMode::try_from(cmd.mode).is_err() {
            return Err(Rejection::UnknownMode(cmd.mode));
        }
        Ok(f)
    }

    /// Offer the current command-board value, read at `now_ns`.
    pub fn offer(&mut self, cmd: &ThrustCommand, now_ns: u64) -> Offer {
        let not_new = Offer {
            verdict: Verdict::NotNew,
            resumed_after_ns: None,
        };
        // seq 0 is the board's initial value: nothing was written yet.
        if cmd.seq == 0 || self.last_read == Some((cmd.seq, cmd.t_valid_ns)) {
            return not_new;
        }
        if let Err(e) = check_schema(cmd.schema_version) {
            return Offer {
                verdict: Verdict::SchemaMismatch(e),
                resumed_after_ns: None,
            };
        }
        self.last_read = Some((cmd.seq, cmd.t_valid_ns));
        let checked = if cmd.seq <= self.seen_seq {
            Err(Rejection::StaleSeq {
                seq: cmd.seq,
                last_seq: self.seen_seq,
            })
        } else {
            self.seen_seq = cmd.seq;
            self.validate(cmd, now_ns)
        };
        match checked {
            Ok(f) => {
                self.f_u_n = f;
                self.applied_seq = cmd.seq;
                self.last_rejected = false;
                self.last_accepted_ns = Some(now_ns);
                self.ever_commanded = true;
                self.counts.applied += 1;
                Offer {
                    verdict: Verdict::Accepted,
                    resumed_after_ns: self
                        .safe_since_ns
                        .take()
                        .map(|since| now_ns.saturating_sub(since)),
                }
            }
            Err(r) => {
                self.last_rejected = true;
                self.counts.rejected += 1;
                Offer {
                    verdict: Verdict::Rejected(r),
                    resumed_after_ns: None,
                }
            }
        }
    }

    /// Check the missing-command timeout at `now_ns`; returns `Some(silence in ns)` when
    /// this call entered the safe behaviour (the safe thrust is then applied).
    pub fn poll_timeout(&mut self, now_ns: u64) -> Option<u64> {
        if self.safe_since_ns.is_some() {
            return None;
        }
        let last = self.last_accepted_ns?;
        let silent = now_ns.saturating_sub(last);
        if silent < self.settings.timeout_ns {
            return None;
        }
        self.safe_since_ns = Some(now_ns);
        self.f_u_n = self.settings.safe_thrust_n;
        self.applied_seq = 0;
        self.counts.safe_entries += 1;
        Some(silent)
    }

    /// The command board was (re)opened and holds `cmd`: decide what on it counts as new.
    ///
    /// A first connection takes everything with `seq > 0` as new (the controller may have
    /// answered the initial measurement before the board was opened here). A re-connection
    /// during the safe behaviour takes the value as new only if it was computed after the
    /// safe behaviour began (a restarted controller's first command), never a stale one
    /// left on the board by a controller that went silent.
    pub fn on_board_opened(&mut self, cmd: &ThrustCommand) {
        match self.safe_since_ns {
            Some(since) if self.ever_commanded && cmd.t_valid_ns <= since => {
                self.seen_seq = cmd.seq;
                self.last_read = Some((cmd.seq, cmd.t_valid_ns));
            }
            // A restarted controller's board restarts its seq at 1: anything on it is new.
            _ => {
                self.seen_seq = 0;
                self.last_read = None;
            }
        }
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

    /// Any command was ever accepted.
    #[must_use]
    pub fn ever_commanded(&self) -> bool {
        self.ever_commanded
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &GateSettings {
        &self.settings
    }

    /// The missing-command timeout [ns].
    #[must_use]
    pub fn timeout_ns(&self) -> u64 {
        self.settings.timeout_ns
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
    const NOW: u64 = 1_000_000 * MS;

    fn cmd(seq: u64, f: f64) -> ThrustCommand {
        ThrustCommand {
            seq,
            t_valid_ns: seq * MS,
            f_u_n: f,
            mode: CommandMode::Normal.as_u32(),
            ..ThrustCommand::default()
        }
    }

    fn settings() -> GateSettings {
        GateSettings::new(1.28e7, 0.05, 8.5e6).unwrap()
    }

    fn gate() -> CommandGate {
        CommandGate::new(settings(), None)
    }

    #[test]
    fn settings_are_checked() {
        for p in [f64::NAN, 0.0, -1.0, f64::INFINITY] {
            assert!(matches!(
                GateSettings::new(p, 0.05, 1.0),
                Err(SettingsError::PMax(_))
            ));
        }
        for t in [0.0, -1.0, f64::INFINITY, 4000.0] {
            assert!(matches!(
                GateSettings::new(1.28e7, t, 8.5e6),
                Err(SettingsError::Timeout(_))
            ));
        }
        for s in [0.0, -1.0, 1.3e7, f64::NAN] {
            assert!(matches!(
                GateSettings::new(1.28e7, 0.05, s),
                Err(SettingsError::SafeThrust { .. })
            ));
        }
        let g = settings();
        assert_eq!(
            (g.p_max_n(), g.timeout_ns(), g.safe_thrust_n()),
            (1.28e7, 50 * MS, 8.5e6)
        );
        assert_eq!(
            SettingsError::SafeThrust {
                safe_thrust_n: 0.0,
                p_max_n: 1.28e7
            }
            .to_string(),
            "safe thrust = 0 N: must be in (0, P_max = 12800000] N"
        );
    }

    #[test]
    fn new_commands_apply_old_ones_do_not() {
        let mut g = gate();
        assert_eq!(g.f_u_n(), 8.5e6);
        assert_eq!(g.offer(&cmd(0, 1e7), NOW).verdict, Verdict::NotNew);
        assert_eq!(g.offer(&cmd(1, 1e7), NOW).verdict, Verdict::Accepted);
        assert_eq!((g.f_u_n(), g.applied_seq()), (1e7, 1));
        assert_eq!(g.offer(&cmd(1, 1e7), NOW).verdict, Verdict::NotNew);
        assert_eq!(g.f_u_n(), 1e7);
        assert_eq!(g.offer(&cmd(5, 2e6), NOW).verdict, Verdict::Accepted);
        assert_eq!((g.f_u_n(), g.applied_seq()), (2e6, 5));
        assert_eq!(g.counts().applied, 2);
    }

    #[test]
    fn bad_thrust_mode_and_time_are_rejected_and_the_previous_thrust_kept() {
        let mut g = gate();
        g.offer(&cmd(1, 1e7), NOW);
        let mut seq = 1;
        let bad = |g: &mut CommandGate, c: ThrustCommand| {
            let v = g.offer(&c, NOW).verdict;
            assert!(matches!(v, Verdict::Rejected(_)), "{c:?}: {v:?}");
            assert_eq!((g.f_u_n(), g.applied_seq()), (1e7, 1));
            assert_ne!(g.status_bits() & measurement_status::COMMAND_REJECTED, 0);
        };
        for f in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -1.0, 0.0, 1.3e7] {
            seq += 1;
            bad(&mut g, cmd(seq, f));
        }
        for mode in [0, 99] {
            seq += 1;
            let mut m = cmd(seq, 1e7);
            m.mode = mode;
            bad(&mut g, m);
        }
        seq += 1;
        let mut future = cmd(seq, 1e7);
        future.t_valid_ns = NOW + 1;
        bad(&mut g, future);
        assert_eq!(g.counts().rejected, 9);
        for (k, mode) in CommandMode::ALL.iter().enumerate() {
            let mut c = cmd(seq + 1 + k as u64, 1.0);
            c.mode = mode.as_u32();
            assert_eq!(g.offer(&c, NOW).verdict, Verdict::Accepted);
        }
        assert_eq!(g.offer(&cmd(100, 1.28e7), NOW).verdict, Verdict::Accepted);
        assert_eq!(g.status_bits() & measurement_status::COMMAND_REJECTED, 0);
        assert_eq!(
            Rejection::OutOfRange {
                f_u_n: 0.0,
                p_max_n: 1.28e7
            }
            .to_string(),
            "thrust 0 N is outside (0, 12800000] N"
        );
    }

    #[test]
    fn a_seq_that_does_not_increase_is_stale() {
        let mut g = gate();
        g.offer(&cmd(10, 1e7), NOW);
        // lower seq, fresh time: a writer going backwards
        let mut c = cmd(5, 2e6);
        c.t_valid_ns = NOW;
        assert_eq!(
            g.offer(&c, NOW).verdict,
            Verdict::Rejected(Rejection::StaleSeq {
                seq: 5,
                last_seq: 10
            })
        );
        // read again: the same value is not a second rejection
        assert_eq!(g.offer(&c, NOW).verdict, Verdict::NotNew);
        // the same seq with other content is stale too
        let mut same = cmd(10, 3e6);
        same.t_valid_ns = NOW - 1;
        assert!(matches!(
            g.offer(&same, NOW).verdict,
            Verdict::Rejected(Rejection::StaleSeq { .. })
        ));
        assert_eq!(
            (g.f_u_n(), g.applied_seq(), g.counts().rejected),
            (1e7, 10, 2)
        );
        assert_eq!(g.offer(&cmd(11, 4e6), NOW).verdict, Verdict::Accepted);
    }

    #[test]
    fn schema_mismatch_is_reported_and_changes_nothing() {
        let mut g = gate();
        let mut c = cmd(1, 1e7);
        c.schema_version = 99;
        let v = g.offer(&c, NOW).verdict;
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
        assert_eq!((g.f_u_n(), g.applied_seq()), (8.5e6, 0));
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
        let mut g = CommandGate::new(settings(), Some(0));
        assert_eq!(g.poll_timeout(49 * MS), None);
        assert_eq!(g.poll_timeout(50 * MS), Some(50 * MS));
        assert!(!g.ever_commanded());
        // the first controller appears during the safe behaviour
        let c = cmd(1, 1e7);
        g.on_board_opened(&c);
        assert_eq!(g.offer(&c, 60 * MS).verdict, Verdict::Accepted);
    }

    #[test]
    fn rejected_commands_do_not_keep_the_plant_out_of_its_safe_behaviour() {
        let mut g = gate();
        assert_eq!(g.offer(&cmd(1, 1e7), MS).verdict, Verdict::Accepted);
        g.offer(&cmd(2, f64::NAN), 40 * MS);
        assert_eq!(g.poll_timeout(50 * MS), None);
        assert_eq!(g.poll_timeout(51 * MS), Some(50 * MS));
        // a rejected command does not end the safe behaviour either
        let o = g.offer(&cmd(3, -5.0), 60 * MS);
        assert!(matches!(o.verdict, Verdict::Rejected(_)));
        assert_eq!(o.resumed_after_ns, None);
        assert!(g.is_safe());
        assert_eq!(g.f_u_n(), 8.5e6);
        let s = g.status_bits();
        assert_eq!(
            s,
            measurement_status::SAFE_BEHAVIOUR | measurement_status::COMMAND_REJECTED
        );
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
        // ... but when it speaks again, it is taken back
        let mut next = cmd(101, 9.5e6);
        next.t_valid_ns = 161 * MS;
        assert_eq!(g.offer(&next, 161 * MS).verdict, Verdict::Accepted);
        g.poll_timeout(300 * MS);
        // a restarted controller's board: seq starts again at 1, written after the loss
        let mut fresh = cmd(1, 9e6);
        fresh.t_valid_ns = 310 * MS;
        g.on_board_opened(&fresh);
        let o = g.offer(&fresh, 311 * MS);
        assert_eq!(o.verdict, Verdict::Accepted);
        assert_eq!(o.resumed_after_ns, Some(11 * MS));
        assert_eq!((g.f_u_n(), g.applied_seq()), (9e6, 1));
        // a restarted controller that has not written yet (seq 0 default)
        g.poll_timeout(400 * MS);
        g.on_board_opened(&ThrustCommand::default());
        assert_eq!(
            g.offer(&ThrustCommand::default(), 401 * MS).verdict,
            Verdict::NotNew
        );
        let mut first = cmd(1, 8e6);
        first.t_valid_ns = 401 * MS;
        assert_eq!(g.offer(&first, 401 * MS).verdict, Verdict::Accepted);
    }
}
