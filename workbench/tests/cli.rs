#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The workbench's command line: its commands, and none of the service's.

use std::process::Command;

fn workbench(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_shield-workbench"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_help_names_the_offline_commands_and_where_the_service_is() {
    let o = workbench(&["--help"]);
    assert!(o.status.success());
    let help = String::from_utf8(o.stdout).unwrap();
    for c in [
        "simulate",
        "reproduce",
        "campaign",
        "sample-scenario",
        "replay",
        "export",
    ] {
        assert!(help.contains(&format!("  {c} ")), "{c}: {help}");
    }
    assert!(!help.contains("  run "), "{help}");
    assert!(help.contains("`rt-controller`"), "{help}");
}

#[test]
fn sample_scenario_prints_a_scenario_and_a_bad_argument_exits_2() {
    let o = workbench(&["sample-scenario", "--index", "3"]);
    assert!(o.status.success(), "{o:?}");
    let text = String::from_utf8(o.stdout).unwrap();
    assert!(
        text.starts_with("# scenario 3 of config/envelope.toml with seed 1\n"),
        "{text}"
    );
    let o = workbench(&["simulate", "--out", "unused", "--period", "2"]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        String::from_utf8(o.stderr).unwrap(),
        "error: --period 2: must be in [1e-6, 1] s\n"
    );
    assert!(o.stdout.is_empty());
}
