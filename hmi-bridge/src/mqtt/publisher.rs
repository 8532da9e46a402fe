//! The Sparkplug B edge node: its own thread with a single-threaded tokio runtime, reading
//! the shared telemetry snapshot every millisecond, queueing summaries and events into the
//! [`Spool`], and sending the spool to the broker with QoS 1.
//!
//! Delivery: a clean MQTT session per connection, so the client library never retransmits
//! anything by itself (it drops its in-flight publishes when a connection ends); the spool
//! is the only source of retransmission. A message leaves the spool when its PUBACK
//! arrives. After a reconnect: NBIRTH (new `bdSeq`, Sparkplug `seq` 0), then every message
//! still in the spool, oldest first, marked `is_historical` when it was generated before
//! this connection, then live data. Each connection attempt gets a fresh client (so no
//! request of a dead connection can slip into the next one) and a last will: the NDEATH
//! with that connection's `bdSeq`.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use prost::Message as _;
use rumqttc::{
    AsyncClient, ConnectReturnCode, ConnectionError, Event, EventLoop, LastWill, MqttOptions,
    Outgoing, Packet, QoS, StateError, TlsConfiguration, Transport,
};
use shield_config::{MqttBroker, MqttConfig};

use super::events::Detector;
use super::payload::{self, Sample};
use super::spool::Spool;
use super::{ConnState, Stats, unix_ms};
use crate::state::Shared;

/// Publishes in flight (sent, PUBACK outstanding) at most.
const WINDOW: usize = 32;
/// First reconnect delay; doubled per failure up to [`BACKOFF_MAX`].
pub(crate) const BACKOFF_MIN: Duration = Duration::from_millis(250);
/// Longest reconnect delay.
pub(crate) const BACKOFF_MAX: Duration = Duration::from_secs(4);
/// Telemetry poll period (the controller publishes at up to 1 kHz).
const POLL: Duration = Duration::from_millis(1);

/// `[mqtt]` resolved for running: files read, TLS configured.
#[derive(Clone)]
pub struct Settings {
    /// Broker.
    pub broker: MqttBroker,
    /// Sparkplug group id.
    pub group_id: String,
    /// Sparkplug edge node id.
    pub edge_node_id: String,
    /// MQTT client id.
    pub client_id: String,
    /// User and password.
    pub credentials: Option<(String, String)>,
    /// TLS client configuration.
    pub tls: Option<Arc<rustls::ClientConfig>>,
    /// Summary period.
    pub summary_period: Duration,
    /// Event messages.
    pub events: bool,
    /// Spool directory (resolved).
    pub spool_dir: PathBuf,
    /// Spool bound.
    pub spool_max: usize,
    /// Spool sync period.
    pub fsync_interval: Duration,
    /// Keep-alive.
    pub keep_alive: Duration,
}

impl std::fmt::Debug for Settings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the password.
        f.debug_struct("Settings")
            .field("broker", &self.broker)
            .field("group_id", &self.group_id)
            .field("edge_node_id", &self.edge_node_id)
            .field("client_id", &self.client_id)
            .field("user", &self.credentials.as_ref().map(|c| &c.0))
            .field("tls", &self.tls.is_some())
            .field("spool_dir", &self.spool_dir)
            .finish_non_exhaustive()
    }
}

fn resolve(base: &Path, p: &str) -> PathBuf {
    base.join(p)
}

/// Why a TLS client configuration cannot be built. `key` is what the error calls the file
/// (a configuration key or a command-line option).
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file cannot be opened or read, or is not PEM.
    #[error("{key}: {}: {source}", path.display())]
    Read {
        /// Configuration key or option naming the file.
        key: &'static str,
        /// The file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// The CA file holds no certificate.
    #[error("{key}: {}: no certificate", path.display())]
    NoCertificate {
        /// Configuration key or option naming the file.
        key: &'static str,
        /// The file.
        path: PathBuf,
    },
    /// A CA certificate is not one rustls accepts.
    #[error("{key}: {}: {source}", path.display())]
    BadCertificate {
        /// Configuration key or option naming the file.
        key: &'static str,
        /// The file.
        path: PathBuf,
        /// What rustls says.
        source: rustls::Error,
    },
    /// The client key file holds no private key.
    #[error("mqtt.client_key_file: {}: no private key", .0.display())]
    NoPrivateKey(PathBuf),
    /// The crypto provider offers no safe protocol version.
    #[error("TLS: {0}")]
    Protocol(#[source] rustls::Error),
    /// The client certificate chain and key do not make a client identity.
    #[error("mqtt.client_cert_file: {0}")]
    ClientAuth(#[source] rustls::Error),
}

/// Why the MQTT settings cannot be made from `[mqtt]`: the key and the file (exit 2).
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    /// MQTT is on without a broker.
    #[error("mqtt.broker: no broker configured")]
    NoBroker,
    /// The password file cannot be read.
    #[error("mqtt.password_file: {}: {source}", path.display())]
    PasswordFile {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// The TLS files.
    #[error(transparent)]
    Tls(#[from] TlsError),
}

/// Why the publisher does not start (exit 1).
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    /// The spool directory cannot be opened.
    #[error(transparent)]
    Spool(#[from] super::spool::SpoolError),
    /// No thread.
    #[error("cannot start the MQTT thread: {0}")]
    Thread(#[source] std::io::Error),
}

fn read_pem<T>(
    path: &Path,
    key: &'static str,
    f: impl FnOnce(&mut dyn std::io::BufRead) -> std::io::Result<T>,
) -> Result<T, TlsError> {
    let read = |source| TlsError::Read {
        key,
        path: path.to_owned(),
        source,
    };
    let file = std::fs::File::open(path).map_err(read)?;
    f(&mut std::io::BufReader::new(file)).map_err(read)
}

fn tls_config(cfg: &MqttConfig, base: &Path) -> Result<Arc<rustls::ClientConfig>, TlsError> {
    let client = (!cfg.client_cert_file.is_empty()).then(|| {
        (
            resolve(base, &cfg.client_cert_file),
            resolve(base, &cfg.client_key_file),
        )
    });
    client_tls(
        &resolve(base, &cfg.ca_file),
        "mqtt.ca_file",
        client.as_ref().map(|(c, k)| (c.as_path(), k.as_path())),
    )
}

/// A TLS client configuration trusting the PEM CA certificates in `ca` (`ca_key`: what
/// errors call the file), with a client certificate chain and key when given.
pub(crate) fn client_tls(
    ca: &Path,
    ca_key: &'static str,
    client: Option<(&Path, &Path)>,
) -> Result<Arc<rustls::ClientConfig>, TlsError> {
    let mut roots = rustls::RootCertStore::empty();
    let certs = read_pem(ca, ca_key, |r| {
        rustls_pemfile::certs(r).collect::<Result<Vec<_>, _>>()
    })?;
    if certs.is_empty() {
        return Err(TlsError::NoCertificate {
            key: ca_key,
            path: ca.to_owned(),
        });
    }
    for c in certs {
        roots.add(c).map_err(|source| TlsError::BadCertificate {
            key: ca_key,
            path: ca.to_owned(),
            source,
        })?;
    }
    // ring rather than aws-lc-rs: no C/cmake build of aws-lc on the build hosts. rustls
    // marks it deprecated for lacking post-quantum key exchange, which a site broker does
    // not offer today either.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let builder = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .map_err(TlsError::Protocol)?
        .with_root_certificates(roots);
    let config = match client {
        None => builder.with_no_client_auth(),
        Some((cert_path, key_path)) => {
            let chain = read_pem(cert_path, "mqtt.client_cert_file", |r| {
                rustls_pemfile::certs(r).collect::<Result<Vec<_>, _>>()
            })?;
            let key = read_pem(key_path, "mqtt.client_key_file", |r| {
                rustls_pemfile::private_key(r)
            })?
            .ok_or_else(|| TlsError::NoPrivateKey(key_path.to_owned()))?;
            builder
                .with_client_auth_cert(chain, key)
                .map_err(TlsError::ClientAuth)?
        }
    };
    Ok(Arc::new(config))
}

impl Settings {
    /// Reads the password file and the TLS files of `cfg` (paths relative to `base`, the
    /// configuration file's directory); the error names the key and the file.
    pub fn from_config(cfg: &MqttConfig, base: &Path) -> Result<Settings, SettingsError> {
        let Some(broker) = cfg.broker.clone() else {
            return Err(SettingsError::NoBroker);
        };
        let credentials = if cfg.username.is_empty() {
            None
        } else if cfg.password_file.is_empty() {
            Some((cfg.username.clone(), String::new()))
        } else {
            let p = resolve(base, &cfg.password_file);
            let text = std::fs::read_to_string(&p)
                .map_err(|source| SettingsError::PasswordFile { path: p, source })?;
            let pw = text.lines().next().unwrap_or("").to_owned();
            Some((cfg.username.clone(), pw))
        };
        let tls = if broker.tls {
            Some(tls_config(cfg, base)?)
        } else {
            None
        };
        Ok(Settings {
            broker,
            group_id: cfg.group_id.clone(),
            edge_node_id: cfg.edge_node_id.clone(),
            client_id: cfg.client_id.clone(),
            credentials,
            tls,
            summary_period: Duration::from_secs_f64(1.0 / cfg.summary_rate_hz),
            events: cfg.events,
            spool_dir: resolve(base, &cfg.spool_dir),
            spool_max: cfg.spool_max_messages,
            fsync_interval: Duration::from_millis(cfg.fsync_interval_ms),
            keep_alive: Duration::from_secs(cfg.keep_alive_s),
        })
    }

    fn topic(&self, kind: &str) -> String {
        payload::topic(&self.group_id, kind, &self.edge_node_id)
    }
}

/// Opens the spool and starts the publisher thread; returns its handle. Errors (the spool
/// cannot be opened, no thread) are the caller's to report.
pub fn spawn(
    settings: Settings,
    shared: Arc<Shared>,
    stats: Arc<Stats>,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<()>, SpawnError> {
    let (spool, rec) = Spool::open(&settings.spool_dir, settings.spool_max)?;
    tracing::info!(
        "mqtt: spool {} holds {} unsent message(s) (next message_seq {}){}{}",
        settings.spool_dir.display(),
        rec.pending,
        spool.next_seq(),
        if rec.torn > 0 {
            format!("; {} torn record(s) cut off", rec.torn)
        } else {
            String::new()
        },
        if rec.dropped > 0 {
            format!("; {} dropped past the bound", rec.dropped)
        } else {
            String::new()
        }
    );
    stats
        .dropped
        .store(spool.dropped_total(), Ordering::Relaxed);
    stats.queued.store(spool.len() as u64, Ordering::Relaxed);
    std::thread::Builder::new()
        .name("mqtt".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    tracing::error!("mqtt: cannot start the runtime: {e}; MQTT is off");
                    return;
                }
            };
            rt.block_on(Publisher::new(settings, shared, stats, spool).run(&stop));
        })
        .map_err(SpawnError::Thread)
}

type EventRx = tokio::sync::mpsc::UnboundedReceiver<Result<Event, ConnectionError>>;

enum Conn {
    Idle {
        retry_at: Instant,
    },
    Connecting {
        client: AsyncClient,
        rx: EventRx,
        poller: tokio::task::JoinHandle<()>,
        bdseq: u64,
    },
    Connected {
        client: AsyncClient,
        rx: EventRx,
        poller: tokio::task::JoinHandle<()>,
        session_start_ms: u64,
        /// Publishes handed to the client, waiting for their packet id (None: the birth).
        sent: VecDeque<Option<u64>>,
        /// Packet id -> message_seq (None: the birth).
        inflight: HashMap<u16, Option<u64>>,
        /// The next message_seq to send.
        next_send: u64,
        /// Sparkplug seq of the next message.
        sp_seq: u8,
    },
}

async fn next_event(conn: &mut Conn) -> Option<Result<Event, ConnectionError>> {
    match conn {
        Conn::Connecting { rx, .. } | Conn::Connected { rx, .. } => rx.recv().await,
        Conn::Idle { .. } => std::future::pending().await,
    }
}

struct Publisher {
    s: Settings,
    shared: Arc<Shared>,
    stats: Arc<Stats>,
    spool: Spool,
    detector: Detector,
    backoff: Duration,
    logged_state: Option<ConnState>,
    last_sync: Instant,
    next_summary: Instant,
    dropped_logged: u64,
    dropping: bool,
}

/// The state a failed connection puts us in, and what to say about it.
pub(crate) fn classify(e: &ConnectionError) -> (ConnState, String) {
    match e {
        ConnectionError::ConnectionRefused(code) => {
            let why = match code {
                ConnectReturnCode::BadUserNamePassword => "bad user name or password",
                ConnectReturnCode::NotAuthorized => "not authorised",
                ConnectReturnCode::BadClientId => "client id rejected",
                ConnectReturnCode::ServiceUnavailable => "service unavailable",
                ConnectReturnCode::RefusedProtocolVersion => "protocol version refused",
                ConnectReturnCode::Success => "refused",
            };
            (
                ConnState::Refused,
                format!("broker refused the connection: {why}"),
            )
        }
        ConnectionError::Tls(t) => (ConnState::Tls, format!("TLS: {t}")),
        ConnectionError::Io(io) if io.kind() == std::io::ErrorKind::InvalidData => {
            (ConnState::Tls, format!("TLS: {io}"))
        }
        other => match tls_after_handshake(other) {
            Some(io) => (ConnState::Tls, format!("TLS: {io}")),
            None => (ConnState::Unreachable, other.to_string()),
        },
    }
}

/// A TLS failure reported by a read or write of MQTT rather than by the handshake: a
/// TLS 1.3 server refuses a client certificate (or its absence) only after the client
/// has finished its handshake, so the alert ("certificate required", "unknown CA")
/// arrives as an I/O error of the CONNECT/CONNACK exchange, carrying the rustls error.
fn tls_after_handshake(e: &ConnectionError) -> Option<&std::io::Error> {
    let io = match e {
        ConnectionError::MqttState(StateError::Io(io))
        | ConnectionError::MqttState(StateError::Deserialization(rumqttc::mqttbytes::Error::Io(
            io,
        ))) => io,
        _ => return None,
    };
    io.get_ref()
        .is_some_and(|inner| inner.is::<rustls::Error>())
        .then_some(io)
}

impl Publisher {
    fn new(s: Settings, shared: Arc<Shared>, stats: Arc<Stats>, spool: Spool) -> Self {
        let now = Instant::now();
        Self {
            next_summary: now + s.summary_period,
            s,
            shared,
            stats,
            dropped_logged: spool.dropped_total(),
            spool,
            detector: Detector::new(),
            backoff: BACKOFF_MIN,
            logged_state: None,
            last_sync: now,
            dropping: false,
        }
    }

    fn set_state(&mut self, st: ConnState, detail: &str) {
        self.stats.set_state(st);
        if self.logged_state == Some(st) {
            return;
        }
        self.logged_state = Some(st);
        let b = &self.s.broker;
        match st {
            ConnState::Connected => tracing::info!(
                "mqtt: connected to {}:{} as {} ({detail})",
                b.host,
                b.port,
                self.s.client_id
            ),
            ConnState::Connecting => {}
            _ => tracing::warn!(
                "mqtt: {}:{}: {detail}; retrying (at most every {BACKOFF_MAX:?}), messages are kept in the spool",
                b.host,
                b.port
            ),
        }
    }

    async fn run(mut self, stop: &AtomicBool) {
        let mut conn = Conn::Idle {
            retry_at: Instant::now(),
        };
        let mut tick = tokio::time::interval(POLL);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        while !stop.load(Ordering::Relaxed) {
            let ev = tokio::select! {
                _ = tick.tick() => None,
                ev = next_event(&mut conn) => Some(ev),
            };
            if let Some(ev) = ev {
                conn = self.on_event(conn, ev);
            }
            self.produce();
            conn = self.manage(conn);
            if self.last_sync.elapsed() >= self.s.fsync_interval {
                self.sync();
            }
        }
        self.shutdown(conn).await;
    }

    fn sync(&mut self) {
        self.last_sync = Instant::now();
        if let Err(e) = self.spool.sync() {
            tracing::error!("mqtt: {e}");
        }
    }

    fn sample(&self) -> (Option<shield_protocol::ControllerTelemetry>, bool) {
        let snap = self.shared.snapshot();
        (snap.latest.map(|l| l.tel), snap.connected())
    }

    /// Summaries and events into the spool.
    fn produce(&mut self) {
        let (tel, connected) = self.sample();
        let events = self.detector.observe(tel.as_ref(), connected);
        let now = Instant::now();
        let mut texts = Vec::new();
        if self.s.events && !events.is_empty() {
            texts.push(events.join("; "));
        }
        if now >= self.next_summary {
            self.next_summary += self.s.summary_period;
            if self.next_summary < now {
                self.next_summary = now + self.s.summary_period;
            }
            texts.push(String::new());
        }
        for event in texts {
            let ts = unix_ms();
            let seq = self.spool.next_seq();
            let p = payload::data(
                Sample {
                    tel: tel.as_ref(),
                    connected,
                },
                ts,
                seq,
                &event,
            );
            if let Err(e) = self.spool.push(ts, p.encode_to_vec()) {
                tracing::error!("mqtt: message {seq} not queued: {e}");
            }
            if !event.is_empty() {
                tracing::debug!("mqtt: event message {seq}: {event}");
            }
            if self.s.fsync_interval.is_zero() {
                self.sync();
            }
        }
        let dropped = self.spool.dropped_total();
        if dropped > self.dropped_logged && !self.dropping {
            self.dropping = true;
            tracing::warn!(
                "mqtt: spool full ({} messages, mqtt.spool_max_messages): dropping the oldest; {dropped} dropped in total",
                self.s.spool_max
            );
        }
        self.stats.dropped.store(dropped, Ordering::Relaxed);
        self.stats
            .queued
            .store(self.spool.len() as u64, Ordering::Relaxed);
    }

    fn report_drops(&mut self) {
        let dropped = self.spool.dropped_total();
        if dropped > self.dropped_logged {
            tracing::warn!(
                "mqtt: {} message(s) dropped while the broker was away (spool full); {dropped} dropped in total",
                dropped - self.dropped_logged
            );
            self.dropped_logged = dropped;
        }
        self.dropping = false;
    }

    fn options(&self, bdseq: u64) -> MqttOptions {
        let b = &self.s.broker;
        let mut o = MqttOptions::new(self.s.client_id.clone(), b.host.clone(), b.port);
        o.set_keep_alive(self.s.keep_alive);
        o.set_clean_session(true);
        o.set_inflight(WINDOW as u16 + 1);
        o.set_max_packet_size(1024 * 1024, 1024 * 1024);
        if let Some((u, p)) = &self.s.credentials {
            o.set_credentials(u.clone(), p.clone());
        }
        o.set_last_will(LastWill::new(
            self.s.topic("NDEATH"),
            payload::death(unix_ms(), bdseq).encode_to_vec(),
            QoS::AtLeastOnce,
            false,
        ));
        if let Some(tls) = &self.s.tls {
            o.set_transport(Transport::Tls(TlsConfiguration::Rustls(tls.clone())));
        }
        o
    }

    fn fail(&mut self, e: &ConnectionError) -> Conn {
        let (st, detail) = classify(e);
        self.stats.connect_failures.fetch_add(1, Ordering::Relaxed);
        self.set_state(st, &detail);
        let retry_at = Instant::now() + self.backoff;
        self.backoff = (self.backoff * 2).min(BACKOFF_MAX);
        Conn::Idle { retry_at }
    }

    fn on_event(&mut self, conn: Conn, ev: Option<Result<Event, ConnectionError>>) -> Conn {
        let ev = match ev {
            Some(Ok(ev)) => ev,
            Some(Err(e)) => {
                abort(&conn);
                return self.fail(&e);
            }
            None => {
                abort(&conn);
                return self.fail(&ConnectionError::RequestsDone);
            }
        };
        match conn {
            Conn::Connecting {
                client,
                rx,
                poller,
                bdseq,
            } => {
                if let Event::Incoming(Packet::ConnAck(_)) = ev {
                    self.start_session(client, rx, poller, bdseq)
                } else {
                    Conn::Connecting {
                        client,
                        rx,
                        poller,
                        bdseq,
                    }
                }
            }
            Conn::Connected {
                client,
                rx,
                poller,
                session_start_ms,
                mut sent,
                mut inflight,
                next_send,
                sp_seq,
            } => {
                self.track_publish(ev, &mut sent, &mut inflight);
                Conn::Connected {
                    client,
                    rx,
                    poller,
                    session_start_ms,
                    sent,
                    inflight,
                    next_send,
                    sp_seq,
                }
            }
            idle @ Conn::Idle { .. } => idle,
        }
    }

    /// The broker accepted the connection: publish NBIRTH (bdSeq `bdseq`), reset the
    /// back-off, report the state and the spool's drops, and resume sending from the
    /// oldest unacknowledged record.
    fn start_session(
        &mut self,
        client: AsyncClient,
        rx: EventRx,
        poller: tokio::task::JoinHandle<()>,
        bdseq: u64,
    ) -> Conn {
        let session_start_ms = unix_ms();
        let (tel, connected) = self.sample();
        let birth = payload::birth(
            Sample {
                tel: tel.as_ref(),
                connected,
            },
            session_start_ms,
            self.spool.next_seq() - 1,
            bdseq,
        );
        let mut sent = VecDeque::new();
        if let Err(e) = client.try_publish(
            self.s.topic("NBIRTH"),
            QoS::AtLeastOnce,
            false,
            birth.encode_to_vec(),
        ) {
            tracing::warn!("mqtt: birth not sent: {e}");
        } else {
            sent.push_back(None);
        }
        self.stats.births.fetch_add(1, Ordering::Relaxed);
        self.backoff = BACKOFF_MIN;
        self.set_state(ConnState::Connected, &format!("NBIRTH bdSeq {bdseq}"));
        self.report_drops();
        let next_send = self
            .spool
            .pending()
            .next()
            .map_or(self.spool.next_seq(), |r| r.seq);
        Conn::Connected {
            client,
            rx,
            poller,
            session_start_ms,
            sent,
            inflight: HashMap::new(),
            next_send,
            sp_seq: 1,
        }
    }

    /// A publish handed to the network gets its packet id; a PUBACK acknowledges the
    /// spool record it carried.
    fn track_publish(
        &mut self,
        ev: Event,
        sent: &mut VecDeque<Option<u64>>,
        inflight: &mut HashMap<u16, Option<u64>>,
    ) {
        match ev {
            Event::Outgoing(Outgoing::Publish(pkid)) => {
                if let Some(s) = sent.pop_front() {
                    inflight.insert(pkid, s);
                }
            }
            Event::Incoming(Packet::PubAck(ack)) => {
                if let Some(Some(seq)) = inflight.remove(&ack.pkid) {
                    self.spool.ack(seq);
                    self.stats.published.fetch_add(1, Ordering::Relaxed);
                }
            }
            _ => {}
        }
    }

    /// Starts connection attempts when due; sends the spool while connected.
    fn manage(&mut self, conn: Conn) -> Conn {
        match conn {
            Conn::Idle { retry_at } if Instant::now() >= retry_at => {
                let bdseq = self.spool.next_bdseq();
                // The bdSeq of this will is on disk before the will is given to the broker.
                self.sync();
                let (client, el) = AsyncClient::new(self.options(bdseq), 2 * WINDOW);
                let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
                let poller = tokio::spawn(poll_events(el, tx));
                Conn::Connecting {
                    client,
                    rx,
                    poller,
                    bdseq,
                }
            }
            Conn::Connected {
                client,
                rx,
                poller,
                session_start_ms,
                mut sent,
                inflight,
                mut next_send,
                mut sp_seq,
            } => {
                while sent.len() + inflight.len() < WINDOW {
                    let Some(rec) = self.spool.first_from(next_send) else {
                        break;
                    };
                    let historical = rec.created_ms < session_start_ms;
                    let Some(bytes) = payload::for_sending(&rec.payload, sp_seq, historical) else {
                        // Not ours to decode (a damaged record that passed its CRC): skip it.
                        tracing::error!("mqtt: message {} undecodable: skipped", rec.seq);
                        let seq = rec.seq;
                        self.spool.ack(seq);
                        next_send = seq + 1;
                        continue;
                    };
                    let seq = rec.seq;
                    match client.try_publish(self.s.topic("NDATA"), QoS::AtLeastOnce, false, bytes)
                    {
                        Ok(()) => {
                            sent.push_back(Some(seq));
                            next_send = seq + 1;
                            sp_seq = sp_seq.wrapping_add(1);
                        }
                        Err(_) => break,
                    }
                }
                Conn::Connected {
                    client,
                    rx,
                    poller,
                    session_start_ms,
                    sent,
                    inflight,
                    next_send,
                    sp_seq,
                }
            }
            other => other,
        }
    }

    /// A graceful stop: NDEATH published (a clean disconnect suppresses the will), then
    /// the disconnect; the spool synced.
    async fn shutdown(mut self, conn: Conn) {
        if let Conn::Connected {
            client,
            mut rx,
            poller,
            ..
        } = conn
        {
            let bdseq_death = payload::death(unix_ms(), self.current_bdseq());
            let _ = client.try_publish(
                self.s.topic("NDEATH"),
                QoS::AtLeastOnce,
                false,
                bdseq_death.encode_to_vec(),
            );
            let _ = client.try_disconnect();
            let _ = tokio::time::timeout(Duration::from_millis(500), async {
                while let Some(Ok(ev)) = rx.recv().await {
                    if let Event::Outgoing(Outgoing::Disconnect) = ev {
                        break;
                    }
                }
            })
            .await;
            poller.abort();
            tracing::info!("mqtt: NDEATH sent, disconnected");
        } else {
            abort(&conn);
        }
        self.sync();
    }

    fn current_bdseq(&self) -> u64 {
        self.spool.bdseq()
    }
}

fn abort(conn: &Conn) {
    match conn {
        Conn::Connecting { poller, .. } | Conn::Connected { poller, .. } => poller.abort(),
        Conn::Idle { .. } => {}
    }
}

async fn poll_events(
    mut el: EventLoop,
    tx: tokio::sync::mpsc::UnboundedSender<Result<Event, ConnectionError>>,
) {
    loop {
        let r = el.poll().await;
        let end = r.is_err();
        if tx.send(r).is_err() || end {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rustls_io(e: rustls::Error) -> std::io::Error {
        std::io::Error::new(std::io::ErrorKind::InvalidData, e)
    }

    #[test]
    fn tls_alert_after_the_handshake_is_a_tls_error() {
        let alert = || {
            rustls_io(rustls::Error::AlertReceived(
                rustls::AlertDescription::CertificateRequired,
            ))
        };
        let e = ConnectionError::MqttState(StateError::Deserialization(
            rumqttc::mqttbytes::Error::Io(alert()),
        ));
        let (st, detail) = classify(&e);
        assert_eq!(st, ConnState::Tls, "{detail}");
        assert!(
            detail.starts_with("TLS: ") && detail.contains("CertificateRequired"),
            "{detail}"
        );
        let (st, _) = classify(&ConnectionError::MqttState(StateError::Io(alert())));
        assert_eq!(st, ConnState::Tls);
        // A peer closing the socket stays "unreachable".
        let reset = std::io::Error::from(std::io::ErrorKind::ConnectionReset);
        let (st, _) = classify(&ConnectionError::MqttState(StateError::Io(reset)));
        assert_eq!(st, ConnState::Unreachable);
        let (st, _) = classify(&ConnectionError::MqttState(StateError::ConnectionAborted));
        assert_eq!(st, ConnState::Unreachable);
    }
}
