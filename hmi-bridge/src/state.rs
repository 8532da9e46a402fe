//! The shared snapshot between the iceoryx2 thread (writer) and the web side (readers):
//! the newest telemetry sample, the decimated history ring, the command and login
//! counters and the alarm and event list ([`crate::events`]).
//!
//! One `Mutex` guards it. The writer holds it for one sample update (a few hundred ns); the
//! readers copy what they need under the lock and format outside it, so neither side ever
//! waits long. The controller never sees this lock: it only writes shared memory.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::time::Instant;

use shield_protocol::ControllerTelemetry;

use crate::events::{self, EventLog, Operator, Stamp};
use crate::readout::{STALE_AFTER_S, barrier_ratio};

/// Most history points ever kept, whatever the config asks (~100 MB at 104 B each).
pub const MAX_HISTORY_POINTS: usize = 1_000_000;

/// Fixed settings of this bridge, known at start-up.
#[derive(Debug, Clone)]
pub struct Settings {
    /// History kept [s].
    pub history_s: f64,
    /// History sample rate [Hz].
    pub history_rate_hz: f64,
    /// Largest velocity an operator may command, V_max [m/s].
    pub velocity_max_mps: f64,
    /// iceoryx2 prefix tag in use.
    pub ipc_prefix: String,
    /// `safety.latch_law_faults`: the controller's law faults wait for an acknowledge.
    pub latch_law_faults: bool,
    /// `safety.action`: what the controller does with the thrust on a fault (`hold`
    /// or `ramp`); an operator HOLD always stops the advance.
    pub fault_action: String,
    /// `safety.stop_rate_n_per_s`: an operator HOLD ramps the thrust to the standstill
    /// thrust at this rate [N/s].
    pub stop_rate_n_per_s: f64,
}

/// The newest telemetry sample and when this bridge received it.
#[derive(Debug, Clone, Copy)]
pub struct Latest {
    /// The sample as published by the controller.
    pub tel: ControllerTelemetry,
    /// Receipt time on the bridge's clock [s since bridge start].
    pub rx_t_hmi_s: f64,
}

/// One decimated history point (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HistPoint {
    /// Receipt time [s since bridge start]; monotonic across controller restarts.
    pub t_hmi_s: f64,
    /// Controller time [s since controller start].
    pub t_s: f64,
    /// Telemetry sequence number.
    pub seq: u64,
    /// Position [m].
    pub x1_m: f64,
    /// Reference position [m].
    pub x1d_m: f64,
    /// Velocity [m/s].
    pub x2_mps: f64,
    /// Reference velocity [m/s].
    pub x2d_mps: f64,
    /// Actuated thrust [N].
    pub f_u_n: f64,
    /// Maximum admissible thrust [N].
    pub p_max_n: f64,
    /// |eta2| / kb2 [-].
    pub barrier_ratio: f64,
    /// Wake-up latency of the cycle [ns].
    pub wake_latency_ns: u64,
    /// Velocity setpoint [m/s].
    pub v_set_mps: f64,
    /// 1 in a safe state.
    pub safe: u32,
    /// Command mode code.
    pub mode: u32,
}

impl HistPoint {
    fn from_sample(t_hmi_s: f64, t: &ControllerTelemetry) -> Self {
        Self {
            t_hmi_s,
            t_s: t.t_s,
            seq: t.seq,
            x1_m: t.x1_m,
            x1d_m: t.x1d_m,
            x2_mps: t.x2_mps,
            x2d_mps: t.x2d_mps,
            f_u_n: t.f_u_n,
            p_max_n: t.p_max_n,
            barrier_ratio: barrier_ratio(t),
            wake_latency_ns: t.wake_latency_ns,
            v_set_mps: t.v_set_mps,
            safe: u32::from(t.safe != 0),
            mode: t.mode,
        }
    }
}

/// Bounded FIFO of history points, decimated to the configured rate.
#[derive(Debug)]
pub struct History {
    points: VecDeque<HistPoint>,
    capacity: usize,
    period_s: f64,
    next_due_s: f64,
}

impl History {
    /// A ring holding `seconds` at `rate_hz` (capped at [`MAX_HISTORY_POINTS`]).
    #[must_use]
    pub fn new(seconds: f64, rate_hz: f64) -> Self {
        let wanted = (seconds * rate_hz).ceil().max(1.0);
        let capacity = if wanted >= MAX_HISTORY_POINTS as f64 {
            MAX_HISTORY_POINTS
        } else {
            wanted as usize + 1
        };
        Self {
            // Grows on demand: a long history does not cost memory before it has data.
            points: VecDeque::with_capacity(capacity.min(16_384)),
            capacity,
            period_s: 1.0 / rate_hz,
            next_due_s: f64::NEG_INFINITY,
        }
    }

    /// Ring capacity in points.
    #[must_use]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Offers a sample received at `t_s`; kept if the decimation period has passed.
    pub fn offer(&mut self, p: HistPoint) {
        if p.t_hmi_s < self.next_due_s {
            return;
        }
        // Fixed grid while samples come in on time; restart the grid after a gap.
        let next = self.next_due_s + self.period_s;
        self.next_due_s = if next > p.t_hmi_s {
            next
        } else {
            p.t_hmi_s + self.period_s
        };
        if self.points.len() >= self.capacity {
            self.points.pop_front();
        }
        self.points.push_back(p);
    }

    /// Copies the points received in the last `seconds` before `now_s`.
    #[must_use]
    pub fn tail(&self, now_s: f64, seconds: f64) -> Vec<HistPoint> {
        let from = now_s - seconds;
        let start = self.points.partition_point(|p| p.t_hmi_s < from);
        self.points.range(start..).copied().collect()
    }

    /// Number of points held.
    #[must_use]
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when no point is held.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Outcome classes of `POST /api/command`, the `result` label of
/// `shield_hmi_commands_total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandResult {
    /// Forwarded and accepted by the controller.
    Accepted,
    /// Forwarded and refused by the controller.
    Refused,
    /// No controller answered.
    Timeout,
    /// Not logged in, or an expired, logged-out or unknown token.
    Unauthorized,
    /// Writes disabled (no account), or a role that may not command.
    Forbidden,
    /// Malformed or out-of-range request.
    BadRequest,
    /// Body above the limit.
    TooLarge,
    /// Rate limit hit.
    RateLimited,
    /// Internal failure (IPC unavailable).
    Error,
}

impl CommandResult {
    /// Every result, in label order.
    pub const ALL: [CommandResult; 9] = [
        CommandResult::Accepted,
        CommandResult::Refused,
        CommandResult::Timeout,
        CommandResult::Unauthorized,
        CommandResult::Forbidden,
        CommandResult::BadRequest,
        CommandResult::TooLarge,
        CommandResult::RateLimited,
        CommandResult::Error,
    ];

    /// Label value.
    #[must_use]
    pub const fn label(self) -> &'static str {
        match self {
            CommandResult::Accepted => "accepted",
            CommandResult::Refused => "refused",
            CommandResult::Timeout => "timeout",
            CommandResult::Unauthorized => "unauthorized",
            CommandResult::Forbidden => "forbidden",
            CommandResult::BadRequest => "bad_request",
            CommandResult::TooLarge => "too_large",
            CommandResult::RateLimited => "rate_limited",
            CommandResult::Error => "error",
        }
    }
}

/// The `command` label of `shield_hmi_commands_total` and of the audit log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandLabel {
    /// Operator hold.
    Hold,
    /// Resume after a hold.
    Resume,
    /// New velocity setpoint.
    SetVelocity,
    /// Acknowledge latched faults.
    Acknowledge,
    /// Not known (refused before the body was read, or not parseable).
    Unknown,
}

impl CommandLabel {
    /// Every label, in counter order.
    pub const ALL: [CommandLabel; 5] = [
        CommandLabel::Hold,
        CommandLabel::Resume,
        CommandLabel::SetVelocity,
        CommandLabel::Acknowledge,
        CommandLabel::Unknown,
    ];

    /// Label value.
    #[must_use]
    pub const fn label(self) -> &'static str {
        match self {
            CommandLabel::Hold => "hold",
            CommandLabel::Resume => "resume",
            CommandLabel::SetVelocity => "set_velocity",
            CommandLabel::Acknowledge => "acknowledge",
            CommandLabel::Unknown => "unknown",
        }
    }
}

/// Outcome of `POST /api/login`, the `result` label of `shield_hmi_logins_total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoginResult {
    /// Logged in.
    Success,
    /// Wrong user name or password.
    Failed,
    /// Too many failures for the user or the address.
    RateLimited,
    /// No account exists.
    Disabled,
}

impl LoginResult {
    /// Every result, in counter order.
    pub const ALL: [LoginResult; 4] = [
        LoginResult::Success,
        LoginResult::Failed,
        LoginResult::RateLimited,
        LoginResult::Disabled,
    ];

    /// Label value.
    #[must_use]
    pub const fn label(self) -> &'static str {
        match self {
            LoginResult::Success => "success",
            LoginResult::Failed => "failed",
            LoginResult::RateLimited => "rate_limited",
            LoginResult::Disabled => "disabled",
        }
    }
}

/// Command counters: `[command][result]`.
pub type CommandCounts = [[u64; CommandResult::ALL.len()]; CommandLabel::ALL.len()];

/// Everything under the lock.
#[derive(Debug)]
pub struct Inner {
    /// Newest sample, None before the first one.
    pub latest: Option<Latest>,
    /// Distinct samples received since start.
    pub samples_received: u64,
    /// Samples dropped because of a different schema version.
    pub schema_rejected: u64,
    /// Decimated history.
    pub history: History,
    /// The iceoryx2 telemetry subscriber is currently open.
    pub subscriber_open: bool,
    /// Times the subscriber was (re-)created.
    pub subscriber_opens: u64,
}

/// The shared state.
#[derive(Debug)]
pub struct Shared {
    inner: Mutex<Inner>,
    /// Bridge start (time base of `t_hmi_s`).
    pub start: Instant,
    /// Fixed settings.
    pub settings: Settings,
    commands: [[AtomicU64; CommandResult::ALL.len()]; CommandLabel::ALL.len()],
    logins: [AtomicU64; LoginResult::ALL.len()],
    /// The MQTT publisher's counters, when it runs.
    pub mqtt: std::sync::OnceLock<std::sync::Arc<crate::mqtt_stats::Stats>>,
    /// The alarm and event list (its own lock: the sample path takes it only after
    /// releasing the snapshot's).
    events: Mutex<EventLog>,
    /// [`EventLog::rev`], readable without the list's lock.
    events_rev: AtomicU64,
}

/// What a reader copies out under the lock (no history).
#[derive(Debug, Clone, Copy)]
pub struct Snapshot {
    /// Bridge time at the copy [s since start].
    pub now_s: f64,
    /// Newest sample.
    pub latest: Option<Latest>,
    /// Distinct samples received.
    pub samples_received: u64,
    /// Samples rejected for their schema version.
    pub schema_rejected: u64,
    /// Subscriber open.
    pub subscriber_open: bool,
    /// Wall clock at the copy [ms since the Unix epoch].
    pub unix_ms: u64,
    /// Revision of the alarm and event list.
    pub events_rev: u64,
}

impl Snapshot {
    /// Seconds since the newest sample arrived; None before the first.
    #[must_use]
    pub fn data_age_s(&self) -> Option<f64> {
        self.latest.map(|l| (self.now_s - l.rx_t_hmi_s).max(0.0))
    }

    /// Telemetry arrived within [`STALE_AFTER_S`].
    #[must_use]
    pub fn connected(&self) -> bool {
        self.data_age_s().is_some_and(|a| a <= STALE_AFTER_S)
    }
}

impl Shared {
    /// Empty state.
    #[must_use]
    pub fn new(settings: Settings) -> Self {
        let history = History::new(settings.history_s, settings.history_rate_hz);
        Self {
            inner: Mutex::new(Inner {
                latest: None,
                samples_received: 0,
                schema_rejected: 0,
                history,
                subscriber_open: false,
                subscriber_opens: 0,
            }),
            start: Instant::now(),
            events: Mutex::new(EventLog::new(settings.latch_law_faults)),
            events_rev: AtomicU64::new(0),
            settings,
            commands: Default::default(),
            logins: Default::default(),
            mqtt: std::sync::OnceLock::new(),
        }
    }

    /// Now on the bridge's clocks: the wall clock and the bridge time.
    #[must_use]
    pub fn stamp(&self) -> Stamp {
        Stamp {
            unix_ms: unix_ms_now(),
            t_hmi_s: self.now_s(),
        }
    }

    fn event_log(&self) -> MutexGuard<'_, EventLog> {
        self.events
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Records an audit record (command, login, logout) in the event list.
    pub fn log_operator(&self, op: Operator) {
        let at = self.stamp();
        let mut l = self.event_log();
        l.operator(at, op);
        self.events_rev.store(l.rev(), Ordering::Relaxed);
    }

    /// A copy of the alarm and event list with the newest `limit` events.
    #[must_use]
    pub fn events(&self, limit: usize) -> events::Listing {
        self.event_log().copy(limit)
    }

    /// Bridge time [s since start].
    #[must_use]
    pub fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// The lock; a panic of another holder does not make the data unusable.
    pub fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Records a sample; returns false if it repeats the newest one (same seq and time,
    /// as a re-created subscriber receives the last sample again from the history).
    pub fn record(&self, tel: &ControllerTelemetry) -> bool {
        let now = self.now_s();
        let mut g = self.lock();
        if let Some(l) = &g.latest
            && l.tel.seq == tel.seq
            && l.tel.t_valid_ns == tel.t_valid_ns
        {
            return false;
        }
        g.latest = Some(Latest {
            tel: *tel,
            rx_t_hmi_s: now,
        });
        g.samples_received += 1;
        g.history.offer(HistPoint::from_sample(now, tel));
        drop(g);
        let at = Stamp {
            unix_ms: unix_ms_now(),
            t_hmi_s: now,
        };
        let mut l = self.event_log();
        l.observe(at, tel);
        self.events_rev.store(l.rev(), Ordering::Relaxed);
        true
    }

    /// Copies the small part of the state.
    #[must_use]
    pub fn snapshot(&self) -> Snapshot {
        let g = self.lock();
        Snapshot {
            now_s: self.now_s(),
            latest: g.latest,
            samples_received: g.samples_received,
            schema_rejected: g.schema_rejected,
            subscriber_open: g.subscriber_open,
            unix_ms: unix_ms_now(),
            events_rev: self.events_rev.load(Ordering::Relaxed),
        }
    }

    /// Copies the history of the last `seconds` (clamped to what is kept).
    #[must_use]
    pub fn history(&self, seconds: f64) -> (f64, Vec<HistPoint>) {
        let g = self.lock();
        let now = self.now_s();
        (now, g.history.tail(now, seconds))
    }

    /// Counts a command outcome.
    pub fn count_command(&self, c: CommandLabel, r: CommandResult) {
        let i = CommandResult::ALL
            .iter()
            .position(|x| *x == r)
            .unwrap_or(CommandResult::ALL.len() - 1);
        let j = CommandLabel::ALL
            .iter()
            .position(|x| *x == c)
            .unwrap_or(CommandLabel::ALL.len() - 1);
        self.commands[j][i].fetch_add(1, Ordering::Relaxed);
    }

    /// Command outcome counters, `[command][result]` in [`CommandLabel::ALL`] and
    /// [`CommandResult::ALL`] order.
    #[must_use]
    pub fn command_counts(&self) -> CommandCounts {
        std::array::from_fn(|j| {
            std::array::from_fn(|i| self.commands[j][i].load(Ordering::Relaxed))
        })
    }

    /// Counts a login outcome.
    pub fn count_login(&self, r: LoginResult) {
        let i = LoginResult::ALL.iter().position(|x| *x == r).unwrap_or(0);
        self.logins[i].fetch_add(1, Ordering::Relaxed);
    }

    /// Login outcome counters, in [`LoginResult::ALL`] order.
    #[must_use]
    pub fn login_counts(&self) -> [u64; LoginResult::ALL.len()] {
        std::array::from_fn(|i| self.logins[i].load(Ordering::Relaxed))
    }
}

/// The wall clock [ms since the Unix epoch] (0 if it is set before 1970).
#[must_use]
pub fn unix_ms_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(t: f64) -> HistPoint {
        HistPoint::from_sample(t, &ControllerTelemetry::default())
    }

    #[test]
    fn history_decimates_and_is_bounded() {
        let mut h = History::new(10.0, 20.0);
        // 1 kHz input for 20 s.
        for i in 0..20_000 {
            h.offer(point(f64::from(i) * 1e-3));
        }
        assert!(h.len() <= h.capacity());
        assert!(h.len() >= 199, "{}", h.len());
        let tail = h.tail(20.0, 1.0);
        assert!((19..=21).contains(&tail.len()), "{}", tail.len());
    }

    #[test]
    fn record_dedupes_repeated_sample() {
        let s = Shared::new(Settings {
            history_s: 10.0,
            history_rate_hz: 10.0,
            velocity_max_mps: 0.005,
            ipc_prefix: "x".into(),
            latch_law_faults: true,
            fault_action: "hold".into(),
            stop_rate_n_per_s: 2e6,
        });
        let t = ControllerTelemetry {
            seq: 3,
            ..Default::default()
        };
        assert!(s.record(&t));
        assert!(!s.record(&t));
        assert_eq!(s.snapshot().samples_received, 1);
    }
}
