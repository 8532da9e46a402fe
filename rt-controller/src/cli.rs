//! Command line of the service: `run`, `check-config`, `config
//! print-default | diff | migrate`. The offline commands are the
//! workbench's (`shield-workbench`); called here, each says so in one line.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use shield_config::{ConfigError, ConfigFile};
use shield_program::codes::LawName;

use crate::command::{
    WORKBENCH, check_delay, check_duration, check_period, default_sigpipe, load, load_scenario,
    parse,
};
use crate::config::{Config, check_whole_file};
use crate::preflight::{Verdict, envelope_of, preflight, preflight_envelope, preflight_scenario};
use crate::scenario::Applied;

pub use shield_rt::{EXIT_CONFIG, EXIT_RUNTIME};

/// The commands that moved to the workbench binary.
pub const MOVED_TO_WORKBENCH: [&str; 6] = [
    "simulate",
    "reproduce",
    "campaign",
    "sample-scenario",
    "replay",
    "export",
];

#[derive(Debug, Parser)]
#[command(
    name = "rt-controller",
    version,
    about = "Shield thrust soft-PLC: the 1 kHz real-time controller service and its preflight",
    after_help = "The offline workbench (simulate, reproduce, campaign, sample-scenario, replay, export) is `shield-workbench`."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The 1 kHz real-time service against the plant (emulator or adapter) over iceoryx2.
    Run(RunArgs),
    /// Validate a configuration and run its preflight; exit 2 if refused.
    CheckConfig(CheckArgs),
    /// The configuration files: print the shipped default, diff a file against it, migrate
    /// an older file to this schema.
    Config {
        #[command(subcommand)]
        action: ConfigAction,
    },
}

/// `rt-controller run`.
#[derive(Debug, clap::Args)]
struct RunArgs {
    /// Configuration file (default: the embedded 1 kHz profile).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
    /// Record every cycle to this CSV file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Black box: record every cycle's inputs and outputs to MCAP files in this directory
    /// (overrides recording.dir; rotation and disk budget from [recording]).
    #[arg(long)]
    record_dir: Option<PathBuf>,
    /// Write the run's summary (metrics, cycle statistics, RT rights) to this JSON file.
    #[arg(long)]
    summary: Option<PathBuf>,
    /// Start without the preflight software-in-the-loop check (logged as a warning).
    #[arg(long)]
    skip_preflight: bool,
    /// Test hook: stall the cycle once, AFTER seconds into the run, for FOR seconds
    /// (feature `test-hooks`: the test suite's build only, never a production binary).
    #[cfg(feature = "test-hooks")]
    #[arg(long, num_args = 2, value_names = ["AFTER", "FOR"], hide = true)]
    debug_stall: Option<Vec<f64>>,
}

/// `rt-controller check-config`.
#[derive(Debug, clap::Args)]
struct CheckArgs {
    /// Configuration file.
    file: PathBuf,
    /// Check at this controller period [s] instead of cycle.period_s.
    #[arg(long)]
    period: Option<f64>,
    /// Check with this transport delay [samples] instead of cycle.delay_samples.
    #[arg(long)]
    delay: Option<u32>,
    /// Also check the configuration against this scenario.
    #[arg(long)]
    scenario: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
enum ConfigAction {
    /// Print the shipped default configuration (every key, documented).
    PrintDefault,
    /// Every key FILE (through its site file) sets to another value than the shipped
    /// default, and the keys it writes with the default value.
    Diff {
        /// Configuration file.
        file: PathBuf,
    },
    /// Print FILE brought to this build's schema_version, comments kept (older keys written
    /// out with the values they had, removed keys dropped).
    Migrate {
        /// Configuration file.
        file: PathBuf,
        /// Replace FILE (the old text is kept beside it as FILE.schema<N>.bak).
        #[arg(long)]
        write: bool,
    },
}

/// The line that says where a moved command went, if `arg` (the first
/// argument) names one.
pub fn moved(arg: &OsString) -> Option<String> {
    let name = arg.to_str()?;
    MOVED_TO_WORKBENCH
        .contains(&name)
        .then(|| format!("rt-controller {name} moved: use `{WORKBENCH} {name}`"))
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    if let Some(line) = std::env::args_os().nth(1).as_ref().and_then(moved) {
        eprintln!("{line}");
        return ExitCode::from(EXIT_CONFIG);
    }
    let cli: Cli = match parse() {
        Ok(c) => c,
        Err(code) => return code,
    };
    if !matches!(cli.cmd, Command::Run(_)) {
        default_sigpipe();
    }
    match cli.cmd {
        Command::Run(a) => run(a),
        Command::CheckConfig(a) => check(a),
        Command::Config { action } => match action {
            ConfigAction::PrintDefault => crate::config_tool::print_default(),
            ConfigAction::Diff { file } => crate::config_tool::diff(&file),
            ConfigAction::Migrate { file, write } => crate::config_tool::migrate(&file, write),
        },
    }
}

/// `run`: the preflight, then the service until stopped.
fn run(a: RunArgs) -> ExitCode {
    shield_rt::init_logging();
    let cfg = match load(a.config.as_deref(), true) {
        Ok(c) => c,
        Err(code) => return code,
    };
    if let Some(d) = a.duration
        && let Err(code) = check_duration(d)
    {
        return code;
    }
    // From here on SIGINT and SIGTERM stop the service in order, also
    // during the preflight (checked when it ends, in `run`).
    let stop = crate::run::install_stop_flag();
    if a.skip_preflight {
        tracing::warn!(
            "preflight skipped (--skip-preflight): the configured law and gains were not checked in the loop"
        );
    } else if let Err(code) = preflight_gate(&cfg, a.config.as_deref()) {
        return code;
    }
    let opts = crate::run::RunOptions {
        duration_s: a.duration,
        record: a.record,
        record_dir: a.record_dir,
        summary: a.summary,
        stop: Some(stop),
        #[cfg(feature = "test-hooks")]
        debug_stall: a
            .debug_stall
            .and_then(|v| (v.len() == 2).then(|| (v[0], v[1]))),
    };
    ExitCode::from(crate::run::run(&cfg, &opts))
}

/// The preflight before `run`: the nominal closed loop and the envelope;
/// refused, one line each reason and exit 2.
fn preflight_gate(cfg: &Config, config: Option<&Path>) -> Result<(), ExitCode> {
    let v = preflight(cfg);
    if !v.accepted() {
        for r in &v.reasons {
            eprintln!("refused: {}: {r}", cfg.source);
        }
        return Err(ExitCode::from(EXIT_CONFIG));
    }
    tracing::info!(
        "preflight passed: {} s at period {} s, delay {}: max |eta2|/kb2 {:.3}, max |e1| after {} s {:.3e} m",
        v.spec.duration_s,
        v.spec.period_s,
        v.spec.delay_samples,
        v.metrics.max_abs_eta2_over_kb2,
        cfg.simulate.metrics_after_s,
        v.metrics.max_abs_e1_after_10s
    );
    match envelope_of(cfg, config).and_then(|e| {
        e.map(|(env, src)| preflight_envelope(cfg, env, src, config))
            .transpose()
    }) {
        Err(e) => {
            eprintln!("error: {e}");
            Err(ExitCode::from(EXIT_CONFIG))
        }
        Ok(None) => {
            tracing::warn!(
                "preflight envelope check off (simulate.preflight_envelope = \"off\" or preflight_scenarios = 0): only the nominal [plant] was checked"
            );
            Ok(())
        }
        Ok(Some(ev)) => {
            if let Some(r) = &ev.refused {
                eprintln!(
                    "refused: {}: envelope scenario {:04} of {} (seed {}, {}): {}",
                    cfg.source,
                    r.index,
                    ev.envelope_source,
                    ev.seed,
                    if r.feasible { "feasible" } else { "infeasible" },
                    r.reasons.join("; ")
                );
                eprintln!("  reproduce: {}", r.reproduce);
                return Err(ExitCode::from(EXIT_CONFIG));
            }
            tracing::info!(
                "preflight envelope passed: {} scenarios of {} (seed {}, {} feasible), {} s each, in {:.2} s: no safe state, worst settled |e1| {:.3e} m",
                ev.count,
                ev.envelope_source,
                ev.seed,
                ev.feasible,
                ev.duration_s,
                ev.wall_s,
                ev.worst_e1_settled_m
            );
            Ok(())
        }
    }
}

/// `check-config`: the whole file, then the preflight.
fn check(a: CheckArgs) -> ExitCode {
    // The whole file, for every process of the stack: `run` reads only the
    // controller's sections, but a file is checked before it is deployed
    // to all three.
    let mut cfg = match ConfigFile::load(&a.file).and_then(|f| check_whole_file(&f)) {
        Ok((c, _hmi)) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    if let Some(w) = &cfg.migration_warning {
        eprintln!("warning: {w}");
    }
    if let Some(p) = a.period {
        match check_period(p) {
            Ok(p) => cfg.cycle.period_s = p,
            Err(code) => return code,
        }
    }
    if let Some(n) = a.delay {
        match check_delay(n) {
            Ok(n) => cfg.cycle.delay_samples = n,
            Err(code) => return code,
        }
    }
    let applied = match &a.scenario {
        Some(p) => match load_scenario(&cfg, p) {
            Ok(a) => Some(a),
            Err(code) => return code,
        },
        None => None,
    };
    check_config(&cfg, Some(&a.file), applied.as_ref())
}

/// Print the preflight verdict (and the scenario's, if any); exit 2 when
/// refused.
pub fn check_config(
    cfg: &Config,
    config_path: Option<&Path>,
    scenario: Option<&Applied>,
) -> ExitCode {
    let nominal = print_verdict(cfg, &preflight(cfg), "nominal");
    let scenario_ok = scenario.is_none_or(|a| {
        let v = preflight_scenario(a);
        print_verdict(&a.cfg, &v, "scenario")
    });
    let envelope_ok = match check_envelope(cfg, config_path) {
        Ok(ok) => ok,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    if nominal && scenario_ok && envelope_ok {
        println!("accepted");
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_CONFIG)
    }
}

/// The envelope part of the preflight, printed; true when accepted (or
/// off). `Err`: the envelope file is bad.
pub fn check_envelope(cfg: &Config, config_path: Option<&Path>) -> Result<bool, ConfigError> {
    let Some((env, source)) = envelope_of(cfg, config_path)? else {
        println!(
            "  envelope check off (simulate.preflight_envelope = \"off\" or preflight_scenarios = 0)"
        );
        return Ok(true);
    };
    let v = preflight_envelope(cfg, env, source, config_path)?;
    println!(
        "  envelope: {} scenarios of {} (seed {}, {} feasible), {} s each, {} in {:.2} s wall: worst settled |e1| (feasible) {:.3e} m",
        v.count,
        v.envelope_source,
        v.seed,
        v.feasible,
        v.duration_s,
        cfg.controller.law.name(),
        v.wall_s,
        v.worst_e1_settled_m
    );
    match &v.refused {
        None => Ok(true),
        Some(r) => {
            eprintln!(
                "refused (envelope): scenario {:04} ({}): {}",
                r.index,
                if r.feasible {
                    "feasible"
                } else {
                    "infeasible: ground too hard for the set speed"
                },
                r.reasons.join("; ")
            );
            eprintln!("  reproduce: {}", r.reproduce);
            Ok(false)
        }
    }
}

/// Print one preflight verdict; true when accepted.
fn print_verdict(cfg: &Config, v: &Verdict, what: &str) -> bool {
    let m = &v.metrics;
    println!(
        "{}: valid; {what} preflight of {} at period {} s, delay {} samples, {} s simulated",
        cfg.source,
        v.spec.law.name(),
        v.spec.period_s,
        v.spec.delay_samples,
        v.spec.duration_s
    );
    println!(
        "  max |eta2|/kb2 = {:.3}, law demand F_u in [{:.4e}, {:.4e}] N, max |e1| after {} s = {:.3e} m",
        m.max_abs_eta2_over_kb2,
        m.f_u_min,
        m.f_u_max,
        cfg.simulate.metrics_after_s,
        m.max_abs_e1_after_10s
    );
    for r in &v.reasons {
        eprintln!("refused ({what}): {r}");
    }
    v.accepted()
}
