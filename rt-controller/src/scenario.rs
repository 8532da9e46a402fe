//! A scenario overlaid on the controller process's configuration: the one
//! place a [`Scenario`] changes what `simulate`, `check-config`, the
//! preflight and campaigns run. The ground, the mass, the sensors and the
//! link's timing change the loopback plant (the truth, unknown to the law);
//! the start thrust, the setpoint, the command delay and the model scale
//! change the controller's side, exactly as the same keys of the
//! configuration file would.

use shield_config::{ConfigError, Validator};
use shield_program::{Injected, Injection, TimingJitter};
use shield_scenario::{Scenario, TimingKind, VelocitySource};

use crate::config::Config;
use crate::sim::{RunEvents, SimResult, SimSpec, simulate_with};

/// A scenario applied to a configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Applied {
    /// The configuration with the scenario's values in place.
    pub cfg: Config,
    /// The scenario as written.
    pub scenario: Scenario,
    /// Samples between the plant's state and the controller seeing it.
    pub measurement_delay_samples: u32,
}

/// Overlay `s` (read from `file`, named in errors) on `base`.
pub fn apply(base: &Config, s: &Scenario, file: &str) -> Result<Applied, ConfigError> {
    let v = Validator::new(file);
    let mut cfg = base.clone();
    cfg.source = format!("{} + {file}", base.source);
    let p_max = cfg.controller.interlock.p_max_n;
    let f_min = cfg.controller.interlock.f_min_n;
    if let Some(d) = s.duration_s {
        cfg.simulate.duration_s = d;
    }
    // The machine's sections, as the emulator applies them.
    s.apply_to_plant(&mut cfg.plant, file)?;
    if let Some(f) = s.start.and_then(|st| st.f_u0_n) {
        cfg.controller.f_u0_n = v.range("start.f_u0_n", f, f_min, p_max)?;
    }
    if let Some(r) = &s.reference {
        let v_max = cfg.velocity_max_mps;
        if let Some(x) = r.velocity_mps {
            cfg.controller.reference.velocity_mps =
                v.range("reference.velocity_mps", x, 0.0, v_max)?;
        }
        for (i, c) in r.velocity_changes.iter().enumerate() {
            v.range(
                &format!("reference.velocity_changes[{i}].velocity_mps"),
                c.velocity_mps,
                0.0,
                v_max,
            )?;
        }
    }
    if let Some(m) = s.model {
        let k = m.scale;
        let model = &mut cfg.controller.model;
        model.fc_n *= k.fc;
        model.fs_n *= k.fs;
        model.sigma0_n_per_m *= k.sigma0;
        model.sigma1_n_s_per_m *= k.sigma1;
        model.sigma2_n_s_per_m *= k.sigma2;
        model.vs_mps *= k.vs;
        // A LuGre model has F_s >= F_c; scaling them apart keeps the model's
        // breakaway at its Coulomb level.
        model.fs_n = model.fs_n.max(model.fc_n);
    }
    s.apply_to_sensors(&mut cfg.emulator);
    // A stroke-only machine: the controller derives its velocity (the
    // configuration's estimator tuning). A scenario cannot add a velocity
    // sensor to a configuration that says there is none.
    if s.sensors
        .is_some_and(|x| x.velocity == VelocitySource::Derived)
    {
        cfg.controller.velocity = shield_control::VelocitySource::Derived;
    }
    let measurement_delay_samples = s.sensors.and_then(|x| x.delay_samples).unwrap_or(0);
    if let Some(d) = s.timing.as_ref().and_then(|t| t.command_delay_samples) {
        cfg.cycle.delay_samples = d;
    }
    Ok(Applied {
        cfg,
        scenario: s.clone(),
        measurement_delay_samples,
    })
}

impl Applied {
    /// The configuration as it is (no scenario).
    pub fn none(cfg: Config) -> Applied {
        Applied {
            cfg,
            scenario: Scenario::default(),
            measurement_delay_samples: 0,
        }
    }

    /// The run `simulate` makes of it by default: the configuration's
    /// period, delay and law, the scenario's duration.
    pub fn spec(&self) -> SimSpec {
        SimSpec::from_config(&self.cfg)
    }

    /// The scenario's events on the tick clock of period `period_s`: link
    /// faults as loopback injections, setpoint changes as operator
    /// requests, the times after which the run is judged settled.
    pub fn run_events(&self, period_s: f64) -> RunEvents {
        let tick = |t: f64| (t / period_s).round() as u64;
        let mut ev = RunEvents {
            measurement_delay_samples: self.measurement_delay_samples,
            event_windows_s: self.scenario.event_windows(),
            ..RunEvents::default()
        };
        if let Some(r) = &self.scenario.reference {
            ev.setpoints = r
                .velocity_changes
                .iter()
                .map(|c| (tick(c.t_s), c.velocity_mps))
                .collect();
            ev.setpoints.sort_by_key(|&(k, _)| k);
        }
        if let Some(t) = &self.scenario.timing {
            ev.injections = t
                .events
                .iter()
                .map(|e| Injection {
                    from_tick: tick(e.t_s),
                    ticks: tick(e.duration_s).max(1),
                    what: match e.kind {
                        TimingKind::Late => Injected::Late {
                            ticks: u64::from(e.late_samples.unwrap_or(1)),
                        },
                        TimingKind::Lost => Injected::Lost,
                        TimingKind::Stale => Injected::Stale,
                        TimingKind::Stall => Injected::ControllerStall,
                    },
                })
                .collect();
            ev.jitter = t.jitter.map(|j| TimingJitter {
                wake_median_ns: j.wake_median_us * 1e3,
                wake_p99_ns: j.wake_p99_us * 1e3,
                stall_probability: j.stall_probability,
                stall_max_ns: j.stall_max_us.unwrap_or(j.wake_p99_us) * 1e3,
                late_probability: j.late_probability,
                late_max_ticks: u64::from(j.late_max_samples),
                seed: j.seed,
            });
        }
        ev
    }
}

/// A scenario applied to a configuration, run as `spec` says (its period,
/// delay and law; [`Applied::spec`] is the default).
pub fn simulate_scenario(
    applied: &Applied,
    spec: &SimSpec,
    progress: impl FnMut(f64),
) -> SimResult {
    simulate_with(
        &applied.cfg,
        spec,
        &applied.run_events(spec.period_s),
        progress,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn applied(text: &str) -> Result<Applied, ConfigError> {
        let s = Scenario::parse(text, "s.toml")?;
        apply(&Config::embedded_default(), &s, "s.toml")
    }

    #[test]
    fn an_empty_scenario_is_the_configuration() {
        let base = Config::embedded_default();
        let a = applied("").expect("valid");
        assert_eq!(a.cfg.plant, base.plant);
        assert_eq!(a.cfg.controller, base.controller);
        assert_eq!(a.cfg.emulator, base.emulator);
        assert_eq!(a.cfg.cycle, base.cycle);
        assert_eq!(a.measurement_delay_samples, 0);
        assert_eq!(a.run_events(1e-3), RunEvents::default());
    }

    #[test]
    fn every_section_lands_where_the_configuration_keeps_it() {
        let a = applied(
            r#"
duration_s = 12.5
[load]
earth_pressure_n = 9.0e6
steps = [ { t_s = 5.0, delta_n = 1.0e6 } ]
[start]
f_u0_n = 1.0e5
[reference]
velocity_mps = 0.0012
velocity_changes = [ { t_s = 8.0, velocity_mps = 0.0015 } ]
[model]
scale = { fc = 1.2, fs = 0.1 }
[mass]
base_kg = 3.0e5
[sensors]
noise_x1_m = 3e-7
quantization_x1_m = 1e-6
delay_samples = 2
[timing]
command_delay_samples = 3
events = [ { t_s = 2.0, duration_s = 0.01, kind = "stall" } ]
"#,
        )
        .expect("valid");
        let base = Config::embedded_default();
        let c = &a.cfg;
        assert_eq!(c.simulate.duration_s, 12.5);
        assert_eq!(c.plant.load.at(0.0), 9.0e6);
        assert_eq!(c.plant.load.at(6.0), 10.0e6);
        assert_eq!(c.plant.params.earth_pressure_n, 9.0e6);
        assert_eq!(c.controller.f_u0_n, 1.0e5);
        assert_eq!(c.controller.reference.velocity_mps, 0.0012);
        assert_eq!(c.controller.model.fc_n, base.controller.model.fc_n * 1.2);
        assert_eq!(
            c.controller.model.fs_n, c.controller.model.fc_n,
            "F_s >= F_c"
        );
        assert_eq!(c.plant.params.mass_base_kg, 3.0e5);
        assert_eq!(c.emulator.noise_x1_m, 3e-7);
        assert_eq!(c.emulator.quantization_x1_m, 1e-6);
        assert_eq!(c.emulator.noise_x2_mps, base.emulator.noise_x2_mps);
        assert_eq!(c.cycle.delay_samples, 3);
        let ev = a.run_events(1e-3);
        assert_eq!(ev.measurement_delay_samples, 2);
        assert_eq!(ev.setpoints, vec![(8000, 0.0015)]);
        assert_eq!(
            ev.injections,
            vec![Injection {
                from_tick: 2000,
                ticks: 10,
                what: Injected::ControllerStall
            }]
        );
        assert_eq!(
            ev.event_windows_s,
            vec![(2.0, 2.01), (5.0, 5.0), (8.0, 8.0)]
        );
    }

    #[test]
    fn jitter_reaches_the_loopback_in_its_units() {
        let a = applied(
            "[timing]\njitter = { wake_median_us = 40.0, wake_p99_us = 150.0, stall_probability = 0.002, stall_max_us = 1e4, late_probability = 0.001, late_max_samples = 2, seed = 9 }\n",
        )
        .expect("valid");
        let ev = a.run_events(1e-3);
        assert_eq!(
            ev.jitter,
            Some(TimingJitter {
                wake_median_ns: 40e3,
                wake_p99_ns: 150e3,
                stall_probability: 0.002,
                stall_max_ns: 1e7,
                late_probability: 0.001,
                late_max_ticks: 2,
                seed: 9,
            })
        );
        assert!(ev.event_windows_s.is_empty(), "no window: it is everywhere");
        assert!(ev.injections.is_empty());
    }

    #[test]
    fn the_ground_changes_the_plant_only() {
        let base = Config::embedded_default();
        let a = applied("[load]\nearth_pressure_n = 5.0e6\nramps = [ { t_s = 1.0, duration_s = 2.0, delta_n = 1.0e6 } ]\n")
            .expect("valid");
        assert_eq!(
            a.cfg.controller, base.controller,
            "the law is not told the ground"
        );
        assert_eq!(a.cfg.plant.load.at(2.0), 5.5e6);
    }

    #[test]
    fn ranges_against_the_configuration_name_the_key() {
        for (text, key) in [
            ("[start]\nf_u0_n = 2.0e7\n", "start.f_u0_n"),
            ("[start]\nf_u0_n = 1.0\n", "start.f_u0_n"),
            (
                "[reference]\nvelocity_mps = 1.0\n",
                "reference.velocity_mps",
            ),
            (
                "[reference]\nvelocity_changes = [ { t_s = 1.0, velocity_mps = 1.0 } ]\n",
                "reference.velocity_changes[0].velocity_mps",
            ),
            ("[mass]\namplitude_kg = 1.0e9\n", "mass.amplitude_kg"),
        ] {
            let e = applied(text).expect_err(text).to_string();
            assert!(e.starts_with("s.toml") && e.contains(key), "{text:?}: {e}");
        }
    }
}
