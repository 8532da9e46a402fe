//! The 1 kHz cycle: wait for the absolute deadline, take the newest
//! measurement without blocking, step the controller program with the real
//! elapsed time, send the interlocked command, hand a record to the non-RT
//! side. Nothing here allocates, locks, logs or blocks (but the deadline
//! sleep); the allocation test in `tests/` counts every cycle.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crossbeam::queue::ArrayQueue;
use shield_control::controller::{Input, Output};
use shield_control::{Controller, Fault};
use shield_protocol::{
    CommandMode, OperatorAction, OperatorRequest, OperatorResponse, PlantMeasurement, ResponseCode,
    SCHEMA_VERSION, ThrustCommand, measurement_status,
};
use shield_rt::{Clock, Heartbeat, Schedule};

use super::link::{LinkMonitor, LinkView, Rejection};

/// The plant side as the cycle sees it: a non-blocking receive of the
/// newest measurement and a non-blocking send of the command.
pub trait Link {
    /// The newest measurement since the last call, if any.
    fn receive(&mut self) -> Option<PlantMeasurement>;
    /// Publish the command (must not block or allocate).
    fn send(&mut self, cmd: &ThrustCommand);
}

/// Everything one cycle produced, for recording, telemetry and metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleRecord {
    /// Cycle (deadline) index.
    pub index: u64,
    /// Deadline of this cycle [ns, monotonic].
    pub deadline_ns: u64,
    /// Controller time [s] since the start of the schedule.
    pub t: f64,
    /// dt used by the law [s].
    pub dt: f64,
    /// The measurement used (zeroed before the first).
    pub measurement: PlantMeasurement,
    /// Whether it arrived this cycle.
    pub fresh: bool,
    /// Age of the measurement at the deadline [ns].
    pub age_ns: u64,
    /// Link fault reported this cycle.
    pub link_fault: Option<Fault>,
    /// The latest rejection reason, if any.
    pub rejection: Option<Rejection>,
    /// Controller output (None while waiting for the first measurement).
    pub out: Option<Output>,
    /// Thrust sent [N].
    pub f_u_sent_n: f64,
    /// Command mode sent.
    pub mode: CommandMode,
    /// Wake-up latency against the deadline [ns].
    pub wake_latency_ns: u64,
    /// Compute time of this cycle [ns].
    pub compute_ns: u64,
    /// Overruns so far.
    pub overruns: u64,
    /// Skipped cycles so far.
    pub skipped: u64,
    /// Executed cycles so far.
    pub executed: u64,
    /// Measurements rejected so far.
    pub rejected: u64,
    /// Measurement sequence numbers missed so far.
    pub sequence_gaps: u64,
    /// Records dropped because the queue was full, so far.
    pub dropped_records: u64,
    /// Current speed setpoint [m/s].
    pub v_set_mps: f64,
}

/// Queues and flags shared with the non-real-time threads.
#[derive(Debug)]
pub struct Shared {
    /// Cycle records to the recorder (bounded, lock-free).
    pub records: ArrayQueue<CycleRecord>,
    /// Operator requests to the cycle.
    pub requests: ArrayQueue<OperatorRequest>,
    /// Responses back to the operator server.
    pub responses: ArrayQueue<OperatorResponse>,
    /// Set to stop the cycle (signal, duration).
    pub stop: AtomicBool,
    /// Set by the cycle once it has run a cycle on a good measurement.
    pub first_good_cycle: AtomicBool,
    /// Set by the cycle when it has finished (after the stopping ramp).
    pub finished: AtomicBool,
    /// Bumped once per cycle (the supervisor's watchdog input).
    pub heartbeat: Heartbeat,
    /// Test hook: while non-zero the cycle spins this many ms once
    /// (a stalled cycle on purpose, for watchdog tests).
    pub stall_ms: AtomicU64,
}

impl Shared {
    /// Queues sized for `record_capacity` cycles of buffering.
    pub fn new(record_capacity: usize) -> Arc<Self> {
        Arc::new(Self {
            records: ArrayQueue::new(record_capacity.max(16)),
            requests: ArrayQueue::new(64),
            responses: ArrayQueue::new(64),
            stop: AtomicBool::new(false),
            first_good_cycle: AtomicBool::new(false),
            finished: AtomicBool::new(false),
            heartbeat: Heartbeat::new(),
            stall_ms: AtomicU64::new(0),
        })
    }
}

/// Settings of the cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleSettings {
    /// Operator speed limit V_max [m/s].
    pub velocity_max_mps: f64,
    /// Cycles to keep running after a stop request (the stopping ramp).
    pub stop_cycles: u64,
}

/// Hooks around each cycle's body (tests count allocations inside it).
pub trait Probe {
    /// Called right after the wake-up.
    fn begin(&mut self) {}
    /// Called right before going to sleep.
    fn end(&mut self) {}
}

/// No hooks.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProbe;
impl Probe for NoProbe {}

/// State of the cycle.
#[derive(Debug)]
pub struct Cycle {
    controller: Controller,
    started: bool,
    link: LinkMonitor,
    settings: CycleSettings,
    cmd_seq: u64,
    dropped: u64,
    /// Time of validity of the last sample the law ran on [ns].
    last_used_t_valid_ns: u64,
    /// The last output (held while a sample is merely late).
    last_out: Option<Output>,
    /// Start of the schedule [ns]: time zero of the controller.
    t0_ns: u64,
}

impl Cycle {
    /// A cycle around `controller`; the controller takes over at the first
    /// good measurement.
    pub fn new(controller: Controller, link: LinkMonitor, settings: CycleSettings) -> Self {
        Self {
            controller,
            started: false,
            link,
            settings,
            cmd_seq: 0,
            dropped: 0,
            last_used_t_valid_ns: 0,
            last_out: None,
            t0_ns: 0,
        }
    }

    /// The controller program.
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    fn apply_request(&mut self, t: f64, r: &OperatorRequest) -> OperatorResponse {
        let mut resp = OperatorResponse {
            request_id: r.request_id,
            accepted: 0,
            code: ResponseCode::Ok.as_u32(),
            applied_value_mps: f64::NAN,
            ..OperatorResponse::default()
        };
        let code = if r.schema_version != SCHEMA_VERSION {
            ResponseCode::SchemaMismatch
        } else {
            match OperatorAction::try_from(r.action) {
                Err(_) => ResponseCode::UnknownAction,
                Ok(OperatorAction::Hold) => {
                    self.controller.hold();
                    ResponseCode::Ok
                }
                Ok(OperatorAction::Resume) => {
                    if self.controller.resume() {
                        ResponseCode::Ok
                    } else {
                        ResponseCode::CauseStillPresent
                    }
                }
                Ok(OperatorAction::Acknowledge) => {
                    if self.controller.acknowledge() || !self.controller.interlock().is_latched() {
                        ResponseCode::Ok
                    } else {
                        ResponseCode::CauseStillPresent
                    }
                }
                Ok(OperatorAction::SetVelocity) => {
                    let v = r.value_mps;
                    if !v.is_finite() {
                        ResponseCode::NotFinite
                    } else if !(0.0..=self.settings.velocity_max_mps).contains(&v) {
                        ResponseCode::OutOfRange
                    } else {
                        self.controller.set_velocity(t, v);
                        resp.applied_value_mps = v;
                        ResponseCode::Ok
                    }
                }
            }
        };
        resp.code = code.as_u32();
        resp.accepted = u32::from(code == ResponseCode::Ok);
        resp
    }

    /// One cycle at the tick the schedule produced.
    #[allow(clippy::too_many_arguments)]
    pub fn step<L: Link>(
        &mut self,
        link: &mut L,
        shared: &Shared,
        index: u64,
        deadline_ns: u64,
        t: f64,
        dt: f64,
        now_ns: u64,
        stopping: bool,
    ) -> (LinkView, Option<Output>, ThrustCommand) {
        while let Some(req) = shared.requests.pop() {
            let resp = self.apply_request(t, &req);
            // A full response queue drops the oldest answer, never blocks.
            let _ = shared.responses.force_push(resp);
        }
        if stopping {
            self.controller.shutdown();
        }
        let mut view = self.link.update(index, now_ns, link.receive());
        let plant_in_own_safe_behaviour = view
            .measurement
            .is_some_and(|m| m.status & measurement_status::SAFE_BEHAVIOUR != 0);
        if self.started && plant_in_own_safe_behaviour && view.fault.is_none() {
            // The plant has stopped following our commands (it missed them
            // and applies its own safe thrust): not a sample to control on.
            view.fault = Some(Fault::PlantLost);
        }
        if view.fresh && !self.started {
            // Take over only on a sample that answers one of our own
            // commands and comes from a plant that follows them: then the
            // thrust it reports is the one we hold, and the law starts
            // bumplessly from it and from where the machine stands.
            if let Some(m) = view.measurement
                && view.fault.is_none()
                && !plant_in_own_safe_behaviour
                && m.cmd_seq_applied > 0
                && m.cmd_seq_applied <= self.cmd_seq
            {
                let f_now = if m.f_u_applied_n.is_finite() && m.f_u_applied_n > 0.0 {
                    m.f_u_applied_n
                } else {
                    self.controller.config().f_u0_n
                };
                let t_m = if m.t_valid_ns >= self.t0_ns {
                    (m.t_valid_ns - self.t0_ns) as f64 * 1e-9
                } else {
                    t
                };
                self.controller.start_at(t_m, m.x1_m, m.x2_mps, f_now);
                self.last_used_t_valid_ns = 0;
                self.started = true;
            }
        }
        let (out, f_u, mode) = if self.started {
            let m = view.measurement.unwrap_or_default();
            let out = match self.last_out {
                // No new sample and nothing wrong (it is merely late): hold
                // the output. Stepping the law on a repeated sample would
                // compare an old position with a newer reference and kick
                // the thrust; the law runs on samples, at their own times.
                Some(prev) if !view.fresh && view.fault.is_none() => prev,
                _ => {
                    // Time and dt from the sample's time of validity, so the
                    // reference is evaluated when the position was true.
                    let on_sample =
                        view.fresh && view.fault.is_none() && m.t_valid_ns >= self.t0_ns;
                    let (t_law, dt_law) = if on_sample {
                        let t_m = (m.t_valid_ns - self.t0_ns) as f64 * 1e-9;
                        let dt_m = if self.last_used_t_valid_ns == 0 {
                            dt
                        } else {
                            m.t_valid_ns.saturating_sub(self.last_used_t_valid_ns) as f64 * 1e-9
                        };
                        self.last_used_t_valid_ns = m.t_valid_ns;
                        (t_m, dt_m)
                    } else {
                        (t, dt)
                    };
                    self.controller.step(&Input {
                        t: t_law,
                        dt: dt_law,
                        x1: m.x1_m,
                        x2: m.x2_mps,
                        z_truth: if m.truth_valid != 0 {
                            m.truth_z_m
                        } else {
                            f64::NAN
                        },
                        link_fault: view.fault,
                    })
                }
            };
            self.last_out = Some(out);
            let mode = if stopping {
                CommandMode::Stopping
            } else if out.fault.is_some() {
                match self.controller.config().interlock.action {
                    shield_control::SafeAction::Hold { .. } => CommandMode::SafeHold,
                    shield_control::SafeAction::Ramp { .. } => CommandMode::SafeRamp,
                }
            } else {
                CommandMode::Normal
            };
            (Some(out), out.f_u_n, mode)
        } else {
            // Waiting to take over: command what the actuator already
            // applies (a running machine is not jolted by a new controller),
            // or the start thrust before anything is known.
            let f = view
                .measurement
                .map(|m| m.f_u_applied_n)
                .filter(|f| f.is_finite() && *f > 0.0)
                .map_or(self.controller.interlock().last_output(), |f| {
                    self.controller.interlock().clamp(f)
                });
            (None, f, CommandMode::SafeHold)
        };
        self.cmd_seq += 1;
        let cmd = ThrustCommand {
            seq: self.cmd_seq,
            t_valid_ns: deadline_ns,
            schema_version: SCHEMA_VERSION,
            mode: mode.as_u32(),
            f_u_n: f_u,
            answers_measurement_seq: view.measurement.map_or(0, |m| m.seq),
        };
        link.send(&cmd);
        if self.started && view.fresh && view.fault.is_none() {
            shared.first_good_cycle.store(true, Ordering::Release);
        }
        (view, out, cmd)
    }
}

/// Run cycles until `shared.stop` is set (plus the stopping ramp).
pub fn run_loop<L: Link, C: Clock, P: Probe>(
    cycle: &mut Cycle,
    link: &mut L,
    clock: &C,
    mut schedule: Schedule,
    shared: &Shared,
    probe: &mut P,
) {
    let start = schedule.start_ns();
    cycle.t0_ns = start;
    let mut stop_left: Option<u64> = None;
    loop {
        let due = schedule.next_deadline();
        shield_rt::sleep_until_ns(due);
        let woke = clock.now_ns();
        probe.begin();
        let tick = schedule.on_wake(woke);
        // Latency against the deadline slept for: after a long stall the
        // schedule runs a later deadline, but the lateness is the stall's.
        let wake_latency_ns = woke.saturating_sub(due);
        let stall = shared.stall_ms.swap(0, Ordering::AcqRel);
        if stall > 0 {
            // Deliberate stall for watchdog tests: busy, so nothing beats.
            let until = clock.now_ns() + stall * 1_000_000;
            while clock.now_ns() < until {
                std::hint::spin_loop();
            }
        }
        if stop_left.is_none() && shared.stop.load(Ordering::Acquire) {
            stop_left = Some(cycle.settings.stop_cycles);
        }
        let t = (tick.deadline_ns - start) as f64 * 1e-9;
        let dt = tick.elapsed_ns as f64 * 1e-9;
        let (view, out, cmd) = cycle.step(
            link,
            shared,
            tick.index,
            tick.deadline_ns,
            t,
            dt,
            woke,
            stop_left.is_some(),
        );
        shared.heartbeat.beat();
        let done = clock.now_ns();
        let completion = schedule.on_done(done);
        if completion.overrun {
            cycle.link.overrun(tick.index);
        }
        let record = CycleRecord {
            index: tick.index,
            deadline_ns: tick.deadline_ns,
            t,
            dt,
            measurement: view.measurement.unwrap_or_default(),
            fresh: view.fresh,
            age_ns: view.age_ns,
            link_fault: view.fault,
            rejection: cycle.link.last_rejection(),
            out,
            f_u_sent_n: cmd.f_u_n,
            mode: CommandMode::try_from(cmd.mode).unwrap_or(CommandMode::SafeHold),
            wake_latency_ns,
            compute_ns: done.saturating_sub(woke),
            overruns: schedule.overruns(),
            skipped: schedule.skipped(),
            executed: schedule.executed(),
            rejected: cycle.link.rejected(),
            sequence_gaps: cycle.link.gaps(),
            dropped_records: cycle.dropped,
            v_set_mps: cycle.controller.reference().setpoint(),
        };
        if shared.records.push(record).is_err() {
            cycle.dropped += 1;
        }
        probe.end();
        if let Some(left) = stop_left.as_mut() {
            if *left == 0 {
                break;
            }
            *left -= 1;
        }
    }
    shared.finished.store(true, Ordering::Release);
}
