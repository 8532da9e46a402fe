//! The estimators and the baseline law against values worked out here from
//! their definitions (docs/TESTING.md): the load observer recovers the lumped
//! resistance exactly from a machine that obeys its model, the PI + FF law's
//! output is its formula, and the reference generator is the closed form of
//! its first-order target. Each test names what it pins down; the expected
//! values never come from calling the code under test a second time.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use shield_control::{LoadObserver, LoadObserverConfig, NominalModel};

const M: NominalModel = NominalModel::PAPER;

/// |got - want| <= tol, the message naming what and both values.
fn assert_within(what: &str, got: f64, want: f64, tol: f64) {
    assert!(
        (got - want).abs() <= tol,
        "{what}: {got}, worked out {want} (tolerance {tol})"
    );
}

/// The nominal J1(x2) = sigma0 - sigma0 sigma1 |x2| / g(x2) (SPEC §1), for x2 >= 0.
fn j1_nominal(x2: f64) -> f64 {
    M.sigma0_n_per_m - M.sigma0_n_per_m * M.sigma1_n_s_per_m * x2 / M.g(x2)
}

/// The observer with a low-pass so fast that w_hat is w_raw (beta = 1 to the
/// last bit at any dt used here), so each update shows the raw estimate.
fn transparent(mass_kg: f64, f_u0: f64) -> LoadObserver {
    LoadObserver::new(
        LoadObserverConfig {
            enabled: true,
            bandwidth_rad_per_s: 1e6,
            delay_samples: 1,
            mass_kg,
            ..LoadObserverConfig::OFF
        },
        M,
        f_u0,
    )
}

/// One period of the machine the observer assumes, solved exactly:
/// M x2' = F_app - J2n x2 - w with F_app and w held, from x2p over h.
fn exact_velocity(mass_kg: f64, x2p: f64, f_app: f64, w: f64, h: f64) -> f64 {
    let lambda = M.j2() / mass_kg;
    let x_inf = (f_app - w) / M.j2();
    x_inf + (x2p - x_inf) * (-lambda * h).exp()
}

#[test]
fn load_observer_recovers_the_resistance_exactly_in_a_transient_and_across_period_changes() {
    // A machine accelerating from 0.2 mm/s toward the speed its thrust holds,
    // under a resistance w that steps, sampled at periods that change (a
    // skipped deadline gives 2 ms, a late one 1.5 ms): two velocity samples and
    // the thrust in between give w exactly (docs: the exponential step solved
    // for w), with the mass the observer is configured with.
    let mass = 4.7e5;
    let f_app = 1.1e7;
    let mut obs = transparent(mass, f_app);
    let mut x2 = 2e-4;
    // First sample: the machine is taken to be in balance.
    obs.update(x2, 0.0, 1e-3);
    assert_eq!(obs.w_hat(), f_app - M.j2() * x2);
    let periods = [1e-3, 2e-3, 1e-3, 1.5e-3, 1e-3, 1e-3, 3e-3, 1e-3];
    for (k, &h) in periods.iter().enumerate() {
        let w = if k < 4 { 8.0e6 } else { 9.3e6 };
        obs.record_sent(f_app);
        x2 = exact_velocity(mass, x2, f_app, w, h);
        obs.update(x2, 0.0, h);
        let got = obs.w_hat();
        assert_within(&format!("period {k} (h = {h}): w_hat"), got, w, 1e-9 * w);
        // With z_hat = 0 the face load is w_hat itself.
        assert_eq!(obs.f_hat(), got);
    }
}

#[test]
fn load_observer_subtracts_the_nominal_bristle_force_from_the_face_load() {
    let mut obs = transparent(4.5e5, 1.0e7);
    let (x2, z_hat) = (1e-3, 1.3e-3);
    let f = obs.update(x2, z_hat, 1e-3);
    let w = 1.0e7 - M.j2() * x2;
    assert_eq!(obs.w_hat(), w);
    assert_within("F_hat", f, w - j1_nominal(x2) * z_hat, 1e-9 * w);
    assert_eq!(obs.f_hat(), f);
}

#[test]
fn load_observer_restart_forgets_the_previous_velocity() {
    // After a rejected sample the next one is taken as a first sample (the
    // machine in balance), not differenced against a velocity from before
    // the gap: the difference would read the gap as an acceleration.
    let f_app = 1.0e7;
    let mut obs = transparent(4.5e5, f_app);
    obs.update(1e-3, 0.0, 1e-3);
    obs.restart();
    obs.record_sent(f_app);
    obs.update(1.2e-3, 0.0, 1e-3);
    let balance = f_app - M.j2() * 1.2e-3;
    assert_within(
        "w_hat after a restart (the balance at the new speed)",
        obs.w_hat(),
        balance,
        1e-9 * balance,
    );
}

#[test]
fn load_observer_low_pass_is_the_exact_first_order_step() {
    // w_hat[k] = w_hat[k-1] + (1 - exp(-wb dt)) (w_raw - w_hat[k-1]), with
    // w_raw from a machine in steady state at a new resistance.
    let (wb, dt, mass) = (30.0, 1e-3, 4.5e5);
    let mut obs = LoadObserver::new(
        LoadObserverConfig {
            enabled: true,
            bandwidth_rad_per_s: wb,
            mass_kg: mass,
            ..LoadObserverConfig::OFF
        },
        M,
        1.0e7,
    );
    let x2 = 1e-3;
    obs.update(x2, 0.0, dt);
    let mut expect = 1.0e7 - M.j2() * x2;
    let beta = 1.0 - (-wb * dt).exp();
    // The thrust rises by 0.5 MN and the machine holds its speed: the
    // resistance rose by as much.
    for _ in 0..5 {
        obs.record_sent(1.05e7);
        obs.update(x2, 0.0, dt);
    }
    // The first of those updates still sees the 1.0e7 sent before (one
    // sample of delay), the next four the new thrust.
    let raw_old = 1.0e7 - M.j2() * x2;
    let raw_new = 1.05e7 - M.j2() * x2;
    expect += beta * (raw_old - expect);
    for _ in 0..4 {
        expect += beta * (raw_new - expect);
    }
    assert_within("w_hat", obs.w_hat(), expect, 1e-9 * expect);
}

#[test]
fn load_observer_at_a_zero_period_keeps_w_hat_and_re_evaluates_the_face_load() {
    // Two samples at the same instant say nothing about acceleration: the
    // update keeps the resistance (the low-pass has no time to move) and the
    // face load follows the bristle estimate of now.
    let mut obs = transparent(4.5e5, 1.0e7);
    let x2 = 1e-3;
    obs.update(x2, 0.0, 1e-3);
    let w = obs.w_hat();
    let z_hat = 1.0e-3;
    let f = obs.update(x2, z_hat, 0.0);
    assert_eq!(obs.w_hat(), w, "w_hat moved at dt = 0");
    assert_within("F_hat at dt = 0", f, w - j1_nominal(x2) * z_hat, 1e-9 * w);
}

/// The speed at which F + g(v) + sigma2 v reaches `limit` on the rising
/// branch above `lo`, by bisection (80 halvings: to the last bit).
fn speed_at_thrust(f: f64, limit: f64, lo: f64) -> f64 {
    let need = |v: f64| f + M.g(v) + M.sigma2_n_s_per_m * v;
    let (mut lo, mut hi) = (lo, 1.0);
    assert!(need(lo) < limit && need(hi) > limit);
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if need(mid) < limit {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

#[test]
fn load_observer_governs_to_the_speed_the_estimated_load_allows() {
    // At a steady 0.5 mm/s under loads from soft to nearly too hard, the
    // speed allowed at 0.98 P_max is the root of F + g(v) + sigma2 v on the
    // rising branch, and the observer's planning thrust there is that bound.
    let limit = 0.98 * M.p_max_n;
    for f in [4.0e6, 5.5e6, 7.0e6, 8.0e6, 9.0e6] {
        let v = 5e-4;
        let thrust = f + M.g(v) + M.sigma2_n_s_per_m * v;
        let mut o = transparent(4.5e5, thrust);
        let z = M.g(v) / M.sigma0_n_per_m;
        for _ in 0..3 {
            o.update(v, z, 1e-3);
            o.record_sent(thrust);
        }
        // The exact face load of that balance: w = F + J1 z, less J1 z_hat.
        let f_hat = o.f_hat();
        assert!((f_hat - f).abs() < 1.0, "F {f}: F_hat {f_hat}");
        let want = speed_at_thrust(f_hat, limit, o.v_knee());
        let got = o.velocity_achievable();
        assert_within(&format!("F {f}: the speed allowed"), got, want, 1e-9 * want);
    }
    // Ground too hard for any steady advance at the bound, yet soft enough
    // that the start of the solve is a positive speed: the cheapest speed.
    // (11.8 MN: the solve starts at 11 um/s, below the Stribeck fall, and
    // its first step overshoots to standing still, which is not an advance.)
    for f in [9.8e6, 1.05e7, 1.15e7, 1.18e7] {
        let mut o = transparent(4.5e5, f);
        o.update(0.0, 0.0, 1e-3);
        assert!((o.f_hat() - f).abs() < 1.0);
        let knee = o.v_knee();
        let need_at_knee = f + M.g(knee) + M.sigma2_n_s_per_m * knee;
        assert!(
            need_at_knee > limit,
            "F {f} is not too hard: {need_at_knee}"
        );
        assert!(limit - f - M.fc_n > 0.0);
        assert_eq!(o.velocity_achievable(), knee, "F {f}");
    }
}

#[test]
fn load_observer_knee_is_the_least_steady_thrust_of_the_nominal_curve() {
    // g'(v) = -sigma2 on the falling side of the Stribeck curve, solved here
    // by bisection on the derivative written out from g's definition.
    let dg = |m: &NominalModel, v: f64| {
        let r = v / m.vs_mps;
        -(m.fs_n - m.fc_n) * 2.0 * v / (m.vs_mps * m.vs_mps) * (-r * r).exp()
    };
    for m in [
        M,
        NominalModel {
            fs_n: 9.0e6,
            vs_mps: 4e-4,
            ..M
        },
        NominalModel {
            sigma2_n_s_per_m: 2.0e9,
            ..M
        },
        // Viscous friction nearly as steep as the Stribeck fall at its
        // steepest (vs / sqrt 2): the knee just above that point, below vs.
        NominalModel {
            sigma2_n_s_per_m: 1.9e10,
            ..M
        },
    ] {
        let (mut lo, mut hi) = (m.vs_mps / 2f64.sqrt(), 10.0 * m.vs_mps);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if dg(&m, mid) + m.sigma2_n_s_per_m < 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let want = 0.5 * (lo + hi);
        let o = LoadObserver::new(LoadObserverConfig::OFF, m, 1e7);
        assert!(
            (o.v_knee() - want).abs() <= 1e-12 * want,
            "knee {} m/s, the curve's minimum is at {want} m/s",
            o.v_knee()
        );
    }
    // A curve without a hump (no stiction above Coulomb, or viscous friction
    // steeper than the Stribeck fall): every speed costs more than a slower
    // one, no knee.
    for m in [
        NominalModel { fs_n: M.fc_n, ..M },
        NominalModel {
            sigma2_n_s_per_m: 5.0e10,
            ..M
        },
    ] {
        assert_eq!(
            LoadObserver::new(LoadObserverConfig::OFF, m, 1e7).v_knee(),
            0.0
        );
    }
}

#[test]
fn load_observer_thrust_needed_is_the_load_plus_the_steady_friction() {
    let f_app = 1.05e7;
    let mut o = transparent(4.5e5, f_app);
    let v_now = 6e-4;
    o.update(v_now, 0.0, 1e-3);
    let f_hat = o.f_hat();
    let w_hat = o.w_hat();
    let curve = |v: f64| M.g(v) + M.sigma2_n_s_per_m * v;
    for v in [1e-4, 5e-4, 1.3e-3, 2.2e-3] {
        let want = f_hat + curve(v);
        assert_within(
            &format!("thrust needed at {v}"),
            o.thrust_needed(v),
            want,
            1e-9 * want,
        );
        let want = w_hat + M.j2() * v_now + curve(v) - curve(v_now);
        assert_within(
            &format!("thrust needed at {v} from {v_now}"),
            o.thrust_needed_from(v, v_now),
            want,
            1e-9 * want,
        );
    }
    // Backwards the friction opposes the other way: -g(v) + sigma2 v.
    let v = -2e-4;
    let want = f_hat - M.g(v) + M.sigma2_n_s_per_m * v;
    assert_within(
        "thrust needed backwards",
        o.thrust_needed(v),
        want,
        1e-9 * want.abs(),
    );
}

// ------------------------------------------------------------------ PI + FF

mod pi_ff {
    use super::M;
    use shield_control::{PiFf, PiFfGains};

    const WC: f64 = 12.0;
    const RATIO: f64 = 4.0;
    const F_MIN: f64 = 2.0e5;

    fn law(f_u0: f64) -> PiFf {
        PiFf::new(
            PiFfGains {
                wc_rad_per_s: WC,
                ki_ratio: RATIO,
            },
            M,
            F_MIN,
            f_u0,
        )
    }

    /// SPEC §5 written out: Kp = wc J2n, Ki = Kp wc / ratio.
    fn gains() -> (f64, f64) {
        let kp = WC * (M.sigma1_n_s_per_m + M.sigma2_n_s_per_m);
        (kp, kp * WC / RATIO)
    }

    #[test]
    fn gains_and_the_output_follow_spec_5_step_by_step() {
        let (kp, ki) = gains();
        let mut c = law(9.0e6);
        assert_eq!(c.kp(), kp);
        let dt = 1e-3;
        // Errors small enough that the output stays inside the range, and a
        // reference speed that moves (the FF follows it at once).
        let errors = [2e-6, -1e-6, 4e-6, 3e-6, -5e-6, 0.0, 1e-6];
        let speeds = [1.1e-3, 1.1e-3, 1.2e-3, 1.0e-3, 1.05e-3, 1.3e-3, 1.1e-3];
        let mut integral = f64::NAN;
        for (k, (&e, &x2d)) in errors.iter().zip(&speeds).enumerate() {
            let ff = M.fc_n + M.sigma2_n_s_per_m * x2d;
            let out = c.step(0.1, 0.1 + e, x2d, dt);
            if k == 0 {
                // Bumpless: the integral is what makes the first output f_u0.
                integral = (9.0e6 - ff - kp * e) / ki;
            }
            let want = ff + kp * e + ki * integral;
            assert!(
                (out - want).abs() <= 1e-6,
                "step {k}: {out} N, SPEC §5 gives {want} N"
            );
            integral += e * dt;
            assert!(
                (c.integral() - integral).abs() <= 1e-15,
                "step {k}: integral {} against {integral}",
                c.integral()
            );
        }
    }

    #[test]
    fn clips_to_the_range_and_integrates_only_out_of_saturation() {
        let dt = 1e-3;
        let x2d = 1e-3;
        // A start thrust above P_max: the output is clipped from the first step.
        let mut c = law(1.3e7);
        assert_eq!(c.step(0.0, 0.0, x2d, dt), M.p_max_n);
        let i0 = c.integral();
        // Behind and above P_max: integrating would only wind up. Held.
        assert_eq!(c.step(0.0, 0.01, x2d, dt), M.p_max_n);
        assert_eq!(c.integral(), i0, "wound up at P_max");
        // Ahead while still above P_max: the integral moves, out of saturation.
        assert_eq!(c.step(0.0, -1e-6, x2d, dt), M.p_max_n);
        assert_eq!(c.integral(), i0 - 1e-6 * dt);
        // A start thrust below f_min, the same at the lower bound.
        let mut c = law(1.5e5);
        assert_eq!(c.step(0.0, 0.0, x2d, dt), F_MIN);
        let i0 = c.integral();
        assert_eq!(c.step(0.0, -0.01, x2d, dt), F_MIN);
        assert_eq!(c.integral(), i0, "wound up at f_min");
        assert_eq!(c.step(0.0, 5e-7, x2d, dt), F_MIN);
        assert_eq!(c.integral(), i0 + 5e-7 * dt);
        // Inside the range the output is not clipped: SPEC §5 exactly.
        let (kp, ki) = gains();
        let ff = M.fc_n + M.sigma2_n_s_per_m * x2d;
        let mut c = law(1.0e7);
        c.step(0.0, 0.0, x2d, dt);
        let i = c.integral();
        let out = c.step(0.0, -1e-4, x2d, dt);
        assert!((out - (ff - kp * 1e-4 + ki * i)).abs() <= 1e-6, "{out}");
        assert_eq!(
            c.integral(),
            i - 1e-4 * dt,
            "inside the range it integrates"
        );
    }

    #[test]
    fn the_load_feed_enters_bumplessly_and_then_moves_the_output() {
        let (_, ki) = gains();
        let dt = 1e-3;
        let x2d = 1e-3;
        let j2 = M.sigma1_n_s_per_m + M.sigma2_n_s_per_m;
        let mut c = law(1.0e7);
        // On the reference (e = 0) the output stays at the start thrust.
        assert!((c.step(0.2, 0.2, x2d, dt) - 1.0e7).abs() <= 1e-6);
        // A non-finite estimate is no estimate: the SPEC §5 FF stays.
        c.set_load_feed(Some(f64::NAN), x2d);
        assert!((c.step(0.2, 0.2, x2d, dt) - 1.0e7).abs() <= 1e-6);
        // The observer's resistance replaces the friction FF: no jump...
        let i_before = c.integral();
        let w1 = 6.0e6;
        c.set_load_feed(Some(w1), x2d);
        let shift = ((M.fc_n + M.sigma2_n_s_per_m * x2d) - (w1 + j2 * x2d)) / ki;
        assert!(
            (c.integral() - (i_before + shift)).abs() <= 1e-12 * shift.abs().max(1.0),
            "integral {} after the feed came in, expected {}",
            c.integral(),
            i_before + shift
        );
        assert!((c.step(0.2, 0.2, x2d, dt) - 1.0e7).abs() <= 1e-6);
        // ... and a change of the estimate goes straight to the thrust.
        let w2 = w1 + 4.0e5;
        c.set_load_feed(Some(w2), x2d);
        let out = c.step(0.2, 0.2, x2d, dt);
        assert!((out - (1.0e7 + 4.0e5)).abs() <= 1e-6, "{out}");
        // With the feed, the reference speed enters through J2n (not sigma2).
        let out = c.step(0.2, 0.2, 1.2e-3, dt);
        let want = 1.0e7 + 4.0e5 + j2 * 0.2e-3;
        assert!((out - want).abs() <= 1e-6, "{out} against {want}");
        // Removed again: bumpless back to the friction FF, which then
        // follows the speed through sigma2.
        c.set_load_feed(None, 1.2e-3);
        assert!((c.step(0.2, 0.2, 1.2e-3, dt) - want).abs() <= 1e-6);
        let out = c.step(0.2, 0.2, 1.0e-3, dt);
        let want = want - M.sigma2_n_s_per_m * 0.2e-3;
        assert!((out - want).abs() <= 1e-6, "{out} against {want}");
    }

    #[test]
    fn a_feed_set_before_the_start_is_in_the_first_output_bumplessly() {
        let mut c = law(8.0e6);
        c.set_load_feed(Some(5.0e6), 1e-3);
        assert!((c.step(0.0, 0.0, 1e-3, 1e-3) - 8.0e6).abs() <= 1e-6);
        // The feed is what the output follows from then on.
        c.set_load_feed(Some(5.5e6), 1e-3);
        assert!((c.step(0.0, 0.0, 1e-3, 1e-3) - 8.5e6).abs() <= 1e-6);
    }

    #[test]
    fn reset_bumpless_restarts_from_the_actuated_thrust() {
        let mut c = law(8.0e6);
        c.step(0.0, 1e-5, 1e-3, 1e-3);
        c.step(0.0, 2e-5, 1e-3, 1e-3);
        c.reset_bumpless(1.1e7);
        assert!((c.step(0.0, 3e-5, 1e-3, 1e-3) - 1.1e7).abs() <= 1e-6);
    }
}

// ------------------------------------------------- velocity from the stroke

mod velocity {
    use super::M;
    use shield_control::{VelocityEstimator, VelocityEstimatorConfig};

    fn estimator() -> VelocityEstimator {
        VelocityEstimator::new(VelocityEstimatorConfig::DEFAULT, &M)
    }

    /// A machine that obeys the estimator's model: over each period it moves
    /// at (F_app - F_fric - w) / J2n.
    fn speed(f_app: f64, f_fric: f64, w: f64) -> f64 {
        (f_app - f_fric - w) / (M.sigma1_n_s_per_m + M.sigma2_n_s_per_m)
    }

    #[test]
    fn from_the_second_sample_the_speed_is_exact_for_any_thrust_sequence() {
        // The thrust is a known input: a machine that obeys the model is
        // tracked with no lag, whatever the thrust does, once two samples
        // have fixed the load.
        let w = 8.3e6;
        let thrusts = [1.2e7, 1.25e7, 1.1e7, 1.28e7, 1.0e7, 1.2e7, 1.22e7, 1.19e7];
        let frics = [6e5, 6.1e5, 5.9e5, 6e5, 6.2e5, 6e5, 6e5, 5.8e5];
        let periods = [1e-3, 1e-3, 2e-3, 1e-3, 1.5e-3, 1e-3, 1e-3, 1e-3];
        let mut e = estimator();
        let mut x1 = 0.37;
        assert_eq!(
            e.update(x1, 1e-3, thrusts[0], frics[0]),
            0.0,
            "first sample: at rest"
        );
        for k in 1..thrusts.len() {
            let v = speed(thrusts[k], frics[k], w);
            x1 += v * periods[k];
            let got = e.update(x1, periods[k], thrusts[k], frics[k]);
            assert!(
                (got - v).abs() <= 1e-9 * v.abs(),
                "sample {k}: {got} m/s, the machine ran at {v} m/s"
            );
            assert!((e.x2_hat() - v).abs() <= 1e-9 * v.abs());
            // The load behind it, in the estimator's own terms.
            assert!((e.w_hat() - w).abs() <= 1e-6 * w, "w_hat {}", e.w_hat());
        }
        // The prior for the next period: the model's speed at the next thrust.
        let v_next = speed(1.15e7, 6e5, w);
        assert!((e.prior(1.15e7, 6e5) - v_next).abs() <= 1e-9 * v_next);
    }

    #[test]
    fn the_first_samples_are_the_least_squares_line_through_all_of_them() {
        // Expanding memory: until its gains fall to the steady ones (about
        // 80 samples at 30 rad/s and 1 ms), the estimate is the slope of the
        // least-squares line through every displacement so far, here with a
        // deterministic +-0.8 um error on a 1.1 mm/s advance.
        let h = 1e-3;
        let f = 1.2e7;
        let mut e = estimator();
        let (mut ts, mut xs) = (Vec::new(), Vec::new());
        for k in 0..40 {
            let t = f64::from(k) * h;
            let noise = 0.8e-6 * (f64::from(k) * 2.7).sin();
            let x = 0.05 + 1.1e-3 * t + noise;
            let got = e.update(x, h, f, 0.0);
            ts.push(t);
            xs.push(x);
            if k == 0 {
                continue;
            }
            let n = ts.len() as f64;
            let (mt, mx) = (ts.iter().sum::<f64>() / n, xs.iter().sum::<f64>() / n);
            let sxy: f64 = ts.iter().zip(&xs).map(|(t, x)| (t - mt) * (x - mx)).sum();
            let sxx: f64 = ts.iter().map(|t| (t - mt) * (t - mt)).sum();
            let slope = sxy / sxx;
            assert!(
                (got - slope).abs() <= 1e-9,
                "sample {k}: {got} m/s, the least-squares slope is {slope} m/s"
            );
        }
    }

    #[test]
    fn the_steady_filter_has_its_double_pole_at_the_bandwidth() {
        // Long after the start, a step of the load the model does not know
        // (the machine slows by dv at once) is taken up as the critically
        // damped response of a double pole at rho = exp(-omega h): the
        // velocity error after k samples is dv (1 + c k) rho^k-shaped, and
        // in particular it decays by rho^k per sample in the end.
        let h = 1e-3;
        let rho = (-30.0f64 * h).exp();
        let f = 1.2e7;
        let mut e = estimator();
        let v0 = 1e-3;
        let mut x = 0.0;
        run_at(&mut e, &mut x, v0, h, f, 2000);
        assert!((e.x2_hat() - v0).abs() < 1e-12);
        let v1 = 0.8e-3;
        let err = run_at(&mut e, &mut x, v1, h, f, 400);
        assert_double_pole("1 ms", &err, rho, 300);
        assert!(
            err[399].abs() < 1e-3 * (v0 - v1),
            "still {} m/s off",
            err[399]
        );
        // The cycle lengthens to 2 ms (a slower link): the poles move to
        // exp(-omega 2 ms), the gains with them.
        let err = run_at(&mut e, &mut x, 1.1e-3, 2e-3, f, 200);
        assert_double_pole("2 ms", &err, (-30.0f64 * 2e-3).exp(), 150);
    }

    /// `n` samples of a machine at speed `v`, one every `h`, from the
    /// displacement `x` on: the estimate's errors.
    fn run_at(
        e: &mut VelocityEstimator,
        x: &mut f64,
        v: f64,
        h: f64,
        f: f64,
        n: usize,
    ) -> Vec<f64> {
        (0..n)
            .map(|_| {
                *x += v * h;
                e.update(*x, h, f, 0.0) - v
            })
            .collect()
    }

    /// A double pole at rho: e[k] = (A + B k) rho^k, so e[k+2] - 2 rho
    /// e[k+1] + rho^2 e[k] = 0 for every k after the step.
    fn assert_double_pole(what: &str, err: &[f64], rho: f64, count: usize) {
        for k in 0..count {
            let res = err[k + 2] - 2.0 * rho * err[k + 1] + rho * rho * err[k];
            assert!(
                res.abs() <= 1e-12,
                "{what}, sample {k}: residual {res} of the double-pole recursion"
            );
        }
    }

    #[test]
    fn a_gap_re_anchors_the_position_and_keeps_the_load() {
        let h = 1e-3;
        let (f, w) = (1.2e7, 8.0e6);
        let v = speed(f, 0.0, w);
        let mut e = estimator();
        let mut x = 1.0;
        for _ in 0..200 {
            x += v * h;
            e.update(x, h, f, 0.0);
        }
        assert!((e.x2_hat() - v).abs() < 1e-12);
        // A missed sample: the next comes from a position 1 mm further (the
        // machine kept going while samples were lost). Not an acceleration.
        e.reanchor();
        x += 1e-3;
        let got = e.update(x, h, f, 0.0);
        assert!((got - v).abs() <= 1e-9 * v, "{got} after a gap, {v} before");
        // ... and the next sample differences against the new anchor.
        x += v * h;
        let got = e.update(x, h, f, 0.0);
        assert!((got - v).abs() <= 1e-9 * v, "{got}");
        // A sample with no time since the last (or a non-finite one) is an
        // anchor too.
        for dt in [0.0, -1e-3, f64::NAN] {
            x += 5e-4;
            let got = e.update(x, dt, f, 0.0);
            assert!((got - v).abs() <= 1e-9 * v, "dt {dt}: {got}");
            x += v * h;
            assert!((e.update(x, h, f, 0.0) - v).abs() <= 1e-9 * v);
        }
    }

    #[test]
    fn reset_starts_again_from_rest_and_the_prior_waits_for_two_samples() {
        let h = 1e-3;
        let f = 1.2e7;
        let mut e = estimator();
        let mut x = 0.0;
        for _ in 0..100 {
            x += 1e-3 * h;
            e.update(x, h, f, 0.0);
        }
        e.reset();
        assert_eq!(e.x2_hat(), 0.0);
        // Before two samples the prior is the estimate held (0 at rest).
        assert_eq!(e.prior(1.1e7, 0.0), 0.0);
        assert_eq!(
            e.update(x, h, 1.1e7, 3e5),
            0.0,
            "first sample after a reset"
        );
        assert_eq!(e.prior(1.1e7, 3e5), 0.0);
        // The first sample took the machine to be in balance: w_hat = F - F_fric.
        assert_eq!(e.w_hat(), 1.1e7 - 3e5);
        x += 1e-3 * h;
        let v = e.update(x, h, 1.1e7, 3e5);
        assert!((v - 1e-3).abs() <= 1e-9, "{v}");
        // From the second sample the prior is the model's speed at a thrust.
        let want =
            (1.2e7 - 3e5 - e.w_hat()) / (super::M.sigma1_n_s_per_m + super::M.sigma2_n_s_per_m);
        assert!((e.prior(1.2e7, 3e5) - want).abs() <= 1e-12 * want.abs());
        assert!(
            (want - v).abs() > 1e-4,
            "the prior must differ from the estimate here"
        );
        // A non-finite prior (a NaN thrust) falls back to the estimate.
        assert_eq!(e.prior(f64::NAN, 0.0), e.x2_hat());
        assert_eq!(e.update(x, h, 1.1e7, f64::NAN), e.x2_hat());
    }
}

// -------------------------------------------------------------- run metrics

mod metrics {
    use shield_control::metrics::Sample;
    use shield_control::{Metrics, MetricsAccumulator};

    const P_MAX: f64 = 100.0;

    /// e1, e2, law demand, actuated thrust, barrier ratio, load-estimate
    /// error, thrust-limited, cycle length.
    type Row = (f64, f64, f64, f64, f64, f64, bool, f64);

    /// Eight cycles of 1 ms worked out by hand below, the window from 3 ms.
    fn run() -> Metrics {
        #[rustfmt::skip]
        let rows: [Row; 8] = [
            // e1,    e2,   law,   actuated, ratio, load err, limited, dt
            (-2e-3,  0.5,  -10.0,   1.0,     0.2,   f64::NAN, false, 1e-3),
            ( 1e-3, -0.4,  120.0, 100.0,     1.0,   3.0,      true,  1e-3),
            (-4e-3,  0.1,   40.0,  40.0,     f64::NAN, -7.0,  false, 1e-3),
            ( 3e-3, -0.9,   60.0,  60.0,     0.7,   2.0,      true,  2e-3),
            (-1e-3,  0.2,   50.0,  50.0,     1.3,   f64::NAN, false, 1e-3),
            ( 5e-4,  0.3,  100.0, 100.0,     0.1,   -1.0,     false, 1e-3),
            ( 2e-3, -0.1,   50.2,  50.2,     0.4,   0.5,      true,  1e-3),
            (-5e-4,  0.05,  50.0,  50.0,     0.3,   f64::NAN, false, 1e-3),
        ];
        let mut acc = MetricsAccumulator::new(3e-3);
        let mut t = 0.0;
        for (e1, e2, law, f, ratio, err, limited, dt) in rows {
            acc.push(&Sample {
                t,
                dt,
                e1,
                e2,
                f_u_law: law,
                f_u: f,
                barrier_ratio: ratio,
                p_max: P_MAX,
                thrust_limited: limited,
                load_estimate_error_n: err,
            });
            t += dt;
        }
        acc.finish(3)
    }

    fn close(what: &str, got: f64, want: f64) {
        assert!(
            (got - want).abs() <= 1e-12 * want.abs().max(1e-12),
            "{what}: {got}, worked out {want}"
        );
    }

    #[test]
    fn every_metric_of_a_worked_example() {
        let m = run();
        // t = 0, 1, 2, 3, 5, 6, 7, 8 ms (the fourth cycle lasted 2 ms).
        // IAE: sum |e1| dt.
        close(
            "iae_e1",
            m.iae_e1,
            (2e-3 + 1e-3 + 4e-3 + 1e-3 + 5e-4 + 2e-3 + 5e-4) * 1e-3 + 3e-3 * 2e-3,
        );
        // From t >= 3 ms: rows 3..8.
        close("max |e1| after", m.max_abs_e1_after_10s, 3e-3);
        close("max |e2| after", m.max_abs_e2_after_10s, 0.9);
        close("f_u_min_after", m.f_u_min_after_10s, 50.0);
        close("f_u_max_after", m.f_u_max_after_10s, 100.0);
        close("f_u_min", m.f_u_min, -10.0);
        close("f_u_max", m.f_u_max, 120.0);
        close("f_u_final", m.f_u_final, 50.0);
        // Law demand outside (0, P_max]: -10 and 120 (100 is inside).
        close("time outside", m.time_f_u_outside_s, 2e-3);
        // Actuated: 1 -> 100 -> 40 -> 60 -> 50 -> 100 -> 50.2 -> 50.
        close(
            "total variation",
            m.total_variation_f_u,
            99.0 + 60.0 + 20.0 + 10.0 + 50.0 + 49.8 + 0.2,
        );
        close("actuated min", m.f_u_actuated_min, 1.0);
        close("actuated max", m.f_u_actuated_max, 100.0);
        // |eta2| >= kb2 at ratios 1.0 and 1.3.
        close("time eta2 outside", m.time_eta2_outside_s, 2e-3);
        close("max ratio", m.max_abs_eta2_over_kb2, 1.3);
        // Thrust-limited in rows 2, 4 (2 ms) and 7.
        close("time limited", m.time_thrust_limited_s, 4e-3);
        close("max |load error|", m.max_abs_load_estimate_error_n, 7.0);
        assert_eq!(m.safe_state_entries, 3);
        assert_eq!(m.samples, 8);
        close("duration", m.duration_s, 8e-3);
        // Settling on the law demand's history, final 50: the last point
        // outside 1 % (0.5) is 100 at 6 ms, so 7 ms; outside 0.1 % (0.05)
        // is 50.2 at 7 ms, so 8 ms.
        close("settle 1 %", m.settle_time_f_u_1pct_s, 7e-3);
        close("settle 0.1 %", m.settle_time_f_u_0p1pct_s, 8e-3);
    }

    #[test]
    fn fields_name_every_metric_in_the_summary_order() {
        let m = run();
        let f = m.fields();
        let want: [(&str, f64); 21] = [
            ("iae_e1", m.iae_e1),
            ("max_abs_e1_after_10s", m.max_abs_e1_after_10s),
            ("max_abs_e2_after_10s", m.max_abs_e2_after_10s),
            ("f_u_min", m.f_u_min),
            ("f_u_max", m.f_u_max),
            ("f_u_min_after_10s", m.f_u_min_after_10s),
            ("f_u_max_after_10s", m.f_u_max_after_10s),
            ("f_u_final", m.f_u_final),
            ("time_f_u_outside_s", m.time_f_u_outside_s),
            ("total_variation_f_u", m.total_variation_f_u),
            ("time_eta2_outside_s", m.time_eta2_outside_s),
            ("settle_time_f_u_1pct_s", m.settle_time_f_u_1pct_s),
            ("settle_time_f_u_0p1pct_s", m.settle_time_f_u_0p1pct_s),
            ("max_abs_eta2_over_kb2", m.max_abs_eta2_over_kb2),
            ("f_u_actuated_min", m.f_u_actuated_min),
            ("f_u_actuated_max", m.f_u_actuated_max),
            ("safe_state_entries", 3.0),
            ("samples", 8.0),
            ("duration_s", m.duration_s),
            ("time_thrust_limited_s", m.time_thrust_limited_s),
            (
                "max_abs_load_estimate_error_n",
                m.max_abs_load_estimate_error_n,
            ),
        ];
        for (k, (got, want)) in f.iter().zip(want.iter()).enumerate() {
            assert_eq!(got.0, want.0, "field {k}");
            assert_eq!(got.1.to_bits(), want.1.to_bits(), "field {k} ({})", want.0);
        }
    }

    #[test]
    fn nothing_is_defined_before_a_sample_and_nan_is_skipped() {
        let m = MetricsAccumulator::new(10.0).finish(0);
        assert!(m.f_u_min.is_nan() && m.f_u_max.is_nan() && m.f_u_final.is_nan());
        assert!(m.settle_time_f_u_1pct_s.is_nan());
        assert!(m.max_abs_e1_after_10s.is_nan());
        assert_eq!((m.samples, m.iae_e1), (0, 0.0));
        // A NaN demand is neither the minimum nor the maximum; the settle
        // time never counts a NaN as settled.
        let mut acc = MetricsAccumulator::new(0.0);
        for (k, law) in [30.0, f64::NAN, 20.0, 20.0].into_iter().enumerate() {
            acc.push(&at(k as f64 * 1e-3, 1e-3, law));
        }
        let m = acc.finish(0);
        assert_eq!((m.f_u_min, m.f_u_max), (20.0, 30.0));
        assert_eq!((m.f_u_min_after_10s, m.f_u_max_after_10s), (20.0, 30.0));
        close("settle after the NaN", m.settle_time_f_u_1pct_s, 2e-3);
        assert!(m.max_abs_load_estimate_error_n.is_nan());
    }

    /// A cycle with only its time, length and law demand of interest.
    fn at(t: f64, dt: f64, law: f64) -> Sample {
        Sample {
            t,
            dt,
            e1: 0.0,
            e2: 0.0,
            f_u_law: law,
            f_u: 20.0,
            barrier_ratio: 0.0,
            p_max: P_MAX,
            thrust_limited: false,
            load_estimate_error_n: f64::NAN,
        }
    }

    #[test]
    fn a_zero_demand_is_outside_the_range_and_p_max_inside() {
        let mut acc = MetricsAccumulator::new(0.0);
        acc.push(&at(0.0, 1e-3, 0.0));
        acc.push(&at(1e-3, 1e-3, P_MAX));
        acc.push(&at(2e-3, 1e-3, 1e-9));
        close("time outside", acc.finish(0).time_f_u_outside_s, 1e-3);
    }

    #[test]
    fn the_settle_time_is_read_on_a_1_ms_history_whatever_the_cycle() {
        // A 0.25 ms cycle: the demand is off until 2.25 ms, then final. The
        // history keeps one point per millisecond (0, 1, 2, 3 ms ...): the
        // last one outside the band is 2 ms, so it settled at 3 ms.
        let dt = 2.5e-4;
        let mut acc = MetricsAccumulator::new(0.0);
        for k in 0..24 {
            let t = f64::from(k) * dt;
            acc.push(&at(t, dt, if k <= 9 { 60.0 } else { 50.0 }));
        }
        close("settle", acc.finish(0).settle_time_f_u_1pct_s, 3e-3);
    }

    #[test]
    fn settling_on_the_band_edge_counts_as_settled_and_a_nan_end_never_settles() {
        // Final 50, 1 % band 0.5: 50.5 lies on its edge, inside.
        let mut acc = MetricsAccumulator::new(0.0);
        for (k, law) in [60.0, 50.5, 50.0].into_iter().enumerate() {
            acc.push(&at(k as f64 * 1e-3, 1e-3, law));
        }
        close("settle", acc.finish(0).settle_time_f_u_1pct_s, 1e-3);
        // A run that ends on a NaN demand has no final value to settle to.
        acc.push(&at(3e-3, 1e-3, f64::NAN));
        let m = acc.finish(0);
        assert!(m.settle_time_f_u_1pct_s.is_nan() && m.settle_time_f_u_0p1pct_s.is_nan());
        // The same when the NaN comes between two points of the 1 ms history.
        let mut acc = MetricsAccumulator::new(0.0);
        acc.push(&at(0.0, 2.5e-4, 60.0));
        acc.push(&at(2.5e-4, 2.5e-4, f64::NAN));
        assert!(acc.finish(0).settle_time_f_u_1pct_s.is_nan());
    }
}

// ------------------------------------------------------ bristle observer

mod friction_observer {
    use super::M;
    use shield_control::FrictionObserver;

    /// z' = x - k z with k = sigma0 |x| / g(x), x held over h: the exact step.
    fn exact(z0: f64, x: f64, h: f64) -> f64 {
        let k = M.sigma0_n_per_m * x.abs() / M.g(x);
        if k == 0.0 {
            return z0 + x * h;
        }
        z0 * (-k * h).exp() - x * (-k * h).exp_m1() / k
    }

    #[test]
    fn each_step_is_exact_at_the_mean_velocity_of_its_interval() {
        let mut o = FrictionObserver::new(2e-4);
        // First sample: the interval's velocity is the sample itself.
        let mut z = exact(2e-4, 1e-3, 1e-3);
        let got = o.update(&M, 1e-3, 1e-3);
        assert!((got - z).abs() <= 1e-12 * z, "{got} {z}");
        // Then the mean of the two ends, at any period.
        for (x_prev, x, h) in [
            (1e-3, 1.4e-3, 1e-3),
            (1.4e-3, 2e-4, 2e-3),
            (2e-4, -3e-4, 1e-3),
        ] {
            z = exact(z, 0.5 * (x_prev + x), h);
            let got = o.update(&M, x, h);
            assert!((got - z).abs() <= 1e-12 * z.abs(), "{got} {z}");
            assert_eq!(o.z_hat(), got);
        }
    }

    #[test]
    fn at_a_crawl_the_step_is_still_the_exact_one() {
        // y = sigma0 |x| h / g below 1e-8 (a series there): 5e-9 at 78 nm/s.
        let x = 7.8e-8;
        let mut o = FrictionObserver::new(0.0);
        let got = o.update(&M, x, 1e-3);
        let want = exact(0.0, x, 1e-3);
        assert!((got - want).abs() <= 1e-13 * want, "{got} {want}");
        // At rest nothing moves.
        let mut o = FrictionObserver::new(3e-4);
        assert_eq!(o.update(&M, 0.0, 1e-3), 3e-4);
        assert_eq!(o.update(&M, 0.0, 0.0), 3e-4);
    }

    #[test]
    fn restart_forgets_the_previous_velocity() {
        let mut o = FrictionObserver::new(0.0);
        let z1 = o.update(&M, 1e-3, 1e-3);
        o.restart();
        let got = o.update(&M, 2e-3, 1e-3);
        let want = exact(z1, 2e-3, 1e-3);
        assert!((got - want).abs() <= 1e-12 * want, "{got} {want}");
    }
}

// ---------------------------------------------------------------- reference

mod reference {
    use shield_control::reference::GOVERNOR_DEADBAND_MPS;
    use shield_control::{Reference, ReferenceConfig};

    const CFG: ReferenceConfig = ReferenceConfig {
        velocity_mps: 1e-3,
        soft_start_tau_s: 0.7,
        retarget_tau_s: 0.3,
    };

    /// x2d = v + (v0 - v) e^{-s/tau}, x1d = xa + v s + (v0 - v) tau (1 - e^{-s/tau}).
    fn closed_form(xa: f64, v0: f64, v: f64, tau: f64, s: f64) -> (f64, f64) {
        let e = (-s / tau).exp();
        (xa + v * s + (v0 - v) * tau * (1.0 - e), v + (v0 - v) * e)
    }

    fn close(what: &str, got: (f64, f64), want: (f64, f64)) {
        assert!(
            (got.0 - want.0).abs() <= 1e-12 * want.0.abs().max(1e-9)
                && (got.1 - want.1).abs() <= 1e-12 * want.1.abs().max(1e-9),
            "{what}: {got:?}, closed form {want:?}"
        );
    }

    /// The same reference path from now on, bit for bit (not re-anchored).
    fn same_path(what: &str, r: &Reference, before: &Reference) {
        assert_eq!(r.target(), before.target(), "{what}");
        for t in [2.5, 2.6, 3.0, 4.0, 10.0] {
            assert_eq!(r.at(t), before.at(t), "{what}: at {t} s");
        }
    }

    #[test]
    fn the_soft_start_and_a_retarget_are_the_first_order_closed_form() {
        let mut r = Reference::new(CFG, 0.25);
        for t in [0.0, 0.1, 0.7, 2.0, 5.0] {
            close("soft start", r.at(t), closed_form(0.25, 0.0, 1e-3, 0.7, t));
        }
        // A new setpoint at 1.5 s: from where the reference is, with the
        // retarget time constant.
        let (xa, v0) = r.at(1.5);
        r.retarget(1.5, 1.6e-3);
        assert_eq!(r.setpoint(), 1.6e-3);
        assert_eq!(r.target(), 1.6e-3);
        for s in [0.0, 0.05, 0.3, 1.0] {
            close(
                "retarget",
                r.at(1.5 + s),
                closed_form(xa, v0, 1.6e-3, 0.3, s),
            );
        }
        // Re-anchored at the measured state after a fault: from it, toward
        // the target, with the retarget time constant.
        r.reanchor(4.0, 0.31, 4e-4);
        for s in [0.0, 0.2, 0.9] {
            close(
                "reanchor",
                r.at(4.0 + s),
                closed_form(0.31, 4e-4, 1.6e-3, 0.3, s),
            );
        }
    }

    #[test]
    fn a_take_over_starts_from_the_measured_state_toward_the_setpoint() {
        let mut r = Reference::new(CFG, 0.0);
        r.retarget(0.5, 1.2e-3);
        r.start_at(2.0, 0.4, 3e-4);
        for s in [0.0, 0.3, 1.4] {
            close(
                "start",
                r.at(2.0 + s),
                closed_form(0.4, 3e-4, 1.2e-3, 0.7, s),
            );
        }
        // Without a soft start the paper's ramp at the setpoint.
        let mut r = Reference::new(
            ReferenceConfig {
                soft_start_tau_s: 0.0,
                ..CFG
            },
            0.0,
        );
        r.start_at(2.0, 0.4, 3e-4);
        assert_eq!(r.at(3.0), (0.4 + 1e-3, 1e-3));
        // A governed start heads for the governed speed.
        let mut r = Reference::new(CFG, 0.0);
        r.govern(0.0, 6e-4, 0.05);
        r.start_at(2.0, 0.4, 3e-4);
        assert_eq!(r.target(), 6e-4);
        close(
            "governed start",
            r.at(2.5),
            closed_form(0.4, 3e-4, 6e-4, 0.7, 0.5),
        );
    }

    #[test]
    fn the_governor_deadband_edges() {
        let v_set = CFG.velocity_mps;
        let edge = v_set - GOVERNOR_DEADBAND_MPS;
        // A limit exactly one deadband below the target does not move it.
        let mut r = Reference::new(CFG, 0.0);
        r.govern(1.0, edge, 0.05);
        assert_eq!(r.target(), v_set, "moved at the deadband's edge");
        assert!(!r.is_governed());
        // Governed well below, then given back to exactly one deadband
        // below the setpoint: that is not "governed".
        r.govern(2.0, 5e-4, 0.05);
        assert!(r.is_governed());
        close("governed down", r.at(2.1), {
            let (xa, v0) = (r.at(2.0).0, r.at(2.0).1);
            closed_form(xa, v0, 5e-4, 0.05, 0.1)
        });
        // Up again by exactly one deadband: not a change worth a re-anchor.
        let before = r;
        r.govern(2.5, 5e-4 + GOVERNOR_DEADBAND_MPS, 0.05);
        same_path("a deadband's rise", &r, &before);
        r.govern(3.0, edge, 0.05);
        assert_eq!(r.target(), edge);
        assert!(
            !r.is_governed(),
            "a target within the deadband is the setpoint"
        );
        // A NaN limit (no estimate) lifts the governor: back to the setpoint.
        r.govern(4.0, f64::NAN, 0.05);
        assert_eq!(r.target(), v_set);
        // A negative limit stops the machine, never reverses it.
        r.govern(5.0, -1e-4, 0.05);
        assert_eq!(r.target(), 0.0);
        r.retarget(6.0, 2e-3);
        assert_eq!(r.target(), 0.0, "the setpoint waits for the ground");
        assert_eq!(r.setpoint(), 2e-3);
    }

    #[test]
    fn a_governor_with_nothing_to_limit_leaves_the_soft_start_alone() {
        let mut r = Reference::new(CFG, 0.0);
        let before = r;
        r.govern(0.2, f64::INFINITY, 0.05);
        r.govern(0.3, 5e-3, 0.05);
        same_path("a limit above the setpoint", &r, &before);
        close(
            "soft start",
            r.at(1.0),
            closed_form(0.0, 0.0, 1e-3, 0.7, 1.0),
        );
    }

    #[test]
    fn slip_moves_the_position_and_keeps_the_speed() {
        // On a soft start the speed stays on its exponential.
        let mut r = Reference::new(CFG, 0.0);
        let (_, v) = r.at(0.4);
        r.slip_to(0.4, 0.002);
        assert_eq!(r.at(0.4), (0.002, v));
        close(
            "after slip",
            r.at(0.9),
            closed_form(0.002, v, 1e-3, 0.7, 0.5),
        );
        // On the paper's ramp it stays at the setpoint.
        let mut r = Reference::new(
            ReferenceConfig {
                soft_start_tau_s: 0.0,
                ..CFG
            },
            0.0,
        );
        r.slip_to(3.0, 0.001);
        assert_eq!(r.at(4.0), (0.001 + 1e-3, 1e-3));
    }
}
