//! Sub-commands. `hmi-bridge user ...`: the operator accounts on the command line.
//! Passwords come from stdin (`--password-stdin`, or whenever stdin is not a terminal) or
//! a prompt without echo; `list` never prints a hash; an API token is printed once and kept
//! as its SHA-256. `hmi-bridge fleet ...`: the fleet view ([`crate::mqtt::fleet_server`]).

use std::io::{BufRead as _, IsTerminal as _, Write as _};
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;

use crate::users::{Role, Users, UsersError};
use crate::{Config, EXIT_CONFIG, EXIT_RUNTIME};

/// Sub-commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Operator accounts in `hmi.users_file`.
    User {
        /// The users file (overrides `hmi.users_file` of the configuration).
        #[arg(long, value_name = "FILE", global = true)]
        users_file: Option<PathBuf>,
        /// What to do.
        #[command(subcommand)]
        action: UserAction,
    },
    /// The fleet view: every machine publishing Sparkplug B to a broker, on a web page
    /// and as JSON (`/api/fleet`); needs no controller.
    Fleet(crate::mqtt::fleet_server::FleetArgs),
}

/// `user` actions.
#[derive(Debug, Subcommand)]
pub enum UserAction {
    /// Add an account.
    Add {
        /// Login name (1 to 64 of [A-Za-z0-9._-]).
        name: String,
        /// viewer (read only), operator (hold, resume, acknowledge, set velocity) or
        /// engineer (everything an operator may).
        #[arg(long, value_parser = parse_role)]
        role: Role,
        /// Read the password from the first line of stdin (for scripts).
        #[arg(long)]
        password_stdin: bool,
    },
    /// Remove an account and its API tokens.
    Remove {
        /// Login name.
        name: String,
    },
    /// List the accounts (names, roles, API token ids; never a hash).
    List,
    /// Set a new password.
    Passwd {
        /// Login name.
        name: String,
        /// Read the password from the first line of stdin (for scripts).
        #[arg(long)]
        password_stdin: bool,
    },
    /// Create a long-lived API token for REST clients (printed once).
    Token {
        /// Login name.
        name: String,
    },
}

/// A `--role` that names no role.
#[derive(Debug, thiserror::Error)]
#[error("{0:?}: must be viewer, operator or engineer")]
struct UnknownRole(String);

fn parse_role(s: &str) -> Result<Role, UnknownRole> {
    Role::parse(s).ok_or_else(|| UnknownRole(s.to_owned()))
}

/// Runs a sub-command; exit 2 on a usage error, 1 on a file error.
#[must_use]
pub fn run(cmd: &Command, cfg: &Config) -> ExitCode {
    let (users_file, action) = match cmd {
        Command::User { users_file, action } => (users_file, action),
        Command::Fleet(args) => return crate::mqtt::fleet_server::run(args),
    };
    let path = users_file.clone().unwrap_or_else(|| cfg.users_file.clone());
    match user(action, &path) {
        Ok(out) => {
            print!("{out}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("hmi-bridge: {e}");
            ExitCode::from(match e {
                UsersError::Usage(_) | UsersError::Format { .. } => EXIT_CONFIG,
                UsersError::Io { .. } | UsersError::Hash(_) => EXIT_RUNTIME,
            })
        }
    }
}

fn user(action: &UserAction, path: &std::path::Path) -> Result<String, UsersError> {
    let mut users = Users::load(path)?;
    let out = match action {
        UserAction::List => return Ok(users.list()),
        UserAction::Add {
            name,
            role,
            password_stdin,
        } => {
            crate::users::check_name(name)?;
            if users.get(name).is_some() {
                return Err(UsersError::Usage(format!(
                    "user {name:?} exists (use `passwd` to change the password)"
                )));
            }
            let pw = read_password(*password_stdin, name)?;
            users.add(name, *role, &pw)?;
            format!("added {name} ({role}) to {}\n", path.display())
        }
        UserAction::Remove { name } => {
            users.remove(name)?;
            format!("removed {name} from {}\n", path.display())
        }
        UserAction::Passwd {
            name,
            password_stdin,
        } => {
            if users.get(name).is_none() {
                return Err(UsersError::Usage(format!("no user {name:?}")));
            }
            let pw = read_password(*password_stdin, name)?;
            users.passwd(name, &pw)?;
            format!("password of {name} changed in {}\n", path.display())
        }
        UserAction::Token { name } => {
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            let token = users.new_api_token(name, now)?;
            // Only the token on stdout, for scripts; the note on stderr.
            eprintln!(
                "API token for {name} (shown once; only its SHA-256 is kept in {}):",
                path.display()
            );
            format!("{token}\n")
        }
    };
    users.save(path)?;
    Ok(out)
}

/// The password: a line of stdin (`--password-stdin`, or stdin not a terminal), else a
/// prompt without echo, asked twice.
fn read_password(from_stdin: bool, name: &str) -> Result<String, UsersError> {
    let stdin = std::io::stdin();
    if from_stdin || !stdin.is_terminal() {
        let mut line = String::new();
        stdin
            .lock()
            .read_line(&mut line)
            .map_err(|e| UsersError::Usage(format!("password from stdin: {e}")))?;
        let pw = line.trim_end_matches(['\r', '\n']).to_owned();
        crate::users::check_password(&pw)?;
        return Ok(pw);
    }
    let first = prompt(&format!("password for {name}: "))?;
    crate::users::check_password(&first)?;
    let again = prompt("again: ")?;
    if first != again {
        return Err(UsersError::Usage("the passwords differ".into()));
    }
    Ok(first)
}

/// Reads a line from the terminal with echo off (restored afterwards).
fn prompt(text: &str) -> Result<String, UsersError> {
    let err = |e: std::io::Error| UsersError::Usage(format!("password prompt: {e}"));
    eprint!("{text}");
    std::io::stderr().flush().map_err(err)?;
    let fd = libc::STDIN_FILENO;
    // SAFETY: termios is plain data; tcgetattr fills it for a terminal fd.
    let mut saved: libc::termios = unsafe { std::mem::zeroed() };
    // SAFETY: fd is stdin, `saved` is a valid termios to write into.
    if unsafe { libc::tcgetattr(fd, &mut saved) } != 0 {
        return Err(err(std::io::Error::last_os_error()));
    }
    let mut quiet = saved;
    quiet.c_lflag &= !libc::ECHO;
    quiet.c_lflag |= libc::ECHONL;
    // SAFETY: as above, with a termios derived from the terminal's own.
    if unsafe { libc::tcsetattr(fd, libc::TCSANOW, &quiet) } != 0 {
        return Err(err(std::io::Error::last_os_error()));
    }
    let mut line = String::new();
    let read = std::io::stdin().lock().read_line(&mut line);
    // SAFETY: restores the settings read above.
    unsafe { libc::tcsetattr(fd, libc::TCSANOW, &saved) };
    read.map_err(err)?;
    Ok(line.trim_end_matches(['\r', '\n']).to_owned())
}
