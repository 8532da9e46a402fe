//! The soft-PLC program of one cycle: validate the measurement, estimate
//! the friction state, run the chosen law against the reference, interlock
//! the output, and decide when the law may take over again. `simulate` and
//! the real-time `run` drive this same code.

use crate::backstepping::{
    Backstepping, BacksteppingGains, BacksteppingSignals, BacksteppingState, InputFilter,
};
use crate::interlock::{Fault, Interlock, InterlockConfig, KinematicCheck, ValidationLimits};
use crate::load_observer::{LoadObserver, LoadObserverConfig};
use crate::model::NominalModel;
use crate::observer::FrictionObserver;
use crate::pi_ff::{PiFf, PiFfGains};
use crate::reference::{Reference, ReferenceConfig};

/// Which control law runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LawKind {
    /// The paper's law with its input filter.
    Backstepping,
    /// The paper's law without the filter (paper Fig. 8).
    BacksteppingUnfiltered,
    /// PI + friction feed-forward baseline.
    PiFf,
}

impl LawKind {
    /// Name as used in config files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            LawKind::Backstepping => "backstepping",
            LawKind::BacksteppingUnfiltered => "backstepping-unfiltered",
            LawKind::PiFf => "pi-ff",
        }
    }
}

/// Where the law takes the (unmeasurable) friction state z from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrictionSource {
    /// Model-copy observer from measured x2 (the product default).
    Observer,
    /// The emulator's true z ("truth" mode, for comparison only).
    Truth,
    /// z = 0.
    Zero,
}

/// Everything the controller program needs, valid by construction (the
/// config crate validates ranges before building it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerConfig {
    /// Law to run.
    pub law: LawKind,
    /// Friction-state source for the backstepping law.
    pub friction: FrictionSource,
    /// Controller's nominal model.
    pub model: NominalModel,
    /// Backstepping gains.
    pub gains: BacksteppingGains,
    /// PI + FF tuning.
    pub pi: PiFfGains,
    /// Reference shape.
    pub reference: ReferenceConfig,
    /// Interlock settings.
    pub interlock: InterlockConfig,
    /// Measurement plausibility limits.
    pub limits: ValidationLimits,
    /// Thrust at start [N].
    pub f_u0_n: f64,
    /// Displacement the reference starts from [m].
    pub x1_0_m: f64,
    /// Observer's initial bristle state [m].
    pub z0_m: f64,
    /// After recovery, any remaining thrust step is blended out over this
    /// time [s].
    pub recovery_blend_s: f64,
    /// Load observer, start capture and speed governor (docs/CONTROL.md).
    pub load: LoadObserverConfig,
}

/// One cycle's input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Input {
    /// Controller time [s] (time of validity of the measurement).
    pub t: f64,
    /// Time since the previous cycle [s] (the real elapsed time).
    pub dt: f64,
    /// Measured displacement [m].
    pub x1: f64,
    /// Measured velocity [m/s].
    pub x2: f64,
    /// True bristle state from an emulator [m]; NaN when there is none.
    pub z_truth: f64,
    /// A fault the runtime detected on the link (stale, lost, gaps, overruns).
    pub link_fault: Option<Fault>,
}

/// One cycle's output and every signal worth recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// Thrust to actuate [N]: finite and in [f_min, P_max], always.
    pub f_u_n: f64,
    /// What the law asked for before the interlock [N] (the actuated value
    /// while the law is suspended).
    pub f_u_law_n: f64,
    /// True while the law ran this cycle.
    pub law_active: bool,
    /// Safe state and its reason.
    pub fault: Option<Fault>,
    /// This cycle's measurement was rejected.
    pub rejected: Option<Fault>,
    /// Reference displacement [m].
    pub x1d: f64,
    /// Reference velocity [m/s].
    pub x2d: f64,
    /// Friction state the law used [m].
    pub z_used: f64,
    /// Law signals (NaN for the PI baseline's eta2/eta3).
    pub signals: BacksteppingSignals,
    /// Backstepping adaptive state after the cycle.
    pub state: BacksteppingState,
    /// |eta2| / kb2 (NaN when the law has no barrier).
    pub barrier_ratio: f64,
    /// Load estimate, governor and thrust limit.
    pub load: LoadSignals,
}

/// What the load observer and the governor report each cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoadSignals {
    /// Earth-pressure estimate F_hat [N] (NaN without an observer).
    pub f_hat_n: f64,
    /// Speed the ground allows at the planning thrust [m/s] (infinite
    /// without an observer).
    pub v_limit_mps: f64,
    /// The setpoint is not reachable: the thrust is at a bound or the
    /// governor holds the speed below the setpoint. Not a fault.
    pub thrust_limited: bool,
    /// The start capture holds the thrust while the observer converges.
    pub capturing: bool,
}

impl LoadSignals {
    /// Nothing known (placeholders, no observer).
    pub const UNKNOWN: LoadSignals = LoadSignals {
        f_hat_n: f64::NAN,
        v_limit_mps: f64::INFINITY,
        thrust_limited: false,
        capturing: false,
    };
}

impl Default for LoadSignals {
    fn default() -> Self {
        Self::UNKNOWN
    }
}

// Both variants live inline on purpose: boxing would put the law on the heap.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
enum Law {
    Backstepping(Backstepping),
    PiFf(PiFf),
}

/// The controller program (pure; no allocation in `step`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Controller {
    cfg: ControllerConfig,
    law: Law,
    reference: Reference,
    observer: FrictionObserver,
    interlock: Interlock,
    prev: Option<(f64, f64)>,
    since_prev: f64,
    kinematics: KinematicCheck,
    blend_offset: f64,
    blend_left_s: f64,
    load: LoadObserver,
    capture_left_s: f64,
}

impl Controller {
    /// Controller at t = 0 with thrust F_u(0).
    pub fn new(cfg: ControllerConfig) -> Self {
        let law = match cfg.law {
            LawKind::Backstepping => Law::Backstepping(Backstepping::new(
                cfg.gains,
                cfg.model,
                InputFilter::Filtered,
                cfg.f_u0_n,
            )),
            LawKind::BacksteppingUnfiltered => Law::Backstepping(Backstepping::new(
                cfg.gains,
                cfg.model,
                InputFilter::Unfiltered,
                cfg.f_u0_n,
            )),
            LawKind::PiFf => Law::PiFf(PiFf::new(
                cfg.pi,
                cfg.model,
                cfg.interlock.f_min_n,
                cfg.f_u0_n,
            )),
        };
        Self {
            cfg,
            law,
            reference: Reference::new(cfg.reference, cfg.x1_0_m),
            observer: FrictionObserver::new(cfg.z0_m),
            interlock: Interlock::new(cfg.interlock, cfg.f_u0_n),
            prev: None,
            since_prev: 0.0,
            kinematics: KinematicCheck::default(),
            blend_offset: 0.0,
            blend_left_s: 0.0,
            load: LoadObserver::new(cfg.load, cfg.model, cfg.f_u0_n),
            capture_left_s: if cfg.load.enabled {
                cfg.load.capture_s
            } else {
                0.0
            },
        }
    }

    /// The load observer.
    pub fn load_observer(&self) -> &LoadObserver {
        &self.load
    }

    /// Configuration in use.
    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// The interlock (safe state, reason, entries).
    pub fn interlock(&self) -> &Interlock {
        &self.interlock
    }

    /// The reference generator.
    pub fn reference(&self) -> &Reference {
        &self.reference
    }

    /// Take over a machine at time t: start the reference from the measured
    /// (x1, x2) and continue from the thrust `f_u_now_n` the actuator is
    /// applying, so the first demand equals it (bumpless start).
    pub fn start_at(&mut self, t: f64, x1: f64, x2: f64, f_u_now_n: f64) {
        self.reference.start_at(t, x1, x2);
        self.interlock.set_last_output(f_u_now_n);
        let f = self.interlock.last_output();
        match &mut self.law {
            Law::Backstepping(b) => b.reset_bumpless(f),
            Law::PiFf(p) => p.reset_bumpless(f),
        }
        self.prev = None;
        self.observer.restart();
        if self.cfg.load.enabled {
            self.load = LoadObserver::new(self.cfg.load, self.cfg.model, f);
            self.capture_left_s = self.cfg.load.capture_s;
        }
    }

    /// The service is stopping: go to the safe state (latched).
    pub fn shutdown(&mut self) {
        self.interlock.engage(Fault::Shutdown);
    }

    /// Operator: hold the thrust (latched until `resume`).
    pub fn hold(&mut self) {
        self.interlock.engage(Fault::OperatorHold);
    }

    /// Operator: end an operator hold; the law takes over after the
    /// configured number of good samples.
    pub fn resume(&mut self) -> bool {
        self.interlock.unlatch(Some(Fault::OperatorHold))
    }

    /// Operator: acknowledge a latched law fault.
    pub fn acknowledge(&mut self) -> bool {
        if self.interlock.reason() == Some(Fault::OperatorHold) {
            return false;
        }
        self.interlock.unlatch(None)
    }

    /// Operator: new advance-speed setpoint [m/s], reached smoothly.
    pub fn set_velocity(&mut self, t: f64, v_mps: f64) {
        self.reference.retarget(t, v_mps);
    }

    /// One cycle.
    pub fn step(&mut self, inp: &Input) -> Output {
        let dt = inp.dt.max(0.0);
        self.since_prev += dt;
        let prev = self.prev.map(|(x1, x2)| (x1, x2, self.since_prev));
        let rejected = inp
            .link_fault
            .or_else(|| Interlock::validate(&self.cfg.limits, inp.x1, inp.x2, prev))
            .or_else(|| {
                self.kinematics
                    .check(&self.cfg.limits, inp.x1, inp.x2, prev)
            });
        if matches!(
            rejected,
            Some(Fault::PlantLost | Fault::InconsistentMeasurement)
        ) {
            // Whatever comes back is judged on its own, not against the
            // last sample of a plant that went away.
            self.prev = None;
        }

        let z_hat = match rejected {
            None => {
                self.prev = Some((inp.x1, inp.x2));
                self.since_prev = 0.0;
                self.observer.update(&self.cfg.model, inp.x2, dt)
            }
            Some(fault) => {
                self.observer.restart();
                self.interlock.engage(fault);
                self.observer.z_hat()
            }
        };
        let obs_on = self.cfg.load.enabled;
        if obs_on {
            if rejected.is_none() {
                self.load.update(inp.x2, z_hat, dt);
            } else {
                self.load.restart();
            }
        }
        let z = match self.cfg.friction {
            FrictionSource::Observer => z_hat,
            FrictionSource::Truth if inp.z_truth.is_finite() => inp.z_truth,
            FrictionSource::Truth => z_hat,
            FrictionSource::Zero => 0.0,
        };

        if rejected.is_none() && self.interlock.is_safe() && self.interlock.good_sample() {
            self.recover(inp, z);
        }

        let capturing = self.capture_left_s > 0.0 && !self.interlock.is_safe();
        if obs_on && rejected.is_none() {
            if capturing {
                // Bumpless start from the measured state: the thrust is held
                // while the observer learns the load; the reference follows
                // the machine and starts from where it is at release.
                self.reference.start_at(inp.t, inp.x1, inp.x2);
            } else {
                let v_limit = self.load.velocity_achievable();
                self.reference
                    .govern(inp.t, v_limit, self.cfg.load.governor_tau_s);
            }
        }
        let (x1d, x2d) = self.reference.at(inp.t);
        let mut signals = BacksteppingSignals {
            eta1: inp.x1 - x1d,
            eta2: f64::NAN,
            eta3: f64::NAN,
            ..BacksteppingSignals::default()
        };
        let mut law_active = false;
        let mut demand = self.interlock.last_output();
        if capturing {
            self.capture_left_s -= dt;
            if self.capture_left_s <= 0.0 {
                match &mut self.law {
                    Law::Backstepping(b) => b.reset_bumpless(demand),
                    Law::PiFf(p) => p.reset_bumpless(demand),
                }
            }
        } else if !self.interlock.is_safe() {
            law_active = true;
            demand = match &mut self.law {
                Law::Backstepping(b) => {
                    if obs_on && self.cfg.load.feed_law {
                        b.set_load_feed(Some(self.load.f_hat()));
                    }
                    let before = *b.state();
                    signals = b.step(inp.x1, inp.x2, z, x1d, x2d, dt);
                    let kb2 = b.gains().kb2;
                    if signals.d2 <= 0.0 || signals.eta2.abs() >= kb2 {
                        b.set_state(before);
                        self.interlock.engage(Fault::BarrierEscape);
                    } else if !signals.f_u.is_finite() || !b.state().u.is_finite() {
                        b.set_state(before);
                        self.interlock.engage(Fault::NonFiniteLawOutput);
                    }
                    signals.f_u
                }
                Law::PiFf(p) => {
                    if obs_on && self.cfg.load.feed_law {
                        p.set_load_feed(Some(self.load.w_hat()), x2d);
                    }
                    let f = p.step(inp.x1, x1d, x2d, dt);
                    signals.eta2 = inp.x2 - x2d;
                    signals.f_u = f;
                    signals.u = f - 0.5 * self.cfg.model.p_max_n;
                    if !f.is_finite() {
                        self.interlock.engage(Fault::NonFiniteLawOutput);
                    }
                    f
                }
            };
            if self.blend_left_s > 0.0 {
                let w = (self.blend_left_s / self.cfg.recovery_blend_s).clamp(0.0, 1.0);
                demand += self.blend_offset * w;
                self.blend_left_s -= dt;
            }
        }
        if !law_active
            && rejected.is_none()
            && let Law::Backstepping(b) = &self.law
        {
            // Keep the barrier margin visible while the law is suspended, on
            // samples that are valid (a rejected or stale one would show a
            // margin that is not the machine's).
            signals.eta2 = b.eta2(inp.x1, inp.x2, x1d, x2d);
        }
        let f_u = self.interlock.output(demand, dt);
        let p_max = self.cfg.interlock.p_max_n;
        let f_min = self.cfg.interlock.f_min_n;
        let at_bound =
            law_active && (demand >= p_max * (1.0 - 1e-9) || demand <= f_min * (1.0 + 1e-9));
        if obs_on && at_bound && rejected.is_none() {
            // Thrust at its bound and the machine lags: the reference
            // slips to it (no catching up of a lost distance later).
            let lagging = if demand >= p_max * (1.0 - 1e-9) {
                inp.x1 < x1d
            } else {
                inp.x1 > x1d
            };
            if lagging {
                self.reference.slip_to(inp.t, inp.x1);
            }
        }
        let load = if obs_on {
            self.load.record_sent(f_u);
            LoadSignals {
                f_hat_n: self.load.f_hat(),
                v_limit_mps: self.load.velocity_achievable(),
                // At a bound now, or the ground does not allow the setpoint
                // even at full thrust (the governor's planning margin aside).
                thrust_limited: at_bound
                    || self.reference.is_governed()
                    || self.load.thrust_needed(self.reference.setpoint()) > p_max,
                capturing,
            }
        } else {
            LoadSignals {
                thrust_limited: at_bound,
                ..LoadSignals::UNKNOWN
            }
        };
        let (state, barrier_ratio) = match &self.law {
            Law::Backstepping(b) => (*b.state(), signals.eta2.abs() / b.gains().kb2),
            Law::PiFf(_) => (
                BacksteppingState {
                    u: signals.u,
                    ..BacksteppingState::default()
                },
                f64::NAN,
            ),
        };
        Output {
            f_u_n: f_u,
            f_u_law_n: if law_active { demand } else { f_u },
            law_active,
            fault: self.interlock.reason(),
            rejected,
            x1d,
            x2d,
            z_used: z,
            signals,
            state,
            barrier_ratio,
            load,
        }
    }

    /// Hand control back to the law without a thrust step: restart the
    /// reference from where the machine is, re-seed the law from the thrust
    /// being actuated, and blend out any remaining difference.
    fn recover(&mut self, inp: &Input, z: f64) {
        let f_now = self.interlock.last_output();
        self.reference.reanchor(inp.t, inp.x1, inp.x2);
        match &mut self.law {
            Law::Backstepping(b) => b.reset_bumpless(f_now),
            Law::PiFf(p) => p.reset_bumpless(f_now),
        }
        self.interlock.release();
        // The first demand after release is evaluated by a probe copy, so the
        // blend offset is known before anything is actuated.
        let mut probe = self.law;
        let (x1d, x2d) = self.reference.at(inp.t);
        let first = match &mut probe {
            Law::Backstepping(b) => b.step(inp.x1, inp.x2, z, x1d, x2d, 0.0).f_u,
            Law::PiFf(p) => p.step(inp.x1, x1d, x2d, 0.0),
        };
        self.blend_offset = if first.is_finite() {
            f_now - first
        } else {
            0.0
        };
        self.blend_left_s = self.cfg.recovery_blend_s;
    }
}
