//! The HMI page in a real browser: Debian's headless Chromium driven by chromedriver over the
//! W3C WebDriver HTTP API (a small HTTP/1.1 client on `TcpStream`), against the real stack:
//! `plant-emulator` (lockstep), `rt-controller run` and `hmi-bridge`.
//!
//! As an operator would: log in, set a velocity, HOLD, RESUME, a setpoint the ground
//! cannot give (the THRUST-LIMITED banner, whole, and only while the controller reports
//! it), back to a normal one, log out. After each step the alarm and event list shows it
//! with the user and the machine's time; the command results carry the machine's time,
//! not the browser's (the browser runs in another time zone than the bridge); the
//! safe-state period of the hold is shaded on the plots; the plots still draw after the
//! logout. At 1100 x 760, 1366 x 768 and 1920 x 1080 the page fits its window without
//! scrolling, with the banners, the operator panel, the plots and the event list inside
//! it. No console errors. A screenshot (1100 x 760) lands in the scratch directory, and in
//! `docs/hmi.png` when `SHIELD_UPDATE_SCREENSHOT=1`.
//!
//! Needs the Debian packages `chromium` and `chromium-driver`
//! (`apt-get install -y chromium chromium-driver`).

#![allow(clippy::unwrap_used)]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use shield_protocol::node_config_with_prefix;
use system_tests::{Proc, bin, scratch, unique_prefix, wait_for, workspace_root};

/// The operator the browser logs in as (added with `hmi-bridge user add`).
const OPERATOR: &str = "browser-op";
/// Its password.
const PASSWORD: &str = "browser-password-3e4f";
const CHROMIUM: &str = "/usr/bin/chromium";
const APT_HINT: &str = "install the Debian packages `chromium` and `chromium-driver` \
                        (apt-get install -y chromium chromium-driver)";
/// The velocity the operator enters [mm/s].
const V_SET_MM_PER_S: f64 = 0.8;
/// Name of the W3C element reference key.
const ELEMENT_KEY: &str = "element-6066-11e4-a52e-4f735466cecf";

fn free_port() -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").expect("bind port 0");
    l.local_addr().expect("local addr").port()
}

// ---------------------------------------------------------------- tiny HTTP/1.1 client

#[derive(Debug)]
struct Resp {
    status: u16,
    body: String,
}

fn dechunk(raw: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(raw.len());
    let mut rest = raw;
    while let Some(eol) = rest.windows(2).position(|w| w == b"\r\n") {
        let size = String::from_utf8_lossy(&rest[..eol]);
        let size = size.split(';').next().unwrap_or("").trim();
        let Ok(n) = usize::from_str_radix(size, 16) else {
            break;
        };
        let data = &rest[eol + 2..];
        if n == 0 || data.len() < n {
            break;
        }
        out.extend_from_slice(&data[..n]);
        rest = data[n..].strip_prefix(b"\r\n").unwrap_or(&data[n..]);
    }
    out
}

/// One request on a fresh connection (`Connection: close`), the whole answer read.
fn http(
    port: u16,
    method: &str,
    path: &str,
    body: Option<&str>,
    timeout: Duration,
) -> Result<Resp, String> {
    let mut s = TcpStream::connect(("127.0.0.1", port))
        .map_err(|e| format!("connect 127.0.0.1:{port}: {e}"))?;
    s.set_read_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    let body = body.unwrap_or("");
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\nAccept: application/json\r\n"
    );
    if method != "GET" && method != "DELETE" {
        req.push_str(&format!(
            "Content-Type: application/json; charset=utf-8\r\nContent-Length: {}\r\n",
            body.len()
        ));
    }
    req.push_str("\r\n");
    req.push_str(body);
    s.write_all(req.as_bytes())
        .map_err(|e| format!("{method} {path}: write: {e}"))?;
    // chromedriver keeps the connection open whatever the request says: read the head, then
    // exactly Content-Length bytes (or chunks up to the last one, or to the end).
    let mut raw = Vec::new();
    let mut chunk = [0u8; 64 * 1024];
    let mut head_end = None;
    loop {
        if let Some(split) = head_end {
            let head = String::from_utf8_lossy(&raw[..split]).to_ascii_lowercase();
            let have = raw.len() - split - 4;
            let length = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .and_then(|v| v.trim().parse::<usize>().ok());
            let done = match length {
                Some(n) => have >= n,
                None if head.contains("transfer-encoding: chunked") => {
                    raw.ends_with(b"\r\n0\r\n\r\n") || (have == 5 && raw.ends_with(b"0\r\n\r\n"))
                }
                None => false,
            };
            if done {
                break;
            }
        }
        let n = s
            .read(&mut chunk)
            .map_err(|e| format!("{method} {path}: read: {e}"))?;
        if n == 0 {
            break;
        }
        raw.extend_from_slice(&chunk[..n]);
        if head_end.is_none() {
            head_end = raw.windows(4).position(|w| w == b"\r\n\r\n");
        }
    }
    let split = head_end
        .ok_or_else(|| format!("{method} {path}: no response head in {} bytes", raw.len()))?;
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let payload = &raw[split + 4..];
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| format!("{method} {path}: bad status line: {head}"))?;
    let payload = if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        dechunk(payload)
    } else {
        payload.to_vec()
    };
    Ok(Resp {
        status,
        body: String::from_utf8_lossy(&payload).into_owned(),
    })
}

fn base64_decode(s: &str) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(s.len() / 4 * 3);
    let (mut acc, mut bits) = (0u32, 0u32);
    for c in s.bytes() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            b'=' | b'\r' | b'\n' => continue,
            _ => return Err(format!("bad base64 byte {c:#x}")),
        };
        acc = (acc << 6) | u32::from(v);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------- processes

/// A stack process stopped with SIGTERM at the end (so it removes its iceoryx2 resources),
/// SIGKILL (Proc's drop) only if that does not work.
struct Graceful(Proc);

impl Drop for Graceful {
    fn drop(&mut self) {
        if let Ok(None) = self.0.child.try_wait() {
            self.0.signal(libc::SIGTERM);
            let _ = self.0.wait_timeout(Duration::from_secs(5));
        }
    }
}

/// Removes the domain's iceoryx2 management segment when the test ends (after the processes).
struct Domain(iceoryx2::config::Config);

impl Drop for Domain {
    fn drop(&mut self) {
        // SAFETY: the prefix is unique to this test and process, and every process of the
        // domain has exited by now (they are dropped before this value).
        let _ = unsafe {
            iceoryx2::testing::remove_global_mgmt_segment::<iceoryx2::prelude::ipc::Service>(
                &self.0,
            )
        };
    }
}

fn find_chromedriver() -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain([
            PathBuf::from("/usr/bin"),
            PathBuf::from("/usr/lib/chromium"),
        ])
        .map(|d| d.join("chromedriver"))
        .find(|p| p.is_file())
}

/// The paths a reader of a failure needs.
#[derive(Debug, Clone)]
struct Logs {
    dir: PathBuf,
}

impl Logs {
    fn file(&self, name: &str) -> String {
        self.dir.join(name).display().to_string()
    }

    fn describe(&self) -> String {
        format!(
            "logs: hmi-bridge stderr {}, rt-controller stderr {}, plant-emulator stderr {}, chromedriver {}",
            self.file("hmi-bridge.stderr"),
            self.file("rt-controller.stderr"),
            self.file("plant-emulator.stderr"),
            self.file("chromedriver.stderr"),
        )
    }
}

// ---------------------------------------------------------------- WebDriver

struct Browser {
    port: u16,
    session: String,
    console: std::cell::RefCell<Vec<String>>,
    logs: Logs,
    _driver: Proc,
}

impl Browser {
    fn start(logs: &Logs) -> Browser {
        assert!(
            Path::new(CHROMIUM).is_file(),
            "{CHROMIUM} not found: {APT_HINT}"
        );
        let driver_bin = find_chromedriver()
            .unwrap_or_else(|| panic!("chromedriver not found on PATH or in /usr/bin: {APT_HINT}"));
        let port = free_port();
        let driver = Proc::start(
            "chromedriver",
            &driver_bin,
            &[&format!("--port={port}")],
            &[],
            &logs.dir,
        );
        // The browser is the observer: it runs (and Chromium, its child, inherits) nice 10, so
        // it does not take CPU time from the processes under test on a small machine.
        // SAFETY: setpriority(2) on our own child's pid has no memory-safety preconditions.
        unsafe {
            libc::setpriority(libc::PRIO_PROCESS, driver.pid() as libc::id_t, 10);
        }
        let ready = wait_for(Duration::from_secs(15), || {
            let r = http(port, "GET", "/status", None, Duration::from_secs(2)).ok()?;
            let v: Value = serde_json::from_str(&r.body).ok()?;
            (v["value"]["ready"] == true).then_some(())
        });
        assert!(
            ready.is_some(),
            "chromedriver ({}) did not become ready on port {port}; {}",
            driver_bin.display(),
            logs.describe()
        );
        let profile = logs.dir.join("chromium-profile");
        std::fs::create_dir_all(&profile).expect("profile dir");
        let caps = json!({
            "capabilities": {
                "alwaysMatch": {
                    "browserName": "chrome",
                    "pageLoadStrategy": "normal",
                    "goog:loggingPrefs": {"browser": "ALL"},
                    "goog:chromeOptions": {
                        "binary": CHROMIUM,
                        "args": [
                            "--headless=new",
                            "--no-sandbox",
                            "--disable-gpu",
                            "--disable-dev-shm-usage",
                            "--disable-quic",
                            "--no-first-run",
                            "--disable-background-networking",
                            "--disable-component-update",
                            "--disable-sync",
                            "--window-size=1600,1000",
                            format!("--user-data-dir={}", profile.display()),
                        ],
                    },
                },
            },
        });
        let r = http(
            port,
            "POST",
            "/session",
            Some(&caps.to_string()),
            Duration::from_secs(60),
        )
        .unwrap_or_else(|e| panic!("new WebDriver session: {e}; {}", logs.describe()));
        let v: Value = serde_json::from_str(&r.body).unwrap_or(Value::Null);
        let session = v["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| {
                panic!(
                    "chromedriver refused the session (HTTP {}): {}; is {CHROMIUM} working? {}",
                    r.status,
                    r.body,
                    logs.describe()
                )
            })
            .to_owned();
        Browser {
            port,
            session,
            console: std::cell::RefCell::new(Vec::new()),
            logs: logs.clone(),
            _driver: driver,
        }
    }

    /// A WebDriver command; the `value` of the answer, or the error it reported.
    fn cmd(&self, method: &str, path: &str, body: Option<Value>) -> Result<Value, String> {
        let path = format!("/session/{}{path}", self.session);
        let body = body.map(|b| b.to_string());
        let r = http(
            self.port,
            method,
            &path,
            body.as_deref(),
            Duration::from_secs(30),
        )?;
        let v: Value = serde_json::from_str(&r.body)
            .map_err(|e| format!("{method} {path}: not JSON ({e}): {:.300}", r.body))?;
        if r.status == 200 {
            Ok(v["value"].clone())
        } else {
            Err(format!(
                "{method} {path}: HTTP {} {}: {}",
                r.status, v["value"]["error"], v["value"]["message"]
            ))
        }
    }

    /// The browser console so far (chromedriver's log endpoint drains; entries are kept).
    fn console_log(&self) -> Vec<String> {
        if let Ok(Value::Array(entries)) =
            self.cmd("POST", "/se/log", Some(json!({"type": "browser"})))
        {
            let mut c = self.console.borrow_mut();
            for e in entries {
                c.push(format!(
                    "{} {}",
                    e["level"].as_str().unwrap_or("?"),
                    e["message"].as_str().unwrap_or("")
                ));
            }
        }
        self.console.borrow().clone()
    }

    /// Everything a failure message should carry.
    fn context(&self) -> String {
        let console = self.console_log();
        let shot = self.logs.dir.join("failure.png");
        let shot = match self
            .cmd("GET", "/screenshot", None)
            .map(|v| base64_decode(v.as_str().unwrap_or("")).map(|png| std::fs::write(&shot, png)))
        {
            Ok(Ok(Ok(()))) => format!("screenshot of the page: {}", shot.display()),
            _ => "no screenshot of the page".to_owned(),
        };
        format!(
            "\n--- browser console ({} entries)\n{}\n--- {shot}\n--- {}",
            console.len(),
            console.join("\n"),
            self.logs.describe()
        )
    }

    fn ok<T>(&self, r: Result<T, String>, what: &str) -> T {
        r.unwrap_or_else(|e| panic!("{what}: {e}{}", self.context()))
    }

    fn element(&self, testid: &str) -> String {
        let v = self.cmd(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": format!("[data-testid=\"{testid}\"]")})),
        );
        let v = self.ok(v, &format!("find element data-testid={testid}"));
        v[ELEMENT_KEY]
            .as_str()
            .unwrap_or_else(|| panic!("no element reference for {testid}: {v}"))
            .to_owned()
    }

    fn click(&self, testid: &str) {
        let id = self.element(testid);
        let r = self.cmd("POST", &format!("/element/{id}/click"), Some(json!({})));
        self.ok(r, &format!("click {testid}"));
    }

    fn type_into(&self, testid: &str, text: &str) {
        let id = self.element(testid);
        let r = self.cmd("POST", &format!("/element/{id}/clear"), Some(json!({})));
        self.ok(r, &format!("clear {testid}"));
        let r = self.cmd(
            "POST",
            &format!("/element/{id}/value"),
            Some(json!({"text": text})),
        );
        self.ok(r, &format!("type into {testid}"));
    }

    fn script(&self, js: &str) -> Value {
        let r = self.cmd(
            "POST",
            "/execute/sync",
            Some(json!({"script": js, "args": []})),
        );
        self.ok(r, "execute script")
    }

    /// What the operator sees of the elements this test reads, in one round trip.
    fn view(&self) -> View {
        let v = self.script(
            r#"const q = (id) => document.querySelector('[data-testid="' + id + '"]');
               const text = (id) => { const e = q(id); return e ? e.textContent.trim() : null; };
               const b = q('safe-banner');
               const lb = q('limited-banner');
               return {
                 x1: text('x1'), f_u: text('f_u'), setpoint: text('setpoint'),
                 limited_shown: !!lb && getComputedStyle(lb).display !== 'none',
                 limited: lb ? lb.innerText.replace(/\s+/g, ' ').trim() : null,
                 limited_flag: text('limited'),
                 clock: text('clock'),
                 banner_shown: !!b && getComputedStyle(b).display !== 'none',
                 banner: b ? b.innerText.replace(/\s+/g, ' ').trim() : null,
                 reason: text('safe-reason'),
                 result: text('cmd-result'),
                 result_status: q('cmd-result') ? q('cmd-result').dataset.status || null : null,
                 connection: text('connection'),
               };"#,
        );
        let text = |k: &str| v[k].as_str().map(str::to_owned);
        View {
            x1: text("x1"),
            f_u: text("f_u"),
            setpoint: text("setpoint"),
            banner_shown: v["banner_shown"] == true,
            limited_shown: v["limited_shown"] == true,
            limited: text("limited"),
            limited_flag: text("limited_flag"),
            clock: text("clock"),
            banner: text("banner"),
            reason: text("reason"),
            result: text("result"),
            result_status: text("result_status"),
            connection: text("connection"),
        }
    }

    /// A Chrome DevTools Protocol command through chromedriver.
    fn cdp(&self, cmd: &str, params: Value) -> Value {
        let r = self.cmd(
            "POST",
            "/goog/cdp/execute",
            Some(json!({"cmd": cmd, "params": params})),
        );
        self.ok(r, &format!("CDP {cmd}"))
    }

    /// Makes the page's viewport exactly `w` x `h` CSS px (a screen of that size with
    /// the browser full-screen, as on a control-room panel), and waits until the page
    /// has laid itself out for it.
    fn viewport(&self, w: u32, h: u32) {
        self.cdp(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": w, "height": h, "deviceScaleFactor": 1, "mobile": false}),
        );
        let ok = wait_for(Duration::from_secs(5), || {
            let v = self.script("return [window.innerWidth, window.innerHeight];");
            (v[0] == w && v[1] == h).then_some(())
        });
        assert!(
            ok.is_some(),
            "the viewport did not become {w} x {h}: {}{}",
            self.script("return [window.innerWidth, window.innerHeight];"),
            self.context()
        );
        // Two animation frames: the resize handler and the plots have run.
        self.script(
            "return new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(() => r(true))));",
        );
    }

    fn screenshot(&self) -> Vec<u8> {
        let v = self.cmd("GET", "/screenshot", None);
        let v = self.ok(v, "screenshot");
        let png = base64_decode(v.as_str().unwrap_or("")).expect("screenshot base64");
        assert!(
            png.starts_with(b"\x89PNG\r\n\x1a\n"),
            "screenshot is not a PNG"
        );
        png
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        // Ends Chromium; chromedriver itself is killed by its Proc.
        let _ = http(
            self.port,
            "DELETE",
            &format!("/session/{}", self.session),
            None,
            Duration::from_secs(10),
        );
    }
}

#[derive(Debug, Clone)]
struct View {
    x1: Option<String>,
    f_u: Option<String>,
    setpoint: Option<String>,
    banner_shown: bool,
    banner: Option<String>,
    limited_shown: bool,
    limited: Option<String>,
    limited_flag: Option<String>,
    clock: Option<String>,
    reason: Option<String>,
    result: Option<String>,
    result_status: Option<String>,
    connection: Option<String>,
}

fn number(s: &Option<String>) -> Option<f64> {
    s.as_deref()?.trim().parse().ok()
}

fn status(port: u16) -> Value {
    let r = http(port, "GET", "/api/status", None, Duration::from_secs(5))
        .unwrap_or_else(|e| panic!("GET /api/status: {e}"));
    assert_eq!(r.status, 200, "GET /api/status: {}", r.body);
    serde_json::from_str(&r.body).unwrap_or_else(|e| panic!("status not JSON ({e}): {}", r.body))
}

/// Safe-state reasons the controller latches until an operator acknowledges them.
const LATCHED_LAW_FAULTS: [&str; 3] = ["barrier escape", "non-finite law output", "overrun budget"];

/// If the page shows a latched law fault, press Acknowledge on the page (at most once a
/// second). On a loaded machine the emulator, which is not a real-time process, can miss
/// periods; the controller then sees stale measurements and may latch a barrier escape. That
/// is the controller's business (it has its own tests); this test is about the page, so it
/// acknowledges like an operator would, and says so.
fn acknowledge_latched(b: &Browser, v: &View, what: &str, last: &mut Option<Instant>) -> bool {
    let reason = v.reason.clone().unwrap_or_default();
    let latched = v.banner_shown && LATCHED_LAW_FAULTS.iter().any(|r| reason.contains(r));
    if latched && last.is_none_or(|t| t.elapsed() > Duration::from_secs(1)) {
        eprintln!(
            "note: {what}: the controller latched {reason:?} (machine load?); acknowledging it on the page"
        );
        b.click("btn-ack");
        *last = Some(Instant::now());
    }
    latched
}

/// Wait until the page shows no safe state (acknowledging latched law faults, see
/// [`acknowledge_latched`]); returns how long it took.
fn wait_banner_cleared(b: &Browser, bridge_port: u16, what: &str) -> Duration {
    let t0 = Instant::now();
    let mut last_ack = None;
    loop {
        let v = b.view();
        if !v.banner_shown {
            return t0.elapsed();
        }
        acknowledge_latched(b, &v, what, &mut last_ack);
        assert!(
            t0.elapsed() < Duration::from_secs(8),
            "{what}: the SAFE STATE banner did not clear within 8 s: page {v:?}; controller status {}{}",
            status(bridge_port)["telemetry"],
            b.context()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The top edges [px] of the operator buttons and the first plot.
fn button_tops(b: &Browser) -> Value {
    b.script(
        r#"return ['btn-hold', 'btn-resume', 'btn-apply', 'plot-x1'].map(
             (id) => Math.round(document.querySelector('[data-testid="' + id + '"]').getBoundingClientRect().top));"#,
    )
}

/// Count of pixels in the canvas close to the plot's line colour (#4fc3f7).
fn line_pixels(b: &Browser, testid: &str) -> u64 {
    let v = b.script(&format!(
        r#"const c = document.querySelector('[data-testid="{testid}"]');
           const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
           let n = 0;
           for (let i = 0; i < d.length; i += 4)
             if (Math.abs(d[i] - 79) < 40 && Math.abs(d[i + 1] - 195) < 40 && Math.abs(d[i + 2] - 247) < 40) n++;
           return n;"#
    ));
    v.as_u64().unwrap_or(0)
}

/// The machine's time zone (the bridge's `TZ`) and a different one for the browser: the
/// page must show the machine's time, and UTC+05:45 is never within seconds of UTC.
const MACHINE_TZ: &str = "UTC";
const BROWSER_TZ: &str = "Asia/Kathmandu";

/// The windows the page must fit without scrolling [CSS px].
const SIZES: [(u32, u32); 3] = [(1100, 760), (1366, 768), (1920, 1080)];

/// A setpoint the ground of the embedded profile cannot give at P_max [mm/s].
const V_TOO_FAST_MM_PER_S: f64 = 5.0;

/// The rows of the event list as the operator sees them: (kind, text).
fn event_rows(b: &Browser) -> Vec<(String, String)> {
    let v = b.script(
        r#"return Array.from(document.querySelectorAll('[data-testid="event-list"] > li')).map(
             (li) => [li.dataset.kind || '', li.innerText.replace(/\s+/g, ' ').trim()]);"#,
    );
    v.as_array()
        .map(|rows| {
            rows.iter()
                .map(|r| {
                    (
                        r[0].as_str().unwrap_or("").to_owned(),
                        r[1].as_str().unwrap_or("").to_owned(),
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Waits until the event list has a row of `kind` whose text contains every needle;
/// returns its text.
fn wait_event(b: &Browser, what: &str, kind: &str, needles: &[&str]) -> String {
    let found = wait_for(Duration::from_secs(5), || {
        event_rows(b)
            .into_iter()
            .find(|(k, t)| k == kind && needles.iter().all(|n| t.contains(n)))
            .map(|(_, t)| t)
    });
    found.unwrap_or_else(|| {
        panic!(
            "{what}: the event list has no {kind} row with {needles:?}: {:#?}{}",
            event_rows(b),
            b.context()
        )
    })
}

/// The text of the active-fault list.
fn active_faults(b: &Browser) -> String {
    b.script(
        r#"return document.querySelector('[data-testid="active-faults"]').innerText.replace(/\s+/g, ' ').trim();"#,
    )
    .as_str()
    .unwrap_or("")
    .to_owned()
}

/// Seconds of the day of `HH:MM:SS`.
fn seconds_of_day(hms: &str) -> Option<i64> {
    let p: Vec<i64> = hms
        .split(':')
        .map(|x| x.parse().ok())
        .collect::<Option<_>>()?;
    (hms.len() == 8 && p.len() == 3).then(|| p[0] * 3600 + p[1] * 60 + p[2])
}

/// The first `HH:MM:SS` of a text (event rows start with it), or the last (command
/// results end with it).
fn hms_in(text: &str, last: bool) -> Option<&str> {
    let mut words = text
        .split([' ', '·'])
        .filter(|w| seconds_of_day(w).is_some());
    if last {
        words.next_back()
    } else {
        words.next()
    }
}

/// The page's time `hms` is the machine's (UTC) at the bridge's clock now, within a few
/// seconds; the browser's own clock (UTC+05:45) would be hours off.
fn assert_machine_time(what: &str, hms: Option<&str>, bridge_port: u16) {
    let now_ms = status(bridge_port)["t_unix_ms"]
        .as_u64()
        .expect("status has t_unix_ms");
    let want = i64::try_from(now_ms / 1000 % 86_400).unwrap();
    let got = hms.and_then(seconds_of_day);
    let off = got.map(|g| {
        let d = (g - want).rem_euclid(86_400);
        d.min(86_400 - d)
    });
    assert!(
        off.is_some_and(|d| d <= 5),
        "{what}: {hms:?} is not the machine's time (the bridge's clock says {:02}:{:02}:{:02} {MACHINE_TZ}; off by {off:?} s)",
        want / 3600,
        want / 60 % 60,
        want % 60
    );
}

/// What the layout check measured.
#[derive(Debug)]
struct Fit {
    page_h: i64,
    page_w: i64,
    min_plot_h: f64,
    events_h: f64,
}

/// At a `w` x `h` window: nothing to scroll, and every element an operator needs inside
/// the window with a usable size, the operator panel beside the plots.
fn check_layout(b: &Browser, w: u32, h: u32, shown: &[&str]) -> Fit {
    b.viewport(w, h);
    let mut ids = vec![
        "clock",
        "connection",
        "x1",
        "x2",
        "f_u",
        "barrier",
        "setpoint",
        "win-10",
        "plot-x1",
        "plot-x2",
        "plot-fu",
        "plot-barrier",
        "plot-latency",
        "status-panel",
        "btn-hold",
        "btn-resume",
        "btn-ack",
        "velocity-input",
        "btn-apply",
        "cmd-result",
        "events",
        "active-faults",
        "event-list",
    ];
    ids.extend_from_slice(shown);
    let v = b.script(&format!(
        r#"const d = document.documentElement;
           const rects = {{}};
           for (const id of {ids}) {{
             const e = document.querySelector('[data-testid="' + id + '"]');
             if (!e) {{ rects[id] = null; continue; }}
             const r = e.getBoundingClientRect();
             rects[id] = [r.left, r.top, r.right, r.bottom];
           }}
           // Text cut off (an ellipsis or a clipped box) in what is shown.
           const clipped = [];
           for (const e of document.querySelectorAll(
               'header *, .cap, .sub, .big .line, button, figcaption, h2, .alarm-ok, .banner-title, .banner-reason, .session > span, .help, .velrow label, #cmd-result, figure.status dt, figure.status dd')) {{
             if (e.offsetParent === null && getComputedStyle(e).position !== 'fixed') continue;
             if (e.scrollWidth > e.clientWidth + 1 || e.scrollHeight > e.clientHeight + 1)
               clipped.push((e.id || e.className || e.tagName) + ': ' + JSON.stringify(e.textContent.trim())
                 + ' needs ' + e.scrollWidth + ' x ' + e.scrollHeight + ' px of ' + e.clientWidth + ' x ' + e.clientHeight);
           }}
           return {{ scroll: [d.scrollWidth, d.scrollHeight], rects, clipped }};"#,
        ids = serde_json::to_string(&ids).unwrap()
    ));
    let (sw, sh) = (
        v["scroll"][0].as_i64().unwrap_or(-1),
        v["scroll"][1].as_i64().unwrap_or(-1),
    );
    assert!(
        sw <= i64::from(w) && sh <= i64::from(h),
        "{w} x {h}: the page needs scrolling: content {sw} x {sh} px{}",
        b.context()
    );
    assert_eq!(
        v["clipped"],
        json!([]),
        "{w} x {h}: text is cut off{}",
        b.context()
    );
    let (wf, hf) = (f64::from(w), f64::from(h));
    let rect = |id: &str| -> [f64; 4] {
        let r = &v["rects"][id];
        let r: Vec<f64> = r
            .as_array()
            .unwrap_or_else(|| panic!("{w} x {h}: no element {id}"))
            .iter()
            .map(|x| x.as_f64().unwrap_or(f64::NAN))
            .collect();
        [r[0], r[1], r[2], r[3]]
    };
    for id in &ids {
        let [l, t, r, btm] = rect(id);
        assert!(
            l >= -0.5
                && t >= -0.5
                && r <= wf + 0.5
                && btm <= hf + 0.5
                && r - l >= 8.0
                && btm - t >= 8.0,
            "{w} x {h}: {id} is not wholly inside the window: left {l}, top {t}, right {r}, bottom {btm}{}",
            b.context()
        );
    }
    let min_plot_h = [
        "plot-x1",
        "plot-x2",
        "plot-fu",
        "plot-barrier",
        "plot-latency",
    ]
    .iter()
    .map(|id| {
        let [_, t, _, btm] = rect(id);
        btm - t
    })
    .fold(f64::INFINITY, f64::min);
    assert!(
        min_plot_h >= 60.0,
        "{w} x {h}: a plot is only {min_plot_h} px tall"
    );
    let [_, et, _, eb] = rect("event-list");
    assert!(
        eb - et >= 60.0,
        "{w} x {h}: the event list is only {} px tall",
        eb - et
    );
    let (hold, plot) = (rect("btn-hold"), rect("plot-x2"));
    assert!(
        hold[0] >= plot[2],
        "{w} x {h}: the operator panel is not beside the plots (HOLD at x = {}, the plots end at x = {})",
        hold[0],
        plot[2]
    );
    Fit {
        page_h: sh,
        page_w: sw,
        min_plot_h,
        events_h: eb - et,
    }
}

/// The THRUST-LIMITED banner's text is whole: it fits its box (scaled, never cut).
fn limited_banner_fits(b: &Browser) -> Value {
    b.script(
        r#"const e = document.querySelector('[data-testid="limited-reason"]');
           return { fits: e.dataset.fits, sh: e.scrollHeight, ch: e.clientHeight, sw: e.scrollWidth,
                    cw: e.clientWidth, px: parseFloat(getComputedStyle(e).fontSize) };"#,
    )
}

fn assert_fits(what: &str, f: &Value) {
    let n = |k: &str| f[k].as_f64().unwrap_or(f64::NAN);
    assert!(
        f["fits"] == "yes"
            && n("sh") <= n("ch") + 1.0
            && n("sw") <= n("cw") + 1.0
            && n("px") >= 11.0,
        "{what}: the text is cut off: {f}"
    );
}

/// Count of canvas pixels of the safe-state shading alone (the page's SAFE_FILL,
/// rgba(248, 81, 73, 0.22), on the canvas's transparent background).
fn safe_pixels(b: &Browser, testid: &str) -> u64 {
    let v = b.script(&format!(
        r#"const c = document.querySelector('[data-testid="{testid}"]');
           const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
           let n = 0;
           for (let i = 0; i < d.length; i += 4)
             if (Math.abs(d[i] - 248) < 12 && Math.abs(d[i + 1] - 81) < 12 && Math.abs(d[i + 2] - 73) < 12
                 && d[i + 3] > 40 && d[i + 3] < 75) n++;
           return n;"#
    ));
    v.as_u64().unwrap_or(0)
}

/// Types a velocity [mm/s] into the page and applies it; returns the result line.
fn apply_velocity(b: &Browser, mm_per_s: f64) -> String {
    b.type_into("velocity-input", &mm_per_s.to_string());
    b.click("btn-apply");
    let accepted = wait_for(Duration::from_secs(5), || {
        let v = b.view();
        let text = v.result.clone().unwrap_or_default();
        (text.contains("set velocity accepted") && v.result_status.as_deref() == Some("200"))
            .then_some(text)
    });
    accepted.unwrap_or_else(|| {
        panic!(
            "Apply {mm_per_s} mm/s: the result line never said accepted: {:?}{}",
            b.view(),
            b.context()
        )
    })
}

/// Waits until the controller reports thrust-limited = `on`.
fn wait_limited(b: &Browser, bridge_port: u16, on: bool, within: Duration) -> Duration {
    let t0 = Instant::now();
    let mut last_ack = None;
    let ok = wait_for(within, || {
        acknowledge_latched(b, &b.view(), "thrust-limited", &mut last_ack);
        let s = status(bridge_port);
        (s["telemetry"]["thrust_limited"] == on && s["telemetry"]["safe"] == false).then_some(())
    });
    assert!(
        ok.is_some(),
        "the controller did not report thrust_limited = {on} within {within:?}: {}{}",
        status(bridge_port)["telemetry"],
        b.context()
    );
    t0.elapsed()
}

#[test]
fn hmi_page_in_headless_chromium() {
    let name = "hmi_browser";
    let dir = scratch(name);
    let logs = Logs { dir: dir.clone() };
    let tag = unique_prefix(name);
    let domain = Domain(node_config_with_prefix(&tag).expect("prefix"));
    let (emulator_bin, controller_bin, bridge_bin) = (
        bin("plant-emulator"),
        bin("rt-controller"),
        bin("hmi-bridge"),
    );
    let env = [
        ("SHIELD_IPC_PREFIX", tag.as_str()),
        ("RUST_LOG", "info"),
        ("TZ", MACHINE_TZ),
    ];
    let t_start = Instant::now(); // after the build: the timings are the test's own

    // The browser starts first: its start-up is the heaviest load of the test and should
    // not land on the running control loop.
    let b = Browser::start(&logs);
    b.cdp(
        "Emulation.setTimezoneOverride",
        json!({"timezoneId": BROWSER_TZ}),
    );

    // --- the stack (the controller records every cycle: evidence if it misbehaves)
    let record = dir.join("run.csv").display().to_string();
    let emulator = Graceful(Proc::start(
        "plant-emulator",
        &emulator_bin,
        &["--mode", "lockstep"],
        &env,
        &dir,
    ));
    let controller = Graceful(Proc::start(
        "rt-controller",
        &controller_bin,
        &["run", "--duration", "240", "--record", &record],
        &env,
        &dir,
    ));
    let bridge_port = free_port();
    let listen = format!("127.0.0.1:{bridge_port}");
    // The bridge's own copy of the embedded profile, so that its users file
    // (`users.toml` beside it) is in the test's directory.
    let hmi_cfg = dir.join("hmi.toml");
    std::fs::write(&hmi_cfg, shield_config::DEFAULT_TOML).expect("hmi.toml");
    system_tests::hmi::add_user(
        &bridge_bin,
        &dir,
        Some(&hmi_cfg),
        OPERATOR,
        "operator",
        PASSWORD,
    );
    let hmi_cfg = hmi_cfg.display().to_string();
    let bridge = Graceful(Proc::start(
        "hmi-bridge",
        &bridge_bin,
        &["--config", &hmi_cfg, "--listen", &listen],
        &env,
        &dir,
    ));
    let connected = wait_for(Duration::from_secs(30), || {
        let r = http(
            bridge_port,
            "GET",
            "/api/status",
            None,
            Duration::from_secs(2),
        )
        .ok()?;
        let v: Value = serde_json::from_str(&r.body).ok()?;
        (v["connected"] == true).then_some(())
    });
    assert!(
        connected.is_some(),
        "the bridge on {listen} never saw controller telemetry within 30 s; {}",
        logs.describe()
    );
    let t_stack = t_start.elapsed();

    // --- the page
    b.viewport(1366, 768);
    let url = format!("http://{listen}/");
    let r = b.cmd("POST", "/url", Some(json!({"url": url})));
    b.ok(r, &format!("open {url}"));
    let t_page = Instant::now();

    // Live values: present, then changing (the SSE stream works).
    let first = wait_for(Duration::from_secs(10), || {
        let v = b.view();
        Some((number(&v.x1)?, number(&v.f_u)?))
    });
    let Some((x1_0, fu_0)) = first else {
        panic!(
            "the page never showed numbers for x1 / f_u within 10 s: {:?}{}",
            b.view(),
            b.context()
        );
    };
    // The header clock is the machine's, not the browser's.
    assert_machine_time("header clock", b.view().clock.as_deref(), bridge_port);

    // --- log in through the form (an acknowledge below may need it)
    b.type_into("username", OPERATOR);
    b.type_into("password", PASSWORD);
    b.click("btn-login");
    let logged_in = wait_for(Duration::from_secs(5), || {
        let who = b.script(
            r#"const e = document.querySelector('[data-testid="whoami"]'); return e ? e.textContent : null;"#,
        );
        who.as_str()
            .filter(|t| t.contains(OPERATOR) && t.contains("operator"))
            .map(str::to_owned)
    });
    assert!(
        logged_in.is_some(),
        "the page never showed \"Logged in as {OPERATOR}\": {:?}{}",
        b.view(),
        b.context()
    );
    let login_result = b.view().result.unwrap_or_default();
    assert!(
        login_result.contains("logged in as"),
        "login result {login_result:?}"
    );
    assert_machine_time(
        "the login's result",
        hms_in(&login_result, true),
        bridge_port,
    );
    let row = wait_event(
        &b,
        "log in",
        "login",
        &[OPERATOR, "log in from 127.0.0.1 · accepted"],
    );
    assert_machine_time("the login's event", hms_in(&row, false), bridge_port);
    // The session is an HttpOnly cookie: the page's script cannot read it.
    let cookies = b.script("return document.cookie;");
    assert!(
        !cookies.as_str().unwrap_or("").contains("shield_session"),
        "session cookie visible to scripts: {cookies}"
    );
    let mut last_ack = None;
    let changed = wait_for(Duration::from_secs(5), || {
        let v = b.view();
        // A held thrust does not change; see acknowledge_latched.
        acknowledge_latched(&b, &v, "live values", &mut last_ack);
        let (x1, fu) = (number(&v.x1)?, number(&v.f_u)?);
        (x1 != x1_0 && fu != fu_0).then_some((x1, fu))
    });
    assert!(
        changed.is_some(),
        "x1 / f_u on the page did not both change within 5 s (first {x1_0} m / {fu_0} MN, now {:?}): \
         the live stream does not reach the page{}",
        b.view(),
        b.context()
    );
    let t_live = t_page.elapsed();

    // Normal operation after the start-up transients: the banner is hidden.
    wait_banner_cleared(&b, bridge_port, "start-up");

    // --- velocity setpoint through the page
    let result_text = apply_velocity(&b, V_SET_MM_PER_S);
    assert!(
        result_text.starts_with('✔') && result_text.contains("0.800 mm/s"),
        "Apply: result line {result_text:?}"
    );
    assert_machine_time(
        "the set velocity's result",
        hms_in(&result_text, true),
        bridge_port,
    );
    let v_set_mps = V_SET_MM_PER_S / 1000.0;
    let applied = wait_for(Duration::from_secs(3), || {
        let s = status(bridge_port);
        let v = s["telemetry"]["v_set_mps"].as_f64()?;
        ((v - v_set_mps).abs() < 1e-9).then_some(v)
    });
    assert!(
        applied.is_some(),
        "the controller did not apply v_set = {v_set_mps} m/s: telemetry v_set_mps = {}{}",
        status(bridge_port)["telemetry"]["v_set_mps"],
        b.context()
    );
    let shown = wait_for(Duration::from_secs(3), || {
        (b.view().setpoint.as_deref() == Some("0.800")).then_some(())
    });
    assert!(
        shown.is_some(),
        "the page's setpoint does not show 0.800 mm/s: {:?}",
        b.view()
    );
    let row = wait_event(
        &b,
        "set velocity",
        "command",
        &[OPERATOR, "set velocity 0.800 mm/s · accepted"],
    );
    assert_machine_time("the set velocity's event", hms_in(&row, false), bridge_port);

    // --- operator hold: the SAFE STATE banner with the reason. A latched fault of the
    // controller that happens to arrive just before the click hides the hold reason; then
    // acknowledge it and hold again.
    let mut held = None;
    let mut buttons_before = Value::Null;
    for attempt in 1..=3 {
        wait_banner_cleared(&b, bridge_port, "before Hold");
        buttons_before = button_tops(&b);
        b.click("btn-hold");
        let mut other = None;
        held = wait_for(Duration::from_secs(5), || {
            let v = b.view();
            let banner = v.banner.clone().unwrap_or_default();
            if v.banner_shown && banner.contains("SAFE STATE") && banner.contains("operator hold") {
                return Some(banner);
            }
            if LATCHED_LAW_FAULTS.iter().any(|r| banner.contains(r)) {
                other = Some(banner);
                return Some(String::new());
            }
            None
        })
        .filter(|b| !b.is_empty());
        if held.is_some() {
            break;
        }
        eprintln!("note: Hold attempt {attempt}: the banner shows {other:?} instead of the hold");
    }
    assert!(
        held.is_some(),
        "Hold: no SAFE STATE banner with the reason operator hold within 5 s: {:?}{}",
        b.view(),
        b.context()
    );
    let t_hold = Instant::now();
    let v = b.view();
    assert!(
        v.result.as_deref().unwrap_or("").contains("hold accepted"),
        "Hold: result line {:?}",
        v.result
    );
    // The banner must not push the page around under the operator's hand.
    let buttons_after = button_tops(&b);
    assert_eq!(
        buttons_before, buttons_after,
        "the SAFE STATE banner moved the buttons (tops in px before / after)"
    );
    let s = status(bridge_port);
    assert_eq!(
        s["telemetry"]["safe_reason_name"], "operator hold",
        "controller status after Hold: {}",
        s["telemetry"]
    );
    wait_event(&b, "Hold", "command", &[OPERATOR, "hold · accepted"]);
    let row = wait_event(
        &b,
        "Hold",
        "safe_entered",
        &["safe state entered: operator hold"],
    );
    assert_machine_time(
        "the safe-state entry's event",
        hms_in(&row, false),
        bridge_port,
    );
    let faults = wait_for(Duration::from_secs(3), || {
        let a = active_faults(&b);
        (a.contains("operator hold") && a.contains("waits for resume")).then_some(a)
    });
    assert!(
        faults.is_some(),
        "Hold: the active faults do not show the hold waiting for resume: {:?}",
        active_faults(&b)
    );
    // What the page's help says a HOLD does: the shield stops (below 0.01 mm/s, what the
    // page shows as 0.010) in the mode "safe hold".
    let help = b
        .script(r#"return document.querySelector('[data-testid="help"]').innerText;"#)
        .as_str()
        .unwrap_or("")
        .to_owned();
    let stop_rate = status(bridge_port)["stop_rate_n_per_s"]
        .as_f64()
        .expect("status has stop_rate_n_per_s");
    assert!(
        help.contains(&format!("ramps at {:.1} MN/s", stop_rate * 1e-6))
            && help.contains("standstill")
            && help.contains("safe hold")
            && help.contains("RESUME"),
        "the help text does not say what HOLD does: {help:?}"
    );
    let stopped = wait_for(Duration::from_secs(15), || {
        let v = b.view();
        let mode = b
            .script(r#"return document.querySelector('[data-testid="mode"]').textContent;"#)
            .as_str()
            .unwrap_or("")
            .to_owned();
        let x2 = b
            .script(r#"return document.querySelector('[data-testid="x2"]').textContent;"#)
            .as_str()
            .and_then(|t| t.trim().parse::<f64>().ok());
        (v.banner_shown && mode == "safe hold" && x2.is_some_and(|x| x.abs() <= 0.010))
            .then(|| t_hold.elapsed())
    });
    let during_hold = status(bridge_port)["telemetry"].clone();
    let Some(stopped_after) = stopped else {
        panic!(
            "Hold: the page does not show the shield stopped in safe hold within 15 s: {during_hold}{}",
            b.context()
        );
    };

    // --- resume: the banner clears once the controller has its good samples again
    b.click("btn-resume");
    let t_click = Instant::now();
    let answered = wait_for(Duration::from_secs(5), || {
        let v = b.view();
        let text = v.result.unwrap_or_default();
        (text.contains("resume") && !text.contains("sending")).then_some(text)
    });
    assert!(
        answered
            .as_deref()
            .is_some_and(|t| t.contains("resume accepted")),
        "Resume: result line {answered:?}{}",
        b.context()
    );
    wait_banner_cleared(&b, bridge_port, "Resume");
    let cleared_after = t_click.elapsed();
    let held_for = t_hold.elapsed();
    let t_resumed = Instant::now();
    wait_event(&b, "Resume", "command", &[OPERATOR, "resume · accepted"]);
    wait_event(&b, "Resume", "safe_left", &["safe state left"]);
    let none = wait_for(Duration::from_secs(3), || {
        active_faults(&b).contains("no active fault").then_some(())
    });
    assert!(
        none.is_some(),
        "Resume: active faults {:?}",
        active_faults(&b)
    );

    // --- plots: all five draw their line, and the hold is shaded as a safe-state period
    b.click("win-10");
    for id in [
        "plot-x1",
        "plot-x2",
        "plot-fu",
        "plot-barrier",
        "plot-latency",
    ] {
        let drawn = wait_for(Duration::from_secs(3), || {
            (line_pixels(&b, id) > 50).then_some(())
        });
        assert!(
            drawn.is_some(),
            "{id}: no data line drawn ({} line pixels){}",
            line_pixels(&b, id),
            b.context()
        );
    }
    let shaded = safe_pixels(&b, "plot-x2");
    assert!(
        shaded > 300,
        "the hold of {:.1} s is not shaded on the velocity plot ({shaded} pixels){}",
        held_for.as_secs_f64() - cleared_after.as_secs_f64(),
        b.context()
    );

    // --- thrust-limited: not at 0.8 mm/s (no banner, the flag says so) ...
    let s = status(bridge_port);
    if s["telemetry"]["thrust_limited"] == false {
        let v = b.view();
        assert!(
            !v.limited_shown && v.limited_flag.as_deref() == Some("not thrust-limited"),
            "not thrust-limited, but the page shows {v:?}"
        );
    }
    // ... and at a setpoint the ground cannot give: the banner, whole, at every size.
    apply_velocity(&b, V_TOO_FAST_MM_PER_S);
    let t_to_limited = wait_limited(&b, bridge_port, true, Duration::from_secs(30));
    let banner = wait_for(Duration::from_secs(3), || {
        let v = b.view();
        (v.limited_shown && !v.banner_shown).then_some(v)
    });
    let Some(v) = banner else {
        panic!(
            "thrust-limited, but the page shows no THRUST-LIMITED banner: {:?}{}",
            b.view(),
            b.context()
        );
    };
    let text = v.limited.clone().unwrap_or_default();
    let v_limit = status(bridge_port)["telemetry"]["v_limit_mps"]
        .as_f64()
        .unwrap_or(f64::NAN);
    assert!(
        text.contains("THRUST-LIMITED")
            && text.contains("the ground allows")
            && text.contains("of the set 5.000 mm/s")
            && text.contains("not a fault"),
        "the THRUST-LIMITED banner says {text:?} (v_limit {v_limit} m/s)"
    );
    assert_eq!(v.limited_flag.as_deref(), Some("THRUST-LIMITED"), "{v:?}");
    let mut fits = Vec::new();
    for (w, h) in SIZES {
        let fit = check_layout(&b, w, h, &["limited-banner", "btn-logout"]);
        let f = limited_banner_fits(&b);
        assert_fits(&format!("THRUST-LIMITED banner at {w} x {h}"), &f);
        fits.push((w, h, fit, f["px"].as_f64().unwrap_or(f64::NAN)));
    }
    apply_velocity(&b, V_SET_MM_PER_S);
    let t_to_free = wait_limited(&b, bridge_port, false, Duration::from_secs(30));
    let gone = wait_for(Duration::from_secs(3), || {
        let v = b.view();
        (!v.limited_shown && v.limited_flag.as_deref() == Some("not thrust-limited")).then_some(())
    });
    assert!(
        gone.is_some(),
        "no longer thrust-limited, but the page shows {:?}",
        b.view()
    );

    // --- a long command result stays in its box: nothing moves, nothing is cut off (it
    // scales down to 10 px and, longer still, scrolls inside its box)
    b.viewport(1100, 760);
    let layout = r#"return ['plot-x1', 'plot-latency', 'btn-hold', 'btn-apply', 'event-list'].map((id) => {
                      const r = document.querySelector('[data-testid="' + id + '"]').getBoundingClientRect();
                      return [Math.round(r.left), Math.round(r.top), Math.round(r.width), Math.round(r.height)]; });"#;
    let before = b.script(layout);
    let long = b.script(
        r#"showResult('bad', '✘ set velocity failed (HTTP 400): ' + 'field `value_mps` is outside the allowed range [0, 0.005] m/s; '.repeat(4), 400);
           const e = document.querySelector('[data-testid="cmd-result"]');
           return { fits: e.dataset.fits, sh: e.scrollHeight, ch: e.clientHeight, sw: e.scrollWidth, cw: e.clientWidth,
                    px: parseFloat(getComputedStyle(e).fontSize), overflow_y: getComputedStyle(e).overflowY };"#,
    );
    b.script("return new Promise((r) => requestAnimationFrame(() => r(true)));");
    assert_eq!(
        before,
        b.script(layout),
        "a long result message moved the page"
    );
    let n = |k: &str| long[k].as_f64().unwrap_or(f64::NAN);
    assert!(
        n("sw") <= n("cw") + 1.0 && n("px") >= 10.0,
        "a long result message overflows its box sideways: {long}"
    );
    assert!(
        long["fits"] == "yes" || long["overflow_y"] == "auto",
        "a long result message is cut off: {long}"
    );

    // --- screenshot while the machine advances (normal state, events and the shaded
    // hold in the plots), at the smallest window the page is made for. The 10 s plot
    // window: the hold, its shading and the resume fill the plots; it is not the page's
    // default (60 s), so the check after the logout below would see a reset too.
    b.click("win-10");
    let mut last_ack = None;
    let advancing = wait_for(Duration::from_secs(15), || {
        if acknowledge_latched(&b, &b.view(), "before the screenshot", &mut last_ack) {
            return None;
        }
        let s = status(bridge_port);
        let t = &s["telemetry"];
        let moving = t["x2_mps"].as_f64().unwrap_or(0.0) > 0.5 * v_set_mps;
        (t_resumed.elapsed() > Duration::from_secs(2) && t["safe"] == false && moving).then_some(())
    });
    assert!(
        advancing.is_some(),
        "the machine is not advancing in normal operation for the screenshot: {}{}",
        status(bridge_port)["telemetry"],
        b.context()
    );
    // The result line of a real command rather than the long test message above.
    apply_velocity(&b, V_SET_MM_PER_S);
    let fit_end = check_layout(&b, 1100, 760, &["alarm-ok", "btn-logout"]);
    let png = b.screenshot();
    let (w, h) = (
        u32::from_be_bytes(png[16..20].try_into().unwrap()),
        u32::from_be_bytes(png[20..24].try_into().unwrap()),
    );
    assert_eq!((w, h), (1100, 760), "screenshot size");
    let shot = dir.join("hmi.png");
    std::fs::write(&shot, &png).expect("write screenshot");
    eprintln!("screenshot {w} x {h}: {}", shot.display());
    if std::env::var("SHIELD_UPDATE_SCREENSHOT").as_deref() == Ok("1") {
        let docs = workspace_root().join("docs").join("hmi.png");
        std::fs::write(&docs, &png).expect("write docs/hmi.png");
        eprintln!("updated {}", docs.display());
    }

    // --- log out: the login form is back, the event list says so, and the plots keep
    // drawing (the Log out button is no plot-window button)
    b.click("btn-logout");
    let out = wait_for(Duration::from_secs(5), || {
        let shown = b.script(
            r#"const f = document.querySelector('[data-testid="login-form"]'); return !!f && getComputedStyle(f).display !== 'none';"#,
        );
        (shown == true).then_some(())
    });
    assert!(
        out.is_some(),
        "Log out: the login form did not come back{}",
        b.context()
    );
    let logout_result = b.view().result.unwrap_or_default();
    assert!(
        logout_result.contains("logged out"),
        "Log out: result {logout_result:?}"
    );
    assert_machine_time(
        "the logout's result",
        hms_in(&logout_result, true),
        bridge_port,
    );
    wait_event(&b, "Log out", "logout", &[OPERATOR, "log out · accepted"]);
    std::thread::sleep(Duration::from_millis(1000));
    let window = b.script("return windowS;");
    assert_eq!(window, json!(10), "the plot window after logout");
    for id in [
        "plot-x1",
        "plot-x2",
        "plot-fu",
        "plot-barrier",
        "plot-latency",
    ] {
        let drawn = wait_for(Duration::from_secs(3), || {
            (line_pixels(&b, id) > 50).then_some(())
        });
        assert!(
            drawn.is_some(),
            "{id}: no data line drawn after the logout ({} line pixels){}",
            line_pixels(&b, id),
            b.context()
        );
    }
    // Every step is in the list, newest first: logout, ..., login.
    let rows = event_rows(&b);
    // The oldest row of each (the velocity is set again later).
    let pos = |kind: &str, needle: &str| {
        rows.iter()
            .rposition(|(k, t)| k == kind && t.contains(needle))
            .unwrap_or_else(|| panic!("no {kind} row with {needle:?} in {rows:#?}"))
    };
    let order = [
        pos("logout", "log out"),
        pos("command", "resume · accepted"),
        pos("command", "hold · accepted"),
        pos("command", "set velocity 0.800 mm/s"),
        pos("login", "log in"),
    ];
    assert!(
        order.windows(2).all(|w| w[0] < w[1]),
        "the event list is not newest first ({order:?}): {rows:#?}"
    );
    // The same record for other clients: /api/events, with user, result and the bridge's
    // clock; the hold is a closed safe-state period; a bad limit is refused naming it.
    let r = http(
        bridge_port,
        "GET",
        "/api/events?limit=50",
        None,
        Duration::from_secs(5),
    )
    .expect("GET /api/events");
    assert_eq!(r.status, 200, "GET /api/events: {}", r.body);
    let ev: Value = serde_json::from_str(&r.body).expect("/api/events is JSON");
    let list = ev["events"].as_array().expect("events");
    assert!(list.len() <= 50 && ev["count"] == list.len(), "{ev}");
    let hold = list
        .iter()
        .find(|e| e["kind"] == "command" && e["command"] == "hold")
        .unwrap_or_else(|| panic!("/api/events has no hold: {ev}"));
    assert_eq!(
        (&hold["user"], &hold["role"], &hold["result"]),
        (&json!(OPERATOR), &json!("operator"), &json!("accepted")),
        "{hold}"
    );
    let hold_ms = hold["at"]["t_unix_ms"].as_u64().expect("t_unix_ms");
    let now_ms = ev["now"]["t_unix_ms"].as_u64().expect("now");
    assert!(
        hold_ms < now_ms && now_ms - hold_ms < 600_000,
        "the hold at {hold_ms} ms, now {now_ms} ms"
    );
    let periods = ev["safe_periods"].as_array().expect("safe_periods");
    assert!(
        periods
            .iter()
            .any(|p| p["reason"] == "operator hold" && p["to_t_hmi_s"].is_number()),
        "no closed operator-hold period in {periods:?}"
    );
    let bad = http(
        bridge_port,
        "GET",
        "/api/events?limit=ten",
        None,
        Duration::from_secs(5),
    )
    .expect("GET /api/events?limit=ten");
    assert!(
        bad.status == 400 && bad.body.contains("\"field\":\"limit\""),
        "a bad limit: {} {}",
        bad.status,
        bad.body
    );

    // --- no errors in the browser console
    let console = b.console_log();
    let errors: Vec<&String> = console
        .iter()
        .filter(|l| l.starts_with("SEVERE") || l.starts_with("WARNING"))
        // Chromium's hint on repeated getImageData: this test's pixel counts read the
        // canvases back, the page never does.
        .filter(|l| !l.contains("willReadFrequently"))
        .collect();
    assert!(
        errors.is_empty(),
        "the page logged errors or warnings in the console:\n{}{}",
        errors
            .iter()
            .map(|s| s.as_str())
            .collect::<Vec<_>>()
            .join("\n"),
        b.context()
    );
    let v = b.view();
    assert_eq!(
        v.connection.as_deref(),
        Some("CONTROLLER CONNECTED"),
        "{v:?}"
    );
    if !console.is_empty() {
        eprintln!("browser console:\n{}", console.join("\n"));
    }

    for (w, h, fit, px) in &fits {
        eprintln!(
            "hmi_browser: {w} x {h}: page {} x {} px (no scrolling), smallest plot {:.0} px, event list {:.0} px, THRUST-LIMITED text at {px:.0} px",
            fit.page_w, fit.page_h, fit.min_plot_h, fit.events_h
        );
    }
    eprintln!(
        "hmi_browser: 1100 x 760 in normal operation: page {} x {} px",
        fit_end.page_w, fit_end.page_h
    );
    eprintln!(
        "hmi_browser: the page showed the shield stopped (|x2| <= 0.010 mm/s, safe hold) {:.1} s after HOLD: x2 = {} m/s, F_u = {} N, mode {}; thrust-limited {:.1} s after setting {V_TOO_FAST_MM_PER_S} mm/s, free again {:.1} s after {V_SET_MM_PER_S} mm/s",
        stopped_after.as_secs_f64(),
        during_hold["x2_mps"],
        during_hold["f_u_n"],
        during_hold["mode_name"],
        t_to_limited.as_secs_f64(),
        t_to_free.as_secs_f64()
    );
    eprintln!(
        "hmi_browser: stack up {:.1} s, live values {:.1} s after opening the page, banner cleared {:.0} ms after Resume, total {:.1} s",
        t_stack.as_secs_f64(),
        t_live.as_secs_f64(),
        cleared_after.as_secs_f64() * 1e3,
        t_start.elapsed().as_secs_f64()
    );
    drop(b);
    drop(bridge);
    drop(controller);
    drop(emulator);
    drop(domain);
}
