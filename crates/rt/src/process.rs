//! The process conventions every binary of the stack shares: exit codes and
//! the logging set-up. Here, beside [`crate::notify::SdNotify`], because
//! both are how a process presents itself to systemd and to an operator
//! (journald picks JSON lines, a terminal gets text).

/// Exit code for bad configuration or usage (also a refused connection
/// whose link parameters disagree: the files are wrong, not the machine).
pub const EXIT_CONFIG: u8 = 2;
/// Exit code for a runtime failure.
pub const EXIT_RUNTIME: u8 = 1;

/// tracing to stderr: under systemd (journald sets `JOURNAL_STREAM`) JSON
/// lines, each prefixed with its syslog priority (`<3>` error, `<4>` warn,
/// `<6>` info, `<7>` debug and trace), which journald strips and stores as
/// the entry's PRIORITY, so `journalctl -p warning` finds the warnings;
/// readable text elsewhere, colours only on a terminal. The filter comes
/// from `RUST_LOG` (default `info`). A second call is a no-op (tests start
/// several entry points in one process).
pub fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = if std::env::var_os("JOURNAL_STREAM").is_some() {
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(JournalStderr)
            .with_ansi(false)
            .json()
            .with_current_span(false)
            .try_init()
    } else {
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_ansi(ansi)
            .try_init()
    };
}

/// The syslog priority prefix journald reads at the start of a stderr line
/// (sd-daemon(3)): `<3>` error, `<4>` warning, `<6>` info, `<7>` debug.
pub fn syslog_prefix(level: tracing::Level) -> &'static str {
    match level {
        tracing::Level::ERROR => "<3>",
        tracing::Level::WARN => "<4>",
        tracing::Level::INFO => "<6>",
        tracing::Level::DEBUG | tracing::Level::TRACE => "<7>",
    }
}

/// stderr for journald: each event's line starts with its priority.
struct JournalStderr;

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for JournalStderr {
    type Writer = Prefixed<std::io::Stderr>;

    fn make_writer(&'a self) -> Self::Writer {
        Prefixed::new(std::io::stderr(), syslog_prefix(tracing::Level::INFO))
    }

    fn make_writer_for(&'a self, meta: &tracing::Metadata<'_>) -> Self::Writer {
        Prefixed::new(std::io::stderr(), syslog_prefix(*meta.level()))
    }
}

/// A writer that puts `prefix` before the first byte written through it
/// (the fmt layer writes one formatted event per writer).
#[derive(Debug)]
pub struct Prefixed<W: std::io::Write> {
    inner: W,
    prefix: &'static str,
    started: bool,
}

impl<W: std::io::Write> Prefixed<W> {
    /// `inner` with `prefix` before the event.
    pub fn new(inner: W, prefix: &'static str) -> Self {
        Self {
            inner,
            prefix,
            started: false,
        }
    }
}

impl<W: std::io::Write> std::io::Write for Prefixed<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if !self.started && !buf.is_empty() {
            // One buffer, so the prefix and the event reach the pipe together.
            let mut line = Vec::with_capacity(self.prefix.len() + buf.len());
            line.extend_from_slice(self.prefix.as_bytes());
            line.extend_from_slice(buf);
            self.inner.write_all(&line)?;
            self.started = true;
            return Ok(buf.len());
        }
        self.inner.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn each_level_gets_its_syslog_priority_once_per_event() {
        assert_eq!(syslog_prefix(tracing::Level::ERROR), "<3>");
        assert_eq!(syslog_prefix(tracing::Level::WARN), "<4>");
        assert_eq!(syslog_prefix(tracing::Level::INFO), "<6>");
        assert_eq!(syslog_prefix(tracing::Level::TRACE), "<7>");
        let mut w = Prefixed::new(Vec::new(), "<4>");
        w.write_all(b"{\"level\":\"WARN\"").unwrap();
        w.write_all(b"}\n").unwrap();
        assert_eq!(w.inner, b"<4>{\"level\":\"WARN\"}\n");
    }
}
