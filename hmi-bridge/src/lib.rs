//! `hmi-bridge`: the non-real-time operator side of the stack. It reads the controller's
//! telemetry from iceoryx2 shared memory and serves it as a web HMI, REST, a live SSE
//! stream and Prometheus metrics, and forwards authorised operator commands to the
//! controller over iceoryx2 request-response.
//!
//! Threads: one std thread owns every iceoryx2 port ([`ipc`]); a tokio runtime serves HTTP
//! ([`web`]). They meet in [`state::Shared`] (a short mutex) and a command channel. The
//! controller never waits for this process: it only publishes into shared memory.

pub mod auth;
pub mod cli;
pub mod events;
pub mod ipc;
pub mod mqtt;
pub mod mqtt_stats;
pub mod opcua;
pub mod readout;
pub mod state;
pub mod users;
pub mod views;
pub mod web;

use std::net::SocketAddr;
use std::path::Path;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use clap::Parser;
use shield_config::{
    ConfigError, ConfigFile, HmiConfig, LinkKeys, MachineConfig, MqttConfig, OpcuaConfig,
};
use shield_protocol::{LinkEvent, LinkMismatch, LinkParams, watch_link_params};
pub use shield_rt::{EXIT_CONFIG, EXIT_RUNTIME};

use crate::auth::UserStore;
use crate::state::{Settings, Shared};
use crate::web::App;

/// Command line.
#[derive(Debug, Parser)]
#[command(
    name = "hmi-bridge",
    version,
    about = "Operator HMI for the shield thrust controller: web page, REST, SSE, Prometheus metrics, operator commands"
)]
pub struct Cli {
    /// Configuration file (TOML); the embedded default profile when omitted.
    #[arg(long, value_name = "FILE", global = true)]
    pub config: Option<PathBuf>,
    /// Listen address (overrides hmi.listen), e.g. 127.0.0.1:8080.
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// MQTT broker (overrides mqtt.broker and enables the MQTT publisher), e.g. 127.0.0.1:1883.
    #[arg(long, value_name = "HOST:PORT|URL")]
    pub mqtt_broker: Option<String>,
    /// Manage operator accounts instead of serving.
    #[command(subcommand)]
    pub command: Option<cli::Command>,
}

/// The HMI's view of a configuration file: `[hmi]`, `ipc.prefix` and the
/// link keys it must share with the controller; no controller or plant
/// section (a bad `[law]` stops the controller, not the operator's view).
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Where it came from (file name or "<embedded default>").
    pub source: String,
    /// HMI settings.
    pub hmi: HmiConfig,
    /// Period, P_max and V_max: must equal the controller's (checked on connect).
    pub link: LinkKeys,
    /// iceoryx2 prefix ("" = the default, overridable by SHIELD_IPC_PREFIX).
    pub ipc_prefix: String,
    /// iceoryx2 root directory ("" = iceoryx2's default, overridable by SHIELD_IPC_ROOT_DIR).
    pub ipc_root_dir: String,
    /// Set when the file was of an older schema and migrated in memory: the
    /// line the process logs at start.
    pub migration_warning: Option<String>,
    /// `hmi.users_file` resolved: relative to the configuration file's directory, or
    /// to the current directory for the embedded default.
    pub users_file: PathBuf,
    /// `[opcua]`.
    pub opcua: OpcuaConfig,
    /// `opcua.pki_dir` resolved like `users_file`.
    pub opcua_pki_dir: PathBuf,
    /// `[machine]`: the identification SCADA reads.
    pub machine: MachineConfig,
    /// `[mqtt]` (relative paths resolved against [`Config::dir`]).
    pub mqtt: MqttConfig,
    /// The configuration file's directory (the current directory for the embedded default).
    pub dir: PathBuf,
    /// `safety.latch_law_faults`: which of the controller's faults wait for an
    /// acknowledge (the alarm list says so; the bridge does not validate `[safety]`).
    pub latch_law_faults: bool,
    /// `safety.action` as written (`hold` or `ramp`): the page says what a fault does.
    pub fault_action: String,
    /// `safety.stop_rate_n_per_s`: the rate at which an operator HOLD ramps the thrust to
    /// the standstill thrust [N/s] (the page's help says it).
    pub stop_rate_n_per_s: f64,
}

impl Config {
    /// Load and validate a file.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let mut c = Self::from_file(&ConfigFile::load(path)?)?;
        let dir = path.parent().unwrap_or_else(|| Path::new(""));
        c.users_file = dir.join(&c.hmi.users_file);
        c.opcua_pki_dir = dir.join(&c.opcua.pki_dir);
        c.dir = dir.to_path_buf();
        Ok(c)
    }

    /// The embedded default profile.
    pub fn embedded_default() -> Config {
        // The shipped file is validated by a unit test; failing here is a build defect.
        Self::from_file(&ConfigFile::embedded_default()).expect("embedded default.toml is valid")
    }

    /// Validate the sections the HMI reads.
    pub fn from_file(f: &ConfigFile) -> Result<Config, ConfigError> {
        let ipc_prefix = f.ipc_prefix()?;
        let hmi = f.hmi()?;
        let opcua = f.opcua()?;
        let machine = f.machine()?;
        Ok(Config {
            mqtt: f.mqtt(&machine.id)?,
            dir: PathBuf::new(),
            source: f.source.clone(),
            users_file: PathBuf::from(&hmi.users_file),
            opcua_pki_dir: PathBuf::from(&opcua.pki_dir),
            opcua,
            machine,
            hmi,
            link: f.link()?,
            ipc_root_dir: f
                .ipc_root_dir(|r| shield_protocol::check_config_root_dir(r, &ipc_prefix))?,
            ipc_prefix,
            migration_warning: f.migration_warning(),
            latch_law_faults: f.raw.safety.latch_law_faults,
            fault_action: f.raw.safety.action.clone(),
            stop_rate_n_per_s: f.raw.safety.stop_rate_n_per_s,
        })
    }

    /// The link parameters the controller must publish.
    pub fn link_params(&self) -> LinkParams {
        LinkParams::ours(
            self.link.period_ns(),
            self.link.p_max_n,
            self.link.velocity_max_mps,
            self.link.machine_id.as_str(),
        )
    }
}

/// Why the server stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The listen address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Listen {
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// The bound socket has no local address.
    #[error("cannot read the listening address: {0}")]
    LocalAddr(std::io::Error),
    /// The HTTP server failed.
    #[error("HTTP server failed: {0}")]
    Http(std::io::Error),
    /// The OPC UA server could not be built.
    #[error("{0}")]
    Opcua(#[from] opcua::OpcuaError),
}

/// The process: parse, load, serve until SIGINT/SIGTERM.
#[must_use]
pub fn main_entry() -> ExitCode {
    let cli = match parse_cli() {
        Ok(c) => c,
        Err(code) => return code,
    };
    let cfg = match load_config(&cli) {
        Ok(c) => c,
        Err(code) => return code,
    };
    if let Some(cmd) = &cli.command {
        return cli::run(cmd, &cfg);
    }
    let listen = match listen_address(&cli, &cfg) {
        Ok(a) => a,
        Err(code) => return code,
    };
    let (tag, ipc_config) = match ipc_node_config(&cfg) {
        Ok(r) => r,
        Err(code) => return code,
    };
    shield_rt::init_logging();
    if let Some(w) = &cfg.migration_warning {
        tracing::warn!("{w}");
    }

    let users = match UserStore::new(cfg.users_file.clone()) {
        Ok(u) => u,
        Err(e) => {
            eprintln!("hmi-bridge: {}: hmi.users_file: {e}", cfg.source);
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    let shared = Arc::new(Shared::new(bridge_settings(&cfg, &tag)));
    let stop = Arc::new(AtomicBool::new(false));
    let mqtt_thread = match mqtt_start(&cli, &cfg, &shared, &stop) {
        Ok(h) => h,
        Err(code) => return code,
    };
    warn_if_history_capped(&shared, &cfg);
    log_operator_accounts(&users, &cfg);

    let rt = match web_runtime() {
        Ok(rt) => rt,
        Err(code) => return code,
    };

    let (jobs_tx, jobs_rx) = std::sync::mpsc::channel();
    let ipc_thread = match ipc::spawn(shared.clone(), ipc_config.clone(), jobs_rx, stop.clone()) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("hmi-bridge: cannot start the iceoryx2 thread: {e}");
            return ExitCode::from(EXIT_RUNTIME);
        }
    };
    let (shutdown_tx, shutdown_rx) = tokio::sync::watch::channel(false);
    let app = Arc::new(App::new(
        shared,
        jobs_tx,
        users,
        Duration::from_secs(cfg.hmi.session_ttl_s),
        shutdown_rx,
    ));

    let refused = Arc::new(Mutex::new(None::<LinkMismatch>));
    let refused_now = Arc::new(tokio::sync::Notify::new());
    let link_check = start_link_check(&ipc_config, &cfg, &stop, &refused, &refused_now);
    let served = rt.block_on(serve(
        listen,
        app,
        opcua_settings(&cfg),
        shutdown_tx,
        refused_now,
        &cfg.source,
        &tag,
    ));
    stop.store(true, Ordering::Relaxed);
    join_workers(rt, link_check, ipc_thread, mqtt_thread);
    exit_code(&cfg, &refused, served)
}

/// The command line; `--help` / `--version` print and exit 0, usage errors exit 2.
fn parse_cli() -> Result<Cli, ExitCode> {
    match Cli::try_parse() {
        Ok(c) => Ok(c),
        Err(e) => {
            // --help / --version go to stdout with exit 0; usage errors exit 2.
            let _ = e.print();
            Err(ExitCode::from(if e.use_stderr() { EXIT_CONFIG } else { 0 }))
        }
    }
}

/// The configuration file given with `--config`, or the embedded default.
fn load_config(cli: &Cli) -> Result<Config, ExitCode> {
    match &cli.config {
        Some(p) => match Config::load(p) {
            Ok(c) => Ok(c),
            Err(e) => {
                eprintln!("hmi-bridge: {e}");
                Err(ExitCode::from(EXIT_CONFIG))
            }
        },
        None => Ok(Config::embedded_default()),
    }
}

/// The HTTP listen address: `--listen`, else `hmi.listen`.
fn listen_address(cli: &Cli, cfg: &Config) -> Result<SocketAddr, ExitCode> {
    match cli.listen {
        Some(a) => Ok(a),
        None => match cfg.hmi.listen.parse() {
            Ok(a) => Ok(a),
            Err(_) => {
                eprintln!(
                    "hmi-bridge: {}: hmi.listen = {:?}: must be an address:port such as 127.0.0.1:8080",
                    cfg.source, cfg.hmi.listen
                );
                Err(ExitCode::from(EXIT_CONFIG))
            }
        },
    }
}

/// The iceoryx2 prefix tag and node configuration.
fn ipc_node_config(cfg: &Config) -> Result<(String, iceoryx2::config::Config), ExitCode> {
    match shield_protocol::resolve_node_config(&cfg.ipc_prefix, &cfg.ipc_root_dir) {
        Ok(r) => Ok((r.tag, r.config)),
        Err(e) => {
            eprintln!("hmi-bridge: {e}");
            Err(ExitCode::from(EXIT_CONFIG))
        }
    }
}

/// What the shared state is built from.
fn bridge_settings(cfg: &Config, tag: &str) -> Settings {
    Settings {
        history_s: cfg.hmi.history_s,
        history_rate_hz: cfg.hmi.history_rate_hz,
        velocity_max_mps: cfg.link.velocity_max_mps,
        ipc_prefix: tag.to_owned(),
        latch_law_faults: cfg.latch_law_faults,
        fault_action: cfg.fault_action.clone(),
        stop_rate_n_per_s: cfg.stop_rate_n_per_s,
    }
}

/// Warns when the history buffer keeps less than `hmi.history_s`.
fn warn_if_history_capped(shared: &Shared, cfg: &Config) {
    let cap = shared.lock().history.capacity();
    let kept_s = cap as f64 / cfg.hmi.history_rate_hz;
    if kept_s + 1.0 / cfg.hmi.history_rate_hz < cfg.hmi.history_s {
        tracing::warn!(
            "history capped at {cap} points = {kept_s:.0} s (hmi.history_s = {} s)",
            cfg.hmi.history_s
        );
    }
}

/// Logs whether operator commands are possible (an account exists) and where to add one.
fn log_operator_accounts(users: &UserStore, cfg: &Config) {
    match users.current().users.len() {
        0 => tracing::warn!(
            "operator commands disabled: no account in {} (add one with `hmi-bridge user add NAME --role operator`)",
            cfg.users_file.display()
        ),
        n => tracing::info!(
            "operator commands enabled: {n} account(s) in {}",
            cfg.users_file.display()
        ),
    }
}

/// The async runtime of the web, OPC UA and signal tasks.
fn web_runtime() -> Result<tokio::runtime::Runtime, ExitCode> {
    match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("hmi-web")
        .enable_all()
        .build()
    {
        Ok(rt) => Ok(rt),
        Err(e) => {
            eprintln!("hmi-bridge: cannot start the async runtime: {e}");
            Err(ExitCode::from(EXIT_RUNTIME))
        }
    }
}

/// The connect check: a controller whose period, P_max, V_max or schema differ from
/// ours is refused (stored in `refused`, `refused_now` notified: the server stops, the
/// process exits 2).
fn start_link_check(
    ipc_config: &iceoryx2::config::Config,
    cfg: &Config,
    stop: &Arc<AtomicBool>,
    refused: &Arc<Mutex<Option<LinkMismatch>>>,
    refused_now: &Arc<tokio::sync::Notify>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    let (refused, refused_now) = (Arc::clone(refused), Arc::clone(refused_now));
    watch_link_params(
        ipc_config.clone(),
        "hmi-bridge-link-check",
        cfg.link_params(),
        Arc::clone(stop),
        move |event| match event {
            LinkEvent::Agreed(pid) => {
                tracing::info!("controller pid {pid}: link parameters agree");
            }
            LinkEvent::Unavailable(e) => {
                tracing::warn!("cannot watch the controller's link parameters: {e}");
            }
            LinkEvent::Refused(m) => {
                tracing::error!("{m}");
                *refused.lock().unwrap_or_else(PoisonError::into_inner) = Some(m);
                refused_now.notify_one();
            }
        },
    )
}

/// The OPC UA server's settings, when `opcua.enabled`.
fn opcua_settings(cfg: &Config) -> Option<opcua::OpcuaSettings> {
    cfg.opcua.enabled.then(|| opcua::OpcuaSettings {
        cfg: cfg.opcua.clone(),
        pki_dir: cfg.opcua_pki_dir.clone(),
        machine: cfg.machine.clone(),
        velocity_max_mps: cfg.link.velocity_max_mps,
        p_max_n: cfg.link.p_max_n,
    })
}

/// After `stop` is set: joins the link check, ends the runtime, joins the iceoryx2 and
/// MQTT threads (a panic is logged).
fn join_workers(
    rt: tokio::runtime::Runtime,
    link_check: std::io::Result<std::thread::JoinHandle<()>>,
    ipc_thread: std::thread::JoinHandle<()>,
    mqtt_thread: Option<std::thread::JoinHandle<()>>,
) {
    if let Ok(h) = link_check {
        let _ = h.join();
    }
    // Dropping the runtime ends any connection still open after the grace period.
    rt.shutdown_timeout(Duration::from_millis(200));
    if ipc_thread.join().is_err() {
        tracing::error!("iceoryx2 thread panicked");
    }
    if let Some(h) = mqtt_thread
        && h.join().is_err()
    {
        tracing::error!("MQTT thread panicked");
    }
}

/// Exit 2 for a refused controller link, else 0 after a clean stop or 1 on a serve error.
fn exit_code(
    cfg: &Config,
    refused: &Mutex<Option<LinkMismatch>>,
    served: Result<(), ServeError>,
) -> ExitCode {
    if let Some(m) = refused
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .take()
    {
        eprintln!("hmi-bridge: {}: {m}", cfg.source);
        return ExitCode::from(EXIT_CONFIG);
    }
    match served {
        Ok(()) => {
            tracing::info!("stopped");
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("{e}");
            eprintln!("hmi-bridge: {e}");
            ExitCode::from(EXIT_RUNTIME)
        }
    }
}

/// The MQTT publisher when `[mqtt]` is enabled (or `--mqtt-broker` given): its settings
/// read (password and TLS files), its spool opened, its thread started.
fn mqtt_start(
    cli: &Cli,
    cfg: &Config,
    shared: &Arc<Shared>,
    stop: &Arc<AtomicBool>,
) -> Result<Option<std::thread::JoinHandle<()>>, ExitCode> {
    let mut m = cfg.mqtt.clone();
    if let Some(b) = &cli.mqtt_broker {
        let Some(mut broker) = shield_config::parse_mqtt_broker(b) else {
            eprintln!(
                "hmi-bridge: --mqtt-broker {b:?}: must be host:port, mqtt://host[:port] or mqtts://host[:port]"
            );
            return Err(ExitCode::from(EXIT_CONFIG));
        };
        broker.tls |= !m.ca_file.is_empty();
        m.broker = Some(broker);
        m.enabled = true;
    }
    if !m.enabled {
        return Ok(None);
    }
    let settings = match mqtt::publisher::Settings::from_config(&m, &cfg.dir) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("hmi-bridge: {}: {e}", cfg.source);
            return Err(ExitCode::from(EXIT_CONFIG));
        }
    };
    let stats = Arc::new(mqtt::Stats::default());
    let _ = shared.mqtt.set(Arc::clone(&stats));
    tracing::info!(
        "mqtt: publishing to {}:{} as Sparkplug edge node {}/{}",
        settings.broker.host,
        settings.broker.port,
        settings.group_id,
        settings.edge_node_id
    );
    match mqtt::publisher::spawn(settings, Arc::clone(shared), stats, Arc::clone(stop)) {
        Ok(h) => Ok(Some(h)),
        Err(e) => {
            eprintln!("hmi-bridge: {e}");
            Err(ExitCode::from(EXIT_RUNTIME))
        }
    }
}

async fn shutdown_signal(refused: Arc<tokio::sync::Notify>) -> &'static str {
    use tokio::signal::unix::{SignalKind, signal};
    let term = signal(SignalKind::terminate());
    let int = signal(SignalKind::interrupt());
    match (term, int) {
        (Ok(mut term), Ok(mut int)) => tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = int.recv() => "SIGINT",
            _ = refused.notified() => "controller refused",
        },
        _ => {
            tracing::warn!("cannot install signal handlers; stop with SIGKILL");
            std::future::pending().await
        }
    }
}

#[allow(clippy::too_many_arguments)]
async fn serve(
    listen: SocketAddr,
    app: Arc<App>,
    opcua: Option<opcua::OpcuaSettings>,
    shutdown_tx: tokio::sync::watch::Sender<bool>,
    refused: Arc<tokio::sync::Notify>,
    source: &str,
    tag: &str,
) -> Result<(), ServeError> {
    // Handlers first, so a signal during start-up is not lost.
    let signal = tokio::spawn(shutdown_signal(refused));
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .map_err(|source| ServeError::Listen {
            addr: listen,
            source,
        })?;
    let local = listener.local_addr().map_err(ServeError::LocalAddr)?;
    tracing::info!("listening on http://{local} (config {source}, IPC prefix tag {tag:?})");
    let opcua = match opcua {
        Some(settings) => Some(opcua::start(Arc::clone(&app), settings)?),
        None => None,
    };
    let served = serve_http(listener, app, shutdown_tx, signal).await;
    if let Some((handle, task)) = opcua {
        // Sessions are told the server shuts down, then it stops.
        handle.cancel();
        if tokio::time::timeout(Duration::from_secs(2), task)
            .await
            .is_err()
        {
            tracing::warn!("OPC UA server still stopping after 2 s; closing it");
        }
    }
    served
}

async fn serve_http(
    listener: tokio::net::TcpListener,
    app: Arc<App>,
    shutdown_tx: tokio::sync::watch::Sender<bool>,
    signal: tokio::task::JoinHandle<&'static str>,
) -> Result<(), ServeError> {
    let (grace_tx, grace_rx) = tokio::sync::oneshot::channel::<()>();
    let service = web::router(app).into_make_service_with_connect_info::<SocketAddr>();
    let server = axum::serve(listener, service).with_graceful_shutdown(async move {
        let which = signal.await.unwrap_or("signal task failed");
        tracing::info!("{which}: shutting down");
        // Ends the SSE streams, which would otherwise keep the server open.
        let _ = shutdown_tx.send(true);
        let _ = grace_tx.send(());
    });
    let server = server.into_future();
    tokio::pin!(server);
    tokio::select! {
        r = &mut server => return r.map_err(ServeError::Http),
        _ = grace_rx => {}
    }
    // Open requests get a short grace period, then the runtime is dropped.
    match tokio::time::timeout(Duration::from_secs(2), server).await {
        Ok(r) => r.map_err(ServeError::Http),
        Err(_) => {
            tracing::warn!("connections still open after 2 s; closing them");
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_files_are_valid() {
        for t in [shield_config::DEFAULT_TOML, shield_config::PAPER_TOML] {
            Config::from_file(&ConfigFile::parse(t, "x.toml").unwrap()).unwrap();
        }
    }

    /// The HMI does not read the controller's or the plant's sections.
    #[test]
    fn a_bad_law_section_does_not_stop_the_hmi() {
        let line = shield_config::DEFAULT_TOML
            .lines()
            .find(|l| l.starts_with("kb2 = "))
            .unwrap();
        let text = shield_config::DEFAULT_TOML.replacen(line, "kb2 = -1.0", 1);
        Config::from_file(&ConfigFile::parse(&text, "x.toml").unwrap()).unwrap();
    }

    /// What the page says about HOLD and faults comes from the controller's `[safety]`.
    #[test]
    fn the_safety_keys_the_page_explains_are_read_from_the_file() {
        let d = Config::embedded_default();
        assert_eq!(
            (
                d.fault_action.as_str(),
                d.stop_rate_n_per_s,
                d.latch_law_faults
            ),
            ("hold", 2e6, true)
        );
        let text = shield_config::DEFAULT_TOML
            .replacen("action = \"hold\"", "action = \"ramp\"", 1)
            .replacen("stop_rate_n_per_s = 2e6", "stop_rate_n_per_s = 5e5", 1)
            .replacen("latch_law_faults = true", "latch_law_faults = false", 1);
        let c = Config::from_file(&ConfigFile::parse(&text, "x.toml").unwrap()).unwrap();
        assert_eq!(
            (
                c.fault_action.as_str(),
                c.stop_rate_n_per_s,
                c.latch_law_faults
            ),
            ("ramp", 5e5, false)
        );
    }

    #[test]
    fn users_file_is_relative_to_the_config_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("hmi.toml");
        std::fs::write(&path, shield_config::DEFAULT_TOML).unwrap();
        let c = Config::load(&path).unwrap();
        assert_eq!(c.users_file, dir.path().join("users.toml"));
        assert_eq!(c.hmi.session_ttl_s, 28_800);
        let text = shield_config::DEFAULT_TOML.replacen(
            "users_file = \"users.toml\"",
            "users_file = \"/etc/x/u.toml\"",
            1,
        );
        std::fs::write(&path, text).unwrap();
        assert_eq!(
            Config::load(&path).unwrap().users_file,
            Path::new("/etc/x/u.toml")
        );
        assert_eq!(
            Config::embedded_default().users_file,
            Path::new("users.toml")
        );
    }
}
