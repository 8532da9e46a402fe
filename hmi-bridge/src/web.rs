//! The HTTP side: routes, the embedded page, the SSE stream and the operator command
//! endpoint (authorisation, validation, rate limit, forwarding to the iceoryx2 thread).

use std::convert::Infallible;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::Router;
use axum::body::Body;
use axum::extract::{RawQuery, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde_json::json;
use shield_protocol::{OperatorAction, ResponseCode};
use tokio::sync::{oneshot, watch};

use crate::ipc::{COMMAND_TIMEOUT, CommandJob, CommandOutcome};
use crate::state::{CommandResult, Shared};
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

/// The operator token; never printed.
#[derive(Clone)]
pub struct Token(String);

impl Token {
    /// A token, None when empty (writes disabled).
    #[must_use]
    pub fn new(s: String) -> Option<Token> {
        if s.is_empty() { None } else { Some(Token(s)) }
    }
}

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(<redacted>)")
    }
}

/// Compares in time independent of where the inputs differ (length may leak, content not).
#[must_use]
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let n = a.len().max(b.len());
    let mut diff = a.len() ^ b.len();
    for i in 0..n {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= usize::from(x ^ y);
    }
    std::hint::black_box(diff) == 0
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    last: Instant,
}

/// State of the web side.
#[derive(Debug)]
pub struct App {
    /// The shared snapshot.
    pub shared: Arc<Shared>,
    jobs: Sender<CommandJob>,
    token: Option<Token>,
    token_source: String,
    bucket: Mutex<Bucket>,
    next_request_id: AtomicU64,
    shutdown: watch::Receiver<bool>,
}

impl App {
    /// Web state; `token_source` says where the token came from (for messages only).
    #[must_use]
    pub fn new(
        shared: Arc<Shared>,
        jobs: Sender<CommandJob>,
        token: Option<Token>,
        token_source: String,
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
            token,
            token_source,
            bucket: Mutex::new(Bucket {
                tokens: RATE_PER_S,
                last: Instant::now(),
            }),
            next_request_id: AtomicU64::new(start),
            shutdown,
        }
    }

    fn take_rate_token(&self) -> bool {
        let mut b = self
            .bucket
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let now = Instant::now();
        let dt = now.duration_since(b.last).as_secs_f64();
        b.last = now;
        b.tokens = (b.tokens + dt * RATE_PER_S).min(RATE_PER_S);
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            true
        } else {
            false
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
        .route("/metrics", get(metrics))
        .route("/api/command", post(command))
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
    json_response(StatusCode::OK, views::status_json(&s, &app.shared.settings))
}

async fn metrics(State(app): State<Arc<App>>) -> Response {
    let s = app.shared.snapshot();
    let body = views::metrics_text(&s, &app.shared.command_counts());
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
            let ev = Event::default().data(views::status_json(&snap, &app.shared.settings));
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
    Ok(Command {
        action,
        value_mps: value,
    })
}

fn refuse(app: &App, r: CommandResult, status: StatusCode, v: &serde_json::Value) -> Response {
    app.shared.count_command(r);
    json_value(status, v)
}

fn action_name(a: OperatorAction) -> &'static str {
    match a {
        OperatorAction::Hold => "hold",
        OperatorAction::Resume => "resume",
        OperatorAction::SetVelocity => "set_velocity",
        OperatorAction::Acknowledge => "acknowledge",
    }
}

async fn command(State(app): State<Arc<App>>, headers: HeaderMap, body: Body) -> Response {
    let too_large = || json!({"error": format!("request body larger than {BODY_LIMIT} bytes")});
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    if declared.is_some_and(|n| n > BODY_LIMIT as u64) {
        return refuse(
            &app,
            CommandResult::TooLarge,
            StatusCode::PAYLOAD_TOO_LARGE,
            &too_large(),
        );
    }
    let Some(token) = &app.token else {
        return refuse(
            &app,
            CommandResult::Forbidden,
            StatusCode::FORBIDDEN,
            &json!({"error": format!("operator commands are disabled: no token configured ({})", app.token_source)}),
        );
    };
    let presented = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim);
    let authorised = presented.is_some_and(|p| constant_time_eq(p.as_bytes(), token.0.as_bytes()));
    if !authorised {
        let msg = if presented.is_some() {
            "wrong operator token"
        } else {
            "missing operator token: send `Authorization: Bearer <token>`"
        };
        let mut r = refuse(
            &app,
            CommandResult::Unauthorized,
            StatusCode::UNAUTHORIZED,
            &json!({"error": msg}),
        );
        r.headers_mut()
            .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        return r;
    }
    if !app.take_rate_token() {
        let mut r = refuse(
            &app,
            CommandResult::RateLimited,
            StatusCode::TOO_MANY_REQUESTS,
            &json!({"error": format!("rate limit: at most {RATE_PER_S} commands per second")}),
        );
        r.headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        return r;
    }
    let Ok(bytes) = axum::body::to_bytes(body, BODY_LIMIT).await else {
        return refuse(
            &app,
            CommandResult::TooLarge,
            StatusCode::PAYLOAD_TOO_LARGE,
            &too_large(),
        );
    };
    let v_max = app.shared.settings.velocity_max_mps;
    let cmd = match parse_command(&bytes, v_max) {
        Ok(c) => c,
        Err(b) => {
            let mut v = json!({"error": b.message, "field": b.field});
            if b.field == Some("value_mps") {
                v["allowed_min_mps"] = json!(0.0);
                v["allowed_max_mps"] = json!(v_max);
            }
            return refuse(&app, CommandResult::BadRequest, StatusCode::BAD_REQUEST, &v);
        }
    };
    forward(&app, cmd).await
}

async fn forward(app: &App, cmd: Command) -> Response {
    let request_id = app.next_request_id.fetch_add(1, Ordering::Relaxed);
    let (tx, rx) = oneshot::channel();
    let job = CommandJob {
        request_id,
        action: cmd.action,
        value_mps: cmd.value_mps,
        reply: tx,
    };
    let action = action_name(cmd.action);
    let sent = app.jobs.send(job).is_ok();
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
            let mut v = json!({
                "request_id": request_id,
                "action": action,
                "accepted": accepted,
                "code": resp.code,
                "code_name": code_name,
                "applied_value_mps": resp.applied_value_mps,
            });
            if accepted {
                tracing::info!(
                    request_id,
                    action,
                    value_mps = cmd.value_mps,
                    "operator command accepted"
                );
                app.shared.count_command(CommandResult::Accepted);
                json_value(StatusCode::OK, &v)
            } else {
                tracing::warn!(request_id, action, value_mps = cmd.value_mps, code = %code_name, "operator command refused by the controller");
                v["error"] = json!(format!("controller refused: {code_name}"));
                app.shared.count_command(CommandResult::Refused);
                json_value(StatusCode::CONFLICT, &v)
            }
        }
        CommandOutcome::NoServer | CommandOutcome::Timeout => {
            let why = if outcome == CommandOutcome::NoServer {
                "no controller is serving operator requests"
            } else {
                "the controller did not answer within 1 s"
            };
            tracing::warn!(request_id, action, "operator command not answered: {why}");
            refuse(
                app,
                CommandResult::Timeout,
                StatusCode::GATEWAY_TIMEOUT,
                &json!({"request_id": request_id, "action": action, "error": why}),
            )
        }
        CommandOutcome::Unavailable => refuse(
            app,
            CommandResult::Error,
            StatusCode::GATEWAY_TIMEOUT,
            &json!({"request_id": request_id, "action": action, "error": "iceoryx2 operator channel unavailable"}),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ct_eq() {
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"abcd"));
        assert!(!constant_time_eq(b"", b"a"));
        assert!(constant_time_eq(b"", b""));
    }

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
    fn token_debug_is_redacted() {
        let t = Token::new("secret".into());
        assert!(!format!("{t:?}").contains("secret"));
        assert!(Token::new(String::new()).is_none());
    }
}
