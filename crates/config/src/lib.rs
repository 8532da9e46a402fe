//! Configuration: loading TOML files in two stages, and the validated
//! plain-data sections every process may read. Stage one ([`ConfigFile`]):
//! TOML syntax and the raw schema ([`raw`]), every table closed to unknown
//! keys, errors naming the dotted key path. Stage two: each process
//! validates the sections it reads ([`ConfigFile::link`], `cycle`, `rt`,
//! `emulator`, `hmi`, ...), with a [`Validator`] whose errors name the file,
//! the key, the value and the allowed range.
//!
//! Deliberately lacks any dependency on the pure cores (control, plant):
//! the controller's `ControllerConfig` is built in rt-controller, the
//! plant's `PlantParams` in `shield-plant-config`, so the emulator and the
//! HMI do not link the control law (docs/ARCHITECTURE.md, "Config").

pub mod raw;

use std::fmt;
use std::path::Path;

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

/// A period in seconds as whole nanoseconds (at least 1): the one rule
/// every process uses to put a period on the monotonic clock.
pub fn period_ns(period_s: f64) -> u64 {
    (period_s * 1e9).round().max(1.0) as u64
}

/// A duration in seconds as whole nanoseconds (timeouts, lost-plant limits).
pub fn duration_ns(s: f64) -> u64 {
    (s * 1e9).round().max(0.0) as u64
}

/// The keys every process of a stack must agree on (checked when they
/// connect, `shield_protocol::LinkParams`): the period, P_max and V_max.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkKeys {
    /// Control period `cycle.period_s` [s].
    pub period_s: f64,
    /// Largest thrust `actuator.p_max_n` [N]; the thrust range is (0, P_max].
    pub p_max_n: f64,
    /// Largest operator speed `reference.velocity_max_mps` (V_max) [m/s].
    pub velocity_max_mps: f64,
}

impl LinkKeys {
    /// The period in whole nanoseconds.
    pub fn period_ns(&self) -> u64 {
        period_ns(self.period_s)
    }
}

/// Cycle timing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleConfig {
    /// Control period [s].
    pub period_s: f64,
    /// Transport delay assumed by `simulate` and the preflight [samples].
    pub delay_samples: u32,
}

impl CycleConfig {
    /// The period in whole nanoseconds.
    pub fn period_ns(&self) -> u64 {
        period_ns(self.period_s)
    }
}

/// `[plant]`, validated: the machine the emulator (and the controller's
/// loopback) integrates, and the default of the controller's nominal model.
/// Plain data; `shield-plant-config` turns it into `shield_plant` types.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantSection {
    /// Coulomb friction Fc [N].
    pub fc_n: f64,
    /// Stiction level Fs [N] (>= Fc).
    pub fs_n: f64,
    /// Bristle stiffness sigma0 [N/m].
    pub sigma0_n_per_m: f64,
    /// Bristle damping sigma1 [N s/m].
    pub sigma1_n_s_per_m: f64,
    /// Viscous friction sigma2 [N s/m].
    pub sigma2_n_s_per_m: f64,
    /// Stribeck velocity vs [m/s].
    pub vs_mps: f64,
    /// Earth-pressure load F [N].
    pub earth_pressure_n: f64,
    /// M(t) = mass_base + mass_amplitude (1 - cos(omega t)): base [kg].
    pub mass_base_kg: f64,
    /// ... amplitude [kg].
    pub mass_amplitude_kg: f64,
    /// ... omega [rad/s].
    pub mass_omega_rad_per_s: f64,
    /// Initial displacement x1(0) [m].
    pub x1_0_m: f64,
    /// Initial velocity x2(0) [m/s].
    pub x2_0_mps: f64,
    /// Initial bristle deflection z(0) [m].
    pub z0_m: f64,
}

/// Software-in-the-loop settings.
#[derive(Debug, Clone, PartialEq)]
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
    /// The envelope the preflight draws its scenarios from: `""` the
    /// shipped default (config/envelope.toml, embedded), `"off"` no
    /// envelope check, otherwise a path (relative to the configuration
    /// file's directory).
    pub preflight_envelope: String,
    /// Scenarios the preflight draws from the envelope (0: none).
    pub preflight_scenarios: u32,
    /// Simulated time of each of them [s].
    pub preflight_scenario_duration_s: f64,
    /// Seed of the draw.
    pub preflight_seed: u64,
}

/// Defaults of the `[simulate]` keys a file from the first release lacks.
pub mod simulate_defaults {
    /// `preflight_envelope`: the shipped envelope.
    pub const PREFLIGHT_ENVELOPE: &str = "";
    /// `preflight_scenarios`.
    pub const PREFLIGHT_SCENARIOS: u32 = 32;
    /// `preflight_scenario_duration_s` [s].
    pub const PREFLIGHT_SCENARIO_DURATION_S: f64 = 20.0;
    /// `preflight_seed`.
    pub const PREFLIGHT_SEED: u64 = 1;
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

impl EmulatorMode {
    /// Every mode.
    pub const ALL: [EmulatorMode; 2] = [EmulatorMode::Lockstep, EmulatorMode::FreeRunning];

    /// The name in `emulator.mode` and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            EmulatorMode::Lockstep => "lockstep",
            EmulatorMode::FreeRunning => "free-running",
        }
    }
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
    /// The operator accounts file (TOML) as written: a relative path is
    /// relative to the configuration file's directory (the process resolves it).
    pub users_file: String,
    /// Lifetime of a login session [s].
    pub session_ttl_s: u64,
}

/// Defaults of the optional `[recording]` keys (the black box).
pub mod recording_defaults {
    /// `dir`: empty = no recording unless `run --record-dir` names one.
    pub const DIR: &str = "";
    /// `compression`.
    pub const COMPRESSION: &str = "zstd";
    /// `chunk_max_s` [s]: the most a kill -9 or a power loss can lose.
    pub const CHUNK_MAX_S: f64 = 1.0;
    /// `snapshot_every_s` [s]: replay and seek start at a snapshot.
    pub const SNAPSHOT_EVERY_S: f64 = 1.0;
    /// `max_file_mb` [MiB]: rotation by size.
    pub const MAX_FILE_MB: f64 = 256.0;
    /// `max_file_s` [s]: rotation by time.
    pub const MAX_FILE_S: f64 = 3600.0;
    /// `disk_budget_mb` [MiB]: the oldest files go first beyond it.
    pub const DISK_BUDGET_MB: f64 = 8192.0;
    /// `retention_days` [d]: 0 = keep until the budget needs the space.
    pub const RETENTION_DAYS: f64 = 30.0;
    /// `fsync`: sync each closed chunk to the disk.
    pub const FSYNC: bool = true;
}

/// Black-box recording settings (`[recording]`).
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingConfig {
    /// Directory of the recording files; None = off.
    pub dir: Option<String>,
    /// "zstd", "lz4" or "none".
    pub compression: String,
    /// A chunk is closed and written once its first cycle is this old [s].
    pub chunk_max_s: f64,
    /// A snapshot of the controller program this often [s].
    pub snapshot_every_s: f64,
    /// Rotation by size [bytes].
    pub max_file_bytes: u64,
    /// Rotation by time [s].
    pub max_file_s: f64,
    /// Disk budget of all files [bytes].
    pub disk_budget_bytes: u64,
    /// Files older than this are deleted [s]; None = kept until the budget.
    pub retention_s: Option<f64>,
    /// Sync each closed chunk.
    pub fsync: bool,
}

/// A configuration file after stage one: syntax and schema checked (every
/// table present, no unknown key anywhere, every value of its type), values
/// not yet validated. One file serves the whole stack, so every process
/// refuses a file with a misspelt key, even in a section it does not read.
#[derive(Debug)]
pub struct ConfigFile {
    /// Where it came from (file name or "<embedded default>").
    pub source: String,
    /// The text as read (recorded with every black-box file).
    pub text: String,
    /// The tables as written.
    pub raw: raw::RawConfig,
}

impl ConfigFile {
    /// Read and parse a file.
    pub fn load(path: &Path) -> Result<ConfigFile, ConfigError> {
        let (text, file) = read_file(path)?;
        Self::parse(&text, &file)
    }

    /// The embedded default profile.
    pub fn embedded_default() -> ConfigFile {
        // The shipped file is validated by unit tests; failing here is a build defect.
        Self::parse(DEFAULT_TOML, "<embedded default>").expect("embedded default.toml is valid")
    }

    /// Parse TOML text; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<ConfigFile, ConfigError> {
        Ok(ConfigFile {
            source: file.to_string(),
            text: text.to_string(),
            raw: parse_raw(text, file)?,
        })
    }

    /// The validator whose errors name this file.
    pub fn validator(&self) -> Validator<'_> {
        Validator { file: &self.source }
    }

    /// The keys every process must agree on.
    pub fn link(&self) -> Result<LinkKeys, ConfigError> {
        let v = self.validator();
        Ok(LinkKeys {
            period_s: v.range("cycle.period_s", self.raw.cycle.period_s, 1e-6, 1.0)?,
            p_max_n: v.pos("actuator.p_max_n", self.raw.actuator.p_max_n)?,
            velocity_max_mps: v.pos(
                "reference.velocity_max_mps",
                self.raw.reference.velocity_max_mps,
            )?,
        })
    }

    /// `[cycle]`.
    pub fn cycle(&self) -> Result<CycleConfig, ConfigError> {
        let v = self.validator();
        let c = &self.raw.cycle;
        Ok(CycleConfig {
            period_s: v.range("cycle.period_s", c.period_s, 1e-6, 1.0)?,
            delay_samples: v.int("cycle.delay_samples", c.delay_samples, 0, 100)? as u32,
        })
    }

    /// `[plant]`.
    pub fn plant(&self) -> Result<PlantSection, ConfigError> {
        let v = self.validator();
        let p = &self.raw.plant;
        let s = PlantSection {
            fc_n: v.pos("plant.fc_n", p.fc_n)?,
            fs_n: v.pos("plant.fs_n", p.fs_n)?,
            sigma0_n_per_m: v.pos("plant.sigma0_n_per_m", p.sigma0_n_per_m)?,
            sigma1_n_s_per_m: v.nonneg("plant.sigma1_n_s_per_m", p.sigma1_n_s_per_m)?,
            sigma2_n_s_per_m: v.pos("plant.sigma2_n_s_per_m", p.sigma2_n_s_per_m)?,
            vs_mps: v.pos("plant.vs_mps", p.vs_mps)?,
            earth_pressure_n: v.nonneg("plant.earth_pressure_n", p.earth_pressure_n)?,
            mass_base_kg: v.pos("plant.mass_base_kg", p.mass_base_kg)?,
            mass_amplitude_kg: v.nonneg("plant.mass_amplitude_kg", p.mass_amplitude_kg)?,
            mass_omega_rad_per_s: v.nonneg("plant.mass_omega_rad_per_s", p.mass_omega_rad_per_s)?,
            x1_0_m: v.finite("plant.x1_0_m", p.x1_0_m)?,
            x2_0_mps: v.finite("plant.x2_0_mps", p.x2_0_mps)?,
            z0_m: v.finite("plant.z0_m", p.z0_m)?,
        };
        if s.fs_n < s.fc_n {
            return Err(v.err(
                "plant.fs_n",
                s.fs_n,
                &format!("must be >= plant.fc_n = {}", s.fc_n),
            ));
        }
        Ok(s)
    }

    /// `[simulate]` (the controller's software in the loop and preflight;
    /// the emulator reads `plant_max_substep_s`).
    pub fn simulate(&self) -> Result<SimulateConfig, ConfigError> {
        let v = self.validator();
        let sm = &self.raw.simulate;
        let simulate = SimulateConfig {
            duration_s: v.pos("simulate.duration_s", sm.duration_s)?,
            plant_max_substep_s: self.plant_max_substep_s()?,
            metrics_after_s: v.nonneg("simulate.metrics_after_s", sm.metrics_after_s)?,
            preflight_duration_s: v
                .pos("simulate.preflight_duration_s", sm.preflight_duration_s)?,
            preflight_max_abs_e1_m: v
                .pos("simulate.preflight_max_abs_e1_m", sm.preflight_max_abs_e1_m)?,
            preflight_envelope: sm
                .preflight_envelope
                .clone()
                .unwrap_or_else(|| simulate_defaults::PREFLIGHT_ENVELOPE.to_string()),
            preflight_scenarios: v.int(
                "simulate.preflight_scenarios",
                sm.preflight_scenarios
                    .unwrap_or(i64::from(simulate_defaults::PREFLIGHT_SCENARIOS)),
                0,
                10_000,
            )? as u32,
            preflight_scenario_duration_s: v.range(
                "simulate.preflight_scenario_duration_s",
                sm.preflight_scenario_duration_s
                    .unwrap_or(simulate_defaults::PREFLIGHT_SCENARIO_DURATION_S),
                1.0,
                3600.0,
            )?,
            preflight_seed: v.int(
                "simulate.preflight_seed",
                sm.preflight_seed
                    .unwrap_or(simulate_defaults::PREFLIGHT_SEED as i64),
                0,
                i64::MAX,
            )? as u64,
        };
        if simulate.preflight_duration_s <= simulate.metrics_after_s {
            return Err(v.err(
                "simulate.preflight_duration_s",
                simulate.preflight_duration_s,
                &format!(
                    "must be > simulate.metrics_after_s = {}",
                    simulate.metrics_after_s
                ),
            ));
        }
        Ok(simulate)
    }

    /// `simulate.plant_max_substep_s` alone: the one `[simulate]` key the
    /// emulator reads (its integration substep).
    pub fn plant_max_substep_s(&self) -> Result<f64, ConfigError> {
        self.validator().range(
            "simulate.plant_max_substep_s",
            self.raw.simulate.plant_max_substep_s,
            1e-7,
            1e-3,
        )
    }

    /// `[recording]` (optional; every key has a default).
    pub fn recording(&self) -> Result<RecordingConfig, ConfigError> {
        use recording_defaults as d;
        let v = self.validator();
        let empty = raw::RawRecording::default();
        let r = self.raw.recording.as_ref().unwrap_or(&empty);
        let dir = r.dir.clone().unwrap_or_else(|| d::DIR.to_string());
        let compression = r
            .compression
            .clone()
            .unwrap_or_else(|| d::COMPRESSION.to_string());
        if !matches!(compression.as_str(), "zstd" | "lz4" | "none") {
            return Err(v.err(
                "recording.compression",
                format!("{compression:?}"),
                "one of \"zstd\", \"lz4\", \"none\"",
            ));
        }
        let mb = |key: &str, x: f64| -> Result<u64, ConfigError> {
            Ok((v.range(key, x, 1.0, 1e9)? * 1024.0 * 1024.0) as u64)
        };
        let max_file_bytes = mb(
            "recording.max_file_mb",
            r.max_file_mb.unwrap_or(d::MAX_FILE_MB),
        )?;
        let disk_budget_bytes = mb(
            "recording.disk_budget_mb",
            r.disk_budget_mb.unwrap_or(d::DISK_BUDGET_MB),
        )?;
        if disk_budget_bytes < 2 * max_file_bytes {
            return Err(v.err(
                "recording.disk_budget_mb",
                r.disk_budget_mb.unwrap_or(d::DISK_BUDGET_MB),
                "at least twice recording.max_file_mb (the file being written and one more)",
            ));
        }
        let days = v.range(
            "recording.retention_days",
            r.retention_days.unwrap_or(d::RETENTION_DAYS),
            0.0,
            36_500.0,
        )?;
        Ok(RecordingConfig {
            dir: (!dir.is_empty()).then_some(dir),
            compression,
            chunk_max_s: v.range(
                "recording.chunk_max_s",
                r.chunk_max_s.unwrap_or(d::CHUNK_MAX_S),
                0.01,
                60.0,
            )?,
            snapshot_every_s: v.range(
                "recording.snapshot_every_s",
                r.snapshot_every_s.unwrap_or(d::SNAPSHOT_EVERY_S),
                0.01,
                600.0,
            )?,
            max_file_bytes,
            max_file_s: v.range(
                "recording.max_file_s",
                r.max_file_s.unwrap_or(d::MAX_FILE_S),
                1.0,
                86_400.0,
            )?,
            disk_budget_bytes,
            retention_s: (days > 0.0).then_some(days * 86_400.0),
            fsync: r.fsync.unwrap_or(d::FSYNC),
        })
    }

    /// `[rt]`.
    pub fn rt(&self) -> Result<RtConfig, ConfigError> {
        let v = self.validator();
        let rt = &self.raw.rt;
        Ok(RtConfig {
            cpu: (rt.cpu >= 0).then_some(v.int("rt.cpu", rt.cpu, -1, 1023)? as usize),
            fifo_priority: (rt.fifo_priority > 0).then_some(v.int(
                "rt.fifo_priority",
                rt.fifo_priority,
                0,
                99,
            )? as i32),
            lock_memory: rt.lock_memory,
            hold_cpu_dma_latency: rt.hold_cpu_dma_latency,
            timer_slack_ns: (rt.timer_slack_ns > 0).then_some(v.int(
                "rt.timer_slack_ns",
                rt.timer_slack_ns,
                0,
                1_000_000_000,
            )? as u64),
            prefault_stack_bytes: v.int(
                "rt.prefault_stack_bytes",
                rt.prefault_stack_bytes,
                0,
                64 << 20,
            )? as usize,
        })
    }

    /// `[watchdog]`.
    pub fn watchdog(&self) -> Result<WatchdogConfig, ConfigError> {
        let v = self.validator();
        let w = &self.raw.watchdog;
        Ok(WatchdogConfig {
            stale_periods: v.int("watchdog.stale_periods", w.stale_periods, 1, 100_000)? as u32,
            gap_storm_gaps: v.int("watchdog.gap_storm_gaps", w.gap_storm_gaps, 1, 100_000)? as u32,
            gap_storm_window_periods: v.int(
                "watchdog.gap_storm_window_periods",
                w.gap_storm_window_periods,
                1,
                1_000_000,
            )? as u32,
            plant_lost_s: v.pos("watchdog.plant_lost_s", w.plant_lost_s)?,
            overrun_budget: v.int("watchdog.overrun_budget", w.overrun_budget, 1, 1_000_000)?
                as u32,
            overrun_window_periods: v.int(
                "watchdog.overrun_window_periods",
                w.overrun_window_periods,
                1,
                10_000_000,
            )? as u32,
        })
    }

    /// `[emulator]` (its safe thrust is checked against `actuator.p_max_n`).
    pub fn emulator(&self) -> Result<EmulatorConfig, ConfigError> {
        let v = self.validator();
        let p_max = self.link()?.p_max_n;
        let e = &self.raw.emulator;
        let Some(mode) = EmulatorMode::ALL.into_iter().find(|m| m.name() == e.mode) else {
            return Err(v.err(
                "emulator.mode",
                format!("\"{}\"", e.mode),
                "must be \"lockstep\" or \"free-running\"",
            ));
        };
        Ok(EmulatorConfig {
            mode,
            noise_x1_m: v.nonneg("emulator.noise_x1_m", e.noise_x1_m)?,
            noise_x2_mps: v.nonneg("emulator.noise_x2_mps", e.noise_x2_mps)?,
            quantization_x1_m: v.nonneg("emulator.quantization_x1_m", e.quantization_x1_m)?,
            noise_seed: v.int("emulator.noise_seed", e.noise_seed, 0, i64::MAX)? as u64,
            command_timeout_s: v.pos("emulator.command_timeout_s", e.command_timeout_s)?,
            safe_thrust_n: v.thrust("emulator.safe_thrust_n", e.safe_thrust_n, p_max)?,
        })
    }

    /// `ipc.prefix` ("" = the default; `shield_protocol::resolve_prefix_tag` applies the rule).
    pub fn ipc_prefix(&self) -> Result<String, ConfigError> {
        let prefix = &self.raw.ipc.prefix;
        if !prefix
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-')
            || prefix.len() > 48
        {
            return Err(self.validator().err(
                "ipc.prefix",
                format!("\"{prefix}\""),
                "must be at most 48 characters of [A-Za-z0-9-]",
            ));
        }
        Ok(prefix.clone())
    }

    /// `[hmi]`.
    pub fn hmi(&self) -> Result<HmiConfig, ConfigError> {
        let v = self.validator();
        let h = &self.raw.hmi;
        if h.listen.parse::<std::net::SocketAddr>().is_err() {
            return Err(v.err(
                "hmi.listen",
                format!("\"{}\"", h.listen),
                "must be an address:port such as 127.0.0.1:8080",
            ));
        }
        if h.users_file.is_empty() {
            return Err(v.err(
                "hmi.users_file",
                "\"\"",
                "must name a file, e.g. \"users.toml\"",
            ));
        }
        Ok(HmiConfig {
            listen: h.listen.clone(),
            history_s: v.range("hmi.history_s", h.history_s, 10.0, 86_400.0)?,
            history_rate_hz: v.range("hmi.history_rate_hz", h.history_rate_hz, 1.0, 1000.0)?,
            users_file: h.users_file.clone(),
            session_ttl_s: v.int("hmi.session_ttl_s", h.session_ttl_s, 1, 604_800)? as u64,
        })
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
    parse_toml(text, file)
}

/// Read a file of the product: its text and its name for errors.
pub fn read_file(path: &Path) -> Result<(String, String), ConfigError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
        file: file.clone(),
        reason: e.to_string(),
    })?;
    Ok((text, file))
}

/// Stage one for any file of the product (a configuration, a scenario, an envelope): TOML
/// syntax, then serde into `T` with the dotted key path of every error.
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    file: &str,
) -> Result<T, ConfigError> {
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

/// Stage-two checks with errors naming this file: one line with the key,
/// the value as read and what is allowed. Each process builds its own
/// typed sections with it.
#[derive(Debug, Clone, Copy)]
pub struct Validator<'a> {
    file: &'a str,
}

impl<'a> Validator<'a> {
    /// A validator whose errors name `file`.
    pub fn new(file: &'a str) -> Self {
        Self { file }
    }

    /// The error for `key = value`, with what is allowed.
    pub fn err(&self, key: &str, value: impl fmt::Display, allowed: &str) -> ConfigError {
        ConfigError::Invalid {
            file: self.file.to_string(),
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }

    /// Finite and strictly positive.
    pub fn pos(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, v, "must be finite and > 0"))
        }
    }

    /// Finite and >= 0.
    pub fn nonneg(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, v, "must be finite and >= 0"))
        }
    }

    /// Finite.
    pub fn finite(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(key, v, "must be finite"))
        }
    }

    /// Finite and in [lo, hi].
    pub fn range(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(self.err(key, v, &format!("must be in [{lo}, {hi}]")))
        }
    }

    /// A thrust: finite and in (0, p_max] (zero thrust lets the earth
    /// pressure push the shield back off the face).
    pub fn thrust(&self, key: &str, v: f64, p_max: f64) -> Result<f64, ConfigError> {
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
    pub fn int(&self, key: &str, v: i64, lo: i64, hi: i64) -> Result<i64, ConfigError> {
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(self.err(key, v, &format!("must be an integer in [{lo}, {hi}]")))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every section this crate validates, as a process would read it.
    fn all_sections(f: &ConfigFile) -> Result<(), ConfigError> {
        f.link()?;
        f.cycle()?;
        f.plant()?;
        f.simulate()?;
        f.rt()?;
        f.watchdog()?;
        f.emulator()?;
        f.ipc_prefix()?;
        f.hmi()?;
        f.recording()?;
        Ok(())
    }

    #[test]
    fn recording_is_optional_with_its_documented_defaults_and_names_a_bad_key() {
        use recording_defaults as d;
        // The shipped default writes every key with its default value.
        let shipped = ConfigFile::parse(DEFAULT_TOML, "default.toml")
            .unwrap()
            .recording()
            .unwrap();
        // The paper's file has no [recording] table at all.
        let absent = ConfigFile::parse(PAPER_TOML, "paper.toml")
            .unwrap()
            .recording()
            .unwrap();
        assert!(PAPER_TOML.find("[recording]").is_none());
        assert_eq!(shipped, absent);
        assert_eq!(absent.dir, None);
        assert_eq!(absent.compression, d::COMPRESSION);
        assert_eq!(absent.max_file_bytes, (d::MAX_FILE_MB * 1048576.0) as u64);
        assert_eq!(absent.retention_s, Some(d::RETENTION_DAYS * 86400.0));
        let f = ConfigFile::parse(
            &with("compression = \"zstd\"", "compression = \"gzip\""),
            "x.toml",
        )
        .unwrap();
        assert_eq!(
            f.recording().unwrap_err().to_string(),
            "x.toml: recording.compression = \"gzip\": one of \"zstd\", \"lz4\", \"none\""
        );
        f.link().unwrap();
        let f = ConfigFile::parse(
            &with("disk_budget_mb = 8192.0", "disk_budget_mb = 300.0"),
            "x.toml",
        )
        .unwrap();
        assert!(
            f.recording()
                .unwrap_err()
                .to_string()
                .starts_with("x.toml: recording.disk_budget_mb = 300: at least twice"),
        );
        let f = ConfigFile::parse(
            &with("retention_days = 30.0", "retention_days = 0.0"),
            "x.toml",
        )
        .unwrap();
        assert_eq!(f.recording().unwrap().retention_s, None);
    }

    #[test]
    fn shipped_files_are_valid() {
        let d = ConfigFile::parse(DEFAULT_TOML, "default.toml").unwrap();
        all_sections(&d).unwrap();
        assert_eq!(d.cycle().unwrap().period_s, 1e-3);
        assert_eq!(d.link().unwrap().period_ns(), 1_000_000);
        let p = ConfigFile::parse(PAPER_TOML, "paper.toml").unwrap();
        all_sections(&p).unwrap();
        assert_eq!(p.plant().unwrap().fc_n, 6.99e5);
    }

    /// Each process validates what it reads: an error in [hmi] is an error
    /// of `hmi()` only, never of the sections the controller or the
    /// emulator read.
    #[test]
    fn a_bad_section_fails_only_its_reader() {
        let f = ConfigFile::parse(&with("history_s = 600.0", "history_s = 1.0"), "x.toml").unwrap();
        assert_eq!(
            f.hmi().unwrap_err().to_string(),
            "x.toml: hmi.history_s = 1: must be in [10, 86400]"
        );
        f.link().unwrap();
        f.emulator().unwrap();
        f.cycle().unwrap();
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
        let e = ConfigFile::parse(&text, "x.toml").unwrap_err();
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
        let e = ConfigFile::parse(&text, "x.toml").unwrap_err().to_string();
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
        let e = ConfigFile::parse(&with(line, "kb2 = \"big\""), "x.toml").unwrap_err();
        assert!(
            e.to_string()
                .contains(": law.backstepping.kb2: invalid type: string \"big\", expected f64"),
            "{e}"
        );
        let e = ConfigFile::parse(
            &with(
                "delay_samples = 1              # transport delay [samples]",
                "delay_samples = 1.0            # transport delay [samples]",
            ),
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
        let e = ConfigFile::parse(&text, "x.toml").unwrap_err().to_string();
        assert_eq!(
            e,
            format!("x.toml:{line}:{col}: cycle.period_s: missing field `period_s`")
        );
        // A missing table is a missing key of the root.
        let a = DEFAULT_TOML.find("[ipc]").unwrap();
        let b = a + DEFAULT_TOML[a..].find("[hmi]").unwrap();
        let text = format!("{}{}", &DEFAULT_TOML[..a], &DEFAULT_TOML[b..]);
        let e = ConfigFile::parse(&text, "x.toml").unwrap_err().to_string();
        assert_eq!(e, "x.toml:1:1: ipc: missing field `ipc`");
    }

    #[test]
    fn a_syntax_error_names_no_key_it_cannot_know() {
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("c3 = "))
            .unwrap();
        let e = ConfigFile::parse(&with(line, "c3 = = 10.0"), "x.toml").unwrap_err();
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
            .find(|l| l.starts_with("period_s = "))
            .unwrap();
        let f = ConfigFile::parse(&with(line, "period_s = 0.0"), "x.toml").unwrap();
        let e = f.cycle().unwrap_err().to_string();
        assert_eq!(e, "x.toml: cycle.period_s = 0: must be in [0.000001, 1]");
        assert_eq!(f.link().unwrap_err().to_string(), e);
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("p_max_n = "))
            .unwrap();
        let f = ConfigFile::parse(&with(line, "p_max_n = -1.0"), "x.toml").unwrap();
        let e = f.link().unwrap_err().to_string();
        assert_eq!(e, "x.toml: actuator.p_max_n = -1: must be finite and > 0");
        let f = ConfigFile::parse(&with("fs_n = 7.77e6 ", "fs_n = 1.0 "), "x.toml").unwrap();
        assert_eq!(
            f.plant().unwrap_err().to_string(),
            "x.toml: plant.fs_n = 1: must be >= plant.fc_n = 699000"
        );
        let f = ConfigFile::parse(&with("prefix = \"\"", "prefix = \"a_b\""), "x.toml").unwrap();
        assert!(
            f.ipc_prefix()
                .unwrap_err()
                .to_string()
                .starts_with("x.toml: ipc.prefix = \"a_b\"")
        );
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
            let e = ConfigFile::parse(&with(line, &format!("safe_thrust_n = {bad}")), "x.toml")
                .unwrap()
                .emulator()
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("x.toml: emulator.safe_thrust_n = ")
                    && e.ends_with("must be in (0, actuator.p_max_n = 12800000]"),
                "{e}"
            );
        }
        let p_max = ConfigFile::embedded_default().link().unwrap().p_max_n;
        let ok = ConfigFile::parse(&with(line, &format!("safe_thrust_n = {p_max:e}")), "x.toml");
        assert_eq!(ok.unwrap().emulator().unwrap().safe_thrust_n, p_max);
    }

    #[test]
    fn missing_file_is_a_read_error() {
        let e = ConfigFile::load(Path::new("/nonexistent/shield.toml")).unwrap_err();
        assert!(matches!(e, ConfigError::Read { .. }));
        assert!(
            e.to_string()
                .starts_with("/nonexistent/shield.toml: cannot read")
        );
    }
}
