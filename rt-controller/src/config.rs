//! The controller process's view of a configuration file: the sections it
//! reads, validated, and the one place `[actuator]`, `[model]`,
//! `[reference]`, `[law]` and `[safety]` become the control core's typed
//! [`ControllerConfig`] (the config crate deliberately knows no pure core).
//! `[hmi]` is not read here: a bad `[hmi]` stops the HMI, not the cycle
//! (`check-config` still reports it).

use std::path::Path;

use shield_config::raw::RawConfig;
use shield_config::{
    ConfigError, ConfigFile, CycleConfig, EmulatorConfig, HmiConfig, LinkKeys, PlantSection,
    RtConfig, SimulateConfig, Validator, WatchdogConfig,
};
use shield_control::interlock::{InterlockConfig, SafeAction, ValidationLimits};
use shield_control::load_observer::MAX_OBSERVER_DELAY;
use shield_control::rbf::RbfLayout;
use shield_control::{
    BacksteppingGains, ControllerConfig, EstimatePrior, FilterStep, FrictionSource,
    LoadObserverConfig, NominalModel, PiFfGains, ReferenceConfig, VelocityEstimatorConfig,
    VelocitySource,
};
use shield_plant_config::PlantConfig;
use shield_program::codes::{law_from_name, law_names_quoted};

pub use shield_config::{DEFAULT_TOML, PAPER_TOML};

/// Everything the controller process reads, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Where it came from (file name or "<embedded default>").
    pub source: String,
    /// The file's text (the black box records it).
    pub text: String,
    /// The black box.
    pub recording: shield_config::RecordingConfig,
    /// The plant the loopback integrates (simulate, preflight).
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
    /// Emulator settings (the loopback's sensors, timeout and safe thrust).
    pub emulator: EmulatorConfig,
    /// iceoryx2 prefix ("" = the default, overridable by SHIELD_IPC_PREFIX).
    pub ipc_prefix: String,
    /// iceoryx2 root directory ("" = iceoryx2's default, overridable by SHIELD_IPC_ROOT_DIR).
    pub ipc_root_dir: String,
    /// Operator command limit V_max [m/s].
    pub velocity_max_mps: f64,
    /// The machine's identity.
    pub machine: shield_config::MachineConfig,
    /// Set when the file was of an older schema and migrated in memory: the
    /// line the process logs at start.
    pub migration_warning: Option<String>,
}

impl Config {
    /// Load and validate a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        Self::from_file(&ConfigFile::load(path)?)
    }

    /// The embedded default profile.
    pub fn embedded_default() -> Config {
        // The shipped file is validated by a unit test; failing here is a build defect.
        Self::parse(DEFAULT_TOML, "<embedded default>").expect("embedded default.toml is valid")
    }

    /// Parse and validate TOML text; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<Config, ConfigError> {
        Self::from_file(&ConfigFile::parse(text, file)?)
    }

    /// Validate the sections the controller reads.
    pub fn from_file(f: &ConfigFile) -> Result<Config, ConfigError> {
        let link = f.link()?;
        let plant = f.plant()?;
        let ipc_prefix = f.ipc_prefix()?;
        Ok(Config {
            source: f.source.clone(),
            text: f.text.clone(),
            recording: f.recording()?,
            plant: PlantConfig::from_section(&plant),
            controller: controller_config(f, &plant, &link)?,
            cycle: f.cycle()?,
            simulate: f.simulate()?,
            rt: f.rt()?,
            watchdog: f.watchdog()?,
            emulator: f.emulator()?,
            ipc_root_dir: f
                .ipc_root_dir(|r| shield_protocol::check_config_root_dir(r, &ipc_prefix))?,
            ipc_prefix,
            velocity_max_mps: link.velocity_max_mps,
            machine: f.machine()?,
            migration_warning: f.migration_warning(),
        })
    }

    /// The keys the emulator and the HMI must agree on.
    pub fn link_keys(&self) -> LinkKeys {
        LinkKeys {
            machine_id: shield_config::MachineId::new(&self.machine.id),
            period_s: self.cycle.period_s,
            p_max_n: self.controller.interlock.p_max_n,
            velocity_max_mps: self.velocity_max_mps,
        }
    }
}

/// `check-config`: the controller's sections and every other process's
/// (a file is checked for the whole stack before it is deployed).
pub fn check_whole_file(f: &ConfigFile) -> Result<(Config, HmiConfig), ConfigError> {
    Ok((Config::from_file(f)?, f.hmi()?))
}

/// The control core's configuration from the controller's sections.
pub fn controller_config(
    f: &ConfigFile,
    plant: &PlantSection,
    link: &LinkKeys,
) -> Result<ControllerConfig, ConfigError> {
    let v = f.validator();
    let r = &f.raw;
    // In the order of the file's sections, so the first error a file has is the
    // one reported.
    let (f_min, f_u0) = actuator(&v, r, link.p_max_n)?;
    let model = nominal_model(&v, r, plant, link.p_max_n)?;
    let reference = reference(&v, r, link.velocity_max_mps)?;
    let law = law_kind(&v, r)?;
    let friction = friction_source(&v, r)?;
    let gains = backstepping_gains(&v, r)?;
    let load = load_observer(&v, r)?;
    let pi = PiFfGains {
        wc_rad_per_s: v.pos("law.pi_ff.wc_rad_per_s", r.law.pi_ff.wc_rad_per_s)?,
        ki_ratio: v.pos("law.pi_ff.ki_ratio", r.law.pi_ff.ki_ratio)?,
    };
    let interlock = interlock(&v, r, f_min, link.p_max_n)?;
    let limits = validation_limits(&v, r)?;
    let (velocity, estimator) = sensors(&v, r)?;
    Ok(ControllerConfig {
        law,
        friction,
        model,
        gains,
        pi,
        reference,
        interlock,
        limits,
        f_u0_n: f_u0,
        x1_0_m: plant.x1_0_m,
        z0_m: 0.0,
        recovery_blend_s: v.pos("safety.recovery_blend_s", r.safety.recovery_blend_s)?,
        load,
        velocity,
        estimator,
    })
}

/// `[actuator]`: the least thrust f_min in (0, P_max) and the start thrust in
/// [f_min, P_max].
fn actuator(v: &Validator<'_>, r: &RawConfig, p_max: f64) -> Result<(f64, f64), ConfigError> {
    let a = &r.actuator;
    let f_min = v.pos("actuator.f_min_n", a.f_min_n)?;
    if f_min >= p_max {
        return Err(v.err(
            "actuator.f_min_n",
            f_min,
            &format!(
                "must be in (0, actuator.p_max_n = {})",
                v.written("actuator.p_max_n", p_max)
            ),
        ));
    }
    let f_u0 = v.range("actuator.f_u0_n", a.f_u0_n, f_min, p_max)?;
    Ok((f_min, f_u0))
}

/// `[model]`: the controller's nominal friction model; without the section, the
/// plant's own parameters (a perfect model).
fn nominal_model(
    v: &Validator<'_>,
    r: &RawConfig,
    plant: &PlantSection,
    p_max: f64,
) -> Result<NominalModel, ConfigError> {
    let model = match &r.model {
        None => NominalModel {
            fc_n: plant.fc_n,
            fs_n: plant.fs_n,
            sigma0_n_per_m: plant.sigma0_n_per_m,
            sigma1_n_s_per_m: plant.sigma1_n_s_per_m,
            sigma2_n_s_per_m: plant.sigma2_n_s_per_m,
            vs_mps: plant.vs_mps,
            p_max_n: p_max,
        },
        Some(m) => NominalModel {
            fc_n: v.pos("model.fc_n", m.fc_n)?,
            fs_n: v.pos("model.fs_n", m.fs_n)?,
            sigma0_n_per_m: v.pos("model.sigma0_n_per_m", m.sigma0_n_per_m)?,
            sigma1_n_s_per_m: v.nonneg("model.sigma1_n_s_per_m", m.sigma1_n_s_per_m)?,
            sigma2_n_s_per_m: v.pos("model.sigma2_n_s_per_m", m.sigma2_n_s_per_m)?,
            vs_mps: v.pos("model.vs_mps", m.vs_mps)?,
            p_max_n: p_max,
        },
    };
    if model.fs_n < model.fc_n {
        return Err(v.err(
            "model.fs_n",
            model.fs_n,
            &format!(
                "must be >= model.fc_n = {}",
                v.written("model.fc_n", model.fc_n)
            ),
        ));
    }
    Ok(model)
}

/// `[reference]`: the speed setpoint in [0, V_max] and its soft start and retarget.
fn reference(v: &Validator<'_>, r: &RawConfig, v_max: f64) -> Result<ReferenceConfig, ConfigError> {
    let rf = &r.reference;
    Ok(ReferenceConfig {
        velocity_mps: v.range("reference.velocity_mps", rf.velocity_mps, 0.0, v_max)?,
        soft_start_tau_s: v.nonneg("reference.soft_start_tau_s", rf.soft_start_tau_s)?,
        retarget_tau_s: v.pos("reference.retarget_tau_s", rf.retarget_tau_s)?,
    })
}

/// `law.kind`, by the one list of law names.
fn law_kind(v: &Validator<'_>, r: &RawConfig) -> Result<shield_control::LawKind, ConfigError> {
    law_from_name(&r.law.kind).map_err(|_| {
        v.err(
            "law.kind",
            format!("\"{}\"", r.law.kind),
            &format!("must be one of {}", law_names_quoted()),
        )
    })
}

/// `law.friction_state`: where the law takes the bristle state from.
fn friction_source(v: &Validator<'_>, r: &RawConfig) -> Result<FrictionSource, ConfigError> {
    match r.law.friction_state.as_str() {
        "observer" => Ok(FrictionSource::Observer),
        "truth" => Ok(FrictionSource::Truth),
        "zero" => Ok(FrictionSource::Zero),
        other => Err(v.err(
            "law.friction_state",
            format!("\"{other}\""),
            "must be one of \"observer\", \"truth\", \"zero\"",
        )),
    }
}

/// `[law.backstepping]`: the paper's gains, adaptation rates and RBF layout.
fn backstepping_gains(v: &Validator<'_>, r: &RawConfig) -> Result<BacksteppingGains, ConfigError> {
    let b = &r.law.backstepping;
    let rates: [f64; 7] = b.r.as_slice().try_into().map_err(|_| {
        v.err(
            "law.backstepping.r",
            format!("{:?}", b.r),
            "must be an array of 7 adaptation rates r1..r7",
        )
    })?;
    for (i, &ri) in rates.iter().enumerate() {
        v.pos(&format!("law.backstepping.r[{i}]"), ri)?;
    }
    let centres: [f64; 7] = b.rbf_centres.as_slice().try_into().map_err(|_| {
        v.err(
            "law.backstepping.rbf_centres",
            format!("{:?}", b.rbf_centres),
            "must be an array of 7 centres",
        )
    })?;
    for (i, &ci) in centres.iter().enumerate() {
        v.finite(&format!("law.backstepping.rbf_centres[{i}]"), ci)?;
    }
    Ok(BacksteppingGains {
        kb2: v.pos("law.backstepping.kb2", b.kb2)?,
        kb3: v.pos("law.backstepping.kb3", b.kb3)?,
        a: v.pos("law.backstepping.a", b.a)?,
        b: v.pos("law.backstepping.b", b.b)?,
        c: v.nonneg("law.backstepping.c", b.c)?,
        c1: v.pos("law.backstepping.c1", b.c1)?,
        c2: v.pos("law.backstepping.c2", b.c2)?,
        c3: v.pos("law.backstepping.c3", b.c3)?,
        r: rates,
        leakage: v.pos("law.backstepping.leakage", b.leakage)?,
        md_kg_per_s: v.nonneg("law.backstepping.md_kg_per_s", b.md_kg_per_s)?,
        rbf: RbfLayout {
            centres,
            width: v.pos("law.backstepping.rbf_width", b.rbf_width)?,
        },
        anti_windup: b.anti_windup,
        filter_step: match b.filter_step.as_str() {
            "euler" => FilterStep::Euler,
            "exact" => FilterStep::Exact,
            other => {
                return Err(v.err(
                    "law.backstepping.filter_step",
                    format!("\"{other}\""),
                    "must be \"euler\" or \"exact\"",
                ));
            }
        },
        theta2_max: if b.theta2_max == f64::INFINITY {
            f64::INFINITY
        } else {
            v.nonneg("law.backstepping.theta2_max", b.theta2_max)?
        },
        estimate_prior: match b.estimate_prior.as_str() {
            "zero" => EstimatePrior::Zero,
            "nominal" => EstimatePrior::Nominal,
            other => {
                return Err(v.err(
                    "law.backstepping.estimate_prior",
                    format!("\"{other}\""),
                    "must be \"zero\" or \"nominal\"",
                ));
            }
        },
    })
}

/// `[law.observer]`: the earth-pressure estimate and the speed governor.
fn load_observer(v: &Validator<'_>, r: &RawConfig) -> Result<LoadObserverConfig, ConfigError> {
    let o = &r.law.observer;
    Ok(LoadObserverConfig {
        enabled: o.enabled,
        bandwidth_rad_per_s: v.range(
            "law.observer.bandwidth_rad_per_s",
            o.bandwidth_rad_per_s,
            1e-3,
            1e5,
        )?,
        delay_samples: v.int(
            "law.observer.delay_samples",
            o.delay_samples,
            0,
            MAX_OBSERVER_DELAY as i64,
        )? as u32,
        mass_kg: v.pos("law.observer.mass_kg", o.mass_kg)?,
        thrust_margin: v.range("law.observer.thrust_margin", o.thrust_margin, 0.5, 1.0)?,
        feed_law: o.feed_law,
        capture_s: v.range("law.observer.capture_s", o.capture_s, 0.0, 10.0)?,
        governor_tau_s: v.pos("law.observer.governor_tau_s", o.governor_tau_s)?,
    })
}

/// `[safety]`'s interlock: the thrust range, the safe action (hold, or a ramp to
/// a target in [f_min, P_max]), the stop rate, recovery and latching.
fn interlock(
    v: &Validator<'_>,
    r: &RawConfig,
    f_min: f64,
    p_max: f64,
) -> Result<InterlockConfig, ConfigError> {
    let s = &r.safety;
    let rate_n_per_s = v.pos("safety.ramp_rate_n_per_s", s.ramp_rate_n_per_s)?;
    let action = match s.action.as_str() {
        "hold" => SafeAction::Hold { rate_n_per_s },
        "ramp" => SafeAction::Ramp {
            target_n: v.range("safety.ramp_target_n", s.ramp_target_n, f_min, p_max)?,
            rate_n_per_s,
        },
        other => {
            return Err(v.err(
                "safety.action",
                format!("\"{other}\""),
                "must be \"hold\" or \"ramp\"",
            ));
        }
    };
    Ok(InterlockConfig {
        f_min_n: f_min,
        p_max_n: p_max,
        action,
        stop_rate_n_per_s: v.pos("safety.stop_rate_n_per_s", s.stop_rate_n_per_s)?,
        recovery_samples: v.int("safety.recovery_samples", s.recovery_samples, 1, 1_000_000)?
            as u32,
        latch_law_faults: s.latch_law_faults,
    })
}

/// `[safety]`'s measurement plausibility limits (x1 range with x1_min < x1_max,
/// speed, jump, the kinematic check).
fn validation_limits(v: &Validator<'_>, r: &RawConfig) -> Result<ValidationLimits, ConfigError> {
    let s = &r.safety;
    let x1_min = v.finite("safety.x1_min_m", s.x1_min_m)?;
    let x1_max = v.finite("safety.x1_max_m", s.x1_max_m)?;
    if x1_max <= x1_min {
        return Err(v.err(
            "safety.x1_max_m",
            x1_max,
            &format!(
                "must be > safety.x1_min_m = {}",
                v.written("safety.x1_min_m", x1_min)
            ),
        ));
    }
    Ok(ValidationLimits {
        x1_min_m: x1_min,
        x1_max_m: x1_max,
        x2_max_abs_mps: v.pos("safety.x2_max_abs_mps", s.x2_max_abs_mps)?,
        max_jump_m: v.pos("safety.max_jump_m", s.max_jump_m)?,
        consistency_limit_m: v.pos("safety.consistency_limit_m", s.consistency_limit_m)?,
        consistency_tau_s: v.pos("safety.consistency_tau_s", s.consistency_tau_s)?,
    })
}

/// `[sensors]`: where the speed comes from (measured, or derived from the stroke
/// by the estimator) and the estimator's settings.
fn sensors(
    v: &Validator<'_>,
    r: &RawConfig,
) -> Result<(VelocitySource, VelocityEstimatorConfig), ConfigError> {
    let sn = &r.sensors;
    let velocity = match sn.velocity.as_str() {
        "measured" => VelocitySource::Measured,
        "derived" => VelocitySource::Derived,
        other => {
            return Err(v.err(
                "sensors.velocity",
                format!("\"{other}\""),
                "must be \"measured\" or \"derived\"",
            ));
        }
    };
    let estimator = VelocityEstimatorConfig {
        bandwidth_rad_per_s: v.range(
            "sensors.estimator_bandwidth_rad_per_s",
            sn.estimator_bandwidth_rad_per_s,
            1.0,
            300.0,
        )?,
        frozen_distance_m: v.range(
            "sensors.frozen_distance_m",
            sn.frozen_distance_m,
            1e-6,
            1e-2,
        )?,
    };
    Ok((velocity, estimator))
}

#[cfg(test)]
mod tests {
    use super::*;
    use shield_plant::PlantParams;

    #[test]
    fn shipped_files_are_valid() {
        let d = Config::parse(DEFAULT_TOML, "default.toml").unwrap();
        assert_eq!(d.cycle.period_s, 1e-3);
        let p = Config::parse(PAPER_TOML, "paper.toml").unwrap();
        assert_eq!(p.controller.gains, BacksteppingGains::PAPER);
        assert_eq!(p.plant.params, PlantParams::PAPER);
        assert_eq!(p.controller.model, NominalModel::PAPER);
        assert_eq!(p.controller.reference.soft_start_tau_s, 0.0);
        for t in [DEFAULT_TOML, PAPER_TOML] {
            check_whole_file(&ConfigFile::parse(t, "x.toml").unwrap()).unwrap();
        }
    }

    fn with(key_line: &str, replacement: &str) -> String {
        assert!(DEFAULT_TOML.contains(key_line), "{key_line}");
        DEFAULT_TOML.replacen(key_line, replacement, 1)
    }

    fn line(start: &str) -> &'static str {
        DEFAULT_TOML.lines().find(|l| l.starts_with(start)).unwrap()
    }

    #[test]
    fn range_errors_name_key_value_and_range() {
        let e = Config::parse(&with(line("kb2 = "), "kb2 = 0.0"), "x.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "x.toml: law.backstepping.kb2 = 0.0: must be finite and > 0"
        );
        let e = Config::parse(&with(line("c3 = "), "c3 = nan"), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("law.backstepping.c3 = nan"), "{e}");
        let e = Config::parse(&with(line("kind = "), "kind = \"pid\""), "x.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "x.toml: law.kind = \"pid\": must be one of \"backstepping\", \"backstepping-unfiltered\", \"pi-ff\""
        );
    }

    /// The controller does not read `[hmi]`: an HMI error does not stop the
    /// cycle, but `check-config` refuses the file.
    #[test]
    fn hmi_errors_do_not_stop_the_controller_but_fail_check_config() {
        let text = with("history_s = 600.0", "history_s = 1.0");
        Config::parse(&text, "x.toml").unwrap();
        let e = check_whole_file(&ConfigFile::parse(&text, "x.toml").unwrap()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "x.toml: hmi.history_s = 1.0: must be in [10, 86400]"
        );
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

    /// `[sensors]`: optional (absent: measured), each key checked by name.
    #[test]
    fn the_sensors_table_is_optional_and_checked() {
        let with = |from: &str, to: &str| {
            assert!(DEFAULT_TOML.contains(from), "{from}");
            DEFAULT_TOML.replacen(from, to, 1)
        };
        let d = Config::parse(DEFAULT_TOML, "d.toml").unwrap();
        assert_eq!(d.controller.velocity, VelocitySource::Measured);
        assert_eq!(d.controller.estimator, VelocityEstimatorConfig::DEFAULT);
        let p = Config::parse(PAPER_TOML, "p.toml").unwrap();
        assert_eq!(p.controller.velocity, VelocitySource::Measured);
        let c = Config::parse(
            &with("velocity = \"measured\"", "velocity = \"derived\""),
            "x.toml",
        )
        .unwrap();
        assert_eq!(c.controller.velocity, VelocitySource::Derived);
        for (from, to, key) in [
            (
                "velocity = \"measured\"",
                "velocity = \"guessed\"",
                "sensors.velocity",
            ),
            (
                "estimator_bandwidth_rad_per_s = 30.0",
                "estimator_bandwidth_rad_per_s = 0.0",
                "sensors.estimator_bandwidth_rad_per_s = 0",
            ),
            (
                "frozen_distance_m = 2e-5",
                "frozen_distance_m = -1.0",
                "sensors.frozen_distance_m = -1",
            ),
        ] {
            let e = Config::parse(&with(from, to), "x.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains("x.toml") && e.contains(key), "{e}");
        }
    }
}
