//! Fault injection against the real processes (issue "Fault tolerance: a
//! fault-injection suite with nothing lost and no unsafe thrust"); the table
//! of faults and the figures measured are in docs/RELIABILITY.md.
//!
//! * the emulator killed with SIGKILL mid-advance, restarted (rounds),
//!   counting iceoryx2 files and the controller's file descriptors;
//! * the controller killed with SIGKILL: the emulator's safe thrust, a
//!   restarted controller taken back;
//! * measurement faults written into the stream by a test-side lockstep
//!   plant that speaks the protocol to the real `rt-controller` binary
//!   (NaN, +inf, a 1 m jump, a frozen sensor, a single sequence gap and a
//!   storm, out-of-order samples, future timestamps, schema version 99);
//! * the HMI bridge: unauthorised writes, a seeded fuzz of
//!   `POST /api/command`, oversized bodies, slow clients;
//! * SIGTERM while advancing.
//!
//! Not repeated here: malformed configurations (`service.rs`,
//! `malformed_configurations_are_refused_naming_the_key`) and the emulator
//! refusing a controller of another schema (`emulator.rs`,
//! `schema_mismatch_is_refused`).
//!
//! `faults_slow.rs` compiles this file as a module to reuse its helpers; the
//! `#[test]` functions below then return at once (`in_slow_binary`).

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe;
use serde_json::Value;
use shield_plant::{ExponentialStep, Integrator};
use shield_protocol::{
    ControllerTelemetry, EVENT_COMMAND_READY, OperatorAction, OperatorRequest, OperatorResponse,
    PlantMeasurement, QOS_LATEST, SCHEMA_VERSION, SERVICE_COMMAND, SERVICE_MEASUREMENT,
    SERVICE_TELEMETRY, ThrustCommand, create_node, measurement_status as st,
    node_config_with_prefix, open_board, open_event, open_operator_service, open_pubsub,
};
use system_tests::{Proc, bin, exclusive, scratch, unique_prefix, wait_for, workspace_root};

/// P_max of the embedded profile [N]: the thrust range is (0, P_max].
pub const P_MAX: f64 = 1.28e7;
/// Good samples before the law takes over again (`safety.recovery_samples`).
pub const RECOVERY_SAMPLES: usize = 50;
/// Largest thrust step at a hand-back that still counts as bumpless [N].
pub const BUMPLESS_N: f64 = 1e5;
/// Cycles the controller keeps running after a stop request (0.2 s at 1 kHz), plus the one
/// that saw the request.
pub const STOP_ROWS: usize = 201;

/// True when this file is compiled as a module of `faults_slow`.
pub fn in_slow_binary() -> bool {
    module_path!() != "faults"
}

/// CLOCK_MONOTONIC in ns (the clock of `t_valid_ns`).
pub fn mono_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

// ---------------------------------------------------------------- iceoryx2 domain

/// One test's iceoryx2 prefix. Dropped last: removes what killed processes left behind
/// and the persistent node counter, so a test leaves nothing under its prefix.
pub struct Domain {
    /// The prefix tag (SHIELD_IPC_PREFIX of the processes).
    pub tag: String,
    /// The iceoryx2 config of the tag.
    pub config: iceoryx2::config::Config,
}

impl std::fmt::Debug for Domain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Domain").field("tag", &self.tag).finish()
    }
}

impl Domain {
    /// The domain of `test`.
    pub fn new(test: &str) -> Domain {
        let tag = unique_prefix(test);
        let config = node_config_with_prefix(&tag).unwrap();
        Domain { tag, config }
    }

    /// Files under /dev/shm and /tmp/iceoryx2 whose names carry this prefix.
    pub fn resources(&self) -> usize {
        count_resources(&self.tag)
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        let _ = Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state {
                let _ = view.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        });
        // SAFETY: the prefix is unique to this test and process; its processes are gone.
        let _ =
            unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&self.config) };
    }
}

/// Files under /dev/shm and /tmp/iceoryx2 (recursively) whose names contain
/// `shield_<tag>_` (the iceoryx2 prefix of the tag).
pub fn count_resources(tag: &str) -> usize {
    fn walk(dir: &Path, needle: &str, n: &mut usize) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let path = e.path();
            if path.is_dir() {
                walk(&path, needle, n);
            } else if e.file_name().to_string_lossy().contains(needle) {
                *n += 1;
            }
        }
    }
    let needle = format!("shield_{tag}_");
    let mut n = 0;
    for root in ["/dev/shm", "/tmp/iceoryx2"] {
        walk(Path::new(root), &needle, &mut n);
    }
    n
}

/// Open file descriptors of a process.
pub fn count_fds(pid: i32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| d.count())
        .unwrap_or(0)
}

/// A subscriber of one of the stack's publish-subscribe services, in the test thread.
pub struct Sub<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> {
    sub: Subscriber<ipc::Service, T, ()>,
    _service: publish_subscribe::PortFactory<ipc::Service, T, ()>,
    _node: Node<ipc::Service>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> std::fmt::Debug for Sub<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Sub")
    }
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> Sub<T> {
    /// Subscribe to `service` (same QoS as the processes).
    pub fn open(domain: &Domain, node_name: &str, service: &'static str) -> Self {
        let node = create_node(&domain.config, node_name).unwrap();
        let svc = open_pubsub::<T>(&node, service, &QOS_LATEST).unwrap();
        let sub = svc.subscriber_builder().create().unwrap();
        Sub {
            sub,
            _service: svc,
            _node: node,
        }
    }

    /// The newest sample since the last call.
    pub fn latest(&self) -> Option<T> {
        let mut newest = None;
        while let Ok(Some(s)) = self.sub.receive() {
            newest = Some(*s.payload());
        }
        newest
    }

    /// The first new sample that satisfies `pred`, polled every ms.
    pub fn wait(&self, timeout: Duration, pred: impl Fn(&T) -> bool) -> Option<T> {
        wait_for(timeout, || {
            let mut hit = None;
            while let Ok(Some(s)) = self.sub.receive() {
                let v = *s.payload();
                if hit.is_none() && pred(&v) {
                    hit = Some(v);
                }
            }
            hit
        })
    }
}

// ---------------------------------------------------------------- processes and files

/// config/default.toml with `metrics_after_s = 1.0` and the given `key = value` lines
/// replaced (each key must occur once).
pub fn test_config(dir: &Path, replace: &[(&str, &str)]) -> String {
    let text = std::fs::read_to_string(workspace_root().join("config/default.toml")).unwrap();
    let mut all: Vec<(&str, &str)> = vec![("metrics_after_s", "1.0")];
    all.extend_from_slice(replace);
    let mut out = String::new();
    for line in text.lines() {
        match all
            .iter()
            .find(|(k, _)| line.starts_with(&format!("{k} = ")))
        {
            Some((k, v)) => out.push_str(&format!("{k} = {v}\n")),
            None => {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
    for (k, _) in &all {
        let n = text
            .lines()
            .filter(|l| l.starts_with(&format!("{k} = ")))
            .count();
        assert_eq!(n, 1, "{k} must occur once in default.toml");
    }
    let path = dir.join("test.toml");
    std::fs::write(&path, out).unwrap();
    path.display().to_string()
}

/// `plant-emulator --config cfg` on the domain.
pub fn emulator(dir: &Path, domain: &Domain, cfg: &str, name: &str) -> Proc {
    Proc::start(
        name,
        &bin("plant-emulator"),
        &["--config", cfg],
        &[("SHIELD_IPC_PREFIX", &domain.tag), ("RUST_LOG", "info")],
        dir,
    )
}

/// `rt-controller run` on the domain; recording `<name>.csv`, summary `<name>.json`.
pub fn controller(
    dir: &Path,
    domain: &Domain,
    cfg: &str,
    secs: f64,
    name: &str,
    env: &[(&str, &str)],
) -> Proc {
    let rec = dir.join(format!("{name}.csv")).display().to_string();
    let sum = dir.join(format!("{name}.json")).display().to_string();
    let d = secs.to_string();
    let mut all = vec![
        ("SHIELD_IPC_PREFIX", domain.tag.as_str()),
        ("RUST_LOG", "info"),
    ];
    all.extend_from_slice(env);
    Proc::start(
        name,
        &bin("rt-controller"),
        &[
            "run",
            "--config",
            cfg,
            "--duration",
            &d,
            "--record",
            &rec,
            "--summary",
            &sum,
            "--skip-preflight",
        ],
        &all,
        dir,
    )
}

/// Wait for `p` to exit with 0.
pub fn finish(p: &mut Proc, timeout: Duration, dir: &Path) {
    let status = p
        .wait_timeout(timeout)
        .unwrap_or_else(|| panic!("{} did not stop; logs in {}", p.name, dir.display()));
    assert!(
        status.success(),
        "{} exited with {status}; logs in {}\n{}",
        p.name,
        dir.display(),
        log_of(dir, &p.name)
    );
}

/// SIGTERM, then wait for exit 0.
pub fn stop(p: &mut Proc, dir: &Path) {
    p.signal(libc::SIGTERM);
    finish(p, Duration::from_secs(10), dir);
}

/// Text without ANSI colour sequences.
pub fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// A process's stderr (without colours).
pub fn log_of(dir: &Path, name: &str) -> String {
    strip_ansi(&std::fs::read_to_string(dir.join(format!("{name}.stderr"))).unwrap_or_default())
}

/// The number after `key` in `text` (`key=12` or `key 12.5`).
pub fn number_after(text: &str, key: &str) -> Option<f64> {
    let rest = &text[text.find(key)? + key.len()..];
    let s: String = rest
        .chars()
        .skip_while(|c| !c.is_ascii_digit())
        .take_while(|c| c.is_ascii_digit() || *c == '.')
        .collect();
    s.parse().ok()
}

pub use system_tests::{Recording, read_json};

/// Every actuated thrust in the recording is finite and in (0, P_max].
pub fn assert_thrust_in_range(rec: &Recording) {
    for (k, f) in rec.col("f_u").iter().enumerate() {
        assert!(
            f.is_finite() && *f > 0.0 && *f <= P_MAX,
            "row {k}: thrust {f} N outside (0, {P_MAX}]"
        );
    }
}

/// The distinct safe-state episodes of a recording: (first row, reason, rows).
pub fn episodes(rec: &Recording) -> Vec<(usize, String, usize)> {
    let safe = rec.col("safe");
    let reason = rec.text("reason");
    let mut out: Vec<(usize, String, usize)> = Vec::new();
    let mut prev = 0.0;
    for (k, (&s, r)) in safe.iter().zip(&reason).enumerate() {
        if s == 1.0 {
            match out.last_mut() {
                Some(last) if prev == 1.0 => last.2 += 1,
                _ => out.push((k, r.clone(), 1)),
            }
        }
        prev = s;
    }
    out
}

/// True when the safe state starting at `onset` is a stale or lost plant that really was
/// silent: no new measurement for more than 8 periods (`watchdog.stale_periods`) before
/// it. On this shared VM the plant side is sometimes descheduled that long (hypervisor
/// steal); the controller is right to hold the thrust then.
pub fn plant_stall(rec: &Recording, onset: usize) -> bool {
    let reason = &rec.text("reason")[onset];
    if !(reason.contains("stale") || reason.contains("lost")) || onset == 0 {
        return false;
    }
    let (t, seq) = (rec.col("t"), rec.col("seq"));
    let last_new = (1..onset)
        .rev()
        .find(|&k| seq[k] != seq[k - 1])
        .unwrap_or(0);
    t[onset] - t[last_new] > 8.5e-3
}

/// Safe-state episodes starting in rows [from, to) that are not plant stalls.
pub fn unexplained(rec: &Recording, from: usize, to: usize) -> Vec<(usize, String, usize)> {
    unexplained_except(rec, from, to, &[])
}

/// [`unexplained`], also leaving out the episodes starting at `known` rows.
pub fn unexplained_except(
    rec: &Recording,
    from: usize,
    to: usize,
    known: &[usize],
) -> Vec<(usize, String, usize)> {
    let stalls: Vec<_> = episodes(rec)
        .into_iter()
        .filter(|e| e.0 >= from && e.0 < to && !known.contains(&e.0))
        .collect();
    let (stalls, other): (Vec<_>, Vec<_>) = stalls.into_iter().partition(|e| plant_stall(rec, e.0));
    if !stalls.is_empty() {
        eprintln!("plant stalls (no new sample for > 8 periods; correct stale state): {stalls:?}");
    }
    other
}

fn print_latency(label: &str, s: &Value) {
    eprintln!(
        "{label}: cycles {} skipped {} overruns {} rejected {} | wake latency p50 {} us, p99 {} us, p99.9 {} us, max {} us | rt_fifo {}",
        s["cycles"],
        s["skipped_cycles"],
        s["overruns"],
        s["rejected_measurements"],
        s["wake_latency_p50_ns"].as_u64().unwrap_or(0) / 1000,
        s["wake_latency_p99_ns"].as_u64().unwrap_or(0) / 1000,
        s["wake_latency_p999_ns"].as_u64().unwrap_or(0) / 1000,
        s["wake_latency_max_ns"].as_u64().unwrap_or(0) / 1000,
        s["rt_fifo"],
    );
}

/// Ask for SCHED_FIFO on the calling thread; false when refused.
fn try_fifo(priority: i32) -> bool {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: sets the policy of the calling thread; `param` outlives the call.
    unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) == 0 }
}

// ---------------------------------------------------------------- the fault-injecting plant

/// What the test-side plant does to one measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Inject {
    /// The true state.
    Good,
    /// x1 = NaN.
    NanX1,
    /// x2 = +inf.
    InfX2,
    /// x1 offset by this many metres.
    JumpX1(f64),
    /// x1 and x2 repeat the last good sample (seq and time still advance).
    Frozen,
    /// The seq skips one number (one gap).
    SkipSeq,
    /// The sample published this many samples ago is published again (old seq and time).
    Replay(usize),
    /// t_valid_ns this many ns ahead.
    Future(u64),
    /// This schema version.
    Schema(u32),
}

/// One published measurement.
#[derive(Debug, Clone, Copy)]
pub struct Sent {
    /// Index of the command answered (1 = first).
    pub k: u64,
    /// Seq of the command answered.
    pub cmd_seq: u64,
    /// What was done to it.
    pub inject: Inject,
    /// Its seq.
    pub seq: u64,
}

/// What the plant saw and did.
#[derive(Debug, Default)]
pub struct PlantReport {
    /// Every measurement published.
    pub sent: Vec<Sent>,
    /// New commands received.
    pub commands: u64,
    /// Smallest and largest commanded thrust [N].
    pub f_min: f64,
    /// Largest commanded thrust [N].
    pub f_max: f64,
    /// Commands with a thrust outside (0, P_max] or not finite.
    pub bad_commands: u64,
}

/// The fault script: what to do to the measurement answering the k-th command.
pub type Script = Box<dyn Fn(u64) -> Inject + Send>;

/// A lockstep plant (as `rt-controller/tests/cycle_alloc.rs` and the emulator): waits for
/// each command, lets the held thrust act over skipped deadlines, integrates one period
/// with the new thrust and publishes the measurement valid at the next deadline, after
/// `script` had its way with it.
fn fake_plant(
    ipc: iceoryx2::config::Config,
    cfg: shield_config::Config,
    stop: Arc<AtomicBool>,
    progress: Arc<AtomicU64>,
    script: Script,
) -> PlantReport {
    if !try_fifo(70) {
        eprintln!("fake plant: SCHED_FIFO refused, normal scheduling");
    }
    let node = create_node(&ipc, "fault-plant").unwrap();
    let service = open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST).unwrap();
    let publisher = service.publisher_builder().create().unwrap();
    let mut report = PlantReport {
        f_min: f64::INFINITY,
        f_max: f64::NEG_INFINITY,
        ..PlantReport::default()
    };
    let board = loop {
        if stop.load(Ordering::Relaxed) {
            return report;
        }
        match open_board(&node, SERVICE_COMMAND) {
            Ok(b) => break b,
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    };
    let reader = board.reader_builder().create().unwrap();
    let entry = reader.entry::<ThrustCommand>(&0).unwrap();
    let event = open_event(&node, EVENT_COMMAND_READY).unwrap();
    let listener = event.listener_builder().create().unwrap();
    let period_s = cfg.cycle.period_s;
    let period_ns = (period_s * 1e9).round() as u64;
    let sub = cfg.simulate.plant_max_substep_s;
    let integ = ExponentialStep {
        substeps: (period_s / sub).ceil() as u32,
    };
    let p = cfg.plant.params;
    let mut state = cfg.plant.initial;
    let (mut t_s, mut held) = (0.0f64, cfg.controller.f_u0_n);
    let (mut last_cmd, mut seq, mut k) = (0u64, 0u64, 0u64);
    let mut clock_ns: Option<u64> = None;
    let mut history: Vec<PlantMeasurement> = Vec::with_capacity(64);
    let mut frozen: Option<(f64, f64)> = None;
    while !stop.load(Ordering::Relaxed) {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(10));
        let cmd: ThrustCommand = *entry.get();
        if cmd.seq == 0 || cmd.seq == last_cmd {
            continue;
        }
        last_cmd = cmd.seq;
        report.commands += 1;
        let f_ok = cmd.f_u_n.is_finite() && cmd.f_u_n > 0.0 && cmd.f_u_n <= P_MAX;
        if f_ok {
            report.f_min = report.f_min.min(cmd.f_u_n);
            report.f_max = report.f_max.max(cmd.f_u_n);
        } else {
            report.bad_commands += 1;
        }
        if let Some(t) = clock_ns
            && cmd.t_valid_ns > t
        {
            let gap = (cmd.t_valid_ns - t).min(100 * period_ns) as f64 * 1e-9;
            ExponentialStep {
                substeps: (gap / sub).ceil() as u32,
            }
            .advance(&p, t_s, &mut state, held, gap);
            t_s += gap;
        }
        let f = if f_ok { cmd.f_u_n } else { held };
        integ.advance(&p, t_s, &mut state, f, period_s);
        t_s += period_s;
        held = f;
        let valid = cmd.t_valid_ns + period_ns;
        clock_ns = Some(valid);
        k += 1;
        progress.store(k, Ordering::Release);
        let inject = script(k);
        let mut m = match inject {
            Inject::Replay(n) if history.len() > n => history[history.len() - 1 - n],
            _ => {
                seq += if inject == Inject::SkipSeq { 2 } else { 1 };
                PlantMeasurement {
                    seq,
                    t_valid_ns: valid,
                    cmd_seq_applied: cmd.seq,
                    x1_m: state.x1,
                    x2_mps: state.x2,
                    truth_z_m: state.z,
                    f_u_applied_n: f,
                    schema_version: SCHEMA_VERSION,
                    status: st::SENSOR_OK | st::EMULATED | st::LOCKSTEP,
                    truth_valid: 1,
                    _pad: 0,
                }
            }
        };
        match inject {
            Inject::NanX1 => m.x1_m = f64::NAN,
            Inject::InfX2 => m.x2_mps = f64::INFINITY,
            Inject::JumpX1(d) => m.x1_m += d,
            Inject::Frozen => {
                let last = history.last().copied().unwrap_or(m);
                let (x1, x2) = *frozen.get_or_insert((last.x1_m, last.x2_mps));
                m.x1_m = x1;
                m.x2_mps = x2;
            }
            Inject::Future(ns) => m.t_valid_ns += ns,
            Inject::Schema(v) => m.schema_version = v,
            Inject::Good | Inject::SkipSeq | Inject::Replay(_) => {}
        }
        if inject != Inject::Frozen {
            frozen = None;
        }
        publisher.send_copy(m).unwrap();
        if !matches!(inject, Inject::Replay(_)) {
            if history.len() == 64 {
                history.remove(0);
            }
            history.push(m);
        }
        report.sent.push(Sent {
            k,
            cmd_seq: cmd.seq,
            inject,
            seq: m.seq,
        });
    }
    report
}

/// Sets a flag when dropped (stops the plant thread even when a test fails).
struct SetOnDrop(Arc<AtomicBool>);

impl Drop for SetOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// A run of the real controller against the fault-injecting plant.
#[derive(Debug)]
pub struct FakeRun {
    /// Scratch directory (logs, recording, summary).
    pub dir: PathBuf,
    /// The recording.
    pub rec: Recording,
    /// The summary.
    pub summary: Value,
    /// The controller's log.
    pub log: String,
    /// The plant's side.
    pub plant: PlantReport,
}

impl FakeRun {
    /// Seqs of the measurements published with an injection matching `pred`.
    pub fn injected(&self, pred: impl Fn(Inject) -> bool) -> Vec<Sent> {
        self.plant
            .sent
            .iter()
            .filter(|s| pred(s.inject))
            .copied()
            .collect()
    }

    /// Thrust finite and in range in the recording and at the plant.
    pub fn assert_thrust_in_range(&self) {
        assert_thrust_in_range(&self.rec);
        assert_eq!(self.plant.bad_commands, 0, "commands outside (0, P_max]");
        assert!(
            self.plant.commands > 1000,
            "only {} commands",
            self.plant.commands
        );
        assert!(self.plant.f_min > 0.0 && self.plant.f_max <= P_MAX);
    }
}

/// Run `rt-controller` for `secs` against the fault-injecting plant; `during` runs in the
/// test thread while the controller runs (it gets the domain and the plant's progress k).
pub fn run_fake_plant(
    test: &str,
    secs: f64,
    replace: &[(&str, &str)],
    script: Script,
    during: impl FnOnce(&Domain, &AtomicU64),
) -> FakeRun {
    let _rt = exclusive();
    let domain = Domain::new(test);
    let dir = scratch(test);
    let cfg_path = test_config(&dir, replace);
    let cfg = shield_config::Config::load(Path::new(&cfg_path)).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let progress = Arc::new(AtomicU64::new(0));
    let _stop_plant = SetOnDrop(Arc::clone(&stop));
    let plant = {
        let (ipc, stop, progress) = (
            domain.config.clone(),
            Arc::clone(&stop),
            Arc::clone(&progress),
        );
        std::thread::spawn(move || fake_plant(ipc, cfg, stop, progress, script))
    };
    let mut ctl = controller(&dir, &domain, &cfg_path, secs, "rt-controller", &[]);
    during(&domain, &progress);
    finish(&mut ctl, Duration::from_secs_f64(secs + 20.0), &dir);
    stop.store(true, Ordering::Release);
    let plant = plant.join().unwrap();
    let rec = Recording::load(&dir.join("rt-controller.csv"));
    let summary = read_json(&dir.join("rt-controller.json"));
    let log = log_of(&dir, "rt-controller");
    print_latency(test, &summary);
    eprintln!(
        "{test}: safe-state episodes (row, reason, rows): {:?}",
        episodes(&rec)
    );
    assert_eq!(
        summary["rows_written"], summary["cycles"],
        "every cycle recorded"
    );
    FakeRun {
        dir,
        rec,
        summary,
        log,
        plant,
    }
}

/// Row of the recording in which the measurement with `seq` was first used.
fn row_of_seq(rec: &Recording, seq: u64) -> usize {
    rec.col("seq")
        .iter()
        .position(|&s| s == seq as f64)
        .unwrap_or_else(|| panic!("seq {seq} never used"))
}

/// Checks of a fault in the data the law would use (the recording shows the bad sample):
/// safe state with `reason` at most `max_detect` rows after the first bad sample, safe
/// while bad data lasts, a bumpless hand-back at most 50 + 30 rows after the last one, and
/// no further safe state. Returns (rows to detect, rows to recover, thrust step [N]).
fn check_data_fault(
    run: &FakeRun,
    bad: &[Sent],
    reason: &str,
    max_detect: usize,
) -> (usize, usize, f64) {
    let rec = &run.rec;
    assert!(!bad.is_empty(), "nothing injected");
    let safe = rec.col("safe");
    let reasons = rec.text("reason");
    let f = rec.col("f_u");
    let stop = rec.stop_row();
    let first_bad = row_of_seq(rec, bad[0].seq);
    let last_bad = rec
        .col("seq")
        .iter()
        .rposition(|&s| s == bad[bad.len() - 1].seq as f64)
        .unwrap();
    assert_eq!(safe[first_bad - 1], 0.0, "the law ran before the fault");
    let onset = (first_bad..stop)
        .find(|&k| safe[k] == 1.0)
        .unwrap_or_else(|| panic!("no safe state after the fault; {}", run.dir.display()));
    let detect = onset - first_bad;
    assert!(
        reasons[onset].contains(reason),
        "reason {:?}, expected {reason:?}",
        reasons[onset]
    );
    assert!(
        detect <= max_detect,
        "safe state {detect} rows after the first bad sample (allowed {max_detect})"
    );
    if let Some(k) = (onset..=last_bad).find(|&k| safe[k] != 1.0) {
        panic!("row {k}: the law took over while bad data lasted");
    }
    let back = (last_bad + 1..stop)
        .find(|&k| safe[k] == 0.0)
        .unwrap_or_else(|| {
            panic!(
                "no recovery after good data returned; {}",
                run.dir.display()
            )
        });
    let recover = back - last_bad;
    assert!(
        recover <= RECOVERY_SAMPLES + 30,
        "law back {recover} rows after the last bad sample"
    );
    let step = (f[back] - f[back - 1]).abs();
    assert!(
        step < BUMPLESS_N,
        "hand-back not bumpless: thrust step {step} N"
    );
    let again = unexplained(rec, back, stop);
    assert!(again.is_empty(), "safe again after recovery: {again:?}");
    run.assert_thrust_in_range();
    (detect, recover, step)
}

/// Checks of a fault the link rejects (out of order, from the future, schema): every
/// rejected sample counted, a safe state within 3 rows of each injection, the law back
/// before the end. Returns the reasons seen.
fn check_rejections(run: &FakeRun, bad: &[Sent]) -> Vec<String> {
    let rec = &run.rec;
    let safe = rec.col("safe");
    let reasons = rec.text("reason");
    let stop = rec.stop_row();
    assert_eq!(
        run.summary["rejected_measurements"].as_u64(),
        Some(bad.len() as u64),
        "every injected sample rejected and counted"
    );
    let mut seen = Vec::new();
    for s in bad {
        // The measurement answering command c arrives in the cycle of command c + 1,
        // which is row c of the recording (one row and one command per executed cycle).
        let row = s.cmd_seq as usize;
        let onset = (row..(row + 4).min(stop))
            .find(|&k| safe[k] == 1.0)
            .unwrap_or_else(|| {
                panic!(
                    "no safe state at the rejection of seq {} (row {row})",
                    s.seq
                )
            });
        seen.push(reasons[onset].clone());
    }
    let last = bad[bad.len() - 1].cmd_seq as usize;
    let back = (last..stop)
        .find(|&k| safe[k] == 0.0 && safe[k - 1] == 1.0)
        .expect("law back after the last rejection");
    assert!(
        back - last <= RECOVERY_SAMPLES + 30,
        "law back {} rows after the last rejection",
        back - last
    );
    let again = unexplained(rec, back, stop);
    assert!(again.is_empty(), "safe again after recovery: {again:?}");
    run.assert_thrust_in_range();
    seen.dedup();
    seen
}

// ---------------------------------------------------------------- measurement faults

#[test]
fn nan_in_x1_gives_safe_state_and_bumpless_recovery() {
    if in_slow_binary() {
        return;
    }
    let run = run_fake_plant(
        "fault_nan",
        3.0,
        &[],
        Box::new(|k| {
            if (1500..1700).contains(&k) {
                Inject::NanX1
            } else {
                Inject::Good
            }
        }),
        |_, _| {},
    );
    let bad = run.injected(|i| i == Inject::NanX1);
    let (d, r, step) = check_data_fault(&run, &bad, "non-finite measurement", 0);
    eprintln!(
        "NaN x1: safe {d} rows after the first NaN, law back {r} rows after the last, step {step:.1} N"
    );
}

#[test]
fn infinite_x2_gives_safe_state_and_bumpless_recovery() {
    if in_slow_binary() {
        return;
    }
    let run = run_fake_plant(
        "fault_inf",
        3.0,
        &[],
        Box::new(|k| {
            if (1500..1700).contains(&k) {
                Inject::InfX2
            } else {
                Inject::Good
            }
        }),
        |_, _| {},
    );
    let bad = run.injected(|i| i == Inject::InfX2);
    let (d, r, step) = check_data_fault(&run, &bad, "non-finite measurement", 0);
    eprintln!(
        "+inf x2: safe {d} rows after the first, law back {r} rows after the last, step {step:.1} N"
    );
}

#[test]
fn a_1m_jump_in_x1_gives_safe_state_and_bumpless_recovery() {
    if in_slow_binary() {
        return;
    }
    let run = run_fake_plant(
        "fault_jump",
        3.0,
        &[],
        Box::new(|k| {
            if (1500..1700).contains(&k) {
                Inject::JumpX1(1.0)
            } else {
                Inject::Good
            }
        }),
        |_, _| {},
    );
    let bad = run.injected(|i| matches!(i, Inject::JumpX1(_)));
    let (d, r, step) = check_data_fault(&run, &bad, "implausible displacement jump", 0);
    eprintln!(
        "1 m jump: safe {d} rows after the first, law back {r} rows after the last, step {step:.1} N"
    );
}

#[test]
fn a_frozen_sensor_is_detected_within_1s_as_inconsistent() {
    if in_slow_binary() {
        return;
    }
    frozen_sensor("fault_frozen", &[]);
}

#[test]
fn a_frozen_sensor_is_detected_within_1s_as_inconsistent_under_pi_ff() {
    if in_slow_binary() {
        return;
    }
    // The baseline law has no barrier: what the consistency check itself does.
    frozen_sensor("fault_frozen_piff", &[("kind", "\"pi-ff\"")]);
}

/// x1 and x2 frozen from k = 2000 (x2 about 0.86 mm/s: the thrust keeps the machine
/// moving) for 1.5 s; then good data, and an operator acknowledge at k = 3800 (a frozen
/// sensor latches: a person must look at it).
fn frozen_sensor(test: &str, replace: &[(&str, &str)]) {
    let acked: Arc<std::sync::Mutex<Option<OperatorResponse>>> = Arc::default();
    let acked2 = Arc::clone(&acked);
    let run = run_fake_plant(
        test,
        5.0,
        replace,
        Box::new(|k| {
            if (2000..3500).contains(&k) {
                Inject::Frozen
            } else {
                Inject::Good
            }
        }),
        move |domain, progress| {
            wait_for(Duration::from_secs(20), || {
                (progress.load(Ordering::Acquire) >= 3800).then_some(())
            });
            *acked2.lock().unwrap() = operator_request(domain, OperatorAction::Acknowledge);
        },
    );
    let bad = run.injected(|i| i == Inject::Frozen);
    let rec = &run.rec;
    let safe = rec.col("safe");
    let reasons = rec.text("reason");
    let t = rec.col("t");
    let x1 = rec.col("x1");
    let x2 = rec.col("x2");
    let stop = rec.stop_row();
    let first = row_of_seq(rec, bad[0].seq);
    let last = row_of_seq(rec, bad[bad.len() - 1].seq);
    assert!(
        x2[first] > 5e-4,
        "the machine was advancing: x2 = {} m/s",
        x2[first]
    );
    assert_eq!(x1[first], x1[last], "the test froze x1");
    let detected = (first..stop).find(|&k| safe[k] == 1.0);
    let within = detected.map(|k| (k - first, t[k] - t[first], reasons[k].clone()));
    let inconsistent = (first..stop)
        .find(|&k| reasons[k].contains("inconsistent measurement"))
        .map(|k| t[k] - t[first]);
    eprintln!(
        "frozen sensor: first \"inconsistent measurement\" {inconsistent:?} s after the freeze (freeze lasts {:.3} s), thrust held {:.0} N",
        t[last] - t[first],
        rec.col("f_u")[detected.unwrap_or(first)]
    );
    eprintln!(
        "frozen sensor (x1, x2 repeated from t = {:.3} s, x2 = {:.3e} m/s): detection {within:?}",
        t[first], x2[first]
    );
    run.assert_thrust_in_range();
    let (rows, secs, reason) = within.unwrap_or_else(|| {
        panic!(
            "DEFECT: a frozen sensor (x1, x2 repeated for {} samples while advancing) was never detected; {}",
            bad.len(),
            run.dir.display()
        )
    });
    assert!(
        reason.contains("inconsistent measurement"),
        "DEFECT: frozen sensor: safe state after {secs:.3} s as {reason:?}, not \"inconsistent measurement\" (which came {inconsistent:?} s after the freeze)"
    );
    assert!(
        secs <= 1.0,
        "DEFECT: frozen sensor detected only after {secs:.3} s ({rows} rows)"
    );
    // Latched until acknowledged, then a bumpless hand-back.
    let ack = acked.lock().unwrap().expect("acknowledge answered");
    assert_eq!(ack.accepted, 1, "acknowledge accepted: {ack:?}");
    let ack_k = run.plant.sent.iter().find(|s| s.k == 3800).unwrap().cmd_seq as usize;
    let back = (first + rows..stop)
        .find(|&k| safe[k] == 0.0)
        .unwrap_or_else(|| {
            panic!(
                "DEFECT: no recovery after good data returned and an accepted acknowledge (reason at the end {:?}); {}",
                reasons[stop - 1],
                run.dir.display()
            )
        });
    let f = rec.col("f_u");
    let step = (f[back] - f[back - 1]).abs();
    eprintln!(
        "frozen sensor: latched until the acknowledge at t = {:.3} s, law back at t = {:.3} s, step {step:.1} N",
        t[ack_k], t[back]
    );
    assert!(
        back >= ack_k,
        "the law took over before the acknowledge (row {back} < {ack_k})"
    );
    assert!(step < BUMPLESS_N, "thrust step {step} N");
}

#[test]
fn a_single_sequence_gap_is_tolerated_and_counted() {
    if in_slow_binary() {
        return;
    }
    let run = run_fake_plant(
        "fault_gap",
        3.0,
        &[],
        Box::new(|k| {
            if k == 1500 {
                Inject::SkipSeq
            } else {
                Inject::Good
            }
        }),
        |_, _| {},
    );
    let rec = &run.rec;
    let seq = rec.col("seq");
    let safe = rec.col("safe");
    let stop = rec.stop_row();
    let jumps = seq.windows(2).filter(|w| w[1] - w[0] == 2.0).count();
    assert_eq!(jumps, 1, "the recording shows the one gap");
    let start = safe.iter().position(|&s| s == 0.0).unwrap();
    let unexpected = unexplained(rec, start, stop);
    assert!(
        unexpected.is_empty() && safe[start..stop].iter().filter(|&&x| x == 1.0).count() < 200,
        "a single gap must not cause a safe state: {:?}",
        episodes(rec)
    );
    run.assert_thrust_in_range();
    let gaps = &run.summary["sequence_gaps"];
    eprintln!("single gap: no safe state; summary sequence_gaps = {gaps}");
    assert_eq!(
        gaps.as_u64(),
        Some(1),
        "DEFECT: the gap is not counted in summary.json (key sequence_gaps)"
    );
}

#[test]
fn a_sequence_gap_storm_gives_safe_state_and_recovery() {
    if in_slow_binary() {
        return;
    }
    // Every 10th sample skips a seq for 0.5 s: 50 gaps; 20 within 1000 periods trip.
    let run = run_fake_plant(
        "fault_gapstorm",
        3.0,
        &[],
        Box::new(|k| {
            if (1500..2000).contains(&k) && k % 10 == 0 {
                Inject::SkipSeq
            } else {
                Inject::Good
            }
        }),
        |_, _| {},
    );
    let gaps = run.injected(|i| i == Inject::SkipSeq);
    assert_eq!(gaps.len(), 50);
    // Safe at the 20th gap (not before), held while the storm lasts, back after it.
    let rec = &run.rec;
    let safe = rec.col("safe");
    let first_gap = row_of_seq(rec, gaps[0].seq);
    let twentieth = row_of_seq(rec, gaps[19].seq);
    let early = unexplained(rec, first_gap, twentieth);
    assert!(
        early.is_empty() && safe[first_gap] == 0.0,
        "safe before the 20th gap: {early:?}"
    );
    let (d, r, step) = check_data_fault(&run, &gaps[19..], "sequence gap storm", 0);
    eprintln!(
        "gap storm: safe {d} rows after the 20th gap, law back {r} rows after the last, step {step:.1} N"
    );
}

#[test]
fn out_of_order_samples_are_rejected_and_counted() {
    if in_slow_binary() {
        return;
    }
    let at = [1500, 1700, 1900, 2100, 2300];
    let run = run_fake_plant(
        "fault_outoforder",
        3.0,
        &[],
        Box::new(move |k| {
            if at.contains(&k) {
                Inject::Replay(3)
            } else {
                Inject::Good
            }
        }),
        |_, _| {},
    );
    let bad = run.injected(|i| matches!(i, Inject::Replay(_)));
    assert_eq!(bad.len(), 5);
    let reasons = check_rejections(&run, &bad);
    eprintln!(
        "out of order: {} rejected (summary {}), reasons {reasons:?}, episodes {:?}",
        bad.len(),
        run.summary["rejected_measurements"],
        episodes(&run.rec)
    );
}

#[test]
fn samples_from_the_future_are_rejected_and_counted() {
    if in_slow_binary() {
        return;
    }
    let at = [1500, 1800, 2100];
    let run = run_fake_plant(
        "fault_future",
        3.0,
        &[],
        Box::new(move |k| {
            if at.contains(&k) {
                Inject::Future(1_000_000_000)
            } else {
                Inject::Good
            }
        }),
        |_, _| {},
    );
    let bad = run.injected(|i| matches!(i, Inject::Future(_)));
    assert_eq!(bad.len(), 3);
    let reasons = check_rejections(&run, &bad);
    eprintln!(
        "future timestamp (+1 s): {} rejected (summary {}), reasons {reasons:?}",
        bad.len(),
        run.summary["rejected_measurements"]
    );
}

#[test]
fn schema_99_measurements_are_refused_naming_both_versions() {
    if in_slow_binary() {
        return;
    }
    let run = run_fake_plant(
        "fault_schema",
        3.0,
        &[],
        Box::new(|k| {
            if (1500..1800).contains(&k) {
                Inject::Schema(99)
            } else {
                Inject::Good
            }
        }),
        |_, _| {},
    );
    let bad = run.injected(|i| i == Inject::Schema(99));
    assert_eq!(bad.len(), 300);
    assert_eq!(
        run.summary["rejected_measurements"].as_u64(),
        Some(300),
        "every schema-99 sample refused and counted"
    );
    let rec = &run.rec;
    let safe = rec.col("safe");
    let reasons = rec.text("reason");
    let seq = rec.col("seq");
    let f = rec.col("f_u");
    let stop = rec.stop_row();
    // While refused, the recording repeats the last accepted seq; safe throughout.
    let first = bad[0].cmd_seq as usize;
    assert_eq!(safe[first - 1], 0.0, "the law ran before");
    let after = seq
        .iter()
        .position(|&s| s > bad[bad.len() - 1].seq as f64)
        .unwrap();
    let onset = (first..first + 4)
        .find(|&k| safe[k] == 1.0)
        .expect("safe at the first refused sample");
    assert!((onset..after).all(|k| safe[k] == 1.0), "safe while refused");
    let back = (after..stop)
        .find(|&k| safe[k] == 0.0)
        .expect("law back with schema 1 data");
    assert!(
        back - after <= RECOVERY_SAMPLES + 30,
        "law back {} rows after good data",
        back - after
    );
    let again = unexplained(rec, back, stop);
    assert!(again.is_empty(), "safe again after recovery: {again:?}");
    let step = (f[back] - f[back - 1]).abs();
    assert!(step < BUMPLESS_N, "thrust step {step} N");
    run.assert_thrust_in_range();
    let needle = format!("peer speaks version 99, this build speaks version {SCHEMA_VERSION}");
    let line = run.log.lines().find(|l| l.contains(&needle));
    assert!(line.is_some(), "the log names both versions: {}", run.log);
    eprintln!(
        "schema 99: {} refused (summary {}), safe {} rows after the first ({:?}), law back {} rows after schema 1 data, step {step:.1} N; log: {}",
        bad.len(),
        run.summary["rejected_measurements"],
        onset - first,
        reasons[onset],
        back - after,
        line.unwrap_or("").trim()
    );
}

/// Send one operator request over iceoryx2 (as the HMI would) and wait for the answer.
pub fn operator_request(domain: &Domain, action: OperatorAction) -> Option<OperatorResponse> {
    let node = create_node(&domain.config, "fault-test-operator").ok()?;
    let service = open_operator_service(&node).ok()?;
    let client = service.client_builder().create().ok()?;
    for attempt in 0..5u64 {
        let req = OperatorRequest {
            request_id: 4200 + attempt,
            t_valid_ns: mono_ns(),
            value_mps: 0.0,
            action: action.as_u32(),
            schema_version: SCHEMA_VERSION,
        };
        let pending = client.send_copy(req).ok()?;
        let answer = wait_for(Duration::from_secs(1), || {
            pending.receive().ok().flatten().map(|r| *r.payload())
        });
        if answer.is_some() {
            return answer;
        }
    }
    None
}

// ---------------------------------------------------------------- process faults

/// The emulator killed with SIGKILL mid-advance `rounds` times in a row under one
/// controller, restarted each time: safe state within 10 periods of the last measurement,
/// thrust in range, bumpless recovery, and the same number of iceoryx2 files and
/// controller file descriptors in the last round as in the first.
pub fn emulator_kill_rounds(test: &str, rounds: usize) {
    let _rt = exclusive();
    let domain = Domain::new(test);
    let dir = scratch(test);
    let cfg = test_config(&dir, &[]);
    let files_before = domain.resources();
    let mut ctl = controller(&dir, &domain, &cfg, 3600.0, "rt-controller", &[]);
    let tel = Sub::<ControllerTelemetry>::open(&domain, "fault-test-telemetry", SERVICE_TELEMETRY);
    let (mut fds, mut files, mut kill_t) = (Vec::new(), Vec::new(), Vec::new());
    let started = Instant::now();
    for round in 1..=rounds + 1 {
        let mut emu = emulator(&dir, &domain, &cfg, &format!("plant-emulator-{round}"));
        // Law active and the machine advancing again.
        let moving = tel.wait(Duration::from_secs(10), |t| t.safe == 0 && t.x2_mps > 2e-4);
        assert!(
            moving.is_some(),
            "round {round}: law not active again; {}",
            dir.display()
        );
        std::thread::sleep(Duration::from_millis(150));
        if round == rounds + 1 {
            // The last restart only shows the recovery.
            stop(&mut ctl, &dir);
            stop(&mut emu, &dir);
            break;
        }
        fds.push(count_fds(ctl.pid()));
        files.push(domain.resources());
        kill_t.push(tel.latest().map_or(0.0, |t| t.t_s));
        emu.signal(libc::SIGKILL);
        emu.wait_timeout(Duration::from_secs(2))
            .expect("emulator killed");
        let safe = tel.wait(Duration::from_secs(2), |t| t.safe == 1);
        assert!(
            safe.is_some(),
            "round {round}: no safe state after the kill"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    drop(tel);
    let secs = started.elapsed().as_secs_f64();
    let rec = Recording::load(&dir.join("rt-controller.csv"));
    let s = read_json(&dir.join("rt-controller.json"));
    print_latency(test, &s);
    assert_eq!(s["rows_written"], s["cycles"], "every cycle recorded");
    assert_eq!(rec.rows.len() as u64, s["cycles"].as_u64().unwrap());
    assert_thrust_in_range(&rec);
    let (t, safe, seq, f) = (
        rec.col("t"),
        rec.col("safe"),
        rec.col("seq"),
        rec.col("f_u"),
    );
    let reasons = rec.text("reason");
    let stop_row = rec.stop_row();
    let mut periods = Vec::new();
    let mut steps = Vec::new();
    let mut onsets = Vec::new();
    for (round, &tk) in kill_t.iter().enumerate() {
        let onset = (1..stop_row)
            .find(|&k| t[k] > tk && safe[k] == 1.0)
            .unwrap_or_else(|| panic!("round {}: no safe state in the recording", round + 1));
        let last_new = (1..onset).rev().find(|&k| seq[k] != seq[k - 1]).unwrap();
        let n = onset - last_new;
        assert!(
            n <= 10,
            "round {}: safe state {n} periods after the last measurement",
            round + 1
        );
        assert!(
            reasons[onset].contains("stale") || reasons[onset].contains("lost"),
            "round {}: reason {:?}",
            round + 1,
            reasons[onset]
        );
        let back = (onset..stop_row)
            .find(|&k| safe[k] == 0.0)
            .unwrap_or_else(|| panic!("round {}: no recovery", round + 1));
        let step = (f[back] - f[back - 1]).abs();
        assert!(
            step < BUMPLESS_N,
            "round {}: thrust step {step} N at the take-over",
            round + 1
        );
        periods.push(n);
        steps.push(step);
        onsets.push(onset);
    }
    // Every other safe state of the run is a plant stall (or the start-up, or the stop).
    let during = unexplained_except(&rec, 1, stop_row, &onsets);
    eprintln!(
        "{rounds} kills in {secs:.1} s: safe state after {periods:?} periods, take-over steps max {:.1} N; fds per round {fds:?}; iceoryx2 files per round {files:?} (before start {files_before}, after stop {})",
        steps.iter().copied().fold(0.0, f64::max),
        domain.resources()
    );
    assert!(
        during.is_empty(),
        "safe-state episodes other than the kills: {during:?}"
    );
    assert!(
        fds[rounds - 1] <= fds[0] + 2,
        "controller file descriptors grew: {fds:?}"
    );
    assert!(
        files[rounds - 1] <= files[0],
        "iceoryx2 files under the prefix grew: {files:?}"
    );
}

#[test]
fn emulator_killed_mid_advance_twice_safe_state_and_bumpless_recovery() {
    if in_slow_binary() {
        return;
    }
    emulator_kill_rounds("fault_killemu", 2);
}

#[test]
fn killed_controller_gives_emulator_safe_thrust_and_a_restarted_controller_reconnects() {
    if in_slow_binary() {
        return;
    }
    let _rt = exclusive();
    let domain = Domain::new("fault_killctl");
    let dir = scratch("fault_killctl");
    let cfg_path = test_config(&dir, &[]);
    let cfg = shield_config::Config::load(Path::new(&cfg_path)).unwrap();
    let timeout_ms = cfg.emulator.command_timeout_s * 1e3;
    let mut emu = emulator(&dir, &domain, &cfg_path, "plant-emulator");
    let mut ctl = controller(&dir, &domain, &cfg_path, 60.0, "rt-controller-1", &[]);
    let meas = Sub::<PlantMeasurement>::open(&domain, "fault-test-meas", SERVICE_MEASUREMENT);
    let advancing = meas.wait(Duration::from_secs(10), |m| {
        m.status & st::LOCKSTEP != 0 && m.x2_mps > 5e-4
    });
    assert!(
        advancing.is_some(),
        "stack not advancing; {}",
        dir.display()
    );
    ctl.signal(libc::SIGKILL);
    let killed_ns = mono_ns();
    ctl.wait_timeout(Duration::from_secs(2))
        .expect("controller killed");
    let m = meas
        .wait(Duration::from_secs(2), |m| {
            m.status & st::SAFE_BEHAVIOUR != 0
        })
        .expect("SAFE_BEHAVIOUR measurements after the kill");
    let seen_ms = (mono_ns() - killed_ns) as f64 * 1e-6;
    assert_eq!(
        m.f_u_applied_n, cfg.emulator.safe_thrust_n,
        "the emulator's safe thrust"
    );
    assert!(
        wait_for(Duration::from_secs(2), || log_of(&dir, "plant-emulator")
            .contains("controller lost")
            .then_some(()))
        .is_some()
    );
    let log = log_of(&dir, "plant-emulator");
    let silent_ms = number_after(&log, "controller lost: no new command for").unwrap();
    eprintln!(
        "controller killed: emulator says \"controller lost\" after {silent_ms} ms (timeout {timeout_ms} ms); SAFE_BEHAVIOUR seen by the test {seen_ms:.1} ms after the kill, thrust {} N",
        m.f_u_applied_n
    );
    assert!(
        silent_ms >= timeout_ms && silent_ms <= timeout_ms + 20.0,
        "detected after {silent_ms} ms, timeout {timeout_ms} ms"
    );
    std::thread::sleep(Duration::from_millis(300));
    let m = meas.latest().expect("measurements keep coming");
    assert!(m.status & st::SAFE_BEHAVIOUR != 0 && m.f_u_applied_n == cfg.emulator.safe_thrust_n);

    // Restarted as systemd would (Restart=on-failure), with a notify socket.
    let sock_path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let restarted = Instant::now();
    let mut ctl2 = controller(
        &dir,
        &domain,
        &cfg_path,
        60.0,
        "rt-controller-2",
        &[("NOTIFY_SOCKET", sock_path.to_str().unwrap())],
    );
    let mut buf = [0u8; 512];
    let ready = wait_for(Duration::from_secs(10), || {
        let n = sock.recv(&mut buf).ok()?;
        String::from_utf8_lossy(&buf[..n])
            .contains("READY=1")
            .then_some(())
    });
    let ready_ms = restarted.elapsed().as_secs_f64() * 1e3;
    assert!(
        ready.is_some(),
        "no READY=1 from the restarted controller; {}",
        dir.display()
    );
    let back = meas.wait(Duration::from_secs(5), |m| {
        m.status & st::SAFE_BEHAVIOUR == 0 && m.status & st::LOCKSTEP != 0
    });
    assert!(back.is_some(), "emulator not back in lockstep");
    std::thread::sleep(Duration::from_millis(500));
    stop(&mut ctl2, &dir);
    let log2 = log_of(&dir, "rt-controller-2");
    let emu_log = log_of(&dir, "plant-emulator");
    let cleaned = number_after(&log2, "cleaned_stale_nodes=").unwrap_or(0.0);
    eprintln!(
        "restarted controller: READY after {ready_ms:.0} ms, cleaned_stale_nodes = {cleaned}, emulator: {}",
        emu_log
            .lines()
            .find(|l| l.contains("controller back"))
            .unwrap_or("<no controller back line>")
    );
    // The law runs again: READY (systemd) after the first good cycle.
    assert!(log2.contains("ready: first good cycle ran"), "{log2}");
    assert!(
        cleaned > 0.0 || emu_log.contains("controller back"),
        "neither stale nodes cleaned nor the board re-created"
    );
    assert!(emu_log.contains("controller back"), "{emu_log}");
    let rec = Recording::load(&dir.join("rt-controller-2.csv"));
    assert_thrust_in_range(&rec);
    assert!(
        rec.col("safe").contains(&0.0),
        "the law ran after the restart"
    );
    // The take-over of a machine held by the emulator's safe thrust is bumpless: no
    // thrust step at the actuator, the shield never pushed back, no safe state.
    let (fa, x2) = (rec.col("f_u_applied"), rec.col("x2"));
    let stop_row = rec.stop_row();
    let max_step = (2..stop_row)
        .map(|k| (fa[k] - fa[k - 1]).abs())
        .fold(0.0, f64::max);
    let min_x2 = x2[1..stop_row]
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    let eps = unexplained(&rec, 1, stop_row);
    eprintln!(
        "take-over after the restart: largest step of the applied thrust {max_step:.0} N per cycle, smallest x2 {min_x2:.3e} m/s, safe states {eps:?}"
    );
    assert!(
        eps.is_empty(),
        "DEFECT: safe state after taking over from the emulator's safe behaviour: {eps:?}; {}",
        dir.display()
    );
    assert!(
        max_step < 5e5,
        "DEFECT: applied thrust stepped {max_step} N at the take-over"
    );
    assert!(
        min_x2 > -1e-4,
        "DEFECT: the shield was pushed back (x2 = {min_x2} m/s)"
    );
    stop(&mut emu, &dir);
    drop(meas);
}

/// SIGTERM while advancing (optionally under a load process started with `load`): the
/// last rows are the safe state "service stopping", the recording and the summary are
/// complete, exit 0.
pub fn sigterm_while_advancing(test: &str, load: Option<&[&str]>) {
    let _rt = exclusive();
    let domain = Domain::new(test);
    let dir = scratch(test);
    let cfg = test_config(&dir, &[]);
    let mut emu = emulator(&dir, &domain, &cfg, "plant-emulator");
    let mut ctl = controller(&dir, &domain, &cfg, 300.0, "rt-controller", &[]);
    let tel = Sub::<ControllerTelemetry>::open(&domain, "fault-test-telemetry", SERVICE_TELEMETRY);
    assert!(
        tel.wait(Duration::from_secs(10), |t| t.safe == 0 && t.x2_mps > 5e-4)
            .is_some(),
        "not advancing; {}",
        dir.display()
    );
    let stress = load.map(|args| Proc::start("stress-ng", Path::new("stress-ng"), args, &[], &dir));
    std::thread::sleep(Duration::from_secs(if stress.is_some() { 5 } else { 1 }));
    let before = tel.latest().expect("telemetry");
    ctl.signal(libc::SIGTERM);
    let t0 = Instant::now();
    finish(&mut ctl, Duration::from_secs(10), &dir);
    let exit_ms = t0.elapsed().as_secs_f64() * 1e3;
    if let Some(mut p) = stress {
        p.signal(libc::SIGTERM);
        let _ = p.wait_timeout(Duration::from_secs(10));
    }
    drop(tel);
    stop(&mut emu, &dir);
    let s = read_json(&dir.join("rt-controller.json"));
    print_latency(test, &s);
    let rec = Recording::load(&dir.join("rt-controller.csv"));
    let cycles = s["cycles"].as_u64().unwrap();
    assert_eq!(
        rec.rows.len() as u64,
        cycles,
        "rows in the CSV == summary cycles"
    );
    assert_eq!(s["rows_written"].as_u64(), Some(cycles));
    assert_eq!(s["records"].as_u64(), Some(cycles));
    assert_eq!(s["dropped_records"].as_u64(), Some(0));
    assert_thrust_in_range(&rec);
    let safe = rec.col("safe");
    let reasons = rec.text("reason");
    let f = rec.col("f_u");
    let first = rec.stop_row();
    let n = rec.rows.len() - first;
    assert!(
        (first..rec.rows.len()).all(|k| safe[k] == 1.0 && reasons[k] == "service stopping"),
        "the stopping rows"
    );
    assert_eq!(n, STOP_ROWS, "stopping ramp rows");
    assert_eq!(safe[first - 1], 0.0, "advancing when the signal came");
    // Safe action "hold": the thrust of the last second of advance, reached
    // at the configured rate (1e6 N/s): no step (a cycle after skipped
    // deadlines may move up to 1e6 N/s times its longer interval).
    let t = rec.col("t");
    for k in first..rec.rows.len() {
        let allowed = 1e6 * (t[k] - t[k - 1]).max(1e-3) + 1e4;
        assert!(
            (f[k] - f[k - 1]).abs() <= allowed,
            "thrust step {} N while stopping at row {k}",
            (f[k] - f[k - 1]).abs()
        );
    }
    assert!(log_of(&dir, "rt-controller").contains("stopping: thrust to the safe state"));
    eprintln!(
        "SIGTERM at t = {:.3} s (x2 = {:.3e} m/s): exit 0 after {exit_ms:.0} ms, {n} stopping rows holding {:.0} N, {cycles} rows == cycles",
        before.t_s, before.x2_mps, f[first]
    );
}

#[test]
fn sigterm_while_advancing_stops_in_the_safe_state_with_everything_flushed() {
    if in_slow_binary() {
        return;
    }
    sigterm_while_advancing("fault_sigterm", None);
}

// ---------------------------------------------------------------- HMI

/// Operator token of the HMI tests.
pub const TOKEN: &str = "fault-token-9c1e5d";
/// V_max of the embedded profile [m/s].
pub const V_MAX_MPS: f64 = 0.005;

/// A response: status and body.
#[derive(Debug)]
pub struct Http {
    /// Status code.
    pub status: u16,
    /// Body.
    pub body: String,
}

/// Send `head` + `body` on a new connection and read the response (Connection: close).
pub fn http_raw(port: u16, head: &str, body: &[u8]) -> Result<Http, String> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).map_err(|e| e.to_string())?;
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .map_err(|e| e.to_string())?;
    s.write_all(head.as_bytes()).map_err(|e| e.to_string())?;
    // The server may answer (413, 401) before reading the body.
    let _ = s.write_all(body);
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (h, b) = text
        .split_once("\r\n\r\n")
        .ok_or_else(|| format!("no response head: {text:?}"))?;
    let status = h
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| format!("bad status line: {h}"))?;
    Ok(Http {
        status,
        body: b.to_owned(),
    })
}

/// Send `head`, then `body` in 16 KiB pieces while reading: the server may answer (413)
/// and close before the body is through. Returns the status.
pub fn upload(port: u16, head: &str, body: &[u8]) -> Result<u16, String> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).map_err(|e| e.to_string())?;
    s.write_all(head.as_bytes()).map_err(|e| e.to_string())?;
    s.set_read_timeout(Some(Duration::from_millis(2)))
        .map_err(|e| e.to_string())?;
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let complete = |g: &[u8]| g.windows(4).any(|w| w == b"\r\n\r\n");
    for piece in body.chunks(16 * 1024) {
        if let Ok(n) = s.read(&mut buf) {
            got.extend_from_slice(&buf[..n]);
        }
        if complete(&got) || s.write_all(piece).is_err() {
            break;
        }
    }
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .map_err(|e| e.to_string())?;
    while !complete(&got) {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
        }
    }
    let text = String::from_utf8_lossy(&got).into_owned();
    text.split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| format!("no answer: {text:?}"))
}

/// One request; `Content-Length` for POST.
pub fn http(port: u16, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Http {
    let mut head = format!("{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n");
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    if method == "POST" {
        head.push_str(&format!(
            "Content-Type: application/json\r\nContent-Length: {}\r\n",
            body.len()
        ));
    }
    head.push_str("\r\n");
    http_raw(port, &head, body).unwrap_or_else(|e| panic!("{method} {path}: {e}"))
}

/// POST /api/command with an optional `Authorization` value.
pub fn post_command(port: u16, auth: Option<&str>, body: &[u8]) -> Http {
    let h: Vec<(&str, &str)> = auth.map(|a| ("Authorization", a)).into_iter().collect();
    http(port, "POST", "/api/command", &h, body)
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `hmi-bridge` on a free port, answering /healthz.
pub fn bridge(dir: &Path, domain: &Domain, cfg: &str, name: &str, token: &str) -> (Proc, u16) {
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let p = Proc::start(
        name,
        &bin("hmi-bridge"),
        &["--config", cfg, "--listen", &listen],
        &[
            ("SHIELD_IPC_PREFIX", &domain.tag),
            ("SHIELD_HMI_TOKEN", token),
            ("RUST_LOG", "info"),
        ],
        dir,
    );
    let up = wait_for(Duration::from_secs(20), || {
        http_raw(
            port,
            "GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
            b"",
        )
        .ok()
        .filter(|r| r.status == 200)
    });
    assert!(up.is_some(), "{name} not up on {listen}");
    (p, port)
}

/// xorshift64*, seeded: the fuzz is the same on every run.
#[derive(Debug)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a non-zero seed.
    pub fn new(seed: u64) -> Rng {
        Rng(seed.max(1))
    }
    /// Next 64 random bits.
    pub fn bits(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    /// Uniform in [0, n).
    pub fn below(&mut self, n: u64) -> u64 {
        self.bits() % n.max(1)
    }
    /// One of `xs`.
    pub fn pick<'a>(&mut self, xs: &[&'a str]) -> &'a str {
        xs[self.below(xs.len() as u64) as usize]
    }
}

const ACTIONS: [&str; 4] = ["hold", "resume", "set_velocity", "acknowledge"];

fn json_string(r: &mut Rng) -> String {
    let pieces = [
        "a",
        "hold",
        "HOLD",
        " ",
        "\\n",
        "\\\"",
        "\\u0000",
        "\\ud83d",
        "é",
        "set_velocity",
        "_",
        "0",
        "{",
        "]",
        "\\\\",
        "resume",
        "action",
        "∞",
        "NaN",
    ];
    let n = r.below(5);
    let s: String = (0..n).map(|_| r.pick(&pieces)).collect();
    format!("\"{s}\"")
}

fn json_value(r: &mut Rng, depth: u32) -> String {
    let kinds = if depth == 0 { 5 } else { 8 };
    match r.below(kinds) {
        0 => "null".into(),
        1 => r.pick(&["true", "false"]).into(),
        2 => r
            .pick(&[
                "0",
                "-0",
                "1",
                "-1",
                "0.003",
                "0.005",
                "0.0051",
                "-0.0001",
                "1e308",
                "-1e-320",
                "1E400",
                "NaN",
                "Infinity",
                "12345678901234567890",
                "0.1e-2",
                "01",
                "1.",
                "-",
            ])
            .into(),
        3 => json_string(r),
        4 => format!("\"{}\"", r.pick(&ACTIONS)),
        5 | 6 => {
            let n = r.below(4);
            let fields: Vec<String> = (0..n)
                .map(|_| {
                    let key = match r.below(6) {
                        0 | 1 => "\"action\"".to_string(),
                        2 => "\"value_mps\"".to_string(),
                        3 => format!(
                            "\"{}\"",
                            r.pick(&["Action", "ACTION", "action ", "", "value", "token"])
                        ),
                        _ => json_string(r),
                    };
                    format!("{key}:{}", json_value(r, depth - 1))
                })
                .collect();
            format!("{{{}}}", fields.join(","))
        }
        _ => {
            let n = r.below(4);
            let items: Vec<String> = (0..n).map(|_| json_value(r, depth - 1)).collect();
            format!("[{}]", items.join(","))
        }
    }
}

/// Bodies the bridge must refuse: valid-looking ones with one thing wrong.
const NEAR_MISSES: [&str; 20] = [
    r#"{"action":"hold","x":1}"#,
    r#"{"action":"HOLD"}"#,
    r#"{"action":" hold"}"#,
    r#"{"action":"set_velocity"}"#,
    r#"{"action":"set_velocity","value_mps":0.0051}"#,
    r#"{"action":"set_velocity","value_mps":-0.0001}"#,
    r#"{"action":"set_velocity","value_mps":"NaN"}"#,
    r#"{"action":"set_velocity","value_mps":"-inf"}"#,
    r#"{"action":"set_velocity","value_mps":"0.001"}"#,
    r#"{"action":"set_velocity","value_mps":1e308}"#,
    r#"{"action":"set_velocity","value_mps":null}"#,
    r#"{"action":"set_velocity","value_mps":[0.001]}"#,
    r#"{"action":["hold"]}"#,
    r#"{"action":null}"#,
    r#"{"action":1}"#,
    r#"[{"action":"hold"}]"#,
    r#""{\"action\":\"hold\"}""#,
    r#"{"action":"hold""#,
    r#"{"action":"hold"}}"#,
    r#"{"action":"acknowledge","token":"fault-token-9c1e5d"}"#,
];

/// One fuzz body: random bytes, random JSON, a near miss, or a valid command with a few
/// bytes changed.
pub fn fuzz_body(r: &mut Rng) -> Vec<u8> {
    match r.below(4) {
        0 => {
            let n = r.below(600);
            (0..n).map(|_| r.bits() as u8).collect()
        }
        1 => json_value(r, 3).into_bytes(),
        2 => NEAR_MISSES[r.below(NEAR_MISSES.len() as u64) as usize]
            .as_bytes()
            .to_vec(),
        _ => {
            let base = [
                r#"{"action":"hold"}"#,
                r#"{"action":"resume"}"#,
                r#"{"action":"acknowledge"}"#,
                r#"{"action":"set_velocity","value_mps":0.001}"#,
            ];
            let mut b = base[r.below(4) as usize].as_bytes().to_vec();
            for _ in 0..1 + r.below(4) {
                let i = r.below(b.len() as u64 + 1) as usize;
                match r.below(3) {
                    0 if i < b.len() => b[i] = r.bits() as u8,
                    1 => b.insert(i, r.bits() as u8),
                    _ if i < b.len() => {
                        b.remove(i);
                    }
                    _ => b.push(b'}'),
                }
            }
            b
        }
    }
}

/// Would the bridge accept `body` as a command (README: JSON object with only `action`
/// and `value_mps`, a known action, for set_velocity a finite number in [0, V_max])?
/// Such bodies are not sent: the fuzz must never command anything.
pub fn acceptable(body: &[u8]) -> bool {
    let Ok(v) = serde_json::from_slice::<Value>(body) else {
        return false;
    };
    let Some(o) = v.as_object() else {
        return false;
    };
    if o.keys().any(|k| k != "action" && k != "value_mps") {
        return false;
    }
    match o.get("action").and_then(Value::as_str) {
        Some("set_velocity") => o
            .get("value_mps")
            .and_then(Value::as_f64)
            .is_some_and(|v| v.is_finite() && (0.0..=V_MAX_MPS).contains(&v)),
        Some(a) => ACTIONS.contains(&a),
        None => false,
    }
}

/// Fuzz `POST /api/command` with `count` bodies from `seed`, one every `spacing`; with
/// `mixed_auth` a third without a token, a third with a wrong one, a third with the right
/// one, else all with the right one. Every answer must be 4xx. Returns (status -> count,
/// bodies skipped as acceptable).
pub fn fuzz_commands(
    port: u16,
    seed: u64,
    count: usize,
    spacing: Duration,
    mixed_auth: bool,
) -> (Vec<(u16, usize)>, usize) {
    let mut r = Rng::new(seed);
    let mut hist: Vec<(u16, usize)> = Vec::new();
    let mut skipped = 0;
    let bearer = format!("Bearer {TOKEN}");
    let start = Instant::now();
    let mut sent = 0usize;
    while sent < count {
        let body = fuzz_body(&mut r);
        if acceptable(&body) {
            skipped += 1;
            continue;
        }
        let auth = match if mixed_auth { r.below(3) } else { 2 } {
            0 => None,
            1 => Some("Bearer wrong-token"),
            _ => Some(bearer.as_str()),
        };
        let resp = post_command(port, auth, &body);
        assert!(
            (400..500).contains(&resp.status),
            "fuzz body {:?} (auth {auth:?}) answered {}: {}",
            String::from_utf8_lossy(&body),
            resp.status,
            resp.body
        );
        match hist.iter_mut().find(|(s, _)| *s == resp.status) {
            Some(e) => e.1 += 1,
            None => hist.push((resp.status, 1)),
        }
        sent += 1;
        let due = start + spacing * sent as u32;
        if let Some(d) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    hist.sort_unstable();
    (hist, skipped)
}

/// Time of one GET /api/status [ms] (connect, request, full response).
pub fn status_ms(port: u16) -> f64 {
    let t0 = Instant::now();
    let r = http(port, "GET", "/api/status", &[], b"");
    assert_eq!(r.status, 200);
    t0.elapsed().as_secs_f64() * 1e3
}

/// The stack with the HMI bridge; `fuzz` runs against the bridge port while the controller
/// runs. Afterwards: the bridge alive, no operator request reached the controller, the law
/// never left (no safe state between take-over and stop), few skipped cycles.
pub fn hmi_under_attack(test: &str, fuzz: impl FnOnce(u16, &Path)) {
    let _rt = exclusive();
    let domain = Domain::new(test);
    let dir = scratch(test);
    let cfg = test_config(&dir, &[]);
    let mut emu = emulator(&dir, &domain, &cfg, "plant-emulator");
    let mut ctl = controller(&dir, &domain, &cfg, 3600.0, "rt-controller", &[]);
    let (mut hmi, port) = bridge(&dir, &domain, &cfg, "hmi-bridge", TOKEN);
    let live = wait_for(Duration::from_secs(10), || {
        let r = http(port, "GET", "/api/status", &[], b"");
        let v: Value = serde_json::from_str(&r.body).ok()?;
        (v["connected"] == true && v["telemetry"]["safe"] == false).then_some(())
    });
    assert!(
        live.is_some(),
        "bridge not connected to a running law; {}",
        dir.display()
    );
    fuzz(port, &dir);
    assert!(hmi.child.try_wait().unwrap().is_none(), "the bridge died");
    assert_eq!(http(port, "GET", "/healthz", &[], b"").status, 200);
    std::thread::sleep(Duration::from_millis(200));
    stop(&mut ctl, &dir);
    stop(&mut hmi, &dir);
    stop(&mut emu, &dir);
    let log = log_of(&dir, "rt-controller");
    let requests = log
        .lines()
        .filter(|l| l.contains("operator request"))
        .count();
    assert_eq!(requests, 0, "operator requests reached the controller");
    let s = read_json(&dir.join("rt-controller.json"));
    print_latency(test, &s);
    let rec = Recording::load(&dir.join("rt-controller.csv"));
    assert_thrust_in_range(&rec);
    let safe = rec.col("safe");
    let start = safe.iter().position(|&x| x == 0.0).unwrap();
    let stop_row = rec.stop_row();
    let unexpected = unexplained(&rec, start, stop_row);
    let safe_rows = safe[start..stop_row].iter().filter(|&&x| x == 1.0).count();
    eprintln!("{test}: {safe_rows} safe rows between take-over and stop, all plant stalls");
    assert!(
        unexpected.is_empty(),
        "safe state during the HMI attack: {unexpected:?}"
    );
    let x2d = rec.col("x2d");
    let settled = x2d[stop_row - 1];
    assert!(
        (settled - 0.001).abs() < 1e-4,
        "speed setpoint changed: x2d = {settled}"
    );
    let cycles = s["cycles"].as_u64().unwrap() as f64;
    let skipped = s["skipped_cycles"].as_u64().unwrap() as f64;
    assert!(
        skipped <= 0.01 * cycles,
        "{skipped} skipped of {cycles} cycles"
    );
}

/// Unauthorised writes on a bridge with a token and on one without.
pub fn unauthorised_writes(port: u16, dir: &Path, domain: &Domain, cfg: &str) {
    let hold = br#"{"action":"hold"}"#;
    let wrong = [
        None,
        Some("Bearer wrong-token".to_string()),
        Some(format!("Bearer {TOKEN}x")),
        Some(format!("Bearer {}", &TOKEN[..TOKEN.len() - 1])),
        Some(format!("bearer {TOKEN}")),
        Some(format!("Basic {TOKEN}")),
        Some(TOKEN.to_string()),
        Some("Bearer ".to_string()),
    ];
    for auth in &wrong {
        let r = post_command(port, auth.as_deref(), hold);
        assert_eq!(r.status, 401, "auth {auth:?}: {r:?}");
        assert!(!r.body.contains(TOKEN), "token echoed");
    }
    let r = http(
        port,
        "POST",
        &format!("/api/command?token={TOKEN}"),
        &[],
        hold,
    );
    assert_eq!(r.status, 401, "token in the query: {r:?}");
    // A bridge without a token: writes disabled.
    let (mut ro, ro_port) = bridge(dir, domain, cfg, "hmi-bridge-readonly", "");
    let r = post_command(ro_port, Some(&format!("Bearer {TOKEN}")), hold);
    assert_eq!(r.status, 403, "{r:?}");
    stop(&mut ro, dir);
}

/// Oversized bodies (declared and streamed) while /api/status keeps answering.
pub fn oversized_bodies(port: u16) -> f64 {
    // Declared far beyond the limit, body never sent.
    let head = "POST /api/command HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: 99999999999\r\n\r\n";
    assert_eq!(http_raw(port, head, b"").unwrap().status, 413);
    // Declared 1 MB with the right token, streamed in a thread while status is polled.
    let streamer = std::thread::spawn(move || {
        let head = format!(
            "POST /api/command HTTP/1.1\r\nHost: x\r\nConnection: close\r\nAuthorization: Bearer {TOKEN}\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n"
        );
        upload(port, &head, &vec![b'x'; 1_000_000])
    });
    let mut worst = 0.0f64;
    for _ in 0..20 {
        worst = worst.max(status_ms(port));
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(streamer.join().unwrap(), Ok(413));
    // Chunked (no Content-Length), 64 KiB, the right token: the limit applies while reading.
    std::thread::sleep(Duration::from_millis(250)); // a rate token
    let mut body = Vec::new();
    for _ in 0..16 {
        body.extend_from_slice(b"1000\r\n");
        body.extend_from_slice(&[b' '; 4096]);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(b"0\r\n\r\n");
    let head = format!(
        "POST /api/command HTTP/1.1\r\nHost: x\r\nConnection: close\r\nAuthorization: Bearer {TOKEN}\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
    );
    assert_eq!(upload(port, &head, &body), Ok(413), "chunked 64 KiB");
    worst
}

/// `n` clients that send a request head one byte per 100 ms for `secs`, never finishing;
/// /api/status is timed meanwhile. Returns the slowest status answer [ms].
pub fn slow_clients(port: u16, n: usize, secs: f64) -> f64 {
    let done = Arc::new(AtomicBool::new(false));
    let clients: Vec<_> = (0..n)
        .map(|i| {
            let done = Arc::clone(&done);
            std::thread::spawn(move || {
                let head = format!(
                    "POST /api/command HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow-Client: {i}\r\nContent-Type: application/json\r\nContent-Length: 4000\r\n"
                );
                let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
                let mut sent = 0;
                for b in head.bytes() {
                    if done.load(Ordering::Acquire) || s.write_all(&[b]).is_err() {
                        break;
                    }
                    sent += 1;
                    std::thread::sleep(Duration::from_millis(100));
                }
                sent
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    let end = Instant::now() + Duration::from_secs_f64(secs);
    let (mut worst, mut polls) = (0.0f64, 0);
    while Instant::now() < end {
        worst = worst.max(status_ms(port));
        polls += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
    done.store(true, Ordering::Release);
    let bytes: Vec<usize> = clients.into_iter().map(|c| c.join().unwrap()).collect();
    eprintln!(
        "{n} slow clients (bytes sent {bytes:?}): {polls} /api/status answers, slowest {worst:.1} ms"
    );
    worst
}

#[test]
fn hmi_refuses_unauthorised_and_fuzzed_commands_and_is_not_stalled() {
    if in_slow_binary() {
        return;
    }
    hmi_under_attack("fault_hmi", |port, dir| {
        let domain = Domain::new("fault_hmi_ro");
        let cfg = test_config(dir, &[]);
        unauthorised_writes(port, dir, &domain, &cfg);
        // 2000 bodies over about 10 s: the rate limit (10/s) lets about 100 of the ones
        // with the right token reach the parser; faults_slow paces them all through it.
        let t0 = Instant::now();
        let (hist, skipped) =
            fuzz_commands(port, 0x5eed_f00d, 2000, Duration::from_millis(5), true);
        eprintln!(
            "fuzz: 2000 bodies in {:.1} s, statuses {hist:?}, {skipped} acceptable bodies not sent",
            t0.elapsed().as_secs_f64()
        );
        assert!(
            hist.iter().any(|&(s, n)| s == 400 && n >= 50),
            "too few bodies parsed: {hist:?}"
        );
        let worst_big = oversized_bodies(port);
        eprintln!("oversized bodies: 413; slowest /api/status meanwhile {worst_big:.1} ms");
        assert!(
            worst_big < 100.0,
            "/api/status took {worst_big} ms during a 1 MB upload"
        );
        let worst = slow_clients(port, 8, 3.0);
        assert!(
            worst < 100.0,
            "/api/status took {worst} ms with slow clients"
        );
    });
}
