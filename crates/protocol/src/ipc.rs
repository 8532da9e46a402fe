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

/// An iceoryx2 config whose resources are isolated by `tag`, under iceoryx2's default root
/// directory (`/tmp/iceoryx2/`): [`node_config`] with an empty root directory.
pub fn node_config_with_prefix(tag: &str) -> Result<Config, PrefixError> {
    node_config(tag, "").map_err(|e| match e {
        NodeConfigError::Prefix(p) => p,
        // An empty root directory is never checked, so this arm is unreachable.
        NodeConfigError::RootDir(_) => PrefixError::Empty,
    })
}

/// An iceoryx2 config whose resources are isolated by `tag` and whose files live under
/// `root_dir` ("" = iceoryx2's default, `/tmp/iceoryx2/`).
///
/// Sets `config.global.prefix` to `shield_<tag>_`. The prefix is applied by iceoryx2 0.10 to
/// *every* resource (shared memory in `/dev/shm`, the unix datagram sockets of events, the
/// service / node files under the root path), so it alone separates stacks. The root
/// directory (`config.global.set_root_path`) only moves the sockets and the service / node
/// files (POSIX shared memory ignores it); every process of a stack must use the same one,
/// and it is checked with [`check_root_dir`] so that no event socket path exceeds `sun_path`.
///
/// Based on `Config::default()` (not `Config::global_config()`) so that no `iceoryx2.toml`
/// lying around changes the behaviour of our processes or tests.
pub fn node_config(tag: &str, root_dir: &str) -> Result<Config, NodeConfigError> {
    let prefix = iceoryx2_prefix(tag).map_err(NodeConfigError::Prefix)?;
    let mut config = Config::default();
    // iceoryx2_prefix guarantees a valid, short file name, so this cannot fail; map anyway.
    config.global.prefix = FileName::new(prefix.as_bytes())
        .map_err(|_| NodeConfigError::Prefix(PrefixError::TooLong(prefix.len())))?;
    if !root_dir.is_empty() {
        check_root_dir(root_dir, tag).map_err(NodeConfigError::RootDir)?;
        // Trailing separator as in iceoryx2's own default ("/tmp/iceoryx2/").
        let with_sep = format!("{}/", root_dir.trim_end_matches('/'));
        let path = Path::new(with_sep.as_bytes())
            .map_err(|_| NodeConfigError::RootDir(RootDirError::NotAPath))?;
        config.global.set_root_path(&path);
    }
    Ok(config)
}

/// Environment variable that overrides `ipc.root_dir` (the units set it, so that the three
/// processes agree whatever their configuration files say), as [`SHIELD_IPC_PREFIX`] does for
/// the prefix.
pub const SHIELD_IPC_ROOT_DIR: &str = "SHIELD_IPC_ROOT_DIR";

/// The `sun_path` size of a Unix socket address on Linux, terminating NUL included.
pub const SUN_PATH_LEN: usize = 108;

/// Digits of the longest event socket name: iceoryx2 0.10 names a listener's socket after its
/// `u128` id in decimal (`service/naming_scheme.rs`, `event_concept_name`).
const LISTENER_ID_DIGITS: usize = 39;
/// Suffix of an event socket (`config.global.service.event_connection_suffix`).
const EVENT_SUFFIX: &str = ".event";

/// Length of the longest event socket path iceoryx2 0.10 creates under `root_dir` for `tag`:
/// `<root_dir>/shield_<tag>_<u128 listener id><.event>` (events are the only Unix sockets; the
/// other resources are files and shared memory, whose limit is 255 bytes).
#[must_use]
pub fn longest_socket_path(root_dir: &str, tag: &str) -> usize {
    let root = if root_dir.is_empty() {
        "/tmp/iceoryx2"
    } else {
        root_dir.trim_end_matches('/')
    };
    // "shield_" + tag + "_", as iceoryx2_prefix builds it.
    let prefix = "shield_".len() + tag.len() + 1;
    root.len() + 1 + prefix + LISTENER_ID_DIGITS + EVENT_SUFFIX.len()
}

/// A root directory iceoryx2 cannot use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RootDirError {
    /// Not an absolute path.
    NotAbsolute,
    /// Not a path iceoryx2 accepts (NUL or control characters).
    NotAPath,
    /// An event socket path would not fit a Unix socket address.
    SocketPathTooLong {
        /// Bytes of the longest socket path.
        longest: usize,
        /// Bytes allowed ([`SUN_PATH_LEN`] less the terminating NUL).
        max: usize,
        /// The prefix tag it was computed for.
        tag: String,
    },
}

impl fmt::Display for RootDirError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RootDirError::NotAbsolute => {
                write!(f, "must be \"\" (iceoryx2's default) or an absolute path")
            }
            RootDirError::NotAPath => write!(
                f,
                "must be a path without NUL or control characters, or \"\" (iceoryx2's default)"
            ),
            RootDirError::SocketPathTooLong { longest, max, tag } => write!(
                f,
                "too long: the longest iceoryx2 event socket under it (prefix tag {tag:?}) is \
                 {longest} bytes, a Unix socket path holds at most {max}; use a shorter directory \
                 (e.g. /run/shield-plc) or prefix tag"
            ),
        }
    }
}

impl std::error::Error for RootDirError {}

/// [`check_root_dir`] for the prefix tag a process with `ipc.prefix = config_prefix`
/// will use ([`prefix_tag_for`]), as the check `shield_config::ConfigFile::ipc_root_dir`
/// applies.
pub fn check_config_root_dir(root_dir: &str, config_prefix: &str) -> Result<(), RootDirError> {
    let (tag, _) = prefix_tag_for(config_prefix);
    check_root_dir(root_dir, &tag)
}

/// Check `root_dir` ("" = iceoryx2's default, always fine) for prefix tag `tag`: an absolute
/// path that iceoryx2 accepts, under which the longest event socket path
/// ([`longest_socket_path`]) still fits `sun_path` with its NUL.
pub fn check_root_dir(root_dir: &str, tag: &str) -> Result<(), RootDirError> {
    if root_dir.is_empty() {
        return Ok(());
    }
    if !root_dir.starts_with('/') {
        return Err(RootDirError::NotAbsolute);
    }
    if root_dir.chars().any(char::is_control) {
        return Err(RootDirError::NotAPath);
    }
    let longest = longest_socket_path(root_dir, tag);
    let max = SUN_PATH_LEN - 1;
    if longest > max {
        return Err(RootDirError::SocketPathTooLong {
            longest,
            max,
            tag: tag.to_owned(),
        });
    }
    Ok(())
}

/// Where the root directory of a process came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RootDirSource {
    /// The [`SHIELD_IPC_ROOT_DIR`] environment variable.
    Env,
    /// `ipc.root_dir` of the configuration (also when it is "", iceoryx2's default).
    Config,
}

impl fmt::Display for RootDirSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RootDirSource::Env => SHIELD_IPC_ROOT_DIR,
            RootDirSource::Config => "ipc.root_dir",
        })
    }
}

/// The root directory rule of every process: a non-empty [`SHIELD_IPC_ROOT_DIR`] (`env`),
/// else `ipc.root_dir` of the config ("" = iceoryx2's default). Pure.
#[must_use]
pub fn root_dir(env: Option<&str>, config_root_dir: &str) -> (String, RootDirSource) {
    match env {
        Some(v) if !v.is_empty() => (v.to_owned(), RootDirSource::Env),
        _ => (config_root_dir.to_owned(), RootDirSource::Config),
    }
}

/// [`root_dir`] with [`SHIELD_IPC_ROOT_DIR`] read from the environment.
#[must_use]
pub fn root_dir_for(config_root_dir: &str) -> (String, RootDirSource) {
    root_dir(
        std::env::var(SHIELD_IPC_ROOT_DIR).ok().as_deref(),
        config_root_dir,
    )
}

/// The iceoryx2 settings of a process, resolved from its environment and configuration.
#[derive(Debug, Clone)]
pub struct ResolvedIpc {
    /// The prefix tag.
    pub tag: String,
    /// Where the tag came from.
    pub tag_source: PrefixSource,
    /// The root directory ("" = iceoryx2's default).
    pub root_dir: String,
    /// Where the root directory came from.
    pub root_source: RootDirSource,
    /// The node config built from both.
    pub config: Config,
}

/// Why [`resolve_node_config`] refused: the value, where it came from and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ResolveError {
    /// The prefix tag (from [`SHIELD_IPC_PREFIX`], `ipc.prefix` or the default).
    #[error("IPC prefix {tag:?} (from {from}): {error}")]
    Prefix {
        /// The tag.
        tag: String,
        /// Where it came from.
        from: PrefixSource,
        /// What is wrong with it.
        #[source]
        error: PrefixError,
    },
    /// The root directory (from [`SHIELD_IPC_ROOT_DIR`] or `ipc.root_dir`).
    #[error("{from} = {root_dir:?}: {error}")]
    RootDir {
        /// The directory.
        root_dir: String,
        /// Where it came from.
        from: RootDirSource,
        /// What is wrong with it.
        #[source]
        error: RootDirError,
    },
}

/// [`node_config`] for the tag of [`prefix_tag_for`] and the root directory of
/// [`root_dir_for`]; the error names the variable or key and the value.
pub fn resolve_node_config(
    config_prefix: &str,
    config_root_dir: &str,
) -> Result<ResolvedIpc, ResolveError> {
    let (tag, tag_source) = prefix_tag_for(config_prefix);
    let (root_dir, root_source) = root_dir_for(config_root_dir);
    match node_config(&tag, &root_dir) {
        Ok(config) => Ok(ResolvedIpc {
            tag,
            tag_source,
            root_dir,
            root_source,
            config,
        }),
        Err(NodeConfigError::Prefix(error)) => Err(ResolveError::Prefix {
            tag,
            from: tag_source,
            error,
        }),
        Err(NodeConfigError::RootDir(error)) => Err(ResolveError::RootDir {
            root_dir,
            from: root_source,
            error,
        }),
    }
}

/// Why [`node_config`] refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NodeConfigError {
    /// The prefix tag.
    Prefix(PrefixError),
    /// The root directory.
    RootDir(RootDirError),
}

impl fmt::Display for NodeConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NodeConfigError::Prefix(e) => write!(f, "{e}"),
            NodeConfigError::RootDir(e) => write!(f, "iceoryx2 root directory {e}"),
        }
    }
}

impl std::error::Error for NodeConfigError {}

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
    fn config_carries_root_dir() {
        let c = node_config("abc", "/run/shield-plc").expect("valid");
        assert_eq!(c.global.prefix.as_str(), "shield_abc_");
        assert_eq!(c.global.root_path().to_string(), "/run/shield-plc/");
        let c = node_config("abc", "/run/shield-plc/").expect("valid");
        assert_eq!(c.global.root_path().to_string(), "/run/shield-plc/");
        assert_eq!(
            c.global.service_dir().to_string(),
            "/run/shield-plc/services"
        );
        let c = node_config("abc", "").expect("valid");
        assert_eq!(c.global.root_path(), Config::default().global.root_path());
    }

    #[test]
    fn root_dir_validation() {
        assert_eq!(check_root_dir("", "plc"), Ok(()));
        assert_eq!(check_root_dir("/run/shield-plc", "plc"), Ok(()));
        assert_eq!(
            check_root_dir("run/shield-plc", "plc"),
            Err(RootDirError::NotAbsolute)
        );
        assert_eq!(
            check_root_dir("/run/a\nb", "plc"),
            Err(RootDirError::NotAPath)
        );
        // The formula against iceoryx2's default root and a name it really creates:
        // /tmp/iceoryx2/shield_t25919-linkparams_396141290972600295070709626303.event
        // has a 30-digit id; the longest has 39.
        let seen = "/tmp/iceoryx2/shield_t25919-linkparams_396141290972600295070709626303.event";
        assert_eq!(
            longest_socket_path("/tmp/iceoryx2/", "t25919-linkparams"),
            seen.len() + 9
        );
        assert_eq!(longest_socket_path("", "t25919-linkparams"), seen.len() + 9);
        // The boundary: 107 bytes fit, 108 do not.
        // "/" + name: the socket name under the root, without the root.
        let name = longest_socket_path("/", "plc") - 1;
        let root_len = SUN_PATH_LEN - 1 - 1 - name;
        let fits = format!("/{}", "d".repeat(root_len - 1));
        assert_eq!(longest_socket_path(&fits, "plc"), SUN_PATH_LEN - 1);
        assert_eq!(check_root_dir(&fits, "plc"), Ok(()));
        let long = format!("{fits}d");
        assert_eq!(
            check_root_dir(&long, "plc"),
            Err(RootDirError::SocketPathTooLong {
                longest: SUN_PATH_LEN,
                max: SUN_PATH_LEN - 1,
                tag: "plc".into()
            })
        );
        assert!(matches!(
            node_config("plc", &long),
            Err(NodeConfigError::RootDir(
                RootDirError::SocketPathTooLong { .. }
            ))
        ));
        // A long tag is what makes a root too long.
        let tag = "x".repeat(MAX_PREFIX_TAG_LEN);
        assert!(check_root_dir("/run/shield-plc", &tag).is_err());
    }

    #[test]
    fn resolve_and_config_errors_name_what_failed() {
        assert_eq!(
            check_config_root_dir("relative/dir", "p"),
            Err(RootDirError::NotAbsolute)
        );
        assert!(matches!(
            check_config_root_dir(&format!("/{}", "d".repeat(100)), "p"),
            Err(RootDirError::SocketPathTooLong { .. })
        ));
        assert_eq!(check_config_root_dir("/run/shield-plc", "p"), Ok(()));
        let e = ResolveError::RootDir {
            root_dir: "rel".into(),
            from: RootDirSource::Env,
            error: RootDirError::NotAbsolute,
        };
        assert_eq!(
            e.to_string(),
            "SHIELD_IPC_ROOT_DIR = \"rel\": must be \"\" (iceoryx2's default) or an absolute path"
        );
        let e = ResolveError::Prefix {
            tag: "a_b".into(),
            from: PrefixSource::Config,
            error: PrefixError::InvalidChar('_'),
        };
        assert!(
            e.to_string()
                .starts_with("IPC prefix \"a_b\" (from ipc.prefix): ")
        );
        assert!(std::error::Error::source(&e).is_some());
    }

    #[test]
    fn root_dir_rule_env_then_config() {
        assert_eq!(
            root_dir(Some("/a"), "/b"),
            ("/a".into(), RootDirSource::Env)
        );
        assert_eq!(
            root_dir(Some(""), "/b"),
            ("/b".into(), RootDirSource::Config)
        );
        assert_eq!(root_dir(None, ""), (String::new(), RootDirSource::Config));
        assert_eq!(RootDirSource::Config.to_string(), "ipc.root_dir");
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
