//! The reverse-proxy example `deploy/nginx/shield-hmi.conf` in front of a real
//! `hmi-bridge`: the shipped file with only its certificate paths and ports
//! changed passes `nginx -t`, and HTTPS requests through it (curl -k) reach
//! the HMI's page, `/api/status` and the server-sent events of `/api/stream`,
//! with the security headers; plain HTTP redirects to HTTPS and `/metrics`
//! is not proxied.
//!
//! `#[ignore]`: needs nginx, openssl and curl (Debian packages; `.ci/run`
//! installs them and runs it with the other ignored tests). Run alone with
//! `cargo test --release -p system-tests --test proxy -- --ignored`.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::fs;
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::os::unix::fs::MetadataExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use system_tests::{Proc, bin, scratch, show, unique_prefix, wait_for, workspace_root};

fn require(tool: &str, debian_package: &str) {
    let found = std::env::var_os("PATH")
        .into_iter()
        .flat_map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
        .chain(["/usr/sbin".into(), "/sbin".into()])
        .any(|d| fs::metadata(d.join(tool)).is_ok_and(|m| m.is_file() && m.mode() & 0o111 != 0));
    assert!(
        found,
        "{tool} not found: this test needs it (Debian: apt-get install {debian_package}); \
         .ci/run installs it"
    );
}

fn nginx() -> Command {
    let path = ["/usr/sbin/nginx", "/sbin/nginx"]
        .into_iter()
        .find(|p| Path::new(p).is_file())
        .unwrap_or("nginx");
    Command::new(path)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Replace `from` by `to` in `text`, which must hold it exactly `n` times (so a
/// change to the shipped file that this test no longer matches fails here).
fn replace_n(text: &str, from: &str, to: &str, n: usize) -> String {
    assert_eq!(
        text.matches(from).count(),
        n,
        "deploy/nginx/shield-hmi.conf: expected {n} x {from:?}"
    );
    text.replace(from, to)
}

/// `curl -k` through the proxy: (status, headers lower-cased, body).
fn curl(args: &[&str], url: &str) -> (u16, String, String) {
    let out = Command::new("curl")
        .args(["-ksS", "--max-time", "10", "-D", "-"])
        .args(args)
        .arg(url)
        .output()
        .unwrap();
    assert!(out.status.success(), "curl {url}:\n{}", show(&out));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let code = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (code, head.to_lowercase(), body.to_owned())
}

struct Nginx(Proc);

impl Drop for Nginx {
    fn drop(&mut self) {
        // SIGQUIT: graceful stop (workers finish, pid file removed).
        self.0.signal(libc::SIGQUIT);
        let _ = self.0.wait_timeout(Duration::from_secs(5));
    }
}

#[test]
#[ignore = "needs nginx, openssl and curl (Debian packages); .ci/run installs them"]
fn nginx_example_proxies_https_and_the_event_stream_to_the_hmi() {
    require("nginx", "nginx");
    require("openssl", "openssl");
    require("curl", "curl");
    let dir = scratch("proxy");
    let conf = fs::read_to_string(workspace_root().join("deploy/nginx/shield-hmi.conf")).unwrap();

    // A self-signed certificate, as deploy/README.md makes one.
    let (crt, key) = (dir.join("shield-hmi.crt"), dir.join("shield-hmi.key"));
    let out = Command::new("openssl")
        .args([
            "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
        ])
        .args([
            "-subj",
            "/CN=shield-plc",
            "-addext",
            "subjectAltName=IP:127.0.0.1",
        ])
        .arg("-keyout")
        .arg(&key)
        .arg("-out")
        .arg(&crt)
        .output()
        .unwrap();
    assert!(out.status.success(), "openssl:\n{}", show(&out));

    // The shipped server blocks, on free loopback ports.
    let (http, https, hmi) = (free_port(), free_port(), free_port());
    let mut site = replace_n(
        &conf,
        "    listen 80;\n",
        &format!("    listen 127.0.0.1:{http};\n"),
        1,
    );
    site = replace_n(&site, "    listen [::]:80;\n", "", 1);
    site = replace_n(
        &site,
        "    listen 443 ssl http2;\n",
        &format!("    listen 127.0.0.1:{https} ssl http2;\n"),
        1,
    );
    site = replace_n(&site, "    listen [::]:443 ssl http2;\n", "", 1);
    site = replace_n(
        &site,
        "server 127.0.0.1:8080;",
        &format!("server 127.0.0.1:{hmi};"),
        1,
    );
    site = replace_n(
        &site,
        "/etc/nginx/tls/shield-hmi.crt",
        crt.to_str().unwrap(),
        1,
    );
    site = replace_n(
        &site,
        "/etc/nginx/tls/shield-hmi.key",
        key.to_str().unwrap(),
        1,
    );
    fs::write(dir.join("shield-hmi.conf"), site).unwrap();
    // A main configuration of our own: no system paths, Debian's http{} defaults.
    let d = dir.display();
    let main = format!(
        "daemon off;\nworker_processes 1;\npid {d}/nginx.pid;\nerror_log {d}/error.log info;\n\
         events {{ worker_connections 64; }}\n\
         http {{\n  include /etc/nginx/mime.types;\n  access_log {d}/access.log;\n\
         client_body_temp_path {d}/body;\n  proxy_temp_path {d}/proxy;\n\
         fastcgi_temp_path {d}/fastcgi;\n  uwsgi_temp_path {d}/uwsgi;\n  scgi_temp_path {d}/scgi;\n\
         include {d}/shield-hmi.conf;\n}}\n"
    );
    let main_conf = dir.join("nginx.conf");
    fs::write(&main_conf, main).unwrap();
    let nginx_args = |test: bool| {
        let mut c = nginx();
        c.arg("-p").arg(&dir).arg("-e").arg(dir.join("error.log"));
        c.arg("-c").arg(&main_conf);
        if test {
            c.arg("-t");
        }
        c
    };
    let out = nginx_args(true).output().unwrap();
    assert!(out.status.success(), "nginx -t:\n{}", show(&out));

    // The HMI alone (no controller: it serves its page and status anyway).
    let tag = unique_prefix("proxy");
    let hmi_listen = format!("127.0.0.1:{hmi}");
    let mut bridge = Proc::start(
        "hmi-bridge",
        &bin("hmi-bridge"),
        &["--listen", &hmi_listen],
        &[("SHIELD_IPC_PREFIX", &tag), ("SHIELD_HMI_TOKEN", "")],
        &dir,
    );
    let mut cmd = nginx_args(false);
    cmd.stdout(Stdio::null()).stderr(Stdio::null());
    let _nginx = Nginx(Proc {
        child: cmd.spawn().unwrap(),
        name: "nginx".into(),
    });
    let up = wait_for(Duration::from_secs(20), || {
        TcpStream::connect(("127.0.0.1", hmi)).ok()?;
        TcpStream::connect(("127.0.0.1", https)).ok()
    });
    assert!(
        up.is_some(),
        "hmi-bridge or nginx did not come up; logs in {d}"
    );

    let base = format!("https://127.0.0.1:{https}");
    let (code, head, body) = curl(&[], &format!("{base}/api/status"));
    assert_eq!(code, 200, "{head}{body}");
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["ipc_prefix"], tag.as_str(), "{body}");
    for h in [
        "strict-transport-security: max-age=",
        "x-frame-options: deny",
        "x-content-type-options: nosniff",
        "referrer-policy: no-referrer",
        "permissions-policy: ",
    ] {
        assert!(head.contains(h), "/api/status: no {h:?} in\n{head}");
    }
    assert!(!head.contains("server: nginx/"), "server_tokens: {head}");

    let (code, head, body) = curl(&[], &format!("{base}/"));
    assert_eq!(code, 200, "{head}");
    assert!(
        body.contains("<html") || body.contains("<!DOCTYPE"),
        "{body}"
    );
    assert!(
        head.contains("content-security-policy: default-src 'self'"),
        "the HMI's CSP must pass through: {head}"
    );

    let (code, _, _) = curl(&[], &format!("{base}/metrics"));
    assert_eq!(code, 404, "/metrics must not be proxied");
    let (code, head, _) = curl(&[], &format!("http://127.0.0.1:{http}/api/status"));
    assert_eq!(code, 301, "{head}");
    assert!(head.contains("location: https://"), "{head}");

    // The event stream: events arrive through the proxy while it is open.
    let mut sse = Command::new("curl")
        .args(["-ksSN", "--max-time", "5"])
        .arg(format!("{base}/api/stream"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let mut events = 0;
    let mut first = None;
    for line in BufReader::new(sse.stdout.take().unwrap()).lines() {
        let Ok(line) = line else { break };
        if let Some(data) = line.strip_prefix("data:") {
            let v: serde_json::Value = serde_json::from_str(data.trim()).unwrap();
            assert_eq!(v["ipc_prefix"], tag.as_str());
            first.get_or_insert(start.elapsed());
            events += 1;
            if events == 10 {
                break;
            }
        }
    }
    let _ = sse.kill();
    let _ = sse.wait();
    assert_eq!(
        events, 10,
        "expected 10 events through the proxy within 5 s, got {events}"
    );
    eprintln!(
        "first event through the proxy after {:?}, 10 after {:?}",
        first.unwrap(),
        start.elapsed()
    );

    bridge.signal(libc::SIGTERM);
    let _ = bridge.wait_timeout(Duration::from_secs(5));
}
