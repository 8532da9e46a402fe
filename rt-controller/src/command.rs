//! What every command of the service and of the workbench does with its
//! arguments, defined once: load the configuration (or the embedded
//! default) and a scenario over it, check `--duration`, `--period`,
//! `--delay` and `--law`, and refuse a bad one with one line and exit 2.

use std::path::Path;
use std::process::ExitCode;

use shield_control::LawKind;
use shield_rt::EXIT_CONFIG;
use shield_scenario::Scenario;

use crate::config::Config;
use crate::scenario::{Applied, apply};

/// The workbench's binary: the offline commands, named where the service
/// refers to one (a moved command, the preflight's reproduce line).
pub const WORKBENCH: &str = "shield-workbench";

/// The command line of a binary, or the exit code after clap printed why
/// not (2 for a usage error, 0 for `--help` and `--version`).
pub fn parse<C: clap::Parser>() -> Result<C, ExitCode> {
    C::try_parse().map_err(|e| {
        let code = if e.use_stderr() { EXIT_CONFIG } else { 0 };
        let _ = e.print();
        ExitCode::from(code)
    })
}

/// `--law NAME`: the names of `law.kind` (one table, `shield_program::codes`).
pub fn law_arg(name: &str) -> Result<LawKind, shield_program::codes::UnknownLaw> {
    shield_program::codes::law_from_name(name)
}

/// One line on stderr and the exit code of a usage error.
pub fn usage_error(msg: &str) -> ExitCode {
    eprintln!("error: {msg}");
    ExitCode::from(EXIT_CONFIG)
}

/// `--duration D`: a finite number of seconds > 0.
pub fn check_duration(d: f64) -> Result<f64, ExitCode> {
    if d.is_finite() && d > 0.0 {
        Ok(d)
    } else {
        Err(usage_error(&format!(
            "--duration {d}: must be a finite number of seconds > 0"
        )))
    }
}

/// `--period P`: a controller period in [1e-6, 1] s.
pub fn check_period(p: f64) -> Result<f64, ExitCode> {
    if p.is_finite() && (1e-6..=1.0).contains(&p) {
        Ok(p)
    } else {
        Err(usage_error(&format!(
            "--period {p}: must be in [1e-6, 1] s"
        )))
    }
}

/// `--delay N`: a transport delay in [0, 100] samples.
pub fn check_delay(n: u32) -> Result<u32, ExitCode> {
    if n <= 100 {
        Ok(n)
    } else {
        Err(usage_error(&format!(
            "--delay {n}: must be in [0, 100] samples"
        )))
    }
}

/// A scenario file overlaid on `cfg`, or the exit code after printing why not.
pub fn load_scenario(cfg: &Config, path: &Path) -> Result<Applied, ExitCode> {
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
pub fn load(path: Option<&Path>, logged: bool) -> Result<Config, ExitCode> {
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

/// The offline commands print to stdout, often into a pipe (`| head`):
/// when the reader goes away they end quietly as any Unix filter does
/// (killed by SIGPIPE) instead of panicking on the failed write. Not for
/// `run`: the service must not die because its log reader did.
pub fn default_sigpipe() {
    // SAFETY: restoring the default disposition of SIGPIPE before any other
    // thread exists; no handler is installed.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
