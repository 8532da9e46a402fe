//! Command line: `run`, `simulate`, `reproduce`, `check-config`, `campaign`,
//! `replay`, `export`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use shield_config::ConfigFile;

use crate::config::{Config, check_whole_file};
use shield_control::LawKind;
use shield_program::codes::LawName;

use crate::output::write_run;
use crate::preflight::{Verdict, envelope_of, preflight, preflight_envelope, preflight_scenario};
use crate::scenario::{Applied, apply};
use shield_config::ConfigError;
use shield_scenario::Scenario;

pub use shield_rt::{EXIT_CONFIG, EXIT_RUNTIME};

#[derive(Debug, Parser)]
#[command(
    name = "rt-controller",
    version,
    about = "Shield thrust soft-PLC: the 1 kHz controller, its simulator and its preflight"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Command,
}

/// `--law NAME`: the names of `law.kind` (one table, `shield_program::codes`).
fn law_arg(name: &str) -> Result<LawKind, shield_program::codes::UnknownLaw> {
    shield_program::codes::law_from_name(name)
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Software in the loop on simulated time; writes run.csv, summary.json and PNG figures.
    Simulate {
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
        #[arg(long, value_parser = law_arg)]
        law: Option<LawKind>,
        /// Scenario file overlaid on the configuration (ground, start, setpoint changes,
        /// model, mass, sensors, timing); its duration_s is the default duration.
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Also write every cycle to black-box MCAP files in this directory (the format of
        /// `run --record-dir`: replay, export and what-if read it).
        #[arg(long)]
        record_dir: Option<PathBuf>,
    },
    /// Run the paper's cases and write their figures and a markdown table.
    Reproduce {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Shorten every case to this many seconds (for a quick look).
        #[arg(long)]
        duration: Option<f64>,
    },
    /// The 1 kHz real-time service against the plant (emulator or adapter) over iceoryx2.
    Run {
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
    /// Validate a configuration and run its preflight; exit 2 if refused.
    CheckConfig {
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
    /// The configuration files: print the shipped default, diff a file against it, migrate
    /// an older file to this schema.
    Config {
        #[command(subcommand)]
        action: ConfigAction,
    },
}

/// A scenario file overlaid on `cfg`, or the exit code after printing why not.
fn load_scenario(cfg: &Config, path: &Path) -> Result<Applied, ExitCode> {
    let file = path.display().to_string();
    Scenario::load(path)
        .and_then(|s| apply(cfg, &s, &file))
        .map_err(|e| {
            eprintln!("error: {e}");
            ExitCode::from(EXIT_CONFIG)
        })
}

/// The configuration of a command (`None`: the embedded default); a file of
/// an older schema is migrated in memory and said so on stderr (through the
/// log when `logged`, as `run` is).
fn load(path: Option<&Path>, logged: bool) -> Result<Config, ExitCode> {
    let cfg = match path {
        None => Config::embedded_default(),
        Some(p) => Config::load(p).map_err(|e| {
            eprintln!("error: {e}");
            ExitCode::from(EXIT_CONFIG)
        })?,
    };
    if let Some(w) = &cfg.migration_warning {
        if logged {
            tracing::warn!("{w}");
        } else {
            eprintln!("warning: {w}");
        }
    }
    Ok(cfg)
}

fn usage_error(msg: &str) -> ExitCode {
    eprintln!("error: {msg}");
    ExitCode::from(EXIT_CONFIG)
}

/// The offline commands print to stdout, often into a pipe (`| head`):
/// when the reader goes away they end quietly as any Unix filter does
/// (killed by SIGPIPE) instead of panicking on the failed write. Not for
/// `run`: the service must not die because its log reader did.
fn default_sigpipe() {
    // SAFETY: restoring the default disposition of SIGPIPE before any other
    // thread exists; no handler is installed.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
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

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { EXIT_CONFIG } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    if !matches!(cli.cmd, Command::Run { .. }) {
        default_sigpipe();
    }
    match cli.cmd {
        Command::Simulate {
            config,
            out,
            duration,
            period,
            delay,
            law,
            scenario,
            record_dir,
        } => {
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
                if !(d.is_finite() && d > 0.0) {
                    return usage_error(&format!(
                        "--duration {d}: must be a finite number of seconds > 0"
                    ));
                }
                spec.duration_s = d;
            }
            if let Some(p) = period {
                if !(p.is_finite() && (1e-6..=1.0).contains(&p)) {
                    return usage_error(&format!("--period {p}: must be in [1e-6, 1] s"));
                }
                spec.period_s = p;
            }
            if let Some(n) = delay {
                if n > 100 {
                    return usage_error(&format!("--delay {n}: must be in [0, 100] samples"));
                }
                spec.delay_samples = n;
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
            let r = match crate::sim::simulate_recorded(
                cfg,
                &spec,
                &applied.run_events(spec.period_s),
                crate::progress::printer("simulate"),
                record_dir.as_deref().map(|dir| crate::sim::RecordTo {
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
                crate::sim::SETTLE_S,
                r.max_abs_e1_settled,
                m.time_thrust_limited_s,
                r.first_fault.map_or("none".to_string(), |(t, f)| format!(
                    "{} at {t:.3} s",
                    f.describe()
                ))
            );
            if scenario.is_some()
                && let Err(e) =
                    std::fs::write(out.join("scenario.toml"), applied.scenario.to_toml())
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
        Command::Reproduce { out, duration } => match crate::reproduce::reproduce(&out, duration) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(EXIT_RUNTIME)
            }
        },
        Command::Run {
            config,
            duration,
            record,
            record_dir,
            summary,
            skip_preflight,
            #[cfg(feature = "test-hooks")]
            debug_stall,
        } => {
            shield_rt::init_logging();
            let cfg = match load(config.as_deref(), true) {
                Ok(c) => c,
                Err(code) => return code,
            };
            if let Some(d) = duration
                && !(d.is_finite() && d > 0.0)
            {
                return usage_error(&format!(
                    "--duration {d}: must be a finite number of seconds > 0"
                ));
            }
            // From here on SIGINT and SIGTERM stop the service in order, also
            // during the preflight (checked when it ends, in `run`).
            let stop = crate::run::install_stop_flag();
            if skip_preflight {
                tracing::warn!(
                    "preflight skipped (--skip-preflight): the configured law and gains were not checked in the loop"
                );
            } else {
                let v = preflight(&cfg);
                if !v.accepted() {
                    for r in &v.reasons {
                        eprintln!("refused: {}: {r}", cfg.source);
                    }
                    return ExitCode::from(EXIT_CONFIG);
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
                match envelope_of(&cfg, config.as_deref()).and_then(|e| {
                    e.map(|(env, src)| preflight_envelope(&cfg, env, src, config.as_deref()))
                        .transpose()
                }) {
                    Err(e) => {
                        eprintln!("error: {e}");
                        return ExitCode::from(EXIT_CONFIG);
                    }
                    Ok(None) => tracing::warn!(
                        "preflight envelope check off (simulate.preflight_envelope = \"off\" or preflight_scenarios = 0): only the nominal [plant] was checked"
                    ),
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
                            return ExitCode::from(EXIT_CONFIG);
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
                    }
                }
            }
            let opts = crate::run::RunOptions {
                duration_s: duration,
                record,
                record_dir,
                summary,
                stop: Some(stop),
                #[cfg(feature = "test-hooks")]
                debug_stall: debug_stall.and_then(|v| (v.len() == 2).then(|| (v[0], v[1]))),
            };
            ExitCode::from(crate::run::run(&cfg, &opts))
        }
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
        } => {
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
        Command::CheckConfig {
            file,
            period,
            delay,
            scenario,
        } => {
            // The whole file, for every process of the stack: `run` reads
            // only the controller's sections, but a file is checked before
            // it is deployed to all three.
            let mut cfg = match ConfigFile::load(&file).and_then(|f| check_whole_file(&f)) {
                Ok((c, _hmi)) => c,
                Err(e) => {
                    eprintln!("error: {e}");
                    return ExitCode::from(EXIT_CONFIG);
                }
            };
            if let Some(w) = &cfg.migration_warning {
                eprintln!("warning: {w}");
            }
            if let Some(p) = period {
                if !(p.is_finite() && (1e-6..=1.0).contains(&p)) {
                    return usage_error(&format!("--period {p}: must be in [1e-6, 1] s"));
                }
                cfg.cycle.period_s = p;
            }
            if let Some(n) = delay {
                if n > 100 {
                    return usage_error(&format!("--delay {n}: must be in [0, 100] samples"));
                }
                cfg.cycle.delay_samples = n;
            }
            let applied = match &scenario {
                Some(p) => match load_scenario(&cfg, p) {
                    Ok(a) => Some(a),
                    Err(code) => return code,
                },
                None => None,
            };
            check_config(&cfg, Some(&file), applied.as_ref())
        }
        Command::Campaign(a) => crate::campaign::command(&a),
        Command::Config { action } => match action {
            ConfigAction::PrintDefault => crate::config_tool::print_default(),
            ConfigAction::Diff { file } => crate::config_tool::diff(&file),
            ConfigAction::Migrate { file, write } => crate::config_tool::migrate(&file, write),
        },
    }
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
