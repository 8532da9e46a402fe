//! The closed-loop what-if: the plant re-simulated from the recorded start
//! (position, speed, bristle state) against the recorded load estimate,
//! once under the recorded configuration and once under another, so the
//! two laws meet the same model of the machine. The recorded configuration's
//! re-simulation against the recording shows how far that model is from
//! the machine; the other configuration's shows what it would have done.

use shield_plant::{LoadProfile, LoadRamp, MAX_LOAD_EVENTS, PlantState};

use shield_protocol::OperatorAction;

use rt_controller::blackbox::reader::{BlackBoxError, Item, Recording};
use rt_controller::config::Config;
use rt_controller::sim::{RunEvents, SimResult, SimSpec, simulate_with};
use shield_config::ConfigError;

/// One recorded cycle for the comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedPoint {
    /// Controller time [s].
    pub t_s: f64,
    /// Thrust sent [N].
    pub f_u_n: f64,
    /// x1 - x1d [m].
    pub e1_m: f64,
    /// x2 [m/s].
    pub x2_mps: f64,
}

/// The recording as the closed-loop what-if needs it.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedSeries {
    /// Every cycle with telemetry.
    pub points: Vec<RecordedPoint>,
    /// The plant at the first cycle with a measurement.
    pub start: PlantState,
    /// Controller time of that cycle [s].
    pub t_start_s: f64,
    /// Controller time of the last cycle [s].
    pub t_end_s: f64,
    /// (time [s], load estimate [N]) where the estimate was finite.
    pub load_estimate: Vec<(f64, f64)>,
    /// The operator's accepted speed setpoints (time [s], v [m/s]).
    pub setpoints: Vec<(f64, f64)>,
}

/// Read what the closed loop needs from a recording (up to `to_s`).
pub fn recorded_series(
    rec: &Recording,
    to_s: Option<f64>,
) -> Result<RecordedSeries, BlackBoxError> {
    let mut s = RecordedSeries {
        points: Vec::new(),
        start: PlantState::default(),
        t_start_s: f64::NAN,
        t_end_s: f64::NAN,
        load_estimate: Vec::new(),
        setpoints: Vec::new(),
    };
    for item in rec.items() {
        let Item::Cycle(c) = item? else { continue };
        let Some(t) = c.telemetry else { continue };
        if to_s.is_some_and(|to| t.t_s > to) {
            break;
        }
        if s.t_start_s.is_nan() && t.measurement_seq > 0 && t.x1_m.is_finite() {
            s.t_start_s = t.t_s;
            s.start = PlantState {
                x1: t.x1_m,
                x2: if t.x2_mps.is_finite() { t.x2_mps } else { 0.0 },
                z: if t.truth_z_m.is_finite() {
                    t.truth_z_m
                } else {
                    0.0
                },
            };
        }
        s.t_end_s = t.t_s;
        for (q, a) in c.requests.iter().zip(&c.responses) {
            if q.action == OperatorAction::SetVelocity.as_u32() && a.accepted != 0 {
                s.setpoints.push((t.t_s, a.applied_value_mps));
            }
        }
        s.points.push(RecordedPoint {
            t_s: t.t_s,
            f_u_n: t.f_u_n,
            e1_m: t.x1_m - t.x1d_m,
            x2_mps: t.x2_mps,
        });
        if t.f_hat_n.is_finite() {
            s.load_estimate.push((t.t_s, t.f_hat_n));
        }
    }
    Ok(s)
}

/// The recorded load estimate as a plant load profile: its first value,
/// then up to [`MAX_LOAD_EVENTS`] ramps through the estimate's means over
/// equal windows (None without an estimate: the load observer was off).
pub fn load_profile_of(series: &RecordedSeries) -> Option<LoadProfile> {
    let est = &series.load_estimate;
    if est.len() < 2 {
        return None;
    }
    let (t0, t1) = (est[0].0, est[est.len() - 1].0);
    let n = MAX_LOAD_EVENTS;
    let w = ((t1 - t0) / n as f64).max(1e-3);
    let mean_in = |a: f64, b: f64| {
        let v: Vec<f64> = est
            .iter()
            .filter(|(t, _)| *t >= a && *t < b)
            .map(|(_, f)| *f)
            .collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    // Knots at the window centres; the load holds the first knot before.
    let knots: Vec<(f64, f64)> = (0..n)
        .filter_map(|i| {
            let a = t0 + i as f64 * w;
            mean_in(a, a + w).map(|f| (a + 0.5 * w - series.t_start_s, f))
        })
        .collect();
    let base = knots.first()?.1;
    let ramps: Vec<LoadRamp> = knots
        .windows(2)
        .map(|k| LoadRamp {
            t_s: k[0].0.max(0.0),
            duration_s: (k[1].0 - k[0].0).max(1e-3),
            delta_n: k[1].1 - k[0].1,
        })
        .collect();
    LoadProfile::new(base, &[], &ramps, 0.0, 1).ok()
}

/// The recorded configuration as the recording ran it: its file with the
/// simulation's scenario, if any, overlaid.
pub fn recorded_config(rec: &Recording) -> Result<Config, ConfigError> {
    let base = Config::parse(&rec.info.config_toml, "<recorded configuration>")?;
    if rec.info.scenario_toml.is_empty() {
        return Ok(base);
    }
    let file = "<recorded scenario>";
    let s = shield_scenario::Scenario::parse(&rec.info.scenario_toml, file)?;
    rt_controller::scenario::apply(&base, &s, file).map(|a| a.cfg)
}

/// `law_cfg`'s law and gains re-simulated from the recording's start on
/// the recorded machine (`recorded`'s plant, transport delay and speed
/// reference) against `load`, with the operator's recorded setpoints.
pub fn resimulate(
    law_cfg: &Config,
    recorded: &Config,
    series: &RecordedSeries,
    load: LoadProfile,
) -> SimResult {
    let mut c = law_cfg.clone();
    c.plant = recorded.plant;
    c.plant.initial = series.start;
    c.plant.load = load;
    c.cycle.delay_samples = recorded.cycle.delay_samples;
    c.controller.reference.velocity_mps = recorded.controller.reference.velocity_mps;
    let spec = SimSpec {
        duration_s: (series.t_end_s - series.t_start_s).max(c.cycle.period_s),
        ..SimSpec::from_config(&c)
    };
    let h = spec.period_s;
    let events = RunEvents {
        setpoints: series
            .setpoints
            .iter()
            .map(|&(t, v)| (((t - series.t_start_s) / h).round().max(0.0) as u64, v))
            .collect(),
        ..RunEvents::default()
    };
    simulate_with(&c, &spec, &events, |_| {})
}
