//! The emulator's view of a configuration file: the sections it reads,
//! validated (`[plant]`, `[emulator]`, `[rt]`, `ipc.prefix`,
//! `simulate.plant_max_substep_s` and the link keys it must share with the
//! controller). It reads no controller section: a bad `[law]` or `[hmi]`
//! stops the process that reads it, not the plant.
//!
//! A scenario file (`--scenario`) overlays the machine's part of a
//! [`Scenario`] on it: [`apply_scenario`].

use std::path::Path;

use shield_config::{ConfigError, ConfigFile, EmulatorConfig, LinkKeys, RtConfig, Validator};
use shield_plant_config::PlantConfig;
use shield_protocol::LinkParams;
use shield_scenario::Scenario;

/// Everything the emulator reads, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Where it came from (file name or "<embedded default>").
    pub source: String,
    /// The plant it integrates.
    pub plant: PlantConfig,
    /// Period, P_max and V_max: must equal the controller's (checked on connect).
    pub link: LinkKeys,
    /// Longest integration substep [s].
    pub plant_max_substep_s: f64,
    /// Sensors, timeout, safe thrust, pacing.
    pub emulator: EmulatorConfig,
    /// Real-time settings (the emulator runs below the controller's priority).
    pub rt: RtConfig,
    /// iceoryx2 prefix ("" = the default, overridable by SHIELD_IPC_PREFIX).
    pub ipc_prefix: String,
    /// iceoryx2 root directory ("" = iceoryx2's default, overridable by SHIELD_IPC_ROOT_DIR).
    pub ipc_root_dir: String,
    /// The scenario overlaid on the file, if any ([`apply_scenario`]).
    pub scenario: Option<ScenarioInEffect>,
    /// Set when the file was of an older schema and migrated in memory: the
    /// line the process logs at start.
    pub migration_warning: Option<String>,
}

/// A scenario overlaid on the emulator's configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioInEffect {
    /// The scenario file as named on the command line.
    pub file: String,
    /// The scenario as written.
    pub scenario: Scenario,
    /// The sections present that the emulator does not act on, each with
    /// the reason (logged at info at start-up).
    pub ignored: Vec<String>,
}

impl Config {
    /// Load and validate a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        Self::from_file(&ConfigFile::load(path)?)
    }

    /// The embedded default profile.
    pub fn embedded_default() -> Config {
        // The shipped file is validated by a unit test; failing here is a build defect.
        Self::from_file(&ConfigFile::embedded_default()).expect("embedded default.toml is valid")
    }

    /// Validate the sections the emulator reads.
    pub fn from_file(f: &ConfigFile) -> Result<Config, ConfigError> {
        let ipc_prefix = f.ipc_prefix()?;
        Ok(Config {
            source: f.source.clone(),
            plant: PlantConfig::from_file(f)?,
            link: f.link()?,
            plant_max_substep_s: f.plant_max_substep_s()?,
            emulator: f.emulator()?,
            rt: f.rt()?,
            ipc_root_dir: f
                .ipc_root_dir(|r| shield_protocol::check_config_root_dir(r, &ipc_prefix))?,
            ipc_prefix,
            scenario: None,
            migration_warning: f.migration_warning(),
        })
    }

    /// The link parameters the controller must publish.
    pub fn link_params(&self) -> LinkParams {
        LinkParams::ours(
            self.link.period_ns(),
            self.link.p_max_n,
            self.link.velocity_max_mps,
            self.link.machine_id.as_str(),
        )
    }
}

/// Overlay the plant's part of scenario `s` (read from `file`, named in
/// errors) on `cfg`:
///
/// * `[load]`: the earth pressure F(t) the plant is integrated against
///   (replaces the constant `plant.earth_pressure_n`), on plant time: t = 0
///   is the emulator's first published sample (see `Emulator::t_s`);
/// * `[mass]`: `plant.mass_*` (the amplitude must stay below the base);
/// * `[sensors]`: noise, quantisation and seed (replace the `[emulator]`
///   keys). `delay_samples` > 0 is refused: the plant end stamps every
///   measurement with the instant its state was true and the command in
///   effect (docs/ADAPTER.md §6), so a delayed state could only be published
///   as if it were current.
///
/// `[start]`, `[reference]`, `[model]`, `[timing]` and `duration_s` are the
/// controller's: they are listed in [`ScenarioInEffect::ignored`] with the
/// reason, never an error, so one scenario file serves `rt-controller
/// simulate` / `check-config` and the emulator alike.
pub fn apply_scenario(cfg: &Config, s: &Scenario, file: &str) -> Result<Config, ConfigError> {
    let v = Validator::new(file);
    if let Some(d) = s.sensors.and_then(|ss| ss.delay_samples)
        && d > 0
    {
        return Err(v.err(
            "sensors.delay_samples",
            d,
            "the emulator cannot delay its measurements honestly: the plant end stamps each \
             one with the instant its state was true and the command then in effect \
             (docs/ADAPTER.md §6), so a delayed state would be published as the current one; \
             set 0 here and study the measurement delay with `shield-workbench simulate \
             --scenario` (the loopback link)",
        ));
    }
    let mut out = cfg.clone();
    out.source = format!("{} + {file}", cfg.source);
    s.apply_to_plant(&mut out.plant, file)?;
    s.apply_to_sensors(&mut out.emulator);

    let controller = "belongs to `shield-workbench simulate` / `check-config --scenario`";
    let mut ignored = Vec::new();
    if let Some(d) = s.duration_s {
        ignored.push(format!(
            "duration_s = {d}: the length of a simulated run ({controller}); the emulator runs \
             until stopped or for --duration"
        ));
    }
    if let Some(f) = s.start.and_then(|st| st.f_u0_n) {
        ignored.push(format!(
            "[start] f_u0_n = {f} N: the controller's start thrust (its actuator.f_u0_n; \
             {controller}). The plant end applies its safe thrust emulator.safe_thrust_n = {} N \
             until the first accepted command, by contract (docs/ADAPTER.md §4); in lockstep the \
             plant is frozen until that command, so the start thrust is the controller's first \
             command",
            cfg.emulator.safe_thrust_n
        ));
    }
    if s.reference.is_some() {
        ignored.push(format!(
            "[reference]: the setpoint and its changes are the controller's and the operator's \
             ({controller}; live, the HMI sends them)"
        ));
    }
    if s.model.is_some() {
        ignored.push(format!(
            "[model]: the controller's nominal model ({controller}); the plant is [plant] of \
             the configuration"
        ));
    }
    if s.sensors
        .is_some_and(|x| x.velocity == shield_scenario::VelocitySource::Derived)
    {
        ignored.push(format!(
            "[sensors] velocity = \"derived\": whether the controller reads x2 is its own \
             [sensors] velocity ({controller}); the emulator keeps publishing x2, as a plant \
             end with a velocity sensor does"
        ));
    }
    if s.timing.is_some() {
        ignored.push(format!(
            "[timing]: link timing is injected on the loopback link only ({controller}); live, \
             the link's timing is the real one"
        ));
    }
    out.scenario = Some(ScenarioInEffect {
        file: file.to_owned(),
        scenario: s.clone(),
        ignored,
    });
    Ok(out)
}

impl Config {
    /// The load in effect, for the start-up line: the scenario file, F at
    /// t = 0, its steps, ramps and random walk and the time base, or the
    /// configured constant.
    #[must_use]
    pub fn load_description(&self) -> String {
        let l = &self.plant.load;
        let Some(sc) = &self.scenario else {
            return format!(
                "load: constant F = {} N (plant.earth_pressure_n)",
                l.at(0.0)
            );
        };
        let walk = sc.scenario.load.as_ref().map_or(String::new(), |ls| {
            if ls.random_walk_n_per_sqrt_s > 0.0 {
                format!(
                    ", random walk {} N/sqrt(s) (seed {})",
                    ls.random_walk_n_per_sqrt_s, ls.seed
                )
            } else {
                ", no random walk".to_owned()
            }
        });
        let origin = if sc.scenario.load.is_some() {
            format!("[load] of {}", sc.file)
        } else {
            format!("plant.earth_pressure_n, {} has no [load]", sc.file)
        };
        format!(
            "scenario {}: F(0) = {} N ({origin}), {} step(s), {} ramp(s){walk}; F(t) on plant \
             time: t = 0 at the first published sample, in lockstep the controller's deadline \
             clock from its first command",
            sc.file,
            l.at(0.0),
            l.steps().len(),
            l.ramps().len(),
        )
    }

    /// Where the sensor values in effect come from, for the start-up line.
    #[must_use]
    pub fn sensor_source(&self) -> String {
        match &self.scenario {
            Some(sc) if sc.scenario.sensors.is_some() => {
                format!("[emulator] + [sensors] of {}", sc.file)
            }
            _ => "[emulator]".to_owned(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn applied(text: &str) -> Result<Config, ConfigError> {
        let s = Scenario::parse(text, "s.toml")?;
        apply_scenario(&Config::embedded_default(), &s, "s.toml")
    }

    #[test]
    fn an_empty_scenario_is_the_configuration() {
        let base = Config::embedded_default();
        let c = applied("").expect("valid");
        assert_eq!(c.plant, base.plant);
        assert_eq!(c.emulator, base.emulator);
        assert_eq!((&c.link, &c.rt), (&base.link, &base.rt));
        let sc = c.scenario.as_ref().expect("in effect");
        assert!(sc.ignored.is_empty());
        assert_eq!(c.source, format!("{} + s.toml", base.source));
    }

    #[test]
    fn each_plant_section_lands() {
        let base = Config::embedded_default();
        let c = applied(
            r#"
[load]
earth_pressure_n = 9.0e6
steps = [ { t_s = 5.0, delta_n = 1.5e6 } ]
ramps = [ { t_s = 10.0, duration_s = 4.0, delta_n = -2.0e6 } ]
random_walk_n_per_sqrt_s = 1.0e4
seed = 7
[mass]
base_kg = 3.0e5
amplitude_kg = 1.0e4
omega_rad_per_s = 0.5
[sensors]
noise_x1_m = 3e-7
quantization_x1_m = 1e-6
seed = 42
delay_samples = 0
"#,
        )
        .expect("valid");
        let l = &c.plant.load;
        assert_eq!(l.at(0.0), 9.0e6);
        assert_eq!((l.steps().len(), l.ramps().len()), (1, 1));
        assert!(!l.is_constant());
        assert_eq!(c.plant.params.earth_pressure_n, 9.0e6);
        let p = &c.plant.params;
        assert_eq!(
            (p.mass_base_kg, p.mass_amplitude_kg, p.mass_omega_rad_per_s),
            (3.0e5, 1.0e4, 0.5)
        );
        assert_eq!(
            p.fc_n, base.plant.params.fc_n,
            "friction stays the configuration's"
        );
        let e = &c.emulator;
        assert_eq!(
            (e.noise_x1_m, e.quantization_x1_m, e.noise_seed),
            (3e-7, 1e-6, 42)
        );
        assert_eq!(e.noise_x2_mps, base.emulator.noise_x2_mps);
        assert_eq!(
            (e.safe_thrust_n, e.command_timeout_s, e.mode),
            (
                base.emulator.safe_thrust_n,
                base.emulator.command_timeout_s,
                base.emulator.mode
            )
        );
        // The engine gets the profile.
        assert_eq!(crate::runtime::settings_from(&c).load, c.plant.load);
        let d = c.load_description();
        assert!(
            d.contains("s.toml") && d.contains("F(0) = 9000000 N"),
            "{d}"
        );
        assert!(
            d.contains("1 step(s), 1 ramp(s), random walk 10000 N/sqrt(s) (seed 7)"),
            "{d}"
        );
        assert_eq!(c.sensor_source(), "[emulator] + [sensors] of s.toml");
        assert!(c.scenario.expect("in effect").ignored.is_empty());
    }

    #[test]
    fn without_a_load_section_the_load_stays_constant() {
        let base = Config::embedded_default();
        let c = applied("[mass]\nbase_kg = 3.0e5\n").expect("valid");
        assert!(c.plant.load.is_constant());
        assert_eq!(c.plant.load.at(100.0), base.plant.params.earth_pressure_n);
        assert_eq!(c.sensor_source(), "[emulator]");
        assert!(
            base.load_description()
                .starts_with("load: constant F = 7770000 N")
        );
    }

    #[test]
    fn the_controller_sections_are_ignored_with_a_reason() {
        let base = Config::embedded_default();
        let c = applied(
            r#"
duration_s = 60.0
[start]
f_u0_n = 7.77e6
[reference]
velocity_changes = [ { t_s = 30.0, velocity_mps = 0.0015 } ]
[model]
scale = { fc = 1.2 }
[timing]
command_delay_samples = 2
events = [ { t_s = 2.0, duration_s = 0.01, kind = "stall" } ]
"#,
        )
        .expect("the controller's sections are not an error");
        assert_eq!(c.plant, base.plant);
        assert_eq!(c.emulator, base.emulator);
        let ignored = c.scenario.expect("in effect").ignored;
        assert_eq!(ignored.len(), 5, "{ignored:#?}");
        for (i, key) in [
            "duration_s",
            "[start] f_u0_n",
            "[reference]",
            "[model]",
            "[timing]",
        ]
        .iter()
        .enumerate()
        {
            assert!(ignored[i].starts_with(key), "{key}: {}", ignored[i]);
            assert!(
                ignored[i].contains("shield-workbench simulate"),
                "{}",
                ignored[i]
            );
        }
        assert!(ignored[1].contains("safe thrust"), "{}", ignored[1]);
    }

    #[test]
    fn a_stroke_only_scenario_is_the_controllers_and_the_emulator_says_so() {
        let c = applied("[sensors]\nvelocity = \"derived\"\nnoise_x1_m = 3.0e-7\n").unwrap();
        assert_eq!(c.emulator.noise_x1_m, 3.0e-7);
        let ignored = c.scenario.expect("in effect").ignored;
        assert_eq!(ignored.len(), 1, "{ignored:#?}");
        assert!(
            ignored[0].starts_with("[sensors] velocity")
                && ignored[0].contains("keeps publishing x2"),
            "{}",
            ignored[0]
        );
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        for (text, key) in [
            ("[mass]\namplitude_kg = 1.0e9\n", "mass.amplitude_kg"),
            ("[mass]\nbase_kg = 1.0e4\n", "mass.amplitude_kg"),
            ("[sensors]\ndelay_samples = 1\n", "sensors.delay_samples"),
            ("[load]\nearth_pressure_n = -1.0\n", "load.earth_pressure_n"),
        ] {
            let e = applied(text).expect_err(text).to_string();
            assert!(e.starts_with("s.toml") && e.contains(key), "{text:?}: {e}");
        }
    }

    #[test]
    fn shipped_files_are_valid() {
        for t in [shield_config::DEFAULT_TOML, shield_config::PAPER_TOML] {
            Config::from_file(&ConfigFile::parse(t, "x.toml").unwrap()).unwrap();
        }
        assert_eq!(Config::embedded_default().link.period_ns(), 1_000_000);
    }

    /// The emulator does not read the controller's sections.
    #[test]
    fn a_bad_law_section_does_not_stop_the_plant() {
        let line = shield_config::DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("kb2 = "))
            .unwrap();
        let text = shield_config::DEFAULT_TOML.replacen(line, "kb2 = -1.0", 1);
        Config::from_file(&ConfigFile::parse(&text, "x.toml").unwrap()).unwrap();
    }
}
