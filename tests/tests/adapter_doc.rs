//! docs/ADAPTER.md's adapter, as a reader copies it: its manifest and its `main.rs` taken
//! from the page, written as a crate of its own outside the workspace (path dependencies
//! on this checkout), built, and run against `rt-controller run` started as
//! `deploy/rt-controller.service` starts it (the root directory and the prefix from the
//! environment, `--config` and `--record-dir`). Bad configuration ends with exit code 2;
//! against the controller the adapter agrees on the link parameters, has its commands
//! applied, and stops in order on SIGTERM.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use system_tests::{Proc, bin, exclusive, scratch, unique_prefix, wait_for, workspace_root};

/// The fenced block of `page` whose info string is `lang name`.
fn block(page: &str, lang: &str, name: &str) -> String {
    let fence = format!("```{lang} {name}\n");
    let start = page
        .find(&fence)
        .unwrap_or_else(|| panic!("docs/ADAPTER.md has no block {fence:?}"))
        + fence.len();
    let len = page[start..].find("\n```").expect("an unterminated block") + 1;
    page[start..start + len].to_owned()
}

/// The adapter of the page, built; returns its binary.
fn build_adapter(root: &Path) -> PathBuf {
    let page = std::fs::read_to_string(root.join("docs/ADAPTER.md")).unwrap();
    let manifest = block(&page, "toml", "adapter-acme/Cargo.toml");
    let main = block(&page, "rust", "adapter-acme/src/main.rs");
    assert!(manifest.contains("path = \"../shield-plc/crates/plant-link\""));
    let dir = std::env::temp_dir().join(format!("adapter-doc-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("src")).unwrap();
    let manifest = manifest.replace("../shield-plc/", &format!("{}/", root.display()));
    std::fs::write(dir.join("Cargo.toml"), format!("{manifest}\n[workspace]\n")).unwrap();
    std::fs::write(dir.join("src/main.rs"), main).unwrap();
    // The workspace's versions, so the build needs nothing new from the registry.
    std::fs::copy(root.join("Cargo.lock"), dir.join("Cargo.lock")).unwrap();
    let target = root.join("target/adapter-doc");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .current_dir(&dir)
        .env("CARGO_TARGET_DIR", &target)
        .args(["build", "--offline", "--quiet"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "the adapter of docs/ADAPTER.md does not build:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
    target.join("debug/adapter-acme")
}

fn stderr_of(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(format!("{name}.stderr"))).unwrap_or_default()
}

#[test]
fn the_adapter_of_the_page_builds_refuses_bad_configuration_and_runs_the_controller() {
    let root = workspace_root();
    let adapter = build_adapter(&root);
    let dir = scratch("adapterdoc");
    let config = root.join("config/default.toml");
    let config = config.to_str().unwrap();

    // Bad usage and bad configuration: one line, exit 2.
    let bad = dir.join("bad.toml");
    let base = std::fs::read_to_string(config).unwrap();
    let line = base
        .lines()
        .find(|l| l.starts_with("safe_thrust_n = "))
        .expect("emulator.safe_thrust_n in the shipped file");
    std::fs::write(&bad, base.replacen(line, "safe_thrust_n = 2.0e7", 1)).unwrap();
    for (what, args) in [
        ("no arguments", vec![]),
        (
            "a missing file",
            vec!["--config", "/nonexistent/adapter.toml"],
        ),
        (
            "a safe thrust above P_max",
            vec!["--config", bad.to_str().unwrap()],
        ),
    ] {
        let out = Command::new(&adapter).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{what}: {err}");
        assert_eq!(err.lines().count(), 1, "{what}: {err}");
        assert!(err.starts_with("adapter-acme: "), "{what}: {err}");
    }

    // As the installed units run: one root directory, one prefix, from the environment.
    let _rt = exclusive();
    let root_dir = std::env::temp_dir().join(format!("sadoc{}", std::process::id()));
    std::fs::create_dir_all(&root_dir).unwrap();
    let prefix = unique_prefix("adapterdoc");
    let env = [
        ("SHIELD_IPC_ROOT_DIR", root_dir.to_str().unwrap()),
        ("SHIELD_IPC_PREFIX", prefix.as_str()),
        ("RUST_LOG", "info"),
    ];
    let recordings = dir.join("recordings");
    let mut ctl = Proc::start(
        "rt-controller",
        &bin("rt-controller"),
        &[
            "run",
            "--config",
            config,
            "--record-dir",
            recordings.to_str().unwrap(),
        ],
        &env,
        &dir,
    );
    let mut acme = Proc::start("adapter-acme", &adapter, &["--config", config], &env, &dir);
    let agreed = wait_for(Duration::from_secs(60), || {
        stderr_of(&dir, "adapter-acme")
            .contains("link parameters agree")
            .then_some(())
    });
    assert!(
        agreed.is_some(),
        "adapter: {}\ncontroller: {}",
        stderr_of(&dir, "adapter-acme"),
        stderr_of(&dir, "rt-controller")
    );
    std::thread::sleep(Duration::from_secs(2));
    acme.signal(libc::SIGTERM);
    let status = acme.wait_timeout(Duration::from_secs(10));
    let log = stderr_of(&dir, "adapter-acme");
    assert_eq!(status.and_then(|s| s.code()), Some(0), "{log}");
    let applied: u64 = log
        .lines()
        .find_map(|l| {
            let (_, rest) = l.split_once("measurements published, ")?;
            rest.split_once(" commands applied")?.0.parse().ok()
        })
        .unwrap_or_else(|| panic!("no summary line: {log}"));
    assert!(applied > 500, "{applied} commands applied in 2 s: {log}");
    ctl.signal(libc::SIGTERM);
    let status = ctl.wait_timeout(Duration::from_secs(10));
    assert_eq!(
        status.and_then(|s| s.code()),
        Some(0),
        "{}",
        stderr_of(&dir, "rt-controller")
    );
    let _ = std::fs::remove_dir_all(&root_dir);
}
