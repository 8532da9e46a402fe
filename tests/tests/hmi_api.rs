//! hmi-bridge against a fake controller played by this test process: telemetry published on
//! iceoryx2, operator requests answered by a request-response server thread, and the real
//! `hmi-bridge` binary queried over plain HTTP/1.1 (a small client over `TcpStream`).

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use shield_protocol::{
    CommandMode, IsolatedDomain, LawKind, OperatorAction, ResponseCode, SafeReason,
};
use system_tests::fake::{FakeController, V_MAX_MPS, free_port};
use system_tests::hmi::add_user;
use system_tests::{Proc, hmi_bin, scratch, wait_for};

/// Accounts of the command tests: (name, role, password).
const ANNA: (&str, &str, &str) = ("anna", "operator", "anna-password-7f3a");
const VIKTOR: (&str, &str, &str) = ("viktor", "viewer", "viktor-password-1b2c");
const ERIK: (&str, &str, &str) = ("erik", "engineer", "erik-password-9d8e");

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
    dir: PathBuf,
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

/// The bridge with its own configuration file (`session_ttl_s` as given) in the test's
/// scratch directory and the `users` added to its users file by the real CLI.
fn start_bridge(test: &str, tag: &str, users: &[(&str, &str, &str)], session_ttl_s: u64) -> Bridge {
    let dir = scratch(test);
    let cfg = dir.join("hmi.toml");
    let text = shield_config::DEFAULT_TOML.replacen(
        "session_ttl_s = 28800",
        &format!("session_ttl_s = {session_ttl_s}"),
        1,
    );
    std::fs::write(&cfg, text).expect("config");
    for (name, role, password) in users {
        add_user(&hmi_bin(), &dir, Some(&cfg), name, role, password);
    }
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let env = [("SHIELD_IPC_PREFIX", tag), ("RUST_LOG", "debug")];
    let proc = Proc::start(
        "hmi-bridge",
        &hmi_bin(),
        &["--config", cfg.to_str().expect("path"), "--listen", &listen],
        &env,
        &dir,
    );
    let ready = wait_for(Duration::from_secs(20), || {
        TcpStream::connect(("127.0.0.1", port)).ok()?;
        (get(port, "/healthz").status == 200).then_some(())
    });
    assert!(ready.is_some(), "hmi-bridge did not come up on {listen}");
    Bridge { proc, port, dir }
}

/// `POST /api/login` as `user`.
fn login(port: u16, user: (&str, &str, &str)) -> Resp {
    let body = serde_json::json!({"username": user.0, "password": user.2}).to_string();
    request(port, "POST", "/api/login", &[], body.as_bytes())
}

/// A session token of `user`.
fn session_of(port: u16, user: (&str, &str, &str)) -> String {
    let r = login(port, user);
    assert_eq!(r.status, 200, "login {}: {r:?}", user.0);
    r.json()["token"].as_str().expect("token").to_owned()
}

/// The bridge's log so far.
fn stderr_of(bridge: &Bridge) -> String {
    std::fs::read_to_string(bridge.dir.join("hmi-bridge.stderr")).expect("stderr log")
}

/// The audit lines of a log.
fn audit_lines(log: &str) -> Vec<&str> {
    log.lines().filter(|l| l.contains(" audit: ")).collect()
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
    let bridge = start_bridge("hmi_status", domain.tag(), &[], 28_800);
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
    // The histogram is the controller's count, not the bridge's sample of it: the count
    // is the controller's cycles, the buckets its own.
    let count = metric(&samples, "shield_cycle_wake_latency_seconds_count");
    let cycles = metric(&samples, "shield_cycles_total");
    assert!(count > 10.0, "histogram count {count}");
    assert_eq!(count, cycles);
    assert_eq!(
        metric(
            &samples,
            "shield_cycle_wake_latency_seconds_bucket{le=\"0.00001\"}"
        ),
        0.0
    );
    assert_eq!(
        metric(
            &samples,
            "shield_cycle_wake_latency_seconds_bucket{le=\"0.00002\"}"
        ),
        (count / 5.0).floor()
    );
    assert_eq!(
        metric(
            &samples,
            "shield_cycle_wake_latency_seconds_bucket{le=\"0.02\"}"
        ),
        count - 1.0
    );
    assert_eq!(
        metric(
            &samples,
            "shield_cycle_wake_latency_seconds_bucket{le=\"+Inf\"}"
        ),
        count
    );
    assert!(
        (metric(&samples, "shield_cycle_wake_latency_seconds_sum") - count * 35e-6).abs() < 1e-9
    );
    // Enumerations are state sets; no numeric codes.
    assert_eq!(metric(&samples, "shield_mode{mode=\"safe hold\"}"), 1.0);
    assert_eq!(metric(&samples, "shield_mode{mode=\"normal\"}"), 0.0);
    assert_eq!(
        metric(&samples, "shield_safe_reason{reason=\"operator hold\"}"),
        1.0
    );
    assert!(!m.body.contains("_code "), "{}", m.body);
    assert!(
        samples
            .iter()
            .any(|(s, _)| s.starts_with("shield_hmi_commands_total{command="))
    );
    assert!(
        samples
            .iter()
            .any(|(s, _)| s.starts_with("shield_build_info{version="))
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
    let bridge = start_bridge("hmi_commands", domain.tag(), &[ANNA, VIKTOR, ERIK], 28_800);
    let port = bridge.port;
    let ctl = FakeController::start(domain.config().clone(), 1.0, true);
    wait_for(Duration::from_secs(10), || {
        (status(port)["connected"] == true).then_some(())
    })
    .expect("connected");
    assert_eq!(status(port)["writes_enabled"], true);
    let token = session_of(port, ANNA);
    assert_eq!(token.len(), 64, "256 bits in hex");

    // Authentication.
    let r = post(port, None, r#"{"action":"hold"}"#);
    assert_eq!(r.status, 401, "{r:?}");
    let r = post(port, Some("wrong-token"), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 401, "{r:?}");
    assert!(!r.body.contains(&token));

    // A viewer may look but not command.
    let viewer = session_of(port, VIKTOR);
    let r = post(port, Some(&viewer), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 403, "{r:?}");
    assert!(
        r.json()["error"]
            .as_str()
            .expect("error")
            .contains("viewer"),
        "{r:?}"
    );
    let r = request(
        port,
        "GET",
        "/api/session",
        &[("Authorization", &format!("Bearer {viewer}"))],
        b"",
    );
    assert_eq!(r.json()["logged_in"], true, "{r:?}");
    assert_eq!(r.json()["role"], "viewer", "{r:?}");
    assert_eq!(r.json()["may_command"], false, "{r:?}");

    // Validation: 400 naming the field.
    let r = post(port, Some(&token), "{not json");
    assert_eq!(r.status, 400, "{r:?}");
    let r = post(port, Some(&token), r#"{"action":"launch"}"#);
    assert_eq!(r.status, 400);
    assert_eq!(r.json()["field"], "action", "{r:?}");
    let r = post(port, Some(&token), r#"{"action":"set_velocity"}"#);
    assert_eq!(r.status, 400);
    assert_eq!(r.json()["field"], "value_mps", "{r:?}");
    let r = post(
        port,
        Some(&token),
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
        "nothing invalid or unauthorised reaches the controller"
    );

    // A valid set_velocity reaches the controller with exactly that value.
    let r = post(
        port,
        Some(&token),
        r#"{"action":"set_velocity","value_mps":0.003}"#,
    );
    assert_eq!(r.status, 200, "{r:?}");
    let j = r.json();
    assert_eq!(j["accepted"], true);
    assert_eq!(j["code_name"], ResponseCode::Ok.name());
    assert_eq!(j["applied_value_mps"], 0.003);
    assert_eq!(j["user"], "anna");
    {
        let got = ctl.received.lock().expect("lock");
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].action, OperatorAction::SetVelocity.as_u32());
        assert_eq!(got[0].value_mps, 0.003);
        assert_eq!(got[0].schema_version, shield_protocol::SCHEMA_VERSION);
        assert!(got[0].request_id != 0);
    }
    // Hold as the operator, resume as the engineer, acknowledge with the session cookie.
    let r = post(port, Some(&token), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 200, "hold: {r:?}");
    let engineer = session_of(port, ERIK);
    let r = post(port, Some(&engineer), r#"{"action":"resume"}"#);
    assert_eq!(r.status, 200, "resume: {r:?}");
    assert_eq!(r.json()["user"], "erik");
    let cookie = format!("shield_session={token}");
    let r = request(
        port,
        "POST",
        "/api/command",
        &[("Cookie", &cookie)],
        br#"{"action":"acknowledge"}"#,
    );
    assert_eq!(r.status, 200, "acknowledge with the cookie: {r:?}");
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
    let r = post(port, Some(&token), r#"{"action":"resume"}"#);
    assert_eq!(r.status, 409, "{r:?}");
    let j = r.json();
    assert_eq!(j["accepted"], false);
    assert_eq!(j["code_name"], ResponseCode::RejectedInSafeState.name());

    // Oversized body.
    let big = format!(r#"{{"action":"hold","pad":"{}"}}"#, "x".repeat(8192));
    let r = post(port, Some(&token), &big);
    assert_eq!(r.status, 413, "{r:?}");

    // Rate limit: a burst well above 10/s is cut.
    std::thread::sleep(Duration::from_millis(1100));
    let statuses: Vec<u16> = (0..25)
        .map(|_| post(port, Some(&token), "{}").status)
        .collect();
    assert!(statuses.contains(&429), "{statuses:?}");
    assert!(statuses.contains(&400), "{statuses:?}");

    let m = parse_prometheus(&get(port, "/metrics").body);
    let c = |command: &str, result: &str| {
        metric(
            &m,
            &format!("shield_hmi_commands_total{{command=\"{command}\",result=\"{result}\"}}"),
        )
    };
    for command in ["set_velocity", "hold", "resume", "acknowledge"] {
        assert_eq!(c(command, "accepted"), 1.0, "{command}");
    }
    assert_eq!(c("resume", "refused"), 1.0);
    assert_eq!(c("unknown", "unauthorized"), 2.0);
    assert_eq!(c("hold", "forbidden"), 1.0, "the viewer's hold");
    assert!(c("unknown", "rate_limited") >= 1.0);
    assert_eq!(c("unknown", "too_large"), 1.0);
    assert!(c("unknown", "bad_request") >= 3.0);
    assert_eq!(c("set_velocity", "bad_request"), 0.0);

    // Every command is in the audit log with the user, the role and the result; the
    // accepted ones at INFO, the refused ones at WARN.
    let dir = bridge.dir.clone();
    drop(bridge);
    drop(ctl);
    check_audit_log(&dir, &token);
}

/// The audit log of the command test's bridge (stopped), read from its stderr.
fn check_audit_log(dir: &std::path::Path, token: &str) {
    let log = std::fs::read_to_string(dir.join("hmi-bridge.stderr")).expect("stderr log");
    let audit = audit_lines(&log);
    let find = |parts: &[&str]| {
        audit
            .iter()
            .find(|l| parts.iter().all(|p| l.contains(p)))
            .copied()
    };
    let accepted_hold = find(&[
        "user=\"anna\"",
        "role=\"operator\"",
        "command=\"hold\"",
        "result=\"accepted\"",
    ])
    .unwrap_or_else(|| panic!("no audit line of anna's hold in\n{}", audit.join("\n")));
    assert!(accepted_hold.contains(" INFO "), "{accepted_hold}");
    assert!(
        accepted_hold.contains("controller_response=\"request "),
        "{accepted_hold}"
    );
    let resume = find(&[
        "user=\"erik\"",
        "role=\"engineer\"",
        "command=\"resume\"",
        "result=\"accepted\"",
    ]);
    assert!(resume.is_some(), "{}", audit.join("\n"));
    let v = find(&[
        "user=\"anna\"",
        "command=\"set_velocity\"",
        "argument=\"0.003 m/s\"",
        "result=\"accepted\"",
    ]);
    assert!(v.is_some(), "{}", audit.join("\n"));
    let viewer = find(&[
        "user=\"viktor\"",
        "role=\"viewer\"",
        "command=\"hold\"",
        "result=\"forbidden\"",
    ])
    .unwrap_or_else(|| {
        panic!(
            "no audit line of the viewer's hold in\n{}",
            audit.join("\n")
        )
    });
    assert!(viewer.contains(" WARN "), "{viewer}");
    let refused = find(&["user=\"anna\"", "command=\"resume\"", "result=\"refused\""])
        .unwrap_or_else(|| panic!("no refused resume in\n{}", audit.join("\n")));
    assert!(refused.contains(" WARN "), "{refused}");
    assert!(
        refused.contains(ResponseCode::RejectedInSafeState.name()),
        "{refused}"
    );
    for result in ["unauthorized", "rate_limited", "too_large", "bad_request"] {
        assert!(
            find(&[&format!("result=\"{result}\"")]).is_some_and(|l| l.contains(" WARN ")),
            "no {result} in\n{}",
            audit.join("\n")
        );
    }
    // No secret in the log.
    assert!(!log.contains(token), "session token leaked into the log");
    for (_, _, password) in [ANNA, VIKTOR, ERIK] {
        assert!(!log.contains(password), "password leaked into the log");
    }
}

#[test]
fn hmi_logins_fail_are_limited_and_sessions_end() {
    let domain = IsolatedDomain::new("hmi-login").expect("domain");
    let bob = ("bob", "operator", "bob-password-5a6b");
    let bridge = start_bridge("hmi_login", domain.tag(), &[ANNA, bob], 2);
    let port = bridge.port;
    let _ctl = FakeController::start(domain.config().clone(), 1.0, true);
    wait_for(Duration::from_secs(10), || {
        (status(port)["connected"] == true).then_some(())
    })
    .expect("connected");

    // The login: a bearer token and an HttpOnly, SameSite=Strict cookie with it.
    let r = login(port, ANNA);
    assert_eq!(r.status, 200, "{r:?}");
    let j = r.json();
    let token = j["token"].as_str().expect("token").to_owned();
    assert_eq!(j["role"], "operator");
    assert_eq!(j["expires_in_s"], 2);
    let cookie = r
        .headers
        .lines()
        .find(|l| l.to_ascii_lowercase().starts_with("set-cookie:"))
        .unwrap_or_else(|| panic!("no cookie: {}", r.headers));
    assert!(
        cookie.contains(&format!("shield_session={token}")),
        "{cookie}"
    );
    assert!(cookie.contains("HttpOnly"), "{cookie}");
    assert!(cookie.contains("SameSite=Strict"), "{cookie}");

    // A wrong password is refused and counted; so is an unknown user.
    let wrong = (ANNA.0, ANNA.1, "not-annas-password");
    assert_eq!(login(port, wrong).status, 401);
    assert_eq!(login(port, ("nobody", "", "whatever-password")).status, 401);
    let m = parse_prometheus(&get(port, "/metrics").body);
    assert_eq!(
        metric(&m, "shield_hmi_logins_total{result=\"failed\"}"),
        2.0
    );
    assert_eq!(
        metric(&m, "shield_hmi_logins_total{result=\"success\"}"),
        1.0
    );

    // Logged out: the token is refused.
    assert_eq!(post(port, Some(&token), r#"{"action":"hold"}"#).status, 200);
    let r = request(
        port,
        "POST",
        "/api/logout",
        &[("Authorization", &format!("Bearer {token}"))],
        b"",
    );
    assert_eq!(r.status, 200, "{r:?}");
    assert_eq!(r.json()["logged_out"], true);
    let r = post(port, Some(&token), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 401, "after logout: {r:?}");
    let r = request(
        port,
        "GET",
        "/api/session",
        &[("Authorization", &format!("Bearer {token}"))],
        b"",
    );
    assert_eq!(r.json()["logged_in"], false, "{r:?}");

    // Expired (session_ttl_s = 2): refused.
    let token = session_of(port, ANNA);
    assert_eq!(
        post(port, Some(&token), r#"{"action":"resume"}"#).status,
        200
    );
    std::thread::sleep(Duration::from_millis(2300));
    let r = post(port, Some(&token), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 401, "after expiry: {r:?}");
    assert!(
        r.json()["error"]
            .as_str()
            .expect("error")
            .contains("expired"),
        "{r:?}"
    );

    // Five wrong passwords lock bob out, even with the right one; anna is not affected.
    let wrong_bob = (bob.0, bob.1, "not-bobs-password");
    for _ in 0..5 {
        assert_eq!(login(port, wrong_bob).status, 401);
    }
    let r = login(port, bob);
    assert_eq!(r.status, 429, "{r:?}");
    assert_eq!(login(port, ANNA).status, 200);

    // Twenty failures from one address (a spray over user names, none of them locked
    // by itself) lock the address out, for anna too.
    for i in 0..20 {
        let name = format!("nobody-{i}");
        let r = login(port, (&name, "", "guess-password"));
        assert!(matches!(r.status, 401 | 429), "{r:?}");
    }
    assert_eq!(login(port, ANNA).status, 429);
    let m = parse_prometheus(&get(port, "/metrics").body);
    assert!(metric(&m, "shield_hmi_logins_total{result=\"rate_limited\"}") >= 2.0);

    // Each failure is logged, naming the user and the address, never the password.
    let log = stderr_of(&bridge);
    let failed: Vec<&str> = log.lines().filter(|l| l.contains("login failed")).collect();
    assert!(failed.len() >= 7, "{log}");
    assert!(
        failed
            .iter()
            .any(|l| l.contains("bob") && l.contains("127.0.0.1")),
        "{failed:?}"
    );
    assert!(!log.contains("not-bobs-password") && !log.contains(ANNA.2));
    // Logins are in the audit log.
    assert!(
        audit_lines(&log)
            .iter()
            .any(|l| l.contains("command=\"login\"")
                && l.contains("user=\"anna\"")
                && l.contains("result=\"accepted\"")),
        "{log}"
    );
}

/// The users file through the real CLI: `list` never shows a hash or a token, an API token
/// works as a bearer token, `passwd` replaces the password, `remove` ends the account, and
/// the file is written with mode 0640.
#[test]
fn hmi_user_cli_manages_the_users_file() {
    let domain = IsolatedDomain::new("hmi-users").expect("domain");
    let bridge = start_bridge("hmi_users", domain.tag(), &[ANNA, VIKTOR], 28_800);
    let port = bridge.port;
    let cfg = bridge.dir.join("hmi.toml");
    let cli = |args: &[&str], stdin: &str| {
        let mut child = Command::new(hmi_bin())
            .arg("--config")
            .arg(&cfg)
            .args(args)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("hmi-bridge user");
        child
            .stdin
            .take()
            .expect("stdin")
            .write_all(stdin.as_bytes())
            .expect("write");
        child.wait_with_output().expect("wait")
    };
    let users_file = bridge.dir.join("users.toml");
    let text = std::fs::read_to_string(&users_file).expect("users file");
    assert!(text.contains("$argon2id$"), "{text}");
    assert!(!text.contains(ANNA.2), "password in clear");
    let mode = std::os::unix::fs::PermissionsExt::mode(
        &std::fs::metadata(&users_file).expect("meta").permissions(),
    );
    assert_eq!(mode & 0o777, 0o640);

    let out = cli(&["user", "token", "anna"], "");
    assert!(out.status.success(), "{out:?}");
    let api = String::from_utf8_lossy(&out.stdout).trim().to_owned();
    assert!(api.starts_with("shk_") && api.len() == 68, "{api}");
    let text = std::fs::read_to_string(&users_file).expect("users file");
    assert!(!text.contains(&api), "API token in clear");

    let out = cli(&["user", "list"], "");
    assert!(out.status.success(), "{out:?}");
    let listed = String::from_utf8_lossy(&out.stdout);
    assert!(
        listed.contains("anna") && listed.contains("operator"),
        "{listed}"
    );
    assert!(
        listed.contains("viktor") && listed.contains("viewer"),
        "{listed}"
    );
    assert!(
        !listed.contains("argon2") && !listed.contains('$'),
        "a hash in\n{listed}"
    );
    assert!(!listed.contains(&api), "{listed}");
    for line in text.lines().filter(|l| l.starts_with("sha256")) {
        let h = line.split('"').nth(1).expect("hash");
        assert!(!listed.contains(h), "a token hash in\n{listed}");
    }

    // The running bridge re-reads the file: the API token commands at once.
    let _ctl = FakeController::start(domain.config().clone(), 1.0, true);
    wait_for(Duration::from_secs(10), || {
        (status(port)["connected"] == true).then_some(())
    })
    .expect("connected");
    let r = post(port, Some(&api), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 200, "API token: {r:?}");
    assert_eq!(r.json()["user"], "anna");

    // passwd: the old password no longer works, the new one does.
    let out = cli(
        &["user", "passwd", "anna", "--password-stdin"],
        "anna-new-password-42\n",
    );
    assert!(out.status.success(), "{out:?}");
    assert_eq!(login(port, ANNA).status, 401);
    assert_eq!(
        login(port, ("anna", "", "anna-new-password-42")).status,
        200
    );

    // Bad input exits 2 with one line: a duplicate, a short password, an unknown role.
    let out = cli(
        &[
            "user",
            "add",
            "anna",
            "--role",
            "operator",
            "--password-stdin",
        ],
        "long-enough-pw\n",
    );
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let out = cli(
        &[
            "user",
            "add",
            "kim",
            "--role",
            "operator",
            "--password-stdin",
        ],
        "short\n",
    );
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let out = cli(
        &["user", "add", "kim", "--role", "admin", "--password-stdin"],
        "long-enough-pw\n",
    );
    assert_eq!(out.status.code(), Some(2), "{out:?}");

    // remove: the account, its sessions and its API token end.
    let session = session_of(port, VIKTOR);
    let out = cli(&["user", "remove", "anna"], "");
    assert!(out.status.success(), "{out:?}");
    let r = post(port, Some(&api), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 401, "API token of a removed user: {r:?}");
    let out = cli(&["user", "remove", "viktor"], "");
    assert!(out.status.success(), "{out:?}");
    // No account left: writes disabled, and the HMI says so.
    let r = post(port, Some(&session), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 403, "{r:?}");
    let s = status(port);
    assert_eq!(s["writes_enabled"], false);
    assert!(
        s["writes_note"]
            .as_str()
            .expect("note")
            .contains("user add"),
        "{s}"
    );
    let out = cli(&["user", "list"], "");
    assert!(!String::from_utf8_lossy(&out.stdout).contains("anna"));
}

/// `promtool check metrics` on the live exposition, before the first sample and while
/// telemetry flows; neither has a NaN.
#[test]
fn hmi_metrics_pass_promtool() {
    let promtool = std::process::Command::new("promtool")
        .arg("--version")
        .output();
    assert!(
        promtool.is_ok_and(|o| o.status.success()),
        "promtool not found: install Debian's `prometheus` package (apt-get install prometheus), which .ci/run does"
    );
    let check = |body: &str, when: &str| {
        assert!(!body.contains("NaN"), "NaN {when}:\n{body}");
        let mut child = Command::new("promtool")
            .args(["check", "metrics"])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("promtool");
        child
            .stdin
            .take()
            .expect("stdin")
            .write_all(body.as_bytes())
            .expect("write");
        let out = child.wait_with_output().expect("promtool");
        assert!(
            out.status.success(),
            "promtool check metrics {when}: {}{}\n{body}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let domain = IsolatedDomain::new("hmi-prom").expect("domain");
    let bridge = start_bridge("hmi_promtool", domain.tag(), &[ANNA], 28_800);
    let port = bridge.port;
    check(&get(port, "/metrics").body, "before the first sample");
    let _ctl = FakeController::start(domain.config().clone(), 1.0, true);
    wait_for(Duration::from_secs(10), || {
        (status(port)["connected"] == true).then_some(())
    })
    .expect("connected");
    let token = session_of(port, ANNA);
    assert_eq!(post(port, Some(&token), r#"{"action":"hold"}"#).status, 200);
    let body = get(port, "/metrics").body;
    assert!(
        body.contains("shield_cycle_wake_latency_seconds_bucket"),
        "{body}"
    );
    check(&body, "during a run");
}

#[test]
fn hmi_without_controller_times_out_and_without_accounts_refuses() {
    let domain = IsolatedDomain::new("hmi-none").expect("domain");
    let bridge = start_bridge("hmi_nocontroller", domain.tag(), &[ANNA], 28_800);
    let token = session_of(bridge.port, ANNA);
    let t0 = Instant::now();
    let r = post(bridge.port, Some(&token), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 504, "{r:?}");
    assert!(t0.elapsed() < Duration::from_secs(3));
    let s = status(bridge.port);
    assert_eq!(s["connected"], false);
    assert!(s["telemetry"].is_null());
    let m = parse_prometheus(&get(bridge.port, "/metrics").body);
    assert_eq!(metric(&m, "shield_controller_connected"), 0.0);
    assert_eq!(
        metric(
            &m,
            "shield_hmi_commands_total{command=\"hold\",result=\"timeout\"}"
        ),
        1.0
    );

    // No users file at all: writes disabled, the page says why, nothing crashes.
    let domain2 = IsolatedDomain::new("hmi-ro").expect("domain");
    let ro = start_bridge("hmi_readonly", domain2.tag(), &[], 28_800);
    assert!(!ro.dir.join("users.toml").exists());
    let r = post(ro.port, Some(&token), r#"{"action":"hold"}"#);
    assert_eq!(r.status, 403, "{r:?}");
    assert!(
        r.json()["error"]
            .as_str()
            .expect("message")
            .contains("disabled")
    );
    assert_eq!(login(ro.port, ANNA).status, 403);
    let s = status(ro.port);
    assert_eq!(s["writes_enabled"], false);
    assert!(
        s["writes_note"]
            .as_str()
            .expect("note")
            .contains("disabled"),
        "{s}"
    );
    // An empty users file is the same.
    std::fs::write(ro.dir.join("users.toml"), "").expect("empty users file");
    assert_eq!(
        post(ro.port, Some(&token), r#"{"action":"hold"}"#).status,
        403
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
    let bridge = start_bridge("hmi_latency", domain.tag(), &[], 28_800);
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
