//! The emulator's pure core: the shield plant behind an actuator and sensors. No I/O, no
//! clock, no allocation; time enters as explicit `dt`. It is the emulator's
//! [`PlantIo`]: the plant end itself (command gate, timeout, stamping, ports, pacing) is
//! `shield-plant-link`'s, exactly as for a hardware adapter.
//!
//! Time base: the plant's own time t starts at 0 with the state of the emulator's first
//! published sample (measurement seq 1) and advances only by what the driver integrates
//! ([`Emulator::advance_ns`]). The earth pressure F(t) of a scenario and the mass M(t) are
//! evaluated on it. Free running, t is the real time the periodic schedule has passed
//! since that sample. In lockstep the plant is frozen (t = 0, F(0)) until the controller's
//! first command and then follows the controller's deadline clock: the measurement that
//! answers a command valid at deadline D has t = D + one period - D_1, D_1 the deadline of
//! the first command, i.e. simulate's tick time of the same run. Controller pauses longer
//! than `MAX_LOCKSTEP_GAP_PERIODS` are not integrated (plant time then lags that clock),
//! the safe behaviour integrates real time at the period, and a restarted emulator starts
//! again at t = 0.

use core::convert::Infallible;

use shield_plant::{ExponentialStep, Integrator, LoadProfile, PlantParams, PlantState};
use shield_plant_link::{PlantIo, Sample};

pub use shield_plant::{Gaussian, SensorModel, XorShift64Star, quantize};

/// Everything the core needs, taken from the validated config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmulatorSettings {
    /// Plant parameters (`earth_pressure_n` is not used: the load is `load`).
    pub params: PlantParams,
    /// The earth pressure F(t) [N] on plant time (constant unless a scenario says more).
    pub load: LoadProfile,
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
    /// Plant time [ns] since the first published sample (F(t) and M(t) depend on it).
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

    /// Integrate `dt_ns` with the thrust in effect (zero-order hold) against F(t):
    /// `ExponentialStep::advance_loaded` with ceil(dt / max_substep) substeps, the load
    /// taken at the middle of each substep of plant time.
    pub fn advance_ns(&mut self, dt_ns: u64) {
        if dt_ns == 0 {
            return;
        }
        let dt_s = dt_ns as f64 * 1e-9;
        let integ = ExponentialStep {
            substeps: substeps_for(dt_s, self.settings.max_substep_s),
        };
        integ.advance_loaded(
            &self.settings.params,
            &self.settings.load,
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

    /// The earth pressure acting now, F(t) [N].
    #[must_use]
    pub fn load_n(&self) -> f64 {
        self.settings.load.at(self.t_s())
    }

    /// Plant time [s] since the first published sample (see the module doc: lockstep, the
    /// controller's deadline clock from its first command; free running, real time).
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
            load: LoadProfile::constant(PlantParams::PAPER.earth_pressure_n),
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

    /// A `[load]` step changes the integrated plant at the step time and not before: with
    /// the same constant thrust the trajectory is bit for bit the constant-load one up to
    /// t_s; from the first period after it the shield, sliding at its steady speed before,
    /// decelerates (the net force changes sign) and ends far slower than on constant ground.
    #[test]
    fn a_load_step_changes_the_plant_at_its_time() {
        use shield_plant::LoadStep;
        let f0 = PlantParams::PAPER.earth_pressure_n;
        let delta = 6.0e6;
        let stepped = LoadProfile::new(
            f0,
            &[LoadStep {
                t_s: 2.0,
                delta_n: delta,
            }],
            &[],
            0.0,
            1,
        )
        .unwrap();
        let thrust = 1.28e7;
        assert!(
            thrust > f0 && thrust < f0 + delta,
            "the net force changes sign"
        );
        let mut flat = Emulator::new(settings(), thrust);
        let mut step = Emulator::new(
            EmulatorSettings {
                load: stepped,
                ..settings()
            },
            thrust,
        );
        let k_step = 2000u64; // t_s at one period of 1 ms per advance
        let mut v_at_step = 0.0;
        for k in 1..=4000u64 {
            flat.advance_ns(1_000_000);
            step.advance_ns(1_000_000);
            let (a, b) = (flat.state(), step.state());
            if k <= k_step {
                assert_eq!(a, b, "k {k}: identical before the step");
                let f = if k < k_step { f0 } else { f0 + delta };
                assert_eq!(step.load_n(), f, "k {k}: F(t) on plant time");
                v_at_step = b.x2;
            } else {
                assert!(b.x2 < a.x2, "k {k}: slower than on constant ground");
                if k == k_step + 1 {
                    assert!(b.x2 < v_at_step, "decelerating after the step");
                }
            }
        }
        assert!(v_at_step > 1e-4, "it slid before the step: {v_at_step}");
        assert!(
            step.state().x2 < 0.1 * flat.state().x2,
            "the harder ground stops it: {:?} vs {:?}",
            step.state(),
            flat.state()
        );
        assert!((step.t_s() - 4.0).abs() < 1e-9);
    }

    /// F(t) is evaluated on plant time, however the driver splits it: one 5 ms advance and
    /// five 1 ms advances meet the same ramp (up to the substep split).
    #[test]
    fn the_load_follows_plant_time_not_calls() {
        use shield_plant::LoadRamp;
        let ramp = LoadProfile::new(
            PlantParams::PAPER.earth_pressure_n,
            &[],
            &[LoadRamp {
                t_s: 0.0,
                duration_s: 1.0,
                delta_n: -2.0e6,
            }],
            0.0,
            1,
        )
        .unwrap();
        let s = EmulatorSettings {
            load: ramp,
            ..settings()
        };
        let mut a = Emulator::new(s, 9.0e6);
        let mut b = Emulator::new(s, 9.0e6);
        for _ in 0..100 {
            a.advance_ns(5_000_000);
            for _ in 0..5 {
                b.advance_ns(1_000_000);
            }
        }
        assert!((a.t_s() - 0.5).abs() < 1e-12 && (b.t_s() - 0.5).abs() < 1e-12);
        assert_eq!(a.load_n(), b.load_n());
        let (sa, sb) = (a.state(), b.state());
        assert!(sb.x2 > 1e-5, "it moves: {sb:?}");
        assert!((sa.x2 - sb.x2).abs() < 1e-9 * sb.x2, "{sa:?} vs {sb:?}");
    }
}
