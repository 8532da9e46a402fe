//! The OPC UA server for the machine's SCADA (async-opcua): a machine object with its
//! identification, the controller's values with engineering units and ranges refreshed
//! from the telemetry stream, the operator methods, and an event on every safe-state
//! entry and exit.
//!
//! It lives in the bridge's process and runtime because its methods must be exactly the
//! web's commands: the same accounts and failed-login limits ([`App::verify_login`]), the
//! same rate limit ([`App::take_rate_token`]), the same value check ([`check_velocity`]),
//! the same path to the controller, audit and counters ([`App::dispatch`]). The
//! controller never waits for it: it reads the snapshot the iceoryx2 thread keeps.
//!
//! Security: SignAndEncrypt endpoints only (Basic256Sha256, Aes256_Sha256_RsaPss), plus
//! the None endpoint when `opcua.allow_none_security` is set, which offers anonymous
//! reads only (a password never travels unencrypted). The server's certificate is
//! created in the PKI directory on first start; a client's certificate lands in
//! `rejected/` and is trusted only once an administrator moves it to `trusted/`.
//! Anonymous sessions read and subscribe; methods are executable only for an account
//! whose role may command (operator, engineer), checked again at every call against the
//! users file as it is then.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use opcua::crypto::random;
use opcua::nodes::{BaseEventType, Event};
use opcua::server::address_space::{
    AccessLevel, AddressSpace, EventNotifier, MethodBuilder, ObjectBuilder, VariableBuilder,
};
use opcua::server::authenticator::{
    AuthManager, Password, UserToken, user_pass_security_policy_id,
};
use opcua::server::diagnostics::NamespaceMetadata;
use opcua::server::node_manager::memory::{
    InMemoryNodeManager, InMemoryNodeManagerBuilder, InMemoryNodeManagerImpl,
    InMemoryNodeManagerImplBuilder,
};
use opcua::server::node_manager::{MethodCall, RequestContext, ServerContext, WriteNode};
use opcua::server::{ANONYMOUS_USER_TOKEN_ID, ServerBuilder, ServerEndpoint, ServerHandle};
use opcua::sync::RwLock;
use opcua::types::{
    Argument, BuildInfo, DataTypeId, DataValue, DateTime, EUInformation, Error, ExtensionObject,
    LocalizedText, NodeId, ObjectId, ObjectTypeId, QualifiedName, Range, StatusCode, UAString,
    UserTokenPolicy, UserTokenType, VariableTypeId, Variant,
};
use shield_config::{MachineConfig, OpcuaConfig};
use shield_protocol::{ControllerTelemetry, OperatorAction, ResponseCode};
use tracing::Instrument;

use crate::readout::{active_fault_names, barrier_ratio, mode_name, safe_reason_name};
use crate::state::{CommandLabel, CommandResult, Snapshot};
use crate::users::Role;
use crate::web::{Actor, App, Command, Dispatched, check_velocity, label_of, record};

/// The namespace of the machine's nodes.
pub const NAMESPACE_URI: &str = "urn:shield-plc:thrust";
/// Prefix of the user tokens of password-authenticated accounts.
const USER_TOKEN_PREFIX: &str = "user:";
/// Where OPC UA logins come from in the failed-login limiter and the audit.
const SOURCE: &str = "opc.tcp";

/// Everything the server is built from.
#[derive(Debug, Clone)]
pub struct OpcuaSettings {
    /// `[opcua]`.
    pub cfg: OpcuaConfig,
    /// `opcua.pki_dir` resolved.
    pub pki_dir: PathBuf,
    /// `[machine]`.
    pub machine: MachineConfig,
    /// V_max [m/s] (the range of the velocity variables).
    pub velocity_max_mps: f64,
    /// P_max [N] (the range of the thrust variables).
    pub p_max_n: f64,
}

impl OpcuaSettings {
    /// The endpoint URL clients connect to.
    #[must_use]
    pub fn endpoint_url(&self) -> String {
        format!("opc.tcp://{}:{}/", self.cfg.host, self.cfg.port)
    }
}

// ------------------------------------------------------------------------- nodes

/// A unit of UNECE Recommendation 20, as OPC UA's EUInformation carries it.
#[derive(Debug, Clone, Copy)]
struct Unit {
    code: &'static str,
    symbol: &'static str,
    name: &'static str,
}

const NEWTON: Unit = Unit {
    code: "NEW",
    symbol: "N",
    name: "newton",
};
const METRE: Unit = Unit {
    code: "MTR",
    symbol: "m",
    name: "metre",
};
const METRE_PER_SECOND: Unit = Unit {
    code: "MTS",
    symbol: "m/s",
    name: "metre per second",
};
const SECOND: Unit = Unit {
    code: "SEC",
    symbol: "s",
    name: "second",
};
const ONE: Unit = Unit {
    code: "C62",
    symbol: "1",
    name: "one",
};

/// OPC UA Part 8: the UnitId of a UNECE common code is its (up to three) ASCII
/// characters packed big-endian.
fn unit_id(code: &str) -> i32 {
    code.bytes().fold(0i32, |acc, b| (acc << 8) | i32::from(b))
}

fn eu_information(u: Unit) -> EUInformation {
    EUInformation {
        namespace_uri: "http://www.opcfoundation.org/UA/units/un/cefact".into(),
        unit_id: unit_id(u.code),
        display_name: LocalizedText::new("en", u.symbol),
        description: LocalizedText::new("en", u.name),
    }
}

/// The normal range of an analog variable, from the configuration.
type RangeOf = fn(&OpcuaSettings) -> (f64, f64);

/// The value a node takes from one telemetry sample.
type Extract = fn(&ControllerTelemetry) -> Variant;

/// One served variable.
struct Point {
    /// Browse name, also the last part of its node id.
    name: &'static str,
    /// The object it belongs to ("Process", "Status", "Diagnostics").
    group: &'static str,
    data_type: DataTypeId,
    /// Analog: unit and normal range (EngineeringUnits, EURange).
    analog: Option<(Unit, RangeOf)>,
    /// An array of strings (ActiveFaults).
    array: bool,
    extract: Extract,
    description: &'static str,
}

fn f(x: f64) -> Variant {
    Variant::Double(x)
}

fn thrust_range(s: &OpcuaSettings) -> (f64, f64) {
    (0.0, s.p_max_n)
}
fn velocity_range(s: &OpcuaSettings) -> (f64, f64) {
    (0.0, s.velocity_max_mps)
}

/// Every variable of the machine, from the telemetry (one definition: the web's
/// decoders are reused for names and faults).
fn points() -> Vec<Point> {
    let mut all = process_points();
    all.extend(status_points());
    all.extend(diagnostics_points());
    all
}

/// A scalar analog variable (Double, with unit and normal range).
fn analog(
    name: &'static str,
    group: &'static str,
    unit: Unit,
    range: RangeOf,
    extract: Extract,
    description: &'static str,
) -> Point {
    Point {
        name,
        group,
        data_type: DataTypeId::Double,
        analog: Some((unit, range)),
        array: false,
        extract,
        description,
    }
}

/// A scalar variable without unit or range.
fn plain(
    name: &'static str,
    group: &'static str,
    data_type: DataTypeId,
    extract: Extract,
    description: &'static str,
) -> Point {
    Point {
        name,
        group,
        data_type,
        analog: None,
        array: false,
        extract,
        description,
    }
}

/// The "Process" object: thrust, displacement, velocity, barrier and load.
fn process_points() -> Vec<Point> {
    let mut process = thrust_and_position_points();
    process.extend(velocity_barrier_and_load_points());
    process
}

/// Process: thrust applied, demanded and its bound; displacement, reference and error.
fn thrust_and_position_points() -> Vec<Point> {
    vec![
        analog(
            "Thrust",
            "Process",
            NEWTON,
            thrust_range,
            |t| f(t.f_u_n),
            "thrust applied (commanded to the actuator) [N]",
        ),
        analog(
            "ThrustDemand",
            "Process",
            NEWTON,
            thrust_range,
            |t| f(t.f_u_law_n),
            "thrust the control law asks for, before the input constraint [N]",
        ),
        analog(
            "ThrustMax",
            "Process",
            NEWTON,
            thrust_range,
            |t| f(t.p_max_n),
            "P_max: the upper bound of the thrust [N]",
        ),
        analog(
            "Displacement",
            "Process",
            METRE,
            |_| (0.0, 10_000.0),
            |t| f(t.x1_m),
            "displacement x1 [m]",
        ),
        analog(
            "DisplacementReference",
            "Process",
            METRE,
            |_| (0.0, 10_000.0),
            |t| f(t.x1d_m),
            "displacement reference x1d [m]",
        ),
        analog(
            "TrackingError",
            "Process",
            METRE,
            |_| (-0.01, 0.01),
            |t| f(t.x1_m - t.x1d_m),
            "tracking error x1 - x1d [m]",
        ),
    ]
}

/// Process: velocity, its reference, set point and limit; barrier ratio; load estimate.
fn velocity_barrier_and_load_points() -> Vec<Point> {
    vec![
        analog(
            "Velocity",
            "Process",
            METRE_PER_SECOND,
            velocity_range,
            |t| f(t.x2_mps),
            "advance speed x2 [m/s]",
        ),
        analog(
            "VelocityReference",
            "Process",
            METRE_PER_SECOND,
            velocity_range,
            |t| f(t.x2d_mps),
            "velocity reference x2d [m/s]",
        ),
        analog(
            "VelocitySetpoint",
            "Process",
            METRE_PER_SECOND,
            velocity_range,
            |t| f(t.v_set_mps),
            "the operator's velocity set point [m/s]",
        ),
        analog(
            "VelocityLimit",
            "Process",
            METRE_PER_SECOND,
            velocity_range,
            |t| f(t.v_limit_mps),
            "highest speed the ground allows within the thrust range [m/s]",
        ),
        analog(
            "BarrierRatio",
            "Process",
            ONE,
            |_| (0.0, 1.0),
            |t| f(barrier_ratio(t)),
            "|eta2| / kb2: the barrier Lyapunov function trips at 1",
        ),
        analog(
            "LoadEstimate",
            "Process",
            NEWTON,
            thrust_range,
            |t| f(t.f_hat_n),
            "estimate of the earth pressure load [N] (NaN while unknown)",
        ),
    ]
}

/// The "Status" object: mode, safe state and reason, active faults, thrust limit.
fn status_points() -> Vec<Point> {
    vec![
        plain(
            "Mode",
            "Status",
            DataTypeId::String,
            |t| Variant::from(mode_name(t.mode).into_owned()),
            "command mode",
        ),
        plain(
            "SafeState",
            "Status",
            DataTypeId::Boolean,
            |t| Variant::Boolean(t.safe != 0),
            "the controller is in its safe state: an operator hold (the advance stopped) or a fault (the thrust held or ramped as safety.action says)",
        ),
        plain(
            "SafeReason",
            "Status",
            DataTypeId::String,
            |t| Variant::from(safe_reason_name(t.safe_reason).into_owned()),
            "why the safe state was entered (none when running)",
        ),
        Point {
            name: "ActiveFaults",
            group: "Status",
            data_type: DataTypeId::String,
            analog: None,
            array: true,
            extract: |t| {
                let names: Vec<UAString> = active_fault_names(t)
                    .into_iter()
                    .map(|n| UAString::from(n.into_owned()))
                    .collect();
                Variant::from(names)
            },
            description: "every active fault, the primary reason first",
        },
        plain(
            "ThrustLimited",
            "Status",
            DataTypeId::Boolean,
            |t| Variant::Boolean(t.thrust_limited != 0),
            "advancing thrust-limited (reported, not a fault)",
        ),
    ]
}

/// The "Diagnostics" object: the cycle's counters and wake-up latencies.
fn diagnostics_points() -> Vec<Point> {
    vec![
        plain(
            "SafeStateEntries",
            "Diagnostics",
            DataTypeId::UInt64,
            |t| Variant::UInt64(t.safe_state_entries),
            "safe-state entries since the controller started",
        ),
        plain(
            "Cycles",
            "Diagnostics",
            DataTypeId::UInt64,
            |t| Variant::UInt64(t.cycles),
            "control cycles run",
        ),
        plain(
            "Overruns",
            "Diagnostics",
            DataTypeId::UInt64,
            |t| Variant::UInt64(t.overruns),
            "cycles that ended after their deadline",
        ),
        plain(
            "SkippedCycles",
            "Diagnostics",
            DataTypeId::UInt64,
            |t| Variant::UInt64(t.skipped_cycles),
            "deadlines missed entirely",
        ),
        analog(
            "WakeLatencyP99",
            "Diagnostics",
            SECOND,
            |_| (0.0, 0.001),
            |t| f(t.wake_latency_p99_ns as f64 * 1e-9),
            "the cycle's wake-up latency, 99th percentile [s]",
        ),
        analog(
            "WakeLatencyMax",
            "Diagnostics",
            SECOND,
            |_| (0.0, 0.001),
            |t| f(t.wake_latency_max_ns as f64 * 1e-9),
            "the cycle's largest wake-up latency [s]",
        ),
    ]
}

fn node(ns: u16, path: &str) -> NodeId {
    NodeId::new(ns, format!("Machine/{path}"))
}

/// The machine object's id.
fn machine_node(ns: u16) -> NodeId {
    NodeId::new(ns, "Machine")
}

/// `Hold()`: what an operator HOLD does (the same as the HMI's HOLD button).
pub const HOLD_DESCRIPTION: &str = "stop the advance: the thrust ramps at safety.stop_rate_n_per_s \
    to the standstill holding thrust (earth pressure + Coulomb friction) and a trim holds the \
    shield still; ended only by Resume. A fault's safe state is different: it holds or ramps \
    the thrust as safety.action says";
/// `Resume()`.
pub const RESUME_DESCRIPTION: &str = "end an operator hold: the advance restarts bumplessly from \
    standstill towards the set point, once no other fault is active";
/// `Acknowledge()`.
pub const ACKNOWLEDGE_DESCRIPTION: &str = "acknowledge latched faults (barrier escape, law output, \
    overruns, an inconsistent sensor) whose cause has cleared; the law takes over after its good \
    samples. Does not end a hold (Resume does)";

/// The operator methods: browse name, action, input arguments.
const METHODS: [(&str, OperatorAction); 4] = [
    ("Hold", OperatorAction::Hold),
    ("Resume", OperatorAction::Resume),
    ("Acknowledge", OperatorAction::Acknowledge),
    ("SetVelocity", OperatorAction::SetVelocity),
];

fn method_action(ns: u16, id: &NodeId) -> Option<OperatorAction> {
    METHODS
        .iter()
        .find(|(name, _)| node(ns, name) == *id)
        .map(|(_, a)| *a)
}

fn populate(a: &mut AddressSpace, ns: u16, s: &OpcuaSettings) {
    let machine = add_machine_objects(a, ns, &s.machine);
    add_identification(a, ns, &s.machine);
    let min_interval = s.cfg.sample_interval_ms as f64;
    add_point_variables(a, ns, s, min_interval);
    add_link_variables(a, ns, min_interval);
    add_methods(a, ns, s.velocity_max_mps, &machine);
}

/// The Machines folder, the machine object (event notifier) and its group objects;
/// returns the machine's node.
fn add_machine_objects(a: &mut AddressSpace, ns: u16, m: &MachineConfig) -> NodeId {
    let machines = NodeId::new(ns, "Machines");
    ObjectBuilder::new(&machines, QualifiedName::new(ns, "Machines"), "Machines")
        .has_type_definition(ObjectTypeId::FolderType)
        .organized_by(ObjectId::ObjectsFolder)
        .insert(a);
    let machine = machine_node(ns);
    ObjectBuilder::new(
        &machine,
        QualifiedName::new(ns, m.id.as_str()),
        m.id.as_str(),
    )
    .description(format!(
        "shield thrust controller of machine {} (adaptive finite-time backstepping)",
        m.id
    ))
    .event_notifier(EventNotifier::SUBSCRIBE_TO_EVENTS)
    .organized_by(machines)
    .insert(a);
    for group in ["Identification", "Process", "Status", "Diagnostics"] {
        ObjectBuilder::new(&node(ns, group), QualifiedName::new(ns, group), group)
            .has_type_definition(ObjectTypeId::BaseObjectType)
            .component_of(machine.clone())
            .insert(a);
    }
    machine
}

/// The Identification properties: manufacturer, model, serial, revision, ids.
fn add_identification(a: &mut AddressSpace, ns: u16, m: &MachineConfig) {
    let ident = [
        ("Manufacturer", m.manufacturer.clone()),
        ("Model", m.model.clone()),
        ("SerialNumber", m.serial_number.clone()),
        ("SoftwareRevision", env!("CARGO_PKG_VERSION").to_owned()),
        ("MachineId", m.id.clone()),
        (
            "ProductInstanceUri",
            format!("urn:shield-plc:{}:{}", m.id, m.serial_number),
        ),
    ];
    for (name, value) in ident {
        VariableBuilder::new(
            &node(ns, &format!("Identification/{name}")),
            QualifiedName::new(ns, name),
            name,
        )
        .data_type(DataTypeId::String)
        .value(Variant::from(value))
        .access_level(AccessLevel::CURRENT_READ)
        .user_access_level(AccessLevel::CURRENT_READ)
        .has_type_definition(VariableTypeId::PropertyType)
        .property_of(node(ns, "Identification"))
        .insert(a);
    }
}

/// One variable per telemetry point, with EngineeringUnits and EURange when analog.
fn add_point_variables(a: &mut AddressSpace, ns: u16, s: &OpcuaSettings, min_interval: f64) {
    for p in points() {
        let id = node(ns, &format!("{}/{}", p.group, p.name));
        let type_def = if p.analog.is_some() {
            VariableTypeId::AnalogItemType
        } else {
            VariableTypeId::BaseDataVariableType
        };
        let mut b = VariableBuilder::new(&id, QualifiedName::new(ns, p.name), p.name)
            .description(p.description)
            .data_type(p.data_type)
            .access_level(AccessLevel::CURRENT_READ)
            .user_access_level(AccessLevel::CURRENT_READ)
            .minimum_sampling_interval(min_interval)
            .has_type_definition(type_def)
            .component_of(node(ns, p.group));
        if p.array {
            b = b.value_rank(1).array_dimensions(&[0]);
        }
        b.insert(a);
        if let Some((unit, range)) = p.analog {
            add_analog_properties(a, ns, &p, &id, unit, range(s));
        }
    }
}

/// The EngineeringUnits and EURange properties of the analog variable `id`.
fn add_analog_properties(
    a: &mut AddressSpace,
    ns: u16,
    p: &Point,
    id: &NodeId,
    unit: Unit,
    (low, high): (f64, f64),
) {
    for (prop, v) in [
        (
            "EngineeringUnits",
            Variant::from(ExtensionObject::from_message(eu_information(unit))),
        ),
        (
            "EURange",
            Variant::from(ExtensionObject::from_message(Range { low, high })),
        ),
    ] {
        let dt = if prop == "EURange" {
            DataTypeId::Range
        } else {
            DataTypeId::EUInformation
        };
        VariableBuilder::new(
            &node(ns, &format!("{}/{}/{prop}", p.group, p.name)),
            prop,
            prop,
        )
        .data_type(dt)
        .value(v)
        .access_level(AccessLevel::CURRENT_READ)
        .user_access_level(AccessLevel::CURRENT_READ)
        .has_type_definition(VariableTypeId::PropertyType)
        .property_of(id.clone())
        .insert(a);
    }
}

/// Status/Connected and Status/DataAge: how fresh the telemetry is.
fn add_link_variables(a: &mut AddressSpace, ns: u16, min_interval: f64) {
    for group_var in [
        (
            "Status/Connected",
            DataTypeId::Boolean,
            "telemetry is fresh",
        ),
        (
            "Status/DataAge",
            DataTypeId::Double,
            "seconds since the newest telemetry sample [s]",
        ),
    ] {
        let (path, dt, description) = group_var;
        let (group, name) = path.split_once('/').unwrap_or(("Status", path));
        VariableBuilder::new(&node(ns, path), QualifiedName::new(ns, name), name)
            .description(description)
            .data_type(dt)
            .access_level(AccessLevel::CURRENT_READ)
            .user_access_level(AccessLevel::CURRENT_READ)
            .minimum_sampling_interval(min_interval)
            .has_type_definition(VariableTypeId::BaseDataVariableType)
            .component_of(node(ns, group))
            .insert(a);
    }
}

/// The operator methods on the machine object, with their arguments.
fn add_methods(a: &mut AddressSpace, ns: u16, v_max: f64, machine: &NodeId) {
    for (name, action) in METHODS {
        let id = node(ns, name);
        let description = match action {
            OperatorAction::Hold => HOLD_DESCRIPTION.to_owned(),
            OperatorAction::Resume => RESUME_DESCRIPTION.to_owned(),
            OperatorAction::Acknowledge => ACKNOWLEDGE_DESCRIPTION.to_owned(),
            OperatorAction::SetVelocity => {
                format!("set the advance speed set point, value_mps in [0, {v_max}] m/s")
            }
        };
        let mut b = MethodBuilder::new(&id, QualifiedName::new(ns, name), name)
            .description(description)
            .executable(true)
            .user_executable(true) // per user: Accounts::is_user_executable
            .component_of(machine.clone());
        if action == OperatorAction::SetVelocity {
            b = b.input_args(
                a,
                &node(ns, &format!("{name}/InputArguments")),
                &[Argument::from(("value_mps", DataTypeId::Double))],
            );
        }
        b.output_args(
            a,
            &node(ns, &format!("{name}/OutputArguments")),
            &[
                Argument::from(("RequestId", DataTypeId::UInt64)),
                Argument::from(("Code", DataTypeId::String)),
                Argument::from(("AppliedVelocity", DataTypeId::Double)),
            ],
        )
        .insert(a);
    }
}

// ------------------------------------------------------------------ node manager

/// The machine's node manager: the address space above, read-only variables, the
/// operator methods.
pub struct MachineNodes {
    app: Arc<App>,
    settings: OpcuaSettings,
    namespace: NamespaceMetadata,
}

impl std::fmt::Debug for MachineNodes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MachineNodes")
            .field("namespace", &self.namespace.namespace_uri)
            .finish_non_exhaustive()
    }
}

struct MachineNodesBuilder {
    app: Arc<App>,
    settings: OpcuaSettings,
}

impl InMemoryNodeManagerImplBuilder for MachineNodesBuilder {
    type Impl = MachineNodes;

    fn build(self, context: ServerContext, address_space: &mut AddressSpace) -> MachineNodes {
        let mut namespace = NamespaceMetadata {
            namespace_uri: NAMESPACE_URI.to_owned(),
            ..Default::default()
        };
        namespace.namespace_index = context
            .type_tree
            .write()
            .namespaces_mut()
            .add_namespace(NAMESPACE_URI);
        address_space.add_namespace(NAMESPACE_URI, namespace.namespace_index);
        MachineNodes {
            app: self.app,
            settings: self.settings,
            namespace,
        }
    }
}

/// How a call ended, as the status the client gets.
fn status_of_response(code: u32) -> StatusCode {
    match ResponseCode::try_from(code) {
        Ok(ResponseCode::OutOfRange | ResponseCode::NotFinite) => StatusCode::BadOutOfRange,
        Ok(ResponseCode::RejectedInSafeState | ResponseCode::CauseStillPresent) => {
            StatusCode::BadInvalidState
        }
        Ok(ResponseCode::NotReady) => StatusCode::BadResourceUnavailable,
        _ => StatusCode::BadRequestNotAllowed,
    }
}

/// The account behind a session's user token, as the users file holds it now.
fn account_of(app: &App, token: &UserToken) -> Option<(String, Role)> {
    let name = token.0.strip_prefix(USER_TOKEN_PREFIX)?;
    app.users
        .current()
        .get(name)
        .map(|u| (u.name.clone(), u.role))
}

impl MachineNodes {
    /// One method call: role, rate, arguments, then the controller, in the web's order.
    async fn call_one(&self, token: &UserToken, action: OperatorAction, args: &[Variant]) -> Call {
        let app = &*self.app;
        let label = label_of(action);
        let Some((user, role)) = account_of(app, token) else {
            // Anonymous sessions never get here (UserExecutable is false for them);
            // an account removed since its login does.
            return Call::refused(StatusCode::BadUserAccessDenied);
        };
        let actor = Actor {
            user,
            role: role.name(),
        };
        let argument = match (action, args.first()) {
            (OperatorAction::SetVelocity, Some(Variant::Double(v))) => format!("{v} m/s"),
            _ => String::new(),
        };
        if let Err(refused) = admit_call(app, &actor, role, label, &argument) {
            return refused;
        }
        let value = match call_value(app, &actor, action, args, &argument) {
            Ok(v) => v,
            Err(refused) => return refused,
        };
        let cmd = Command {
            action,
            value_mps: value,
        };
        let dispatched = app
            .dispatch(&actor, cmd, &argument)
            .instrument(tracing::info_span!("opcua"))
            .await;
        call_of(dispatched)
    }
}

/// The role and the rate limit, in the web's order: a refusal is recorded and answered
/// BadUserAccessDenied or BadTooManyOperations.
fn admit_call(
    app: &App,
    actor: &Actor,
    role: Role,
    label: CommandLabel,
    argument: &str,
) -> Result<(), Call> {
    if !role.may_command() {
        record(app, actor, label, argument, CommandResult::Forbidden, "-");
        return Err(Call::refused(StatusCode::BadUserAccessDenied));
    }
    if !app.take_rate_token() {
        record(app, actor, label, argument, CommandResult::RateLimited, "-");
        return Err(Call::refused(StatusCode::BadTooManyOperations));
    }
    Ok(())
}

/// The velocity of SetVelocity (one Double in range), 0 for the methods without
/// arguments; a bad argument list is recorded as a bad request and refused.
fn call_value(
    app: &App,
    actor: &Actor,
    action: OperatorAction,
    args: &[Variant],
    argument: &str,
) -> Result<f64, Call> {
    match action {
        OperatorAction::SetVelocity => {
            let checked = match args {
                [Variant::Double(v)] => check_velocity(*v, app.shared.settings.velocity_max_mps)
                    .map_err(|_| StatusCode::BadOutOfRange),
                [] => Err(StatusCode::BadArgumentsMissing),
                [_] => Err(StatusCode::BadTypeMismatch),
                _ => Err(StatusCode::BadTooManyArguments),
            };
            checked.map_err(|status| {
                record(
                    app,
                    actor,
                    CommandLabel::Unknown,
                    argument,
                    CommandResult::BadRequest,
                    "-",
                );
                Call::refused(status)
            })
        }
        _ if !args.is_empty() => {
            record(
                app,
                actor,
                CommandLabel::Unknown,
                "",
                CommandResult::BadRequest,
                "-",
            );
            Err(Call::refused(StatusCode::BadTooManyArguments))
        }
        _ => Ok(0.0),
    }
}

/// The method's answer from the controller's: Good or the refusal's status code, with
/// RequestId, Code and AppliedVelocity; BadTimeout or BadNoCommunication without one.
fn call_of(dispatched: Dispatched) -> Call {
    match dispatched {
        Dispatched::Answered {
            request_id,
            accepted,
            code,
            code_name,
            applied_value_mps,
        } => Call {
            status: if accepted {
                StatusCode::Good
            } else {
                status_of_response(code)
            },
            outputs: vec![
                Variant::UInt64(request_id),
                Variant::from(code_name),
                Variant::Double(applied_value_mps),
            ],
        },
        Dispatched::NoAnswer { .. } => Call::refused(StatusCode::BadTimeout),
        Dispatched::Unavailable { .. } => Call::refused(StatusCode::BadNoCommunication),
    }
}

/// A call's result.
struct Call {
    status: StatusCode,
    outputs: Vec<Variant>,
}

impl Call {
    fn refused(status: StatusCode) -> Call {
        Call {
            status,
            outputs: Vec::new(),
        }
    }
}

#[async_trait]
impl InMemoryNodeManagerImpl for MachineNodes {
    async fn init(&self, address_space: &mut AddressSpace, _context: ServerContext) {
        populate(
            address_space,
            self.namespace.namespace_index,
            &self.settings,
        );
    }

    fn name(&self) -> &str {
        "shield-machine"
    }

    fn namespaces(&self) -> Vec<NamespaceMetadata> {
        vec![self.namespace.clone()]
    }

    async fn write(
        &self,
        _context: &RequestContext,
        _address_space: &RwLock<AddressSpace>,
        nodes_to_write: &mut [&mut WriteNode],
    ) -> Result<(), StatusCode> {
        // Every variable is the controller's: read-only for everyone. Commands are methods.
        for w in nodes_to_write {
            w.set_status(StatusCode::BadNotWritable);
        }
        Ok(())
    }

    async fn call(
        &self,
        context: &RequestContext,
        _address_space: &RwLock<AddressSpace>,
        methods_to_call: &mut [&mut &mut MethodCall],
    ) -> Result<(), StatusCode> {
        let ns = self.namespace.namespace_index;
        for method in methods_to_call {
            let Some(action) = method_action(ns, method.method_id()) else {
                method.set_status(StatusCode::BadMethodInvalid);
                continue;
            };
            let args = method.arguments().to_vec();
            let r = self.call_one(&context.token, action, &args).await;
            if r.status.is_good() {
                method.set_outputs(r.outputs);
            }
            method.set_status(r.status);
        }
        Ok(())
    }
}

// ------------------------------------------------------------------ authentication

/// Accounts of the users file: anonymous reads, passwords checked by the web's login
/// check, methods for roles that may command.
struct Accounts {
    app: Arc<App>,
    ns: std::sync::OnceLock<u16>,
}

#[async_trait]
impl AuthManager for Accounts {
    async fn authenticate_anonymous_token(&self, _endpoint: &ServerEndpoint) -> Result<(), Error> {
        Ok(())
    }

    async fn authenticate_username_identity_token(
        &self,
        endpoint: &ServerEndpoint,
        username: &str,
        password: &Password,
    ) -> Result<UserToken, Error> {
        if endpoint.security_policy().to_uri() == opcua::crypto::SecurityPolicy::None.to_uri() {
            return Err(Error::new(
                StatusCode::BadIdentityTokenRejected,
                "user names are accepted on encrypted endpoints only",
            ));
        }
        match self
            .app
            .verify_login(username, password.get().to_owned(), SOURCE, SOURCE)
            .await
        {
            crate::web::LoginCheck::Verified(u) => {
                tracing::info!(user = %u.name, role = u.role.name(), "OPC UA session activated");
                Ok(UserToken(format!("{USER_TOKEN_PREFIX}{}", u.name)))
            }
            crate::web::LoginCheck::RateLimited => Err(Error::new(
                StatusCode::BadUserAccessDenied,
                "too many failed logins; try again later",
            )),
            _ => Err(Error::new(
                StatusCode::BadUserAccessDenied,
                "wrong user name or password",
            )),
        }
    }

    fn is_user_executable(&self, token: &UserToken, method_id: &NodeId) -> bool {
        let ours = self
            .ns
            .get()
            .is_some_and(|ns| method_action(*ns, method_id).is_some());
        !ours || account_of(&self.app, token).is_some_and(|(_, role)| role.may_command())
    }

    fn user_token_policies(&self, endpoint: &ServerEndpoint) -> Vec<UserTokenPolicy> {
        let mut p = vec![UserTokenPolicy {
            policy_id: UAString::from("anonymous"),
            token_type: UserTokenType::Anonymous,
            issued_token_type: UAString::null(),
            issuer_endpoint_url: UAString::null(),
            security_policy_uri: UAString::null(),
        }];
        if endpoint.security_policy() != opcua::crypto::SecurityPolicy::None {
            p.push(UserTokenPolicy {
                policy_id: user_pass_security_policy_id(endpoint),
                token_type: UserTokenType::UserName,
                issued_token_type: UAString::null(),
                issuer_endpoint_url: UAString::null(),
                security_policy_uri: UAString::null(),
            });
        }
        p
    }
}

// ------------------------------------------------------------------ values and events

/// The served value of every variable from the newest sample: good while fresh,
/// uncertain (last usable value) when stale, waiting before the first.
fn values(
    ns: u16,
    snap: &Snapshot,
    points: &[(NodeId, Point)],
    now: DateTime,
) -> Vec<(NodeId, DataValue)> {
    let mut out = Vec::with_capacity(points.len() + 2);
    let connected = snap.connected();
    let age = snap.data_age_s();
    // The receipt time of the sample, on the wall clock (100 ns ticks).
    let source_ts = age.map_or(now, |a| DateTime::from(now.ticks() - (a * 1e7) as i64));
    for (id, p) in points {
        let dv = match &snap.latest {
            Some(l) => DataValue {
                value: Some((p.extract)(&l.tel)),
                status: Some(if connected {
                    StatusCode::Good
                } else {
                    StatusCode::UncertainLastUsableValue
                }),
                source_timestamp: Some(source_ts),
                server_timestamp: Some(now),
                ..Default::default()
            },
            None => DataValue {
                value: None,
                status: Some(StatusCode::BadWaitingForInitialData),
                source_timestamp: Some(now),
                server_timestamp: Some(now),
                ..Default::default()
            },
        };
        out.push((id.clone(), dv));
    }
    out.push((
        node(ns, "Status/Connected"),
        DataValue::new_at(Variant::Boolean(connected), now),
    ));
    out.push((
        node(ns, "Status/DataAge"),
        match age {
            Some(a) => DataValue::new_at(Variant::Double(a), now),
            None => DataValue {
                status: Some(StatusCode::BadWaitingForInitialData),
                server_timestamp: Some(now),
                ..Default::default()
            },
        },
    ));
    out
}

/// What the event watcher remembers of the previous sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SafeWatch {
    seen: bool,
    safe: bool,
    entries: u64,
}

/// A safe-state transition to report.
#[derive(Debug, Clone, PartialEq)]
pub struct SafeEvent {
    /// Entered (true) or left.
    pub entered: bool,
    /// The event's message.
    pub message: String,
    /// OPC UA severity (1-1000).
    pub severity: u16,
}

impl SafeWatch {
    /// The transitions between the previous sample and `t`: an entry counted by the
    /// controller is reported even if the safe state was left again before this
    /// sample (the counter moved); the first sample reports a safe state it finds.
    pub fn update(&mut self, t: &ControllerTelemetry) -> Vec<SafeEvent> {
        let safe = t.safe != 0;
        let reason = safe_reason_name(t.safe_reason);
        let faults = active_fault_names(t).join(", ");
        let entered = |n: u64| SafeEvent {
            entered: true,
            message: format!(
                "safe state entered: {reason} (active faults: {}; entries: {n})",
                if faults.is_empty() { "none" } else { &faults }
            ),
            severity: 900,
        };
        let left = SafeEvent {
            entered: false,
            message: "safe state left: the controller runs again".to_owned(),
            severity: 300,
        };
        let mut out = Vec::new();
        if !self.seen {
            if safe {
                out.push(entered(t.safe_state_entries));
            }
        } else {
            let new_entries = t.safe_state_entries.saturating_sub(self.entries);
            if self.safe && (new_entries > 0 || !safe) {
                out.push(left.clone());
            }
            if new_entries > 1 || (new_entries == 1 && !safe) {
                // An entry the controller left again between two samples.
                out.push(SafeEvent {
                    message: format!(
                        "safe state entered and left between two samples ({} entries)",
                        new_entries - u64::from(safe)
                    ),
                    ..entered(t.safe_state_entries)
                });
                if !safe {
                    out.push(left.clone());
                }
            }
            if safe && (new_entries > 0 || !self.safe) {
                out.push(entered(t.safe_state_entries));
            }
        }
        *self = SafeWatch {
            seen: true,
            safe,
            entries: t.safe_state_entries,
        };
        out
    }
}

fn emit(handle: &ServerHandle, ns: u16, machine_id: &str, e: &SafeEvent) {
    let source = machine_node(ns);
    let event = BaseEventType::new_now(
        ObjectTypeId::BaseEventType,
        random::byte_string(16),
        LocalizedText::new("en", &e.message),
    )
    .set_source_node(source.clone())
    .set_source_name(UAString::from(machine_id))
    .set_severity(e.severity);
    let server: NodeId = ObjectId::Server.into();
    handle.subscriptions().notify_events(
        [
            (&event as &dyn Event, &server),
            (&event as &dyn Event, &source),
        ]
        .into_iter(),
    );
    tracing::info!(severity = e.severity, "OPC UA event: {}", e.message);
}

// ------------------------------------------------------------------ the server

/// Why the server did not start.
#[derive(Debug, thiserror::Error)]
pub enum OpcuaError {
    /// The configuration was refused by the OPC UA stack.
    #[error("OPC UA server: {0}")]
    Build(String),
    /// The node manager was not found after building.
    #[error("OPC UA server: the machine's node manager is missing")]
    NodeManager,
}

/// Builds the server and starts it and its value feed on the current tokio runtime;
/// returns its handle (cancel it to stop) and the task that ends when it has stopped.
pub fn start(
    app: Arc<App>,
    settings: OpcuaSettings,
) -> Result<(ServerHandle, tokio::task::JoinHandle<()>), OpcuaError> {
    let accounts = Arc::new(Accounts {
        app: Arc::clone(&app),
        ns: std::sync::OnceLock::new(),
    });
    let b = server_builder(&app, &settings, &accounts);
    let (server, handle) = b.build().map_err(OpcuaError::Build)?;
    let nodes = handle
        .node_managers()
        .get_of_type::<InMemoryNodeManager<MachineNodes>>()
        .ok_or(OpcuaError::NodeManager)?;
    let ns = handle
        .get_namespace_index(NAMESPACE_URI)
        .ok_or(OpcuaError::NodeManager)?;
    let _ = accounts.ns.set(ns);
    let task = spawn_server(server, app, nodes, handle.clone(), ns, &settings);
    Ok((handle, task))
}

/// The server as configured: identity and build info, the PKI, the endpoints
/// (SignAndEncrypt, None only when allowed), the accounts, the machine's node manager
/// and the subscription limits of the sample interval.
fn server_builder(
    app: &Arc<App>,
    settings: &OpcuaSettings,
    accounts: &Arc<Accounts>,
) -> ServerBuilder {
    let m = &settings.machine;
    let anonymous = [ANONYMOUS_USER_TOKEN_ID.to_owned()];
    let mut b = ServerBuilder::new()
        .application_name(format!("shield-plc {}", m.id))
        .application_uri(format!("urn:shield-plc:{}", m.id))
        .product_uri("urn:shield-plc")
        .build_info(BuildInfo {
            product_uri: "urn:shield-plc".into(),
            manufacturer_name: UAString::from(if m.manufacturer.is_empty() {
                "shield-plc"
            } else {
                m.manufacturer.as_str()
            }),
            product_name: "shield thrust soft-PLC".into(),
            software_version: env!("CARGO_PKG_VERSION").into(),
            build_number: env!("CARGO_PKG_VERSION").into(),
            build_date: DateTime::now(),
        })
        .create_sample_keypair(true)
        .certificate_path("own/cert.der")
        .private_key_path("private/private.pem")
        .pki_dir(settings.pki_dir.clone())
        .trust_client_certs(false)
        .check_cert_time(true)
        .host(settings.cfg.host.clone())
        .port(settings.cfg.port)
        .discovery_urls(vec!["/".to_owned()])
        .max_sessions(settings.cfg.max_sessions)
        .add_endpoint(
            "basic256sha256_sign_encrypt",
            ServerEndpoint::new_basic256sha256_sign_encrypt("/", &anonymous),
        )
        .add_endpoint(
            "aes256_sha256_rsapss_sign_encrypt",
            ServerEndpoint::new_aes256_sha256_rsapss_sign_encrypt("/", &anonymous),
        )
        .default_endpoint("basic256sha256_sign_encrypt")
        .with_authenticator(accounts.clone())
        .with_node_manager(InMemoryNodeManagerBuilder::new(MachineNodesBuilder {
            app: Arc::clone(app),
            settings: settings.clone(),
        }));
    if settings.cfg.allow_none_security {
        b = b.add_endpoint("none", ServerEndpoint::new_none("/", &anonymous));
    }
    // Subscriptions as fast as the values are refreshed (the stack's default floor is
    // 100 ms); the subscription timer runs five times as often, at most every 10 ms.
    let interval_ms = settings.cfg.sample_interval_ms as f64;
    b.limits_mut().subscriptions.min_sampling_interval_ms = interval_ms;
    b.limits_mut().subscriptions.min_publishing_interval_ms = interval_ms;
    b = b.subscription_poll_interval_ms((settings.cfg.sample_interval_ms / 5).max(10));
    b
}

/// Runs the server and its value feed until it stops; logs where it listens.
fn spawn_server(
    server: opcua::server::Server,
    app: Arc<App>,
    nodes: Arc<InMemoryNodeManager<MachineNodes>>,
    handle: ServerHandle,
    ns: u16,
    settings: &OpcuaSettings,
) -> tokio::task::JoinHandle<()> {
    let url = settings.endpoint_url();
    let pki = settings.pki_dir.display().to_string();
    let feed_handle = handle;
    let machine_id = settings.machine.id.clone();
    let period = Duration::from_millis(settings.cfg.sample_interval_ms);
    let none = settings.cfg.allow_none_security;
    tokio::spawn(async move {
        let feed = tokio::spawn(feed(
            app,
            nodes,
            feed_handle.clone(),
            ns,
            machine_id,
            period,
        ));
        tracing::info!(
            "OPC UA server on {url} (SignAndEncrypt: Basic256Sha256, Aes256_Sha256_RsaPss{}; certificates in {pki})",
            if none {
                "; None endpoint for anonymous reads"
            } else {
                ""
            }
        );
        if let Err(e) = server.run().await {
            tracing::error!("OPC UA server stopped: {e}");
        }
        feed_handle.cancel();
        let _ = feed.await;
    })
}

/// Refreshes the served values every `period` and raises the safe-state events.
async fn feed(
    app: Arc<App>,
    nodes: Arc<InMemoryNodeManager<MachineNodes>>,
    handle: ServerHandle,
    ns: u16,
    machine_id: String,
    period: Duration,
) {
    let points: Vec<(NodeId, Point)> = points()
        .into_iter()
        .map(|p| (node(ns, &format!("{}/{}", p.group, p.name)), p))
        .collect();
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut watch = SafeWatch::default();
    let mut last_seq = None;
    let token = handle.token().clone();
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = token.cancelled() => return,
        }
        let snap = app.shared.snapshot();
        let now = DateTime::now();
        let vals = values(ns, &snap, &points, now);
        let _ = nodes.set_values(
            handle.subscriptions(),
            vals.iter().map(|(id, v)| (id, None, v.clone())),
        );
        if let Some(l) = &snap.latest
            && last_seq != Some(l.tel.seq)
        {
            last_seq = Some(l.tel.seq);
            for e in watch.update(&l.tel) {
                emit(&handle, ns, &machine_id, &e);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shield_protocol::SafeReason;

    #[test]
    fn unit_ids_are_the_unece_codes_packed() {
        // OPC UA Part 8, table of examples: metre "MTR" = 5067858.
        assert_eq!(unit_id("MTR"), 5_067_858);
        assert_eq!(unit_id("NEW"), 0x004E_4557);
        assert_eq!(unit_id("C62"), 0x0043_3632);
    }

    fn tel(safe: bool, entries: u64) -> ControllerTelemetry {
        ControllerTelemetry {
            safe: u32::from(safe),
            safe_reason: if safe {
                SafeReason::OperatorHold.as_u32()
            } else {
                SafeReason::None.as_u32()
            },
            safe_state_entries: entries,
            ..Default::default()
        }
    }

    fn kinds(v: &[SafeEvent]) -> Vec<bool> {
        v.iter().map(|e| e.entered).collect()
    }

    #[test]
    fn every_safe_state_entry_and_exit_is_an_event() {
        let mut w = SafeWatch::default();
        assert!(w.update(&tel(false, 0)).is_empty());
        assert!(w.update(&tel(false, 0)).is_empty());
        let e = w.update(&tel(true, 1));
        assert_eq!(kinds(&e), [true]);
        assert!(e[0].message.contains("operator hold"), "{:?}", e[0]);
        assert!(w.update(&tel(true, 1)).is_empty());
        assert_eq!(kinds(&w.update(&tel(false, 1))), [false]);
        // Entered and left between two samples: both reported.
        assert_eq!(kinds(&w.update(&tel(false, 2))), [true, false]);
        // Left and entered again between two samples: exit, then the new entry.
        assert_eq!(kinds(&w.update(&tel(true, 3))), [true]);
        assert_eq!(kinds(&w.update(&tel(true, 4))), [false, true]);
        // Two entries between samples, safe now: one entered-and-left, then the entry.
        assert_eq!(kinds(&w.update(&tel(true, 6))), [false, true, true]);
    }

    fn snap(age_s: Option<f64>) -> Snapshot {
        Snapshot {
            now_s: 100.0,
            latest: age_s.map(|a| crate::state::Latest {
                tel: ControllerTelemetry {
                    f_u_n: 1.5e6,
                    cycles: 42,
                    ..Default::default()
                },
                rx_t_hmi_s: 100.0 - a,
            }),
            samples_received: 1,
            schema_rejected: 0,
            subscriber_open: true,
            unix_ms: 1_700_000_000_000,
            events_rev: 0,
        }
    }

    #[test]
    fn served_values_say_whether_the_telemetry_is_fresh() {
        let ns = 2;
        let pts: Vec<(NodeId, Point)> = points()
            .into_iter()
            .map(|p| (node(ns, &format!("{}/{}", p.group, p.name)), p))
            .collect();
        let now = DateTime::now();
        let get = |v: &[(NodeId, DataValue)], path: &str| {
            v.iter()
                .find(|(id, _)| *id == node(ns, path))
                .map(|(_, d)| d.clone())
                .expect(path)
        };
        let fresh = values(ns, &snap(Some(0.01)), &pts, now);
        assert_eq!(fresh.len(), pts.len() + 2);
        let thrust = get(&fresh, "Process/Thrust");
        assert_eq!(thrust.status, Some(StatusCode::Good));
        assert_eq!(thrust.value, Some(Variant::Double(1.5e6)));
        assert_eq!(
            get(&fresh, "Diagnostics/Cycles").value,
            Some(Variant::UInt64(42))
        );
        assert_eq!(
            get(&fresh, "Status/Connected").value,
            Some(Variant::Boolean(true))
        );
        // The source timestamp is the receipt, 10 ms before now.
        let ts = thrust.source_timestamp.expect("source timestamp");
        assert_eq!(now.ticks() - ts.ticks(), 100_000);
        let stale = values(ns, &snap(Some(2.0)), &pts, now);
        assert_eq!(
            get(&stale, "Process/Thrust").status,
            Some(StatusCode::UncertainLastUsableValue)
        );
        assert_eq!(
            get(&stale, "Status/Connected").value,
            Some(Variant::Boolean(false))
        );
        assert_eq!(
            get(&stale, "Status/DataAge").value,
            Some(Variant::Double(2.0))
        );
        let none = values(ns, &snap(None), &pts, now);
        for (id, d) in &none {
            if *id != node(ns, "Status/Connected") {
                assert_eq!(d.status, Some(StatusCode::BadWaitingForInitialData), "{id}");
            }
        }
    }

    #[test]
    fn a_safe_state_found_at_start_is_reported() {
        let mut w = SafeWatch::default();
        assert_eq!(kinds(&w.update(&tel(true, 5))), [true]);
    }

    #[test]
    fn the_method_descriptions_say_which_stops_and_which_holds() {
        // HOLD stops the advance; a fault acts as configured; RESUME restarts from
        // standstill; an acknowledge never ends a hold.
        assert!(HOLD_DESCRIPTION.starts_with("stop the advance"));
        for w in [
            "standstill holding thrust",
            "stop_rate_n_per_s",
            "only by Resume",
            "safety.action",
        ] {
            assert!(HOLD_DESCRIPTION.contains(w), "{w}: {HOLD_DESCRIPTION}");
        }
        assert!(RESUME_DESCRIPTION.contains("bumplessly from standstill"));
        assert!(ACKNOWLEDGE_DESCRIPTION.contains("Does not end a hold"));
    }

    #[test]
    fn refusals_map_to_bad_status_codes() {
        assert_eq!(
            status_of_response(ResponseCode::RejectedInSafeState.as_u32()),
            StatusCode::BadInvalidState
        );
        assert_eq!(
            status_of_response(ResponseCode::OutOfRange.as_u32()),
            StatusCode::BadOutOfRange
        );
        assert_eq!(status_of_response(999), StatusCode::BadRequestNotAllowed);
        for c in ResponseCode::ALL {
            assert!(status_of_response(c.as_u32()).is_bad());
        }
    }
}

/// Fingerprint of every served variable: the list as it stood before `points` was cut
/// into one function per object, computed from the code of then and kept in
/// `testdata/opcua_points.txt` (order, names, groups, types, units, ranges, descriptions
/// and the value each takes from one sample).
#[cfg(test)]
mod points_golden_tests {
    use super::*;
    use shield_protocol::SafeReason;

    fn settings() -> OpcuaSettings {
        let file = shield_config::ConfigFile::parse("", "test.toml").expect("empty config");
        OpcuaSettings {
            cfg: file.opcua().expect("opcua defaults"),
            pki_dir: PathBuf::from("pki"),
            machine: file.machine().expect("machine defaults"),
            velocity_max_mps: 1.5e-3,
            p_max_n: 2.4e7,
        }
    }

    fn sample() -> ControllerTelemetry {
        ControllerTelemetry {
            f_u_n: 1.5e7,
            f_u_law_n: 1.6e7,
            p_max_n: 2.4e7,
            x1_m: 0.125,
            x1d_m: 0.1255,
            x2_mps: 4.2e-4,
            x2d_mps: 4.25e-4,
            v_set_mps: 5e-4,
            v_limit_mps: 9e-4,
            kb2: 0.1,
            eta2: -0.0375,
            f_hat_n: 9.5e6,
            mode: 2,
            safe: 1,
            safe_reason: SafeReason::OverrunBudget.as_u32(),
            active_faults: (1 << SafeReason::OverrunBudget.as_u32())
                | (1 << SafeReason::StaleMeasurement.as_u32()),
            thrust_limited: 1,
            safe_state_entries: 3,
            cycles: 5_000,
            overruns: 4,
            skipped_cycles: 2,
            wake_latency_p99_ns: 18_500,
            wake_latency_max_ns: 250_000,
            ..Default::default()
        }
    }

    #[test]
    fn served_variables_match_the_golden_list() {
        let s = settings();
        let t = sample();
        let mut text = String::new();
        for p in points() {
            let analog = p.analog.map(|(u, r)| (u.code, u.symbol, u.name, r(&s)));
            text.push_str(&format!(
                "{}/{} {:?} analog={:?} array={} value={:?} | {}\n",
                p.group,
                p.name,
                p.data_type,
                analog,
                p.array,
                (p.extract)(&t),
                p.description
            ));
        }
        if let Ok(path) = std::env::var("HMI_WRITE_OPCUA_POINTS_GOLDEN") {
            std::fs::write(path, &text).unwrap();
        }
        assert_eq!(text, include_str!("testdata/opcua_points.txt"));
    }
}

/// Fingerprint of the address space `populate` builds: every node reachable from
/// `Machines`, each attribute (no timestamps) and each reference, sorted. The expected
/// text in `testdata/opcua_address_space.txt` was computed from `populate` as it stood
/// before it was cut into named parts; it changes only on an intended change of the
/// served model.
#[cfg(test)]
mod address_space_golden_tests {
    use std::collections::{BTreeMap, VecDeque};

    use opcua::nodes::DefaultTypeTree;
    use opcua::types::{
        AttributeId, BrowseDirection, DataEncoding, NumericRange, TimestampsToReturn,
    };

    use super::*;

    fn settings() -> OpcuaSettings {
        let file = shield_config::ConfigFile::parse("", "test.toml").expect("empty config");
        OpcuaSettings {
            cfg: file.opcua().expect("opcua defaults"),
            pki_dir: PathBuf::from("pki"),
            machine: file.machine().expect("machine defaults"),
            velocity_max_mps: 1.5e-3,
            p_max_n: 2.4e7,
        }
    }

    fn fingerprint(a: &AddressSpace, ns: u16) -> String {
        let tree = DefaultTypeTree::new();
        let mut seen: BTreeMap<String, String> = BTreeMap::new();
        let mut queue = VecDeque::from([NodeId::new(ns, "Machines")]);
        while let Some(id) = queue.pop_front() {
            if seen.contains_key(&id.to_string()) {
                continue;
            }
            let Some(n) = a.find(&id) else {
                seen.insert(id.to_string(), "(not in the address space)\n".into());
                continue;
            };
            let mut text = String::new();
            for attr in 1..=27 {
                let Ok(attr) = AttributeId::from_u32(attr) else {
                    continue;
                };
                if let Some(v) = n.as_node().get_attribute(
                    TimestampsToReturn::Neither,
                    attr,
                    &NumericRange::None,
                    &DataEncoding::Binary,
                ) {
                    text.push_str(&format!("  {attr:?} = {:?} {:?}\n", v.value, v.status));
                }
            }
            let mut refs: Vec<String> = a
                .find_references(&id, None::<(NodeId, bool)>, &tree, BrowseDirection::Both)
                .map(|r| {
                    if r.target_node.namespace == ns {
                        queue.push_back(r.target_node.clone());
                    }
                    format!(
                        "  ref {:?} {} {}\n",
                        r.direction, r.reference_type, r.target_node
                    )
                })
                .collect();
            refs.sort();
            text.extend(refs);
            seen.insert(id.to_string(), text);
        }
        seen.into_iter()
            .map(|(id, t)| format!("{id}\n{t}"))
            .collect()
    }

    #[test]
    fn the_address_space_matches_the_golden_text() {
        let mut a = AddressSpace::new();
        a.add_namespace(NAMESPACE_URI, 2);
        populate(&mut a, 2, &settings());
        let text = fingerprint(&a, 2);
        if let Ok(path) = std::env::var("HMI_WRITE_OPCUA_SPACE_GOLDEN") {
            std::fs::write(path, &text).unwrap();
        }
        assert_eq!(text, include_str!("testdata/opcua_address_space.txt"));
    }
}

/// Golden comparison of the OPC UA operator methods (`MachineNodes::call_one`): status
/// and outputs and the command counters for each way a call can end. The expected text
/// in `testdata/opcua_calls.txt` was computed from `call_one` as it stood before it was
/// cut into named checks; it changes only on an intended change of the methods.
#[cfg(test)]
mod call_golden_tests {
    use super::*;

    #[test]
    fn method_calls_match_the_golden_text() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let (app, jobs) = crate::web::command_golden_tests::app(dir.path(), true);
        // No controller link answers: the hand-over's own refusal.
        drop(jobs);
        let file = shield_config::ConfigFile::parse("", "test.toml").expect("empty config");
        let nodes = MachineNodes {
            app: Arc::clone(&app),
            settings: OpcuaSettings {
                cfg: file.opcua().expect("opcua defaults"),
                pki_dir: PathBuf::from("pki"),
                machine: file.machine().expect("machine defaults"),
                velocity_max_mps: 1.5e-3,
                p_max_n: 2.4e7,
            },
            namespace: NamespaceMetadata::default(),
        };
        let user = |n: &str| UserToken(format!("{USER_TOKEN_PREFIX}{n}"));
        let d = Variant::Double;
        let cases: Vec<(&str, UserToken, OperatorAction, Vec<Variant>)> = vec![
            (
                "removed account",
                user("ghost"),
                OperatorAction::Hold,
                vec![],
            ),
            (
                "viewer",
                user("vic"),
                OperatorAction::SetVelocity,
                vec![d(0.001)],
            ),
            ("missing", user("olga"), OperatorAction::SetVelocity, vec![]),
            (
                "type",
                user("olga"),
                OperatorAction::SetVelocity,
                vec![Variant::Int32(1)],
            ),
            (
                "too many",
                user("olga"),
                OperatorAction::SetVelocity,
                vec![d(0.001), d(0.001)],
            ),
            (
                "out of range",
                user("olga"),
                OperatorAction::SetVelocity,
                vec![d(9.0)],
            ),
            (
                "hold with args",
                user("olga"),
                OperatorAction::Hold,
                vec![d(1.0)],
            ),
            (
                "set velocity",
                user("olga"),
                OperatorAction::SetVelocity,
                vec![d(0.001)],
            ),
            (
                "acknowledge",
                user("olga"),
                OperatorAction::Acknowledge,
                vec![],
            ),
            ("resume", user("olga"), OperatorAction::Resume, vec![]),
            ("hold", user("olga"), OperatorAction::Hold, vec![]),
            ("burst 1", user("olga"), OperatorAction::Hold, vec![]),
            ("burst 2", user("olga"), OperatorAction::Hold, vec![]),
            ("burst 3", user("olga"), OperatorAction::Hold, vec![]),
            ("burst 4", user("olga"), OperatorAction::Hold, vec![]),
        ];
        let text = rt.block_on(async {
            let mut text = String::new();
            for (case, token, action, args) in cases {
                let c = nodes.call_one(&token, action, &args).await;
                text += &format!(
                    "{case}: {:?} {:?} counts={:?}\n",
                    c.status,
                    c.outputs,
                    app.shared.command_counts()
                );
            }
            text
        });
        if let Ok(path) = std::env::var("HMI_WRITE_OPCUA_CALLS_GOLDEN") {
            std::fs::write(path, &text).unwrap();
        }
        assert_eq!(text, include_str!("testdata/opcua_calls.txt"));
    }
}
