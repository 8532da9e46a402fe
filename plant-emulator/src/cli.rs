//! Command line, logging, signals and exit codes of the `plant-emulator` binary.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use clap::{Parser, ValueEnum};
use shield_config::{Config, EmulatorMode};
use shield_plant_link::SettingsError;
use shield_protocol::{DEFAULT_PREFIX_TAG, SHIELD_IPC_PREFIX, node_config_with_prefix};
use tracing::{error, info};

use crate::runtime::{RunOptions, mode_name, plant_end_settings, run};

/// Exit code for bad configuration or usage.
pub const EXIT_CONFIG: u8 = 2;
/// Exit code for a runtime failure.
pub const EXIT_RUNTIME: u8 = 1;

/// Pacing modes as on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ModeArg {
    /// Wait for each command, integrate one period, publish.
    Lockstep,
    /// Own absolute-deadline clock at the cycle period.
    FreeRunning,
}

impl From<ModeArg> for EmulatorMode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Lockstep => EmulatorMode::Lockstep,
            ModeArg::FreeRunning => EmulatorMode::FreeRunning,
        }
    }
}

#[derive(Debug, Parser)]
#[command(
    name = "plant-emulator",
    version,
    about = "The shield thrust plant behind the shield-protocol link (lockstep or free-running)"
)]
struct Cli {
    /// Configuration file (default: the embedded 1 kHz profile).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Pacing mode (default: emulator.mode of the configuration).
    #[arg(long, value_enum)]
    mode: Option<ModeArg>,
    /// Exit after this many seconds of run time (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
}

/// The IPC prefix tag and where it came from: a non-empty `SHIELD_IPC_PREFIX`, else a
/// non-empty `ipc.prefix` of the config, else the protocol's default tag.
#[must_use]
pub fn resolve_prefix_tag(env: Option<&str>, config_prefix: &str) -> (String, &'static str) {
    match env {
        Some(v) if !v.is_empty() => (v.to_owned(), SHIELD_IPC_PREFIX),
        _ if !config_prefix.is_empty() => (config_prefix.to_owned(), "ipc.prefix"),
        _ => (DEFAULT_PREFIX_TAG.to_owned(), "default"),
    }
}

/// tracing to stderr with an env filter (default `info`); JSON lines under systemd.
fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        builder.json().init();
    } else {
        builder.init();
    }
}

fn config_error(msg: impl std::fmt::Display) -> ExitCode {
    eprintln!("error: {msg}");
    ExitCode::from(EXIT_CONFIG)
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
    let cfg = match &cli.config {
        None => Config::embedded_default(),
        Some(p) => match Config::load(p) {
            Ok(c) => c,
            Err(e) => return config_error(e),
        },
    };
    if let Some(d) = cli.duration
        && !(d.is_finite() && d > 0.0)
    {
        return config_error(format!(
            "--duration {d}: must be a finite number of seconds > 0"
        ));
    }
    let env = std::env::var(SHIELD_IPC_PREFIX).ok();
    let (tag, tag_source) = resolve_prefix_tag(env.as_deref(), &cfg.ipc_prefix);
    let iox = match node_config_with_prefix(&tag) {
        Ok(c) => c,
        Err(e) => return config_error(format!("IPC prefix {tag:?} (from {tag_source}): {e}")),
    };
    let mode = cli.mode.map_or(cfg.emulator.mode, EmulatorMode::from);
    let end_settings = match plant_end_settings(&cfg, mode) {
        Ok(s) => s,
        Err(e) => {
            let key = match e {
                SettingsError::PMax(_) => "actuator.p_max_n",
                SettingsError::Timeout(_) => "emulator.command_timeout_s",
                SettingsError::SafeThrust { .. } => "emulator.safe_thrust_n",
            };
            return config_error(format!("{}: {key}: {e}", cfg.source));
        }
    };

    init_logging();
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(sig, Arc::clone(&stop)) {
            error!("cannot install the handler for signal {sig}: {e}");
            return ExitCode::from(EXIT_RUNTIME);
        }
    }

    info!(
        "plant emulator {}: mode {}, prefix tag {tag:?} (from {tag_source}), config {}, period {} s, command timeout {} s, safe thrust {} N, noise x1 {} m / x2 {} m/s, x1 quantisation {} m",
        env!("CARGO_PKG_VERSION"),
        mode_name(mode),
        cfg.source,
        cfg.cycle.period_s,
        cfg.emulator.command_timeout_s,
        cfg.emulator.safe_thrust_n,
        cfg.emulator.noise_x1_m,
        cfg.emulator.noise_x2_mps,
        cfg.emulator.quantization_x1_m,
    );
    let opts = RunOptions {
        mode,
        duration_s: cli.duration,
    };
    match run(&cfg, end_settings, &iox, &opts, &stop) {
        Ok(s) => {
            info!(
                "stopped: {} measurements published, {} commands applied, {} rejected, {} safe-behaviour entries, {} overruns, {} skipped periods, {} send errors",
                s.measurements,
                s.commands_applied,
                s.commands_rejected,
                s.safe_entries,
                s.overruns,
                s.skipped_periods,
                s.send_errors
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            error!("{e}");
            ExitCode::from(EXIT_RUNTIME)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefix_tag_precedence() {
        assert_eq!(
            resolve_prefix_tag(Some("a"), "b"),
            ("a".into(), SHIELD_IPC_PREFIX)
        );
        assert_eq!(
            resolve_prefix_tag(Some(""), "b"),
            ("b".into(), "ipc.prefix")
        );
        assert_eq!(resolve_prefix_tag(None, "b"), ("b".into(), "ipc.prefix"));
        assert_eq!(
            resolve_prefix_tag(None, ""),
            (DEFAULT_PREFIX_TAG.into(), "default")
        );
    }

    #[test]
    fn cli_parses() {
        let c = Cli::try_parse_from([
            "plant-emulator",
            "--mode",
            "free-running",
            "--duration",
            "2.5",
        ])
        .unwrap();
        assert_eq!(c.mode, Some(ModeArg::FreeRunning));
        assert_eq!(c.duration, Some(2.5));
        assert!(Cli::try_parse_from(["plant-emulator", "--mode", "fast"]).is_err());
    }
}
