//! The README's quick start as a new user meets it: the run command of README.md
//! (the `sh` block after "Run the whole stack"), exactly as written, run by `bash -c`
//! from the repository root in a process group of its own, as a terminal runs a
//! command; once the HMI answers and the law is active, SIGINT to the whole group, as
//! a terminal's Ctrl-C sends it. What must hold: the controller stopped first (its
//! "stopping" before the emulator's end, no stale-measurement or lost-plant safe state
//! at the end), every process of the stack and run-stack itself exited with 0, and
//! nothing is left running. Once on the embedded defaults as a user on a laptop runs
//! it, without root (when the test runs as root, with every capability dropped and no
//! real-time or memory-lock allowance): the first run makes the operator account and
//! prints its password, which must log in, and the controller runs all the same and
//! says what it did not get. Once with `config/default.toml` as the argument and with
//! the test's own rights, stopped with two Ctrl-C 50 ms apart (the second changes
//! nothing). About 3 s each after the build.
//!
//! run-stack builds with `cargo build --release --workspace --bins`, the build of the
//! binaries the system tests start ([`system_tests::bin`]), and in the same environment
//! (both drop what cargo sets for a test process), so after that build here it compiles
//! nothing and replaces no binary that another test runs (run-stack says why); nor does
//! a user's `./run-stack` from a shell after the tests, or the tests after it.
//! Its environment keeps this test off the other tests' resources: SHIELD_IPC_PREFIX a
//! prefix of its own, SHIELD_HMI_LISTEN a free port, SHIELD_STACK_LOGS a scratch
//! directory (a user's target/stack-logs and its users.toml are not touched).

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use std::os::unix::fs::MetadataExt;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use system_tests::fake::free_port;
use system_tests::hmi::{http_get, login};
use system_tests::{bin, exclusive, read_json, scratch, unique_prefix, wait_for, workspace_root};

/// The command of the README's Quick start that runs the stack, as a user copies it.
fn readme_run_command() -> String {
    let readme = std::fs::read_to_string(workspace_root().join("README.md")).unwrap();
    let quick = readme
        .split_once("## Quick start")
        .expect("README.md has a Quick start")
        .1;
    let para = quick
        .split_once("Run the whole stack")
        .expect("the Quick start says how to run the whole stack")
        .1;
    let block = para
        .split_once("```sh\n")
        .expect("a ```sh block after \"Run the whole stack\"")
        .1
        .split_once("```")
        .expect("the block ends")
        .0;
    let cmd = block.trim();
    assert!(
        !cmd.is_empty() && !cmd.contains('\n'),
        "the run command is one line: {block:?}"
    );
    cmd.to_owned()
}

/// run-stack under a terminal's rules: SIGKILL to its group and to the processes it
/// printed (each runs in a session of its own) when the test ends early.
struct Stack {
    child: Child,
    pids: Vec<i32>,
}

impl Drop for Stack {
    fn drop(&mut self) {
        let group = self.child.id() as i32;
        // SAFETY: kill(2) has no memory-safety preconditions; the group and the pids are
        // this test's children and grandchildren, still unreaped or checked gone.
        unsafe {
            libc::kill(-group, libc::SIGKILL);
            for &p in &self.pids {
                libc::kill(p, libc::SIGKILL);
            }
        }
        let _ = self.child.wait();
    }
}

/// Whether process `pid` still exists (a zombie counts: its parent has not reaped it).
fn exists(pid: i32) -> bool {
    // SAFETY: signal 0 only checks for the process.
    unsafe { libc::kill(pid, 0) == 0 }
}

/// The lines of a log file (empty when it is not there yet).
fn lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(str::to_owned)
        .collect()
}

/// The time stamp a log line starts with (RFC 3339, UTC, fixed width: ordered as text).
fn stamp(line: &str) -> &str {
    let s = line.split_whitespace().next().unwrap_or("");
    assert!(
        s.len() >= 20 && s.ends_with('Z') && s.as_bytes()[10] == b'T',
        "no time stamp on log line {line:?}"
    );
    s
}

/// The first line of `log` containing `what`.
fn line_of<'a>(log: &'a [String], what: &str, name: &str) -> &'a str {
    log.iter()
        .find(|l| l.contains(what))
        .unwrap_or_else(|| panic!("{name} never logged {what:?}:\n{}", log.join("\n")))
}

/// How a quick-start run is made and stopped.
struct Run {
    /// The scratch directory's and the IPC prefix's name.
    name: &'static str,
    /// Appended to the README's command (a configuration file).
    arg: Option<&'static str>,
    /// As a user without root: see [`unprivileged`].
    unprivileged: bool,
    /// A second Ctrl-C 50 ms after the first, while the stack stops.
    second_ctrl_c: bool,
}

/// Makes `command` run as a user on a laptop does: when this test runs as root
/// (a CI container), through `setpriv` with every capability dropped (inherited,
/// ambient and bounding: root's uid without its rights), and in any case with
/// RLIMIT_RTPRIO 0 and at most 8 MiB of RLIMIT_MEMLOCK (a desktop session's
/// limits), so that SCHED_FIFO and mlockall are refused. Root without capabilities
/// still owns the files it made, so the build in target/ works as before; it
/// needs a target directory owned by root when the test runs as root.
fn unprivileged(command: &mut Command, readme_cmd: &str) {
    // SAFETY: geteuid(2) has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        let target = workspace_root().join("target");
        assert_eq!(
            std::fs::metadata(&target).unwrap().uid(),
            0,
            "{} is not root's: root without capabilities could not build in it",
            target.display()
        );
        *command = Command::new("setpriv");
        command.args([
            "--inh-caps=-all",
            "--ambient-caps=-all",
            "--bounding-set=-all",
            "--",
            "bash",
            "-c",
            readme_cmd,
        ]);
    }
    // SAFETY: between fork and exec only async-signal-safe calls: getrlimit(2) and
    // setrlimit(2) on this child's own limits.
    unsafe {
        command.pre_exec(|| {
            let zero = libc::rlimit {
                rlim_cur: 0,
                rlim_max: 0,
            };
            libc::setrlimit(libc::RLIMIT_RTPRIO, &zero);
            let mut mem = libc::rlimit {
                rlim_cur: 0,
                rlim_max: 0,
            };
            libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut mem);
            let cap = 8 << 20;
            mem.rlim_cur = mem.rlim_cur.min(cap);
            mem.rlim_max = mem.rlim_max.min(cap);
            libc::setrlimit(libc::RLIMIT_MEMLOCK, &mem);
            Ok(())
        });
    }
}

/// Run the README's command (with `run.arg` appended, when given), stop it with SIGINT
/// to its process group, and check the order of the stop and every exit code.
fn quick_start(run: &Run) {
    let _rt = exclusive();
    // The test's own build of the binaries (the one run-stack repeats: nothing to do).
    bin("rt-controller");
    let t_start = Instant::now();
    let dir = scratch(run.name);
    let logs = dir.join("stack-logs");
    let port = free_port();
    let mut cmd = readme_run_command();
    if let Some(a) = run.arg {
        cmd = format!("{cmd} {a}");
    }
    eprintln!(
        "README's run command: {cmd}{}",
        if run.unprivileged {
            " (as a user without root)"
        } else {
            ""
        }
    );
    let out_path = dir.join("run-stack.out");
    let mut command = Command::new("bash");
    command.arg("-c").arg(&cmd);
    if run.unprivileged {
        unprivileged(&mut command, &cmd);
    }
    command
        .current_dir(workspace_root())
        .env("SHIELD_IPC_PREFIX", unique_prefix(run.name))
        .env("SHIELD_HMI_LISTEN", format!("127.0.0.1:{port}"))
        .env("SHIELD_STACK_LOGS", &logs)
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_path).unwrap())
        .stderr(std::fs::File::create(dir.join("run-stack.err")).unwrap())
        .process_group(0);
    // SAFETY: between fork and exec only async-signal-safe calls: signal(2). A terminal's
    // shell starts a command with SIGINT at its default; a test runner started in the
    // background of a script may have it ignored, and bash cannot trap a signal that was
    // ignored when it started.
    unsafe {
        command.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    let mut stack = Stack {
        child: command.spawn().expect("bash"),
        pids: Vec::new(),
    };
    let out = || std::fs::read_to_string(&out_path).unwrap_or_default();
    let err = || std::fs::read_to_string(dir.join("run-stack.err")).unwrap_or_default();

    // run-stack prints the processes and the HMI's address once the HMI listens (and
    // the controller has said which real-time rights it got).
    let info = wait_for(Duration::from_secs(120), || {
        let o = out();
        (o.contains("Ctrl-C stops everything") || stack.child.try_wait().ok().flatten().is_some())
            .then_some(o)
    })
    .unwrap_or_else(|| panic!("run-stack printed no start-up summary:\n{}{}", out(), err()));
    assert!(
        info.contains("Ctrl-C stops everything"),
        "run-stack ended before the stack ran:\n{info}{}",
        err()
    );
    let t_info = t_start.elapsed();
    for proc_name in ["plant-emulator", "rt-controller", "hmi-bridge"] {
        let pid = info
            .lines()
            .find_map(|l| {
                let rest = l
                    .trim()
                    .strip_prefix(proc_name)?
                    .trim()
                    .strip_prefix("pid ")?;
                rest.split_whitespace().next()?.parse::<i32>().ok()
            })
            .unwrap_or_else(|| panic!("no pid of {proc_name} in:\n{info}"));
        stack.pids.push(pid);
    }
    let url = format!("http://127.0.0.1:{port}/");
    assert!(
        info.lines()
            .any(|l| l.trim().starts_with("HMI") && l.contains(&url)),
        "run-stack does not print the HMI at {url}:\n{info}"
    );
    let rights = info
        .lines()
        .find_map(|l| l.trim().strip_prefix("real-time"))
        .unwrap_or_else(|| {
            panic!("run-stack does not say which real-time rights the controller got:\n{info}")
        })
        .trim();
    assert!(
        rights.starts_with("all obtained") || rights.starts_with("not all obtained"),
        "the controller's real-time report is not in the summary: {rights:?}\n{info}"
    );
    let ctl_log = logs.join("rt-controller.log");
    if run.unprivileged {
        // A laptop's user: SCHED_FIFO and mlockall refused, said in the controller's log
        // and in run-stack's summary, and the stack runs all the same.
        let ctl = lines(&ctl_log);
        for what in ["SCHED_FIFO", "mlockall"] {
            line_of(&ctl, &format!("real-time: {what}: FAILED"), "rt-controller");
            assert!(
                info.lines()
                    .any(|l| l.trim().starts_with(&format!("{what}: "))),
                "run-stack does not say that {what} was not obtained:\n{info}"
            );
        }
        assert!(rights.starts_with("not all obtained"), "{info}");
    }
    let up = wait_for(Duration::from_secs(20), || {
        http_get(port, "/api/status").filter(|(s, b)| *s == 200 && b.contains("\"connected\":true"))
    });
    assert!(
        up.is_some(),
        "the HMI at {url} does not show a connected controller; logs in {}",
        logs.display()
    );
    if run.arg.is_none() {
        // The embedded defaults' first run makes the account and prints the password.
        let pw = info
            .lines()
            .find_map(|l| {
                l.trim()
                    .strip_prefix("operator login")?
                    .trim()
                    .strip_prefix("operator / ")
            })
            .unwrap_or_else(|| panic!("no operator password printed on the first run:\n{info}"))
            .trim()
            .to_owned();
        login(port, "operator", &pw)
            .unwrap_or_else(|r| panic!("the printed login is refused: {} {}", r.status, r.body));
    }
    wait_for(Duration::from_secs(30), || {
        lines(&ctl_log)
            .iter()
            .any(|l| l.contains("law active"))
            .then_some(())
    })
    .unwrap_or_else(|| panic!("the law never took over; logs in {}", logs.display()));
    let t_up = t_start.elapsed();
    // A second of closed loop on the emulator's data before the stop.
    std::thread::sleep(Duration::from_secs(1));

    // Ctrl-C: SIGINT to the whole foreground process group.
    let group = stack.child.id() as i32;
    let ctrl_c = || {
        // SAFETY: kill(2) on this test's own process group.
        unsafe {
            libc::kill(-group, libc::SIGINT);
        }
    };
    ctrl_c();
    let t_int = Instant::now();
    if run.second_ctrl_c {
        std::thread::sleep(Duration::from_millis(50));
        ctrl_c();
    }
    let status = loop {
        if let Some(s) = stack.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t_int.elapsed() < Duration::from_secs(45),
            "run-stack still running 45 s after SIGINT:\n{}",
            out()
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let t_stop = t_int.elapsed();
    let text = out();
    eprintln!(
        "{text}--- summary after {:.1} s, up (HMI connected, law active) after {:.1} s, stopped {:.2} s after SIGINT",
        t_info.as_secs_f64(),
        t_up.as_secs_f64(),
        t_stop.as_secs_f64()
    );
    assert_eq!(
        status.code(),
        Some(0),
        "run-stack exit status {status}:\n{text}{}",
        err()
    );
    if run.second_ctrl_c {
        assert!(
            text.contains("SIGINT: already stopping"),
            "the second Ctrl-C is not acknowledged:\n{text}"
        );
    }
    // Every process gone, each reported with exit code 0, the controller first.
    for &p in &stack.pids {
        assert!(!exists(p), "process {p} still runs after run-stack ended");
    }
    let mut at = 0;
    for proc_name in ["rt-controller", "hmi-bridge", "plant-emulator"] {
        let line = format!("{proc_name} exited with 0\n");
        let i = text[at..].find(&line).unwrap_or_else(|| {
            panic!("run-stack does not report {line:?} after the controller's stop:\n{text}")
        });
        at += i + line.len();
    }

    // The controller's log: "stopping" before the emulator ended; the last safe state
    // is the stop's own, never a stale or lost plant.
    let ctl = lines(&ctl_log);
    let emu = lines(&logs.join("plant-emulator.log"));
    let stopping = line_of(&ctl, "stopping: thrust to the safe state", "rt-controller");
    let ctl_end = line_of(&ctl, "rt_controller::run: stopped ", "rt-controller");
    let emu_end = line_of(&emu, "plant_emulator::cli: stopped: ", "plant-emulator");
    assert!(
        stamp(stopping) < stamp(emu_end) && stamp(ctl_end) <= stamp(emu_end),
        "the emulator ended before the controller stopped:\n{stopping}\n{ctl_end}\n{emu_end}"
    );
    let is_safe_state = |l: &&String| l.contains(" safe state ") && l.contains("reason=");
    let safe_states = ctl.iter().filter(is_safe_state).count();
    let last = ctl
        .iter()
        .rfind(is_safe_state)
        .unwrap_or_else(|| panic!("no safe state logged for the stop:\n{}", ctl.join("\n")));
    assert!(
        last.contains("service stopping"),
        "the run ended in another safe state than the stop's: {last}"
    );
    let after_stop = ctl.iter().skip_while(|l| l.as_str() != stopping);
    for l in after_stop {
        assert!(
            !l.contains("stale measurement")
                && !l.contains("plant link lost")
                && !l.contains("plant lost"),
            "the plant went away while the controller stopped: {l}"
        );
    }
    let summary = read_json(&logs.join("controller-summary.json"));
    assert!(
        summary["cycles"].as_u64().unwrap_or(0) > 500,
        "summary: {summary}"
    );
    eprintln!(
        "{} safe-state log lines, safe_state_entries {} (the stop's included), {} cycles; whole test {:.1} s",
        safe_states,
        summary["safe_state_entries"],
        summary["cycles"],
        t_start.elapsed().as_secs_f64()
    );
}

#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "the README's run command builds and runs the release profile: run with --release, as ./test does"
)]
fn readme_run_command_starts_the_stack_and_ctrl_c_stops_the_controller_first() {
    quick_start(&Run {
        name: "quickstart",
        arg: None,
        unprivileged: true,
        second_ctrl_c: false,
    });
}

#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "the README's run command builds and runs the release profile: run with --release, as ./test does"
)]
fn readme_run_command_with_a_configuration_file() {
    quick_start(&Run {
        name: "quickstart_cfg",
        arg: Some("config/default.toml"),
        unprivileged: false,
        second_ctrl_c: true,
    });
}
