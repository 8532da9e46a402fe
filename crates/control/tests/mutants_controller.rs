//! The controller program in closed loop with a plant of its own: the load
//! observer's path (start capture, speed governor, load feed, thrust-limited
//! flag), the recovery blend and the derived velocity, judged against
//! SPEC's physics (steady thrust F + g(v) + sigma2 v, the speed the ground
//! allows at the planning thrust), never against values this code printed.
//!
//! The plant is written here, independently of `shield-plant`: LuGre
//! friction (SPEC §1) on the mass M(t), integrated at 20 us with the viscous
//! term implicit (backward Euler, stable at any step) and z exponential for
//! the step's velocity. One sample of transport delay: the thrust sent at a
//! cycle acts over the period after the next sample.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

mod common;

use shield_control::backstepping::{EstimatePrior, FilterStep};
use shield_control::interlock::{InterlockConfig, SafeAction};
use shield_control::{
    BacksteppingGains, Controller, ControllerConfig, Fault, Input, LawKind, LoadObserverConfig,
    Output, ReferenceConfig, VelocitySource,
};

const FC: f64 = 6.99e5;
const FS: f64 = 7.77e6;
const SIGMA0: f64 = 5e8;
const SIGMA1: f64 = 200.0;
const SIGMA2: f64 = 4.1e9;
const VS: f64 = 3e-4;
const P_MAX: f64 = 1.28e7;
const F_MIN: f64 = 1e5;
const F_U0: f64 = 7.77e6;
const MS: f64 = 1e-3;
const V: f64 = 1e-3;

fn g(v: f64) -> f64 {
    FC + (FS - FC) * (-(v / VS) * (v / VS)).exp()
}

/// Steady thrust at speed v > 0 against the load F (SPEC §7).
fn f_need(f: f64, v: f64) -> f64 {
    f + g(v) + SIGMA2 * v
}

/// Largest speed at which the steady thrust is `limit` (bisection on the
/// increasing branch above 1.5 vs, where g is already within 1e-3 of Fc).
fn v_allowed(f: f64, limit: f64) -> f64 {
    let (mut lo, mut hi) = (1.5 * VS, 1e-2);
    assert!(f_need(f, lo) < limit, "the ground allows no advance");
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if f_need(f, mid) < limit {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The shield: LuGre friction on M(t), load `f` [N].
struct Plant {
    t: f64,
    x1: f64,
    x2: f64,
    z: f64,
    f: f64,
}

impl Plant {
    fn new(f: f64) -> Self {
        Self {
            t: 0.0,
            x1: 0.0,
            x2: 0.0,
            z: 0.0,
            f,
        }
    }

    /// Advance by `dt` with the thrust `f_u` held.
    fn advance(&mut self, f_u: f64, dt: f64) {
        const N: usize = 50;
        let h = dt / N as f64;
        for _ in 0..N {
            let m = 4e5 + 5e4 * (1.0 - (self.t + 0.5 * h).cos());
            let gv = g(self.x2);
            // M x2' = F_u - F - sigma0 z - sigma1 (x2 - sigma0 |x2| z / g) - sigma2 x2,
            // the (sigma1 + sigma2) x2 term implicit.
            let explicit =
                f_u - self.f - SIGMA0 * self.z + SIGMA1 * SIGMA0 * self.x2.abs() * self.z / gv;
            let x2 = (self.x2 + h / m * explicit) / (1.0 + h * (SIGMA1 + SIGMA2) / m);
            // z' = x2 - sigma0 |x2| z / g: exponential towards g sgn(x2) / sigma0.
            let gv = g(x2);
            let rate = SIGMA0 * x2.abs() / gv;
            if rate > 0.0 {
                let z_ss = x2 / rate;
                self.z = z_ss + (self.z - z_ss) * (-rate * h).exp();
            }
            self.x1 += 0.5 * (self.x2 + x2) * h;
            self.x2 = x2;
            self.t += h;
        }
    }
}

/// The shipped 1 kHz profile (config/default.toml) as a controller
/// configuration.
fn shipped(law: LawKind) -> ControllerConfig {
    let c = ControllerConfig::example(law);
    ControllerConfig {
        gains: BacksteppingGains {
            c1: 15.0,
            c2: 4.1e9,
            c3: 100.0,
            anti_windup: true,
            filter_step: FilterStep::Exact,
            theta2_max: 1.0,
            estimate_prior: EstimatePrior::Nominal,
            ..BacksteppingGains::PAPER
        },
        reference: ReferenceConfig {
            velocity_mps: V,
            soft_start_tau_s: 1.0,
            retarget_tau_s: 1.0,
        },
        interlock: InterlockConfig {
            f_min_n: F_MIN,
            p_max_n: P_MAX,
            action: SafeAction::Hold { rate_n_per_s: 1e6 },
            stop_rate_n_per_s: 2e6,
            recovery_samples: 50,
            latch_law_faults: true,
        },
        load: common::SHIPPED_LOAD_OBSERVER,
        ..c
    }
}

/// A closed loop: controller, plant, one sample of delay.
struct Loop {
    c: Controller,
    p: Plant,
    k: u32,
    /// Thrust sent last cycle: acts over the coming period.
    in_flight: f64,
    /// Thrust acting now.
    acting: f64,
    /// A link fault to report instead of the sample, for so many cycles.
    link_fault: Option<(Fault, u32)>,
    /// Measured velocity replaced by NaN (a machine without a velocity sensor).
    no_x2: bool,
    /// The command interval is the sample interval times this (1: `step`).
    command_dt_scale: f64,
}

impl Loop {
    fn new(cfg: ControllerConfig, f_load: f64) -> Self {
        Self {
            c: Controller::new(cfg),
            p: Plant::new(f_load),
            k: 0,
            in_flight: F_U0,
            acting: F_U0,
            link_fault: None,
            no_x2: false,
            command_dt_scale: 1.0,
        }
    }

    fn cycle(&mut self) -> Output {
        let t = f64::from(self.k) * MS;
        let link_fault = match &mut self.link_fault {
            Some((f, n)) if *n > 0 => {
                *n -= 1;
                Some(*f)
            }
            _ => None,
        };
        let inp = Input {
            t,
            dt: MS,
            x1: self.p.x1,
            x2: if self.no_x2 { f64::NAN } else { self.p.x2 },
            z_truth: f64::NAN,
            link_fault,
        };
        let out = if self.command_dt_scale == 1.0 {
            self.c.step(&inp)
        } else {
            self.c.step_commanded(&inp, self.command_dt_scale * MS)
        };
        assert!(
            out.f_u_n.is_finite() && (F_MIN..=P_MAX).contains(&out.f_u_n),
            "t = {t}: thrust {}",
            out.f_u_n
        );
        self.acting = self.in_flight;
        self.in_flight = out.f_u_n;
        self.p.advance(self.acting, MS);
        self.k += 1;
        out
    }

    /// Run to time `t_end` [s]; returns every output.
    fn run_to(&mut self, t_end: f64) -> Vec<Output> {
        let mut v = Vec::new();
        while f64::from(self.k) * MS < t_end - 0.5 * MS {
            v.push(self.cycle());
        }
        v
    }
}

fn rel(a: f64, b: f64) -> f64 {
    ((a - b) / b).abs()
}

/// The paper's ground (F = F_u(0) = 7.77 MN) with the shipped profile: the
/// capture holds the start thrust for 20 ms, the law then takes the machine
/// to 1 mm/s with F_u at SPEC's 1.2569e7 N, the load estimate is the load,
/// and the ground is not too hard (1 mm/s needs 12.569 MN < P_max).
#[test]
fn shipped_profile_on_the_papers_ground_reaches_the_papers_steady_state() {
    let f = 7.77e6;
    let mut l = Loop::new(shipped(LawKind::Backstepping), f);
    let outs = l.run_to(8.0);
    for (k, o) in outs.iter().enumerate() {
        assert!(o.fault.is_none(), "cycle {k}: {:?}", o.fault);
        // Capture: 20 cycles of 1 ms with the law suspended and the start thrust held.
        if k < 19 {
            assert!(o.load.capturing && !o.law_active, "cycle {k}");
            assert_eq!(o.f_u_n, F_U0, "cycle {k}: the capture holds the thrust");
        }
        if k > 21 {
            assert!(!o.load.capturing && o.law_active, "cycle {k}");
        }
    }
    let last = outs.last().unwrap();
    let need = f_need(f, V);
    assert!((need - 1.2569e7).abs() < 1e3, "SPEC's steady thrust {need}");
    assert!(
        rel(last.f_u_n, need) < 2e-3,
        "F_u {} N, needed {need} N",
        last.f_u_n
    );
    assert!(rel(l.p.x2, V) < 1e-3, "x2 {} m/s", l.p.x2);
    assert!(
        rel(last.load.f_hat_n, f) < 1e-3,
        "F_hat {} N",
        last.load.f_hat_n
    );
    assert!(!last.load.thrust_limited);
    // The ground allows a little less than 1 mm/s at 0.98 P_max: within the
    // governor's dead band, so the setpoint is kept.
    let v_lim = v_allowed(f, 0.98 * P_MAX);
    assert!(
        rel(last.load.v_limit_mps, v_lim) < 1e-3,
        "{} vs {v_lim}",
        last.load.v_limit_mps
    );
    assert_eq!(l.c.reference().target(), V);
    assert!((last.x2d - V).abs() < 1e-6);
}

/// Ground too hard for the setpoint (F = 9 MN: 1 mm/s needs 13.8 MN >
/// P_max). During the capture the law is suspended and the governor idle:
/// the flag comes from the thrust the setpoint needs, as soon as the load is
/// estimated. Then the governor lowers the speed to what 0.98 P_max carries,
/// the machine advances there thrust-limited, and nothing trips.
#[test]
fn hard_ground_is_reported_during_the_capture_and_advanced_on_governed() {
    let f = 9e6;
    assert!(f_need(f, V) > P_MAX);
    let v_lim = v_allowed(f, 0.98 * P_MAX);
    let mut l = Loop::new(shipped(LawKind::Backstepping), f);
    // The bristles settle at the governed speed with g / (sigma0 v), about 2 s.
    let outs = l.run_to(12.0);
    for (k, o) in outs.iter().enumerate() {
        assert!(o.fault.is_none(), "cycle {k}: {:?}", o.fault);
        if (5..19).contains(&k) {
            assert!(o.load.capturing && !o.law_active, "cycle {k}");
            assert!(
                o.load.thrust_limited,
                "cycle {k}: hard ground not reported in the capture"
            );
        }
        if k > 25 {
            assert!(o.load.thrust_limited, "cycle {k}: {:?}", o.load);
        }
    }
    let last = outs.last().unwrap();
    assert!(
        rel(last.load.v_limit_mps, v_lim) < 1e-3,
        "{} vs {v_lim}",
        last.load.v_limit_mps
    );
    // The governor moves its target in steps of its dead band (1e-5 m/s).
    let band = shield_control::reference::GOVERNOR_DEADBAND_MPS;
    let target = l.c.reference().target();
    assert!(
        target <= V - band && (target - v_lim).abs() <= band,
        "target {target}"
    );
    assert!(l.c.reference().is_governed());
    assert_eq!(
        l.c.reference().setpoint(),
        V,
        "the operator's setpoint is kept"
    );
    assert!(
        (l.p.x2 - target).abs() < 1e-6,
        "x2 {} m/s, target {target}",
        l.p.x2
    );
    assert!(
        rel(last.f_u_n, f_need(f, target)) < 1e-3,
        "F_u {}",
        last.f_u_n
    );
    assert!(
        last.f_u_n <= 0.98 * P_MAX * (1.0 + 1e-3),
        "F_u {}",
        last.f_u_n
    );
    assert!(
        rel(last.load.f_hat_n, f) < 1e-3,
        "F_hat {} N",
        last.load.f_hat_n
    );
}

/// The ground hardens under a running machine (7.77 -> 9 MN at 3 s) and
/// softens again (-> 7 MN at 6 s): thrust-limited in between at the speed
/// the ground allows, never a fault, and back at the setpoint afterwards.
#[test]
fn a_hard_layer_is_crossed_thrust_limited_and_the_setpoint_returns() {
    let mut l = Loop::new(shipped(LawKind::Backstepping), 7.77e6);
    let a = l.run_to(3.0);
    assert!(!a.last().unwrap().load.thrust_limited);
    l.p.f = 9e6;
    let b = l.run_to(6.0);
    let v_hard = v_allowed(9e6, 0.98 * P_MAX);
    let lb = b.last().unwrap();
    assert!(lb.load.thrust_limited);
    let band = shield_control::reference::GOVERNOR_DEADBAND_MPS;
    assert!(
        (l.p.x2 - v_hard).abs() < band + 1e-6,
        "x2 {} m/s, allowed {v_hard}",
        l.p.x2
    );
    // The lost distance is not caught up: x1d follows the machine.
    assert!(
        (lb.x1d - l.p.x1).abs() < 1e-4,
        "x1d {} x1 {}",
        lb.x1d,
        l.p.x1
    );
    l.p.f = 7e6;
    let c = l.run_to(12.0);
    for (k, o) in a.iter().chain(&b).chain(&c).enumerate() {
        assert!(o.fault.is_none(), "cycle {k}: {:?}", o.fault);
    }
    let lc = c.last().unwrap();
    assert!(!lc.load.thrust_limited, "{:?}", lc.load);
    assert!(rel(l.p.x2, V) < 2e-3, "x2 {} m/s", l.p.x2);
    assert!(rel(lc.f_u_n, f_need(7e6, V)) < 2e-3, "F_u {}", lc.f_u_n);
}

/// A data fault in a steady run: the thrust is held, the law returns after
/// the recovery count (50 samples) without a thrust step, and the machine is
/// back on its reference; the laws differ in what they must blend out.
#[test]
fn recovery_after_a_data_gap_has_no_thrust_step() {
    for law in [LawKind::Backstepping, LawKind::PiFf] {
        let mut l = Loop::new(shipped(law), 7.77e6);
        let a = l.run_to(4.0);
        let before = a.last().unwrap().f_u_n;
        l.link_fault = Some((Fault::StaleMeasurement, 10));
        let b = l.run_to(8.0);
        let mut prev = before;
        let mut returned = None;
        for (k, o) in b.iter().enumerate() {
            assert!(
                (o.f_u_n - prev).abs() < 2e4,
                "{law:?} cycle {k}: step {} N",
                o.f_u_n - prev
            );
            prev = o.f_u_n;
            if o.law_active && returned.is_none() {
                returned = Some(k);
            }
        }
        assert_eq!(
            returned,
            Some(10 + 50 - 1),
            "{law:?}: 10 faulted + 50 good samples"
        );
        if law == LawKind::Backstepping {
            // The barrier margin stays visible while the law is suspended,
            // on the valid samples only.
            for (k, o) in b.iter().enumerate().take(59) {
                if k < 10 {
                    assert!(o.rejected.is_some() && o.signals.eta2.is_nan(), "cycle {k}");
                } else {
                    assert!(
                        !o.law_active && o.barrier_ratio < 0.5,
                        "cycle {k}: {}",
                        o.barrier_ratio
                    );
                }
            }
        }
        let last = b.last().unwrap();
        assert!(rel(l.p.x2, V) < 2e-3, "{law:?}: x2 {}", l.p.x2);
        assert!(
            rel(last.f_u_n, f_need(7.77e6, V)) < 2e-3,
            "{law:?}: F_u {}",
            last.f_u_n
        );
    }
}

/// A machine with a stroke sensor only: the velocity is estimated and the
/// measurement's x2 (NaN here) never read; the run is the same steady state.
#[test]
fn a_derived_velocity_reaches_the_same_steady_state() {
    let cfg = ControllerConfig {
        velocity: VelocitySource::Derived,
        ..shipped(LawKind::Backstepping)
    };
    let mut l = Loop::new(cfg, 7.77e6);
    l.no_x2 = true;
    let mut outs = Vec::new();
    let mut worst = 0.0f64;
    for k in 0..8000 {
        let x2_true = l.p.x2;
        let o = l.cycle();
        assert!(
            o.fault.is_none() && o.rejected.is_none(),
            "cycle {k}: {:?}",
            o.fault
        );
        if k >= 200 {
            worst = worst.max((o.x2_used - x2_true).abs());
        }
        outs.push(o);
    }
    // The estimate follows the machine through the start, where the bristle
    // force rises from 0 to Fc over seconds: the prior models it from the
    // observer's z_hat (measured here 8.3e-8 m/s worst after 0.2 s; with the
    // bristle force left to the lumped load estimate it is 4e-6 m/s).
    assert!(worst < 5e-7, "worst velocity estimate error {worst} m/s");
    let last = outs.last().unwrap();
    assert!(rel(l.p.x2, V) < 2e-3, "x2 {}", l.p.x2);
    assert!(
        rel(last.x2_used, l.p.x2) < 2e-3,
        "estimate {} true {}",
        last.x2_used,
        l.p.x2
    );
    assert!(
        rel(last.f_u_n, f_need(7.77e6, V)) < 2e-3,
        "F_u {}",
        last.f_u_n
    );
    assert!(
        l.c.kinematic_residual_m().abs() < 1e-5,
        "{}",
        l.c.kinematic_residual_m()
    );
}

/// The recovery blend (controller.rs `recover`): the filtered law and PI
/// continue exactly from the held thrust, but the unfiltered law's first
/// demand is alpha2 + P_max/2, which at rest on the reference is about
/// P_max/2 - d_hat = 6.4 MN against the 7.77 MN held. That difference D is
/// blended out linearly over `recovery_blend_s`: the demand is the law's
/// output plus D (1 - s / 0.5 s), then the law's alone.
#[test]
fn the_unfiltered_laws_recovery_step_is_blended_out_linearly() {
    let cfg = ControllerConfig::example(LawKind::BacksteppingUnfiltered);
    assert_eq!(cfg.recovery_blend_s, 0.5);
    let mut c = Controller::new(cfg);
    c.hold();
    let at_rest = |t: f64| Input {
        t,
        dt: MS,
        x1: 0.0,
        x2: 0.0,
        z_truth: f64::NAN,
        link_fault: None,
    };
    let mut k = 1u32;
    for _ in 0..10 {
        let o = c.step(&at_rest(f64::from(k) * MS));
        assert!(!o.law_active);
        assert_eq!(o.f_u_n, F_U0, "the hold keeps the start thrust");
        k += 1;
    }
    assert!(c.resume());
    // Wait for the recovery count; the machine stands still until then.
    let (t_r, first) = loop {
        let t = f64::from(k) * MS;
        k += 1;
        let o = c.step(&at_rest(t));
        if o.law_active {
            break (t, o);
        }
        assert!(k < 100, "no recovery");
    };
    // Bumpless: the first demand is the held thrust.
    assert!(
        (first.f_u_law_n - F_U0).abs() < 1e-6 * F_U0,
        "{}",
        first.f_u_law_n
    );
    let d = F_U0 - first.signals.f_u;
    assert!(
        (d - (F_U0 - 0.5 * P_MAX)).abs() < 0.05 * d,
        "law's own first demand {} N",
        first.signals.f_u
    );
    // From here the machine follows the re-anchored reference exactly:
    // x2d = v (1 - exp(-s / tau)), tau = retarget_tau_s, from x1 = 0.
    let tau = cfg.reference.retarget_tau_s;
    for j in 1..700u32 {
        let t = f64::from(k) * MS;
        k += 1;
        let s = t - t_r;
        let o = c.step(&Input {
            x1: V * s + V * tau * (-s / tau).exp_m1(),
            x2: -V * (-s / tau).exp_m1(),
            ..at_rest(t)
        });
        assert!(
            o.law_active && o.fault.is_none(),
            "cycle {j}: {:?}",
            o.fault
        );
        let w = (1.0 - f64::from(j) * MS / 0.5).max(0.0);
        let blend = o.f_u_law_n - o.signals.f_u;
        assert!(
            (blend - d * w).abs() < 1e-6 * d,
            "cycle {j}: blend {blend} N, expected {} N",
            d * w
        );
        assert_eq!(o.f_u_n, o.f_u_law_n.clamp(F_MIN, P_MAX), "cycle {j}");
    }
}

/// What the controller hands the law, cycle by cycle, with and without the
/// load feed: a law of the same kind stepped beside it on the cycle's
/// measured data, reference and friction state (and, with the feed, the
/// cycle's load estimate) gives the same demand. The laws themselves are
/// checked against SPEC in `mutants_backstepping.rs`; this checks the wiring.
#[test]
fn the_law_gets_the_cycles_data_and_the_load_feed_only_when_configured() {
    use shield_control::{Backstepping, InputFilter, PiFf};
    for law in [LawKind::Backstepping, LawKind::PiFf] {
        for feed in [false, true] {
            let base = shipped(law);
            let cfg = ControllerConfig {
                load: LoadObserverConfig {
                    feed_law: feed,
                    ..base.load
                },
                ..base
            };
            let mut shadow_b = Backstepping::new(cfg.gains, cfg.model, InputFilter::Filtered, F_U0)
                .with_thrust_range(F_MIN, P_MAX);
            let mut shadow_p = PiFf::new(cfg.pi, cfg.model, F_MIN, F_U0);
            let mut l = Loop::new(cfg, 7.77e6);
            let mut ran = 0;
            for k in 0..1500 {
                let t = f64::from(l.k) * MS;
                let o = l.cycle();
                assert!(o.fault.is_none(), "{law:?} feed {feed} cycle {k}");
                if !o.law_active {
                    continue;
                }
                ran += 1;
                let x1 = o.signals.eta1 + o.x1d;
                let want = match law {
                    LawKind::PiFf => {
                        if feed {
                            shadow_p.set_load_feed(Some(l.c.load_observer().w_hat()), o.x2d);
                        }
                        // The PI law has no barrier; its u is SPEC's F_u - P_max/2
                        // and its eta2 the velocity error e2.
                        assert!(o.barrier_ratio.is_nan());
                        let u = o.signals.f_u - 0.5 * P_MAX;
                        assert!((o.signals.u - u).abs() < 1e-6 && (o.state.u - u).abs() < 1e-6);
                        assert_eq!(o.signals.eta2, o.x2_used - o.x2d);
                        shadow_p.step(x1, o.x1d, o.x2d, MS)
                    }
                    _ => {
                        if feed {
                            shadow_b.set_load_feed(Some(o.load.f_hat_n));
                        }
                        let r = o.signals.eta2.abs() / cfg.gains.kb2;
                        assert!((o.barrier_ratio - r).abs() < 1e-12, "{}", o.barrier_ratio);
                        shadow_b.step(x1, o.x2_used, o.z_used, o.x1d, o.x2d, MS).f_u
                    }
                };
                assert!(
                    (o.f_u_law_n - want).abs() <= 1e-9 * want,
                    "{law:?} feed {feed} cycle {k} (t {t}): controller {} N, law {want} N",
                    o.f_u_law_n
                );
            }
            assert!(ran > 1400, "{law:?}: the law ran {ran} cycles");
        }
    }
}

/// Ground the machine cannot advance in at all (F = 10.5 MN: with
/// stiction Fs = 7.77 MN nothing moves below F + Fs, and 12.8 MN is less):
/// the law pushes at P_max, thrust-limited, the reference slips with the
/// machine instead of running away from it, nothing trips; when the ground
/// softens the machine advances at the setpoint again. And the other bound:
/// a load that pushes the machine forward faster than the setpoint
/// (F = -6 MN from the start, 1.3 mm/s at f_min) holds the thrust at f_min
/// and slips the reference forward.
#[test]
fn at_a_thrust_bound_the_reference_slips_with_the_machine_and_nothing_trips() {
    let mut l = Loop::new(shipped(LawKind::Backstepping), 7.77e6);
    l.run_to(3.0);
    l.p.f = 10.5e6;
    let hard = l.run_to(8.0);
    let last = hard.last().unwrap();
    assert!((last.f_u_n - P_MAX).abs() < 1.0, "F_u {}", last.f_u_n);
    assert!(last.load.thrust_limited);
    // No steady sliding exists (min of g(v) + sigma2 v is 3.2 MN > 2.3 MN):
    // the machine creeps to a stop as the bristles take up the load
    // (sigma2 / sigma0 = 8 s).
    assert!(l.p.x2 < 0.4 * V, "x2 {}", l.p.x2);
    // x1d slipped with the machine: it is where the machine is (the
    // reference's own advance over one period, 1 um, aside).
    assert!(
        (last.x1d - l.p.x1).abs() < 2e-5,
        "x1d {} x1 {}",
        last.x1d,
        l.p.x1
    );
    l.p.f = 7e6;
    let soft = l.run_to(16.0);
    for (k, o) in hard.iter().chain(&soft).enumerate() {
        assert!(o.fault.is_none(), "cycle {k}: {:?}", o.fault);
    }
    assert!(!soft.last().unwrap().load.thrust_limited);
    assert!(rel(l.p.x2, V) < 2e-3, "x2 {}", l.p.x2);

    // From the start (a step of 13.8 MN under a running machine is a
    // barrier escape: x2 follows the load within 0.1 ms).
    let mut l = Loop::new(shipped(LawKind::Backstepping), -6e6);
    let pushed = l.run_to(8.0);
    let last = pushed.last().unwrap();
    for (k, o) in pushed.iter().enumerate() {
        assert!(o.fault.is_none(), "cycle {k}: {:?}", o.fault);
    }
    assert!((last.f_u_n - F_MIN).abs() < 1.0, "F_u {}", last.f_u_n);
    assert!(last.load.thrust_limited);
    let v_free = v_allowed(-6e6, F_MIN);
    assert!(rel(l.p.x2, v_free) < 1e-2, "x2 {} vs {v_free}", l.p.x2);
    assert!(
        (last.x1d - l.p.x1).abs() < 2e-5,
        "x1d {} x1 {}",
        last.x1d,
        l.p.x1
    );
}

/// The thrust-limited flag during the start capture of a machine that is
/// already advancing at the setpoint (0.3 mm/s, 9.7 MN, well inside P_max)
/// under a friction model with 1.35 Fs: the thrust that holds the speed now
/// decides, not F_hat + g(v) + sigma2 v, which with the bristle estimate
/// still at 0 reads about 14 MN. During the capture the governor does not
/// run, so the flag is this judgement alone.
#[test]
fn a_running_machine_inside_the_range_is_not_thrust_limited_under_a_wrong_model() {
    use shield_control::NominalModel;
    let v = 3e-4;
    let f_run = 9.7e6;
    let base = shipped(LawKind::Backstepping);
    let model = NominalModel {
        fs_n: 1.35 * FS,
        ..NominalModel::PAPER
    };
    let cfg = ControllerConfig {
        model,
        reference: ReferenceConfig {
            velocity_mps: v,
            ..base.reference
        },
        f_u0_n: f_run,
        ..base
    };
    let f = f_run - f_need(0.0, v);
    let mut l = Loop::new(cfg, f);
    l.p.x2 = v;
    l.p.z = g(v) / SIGMA0;
    l.in_flight = f_run;
    l.c.start_at(0.0, 0.0, v, f_run);
    // The nominal curve's verdict, for contrast: the load estimate is the
    // load plus the bristle force (the observer's z_hat starts at 0), plus
    // the model's g(v) + sigma2 v: above P_max.
    let g_model = FC + (model.fs_n - FC) * (-(v / VS) * (v / VS)).exp();
    let naive = (f + g(v)) + g_model + SIGMA2 * v;
    assert!(naive > P_MAX, "{naive}");
    let outs = l.run_to(0.019);
    for (k, o) in outs.iter().enumerate() {
        assert!(o.load.capturing && o.fault.is_none(), "cycle {k}");
        assert!((o.f_u_n - f_run).abs() < 1.0, "cycle {k}: {}", o.f_u_n);
        if k >= 3 {
            assert!(!o.load.thrust_limited, "cycle {k}: {:?}", o.load);
        }
    }
    assert!(
        rel(l.p.x2, v) < 1e-3,
        "the machine kept its speed: {}",
        l.p.x2
    );
}

/// Without the load observer the thrust-limited flag is the bound alone:
/// a machine 10 mm ahead of its reference drives the PI law to f_min within
/// a few cycles (Kp = wc J2 = 8.2e10 N/m), and from then on the flag is set;
/// there is no load estimate and no speed limit to report.
#[test]
fn without_the_observer_the_flag_is_the_thrust_bound() {
    let cfg = ControllerConfig::example(LawKind::PiFf);
    assert!(!cfg.load.enabled);
    let mut c = Controller::new(cfg);
    let mut at_bound = 0;
    for k in 1..200u32 {
        let t = f64::from(k) * MS;
        let o = c.step(&Input {
            t,
            dt: MS,
            x1: 0.01 + V * t,
            x2: V,
            z_truth: f64::NAN,
            link_fault: None,
        });
        assert!(o.law_active && o.fault.is_none(), "cycle {k}");
        assert!(o.load.f_hat_n.is_nan() && o.load.v_limit_mps == f64::INFINITY);
        assert!(!o.load.capturing);
        let bound = o.f_u_law_n <= F_MIN * (1.0 + 1e-9);
        assert_eq!(
            o.load.thrust_limited, bound,
            "cycle {k}: demand {}",
            o.f_u_law_n
        );
        if bound {
            at_bound += 1;
        }
    }
    assert!(at_bound > 190, "{at_bound} cycles at f_min");
}

/// FNV-1a over the `Debug` text of every output: `Debug` prints each f64 as
/// the shortest text that reads back to the same bits (every NaN as `NaN`).
fn fingerprint(outs: &[Output]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for o in outs {
        for b in format!("{o:?}").bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// Every output of closed-loop runs that pass through each path of
/// `Controller::step_commanded` (capture, governor, law, blend, a data gap, a
/// plant lost, an operator hold and resume, a thrust bound both ways with the
/// slip, a derived velocity, no observer, a command interval that differs
/// from the sample interval), each bit for bit as the code computed it when
/// this test was written: a restructuring of the step must leave every one
/// unchanged. The fingerprints were computed by the step as one function
/// (before it was cut into its named parts); a change that means to change
/// the outputs updates them and says why.
#[test]
fn the_closed_loop_outputs_are_the_same_to_the_bit() {
    let run = |cfg: ControllerConfig, no_x2: bool, scale: f64| {
        let mut l = Loop::new(cfg, 7.77e6);
        l.no_x2 = no_x2;
        l.command_dt_scale = scale;
        let mut outs = l.run_to(1.5);
        l.link_fault = Some((Fault::StaleMeasurement, 10));
        outs.extend(l.run_to(2.0));
        l.link_fault = Some((Fault::PlantLost, 5));
        outs.extend(l.run_to(2.5));
        l.c.hold();
        outs.extend(l.run_to(3.0));
        l.c.resume();
        outs.extend(l.run_to(3.5));
        l.p.f = 10.5e6;
        outs.extend(l.run_to(4.5));
        l.p.f = -6e6;
        outs.extend(l.run_to(5.0));
        l.p.f = 7e6;
        l.c.acknowledge();
        l.c.set_velocity(f64::from(l.k) * MS, 1.5 * V);
        outs.extend(l.run_to(6.0));
        assert_eq!(outs.len(), 6000);
        fingerprint(&outs)
    };
    let no_observer = |law| ControllerConfig {
        load: LoadObserverConfig {
            enabled: false,
            ..common::SHIPPED_LOAD_OBSERVER
        },
        ..shipped(law)
    };
    let derived = ControllerConfig {
        velocity: VelocitySource::Derived,
        ..shipped(LawKind::Backstepping)
    };
    let got = [
        run(shipped(LawKind::Backstepping), false, 1.0),
        run(shipped(LawKind::BacksteppingUnfiltered), false, 1.0),
        run(shipped(LawKind::PiFf), false, 1.0),
        run(shipped(LawKind::Backstepping), false, 1.25),
        run(derived, true, 1.0),
        run(no_observer(LawKind::Backstepping), false, 1.0),
        run(no_observer(LawKind::PiFf), false, 1.0),
    ];
    let want: [u64; 7] = [
        15_469_353_416_621_289_893,
        1_694_461_565_171_714_126,
        5_939_406_358_862_786_861,
        3_019_554_939_789_066_490,
        1_334_363_916_814_177_821,
        12_689_378_957_437_254_906,
        3_147_848_798_457_259_560,
    ];
    assert_eq!(got, want);
}
