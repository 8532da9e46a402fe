//! [`ProcessPlant`]: a plant end that is a program (the emulator, a hardware adapter),
//! started with its prefix tag in `SHIELD_IPC_PREFIX` and its output in a log file.

use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use shield_protocol::SHIELD_IPC_PREFIX;

use super::{Contract, Exit, PlantUnderTest, RunningPlant};

/// A plant end that is a program.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcessPlant {
    /// Short name (messages, log file names).
    pub name: String,
    /// The executable.
    pub program: PathBuf,
    /// Its arguments.
    pub args: Vec<String>,
    /// Extra environment (`SHIELD_IPC_PREFIX` is set per case).
    pub env: Vec<(String, String)>,
    /// Where `<name>-<tag>.log` (stdout and stderr) goes.
    pub log_dir: PathBuf,
    /// What it promises (must match the configuration passed in `args`).
    pub contract: Contract,
}

impl PlantUnderTest for ProcessPlant {
    type Running = PlantProcess;

    fn name(&self) -> String {
        self.name.clone()
    }

    fn contract(&self) -> Contract {
        self.contract
    }

    fn start(&self, tag: &str) -> std::io::Result<PlantProcess> {
        std::fs::create_dir_all(&self.log_dir)?;
        let log = self.log_dir.join(format!("{}-{tag}.log", self.name));
        // Several instances of one case (restart, second source) share the file.
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)?;
        let mut cmd = Command::new(&self.program);
        cmd.args(&self.args)
            .env(SHIELD_IPC_PREFIX, tag)
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file);
        for (k, v) in &self.env {
            cmd.env(k, v);
        }
        Ok(PlantProcess {
            child: cmd.spawn()?,
            log,
            status: None,
        })
    }
}

/// A started [`ProcessPlant`]; stopped with SIGTERM (then SIGKILL) when dropped, so that a
/// failing case does not leave a killed node's resources behind.
#[derive(Debug)]
pub struct PlantProcess {
    child: Child,
    log: PathBuf,
    status: Option<ExitStatus>,
}

fn describe(s: ExitStatus) -> Exit {
    if s.success() {
        Exit::Success
    } else {
        Exit::Failure(s.to_string())
    }
}

impl PlantProcess {
    fn try_status(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().ok().flatten();
        }
        self.status
    }

    fn wait_for(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.try_status() {
                return Some(s);
            }
            if Instant::now() >= end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn terminate(&mut self) {
        if let Ok(pid) = libc::pid_t::try_from(self.child.id()) {
            // SAFETY: kill(2) has no memory-safety preconditions; the pid is our child,
            // not yet reaped (try_status saw it running), so it cannot have been reused.
            unsafe { libc::kill(pid, libc::SIGTERM) };
        }
    }
}

impl RunningPlant for PlantProcess {
    fn exit(&mut self) -> Option<Exit> {
        self.try_status().map(describe)
    }

    fn kill(&mut self) {
        if self.try_status().is_none() {
            let _ = self.child.kill();
            self.status = self.child.wait().ok();
        }
    }

    fn stop(&mut self) -> Exit {
        if let Some(s) = self.try_status() {
            return describe(s);
        }
        self.terminate();
        match self.wait_for(Duration::from_secs(5)) {
            Some(s) => describe(s),
            None => {
                self.kill();
                Exit::Failure("did not stop within 5 s of SIGTERM: killed".into())
            }
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for PlantProcess {
    fn drop(&mut self) {
        if self.try_status().is_none() {
            self.terminate();
            if self.wait_for(Duration::from_secs(2)).is_none() {
                self.kill();
            }
        }
    }
}
