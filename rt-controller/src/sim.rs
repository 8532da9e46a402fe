//! Software in the loop: the controller program against the plant model on
//! simulated time. The law is sampled at the period with a zero-order hold
//! and N samples of transport delay; the plant is integrated accurately
//! between ticks. Deterministic: same config, same bits.

use crate::config::Config;
use shield_control::controller::LoadSignals;
use shield_control::controller::Output;
use shield_control::metrics::{Metrics, MetricsAccumulator, Sample};
use shield_control::{BacksteppingSignals, Fault, LawKind};
use shield_plant::PlantState;
use shield_program::{
    ClosedLoop, ControllerProgram, Injection, LoopTick, LoopbackLink, TimingJitter,
};
use shield_protocol::{OperatorAction, OperatorRequest};

use crate::setup::{loopback_config, program_config};

/// What to simulate (overrides of the config's cycle and law).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSpec {
    /// Simulated time [s].
    pub duration_s: f64,
    /// Controller period [s].
    pub period_s: f64,
    /// Transport delay [samples].
    pub delay_samples: u32,
    /// Law to run.
    pub law: LawKind,
    /// Interval between recorded rows [s] (rows are never denser than the
    /// period).
    pub record_interval_s: f64,
}

impl SimSpec {
    /// The config's own cycle, law and default duration.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            duration_s: cfg.simulate.duration_s,
            period_s: cfg.cycle.period_s,
            delay_samples: cfg.cycle.delay_samples,
            law: cfg.controller.law,
            record_interval_s: 1e-3,
        }
    }
}

/// One recorded row (the columns of `run.csv`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// Time [s].
    pub t: f64,
    /// Plant state at t.
    pub plant: PlantState,
    /// Thrust the plant received over [t, t + h) [N] (after the delay).
    pub f_applied: f64,
    /// Controller output at t.
    pub out: Output,
}

/// CSV header matching [`Row::write_csv`].
pub const CSV_HEADER: &str = "t,x1,x2,z,x1d,x2d,f_u,f_u_law,f_u_applied,u,eta1,eta2,eta3,theta1,theta2,theta3,d_hat,sigma0_hat,sigma1_hat,j2_hat,z_used,f_hat,v_limit,thrust_limited,safe,reason";

impl Row {
    /// Append the row as CSV (no newline).
    pub fn write_csv(&self, out: &mut String) {
        let o = &self.out;
        let s = &o.state;
        let g = &o.signals;
        let mut w = CsvFloats::new(out);
        for x in [
            self.t,
            self.plant.x1,
            self.plant.x2,
            self.plant.z,
            o.x1d,
            o.x2d,
            o.f_u_n,
            o.f_u_law_n,
            self.f_applied,
            g.u,
            g.eta1,
            g.eta2,
            g.eta3,
            s.theta1,
            s.theta2,
            s.theta3,
            s.d_hat,
            s.sigma0_hat,
            s.sigma1_hat,
            s.j2_hat,
            o.z_used,
            o.load.f_hat_n,
            o.load.v_limit_mps,
        ] {
            w.push(x);
        }
        out.push_str(if o.load.thrust_limited { ",1" } else { ",0" });
        out.push_str(if o.fault.is_some() { ",1," } else { ",0," });
        out.push_str(o.fault.map_or("", |f| f.describe()));
    }
}

/// Comma-separated f64 fields: each the shortest text that reads back as the
/// same number (`ryu`, several times faster than `Display`, which dominated
/// writing `run.csv`), "NaN", "inf" or "-inf" otherwise, and a whole number
/// without its ".0".
pub struct CsvFloats<'a> {
    out: &'a mut String,
    buf: ryu::Buffer,
    first: bool,
}

impl std::fmt::Debug for CsvFloats<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CsvFloats")
            .field("first", &self.first)
            .finish()
    }
}

impl<'a> CsvFloats<'a> {
    /// Fields appended to `out`, the first without a leading comma.
    pub fn new(out: &'a mut String) -> Self {
        CsvFloats {
            out,
            buf: ryu::Buffer::new(),
            first: true,
        }
    }

    /// Append `x` as the next field.
    pub fn push(&mut self, x: f64) {
        if !self.first {
            self.out.push(',');
        }
        self.first = false;
        let text = self.buf.format(x);
        self.out.push_str(text.strip_suffix(".0").unwrap_or(text));
    }
}

/// The output recorded for a cycle in which the law did not run (waiting
/// to take over): the thrust sent, the link fault, NaN for every signal.
pub fn placeholder_output(f_u_sent_n: f64, fault: Option<Fault>) -> Output {
    let nan = f64::NAN;
    Output {
        f_u_n: f_u_sent_n,
        f_u_law_n: f_u_sent_n,
        law_active: false,
        fault,
        faults: fault.into_iter().collect(),
        rejected: None,
        x1d: nan,
        x2d: nan,
        z_used: nan,
        x2_used: nan,
        signals: BacksteppingSignals {
            eta1: nan,
            eta2: nan,
            eta3: nan,
            alpha1: nan,
            alpha2: nan,
            d2: nan,
            u: nan,
            f_u: f_u_sent_n,
        },
        state: Default::default(),
        barrier_ratio: nan,
        load: LoadSignals::UNKNOWN,
    }
}

/// Result of a run: decimated rows and the metrics over every tick.
#[derive(Debug, Clone)]
pub struct SimResult {
    /// At most one row per millisecond (every row at coarser periods).
    pub rows: Vec<Row>,
    /// SPEC §6 metrics.
    pub metrics: Metrics,
    /// Ticks executed.
    pub ticks: u64,
    /// Largest |e1| [m] at least [`SETTLE_S`] after the start and after
    /// every event of the run (load step or ramp end, setpoint change, link
    /// event); NaN when no such tick ran.
    pub max_abs_e1_settled: f64,
    /// The first fault the law reported, with its time [s].
    pub first_fault: Option<(f64, Fault)>,
    /// Setpoint changes the program refused (none for a validated scenario).
    pub refused_setpoints: u64,
    /// Deadlines the controller skipped (its stalls, wake-ups a period late).
    pub skipped_deadlines: u64,
}

/// The true plant state of the last ticks, so a cycle's output is judged
/// against the machine at the instant its reference belongs to
/// (`CycleRecord::t_law`): the time of validity of the sample the law ran
/// on, which differs from the cycle's deadline when the sample came late
/// (the output held over it) or through a measurement delay. Compared at
/// the deadline instead, a held output at 1 mm/s shows v h = 1 um of
/// tracking error that the machine never had. One allocation, up front.
#[derive(Debug, Clone)]
pub struct TruthRing {
    states: Vec<PlantState>,
    /// Newest tick pushed.
    newest: Option<u64>,
}

impl TruthRing {
    /// Ticks kept (more than any delay and lateness a scenario allows).
    pub const LEN: usize = 4096;

    /// Empty.
    pub fn new() -> Self {
        Self {
            states: vec![PlantState::default(); Self::LEN],
            newest: None,
        }
    }

    /// The true state at tick `k`'s deadline.
    pub fn push(&mut self, k: u64, plant: PlantState) {
        self.states[(k % Self::LEN as u64) as usize] = plant;
        self.newest = Some(k);
    }

    /// The true state at controller time `t_s` on the tick grid of period
    /// `h_s` (the newest pushed when `t_s` is later or no longer kept).
    pub fn at(&self, t_s: f64, h_s: f64) -> PlantState {
        let Some(newest) = self.newest else {
            return PlantState::default();
        };
        let k = shield_plant::round_half_away(t_s / h_s).max(0.0) as u64;
        let k = if k > newest || newest - k >= Self::LEN as u64 {
            newest
        } else {
            k
        };
        self.states[(k % Self::LEN as u64) as usize]
    }
}

impl Default for TruthRing {
    fn default() -> Self {
        Self::new()
    }
}

/// Time after the start and after each event within which |e1| must have
/// settled (issue: "returns below 1e-6 m within 5 s") [s].
pub const SETTLE_S: f64 = 5.0;

/// What happens during a run besides its configuration (a scenario's
/// events, on the tick clock).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RunEvents {
    /// Link faults and stalls injected by the loopback.
    pub injections: Vec<Injection>,
    /// Setpoint changes (tick, v [m/s]), sorted by tick, sent as an
    /// operator's SetVelocity requests through the program.
    pub setpoints: Vec<(u64, f64)>,
    /// Samples between the plant's state and the controller seeing it.
    pub measurement_delay_samples: u32,
    /// Random wake-up latency and late samples over the whole run (no
    /// settling window of its own: the run is judged under it).
    pub jitter: Option<TimingJitter>,
    /// Windows [start, end] [s] of events, sorted by start: the run is
    /// not judged settled from a window's start to [`SETTLE_S`] after its
    /// end.
    pub event_windows_s: Vec<(f64, f64)>,
}

/// Run the closed loop. `progress(fraction)` is called now and then.
pub fn simulate(cfg: &Config, spec: &SimSpec, progress: impl FnMut(f64)) -> SimResult {
    simulate_with(cfg, spec, &RunEvents::default(), progress)
}

/// The closed loop of `cfg` as `spec` says: the controller program the
/// service runs, stepped through the loopback link with `events`.
pub fn simulate_with(
    cfg: &Config,
    spec: &SimSpec,
    events: &RunEvents,
    progress: impl FnMut(f64),
) -> SimResult {
    let Ok((r, NoSink)) = simulate_observed(cfg, spec, events, progress, |_| Ok(NoSink));
    r
}

/// What sees every tick of a simulation besides its metrics (a black-box
/// recorder of the workbench's); the loop stops at its first error.
pub trait TickSink {
    /// Why the sink failed.
    type Error;
    /// One tick of the loop, with the operator requests it was given.
    fn tick(
        &mut self,
        cl: &ClosedLoop,
        lt: &LoopTick,
        requests: &[OperatorRequest],
    ) -> Result<(), Self::Error>;
}

/// The sink of a plain simulation: sees nothing, never fails.
#[derive(Debug, Clone, Copy)]
pub struct NoSink;

impl TickSink for NoSink {
    type Error = std::convert::Infallible;
    fn tick(
        &mut self,
        _: &ClosedLoop,
        _: &LoopTick,
        _: &[OperatorRequest],
    ) -> Result<(), Self::Error> {
        Ok(())
    }
}

/// [`simulate_with`], handing every tick to the sink `start` makes of the
/// loop before its first tick; returns the sink for its owner to finish.
pub fn simulate_observed<S: TickSink>(
    cfg: &Config,
    spec: &SimSpec,
    events: &RunEvents,
    mut progress: impl FnMut(f64),
    start: impl FnOnce(&ClosedLoop) -> Result<S, S::Error>,
) -> Result<(SimResult, S), S::Error> {
    let h = spec.period_s;
    let n = (spec.duration_s / h).round() as u64;
    let mut pc = program_config(cfg, h);
    pc.controller.law = spec.law;
    let mut lc = loopback_config(cfg, h, spec.delay_samples);
    lc.measurement_delay_samples = events.measurement_delay_samples;
    lc.jitter = events.jitter;
    let t0_ns = lc.t0_ns;
    let mut cl = ClosedLoop::new(
        ControllerProgram::new(pc, t0_ns),
        LoopbackLink::new(lc, &events.injections),
    );
    let decimate = ((spec.record_interval_s / h).round() as u64).max(1);
    let mut rows = Vec::with_capacity((n / decimate + 1) as usize);
    let mut acc = MetricsAccumulator::new(cfg.simulate.metrics_after_s);
    let p_max = pc.controller.interlock.p_max_n;
    let progress_every = (n / 20).max(1);
    let mut max_e1_settled = f64::NAN;
    let mut first_fault = None;
    let mut refused_setpoints = 0;
    // The next setpoint change and the next event window not yet begun.
    let mut next_setpoint = 0;
    let mut next_event = 0;
    let mut settled_from = SETTLE_S;
    let windows = &events.event_windows_s;
    let mut pending: Option<OperatorRequest> = None;
    let mut truth = TruthRing::new();
    let mut sink = start(&cl)?;

    for k in 0..n {
        let t_k = k as f64 * h;
        while let Some(&(start, end)) = windows.get(next_event)
            && start <= t_k
        {
            settled_from = settled_from.max(end + SETTLE_S);
            next_event += 1;
        }
        if let Some(&(at, v)) = events.setpoints.get(next_setpoint)
            && at <= k
        {
            next_setpoint += 1;
            pending = Some(OperatorRequest {
                request_id: next_setpoint as u64,
                t_valid_ns: t0_ns + k * cl.link.config().period_ns,
                value_mps: v,
                action: OperatorAction::SetVelocity.as_u32(),
                ..OperatorRequest::default()
            });
        }
        // A request waits for a tick the controller executes (not a stall).
        let requests = pending.as_slice();
        let lt = cl.tick(requests, false);
        sink.tick(&cl, &lt, requests)?;
        truth.push(k, lt.plant);
        if let Some(step) = &lt.step {
            if pending.take().is_some() && step.responses.as_slice().iter().any(|r| r.accepted == 0)
            {
                refused_setpoints += 1;
            }
            let r = &step.record;
            if let Some(out) = &r.out {
                // The machine when the output's reference was true.
                let at = truth.at(r.t_law, h);
                let e1 = at.x1 - out.x1d;
                if t_k >= settled_from {
                    max_e1_settled = max_e1_settled.max(e1.abs());
                }
                if first_fault.is_none()
                    && let Some(f) = out.fault
                {
                    first_fault = Some((r.t, f));
                }
                acc.push(&Sample {
                    t: r.t,
                    dt: r.dt,
                    e1,
                    e2: at.x2 - out.x2d,
                    f_u_law: out.f_u_law_n,
                    f_u: out.f_u_n,
                    barrier_ratio: out.barrier_ratio,
                    p_max,
                    thrust_limited: out.load.thrust_limited,
                    load_estimate_error_n: out.load.f_hat_n - cl.link.load_at(k),
                });
            }
            if k % decimate == 0 {
                rows.push(Row {
                    t: r.t,
                    plant: lt.plant,
                    f_applied: cl.link.thrust_in_effect_n(),
                    out: r
                        .out
                        .unwrap_or_else(|| placeholder_output(r.f_u_sent_n, r.link_fault)),
                });
            }
        }
        if k % progress_every == 0 {
            progress(k as f64 / n as f64);
        }
    }
    progress(1.0);
    let result = SimResult {
        rows,
        metrics: acc.finish(cl.program.controller().interlock().entries()),
        ticks: n,
        max_abs_e1_settled: max_e1_settled,
        first_fault,
        refused_setpoints,
        skipped_deadlines: cl.skipped(),
    };
    Ok((result, sink))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_bit_for_bit() {
        let cfg = Config::embedded_default();
        let spec = SimSpec {
            duration_s: 2.0,
            ..SimSpec::from_config(&cfg)
        };
        let a = simulate(&cfg, &spec, |_| {});
        let b = simulate(&cfg, &spec, |_| {});
        assert_eq!(a.rows.len(), 2000);
        for (x, y) in a.rows.iter().zip(&b.rows) {
            assert_eq!(x.plant.x1.to_bits(), y.plant.x1.to_bits());
            assert_eq!(x.out.f_u_n.to_bits(), y.out.f_u_n.to_bits());
        }
    }

    #[test]
    fn delay_line_applies_commands_n_samples_late() {
        let cfg = Config::embedded_default();
        let spec = SimSpec {
            duration_s: 0.01,
            delay_samples: 2,
            ..SimSpec::from_config(&cfg)
        };
        let r = simulate(&cfg, &spec, |_| {});
        assert_eq!(r.rows[0].f_applied, cfg.controller.f_u0_n);
        assert_eq!(r.rows[1].f_applied, cfg.controller.f_u0_n);
        for k in 2..r.rows.len() {
            // The command of tick k - 2 acts over [t_k, t_k+1).
            assert_eq!(r.rows[k].f_applied, r.rows[k - 2].out.f_u_n);
        }
    }

    /// `[emulator]` noise and quantisation reach the controller in
    /// `simulate` as they do on the stack (the first release ignored them).
    #[test]
    fn sensor_noise_changes_the_result() {
        let clean = Config::embedded_default();
        let mut noisy = clean.clone();
        noisy.emulator.noise_x1_m = 3e-7;
        noisy.emulator.quantization_x1_m = 1e-6;
        noisy.emulator.noise_x2_mps = 2e-5;
        let spec = SimSpec {
            duration_s: 2.0,
            ..SimSpec::from_config(&clean)
        };
        let a = simulate(&clean, &spec, |_| {});
        let b = simulate(&noisy, &spec, |_| {});
        assert_ne!(
            a.metrics.total_variation_f_u, b.metrics.total_variation_f_u,
            "noise must reach the law"
        );
        assert_eq!(b.metrics.safe_state_entries, 0);
    }
}
