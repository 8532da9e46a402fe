//! Service names, per-stack isolation (prefix) and the agreed iceoryx2 QoS.
//!
//! iceoryx2 `open_or_create` only succeeds when every opener asks for settings the existing
//! service satisfies, so all processes must open a service with the *same* QoS. Use the
//! `open_*` helpers here instead of repeating builder chains in each process.
//!
//! Verified against iceoryx2 0.10.0 (see `docs/notes-iceoryx2.md`).

use core::fmt;

use iceoryx2::config::Config;
use iceoryx2::node::NodeCreationFailure;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::builder::request_response::RequestResponseOpenOrCreateError;
use iceoryx2::service::port_factory::{blackboard, event, publish_subscribe, request_response};

use crate::messages::{OperatorRequest, OperatorResponse};

/// Plant measurements (emulator / hardware adapter -> controller, HMI).
pub const SERVICE_MEASUREMENT: &str = "shield/plant/measurement";
/// Thrust commands (controller -> emulator / hardware adapter).
pub const SERVICE_COMMAND: &str = "shield/controller/command";
/// Controller telemetry (controller -> HMI, logger, tests).
pub const SERVICE_TELEMETRY: &str = "shield/controller/telemetry";
/// Controller heartbeat.
pub const SERVICE_HEARTBEAT_CONTROLLER: &str = "shield/heartbeat/controller";
/// Emulator heartbeat.
pub const SERVICE_HEARTBEAT_EMULATOR: &str = "shield/heartbeat/emulator";
/// HMI heartbeat.
pub const SERVICE_HEARTBEAT_HMI: &str = "shield/heartbeat/hmi";
/// Hardware adapter heartbeat.
pub const SERVICE_HEARTBEAT_ADAPTER: &str = "shield/heartbeat/adapter";
/// Operator requests (request-response; HMI = client, controller = server).
pub const SERVICE_OPERATOR_REQUEST: &str = "shield/operator/request";
/// The controller's [`LinkParams`](crate::LinkParams) (latest value).
pub const SERVICE_LINK_PARAMS: &str = "shield/controller/link-params";
/// Event: a new measurement was published (lockstep; plant side notifies).
pub const EVENT_MEASUREMENT_READY: &str = "shield/plant/measurement-ready";
/// Event: a new command was published (lockstep; controller notifies).
pub const EVENT_COMMAND_READY: &str = "shield/controller/command-ready";

/// Environment variable holding the IPC prefix tag of a stack (see [`node_config_with_prefix`]).
pub const SHIELD_IPC_PREFIX: &str = "SHIELD_IPC_PREFIX";
/// Tag used when [`SHIELD_IPC_PREFIX`] is not set.
pub const DEFAULT_PREFIX_TAG: &str = "default";
/// Maximum length of a prefix tag.
pub const MAX_PREFIX_TAG_LEN: usize = 48;

/// Heartbeat service name of a role.
#[must_use]
pub const fn heartbeat_service(role: crate::Role) -> &'static str {
    match role {
        crate::Role::Controller => SERVICE_HEARTBEAT_CONTROLLER,
        crate::Role::Emulator => SERVICE_HEARTBEAT_EMULATOR,
        crate::Role::Hmi => SERVICE_HEARTBEAT_HMI,
        crate::Role::Adapter => SERVICE_HEARTBEAT_ADAPTER,
    }
}

/// A prefix tag that cannot be used to isolate a stack.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PrefixError {
    /// The tag is empty.
    Empty,
    /// The tag is longer than [`MAX_PREFIX_TAG_LEN`].
    TooLong(usize),
    /// The tag contains a character outside `[A-Za-z0-9-]`.
    InvalidChar(char),
}

impl fmt::Display for PrefixError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PrefixError::Empty => write!(f, "IPC prefix tag is empty"),
            PrefixError::TooLong(n) => write!(
                f,
                "IPC prefix tag is {n} characters long, at most {MAX_PREFIX_TAG_LEN} allowed"
            ),
            PrefixError::InvalidChar(c) => write!(
                f,
                "IPC prefix tag contains {c:?}; only ASCII letters, digits and '-' are allowed"
            ),
        }
    }
}

impl std::error::Error for PrefixError {}

/// The iceoryx2 file prefix for a tag: `shield_<tag>_`.
///
/// iceoryx2 lists its resources by *string prefix* (it strips the prefix from file names), so
/// one stack's prefix must never be a string prefix of another's. Tags therefore may not
/// contain `_`: then `shield_<a>_` is a prefix of `shield_<b>_` only if `a == b`.
pub fn iceoryx2_prefix(tag: &str) -> Result<String, PrefixError> {
    if tag.is_empty() {
        return Err(PrefixError::Empty);
    }
    if tag.len() > MAX_PREFIX_TAG_LEN {
        return Err(PrefixError::TooLong(tag.len()));
    }
    if let Some(c) = tag
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '-'))
    {
        return Err(PrefixError::InvalidChar(c));
    }
    Ok(format!("shield_{tag}_"))
}

/// An iceoryx2 config whose resources are isolated by `tag`.
///
/// Sets `config.global.prefix` to `shield_<tag>_`. The prefix is applied by iceoryx2 0.10 to
/// *every* resource (shared memory in `/dev/shm`, the unix datagram sockets of events, the
/// service / node files under the root path), so it alone separates stacks. The root path
/// (`config.global.root_path()`, default `/tmp/iceoryx2/`) is left unchanged on purpose: it
/// is only a directory hint (ignored for POSIX shared memory), and event sockets live there, so
/// a long root path would push socket paths towards the 108-byte `sun_path` limit.
///
/// Based on `Config::default()` (not `Config::global_config()`) so that no `iceoryx2.toml`
/// lying around changes the behaviour of our processes or tests.
pub fn node_config_with_prefix(tag: &str) -> Result<Config, PrefixError> {
    let prefix = iceoryx2_prefix(tag)?;
    let mut config = Config::default();
    // iceoryx2_prefix guarantees a valid, short file name, so this cannot fail; map anyway.
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|_| PrefixError::TooLong(prefix.len()))?;
    Ok(config)
}

/// The prefix tag from [`SHIELD_IPC_PREFIX`], or [`DEFAULT_PREFIX_TAG`] when unset/empty.
#[must_use]
pub fn prefix_tag_from_env() -> String {
    prefix_tag(std::env::var(SHIELD_IPC_PREFIX).ok().as_deref(), "").0
}

/// Where the prefix tag of a process came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PrefixSource {
    /// The [`SHIELD_IPC_PREFIX`] environment variable.
    Env,
    /// `ipc.prefix` of the configuration.
    Config,
    /// Neither: [`DEFAULT_PREFIX_TAG`].
    Default,
}

impl fmt::Display for PrefixSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PrefixSource::Env => SHIELD_IPC_PREFIX,
            PrefixSource::Config => "ipc.prefix",
            PrefixSource::Default => "default",
        })
    }
}

/// The one prefix rule of every process: a non-empty [`SHIELD_IPC_PREFIX`]
/// (`env`), else a non-empty `ipc.prefix` of the config, else
/// [`DEFAULT_PREFIX_TAG`]. Pure, so it is tested without the environment.
#[must_use]
pub fn prefix_tag(env: Option<&str>, config_prefix: &str) -> (String, PrefixSource) {
    match env {
        Some(v) if !v.is_empty() => (v.to_owned(), PrefixSource::Env),
        _ if !config_prefix.is_empty() => (config_prefix.to_owned(), PrefixSource::Config),
        _ => (DEFAULT_PREFIX_TAG.to_owned(), PrefixSource::Default),
    }
}

/// [`prefix_tag`] with [`SHIELD_IPC_PREFIX`] read from the environment.
#[must_use]
pub fn prefix_tag_for(config_prefix: &str) -> (String, PrefixSource) {
    prefix_tag(
        std::env::var(SHIELD_IPC_PREFIX).ok().as_deref(),
        config_prefix,
    )
}

/// A throw-away iceoryx2 domain for tests: a config under a prefix unique to this process,
/// call and time, that removes the domain's last leftover when dropped.
///
/// iceoryx2 0.10 removes all node, port and service resources when they are dropped, except
/// the 16-byte persistent node counter `/dev/shm/<prefix><hash>_node.0_10_0.global_mgmt`
/// (created with `has_ownership(false)`). A fixed production prefix leaves exactly one such
/// file, but every unique test prefix would leave another; `Drop` removes it.
///
/// Create the domain *before* the nodes that use it so that it is dropped *after* them.
#[derive(Debug)]
pub struct IsolatedDomain {
    tag: String,
    config: Config,
}

impl IsolatedDomain {
    /// A new domain; `label` (letters, digits, '-') is put into the tag for readability.
    pub fn new(label: &str) -> Result<Self, PrefixError> {
        use std::sync::atomic::{AtomicU32, Ordering};
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let tag = format!(
            "{label}-{}-{}-{nanos}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        );
        let config = node_config_with_prefix(&tag)?;
        Ok(Self { tag, config })
    }

    /// The prefix tag (pass it to a child process via [`SHIELD_IPC_PREFIX`]).
    #[must_use]
    pub fn tag(&self) -> &str {
        &self.tag
    }

    /// The isolated config.
    #[must_use]
    pub fn config(&self) -> &Config {
        &self.config
    }
}

impl Drop for IsolatedDomain {
    fn drop(&mut self) {
        // SAFETY: the prefix is unique to this process (pid + counter + time), so no other
        // process uses the domain; the caller drops the domain after its nodes. Removal uses
        // iceoryx2's (doc-hidden) testing API, the only public way in 0.10.0.
        let _ =
            unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&self.config) };
    }
}

/// Failure while setting up iceoryx2 nodes or services.
#[derive(Debug)]
pub enum IpcError {
    /// The prefix tag is not valid.
    Prefix(PrefixError),
    /// A node or service name is not valid for iceoryx2.
    InvalidName(String),
    /// The node could not be created.
    Node(NodeCreationFailure),
    /// A publish-subscribe service could not be opened or created.
    PublishSubscribe(&'static str, PublishSubscribeOpenOrCreateError),
    /// An event service could not be opened or created.
    Event(&'static str, EventOpenOrCreateError),
    /// A request-response service could not be opened or created.
    RequestResponse(&'static str, RequestResponseOpenOrCreateError),
    /// A blackboard could not be created or opened.
    Blackboard(&'static str, String),
    /// A publisher or subscriber of the named service could not be created.
    Port(&'static str, String),
}

impl fmt::Display for IpcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IpcError::Prefix(e) => write!(f, "{e}"),
            IpcError::InvalidName(n) => write!(f, "invalid iceoryx2 name {n:?}"),
            IpcError::Node(e) => write!(f, "cannot create iceoryx2 node: {e:?}"),
            IpcError::PublishSubscribe(n, e) => {
                write!(f, "cannot open publish-subscribe service {n:?}: {e:?}")
            }
            IpcError::Event(n, e) => write!(f, "cannot open event service {n:?}: {e:?}"),
            IpcError::RequestResponse(n, e) => {
                write!(f, "cannot open request-response service {n:?}: {e:?}")
            }
            IpcError::Blackboard(n, e) => write!(f, "cannot open blackboard {n:?}: {e}"),
            IpcError::Port(n, e) => write!(f, "cannot create a port of {n:?}: {e}"),
        }
    }
}

impl std::error::Error for IpcError {}

impl From<PrefixError> for IpcError {
    fn from(e: PrefixError) -> Self {
        IpcError::Prefix(e)
    }
}

/// Creates an `ipc::Service` node named `name` with `config`, with iceoryx2's own signal
/// handling disabled (our processes install their own SIGINT/SIGTERM handling).
///
/// A node (and its ports) is `Send` only as the node; `ipc::Service` ports are single-threaded
/// (`Rc` inside), so create ports in the thread that uses them.
pub fn create_node(config: &Config, name: &str) -> Result<Node<ipc::Service>, IpcError> {
    let node_name = NodeName::new(name).map_err(|_| IpcError::InvalidName(name.to_owned()))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(IpcError::Node)
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|_| IpcError::InvalidName(name.to_owned()))
}

/// QoS of a publish-subscribe service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PubSubQos {
    /// Subscriber buffer size (1 = only the newest sample is kept).
    pub subscriber_max_buffer_size: usize,
    /// Samples a subscriber may hold at once.
    pub subscriber_max_borrowed_samples: usize,
    /// Samples delivered to a late-joining subscriber.
    pub history_size: usize,
    /// Maximum number of publishers (1 = single writer enforced by iceoryx2).
    pub max_publishers: usize,
    /// Maximum number of subscribers.
    pub max_subscribers: usize,
    /// Maximum number of nodes that may open the service.
    pub max_nodes: usize,
}

/// "Latest value" semantics for cyclic state topics: the subscriber keeps only the newest
/// sample, the publisher overwrites (safe overflow, never blocks), one writer only, and a late
/// subscriber gets the last sample (check its `t_valid_ns` age before use!).
pub const QOS_LATEST: PubSubQos = PubSubQos {
    subscriber_max_buffer_size: 1,
    subscriber_max_borrowed_samples: 2,
    history_size: 1,
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
};

/// Opens or creates a publish-subscribe service of `T` with `qos`; safe overflow is always on.
pub fn open_pubsub<T>(
    node: &Node<ipc::Service>,
    name: &'static str,
    qos: &PubSubQos,
) -> Result<publish_subscribe::PortFactory<ipc::Service, T, ()>, IpcError>
where
    T: core::fmt::Debug + ZeroCopySend + 'static,
{
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(qos.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
        .history_size(qos.history_size)
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .max_nodes(qos.max_nodes)
        .open_or_create()
        .map_err(|e| IpcError::PublishSubscribe(name, e))
}

/// Opens or creates an event service (used for lockstep "data ready" signalling).
pub fn open_event(
    node: &Node<ipc::Service>,
    name: &'static str,
) -> Result<event::PortFactory<ipc::Service>, IpcError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(4)
        .max_listeners(4)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| IpcError::Event(name, e))
}

/// The port factory type of the operator request-response service.
pub type OperatorService =
    request_response::PortFactory<ipc::Service, OperatorRequest, (), OperatorResponse, ()>;

/// Opens or creates the operator request-response service [`SERVICE_OPERATOR_REQUEST`].
///
/// Safe overflow on both directions, so neither the HMI (client) nor the controller (server)
/// ever blocks on a full buffer; one server only.
pub fn open_operator_service(node: &Node<ipc::Service>) -> Result<OperatorService, IpcError> {
    let name = SERVICE_OPERATOR_REQUEST;
    node.service_builder(&service_name(name)?)
        .request_response::<OperatorRequest, OperatorResponse>()
        .enable_safe_overflow_for_requests(true)
        .enable_safe_overflow_for_responses(true)
        .max_servers(1)
        .max_clients(4)
        .max_active_requests_per_client(4)
        .max_response_buffer_size(2)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| IpcError::RequestResponse(name, e))
}

/// The port factory type of a single-value blackboard keyed by `u64` 0.
pub type Board = blackboard::PortFactory<ipc::Service, u64>;

/// Creates the blackboard `name` holding one `T` under key 0 (the writer side owns it).
///
/// The blackboard is the allocation-free way to publish a cyclic latest value in
/// iceoryx2 0.10: `update_with_copy` never allocates, while every publish-subscribe
/// loan does (see docs/notes-iceoryx2.md). Readers check freshness from the data's
/// `seq` / `t_valid_ns`.
pub fn create_board<T>(
    node: &Node<ipc::Service>,
    name: &'static str,
    initial: T,
) -> Result<Board, IpcError>
where
    T: Copy + core::fmt::Debug + ZeroCopySend + 'static,
{
    node.service_builder(&service_name(name)?)
        .blackboard_creator::<u64>()
        .max_readers(8)
        .max_nodes(16)
        .add::<T>(0, initial)
        .create()
        .map_err(|e| IpcError::Blackboard(name, format!("{e:?}")))
}

/// Opens the existing blackboard `name` (fails while its writer has not created it).
pub fn open_board(node: &Node<ipc::Service>, name: &'static str) -> Result<Board, IpcError> {
    node.service_builder(&service_name(name)?)
        .blackboard_opener::<u64>()
        .max_readers(8)
        .max_nodes(16)
        .open()
        .map_err(|e| IpcError::Blackboard(name, format!("{e:?}")))
}

/// The controller's published [`LinkParams`](crate::LinkParams) and their
/// publisher: created before the plant link is opened, re-sent with every
/// heartbeat so a late peer sees them at once (history 1).
#[derive(Debug)]
pub struct LinkParamsPublisher {
    _service: publish_subscribe::PortFactory<ipc::Service, crate::LinkParams, ()>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, crate::LinkParams, ()>,
    params: crate::LinkParams,
}

impl LinkParamsPublisher {
    /// Open the service and publish `params` once.
    pub fn open(node: &Node<ipc::Service>, params: crate::LinkParams) -> Result<Self, IpcError> {
        let service = open_pubsub::<crate::LinkParams>(node, SERVICE_LINK_PARAMS, &QOS_LATEST)?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::Port(SERVICE_LINK_PARAMS, format!("{e:?}")))?;
        let mut p = Self {
            _service: service,
            publisher,
            params,
        };
        p.publish(0);
        Ok(p)
    }

    /// Publish again, stamped `now_ns` (lost sends are re-sent next time).
    pub fn publish(&mut self, now_ns: u64) {
        self.params.seq += 1;
        self.params.t_valid_ns = now_ns;
        let _ = self.publisher.send_copy(self.params);
    }
}

/// The peer side: the emulator (an adapter) and the HMI watch the
/// controller's [`LinkParams`](crate::LinkParams) and compare them with
/// their own each time a new controller appears.
#[derive(Debug)]
pub struct LinkParamsWatch {
    _service: publish_subscribe::PortFactory<ipc::Service, crate::LinkParams, ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, crate::LinkParams, ()>,
    ours: crate::LinkParams,
    checked_pid: Option<u32>,
}

impl LinkParamsWatch {
    /// Subscribe (creating the service if no controller runs yet).
    pub fn open(node: &Node<ipc::Service>, ours: crate::LinkParams) -> Result<Self, IpcError> {
        let service = open_pubsub::<crate::LinkParams>(node, SERVICE_LINK_PARAMS, &QOS_LATEST)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| IpcError::Port(SERVICE_LINK_PARAMS, format!("{e:?}")))?;
        Ok(Self {
            _service: service,
            subscriber,
            ours,
            checked_pid: None,
        })
    }

    /// Check the newest parameters, if any arrived: `Ok(Some(pid))` when a
    /// new controller was seen and agrees, `Err` when it differs (refuse
    /// it), `Ok(None)` otherwise.
    pub fn poll(&mut self) -> Result<Option<u32>, crate::LinkMismatch> {
        let mut newest = None;
        while let Ok(Some(sample)) = self.subscriber.receive() {
            newest = Some(*sample.payload());
        }
        let Some(peer) = newest else {
            return Ok(None);
        };
        self.ours.check_peer(&peer, "controller")?;
        if self.checked_pid == Some(peer.pid) {
            return Ok(None);
        }
        self.checked_pid = Some(peer.pid);
        Ok(Some(peer.pid))
    }
}

/// What the link-parameter watch saw.
#[derive(Debug)]
pub enum LinkEvent {
    /// A (new) controller of this pid publishes parameters equal to ours.
    Agreed(u32),
    /// A controller publishes other parameters: refuse it (the watch ends).
    Refused(crate::LinkMismatch),
    /// The watch could not be set up (the watch ends; nothing is checked).
    Unavailable(IpcError),
}

/// How often [`watch_link_params`] looks for a (new) controller.
pub const LINK_CHECK_INTERVAL: std::time::Duration = std::time::Duration::from_millis(5);

/// Watch the controller's [`LinkParams`](crate::LinkParams) on a thread of
/// its own (node `node_name`) until `stop` is set, telling `on_event` what
/// it sees. The one connect check of the emulator, adapters and the HMI.
pub fn watch_link_params(
    config: Config,
    node_name: &'static str,
    ours: crate::LinkParams,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    mut on_event: impl FnMut(LinkEvent) + Send + 'static,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    use std::sync::atomic::Ordering;
    std::thread::Builder::new()
        .name("link-check".into())
        .spawn(move || {
            let watch = create_node(&config, node_name)
                .and_then(|node| LinkParamsWatch::open(&node, ours).map(|w| (node, w)));
            let (_node, mut watch) = match watch {
                Ok(w) => w,
                Err(e) => return on_event(LinkEvent::Unavailable(e)),
            };
            while !stop.load(Ordering::Acquire) {
                match watch.poll() {
                    Ok(Some(pid)) => on_event(LinkEvent::Agreed(pid)),
                    Ok(None) => {}
                    Err(m) => return on_event(LinkEvent::Refused(m)),
                }
                std::thread::sleep(LINK_CHECK_INTERVAL);
            }
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefix_rule_env_then_config_then_default() {
        assert_eq!(prefix_tag(Some("a"), "b"), ("a".into(), PrefixSource::Env));
        assert_eq!(
            prefix_tag(Some(""), "b"),
            ("b".into(), PrefixSource::Config)
        );
        assert_eq!(prefix_tag(None, "b"), ("b".into(), PrefixSource::Config));
        assert_eq!(
            prefix_tag(None, ""),
            (DEFAULT_PREFIX_TAG.into(), PrefixSource::Default)
        );
        assert_eq!(PrefixSource::Env.to_string(), SHIELD_IPC_PREFIX);
    }

    #[test]
    fn prefix_validation() {
        assert_eq!(iceoryx2_prefix("t-1"), Ok("shield_t-1_".to_owned()));
        assert_eq!(iceoryx2_prefix(""), Err(PrefixError::Empty));
        assert_eq!(iceoryx2_prefix("a_b"), Err(PrefixError::InvalidChar('_')));
        assert_eq!(iceoryx2_prefix("a/b"), Err(PrefixError::InvalidChar('/')));
        assert!(matches!(
            iceoryx2_prefix(&"x".repeat(MAX_PREFIX_TAG_LEN + 1)),
            Err(PrefixError::TooLong(_))
        ));
    }

    #[test]
    fn config_carries_prefix() {
        let c = node_config_with_prefix("abc").expect("valid tag");
        assert_eq!(c.global.prefix.as_str(), "shield_abc_");
        assert_eq!(c.global.root_path(), Config::default().global.root_path());
    }

    #[test]
    fn service_names_are_valid() {
        for n in [
            SERVICE_MEASUREMENT,
            SERVICE_COMMAND,
            SERVICE_TELEMETRY,
            SERVICE_HEARTBEAT_CONTROLLER,
            SERVICE_HEARTBEAT_EMULATOR,
            SERVICE_HEARTBEAT_HMI,
            SERVICE_HEARTBEAT_ADAPTER,
            SERVICE_OPERATOR_REQUEST,
            SERVICE_LINK_PARAMS,
            EVENT_MEASUREMENT_READY,
            EVENT_COMMAND_READY,
        ] {
            assert!(ServiceName::new(n).is_ok(), "{n}");
        }
    }
}
