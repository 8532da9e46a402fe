//! Who is asking: the users file as the bridge sees it (re-read when it changes on disk),
//! login sessions (256-bit random tokens, kept only as their SHA-256, with a lifetime) and
//! the limiter of failed logins per user and per source address.

use std::collections::HashMap;
use std::net::IpAddr;
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant, SystemTime};

use crate::users::{Role, Users, UsersError, hex, random_bytes, sha256_hex};

/// Failed logins allowed per user within [`FAILURE_WINDOW`].
pub const MAX_FAILURES: u32 = 5;
/// Failed logins allowed per source address within [`FAILURE_WINDOW`] (higher: several
/// operators may share a control-room terminal).
pub const MAX_FAILURES_PER_ADDR: u32 = 20;
/// The window of [`MAX_FAILURES`]; a locked user or address is free again after it.
pub const FAILURE_WINDOW: Duration = Duration::from_secs(60);
/// Sessions held at most (oldest dropped first beyond it).
pub const MAX_SESSIONS: usize = 10_000;

/// An authenticated caller.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// Account name.
    pub user: String,
    /// Its role now (from the users file as it is).
    pub role: Role,
}

/// The users file, re-read when its modification time or size changes.
#[derive(Debug)]
pub struct UserStore {
    path: PathBuf,
    cached: Mutex<(Option<(SystemTime, u64)>, Users)>,
}

impl UserStore {
    /// The store for `path` (read on first use).
    pub fn new(path: PathBuf) -> Result<UserStore, UsersError> {
        let users = Users::load(&path)?;
        let stamp = stamp(&path);
        Ok(UserStore {
            path,
            cached: Mutex::new((stamp, users)),
        })
    }

    /// The file's path.
    #[must_use]
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// The accounts as the file holds them now. A file that became unreadable or invalid
    /// keeps the last good content (logged once per change).
    pub fn current(&self) -> Users {
        let mut g = self.cached.lock().unwrap_or_else(PoisonError::into_inner);
        let now = stamp(&self.path);
        if now != g.0 {
            match Users::load(&self.path) {
                Ok(u) => {
                    tracing::info!(
                        "users file {} re-read: {} account(s)",
                        self.path.display(),
                        u.users.len()
                    );
                    g.1 = u;
                }
                Err(e) => tracing::error!("users file not re-read, keeping the last one: {e}"),
            }
            g.0 = now;
        }
        g.1.clone()
    }
}

fn stamp(path: &std::path::Path) -> Option<(SystemTime, u64)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.modified().ok()?, m.len()))
}

#[derive(Debug)]
struct Session {
    user: String,
    expires: Instant,
}

/// Login sessions, keyed by the SHA-256 of the token.
#[derive(Debug)]
pub struct Sessions {
    ttl: Duration,
    map: Mutex<HashMap<String, Session>>,
}

impl Sessions {
    /// Sessions living `ttl`.
    #[must_use]
    pub fn new(ttl: Duration) -> Sessions {
        Sessions {
            ttl,
            map: Mutex::new(HashMap::new()),
        }
    }

    /// Lifetime of a session.
    #[must_use]
    pub fn ttl(&self) -> Duration {
        self.ttl
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<String, Session>> {
        self.map.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// A new session for `user`; returns its token (64 hex characters = 256 bits).
    pub fn create(&self, user: &str, now: Instant) -> Result<String, UsersError> {
        let token = hex(&random_bytes::<32>()?);
        let mut m = self.lock();
        m.retain(|_, s| s.expires > now);
        if m.len() >= MAX_SESSIONS
            && let Some(oldest) = m
                .iter()
                .min_by_key(|(_, s)| s.expires)
                .map(|(k, _)| k.clone())
        {
            m.remove(&oldest);
        }
        m.insert(
            sha256_hex(&token),
            Session {
                user: user.to_owned(),
                expires: now + self.ttl,
            },
        );
        Ok(token)
    }

    /// The user of a live session.
    #[must_use]
    pub fn user_of(&self, token: &str, now: Instant) -> Option<String> {
        let key = sha256_hex(token);
        let mut m = self.lock();
        match m.get(&key) {
            Some(s) if s.expires > now => Some(s.user.clone()),
            Some(_) => {
                m.remove(&key);
                None
            }
            None => None,
        }
    }

    /// Ends a session; true if it existed.
    pub fn remove(&self, token: &str) -> bool {
        self.lock().remove(&sha256_hex(token)).is_some()
    }
}

/// Failed logins per key (a user name or a source address) in a fixed window.
#[derive(Debug)]
pub struct FailureLimiter {
    max: u32,
    map: Mutex<HashMap<String, (u32, Instant)>>,
}

/// The key of a source address in the limiter.
#[must_use]
pub fn addr_key(ip: IpAddr) -> String {
    format!("addr:{ip}")
}

/// The key of a user name in the limiter.
#[must_use]
pub fn user_key(name: &str) -> String {
    format!("user:{name}")
}

impl FailureLimiter {
    /// A limiter allowing `max` failures per key within [`FAILURE_WINDOW`].
    #[must_use]
    pub fn new(max: u32) -> FailureLimiter {
        FailureLimiter {
            max,
            map: Mutex::new(HashMap::new()),
        }
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<String, (u32, Instant)>> {
        self.map.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Is `key` locked out now (too many failures in the window)?
    #[must_use]
    pub fn locked(&self, key: &str, now: Instant) -> bool {
        self.lock()
            .get(key)
            .is_some_and(|(n, since)| *n >= self.max && now.duration_since(*since) < FAILURE_WINDOW)
    }

    /// Counts a failure of `key`.
    pub fn fail(&self, key: &str, now: Instant) {
        let mut m = self.lock();
        if m.len() > 100_000 {
            m.retain(|_, (_, since)| now.duration_since(*since) < FAILURE_WINDOW);
        }
        let e = m.entry(key.to_owned()).or_insert((0, now));
        if now.duration_since(e.1) >= FAILURE_WINDOW {
            *e = (0, now);
        }
        e.0 += 1;
    }

    /// Forgets the failures of `key` (after a good login).
    pub fn clear(&self, key: &str) {
        self.lock().remove(key);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sessions_expire_and_end() {
        let s = Sessions::new(Duration::from_secs(10));
        let t0 = Instant::now();
        let tok = s.create("alice", t0).unwrap();
        assert_eq!(tok.len(), 64);
        assert_eq!(s.user_of(&tok, t0).as_deref(), Some("alice"));
        assert_eq!(s.user_of(&tok, t0 + Duration::from_secs(11)), None);
        // Expired sessions are gone for good.
        assert_eq!(s.user_of(&tok, t0), None);
        let tok = s.create("alice", t0).unwrap();
        assert!(s.remove(&tok));
        assert_eq!(s.user_of(&tok, t0), None);
        assert_ne!(
            s.create("a", t0).unwrap(),
            s.create("a", t0).unwrap(),
            "fresh tokens"
        );
    }

    #[test]
    fn failures_lock_for_the_window() {
        let l = FailureLimiter::new(MAX_FAILURES);
        let t0 = Instant::now();
        for i in 0..MAX_FAILURES {
            assert!(!l.locked("user:a", t0), "after {i}");
            l.fail("user:a", t0);
        }
        assert!(l.locked("user:a", t0));
        assert!(!l.locked("user:b", t0));
        assert!(!l.locked("user:a", t0 + FAILURE_WINDOW));
        l.clear("user:a");
        assert!(!l.locked("user:a", t0));
    }
}
