//! Formatting of the shared snapshot for the outside: the status JSON (also the SSE event
//! payload), the history as JSON columns and CSV, the alarm and event list, the
//! product's clock as an operator reads it, and the Prometheus text exposition.
//! Everything here works on copies taken under the lock, never under it.

use std::borrow::Cow;
use std::fmt::Write as _;

use serde::Serialize;
use shield_protocol::{
    CommandMode, ControllerTelemetry, LawKind, SafeReason, WAKE_LATENCY_BOUNDS_NS, rt_flags,
};

use crate::events::{self, Clears, Stamp};
use crate::readout::{active_fault_names, barrier_ratio, code_name};
use crate::state::{
    CommandCounts, CommandLabel, CommandResult, HistPoint, LoginResult, Settings, Snapshot,
};

/// Whether operator commands are possible, and the sentence the HMI shows about it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Access {
    /// At least one account exists.
    pub writes_enabled: bool,
    /// What the operator is told (no account: how to add one).
    pub note: String,
}

/// Decoded real-time privileges of the controller.
#[derive(Debug, Serialize)]
pub struct RtView {
    /// SCHED_FIFO obtained.
    pub fifo: bool,
    /// mlockall obtained.
    pub mlock: bool,
    /// CPU affinity set.
    pub affinity: bool,
    /// /dev/cpu_dma_latency held.
    pub dma_latency: bool,
    /// Timer slack reduced.
    pub timerslack: bool,
}

/// The newest telemetry with units in the key names and decoded codes.
#[derive(Debug, Serialize)]
pub struct TelemetryView {
    seq: u64,
    t_valid_ns: u64,
    rx_t_hmi_s: f64,
    t_s: f64,
    x1_m: f64,
    x1d_m: f64,
    tracking_error_m: f64,
    x2_mps: f64,
    x2d_mps: f64,
    v_set_mps: f64,
    z_hat_m: f64,
    f_u_n: f64,
    f_u_law_n: f64,
    u_n: f64,
    p_max_n: f64,
    eta1: f64,
    eta2: f64,
    eta3: f64,
    kb2: f64,
    barrier_ratio: f64,
    theta1: f64,
    theta2: f64,
    theta3: f64,
    d_hat_n: f64,
    sigma0_hat_n_per_m: f64,
    sigma1_hat_n_s_per_m: f64,
    j2_hat: f64,
    safe: bool,
    safe_reason: u32,
    safe_reason_name: Cow<'static, str>,
    /// Every active fault, the primary reason first.
    active_faults: Vec<Cow<'static, str>>,
    /// Earth-pressure estimate [N] (null while unknown).
    f_hat_n: f64,
    /// Highest speed the ground allows within the thrust range [m/s].
    v_limit_mps: f64,
    /// Advancing thrust-limited (reported, not a fault).
    thrust_limited: bool,
    mode: u32,
    mode_name: Cow<'static, str>,
    law_kind: u32,
    law_name: Cow<'static, str>,
    rt_flags: u32,
    rt_flags_names: String,
    rt: RtView,
    cycles: u64,
    overruns: u64,
    skipped_cycles: u64,
    rejected_measurements: u64,
    safe_state_entries: u64,
    wake_latency_ns: u64,
    wake_latency_p99_ns: u64,
    wake_latency_max_ns: u64,
    compute_ns: u64,
    measurement_age_ns: u64,
}

impl TelemetryView {
    fn new(t: &ControllerTelemetry, rx_t_hmi_s: f64) -> Self {
        Self {
            seq: t.seq,
            t_valid_ns: t.t_valid_ns,
            rx_t_hmi_s,
            t_s: t.t_s,
            x1_m: t.x1_m,
            x1d_m: t.x1d_m,
            tracking_error_m: t.x1_m - t.x1d_m,
            x2_mps: t.x2_mps,
            x2d_mps: t.x2d_mps,
            v_set_mps: t.v_set_mps,
            z_hat_m: t.z_hat_m,
            f_u_n: t.f_u_n,
            f_u_law_n: t.f_u_law_n,
            u_n: t.u_n,
            p_max_n: t.p_max_n,
            eta1: t.eta1,
            eta2: t.eta2,
            eta3: t.eta3,
            kb2: t.kb2,
            barrier_ratio: barrier_ratio(t),
            theta1: t.theta1,
            theta2: t.theta2,
            theta3: t.theta3,
            d_hat_n: t.d_hat,
            sigma0_hat_n_per_m: t.sigma0_hat,
            sigma1_hat_n_s_per_m: t.sigma1_hat,
            j2_hat: t.j2_hat,
            safe: t.safe != 0,
            safe_reason: t.safe_reason,
            safe_reason_name: code_name::<SafeReason>(t.safe_reason),
            active_faults: active_fault_names(t),
            f_hat_n: t.f_hat_n,
            v_limit_mps: t.v_limit_mps,
            thrust_limited: t.thrust_limited != 0,
            mode: t.mode,
            mode_name: code_name::<CommandMode>(t.mode),
            law_kind: t.law_kind,
            law_name: code_name::<LawKind>(t.law_kind),
            rt_flags: t.rt_flags,
            rt_flags_names: rt_flags::describe(t.rt_flags),
            rt: RtView {
                fifo: t.rt_flags & rt_flags::RT_FIFO != 0,
                mlock: t.rt_flags & rt_flags::RT_MLOCK != 0,
                affinity: t.rt_flags & rt_flags::RT_AFFINITY != 0,
                dma_latency: t.rt_flags & rt_flags::RT_DMA_LATENCY != 0,
                timerslack: t.rt_flags & rt_flags::RT_TIMERSLACK != 0,
            },
            cycles: t.cycles,
            overruns: t.overruns,
            skipped_cycles: t.skipped_cycles,
            rejected_measurements: t.rejected_measurements,
            safe_state_entries: t.safe_state_entries,
            wake_latency_ns: t.wake_latency_ns,
            wake_latency_p99_ns: t.wake_latency_p99_ns,
            wake_latency_max_ns: t.wake_latency_max_ns,
            compute_ns: t.compute_ns,
            measurement_age_ns: t.measurement_age_ns,
        }
    }
}

/// `GET /api/status` and the SSE payload.
#[derive(Debug, Serialize)]
pub struct StatusView<'a> {
    connected: bool,
    data_age_s: Option<f64>,
    hmi_time_s: f64,
    samples_received: u64,
    schema_rejected: u64,
    subscriber_open: bool,
    ipc_prefix: &'a str,
    velocity_max_mps: f64,
    writes_enabled: bool,
    writes_note: &'a str,
    history_s: f64,
    history_rate_hz: f64,
    /// `safety.action`: what a fault does with the thrust (`hold` or `ramp`).
    fault_action: &'a str,
    /// `safety.stop_rate_n_per_s`: the ramp of an operator HOLD to the standstill thrust [N/s].
    stop_rate_n_per_s: f64,
    /// The bridge's wall clock at the copy [ms since the Unix epoch].
    t_unix_ms: u64,
    /// The same as the machine's local time of day, HH:MM:SS.
    time: String,
    /// The machine's offset from UTC [s]: the page shows the bridge's stamps in it.
    utc_offset_s: i64,
    /// Revision of `GET /api/events` (it changes when the list does).
    events_rev: u64,
    telemetry: Option<TelemetryView>,
}

/// The status JSON text.
#[must_use]
pub fn status_json(s: &Snapshot, settings: &Settings, access: &Access) -> String {
    let clock = local_time(s.unix_ms);
    let v = StatusView {
        connected: s.connected(),
        data_age_s: s.data_age_s(),
        hmi_time_s: s.now_s,
        samples_received: s.samples_received,
        schema_rejected: s.schema_rejected,
        subscriber_open: s.subscriber_open,
        ipc_prefix: &settings.ipc_prefix,
        velocity_max_mps: settings.velocity_max_mps,
        writes_enabled: access.writes_enabled,
        writes_note: &access.note,
        history_s: settings.history_s,
        history_rate_hz: settings.history_rate_hz,
        fault_action: &settings.fault_action,
        stop_rate_n_per_s: settings.stop_rate_n_per_s,
        t_unix_ms: s.unix_ms,
        time: clock.hms,
        utc_offset_s: clock.utc_offset_s,
        events_rev: s.events_rev,
        telemetry: s.latest.map(|l| TelemetryView::new(&l.tel, l.rx_t_hmi_s)),
    };
    // Serialising plain numbers/strings cannot fail (non-finite floats become null).
    serde_json::to_string(&v).unwrap_or_else(|_| "{}".into())
}

/// A wall-clock time as the machine's operators read it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LocalTime {
    /// Time of day, `HH:MM:SS`.
    pub hms: String,
    /// Date and time, `YYYY-MM-DD HH:MM:SS.mmm`.
    pub full: String,
    /// The zone's offset from UTC at that time [s] (east positive).
    pub utc_offset_s: i64,
}

/// A wall-clock time [ms since the Unix epoch] in the machine's local time zone (the
/// bridge's `TZ`, else `/etc/localtime`). Every time the HMI shows comes from here or
/// from `utc_offset_s` applied to the bridge's stamps, never from the browser's clock.
#[must_use]
pub fn local_time(unix_ms: u64) -> LocalTime {
    let secs = libc::time_t::try_from(unix_ms / 1000).unwrap_or(libc::time_t::MAX);
    let ms = unix_ms % 1000;
    // SAFETY: localtime_r writes only into the `tm` we pass and reads `secs`; a zeroed
    // `tm` is a valid value of the plain C struct.
    let mut tm: libc::tm = unsafe { std::mem::zeroed() };
    let ok = !unsafe { libc::localtime_r(&raw const secs, &raw mut tm) }.is_null();
    if !ok {
        return LocalTime {
            hms: "--:--:--".into(),
            full: format!("{unix_ms} ms since 1970"),
            utc_offset_s: 0,
        };
    }
    let hms = format!("{:02}:{:02}:{:02}", tm.tm_hour, tm.tm_min, tm.tm_sec);
    let full = format!(
        "{:04}-{:02}-{:02} {hms}.{ms:03}",
        i64::from(tm.tm_year) + 1900,
        tm.tm_mon + 1,
        tm.tm_mday
    );
    // `tm_gmtoff` is a C long: i64 here, i32 on 32-bit targets.
    #[allow(clippy::useless_conversion)]
    let utc_offset_s = i64::from(tm.tm_gmtoff);
    LocalTime {
        hms,
        full,
        utc_offset_s,
    }
}

/// The forms of a time stamp every JSON answer carries.
fn stamp_json(at: Stamp) -> serde_json::Value {
    let l = local_time(at.unix_ms);
    serde_json::json!({"t_unix_ms": at.unix_ms, "time": l.hms, "date_time": l.full, "t_hmi_s": at.t_hmi_s})
}

/// `GET /api/events`: the active faults, the events newest first, the safe-state
/// periods, and the bridge's clock `now`.
#[must_use]
pub fn events_json(c: &events::Listing, now: Stamp) -> String {
    use serde_json::{Value, json};
    let active: Vec<Value> = c
        .active
        .iter()
        .map(|f| {
            json!({
                "code": f.code,
                "name": f.name,
                "primary": f.primary,
                "since": stamp_json(f.since),
                "since_t_s": f.since_t_s,
                "clears": f.clears.name(),
                "latched": matches!(f.clears, Clears::Acknowledge | Clears::Resume),
                "waits_for": match f.clears {
                    Clears::Acknowledge if f.acknowledged.is_some() => "good samples (acknowledged)",
                    Clears::Acknowledge => "acknowledge",
                    Clears::Resume => "resume",
                    Clears::ByItself => "good data",
                    Clears::Stop => "restart",
                },
                "acknowledged": f.acknowledged.map(stamp_json),
            })
        })
        .collect();
    let list: Vec<Value> = c
        .events
        .iter()
        .map(|e| {
            let mut v = json!({
                "id": e.id,
                "kind": e.kind.name(),
                "alarm": e.kind.is_alarm(),
                "text": e.text,
                "at": stamp_json(e.at),
                "t_s": e.t_s,
            });
            if let Some(o) = &e.operator {
                v["user"] = json!(o.user);
                v["role"] = json!(o.role);
                v["command"] = json!(o.command);
                v["argument"] = json!(o.argument);
                v["result"] = json!(o.result);
                v["response"] = json!(o.response);
            }
            v
        })
        .collect();
    let periods: Vec<Value> = c
        .periods
        .iter()
        .map(|p| json!({"from_t_hmi_s": p.from_t_hmi_s, "to_t_hmi_s": p.to_t_hmi_s, "reason": p.reason}))
        .collect();
    json!({
        "rev": c.rev,
        "now": stamp_json(now),
        "recorded": c.recorded,
        "capacity": events::CAPACITY,
        "count": list.len(),
        "active_faults": active,
        "events": list,
        "safe_periods": periods,
    })
    .to_string()
}

/// History columns (one array per quantity, SI units in the names).
#[derive(Debug, Serialize)]
struct HistoryView {
    seconds: f64,
    rate_hz: f64,
    count: usize,
    hmi_time_s: f64,
    t_hmi_s: Vec<f64>,
    t_s: Vec<f64>,
    seq: Vec<u64>,
    x1_m: Vec<f64>,
    x1d_m: Vec<f64>,
    x2_mps: Vec<f64>,
    x2d_mps: Vec<f64>,
    f_u_n: Vec<f64>,
    p_max_n: Vec<f64>,
    barrier_ratio: Vec<f64>,
    wake_latency_ns: Vec<u64>,
    v_set_mps: Vec<f64>,
    safe: Vec<u32>,
    mode: Vec<u32>,
}

/// `GET /api/history` JSON.
#[must_use]
pub fn history_json(now_s: f64, seconds: f64, rate_hz: f64, pts: &[HistPoint]) -> String {
    fn col<T>(pts: &[HistPoint], f: impl Fn(&HistPoint) -> T) -> Vec<T> {
        pts.iter().map(f).collect()
    }
    let v = HistoryView {
        seconds,
        rate_hz,
        count: pts.len(),
        hmi_time_s: now_s,
        t_hmi_s: col(pts, |p| p.t_hmi_s),
        t_s: col(pts, |p| p.t_s),
        seq: col(pts, |p| p.seq),
        x1_m: col(pts, |p| p.x1_m),
        x1d_m: col(pts, |p| p.x1d_m),
        x2_mps: col(pts, |p| p.x2_mps),
        x2d_mps: col(pts, |p| p.x2d_mps),
        f_u_n: col(pts, |p| p.f_u_n),
        p_max_n: col(pts, |p| p.p_max_n),
        barrier_ratio: col(pts, |p| p.barrier_ratio),
        wake_latency_ns: col(pts, |p| p.wake_latency_ns),
        v_set_mps: col(pts, |p| p.v_set_mps),
        safe: col(pts, |p| p.safe),
        mode: col(pts, |p| p.mode),
    };
    serde_json::to_string(&v).unwrap_or_else(|_| "{}".into())
}

/// Header of `GET /api/history.csv`.
pub const CSV_HEADER: &str = "t_hmi_s,t_s,seq,x1_m,x1d_m,x2_mps,x2d_mps,f_u_n,p_max_n,\
barrier_ratio,wake_latency_ns,v_set_mps,safe,mode";

/// `GET /api/history.csv` text.
#[must_use]
pub fn history_csv(pts: &[HistPoint]) -> String {
    let mut s = String::with_capacity(64 + pts.len() * 160);
    s.push_str(CSV_HEADER);
    s.push('\n');
    for p in pts {
        let _ = writeln!(
            s,
            "{:.6},{:.6},{},{},{},{},{},{},{},{},{},{},{},{}",
            p.t_hmi_s,
            p.t_s,
            p.seq,
            p.x1_m,
            p.x1d_m,
            p.x2_mps,
            p.x2d_mps,
            p.f_u_n,
            p.p_max_n,
            p.barrier_ratio,
            p.wake_latency_ns,
            p.v_set_mps,
            p.safe,
            p.mode
        );
    }
    s
}

/// A Prometheus sample value: Prometheus spells non-finite values `NaN`, `+Inf`, `-Inf`.
struct Num(f64);

impl std::fmt::Display for Num {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.0;
        if v.is_nan() {
            f.write_str("NaN")
        } else if v == f64::INFINITY {
            f.write_str("+Inf")
        } else if v == f64::NEG_INFINITY {
            f.write_str("-Inf")
        } else {
            write!(f, "{v}")
        }
    }
}

fn escape_label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// The build this bridge runs: crate version and the commit it was built from.
pub const BUILD_VERSION: &str = env!("CARGO_PKG_VERSION");
/// Commit of this build ("unknown" outside a git checkout), set by `build.rs`.
pub const BUILD_COMMIT: &str = env!("SHIELD_BUILD_COMMIT");

/// Writes `# HELP` and `# TYPE`.
fn family(o: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

/// A state set: one series per state, the current one 1 and the others 0.
fn state_set<'a>(
    o: &mut String,
    name: &str,
    label: &str,
    help: &str,
    states: impl IntoIterator<Item = &'a str>,
    current: &str,
) {
    family(o, name, "gauge", help);
    for st in states {
        let _ = writeln!(
            o,
            "{name}{{{label}=\"{}\"}} {}",
            escape_label(st),
            u32::from(st == current)
        );
    }
}

/// `GET /metrics`: Prometheus text exposition format 0.0.4.
///
/// Conventions: a series with no value yet (before the first telemetry sample) is left
/// out rather than exported as NaN; enumerations are state sets (`shield_mode{mode="..."}`
/// 1 for the current mode, 0 for the others); info metrics carry static facts only
/// (`shield_build_info`); the wake-latency histogram is the controller's own count of
/// every cycle, not a sample of what reached the bridge.
#[must_use]
pub fn metrics_text(
    s: &Snapshot,
    commands: &CommandCounts,
    logins: &[u64; LoginResult::ALL.len()],
) -> String {
    let mut o = String::with_capacity(12 * 1024);
    write_build_info(&mut o);
    write_bridge_link(&mut o, s);
    write_operator_requests(&mut o, commands, logins);

    // Everything below describes the controller: only once a sample has arrived.
    let Some(t) = s.latest.map(|l| l.tel) else {
        return o;
    };
    write_motion(&mut o, &t);
    write_controller_state(&mut o, &t);
    write_active_faults(&mut o, &t);
    write_rt_privileges(&mut o, &t);
    write_cycle_timing(&mut o, &t);
    write_wake_latency_histogram(&mut o, &t);
    o
}

/// A gauge family with its one unlabelled sample.
fn gauge(o: &mut String, name: &str, help: &str, v: f64) {
    family(o, name, "gauge", help);
    let _ = writeln!(o, "{name} {}", Num(v));
}

/// A counter family with its one unlabelled sample.
fn counter(o: &mut String, name: &str, help: &str, v: u64) {
    family(o, name, "counter", help);
    let _ = writeln!(o, "{name} {v}");
}

/// `shield_build_info`: version and commit of this bridge.
fn write_build_info(o: &mut String) {
    family(
        o,
        "shield_build_info",
        "gauge",
        "The hmi-bridge build: crate version and git commit (always 1).",
    );
    let _ = writeln!(
        o,
        "shield_build_info{{version=\"{}\",commit=\"{}\"}} 1",
        escape_label(BUILD_VERSION),
        escape_label(BUILD_COMMIT)
    );
}

/// The telemetry link as the bridge sees it: connected, data age, samples taken and
/// rejected.
fn write_bridge_link(o: &mut String, s: &Snapshot) {
    gauge(
        o,
        "shield_controller_connected",
        "1 when telemetry arrived within the last 0.5 s, else 0.",
        f64::from(u32::from(s.connected())),
    );
    if let Some(age) = s.data_age_s() {
        gauge(
            o,
            "shield_data_age_seconds",
            "Time since the bridge received the newest telemetry sample (s).",
            age,
        );
    }
    counter(
        o,
        "shield_hmi_telemetry_samples_total",
        "Telemetry samples received by the bridge.",
        s.samples_received,
    );
    counter(
        o,
        "shield_hmi_telemetry_schema_rejected_total",
        "Telemetry samples ignored for a different schema version.",
        s.schema_rejected,
    );
}

/// Operator commands by command and result, and logins by result.
fn write_operator_requests(
    o: &mut String,
    commands: &CommandCounts,
    logins: &[u64; LoginResult::ALL.len()],
) {
    family(
        o,
        "shield_hmi_commands_total",
        "counter",
        "Operator commands handled by the bridge, by command and result (every one is also in the audit log).",
    );
    for (c, row) in CommandLabel::ALL.iter().zip(commands) {
        for (r, n) in CommandResult::ALL.iter().zip(row) {
            let _ = writeln!(
                o,
                "shield_hmi_commands_total{{command=\"{}\",result=\"{}\"}} {n}",
                c.label(),
                r.label()
            );
        }
    }
    family(
        o,
        "shield_hmi_logins_total",
        "counter",
        "Logins to the bridge, by result.",
    );
    for (r, n) in LoginResult::ALL.iter().zip(logins) {
        let _ = writeln!(o, "shield_hmi_logins_total{{result=\"{}\"}} {n}", r.label());
    }
}

/// Thrust, position, velocity, load and barrier gauges; an unknown one is left out.
fn write_motion(o: &mut String, t: &ControllerTelemetry) {
    for (name, help, v) in [
        (
            "shield_thrust_newtons",
            "Actuated thrust force F_u commanded by the controller (N).",
            t.f_u_n,
        ),
        (
            "shield_thrust_law_newtons",
            "Control law output before interlocks (N).",
            t.f_u_law_n,
        ),
        (
            "shield_thrust_max_newtons",
            "Maximum admissible thrust force P_max (N).",
            t.p_max_n,
        ),
        (
            "shield_displacement_meters",
            "Measured shield position x1 (m).",
            t.x1_m,
        ),
        (
            "shield_displacement_reference_meters",
            "Reference position x1d (m).",
            t.x1d_m,
        ),
        (
            "shield_velocity_meters_per_second",
            "Measured advance velocity x2 (m/s).",
            t.x2_mps,
        ),
        (
            "shield_velocity_reference_meters_per_second",
            "Reference velocity x2d (m/s).",
            t.x2d_mps,
        ),
        (
            "shield_velocity_setpoint_meters_per_second",
            "Operator velocity setpoint (m/s).",
            t.v_set_mps,
        ),
        (
            "shield_load_estimate_newtons",
            "Estimate of the earth-pressure load F from measured motion and thrust (N).",
            t.f_hat_n,
        ),
        (
            "shield_velocity_limit_meters_per_second",
            "Highest speed the ground allows within the thrust range at the estimated load (m/s).",
            t.v_limit_mps,
        ),
        (
            "shield_tracking_error_meters",
            "Position tracking error x1 - x1d (m).",
            t.x1_m - t.x1d_m,
        ),
        (
            "shield_barrier_ratio",
            "Barrier margin |eta2| / kb2 (1 = constraint reached).",
            barrier_ratio(t),
        ),
    ] {
        // A quantity the controller does not know (NaN: no load estimate yet, kb2 = 0)
        // is left out, like a series before the first sample.
        if v.is_finite() {
            gauge(o, name, help, v);
        }
    }
}

/// Thrust-limited and safe flags, and the mode, safe reason and law as state sets.
fn write_controller_state(o: &mut String, t: &ControllerTelemetry) {
    gauge(
        o,
        "shield_thrust_limited",
        "1 while the advance is thrust-limited (the ground is too hard for the setpoint), else 0.",
        f64::from(u32::from(t.thrust_limited != 0)),
    );
    gauge(
        o,
        "shield_safe_state",
        "1 while the controller is in a safe state, else 0.",
        f64::from(u32::from(t.safe != 0)),
    );
    state_set(
        o,
        "shield_mode",
        "mode",
        "Controller command mode: 1 for the current mode, 0 for the others.",
        CommandMode::ALL.iter().map(|m| m.name()),
        &code_name::<CommandMode>(t.mode),
    );
    state_set(
        o,
        "shield_safe_reason",
        "reason",
        "Reason of the (last) safe state: 1 for the current one (\"none\" without), 0 for the others.",
        SafeReason::ALL.iter().map(|m| m.name()),
        &code_name::<SafeReason>(t.safe_reason),
    );
    state_set(
        o,
        "shield_law",
        "law",
        "Control law in use: 1 for the active law, 0 for the others.",
        LawKind::ALL.iter().map(|m| m.name()),
        &code_name::<LawKind>(t.law_kind),
    );
}

/// `shield_fault_active`: one series per fault code, 1 while in the active fault set.
fn write_active_faults(o: &mut String, t: &ControllerTelemetry) {
    family(
        o,
        "shield_fault_active",
        "gauge",
        "Fault in the controller's active fault set (1) or not (0).",
    );
    for code in SafeReason::ALL.iter().filter(|c| **c != SafeReason::None) {
        let on = t.active_faults & (1 << code.as_u32()) != 0;
        let _ = writeln!(
            o,
            "shield_fault_active{{reason=\"{}\"}} {}",
            escape_label(code.name()),
            u32::from(on)
        );
    }
}

/// `shield_rt_privilege`: one series per real-time measure the controller asked for.
fn write_rt_privileges(o: &mut String, t: &ControllerTelemetry) {
    family(
        o,
        "shield_rt_privilege",
        "gauge",
        "Real-time measure obtained by the controller (1) or not (0).",
    );
    for (bit, name) in [
        (rt_flags::RT_FIFO, "fifo"),
        (rt_flags::RT_MLOCK, "mlock"),
        (rt_flags::RT_AFFINITY, "affinity"),
        (rt_flags::RT_DMA_LATENCY, "dma_latency"),
        (rt_flags::RT_TIMERSLACK, "timerslack"),
    ] {
        let _ = writeln!(
            o,
            "shield_rt_privilege{{privilege=\"{name}\"}} {}",
            u32::from(t.rt_flags & bit != 0)
        );
    }
}

/// Cycle timing gauges (ns in telemetry, s here) and the cycle and rejection counters.
fn write_cycle_timing(o: &mut String, t: &ControllerTelemetry) {
    for (name, help, v) in [
        (
            "shield_cycle_wake_latency_p99_seconds",
            "Controller's running p99 of the wake-up latency (s).",
            t.wake_latency_p99_ns,
        ),
        (
            "shield_cycle_wake_latency_max_seconds",
            "Controller's maximum wake-up latency since start (s).",
            t.wake_latency_max_ns,
        ),
        (
            "shield_cycle_compute_seconds",
            "Compute time of the newest cycle (s).",
            t.compute_ns,
        ),
        (
            "shield_measurement_age_seconds",
            "Age of the measurement used in the newest cycle (s).",
            t.measurement_age_ns,
        ),
    ] {
        gauge(o, name, help, v as f64 * 1e-9);
    }
    for (name, help, v) in [
        (
            "shield_cycles_total",
            "Controller cycles executed since the controller started.",
            t.cycles,
        ),
        (
            "shield_cycle_overruns_total",
            "Cycles whose compute finished after the next deadline.",
            t.overruns,
        ),
        (
            "shield_cycle_skipped_total",
            "Periods skipped entirely (missed wake-ups).",
            t.skipped_cycles,
        ),
        (
            "shield_rejected_measurements_total",
            "Plant measurements rejected by the controller's validation.",
            t.rejected_measurements,
        ),
        (
            "shield_safe_state_entries_total",
            "Transitions of the controller into the safe state.",
            t.safe_state_entries,
        ),
    ] {
        counter(o, name, help, v);
    }
}

/// `shield_cycle_wake_latency_seconds`: the controller's own histogram of every cycle.
fn write_wake_latency_histogram(o: &mut String, t: &ControllerTelemetry) {
    family(
        o,
        "shield_cycle_wake_latency_seconds",
        "histogram",
        "Wake-up latency of every controller cycle since the controller started, as counted by the controller (s).",
    );
    // The controller's counts are cumulative already; a bucket never exceeds the next.
    let mut prev = 0u64;
    for (b, n) in WAKE_LATENCY_BOUNDS_NS.iter().zip(t.wake_latency_le()) {
        prev = prev.max(n).min(t.cycles);
        let _ = writeln!(
            o,
            "shield_cycle_wake_latency_seconds_bucket{{le=\"{}\"}} {prev}",
            Num(*b as f64 / 1e9)
        );
    }
    let _ = writeln!(
        o,
        "shield_cycle_wake_latency_seconds_bucket{{le=\"+Inf\"}} {c}\nshield_cycle_wake_latency_seconds_sum {}\nshield_cycle_wake_latency_seconds_count {c}",
        Num(t.wake_latency_sum_ns as f64 * 1e-9),
        c = t.cycles
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::Latest;

    pub(super) fn snap(t: Option<ControllerTelemetry>) -> Snapshot {
        Snapshot {
            now_s: 1.0,
            latest: t.map(|tel| Latest {
                tel,
                rx_t_hmi_s: 0.9,
            }),
            samples_received: 1,
            schema_rejected: 0,
            subscriber_open: true,
            unix_ms: 1_700_000_000_123,
            events_rev: 7,
        }
    }

    /// Every sample line is `name{labels} value` with a parseable value.
    pub(super) fn check_exposition(text: &str) {
        for line in text.lines() {
            if line.starts_with('#') || line.is_empty() {
                continue;
            }
            let (name_labels, value) = line.rsplit_once(' ').expect("name value");
            assert!(
                matches!(value, "NaN" | "+Inf" | "-Inf") || value.parse::<f64>().is_ok(),
                "{line}"
            );
            let name = name_labels.split('{').next().unwrap_or("");
            assert!(
                name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'),
                "{line}"
            );
        }
    }

    #[test]
    fn metrics_parse_with_and_without_data() {
        let counts = CommandCounts::default();
        check_exposition(&metrics_text(&snap(None), &counts, &[0; 4]));
        let t = ControllerTelemetry {
            kb2: 0.1,
            eta2: 0.05,
            ..Default::default()
        };
        let m = metrics_text(&snap(Some(t)), &counts, &[0; 4]);
        check_exposition(&m);
        assert!(m.contains("shield_barrier_ratio 0.5"));
        assert!(m.contains("shield_mode{mode=\"safe hold\"} 1"), "{m}");
        assert!(m.contains("shield_mode{mode=\"normal\"} 0"), "{m}");
    }

    /// Before the first sample no series of the controller is exported, and none is NaN.
    #[test]
    fn no_nan_before_the_first_sample() {
        let m = metrics_text(&snap(None), &CommandCounts::default(), &[0; 4]);
        assert!(!m.contains("NaN"), "{m}");
        assert!(!m.contains("shield_thrust_newtons"), "{m}");
        assert!(!m.contains("shield_cycle_wake_latency_seconds"), "{m}");
        assert!(m.contains("shield_build_info{version=\""), "{m}");
        assert!(m.contains("shield_controller_connected 0"), "{m}");
        // An unknown load estimate is left out too, not NaN.
        let m = metrics_text(
            &snap(Some(ControllerTelemetry::default())),
            &CommandCounts::default(),
            &[0; 4],
        );
        assert!(!m.contains("NaN"), "{m}");
        assert!(!m.contains("shield_load_estimate_newtons"), "{m}");
    }

    /// Each enumeration is a state set with exactly one state at 1.
    #[test]
    fn enums_are_state_sets() {
        let t = ControllerTelemetry {
            mode: CommandMode::Normal.as_u32(),
            safe_reason: SafeReason::OperatorHold.as_u32(),
            law_kind: LawKind::Backstepping.as_u32(),
            ..Default::default()
        };
        let m = metrics_text(&snap(Some(t)), &CommandCounts::default(), &[0; 4]);
        for (family, n) in [
            ("shield_mode{", CommandMode::ALL.len()),
            ("shield_safe_reason{", SafeReason::ALL.len()),
            ("shield_law{", LawKind::ALL.len()),
        ] {
            let lines: Vec<&str> = m.lines().filter(|l| l.starts_with(family)).collect();
            assert_eq!(lines.len(), n, "{family}: {lines:?}");
            assert_eq!(
                lines.iter().filter(|l| l.ends_with(" 1")).count(),
                1,
                "{lines:?}"
            );
        }
        assert!(m.contains("shield_mode{mode=\"normal\"} 1"), "{m}");
        assert!(!m.contains("_code "), "no numeric codes: {m}");
    }

    /// The histogram is the controller's own count of every cycle.
    #[test]
    fn wake_histogram_is_the_controllers_count() {
        let mut t = ControllerTelemetry {
            cycles: 7982,
            wake_latency_sum_ns: 7982 * 40_000,
            ..Default::default()
        };
        let mut le = [0u64; 11];
        // 100 cycles at or below 20 us, all but 3 at or below 500 us, 1 above 20 ms.
        le[0] = 0;
        le[1] = 100;
        for (i, n) in le.iter_mut().enumerate().skip(2) {
            *n = if i < 5 { 5000 } else { 7979 };
        }
        le[10] = 7981;
        t.set_wake_latency_le(&le);
        let m = metrics_text(&snap(Some(t)), &CommandCounts::default(), &[0; 4]);
        assert!(
            m.contains("shield_cycle_wake_latency_seconds_bucket{le=\"0.00002\"} 100"),
            "{m}"
        );
        assert!(
            m.contains("shield_cycle_wake_latency_seconds_bucket{le=\"0.02\"} 7981"),
            "{m}"
        );
        assert!(m.contains("shield_cycle_wake_latency_seconds_bucket{le=\"+Inf\"} 7982"));
        assert!(m.contains("shield_cycle_wake_latency_seconds_count 7982"));
        assert!(
            m.contains("shield_cycle_wake_latency_seconds_sum 0.31928"),
            "{m}"
        );
    }

    #[test]
    fn status_has_decoded_names() {
        let s = status_json(
            &snap(Some(ControllerTelemetry::default())),
            &Settings {
                history_s: 600.0,
                history_rate_hz: 20.0,
                velocity_max_mps: 0.005,
                ipc_prefix: "p".into(),
                latch_law_faults: true,
                fault_action: "hold".into(),
                stop_rate_n_per_s: 1.5e6,
            },
            &Access {
                writes_enabled: false,
                note: "no account".into(),
            },
        );
        let v: serde_json::Value = serde_json::from_str(&s).expect("json");
        assert_eq!(v["telemetry"]["mode_name"], "safe hold");
        assert_eq!(v["telemetry"]["safe_reason_name"], "none");
        assert_eq!(v["telemetry"]["rt_flags_names"], "none");
        assert_eq!(v["connected"], true);
        assert_eq!(v["writes_enabled"], false);
        assert_eq!(v["writes_note"], "no account");
        // kb2 = 0: ratio undefined -> null.
        assert!(v["telemetry"]["barrier_ratio"].is_null());
        // The product's clock: the bridge's stamp, its local form and its zone.
        assert_eq!(v["t_unix_ms"], 1_700_000_000_123_u64);
        let l = local_time(1_700_000_000_123);
        assert_eq!(v["time"], l.hms.as_str());
        assert_eq!(v["utc_offset_s"], l.utc_offset_s);
        assert_eq!(v["events_rev"], 7);
        assert_eq!(v["fault_action"], "hold");
        assert_eq!(v["stop_rate_n_per_s"], 1.5e6);
        assert_eq!(v["telemetry"]["thrust_limited"], false);
    }

    #[test]
    fn local_time_forms_agree_with_the_offset() {
        // 2023-11-14 22:13:20.123 UTC.
        let l = local_time(1_700_000_000_123);
        assert!(l.utc_offset_s.abs() <= 14 * 3600, "{l:?}");
        let local_s = 1_700_000_000 + l.utc_offset_s;
        let sod = local_s.rem_euclid(86_400);
        let want = format!("{:02}:{:02}:{:02}", sod / 3600, sod / 60 % 60, sod % 60);
        assert_eq!(l.hms, want, "{l:?}");
        assert_eq!(l.full.len(), "2023-11-14 22:13:20.123".len(), "{l:?}");
        assert!(l.full.ends_with(&format!("{want}.123")), "{l:?}");
        assert!(l.full.starts_with("2023-11-1"), "{l:?}");
        // Midnight pads, milliseconds keep three digits.
        let m = local_time(5);
        assert!(m.full.ends_with(".005"), "{m:?}");
    }

    fn fault_sample(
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
            t_s: 12.5,
            ..Default::default()
        }
    }

    fn stamp(t: f64) -> Stamp {
        Stamp {
            unix_ms: 1_700_000_000_000 + (t * 1000.0) as u64,
            t_hmi_s: t,
        }
    }

    #[test]
    fn events_json_has_active_faults_history_periods_and_the_clock() {
        use crate::events::{EventLog, Operator};
        let esc = SafeReason::BarrierEscape;
        let hold = SafeReason::OperatorHold;
        let mut l = EventLog::new(true);
        // Samples within the bridge's staleness limit of each other (no telemetry gap).
        l.observe(stamp(1.6), &fault_sample(false, 0, SafeReason::None, &[]));
        l.observe(stamp(2.0), &fault_sample(true, 1, esc, &[esc]));
        l.observe(stamp(2.5), &fault_sample(true, 1, esc, &[esc, hold]));
        l.operator(
            stamp(3.0),
            Operator {
                user: "anna".into(),
                role: "operator".into(),
                command: "acknowledge".into(),
                argument: String::new(),
                result: "accepted".into(),
                response: "request 5: ok".into(),
            },
        );
        let v: serde_json::Value =
            serde_json::from_str(&events_json(&l.copy(100), stamp(4.0))).expect("json");
        assert_eq!(v["now"]["t_unix_ms"], 1_700_000_004_000_u64);
        assert_eq!(v["now"]["time"], local_time(1_700_000_004_000).hms.as_str());
        assert_eq!(v["capacity"], events::CAPACITY);
        assert_eq!(v["recorded"], 3);
        assert_eq!(v["count"], 3);
        let a = v["active_faults"].as_array().expect("active");
        assert_eq!(a.len(), 2);
        assert_eq!(a[0]["name"], "barrier escape |eta2| >= kb2");
        assert_eq!(a[0]["primary"], true);
        assert_eq!(a[0]["latched"], true);
        assert_eq!(a[0]["clears"], "acknowledge");
        assert_eq!(a[0]["waits_for"], "good samples (acknowledged)");
        assert_eq!(a[0]["acknowledged"]["t_unix_ms"], 1_700_000_003_000_u64);
        assert_eq!(a[0]["since"]["t_hmi_s"], 2.0);
        assert_eq!(a[0]["since_t_s"], 12.5);
        assert_eq!(a[1]["name"], "operator hold");
        assert_eq!(a[1]["waits_for"], "resume");
        assert!(a[1]["acknowledged"].is_null());
        let e = v["events"].as_array().expect("events");
        // Newest first: the acknowledge, the hold raised during the safe state, the entry.
        assert_eq!(e[0]["kind"], "command");
        assert_eq!(e[0]["alarm"], false);
        assert_eq!(e[0]["user"], "anna");
        assert_eq!(e[0]["role"], "operator");
        assert_eq!(e[0]["command"], "acknowledge");
        assert_eq!(e[0]["result"], "accepted");
        assert_eq!(e[0]["response"], "request 5: ok");
        assert_eq!(e[0]["text"], "acknowledge · accepted");
        assert!(e[0]["t_s"].is_null());
        assert_eq!(e[1]["kind"], "fault_raised");
        assert_eq!(e[1]["text"], "fault active: operator hold");
        assert_eq!(e[2]["kind"], "safe_entered");
        assert_eq!(e[2]["alarm"], true);
        assert_eq!(e[2]["t_s"], 12.5);
        assert!(e[2].get("user").is_none(), "a machine event has no user");
        assert!(
            e.windows(2)
                .all(|w| w[0]["id"].as_u64() > w[1]["id"].as_u64())
        );
        let p = v["safe_periods"].as_array().expect("periods");
        assert_eq!(p.len(), 1);
        assert_eq!(p[0]["from_t_hmi_s"], 2.0);
        assert!(p[0]["to_t_hmi_s"].is_null(), "still in the safe state");
        assert_eq!(p[0]["reason"], "barrier escape |eta2| >= kb2");
        // The limit applies to the history, not to the active faults or the periods.
        let v: serde_json::Value =
            serde_json::from_str(&events_json(&l.copy(1), stamp(4.0))).expect("json");
        assert_eq!(v["count"], 1);
        assert_eq!(v["active_faults"].as_array().map(Vec::len), Some(2));
        assert_eq!(v["safe_periods"].as_array().map(Vec::len), Some(1));
    }
}

#[cfg(test)]
mod fault_list_tests {
    use super::*;

    fn with_faults(primary: SafeReason, all: &[SafeReason]) -> ControllerTelemetry {
        ControllerTelemetry {
            safe: 1,
            safe_reason: primary.as_u32(),
            active_faults: all.iter().fold(0, |b, c| b | 1 << c.as_u32()),
            ..Default::default()
        }
    }

    #[test]
    fn every_active_fault_is_listed_primary_first() {
        let t = with_faults(
            SafeReason::OperatorHold,
            &[SafeReason::BarrierEscape, SafeReason::OperatorHold],
        );
        let names = active_fault_names(&t);
        assert_eq!(
            names,
            vec![
                code_name::<SafeReason>(SafeReason::OperatorHold.as_u32()),
                code_name::<SafeReason>(SafeReason::BarrierEscape.as_u32())
            ]
        );
        assert!(active_fault_names(&ControllerTelemetry::default()).is_empty());
    }

    #[test]
    fn metrics_expose_one_gauge_per_fault() {
        let t = with_faults(
            SafeReason::StaleMeasurement,
            &[SafeReason::StaleMeasurement, SafeReason::OverrunBudget],
        );
        let counts = CommandCounts::default();
        let m = metrics_text(&tests::snap(Some(t)), &counts, &[0; 4]);
        tests::check_exposition(&m);
        let on: Vec<&str> = m
            .lines()
            .filter(|l| l.starts_with("shield_fault_active{") && l.ends_with(" 1"))
            .collect();
        assert_eq!(on.len(), 2, "{on:?}");
        assert!(
            on.iter()
                .any(|l| l.contains(SafeReason::OverrunBudget.name()))
        );
    }

    #[test]
    fn load_estimate_and_thrust_limited_are_exposed() {
        let t = ControllerTelemetry {
            f_hat_n: 9.5e6,
            v_limit_mps: 4e-4,
            thrust_limited: 1,
            ..Default::default()
        };
        let counts = CommandCounts::default();
        let m = metrics_text(&tests::snap(Some(t)), &counts, &[0; 4]);
        tests::check_exposition(&m);
        assert!(m.contains("shield_load_estimate_newtons 9500000"), "{m}");
        assert!(m.contains("shield_thrust_limited 1"));
        let v = serde_json::to_value(TelemetryView::new(&t, 0.0)).unwrap();
        assert_eq!(v["thrust_limited"], true);
        assert_eq!(v["f_hat_n"], 9.5e6);
    }
}

/// Golden comparison of the whole `/metrics` exposition. The expected texts in
/// `testdata/` were computed from `metrics_text` as it stood before it was cut into one
/// function per family group (so the cut is proven byte-identical); they change only on
/// an intended change of the exposition. The build line differs per commit and is
/// written as `@BUILD_INFO@` there.
#[cfg(test)]
mod metrics_golden_tests {
    use super::*;

    fn build_info_line() -> String {
        format!(
            "shield_build_info{{version=\"{}\",commit=\"{}\"}} 1",
            escape_label(BUILD_VERSION),
            escape_label(BUILD_COMMIT)
        )
    }

    fn expected(golden: &str) -> String {
        golden.replace("@BUILD_INFO@", &build_info_line())
    }

    /// A sample where every family has something to say: all codes set, some faults and
    /// privileges on, counters apart, buckets out of order (clamped), one NaN left out.
    fn rich_telemetry() -> ControllerTelemetry {
        let mut t = ControllerTelemetry {
            seq: 41,
            cycles: 5_000,
            overruns: 3,
            skipped_cycles: 2,
            wake_latency_p99_ns: 18_500,
            wake_latency_max_ns: 250_000,
            compute_ns: 12_345,
            measurement_age_ns: 1_000_001,
            rejected_measurements: 7,
            safe_state_entries: 1,
            x1_m: 0.125,
            x1d_m: 0.1255,
            x2_mps: 4.2e-4,
            x2d_mps: 4.25e-4,
            v_set_mps: 5e-4,
            f_u_n: 1.5e7,
            f_u_law_n: 1.6e7,
            p_max_n: 2.4e7,
            f_hat_n: 9.5e6,
            v_limit_mps: f64::NAN,
            kb2: 0.1,
            eta2: -0.0375,
            thrust_limited: 1,
            safe: 1,
            safe_reason: SafeReason::OverrunBudget.as_u32(),
            active_faults: (1 << SafeReason::OverrunBudget.as_u32())
                | (1 << SafeReason::StaleMeasurement.as_u32()),
            mode: CommandMode::ALL[CommandMode::ALL.len() - 1].as_u32(),
            law_kind: LawKind::ALL[LawKind::ALL.len() - 1].as_u32(),
            rt_flags: rt_flags::RT_FIFO | rt_flags::RT_AFFINITY | rt_flags::RT_TIMERSLACK,
            wake_latency_sum_ns: 91_000_000,
            ..Default::default()
        };
        t.set_wake_latency_le(&[
            1_000, 4_000, 3_900, 4_900, 4_990, 4_999, 5_000, 5_000, 6_000, 5_000, 5_000,
        ]);
        t
    }

    fn rich_counts() -> (CommandCounts, [u64; LoginResult::ALL.len()]) {
        let mut counts = CommandCounts::default();
        for (i, row) in counts.iter_mut().enumerate() {
            for (j, n) in row.iter_mut().enumerate() {
                *n = (i * 10 + j) as u64;
            }
        }
        let mut logins = [0; LoginResult::ALL.len()];
        for (i, n) in logins.iter_mut().enumerate() {
            *n = 100 + i as u64;
        }
        (counts, logins)
    }

    #[test]
    fn metrics_with_a_rich_sample_match_the_golden_text() {
        let (counts, logins) = rich_counts();
        let m = metrics_text(&tests::snap(Some(rich_telemetry())), &counts, &logins);
        if let Ok(path) = std::env::var("HMI_WRITE_METRICS_GOLDEN") {
            std::fs::write(path, m.replace(&build_info_line(), "@BUILD_INFO@")).unwrap();
        }
        tests::check_exposition(&m);
        assert_eq!(m, expected(include_str!("testdata/metrics_rich.prom")));
    }

    #[test]
    fn metrics_before_the_first_sample_match_the_golden_text() {
        let (counts, logins) = rich_counts();
        let m = metrics_text(&tests::snap(None), &counts, &logins);
        if let Ok(path) = std::env::var("HMI_WRITE_METRICS_GOLDEN_NO_SAMPLE") {
            std::fs::write(path, m.replace(&build_info_line(), "@BUILD_INFO@")).unwrap();
        }
        assert_eq!(m, expected(include_str!("testdata/metrics_no_sample.prom")));
    }
}
