//! Fault injection against the real processes (issue "Fault tolerance: a
//! fault-injection suite with nothing lost and no unsafe thrust"); the table
//! of faults and the figures measured are in docs/RELIABILITY.md.
//!
//! * the emulator killed with SIGKILL mid-advance, restarted (rounds),
//!   counting iceoryx2 files and the controller's file descriptors;
//! * the controller killed with SIGKILL: the emulator's safe thrust, a
//!   restarted controller taken back;
//! * the HMI bridge: unauthorised writes, a seeded fuzz of
//!   `POST /api/command`, oversized bodies, slow clients;
//! * SIGTERM while advancing.
//!
//! Not here: the data and timing faults of the measurement stream (NaN,
//! +inf, jumps, frozen sensors, gaps and storms, out-of-order, duplicated,
//! future-stamped, stale, lost, schema 99, plant restarts, controller
//! stalls) are deterministic tests of the controller program through the
//! loopback link, each with its exact entry cycle and recovery count
//! (`rt-controller/tests/program_faults.rs`); malformed configurations (`service.rs`,
//! `malformed_configurations_are_refused_naming_the_key`) and the emulator
//! refusing a controller of another schema (`emulator.rs`,
//! `schema_mismatch_is_refused`).
//!
//! The helpers (processes, the recording's safe-state episodes and their causes, the
//! HMI client and fuzz) are in the harness library, `system_tests::{faults, hmi}`, shared
//! with `faults_slow.rs`.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::time::{Duration, Instant};

use shield_protocol::{
    OperatorAction, OperatorRequest, OperatorResponse, PlantMeasurement, SCHEMA_VERSION,
    SERVICE_MEASUREMENT, create_node, measurement_status as st, open_operator_service,
};
use system_tests::faults::*;
use system_tests::hmi::*;
use system_tests::{Recording, exclusive, scratch, wait_for};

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
    let lost = &log[log.find("controller lost").unwrap()..];
    let silent_ms = number_after(lost, "controller lost: no new command for").unwrap();
    // The timeout is checked at every emulator tick; on a host that stalls the emulator
    // the check itself comes late. What must always hold: never before the timeout, and
    // at the first check after it expired (the silence exceeds the timeout by less than
    // the time since the check before, which the emulator logs with it).
    let previous_ms = number_after(lost, "previous check").expect("the previous check's age");
    eprintln!(
        "controller killed: emulator says \"controller lost\" after {silent_ms} ms (timeout {timeout_ms} ms, previous check {previous_ms} ms before); SAFE_BEHAVIOUR seen by the test {seen_ms:.1} ms after the kill, thrust {} N",
        m.f_u_applied_n
    );
    assert!(
        silent_ms >= timeout_ms,
        "detected after {silent_ms} ms, before the timeout of {timeout_ms} ms"
    );
    assert!(
        silent_ms - timeout_ms <= previous_ms + 0.02,
        "detected after {silent_ms} ms (timeout {timeout_ms} ms): not at the first check after \
         the timeout expired (previous check {previous_ms} ms before)"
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
    // thrust step at the actuator, the shield never pushed back, no safe state (but a
    // plant stall or a counted stall of the host's, which are not the take-over's).
    // Only the cycles that had a measurement: before the restarted controller's first
    // one (seq 0; how many depends on the host) its row carries no measured value.
    let (fa, x2, seq) = (rec.col("f_u_applied"), rec.col("x2"), rec.col("seq"));
    let stop_row = rec.stop_row();
    let measured = |k: usize| seq[k] > 0.0;
    let max_step = (2..stop_row)
        .filter(|&k| measured(k) && measured(k - 1))
        .map(|k| (fa[k] - fa[k - 1]).abs())
        .fold(0.0, f64::max);
    let min_x2 = (1..stop_row)
        .filter(|&k| measured(k))
        .map(|k| x2[k])
        .fold(f64::INFINITY, f64::min);
    assert!(
        (1..stop_row).filter(|&k| measured(k)).count() > 100,
        "too few measured cycles after the restart to judge the take-over"
    );
    let eps = unexplained_on_this_host(&rec, 1, stop_row, &[]);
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
        unauthorised_writes(port, dir, &domain);
        let token = login(port, OPERATOR, PASSWORD).unwrap();
        // 2000 bodies over about 10 s: the rate limit (10/s) lets about 100 of the ones
        // with the operator's token reach the parser; faults_slow paces them all through it.
        let t0 = Instant::now();
        let (hist, skipped) = fuzz_commands(
            port,
            &token,
            0x5eed_f00d,
            2000,
            Duration::from_millis(5),
            true,
        );
        eprintln!(
            "fuzz: 2000 bodies in {:.1} s, statuses {hist:?}, {skipped} acceptable bodies not sent",
            t0.elapsed().as_secs_f64()
        );
        assert!(
            hist.iter().any(|&(s, n)| s == 400 && n >= 50),
            "too few bodies parsed: {hist:?}"
        );
        let worst_big = oversized_bodies(port, &token);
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
