//! `hmi-bridge fleet`: a Sparkplug B host view of the fleet. Subscribes to
//! `spBv1.0/<group>/#` on the broker, feeds every message to a [`Fleet`], and serves it
//! over HTTP: `GET /api/fleet` (JSON), `GET /` (a page refreshing it every second) and
//! `GET /healthz`. A broker that is away or refuses us is retried with the publisher's
//! back-off (0.25 s doubling to 4 s); the page says so meanwhile.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use rumqttc::{
    AsyncClient, Event, MqttOptions, Packet, QoS, SubscribeReasonCode, TlsConfiguration, Transport,
};
use serde_json::json;
use shield_config::MqttBroker;

use super::fleet::{Fleet, Outcome};
use super::publisher::{BACKOFF_MAX, BACKOFF_MIN, classify};
use super::{ConnState, unix_ms};
use crate::{EXIT_CONFIG, EXIT_RUNTIME};

const FLEET_HTML: &str = include_str!("../../assets/fleet.html");
const FAVICON_SVG: &str = include_str!("../../assets/favicon.svg");

/// MQTT keep-alive of the view's own connection.
const KEEP_ALIVE: Duration = Duration::from_secs(10);

/// The command line of `hmi-bridge fleet`.
#[derive(Debug, Clone, clap::Args)]
pub struct FleetArgs {
    /// The broker: host:port, mqtt://host[:port] or mqtts://host[:port].
    #[arg(long, value_name = "HOST:PORT|URL")]
    pub broker: String,
    /// Sparkplug group to show.
    #[arg(long, default_value = "shield", value_name = "GROUP")]
    pub group: String,
    /// HTTP listen address of the view.
    #[arg(long, default_value = "127.0.0.1:8090", value_name = "ADDR")]
    pub listen: SocketAddr,
    /// Broker user (anonymous when omitted).
    #[arg(long, value_name = "USER")]
    pub username: Option<String>,
    /// File holding the broker password (first line).
    #[arg(long, value_name = "FILE", requires = "username")]
    pub password_file: Option<PathBuf>,
    /// PEM CA certificates: TLS to the broker (implied by mqtts://, which requires it).
    #[arg(long, value_name = "FILE")]
    pub ca_file: Option<PathBuf>,
    /// MQTT client id ("shield-fleet-<pid>" when omitted).
    #[arg(long, value_name = "ID")]
    pub client_id: Option<String>,
}

/// The broker connection as the page shows it.
#[derive(Debug, Clone)]
struct BrokerStatus {
    state: ConnState,
    detail: String,
    since_ms: u64,
    connections: u64,
}

/// What the HTTP side reads.
#[derive(Debug)]
struct View {
    fleet: Mutex<Fleet>,
    broker: Mutex<BrokerStatus>,
    address: String,
}

impl View {
    fn set_broker(&self, state: ConnState, detail: String) {
        let mut b = self.broker.lock().unwrap_or_else(PoisonError::into_inner);
        if b.state != state {
            b.since_ms = unix_ms();
            match state {
                ConnState::Connected => tracing::info!("fleet: {}: {detail}", self.address),
                ConnState::Connecting => {}
                _ => tracing::warn!(
                    "fleet: {}: {detail}; retrying (at most every {BACKOFF_MAX:?})",
                    self.address
                ),
            }
        }
        if state == ConnState::Connected {
            b.connections += 1;
        }
        b.state = state;
        b.detail = detail;
    }

    fn json(&self) -> serde_json::Value {
        let now = unix_ms();
        let b = self
            .broker
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        let f = self.fleet.lock().unwrap_or_else(PoisonError::into_inner);
        json!({
            "group": f.group(),
            "now_ms": now,
            "broker": {
                "address": self.address,
                "connected": b.state == ConnState::Connected,
                "state": b.state.label(),
                "detail": b.detail,
                "since_ms": b.since_ms,
                "connections": b.connections,
            },
            "malformed": f.malformed,
            "ignored": f.ignored,
            "machines": f.machines_json(now),
        })
    }
}

/// Everything the subscriber needs, files read.
#[derive(Debug, Clone)]
struct Connect {
    broker: MqttBroker,
    client_id: String,
    credentials: Option<(String, String)>,
    tls: bool,
    ca_file: Option<PathBuf>,
}

fn options(c: &Connect, tls: Option<&Arc<rustls::ClientConfig>>) -> MqttOptions {
    let mut o = MqttOptions::new(c.client_id.clone(), c.broker.host.clone(), c.broker.port);
    o.set_keep_alive(KEEP_ALIVE);
    // A persistent session: a broker that keeps sessions (mosquitto `persistence true`)
    // holds the view's subscription across its own restart and queues what the edge
    // nodes publish before the view is back, their new NBIRTH above all. With a clean
    // session that birth is lost whenever a node reconnects first (edge nodes answer no
    // rebirth request).
    o.set_clean_session(false);
    o.set_max_packet_size(1024 * 1024, 1024 * 1024);
    if let Some((u, p)) = &c.credentials {
        o.set_credentials(u.clone(), p.clone());
    }
    if let Some(tls) = tls {
        o.set_transport(Transport::Tls(TlsConfiguration::Rustls(tls.clone())));
    }
    o
}

/// Connects, subscribes, feeds the fleet; on any failure a fresh client after the back-off.
async fn subscribe(view: Arc<View>, c: Connect, tls: Option<Arc<rustls::ClientConfig>>) {
    let filter = view
        .fleet
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .topic_filter();
    let mut backoff = BACKOFF_MIN;
    loop {
        // The state stays the last failure's while retrying: one log line per change.
        let (client, mut el) = AsyncClient::new(options(&c, tls.as_ref()), 64);
        loop {
            match el.poll().await {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    if let Err(e) = client.try_subscribe(filter.clone(), QoS::AtLeastOnce) {
                        tracing::error!("fleet: subscribe {filter}: {e}");
                    }
                }
                Ok(Event::Incoming(Packet::SubAck(ack))) => {
                    if ack
                        .return_codes
                        .iter()
                        .any(|r| matches!(r, SubscribeReasonCode::Failure))
                    {
                        view.set_broker(
                            ConnState::Refused,
                            format!("broker refused the subscription to {filter}"),
                        );
                        break;
                    }
                    backoff = BACKOFF_MIN;
                    view.set_broker(ConnState::Connected, format!("subscribed to {filter}"));
                }
                Ok(Event::Incoming(Packet::Publish(p))) => {
                    let outcome = view
                        .fleet
                        .lock()
                        .unwrap_or_else(PoisonError::into_inner)
                        .on_message(&p.topic, &p.payload, unix_ms());
                    match outcome {
                        Outcome::Malformed => {
                            tracing::warn!("fleet: {}: payload does not decode", p.topic);
                        }
                        Outcome::StaleDeath => tracing::info!(
                            "fleet: {}: NDEATH of an earlier session ignored",
                            p.topic
                        ),
                        Outcome::Birth | Outcome::Death => {
                            tracing::info!("fleet: {}", p.topic);
                        }
                        Outcome::Data | Outcome::Ignored => {}
                    }
                }
                Ok(_) => {}
                Err(e) => {
                    let (st, detail) = classify(&e);
                    view.set_broker(st, detail);
                    break;
                }
            }
        }
        drop(client);
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(BACKOFF_MAX);
    }
}

async fn index() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        FLEET_HTML,
    )
        .into_response()
}

async fn favicon() -> Response {
    ([(header::CONTENT_TYPE, "image/svg+xml")], FAVICON_SVG).into_response()
}

fn json_response(status: StatusCode, v: &serde_json::Value) -> Response {
    (
        status,
        [
            (header::CONTENT_TYPE, "application/json"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        v.to_string(),
    )
        .into_response()
}

async fn api_fleet(State(view): State<Arc<View>>) -> Response {
    json_response(StatusCode::OK, &view.json())
}

async fn healthz(State(view): State<Arc<View>>) -> Response {
    let b = view.broker.lock().unwrap_or_else(PoisonError::into_inner);
    json_response(
        StatusCode::OK,
        &json!({"status": "ok", "broker_connected": b.state == ConnState::Connected}),
    )
}

async fn not_found() -> Response {
    json_response(StatusCode::NOT_FOUND, &json!({"error": "not found"}))
}

fn router(view: Arc<View>) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/index.html", get(index))
        .route("/favicon.svg", get(favicon))
        .route("/favicon.ico", get(favicon))
        .route("/api/fleet", get(api_fleet))
        .route("/healthz", get(healthz))
        .fallback(not_found)
        .with_state(view)
}

/// Why the fleet view's arguments are not usable (exit 2): the option and what is allowed.
#[derive(Debug, thiserror::Error)]
pub(crate) enum FleetArgsError {
    /// `--broker` does not parse.
    #[error("--broker {0:?}: must be host:port, mqtt://host[:port] or mqtts://host[:port]")]
    Broker(String),
    /// A TLS broker without the CA file.
    #[error("--broker {0:?}: TLS needs --ca-file (PEM CA certificates)")]
    TlsWithoutCa(String),
    /// `--group` is not a Sparkplug group id.
    #[error("--group {0:?}: must be 1 to 64 characters of [A-Za-z0-9._-]")]
    Group(String),
    /// The password file cannot be read.
    #[error("--password-file {}: {source}", path.display())]
    PasswordFile {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
}

fn read_password(path: &Path) -> Result<String, FleetArgsError> {
    let text = std::fs::read_to_string(path).map_err(|source| FleetArgsError::PasswordFile {
        path: path.to_owned(),
        source,
    })?;
    Ok(text.lines().next().unwrap_or("").to_owned())
}

fn prepare(a: &FleetArgs) -> Result<Connect, FleetArgsError> {
    let Some(mut broker) = shield_config::parse_mqtt_broker(&a.broker) else {
        return Err(FleetArgsError::Broker(a.broker.clone()));
    };
    broker.tls |= a.ca_file.is_some();
    if broker.tls && a.ca_file.is_none() {
        return Err(FleetArgsError::TlsWithoutCa(a.broker.clone()));
    }
    let group_ok = !a.group.is_empty()
        && a.group.len() <= 64
        && a.group
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if !group_ok {
        return Err(FleetArgsError::Group(a.group.clone()));
    }
    let credentials = match (&a.username, &a.password_file) {
        (Some(u), Some(f)) => Some((u.clone(), read_password(f)?)),
        (Some(u), None) => Some((u.clone(), String::new())),
        _ => None,
    };
    Ok(Connect {
        tls: broker.tls,
        broker,
        client_id: a
            .client_id
            .clone()
            .unwrap_or_else(|| format!("shield-fleet-{}", std::process::id())),
        credentials,
        ca_file: a.ca_file.clone(),
    })
}

async fn shutdown_signal() {
    use tokio::signal::unix::{SignalKind, signal};
    match (
        signal(SignalKind::terminate()),
        signal(SignalKind::interrupt()),
    ) {
        (Ok(mut term), Ok(mut int)) => {
            tokio::select! {
                _ = term.recv() => {}
                _ = int.recv() => {}
            }
        }
        _ => std::future::pending().await,
    }
}

/// Runs the fleet view until SIGINT or SIGTERM: exit 2 on a usage or file error, 1 when
/// the listen address cannot be bound.
#[must_use]
pub fn run(a: &FleetArgs) -> ExitCode {
    let c = match prepare(a) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("hmi-bridge fleet: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    let tls = match (&c.ca_file, c.tls) {
        (Some(ca), true) => match super::publisher::client_tls(ca, "--ca-file", None) {
            Ok(t) => Some(t),
            Err(e) => {
                eprintln!("hmi-bridge fleet: {e}");
                return ExitCode::from(EXIT_CONFIG);
            }
        },
        _ => None,
    };
    shield_rt::init_logging();
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("fleet")
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("hmi-bridge fleet: cannot start the async runtime: {e}");
            return ExitCode::from(EXIT_RUNTIME);
        }
    };
    let address = format!("{}:{}", c.broker.host, c.broker.port);
    let view = Arc::new(View {
        fleet: Mutex::new(Fleet::new(&a.group)),
        broker: Mutex::new(BrokerStatus {
            state: ConnState::Connecting,
            detail: "connecting".into(),
            since_ms: unix_ms(),
            connections: 0,
        }),
        address,
    });
    let listen = a.listen;
    let served = rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .map_err(|e| format!("cannot listen on {listen}: {e}"))?;
        let local = listener
            .local_addr()
            .map_err(|e| format!("cannot read the listening address: {e}"))?;
        tracing::info!(
            "fleet view of Sparkplug group {} on broker {} at http://{local}",
            a.group,
            view.address
        );
        let sub = tokio::spawn(subscribe(Arc::clone(&view), c, tls));
        let r = axum::serve(listener, router(view))
            .with_graceful_shutdown(shutdown_signal())
            .await
            .map_err(|e| format!("HTTP server failed: {e}"));
        sub.abort();
        r
    });
    rt.shutdown_timeout(Duration::from_millis(200));
    match served {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e}");
            eprintln!("hmi-bridge fleet: {e}");
            ExitCode::from(EXIT_RUNTIME)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(broker: &str) -> FleetArgs {
        FleetArgs {
            broker: broker.into(),
            group: "shield".into(),
            listen: "127.0.0.1:0".parse().unwrap(),
            username: None,
            password_file: None,
            ca_file: None,
            client_id: Some("x".into()),
        }
    }

    #[test]
    fn arguments_are_checked() {
        let c = prepare(&args("127.0.0.1:1883")).unwrap();
        assert_eq!(
            (c.broker.host.as_str(), c.broker.port, c.tls),
            ("127.0.0.1", 1883, false)
        );
        assert_eq!(
            prepare(&args("h:x")).unwrap_err().to_string(),
            "--broker \"h:x\": must be host:port, mqtt://host[:port] or mqtts://host[:port]"
        );
        assert_eq!(
            prepare(&args("mqtts://h")).unwrap_err().to_string(),
            "--broker \"mqtts://h\": TLS needs --ca-file (PEM CA certificates)"
        );
        let mut a = args("h:1");
        a.group = "a/b".into();
        assert_eq!(
            prepare(&a).unwrap_err().to_string(),
            "--group \"a/b\": must be 1 to 64 characters of [A-Za-z0-9._-]"
        );
        let dir = tempfile::tempdir().unwrap();
        let pw = dir.path().join("pw");
        std::fs::write(&pw, "secret\nignored\n").unwrap();
        let mut a = args("h:1");
        a.username = Some("tbm".into());
        a.password_file = Some(pw);
        assert_eq!(
            prepare(&a).unwrap().credentials,
            Some(("tbm".into(), "secret".into()))
        );
    }

    #[test]
    fn the_page_is_self_contained() {
        for external in ["http://", "https://", "//cdn", "@import"] {
            assert!(!FLEET_HTML.contains(external), "{external}");
        }
        assert!(FLEET_HTML.contains("/api/fleet"));
        assert!(FLEET_HTML.contains("broker disconnected"));
    }
}
