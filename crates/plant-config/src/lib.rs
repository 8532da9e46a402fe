//! The `[plant]` section as the plant crate's types: the one place a
//! validated [`PlantSection`] becomes [`PlantParams`], the initial
//! [`PlantState`] and the [`LoadProfile`]. Used where the emulated plant
//! runs: the emulator, the controller's loopback (simulate, preflight) and
//! the system tests. A separate crate so that `shield-config` links no pure
//! core and the HMI links neither the plant nor the law.

use shield_config::{ConfigError, ConfigFile, PlantSection};
use shield_plant::{LoadProfile, PlantParams, PlantState};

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

impl PlantConfig {
    /// The plant of a validated section.
    pub fn from_section(s: &PlantSection) -> PlantConfig {
        let params = PlantParams {
            fc_n: s.fc_n,
            fs_n: s.fs_n,
            sigma0_n_per_m: s.sigma0_n_per_m,
            sigma1_n_s_per_m: s.sigma1_n_s_per_m,
            sigma2_n_s_per_m: s.sigma2_n_s_per_m,
            vs_mps: s.vs_mps,
            earth_pressure_n: s.earth_pressure_n,
            mass_base_kg: s.mass_base_kg,
            mass_amplitude_kg: s.mass_amplitude_kg,
            mass_omega_rad_per_s: s.mass_omega_rad_per_s,
        };
        PlantConfig {
            params,
            initial: PlantState {
                x1: s.x1_0_m,
                x2: s.x2_0_mps,
                z: s.z0_m,
            },
            load: LoadProfile::constant(params.earth_pressure_n),
        }
    }

    /// Validate `[plant]` of `file` and build the plant.
    pub fn from_file(file: &ConfigFile) -> Result<PlantConfig, ConfigError> {
        Ok(Self::from_section(&file.plant()?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_file_is_the_paper_plant() {
        let f = ConfigFile::parse(shield_config::PAPER_TOML, "paper.toml").expect("valid");
        let p = PlantConfig::from_file(&f).expect("valid");
        assert_eq!(p.params, PlantParams::PAPER);
        assert!(p.load.is_constant());
        assert_eq!(p.load.at(100.0), p.params.earth_pressure_n);
    }
}
