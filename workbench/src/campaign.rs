//! Campaigns, the files: `campaign.csv` (a row per scenario and law),
//! `campaign.json` (per law: trips on feasible and infeasible scenarios,
//! p50 / p95 / max of every metric, speed), `scenarios/` (the file of every
//! scenario that tripped and of each law's worst, so `simulate --scenario`
//! re-runs it) and figures, from the outcomes of
//! [`rt_controller::campaign::run_campaign`].
//!
//! Each law's worst scenario is run again with rows after the sweep for its
//! figures. The CSV is a function of (configuration, envelope, seed, count,
//! laws) alone: the number of jobs changes only how fast it is written.

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde_json::{Map, Value, json};
use shield_control::LawKind;
use shield_program::codes::LawName;
use shield_scenario::Scenario;
use shield_scenario::envelope::Envelope;

use crate::error::OutputError;
use crate::output::write_run;
use crate::plot::{Chart, Series, colors, render};
use rt_controller::campaign::{
    Campaign, CampaignSpec, Outcome, applied_scenario, run_campaign, run_spec, scenario_name,
};
use rt_controller::config::Config;
use rt_controller::json::num;

/// The metrics summarised in `campaign.json` (key, value of an outcome).
/// A metric of an outcome.
type MetricOf = fn(&Outcome) -> f64;

const METRICS: [(&str, MetricOf); 7] = [
    ("max_abs_e1_settled_m", |o| o.max_abs_e1_settled_m),
    ("iae_e1_m_s", |o| o.iae_e1),
    ("total_variation_f_u_n", |o| o.total_variation_f_u),
    ("time_thrust_limited_s", |o| o.time_thrust_limited_s),
    ("max_abs_load_estimate_error_n", |o| {
        o.max_abs_load_estimate_error_n
    }),
    ("max_abs_eta2_over_kb2", |o| o.max_abs_eta2_over_kb2),
    ("safe_state_entries", |o| o.safe_state_entries as f64),
];

/// Header of `campaign.csv`.
pub const CSV_HEADER: &str = "index,law,feasible,f_need_min_n,f_need_max_n,first_infeasible_s,earth_pressure_n,velocity_mps,f_u0_n,n_steps,steps_t_s_delta_n,n_ramps,ramps_t_s_duration_s_delta_n,velocity_changes_t_s_mps,random_walk_n_per_sqrt_s,walk_seed,scale_fc,scale_fs,scale_sigma0,scale_sigma1,scale_sigma2,scale_vs,noise_x1_m,noise_x2_mps,quantization_x1_m,sensor_seed,measurement_delay_samples,command_delay_samples,timing_events,timing_jitter,safe_state_entries,first_reason,first_reason_t_s,time_thrust_limited_s,max_abs_e1_settled_m,iae_e1_m_s,total_variation_f_u_n,max_abs_load_estimate_error_n,max_abs_eta2_over_kb2";

fn opt(x: Option<f64>) -> String {
    x.map_or(String::new(), |v| v.to_string())
}

/// The scenario's columns of a CSV row (lists as `a:b;c:d`, no commas).
fn scenario_columns(s: &Scenario, out: &mut String) {
    let l = s.load.clone().unwrap_or_default();
    let steps: Vec<String> = l
        .steps
        .iter()
        .map(|x| format!("{}:{}", x.t_s, x.delta_n))
        .collect();
    let ramps: Vec<String> = l
        .ramps
        .iter()
        .map(|x| format!("{}:{}:{}", x.t_s, x.duration_s, x.delta_n))
        .collect();
    let r = s.reference.clone().unwrap_or_default();
    let changes: Vec<String> = r
        .velocity_changes
        .iter()
        .map(|c| format!("{}:{}", c.t_s, c.velocity_mps))
        .collect();
    let k = s.model.map(|m| m.scale).unwrap_or_default();
    let se = s.sensors.unwrap_or_default();
    let t = s.timing.clone().unwrap_or_default();
    let events: Vec<String> = t
        .events
        .iter()
        .map(|e| {
            let kind = match e.kind {
                shield_scenario::TimingKind::Late => "late",
                shield_scenario::TimingKind::Lost => "lost",
                shield_scenario::TimingKind::Stale => "stale",
                shield_scenario::TimingKind::Stall => "stall",
            };
            format!(
                "{}:{}:{kind}{}",
                e.t_s,
                e.duration_s,
                e.late_samples.map_or(String::new(), |n| format!(":{n}"))
            )
        })
        .collect();
    // median:p99:stall probability:stall max:late probability:late max:seed
    let jitter = t.jitter.map_or(String::new(), |j| {
        format!(
            "{}:{}:{}:{}:{}:{}:{}",
            j.wake_median_us,
            j.wake_p99_us,
            j.stall_probability,
            opt(j.stall_max_us),
            j.late_probability,
            j.late_max_samples,
            j.seed
        )
    });
    let _ = write!(
        out,
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        opt(l.earth_pressure_n),
        opt(r.velocity_mps),
        opt(s.start.and_then(|x| x.f_u0_n)),
        l.steps.len(),
        steps.join(";"),
        l.ramps.len(),
        ramps.join(";"),
        changes.join(";"),
        l.random_walk_n_per_sqrt_s,
        l.seed,
        k.fc,
        k.fs,
        k.sigma0,
        k.sigma1,
        k.sigma2,
        k.vs,
        opt(se.noise_x1_m),
        opt(se.noise_x2_mps),
        opt(se.quantization_x1_m),
        se.seed.map_or(String::new(), |x| x.to_string()),
        se.delay_samples.unwrap_or(0),
        t.command_delay_samples
            .map_or(String::new(), |x| x.to_string()),
        events.join(";"),
        jitter,
    );
}

/// `campaign.csv`: a row per scenario and law, in index order.
pub fn campaign_csv(c: &Campaign) -> String {
    let mut s = String::with_capacity(c.outcomes.len() * 600 + 1024);
    s.push_str(CSV_HEADER);
    s.push('\n');
    for o in &c.outcomes {
        let f = &o.feasibility;
        let _ = write!(
            s,
            "{},{},{},{},{},{},",
            o.index,
            o.law.name(),
            if f.feasible { "yes" } else { "no" },
            f.f_need_min_n,
            f.f_need_max_n,
            opt(f.first_infeasible_s),
        );
        scenario_columns(&c.scenarios[o.index as usize], &mut s);
        let (t, reason) = o
            .first_fault
            .map_or((String::new(), ""), |(t, f)| (t.to_string(), f.describe()));
        let _ = writeln!(
            s,
            ",{},{},{},{},{},{},{},{},{}",
            o.safe_state_entries,
            reason.replace(',', ";"),
            t,
            o.time_thrust_limited_s,
            o.max_abs_e1_settled_m,
            o.iae_e1,
            o.total_variation_f_u,
            o.max_abs_load_estimate_error_n,
            o.max_abs_eta2_over_kb2,
        );
    }
    s
}

/// p50, p95 and max of the finite values (nearest rank); None when none.
pub fn percentiles(values: &[f64]) -> Option<(f64, f64, f64)> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let rank = |p: f64| v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    Some((rank(0.50), rank(0.95), v[v.len() - 1]))
}

/// A law's summary.
#[derive(Debug, Clone, PartialEq)]
pub struct LawSummary {
    /// The law.
    pub law: LawKind,
    /// Scenarios run.
    pub scenarios: u64,
    /// Feasible ones.
    pub feasible: u64,
    /// Feasible scenarios in which the law entered the safe state.
    pub trips_feasible: u64,
    /// Infeasible scenarios in which it did.
    pub trips_infeasible: u64,
    /// The worst run (see [`Outcome`]'s order of badness).
    pub worst: Outcome,
    /// Ticks of all its runs.
    pub ticks: u64,
    /// Sum of its runs' wall times [s] (CPU seconds on a busy machine).
    pub run_time_s: f64,
}

/// Per-law summaries, in the order of `laws`.
pub fn summaries(c: &Campaign, laws: &[LawKind]) -> Vec<LawSummary> {
    laws.iter()
        .filter_map(|&law| {
            let runs: Vec<&Outcome> = c.outcomes.iter().filter(|o| o.law == law).collect();
            // The worst: largest badness, the lowest index on a tie.
            let worst = runs.iter().copied().reduce(|a, b| {
                if b.badness().partial_cmp(&a.badness()) == Some(std::cmp::Ordering::Greater) {
                    b
                } else {
                    a
                }
            })?;
            Some(LawSummary {
                law,
                scenarios: runs.len() as u64,
                feasible: runs.iter().filter(|o| o.feasibility.feasible).count() as u64,
                trips_feasible: runs
                    .iter()
                    .filter(|o| o.feasibility.feasible && o.tripped())
                    .count() as u64,
                trips_infeasible: runs
                    .iter()
                    .filter(|o| !o.feasibility.feasible && o.tripped())
                    .count() as u64,
                worst: worst.clone(),
                ticks: runs.iter().map(|o| o.ticks).sum(),
                run_time_s: runs.iter().map(|o| o.wall_s).sum(),
            })
        })
        .collect()
}

fn stats_json(runs: &[&Outcome]) -> Value {
    let mut o = Map::new();
    for (key, f) in METRICS {
        let v: Vec<f64> = runs.iter().map(|r| f(r)).collect();
        o.insert(
            key.to_string(),
            match percentiles(&v) {
                Some((p50, p95, max)) => json!({"p50": num(p50), "p95": num(p95), "max": num(max)}),
                None => Value::Null,
            },
        );
    }
    Value::Object(o)
}

/// `campaign.json`.
pub fn campaign_json(c: &Campaign, spec: &CampaignSpec, config_source: &str) -> Value {
    let mut laws = Map::new();
    for s in summaries(c, &spec.laws) {
        let runs: Vec<&Outcome> = c.outcomes.iter().filter(|o| o.law == s.law).collect();
        let feasible: Vec<&Outcome> = runs
            .iter()
            .copied()
            .filter(|o| o.feasibility.feasible)
            .collect();
        let infeasible: Vec<&Outcome> = runs
            .iter()
            .copied()
            .filter(|o| !o.feasibility.feasible)
            .collect();
        let w = &s.worst;
        laws.insert(
            s.law.name().to_string(),
            json!({
                "scenarios": s.scenarios,
                "feasible": s.feasible,
                "trips_feasible": s.trips_feasible,
                "trips_infeasible": s.trips_infeasible,
                "metrics_feasible": stats_json(&feasible),
                "metrics_infeasible": stats_json(&infeasible),
                "worst": {
                    "index": w.index,
                    "feasible": w.feasibility.feasible,
                    "safe_state_entries": w.safe_state_entries,
                    "first_reason": w.first_fault.map(|(_, f)| f.describe()),
                    "max_abs_e1_settled_m": num(w.max_abs_e1_settled_m),
                    "scenario": format!("scenarios/{:04}.toml", w.index),
                },
                "ticks": s.ticks,
                "run_time_s": num(s.run_time_s),
                "ticks_per_s_per_job": num(s.ticks as f64 / s.run_time_s),
            }),
        );
    }
    let ticks: u64 = c.outcomes.iter().map(|o| o.ticks).sum();
    json!({
        "config": config_source,
        "envelope": spec.envelope_source,
        "seed": spec.seed,
        "count": spec.count,
        "duration_s": spec.envelope.duration_s,
        "jobs": c.jobs,
        "wall_s": num(c.wall_s),
        "ticks": ticks,
        "ticks_per_s": num(ticks as f64 / c.wall_s),
        "laws": Value::Object(laws),
    })
}

/// Command that re-runs scenario `index` under `law`.
pub fn rerun_command(config: &str, dir: &Path, index: u64, law: LawKind) -> String {
    let config = if config.is_empty() {
        String::new()
    } else {
        format!("--config {config} ")
    };
    format!(
        "shield-workbench simulate {config}--scenario {} --law {} --out {}",
        dir.join("scenarios")
            .join(format!("{index:04}.toml"))
            .display(),
        law.name(),
        dir.join(format!("rerun-{index:04}-{}", law.name()))
            .display()
    )
}

/// Write every file of a campaign into `dir`; `config_arg` is how the
/// configuration is named in re-run commands ("": the embedded default). Re-runs each law's worst
/// scenario with rows for its figures (`worst-<law>/`).
pub fn write_campaign(
    dir: &Path,
    base: &Config,
    spec: &CampaignSpec,
    c: &Campaign,
    config_arg: &str,
) -> Result<Vec<LawSummary>, OutputError> {
    let sdir = dir.join("scenarios");
    fs::create_dir_all(&sdir).map_err(OutputError::io(&sdir))?;
    let csv = dir.join("campaign.csv");
    fs::write(&csv, campaign_csv(c)).map_err(OutputError::io(&csv))?;
    let sums = summaries(c, &spec.laws);
    let json_path = dir.join("campaign.json");
    let text = serde_json::to_string_pretty(&campaign_json(c, spec, &base.source))?;
    fs::write(&json_path, text + "\n").map_err(OutputError::io(&json_path))?;

    // Scenario files: every trip and each law's worst.
    let mut keep: Vec<(u64, Vec<LawKind>)> = Vec::new();
    let mut mark = |i: u64, law: LawKind| match keep.iter_mut().find(|(k, _)| *k == i) {
        Some((_, l)) if !l.contains(&law) => l.push(law),
        Some(_) => {}
        None => keep.push((i, vec![law])),
    };
    for o in c.outcomes.iter().filter(|o| o.tripped()) {
        mark(o.index, o.law);
    }
    for s in &sums {
        mark(s.worst.index, s.law);
    }
    keep.sort_by_key(|(i, _)| *i);
    for (i, laws) in &keep {
        let mut text = format!(
            "# {} of the campaign over {} with seed {}.\n",
            scenario_name(*i),
            spec.envelope_source,
            spec.seed
        );
        for &law in laws {
            let _ = writeln!(text, "# {}: {}", law.name(), describe(c, *i, law));
            let _ = writeln!(
                text,
                "#   re-run: {}",
                rerun_command(config_arg, dir, *i, law)
            );
        }
        text.push_str(&c.scenarios[*i as usize].to_toml());
        let p = sdir.join(format!("{i:04}.toml"));
        fs::write(&p, text).map_err(OutputError::io(&p))?;
    }

    // Distribution of max |e1| settled on feasible scenarios, per law.
    let palette = [colors::ACTUAL, colors::REFERENCE, colors::SECONDARY];
    let mut series = Vec::new();
    for (k, s) in sums.iter().enumerate() {
        let mut v: Vec<f64> = c
            .outcomes
            .iter()
            .filter(|o| o.law == s.law && o.feasibility.feasible)
            .map(|o| o.max_abs_e1_settled_m)
            .filter(|x| x.is_finite() && *x > 0.0)
            .collect();
        v.sort_by(f64::total_cmp);
        let n = v.len() as f64;
        series.push(Series {
            label: format!("{} ({} feasible scenarios)", s.law.name(), v.len()),
            color: palette[k % palette.len()],
            points: v
                .iter()
                .enumerate()
                .map(|(j, x)| (x.log10(), (j + 1) as f64 / n))
                .collect(),
        });
    }
    render(
        &dir.join("e1_settled_cdf.png"),
        &Chart {
            title: "Distribution of max |e1| after settling (feasible scenarios)",
            x_label: "log10 max |e1| settled [m]",
            y_label: "fraction of scenarios <= x",
            series,
            band: None,
            y_range: Some((0.0, 1.0)),
        },
    )?;

    // Each law's worst scenario as time series.
    for s in &sums {
        let i = s.worst.index;
        let a = applied_scenario(base, spec, i).map_err(|e| OutputError::Plot {
            path: dir.to_path_buf(),
            message: e.to_string(),
        })?;
        let run = run_spec(&a, s.law, Some(1e-2));
        let wdir: PathBuf = dir.join(format!("worst-{}", s.law.name()));
        // Its black box too, for `replay`, `export` and a what-if.
        let rec_dir = wdir.join("recording");
        let _ = std::fs::remove_dir_all(&rec_dir);
        let r = crate::blackbox::sim::simulate_recorded(
            &a.cfg,
            &run,
            &a.run_events(run.period_s),
            |_| {},
            Some(crate::blackbox::sim::RecordTo {
                dir: &rec_dir,
                scenario_toml: &a.scenario.to_toml(),
            }),
        )?;
        write_run(
            &wdir,
            &r,
            &run,
            &a.cfg.source,
            a.cfg.controller.interlock.p_max_n,
        )?;
    }
    Ok(sums)
}

fn describe(c: &Campaign, index: u64, law: LawKind) -> String {
    let Some(o) = c.outcomes.iter().find(|o| o.index == index && o.law == law) else {
        return String::new();
    };
    let f = if o.feasibility.feasible {
        "feasible".to_string()
    } else {
        format!(
            "infeasible from t = {} s",
            opt(o.feasibility.first_infeasible_s)
        )
    };
    match o.first_fault {
        Some((t, fault)) => format!(
            "{f}; {} safe-state entries, first at t = {t} s: {}",
            o.safe_state_entries,
            fault.describe()
        ),
        None => format!(
            "{f}; no safe-state entry, max |e1| settled {:.3e} m",
            o.max_abs_e1_settled_m
        ),
    }
}

/// The table printed at the end.
pub fn table(sums: &[LawSummary]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<24} {:>9} {:>9} {:>14} {:>16} {:>14}",
        "law", "scenarios", "feasible", "trips feasible", "trips infeasible", "worst"
    );
    for x in sums {
        let _ = writeln!(
            s,
            "{:<24} {:>9} {:>9} {:>14} {:>16} {:>14}",
            x.law.name(),
            x.scenarios,
            x.feasible,
            x.trips_feasible,
            x.trips_infeasible,
            format!("{:04}", x.worst.index)
        );
    }
    s
}

/// `shield-workbench campaign`.
#[derive(Debug, Clone, clap::Args)]
pub struct CampaignArgs {
    /// Configuration file (default: the embedded 1 kHz profile).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Envelope file (default: the embedded config/envelope.toml).
    #[arg(long)]
    pub envelope: Option<PathBuf>,
    /// Number of scenarios.
    #[arg(long)]
    pub count: u64,
    /// Seed: scenario i of seed K is the same in every campaign.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Laws, comma-separated.
    #[arg(long, value_delimiter = ',', value_parser = rt_controller::command::law_arg, default_value = "backstepping,pi-ff")]
    pub law: Vec<LawKind>,
    /// Simulated time of every scenario [s] (default: the envelope's duration_s).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Worker threads (default: every core).
    #[arg(long)]
    pub jobs: Option<usize>,
}

/// Run `shield-workbench campaign`; exit 2 for a bad file or argument, 1 when
/// the output cannot be written.
pub fn command(a: &CampaignArgs) -> std::process::ExitCode {
    use shield_rt::{EXIT_CONFIG, EXIT_RUNTIME};
    use std::process::ExitCode;
    let fail = |code: u8, msg: &dyn std::fmt::Display| {
        eprintln!("error: {msg}");
        ExitCode::from(code)
    };
    let cfg = match a.config.as_deref() {
        None => Config::embedded_default(),
        Some(p) => match Config::load(p) {
            Ok(c) => c,
            Err(e) => return fail(EXIT_CONFIG, &e),
        },
    };
    let (mut envelope, envelope_source) = match a.envelope.as_deref() {
        None => (
            Envelope::embedded_default(),
            "config/envelope.toml".to_string(),
        ),
        Some(p) => match Envelope::load(p) {
            Ok(e) => (e, p.display().to_string()),
            Err(e) => return fail(EXIT_CONFIG, &e),
        },
    };
    if let Some(d) = a.duration {
        if !(d.is_finite() && (1e-3..=1e7).contains(&d)) {
            return fail(
                EXIT_CONFIG,
                &format!("--duration {d}: must be in [1e-3, 1e7] s"),
            );
        }
        envelope.duration_s = d;
    }
    if a.count == 0 {
        return fail(EXIT_CONFIG, &"--count 0: must be >= 1");
    }
    if a.law.is_empty() {
        return fail(EXIT_CONFIG, &"--law: name at least one law");
    }
    let mut laws = a.law.clone();
    laws.dedup();
    let jobs = a
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    let il = &cfg.controller.interlock;
    let spec = CampaignSpec {
        envelope: envelope.fit_to_machine(il.f_min_n, il.p_max_n, cfg.velocity_max_mps),
        envelope_source,
        count: a.count,
        seed: a.seed,
        laws,
        jobs,
    };
    eprintln!(
        "campaign: {} scenarios x {} laws, {} s each at {} s period, seed {}, {} jobs",
        spec.count,
        spec.laws.len(),
        spec.envelope.duration_s,
        cfg.cycle.period_s,
        spec.seed,
        jobs
    );
    let mut bar =
        crate::progress::Progress::new("campaign", spec.count * spec.laws.len() as u64, "runs");
    let c = match run_campaign(&cfg, &spec, |d, _total| bar.set(d)) {
        Ok(c) => c,
        Err(e) => return fail(EXIT_CONFIG, &e),
    };
    // No --config: the embedded default, which the re-run command then
    // names by leaving --config out (no file needed on the machine).
    let config_arg = a
        .config
        .as_deref()
        .map_or(String::new(), |p| p.display().to_string());
    let written = Instant::now();
    let sums = match write_campaign(&a.out, &cfg, &spec, &c, &config_arg) {
        Ok(s) => s,
        Err(e) => return fail(EXIT_RUNTIME, &e),
    };
    let ticks: u64 = c.outcomes.iter().map(|o| o.ticks).sum();
    print!("{}", table(&sums));
    println!(
        "{} runs, {ticks} ticks in {:.2} s wall on {} jobs ({:.3e} ticks/s); files in {:.2} s",
        c.outcomes.len(),
        c.wall_s,
        c.jobs,
        ticks as f64 / c.wall_s,
        written.elapsed().as_secs_f64()
    );
    println!(
        "wrote {0}/campaign.csv, campaign.json, e1_settled_cdf.png, scenarios/, worst-<law>/ (with its black box in recording/)",
        a.out.display()
    );
    for s in &sums {
        println!(
            "worst of {}: {}\n  {}",
            s.law.name(),
            describe(&c, s.worst.index, s.law),
            rerun_command(&config_arg, &a.out, s.worst.index, s.law)
        );
    }
    ExitCode::SUCCESS
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(count: u64, jobs: usize, duration_s: f64) -> CampaignSpec {
        let mut envelope = Envelope::embedded_default();
        envelope.duration_s = duration_s;
        CampaignSpec {
            envelope,
            envelope_source: "config/envelope.toml".into(),
            count,
            seed: 3,
            laws: vec![LawKind::Backstepping, LawKind::PiFf],
            jobs,
        }
    }

    #[test]
    fn rerun_commands_name_a_file_only_when_one_was_given() {
        let dir = Path::new("out/c");
        let embedded = rerun_command("", dir, 7, LawKind::PiFf);
        assert_eq!(
            embedded,
            "shield-workbench simulate --scenario out/c/scenarios/0007.toml --law pi-ff --out out/c/rerun-0007-pi-ff"
        );
        let file = rerun_command("site.toml", dir, 7, LawKind::Backstepping);
        assert!(
            file.starts_with("shield-workbench simulate --config site.toml --scenario "),
            "{file}"
        );
    }

    #[test]
    fn the_csv_does_not_depend_on_the_number_of_jobs() {
        let cfg = Config::embedded_default();
        let one = run_campaign(&cfg, &spec(6, 1, 1.0), |_, _| {}).expect("runs");
        let three = run_campaign(&cfg, &spec(6, 3, 1.0), |_, _| {}).expect("runs");
        let a = campaign_csv(&one);
        assert_eq!(a, campaign_csv(&three));
        assert_eq!(a.lines().count(), 1 + 12);
        let cols = CSV_HEADER.split(',').count();
        for line in a.lines() {
            assert_eq!(line.split(',').count(), cols, "{line}");
        }
        // A row regenerated alone is the row of the campaign.
        let a3 = applied_scenario(&cfg, &spec(6, 1, 1.0), 3).expect("applies");
        let o = rt_controller::campaign::run_one(&a3, 3, LawKind::PiFf);
        let row = one
            .outcomes
            .iter()
            .find(|x| x.index == 3 && x.law == LawKind::PiFf)
            .expect("row");
        assert_eq!(
            (o.iae_e1.to_bits(), o.total_variation_f_u.to_bits()),
            (row.iae_e1.to_bits(), row.total_variation_f_u.to_bits())
        );
    }

    #[test]
    fn percentiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentiles(&v), Some((50.0, 95.0, 100.0)));
        assert_eq!(percentiles(&[f64::NAN, 2.0]), Some((2.0, 2.0, 2.0)));
        assert_eq!(percentiles(&[]), None);
    }

    #[test]
    fn files_name_trips_and_worst_scenarios_with_their_re_run() {
        let cfg = Config::embedded_default();
        let sp = spec(3, 2, 1.0);
        let c = run_campaign(&cfg, &sp, |_, _| {}).expect("runs");
        let dir = std::env::temp_dir().join(format!("campaign-test-{}", std::process::id()));
        let sums = write_campaign(&dir, &cfg, &sp, &c, "config/default.toml").expect("writes");
        assert_eq!(sums.len(), 2);
        for s in &sums {
            let p = dir
                .join("scenarios")
                .join(format!("{:04}.toml", s.worst.index));
            let text = fs::read_to_string(&p).expect("worst scenario written");
            assert!(text.contains("re-run: shield-workbench simulate"), "{text}");
            // The file is the scenario that ran.
            let back = Scenario::parse(&text, "w.toml").expect("parses");
            assert_eq!(back, c.scenarios[s.worst.index as usize]);
            assert!(
                dir.join(format!("worst-{}", s.law.name()))
                    .join("thrust.png")
                    .exists()
            );
        }
        let j: Value =
            serde_json::from_str(&fs::read_to_string(dir.join("campaign.json")).expect("json"))
                .expect("valid json");
        assert_eq!(j["laws"]["pi-ff"]["scenarios"], 3);
        assert!(dir.join("e1_settled_cdf.png").exists());
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_scenario_that_does_not_fit_the_configuration_is_refused_naming_it() {
        let cfg = Config::embedded_default();
        let mut s = spec(2, 1, 1.0);
        s.envelope.reference.velocity_mps.max = 1.0;
        s.envelope.reference.velocity_mps.min = 0.9;
        let e = run_campaign(&cfg, &s, |_, _| {})
            .expect_err("V_max")
            .to_string();
        assert!(
            e.contains("scenario 0000") && e.contains("reference.velocity_mps"),
            "{e}"
        );
    }
}
