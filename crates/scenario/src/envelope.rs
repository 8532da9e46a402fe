//! Envelopes: the ranges a campaign draws its scenarios from
//! (`config/envelope.toml` is the default), the deterministic sampler and
//! the feasibility of a scenario (SPEC §7).
//!
//! Scenario `index` of a campaign with seed `seed` depends on `(seed,
//! index)` alone: every value is drawn from splitmix64 of (seed, index,
//! draw number), each key with draw numbers of its own, so any row of a
//! campaign is regenerated alone and one key's count does not shift
//! another key's values. Sampled numbers are rounded to 6 significant
//! digits (clamped back into their range), so the scenario file a campaign
//! writes says exactly what ran.
//!
//! Pure: no I/O but reading the file in [`Envelope::load`], no clocks.

use serde::{Deserialize, Serialize};
use shield_config::{ConfigError, Validator, parse_toml, read_file};
use shield_plant::{LoadProfile, MAX_LOAD_EVENTS, PlantParams, WALK_KNOT_S};

use crate::{
    JitterSection, LoadSection, MAX_DELAY_SAMPLES, MAX_LATE_SAMPLES, MAX_SCENARIO_EVENTS,
    MAX_STALL_PROBABILITY, MAX_WAKE_MEDIAN_US, MAX_WAKE_US, MassSection, ModelScale, ModelSection,
    RampSpec, ReferenceSection, Scenario, SensorSection, StartSection, StepSpec, TimingEvent,
    TimingKind, TimingSection, VelocityChange, VelocitySource,
};

/// The default envelope (issue 10 §2: the conditions the shipped law holds).
pub const DEFAULT_ENVELOPE_TOML: &str = include_str!("../../../config/envelope.toml");

/// A real range `{ min = .., max = .. }`, drawn uniformly, or log-uniformly
/// with `log = true` (then min > 0). min = max gives that value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Range {
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Draw log-uniformly.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub log: bool,
}

/// An integer range `{ min = .., max = .. }`, both ends included.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CountRange {
    /// Smallest value.
    pub min: u32,
    /// Largest value.
    pub max: u32,
}

/// A whole envelope file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Envelope {
    /// Simulated time of every scenario [s].
    pub duration_s: f64,
    /// The ground.
    pub load: LoadEnvelope,
    /// The start.
    pub start: StartEnvelope,
    /// The setpoint.
    pub reference: ReferenceEnvelope,
    /// The controller's model against the machine.
    pub model: ModelEnvelope,
    /// The machine's mass (absent: the configuration's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass: Option<MassEnvelope>,
    /// The sensors.
    pub sensors: SensorEnvelope,
    /// The link's timing.
    pub timing: TimingEnvelope,
}

/// `[load]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadEnvelope {
    /// F at t = 0 [N]; F(t) without the random walk stays in this range too
    /// (a step or ramp that would leave it is turned round, or shrunk).
    pub earth_pressure_n: Range,
    /// Sudden changes.
    pub steps: StepEnvelope,
    /// Gradual changes.
    pub ramps: RampEnvelope,
    /// Random-walk intensity [N/sqrt(s)].
    pub random_walk_n_per_sqrt_s: Range,
}

/// `[load.steps]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepEnvelope {
    /// How many.
    pub count: CountRange,
    /// When [s].
    pub t_s: Range,
    /// By how much [N] (signed).
    pub delta_n: Range,
}

/// `[load.ramps]`: ramps lie in the window `t_s`, one in each of `count`
/// equal slots of it, so they never overlap.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RampEnvelope {
    /// How many.
    pub count: CountRange,
    /// The window the ramps lie in, start to end [s].
    pub t_s: Range,
    /// Length of each [s].
    pub duration_s: Range,
    /// Rate of each [N/s] (signed).
    pub rate_n_per_s: Range,
}

/// `[start]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartEnvelope {
    /// Thrust on the cylinders at start [N]; absent: the thrust range of the
    /// configuration the scenarios run on, [actuator.f_min_n,
    /// actuator.p_max_n] (filled in by [`Envelope::fit_to_machine`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub f_u0_n: Option<Range>,
}

/// `[reference]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceEnvelope {
    /// The setpoint at start [m/s].
    pub velocity_mps: Range,
    /// Setpoint changes during the run.
    pub changes: ChangeEnvelope,
}

/// `[reference.changes]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChangeEnvelope {
    /// How many.
    pub count: CountRange,
    /// When [s].
    pub t_s: Range,
    /// The new setpoint [m/s].
    pub velocity_mps: Range,
}

/// `[model]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelEnvelope {
    /// Each factor of the controller's model over the machine's, drawn
    /// independently.
    pub scale: Range,
}

/// `[mass]`: each key optional (absent: the configuration's).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MassEnvelope {
    /// Base mass [kg].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_kg: Option<Range>,
    /// Amplitude [kg].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub amplitude_kg: Option<Range>,
    /// Angular frequency [rad/s].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub omega_rad_per_s: Option<Range>,
}

/// `[sensors]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorEnvelope {
    /// Displacement noise sd [m].
    pub noise_x1_m: Range,
    /// Velocity noise sd [m/s].
    pub noise_x2_mps: Range,
    /// Displacement quantisation [m].
    pub quantization_x1_m: Range,
    /// Measurement-path delay [samples].
    pub delay_samples: CountRange,
    /// Probability that a scenario is a stroke-only machine (the controller
    /// derives its velocity; absent: never, and nothing is drawn).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stroke_only_probability: Option<f64>,
}

/// `[timing]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingEnvelope {
    /// Command-path delay [samples].
    pub command_delay_samples: CountRange,
    /// Link events (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub events: Option<TimingEventEnvelope>,
    /// Random timing over the whole run (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jitter: Option<JitterEnvelope>,
}

/// `[timing.jitter]`: the ranges of `[timing.jitter]` of a scenario. Every
/// drawn p99 is at or above every drawn median and every stall bound at or
/// above every p99 (the ranges must not overlap); the seed is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JitterEnvelope {
    /// Median wake-up latency [us].
    pub wake_median_us: Range,
    /// 99th percentile of the wake-up latency outside stalls [us].
    pub wake_p99_us: Range,
    /// Probability per cycle of a stall.
    pub stall_probability: Range,
    /// Longest stall [us].
    pub stall_max_us: Range,
    /// Probability per sample that it arrives late.
    pub late_probability: Range,
    /// A late sample is 1 ..= this many periods late.
    pub late_max_samples: CountRange,
}

/// `[timing.events]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingEventEnvelope {
    /// How many.
    pub count: CountRange,
    /// Kinds drawn from (each equally likely).
    pub kinds: Vec<TimingKind>,
    /// When [s].
    pub t_s: Range,
    /// How long [s].
    pub duration_s: Range,
    /// How late, for `late` [samples].
    pub late_samples: CountRange,
}

// Draw streams: every key draws from its own numbers.
const S_F0: u64 = 1;
const S_WALK: u64 = 2;
const S_WALK_SEED: u64 = 3;
const S_F_U0: u64 = 4;
const S_V: u64 = 5;
const S_STEP_COUNT: u64 = 6;
const S_RAMP_COUNT: u64 = 7;
const S_CHANGE_COUNT: u64 = 8;
const S_NOISE_X1: u64 = 10;
const S_NOISE_X2: u64 = 11;
const S_QUANT: u64 = 12;
const S_SENSOR_DELAY: u64 = 13;
const S_SENSOR_SEED: u64 = 14;
const S_STROKE_ONLY: u64 = 24;
const S_COMMAND_DELAY: u64 = 15;
const S_EVENT_COUNT: u64 = 16;
const S_JITTER_MEDIAN: u64 = 17;
const S_JITTER_P99: u64 = 18;
const S_JITTER_STALL_P: u64 = 19;
const S_JITTER_STALL_MAX: u64 = 20;
const S_JITTER_LATE_P: u64 = 21;
const S_JITTER_LATE_MAX: u64 = 22;
const S_JITTER_SEED: u64 = 23;
// Lists: stream base + 64 * item.
const S_STEP_T: u64 = 1 << 10;
const S_STEP_D: u64 = 2 << 10;
const S_RAMP_T: u64 = 3 << 10;
const S_RAMP_DUR: u64 = 4 << 10;
const S_RAMP_RATE: u64 = 5 << 10;
const S_CHANGE_T: u64 = 6 << 10;
const S_CHANGE_V: u64 = 7 << 10;
const S_EVENT_KIND: u64 = 8 << 10;
const S_EVENT_T: u64 = 9 << 10;
const S_EVENT_DUR: u64 = 10 << 10;
const S_EVENT_LATE: u64 = 11 << 10;
const S_SCALE: u64 = 12 << 10;
const S_MASS_LIST: u64 = 13 << 10;

/// splitmix64.
const fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// The random numbers of one scenario: a pure function of (seed, index, draw).
#[derive(Debug, Clone, Copy)]
struct Draws {
    key: u64,
}

impl Draws {
    fn new(seed: u64, index: u64) -> Self {
        Self {
            key: mix(mix(seed) ^ index.rotate_left(32)),
        }
    }

    fn bits(self, draw: u64) -> u64 {
        mix(self.key ^ mix(draw))
    }

    /// Uniform in [0, 1).
    fn unit(self, draw: u64) -> f64 {
        (self.bits(draw) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    fn real(self, draw: u64, r: Range) -> f64 {
        let u = self.unit(draw);
        let x = if r.min == r.max {
            r.min
        } else if r.log {
            (r.min.ln() + u * (r.max.ln() - r.min.ln())).exp()
        } else {
            r.min + u * (r.max - r.min)
        };
        round6(x).clamp(r.min, r.max)
    }

    fn int(self, draw: u64, r: CountRange) -> u32 {
        let span = u64::from(r.max - r.min) + 1;
        r.min + (self.bits(draw) % span) as u32
    }

    /// A seed a TOML file can hold (31 bits).
    fn seed(self, draw: u64) -> u64 {
        self.bits(draw) >> 33
    }
}

/// `x` to 6 significant digits (exact in a TOML file and in the CSV).
fn round6(x: f64) -> f64 {
    if x == 0.0 || !x.is_finite() {
        return x;
    }
    format!("{x:.5e}").parse().unwrap_or(x)
}

impl Envelope {
    /// Read, parse and validate an envelope file.
    pub fn load(path: &std::path::Path) -> Result<Envelope, ConfigError> {
        let (text, file) = read_file(path)?;
        Self::parse(&text, &file)
    }

    /// Parse and validate TOML text; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<Envelope, ConfigError> {
        let e: Envelope = parse_toml(text, file)?;
        e.validate(file)?;
        Ok(e)
    }

    /// The embedded default envelope.
    pub fn embedded_default() -> Envelope {
        // Held valid by a unit test.
        Self::parse(DEFAULT_ENVELOPE_TOML, "config/envelope.toml")
            .expect("the embedded envelope is valid")
    }

    /// Ranges in order, within physical limits, counts within what a
    /// scenario holds.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let v = Validator::new(file);
        v.range("duration_s", self.duration_s, 1e-3, 1e7)?;
        let l = &self.load;
        range(&v, "load.earth_pressure_n", l.earth_pressure_n, 0.0, 1e9)?;
        count(
            &v,
            "load.steps.count",
            l.steps.count,
            MAX_LOAD_EVENTS as u32,
        )?;
        range(&v, "load.steps.t_s", l.steps.t_s, 0.0, 1e7)?;
        range(&v, "load.steps.delta_n", l.steps.delta_n, -1e9, 1e9)?;
        count(
            &v,
            "load.ramps.count",
            l.ramps.count,
            MAX_LOAD_EVENTS as u32,
        )?;
        range(&v, "load.ramps.t_s", l.ramps.t_s, 0.0, 1e7)?;
        range(&v, "load.ramps.duration_s", l.ramps.duration_s, 1e-3, 1e7)?;
        range(
            &v,
            "load.ramps.rate_n_per_s",
            l.ramps.rate_n_per_s,
            -1e9,
            1e9,
        )?;
        if l.ramps.count.max > 0 {
            let slot = (l.ramps.t_s.max - l.ramps.t_s.min) / f64::from(l.ramps.count.max);
            if slot < l.ramps.duration_s.max {
                return Err(v.err(
                    "load.ramps.duration_s.max",
                    l.ramps.duration_s.max,
                    &format!(
                        "ramps lie one in each of count.max = {} slots of load.ramps.t_s: must be <= the slot, {slot} s",
                        l.ramps.count.max
                    ),
                ));
            }
        }
        range(
            &v,
            "load.random_walk_n_per_sqrt_s",
            l.random_walk_n_per_sqrt_s,
            0.0,
            1e9,
        )?;
        if let Some(r) = self.start.f_u0_n {
            range(&v, "start.f_u0_n", r, 1.0, 1e9)?;
        }
        let r = &self.reference;
        range(&v, "reference.velocity_mps", r.velocity_mps, 0.0, 1.0)?;
        count(
            &v,
            "reference.changes.count",
            r.changes.count,
            MAX_SCENARIO_EVENTS as u32,
        )?;
        range(&v, "reference.changes.t_s", r.changes.t_s, 0.0, 1e7)?;
        range(
            &v,
            "reference.changes.velocity_mps",
            r.changes.velocity_mps,
            0.0,
            1.0,
        )?;
        range(&v, "model.scale", self.model.scale, 0.1, 10.0)?;
        if let Some(m) = &self.mass {
            if let Some(b) = m.base_kg {
                range(&v, "mass.base_kg", b, 1.0, 1e12)?;
            }
            if let Some(a) = m.amplitude_kg {
                range(&v, "mass.amplitude_kg", a, 0.0, 1e12)?;
                if let Some(b) = m.base_kg
                    && a.max >= b.min
                {
                    return Err(v.err(
                        "mass.amplitude_kg.max",
                        a.max,
                        &format!("must be below mass.base_kg.min = {}", b.min),
                    ));
                }
            }
            if let Some(w) = m.omega_rad_per_s {
                range(&v, "mass.omega_rad_per_s", w, 0.0, 1e6)?;
            }
        }
        let s = &self.sensors;
        range(&v, "sensors.noise_x1_m", s.noise_x1_m, 0.0, 1e-2)?;
        range(&v, "sensors.noise_x2_mps", s.noise_x2_mps, 0.0, 1e-2)?;
        range(
            &v,
            "sensors.quantization_x1_m",
            s.quantization_x1_m,
            0.0,
            1e-2,
        )?;
        count(
            &v,
            "sensors.delay_samples",
            s.delay_samples,
            MAX_DELAY_SAMPLES,
        )?;
        if let Some(p) = s.stroke_only_probability {
            v.range("sensors.stroke_only_probability", p, 0.0, 1.0)?;
        }
        let t = &self.timing;
        count(
            &v,
            "timing.command_delay_samples",
            t.command_delay_samples,
            MAX_DELAY_SAMPLES,
        )?;
        if let Some(e) = &t.events {
            count(
                &v,
                "timing.events.count",
                e.count,
                MAX_SCENARIO_EVENTS as u32,
            )?;
            if e.kinds.is_empty() && e.count.max > 0 {
                return Err(v.err(
                    "timing.events.kinds",
                    "[]",
                    "at least one of \"late\", \"lost\", \"stale\", \"stall\"",
                ));
            }
            range(&v, "timing.events.t_s", e.t_s, 0.0, 1e7)?;
            range(&v, "timing.events.duration_s", e.duration_s, 1e-6, 3600.0)?;
            count(&v, "timing.events.late_samples", e.late_samples, 1000)?;
            if e.late_samples.min < 1 {
                return Err(v.err(
                    "timing.events.late_samples.min",
                    e.late_samples.min,
                    "must be an integer in [1, 1000]",
                ));
            }
        }
        if let Some(j) = &t.jitter {
            validate_jitter(&v, j)?;
        }
        Ok(())
    }

    /// This envelope for a machine whose thrust range is [f_min_n, p_max_n]
    /// and whose operators may command at most v_max_mps: an absent
    /// start-thrust range becomes the thrust range (the shipped envelope
    /// leaves it out, so it fits a machine of any P_max; a range the file
    /// states is kept), and the setpoint ranges end at V_max (no operator can
    /// command more; a range wholly above it becomes V_max alone).
    #[must_use]
    pub fn fit_to_machine(mut self, f_min_n: f64, p_max_n: f64, v_max_mps: f64) -> Self {
        if self.start.f_u0_n.is_none() {
            self.start.f_u0_n = Some(Range {
                min: f_min_n,
                max: p_max_n,
                log: false,
            });
        }
        for r in [
            &mut self.reference.velocity_mps,
            &mut self.reference.changes.velocity_mps,
        ] {
            r.max = r.max.min(v_max_mps);
            r.min = r.min.min(r.max);
        }
        self
    }

    /// Scenario `index` of the campaign with seed `seed`: a function of
    /// (seed, index) and the envelope alone. Without a start-thrust range
    /// (see [`Self::fit_to_machine`]) every scenario starts from the
    /// configuration's `actuator.f_u0_n`.
    pub fn sample(&self, seed: u64, index: u64) -> Scenario {
        let d = Draws::new(seed, index);
        let l = &self.load;
        let f0 = d.real(S_F0, l.earth_pressure_n);
        let bounds = (l.earth_pressure_n.min, l.earth_pressure_n.max);

        let n_steps = d.int(S_STEP_COUNT, l.steps.count) as u64;
        let mut steps: Vec<StepSpec> = (0..n_steps)
            .map(|i| StepSpec {
                t_s: d.real(S_STEP_T + i, l.steps.t_s),
                delta_n: d.real(S_STEP_D + i, l.steps.delta_n),
            })
            .collect();
        steps.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));

        let n_ramps = d.int(S_RAMP_COUNT, l.ramps.count);
        let mut ramps = Vec::with_capacity(n_ramps as usize);
        if n_ramps > 0 {
            let w = &l.ramps.t_s;
            let slot = (w.max - w.min) / f64::from(n_ramps);
            for i in 0..u64::from(n_ramps) {
                let dur = d.real(S_RAMP_DUR + i, l.ramps.duration_s).min(slot);
                let lo = w.min + slot * i as f64;
                let t = round6(lo + d.unit(S_RAMP_T + i) * (slot - dur)).max(lo);
                let rate = d.real(S_RAMP_RATE + i, l.ramps.rate_n_per_s);
                ramps.push(RampSpec {
                    t_s: t,
                    duration_s: dur,
                    delta_n: round6(rate * dur),
                });
            }
        }
        keep_within(f0, &mut steps, &mut ramps, bounds);

        let walk = d.real(S_WALK, l.random_walk_n_per_sqrt_s);
        let load = LoadSection {
            earth_pressure_n: Some(f0),
            steps,
            ramps,
            random_walk_n_per_sqrt_s: walk,
            seed: d.seed(S_WALK_SEED),
        };

        let r = &self.reference;
        let n_changes = d.int(S_CHANGE_COUNT, r.changes.count) as u64;
        let mut velocity_changes: Vec<VelocityChange> = (0..n_changes)
            .map(|i| VelocityChange {
                t_s: d.real(S_CHANGE_T + i, r.changes.t_s),
                velocity_mps: d.real(S_CHANGE_V + i, r.changes.velocity_mps),
            })
            .collect();
        velocity_changes.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));

        let sc = self.model.scale;
        let scale = ModelScale {
            fc: d.real(S_SCALE, sc),
            fs: d.real(S_SCALE + 1, sc),
            sigma0: d.real(S_SCALE + 2, sc),
            sigma1: d.real(S_SCALE + 3, sc),
            sigma2: d.real(S_SCALE + 4, sc),
            vs: d.real(S_SCALE + 5, sc),
        };
        let mass = self.mass.map(|m| MassSection {
            base_kg: m.base_kg.map(|x| d.real(S_MASS_LIST, x)),
            amplitude_kg: m.amplitude_kg.map(|x| d.real(S_MASS_LIST + 1, x)),
            omega_rad_per_s: m.omega_rad_per_s.map(|x| d.real(S_MASS_LIST + 2, x)),
        });

        let s = &self.sensors;
        let sensors = SensorSection {
            noise_x1_m: Some(d.real(S_NOISE_X1, s.noise_x1_m)),
            noise_x2_mps: Some(d.real(S_NOISE_X2, s.noise_x2_mps)),
            quantization_x1_m: Some(d.real(S_QUANT, s.quantization_x1_m)),
            seed: Some(d.seed(S_SENSOR_SEED)),
            delay_samples: Some(d.int(S_SENSOR_DELAY, s.delay_samples)),
            velocity: match s.stroke_only_probability {
                Some(p) if d.unit(S_STROKE_ONLY) < p => VelocitySource::Derived,
                _ => VelocitySource::Measured,
            },
        };

        let t = &self.timing;
        let mut events = Vec::new();
        if let Some(e) = &t.events {
            let n = d.int(S_EVENT_COUNT, e.count) as u64;
            for i in 0..n {
                let kind = e.kinds[(d.bits(S_EVENT_KIND + i) % e.kinds.len() as u64) as usize];
                events.push(TimingEvent {
                    t_s: d.real(S_EVENT_T + i, e.t_s),
                    duration_s: d.real(S_EVENT_DUR + i, e.duration_s),
                    kind,
                    late_samples: (kind == TimingKind::Late)
                        .then(|| d.int(S_EVENT_LATE + i, e.late_samples)),
                });
            }
            events.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        }
        let jitter = t.jitter.map(|j| {
            let stall_probability = d.real(S_JITTER_STALL_P, j.stall_probability);
            JitterSection {
                wake_median_us: d.real(S_JITTER_MEDIAN, j.wake_median_us),
                wake_p99_us: d.real(S_JITTER_P99, j.wake_p99_us),
                stall_probability,
                stall_max_us: (stall_probability > 0.0)
                    .then(|| d.real(S_JITTER_STALL_MAX, j.stall_max_us)),
                late_probability: d.real(S_JITTER_LATE_P, j.late_probability),
                late_max_samples: d.int(S_JITTER_LATE_MAX, j.late_max_samples),
                seed: d.seed(S_JITTER_SEED),
            }
        });

        Scenario {
            name: Some(format!("campaign seed {seed}, scenario {index}")),
            duration_s: Some(self.duration_s),
            load: Some(load),
            start: Some(StartSection {
                f_u0_n: self.start.f_u0_n.map(|r| d.real(S_F_U0, r)),
            }),
            reference: Some(ReferenceSection {
                velocity_mps: Some(d.real(S_V, r.velocity_mps)),
                velocity_changes,
            }),
            model: Some(ModelSection { scale }),
            mass,
            sensors: Some(sensors),
            timing: Some(TimingSection {
                command_delay_samples: Some(d.int(S_COMMAND_DELAY, t.command_delay_samples)),
                events,
                jitter,
            }),
        }
    }
}

fn validate_jitter(v: &Validator<'_>, j: &JitterEnvelope) -> Result<(), ConfigError> {
    const K: &str = "timing.jitter";
    range(
        v,
        &format!("{K}.wake_median_us"),
        j.wake_median_us,
        0.0,
        MAX_WAKE_MEDIAN_US,
    )?;
    range(
        v,
        &format!("{K}.wake_p99_us"),
        j.wake_p99_us,
        0.0,
        MAX_WAKE_US,
    )?;
    range(
        v,
        &format!("{K}.stall_probability"),
        j.stall_probability,
        0.0,
        MAX_STALL_PROBABILITY,
    )?;
    range(
        v,
        &format!("{K}.stall_max_us"),
        j.stall_max_us,
        0.0,
        MAX_WAKE_US,
    )?;
    range(
        v,
        &format!("{K}.late_probability"),
        j.late_probability,
        0.0,
        1.0,
    )?;
    count(
        v,
        &format!("{K}.late_max_samples"),
        j.late_max_samples,
        MAX_LATE_SAMPLES,
    )?;
    if j.late_max_samples.min < 1 {
        return Err(v.err(
            &format!("{K}.late_max_samples.min"),
            j.late_max_samples.min,
            &format!("must be an integer in [1, {MAX_LATE_SAMPLES}]"),
        ));
    }
    if j.wake_p99_us.min < j.wake_median_us.max {
        return Err(v.err(
            &format!("{K}.wake_p99_us.min"),
            j.wake_p99_us.min,
            &format!(
                "must be >= {K}.wake_median_us.max = {} (every p99 at or above every median)",
                j.wake_median_us.max
            ),
        ));
    }
    if j.wake_median_us.min == 0.0 && j.wake_p99_us.max > 0.0 {
        return Err(v.err(
            &format!("{K}.wake_median_us.min"),
            0,
            &format!("must be > 0 unless {K}.wake_p99_us.max = 0 (a latency of median 0 is 0)"),
        ));
    }
    if j.stall_probability.max > 0.0 {
        if j.wake_p99_us.min <= 0.0 {
            return Err(v.err(
                &format!("{K}.wake_p99_us.min"),
                j.wake_p99_us.min,
                "must be > 0 with stalls: they are drawn log-uniformly from the p99 to stall_max_us",
            ));
        }
        if j.stall_max_us.min < j.wake_p99_us.max {
            return Err(v.err(
                &format!("{K}.stall_max_us.min"),
                j.stall_max_us.min,
                &format!(
                    "must be >= {K}.wake_p99_us.max = {} (every stall bound at or above every p99)",
                    j.wake_p99_us.max
                ),
            ));
        }
    }
    Ok(())
}

fn range(v: &Validator<'_>, key: &str, r: Range, lo: f64, hi: f64) -> Result<(), ConfigError> {
    v.range(&format!("{key}.min"), r.min, lo, hi)?;
    v.range(&format!("{key}.max"), r.max, lo, hi)?;
    if r.max < r.min {
        return Err(v.err(
            &format!("{key}.max"),
            r.max,
            &format!("must be >= {key}.min = {}", r.min),
        ));
    }
    if r.log && r.min <= 0.0 {
        return Err(v.err(&format!("{key}.min"), r.min, "must be > 0 with log = true"));
    }
    Ok(())
}

fn count(v: &Validator<'_>, key: &str, r: CountRange, hi: u32) -> Result<(), ConfigError> {
    v.int(&format!("{key}.min"), i64::from(r.min), 0, i64::from(hi))?;
    v.int(&format!("{key}.max"), i64::from(r.max), 0, i64::from(hi))?;
    if r.max < r.min {
        return Err(v.err(
            &format!("{key}.max"),
            r.max,
            &format!("must be >= {key}.min = {}", r.min),
        ));
    }
    Ok(())
}

/// F(t) without the walk at every instant where it can be extreme (it is
/// piecewise linear: just before and at every step, at every ramp's ends).
fn extremes(f0: f64, steps: &[StepSpec], ramps: &[RampSpec]) -> (f64, f64) {
    let at = |t: f64, before: bool| {
        let mut f = f0;
        for s in steps {
            if t > s.t_s || (t == s.t_s && !before) {
                f += s.delta_n;
            }
        }
        for r in ramps {
            f += r.delta_n * ((t - r.t_s) / r.duration_s).clamp(0.0, 1.0);
        }
        f
    };
    let (mut lo, mut hi) = (f0, f0);
    let mut see = |f: f64| {
        lo = lo.min(f);
        hi = hi.max(f);
    };
    for s in steps {
        see(at(s.t_s, true));
        see(at(s.t_s, false));
    }
    for r in ramps {
        see(at(r.t_s, false));
        see(at(r.t_s + r.duration_s, false));
    }
    (lo, hi)
}

/// Turn round (or shrink) each step and ramp, in the order they start,
/// whose addition would take F(t) out of `bounds`.
fn keep_within(f0: f64, steps: &mut [StepSpec], ramps: &mut [RampSpec], bounds: (f64, f64)) {
    #[derive(Clone, Copy)]
    enum Ev {
        Step(usize),
        Ramp(usize),
    }
    let mut order: Vec<(f64, Ev)> = steps
        .iter()
        .enumerate()
        .map(|(i, s)| (s.t_s, Ev::Step(i)))
        .chain(ramps.iter().enumerate().map(|(i, r)| (r.t_s, Ev::Ramp(i))))
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut used_steps: Vec<StepSpec> = Vec::new();
    let mut used_ramps: Vec<RampSpec> = Vec::new();
    let inside = |s: &[StepSpec], r: &[RampSpec]| {
        let (lo, hi) = extremes(f0, s, r);
        lo >= bounds.0 && hi <= bounds.1
    };
    const TRIES: [f64; 7] = [1.0, -1.0, 0.5, -0.5, 0.25, -0.25, 0.0];
    for (_, ev) in order {
        match ev {
            Ev::Step(i) => {
                let d = steps[i].delta_n;
                for k in TRIES {
                    let mut c = used_steps.clone();
                    c.push(StepSpec {
                        delta_n: round6(d * k),
                        ..steps[i]
                    });
                    if inside(&c, &used_ramps) || k == 0.0 {
                        steps[i].delta_n = round6(d * k);
                        used_steps = c;
                        break;
                    }
                }
            }
            Ev::Ramp(i) => {
                let d = ramps[i].delta_n;
                for k in TRIES {
                    let mut c = used_ramps.clone();
                    c.push(RampSpec {
                        delta_n: round6(d * k),
                        ..ramps[i]
                    });
                    if inside(&used_steps, &c) || k == 0.0 {
                        ramps[i].delta_n = round6(d * k);
                        used_ramps = c;
                        break;
                    }
                }
            }
        }
    }
}

/// Whether the setpoint can be held over the whole run (SPEC §7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feasibility {
    /// F_need stays inside [f_min, 0.98 P_max].
    pub feasible: bool,
    /// Smallest F_need(t) = F(t) + g(v) + sigma2 v over the run [N].
    pub f_need_min_n: f64,
    /// Largest F_need(t) [N].
    pub f_need_max_n: f64,
    /// First time F_need(t) leaves the band [s] (None: never).
    pub first_infeasible_s: Option<f64>,
}

/// Fraction of P_max a feasible steady thrust stays below (SPEC §7).
pub const FEASIBLE_FRACTION_OF_P_MAX: f64 = 0.98;

/// Feasibility of `s` on the machine `plant` (its friction; F(t) from the
/// scenario's `[load]` over `plant.earth_pressure_n`), with the configured
/// setpoint `velocity_mps` and run length `duration_s` where the scenario
/// states none. F(t) is evaluated at every random-walk knot and every load
/// and setpoint event (it is piecewise linear in between); the setpoint is
/// the one in effect, not the soft-started reference.
pub fn feasibility(
    s: &Scenario,
    plant: &PlantParams,
    velocity_mps: f64,
    duration_s: f64,
    f_min_n: f64,
    p_max_n: f64,
) -> Feasibility {
    let profile: LoadProfile = s.load_profile(plant.earth_pressure_n);
    let duration = s.duration_s.unwrap_or(duration_s);
    let (v0, changes): (f64, &[VelocityChange]) = match &s.reference {
        Some(r) => (
            r.velocity_mps.unwrap_or(velocity_mps),
            &r.velocity_changes[..],
        ),
        None => (velocity_mps, &[]),
    };
    let setpoint = |t: f64| {
        let mut v = v0;
        for c in changes {
            if t >= c.t_s {
                v = c.velocity_mps;
            }
        }
        v
    };
    let mut times: Vec<f64> = Vec::new();
    let knots = (duration / WALK_KNOT_S).ceil() as u64;
    if profile.is_constant() {
        times.push(0.0);
    } else {
        times.extend((0..=knots).map(|k| k as f64 * WALK_KNOT_S));
    }
    for st in profile.steps() {
        times.push(st.t_s);
        times.push(prev(st.t_s));
    }
    for r in profile.ramps() {
        times.push(r.t_s);
        times.push(r.t_s + r.duration_s);
    }
    for c in changes {
        times.push(c.t_s);
        times.push(prev(c.t_s));
    }
    times.push(duration);
    times.retain(|t| (0.0..=duration).contains(t));
    times.sort_by(f64::total_cmp);
    let hi = FEASIBLE_FRACTION_OF_P_MAX * p_max_n;
    let mut out = Feasibility {
        feasible: true,
        f_need_min_n: f64::INFINITY,
        f_need_max_n: f64::NEG_INFINITY,
        first_infeasible_s: None,
    };
    for t in times {
        let need = plant.thrust_needed(profile.at(t), setpoint(t));
        out.f_need_min_n = out.f_need_min_n.min(need);
        out.f_need_max_n = out.f_need_max_n.max(need);
        if !(f_min_n..=hi).contains(&need) && out.first_infeasible_s.is_none() {
            out.feasible = false;
            out.first_infeasible_s = Some(t);
        }
    }
    out
}

/// The largest time before `t` (an instant just before an event).
fn prev(t: f64) -> f64 {
    if t > 0.0 { t - t * 1e-12 - 1e-12 } else { t }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env() -> Envelope {
        Envelope::embedded_default()
    }

    #[test]
    fn the_shipped_envelope_is_valid_and_states_issue_10() {
        let e = env();
        assert_eq!(e.duration_s, 60.0);
        assert_eq!(
            (e.load.earth_pressure_n.min, e.load.earth_pressure_n.max),
            (4e6, 11e6)
        );
        // The start thrust is the configuration's range: the shipped default's
        // here, any other machine's where it runs.
        assert_eq!(e.start.f_u0_n, None);
        let r = e.clone().fit_to_machine(1e5, 1.28e7, 5e-3).start.f_u0_n;
        assert_eq!(r.map(|r| (r.min, r.max, r.log)), Some((1e5, 1.28e7, false)));
        let own = Envelope {
            start: StartEnvelope {
                f_u0_n: Some(Range {
                    min: 5e6,
                    max: 6e6,
                    log: false,
                }),
            },
            ..e.clone()
        };
        assert_eq!(
            own.clone().fit_to_machine(1e5, 2e7, 5e-3),
            own,
            "a stated range is kept"
        );
        assert_eq!(e.sample(1, 0).start.and_then(|s| s.f_u0_n), None);
        // The setpoints end at the machine's V_max; below it nothing moves.
        let slow = e.clone().fit_to_machine(1e5, 1.28e7, 1e-3);
        assert_eq!(
            (
                slow.reference.velocity_mps.min,
                slow.reference.velocity_mps.max
            ),
            (5e-4, 1e-3)
        );
        assert_eq!(slow.reference.changes.velocity_mps.max, 1e-3);
        let crawl = e.clone().fit_to_machine(1e5, 1.28e7, 2e-4).reference;
        assert_eq!(
            (crawl.velocity_mps.min, crawl.velocity_mps.max),
            (2e-4, 2e-4)
        );
        let fast = e.clone().fit_to_machine(1e5, 1.28e7, 5e-3);
        assert_eq!(fast.reference, e.reference);
        for i in 0..20 {
            let v = slow.sample(1, i).reference.and_then(|r| r.velocity_mps);
            assert!(v.is_some_and(|v| (5e-4..=1e-3).contains(&v)), "{v:?}");
        }
        assert_eq!(e.load.steps.delta_n.max, 1.5e6);
        assert_eq!(e.load.ramps.rate_n_per_s.max, 5e5);
        assert_eq!((e.model.scale.min, e.model.scale.max), (0.7, 1.3));
        assert_eq!(
            e.timing.command_delay_samples,
            CountRange { min: 1, max: 3 }
        );
        // It says the same thing written back out.
        let back = Envelope::parse(&toml::to_string(&e).expect("serialises"), "back.toml")
            .expect("round trip");
        assert_eq!(back, e);
    }

    #[test]
    fn sampling_is_a_function_of_seed_and_index() {
        let e = env();
        let a: Vec<Scenario> = (0..50).map(|i| e.sample(7, i)).collect();
        // Any row regenerated alone, in any order.
        for i in (0..50).rev() {
            assert_eq!(e.sample(7, i), a[i as usize]);
        }
        assert_ne!(e.sample(7, 3), e.sample(8, 3));
        assert_ne!(e.sample(7, 3), e.sample(7, 4));
    }

    #[test]
    fn every_sample_validates_round_trips_and_respects_its_ranges() {
        let e = env().fit_to_machine(1e5, 1.28e7, 5e-3);
        let within = |x: f64, r: Range| x >= r.min && x <= r.max;
        let (mut steps, mut ramps, mut changes) = (0, 0, 0);
        for i in 0..500 {
            let s = e.sample(1, i);
            s.validate("s.toml").expect("valid");
            let back = Scenario::parse(&s.to_toml(), "back.toml").expect("round trip");
            assert_eq!(back, s, "{}", s.to_toml());
            let l = s.load.as_ref().expect("load");
            let f0 = l.earth_pressure_n.expect("F0");
            assert!(within(f0, e.load.earth_pressure_n));
            let count = |n: usize, r: CountRange| n >= r.min as usize && n <= r.max as usize;
            assert!(count(l.steps.len(), e.load.steps.count));
            assert!(count(l.ramps.len(), e.load.ramps.count));
            steps += l.steps.len();
            ramps += l.ramps.len();
            for st in &l.steps {
                assert!(within(st.t_s, e.load.steps.t_s));
                assert!(st.delta_n.abs() <= e.load.steps.delta_n.max);
            }
            for (k, r) in l.ramps.iter().enumerate() {
                assert!(within(r.duration_s, e.load.ramps.duration_s));
                assert!(r.t_s >= e.load.ramps.t_s.min);
                assert!(r.t_s + r.duration_s <= e.load.ramps.t_s.max * (1.0 + 1e-9));
                let rate = r.delta_n / r.duration_s;
                assert!(
                    rate.abs() <= e.load.ramps.rate_n_per_s.max * (1.0 + 1e-5),
                    "{rate}"
                );
                if k > 0 {
                    let p = &l.ramps[k - 1];
                    assert!(r.t_s >= p.t_s + p.duration_s - 1e-9, "ramps overlap");
                }
            }
            let (lo, hi) = extremes(f0, &l.steps, &l.ramps);
            assert!(
                lo >= e.load.earth_pressure_n.min - 1.0 && hi <= e.load.earth_pressure_n.max + 1.0,
                "F(t) leaves the range: [{lo}, {hi}]"
            );
            assert!(within(
                l.random_walk_n_per_sqrt_s,
                e.load.random_walk_n_per_sqrt_s
            ));
            let f_u0 = s.start.and_then(|st| st.f_u0_n).expect("f_u0");
            assert!(within(f_u0, e.start.f_u0_n.expect("range")));
            let r = s.reference.as_ref().expect("reference");
            assert!(within(r.velocity_mps.expect("v"), e.reference.velocity_mps));
            assert!(count(r.velocity_changes.len(), e.reference.changes.count));
            changes += r.velocity_changes.len();
            for c in &r.velocity_changes {
                assert!(within(c.t_s, e.reference.changes.t_s));
                assert!(within(c.velocity_mps, e.reference.changes.velocity_mps));
            }
            for x in s.model.expect("model").scale.as_array() {
                assert!(within(x, e.model.scale));
            }
            let se = s.sensors.expect("sensors");
            assert!(within(se.noise_x1_m.expect("n1"), e.sensors.noise_x1_m));
            assert!(within(se.noise_x2_mps.expect("n2"), e.sensors.noise_x2_mps));
            assert!(within(
                se.quantization_x1_m.expect("q"),
                e.sensors.quantization_x1_m
            ));
            let d = s
                .timing
                .as_ref()
                .and_then(|t| t.command_delay_samples)
                .expect("delay");
            assert!((1..=3).contains(&d));
            let j = s.timing.as_ref().and_then(|t| t.jitter).expect("jitter");
            let je = e.timing.jitter.expect("the default envelope has jitter");
            assert!(within(j.wake_median_us, je.wake_median_us));
            assert!(within(j.wake_p99_us, je.wake_p99_us));
            assert!(within(j.stall_probability, je.stall_probability));
            if j.stall_probability > 0.0 {
                assert!(within(j.stall_max_us.expect("stall max"), je.stall_max_us));
            }
            assert!(within(j.late_probability, je.late_probability));
            assert!(count(j.late_max_samples as usize, je.late_max_samples));
        }
        // The envelope's optional parts occur.
        assert!(
            steps > 100 && ramps > 100 && changes > 50,
            "{steps} {ramps} {changes}"
        );
    }

    #[test]
    fn log_ranges_spread_over_decades() {
        let e = env();
        assert!(e.load.random_walk_n_per_sqrt_s.log);
        let w: Vec<f64> = (0..400)
            .map(|i| e.sample(3, i).load.expect("load").random_walk_n_per_sqrt_s)
            .collect();
        let r = e.load.random_walk_n_per_sqrt_s;
        let mid = (r.min * r.max).sqrt();
        let below = w.iter().filter(|&&x| x < mid).count();
        assert!(
            (150..250).contains(&below),
            "{below} of 400 below the geometric mean"
        );
    }

    #[test]
    fn timing_events_and_mass_are_drawn_when_the_envelope_has_them() {
        let text = format!(
            "{DEFAULT_ENVELOPE_TOML}\n[timing.events]\ncount = {{ min = 2, max = 2 }}\nkinds = [\"late\", \"stall\"]\nt_s = {{ min = 5.0, max = 20.0 }}\nduration_s = {{ min = 0.002, max = 0.01 }}\nlate_samples = {{ min = 1, max = 3 }}\n\n[mass]\nbase_kg = {{ min = 3e5, max = 5e5 }}\n"
        );
        let e = Envelope::parse(&text, "e.toml").expect("valid");
        for i in 0..20 {
            let s = e.sample(1, i);
            s.validate("s.toml").expect("valid");
            let ev = &s.timing.as_ref().expect("timing").events;
            assert_eq!(ev.len(), 2);
            let b = s.mass.and_then(|m| m.base_kg).expect("mass");
            assert!((3e5..=5e5).contains(&b));
            assert_eq!(
                Scenario::parse(&s.to_toml(), "b.toml").expect("round trip"),
                s
            );
        }
    }

    #[test]
    fn errors_name_the_file_the_key_and_the_range() {
        let cases = [
            (
                "earth_pressure_n = { min = 4.0e6, max = 11.0e6 }",
                "earth_pressure_n = { min = 12.0e6, max = 11.0e6 }",
                "load.earth_pressure_n.max",
            ),
            (
                "random_walk_n_per_sqrt_s = { min = 1.0e2",
                "random_walk_n_per_sqrt_s = { min = 0.0",
                "load.random_walk_n_per_sqrt_s.min",
            ),
            (
                "scale = { min = 0.7, max = 1.3 }",
                "scale = { min = 0.0, max = 1.3 }",
                "model.scale.min",
            ),
            (
                "command_delay_samples = { min = 1, max = 3 }",
                "command_delay_samples = { min = 1, max = 99 }",
                "timing.command_delay_samples.max",
            ),
            (
                "duration_s = { min = 2.0, max = 10.0 }",
                "duration_s = { min = 2.0, max = 30.0 }",
                "load.ramps.duration_s.max",
            ),
            (
                "scale = { min = 0.7, max = 1.3 }",
                "scale = { min = 0.7, max = 1.3, lg = true }",
                "model.scale",
            ),
            ("duration_s = 60.0", "duraton_s = 60.0", "duraton_s"),
            (
                "wake_p99_us = { min = 90.0, max = 400.0 }",
                "wake_p99_us = { min = 50.0, max = 400.0 }",
                "timing.jitter.wake_p99_us.min",
            ),
            (
                "stall_max_us = { min = 5.0e3, max = 2.0e4 }",
                "stall_max_us = { min = 300.0, max = 2.0e4 }",
                "timing.jitter.stall_max_us.min",
            ),
            (
                "late_probability = { min = 0.0, max = 0.005 }",
                "late_probability = { min = 0.0, max = 2.0 }",
                "timing.jitter.late_probability.max",
            ),
            (
                "late_max_samples = { min = 1, max = 3 }",
                "late_max_samples = { min = 0, max = 3 }",
                "timing.jitter.late_max_samples.min",
            ),
        ];
        for (from, to, key) in cases {
            assert!(DEFAULT_ENVELOPE_TOML.contains(from), "{from}");
            let text = DEFAULT_ENVELOPE_TOML.replacen(from, to, 1);
            let e = Envelope::parse(&text, "e.toml").expect_err(to).to_string();
            assert!(e.starts_with("e.toml"), "{e}");
            assert!(e.contains(key), "{to}: {e}");
        }
        // The allowed range is stated.
        let text = DEFAULT_ENVELOPE_TOML.replacen(
            "command_delay_samples = { min = 1, max = 3 }",
            "command_delay_samples = { min = 1, max = 99 }",
            1,
        );
        let e = Envelope::parse(&text, "e.toml")
            .expect_err("bad")
            .to_string();
        assert!(e.contains("[0, 16]"), "{e}");
    }

    #[test]
    fn feasibility_follows_spec_7() {
        let p = PlantParams::PAPER;
        let (f_min, p_max) = (1e5, 1.28e7);
        let at = |f: f64, v: f64| Scenario {
            load: Some(LoadSection {
                earth_pressure_n: Some(f),
                ..LoadSection::default()
            }),
            reference: Some(ReferenceSection {
                velocity_mps: Some(v),
                velocity_changes: vec![],
            }),
            ..Scenario::default()
        };
        // SPEC §7: at 1 mm/s feasible up to about 7.7 MN.
        assert!(feasibility(&at(7.5e6, 1e-3), &p, 1e-3, 60.0, f_min, p_max).feasible);
        let hard = feasibility(&at(8.0e6, 1e-3), &p, 1e-3, 60.0, f_min, p_max);
        assert!(!hard.feasible);
        assert_eq!(hard.first_infeasible_s, Some(0.0));
        assert!(feasibility(&at(9.0e6, 5e-4), &p, 1e-3, 60.0, f_min, p_max).feasible);
        // A step into harder ground makes it infeasible from the step on.
        let mut s = at(7.0e6, 1e-3);
        s.load.as_mut().expect("load").steps = vec![StepSpec {
            t_s: 20.0,
            delta_n: 1.5e6,
        }];
        let f = feasibility(&s, &p, 1e-3, 60.0, f_min, p_max);
        assert!(!f.feasible);
        assert_eq!(f.first_infeasible_s, Some(20.0));
        assert!((f.f_need_max_n - p.thrust_needed(8.5e6, 1e-3)).abs() < 1.0);
        // ... unless the run ends first, or the setpoint drops in time.
        assert!(feasibility(&s, &p, 1e-3, 60.0, f_min, p_max).f_need_min_n > 0.0);
        let mut short = s.clone();
        short.duration_s = Some(15.0);
        assert!(feasibility(&short, &p, 1e-3, 60.0, f_min, p_max).feasible);
        s.reference.as_mut().expect("r").velocity_changes = vec![VelocityChange {
            t_s: 19.0,
            velocity_mps: 5e-4,
        }];
        assert!(feasibility(&s, &p, 1e-3, 60.0, f_min, p_max).feasible);
        // No scenario: the configuration's case (the paper's F = 7.77 MN is
        // just too hard for 1 mm/s with 2 % margin, SPEC §7).
        let none = Scenario::default();
        assert!(feasibility(&none, &p, 5e-4, 60.0, f_min, p_max).feasible);
        assert!(!feasibility(&none, &p, 1e-3, 60.0, f_min, p_max).feasible);
    }

    #[test]
    fn the_default_envelope_holds_feasible_and_infeasible_cases() {
        let e = env();
        let p = PlantParams::PAPER;
        let n = (0..300)
            .filter(|&i| feasibility(&e.sample(1, i), &p, 1e-3, 60.0, 1e5, 1.28e7).feasible)
            .count();
        assert!((60..290).contains(&n), "{n} of 300 feasible");
    }

    /// Stroke-only machines are drawn with the stated probability; the other
    /// draws do not move (their own streams), and without the key every
    /// scenario has a velocity sensor as before.
    #[test]
    fn stroke_only_machines_are_drawn_with_their_probability() {
        let base = Envelope::parse(DEFAULT_ENVELOPE_TOML, "e.toml").expect("valid");
        assert_eq!(base.sensors.stroke_only_probability, None);
        let mut e = base.clone();
        e.sensors.stroke_only_probability = Some(0.5);
        let mut derived = 0;
        for i in 0..200 {
            let (a, mut b) = (base.sample(1, i), e.sample(1, i));
            assert_eq!(a.sensors.expect("s").velocity, VelocitySource::Measured);
            let bs = b.sensors.as_mut().expect("s");
            if bs.velocity == VelocitySource::Derived {
                derived += 1;
                b.validate("s.toml").expect("valid");
                assert_eq!(
                    Scenario::parse(&b.to_toml(), "b.toml").expect("round trip"),
                    b
                );
                b.sensors.as_mut().expect("s").velocity = VelocitySource::Measured;
            }
            assert_eq!(a, b, "scenario {i}");
        }
        assert!((70..=130).contains(&derived), "{derived} of 200");
        e.sensors.stroke_only_probability = Some(1.5);
        let text = toml::to_string(&e).expect("serialises");
        let err = Envelope::parse(&text, "e.toml")
            .expect_err("1.5")
            .to_string();
        assert!(err.contains("sensors.stroke_only_probability"), "{err}");
    }
}
