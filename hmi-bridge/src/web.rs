//! The HTTP side: routes, the embedded page, the SSE stream and the operator command
//! endpoint (authentication, role, rate limit, validation, forwarding to the iceoryx2
//! thread, the audit record of every outcome), login and logout.

use std::convert::Infallible;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use axum::Router;
use axum::body::Body;
use axum::extract::{ConnectInfo, RawQuery, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde_json::json;
use shield_protocol::{OperatorAction, ResponseCode};
use tokio::sync::{oneshot, watch};

use crate::auth::{
    FAILURE_WINDOW, FailureLimiter, Identity, MAX_FAILURES, MAX_FAILURES_PER_ADDR, Sessions,
    UserStore, addr_key, user_key,
};
use crate::ipc::{COMMAND_TIMEOUT, CommandJob, CommandOutcome};
use crate::state::{CommandLabel, CommandResult, LoginResult, Shared};
use crate::users::API_TOKEN_PREFIX;
use crate::views;

/// Largest accepted command body [bytes].
pub const BODY_LIMIT: usize = 4096;
/// Operator commands per second (sustained and burst).
pub const RATE_PER_S: f64 = 10.0;
/// SSE event period (20 Hz).
pub const STREAM_PERIOD: Duration = Duration::from_millis(50);

const INDEX_HTML: &str = include_str!("../assets/index.html");
const APP_JS: &str = include_str!("../assets/app.js");
const APP_CSS: &str = include_str!("../assets/app.css");
const FAVICON_SVG: &str = include_str!("../assets/favicon.svg");

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    last: Instant,
}

/// Name of the session cookie.
pub const SESSION_COOKIE: &str = "shield_session";

/// State of the web side.
#[derive(Debug)]
pub struct App {
    /// The shared snapshot.
    pub shared: Arc<Shared>,
    jobs: Sender<CommandJob>,
    /// The operator accounts.
    pub users: UserStore,
    /// Login sessions.
    pub sessions: Sessions,
    user_failures: FailureLimiter,
    addr_failures: FailureLimiter,
    bucket: Mutex<Bucket>,
    next_request_id: AtomicU64,
    shutdown: watch::Receiver<bool>,
}

impl App {
    /// Web state over the accounts of `users`, sessions living `session_ttl`.
    #[must_use]
    pub fn new(
        shared: Arc<Shared>,
        jobs: Sender<CommandJob>,
        users: UserStore,
        session_ttl: Duration,
        shutdown: watch::Receiver<bool>,
    ) -> Self {
        // Request ids unique across bridge restarts too: start at the wall clock in ns.
        let start = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(1)
            .max(1);
        Self {
            shared,
            jobs,
            users,
            sessions: Sessions::new(session_ttl),
            user_failures: FailureLimiter::new(MAX_FAILURES),
            addr_failures: FailureLimiter::new(MAX_FAILURES_PER_ADDR),
            bucket: Mutex::new(Bucket {
                tokens: RATE_PER_S,
                last: Instant::now(),
            }),
            next_request_id: AtomicU64::new(start),
            shutdown,
        }
    }

    /// One token of the bridge's command rate limit, shared by every edge
    /// ([`RATE_PER_S`] sustained and burst).
    pub fn take_rate_token(&self) -> bool {
        let mut b = self
            .bucket
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let now = Instant::now();
        let dt = now.saturating_duration_since(b.last).as_secs_f64();
        // Never back: `now` is monotonic, and a test may set `last` ahead to hold the
        // bucket where it is (no refill while it runs, whatever the machine's speed).
        b.last = b.last.max(now);
        b.tokens = (b.tokens + dt * RATE_PER_S).min(RATE_PER_S);
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            true
        } else {
            false
        }
    }

    /// Whether commands are possible at all, and what the HMI says about it.
    #[must_use]
    pub fn access(&self) -> views::Access {
        let n = self.users.current().users.len();
        if n == 0 {
            views::Access {
                writes_enabled: false,
                note: format!(
                    "operator commands are disabled: no operator account in {} (add one with `hmi-bridge user add NAME --role operator`)",
                    self.users.path().display()
                ),
            }
        } else {
            views::Access {
                writes_enabled: true,
                note: format!("{n} account(s); log in to command"),
            }
        }
    }

    /// The caller of a request: a session token or an API token, as `Authorization:
    /// Bearer` or (sessions only) the session cookie.
    fn identify(&self, headers: &HeaderMap) -> Result<Identity, AuthFailure> {
        let users = self.users.current();
        if users.users.is_empty() {
            return Err(AuthFailure::Disabled);
        }
        let Some(token) = presented_token(headers) else {
            return Err(AuthFailure::Missing);
        };
        let user = if token.starts_with(API_TOKEN_PREFIX) {
            users.by_api_token(&token).map(|u| u.name.clone())
        } else {
            self.sessions.user_of(&token, Instant::now())
        };
        let Some(name) = user else {
            return Err(AuthFailure::Invalid);
        };
        // The role as the file holds it now: a removed account's sessions end with it.
        users
            .get(&name)
            .map(|u| Identity {
                user: u.name.clone(),
                role: u.role,
            })
            .ok_or(AuthFailure::Invalid)
    }
}

/// Why a request carries no usable identity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AuthFailure {
    /// No account exists: writes disabled.
    Disabled,
    /// No credential presented.
    Missing,
    /// Unknown, expired or logged-out token, or its account was removed.
    Invalid,
}

/// `Authorization: Bearer <t>`, else the session cookie.
fn presented_token(headers: &HeaderMap) -> Option<String> {
    if let Some(v) = headers.get(header::AUTHORIZATION) {
        return v
            .to_str()
            .ok()
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .map(str::to_owned);
    }
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == SESSION_COOKIE)
        .map(|(_, v)| v.trim().to_owned())
        .filter(|t| !t.is_empty())
}

/// One audit record: every command, accepted or refused, and every login and logout.
/// Accepted at info, refused at warn; target `audit`.
pub fn audit(
    user: &str,
    role: &str,
    command: &str,
    argument: &str,
    result: &str,
    controller_response: &str,
) {
    if result == "accepted" {
        tracing::info!(target: "audit", user, role, command, argument, result, controller_response, "operator command");
    } else {
        tracing::warn!(target: "audit", user, role, command, argument, result, controller_response, "operator command");
    }
}

impl App {
    /// One audit record ([`audit`]) that also goes into the HMI's event list. What an
    /// unauthenticated caller causes (refusals before authentication, failed and
    /// rate-limited logins: `role = "-"`) stays in the audit log and the login counters
    /// only: anyone can send it, and it must not push the operators' record out of the
    /// bounded list.
    pub fn audit(
        &self,
        user: &str,
        role: &str,
        command: &str,
        argument: &str,
        result: &str,
        controller_response: &str,
    ) {
        audit(user, role, command, argument, result, controller_response);
        if role != "-" {
            self.shared.log_operator(crate::events::Operator {
                user: user.to_owned(),
                role: role.to_owned(),
                command: command.to_owned(),
                argument: argument.to_owned(),
                result: result.to_owned(),
                response: controller_response.to_owned(),
            });
        }
    }
}

/// All routes.
pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/index.html", get(index))
        .route("/app.js", get(app_js))
        .route("/app.css", get(app_css))
        // Browsers ask for an icon; without one every page load logs a 404 in the console.
        .route("/favicon.svg", get(favicon))
        .route("/favicon.ico", get(favicon))
        .route("/healthz", get(healthz))
        .route("/api/status", get(status))
        .route("/api/stream", get(stream))
        .route("/api/history", get(history_json))
        .route("/api/history.csv", get(history_csv))
        .route("/api/events", get(events))
        .route("/metrics", get(metrics))
        .route("/api/command", post(command))
        .route("/api/login", post(login))
        .route("/api/logout", post(logout))
        .route("/api/session", get(session))
        .fallback(not_found)
        .with_state(app)
}

fn asset(ctype: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, ctype),
            (header::CACHE_CONTROL, "no-cache"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            // Everything is served from here; nothing may be loaded from elsewhere.
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
            ),
        ],
        body,
    )
        .into_response()
}

async fn index() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML)
}

async fn app_js() -> Response {
    asset("text/javascript; charset=utf-8", APP_JS)
}

async fn app_css() -> Response {
    asset("text/css; charset=utf-8", APP_CSS)
}

async fn favicon() -> Response {
    asset("image/svg+xml", FAVICON_SVG)
}

fn json_response(status: StatusCode, body: String) -> Response {
    (
        status,
        [
            (header::CONTENT_TYPE, "application/json"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        body,
    )
        .into_response()
}

fn json_value(status: StatusCode, v: &serde_json::Value) -> Response {
    json_response(status, v.to_string())
}

async fn not_found() -> Response {
    json_value(StatusCode::NOT_FOUND, &json!({"error": "not found"}))
}

async fn healthz(State(app): State<Arc<App>>) -> Response {
    let s = app.shared.snapshot();
    json_value(
        StatusCode::OK,
        &json!({"status": "ok", "controller_connected": s.connected(), "data_age_s": s.data_age_s()}),
    )
}

async fn status(State(app): State<Arc<App>>) -> Response {
    let s = app.shared.snapshot();
    json_response(
        StatusCode::OK,
        views::status_json(&s, &app.shared.settings, &app.access()),
    )
}

async fn metrics(State(app): State<Arc<App>>) -> Response {
    let s = app.shared.snapshot();
    let mut body =
        views::metrics_text(&s, &app.shared.command_counts(), &app.shared.login_counts());
    if let Some(m) = app.shared.mqtt.get() {
        m.metrics_text(&mut body);
    }
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        body,
    )
        .into_response()
}

async fn stream(State(app): State<Arc<App>>) -> Response {
    let mut interval = tokio::time::interval(STREAM_PERIOD);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let shutdown = app.shutdown.clone();
    let s = futures_util::stream::unfold(
        (app, interval, shutdown),
        |(app, mut interval, mut shutdown)| async move {
            if *shutdown.borrow() {
                return None;
            }
            tokio::select! {
                _ = interval.tick() => {}
                // Graceful shutdown ends the stream so the server can finish.
                _ = shutdown.changed() => return None,
            }
            let snap = app.shared.snapshot();
            let ev = Event::default().data(views::status_json(
                &snap,
                &app.shared.settings,
                &app.access(),
            ));
            Some((Ok::<_, Infallible>(ev), (app, interval, shutdown)))
        },
    );
    let mut r = Sse::new(s)
        .keep_alive(KeepAlive::new().interval(Duration::from_secs(5)))
        .into_response();
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    r
}

/// `seconds=N` of a query string, clamped to `[0, max]`; None when absent.
fn parse_seconds(query: Option<&str>, max: f64) -> Result<f64, Response> {
    let Some(q) = query else { return Ok(max) };
    let Some(raw) = q.split('&').find_map(|kv| kv.strip_prefix("seconds=")) else {
        return Ok(max);
    };
    match raw.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v.clamp(0.0, max)),
        _ => Err(json_value(
            StatusCode::BAD_REQUEST,
            &json!({
                "error": format!("query parameter `seconds` = {raw:?} must be a number of seconds in [0, {max}]"),
                "field": "seconds",
                "allowed_min": 0.0,
                "allowed_max": max,
            }),
        )),
    }
}

async fn history_json(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> Response {
    let st = &app.shared.settings;
    let seconds = match parse_seconds(q.as_deref(), st.history_s) {
        Ok(s) => s,
        Err(r) => return r,
    };
    let (now, pts) = app.shared.history(seconds);
    json_response(
        StatusCode::OK,
        views::history_json(now, seconds, st.history_rate_hz, &pts),
    )
}

/// `limit=N` of a query string: at most N events, clamped to `[0, max]` (absent: `max`,
/// everything kept). Not a whole number: the 400 body naming the field and the range.
fn parse_limit(query: Option<&str>, max: usize) -> Result<usize, serde_json::Value> {
    let Some(raw) = query.and_then(|q| q.split('&').find_map(|kv| kv.strip_prefix("limit=")))
    else {
        return Ok(max);
    };
    match raw.parse::<u64>() {
        Ok(n) => Ok(usize::try_from(n).unwrap_or(usize::MAX).min(max)),
        Err(_) => Err(json!({
            "error": format!("query parameter `limit` = {raw:?} must be a whole number of events in [0, {max}]"),
            "field": "limit",
            "allowed_min": 0,
            "allowed_max": max,
        })),
    }
}

async fn events(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> Response {
    let limit = match parse_limit(q.as_deref(), crate::events::CAPACITY) {
        Ok(n) => n,
        Err(body) => return json_value(StatusCode::BAD_REQUEST, &body),
    };
    let copy = app.shared.events(limit);
    json_response(
        StatusCode::OK,
        views::events_json(&copy, app.shared.stamp()),
    )
}

/// The bridge's clock for an answer: `t_unix_ms` and the local `time` (HH:MM:SS) an
/// operator reads.
fn stamp_fields(v: &mut serde_json::Value) {
    let ms = crate::state::unix_ms_now();
    v["t_unix_ms"] = json!(ms);
    v["time"] = json!(views::local_time(ms).hms);
}

fn json_stamped(status: StatusCode, mut v: serde_json::Value) -> Response {
    stamp_fields(&mut v);
    json_value(status, &v)
}

async fn history_csv(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> Response {
    let seconds = match parse_seconds(q.as_deref(), app.shared.settings.history_s) {
        Ok(s) => s,
        Err(r) => return r,
    };
    let (_, pts) = app.shared.history(seconds);
    (
        [
            (header::CONTENT_TYPE, "text/csv; charset=utf-8"),
            (
                header::CONTENT_DISPOSITION,
                "inline; filename=\"shield-history.csv\"",
            ),
        ],
        views::history_csv(&pts),
    )
        .into_response()
}

/// A validated operator command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Action.
    pub action: OperatorAction,
    /// Velocity for set-velocity [m/s], 0 otherwise.
    pub value_mps: f64,
}

/// Why a command body is refused: message and the field it concerns.
#[derive(Debug, Clone, PartialEq)]
pub struct BadCommand {
    /// Human-readable reason naming the field and the allowed values.
    pub message: String,
    /// Field concerned (None: the body as a whole).
    pub field: Option<&'static str>,
}

const ACTIONS: &str = "\"hold\", \"resume\", \"set_velocity\", \"acknowledge\"";

/// Parses and validates a command body against V_max [m/s].
pub fn parse_command(body: &[u8], v_max: f64) -> Result<Command, BadCommand> {
    let expected = format!(
        "expected {{\"action\": one of {ACTIONS}, \"value_mps\": number in [0, {v_max}] m/s (set_velocity only)}}"
    );
    let v: serde_json::Value = serde_json::from_slice(body).map_err(|e| BadCommand {
        message: format!("body is not valid JSON ({e}); {expected}"),
        field: None,
    })?;
    let Some(obj) = v.as_object() else {
        return Err(BadCommand {
            message: format!("body must be a JSON object; {expected}"),
            field: None,
        });
    };
    if let Some(k) = obj.keys().find(|k| *k != "action" && *k != "value_mps") {
        return Err(BadCommand {
            message: format!("unknown field `{k}`; {expected}"),
            field: None,
        });
    }
    let action = match obj.get("action").and_then(serde_json::Value::as_str) {
        Some("hold") => OperatorAction::Hold,
        Some("resume") => OperatorAction::Resume,
        Some("set_velocity") => OperatorAction::SetVelocity,
        Some("acknowledge") => OperatorAction::Acknowledge,
        Some(other) => {
            return Err(BadCommand {
                message: format!("field `action` = {other:?} is unknown; allowed: {ACTIONS}"),
                field: Some("action"),
            });
        }
        None => {
            return Err(BadCommand {
                message: format!("field `action` is missing or not a string; allowed: {ACTIONS}"),
                field: Some("action"),
            });
        }
    };
    if action != OperatorAction::SetVelocity {
        return Ok(Command {
            action,
            value_mps: 0.0,
        });
    }
    let range = format!("[0, {v_max}] m/s");
    let value = match obj.get("value_mps") {
        Some(serde_json::Value::Number(n)) => n.as_f64().unwrap_or(f64::NAN),
        // "NaN" / "inf" cannot be JSON numbers; accept the spelling only to refuse it clearly.
        Some(serde_json::Value::String(s)) => match s.parse::<f64>() {
            Ok(v) if !v.is_finite() => v,
            _ => {
                return Err(BadCommand {
                    message: format!("field `value_mps` must be a JSON number in {range}"),
                    field: Some("value_mps"),
                });
            }
        },
        Some(_) => {
            return Err(BadCommand {
                message: format!("field `value_mps` must be a JSON number in {range}"),
                field: Some("value_mps"),
            });
        }
        None => {
            return Err(BadCommand {
                message: format!(
                    "field `value_mps` is required for set_velocity: a number in {range}"
                ),
                field: Some("value_mps"),
            });
        }
    };
    Ok(Command {
        action,
        value_mps: check_velocity(value, v_max)?,
    })
}

/// The bridge's check of a set-velocity value, for every edge: finite and in
/// [0, `v_max`] m/s (the controller checks again).
pub fn check_velocity(value: f64, v_max: f64) -> Result<f64, BadCommand> {
    let range = format!("[0, {v_max}] m/s");
    if !value.is_finite() {
        return Err(BadCommand {
            message: format!("field `value_mps` = {value} is not finite; allowed: {range}"),
            field: Some("value_mps"),
        });
    }
    if !(0.0..=v_max).contains(&value) {
        return Err(BadCommand {
            message: format!("field `value_mps` = {value} is outside the allowed range {range}"),
            field: Some("value_mps"),
        });
    }
    Ok(value)
}

/// Who is commanding, for the audit log and the metrics (before authentication: "-").
#[derive(Debug, Clone)]
pub struct Actor {
    /// The account name.
    pub user: String,
    /// Its role's name.
    pub role: &'static str,
}

impl Actor {
    /// Not yet authenticated.
    #[must_use]
    pub fn anonymous() -> Actor {
        Actor {
            user: "-".into(),
            role: "-",
        }
    }
}

/// Audits and counts one command outcome.
pub fn record(
    app: &App,
    actor: &Actor,
    command: CommandLabel,
    argument: &str,
    r: CommandResult,
    controller_response: &str,
) {
    app.shared.count_command(command, r);
    app.audit(
        &actor.user,
        actor.role,
        command.label(),
        argument,
        r.label(),
        controller_response,
    );
}

#[allow(clippy::too_many_arguments)]
fn refuse(
    app: &App,
    actor: &Actor,
    command: CommandLabel,
    argument: &str,
    r: CommandResult,
    status: StatusCode,
    v: &serde_json::Value,
) -> Response {
    record(app, actor, command, argument, r, "-");
    json_stamped(status, v.clone())
}

fn action_name(a: OperatorAction) -> &'static str {
    match a {
        OperatorAction::Hold => "hold",
        OperatorAction::Resume => "resume",
        OperatorAction::SetVelocity => "set_velocity",
        OperatorAction::Acknowledge => "acknowledge",
    }
}

/// The metrics label of an action.
#[must_use]
pub fn label_of(a: OperatorAction) -> CommandLabel {
    match a {
        OperatorAction::Hold => CommandLabel::Hold,
        OperatorAction::Resume => CommandLabel::Resume,
        OperatorAction::SetVelocity => CommandLabel::SetVelocity,
        OperatorAction::Acknowledge => CommandLabel::Acknowledge,
    }
}

fn unauthorized(msg: &str) -> serde_json::Value {
    json!({"error": msg})
}

fn with_www_authenticate(mut r: Response) -> Response {
    r.headers_mut()
        .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    r
}

async fn command(State(app): State<Arc<App>>, headers: HeaderMap, body: Body) -> Response {
    if let Some(r) = refuse_declared_too_large(&app, &headers) {
        return r;
    }
    let who = match identify_commander(&app, &headers) {
        Ok(who) => who,
        Err(r) => return r,
    };
    let actor = Actor {
        user: who.user.clone(),
        role: who.role.name(),
    };
    let Ok(bytes) = axum::body::to_bytes(body, BODY_LIMIT).await else {
        return refuse(
            &app,
            &actor,
            CommandLabel::Unknown,
            "",
            CommandResult::TooLarge,
            StatusCode::PAYLOAD_TOO_LARGE,
            &too_large_body(),
        );
    };
    let v_max = app.shared.settings.velocity_max_mps;
    let parsed = parse_command(&bytes, v_max);
    let (label, argument) = audit_name(&parsed);
    if let Some(r) = refuse_role_or_rate(&app, &actor, &who, label, &argument) {
        return r;
    }
    let cmd = match parsed {
        Ok(c) => c,
        Err(b) => return refuse_bad_command(&app, &actor, &b, v_max),
    };
    forward(&app, &actor, cmd, &argument).await
}

/// The answer to a body over [`BODY_LIMIT`].
fn too_large_body() -> serde_json::Value {
    json!({"error": format!("request body larger than {BODY_LIMIT} bytes")})
}

/// A declared `Content-Length` over [`BODY_LIMIT`] is refused before anything is read.
fn refuse_declared_too_large(app: &App, headers: &HeaderMap) -> Option<Response> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    declared.is_some_and(|n| n > BODY_LIMIT as u64).then(|| {
        refuse(
            app,
            &Actor::anonymous(),
            CommandLabel::Unknown,
            "",
            CommandResult::TooLarge,
            StatusCode::PAYLOAD_TOO_LARGE,
            &too_large_body(),
        )
    })
}

/// Who sends the command; the refusal (403 without accounts, 401 with
/// `WWW-Authenticate` without or with a bad token) otherwise.
fn identify_commander(app: &App, headers: &HeaderMap) -> Result<Identity, Response> {
    let anonymous_refusal = |result, status, body: &serde_json::Value| {
        refuse(
            app,
            &Actor::anonymous(),
            CommandLabel::Unknown,
            "",
            result,
            status,
            body,
        )
    };
    match app.identify(headers) {
        Ok(who) => Ok(who),
        Err(AuthFailure::Disabled) => {
            let note = app.access().note;
            Err(anonymous_refusal(
                CommandResult::Forbidden,
                StatusCode::FORBIDDEN,
                &json!({ "error": note }),
            ))
        }
        Err(AuthFailure::Missing) => Err(with_www_authenticate(anonymous_refusal(
            CommandResult::Unauthorized,
            StatusCode::UNAUTHORIZED,
            &unauthorized(
                "not logged in: log in on the HMI, or send `Authorization: Bearer <token>` (POST /api/login gives one)",
            ),
        ))),
        Err(AuthFailure::Invalid) => Err(with_www_authenticate(anonymous_refusal(
            CommandResult::Unauthorized,
            StatusCode::UNAUTHORIZED,
            &unauthorized("session expired, logged out or unknown token: log in again"),
        ))),
    }
}

/// The command and argument the audit names, even when the role or the rate refuses it.
fn audit_name(parsed: &Result<Command, BadCommand>) -> (CommandLabel, String) {
    match parsed {
        Ok(c) if c.action == OperatorAction::SetVelocity => {
            (label_of(c.action), format!("{} m/s", c.value_mps))
        }
        Ok(c) => (label_of(c.action), String::new()),
        Err(_) => (CommandLabel::Unknown, String::new()),
    }
}

/// 403 for a role that may not command, else 429 (`Retry-After: 1`) when the rate
/// limit has no token left; `None` when the command may go on.
fn refuse_role_or_rate(
    app: &App,
    actor: &Actor,
    who: &Identity,
    label: CommandLabel,
    argument: &str,
) -> Option<Response> {
    if !who.role.may_command() {
        return Some(refuse(
            app,
            actor,
            label,
            argument,
            CommandResult::Forbidden,
            StatusCode::FORBIDDEN,
            &json!({"error": format!("user {} has role {}, which may not command (operator or engineer may)", who.user, who.role)}),
        ));
    }
    if !app.take_rate_token() {
        let mut r = refuse(
            app,
            actor,
            label,
            argument,
            CommandResult::RateLimited,
            StatusCode::TOO_MANY_REQUESTS,
            &json!({"error": format!("rate limit: at most {RATE_PER_S} commands per second")}),
        );
        r.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        return Some(r);
    }
    None
}

/// 400 for a body that is not a valid command; an out-of-range velocity also names
/// the allowed range.
fn refuse_bad_command(app: &App, actor: &Actor, b: &BadCommand, v_max: f64) -> Response {
    let mut v = json!({"error": b.message, "field": b.field});
    if b.field == Some("value_mps") {
        v["allowed_min_mps"] = json!(0.0);
        v["allowed_max_mps"] = json!(v_max);
    }
    refuse(
        app,
        actor,
        CommandLabel::Unknown,
        "",
        CommandResult::BadRequest,
        StatusCode::BAD_REQUEST,
        &v,
    )
}

/// What became of a command handed to the controller; already audited and counted.
#[derive(Debug, Clone, PartialEq)]
pub enum Dispatched {
    /// The controller answered.
    Answered {
        /// The request id.
        request_id: u64,
        /// The controller applied it.
        accepted: bool,
        /// Its response code.
        code: u32,
        /// The code's name.
        code_name: String,
        /// The velocity set point in force after it [m/s].
        applied_value_mps: f64,
    },
    /// No controller serves operator requests, or it did not answer in time.
    NoAnswer {
        /// The request id.
        request_id: u64,
        /// Which of the two.
        why: &'static str,
    },
    /// The bridge's iceoryx2 operator channel is down.
    Unavailable {
        /// The request id.
        request_id: u64,
    },
}

impl App {
    /// The one way a command reaches the controller, for every edge (REST, OPC UA):
    /// the request to the iceoryx2 thread, the wait for the controller's answer, the
    /// audit record and the counters. Role and rate are the caller's checks before it
    /// ([`App::take_rate_token`]).
    pub async fn dispatch(&self, actor: &Actor, cmd: Command, argument: &str) -> Dispatched {
        let request_id = self.next_request_id.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        let job = CommandJob {
            request_id,
            action: cmd.action,
            value_mps: cmd.value_mps,
            reply: tx,
        };
        let label = label_of(cmd.action);
        let sent = self.jobs.send(job).is_ok();
        let outcome = if sent {
            // The iceoryx2 thread times out after COMMAND_TIMEOUT; this is only a backstop.
            match tokio::time::timeout(COMMAND_TIMEOUT + Duration::from_millis(500), rx).await {
                Ok(Ok(o)) => o,
                Ok(Err(_)) => CommandOutcome::Unavailable,
                Err(_) => CommandOutcome::Timeout,
            }
        } else {
            CommandOutcome::Unavailable
        };
        match outcome {
            CommandOutcome::Response(resp) => {
                let code_name = ResponseCode::try_from(resp.code).map_or_else(
                    |_| format!("unknown ({})", resp.code),
                    |c| c.name().to_owned(),
                );
                let accepted = resp.accepted != 0;
                let response = format!("request {request_id}: {code_name}");
                let result = if accepted {
                    CommandResult::Accepted
                } else {
                    CommandResult::Refused
                };
                record(self, actor, label, argument, result, &response);
                Dispatched::Answered {
                    request_id,
                    accepted,
                    code: resp.code,
                    code_name,
                    applied_value_mps: resp.applied_value_mps,
                }
            }
            CommandOutcome::NoServer | CommandOutcome::Timeout => {
                let why = if outcome == CommandOutcome::NoServer {
                    "no controller is serving operator requests"
                } else {
                    "the controller did not answer within 1 s"
                };
                record(
                    self,
                    actor,
                    label,
                    argument,
                    CommandResult::Timeout,
                    &format!("request {request_id}: {why}"),
                );
                Dispatched::NoAnswer { request_id, why }
            }
            CommandOutcome::Unavailable => {
                record(
                    self,
                    actor,
                    label,
                    argument,
                    CommandResult::Error,
                    &format!("request {request_id}: iceoryx2 operator channel unavailable"),
                );
                Dispatched::Unavailable { request_id }
            }
        }
    }
}

async fn forward(app: &App, actor: &Actor, cmd: Command, argument: &str) -> Response {
    let action = action_name(cmd.action);
    match app.dispatch(actor, cmd, argument).await {
        Dispatched::Answered {
            request_id,
            accepted,
            code,
            code_name,
            applied_value_mps,
        } => {
            let mut v = json!({
                "request_id": request_id,
                "action": action,
                "accepted": accepted,
                "code": code,
                "code_name": code_name,
                "applied_value_mps": applied_value_mps,
                "user": actor.user,
            });
            if accepted {
                json_stamped(StatusCode::OK, v)
            } else {
                v["error"] = json!(format!("controller refused: {code_name}"));
                json_stamped(StatusCode::CONFLICT, v)
            }
        }
        Dispatched::NoAnswer { request_id, why } => json_stamped(
            StatusCode::GATEWAY_TIMEOUT,
            json!({"request_id": request_id, "action": action, "error": why}),
        ),
        Dispatched::Unavailable { request_id } => json_stamped(
            StatusCode::GATEWAY_TIMEOUT,
            json!({"request_id": request_id, "action": action, "error": "iceoryx2 operator channel unavailable"}),
        ),
    }
}

/// The outcome of a password check ([`App::verify_login`]); counted and audited already.
#[derive(Debug, Clone)]
pub enum LoginCheck {
    /// The account exists and the password is its own.
    Verified(crate::users::User),
    /// No account exists: writes are disabled.
    Disabled,
    /// Too many failed logins for the user or the source.
    RateLimited,
    /// Wrong user name or password.
    Failed,
}

impl App {
    /// The one password check of every edge (web login, OPC UA user tokens): the
    /// failed-login limits per user and per source `akey`, argon2 off the async
    /// workers (an unknown name costs as much as a wrong password), the login counters
    /// and the audit record (`source` names where it came from).
    pub async fn verify_login(
        &self,
        username: &str,
        password: String,
        source: &str,
        akey: &str,
    ) -> LoginCheck {
        let now = Instant::now();
        let users = self.users.current();
        if users.users.is_empty() {
            self.shared.count_login(LoginResult::Disabled);
            self.audit(username, "-", "login", "", "disabled", "-");
            return LoginCheck::Disabled;
        }
        let ukey = user_key(username);
        if self.user_failures.locked(&ukey, now) || self.addr_failures.locked(akey, now) {
            self.shared.count_login(LoginResult::RateLimited);
            tracing::warn!(user = %username, source = %source, "login refused: too many failed logins");
            self.audit(
                username,
                "-",
                "login",
                &format!("from {source}"),
                "rate_limited",
                "-",
            );
            return LoginCheck::RateLimited;
        }
        let user = users.get(username).cloned();
        let phc = user.as_ref().map(|u| u.password_hash.clone());
        // argon2 takes tens of ms: off the async workers (the dummy hash's first
        // computation too).
        let good = tokio::task::spawn_blocking(move || {
            let known = phc.is_some();
            let phc = phc.unwrap_or_else(|| dummy_hash().to_owned());
            crate::users::verify_password(&password, &phc) && known
        })
        .await
        .unwrap_or(false);
        let Some(user) = user.filter(|_| good) else {
            self.user_failures.fail(&ukey, now);
            self.addr_failures.fail(akey, now);
            self.shared.count_login(LoginResult::Failed);
            tracing::warn!(user = %username, source = %source, "login failed: wrong user name or password");
            self.audit(
                username,
                "-",
                "login",
                &format!("from {source}"),
                "unauthorized",
                "-",
            );
            return LoginCheck::Failed;
        };
        self.user_failures.clear(&ukey);
        LoginCheck::Verified(user)
    }
}

/// A PHC string to verify unknown names against, so an unknown user costs as much time
/// as a wrong password.
fn dummy_hash() -> &'static str {
    static H: OnceLock<String> = OnceLock::new();
    H.get_or_init(|| {
        crate::users::hash_password("no such user, no such password").unwrap_or_default()
    })
}

fn session_cookie(token: &str, max_age_s: u64) -> HeaderValue {
    HeaderValue::from_str(&format!(
        "{SESSION_COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={max_age_s}"
    ))
    .unwrap_or_else(|_| HeaderValue::from_static("shield_session=; Max-Age=0; Path=/"))
}

async fn login(
    State(app): State<Arc<App>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    body: Body,
) -> Response {
    let now = Instant::now();
    let source = peer.ip();
    let req = match read_login_request(body).await {
        Ok(req) => req,
        Err(r) => return r,
    };
    let user = match app
        .verify_login(
            &req.username,
            req.password,
            &source.to_string(),
            &addr_key(source),
        )
        .await
    {
        LoginCheck::Verified(u) => u,
        LoginCheck::Disabled => {
            return json_stamped(StatusCode::FORBIDDEN, json!({"error": app.access().note}));
        }
        LoginCheck::RateLimited => return too_many_failed_logins(),
        LoginCheck::Failed => {
            return with_www_authenticate(json_stamped(
                StatusCode::UNAUTHORIZED,
                json!({"error": "wrong user name or password"}),
            ));
        }
    };
    accept_login(&app, &user, source, now)
}

/// The body of `POST /api/login`.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct LoginRequest {
    username: String,
    password: String,
}

/// The login request, or 413 for a body over [`BODY_LIMIT`] and 400 for anything but
/// `{"username", "password"}`.
async fn read_login_request(body: Body) -> Result<LoginRequest, Response> {
    let Ok(bytes) = axum::body::to_bytes(body, BODY_LIMIT).await else {
        return Err(json_value(
            StatusCode::PAYLOAD_TOO_LARGE,
            &json!({"error": format!("request body larger than {BODY_LIMIT} bytes")}),
        ));
    };
    serde_json::from_slice::<LoginRequest>(&bytes).map_err(|_| {
        json_value(
            StatusCode::BAD_REQUEST,
            &json!({"error": "expected {\"username\": string, \"password\": string}"}),
        )
    })
}

/// 429 with `Retry-After` for a user or source over the failed-login limit.
fn too_many_failed_logins() -> Response {
    let mut r = json_stamped(
        StatusCode::TOO_MANY_REQUESTS,
        json!({"error": format!("too many failed logins: at most {MAX_FAILURES} per {} s for a user, {MAX_FAILURES_PER_ADDR} for an address; try again later", FAILURE_WINDOW.as_secs())}),
    );
    r.headers_mut().insert(
        header::RETRY_AFTER,
        HeaderValue::from(FAILURE_WINDOW.as_secs()),
    );
    r
}

/// A verified login: a new session, counted and audited, answered with its token (also
/// as the session cookie).
fn accept_login(app: &App, user: &crate::users::User, source: IpAddr, now: Instant) -> Response {
    let token = match app.sessions.create(&user.name, now) {
        Ok(t) => t,
        Err(e) => {
            tracing::error!("cannot create a session: {e}");
            return json_value(
                StatusCode::INTERNAL_SERVER_ERROR,
                &json!({"error": "cannot create a session"}),
            );
        }
    };
    app.shared.count_login(LoginResult::Success);
    app.audit(
        &user.name,
        user.role.name(),
        "login",
        &format!("from {source}"),
        "accepted",
        "-",
    );
    let ttl = app.sessions.ttl().as_secs();
    let mut r = json_stamped(
        StatusCode::OK,
        json!({
            "token": token,
            "token_type": "Bearer",
            "user": user.name,
            "role": user.role.name(),
            "may_command": user.role.may_command(),
            "expires_in_s": ttl,
        }),
    );
    r.headers_mut()
        .insert(header::SET_COOKIE, session_cookie(&token, ttl));
    r
}

async fn logout(State(app): State<Arc<App>>, headers: HeaderMap) -> Response {
    let who = app.identify(&headers).ok();
    let ended = presented_token(&headers).is_some_and(|t| app.sessions.remove(&t));
    if let Some(w) = &who {
        app.audit(&w.user, w.role.name(), "logout", "", "accepted", "-");
    }
    let mut r = json_stamped(StatusCode::OK, json!({"logged_out": ended}));
    r.headers_mut()
        .insert(header::SET_COOKIE, session_cookie("", 0));
    r
}

async fn session(State(app): State<Arc<App>>, headers: HeaderMap) -> Response {
    // Always 200: "not logged in" is an answer, not an error (the page asks on load).
    match app.identify(&headers) {
        Ok(w) => json_value(
            StatusCode::OK,
            &json!({"logged_in": true, "user": w.user, "role": w.role.name(), "may_command": w.role.may_command()}),
        ),
        Err(_) => json_value(StatusCode::OK, &json!({"logged_in": false})),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_validate() {
        let v = 0.005;
        assert_eq!(
            parse_command(br#"{"action":"hold"}"#, v).map(|c| c.action),
            Ok(OperatorAction::Hold)
        );
        assert_eq!(
            parse_command(br#"{"action":"set_velocity","value_mps":0.002}"#, v),
            Ok(Command {
                action: OperatorAction::SetVelocity,
                value_mps: 0.002
            })
        );
        for (body, field) in [
            (&br#"{"action":"fly"}"#[..], Some("action")),
            (br#"{}"#, Some("action")),
            (br#"{"action":"set_velocity"}"#, Some("value_mps")),
            (
                br#"{"action":"set_velocity","value_mps":0.006}"#,
                Some("value_mps"),
            ),
            (
                br#"{"action":"set_velocity","value_mps":-0.001}"#,
                Some("value_mps"),
            ),
            (
                br#"{"action":"set_velocity","value_mps":"NaN"}"#,
                Some("value_mps"),
            ),
            (
                br#"{"action":"set_velocity","value_mps":"1"}"#,
                Some("value_mps"),
            ),
            (br#"not json"#, None),
            (br#"[1]"#, None),
            (br#"{"action":"hold","x":1}"#, None),
        ] {
            let e = parse_command(body, v).expect_err(std::str::from_utf8(body).unwrap_or(""));
            assert_eq!(e.field, field, "{}", e.message);
        }
        let e = parse_command(br#"{"action":"set_velocity","value_mps":0.01}"#, v).unwrap_err();
        assert!(e.message.contains("[0, 0.005] m/s"), "{}", e.message);
    }

    #[test]
    fn the_event_limit_is_clamped_and_a_bad_one_names_the_field_and_range() {
        assert_eq!(parse_limit(None, 500), Ok(500));
        assert_eq!(parse_limit(Some("seconds=3"), 500), Ok(500));
        assert_eq!(parse_limit(Some("limit=0"), 500), Ok(0));
        assert_eq!(parse_limit(Some("x=1&limit=20"), 500), Ok(20));
        assert_eq!(parse_limit(Some("limit=100000"), 500), Ok(500));
        assert_eq!(
            parse_limit(Some("limit=99999999999999999999999"), 500).map_err(|_| ()),
            Err(()),
            "beyond u64 is not a number of events"
        );
        for bad in ["-1", "abc", "1.5", "", "1e3", " 3"] {
            let e = parse_limit(Some(&format!("limit={bad}")), 500).unwrap_err();
            assert_eq!(e["field"], "limit", "{bad:?}: {e}");
            assert_eq!(e["allowed_min"], 0);
            assert_eq!(e["allowed_max"], 500);
            let msg = e["error"].as_str().unwrap();
            assert!(
                msg.contains("`limit`")
                    && msg.contains("[0, 500]")
                    && msg.contains(&format!("{bad:?}")),
                "{msg}"
            );
        }
    }
}

/// Golden comparison of `POST /api/command`'s refusals and its hand-over to the
/// controller link: status, the headers a client reads, the body and the counters, for
/// each way a request can end. The expected text in `testdata/web_command.txt` was
/// computed from `command` as it stood before it was cut into named checks; it changes
/// only on an intended change of the API. The same for `POST /api/login` in
/// `testdata/web_login.txt`, computed from `login` before its cut.
#[cfg(test)]
pub(crate) mod command_golden_tests {
    use super::*;
    use crate::state::Settings;
    use crate::users::{Role, Users};

    fn settings() -> Settings {
        Settings {
            history_s: 10.0,
            history_rate_hz: 10.0,
            velocity_max_mps: 1.5e-3,
            ipc_prefix: "test".into(),
            latch_law_faults: false,
            fault_action: "hold".into(),
            stop_rate_n_per_s: 1e6,
        }
    }

    pub(crate) fn app(
        dir: &std::path::Path,
        accounts: bool,
    ) -> (Arc<App>, std::sync::mpsc::Receiver<CommandJob>) {
        let path = dir.join(if accounts { "users.toml" } else { "none.toml" });
        if accounts {
            let mut u = Users::default();
            u.add("olga", Role::Operator, "operator-password-1")
                .unwrap();
            u.add("vic", Role::Viewer, "viewer-password-1").unwrap();
            u.save(&path).unwrap();
        }
        let (jobs_tx, jobs_rx) = std::sync::mpsc::channel();
        let (_tx, shutdown_rx) = watch::channel(false);
        let app = App::new(
            Arc::new(Shared::new(settings())),
            jobs_tx,
            UserStore::new(path).unwrap(),
            Duration::from_secs(600),
            shutdown_rx,
        );
        // The command bucket does not refill during a test: its answers (which
        // command of a burst is refused) must not depend on how fast this machine runs.
        app.bucket
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .last = Instant::now() + Duration::from_secs(3600);
        (Arc::new(app), jobs_rx)
    }

    fn bearer(token: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_str(&format!("Bearer {token}")).unwrap(),
        );
        h
    }

    async fn describe(app: &Arc<App>, case: &str, headers: HeaderMap, body: &str) -> String {
        let r = command(State(Arc::clone(app)), headers, Body::from(body.to_owned())).await;
        let status = r.status();
        let mut hs: Vec<String> = r
            .headers()
            .iter()
            .map(|(k, v)| format!("{k}: {}", v.to_str().unwrap_or("?")))
            .collect();
        hs.sort();
        let bytes = axum::body::to_bytes(r.into_body(), usize::MAX)
            .await
            .unwrap();
        let body = String::from_utf8_lossy(&bytes);
        // Request ids and stamps follow the wall clock: not part of the comparison.
        let body = match serde_json::from_str::<serde_json::Value>(&body) {
            Ok(mut v) => {
                for key in ["request_id", "t_unix_ms", "time"] {
                    if let Some(x) = v.get_mut(key) {
                        *x = json!(format!("<{key}>"));
                    }
                }
                v.to_string()
            }
            Err(_) => body.into_owned(),
        };
        format!(
            "{case}: {status} {hs:?} {body} counts={:?}\n",
            app.shared.command_counts()
        )
    }

    async fn describe_login(app: &Arc<App>, case: &str, body: &str) -> String {
        let peer = ConnectInfo(SocketAddr::from(([192, 0, 2, 7], 40_000)));
        let r = login(State(Arc::clone(app)), peer, Body::from(body.to_owned())).await;
        let status = r.status();
        let mut hs: Vec<String> = r
            .headers()
            .iter()
            .map(|(k, v)| format!("{k}: {}", v.to_str().unwrap_or("?")))
            .collect();
        hs.sort();
        let bytes = axum::body::to_bytes(r.into_body(), usize::MAX)
            .await
            .unwrap();
        let mut text = format!("{case}: {status} {hs:?} ");
        match serde_json::from_slice::<serde_json::Value>(&bytes) {
            Ok(mut v) => {
                // A new session token every time: named, not compared.
                if let Some(t) = v.get("token").and_then(|t| t.as_str()).map(str::to_owned) {
                    text = text.replace(&t, "<token>");
                }
                for key in ["token", "t_unix_ms", "time"] {
                    if let Some(x) = v.get_mut(key) {
                        *x = json!(format!("<{key}>"));
                    }
                }
                text += &v.to_string();
            }
            Err(_) => text += &String::from_utf8_lossy(&bytes),
        }
        format!("{text} logins={:?}\n", app.shared.login_counts())
    }

    #[test]
    fn login_answers_match_the_golden_text() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let text = rt.block_on(async {
            let mut text = String::new();
            let (none, _jobs) = app(dir.path(), false);
            text +=
                &describe_login(&none, "no account", r#"{"username":"olga","password":"x"}"#).await;
            let (app, _jobs) = app(dir.path(), true);
            text += &describe_login(&app, "too large", &"x".repeat(BODY_LIMIT + 1)).await;
            text += &describe_login(&app, "not json", "{").await;
            text += &describe_login(
                &app,
                "unknown field",
                r#"{"username":"olga","password":"x","extra":1}"#,
            )
            .await;
            text += &describe_login(
                &app,
                "viewer",
                r#"{"username":"vic","password":"viewer-password-1"}"#,
            )
            .await;
            text += &describe_login(
                &app,
                "operator",
                r#"{"username":"olga","password":"operator-password-1"}"#,
            )
            .await;
            for i in 0..=MAX_FAILURES {
                text += &describe_login(
                    &app,
                    &format!("wrong {i}"),
                    r#"{"username":"olga","password":"wrong-password"}"#,
                )
                .await;
            }
            text
        });
        let text = text.replace(&dir.path().display().to_string(), "<dir>");
        if let Ok(path) = std::env::var("HMI_WRITE_LOGIN_GOLDEN") {
            std::fs::write(path, &text).unwrap();
        }
        assert_eq!(text, include_str!("testdata/web_login.txt"));
    }

    #[test]
    fn command_answers_match_the_golden_text() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let text = rt.block_on(async {
            let mut text = String::new();
            let (none, _jobs) = app(dir.path(), false);
            text += &describe(
                &none,
                "no account",
                HeaderMap::new(),
                r#"{"action":"hold"}"#,
            )
            .await;
            let (app, jobs) = app(dir.path(), true);
            let op = app.sessions.create("olga", Instant::now()).unwrap();
            let viewer = app.sessions.create("vic", Instant::now()).unwrap();
            let mut big = bearer(&op);
            big.insert(
                header::CONTENT_LENGTH,
                HeaderValue::from_static("999999999"),
            );
            text += &describe(&app, "declared too large", big, "{}").await;
            text += &describe(&app, "missing", HeaderMap::new(), r#"{"action":"hold"}"#).await;
            text += &describe(&app, "invalid", bearer("nonsense"), r#"{"action":"hold"}"#).await;
            let huge = "x".repeat(BODY_LIMIT + 1);
            text += &describe(&app, "body too large", bearer(&op), &huge).await;
            text += &describe(
                &app,
                "viewer",
                bearer(&viewer),
                r#"{"action":"set_velocity","value_mps":0.001}"#,
            )
            .await;
            text += &describe(&app, "viewer bad", bearer(&viewer), "{").await;
            text += &describe(&app, "bad json", bearer(&op), "{").await;
            text += &describe(&app, "bad action", bearer(&op), r#"{"action":"fly"}"#).await;
            text += &describe(
                &app,
                "out of range",
                bearer(&op),
                r#"{"action":"set_velocity","value_mps":9}"#,
            )
            .await;
            // No controller link answers: the hand-over's own refusal.
            drop(jobs);
            text += &describe(&app, "link gone", bearer(&op), r#"{"action":"hold"}"#).await;
            for i in 0..(RATE_PER_S as usize + 1) {
                text += &describe(
                    &app,
                    &format!("burst {i}"),
                    bearer(&op),
                    r#"{"action":"resume"}"#,
                )
                .await;
            }
            text
        });
        let text = text.replace(&dir.path().display().to_string(), "<dir>");
        if let Ok(path) = std::env::var("HMI_WRITE_COMMAND_GOLDEN") {
            std::fs::write(path, &text).unwrap();
        }
        assert_eq!(text, include_str!("testdata/web_command.txt"));
    }
}
