//! Command line of the workbench: `simulate`, `reproduce`, `campaign`,
//! `sample-scenario`, `replay`, `export`. The service's commands (`run`,
//! `check-config`, `config`) are `rt-controller`'s.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use rt_controller::command::{
    check_delay, check_duration, check_period, default_sigpipe, load, load_scenario, parse,
    usage_error,
};
use rt_controller::config::Config;
use rt_controller::scenario::Applied;
use shield_control::LawKind;
use shield_program::codes::LawName;
use shield_rt::EXIT_RUNTIME;

use crate::blackbox::sim::{RecordTo, simulate_recorded};
use crate::output::write_run;

#[derive(Debug, Parser)]
#[command(
    name = "shield-workbench",
    version,
    about = "Shield thrust soft-PLC workbench: simulation, paper reproduction, campaigns, black-box replay and what-if",
    after_help = "The service (run, check-config, config) is `rt-controller`."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Software in the loop on simulated time; writes run.csv, summary.json and PNG figures.
    Simulate(SimulateArgs),
    /// Run the paper's cases and write their figures and a markdown table.
    Reproduce {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Shorten every case to this many seconds (for a quick look).
        #[arg(long)]
        duration: Option<f64>,
    },
    /// Print scenario INDEX of an envelope's draw with SEED as a scenario file (what a
    /// campaign or the preflight ran under that index).
    SampleScenario {
        /// Envelope file (default: the shipped config/envelope.toml).
        #[arg(long)]
        envelope: Option<PathBuf>,
        /// Configuration whose thrust range an envelope without a start
        /// range draws from (default: the embedded default).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seed of the draw.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Index of the scenario in the draw.
        #[arg(long)]
        index: u64,
        /// Simulated time [s] (default: the envelope's duration_s).
        #[arg(long)]
        duration: Option<f64>,
    },
    /// Replay a black-box recording (a .mcap file or a run's directory) through the
    /// controller program and check every command bit for bit; with --config, the
    /// what-if: the same inputs through another configuration.
    Replay {
        /// The recording.
        recording: PathBuf,
        /// The run to replay when the directory holds several (its id, from the file names).
        #[arg(long)]
        run: Option<String>,
        /// Start at the snapshot at or before this controller time [s].
        #[arg(long)]
        from: Option<f64>,
        /// Stop after this controller time [s].
        #[arg(long)]
        to: Option<f64>,
        /// What-if: another configuration (law, gains) on the recorded inputs.
        #[arg(long)]
        config: Option<PathBuf>,
        /// What-if output directory (CSV and figures).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Export a black-box recording to the CSV `run --record` writes.
    Export {
        /// The recording.
        recording: PathBuf,
        /// The run to export when the directory holds several.
        #[arg(long)]
        run: Option<String>,
        /// CSV file to write.
        #[arg(long)]
        csv: PathBuf,
        /// From this controller time [s].
        #[arg(long)]
        from: Option<f64>,
        /// To this controller time [s].
        #[arg(long)]
        to: Option<f64>,
    },
    /// Sample N scenarios from an envelope and run each law on each, in parallel; writes campaign.csv, campaign.json, scenarios/ and figures.
    Campaign(crate::campaign::CampaignArgs),
}

/// `shield-workbench simulate`.
#[derive(Debug, clap::Args)]
struct SimulateArgs {
    /// Configuration file (default: the embedded 1 kHz profile).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Simulated time [s] (default: simulate.duration_s).
    #[arg(long)]
    duration: Option<f64>,
    /// Controller period [s] (default: cycle.period_s).
    #[arg(long)]
    period: Option<f64>,
    /// Transport delay [samples] (default: cycle.delay_samples).
    #[arg(long)]
    delay: Option<u32>,
    /// Law: backstepping, backstepping-unfiltered or pi-ff (default: law.kind).
    #[arg(long, value_parser = rt_controller::command::law_arg)]
    law: Option<LawKind>,
    /// Scenario file overlaid on the configuration (ground, start, setpoint changes,
    /// model, mass, sensors, timing); its duration_s is the default duration.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Also write every cycle to black-box MCAP files in this directory (the format of
    /// `run --record-dir`: replay, export and what-if read it).
    #[arg(long)]
    record_dir: Option<PathBuf>,
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli: Cli = match parse() {
        Ok(c) => c,
        Err(code) => return code,
    };
    default_sigpipe();
    match cli.cmd {
        Command::Simulate(a) => simulate(a),
        Command::Reproduce { out, duration } => match crate::reproduce::reproduce(&out, duration) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(EXIT_RUNTIME)
            }
        },
        Command::Replay {
            recording,
            run,
            from,
            to,
            config,
            out,
        } => crate::blackbox::commands::replay(
            &recording,
            run.as_deref(),
            from,
            to,
            config.as_deref(),
            out.as_deref(),
        ),
        Command::Export {
            recording,
            run,
            csv,
            from,
            to,
        } => crate::blackbox::commands::export(&recording, run.as_deref(), &csv, from, to),
        Command::SampleScenario {
            envelope,
            config,
            seed,
            index,
            duration,
        } => sample_scenario(envelope, config, seed, index, duration),
        Command::Campaign(a) => crate::campaign::command(&a),
    }
}

/// `simulate`: one closed loop on simulated time, its files and a summary.
fn simulate(a: SimulateArgs) -> ExitCode {
    let SimulateArgs {
        config,
        out,
        duration,
        period,
        delay,
        law,
        scenario,
        record_dir,
    } = a;
    let base = match load(config.as_deref(), false) {
        Ok(c) => c,
        Err(code) => return code,
    };
    let applied = match &scenario {
        Some(p) => match load_scenario(&base, p) {
            Ok(a) => a,
            Err(code) => return code,
        },
        None => Applied::none(base),
    };
    let cfg = &applied.cfg;
    let mut spec = applied.spec();
    if let Some(d) = duration {
        match check_duration(d) {
            Ok(d) => spec.duration_s = d,
            Err(code) => return code,
        }
    }
    if let Some(p) = period {
        match check_period(p) {
            Ok(p) => spec.period_s = p,
            Err(code) => return code,
        }
    }
    if let Some(n) = delay {
        match check_delay(n) {
            Ok(n) => spec.delay_samples = n,
            Err(code) => return code,
        }
    }
    if let Some(l) = law {
        spec.law = l;
    }
    let scenario_toml = if scenario.is_some() {
        applied.scenario.to_toml()
    } else {
        String::new()
    };
    let started = Instant::now();
    let r = match simulate_recorded(
        cfg,
        &spec,
        &applied.run_events(spec.period_s),
        crate::progress::printer("simulate"),
        record_dir.as_deref().map(|dir| RecordTo {
            dir,
            scenario_toml: &scenario_toml,
        }),
    ) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: black box: {e}");
            return ExitCode::from(EXIT_RUNTIME);
        }
    };
    let wall = started.elapsed().as_secs_f64();
    let writing = Instant::now();
    if let Err(e) = write_run(
        &out,
        &r,
        &spec,
        &cfg.source,
        cfg.controller.interlock.p_max_n,
    ) {
        eprintln!("error: {e}");
        return ExitCode::from(EXIT_RUNTIME);
    }
    let files = writing.elapsed().as_secs_f64();
    let m = &r.metrics;
    println!(
        "simulated {} s of {} at period {} s, delay {}: {} ticks in {wall:.2} s wall; {} rows and figures written in {files:.2} s",
        spec.duration_s,
        spec.law.name(),
        spec.period_s,
        spec.delay_samples,
        r.ticks,
        r.rows.len()
    );
    println!(
        "max |e1| after {} s = {:.3e} m, F_u final = {:.6e} N, F_u outside (0, P_max] for {} s, max |eta2|/kb2 = {:.3}, safe-state entries = {}",
        cfg.simulate.metrics_after_s,
        m.max_abs_e1_after_10s,
        m.f_u_final,
        m.time_f_u_outside_s,
        m.max_abs_eta2_over_kb2,
        m.safe_state_entries
    );
    println!(
        "max |e1| settled ({} s after the start and every event) = {:.3e} m, thrust-limited for {:.3} s, first fault: {}",
        rt_controller::sim::SETTLE_S,
        r.max_abs_e1_settled,
        m.time_thrust_limited_s,
        r.first_fault.map_or("none".to_string(), |(t, f)| format!(
            "{} at {t:.3} s",
            f.describe()
        ))
    );
    if scenario.is_some()
        && let Err(e) = std::fs::write(out.join("scenario.toml"), applied.scenario.to_toml())
    {
        eprintln!("error: {}: {e}", out.join("scenario.toml").display());
        return ExitCode::from(EXIT_RUNTIME);
    }
    println!(
        "wrote {}/run.csv, summary.json, displacement.png, tracking_error.png, velocity.png, thrust.png{}",
        out.display(),
        if scenario.is_some() {
            ", scenario.toml"
        } else {
            ""
        }
    );
    ExitCode::SUCCESS
}

/// `sample-scenario`: one scenario of an envelope's draw, printed.
fn sample_scenario(
    envelope: Option<PathBuf>,
    config: Option<PathBuf>,
    seed: u64,
    index: u64,
    duration: Option<f64>,
) -> ExitCode {
    let env = match envelope.as_deref() {
        None => Ok(shield_scenario::envelope::Envelope::embedded_default()),
        Some(p) => shield_scenario::envelope::Envelope::load(p),
    };
    let cfg = match config.as_deref() {
        None => Ok(Config::embedded_default()),
        Some(p) => Config::load(p),
    };
    let (env, cfg) = match (env, cfg) {
        (Ok(e), Ok(c)) => (e, c),
        (Err(e), _) | (_, Err(e)) => return usage_error(&e.to_string()),
    };
    let il = &cfg.controller.interlock;
    let mut env = env.fit_to_machine(il.f_min_n, il.p_max_n, cfg.velocity_max_mps);
    if let Some(d) = duration {
        if !(d.is_finite() && (1e-3..=1e7).contains(&d)) {
            return usage_error(&format!("--duration {d}: must be in [1e-3, 1e7] s"));
        }
        env.duration_s = d;
    }
    print!(
        "# scenario {index} of {} with seed {seed}\n{}",
        envelope
            .as_deref()
            .map_or("config/envelope.toml".to_string(), |p| p
                .display()
                .to_string()),
        env.sample(seed, index).to_toml()
    );
    ExitCode::SUCCESS
}
