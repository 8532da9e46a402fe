//! The controller as a service: preflight verdicts, refused configurations,
//! and the sd_notify protocol systemd relies on (READY only after a good
//! cycle, watchdog pings that stop when the cycle stalls, STOPPING).

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::os::unix::net::UnixDatagram;
use std::process::Command;
use std::time::{Duration, Instant};

use system_tests::{Proc, bin, exclusive, scratch, unique_prefix, workspace_root};

fn check_config(args: &[&str]) -> (i32, String) {
    let out = Command::new(bin("rt-controller"))
        .arg("check-config")
        .args(args)
        .current_dir(workspace_root())
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.code().unwrap_or(-1), text)
}

#[test]
fn preflight_refuses_the_printed_gains_at_1ms_and_accepts_the_profile() {
    let (code, text) = check_config(&["config/paper.toml", "--period", "1e-3", "--delay", "1"]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("refused (nominal): barrier"), "{text}");
    // The envelope refuses it too, naming a scenario.
    assert!(text.contains("refused (envelope): scenario "), "{text}");
    let (code, text) = check_config(&["config/default.toml"]);
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("accepted"), "{text}");
}

#[test]
fn malformed_configurations_are_refused_naming_the_key() {
    let dir = scratch("badconfig");
    let base = std::fs::read_to_string(workspace_root().join("config/default.toml")).unwrap();
    let cases: &[(&str, &str, &str, &str)] = &[
        (
            "unknown key",
            "kb2 = 0.0012",
            "kb2 = 0.0012\nkb7 = 1.0",
            "kb7",
        ),
        ("wrong type", "c1 = 15.0", "c1 = \"fast\"", "c1"),
        (
            "negative gain",
            "c2 = 4.1e9",
            "c2 = -4.1e9",
            "law.backstepping.c2",
        ),
        (
            "kb2 = 0",
            "kb2 = 0.0012",
            "kb2 = 0.0",
            "law.backstepping.kb2",
        ),
        ("NaN", "c3 = 100.0", "c3 = nan", "law.backstepping.c3"),
        (
            "P_max <= 0",
            "p_max_n = 1.28e7",
            "p_max_n = 0.0",
            "actuator.p_max_n",
        ),
        (
            "period 0",
            "period_s = 1e-3",
            "period_s = 0.0",
            "cycle.period_s",
        ),
        // Every key has a shipped default except an incomplete [model].
        (
            "incomplete model",
            "[law]\n",
            "[model]\nfc_n = 7e5\n\n[law]\n",
            "model.fs_n: missing field `fs_n`",
        ),
        (
            "relative root_dir",
            "root_dir = \"\"",
            "root_dir = \"run/shield-plc\"",
            "ipc.root_dir",
        ),
        (
            "root_dir too long for a socket",
            "root_dir = \"\"",
            "root_dir = \"/run/shield-plc/a-directory-name-much-too-long-for-an-event-socket\"",
            "ipc.root_dir",
        ),
    ];
    for (what, from, to, key) in cases {
        assert!(base.contains(from), "{what}: {from}");
        let path = dir.join(format!("{}.toml", what.replace(' ', "_")));
        std::fs::write(&path, base.replacen(from, to, 1)).unwrap();
        let (code, text) = check_config(&[path.to_str().unwrap()]);
        assert_eq!(code, 2, "{what}: {text}");
        assert!(
            text.contains(key),
            "{what}: message must name {key}: {text}"
        );
        assert!(
            text.contains(path.to_str().unwrap()),
            "{what}: message must name the file: {text}"
        );
        assert_eq!(text.lines().count(), 1, "{what}: one line: {text}");
        // `run` refuses the same file before any cycle starts.
        let out = Command::new(bin("rt-controller"))
            .args(["run", "--duration", "1", "--config", path.to_str().unwrap()])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{what}: run must refuse");
        assert!(
            !String::from_utf8_lossy(&out.stderr).contains("real-time:"),
            "{what}: the cycle started"
        );
    }
    let (code, text) = check_config(&["/nonexistent/controller.toml"]);
    assert_eq!(code, 2, "{text}");
    assert!(
        text.contains("/nonexistent/controller.toml: cannot read"),
        "{text}"
    );
    // Unreadable (a directory cannot be read as a file, even by root).
    let (code, text) = check_config(&[dir.to_str().unwrap()]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("cannot read"), "{text}");
}

#[test]
fn sd_notify_ready_after_a_good_cycle_watchdog_stops_when_the_cycle_stalls() {
    let _rt = exclusive();
    let dir = scratch("sdnotify");
    let prefix = unique_prefix("sdnotify");
    let sock_path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let emu = Proc::start(
        "plant-emulator",
        &bin("plant-emulator"),
        &[],
        &[("SHIELD_IPC_PREFIX", &prefix)],
        &dir,
    );
    let ctl = Proc::start(
        "rt-controller",
        &bin("rt-controller"),
        &[
            "run",
            "--duration",
            "4",
            "--skip-preflight",
            "--debug-stall",
            "2",
            "0.8",
        ],
        &[
            ("SHIELD_IPC_PREFIX", &prefix),
            ("NOTIFY_SOCKET", sock_path.to_str().unwrap()),
            ("WATCHDOG_USEC", "200000"),
        ],
        &dir,
    );
    let start = Instant::now();
    let mut msgs: Vec<(f64, String)> = Vec::new();
    let mut buf = [0u8; 512];
    while start.elapsed() < Duration::from_secs(8) {
        if let Ok(n) = sock.recv(&mut buf) {
            msgs.push((
                start.elapsed().as_secs_f64(),
                String::from_utf8_lossy(&buf[..n]).to_string(),
            ));
            if msgs.last().unwrap().1.contains("STOPPING=1") {
                break;
            }
        }
    }
    drop(ctl);
    drop(emu);
    let stderr = std::fs::read_to_string(dir.join("rt-controller.stderr")).unwrap_or_default();
    let ready = msgs
        .iter()
        .find(|(_, m)| m.contains("READY=1"))
        .unwrap_or_else(|| panic!("no READY: {msgs:?}\n{stderr}"))
        .0;
    let pings: Vec<f64> = msgs
        .iter()
        .filter(|(_, m)| m.contains("WATCHDOG=1"))
        .map(|(t, _)| *t)
        .collect();
    assert!(pings.len() >= 5, "pings {pings:?}");
    assert!(pings.iter().any(|&t| t < ready + 1.0), "pings after READY");
    // The stall: the longest silence between pings covers most of it.
    let longest = pings.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
    eprintln!(
        "READY at {ready:.3} s, {} pings, longest gap {longest:.3} s (stall 0.8 s)",
        pings.len()
    );
    assert!(
        longest > 0.5,
        "pings did not stop while the cycle stalled: {pings:?}"
    );
    let after_stall = pings.iter().filter(|&&t| t > ready + 3.0).count();
    assert!(after_stall > 0, "pings resumed after the stall: {pings:?}");
    assert!(
        msgs.iter().any(|(_, m)| m.contains("STOPPING=1")),
        "{msgs:?}"
    );
    assert!(msgs.iter().any(|(_, m)| m.contains("STATUS=")), "{msgs:?}");
}

/// The first release's 1 kHz profile as a file: passes the nominal
/// preflight, fails the envelope. `check-config` refuses it naming the first
/// failing scenario, and the two reproduce commands it prints, run as
/// printed, show the same safe state.
#[test]
fn check_config_refuses_a_law_that_fails_the_envelope_and_its_reproduce_commands_work() {
    let dir = scratch("envelope-refusal");
    let base = std::fs::read_to_string(workspace_root().join("config/default.toml")).unwrap();
    let replace = [
        ("c1 = ", "c1 = 100.0"),
        ("c2 = ", "c2 = 100.0"),
        ("c3 = ", "c3 = 10.0"),
        ("filter_step = ", "filter_step = \"euler\""),
        ("theta2_max = ", "theta2_max = inf"),
        ("estimate_prior = ", "estimate_prior = \"zero\""),
        ("enabled = ", "enabled = false"),
    ];
    let mut text = String::new();
    for line in base.lines() {
        match replace.iter().find(|(k, _)| line.starts_with(k)) {
            Some((_, v)) => text.push_str(v),
            None => text.push_str(line),
        }
        text.push('\n');
    }
    let path = dir.join("old-profile.toml");
    std::fs::write(&path, text).unwrap();
    let (code, out) = check_config(&[path.to_str().unwrap()]);
    assert_eq!(code, 2, "{out}");
    assert!(out.contains("nominal preflight"), "{out}");
    assert!(out.contains("refused (envelope): scenario "), "{out}");
    let cmd = out
        .lines()
        .find_map(|l| l.trim().strip_prefix("reproduce: "))
        .unwrap_or_else(|| panic!("no reproduce line: {out}"));
    assert!(
        cmd.starts_with("shield-workbench sample-scenario "),
        "{cmd}"
    );
    let bin_dir = bin("shield-workbench").parent().unwrap().to_path_buf();
    let run = Command::new("bash")
        .args(["-c", cmd])
        .current_dir(&dir)
        .env(
            "PATH",
            format!("{}:{}", bin_dir.display(), std::env::var("PATH").unwrap()),
        )
        .output()
        .unwrap();
    let printed = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{cmd}: {run:?}");
    assert!(
        !printed.contains("first fault: none") && printed.contains("first fault: "),
        "the reproduced run must trip as the preflight's did: {printed}"
    );
}

/// Offline commands end quietly when their reader goes away (`| head`):
/// killed by SIGPIPE like any filter, never a panic.
#[test]
fn an_offline_command_into_a_closed_pipe_does_not_panic() {
    use std::os::unix::process::ExitStatusExt;
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = Command::new(bin("shield-workbench"))
        .args(["sample-scenario", "--index", "3"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(
        out.status.signal(),
        Some(libc_sigpipe()),
        "{:?}",
        out.status
    );
}

fn libc_sigpipe() -> i32 {
    13 // SIGPIPE on Linux
}
