//! Regression tests for the fault bookkeeping defects of issue 9 §2, each
//! written against the behaviour a safety reviewer expects (and each failed
//! on the single-reason interlock it replaced).

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use shield_control::{
    Controller, ControllerConfig, Fault, FaultSet, Input, LawKind, LoadObserverConfig, Output,
};

const V: f64 = 1e-3;
const MS: f64 = 1e-3;
const F_MIN: f64 = 1e5;
const P_MAX: f64 = 1.28e7;

fn config(law: LawKind) -> ControllerConfig {
    // No soft start: x1d = V t, x2d = V, so a machine "on the reference" is
    // easy to write down.
    let c = ControllerConfig::example(law);
    assert_eq!(
        (c.reference.velocity_mps, c.reference.soft_start_tau_s),
        (V, 0.0)
    );
    assert_eq!((c.interlock.f_min_n, c.interlock.p_max_n), (F_MIN, P_MAX));
    c
}

/// A machine exactly on the reference at cycle k (t = k ms).
fn on_reference(k: u32) -> Input {
    let t = f64::from(k) * MS;
    Input {
        t,
        dt: MS,
        x1: V * t,
        x2: V,
        z_truth: f64::NAN,
        link_fault: None,
    }
}

fn link_fault(k: u32, f: Fault) -> Input {
    Input {
        link_fault: Some(f),
        ..on_reference(k)
    }
}

/// Run good samples k0..k0+n; returns the last output.
fn good(c: &mut Controller, k0: u32, n: u32) -> Output {
    let mut out = None;
    for k in k0..k0 + n {
        out = Some(c.step(&on_reference(k)));
    }
    out.unwrap()
}

/// Defect 1: a hold engaged while a latched law fault is active was
/// answered ok and dropped; the acknowledge of the law fault then cleared
/// everything and the law came back with the operator still holding.
#[test]
fn a_hold_on_top_of_a_latched_fault_survives_the_acknowledge() {
    let mut c = Controller::new(config(LawKind::PiFf));
    assert!(good(&mut c, 1, 5).law_active);
    c.step(&link_fault(6, Fault::OverrunBudget));
    c.hold();
    assert!(c.acknowledge(), "the overrun latch is cleared");
    for k in 7..20 {
        let out = c.step(&on_reference(k));
        assert!(!out.law_active, "cycle {k}: the operator still holds");
        assert!(out.faults.contains(Fault::OperatorHold), "cycle {k}");
        // The overrun, engaged first, is the primary reason until its
        // recovery count is met (cycle 9), then the hold is.
        let primary = if k < 9 {
            Fault::OverrunBudget
        } else {
            Fault::OperatorHold
        };
        assert_eq!(out.fault, Some(primary), "cycle {k}");
    }
    assert_eq!(c.faults(), FaultSet::only(Fault::OperatorHold));
    assert!(!c.acknowledge(), "an acknowledge never ends a hold");
    assert!(c.resume());
    let out = good(&mut c, 20, 2);
    assert!(!out.law_active, "recovery count not met yet");
    assert!(
        good(&mut c, 22, 1).law_active,
        "law back after 3 good samples"
    );
}

/// Defect 1, the other order: a resume ended a law fault that was latched
/// behind the hold.
#[test]
fn a_resume_does_not_clear_a_latched_law_fault() {
    let mut c = Controller::new(config(LawKind::PiFf));
    good(&mut c, 1, 5);
    c.hold();
    c.step(&link_fault(6, Fault::OverrunBudget));
    assert!(c.resume());
    for k in 7..20 {
        let out = c.step(&on_reference(k));
        assert!(!out.law_active, "cycle {k}: overrun still latched");
        assert!(out.faults.contains(Fault::OverrunBudget), "cycle {k}");
    }
    assert_eq!(c.faults(), FaultSet::only(Fault::OverrunBudget));
    assert!(!c.resume(), "no hold left to resume");
    assert!(c.acknowledge());
    assert!(good(&mut c, 20, 3).law_active);
}

/// Defect 4: after a gap the interval since the last accepted sample was
/// the gap counted twice (the faulted cycles' dt plus the runtime's dt from
/// time of validity), so a machine moving at 1 mm/s looked like a jump.
#[test]
fn a_gap_is_counted_once_by_the_jump_predictor_and_the_kinematic_check() {
    let mut cfg = config(LawKind::PiFf);
    // A jump limit of 10 um: ten periods of travel at 1 mm/s, half the
    // 20 um the double-counted gap predicted.
    cfg.limits.max_jump_m = 1e-5;
    cfg.limits.consistency_limit_m = 1.5e-5;
    let mut c = Controller::new(cfg);
    good(&mut c, 1, 10);
    for k in 11..=30 {
        c.step(&link_fault(k, Fault::StaleMeasurement));
    }
    // The runtime's dt from time of validity: the whole 21 ms since t = 10 ms.
    let first = c.step(&Input {
        dt: 21.0 * MS,
        ..on_reference(31)
    });
    assert_eq!(first.rejected, None, "{first:?}");
    // 21 um travelled in 21 ms at 1 mm/s: no disagreement is left behind.
    assert!(
        c.kinematic_residual_m().abs() < 1e-12,
        "residual {} m",
        c.kinematic_residual_m()
    );
    for k in 32..40 {
        let out = c.step(&on_reference(k));
        assert_eq!(out.rejected, None, "cycle {k}");
    }
    assert!(c.step(&on_reference(40)).law_active);
}

/// Defect 6: the law's anti-windup clamped the filter to [0, P_max] while
/// the interlock sends [f_min, P_max]; the filter wound into the band below
/// f_min where nothing it asks for is ever actuated.
#[test]
fn the_filter_anti_windup_uses_the_interlock_range() {
    let mut cfg = config(LawKind::Backstepping);
    // A barrier wide enough and a gain large enough that a machine 1 mm/s
    // too fast drives alpha2 to -1e7 N: the filter saturates low.
    cfg.gains.kb2 = 1.0;
    cfg.gains.kb3 = 1e9;
    cfg.gains.c2 = 1e10;
    cfg.gains.c3 = 500.0;
    let mut c = Controller::new(cfg);
    let half_p = 0.5 * P_MAX;
    let mut lowest = f64::INFINITY;
    for k in 1..60 {
        let out = c.step(&Input {
            x2: 2.0 * V,
            ..on_reference(k)
        });
        assert!(out.law_active, "cycle {k}: {:?}", out.fault);
        lowest = lowest.min(out.state.u + half_p);
    }
    assert!(
        (lowest - F_MIN).abs() < 1e-6,
        "filter thrust floor {lowest} N, interlock floor {F_MIN} N"
    );
}

/// Defect 7 (found by the program's property test): a speed setpoint the
/// operator set before the take-over, or during the start capture, was
/// answered ok and then dropped: every (re)start of the reference put the
/// configured speed back.
#[test]
fn an_accepted_setpoint_survives_the_take_over_and_the_start_capture() {
    let cfg = ControllerConfig {
        load: LoadObserverConfig {
            enabled: true,
            feed_law: true,
            capture_s: 0.02,
            ..LoadObserverConfig::OFF
        },
        ..config(LawKind::Backstepping)
    };
    let mut c = Controller::new(cfg);
    // Before the take-over.
    c.set_velocity(0.0, 2e-3);
    c.start_at(0.0, 0.0, 0.0, 7.77e6);
    assert_eq!(c.reference().setpoint(), 2e-3, "take-over");
    // During the capture (the reference follows the machine).
    c.step(&on_reference(1));
    c.set_velocity(2.0 * MS, 3e-3);
    for k in 2..40 {
        let out = c.step(&on_reference(k));
        assert_eq!(c.reference().setpoint(), 3e-3, "cycle {k}, {:?}", out.load);
    }
    assert!(!c.step(&on_reference(40)).load.capturing);
    assert_eq!(c.reference().setpoint(), 3e-3, "after the capture");
}
