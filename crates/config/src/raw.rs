//! Stage one: the effective tables (the file through its layers,
//! [`crate::layers`]: every key present, the shipped default's value where
//! the file is silent), every table closed to unknown keys. Field names are
//! the keys; their meaning and units are documented in `config/README.md`
//! and the shipped `config/*.toml`. Only `[model]` stays optional: absent,
//! the controller's model is the nominal `[plant]`.

use serde::Deserialize;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawConfig {
    pub plant: RawPlant,
    pub actuator: RawActuator,
    pub model: Option<RawModel>,
    pub reference: RawReference,
    pub law: RawLaw,
    pub sensors: RawSensors,
    pub cycle: RawCycle,
    pub safety: RawSafety,
    pub simulate: RawSimulate,
    pub rt: RawRt,
    pub watchdog: RawWatchdog,
    pub emulator: RawEmulator,
    pub ipc: RawIpc,
    pub hmi: RawHmi,
    pub opcua: RawOpcua,
    pub recording: RawRecording,
    pub machine: RawMachine,
    pub mqtt: RawMqtt,
}

/// `[machine]`: the machine's identity (a site key; SCADA and the fleet
/// name the machine by it).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawMachine {
    pub id: String,
    pub manufacturer: String,
    pub model: String,
    pub serial_number: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawRecording {
    pub dir: String,
    pub compression: String,
    pub chunk_max_s: f64,
    pub snapshot_every_s: f64,
    pub max_file_mb: f64,
    pub max_file_s: f64,
    pub disk_budget_mb: f64,
    pub retention_days: f64,
    pub fsync: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawPlant {
    pub fc_n: f64,
    pub fs_n: f64,
    pub sigma0_n_per_m: f64,
    pub sigma1_n_s_per_m: f64,
    pub sigma2_n_s_per_m: f64,
    pub vs_mps: f64,
    pub earth_pressure_n: f64,
    pub mass_base_kg: f64,
    pub mass_amplitude_kg: f64,
    pub mass_omega_rad_per_s: f64,
    pub x1_0_m: f64,
    pub x2_0_mps: f64,
    pub z0_m: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawActuator {
    pub p_max_n: f64,
    pub f_min_n: f64,
    pub f_u0_n: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawModel {
    pub fc_n: f64,
    pub fs_n: f64,
    pub sigma0_n_per_m: f64,
    pub sigma1_n_s_per_m: f64,
    pub sigma2_n_s_per_m: f64,
    pub vs_mps: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawReference {
    pub velocity_mps: f64,
    pub soft_start_tau_s: f64,
    pub retarget_tau_s: f64,
    pub velocity_max_mps: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawLaw {
    pub kind: String,
    pub friction_state: String,
    pub backstepping: RawBackstepping,
    pub pi_ff: RawPiFf,
    pub observer: RawObserver,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawBackstepping {
    pub kb2: f64,
    pub kb3: f64,
    pub a: f64,
    pub b: f64,
    pub c: f64,
    pub c1: f64,
    pub c2: f64,
    pub c3: f64,
    pub r: Vec<f64>,
    pub leakage: f64,
    pub md_kg_per_s: f64,
    pub rbf_centres: Vec<f64>,
    pub rbf_width: f64,
    pub anti_windup: bool,
    pub filter_step: String,
    pub theta2_max: f64,
    pub estimate_prior: String,
}

/// `[sensors]`: which sensors the machine has, as the controller sees it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawSensors {
    pub velocity: String,
    pub estimator_bandwidth_rad_per_s: f64,
    pub frozen_distance_m: f64,
}

/// `[law.observer]`: the load observer, start capture and speed governor.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawObserver {
    pub enabled: bool,
    pub bandwidth_rad_per_s: f64,
    pub delay_samples: i64,
    pub mass_kg: f64,
    pub thrust_margin: f64,
    pub feed_law: bool,
    pub capture_s: f64,
    pub governor_tau_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawPiFf {
    pub wc_rad_per_s: f64,
    pub ki_ratio: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawCycle {
    pub period_s: f64,
    pub delay_samples: i64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawSafety {
    pub action: String,
    pub ramp_target_n: f64,
    pub ramp_rate_n_per_s: f64,
    pub stop_rate_n_per_s: f64,
    pub recovery_samples: i64,
    pub recovery_blend_s: f64,
    pub latch_law_faults: bool,
    pub x1_min_m: f64,
    pub x1_max_m: f64,
    pub x2_max_abs_mps: f64,
    pub max_jump_m: f64,
    pub consistency_limit_m: f64,
    pub consistency_tau_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawSimulate {
    pub duration_s: f64,
    pub plant_max_substep_s: f64,
    pub metrics_after_s: f64,
    pub preflight_duration_s: f64,
    pub preflight_max_abs_e1_m: f64,
    pub preflight_envelope: String,
    pub preflight_scenarios: i64,
    pub preflight_scenario_duration_s: f64,
    pub preflight_seed: i64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawRt {
    pub cpu: i64,
    pub fifo_priority: i64,
    pub lock_memory: bool,
    pub hold_cpu_dma_latency: bool,
    pub timer_slack_ns: i64,
    pub prefault_stack_bytes: i64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawWatchdog {
    pub stale_periods: i64,
    pub gap_storm_gaps: i64,
    pub gap_storm_window_periods: i64,
    pub plant_lost_s: f64,
    pub overrun_budget: i64,
    pub overrun_window_periods: i64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawEmulator {
    pub mode: String,
    pub noise_x1_m: f64,
    pub noise_x2_mps: f64,
    pub quantization_x1_m: f64,
    pub noise_seed: i64,
    pub command_timeout_s: f64,
    pub safe_thrust_n: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawIpc {
    pub prefix: String,
    pub root_dir: String,
}

/// `[opcua]`: the bridge's OPC UA server for the machine's SCADA.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawOpcua {
    pub enabled: bool,
    pub listen: String,
    pub pki_dir: String,
    pub allow_none_security: bool,
    pub sample_interval_ms: i64,
    pub max_sessions: i64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawHmi {
    pub listen: String,
    pub history_s: f64,
    pub history_rate_hz: f64,
    pub users_file: String,
    pub session_ttl_s: i64,
}

/// `[mqtt]`: the fleet telemetry publisher of hmi-bridge (Sparkplug B).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawMqtt {
    pub enabled: bool,
    pub broker: String,
    pub group_id: String,
    pub edge_node_id: String,
    pub client_id: String,
    pub username: String,
    pub password_file: String,
    pub ca_file: String,
    pub client_cert_file: String,
    pub client_key_file: String,
    pub summary_rate_hz: f64,
    pub events: bool,
    pub spool_dir: String,
    pub spool_max_messages: i64,
    pub fsync_interval_ms: i64,
    pub keep_alive_s: i64,
}
