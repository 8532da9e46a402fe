#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The service links what it runs: no plotting, progress-bar or figure
//! crate (those are the workbench's), whatever the workspace builds.

use std::process::Command;

#[test]
fn the_service_links_no_plotting_or_progress_bar_crate() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .args([
            "tree",
            "--offline",
            "-p",
            "rt-controller",
            "-e",
            "normal",
            "--prefix",
            "none",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let tree = String::from_utf8(out.stdout).unwrap();
    assert!(tree.contains("shield-program"), "{tree}");
    for name in [
        "plotters",
        "indicatif",
        "image ",
        "ab_glyph",
        "shield-workbench",
    ] {
        assert!(
            !tree.lines().any(|l| l.starts_with(name)),
            "rt-controller links {name}:\n{tree}"
        );
    }
}
