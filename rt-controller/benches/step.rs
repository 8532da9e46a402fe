//! `cargo bench -p rt-controller --bench step`: the cost of the pure core.
//!
//! * `step/<law>`: one `ControllerProgram::step` (link supervision,
//!   validation, observers, law, interlock: the whole decision of a cycle)
//!   of a *warm* program: the closed loop of `simulate` (embedded 1 kHz
//!   profile, the loopback link, one sample of delay) runs for 3 s, the
//!   program is snapshotted and the next 1000 ticks and measurements it is
//!   fed are recorded. The bench replays those from the snapshot (restoring
//!   it every 1000 steps), so every timed step sees the state and inputs of
//!   a real run at t = 3..4 s.
//! * `plant/advance_1ms`: one 1 ms plant interval (the other half of a
//!   simulated tick), for context.
//! * `tick/<case>`: one `ClosedLoop::tick` (program step, the loopback's
//!   plant integration over the period, sensor model, delay lines) of the
//!   default config in steady state: the loop runs for 3 s, is snapshotted,
//!   and each timed tick continues from the snapshot (restored, untimed,
//!   every 1000 ticks, so every tick lies in t = 3..4 s). Cases: the
//!   constant load with ideal sensors (`constant`), and a load profile with
//!   steps, a ramp and a random walk plus sensor noise and quantisation
//!   (`loaded-noisy`). The per-tick budget of a 1000 x 60 s campaign.
//! * `simulate/<law>/<duration>@<period>`: `rt_controller::sim::simulate`
//!   end to end (10 samples, flat sampling), which adds the metrics to the
//!   ticks.
//!
//! After criterion's own report a table with the median, its 95 % confidence
//! interval and the goal is printed (read back from criterion's
//! `estimates.json`).

use std::hint::black_box;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use criterion::{Criterion, SamplingMode};
use rt_controller::config::Config;
use rt_controller::setup::{loopback_config, program_config};
use rt_controller::sim::{SimSpec, simulate};
use shield_control::LawKind;
use shield_plant::{ExponentialStep, Integrator, LoadProfile, LoadRamp, LoadStep};
use shield_program::codes::LawName;
use shield_program::{ClosedLoop, ControllerProgram, LoopbackLink, Tick};
use shield_protocol::PlantMeasurement;

/// Simulated time before the snapshot [s].
const WARM_S: f64 = 3.0;
/// Recorded inputs replayed from the snapshot.
const REPLAY: usize = 1000;

/// A controller program a few seconds into a closed-loop run and the
/// ticks and measurements it got next.
struct Warm {
    program: ControllerProgram,
    inputs: Vec<(Tick, Option<PlantMeasurement>)>,
}

/// The closed loop of `sim::simulate` (the program through the loopback
/// link), stopped at `WARM_S` to snapshot the program and record what it is
/// fed next.
fn warm(cfg: &Config, law: LawKind) -> Warm {
    let h = cfg.cycle.period_s;
    let mut pc = program_config(cfg, h);
    pc.controller.law = law;
    let lc = loopback_config(cfg, h, cfg.cycle.delay_samples);
    let mut cl = ClosedLoop::new(
        ControllerProgram::new(pc, lc.t0_ns),
        LoopbackLink::new(lc, &[]),
    );
    let warm_ticks = (WARM_S / h).round() as u64;
    for _ in 0..warm_ticks {
        cl.tick(&[], false);
    }
    let program = cl.program.clone();
    let period = cl.link.config().period_ns;
    let mut inputs = Vec::with_capacity(REPLAY);
    for k in warm_ticks..warm_ticks + REPLAY as u64 {
        cl.link.advance_to(k);
        let m = cl.link.receive(k);
        let d = cl.link.deadline_ns(k);
        let tick = Tick {
            index: k,
            deadline_ns: d,
            now_ns: d,
            elapsed_ns: period,
        };
        let out = cl.program.step(&tick, m, &[], false);
        cl.link.send(k, &out.command);
        let o = out.record.out.expect("started");
        assert!(
            o.law_active && o.fault.is_none(),
            "{}: warm run is not in normal operation at tick {k}",
            law.name()
        );
        inputs.push((tick, m));
    }
    Warm { program, inputs }
}

fn bench_step(c: &mut Criterion, cfg: &Config) {
    let mut group = c.benchmark_group("step");
    for law in [LawKind::Backstepping, LawKind::PiFf] {
        let w = warm(cfg, law);
        group.bench_function(law.name(), |b| {
            b.iter_custom(|iters| {
                let mut p = w.program.clone();
                let mut i = 0;
                let start = Instant::now();
                for _ in 0..iters {
                    if i == w.inputs.len() {
                        // Back to the snapshot once per 1000 steps.
                        p = w.program.clone();
                        i = 0;
                    }
                    let (tick, m) = &w.inputs[i];
                    black_box(p.step(black_box(tick), *m, &[], false));
                    i += 1;
                }
                start.elapsed()
            });
        });
    }
    group.finish();
}

fn bench_plant(c: &mut Criterion, cfg: &Config) {
    let h = cfg.cycle.period_s;
    let integrator = ExponentialStep {
        substeps: (h / cfg.simulate.plant_max_substep_s).ceil().max(1.0) as u32,
    };
    let params = cfg.plant.params;
    let start = cfg.plant.initial;
    let f = cfg.controller.f_u0_n;
    let mut group = c.benchmark_group("plant");
    group.bench_function("advance_1ms", |b| {
        b.iter_custom(|iters| {
            let mut s = start;
            let t0 = Instant::now();
            for k in 0..iters {
                if k % 1000 == 0 {
                    s = start;
                }
                integrator.advance(&params, black_box(k as f64 * h), &mut s, black_box(f), h);
            }
            black_box(s);
            t0.elapsed()
        });
    });
    group.finish();
}

/// The `tick/loaded-noisy` case: the default config against a load that
/// steps, ramps and wanders inside the window t = 3..4 s (and stays where
/// the set speed is reachable), seen through noisy, quantised sensors.
fn loaded_noisy(cfg: &Config) -> Config {
    let mut c = cfg.clone();
    let base = c.plant.params.earth_pressure_n;
    c.plant.load = LoadProfile::new(
        base,
        &[
            LoadStep {
                t_s: 3.2,
                delta_n: -3e5,
            },
            LoadStep {
                t_s: 3.6,
                delta_n: 2e5,
            },
        ],
        &[LoadRamp {
            t_s: 3.0,
            duration_s: 1.0,
            delta_n: -2e5,
        }],
        1e5,
        7,
    )
    .expect("valid profile");
    c.emulator.noise_x1_m = 3e-7;
    c.emulator.noise_x2_mps = 2e-5;
    c.emulator.quantization_x1_m = 1e-6;
    c
}

/// Ticks between restores of the `tick` snapshot.
const TICK_WINDOW: u64 = 1000;

fn bench_tick(c: &mut Criterion, cfg: &Config) {
    let mut group = c.benchmark_group("tick");
    for (name, cfg) in [
        ("constant", cfg.clone()),
        ("loaded-noisy", loaded_noisy(cfg)),
    ] {
        let h = cfg.cycle.period_s;
        let lc = loopback_config(&cfg, h, cfg.cycle.delay_samples);
        let mut cl = ClosedLoop::new(
            ControllerProgram::new(program_config(&cfg, h), lc.t0_ns),
            LoopbackLink::new(lc, &[]),
        );
        for _ in 0..(WARM_S / h).round() as u64 {
            cl.tick(&[], false);
        }
        // The window must be normal operation, or the bench times the
        // interlock instead of the law.
        let mut check = cl.clone();
        for _ in 0..TICK_WINDOW {
            let t = check.tick(&[], false);
            let o = t.step.and_then(|s| s.record.out).expect("started");
            assert!(
                o.law_active && o.fault.is_none(),
                "tick/{name}: not in normal operation at tick {}",
                t.index
            );
        }
        group.bench_function(name, |b| {
            b.iter_custom(|iters| {
                let mut spent = Duration::ZERO;
                let mut left = iters;
                while left > 0 {
                    let n = left.min(TICK_WINDOW);
                    let mut run = cl.clone();
                    let start = Instant::now();
                    for _ in 0..n {
                        black_box(run.tick(&[], false));
                    }
                    spent += start.elapsed();
                    left -= n;
                }
                spent
            });
        });
    }
    group.finish();
}

/// `full`: the real 300 s runs; otherwise (`cargo test --benches`, where
/// criterion runs each bench once, in a debug build) a 1 s smoke run.
fn bench_simulate(c: &mut Criterion, cfg: &Config, full: bool) {
    let mut group = c.benchmark_group("simulate");
    group.sample_size(10).sampling_mode(SamplingMode::Flat);
    let cases = [
        (LawKind::Backstepping, 60.0, 1e-3, 3),
        (LawKind::Backstepping, 300.0, 1e-3, 5),
        (LawKind::PiFf, 300.0, 1e-3, 5),
        (LawKind::Backstepping, 300.0, 2e-5, 90),
    ];
    for (law, duration_s, period_s, budget_s) in cases {
        let duration_s = if full { duration_s } else { 1.0 };
        let spec = SimSpec {
            duration_s,
            period_s,
            law,
            ..SimSpec::from_config(cfg)
        };
        group
            .warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(budget_s));
        let id = format!("{}/{duration_s}s@{period_s:e}", law.name());
        group.bench_function(id, |b| {
            b.iter(|| {
                let r = simulate(cfg, &spec, |_| {});
                assert_eq!(r.metrics.safe_state_entries, 0, "simulate went safe");
                black_box(r.ticks)
            });
        });
    }
    group.finish();
}

/// criterion's output directory (`target/criterion`, or CRITERION_HOME).
fn criterion_dir() -> Option<PathBuf> {
    if let Some(h) = std::env::var_os("CRITERION_HOME") {
        return Some(PathBuf::from(h));
    }
    if let Some(t) = std::env::var_os("CARGO_TARGET_DIR") {
        return Some(PathBuf::from(t).join("criterion"));
    }
    // target/release/deps/step-<hash> -> target
    let exe = std::env::current_exe().ok()?;
    Some(exe.parent()?.parent()?.parent()?.join("criterion"))
}

/// (median, ci_low, ci_high) in ns from criterion's estimates.json.
fn median_of(dir: &std::path::Path, id: &str) -> Option<(f64, f64, f64)> {
    let text = std::fs::read_to_string(dir.join(id).join("new/estimates.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let m = &v["median"];
    Some((
        m["point_estimate"].as_f64()?,
        m["confidence_interval"]["lower_bound"].as_f64()?,
        m["confidence_interval"]["upper_bound"].as_f64()?,
    ))
}

fn fmt_ns(ns: f64) -> String {
    if ns < 1e3 {
        format!("{ns:.1} ns")
    } else if ns < 1e6 {
        format!("{:.2} us", ns * 1e-3)
    } else if ns < 1e9 {
        format!("{:.1} ms", ns * 1e-6)
    } else {
        format!("{:.2} s", ns * 1e-9)
    }
}

fn print_table() {
    let Some(dir) = criterion_dir() else {
        return;
    };
    // (criterion directory, label, goal in ns)
    let rows: [(&str, &str, Option<f64>); 9] = [
        (
            "step/backstepping",
            "step, backstepping (warm, t = 3-4 s)",
            Some(1e3),
        ),
        ("step/pi-ff", "step, pi-ff (warm, t = 3-4 s)", Some(1e3)),
        (
            "plant/advance_1ms",
            "plant, one 1 ms interval (4 substeps)",
            None,
        ),
        (
            "tick/constant",
            "ClosedLoop::tick, constant load (t = 3-4 s)",
            Some(0.8e3),
        ),
        (
            "tick/loaded-noisy",
            "ClosedLoop::tick, steps + ramp + walk, noisy sensors",
            Some(0.8e3),
        ),
        (
            "simulate/backstepping_60s@1e-3",
            "simulate 60 s @ 1 ms, backstepping",
            Some(48e6),
        ),
        (
            "simulate/backstepping_300s@1e-3",
            "simulate 300 s @ 1 ms, backstepping",
            Some(1e9),
        ),
        (
            "simulate/pi-ff_300s@1e-3",
            "simulate 300 s @ 1 ms, pi-ff",
            Some(1e9),
        ),
        (
            "simulate/backstepping_300s@2e-5",
            "simulate 300 s @ 2e-5 s, backstepping",
            Some(10e9),
        ),
    ];
    println!();
    println!("| bench | median | 95 % CI of the median | goal | met |");
    println!("|---|---:|---:|---:|:---:|");
    for (id, label, goal) in rows {
        let Some((m, lo, hi)) = median_of(&dir, id) else {
            continue;
        };
        let (goal_s, met) = match goal {
            Some(g) => (
                format!("< {}", fmt_ns(g)),
                if hi < g { "yes" } else { "NO" },
            ),
            None => ("-".to_string(), "-"),
        };
        println!(
            "| {label} | {} | [{}, {}] | {goal_s} | {met} |",
            fmt_ns(m),
            fmt_ns(lo),
            fmt_ns(hi)
        );
    }
}

fn main() {
    let cfg = Config::embedded_default();
    // `cargo bench` passes --bench; `cargo test --benches` does not.
    let full = std::env::args().any(|a| a == "--bench");
    let mut c = Criterion::default().configure_from_args();
    bench_step(&mut c, &cfg);
    bench_plant(&mut c, &cfg);
    bench_tick(&mut c, &cfg);
    bench_simulate(&mut c, &cfg, full);
    c.final_summary();
    if full {
        print_table();
    }
}
