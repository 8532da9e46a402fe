//! The slow half of the fault-injection suite (docs/RELIABILITY.md), about 290 s of
//! real 1 kHz runs. Every test is `#[ignore]`d with its reason, so a plain `cargo test`
//! reports it as ignored rather than passed; `.ci/run` runs them with
//! `cargo test --release -p system-tests -- --ignored`.
//!
//! * the emulator killed with SIGKILL 20 times in a row under one controller: no leak of
//!   iceoryx2 files or controller file descriptors;
//! * host load: `stress-ng --cpu 2 --timeout 30s` while the loop runs 30 s, against the
//!   same run without load (latency table);
//! * SIGTERM while advancing under `stress-ng`;
//! * 2000 fuzzed `POST /api/command` bodies, each paced through the rate limit so that
//!   every one reaches the parser.
//!
//! Needs `stress-ng` (Debian: `apt-get install -y stress-ng`). The helpers are the
//! harness library's (`system_tests::{faults, hmi}`), shared with `faults.rs`.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use system_tests::faults::{
    Domain, Episodes, assert_every_deadline_accounted, assert_thrust_in_range, controller,
    emulator, emulator_kill_rounds, finish, log_of, sigterm_while_advancing, stop, test_config,
};
use system_tests::hmi::{OPERATOR, PASSWORD, fuzz_commands, hmi_under_attack, login};
use system_tests::{Proc, Recording, exclusive, read_json, scratch};

fn require_stress_ng() {
    let ok = Command::new("stress-ng")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        ok,
        "stress-ng is not installed: apt-get install -y stress-ng"
    );
}

/// Start `stress-ng` with `args` (its output in `dir`).
fn stress(dir: &Path, args: &[&str]) -> Proc {
    Proc::start("stress-ng", Path::new("stress-ng"), args, &[], dir)
}

/// Stop `stress-ng` so that it stops its workers (SIGKILL would orphan them).
fn stop_stress(mut p: Proc) {
    p.signal(libc::SIGTERM);
    let _ = p.wait_timeout(Duration::from_secs(10));
}

#[test]
#[ignore = "slow (20 emulator kills and restarts under one controller): CI runs it with --ignored"]
fn emulator_killed_20_times_in_a_row_leaks_nothing() {
    emulator_kill_rounds("slow_killemu", 20);
}

#[test]
#[ignore = "slow (loads both CPUs with stress-ng for 20 s): CI runs it with --ignored"]
fn sigterm_under_stress_ng_stops_in_the_safe_state_with_everything_flushed() {
    require_stress_ng();
    sigterm_while_advancing("slow_sigterm", Some(&["--cpu", "2", "--timeout", "20s"]));
}

#[test]
#[ignore = "slow (2000 bodies paced at 105 ms: 3.5 minutes): CI runs it with --ignored"]
fn hmi_fuzz_2000_bodies_all_through_the_parser() {
    hmi_under_attack("slow_hmi", |port, _| {
        // 105 ms apart: under the bridge's 10 commands/s, so no 429; every body parsed.
        let token = login(port, OPERATOR, PASSWORD).unwrap();
        let (hist, skipped) = fuzz_commands(
            port,
            &token,
            0x0dd_ba11,
            2000,
            Duration::from_millis(105),
            false,
        );
        eprintln!(
            "paced fuzz: 2000 bodies with the operator's session token, statuses {hist:?}, {skipped} acceptable bodies not sent"
        );
        assert_eq!(hist, vec![(400, 2000)], "every body refused by the parser");
    });
}

/// Overruns that trip the budget: the cycle index of the 50th overrun within 1000
/// periods (`watchdog.overrun_budget` / `overrun_window_periods`), if any.
fn budget_trip(rec: &Recording, period_s: f64) -> Option<u64> {
    let (t, ov) = (rec.col("t"), rec.col("overruns"));
    let mut at: Vec<u64> = Vec::new();
    let mut prev = 0.0;
    for (k, &o) in ov.iter().enumerate() {
        for _ in 0..(o - prev).max(0.0) as u64 {
            at.push((t[k] / period_s).round() as u64);
        }
        prev = o;
    }
    at.windows(50).find(|w| w[49] - w[0] < 1000).map(|w| w[49])
}

/// The stack for 30 s, with `stress-ng --cpu 2 --timeout 30s` when `load`: every deadline
/// accounted, no thrust outside the range, no panic, the overrun budget honoured.
fn thirty_seconds(test: &str, load: bool) -> serde_json::Value {
    let _rt = exclusive();
    let domain = Domain::new(test);
    let dir = scratch(test);
    let cfg = test_config(&dir, &[]);
    let mut emu = emulator(&dir, &domain, &cfg, "plant-emulator");
    let load_proc = load.then(|| stress(&dir, &["--cpu", "2", "--timeout", "30s"]));
    let mut ctl = controller(&dir, &domain, &cfg, 30.0, "rt-controller", &[]);
    finish(&mut ctl, Duration::from_secs(90), &dir);
    if let Some(p) = load_proc {
        stop_stress(p);
    }
    stop(&mut emu, &dir);
    let log = log_of(&dir, "rt-controller");
    assert!(!log.contains("panicked"), "{log}");
    let s = read_json(&dir.join("rt-controller.json"));
    let rec = Recording::load(&dir.join("rt-controller.csv"));
    assert_thrust_in_range(&rec);
    let cycles = s["cycles"].as_u64().unwrap();
    let overruns = s["overruns"].as_u64().unwrap();
    assert_every_deadline_accounted(&rec, &s);
    assert_eq!(
        rec.col("overruns").last().copied(),
        Some(overruns as f64),
        "overruns counted"
    );
    // Guard against a vacuous pass: 30 s of deadlines elapsed, and cycles ran. How
    // many the host let run on time is the latency table's figure, not asserted: a
    // loaded CI host has run 24 035 of 30 000 without the stress process, each
    // deadline it missed counted as skipped (asserted above).
    let elapsed = s["elapsed_periods"].as_u64().unwrap();
    assert!(
        elapsed >= 29_900,
        "only {elapsed} periods elapsed in a 30 s run"
    );
    assert!(cycles >= 5_000, "only {cycles} cycles executed in 30 s");
    // The overrun budget: exceeded <=> the safe state "overrun budget" follows.
    let period_s = s["period_s"].as_f64().unwrap();
    let trip = budget_trip(&rec, period_s);
    let reasons = rec.text("reason");
    let t = rec.col("t");
    let budget_row = reasons.iter().position(|r| r.contains("overrun budget"));
    match (trip, budget_row) {
        (Some(i), Some(k)) => {
            let at = (t[k] / period_s).round() as u64;
            assert!(
                at > i && at <= i + 2,
                "budget tripped at cycle {i}, safe state at {at}"
            );
        }
        (None, None) => {}
        (trip, row) => panic!("overrun budget tripped at {trip:?}, safe state at row {row:?}"),
    }
    // Under load the controller's own cycle stalls, and it may then find its sample stale:
    // that is what this test loads the host for, so such a safe state is accepted once it is
    // shown to be counted as an overrun or a late wake. Without the load process the host
    // (steal, kernel paths) can still do the same, less often: the same rule, the count
    // printed for the comparison.
    let episodes = Episodes::of(&rec, 1, rec.stop_row(), &[]);
    let stalls = episodes.controller_stalls.len();
    let unexpected: Vec<_> = episodes
        .assert_controller_stalls_counted()
        .into_iter()
        .filter(|e| !e.reason.contains("overrun budget"))
        .collect();
    assert!(
        unexpected.is_empty(),
        "safe states other than plant stalls, counted controller stalls and the overrun budget: {unexpected:?}"
    );
    eprintln!("{test}: {stalls} safe states after a stall of the controller itself");
    eprintln!(
        "{test}: overrun budget {}",
        match trip {
            Some(i) => format!("exceeded at cycle {i}: safe state \"overrun budget\""),
            None => "not exceeded".to_string(),
        }
    );
    s
}

#[test]
#[ignore = "slow (two 30 s runs, one under stress-ng on both CPUs): CI runs it with --ignored"]
fn host_load_stress_ng_overruns_counted_no_unsafe_thrust_latency_table() {
    require_stress_ng();
    let quiet = thirty_seconds("slow_noload", false);
    let loaded = thirty_seconds("slow_stressng", true);
    eprintln!("| run (30 s) | cycles | skipped | overruns | wake p50 | p99 | p99.9 | max |");
    eprintln!("|---|---|---|---|---|---|---|---|");
    for (name, s) in [
        ("no load", &quiet),
        ("stress-ng --cpu 2 --timeout 30s", &loaded),
    ] {
        let us = |k: &str| s[k].as_u64().unwrap_or(0) as f64 / 1000.0;
        eprintln!(
            "| {name} | {} | {} | {} | {:.0} us | {:.0} us | {:.0} us | {:.0} us |",
            s["cycles"],
            s["skipped_cycles"],
            s["overruns"],
            us("wake_latency_p50_ns"),
            us("wake_latency_p99_ns"),
            us("wake_latency_p999_ns"),
            us("wake_latency_max_ns"),
        );
    }
}
