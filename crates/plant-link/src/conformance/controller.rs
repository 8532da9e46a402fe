//! The controller's end of the link, played by the conformance suite (and by tests that
//! talk to a plant end): the ports are opened exactly as `rt-controller run` opens them
//! (command blackboard created by the controller, "command ready" notifier, measurement
//! subscriber with a buffer of one), plus a "measurement ready" listener and a heartbeat
//! subscriber for observing. Everything received is logged with its receive time.

use std::time::{Duration, Instant};

use iceoryx2::config::Config as IoxConfig;
use iceoryx2::port::ReceiveError;
use iceoryx2::port::listener::{Listener, ListenerCreateError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::writer::{EntryHandleMut, EntryHandleMutError, Writer, WriterCreateError};
use iceoryx2::prelude::*;
use shield_protocol::{
    Board, CommandMode, EVENT_COMMAND_READY, EVENT_MEASUREMENT_READY, Heartbeat, IpcError,
    PlantMeasurement, QOS_LATEST, Role, SCHEMA_VERSION, SERVICE_COMMAND, SERVICE_MEASUREMENT,
    ThrustCommand, create_board, create_node, heartbeat_service, open_event, open_pubsub,
};
use shield_rt::{Clock, MonotonicClock};

/// The controller's end could not be set up or could not receive.
#[derive(Debug, thiserror::Error)]
pub enum ControllerEndError {
    /// Node or service creation failed (for the board: it still exists, held by a plant).
    #[error("{0}")]
    Ipc(#[from] IpcError),
    /// A subscriber could not be created.
    #[error("cannot create a subscriber: {0}")]
    Subscriber(#[from] SubscriberCreateError),
    /// The board writer could not be created.
    #[error("cannot create the command board writer: {0}")]
    Writer(#[from] WriterCreateError),
    /// The board entry could not be created.
    #[error("cannot create the command board entry: {0}")]
    Entry(#[from] EntryHandleMutError),
    /// The command-ready notifier could not be created.
    #[error("cannot create the command-ready notifier: {0}")]
    Notifier(#[from] NotifierCreateError),
    /// The measurement-ready listener could not be created.
    #[error("cannot create the measurement-ready listener: {0}")]
    Listener(#[from] ListenerCreateError),
    /// Receiving failed.
    #[error("receive: {0}")]
    Receive(#[from] ReceiveError),
}

/// CLOCK_MONOTONIC now [ns] (the clock of every `t_valid_ns`).
#[must_use]
pub fn mono_ns() -> u64 {
    MonotonicClock.now_ns()
}

pub use shield_plant_contract::rules::Received;

/// Watches a plant end without commanding it: measurement subscriber, "measurement ready"
/// listener, heartbeat subscriber of one role.
pub struct Observer {
    subscriber: Subscriber<ipc::Service, PlantMeasurement, ()>,
    measurement_ready: Listener<ipc::Service>,
    heartbeats: Subscriber<ipc::Service, Heartbeat, ()>,
    /// Everything received, in order.
    pub received: Vec<Received>,
    /// Every heartbeat received, with its receive time.
    pub heartbeats_seen: Vec<(Heartbeat, u64)>,
    life: u32,
    node: Node<ipc::Service>,
}

impl core::fmt::Debug for Observer {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Observer")
            .field("node", &self.node.name())
            .field("received", &self.received.len())
            .finish_non_exhaustive()
    }
}

impl Observer {
    /// Open the observing ports on a new node `node_name`.
    pub fn open(
        config: &IoxConfig,
        node_name: &str,
        role: Role,
    ) -> Result<Self, ControllerEndError> {
        let node = create_node(config, node_name)?;
        let subscriber = open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST)?
            .subscriber_builder()
            .buffer_size(1)
            .create()?;
        let measurement_ready = open_event(&node, EVENT_MEASUREMENT_READY)?
            .listener_builder()
            .create()?;
        let heartbeats = open_pubsub::<Heartbeat>(&node, heartbeat_service(role), &QOS_LATEST)?
            .subscriber_builder()
            .create()?;
        Ok(Self {
            subscriber,
            measurement_ready,
            heartbeats,
            received: Vec::new(),
            heartbeats_seen: Vec::new(),
            life: 0,
            node,
        })
    }

    /// Take what has arrived; returns how many measurements were new.
    pub fn poll(&mut self) -> Result<usize, ControllerEndError> {
        let mut n = 0;
        while let Some(s) = self.subscriber.receive()? {
            self.received.push(Received {
                m: *s.payload(),
                at_ns: mono_ns(),
                life: self.life,
            });
            n += 1;
        }
        while let Some(h) = self.heartbeats.receive()? {
            self.heartbeats_seen.push((*h.payload(), mono_ns()));
        }
        Ok(n)
    }

    /// Receive for up to `timeout` until a new measurement satisfies `pred`; returns it.
    pub fn watch(
        &mut self,
        timeout: Duration,
        pred: impl Fn(&Received) -> bool,
    ) -> Result<Option<Received>, ControllerEndError> {
        let end = Instant::now() + timeout;
        loop {
            let from = self.received.len();
            self.poll()?;
            if let Some(r) = self.received[from..].iter().find(|r| pred(r)) {
                return Ok(Some(*r));
            }
            let now = Instant::now();
            if now >= end {
                return Ok(None);
            }
            let _ = self
                .measurement_ready
                .timed_wait(|_| {}, (end - now).min(Duration::from_millis(1)));
        }
    }

    /// Receive everything for `duration`.
    pub fn watch_for(&mut self, duration: Duration) -> Result<(), ControllerEndError> {
        self.watch(duration, |_| false).map(|_| ())
    }

    /// The plant is being restarted: what arrives from now on is its next life.
    pub fn next_life(&mut self) {
        self.life += 1;
    }

    /// The newest measurement received.
    #[must_use]
    pub fn last(&self) -> Option<Received> {
        self.received.last().copied()
    }
}

/// The controller's end: an [`Observer`] plus the command board it owns and the
/// "command ready" notifier.
pub struct ControllerEnd {
    entry: EntryHandleMut<ipc::Service, u64, ThrustCommand>,
    command_ready: Notifier<ipc::Service>,
    _writer: Writer<ipc::Service, u64>,
    _board: Board,
    /// The observing ports (and the node; dropped last).
    pub obs: Observer,
    /// seq of the last command written by [`ControllerEnd::command`].
    pub seq: u64,
    /// The last command written.
    pub last_sent: Option<(ThrustCommand, u64)>,
}

impl core::fmt::Debug for ControllerEnd {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ControllerEnd")
            .field("seq", &self.seq)
            .field("obs", &self.obs)
            .finish_non_exhaustive()
    }
}

impl ControllerEnd {
    /// Open the controller's ports. The board is created by us; while a plant still holds
    /// the board of a previous controller the creation is retried until `board_timeout`
    /// (the plant releases it when it misses commands), as the controller does.
    pub fn open(
        config: &IoxConfig,
        role: Role,
        board_timeout: Duration,
    ) -> Result<Self, ControllerEndError> {
        let obs = Observer::open(config, "conformance-controller", role)?;
        let end = Instant::now() + board_timeout;
        let board = loop {
            match create_board(&obs.node, SERVICE_COMMAND, ThrustCommand::default()) {
                Ok(b) => break b,
                Err(e) if Instant::now() >= end => return Err(e.into()),
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        };
        let writer = board.writer_builder().create()?;
        let entry = writer.entry::<ThrustCommand>(&0)?;
        let command_ready = open_event(&obs.node, EVENT_COMMAND_READY)?
            .notifier_builder()
            .create()?;
        Ok(Self {
            entry,
            command_ready,
            _writer: writer,
            _board: board,
            obs,
            seq: 0,
            last_sent: None,
        })
    }

    /// The next command as the controller writes it: seq + 1, valid now, our schema,
    /// answering the newest measurement received.
    pub fn command(&mut self, f_u_n: f64, mode: CommandMode) -> ThrustCommand {
        self.seq += 1;
        ThrustCommand {
            seq: self.seq,
            t_valid_ns: mono_ns(),
            answers_measurement_seq: self.obs.last().map_or(0, |r| r.m.seq),
            f_u_n,
            schema_version: SCHEMA_VERSION,
            mode: mode.as_u32(),
        }
    }

    /// Write `cmd` to the board and notify "command ready" (any content: tests write bad
    /// commands through here).
    pub fn send(&mut self, cmd: ThrustCommand) {
        self.entry.update_with_copy(cmd);
        // A lost wake-up is covered by the plant's timed wait.
        let _ = self.command_ready.notify();
        self.last_sent = Some((cmd, mono_ns()));
    }

    /// Write the next command and wait up to `wait` for the next measurement (in lockstep
    /// the answer; periodically the next tick's); returns it.
    pub fn step(
        &mut self,
        f_u_n: f64,
        mode: CommandMode,
        wait: Duration,
    ) -> Result<Option<Received>, ControllerEndError> {
        let cmd = self.command(f_u_n, mode);
        self.send(cmd);
        self.obs.watch(wait, |_| true)
    }

    /// Command like a controller (one command per measurement, or per `wait` without one)
    /// until a measurement satisfies `pred`, at most `timeout`; returns it.
    pub fn drive_until(
        &mut self,
        timeout: Duration,
        f_u_n: f64,
        mode: CommandMode,
        wait: Duration,
        pred: impl Fn(&Received, u64) -> bool,
    ) -> Result<Option<Received>, ControllerEndError> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            let from = self.obs.received.len();
            self.step(f_u_n, mode, wait)?;
            let seq = self.seq;
            if let Some(r) = self.obs.received[from..].iter().find(|r| pred(r, seq)) {
                return Ok(Some(*r));
            }
        }
        Ok(None)
    }
}
