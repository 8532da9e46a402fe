//! hmi-bridge's OPC UA server against a client nobody here wrote (FreeOpcUa's `asyncua`
//! from PyPI, `tests/python/opcua_client.py`), with a fake controller behind the bridge
//! (`system_tests::fake`): certificate trust, browse, units, subscriptions with and without
//! a deadband, safe-state events, every method with and without the operator role, a wrong
//! password, writes refused, a bounded fuzz of method arguments, and the None endpoint.
//! The controller side checks what reached it: exactly the operator's valid calls.

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use shield_protocol::{IsolatedDomain, OperatorAction};
use system_tests::fake::{FakeController, free_port};
use system_tests::hmi::add_user;
use system_tests::{Proc, bin, scratch, show, wait_for, workspace_root};

const OPERATOR: (&str, &str) = ("anna", "anna-password-7f3a");
const VIEWER: (&str, &str) = ("viktor", "viktor-password-1b2c");

/// The interpreter with `asyncua` (`tests/python/requirements.txt`).
fn python() -> String {
    std::env::var("SHIELD_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

struct Bridge {
    proc: Proc,
    dir: PathBuf,
    url: String,
    pki: PathBuf,
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if let Ok(None) = self.proc.child.try_wait() {
            self.proc.signal(libc::SIGTERM);
            let _ = self.proc.wait_timeout(Duration::from_secs(5));
        }
    }
}

/// The bridge with `[opcua]` enabled on a free port, its PKI in the scratch directory,
/// an operator and a viewer account.
fn start(test: &str, tag: &str, allow_none: bool) -> Bridge {
    let dir = scratch(test);
    let cfg = dir.join("hmi.toml");
    let (http, ua) = (free_port(), free_port());
    let text = shield_config::DEFAULT_TOML
        .replacen(
            "enabled = false                # serve OPC UA",
            "enabled = true",
            1,
        )
        .replacen(
            "listen = \"127.0.0.1:4840\"",
            &format!("listen = \"127.0.0.1:{ua}\""),
            1,
        )
        .replacen(
            "allow_none_security = false",
            &format!("allow_none_security = {allow_none}"),
            1,
        )
        .replacen("model = \"\"", "model = \"S-1234 EPB\"", 1)
        .replacen("serial_number = \"\"", "serial_number = \"SN-0042\"", 1);
    assert!(text.contains("enabled = true"), "the [opcua] section moved");
    std::fs::write(&cfg, text).expect("config");
    let hmi = bin("hmi-bridge");
    add_user(&hmi, &dir, Some(&cfg), OPERATOR.0, "operator", OPERATOR.1);
    add_user(&hmi, &dir, Some(&cfg), VIEWER.0, "viewer", VIEWER.1);
    let listen = format!("127.0.0.1:{http}");
    let proc = Proc::start(
        "hmi-bridge",
        &hmi,
        &["--config", cfg.to_str().expect("path"), "--listen", &listen],
        &[("SHIELD_IPC_PREFIX", tag), ("RUST_LOG", "info")],
        &dir,
    );
    let up = wait_for(Duration::from_secs(30), || {
        TcpStream::connect(("127.0.0.1", ua)).ok()
    });
    assert!(
        up.is_some(),
        "no OPC UA server on port {ua}:\n{}",
        log(&dir)
    );
    let pki = dir.join("opcua-pki");
    assert!(
        pki.join("own/cert.der").is_file() && pki.join("private/private.pem").is_file(),
        "the server certificate was not created in {}",
        pki.display()
    );
    Bridge {
        proc,
        url: format!("opc.tcp://127.0.0.1:{ua}/"),
        pki,
        dir,
    }
}

/// P_max of the bridge's configuration (the thrust variables' EURange).
fn p_max_n() -> f64 {
    shield_config::ConfigFile::embedded_default()
        .link()
        .expect("link keys")
        .p_max_n
}

fn log(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("hmi-bridge.stderr")).unwrap_or_default()
}

/// Runs the independent client; its JSON result line.
fn client(b: &Bridge, allow_none: bool, fuzz: u32) -> serde_json::Value {
    let script = workspace_root().join("tests/python/opcua_client.py");
    let work = b.dir.join("client");
    std::fs::create_dir_all(&work).expect("client dir");
    let mut cmd = Command::new(python());
    cmd.arg(&script)
        .args(["--url", &b.url])
        .arg("--pki")
        .arg(&b.pki)
        .arg("--work")
        .arg(&work)
        .args(["--machine", "shield-1", "--model", "S-1234 EPB"])
        .args(["--serial", "SN-0042", "--p-max", &p_max_n().to_string()])
        .args(["--operator", OPERATOR.0, "--operator-password", OPERATOR.1])
        .args(["--viewer", VIEWER.0, "--viewer-password", VIEWER.1])
        .args(["--fuzz", &fuzz.to_string()]);
    if allow_none {
        cmd.arg("--none");
    }
    let out = cmd.output().unwrap_or_else(|e| {
        panic!(
            "cannot run {} (set SHIELD_PYTHON to a python with tests/python/requirements.txt): {e}",
            python()
        )
    });
    assert!(
        out.status.success(),
        "the asyncua client failed:\n{}\n--- bridge log ---\n{}",
        show(&out),
        log(&b.dir)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or_default();
    serde_json::from_str(line).unwrap_or_else(|e| panic!("client result {line:?}: {e}"))
}

#[test]
#[ignore = "needs python3 with tests/python/requirements.txt (asyncua); .ci/run installs them in a virtual environment and sets SHIELD_PYTHON"]
fn an_independent_opcua_client_reads_subscribes_and_commands_only_as_operator() {
    let domain = IsolatedDomain::new("opcua").expect("domain");
    let ctl = FakeController::start(domain.config().clone(), 12.5, true);
    ctl.follow.store(true, std::sync::atomic::Ordering::Relaxed);
    let b = start("opcua", domain.tag(), true);
    let r = client(&b, true, 60);
    println!("asyncua client: {r}");

    // Exactly the operator's four valid calls reached the controller, in order: no
    // anonymous, viewer, refused or fuzzed call did.
    let got: Vec<(Result<OperatorAction, u32>, f64)> = ctl
        .received
        .lock()
        .expect("lock")
        .iter()
        .map(|q| {
            (
                OperatorAction::try_from(q.action).map_err(|_| q.action),
                q.value_mps,
            )
        })
        .collect();
    assert_eq!(
        got,
        vec![
            (Ok(OperatorAction::Resume), 0.0),
            (Ok(OperatorAction::SetVelocity), 0.002),
            (Ok(OperatorAction::Hold), 0.0),
            (Ok(OperatorAction::Acknowledge), 0.0),
        ],
        "requests that reached the controller; client said {r}"
    );
    let fuzz: u64 = r["fuzz_statuses"]
        .as_object()
        .expect("fuzz statuses")
        .values()
        .filter_map(serde_json::Value::as_u64)
        .sum();
    assert_eq!(fuzz, 60, "{r}");

    // Every call is in the audit log with the account that made it; the four applied
    // ones as accepted, from the OPC UA edge.
    let log = log(&b.dir);
    let audit: Vec<&str> = log.lines().filter(|l| l.contains(" audit: ")).collect();
    let accepted: Vec<&&str> = audit
        .iter()
        .filter(|l| l.contains("result=\"accepted\"") || l.contains("result=accepted"))
        .collect();
    assert_eq!(
        accepted
            .iter()
            .filter(|l| l.contains("operator command"))
            .count(),
        4,
        "{audit:#?}"
    );
    assert!(
        accepted
            .iter()
            .filter(|l| l.contains("operator command"))
            .all(|l| l.contains("opcua") && l.contains("anna")),
        "{audit:#?}"
    );
    assert!(
        audit.iter().any(|l| l.contains("unauthorized")),
        "the wrong password is audited: {audit:#?}"
    );
    assert!(log.contains("OPC UA event: safe state entered"), "{log}");
    assert!(!log.contains("panicked"), "{log}");
}

#[test]
#[ignore = "needs python3 with tests/python/requirements.txt (asyncua); .ci/run installs them in a virtual environment and sets SHIELD_PYTHON"]
fn by_default_opcua_offers_no_none_endpoint() {
    let domain = IsolatedDomain::new("opcua-def").expect("domain");
    let ctl = FakeController::start(domain.config().clone(), 12.5, true);
    ctl.follow.store(true, std::sync::atomic::Ordering::Relaxed);
    let b = start("opcua-default", domain.tag(), false);
    let r = client(&b, false, 10);
    println!("asyncua client: {r}");
    assert!(
        r["endpoints"]
            .as_array()
            .expect("endpoints")
            .iter()
            .all(|e| !e.as_str().unwrap_or("").starts_with("None")),
        "{r}"
    );
    drop(ctl);
}
