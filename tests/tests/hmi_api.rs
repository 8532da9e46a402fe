//! hmi-bridge against a fake controller played by this test process: telemetry published on
//! iceoryx2, operator requests answered by a request-response server thread, and the real
//! `hmi-bridge` binary queried over plain HTTP/1.1 (a small client over `TcpStream`).

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use shield_protocol::{
    CommandMode, ControllerTelemetry, IsolatedDomain, LawKind, OperatorAction, OperatorRequest,
    OperatorResponse, QOS_LATEST, ResponseCode, SERVICE_TELEMETRY, SafeReason, rt_flags,
};
use system_tests::{Proc, scratch, wait_for, workspace_root};

const TOKEN: &str = "test-token-7f3a";
const V_MAX_MPS: f64 = 0.005; // velocity_max_mps of the embedded default profile

/// The hmi-bridge binary, built once (only this package, so unrelated crates being edited
/// elsewhere cannot break this test), in the profile the tests run in.
fn hmi_bin() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        let exe = std::env::current_exe().expect("test exe");
        let dir = exe
            .parent()
            .and_then(|p| p.parent())
            .map(PathBuf::from)
            .expect("target dir");
        let release = dir.file_name().is_some_and(|n| n == "release");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.current_dir(workspace_root())
            .args(["build", "-p", "hmi-bridge"]);
        if release {
            cmd.arg("--release");
        }
        assert!(
            cmd.status().expect("cargo build").success(),
            "building hmi-bridge failed"
        );
        dir.join("hmi-bridge")
    })
    .clone()
}

fn free_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").expect("bind port 0");
    l.local_addr().expect("local addr").port()
}

// ---------------------------------------------------------------- tiny HTTP client

#[derive(Debug)]
struct Resp {
    status: u16,
    headers: String,
    body: String,
}

impl Resp {
    fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.body))
    }
}

fn dechunk(raw: &str) -> String {
    let mut out = String::new();
    let mut rest = raw;
    while let Some((size, tail)) = rest.split_once("\r\n") {
        let Ok(n) = usize::from_str_radix(size.trim(), 16) else {
            break;
        };
        if n == 0 || tail.len() < n {
            break;
        }
        out.push_str(&tail[..n]);
        rest = tail[n..].strip_prefix("\r\n").unwrap_or(&tail[n..]);
    }
    out
}

fn request(port: u16, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Resp {
    let mut s = TcpStream::connect(("127.0.0.1", port)).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    if method == "POST" {
        req.push_str(&format!(
            "Content-Type: application/json\r\nContent-Length: {}\r\n",
            body.len()
        ));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).expect("write head");
    // The server may answer (413) before reading a large body; a failed write is fine then.
    let _ = s.write_all(body);
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (head, body) = text
        .split_once("\r\n\r\n")
        .unwrap_or_else(|| panic!("no response head: {text:?}"));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("bad status line: {head}"));
    let body = if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        dechunk(body)
    } else {
        body.to_owned()
    };
    Resp {
        status,
        headers: head.to_owned(),
        body,
    }
}

fn get(port: u16, path: &str) -> Resp {
    request(port, "GET", path, &[], b"")
}

fn post(port: u16, token: Option<&str>, body: &str) -> Resp {
    let auth = token.map(|t| format!("Bearer {t}"));
    let mut h = Vec::new();
    if let Some(a) = &auth {
        h.push(("Authorization", a.as_str()));
    }
    request(port, "POST", "/api/command", &h, body.as_bytes())
}

// ---------------------------------------------------------------- processes

struct Bridge {
    proc: Proc,
    port: u16,
}

impl Drop for Bridge {
    /// Graceful stop, so the bridge removes its iceoryx2 resources (SIGKILL would leave them).
    fn drop(&mut self) {
        if let Ok(None) = self.proc.child.try_wait() {
            self.proc.signal(libc::SIGTERM);
            let _ = self.proc.wait_timeout(Duration::from_secs(5));
        }
    }
}

fn start_bridge(test: &str, tag: &str, token: Option<&str>) -> Bridge {
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let mut env = vec![("SHIELD_IPC_PREFIX", tag), ("RUST_LOG", "debug")];
    // An empty variable means "no token" (writes disabled), whatever the caller's env holds.
    env.push(("SHIELD_HMI_TOKEN", token.unwrap_or("")));
    let proc = Proc::start(
        "hmi-bridge",
        &hmi_bin(),
        &["--listen", &listen],
        &env,
        &scratch(test),
    );
    let ready = wait_for(Duration::from_secs(20), || {
        TcpStream::connect(("127.0.0.1", port)).ok()?;
        (get(port, "/healthz").status == 200).then_some(())
    });
    assert!(ready.is_some(), "hmi-bridge did not come up on {listen}");
    Bridge { proc, port }
}

fn telemetry(seq: u64, base_x1: f64) -> ControllerTelemetry {
    ControllerTelemetry {
        seq,
        t_valid_ns: 1_000_000_000 + seq * 1_000_000,
        cycles: seq,
        overruns: 3,
        skipped_cycles: 2,
        wake_latency_ns: 30_000 + (seq % 10) * 1_000,
        compute_ns: 4_000,
        wake_latency_p99_ns: 45_000,
        wake_latency_max_ns: 800_000,
        measurement_age_ns: 1_000_000,
        rejected_measurements: 5,
        safe_state_entries: 1,
        t_s: seq as f64 * 1e-3,
        x1_m: base_x1,
        x2_mps: 0.002,
        x1d_m: base_x1 + 0.001,
        x2d_mps: 0.0021,
        f_u_n: 1.2e7,
        f_u_law_n: 1.25e7,
        p_max_n: 2.0e7,
        eta2: 0.005,
        kb2: 0.01,
        v_set_mps: 0.002,
        safe: 1,
        safe_reason: SafeReason::OperatorHold.as_u32(),
        law_kind: LawKind::Backstepping.as_u32(),
        mode: CommandMode::SafeHold.as_u32(),
        rt_flags: rt_flags::RT_FIFO | rt_flags::RT_MLOCK,
        ..Default::default()
    }
}

/// The controller side, on its own thread (iceoryx2 ports are not `Send`).
struct FakeController {
    stop: Arc<AtomicBool>,
    publish: Arc<AtomicBool>,
    refuse_resume: Arc<AtomicBool>,
    received: Arc<Mutex<Vec<OperatorRequest>>>,
    thread: Option<JoinHandle<()>>,
}

impl FakeController {
    fn start(config: iceoryx2::config::Config, base_x1: f64, serve: bool) -> FakeController {
        let stop = Arc::new(AtomicBool::new(false));
        let publish = Arc::new(AtomicBool::new(true));
        let refuse_resume = Arc::new(AtomicBool::new(false));
        let received = Arc::new(Mutex::new(Vec::new()));
        let (st, pb, rr, rc) = (
            stop.clone(),
            publish.clone(),
            refuse_resume.clone(),
            received.clone(),
        );
        let thread = std::thread::spawn(move || {
            let node = shield_protocol::create_node(&config, "fake-controller").expect("node");
            let tel = shield_protocol::open_pubsub::<ControllerTelemetry>(
                &node,
                SERVICE_TELEMETRY,
                &QOS_LATEST,
            )
            .expect("telemetry service");
            let publisher = tel.publisher_builder().create().expect("publisher");
            let op = serve
                .then(|| shield_protocol::open_operator_service(&node).expect("operator service"));
            let server = op
                .as_ref()
                .map(|s| s.server_builder().create().expect("server"));
            let mut seq = 0u64;
            while !st.load(Ordering::Relaxed) {
                if pb.load(Ordering::Relaxed) {
                    seq += 1;
                    publisher
                        .send_copy(telemetry(seq, base_x1))
                        .expect("publish");
                }
                if let Some(server) = &server {
                    while let Some(active) = server.receive().expect("server receive") {
                        let req: OperatorRequest = *active.payload();
                        rc.lock().expect("lock").push(req);
                        let (accepted, code, applied) = match OperatorAction::try_from(req.action) {
                            Ok(OperatorAction::SetVelocity)
                                if (0.0..=V_MAX_MPS).contains(&req.value_mps) =>
                            {
                                (1, ResponseCode::Ok, req.value_mps)
                            }
                            Ok(OperatorAction::SetVelocity) => (0, ResponseCode::OutOfRange, 0.002),
                            Ok(OperatorAction::Resume) if rr.load(Ordering::Relaxed) => {
                                (0, ResponseCode::RejectedInSafeState, 0.002)
                            }
                            Ok(_) => (1, ResponseCode::Ok, 0.002),
                            Err(_) => (0, ResponseCode::UnknownAction, 0.002),
                        };
                        active
                            .send_copy(OperatorResponse {
                                request_id: req.request_id,
                                t_valid_ns: req.t_valid_ns,
                                applied_value_mps: applied,
                                accepted,
                                code: code.as_u32(),
                                ..Default::default()
                            })
                            .expect("respond");
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        FakeController {
            stop,
            publish,
            refuse_resume,
            received,
            thread: Some(thread),
        }
    }
}

impl Drop for FakeController {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn status(port: u16) -> serde_json::Value {
    let r = get(port, "/api/status");
    assert_eq!(r.status, 200, "{r:?}");
    r.json()
}

// ---------------------------------------------------------------- tests

const REQUIRED_METRICS: [&str; 11] = [
    "shield_thrust_newtons",
    "shield_displacement_meters",
    "shield_velocity_meters_per_second",
    "shield_tracking_error_meters",
    "shield_safe_state",
    "shield_cycle_overruns_total",
    "shield_cycle_wake_latency_seconds",
    "shield_barrier_ratio",
    "shield_data_age_seconds",
    "shield_controller_connected",
    "shield_hmi_commands_total",
];

/// Every sample line `name{labels} value`; returns (name-with-labels, value) pairs.
fn parse_prometheus(text: &str) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    for line in text.lines() {
        if line.is_empty() || line.starts_with('#') {
            if let Some(rest) = line.strip_prefix("# TYPE ") {
                let kind = rest.split_whitespace().nth(1).unwrap_or("");
                assert!(
                    ["gauge", "counter", "histogram", "summary", "untyped"].contains(&kind),
                    "{line}"
                );
            }
            continue;
        }
        let (series, value) = line
            .rsplit_once(' ')
            .unwrap_or_else(|| panic!("no value: {line}"));
        let value: f64 = match value {
            "NaN" => f64::NAN,
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            v => v.parse().unwrap_or_else(|_| panic!("bad value: {line}")),
        };
        let name = series.split('{').next().unwrap_or("");
        assert!(
            !name.is_empty()
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':'),
            "bad name: {line}"
        );
        if let Some(labels) = series.strip_prefix(name) {
            assert!(
                labels.is_empty() || (labels.starts_with('{') && labels.ends_with('}')),
                "bad labels: {line}"
            );
        }
        out.push((series.to_owned(), value));
    }
    out
}

fn metric(samples: &[(String, f64)], series: &str) -> f64 {
    samples
        .iter()
        .find(|(s, _)| s == series)
        .map(|(_, v)| *v)
        .unwrap_or_else(|| panic!("no series {series}"))
}

#[test]
fn hmi_status_metrics_history_stream_and_restart() {
    let domain = IsolatedDomain::new("hmi-st").expect("domain");
    let bridge = start_bridge("hmi_status", domain.tag(), Some(TOKEN));
    let port = bridge.port;
    let ctl = FakeController::start(domain.config().clone(), 12.5, false);

    // Status shows the published values.
    let s = wait_for(Duration::from_secs(10), || {
        let s = status(port);
        (s["connected"] == true).then_some(s)
    })
    .expect("bridge connects to the fake controller");
    let t = &s["telemetry"];
    assert_eq!(t["x1_m"], 12.5);
    assert_eq!(t["x2_mps"], 0.002);
    assert_eq!(t["f_u_n"], 1.2e7);
    assert_eq!(t["p_max_n"], 2.0e7);
    assert_eq!(t["barrier_ratio"], 0.5);
    assert_eq!(t["overruns"], 3);
    assert_eq!(t["rejected_measurements"], 5);
    assert_eq!(t["safe"], true);
    assert_eq!(t["safe_reason_name"], SafeReason::OperatorHold.name());
    assert_eq!(t["mode_name"], CommandMode::SafeHold.name());
    assert_eq!(t["law_name"], LawKind::Backstepping.name());
    assert_eq!(t["rt"]["fifo"], true);
    assert_eq!(t["rt"]["mlock"], true);
    assert_eq!(t["rt"]["affinity"], false);
    assert_eq!(t["rt_flags_names"], "RT_FIFO|RT_MLOCK");
    assert!(s["data_age_s"].as_f64().expect("age") < 0.5, "{s}");
    assert_eq!(s["velocity_max_mps"], V_MAX_MPS);

    // Metrics: every required name, valid exposition, values from the sample.
    std::thread::sleep(Duration::from_millis(300));
    let m = get(port, "/metrics");
    assert_eq!(m.status, 200);
    assert!(
        m.headers
            .to_ascii_lowercase()
            .contains("content-type: text/plain"),
        "{}",
        m.headers
    );
    for name in REQUIRED_METRICS {
        assert!(m.body.contains(name), "missing {name} in\n{}", m.body);
    }
    let samples = parse_prometheus(&m.body);
    assert_eq!(metric(&samples, "shield_thrust_newtons"), 1.2e7);
    assert_eq!(metric(&samples, "shield_displacement_meters"), 12.5);
    assert_eq!(metric(&samples, "shield_safe_state"), 1.0);
    assert_eq!(metric(&samples, "shield_cycle_overruns_total"), 3.0);
    assert_eq!(metric(&samples, "shield_barrier_ratio"), 0.5);
    assert_eq!(metric(&samples, "shield_controller_connected"), 1.0);
    assert!((metric(&samples, "shield_tracking_error_meters") + 0.001).abs() < 1e-12);
    let count = metric(&samples, "shield_cycle_wake_latency_seconds_count");
    assert!(count > 10.0, "histogram count {count}");
    // 30..39 us: nothing at or below 20 us, everything at or below 50 us.
    assert_eq!(
        metric(
            &samples,
            "shield_cycle_wake_latency_seconds_bucket{le=\"0.00002\"}"
        ),
        0.0
    );
    assert_eq!(
        metric(
            &samples,
            "shield_cycle_wake_latency_seconds_bucket{le=\"0.00005\"}"
        ),
        count
    );
    assert_eq!(
        metric(
            &samples,
            "shield_cycle_wake_latency_seconds_bucket{le=\"+Inf\"}"
        ),
        count
    );
    assert!(
        samples
            .iter()
            .any(|(s, _)| s.starts_with("shield_hmi_commands_total{result="))
    );

    // History JSON and CSV have rows.
    let h = get(port, "/api/history?seconds=60");
    assert_eq!(h.status, 200);
    let h = h.json();
    let n = h["count"].as_u64().expect("count");
    assert!(n >= 3, "history rows: {h}");
    assert_eq!(h["x1_m"].as_array().map(Vec::len), Some(n as usize));
    assert_eq!(h["x1_m"][0], 12.5);
    let big = get(port, "/api/history?seconds=999999").json();
    assert_eq!(big["seconds"], 600.0, "clamped to the kept history");
    assert_eq!(get(port, "/api/history?seconds=abc").status, 400);
    let csv = get(port, "/api/history.csv");
    assert_eq!(csv.status, 200);
    let mut lines = csv.body.lines();
    let header = lines.next().expect("header");
    for col in [
        "t_hmi_s",
        "x1_m",
        "x2_mps",
        "f_u_n",
        "p_max_n",
        "wake_latency_ns",
    ] {
        assert!(header.split(',').any(|c| c == col), "{header}");
    }
    let rows: Vec<&str> = lines.collect();
    assert!(rows.len() >= 3, "{}", csv.body);
    let cols = header.split(',').count();
    assert!(rows.iter().all(|r| r.split(',').count() == cols));

    // The page and its assets are served from the binary, with the test ids.
    let page = get(port, "/");
    assert_eq!(page.status, 200);
    for id in [
        "x1",
        "x2",
        "f_u",
        "safe-banner",
        "btn-hold",
        "btn-resume",
        "btn-ack",
        "btn-apply",
        "cmd-result",
    ] {
        assert!(
            page.body.contains(&format!("data-testid=\"{id}\"")),
            "no data-testid {id}"
        );
    }
    assert!(
        !page.body.contains("http://") && !page.body.contains("https://"),
        "external reference in page"
    );
    assert_eq!(get(port, "/app.js").status, 200);
    assert_eq!(get(port, "/app.css").status, 200);

    // SSE: at least 5 events within 1 s.
    let mut sse = TcpStream::connect(("127.0.0.1", port)).expect("connect");
    sse.write_all(
        b"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n",
    )
    .expect("write");
    sse.set_read_timeout(Some(Duration::from_millis(100)))
        .expect("timeout");
    let t0 = Instant::now();
    let mut got = String::new();
    let mut buf = [0u8; 16384];
    while t0.elapsed() < Duration::from_secs(1) {
        if let Ok(n) = sse.read(&mut buf) {
            if n == 0 {
                break;
            }
            got.push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    }
    assert!(got.starts_with("HTTP/1.1 200"), "{got}");
    assert!(
        got.to_ascii_lowercase()
            .contains("content-type: text/event-stream")
    );
    let events: Vec<&str> = got
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .collect();
    assert!(events.len() >= 5, "only {} SSE events in 1 s", events.len());
    let ev: serde_json::Value = serde_json::from_str(events[events.len() - 1]).expect("event JSON");
    assert_eq!(ev["telemetry"]["x1_m"], 12.5);
    drop(sse);

    // Telemetry stops: data age grows, connected turns false.
    ctl.publish.store(false, Ordering::Relaxed);
    let s = wait_for(Duration::from_secs(5), || {
        let s = status(port);
        (s["connected"] == false).then_some(s)
    })
    .expect("connected=false after telemetry stops");
    assert!(s["data_age_s"].as_f64().expect("age") > 0.5, "{s}");
    std::thread::sleep(Duration::from_millis(300));
    let s2 = status(port);
    assert!(s2["data_age_s"].as_f64() > s["data_age_s"].as_f64(), "{s2}");
    let m = parse_prometheus(&get(port, "/metrics").body);
    assert_eq!(metric(&m, "shield_controller_connected"), 0.0);
    assert!(metric(&m, "shield_data_age_seconds") > 0.5);

    // Controller restart: a new process (here: new node and publisher) with fresh seq.
    drop(ctl);
    std::thread::sleep(Duration::from_millis(200));
    let _ctl2 = FakeController::start(domain.config().clone(), 20.0, false);
    let s = wait_for(Duration::from_secs(10), || {
        let s = status(port);
        (s["connected"] == true && s["telemetry"]["x1_m"] == 20.0).then_some(s)
    });
    assert!(
        s.is_some(),
        "bridge picks up the restarted controller: {}",
        status(port)
    );

    // Graceful stop.
    let mut bridge = bridge;
    bridge.proc.signal(libc::SIGTERM);
    let code = bridge
        .proc
        .wait_timeout(Duration::from_secs(5))
        .expect("exits after SIGTERM");
    assert_eq!(code.code(), Some(0));
}

#[test]
fn hmi_commands_are_authorised_validated_and_forwarded() {
    let domain = IsolatedDomain::new("hmi-cmd").expect("domain");
    let bridge = start_bridge("hmi_commands", domain.tag(), Some(TOKEN));
    let port = bridge.port;
    let ctl = FakeController::start(domain.config().clone(), 1.0, true);
    wait_for(Duration::from_secs(10), || {
        (status(port)["connected"] == true).then_some(())
    })
    .expect("connected");

    // Authorisation.
    let r = post(port, None, r#"{"action":"hold"}"#);
    assert_eq!(r.status, 401, "{r:?}");
    let r = post(port, Some("wrong-token"), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 401, "{r:?}");
    assert!(!r.body.contains(TOKEN));

    // Validation: 400 naming the field.
    let r = post(port, Some(TOKEN), "{not json");
    assert_eq!(r.status, 400, "{r:?}");
    let r = post(port, Some(TOKEN), r#"{"action":"launch"}"#);
    assert_eq!(r.status, 400);
    assert_eq!(r.json()["field"], "action", "{r:?}");
    let r = post(port, Some(TOKEN), r#"{"action":"set_velocity"}"#);
    assert_eq!(r.status, 400);
    assert_eq!(r.json()["field"], "value_mps", "{r:?}");
    let r = post(
        port,
        Some(TOKEN),
        r#"{"action":"set_velocity","value_mps":0.0051}"#,
    );
    assert_eq!(r.status, 400, "{r:?}");
    let j = r.json();
    assert_eq!(j["field"], "value_mps");
    assert!(
        j["error"].as_str().expect("error").contains("[0, 0.005]"),
        "{j}"
    );
    assert_eq!(j["allowed_max_mps"], V_MAX_MPS);
    assert!(
        ctl.received.lock().expect("lock").is_empty(),
        "nothing invalid reaches the controller"
    );

    // A valid set_velocity reaches the controller with exactly that value.
    let r = post(
        port,
        Some(TOKEN),
        r#"{"action":"set_velocity","value_mps":0.003}"#,
    );
    assert_eq!(r.status, 200, "{r:?}");
    let j = r.json();
    assert_eq!(j["accepted"], true);
    assert_eq!(j["code_name"], ResponseCode::Ok.name());
    assert_eq!(j["applied_value_mps"], 0.003);
    {
        let got = ctl.received.lock().expect("lock");
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].action, OperatorAction::SetVelocity.as_u32());
        assert_eq!(got[0].value_mps, 0.003);
        assert_eq!(got[0].schema_version, shield_protocol::SCHEMA_VERSION);
        assert!(got[0].request_id != 0);
    }
    for action in ["hold", "resume", "acknowledge"] {
        let r = post(port, Some(TOKEN), &format!(r#"{{"action":"{action}"}}"#));
        assert_eq!(r.status, 200, "{action}: {r:?}");
    }
    {
        let got = ctl.received.lock().expect("lock");
        let actions: Vec<u32> = got.iter().map(|r| r.action).collect();
        assert_eq!(
            actions,
            [
                OperatorAction::SetVelocity,
                OperatorAction::Hold,
                OperatorAction::Resume,
                OperatorAction::Acknowledge
            ]
            .map(OperatorAction::as_u32)
        );
        let mut ids: Vec<u64> = got.iter().map(|r| r.request_id).collect();
        ids.dedup();
        assert_eq!(ids.len(), 4, "fresh request ids");
    }

    // Refused by the controller: 409 with its code name.
    ctl.refuse_resume.store(true, Ordering::Relaxed);
    let r = post(port, Some(TOKEN), r#"{"action":"resume"}"#);
    assert_eq!(r.status, 409, "{r:?}");
    let j = r.json();
    assert_eq!(j["accepted"], false);
    assert_eq!(j["code_name"], ResponseCode::RejectedInSafeState.name());

    // Oversized body.
    let big = format!(r#"{{"action":"hold","pad":"{}"}}"#, "x".repeat(8192));
    let r = post(port, Some(TOKEN), &big);
    assert_eq!(r.status, 413, "{r:?}");

    // Rate limit: a burst well above 10/s is cut.
    std::thread::sleep(Duration::from_millis(1100));
    let statuses: Vec<u16> = (0..25)
        .map(|_| post(port, Some(TOKEN), "{}").status)
        .collect();
    assert!(statuses.contains(&429), "{statuses:?}");
    assert!(statuses.contains(&400), "{statuses:?}");

    let m = parse_prometheus(&get(port, "/metrics").body);
    assert_eq!(
        metric(&m, "shield_hmi_commands_total{result=\"accepted\"}"),
        4.0
    );
    assert_eq!(
        metric(&m, "shield_hmi_commands_total{result=\"refused\"}"),
        1.0
    );
    assert_eq!(
        metric(&m, "shield_hmi_commands_total{result=\"unauthorized\"}"),
        2.0
    );
    assert!(metric(&m, "shield_hmi_commands_total{result=\"rate_limited\"}") >= 1.0);
    assert_eq!(
        metric(&m, "shield_hmi_commands_total{result=\"too_large\"}"),
        1.0
    );

    // The token never appears in the log.
    drop(bridge);
    let log_dir = workspace_root().join("target").join("system-tests");
    let stderr = std::fs::read_to_string(
        log_dir
            .join(system_tests::unique_prefix("hmi_commands"))
            .join("hmi-bridge.stderr"),
    )
    .expect("stderr log");
    assert!(!stderr.contains(TOKEN), "token leaked into the log");
}

#[test]
fn hmi_without_controller_times_out_and_without_token_refuses() {
    let domain = IsolatedDomain::new("hmi-none").expect("domain");
    let bridge = start_bridge("hmi_nocontroller", domain.tag(), Some(TOKEN));
    let t0 = Instant::now();
    let r = post(bridge.port, Some(TOKEN), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 504, "{r:?}");
    assert!(t0.elapsed() < Duration::from_secs(3));
    let s = status(bridge.port);
    assert_eq!(s["connected"], false);
    assert!(s["telemetry"].is_null());
    let m = parse_prometheus(&get(bridge.port, "/metrics").body);
    assert_eq!(metric(&m, "shield_controller_connected"), 0.0);
    assert_eq!(
        metric(&m, "shield_hmi_commands_total{result=\"timeout\"}"),
        1.0
    );

    let domain2 = IsolatedDomain::new("hmi-ro").expect("domain");
    let ro = start_bridge("hmi_readonly", domain2.tag(), None);
    let r = post(ro.port, Some(TOKEN), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 403, "{r:?}");
    assert!(
        r.json()["error"]
            .as_str()
            .expect("message")
            .contains("disabled")
    );
    assert_eq!(status(ro.port)["writes_enabled"], false);
}

#[test]
fn hmi_bad_config_exits_2() {
    let dir = scratch("hmi_badcfg");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "this is not = = toml").expect("write");
    let out = Command::new(hmi_bin())
        .args(["--config", cfg.to_str().expect("path")])
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("bad.toml"), "{err}");
    let out = Command::new(hmi_bin())
        .args(["--listen", "nope"])
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
}

/// Latency of /metrics and /api/status at 50 requests/s (a bounded load: 250 requests per
/// endpoint, 5 s each) while telemetry flows at ~1 kHz. The figures are printed and recorded
/// in docs/PERFORMANCE.md; the assertion is only a loose sanity bound (50 ms, ten times the
/// 5 ms goal) that a noisy shared machine cannot break.
#[test]
fn hmi_endpoint_latency() {
    let domain = IsolatedDomain::new("hmi-lat").expect("domain");
    let bridge = start_bridge("hmi_latency", domain.tag(), Some(TOKEN));
    let _ctl = FakeController::start(domain.config().clone(), 1.0, false);
    wait_for(Duration::from_secs(10), || {
        (status(bridge.port)["connected"] == true).then_some(())
    })
    .expect("connected");
    for path in ["/metrics", "/api/status"] {
        let mut us: Vec<f64> = Vec::new();
        let start = Instant::now();
        for i in 0..250u32 {
            // 50 req/s on an absolute schedule.
            let due = start + Duration::from_millis(20) * i;
            if let Some(d) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
            let t = Instant::now();
            let r = get(bridge.port, path);
            us.push(t.elapsed().as_secs_f64() * 1e6);
            assert_eq!(r.status, 200);
        }
        us.sort_by(f64::total_cmp);
        let q = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
        println!(
            "{path:<12} n={} p50={:.0} us p99={:.0} us max={:.0} us (connect + request + response)",
            us.len(),
            q(0.5),
            q(0.99),
            q(1.0)
        );
        assert!(q(0.99) < 50_000.0, "{path} p99 {} us", q(0.99));
    }
}
