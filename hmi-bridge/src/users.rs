//! The operator accounts: the users file (TOML), its roles, argon2id password hashes and
//! the SHA-256 of long-lived API tokens. Nothing here keeps a password or a token in clear.
//!
//! The file is written by `hmi-bridge user ...` only, always atomically (a temporary file
//! in the same directory, mode 0640, fsync, rename), so a running bridge that re-reads it
//! never sees half a file.

use std::fmt;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// What an account may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Reads the HMI; no command.
    Viewer,
    /// Hold, resume, acknowledge, set velocity.
    Operator,
    /// Everything an operator may. No HMI command is engineering-only today; the role
    /// exists so that engineering functions (parameters, recordings) can be given to it
    /// without re-issuing accounts.
    Engineer,
}

impl Role {
    /// The name used in the file, the CLI, the audit log and the API.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Operator => "operator",
            Role::Engineer => "engineer",
        }
    }

    /// Parses a role name.
    #[must_use]
    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "viewer" => Some(Role::Viewer),
            "operator" => Some(Role::Operator),
            "engineer" => Some(Role::Engineer),
            _ => None,
        }
    }

    /// May send the operator commands (hold, resume, acknowledge, set velocity).
    #[must_use]
    pub const fn may_command(self) -> bool {
        matches!(self, Role::Operator | Role::Engineer)
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A long-lived API token, kept as the SHA-256 of the token.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ApiToken {
    /// Short public id (the first characters after the prefix), to name it in lists.
    pub id: String,
    /// Lower-case hex SHA-256 of the whole token.
    pub sha256: String,
    /// Creation time [s since the Unix epoch].
    pub created_unix_s: u64,
}

/// One account.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct User {
    /// Login name.
    pub name: String,
    /// What the account may do.
    pub role: Role,
    /// argon2id PHC string of the password.
    pub password_hash: String,
    /// API tokens of this account.
    #[serde(default, rename = "api_token", skip_serializing_if = "Vec::is_empty")]
    pub api_tokens: Vec<ApiToken>,
}

impl fmt::Debug for User {
    /// Never prints the hash.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("User")
            .field("name", &self.name)
            .field("role", &self.role)
            .field("api_tokens", &self.api_tokens.len())
            .finish_non_exhaustive()
    }
}

/// The users file's content.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Users {
    /// The accounts, in the order they were added.
    #[serde(default, rename = "user")]
    pub users: Vec<User>,
}

/// What went wrong with the users file or an account.
#[derive(Debug, thiserror::Error)]
pub enum UsersError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a valid users file.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A bad argument (name, password, duplicate, unknown user).
    #[error("{0}")]
    Usage(String),
    /// Hashing failed (the OS random generator or argon2).
    #[error("password hashing failed: {0}")]
    Hash(String),
}

/// Shortest password accepted [characters].
pub const MIN_PASSWORD_CHARS: usize = 8;
/// Prefix of API tokens (recognisable in a secret scanner).
pub const API_TOKEN_PREFIX: &str = "shk_";

/// A valid account name: 1 to 64 of `[A-Za-z0-9._-]`.
pub fn check_name(name: &str) -> Result<(), UsersError> {
    let ok = (1..=64).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if ok {
        Ok(())
    } else {
        Err(UsersError::Usage(format!(
            "user name {name:?}: must be 1 to 64 characters of [A-Za-z0-9._-]"
        )))
    }
}

/// A password long enough.
pub fn check_password(pw: &str) -> Result<(), UsersError> {
    if pw.chars().count() < MIN_PASSWORD_CHARS {
        return Err(UsersError::Usage(format!(
            "password: must be at least {MIN_PASSWORD_CHARS} characters"
        )));
    }
    Ok(())
}

/// `n` random bytes from the OS.
pub fn random_bytes<const N: usize>() -> Result<[u8; N], UsersError> {
    let mut b = [0u8; N];
    getrandom::fill(&mut b).map_err(|e| UsersError::Hash(e.to_string()))?;
    Ok(b)
}

/// Lower-case hex.
#[must_use]
pub fn hex(bytes: &[u8]) -> String {
    use fmt::Write as _;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(s, "{b:02x}");
    }
    s
}

/// Lower-case hex SHA-256 of `s`.
#[must_use]
pub fn sha256_hex(s: &str) -> String {
    hex(&Sha256::digest(s.as_bytes()))
}

/// argon2id PHC string of `password` with a fresh 16-byte salt.
pub fn hash_password(password: &str) -> Result<String, UsersError> {
    let salt = SaltString::encode_b64(&random_bytes::<16>()?)
        .map_err(|e| UsersError::Hash(e.to_string()))?;
    argon2::Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| UsersError::Hash(e.to_string()))
}

/// Does `password` match the PHC string `phc`? (false for a malformed string).
#[must_use]
pub fn verify_password(password: &str, phc: &str) -> bool {
    PasswordHash::new(phc).is_ok_and(|h| {
        argon2::Argon2::default()
            .verify_password(password.as_bytes(), &h)
            .is_ok()
    })
}

/// Compares in time independent of where the inputs differ (length may leak, content not).
#[must_use]
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let n = a.len().max(b.len());
    let mut diff = a.len() ^ b.len();
    for i in 0..n {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= usize::from(x ^ y);
    }
    std::hint::black_box(diff) == 0
}

impl Users {
    /// Reads the file; an absent file is no account.
    pub fn load(path: &Path) -> Result<Users, UsersError> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Users::default()),
            Err(source) => {
                return Err(UsersError::Io {
                    path: path.to_path_buf(),
                    source,
                });
            }
        };
        let users: Users = toml::from_str(&text).map_err(|e| UsersError::Format {
            path: path.to_path_buf(),
            message: e.message().to_owned(),
        })?;
        for (i, u) in users.users.iter().enumerate() {
            let bad = |message: String| UsersError::Format {
                path: path.to_path_buf(),
                message,
            };
            check_name(&u.name).map_err(|e| bad(e.to_string()))?;
            if users.users[..i].iter().any(|o| o.name == u.name) {
                return Err(bad(format!("user {:?} appears twice", u.name)));
            }
            if PasswordHash::new(&u.password_hash).is_err() {
                return Err(bad(format!(
                    "user {:?}: password_hash is not a PHC string",
                    u.name
                )));
            }
        }
        Ok(users)
    }

    /// Writes the file atomically with mode 0640.
    pub fn save(&self, path: &Path) -> Result<(), UsersError> {
        use std::os::unix::fs::OpenOptionsExt as _;
        let io = |source| UsersError::Io {
            path: path.to_path_buf(),
            source,
        };
        let text = toml::to_string(self).map_err(|e| UsersError::Format {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let file_name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "users.toml".into());
        let tmp = dir.join(format!(".{file_name}.tmp.{}", std::process::id()));
        let result = (|| {
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .mode(0o640)
                .open(&tmp)?;
            // The mode of create_new is masked by the umask; set it exactly.
            std::fs::set_permissions(&tmp, std::os::unix::fs::PermissionsExt::from_mode(0o640))?;
            // A rewrite keeps the owner and group (root:shield-plc as installed, so
            // the service can read it); best effort for a user who cannot chown.
            if let Ok(m) = std::fs::metadata(path) {
                use std::os::unix::fs::MetadataExt as _;
                let _ = std::os::unix::fs::fchown(&f, Some(m.uid()), Some(m.gid()));
            }
            f.write_all(
                b"# Operator accounts of hmi-bridge: managed with `hmi-bridge user ...`.\n",
            )?;
            f.write_all(text.as_bytes())?;
            f.sync_all()?;
            std::fs::rename(&tmp, path)?;
            // The rename is durable once the directory is.
            std::fs::File::open(&dir)?.sync_all()
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result.map_err(io)
    }

    /// The account named `name`.
    #[must_use]
    pub fn get(&self, name: &str) -> Option<&User> {
        self.users.iter().find(|u| u.name == name)
    }

    fn get_mut(&mut self, name: &str) -> Result<&mut User, UsersError> {
        self.users
            .iter_mut()
            .find(|u| u.name == name)
            .ok_or_else(|| UsersError::Usage(format!("no user {name:?}")))
    }

    /// Adds an account.
    pub fn add(&mut self, name: &str, role: Role, password: &str) -> Result<(), UsersError> {
        check_name(name)?;
        check_password(password)?;
        if self.get(name).is_some() {
            return Err(UsersError::Usage(format!(
                "user {name:?} exists (use `passwd` to change the password)"
            )));
        }
        self.users.push(User {
            name: name.to_owned(),
            role,
            password_hash: hash_password(password)?,
            api_tokens: Vec::new(),
        });
        Ok(())
    }

    /// Removes an account (its API tokens with it).
    pub fn remove(&mut self, name: &str) -> Result<(), UsersError> {
        let before = self.users.len();
        self.users.retain(|u| u.name != name);
        if self.users.len() == before {
            return Err(UsersError::Usage(format!("no user {name:?}")));
        }
        Ok(())
    }

    /// Sets a new password.
    pub fn passwd(&mut self, name: &str, password: &str) -> Result<(), UsersError> {
        check_password(password)?;
        let hash = hash_password(password)?;
        self.get_mut(name)?.password_hash = hash;
        Ok(())
    }

    /// Creates an API token for `name`; returns the token (shown once, stored as SHA-256).
    pub fn new_api_token(&mut self, name: &str, now_unix_s: u64) -> Result<String, UsersError> {
        let token = format!("{API_TOKEN_PREFIX}{}", hex(&random_bytes::<32>()?));
        let id = token[API_TOKEN_PREFIX.len()..API_TOKEN_PREFIX.len() + 8].to_owned();
        self.get_mut(name)?.api_tokens.push(ApiToken {
            id,
            sha256: sha256_hex(&token),
            created_unix_s: now_unix_s,
        });
        Ok(token)
    }

    /// The account holding API token `token`, if any.
    #[must_use]
    pub fn by_api_token(&self, token: &str) -> Option<&User> {
        if !token.starts_with(API_TOKEN_PREFIX) {
            return None;
        }
        let h = sha256_hex(token);
        // Every hash is compared, in constant time each: no early exit on a match.
        let mut found = None;
        for u in &self.users {
            for t in &u.api_tokens {
                if constant_time_eq(t.sha256.as_bytes(), h.as_bytes()) {
                    found = Some(u);
                }
            }
        }
        found
    }

    /// The `user list` table (never a hash).
    #[must_use]
    pub fn list(&self) -> String {
        use fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(s, "{:<24} {:<9} api tokens", "user", "role");
        for u in &self.users {
            let ids: Vec<&str> = u.api_tokens.iter().map(|t| t.id.as_str()).collect();
            let _ = writeln!(
                s,
                "{:<24} {:<9} {}",
                u.name,
                u.role.name(),
                if ids.is_empty() {
                    "-".to_owned()
                } else {
                    ids.join(",")
                }
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn add_verify_and_round_trip_through_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("users.toml");
        assert_eq!(Users::load(&path).unwrap(), Users::default());
        let mut u = Users::default();
        u.add("alice", Role::Operator, "correct horse").unwrap();
        assert!(u.add("alice", Role::Viewer, "another one").is_err());
        assert!(u.add("bad name", Role::Viewer, "long enough").is_err());
        assert!(u.add("bob", Role::Viewer, "short").is_err());
        let token = u.new_api_token("alice", 1).unwrap();
        u.save(&path).unwrap();
        let mode = std::os::unix::fs::PermissionsExt::mode(
            &std::fs::metadata(&path).unwrap().permissions(),
        );
        assert_eq!(mode & 0o777, 0o640);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("$argon2id$"), "{text}");
        assert!(!text.contains("correct horse"));
        assert!(!text.contains(&token));
        let back = Users::load(&path).unwrap();
        assert_eq!(back, u);
        let alice = back.get("alice").unwrap();
        assert!(verify_password("correct horse", &alice.password_hash));
        assert!(!verify_password("correct horsf", &alice.password_hash));
        assert_eq!(
            back.by_api_token(&token).map(|u| u.name.as_str()),
            Some("alice")
        );
        assert!(back.by_api_token(&format!("{token}0")).is_none());
        let listed = back.list();
        assert!(listed.contains("alice") && listed.contains("operator"));
        assert!(!listed.contains("argon2"), "{listed}");
        assert!(!format!("{alice:?}").contains("argon2"));
        // No temporary file is left behind.
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(left.len(), 1);
    }

    #[test]
    fn a_malformed_file_names_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("users.toml");
        std::fs::write(
            &path,
            "[[user]]\nname = \"a\"\nrole = \"operator\"\npassword_hash = \"plain\"\n",
        )
        .unwrap();
        let e = Users::load(&path).unwrap_err().to_string();
        assert!(e.contains("PHC"), "{e}");
        std::fs::write(&path, "[[user]]\nname = \"a\"\nrole = \"admin\"\n").unwrap();
        assert!(Users::load(&path).is_err());
    }

    #[test]
    fn roles() {
        assert!(!Role::Viewer.may_command());
        assert!(Role::Operator.may_command());
        assert!(Role::Engineer.may_command());
        for r in [Role::Viewer, Role::Operator, Role::Engineer] {
            assert_eq!(Role::parse(r.name()), Some(r));
        }
        assert_eq!(Role::parse("admin"), None);
    }
}
