//! [`PlantEnd`]: the plant end of the link as one object: the [`Ports`], the
//! [`CommandGate`], the [`Stamper`], the command board's life (open, drop on controller
//! loss, periodic re-open for a restarted controller) and the heartbeat. It logs the link's
//! transitions (once each, never per cycle) with `tracing`.
//!
//! Time enters as `now_ns` arguments or, where the order of reading matters, as a
//! [`Clock`] (tests pass a `shield_rt::ManualClock`); the drivers in [`crate::driver`]
//! own the real one.

use std::time::Duration;

use iceoryx2::config::Config as IoxConfig;
use shield_protocol::{
    Heartbeat, LinkMismatch, LinkParams, LinkParamsWatch, PlantMeasurement, ProcessState, Role,
    SCHEMA_VERSION, SERVICE_COMMAND, SchemaMismatch, ThrustCommand,
};
use shield_rt::Clock;
use tracing::{debug, info, warn};

use crate::ports::{CommandBoard, OpenError, Ports, SendFailure, WaitError, remove_stale_nodes};
pub use shield_plant_contract::Pacing;
use shield_plant_contract::gate::{CommandGate, GateCounts, GateSettings, Offer, Verdict};
use shield_plant_contract::stamp::{Flags, Sample, StampError, Stamper};

/// Retry interval while the command board cannot be opened [ns].
pub const BOARD_RETRY_NS: u64 = 100_000_000;
/// In the safe behaviour, a re-opened board is held this long before it is released again,
/// so that a restarted controller (which must create a new board) gets its chance [ns].
pub const BOARD_PROBE_NS: u64 = 100_000_000;
/// Heartbeat interval [ns].
pub const HEARTBEAT_NS: u64 = 100_000_000;

/// Everything a plant end needs to know about itself.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantEndSettings {
    /// iceoryx2 node name (e.g. `"plant-emulator"`, `"adapter-acme-thrust"`).
    pub node_name: String,
    /// Heartbeat role: [`Role::Emulator`] or [`Role::Adapter`].
    pub role: Role,
    /// The command gate's limits, timeout and safe thrust.
    pub gate: GateSettings,
    /// Pacing (sets `LOCKSTEP` and when the timeout is armed).
    pub pacing: Pacing,
    /// The plant is simulated (`EMULATED` status bit).
    pub emulated: bool,
    /// This plant end's link parameters (period, P_max, V_max, machine id, schema: what
    /// its configuration says; `LinkParams::ours`). `Some`: the controller's, published on
    /// `shield/controller/link-params`, are checked before every read of the command
    /// board, and a controller whose parameters differ is refused
    /// ([`crate::RunError::LinkParams`]: exit code 2, a configuration error). `None`
    /// only for test plants that play against a controller end without parameters.
    pub link: Option<LinkParams>,
}

/// What one [`PlantEnd::poll`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Polled {
    /// The gate's verdict on the board value ([`Verdict::NotNew`] without a board).
    pub offer: Offer,
    /// The board value that was offered (the default command without a board).
    pub command: ThrustCommand,
    /// `Some(silence in ns)` when this poll entered the safe behaviour.
    pub entered_safe_after_ns: Option<u64>,
}

/// Counters of the plant end, for the exit log line.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EndCounts {
    /// Measurements published.
    pub measurements: u64,
    /// Measurements or heartbeats that could not be sent.
    pub send_errors: u64,
    /// Samples not published because their time of validity did not increase.
    pub stamp_errors: u64,
    /// The gate's counters.
    pub gate: GateCounts,
}

/// A measurement was not published.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PublishError {
    /// The sample could not be stamped.
    #[error(transparent)]
    Stamp(#[from] StampError),
    /// iceoryx2 refused it.
    #[error(transparent)]
    Send(#[from] SendFailure),
}

/// The plant end of the link (see the module doc).
#[derive(Debug)]
pub struct PlantEnd {
    /// The controller's link parameters, watched (declared before the ports: dropped first).
    link: Option<LinkParamsWatch>,
    ports: Ports,
    iox: IoxConfig,
    settings: PlantEndSettings,
    gate: CommandGate,
    stamper: Stamper,
    board: Option<CommandBoard>,
    board_next_try_ns: u64,
    board_opened_ns: u64,
    waiting_logged: bool,
    rejecting: bool,
    send_error_logged: bool,
    hb_seq: u64,
    next_hb_ns: u64,
    /// When the missing-command timeout was last checked: a timeout is detected at the
    /// first check after it expired, so the log of a detection gives the time since the
    /// check before (a late detection is then the plant end's own late check).
    last_check_ns: Option<u64>,
    counts: EndCounts,
}

impl PlantEnd {
    /// Remove dead nodes' stale resources (a crashed predecessor's), then open the fixed
    /// ports; `now_ns` arms the timeout of a [`Pacing::Periodic`] plant.
    pub fn open(
        iox: &IoxConfig,
        settings: PlantEndSettings,
        now_ns: u64,
    ) -> Result<Self, OpenError> {
        let (cleaned, failed) = remove_stale_nodes(iox);
        if failed > 0 {
            warn!(
                "removed stale resources of {cleaned} dead iceoryx2 node(s); {failed} could not be removed"
            );
        } else {
            info!("removed stale resources of {cleaned} dead iceoryx2 node(s)");
        }
        let ports = Ports::open(iox, &settings.node_name, settings.role)?;
        let link = match settings.link {
            Some(ours) => Some(LinkParamsWatch::open(ports.node(), ours)?),
            None => None,
        };
        let armed = (settings.pacing == Pacing::Periodic).then_some(now_ns);
        Ok(Self {
            link,
            ports,
            iox: iox.clone(),
            gate: CommandGate::new(settings.gate, armed),
            stamper: Stamper::new(Flags {
                emulated: settings.emulated,
                lockstep: settings.pacing == Pacing::Lockstep,
            }),
            settings,
            board: None,
            board_next_try_ns: 0,
            board_opened_ns: 0,
            waiting_logged: false,
            rejecting: false,
            send_error_logged: false,
            hb_seq: 0,
            next_hb_ns: now_ns,
            last_check_ns: None,
            counts: EndCounts::default(),
        })
    }

    /// Open, release or re-open the command board as the link state requires.
    fn manage_board(&mut self, now: u64) {
        let safe = self.gate.is_safe();
        if self.board.is_some() {
            if safe && now.saturating_sub(self.board_opened_ns) >= BOARD_PROBE_NS {
                debug!(
                    "no command on the re-opened board: releasing it for a restarted controller"
                );
                self.board = None;
                self.board_next_try_ns = now + BOARD_RETRY_NS;
            }
            return;
        }
        if now < self.board_next_try_ns {
            return;
        }
        match self.ports.open_command_board() {
            Ok(board) => {
                let cmd = board.read();
                self.gate.on_board_opened(&cmd);
                if safe {
                    debug!(
                        "command board re-opened (holds seq {}), probing for commands",
                        cmd.seq
                    );
                } else {
                    info!(
                        "command board {SERVICE_COMMAND:?} open (holds seq {})",
                        cmd.seq
                    );
                }
                self.board = Some(board);
                self.board_opened_ns = now;
            }
            Err(e) => {
                if !self.waiting_logged {
                    info!(
                        "waiting for the controller's command board {SERVICE_COMMAND:?} ({e}); retrying every {} ms",
                        BOARD_RETRY_NS / 1_000_000
                    );
                    self.waiting_logged = true;
                }
                if safe {
                    // A crashed controller's node may still pin its old board.
                    let (cleaned, _) = remove_stale_nodes(&self.iox);
                    if cleaned > 0 {
                        info!("removed stale resources of {cleaned} dead iceoryx2 node(s)");
                    }
                }
                self.board_next_try_ns = now + BOARD_RETRY_NS;
            }
        }
    }

    /// Manage the board, offer its value to the gate, check the missing-command timeout.
    /// `Err` when the controller speaks another schema: the link must be refused.
    ///
    /// The gate is given the time *after* the board was read: a command written while the
    /// board was being opened or read is valid no later than that (same host, same clock),
    /// so a correct controller is never "from the future".
    /// Check the controller's newest link parameters, if any arrived (a plant end without
    /// [`PlantEndSettings::link`] checks nothing): `Err` names every key that differs.
    pub fn check_link(&mut self) -> Result<(), LinkMismatch> {
        let Some(watch) = &mut self.link else {
            return Ok(());
        };
        if let Some(pid) = watch.poll()? {
            info!("controller pid {pid}: link parameters agree");
        }
        Ok(())
    }

    pub fn poll(&mut self, clock: &impl Clock) -> Result<Polled, SchemaMismatch> {
        self.manage_board(clock.now_ns());
        let mut now_ns = clock.now_ns();
        let (offer, command) = match &self.board {
            None => (
                Offer {
                    verdict: Verdict::NotNew,
                    resumed_after_ns: None,
                },
                ThrustCommand::default(),
            ),
            Some(board) => {
                let cmd = board.read();
                now_ns = clock.now_ns();
                let first = !self.gate.ever_commanded();
                let offer = self.gate.offer(&cmd, now_ns);
                self.log_offer(&offer, &cmd, first)?;
                (offer, cmd)
            }
        };
        let entered_safe_after_ns = self.gate.poll_timeout(now_ns);
        let since_previous_check_ns = self.last_check_ns.map(|t| now_ns.saturating_sub(t));
        self.last_check_ns = Some(now_ns);
        if let Some(silent_ns) = entered_safe_after_ns {
            let who = if self.gate.ever_commanded() {
                "controller lost: no new command"
            } else {
                "no controller yet: no command since start"
            };
            let previous = since_previous_check_ns.map_or_else(String::new, |g| {
                format!("; previous check {:.2} ms before", g as f64 * 1e-6)
            });
            warn!(
                "{who} for {:.2} ms (timeout {:.2} ms{previous}; rejected commands do not count); safe behaviour: applying {} N, releasing the command board",
                silent_ns as f64 * 1e-6,
                self.gate.timeout_ns() as f64 * 1e-6,
                self.gate.f_u_n(),
            );
            self.board = None;
            self.board_next_try_ns = now_ns + BOARD_RETRY_NS;
        }
        Ok(Polled {
            offer,
            command,
            entered_safe_after_ns,
        })
    }

    fn log_offer(
        &mut self,
        offer: &Offer,
        cmd: &ThrustCommand,
        first: bool,
    ) -> Result<(), SchemaMismatch> {
        match offer.verdict {
            Verdict::SchemaMismatch(e) => return Err(e),
            Verdict::NotNew => return Ok(()),
            Verdict::Accepted => {
                if self.rejecting {
                    info!("command {} accepted again: {} N", cmd.seq, cmd.f_u_n);
                    self.rejecting = false;
                }
                if first {
                    info!("first command (seq {}) applied: {} N", cmd.seq, cmd.f_u_n);
                }
            }
            Verdict::Rejected(r) => {
                if !self.rejecting {
                    warn!(
                        "command {} rejected: {r}; keeping {} N (command seq {}); further rejections are counted",
                        cmd.seq,
                        self.gate.f_u_n(),
                        self.gate.applied_seq()
                    );
                    self.rejecting = true;
                }
            }
        }
        if let Some(after) = offer.resumed_after_ns {
            info!(
                "controller back: commands resumed after {:.1} ms of safe behaviour",
                after as f64 * 1e-6,
            );
        }
        Ok(())
    }

    /// Stamp `sample` (valid at `t_valid_ns`) and publish it. Failures are counted, the
    /// first of each run logged; the caller may ignore the error (the next sample follows).
    pub fn publish(
        &mut self,
        sample: &Sample,
        t_valid_ns: u64,
    ) -> Result<PlantMeasurement, PublishError> {
        let result = self
            .stamper
            .stamp(sample, t_valid_ns, &self.gate)
            .map_err(PublishError::from)
            .and_then(|m| {
                self.ports
                    .publish(m)
                    .map(|()| m)
                    .map_err(PublishError::from)
            });
        match &result {
            Ok(_) => self.counts.measurements += 1,
            Err(e) => {
                match e {
                    PublishError::Stamp(_) => self.counts.stamp_errors += 1,
                    PublishError::Send(_) => self.counts.send_errors += 1,
                }
                if !self.send_error_logged {
                    warn!(
                        "measurement not published: {e} (counted; further errors are only counted)"
                    );
                    self.send_error_logged = true;
                }
            }
        }
        result
    }

    /// Publish a heartbeat with `state` now.
    pub fn heartbeat(&mut self, state: ProcessState, now_ns: u64) {
        self.hb_seq += 1;
        let hb = Heartbeat {
            seq: self.hb_seq,
            t_valid_ns: now_ns,
            schema_version: SCHEMA_VERSION,
            role: self.settings.role.as_u32(),
            pid: std::process::id(),
            state: state.as_u32(),
        };
        if self.ports.heartbeat(hb).is_err() {
            self.counts.send_errors += 1;
        }
        self.next_hb_ns = now_ns + HEARTBEAT_NS;
    }

    /// Publish the heartbeat if one is due; returns whether it was.
    pub fn heartbeat_if_due(&mut self, now_ns: u64) -> bool {
        if now_ns < self.next_hb_ns {
            return false;
        }
        self.heartbeat(self.process_state(), now_ns);
        true
    }

    /// The state the heartbeat reports: starting until the first command, safe in the
    /// safe behaviour, running otherwise.
    #[must_use]
    pub fn process_state(&self) -> ProcessState {
        if self.gate.is_safe() {
            ProcessState::Safe
        } else if self.gate.ever_commanded() {
            ProcessState::Running
        } else {
            ProcessState::Starting
        }
    }

    /// Wait up to `timeout` for "command ready" (see [`Ports::wait_command_ready`]).
    pub fn wait_command_ready(&self, timeout: Duration) -> Result<bool, WaitError> {
        self.ports.wait_command_ready(timeout)
    }

    /// Drain pending "command ready" notifications.
    pub fn drain_command_ready(&self) {
        self.ports.drain_command_ready();
    }

    /// Re-offer the last measurement to subscribers that joined late.
    pub fn refresh_connections(&self) {
        self.ports.refresh_connections();
    }

    /// The thrust the actuator must apply now [N].
    #[must_use]
    pub fn thrust_n(&self) -> f64 {
        self.gate.f_u_n()
    }

    /// The command gate (read-only).
    #[must_use]
    pub fn gate(&self) -> &CommandGate {
        &self.gate
    }

    /// The settings.
    #[must_use]
    pub fn settings(&self) -> &PlantEndSettings {
        &self.settings
    }

    /// Time of validity of the last measurement published (or refused by the stamper).
    #[must_use]
    pub fn last_t_valid_ns(&self) -> Option<u64> {
        self.stamper.last_t_valid_ns()
    }

    /// The command board is open now.
    #[must_use]
    pub fn board_open(&self) -> bool {
        self.board.is_some()
    }

    /// Counters so far.
    #[must_use]
    pub fn counts(&self) -> EndCounts {
        EndCounts {
            gate: self.gate.counts(),
            ..self.counts
        }
    }
}
