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

use rt_controller::setup::{loopback_config, program_config};
use shield_config::{Config, DEFAULT_TOML};
use shield_control::{Fault, LawKind};
use shield_plant::{LoadProfile, LoadRamp, LoadStep, PlantParams, XorShift64Star};
use shield_program::{ClosedLoop, ControllerProgram, Injected, Injection, LoopbackLink};

const H: f64 = 1e-3;

/// One run's conditions.
#[derive(Debug, Clone)]
struct Scenario {
    law: LawKind,
    /// F at t = 0 [N].
    f0: f64,
    /// Setpoint [m/s].
    v: f64,
    /// Thrust when the cycle starts [N].
    f_u0: f64,
    steps: Vec<LoadStep>,
    ramps: Vec<LoadRamp>,
    walk_n_per_sqrt_s: f64,
    /// Controller model = plant model * scale (fc, fs, sigma0, sigma1, sigma2, vs).
    scale: [f64; 6],
    delay: u32,
    /// x1 noise sd [m], x1 quantisation [m], x2 noise sd [m/s].
    noise: (f64, f64, f64),
    seed: u64,
    duration_s: f64,
    /// A stale-measurement fault reported by the link over [t, t + 0.1 s).
    glitch_at_s: Option<f64>,
}

impl Scenario {
    fn new(law: LawKind, f0: f64, v: f64) -> Self {
        Self {
            law,
            f0,
            v,
            f_u0: 7.77e6,
            steps: vec![],
            ramps: vec![],
            walk_n_per_sqrt_s: 0.0,
            scale: [1.0; 6],
            delay: 1,
            noise: (0.0, 0.0, 0.0),
            seed: 1,
            duration_s: 20.0,
            glitch_at_s: None,
        }
    }

    /// A real stroke sensor: 1 um quantisation, 0.3 um noise; a velocity
    /// signal with 20 um/s noise.
    fn with_sensor_noise(mut self) -> Self {
        self.noise = (3e-7, 1e-6, 2e-5);
        self
    }
}

/// What a run shows.
#[derive(Debug, Clone)]
struct Outcome {
    trips: u64,
    first_fault: Option<(f64, Fault)>,
    /// Largest true |e1| from 5 s after the start or the last load event.
    max_e1_settled: f64,
    max_eta2_ratio: f64,
    limited_s: f64,
    /// Largest |F_hat - F| over samples at least 2 s after any event [N].
    max_f_hat_err: f64,
    final_x2: f64,
    final_x1d_minus_x1: f64,
    f_u_tv: f64,
    /// Largest true x2 from 1 s after the last load event [m/s].
    max_x2_after_last_event: f64,
    final_f_u: f64,
    /// Time thrust-limited before the first load event [s].
    limited_before_events_s: f64,
}

fn config(sc: &Scenario) -> (Config, PlantParams, LoadProfile) {
    let mut cfg = Config::parse(DEFAULT_TOML, "default.toml").unwrap();
    cfg.plant.params.earth_pressure_n = sc.f0;
    let params = cfg.plant.params;
    let m = &mut cfg.controller.model;
    m.fc_n *= sc.scale[0];
    m.fs_n *= sc.scale[1];
    m.sigma0_n_per_m *= sc.scale[2];
    m.sigma1_n_s_per_m *= sc.scale[3];
    m.sigma2_n_s_per_m *= sc.scale[4];
    m.vs_mps *= sc.scale[5];
    if m.fs_n < m.fc_n {
        m.fs_n = m.fc_n;
    }
    cfg.controller.reference.velocity_mps = sc.v;
    cfg.controller.f_u0_n = sc.f_u0;
    cfg.controller.law = sc.law;
    cfg.cycle.delay_samples = sc.delay;
    let load =
        LoadProfile::new(sc.f0, &sc.steps, &sc.ramps, sc.walk_n_per_sqrt_s, sc.seed).unwrap();
    cfg.plant.load = load;
    cfg.emulator.noise_x1_m = sc.noise.0;
    cfg.emulator.quantization_x1_m = sc.noise.1;
    cfg.emulator.noise_x2_mps = sc.noise.2;
    cfg.emulator.noise_seed = sc.seed ^ 0xA5A5;
    (cfg, params, load)
}

/// The scenario on the controller program the service runs, through the
/// loopback link (load profile, sensors, delay and the glitch injected
/// there).
fn run(sc: &Scenario) -> Outcome {
    let (cfg, _params, load) = config(sc);
    let pc = program_config(&cfg, H);
    let lc = loopback_config(&cfg, H, sc.delay);
    let glitch: Vec<Injection> = sc
        .glitch_at_s
        .map(|g| Injection {
            from_tick: (g / H).round() as u64,
            ticks: (0.1 / H).round() as u64,
            what: Injected::Lost,
        })
        .into_iter()
        .collect();
    let mut cl = ClosedLoop::new(
        ControllerProgram::new(pc, lc.t0_ns),
        LoopbackLink::new(lc, &glitch),
    );
    let n = (sc.duration_s / H).round() as u64;
    let events: Vec<f64> = sc
        .steps
        .iter()
        .map(|s| s.t_s)
        .chain(sc.glitch_at_s)
        .chain(sc.ramps.iter().map(|r| r.t_s + r.duration_s))
        .collect();
    let settled_from = |t: f64| {
        let last = events
            .iter()
            .copied()
            .filter(|&e| e <= t)
            .fold(0.0f64, f64::max);
        t >= last + 5.0
    };
    let estimate_settled = |t: f64| {
        let last = events
            .iter()
            .copied()
            .chain(sc.ramps.iter().map(|r| r.t_s))
            .filter(|&e| e <= t)
            .fold(0.0f64, f64::max);
        t >= last + 2.0
    };
    let mut o = Outcome {
        trips: 0,
        first_fault: None,
        max_e1_settled: 0.0,
        max_eta2_ratio: 0.0,
        limited_s: 0.0,
        max_f_hat_err: 0.0,
        final_x2: 0.0,
        final_x1d_minus_x1: 0.0,
        f_u_tv: 0.0,
        max_x2_after_last_event: 0.0,
        final_f_u: 0.0,
        limited_before_events_s: 0.0,
    };
    let first_event = events.iter().copied().fold(f64::INFINITY, f64::min);
    let last_event = events.iter().copied().fold(0.0f64, f64::max);
    let mut prev_f = sc.f_u0;
    for k in 0..n {
        let lt = cl.tick(&[], false);
        let Some(out) = lt.step.and_then(|st| st.record.out) else {
            continue;
        };
        let t = k as f64 * H;
        let plant = lt.plant;
        if let Some(f) = out.fault
            && o.first_fault.is_none()
        {
            o.first_fault = Some((t, f));
        }
        o.f_u_tv += (out.f_u_n - prev_f).abs();
        prev_f = out.f_u_n;
        if out.load.thrust_limited {
            o.limited_s += H;
            if t < first_event {
                o.limited_before_events_s += H;
            }
        }
        if t > last_event + 1.0 {
            o.max_x2_after_last_event = o.max_x2_after_last_event.max(plant.x2);
        }
        o.final_f_u = out.f_u_n;
        if out.barrier_ratio.is_finite() {
            o.max_eta2_ratio = o.max_eta2_ratio.max(out.barrier_ratio);
        }
        if settled_from(t) {
            o.max_e1_settled = o.max_e1_settled.max((plant.x1 - out.x1d).abs());
        }
        if estimate_settled(t) && out.load.f_hat_n.is_finite() {
            o.max_f_hat_err = o.max_f_hat_err.max((out.load.f_hat_n - load.at(t)).abs());
        }
        if std::env::var("TRACE").is_ok() && k % 250 == 0 {
            eprintln!(
                "t {t:.3} x2 {:.4e} x2d {:.4e} e1 {:.3e} F {:.4e} F_hat {:.4e} v_lim {:.4e} f_u {:.4e} lim {} z {:.3e} zu {:.3e}",
                plant.x2,
                out.x2d,
                plant.x1 - out.x1d,
                load.at(t),
                out.load.f_hat_n,
                out.load.v_limit_mps,
                out.f_u_n,
                out.load.thrust_limited,
                plant.z,
                out.z_used
            );
        }
        o.final_x2 = plant.x2;
        o.final_x1d_minus_x1 = out.x1d - plant.x1;
    }
    o.trips = cl.program.controller().interlock().entries();
    o
}

/// F + g(v) + sigma2 v <= 0.98 P_max (SPEC §7), on the plant's friction.
fn feasible(f: f64, v: f64) -> bool {
    let p = PlantParams::PAPER;
    let need = p.thrust_needed(f, v);
    (1e5..=0.98 * 1.28e7).contains(&need)
}

fn assert_holds(sc: &Scenario, o: &Outcome) {
    assert_eq!(o.trips, 0, "{sc:?}\n{o:?}");
    assert!(
        o.max_e1_settled < 1e-6,
        "e1 {:.3e}: {sc:?}\n{o:?}",
        o.max_e1_settled
    );
}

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

#[test]
#[ignore = "survey for docs/CONTROL.md: cargo test --release --test robustness survey -- --ignored --nocapture"]
fn survey() {
    let law = match std::env::var("LAW").as_deref() {
        Ok("pi-ff") => LawKind::PiFf,
        _ => LawKind::Backstepping,
    };
    let f0: f64 = std::env::var("F0").map_or(7.77e6, |s| s.parse().unwrap());
    let v: f64 = std::env::var("V").map_or(1e-3, |s| s.parse().unwrap());
    let fu0: f64 = std::env::var("FU0").map_or(7.77e6, |s| s.parse().unwrap());
    let delay: u32 = std::env::var("DELAY").map_or(1, |s| s.parse().unwrap());
    let step: f64 = std::env::var("STEP").map_or(0.0, |s| s.parse().unwrap());
    let ramp: f64 = std::env::var("RAMP").map_or(0.0, |s| s.parse().unwrap());
    let scale: f64 = std::env::var("SCALE").map_or(1.0, |s| s.parse().unwrap());
    let noise = std::env::var("NOISE").is_ok();
    let mut sc = Scenario::new(law, f0, v);
    sc.f_u0 = fu0;
    sc.delay = delay;
    sc.scale = [scale; 6];
    if step != 0.0 {
        sc.steps.push(LoadStep {
            t_s: 5.0,
            delta_n: step,
        });
    }
    if ramp != 0.0 {
        sc.ramps.push(LoadRamp {
            t_s: 5.0,
            duration_s: 3.0,
            delta_n: ramp * 3.0,
        });
    }
    if noise {
        sc = sc.with_sensor_noise();
    }
    let o = run(&sc);
    eprintln!("{sc:?}\n{o:?}");
}

/// Random scenarios over the envelope (both laws); prints every
/// trip and the worst settled |e1| of the feasible ones.
#[test]
#[ignore = "envelope sweep for docs/CONTROL.md: COUNT=200 cargo test --release --test robustness envelope -- --ignored --nocapture"]
fn envelope_sweep() {
    let count: u64 = std::env::var("COUNT").map_or(100, |s| s.parse().unwrap());
    let mut rng = XorShift64Star::new(12345);
    let mut u = |lo: f64, hi: f64| lo + (hi - lo) * rng.next_unit_open0();
    let p = PlantParams::PAPER;
    for law in LAWS {
        let (mut trips, mut feasible_n, mut worst, mut worst_eta) = (0, 0, 0.0f64, 0.0f64);
        for i in 0..count {
            let f0 = u(4e6, 11e6);
            let v = [5e-4, 1e-3, 1.5e-3][(u(0.0, 3.0) as usize).min(2)];
            let step = u(-1.5e6, 1.5e6);
            let ramp = u(-0.5e6, 0.5e6);
            let mut sc = Scenario::new(law, f0, v);
            sc.f_u0 = u(1e5, 1.28e7);
            sc.delay = 1 + (u(0.0, 3.0) as u32).min(2);
            for s in &mut sc.scale {
                *s = u(0.7, 1.3);
            }
            sc.steps.push(LoadStep {
                t_s: 6.0,
                delta_n: step,
            });
            sc.ramps.push(LoadRamp {
                t_s: 12.0,
                duration_s: 2.0,
                delta_n: 2.0 * ramp,
            });
            sc.seed = i;
            sc.duration_s = 20.0;
            if u(0.0, 1.0) < 0.5 {
                sc = sc.with_sensor_noise();
            }
            let fs = [f0, f0 + step, f0 + step + 2.0 * ramp];
            let feas = fs.iter().all(|&f| feasible(f, v));
            let o = run(&sc);
            if feas {
                feasible_n += 1;
                worst = worst.max(o.max_e1_settled);
                worst_eta = worst_eta.max(o.max_eta2_ratio);
            }
            if o.trips > 0 || (feas && o.max_e1_settled >= 1e-6) {
                trips += u64::from(o.trips > 0);
                eprintln!(
                    "{} feasible {feas} need {:.3e}: {sc:?}\n  {o:?}",
                    law.name(),
                    p.thrust_needed(fs[0], v)
                );
            }
        }
        eprintln!(
            "{}: {count} scenarios, {feasible_n} feasible throughout, trips {trips}, worst settled |e1| {worst:.3e} m, worst eta2/kb2 {worst_eta:.3}",
            law.name()
        );
    }
}

/// The old 1 kHz profile: the printed law with c3 = 10 and the soft start,
/// no observer (what issue 10 measured).
fn old_profile() -> Config {
    let mut cfg = Config::parse(DEFAULT_TOML, "default.toml").unwrap();
    let g = &mut cfg.controller.gains;
    g.c1 = 100.0;
    g.c2 = 100.0;
    g.c3 = 10.0;
    g.filter_step = shield_control::FilterStep::Euler;
    g.theta2_max = f64::INFINITY;
    g.estimate_prior = shield_control::EstimatePrior::Zero;
    cfg.controller.load = shield_control::LoadObserverConfig::OFF;
    cfg
}

fn sim_ok(cfg: &Config, period: f64, delay: u32, duration: f64) -> (bool, f64, u64) {
    use rt_controller::sim::{SimSpec, simulate};
    let spec = SimSpec {
        duration_s: duration,
        period_s: period,
        delay_samples: delay,
        law: LawKind::Backstepping,
        record_interval_s: 1e-2,
    };
    let m = simulate(cfg, &spec, |_| {}).metrics;
    // A bounded limit cycle (the thrust chattering against the clamp)
    // tracks too; it is not a stable loop.
    let quiet = m.f_u_max_after_10s - m.f_u_min_after_10s < 1e-3 * m.f_u_final.abs();
    (
        m.safe_state_entries == 0 && m.max_abs_e1_after_10s < 1e-6 && quiet,
        m.max_abs_e1_after_10s,
        m.safe_state_entries,
    )
}

/// Measured stability limits of the printed law (docs/CONTROL.md §2).
#[test]
#[ignore = "measurement for docs/CONTROL.md: cargo test --release --test robustness limits -- --ignored --nocapture"]
fn measured_limits_of_the_printed_law() {
    let paper = Config::parse(shield_config::PAPER_TOML, "paper.toml").unwrap();
    for aw in [false, true] {
        let mut cfg = paper.clone();
        cfg.controller.gains.anti_windup = aw;
        for delay in [0u32, 1] {
            for us in [
                20.0, 22.0, 25.0, 27.0, 28.0, 29.0, 30.0, 33.0, 40.0, 50.0, 52.0, 53.0, 55.0, 58.0,
                60.0,
            ] {
                let (ok, e1, trips) = sim_ok(&cfg, us * 1e-6, delay, 20.0);
                eprintln!(
                    "paper anti_windup {aw} delay {delay} h {us} us: {} (e1 {e1:.2e}, safe entries {trips})",
                    if ok { "ok" } else { "FAIL" }
                );
            }
        }
    }
    let old = old_profile();
    for delay in [0u32, 1, 2, 3] {
        for c3 in [5.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0] {
            let mut cfg = old.clone();
            cfg.controller.gains.c3 = c3;
            let (ok, e1, trips) = sim_ok(&cfg, 1e-3, delay, 40.0);
            eprintln!(
                "old 1 kHz profile delay {delay} c3 {c3} (c3 h {:.3}): {} (e1 {e1:.2e}, safe entries {trips})",
                c3 * 1e-3,
                if ok { "ok" } else { "FAIL" }
            );
        }
    }
}

#[test]
#[ignore = "diagnostic"]
fn loop_gain_at_equilibrium() {
    use rt_controller::sim::{SimSpec, simulate};
    let mut cfg = Config::parse(shield_config::PAPER_TOML, "paper.toml").unwrap();
    cfg.controller.gains.anti_windup = true;
    for (h, d) in [(2e-5, 0u32), (4e-5, 1)] {
        let spec = SimSpec {
            duration_s: 20.0,
            period_s: h,
            delay_samples: d,
            law: LawKind::Backstepping,
            record_interval_s: 1e-2,
        };
        let r = simulate(&cfg, &spec, |_| {});
        let last = r.rows.last().unwrap();
        let st = last.out.state;
        let mut law = shield_control::Backstepping::new(
            cfg.controller.gains,
            cfg.controller.model,
            shield_control::InputFilter::Filtered,
            7.77e6,
        );
        law.set_state(st);
        let (x1, x2, z) = (last.plant.x1, last.plant.x2, last.out.z_used);
        let dx = 1e-9;
        let a = law
            .evaluate(x1, x2 + dx, z, last.out.x1d, last.out.x2d)
            .0
            .alpha2;
        let b = law
            .evaluate(x1, x2 - dx, z, last.out.x1d, last.out.x2d)
            .0
            .alpha2;
        let l = -(a - b) / (2.0 * dx) / 4.1e9;
        let m = r.metrics;
        eprintln!(
            "h {h} d {d}: theta2 {:.1} eta2 {:.3e} L {l:.2}; F_u after 10 s in [{:.4e}, {:.4e}], TV {:.3e}",
            st.theta2,
            last.out.signals.eta2,
            m.f_u_min_after_10s,
            m.f_u_max_after_10s,
            m.total_variation_f_u
        );
    }
}

/// The analysis predicts the design loop at delay 3 stable for c1' = 200
/// (rho 0.997) and unstable for c1' = 300 (rho 1.013): checked here.
#[test]
#[ignore = "measurement for docs/CONTROL.md: cargo test --release --test robustness design_margin -- --ignored --nocapture"]
fn design_margin_in_c1() {
    for c1p in [150.0, 200.0, 230.0, 260.0, 300.0] {
        for delay in [1u32, 3] {
            let mut cfg = Config::parse(DEFAULT_TOML, "default.toml").unwrap();
            cfg.controller.gains.c1 = c1p - 1.0 / (2.0 * 0.3 * 0.3);
            let (ok, e1, trips) = sim_ok(&cfg, 1e-3, delay, 20.0);
            eprintln!(
                "design c1' {c1p} delay {delay}: {} (e1 {e1:.2e}, safe entries {trips})",
                if ok { "ok" } else { "FAIL" }
            );
        }
    }
}
