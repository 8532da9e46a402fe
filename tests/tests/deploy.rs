//! The deployment files: the systemd units pass `systemd-analyze verify`,
//! `deploy/install.sh` / `deploy/uninstall.sh` lay out and remove the stack
//! in a temporary DESTDIR without overwriting a site's edited config, and the
//! monitoring in `deploy/grafana/` passes `promtool` (the alert rules, their
//! unit tests, and the dashboard's queries as PromQL).

use std::fs;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use system_tests::{bin, read_json, scratch, show, workspace_root};

const UNITS: [&str; 4] = [
    "rt-controller.service",
    "plant-emulator.service",
    "hmi-bridge.service",
    "shield-plc.target",
];
/// The three services and the offline workbench.
const BINS: [&str; 4] = [
    "rt-controller",
    "plant-emulator",
    "hmi-bridge",
    "shield-workbench",
];
const CONFIGS: [&str; 4] = ["site.toml", "controller.toml", "emulator.toml", "hmi.toml"];

fn deploy_dir() -> PathBuf {
    workspace_root().join("deploy")
}

/// `systemd-analyze`, or a failure that says how to get it.
fn systemd_analyze() -> Command {
    match Command::new("systemd-analyze").arg("--version").output() {
        Ok(out) if out.status.success() => Command::new("systemd-analyze"),
        Ok(out) => panic!("systemd-analyze --version failed:\n{}", show(&out)),
        Err(e) => panic!(
            "systemd-analyze not found ({e}); it is needed to verify deploy/*.service. \
             Install it (Debian: apt-get install systemd) and re-run"
        ),
    }
}

/// Run `systemd-analyze verify` on `units` (all in `dir`) and fail on a
/// non-zero exit or on any message about our units (unknown keys, bad
/// values and missing executables are only warnings for some versions).
fn verify_units(dir: &Path, units: &[&str]) {
    let mut cmd = systemd_analyze();
    // Our directory first, then the built-in search path (trailing ':'), so
    // references such as multi-user.target resolve.
    cmd.env("SYSTEMD_UNIT_PATH", format!("{}:", dir.display()))
        .env("SYSTEMD_LOG_COLOR", "0")
        .args(["verify", "--man=no"]);
    for u in units {
        cmd.arg(dir.join(u));
    }
    let out = cmd.output().expect("run systemd-analyze verify");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let ours: Vec<&str> = text
        .lines()
        .filter(|l| {
            l.contains(&*dir.to_string_lossy())
                || UNITS.iter().any(|u| l.contains(u))
                || BINS.iter().any(|b| l.contains(b))
        })
        .collect();
    assert!(
        out.status.success() && ours.is_empty(),
        "systemd-analyze verify complains about the units in {}:\n{}\n(all output: {})",
        dir.display(),
        ours.join("\n"),
        show(&out)
    );
}

/// Copy the units from `src` to `dst`, replacing `from` (a bin directory
/// prefix such as "/usr/local/bin/") with `to`.
fn copy_units_rewritten(src: &Path, dst: &Path, from: &str, to: &str) {
    fs::create_dir_all(dst).expect("unit dir");
    for u in UNITS {
        let text = fs::read_to_string(src.join(u)).unwrap_or_else(|e| panic!("{u}: {e}"));
        fs::write(dst.join(u), text.replace(from, to)).expect("write unit copy");
    }
}

fn is_executable(p: &Path) -> bool {
    fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

#[test]
fn units_pass_systemd_analyze_verify() {
    let dir = scratch("deploy-verify");
    // verify checks that ExecStart= executables exist; stand-ins suffice (the
    // real binaries are checked against the installed units below).
    let stubs = dir.join("bin");
    fs::create_dir_all(&stubs).expect("stub dir");
    for b in BINS {
        let p = stubs.join(b);
        fs::write(&p, "#!/bin/sh\nexit 0\n").expect("stub");
        fs::set_permissions(&p, fs::Permissions::from_mode(0o755)).expect("chmod stub");
    }
    let units = dir.join("units");
    copy_units_rewritten(
        &deploy_dir(),
        &units,
        "/usr/local/bin/",
        &format!("{}/", stubs.display()),
    );
    verify_units(&units, &UNITS);
}

#[test]
fn units_reference_the_installed_paths_and_say_why() {
    let d = deploy_dir();
    let ctl = fs::read_to_string(d.join("rt-controller.service")).expect("controller unit");
    for needle in [
        "Type=notify",
        "NotifyAccess=main",
        "WatchdogSec=",
        "Restart=on-failure",
        "ExecStartPre=/usr/local/bin/rt-controller check-config /etc/shield-plc/controller.toml",
        "ExecStart=/usr/local/bin/rt-controller run --config /etc/shield-plc/controller.toml --record-dir /var/lib/shield-plc/recordings",
        "LimitMEMLOCK=infinity",
        "PrivateTmp=yes",
        "Environment=SHIELD_IPC_ROOT_DIR=/run/shield-plc",
        "ReadWritePaths=/run/shield-plc /dev/shm",
        "User=shield-plc",
        "Environment=SHIELD_IPC_PREFIX=plc",
    ] {
        assert!(
            ctl.lines()
                .any(|l| l.trim() == needle || l.starts_with(needle)),
            "missing {needle:?}"
        );
    }
    // Every unit: each setting line is preceded (within its block) by a comment.
    for u in UNITS {
        let text = fs::read_to_string(d.join(u)).expect("unit");
        let mut commented = false;
        for (n, line) in text.lines().enumerate() {
            let l = line.trim();
            if l.is_empty() || l.starts_with('[') {
                commented = false;
            } else if l.starts_with('#') {
                commented = true;
            } else {
                assert!(
                    commented,
                    "{u}:{}: setting without a comment above it: {l}",
                    n + 1
                );
            }
        }
    }
    // Every unit shares the same iceoryx2 prefix and root directory, which is
    // not in /tmp, so /tmp is private; the tmpfiles entry creates the directory.
    for u in &UNITS[..3] {
        let text = fs::read_to_string(d.join(u)).expect("unit");
        for needle in [
            "Environment=SHIELD_IPC_PREFIX=plc",
            "Environment=SHIELD_IPC_ROOT_DIR=/run/shield-plc",
            "ReadWritePaths=/run/shield-plc /dev/shm",
            "PrivateTmp=yes",
            "RemoveIPC=no",
        ] {
            assert!(text.lines().any(|l| l == needle), "{u}: {needle}");
        }
        assert!(!text.contains("/tmp/iceoryx2"), "{u}: /tmp/iceoryx2");
    }
    let tmpfiles = fs::read_to_string(d.join("shield-plc.tmpfiles")).expect("tmpfiles");
    assert!(
        tmpfiles
            .lines()
            .any(|l| l == "d /run/shield-plc 0750 shield-plc shield-plc -"),
        "shield-plc.tmpfiles must create /run/shield-plc"
    );
    // The units' directory fits iceoryx2's socket paths under their prefix.
    assert_eq!(
        shield_protocol::check_root_dir("/run/shield-plc", "plc"),
        Ok(())
    );
}

#[test]
fn scripts_parse() {
    for s in ["install.sh", "uninstall.sh", "build-deb.sh"] {
        let p = deploy_dir().join(s);
        assert!(is_executable(&p), "{s} is not executable");
        let out = Command::new("bash")
            .arg("-n")
            .arg(&p)
            .output()
            .expect("bash -n");
        assert!(out.status.success(), "bash -n {s}:\n{}", show(&out));
        // shellcheck when present (not required).
        if let Ok(out) = Command::new("shellcheck").arg(&p).output() {
            assert!(out.status.success(), "shellcheck {s}:\n{}", show(&out));
        }
    }
    // The package's maintainer scripts run under /bin/sh (dash on Debian).
    for s in ["postinst", "prerm", "postrm"] {
        let p = deploy_dir().join("debian").join(s);
        assert!(is_executable(&p), "debian/{s} is not executable");
        let out = Command::new("sh")
            .arg("-n")
            .arg(&p)
            .output()
            .expect("sh -n");
        assert!(out.status.success(), "sh -n debian/{s}:\n{}", show(&out));
        if let Ok(out) = Command::new("shellcheck")
            .args(["-s", "sh"])
            .arg(&p)
            .output()
        {
            assert!(
                out.status.success(),
                "shellcheck debian/{s}:\n{}",
                show(&out)
            );
        }
    }
}

fn run_script(script: &str, args: &[&str], destdir: &Path, prefix: &str, bin_dir: &Path) -> Output {
    let out = Command::new("bash")
        .arg(deploy_dir().join(script))
        .args(args)
        .env("DESTDIR", destdir)
        .env("PREFIX", prefix)
        .env("SHIELD_BIN_DIR", bin_dir)
        .output()
        .unwrap_or_else(|e| panic!("run {script}: {e}"));
    assert!(
        out.status.success(),
        "{script} {args:?} failed:\n{}",
        show(&out)
    );
    out
}

#[test]
fn install_and_uninstall_into_destdir() {
    let built = bin("rt-controller");
    let bin_dir = built.parent().expect("bin dir").to_path_buf();
    let dir = scratch("deploy-install");
    let dest = dir.join("root");
    let prefix = "/opt/shield-plc";
    let shipped = |c: &str| {
        fs::read_to_string(workspace_root().join("config").join(c)).expect("shipped config")
    };

    let out = run_script("install.sh", &["--no-build"], &dest, prefix, &bin_dir);
    let log = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        log.contains("would create the system user"),
        "DESTDIR mode must not create users:\n{log}"
    );

    for b in BINS {
        let p = dest.join(format!("opt/shield-plc/bin/{b}"));
        assert!(
            is_executable(&p),
            "{} missing or not executable",
            p.display()
        );
        assert_eq!(
            fs::metadata(&p).expect("installed").len(),
            fs::metadata(bin_dir.join(b)).expect("built").len(),
            "{b} is not the built binary"
        );
    }
    let unit_dir = dest.join("etc/systemd/system");
    for u in UNITS {
        let text = fs::read_to_string(unit_dir.join(u)).unwrap_or_else(|e| panic!("{u}: {e}"));
        assert!(
            !text.contains("/usr/local/"),
            "{u}: paths not rewritten to PREFIX"
        );
    }
    let ctl = fs::read_to_string(unit_dir.join("rt-controller.service")).expect("unit");
    assert!(ctl.contains(
        "ExecStart=/opt/shield-plc/bin/rt-controller run --config /etc/shield-plc/controller.toml"
    ));
    // The installed units verify against the installed binaries.
    let staged = dir.join("verify");
    copy_units_rewritten(
        &unit_dir,
        &staged,
        "/opt/shield-plc/bin/",
        &format!("{}/opt/shield-plc/bin/", dest.display()),
    );
    verify_units(&staged, &UNITS);

    let conf = dest.join("etc/shield-plc");
    for c in CONFIGS {
        let text = fs::read_to_string(conf.join(c)).unwrap_or_else(|e| panic!("{c}: {e}"));
        assert_eq!(text, shipped(c), "{c} is not config/{c}");
    }
    assert!(conf.join("hmi.env").is_file(), "hmi.env template");
    let users = conf.join("users.toml");
    let mode = std::os::unix::fs::PermissionsExt::mode(
        &fs::metadata(&users).expect("users.toml").permissions(),
    );
    assert_eq!(mode & 0o777, 0o640, "users.toml mode");
    for f in [
        "etc/udev/rules.d/99-shield-plc-cpu-dma-latency.rules",
        "etc/tmpfiles.d/shield-plc.conf",
        "etc/security/limits.d/shield-plc.conf",
        "opt/shield-plc/share/doc/shield-plc/README.md",
    ] {
        assert!(dest.join(f).is_file(), "{f} missing");
    }

    // A site edit survives a re-install; the new default lands beside it.
    let edited = format!("{}\n# site edit\n", shipped("controller.toml"));
    fs::write(conf.join("controller.toml"), &edited).expect("edit");
    fs::write(conf.join("hmi.env"), "RUST_LOG=debug\n").expect("env");
    fs::write(&users, "# site accounts\n").expect("users");
    let out = run_script("install.sh", &["--no-build"], &dest, prefix, &bin_dir);
    let log = String::from_utf8_lossy(&out.stdout).to_string();
    assert_eq!(
        fs::read_to_string(conf.join("controller.toml")).expect("kept"),
        edited
    );
    assert_eq!(
        fs::read_to_string(conf.join("controller.toml.new")).expect(".new"),
        shipped("controller.toml")
    );
    assert!(
        log.contains("controller.toml.new"),
        "install.sh must say where the new default went:\n{log}"
    );
    assert!(
        !conf.join("emulator.toml.new").exists(),
        "unchanged configs get no .new"
    );
    assert_eq!(
        fs::read_to_string(conf.join("hmi.env")).expect("env"),
        "RUST_LOG=debug\n"
    );
    assert_eq!(
        fs::read_to_string(&users).expect("users"),
        "# site accounts\n",
        "install.sh must keep the site's accounts"
    );

    // Uninstall keeps the site's configs; --purge removes them.
    run_script("uninstall.sh", &[], &dest, prefix, &bin_dir);
    for b in BINS {
        assert!(
            !dest.join(format!("opt/shield-plc/bin/{b}")).exists(),
            "{b} left behind"
        );
    }
    for u in UNITS {
        assert!(!unit_dir.join(u).exists(), "{u} left behind");
    }
    assert!(
        !dest
            .join("etc/udev/rules.d/99-shield-plc-cpu-dma-latency.rules")
            .exists()
    );
    assert!(!dest.join("etc/tmpfiles.d/shield-plc.conf").exists());
    assert_eq!(
        fs::read_to_string(conf.join("controller.toml")).expect("kept"),
        edited
    );
    run_script("uninstall.sh", &["--purge"], &dest, prefix, &bin_dir);
    assert!(!conf.exists(), "--purge must remove etc/shield-plc");
}

/// `promtool`, or a failure that says how to get it.
fn promtool() -> Command {
    match Command::new("promtool").arg("--version").output() {
        Ok(out) if out.status.success() => Command::new("promtool"),
        Ok(out) => panic!("promtool --version failed:\n{}", show(&out)),
        Err(e) => panic!(
            "promtool not found ({e}); it is needed to check deploy/grafana/shield-alerts.yml. \
             Install it (Debian: apt-get install prometheus, as .ci/run does) and re-run"
        ),
    }
}

/// Run `promtool ARGS` and fail with its output unless it succeeds.
fn promtool_ok(args: &[&str]) -> String {
    let out = promtool().args(args).output().expect("run promtool");
    assert!(
        out.status.success(),
        "promtool {} failed:\n{}",
        args.join(" "),
        show(&out)
    );
    show(&out)
}

fn grafana_file(name: &str) -> String {
    deploy_dir()
        .join("grafana")
        .join(name)
        .to_string_lossy()
        .into_owned()
}

#[test]
fn alert_rules_pass_promtool_check_rules() {
    let out = promtool_ok(&["check", "rules", &grafana_file("shield-alerts.yml")]);
    assert!(out.contains("SUCCESS"), "{out}");
}

#[test]
fn alert_rules_pass_their_promtool_unit_tests() {
    let out = promtool_ok(&["test", "rules", &grafana_file("shield-alerts.test.yml")]);
    assert!(out.contains("SUCCESS"), "{out}");
}

/// Every target expression of the dashboard, with Grafana's variables replaced,
/// parses as PromQL: `promtool check rules` on a rule file of one recording rule
/// per target.
#[test]
fn dashboard_queries_are_promql() {
    fn targets(v: &serde_json::Value, out: &mut Vec<(String, String)>) {
        for p in v["panels"].as_array().into_iter().flatten() {
            for t in p["targets"].as_array().into_iter().flatten() {
                let expr = t["expr"].as_str().unwrap_or_default().to_owned();
                out.push((format!("{} {}", p["title"], t["refId"]), expr));
            }
            targets(p, out);
        }
    }
    let dashboard = read_json(Path::new(&grafana_file("shield-thrust.json")));
    let mut exprs = Vec::new();
    targets(&dashboard, &mut exprs);
    assert!(exprs.len() >= 20, "{} targets", exprs.len());
    let mut rules = String::from("groups:\n  - name: dashboard\n    rules:\n");
    for (n, (what, expr)) in exprs.iter().enumerate() {
        assert!(!expr.trim().is_empty(), "{what}: empty expr");
        let promql = expr
            .replace("$__rate_interval", "1m")
            .replace("$__interval", "1m")
            .replace("$__range", "1h")
            .replace("$job", ".*")
            .replace("$instance", ".*");
        assert!(!promql.contains('$'), "{what}: unknown variable in {expr}");
        rules.push_str(&format!(
            "      # {}\n      - record: dashboard:target_{n}\n        expr: {}\n",
            what.replace('\n', " "),
            serde_json::Value::String(promql)
        ));
    }
    let dir = scratch("deploy-dashboard-promql");
    let file = dir.join("dashboard-rules.yml");
    fs::write(&file, &rules).expect("write rule file");
    promtool_ok(&["check", "rules", &file.to_string_lossy()]);
}
