#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The operator's HOLD stops the advance (docs/CONTROL.md, "Operator hold"):
//! on the LuGre plant of the paper (shield-plant's equations, integrated with
//! ten exponential substeps per 1 ms cycle, the command acting one sample
//! later), the thrust ramps at the stop rate to the standstill thrust, the
//! shield stops within the stated distance and time and stays stopped, and
//! RESUME takes it back to the setpoint bumplessly from standstill. Across
//! the ground (F = 4 to 11 MN), the plant's friction off the controller's
//! model by +-20 %, both laws, with and without the load observer.

mod common;

use shield_control::{
    Controller, ControllerConfig, EstimatePrior, Fault, FilterStep, Input, LawKind,
    LoadObserverConfig, VelocitySource,
};
use shield_plant::{ExponentialStep, Gaussian, PlantParams, PlantState, quantize};

const MS: f64 = 1e-3;
/// Advance before the HOLD [s], unless a case says otherwise.
const T_HOLD: f64 = 12.0;
/// Length of the HOLD [s].
const HOLD_S: f64 = 25.0;
/// The shield counts as stopped below this speed [m/s] (0.01 mm/s, 0.9 mm a
/// day: below what a stroke sensor of 0.01 mm resolves in a second).
const STOPPED_MPS: f64 = 1e-5;
/// Time after HOLD within which the shield is stopped, beyond the ramp [s]:
/// five time constants of the standstill trim and the bristles' settling.
const SETTLE_S: f64 = 5.0;
/// Distance the shield may travel after the ramp ends [m] (bristle creep
/// while the trim corrects the load estimate).
const CREEP_M: f64 = 0.5e-3;
/// Cycles over which the thrust's change after RESUME is measured: long
/// enough that sensor noise (cycle-to-cycle jitter of the law) does not
/// count as a bump, short against the valves' response.
const WINDOW: usize = 20;

fn config(law: LawKind, observer: bool, v_set: f64) -> ControllerConfig {
    let mut c = ControllerConfig {
        load: LoadObserverConfig {
            enabled: observer,
            ..common::SHIPPED_LOAD_OBSERVER
        },
        ..ControllerConfig::example(law)
    };
    // The shipped profile (config/default.toml).
    c.reference.soft_start_tau_s = 1.0;
    c.gains.c1 = 15.0;
    c.gains.c2 = 4.1e9;
    c.gains.c3 = 100.0;
    c.gains.filter_step = FilterStep::Exact;
    c.gains.theta2_max = 1.0;
    c.gains.estimate_prior = EstimatePrior::Nominal;
    c.interlock.recovery_samples = 50;
    c.reference.velocity_mps = v_set;
    c
}

struct Case {
    law: LawKind,
    observer: bool,
    earth_n: f64,
    /// Velocity setpoint [m/s].
    v_set: f64,
    /// Plant friction (Fc, Fs, sigma2) over the controller's model.
    friction_scale: f64,
    /// Sensors as the envelope's noisiest: x1 noise 0.3 um sd quantised to
    /// 1 um, x2 noise 0.02 mm/s sd (config/envelope.toml).
    noisy: bool,
    /// A stroke sensor only: the controller derives x2 (docs/CONTROL.md §5).
    derived: bool,
    /// When HOLD is pressed [s].
    t_hold: f64,
    /// Change of the earth pressure 2 s into the hold [N] (SPEC §7: the face
    /// pressure is unknown and changes, also while the machine stands).
    earth_step_n: f64,
}

impl Case {
    fn new(law: LawKind, observer: bool, earth_n: f64, v_set: f64) -> Self {
        Case {
            law,
            observer,
            earth_n,
            v_set,
            friction_scale: 1.0,
            noisy: false,
            derived: false,
            t_hold: T_HOLD,
            earth_step_n: 0.0,
        }
    }
}

#[derive(Debug, Default)]
struct Stop {
    v_at_hold: f64,
    /// The governor held the speed below the setpoint at the HOLD.
    limited_at_hold: bool,
    f_at_hold: f64,
    standstill: f64,
    /// Travel from the HOLD to the end of the hold [m].
    travel: f64,
    /// Largest backward travel from the furthest point during the hold [m].
    back: f64,
    /// Time after the HOLD from which |v| < STOPPED_MPS to its end [s].
    stopped_after: f64,
    /// Largest thrust change of one cycle during the hold [N].
    max_step_hold: f64,
    f_end_hold: f64,
    /// Largest thrust change over WINDOW in the 2 s after RESUME [N].
    max_step_resume: f64,
    /// The same while tracking steadily before the HOLD (8 to 12 s): what
    /// the sensors' noise alone makes of it [N].
    max_step_steady: f64,
    /// The same in the first 2 s of the run, a start from rest [N].
    max_step_start: f64,
    /// Largest backward travel in the 2 s after RESUME [m].
    back_resume: f64,
    /// The law's first demand against the thrust held before it [N].
    handover_step: f64,
    /// |v - v| / v over the last 2 s, against the speed at the HOLD.
    v_err_end: f64,
    law_back_after: f64,
    trips: usize,
}

fn case_config(case: &Case) -> ControllerConfig {
    let mut cfg = config(case.law, case.observer, case.v_set);
    if case.derived {
        cfg.velocity = VelocitySource::Derived;
    }
    cfg
}

fn run(case: &Case) -> Stop {
    let cfg = case_config(case);
    let t_hold = case.t_hold;
    let p = PlantParams {
        fc_n: cfg.model.fc_n * case.friction_scale,
        fs_n: cfg.model.fs_n * case.friction_scale,
        sigma2_n_s_per_m: cfg.model.sigma2_n_s_per_m * case.friction_scale,
        earth_pressure_n: case.earth_n,
        ..PlantParams::PAPER
    };
    let stepper = ExponentialStep { substeps: 10 };
    let mut c = Controller::new(cfg);
    let mut s = PlantState {
        // The bristles carry what the start thrust does not push against.
        z: (cfg.f_u0_n - case.earth_n) / p.sigma0_n_per_m,
        ..PlantState::default()
    };
    let mut f_applied = cfg.f_u0_n;
    let mut r = Stop::default();
    let (mut x1_hold, mut x1_max) = (0.0, f64::MIN);
    let mut t_resume = f64::NAN;
    let mut f_prev = f_applied;
    let mut noise = Gaussian::new(7);
    let mut recent = [f_applied; WINDOW];
    let mut x1_before_end = 0.0;
    let mut limited = false;
    let total = t_hold + HOLD_S + 15.0;
    let earth = |t: f64| {
        if t > t_hold + 2.0 && t <= t_hold + HOLD_S {
            case.earth_n + case.earth_step_n
        } else {
            case.earth_n
        }
    };
    let n = (total / MS).round() as u64;
    for k in 1..=n {
        let t = k as f64 * MS;
        let p = PlantParams {
            earth_pressure_n: earth(t - MS),
            ..p
        };
        stepper.advance_with(&p, t - MS, &mut s, f_applied, MS, earth);
        assert!(s.is_finite(), "plant state {s:?} at {t}");
        let holding = t > t_hold && t <= t_hold + HOLD_S;
        if (t - t_hold).abs() < 0.5 * MS {
            c.hold();
            r.v_at_hold = s.x2;
            r.f_at_hold = f_prev;
            r.limited_at_hold = limited;
            r.standstill = c.interlock().stop_target();
            x1_hold = s.x1;
        }
        if (t - (t_hold + HOLD_S)).abs() < 0.5 * MS {
            r.f_end_hold = f_prev;
            assert!(c.resume(), "a hold was active");
            t_resume = t;
            // A roll-back after RESUME counts from where the shield stands.
            x1_max = s.x1;
        }
        let (x1, x2) = if case.noisy {
            (
                quantize(s.x1 + 3e-7 * noise.sample(), 1e-6),
                s.x2 + 2e-5 * noise.sample(),
            )
        } else {
            (s.x1, s.x2)
        };
        // A stroke sensor only: no velocity reading at all.
        let x2 = if case.derived { f64::NAN } else { x2 };
        let out = c.step(&Input {
            t,
            dt: MS,
            x1,
            x2,
            z_truth: f64::NAN,
            link_fault: None,
        });
        let f = out.f_u_n;
        assert!(
            f.is_finite() && (cfg.interlock.f_min_n..=cfg.interlock.p_max_n).contains(&f),
            "thrust {f} at {t}"
        );
        if out.faults.iter().any(|x| x != Fault::OperatorHold) {
            if r.trips == 0 {
                println!("first fault at {t}: {:?} {out:?}", out.faults);
            }
            r.trips += 1;
        }
        if holding {
            assert!(!out.law_active, "the law is off during the hold, at {t}");
            r.max_step_hold = r.max_step_hold.max((f - f_prev).abs());
            x1_max = x1_max.max(s.x1);
            r.back = r.back.max(x1_max - s.x1);
            r.travel = s.x1 - x1_hold;
            if s.x2.abs() >= STOPPED_MPS {
                r.stopped_after = t - t_hold;
            }
        }
        let slot = (k as usize) % WINDOW;
        let change = (f - recent[slot]).abs();
        recent[slot] = f;
        if t <= 2.0 {
            r.max_step_start = r.max_step_start.max(change);
        }
        if t > t_hold - 4.0 && t <= t_hold {
            r.max_step_steady = r.max_step_steady.max(change);
        }
        if t > t_resume && t <= t_resume + 2.0 {
            r.max_step_resume = r.max_step_resume.max(change);
            x1_max = x1_max.max(s.x1);
            r.back_resume = r.back_resume.max(x1_max - s.x1);
        }
        if t > t_resume && out.law_active && r.law_back_after == 0.0 {
            r.law_back_after = t - t_resume;
            r.handover_step = (out.f_u_law_n - f_prev).abs();
        }
        if k == n - 2000 {
            x1_before_end = s.x1;
        }
        limited = out.load.thrust_limited;
        f_prev = f;
        f_applied = f;
    }
    let v_end = (s.x1 - x1_before_end) / 2.0;
    r.v_err_end = (v_end - r.v_at_hold).abs() / r.v_at_hold;
    r
}

fn check(case: &Case) -> Stop {
    let cfg = case_config(case);
    let rate = cfg.interlock.stop_rate_n_per_s;
    let r = run(case);
    let what = format!(
        "{:?} observer {} noisy {} derived {} F {:.2} MN (+{:.2} MN in the hold) v {} mm/s \
         friction x{} HOLD at {} s: {r:?}",
        case.law,
        case.observer,
        case.noisy,
        case.derived,
        case.earth_n / 1e6,
        case.earth_step_n / 1e6,
        case.v_set * 1e3,
        case.friction_scale,
        case.t_hold
    );
    println!("{what}");
    assert_eq!(r.trips, 0, "no fault but the hold: {what}");
    // A shield that does not move at P_max (the ground beyond what the
    // cylinders overcome) is held where it stands.
    let advancing = r.v_at_hold > 0.2 * case.v_set;
    // The stated bound (docs/CONTROL.md): the ramp to the standstill thrust
    // takes (F_u - F_stand) / rate, during which the shield goes no faster
    // than it did; then the creep.
    let ramp_s = (r.f_at_hold - r.standstill) / rate;
    assert!(ramp_s >= 0.0, "a stop never raises the thrust: {what}");
    assert!(
        !advancing || ramp_s > 0.0,
        "the stop lowers the thrust: {what}"
    );
    // A change dF of the face pressure moves a standing shield elastically
    // by up to dF / sigma0 (2 mm per MN with the paper's friction) while its
    // thrust stays; the trim turns it back to at most a fifth of that.
    let elastic = 0.2 * case.earth_step_n.abs() / cfg.model.sigma0_n_per_m;
    let bound = r.v_at_hold * ramp_s + CREEP_M + elastic;
    assert!(
        r.travel <= bound,
        "stop distance {:.3} mm > {:.3} mm: {what}",
        r.travel * 1e3,
        bound * 1e3
    );
    assert!(
        r.stopped_after <= ramp_s + SETTLE_S,
        "stopped {:.2} s after HOLD, bound {:.2} s: {what}",
        r.stopped_after,
        ramp_s + SETTLE_S
    );
    assert!(
        r.back <= 0.1e-3 + elastic,
        "pushed back {:.3} mm: {what}",
        r.back * 1e3
    );
    // The ramp's rate, plus one cycle of the trim.
    assert!(r.max_step_hold <= rate * MS * 1.05, "{what}");
    // The hold ends at a thrust that keeps the shield against the face.
    assert!(r.f_end_hold >= cfg.interlock.f_min_n, "{what}");
    // Bumpless from standstill: the law takes over at the held thrust, and
    // with the shipped load observer it then moves the thrust no faster
    // than the reference asks for: the reference heads for the setpoint with
    // the retarget time constant, so the viscous friction J2 v grows at
    // J2 v_set / tau at most (8.2 MN/s at 2 mm/s), plus what the sensors'
    // noise makes of the thrust while tracking steadily; or, with noisy
    // sensors, by no more than at the start from rest (in the stiction the
    // law's friction terms are steeper and the noise weighs more). (The paper's law without the observer
    // moves the thrust by 1-2 % of P_max a cycle at a start and a resume
    // alike: its own transient, SPEC §7.) The shield does not roll back, and
    // it returns to its speed.
    let recovery_s = f64::from(cfg.interlock.recovery_samples + 1) * MS;
    assert!(
        r.law_back_after > 0.0 && r.law_back_after <= recovery_s + 1e-9,
        "law back {} s after RESUME: {what}",
        r.law_back_after
    );
    assert!(r.handover_step < 1.0, "handover: {what}");
    let window_s = WINDOW as f64 * MS;
    let smooth = 1.25 * cfg.model.j2() * case.v_set / cfg.reference.retarget_tau_s * window_s
        + 1.5 * r.max_step_steady
        + 1e3;
    let smooth = if case.noisy {
        smooth.max(1.5 * r.max_step_start)
    } else {
        smooth
    };
    // A face that changed while the shield stood is learnt by the load
    // observer as the shield moves again: up to 5 % of the change more.
    let smooth = smooth + 0.05 * case.earth_step_n.abs();
    assert!(
        !case.observer || r.max_step_resume <= smooth,
        "thrust change {:.0} N in {window_s} s after RESUME, bound {smooth:.0} N: {what}",
        r.max_step_resume
    );
    assert!(
        r.back_resume <= 0.05e-3,
        "rolled back {:.3} mm after RESUME: {what}",
        r.back_resume * 1e3
    );
    // Back on the setpoint when it was on it; a shield that advanced
    // thrust-limited (at 11 MN it crept at P_max) has its stiction to break
    // again at the edge of what the cylinders can do, and the setpoint's
    // speed says nothing about where it ends.
    let tracking = !r.limited_at_hold && r.v_at_hold > 0.9 * case.v_set;
    assert!(
        !tracking || r.v_err_end < 0.05,
        "back at the speed of before: {what}"
    );
    r
}

#[test]
fn hold_stops_the_nominal_shield_and_resume_restarts_it() {
    for (observer, noisy) in [(true, false), (false, false), (true, true)] {
        let r = check(&Case {
            noisy,
            ..Case::new(LawKind::Backstepping, observer, 7.77e6, 1e-3)
        });
        // On the nominal model the standstill thrust is the paper's
        // shutdown thrust, F + Fc (its 7.77 MN is F).
        assert!(
            (r.standstill - (7.77e6 + 6.99e5)).abs() < 0.3e6,
            "standstill thrust {} N",
            r.standstill
        );
    }
}

/// The ground of the campaign's envelope (config/envelope.toml: 4 to
/// 11 MN) with the shipped load observer: light ground at 2 mm/s, heavy
/// ground near the speed of least friction (0.5 mm/s, where 8.5 MN with 1.2
/// times the friction needs 12.3 MN, inside the governor's 0.98 P_max), and
/// 11 MN, where no speed is feasible below P_max and the shield creeps
/// thrust-limited when HOLD is pressed. Without the observer (the paper's
/// law, which leaves its barrier on infeasible and far-off cases before any
/// hold), the feasible ones.
#[test]
fn hold_stops_the_shield_across_the_envelope() {
    let mut cases = Vec::new();
    for law in [LawKind::Backstepping, LawKind::PiFf] {
        for (earth_n, v_set) in [(4e6, 2e-3), (8.5e6, 0.5e-3), (11e6, 1e-3)] {
            for friction_scale in [0.8, 1.2] {
                cases.push(Case {
                    friction_scale,
                    noisy: friction_scale > 1.0,
                    ..Case::new(law, true, earth_n, v_set)
                });
            }
        }
        for (earth_n, v_set, friction_scale) in [(4e6, 2e-3, 0.8), (8.5e6, 0.5e-3, 1.0)] {
            cases.push(Case {
                friction_scale,
                ..Case::new(law, false, earth_n, v_set)
            });
        }
    }
    for case in &cases {
        check(case);
    }
}

/// What an operator meets besides the steady advance: a HOLD pressed during
/// the soft start (0.5 s after the take-over, the reference still
/// accelerating) and right after the start capture; a machine with a stroke
/// sensor only (x2 derived, noisy, quantised); and the face pressure rising
/// or falling by 1 MN while the machine stands (the trim holds it: the
/// stiction carries the change, the trim follows the creep).
#[test]
fn hold_stops_the_shield_at_a_start_without_a_velocity_sensor_and_against_a_changing_face() {
    let mut cases = Vec::new();
    for law in [LawKind::Backstepping, LawKind::PiFf] {
        for t_hold in [0.05, 0.5] {
            cases.push(Case {
                t_hold,
                ..Case::new(law, true, 7.77e6, 1e-3)
            });
        }
        for (earth_n, v_set) in [(7.77e6, 1e-3), (4e6, 2e-3)] {
            cases.push(Case {
                derived: true,
                noisy: true,
                ..Case::new(law, true, earth_n, v_set)
            });
        }
        for earth_step_n in [1e6, -1e6] {
            cases.push(Case {
                earth_step_n,
                ..Case::new(law, true, 7.77e6, 1e-3)
            });
        }
    }
    for case in &cases {
        check(case);
    }
}
