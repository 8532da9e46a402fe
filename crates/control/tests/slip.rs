#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The governor while the thrust is at P_max and the machine lags: the
//! reference speed is held within [`SLIP_SPEED_MARGIN_OF_KB2`] kb2 of the
//! measured speed, whatever the nominal model says the ground allows, and
//! returns to the setpoint once the thrust is below the planning margin.
//!
//! The machine here is deliberately not the controller's model: a quasi-static
//! force balance x2 = max(0, (F_applied - F) / c) without stiction, against a
//! model with the paper's Stribeck curve (Fs = 7.77 MN). At 0.15 mm/s the
//! model sees 6 MN of friction the machine does not have, so its speed limit
//! at the load it estimates, with its viscous coefficient 0.56 of the
//! machine's, lies far above what the machine makes at P_max.

mod common;

use shield_control::controller::SLIP_SPEED_MARGIN_OF_KB2;
use shield_control::{Controller, ControllerConfig, Input, LawKind};

const H: f64 = 1e-3;
const P_MAX: f64 = 1.28e7;
/// Viscous coefficient of the machine [N s/m].
const C: f64 = 4.1e9;

fn config(law: LawKind) -> ControllerConfig {
    let mut c = ControllerConfig {
        load: common::SHIPPED_LOAD_OBSERVER,
        ..ControllerConfig::example(law)
    };
    // The shipped profile's soft start and filter gain (config/default.toml).
    c.reference.soft_start_tau_s = 1.0;
    c.gains.c1 = 15.0;
    c.gains.c3 = 100.0;
    // The model's viscous friction 0.56 of the machine's, and its bristles
    // at their equilibrium at 0.15 mm/s (the model sees 6.5 MN of friction
    // there): at the load it then estimates, about 6.3 MN, the model allows
    // 2.4 mm/s where the machine makes 0.15.
    c.model.sigma2_n_s_per_m *= 0.56;
    c.z0_m = c.model.g(0.146e-3) / c.model.sigma0_n_per_m;
    c
}

struct Run {
    /// (t, x2 measured, x2d, thrust sent, thrust-limited, v_limit)
    trace: Vec<(f64, f64, f64, f64, bool, f64)>,
    trips: usize,
}

/// `load(t)` is the machine's load [N]; the command acts one sample later.
fn run(law: LawKind, seconds: f64, load: impl Fn(f64) -> f64) -> Run {
    let cfg = config(law);
    let kb2 = cfg.gains.kb2;
    assert!(kb2 > 0.0);
    let mut c = Controller::new(cfg);
    let (mut x1, mut f_applied) = (0.0, cfg.f_u0_n);
    let mut r = Run {
        trace: Vec::new(),
        trips: 0,
    };
    let n = (seconds / H).round() as u32;
    for k in 1..=n {
        let t = f64::from(k) * H;
        let x2 = ((f_applied - load(t)) / C).max(0.0);
        x1 += x2 * H;
        let out = c.step(&Input {
            t,
            dt: H,
            x1,
            x2,
            z_truth: f64::NAN,
            link_fault: None,
        });
        assert!(out.f_u_n.is_finite() && out.f_u_n > 0.0 && out.f_u_n <= P_MAX);
        if out.fault.is_some() {
            r.trips += 1;
        }
        r.trace.push((
            t,
            x2,
            out.x2d,
            out.f_u_n,
            out.load.thrust_limited,
            out.load.v_limit_mps,
        ));
        f_applied = out.f_u_n;
    }
    r
}

#[test]
fn at_the_bound_the_reference_speed_stays_near_the_machines_and_comes_back() {
    for law in [LawKind::PiFf, LawKind::Backstepping] {
        let kb2 = config(law).gains.kb2;
        let margin = SLIP_SPEED_MARGIN_OF_KB2 * kb2;
        // 12.2 MN: 0.15 mm/s at P_max. From 6 s, 8 MN: 1 mm/s needs 12.1 MN.
        let r = run(law, 20.0, |t| if t < 6.0 { 12.2e6 } else { 8.0e6 });
        assert_eq!(r.trips, 0, "{law:?}");
        let (mut worst, mut limited_s) = (f64::NEG_INFINITY, 0.0);
        let mut model_limit = f64::INFINITY;
        for &(t, x2, x2d, f, limited, v_limit) in &r.trace {
            if (2.0..6.0).contains(&t) {
                assert!(f > 0.98 * P_MAX, "{law:?} t {t}: thrust {f}");
                assert!(limited, "{law:?} t {t}");
                limited_s += H;
                worst = worst.max(x2d - x2);
                model_limit = model_limit.min(v_limit);
            }
        }
        assert!(limited_s > 3.9, "{law:?}");
        // The governor's limit is the machine's speed plus the margin, and the
        // reference (which follows it with the governor's 50 ms) stays within
        // it: without the cap it ran at the setpoint, 0.85 mm/s ahead.
        assert!(
            worst <= margin * 1.01 && worst > 0.5 * margin,
            "{law:?}: x2d - x2 up to {worst:.3e} m/s, margin {margin:.3e}"
        );
        assert!(
            model_limit < 0.15e-3 + margin * 1.01,
            "{law:?}: {model_limit}"
        );
        // The ground softened: the setpoint again, and no longer limited.
        let &(_, _, x2d, f, limited, _) = r.trace.last().unwrap();
        assert!((x2d - 1e-3).abs() < 1e-8, "{law:?}: x2d {x2d}");
        // (Only PI + FF comes off the bound on this machine: the backstepping
        // law compensates the model's 7.77 MN of stiction, which this machine
        // does not have, and pushes at P_max while running ahead.)
        if law == LawKind::PiFf {
            assert!(!limited && f < 0.98 * P_MAX, "{law:?}: {f}");
        }
    }
}
