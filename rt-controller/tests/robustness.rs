#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! Issue 10 §2: the shipped 1 kHz profile holds every feasible case with
//! the load unknown to the controller, and runs thrust-limited (never
//! tripping) when the ground is too hard for the set speed. Both laws.
//!
//! Every run is the controller program the service executes, driven
//! through the loopback link like `simulate`: zero-order hold, N samples of
//! transport delay, the exact plant against a time-varying load F(t),
//! sensor noise and quantisation, and a controller model that differs from
//! the plant.

use rt_controller::config::{Config, DEFAULT_TOML};
use rt_controller::setup::{loopback_config, program_config};
use shield_control::{Fault, LawKind};
use shield_plant::{LoadProfile, LoadRamp, LoadStep, PlantParams};
use shield_program::codes::LawName;
use shield_program::{ClosedLoop, ControllerProgram, LoopbackLink};

fn assert_holds(sc: &Scenario, o: &Outcome) {
    assert_eq!(o.trips, 0, "{sc:?}\n{o:?}");
    assert!(
        o.max_e1_settled < 1e-6,
        "e1 {:.3e}: {sc:?}\n{o:?}",
        o.max_e1_settled
    );
}

include!("support/scenarios.rs");
include!("support/old_profile.rs");

const LAWS: [LawKind; 2] = [LawKind::Backstepping, LawKind::PiFf];

fn step_at(t_s: f64, delta_n: f64) -> LoadStep {
    LoadStep { t_s, delta_n }
}

/// +1.5 MN at 5 s on 6.5 MN at 0.5 mm/s (stays feasible: 11.2 MN needed).
fn plus_step(law: LawKind) -> Scenario {
    Scenario {
        steps: vec![step_at(5.0, 1.5e6)],
        duration_s: 15.0,
        ..Scenario::new(law, 6.5e6, 5e-4)
    }
}

#[test]
fn a_plus_1_5_mn_step_is_held() {
    for law in LAWS {
        let sc = plus_step(law);
        let o = run(&sc);
        eprintln!("{}: {o:?}", law.name());
        assert_holds(&sc, &o);
        assert_eq!(o.limited_s, 0.0, "feasible: never limited");
        // The estimate follows the face load (2 s after the step).
        assert!(
            o.max_f_hat_err < 5e3,
            "F_hat error {:.3e} N",
            o.max_f_hat_err
        );
    }
}

#[test]
fn a_minus_1_5_mn_step_is_held() {
    for law in LAWS {
        let sc = Scenario {
            steps: vec![step_at(5.0, -1.5e6)],
            duration_s: 15.0,
            ..Scenario::new(law, 5e6, 1.5e-3)
        };
        let o = run(&sc);
        assert_holds(&sc, &o);
    }
}

#[test]
fn a_minus_0_5_mn_per_s_ramp_is_held() {
    for law in LAWS {
        let sc = Scenario {
            ramps: vec![LoadRamp {
                t_s: 4.0,
                duration_s: 6.0,
                delta_n: -3e6,
            }],
            duration_s: 16.0,
            ..Scenario::new(law, 9e6, 5e-4)
        };
        let o = run(&sc);
        eprintln!("{}: {o:?}", law.name());
        assert_holds(&sc, &o);
    }
}

#[test]
fn starts_at_f_min_and_at_p_max_are_held() {
    for law in LAWS {
        for f_u0 in [1e5, 1.28e7] {
            for f in [4e6, 9e6] {
                let sc = Scenario {
                    f_u0,
                    duration_s: 12.0,
                    ..Scenario::new(law, f, 5e-4)
                };
                let o = run(&sc);
                eprintln!("{} F_u(0) {f_u0:.2e} F {f:.2e}: {o:?}", law.name());
                assert_holds(&sc, &o);
            }
        }
    }
}

/// 1.5 mm/s into 7.77 MN needs 14.6 MN > P_max: the machine advances
/// thrust-limited, never trips, and when the ground softens (-3 MN at
/// 10 s, 11.6 MN needed) it tracks 1.5 mm/s again without catching up the
/// distance it lost.
#[test]
fn an_infeasible_speed_runs_thrust_limited_and_recovers() {
    for law in LAWS {
        let sc = Scenario {
            steps: vec![step_at(10.0, -3e6)],
            duration_s: 20.0,
            ..Scenario::new(law, 7.77e6, 1.5e-3)
        };
        assert!(!feasible(7.77e6, 1.5e-3) && feasible(4.77e6, 1.5e-3));
        let o = run(&sc);
        eprintln!("{}: {o:?}", law.name());
        assert_eq!(o.trips, 0, "{o:?}");
        assert!(o.limited_before_events_s > 8.0, "{o:?}");
        assert!(o.max_e1_settled < 1e-6, "{o:?}");
        assert!((o.final_x2 - 1.5e-3).abs() < 1e-6, "{o:?}");
        // No catching up: the speed never overshoots the setpoint by more
        // than 1 % after the ground softened.
        assert!(o.max_x2_after_last_event < 1.01 * 1.5e-3, "{o:?}");
    }
}

/// A controller model that overestimates stiction (Fs x 1.35, vs x 1.39,
/// sigma2 x 1.39, Fc x 0.8) at 0.3 mm/s on 5.9 MN: 10.4 MN holds the
/// speed, but the model's static curve says 13.3 MN with the load estimate
/// of the first minute (its bristle state converges over about 50 s). The
/// machine advances on its setpoint: not thrust-limited once the start is
/// over (it was for 33 of 40 s when the flag judged F_hat + g(v) + sigma2 v).
#[test]
fn a_feasible_advance_under_an_overestimated_stiction_is_not_reported_limited() {
    for law in LAWS {
        let sc = Scenario {
            scale: [0.8, 1.35, 1.0, 1.0, 1.39, 1.39],
            f_u0: 1.12e7,
            duration_s: 40.0,
            ..Scenario::new(law, 5.9e6, 3.07e-4)
        };
        assert!(feasible(5.9e6, 3.07e-4));
        let o = run(&sc);
        eprintln!("{}: {o:?}", law.name());
        assert_holds(&sc, &o);
        assert!((o.final_x2 - 3.07e-4).abs() < 2e-6, "{o:?}");
        assert!(o.limited_s < 5.0, "limited {:.3} s: {o:?}", o.limited_s);
    }
}

/// Ground too hard to move at all (11 MN + the least friction > P_max):
/// push at the thrust bound, report it, never trip.
#[test]
fn ground_too_hard_to_move_pushes_at_the_bound_without_tripping() {
    for law in LAWS {
        let sc = Scenario {
            duration_s: 10.0,
            ..Scenario::new(law, 11e6, 5e-4)
        };
        let o = run(&sc);
        assert_eq!(o.trips, 0, "{o:?}");
        assert!(o.limited_s > 9.0, "{o:?}");
        assert!(o.final_f_u > 0.99 * 1.28e7, "{o:?}");
    }
}

/// The machine's friction higher than the controller's model at a speed the
/// ground does not allow (a campaign scenario beyond the shipped envelope:
/// model sigma2 x 0.56, Fs x 1.49, sigma1 x 1.39, so the model plans 3 MN
/// less viscous friction at 1.8 mm/s and the load observer's speed limit is
/// 1.25 mm/s where the machine makes 0.15 mm/s at P_max), on a stroke-only
/// machine with this VM's timing. The reference must follow what the machine
/// does at full thrust, not what the model says it could: with the reference
/// at the model's limit, |eta2| sat at 0.99 kb2 and a stall of the cycle took
/// it across (a barrier escape at 37 s). Both laws.
#[test]
fn friction_above_the_model_at_an_infeasible_speed_runs_limited_inside_the_barrier() {
    for law in LAWS {
        let sc = Scenario {
            scale: [0.704, 1.494, 0.906, 1.395, 0.561, 0.961],
            f_u0: 1.01e7,
            steps: vec![step_at(28.8, -1.01e6)],
            delay: 3,
            noise: (8.5e-7, 1.1e-6, 4.9e-6),
            derived: true,
            duration_s: 46.0,
            jitter: Some(shield_scenario::JitterSection {
                wake_median_us: 26.6,
                wake_p99_us: 221.0,
                stall_probability: 0.0026,
                stall_max_us: Some(1.9e4),
                late_probability: 0.00029,
                late_max_samples: 3,
                seed: 387_863_847,
            }),
            ..Scenario::new(law, 10.156e6, 1.83e-3)
        };
        assert!(!feasible(9.146e6, 1.83e-3));
        let o = run(&sc);
        eprintln!("{}: {o:?}", law.name());
        assert_eq!(o.trips, 0, "{o:?}");
        assert!(o.limited_s > 40.0, "{o:?}");
        if law == LawKind::Backstepping {
            assert!(
                o.max_eta2_ratio < 0.8,
                "|eta2|/kb2 {}: {o:?}",
                o.max_eta2_ratio
            );
        }
    }
}

#[test]
fn model_scales_0_7_and_1_3_are_held() {
    for law in LAWS {
        for scale in [0.7, 1.3] {
            let sc = Scenario {
                scale: [scale; 6],
                ..plus_step(law)
            };
            let o = run(&sc);
            eprintln!("{} scale {scale}: {o:?}", law.name());
            assert_holds(&sc, &o);
        }
    }
}

#[test]
fn three_samples_of_delay_are_held() {
    for law in LAWS {
        let sc = Scenario {
            delay: 3,
            ..plus_step(law)
        };
        let o = run(&sc);
        assert_holds(&sc, &o);
        let sc = Scenario {
            delay: 3,
            f_u0: 1e5,
            ..Scenario::new(law, 4e6, 5e-4)
        };
        let o = run(&sc);
        assert_holds(&sc, &o);
    }
}

/// A link fault mid-advance: the interlock holds, the law takes over again
/// bumplessly (observer running throughout), and tracks without a second trip.
#[test]
fn a_link_fault_mid_run_recovers_once() {
    for law in LAWS {
        let sc = Scenario {
            glitch_at_s: Some(6.0),
            duration_s: 14.0,
            ..Scenario::new(law, 6.5e6, 1e-3)
        };
        let o = run(&sc);
        eprintln!("{}: {o:?}", law.name());
        assert_eq!(o.trips, 1, "{o:?}");
        assert!(matches!(o.first_fault, Some((_, Fault::StaleMeasurement))));
        assert!(o.max_e1_settled < 1e-6, "{o:?}");
    }
}

/// Sensor noise and 1 um quantisation change the result (the harness
/// really feeds them) and the laws still hold.
#[test]
fn sensor_noise_changes_the_result_and_is_held() {
    for law in LAWS {
        let clean = run(&plus_step(law));
        let sc = plus_step(law).with_sensor_noise();
        let noisy = run(&sc);
        eprintln!(
            "{}: thrust TV {:.3e} -> {:.3e} N, settled e1 {:.2e} -> {:.2e} m, F_hat error {:.2e} -> {:.2e} N",
            law.name(),
            clean.f_u_tv,
            noisy.f_u_tv,
            clean.max_e1_settled,
            noisy.max_e1_settled,
            clean.max_f_hat_err,
            noisy.max_f_hat_err
        );
        assert!(noisy.f_u_tv > 2.0 * clean.f_u_tv);
        assert_ne!(noisy.max_e1_settled, clean.max_e1_settled);
        assert_holds(&sc, &noisy);
    }
}

/// The problem issue 10 measured: the old 1 kHz profile (printed law,
/// c3 = 10, soft start, no observer) leaves the barrier on loads that
/// differ from the start thrust. (Run through the controller program, with
/// the fault set's re-seeding and one dt per gap, it holds 4 of the 8 grid
/// cases, against 2 in the first release; the shipped profile holds all 8,
/// `feasible_grid_holds_for_both_laws`.)
#[test]
fn the_old_profile_does_not_hold_the_grid() {
    let mut held = vec![];
    let mut cases = 0;
    for f in [5e6, 6.5e6, 7.77e6, 9e6] {
        for v in [5e-4, 1e-3, 1.5e-3] {
            let paper_case = f == 7.77e6 && v == 1e-3;
            if !(feasible(f, v) || paper_case) {
                continue;
            }
            cases += 1;
            let mut cfg = old_profile();
            cfg.plant.params.earth_pressure_n = f;
            cfg.controller.reference.velocity_mps = v;
            let (ok, _, _) = sim_ok(&cfg, 1e-3, 1, 40.0);
            if ok {
                held.push((f, v));
            }
        }
    }
    eprintln!("old profile holds {} of {cases}: {held:?}", held.len());
    assert_eq!(cases, 8);
    assert!(held.len() <= cases / 2, "{held:?}");
    assert!(held.contains(&(7.77e6, 1e-3)), "the nominal case: {held:?}");
}

/// The grid: F in {5, 6.5, 7.77, 9} MN, v in {0.5, 1, 1.5} mm/s,
/// every case feasible by SPEC §7 plus the paper's own (7.77 MN at 1 mm/s
/// needs 98.2 % of P_max).
#[test]
fn feasible_grid_holds_for_both_laws() {
    for law in LAWS {
        let mut held = 0;
        let mut cases = 0;
        for f in [5e6, 6.5e6, 7.77e6, 9e6] {
            for v in [5e-4, 1e-3, 1.5e-3] {
                let paper_case = f == 7.77e6 && v == 1e-3;
                if !feasible(f, v) && !paper_case {
                    continue;
                }
                cases += 1;
                let sc = Scenario {
                    duration_s: 15.0,
                    ..Scenario::new(law, f, v)
                };
                let o = run(&sc);
                eprintln!(
                    "{:>13} F {:.2e} v {:.1e}: trips {} e1 {:.2e} eta2/kb2 {:.3} limited {:.2} s F_hat err {:.2e}",
                    law.name(),
                    f,
                    v,
                    o.trips,
                    o.max_e1_settled,
                    o.max_eta2_ratio,
                    o.limited_s,
                    o.max_f_hat_err
                );
                assert_holds(&sc, &o);
                held += 1;
            }
        }
        assert_eq!(cases, 8);
        assert_eq!(held, 8);
    }
}

/// This VM's timing (docs/PERFORMANCE.md §2, `rt-controller run` with the
/// emulator: wake p50 23-56 us, p99 76-214 us, p99.9 0.3-3.3 ms, max
/// 9-10 ms, 0.3-1.1 % of deadlines skipped) and rare late samples.
fn vm_jitter(seed: u64) -> shield_scenario::JitterSection {
    shield_scenario::JitterSection {
        wake_median_us: 40.0,
        wake_p99_us: 150.0,
        stall_probability: 0.003,
        stall_max_us: Some(1.0e4),
        late_probability: 0.001,
        late_max_samples: 1,
        seed,
    }
}

/// A harder tail than this VM shows: p99 400 us, a stall in 1 % of the
/// cycles up to 20 ms, 1 % of the samples up to 3 periods late.
fn heavy_jitter(seed: u64) -> shield_scenario::JitterSection {
    shield_scenario::JitterSection {
        wake_median_us: 60.0,
        wake_p99_us: 400.0,
        stall_probability: 0.01,
        stall_max_us: Some(2.0e4),
        late_probability: 0.01,
        late_max_samples: 3,
        seed,
    }
}

/// The +1.5 MN step with a real stroke sensor and `jitter`.
fn jittered(law: LawKind, jitter: shield_scenario::JitterSection) -> Scenario {
    Scenario {
        jitter: Some(jitter),
        ..plus_step(law).with_sensor_noise()
    }
}

fn assert_holds_in_range(sc: &Scenario, o: &Outcome) {
    assert_holds(sc, o);
    let (lo, hi) = o.f_u_range;
    assert!(
        lo.is_finite() && hi.is_finite() && lo >= 1e5 && hi <= 1.28e7,
        "thrust [{lo:.4e}, {hi:.4e}] N: {o:?}"
    );
}

#[test]
fn this_vms_timing_jitter_is_held_and_changes_the_result() {
    for law in LAWS {
        let clean = run(&plus_step(law).with_sensor_noise());
        let sc = jittered(law, vm_jitter(1));
        let started = std::time::Instant::now();
        let o = run(&sc);
        eprintln!(
            "{} VM jitter: trips {} settled e1 {:.3e} m (no jitter {:.3e}), thrust [{:.4e}, {:.4e}] N, skipped {} not fresh {} of {} ticks, {:.2} s wall",
            law.name(),
            o.trips,
            o.max_e1_settled,
            clean.max_e1_settled,
            o.f_u_range.0,
            o.f_u_range.1,
            o.skipped,
            o.not_fresh,
            (sc.duration_s / H) as u64,
            started.elapsed().as_secs_f64()
        );
        assert_holds_in_range(&sc, &o);
        // The jitter is there: deadlines skipped, samples missing.
        assert!(o.skipped > 20 && o.not_fresh > 5, "{o:?}");
        assert_ne!(o.f_u_tv.to_bits(), clean.f_u_tv.to_bits());
        assert_ne!(o.max_e1_settled.to_bits(), clean.max_e1_settled.to_bits());
    }
}

#[test]
fn a_heavy_tail_of_jitter_is_held() {
    for law in LAWS {
        let sc = jittered(law, heavy_jitter(3));
        let started = std::time::Instant::now();
        let o = run(&sc);
        eprintln!(
            "{} heavy jitter: trips {} settled e1 {:.3e} m, thrust [{:.4e}, {:.4e}] N, skipped {} not fresh {}, {:.2} s wall",
            law.name(),
            o.trips,
            o.max_e1_settled,
            o.f_u_range.0,
            o.f_u_range.1,
            o.skipped,
            o.not_fresh,
            started.elapsed().as_secs_f64()
        );
        assert_holds_in_range(&sc, &o);
        assert!(o.skipped > 200, "{o:?}");
    }
}

#[test]
fn jitter_is_a_function_of_its_seed() {
    let law = LawKind::Backstepping;
    let key = |o: &Outcome| {
        (
            o.f_u_tv.to_bits(),
            o.max_e1_settled.to_bits(),
            o.final_f_u.to_bits(),
            o.skipped,
            o.not_fresh,
        )
    };
    let a = run(&jittered(law, heavy_jitter(5)));
    let b = run(&jittered(law, heavy_jitter(5)));
    assert_eq!(key(&a), key(&b));
    let c = run(&jittered(law, heavy_jitter(6)));
    assert_ne!(key(&a), key(&c));
    // Independent of the sensor seed: the same jitter with other noise
    // skips the same deadlines.
    let mut other_noise = jittered(law, heavy_jitter(5));
    other_noise.seed = 77;
    assert_eq!(run(&other_noise).skipped, a.skipped);
}

/// A late sample is held over (the law runs on samples at their own
/// times): the machine does not leave its trajectory. At 1.5 mm/s the first
/// build judged each held cycle against the machine one period later and
/// counted v h = 1.5 um of tracking error the machine never had.
#[test]
fn late_samples_alone_are_not_a_tracking_error() {
    for law in LAWS {
        let sc = Scenario {
            duration_s: 12.0,
            jitter: Some(shield_scenario::JitterSection {
                late_probability: 0.005,
                late_max_samples: 2,
                ..shield_scenario::JitterSection::default()
            }),
            ..Scenario::new(law, 5e6, 1.5e-3)
        };
        let clean = run(&Scenario {
            jitter: None,
            ..sc.clone()
        });
        let o = run(&sc);
        eprintln!(
            "{} late samples: settled e1 {:.3e} m (on time {:.3e}), not fresh {}",
            law.name(),
            o.max_e1_settled,
            clean.max_e1_settled,
            o.not_fresh
        );
        assert!(o.not_fresh > 50, "{o:?}");
        assert_holds_in_range(&sc, &o);
        assert!(o.max_e1_settled < 2e-7, "{o:?}");
    }
}
