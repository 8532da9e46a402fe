//! hmi-bridge's MQTT publisher (Sparkplug B, store and forward) against a real mosquitto
//! started here on a free port, the fake controller of `system_tests::fake`, and an
//! independent subscriber (`tests/python/sparkplug_sub.py`: Eclipse Paho and the official
//! sparkplug_b.proto with Google's protobuf runtime).
//!
//! Needs `mosquitto`, `mosquitto_passwd` and a Python with tests/python/requirements.txt
//! (`SHIELD_PYTHON`; `.ci/run` installs all of them).

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde_json::Value;
use shield_protocol::IsolatedDomain;
use system_tests::fake::{FakeController, free_port, monotonic_ns};
use system_tests::hmi::http_get;
use system_tests::{Proc, hmi_bin, scratch, wait_for, workspace_root};

fn python() -> String {
    std::env::var("SHIELD_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

fn mosquitto_bin() -> PathBuf {
    ["/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
        .unwrap_or_else(|| PathBuf::from("mosquitto"))
}

/// A sample value of `/metrics` (None: absent or not answering).
fn metric(port: u16, name: &str) -> Option<f64> {
    let (_, body) = http_get(port, "/metrics")?;
    body.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
}

// ---------------------------------------------------------------- broker

struct Broker {
    proc: Option<Proc>,
    port: u16,
    dir: PathBuf,
    conf: PathBuf,
}

impl Broker {
    /// mosquitto on a free port with persistence (and `extra` config lines).
    fn start(dir: &Path, extra: &str) -> Broker {
        let port = free_port();
        std::fs::create_dir_all(dir).expect("broker dir");
        let conf = dir.join("mosquitto.conf");
        std::fs::write(
            &conf,
            format!(
                "listener {port} 127.0.0.1\npersistence true\npersistence_location {}/\nautosave_interval 1\nmax_queued_messages 100000\nlog_dest stderr\nlog_type all\n{extra}",
                dir.display()
            ),
        )
        .expect("mosquitto.conf");
        let mut b = Broker {
            proc: None,
            port,
            dir: dir.to_path_buf(),
            conf,
        };
        b.restart();
        b
    }

    fn restart(&mut self) {
        let n = std::fs::read_dir(&self.dir).map_or(0, |d| d.count());
        let proc = Proc::start(
            &format!("mosquitto-{n}"),
            &mosquitto_bin(),
            &["-c", self.conf.to_str().expect("path")],
            &[],
            &self.dir,
        );
        self.proc = Some(proc);
        let port = self.port;
        wait_for(Duration::from_secs(10), || {
            TcpStream::connect(("127.0.0.1", port)).ok()
        })
        .expect("mosquitto listens");
    }

    /// SIGTERM (mosquitto saves its persistence file) and wait.
    fn stop(&mut self) {
        if let Some(mut p) = self.proc.take() {
            p.signal(libc::SIGTERM);
            assert!(
                p.wait_timeout(Duration::from_secs(10)).is_some(),
                "mosquitto stops"
            );
        }
    }

    fn url(&self) -> String {
        format!("127.0.0.1:{}", self.port)
    }
}

// ---------------------------------------------------------------- subscriber

struct Subscriber {
    _proc: Proc,
    out: PathBuf,
}

impl Subscriber {
    fn start(dir: &Path, broker: &Broker, client_id: &str, auth: Option<(&str, &str)>) -> Self {
        let script = workspace_root().join("tests/python/sparkplug_sub.py");
        let port = broker.port.to_string();
        let mut args = vec![
            script.to_str().expect("path"),
            "127.0.0.1",
            port.as_str(),
            client_id,
            "spBv1.0/#",
        ];
        if let Some((u, p)) = auth {
            args.push(u);
            args.push(p);
        }
        let name = format!("sub-{client_id}");
        let proc = Proc::start(&name, Path::new(&python()), &args, &[], dir);
        let s = Subscriber {
            _proc: proc,
            out: dir.join(format!("{name}.stdout")),
        };
        wait_for(Duration::from_secs(20), || {
            s.lines()
                .iter()
                .any(|l| l.get("subscribed").is_some())
                .then_some(())
        })
        .unwrap_or_else(|| {
            panic!(
                "subscriber did not subscribe: {}",
                std::fs::read_to_string(dir.join(format!("{name}.stderr"))).unwrap_or_default()
            )
        });
        s
    }

    fn lines(&self) -> Vec<Value> {
        std::fs::read_to_string(&self.out)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    /// The messages (not the connection lines), in order of receipt.
    fn messages(&self) -> Vec<Value> {
        self.lines()
            .into_iter()
            .filter(|l| l.get("topic").is_some())
            .collect()
    }
}

fn kind(m: &Value) -> &str {
    m["topic"]
        .as_str()
        .unwrap_or("")
        .split('/')
        .nth(2)
        .unwrap_or("")
}

fn node(m: &Value) -> &str {
    m["topic"]
        .as_str()
        .unwrap_or("")
        .split('/')
        .nth(3)
        .unwrap_or("")
}

fn mval<'a>(m: &'a Value, name: &str) -> &'a Value {
    &m["metrics"][name]["v"]
}

fn message_seq(m: &Value) -> u64 {
    mval(m, "Fleet/message_seq").as_u64().expect("message_seq")
}

fn historical(m: &Value) -> bool {
    m["metrics"]["Fleet/message_seq"]["h"] == true
}

fn data(msgs: &[Value], edge: &str) -> Vec<Value> {
    msgs.iter()
        .filter(|m| kind(m) == "NDATA" && node(m) == edge)
        .cloned()
        .collect()
}

// ---------------------------------------------------------------- bridge

struct Bridge {
    proc: Proc,
    port: u16,
    dir: PathBuf,
}

impl Bridge {
    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("hmi-bridge.stderr")).unwrap_or_default()
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if let Ok(None) = self.proc.child.try_wait() {
            self.proc.signal(libc::SIGTERM);
            let _ = self.proc.wait_timeout(Duration::from_secs(5));
        }
    }
}

/// The bridge with `[mqtt]` enabled (`mqtt` lines replace the shipped defaults).
fn start_bridge(dir: &Path, tag: &str, machine: &str, mqtt: &[(&str, &str)]) -> Bridge {
    let cfg = dir.join("hmi.toml");
    let mut text = shield_config::DEFAULT_TOML
        .replacen("id = \"shield-1\"", &format!("id = \"{machine}\""), 1)
        .replacen("enabled = false\nbroker", "enabled = true\nbroker", 1);
    for (from, to) in mqtt {
        assert!(text.contains(from), "{from}");
        text = text.replacen(from, to, 1);
    }
    std::fs::write(&cfg, text).expect("config");
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let proc = Proc::start(
        "hmi-bridge",
        &hmi_bin(),
        &["--config", cfg.to_str().expect("path"), "--listen", &listen],
        &[
            ("SHIELD_IPC_PREFIX", tag),
            ("RUST_LOG", "info,hmi_bridge::mqtt=debug"),
        ],
        dir,
    );
    let b = Bridge {
        proc,
        port,
        dir: dir.to_path_buf(),
    };
    wait_for(Duration::from_secs(20), || {
        http_get(port, "/healthz").filter(|r| r.0 == 200)
    })
    .unwrap_or_else(|| panic!("hmi-bridge did not come up: {}", b.log()));
    b
}

fn broker_line(b: &Broker) -> String {
    format!("broker = \"{}\"", b.url())
}

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The message_seqs of `d` are one contiguous run, each once, in order of receipt.
fn assert_contiguous(d: &[Value]) {
    let seqs: Vec<u64> = d.iter().map(message_seq).collect();
    for w in seqs.windows(2) {
        assert_eq!(w[1], w[0] + 1, "message_seq gap or duplicate in {seqs:?}");
    }
}

/// Sparkplug `seq`: 0 in each NBIRTH, then +1 (mod 256) per message of that node.
fn assert_sparkplug_seq(msgs: &[Value], edge: &str) {
    let mut expect = None;
    for m in msgs.iter().filter(|m| node(m) == edge) {
        match kind(m) {
            "NBIRTH" => {
                assert_eq!(m["seq"], 0, "NBIRTH seq");
                expect = Some(1u64);
            }
            "NDATA" => {
                let s = m["seq"].as_u64().expect("seq");
                if let Some(e) = expect {
                    assert_eq!(s, e % 256, "Sparkplug seq");
                }
                expect = Some(s + 1);
            }
            _ => {}
        }
    }
}

// ---------------------------------------------------------------- tests

/// The broker away for 30 s: every message_seq arrives exactly once and in order, the
/// replayed ones historical, a new NBIRTH with a new bdSeq; events arrive well within the
/// summary period; units and datatypes in the birth.
#[test]
#[ignore = "needs mosquitto and python3 with tests/python/requirements.txt (paho-mqtt, pysparkplug); .ci/run installs them and sets SHIELD_PYTHON"]
fn broker_outage_store_and_forward() {
    let dir = scratch("mqtt_outage");
    let domain = IsolatedDomain::new("mq-out").expect("domain");
    let mut broker = Broker::start(&dir.join("broker"), "allow_anonymous true\n");
    let sub = Subscriber::start(&dir, &broker, "observer-outage", None);
    let ctl = FakeController::start(domain.config().clone(), 2.5, false);
    let bl = broker_line(&broker);
    let bridge = start_bridge(
        &dir,
        domain.tag(),
        "tbm-out",
        &[
            ("broker = \"\"", bl.as_str()),
            ("summary_rate_hz = 1.0", "summary_rate_hz = 2.0"),
            ("fsync_interval_ms = 1000", "fsync_interval_ms = 100"),
        ],
    );
    let port = bridge.port;
    wait_for(Duration::from_secs(15), || {
        (data(&sub.messages(), "tbm-out").len() >= 3).then_some(())
    })
    .expect("summaries arrive");
    let msgs = sub.messages();
    let birth = msgs
        .iter()
        .find(|m| kind(m) == "NBIRTH")
        .expect("NBIRTH")
        .clone();
    assert_eq!(birth["topic"], "spBv1.0/shield/NBIRTH/tbm-out");
    assert_eq!(birth["metrics"]["Thrust/actual"]["u"], "N");
    assert_eq!(birth["metrics"]["Thrust/actual"]["t"], 10, "Double");
    assert_eq!(birth["metrics"]["Motion/velocity"]["u"], "m/s");
    assert_eq!(birth["metrics"]["Cycle/wake_latency_p99"]["u"], "s");
    assert_eq!(birth["metrics"]["Fleet/message_seq"]["t"], 8, "UInt64");
    let bd1 = mval(&birth, "bdSeq").as_u64().expect("bdSeq");

    // An event: leaving the safe state, within well under the 500 ms summary period.
    let t0 = now_s();
    ctl.safe.store(false, Ordering::Relaxed);
    let ev = wait_for(Duration::from_secs(5), || {
        data(&sub.messages(), "tbm-out").into_iter().find(|m| {
            mval(m, "Fleet/event")
                .as_str()
                .is_some_and(|e| e.contains("safe_state_exit"))
        })
    })
    .expect("event message");
    let latency = ev["rx_wall"].as_f64().expect("rx") - t0;
    eprintln!("event latency {:.1} ms", latency * 1e3);
    assert!(latency < 0.2, "event after {latency} s");
    assert_eq!(mval(&ev, "Safety/safe"), false);

    // The broker goes away for 30 s; an event meanwhile.
    broker.stop();
    let down = now_s();
    wait_for(Duration::from_secs(10), || {
        (metric(port, "shield_mqtt_connected") == Some(0.0)).then_some(())
    })
    .expect("publisher sees the broker gone");
    std::thread::sleep(Duration::from_secs(5));
    ctl.safe.store(true, Ordering::Relaxed);
    std::thread::sleep(Duration::from_secs(25));
    let queued = metric(port, "shield_mqtt_queued_messages").expect("queued");
    assert!(queued >= 50.0, "{queued} messages spooled in 30 s at 2 Hz");
    // The web side kept answering throughout.
    assert_eq!(http_get(port, "/api/status").map(|r| r.0), Some(200));
    broker.restart();
    let up = now_s();

    // Everything arrives: a second birth, then the spool, then live data.
    let done = wait_for(Duration::from_secs(30), || {
        let msgs = sub.messages();
        let births: Vec<&Value> = msgs.iter().filter(|m| kind(m) == "NBIRTH").collect();
        let b2 = births.get(1)?;
        let last_at_birth = message_seq(b2);
        let d = data(&msgs, "tbm-out");
        (d.iter().any(|m| message_seq(m) > last_at_birth + 2))
            .then(|| (msgs.clone(), (*b2).clone()))
    });
    let (msgs, birth2) =
        done.unwrap_or_else(|| panic!("no replay after restart: {}", bridge.log()));
    let d = data(&msgs, "tbm-out");
    assert_contiguous(&d);
    assert_eq!(message_seq(&d[0]), 1);
    let bd2 = mval(&birth2, "bdSeq").as_u64().expect("bdSeq");
    assert_ne!(bd1, bd2, "new bdSeq on reconnect");
    let last_at_birth = message_seq(&birth2);
    // Generated while the broker was down: historical; after the birth: live.
    let mut replayed = 0;
    for m in &d {
        let ts = m["ts"].as_f64().expect("ts") / 1e3;
        if ts > down + 1.0 && ts < up - 0.5 {
            assert!(
                historical(m),
                "message {} of the outage not historical",
                message_seq(m)
            );
            replayed += 1;
        }
        if message_seq(m) > last_at_birth {
            assert!(!historical(m), "live message {} historical", message_seq(m));
        }
    }
    assert!(replayed >= 50, "{replayed} replayed");
    // The event during the outage is among them, historical.
    assert!(d.iter().any(|m| {
        historical(m)
            && mval(m, "Fleet/event")
                .as_str()
                .is_some_and(|e| e.contains("safe_state_entry"))
    }));
    assert_sparkplug_seq(&msgs, "tbm-out");
    // mosquitto, stopping, publishes the will of every client still connected: the NDEATH
    // of the first session (its bdSeq) reaches the persistent subscriber before the new
    // birth. Our clean session leaves no second will to deliver on the broker's return.
    let deaths: Vec<usize> = (0..msgs.len())
        .filter(|&i| kind(&msgs[i]) == "NDEATH")
        .collect();
    assert_eq!(deaths.len(), 1, "one NDEATH");
    assert_eq!(mval(&msgs[deaths[0]], "bdSeq").as_u64(), Some(bd1));
    let birth2_at = (0..msgs.len())
        .filter(|&i| kind(&msgs[i]) == "NBIRTH")
        .nth(1)
        .expect("second birth");
    assert!(deaths[0] < birth2_at, "NDEATH before the new NBIRTH");
    eprintln!(
        "outage: {} data messages, {replayed} replayed, bdSeq {bd1} -> {bd2}",
        d.len()
    );
    assert_eq!(metric(port, "shield_mqtt_dropped_total"), Some(0.0));
}

/// kill -9 of the bridge and a restart on the same spool: no message_seq missing, order
/// kept; the unacknowledged tail (at most one sync interval) may come twice. NDEATH by will.
#[test]
#[ignore = "needs mosquitto and python3 with tests/python/requirements.txt (paho-mqtt, pysparkplug); .ci/run installs them and sets SHIELD_PYTHON"]
fn bridge_kill_9_resumes_from_the_spool() {
    let dir = scratch("mqtt_kill");
    let domain = IsolatedDomain::new("mq-kill").expect("domain");
    let broker = Broker::start(&dir.join("broker"), "allow_anonymous true\n");
    let sub = Subscriber::start(&dir, &broker, "observer-kill", None);
    let _ctl = FakeController::start(domain.config().clone(), 1.0, false);
    let bl = broker_line(&broker);
    let lines = [
        ("broker = \"\"", bl.as_str()),
        ("summary_rate_hz = 1.0", "summary_rate_hz = 20.0"),
        ("fsync_interval_ms = 1000", "fsync_interval_ms = 200"),
    ];
    let mut bridge = start_bridge(&dir, domain.tag(), "tbm-kill", &lines);
    wait_for(Duration::from_secs(15), || {
        (data(&sub.messages(), "tbm-kill").len() >= 40).then_some(())
    })
    .expect("data");
    bridge.proc.signal(libc::SIGKILL);
    let _ = bridge.proc.wait_timeout(Duration::from_secs(5));
    wait_for(Duration::from_secs(10), || {
        sub.messages()
            .iter()
            .any(|m| kind(m) == "NDEATH")
            .then_some(())
    })
    .expect("NDEATH (last will) after kill -9");
    let before = data(&sub.messages(), "tbm-kill").len();
    let bridge2 = start_bridge(&dir, domain.tag(), "tbm-kill", &lines);
    wait_for(Duration::from_secs(15), || {
        (data(&sub.messages(), "tbm-kill").len() >= before + 20).then_some(())
    })
    .expect("data after restart");
    let msgs = sub.messages();
    let d = data(&msgs, "tbm-kill");
    let seqs: Vec<u64> = d.iter().map(message_seq).collect();
    // In order, nothing missing; duplicates only as a repeat of the tail.
    let mut max = 0;
    let mut dups = 0;
    for &s in &seqs {
        if s <= max {
            dups += 1;
        } else {
            assert_eq!(s, max + 1, "gap in {seqs:?}");
            max = s;
        }
    }
    // 200 ms of sync at 20 Hz: at most 4 acknowledged-but-not-recorded, plus the window.
    assert!(dups <= 8, "{dups} duplicates");
    let deaths: Vec<&Value> = msgs.iter().filter(|m| kind(m) == "NDEATH").collect();
    let births: Vec<&Value> = msgs.iter().filter(|m| kind(m) == "NBIRTH").collect();
    assert_eq!(births.len(), 2);
    assert_eq!(
        mval(deaths[0], "bdSeq"),
        mval(births[0], "bdSeq"),
        "will of that session"
    );
    assert_ne!(mval(births[1], "bdSeq"), mval(births[0], "bdSeq"));
    eprintln!(
        "kill -9: {} messages, {dups} duplicate(s), 0 missing",
        seqs.len()
    );
    drop(bridge2);
}

/// The broker away while more than spool_max_messages are produced: the oldest are
/// dropped, counted on /metrics and logged; what arrives afterwards is contiguous.
#[test]
#[ignore = "needs mosquitto and python3 with tests/python/requirements.txt (paho-mqtt, pysparkplug); .ci/run installs them and sets SHIELD_PYTHON"]
fn spool_bound_drops_oldest_and_counts() {
    let dir = scratch("mqtt_bound");
    let domain = IsolatedDomain::new("mq-bound").expect("domain");
    let mut broker = Broker::start(&dir.join("broker"), "allow_anonymous true\n");
    let sub = Subscriber::start(&dir, &broker, "observer-bound", None);
    let _ctl = FakeController::start(domain.config().clone(), 1.0, false);
    let bl = broker_line(&broker);
    let bridge = start_bridge(
        &dir,
        domain.tag(),
        "tbm-bound",
        &[
            ("broker = \"\"", bl.as_str()),
            ("summary_rate_hz = 1.0", "summary_rate_hz = 50.0"),
            ("spool_max_messages = 20000", "spool_max_messages = 50"),
        ],
    );
    let port = bridge.port;
    wait_for(Duration::from_secs(15), || {
        (!data(&sub.messages(), "tbm-bound").is_empty()).then_some(())
    })
    .expect("data");
    broker.stop();
    // 50 Hz for ~3 s: ~150 messages into a spool of 50.
    let dropped = wait_for(Duration::from_secs(20), || {
        metric(port, "shield_mqtt_dropped_total").filter(|&d| d >= 60.0)
    })
    .expect("drops counted");
    assert_eq!(metric(port, "shield_mqtt_queued_messages"), Some(50.0));
    broker.restart();
    wait_for(Duration::from_secs(20), || {
        (metric(port, "shield_mqtt_connected") == Some(1.0)
            && metric(port, "shield_mqtt_queued_messages").is_some_and(|q| q < 10.0))
        .then_some(())
    })
    .expect("reconnected and drained");
    let total_dropped = metric(port, "shield_mqtt_dropped_total").expect("dropped");
    assert!(total_dropped >= dropped);
    wait_for(Duration::from_secs(5), || {
        bridge
            .log()
            .contains("dropped while the broker was away")
            .then_some(())
    })
    .expect("drops logged");
    assert!(bridge.log().contains("spool full"));
    let d = data(&sub.messages(), "tbm-bound");
    let seqs: Vec<u64> = d.iter().map(message_seq).collect();
    // One gap (the dropped oldest), exactly the count dropped; contiguous on each side.
    let gaps: Vec<(u64, u64)> = seqs
        .windows(2)
        .filter(|w| w[1] != w[0] + 1)
        .map(|w| (w[0], w[1]))
        .collect();
    assert_eq!(gaps.len(), 1, "{gaps:?}");
    // Dropped = never acknowledged; one in flight when the broker stopped may have reached
    // the subscriber without its PUBACK reaching us, so it is counted yet not missing.
    let missing = (gaps[0].1 - gaps[0].0 - 1) as f64;
    assert!(
        missing <= total_dropped && missing + 2.0 >= total_dropped,
        "{gaps:?}: {missing} missing, {total_dropped} dropped"
    );
    assert!(gaps[0].1 > gaps[0].0);
    eprintln!("bound 50: {total_dropped} dropped, gap {:?}", gaps[0]);
}

/// A broker that refuses us (wrong password): the web HMI and /metrics keep answering, the
/// refusal is logged once and visible in metrics; the right password works.
#[test]
#[ignore = "needs mosquitto and python3 with tests/python/requirements.txt (paho-mqtt, pysparkplug); .ci/run installs them and sets SHIELD_PYTHON"]
fn refused_broker_does_not_disturb_the_bridge() {
    let dir = scratch("mqtt_auth");
    let domain = IsolatedDomain::new("mq-auth").expect("domain");
    let bdir = dir.join("broker");
    std::fs::create_dir_all(&bdir).expect("dir");
    let pwfile = bdir.join("passwd");
    let st = Command::new("mosquitto_passwd")
        .args([
            "-c",
            "-b",
            pwfile.to_str().expect("path"),
            "tbm",
            "right-secret-42",
        ])
        .status()
        .expect("mosquitto_passwd");
    assert!(st.success());
    let broker = Broker::start(
        &bdir,
        &format!(
            "allow_anonymous false\npassword_file {}\n",
            pwfile.display()
        ),
    );
    let _ctl = FakeController::start(domain.config().clone(), 1.0, false);
    std::fs::write(dir.join("mqtt-password"), "wrong-secret\n").expect("pw");
    let bl = broker_line(&broker);
    let lines = [
        ("broker = \"\"", bl.as_str()),
        ("username = \"\"", "username = \"tbm\""),
        ("password_file = \"\"", "password_file = \"mqtt-password\""),
    ];
    let bridge = start_bridge(&dir, domain.tag(), "tbm-auth", &lines);
    let port = bridge.port;
    wait_for(Duration::from_secs(15), || {
        (metric(port, "shield_mqtt_connection{state=\"refused\"}") == Some(1.0)).then_some(())
    })
    .expect("refusal visible in metrics");
    wait_for(Duration::from_secs(10), || {
        (metric(port, "shield_mqtt_connect_failures_total").unwrap_or(0.0) >= 3.0).then_some(())
    })
    .expect("retries");
    // The rest keeps serving, promptly.
    for _ in 0..20 {
        let t = Instant::now();
        assert_eq!(http_get(port, "/api/status").map(|r| r.0), Some(200));
        assert!(metric(port, "shield_controller_connected") == Some(1.0));
        assert!(t.elapsed() < Duration::from_millis(500));
    }
    let log = bridge.log();
    let refusals = log.matches("broker refused the connection").count();
    assert_eq!(refusals, 1, "logged once per state change: {log}");
    drop(bridge);

    // The right password.
    std::fs::write(dir.join("mqtt-password"), "right-secret-42\n").expect("pw");
    let sub = Subscriber::start(
        &dir,
        &broker,
        "observer-auth",
        Some(("tbm", "right-secret-42")),
    );
    let bridge = start_bridge(&dir, domain.tag(), "tbm-auth", &lines);
    wait_for(Duration::from_secs(15), || {
        (metric(bridge.port, "shield_mqtt_connected") == Some(1.0)).then_some(())
    })
    .expect("connected with the right password");
    wait_for(Duration::from_secs(10), || {
        (!data(&sub.messages(), "tbm-auth").is_empty()).then_some(())
    })
    .expect("data with the right password");
}

// ---------------------------------------------------------------- TLS

/// `openssl` with `args` in `dir`; a missing `openssl` fails saying how to install it.
fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "openssl: {e}; install it (Debian/Ubuntu: apt-get install openssl; .ci/run installs it)"
            )
        });
    assert!(
        out.status.success(),
        "openssl {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Extensions of the test PKI: a CA, a server for localhost / 127.0.0.1, a client.
const PKI_CNF: &str = "\
[req]
distinguished_name = dn
prompt = no
[dn]
CN = unused
[v3_ca]
basicConstraints = critical, CA:TRUE
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
[v3_server]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature, keyEncipherment
extendedKeyUsage = serverAuth
subjectAltName = DNS:localhost, IP:127.0.0.1
authorityKeyIdentifier = keyid
[v3_client]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = clientAuth
authorityKeyIdentifier = keyid
";

/// `<name>.key` and a self-signed CA certificate `<name>.crt` in `dir`.
fn make_ca(dir: &Path, name: &str) {
    let (key, crt) = (format!("{name}.key"), format!("{name}.crt"));
    openssl(dir, &["genrsa", "-out", &key, "2048"]);
    let subj = format!("/CN=shield test {name}");
    openssl(
        dir,
        &[
            "req",
            "-new",
            "-x509",
            "-config",
            "pki.cnf",
            "-extensions",
            "v3_ca",
            "-key",
            &key,
            "-subj",
            &subj,
            "-days",
            "2",
            "-out",
            &crt,
        ],
    );
}

/// `<name>.key` (`ec`: P-256 by `openssl ecparam`, SEC1 with its EC PARAMETERS block;
/// else RSA by `openssl genrsa`) and `<name>.crt` for `cn` with the extensions `ext`,
/// signed by the CA `ca`.
fn make_cert(dir: &Path, ca: &str, name: &str, cn: &str, ext: &str, ec: bool) {
    let (key, csr, crt) = (
        format!("{name}.key"),
        format!("{name}.csr"),
        format!("{name}.crt"),
    );
    if ec {
        openssl(
            dir,
            &["ecparam", "-name", "prime256v1", "-genkey", "-out", &key],
        );
    } else {
        openssl(dir, &["genrsa", "-out", &key, "2048"]);
    }
    let subj = format!("/CN={cn}");
    openssl(
        dir,
        &[
            "req", "-new", "-config", "pki.cnf", "-key", &key, "-subj", &subj, "-out", &csr,
        ],
    );
    let (ca_crt, ca_key) = (format!("{ca}.crt"), format!("{ca}.key"));
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            &csr,
            "-CA",
            &ca_crt,
            "-CAkey",
            &ca_key,
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "pki.cnf",
            "-extensions",
            ext,
            "-out",
            &crt,
        ],
    );
}

/// Everything mosquitto logged in `dir` so far (all its runs).
fn broker_log(dir: &Path) -> String {
    let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    names.retain(|p| {
        p.file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("mosquitto-") && n.ends_with(".stderr"))
    });
    names.sort();
    names
        .iter()
        .map(|p| std::fs::read_to_string(p).unwrap_or_default())
        .collect()
}

/// `/api/status` answers 200, promptly, `n` times.
fn status_answers(port: u16, n: usize) {
    for _ in 0..n {
        let t = Instant::now();
        assert_eq!(http_get(port, "/api/status").map(|r| r.0), Some(200));
        assert!(
            t.elapsed() < Duration::from_millis(500),
            "{:?}",
            t.elapsed()
        );
    }
}

/// mosquitto with a TLS listener (client certificate required, then user + password) and
/// a plain loopback listener for the subscriber: the bridge on `mqtts://localhost:<port>`
/// with CA, client certificate and key (made here by `openssl`) and a password connects,
/// its NBIRTH and NDATA arrive. A CA that did not sign the server's certificate: not
/// connected, `tls_error` in `/metrics`, a certificate failure logged, the web side
/// answering. No client certificate: the broker does not let it in.
#[test]
#[ignore = "needs mosquitto and python3 with tests/python/requirements.txt (paho-mqtt, pysparkplug); .ci/run installs them and sets SHIELD_PYTHON"]
fn tls_broker_with_client_certificate_and_password() {
    let dir = scratch("mqtt_tls");
    let domain = IsolatedDomain::new("mq-tls").expect("domain");
    let pki = dir.join("pki");
    std::fs::create_dir_all(&pki).expect("pki dir");
    std::fs::write(pki.join("pki.cnf"), PKI_CNF).expect("pki.cnf");
    make_ca(&pki, "ca");
    make_ca(&pki, "other-ca");
    make_cert(&pki, "ca", "server", "localhost", "v3_server", false);
    make_cert(&pki, "ca", "client", "tbm-tls", "v3_client", true);
    // openssl writes keys 0600; mosquitto started as root reads its files as the user
    // `mosquitto`. A throwaway key of a test.
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(
        pki.join("server.key"),
        std::fs::Permissions::from_mode(0o644),
    )
    .expect("chmod server.key");

    let bdir = dir.join("broker");
    std::fs::create_dir_all(&bdir).expect("broker dir");
    let pwfile = bdir.join("passwd");
    let st = Command::new("mosquitto_passwd")
        .args([
            "-c",
            "-b",
            pwfile.to_str().expect("path"),
            "tbm",
            "tls-secret-7",
        ])
        .status()
        .expect("mosquitto_passwd");
    assert!(st.success());
    let (plain_port, tls_port) = (free_port(), free_port());
    let conf = bdir.join("mosquitto.conf");
    let p = |n: &str| pki.join(n).display().to_string();
    // per_listener_settings (before the listeners): allow_anonymous and password_file
    // per listener; mosquitto 2.0 leaves anonymous off on a listener that does not say.
    std::fs::write(
        &conf,
        format!(
            "per_listener_settings true\nlog_dest stderr\nlog_type all\n\
             listener {plain_port} 127.0.0.1\nallow_anonymous true\n\
             listener {tls_port} 127.0.0.1\ncafile {}\ncertfile {}\nkeyfile {}\n\
             require_certificate true\nuse_identity_as_username false\n\
             allow_anonymous false\npassword_file {}\n",
            p("ca.crt"),
            p("server.crt"),
            p("server.key"),
            pwfile.display()
        ),
    )
    .expect("mosquitto.conf");
    let mut broker = Broker {
        proc: None,
        port: plain_port,
        dir: bdir.clone(),
        conf,
    };
    broker.restart();
    wait_for(Duration::from_secs(10), || {
        TcpStream::connect(("127.0.0.1", tls_port)).ok()
    })
    .expect("mosquitto listens on the TLS port");
    let sub = Subscriber::start(&dir, &broker, "observer-tls", None);
    let _ctl = FakeController::start(domain.config().clone(), 3.0, false);
    std::fs::write(dir.join("mqtt-password"), "tls-secret-7\n").expect("pw");

    // Paths relative to the configuration file's directory.
    let bl = format!("broker = \"mqtts://localhost:{tls_port}\"");
    let good = [
        ("broker = \"\"", bl.as_str()),
        ("username = \"\"", "username = \"tbm\""),
        ("password_file = \"\"", "password_file = \"mqtt-password\""),
        ("ca_file = \"\"", "ca_file = \"pki/ca.crt\""),
        (
            "client_cert_file = \"\"",
            "client_cert_file = \"pki/client.crt\"",
        ),
        (
            "client_key_file = \"\"",
            "client_key_file = \"pki/client.key\"",
        ),
    ];

    // The right CA, client certificate and password: connected, birth and data arrive.
    hmi_bin();
    let t0 = Instant::now();
    let bridge = start_bridge(&dir, domain.tag(), "tbm-tls", &good);
    let port = bridge.port;
    wait_for(Duration::from_secs(15), || {
        (metric(port, "shield_mqtt_connected") == Some(1.0)).then_some(())
    })
    .unwrap_or_else(|| panic!("not connected over TLS: {}", bridge.log()));
    let connected_after = t0.elapsed();
    assert_eq!(
        metric(port, "shield_mqtt_connection{state=\"connected\"}"),
        Some(1.0)
    );
    let msgs = wait_for(Duration::from_secs(15), || {
        let msgs = sub.messages();
        (msgs
            .iter()
            .any(|m| kind(m) == "NBIRTH" && node(m) == "tbm-tls")
            && data(&msgs, "tbm-tls")
                .iter()
                .any(|m| mval(m, "Motion/displacement").as_f64() == Some(3.0)))
        .then_some(msgs)
    })
    .unwrap_or_else(|| panic!("no NBIRTH + NDATA via TLS: {}", bridge.log()));
    let birth = msgs.iter().find(|m| kind(m) == "NBIRTH").expect("NBIRTH");
    assert_eq!(birth["topic"], "spBv1.0/shield/NBIRTH/tbm-tls");
    let blog = broker_log(&bdir);
    assert!(
        blog.contains(&format!("on port {tls_port}")) && blog.contains("u'tbm'"),
        "the bridge on the TLS listener as tbm: {blog}"
    );
    assert!(bridge.log().contains("mqtt: connected to localhost:"));
    eprintln!(
        "tls: connected {:.0} ms after start",
        connected_after.as_secs_f64() * 1e3
    );
    drop(bridge);
    let births = |s: &Subscriber| s.messages().iter().filter(|m| kind(m) == "NBIRTH").count();
    let births_ok = births(&sub);

    // (a) A CA that did not sign the server's certificate.
    let mut wrong_ca = good;
    wrong_ca[3] = ("ca_file = \"\"", "ca_file = \"pki/other-ca.crt\"");
    let t0 = Instant::now();
    let bridge = start_bridge(&dir, domain.tag(), "tbm-tls", &wrong_ca);
    let port = bridge.port;
    wait_for(Duration::from_secs(15), || {
        (metric(port, "shield_mqtt_connection{state=\"tls_error\"}") == Some(1.0)
            && metric(port, "shield_mqtt_connect_failures_total").unwrap_or(0.0) >= 3.0)
            .then_some(())
    })
    .unwrap_or_else(|| panic!("no TLS error with the wrong CA: {}", bridge.log()));
    assert_eq!(metric(port, "shield_mqtt_connected"), Some(0.0));
    status_answers(port, 10);
    let log = bridge.log();
    let line = log
        .lines()
        .find(|l| l.contains("mqtt: localhost:"))
        .unwrap_or_else(|| panic!("refusal not logged: {log}"))
        .to_owned();
    assert_eq!(
        log.matches("mqtt: localhost:").count(),
        1,
        "logged once: {log}"
    );
    assert!(
        line.contains("TLS") && line.contains("certificate"),
        "a TLS certificate failure: {line}"
    );
    eprintln!(
        "tls (a) wrong CA: 3 failures {:.0} ms after start: {line}",
        t0.elapsed().as_secs_f64() * 1e3
    );
    drop(bridge);

    // (b) No client certificate while the broker requires one.
    let mut no_cert = good;
    no_cert[4] = ("client_cert_file = \"\"", "client_cert_file = \"\"");
    no_cert[5] = ("client_key_file = \"\"", "client_key_file = \"\"");
    let t0 = Instant::now();
    let bridge = start_bridge(&dir, domain.tag(), "tbm-tls", &no_cert);
    let port = bridge.port;
    wait_for(Duration::from_secs(15), || {
        (metric(port, "shield_mqtt_connect_failures_total").unwrap_or(0.0) >= 3.0).then_some(())
    })
    .unwrap_or_else(|| panic!("no failures without a client certificate: {}", bridge.log()));
    assert_eq!(metric(port, "shield_mqtt_connected"), Some(0.0));
    status_answers(port, 10);
    let log = bridge.log();
    let line = log
        .lines()
        .find(|l| l.contains("mqtt: localhost:"))
        .unwrap_or_else(|| panic!("refusal not logged: {log}"))
        .to_owned();
    assert_eq!(
        log.matches("mqtt: localhost:").count(),
        1,
        "logged once: {log}"
    );
    eprintln!(
        "tls (b) no client certificate: 3 failures {:.0} ms after start: {line}",
        t0.elapsed().as_secs_f64() * 1e3
    );
    // TLS 1.3: the broker's "certificate required" alert arrives after the client's
    // handshake, on the CONNACK read; still a TLS failure, not "unreachable".
    assert_eq!(
        metric(port, "shield_mqtt_connection{state=\"tls_error\"}"),
        Some(1.0),
        "{line}"
    );
    assert!(
        line.contains("TLS: ") && line.contains("CertificateRequired"),
        "{line}"
    );
    status_answers(port, 10);
    drop(bridge);
    assert_eq!(births(&sub), births_ok, "no birth from a refused bridge");
}

// ---------------------------------------------------------------- fleet view

struct FleetView {
    proc: Proc,
    port: u16,
    dir: PathBuf,
}

impl FleetView {
    /// `hmi-bridge fleet` on `broker` (group `shield`), serving on a free port.
    fn start(dir: &Path, broker: &Broker) -> FleetView {
        let port = free_port();
        let listen = format!("127.0.0.1:{port}");
        let url = broker.url();
        let proc = Proc::start(
            "fleet",
            &hmi_bin(),
            &["fleet", "--broker", &url, "--listen", &listen],
            &[("RUST_LOG", "info")],
            dir,
        );
        let v = FleetView {
            proc,
            port,
            dir: dir.to_path_buf(),
        };
        wait_for(Duration::from_secs(20), || {
            v.json()
                .filter(|f| f["broker"]["connected"] == true)
                .map(|_| ())
        })
        .unwrap_or_else(|| panic!("fleet view not subscribed: {}", v.log()));
        v
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("fleet.stderr")).unwrap_or_default()
    }

    /// `GET /api/fleet`.
    fn json(&self) -> Option<Value> {
        let (status, body) = http_get(self.port, "/api/fleet")?;
        (status == 200).then(|| serde_json::from_str(&body).ok())?
    }

    /// The machine `id` of `GET /api/fleet`.
    fn machine(&self, id: &str) -> Option<Value> {
        self.json()?["machines"]
            .as_array()?
            .iter()
            .find(|m| m["id"] == id)
            .cloned()
    }
}

impl Drop for FleetView {
    fn drop(&mut self) {
        if let Ok(None) = self.proc.child.try_wait() {
            self.proc.signal(libc::SIGTERM);
            let _ = self.proc.wait_timeout(Duration::from_secs(5));
        }
    }
}

/// Two machines (two fake controllers on their own iceoryx2 domains, two bridges) publish
/// to one broker: the fleet view lists both online with their own values; the SIGKILLed
/// one goes offline by its will (NDEATH) within keep-alive x 1.5, the other stays online;
/// the broker away: the view says so, reconnects and sees the survivor's new birth.
#[test]
#[ignore = "needs mosquitto; .ci/run installs it"]
fn fleet_view_shows_two_machines_and_a_killed_one_offline() {
    let dir = scratch("mqtt_fleet");
    // `user root`: mosquitto started as root otherwise drops to user `mosquitto`, which
    // cannot write this directory, and its persistence (the view's session and
    // subscription across the broker's restart) silently does not work.
    let mut broker = Broker::start(&dir.join("broker"), "allow_anonymous true\nuser root\n");
    let view = FleetView::start(&dir, &broker);
    assert_eq!(
        view.json().expect("fleet")["machines"],
        serde_json::json!([])
    );
    let (page_status, page) = http_get(view.port, "/").expect("page");
    assert_eq!(page_status, 200);
    assert!(page.contains("/api/fleet") && page.contains("broker disconnected"));
    assert_eq!(http_get(view.port, "/healthz").map(|r| r.0), Some(200));

    let bl = broker_line(&broker);
    let lines = [
        ("broker = \"\"", bl.as_str()),
        ("keep_alive_s = 30", "keep_alive_s = 5"),
    ];
    let machines = [("tbm-a", 1.5), ("tbm-b", 4.25)];
    let domains: Vec<IsolatedDomain> = ["mq-fl-a", "mq-fl-b"]
        .iter()
        .map(|n| IsolatedDomain::new(n).expect("domain"))
        .collect();
    let _ctls: Vec<FakeController> = domains
        .iter()
        .zip(machines)
        .map(|(d, (_, x1))| FakeController::start(d.config().clone(), x1, false))
        .collect();
    let mut bridges: Vec<Bridge> = domains
        .iter()
        .zip(machines)
        .map(|(d, (id, _))| {
            let bdir = dir.join(id);
            std::fs::create_dir_all(&bdir).expect("bridge dir");
            start_bridge(&bdir, d.tag(), id, &lines)
        })
        .collect();

    let both = wait_for(Duration::from_secs(20), || {
        let f = view.json()?;
        let ms = f["machines"].as_array()?.clone();
        (ms.len() == 2
            && ms
                .iter()
                .all(|m| m["online"] == true && m["displacement_m"].is_number()))
        .then_some(ms)
    })
    .unwrap_or_else(|| panic!("both machines online: {:?}\n{}", view.json(), view.log()));
    for (m, (id, x1)) in both.iter().zip(machines) {
        assert_eq!(m["id"], id, "sorted by id");
        assert_eq!(m["state"], "online");
        assert_eq!(m["displacement_m"].as_f64(), Some(x1), "{id}'s own value");
        assert_eq!(m["thrust_n"].as_f64(), Some(1.2e7));
        assert_eq!(m["velocity_mps"].as_f64(), Some(0.002));
        assert_eq!(m["safe"], true);
        assert_eq!(m["safe_reason"], "operator hold");
        assert_eq!(
            m["active_faults"], "",
            "the fake controller latches no fault"
        );
        assert_eq!(m["mode"], "safe hold");
        assert_eq!(m["connected"], true);
        assert!(m["bdseq"].is_u64(), "{m}");
        assert_eq!(m["births"], 1);
        assert!(m["message_seq"].is_u64(), "{m}");
    }

    // SIGKILL of tbm-a: its will reaches the view.
    bridges[0].proc.signal(libc::SIGKILL);
    let killed = Instant::now();
    let bound = Duration::from_secs_f64(5.0 * 1.5);
    let offline = wait_for(bound, || {
        view.machine("tbm-a").filter(|m| m["online"] == false)
    });
    let to_offline = killed.elapsed();
    let offline = offline.unwrap_or_else(|| {
        panic!(
            "tbm-a still online {to_offline:?} after SIGKILL: {:?}\n{}",
            view.machine("tbm-a"),
            view.log()
        )
    });
    eprintln!(
        "fleet: tbm-a offline {:.1} ms after SIGKILL (bound {bound:?})",
        to_offline.as_secs_f64() * 1e3
    );
    assert_eq!(offline["state"], "offline");
    assert_eq!(
        offline["displacement_m"].as_f64(),
        Some(1.5),
        "last values kept"
    );
    assert!(offline["death_ms"].is_u64());
    let _ = bridges[0].proc.wait_timeout(Duration::from_secs(5));

    // tbm-b stays online and keeps reporting (1 Hz summaries).
    let seq_b = view.machine("tbm-b").expect("tbm-b")["message_seq"]
        .as_u64()
        .expect("seq");
    wait_for(Duration::from_secs(5), || {
        view.machine("tbm-b")
            .filter(|m| m["online"] == true && m["message_seq"].as_u64() > Some(seq_b))
    })
    .unwrap_or_else(|| panic!("tbm-b not reporting: {:?}", view.machine("tbm-b")));
    assert_eq!(view.machine("tbm-a").expect("tbm-a")["online"], false);

    // The broker away: the view says so, and comes back with it.
    let bd_b = view.machine("tbm-b").expect("tbm-b")["bdseq"].clone();
    broker.stop();
    let f = wait_for(Duration::from_secs(10), || {
        view.json().filter(|f| f["broker"]["connected"] == false)
    })
    .expect("broker loss seen");
    eprintln!("fleet: broker away: {}", f["broker"]);
    assert_eq!(http_get(view.port, "/healthz").map(|r| r.0), Some(200));
    broker.restart();
    let b = wait_for(Duration::from_secs(30), || {
        let f = view.json()?;
        let b = view.machine("tbm-b")?;
        (f["broker"]["connected"] == true && b["online"] == true && b["bdseq"] != bd_b).then_some(b)
    })
    .unwrap_or_else(|| {
        panic!(
            "no new birth of tbm-b after the broker's return: {:?}\n{}",
            view.json(),
            view.log()
        )
    });
    assert_eq!(b["displacement_m"].as_f64(), Some(4.25));
    assert_eq!(view.machine("tbm-a").expect("tbm-a")["online"], false);
    assert!(view.json().expect("fleet")["broker"]["connections"].as_u64() >= Some(2));
}

// ---------------------------------------------------------------- latency

/// Nearest-rank percentile of sorted `v`.
fn pct(v: &[f64], p: f64) -> f64 {
    let i = ((p / 100.0 * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    v[i]
}

/// Telemetry sample at the controller (CLOCK_MONOTONIC at publish) to receipt by the
/// independent subscriber (its CLOCK_MONOTONIC) of event messages (300 safe-state toggles
/// 100 ms apart) and of the 1 Hz summaries; prints p50/p90/p99/max. Asserts only that
/// every event arrives and every latency is finite and positive.
#[test]
#[ignore = "needs mosquitto and python3 with tests/python/requirements.txt (paho-mqtt, pysparkplug); .ci/run installs them and sets SHIELD_PYTHON"]
fn mqtt_end_to_end_latency() {
    const TOGGLES: usize = 300;
    let dir = scratch("mqtt_latency");
    let domain = IsolatedDomain::new("mq-lat").expect("domain");
    let broker = Broker::start(&dir.join("broker"), "allow_anonymous true\n");
    let sub = Subscriber::start(&dir, &broker, "observer-latency", None);
    let ctl = FakeController::start(domain.config().clone(), 2.0, false);
    ctl.real_clock.store(true, Ordering::Relaxed);
    let bl = broker_line(&broker);
    let _bridge = start_bridge(
        &dir,
        domain.tag(),
        "tbm-lat",
        &[("broker = \"\"", bl.as_str())],
    );
    wait_for(Duration::from_secs(15), || {
        (!data(&sub.messages(), "tbm-lat").is_empty()).then_some(())
    })
    .expect("first summary");
    let mut safe = true;
    // Events before this (the controller connecting at start) are not toggles.
    let start_mono = monotonic_ns();
    let start = Instant::now();
    let is_toggle = |m: &Value| {
        m["rx_mono_ns"].as_u64() > Some(start_mono)
            && mval(m, "Fleet/event")
                .as_str()
                .is_some_and(|e| e.contains("safe_state_entry") || e.contains("safe_state_exit"))
    };
    for i in 1..=TOGGLES {
        safe = !safe;
        ctl.safe.store(safe, Ordering::Relaxed);
        let at = start + Duration::from_millis(100 * i as u64);
        std::thread::sleep(at.saturating_duration_since(Instant::now()));
    }
    let msgs = wait_for(Duration::from_secs(15), || {
        let d = data(&sub.messages(), "tbm-lat");
        (d.iter().filter(|m| is_toggle(m)).count() >= TOGGLES).then_some(d)
    })
    .unwrap_or_else(|| {
        let d = data(&sub.messages(), "tbm-lat");
        panic!(
            "{} of {TOGGLES} event messages received",
            d.iter().filter(|m| is_toggle(m)).count()
        )
    });
    let latency_ms = |m: &Value| {
        let rx = m["rx_mono_ns"].as_u64().expect("rx_mono_ns") as f64;
        let t = mval(m, "Controller/t_valid_ns")
            .as_u64()
            .expect("t_valid_ns") as f64;
        (rx - t) / 1e6
    };
    let events: Vec<&Value> = msgs.iter().filter(|m| is_toggle(m)).collect();
    assert_eq!(events.len(), TOGGLES, "each toggle once");
    // Exit, entry, exit, ...: none lost, none doubled.
    for (i, m) in events.iter().enumerate() {
        let e = mval(m, "Fleet/event").as_str().unwrap_or("");
        let want = if i % 2 == 0 {
            "safe_state_exit"
        } else {
            "safe_state_entry"
        };
        assert!(e.contains(want), "event {i}: {e}");
        assert!(!historical(m));
    }
    let summaries: Vec<&Value> = msgs
        .iter()
        .filter(|m| {
            mval(m, "Fleet/event") == ""
                && !historical(m)
                && mval(m, "Controller/t_valid_ns").is_u64()
        })
        .collect();
    assert!(summaries.len() >= 20, "{} summaries", summaries.len());
    let loadavg = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    eprintln!("\nload average: {}", loadavg.trim());
    eprintln!("| messages | n | p50 | p90 | p99 | max |");
    eprintln!("|---|---:|---:|---:|---:|---:|");
    for (what, set) in [("events", &events), ("1 Hz summaries", &summaries)] {
        let mut v: Vec<f64> = set.iter().map(|m| latency_ms(m)).collect();
        for &l in &v {
            assert!(l.is_finite() && l > 0.0, "{what}: latency {l} ms");
        }
        v.sort_by(f64::total_cmp);
        eprintln!(
            "| {what} | {} | {:.2} ms | {:.2} ms | {:.2} ms | {:.2} ms |",
            v.len(),
            pct(&v, 50.0),
            pct(&v, 90.0),
            pct(&v, 99.0),
            v[v.len() - 1]
        );
    }
}
