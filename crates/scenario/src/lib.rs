//! Scenarios: what one run of the machine meets that its configuration does
//! not say. The ground (the earth pressure F(t), unknown to the controller),
//! the thrust on the cylinders when the cycle starts, setpoint changes, a
//! controller model that differs from the machine, the mass, the sensors and
//! the timing of the link. A scenario file overlays a configuration file for
//! one run: `shield-workbench simulate --scenario`, `check-config --scenario`
//! and `plant-emulator --scenario` read the same file, so the same geology is
//! studied offline and driven live through the stack.
//!
//! This crate holds the file format, its validation and its TOML form (a
//! sampled scenario is written back out so any campaign row can be re-run
//! alone). Applying a scenario to a process's configuration is that
//! process's business: the controller and the emulator read different
//! parts.

use serde::{Deserialize, Serialize};
use shield_config::{ConfigError, EmulatorConfig, Validator, parse_toml, read_file};
use shield_plant::{LoadProfile, LoadRamp, LoadStep, MAX_LOAD_EVENTS};
use shield_plant_config::PlantConfig;

pub mod envelope;

/// Most setpoint changes and timing events a scenario holds.
pub const MAX_SCENARIO_EVENTS: usize = 64;

/// One scenario, as written (every section optional; an absent key leaves
/// the configuration's value).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// A name for reports (optional).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Simulated time of a run [s] (replaces `simulate.duration_s`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// The earth pressure F(t).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub load: Option<LoadSection>,
    /// The start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start: Option<StartSection>,
    /// The setpoint and its changes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<ReferenceSection>,
    /// The controller's nominal model against the machine's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelSection>,
    /// The machine's mass.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass: Option<MassSection>,
    /// The sensors.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensors: Option<SensorSection>,
    /// The link's timing (loopback link only: simulate, check-config, campaigns).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timing: Option<TimingSection>,
}

/// `[load]`: F(t) = earth_pressure_n + steps + ramps + random walk [N].
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadSection {
    /// F at t = 0 [N] (replaces `plant.earth_pressure_n`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub earth_pressure_n: Option<f64>,
    /// Sudden changes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub steps: Vec<StepSpec>,
    /// Gradual changes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ramps: Vec<RampSpec>,
    /// Slow geology noise [N/sqrt(s)] (0 = none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub random_walk_n_per_sqrt_s: f64,
    /// Seed of the random walk.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub seed: u64,
}

/// A step of F by `delta_n` at `t_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepSpec {
    /// Time [s].
    pub t_s: f64,
    /// Change [N].
    pub delta_n: f64,
}

/// A ramp of F by `delta_n` over `duration_s` from `t_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RampSpec {
    /// Start [s].
    pub t_s: f64,
    /// Length [s] (> 0).
    pub duration_s: f64,
    /// Total change [N].
    pub delta_n: f64,
}

/// `[start]`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartSection {
    /// Thrust on the cylinders when the cycle starts [N] (replaces
    /// `actuator.f_u0_n`; in (0, P_max]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub f_u0_n: Option<f64>,
}

/// `[reference]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceSection {
    /// The setpoint at the start [m/s] (replaces `reference.velocity_mps`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_mps: Option<f64>,
    /// Setpoint changes during the run, sent as an operator would send them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub velocity_changes: Vec<VelocityChange>,
}

/// A setpoint change at `t_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VelocityChange {
    /// Time [s].
    pub t_s: f64,
    /// New setpoint [m/s] (in [0, reference.velocity_max_mps]).
    pub velocity_mps: f64,
}

/// `[model]`: the controller's nominal LuGre model is the machine's times
/// these factors (the machine's friction is never known exactly).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// The factors.
    #[serde(default)]
    pub scale: ModelScale,
}

/// Factors of the controller's model over the machine's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelScale {
    /// Coulomb friction F_c.
    #[serde(default = "unit")]
    pub fc: f64,
    /// Static friction F_s (the model's F_s is kept >= its F_c).
    #[serde(default = "unit")]
    pub fs: f64,
    /// Bristle stiffness sigma0.
    #[serde(default = "unit")]
    pub sigma0: f64,
    /// Bristle damping sigma1.
    #[serde(default = "unit")]
    pub sigma1: f64,
    /// Viscous friction sigma2.
    #[serde(default = "unit")]
    pub sigma2: f64,
    /// Stribeck velocity v_s.
    #[serde(default = "unit")]
    pub vs: f64,
}

impl Default for ModelScale {
    fn default() -> Self {
        Self::UNIT
    }
}

impl ModelScale {
    /// The model the configuration states.
    pub const UNIT: ModelScale = ModelScale {
        fc: 1.0,
        fs: 1.0,
        sigma0: 1.0,
        sigma1: 1.0,
        sigma2: 1.0,
        vs: 1.0,
    };

    /// The factors in the order fc, fs, sigma0, sigma1, sigma2, vs.
    pub fn as_array(&self) -> [f64; 6] {
        [
            self.fc,
            self.fs,
            self.sigma0,
            self.sigma1,
            self.sigma2,
            self.vs,
        ]
    }

    /// Key names in the order of [`ModelScale::as_array`].
    pub const KEYS: [&'static str; 6] = ["fc", "fs", "sigma0", "sigma1", "sigma2", "vs"];
}

/// `[mass]`: m(t) = base + amplitude sin(omega t) [kg].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MassSection {
    /// Base mass [kg] (replaces `plant.mass_base_kg`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_kg: Option<f64>,
    /// Amplitude [kg] (replaces `plant.mass_amplitude_kg`; below the base).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub amplitude_kg: Option<f64>,
    /// Angular frequency [rad/s] (replaces `plant.mass_omega_rad_per_s`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub omega_rad_per_s: Option<f64>,
}

/// Where the controller's velocity comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VelocitySource {
    /// A velocity sensor (the paper's assumption).
    #[default]
    Measured,
    /// A stroke sensor only: the controller estimates the velocity from
    /// displacement (the controller's `sensors.velocity = "derived"`; the
    /// loopback then sends no velocity).
    Derived,
}

/// `[sensors]`: replaces the `[emulator]` sensor keys.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSection {
    /// Displacement noise, standard deviation [m].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_x1_m: Option<f64>,
    /// Velocity noise, standard deviation [m/s].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_x2_mps: Option<f64>,
    /// Displacement quantisation step [m] (0 = none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quantization_x1_m: Option<f64>,
    /// Seed of the noise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Samples between the plant's state and the controller seeing it
    /// (the measurement path; the command path is `timing.command_delay_samples`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delay_samples: Option<u32>,
    /// Velocity source.
    #[serde(default, skip_serializing_if = "is_measured")]
    pub velocity: VelocitySource,
}

/// What goes wrong with the link in a timing event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimingKind {
    /// Samples arrive `late_samples` late.
    Late,
    /// Samples are lost.
    Lost,
    /// The upstream sampling clock freezes (old time of validity).
    Stale,
    /// The controller's own cycle stalls (no command is sent).
    Stall,
}

/// One timing event over [t_s, t_s + duration_s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingEvent {
    /// Start [s].
    pub t_s: f64,
    /// Length [s] (> 0).
    pub duration_s: f64,
    /// What happens.
    pub kind: TimingKind,
    /// For `late`: how late [samples] (>= 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub late_samples: Option<u32>,
}

/// `[timing]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingSection {
    /// Samples between a command and the plant acting on it (replaces
    /// `cycle.delay_samples`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command_delay_samples: Option<u32>,
    /// Link events.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub events: Vec<TimingEvent>,
    /// Random timing over the whole run (absent: every cycle wakes at its
    /// deadline and every sample is on time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jitter: Option<JitterSection>,
}

/// `[timing.jitter]`: the timing a real industrial PC shows, over the whole
/// run. The wake-up latency of each cycle is log-normal, fitted to its
/// median and 99th percentile, except that with `stall_probability` a
/// cycle meets a stall instead (a hypervisor's or an SMI's), drawn
/// log-uniformly in [`wake_p99_us`, `stall_max_us`]; a latency beyond a
/// period skips deadlines as the real run loop does. Each sample arrives
/// 1 ..= `late_max_samples` periods late with `late_probability` (and holds
/// the samples behind it: the link is FIFO). Seeded by `seed` alone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JitterSection {
    /// Median wake-up latency [us] (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub wake_median_us: f64,
    /// 99th percentile of the wake-up latency outside stalls [us].
    #[serde(default, skip_serializing_if = "is_zero")]
    pub wake_p99_us: f64,
    /// Probability per cycle of a stall instead of a log-normal wake-up.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub stall_probability: f64,
    /// Longest stall [us] (required with a stall probability).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stall_max_us: Option<f64>,
    /// Probability per sample that it arrives late.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub late_probability: f64,
    /// A late sample is 1 ..= this many periods late (uniform).
    #[serde(default = "one_u32", skip_serializing_if = "is_one_u32")]
    pub late_max_samples: u32,
    /// Seed of the jitter (independent of the load's and the sensors').
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub seed: u64,
}

impl Default for JitterSection {
    fn default() -> Self {
        Self {
            wake_median_us: 0.0,
            wake_p99_us: 0.0,
            stall_probability: 0.0,
            stall_max_us: None,
            late_probability: 0.0,
            late_max_samples: 1,
            seed: 1,
        }
    }
}

/// Largest `timing.jitter.wake_median_us` [us].
pub const MAX_WAKE_MEDIAN_US: f64 = 1e5;
/// Largest `timing.jitter.wake_p99_us` and `stall_max_us` [us].
pub const MAX_WAKE_US: f64 = 1e6;
/// Largest `timing.jitter.stall_probability`.
pub const MAX_STALL_PROBABILITY: f64 = 0.1;
/// Largest `timing.jitter.late_max_samples` (and `late_samples` of an event).
pub const MAX_LATE_SAMPLES: u32 = 1000;

impl JitterSection {
    /// The checks of `[timing.jitter]`; keys are named under `prefix`.
    pub fn validate(&self, v: &Validator<'_>, prefix: &str) -> Result<(), ConfigError> {
        let key = |k: &str| format!("{prefix}.{k}");
        v.range(
            &key("wake_median_us"),
            self.wake_median_us,
            0.0,
            MAX_WAKE_MEDIAN_US,
        )?;
        let med = self.wake_median_us;
        if med == 0.0 {
            if self.wake_p99_us != 0.0 {
                return Err(v.err(
                    &key("wake_p99_us"),
                    self.wake_p99_us,
                    &format!(
                        "must be 0 with {prefix}.wake_median_us = 0 (a latency of median 0 is 0)"
                    ),
                ));
            }
        } else if !(self.wake_p99_us.is_finite()
            && self.wake_p99_us >= med
            && self.wake_p99_us <= MAX_WAKE_US)
        {
            return Err(v.err(
                &key("wake_p99_us"),
                self.wake_p99_us,
                &format!("must be in [{prefix}.wake_median_us = {med}, {MAX_WAKE_US}]"),
            ));
        }
        v.range(
            &key("stall_probability"),
            self.stall_probability,
            0.0,
            MAX_STALL_PROBABILITY,
        )?;
        match self.stall_max_us {
            None if self.stall_probability > 0.0 => {
                return Err(v.err(
                    &key("stall_max_us"),
                    "missing",
                    &format!(
                        "a stall says how long it can be: in [{prefix}.wake_p99_us, {MAX_WAKE_US}]"
                    ),
                ));
            }
            None => {}
            Some(m) => {
                let p99 = self.wake_p99_us;
                if p99 <= 0.0 && self.stall_probability > 0.0 {
                    return Err(v.err(
                        &key("wake_p99_us"),
                        p99,
                        "must be > 0 with stalls: they are drawn log-uniformly from it to stall_max_us",
                    ));
                }
                if !(m.is_finite() && m >= p99 && m <= MAX_WAKE_US) {
                    return Err(v.err(
                        &key("stall_max_us"),
                        m,
                        &format!("must be in [{prefix}.wake_p99_us = {p99}, {MAX_WAKE_US}]"),
                    ));
                }
            }
        }
        v.range(&key("late_probability"), self.late_probability, 0.0, 1.0)?;
        v.int(
            &key("late_max_samples"),
            i64::from(self.late_max_samples),
            1,
            i64::from(MAX_LATE_SAMPLES),
        )?;
        Ok(())
    }
}

fn one() -> u64 {
    1
}
fn one_u32() -> u32 {
    1
}
#[allow(clippy::trivially_copy_pass_by_ref)]
fn is_one_u32(v: &u32) -> bool {
    *v == 1
}
fn unit() -> f64 {
    1.0
}
#[allow(clippy::trivially_copy_pass_by_ref)]
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}
#[allow(clippy::trivially_copy_pass_by_ref)]
fn is_one(v: &u64) -> bool {
    *v == 1
}
#[allow(clippy::trivially_copy_pass_by_ref)]
fn is_measured(v: &VelocitySource) -> bool {
    *v == VelocitySource::Measured
}

/// Longest delay of either path [samples].
pub const MAX_DELAY_SAMPLES: u32 = 16;

impl Scenario {
    /// Read, parse and validate a scenario file.
    pub fn load(path: &std::path::Path) -> Result<Scenario, ConfigError> {
        let (text, file) = read_file(path)?;
        Self::parse(&text, &file)
    }

    /// Parse and validate TOML text; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<Scenario, ConfigError> {
        let s: Scenario = parse_toml(text, file)?;
        s.validate(file)?;
        Ok(s)
    }

    /// The scenario as a TOML file (parses back to the same scenario).
    pub fn to_toml(&self) -> String {
        // Every field is a plain number, string, table or array of tables:
        // serialisation cannot fail.
        toml::to_string(self).expect("a scenario always serialises")
    }

    /// The checks that need no configuration (ranges against P_max or
    /// V_max are checked where the scenario meets its configuration).
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let v = Validator::new(file);
        if let Some(d) = self.duration_s {
            v.range("duration_s", d, 1e-3, 1e7)?;
        }
        if let Some(l) = &self.load {
            if let Some(f) = l.earth_pressure_n {
                v.nonneg("load.earth_pressure_n", f)?;
            }
            if l.steps.len() > MAX_LOAD_EVENTS {
                return Err(v.err(
                    "load.steps",
                    format!("{} steps", l.steps.len()),
                    &format!("at most {MAX_LOAD_EVENTS}"),
                ));
            }
            if l.ramps.len() > MAX_LOAD_EVENTS {
                return Err(v.err(
                    "load.ramps",
                    format!("{} ramps", l.ramps.len()),
                    &format!("at most {MAX_LOAD_EVENTS}"),
                ));
            }
            for (i, s) in l.steps.iter().enumerate() {
                v.nonneg(&format!("load.steps[{i}].t_s"), s.t_s)?;
                v.finite(&format!("load.steps[{i}].delta_n"), s.delta_n)?;
            }
            for (i, r) in l.ramps.iter().enumerate() {
                v.nonneg(&format!("load.ramps[{i}].t_s"), r.t_s)?;
                v.pos(&format!("load.ramps[{i}].duration_s"), r.duration_s)?;
                v.finite(&format!("load.ramps[{i}].delta_n"), r.delta_n)?;
            }
            v.nonneg("load.random_walk_n_per_sqrt_s", l.random_walk_n_per_sqrt_s)?;
        }
        if let Some(r) = &self.reference {
            if let Some(x) = r.velocity_mps {
                v.nonneg("reference.velocity_mps", x)?;
            }
            check_count(&v, "reference.velocity_changes", r.velocity_changes.len())?;
            for (i, c) in r.velocity_changes.iter().enumerate() {
                v.nonneg(&format!("reference.velocity_changes[{i}].t_s"), c.t_s)?;
                v.nonneg(
                    &format!("reference.velocity_changes[{i}].velocity_mps"),
                    c.velocity_mps,
                )?;
            }
        }
        if let Some(m) = &self.model {
            for (k, x) in ModelScale::KEYS.iter().zip(m.scale.as_array()) {
                v.range(&format!("model.scale.{k}"), x, 0.1, 10.0)?;
            }
        }
        if let Some(m) = &self.mass {
            if let Some(b) = m.base_kg {
                v.pos("mass.base_kg", b)?;
            }
            if let Some(a) = m.amplitude_kg {
                v.nonneg("mass.amplitude_kg", a)?;
            }
            if let Some(w) = m.omega_rad_per_s {
                v.nonneg("mass.omega_rad_per_s", w)?;
            }
        }
        if let Some(s) = &self.sensors {
            if let Some(x) = s.noise_x1_m {
                v.range("sensors.noise_x1_m", x, 0.0, 1e-2)?;
            }
            if let Some(x) = s.noise_x2_mps {
                v.range("sensors.noise_x2_mps", x, 0.0, 1e-2)?;
            }
            if let Some(x) = s.quantization_x1_m {
                v.range("sensors.quantization_x1_m", x, 0.0, 1e-2)?;
            }
            if let Some(d) = s.delay_samples {
                v.int(
                    "sensors.delay_samples",
                    i64::from(d),
                    0,
                    i64::from(MAX_DELAY_SAMPLES),
                )?;
            }
        }
        if let Some(t) = &self.timing {
            if let Some(d) = t.command_delay_samples {
                v.int(
                    "timing.command_delay_samples",
                    i64::from(d),
                    0,
                    i64::from(MAX_DELAY_SAMPLES),
                )?;
            }
            check_count(&v, "timing.events", t.events.len())?;
            for (i, e) in t.events.iter().enumerate() {
                let key = |k: &str| format!("timing.events[{i}].{k}");
                v.nonneg(&key("t_s"), e.t_s)?;
                v.range(&key("duration_s"), e.duration_s, 1e-6, 3600.0)?;
                match (e.kind, e.late_samples) {
                    (TimingKind::Late, None) => {
                        return Err(v.err(
                            &key("late_samples"),
                            "missing",
                            "a late event says how late: late_samples = 1 .. 1000",
                        ));
                    }
                    (TimingKind::Late, Some(n)) => {
                        v.int(&key("late_samples"), i64::from(n), 1, 1000)?;
                    }
                    (_, Some(_)) => {
                        return Err(v.err(
                            &key("late_samples"),
                            "given",
                            "only a kind = \"late\" event has late_samples",
                        ));
                    }
                    (_, None) => {}
                }
            }
            if let Some(j) = &t.jitter {
                j.validate(&v, "timing.jitter")?;
            }
        }
        Ok(())
    }

    /// The load profile of `[load]` on top of the configured constant
    /// `configured_n` (None: no `[load]`, the configured constant).
    pub fn load_profile(&self, configured_n: f64) -> LoadProfile {
        let Some(l) = &self.load else {
            return LoadProfile::constant(configured_n);
        };
        let steps: Vec<LoadStep> = l
            .steps
            .iter()
            .map(|s| LoadStep {
                t_s: s.t_s,
                delta_n: s.delta_n,
            })
            .collect();
        let ramps: Vec<LoadRamp> = l
            .ramps
            .iter()
            .map(|r| LoadRamp {
                t_s: r.t_s,
                duration_s: r.duration_s,
                delta_n: r.delta_n,
            })
            .collect();
        // validate() has checked counts and values: the profile builds.
        LoadProfile::new(
            l.earth_pressure_n.unwrap_or(configured_n),
            &steps,
            &ramps,
            l.random_walk_n_per_sqrt_s,
            l.seed,
        )
        .expect("a validated [load] builds its profile")
    }

    /// Overlay the machine's sections, `[load]` and `[mass]`, on the plant
    /// `plant` (the truth: the emulator's plant, the controller's loopback
    /// plant). `[load]` replaces the constant `plant.earth_pressure_n` by
    /// F(t) (and `params.earth_pressure_n` by F(0)); `[mass]` replaces the
    /// keys it gives. Errors name `file` and the key (an amplitude not below
    /// the base mass, with either taken from the configuration).
    pub fn apply_to_plant(&self, plant: &mut PlantConfig, file: &str) -> Result<(), ConfigError> {
        if self.load.is_some() {
            plant.load = self.load_profile(plant.params.earth_pressure_n);
            plant.params.earth_pressure_n = plant.load.at(0.0);
        }
        if let Some(m) = self.mass {
            let p = &mut plant.params;
            if let Some(b) = m.base_kg {
                p.mass_base_kg = b;
            }
            if let Some(a) = m.amplitude_kg {
                p.mass_amplitude_kg = a;
            }
            if let Some(w) = m.omega_rad_per_s {
                p.mass_omega_rad_per_s = w;
            }
            if p.mass_amplitude_kg >= p.mass_base_kg {
                return Err(Validator::new(file).err(
                    "mass.amplitude_kg",
                    p.mass_amplitude_kg,
                    &format!("must be below the base mass ({} kg)", p.mass_base_kg),
                ));
            }
        }
        Ok(())
    }

    /// Overlay the noise, quantisation and seed of `[sensors]` on the
    /// sensor keys of `[emulator]` (absent keys keep the configuration's).
    /// The measurement delay is not a key of `[emulator]`: each reader of
    /// `sensors.delay_samples` decides what it can do with it.
    pub fn apply_to_sensors(&self, e: &mut EmulatorConfig) {
        if let Some(s) = self.sensors {
            e.noise_x1_m = s.noise_x1_m.unwrap_or(e.noise_x1_m);
            e.noise_x2_mps = s.noise_x2_mps.unwrap_or(e.noise_x2_mps);
            e.quantization_x1_m = s.quantization_x1_m.unwrap_or(e.quantization_x1_m);
            e.noise_seed = s.seed.unwrap_or(e.noise_seed);
        }
    }

    /// Windows [start, end] [s] in which something happens to the machine
    /// (a load step, a ramp, a setpoint change, a link event), sorted by
    /// start: a run is judged settled some time after the end of each.
    /// `[timing.jitter]` opens no window: it acts over the whole run, so a
    /// jittered run is judged settled under its jitter.
    pub fn event_windows(&self) -> Vec<(f64, f64)> {
        let mut w = Vec::new();
        if let Some(l) = &self.load {
            w.extend(l.steps.iter().map(|s| (s.t_s, s.t_s)));
            w.extend(l.ramps.iter().map(|r| (r.t_s, r.t_s + r.duration_s)));
        }
        if let Some(r) = &self.reference {
            w.extend(r.velocity_changes.iter().map(|c| (c.t_s, c.t_s)));
        }
        if let Some(tm) = &self.timing {
            w.extend(tm.events.iter().map(|e| (e.t_s, e.t_s + e.duration_s)));
        }
        w.sort_by(|a, b| a.0.total_cmp(&b.0));
        w
    }
}

fn check_count(v: &Validator<'_>, key: &str, n: usize) -> Result<(), ConfigError> {
    if n > MAX_SCENARIO_EVENTS {
        Err(v.err(
            key,
            format!("{n} entries"),
            &format!("at most {MAX_SCENARIO_EVENTS}"),
        ))
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = r#"
name = "harder ground"
duration_s = 60.0

[load]
earth_pressure_n = 9.0e6
steps = [ { t_s = 20.0, delta_n = 1.5e6 } ]
ramps = [ { t_s = 40.0, duration_s = 10.0, delta_n = -2.0e6 } ]
random_walk_n_per_sqrt_s = 0.0
seed = 1

[start]
f_u0_n = 7.77e6

[reference]
velocity_changes = [ { t_s = 30.0, velocity_mps = 0.0015 } ]

[model]
scale = { fc = 1.1, sigma2 = 0.8 }

[mass]
base_kg = 2.0e5

[sensors]
noise_x1_m = 3e-7
quantization_x1_m = 1e-6
delay_samples = 1

[timing]
command_delay_samples = 2
events = [ { t_s = 12.0, duration_s = 0.05, kind = "late", late_samples = 3 },
           { t_s = 15.0, duration_s = 0.004, kind = "stall" } ]
"#;

    #[test]
    fn the_example_parses_and_round_trips() {
        let s = Scenario::parse(EXAMPLE, "s.toml").expect("valid");
        let l = s.load.as_ref().expect("load");
        assert_eq!(l.earth_pressure_n, Some(9.0e6));
        assert_eq!(l.steps.len(), 1);
        let m = s.model.expect("model").scale;
        assert_eq!((m.fc, m.fs, m.sigma2), (1.1, 1.0, 0.8));
        assert_eq!(s.timing.as_ref().expect("timing").events.len(), 2);
        let back = Scenario::parse(&s.to_toml(), "back.toml").expect("round trip");
        assert_eq!(back, s);
        let p = s.load_profile(7.77e6);
        assert_eq!(p.at(0.0), 9.0e6);
        assert_eq!(p.at(21.0), 10.5e6);
        assert_eq!(p.at(55.0), 8.5e6);
        assert_eq!(
            s.event_windows(),
            vec![
                (12.0, 12.05),
                (15.0, 15.004),
                (20.0, 20.0),
                (30.0, 30.0),
                (40.0, 50.0)
            ]
        );
    }

    #[test]
    fn jitter_parses_round_trips_and_opens_no_window() {
        let text = "[timing]\njitter = { wake_median_us = 40.0, wake_p99_us = 150.0, stall_probability = 0.003, stall_max_us = 1.0e4, late_probability = 0.001, late_max_samples = 2, seed = 7 }\n";
        let s = Scenario::parse(text, "s.toml").expect("valid");
        let j = s.timing.as_ref().and_then(|t| t.jitter).expect("jitter");
        assert_eq!(
            j,
            JitterSection {
                wake_median_us: 40.0,
                wake_p99_us: 150.0,
                stall_probability: 0.003,
                stall_max_us: Some(1.0e4),
                late_probability: 0.001,
                late_max_samples: 2,
                seed: 7,
            }
        );
        let back = Scenario::parse(&s.to_toml(), "back.toml").expect("round trip");
        assert_eq!(back, s, "{}", s.to_toml());
        assert!(s.event_windows().is_empty(), "jitter is everywhere");
        // Every key has its default: an empty table is no jitter.
        let e = Scenario::parse("[timing.jitter]\n", "e.toml").expect("valid");
        let d = e.timing.and_then(|t| t.jitter).expect("jitter");
        assert_eq!(d, JitterSection::default());
        // The allowed range is stated.
        let err = Scenario::parse(
            "[timing.jitter]\nwake_median_us = 40.0\nwake_p99_us = 2e6\n",
            "s.toml",
        )
        .expect_err("too long")
        .to_string();
        assert!(
            err.contains("timing.jitter.wake_p99_us")
                && err.contains("[timing.jitter.wake_median_us = 40, 1000000]"),
            "{err}"
        );
    }

    #[test]
    fn an_empty_file_changes_nothing() {
        let s = Scenario::parse("", "empty.toml").expect("valid");
        assert_eq!(s, Scenario::default());
        assert!(s.load_profile(7.77e6).is_constant());
    }

    fn default_file() -> shield_config::ConfigFile {
        shield_config::ConfigFile::embedded_default()
    }

    #[test]
    fn the_machine_sections_land_on_the_plant_and_the_sensors() {
        let f = default_file();
        let base = PlantConfig::from_file(&f).expect("valid");
        let base_e = f.emulator().expect("valid");
        let s = Scenario::parse(
            "[load]\nearth_pressure_n = 9.0e6\nsteps = [ { t_s = 2.0, delta_n = 1.0e6 } ]\n\
             [mass]\nbase_kg = 3.0e5\n[sensors]\nnoise_x1_m = 3e-7\nseed = 9\ndelay_samples = 2\n",
            "s.toml",
        )
        .expect("valid");
        let mut p = base;
        s.apply_to_plant(&mut p, "s.toml").expect("valid");
        assert_eq!((p.load.at(0.0), p.load.at(2.0)), (9.0e6, 10.0e6));
        assert_eq!(p.params.earth_pressure_n, 9.0e6);
        assert_eq!(p.params.mass_base_kg, 3.0e5);
        assert_eq!(p.params.mass_amplitude_kg, base.params.mass_amplitude_kg);
        assert_eq!(p.initial, base.initial);
        let mut e = base_e;
        s.apply_to_sensors(&mut e);
        assert_eq!((e.noise_x1_m, e.noise_seed), (3e-7, 9));
        assert_eq!(e.noise_x2_mps, base_e.noise_x2_mps);
        assert_eq!(e.quantization_x1_m, base_e.quantization_x1_m);
        // An empty scenario changes nothing.
        let empty = Scenario::default();
        let mut q = base;
        empty.apply_to_plant(&mut q, "e.toml").expect("valid");
        assert_eq!(q, base);
        let mut e = base_e;
        empty.apply_to_sensors(&mut e);
        assert_eq!(e, base_e);
    }

    #[test]
    fn a_mass_amplitude_not_below_the_base_names_the_key() {
        let mut p = PlantConfig::from_file(&default_file()).expect("valid");
        let s = Scenario::parse("[mass]\nbase_kg = 1.0e3\n", "s.toml").expect("valid");
        let e = s
            .apply_to_plant(&mut p, "s.toml")
            .expect_err("amplitude")
            .to_string();
        assert!(e.starts_with("s.toml: mass.amplitude_kg"), "{e}");
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let cases = [
            ("[load]\nearth_pressure_n = -1.0\n", "load.earth_pressure_n"),
            (
                "[load]\nramps = [ { t_s = 1.0, duration_s = 0.0, delta_n = 1.0 } ]\n",
                "load.ramps[0].duration_s",
            ),
            ("[model]\nscale = { sigma0 = 0.0 }\n", "model.scale.sigma0"),
            ("[model]\nscale = { sigmaX = 1.0 }\n", "model.scale"),
            (
                "[timing]\nevents = [ { t_s = 1.0, duration_s = 0.1, kind = \"late\" } ]\n",
                "timing.events[0].late_samples",
            ),
            (
                "[timing]\nevents = [ { t_s = 1.0, duration_s = 0.1, kind = \"slow\" } ]\n",
                "timing.events[0].kind",
            ),
            ("[sensors]\nvelocity = \"guessed\"\n", "sensors"),
            ("[sensors]\ndelay_samples = 99\n", "sensors.delay_samples"),
            ("[start]\nf_u0 = 1.0\n", "start"),
            (
                "[timing.jitter]\nwake_median_us = -1.0\n",
                "timing.jitter.wake_median_us",
            ),
            (
                "[timing.jitter]\nwake_median_us = 40.0\nwake_p99_us = 30.0\n",
                "timing.jitter.wake_p99_us",
            ),
            (
                "[timing.jitter]\nwake_p99_us = 30.0\n",
                "timing.jitter.wake_p99_us",
            ),
            (
                "[timing.jitter]\nwake_median_us = 40.0\nwake_p99_us = 150.0\nstall_probability = 0.01\n",
                "timing.jitter.stall_max_us",
            ),
            (
                "[timing.jitter]\nwake_median_us = 40.0\nwake_p99_us = 150.0\nstall_probability = 0.01\nstall_max_us = 100.0\n",
                "timing.jitter.stall_max_us",
            ),
            (
                "[timing.jitter]\nstall_probability = 0.01\nstall_max_us = 100.0\n",
                "timing.jitter.wake_p99_us",
            ),
            (
                "[timing.jitter]\nwake_median_us = 40.0\nwake_p99_us = 150.0\nstall_probability = 0.5\nstall_max_us = 1e4\n",
                "timing.jitter.stall_probability",
            ),
            (
                "[timing.jitter]\nlate_probability = 1.5\n",
                "timing.jitter.late_probability",
            ),
            (
                "[timing.jitter]\nlate_max_samples = 0\n",
                "timing.jitter.late_max_samples",
            ),
            ("[timing.jitter]\nwake_p50_us = 40.0\n", "timing.jitter"),
            ("[lod]\n", "lod"),
        ];
        for (text, key) in cases {
            let e = Scenario::parse(text, "s.toml").expect_err(text).to_string();
            assert!(e.starts_with("s.toml"), "{e}");
            assert!(e.contains(key), "{text:?}: {e}");
        }
    }
}
