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

pub mod layers;
pub mod raw;

pub use layers::{Origins, SCHEMA_VERSION, SITE_KEYS};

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
    /// A process file sets a key its site file owns, to another value.
    #[error(
        "{file}: {key} = {value} disagrees with {site_file}: {key} = {site_value} \
         (the site file owns it: remove it here, or change both)"
    )]
    Conflict {
        /// Dotted key path.
        key: String,
        /// The process file.
        file: String,
        /// Its value as written there.
        value: String,
        /// The site file.
        site_file: String,
        /// Its value as written there.
        site_value: String,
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
/// connect, `shield_protocol::LinkParams`): the period, P_max, V_max and the
/// machine id.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkKeys {
    /// `machine.id`.
    pub machine_id: MachineId,
    /// Control period `cycle.period_s` [s].
    pub period_s: f64,
    /// Largest thrust `actuator.p_max_n` [N]; the thrust range is (0, P_max].
    pub p_max_n: f64,
    /// Largest operator speed `reference.velocity_max_mps` (V_max) [m/s].
    pub velocity_max_mps: f64,
}

/// `machine.id` as a value that copies (at most [`MACHINE_ID_MAX`] bytes).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct MachineId {
    bytes: [u8; MACHINE_ID_MAX],
    len: u8,
}

impl MachineId {
    /// The id of a validated `machine.id` (cut at [`MACHINE_ID_MAX`] bytes).
    pub fn new(id: &str) -> Self {
        let mut bytes = [0u8; MACHINE_ID_MAX];
        let mut n = id.len().min(MACHINE_ID_MAX);
        while !id.is_char_boundary(n) {
            n -= 1;
        }
        bytes[..n].copy_from_slice(&id.as_bytes()[..n]);
        Self {
            bytes,
            len: n as u8,
        }
    }

    /// The id.
    pub fn as_str(&self) -> &str {
        std::str::from_utf8(&self.bytes[..usize::from(self.len)]).unwrap_or("")
    }
}

impl fmt::Debug for MachineId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

impl fmt::Display for MachineId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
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

/// OPC UA server settings (`[opcua]`).
#[derive(Debug, Clone, PartialEq)]
pub struct OpcuaConfig {
    /// Serve OPC UA at all.
    pub enabled: bool,
    /// Host name or address the endpoints are bound to and advertised with.
    pub host: String,
    /// TCP port.
    pub port: u16,
    /// The certificate store (own certificate and key, trusted and rejected client
    /// certificates) as written: a relative path is relative to the configuration
    /// file's directory (the process resolves it).
    pub pki_dir: String,
    /// Also offer the unencrypted None endpoint (reads only; off by default).
    pub allow_none_security: bool,
    /// How often the served values are refreshed from the telemetry [ms].
    pub sample_interval_ms: u64,
    /// Most concurrent sessions.
    pub max_sessions: usize,
}

/// How `[mqtt]` reaches its broker.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MqttBroker {
    /// Host name or address.
    pub host: String,
    /// TCP port.
    pub port: u16,
    /// TLS (`mqtts://`, or a `ca_file` given).
    pub tls: bool,
}

/// The MQTT fleet publisher (`[mqtt]`), validated; file paths as written (the process
/// resolves relative ones against the configuration file's directory).
#[derive(Debug, Clone, PartialEq)]
pub struct MqttConfig {
    /// Publish at all.
    pub enabled: bool,
    /// The broker (None when `broker = ""`, allowed only while disabled).
    pub broker: Option<MqttBroker>,
    /// Sparkplug group id.
    pub group_id: String,
    /// Sparkplug edge node id ("" in the file: `machine.id`).
    pub edge_node_id: String,
    /// MQTT client id ("" in the file: `shield-<edge node id>`).
    pub client_id: String,
    /// Broker user ("" = anonymous).
    pub username: String,
    /// File holding the password ("" = none).
    pub password_file: String,
    /// PEM CA certificates ("" = none).
    pub ca_file: String,
    /// PEM client certificate chain ("" = none).
    pub client_cert_file: String,
    /// PEM client private key ("" = none).
    pub client_key_file: String,
    /// Summary NDATA rate [Hz].
    pub summary_rate_hz: f64,
    /// Event NDATA on telemetry changes.
    pub events: bool,
    /// Spool directory.
    pub spool_dir: String,
    /// Unsent messages kept.
    pub spool_max_messages: usize,
    /// Spool sync period [ms] (0: after every message).
    pub fsync_interval_ms: u64,
    /// MQTT keep-alive [s].
    pub keep_alive_s: u64,
}

/// A Sparkplug id (group, edge node): 1 to 64 of [A-Za-z0-9._-] (no `/ + #`).
fn sparkplug_id_ok(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// `host:port`, `mqtt://host[:port]` or `mqtts://host[:port]` (None: not one of those).
#[must_use]
pub fn parse_mqtt_broker(s: &str) -> Option<MqttBroker> {
    let (rest, tls, default_port) = if let Some(r) = s.strip_prefix("mqtts://") {
        (r, true, Some(8883))
    } else if let Some(r) = s.strip_prefix("mqtt://") {
        (r, false, Some(1883))
    } else {
        (s, false, None)
    };
    let rest = rest.strip_suffix('/').unwrap_or(rest);
    let (host, port) = match rest.rsplit_once(':') {
        Some((h, p)) if !h.ends_with(']') || h.starts_with('[') => {
            (h, Some(p.parse::<u16>().ok()?))
        }
        _ => (rest, None),
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let port = port.or(default_port)?;
    if host.is_empty() || port == 0 || host.contains(['/', '@', ' ']) {
        return None;
    }
    Some(MqttBroker {
        host: host.to_owned(),
        port,
        tls,
    })
}

/// Longest `machine.id` (it travels in the link parameters).
pub const MACHINE_ID_MAX: usize = 32;

/// The machine's identity (`[machine]`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MachineConfig {
    /// Short id naming the machine in the link check, SCADA and the fleet.
    pub id: String,
    /// Manufacturer.
    pub manufacturer: String,
    /// Model.
    pub model: String,
    /// Serial number.
    pub serial_number: String,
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

/// A configuration file after stage one: its layers applied (schema
/// migration, site file, shipped defaults: [`layers`]), syntax and schema
/// checked (no unknown key anywhere, every value of its type), values not
/// yet validated. Every process refuses a file with a misspelt key, even in
/// a section it does not read.
#[derive(Debug)]
pub struct ConfigFile {
    /// Where it came from (file name or "<embedded default>").
    pub source: String,
    /// The effective configuration as TOML (every key, this schema, the
    /// site file's keys in): what the black box records and replays.
    pub text: String,
    /// The tables, every key present.
    pub raw: raw::RawConfig,
    /// Where each key written in the file (or its site file) came from.
    pub origins: Origins,
    /// The file's schema version when it was older than this build's and
    /// was migrated in memory (`rt-controller config migrate` writes it).
    pub migrated_from: Option<i64>,
    /// What the migration changed, one line each.
    pub migration_notes: Vec<String>,
    /// The site file the process file names.
    pub site: Option<String>,
}

impl ConfigFile {
    /// Read and parse a file (its `site` path is relative to its directory).
    pub fn load(path: &Path) -> Result<ConfigFile, ConfigError> {
        let (text, file) = read_file(path)?;
        Self::parse_in(&text, &file, path.parent())
    }

    /// The embedded default profile.
    pub fn embedded_default() -> ConfigFile {
        // The shipped file is validated by unit tests; failing here is a build defect.
        Self::parse(DEFAULT_TOML, "<embedded default>").expect("embedded default.toml is valid")
    }

    /// Parse TOML text; `file` names it in errors (a `site` path is relative
    /// to the current directory).
    pub fn parse(text: &str, file: &str) -> Result<ConfigFile, ConfigError> {
        Self::parse_in(text, file, None)
    }

    /// Parse TOML text whose `site` path is relative to `dir`.
    pub fn parse_in(text: &str, file: &str, dir: Option<&Path>) -> Result<ConfigFile, ConfigError> {
        let l = layers::layered(text, file, dir)?;
        let raw = raw_of(&l.table, file, &l.origins)?;
        let mut effective = toml::Table::new();
        effective.insert(
            "schema_version".into(),
            toml::Value::Integer(SCHEMA_VERSION),
        );
        effective.extend(l.table);
        Ok(ConfigFile {
            source: file.to_string(),
            text: toml::to_string(&effective).expect("a parsed table prints"),
            raw,
            origins: l.origins,
            migrated_from: l.migrated_from,
            migration_notes: l.notes,
            site: l.site,
        })
    }

    /// The validator whose errors name this file and quote its values as
    /// written.
    pub fn validator(&self) -> Validator<'_> {
        Validator {
            file: &self.source,
            origins: Some(&self.origins),
        }
    }

    /// The one line a process logs at start about an older file (None: the
    /// file is of this schema).
    pub fn migration_warning(&self) -> Option<String> {
        let from = self.migrated_from?;
        Some(format!(
            "{}: schema_version {from} is older than this build's {SCHEMA_VERSION}; migrated in \
             memory ({}); `rt-controller config migrate {} --write` updates the file",
            self.source,
            self.migration_notes.join("; "),
            self.source
        ))
    }

    /// The keys every process must agree on.
    pub fn link(&self) -> Result<LinkKeys, ConfigError> {
        let v = self.validator();
        Ok(LinkKeys {
            machine_id: MachineId::new(&self.machine()?.id),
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
                &format!(
                    "must be >= plant.fc_n = {}",
                    v.written("plant.fc_n", s.fc_n)
                ),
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
            preflight_envelope: sm.preflight_envelope.clone(),
            preflight_scenarios: v.int(
                "simulate.preflight_scenarios",
                sm.preflight_scenarios,
                0,
                10_000,
            )? as u32,
            preflight_scenario_duration_s: v.range(
                "simulate.preflight_scenario_duration_s",
                sm.preflight_scenario_duration_s,
                1.0,
                3600.0,
            )?,
            preflight_seed: v.int("simulate.preflight_seed", sm.preflight_seed, 0, i64::MAX)?
                as u64,
        };
        if simulate.preflight_duration_s <= simulate.metrics_after_s {
            return Err(v.err(
                "simulate.preflight_duration_s",
                simulate.preflight_duration_s,
                &format!(
                    "must be > simulate.metrics_after_s = {}",
                    v.written("simulate.metrics_after_s", simulate.metrics_after_s)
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

    /// `[recording]`.
    pub fn recording(&self) -> Result<RecordingConfig, ConfigError> {
        let v = self.validator();
        let r = &self.raw.recording;
        if !matches!(r.compression.as_str(), "zstd" | "lz4" | "none") {
            return Err(v.err(
                "recording.compression",
                format!("{:?}", r.compression),
                "one of \"zstd\", \"lz4\", \"none\"",
            ));
        }
        let mb = |key: &str, x: f64| -> Result<u64, ConfigError> {
            Ok((v.range(key, x, 1.0, 1e9)? * 1024.0 * 1024.0) as u64)
        };
        let max_file_bytes = mb("recording.max_file_mb", r.max_file_mb)?;
        let disk_budget_bytes = mb("recording.disk_budget_mb", r.disk_budget_mb)?;
        if disk_budget_bytes < 2 * max_file_bytes {
            return Err(v.err(
                "recording.disk_budget_mb",
                r.disk_budget_mb,
                "at least twice recording.max_file_mb (the file being written and one more)",
            ));
        }
        let days = v.range("recording.retention_days", r.retention_days, 0.0, 36_500.0)?;
        Ok(RecordingConfig {
            dir: (!r.dir.is_empty()).then(|| r.dir.clone()),
            compression: r.compression.clone(),
            chunk_max_s: v.range("recording.chunk_max_s", r.chunk_max_s, 0.01, 60.0)?,
            snapshot_every_s: v.range(
                "recording.snapshot_every_s",
                r.snapshot_every_s,
                0.01,
                600.0,
            )?,
            max_file_bytes,
            max_file_s: v.range("recording.max_file_s", r.max_file_s, 1.0, 86_400.0)?,
            disk_budget_bytes,
            retention_s: (days > 0.0).then_some(days * 86_400.0),
            fsync: r.fsync,
        })
    }

    /// `[machine]`: the machine's identity.
    pub fn machine(&self) -> Result<MachineConfig, ConfigError> {
        let v = self.validator();
        let m = &self.raw.machine;
        if m.id.is_empty()
            || m.id.len() > MACHINE_ID_MAX
            || !m
                .id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        {
            return Err(v.err(
                "machine.id",
                format!("{:?}", m.id),
                &format!("must be 1 to {MACHINE_ID_MAX} characters of [A-Za-z0-9._-]"),
            ));
        }
        for (key, text) in [
            ("machine.manufacturer", &m.manufacturer),
            ("machine.model", &m.model),
            ("machine.serial_number", &m.serial_number),
        ] {
            if text.len() > 128 || text.chars().any(char::is_control) {
                return Err(v.err(
                    key,
                    format!("{text:?}"),
                    "must be at most 128 printable characters",
                ));
            }
        }
        Ok(MachineConfig {
            id: m.id.clone(),
            manufacturer: m.manufacturer.clone(),
            model: m.model.clone(),
            serial_number: m.serial_number.clone(),
        })
    }

    /// `[opcua]`.
    pub fn opcua(&self) -> Result<OpcuaConfig, ConfigError> {
        let v = self.validator();
        let o = &self.raw.opcua;
        let bad_listen = || {
            v.err(
                "opcua.listen",
                format!("\"{}\"", o.listen),
                "must be host:port with a port in [1, 65535], e.g. \"127.0.0.1:4840\" or \"0.0.0.0:4840\"",
            )
        };
        let (host, port) = o.listen.rsplit_once(':').ok_or_else(bad_listen)?;
        let port: u16 = port.parse().map_err(|_| bad_listen())?;
        let host_ok = !host.is_empty()
            && host
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_'));
        if port == 0 || !host_ok {
            return Err(bad_listen());
        }
        if o.pki_dir.is_empty() {
            return Err(v.err(
                "opcua.pki_dir",
                "\"\"",
                "must name a directory, e.g. \"opcua-pki\"",
            ));
        }
        Ok(OpcuaConfig {
            enabled: o.enabled,
            host: host.to_owned(),
            port,
            pki_dir: o.pki_dir.clone(),
            allow_none_security: o.allow_none_security,
            sample_interval_ms: v.int("opcua.sample_interval_ms", o.sample_interval_ms, 10, 1000)?
                as u64,
            max_sessions: v.int("opcua.max_sessions", o.max_sessions, 1, 100)? as usize,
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
            // (0, 3600] s: what every plant end's gate accepts (shield-plant-contract).
            command_timeout_s: {
                let t = v.pos("emulator.command_timeout_s", e.command_timeout_s)?;
                v.range("emulator.command_timeout_s", t, 0.0, 3600.0)?
            },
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

    /// `ipc.root_dir` ("" = iceoryx2's default), checked by `check`: the
    /// IPC layer's rule for the prefix tag this process will use (the
    /// config crate does not know iceoryx2), its error text the allowed part.
    pub fn ipc_root_dir<E: std::fmt::Display>(
        &self,
        check: impl FnOnce(&str) -> Result<(), E>,
    ) -> Result<String, ConfigError> {
        let root = &self.raw.ipc.root_dir;
        check(root).map_err(|e| {
            self.validator()
                .err("ipc.root_dir", format!("\"{root}\""), &e.to_string())
        })?;
        Ok(root.clone())
    }

    /// `[mqtt]`; `machine_id` fills an empty `edge_node_id`.
    pub fn mqtt(&self, machine_id: &str) -> Result<MqttConfig, ConfigError> {
        let v = self.validator();
        let m = &self.raw.mqtt;
        let broker = if m.broker.is_empty() {
            if m.enabled {
                return Err(v.err(
                    "mqtt.broker",
                    "\"\"",
                    "must name the broker when mqtt.enabled = true: host:port, mqtt://host[:port] or mqtts://host[:port]",
                ));
            }
            None
        } else {
            let Some(mut b) = parse_mqtt_broker(&m.broker) else {
                return Err(v.err(
                    "mqtt.broker",
                    format!("{:?}", m.broker),
                    "must be host:port, mqtt://host[:port] or mqtts://host[:port]",
                ));
            };
            b.tls |= !m.ca_file.is_empty();
            Some(b)
        };
        if broker.as_ref().is_some_and(|b| b.tls) && m.ca_file.is_empty() {
            return Err(v.err(
                "mqtt.ca_file",
                "\"\"",
                "must name a PEM file of CA certificates for mqtts://",
            ));
        }
        if !sparkplug_id_ok(&m.group_id) {
            return Err(v.err(
                "mqtt.group_id",
                format!("{:?}", m.group_id),
                "must be 1 to 64 characters of [A-Za-z0-9._-]",
            ));
        }
        let edge_node_id = if m.edge_node_id.is_empty() {
            machine_id.to_owned()
        } else {
            m.edge_node_id.clone()
        };
        if !sparkplug_id_ok(&edge_node_id) {
            return Err(v.err(
                "mqtt.edge_node_id",
                format!("{:?}", m.edge_node_id),
                "must be \"\" (machine.id) or 1 to 64 characters of [A-Za-z0-9._-]",
            ));
        }
        let client_id = if m.client_id.is_empty() {
            format!("shield-{edge_node_id}")
        } else {
            m.client_id.clone()
        };
        if client_id.len() > 128 || client_id.chars().any(|c| c.is_control() || c == ' ') {
            return Err(v.err(
                "mqtt.client_id",
                format!("{:?}", m.client_id),
                "must be at most 128 printable characters without spaces",
            ));
        }
        if !m.password_file.is_empty() && m.username.is_empty() {
            return Err(v.err(
                "mqtt.username",
                "\"\"",
                "must name the broker user when mqtt.password_file is set",
            ));
        }
        if m.client_cert_file.is_empty() != m.client_key_file.is_empty() {
            let key = if m.client_cert_file.is_empty() {
                "mqtt.client_cert_file"
            } else {
                "mqtt.client_key_file"
            };
            return Err(v.err(
                key,
                "\"\"",
                "must be set together with the other of mqtt.client_cert_file and mqtt.client_key_file",
            ));
        }
        if m.spool_dir.is_empty() {
            return Err(v.err(
                "mqtt.spool_dir",
                "\"\"",
                "must name a directory, e.g. \"mqtt-spool\"",
            ));
        }
        Ok(MqttConfig {
            enabled: m.enabled,
            broker,
            group_id: m.group_id.clone(),
            edge_node_id,
            client_id,
            username: m.username.clone(),
            password_file: m.password_file.clone(),
            ca_file: m.ca_file.clone(),
            client_cert_file: m.client_cert_file.clone(),
            client_key_file: m.client_key_file.clone(),
            summary_rate_hz: v.range("mqtt.summary_rate_hz", m.summary_rate_hz, 0.01, 100.0)?,
            events: m.events,
            spool_dir: m.spool_dir.clone(),
            spool_max_messages: v.int(
                "mqtt.spool_max_messages",
                m.spool_max_messages,
                10,
                1_000_000,
            )? as usize,
            fsync_interval_ms: v.int("mqtt.fsync_interval_ms", m.fsync_interval_ms, 0, 60_000)?
                as u64,
            keep_alive_s: v.int("mqtt.keep_alive_s", m.keep_alive_s, 5, 3600)? as u64,
        })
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

/// Stage one: the effective tables into the raw schema with the path of every key
/// tracked (`serde_path_to_error`), so an error names the key it is about, the file that
/// wrote it and where.
fn raw_of(
    table: &toml::Table,
    file: &str,
    origins: &Origins,
) -> Result<raw::RawConfig, ConfigError> {
    serde_path_to_error::deserialize(toml::Value::Table(table.clone())).map_err(|e| {
        let message = e.inner().message().trim().replace('\n', " ");
        let table = e.path().to_string();
        let key = key_of(&e);
        // A missing key is reported where the table that lacks it starts.
        let missing = missing_field(&message);
        let unknown = unknown_field(&message).is_some();
        let (file, (line, column)) = match (origins.get(&key), origins.get(&table)) {
            (Some(o), _) if unknown => (o.file.clone(), o.key_at),
            (Some(o), _) => (o.file.clone(), o.value_at),
            (None, Some(t)) if missing.is_some() => (t.file.clone(), t.key_at),
            _ => (file.to_string(), (0, 0)),
        };
        ConfigError::Parse {
            file,
            line,
            column,
            key,
            message,
        }
    })
}

/// The dotted key a serde error is about: serde reports a missing key at the
/// table that lacks it, so its name is added to the table's path.
fn key_of(e: &serde_path_to_error::Error<toml::de::Error>) -> String {
    let path = e.path().to_string();
    let key = match missing_field(e.inner().message()) {
        Some(field) if path == "." => field.to_string(),
        Some(field) => format!("{path}.{field}"),
        None => path,
    };
    if key == "." { String::new() } else { key }
}

/// The field name of serde's "unknown field `name`, expected ..." message.
fn unknown_field(message: &str) -> Option<&str> {
    message.strip_prefix("unknown field `")?.split('`').next()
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
        let key = key_of(&e);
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

/// A number for a message, the way an engineer writes it: `1e-6`,
/// `1.28e7`, `0.98` (Rust's shortest round trip, in exponent form outside
/// [1e-3, 1e5)).
pub fn num(x: f64) -> String {
    if x != 0.0 && x.is_finite() && !(1e-3..1e5).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// Stage-two checks with errors naming this file: one line with the key,
/// the value as read and what is allowed. Each process builds its own
/// typed sections with it.
#[derive(Debug, Clone, Copy)]
pub struct Validator<'a> {
    file: &'a str,
    origins: Option<&'a Origins>,
}

impl<'a> Validator<'a> {
    /// A validator whose errors name `file`.
    pub fn new(file: &'a str) -> Self {
        Self {
            file,
            origins: None,
        }
    }

    /// The error for `key = value`, with what is allowed. A key the file (or
    /// its site file) wrote is quoted as written there and names that file;
    /// a key it left to the shipped default says so.
    pub fn err(&self, key: &str, value: impl fmt::Display, allowed: &str) -> ConfigError {
        let (file, value) = match self.origins {
            Some(origins) => match origins.get(key) {
                Some(o) => (o.file.clone(), o.text.clone()),
                None => match layers::shipped_origins().get(key) {
                    Some(o) => (
                        self.file.to_string(),
                        format!("{} (the shipped default)", o.text),
                    ),
                    None => (self.file.to_string(), value.to_string()),
                },
            },
            None => (self.file.to_string(), value.to_string()),
        };
        ConfigError::Invalid {
            file,
            key: key.to_string(),
            value,
            allowed: allowed.to_string(),
        }
    }

    /// The value of `key` for a message about another key: as written in
    /// the file, else as the engineer would write it.
    pub fn written(&self, key: &str, v: f64) -> String {
        self.origins
            .and_then(|o| o.get(key))
            .or_else(|| layers::shipped_origins().get(key))
            .map_or_else(|| num(v), |o| o.text.clone())
    }

    /// Finite and strictly positive.
    pub fn pos(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, num(v), "must be finite and > 0"))
        }
    }

    /// Finite and >= 0.
    pub fn nonneg(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, num(v), "must be finite and >= 0"))
        }
    }

    /// Finite.
    pub fn finite(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(key, num(v), "must be finite"))
        }
    }

    /// Finite and in [lo, hi].
    pub fn range(&self, key: &str, v: f64, lo: f64, hi: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(self.err(
                key,
                num(v),
                &format!("must be in [{}, {}]", num(lo), num(hi)),
            ))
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
                num(v),
                &format!(
                    "must be in (0, actuator.p_max_n = {}]",
                    self.written("actuator.p_max_n", p_max)
                ),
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
        assert_eq!(absent.compression, "zstd");
        assert_eq!(absent.max_file_bytes, 256 * 1048576);
        assert_eq!(absent.retention_s, Some(30.0 * 86400.0));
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
                .starts_with("x.toml: recording.disk_budget_mb = 300.0: at least twice"),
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
            "x.toml: hmi.history_s = 1.0: must be in [10, 86400]"
        );
        f.link().unwrap();
        f.emulator().unwrap();
        f.cycle().unwrap();
    }

    /// `[mqtt]`: off by default; errors name the file, the key and what is allowed.
    #[test]
    fn mqtt_section() {
        let f = ConfigFile::parse(DEFAULT_TOML, "x.toml").unwrap();
        let m = f.mqtt("shield-1").unwrap();
        assert!(!m.enabled);
        assert_eq!(m.broker, None);
        assert_eq!(m.edge_node_id, "shield-1");
        assert_eq!(m.client_id, "shield-shield-1");
        assert_eq!(m.summary_rate_hz, 1.0);
        let on = |extra: &[(&str, &str)]| {
            let mut t = with(
                "enabled = false\nbroker = \"\"",
                "enabled = true\nbroker = \"b:1883\"",
            );
            for (a, b) in extra {
                t = t.replacen(a, b, 1);
            }
            ConfigFile::parse(&t, "x.toml").unwrap().mqtt("m7")
        };
        let m = on(&[]).unwrap();
        assert_eq!(
            m.broker,
            Some(MqttBroker {
                host: "b".into(),
                port: 1883,
                tls: false
            })
        );
        let err = |extra: &[(&str, &str)]| on(extra).unwrap_err().to_string();
        assert_eq!(
            err(&[("broker = \"b:1883\"", "broker = \"\"")]),
            "x.toml: mqtt.broker = \"\": must name the broker when mqtt.enabled = true: host:port, mqtt://host[:port] or mqtts://host[:port]"
        );
        assert_eq!(
            err(&[("broker = \"b:1883\"", "broker = \"b:x\"")]),
            "x.toml: mqtt.broker = \"b:x\": must be host:port, mqtt://host[:port] or mqtts://host[:port]"
        );
        assert_eq!(
            err(&[("broker = \"b:1883\"", "broker = \"mqtts://b\"")]),
            "x.toml: mqtt.ca_file = \"\": must name a PEM file of CA certificates for mqtts://"
        );
        assert_eq!(
            err(&[("summary_rate_hz = 1.0", "summary_rate_hz = 0.0")]),
            "x.toml: mqtt.summary_rate_hz = 0.0: must be in [0.01, 100]"
        );
        assert_eq!(
            err(&[("spool_max_messages = 20000", "spool_max_messages = 5")]),
            "x.toml: mqtt.spool_max_messages = 5: must be an integer in [10, 1000000]"
        );
        assert_eq!(
            err(&[("keep_alive_s = 30", "keep_alive_s = 1")]),
            "x.toml: mqtt.keep_alive_s = 1: must be an integer in [5, 3600]"
        );
        assert_eq!(
            err(&[("fsync_interval_ms = 1000", "fsync_interval_ms = -1")]),
            "x.toml: mqtt.fsync_interval_ms = -1: must be an integer in [0, 60000]"
        );
        assert_eq!(
            err(&[("group_id = \"shield\"", "group_id = \"a/b\"")]),
            "x.toml: mqtt.group_id = \"a/b\": must be 1 to 64 characters of [A-Za-z0-9._-]"
        );
        assert_eq!(
            err(&[("password_file = \"\"", "password_file = \"pw\"")]),
            "x.toml: mqtt.username = \"\": must name the broker user when mqtt.password_file is set"
        );
        assert!(
            err(&[("client_cert_file = \"\"", "client_cert_file = \"c.pem\"")])
                .starts_with("x.toml: mqtt.client_key_file = \"\"")
        );
        let m = on(&[
            (
                "broker = \"b:1883\"",
                "broker = \"mqtts://broker.site:8884\"",
            ),
            ("ca_file = \"\"", "ca_file = \"ca.pem\""),
            ("edge_node_id = \"\"", "edge_node_id = \"tbm-7\""),
        ])
        .unwrap();
        assert_eq!(
            m.broker,
            Some(MqttBroker {
                host: "broker.site".into(),
                port: 8884,
                tls: true
            })
        );
        assert_eq!(m.client_id, "shield-tbm-7");
        // An unknown key is refused by the raw schema, naming it.
        let t = with("keep_alive_s = 30", "keep_alive_s = 30\nkeepalive = 3");
        assert!(
            ConfigFile::parse(&t, "x.toml")
                .unwrap_err()
                .to_string()
                .contains("keepalive")
        );
    }

    #[test]
    fn mqtt_broker_forms() {
        let b = |s: &str| parse_mqtt_broker(s).map(|b| (b.host, b.port, b.tls));
        assert_eq!(b("localhost:1883"), Some(("localhost".into(), 1883, false)));
        assert_eq!(b("mqtt://10.0.0.1"), Some(("10.0.0.1".into(), 1883, false)));
        assert_eq!(b("mqtts://h/"), Some(("h".into(), 8883, true)));
        assert_eq!(b("[::1]:1884"), Some(("::1".into(), 1884, false)));
        assert_eq!(b("localhost"), None);
        assert_eq!(b("h:0"), None);
        assert_eq!(b("mqtt://u@h:1"), None);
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
    fn a_missing_key_takes_the_shipped_default_and_an_incomplete_model_names_its_key() {
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("period_s = "))
            .unwrap();
        let f = ConfigFile::parse(&with(line, ""), "x.toml").unwrap();
        assert_eq!(f.cycle().unwrap().period_s, 1e-3);
        assert!(f.origins.get("cycle.period_s").is_none());
        // A missing table is every key of it at its default.
        let a = DEFAULT_TOML.find("[ipc]").unwrap();
        let b = a + DEFAULT_TOML[a..].find("[hmi]").unwrap();
        let f = ConfigFile::parse(
            &format!("{}{}", &DEFAULT_TOML[..a], &DEFAULT_TOML[b..]),
            "x.toml",
        )
        .unwrap();
        assert_eq!(f.ipc_prefix().unwrap(), "");
        // [model] has no default (absent: the nominal [plant]); written, it is whole.
        let text = format!("{DEFAULT_TOML}\n[model]\nfc_n = 7e5\n");
        let (line, col) = position(&text, "model]");
        let e = ConfigFile::parse(&text, "x.toml").unwrap_err().to_string();
        assert_eq!(
            e,
            format!("x.toml:{line}:{col}: model.fs_n: missing field `fs_n`")
        );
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
    fn opcua_section() {
        let o = ConfigFile::embedded_default().opcua().unwrap();
        assert!(!o.enabled, "the quick start serves no OPC UA");
        assert_eq!((o.host.as_str(), o.port), ("127.0.0.1", 4840));
        assert!(!o.allow_none_security);
        assert_eq!((o.sample_interval_ms, o.max_sessions), (50, 20));
        for (bad, allowed) in [
            ("listen = \"4840\"", "must be host:port"),
            ("listen = \"127.0.0.1:0\"", "must be host:port"),
            ("listen = \"127.0.0.1:70000\"", "must be host:port"),
            ("listen = \"opc.tcp://h:4840\"", "must be host:port"),
            ("listen = \":4840\"", "must be host:port"),
        ] {
            let f = ConfigFile::parse(&with("listen = \"127.0.0.1:4840\"", bad), "x.toml").unwrap();
            let e = f.opcua().unwrap_err().to_string();
            assert!(e.starts_with("x.toml: opcua.listen = "), "{bad}: {e}");
            assert!(e.contains(allowed), "{bad}: {e}");
        }
        let f = ConfigFile::parse(
            &with("sample_interval_ms = 50 ", "sample_interval_ms = 5 "),
            "x.toml",
        )
        .unwrap();
        assert_eq!(
            f.opcua().unwrap_err().to_string(),
            "x.toml: opcua.sample_interval_ms = 5: must be an integer in [10, 1000]"
        );
        let f = ConfigFile::parse(&with("pki_dir = \"opcua-pki\"", "pki_dir = \"\""), "x.toml")
            .unwrap();
        assert!(
            f.opcua()
                .unwrap_err()
                .to_string()
                .starts_with("x.toml: opcua.pki_dir = \"\""),
        );
        let f = ConfigFile::parse(
            &with(
                "listen = \"127.0.0.1:4840\"",
                "listen = \"plc-7.site:4841\"",
            ),
            "x.toml",
        )
        .unwrap();
        let o = f.opcua().unwrap();
        assert_eq!((o.host.as_str(), o.port), ("plc-7.site", 4841));
    }

    #[test]
    fn range_errors_name_key_value_and_range() {
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("period_s = "))
            .unwrap();
        let f = ConfigFile::parse(&with(line, "period_s = 0.0"), "x.toml").unwrap();
        let e = f.cycle().unwrap_err().to_string();
        assert_eq!(e, "x.toml: cycle.period_s = 0.0: must be in [1e-6, 1]");
        assert_eq!(f.link().unwrap_err().to_string(), e);
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("p_max_n = "))
            .unwrap();
        let f = ConfigFile::parse(&with(line, "p_max_n = -1.0"), "x.toml").unwrap();
        let e = f.link().unwrap_err().to_string();
        assert_eq!(e, "x.toml: actuator.p_max_n = -1.0: must be finite and > 0");
        let f = ConfigFile::parse(&with("fs_n = 7.77e6 ", "fs_n = 1.0 "), "x.toml").unwrap();
        assert_eq!(
            f.plant().unwrap_err().to_string(),
            "x.toml: plant.fs_n = 1.0: must be >= plant.fc_n = 6.99e5"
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
                e.starts_with(&format!("x.toml: emulator.safe_thrust_n = {bad}: "))
                    && e.ends_with("must be in (0, actuator.p_max_n = 1.28e7]"),
                "{e}"
            );
        }
        let p_max = ConfigFile::embedded_default().link().unwrap().p_max_n;
        let ok = ConfigFile::parse(&with(line, &format!("safe_thrust_n = {p_max:e}")), "x.toml");
        assert_eq!(ok.unwrap().emulator().unwrap().safe_thrust_n, p_max);
    }

    /// The gate of every plant end takes a timeout in (0, 3600] s; the file must not
    /// promise one it refuses.
    #[test]
    fn emulator_command_timeout_is_what_a_plant_end_accepts() {
        let line = DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("command_timeout_s = "))
            .unwrap();
        for (bad, allowed) in [
            ("0.0", "must be finite and > 0"),
            ("3601.0", "must be in [0, 3600]"),
        ] {
            let e = ConfigFile::parse(&with(line, &format!("command_timeout_s = {bad}")), "x.toml")
                .unwrap()
                .emulator()
                .unwrap_err()
                .to_string();
            assert!(e.ends_with(allowed), "{e}");
        }
        let ok = ConfigFile::parse(&with(line, "command_timeout_s = 3600.0"), "x.toml");
        assert_eq!(ok.unwrap().emulator().unwrap().command_timeout_s, 3600.0);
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
