//! Command line, logging, signals and exit codes of the `plant-emulator` binary.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use clap::{Parser, ValueEnum};
use shield_config::EmulatorMode;
use shield_plant_link::{RunError as LinkRunError, SettingsError};
use shield_scenario::Scenario;
use tracing::{error, info};

use crate::config::{Config, apply_scenario};
use crate::runtime::{RunError, RunOptions, mode_name, plant_end_settings, run};

pub use shield_rt::{EXIT_CONFIG, EXIT_RUNTIME};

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
    about = "The shield thrust plant behind the shield-protocol link (lockstep or free-running)",
    after_help = "A scenario (--scenario) drives the plant's part of a scenario file live: \
[load] (the earth pressure F(t), on plant time: t = 0 at the first published sample; in \
lockstep the controller's deadline clock from its first command), [mass] and [sensors] \
(noise, quantisation, seed; delay_samples > 0 is refused). [start], [reference], [model], \
[timing] and duration_s are the controller's (shield-workbench simulate / check-config \
--scenario) and are logged as ignored."
)]
struct Cli {
    /// Configuration file (default: the embedded 1 kHz profile).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Scenario file overlaid on the configuration: its [load], [mass] and [sensors].
    #[arg(long, value_name = "PATH")]
    scenario: Option<PathBuf>,
    /// Pacing mode (default: emulator.mode of the configuration).
    #[arg(long, value_enum)]
    mode: Option<ModeArg>,
    /// Exit after this many seconds of run time (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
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
    let cfg = match &cli.scenario {
        None => cfg,
        Some(p) => match Scenario::load(p)
            .and_then(|s| apply_scenario(&cfg, &s, &p.display().to_string()))
        {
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
    let resolved = match shield_protocol::resolve_node_config(&cfg.ipc_prefix, &cfg.ipc_root_dir) {
        Ok(r) => r,
        Err(e) => return config_error(e),
    };
    let (tag, tag_source, iox) = (resolved.tag, resolved.tag_source, resolved.config);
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

    shield_rt::init_logging();
    if let Some(w) = &cfg.migration_warning {
        tracing::warn!("{w}");
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(sig, Arc::clone(&stop)) {
            error!("cannot install the handler for signal {sig}: {e}");
            return ExitCode::from(EXIT_RUNTIME);
        }
    }

    info!(
        "plant emulator {}: mode {}, prefix tag {tag:?} (from {tag_source}), iceoryx2 root {}, config {}, period {} s, command timeout {} s, safe thrust {} N, sensors ({}): noise x1 {} m / x2 {} m/s, x1 quantisation {} m, noise seed {}; {}",
        env!("CARGO_PKG_VERSION"),
        mode_name(mode),
        iox.global.root_path(),
        cfg.source,
        cfg.link.period_s,
        cfg.emulator.command_timeout_s,
        cfg.emulator.safe_thrust_n,
        cfg.sensor_source(),
        cfg.emulator.noise_x1_m,
        cfg.emulator.noise_x2_mps,
        cfg.emulator.quantization_x1_m,
        cfg.emulator.noise_seed,
        cfg.load_description(),
    );
    if let Some(sc) = &cfg.scenario {
        for note in &sc.ignored {
            info!("scenario {}: ignored by the emulator: {note}", sc.file);
        }
    }
    let opts = RunOptions {
        mode,
        duration_s: cli.duration,
    };
    // The connect check is plant-link's (PlantEndSettings::link): a controller whose
    // period, P_max, V_max, machine id or schema differ from ours is refused before
    // its commands are read again (the run stops, the process exits 2).
    let result = run(&cfg, end_settings, &iox, &opts, &stop);
    if let Err(RunError::Link(LinkRunError::LinkParams(m))) = &result {
        error!("{m}");
        eprintln!("error: {}: {m}", cfg.source);
        return ExitCode::from(EXIT_CONFIG);
    }
    match result {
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
        let c = Cli::try_parse_from([
            "plant-emulator",
            "--config",
            "c.toml",
            "--scenario",
            "s.toml",
        ])
        .unwrap();
        assert_eq!(c.scenario, Some(PathBuf::from("s.toml")));
        assert_eq!(c.config, Some(PathBuf::from("c.toml")));
    }
}
