//! The systemd readiness/watchdog protocol (`sd_notify(3)`) spoken directly
//! over the `NOTIFY_SOCKET` datagram socket, without linking libsystemd.
//!
//! The service manager passes `NOTIFY_SOCKET` (a filesystem path, or an
//! abstract socket name written with a leading `@`) and, with `WatchdogSec=`,
//! `WATCHDOG_USEC` and `WATCHDOG_PID`. Every call here reports failure as an
//! [`io::Error`] and never panics: a soft-PLC must keep running when the
//! supervisor's socket goes away, it just loses the supervision.
//!
//! ```no_run
//! use shield_rt::SdNotify;
//!
//! // None when not started by systemd (a laptop, CI, a test).
//! if let Some(sd) = SdNotify::from_env() {
//!     let _ = sd.status("ports up, first cycle ran");
//!     let _ = sd.ready();
//!     if let Some(_every) = SdNotify::watchdog_ping_interval() {
//!         // a supervisor thread, every `_every`: check the cycle's
//!         // heartbeat, and only if it moved:
//!         let _ = sd.watchdog();
//!     }
//!     let _ = sd.stopping();
//! }
//! ```
//!
//! Not for the RT thread: `send` is a system call that may block briefly
//! and formats into a heap buffer for status texts. Call it from the
//! supervisor or the main thread.

use std::ffi::OsStr;
use std::io;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::path::Path;
use std::time::Duration;

/// The environment variable that carries the notification socket's address.
pub const NOTIFY_SOCKET_ENV: &str = "NOTIFY_SOCKET";
/// The environment variable with the watchdog timeout in microseconds.
pub const WATCHDOG_USEC_ENV: &str = "WATCHDOG_USEC";
/// The environment variable naming the process the watchdog applies to.
pub const WATCHDOG_PID_ENV: &str = "WATCHDOG_PID";

/// A connection-less handle on the service manager's notification socket.
#[derive(Debug)]
pub struct SdNotify {
    /// Unbound datagram socket the messages leave through.
    socket: UnixDatagram,
    /// Where they go (filesystem or abstract address).
    addr: SocketAddr,
    /// The address as given, for messages.
    label: String,
}

impl SdNotify {
    /// The notifier systemd asked for through `NOTIFY_SOCKET`, or `None` when
    /// the variable is unset or empty (not started by systemd), names an
    /// address this module does not speak (e.g. `vsock:`), or the socket
    /// cannot be created. Use [`SdNotify::try_from_env`] to see why.
    pub fn from_env() -> Option<SdNotify> {
        Self::try_from_env().ok().flatten()
    }

    /// Like [`SdNotify::from_env`] but tells apart "not under systemd"
    /// (`Ok(None)`) from "asked for, but unusable" (`Err`).
    pub fn try_from_env() -> io::Result<Option<SdNotify>> {
        match std::env::var_os(NOTIFY_SOCKET_ENV) {
            None => Ok(None),
            Some(v) if v.is_empty() => Ok(None),
            Some(v) => Self::new(v).map(Some),
        }
    }

    /// A notifier for an explicit address in `NOTIFY_SOCKET` syntax: an
    /// absolute filesystem path, or `@name` for an abstract socket. Used by
    /// [`SdNotify::from_env`] and by tests, which must not mutate the
    /// process environment.
    pub fn new(address: impl AsRef<OsStr>) -> io::Result<SdNotify> {
        let raw = address.as_ref();
        let bytes = raw.as_bytes();
        let label = raw.to_string_lossy().into_owned();
        let addr = match bytes.first() {
            Some(b'@') => SocketAddr::from_abstract_name(&bytes[1..])?,
            Some(b'/') => SocketAddr::from_pathname(Path::new(raw))?,
            _ => {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidInput,
                    format!(
                        "{NOTIFY_SOCKET_ENV}={label:?}: expected an absolute path or '@abstract-name'"
                    ),
                ));
            }
        };
        let socket = UnixDatagram::unbound()?;
        Ok(SdNotify {
            socket,
            addr,
            label,
        })
    }

    /// The address messages go to, as given (`/run/...` or `@name`).
    pub fn address(&self) -> &str {
        &self.label
    }

    /// Send raw newline-separated `KEY=VALUE` assignments in one datagram.
    pub fn send(&self, message: &str) -> io::Result<()> {
        if message.is_empty() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "sd_notify: empty message",
            ));
        }
        let sent = self
            .socket
            .send_to_addr(message.as_bytes(), &self.addr)
            .map_err(|e| io::Error::new(e.kind(), format!("sd_notify to {}: {e}", self.label)))?;
        if sent != message.len() {
            return Err(io::Error::new(
                io::ErrorKind::WriteZero,
                format!(
                    "sd_notify to {}: sent {sent} of {} bytes",
                    self.label,
                    message.len()
                ),
            ));
        }
        Ok(())
    }

    /// `READY=1`: start-up finished (with `Type=notify` systemd starts the
    /// units ordered after this one only now).
    pub fn ready(&self) -> io::Result<()> {
        self.send("READY=1")
    }

    /// `WATCHDOG=1`: keep-alive; must arrive at least every `WATCHDOG_USEC`.
    pub fn watchdog(&self) -> io::Result<()> {
        self.send("WATCHDOG=1")
    }

    /// `STOPPING=1`: shutdown began (the thrust is going to its safe state).
    pub fn stopping(&self) -> io::Result<()> {
        self.send("STOPPING=1")
    }

    /// `STATUS=text`, shown by `systemctl status`. Newlines in `text` become
    /// spaces so a status can never smuggle in another assignment.
    pub fn status(&self, text: &str) -> io::Result<()> {
        let mut msg = String::with_capacity(7 + text.len());
        msg.push_str("STATUS=");
        msg.extend(text.chars().map(|c| if c == '\n' { ' ' } else { c }));
        self.send(&msg)
    }

    /// The watchdog timeout systemd enforces on this process (`WatchdogSec=`),
    /// or `None` when none is set, it is malformed or zero, or
    /// `WATCHDOG_PID` names another process (the variables were inherited).
    pub fn watchdog_interval() -> Option<Duration> {
        let usec = std::env::var(WATCHDOG_USEC_ENV).ok();
        let pid = std::env::var(WATCHDOG_PID_ENV).ok();
        watchdog_interval_from(usec.as_deref(), pid.as_deref(), std::process::id())
    }

    /// How often to send `WATCHDOG=1`: half the timeout, as `sd_watchdog_enabled(3)`
    /// recommends, so one late ping does not trip the watchdog.
    pub fn watchdog_ping_interval() -> Option<Duration> {
        Self::watchdog_interval().map(|t| t / 2)
    }
}

/// The pure part of [`SdNotify::watchdog_interval`]: `usec` and `pid` are the
/// values of `WATCHDOG_USEC` and `WATCHDOG_PID`, `our_pid` this process's id.
pub fn watchdog_interval_from(
    usec: Option<&str>,
    pid: Option<&str>,
    our_pid: u32,
) -> Option<Duration> {
    if let Some(pid) = pid {
        match pid.trim().parse::<u32>() {
            Ok(p) if p == our_pid => {}
            _ => return None,
        }
    }
    match usec?.trim().parse::<u64>() {
        Ok(0) | Err(_) => None,
        Ok(us) => Some(Duration::from_micros(us)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;
    use std::sync::atomic::{AtomicU32, Ordering};

    static SEQ: AtomicU32 = AtomicU32::new(0);

    fn unique(tag: &str) -> String {
        format!(
            "shield-rt-notify-{}-{}-{tag}",
            std::process::id(),
            SEQ.fetch_add(1, Ordering::Relaxed)
        )
    }

    /// A bound receiver standing in for systemd, in its own temp dir.
    struct Fake {
        dir: PathBuf,
        path: PathBuf,
        rx: UnixDatagram,
    }

    impl Fake {
        fn new() -> Fake {
            let dir = std::env::temp_dir().join(unique("dir"));
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join("notify.sock");
            let rx = UnixDatagram::bind(&path).unwrap();
            rx.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            Fake { dir, path, rx }
        }

        fn recv(&self) -> String {
            let mut buf = [0u8; 4096];
            let n = self.rx.recv(&mut buf).unwrap();
            String::from_utf8(buf[..n].to_vec()).unwrap()
        }
    }

    impl Drop for Fake {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    #[test]
    fn path_socket_receives_each_message() {
        let fake = Fake::new();
        let sd = SdNotify::new(&fake.path).unwrap();
        assert_eq!(sd.address(), fake.path.to_str().unwrap());
        sd.ready().unwrap();
        assert_eq!(fake.recv(), "READY=1");
        sd.watchdog().unwrap();
        assert_eq!(fake.recv(), "WATCHDOG=1");
        sd.status("cycle 1 kHz, safe").unwrap();
        assert_eq!(fake.recv(), "STATUS=cycle 1 kHz, safe");
        sd.stopping().unwrap();
        assert_eq!(fake.recv(), "STOPPING=1");
        sd.send("READY=1\nSTATUS=x").unwrap();
        assert_eq!(fake.recv(), "READY=1\nSTATUS=x");
    }

    #[test]
    fn status_cannot_inject_assignments() {
        let fake = Fake::new();
        let sd = SdNotify::new(&fake.path).unwrap();
        sd.status("ok\nREADY=1").unwrap();
        assert_eq!(fake.recv(), "STATUS=ok READY=1");
    }

    #[test]
    fn abstract_socket_receives() {
        let name = unique("abs");
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let rx = UnixDatagram::bind_addr(&addr).unwrap();
        rx.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let sd = SdNotify::new(format!("@{name}")).unwrap();
        sd.ready().unwrap();
        let mut buf = [0u8; 64];
        let n = rx.recv(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"READY=1");
    }

    #[test]
    fn missing_receiver_is_an_error_not_a_panic() {
        let dir = std::env::temp_dir().join(unique("gone"));
        let sd = SdNotify::new(dir.join("nobody.sock")).unwrap();
        let err = sd.ready().unwrap_err();
        assert!(err.to_string().contains("nobody.sock"), "{err}");
        assert!(sd.send("").is_err());
    }

    #[test]
    fn unsupported_addresses_are_rejected() {
        for bad in ["", "relative/path", "vsock:2:1234"] {
            let err = SdNotify::new(bad).unwrap_err();
            assert_eq!(err.kind(), io::ErrorKind::InvalidInput, "{bad:?}");
        }
        // Longer than sun_path.
        let long = format!("/{}", "x".repeat(200));
        assert!(SdNotify::new(long).is_err());
    }

    #[test]
    fn watchdog_interval_parsing() {
        let me = 4242;
        assert_eq!(
            watchdog_interval_from(Some("1000000"), None, me),
            Some(Duration::from_secs(1))
        );
        assert_eq!(
            watchdog_interval_from(Some("500000"), Some("4242"), me),
            Some(Duration::from_millis(500))
        );
        // Inherited from a parent: not ours.
        assert_eq!(watchdog_interval_from(Some("500000"), Some("1"), me), None);
        assert_eq!(watchdog_interval_from(Some("500000"), Some("x"), me), None);
        assert_eq!(watchdog_interval_from(None, Some("4242"), me), None);
        assert_eq!(watchdog_interval_from(Some("0"), None, me), None);
        assert_eq!(watchdog_interval_from(Some("-5"), None, me), None);
        assert_eq!(watchdog_interval_from(Some("soon"), None, me), None);
    }
}
