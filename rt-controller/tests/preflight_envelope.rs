#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! Issue 10 §4: the preflight checks the configured law over the envelope,
//! not only on the nominal `[plant]`. The shipped profile passes; the first
//! release's 1 kHz profile (printed law, c3 = 10, soft start, no observer)
//! passes the nominal case and is refused by the envelope, naming the first
//! scenario that trips, and the named scenario, regenerated alone, trips
//! again when simulated.

use rt_controller::config::Config;
use rt_controller::preflight::{envelope_of, preflight, preflight_envelope};
use rt_controller::scenario::apply;
use rt_controller::scenario::simulate_scenario;
use rt_controller::sim::SimSpec;
use shield_control::LawKind;
use shield_scenario::envelope::Envelope;

include!("support/old_profile.rs");

#[test]
fn the_shipped_profile_passes_the_envelope() {
    let cfg = Config::embedded_default();
    let (env, src) = envelope_of(&cfg, None).unwrap().unwrap();
    let v = preflight_envelope(&cfg, env, src, None).unwrap();
    eprintln!("{v:?}");
    assert_eq!(v.count, 32);
    assert!(v.feasible > 0 && v.feasible < v.count, "both kinds drawn");
    assert!(v.refused.is_none(), "{:?}", v.refused);
    assert!(v.worst_e1_settled_m < cfg.simulate.preflight_max_abs_e1_m);
}

/// The shipped envelope states no start-thrust range: it draws from the
/// machine's own [f_min, P_max], so a site with another P_max starts. (It
/// stated the default's [1e5, 1.28e7] N, and a machine of 10 MN was refused
/// by the preflight of its own valid configuration: "start.f_u0_n =
/// 1.26483e7: must be in [1e5, 1e7]".)
#[test]
fn the_shipped_envelope_fits_a_machine_of_another_p_max() {
    let text = rt_controller::config::DEFAULT_TOML;
    assert!(text.contains("p_max_n = 1.28e7"));
    for p_max in ["1.0e7", "2.0e7"] {
        let cfg = Config::parse(
            &text.replace("p_max_n = 1.28e7", &format!("p_max_n = {p_max}")),
            "machine.toml",
        )
        .unwrap();
        let il = cfg.controller.interlock;
        assert_eq!(il.p_max_n, p_max.parse::<f64>().unwrap());
        let (env, src) = envelope_of(&cfg, None).unwrap().unwrap();
        let starts: Vec<f64> = (0..32)
            .map(|i| {
                env.clone()
                    .fit_to_machine(il.f_min_n, il.p_max_n, cfg.velocity_max_mps)
                    .sample(cfg.simulate.preflight_seed, i)
                    .start
                    .and_then(|s| s.f_u0_n)
                    .unwrap()
            })
            .collect();
        assert!(
            starts.iter().all(|&f| f >= il.f_min_n && f <= il.p_max_n),
            "{p_max}: {starts:?}"
        );
        assert!(
            starts.iter().any(|&f| f > 0.9 * il.p_max_n),
            "{p_max}: the range is the machine's, up to its P_max: {starts:?}"
        );
        let v = preflight_envelope(&cfg, env, src, None).unwrap();
        eprintln!("P_max {p_max}: {v:?}");
        assert!(v.refused.is_none(), "P_max {p_max}: {:?}", v.refused);
    }
}

/// Likewise a site whose operators may command at most 1 mm/s: the shipped
/// setpoints (0.5-1.5 mm/s) end at its V_max instead of refusing the start
/// ("reference.velocity_mps = 0.0011897: must be in [0, 0.001]").
#[test]
fn the_shipped_envelope_fits_a_machine_of_a_lower_v_max() {
    let text = rt_controller::config::DEFAULT_TOML;
    let key = "velocity_max_mps = 0.005 ";
    assert!(text.contains(key));
    let cfg = Config::parse(
        &text.replace(key, "velocity_max_mps = 0.001 "),
        "machine.toml",
    )
    .unwrap();
    assert_eq!(cfg.velocity_max_mps, 1e-3);
    let (env, src) = envelope_of(&cfg, None).unwrap().unwrap();
    let v = preflight_envelope(&cfg, env, src, None).unwrap();
    assert!(v.refused.is_none(), "{:?}", v.refused);
}

#[test]
fn the_old_profile_passes_nominal_and_is_refused_by_the_envelope() {
    let cfg = old_profile();
    assert!(preflight(&cfg).accepted(), "the nominal case alone passes");
    let (env, src) = envelope_of(&cfg, None).unwrap().unwrap();
    let v = preflight_envelope(&cfg, env, src, None).unwrap();
    let r = v.refused.expect("refused by the envelope");
    eprintln!("scenario {}: {:?}\n{}", r.index, r.reasons, r.reproduce);
    assert!(r.reasons.iter().any(|x| x.contains("safe state")), "{r:?}");
    assert!(
        r.reproduce.contains(&format!("--index {} ", r.index))
            && r.reproduce.contains("--seed 1 ")
            && r.reproduce.contains("--duration 20 ")
            && r.reproduce.contains("--law backstepping"),
        "{}",
        r.reproduce
    );
    // The reproduce command's two steps, in-process: the scenario drawn
    // alone, applied and simulated, trips again.
    let mut env = Envelope::embedded_default();
    env.duration_s = 20.0;
    let s = env.sample(1, r.index);
    let s = shield_scenario::Scenario::parse(&s.to_toml(), "scenario.toml").unwrap();
    let a = apply(&cfg, &s, "scenario.toml").unwrap();
    let spec = SimSpec {
        law: LawKind::Backstepping,
        ..a.spec()
    };
    let run = simulate_scenario(&a, &spec, |_| {});
    assert!(run.metrics.safe_state_entries > 0, "{:?}", run.first_fault);
    // No scenario before it trips: it is the first.
    for i in 0..r.index {
        let a = apply(&cfg, &env.sample(1, i), "s").unwrap();
        let run = simulate_scenario(
            &a,
            &SimSpec {
                law: LawKind::Backstepping,
                ..a.spec()
            },
            |_| {},
        );
        assert_eq!(
            run.metrics.safe_state_entries, 0,
            "scenario {i} tripped before {}",
            r.index
        );
    }
}

#[test]
fn the_envelope_check_can_be_turned_off_and_a_bad_path_names_the_key_file() {
    let mut cfg = Config::embedded_default();
    cfg.simulate.preflight_envelope = "off".into();
    assert!(envelope_of(&cfg, None).unwrap().is_none());
    cfg.simulate.preflight_envelope = "missing-envelope.toml".into();
    let e = envelope_of(
        &cfg,
        Some(std::path::Path::new("/etc/shield-plc/controller.toml")),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("/etc/shield-plc/missing-envelope.toml"), "{e}");
}
