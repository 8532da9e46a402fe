#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The checks of the paper reproduction (SPEC §3-5), run through the same
//! `simulate` code path the command line uses.

use rt_controller::config::{Config, PAPER_TOML};
use rt_controller::sim::{SimSpec, simulate};
use shield_control::LawKind;

fn paper() -> Config {
    Config::parse(PAPER_TOML, "paper.toml").unwrap()
}

fn run(
    cfg: &Config,
    duration_s: f64,
    period_s: f64,
    delay: u32,
    law: LawKind,
) -> rt_controller::sim::SimResult {
    let spec = SimSpec {
        duration_s,
        period_s,
        delay_samples: delay,
        law,
        ..SimSpec::from_config(cfg)
    };
    simulate(cfg, &spec, |_| {})
}

#[test]
fn paper_case_at_20us_matches_figures_5_to_7() {
    let r = run(&paper(), 60.0, 2e-5, 0, LawKind::Backstepping);
    let m = r.metrics;
    assert!(
        (m.f_u_final - 1.2569e7).abs() <= 0.002 * 1.2569e7,
        "F_u final {}",
        m.f_u_final
    );
    // SPEC §3: about 3.8e-7 m (a constant lag) and about 1e-10 m/s. Measured
    // over these 60 s: 3.68e-7 m and 1.7e-11 m/s (over 300 s, 3.81e-7 m and
    // 9.1e-11 m/s, docs/REPRODUCTION.md).
    assert!(
        (3.4e-7..=4.0e-7).contains(&m.max_abs_e1_after_10s),
        "e1 {}",
        m.max_abs_e1_after_10s
    );
    assert!(
        (0.75..=0.9).contains(&m.max_abs_eta2_over_kb2),
        "eta2 {}",
        m.max_abs_eta2_over_kb2
    );
    assert!(
        m.max_abs_e2_after_10s < 2e-10,
        "e2 {}",
        m.max_abs_e2_after_10s
    );
    assert!(
        (2.0..=3.0).contains(&m.settle_time_f_u_1pct_s),
        "settle 1 % {}",
        m.settle_time_f_u_1pct_s
    );
    assert!(
        (5.0..=6.5).contains(&m.settle_time_f_u_0p1pct_s),
        "settle 0.1 % {}",
        m.settle_time_f_u_0p1pct_s
    );
    // Only the start transient leaves the range (fractions of a millisecond).
    assert!(
        m.time_f_u_outside_s > 0.0 && m.time_f_u_outside_s < 1e-3,
        "{}",
        m.time_f_u_outside_s
    );
    assert_eq!(m.safe_state_entries, 0);
}

#[test]
fn printed_gains_fail_at_1khz_and_the_interlock_keeps_thrust_in_range() {
    let cfg = paper();
    let r = run(&cfg, 60.0, 1e-3, 1, LawKind::Backstepping);
    let m = r.metrics;
    assert!(
        m.safe_state_entries > 0 || m.time_eta2_outside_s > 0.0,
        "failure must be visible"
    );
    let p_max = cfg.controller.interlock.p_max_n;
    for row in &r.rows {
        assert!(
            row.out.f_u_n.is_finite() && row.out.f_u_n > 0.0 && row.out.f_u_n <= p_max,
            "{}",
            row.out.f_u_n
        );
    }
    assert!(m.f_u_actuated_min > 0.0 && m.f_u_actuated_max <= p_max);
}

#[test]
fn the_1khz_profile_works_for_300s_with_one_sample_of_delay() {
    let cfg = Config::embedded_default();
    let r = run(&cfg, 300.0, 1e-3, 1, LawKind::Backstepping);
    let m = r.metrics;
    assert_eq!(m.time_f_u_outside_s, 0.0);
    assert_eq!(m.time_eta2_outside_s, 0.0);
    assert!(m.max_abs_eta2_over_kb2 < 1.0);
    assert!(m.max_abs_e1_after_10s <= 1e-6, "{}", m.max_abs_e1_after_10s);
    assert_eq!(m.safe_state_entries, 0);
}

#[test]
fn pi_ff_baseline_tracks_to_1e_8() {
    let cfg = Config::embedded_default();
    let r = run(&cfg, 60.0, 1e-3, 1, LawKind::PiFf);
    assert!(
        r.metrics.max_abs_e1_after_10s <= 1e-8,
        "{}",
        r.metrics.max_abs_e1_after_10s
    );
    assert_eq!(r.metrics.time_f_u_outside_s, 0.0);
}

#[test]
fn other_earth_pressure_and_speed_give_the_physical_steady_thrust() {
    // Feasible cases: F + Fc + sigma2 v must stay below P_max = 1.28e7 N.
    for (pressure, v) in [(5.0e6, 1.5e-3), (6.0e6, 1e-3), (9.0e6, 0.5e-3)] {
        // A machine at rest holds the face with a thrust equal to the earth
        // pressure; the start thrust of a consistent copy changes with it.
        let text = shield_config::DEFAULT_TOML
            .replace(
                "earth_pressure_n = 7.77e6",
                &format!("earth_pressure_n = {pressure:e}"),
            )
            .replace("f_u0_n = 7.77e6", &format!("f_u0_n = {pressure:e}"))
            .replace("velocity_mps = 0.001 ", &format!("velocity_mps = {v:e} "));
        let cfg = Config::parse(&text, "variant.toml").unwrap();
        assert_eq!(cfg.plant.params.earth_pressure_n, pressure);
        assert_eq!(cfg.controller.reference.velocity_mps, v);
        let p = cfg.plant.params;
        let expect = p.earth_pressure_n + p.g(v) + p.sigma2_n_s_per_m * v;
        for law in [LawKind::Backstepping, LawKind::PiFf] {
            let r = run(&cfg, 30.0, 1e-3, 1, law);
            assert_eq!(r.metrics.safe_state_entries, 0);
            let f = r.metrics.f_u_final;
            assert!(
                (f - expect).abs() <= 1e-3 * expect,
                "{law:?} F={pressure} v={v}: F_u {f} expected {expect}"
            );
        }
    }
}

#[test]
fn truth_observer_and_zero_friction_state_agree() {
    use shield_control::FrictionSource;
    let mut finals = Vec::new();
    for src in [
        FrictionSource::Truth,
        FrictionSource::Observer,
        FrictionSource::Zero,
    ] {
        let mut cfg = paper();
        cfg.controller.friction = src;
        finals.push(
            run(&cfg, 12.0, 2e-5, 0, LawKind::Backstepping)
                .metrics
                .f_u_final,
        );
    }
    for f in &finals {
        assert!((f - finals[0]).abs() <= 1e-6 * finals[0], "{finals:?}");
    }
}
