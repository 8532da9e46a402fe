//! Configuration: TOML files parsed in two stages, raw serde tables closed
//! to unknown keys, then a typed [`Config`] that is valid by construction.
//! Every error names the file, the key, the value and the allowed range.

mod raw;

use std::fmt;
use std::path::Path;

use shield_control::interlock::{InterlockConfig, SafeAction, ValidationLimits};
use shield_control::rbf::RbfLayout;
use shield_control::{
    BacksteppingGains, ControllerConfig, EstimatePrior, FilterStep, FrictionSource, LawKind,
    LoadObserverConfig, NominalModel, PiFfGains, ReferenceConfig,
};
use shield_plant::{LoadProfile, PlantParams, PlantState};

/// The stack's embedded default profile (the 1 kHz service profile).
pub const DEFAULT_TOML: &str = include_str!("../../../config/default.toml");
/// The paper's case (SPEC §1-2, printed gains).
pub const PAPER_TOML: &str = include_str!("../../../config/paper.toml");

/// A configuration error: one line naming file, key, value and allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read: {reason}")]
    Read {
        /// File name.
        file: String,
        /// OS error text.
        reason: String,
    },
    /// TOML syntax, unknown key, missing key or wrong type.
    #[error("{file}:{line}:{column}: {}{message}", key_prefix(.key))]
    Parse {
        /// File name.
        file: String,
        /// 1-based line (0 when the parser gave no position).
        line: usize,
        /// 1-based column (0 when the parser gave no position).
        column: usize,
        /// Dotted path of the offending key as serde walked it (`law.backstepping.c3`,
        /// `law.backstepping.r[2]`); empty for a TOML syntax error, which has no key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// A value outside its allowed range.
    #[error("{file}: {key} = {value}: {allowed}")]
    Invalid {
        /// File name.
        file: String,
        /// Dotted key path.
        key: String,
        /// The offending value as written.
        value: String,
        /// What is allowed.
        allowed: String,
    },
}

/// Plant (emulator truth) and its initial state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantConfig {
    /// Physical parameters.
    pub params: PlantParams,
    /// Initial state.
    pub initial: PlantState,
    /// Earth-pressure load F(t) the plant is integrated against (constant
    /// `plant.earth_pressure_n` unless a scenario changes it).
    pub load: LoadProfile,
}

/// Cycle timing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleConfig {
    /// Control period [s].
    pub period_s: f64,
    /// Transport delay assumed by `simulate` and the preflight [samples].
    pub delay_samples: u32,
}

/// A period in seconds as whole nanoseconds (at least 1): the one rule
/// every process uses to put a period on the monotonic clock.
pub fn period_ns(period_s: f64) -> u64 {
    (period_s * 1e9).round().max(1.0) as u64
}

impl CycleConfig {
    /// The period in whole nanoseconds.
    pub fn period_ns(&self) -> u64 {
        period_ns(self.period_s)
    }
}

/// Software-in-the-loop settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulateConfig {
    /// Default run length [s].
    pub duration_s: f64,
    /// Longest plant integration substep [s].
    pub plant_max_substep_s: f64,
    /// Start of the "after" window of the metrics [s].
    pub metrics_after_s: f64,
    /// Length of the preflight run [s].
    pub preflight_duration_s: f64,
    /// Tracking bound the preflight enforces after the window [m].
    pub preflight_max_abs_e1_m: f64,
}

/// Real-time thread settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RtConfig {
    /// CPU the cycle thread is pinned to; None = no pinning.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority of the cycle thread; None = normal scheduling.
    pub fifo_priority: Option<i32>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE).
    pub lock_memory: bool,
    /// Hold /dev/cpu_dma_latency at 0 while running.
    pub hold_cpu_dma_latency: bool,
    /// Timer slack of the cycle thread [ns]; None = leave as is.
    pub timer_slack_ns: Option<u64>,
    /// Stack bytes touched at start so the cycle never page-faults.
    pub prefault_stack_bytes: usize,
}

/// Link watchdog settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WatchdogConfig {
    /// A measurement older than this many periods is stale.
    pub stale_periods: u32,
    /// This many sequence gaps ...
    pub gap_storm_gaps: u32,
    /// ... within this many periods is a gap storm.
    pub gap_storm_window_periods: u32,
    /// No measurement for this long means the plant is lost [s].
    pub plant_lost_s: f64,
    /// This many overruns ...
    pub overrun_budget: u32,
    /// ... within this many periods exceeds the overrun budget.
    pub overrun_window_periods: u32,
}

/// How the emulator paces itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EmulatorMode {
    /// Wait for each command, integrate one period, publish.
    Lockstep,
    /// Own 1 kHz clock, sample like real sensors.
    FreeRunning,
}

/// Plant emulator settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmulatorConfig {
    /// Pacing mode.
    pub mode: EmulatorMode,
    /// Displacement noise standard deviation [m].
    pub noise_x1_m: f64,
    /// Velocity noise standard deviation [m/s].
    pub noise_x2_mps: f64,
    /// Displacement quantisation step [m] (0 = none).
    pub quantization_x1_m: f64,
    /// Noise generator seed.
    pub noise_seed: u64,
    /// No command for this long: the emulator applies its safe thrust [s].
    pub command_timeout_s: f64,
    /// Thrust the emulator (an adapter) applies without commands [N].
    pub safe_thrust_n: f64,
}

/// HMI bridge settings.
#[derive(Debug, Clone, PartialEq)]
pub struct HmiConfig {
    /// Listen address, e.g. 127.0.0.1:8080.
    pub listen: String,
    /// History kept in memory [s].
    pub history_s: f64,
    /// History sample rate [Hz].
    pub history_rate_hz: f64,
    /// Environment variable holding the operator token.
    pub token_env: String,
    /// Operator token from the file (used when the variable is unset).
    pub token: String,
}

/// A complete, validated configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Where it came from (file name or "<embedded default>").
    pub source: String,
    /// The plant the emulator integrates.
    pub plant: PlantConfig,
    /// The controller program.
    pub controller: ControllerConfig,
    /// Cycle timing.
    pub cycle: CycleConfig,
    /// Simulation settings.
    pub simulate: SimulateConfig,
    /// Real-time settings.
    pub rt: RtConfig,
    /// Watchdog settings.
    pub watchdog: WatchdogConfig,
    /// Emulator settings.
    pub emulator: EmulatorConfig,
    /// iceoryx2 prefix ("" = the default, overridable by SHIELD_IPC_PREFIX).
    pub ipc_prefix: String,
    /// Operator command limit V_max [m/s].
    pub velocity_max_mps: f64,
    /// HMI settings.
    pub hmi: HmiConfig,
}

impl Config {
    /// Load and validate a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            file: file.clone(),
            reason: e.to_string(),
        })?;
        Self::parse(&text, &file)
    }

    /// The embedded default profile.
    pub fn embedded_default() -> Config {
        // The shipped file is validated by a unit test; failing here is a build defect.
        Self::parse(DEFAULT_TOML, "<embedded default>").expect("embedded default.toml is valid")
    }

    /// Parse and validate TOML text; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<Config, ConfigError> {
        Validator { file }.build(parse_raw(text, file)?)
    }
}

/// `"key: "` before the message of a parse error, or nothing when there is no key.
fn key_prefix(key: &str) -> String {
    if key.is_empty() {
        String::new()
    } else {
        format!("{key}: ")
    }
}

/// Stage one: TOML syntax, then serde into the raw tables with the path of every key
/// tracked (`serde_path_to_error`), so an error names the key it is about instead of a
/// table guessed from the lines above it.
fn parse_raw(text: &str, file: &str) -> Result<raw::RawConfig, ConfigError> {
    let de =
        toml::Deserializer::parse(text).map_err(|e| parse_error(text, file, String::new(), &e))?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let mut key = e.path().to_string();
        // serde reports a missing key at the table that lacks it; the path is the table's.
        if let Some(field) = missing_field(e.inner().message()) {
            key = if key == "." {
                field.to_string()
            } else {
                format!("{key}.{field}")
            };
        }
        if key == "." {
            key.clear();
        }
        parse_error(text, file, key, e.inner())
    })
}

/// The field name of serde's "missing field `name`" message.
fn missing_field(message: &str) -> Option<&str> {
    message.strip_prefix("missing field `")?.split('`').next()
}

fn parse_error(text: &str, file: &str, key: String, e: &toml::de::Error) -> ConfigError {
    let (line, column) = match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            (line, column)
        }
        None => (0, 0),
    };
    ConfigError::Parse {
        file: file.to_string(),
        line,
        column,
        key,
        message: e.message().trim().replace('\n', " "),
    }
}

struct Validator<'a> {
    file: &'a str,
}

impl Validator<'_> {
    fn err(&self, key: &str, value: impl fmt::Display, allowed: &str) -> ConfigError {
        ConfigError::Invalid {
            file: self.file.to_string(),
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }

    /// Finite and strictly positive.
    fn pos(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, v, "must be finite and > 0"))
        }
    }

    /// Finite and >= 0.
    fn nonneg(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, v, "must be finite and >= 0"))
        }
    }

    /// Finite.
    fn finite(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(key, v, "must be finite"))
        }
    }

    /// Finite and in [lo, hi].
    fn range(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(self.err(key, v, &format!("must be in [{lo}, {hi}]")))
        }
    }

    /// A thrust: finite and in (0, p_max] (zero thrust lets the earth
    /// pressure push the shield back off the face).
    fn thrust(&self, key: &str, v: f64, p_max: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > 0.0 && v <= p_max {
            Ok(v)
        } else {
            Err(self.err(
                key,
                v,
                &format!("must be in (0, actuator.p_max_n = {p_max}]"),
            ))
        }
    }

    /// Integer in [lo, hi].
    fn int(&self, key: &str, v: i64, lo: i64, hi: i64) -> Result<i64, ConfigError> {
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(self.err(key, v, &format!("must be an integer in [{lo}, {hi}]")))
        }
    }

    fn build(&self, r: raw::RawConfig) -> Result<Config, ConfigError> {
        let p = &r.plant;
        let params = PlantParams {
            fc_n: self.pos("plant.fc_n", p.fc_n)?,
            fs_n: self.pos("plant.fs_n", p.fs_n)?,
            sigma0_n_per_m: self.pos("plant.sigma0_n_per_m", p.sigma0_n_per_m)?,
            sigma1_n_s_per_m: self.nonneg("plant.sigma1_n_s_per_m", p.sigma1_n_s_per_m)?,
            sigma2_n_s_per_m: self.pos("plant.sigma2_n_s_per_m", p.sigma2_n_s_per_m)?,
            vs_mps: self.pos("plant.vs_mps", p.vs_mps)?,
            earth_pressure_n: self.nonneg("plant.earth_pressure_n", p.earth_pressure_n)?,
            mass_base_kg: self.pos("plant.mass_base_kg", p.mass_base_kg)?,
            mass_amplitude_kg: self.nonneg("plant.mass_amplitude_kg", p.mass_amplitude_kg)?,
            mass_omega_rad_per_s: self
                .nonneg("plant.mass_omega_rad_per_s", p.mass_omega_rad_per_s)?,
        };
        if params.fs_n < params.fc_n {
            return Err(self.err(
                "plant.fs_n",
                params.fs_n,
                &format!("must be >= plant.fc_n = {}", params.fc_n),
            ));
        }
        let initial = PlantState {
            x1: self.finite("plant.x1_0_m", p.x1_0_m)?,
            x2: self.finite("plant.x2_0_mps", p.x2_0_mps)?,
            z: self.finite("plant.z0_m", p.z0_m)?,
        };

        let a = &r.actuator;
        let p_max = self.pos("actuator.p_max_n", a.p_max_n)?;
        let f_min = self.pos("actuator.f_min_n", a.f_min_n)?;
        if f_min >= p_max {
            return Err(self.err(
                "actuator.f_min_n",
                f_min,
                &format!("must be in (0, actuator.p_max_n = {p_max})"),
            ));
        }
        let f_u0 = self.range("actuator.f_u0_n", a.f_u0_n, f_min, p_max)?;

        let model = match &r.model {
            None => NominalModel {
                fc_n: params.fc_n,
                fs_n: params.fs_n,
                sigma0_n_per_m: params.sigma0_n_per_m,
                sigma1_n_s_per_m: params.sigma1_n_s_per_m,
                sigma2_n_s_per_m: params.sigma2_n_s_per_m,
                vs_mps: params.vs_mps,
                p_max_n: p_max,
            },
            Some(m) => NominalModel {
                fc_n: self.pos("model.fc_n", m.fc_n)?,
                fs_n: self.pos("model.fs_n", m.fs_n)?,
                sigma0_n_per_m: self.pos("model.sigma0_n_per_m", m.sigma0_n_per_m)?,
                sigma1_n_s_per_m: self.nonneg("model.sigma1_n_s_per_m", m.sigma1_n_s_per_m)?,
                sigma2_n_s_per_m: self.pos("model.sigma2_n_s_per_m", m.sigma2_n_s_per_m)?,
                vs_mps: self.pos("model.vs_mps", m.vs_mps)?,
                p_max_n: p_max,
            },
        };

        if model.fs_n < model.fc_n {
            return Err(self.err(
                "model.fs_n",
                model.fs_n,
                &format!("must be >= model.fc_n = {}", model.fc_n),
            ));
        }

        let rf = &r.reference;
        let v_max = self.pos("reference.velocity_max_mps", rf.velocity_max_mps)?;
        let reference = ReferenceConfig {
            velocity_mps: self.range("reference.velocity_mps", rf.velocity_mps, 0.0, v_max)?,
            soft_start_tau_s: self.nonneg("reference.soft_start_tau_s", rf.soft_start_tau_s)?,
            retarget_tau_s: self.pos("reference.retarget_tau_s", rf.retarget_tau_s)?,
        };

        let law = match r.law.kind.as_str() {
            "backstepping" => LawKind::Backstepping,
            "backstepping-unfiltered" => LawKind::BacksteppingUnfiltered,
            "pi-ff" => LawKind::PiFf,
            other => {
                return Err(self.err(
                    "law.kind",
                    format!("\"{other}\""),
                    "must be one of \"backstepping\", \"backstepping-unfiltered\", \"pi-ff\"",
                ));
            }
        };
        let friction = match r.law.friction_state.as_str() {
            "observer" => FrictionSource::Observer,
            "truth" => FrictionSource::Truth,
            "zero" => FrictionSource::Zero,
            other => {
                return Err(self.err(
                    "law.friction_state",
                    format!("\"{other}\""),
                    "must be one of \"observer\", \"truth\", \"zero\"",
                ));
            }
        };
        let b = &r.law.backstepping;
        let rates: [f64; 7] = b.r.as_slice().try_into().map_err(|_| {
            self.err(
                "law.backstepping.r",
                format!("{:?}", b.r),
                "must be an array of 7 adaptation rates r1..r7",
            )
        })?;
        for (i, &ri) in rates.iter().enumerate() {
            self.pos(&format!("law.backstepping.r[{i}]"), ri)?;
        }
        let centres: [f64; 7] = b.rbf_centres.as_slice().try_into().map_err(|_| {
            self.err(
                "law.backstepping.rbf_centres",
                format!("{:?}", b.rbf_centres),
                "must be an array of 7 centres",
            )
        })?;
        for (i, &ci) in centres.iter().enumerate() {
            self.finite(&format!("law.backstepping.rbf_centres[{i}]"), ci)?;
        }
        let gains = BacksteppingGains {
            kb2: self.pos("law.backstepping.kb2", b.kb2)?,
            kb3: self.pos("law.backstepping.kb3", b.kb3)?,
            a: self.pos("law.backstepping.a", b.a)?,
            b: self.pos("law.backstepping.b", b.b)?,
            c: self.nonneg("law.backstepping.c", b.c)?,
            c1: self.pos("law.backstepping.c1", b.c1)?,
            c2: self.pos("law.backstepping.c2", b.c2)?,
            c3: self.pos("law.backstepping.c3", b.c3)?,
            r: rates,
            leakage: self.pos("law.backstepping.leakage", b.leakage)?,
            md_kg_per_s: self.nonneg("law.backstepping.md_kg_per_s", b.md_kg_per_s)?,
            rbf: RbfLayout {
                centres,
                width: self.pos("law.backstepping.rbf_width", b.rbf_width)?,
            },
            anti_windup: b.anti_windup,
            filter_step: match b.filter_step.as_str() {
                "euler" => FilterStep::Euler,
                "exact" => FilterStep::Exact,
                other => {
                    return Err(self.err(
                        "law.backstepping.filter_step",
                        format!("\"{other}\""),
                        "must be \"euler\" or \"exact\"",
                    ));
                }
            },
            theta2_max: if b.theta2_max == f64::INFINITY {
                f64::INFINITY
            } else {
                self.nonneg("law.backstepping.theta2_max", b.theta2_max)?
            },
            estimate_prior: match b.estimate_prior.as_str() {
                "zero" => EstimatePrior::Zero,
                "nominal" => EstimatePrior::Nominal,
                other => {
                    return Err(self.err(
                        "law.backstepping.estimate_prior",
                        format!("\"{other}\""),
                        "must be \"zero\" or \"nominal\"",
                    ));
                }
            },
        };
        let load = match &r.law.observer {
            None => LoadObserverConfig::OFF,
            Some(o) => LoadObserverConfig {
                enabled: o.enabled,
                bandwidth_rad_per_s: self.range(
                    "law.observer.bandwidth_rad_per_s",
                    o.bandwidth_rad_per_s,
                    1e-3,
                    1e5,
                )?,
                delay_samples: self.int(
                    "law.observer.delay_samples",
                    o.delay_samples,
                    0,
                    shield_control::load_observer::MAX_OBSERVER_DELAY as i64,
                )? as u32,
                mass_kg: self.pos("law.observer.mass_kg", o.mass_kg)?,
                thrust_margin: self.range(
                    "law.observer.thrust_margin",
                    o.thrust_margin,
                    0.5,
                    1.0,
                )?,
                feed_law: o.feed_law,
                capture_s: self.range("law.observer.capture_s", o.capture_s, 0.0, 10.0)?,
                governor_tau_s: self.pos("law.observer.governor_tau_s", o.governor_tau_s)?,
            },
        };
        let pi = PiFfGains {
            wc_rad_per_s: self.pos("law.pi_ff.wc_rad_per_s", r.law.pi_ff.wc_rad_per_s)?,
            ki_ratio: self.pos("law.pi_ff.ki_ratio", r.law.pi_ff.ki_ratio)?,
        };

        let cycle = CycleConfig {
            period_s: self.range("cycle.period_s", r.cycle.period_s, 1e-6, 1.0)?,
            delay_samples: self.int("cycle.delay_samples", r.cycle.delay_samples, 0, 100)? as u32,
        };

        let s = &r.safety;
        let rate_n_per_s = self.pos("safety.ramp_rate_n_per_s", s.ramp_rate_n_per_s)?;
        let action = match s.action.as_str() {
            "hold" => SafeAction::Hold { rate_n_per_s },
            "ramp" => SafeAction::Ramp {
                target_n: self.range("safety.ramp_target_n", s.ramp_target_n, f_min, p_max)?,
                rate_n_per_s,
            },
            other => {
                return Err(self.err(
                    "safety.action",
                    format!("\"{other}\""),
                    "must be \"hold\" or \"ramp\"",
                ));
            }
        };
        let interlock = InterlockConfig {
            f_min_n: f_min,
            p_max_n: p_max,
            action,
            recovery_samples: self.int(
                "safety.recovery_samples",
                s.recovery_samples,
                1,
                1_000_000,
            )? as u32,
            latch_law_faults: s.latch_law_faults,
        };
        let x1_min = self.finite("safety.x1_min_m", s.x1_min_m)?;
        let x1_max = self.finite("safety.x1_max_m", s.x1_max_m)?;
        if x1_max <= x1_min {
            return Err(self.err(
                "safety.x1_max_m",
                x1_max,
                &format!("must be > safety.x1_min_m = {x1_min}"),
            ));
        }
        let limits = ValidationLimits {
            x1_min_m: x1_min,
            x1_max_m: x1_max,
            x2_max_abs_mps: self.pos("safety.x2_max_abs_mps", s.x2_max_abs_mps)?,
            max_jump_m: self.pos("safety.max_jump_m", s.max_jump_m)?,
            consistency_limit_m: self.pos("safety.consistency_limit_m", s.consistency_limit_m)?,
            consistency_tau_s: self.pos("safety.consistency_tau_s", s.consistency_tau_s)?,
        };
        let controller = ControllerConfig {
            law,
            friction,
            model,
            gains,
            pi,
            reference,
            interlock,
            limits,
            f_u0_n: f_u0,
            x1_0_m: initial.x1,
            z0_m: 0.0,
            recovery_blend_s: self.pos("safety.recovery_blend_s", s.recovery_blend_s)?,
            load,
        };

        let sm = &r.simulate;
        let simulate = SimulateConfig {
            duration_s: self.pos("simulate.duration_s", sm.duration_s)?,
            plant_max_substep_s: self.range(
                "simulate.plant_max_substep_s",
                sm.plant_max_substep_s,
                1e-7,
                1e-3,
            )?,
            metrics_after_s: self.nonneg("simulate.metrics_after_s", sm.metrics_after_s)?,
            preflight_duration_s: self
                .pos("simulate.preflight_duration_s", sm.preflight_duration_s)?,
            preflight_max_abs_e1_m: self
                .pos("simulate.preflight_max_abs_e1_m", sm.preflight_max_abs_e1_m)?,
        };

        if simulate.preflight_duration_s <= simulate.metrics_after_s {
            return Err(self.err(
                "simulate.preflight_duration_s",
                simulate.preflight_duration_s,
                &format!(
                    "must be > simulate.metrics_after_s = {}",
                    simulate.metrics_after_s
                ),
            ));
        }

        let rt = &r.rt;
        let rt = RtConfig {
            cpu: (rt.cpu >= 0).then_some(self.int("rt.cpu", rt.cpu, -1, 1023)? as usize),
            fifo_priority: (rt.fifo_priority > 0).then_some(self.int(
                "rt.fifo_priority",
                rt.fifo_priority,
                0,
                99,
            )? as i32),
            lock_memory: rt.lock_memory,
            hold_cpu_dma_latency: rt.hold_cpu_dma_latency,
            timer_slack_ns: (rt.timer_slack_ns > 0).then_some(self.int(
                "rt.timer_slack_ns",
                rt.timer_slack_ns,
                0,
                1_000_000_000,
            )? as u64),
            prefault_stack_bytes: self.int(
                "rt.prefault_stack_bytes",
                rt.prefault_stack_bytes,
                0,
                64 << 20,
            )? as usize,
        };
        let w = &r.watchdog;
        let watchdog = WatchdogConfig {
            stale_periods: self.int("watchdog.stale_periods", w.stale_periods, 1, 100_000)? as u32,
            gap_storm_gaps: self.int("watchdog.gap_storm_gaps", w.gap_storm_gaps, 1, 100_000)?
                as u32,
            gap_storm_window_periods: self.int(
                "watchdog.gap_storm_window_periods",
                w.gap_storm_window_periods,
                1,
                1_000_000,
            )? as u32,
            plant_lost_s: self.pos("watchdog.plant_lost_s", w.plant_lost_s)?,
            overrun_budget: self.int("watchdog.overrun_budget", w.overrun_budget, 1, 1_000_000)?
                as u32,
            overrun_window_periods: self.int(
                "watchdog.overrun_window_periods",
                w.overrun_window_periods,
                1,
                10_000_000,
            )? as u32,
        };
        let e = &r.emulator;
        let emulator = EmulatorConfig {
            mode: match e.mode.as_str() {
                "lockstep" => EmulatorMode::Lockstep,
                "free-running" => EmulatorMode::FreeRunning,
                other => {
                    return Err(self.err(
                        "emulator.mode",
                        format!("\"{other}\""),
                        "must be \"lockstep\" or \"free-running\"",
                    ));
                }
            },
            noise_x1_m: self.nonneg("emulator.noise_x1_m", e.noise_x1_m)?,
            noise_x2_mps: self.nonneg("emulator.noise_x2_mps", e.noise_x2_mps)?,
            quantization_x1_m: self.nonneg("emulator.quantization_x1_m", e.quantization_x1_m)?,
            noise_seed: self.int("emulator.noise_seed", e.noise_seed, 0, i64::MAX)? as u64,
            command_timeout_s: self.pos("emulator.command_timeout_s", e.command_timeout_s)?,
            safe_thrust_n: self.thrust("emulator.safe_thrust_n", e.safe_thrust_n, p_max)?,
        };
        if !r
            .ipc
            .prefix
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-')
            || r.ipc.prefix.len() > 48
        {
            return Err(self.err(
                "ipc.prefix",
                format!("\"{}\"", r.ipc.prefix),
                "must be at most 48 characters of [A-Za-z0-9-]",
            ));
        }
        let h = &r.hmi;
        if h.listen.parse::<std::net::SocketAddr>().is_err() {
            return Err(self.err(
                "hmi.listen",
                format!("\"{}\"", h.listen),
                "must be an address:port such as 127.0.0.1:8080",
            ));
        }
        let hmi = HmiConfig {
            listen: h.listen.clone(),
            history_s: self.range("hmi.history_s", h.history_s, 10.0, 86_400.0)?,
            history_rate_hz: self.range("hmi.history_rate_hz", h.history_rate_hz, 1.0, 1000.0)?,
            token_env: h.token_env.clone(),
            token: h.token.clone(),
        };

        Ok(Config {
            source: self.file.to_string(),
            plant: PlantConfig {
                params,
                initial,
                load: LoadProfile::constant(params.earth_pressure_n),
            },
            controller,
            cycle,
            simulate,
            rt,
            watchdog,
            emulator,
            ipc_prefix: r.ipc.prefix.clone(),
            velocity_max_mps: v_max,
            hmi,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_files_are_valid() {
        let d = Config::parse(DEFAULT_TOML, "default.toml").unwrap();
        assert_eq!(d.cycle.period_s, 1e-3);
        let p = Config::parse(PAPER_TOML, "paper.toml").unwrap();
        assert_eq!(p.controller.gains, BacksteppingGains::PAPER);
        assert_eq!(p.plant.params, PlantParams::PAPER);
        assert_eq!(p.controller.model, NominalModel::PAPER);
        assert_eq!(p.controller.reference.soft_start_tau_s, 0.0);
    }

    fn with(key_line: &str, replacement: &str) -> String {
        assert!(DEFAULT_TOML.contains(key_line), "{key_line}");
        DEFAULT_TOML.replacen(key_line, replacement, 1)
    }

    /// Line and column (1-based) of the first occurrence of `needle` in `text`.
    fn position(text: &str, needle: &str) -> (usize, usize) {
        let at = text.find(needle).unwrap_or_else(|| panic!("{needle}"));
        let before = &text[..at];
        let line = before.matches('\n').count() + 1;
        (line, at - before.rfind('\n').map_or(0, |i| i + 1) + 1)
    }

    #[test]
    fn unknown_key_in_a_nested_table_names_its_dotted_path() {
        let text = with("kb2 = ", "kb9 = 1.0\nkb2 = ");
        let (line, col) = position(&text, "kb9 = ");
        let e = Config::parse(&text, "x.toml").unwrap_err();
        let ConfigError::Parse { key, .. } = &e else {
            panic!("{e}")
        };
        assert_eq!(key, "law.backstepping.kb9");
        let e = e.to_string();
        assert!(
            e.starts_with(&format!(
                "x.toml:{line}:{col}: law.backstepping.kb9: unknown field `kb9`, expected one of `kb2`"
            )),
            "{e}"
        );
        assert!(!e.contains('\n') && !e.contains('['), "{e}");
    }

    #[test]
    fn wrong_type_in_a_nested_array_names_the_element() {
        let text = with("r = [0.05, 0.05, 0.05,", "r = [0.05, 0.05, \"x\",");
        let (line, col) = position(&text, "\"x\"");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert_eq!(
            e,
            format!(
                "x.toml:{line}:{col}: law.backstepping.r[2]: invalid type: string \"x\", expected f64"
            )
        );
        // A scalar of the wrong type in a nested table, and a float for an integer key.
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("kb2 = "))
            .unwrap();
        let e = Config::parse(&with(line, "kb2 = \"big\""), "x.toml").unwrap_err();
        assert!(
            e.to_string()
                .contains(": law.backstepping.kb2: invalid type: string \"big\", expected f64"),
            "{e}"
        );
        let e = Config::parse(
            &with("delay_samples = 1 ", "delay_samples = 1.0 "),
            "x.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(": cycle.delay_samples: invalid type: floating point `1.0`, expected i64"),
            "{e}"
        );
    }

    #[test]
    fn missing_key_names_the_key_not_the_table_above() {
        // period_s is the first key of [cycle]: the old label named [law.pi_ff].
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("period_s = "))
            .unwrap();
        let text = with(line, "");
        let (line, col) = position(&text, "[cycle]");
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert_eq!(
            e,
            format!("x.toml:{line}:{col}: cycle.period_s: missing field `period_s`")
        );
        // A missing table is a missing key of the root.
        let a = DEFAULT_TOML.find("[ipc]").unwrap();
        let b = a + DEFAULT_TOML[a..].find("[hmi]").unwrap();
        let text = format!("{}{}", &DEFAULT_TOML[..a], &DEFAULT_TOML[b..]);
        let e = Config::parse(&text, "x.toml").unwrap_err().to_string();
        assert_eq!(e, "x.toml:1:1: ipc: missing field `ipc`");
    }

    #[test]
    fn a_syntax_error_names_no_key_it_cannot_know() {
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("c3 = "))
            .unwrap();
        let e = Config::parse(&with(line, "c3 = = 10.0"), "x.toml").unwrap_err();
        let ConfigError::Parse { key, line, .. } = &e else {
            panic!("{e}")
        };
        assert_eq!(key, "", "{e}");
        let c3_line = DEFAULT_TOML
            .lines()
            .position(|l| l.starts_with("c3 = "))
            .unwrap()
            + 1;
        assert_eq!(*line, c3_line, "{e}");
        assert!(!e.to_string().contains('\n'), "{e}");
    }

    #[test]
    fn range_errors_name_key_value_and_range() {
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("kb2 = "))
            .unwrap();
        let e = Config::parse(&with(line, "kb2 = 0.0"), "x.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "x.toml: law.backstepping.kb2 = 0: must be finite and > 0"
        );
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("period_s = "))
            .unwrap();
        let e = Config::parse(&with(line, "period_s = 0.0"), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cycle.period_s = 0") && e.contains("[1e-6, 1]")
                || e.contains("[0.000001, 1]"),
            "{e}"
        );
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("p_max_n = "))
            .unwrap();
        let e = Config::parse(&with(line, "p_max_n = -1.0"), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("actuator.p_max_n = -1"), "{e}");
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("c3 = "))
            .unwrap();
        let e = Config::parse(&with(line, "c3 = nan"), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("law.backstepping.c3 = NaN"), "{e}");
    }

    /// Defect 7 of issue 9: a safe thrust of 0 N was accepted, so the
    /// emulator (an adapter) could drop the shield off the face when the
    /// commands stop. The thrust range is (0, P_max].
    #[test]
    fn emulator_safe_thrust_must_be_in_the_thrust_range() {
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("safe_thrust_n = "))
            .unwrap();
        for bad in ["0.0", "-1.0", "1.3e7", "nan"] {
            let e = Config::parse(&with(line, &format!("safe_thrust_n = {bad}")), "x.toml")
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("x.toml: emulator.safe_thrust_n = ")
                    && e.ends_with("must be in (0, actuator.p_max_n = 12800000]"),
                "{e}"
            );
        }
        let p_max = Config::embedded_default().controller.interlock.p_max_n;
        let ok = Config::parse(&with(line, &format!("safe_thrust_n = {p_max:e}")), "x.toml");
        assert_eq!(ok.unwrap().emulator.safe_thrust_n, p_max);
    }

    #[test]
    fn design_keys_are_optional_and_validated() {
        let p = Config::parse(PAPER_TOML, "paper.toml").unwrap();
        assert_eq!(p.controller.load, LoadObserverConfig::OFF);
        assert_eq!(p.controller.gains.filter_step, FilterStep::Euler);
        assert!(p.plant.load.is_constant());
        let d = Config::parse(DEFAULT_TOML, "default.toml").unwrap();
        assert!(d.controller.load.enabled && d.controller.load.feed_law);
        assert_eq!(d.controller.gains.filter_step, FilterStep::Exact);
        assert_eq!(d.controller.gains.estimate_prior, EstimatePrior::Nominal);
        assert_eq!(d.plant.load.at(100.0), d.plant.params.earth_pressure_n);
        let e = Config::parse(
            &with("filter_step = \"exact\"", "filter_step = \"rk4\""),
            "x.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("law.backstepping.filter_step"), "{e}");
        let e = Config::parse(
            &with("thrust_margin = 0.98", "thrust_margin = 1.5"),
            "x.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("law.observer.thrust_margin = 1.5"), "{e}");
        let e = Config::parse(
            &with(
                "delay_samples = 1              # transport delay the observer",
                "delay_samples = 99 # x",
            ),
            "x.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("law.observer.delay_samples = 99"), "{e}");
    }

    #[test]
    fn missing_file_is_a_read_error() {
        let e = Config::load(Path::new("/nonexistent/shield.toml")).unwrap_err();
        assert!(matches!(e, ConfigError::Read { .. }));
        assert!(
            e.to_string()
                .starts_with("/nonexistent/shield.toml: cannot read")
        );
    }
}
