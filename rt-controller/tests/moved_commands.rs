#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The offline commands moved to `shield-workbench`: called on the service,
//! each prints one line naming its replacement and exits 2, whatever
//! arguments follow.

use std::process::Command;

#[test]
fn an_offline_command_names_the_workbench_command_that_replaced_it_and_exits_2() {
    for (cmd, args) in [
        ("simulate", &["--out", "out/sim"][..]),
        ("reproduce", &["--out", "out/paper"][..]),
        ("campaign", &["--count", "2", "--out", "out/c"][..]),
        ("sample-scenario", &["--index", "3"][..]),
        ("replay", &["rec/"][..]),
        ("export", &["rec/", "--csv", "run.csv"][..]),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_rt-controller"))
            .arg(cmd)
            .args(args)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{cmd}");
        assert!(o.stdout.is_empty(), "{cmd}");
        let err = String::from_utf8(o.stderr).unwrap();
        assert_eq!(
            err,
            format!("rt-controller {cmd} moved: use `shield-workbench {cmd}`\n")
        );
    }
}

#[test]
fn the_help_names_the_service_commands_and_where_the_workbench_is() {
    let o = Command::new(env!("CARGO_BIN_EXE_rt-controller"))
        .arg("--help")
        .output()
        .unwrap();
    assert!(o.status.success());
    let help = String::from_utf8(o.stdout).unwrap();
    for c in ["run", "check-config", "config"] {
        assert!(help.contains(&format!("  {c} ")), "{c}: {help}");
    }
    assert!(!help.contains("  simulate "), "{help}");
    assert!(help.contains("`shield-workbench`"), "{help}");
}
