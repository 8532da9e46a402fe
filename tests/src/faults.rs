//! The fault-injection suite's harness, shared by `tests/faults.rs` and
//! `tests/faults_slow.rs`: an iceoryx2 domain per test, the stack's processes, the
//! recording read as safe-state episodes with their cause (the plant side stalled, the
//! controller's own cycle stalled, or something else), and the process-fault scenarios
//! both binaries run (emulator kills, SIGTERM while advancing).

#![allow(clippy::unwrap_used)] // a harness of tests: a panic is a failed test

use std::path::Path;
use std::time::{Duration, Instant};

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe;
use serde_json::Value;
use shield_protocol::{
    ControllerTelemetry, QOS_LATEST, SERVICE_TELEMETRY, create_node, node_config_with_prefix,
    open_pubsub,
};

use crate::{
    Proc, Recording, bin, exclusive, read_json, scratch, unique_prefix, wait_for, workspace_root,
};

/// P_max of the embedded profile [N]: the thrust range is (0, P_max].
pub const P_MAX: f64 = 1.28e7;
/// Control period of the embedded profile [s] (`cycle.period_s`).
pub const PERIOD_S: f64 = 1e-3;
/// Deadlines without a new sample before the controller holds the thrust as "stale"
/// (`watchdog.stale_periods` of the embedded profile).
pub const STALE_PERIODS: usize = 8;
/// Largest thrust step at a hand-back that still counts as bumpless [N].
pub const BUMPLESS_N: f64 = 1e5;
/// Cycles the controller keeps running after a stop request (0.2 s at 1 kHz), plus the one
/// that saw the request.
pub const STOP_ROWS: usize = 201;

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

/// Every actuated thrust in the recording is finite and in (0, P_max].
pub fn assert_thrust_in_range(rec: &Recording) {
    for (k, f) in rec.col("f_u").iter().enumerate() {
        assert!(
            f.is_finite() && *f > 0.0 && *f <= P_MAX,
            "row {k}: thrust {f} N outside (0, {P_MAX}]"
        );
    }
}

// ---------------------------------------------------------------- safe-state episodes

/// A safe-state episode of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Its first row.
    pub row: usize,
    /// The reason in its first row.
    pub reason: String,
    /// How many rows it lasted.
    pub rows: usize,
    /// What preceded it.
    pub cause: Cause,
}

/// What preceded a safe state, read from the recording.
///
/// The controller calls its sample stale when no new one came for more than
/// `watchdog.stale_periods` *executed cycles*, or when a new one was already older than
/// `stale_periods` periods at the previous cycle's deadline; the deadlines it skipped itself
/// do not count. So a "stale" or "lost" plant should be the plant side going quiet or
/// falling behind while the controller ran (on this shared VM the emulator is sometimes
/// descheduled that long, and the controller is right to hold the thrust), whether or not
/// the controller also missed deadlines in that time: a host that freezes both processes
/// leaves the plant's sample old all the same. One the recording cannot explain that way,
/// after deadlines the controller missed itself, is a controller stall mistaken for a plant
/// fault: a defect.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cause {
    /// "stale" or "lost" after the controller executed every deadline since the last new
    /// sample, more than [`STALE_PERIODS`] of them, and none brought a sample.
    PlantStall {
        /// Cycles executed since the last new sample.
        silent_cycles: usize,
    },
    /// "stale" at a cycle that received a new sample which was already more than
    /// [`STALE_PERIODS`] periods old at the previous executed deadline (`valid_lag_ns`):
    /// the plant fell behind the command stream, however late the controller was.
    PlantLag {
        /// Age of that sample at the previous executed deadline, in periods.
        lag_periods: u64,
    },
    /// "stale" or "lost" with deadlines the controller itself missed since the last new
    /// sample (consecutive rows more than one period apart), and neither a plant stall
    /// nor a plant lag to explain it: its own cycle stalled.
    ControllerStall {
        /// Deadlines missed since the last new sample.
        missed: u64,
        /// Every miss shows in the schedule's accounting: the cycle before it overran (the
        /// `overruns` column rose) or the cycle after it woke at least a period late
        /// (`wake_latency_ns`); those are the two ways a deadline becomes `skipped_cycles`.
        counted: bool,
    },
    /// Any other reason, or too short a silence: the test must expect it.
    Other,
}

/// Deadlines the controller skipped between rows `k - 1` and `k` (the `t` of a row is its
/// deadline, so consecutive executed deadlines are one period apart).
pub fn missed_before(t: &[f64], k: usize) -> u64 {
    (((t[k] - t[k - 1]) / PERIOD_S).round() as u64).saturating_sub(1)
}

/// What preceded the safe state starting at row `onset`.
pub fn cause(rec: &Recording, onset: usize) -> Cause {
    let reason = &rec.text("reason")[onset];
    if !(reason.contains("stale") || reason.contains("lost")) || onset == 0 {
        return Cause::Other;
    }
    let (t, seq) = (rec.col("t"), rec.col("seq"));
    let (overruns, wake) = (rec.col("overruns"), rec.col("wake_latency_ns"));
    let last_new = (1..onset)
        .rev()
        .find(|&k| seq[k] != seq[k - 1])
        .unwrap_or(0);
    let (mut missed, mut counted) = (0, true);
    for k in last_new + 1..=onset {
        let n = missed_before(&t, k);
        if n > 0 {
            missed += n;
            let overran = overruns[k - 1] > if k >= 2 { overruns[k - 2] } else { 0.0 };
            let woke_late = wake[k] >= PERIOD_S * 1e9;
            counted &= overran || woke_late;
        }
    }
    let silent_cycles = onset - last_new;
    // The age, at the previous executed deadline, of a sample that arrived at the onset.
    let lag_ns = (seq[onset] != seq[onset - 1])
        .then(|| rec.try_col("valid_lag_ns"))
        .flatten()
        .map(|lag| lag[onset] - (t[onset] - t[onset - 1]) * 1e9);
    if silent_cycles > STALE_PERIODS {
        Cause::PlantStall { silent_cycles }
    } else if let Some(lag) = lag_ns.filter(|&l| l > STALE_PERIODS as f64 * PERIOD_S * 1e9) {
        Cause::PlantLag {
            lag_periods: (lag / (PERIOD_S * 1e9)).floor() as u64,
        }
    } else if missed > 0 {
        Cause::ControllerStall { missed, counted }
    } else {
        Cause::Other
    }
}

/// The distinct safe-state episodes of a recording.
pub fn episodes(rec: &Recording) -> Vec<Episode> {
    let safe = rec.col("safe");
    let reason = rec.text("reason");
    let mut out: Vec<Episode> = Vec::new();
    let mut prev = 0.0;
    for (k, (&s, r)) in safe.iter().zip(&reason).enumerate() {
        if s == 1.0 {
            match out.last_mut() {
                Some(last) if prev == 1.0 => last.rows += 1,
                _ => out.push(Episode {
                    row: k,
                    reason: r.clone(),
                    rows: 1,
                    cause: cause(rec, k),
                }),
            }
        }
        prev = s;
    }
    out
}

/// The safe-state episodes starting in some rows of a recording, by cause.
#[derive(Debug, Default)]
pub struct Episodes {
    /// The plant side went quiet or fell behind: excusable on this VM.
    pub plant_stalls: Vec<Episode>,
    /// The controller's own cycle stalled: a failure unless the test asserts it was
    /// counted ([`Episodes::assert_controller_stalls_counted`]).
    pub controller_stalls: Vec<Episode>,
    /// Everything else.
    pub other: Vec<Episode>,
}

impl Episodes {
    /// The episodes starting in rows [from, to), leaving out those starting at `known` rows
    /// (faults the test injected and checked itself).
    pub fn of(rec: &Recording, from: usize, to: usize, known: &[usize]) -> Episodes {
        let mut out = Episodes::default();
        for e in episodes(rec)
            .into_iter()
            .filter(|e| e.row >= from && e.row < to && !known.contains(&e.row))
        {
            match e.cause {
                Cause::PlantStall { .. } | Cause::PlantLag { .. } => out.plant_stalls.push(e),
                Cause::ControllerStall { .. } => out.controller_stalls.push(e),
                Cause::Other => out.other.push(e),
            }
        }
        if !out.plant_stalls.is_empty() {
            eprintln!(
                "plant stalls (no new sample for > {STALE_PERIODS} executed cycles, or one older than that; correct stale state): {:?}",
                out.plant_stalls
            );
        }
        if !out.controller_stalls.is_empty() {
            eprintln!(
                "controller stalls (deadlines missed by the controller itself): {:?}",
                out.controller_stalls
            );
        }
        out
    }

    /// What the test has not explained: everything but the plant stalls. The controller's
    /// own stalls are in it: a plant stall never excuses one.
    pub fn unexplained(self) -> Vec<Episode> {
        let mut v = self.controller_stalls;
        v.extend(self.other);
        v.sort_by_key(|e| e.row);
        v
    }

    /// For a test whose subject is a loaded host: asserts that every stall of the
    /// controller's own cycle was counted by its schedule (an overrun or a late wake, so in
    /// `skipped_cycles`), and returns the episodes that are neither plant stalls nor such
    /// counted controller stalls.
    pub fn assert_controller_stalls_counted(self) -> Vec<Episode> {
        let uncounted: Vec<_> = self
            .controller_stalls
            .iter()
            .filter(|e| matches!(e.cause, Cause::ControllerStall { counted: false, .. }))
            .collect();
        assert!(
            uncounted.is_empty(),
            "controller stalls not counted as an overrun or a late wake: {uncounted:?}"
        );
        self.other
    }
}

/// Safe-state episodes starting in rows [from, to) that are not plant stalls.
pub fn unexplained(rec: &Recording, from: usize, to: usize) -> Vec<Episode> {
    Episodes::of(rec, from, to, &[]).unexplained()
}

/// Safe-state episodes starting in rows [from, to), leaving out those starting at `known`
/// rows, that neither the plant nor the host explains. A plant stall or lag is the plant's.
/// A stall of the controller's own cycle that its schedule counted (an overrun or a late
/// wake, so in `skipped_cycles`) is the host's: on this shared VM a SCHED_FIFO thread on
/// its own CPU is still descheduled by the hypervisor (steal time, [`crate::HostSteal`])
/// and held up by kernel paths of a kernel without preemption, and holding the thrust
/// then is the right answer. An uncounted controller stall fails here (the accounting
/// lost it), and so does every other episode. What a test's own subject does to the cycle
/// is measured by its skipped-cycle fraction, not by these.
pub fn unexplained_on_this_host(
    rec: &Recording,
    from: usize,
    to: usize,
    known: &[usize],
) -> Vec<Episode> {
    Episodes::of(rec, from, to, known).assert_controller_stalls_counted()
}

/// Every deadline of the run either has its row in the recording or is counted in the
/// summary's `skipped_cycles`, and the two agree on which: the deadlines missing before
/// the first row and between rows are the ones counted as skipped (plus, at most, those an
/// overrun of the last cycle skipped after it).
pub fn assert_every_deadline_accounted(rec: &Recording, summary: &Value) {
    let cycles = summary["cycles"].as_u64().unwrap();
    let skipped = summary["skipped_cycles"].as_u64().unwrap();
    assert_eq!(rec.rows.len() as u64, cycles, "a row per executed cycle");
    assert_eq!(
        cycles + skipped,
        summary["elapsed_periods"].as_u64().unwrap(),
        "every deadline ran or was counted as skipped"
    );
    let t = rec.col("t");
    let missing =
        (t[0] / PERIOD_S).round() as u64 + (1..t.len()).map(|k| missed_before(&t, k)).sum::<u64>();
    let ov = rec.col("overruns");
    let last_overran = ov.len() >= 2 && ov[ov.len() - 1] > ov[ov.len() - 2];
    assert!(
        missing == skipped || (last_overran && missing < skipped),
        "{missing} deadlines missing from the recording, {skipped} counted as skipped"
    );
}

/// Print the summary's cycle counts and wake latencies.
pub fn print_latency(label: &str, s: &Value) {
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
    // Every other safe state of the run is a plant stall or a counted stall of the host (or
    // the start-up, or the stop).
    let during = unexplained_on_this_host(&rec, 1, stop_row, &onsets);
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A recording of rows (deadline index, seq, overruns, wake latency [periods], reason);
    /// an empty reason is the law running.
    fn rec(rows: &[(u64, u64, u64, f64, &str)]) -> Recording {
        Recording {
            header: ["t", "seq", "overruns", "wake_latency_ns", "safe", "reason"]
                .map(str::to_string)
                .to_vec(),
            rows: rows
                .iter()
                .map(|&(i, seq, ov, wake, reason)| {
                    vec![
                        format!("{}", i as f64 * PERIOD_S),
                        seq.to_string(),
                        ov.to_string(),
                        format!("{}", wake * PERIOD_S * 1e9),
                        if reason.is_empty() { "0" } else { "1" }.to_string(),
                        reason.to_string(),
                    ]
                })
                .collect(),
        }
    }

    /// Rows 0..n at consecutive deadlines, each with a new sample, the law running.
    fn running(n: u64) -> Vec<(u64, u64, u64, f64, &'static str)> {
        (0..n).map(|i| (i, i + 1, 0, 0.05, "")).collect()
    }

    const STALE: &str = "stale measurement";

    #[test]
    fn the_harness_constants_are_the_default_profile() {
        let cfg = rt_controller::config::Config::parse(
            &std::fs::read_to_string(workspace_root().join("config/default.toml")).unwrap(),
            "default.toml",
        )
        .unwrap();
        assert_eq!(cfg.cycle.period_s, PERIOD_S);
        assert_eq!(cfg.watchdog.stale_periods as usize, STALE_PERIODS);
        assert_eq!(cfg.controller.interlock.p_max_n, P_MAX);
    }

    #[test]
    fn the_plant_going_quiet_while_the_controller_runs_is_a_plant_stall() {
        let mut rows = running(10);
        // Nine more deadlines executed, the last seq (10) repeated: stale at the ninth.
        rows.extend((10..18).map(|i| (i, 10, 0, 0.05, "")));
        rows.push((18, 10, 0, 0.05, STALE));
        let r = rec(&rows);
        assert_eq!(cause(&r, 18), Cause::PlantStall { silent_cycles: 9 });
        let e = Episodes::of(&r, 1, 19, &[]);
        assert_eq!(e.plant_stalls.len(), 1);
        assert!(e.unexplained().is_empty());
    }

    #[test]
    fn a_stall_of_the_controller_itself_is_not_excused_as_the_plant() {
        // The controller slept through 8 deadlines (woke 8 periods late, counted as
        // skipped) and found no new sample: 9 deadlines since the last one, so "stale". The
        // old excuse measured time since the last sample (9 ms > 8.5 ms) and called it a
        // plant stall.
        let mut rows = running(10);
        rows.push((18, 10, 0, 8.02, STALE));
        let r = rec(&rows);
        assert_eq!(
            cause(&r, 10),
            Cause::ControllerStall {
                missed: 8,
                counted: true
            }
        );
        let unexplained = Episodes::of(&r, 1, 11, &[]).unexplained();
        assert_eq!(unexplained.len(), 1, "a failure unless the test accepts it");
        // A test that loads the host accepts it once it is counted.
        assert!(
            Episodes::of(&r, 1, 11, &[])
                .assert_controller_stalls_counted()
                .is_empty()
        );
        // Partly the plant, partly the controller: still the controller's.
        let mut rows = running(10);
        rows.extend((10..15).map(|i| (i, 10, 0, 0.05, "")));
        let mut ov = rows.clone();
        rows.push((19, 10, 0, 4.0, STALE));
        assert!(matches!(
            cause(&rec(&rows), 15),
            Cause::ControllerStall {
                missed: 4,
                counted: true
            }
        ));
        // Counted by an overrun of the cycle before the gap.
        ov[14].2 = 1;
        ov.push((19, 10, 1, 0.05, STALE));
        assert!(matches!(
            cause(&rec(&ov), 15),
            Cause::ControllerStall { counted: true, .. }
        ));
    }

    /// `r` with a `valid_lag_ns` column: every sample valid at its cycle's deadline (a
    /// lockstep answer to the previous command), except the rows given, `(row, periods)`.
    fn with_lag(mut r: Recording, lags: &[(usize, f64)]) -> Recording {
        r.header.push("valid_lag_ns".into());
        for (k, row) in r.rows.iter_mut().enumerate() {
            let p = lags.iter().find(|l| l.0 == k).map_or(0.0, |l| l.1);
            row.push(format!("{}", p * PERIOD_S * 1e9));
        }
        r
    }

    #[test]
    fn a_host_freeze_that_leaves_the_plant_behind_is_the_plant_not_the_controller() {
        // Both processes frozen for 3 ms: the controller wakes 3 periods late (counted),
        // and the sample it then receives is 10 periods old at the previous executed
        // deadline. The controller is right to call it stale.
        let mut rows = running(10);
        rows.push((13, 11, 0, 3.02, STALE));
        let r = with_lag(rec(&rows), &[(10, 14.0)]);
        assert_eq!(cause(&r, 10), Cause::PlantLag { lag_periods: 10 });
        let e = Episodes::of(&r, 1, 11, &[]);
        assert_eq!(e.plant_stalls.len(), 1);
        assert!(e.unexplained().is_empty());
        // The same sample young enough: the stale state is the controller's mistake.
        let r = with_lag(rec(&rows), &[(10, 3.0)]);
        assert_eq!(
            cause(&r, 10),
            Cause::ControllerStall {
                missed: 3,
                counted: true
            }
        );
        assert_eq!(unexplained(&r, 1, 11).len(), 1);
        // A plant silent for more than the stale count of executed cycles around a missed
        // deadline of the controller's: the plant's silence, counted as the controller
        // counts it.
        let mut rows = running(10);
        rows.push((11, 10, 0, 1.02, ""));
        rows.extend((12..20).map(|i| (i, 10, 0, 0.05, "")));
        rows.push((20, 10, 0, 0.05, STALE));
        let r = with_lag(rec(&rows), &[]);
        assert_eq!(cause(&r, 19), Cause::PlantStall { silent_cycles: 10 });
    }

    #[test]
    #[should_panic(expected = "controller stalls not counted")]
    fn an_uncounted_controller_stall_fails_even_the_load_test() {
        // Rows 9 deadlines apart with neither an overrun nor a late wake: the schedule did
        // not account for what the recording shows.
        let mut rows = running(10);
        rows.push((18, 10, 0, 0.05, STALE));
        let r = rec(&rows);
        assert_eq!(
            cause(&r, 10),
            Cause::ControllerStall {
                missed: 8,
                counted: false
            }
        );
        Episodes::of(&r, 1, 11, &[]).assert_controller_stalls_counted();
    }

    #[test]
    fn other_reasons_and_short_silences_are_never_stalls() {
        let mut rows = running(10);
        rows.push((10, 11, 0, 0.05, "non-finite measurement"));
        rows.extend((11..14).map(|i| (i, 11, 0, 0.05, "")));
        rows.push((14, 11, 0, 0.05, STALE));
        let r = rec(&rows);
        assert_eq!(cause(&r, 10), Cause::Other);
        assert_eq!(cause(&r, 14), Cause::Other, "3 silent cycles are not stale");
        assert_eq!(unexplained(&r, 1, r.rows.len()).len(), 2);
    }

    #[test]
    fn deadlines_missing_from_the_recording_are_the_skipped_ones() {
        let mut rows = running(10);
        rows.push((13, 11, 0, 3.0, ""));
        let r = rec(&rows);
        let summary = |cycles: u64, skipped: u64| {
            serde_json::json!({
                "cycles": cycles,
                "skipped_cycles": skipped,
                "elapsed_periods": cycles + skipped,
            })
        };
        assert_every_deadline_accounted(&r, &summary(11, 3));
        let wrong =
            std::panic::catch_unwind(|| assert_every_deadline_accounted(&r, &summary(11, 2)));
        assert!(wrong.is_err(), "2 counted, 3 missing");
    }
}
