//! The one thread that owns every iceoryx2 port of the bridge: it polls the telemetry
//! subscriber into [`Shared`] and forwards operator commands as request-response client.
//!
//! iceoryx2 `ipc::Service` ports are not `Send`, so node and ports are created and used
//! here only. The web side talks to this thread through a `std::sync::mpsc` channel of
//! [`CommandJob`]s, each carrying a tokio oneshot for the answer. Everything here is
//! non-blocking towards the controller: receiving reads shared memory, requests go through
//! a safe-overflow buffer, the controller never waits for us.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe;
use shield_protocol::{
    ControllerTelemetry, OperatorAction, OperatorRequest, OperatorResponse, OperatorService,
    QOS_LATEST, SCHEMA_VERSION, SERVICE_TELEMETRY,
};
use tokio::sync::oneshot;

use crate::state::Shared;

/// How long a command waits for the controller's response.
pub const COMMAND_TIMEOUT: Duration = Duration::from_secs(1);
/// Poll period of the telemetry subscriber (the controller publishes up to 1 kHz).
const POLL: Duration = Duration::from_millis(1);
/// Poll period while no telemetry flows (saves CPU; a returning controller is seen within it).
const IDLE_POLL: Duration = Duration::from_millis(10);
/// Retry period for ports that could not be opened.
const RETRY: Duration = Duration::from_secs(1);
/// Without new telemetry for this long, the subscriber is re-created (controller restart).
const RECREATE_AFTER: Duration = Duration::from_secs(3);

/// An operator command for the controller, with the channel for its outcome.
#[derive(Debug)]
pub struct CommandJob {
    /// Request id (unique per bridge run).
    pub request_id: u64,
    /// Action.
    pub action: OperatorAction,
    /// Value for set-velocity [m/s] (0 otherwise).
    pub value_mps: f64,
    /// Where the outcome goes.
    pub reply: oneshot::Sender<CommandOutcome>,
}

/// What became of a [`CommandJob`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CommandOutcome {
    /// The controller answered.
    Response(OperatorResponse),
    /// No controller (operator server) is connected.
    NoServer,
    /// The controller did not answer within [`COMMAND_TIMEOUT`].
    Timeout,
    /// The iceoryx2 client is not available or sending failed.
    Unavailable,
}

/// Monotonic clock (ns) as the other processes use it for `t_valid_ns`.
#[must_use]
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &raw mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

/// Starts the iceoryx2 thread.
pub fn spawn(
    shared: Arc<Shared>,
    config: iceoryx2::config::Config,
    jobs: Receiver<CommandJob>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new()
        .name("iceoryx2".into())
        .spawn(move || run(&shared, &config, &jobs, &stop))
}

type TelemetryService = publish_subscribe::PortFactory<ipc::Service, ControllerTelemetry, ()>;
type OperatorClient = Client<ipc::Service, OperatorRequest, (), OperatorResponse, ()>;

struct Pending {
    pending: PendingResponse<ipc::Service, OperatorRequest, (), OperatorResponse, ()>,
    request_id: u64,
    deadline: Instant,
    reply: oneshot::Sender<CommandOutcome>,
}

fn sleep_unless_stopped(stop: &AtomicBool, d: Duration) {
    let end = Instant::now() + d;
    while !stop.load(Ordering::Relaxed) && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn run(
    shared: &Shared,
    config: &iceoryx2::config::Config,
    jobs: &Receiver<CommandJob>,
    stop: &AtomicBool,
) {
    let node = loop {
        match shield_protocol::create_node(config, "hmi-bridge") {
            Ok(n) => break n,
            Err(e) => {
                tracing::error!("iceoryx2 node: {e}; retrying in 1 s");
                // Commands cannot be forwarded meanwhile; answer them at once.
                while let Ok(job) = jobs.try_recv() {
                    let _ = job.reply.send(CommandOutcome::Unavailable);
                }
                sleep_unless_stopped(stop, RETRY);
                if stop.load(Ordering::Relaxed) {
                    return;
                }
            }
        }
    };
    let mut ports = Ports::new(&node);
    let mut pending: Vec<Pending> = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        ports.ensure_open(shared);
        ports.poll_telemetry(shared);
        // Waiting on the job channel doubles as the poll sleep: commands go out at once.
        let idle = pending.is_empty() && ports.last_data.elapsed() > Duration::from_secs(1);
        match jobs.recv_timeout(if idle { IDLE_POLL } else { POLL }) {
            Ok(job) => ports.send(job, &mut pending),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        while let Ok(job) = jobs.try_recv() {
            ports.send(job, &mut pending);
        }
        poll_pending(&mut pending);
    }
    for p in pending {
        let _ = p.reply.send(CommandOutcome::Unavailable);
    }
    tracing::debug!("iceoryx2 thread stopped");
}

struct Ports<'n> {
    node: &'n Node<ipc::Service>,
    telemetry: Option<(
        TelemetryService,
        Subscriber<ipc::Service, ControllerTelemetry, ()>,
    )>,
    operator: Option<(OperatorService, OperatorClient)>,
    last_try: Option<Instant>,
    last_data: Instant,
    last_open: Instant,
    last_cleanup: Instant,
    warned_schema: bool,
    warned_open: bool,
}

impl<'n> Ports<'n> {
    fn new(node: &'n Node<ipc::Service>) -> Self {
        let now = Instant::now();
        Self {
            node,
            telemetry: None,
            operator: None,
            last_try: None,
            last_data: now,
            last_open: now,
            last_cleanup: now,
            warned_schema: false,
            warned_open: false,
        }
    }

    fn ensure_open(&mut self, shared: &Shared) {
        let now = Instant::now();
        let stale = now.duration_since(self.last_data) > RECREATE_AFTER;
        if stale && self.telemetry.is_some() && now.duration_since(self.last_open) > RECREATE_AFTER
        {
            // A restarted controller normally reconnects to our subscriber by itself; a fresh
            // subscriber also covers a service that was torn down and re-created.
            tracing::debug!("no telemetry for {RECREATE_AFTER:?}: re-creating the subscriber");
            self.telemetry = None;
            self.last_try = None;
        }
        if stale && now.duration_since(self.last_cleanup) > Duration::from_secs(5) {
            self.last_cleanup = now;
            let _ = self.node.try_cleanup_dead_nodes();
        }
        if self.telemetry.is_some() && self.operator.is_some() {
            return;
        }
        if self.last_try.is_some_and(|t| now.duration_since(t) < RETRY) {
            return;
        }
        self.last_try = Some(now);
        let mut failed = Vec::new();
        if self.telemetry.is_none() {
            match shield_protocol::open_pubsub::<ControllerTelemetry>(
                self.node,
                SERVICE_TELEMETRY,
                &QOS_LATEST,
            ) {
                Ok(service) => match service.subscriber_builder().buffer_size(1).create() {
                    Ok(sub) => {
                        self.telemetry = Some((service, sub));
                        self.last_open = now;
                        let mut g = shared.lock();
                        g.subscriber_open = true;
                        g.subscriber_opens += 1;
                        if g.subscriber_opens == 1 {
                            tracing::info!("subscribed to {SERVICE_TELEMETRY}");
                        }
                    }
                    Err(e) => failed.push(format!("telemetry subscriber: {e:?}")),
                },
                Err(e) => failed.push(e.to_string()),
            }
        }
        if self.operator.is_none() {
            match shield_protocol::open_operator_service(self.node) {
                Ok(service) => match service.client_builder().create() {
                    Ok(client) => {
                        self.operator = Some((service, client));
                        tracing::info!("operator request client ready");
                    }
                    Err(e) => failed.push(format!("operator client: {e:?}")),
                },
                Err(e) => failed.push(e.to_string()),
            }
        }
        if failed.is_empty() {
            self.warned_open = false;
        } else if !self.warned_open {
            // Once per outage, not every second.
            self.warned_open = true;
            tracing::warn!("iceoryx2: {}; retrying every second", failed.join("; "));
        }
    }

    fn poll_telemetry(&mut self, shared: &Shared) {
        let Some((_, sub)) = &self.telemetry else {
            return;
        };
        // Buffer size 1: at most the newest sample is waiting; drain anyway.
        for _ in 0..16 {
            match sub.receive() {
                Ok(Some(sample)) => {
                    let tel: ControllerTelemetry = *sample.payload();
                    drop(sample);
                    if tel.schema_version != SCHEMA_VERSION {
                        shared.lock().schema_rejected += 1;
                        if !self.warned_schema {
                            self.warned_schema = true;
                            tracing::warn!(
                                "telemetry speaks schema version {}, this bridge {}: ignored",
                                tel.schema_version,
                                SCHEMA_VERSION
                            );
                        }
                        continue;
                    }
                    if shared.record(&tel) {
                        self.last_data = Instant::now();
                    }
                }
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!("telemetry receive failed: {e:?}; re-creating the subscriber");
                    self.telemetry = None;
                    shared.lock().subscriber_open = false;
                    return;
                }
            }
        }
    }

    fn send(&mut self, job: CommandJob, pending: &mut Vec<Pending>) {
        let Some((_, client)) = &self.operator else {
            let _ = job.reply.send(CommandOutcome::Unavailable);
            return;
        };
        let req = OperatorRequest {
            request_id: job.request_id,
            t_valid_ns: monotonic_ns(),
            value_mps: job.value_mps,
            action: job.action.as_u32(),
            schema_version: SCHEMA_VERSION,
        };
        match client.send_copy(req) {
            Ok(p) => {
                if p.number_of_server_connections() == 0 {
                    let _ = job.reply.send(CommandOutcome::NoServer);
                } else {
                    pending.push(Pending {
                        pending: p,
                        request_id: job.request_id,
                        deadline: Instant::now() + COMMAND_TIMEOUT,
                        reply: job.reply,
                    });
                }
            }
            Err(e) => {
                tracing::warn!("operator request {} not sent: {e:?}", job.request_id);
                let _ = job.reply.send(CommandOutcome::Unavailable);
            }
        }
    }
}

fn poll_pending(pending: &mut Vec<Pending>) {
    let now = Instant::now();
    let mut i = 0;
    while i < pending.len() {
        let p = &pending[i];
        // Read before receiving: a response sent before the server let go is then seen.
        let connected = p.pending.is_connected();
        let outcome = match p.pending.receive() {
            Ok(Some(r)) => {
                let resp: OperatorResponse = *r.payload();
                if resp.request_id == p.request_id {
                    Some(CommandOutcome::Response(resp))
                } else {
                    tracing::warn!(
                        "response for request {} on the stream of request {}: ignored",
                        resp.request_id,
                        p.request_id
                    );
                    None
                }
            }
            Ok(None) if !connected => Some(CommandOutcome::NoServer),
            Ok(None) if now >= p.deadline => Some(CommandOutcome::Timeout),
            Ok(None) => None,
            Err(e) => {
                tracing::warn!("operator response receive failed: {e:?}");
                Some(CommandOutcome::Unavailable)
            }
        };
        match outcome {
            Some(o) => {
                let p = pending.swap_remove(i);
                let _ = p.reply.send(o);
            }
            None => i += 1,
        }
    }
}
