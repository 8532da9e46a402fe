//! The emulator's pure core: plant stepping, sensor model and command gate, turned into
//! the next [`PlantMeasurement`]. No I/O, no clock, no allocation in [`Emulator::step`];
//! time enters as explicit `dt` and `t_valid_ns` arguments.

pub mod gate;

use shield_plant::{ExponentialStep, Integrator, PlantParams, PlantState};
use shield_protocol::{PlantMeasurement, SCHEMA_VERSION, ThrustCommand, measurement_status};

pub use gate::{CommandGate, GateCounts, Offer, Rejection, Verdict};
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
    /// Largest admissible thrust P_max [N].
    pub p_max_n: f64,
    /// Missing-command timeout [s].
    pub command_timeout_s: f64,
    /// Thrust applied without commands [N].
    pub safe_thrust_n: f64,
    /// Displacement noise sd [m].
    pub noise_x1_m: f64,
    /// Velocity noise sd [m/s].
    pub noise_x2_mps: f64,
    /// Displacement quantisation [m] (0 = none).
    pub quantization_x1_m: f64,
    /// Noise seed.
    pub noise_seed: u64,
    /// Paced by commands (LOCKSTEP status bit while not in the safe behaviour).
    pub lockstep: bool,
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

/// The emulated plant behind the link: true state, plant time, sensors, gate, sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Emulator {
    settings: EmulatorSettings,
    /// True plant state.
    state: PlantState,
    /// Plant time [ns] since start (M(t) depends on it).
    t_ns: u64,
    sensor: SensorModel,
    gate: CommandGate,
    /// `seq` of the last measurement produced (0 = none yet).
    seq: u64,
}

impl Emulator {
    /// A plant at its initial state; `now_ns` arms the missing-command timeout in
    /// free-running mode (lockstep arms it with the first command).
    #[must_use]
    pub fn new(settings: EmulatorSettings, now_ns: u64) -> Self {
        let armed = (!settings.lockstep).then_some(now_ns);
        Self {
            state: settings.initial,
            t_ns: 0,
            sensor: SensorModel::new(
                settings.noise_x1_m,
                settings.noise_x2_mps,
                settings.quantization_x1_m,
                settings.noise_seed,
            ),
            gate: CommandGate::new(
                settings.p_max_n,
                settings.command_timeout_s,
                settings.safe_thrust_n,
                armed,
            ),
            seq: 0,
            settings,
        }
    }

    /// Measurement of the current state (the initial one at start), valid at `t_valid_ns`.
    pub fn measure(&mut self, t_valid_ns: u64) -> PlantMeasurement {
        self.seq += 1;
        let (x1, x2) = self.sensor.measure(self.state.x1, self.state.x2);
        let mut status =
            measurement_status::SENSOR_OK | measurement_status::EMULATED | self.gate.status_bits();
        if self.settings.lockstep && !self.gate.is_safe() {
            status |= measurement_status::LOCKSTEP;
        }
        PlantMeasurement {
            seq: self.seq,
            t_valid_ns,
            cmd_seq_applied: self.gate.applied_seq(),
            x1_m: x1,
            x2_mps: x2,
            truth_z_m: self.state.z,
            f_u_applied_n: self.gate.f_u_n(),
            schema_version: SCHEMA_VERSION,
            status,
            truth_valid: 1,
            _pad: 0,
        }
    }

    /// Integrate `dt_ns` with the thrust in effect (zero-order hold) and measure the state
    /// reached, valid at `t_valid_ns`.
    pub fn step(&mut self, dt_ns: u64, t_valid_ns: u64) -> PlantMeasurement {
        let dt_s = dt_ns as f64 * 1e-9;
        self.advance(dt_s);
        self.t_ns = self.t_ns.saturating_add(dt_ns);
        self.measure(t_valid_ns)
    }

    /// Integrate exactly `dt_s` (lockstep: one `cycle.period_s`, the same step the plant
    /// crate takes for the same input) and measure.
    pub fn step_s(&mut self, dt_s: f64, t_valid_ns: u64) -> PlantMeasurement {
        self.advance(dt_s);
        self.t_ns = self.t_ns.saturating_add((dt_s * 1e9).round() as u64);
        self.measure(t_valid_ns)
    }

    /// Lockstep: integrate the thrust `held_f_u_n` that was in effect before the
    /// newest command over `gap_ns` (the deadlines the controller skipped), so
    /// plant time keeps pace with the controller's deadlines (zero-order hold
    /// between commands, exactly as the sampled law assumes).
    pub fn hold_for(&mut self, gap_ns: u64, held_f_u_n: f64) {
        if gap_ns == 0 {
            return;
        }
        let dt_s = gap_ns as f64 * 1e-9;
        let integ = ExponentialStep {
            substeps: substeps_for(dt_s, self.settings.max_substep_s),
        };
        integ.advance(
            &self.settings.params,
            self.t_s(),
            &mut self.state,
            held_f_u_n,
            dt_s,
        );
        self.t_ns = self.t_ns.saturating_add(gap_ns);
    }

    fn advance(&mut self, dt_s: f64) {
        if dt_s.is_nan() || dt_s <= 0.0 {
            return;
        }
        let integ = ExponentialStep {
            substeps: substeps_for(dt_s, self.settings.max_substep_s),
        };
        integ.advance(
            &self.settings.params,
            self.t_s(),
            &mut self.state,
            self.gate.f_u_n(),
            dt_s,
        );
    }

    /// Offer the current command-board value (see [`CommandGate::offer`]).
    pub fn offer(&mut self, cmd: &ThrustCommand, now_ns: u64) -> Offer {
        self.gate.offer(cmd, now_ns)
    }

    /// The command board was (re)opened holding `cmd` (see [`CommandGate::on_board_opened`]).
    pub fn on_board_opened(&mut self, cmd: &ThrustCommand) {
        self.gate.on_board_opened(cmd);
    }

    /// Check the missing-command timeout (see [`CommandGate::poll_timeout`]).
    pub fn poll_timeout(&mut self, now_ns: u64) -> Option<u64> {
        self.gate.poll_timeout(now_ns)
    }

    /// The command gate (read-only).
    #[must_use]
    pub fn gate(&self) -> &CommandGate {
        &self.gate
    }

    /// True plant state.
    #[must_use]
    pub fn state(&self) -> PlantState {
        self.state
    }

    /// Plant time [s] (lockstep: periods integrated; free running: real time integrated).
    #[must_use]
    pub fn t_s(&self) -> f64 {
        self.t_ns as f64 * 1e-9
    }

    /// Measurements produced so far.
    #[must_use]
    pub fn measurements(&self) -> u64 {
        self.seq
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shield_protocol::CommandMode;

    fn settings(lockstep: bool) -> EmulatorSettings {
        EmulatorSettings {
            params: PlantParams::PAPER,
            initial: PlantState::default(),
            max_substep_s: 2.5e-4,
            p_max_n: 1.28e7,
            command_timeout_s: 0.05,
            safe_thrust_n: 8.5e6,
            noise_x1_m: 0.0,
            noise_x2_mps: 0.0,
            quantization_x1_m: 0.0,
            noise_seed: 1,
            lockstep,
        }
    }

    fn cmd(seq: u64, f: f64) -> ThrustCommand {
        ThrustCommand {
            seq,
            t_valid_ns: seq,
            f_u_n: f,
            mode: CommandMode::Normal.as_u32(),
            ..ThrustCommand::default()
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
    fn initial_measurement_is_the_initial_state() {
        let mut e = Emulator::new(settings(true), 0);
        let m = e.measure(123);
        assert_eq!((m.seq, m.t_valid_ns, m.cmd_seq_applied), (1, 123, 0));
        assert_eq!((m.x1_m, m.x2_mps, m.truth_z_m), (0.0, 0.0, 0.0));
        assert_eq!(m.truth_valid, 1);
        let s = measurement_status::SENSOR_OK
            | measurement_status::EMULATED
            | measurement_status::LOCKSTEP;
        assert_eq!(m.status, s);
        let mut f = Emulator::new(settings(false), 0);
        assert_eq!(f.measure(0).status & measurement_status::LOCKSTEP, 0);
    }

    #[test]
    fn lockstep_steps_agree_with_the_plant_crate() {
        let p = PlantParams::PAPER;
        let mut e = Emulator::new(settings(true), 0);
        e.measure(0);
        let mut reference = PlantState::default();
        let integ = ExponentialStep { substeps: 4 };
        for k in 0..3000u64 {
            assert_eq!(e.offer(&cmd(k + 1, 1.28e7), k).verdict, Verdict::Accepted);
            let m = e.step_s(1e-3, k);
            integ.advance(&p, k as f64 * 1e-3, &mut reference, 1.28e7, 1e-3);
            assert_eq!((m.seq, m.cmd_seq_applied), (k + 2, k + 1));
            assert_eq!(m.f_u_applied_n, 1.28e7);
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
            assert!(
                rel(m.x1_m, reference.x1) < 1e-12,
                "k {k}: {} vs {}",
                m.x1_m,
                reference.x1
            );
            assert!(rel(m.x2_mps, reference.x2) < 1e-12);
            assert!(rel(m.truth_z_m, reference.z) < 1e-12);
        }
        let s = e.state();
        assert!(s.x2 > 1e-3 && s.x1 > 2e-3, "{s:?}");
    }

    #[test]
    fn safe_thrust_holds_the_shield_against_the_face() {
        // Net push (safe thrust - earth pressure) stays below stiction: the bristles take it
        // (presliding, z -> net / sigma0) and the shield creeps to a stop, it never slides.
        let p = PlantParams::PAPER;
        let mut e = Emulator::new(settings(false), 0);
        assert_eq!(e.poll_timeout(50_000_000), Some(50_000_000));
        let mut m = e.measure(0);
        for k in 0..60_000 {
            m = e.step(1_000_000, k);
        }
        assert_ne!(m.status & measurement_status::SAFE_BEHAVIOUR, 0);
        assert_eq!(m.f_u_applied_n, 8.5e6);
        let presliding = (8.5e6 - p.earth_pressure_n) / p.sigma0_n_per_m;
        assert!(m.x2_mps.abs() < 1e-6, "{m:?}");
        assert!(
            m.x1_m > 0.0 && m.x1_m < 1.2 * presliding,
            "{} vs {presliding}",
            m.x1_m
        );
        assert!((m.truth_z_m / presliding - 1.0).abs() < 0.01, "{m:?}");
    }

    #[test]
    fn rejected_command_keeps_the_thrust_and_flags_it() {
        let mut e = Emulator::new(settings(true), 0);
        e.offer(&cmd(1, 1e7), 0);
        e.step_s(1e-3, 0);
        assert!(matches!(
            e.offer(&cmd(2, f64::NAN), 0).verdict,
            Verdict::Rejected(_)
        ));
        let m = e.step_s(1e-3, 0);
        assert_eq!((m.cmd_seq_applied, m.f_u_applied_n), (1, 1e7));
        assert_ne!(m.status & measurement_status::COMMAND_REJECTED, 0);
    }

    #[test]
    fn output_is_finite_for_any_valid_thrust_sequence() {
        let mut e = Emulator::new(settings(false), 0);
        let mut r = XorShift64Star::new(11);
        for k in 1..20_000u64 {
            let f = r.next_unit_open0() * 1.28e7;
            e.offer(&cmd(k, f), k);
            // include late ticks (2-5 periods)
            let dt = 1_000_000 * (1 + r.next_u64() % 5 / 4 * 4);
            let m = e.step(dt, k);
            assert!(m.x1_m.is_finite() && m.x2_mps.is_finite() && m.truth_z_m.is_finite());
            assert!(m.x2_mps.abs() < 0.01, "{m:?}");
        }
    }
}
