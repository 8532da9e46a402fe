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
        Self {
            law,
            friction: FrictionSource::Observer,
            model: NominalModel::PAPER,
            gains: BacksteppingGains {
                c3: 10.0,
                anti_windup: true,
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
        let prior = self.prior_forces();
        let rejected = self.validate(inp, prior);
        let x2 = self.accepted_velocity(inp, dt, rejected, prior);
        let z = self.observe(inp, x2, dt, rejected);
        if rejected.is_none() {
            self.trim_standstill(x2, dt);
            if self.interlock.is_safe() && self.interlock.good_sample() {
                self.recover(inp, x2, z);
            }
        }
        let capturing = self.capture_left_s > 0.0 && !self.interlock.is_safe();
        // The governor's speed limit, kept for the output: nothing below
        // changes the load estimate it is computed from (a Newton solve).
        let v_limit = self.plan_reference(inp, x2, rejected, capturing);
        let (x1d, x2d) = self.reference.at(inp.t);
        let cycle = Cycle {
            t: inp.t,
            x1: inp.x1,
            x2,
            z,
            x1d,
            x2d,
            dt,
        };
        let (law_active, demand, signals) = self.law_stage(&cycle, capturing, rejected);
        self.note_suspect();
        let f_u = self.actuate(demand, command_dt);
        let bound = if law_active {
            thrust_bound(
                demand,
                self.cfg.interlock.f_min_n,
                self.cfg.interlock.p_max_n,
            )
        } else {
            None
        };
        if self.cfg.load.enabled && rejected.is_none() {
            self.slip_at_bound(&cycle, bound);
        }
        self.release_slip(law_active, demand);
        let (state, barrier_ratio) = self.reported_state(&signals);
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
            load: self.load_signals(bound.is_some(), v_limit, x2d, capturing),
        }
    }

    /// Validation, before anything is learnt from the sample: the thrust in
    /// effect and the nominal bristle force J1(x2_prior) z_hat that a
    /// derived velocity's a-priori value is computed from [N]; NaN with a
    /// measured velocity, which needs neither.
    fn prior_forces(&self) -> (f64, f64) {
        if self.derived() {
            let x2p = self.velocity.x2_hat();
            (
                self.load.applied(),
                self.cfg.model.j1(x2p) * self.observer.z_hat(),
            )
        } else {
            (f64::NAN, f64::NAN)
        }
    }

    /// Validation: the fault that rejects the sample, if any (the link's
    /// own, the plausibility limits, then the kinematic checks). With a
    /// derived velocity the checks judge x1 against the model's a-priori
    /// velocity (`prior` from [`Self::prior_forces`]): the measurement's x2
    /// is never read. After a lost plant or an inconsistent measurement the
    /// last sample is forgotten, so whatever comes back is judged on its
    /// own, not against the last sample of a plant that went away.
    fn validate(&mut self, inp: &Input, (f_app, f_fric): (f64, f64)) -> Option<Fault> {
        // A NaN or backwards time gives 0 (max ignores NaN): the predictor
        // then expects the last position, which is the conservative guess.
        let prev = self.prev.map(|(x1, x2, t)| (x1, x2, (inp.t - t).max(0.0)));
        let derived = self.derived();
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
            self.prev = None;
            self.velocity.reset();
        }
        rejected
    }

    /// Observation: the velocity the cycle uses [m/s]: the measured one, or
    /// the estimate from the stroke, updated on an accepted sample and
    /// re-anchored (without a jump) on a rejected one.
    fn accepted_velocity(
        &mut self,
        inp: &Input,
        dt: f64,
        rejected: Option<Fault>,
        (f_app, f_fric): (f64, f64),
    ) -> f64 {
        if !self.derived() {
            inp.x2
        } else if rejected.is_none() {
            self.velocity.update(inp.x1, dt, f_app, f_fric)
        } else {
            self.velocity.reanchor();
            self.velocity.x2_hat()
        }
    }

    /// Observation: an accepted sample becomes the last one and advances the
    /// friction and load observers; a rejected one engages its fault and
    /// restarts them (their estimates are kept). Returns the bristle
    /// deflection the law uses [m] (the configured [`FrictionSource`]).
    fn observe(&mut self, inp: &Input, x2: f64, dt: f64, rejected: Option<Fault>) -> f64 {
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
        if self.cfg.load.enabled {
            if rejected.is_none() {
                self.load.update(x2, z_hat, dt);
            } else {
                self.load.restart();
            }
        }
        self.friction_used(inp.z_truth, z_hat)
    }

    /// The bristle deflection the law is given [m]: the observer's, the
    /// plant's own when it is finite (simulation), or none.
    fn friction_used(&self, z_truth: f64, z_hat: f64) -> f64 {
        match self.cfg.friction {
            FrictionSource::Observer => z_hat,
            FrictionSource::Truth if z_truth.is_finite() => z_truth,
            FrictionSource::Truth => z_hat,
            FrictionSource::Zero => 0.0,
        }
    }

    /// An operator hold, on an accepted sample at velocity x2 [m/s]: the
    /// shield that came to rest during the ramp keeps the thrust it stopped
    /// at. A stopped shield still creeps while its bristles settle and when
    /// the load estimate is off: the trim turns the measured velocity into a
    /// thrust correction, J2 x2 dt / tau with tau = 1 s, a first-order decay
    /// of the creep on the nominal model; slow against the thrust loop and
    /// the valves, fast against the bristles' settling (sigma2 / sigma0,
    /// about 8 s with the paper's friction). (Written without the division
    /// by 1 s.) Outside a hold the interlock ignores both.
    fn trim_standstill(&mut self, x2: f64, dt: f64) {
        if x2 <= STOP_SETTLED_OF_VS * self.cfg.model.vs_mps {
            self.interlock.settle_stop();
        }
        self.interlock.trim_stop(-self.cfg.model.j2() * x2 * dt);
    }

    /// The reference, with the load observer on an accepted sample (else
    /// untouched, and None): during the start capture it follows the
    /// machine (a bumpless start from the measured state: the thrust is held
    /// while the observer learns the load, and the reference starts from
    /// where the machine is at release); after it the governor holds it
    /// below the speed the ground allows, returned [m/s]. While the machine
    /// slips at P_max that speed is what the machine does at full thrust,
    /// not what the nominal model says it could.
    fn plan_reference(
        &mut self,
        inp: &Input,
        x2: f64,
        rejected: Option<Fault>,
        capturing: bool,
    ) -> Option<f64> {
        if !self.cfg.load.enabled || rejected.is_some() {
            return None;
        }
        if capturing {
            self.reference.start_at(inp.t, inp.x1, x2);
            return None;
        }
        let mut v = self.load.velocity_achievable();
        if self.slipping {
            v = v.min(x2 + SLIP_SPEED_MARGIN_OF_KB2 * self.cfg.gains.kb2);
        }
        self.reference
            .govern(inp.t, v, self.cfg.load.governor_tau_s);
        Some(v)
    }

    /// The law's part of the cycle: (law active, demand [N], signals).
    /// During the capture the demand is the held thrust and the capture
    /// counts down; outside the safe state the law steps and a recovery's
    /// blend is added; otherwise the held thrust. A suspended backstepping
    /// law still shows its barrier margin eta2 on a valid sample (a rejected
    /// or stale one would show a margin that is not the machine's).
    fn law_stage(
        &mut self,
        c: &Cycle,
        capturing: bool,
        rejected: Option<Fault>,
    ) -> (bool, f64, BacksteppingSignals) {
        let held = self.interlock.last_output();
        if capturing {
            self.count_down_capture(c.dt, held);
        } else if !self.interlock.is_safe() {
            let (demand, signals) = self.step_law(c);
            return (true, self.blend(demand, c.dt), signals);
        }
        let mut signals = suspended_signals(c);
        if rejected.is_none()
            && let Law::Backstepping(b) = &self.law
        {
            signals.eta2 = b.eta2(c.x1, c.x2, c.x1d, c.x2d);
        }
        (false, held, signals)
    }

    /// The start capture's clock, by the sample interval dt [s]: at its end
    /// the law starts bumplessly from the thrust held, `held` [N].
    fn count_down_capture(&mut self, dt: f64, held: f64) {
        self.capture_left_s -= dt;
        if self.capture_left_s <= 0.0 {
            match &mut self.law {
                Law::Backstepping(b) => b.reset_bumpless(held),
                Law::PiFf(p) => p.reset_bumpless(held),
            }
        }
    }

    /// The law's step on the cycle's data, with the load feed when
    /// configured: (demand [N], signals). The barrier check: a backstepping
    /// step that breaches the barrier or goes non-finite ([`law_fault`]) is
    /// rolled back and its fault engaged; a non-finite PI+FF demand engages
    /// its fault. The PI law reports u = F_u - P_max / 2 and e2 as eta2.
    fn step_law(&mut self, c: &Cycle) -> (f64, BacksteppingSignals) {
        let feed = self.cfg.load.enabled && self.cfg.load.feed_law;
        match &mut self.law {
            Law::Backstepping(b) => {
                if feed {
                    b.set_load_feed(Some(self.load.f_hat()));
                }
                let before = *b.state();
                let signals = b.step(c.x1, c.x2, c.z, c.x1d, c.x2d, c.dt);
                if let Some(fault) = law_fault(&signals, b.gains().kb2, b.state().is_finite()) {
                    b.set_state(before);
                    self.interlock.engage(fault);
                }
                (signals.f_u, signals)
            }
            Law::PiFf(p) => {
                if feed {
                    p.set_load_feed(Some(self.load.w_hat()), c.x2d);
                }
                let f = p.step(c.x1, c.x1d, c.x2d, c.dt);
                if !f.is_finite() {
                    self.interlock.engage(Fault::NonFiniteLawOutput);
                }
                let signals = BacksteppingSignals {
                    eta2: c.x2 - c.x2d,
                    f_u: f,
                    u: f - 0.5 * self.cfg.model.p_max_n,
                    ..suspended_signals(c)
                };
                (f, signals)
            }
        }
    }

    /// The recovery blend: the law's demand [N] plus what is left of the
    /// difference at the hand-back, falling linearly to 0 over
    /// `recovery_blend_s`; its clock runs by dt [s] and stops at 0.
    fn blend(&mut self, demand: f64, dt: f64) -> f64 {
        if self.blend_left_s > 0.0 {
            let w = (self.blend_left_s / self.cfg.recovery_blend_s).clamp(0.0, 1.0);
            self.blend_left_s -= dt;
            demand + self.blend_offset * w
        } else {
            demand
        }
    }

    /// A fault of [`LAW_STATE_SUSPECT`] is active: the law's estimates are
    /// not trusted at the next recovery (which clears the mark).
    fn note_suspect(&mut self) {
        if !self
            .interlock
            .faults()
            .intersection(LAW_STATE_SUSPECT)
            .is_empty()
        {
            self.law_suspect = true;
        }
    }

    /// The output stage: the interlock turns the demand into the thrust
    /// sent [N] (its rates by the command interval `command_dt` [s]), and
    /// the load observer and the velocity estimate, which need the thrust
    /// in effect, are told it.
    fn actuate(&mut self, demand: f64, command_dt: f64) -> f64 {
        let f_u = self.interlock.output(demand, command_dt);
        if self.cfg.load.enabled || self.derived() {
            self.load.record_sent(f_u);
        }
        f_u
    }

    /// The law's demand is at a thrust bound (`bound`) and the machine lags
    /// behind the reference: the reference slips to the machine (no catching
    /// up of a lost distance later). Behind at P_max the governor's speed
    /// cap holds from the next cycle on; at f_min the machine runs ahead
    /// (no cap).
    fn slip_at_bound(&mut self, c: &Cycle, bound: Option<ThrustBound>) {
        let lagging = match bound {
            Some(ThrustBound::PMax) => c.x1 < c.x1d,
            Some(ThrustBound::FMin) => c.x1 > c.x1d,
            None => false,
        };
        if lagging {
            self.reference.slip_to(c.t, c.x1);
            self.slipping |= bound == Some(ThrustBound::PMax);
        }
    }

    /// The speed cap ends below the governor's planning thrust (or with no
    /// law): the model's limit is what the ground allows again.
    fn release_slip(&mut self, law_active: bool, demand: f64) {
        if self.slipping
            && (!law_active || demand < self.cfg.load.thrust_margin * self.cfg.interlock.p_max_n)
        {
            self.slipping = false;
        }
    }

    /// The load observer's report: the estimate, the governor's speed limit
    /// (`v_limit` when it ran this cycle), and thrust-limited: at a bound
    /// now (`at_bound`), or the ground does not allow the setpoint even at
    /// full thrust (the governor's planning margin aside). Without the
    /// observer only the bound is known.
    fn load_signals(
        &self,
        at_bound: bool,
        v_limit: Option<f64>,
        x2d: f64,
        capturing: bool,
    ) -> LoadSignals {
        if !self.cfg.load.enabled {
            return LoadSignals {
                thrust_limited: at_bound,
                ..LoadSignals::UNKNOWN
            };
        }
        LoadSignals {
            f_hat_n: self.load.f_hat(),
            v_limit_mps: v_limit.unwrap_or_else(|| self.load.velocity_achievable()),
            thrust_limited: at_bound
                || self.reference.is_governed()
                || self.thrust_needed_for_setpoint(x2d) > self.cfg.interlock.p_max_n,
            capturing,
        }
    }

    /// The law's state and barrier ratio |eta2| / kb2 as reported; the PI
    /// law has only its u (and no barrier: NaN).
    fn reported_state(&self, signals: &BacksteppingSignals) -> (BacksteppingState, f64) {
        match &self.law {
            Law::Backstepping(b) => (*b.state(), signals.eta2.abs() / b.gains().kb2),
            Law::PiFf(_) => (
                BacksteppingState {
                    u: signals.u,
                    ..BacksteppingState::default()
                },
                f64::NAN,
            ),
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

/// A cycle's accepted state as the law sees it.
#[derive(Debug, Clone, Copy)]
struct Cycle {
    /// Time of validity of the sample [s].
    t: f64,
    /// Displacement [m].
    x1: f64,
    /// Velocity used (measured or derived) [m/s].
    x2: f64,
    /// Bristle deflection used [m].
    z: f64,
    /// Reference displacement [m].
    x1d: f64,
    /// Reference velocity [m/s].
    x2d: f64,
    /// Sample interval [s], never negative.
    dt: f64,
}

/// Which thrust bound a demand is at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ThrustBound {
    /// P_max, to 1e-9 relative.
    PMax,
    /// f_min, to 1e-9 relative.
    FMin,
}

/// The bound the demand [N] is at, if any (within 1e-9 relative of P_max
/// or f_min: the clamp's bound to round-off).
fn thrust_bound(demand: f64, f_min: f64, p_max: f64) -> Option<ThrustBound> {
    if demand >= p_max * (1.0 - 1e-9) {
        Some(ThrustBound::PMax)
    } else if demand <= f_min * (1.0 + 1e-9) {
        Some(ThrustBound::FMin)
    } else {
        None
    }
}

/// The barrier check of a backstepping step: its signals left the barrier
/// (d2 = kb2^2 - eta2^2 <= 0, or |eta2| >= kb2: the law's terms are no
/// longer defined), or its output or state (`state_finite`) is not finite.
fn law_fault(signals: &BacksteppingSignals, kb2: f64, state_finite: bool) -> Option<Fault> {
    if signals.d2 <= 0.0 || signals.eta2.abs() >= kb2 {
        Some(Fault::BarrierEscape)
    } else if !signals.f_u.is_finite() || !state_finite {
        Some(Fault::NonFiniteLawOutput)
    } else {
        None
    }
}

/// The signals of a cycle the law does not run on: eta1 against the
/// reference, nothing else known (eta2, eta3 NaN).
fn suspended_signals(c: &Cycle) -> BacksteppingSignals {
    BacksteppingSignals {
        eta1: c.x1 - c.x1d,
        eta2: f64::NAN,
        eta3: f64::NAN,
        ..BacksteppingSignals::default()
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

    // The parts of `step_commanded`, each on its own.

    fn with_observer(law: LawKind) -> ControllerConfig {
        ControllerConfig {
            load: LoadObserverConfig {
                enabled: true,
                capture_s: 0.02,
                ..LoadObserverConfig::OFF
            },
            ..config(law)
        }
    }

    /// Equal to the bit, NaN included (`Debug` prints each f64 as the
    /// shortest text that reads back to the same bits, every NaN as NaN).
    fn same<T: core::fmt::Debug>(a: &T, b: &T) -> bool {
        format!("{a:?}") == format!("{b:?}")
    }

    fn cycle_at(t: f64, x1: f64, x1d: f64) -> Cycle {
        Cycle {
            t,
            x1,
            x2: V,
            z: 0.0,
            x1d,
            x2d: V,
            dt: MS,
        }
    }

    #[test]
    fn a_demand_is_at_a_bound_within_1e_9_relative_and_not_beyond() {
        let (f_min, p_max) = (1e5, 1.28e7);
        let at_p = p_max * (1.0 - 1e-9);
        let at_f = f_min * (1.0 + 1e-9);
        assert_eq!(thrust_bound(p_max, f_min, p_max), Some(ThrustBound::PMax));
        assert_eq!(thrust_bound(at_p, f_min, p_max), Some(ThrustBound::PMax));
        assert_eq!(thrust_bound(at_p.next_down(), f_min, p_max), None);
        assert_eq!(thrust_bound(f_min, f_min, p_max), Some(ThrustBound::FMin));
        assert_eq!(thrust_bound(at_f, f_min, p_max), Some(ThrustBound::FMin));
        assert_eq!(thrust_bound(at_f.next_up(), f_min, p_max), None);
        // The tolerance is 1e-4 N at f_min, not 1 N.
        assert_eq!(thrust_bound(f_min + 0.5, f_min, p_max), None);
        assert_eq!(thrust_bound(p_max - 0.5, f_min, p_max), None);
        assert_eq!(thrust_bound(0.5 * p_max, f_min, p_max), None);
        assert_eq!(thrust_bound(f64::NAN, f_min, p_max), None);
    }

    #[test]
    fn the_barrier_check_names_a_breach_before_a_non_finite_value() {
        let kb2 = 2e-3;
        let inside = BacksteppingSignals {
            eta2: 1e-3,
            d2: kb2 * kb2 - 1e-6,
            f_u: 1e7,
            ..BacksteppingSignals::default()
        };
        assert_eq!(law_fault(&inside, kb2, true), None);
        // Either condition alone is a breach, on its bound.
        for s in [
            BacksteppingSignals { d2: 0.0, ..inside },
            BacksteppingSignals {
                d2: -1e-9,
                ..inside
            },
            BacksteppingSignals {
                eta2: kb2,
                ..inside
            },
            BacksteppingSignals {
                eta2: -kb2,
                ..inside
            },
            BacksteppingSignals {
                eta2: kb2,
                d2: 0.0,
                f_u: f64::NAN,
                ..inside
            },
        ] {
            assert_eq!(
                law_fault(&s, kb2, true),
                Some(Fault::BarrierEscape),
                "{s:?}"
            );
        }
        let just_inside = BacksteppingSignals {
            eta2: -kb2.next_down(),
            d2: f64::MIN_POSITIVE,
            ..inside
        };
        assert_eq!(law_fault(&just_inside, kb2, true), None);
        for f_u in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let s = BacksteppingSignals { f_u, ..inside };
            assert_eq!(law_fault(&s, kb2, true), Some(Fault::NonFiniteLawOutput));
        }
        assert_eq!(
            law_fault(&inside, kb2, false),
            Some(Fault::NonFiniteLawOutput)
        );
    }

    #[test]
    fn validation_rejects_on_the_link_first_and_forgets_a_plant_that_went_away() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        for k in 1..4 {
            c.step(&sample(k, V));
        }
        let prev = c.prev;
        assert!(prev.is_some());
        let prior = c.prior_forces();
        assert!(prior.0.is_nan() && prior.1.is_nan(), "measured: no prior");
        // A stale link keeps the last sample; its fault wins over the data's.
        let stale = Input {
            x1: f64::NAN,
            link_fault: Some(Fault::StaleMeasurement),
            ..sample(4, V)
        };
        assert_eq!(c.validate(&stale, prior), Some(Fault::StaleMeasurement));
        assert_eq!(c.prev, prev);
        let nan = Input {
            x1: f64::NAN,
            ..sample(4, V)
        };
        assert_eq!(c.validate(&nan, prior), Some(Fault::NonFiniteMeasurement));
        assert_eq!(c.prev, prev);
        // 10 mm ahead of the last sample in 1 ms: a jump.
        let jump = Input {
            x1: 0.01,
            ..sample(4, V)
        };
        assert_eq!(c.validate(&jump, prior), Some(Fault::MeasurementJump));
        assert_eq!(c.validate(&sample(4, V), prior), None);
        let lost = Input {
            link_fault: Some(Fault::PlantLost),
            ..sample(4, V)
        };
        assert_eq!(c.validate(&lost, prior), Some(Fault::PlantLost));
        assert_eq!(c.prev, None);
        // Judged on its own now: the jump is no longer one.
        assert_eq!(c.validate(&jump, prior), None);
    }

    #[test]
    fn observation_learns_from_an_accepted_sample_and_engages_a_rejected_ones_fault() {
        let mut c = Controller::new(with_observer(LawKind::Backstepping));
        let inp = sample(1, V);
        assert_eq!(
            c.accepted_velocity(&inp, MS, Some(Fault::PlantLost), (0.0, 0.0)),
            V
        );
        let mut friction = c.observer;
        let mut load = c.load;
        let z = c.observe(&inp, V, MS, None);
        assert_eq!(z, friction.update(&c.cfg.model, V, MS));
        assert_eq!(c.observer, friction);
        load.update(V, z, MS);
        assert_eq!(c.load, load);
        assert_eq!(c.prev, Some((inp.x1, V, inp.t)));
        assert!(!c.interlock.is_safe());

        let z_kept = c.observer.z_hat();
        let z = c.observe(
            &sample(2, 2.0 * V),
            2.0 * V,
            MS,
            Some(Fault::StaleMeasurement),
        );
        assert_eq!(z, z_kept);
        assert_eq!(
            c.prev,
            Some((inp.x1, V, inp.t)),
            "a rejected sample is not the last"
        );
        assert!(c.faults().contains(Fault::StaleMeasurement));
        load.restart();
        assert_eq!(c.load, load);
    }

    #[test]
    fn a_derived_velocity_is_updated_on_an_accepted_sample_and_reanchored_on_a_rejected_one() {
        let cfg = ControllerConfig {
            velocity: VelocitySource::Derived,
            ..config(LawKind::Backstepping)
        };
        let mut c = Controller::new(cfg);
        let prior = c.prior_forces();
        assert_eq!(prior.0, c.load.applied());
        assert_eq!(
            prior.1,
            c.cfg.model.j1(c.velocity.x2_hat()) * c.observer.z_hat()
        );
        let mut twin = c.velocity;
        for k in 1..5 {
            let inp = sample(k, f64::NAN);
            let x2 = c.accepted_velocity(&inp, MS, None, (7.77e6, 0.0));
            assert_eq!(x2, twin.update(inp.x1, MS, 7.77e6, 0.0));
        }
        let held = c.velocity.x2_hat();
        let x2 = c.accepted_velocity(
            &sample(5, f64::NAN),
            MS,
            Some(Fault::StaleMeasurement),
            (7.77e6, 0.0),
        );
        assert_eq!(x2, held);
        twin.reanchor();
        assert_eq!(c.velocity, twin);
    }

    #[test]
    fn the_friction_used_is_the_configured_source() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        assert_eq!(c.friction_used(1e-6, 2e-6), 2e-6);
        c.cfg.friction = FrictionSource::Truth;
        assert_eq!(c.friction_used(1e-6, 2e-6), 1e-6);
        assert_eq!(c.friction_used(f64::NAN, 2e-6), 2e-6);
        assert_eq!(c.friction_used(f64::INFINITY, 2e-6), 2e-6);
        c.cfg.friction = FrictionSource::Zero;
        assert_eq!(c.friction_used(1e-6, 2e-6), 0.0);
    }

    #[test]
    fn the_standstill_trim_settles_at_the_stopped_speed_and_trims_by_j2_x2_dt() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        c.step(&sample(1, V));
        let before = c.interlock;
        c.trim_standstill(0.0, MS);
        assert_eq!(c.interlock, before, "outside a hold nothing changes");
        c.hold();
        let settled = STOP_SETTLED_OF_VS * c.cfg.model.vs_mps;
        let trim = |x2: f64, settle: bool| {
            let mut twin = c.interlock;
            if settle {
                assert!(twin.settle_stop());
            }
            twin.trim_stop(-c.cfg.model.j2() * x2 * MS);
            twin
        };
        for (x2, settle) in [(settled, true), (settled.next_up(), false), (-V, true)] {
            let mut d = c;
            d.trim_standstill(x2, MS);
            assert_eq!(d.interlock, trim(x2, settle), "x2 {x2}");
        }
    }

    #[test]
    fn the_reference_follows_the_capture_then_the_governor_on_accepted_samples_only() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        let r = c.reference;
        let inp = Input {
            x1: 0.2,
            ..sample(10, V)
        };
        assert_eq!(c.plan_reference(&inp, V, None, true), None, "no observer");
        assert_eq!(c.reference, r);

        let mut c = Controller::new(with_observer(LawKind::Backstepping));
        let r = c.reference;
        for capturing in [true, false] {
            let rejected = Some(Fault::StaleMeasurement);
            assert_eq!(c.plan_reference(&inp, V, rejected, capturing), None);
            assert_eq!(c.reference, r);
        }
        assert_eq!(c.plan_reference(&inp, 0.5 * V, None, true), None);
        let mut started = r;
        started.start_at(inp.t, inp.x1, 0.5 * V);
        assert_eq!(c.reference, started);

        let v = c.load.velocity_achievable();
        let mut governed = c.reference;
        governed.govern(inp.t, v, c.cfg.load.governor_tau_s);
        assert_eq!(c.plan_reference(&inp, V, None, false), Some(v));
        assert_eq!(c.reference, governed);

        c.slipping = true;
        let capped = V + SLIP_SPEED_MARGIN_OF_KB2 * c.cfg.gains.kb2;
        assert!(capped < v);
        assert_eq!(c.plan_reference(&inp, V, None, false), Some(capped));
    }

    #[test]
    fn the_capture_restarts_the_law_from_the_held_thrust_on_its_last_cycle_only() {
        for law in [LawKind::Backstepping, LawKind::PiFf] {
            let mut c = Controller::new(with_observer(law));
            c.capture_left_s = 1.5 * MS;
            let untouched = c.law;
            c.count_down_capture(MS, 9e6);
            assert_eq!(c.law, untouched, "{law:?}");
            assert!((c.capture_left_s - 0.5 * MS).abs() < 1e-15);
            c.count_down_capture(MS, 9e6);
            let mut reset = untouched;
            match &mut reset {
                Law::Backstepping(b) => b.reset_bumpless(9e6),
                Law::PiFf(p) => p.reset_bumpless(9e6),
            }
            assert_ne!(reset, untouched);
            assert_eq!(c.law, reset, "{law:?}");
            assert!(c.capture_left_s <= 0.0);
        }
    }

    #[test]
    fn a_law_step_that_breaches_is_rolled_back_and_engages_its_fault() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        let law = c.law;
        // 10 mm/s too fast: |eta2| >= kb2.
        let cy = Cycle {
            x2: 10.0 * V,
            ..cycle_at(MS, V * MS, V * MS)
        };
        let (demand, signals) = c.step_law(&cy);
        assert!(signals.eta2.abs() >= c.cfg.gains.kb2);
        assert_eq!(demand, signals.f_u);
        assert_eq!(c.law, law, "rolled back");
        assert_eq!(c.interlock.primary(), Some(Fault::BarrierEscape));

        let mut c = Controller::new(config(LawKind::Backstepping));
        let mut twin = law;
        let cy = cycle_at(MS, V * MS, V * MS);
        let (demand, signals) = c.step_law(&cy);
        let Law::Backstepping(b) = &mut twin else {
            unreachable!()
        };
        assert_eq!(signals, b.step(cy.x1, cy.x2, cy.z, cy.x1d, cy.x2d, cy.dt));
        assert_eq!(demand, signals.f_u);
        assert_eq!(c.law, twin);
        assert!(c.faults().is_empty());
    }

    #[test]
    fn the_pi_law_reports_its_u_and_e2_and_a_non_finite_demand_is_a_fault() {
        let mut c = Controller::new(config(LawKind::PiFf));
        let cy = Cycle {
            x2: 0.5 * V,
            ..cycle_at(MS, V * MS - 1e-6, V * MS)
        };
        let (f, s) = c.step_law(&cy);
        assert!(f.is_finite());
        assert_eq!(s.f_u, f);
        assert_eq!(s.u, f - 0.5 * c.cfg.model.p_max_n);
        assert_eq!(s.eta2, 0.5 * V - V);
        assert_eq!(s.eta1, -1e-6);
        assert!(s.eta3.is_nan());
        assert!(c.faults().is_empty());
        let cy = Cycle { x1: f64::NAN, ..cy };
        let (f, _) = c.step_law(&cy);
        assert!(!f.is_finite());
        assert_eq!(c.interlock.primary(), Some(Fault::NonFiniteLawOutput));
    }

    #[test]
    fn a_suspended_law_shows_its_margin_on_a_valid_sample_and_holds_the_thrust() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        c.engage(Fault::StaleMeasurement);
        let held = c.interlock.last_output();
        let cy = Cycle {
            x2: 1.5 * V,
            ..cycle_at(MS, V * MS + 1e-6, V * MS)
        };
        let (active, demand, s) = c.law_stage(&cy, false, None);
        assert!(!active);
        assert_eq!(demand, held);
        let Law::Backstepping(b) = &c.law else {
            unreachable!()
        };
        assert_eq!(s.eta2, b.eta2(cy.x1, cy.x2, cy.x1d, cy.x2d));
        assert_eq!(s.eta1, 1e-6);
        let (_, _, s) = c.law_stage(&cy, false, Some(Fault::StaleMeasurement));
        assert!(s.eta2.is_nan() && s.eta3.is_nan());
        // During the capture the clock runs and the thrust is held.
        let mut c = Controller::new(with_observer(LawKind::Backstepping));
        let (active, demand, _) = c.law_stage(&cy, true, None);
        assert!(!active);
        assert_eq!(demand, held);
        assert_eq!(c.capture_left_s, 0.02 - MS);
        // Outside both the law runs.
        let (active, demand, s) = c.law_stage(&cy, false, None);
        assert!(active);
        assert_eq!(demand, s.f_u);
    }

    #[test]
    fn the_blend_adds_the_offset_falling_linearly_and_its_clock_stops_at_zero() {
        let mut c = Controller::new(config(LawKind::Backstepping));
        assert_eq!(c.blend(5e6, MS), 5e6);
        assert_eq!(c.blend_left_s, 0.0);
        c.blend_offset = 1e5;
        c.blend_left_s = 0.5;
        assert_eq!(c.blend(5e6, 0.1), 5e6 + 1e5);
        assert_eq!(c.blend_left_s, 0.4);
        assert_eq!(c.blend(5e6, 0.1), 5e6 + 1e5 * (0.4 / 0.5));
        c.blend_left_s = 0.0;
        assert_eq!(c.blend(5e6, 0.1), 5e6);
        assert_eq!(c.blend_left_s, 0.0, "the clock stops at 0");
        // A weight above 1 is 1.
        c.blend_left_s = 1.0;
        assert_eq!(c.blend(5e6, 0.1), 5e6 + 1e5);
    }

    #[test]
    fn only_a_fault_of_the_suspect_set_marks_the_law_suspect() {
        for (fault, suspect) in [
            (Fault::StaleMeasurement, false),
            (Fault::OperatorHold, false),
            (Fault::BarrierEscape, true),
            (Fault::NonFiniteLawOutput, true),
            (Fault::InconsistentMeasurement, true),
        ] {
            let mut c = Controller::new(config(LawKind::Backstepping));
            c.note_suspect();
            assert!(!c.law_suspect);
            c.engage(fault);
            c.note_suspect();
            assert_eq!(c.law_suspect, suspect, "{fault:?}");
        }
    }

    #[test]
    fn the_output_stage_is_the_interlocks_and_tells_the_load_observer_when_it_needs_it() {
        for (cfg, told) in [
            (config(LawKind::Backstepping), false),
            (with_observer(LawKind::Backstepping), true),
            (
                ControllerConfig {
                    velocity: VelocitySource::Derived,
                    ..config(LawKind::Backstepping)
                },
                true,
            ),
        ] {
            let mut c = Controller::new(cfg);
            let mut interlock = c.interlock;
            let mut load = c.load;
            let f = c.actuate(2e7, 2.0 * MS);
            assert_eq!(f, interlock.output(2e7, 2.0 * MS));
            assert_eq!(f, c.cfg.interlock.p_max_n);
            assert_eq!(c.interlock, interlock);
            if told {
                load.record_sent(f);
            }
            assert!(same(&c.load, &load), "told: {told}");
        }
    }

    #[test]
    fn the_reference_slips_only_to_a_machine_that_lags_at_a_bound() {
        let mut c = Controller::new(with_observer(LawKind::Backstepping));
        let t = 0.5;
        let (x1d, _) = c.reference.at(t);
        let r = c.reference;
        let slipped = |x1: f64| {
            let mut s = r;
            s.slip_to(t, x1);
            s
        };
        for (bound, x1, slips, caps) in [
            (Some(ThrustBound::PMax), x1d - 1e-4, true, true),
            (Some(ThrustBound::PMax), x1d, false, false),
            (Some(ThrustBound::PMax), x1d + 1e-4, false, false),
            (Some(ThrustBound::FMin), x1d + 1e-4, true, false),
            (Some(ThrustBound::FMin), x1d, false, false),
            (Some(ThrustBound::FMin), x1d - 1e-4, false, false),
            (None, x1d - 1e-4, false, false),
        ] {
            let mut d = c;
            d.slip_at_bound(&cycle_at(t, x1, x1d), bound);
            let want = if slips { slipped(x1) } else { r };
            assert_eq!(d.reference, want, "{bound:?} at {}", x1 - x1d);
            assert_eq!(d.slipping, caps, "{bound:?} at {}", x1 - x1d);
        }
        // A cap once set is kept at f_min (released by `release_slip`).
        c.slipping = true;
        c.slip_at_bound(&cycle_at(t, x1d + 1e-4, x1d), Some(ThrustBound::FMin));
        assert!(c.slipping);
    }

    #[test]
    fn the_speed_cap_ends_below_the_planning_thrust_or_without_the_law() {
        let mut c = Controller::new(with_observer(LawKind::Backstepping));
        let planning = c.cfg.load.thrust_margin * c.cfg.interlock.p_max_n;
        for (law_active, demand, kept) in [
            (true, planning, true),
            (true, c.cfg.interlock.p_max_n, true),
            (true, planning.next_down(), false),
            (false, planning, false),
        ] {
            c.slipping = true;
            c.release_slip(law_active, demand);
            assert_eq!(c.slipping, kept, "{law_active} {demand}");
        }
        c.slipping = false;
        c.release_slip(true, planning);
        assert!(!c.slipping);
    }

    #[test]
    fn the_load_report_names_the_bound_the_governor_and_the_unknown() {
        let c = Controller::new(config(LawKind::Backstepping));
        for at_bound in [false, true] {
            let s = c.load_signals(at_bound, Some(1e-3), V, true);
            let want = LoadSignals {
                thrust_limited: at_bound,
                ..LoadSignals::UNKNOWN
            };
            assert!(same(&s, &want), "{s:?}");
        }
        let mut c = Controller::new(with_observer(LawKind::Backstepping));
        for k in 1..30 {
            c.step(&sample(k, V));
        }
        assert!(c.load.f_hat().is_finite());
        let s = c.load_signals(false, None, V, true);
        assert_eq!(s.f_hat_n, c.load.f_hat());
        assert_eq!(s.v_limit_mps, c.load.velocity_achievable());
        assert!(s.capturing);
        assert_eq!(
            s.thrust_limited,
            c.thrust_needed_for_setpoint(V) > c.cfg.interlock.p_max_n
        );
        let s = c.load_signals(true, Some(3e-4), V, false);
        assert_eq!(s.v_limit_mps, 3e-4);
        assert!(s.thrust_limited && !s.capturing);
    }

    #[test]
    fn the_reported_state_is_the_laws_and_the_pi_law_has_no_barrier() {
        let s = BacksteppingSignals {
            eta2: -1e-3,
            u: 3e6,
            ..BacksteppingSignals::default()
        };
        let c = Controller::new(config(LawKind::Backstepping));
        let (state, ratio) = c.reported_state(&s);
        let Law::Backstepping(b) = &c.law else {
            unreachable!()
        };
        assert_eq!(state, *b.state());
        assert_eq!(ratio, 1e-3 / c.cfg.gains.kb2);
        let c = Controller::new(config(LawKind::PiFf));
        let (state, ratio) = c.reported_state(&s);
        assert_eq!(
            state,
            BacksteppingState {
                u: 3e6,
                ..BacksteppingState::default()
            }
        );
        assert!(ratio.is_nan());
    }
}
