//! The iceoryx2 edges of the service: the cycle's link (measurement
//! subscriber, command blackboard, command-ready event) and the helpers the
//! non-RT threads use.
//!
//! The command goes through a blackboard because in iceoryx2 0.10 every
//! publish-subscribe loan allocates (48 bytes) while a blackboard update
//! and an event notify do not (docs/notes-iceoryx2.md); the measurement
//! arrives by publish-subscribe, whose receive does not allocate.

use std::time::{Duration, Instant};

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::writer::{EntryHandleMut, Writer};
use iceoryx2::prelude::*;
use shield_protocol::ipc::{Board, IpcError};
use shield_protocol::{
    EVENT_COMMAND_READY, PlantMeasurement, QOS_LATEST, SERVICE_COMMAND, SERVICE_MEASUREMENT,
    ThrustCommand, create_board, open_event, open_pubsub,
};

use super::cycle::Link;

/// Remove what dead nodes of earlier runs left behind; returns how many.
pub fn clean_stale_nodes(config: &iceoryx2::config::Config) -> usize {
    let mut cleaned = 0;
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// The cycle's ports, created inside the cycle thread (iceoryx2 ports are
/// not `Send`).
pub struct IceoryxLink {
    subscriber: Subscriber<ipc::Service, PlantMeasurement, ()>,
    entry: EntryHandleMut<ipc::Service, u64, ThrustCommand>,
    notifier: Notifier<ipc::Service>,
    _writer: Writer<ipc::Service, u64>,
    _board: Board,
    /// Receive errors seen (counted, never logged on the cycle).
    pub receive_errors: u64,
}

impl std::fmt::Debug for IceoryxLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IceoryxLink")
            .field("receive_errors", &self.receive_errors)
            .finish()
    }
}

impl IceoryxLink {
    /// Open the ports on `node`. The command board is created by us; while
    /// an emulator still holds the board of a previous (dead) controller
    /// the creation is retried until `board_timeout` (the emulator lets go
    /// once it misses commands).
    pub fn open(node: &Node<ipc::Service>, board_timeout: Duration) -> Result<Self, IpcError> {
        let measurements = open_pubsub::<PlantMeasurement>(node, SERVICE_MEASUREMENT, &QOS_LATEST)?;
        let subscriber = measurements
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| IpcError::Blackboard(SERVICE_MEASUREMENT, format!("subscriber: {e:?}")))?;
        let end = Instant::now() + board_timeout;
        let board = loop {
            match create_board(node, SERVICE_COMMAND, ThrustCommand::default()) {
                Ok(b) => break b,
                Err(e) if Instant::now() >= end => return Err(e),
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        };
        let writer = board
            .writer_builder()
            .create()
            .map_err(|e| IpcError::Blackboard(SERVICE_COMMAND, format!("writer: {e:?}")))?;
        let entry = writer
            .entry::<ThrustCommand>(&0)
            .map_err(|e| IpcError::Blackboard(SERVICE_COMMAND, format!("entry: {e:?}")))?;
        let event = open_event(node, EVENT_COMMAND_READY)?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::Blackboard(EVENT_COMMAND_READY, format!("notifier: {e:?}")))?;
        Ok(Self {
            subscriber,
            entry,
            notifier,
            _writer: writer,
            _board: board,
            receive_errors: 0,
        })
    }
}

impl Link for IceoryxLink {
    fn receive(&mut self) -> Option<PlantMeasurement> {
        // Buffer size 1: at most one sample waits, and it is the newest.
        match self.subscriber.receive() {
            Ok(Some(sample)) => Some(*sample.payload()),
            Ok(None) => None,
            Err(_) => {
                self.receive_errors += 1;
                None
            }
        }
    }

    fn send(&mut self, cmd: &ThrustCommand) {
        self.entry.update_with_copy(*cmd);
        // A lost wake-up is covered by the emulator's timed wait.
        let _ = self.notifier.notify();
    }
}
