//! The black box of the real stack (issue "Black box: MCAP recording of
//! every cycle, and deterministic replay"): a run with an operator's hold
//! and resume, the emulator killed with SIGKILL, a burst of NaN samples
//! from the plant side while it is away, and the emulator restarted, is
//! recorded by `rt-controller run --record-dir` and replays bit for bit
//! with `shield-workbench replay`; `export` writes exactly the CSV `run
//! --record` wrote in the same run. A controller killed with SIGKILL
//! leaves a recording that replays up to its last chunk and says it is
//! incomplete.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use shield_protocol::{
    OperatorAction, OperatorRequest, PlantMeasurement, QOS_LATEST, SCHEMA_VERSION,
    SERVICE_MEASUREMENT, create_node, measurement_status as st, open_operator_service, open_pubsub,
};
use system_tests::faults::*;
use system_tests::{bin, exclusive, read_json, scratch, wait_for};

fn operator(domain: &Domain, action: OperatorAction, id: u64) -> bool {
    let node = create_node(&domain.config, "bb-test-operator").unwrap();
    let service = open_operator_service(&node).unwrap();
    let client = service.client_builder().create().unwrap();
    let req = OperatorRequest {
        request_id: id,
        t_valid_ns: mono_ns(),
        value_mps: 0.0,
        action: action.as_u32(),
        schema_version: SCHEMA_VERSION,
    };
    let pending = client.send_copy(req).unwrap();
    wait_for(Duration::from_secs(2), || {
        pending
            .receive()
            .ok()
            .flatten()
            .map(|r| r.payload().accepted)
    })
    .is_some()
}

/// 30 samples with x1 = NaN at 1 ms, from a plant end of the test's own
/// (the emulator is dead; its publisher slot is freed first).
fn nan_burst(domain: &Domain) {
    let _ = rt_controller::run::ipc::clean_stale_nodes(&domain.config);
    let node = create_node(&domain.config, "bb-test-nan-plant").unwrap();
    let svc = open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST).unwrap();
    let publisher = svc.publisher_builder().create().unwrap();
    for seq in 1..=30u64 {
        let m = PlantMeasurement {
            seq,
            t_valid_ns: mono_ns(),
            x1_m: f64::NAN,
            x2_mps: 1e-3,
            f_u_applied_n: 8.5e6,
            ..PlantMeasurement::default()
        };
        publisher.send_copy(m).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// `shield-workbench ARGS`: its exit code and everything it printed.
fn workbench(args: &[&str]) -> (i32, String) {
    let out = Command::new(bin("shield-workbench"))
        .args(args)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code().unwrap_or(-1), text)
}

/// `shield-workbench export REC --csv OUT`, which must succeed; the CSV's text.
fn export(rec_dir: &Path, csv: &Path) -> String {
    let (code, text) = workbench(&[
        "export",
        rec_dir.to_str().unwrap(),
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{text}");
    std::fs::read_to_string(csv).unwrap()
}

/// The test configuration recording to `rec_dir`, with more `replace` lines.
fn recording_config(dir: &Path, rec_dir: &Path, replace: &[(&str, &str)]) -> String {
    let quoted = format!("\"{}\"", rec_dir.display());
    let mut all = vec![("dir", quoted.as_str())];
    all.extend_from_slice(replace);
    test_config(dir, &all)
}

fn replayed_cycles(text: &str) -> u64 {
    number_after(text, "replayed").unwrap_or(0.0) as u64
}

fn advancing(domain: &Domain, name: &str) -> bool {
    let meas = Sub::<PlantMeasurement>::open(domain, name, SERVICE_MEASUREMENT);
    meas.wait(Duration::from_secs(10), |m| {
        m.status & st::LOCKSTEP != 0 && m.x2_mps > 5e-4
    })
    .is_some()
}

#[test]
fn a_recording_of_the_stack_with_faults_replays_bit_for_bit_and_exports_the_run_csv() {
    let _g = exclusive();
    let dir = scratch("blackbox-stack");
    let domain = Domain::new("blackboxstack");
    let rec_dir = dir.join("recording");
    let cfg_path = recording_config(&dir, &rec_dir, &[("snapshot_every_s", "0.5")]);
    let mut emu = emulator(&dir, &domain, &cfg_path, "plant-emulator");
    let mut ctl = controller(&dir, &domain, &cfg_path, 60.0, "rt-controller", &[]);
    assert!(
        advancing(&domain, "bb-meas-1"),
        "not advancing; {}",
        dir.display()
    );
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        operator(&domain, OperatorAction::Hold, 1),
        "no answer to hold"
    );
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        operator(&domain, OperatorAction::Resume, 2),
        "no answer to resume"
    );
    std::thread::sleep(Duration::from_millis(500));
    emu.signal(libc::SIGKILL);
    emu.wait_timeout(Duration::from_secs(2))
        .expect("emulator killed");
    std::thread::sleep(Duration::from_millis(100));
    nan_burst(&domain);
    std::thread::sleep(Duration::from_millis(200));
    let mut emu = emulator(&dir, &domain, &cfg_path, "plant-emulator-2");
    assert!(
        advancing(&domain, "bb-meas-2"),
        "not advancing again; {}",
        dir.display()
    );
    let _ = operator(&domain, OperatorAction::Acknowledge, 3);
    std::thread::sleep(Duration::from_millis(1000));
    stop(&mut ctl, &dir);
    stop(&mut emu, &dir);

    let summary = read_json(&dir.join("rt-controller.json"));
    let bb = &summary["blackbox"];
    eprintln!("black box: {bb}");
    assert_eq!(bb["complete"], true, "{bb}");
    let cycles = summary["cycles"].as_u64().unwrap();
    assert_eq!(bb["cycles"].as_u64().unwrap(), cycles);
    assert!(
        summary["safe_state_entries"].as_u64().unwrap() >= 2,
        "{summary}"
    );

    let (code, text) = workbench(&["replay", rec_dir.to_str().unwrap()]);
    eprintln!("{text}");
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("bit-identical: every command and answer, complete recording"));
    assert_eq!(replayed_cycles(&text), cycles, "{text}");
    assert!(
        number_after(&text, "operator requests").unwrap_or(0.0) >= 3.0,
        "{text}"
    );

    // Seek: from the middle, bit for bit to the end.
    let (code, text) = workbench(&["replay", rec_dir.to_str().unwrap(), "--from", "2.0"]);
    assert!(text.contains("bit-identical"), "{text}");
    assert_eq!(code, 0, "{text}");

    let exported = export(&rec_dir, &dir.join("export.csv"));
    let recorded = std::fs::read_to_string(dir.join("rt-controller.csv")).unwrap();
    assert_eq!(exported.lines().count(), recorded.lines().count());
    assert!(exported == recorded, "export differs from run --record");
}

fn mcap_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().extension().is_some_and(|x| x == "mcap"))
        .map(|e| e.metadata().unwrap().len())
        .sum()
}

#[test]
fn a_controller_killed_mid_run_leaves_a_recording_that_replays_up_to_its_last_chunk() {
    let _g = exclusive();
    let dir = scratch("blackbox-kill");
    let domain = Domain::new("blackboxkill");
    let rec_dir = dir.join("recording");
    let cfg_path = recording_config(&dir, &rec_dir, &[]);
    let mut emu = emulator(&dir, &domain, &cfg_path, "plant-emulator");
    let mut ctl = controller(&dir, &domain, &cfg_path, 60.0, "rt-controller", &[]);
    assert!(
        advancing(&domain, "bb-meas"),
        "not advancing; {}",
        dir.display()
    );
    let meas = Sub::<PlantMeasurement>::open(&domain, "bb-kill-meas", SERVICE_MEASUREMENT);
    std::thread::sleep(Duration::from_secs(3));
    // The controller's command seq counts its executed cycles: the plant's
    // newest answer says how many at least had run just before the kill.
    let executed = meas.latest().expect("measurements").cmd_seq_applied;
    ctl.signal(libc::SIGKILL);
    ctl.wait_timeout(Duration::from_secs(2))
        .expect("controller killed");
    stop(&mut emu, &dir);
    assert!(mcap_bytes(&rec_dir) > 0);
    let (code, text) = workbench(&["replay", rec_dir.to_str().unwrap()]);
    eprintln!("{text}");
    assert_eq!(
        code, 3,
        "a killed recording is bit-identical but incomplete: {text}"
    );
    assert!(text.contains("no end record"), "{text}");
    assert!(text.contains("NOT complete"), "{text}");
    // Every cycle up to the open chunk (<= chunk_max_s = 1 s of cycles, plus
    // the one being written) survives: a count of cycles, not of seconds,
    // since a loaded host skips deadlines.
    let replayed = replayed_cycles(&text);
    eprintln!("{executed} cycles executed at least before the kill, {replayed} replayed");
    assert!(executed >= 1000, "only {executed} cycles before the kill");
    assert!(
        replayed + 1001 >= executed,
        "only {replayed} of at least {executed} cycles survived: {text}"
    );
    let rows = export(&rec_dir, &dir.join("export.csv")).lines().count() as u64 - 1;
    assert!(
        rows + 2 >= replayed,
        "{rows} rows, {replayed} cycles replayed"
    );
}

#[test]
fn a_recording_that_cannot_be_written_stops_the_recording_not_the_controller() {
    let _g = exclusive();
    let dir = scratch("blackbox-nodisk");
    let domain = Domain::new("blackboxnodisk");
    // A directory under a regular file can never be created.
    let blocker = dir.join("not-a-directory");
    std::fs::write(&blocker, b"x").unwrap();
    let rec_dir = blocker.join("recording");
    let cfg_path = recording_config(&dir, &rec_dir, &[]);
    let mut emu = emulator(&dir, &domain, &cfg_path, "plant-emulator");
    let mut ctl = controller(&dir, &domain, &cfg_path, 3.0, "rt-controller", &[]);
    finish(&mut ctl, Duration::from_secs(20), &dir);
    stop(&mut emu, &dir);
    let summary = read_json(&dir.join("rt-controller.json"));
    let bb = &summary["blackbox"];
    eprintln!("black box: {bb}");
    assert_eq!(bb["complete"], false, "{bb}");
    assert!(
        bb["error"]
            .as_str()
            .unwrap_or("")
            .contains("not-a-directory"),
        "the error names the path: {bb}"
    );
    assert!(
        log_of(&dir, "rt-controller").contains("recording stopped, the controller goes on"),
        "{}",
        log_of(&dir, "rt-controller")
    );
    // The controller ran its cycles and its other recording as usual: its 3 s of
    // deadlines, each executed or counted as skipped (how many the host let run on
    // time is not this test's question).
    let cycles = summary["cycles"].as_u64().unwrap();
    let elapsed = summary["elapsed_periods"].as_u64().unwrap();
    assert!(elapsed >= 2900, "{summary}");
    assert_eq!(
        cycles + summary["skipped_cycles"].as_u64().unwrap(),
        elapsed,
        "{summary}"
    );
    assert!(cycles >= 500, "{summary}");
    assert_eq!(summary["rows_written"].as_u64().unwrap(), cycles);
    assert_eq!(summary["dropped_records"].as_u64().unwrap(), 0);
}

/// The interpreter with the MCAP project's reader (`tests/python/requirements.txt`).
fn python_with_mcap() -> String {
    std::env::var("SHIELD_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

#[test]
#[ignore = "needs python3 with tests/python/requirements.txt (mcap, mcap-ros2-support); .ci/run installs them in a virtual environment and sets SHIELD_PYTHON"]
fn an_independent_mcap_reader_decodes_every_channel_from_the_embedded_schemas() {
    use rt_controller::blackbox::reader::{Item, Recording};
    let dir = scratch("blackbox-python");
    let rec_dir = dir.join("recording");
    let _ = std::fs::remove_dir_all(&rec_dir);
    let scenario = system_tests::workspace_root().join("config/scenarios/stop-and-restart.toml");
    let (code, text) = workbench(&[
        "simulate",
        "--out",
        dir.join("sim").to_str().unwrap(),
        "--duration",
        "12",
        "--scenario",
        scenario.to_str().unwrap(),
        "--record-dir",
        rec_dir.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{text}");
    let script = system_tests::workspace_root().join("tests/python/read_recording.py");
    let out = Command::new(python_with_mcap())
        .arg(&script)
        .arg(&rec_dir)
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "the independent reader failed (install tests/python/requirements.txt): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // Our own reader's view of the same files.
    let rec = Recording::open(&rec_dir).unwrap();
    let (mut cycles, mut measurements, mut requests, mut last) = (0u64, 0u64, 0u64, None);
    for item in rec.items() {
        if let Item::Cycle(c) = item.unwrap() {
            cycles += 1;
            measurements += u64::from(c.measurement.is_some());
            requests += c.requests.len() as u64;
            last = c.telemetry;
        }
    }
    let topics = &py["topics"];
    let count = |t: &str| topics[t]["count"].as_u64().unwrap();
    assert_eq!(count("/cycle/tick"), cycles);
    assert_eq!(count("/controller/command"), cycles);
    assert_eq!(count("/controller/telemetry"), cycles);
    assert_eq!(count("/plant/measurement"), measurements);
    assert_eq!(count("/operator/request"), requests);
    assert_eq!(count("/operator/response"), requests);
    assert!(requests >= 1, "the scenario sets the speed to 0 at 10 s");
    assert_eq!(
        topics["/controller/telemetry"]["schema_name"],
        "shield/msg/ControllerTelemetry"
    );
    assert_eq!(
        topics["/controller/telemetry"]["schema_encoding"],
        "ros2msg"
    );
    for name in ["shield.recording", "shield.file", "shield.recording.end"] {
        assert!(
            py["metadata"].as_array().unwrap().iter().any(|m| m == name),
            "{name}"
        );
    }
    // Every field of the last cycle's telemetry, decoded by the schema alone.
    let theirs = &topics["/controller/telemetry"]["last"];
    let mut compared = 0;
    last.unwrap().for_each_field(|name, v| {
        let t = &theirs[name];
        match v {
            shield_protocol::FieldValue::U64(x) => assert_eq!(t.as_u64(), Some(x), "{name}"),
            shield_protocol::FieldValue::U32(x) => {
                assert_eq!(t.as_u64(), Some(u64::from(x)), "{name}")
            }
            shield_protocol::FieldValue::F64(x) if x.is_finite() => {
                let y = t.as_f64().unwrap();
                assert!((x - y).abs() <= 1e-15 * x.abs(), "{name}: {x} vs {y}");
            }
            shield_protocol::FieldValue::F64(x) => {
                assert_eq!(
                    t.as_str().map(str::to_lowercase),
                    Some(format!("{x}").to_lowercase()),
                    "{name}"
                )
            }
        }
        compared += 1;
    });
    assert_eq!(compared, shield_protocol::ControllerTelemetry::FIELDS.len());
    eprintln!(
        "{} cycles, {measurements} measurements, {requests} requests decoded alike",
        cycles
    );
}
