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

use std::collections::VecDeque;

use shield_plant::{
    ExponentialStep, LoadProfile, LoadSampler, PlantParams, PlantState, SensorModel,
};
use shield_protocol::{
    CommandMode, OperatorRequest, PlantMeasurement, SCHEMA_VERSION, ThrustCommand,
    measurement_status,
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
    /// Thrust on the cylinders when the cycle starts [N].
    pub f_u0_n: f64,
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

/// The plant's command gate as the loopback models it: a valid command is
/// applied, an invalid one is not; without commands for the timeout the
/// plant applies its own safe thrust and says so.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Gate {
    f_u_n: f64,
    applied_seq: u64,
    seen_seq: u64,
    last_accepted_tick: Option<u64>,
    safe: bool,
    rejected: bool,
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
    gate: Gate,
    /// Commands on their way: (tick from which they act, command).
    commands: VecDeque<(u64, ThrustCommand)>,
    /// Samples on their way: (delivery tick, sample).
    samples: VecDeque<(u64, PlantMeasurement)>,
    /// The last samples queued for delivery, newest first (what a
    /// duplicate repeats and a reordering delivers again).
    history: [Option<PlantMeasurement>; 3],
    seq: u64,
    /// Values frozen at the start of a window (x1, x2, t_valid).
    frozen: Option<(f64, f64, u64)>,
    thrust_applied_last: f64,
}

impl LoopbackLink {
    /// A plant at its initial state applying `f_u0_n`, with `injections`.
    pub fn new(cfg: LoopbackConfig, injections: &[Injection]) -> Self {
        let h = cfg.period_ns as f64 * 1e-9;
        let depth = (cfg.command_delay_samples + cfg.measurement_delay_samples) as usize + 64;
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
            gate: Gate {
                f_u_n: cfg.f_u0_n,
                applied_seq: 0,
                seen_seq: 0,
                last_accepted_tick: None,
                safe: false,
                rejected: false,
            },
            commands: VecDeque::with_capacity(depth),
            samples: VecDeque::with_capacity(depth),
            history: [None; 3],
            seq: 0,
            frozen: None,
            thrust_applied_last: cfg.f_u0_n,
            cfg,
        };
        link.sample(0);
        link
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

    /// Thrust in effect now (what acts over the next period) [N].
    pub fn thrust_in_effect_n(&self) -> f64 {
        self.gate.f_u_n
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
            self.apply_due(self.tick);
            let t = (self.tick * self.cfg.period_ns) as f64 * 1e-9;
            let h = self.cfg.period_ns as f64 * 1e-9;
            self.thrust_applied_last = self.gate.f_u_n;
            let load = &mut self.load;
            self.integrator.advance_with(
                &self.cfg.params,
                t,
                &mut self.plant,
                self.gate.f_u_n,
                h,
                |t| load.sample(t),
            );
            self.tick += 1;
            self.sample(self.tick);
        }
        self.apply_due(self.tick);
    }

    /// Commands that act from tick k on go through the gate; then the
    /// missing-command timeout is checked.
    fn apply_due(&mut self, k: u64) {
        if self.plant_down(k) {
            let restarts_now = self
                .injections
                .iter()
                .any(|i| matches!(i.what, Injected::PlantRestart) && i.from_tick == k);
            if restarts_now {
                // A restarted plant forgets every command and its sequence.
                self.commands.clear();
                self.gate.applied_seq = 0;
                self.gate.seen_seq = 0;
                self.gate.last_accepted_tick = None;
                self.gate.safe = true;
                self.gate.f_u_n = self.cfg.safe_thrust_n;
                self.seq = 0;
                self.history = [None; 3];
                self.samples.clear();
            }
            self.commands.retain(|(due, _)| *due > k);
            return;
        }
        while let Some(&(due, cmd)) = self.commands.front() {
            if due > k {
                break;
            }
            self.commands.pop_front();
            self.offer(k, &cmd);
        }
        let timeout_ticks = self
            .cfg
            .command_timeout_ns
            .div_ceil(self.cfg.period_ns.max(1));
        if let Some(last) = self.gate.last_accepted_tick
            && k.saturating_sub(last) > timeout_ticks
            && !self.gate.safe
        {
            self.gate.safe = true;
            self.gate.f_u_n = self.cfg.safe_thrust_n;
        }
    }

    fn offer(&mut self, k: u64, cmd: &ThrustCommand) {
        if cmd.schema_version != SCHEMA_VERSION || cmd.seq <= self.gate.seen_seq {
            return;
        }
        self.gate.seen_seq = cmd.seq;
        let valid = cmd.f_u_n.is_finite()
            && cmd.f_u_n > 0.0
            && cmd.f_u_n <= self.cfg.p_max_n
            && CommandMode::try_from(cmd.mode).is_ok();
        self.gate.rejected = !valid;
        if valid {
            self.gate.f_u_n = cmd.f_u_n;
            self.gate.applied_seq = cmd.seq;
            self.gate.last_accepted_tick = Some(k);
            self.gate.safe = false;
        }
    }

    /// Make the sample valid at tick k's deadline and queue it for delivery.
    fn sample(&mut self, k: u64) {
        if self.plant_down(k) {
            return;
        }
        let t_valid = self.deadline_ns(k);
        self.seq += 1;
        let mut status = measurement_status::SENSOR_OK | measurement_status::EMULATED;
        if self.gate.safe {
            status |= measurement_status::SAFE_BEHAVIOUR;
        }
        if self.gate.rejected {
            status |= measurement_status::COMMAND_REJECTED;
        }
        let (x1, x2) = self.sensor.measure(self.plant.x1, self.plant.x2);
        let mut m = PlantMeasurement {
            seq: self.seq,
            t_valid_ns: t_valid,
            cmd_seq_applied: self.gate.applied_seq,
            x1_m: x1,
            x2_mps: if self.cfg.sensors.stroke_only {
                f64::NAN
            } else {
                x2
            },
            truth_z_m: self.plant.z,
            f_u_applied_n: self.gate.f_u_n,
            schema_version: SCHEMA_VERSION,
            status,
            truth_valid: 1,
            _pad: 0,
        };
        let mut deliver = k + u64::from(self.cfg.measurement_delay_samples);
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
        for inj in self.injections.iter().filter(|i| i.covers(k)) {
            match inj.what {
                Injected::Lost => return,
                Injected::Late { ticks } => deliver += ticks,
                Injected::Stale => {
                    let f = *self.frozen.get_or_insert((m.x1_m, m.x2_mps, t_valid));
                    m.t_valid_ns = f.2;
                }
                Injected::Duplicated => {
                    if let Some(prev) = self.history[0] {
                        self.seq -= 1;
                        m = prev;
                    }
                }
                Injected::Reordered => {
                    if let Some(old) = self.history[1] {
                        self.samples.push_back((deliver, old));
                        return;
                    }
                }
                Injected::FutureStamped { ahead_ns } => m.t_valid_ns += ahead_ns,
                Injected::NanX1 => m.x1_m = f64::NAN,
                Injected::InfX2 => m.x2_mps = f64::INFINITY,
                Injected::JumpX1 { offset_m } => m.x1_m += offset_m,
                Injected::FrozenX1 => {
                    let f = *self.frozen.get_or_insert((m.x1_m, m.x2_mps, t_valid));
                    m.x1_m = f.0;
                }
                Injected::FrozenBoth => {
                    let f = *self.frozen.get_or_insert((m.x1_m, m.x2_mps, t_valid));
                    m.x1_m = f.0;
                    m.x2_mps = f.1;
                }
                Injected::Schema { version } => m.schema_version = version,
                Injected::PlantRestart | Injected::ControllerStall => {}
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
        let mut newest = None;
        while let Some(&(due, m)) = self.samples.front() {
            if due > k {
                break;
            }
            self.samples.pop_front();
            newest = Some(m);
        }
        // Late samples can queue behind later ones: deliver anything due.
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

    /// The command the program sent at tick k.
    pub fn send(&mut self, k: u64, cmd: &ThrustCommand) {
        if self.plant_down(k) {
            return;
        }
        let due = k + u64::from(self.cfg.command_delay_samples);
        self.commands.push_back((due, *cmd));
        if due == k {
            self.apply_due(k);
        }
    }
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
}

impl ClosedLoop {
    /// Program and plant, both starting at the link's t0.
    pub fn new(program: ControllerProgram, link: LoopbackLink) -> Self {
        Self {
            program,
            link,
            next: 0,
            last_executed: None,
            executed: 0,
            skipped: 0,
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
            };
        }
        let received = self.link.receive(k);
        let period = self.link.config().period_ns;
        let deadline_ns = self.link.deadline_ns(k);
        let elapsed_ns = match self.last_executed {
            Some(prev) => (k - prev) * period,
            None => period,
        };
        let tick = Tick {
            index: k,
            deadline_ns,
            now_ns: deadline_ns,
            elapsed_ns,
        };
        let mut out = self.program.step(&tick, received, requests, stopping);
        self.executed += 1;
        out.record.timing.executed = self.executed;
        out.record.timing.skipped = self.skipped;
        self.last_executed = Some(k);
        self.link.send(k, &out.command);
        LoopTick {
            index: k,
            plant,
            f_applied_n,
            step: Some(out),
        }
    }
}
