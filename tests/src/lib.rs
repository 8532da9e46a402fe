//! Harness for tests that start the real binaries: locating (and if needed
//! building) them, unique iceoryx2 prefixes per test, child processes that
//! are killed when the test ends, small waiting helpers, and readers for the controller's
//! recording and summary; the fault-injection suite's harness in [`faults`] and [`hmi`].

pub mod fake;
pub mod faults;
pub mod hmi;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard, Once};
use std::time::{Duration, Instant};

use serde_json::Value;

static BUILD: Once = Once::new();

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default()
}

/// Whether cargo sets environment variable `name` for the test process it runs (the
/// package's manifest and metadata, the crate's name, the scratch directory), as
/// opposed to a shell's and the user's own (CARGO_HOME, CARGO_TARGET_DIR, ...).
fn set_by_cargo_for_this_test(name: &str) -> bool {
    name == "OUT_DIR"
        || name == "CARGO_PRIMARY_PACKAGE"
        || name == "CARGO_TARGET_TMPDIR"
        || [
            "CARGO_MANIFEST_",
            "CARGO_PKG_",
            "CARGO_CRATE_",
            "CARGO_BIN_",
        ]
        .iter()
        .any(|p| name.starts_with(p))
}

/// `cargo` (the toolchain running these tests), in the workspace root, with the
/// environment of a shell: without what cargo set for this test process. Build scripts
/// watch some of those variables (ring's reruns when CARGO_MANIFEST_DIR or CARGO_PKG_*
/// change), so a build with them differs from the same build from a shell (`./test`,
/// `./run-stack`, a developer's `cargo build`): each would rebuild ring, rustls and
/// every crate above them up to hmi-bridge after the other, and replace the binaries.
pub fn cargo_as_from_a_shell() -> Command {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(workspace_root());
    for (name, _) in std::env::vars_os() {
        if name.to_str().is_some_and(set_by_cargo_for_this_test) {
            cmd.env_remove(name);
        }
    }
    cmd
}

/// Path of a workspace binary, built in the profile the tests run in.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test> -> target/<profile>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let release = dir.file_name().is_some_and(|n| n == "release");
    BUILD.call_once(|| {
        let mut cmd = cargo_as_from_a_shell();
        cmd.args(["build", "--bins", "--workspace"]);
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("cargo build of the binaries");
        assert!(status.success(), "building the binaries failed");
    });
    dir.join(name)
}

/// The hmi-bridge binary: [`bin`]'s, from the one build of every binary. (A
/// build of `-p hmi-bridge` alone resolves other features, proc-macro2's and
/// shield-protocol's among them, so it would compile most of the tree again and
/// replace the workspace build's binary.)
pub fn hmi_bin() -> PathBuf {
    bin("hmi-bridge")
}

static EXCLUSIVE: Mutex<()> = Mutex::new(());

/// Held by tests that run a real-time controller: one 1 kHz cycle on the
/// RT CPU at a time, so parallel tests do not measure each other.
pub fn exclusive() -> MutexGuard<'static, ()> {
    EXCLUSIVE.lock().unwrap_or_else(|p| p.into_inner())
}

/// A prefix tag unique to this test and process (iceoryx2 resources of
/// parallel tests never meet).
pub fn unique_prefix(test: &str) -> String {
    let clean: String = test
        .chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .take(20)
        .collect();
    format!("t{}-{}", std::process::id(), clean)
}

/// A child process killed (SIGKILL) when dropped.
#[derive(Debug)]
pub struct Proc {
    /// The child.
    pub child: Child,
    /// Label for messages.
    pub name: String,
}

/// The CPUs the calling thread may run on (None where the host does not say).
fn thread_affinity() -> Option<libc::cpu_set_t> {
    // SAFETY: cpu_set_t is plain data; sched_getaffinity(0, ..) writes the
    // calling thread's mask into it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        (libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) == 0)
            .then_some(set)
    }
}

fn set_thread_affinity(set: &libc::cpu_set_t) -> bool {
    // SAFETY: sets the calling thread's mask from a valid cpu_set_t.
    unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) == 0 }
}

/// The calling thread (and every process it starts: a child inherits the
/// mask of the thread that forks it) on `cpu` alone until dropped; None when
/// the host has no such CPU, or refuses.
pub struct Pinned(libc::cpu_set_t);

impl std::fmt::Debug for Pinned {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Pinned")
    }
}

impl Pinned {
    /// Pin the calling thread to `cpu`.
    pub fn to(cpu: usize) -> Option<Pinned> {
        let before = thread_affinity()?;
        // SAFETY: plain data, filled by CPU_ZERO / CPU_SET.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        unsafe {
            libc::CPU_ZERO(&mut set);
            libc::CPU_SET(cpu, &mut set);
        }
        set_thread_affinity(&set).then_some(Pinned(before))
    }
}

impl Drop for Pinned {
    fn drop(&mut self) {
        set_thread_affinity(&self.0);
    }
}

/// The deployed CPU layout of `deploy/*.service`: the controller process on
/// CPU 1 (its cycle thread pins itself there too), the plant emulator, the
/// HMI bridge and its clients on CPU 0. Holds the calling thread on CPU 0
/// (so whatever it starts lands there) and starts the controller on CPU 1
/// through [`DeployedLayout::on_cycle_cpu`]. Without a second CPU, nothing
/// is pinned and the test says so.
#[derive(Debug)]
pub struct DeployedLayout {
    pin: Option<Pinned>,
}

impl DeployedLayout {
    /// Pin the calling thread to CPU 0 when CPU 1 exists, unless
    /// `SHIELD_TEST_LAYOUT=floating` asks for every process to float over
    /// all CPUs (the A/B in docs/PERFORMANCE.md, "The HMI bridge ...").
    pub fn apply() -> DeployedLayout {
        if std::env::var("SHIELD_TEST_LAYOUT").is_ok_and(|v| v == "floating") {
            eprintln!("note: SHIELD_TEST_LAYOUT=floating: no process pinned");
            return DeployedLayout { pin: None };
        }
        let two = std::thread::available_parallelism().is_ok_and(|n| n.get() >= 2);
        let pin = if two { Pinned::to(0) } else { None };
        if pin.is_none() {
            eprintln!(
                "note: not pinned to the deployed CPU layout (fewer than 2 CPUs, or refused)"
            );
        }
        DeployedLayout { pin }
    }

    /// Run `start` (which starts the controller) with the calling thread on
    /// CPU 1, then back on CPU 0.
    pub fn on_cycle_cpu<R>(&self, start: impl FnOnce() -> R) -> R {
        let _pin = self.pin.as_ref().and_then(|_| Pinned::to(1));
        start()
    }
}

impl Proc {
    /// Start `bin` with `args`, environment `env`, output to files in `dir`.
    pub fn start(
        name: &str,
        program: &Path,
        args: &[&str],
        env: &[(&str, &str)],
        dir: &Path,
    ) -> Proc {
        std::fs::create_dir_all(dir).expect("log dir");
        let out = std::fs::File::create(dir.join(format!("{name}.stdout"))).expect("stdout file");
        let err = std::fs::File::create(dir.join(format!("{name}.stderr"))).expect("stderr file");
        let mut cmd = Command::new(program);
        cmd.args(args).stdin(Stdio::null()).stdout(out).stderr(err);
        for (k, v) in env {
            cmd.env(k, v);
        }
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", program.display()));
        Proc {
            child,
            name: name.to_string(),
        }
    }

    /// Process id.
    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    /// Send a signal.
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid has no memory-safety preconditions.
        unsafe {
            libc::kill(self.pid(), sig);
        }
    }

    /// Wait for exit up to `timeout`; None if still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + timeout;
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            if Instant::now() > end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// CPU time the hypervisor took from this VM (the `steal` column of `/proc/stat`), from
/// the moment this is created: a stall of a SCHED_FIFO thread that no process here caused
/// shows in it. USER_HZ resolution (10 ms), per CPU and in total.
#[derive(Debug, Clone)]
pub struct HostSteal(Vec<(String, u64)>);

impl HostSteal {
    /// Start counting.
    pub fn start() -> HostSteal {
        HostSteal(Self::read())
    }

    /// (line name, steal ticks) of `cpu` (the total) and each `cpuN`.
    fn read() -> Vec<(String, u64)> {
        let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
        stat.lines()
            .filter(|l| l.starts_with("cpu"))
            .filter_map(|l| {
                // cpu user nice system idle iowait irq softirq steal ...
                let mut f = l.split_whitespace();
                let name = f.next()?.to_string();
                Some((name, f.nth(7)?.parse().ok()?))
            })
            .collect()
    }

    fn since(&self, name: &str) -> Option<f64> {
        let before = self.0.iter().find(|(n, _)| n == name)?.1;
        let now = Self::read().into_iter().find(|(n, _)| n == name)?.1;
        let ticks_per_s = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
        Some(now.saturating_sub(before) as f64 * 1e3 / ticks_per_s)
    }

    /// Steal time since [`HostSteal::start`] summed over the CPUs [ms], if readable.
    pub fn ms(&self) -> Option<f64> {
        self.since("cpu")
    }

    /// Steal time of CPU `cpu` since [`HostSteal::start`] [ms], if readable.
    pub fn cpu_ms(&self, cpu: usize) -> Option<f64> {
        self.since(&format!("cpu{cpu}"))
    }

    /// "N ms of host steal" for a test's report.
    pub fn describe(&self) -> String {
        self.ms().map_or("steal time unreadable".into(), |ms| {
            format!("{ms:.0} ms of host steal")
        })
    }
}

/// Poll `f` every 10 ms until it returns Some or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let end = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if Instant::now() > end {
            return None;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A fresh scratch directory under target/ for one test.
pub fn scratch(test: &str) -> PathBuf {
    let d = workspace_root()
        .join("target")
        .join("system-tests")
        .join(unique_prefix(test));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// A JSON file.
pub fn read_json(path: &Path) -> Value {
    serde_json::from_str(
        &std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The controller's recording: header and rows (the `reason` column is text).
#[derive(Debug)]
pub struct Recording {
    /// Column names.
    pub header: Vec<String>,
    /// Rows of fields.
    pub rows: Vec<Vec<String>>,
}

impl Recording {
    /// Load a CSV recording.
    pub fn load(path: &Path) -> Recording {
        let text =
            std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut lines = text.lines();
        let header: Vec<String> = lines
            .next()
            .unwrap_or_else(|| panic!("{}: empty recording", path.display()))
            .split(',')
            .map(str::to_string)
            .collect();
        let rows = lines
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect();
        Recording { header, rows }
    }

    fn index(&self, name: &str) -> usize {
        self.header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column {name}"))
    }

    /// A numeric column.
    pub fn col(&self, name: &str) -> Vec<f64> {
        let i = self.index(name);
        self.rows
            .iter()
            .map(|r| r[i].parse::<f64>().unwrap_or(f64::NAN))
            .collect()
    }

    /// A numeric column, if the recording has it.
    pub fn try_col(&self, name: &str) -> Option<Vec<f64>> {
        self.header
            .iter()
            .any(|h| h == name)
            .then(|| self.col(name))
    }

    /// A text column.
    pub fn text(&self, name: &str) -> Vec<String> {
        let i = self.index(name);
        self.rows.iter().map(|r| r[i].clone()).collect()
    }

    /// First row of the stopping ramp (reason "service stopping"), or the row count.
    pub fn stop_row(&self) -> usize {
        self.text("reason")
            .iter()
            .position(|r| r == "service stopping")
            .unwrap_or(self.rows.len())
    }
}

/// A finished process's status, stdout and stderr, for an assertion message.
pub fn show(out: &std::process::Output) -> String {
    format!(
        "status {}\n--- stdout\n{}\n--- stderr\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}
