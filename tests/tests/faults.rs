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
//! The helpers (processes, the recording's safe-state episodes and their causes, the
//! HMI client and fuzz) are in the harness library, `system_tests::{faults, hmi}`, shared
//! with `faults_slow.rs`.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use serde_json::Value;
use shield_plant::{ExponentialStep, Integrator};
use shield_protocol::{
    EVENT_COMMAND_READY, OperatorAction, OperatorRequest, OperatorResponse, PlantMeasurement,
    QOS_LATEST, SCHEMA_VERSION, SERVICE_COMMAND, SERVICE_MEASUREMENT, ThrustCommand, create_node,
    measurement_status as st, open_board, open_event, open_operator_service, open_pubsub,
};
use system_tests::faults::*;
use system_tests::hmi::*;
use system_tests::{Recording, exclusive, read_json, scratch, wait_for};

/// Good samples before the law takes over again (`safety.recovery_samples`).
const RECOVERY_SAMPLES: usize = 50;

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
    cfg: rt_controller::config::Config,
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
    let cfg = rt_controller::config::Config::load(Path::new(&cfg_path)).unwrap();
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
    eprintln!("{test}: safe-state episodes: {:?}", episodes(&rec));
    assert_eq!(
        summary["rows_written"], summary["cycles"],
        "every cycle recorded"
    );
    assert_every_deadline_accounted(&rec, &summary);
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
    frozen_sensor("fault_frozen", &[]);
}

#[test]
fn a_frozen_sensor_is_detected_within_1s_as_inconsistent_under_pi_ff() {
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

#[test]
fn emulator_killed_mid_advance_twice_safe_state_and_bumpless_recovery() {
    emulator_kill_rounds("fault_killemu", 2);
}

#[test]
fn killed_controller_gives_emulator_safe_thrust_and_a_restarted_controller_reconnects() {
    let _rt = exclusive();
    let domain = Domain::new("fault_killctl");
    let dir = scratch("fault_killctl");
    let cfg_path = test_config(&dir, &[]);
    let cfg = rt_controller::config::Config::load(Path::new(&cfg_path)).unwrap();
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

#[test]
fn sigterm_while_advancing_stops_in_the_safe_state_with_everything_flushed() {
    sigterm_while_advancing("fault_sigterm", None);
}

// ---------------------------------------------------------------- HMI

#[test]
fn hmi_refuses_unauthorised_and_fuzzed_commands_and_is_not_stalled() {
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
