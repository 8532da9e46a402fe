//! `cargo bench -p rt-controller --bench latency`: wake-up latency of the
//! real 1 kHz stack against `cyclictest` on the same CPU and priority, in
//! one invocation, for the same number of seconds.
//!
//! Runs (each for BENCH_SECONDS, default 30):
//! * `cyclictest`: `cyclictest -m -t1 -a CPU -p PRIO -i 1000 -D S -h 20000
//!   -q --json=FILE` (Debian `rt-tests`), the reference for what this
//!   kernel + VM can do with `clock_nanosleep(TIMER_ABSTIME)` at 1 kHz.
//! * `stack`: `plant-emulator --mode lockstep` + `rt-controller run
//!   --duration S --summary FILE` under a private SHIELD_IPC_PREFIX; the
//!   figures are the summary's wake_latency_* and cycle counters.
//! * `bare`: the same RT setup as the cycle thread (shield_rt: pinning,
//!   SCHED_FIFO, mlockall, timer slack, cpu_dma_latency, the absolute
//!   whole-period grid of `Schedule`) with an empty cycle body, in this
//!   process: separates "our sleep mechanism" from "the cycle's work + IPC".
//!
//! Diagnostic runs (not in the default set; add them with BENCH_MODES):
//! * `cyclictest-again`: cyclictest a second time in the same round; its
//!   ratio to the first is the noise floor of every ratio in the table.
//! * `stack-isolated`: the stack with both processes' CPU mask excluding
//!   `rt.cpu` (the cycle thread still pins itself there): does our own
//!   non-RT work on the RT CPU delay the wake-ups?
//! * `bare-offset`, `bare-free`: the bare loop with its grid shifted by half
//!   a period, or started at now + one period like cyclictest (phase vs the
//!   kernel tick and other periodic work).
//!
//! CPU and priority come from the config's `rt.cpu` / `rt.fifo_priority`
//! (embedded default, or BENCH_CONFIG=FILE, which is also passed to both
//! processes). Environment:
//! * BENCH_SECONDS=S   seconds per run (default 30)
//! * BENCH_ROUNDS=N    repeat the runs N times, alternating their order
//!   (default 1); ratios are given per round and as the median over rounds
//! * BENCH_MODES=a,b   runs to do (default cyclictest,stack,bare)
//! * BENCH_CONCURRENT=1  run cyclictest and the stack at the same time on
//!   the same CPU (they disturb each other: an interference test, not the
//!   goal's measurement)
//! * BENCH_KEEP=1      keep the temporary directory (logs, JSON)
//!
//! Goal: stack p99 <= 1.25 x cyclictest p99 (same round). The table says
//! whether it is met. Children are stopped (SIGTERM, then SIGKILL) when the
//! bench ends or panics.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use rt_controller::config::Config;
use shield_protocol::{IsolatedDomain, SHIELD_IPC_PREFIX};
use shield_rt::{
    Clock, LatencyHistogram, MonotonicClock, RtRequest, Schedule, apply_process_wide,
    sleep_until_ns, spawn_rt_thread,
};

/// Goal: our p99 within this factor of cyclictest's p99.
const P99_GOAL_RATIO: f64 = 1.25;
/// cyclictest histogram range [us]; later samples count as overflows.
const CT_HIST_US: u64 = 20_000;

// ---------------------------------------------------------------- children

/// A child process that is stopped when dropped (normal end, error or panic).
struct Guarded {
    name: &'static str,
    child: Option<Child>,
}

impl Guarded {
    fn spawn(name: &'static str, cmd: &mut Command) -> Result<Self, String> {
        let child = cmd
            .spawn()
            .map_err(|e| format!("cannot start {name} ({:?}): {e}", cmd.get_program()))?;
        Ok(Self {
            name,
            child: Some(child),
        })
    }

    /// Wait for the child to exit by itself, at most `timeout`.
    fn wait_timeout(&mut self, timeout: Duration) -> Result<ExitStatus, String> {
        let end = Instant::now() + timeout;
        let child = self.child.as_mut().ok_or("already reaped")?;
        loop {
            match child.try_wait() {
                Ok(Some(st)) => {
                    self.child = None;
                    return Ok(st);
                }
                Ok(None) if Instant::now() >= end => {
                    return Err(format!("{} did not finish within {timeout:?}", self.name));
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                Err(e) => return Err(format!("waiting for {}: {e}", self.name)),
            }
        }
    }

    /// SIGTERM, up to 5 s of grace, then SIGKILL.
    fn stop(&mut self) -> Option<ExitStatus> {
        let mut child = self.child.take()?;
        if let Ok(Some(st)) = child.try_wait() {
            return Some(st);
        }
        if let Ok(pid) = libc::pid_t::try_from(child.id()) {
            // SAFETY: kill has no memory-safety preconditions; the pid is our
            // own un-reaped child, so it cannot have been recycled.
            unsafe { libc::kill(pid, libc::SIGTERM) };
        }
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end {
            if let Ok(Some(st)) = child.try_wait() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        child.wait().ok()
    }
}

impl Drop for Guarded {
    fn drop(&mut self) {
        self.stop();
    }
}

// ---------------------------------------------------------------- settings

#[derive(Debug, Clone)]
struct Settings {
    seconds: u64,
    rounds: u32,
    modes: Vec<Mode>,
    concurrent: bool,
    keep: bool,
    config: Option<PathBuf>,
    cfg: Config,
    cpu: usize,
    prio: i32,
}

/// The runs this bench can do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Cyclictest,
    /// cyclictest once more in the same round: the noise floor of a ratio.
    CyclictestAgain,
    Stack,
    /// The stack with every thread but the cycle kept off `rt.cpu`.
    StackIsolated,
    /// Our RT setup and whole-period grid, empty body.
    Bare,
    /// The same, grid shifted by half a period (off the kernel tick's grid).
    BareOffset,
    /// The same, first deadline = now + one period (cyclictest's phase).
    BareFree,
}

impl Mode {
    const ALL: [Mode; 7] = [
        Mode::Cyclictest,
        Mode::CyclictestAgain,
        Mode::Stack,
        Mode::StackIsolated,
        Mode::Bare,
        Mode::BareOffset,
        Mode::BareFree,
    ];

    fn key(self) -> &'static str {
        match self {
            Mode::Cyclictest => "cyclictest",
            Mode::CyclictestAgain => "cyclictest-again",
            Mode::Stack => "stack",
            Mode::StackIsolated => "stack-isolated",
            Mode::Bare => "bare",
            Mode::BareOffset => "bare-offset",
            Mode::BareFree => "bare-free",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Mode::Cyclictest => "cyclictest",
            Mode::CyclictestAgain => "cyclictest again (noise floor)",
            Mode::Stack => "stack (rt-controller run + plant-emulator)",
            Mode::StackIsolated => "stack, non-RT threads + emulator off the RT CPU",
            Mode::Bare => "bare loop (our RT setup, empty body)",
            Mode::BareOffset => "bare loop, grid + half a period",
            Mode::BareFree => "bare loop, cyclictest's phase (start = now + period)",
        }
    }
}

fn env_flag(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| !v.is_empty() && v != "0")
}

fn settings() -> Result<Settings, String> {
    let seconds = match std::env::var("BENCH_SECONDS") {
        Ok(v) => {
            let s: f64 = v
                .parse()
                .map_err(|_| format!("BENCH_SECONDS={v:?}: not a number"))?;
            if !(s.is_finite() && s >= 1.0) {
                return Err(format!("BENCH_SECONDS={v}: must be >= 1"));
            }
            s.round() as u64
        }
        Err(_) => 30,
    };
    let rounds = match std::env::var("BENCH_ROUNDS") {
        Ok(v) => v
            .parse::<u32>()
            .ok()
            .filter(|&n| n >= 1)
            .ok_or(format!("BENCH_ROUNDS={v:?}: must be an integer >= 1"))?,
        Err(_) => 1,
    };
    let list = std::env::var("BENCH_MODES").unwrap_or_else(|_| "cyclictest,stack,bare".into());
    let mut modes = Vec::new();
    for w in list.split(',').map(str::trim).filter(|w| !w.is_empty()) {
        let m = Mode::ALL.into_iter().find(|m| m.key() == w).ok_or(format!(
            "BENCH_MODES: unknown run {w:?} (cyclictest, cyclictest-again, stack, stack-isolated, bare, bare-offset, bare-free)"
        ))?;
        if !modes.contains(&m) {
            modes.push(m);
        }
    }
    let config = std::env::var_os("BENCH_CONFIG").map(PathBuf::from);
    let cfg = match &config {
        Some(p) => Config::load(p).map_err(|e| format!("BENCH_CONFIG: {e}"))?,
        None => Config::embedded_default(),
    };
    Ok(Settings {
        seconds,
        rounds,
        modes,
        concurrent: env_flag("BENCH_CONCURRENT"),
        keep: env_flag("BENCH_KEEP"),
        config,
        cpu: cfg.rt.cpu.unwrap_or(1),
        prio: cfg.rt.fifo_priority.unwrap_or(80),
        cfg,
    })
}

// ---------------------------------------------------------------- results

/// One run's figures (ns; counts).
#[derive(Debug, Clone, Default)]
struct Lat {
    p50: u64,
    p99: u64,
    p999: u64,
    max: u64,
    /// Cycles executed.
    cycles: u64,
    /// Periods skipped (late wake-ups / overruns); None when not reported.
    skipped: Option<u64>,
    /// Periods that elapsed on the schedule; None when not reported.
    elapsed: Option<u64>,
    overruns: Option<u64>,
    /// Extra words for the table (compute time, RT rights, overflows).
    note: String,
}

/// The value of rank ceil(p/100 n) in a (value, count) histogram sorted by
/// value, as that bucket's upper edge (never below the true sample).
fn percentile(buckets: &[(u64, u64)], width: u64, overflow_value: u64, p: f64) -> u64 {
    let n: u64 = buckets.iter().map(|b| b.1).sum();
    if n == 0 {
        return 0;
    }
    let rank = ((p / 100.0) * n as f64).ceil().clamp(1.0, n as f64) as u64;
    let mut seen = 0;
    for &(v, c) in buckets {
        seen += c;
        if seen >= rank {
            return if v == u64::MAX {
                overflow_value
            } else {
                v + width
            };
        }
    }
    overflow_value
}

// ---------------------------------------------------------------- cyclictest

fn cyclictest_cmd(s: &Settings, json: &Path) -> Result<Command, String> {
    let err_path = json.with_extension("stderr");
    let err =
        std::fs::File::create(&err_path).map_err(|e| format!("{}: {e}", err_path.display()))?;
    let mut c = Command::new("cyclictest");
    term_with_parent(&mut c);
    c.args(["-m", "-t1", "-a"])
        .arg(s.cpu.to_string())
        .arg("-p")
        .arg(s.prio.to_string())
        .args(["-i", "1000", "-D"])
        .arg(s.seconds.to_string())
        .arg("-h")
        .arg(CT_HIST_US.to_string())
        .arg("-q")
        .arg(format!("--json={}", json.display()))
        // -h dumps the histogram to stdout; the JSON has it too.
        .stdout(Stdio::null())
        .stderr(err);
    Ok(c)
}

fn cyclictest_result(json: &Path, status: ExitStatus) -> Result<Lat, String> {
    if !status.success() {
        let err = std::fs::read_to_string(json.with_extension("stderr")).unwrap_or_default();
        return Err(format!("cyclictest failed ({status}): {}", err.trim()));
    }
    let text =
        std::fs::read_to_string(json).map_err(|e| format!("cyclictest JSON {json:?}: {e}"))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("cyclictest JSON: {e}"))?;
    let t = &v["thread"]["0"];
    let cycles = t["cycles"].as_u64().ok_or("cyclictest JSON: no cycles")?;
    let max_us = t["max"].as_u64().ok_or("cyclictest JSON: no max")?;
    let hist = t["histogram"]
        .as_object()
        .ok_or("cyclictest JSON: no histogram (was -h given?)")?;
    let mut buckets: Vec<(u64, u64)> = hist
        .iter()
        .filter_map(|(k, c)| Some((k.parse::<u64>().ok()? * 1000, c.as_u64()?)))
        .collect();
    buckets.sort_unstable();
    let in_hist: u64 = buckets.iter().map(|b| b.1).sum();
    let overflows = cycles.saturating_sub(in_hist);
    if overflows > 0 {
        buckets.push((u64::MAX, overflows));
    }
    let max = max_us * 1000;
    // Buckets are 1 us wide ([k, k+1) us); report the upper edge like ours.
    let p = |q| percentile(&buckets, 1000, max, q).min(max.max(1000));
    Ok(Lat {
        p50: p(50.0),
        p99: p(99.0),
        p999: p(99.9),
        max,
        cycles,
        skipped: None,
        elapsed: None,
        overruns: None,
        note: format!(
            "avg {:.1} us, {overflows} over {} ms",
            t["avg"].as_f64().unwrap_or(f64::NAN),
            CT_HIST_US / 1000
        ),
    })
}

fn run_cyclictest(s: &Settings, dir: &Path, tag: &str) -> Result<Lat, String> {
    let json = dir.join(format!("cyclictest-{tag}.json"));
    let mut g = Guarded::spawn("cyclictest", &mut cyclictest_cmd(s, &json)?)?;
    let st = g.wait_timeout(Duration::from_secs(s.seconds + 30))?;
    cyclictest_result(&json, st)
}

// ---------------------------------------------------------------- the stack

struct Bins {
    controller: PathBuf,
    emulator: PathBuf,
}

/// rt-controller is built by cargo for this bench; plant-emulator (another
/// package) is built here with the same profile.
fn binaries() -> Result<Bins, String> {
    let controller = PathBuf::from(env!("CARGO_BIN_EXE_rt-controller"));
    let dir = controller
        .parent()
        .ok_or("no directory of the rt-controller binary")?
        .to_path_buf();
    let emulator = dir.join("plant-emulator");
    if let Some(cargo) = std::env::var_os("CARGO") {
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
        let st = Command::new(cargo)
            .args([
                "build",
                "--quiet",
                "--profile",
                "bench",
                "-p",
                "plant-emulator",
            ])
            .arg("--manifest-path")
            .arg(&manifest)
            .status();
        match st {
            Ok(s) if s.success() => {}
            other => eprintln!(
                "warning: building plant-emulator failed ({other:?}); using the existing binary"
            ),
        }
    }
    if !emulator.exists() {
        return Err(format!(
            "{} missing: run `cargo build --release --bins`",
            emulator.display()
        ));
    }
    Ok(Bins {
        controller,
        emulator,
    })
}

/// The stack's processes while they run.
struct StackRun {
    emulator: Guarded,
    controller: Guarded,
    summary: PathBuf,
    ctl_log: PathBuf,
    _domain: IsolatedDomain,
}

/// The child gets SIGTERM (a graceful stop for both of our binaries) if
/// this bench dies without running its destructors (SIGKILL).
fn term_with_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: the closure runs between fork and exec and only calls prctl
    // with integer arguments (async-signal-safe, no allocation).
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

/// Start `cmd` with a CPU mask of every online CPU but `rt_cpu` (threads
/// that pin themselves, like the cycle thread, still may move to it).
fn keep_off_cpu(cmd: &mut Command, rt_cpu: usize) {
    use std::os::unix::process::CommandExt;
    let n = shield_rt::online_cpus();
    // SAFETY: the closure runs between fork and exec and only builds a
    // cpu_set_t on the stack and calls sched_setaffinity (a plain syscall,
    // async-signal-safe); it allocates nothing and takes no locks.
    unsafe {
        cmd.pre_exec(move || {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for c in (0..n).filter(|&c| c != rt_cpu) {
                libc::CPU_SET(c, &mut set);
            }
            if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

fn start_stack(
    s: &Settings,
    bins: &Bins,
    dir: &Path,
    tag: &str,
    isolate: bool,
) -> Result<StackRun, String> {
    let domain = IsolatedDomain::new("bench-lat").map_err(|e| e.to_string())?;
    let log = |name: &str| -> Result<(PathBuf, std::fs::File), String> {
        let p = dir.join(format!("{name}-{tag}.log"));
        let f = std::fs::File::create(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        Ok((p, f))
    };
    let (_, emu_log) = log("emulator")?;
    let mut emu = Command::new(&bins.emulator);
    term_with_parent(&mut emu);
    // The emulator ends by itself too, should every other stop fail.
    emu.args(["--mode", "lockstep", "--duration"])
        .arg((s.seconds + 180).to_string())
        .env(SHIELD_IPC_PREFIX, domain.tag())
        .stdout(Stdio::null())
        .stderr(emu_log);
    if let Some(c) = &s.config {
        emu.arg("--config").arg(c);
    }
    if isolate {
        keep_off_cpu(&mut emu, s.cpu);
    }
    let emulator = Guarded::spawn("plant-emulator", &mut emu)?;
    // The controller creates the command board; the emulator polls for it,
    // so the order only costs a retry. Give the emulator its services first.
    std::thread::sleep(Duration::from_millis(200));
    let summary = dir.join(format!("summary-{tag}.json"));
    let (ctl_log, ctl_file) = log("controller")?;
    let mut ctl = Command::new(&bins.controller);
    term_with_parent(&mut ctl);
    ctl.arg("run")
        .arg("--duration")
        .arg(s.seconds.to_string())
        .arg("--summary")
        .arg(&summary)
        .env(SHIELD_IPC_PREFIX, domain.tag())
        .stdout(Stdio::null())
        .stderr(ctl_file);
    if let Some(c) = &s.config {
        ctl.arg("--config").arg(c);
    }
    if isolate {
        keep_off_cpu(&mut ctl, s.cpu);
    }
    let controller = Guarded::spawn("rt-controller", &mut ctl)?;
    Ok(StackRun {
        emulator,
        controller,
        summary,
        ctl_log,
        _domain: domain,
    })
}

fn finish_stack(s: &Settings, mut run: StackRun) -> Result<Lat, String> {
    let st = run
        .controller
        .wait_timeout(Duration::from_secs(s.seconds + 120))?;
    run.emulator.stop();
    if !st.success() {
        let log = std::fs::read_to_string(&run.ctl_log).unwrap_or_default();
        let tail: Vec<&str> = log.lines().rev().take(5).collect();
        return Err(format!(
            "rt-controller run exited with {st}; log tail: {}",
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        ));
    }
    let text = std::fs::read_to_string(&run.summary)
        .map_err(|e| format!("summary {}: {e}", run.summary.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("summary JSON: {e}"))?;
    let u = |k: &str| v[k].as_u64().ok_or(format!("summary has no {k}"));
    let rights: Vec<&str> = ["rt_fifo", "rt_mlock", "rt_affinity", "rt_cpu_dma_latency"]
        .into_iter()
        .filter(|k| v[*k].as_bool() != Some(true))
        .collect();
    Ok(Lat {
        p50: u("wake_latency_p50_ns")?,
        p99: u("wake_latency_p99_ns")?,
        p999: u("wake_latency_p999_ns")?,
        max: u("wake_latency_max_ns")?,
        cycles: u("cycles")?,
        skipped: Some(u("skipped_cycles")?),
        elapsed: Some(u("elapsed_periods")?),
        overruns: Some(u("overruns")?),
        note: format!(
            "compute p50 {} p99 {} max {}{}",
            fmt_us(u("compute_p50_ns")?),
            fmt_us(u("compute_p99_ns")?),
            fmt_us(u("compute_max_ns")?),
            if rights.is_empty() {
                String::new()
            } else {
                format!("; NOT obtained: {}", rights.join(", "))
            }
        ),
    })
}

fn run_stack(
    s: &Settings,
    bins: &Bins,
    dir: &Path,
    tag: &str,
    isolate: bool,
) -> Result<Lat, String> {
    let run = start_stack(s, bins, dir, tag, isolate)?;
    finish_stack(s, run)
}

// ---------------------------------------------------------------- bare loop

fn rt_request(s: &Settings) -> RtRequest {
    let r = &s.cfg.rt;
    RtRequest {
        cpu: Some(s.cpu),
        fifo_priority: Some(s.prio),
        lock_memory: r.lock_memory,
        prefault_stack_bytes: r.prefault_stack_bytes,
        timer_slack_ns: r.timer_slack_ns,
        hold_cpu_dma_latency: r.hold_cpu_dma_latency,
    }
}

/// The cycle thread's sleep mechanism with nothing to do.
/// Phase of the bare loop's deadlines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Whole periods of CLOCK_MONOTONIC (as `rt-controller run`).
    Grid,
    /// Whole periods + half a period.
    Half,
    /// now + one period, whatever that is (as cyclictest).
    Free,
}

fn run_bare(s: &Settings, phase: Phase) -> Result<Lat, String> {
    let req = rt_request(s);
    let (_report, dma_guard) = apply_process_wide(&req);
    let period_ns = (s.cfg.cycle.period_s * 1e9).round() as u64;
    let n_periods = s.seconds * 1_000_000_000 / period_ns;
    let h = spawn_rt_thread("bench-bare", req, move |report| {
        let clock = MonotonicClock;
        let mut hist = LatencyHistogram::new();
        let now = clock.now_ns();
        // Grid: as `rt-controller run`, whole periods, one period ahead.
        let start = match phase {
            Phase::Grid => (now / period_ns + 1) * period_ns,
            Phase::Half => (now / period_ns + 1) * period_ns + period_ns / 2,
            Phase::Free => now + period_ns,
        };
        let Ok(mut schedule) = Schedule::new(start, period_ns) else {
            return None;
        };
        loop {
            let due = schedule.next_deadline();
            sleep_until_ns(due);
            let woke = clock.now_ns();
            let tick = schedule.on_wake(woke);
            hist.record(woke.saturating_sub(due));
            schedule.on_done(clock.now_ns());
            if tick.index + 1 >= n_periods {
                let elapsed = tick.index + 1;
                return Some((hist, schedule, elapsed, report, start % period_ns));
            }
        }
    })
    .map_err(|e| format!("bare loop thread: {e}"))?;
    let res = h.join().map_err(|_| "bare loop panicked")?;
    drop(dma_guard);
    let (hist, schedule, elapsed, report, phase_ns) = res.ok_or("bare loop: bad schedule")?;
    let missing: Vec<String> = report
        .summary_lines()
        .into_iter()
        .filter(|l| l.to_lowercase().contains("failed"))
        .collect();
    Ok(Lat {
        p50: hist.percentile(50.0),
        p99: hist.percentile(99.0),
        p999: hist.percentile(99.9),
        max: hist.max(),
        cycles: schedule.executed(),
        skipped: Some(schedule.skipped()),
        elapsed: Some(elapsed),
        overruns: Some(schedule.overruns()),
        note: if missing.is_empty() {
            let what = match phase {
                Phase::Grid => "as the cycle",
                Phase::Half => "grid + 1/2 period",
                Phase::Free => "now + 1 period, as cyclictest",
            };
            format!("deadlines at k periods + {} us ({what})", phase_ns / 1000)
        } else {
            missing.join("; ")
        },
    })
}

// ---------------------------------------------------------------- report

fn fmt_us(ns: u64) -> String {
    let us = ns as f64 * 1e-3;
    if us < 100.0 {
        format!("{us:.1} us")
    } else if us < 10_000.0 {
        format!("{us:.0} us")
    } else {
        format!("{:.1} ms", us * 1e-3)
    }
}

fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 {
        f64::NAN
    } else {
        a as f64 / b as f64
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

fn opt(v: Option<u64>) -> String {
    v.map_or("-".into(), |x| x.to_string())
}

fn row(name: &str, round: u32, r: &Result<Lat, String>) {
    match r {
        Ok(l) => {
            let unaccounted = match (l.skipped, l.elapsed) {
                (Some(sk), Some(el)) => (el as i64 - (l.cycles + sk) as i64).to_string(),
                _ => "-".into(),
            };
            println!(
                "| {round} | {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                fmt_us(l.p50),
                fmt_us(l.p99),
                fmt_us(l.p999),
                fmt_us(l.max),
                l.cycles,
                opt(l.skipped),
                opt(l.elapsed),
                unaccounted,
                opt(l.overruns),
                l.note
            );
        }
        Err(e) => println!("| {round} | {name} | FAILED: {e} | | | | | | | | | |"),
    }
}

fn sh(cmd: &str) -> String {
    Command::new("sh")
        .args(["-c", cmd])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

fn machine() {
    let model = sh("grep -m1 'model name' /proc/cpuinfo | cut -d: -f2-");
    let preempt = sh("dmesg 2>/dev/null | grep -o 'Dynamic Preempt: [a-z]*' | tail -1");
    println!(
        "machine: {} CPUs, {}, kernel {} ({}{}), load average {}",
        sh("nproc"),
        model.trim(),
        sh("uname -r"),
        sh("uname -v"),
        if preempt.is_empty() {
            String::new()
        } else {
            format!(", {preempt}")
        },
        sh("cut -d' ' -f1-3 /proc/loadavg")
    );
    println!("date: {}", sh("date -u '+%Y-%m-%d %H:%M UTC'"));
}

// ---------------------------------------------------------------- main

type Round = Vec<(Mode, Result<Lat, String>)>;

fn one_round(s: &Settings, bins: &Option<Bins>, dir: &Path, round: u32) -> Round {
    let tag = format!("r{round}");
    let stack_bins = || bins.as_ref().ok_or_else(|| "binaries missing".to_string());
    let mut out = Round::new();
    let mut modes = s.modes.clone();
    if s.concurrent && modes.contains(&Mode::Cyclictest) && modes.contains(&Mode::Stack) {
        // Both at once, same CPU, same priority.
        let json = dir.join(format!("cyclictest-{tag}.json"));
        let run = stack_bins().and_then(|b| start_stack(s, b, dir, &tag, false));
        let ctg = cyclictest_cmd(s, &json).and_then(|mut c| Guarded::spawn("cyclictest", &mut c));
        out.push((Mode::Stack, run.and_then(|r| finish_stack(s, r))));
        out.push((
            Mode::Cyclictest,
            ctg.and_then(|mut g| {
                let status = g.wait_timeout(Duration::from_secs(s.seconds + 30))?;
                cyclictest_result(&json, status)
            }),
        ));
        modes.retain(|m| !matches!(m, Mode::Cyclictest | Mode::Stack));
    }
    // Alternate the order between rounds so a drifting background load does
    // not always favour the same run.
    if round % 2 == 1 {
        modes.reverse();
    }
    for m in modes {
        let r = match m {
            Mode::Cyclictest => run_cyclictest(s, dir, &tag),
            Mode::CyclictestAgain => run_cyclictest(s, dir, &format!("{tag}-again")),
            Mode::Stack => stack_bins().and_then(|b| run_stack(s, b, dir, &tag, false)),
            Mode::StackIsolated => {
                let t = format!("{tag}-iso");
                stack_bins().and_then(|b| run_stack(s, b, dir, &t, true))
            }
            Mode::Bare => run_bare(s, Phase::Grid),
            Mode::BareOffset => run_bare(s, Phase::Half),
            Mode::BareFree => run_bare(s, Phase::Free),
        };
        out.push((m, r));
    }
    out.sort_by_key(|(m, _)| Mode::ALL.iter().position(|x| x == m));
    out
}

fn main() {
    // `cargo test --benches` runs bench targets without `--bench`: the real
    // measurement takes minutes, so it only runs under `cargo bench`.
    if !std::env::args().any(|a| a == "--bench") {
        println!(
            "latency bench: skipped (run it with `cargo bench -p rt-controller --bench latency`)"
        );
        return;
    }
    let s = match settings() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let dir = std::env::temp_dir().join(format!("shield-bench-latency-{}", std::process::id()));
    if let Err(e) = std::fs::create_dir_all(&dir) {
        eprintln!("error: {}: {e}", dir.display());
        std::process::exit(1);
    }
    let bins = if s.modes.contains(&Mode::Stack) || s.modes.contains(&Mode::StackIsolated) {
        match binaries() {
            Ok(b) => Some(b),
            Err(e) => {
                eprintln!("error: {e}");
                None
            }
        }
    } else {
        None
    };
    let have_ct = Command::new("cyclictest")
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok();
    let mut s = s;
    if s.modes.contains(&Mode::Cyclictest) && !have_ct {
        eprintln!("cyclictest not found: `apt-get install rt-tests`; running without the baseline");
        s.modes
            .retain(|m| !matches!(m, Mode::Cyclictest | Mode::CyclictestAgain));
    }

    machine();
    println!(
        "runs: {} s each, {} round(s), {}, CPU {}, SCHED_FIFO {}, period {} s",
        s.seconds,
        s.rounds,
        if s.concurrent {
            "cyclictest and stack CONCURRENTLY (interference test)"
        } else {
            "sequential"
        },
        s.cpu,
        s.prio,
        s.cfg.cycle.period_s
    );
    println!(
        "cyclictest: cyclictest -m -t1 -a {} -p {} -i 1000 -D {} -h {CT_HIST_US} -q --json=FILE",
        s.cpu, s.prio, s.seconds
    );
    println!(
        "stack: SHIELD_IPC_PREFIX=<unique> plant-emulator --mode lockstep & rt-controller run --duration {} --summary FILE",
        s.seconds
    );
    println!();

    let mut rounds = Vec::new();
    for r in 0..s.rounds {
        eprintln!("round {}/{}...", r + 1, s.rounds);
        rounds.push(one_round(&s, &bins, &dir, r));
    }

    println!(
        "| round | run | p50 | p99 | p99.9 | max | cycles | skipped | elapsed periods | unaccounted | overruns | notes |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    for (i, round) in rounds.iter().enumerate() {
        for (m, r) in round {
            row(m.label(), i as u32 + 1, r);
        }
    }

    println!();
    println!("| round | ratio to cyclictest (same round) | p50 | p99 | p99.9 | max |");
    println!("|---|---|---:|---:|---:|---:|");
    let mut p99_ratios: Vec<(Mode, f64)> = Vec::new();
    for (i, round) in rounds.iter().enumerate() {
        let Some((_, Ok(c))) = round.iter().find(|(m, _)| *m == Mode::Cyclictest) else {
            continue;
        };
        for (m, r) in round {
            if let (false, Ok(l)) = (*m == Mode::Cyclictest, r) {
                let q = ratio(l.p99, c.p99);
                p99_ratios.push((*m, q));
                println!(
                    "| {} | {} / cyclictest | {:.2} | {q:.2} | {:.2} | {:.2} |",
                    i + 1,
                    m.key(),
                    ratio(l.p50, c.p50),
                    ratio(l.p999, c.p999),
                    ratio(l.max, c.max)
                );
            }
        }
    }
    println!();
    for m in Mode::ALL {
        let mut v: Vec<f64> = p99_ratios
            .iter()
            .filter(|(x, _)| *x == m)
            .map(|(_, q)| *q)
            .collect();
        if v.is_empty() {
            continue;
        }
        let med = median(&mut v);
        if m == Mode::Stack {
            println!(
                "goal: stack p99 <= {P99_GOAL_RATIO} x cyclictest p99 (same round): median ratio over {} round(s) = {med:.2} -> {}",
                v.len(),
                if med <= P99_GOAL_RATIO {
                    "MET"
                } else {
                    "NOT MET"
                }
            );
        } else {
            println!(
                "{} p99 / cyclictest p99: median {med:.2} over {} round(s)",
                m.key(),
                v.len()
            );
        }
    }
    if !p99_ratios.iter().any(|(m, _)| *m == Mode::Stack) {
        println!(
            "goal (stack p99 <= {P99_GOAL_RATIO} x cyclictest p99): not evaluated (a run is missing or failed)"
        );
    }
    let mut unaccounted = 0i64;
    let mut stack_runs = 0;
    for (m, r) in rounds.iter().flatten() {
        if let (Mode::Stack | Mode::StackIsolated, Ok(l)) = (m, r)
            && let (Some(sk), Some(el)) = (l.skipped, l.elapsed)
        {
            stack_runs += 1;
            unaccounted += el as i64 - (l.cycles + sk) as i64;
        }
    }
    if stack_runs > 0 {
        println!(
            "cycle accounting: elapsed periods - (cycles + skipped) = {unaccounted} over {stack_runs} stack run(s) (0 expected)"
        );
    }
    if s.keep {
        println!("kept {}", dir.display());
    } else {
        let _ = std::fs::remove_dir_all(&dir);
    }
}
