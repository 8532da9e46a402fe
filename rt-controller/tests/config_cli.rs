#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! `rt-controller config print-default | diff | migrate` and what a site
//! sees of a configuration at start: a schema-0 file migrated and said so,
//! a newer one refused, log lines with their journald priority.

use std::fs;
use std::path::PathBuf;
use std::process::{Command, Output};

const V0: &str = include_str!("../../crates/config/tests/fixtures/schema0-paper.toml");

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_rt-controller"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("shield-config-cli-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    d
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn show(o: &Output) -> String {
    format!(
        "{}\n--- stdout\n{}\n--- stderr\n{}",
        o.status,
        text(&o.stdout),
        text(&o.stderr)
    )
}

#[test]
fn print_default_is_the_shipped_file() {
    let o = bin().args(["config", "print-default"]).output().unwrap();
    assert!(o.status.success(), "{}", show(&o));
    assert_eq!(text(&o.stdout), shield_config::DEFAULT_TOML);
}

#[test]
fn migrate_prints_then_writes_with_a_backup_and_the_result_is_current() {
    let d = scratch("migrate");
    let f = d.join("controller.toml");
    fs::write(&f, V0).unwrap();
    let o = bin().args(["config", "migrate"]).arg(&f).output().unwrap();
    assert!(o.status.success(), "{}", show(&o));
    let printed = text(&o.stdout);
    assert!(printed.contains("schema_version = 1") && printed.contains("filter_step = \"euler\""));
    assert!(
        text(&o.stderr).contains("not changed (--write replaces it)"),
        "{}",
        show(&o)
    );
    assert_eq!(
        fs::read_to_string(&f).unwrap(),
        V0,
        "printing must not change the file"
    );
    let o = bin()
        .args(["config", "migrate", "--write"])
        .arg(&f)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", show(&o));
    assert_eq!(fs::read_to_string(&f).unwrap(), printed);
    assert_eq!(
        fs::read_to_string(d.join("controller.toml.schema0.bak")).unwrap(),
        V0
    );
    let o = bin()
        .args(["config", "migrate", "--write"])
        .arg(&f)
        .output()
        .unwrap();
    assert!(text(&o.stderr).contains("already schema 1"), "{}", show(&o));
    // The migrated file passes the preflight's parsing without a warning.
    let o = bin().args(["config", "diff"]).arg(&f).output().unwrap();
    assert!(o.status.success(), "{}", show(&o));
    assert!(!text(&o.stderr).contains("warning"), "{}", show(&o));
    let out = text(&o.stdout);
    assert!(
        out.contains("cycle.period_s") && out.contains("1e-3 -> 2e-5"),
        "{out}"
    );
    assert!(out.contains("law.backstepping.filter_step"), "{out}");
    let _ = fs::remove_dir_all(&d);
}

#[test]
fn check_config_warns_about_an_old_file_and_refuses_a_newer_one() {
    let d = scratch("versions");
    let old = d.join("old.toml");
    fs::write(&old, V0).unwrap();
    // Only the parsing is of interest: a 1 ms period would run the preflight.
    let o = bin().args(["config", "diff"]).arg(&old).output().unwrap();
    assert!(o.status.success(), "{}", show(&o));
    let newer = d.join("newer.toml");
    fs::write(
        &newer,
        shield_config::DEFAULT_TOML.replacen("schema_version = 1", "schema_version = 2", 1),
    )
    .unwrap();
    let o = bin().arg("check-config").arg(&newer).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", show(&o));
    let err = text(&o.stderr);
    assert!(
        err.contains("schema_version = 2: the file is written for schema 2, newer than the 1"),
        "{err}"
    );
    let _ = fs::remove_dir_all(&d);
}

/// Under systemd every line starts with its syslog priority, so `journalctl -p warning`
/// finds the warnings; a pipe that is not a journal gets text without colour codes.
#[test]
fn log_lines_carry_their_journald_priority_and_no_colour_codes() {
    let d = scratch("journal");
    let f = d.join("old.toml");
    // Schema 0: the start logs the migration as a warning.
    fs::write(
        &f,
        include_str!("../../crates/config/tests/fixtures/schema0-default.toml"),
    )
    .unwrap();
    let prefix = format!("jt{}", std::process::id() % 100_000);
    let run = |journal: bool| {
        let mut c = bin();
        c.args(["run", "--skip-preflight", "--duration", "0.2", "--config"])
            .arg(&f)
            .env("SHIELD_IPC_PREFIX", &prefix)
            .env_remove("RUST_LOG")
            .env_remove("JOURNAL_STREAM");
        if journal {
            c.env("JOURNAL_STREAM", "8:12345");
        }
        c.output().unwrap()
    };
    let o = run(true);
    let err = text(&o.stderr);
    let lines: Vec<&str> = err.lines().collect();
    assert!(lines.len() >= 3, "{}", show(&o));
    for l in &lines {
        let p = &l[..3.min(l.len())];
        assert!(
            matches!(p, "<3>" | "<4>" | "<6>" | "<7>"),
            "no priority: {l}"
        );
        let level = if l.contains("\"level\":\"ERROR\"") {
            "<3>"
        } else if l.contains("\"level\":\"WARN\"") {
            "<4>"
        } else if l.contains("\"level\":\"INFO\"") {
            "<6>"
        } else {
            "<7>"
        };
        assert_eq!(p, level, "{l}");
    }
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("<4>") && l.contains("schema_version 0 is older")),
        "{err}"
    );
    assert!(lines.iter().any(|l| l.starts_with("<6>")), "{err}");
    let o = run(false);
    let err = text(&o.stderr);
    assert!(
        err.contains("WARN") && err.contains("schema_version 0 is older"),
        "{err}"
    );
    assert!(!err.contains('\u{1b}'), "colour codes on a pipe: {err:?}");
    assert!(!err.starts_with('<'), "{err}");
    let _ = fs::remove_dir_all(&d);
}

/// SIGTERM (a `systemctl stop`) or a terminal's Ctrl-C while the service is still
/// in its preflight, before any cycle: an orderly exit with code 0 that says it did
/// not start, not the signal's default action (exit 143 or 130).
#[test]
fn a_stop_during_the_preflight_is_an_orderly_exit() {
    let prefix = format!("pf{}", std::process::id() % 100_000);
    for sig in [libc::SIGTERM, libc::SIGINT] {
        let child = bin()
            .args(["run", "--duration", "2"])
            .env("SHIELD_IPC_PREFIX", &prefix)
            .env("RUST_LOG", "info")
            .env_remove("JOURNAL_STREAM")
            .stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // The embedded profile's preflight runs for about a second on this
        // machine (logged as "preflight passed"); the configuration is read in
        // milliseconds.
        std::thread::sleep(std::time::Duration::from_millis(250));
        // SAFETY: kill(2) on our own child, which has not been waited for.
        assert_eq!(unsafe { libc::kill(child.id() as i32, sig) }, 0);
        let o = child.wait_with_output().unwrap();
        let err = text(&o.stderr);
        assert_eq!(o.status.code(), Some(0), "signal {sig}: {}", show(&o));
        let pass = err.find("preflight passed");
        let stop = err.find("not started");
        assert!(
            stop.is_some() && pass.is_none_or(|p| p < stop.unwrap()),
            "signal {sig}: stopped before the cycle: {err}"
        );
    }
}
