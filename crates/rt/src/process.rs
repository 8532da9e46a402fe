//! The process conventions every binary of the stack shares: exit codes and
//! the logging set-up. Here, beside [`crate::notify::SdNotify`], because
//! both are how a process presents itself to systemd and to an operator
//! (journald picks JSON lines, a terminal gets text).

/// Exit code for bad configuration or usage (also a refused connection
/// whose link parameters disagree: the files are wrong, not the machine).
pub const EXIT_CONFIG: u8 = 2;
/// Exit code for a runtime failure.
pub const EXIT_RUNTIME: u8 = 1;

/// tracing to stderr: JSON lines under systemd (journald sets
/// `JOURNAL_STREAM`), readable text elsewhere, colours only on a terminal;
/// the filter comes from `RUST_LOG` (default `info`). A second call is a
/// no-op (tests start several entry points in one process).
pub fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
    let _ = if std::env::var_os("JOURNAL_STREAM").is_some() {
        builder.json().with_current_span(false).try_init()
    } else {
        builder.try_init()
    };
}
