//! The loops that pace a plant end: an adapter implements [`PlantIo`] ("write the
//! actuator, read the sensors") and hands it to [`serve`] (or [`run`] on an opened
//! [`PlantEnd`]); the loop does everything else the contract asks (board, gate, timeout,
//! safe behaviour, stamping, heartbeat).
//!
//! * [`Pacing::Periodic`]: absolute deadlines at the period (`shield_rt::Schedule`, late
//!   wakes counted and skipped, never bursted). Each tick: let the elapsed interval pass
//!   with the thrust written last tick, read the board, write the thrust now in effect,
//!   read the sensors, publish (valid at the tick's deadline unless the sample carries its
//!   own sampling time).
//! * [`Pacing::Lockstep`]: wait for "command ready" (at most one period), read the board;
//!   a new board value (accepted or rejected: the controller waits for an answer) is
//!   answered by exactly one period of plant time and one measurement, valid at the
//!   command's deadline plus one period (the controller's next deadline). Deadlines the
//!   controller skipped first pass with the thrust held before, so plant time follows the
//!   controller's deadline clock. Without commands for the timeout the plant runs
//!   periodically in its safe behaviour until commands return.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::config::Config as IoxConfig;
use shield_protocol::{LinkMismatch, ProcessState, SERVICE_COMMAND, SchemaMismatch};
use shield_rt::{Clock, MonotonicClock, Schedule, ScheduleError, sleep_until_ns};

use crate::end::{Pacing, PlantEnd, PlantEndSettings};
use crate::ports::{OpenError, WaitError};
use crate::stamp::Sample;

/// Longest controller pause a lockstep plant bridges by holding the thrust; longer pauses
/// are the missing-command timeout's business.
pub const MAX_LOCKSTEP_GAP_PERIODS: u64 = 100;

/// The plant's side of an adapter: its actuator and its sensors.
///
/// Simulated plants integrate in [`PlantIo::advance`]; hardware leaves it as it is (its
/// time passes by itself).
pub trait PlantIo {
    /// What the plant's I/O can fail with (the loop ends with [`RunError::Plant`]).
    type Error: std::error::Error + Send + Sync + 'static;

    /// Apply thrust `f_u_n` [N] from now on. Always finite and in (0, P_max]: the gate has
    /// validated it, or it is the safe thrust.
    fn write_thrust(&mut self, f_u_n: f64) -> Result<(), Self::Error>;

    /// Let `dt_ns` of plant time pass with the thrust written last.
    fn advance(&mut self, dt_ns: u64) -> Result<(), Self::Error> {
        let _ = dt_ns;
        Ok(())
    }

    /// Read the sensors (and the actuator's feedback) now.
    fn read_sensors(&mut self) -> Result<Sample, Self::Error>;
}

/// How long and how fast a loop runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunOptions {
    /// The period [ns]: periodic ticks, one lockstep step, the lockstep wait.
    pub period_ns: u64,
    /// Stop after this long [ns]; `None` = until `stop` is set.
    pub duration_ns: Option<u64>,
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
    /// Measurements or heartbeats that could not be sent, or samples whose time of
    /// validity did not increase.
    pub send_errors: u64,
}

/// A loop ended with a failure.
#[derive(Debug, thiserror::Error)]
pub enum RunError<E: std::error::Error + 'static> {
    /// The ports could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// The controller speaks another schema: refused.
    #[error("refusing the controller's commands on {SERVICE_COMMAND:?}: {0}")]
    Schema(SchemaMismatch),
    /// The controller's link parameters differ from this plant end's: refused before its
    /// commands are read again (a configuration error: exit code 2).
    #[error("{0}")]
    LinkParams(LinkMismatch),
    /// Waiting for "command ready" failed.
    #[error(transparent)]
    Wait(#[from] WaitError),
    /// The period is not usable.
    #[error("cycle schedule: {0}")]
    Schedule(#[from] ScheduleError),
    /// The plant's own I/O failed.
    #[error("plant I/O: {0}")]
    Plant(#[source] E),
}

/// Open a [`PlantEnd`] with `settings` and [`run`] it: the whole plant end in one call.
pub fn serve<P: PlantIo>(
    iox: &IoxConfig,
    settings: PlantEndSettings,
    plant: &mut P,
    opts: &RunOptions,
    stop: &AtomicBool,
) -> Result<Summary, RunError<P::Error>> {
    let mut end = PlantEnd::open(iox, settings, MonotonicClock.now_ns())?;
    run(&mut end, plant, opts, stop)
}

/// Run the plant end until `stop` is set or the duration has passed (see the module doc).
pub fn run<P: PlantIo>(
    end: &mut PlantEnd,
    plant: &mut P,
    opts: &RunOptions,
    stop: &AtomicBool,
) -> Result<Summary, RunError<P::Error>> {
    let clock = MonotonicClock;
    let period_ns = opts.period_ns;
    if period_ns == 0 {
        return Err(RunError::Schedule(ScheduleError::ZeroPeriod));
    }
    let period = Duration::from_nanos(period_ns);
    let lockstep = end.settings().pacing == Pacing::Lockstep;
    let mut summary = Summary::default();

    let start = clock.now_ns();
    plant
        .write_thrust(end.thrust_n())
        .map_err(RunError::Plant)?;
    let initial = plant.read_sensors().map_err(RunError::Plant)?;
    let _ = end.publish(&initial, initial.t_valid_ns.unwrap_or(start));
    end.heartbeat(ProcessState::Starting, start);
    let end_ns = opts.duration_ns.map(|d| start.saturating_add(d));
    let mut schedule: Option<Schedule> = None;
    // Lockstep plant time on the controller's deadline clock: the validity of the last
    // lockstep measurement (None until the first command, and again after the safe
    // behaviour).
    let mut lock_clock_ns: Option<u64> = None;

    while !stop.load(Ordering::Relaxed) {
        let now = clock.now_ns();
        if end_ns.is_some_and(|e| now >= e) {
            break;
        }
        if lockstep && !end.gate().is_safe() {
            schedule = None;
            end.wait_command_ready(period)?;
            let held = end.thrust_n();
            end.check_link().map_err(RunError::LinkParams)?;
            let polled = end.poll(&clock).map_err(RunError::Schema)?;
            let now = clock.now_ns();
            if polled.offer.verdict.is_new() {
                // The command's deadline (never after now: the gate rejects commands from
                // the future, but a rejected one is answered too).
                let mut base = polled.command.t_valid_ns.min(now);
                if lock_clock_ns.is_none() {
                    // The first answer (after start or the safe behaviour) is valid after
                    // the measurement before it, even if the board held an old command.
                    base = base.max(end.last_t_valid_ns().unwrap_or(0));
                }
                let gap = lock_clock_ns.map_or(0, |t| {
                    base.saturating_sub(t)
                        .min(MAX_LOCKSTEP_GAP_PERIODS * period_ns)
                });
                if gap > 0 {
                    plant.write_thrust(held).map_err(RunError::Plant)?;
                    plant.advance(gap).map_err(RunError::Plant)?;
                }
                plant
                    .write_thrust(end.thrust_n())
                    .map_err(RunError::Plant)?;
                plant.advance(period_ns).map_err(RunError::Plant)?;
                // A stale or repeated command (rejected, still answered) must not move the
                // time of validity backwards.
                let valid = (base + period_ns).max(end.last_t_valid_ns().map_or(0, |t| t + 1));
                lock_clock_ns = Some(valid);
                let s = plant.read_sensors().map_err(RunError::Plant)?;
                let _ = end.publish(&s, s.t_valid_ns.unwrap_or(valid));
            }
        } else {
            // Periodic, or the safe behaviour of a lockstep plant: real time at the period.
            lock_clock_ns = None;
            let sched = match &mut schedule {
                Some(s) => s,
                None => schedule.insert(Schedule::new(clock.now_ns() + period_ns, period_ns)?),
            };
            sleep_until_ns(sched.next_deadline());
            let tick = sched.on_wake(clock.now_ns());
            summary.skipped_periods += tick.skipped;
            plant.advance(tick.elapsed_ns).map_err(RunError::Plant)?;
            end.drain_command_ready();
            end.check_link().map_err(RunError::LinkParams)?;
            end.poll(&clock).map_err(RunError::Schema)?;
            plant
                .write_thrust(end.thrust_n())
                .map_err(RunError::Plant)?;
            let s = plant.read_sensors().map_err(RunError::Plant)?;
            let _ = end.publish(&s, s.t_valid_ns.unwrap_or(tick.deadline_ns));
            let done = sched.on_done(clock.now_ns());
            if done.overrun {
                summary.overruns += 1;
                summary.skipped_periods += done.skipped;
            }
        }

        let now = clock.now_ns();
        if end.heartbeat_if_due(now)
            && lockstep
            && !end.gate().ever_commanded()
            && !end.gate().is_safe()
        {
            // Frozen before the first command: a controller that subscribed after the
            // initial measurement still gets it.
            end.refresh_connections();
        }
    }

    end.heartbeat(ProcessState::ShuttingDown, clock.now_ns());
    let counts = end.counts();
    summary.measurements = counts.measurements;
    summary.send_errors = counts.send_errors + counts.stamp_errors;
    summary.commands_applied = counts.gate.applied;
    summary.commands_rejected = counts.gate.rejected;
    summary.safe_entries = counts.gate.safe_entries;
    Ok(summary)
}
