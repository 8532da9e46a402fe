//! Real-time thread and process setup (affinity, SCHED_FIFO, mlockall, stack
//! prefault, timer slack, /dev/cpu_dma_latency) that reports instead of failing.
//!
//! Every setting is best effort: a missing right (non-root laptop, container
//! without CAP_SYS_NICE) yields [`Outcome::Failed`] with the errno text, and the
//! caller decides whether to continue degraded. Nothing here panics. All of it
//! runs once at start-up, so allocating (e.g. failure strings) is fine.

use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::sync::Mutex;
use std::thread::JoinHandle;

use crate::sys::{describe_errno, describe_io, last_errno};

/// What real-time treatment to ask for; `Default` asks for nothing.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtRequest {
    /// Pin the thread to this CPU (ideally one isolated with `isolcpus`/`nohz_full`).
    pub cpu: Option<usize>,
    /// Run the thread under SCHED_FIFO at this priority (1..=99).
    pub fifo_priority: Option<i32>,
    /// Process-wide `mlockall(MCL_CURRENT | MCL_FUTURE)` so no page fault hits the cycle.
    pub lock_memory: bool,
    /// Touch this many bytes of the thread's stack up front (0 = don't).
    pub prefault_stack_bytes: usize,
    /// Set the thread's timer slack (0 is raised to 1 ns; see `set_timer_slack`).
    pub timer_slack_ns: Option<u64>,
    /// Process-wide: hold /dev/cpu_dma_latency at 0 to keep CPUs out of deep C-states.
    pub hold_cpu_dma_latency: bool,
}

/// Result of one setting.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum Outcome {
    /// The setting is in effect.
    Obtained,
    /// The request did not ask for it.
    #[default]
    NotRequested,
    /// Asked for but refused; the reason names the call and errno.
    Failed(String),
}

impl Outcome {
    /// True if the setting is in effect.
    pub fn is_obtained(&self) -> bool {
        matches!(self, Self::Obtained)
    }

    /// True if the setting was requested but refused.
    pub fn is_failed(&self) -> bool {
        matches!(self, Self::Failed(_))
    }
}

impl fmt::Display for Outcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Obtained => f.write_str("obtained"),
            Self::NotRequested => f.write_str("not requested"),
            Self::Failed(reason) => write!(f, "FAILED ({reason})"),
        }
    }
}

/// Outcomes of the process-wide settings ([`apply_process_wide`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ProcessReport {
    /// mlockall(MCL_CURRENT | MCL_FUTURE).
    pub mlock: Outcome,
    /// /dev/cpu_dma_latency held at 0.
    pub cpu_dma_latency: Outcome,
}

/// Outcomes of the per-thread settings ([`apply_current_thread`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ThreadReport {
    /// sched_setaffinity to the requested CPU.
    pub affinity: Outcome,
    /// SCHED_FIFO at the requested priority.
    pub fifo: Outcome,
    /// Stack pages touched.
    pub stack_prefault: Outcome,
    /// PR_SET_TIMERSLACK.
    pub timer_slack: Outcome,
}

/// Everything an RT thread obtained, for start-up logging and degraded-mode decisions.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtReport {
    /// sched_setaffinity to the requested CPU.
    pub affinity: Outcome,
    /// SCHED_FIFO at the requested priority.
    pub fifo: Outcome,
    /// mlockall(MCL_CURRENT | MCL_FUTURE) (process-wide).
    pub mlock: Outcome,
    /// Stack pages touched.
    pub stack_prefault: Outcome,
    /// PR_SET_TIMERSLACK.
    pub timer_slack: Outcome,
    /// /dev/cpu_dma_latency held at 0 (process-wide).
    pub cpu_dma_latency: Outcome,
}

impl RtReport {
    /// Combine the process-wide and per-thread halves.
    pub fn from_parts(process: ProcessReport, thread: ThreadReport) -> Self {
        Self {
            affinity: thread.affinity,
            fifo: thread.fifo,
            mlock: process.mlock,
            stack_prefault: thread.stack_prefault,
            timer_slack: thread.timer_slack,
            cpu_dma_latency: process.cpu_dma_latency,
        }
    }

    /// One line per setting, e.g. `SCHED_FIFO: FAILED (pthread_setschedparam: EPERM: ...)`.
    pub fn summary_lines(&self) -> Vec<String> {
        [
            ("cpu affinity", &self.affinity),
            ("SCHED_FIFO", &self.fifo),
            ("mlockall", &self.mlock),
            ("stack prefault", &self.stack_prefault),
            ("timer slack", &self.timer_slack),
            ("cpu_dma_latency", &self.cpu_dma_latency),
        ]
        .iter()
        .map(|(what, outcome)| format!("{what}: {outcome}"))
        .collect()
    }

    /// SCHED_FIFO is in effect.
    pub fn fifo_ok(&self) -> bool {
        self.fifo.is_obtained()
    }

    /// Memory is locked.
    pub fn mlock_ok(&self) -> bool {
        self.mlock.is_obtained()
    }

    /// The thread is pinned.
    pub fn affinity_ok(&self) -> bool {
        self.affinity.is_obtained()
    }

    /// Nothing that was requested failed.
    pub fn all_requested_obtained(&self) -> bool {
        ![
            &self.affinity,
            &self.fifo,
            &self.mlock,
            &self.stack_prefault,
            &self.timer_slack,
            &self.cpu_dma_latency,
        ]
        .iter()
        .any(|o| o.is_failed())
    }
}

/// Keeps /dev/cpu_dma_latency open at 0 µs; the kernel drops the request when
/// the fd closes, i.e. when this guard is dropped (or the process exits).
#[derive(Debug)]
pub struct DmaLatencyGuard {
    _file: File,
}

impl DmaLatencyGuard {
    /// Open the PM-QoS device and request 0 µs wake-up latency.
    fn acquire() -> io::Result<Self> {
        let mut file = OpenOptions::new()
            .write(true)
            .open("/dev/cpu_dma_latency")?;
        // The device takes a binary native-endian i32 (µs); 0 = stay in C0/C1.
        file.write_all(&0i32.to_ne_bytes())?;
        Ok(Self { _file: file })
    }
}

impl Drop for DmaLatencyGuard {
    fn drop(&mut self) {
        // Keep the process-wide record truthful for threads spawned later.
        let mut rec = PROCESS_RECORD.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(report) = rec.as_mut() {
            report.cpu_dma_latency = Outcome::Failed("released: guard dropped".to_owned());
        }
    }
}

/// The last process-wide outcome, so [`spawn_rt_thread`] can hand threads a full
/// report: these settings are process state, so a process-global record fits.
static PROCESS_RECORD: Mutex<Option<ProcessReport>> = Mutex::new(None);

/// The process-wide outcomes recorded by the last [`apply_process_wide`]
/// (all `NotRequested` if it was never called).
pub fn process_report() -> ProcessReport {
    PROCESS_RECORD
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .clone()
        .unwrap_or_default()
}

/// Apply the process-wide half of `request` (mlockall, cpu_dma_latency); call
/// once from main before spawning RT threads, and keep the guard alive.
///
/// Note: with MCL_FUTURE and a finite RLIMIT_MEMLOCK (no CAP_IPC_LOCK), later
/// allocations beyond the limit fail; request memory locking only where the
/// limit is unlimited or the process is privileged.
pub fn apply_process_wide(request: &RtRequest) -> (ProcessReport, Option<DmaLatencyGuard>) {
    let mlock = if request.lock_memory {
        lock_all_memory()
    } else {
        Outcome::NotRequested
    };
    let (cpu_dma_latency, guard) = if request.hold_cpu_dma_latency {
        match DmaLatencyGuard::acquire() {
            Ok(guard) => (Outcome::Obtained, Some(guard)),
            Err(e) => (
                Outcome::Failed(format!("/dev/cpu_dma_latency: {}", describe_io(&e))),
                None,
            ),
        }
    } else {
        (Outcome::NotRequested, None)
    };
    let report = ProcessReport {
        mlock,
        cpu_dma_latency,
    };
    *PROCESS_RECORD.lock().unwrap_or_else(|e| e.into_inner()) = Some(report.clone());
    (report, guard)
}

/// Apply the per-thread half of `request` to the calling thread.
pub fn apply_current_thread(request: &RtRequest) -> ThreadReport {
    // Order matters: pin first so prefaulted pages are first-touched on the
    // right NUMA node, and switch to SCHED_FIFO last so the set-up work itself
    // never runs at RT priority.
    let affinity = request.cpu.map_or(Outcome::NotRequested, pin_to_cpu);
    let timer_slack = request
        .timer_slack_ns
        .map_or(Outcome::NotRequested, set_timer_slack);
    let stack_prefault = match request.prefault_stack_bytes {
        0 => Outcome::NotRequested,
        bytes => prefault_stack(bytes),
    };
    let fifo = request
        .fifo_priority
        .map_or(Outcome::NotRequested, set_fifo);
    ThreadReport {
        affinity,
        fifo,
        stack_prefault,
        timer_slack,
    }
}

/// Stack for RT threads: std's 2 MiB default unless the prefault needs more.
const MIN_RT_STACK: usize = 2 * 1024 * 1024;
/// Stack kept beyond the prefault for TLS, the closure and the cycle itself.
const STACK_MARGIN: usize = 512 * 1024;

/// Spawn a named thread, apply the per-thread settings inside it, and call `f`
/// with the full report (process-wide fields from [`process_report`]).
pub fn spawn_rt_thread<F, T>(
    name: impl Into<String>,
    request: RtRequest,
    f: F,
) -> io::Result<JoinHandle<T>>
where
    F: FnOnce(RtReport) -> T + Send + 'static,
    T: Send + 'static,
{
    let name = name.into();
    // std panics on interior NULs in thread names; refuse them as an error instead.
    if name.contains('\0') {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "thread name contains a NUL byte",
        ));
    }
    let stack = request
        .prefault_stack_bytes
        .saturating_add(STACK_MARGIN)
        .max(MIN_RT_STACK);
    std::thread::Builder::new()
        .name(name)
        .stack_size(stack)
        .spawn(move || {
            let thread = apply_current_thread(&request);
            f(RtReport::from_parts(process_report(), thread))
        })
}

/// Number of online CPUs (system-wide, ignoring this process's affinity mask).
pub fn online_cpus() -> usize {
    // SAFETY: sysconf has no memory-safety preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    match usize::try_from(n) {
        Ok(n) if n > 0 => n,
        _ => std::thread::available_parallelism().map_or(1, |n| n.get()),
    }
}

/// `call: ERRNO: text`, plus a hint for the usual missing-rights errnos.
fn failed(call: &str, errno: i32, hint: &str) -> Outcome {
    let mut reason = format!("{call}: {}", describe_errno(errno));
    if matches!(errno, libc::EPERM | libc::EACCES | libc::ENOMEM) && !hint.is_empty() {
        reason.push_str(" (");
        reason.push_str(hint);
        reason.push(')');
    }
    Outcome::Failed(reason)
}

fn lock_all_memory() -> Outcome {
    // SAFETY: mlockall has no memory-safety preconditions.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        Outcome::Obtained
    } else {
        failed(
            "mlockall",
            last_errno(),
            "needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK",
        )
    }
}

/// Keep the calling thread off `cpu` (the real-time cycle's CPU): its
/// current CPUs minus that one. For helper threads whose system calls
/// (file writes, fsync) would otherwise run in kernel mode on the cycle's
/// CPU, where a kernel without full preemption delays the cycle's wake-up
/// until they return. Not obtained (and nothing changed) when `cpu` is the
/// only CPU the thread may use.
pub fn keep_off_cpu(cpu: usize) -> Outcome {
    if cpu >= libc::CPU_SETSIZE as usize {
        return Outcome::Failed(format!("sched_setaffinity: cpu {cpu} >= CPU_SETSIZE"));
    }
    // SAFETY: cpu_set_t is a plain bitmap for which all-zero is valid.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 = calling thread.
    let rc =
        unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return failed("sched_getaffinity", last_errno(), "");
    }
    // SAFETY: `cpu` < CPU_SETSIZE was checked above.
    unsafe { libc::CPU_CLR(cpu, &mut set) };
    // SAFETY: `set` is a valid cpu_set_t.
    if unsafe { libc::CPU_COUNT(&set) } == 0 {
        return Outcome::Failed(format!("cpu {cpu} is the only CPU this thread may use"));
    }
    // SAFETY: as above.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc == 0 {
        Outcome::Obtained
    } else {
        failed("sched_setaffinity", last_errno(), "")
    }
}

fn pin_to_cpu(cpu: usize) -> Outcome {
    // CPU_SET indexes a fixed bitmap; out-of-range would be out of bounds.
    if cpu >= libc::CPU_SETSIZE as usize {
        return Outcome::Failed(format!("sched_setaffinity: cpu {cpu} >= CPU_SETSIZE"));
    }
    // SAFETY: cpu_set_t is a plain bitmap for which all-zero is valid (CPU_ZERO).
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `cpu` < CPU_SETSIZE was checked above.
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 = calling thread.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc == 0 {
        Outcome::Obtained
    } else {
        // EINVAL here usually means the CPU is offline or outside the cpuset.
        failed("sched_setaffinity", last_errno(), "")
    }
}

fn set_fifo(priority: i32) -> Outcome {
    // SAFETY: these have no memory-safety preconditions.
    let (lo, hi) = unsafe {
        (
            libc::sched_get_priority_min(libc::SCHED_FIFO),
            libc::sched_get_priority_max(libc::SCHED_FIFO),
        )
    };
    if !(lo..=hi).contains(&priority) {
        return Outcome::Failed(format!(
            "SCHED_FIFO priority {priority} outside {lo}..={hi}"
        ));
    }
    // SAFETY: sched_param is plain data; all-zero is valid before setting the field.
    let mut param: libc::sched_param = unsafe { std::mem::zeroed() };
    param.sched_priority = priority;
    // SAFETY: pthread_self() is the live calling thread; `param` is valid for the call.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    // pthread functions return the error number instead of setting errno.
    if rc == 0 {
        Outcome::Obtained
    } else {
        failed(
            "pthread_setschedparam(SCHED_FIFO)",
            rc,
            "needs CAP_SYS_NICE or RLIMIT_RTPRIO",
        )
    }
}

fn set_timer_slack(ns: u64) -> Outcome {
    // PR_SET_TIMERSLACK with 0 means "reset to the default" (50 µs), the
    // opposite of what a caller asking for 0 wants; 1 ns is the tightest value.
    let ns = libc::c_ulong::try_from(ns.max(1)).unwrap_or(libc::c_ulong::MAX);
    let zero: libc::c_ulong = 0;
    // SAFETY: PR_SET_TIMERSLACK takes an unsigned long and ignores the rest.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns, zero, zero, zero) };
    if rc == 0 {
        Outcome::Obtained
    } else {
        failed("prctl(PR_SET_TIMERSLACK)", last_errno(), "")
    }
}

/// Bytes kept free below the prefaulted region so the touch never hits the guard page.
const PREFAULT_SAFETY: usize = 64 * 1024;
/// Stack bytes touched per recursion frame.
const PREFAULT_CHUNK: usize = 8 * 1024;

fn prefault_stack(bytes: usize) -> Outcome {
    // Running off the stack is a SIGSEGV, not a panic, so check the headroom first.
    match stack_headroom() {
        Some(room) if room >= bytes.saturating_add(PREFAULT_SAFETY) => {
            touch_stack(bytes.div_ceil(PREFAULT_CHUNK));
            Outcome::Obtained
        }
        Some(room) => Outcome::Failed(format!(
            "stack prefault: {bytes} bytes requested but only {room} bytes of stack remain \
             (need {PREFAULT_SAFETY} spare)"
        )),
        None => Outcome::Failed("stack prefault: cannot determine the stack bounds".to_owned()),
    }
}

/// Bytes between the current stack position and the lowest usable stack address.
fn stack_headroom() -> Option<usize> {
    // SAFETY: pthread_attr_t is plain data, initialised by pthread_getattr_np.
    let mut attr: libc::pthread_attr_t = unsafe { std::mem::zeroed() };
    // SAFETY: `attr` is writable; pthread_self() is the live calling thread.
    if unsafe { libc::pthread_getattr_np(libc::pthread_self(), &mut attr) } != 0 {
        return None;
    }
    let mut low: *mut libc::c_void = std::ptr::null_mut();
    let mut size: libc::size_t = 0;
    // SAFETY: `attr` was initialised above; the out-pointers are valid.
    let rc = unsafe { libc::pthread_attr_getstack(&attr, &mut low, &mut size) };
    // SAFETY: `attr` was initialised by pthread_getattr_np and is destroyed once.
    unsafe { libc::pthread_attr_destroy(&mut attr) };
    if rc != 0 {
        return None;
    }
    // The stack grows down on every Linux target we run on: a local's address
    // approximates the stack pointer, and `low` is the floor.
    let marker = 0u8;
    let here = std::ptr::addr_of!(marker) as usize;
    Some(here.saturating_sub(low as usize))
}

/// Touch `frames` × PREFAULT_CHUNK bytes of stack, one recursion frame per chunk
/// (a runtime-sized stack array is impossible in Rust; recursion gives one).
#[inline(never)]
fn touch_stack(frames: usize) {
    let mut buf = [0u8; PREFAULT_CHUNK];
    let base = buf.as_mut_ptr();
    // Every 256 bytes is far denser than one write per page, whatever the
    // alignment of `buf`; volatile so the writes cannot be optimised away.
    for off in (0..PREFAULT_CHUNK).step_by(256) {
        // SAFETY: off < PREFAULT_CHUNK, so the write is inside `buf`.
        unsafe { std::ptr::write_volatile(base.add(off), 1) };
    }
    if frames > 1 {
        touch_stack(frames - 1);
    }
    // Keep `buf` alive past the recursive call so frames cannot be merged or
    // turned into a loop reusing one frame.
    std::hint::black_box(&buf);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_root() -> bool {
        // SAFETY: geteuid has no preconditions.
        unsafe { libc::geteuid() == 0 }
    }

    fn full_request() -> RtRequest {
        RtRequest {
            cpu: Some(0),
            fifo_priority: Some(10),
            lock_memory: false,
            prefault_stack_bytes: 256 * 1024,
            timer_slack_ns: Some(1_000),
            hold_cpu_dma_latency: false,
        }
    }

    #[test]
    fn spawned_rt_thread_reports_and_never_panics() {
        let handle = spawn_rt_thread("rt-test", full_request(), |report| {
            // SAFETY: no preconditions.
            let (cpu, policy) = unsafe { (libc::sched_getcpu(), libc::sched_getscheduler(0)) };
            (
                report,
                cpu,
                policy,
                std::thread::current().name().map(str::to_owned),
            )
        })
        .unwrap();
        let (report, cpu, policy, name) = handle.join().unwrap();
        assert_eq!(report.summary_lines().len(), 6);
        for line in report.summary_lines() {
            eprintln!("{line}");
        }
        assert_eq!(name.as_deref(), Some("rt-test"));
        assert!(
            report.stack_prefault.is_obtained(),
            "{}",
            report.stack_prefault
        );
        assert!(report.timer_slack.is_obtained(), "{}", report.timer_slack);
        if report.affinity_ok() {
            assert_eq!(cpu, 0);
        }
        if report.fifo_ok() {
            assert_eq!(policy, libc::SCHED_FIFO);
        }
        if is_root() {
            assert!(report.affinity_ok(), "{}", report.affinity);
            assert!(report.fifo_ok(), "{}", report.fifo);
        }
    }

    #[test]
    fn impossible_requests_fail_gracefully() {
        let request = RtRequest {
            cpu: Some(100_000),
            fifo_priority: Some(1_000),
            prefault_stack_bytes: 64 * 1024 * 1024,
            ..RtRequest::default()
        };
        // spawn_rt_thread would size the stack to fit the prefault, so use a
        // small plain thread to exercise the headroom check.
        let thread = std::thread::Builder::new()
            .stack_size(256 * 1024)
            .spawn(move || apply_current_thread(&request))
            .unwrap()
            .join()
            .unwrap();
        assert!(thread.affinity.is_failed(), "{}", thread.affinity);
        assert!(thread.fifo.is_failed(), "{}", thread.fifo);
        assert!(
            thread.stack_prefault.is_failed(),
            "{}",
            thread.stack_prefault
        );
        assert_eq!(thread.timer_slack, Outcome::NotRequested);
    }

    #[test]
    fn offline_cpu_reports_errno_text() {
        // CPU 1000 is below CPU_SETSIZE but offline on any machine we test on.
        assert!(online_cpus() < 1000);
        let report = std::thread::spawn(|| pin_to_cpu(1000)).join().unwrap();
        match report {
            Outcome::Failed(reason) => assert!(
                reason.starts_with("sched_setaffinity: EINVAL: "),
                "{reason}"
            ),
            other => panic!("expected failure, got {other}"),
        }
    }

    #[test]
    fn nul_in_thread_name_is_an_error_not_a_panic() {
        let err = spawn_rt_thread("bad\0name", RtRequest::default(), |_| ()).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
    }

    #[test]
    fn default_request_touches_nothing() {
        let thread = std::thread::spawn(|| apply_current_thread(&RtRequest::default()))
            .join()
            .unwrap();
        assert_eq!(thread, ThreadReport::default());
        let report = RtReport::from_parts(ProcessReport::default(), thread);
        assert!(report.all_requested_obtained());
        assert!(!report.fifo_ok() && !report.mlock_ok() && !report.affinity_ok());
    }

    #[test]
    fn process_wide_settings() {
        // Lock memory only as root: unprivileged MCL_FUTURE under a small
        // RLIMIT_MEMLOCK could make later allocations in the test binary fail.
        let request = RtRequest {
            lock_memory: is_root(),
            hold_cpu_dma_latency: true,
            ..RtRequest::default()
        };
        let (report, guard) = apply_process_wide(&request);
        for line in RtReport::from_parts(report.clone(), ThreadReport::default()).summary_lines() {
            eprintln!("{line}");
        }
        assert_eq!(guard.is_some(), report.cpu_dma_latency.is_obtained());
        assert_eq!(process_report(), report);
        if is_root() {
            assert!(report.mlock.is_obtained(), "{}", report.mlock);
            // SAFETY: undoing our own mlockall; no preconditions.
            unsafe { libc::munlockall() };
        } else {
            assert_eq!(report.mlock, Outcome::NotRequested);
        }
        if guard.is_some() {
            drop(guard);
            assert!(process_report().cpu_dma_latency.is_failed());
        }
    }

    #[test]
    fn summary_lines_read_well() {
        let report = RtReport {
            fifo: Outcome::Failed(
                "pthread_setschedparam(SCHED_FIFO): EPERM: operation not permitted".into(),
            ),
            affinity: Outcome::Obtained,
            ..RtReport::default()
        };
        let lines = report.summary_lines();
        assert_eq!(lines[0], "cpu affinity: obtained");
        assert_eq!(
            lines[1],
            "SCHED_FIFO: FAILED (pthread_setschedparam(SCHED_FIFO): EPERM: operation not permitted)"
        );
        assert_eq!(lines[2], "mlockall: not requested");
        assert!(!report.all_requested_obtained());
    }

    #[test]
    fn online_cpus_is_positive() {
        assert!(online_cpus() >= 1);
    }
}
