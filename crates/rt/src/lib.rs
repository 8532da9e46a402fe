//! Cycle machinery shared by the controller and the plant emulator: clocks,
//! absolute-deadline scheduling, latency statistics, real-time thread setup
//! and heartbeat supervision; and the process conventions (exit codes,
//! logging set-up) every binary shares.
//!
//! The pure parts ([`schedule`], [`stats`], [`watchdog`], [`clock::ManualClock`])
//! do no OS calls so they can be tested deterministically; the OS-facing parts
//! ([`clock::MonotonicClock`], [`clock::sleep_until_ns`], [`thread`]) are thin
//! wrappers that report failures instead of panicking, because a soft-PLC must
//! still start (degraded, and saying so) on a machine without RT rights.
//!
//! A typical cycle:
//!
//! ```no_run
//! use shield_rt::{Clock, MonotonicClock, Schedule, LatencyHistogram, sleep_until_ns};
//!
//! let clock = MonotonicClock;
//! let mut schedule = Schedule::new(clock.now_ns() + 1_000_000, 1_000_000)?;
//! let mut wake = LatencyHistogram::new();
//! loop {
//!     sleep_until_ns(schedule.next_deadline());
//!     let tick = schedule.on_wake(clock.now_ns());
//!     wake.record(tick.wake_latency_ns);
//!     // ... run the control law with dt = tick.elapsed_ns ...
//!     let _done = schedule.on_done(clock.now_ns());
//! #   break;
//! }
//! # Ok::<(), shield_rt::ScheduleError>(())
//! ```

// Tests may unwrap (the workspace denies it only for production code paths).
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod clock;
pub mod notify;
pub mod process;
pub mod schedule;
pub mod stats;
mod sys;
pub mod thread;
pub mod watchdog;

pub use clock::{Clock, ManualClock, MonotonicClock, sleep_until_ns};
pub use notify::SdNotify;
pub use process::{EXIT_CONFIG, EXIT_RUNTIME, init_logging};
pub use schedule::{Completion, Schedule, ScheduleError, Tick};
pub use stats::{BucketCounts, LatencyHistogram};
pub use thread::{
    DmaLatencyGuard, Outcome, ProcessReport, RtReport, RtRequest, ThreadReport,
    apply_current_thread, apply_process_wide, keep_off_cpu, online_cpus, spawn_rt_thread,
};
pub use watchdog::{Heartbeat, HeartbeatMonitor, Liveness, StallDetector};
