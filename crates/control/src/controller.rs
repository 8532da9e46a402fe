//! The soft-PLC program of one cycle: validate the measurement, estimate
//! the friction state, run the chosen law against the reference, interlock
//! the output, and decide when the law may take over again. `simulate` and
//! the real-time `run` drive this same code.

use crate::backstepping::{
    Backstepping, BacksteppingGains, BacksteppingSignals, BacksteppingState, InputFilter,
};
use crate::interlock::{
    Fault, FaultSet, Interlock, InterlockConfig, KinematicCheck, ValidationLimits,
};
use crate::load_observer::{LoadObserver, LoadObserverConfig};
use crate::model::NominalModel;
use crate::observer::FrictionObserver;
use crate::pi_ff::{PiFf, PiFfGains};
use crate::reference::{GOVERNOR_DEADBAND_MPS, Reference, ReferenceConfig};
use crate::velocity::{VelocityEstimator, VelocityEstimatorConfig, VelocitySource};

/// Which control law runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum LawKind {
    /// The paper's law with its input filter.
    Backstepping,
    /// The paper's law without the filter (paper Fig. 8).
    BacksteppingUnfiltered,
    /// PI + friction feed-forward baseline.
    PiFf,
}

impl LawKind {
    /// Every law. Names (config files, command line, telemetry) are not the
    /// core's business: they are the protocol's `LawKind` codes, mapped in
    /// `shield_program::codes` (one table for every process).
    pub const ALL: [LawKind; 3] = [
        LawKind::Backstepping,
        LawKind::BacksteppingUnfiltered,
        LawKind::PiFf,
    ];
}

/// Where the law takes the (unmeasurable) friction state z from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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
    /// Where x2 comes from: the velocity sensor or the estimator.
    pub velocity: VelocitySource,
    /// Tuning of the velocity estimator (used with a derived velocity).
    pub estimator: VelocityEstimatorConfig,
}

impl ControllerConfig {
    /// A complete configuration for tests and examples: the paper's model
    /// and printed gains with the first release's 1 kHz filter gain
    /// (c3 = 10), a 1 mm/s reference without soft start, a hold at 1e6 N/s,
    /// 3 good samples to recover, latching law faults, the load observer
    /// off. Callers change what they test with struct update syntax.
    pub fn example(law: LawKind) -> Self {
        use crate::interlock::SafeAction;
        use crate::rbf::RbfLayout;
        Self {
            law,
            friction: FrictionSource::Observer,
            model: NominalModel::PAPER,
            gains: BacksteppingGains {
                c3: 10.0,
                anti_windup: true,
                rbf: RbfLayout::PAPER,
                ..BacksteppingGains::PAPER
            },
            pi: PiFfGains {
                wc_rad_per_s: 20.0,
                ki_ratio: 5.0,
            },
            reference: ReferenceConfig {
                velocity_mps: 1e-3,
                soft_start_tau_s: 0.0,
                retarget_tau_s: 1.0,
            },
            interlock: InterlockConfig {
                f_min_n: 1e5,
                p_max_n: 1.28e7,
                action: SafeAction::Hold { rate_n_per_s: 1e6 },
                stop_rate_n_per_s: 2e6,
                recovery_samples: 3,
                latch_law_faults: true,
            },
            limits: ValidationLimits {
                x1_min_m: -1.0,
                x1_max_m: 1e4,
                x2_max_abs_mps: 0.05,
                max_jump_m: 5e-3,
                consistency_limit_m: 5e-4,
                consistency_tau_s: 2.0,
            },
            f_u0_n: 7.77e6,
            x1_0_m: 0.0,
            z0_m: 0.0,
            recovery_blend_s: 0.5,
            load: LoadObserverConfig::OFF,
            velocity: VelocitySource::Measured,
            estimator: VelocityEstimatorConfig::DEFAULT,
        }
    }
}

/// One cycle's input.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Input {
    /// Controller time [s] (time of validity of the measurement).
    pub t: f64,
    /// Time since the previous cycle [s] (the real elapsed time).
    pub dt: f64,
    /// Measured displacement [m].
    pub x1: f64,
    /// Measured velocity [m/s]; ignored (and may be NaN) when the velocity
    /// is derived.
    pub x2: f64,
    /// True bristle state from an emulator [m]; NaN when there is none.
    pub z_truth: f64,
    /// A fault the runtime detected on the link (stale, lost, gaps, overruns).
    pub link_fault: Option<Fault>,
}

/// One cycle's output and every signal worth recording.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Output {
    /// Thrust to actuate [N]: finite and in [f_min, P_max], always.
    pub f_u_n: f64,
    /// What the law asked for before the interlock [N] (the actuated value
    /// while the law is suspended).
    pub f_u_law_n: f64,
    /// True while the law ran this cycle.
    pub law_active: bool,
    /// Primary reason of the safe state: the earliest-engaged active fault.
    pub fault: Option<Fault>,
    /// Every active fault (empty exactly when `fault` is None).
    pub faults: FaultSet,
    /// This cycle's measurement was rejected.
    pub rejected: Option<Fault>,
    /// Reference displacement [m].
    pub x1d: f64,
    /// Reference velocity [m/s].
    pub x2d: f64,
    /// Friction state the law used [m].
    pub z_used: f64,
    /// Velocity the law used [m/s]: the measurement, or the estimate when
    /// the velocity is derived (NaN before the first sample).
    pub x2_used: f64,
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
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
enum Law {
    Backstepping(Backstepping),
    PiFf(PiFf),
}

/// The controller program (pure; no allocation in `step`).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Controller {
    cfg: ControllerConfig,
    law: Law,
    reference: Reference,
    observer: FrictionObserver,
    interlock: Interlock,
    // Last accepted sample (x1 [m], x2 [m/s], t [s]): the interval to a new
    // sample is the difference of the times of validity, never a sum of
    // cycle dts (which counted a gap twice).
    prev: Option<(f64, f64, f64)>,
    kinematics: KinematicCheck,
    blend_offset: f64,
    blend_left_s: f64,
    // The law's estimates are not to be trusted at the next recovery.
    law_suspect: bool,
    load: LoadObserver,
    capture_left_s: f64,
    velocity: VelocityEstimator,
    // The thrust is at P_max and the machine lags: the governor holds the
    // reference speed near the measured one ([`SLIP_SPEED_MARGIN_OF_KB2`]).
    slipping: bool,
}

/// While the thrust is at P_max and the machine lags, the reference speed is
/// held at most this fraction of the barrier kb2 above the measured speed.
/// The load observer's speed limit comes from the nominal friction model;
/// where the machine's friction is higher than the model's (a model scale of
/// 0.6 on sigma2 at 1.8 mm/s: 3 MN more than planned), the machine advances
/// far slower than that limit at full thrust, and a reference running at the
/// limit puts |eta2| = |x2 - x2d| next to kb2, where a stall of the cycle
/// pushes it across. Half the barrier leaves the other half for what the
/// law's own terms add to eta2, noise and a stall.
pub const SLIP_SPEED_MARGIN_OF_KB2: f64 = 0.5;

/// During an operator hold the shield counts as stopped when its accepted
/// velocity is at most this fraction of the nominal Stribeck velocity
/// (0.03 mm/s with the paper's 0.3 mm/s): deep in the stiction, where the
/// friction rises towards Fs and the shield comes to rest whatever the
/// thrust still does; 1.5 sd of the envelope's noisiest velocity sensor, so
/// a noisy sample takes the thrust only when the shield is nearly at rest.
pub const STOP_SETTLED_OF_VS: f64 = 0.1;

/// Faults after which the law's estimates restart from their initial
/// values: the law left its barrier or went non-finite (its state is wound
/// up, SPEC §4), or it adapted on a sensor that lied. After other faults the
/// estimates came from validated samples and are kept: resetting them costs
/// a thrust transient on every data gap.
const LAW_STATE_SUSPECT: FaultSet = FaultSet::only(Fault::BarrierEscape)
    .union(FaultSet::only(Fault::NonFiniteLawOutput))
    .union(FaultSet::only(Fault::InconsistentMeasurement));

impl Controller {
    /// Controller at t = 0 with thrust F_u(0).
    pub fn new(cfg: ControllerConfig) -> Self {
        let law = match cfg.law {
            // The filter's anti-windup range is the interlock's: one range.
            LawKind::Backstepping => Law::Backstepping(
                Backstepping::new(cfg.gains, cfg.model, InputFilter::Filtered, cfg.f_u0_n)
                    .with_thrust_range(cfg.interlock.f_min_n, cfg.interlock.p_max_n),
            ),
            LawKind::BacksteppingUnfiltered => Law::Backstepping(
                Backstepping::new(cfg.gains, cfg.model, InputFilter::Unfiltered, cfg.f_u0_n)
                    .with_thrust_range(cfg.interlock.f_min_n, cfg.interlock.p_max_n),
            ),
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
            kinematics: KinematicCheck::default(),
            blend_offset: 0.0,
            blend_left_s: 0.0,
            law_suspect: false,
            load: LoadObserver::new(cfg.load, cfg.model, cfg.f_u0_n),
            capture_left_s: if cfg.load.enabled {
                cfg.load.capture_s
            } else {
                0.0
            },
            velocity: VelocityEstimator::new(cfg.estimator, &cfg.model),
            slipping: false,
        }
    }

    /// The load observer.
    pub fn load_observer(&self) -> &LoadObserver {
        &self.load
    }

    /// The velocity estimator (used when the velocity is derived).
    pub fn velocity_estimator(&self) -> &VelocityEstimator {
        &self.velocity
    }

    fn derived(&self) -> bool {
        self.cfg.velocity == VelocitySource::Derived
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
    /// applying, so the first demand equals it (bumpless start). With a
    /// derived velocity x2 is ignored: the estimate starts from rest.
    pub fn start_at(&mut self, t: f64, x1: f64, x2: f64, f_u_now_n: f64) {
        let x2 = if self.derived() { 0.0 } else { x2 };
        self.velocity.reset();
        self.reference.start_at(t, x1, x2);
        self.interlock.set_last_output(f_u_now_n);
        let f = self.interlock.last_output();
        match &mut self.law {
            Law::Backstepping(b) => b.reseed(f),
            Law::PiFf(p) => p.reset_bumpless(f),
        }
        self.law_suspect = false;
        self.prev = None;
        self.slipping = false;
        self.observer.restart();
        if self.cfg.load.enabled {
            self.load = LoadObserver::new(self.cfg.load, self.cfg.model, f);
            self.capture_left_s = self.cfg.load.capture_s;
        } else if self.derived() {
            // The estimator's thrust history (the observer is not used).
            self.load = LoadObserver::new(self.cfg.load, self.cfg.model, f);
        }
    }

    /// The service is stopping: go to the safe state (latched).
    pub fn shutdown(&mut self) {
        self.interlock.engage(Fault::Shutdown);
    }

    /// Operator: stop the advance, from this call on (latched until
    /// `resume`, whatever else is active). The thrust ramps at the
    /// interlock's stop rate to [`Self::standstill_thrust`] and the
    /// standstill trim then holds the shield still. A hold pressed again
    /// while one is active (latched, or resumed and waiting for the
    /// recovery count) latches it again and keeps its standstill thrust.
    pub fn hold(&mut self) {
        if self.interlock.faults().contains(Fault::OperatorHold) {
            self.interlock.engage(Fault::OperatorHold);
            return;
        }
        let standstill = self.standstill_thrust();
        self.interlock.engage(Fault::OperatorHold);
        self.interlock.begin_stop(standstill);
    }

    /// The thrust that keeps a stopped shield against the face without
    /// advancing [N]: the earth pressure plus the nominal Coulomb friction,
    /// the bristle force of a shield that came to rest from sliding (a
    /// thrust of the earth pressure alone lets the bristles relax and the
    /// ground push the shield back by about Fc / sigma0, 1.4 mm with the
    /// paper's friction). The earth pressure is the load observer's
    /// estimate, or without one the steady force balance of the nominal
    /// model at the last accepted velocity: the thrust being actuated
    /// minus the steady friction sgn(v) g(v) + J2 v. Inside the Stribeck velocity that balance says
    /// nothing (the shield already stands in its stiction), and the thrust
    /// being actuated is the one that holds it. Not clamped: the interlock
    /// clamps it.
    pub fn standstill_thrust(&self) -> f64 {
        let f_hat = self.load.f_hat();
        let m = &self.cfg.model;
        if self.cfg.load.enabled && f_hat.is_finite() {
            return f_hat + m.fc_n;
        }
        let v = self.prev.map_or(0.0, |(_, x2, _)| x2);
        let f_u = self.interlock.last_output();
        if v.abs() < m.vs_mps {
            f_u
        } else {
            f_u - v.signum() * m.g(v) - m.j2() * v + m.fc_n
        }
    }

    /// Operator: end an operator hold (true when one was active); the law
    /// takes over once no other fault is active and the recovery count of
    /// good samples is met.
    pub fn resume(&mut self) -> bool {
        self.interlock.resume()
    }

    /// Operator: acknowledge the latched law and sensor faults (never a hold
    /// or the shutdown); true when something was unlatched.
    pub fn acknowledge(&mut self) -> bool {
        self.interlock.acknowledge()
    }

    /// Every active fault.
    pub fn faults(&self) -> FaultSet {
        self.interlock.faults()
    }

    /// Disagreement between the change of x1 and the integral of x2 over
    /// the accepted samples [m].
    pub fn kinematic_residual_m(&self) -> f64 {
        self.kinematics.residual_m()
    }

    /// Travel the velocity estimate predicted over the current run of
    /// bit-identical x1 samples (derived velocity) [m].
    pub fn frozen_travel_m(&self) -> f64 {
        self.kinematics.frozen_travel_m()
    }

    /// A fault the runtime detected outside any sample (the overrun
    /// budget): engaged now, whatever the sample of this cycle says.
    pub fn engage(&mut self, fault: Fault) {
        self.interlock.engage(fault);
    }

    /// A cycle without a new sample while nothing is wrong with the link:
    /// the law is not stepped (it runs on samples at their own times), but
    /// the interlock acts on this cycle, so a hold, a stop or any fault
    /// engaged since `prev` changes the output now. Otherwise the last
    /// demand is held.
    pub fn hold_cycle(&mut self, prev: &Output, dt: f64) -> Output {
        let safe = self.interlock.is_safe();
        let demand = if prev.law_active && !safe {
            prev.f_u_law_n
        } else {
            self.interlock.last_output()
        };
        let f_u = self.interlock.output(demand, dt);
        Output {
            f_u_n: f_u,
            f_u_law_n: if safe { f_u } else { demand },
            law_active: prev.law_active && !safe,
            fault: self.interlock.reason(),
            faults: self.interlock.faults(),
            rejected: None,
            ..*prev
        }
    }

    /// Operator: new advance-speed setpoint [m/s], reached smoothly.
    pub fn set_velocity(&mut self, t: f64, v_mps: f64) {
        self.reference.retarget(t, v_mps);
    }

    /// One cycle whose command follows the previous one by the sample
    /// interval `inp.dt` (a loop clocked by its samples).
    pub fn step(&mut self, inp: &Input) -> Output {
        self.step_commanded(inp, inp.dt)
    }

    /// One cycle. The law, its filters and its estimators advance by the
    /// interval between the samples' times of validity (`inp.dt`); the
    /// interlock's output stage (the safe ramp's rate, the held thrust's
    /// filter) by `command_dt` [s], the time since the previous command,
    /// because its rates are the actuator's, command to command. The two
    /// differ when samples arrive late or after a gap.
    pub fn step_commanded(&mut self, inp: &Input, command_dt: f64) -> Output {
        let dt = inp.dt.max(0.0);
        // A NaN or backwards time gives 0 (max ignores NaN): the predictor
        // then expects the last position, which is the conservative guess.
        let prev = self.prev.map(|(x1, x2, t)| (x1, x2, (inp.t - t).max(0.0)));
        let derived = self.derived();
        // With a derived velocity the checks judge x1 against the model's
        // a-priori velocity (thrust in effect, nominal bristle force, load
        // estimate): the measurement's x2 is never read.
        let (f_app, f_fric) = if derived {
            let x2p = self.velocity.x2_hat();
            (
                self.load.applied(),
                self.cfg.model.j1(x2p) * self.observer.z_hat(),
            )
        } else {
            (f64::NAN, f64::NAN)
        };
        let x2_check = if derived {
            self.velocity.prior(f_app, f_fric)
        } else {
            inp.x2
        };
        let rejected = inp
            .link_fault
            .or_else(|| Interlock::validate(&self.cfg.limits, inp.x1, x2_check, prev))
            .or_else(|| {
                if derived {
                    self.kinematics.check_derived(
                        &self.cfg.limits,
                        self.cfg.estimator.frozen_distance_m,
                        inp.x1,
                        x2_check,
                        prev,
                    )
                } else {
                    self.kinematics
                        .check(&self.cfg.limits, inp.x1, inp.x2, prev)
                }
            });
        if matches!(
            rejected,
            Some(Fault::PlantLost | Fault::InconsistentMeasurement)
        ) {
            // Whatever comes back is judged on its own, not against the
            // last sample of a plant that went away.
            self.prev = None;
            self.velocity.reset();
        }
        let x2 = if !derived {
            inp.x2
        } else if rejected.is_none() {
            self.velocity.update(inp.x1, dt, f_app, f_fric)
        } else {
            self.velocity.reanchor();
            self.velocity.x2_hat()
        };

        let z_hat = match rejected {
            None => {
                self.prev = Some((inp.x1, x2, inp.t));
                self.observer.update(&self.cfg.model, x2, dt)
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
                self.load.update(x2, z_hat, dt);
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

        if rejected.is_none() {
            // An operator hold: the shield that came to rest during the ramp
            // keeps the thrust it stopped at.
            if x2 <= STOP_SETTLED_OF_VS * self.cfg.model.vs_mps {
                self.interlock.settle_stop();
            }
            // A stopped shield still creeps while its bristles settle and
            // when the load estimate is off: the trim turns the measured
            // velocity into a thrust correction, J2 x2 dt / tau with tau =
            // 1 s, a first-order decay of the creep on the nominal model;
            // slow against the thrust loop and the valves, fast against the
            // bristles' settling (sigma2 / sigma0, about 8 s with the
            // paper's friction). (Written without the division by 1 s.)
            self.interlock.trim_stop(-self.cfg.model.j2() * x2 * dt);
        }
        if rejected.is_none() && self.interlock.is_safe() && self.interlock.good_sample() {
            self.recover(inp, x2, z);
        }

        let capturing = self.capture_left_s > 0.0 && !self.interlock.is_safe();
        // The governor's speed limit, kept for the output: nothing below
        // changes the load estimate it is computed from (a Newton solve).
        let mut v_limit = None;
        if obs_on && rejected.is_none() {
            if capturing {
                // Bumpless start from the measured state: the thrust is held
                // while the observer learns the load; the reference follows
                // the machine and starts from where it is at release.
                self.reference.start_at(inp.t, inp.x1, x2);
            } else {
                let mut v = self.load.velocity_achievable();
                if self.slipping {
                    // What the machine does at full thrust, not what the
                    // nominal model says it could.
                    v = v.min(x2 + SLIP_SPEED_MARGIN_OF_KB2 * self.cfg.gains.kb2);
                }
                v_limit = Some(v);
                self.reference
                    .govern(inp.t, v, self.cfg.load.governor_tau_s);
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
                    signals = b.step(inp.x1, x2, z, x1d, x2d, dt);
                    let kb2 = b.gains().kb2;
                    if signals.d2 <= 0.0 || signals.eta2.abs() >= kb2 {
                        b.set_state(before);
                        self.interlock.engage(Fault::BarrierEscape);
                    } else if !signals.f_u.is_finite() || !b.state().is_finite() {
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
                    signals.eta2 = x2 - x2d;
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
            signals.eta2 = b.eta2(inp.x1, x2, x1d, x2d);
        }
        if !self
            .interlock
            .faults()
            .intersection(LAW_STATE_SUSPECT)
            .is_empty()
        {
            self.law_suspect = true;
        }
        let f_u = self.interlock.output(demand, command_dt);
        let p_max = self.cfg.interlock.p_max_n;
        let f_min = self.cfg.interlock.f_min_n;
        let at_bound =
            law_active && (demand >= p_max * (1.0 - 1e-9) || demand <= f_min * (1.0 + 1e-9));
        if obs_on && at_bound && rejected.is_none() {
            // Thrust at its bound and the machine lags: the reference
            // slips to it (no catching up of a lost distance later).
            let at_p_max = demand >= p_max * (1.0 - 1e-9);
            let lagging = if at_p_max { inp.x1 < x1d } else { inp.x1 > x1d };
            if lagging {
                self.reference.slip_to(inp.t, inp.x1);
                // Behind at P_max: the speed cap of the governor, from the
                // next cycle on (at f_min the machine runs ahead: no cap).
                self.slipping |= at_p_max;
            }
        }
        if self.slipping && (!law_active || demand < self.cfg.load.thrust_margin * p_max) {
            // Below the governor's planning thrust (or no law): the model's
            // limit is what the ground allows again.
            self.slipping = false;
        }
        if obs_on || derived {
            self.load.record_sent(f_u);
        }
        let load = if obs_on {
            LoadSignals {
                f_hat_n: self.load.f_hat(),
                v_limit_mps: v_limit.unwrap_or_else(|| self.load.velocity_achievable()),
                // At a bound now, or the ground does not allow the setpoint
                // even at full thrust (the governor's planning margin aside).
                thrust_limited: at_bound
                    || self.reference.is_governed()
                    || self.thrust_needed_for_setpoint(x2d) > p_max,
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
            fault: self.interlock.primary(),
            faults: self.interlock.faults(),
            rejected,
            x1d,
            x2d,
            z_used: z,
            x2_used: x2,
            signals,
            state,
            barrier_ratio,
            load,
        }
    }

    /// Steady thrust the setpoint needs [N], for the thrust-limited flag.
    /// While the reference still moves towards the setpoint (start, speed
    /// change, governor) the nominal curve predicts it from the load
    /// estimate, F_hat + g(v) + sigma2 v, so a setpoint the ground cannot
    /// carry is reported before the thrust reaches its bound. Once the
    /// reference runs at the setpoint, the thrust that holds it now decides
    /// (w_hat + J2n v): with a friction model that differs from the
    /// machine, F_hat + g(v) + sigma2 v is off by the model's error until
    /// the bristle estimate has converged, which at low speed takes
    /// minutes ([`LoadObserver::thrust_needed_from`]).
    fn thrust_needed_for_setpoint(&self, x2d: f64) -> f64 {
        let v_sp = self.reference.setpoint();
        if (x2d - v_sp).abs() <= GOVERNOR_DEADBAND_MPS {
            self.load.thrust_needed_from(v_sp, x2d)
        } else {
            self.load.thrust_needed(v_sp)
        }
    }

    /// Hand control back to the law without a thrust step: restart the
    /// reference from where the machine is, re-seed the law from the thrust
    /// being actuated, and blend out any remaining difference. After a
    /// fault of [`LAW_STATE_SUSPECT`] (or with any estimate non-finite)
    /// every estimate restarts from its initial value: the rolled-back state
    /// is the wound-up one that caused the fault.
    fn recover(&mut self, inp: &Input, x2: f64, z: f64) {
        let f_now = self.interlock.last_output();
        self.reference.reanchor(inp.t, inp.x1, x2);
        self.slipping = false;
        match &mut self.law {
            Law::Backstepping(b) if self.law_suspect || !b.state().is_finite() => b.reseed(f_now),
            Law::Backstepping(b) => b.reset_bumpless(f_now),
            Law::PiFf(p) => p.reset_bumpless(f_now),
        }
        self.law_suspect = false;
        self.interlock.release();
        // The first demand after release is evaluated by a probe copy, so the
        // blend offset is known before anything is actuated.
        let mut probe = self.law;
        let (x1d, x2d) = self.reference.at(inp.t);
        let first = match &mut probe {
            Law::Backstepping(b) => b.step(inp.x1, x2, z, x1d, x2d, 0.0).f_u,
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

#[cfg(test)]
mod tests {
    use super::*;

    const V: f64 = 1e-3;
    const MS: f64 = 1e-3;

    fn config(law: LawKind) -> ControllerConfig {
        ControllerConfig::example(law)
    }

    fn sample(k: u32, x2: f64) -> Input {
        let t = f64::from(k) * MS;
        Input {
            t,
            dt: MS,
            x1: V * t,
            x2,
            z_truth: f64::NAN,
            link_fault: None,
        }
    }

    fn law_state(c: &mut Controller) -> &mut Backstepping {
        match &mut c.law {
            Law::Backstepping(b) => b,
            Law::PiFf(_) => unreachable!("backstepping configured"),
        }
    }

    /// The state a sampled law is in when it leaves its barrier: theta2 two
    /// orders of magnitude past its continuous-time value.
    const WOUND_UP: BacksteppingState = BacksteppingState {
        theta1: 40.0,
        theta2: 1.7e5,
        theta3: 3.0,
        d_hat: -5e3,
        sigma0_hat: 0.2,
        sigma1_hat: 0.1,
        j2_hat: 0.3,
        u: 4e6,
    };

    /// Defect 3: the law came back from a barrier escape with the wound-up
    /// estimates that caused it (only u was re-seeded).
    #[test]
    fn recovery_after_a_barrier_escape_reseeds_every_estimate() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        for k in 1..5 {
            assert!(c.step(&sample(k, V)).law_active);
        }
        law_state(&mut c).set_state(WOUND_UP);
        // 10 mm/s too fast: |eta2| = 9e-3 >= kb2.
        let out = c.step(&sample(5, 10.0 * V));
        assert_eq!(out.fault, Some(Fault::BarrierEscape));
        assert!(c.acknowledge());
        let mut k = 6;
        let out = loop {
            let out = c.step(&sample(k, V));
            k += 1;
            if out.law_active {
                break out;
            }
            assert!(k < 20, "law never returned");
        };
        let s = out.state;
        // One tick from the initial estimates, not from the wound-up ones.
        assert!(s.theta2.abs() < 1e3, "theta2 {} after recovery", s.theta2);
        assert!(s.theta1.abs() < 1.0, "theta1 {}", s.theta1);
        assert!(s.d_hat.abs() < 1.0, "d_hat {}", s.d_hat);
        // Bumpless: the first demand is the thrust being actuated.
        assert!((out.f_u_law_n - out.f_u_n).abs() < 1.0, "{out:?}");
    }

    /// After a data fault the estimates came from validated samples: they
    /// are kept (re-seeding them would cost a thrust transient per gap).
    #[test]
    fn recovery_after_a_data_fault_keeps_the_estimates() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        // 0.1 mm/s behind the reference: theta2 adapts.
        for k in 1..20 {
            c.step(&sample(k, 0.9 * V));
        }
        let before = *law_state(&mut c).state();
        assert!(before.theta2 > 1.0, "{before:?}");
        for k in 20..40 {
            let out = c.step(&Input {
                link_fault: Some(Fault::StaleMeasurement),
                ..sample(k, 0.9 * V)
            });
            assert!(!out.law_active);
        }
        let out = (40..43)
            .map(|k| c.step(&sample(k, 0.9 * V)))
            .last()
            .unwrap();
        assert!(out.law_active);
        // One tick of adaptation and leakage away from where it stopped.
        let rel = (out.state.theta2 - before.theta2).abs() / before.theta2;
        assert!(
            rel < 0.05,
            "theta2 {} -> {}",
            before.theta2,
            out.state.theta2
        );
    }

    /// Defect 3: a non-finite estimate that does not reach u this tick (theta3
    /// of the unfiltered law never does) was never detected.
    #[test]
    fn a_non_finite_estimate_is_a_law_fault_even_when_u_is_finite() {
        let mut c = Controller::new(config(LawKind::BacksteppingUnfiltered));
        c.step(&sample(1, V));
        let s = BacksteppingState {
            theta3: f64::NAN,
            ..*law_state(&mut c).state()
        };
        law_state(&mut c).set_state(s);
        let out = c.step(&sample(2, V));
        assert_eq!(out.fault, Some(Fault::NonFiniteLawOutput), "{out:?}");
    }

    /// Defect 3: the rollback restored a state with a NaN estimate and the
    /// recovery kept it, so the law faulted again on its first tick back.
    #[test]
    fn the_law_returns_finite_after_a_non_finite_estimate() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        c.step(&sample(1, V));
        let s = BacksteppingState {
            theta1: f64::NAN,
            ..*law_state(&mut c).state()
        };
        law_state(&mut c).set_state(s);
        assert_eq!(c.step(&sample(2, V)).fault, Some(Fault::NonFiniteLawOutput));
        assert!(c.acknowledge());
        for k in 3..6 {
            c.step(&sample(k, V));
        }
        for k in 6..30 {
            let out = c.step(&sample(k, V));
            assert!(out.law_active && out.fault.is_none(), "cycle {k}: {out:?}");
            assert!(out.f_u_law_n.is_finite());
        }
    }

    /// A stroke-only machine: the measured x2 is never read (NaN, inf or a
    /// lie give the same outputs) and the law runs on the estimate.
    #[test]
    fn a_derived_velocity_ignores_the_measured_one() {
        let cfg = ControllerConfig {
            velocity: VelocitySource::Derived,
            ..config(LawKind::Backstepping)
        };
        let outs: Vec<Vec<Output>> = [f64::NAN, f64::INFINITY, 5.0, V]
            .iter()
            .map(|&x2| {
                let mut c = Controller::new(cfg);
                (1..500).map(|k| c.step(&sample(k, x2))).collect()
            })
            .collect();
        for o in &outs[1..] {
            assert_eq!(format!("{o:?}"), format!("{:?}", outs[0]));
        }
        // (Open loop: the samples do not answer the thrust, so this old
        // profile winds up and trips; identically for every x2.)
        assert!(
            outs[0]
                .iter()
                .all(|o| o.f_u_n.is_finite() && o.x2_used.is_finite())
        );
        assert!(outs[0].iter().all(|o| o.rejected.is_none()));
    }

    /// The example is what its documentation promises: the first
    /// release's 1 kHz filter gain, not the paper's c3 = 500.
    #[test]
    fn the_example_configuration_is_the_documented_one() {
        let c = config(LawKind::Backstepping);
        assert_eq!(c.gains.c3, 10.0);
        assert_ne!(BacksteppingGains::PAPER.c3, c.gains.c3);
        assert!(c.gains.anti_windup);
        assert_eq!(c.reference.velocity_mps, 1e-3);
        assert_eq!(c.reference.soft_start_tau_s, 0.0);
        assert_eq!(c.interlock.recovery_samples, 3);
        assert!(c.interlock.latch_law_faults);
        assert!(!c.load.enabled);
    }

    /// A take-over at t = 2 s of a machine at 0.5 m, 0.8 mm/s, pushed with
    /// 6 MN: the reference starts there and the thrust continues from 6 MN.
    #[test]
    fn a_take_over_starts_from_the_measured_state_and_the_applied_thrust() {
        for law in [LawKind::Backstepping, LawKind::PiFf] {
            let mut c = Controller::new(config(law));
            c.start_at(2.0, 0.5, 8e-4, 6e6);
            assert_eq!(c.interlock().last_output(), 6e6, "{law:?}");
            let out = c.step(&Input {
                t: 2.0,
                dt: MS,
                x1: 0.5,
                x2: 8e-4,
                z_truth: f64::NAN,
                link_fault: None,
            });
            assert!(out.law_active && out.fault.is_none(), "{law:?}: {out:?}");
            assert_eq!(out.x1d, 0.5, "{law:?}: the reference starts at x1");
            assert!(
                (out.f_u_n - 6e6).abs() < 1e4,
                "{law:?}: bumpless, {} N",
                out.f_u_n
            );
        }
    }

    /// The kinematic residual the controller reports is its check's: x1
    /// advancing 1 um a sample while x2 reads 0 accumulates (leakily).
    #[test]
    fn the_reported_kinematic_residual_and_frozen_travel_are_the_checks() {
        let mut c = Controller::new(config(LawKind::PiFf));
        let mut r = 0.0;
        let decay = (-MS / c.config().limits.consistency_tau_s).exp();
        for k in 1..20u32 {
            c.step(&Input {
                x1: f64::from(k) * 1e-6,
                x2: 0.0,
                ..sample(k, 0.0)
            });
            if k > 1 {
                r = r * decay + 1e-6;
            }
            assert!((c.kinematic_residual_m() - r).abs() < 1e-15, "{k}");
        }
        assert!(r > 1e-5);
        // Derived velocity: x1 repeated bit for bit while the estimate
        // moves adds up the travel it predicts.
        let cfg = ControllerConfig {
            velocity: VelocitySource::Derived,
            ..config(LawKind::PiFf)
        };
        let mut c = Controller::new(cfg);
        for k in 1..200u32 {
            c.step(&sample(k, f64::NAN));
        }
        assert_eq!(c.frozen_travel_m(), 0.0, "x1 changes every sample");
        let frozen = c.step(&Input {
            x1: V * 0.199,
            ..sample(200, f64::NAN)
        });
        assert!(frozen.fault.is_none());
        c.step(&Input {
            x1: V * 0.199,
            ..sample(201, f64::NAN)
        });
        let travel = c.frozen_travel_m();
        assert!(travel > 1e-7 && travel < 1e-5, "{travel}");
    }

    /// Faults the runtime finds outside any sample, and the operator's and
    /// the service's own, act at once and latch as documented.
    #[test]
    fn engage_hold_and_shutdown_enter_the_safe_state_at_once() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        for k in 1..5 {
            assert!(c.step(&sample(k, V)).law_active);
        }
        c.engage(Fault::OverrunBudget);
        assert!(c.interlock().is_safe());
        let out = c.step(&sample(5, V));
        assert_eq!(out.fault, Some(Fault::OverrunBudget));
        assert!(!out.law_active);
        assert!(c.acknowledge(), "a law fault is acknowledged");
        assert!(!c.acknowledge(), "nothing left to acknowledge");
        let mut c = Controller::new(config(LawKind::Backstepping));
        c.step(&sample(1, V));
        c.hold();
        assert_eq!(c.step(&sample(2, V)).fault, Some(Fault::OperatorHold));
        assert!(!c.acknowledge(), "acknowledge never ends a hold");
        for k in 3..20 {
            assert_eq!(
                c.step(&sample(k, V)).fault,
                Some(Fault::OperatorHold),
                "{k}"
            );
        }
        assert!(c.resume());
        assert!(c.resume(), "the hold is active until the recovery count");
        let mut k = 20;
        while c.step(&sample(k, V)).fault.is_some() {
            k += 1;
            assert!(k < 30, "the hold never ended");
        }
        assert!(!c.resume(), "no hold left");
        c.shutdown();
        assert_eq!(c.step(&sample(k + 1, V)).fault, Some(Fault::Shutdown));
        assert!(!c.resume() && !c.acknowledge(), "nothing ends a shutdown");
        assert!(c.faults().contains(Fault::Shutdown));
    }

    /// A cycle without a new sample: while nothing is wrong the law's last
    /// demand is actuated again (not the last actuated value, not the law
    /// re-run); a law that was not running keeps the interlock's output;
    /// a fault engaged since acts in this cycle.
    #[test]
    fn a_cycle_without_a_sample_repeats_the_demand_or_acts_on_a_new_fault() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        let mut prev = c.step(&sample(1, V));
        for k in 2..5 {
            prev = c.step(&sample(k, V));
        }
        assert!(prev.law_active && prev.fault.is_none());
        let demand = prev.f_u_law_n;
        // Every field the cycle must set itself differs in `prev`.
        let demand = demand + 1e5;
        let prev = Output {
            f_u_law_n: demand,
            f_u_n: demand - 2e5,
            rejected: Some(Fault::MeasurementJump),
            fault: Some(Fault::PlantLost),
            faults: FaultSet::only(Fault::PlantLost),
            ..prev
        };
        let out = c.hold_cycle(&prev, MS);
        assert_eq!((out.f_u_n, out.f_u_law_n), (demand, demand));
        assert!(out.law_active && out.fault.is_none() && out.faults.is_empty());
        assert_eq!(out.rejected, None);
        // The law was not running (waiting, or just recovered): the
        // interlock's output, not the stale demand.
        let last = c.interlock().last_output();
        let idle = Output {
            law_active: false,
            f_u_law_n: last + 2e5,
            ..prev
        };
        let out = c.hold_cycle(&idle, MS);
        assert!(!out.law_active);
        assert_eq!((out.f_u_n, out.f_u_law_n), (last, last));
        // A hold engaged since the last sample: safe now, moving at the
        // stop rate at most.
        let stop_rate = config(LawKind::Backstepping).interlock.stop_rate_n_per_s;
        c.hold();
        let before = c.interlock().last_output();
        let out = c.hold_cycle(&prev, MS);
        assert_eq!(out.fault, Some(Fault::OperatorHold));
        assert!(out.faults.contains(Fault::OperatorHold) && !out.law_active);
        assert_eq!(
            out.f_u_law_n, out.f_u_n,
            "the actuated value while suspended"
        );
        assert!((out.f_u_n - before).abs() <= stop_rate * MS + 1e-6);
        assert_eq!(out.rejected, None);
    }

    /// The standstill thrust without a load estimate is the steady balance of
    /// the nominal model at the last accepted speed, from the Stribeck speed up;
    /// inside it (and before any sample) the thrust being actuated.
    #[test]
    fn the_standstill_thrust_without_an_estimate_is_the_steady_balance() {
        let m = NominalModel::PAPER;
        let mut with_load = config(LawKind::Backstepping);
        with_load.load = LoadObserverConfig {
            enabled: true,
            ..LoadObserverConfig::OFF
        };
        let c = Controller::new(with_load);
        assert!(c.load.f_hat().is_nan(), "no estimate before a sample");
        assert_eq!(c.standstill_thrust(), c.interlock().last_output());
        for (v, balance) in [(m.vs_mps, true), (0.999 * m.vs_mps, false), (V, true)] {
            let mut c = Controller::new(config(LawKind::Backstepping));
            for k in 1..5 {
                c.step(&Input {
                    x1: v * f64::from(k) * MS,
                    ..sample(k, v)
                });
            }
            let f_u = c.interlock().last_output();
            let expected = if balance {
                f_u - m.g(v) - m.j2() * v + m.fc_n
            } else {
                f_u
            };
            assert_eq!(c.standstill_thrust(), expected, "at {v} m/s");
        }
    }

    /// During a HOLD the thrust ramps at the stop rate while the shield still
    /// moves, also where the standstill trim alone would be slower (below
    /// about 0.5 mm/s), and stays where the shield came to rest.
    #[test]
    fn the_stop_ramps_while_the_shield_moves_and_settles_when_it_stands() {
        let cfg = config(LawKind::Backstepping);
        let per_cycle = cfg.interlock.stop_rate_n_per_s * MS;
        let mut c = Controller::new(cfg);
        let mut x1 = 0.0;
        let mut k = 1;
        let mut step = |c: &mut Controller, v: f64| {
            x1 += v * MS;
            let out = c.step(&Input { x1, ..sample(k, v) });
            k += 1;
            out
        };
        for _ in 0..20 {
            step(&mut c, V);
        }
        c.hold();
        let target = c.interlock().stop_target();
        let mut f = c.interlock().last_output();
        assert!(f - target > 100.0 * per_cycle, "{f} -> {target}");
        // The thrust a shield that stops is held with: inside the trim band
        // around the estimate.
        let band_hi = target + crate::interlock::STOP_TRIM_BAND_OF_P_MAX * cfg.interlock.p_max_n;
        let slow = 0.2 * V;
        assert!(c.cfg.model.j2() * slow * MS < per_cycle);
        let mut cycles = 0;
        while f > band_hi - 10.0 * per_cycle {
            let out = step(&mut c, slow);
            assert!(
                (f - out.f_u_n - per_cycle).abs() < 1e-6,
                "{} N in one cycle at {slow} m/s",
                f - out.f_u_n
            );
            f = out.f_u_n;
            cycles += 1;
            assert!(cycles < 10_000);
        }
        // At rest: the ramp ends at the thrust it stopped at.
        let held = step(&mut c, 0.0).f_u_n;
        assert!(held > target + 50.0 * per_cycle);
        for _ in 0..10 {
            assert_eq!(step(&mut c, 0.0).f_u_n, held);
        }
    }

    /// The trim of a stopped shield: each accepted sample moves the standstill
    /// target by -J2 x2 dt / (1 s), so a creep decays in 1 s on the model.
    #[test]
    fn the_standstill_trim_decays_the_creep_in_one_second() {
        let cfg = config(LawKind::Backstepping);
        let j2 = cfg.model.j2();
        let mut c = Controller::new(cfg);
        for k in 1..5 {
            c.step(&Input {
                x1: 0.0,
                ..sample(k, 0.0)
            });
        }
        c.hold();
        // At rest at HOLD: the standstill thrust is the thrust in effect.
        let target = c.interlock().stop_target();
        assert_eq!(target, c.interlock().last_output());
        let creep = 2e-6;
        c.step(&Input {
            x1: creep * MS,
            ..sample(5, creep)
        });
        let moved = c.interlock().stop_target() - target;
        let expected = -j2 * creep * MS;
        assert!(
            (moved - expected).abs() < 1e-9 * expected.abs(),
            "moved {moved} N, expected {expected} N"
        );
    }

    /// `friction_state = "truth"` uses the emulator's z when it sends one,
    /// and falls back to the observer when it does not (a real machine).
    #[test]
    fn the_truth_friction_source_uses_a_finite_truth_and_falls_back_to_the_observer() {
        let run = |friction, z_truth: f64| {
            let mut c = Controller::new(ControllerConfig {
                friction,
                ..config(LawKind::Backstepping)
            });
            (1..50)
                .map(|k| {
                    c.step(&Input {
                        z_truth,
                        ..sample(k, V)
                    })
                })
                .collect::<Vec<_>>()
        };
        let observer = run(FrictionSource::Observer, f64::NAN);
        let truth_absent = run(FrictionSource::Truth, f64::NAN);
        let truth = run(FrictionSource::Truth, 3e-6);
        assert_eq!(format!("{truth_absent:?}"), format!("{observer:?}"));
        assert!(
            truth
                .iter()
                .all(|o| o.f_u_n.is_finite() && o.z_used == 3e-6)
        );
        assert!(observer.iter().all(|o| o.z_used != 3e-6));
    }

    /// The tracking errors are reported whatever the law: eta1 = x1 - x1d
    /// always, eta2 and eta3 NaN on a sample the law did not run on.
    #[test]
    fn the_reported_errors_are_the_tracking_errors_or_nan() {
        let mut c = Controller::new(config(LawKind::PiFf));
        for k in 1..10 {
            let inp = Input {
                x1: V * f64::from(k) * MS + 2e-6,
                ..sample(k, V)
            };
            let out = c.step(&inp);
            assert_eq!(out.signals.eta1, inp.x1 - out.x1d, "{k}");
            assert_eq!(out.signals.eta2, V - out.x2d, "{k}");
        }
        let out = c.step(&Input {
            x1: f64::NAN,
            ..sample(10, V)
        });
        assert_eq!(out.rejected, Some(Fault::NonFiniteMeasurement));
        assert!(
            out.signals.eta2.is_nan() && out.signals.eta3.is_nan(),
            "{out:?}"
        );
    }
}
