//! The alarm and event list of the HMI: the active faults (reason, when they became
//! active, what clears them, whether an acknowledge was accepted), a bounded history of
//! safe-state entries and exits, of faults raised and cleared during a safe state and of
//! operator actions (commands, logins, logouts with user and result), and the safe-state
//! periods the plots shade.
//!
//! Pure: every input comes with its time ([`Stamp`], read by the caller from the bridge's
//! clocks); no clock, lock or I/O here. Memory is bounded: two rings (the machine's
//! alarms and the operators' actions, so a burst of commands cannot push the safe-state
//! record out) and a ring of periods.

use std::collections::VecDeque;

use shield_protocol::{ControllerTelemetry, SafeReason};

use crate::readout::STALE_AFTER_S;

/// Alarm events kept (safe state, faults).
pub const ALARM_CAPACITY: usize = 250;
/// Operator events kept (commands, logins, logouts).
pub const OPERATOR_CAPACITY: usize = 250;
/// Events kept in all: the most `GET /api/events` returns.
pub const CAPACITY: usize = ALARM_CAPACITY + OPERATOR_CAPACITY;
/// Safe-state periods kept for the plots.
pub const PERIOD_CAPACITY: usize = 256;

/// When something happened, on the bridge's clocks.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Stamp {
    /// Wall clock [ms since the Unix epoch].
    pub unix_ms: u64,
    /// Bridge time [s since bridge start], the time axis of the plots and the history.
    pub t_hmi_s: f64,
}

/// What an event is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// The controller entered its safe state.
    SafeEntered,
    /// The controller left its safe state.
    SafeLeft,
    /// A fault became active while the safe state was already in force.
    FaultRaised,
    /// A fault cleared while the safe state stays in force (another fault holds it).
    FaultCleared,
    /// Telemetry arrived again after a gap longer than the bridge's staleness limit.
    TelemetryGap,
    /// An operator command, accepted or refused.
    Command,
    /// A login, successful or not.
    Login,
    /// A logout.
    Logout,
}

impl Kind {
    /// The name in the JSON.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Kind::SafeEntered => "safe_entered",
            Kind::SafeLeft => "safe_left",
            Kind::FaultRaised => "fault_raised",
            Kind::FaultCleared => "fault_cleared",
            Kind::TelemetryGap => "telemetry_gap",
            Kind::Command => "command",
            Kind::Login => "login",
            Kind::Logout => "logout",
        }
    }

    /// True for the machine's events (the alarm ring), false for operators' actions.
    #[must_use]
    pub const fn is_alarm(self) -> bool {
        matches!(
            self,
            Kind::SafeEntered
                | Kind::SafeLeft
                | Kind::FaultRaised
                | Kind::FaultCleared
                | Kind::TelemetryGap
        )
    }
}

/// Who did what, for operator events (the fields of the audit record).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Operator {
    /// Account name.
    pub user: String,
    /// Its role ("-" when the login failed).
    pub role: String,
    /// The audit's command name (`hold`, `set_velocity`, `login`, ...).
    pub command: String,
    /// The argument as audited (`0.0008 m/s`, `from 127.0.0.1`, or empty).
    pub argument: String,
    /// The audit's result (`accepted`, `refused`, `timeout`, ...).
    pub result: String,
    /// The controller's answer (`request 7: ok`), `-` where there is none.
    pub response: String,
}

/// One entry of the history.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Number of the event, 1, 2, ... in the order they were recorded.
    pub id: u64,
    /// When the bridge recorded it.
    pub at: Stamp,
    /// Controller time of the sample that showed it [s], for the machine's events.
    pub t_s: Option<f64>,
    /// What it is.
    pub kind: Kind,
    /// What an operator reads.
    pub text: String,
    /// For operator events: who, what, and the outcome.
    pub operator: Option<Operator>,
}

/// What makes an active fault go away.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clears {
    /// Latched: waits for an operator acknowledge.
    Acknowledge,
    /// The operator's hold: waits for resume.
    Resume,
    /// Clears by itself once the cause is gone (good data again).
    ByItself,
    /// The service is stopping.
    Stop,
}

impl Clears {
    /// The name in the JSON.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Clears::Acknowledge => "acknowledge",
            Clears::Resume => "resume",
            Clears::ByItself => "by_itself",
            Clears::Stop => "stop",
        }
    }
}

/// What clears the fault of safe-reason `code`: the controller's latching rule
/// (`shield-control`'s interlock: operator hold, shutdown and an inconsistent
/// measurement always latch, the law's faults when `safety.latch_law_faults`, data
/// faults clear when good data returns; acknowledge unlatches all but the hold and the
/// shutdown).
#[must_use]
pub fn clears(code: u32, latch_law_faults: bool) -> Clears {
    match SafeReason::try_from(code) {
        Ok(SafeReason::OperatorHold) => Clears::Resume,
        Ok(SafeReason::Shutdown) => Clears::Stop,
        Ok(SafeReason::InconsistentMeasurement) => Clears::Acknowledge,
        Ok(
            SafeReason::BarrierEscape | SafeReason::NonFiniteLawOutput | SafeReason::OverrunBudget,
        ) if latch_law_faults => Clears::Acknowledge,
        _ => Clears::ByItself,
    }
}

/// The name of a safe-reason code.
fn reason_name(code: u32) -> String {
    SafeReason::try_from(code).map_or_else(
        |_| format!("unknown reason {code}"),
        |r| r.name().to_owned(),
    )
}

/// One fault that is active now.
#[derive(Debug, Clone, PartialEq)]
pub struct ActiveFault {
    /// Its safe-reason code (the bit of `active_faults`).
    pub code: u32,
    /// Its name.
    pub name: String,
    /// When the bridge first saw it active.
    pub since: Stamp,
    /// Controller time of that sample [s].
    pub since_t_s: f64,
    /// What clears it.
    pub clears: Clears,
    /// When an operator acknowledge was accepted while it was active (it then clears
    /// once the controller has its good samples).
    pub acknowledged: Option<Stamp>,
    /// True for the controller's primary reason of the safe state.
    pub primary: bool,
}

/// A period the controller spent in its safe state, on the bridge's time axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Period {
    /// Start [s, bridge time].
    pub from_t_hmi_s: f64,
    /// End [s, bridge time]; None while it lasts.
    pub to_t_hmi_s: Option<f64>,
    /// The reason at its start.
    pub reason: String,
}

/// What the previous sample showed.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Seen {
    safe: bool,
    entries: u64,
    faults: u32,
    at: Stamp,
}

/// A copy of the list for a reader.
#[derive(Debug, Clone, PartialEq)]
pub struct Listing {
    /// Changes so far (the page fetches again when it moves).
    pub rev: u64,
    /// Active faults, the primary reason first, then by the time they became active.
    pub active: Vec<ActiveFault>,
    /// The newest `limit` events of both rings, newest first.
    pub events: Vec<Event>,
    /// Safe-state periods, oldest first.
    pub periods: Vec<Period>,
    /// Events recorded since start (the rings keep the newest).
    pub recorded: u64,
}

/// The list.
#[derive(Debug)]
pub struct EventLog {
    latch_law_faults: bool,
    alarms: VecDeque<Event>,
    operators: VecDeque<Event>,
    periods: VecDeque<Period>,
    active: Vec<ActiveFault>,
    primary: u32,
    seen: Option<Seen>,
    next_id: u64,
    rev: u64,
}

impl EventLog {
    /// An empty list; `latch_law_faults` as the controller is configured
    /// (`safety.latch_law_faults`).
    #[must_use]
    pub fn new(latch_law_faults: bool) -> Self {
        Self {
            latch_law_faults,
            alarms: VecDeque::with_capacity(ALARM_CAPACITY),
            operators: VecDeque::with_capacity(OPERATOR_CAPACITY),
            periods: VecDeque::with_capacity(PERIOD_CAPACITY),
            active: Vec::new(),
            primary: 0,
            seen: None,
            next_id: 1,
            rev: 0,
        }
    }

    /// Changes so far: moves with every event and every change of the active faults.
    #[must_use]
    pub fn rev(&self) -> u64 {
        self.rev
    }

    fn push(
        &mut self,
        at: Stamp,
        t_s: Option<f64>,
        kind: Kind,
        text: String,
        operator: Option<Operator>,
    ) {
        let ev = Event {
            id: self.next_id,
            at,
            t_s,
            kind,
            text,
            operator,
        };
        self.next_id += 1;
        let (ring, cap) = if kind.is_alarm() {
            (&mut self.alarms, ALARM_CAPACITY)
        } else {
            (&mut self.operators, OPERATOR_CAPACITY)
        };
        if ring.len() >= cap {
            ring.pop_front();
        }
        ring.push_back(ev);
        self.rev += 1;
    }

    fn open_period(&mut self, from: f64, to: Option<f64>, reason: String) {
        if self.periods.len() >= PERIOD_CAPACITY {
            self.periods.pop_front();
        }
        self.periods.push_back(Period {
            from_t_hmi_s: from,
            to_t_hmi_s: to,
            reason,
        });
    }

    fn close_period(&mut self, at: f64) {
        if let Some(p) = self.periods.back_mut()
            && p.to_t_hmi_s.is_none()
        {
            p.to_t_hmi_s = Some(at);
        }
    }

    fn fault_names(mask: u32, primary: u32) -> Vec<String> {
        let mut v: Vec<u32> = (1..32).filter(|c| mask & (1 << c) != 0).collect();
        v.sort_by_key(|&c| c != primary);
        v.into_iter().map(reason_name).collect()
    }

    /// A telemetry sample received at `at`. Safe-state transitions are found from the
    /// controller's count of entries as well as its flag, so an entry it left again
    /// between two samples the bridge saw is recorded too (as a period between them).
    /// Called for every sample: without a change it only notes the sample.
    pub fn observe(&mut self, at: Stamp, t: &ControllerTelemetry) {
        let safe = t.safe != 0;
        let faults = t.active_faults & !1;
        let entries = t.safe_state_entries;
        let prev = self.seen.replace(Seen {
            safe,
            entries,
            faults,
            at,
        });
        self.note_telemetry_gap(at, t, prev);
        if prev.is_some_and(|p| {
            p.safe == safe
                && p.entries == entries
                && p.faults == faults
                && self.primary == t.safe_reason
        }) {
            return;
        }
        let primary_changed = self.primary != t.safe_reason;
        self.primary = t.safe_reason;
        let reason = reason_name(t.safe_reason);
        let names = Self::fault_names(faults, t.safe_reason).join(", ");
        let faults_text = if names.is_empty() { "none" } else { &names };
        let entered_now = match prev {
            None => self.note_first_sample(at, t, &reason, faults_text),
            Some(p) => self.note_safe_transitions(at, t, p, &reason, faults_text),
        };
        let before = prev.map_or(0, |p| p.faults);
        let changed = self.track_active_faults(at, t, before, prev.is_some(), entered_now);
        if primary_changed || changed {
            for f in &mut self.active {
                f.primary = f.code == t.safe_reason;
            }
            self.rev += 1;
        }
    }

    /// A gap longer than the staleness limit since the previous sample is an event.
    fn note_telemetry_gap(&mut self, at: Stamp, t: &ControllerTelemetry, prev: Option<Seen>) {
        let gap_s = prev.map_or(0.0, |p| at.t_hmi_s - p.at.t_hmi_s);
        if gap_s > STALE_AFTER_S {
            self.push(
                at,
                Some(t.t_s),
                Kind::TelemetryGap,
                format!("no telemetry from the controller for {gap_s:.1} s; receiving again"),
                None,
            );
        }
    }

    /// The first sample: a safe state found then is reported (and a period opened).
    /// Returns whether the safe state was entered with this sample.
    fn note_first_sample(
        &mut self,
        at: Stamp,
        t: &ControllerTelemetry,
        reason: &str,
        faults_text: &str,
    ) -> bool {
        if t.safe == 0 {
            return false;
        }
        let entries = t.safe_state_entries;
        self.push(
            at,
            Some(t.t_s),
            Kind::SafeEntered,
            // Not an entry the bridge saw (the controller starts in its safe
            // state without counting it as one).
            format!(
                "in the safe state at the first telemetry: {reason} (active faults: {faults_text}; entries: {entries})"
            ),
            None,
        );
        self.open_period(at.t_hmi_s, None, reason.to_owned());
        true
    }

    /// Entries and exits of the safe state since the previous sample `p`, those hidden
    /// between two samples included. Returns whether the safe state was entered with
    /// this sample.
    fn note_safe_transitions(
        &mut self,
        at: Stamp,
        t: &ControllerTelemetry,
        p: Seen,
        reason: &str,
        faults_text: &str,
    ) -> bool {
        let safe = t.safe != 0;
        let entries = t.safe_state_entries;
        // A smaller count: the controller restarted and counts from zero again.
        let new_entries = if entries < p.entries {
            entries
        } else {
            entries - p.entries
        };
        if p.safe && (new_entries > 0 || !safe) {
            self.push(
                at,
                Some(t.t_s),
                Kind::SafeLeft,
                "safe state left: the controller runs again".to_owned(),
                None,
            );
            self.close_period(at.t_hmi_s);
        }
        let hidden = if safe {
            new_entries.saturating_sub(1)
        } else {
            new_entries
        };
        if hidden > 0 {
            self.push(
                at,
                Some(t.t_s),
                Kind::SafeEntered,
                format!(
                    "safe state entered and left between two samples ({hidden} entr{}; last reason: {reason})",
                    if hidden == 1 { "y" } else { "ies" }
                ),
                None,
            );
            self.push(
                at,
                Some(t.t_s),
                Kind::SafeLeft,
                "safe state left: the controller runs again".to_owned(),
                None,
            );
            self.open_period(p.at.t_hmi_s, Some(at.t_hmi_s), reason.to_owned());
        }
        if safe && (new_entries > 0 || !p.safe) {
            self.push(
                at,
                Some(t.t_s),
                Kind::SafeEntered,
                format!(
                    "safe state entered: {reason} (active faults: {faults_text}; entries: {entries})"
                ),
                None,
            );
            self.open_period(at.t_hmi_s, None, reason.to_owned());
            return true;
        }
        false
    }

    /// The active fault list against the previous sample's set `before`: raised faults
    /// added, cleared ones removed, each reported while in the safe state (not on the
    /// sample that entered it; a raise not on the first sample). Returns whether the
    /// list changed.
    fn track_active_faults(
        &mut self,
        at: Stamp,
        t: &ControllerTelemetry,
        before: u32,
        had_prev: bool,
        entered_now: bool,
    ) -> bool {
        let safe = t.safe != 0;
        let faults = t.active_faults & !1;
        let mut changed = false;
        for code in 1..32u32 {
            let bit = 1u32 << code;
            if faults & bit != 0 && before & bit == 0 {
                changed = true;
                self.active.push(ActiveFault {
                    code,
                    name: reason_name(code),
                    since: at,
                    since_t_s: t.t_s,
                    clears: clears(code, self.latch_law_faults),
                    acknowledged: None,
                    primary: false,
                });
                if safe && !entered_now && had_prev {
                    self.push(
                        at,
                        Some(t.t_s),
                        Kind::FaultRaised,
                        format!("fault active: {}", reason_name(code)),
                        None,
                    );
                }
            } else if faults & bit == 0 && before & bit != 0 {
                changed = true;
                self.active.retain(|f| f.code != code);
                if safe && !entered_now {
                    self.push(
                        at,
                        Some(t.t_s),
                        Kind::FaultCleared,
                        format!("fault cleared: {}", reason_name(code)),
                        None,
                    );
                }
            }
        }
        changed
    }

    /// One audit record (a command, login or logout). An accepted acknowledge marks the
    /// active faults it unlatches as acknowledged.
    pub fn operator(&mut self, at: Stamp, op: Operator) {
        let kind = match op.command.as_str() {
            "login" => Kind::Login,
            "logout" => Kind::Logout,
            _ => Kind::Command,
        };
        let what = match (op.command.as_str(), op.argument.strip_suffix(" m/s")) {
            ("set_velocity", Some(v)) => match v.trim().parse::<f64>() {
                Ok(v) => format!("set velocity {:.3} mm/s", v * 1000.0),
                Err(_) => format!("set velocity {}", op.argument),
            },
            ("set_velocity", None) => "set velocity".to_owned(),
            ("unknown", _) => "command (not understood)".to_owned(),
            ("login", _) if !op.argument.is_empty() => format!("log in {}", op.argument),
            ("login", _) => "log in".to_owned(),
            ("logout", _) => "log out".to_owned(),
            (c, _) => c.to_owned(),
        };
        // The controller's answer without the request id ("request N: ok"); the id
        // stays in `operator.response`.
        let answer = op
            .response
            .split_once(": ")
            .map_or(op.response.as_str(), |(_, a)| a);
        let outcome = match answer {
            "-" | "" | "ok" => op.result.clone(),
            a => format!("{} ({a})", op.result),
        };
        if op.command == "acknowledge" && op.result == "accepted" {
            for f in &mut self.active {
                if f.clears == Clears::Acknowledge && f.acknowledged.is_none() {
                    f.acknowledged = Some(at);
                }
            }
        }
        self.push(at, None, kind, format!("{what} · {outcome}"), Some(op));
    }

    /// The active faults, the newest `limit` events (newest first) and the periods.
    #[must_use]
    pub fn copy(&self, limit: usize) -> Listing {
        let mut active = self.active.clone();
        active.sort_by(|a, b| {
            b.primary
                .cmp(&a.primary)
                .then(a.since.t_hmi_s.total_cmp(&b.since.t_hmi_s))
        });
        // Merge the two rings newest first (both are in id order).
        let mut events = Vec::with_capacity(limit.min(self.alarms.len() + self.operators.len()));
        let (mut a, mut o) = (
            self.alarms.iter().rev().peekable(),
            self.operators.iter().rev().peekable(),
        );
        while events.len() < limit {
            let next = match (a.peek(), o.peek()) {
                (Some(x), Some(y)) => {
                    if x.id > y.id {
                        a.next()
                    } else {
                        o.next()
                    }
                }
                (Some(_), None) => a.next(),
                (None, Some(_)) => o.next(),
                (None, None) => None,
            };
            match next {
                Some(e) => events.push(e.clone()),
                None => break,
            }
        }
        Listing {
            rev: self.rev,
            active,
            events,
            periods: self.periods.iter().cloned().collect(),
            recorded: self.next_id - 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(t: f64) -> Stamp {
        Stamp {
            unix_ms: 1_700_000_000_000 + (t * 1000.0) as u64,
            t_hmi_s: t,
        }
    }

    fn sample(
        safe: bool,
        entries: u64,
        reason: SafeReason,
        faults: &[SafeReason],
    ) -> ControllerTelemetry {
        ControllerTelemetry {
            safe: u32::from(safe),
            safe_state_entries: entries,
            safe_reason: reason.as_u32(),
            active_faults: faults.iter().fold(0, |m, f| m | (1 << f.as_u32())),
            t_s: 1.0,
            ..Default::default()
        }
    }

    /// The telemetry as the bridge receives it: `t` at bridge time `t_hmi_s`, and
    /// before it the previous sample repeated every 0.25 s (the controller publishes
    /// continuously; only a silent controller leaves a gap).
    fn feed(l: &mut EventLog, t_hmi_s: f64, t: &ControllerTelemetry) {
        if let Some(p) = l.seen {
            let same = ControllerTelemetry {
                safe: u32::from(p.safe),
                safe_state_entries: p.entries,
                safe_reason: l.primary,
                active_faults: p.faults,
                ..*t
            };
            let mut tt = p.at.t_hmi_s + 0.25;
            while tt < t_hmi_s {
                l.observe(at(tt), &same);
                tt += 0.25;
            }
        }
        l.observe(at(t_hmi_s), t);
    }

    fn kinds(log: &EventLog) -> Vec<Kind> {
        let mut v: Vec<Kind> = log.copy(1000).events.iter().map(|e| e.kind).collect();
        v.reverse();
        v
    }

    fn op(command: &str, argument: &str, result: &str) -> Operator {
        Operator {
            user: "anna".into(),
            role: "operator".into(),
            command: command.into(),
            argument: argument.into(),
            result: result.into(),
            response: "request 7: ok".into(),
        }
    }

    const HOLD: SafeReason = SafeReason::OperatorHold;

    #[test]
    fn entry_and_exit_with_a_period() {
        let mut l = EventLog::new(true);
        feed(&mut l, 1.0, &sample(false, 0, SafeReason::None, &[]));
        assert!(l.copy(10).events.is_empty());
        feed(&mut l, 2.0, &sample(true, 1, HOLD, &[HOLD]));
        feed(&mut l, 2.5, &sample(true, 1, HOLD, &[HOLD]));
        let c = l.copy(10);
        assert_eq!(c.active.len(), 1);
        assert_eq!(c.active[0].clears, Clears::Resume);
        assert_eq!(c.active[0].since, at(2.0));
        assert!(c.active[0].primary);
        feed(&mut l, 3.0, &sample(false, 1, HOLD, &[]));
        assert_eq!(kinds(&l), [Kind::SafeEntered, Kind::SafeLeft]);
        let c = l.copy(10);
        assert!(c.active.is_empty());
        assert_eq!(
            c.periods,
            [Period {
                from_t_hmi_s: 2.0,
                to_t_hmi_s: Some(3.0),
                reason: "operator hold".into()
            }]
        );
        assert!(
            c.events[1].text.contains("operator hold"),
            "{}",
            c.events[1].text
        );
        assert_eq!(c.events[0].t_s, Some(1.0));
    }

    #[test]
    fn an_entry_left_between_two_samples_is_recorded() {
        let mut l = EventLog::new(true);
        feed(&mut l, 1.0, &sample(false, 3, SafeReason::None, &[]));
        feed(
            &mut l,
            1.05,
            &sample(false, 4, SafeReason::StaleMeasurement, &[]),
        );
        assert_eq!(kinds(&l), [Kind::SafeEntered, Kind::SafeLeft]);
        let c = l.copy(10);
        assert_eq!(c.periods.len(), 1);
        assert_eq!(c.periods[0].from_t_hmi_s, 1.0);
        assert_eq!(c.periods[0].to_t_hmi_s, Some(1.05));
        // Left and entered again between two samples: exit, then the new entry.
        feed(&mut l, 2.0, &sample(true, 5, HOLD, &[HOLD]));
        feed(&mut l, 2.1, &sample(true, 6, HOLD, &[HOLD]));
        assert_eq!(
            kinds(&l)[2..],
            [Kind::SafeEntered, Kind::SafeLeft, Kind::SafeEntered]
        );
        let p = &l.copy(10).periods;
        assert_eq!(p.len(), 3);
        assert_eq!(p[1].to_t_hmi_s, Some(2.1));
        assert_eq!(p[2].to_t_hmi_s, None);
    }

    #[test]
    fn the_first_sample_reports_a_safe_state_it_finds() {
        let mut l = EventLog::new(true);
        feed(
            &mut l,
            0.1,
            &sample(true, 0, SafeReason::Startup, &[SafeReason::Startup]),
        );
        assert_eq!(kinds(&l), [Kind::SafeEntered]);
        assert_eq!(l.copy(1).active[0].clears, Clears::ByItself);
        let text = &l.copy(1).events[0].text;
        assert_eq!(
            text,
            "in the safe state at the first telemetry: startup (waiting for valid measurements) \
             (active faults: startup (waiting for valid measurements); entries: 0)"
        );
    }

    #[test]
    fn faults_during_a_safe_state_and_acknowledge() {
        let mut l = EventLog::new(true);
        feed(&mut l, 1.0, &sample(true, 1, HOLD, &[HOLD]));
        let esc = SafeReason::BarrierEscape;
        feed(&mut l, 2.0, &sample(true, 1, HOLD, &[HOLD, esc]));
        let c = l.copy(10);
        let f = c.active.iter().find(|f| f.code == esc.as_u32()).unwrap();
        assert_eq!(f.clears, Clears::Acknowledge);
        assert_eq!(f.since, at(2.0));
        assert_eq!(c.active[0].code, HOLD.as_u32(), "the primary reason first");
        l.operator(at(3.0), op("acknowledge", "", "accepted"));
        let c = l.copy(10);
        let f = c.active.iter().find(|f| f.code == esc.as_u32()).unwrap();
        assert_eq!(f.acknowledged, Some(at(3.0)));
        assert_eq!(c.active[0].acknowledged, None, "a hold is not acknowledged");
        feed(&mut l, 4.0, &sample(true, 1, HOLD, &[HOLD]));
        assert_eq!(
            kinds(&l),
            [
                Kind::SafeEntered,
                Kind::FaultRaised,
                Kind::Command,
                Kind::FaultCleared
            ]
        );
        // Without the law-fault latch a barrier escape clears by itself.
        assert_eq!(clears(esc.as_u32(), false), Clears::ByItself);
        assert_eq!(
            clears(SafeReason::InconsistentMeasurement.as_u32(), false),
            Clears::Acknowledge
        );
        assert_eq!(clears(SafeReason::Shutdown.as_u32(), true), Clears::Stop);
    }

    #[test]
    fn operator_events_carry_user_result_and_a_readable_text() {
        let mut l = EventLog::new(true);
        l.operator(at(1.0), op("set_velocity", "0.0008 m/s", "accepted"));
        l.operator(
            at(2.0),
            Operator {
                response: "-".into(),
                ..op("login", "from 127.0.0.1", "accepted")
            },
        );
        l.operator(
            at(3.0),
            Operator {
                response: "request 8: rejected in safe state".into(),
                ..op("resume", "", "refused")
            },
        );
        l.operator(
            at(4.0),
            Operator {
                response: "request 9: the controller did not answer within 1 s".into(),
                ..op("hold", "", "timeout")
            },
        );
        l.operator(
            at(5.0),
            Operator {
                response: "-".into(),
                ..op("logout", "", "accepted")
            },
        );
        let c = l.copy(10);
        let texts: Vec<&str> = c.events.iter().map(|e| e.text.as_str()).collect();
        assert_eq!(
            texts,
            [
                "log out · accepted",
                "hold · timeout (the controller did not answer within 1 s)",
                "resume · refused (rejected in safe state)",
                "log in from 127.0.0.1 · accepted",
                "set velocity 0.800 mm/s · accepted",
            ]
        );
        let kinds: Vec<Kind> = c.events.iter().map(|e| e.kind).collect();
        assert_eq!(
            kinds,
            [
                Kind::Logout,
                Kind::Command,
                Kind::Command,
                Kind::Login,
                Kind::Command
            ]
        );
        let o = c.events[4].operator.as_ref().unwrap();
        assert_eq!((o.user.as_str(), o.role.as_str()), ("anna", "operator"));
        assert_eq!(o.response, "request 7: ok", "the full answer is kept");
        assert_eq!(c.events[4].at, at(1.0));
        assert_eq!(
            c.events[4].t_s, None,
            "operator events have no controller time"
        );
        assert!(
            c.events.iter().all(|e| !e.kind.is_alarm()),
            "operator events are not alarms"
        );
    }

    #[test]
    fn a_refused_acknowledge_leaves_the_fault_unacknowledged() {
        let mut l = EventLog::new(true);
        let esc = SafeReason::BarrierEscape;
        feed(&mut l, 1.0, &sample(true, 1, esc, &[esc]));
        l.operator(
            at(2.0),
            Operator {
                response: "request 3: safe-state cause still present".into(),
                ..op("acknowledge", "", "refused")
            },
        );
        assert_eq!(l.copy(10).active[0].acknowledged, None);
        l.operator(at(3.0), op("acknowledge", "", "accepted"));
        assert_eq!(l.copy(10).active[0].acknowledged, Some(at(3.0)));
        // A later accepted acknowledge keeps the time of the first.
        l.operator(at(4.0), op("acknowledge", "", "accepted"));
        assert_eq!(l.copy(10).active[0].acknowledged, Some(at(3.0)));
        // A fault that clears by itself is never marked.
        let mut m = EventLog::new(false);
        feed(&mut m, 1.0, &sample(true, 1, esc, &[esc]));
        m.operator(at(2.0), op("acknowledge", "", "accepted"));
        let a = &m.copy(1).active[0];
        assert_eq!((a.clears, a.acknowledged), (Clears::ByItself, None));
    }

    #[test]
    fn an_unchanged_sample_changes_nothing() {
        let mut l = EventLog::new(true);
        feed(&mut l, 1.0, &sample(true, 1, HOLD, &[HOLD]));
        let rev = l.rev();
        let before = l.copy(100);
        for i in 0..1000 {
            feed(
                &mut l,
                1.0 + f64::from(i) * 1e-3,
                &sample(true, 1, HOLD, &[HOLD]),
            );
        }
        assert_eq!(l.rev(), rev);
        assert_eq!(l.copy(100).events, before.events);
        assert_eq!(l.copy(100).active, before.active);
    }

    #[test]
    fn a_gap_in_the_telemetry_is_an_event() {
        let mut l = EventLog::new(true);
        l.observe(at(1.0), &sample(false, 0, SafeReason::None, &[]));
        l.observe(
            at(1.0 + STALE_AFTER_S * 0.9),
            &sample(false, 0, SafeReason::None, &[]),
        );
        assert!(l.copy(10).events.is_empty(), "within the staleness limit");
        l.observe(at(4.5), &sample(false, 0, SafeReason::None, &[]));
        let c = l.copy(10);
        assert_eq!(c.events.len(), 1);
        assert_eq!(c.events[0].kind, Kind::TelemetryGap);
        assert!(c.events[0].kind.is_alarm());
        assert!(c.events[0].text.contains("3.0 s"), "{}", c.events[0].text);
    }

    #[test]
    fn every_latching_rule_of_the_controller() {
        for &r in SafeReason::ALL {
            let code = r.as_u32();
            let want = match r {
                SafeReason::OperatorHold => Clears::Resume,
                SafeReason::Shutdown => Clears::Stop,
                SafeReason::InconsistentMeasurement => Clears::Acknowledge,
                SafeReason::BarrierEscape
                | SafeReason::NonFiniteLawOutput
                | SafeReason::OverrunBudget => Clears::Acknowledge,
                _ => Clears::ByItself,
            };
            assert_eq!(clears(code, true), want, "{r:?}");
        }
        assert_eq!(clears(99, true), Clears::ByItself, "an unknown code");
        assert_eq!(reason_name(99), "unknown reason 99");
    }

    #[test]
    fn bounded_newest_first_and_commands_do_not_push_out_alarms() {
        let mut l = EventLog::new(true);
        feed(&mut l, 0.0, &sample(false, 0, SafeReason::None, &[]));
        feed(&mut l, 0.5, &sample(true, 1, HOLD, &[HOLD]));
        for i in 0..10 * OPERATOR_CAPACITY {
            l.operator(at(1.0 + i as f64), op("hold", "", "rate_limited"));
        }
        // Left (the count stays), entered again (it counts one more): two events a pair.
        for i in 0..2 * ALARM_CAPACITY as u64 {
            let safe = i % 2 == 1;
            let entries = if safe { 2 + i / 2 } else { 1 + i / 2 };
            feed(
                &mut l,
                1e5 + i as f64,
                &sample(safe, entries, HOLD, if safe { &[HOLD] } else { &[] }),
            );
        }
        let c = l.copy(usize::MAX);
        assert_eq!(c.events.len(), ALARM_CAPACITY + OPERATOR_CAPACITY);
        assert!(
            c.events.windows(2).all(|w| w[0].id > w[1].id),
            "newest first"
        );
        assert!(c.periods.len() <= PERIOD_CAPACITY);
        assert_eq!(l.copy(3).events.len(), 3);
        assert_eq!(
            c.recorded,
            (10 * OPERATOR_CAPACITY + 1 + 2 * ALARM_CAPACITY) as u64
        );
        // The operator flood did not evict the first safe-state entry's ring neighbours:
        // the alarm ring holds only alarms.
        assert_eq!(
            c.events.iter().filter(|e| e.kind.is_alarm()).count(),
            ALARM_CAPACITY
        );
    }

    #[test]
    fn a_controller_restart_counts_from_zero() {
        let mut l = EventLog::new(true);
        feed(&mut l, 1.0, &sample(false, 7, SafeReason::None, &[]));
        feed(
            &mut l,
            2.0,
            &sample(true, 1, SafeReason::Startup, &[SafeReason::Startup]),
        );
        assert_eq!(kinds(&l), [Kind::SafeEntered]);
    }
}

/// Fingerprint of `EventLog::observe` over a scripted run (first sample in the safe
/// state, faults raised and cleared while safe, leaving, entries hidden between
/// samples, a primary change alone, a telemetry gap, a controller restart). The expected
/// text in `testdata/events_observe_latch_*.txt` (the whole log after every sample) was computed
/// from `observe` as it stood before it was cut into named steps; it changes only on an
/// intended change of the event list.
#[cfg(test)]
mod observe_golden_tests {
    use super::*;

    fn sample(
        safe: bool,
        reason: SafeReason,
        faults: &[SafeReason],
        entries: u64,
    ) -> ControllerTelemetry {
        ControllerTelemetry {
            safe: u32::from(safe),
            safe_reason: reason.as_u32(),
            active_faults: faults.iter().fold(0, |b, c| b | 1 << c.as_u32()),
            safe_state_entries: entries,
            ..Default::default()
        }
    }

    #[test]
    fn a_scripted_run_matches_the_golden_log() {
        use SafeReason as R;
        let script = [
            (0.0, sample(true, R::OperatorHold, &[R::OperatorHold], 0)),
            (
                0.1,
                sample(
                    true,
                    R::OperatorHold,
                    &[R::OperatorHold, R::StaleMeasurement],
                    0,
                ),
            ),
            (
                0.2,
                sample(true, R::StaleMeasurement, &[R::StaleMeasurement], 0),
            ),
            (0.3, sample(false, R::None, &[], 0)),
            (0.4, sample(false, R::None, &[], 0)),
            (0.5, sample(false, R::None, &[], 2)),
            (
                0.6,
                sample(
                    true,
                    R::BarrierEscape,
                    &[R::BarrierEscape, R::OverrunBudget],
                    5,
                ),
            ),
            (
                0.7,
                sample(
                    true,
                    R::OverrunBudget,
                    &[R::BarrierEscape, R::OverrunBudget],
                    5,
                ),
            ),
            (3.0, sample(true, R::OverrunBudget, &[R::OverrunBudget], 5)),
            (3.1, sample(false, R::None, &[], 5)),
            (3.2, sample(true, R::OperatorHold, &[R::OperatorHold], 1)),
            (3.3, sample(true, R::OperatorHold, &[R::OperatorHold], 1)),
            (3.4, sample(false, R::None, &[], 1)),
        ];
        for latch in [false, true] {
            let mut log = EventLog::new(latch);
            let mut text = String::new();
            for (i, (t_hmi_s, t)) in script.iter().enumerate() {
                let at = Stamp {
                    unix_ms: 1_700_000_000_000 + i as u64 * 100,
                    t_hmi_s: *t_hmi_s,
                };
                let t = ControllerTelemetry {
                    t_s: *t_hmi_s + 10.0,
                    ..*t
                };
                log.observe(at, &t);
                text.push_str(&format!("{i}: {log:?}\n"));
            }
            let path = format!("testdata/events_observe_latch_{latch}.txt");
            if let Ok(dir) = std::env::var("HMI_WRITE_EVENTS_GOLDEN") {
                std::fs::write(format!("{dir}/{path}"), &text).unwrap();
            }
            let golden = if latch {
                include_str!("testdata/events_observe_latch_true.txt")
            } else {
                include_str!("testdata/events_observe_latch_false.txt")
            };
            assert_eq!(text, golden, "{path}");
        }
    }
}
