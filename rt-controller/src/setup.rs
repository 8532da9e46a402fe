//! The one place a validated [`Config`] becomes the controller program's
//! and the loopback plant's settings, so `run`, `simulate`, the preflight
//! and the tests build the program the same way.

use crate::config::Config;
use shield_config::{duration_ns, period_ns};
use shield_control::VelocitySource;
use shield_program::{LinkLimits, LoopbackConfig, PlantStart, ProgramConfig, SensorConfig};

/// The program of `cfg` at period `period_s` (the config's own period for
/// the service; `simulate` may override it).
pub fn program_config(cfg: &Config, period_s: f64) -> ProgramConfig {
    let p_ns = period_ns(period_s);
    let w = &cfg.watchdog;
    ProgramConfig {
        controller: cfg.controller,
        limits: LinkLimits {
            stale_periods: u64::from(w.stale_periods),
            stale_ns: u64::from(w.stale_periods) * p_ns,
            lost_ns: duration_ns(w.plant_lost_s),
            future_tolerance_ns: p_ns,
            gap_storm_gaps: w.gap_storm_gaps,
            gap_storm_window: w.gap_storm_window_periods,
        },
        period_ns: p_ns,
        velocity_max_mps: cfg.velocity_max_mps,
        overrun_budget: w.overrun_budget,
        overrun_window: w.overrun_window_periods,
    }
}

/// Start of the simulated schedule [ns]. Not zero: a monotonic clock never
/// reads zero, and neither does the loopback's.
pub const SIM_T0_NS: u64 = 1_000_000_000;

/// The loopback plant of `cfg` at `period_s` with `delay_samples` of
/// command transport delay.
pub fn loopback_config(cfg: &Config, period_s: f64, delay_samples: u32) -> LoopbackConfig {
    LoopbackConfig {
        params: cfg.plant.params,
        load: cfg.plant.load,
        initial: cfg.plant.initial,
        // The machine is handed over running at the start thrust.
        start: PlantStart::HandedOver {
            f_u_n: cfg.controller.f_u0_n,
        },
        p_max_n: cfg.controller.interlock.p_max_n,
        t0_ns: SIM_T0_NS,
        period_ns: period_ns(period_s),
        max_substep_s: cfg.simulate.plant_max_substep_s,
        command_delay_samples: delay_samples,
        measurement_delay_samples: 0,
        // A scenario's `[timing.jitter]` (`RunEvents::jitter`); none here.
        jitter: None,
        command_timeout_ns: duration_ns(cfg.emulator.command_timeout_s),
        safe_thrust_n: cfg.emulator.safe_thrust_n,
        // The sensors of `[emulator]`: simulate, the preflight and the stack
        // see the same noise and quantisation.
        sensors: SensorConfig {
            noise_x1_m: cfg.emulator.noise_x1_m,
            noise_x2_mps: cfg.emulator.noise_x2_mps,
            quantization_x1_m: cfg.emulator.quantization_x1_m,
            seed: cfg.emulator.noise_seed,
            // The controller's configuration decides: a stroke-only machine
            // sends no velocity.
            stroke_only: cfg.controller.velocity == VelocitySource::Derived,
        },
    }
}
