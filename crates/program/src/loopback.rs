//! The loopback link: the shield plant behind a transport delay line, with
//! faults injected on simulated time, and the closed loop that drives a
//! [`ControllerProgram`] through it tick by tick. `simulate`, the preflight,
//! `reproduce` and the deterministic fault tests all run the program this
//! way, so what they approve is what the 1 kHz service executes.
//!
//! Time: tick k has the deadline D_k = t0 + k P. Before the program runs at
//! tick k the plant has been integrated up to D_k and sampled there (the
//! sample is valid at D_k and is delivered `measurement_delay_samples`
//! ticks later). The command sent at tick k acts on the plant from
//! D_{k + command_delay_samples} on (zero-order hold), after the plant's
//! command gate has accepted it.
//!
//! The plant end is plant-link's, as for every adapter: commands go through
//! `shield_plant_contract`'s [`CommandGate`] (schema, seq, time of validity,
//! range, mode, the missing-command timeout and the safe behaviour) and
//! measurements through its [`Stamper`], a periodic plant end on simulated
//! time (the timeout armed from t0). The faults injected on the wire (lost,
//! late, stale, duplicated, reordered, future-stamped, schema) are applied to
//! what the stamper made; the sensor faults (NaN, inf, jump, frozen) to what
//! the sensors read. The same link passes the conformance cases on
//! simulated time (`tests/conformance.rs` of this crate).
//!
//! With [`TimingJitter`] the controller wakes at D_k plus a random latency
//! (a latency of a period or more skips deadlines exactly as the run loop's
//! `Schedule` does: the cycle runs the newest deadline passed, with its own
//! wake time as `now_ns`), a command never acts before it is sent, and a
//! sample can arrive whole periods late, holding the samples behind it.

use std::collections::VecDeque;

use shield_plant::{
    ExponentialStep, Gaussian, LoadProfile, LoadSampler, PlantParams, PlantState, SensorModel,
    XorShift64Star,
};
use shield_plant_contract::sim::SimPlant;
use shield_plant_contract::{
    CommandGate, Contract, Flags, GateSettings, Pacing, Sample, SettingsError, Stamper, Verdict,
};
use shield_protocol::{
    CommandMode, OperatorRequest, PlantMeasurement, Role, SCHEMA_VERSION, SchemaMismatch,
    ThrustCommand,
};

use crate::program::{ControllerProgram, StepOutput, Tick};

/// A fault the loopback injects over a window of ticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Injected {
    /// Samples of the window are never delivered.
    Lost,
    /// Samples of the window are delivered this many ticks late.
    Late {
        /// Extra delay [ticks].
        ticks: u64,
    },
    /// The sampling clock upstream is frozen: new samples keep the time of
    /// validity of the window's first sample.
    Stale,
    /// The previous sample is delivered again (same seq) instead of a new one.
    Duplicated,
    /// The sample delivered before the last one is delivered again instead
    /// of the new one (older than what the receiver already has).
    Reordered,
    /// Samples are stamped this far in the future [ns].
    FutureStamped {
        /// How far ahead [ns].
        ahead_ns: u64,
    },
    /// x1 reads NaN.
    NanX1,
    /// x2 reads +inf.
    InfX2,
    /// x1 reads this much more than the truth [m].
    JumpX1 {
        /// Offset [m].
        offset_m: f64,
    },
    /// x1 is frozen at its value at the window start while x2 is live.
    FrozenX1,
    /// Both readings are frozen bit for bit at the window start.
    FrozenBoth,
    /// Samples carry another schema version.
    Schema {
        /// The version written.
        version: u32,
    },
    /// The plant side restarts at the window start and is down for the
    /// window: nothing is published, commands are not read; it comes back
    /// with its sequence anew, applying its own safe thrust until it accepts
    /// a command.
    PlantRestart,
    /// The controller does not run during the window (a stalled cycle): no
    /// command is sent and the next executed tick spans the gap.
    ControllerStall,
}

/// One injection: `what` over ticks [from_tick, from_tick + ticks).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Injection {
    /// First tick of the window.
    pub from_tick: u64,
    /// Length of the window [ticks].
    pub ticks: u64,
    /// What is injected.
    pub what: Injected,
}

impl Injection {
    fn covers(&self, k: u64) -> bool {
        k >= self.from_tick && k < self.from_tick + self.ticks
    }
}

/// The loopback's plant side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopbackConfig {
    /// The machine (the truth; unknown to the controller).
    pub params: PlantParams,
    /// The earth pressure F(t) it advances against (unknown to the
    /// controller; `params.earth_pressure_n` is not used).
    pub load: LoadProfile,
    /// Its state at t0.
    pub initial: PlantState,
    /// What the actuator applies at t0, before the controller's first command.
    pub start: PlantStart,
    /// Largest thrust the actuator applies, P_max [N].
    pub p_max_n: f64,
    /// Start of the schedule [ns].
    pub t0_ns: u64,
    /// Controller period [ns].
    pub period_ns: u64,
    /// Longest plant integration substep [s].
    pub max_substep_s: f64,
    /// Ticks from a command's send to its action on the plant.
    pub command_delay_samples: u32,
    /// Ticks from a sample's time of validity to its delivery.
    pub measurement_delay_samples: u32,
    /// No accepted command for this long: the plant applies its safe thrust [ns].
    pub command_timeout_ns: u64,
    /// The plant's own safe thrust [N].
    pub safe_thrust_n: f64,
    /// The sensors between the truth and the samples.
    pub sensors: SensorConfig,
    /// Random wake-up latency and late samples (None: on time, always).
    pub jitter: Option<TimingJitter>,
}

/// The seq of the command a machine handed over running applies at t0: never one of the
/// controller's own (which count from 1), so the program does not take over on it.
pub const PREVIOUS_CONTROLLER_SEQ: u64 = u64::MAX;

/// What the loopback's actuator applies at t0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlantStart {
    /// A plant end started fresh, as the contract has it (docs/ADAPTER.md §4, §6): its
    /// safe thrust and no command applied until it accepts the controller's first
    /// command, the missing-command timeout running from t0.
    Fresh,
    /// A machine handed over running (what `simulate`, the campaigns and the preflight
    /// start from): the command board of the controller before (seq
    /// [`PREVIOUS_CONTROLLER_SEQ`]) had its thrust `f_u_n` accepted at t0, and this
    /// controller's board is opened then, as after a controller restart within the
    /// timeout (§8). The gate applies `f_u_n` until this controller's first command, the
    /// timeout running from t0. A thrust outside (0, P_max] is rejected: the safe thrust.
    HandedOver {
        /// The thrust in effect at t0 [N].
        f_u_n: f64,
    },
}

/// The random timing of a real industrial PC (scenario `[timing.jitter]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimingJitter {
    /// Median wake-up latency [ns] (0: none).
    pub wake_median_ns: f64,
    /// 99th percentile of the log-normal wake-up latency [ns].
    pub wake_p99_ns: f64,
    /// Probability per cycle of a stall instead, log-uniform in
    /// [`wake_p99_ns`, `stall_max_ns`].
    pub stall_probability: f64,
    /// Longest stall [ns].
    pub stall_max_ns: f64,
    /// Probability per sample that it arrives late.
    pub late_probability: f64,
    /// A late sample is 1 ..= this many periods late (uniform).
    pub late_max_ticks: u64,
    /// Seed (its own streams: independent of the load's and the sensors').
    pub seed: u64,
}

/// The 99 % quantile of the standard normal distribution.
const Z99: f64 = 2.326_347_874_040_841;

// Streams of the jitter seed.
const STREAM_WAKE: u64 = 0x7761_6B65_0000_0001;
const STREAM_STALL: u64 = 0x7374_616C_0000_0002;
const STREAM_LATE: u64 = 0x6C61_7465_0000_0003;

/// The wake-up latency of each cycle: log-normal (median, p99) or a stall.
#[derive(Debug, Clone)]
struct WakeLatency {
    ln_median: f64,
    sigma: f64,
    stall_probability: f64,
    ln_stall_lo: f64,
    ln_stall_hi: f64,
    normal: Gaussian,
    uniform: XorShift64Star,
}

impl WakeLatency {
    fn new(j: &TimingJitter) -> Option<Self> {
        if j.wake_median_ns <= 0.0 && j.stall_probability <= 0.0 {
            return None;
        }
        let (ln_median, sigma) = if j.wake_median_ns > 0.0 {
            (
                j.wake_median_ns.ln(),
                (j.wake_p99_ns / j.wake_median_ns).ln().max(0.0) / Z99,
            )
        } else {
            (f64::NEG_INFINITY, 0.0)
        };
        Some(Self {
            ln_median,
            sigma,
            stall_probability: j.stall_probability,
            ln_stall_lo: j.wake_p99_ns.max(1.0).ln(),
            ln_stall_hi: j.stall_max_ns.max(j.wake_p99_ns).max(1.0).ln(),
            normal: Gaussian::new(j.seed ^ STREAM_WAKE),
            uniform: XorShift64Star::new(j.seed ^ STREAM_STALL),
        })
    }

    /// The next cycle's latency [ns]. Every stream advances by the same
    /// count whatever is drawn, so a stall does not shift later wake-ups.
    fn draw(&mut self) -> u64 {
        let z = self.normal.sample();
        let u_stall = self.uniform.next_unit_open0();
        let u_len = self.uniform.next_unit_open0();
        let ns = if u_stall <= self.stall_probability {
            (self.ln_stall_lo + u_len * (self.ln_stall_hi - self.ln_stall_lo)).exp()
        } else {
            (self.ln_median + self.sigma * z).exp()
        };
        // Saturating: a finite f64 past u64::MAX is u64::MAX.
        ns as u64
    }
}

/// Late samples of the jitter.
#[derive(Debug, Clone)]
struct LateSamples {
    probability: f64,
    max_ticks: u64,
    rng: XorShift64Star,
    /// No sample is delivered before this tick (the last late one's).
    fifo_floor: u64,
}

impl LateSamples {
    fn new(j: &TimingJitter) -> Self {
        Self {
            probability: j.late_probability,
            max_ticks: j.late_max_ticks.max(1),
            rng: XorShift64Star::new(j.seed ^ STREAM_LATE),
            fifo_floor: 0,
        }
    }

    /// Delivery tick of a sample due at `deliver`.
    fn deliver(&mut self, deliver: u64) -> u64 {
        let u = self.rng.next_unit_open0();
        let extra = self.rng.next_u64() % self.max_ticks + 1;
        let mut at = deliver.max(self.fifo_floor);
        if u <= self.probability {
            at = deliver + extra;
            self.fifo_floor = self.fifo_floor.max(at);
        }
        at
    }
}

/// Noise and quantisation of the position and velocity sensors.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SensorConfig {
    /// Displacement noise standard deviation [m].
    pub noise_x1_m: f64,
    /// Velocity noise standard deviation [m/s].
    pub noise_x2_mps: f64,
    /// Displacement quantisation step [m] (0 = none).
    pub quantization_x1_m: f64,
    /// Noise seed.
    pub seed: u64,
    /// No velocity sensor (a stroke-only machine): x2 is sent as NaN, so a
    /// run proves the controller never reads it.
    pub stroke_only: bool,
}

/// The plant behind the delay line.
#[derive(Debug, Clone)]
pub struct LoopbackLink {
    cfg: LoopbackConfig,
    integrator: ExponentialStep,
    /// F(t) of `cfg.load`, keeping the random walk's current knot interval.
    load: LoadSampler,
    sensor: SensorModel,
    injections: Vec<Injection>,
    plant: PlantState,
    /// Ticks the plant has been integrated up to (the plant is at D_tick).
    tick: u64,
    /// The gate's limits, timeout and safe thrust.
    settings: GateSettings,
    /// plant-link's command gate: the thrust in effect.
    gate: CommandGate,
    /// plant-link's stamper: seq and time of validity of the plant end's measurements.
    stamper: Stamper,
    /// The plant end refused a command of another schema and ended: nothing is
    /// published or read from then on, the machine holds its safe thrust.
    refused: Option<SchemaMismatch>,
    /// Commands on their way: (tick from which they act, when sent [ns], command).
    commands: VecDeque<(u64, u64, ThrustCommand)>,
    /// Samples on their way: (delivery tick, sample).
    samples: VecDeque<(u64, PlantMeasurement)>,
    /// The last samples queued for delivery, newest first (what a
    /// duplicate repeats and a reordering delivers again).
    history: [Option<PlantMeasurement>; 3],
    /// Values frozen at the start of a window (x1, x2, t_valid).
    frozen: Option<(f64, f64, u64)>,
    thrust_applied_last: f64,
    /// Late samples of `cfg.jitter`.
    late: Option<LateSamples>,
    /// A command that took effect after the current tick's deadline: the
    /// time into the period it was sent [ns] and the thrust before it.
    switched_late: Option<(u64, f64)>,
}

impl LoopbackLink {
    /// A plant at its initial state behind its gate (`cfg.start`), with `injections`.
    ///
    /// # Panics
    /// When the gate settings (`p_max_n`, `command_timeout_ns`, `safe_thrust_n`) are
    /// outside what the contract allows ([`GateSettings::new`]); [`LoopbackLink::try_new`]
    /// returns that error instead. A validated configuration never has them.
    pub fn new(cfg: LoopbackConfig, injections: &[Injection]) -> Self {
        match Self::try_new(cfg, injections) {
            Ok(l) => l,
            Err(e) => panic!("loopback plant end: {e}"),
        }
    }

    /// [`LoopbackLink::new`], or the gate setting outside the contract.
    pub fn try_new(cfg: LoopbackConfig, injections: &[Injection]) -> Result<Self, SettingsError> {
        let settings = GateSettings::new(
            cfg.p_max_n,
            cfg.command_timeout_ns as f64 * 1e-9,
            cfg.safe_thrust_n,
        )?;
        let h = cfg.period_ns as f64 * 1e-9;
        let mut link = Self {
            integrator: ExponentialStep {
                substeps: (h / cfg.max_substep_s).ceil().max(1.0) as u32,
            },
            load: LoadSampler::new(cfg.load),
            sensor: SensorModel::new(
                cfg.sensors.noise_x1_m,
                cfg.sensors.noise_x2_mps,
                cfg.sensors.quantization_x1_m,
                cfg.sensors.seed,
            ),
            injections: injections.to_vec(),
            plant: cfg.initial,
            tick: 0,
            settings,
            gate: start_gate(settings, cfg.start, cfg.t0_ns),
            stamper: Stamper::new(STAMP_FLAGS),
            refused: None,
            // (off the cycle: the queues grow to the delay lines' depth once)
            commands: VecDeque::new(),
            samples: VecDeque::new(),
            history: [None; 3],
            frozen: None,
            thrust_applied_last: 0.0,
            late: cfg.jitter.as_ref().map(LateSamples::new),
            switched_late: None,
            cfg,
        };
        link.thrust_applied_last = link.thrust_in_effect_n();
        link.sample(0);
        Ok(link)
    }

    /// The configuration.
    pub fn config(&self) -> &LoopbackConfig {
        &self.cfg
    }

    /// The true plant state at the current tick's deadline.
    pub fn plant(&self) -> PlantState {
        self.plant
    }

    /// Thrust the plant felt over the last integrated period [N].
    pub fn thrust_applied_n(&self) -> f64 {
        self.thrust_applied_last
    }

    /// The true earth pressure at tick k's deadline [N].
    pub fn load_at(&self, k: u64) -> f64 {
        self.load.at((k * self.cfg.period_ns) as f64 * 1e-9)
    }

    /// Thrust in effect now (what acts over the next period) [N]: the gate's, or the
    /// safe thrust once the plant end has refused the link.
    pub fn thrust_in_effect_n(&self) -> f64 {
        if self.refused.is_some() {
            self.settings.safe_thrust_n()
        } else {
            self.gate.f_u_n()
        }
    }

    /// The plant end's command gate (what it accepted, its counters, the safe behaviour).
    pub fn gate(&self) -> &CommandGate {
        &self.gate
    }

    /// `Some` once the plant end refused a command of another schema and ended.
    pub fn refused(&self) -> Option<SchemaMismatch> {
        self.refused
    }

    /// Deadline of tick k [ns].
    pub fn deadline_ns(&self, k: u64) -> u64 {
        self.cfg.t0_ns + k * self.cfg.period_ns
    }

    fn active(&self, k: u64, pred: impl Fn(&Injected) -> bool) -> Option<Injected> {
        self.injections
            .iter()
            .find(|i| i.covers(k) && pred(&i.what))
            .map(|i| i.what)
    }

    fn plant_down(&self, k: u64) -> bool {
        self.active(k, |w| matches!(w, Injected::PlantRestart))
            .is_some()
    }

    /// True when the controller does not run at tick k.
    pub fn controller_stalled(&self, k: u64) -> bool {
        self.active(k, |w| matches!(w, Injected::ControllerStall))
            .is_some()
    }

    /// Integrate the plant from the current tick to tick `k`, applying the
    /// commands that come due, and sample it at each deadline passed.
    pub fn advance_to(&mut self, k: u64) {
        while self.tick < k {
            self.apply_due(self.tick, self.deadline_ns(self.tick));
            let t = (self.tick * self.cfg.period_ns) as f64 * 1e-9;
            let h = self.cfg.period_ns as f64 * 1e-9;
            let f_u = self.thrust_in_effect_n();
            self.thrust_applied_last = f_u;
            let load = &mut self.load;
            match self.switched_late.take() {
                Some((into_ns, before)) if into_ns < self.cfg.period_ns => {
                    // The command was sent `into_ns` after the deadline: the
                    // thrust before it acted until then.
                    let h1 = into_ns as f64 * 1e-9;
                    let h2 = h - h1;
                    self.integrator.advance_with(
                        &self.cfg.params,
                        t,
                        &mut self.plant,
                        before,
                        h1,
                        |t| load.sample(t),
                    );
                    self.integrator.advance_with(
                        &self.cfg.params,
                        t + h1,
                        &mut self.plant,
                        f_u,
                        h2,
                        |t| load.sample(t),
                    );
                    self.thrust_applied_last = (before * h1 + f_u * h2) / h;
                }
                _ => self.integrator.advance_with(
                    &self.cfg.params,
                    t,
                    &mut self.plant,
                    f_u,
                    h,
                    |t| load.sample(t),
                ),
            }
            self.tick += 1;
            self.sample(self.tick);
        }
        self.apply_due(self.tick, self.deadline_ns(self.tick));
    }

    /// The plant end starts again at tick k (a crash and a restart): a fresh gate
    /// (its safe thrust until it accepts a command, the timeout running from tick k,
    /// the controller's board read anew), its seq from 1, nothing of its old life on
    /// the way. Its time of validity still increases (the deadlines do).
    pub fn restart_plant_end(&mut self, k: u64) {
        self.commands.clear();
        self.gate = CommandGate::new(self.settings, Some(self.deadline_ns(k)));
        self.stamper = Stamper::new(STAMP_FLAGS);
        self.refused = None;
        self.history = [None; 3];
        self.samples.clear();
        if let Some(l) = &mut self.late {
            l.fifo_floor = 0;
        }
    }

    /// Commands that act from tick k on go through the gate, read at `now_ns`
    /// (never before they were sent); then the missing-command timeout is checked.
    fn apply_due(&mut self, k: u64, now_ns: u64) {
        if self.plant_down(k) {
            let back = self
                .injections
                .iter()
                .find(|i| matches!(i.what, Injected::PlantRestart) && i.from_tick == k)
                .map(|i| i.from_tick + i.ticks);
            if let Some(back) = back {
                // Down from now (the restart forgets the commands on their way, and
                // none is read while down: `send_at`); the new life starts when it
                // comes back.
                self.restart_plant_end(back);
            }
            return;
        }
        if self.refused.is_some() {
            self.commands.clear();
            return;
        }
        while let Some(&(due, sent_ns, cmd)) = self.commands.front() {
            if due > k {
                break;
            }
            self.commands.pop_front();
            if let Verdict::SchemaMismatch(e) = self.gate.offer(&cmd, now_ns.max(sent_ns)).verdict {
                // The contract's answer to another schema: the link is refused and the
                // plant end ends (docs/ADAPTER.md §7).
                self.refused = Some(e);
                self.commands.clear();
                return;
            }
        }
        self.gate.poll_timeout(now_ns);
    }

    /// Make the sample valid at tick k's deadline and queue it for delivery.
    fn sample(&mut self, k: u64) {
        if self.plant_down(k) || self.refused.is_some() {
            return;
        }
        let t_valid = self.deadline_ns(k);
        let (mut x1, mut x2) = self.sensor.measure(self.plant.x1, self.plant.x2);
        if self.cfg.sensors.stroke_only {
            x2 = f64::NAN;
        }
        let mut deliver = k + u64::from(self.cfg.measurement_delay_samples);
        if let Some(l) = &mut self.late {
            deliver = l.deliver(deliver);
        }
        let freezes = self
            .active(k, |w| {
                matches!(
                    w,
                    Injected::FrozenX1 | Injected::FrozenBoth | Injected::Stale
                )
            })
            .is_some();
        if !freezes {
            self.frozen = None;
        }
        // Sensor faults: what the plant end reads.
        let mut frozen = self.frozen;
        for inj in self.injections.iter().filter(|i| i.covers(k)) {
            match inj.what {
                Injected::NanX1 => x1 = f64::NAN,
                Injected::InfX2 => x2 = f64::INFINITY,
                Injected::JumpX1 { offset_m } => x1 += offset_m,
                Injected::FrozenX1 => x1 = frozen.get_or_insert((x1, x2, t_valid)).0,
                Injected::FrozenBoth => {
                    let f = *frozen.get_or_insert((x1, x2, t_valid));
                    (x1, x2) = (f.0, f.1);
                }
                Injected::Stale => {
                    frozen.get_or_insert((x1, x2, t_valid));
                }
                _ => {}
            }
        }
        self.frozen = frozen;
        let duplicate = self
            .active(k, |w| matches!(w, Injected::Duplicated))
            .and(self.history[0]);
        let mut m = match duplicate {
            // The previous measurement again instead of a new one: nothing is stamped.
            Some(prev) => prev,
            None => {
                let sample = Sample {
                    truth_z_m: Some(self.plant.z),
                    ..Sample::new(x1, x2, self.thrust_in_effect_n())
                };
                match self.stamper.stamp(&sample, t_valid, &self.gate) {
                    Ok(m) => m,
                    // Deadlines increase: never reached.
                    Err(_) => return,
                }
            }
        };
        // Wire faults: what the controller receives of it.
        for inj in self.injections.iter().filter(|i| i.covers(k)) {
            match inj.what {
                Injected::Lost => return,
                Injected::Late { ticks } => deliver += ticks,
                Injected::Stale => {
                    if let Some(f) = self.frozen {
                        m.t_valid_ns = f.2;
                    }
                }
                Injected::Reordered => {
                    if let Some(old) = self.history[1] {
                        self.samples.push_back((deliver, old));
                        return;
                    }
                }
                Injected::FutureStamped { ahead_ns } => m.t_valid_ns += ahead_ns,
                Injected::Schema { version } => m.schema_version = version,
                _ => {}
            }
        }
        self.samples.push_back((deliver, m));
        self.remember(m);
    }

    fn remember(&mut self, m: PlantMeasurement) {
        if self.history[0].is_some_and(|h| h.seq == m.seq) {
            return;
        }
        self.history = [Some(m), self.history[0], self.history[1]];
    }

    /// The newest sample delivered by tick k since the last call (older
    /// ones are overwritten, as on the real link).
    pub fn receive(&mut self, k: u64) -> Option<PlantMeasurement> {
        // Late samples can queue behind later ones: deliver anything due, in the
        // order queued; the last one delivered is the newest.
        let mut newest = None;
        let mut i = 0;
        while i < self.samples.len() {
            if self.samples[i].0 <= k {
                newest = self.samples.remove(i).map(|(_, m)| m);
            } else {
                i += 1;
            }
        }
        newest
    }

    /// The command the program sent at tick k, at its deadline.
    pub fn send(&mut self, k: u64, cmd: &ThrustCommand) {
        self.send_at(k, self.deadline_ns(k), cmd);
    }

    /// The command the program sent at tick k, at `sent_ns` (a cycle that
    /// woke late). It acts from D_{k + command_delay_samples}, but never
    /// before it was sent: without a command delay the thrust before it
    /// holds from D_k to `sent_ns`.
    pub fn send_at(&mut self, k: u64, sent_ns: u64, cmd: &ThrustCommand) {
        if self.plant_down(k) || self.refused.is_some() {
            return;
        }
        let due = k + u64::from(self.cfg.command_delay_samples);
        self.commands.push_back((due, sent_ns, *cmd));
        if due == k {
            let before = self.thrust_in_effect_n();
            self.apply_due(k, sent_ns);
            let into_ns = sent_ns.saturating_sub(self.deadline_ns(k));
            if into_ns > 0 && self.thrust_in_effect_n().to_bits() != before.to_bits() {
                self.switched_late = Some((into_ns, before));
            }
        }
    }
}

/// The loopback as a plant end on simulated time: the conformance cases of
/// `shield_plant_contract::sim` drive it as they would any adapter.
impl SimPlant for LoopbackLink {
    fn contract(&self) -> Contract {
        Contract::of_gate(
            &self.settings,
            Pacing::Periodic,
            Role::Emulator,
            STAMP_FLAGS.emulated,
            self.cfg.period_ns,
        )
    }

    fn deadline_ns(&self, k: u64) -> u64 {
        LoopbackLink::deadline_ns(self, k)
    }

    fn run_to(&mut self, k: u64) -> Option<PlantMeasurement> {
        self.advance_to(k);
        self.receive(k)
    }

    fn write(&mut self, k: u64, cmd: &ThrustCommand) {
        self.send(k, cmd);
    }

    fn restart(&mut self, k: u64) {
        self.restart_plant_end(k);
    }

    fn failure(&self) -> Option<String> {
        self.refused
            .map(|e| format!("refused the controller's commands: {e}"))
    }
}

/// Status bits of the loopback's plant end: simulated, periodic.
const STAMP_FLAGS: Flags = Flags {
    emulated: true,
    lockstep: false,
};

/// The gate of a plant end started at `t0_ns` as `start` says.
fn start_gate(settings: GateSettings, start: PlantStart, t0_ns: u64) -> CommandGate {
    let mut gate = CommandGate::new(settings, Some(t0_ns));
    if let PlantStart::HandedOver { f_u_n } = start {
        let previous = ThrustCommand {
            seq: PREVIOUS_CONTROLLER_SEQ,
            t_valid_ns: t0_ns,
            answers_measurement_seq: 0,
            f_u_n,
            schema_version: SCHEMA_VERSION,
            mode: CommandMode::Normal.as_u32(),
        };
        gate.offer(&previous, t0_ns);
        // This controller's board, not yet written.
        gate.on_board_opened(&ThrustCommand::default());
    }
    gate
}

/// A [`ControllerProgram`] and a [`LoopbackLink`] on simulated time.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    /// The program under test.
    pub program: ControllerProgram,
    /// The plant side.
    pub link: LoopbackLink,
    next: u64,
    last_executed: Option<u64>,
    executed: u64,
    skipped: u64,
    /// Wake-up latency of `link.config().jitter`.
    wake: Option<WakeLatency>,
    /// A wake-up past the next deadline: (the deadline slept for, the wake
    /// time) [ns]; the deadlines up to it are skipped.
    asleep: Option<(u64, u64)>,
}

/// One tick of a [`ClosedLoop`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopTick {
    /// The tick index.
    pub index: u64,
    /// The plant's true state at the deadline, before this cycle's command.
    pub plant: PlantState,
    /// Thrust the plant felt over the period before the deadline [N].
    pub f_applied_n: f64,
    /// The program's step (None while the controller was stalled).
    pub step: Option<StepOutput>,
    /// What the step was given: the tick and the measurement received
    /// (None while stalled), as the black box records them.
    pub input: Option<(Tick, Option<PlantMeasurement>)>,
}

impl ClosedLoop {
    /// Program and plant, both starting at the link's t0.
    pub fn new(program: ControllerProgram, link: LoopbackLink) -> Self {
        let wake = link.config().jitter.as_ref().and_then(WakeLatency::new);
        Self {
            program,
            link,
            next: 0,
            last_executed: None,
            executed: 0,
            skipped: 0,
            wake,
            asleep: None,
        }
    }

    /// Executed cycles so far.
    pub fn executed(&self) -> u64 {
        self.executed
    }

    /// Deadlines the stalled controller skipped so far.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The next tick's index.
    pub fn next_index(&self) -> u64 {
        self.next
    }

    /// Run one tick with these operator requests.
    pub fn tick(&mut self, requests: &[OperatorRequest], stopping: bool) -> LoopTick {
        let k = self.next;
        self.next += 1;
        self.link.advance_to(k);
        let plant = self.link.plant();
        let f_applied_n = self.link.thrust_applied_n();
        if self.link.controller_stalled(k) {
            self.skipped += 1;
            return LoopTick {
                index: k,
                plant,
                f_applied_n,
                step: None,
                input: None,
            };
        }
        let period = self.link.config().period_ns;
        let deadline_ns = self.link.deadline_ns(k);
        // When this cycle wakes, and for which deadline it slept.
        let (now_ns, slept_for_ns) = match (self.asleep, &mut self.wake) {
            (_, None) => (deadline_ns, deadline_ns),
            (Some((slept_for, woke)), Some(_)) => {
                if woke >= deadline_ns + period {
                    self.skipped += 1;
                    return LoopTick {
                        index: k,
                        plant,
                        f_applied_n,
                        step: None,
                        input: None,
                    };
                }
                self.asleep = None;
                // (A stall of our own may have outlasted the wake-up.)
                (woke.max(deadline_ns), slept_for)
            }
            (None, Some(w)) => {
                let woke = deadline_ns.saturating_add(w.draw());
                if woke >= deadline_ns + period {
                    // Asleep past the next deadline: like the run loop's
                    // schedule, the newest deadline passed runs at `woke`.
                    self.asleep = Some((deadline_ns, woke));
                    self.skipped += 1;
                    return LoopTick {
                        index: k,
                        plant,
                        f_applied_n,
                        step: None,
                        input: None,
                    };
                }
                (woke, deadline_ns)
            }
        };
        let received = self.link.receive(k);
        // As the run loop's schedule: the first cycle counts from deadline -1.
        let elapsed_ns = match self.last_executed {
            Some(prev) => (k - prev) * period,
            None => (k + 1) * period,
        };
        let tick = Tick {
            index: k,
            deadline_ns,
            now_ns,
            elapsed_ns,
        };
        let mut out = self.program.step(&tick, received, requests, stopping);
        self.executed += 1;
        out.record.timing.executed = self.executed;
        out.record.timing.skipped = self.skipped;
        // Against the deadline slept for, as the run loop records it.
        out.record.timing.wake_latency_ns = now_ns - slept_for_ns;
        self.last_executed = Some(k);
        // The loopback's cycles take no time: the command leaves at the wake.
        self.link.send_at(k, now_ns, &out.command);
        LoopTick {
            index: k,
            plant,
            f_applied_n,
            step: Some(out),
            input: Some((tick, received)),
        }
    }
}
