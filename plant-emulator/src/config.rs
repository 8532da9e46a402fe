//! The emulator's view of a configuration file: the sections it reads,
//! validated (`[plant]`, `[emulator]`, `[rt]`, `ipc.prefix`,
//! `simulate.plant_max_substep_s` and the link keys it must share with the
//! controller). It reads no controller section: a bad `[law]` or `[hmi]`
//! stops the process that reads it, not the plant.

use std::path::Path;

use shield_config::{ConfigError, ConfigFile, EmulatorConfig, LinkKeys, RtConfig};
use shield_plant_config::PlantConfig;
use shield_protocol::LinkParams;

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
        Ok(Config {
            source: f.source.clone(),
            plant: PlantConfig::from_file(f)?,
            link: f.link()?,
            plant_max_substep_s: f.plant_max_substep_s()?,
            emulator: f.emulator()?,
            rt: f.rt()?,
            ipc_prefix: f.ipc_prefix()?,
        })
    }

    /// The link parameters the controller must publish.
    pub fn link_params(&self) -> LinkParams {
        LinkParams::ours(
            self.link.period_ns(),
            self.link.p_max_n,
            self.link.velocity_max_mps,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
