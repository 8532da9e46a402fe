//! The iceoryx2 ports of a plant end, opened exactly as the controller expects: the node,
//! the measurement publisher (single writer), the "measurement ready" notifier, the
//! "command ready" listener, the heartbeat publisher of the plant's role, and the
//! controller's command blackboard (opened, dropped and re-opened on demand).
//!
//! `ipc::Service` ports are not `Send`: everything here is created and used on one thread.

use std::time::Duration;

use iceoryx2::config::Config as IoxConfig;
use iceoryx2::port::SendError;
use iceoryx2::port::listener::{Listener, ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::reader::{EntryHandle, EntryHandleError, Reader, ReaderCreateError};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use shield_protocol::{
    Board, EVENT_COMMAND_READY, EVENT_MEASUREMENT_READY, Heartbeat, IpcError, PlantMeasurement,
    QOS_LATEST, Role, SERVICE_COMMAND, SERVICE_MEASUREMENT, ThrustCommand, create_node,
    heartbeat_service, open_board, open_event, open_pubsub,
};

/// Opening the fixed ports failed.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// Node or service creation failed.
    #[error("{0}")]
    Ipc(#[from] IpcError),
    /// Another plant source (emulator or hardware adapter) already holds the single
    /// measurement publisher.
    #[error(
        "another plant emulator or hardware adapter already publishes on {SERVICE_MEASUREMENT:?} under iceoryx2 prefix {prefix:?}; only one plant source per stack is allowed (stop it, or give this one another SHIELD_IPC_PREFIX)"
    )]
    PlantSourceTaken {
        /// The iceoryx2 prefix of the stack.
        prefix: String,
    },
    /// The measurement or heartbeat publisher could not be created.
    #[error("cannot create the {what} publisher: {source}")]
    Publisher {
        /// Which publisher.
        what: &'static str,
        /// iceoryx2's reason.
        source: PublisherCreateError,
    },
    /// The measurement-ready notifier could not be created.
    #[error("cannot create the measurement-ready notifier: {0}")]
    Notifier(#[source] NotifierCreateError),
    /// The command-ready listener could not be created.
    #[error("cannot create the command-ready listener: {0}")]
    Listener(#[source] ListenerCreateError),
}

/// The controller's command board cannot be opened (yet).
#[derive(Debug, thiserror::Error)]
pub enum BoardError {
    /// The board does not exist (no controller yet, or it is being re-created).
    #[error("{0}")]
    Open(#[source] IpcError),
    /// A reader could not be created.
    #[error("cannot create a reader on the command board: {0}")]
    Reader(#[source] ReaderCreateError),
    /// The board has no `ThrustCommand` under key 0.
    #[error("the command board has no ThrustCommand under key 0: {0}")]
    Entry(#[source] EntryHandleError),
}

/// A measurement or heartbeat could not be sent (counted by the caller; the next follows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SendFailure {
    /// The publisher refused the sample.
    #[error("send: {0}")]
    Send(#[source] SendError),
    /// The "measurement ready" notification failed.
    #[error("notify: {0}")]
    Notify(#[source] NotifierNotifyError),
}

/// Waiting for "command ready" failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("waiting for the command-ready event failed: {0}")]
pub struct WaitError(#[source] pub ListenerWaitError);

/// The fixed ports of a plant end.
pub struct Ports {
    measurement_pub: Publisher<ipc::Service, PlantMeasurement, ()>,
    measurement_ready: Notifier<ipc::Service>,
    command_ready: Listener<ipc::Service>,
    heartbeat_pub: Publisher<ipc::Service, Heartbeat, ()>,
    // Factories after the ports: fields drop in declaration order.
    _measurement_svc: publish_subscribe::PortFactory<ipc::Service, PlantMeasurement, ()>,
    _measurement_ready_svc: event::PortFactory<ipc::Service>,
    _command_ready_svc: event::PortFactory<ipc::Service>,
    _heartbeat_svc: publish_subscribe::PortFactory<ipc::Service, Heartbeat, ()>,
    node: Node<ipc::Service>,
}

impl core::fmt::Debug for Ports {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Ports")
            .field("node", &self.node.name())
            .finish_non_exhaustive()
    }
}

/// Remove the resources of dead nodes under `config`; returns (cleaned, failed).
pub fn remove_stale_nodes(config: &IoxConfig) -> (usize, usize) {
    let (mut cleaned, mut failed) = (0, 0);
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            match view.try_remove_stale_resources() {
                Ok(()) => cleaned += 1,
                Err(_) => failed += 1,
            }
        }
        CallbackProgression::Continue
    });
    (cleaned, failed)
}

impl Ports {
    /// Create the node `node_name` (iceoryx2 signal handling disabled: the process owns its
    /// signals) and the fixed ports. The measurement publisher is created first, so a
    /// second plant source is refused before it touches anything else.
    pub fn open(config: &IoxConfig, node_name: &str, role: Role) -> Result<Self, OpenError> {
        let node = create_node(config, node_name)?;
        let measurement_svc =
            open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST)?;
        let measurement_pub =
            measurement_svc
                .publisher_builder()
                .create()
                .map_err(|e| match e {
                    PublisherCreateError::ExceedsMaxSupportedPublishers => {
                        OpenError::PlantSourceTaken {
                            prefix: config.global.prefix.to_string(),
                        }
                    }
                    source => OpenError::Publisher {
                        what: "measurement",
                        source,
                    },
                })?;
        let measurement_ready_svc = open_event(&node, EVENT_MEASUREMENT_READY)?;
        let measurement_ready = measurement_ready_svc
            .notifier_builder()
            .create()
            .map_err(OpenError::Notifier)?;
        let command_ready_svc = open_event(&node, EVENT_COMMAND_READY)?;
        let command_ready = command_ready_svc
            .listener_builder()
            .create()
            .map_err(OpenError::Listener)?;
        let heartbeat_svc = open_pubsub::<Heartbeat>(&node, heartbeat_service(role), &QOS_LATEST)?;
        let heartbeat_pub = heartbeat_svc
            .publisher_builder()
            .create()
            .map_err(|source| OpenError::Publisher {
                what: "heartbeat",
                source,
            })?;
        Ok(Self {
            measurement_pub,
            measurement_ready,
            command_ready,
            heartbeat_pub,
            _measurement_svc: measurement_svc,
            _measurement_ready_svc: measurement_ready_svc,
            _command_ready_svc: command_ready_svc,
            _heartbeat_svc: heartbeat_svc,
            node,
        })
    }

    /// Publish a measurement, then notify "measurement ready".
    ///
    /// `send_copy` makes one 48-byte heap allocation per call in iceoryx2 0.10.0
    /// (docs/notes-iceoryx2.md); the plant end is not the hard real-time part.
    pub fn publish(&self, m: PlantMeasurement) -> Result<(), SendFailure> {
        self.measurement_pub
            .send_copy(m)
            .map_err(SendFailure::Send)?;
        self.measurement_ready
            .notify()
            .map_err(SendFailure::Notify)?;
        Ok(())
    }

    /// Hand the history (the last measurement) to subscribers that joined since the last
    /// send and notify again: a controller started after the initial measurement gets it.
    pub fn refresh_connections(&self) {
        let _ = self.measurement_pub.update_connections();
        let _ = self.measurement_ready.notify();
    }

    /// Publish a heartbeat.
    pub fn heartbeat(&self, hb: Heartbeat) -> Result<(), SendFailure> {
        self.heartbeat_pub
            .send_copy(hb)
            .map(|_| ())
            .map_err(SendFailure::Send)
    }

    /// Wait up to `timeout` for "command ready"; `Ok(true)` if notified. A signal
    /// interrupting the wait counts as a (spurious) wake-up.
    ///
    /// Not `Listener::timed_wait`: in iceoryx2 0.10 it sets `SO_RCVTIMEO` on the event's
    /// socket, which the kernel rounds up to scheduler ticks (a 1 ms wait took 8.0 ms
    /// median, 5.7 ms at least, on the reference host; docs/notes-iceoryx2.md). The plant
    /// end checks the missing-command timeout after every wait, so that wait must end on
    /// time: `ppoll` on the listener's descriptor has high-resolution timer precision.
    pub fn wait_command_ready(&self, timeout: Duration) -> Result<bool, WaitError> {
        let drained = |r: Result<u64, ListenerWaitError>| match r {
            Ok(n) => Ok(n > 0),
            Err(ListenerWaitError::InterruptSignal) => Ok(false),
            Err(e) => Err(WaitError(e)),
        };
        if drained(self.command_ready.try_wait(|_| {}))? {
            return Ok(true);
        }
        // SAFETY: the descriptor belongs to the listener, which outlives this call; it is
        // only polled here, never closed or read around iceoryx2.
        let fd = unsafe { self.command_ready.file_descriptor().native_handle() };
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
            tv_nsec: timeout.subsec_nanos() as libc::c_long,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
        let r = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if r < 0 && std::io::Error::last_os_error().raw_os_error() != Some(libc::EINTR) {
            // Not expected on a valid descriptor; fall back to iceoryx2's own wait.
            return drained(self.command_ready.timed_wait(|_| {}, timeout));
        }
        drained(self.command_ready.try_wait(|_| {}))
    }

    /// Drain pending "command ready" notifications without blocking.
    pub fn drain_command_ready(&self) {
        let _ = self.command_ready.try_wait(|_| {});
    }

    /// Try to open the controller's command board.
    pub fn open_command_board(&self) -> Result<CommandBoard, BoardError> {
        let board = open_board(&self.node, SERVICE_COMMAND).map_err(BoardError::Open)?;
        let reader = board
            .reader_builder()
            .create()
            .map_err(BoardError::Reader)?;
        let entry = reader
            .entry::<ThrustCommand>(&0)
            .map_err(BoardError::Entry)?;
        Ok(CommandBoard {
            entry,
            _reader: reader,
            _board: board,
        })
    }

    /// The node's name.
    #[must_use]
    pub fn node_name(&self) -> &str {
        self.node.name().as_str()
    }

    /// The node, for further ports of the plant end (the link-parameter watch).
    #[must_use]
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
}

/// Read access to the controller's command blackboard (key 0 holds the `ThrustCommand`).
/// Dropping it releases the board so that a restarted controller can create a new one.
pub struct CommandBoard {
    entry: EntryHandle<ipc::Service, u64, ThrustCommand>,
    _reader: Reader<ipc::Service, u64>,
    _board: Board,
}

impl core::fmt::Debug for CommandBoard {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("CommandBoard").finish_non_exhaustive()
    }
}

impl CommandBoard {
    /// The command on the board now (allocation-free).
    #[must_use]
    pub fn read(&self) -> ThrustCommand {
        *self.entry.get()
    }
}

#[cfg(test)]
mod tests {
    use std::time::Instant;

    use shield_protocol::IsolatedDomain;

    use super::*;

    /// The missing-command timeout is checked after every wait, so a wait must not end
    /// early without a notification, nor overrun by scheduler ticks. With iceoryx2's
    /// `timed_wait` (SO_RCVTIMEO) the *shortest* of these 1 ms waits took 5.7 ms here: a
    /// floor set by the kernel's tick rounding, not by load. Load only lengthens waits, so
    /// the shortest of 40 is checked, not a percentile.
    #[test]
    fn a_wait_for_command_ready_ends_on_time_and_a_notification_ends_it_at_once() {
        let domain = IsolatedDomain::new("ports-wait").unwrap();
        let ports = Ports::open(domain.config(), "plant-wait-test", Role::Emulator).unwrap();
        let period = Duration::from_millis(1);
        let mut shortest = Duration::MAX;
        for _ in 0..40 {
            let t = Instant::now();
            assert!(
                !ports.wait_command_ready(period).unwrap(),
                "nothing was notified"
            );
            let took = t.elapsed();
            assert!(took >= period, "a wait ended early: {took:?}");
            shortest = shortest.min(took);
        }
        assert!(
            shortest < Duration::from_millis(4),
            "the shortest 1 ms wait took {shortest:?}: the timeout is rounded, the \
             missing-command check comes late"
        );

        let node = create_node(domain.config(), "controller-wait-test").unwrap();
        let svc = open_event(&node, EVENT_COMMAND_READY).unwrap();
        let notifier = svc.notifier_builder().create().unwrap();
        notifier.notify().unwrap();
        let t = Instant::now();
        assert!(ports.wait_command_ready(Duration::from_secs(5)).unwrap());
        assert!(
            t.elapsed() < Duration::from_secs(1),
            "a pending notification ends the wait"
        );
        // Drained: the next wait times out again.
        assert!(!ports.wait_command_ready(period).unwrap());
    }
}
