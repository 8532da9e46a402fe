//! The Debian package on this machine: `deploy/build-deb.sh` builds it from the
//! release binaries, lintian finds no error in it (and no warning that
//! deploy/README.md does not list), `apt-get install ./shield-plc_*.deb`
//! installs it, its files, units, user, directories and conffiles are checked,
//! the installed stack runs as the units run it (user, command lines and
//! environment taken from the installed units, iceoryx2 under /run/shield-plc),
//! and `dpkg --purge` leaves nothing behind.
//!
//! Needs root and changes the system (a user, /etc, /usr): `#[ignore]`, run by
//! CI as root with the other ignored tests (`-p system-tests -- --ignored`), or
//! alone with `cargo test --release -p system-tests --test package -- --ignored`.
//! With `SHIELD_DEB=path/to.deb` (as .ci/run sets it) it tests that package
//! instead of building one.
//! It fails, saying what to install, when a tool is missing, and refuses to
//! run where shield-plc is installed already (a purge would remove it).

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::collections::HashMap;
use std::fs;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use system_tests::fake::free_port;
use system_tests::hmi::http_get;
use system_tests::{Proc, bin, exclusive, scratch, show, wait_for, workspace_root};

const PKG: &str = "shield-plc";
const USER: &str = "shield-plc";
/// The three services and the offline workbench.
const BINS: [&str; 4] = [
    "rt-controller",
    "plant-emulator",
    "hmi-bridge",
    "shield-workbench",
];
const UNITS: [&str; 4] = [
    "rt-controller.service",
    "plant-emulator.service",
    "hmi-bridge.service",
    "shield-plc.target",
];
const UNIT_DIR: &str = "/usr/lib/systemd/system";
const RUN_DIR: &str = "/run/shield-plc";
const STATE_DIR: &str = "/var/lib/shield-plc";
const CONF_DIR: &str = "/etc/shield-plc";

fn run(program: &str, args: &[&str]) -> Output {
    Command::new(program)
        .args(args)
        .env("DEBIAN_FRONTEND", "noninteractive")
        .output()
        .unwrap_or_else(|e| panic!("cannot run {program}: {e}"))
}

fn run_ok(program: &str, args: &[&str]) -> String {
    let out = run(program, args);
    assert!(
        out.status.success(),
        "{program} {args:?} failed:\n{}",
        show(&out)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Fail, naming the package to install, when `tool` is not on this machine.
fn require(tool: &str, debian_package: &str) {
    let found = std::env::var_os("PATH").is_some_and(|paths| {
        std::env::split_paths(&paths)
            .any(|d| fs::metadata(d.join(tool)).is_ok_and(|m| m.is_file() && m.mode() & 0o111 != 0))
    });
    assert!(
        found,
        "{tool} not found: this test needs it (Debian: apt-get install {debian_package}); \
         .ci/run installs it"
    );
}

fn installed() -> bool {
    let out = run("dpkg-query", &["-W", "-f=${db:Status-Status}", PKG]);
    out.status.success() && String::from_utf8_lossy(&out.stdout).trim() != "not-installed"
}

fn getent(db: &str, key: &str) -> Option<String> {
    let out = run("getent", &[db, key]);
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

/// Purges the package if a failed check left it installed, so that a failure
/// does not leave the machine changed.
struct PurgeOnDrop;

impl Drop for PurgeOnDrop {
    fn drop(&mut self) {
        if installed() {
            let _ = run("dpkg", &["--purge", PKG]);
        }
    }
}

/// `KEY=value` settings and command lines of an installed unit.
#[derive(Debug, Default)]
struct Unit {
    exec_start: Vec<String>,
    environment: HashMap<String, String>,
    user: String,
}

fn parse_unit(path: &Path) -> Unit {
    let text = fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut u = Unit::default();
    for line in text.lines() {
        if let Some(v) = line.strip_prefix("ExecStart=") {
            u.exec_start = v.split_whitespace().map(str::to_owned).collect();
        } else if let Some(v) = line.strip_prefix("Environment=") {
            let (k, v) = v.split_once('=').expect("Environment=KEY=value");
            u.environment.insert(k.to_owned(), v.to_owned());
        } else if let Some(v) = line.strip_prefix("User=") {
            v.clone_into(&mut u.user);
        }
    }
    assert!(
        !u.exec_start.is_empty(),
        "{}: no ExecStart=",
        path.display()
    );
    u
}

fn id_of(db: &str, name: &str) -> u32 {
    let entry = getent(db, name).unwrap_or_else(|| panic!("no {db} entry {name}"));
    entry.split(':').nth(2).unwrap().parse().unwrap()
}

/// Start the process of an installed unit the way systemd would (its user,
/// command line and Environment=), plus `extra` arguments and environment.
fn start_unit(unit: &str, extra_args: &[&str], extra_env: &[(&str, &str)], logs: &Path) -> Proc {
    let u = parse_unit(&Path::new(UNIT_DIR).join(unit));
    assert_eq!(u.user, USER, "{unit}: User=");
    let mut env: Vec<(&str, &str)> = u
        .environment
        .iter()
        .map(|(k, v)| (k.as_str(), v.as_str()))
        .collect();
    env.extend_from_slice(extra_env);
    let mut args: Vec<&str> = u.exec_start[1..].iter().map(String::as_str).collect();
    args.extend_from_slice(extra_args);
    let program = PathBuf::from(&u.exec_start[0]);
    // The unit's account (std's CommandExt::uid/gid also drop root's groups).
    let mut cmd = Command::new(&program);
    cmd.args(&args)
        .env_clear()
        .env("PATH", "/usr/bin:/bin")
        .uid(id_of("passwd", USER))
        .gid(id_of("group", USER))
        .current_dir("/")
        .stdin(std::process::Stdio::null());
    for (k, v) in &env {
        cmd.env(k, v);
    }
    let name = unit.trim_end_matches(".service");
    cmd.stdout(fs::File::create(logs.join(format!("{name}.stdout"))).unwrap())
        .stderr(fs::File::create(logs.join(format!("{name}.stderr"))).unwrap());
    Proc {
        child: cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", program.display())),
        name: name.to_owned(),
    }
}

/// Files (not directories) whose name contains `needle`, under `dir`, recursively.
fn files_named(dir: &Path, needle: &str) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let Ok(entries) = fs::read_dir(dir) else {
        return found;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() && !p.is_symlink() {
            found.extend(files_named(&p, needle));
        } else if e.file_name().to_string_lossy().contains(needle) {
            found.push(p);
        }
    }
    found
}

fn mode_owner_group(path: &str) -> (u32, String, String) {
    let out = run_ok("stat", &["-c", "%a %U %G", path]);
    let mut it = out.split_whitespace();
    let mode = u32::from_str_radix(it.next().unwrap(), 8).unwrap();
    (
        mode,
        it.next().unwrap().to_owned(),
        it.next().unwrap().to_owned(),
    )
}

/// The lintian tags deploy/README.md accepts: each must be named there with its reason.
fn check_lintian(deb: &Path) {
    let out = run("lintian", &["--pedantic", deb.to_str().unwrap()]);
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    eprintln!("lintian --pedantic {}:\n{text}", deb.display());
    let errors: Vec<&str> = text.lines().filter(|l| l.starts_with("E: ")).collect();
    assert!(
        errors.is_empty(),
        "lintian reports errors:\n{}",
        errors.join("\n")
    );
    assert!(out.status.success(), "lintian failed:\n{}", show(&out));
    let readme = fs::read_to_string(workspace_root().join("deploy/README.md")).unwrap();
    for l in text
        .lines()
        .filter(|l| l.starts_with("W: ") || l.starts_with("P: ") || l.starts_with("I: "))
    {
        let tag = l.split_whitespace().nth(2).unwrap_or_default();
        assert!(
            readme.contains(&format!("`{tag}`")),
            "lintian reports {tag:?}, which deploy/README.md does not list with a reason: {l}"
        );
    }
}

#[test]
#[ignore = "needs root, dpkg-dev and lintian; installs and purges the shield-plc package on this machine (CI runs it as root)"]
fn package_builds_passes_lintian_installs_runs_and_purges_clean() {
    // SAFETY: geteuid has no preconditions.
    assert_eq!(
        unsafe { libc::geteuid() },
        0,
        "this test installs a package: run it as root"
    );
    for (tool, pkg) in [
        ("dpkg", "dpkg"),
        ("dpkg-deb", "dpkg"),
        ("dpkg-shlibdeps", "dpkg-dev"),
        ("apt-get", "apt"),
        ("lintian", "lintian"),
        ("systemd-analyze", "systemd"),
        ("systemd-sysusers", "systemd"),
        ("systemd-tmpfiles", "systemd"),
        ("strip", "binutils"),
    ] {
        require(tool, pkg);
    }
    assert!(
        !installed() && getent("passwd", USER).is_none() && !Path::new(CONF_DIR).exists(),
        "{PKG} (or its user, or {CONF_DIR}) is already on this machine; this test would \
         purge it. Remove it first (dpkg --purge {PKG} / deploy/uninstall.sh --purge)"
    );

    // --- build (unless .ci/run built it: SHIELD_DEB) and lint -------------------
    let dir = scratch("package");
    let deb = match std::env::var_os("SHIELD_DEB") {
        // Relative to the workspace (cargo runs this test in tests/).
        Some(p) => workspace_root().join(p),
        None => {
            let bin_dir = bin("rt-controller").parent().unwrap().to_path_buf();
            let out = Command::new("bash")
                .arg(workspace_root().join("deploy/build-deb.sh"))
                .args(["--no-build", "--out"])
                .arg(&dir)
                .env("SHIELD_BIN_DIR", &bin_dir)
                .output()
                .unwrap();
            assert!(out.status.success(), "build-deb.sh failed:\n{}", show(&out));
            fs::read_dir(&dir)
                .unwrap()
                .flatten()
                .map(|e| e.path())
                .find(|p| p.extension().is_some_and(|x| x == "deb"))
                .expect("build-deb.sh made no .deb")
        }
    };
    let deb = fs::canonicalize(&deb).unwrap_or_else(|e| panic!("{}: {e}", deb.display()));
    eprintln!(
        "{}: {} bytes",
        deb.display(),
        fs::metadata(&deb).unwrap().len()
    );
    check_lintian(&deb);

    // --- install as documented --------------------------------------------------
    let _purge = PurgeOnDrop;
    run_ok(
        "apt-get",
        &[
            "install",
            "-y",
            "--no-install-recommends",
            deb.to_str().unwrap(),
        ],
    );
    assert!(installed(), "apt-get install did not install {PKG}");
    let listed: Vec<String> = run_ok("dpkg-query", &["-L", PKG])
        .lines()
        .map(str::to_owned)
        .collect();

    for b in BINS {
        let p = format!("/usr/bin/{b}");
        let m = fs::metadata(&p).unwrap_or_else(|e| panic!("{p}: {e}"));
        assert!(m.permissions().mode() & 0o111 != 0, "{p} not executable");
        assert!(listed.contains(&p), "{p} not in dpkg -L");
        let man = format!("/usr/share/man/man1/{b}.1.gz");
        assert!(Path::new(&man).is_file(), "{man} missing");
    }
    for f in [
        "/usr/lib/sysusers.d/shield-plc.conf",
        "/usr/lib/tmpfiles.d/shield-plc.conf",
        "/usr/lib/udev/rules.d/99-shield-plc-cpu-dma-latency.rules",
        "/etc/security/limits.d/shield-plc.conf",
        "/usr/share/doc/shield-plc/README.md",
        "/usr/share/doc/shield-plc/deploy.md",
        "/usr/share/doc/shield-plc/config.md",
        "/usr/share/doc/shield-plc/copyright",
        "/usr/share/doc/shield-plc/changelog.Debian.gz",
        "/usr/share/doc/shield-plc/examples/nginx/shield-hmi.conf",
        "/usr/share/doc/shield-plc/examples/nftables/shield-hmi.nft",
    ] {
        assert!(Path::new(f).is_file(), "{f} missing");
    }

    // Conffiles: every file under /etc, readable by the group only.
    let conffiles = run_ok("dpkg-query", &["-W", "-f=${Conffiles}\\n", PKG]);
    let configs: Vec<String> = if workspace_root().join("config/site.toml").is_file() {
        ["site", "controller", "emulator", "hmi"]
            .map(|c| format!("{CONF_DIR}/{c}.toml"))
            .to_vec()
    } else {
        ["controller", "emulator", "hmi"]
            .map(|c| format!("{CONF_DIR}/{c}.toml"))
            .to_vec()
    };
    for c in configs.iter().map(String::as_str).chain([
        "/etc/shield-plc/hmi.env",
        "/etc/security/limits.d/shield-plc.conf",
    ]) {
        assert!(
            conffiles
                .lines()
                .any(|l| l.split_whitespace().next() == Some(c)),
            "{c} is not a conffile:\n{conffiles}"
        );
    }
    for c in configs
        .iter()
        .map(String::as_str)
        .chain(["/etc/shield-plc/hmi.env"])
    {
        assert_eq!(
            mode_owner_group(c),
            (0o640, "root".into(), USER.into()),
            "{c}: mode, owner, group"
        );
    }
    assert_eq!(
        mode_owner_group(CONF_DIR),
        (0o750, "root".into(), USER.into()),
        "{CONF_DIR}"
    );

    // The user from sysusers.d, the directories from tmpfiles.d.
    let pw = getent("passwd", USER).expect("the postinst creates the service user");
    let fields: Vec<&str> = pw.split(':').collect();
    assert_eq!(fields[5], STATE_DIR, "home: {pw}");
    assert_eq!(fields[6], "/usr/sbin/nologin", "shell: {pw}");
    assert!(id_of("passwd", USER) < 1000, "not a system user: {pw}");
    assert!(getent("group", USER).is_some(), "group {USER}");
    for d in [RUN_DIR, STATE_DIR] {
        assert_eq!(
            mode_owner_group(d),
            (0o750, USER.into(), USER.into()),
            "{d}"
        );
    }

    // Units: where systemd looks, pointing at /usr/bin, verified, not enabled.
    let mut verify = Command::new("systemd-analyze");
    verify
        .env("SYSTEMD_LOG_COLOR", "0")
        .args(["verify", "--man=no"]);
    for u in UNITS {
        let p = format!("{UNIT_DIR}/{u}");
        let text = fs::read_to_string(&p).unwrap_or_else(|e| panic!("{p}: {e}"));
        for l in text.lines().filter(|l| !l.starts_with('#')) {
            assert!(!l.contains("/usr/local/"), "{p}: {l}");
        }
        if u.ends_with(".service") {
            for needle in [
                "PrivateTmp=yes",
                "Environment=SHIELD_IPC_ROOT_DIR=/run/shield-plc",
                "Environment=SHIELD_IPC_PREFIX=plc",
                "ReadWritePaths=/run/shield-plc /dev/shm",
                "ExecStart=/usr/bin/",
            ] {
                assert!(text.lines().any(|l| l.starts_with(needle)), "{p}: {needle}");
            }
        }
        verify.arg(&p);
    }
    let out = verify.output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    let ours: Vec<&str> = text
        .lines()
        .filter(|l| UNITS.iter().any(|u| l.contains(u)) || BINS.iter().any(|b| l.contains(b)))
        .collect();
    assert!(
        out.status.success() && ours.is_empty(),
        "systemd-analyze verify on the installed units:\n{}",
        show(&out)
    );
    let enabled = files_named(Path::new("/etc/systemd/system"), "shield-plc")
        .into_iter()
        .chain(files_named(
            Path::new("/etc/systemd/system"),
            "rt-controller",
        ))
        .collect::<Vec<_>>();
    assert!(
        enabled.is_empty(),
        "the package must not enable units: {enabled:?}"
    );

    // --- the installed stack, as the units run it --------------------------------
    // The preflight as ExecStartPre= runs it: the service user reads the conffile.
    // A production build has no test hooks (`run --debug-stall` is the rt-controller
    // feature `test-hooks`, which only the system tests' build turns on). .ci/run
    // packages a production build; a package made here from the tests' own binaries
    // has the hook, so the check needs SHIELD_DEB.
    if std::env::var_os("SHIELD_DEB").is_some() {
        let out = run(
            "/usr/bin/rt-controller",
            &["run", "--debug-stall", "1", "1"],
        );
        assert!(
            out.status.code() == Some(2)
                && String::from_utf8_lossy(&out.stderr)
                    .contains("unexpected argument '--debug-stall'"),
            "the packaged rt-controller accepts a test hook:\n{}",
            show(&out)
        );
    } else {
        eprintln!("package of the tests' own binaries: the test-hook check needs SHIELD_DEB");
    }
    let u = parse_unit(Path::new(UNIT_DIR).join("rt-controller.service").as_path());
    let out = Command::new("/usr/bin/rt-controller")
        .args(["check-config", "/etc/shield-plc/controller.toml"])
        .uid(id_of("passwd", USER))
        .gid(id_of("group", USER))
        .envs(&u.environment)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "check-config as {USER}:\n{}",
        show(&out)
    );
    // The offline commands are the packaged workbench's; the service names it.
    let out = run(
        "/usr/bin/shield-workbench",
        &["sample-scenario", "--index", "3"],
    );
    assert!(
        out.status.success() && String::from_utf8_lossy(&out.stdout).starts_with("# scenario 3 "),
        "shield-workbench sample-scenario:\n{}",
        show(&out)
    );
    let out = run("/usr/bin/rt-controller", &["simulate", "--out", "unused"]);
    assert!(
        out.status.code() == Some(2)
            && String::from_utf8_lossy(&out.stderr).contains("use `shield-workbench simulate`"),
        "rt-controller simulate:\n{}",
        show(&out)
    );

    let logs = dir.join("stack");
    fs::create_dir_all(&logs).unwrap();
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let status = {
        let _one_cycle = exclusive();
        let mut emulator = start_unit("plant-emulator.service", &[], &[], &logs);
        let mut controller = start_unit("rt-controller.service", &[], &[], &logs);
        let mut hmi = start_unit(
            "hmi-bridge.service",
            &["--listen", &listen],
            &[("SHIELD_HMI_TOKEN", "")],
            &logs,
        );
        let status = wait_for(Duration::from_secs(30), || {
            let (code, body) = http_get(port, "/api/status")?;
            let v: serde_json::Value = serde_json::from_str(&body).ok()?;
            (code == 200 && v["connected"] == true && v["telemetry"]["safe"] == false).then_some(v)
        });
        let sockets = files_named(Path::new(RUN_DIR), ".event");
        let services = files_named(&Path::new(RUN_DIR).join("services"), "shield_plc_");
        let nodes = files_named(&Path::new(RUN_DIR).join("nodes"), "shield_plc_");
        let in_tmp = files_named(Path::new("/tmp/iceoryx2"), "shield_plc_");
        for p in [&mut hmi, &mut controller, &mut emulator] {
            p.signal(libc::SIGTERM);
            let s = p.wait_timeout(Duration::from_secs(10));
            assert!(
                s.is_some_and(|s| s.success()),
                "{} did not stop cleanly on SIGTERM: {s:?} (logs in {})",
                p.name,
                logs.display()
            );
        }
        assert!(
            !sockets.is_empty() && !services.is_empty() && !nodes.is_empty(),
            "iceoryx2 files under {RUN_DIR}: sockets {sockets:?}, services {services:?}, \
             nodes {nodes:?}"
        );
        assert!(in_tmp.is_empty(), "iceoryx2 files in /tmp: {in_tmp:?}");
        status
    };
    assert!(
        status.is_some(),
        "the installed stack did not come up (HMI connected, law running) within 30 s; \
         logs in {}",
        logs.display()
    );

    // --- purge: nothing left ------------------------------------------------------
    run_ok("dpkg", &["--purge", PKG]);
    assert!(!installed(), "{PKG} still installed after the purge");
    let left: Vec<&String> = listed
        .iter()
        .filter(|p| {
            let p = Path::new(p);
            // Directories of the base system (/usr/bin, ...) stay, ours go.
            p.is_file() || p.is_symlink() || (p.is_dir() && p.to_string_lossy().contains(PKG))
        })
        .collect();
    assert!(left.is_empty(), "left behind by the purge: {left:?}");
    for d in [CONF_DIR, RUN_DIR, STATE_DIR] {
        assert!(!Path::new(d).exists(), "{d} left behind by the purge");
    }
    assert!(getent("passwd", USER).is_none(), "user {USER} left behind");
    assert!(getent("group", USER).is_none(), "group {USER} left behind");
    let shm = files_named(Path::new("/dev/shm"), "shield_plc_");
    assert!(shm.is_empty(), "shared memory left behind: {shm:?}");
    let overrides = run_ok("dpkg-statoverride", &["--list"]);
    assert!(
        !overrides.contains(CONF_DIR),
        "statoverrides left behind:\n{overrides}"
    );
    for dir in [
        "/etc/systemd/system",
        "/var/lib/systemd/deb-systemd-helper-enabled",
        "/var/lib/systemd/deb-systemd-helper-masked",
    ] {
        for u in UNITS {
            let f = files_named(Path::new(dir), u);
            assert!(f.is_empty(), "left behind in {dir}: {f:?}");
        }
    }
}
