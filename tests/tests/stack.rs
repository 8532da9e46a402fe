//! The real stack over shared memory: plant-emulator + rt-controller run,
//! each test on its own iceoryx2 prefix. What must always hold is asserted
//! (thrust in range, barrier held, every cycle accounted, no drift); timing
//! is printed, and bounded only loosely (this is a shared VM).

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::path::Path;
use std::time::Duration;

use serde_json::Value;
use system_tests::faults::{BUMPLESS_N, P_MAX, unexplained_on_this_host};
use system_tests::{Proc, Recording, bin, exclusive, read_json, scratch, unique_prefix, wait_for};

/// Largest thrust step in one cycle during the 2 s after the law takes over again [N]:
/// the bound of the take-over itself ([`BUMPLESS_N`]), because a recovery that is smooth
/// at the hand-back and steps later has only postponed the bump. The restarted emulator's
/// plant starts from rest at the origin, so the law has a new machine to bring up to
/// speed and its thrust does move; 5.2e4 N per cycle was measured here.
const AFTER_RECOVERY_STEP_MAX_N: f64 = BUMPLESS_N;

/// A config for tests: the default profile with a shorter metrics window.
fn test_config(dir: &Path, after_s: f64) -> String {
    let text = std::fs::read_to_string(system_tests::workspace_root().join("config/default.toml"))
        .unwrap();
    let text = text.replace(
        "metrics_after_s = 10.0",
        &format!("metrics_after_s = {after_s}"),
    );
    let text = text.replace("preflight_duration_s = 20.0", "preflight_duration_s = 12.0");
    let path = dir.join("test.toml");
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

fn emulator(dir: &Path, prefix: &str, cfg: &str, name: &str) -> Proc {
    Proc::start(
        name,
        &bin("plant-emulator"),
        &["--config", cfg],
        &[("SHIELD_IPC_PREFIX", prefix)],
        dir,
    )
}

fn controller(dir: &Path, prefix: &str, cfg: &str, secs: f64) -> Proc {
    let rec = dir.join("run.csv").display().to_string();
    let sum = dir.join("summary.json").display().to_string();
    let d = secs.to_string();
    Proc::start(
        "rt-controller",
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
        &[("SHIELD_IPC_PREFIX", prefix)],
        dir,
    )
}

fn finish(mut p: Proc, timeout: Duration, dir: &Path) {
    let status = p
        .wait_timeout(timeout)
        .unwrap_or_else(|| panic!("{} did not stop; logs in {}", p.name, dir.display()));
    assert!(
        status.success(),
        "{} exited with {status}; logs in {}",
        p.name,
        dir.display()
    );
}

fn print_latency(s: &Value) {
    eprintln!(
        "cycles {} skipped {} overruns {} | wake latency p50 {} us, p99 {} us, p99.9 {} us, max {} us | compute p99 {} us | rt_fifo {} rt_mlock {} rt_affinity {}",
        s["cycles"],
        s["skipped_cycles"],
        s["overruns"],
        s["wake_latency_p50_ns"].as_u64().unwrap_or(0) / 1000,
        s["wake_latency_p99_ns"].as_u64().unwrap_or(0) / 1000,
        s["wake_latency_p999_ns"].as_u64().unwrap_or(0) / 1000,
        s["wake_latency_max_ns"].as_u64().unwrap_or(0) / 1000,
        s["compute_p99_ns"].as_u64().unwrap_or(0) / 1000,
        s["rt_fifo"],
        s["rt_mlock"],
        s["rt_affinity"],
    );
}

#[test]
fn closed_loop_over_shared_memory_meets_the_1khz_profile() {
    let _rt = exclusive();
    let dir = scratch("closed_loop");
    let prefix = unique_prefix("closed_loop");
    let cfg = test_config(&dir, 6.0);
    let emu = emulator(&dir, &prefix, &cfg, "plant-emulator");
    // 12 s: the tracking window after 6 s keeps enough undisturbed cycles
    // when the host stalls the plant side now and then (below).
    let run_s = 12.0;
    let ctl = controller(&dir, &prefix, &cfg, run_s);
    finish(ctl, Duration::from_secs(30), &dir);
    drop(emu);
    let s = read_json(&dir.join("summary.json"));
    print_latency(&s);
    let rec = Recording::load(&dir.join("run.csv"));
    // The actuated thrust: always finite and in (0, P_max].
    for f in rec.col("f_u") {
        assert!(f.is_finite() && f > 0.0 && f <= P_MAX, "thrust {f}");
    }
    assert_eq!(
        s["time_f_u_outside_s"].as_f64(),
        Some(0.0),
        "law demand left (0, P_max]"
    );
    assert_eq!(s["time_eta2_outside_s"].as_f64(), Some(0.0));
    let ratio = s["max_abs_eta2_over_kb2"].as_f64().unwrap();
    assert!(ratio < 1.0, "|eta2|/kb2 reached {ratio}");
    // Tracking after the 6 s window, on undisturbed operation: the VM now
    // and then stalls the plant side for more than 8 ms, the controller
    // rightly goes to "stale measurement" and re-anchors its reference, and
    // the 2 s after that are a recovery (asserted in faults.rs), not tracking.
    // Only such plant stalls, and stalls of the controller's own cycle that its
    // schedule counted (the host's: steal, kernel paths), are excused; an
    // uncounted stall or a safe state for any other reason fails the test.
    let (t, safe) = (rec.col("t"), rec.col("safe"));
    let take_over = safe.iter().position(|&x| x == 0.0).expect("the law ran");
    let unexpected = unexplained_on_this_host(&rec, take_over, rec.stop_row(), &[]);
    assert!(
        unexpected.is_empty(),
        "safe states after the take-over that are neither plant stalls nor counted host stalls: {unexpected:?}; {}",
        dir.display()
    );
    let (x1, x1d) = (rec.col("x1"), rec.col("x1d"));
    let mut last_safe = f64::NEG_INFINITY;
    let mut e1 = 0.0f64;
    let mut rows = 0;
    for k in 0..t.len() {
        if safe[k] == 1.0 {
            last_safe = t[k];
        } else if t[k] >= 6.0 && t[k] - last_safe > 2.0 {
            e1 = e1.max((x1[k] - x1d[k]).abs());
            rows += 1;
        }
    }
    eprintln!(
        "max |e1| after 6 s on {rows} undisturbed cycles: {e1:.3e} m (summary over all: {})",
        s["max_abs_e1_after_10s"]
    );
    // Guard against a vacuous pass. How many cycles are undisturbed depends on
    // the host: a CI run of 10 s that skipped 1834 of its deadlines (wake p99
    // 4.3 ms) had four plant stalls, each excusing 2 s, and 565 undisturbed
    // cycles left. 200 cycles (0.2 s of 1 kHz samples, each within 1 um) still
    // test the tracking; the stalls themselves are checked to be the plant's.
    assert!(rows >= 200, "only {rows} undisturbed cycles after 6 s");
    assert!(e1 <= 1e-6, "max |e1| after 6 s = {e1} m");
    // The machine advanced at about the reference speed.
    // From the first measurement: before it, the record says the machine is
    // unknown (NaN position), and which cycle first sees the plant depends on
    // how the two processes happen to start.
    let x1 = rec.col("x1");
    let first = x1
        .iter()
        .copied()
        .find(|x| x.is_finite())
        .expect("a measurement");
    let advanced = x1.last().unwrap() - first;
    let nominal = 1e-3 * run_s; // the reference speed of config/default.toml
    assert!(
        advanced > 0.5 * nominal && advanced < nominal,
        "advanced {advanced} m in {run_s} s"
    );
    assert_eq!(s["rows_written"], s["cycles"], "every cycle recorded");
}

#[test]
fn jitter_check_every_cycle_accounted_and_no_drift() {
    let _rt = exclusive();
    let dir = scratch("jitter");
    let prefix = unique_prefix("jitter");
    let cfg = test_config(&dir, 1.0);
    let emu = emulator(&dir, &prefix, &cfg, "plant-emulator");
    let ctl = controller(&dir, &prefix, &cfg, 4.0);
    finish(ctl, Duration::from_secs(20), &dir);
    drop(emu);
    let s = read_json(&dir.join("summary.json"));
    print_latency(&s);
    let cycles = s["cycles"].as_u64().unwrap();
    let skipped = s["skipped_cycles"].as_u64().unwrap();
    let elapsed = s["elapsed_periods"].as_u64().unwrap();
    let wall = s["wall_elapsed_s"].as_f64().unwrap();
    let period = s["period_s"].as_f64().unwrap();
    // Every deadline either ran or was counted as skipped.
    assert_eq!(
        cycles + skipped,
        elapsed,
        "cycles {cycles} + skipped {skipped} != elapsed periods {elapsed}"
    );
    // No drift: the deadlines kept pace with the wall clock.
    let expected = wall / period;
    assert!(
        ((cycles + skipped) as f64 - expected).abs() <= 1.0 + 1e-9,
        "{cycles} + {skipped} vs {expected:.2} periods of wall time"
    );
    assert_eq!(s["records"], s["cycles"], "a record per executed cycle");
    assert_eq!(s["dropped_records"].as_u64(), Some(0));
    let p50 = s["wake_latency_p50_ns"].as_u64().unwrap();
    assert!(p50 < 500_000, "median wake latency {p50} ns");
    // Guard against a vacuous pass: the run lasted its 4 s of deadlines and
    // executed cycles. How many of them the host let run on time is a latency
    // figure (printed above), not asserted: on this shared VM a loaded host
    // has skipped a fifth of them, each one counted.
    assert!(
        elapsed >= 3900,
        "only {elapsed} periods elapsed in a 4 s run"
    );
    assert!(cycles >= 1000, "only {cycles} cycles executed in 4 s");
}

#[test]
fn killed_emulator_gives_safe_state_within_10_periods_and_recovery_after_restart() {
    let _rt = exclusive();
    let dir = scratch("kill_emulator");
    let prefix = unique_prefix("kill_emulator");
    let cfg = test_config(&dir, 1.0);
    let mut emu = emulator(&dir, &prefix, &cfg, "plant-emulator");
    let ctl = controller(&dir, &prefix, &cfg, 8.0);
    std::thread::sleep(Duration::from_secs(3));
    emu.signal(libc::SIGKILL);
    emu.wait_timeout(Duration::from_secs(2))
        .expect("emulator killed");
    std::thread::sleep(Duration::from_secs(1));
    let emu2 = emulator(&dir, &prefix, &cfg, "plant-emulator-2");
    finish(ctl, Duration::from_secs(30), &dir);
    drop(emu2);
    let rec = Recording::load(&dir.join("run.csv"));
    let seq = rec.col("seq");
    let safe = rec.col("safe");
    let f = rec.col("f_u");
    let t = rec.col("t");
    // The first safe state after the start-up, and the last new
    // measurement before it.
    let first_safe = (1..safe.len())
        .find(|&k| t[k] > 2.0 && safe[k] == 1.0)
        .expect("safe state after the kill");
    let last_new = (1..first_safe)
        .rev()
        .find(|&k| seq[k] != seq[k - 1])
        .unwrap();
    let periods = first_safe - last_new;
    eprintln!(
        "emulator killed: last new measurement at t = {:.3} s, safe state {periods} periods later",
        t[last_new]
    );
    assert!(
        periods <= 10,
        "safe state {periods} periods after the last measurement"
    );
    // Thrust held while the plant was gone, never outside the range.
    for &x in &f {
        assert!(x.is_finite() && x > 0.0 && x <= P_MAX);
    }
    // Recovery: the law is active again at the end, with a continuous thrust.
    let recovered = (first_safe..safe.len())
        .find(|&k| safe[k] == 0.0)
        .expect("law active again after restart");
    assert_eq!(
        *safe.last().unwrap(),
        1.0,
        "the run ends in the stopping safe state"
    );
    let jump = (f[recovered] - f[recovered - 1]).abs();
    eprintln!(
        "recovered at t = {:.3} s, thrust step at take-over {jump:.1} N",
        t[recovered]
    );
    assert!(
        jump < BUMPLESS_N,
        "bumpless recovery: thrust jumped {jump} N"
    );
    let max_step = (recovered..f.len().min(recovered + 2000))
        .map(|k| (f[k] - f[k - 1]).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "largest thrust step in the 2 s after recovery: {max_step:.0} N per cycle (bound {AFTER_RECOVERY_STEP_MAX_N:.0} N)"
    );
    assert!(
        max_step <= AFTER_RECOVERY_STEP_MAX_N,
        "thrust stepped {max_step} N in one cycle within 2 s of the recovery; {}",
        dir.display()
    );
    let s = read_json(&dir.join("summary.json"));
    print_latency(&s);
}

#[test]
fn controller_waits_for_a_late_emulator_and_stops_cleanly_on_sigterm() {
    let _rt = exclusive();
    let dir = scratch("late_emulator");
    let prefix = unique_prefix("late_emulator");
    let cfg = test_config(&dir, 1.0);
    let ctl = controller(&dir, &prefix, &cfg, 60.0);
    std::thread::sleep(Duration::from_millis(700));
    let emu = emulator(&dir, &prefix, &cfg, "plant-emulator");
    let csv = dir.join("run.csv");
    // Wait until the law runs (the recording shows safe = 0).
    let active = wait_for(Duration::from_secs(10), || {
        std::fs::read_to_string(&csv)
            .ok()
            .filter(|t| t.lines().count() > 1500)
            .map(|_| ())
    });
    assert!(active.is_some(), "controller did not record");
    std::thread::sleep(Duration::from_millis(500));
    ctl.signal(libc::SIGTERM);
    finish(ctl, Duration::from_secs(10), &dir);
    drop(emu);
    let s = read_json(&dir.join("summary.json"));
    assert_eq!(
        s["rows_written"], s["cycles"],
        "recording flushed completely"
    );
    let rec = Recording::load(&csv);
    assert_eq!(rec.rows.len() as u64, s["cycles"].as_u64().unwrap());
    let safe = rec.col("safe");
    assert!(safe.contains(&0.0), "the law ran");
    assert_eq!(*safe.last().unwrap(), 1.0, "stopped in the safe state");
    let stderr = std::fs::read_to_string(dir.join("rt-controller.stderr")).unwrap();
    assert!(
        stderr.contains("stopping: thrust to the safe state"),
        "{stderr}"
    );
}
