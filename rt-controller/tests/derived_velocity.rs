#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
#![allow(dead_code)] // the shared harness has more than these tests use
//! Stroke-only machines (`sensors.velocity = "derived"`): the controller
//! program the service runs, through the loopback link, with the velocity
//! estimated from a 1 um stroke sensor with 0.3 um noise. The loopback
//! sends x2 = NaN, so every run proves the measurement's x2 is unused.
//! Both laws; the bound on |e1| is the one of `tests/robustness.rs`.

use rt_controller::config::{Config, DEFAULT_TOML};
use rt_controller::setup::{loopback_config, program_config};
use shield_control::{Fault, LawKind, VelocitySource};
use shield_plant::{LoadProfile, LoadRamp, LoadStep, PlantParams};
use shield_program::codes::LawName;
use shield_program::{ClosedLoop, ControllerProgram, Injected, Injection, LoopbackLink};

include!("support/scenarios.rs");

const LAWS: [LawKind; 2] = [LawKind::Backstepping, LawKind::PiFf];

/// A stroke-only machine with a real stroke sensor.
fn stroke_only(sc: Scenario) -> Scenario {
    Scenario {
        derived: true,
        ..sc.with_sensor_noise()
    }
}

fn check(name: &str, sc: &Scenario, o: &Outcome) {
    eprintln!(
        "{name} {}: trips {} settled max |e1| {:.2e} m, eta2/kb2 {:.3}, x2 error rms {:.2e} max {:.2e} m/s, thrust TV {:.2e} N, F_hat error 2 s after events {:.2e} N",
        sc.law.name(),
        o.trips,
        o.max_e1_settled,
        o.max_eta2_ratio,
        o.x2_err_rms,
        o.x2_err_max,
        o.f_u_tv,
        o.max_f_hat_err
    );
    assert_eq!(o.trips, 0, "{sc:?}\n{o:?}");
    assert!(
        o.max_e1_settled < 1e-6,
        "e1 {:.3e}: {sc:?}\n{o:?}",
        o.max_e1_settled
    );
    assert!(o.final_f_u.is_finite() && o.final_f_u > 0.0 && o.final_f_u <= 1.28e7);
}

#[test]
fn the_nominal_case_holds() {
    for law in LAWS {
        let sc = stroke_only(Scenario {
            duration_s: 15.0,
            ..Scenario::new(law, 7.77e6, 1e-3)
        });
        check("nominal", &sc, &run(&sc));
    }
}

fn plus_step(law: LawKind, delay: u32) -> Scenario {
    stroke_only(Scenario {
        steps: vec![LoadStep {
            t_s: 5.0,
            delta_n: 1.5e6,
        }],
        duration_s: 15.0,
        delay,
        ..Scenario::new(law, 6.5e6, 5e-4)
    })
}

#[test]
fn a_plus_1_5_mn_step_is_held_at_1_to_3_samples_of_delay() {
    for law in LAWS {
        for delay in 1..=3 {
            let sc = plus_step(law, delay);
            check(&format!("+1.5 MN step, delay {delay}"), &sc, &run(&sc));
        }
    }
}

#[test]
fn a_minus_0_5_mn_per_s_ramp_is_held() {
    for law in LAWS {
        let sc = stroke_only(Scenario {
            ramps: vec![LoadRamp {
                t_s: 4.0,
                duration_s: 6.0,
                delta_n: -3e6,
            }],
            duration_s: 16.0,
            ..Scenario::new(law, 9e6, 5e-4)
        });
        check("-0.5 MN/s ramp", &sc, &run(&sc));
    }
}

#[test]
fn starts_at_f_min_and_at_p_max_are_held() {
    for law in LAWS {
        for f_u0 in [1e5, 1.28e7] {
            for f in [4e6, 9e6] {
                let sc = stroke_only(Scenario {
                    f_u0,
                    duration_s: 12.0,
                    ..Scenario::new(law, f, 5e-4)
                });
                check(
                    &format!("start F_u(0) {f_u0:.2e} F {f:.2e}"),
                    &sc,
                    &run(&sc),
                );
            }
        }
    }
}

/// The controller's friction model 30 % off (all six parameters), with the
/// +1.5 MN step: the estimator's model (J2n, the bristle force) is wrong
/// too, and its load state absorbs the difference.
#[test]
fn model_scales_0_7_and_1_3_are_held() {
    for law in LAWS {
        for scale in [0.7, 1.3] {
            let sc = Scenario {
                scale: [scale; 6],
                ..plus_step(law, 1)
            };
            check(&format!("model scale {scale}"), &sc, &run(&sc));
        }
    }
}

/// The machine really stops (the ground turns too hard for any thrust):
/// the stroke sensor then repeats its reading like a frozen one, but the
/// estimate settles at zero before it predicts `frozen_distance_m` of
/// travel: no fault (SPEC §7: thrust-limited, never a trip).
#[test]
fn a_machine_that_stops_is_not_a_frozen_sensor() {
    for law in LAWS {
        for v in [5e-4, 1e-3] {
            let sc = stroke_only(Scenario {
                steps: vec![LoadStep {
                    t_s: 5.0,
                    delta_n: 5e6,
                }],
                duration_s: 10.0,
                ..Scenario::new(law, 6.5e6, v)
            });
            let o = run(&sc);
            eprintln!(
                "stop from {v:.1e} m/s {}: trips {} final x2 {:.2e}",
                law.name(),
                o.trips,
                o.final_x2
            );
            assert_eq!(o.trips, 0, "{o:?}");
        }
    }
}

fn derived_config() -> Config {
    let mut c = Config::parse(DEFAULT_TOML, "default.toml").unwrap();
    c.controller.velocity = VelocitySource::Derived;
    c.emulator.quantization_x1_m = 1e-6;
    c.emulator.noise_x1_m = 3e-7;
    c
}

fn closed_loop(c: &Config, injections: &[Injection]) -> ClosedLoop {
    let h = c.cycle.period_s;
    let pc = program_config(c, h);
    let lc = loopback_config(c, h, c.cycle.delay_samples);
    assert!(lc.sensors.stroke_only, "derived: the loopback sends no x2");
    ClosedLoop::new(
        ControllerProgram::new(pc, lc.t0_ns),
        LoopbackLink::new(lc, injections),
    )
}

/// The first fault and the tick it was engaged at.
fn first_fault(cl: &mut ClosedLoop, n: u64) -> Option<(u64, Fault)> {
    (0..n).find_map(|k| {
        let lt = cl.tick(&[], false);
        let st = lt.step?;
        // Never a velocity (NaN, or +inf where injected).
        assert!(!st.record.measurement.x2_mps.is_finite() || st.record.measurement.seq == 0);
        assert!(st.command.f_u_n.is_finite() && st.command.f_u_n > 0.0);
        st.record.out.and_then(|o| o.fault).map(|f| (k, f))
    })
}

/// x2 = NaN on every sample, and +inf over a window: nothing faults.
#[test]
fn the_measured_velocity_is_never_read() {
    let c = derived_config();
    let inf = Injection {
        from_tick: 5000,
        ticks: 1000,
        what: Injected::InfX2,
    };
    let mut cl = closed_loop(&c, &[inf]);
    assert_eq!(first_fault(&mut cl, 10_000), None);
    let out = cl.tick(&[], false).step.unwrap().record.out.unwrap();
    assert!(out.law_active && out.x2_used.is_finite(), "{out:?}");
    assert!((out.x2_used - 1e-3).abs() < 2e-5, "{out:?}");
}

/// The stroke sensor freezes while the machine advances: the estimate
/// still says the machine moves, and the repeated x1 is caught once it has
/// predicted `sensors.frozen_distance_m` (20 um) of travel over the
/// repeats: about 20 ms at 1 mm/s, 45 ms at 0.5 mm/s. (The estimate follows
/// the sensor: over a freeze it predicts about 2 v / omega in all, 67 um
/// at 1 mm/s, so a freeze below about omega D / 2 = 0.3 mm/s is not told
/// from a machine that stopped.)
#[test]
fn a_frozen_stroke_sensor_is_caught() {
    for v in [1e-3, 5e-4] {
        let mut c = derived_config();
        c.controller.reference.velocity_mps = v;
        for what in [Injected::FrozenX1, Injected::FrozenBoth] {
            let at = 8000;
            let frozen = Injection {
                from_tick: at,
                ticks: 2000,
                what,
            };
            let mut cl = closed_loop(&c, &[frozen]);
            let (k, f) = first_fault(&mut cl, 12_000).expect("caught");
            eprintln!("{what:?} at {v:.1e} m/s: caught after {} ms", k - at);
            assert_eq!(f, Fault::InconsistentMeasurement);
            assert!(k >= at && k < at + 100, "tick {k}");
        }
    }
}

/// The tuning sweep of docs/CONTROL.md §5 (prints its table): every
/// bandwidth from 10 to 200 rad/s holds the nominal case and the +1.5 MN
/// step, and the estimate's noise grows with the bandwidth.
#[test]
fn bandwidth_sweep() {
    for law in LAWS {
        let mut rms_prev = 0.0;
        for w in [10.0, 20.0, 30.0, 50.0, 100.0, 200.0] {
            let nominal = stroke_only(Scenario {
                duration_s: 15.0,
                estimator_bandwidth: Some(w),
                ..Scenario::new(law, 7.77e6, 1e-3)
            });
            let step = Scenario {
                estimator_bandwidth: Some(w),
                ..plus_step(law, 1)
            };
            let (a, b) = (run(&nominal), run(&step));
            eprintln!(
                "{} omega {w:>5}: nominal x2 err rms {:.2e} max {:.2e} m/s, e1 {:.2e} m, TV {:.2e} N | step: trips {} e1 {:.2e} m, eta2/kb2 {:.3}, x2 err max {:.2e}, TV {:.2e} N",
                law.name(),
                a.x2_err_rms,
                a.x2_err_max,
                a.max_e1_settled,
                a.f_u_tv,
                b.trips,
                b.max_e1_settled,
                b.max_eta2_ratio,
                b.x2_err_max,
                b.f_u_tv
            );
            check("sweep nominal", &nominal, &a);
            check("sweep step", &step, &b);
            assert!(a.x2_err_rms > rms_prev, "omega {w}: {a:?}");
            rms_prev = a.x2_err_rms;
        }
    }
}

/// A stroke reading that jumps: by more than `safety.max_jump_m` (5 mm) it
/// is an implausible jump against the estimate's prediction; by 1 mm
/// (below it, above `safety.consistency_limit_m`) the model's prediction
/// residual catches it at once.
#[test]
fn a_jumping_stroke_sensor_is_caught() {
    let c = derived_config();
    for (offset_m, fault) in [
        (1e-2, Fault::MeasurementJump),
        (1e-3, Fault::InconsistentMeasurement),
    ] {
        let at = 6000;
        let jump = Injection {
            from_tick: at,
            ticks: 1000,
            what: Injected::JumpX1 { offset_m },
        };
        let mut cl = closed_loop(&c, &[jump]);
        let (k, f) = first_fault(&mut cl, 8000).expect("caught");
        assert_eq!((k, f), (at, fault), "offset {offset_m}");
    }
}
