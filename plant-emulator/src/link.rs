//! The iceoryx2 edge of the emulator: the node, the measurement publisher (single writer),
//! the "measurement ready" notifier, the "command ready" listener, the heartbeat publisher
//! and the controller's command blackboard (opened, dropped and re-opened on demand).
//!
//! `ipc::Service` ports are not `Send`: everything here is created and used on the loop's
//! thread.

use std::time::Duration;

use iceoryx2::config::Config as IoxConfig;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::reader::{EntryHandle, Reader};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use shield_protocol::{
    Board, EVENT_COMMAND_READY, EVENT_MEASUREMENT_READY, Heartbeat, IpcError, PlantMeasurement,
    QOS_LATEST, SERVICE_COMMAND, SERVICE_HEARTBEAT_EMULATOR, SERVICE_MEASUREMENT, ThrustCommand,
    create_node, open_board, open_event, open_pubsub,
};

/// Setting up the link failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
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
    /// A port could not be created.
    #[error("cannot create the {what} port: {reason}")]
    Port {
        /// Which port.
        what: &'static str,
        /// iceoryx2's reason.
        reason: String,
    },
}

/// The fixed ports of the emulator.
pub struct Link {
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

impl core::fmt::Debug for Link {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Link")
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

impl Link {
    /// Create the node and the fixed ports. The measurement publisher is created first, so
    /// a second plant source is refused before it touches anything else.
    pub fn open(config: &IoxConfig) -> Result<Self, LinkError> {
        let node = create_node(config, "plant-emulator")?;
        let measurement_svc =
            open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST)?;
        let measurement_pub =
            measurement_svc
                .publisher_builder()
                .create()
                .map_err(|e| match e {
                    PublisherCreateError::ExceedsMaxSupportedPublishers => {
                        LinkError::PlantSourceTaken {
                            prefix: config.global.prefix.to_string(),
                        }
                    }
                    other => LinkError::Port {
                        what: "measurement publisher",
                        reason: format!("{other:?}"),
                    },
                })?;
        let measurement_ready_svc = open_event(&node, EVENT_MEASUREMENT_READY)?;
        let measurement_ready = measurement_ready_svc
            .notifier_builder()
            .create()
            .map_err(|e| LinkError::Port {
                what: "measurement-ready notifier",
                reason: format!("{e:?}"),
            })?;
        let command_ready_svc = open_event(&node, EVENT_COMMAND_READY)?;
        let command_ready =
            command_ready_svc
                .listener_builder()
                .create()
                .map_err(|e| LinkError::Port {
                    what: "command-ready listener",
                    reason: format!("{e:?}"),
                })?;
        let heartbeat_svc =
            open_pubsub::<Heartbeat>(&node, SERVICE_HEARTBEAT_EMULATOR, &QOS_LATEST)?;
        let heartbeat_pub =
            heartbeat_svc
                .publisher_builder()
                .create()
                .map_err(|e| LinkError::Port {
                    what: "heartbeat publisher",
                    reason: format!("{e:?}"),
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

    /// Publish a measurement, then notify "measurement ready". Errors are returned as text
    /// for the caller to count (a lost sample is not fatal: the next one follows).
    pub fn publish(&self, m: PlantMeasurement) -> Result<(), String> {
        self.measurement_pub
            .send_copy(m)
            .map_err(|e| format!("send: {e:?}"))?;
        self.measurement_ready
            .notify()
            .map_err(|e| format!("notify: {e:?}"))?;
        Ok(())
    }

    /// Hand the history (the last measurement) to subscribers that joined since the last
    /// send and notify again: a controller started after the initial measurement gets it.
    pub fn refresh_connections(&self) {
        let _ = self.measurement_pub.update_connections();
        let _ = self.measurement_ready.notify();
    }

    /// Publish a heartbeat.
    pub fn heartbeat(&self, hb: Heartbeat) -> Result<(), String> {
        self.heartbeat_pub
            .send_copy(hb)
            .map(|_| ())
            .map_err(|e| format!("{e:?}"))
    }

    /// Wait up to `timeout` for "command ready"; `Ok(true)` if notified. A signal
    /// interrupting the wait counts as a (spurious) wake-up.
    pub fn wait_command_ready(&self, timeout: Duration) -> Result<bool, String> {
        match self.command_ready.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            Err(ListenerWaitError::InterruptSignal) => Ok(false),
            Err(e) => Err(format!("{e:?}")),
        }
    }

    /// Drain pending "command ready" notifications without blocking.
    pub fn drain_command_ready(&self) {
        let _ = self.command_ready.try_wait(|_| {});
    }

    /// Try to open the controller's command board.
    pub fn open_command_board(&self) -> Result<CommandBoard, String> {
        let board = open_board(&self.node, SERVICE_COMMAND).map_err(|e| e.to_string())?;
        let reader = board
            .reader_builder()
            .create()
            .map_err(|e| format!("reader: {e:?}"))?;
        let entry = reader
            .entry::<ThrustCommand>(&0)
            .map_err(|e| format!("entry 0: {e:?}"))?;
        Ok(CommandBoard {
            entry,
            _reader: reader,
            _board: board,
        })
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
