//! The HMI bridge under attack, shared by `tests/faults.rs` and `tests/faults_slow.rs`: a
//! raw HTTP/1.1 client, a seeded fuzz of `POST /api/command` with a local oracle of what
//! the bridge must accept, oversized bodies and slow clients, and the stack the attacks
//! run against.

#![allow(clippy::unwrap_used)] // a harness of tests: a panic is a failed test

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::faults::{
    Domain, assert_thrust_in_range, controller, emulator, log_of, print_latency, stop, test_config,
    unexplained_on_this_host,
};
use crate::{
    DeployedLayout, HostSteal, Proc, Recording, bin, exclusive, read_json, scratch, wait_for,
};

/// Operator account of the HMI tests (created with `hmi-bridge user add`).
pub const OPERATOR: &str = "op-fault";
/// Its password.
pub const PASSWORD: &str = "fault-password-9c1e5d";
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

/// `hmi-bridge user add NAME --role ROLE --password-stdin`, the real CLI, run in `dir`
/// with `config` (None: the embedded default, whose users file is `dir/users.toml`).
pub fn add_user(
    hmi: &Path,
    dir: &Path,
    config: Option<&Path>,
    name: &str,
    role: &str,
    password: &str,
) {
    let mut cmd = Command::new(hmi);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    let mut child = cmd
        .args(["user", "add", name, "--role", role, "--password-stdin"])
        .current_dir(dir)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(format!("{password}\n").as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "user add {name}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `POST /api/login`; the session token on success.
pub fn login(port: u16, user: &str, password: &str) -> Result<String, Http> {
    let body = serde_json::json!({"username": user, "password": password}).to_string();
    let r = http(port, "POST", "/api/login", &[], body.as_bytes());
    if r.status != 200 {
        return Err(r);
    }
    let v: Value = serde_json::from_str(&r.body).unwrap();
    Ok(v["token"].as_str().unwrap().to_owned())
}

/// `hmi-bridge` on a free port, answering /healthz; with `operator`, the account
/// [`OPERATOR`] is added to the users file of `cfg` first.
pub fn bridge(dir: &Path, domain: &Domain, cfg: &str, name: &str, operator: bool) -> (Proc, u16) {
    if operator {
        add_user(
            &bin("hmi-bridge"),
            dir,
            Some(Path::new(cfg)),
            OPERATOR,
            "operator",
            PASSWORD,
        );
    }
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let p = Proc::start(
        name,
        &bin("hmi-bridge"),
        &["--config", cfg, "--listen", &listen],
        &[("SHIELD_IPC_PREFIX", &domain.tag), ("RUST_LOG", "info")],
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
    r#"{"action":"acknowledge","token":"fault-password-9c1e5d"}"#,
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
/// `mixed_auth` a third without a token, a third with a wrong one, a third with the
/// operator's session `token`, else all with it. Every answer must be 4xx. Returns
/// (status -> count, bodies skipped as acceptable).
pub fn fuzz_commands(
    port: u16,
    token: &str,
    seed: u64,
    count: usize,
    spacing: Duration,
    mixed_auth: bool,
) -> (Vec<(u16, usize)>, usize) {
    let mut r = Rng::new(seed);
    let mut hist: Vec<(u16, usize)> = Vec::new();
    let mut skipped = 0;
    let bearer = format!("Bearer {token}");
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
    // As deployed: the attack (this thread's clients), the bridge and the
    // emulator on CPU 0, the controller on CPU 1.
    let layout = DeployedLayout::apply();
    let steal = HostSteal::start();
    let mut emu = emulator(&dir, &domain, &cfg, "plant-emulator");
    let mut ctl =
        layout.on_cycle_cpu(|| controller(&dir, &domain, &cfg, 3600.0, "rt-controller", &[]));
    let (mut hmi, port) = bridge(&dir, &domain, &cfg, "hmi-bridge", true);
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
    let unexpected = unexplained_on_this_host(&rec, start, stop_row, &[]);
    let safe_rows = safe[start..stop_row].iter().filter(|&&x| x == 1.0).count();
    assert!(
        unexpected.is_empty(),
        "safe state during the HMI attack: {unexpected:?}; {}",
        dir.display()
    );
    eprintln!(
        "{test}: {safe_rows} safe rows between take-over and stop, all plant stalls or counted stalls of the host ({})",
        steal.describe()
    );
    let x2d = rec.col("x2d");
    let settled = x2d[stop_row - 1];
    assert!(
        (settled - 0.001).abs() < 1e-4,
        "speed setpoint changed: x2d = {settled}"
    );
    let cycles = s["cycles"].as_u64().unwrap() as f64;
    let skipped = s["skipped_cycles"].as_u64().unwrap() as f64;
    // A cycle the HMI stalls shows as skipped deadlines by the thousand (a
    // single stall of the host's, counted, is accepted above: the cycle
    // cannot tell the two apart). On a quiet machine the attack skips
    // at most 0.34 % (six runs, deployed layout and floating alike,
    // docs/PERFORMANCE.md); host load on this shared 2-vCPU VM has taken it
    // to 1.2-1.5 % in CI, to 6.3 % beside two builds and to 16.5 % in one
    // CI run: counted, never hidden. Busy vCPUs of this VM see a third of
    // their time stolen at such moments (/proc/stat), and the deadlines
    // stolen from the cycle's CPU (rt.cpu = 1 of the embedded profile) are
    // the hypervisor's, not the HMI's.
    let stolen_ms = steal.cpu_ms(1).unwrap_or(0.0);
    let stolen = stolen_ms / (s["period_s"].as_f64().unwrap() * 1e3);
    eprintln!(
        "{test}: {skipped} skipped of {cycles} cycles; {stolen_ms:.0} ms stolen from the cycle's CPU"
    );
    assert!(
        skipped <= 0.05 * cycles + stolen,
        "{skipped} skipped of {cycles} cycles, {stolen_ms:.0} ms stolen from the cycle's CPU"
    );
}

/// Unauthorised writes on a bridge with an operator account and on one without any.
pub fn unauthorised_writes(port: u16, dir: &Path, domain: &Domain) {
    let hold = br#"{"action":"hold"}"#;
    let token = login(port, OPERATOR, PASSWORD).unwrap();
    let wrong = [
        None,
        Some("Bearer wrong-token".to_string()),
        Some(format!("Bearer {token}x")),
        Some(format!("Bearer {}", &token[..token.len() - 1])),
        Some(format!("bearer {token}")),
        Some(format!("Basic {token}")),
        Some(token.clone()),
        Some("Bearer ".to_string()),
        Some(format!("Bearer {PASSWORD}")),
        Some("Bearer shk_0000000000000000000000000000000000000000000000000000000000000000".into()),
    ];
    for auth in &wrong {
        let r = post_command(port, auth.as_deref(), hold);
        assert_eq!(r.status, 401, "auth {auth:?}: {r:?}");
        assert!(!r.body.contains(&token), "token echoed");
    }
    let r = http(
        port,
        "POST",
        &format!("/api/command?token={token}"),
        &[],
        hold,
    );
    assert_eq!(r.status, 401, "token in the query: {r:?}");
    let r = login(port, OPERATOR, "wrong-password").unwrap_err();
    assert_eq!(r.status, 401, "{r:?}");
    // A bridge without an account: writes disabled, and no login either.
    let ro_dir = dir.join("readonly");
    std::fs::create_dir_all(&ro_dir).unwrap();
    let ro_cfg = test_config(&ro_dir, &[]);
    let (mut ro, ro_port) = bridge(&ro_dir, domain, &ro_cfg, "hmi-bridge-readonly", false);
    let r = post_command(ro_port, Some(&format!("Bearer {token}")), hold);
    assert_eq!(r.status, 403, "{r:?}");
    assert_eq!(login(ro_port, OPERATOR, PASSWORD).unwrap_err().status, 403);
    stop(&mut ro, &ro_dir);
}

/// Oversized bodies (declared and streamed, the operator's session `token` on the
/// authenticated ones) while /api/status keeps answering.
pub fn oversized_bodies(port: u16, token: &str) -> f64 {
    // Declared far beyond the limit, body never sent.
    let head = "POST /api/command HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: 99999999999\r\n\r\n";
    assert_eq!(http_raw(port, head, b"").unwrap().status, 413);
    // Declared 1 MB with the right token, streamed in a thread while status is polled.
    let head = format!(
        "POST /api/command HTTP/1.1\r\nHost: x\r\nConnection: close\r\nAuthorization: Bearer {token}\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n"
    );
    let streamer = std::thread::spawn(move || upload(port, &head, &vec![b'x'; 1_000_000]));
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
        "POST /api/command HTTP/1.1\r\nHost: x\r\nConnection: close\r\nAuthorization: Bearer {token}\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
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

/// `GET path` on loopback `port` (Connection: close): status and body; None when it does
/// not answer.
pub fn http_get(port: u16, path: &str) -> Option<(u16, String)> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut raw = String::new();
    s.read_to_string(&mut raw).ok()?;
    let (head, body) = raw.split_once("\r\n\r\n")?;
    let status = head.split_whitespace().nth(1)?.parse().ok()?;
    Some((status, body.to_owned()))
}
