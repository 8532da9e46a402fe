//! The measurements behind docs/CONTROL.md: the grid survey, a seeded
//! sweep over the envelope, the printed law's stability limits, the loop
//! gain at equilibrium and the design margin in c1. They print tables and
//! assert nothing; the properties they show are asserted by
//! `tests/robustness.rs`.
//!
//! `cargo bench -p rt-controller --bench control_design [-- NAME...]`
//! (NAME: survey, envelope, limits, loop_gain, design_margin; none = all;
//! `COUNT=N` sets the envelope sweep's scenarios per law).

#![allow(clippy::unwrap_used, dead_code)] // a measurement tool; the harness is shared

use rt_controller::config::{Config, DEFAULT_TOML};
use rt_controller::setup::{loopback_config, program_config};
use shield_control::{Fault, LawKind};
use shield_plant::{LoadProfile, LoadRamp, LoadStep, PlantParams, XorShift64Star};
use shield_program::codes::LawName;
use shield_program::{ClosedLoop, ControllerProgram, LoopbackLink};

include!("../tests/support/scenarios.rs");
include!("../tests/support/old_profile.rs");

const LAWS: [LawKind; 2] = [LawKind::Backstepping, LawKind::PiFf];

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let want = |n: &str| args.is_empty() || args.iter().any(|a| a == n);
    if want("survey") {
        survey();
    }
    if want("envelope") {
        envelope_sweep();
    }
    if want("limits") {
        measured_limits_of_the_printed_law();
    }
    if want("loop_gain") {
        loop_gain_at_equilibrium();
    }
    if want("design_margin") {
        design_margin_in_c1();
    }
}

fn survey() {
    let law = std::env::var("LAW").map_or(LawKind::Backstepping, |s| {
        shield_program::codes::law_from_name(&s).unwrap()
    });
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

/// Measured stability limits of the printed law (docs/CONTROL.md §2).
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
