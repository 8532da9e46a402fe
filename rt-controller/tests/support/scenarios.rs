// The scenario harness shared by `tests/robustness.rs` and
// `benches/control_design.rs` (textually included by both): a scenario on
// the controller program the service runs, through the loopback link.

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
    /// Random wake-up latency and late samples over the whole run.
    jitter: Option<shield_scenario::JitterSection>,
    /// A stroke-only machine: the controller derives the velocity.
    derived: bool,
    /// Velocity estimator bandwidth [rad/s] (None: the shipped one).
    estimator_bandwidth: Option<f64>,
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
            jitter: None,
            derived: false,
            estimator_bandwidth: None,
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
    /// Smallest and largest thrust sent [N].
    f_u_range: (f64, f64),
    /// Deadlines the controller skipped (its own stalls, late wake-ups).
    skipped: u64,
    /// Cycles without a new sample (late samples, skipped deadlines aside).
    not_fresh: u64,
    /// Velocity the law used minus the true velocity, from 1 s on: largest
    /// magnitude [m/s] and RMS [m/s].
    x2_err_max: f64,
    x2_err_rms: f64,
}

/// The case as a scenario file would state it, overlaid on the shipped
/// 1 kHz profile by the product's own `scenario::apply`.
fn config(sc: &Scenario) -> (rt_controller::scenario::Applied, LoadProfile) {
    use shield_scenario as s;
    let file = s::Scenario {
        load: Some(s::LoadSection {
            earth_pressure_n: Some(sc.f0),
            steps: sc
                .steps
                .iter()
                .map(|x| s::StepSpec {
                    t_s: x.t_s,
                    delta_n: x.delta_n,
                })
                .collect(),
            ramps: sc
                .ramps
                .iter()
                .map(|r| s::RampSpec {
                    t_s: r.t_s,
                    duration_s: r.duration_s,
                    delta_n: r.delta_n,
                })
                .collect(),
            random_walk_n_per_sqrt_s: sc.walk_n_per_sqrt_s,
            seed: sc.seed,
        }),
        start: Some(s::StartSection {
            f_u0_n: Some(sc.f_u0),
        }),
        reference: Some(s::ReferenceSection {
            velocity_mps: Some(sc.v),
            velocity_changes: vec![],
        }),
        model: Some(s::ModelSection {
            scale: s::ModelScale {
                fc: sc.scale[0],
                fs: sc.scale[1],
                sigma0: sc.scale[2],
                sigma1: sc.scale[3],
                sigma2: sc.scale[4],
                vs: sc.scale[5],
            },
        }),
        sensors: Some(s::SensorSection {
            noise_x1_m: Some(sc.noise.0),
            quantization_x1_m: Some(sc.noise.1),
            noise_x2_mps: Some(sc.noise.2),
            seed: Some(sc.seed ^ 0xA5A5),
            velocity: if sc.derived {
                s::VelocitySource::Derived
            } else {
                s::VelocitySource::Measured
            },
            ..s::SensorSection::default()
        }),
        timing: Some(s::TimingSection {
            command_delay_samples: Some(sc.delay),
            // A stale-measurement fault over 0.1 s: the samples are lost.
            events: sc
                .glitch_at_s
                .map(|t_s| s::TimingEvent {
                    t_s,
                    duration_s: 0.1,
                    kind: s::TimingKind::Lost,
                    late_samples: None,
                })
                .into_iter()
                .collect(),
            jitter: sc.jitter,
        }),
        ..s::Scenario::default()
    };
    file.validate("case").unwrap();
    let base = Config::parse(DEFAULT_TOML, "default.toml").unwrap();
    let mut applied = rt_controller::scenario::apply(&base, &file, "case").unwrap();
    applied.cfg.controller.law = sc.law;
    if let Some(w) = sc.estimator_bandwidth {
        applied.cfg.controller.estimator.bandwidth_rad_per_s = w;
    }
    let load = applied.cfg.plant.load;
    (applied, load)
}

/// The scenario on the controller program the service runs, through the
/// loopback link (load profile, sensors, delay and the glitch injected
/// there).
fn run(sc: &Scenario) -> Outcome {
    let (applied, load) = config(sc);
    let cfg = &applied.cfg;
    let events = applied.run_events(H);
    let pc = program_config(cfg, H);
    let mut lc = loopback_config(cfg, H, cfg.cycle.delay_samples);
    lc.measurement_delay_samples = events.measurement_delay_samples;
    lc.jitter = events.jitter;
    let mut cl = ClosedLoop::new(
        ControllerProgram::new(pc, lc.t0_ns),
        LoopbackLink::new(lc, &events.injections),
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
        f_u_range: (f64::INFINITY, f64::NEG_INFINITY),
        skipped: 0,
        not_fresh: 0,
        x2_err_max: 0.0,
        x2_err_rms: 0.0,
    };
    let mut x2_err_sq = 0.0;
    let mut x2_err_n = 0u64;
    let first_event = events.iter().copied().fold(f64::INFINITY, f64::min);
    let last_event = events.iter().copied().fold(0.0f64, f64::max);
    let mut prev_f = sc.f_u0;
    let mut truth = rt_controller::sim::TruthRing::new();
    for k in 0..n {
        let lt = cl.tick(&[], false);
        truth.push(k, lt.plant);
        if lt.step.is_some_and(|st| !st.record.fresh) {
            o.not_fresh += 1;
        }
        let Some(step) = lt.step else {
            continue;
        };
        let Some(out) = step.record.out else {
            continue;
        };
        o.f_u_range = (o.f_u_range.0.min(out.f_u_n), o.f_u_range.1.max(out.f_u_n));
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
            // The machine when the output's reference was true.
            let x1 = truth.at(step.record.t_law, H).x1;
            o.max_e1_settled = o.max_e1_settled.max((x1 - out.x1d).abs());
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
        if t >= 1.0 && out.x2_used.is_finite() {
            let e = out.x2_used - plant.x2;
            o.x2_err_max = o.x2_err_max.max(e.abs());
            x2_err_sq += e * e;
            x2_err_n += 1;
        }
        o.final_x2 = plant.x2;
        o.final_x1d_minus_x1 = out.x1d - plant.x1;
    }
    o.trips = cl.program.controller().interlock().entries();
    o.skipped = cl.skipped();
    if x2_err_n > 0 {
        o.x2_err_rms = (x2_err_sq / x2_err_n as f64).sqrt();
    }
    o
}

/// F + g(v) + sigma2 v <= 0.98 P_max (SPEC §7), on the plant's friction.
fn feasible(f: f64, v: f64) -> bool {
    let p = PlantParams::PAPER;
    let need = p.thrust_needed(f, v);
    (1e5..=0.98 * 1.28e7).contains(&need)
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

