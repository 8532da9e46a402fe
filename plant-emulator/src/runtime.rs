//! The emulator's loop: paces the pure core (lockstep on "command ready", or an
//! absolute-deadline schedule), moves data between it and the [`Link`], manages the
//! command board's life (open, drop on controller loss, periodic re-open) and the heartbeat.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::config::Config as IoxConfig;
use shield_config::EmulatorMode;
use shield_protocol::{
    Heartbeat, ProcessState, Role, SCHEMA_VERSION, SERVICE_COMMAND, SchemaMismatch, ThrustCommand,
};
use shield_rt::{
    Clock, MonotonicClock, Outcome, RtRequest, Schedule, ScheduleError, apply_current_thread,
    sleep_until_ns,
};
use tracing::{debug, info, warn};

use crate::config::Config;
use crate::engine::{Emulator, EmulatorSettings, Offer, Verdict};
use crate::link::{CommandBoard, Link, LinkError, remove_stale_nodes};

/// Retry interval while the command board cannot be opened [ns].
const BOARD_RETRY_NS: u64 = 100_000_000;
/// In the safe behaviour, a re-opened board is held this long before it is released again,
/// so that a restarted controller (which must create a new board) gets its chance [ns].
const BOARD_PROBE_NS: u64 = 100_000_000;
/// Heartbeat interval [ns].
const HEARTBEAT_NS: u64 = 100_000_000;

/// How this run is paced and how long it lasts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunOptions {
    /// Pacing mode.
    pub mode: EmulatorMode,
    /// Stop after this much run time [s]; `None` = until signalled.
    pub duration_s: Option<f64>,
}

/// What a run did, for the exit log line.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Summary {
    /// Measurements published.
    pub measurements: u64,
    /// Commands whose thrust was applied.
    pub commands_applied: u64,
    /// New commands rejected.
    pub commands_rejected: u64,
    /// Entries into the safe behaviour.
    pub safe_entries: u64,
    /// Periodic cycles that finished after their next deadline.
    pub overruns: u64,
    /// Periodic deadlines skipped (late wake or overrun).
    pub skipped_periods: u64,
    /// Measurements or heartbeats that could not be sent.
    pub send_errors: u64,
}

/// A run ended with a failure (exit code 1).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The link could not be set up.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The controller speaks another schema: refused.
    #[error("refusing the controller's commands on {SERVICE_COMMAND:?}: {0}")]
    Schema(SchemaMismatch),
    /// Waiting for "command ready" failed.
    #[error("waiting for the command-ready event failed: {0}")]
    Wait(String),
    /// The cycle period is not usable.
    #[error("cycle schedule: {0}")]
    Schedule(#[from] ScheduleError),
}

/// The core's settings from a validated config.
#[must_use]
pub fn settings_from(cfg: &Config, mode: EmulatorMode) -> EmulatorSettings {
    EmulatorSettings {
        params: cfg.plant.params,
        initial: cfg.plant.initial,
        max_substep_s: cfg.plant_max_substep_s,
        p_max_n: cfg.link.p_max_n,
        command_timeout_s: cfg.emulator.command_timeout_s,
        safe_thrust_n: cfg.emulator.safe_thrust_n,
        noise_x1_m: cfg.emulator.noise_x1_m,
        noise_x2_mps: cfg.emulator.noise_x2_mps,
        quantization_x1_m: cfg.emulator.quantization_x1_m,
        noise_seed: cfg.emulator.noise_seed,
        lockstep: mode == EmulatorMode::Lockstep,
    }
}

/// Name of a mode as on the command line (`emulator.mode`).
#[must_use]
pub fn mode_name(mode: EmulatorMode) -> &'static str {
    mode.name()
}

/// Ask for SCHED_FIFO below the controller (rt.fifo_priority - 10, at least 1), no pinning.
fn request_realtime(cfg: &Config) {
    let Some(prio) = cfg.rt.fifo_priority.map(|p| (p - 10).max(1)) else {
        info!("SCHED_FIFO not requested (rt.fifo_priority = 0): normal scheduling");
        return;
    };
    let request = RtRequest {
        fifo_priority: Some(prio),
        timer_slack_ns: cfg.rt.timer_slack_ns,
        ..RtRequest::default()
    };
    let report = apply_current_thread(&request);
    match &report.fifo {
        Outcome::Failed(reason) => {
            warn!(
                "SCHED_FIFO priority {prio} refused ({reason}); continuing with normal scheduling"
            );
        }
        outcome => info!(
            "SCHED_FIFO priority {prio}: {outcome}; timer slack: {}",
            report.timer_slack
        ),
    }
}

/// Mutable loop state that is not the core's.
struct Loop<'a> {
    link: &'a Link,
    iox: &'a IoxConfig,
    clock: MonotonicClock,
    mode: EmulatorMode,
    period_ns: u64,
    period_s: f64,
    board: Option<CommandBoard>,
    board_next_try_ns: u64,
    board_opened_ns: u64,
    waiting_logged: bool,
    rejecting: bool,
    summary: Summary,
    send_error_logged: bool,
    hb_seq: u64,
}

impl Loop<'_> {
    fn publish(&mut self, m: shield_protocol::PlantMeasurement) {
        match self.link.publish(m) {
            Ok(()) => self.summary.measurements += 1,
            Err(e) => {
                self.summary.send_errors += 1;
                if !self.send_error_logged {
                    warn!(
                        "measurement {} not published: {e} (counted; further errors are only counted)",
                        m.seq
                    );
                    self.send_error_logged = true;
                }
            }
        }
    }

    fn heartbeat(&mut self, state: ProcessState) {
        self.hb_seq += 1;
        let hb = Heartbeat {
            seq: self.hb_seq,
            t_valid_ns: self.clock.now_ns(),
            schema_version: SCHEMA_VERSION,
            role: Role::Emulator.as_u32(),
            pid: std::process::id(),
            state: state.as_u32(),
        };
        if self.link.heartbeat(hb).is_err() {
            self.summary.send_errors += 1;
        }
    }

    /// Open, release or re-open the command board as the link state requires.
    fn manage_board(&mut self, emu: &mut Emulator, now: u64) {
        let safe = emu.gate().is_safe();
        if self.board.is_some() {
            if safe && now.saturating_sub(self.board_opened_ns) >= BOARD_PROBE_NS {
                debug!(
                    "no command on the re-opened board: releasing it for a restarted controller"
                );
                self.board = None;
                self.board_next_try_ns = now + BOARD_RETRY_NS;
            }
            return;
        }
        if now < self.board_next_try_ns {
            return;
        }
        match self.link.open_command_board() {
            Ok(board) => {
                let cmd = board.read();
                emu.on_board_opened(&cmd);
                if safe {
                    debug!(
                        "command board re-opened (holds seq {}), probing for commands",
                        cmd.seq
                    );
                } else {
                    info!(
                        "command board {SERVICE_COMMAND:?} open (holds seq {})",
                        cmd.seq
                    );
                }
                self.board = Some(board);
                self.board_opened_ns = now;
            }
            Err(e) => {
                if !self.waiting_logged {
                    info!(
                        "waiting for the controller's command board {SERVICE_COMMAND:?} ({e}); retrying every 100 ms"
                    );
                    self.waiting_logged = true;
                }
                if safe {
                    // A crashed controller's node may still pin its old board.
                    let (cleaned, _) = remove_stale_nodes(self.iox);
                    if cleaned > 0 {
                        info!("removed stale resources of {cleaned} dead iceoryx2 node(s)");
                    }
                }
                self.board_next_try_ns = now + BOARD_RETRY_NS;
            }
        }
    }

    /// Offer the board's command to the core; logs transitions; `Err` on schema mismatch.
    fn poll_command(
        &mut self,
        emu: &mut Emulator,
        now: u64,
    ) -> Result<(Offer, ThrustCommand), RunError> {
        let Some(board) = &self.board else {
            return Ok((
                Offer {
                    verdict: Verdict::NotNew,
                    resumed_after_ns: None,
                },
                ThrustCommand::default(),
            ));
        };
        let cmd = board.read();
        let first = !emu.gate().ever_commanded();
        let offer = emu.offer(&cmd, now);
        match offer.verdict {
            Verdict::SchemaMismatch(e) => return Err(RunError::Schema(e)),
            Verdict::NotNew => return Ok((offer, cmd)),
            Verdict::Accepted => {
                if self.rejecting {
                    info!("command {} accepted again: {} N", cmd.seq, cmd.f_u_n);
                    self.rejecting = false;
                }
                if first {
                    info!("first command (seq {}) applied: {} N", cmd.seq, cmd.f_u_n);
                }
            }
            Verdict::Rejected(r) => {
                if !self.rejecting {
                    warn!(
                        "command {} rejected: {r}; keeping {} N (command seq {}); further rejections are counted",
                        cmd.seq,
                        emu.gate().f_u_n(),
                        emu.gate().applied_seq()
                    );
                    self.rejecting = true;
                }
            }
        }
        if let Some(after) = offer.resumed_after_ns {
            info!(
                "controller back: commands resumed after {:.1} ms of safe behaviour; back to {} mode",
                after as f64 * 1e-6,
                mode_name(self.mode)
            );
        }
        Ok((offer, cmd))
    }
}

/// Longest controller pause the lockstep plant bridges by holding the thrust;
/// longer pauses are the missing-command timeout's business.
const MAX_LOCKSTEP_GAP_PERIODS: u64 = 100;

/// Run the emulator until `stop` is set or the duration has passed.
pub fn run(
    cfg: &Config,
    iox: &IoxConfig,
    opts: &RunOptions,
    stop: &AtomicBool,
) -> Result<Summary, RunError> {
    let link = Link::open(iox)?;
    let lockstep = opts.mode == EmulatorMode::Lockstep;
    // Both modes: in lockstep the answer must be back before the
    // controller's next deadline, so the emulator must not wait behind
    // ordinary tasks either.
    request_realtime(cfg);
    let period_s = cfg.link.period_s;
    let period_ns = cfg.link.period_ns();
    let period = Duration::from_nanos(period_ns);
    let clock = MonotonicClock;
    let mut l = Loop {
        link: &link,
        iox,
        clock,
        mode: opts.mode,
        period_ns,
        period_s,
        board: None,
        board_next_try_ns: 0,
        board_opened_ns: 0,
        waiting_logged: false,
        rejecting: false,
        summary: Summary::default(),
        send_error_logged: false,
        hb_seq: 0,
    };

    let start = clock.now_ns();
    let mut emu = Emulator::new(settings_from(cfg, opts.mode), start);
    let initial = emu.measure(start);
    l.publish(initial);
    l.heartbeat(ProcessState::Starting);
    let end_ns = opts
        .duration_s
        .map(|d| start.saturating_add((d * 1e9) as u64));
    let mut schedule: Option<Schedule> = None;
    // Lockstep plant time on the controller's deadline clock (None until the
    // first command, and again after safe behaviour).
    let mut lock_clock_ns: Option<u64> = None;
    let mut next_hb = start + HEARTBEAT_NS;

    while !stop.load(Ordering::Relaxed) {
        let now = clock.now_ns();
        if end_ns.is_some_and(|end| now >= end) {
            break;
        }
        l.manage_board(&mut emu, now);

        if lockstep && !emu.gate().is_safe() {
            // Lockstep: one command -> one period integrated -> one measurement.
            // Plant time follows the controller's deadlines: a command valid
            // from D after the controller skipped deadlines first lets the
            // previous thrust act until D, then acts for one period; the
            // measurement is valid at D + period, the next deadline.
            schedule = None;
            l.link.wait_command_ready(period).map_err(RunError::Wait)?;
            let held = emu.gate().f_u_n();
            let (offer, cmd) = l.poll_command(&mut emu, clock.now_ns())?;
            if offer.verdict.is_new() {
                let gap = match lock_clock_ns {
                    Some(t) if cmd.t_valid_ns > t => {
                        (cmd.t_valid_ns - t).min(MAX_LOCKSTEP_GAP_PERIODS * l.period_ns)
                    }
                    _ => 0,
                };
                emu.hold_for(gap, held);
                let valid = cmd.t_valid_ns.saturating_add(l.period_ns);
                lock_clock_ns = Some(valid);
                let m = emu.step_s(l.period_s, valid);
                l.publish(m);
            }
        } else {
            // Free running, or the safe behaviour of either mode: real time at the period.
            lock_clock_ns = None;
            let sched = match &mut schedule {
                Some(s) => s,
                None => schedule.insert(Schedule::new(clock.now_ns() + l.period_ns, l.period_ns)?),
            };
            sleep_until_ns(sched.next_deadline());
            let tick = sched.on_wake(clock.now_ns());
            l.summary.skipped_periods += tick.skipped;
            l.link.drain_command_ready();
            l.poll_command(&mut emu, clock.now_ns())?;
            let m = emu.step(tick.elapsed_ns, tick.deadline_ns);
            l.publish(m);
            let done = sched.on_done(clock.now_ns());
            if done.overrun {
                l.summary.overruns += 1;
                l.summary.skipped_periods += done.skipped;
            }
        }

        let now = clock.now_ns();
        if let Some(silent_ns) = emu.poll_timeout(now) {
            let who = if emu.gate().ever_commanded() {
                "controller lost: no new command"
            } else {
                "no controller yet: no command since start"
            };
            warn!(
                "{who} for {:.1} ms (timeout {:.1} ms); safe behaviour: applying {} N, integrating in real time every {} ms, releasing the command board",
                silent_ns as f64 * 1e-6,
                emu.gate().timeout_ns() as f64 * 1e-6,
                emu.gate().f_u_n(),
                l.period_s * 1e3
            );
            l.board = None;
            l.board_next_try_ns = now + BOARD_RETRY_NS;
        }
        if now >= next_hb {
            next_hb = now + HEARTBEAT_NS;
            let state = if emu.gate().is_safe() {
                ProcessState::Safe
            } else if emu.gate().ever_commanded() {
                ProcessState::Running
            } else {
                ProcessState::Starting
            };
            l.heartbeat(state);
            if lockstep && !emu.gate().ever_commanded() && !emu.gate().is_safe() {
                l.link.refresh_connections();
            }
        }
    }

    l.heartbeat(ProcessState::ShuttingDown);
    let counts = emu.gate().counts();
    l.summary.commands_applied = counts.applied;
    l.summary.commands_rejected = counts.rejected;
    l.summary.safe_entries = counts.safe_entries;
    Ok(l.summary)
}
