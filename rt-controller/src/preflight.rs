//! Preflight: before a configuration may drive the machine, its law and
//! gains are run in the loop against the model at the configured period and
//! delay; a closed loop that leaves the barrier, the thrust range or the
//! tracking bound is refused.

use crate::config::Config;
use shield_control::metrics::Metrics;

use crate::scenario::Applied;
use crate::sim::{SimResult, SimSpec, simulate, simulate_scenario};

/// Preflight verdict.
#[derive(Debug, Clone)]
pub struct Verdict {
    /// Metrics of the preflight run.
    pub metrics: Metrics,
    /// Why the configuration is refused; empty when accepted.
    pub reasons: Vec<String>,
    /// The run that was checked.
    pub spec: SimSpec,
}

impl Verdict {
    /// True when the configuration may run.
    pub fn accepted(&self) -> bool {
        self.reasons.is_empty()
    }
}

/// Run the preflight of `cfg` at its configured period, delay and law.
pub fn preflight(cfg: &Config) -> Verdict {
    let spec = SimSpec {
        duration_s: cfg.simulate.preflight_duration_s,
        ..SimSpec::from_config(cfg)
    };
    let r = simulate(cfg, &spec, |_| {});
    judge(cfg, spec, &r, r.metrics.max_abs_e1_after_10s, "after")
}

/// The preflight of a scenario applied to a configuration: its period,
/// delay and law, its duration (default `simulate.preflight_duration_s`),
/// judged as the nominal run is, the tracking bound applying once the run
/// has settled after each of the scenario's events.
pub fn preflight_scenario(applied: &Applied) -> Verdict {
    let cfg = &applied.cfg;
    let spec = SimSpec {
        duration_s: applied
            .scenario
            .duration_s
            .unwrap_or(cfg.simulate.preflight_duration_s),
        ..applied.spec()
    };
    let r = simulate_scenario(applied, &spec, |_| {});
    judge(cfg, spec, &r, r.max_abs_e1_settled, "settled")
}

/// The verdict on a run; `e1` is the tracking figure checked against
/// `simulate.preflight_max_abs_e1_m` (`window` names it).
fn judge(cfg: &Config, spec: SimSpec, r: &SimResult, e1: f64, window: &str) -> Verdict {
    let m = r.metrics;
    let mut reasons = Vec::new();
    if m.time_eta2_outside_s > 0.0 || m.max_abs_eta2_over_kb2 >= 1.0 {
        reasons.push(format!(
            "barrier: |eta2| reached {:.3} kb2 (>= 1) for {:.4} s; the sampled law leaves its barrier at period {} s",
            m.max_abs_eta2_over_kb2, m.time_eta2_outside_s, spec.period_s
        ));
    }
    if m.time_f_u_outside_s > 0.0 {
        reasons.push(format!(
            "thrust range: the law demands F_u outside (0, P_max] for {:.4} s (demand from {:.4e} N to {:.4e} N)",
            m.time_f_u_outside_s, m.f_u_min, m.f_u_max
        ));
    }
    if m.safe_state_entries > 0 {
        let first = r.first_fault.map_or(String::new(), |(t, f)| {
            format!(", first at t = {t:.3} s: {}", f.describe())
        });
        reasons.push(format!(
            "safety: the interlock entered the safe state {} times{first}",
            m.safe_state_entries
        ));
    }
    let bound = cfg.simulate.preflight_max_abs_e1_m;
    if e1.is_nan() || e1 > bound {
        let when = if window == "after" {
            format!("after {} s", cfg.simulate.metrics_after_s)
        } else {
            format!(
                "settled ({} s after the start and each event)",
                crate::sim::SETTLE_S
            )
        };
        reasons.push(format!(
            "tracking: max |e1| {when} is {e1:.3e} m, bound simulate.preflight_max_abs_e1_m = {bound:.1e} m"
        ));
    }
    Verdict {
        metrics: m,
        reasons,
        spec,
    }
}
