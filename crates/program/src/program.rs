//! `ControllerProgram`: everything one cycle decides, sans-IO. It takes the
//! tick (index, deadline, wake time), the newest received measurement if
//! any, the operator requests and whether the service is stopping, and
//! returns the command to send, the answers to the operator and the cycle
//! record. Link supervision, take-over, time of validity and dt, the hold
//! on a late sample, the overrun budget, operator requests and the command
//! mode live here and nowhere else; `run`, `simulate`, the preflight and the
//! tests execute this same `step`. No clock, no ports, no allocation.

use shield_control::controller::{Input, Output};
use shield_control::{Controller, ControllerConfig, Fault};
use shield_protocol::{
    CommandMode, OperatorAction, OperatorRequest, OperatorResponse, PlantMeasurement, ResponseCode,
    SCHEMA_VERSION, ThrustCommand, measurement_status,
};

use crate::codes::safe_mode;
use crate::link::{LinkLimits, LinkMonitor, LinkView, Rejection, WindowCounter};

/// Operator requests one cycle answers at most; more wait for the next
/// cycle in the runtime's queue.
pub const MAX_REQUESTS_PER_CYCLE: usize = 16;

/// Everything the program needs besides the law, valid by construction.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ProgramConfig {
    /// The law, its reference, interlock and limits.
    pub controller: ControllerConfig,
    /// Link supervision.
    pub limits: LinkLimits,
    /// Controller period [ns].
    pub period_ns: u64,
    /// Operator speed limit V_max [m/s].
    pub velocity_max_mps: f64,
    /// This many overruns ...
    pub overrun_budget: u32,
    /// ... within this many cycles exceed the overrun budget.
    pub overrun_window: u32,
}

/// One tick of the schedule, as the runtime saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Tick {
    /// Deadline index since the start of the schedule.
    pub index: u64,
    /// The deadline this cycle runs for [ns, monotonic].
    pub deadline_ns: u64,
    /// When the cycle woke [ns, monotonic] (>= the deadline slept for).
    pub now_ns: u64,
    /// Time since the previous executed deadline [ns] (a period, or more
    /// after skipped deadlines).
    pub elapsed_ns: u64,
}

/// Timing the runtime adds to a record after the step (zero in simulation
/// unless the driver fills it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct CycleTiming {
    /// Wake-up latency against the deadline slept for [ns].
    pub wake_latency_ns: u64,
    /// Compute time of this cycle [ns].
    pub compute_ns: u64,
    /// Overruns so far.
    pub overruns: u64,
    /// Skipped deadlines so far.
    pub skipped: u64,
    /// Executed cycles so far.
    pub executed: u64,
    /// Records dropped because the queue was full, so far.
    pub dropped_records: u64,
}

/// Everything one cycle decided, for recording, telemetry and metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct CycleRecord {
    /// Deadline index.
    pub index: u64,
    /// Deadline of this cycle [ns, monotonic].
    pub deadline_ns: u64,
    /// Controller time of the deadline [s] since the start of the schedule.
    pub t: f64,
    /// Time since the previous executed deadline [s].
    pub dt: f64,
    /// The newest accepted measurement ([`PlantMeasurement::none`] before the
    /// first: seq 0, NaN values).
    pub measurement: PlantMeasurement,
    /// Whether it arrived this cycle.
    pub fresh: bool,
    /// Age of the measurement at the wake-up [ns].
    pub age_ns: u64,
    /// Link fault reported this cycle.
    pub link_fault: Option<Fault>,
    /// The latest rejection reason, if any.
    pub rejection: Option<Rejection>,
    /// Controller output (None while waiting to take over).
    pub out: Option<Output>,
    /// Thrust sent [N].
    pub f_u_sent_n: f64,
    /// Command mode sent.
    pub mode: CommandMode,
    /// Measurements rejected so far.
    pub rejected: u64,
    /// Measurement sequence numbers missed so far.
    pub sequence_gaps: u64,
    /// Current speed setpoint [m/s].
    pub v_set_mps: f64,
    /// Controller time [s] the output's reference (x1d, x2d) belongs to:
    /// the time of validity of the sample the law last ran on (held over
    /// a late sample), or `t` when it ran without one. The true tracking
    /// error compares the machine at this instant with the reference.
    pub t_law: f64,
    /// Filled by the runtime.
    pub timing: CycleTiming,
}

/// The operator answers of one cycle (fixed capacity, no allocation).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Responses {
    buf: [OperatorResponse; MAX_REQUESTS_PER_CYCLE],
    len: usize,
}

impl Default for Responses {
    fn default() -> Self {
        Self {
            buf: [OperatorResponse::default(); MAX_REQUESTS_PER_CYCLE],
            len: 0,
        }
    }
}

impl Responses {
    /// The answers, in request order.
    pub fn as_slice(&self) -> &[OperatorResponse] {
        &self.buf[..self.len]
    }

    fn push(&mut self, r: OperatorResponse) -> bool {
        if self.len < MAX_REQUESTS_PER_CYCLE {
            self.buf[self.len] = r;
            self.len += 1;
            true
        } else {
            false
        }
    }
}

/// What one step returns.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct StepOutput {
    /// The command to send this cycle.
    pub command: ThrustCommand,
    /// Answers to this cycle's operator requests.
    pub responses: Responses,
    /// The record of the cycle.
    pub record: CycleRecord,
}

/// The controller program of the 1 kHz cycle.
#[derive(Debug, Clone)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ControllerProgram {
    cfg: ProgramConfig,
    controller: Controller,
    link: LinkMonitor,
    overruns: WindowCounter,
    overrun_tripped: bool,
    started: bool,
    ran_on_good_sample: bool,
    /// Cycles executed so far (the link supervision's clock).
    cycles: u64,
    cmd_seq: u64,
    /// Time of validity of the last sample the law ran on [ns] (0 = none).
    last_used_t_valid_ns: u64,
    /// The last output (held while a sample is merely late).
    last_out: Option<Output>,
    /// Start of the schedule [ns]: time zero of the controller.
    t0_ns: u64,
    /// The time the last output's reference belongs to [s].
    t_law: f64,
}

impl ControllerProgram {
    /// A program whose schedule starts at `t0_ns` (time zero of the
    /// controller and of its reference); the law takes over at the first
    /// sample that answers one of its own commands.
    pub fn new(cfg: ProgramConfig, t0_ns: u64) -> Self {
        Self {
            controller: Controller::new(cfg.controller),
            link: LinkMonitor::new(cfg.limits, t0_ns),
            overruns: WindowCounter::new(cfg.overrun_budget, cfg.overrun_window),
            overrun_tripped: false,
            started: false,
            ran_on_good_sample: false,
            cycles: 0,
            cmd_seq: 0,
            last_used_t_valid_ns: 0,
            last_out: None,
            t0_ns,
            t_law: 0.0,
            cfg,
        }
    }

    /// Copy this program's whole state into `dst` without allocating when
    /// `dst` was built with the same budgets (a snapshot slot made by
    /// `clone` at start): the recorder's snapshots are taken on the cycle.
    pub fn snapshot_into(&self, dst: &mut ControllerProgram) {
        // Destructured so that a new field cannot be forgotten here.
        let ControllerProgram {
            cfg,
            controller,
            link,
            overruns,
            overrun_tripped,
            started,
            ran_on_good_sample,
            cycles,
            cmd_seq,
            last_used_t_valid_ns,
            last_out,
            t0_ns,
            t_law,
        } = self;
        dst.cfg = *cfg;
        dst.controller = *controller;
        link.snapshot_into(&mut dst.link);
        overruns.snapshot_into(&mut dst.overruns);
        dst.overrun_tripped = *overrun_tripped;
        dst.started = *started;
        dst.ran_on_good_sample = *ran_on_good_sample;
        dst.cycles = *cycles;
        dst.cmd_seq = *cmd_seq;
        dst.last_used_t_valid_ns = *last_used_t_valid_ns;
        dst.last_out = *last_out;
        dst.t0_ns = *t0_ns;
        dst.t_law = *t_law;
    }

    /// The configuration.
    pub fn config(&self) -> &ProgramConfig {
        &self.cfg
    }

    /// The controller (law, interlock, reference).
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// The link supervision.
    pub fn link(&self) -> &LinkMonitor {
        &self.link
    }

    /// True once the law has taken over the machine.
    pub fn started(&self) -> bool {
        self.started
    }

    /// True once a cycle ran the law on a good, fresh sample.
    pub fn ran_on_good_sample(&self) -> bool {
        self.ran_on_good_sample
    }

    /// Start of the schedule [ns].
    pub fn t0_ns(&self) -> u64 {
        self.t0_ns
    }

    /// The runtime saw cycle `index` finish after the next deadline. Counts
    /// towards the overrun budget; the fault is engaged at the next step,
    /// whatever else that step reports.
    pub fn note_overrun(&mut self, index: u64) {
        if self.overruns.record(index) {
            self.overrun_tripped = true;
        }
    }

    /// Overruns noted so far.
    pub fn overruns_noted(&self) -> u64 {
        self.overruns.total()
    }

    fn apply_request(&mut self, t: f64, r: &OperatorRequest) -> OperatorResponse {
        // The value in effect only when one was set: NaN, not 0 m/s (a stop).
        let mut applied_value_mps = f64::NAN;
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
                    } else if !(0.0..=self.cfg.velocity_max_mps).contains(&v) {
                        ResponseCode::OutOfRange
                    } else {
                        self.controller.set_velocity(t, v);
                        applied_value_mps = v;
                        ResponseCode::Ok
                    }
                }
            }
        };
        OperatorResponse {
            request_id: r.request_id,
            accepted: u32::from(code == ResponseCode::Ok),
            code: code.as_u32(),
            applied_value_mps,
            ..OperatorResponse::default()
        }
    }

    /// Controller time [s] of a monotonic instant (before t0: t0).
    fn time_of(&self, ns: u64) -> f64 {
        ns.saturating_sub(self.t0_ns) as f64 * 1e-9
    }

    /// One cycle. `requests` beyond [`MAX_REQUESTS_PER_CYCLE`] are refused
    /// (the runtime hands at most that many per cycle).
    pub fn step(
        &mut self,
        tick: &Tick,
        received: Option<PlantMeasurement>,
        requests: &[OperatorRequest],
        stopping: bool,
    ) -> StepOutput {
        let t = self.time_of(tick.deadline_ns);
        let dt = tick.elapsed_ns as f64 * 1e-9;
        let mut responses = Responses::default();
        for req in requests.iter().take(MAX_REQUESTS_PER_CYCLE) {
            let resp = self.apply_request(t, req);
            responses.push(resp);
        }
        if stopping {
            self.controller.shutdown();
        }
        if self.overrun_tripped {
            // Not a link fault: engaged on its own so no other fault of the
            // same cycle can hide it.
            self.overrun_tripped = false;
            self.controller.engage(Fault::OverrunBudget);
        }
        // The link is supervised in executed cycles, not deadline indices:
        // deadlines the controller itself skipped (a stall of its own
        // thread) are not deadlines the plant failed to answer. A lockstep
        // plant answers commands, and none were sent while we stalled.
        self.cycles += 1;
        let deadlines = tick.elapsed_ns / self.cfg.period_ns.max(1);
        let mut view = self.link.update_after(
            self.cycles,
            deadlines,
            tick.deadline_ns,
            tick.now_ns,
            received,
        );
        let plant_in_own_safe_behaviour = view
            .measurement
            .is_some_and(|m| m.status & measurement_status::SAFE_BEHAVIOUR != 0);
        if self.started && plant_in_own_safe_behaviour && view.fault.is_none() {
            // The plant has stopped following our commands (it missed them
            // and applies its own safe thrust): not a sample to control on.
            view.fault = Some(Fault::PlantLost);
        }
        if view.fresh && !self.started {
            self.try_take_over(&view, t);
        }
        let (out, f_u, mode) = if self.started {
            let out = self.run_law(&view, t, dt);
            self.last_out = Some(out);
            let mode = if stopping {
                CommandMode::Stopping
            } else if out.fault.is_some() {
                safe_mode(
                    self.controller.config().interlock.action,
                    self.controller.interlock().faults(),
                )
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
            let mode = if stopping {
                CommandMode::Stopping
            } else {
                CommandMode::SafeHold
            };
            (None, f, mode)
        };
        self.cmd_seq += 1;
        let command = ThrustCommand {
            seq: self.cmd_seq,
            t_valid_ns: tick.deadline_ns,
            schema_version: SCHEMA_VERSION,
            mode: mode.as_u32(),
            f_u_n: f_u,
            answers_measurement_seq: view.measurement.map_or(0, |m| m.seq),
        };
        if self.started && view.fresh && view.fault.is_none() {
            self.ran_on_good_sample = true;
        }
        let record = CycleRecord {
            index: tick.index,
            deadline_ns: tick.deadline_ns,
            t,
            dt,
            measurement: view.measurement.unwrap_or_else(PlantMeasurement::none),
            fresh: view.fresh,
            age_ns: view.age_ns,
            link_fault: view.fault,
            rejection: self.link.last_rejection(),
            out,
            f_u_sent_n: f_u,
            mode,
            rejected: self.link.rejected(),
            sequence_gaps: self.link.gaps(),
            v_set_mps: self.controller.reference().setpoint(),
            t_law: if self.started { self.t_law } else { t },
            timing: CycleTiming {
                wake_latency_ns: tick.now_ns.saturating_sub(tick.deadline_ns),
                ..CycleTiming::default()
            },
        };
        StepOutput {
            command,
            responses,
            record,
        }
    }

    /// Take over only on a sample that answers one of our own commands and
    /// comes from a plant that follows them: then the thrust it reports is
    /// the one we hold, and the law starts bumplessly from it and from where
    /// the machine stands.
    fn try_take_over(&mut self, view: &LinkView, t: f64) {
        let Some(m) = view.measurement else {
            return;
        };
        let follows = m.status & measurement_status::SAFE_BEHAVIOUR == 0;
        if view.fault.is_some()
            || !follows
            || m.cmd_seq_applied == 0
            || m.cmd_seq_applied > self.cmd_seq
        {
            return;
        }
        let f_now = if m.f_u_applied_n.is_finite() && m.f_u_applied_n > 0.0 {
            m.f_u_applied_n
        } else {
            self.controller.config().f_u0_n
        };
        let t_m = if m.t_valid_ns >= self.t0_ns {
            self.time_of(m.t_valid_ns)
        } else {
            t
        };
        self.controller.start_at(t_m, m.x1_m, m.x2_mps, f_now);
        self.last_used_t_valid_ns = 0;
        self.started = true;
    }

    /// The law's cycle once started.
    fn run_law(&mut self, view: &LinkView, t: f64, dt: f64) -> Output {
        let m = view.measurement.unwrap_or_default();
        if let Some(prev) = self.last_out
            && !view.fresh
            && view.fault.is_none()
        {
            // No new sample and nothing wrong with the link (it is merely
            // late): the law is not stepped on a repeated sample (it would
            // compare an old position with a newer reference and kick the
            // thrust); it runs on samples, at their own times. The
            // interlock still acts in this cycle, so a hold, a stop or any
            // engaged fault changes the output now, not at the next sample.
            return self.controller.hold_cycle(&prev, dt);
        }
        // Time and dt from the sample's time of validity, so the reference
        // is evaluated when the position was true.
        let on_sample = view.fresh && view.fault.is_none() && m.t_valid_ns >= self.t0_ns;
        let (t_law, dt_law) = if on_sample {
            let t_m = self.time_of(m.t_valid_ns);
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
        self.t_law = t_law;
        let input = Input {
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
        };
        // The output stage's rates run command to command (`dt`, this
        // tick's interval), the law on the samples' times (`dt_law`).
        self.controller.step_commanded(&input, dt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The answers of a cycle are bounded: past `MAX_REQUESTS_PER_CYCLE` a push is
    /// refused and the answers kept are the first ones. (`step` never offers more,
    /// so only a direct test reaches the bound.)
    #[test]
    fn responses_keep_at_most_the_cycles_capacity() {
        let mut r = Responses::default();
        for id in 1..=MAX_REQUESTS_PER_CYCLE as u64 {
            let resp = OperatorResponse {
                request_id: id,
                ..OperatorResponse::default()
            };
            assert!(r.push(resp));
        }
        let extra = OperatorResponse {
            request_id: 99,
            ..OperatorResponse::default()
        };
        assert!(!r.push(extra), "full");
        assert_eq!(r.as_slice().len(), MAX_REQUESTS_PER_CYCLE);
        assert_eq!(
            r.as_slice().last().map(|x| x.request_id),
            Some(MAX_REQUESTS_PER_CYCLE as u64)
        );
    }
}
