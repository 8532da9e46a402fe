//! The build's identity for `shield_build_info` on /metrics: the commit it was
//! built from ("unknown" outside a git checkout), as rt-controller's build script
//! sets it for the black box.

use std::path::Path;

fn main() {
    let id = std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".to_string());
    println!("cargo:rustc-env=SHIELD_BUILD_COMMIT={id}");
    // Rebuild when HEAD moves: HEAD itself, the branch it names and the
    // packed refs. Only files that exist (a missing one would make cargo
    // run this script, and rebuild the crate, on every build).
    let git = Path::new("../.git");
    let mut watch = vec![git.join("HEAD"), git.join("packed-refs")];
    if let Ok(head) = std::fs::read_to_string(git.join("HEAD"))
        && let Some(r) = head.trim().strip_prefix("ref: ")
    {
        watch.push(git.join(r));
    }
    for p in watch.iter().filter(|p| p.exists()) {
        println!("cargo:rerun-if-changed={}", p.display());
    }
    if !git.join("HEAD").exists() {
        println!("cargo:rerun-if-changed=build.rs");
    }
}
