//! The emulator's pure core: the shield plant behind an actuator and sensors. No I/O, no
//! clock, no allocation; time enters as explicit `dt`. It is the emulator's
//! [`PlantIo`]: the plant end itself (command gate, timeout, stamping, ports, pacing) is
//! `shield-plant-link`'s, exactly as for a hardware adapter.

use core::convert::Infallible;

use shield_plant::{ExponentialStep, Integrator, PlantParams, PlantState};
use shield_plant_link::{PlantIo, Sample};

pub use shield_plant::{Gaussian, SensorModel, XorShift64Star, quantize};

/// Everything the core needs, taken from the validated config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmulatorSettings {
    /// Plant parameters.
    pub params: PlantParams,
    /// Initial plant state.
    pub initial: PlantState,
    /// Longest integration substep [s]; a step of `dt` uses ceil(dt / this) substeps.
    pub max_substep_s: f64,
    /// Displacement noise sd [m].
    pub noise_x1_m: f64,
    /// Velocity noise sd [m/s].
    pub noise_x2_mps: f64,
    /// Displacement quantisation [m] (0 = none).
    pub quantization_x1_m: f64,
    /// Noise seed.
    pub noise_seed: u64,
}

/// Number of equal substeps for a step of `dt_s` with substeps no longer than `max_substep_s`.
#[must_use]
pub fn substeps_for(dt_s: f64, max_substep_s: f64) -> u32 {
    if max_substep_s.is_nan() || dt_s.is_nan() || max_substep_s <= 0.0 || dt_s <= 0.0 {
        return 1;
    }
    let n = (dt_s / max_substep_s).ceil();
    if n >= f64::from(u32::MAX) {
        u32::MAX
    } else {
        (n as u32).max(1)
    }
}

/// The emulated plant: true state, plant time, the thrust its actuator applies, sensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Emulator {
    settings: EmulatorSettings,
    /// True plant state.
    state: PlantState,
    /// Plant time [ns] since start (M(t) depends on it).
    t_ns: u64,
    /// Thrust the actuator applies [N] (zero-order hold between writes).
    f_u_n: f64,
    sensor: SensorModel,
}

impl Emulator {
    /// A plant at its initial state with the actuator applying `f_u_n`.
    #[must_use]
    pub fn new(settings: EmulatorSettings, f_u_n: f64) -> Self {
        Self {
            state: settings.initial,
            t_ns: 0,
            f_u_n,
            sensor: SensorModel::new(
                settings.noise_x1_m,
                settings.noise_x2_mps,
                settings.quantization_x1_m,
                settings.noise_seed,
            ),
            settings,
        }
    }

    /// The actuator applies `f_u_n` from now on.
    pub fn set_thrust(&mut self, f_u_n: f64) {
        self.f_u_n = f_u_n;
    }

    /// Integrate `dt_ns` with the thrust in effect (zero-order hold): `ExponentialStep`
    /// with ceil(dt / max_substep) substeps.
    pub fn advance_ns(&mut self, dt_ns: u64) {
        if dt_ns == 0 {
            return;
        }
        let dt_s = dt_ns as f64 * 1e-9;
        let integ = ExponentialStep {
            substeps: substeps_for(dt_s, self.settings.max_substep_s),
        };
        integ.advance(
            &self.settings.params,
            self.t_s(),
            &mut self.state,
            self.f_u_n,
            dt_s,
        );
        self.t_ns = self.t_ns.saturating_add(dt_ns);
    }

    /// What the sensors read now (noise and quantisation applied); the truth of z rides
    /// along, the thrust is the one applied.
    pub fn sample(&mut self) -> Sample {
        let (x1, x2) = self.sensor.measure(self.state.x1, self.state.x2);
        Sample {
            truth_z_m: Some(self.state.z),
            ..Sample::new(x1, x2, self.f_u_n)
        }
    }

    /// True plant state.
    #[must_use]
    pub fn state(&self) -> PlantState {
        self.state
    }

    /// Thrust applied [N].
    #[must_use]
    pub fn thrust_n(&self) -> f64 {
        self.f_u_n
    }

    /// Plant time [s] (lockstep: periods integrated; free running: real time integrated).
    #[must_use]
    pub fn t_s(&self) -> f64 {
        self.t_ns as f64 * 1e-9
    }
}

impl PlantIo for Emulator {
    type Error = Infallible;

    fn write_thrust(&mut self, f_u_n: f64) -> Result<(), Infallible> {
        self.set_thrust(f_u_n);
        Ok(())
    }

    fn advance(&mut self, dt_ns: u64) -> Result<(), Infallible> {
        self.advance_ns(dt_ns);
        Ok(())
    }

    fn read_sensors(&mut self) -> Result<Sample, Infallible> {
        Ok(self.sample())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> EmulatorSettings {
        EmulatorSettings {
            params: PlantParams::PAPER,
            initial: PlantState::default(),
            max_substep_s: 2.5e-4,
            noise_x1_m: 0.0,
            noise_x2_mps: 0.0,
            quantization_x1_m: 0.0,
            noise_seed: 1,
        }
    }

    #[test]
    fn substeps_follow_the_max_substep() {
        assert_eq!(substeps_for(1e-3, 2.5e-4), 4);
        assert_eq!(substeps_for(1e-3, 3e-4), 4);
        assert_eq!(substeps_for(1e-3, 1e-3), 1);
        assert_eq!(substeps_for(2e-3, 2.5e-4), 8);
        assert_eq!(substeps_for(0.0, 2.5e-4), 1);
    }

    #[test]
    fn the_initial_sample_is_the_initial_state() {
        let mut e = Emulator::new(settings(), 8.5e6);
        let s = e.sample();
        assert_eq!((s.x1_m, s.x2_mps, s.truth_z_m), (0.0, 0.0, Some(0.0)));
        assert_eq!(
            (s.f_u_applied_n, s.sensor_ok, s.t_valid_ns),
            (8.5e6, true, None)
        );
    }

    #[test]
    fn steps_agree_with_the_plant_crate() {
        let p = PlantParams::PAPER;
        let mut e = Emulator::new(settings(), 1.28e7);
        let mut reference = PlantState::default();
        let integ = ExponentialStep { substeps: 4 };
        for k in 0..3000u64 {
            e.advance_ns(1_000_000);
            integ.advance(&p, k as f64 * 1e-3, &mut reference, 1.28e7, 1e-3);
            let s = e.sample();
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
            assert!(
                rel(s.x1_m, reference.x1) < 1e-12,
                "k {k}: {} vs {}",
                s.x1_m,
                reference.x1
            );
            assert!(rel(s.x2_mps, reference.x2) < 1e-12);
            assert!(rel(s.truth_z_m.unwrap(), reference.z) < 1e-12);
        }
        let s = e.state();
        assert!(s.x2 > 1e-3 && s.x1 > 2e-3, "{s:?}");
        assert!((e.t_s() - 3.0).abs() < 1e-9);
    }

    #[test]
    fn safe_thrust_holds_the_shield_against_the_face() {
        // Net push (safe thrust - earth pressure) stays below stiction: the bristles take it
        // (presliding, z -> net / sigma0) and the shield creeps to a stop, it never slides.
        let p = PlantParams::PAPER;
        let mut e = Emulator::new(settings(), 8.5e6);
        for _ in 0..60_000 {
            e.advance_ns(1_000_000);
        }
        let s = e.sample();
        let presliding = (8.5e6 - p.earth_pressure_n) / p.sigma0_n_per_m;
        assert!(s.x2_mps.abs() < 1e-6, "{s:?}");
        assert!(
            s.x1_m > 0.0 && s.x1_m < 1.2 * presliding,
            "{} vs {presliding}",
            s.x1_m
        );
        assert!(
            (s.truth_z_m.unwrap() / presliding - 1.0).abs() < 0.01,
            "{s:?}"
        );
    }

    #[test]
    fn output_is_finite_for_any_valid_thrust_sequence() {
        let mut e = Emulator::new(settings(), 8.5e6);
        let mut r = XorShift64Star::new(11);
        for _ in 1..20_000u64 {
            e.set_thrust(r.next_unit_open0() * 1.28e7);
            // include late ticks (1 or 5 periods)
            let dt = 1_000_000 * (1 + r.next_u64() % 5 / 4 * 4);
            e.advance_ns(dt);
            let s = e.sample();
            assert!(s.x1_m.is_finite() && s.x2_mps.is_finite());
            assert!(s.truth_z_m.is_some_and(f64::is_finite));
            assert!(s.x2_mps.abs() < 0.01, "{s:?}");
        }
    }
}
