//! Preflight: before a configuration may drive the machine, its law and
//! gains are run in the loop against the model at the configured period and
//! delay; a closed loop that leaves the barrier, the thrust range or the
//! tracking bound is refused.

use std::path::Path;

use crate::campaign::{CampaignSpec, run_campaign};
use crate::config::Config;
use shield_config::ConfigError;
use shield_control::metrics::Metrics;
use shield_program::codes::LawName;
use shield_scenario::envelope::Envelope;

use crate::scenario::{Applied, simulate_scenario};
use crate::sim::{SimResult, SimSpec, simulate};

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

/// The envelope part of the preflight: a small campaign of the configured
/// law over the configured envelope (`simulate.preflight_envelope`,
/// `preflight_scenarios`, `preflight_scenario_duration_s`,
/// `preflight_seed`). The true earth pressure of a machine is unknowable,
/// so the nominal `[plant]` alone proves little.
#[derive(Debug, Clone)]
pub struct EnvelopeVerdict {
    /// Where the envelope came from.
    pub envelope_source: String,
    /// Scenarios run.
    pub count: u64,
    /// Of which feasible (SPEC §7).
    pub feasible: u64,
    /// Seed of the draw.
    pub seed: u64,
    /// Simulated time of each [s].
    pub duration_s: f64,
    /// Wall time of the check [s].
    pub wall_s: f64,
    /// Worst settled |e1| over the feasible scenarios [m] (NaN: none).
    pub worst_e1_settled_m: f64,
    /// The first scenario (lowest index) the configuration fails, if any.
    pub refused: Option<EnvelopeRefusal>,
}

/// A scenario of the envelope the configuration fails.
#[derive(Debug, Clone)]
pub struct EnvelopeRefusal {
    /// Its index in the draw.
    pub index: u64,
    /// Feasible or not.
    pub feasible: bool,
    /// What went wrong.
    pub reasons: Vec<String>,
    /// The commands that reproduce it.
    pub reproduce: String,
}

/// Where the envelope of `cfg` is: `None` when the check is off.
/// `config_path` is the configuration file (relative envelope paths are
/// relative to its directory).
pub fn envelope_of(
    cfg: &Config,
    config_path: Option<&Path>,
) -> Result<Option<(Envelope, String)>, ConfigError> {
    let e = cfg.simulate.preflight_envelope.as_str();
    if e == "off" || cfg.simulate.preflight_scenarios == 0 {
        return Ok(None);
    }
    if e.is_empty() {
        return Ok(Some((
            Envelope::embedded_default(),
            format!("config/envelope.toml{EMBEDDED}"),
        )));
    }
    let p = Path::new(e);
    let path = match config_path.and_then(Path::parent) {
        Some(dir) if p.is_relative() => dir.join(p),
        _ => p.to_path_buf(),
    };
    Ok(Some((Envelope::load(&path)?, path.display().to_string())))
}

/// Run the envelope check of `cfg` (its law, period and delays as the
/// scenarios set them). `config_path` names the configuration in the
/// reproduce command (None: the embedded default).
pub fn preflight_envelope(
    cfg: &Config,
    envelope: Envelope,
    envelope_source: String,
    config_path: Option<&Path>,
) -> Result<EnvelopeVerdict, ConfigError> {
    let config_arg = config_path.map_or(String::new(), |p| format!("--config {} ", p.display()));
    let mut envelope = envelope;
    envelope.duration_s = cfg.simulate.preflight_scenario_duration_s;
    let il = &cfg.controller.interlock;
    let spec = CampaignSpec {
        envelope: envelope.fit_to_machine(il.f_min_n, il.p_max_n, cfg.velocity_max_mps),
        envelope_source: envelope_source.clone(),
        count: u64::from(cfg.simulate.preflight_scenarios),
        seed: cfg.simulate.preflight_seed,
        laws: vec![cfg.controller.law],
        jobs: std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let c = run_campaign(cfg, &spec, |_, _| {})?;
    let bound = cfg.simulate.preflight_max_abs_e1_m;
    let mut refused = None;
    let mut worst = f64::NAN;
    let mut feasible = 0;
    for o in &c.outcomes {
        let f = o.feasibility.feasible;
        if f {
            feasible += 1;
            worst = worst.max(o.max_abs_e1_settled_m);
        }
        let mut reasons = Vec::new();
        if o.tripped() {
            let first = o.first_fault.map_or(String::new(), |(t, f)| {
                format!(", first at t = {t:.3} s: {}", f.describe())
            });
            reasons.push(format!(
                "safety: the interlock entered the safe state {} times{first}",
                o.safe_state_entries
            ));
        }
        if f && o.max_abs_e1_settled_m > bound {
            reasons.push(format!(
                "tracking: max |e1| settled is {:.3e} m, bound simulate.preflight_max_abs_e1_m = {bound:.1e} m",
                o.max_abs_e1_settled_m
            ));
        }
        if refused.is_none() && !reasons.is_empty() {
            refused = Some(EnvelopeRefusal {
                index: o.index,
                feasible: f,
                reasons,
                reproduce: format!(
                    "{wb} sample-scenario {}--seed {} --index {} --duration {} > scenario-{:04}.toml && {wb} simulate {config_arg}--scenario scenario-{:04}.toml --law {} --out out/scenario-{:04}",
                    envelope_arg(&envelope_source),
                    spec.seed,
                    o.index,
                    spec.envelope.duration_s,
                    o.index,
                    o.index,
                    o.law.name(),
                    o.index,
                    wb = crate::command::WORKBENCH
                ),
            });
        }
    }
    Ok(EnvelopeVerdict {
        envelope_source,
        count: spec.count,
        feasible,
        seed: spec.seed,
        duration_s: spec.envelope.duration_s,
        wall_s: c.wall_s,
        worst_e1_settled_m: worst,
        refused,
    })
}

/// The `--envelope PATH ` argument that names an envelope source; none for
/// the embedded one (`sample-scenario`'s default: no file needed on the
/// machine).
fn envelope_arg(source: &str) -> String {
    if source.ends_with(EMBEDDED) {
        String::new()
    } else {
        format!("--envelope {source} ")
    }
}

/// How the embedded envelope is named in reports.
const EMBEDDED: &str = " (embedded)";
