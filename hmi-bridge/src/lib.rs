//! `hmi-bridge`: the non-real-time operator side of the stack. It reads the controller's
//! telemetry from iceoryx2 shared memory and serves it as a web HMI, REST, a live SSE
//! stream and Prometheus metrics, and forwards authorised operator commands to the
//! controller over iceoryx2 request-response.
//!
//! Threads: one std thread owns every iceoryx2 port ([`ipc`]); a tokio runtime serves HTTP
//! ([`web`]). They meet in [`state::Shared`] (a short mutex) and a command channel. The
//! controller never waits for this process: it only publishes into shared memory.

pub mod ipc;
pub mod state;
pub mod views;
pub mod web;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Parser;
use shield_config::Config;

use crate::state::{Settings, Shared};
use crate::web::{App, Token};

/// Command line.
#[derive(Debug, Parser)]
#[command(
    name = "hmi-bridge",
    version,
    about = "Operator HMI for the shield thrust controller: web page, REST, SSE, Prometheus metrics, operator commands"
)]
pub struct Cli {
    /// Configuration file (TOML); the embedded default profile when omitted.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Listen address (overrides hmi.listen), e.g. 127.0.0.1:8080.
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
}

/// The prefix rule shared by all processes: env, then config, then the default tag.
#[must_use]
pub fn prefix_tag(env: Option<String>, cfg_prefix: &str) -> String {
    match env {
        Some(v) if !v.is_empty() => v,
        _ if !cfg_prefix.is_empty() => cfg_prefix.to_owned(),
        _ => shield_protocol::DEFAULT_PREFIX_TAG.to_owned(),
    }
}

/// The operator token and a description of where it came from (never the token itself).
#[must_use]
pub fn resolve_token(
    cfg: &shield_config::HmiConfig,
    env: Option<String>,
) -> (Option<Token>, String) {
    if !cfg.token_env.is_empty()
        && let Some(v) = env.filter(|v| !v.is_empty())
    {
        return (
            Token::new(v),
            format!("token from environment variable {}", cfg.token_env),
        );
    }
    if !cfg.token.is_empty() {
        return (Token::new(cfg.token.clone()), "token from hmi.token".into());
    }
    let var = if cfg.token_env.is_empty() {
        "hmi.token_env is empty".to_owned()
    } else {
        format!("set environment variable {}", cfg.token_env)
    };
    (None, format!("{var} or hmi.token"))
}

fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    // journald sets JOURNAL_STREAM for services whose output it captures.
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        builder.json().init();
    } else {
        builder.init();
    }
}

/// The process: parse, load, serve until SIGINT/SIGTERM.
#[must_use]
pub fn main_entry() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            // --help / --version go to stdout with exit 0; usage errors exit 2.
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    let cfg = match &cli.config {
        Some(p) => match Config::load(p) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("hmi-bridge: {e}");
                return ExitCode::from(2);
            }
        },
        None => Config::embedded_default(),
    };
    let listen: SocketAddr = match cli.listen {
        Some(a) => a,
        None => match cfg.hmi.listen.parse() {
            Ok(a) => a,
            Err(_) => {
                eprintln!(
                    "hmi-bridge: {}: hmi.listen = {:?}: must be an address:port such as 127.0.0.1:8080",
                    cfg.source, cfg.hmi.listen
                );
                return ExitCode::from(2);
            }
        },
    };
    let tag = prefix_tag(
        std::env::var(shield_protocol::SHIELD_IPC_PREFIX).ok(),
        &cfg.ipc_prefix,
    );
    let ipc_config = match shield_protocol::node_config_with_prefix(&tag) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("hmi-bridge: IPC prefix {tag:?}: {e}");
            return ExitCode::from(2);
        }
    };
    init_logging();

    let token_env = if cfg.hmi.token_env.is_empty() {
        None
    } else {
        std::env::var(&cfg.hmi.token_env).ok()
    };
    let (token, token_source) = resolve_token(&cfg.hmi, token_env);
    let settings = Settings {
        history_s: cfg.hmi.history_s,
        history_rate_hz: cfg.hmi.history_rate_hz,
        velocity_max_mps: cfg.velocity_max_mps,
        writes_enabled: token.is_some(),
        ipc_prefix: tag.clone(),
    };
    let shared = Arc::new(Shared::new(settings));
    {
        let cap = shared.lock().history.capacity();
        let kept_s = cap as f64 / cfg.hmi.history_rate_hz;
        if kept_s + 1.0 / cfg.hmi.history_rate_hz < cfg.hmi.history_s {
            tracing::warn!(
                "history capped at {cap} points = {kept_s:.0} s (hmi.history_s = {} s)",
                cfg.hmi.history_s
            );
        }
    }
    if token.is_some() {
        tracing::info!("operator commands enabled ({token_source})");
    } else {
        tracing::warn!("operator commands disabled: {token_source}");
    }

    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("hmi-web")
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("hmi-bridge: cannot start the async runtime: {e}");
            return ExitCode::from(1);
        }
    };

    let stop = Arc::new(AtomicBool::new(false));
    let (jobs_tx, jobs_rx) = std::sync::mpsc::channel();
    let ipc_thread = match ipc::spawn(shared.clone(), ipc_config, jobs_rx, stop.clone()) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("hmi-bridge: cannot start the iceoryx2 thread: {e}");
            return ExitCode::from(1);
        }
    };
    let (shutdown_tx, shutdown_rx) = tokio::sync::watch::channel(false);
    let app = Arc::new(App::new(shared, jobs_tx, token, token_source, shutdown_rx));

    let served = rt.block_on(serve(listen, app, shutdown_tx, &cfg.source, &tag));
    stop.store(true, Ordering::Relaxed);
    // Dropping the runtime ends any connection still open after the grace period.
    rt.shutdown_timeout(Duration::from_millis(200));
    if ipc_thread.join().is_err() {
        tracing::error!("iceoryx2 thread panicked");
    }
    match served {
        Ok(()) => {
            tracing::info!("stopped");
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("{e}");
            eprintln!("hmi-bridge: {e}");
            ExitCode::from(1)
        }
    }
}

async fn shutdown_signal() -> &'static str {
    use tokio::signal::unix::{SignalKind, signal};
    let term = signal(SignalKind::terminate());
    let int = signal(SignalKind::interrupt());
    match (term, int) {
        (Ok(mut term), Ok(mut int)) => tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = int.recv() => "SIGINT",
        },
        _ => {
            tracing::warn!("cannot install signal handlers; stop with SIGKILL");
            std::future::pending().await
        }
    }
}

async fn serve(
    listen: SocketAddr,
    app: Arc<App>,
    shutdown_tx: tokio::sync::watch::Sender<bool>,
    source: &str,
    tag: &str,
) -> Result<(), String> {
    // Handlers first, so a signal during start-up is not lost.
    let signal = tokio::spawn(shutdown_signal());
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .map_err(|e| format!("cannot listen on {listen}: {e}"))?;
    let local = listener.local_addr().map_err(|e| e.to_string())?;
    tracing::info!("listening on http://{local} (config {source}, IPC prefix tag {tag:?})");
    let (grace_tx, grace_rx) = tokio::sync::oneshot::channel::<()>();
    let server = axum::serve(listener, web::router(app)).with_graceful_shutdown(async move {
        let which = signal.await.unwrap_or("signal task failed");
        tracing::info!("{which}: shutting down");
        // Ends the SSE streams, which would otherwise keep the server open.
        let _ = shutdown_tx.send(true);
        let _ = grace_tx.send(());
    });
    let server = server.into_future();
    tokio::pin!(server);
    tokio::select! {
        r = &mut server => return r.map_err(|e| format!("HTTP server failed: {e}")),
        _ = grace_rx => {}
    }
    // Open requests get a short grace period, then the runtime is dropped.
    match tokio::time::timeout(Duration::from_secs(2), server).await {
        Ok(r) => r.map_err(|e| format!("HTTP server failed: {e}")),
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
    fn prefix_rule() {
        assert_eq!(prefix_tag(Some("env".into()), "cfg"), "env");
        assert_eq!(prefix_tag(Some(String::new()), "cfg"), "cfg");
        assert_eq!(prefix_tag(None, ""), shield_protocol::DEFAULT_PREFIX_TAG);
    }

    #[test]
    fn token_rule() {
        let mut h = Config::embedded_default().hmi;
        h.token_env = "X".into();
        h.token = String::new();
        assert!(resolve_token(&h, None).0.is_none());
        assert!(resolve_token(&h, Some(String::new())).0.is_none());
        assert!(resolve_token(&h, Some("a".into())).0.is_some());
        h.token = "file".into();
        let (t, src) = resolve_token(&h, None);
        assert!(t.is_some());
        assert!(!src.contains("file"));
    }
}
