//! One build of every dependency: the test build (`cargo test --workspace`, the
//! README's command), the binaries' build (`cargo build --workspace --bins`:
//! ./run-stack and the system tests' [`system_tests::bin`]) and the package's
//! build (deploy/build-deb.sh's `cargo build -p ...`) resolve every dependency
//! with the same features, so none of them compiles iceoryx2 or async-opcua
//! again after another and none replaces another's binaries. The features are
//! unified by crates/workspace-hack (its Cargo.toml says why); this test names
//! what to add there when a dependency change breaks it. `cargo tree` resolves
//! features as a build would (without `-e dev`, as a build of binaries does), and
//! builds nothing.

use std::collections::{BTreeMap, BTreeSet};

use system_tests::{cargo_as_from_a_shell, workspace_root};

/// Package (name, version, source) -> the feature sets it is built with (one per
/// platform it is built for: the target, and the host for build scripts and
/// proc macros).
type Resolution = BTreeMap<String, BTreeSet<String>>;

fn resolve(args: &[&str]) -> Resolution {
    let out = cargo_as_from_a_shell()
        .arg("tree")
        .args(args)
        .args(["--locked", "--prefix", "none", "--format", "{p}|{f}"])
        .output()
        .expect("cargo tree");
    assert!(
        out.status.success(),
        "cargo tree {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut r = Resolution::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let line = line.trim_end_matches(" (*)").replace(" (proc-macro)", "");
        if let Some((pkg, features)) = line.rsplit_once('|') {
            r.entry(pkg.to_string())
                .or_default()
                .insert(features.to_string());
        }
    }
    assert!(!r.is_empty(), "cargo tree {args:?} listed nothing");
    r
}

/// Every package of `build` whose features differ from the test build's.
fn differences(build: &Resolution, test: &Resolution, allowed: &[&str]) -> Vec<String> {
    build
        .iter()
        .filter(|(pkg, _)| !allowed.iter().any(|a| pkg.starts_with(a)))
        .filter(|(pkg, features)| test.get(*pkg) != Some(features))
        .map(|(pkg, features)| {
            format!(
                "{pkg}: built with {features:?}, by the test build with {:?}",
                test.get(pkg)
            )
        })
        .collect()
}

/// The packages deploy/build-deb.sh builds (its `cargo build --release ... -p NAME` line).
fn packaged() -> Vec<String> {
    let script = std::fs::read_to_string(workspace_root().join("deploy/build-deb.sh"))
        .expect("deploy/build-deb.sh");
    let line = script
        .lines()
        .find(|l| l.contains("build --release") && !l.contains("say "))
        .expect("build-deb.sh has no `cargo build --release` line");
    let words: Vec<&str> = line.split_whitespace().collect();
    let names: Vec<String> = words
        .windows(2)
        .filter(|w| w[0] == "-p")
        .map(|w| w[1].trim_end_matches(')').to_string())
        .collect();
    assert!(!names.is_empty(), "no -p NAME in {line:?}");
    names
}

#[test]
fn the_binaries_and_the_package_build_what_the_test_build_built() {
    let test = resolve(&["--workspace", "-e", "normal,build,dev"]);
    let bins = resolve(&["--workspace", "-e", "normal,build"]);
    let diff = differences(&bins, &test, &[]);
    assert!(
        diff.is_empty(),
        "`cargo build --workspace --bins` would compile these again after `cargo test \
         --workspace` (add their features to crates/workspace-hack/Cargo.toml):\n{}",
        diff.join("\n")
    );

    let mut args = vec!["-e".to_string(), "normal,build".to_string()];
    for p in packaged() {
        args.push("-p".into());
        args.push(p);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let package = resolve(&args);
    // The package's rt-controller is built without `test-hooks` (the system tests'
    // feature), by design: only that crate and the binaries are compiled again.
    let diff = differences(&package, &test, &["rt-controller "]);
    assert!(
        diff.is_empty(),
        "deploy/build-deb.sh's build would compile these again after the test build \
         (add their features to crates/workspace-hack/Cargo.toml, or the missing \
         package to its -p list):\n{}",
        diff.join("\n")
    );
}
