//! `run`: the real-time service. The main thread supervises (signals,
//! duration, heartbeat, sd_notify); the cycle runs on its own pinned
//! SCHED_FIFO thread; a recorder thread and an operator-server thread do
//! everything the cycle must not.

pub mod cycle;
pub mod ipc;
pub mod recorder;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::{Duration, Instant};

use crate::config::Config;
use serde_json::{Value, json};
use shield_program::ControllerProgram;
use shield_program::codes::LawName;
use shield_protocol::{
    Heartbeat as HeartbeatMsg, IpcError, LinkParams, LinkParamsPublisher, ProcessState, QOS_LATEST,
    Role, SCHEMA_VERSION, SERVICE_HEARTBEAT_CONTROLLER, SERVICE_OPERATOR_REQUEST, create_node,
    open_operator_service, open_pubsub, rt_flags,
};
use shield_rt::{Clock, HeartbeatMonitor, Liveness, MonotonicClock, RtRequest, Schedule, SdNotify};

use crate::json::{metrics_json, num};
use crate::setup::program_config;
use cycle::{NoProbe, Shared};
use recorder::{RecorderError, RecorderSettings, run_recorder};

/// Options of `run`.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Stop after this long [s]; None = until a signal.
    pub duration_s: Option<f64>,
    /// CSV recording.
    pub record: Option<PathBuf>,
    /// Black-box directory (overrides `recording.dir`).
    pub record_dir: Option<PathBuf>,
    /// JSON summary.
    pub summary: Option<PathBuf>,
    /// The flag SIGINT and SIGTERM set, when the caller installed it before
    /// `run` (the CLI does, before the preflight); None: `run` installs it.
    pub stop: Option<Arc<AtomicBool>>,
    /// Stall the cycle for this long once, this far into the run (watchdog
    /// tests): (after_s, stall_s). Feature `test-hooks` only.
    #[cfg(feature = "test-hooks")]
    pub debug_stall: Option<(f64, f64)>,
}

/// Install the handlers of SIGINT and SIGTERM: from now on either sets the
/// returned flag instead of ending the process, so a stop that arrives while
/// the service starts (the preflight takes about 1.5 s) is an orderly exit
/// with code 0, as later. A handler that cannot be installed is logged.
pub fn install_stop_flag() -> Arc<AtomicBool> {
    let term = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(sig, Arc::clone(&term)) {
            tracing::warn!("cannot install the handler for signal {sig}: {e}");
        }
    }
    term
}

/// Why a helper thread of `run` failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// An iceoryx2 node, service or port could not be set up.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The recorder stopped early.
    #[error("recorder: {0}")]
    Recorder(#[from] RecorderError),
    /// A helper thread could not be started.
    #[error("cannot start the {0} thread: {1}")]
    Spawn(&'static str, std::io::Error),
    /// A helper thread panicked.
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
}

fn rt_request(cfg: &Config) -> RtRequest {
    RtRequest {
        cpu: cfg.rt.cpu.filter(|&c| c < shield_rt::online_cpus()),
        fifo_priority: cfg.rt.fifo_priority,
        lock_memory: cfg.rt.lock_memory,
        prefault_stack_bytes: cfg.rt.prefault_stack_bytes,
        timer_slack_ns: cfg.rt.timer_slack_ns,
        hold_cpu_dma_latency: cfg.rt.hold_cpu_dma_latency,
    }
}

fn flags_of(r: &shield_rt::RtReport) -> u32 {
    let mut f = 0;
    if r.fifo_ok() {
        f |= rt_flags::RT_FIFO;
    }
    if r.mlock_ok() {
        f |= rt_flags::RT_MLOCK;
    }
    if r.affinity_ok() {
        f |= rt_flags::RT_AFFINITY;
    }
    if r.cpu_dma_latency.is_obtained() {
        f |= rt_flags::RT_DMA_LATENCY;
    }
    if r.timer_slack.is_obtained() {
        f |= rt_flags::RT_TIMERSLACK;
    }
    f
}

/// Operator requests from the HMI: received here (allocates, so not on the
/// cycle), handed to the cycle through a queue, answered from its reply.
fn operator_server(
    shared: Arc<Shared>,
    ipc: iceoryx2::config::Config,
    done: Arc<AtomicBool>,
) -> Result<(), RunError> {
    let node = create_node(&ipc, "rt-controller-operator")?;
    let service = open_operator_service(&node)?;
    let server = service
        .server_builder()
        .create()
        .map_err(|e| IpcError::Port(SERVICE_OPERATOR_REQUEST, format!("{e:?}")))?;
    while !done.load(Ordering::Acquire) {
        match server.receive() {
            Ok(Some(active)) => {
                let req = *active.payload();
                tracing::info!(
                    request_id = req.request_id,
                    action = req.action,
                    value_mps = req.value_mps,
                    "operator request"
                );
                let _ = shared.requests.push(req);
                let end = Instant::now() + Duration::from_millis(500);
                let mut answered = false;
                while Instant::now() < end && !answered {
                    while let Some(resp) = shared.responses.pop() {
                        if resp.request_id == req.request_id {
                            tracing::info!(
                                request_id = resp.request_id,
                                accepted = resp.accepted,
                                code = resp.code,
                                "operator response"
                            );
                            let _ = active.send_copy(resp);
                            answered = true;
                        }
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => {
                tracing::warn!("operator server receive: {e:?}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
    Ok(())
}

/// Run the service; returns the process exit code.
pub fn run(cfg: &Config, opts: &RunOptions) -> u8 {
    let term = opts.stop.clone().unwrap_or_else(install_stop_flag);
    if term.load(Ordering::SeqCst) {
        tracing::info!("stop requested before the cycle started: not started, nothing commanded");
        return 0;
    }
    let ipc = match resolve_ipc(cfg) {
        Ok(ipc) => ipc,
        Err(code) => return code,
    };
    let req = rt_request(cfg);
    let rt_cpu = req.cpu;
    if let Some(c) = cfg.rt.cpu
        && req.cpu.is_none()
    {
        tracing::warn!(
            "rt.cpu = {c} does not exist on this machine ({} CPUs): not pinning",
            shield_rt::online_cpus()
        );
    }
    let (_process_report, dma_guard) = shield_rt::apply_process_wide(&req);

    let capacity = (16.0 / cfg.cycle.period_s).clamp(1024.0, 65536.0) as usize;
    let shared = Shared::new(capacity);
    let rt_flags_atomic = Arc::new(AtomicU32::new(0));
    // The keys the emulator (an adapter) and the HMI must share, published
    // before the cycle opens the plant link, so a peer with another period,
    // P_max, V_max or schema refuses us before our first command.
    let node = create_node(&ipc, "rt-controller-supervisor").ok();
    let link_params = publish_link_params(node.as_ref(), cfg);

    let blackbox = blackbox_settings(cfg, opts);
    let (cycle, report) = match start_cycle(cfg, &ipc, req, &shared, &rt_flags_atomic, &blackbox) {
        Ok(started) => started,
        Err(code) => return code,
    };
    log_rt_report(&report);

    let recorder = spawn_recorder(
        Arc::clone(&shared),
        RecorderSettings {
            record: opts.record.clone(),
            ipc: ipc.clone(),
            law: cfg.controller.law,
            kb2: cfg.controller.gains.kb2,
            p_max_n: cfg.controller.interlock.p_max_n,
            metrics_after_s: cfg.simulate.metrics_after_s,
            rt_flags: Arc::clone(&rt_flags_atomic),
            blackbox,
        },
        rt_cpu,
    );
    let op_done = Arc::new(AtomicBool::new(false));
    let op_shared = Arc::clone(&shared);
    let op_ipc = ipc.clone();
    let op_flag = Arc::clone(&op_done);
    let operator = std::thread::Builder::new()
        .name("shield-operator".into())
        .spawn(move || operator_server(op_shared, op_ipc, op_flag));

    Supervisor::new(&shared, node.as_ref(), link_params, cfg.cycle.period_ns()).run(&term, opts);

    let cycle_end = cycle.join().ok().flatten();
    op_done.store(true, Ordering::Release);
    let recorder = recorder
        .map_err(|e| RunError::Spawn("recorder", e))
        .and_then(|h| h.join().map_err(|_| RunError::Panicked("recorder")))
        .and_then(|r| r.map_err(RunError::from));
    let _ = operator.map(|h| h.join());
    drop(dma_guard);
    let rec = match recorder {
        Ok(r) => r,
        Err(e) => {
            tracing::error!("{e}");
            return shield_rt::EXIT_RUNTIME;
        }
    };
    let Some(end) = cycle_end else {
        tracing::error!("the cycle thread failed");
        return shield_rt::EXIT_RUNTIME;
    };
    report_stop(&rec, &end, &report, cfg, opts)
}

/// The iceoryx2 configuration of the prefix and root directory, with the stale
/// nodes of a killed run cleaned; the exit code of a bad configuration.
fn resolve_ipc(cfg: &Config) -> Result<iceoryx2::config::Config, u8> {
    let (tag, ipc) = match shield_protocol::resolve_node_config(&cfg.ipc_prefix, &cfg.ipc_root_dir)
    {
        Ok(r) => (r.tag, r.config),
        Err(e) => {
            tracing::error!("{e}");
            return Err(shield_rt::EXIT_CONFIG);
        }
    };
    let cleaned = ipc::clean_stale_nodes(&ipc);
    tracing::info!(prefix = %tag, root_dir = %ipc.global.root_path(), cleaned_stale_nodes = cleaned, "rt-controller starting: law {}, period {} s", cfg.controller.law.name(), cfg.cycle.period_s);
    Ok(ipc)
}

/// The link parameters this controller publishes for its peers (None, with a
/// warning, when the service cannot be opened).
fn publish_link_params(
    node: Option<&iceoryx2::node::Node<iceoryx2::service::ipc::Service>>,
    cfg: &Config,
) -> Option<LinkParamsPublisher> {
    let keys = cfg.link_keys();
    let ours = LinkParams::ours(
        keys.period_ns(),
        keys.p_max_n,
        keys.velocity_max_mps,
        keys.machine_id.as_str(),
    );
    node.and_then(|n| {
        LinkParamsPublisher::open(n, ours)
            .map_err(|e| tracing::warn!("link parameters not published: {e}"))
            .ok()
    })
}

/// What the cycle thread hands back when it ends.
#[derive(Debug, Clone, Copy)]
struct CycleEnd {
    /// Safe-state entries of the run.
    safe_state_entries: u64,
    /// Samples the link could not receive.
    receive_errors: u64,
    /// Wall time from the first deadline to the end [ns].
    wall_elapsed_ns: u64,
}

/// Starts the cycle thread and waits until it has opened the plant link: its
/// handle and the real-time rights it got, or the exit code of a failed start.
fn start_cycle(
    cfg: &Config,
    ipc: &iceoryx2::config::Config,
    req: RtRequest,
    shared: &Arc<Shared>,
    rt_flags_atomic: &Arc<AtomicU32>,
    blackbox: &Option<recorder::BlackBoxSettings>,
) -> Result<
    (
        std::thread::JoinHandle<Option<CycleEnd>>,
        shield_rt::RtReport,
    ),
    u8,
> {
    let period_ns = cfg.cycle.period_ns();
    let program_cfg = program_config(cfg, cfg.cycle.period_s);
    let snapshot_every = if blackbox.is_some() {
        (cfg.recording.snapshot_every_s / cfg.cycle.period_s)
            .round()
            .max(1.0) as u64
    } else {
        0
    };
    let stop_cycles = (0.2 / cfg.cycle.period_s).ceil() as u64;
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<shield_rt::RtReport, IpcError>>();
    let cycle_shared = Arc::clone(shared);
    let cycle_ipc = ipc.clone();
    let cycle_flags = Arc::clone(rt_flags_atomic);
    let cycle = shield_rt::spawn_rt_thread("shield-cycle", req, move |report| {
        let node = match create_node(&cycle_ipc, "rt-controller") {
            Ok(n) => n,
            Err(e) => {
                let _ = ready_tx.send(Err(e));
                return None;
            }
        };
        let mut link = match ipc::IceoryxLink::open(&node, Duration::from_secs(5)) {
            Ok(l) => l,
            Err(e) => {
                let _ = ready_tx.send(Err(e));
                return None;
            }
        };
        cycle_flags.store(flags_of(&report), Ordering::Relaxed);
        let _ = ready_tx.send(Ok(report));
        let clock = MonotonicClock;
        let now = clock.now_ns();
        // First deadline one period from now, on a whole-period grid.
        let start = (now / period_ns + 1) * period_ns;
        let schedule = Schedule::new(start, period_ns).ok()?;
        let mut program = ControllerProgram::new(program_cfg, start);
        cycle_shared.enable_snapshots(&program, snapshot_every);
        cycle::run_loop(
            &mut program,
            &mut link,
            &clock,
            schedule,
            &cycle_shared,
            &mut NoProbe,
            stop_cycles,
        );
        Some(CycleEnd {
            safe_state_entries: program.controller().interlock().entries(),
            receive_errors: link.receive_errors,
            wall_elapsed_ns: clock.now_ns().saturating_sub(start),
        })
    });
    let cycle = match cycle {
        Ok(h) => h,
        Err(e) => {
            tracing::error!("cannot start the cycle thread: {e}");
            return Err(shield_rt::EXIT_RUNTIME);
        }
    };
    match ready_rx.recv() {
        Ok(Ok(report)) => Ok((cycle, report)),
        Ok(Err(e)) => {
            tracing::error!("cannot open the plant link: {e}");
            let _ = cycle.join();
            Err(shield_rt::EXIT_RUNTIME)
        }
        Err(_) => {
            tracing::error!("the cycle thread ended during start-up");
            Err(shield_rt::EXIT_RUNTIME)
        }
    }
}

/// Logs the real-time rights the cycle got (what failed as a warning).
fn log_rt_report(report: &shield_rt::RtReport) {
    for line in report.summary_lines() {
        if line.contains("failed") || line.contains("FAILED") || line.contains("Failed") {
            tracing::warn!("real-time: {line}");
        } else {
            tracing::info!("real-time: {line}");
        }
    }
    if !report.fifo_ok() || !report.mlock_ok() {
        tracing::warn!(
            "running without full real-time rights: timing figures will be worse than on a tuned host"
        );
    }
}

/// Starts the recorder thread, kept off the cycle's CPU: in kernel mode its file
/// writes and fsyncs would delay the cycle's wake-up on a kernel without full
/// preemption.
fn spawn_recorder(
    shared: Arc<Shared>,
    settings: RecorderSettings,
    rt_cpu: Option<usize>,
) -> std::io::Result<std::thread::JoinHandle<Result<recorder::RecorderReport, RecorderError>>> {
    std::thread::Builder::new()
        .name("shield-recorder".into())
        .spawn(move || {
            if let Some(cpu) = rt_cpu {
                match shield_rt::keep_off_cpu(cpu) {
                    shield_rt::Outcome::Obtained => {
                        tracing::info!("recorder thread kept off CPU {cpu} (the cycle's)")
                    }
                    other => {
                        tracing::warn!("recorder thread shares CPU {cpu} with the cycle: {other:?}")
                    }
                }
            }
            run_recorder(shared, settings)
        })
}

/// The main thread while the cycle runs: the stop (signal or duration), the
/// mirror of the cycle's heartbeat and its monitor, sd_notify (READY at the first
/// good cycle, WATCHDOG while alive, STOPPING), the link parameters and the
/// controller's heartbeat for its peers.
struct Supervisor<'a> {
    shared: &'a Shared,
    notify: Option<SdNotify>,
    ping: Option<Duration>,
    hb_pub: Option<
        iceoryx2::port::publisher::Publisher<iceoryx2::service::ipc::Service, HeartbeatMsg, ()>,
    >,
    link_params: Option<LinkParamsPublisher>,
    hb_arc: Arc<shield_rt::Heartbeat>,
    monitor: HeartbeatMonitor,
    clock: MonotonicClock,
    ready_sent: bool,
    stopping_sent: bool,
    hb_seq: u64,
    last_ping: Instant,
}

impl<'a> Supervisor<'a> {
    fn new(
        shared: &'a Shared,
        node: Option<&iceoryx2::node::Node<iceoryx2::service::ipc::Service>>,
        link_params: Option<LinkParamsPublisher>,
        period_ns: u64,
    ) -> Self {
        let hb_service = node.and_then(|n| {
            open_pubsub::<HeartbeatMsg>(n, SERVICE_HEARTBEAT_CONTROLLER, &QOS_LATEST).ok()
        });
        let hb_pub = hb_service
            .as_ref()
            .and_then(|s| s.publisher_builder().create().ok());
        let hb_arc = Arc::new(shield_rt::Heartbeat::new());
        let clock = MonotonicClock;
        // The monitor watches a mirror of the cycle's counter (the cycle's own
        // heartbeat lives inside `Shared`).
        let monitor = HeartbeatMonitor::new(
            Arc::clone(&hb_arc),
            4 * period_ns.max(50_000_000),
            clock.now_ns(),
        );
        Self {
            shared,
            notify: SdNotify::from_env(),
            ping: SdNotify::watchdog_ping_interval(),
            hb_pub,
            link_params,
            hb_arc,
            monitor,
            clock,
            ready_sent: false,
            stopping_sent: false,
            hb_seq: 0,
            last_ping: Instant::now(),
        }
    }

    /// Every 20 ms until the cycle has finished.
    fn run(mut self, term: &AtomicBool, opts: &RunOptions) {
        let started = Instant::now();
        #[cfg(feature = "test-hooks")]
        let mut stall_armed = opts.debug_stall;
        while !self.shared.finished.load(Ordering::Acquire) {
            std::thread::sleep(Duration::from_millis(20));
            let elapsed = started.elapsed().as_secs_f64();
            #[cfg(feature = "test-hooks")]
            if let Some((after, len)) = stall_armed
                && elapsed >= after
            {
                tracing::warn!("debug: stalling the cycle for {len} s");
                self.shared
                    .stall_ms
                    .store((len * 1e3) as u64, Ordering::Release);
                stall_armed = None;
            }
            let stop_now =
                term.load(Ordering::Acquire) || opts.duration_s.is_some_and(|d| elapsed >= d);
            if stop_now && !self.shared.stop.load(Ordering::Acquire) {
                tracing::info!("stopping: thrust to the safe state");
                self.shared.stop.store(true, Ordering::Release);
            }
            while self.hb_arc.count() < self.shared.heartbeat.count() {
                self.hb_arc.beat();
            }
            let alive = matches!(self.monitor.check(self.clock.now_ns()), Liveness::Alive);
            self.notify_systemd(alive);
            if let Some(p) = self.link_params.as_mut() {
                p.publish(self.clock.now_ns());
            }
            self.publish_heartbeat(alive);
        }
    }

    /// READY at the first good cycle, WATCHDOG while the cycle is alive, STOPPING once.
    fn notify_systemd(&mut self, alive: bool) {
        let Some(n) = &self.notify else {
            return;
        };
        if !self.ready_sent && self.shared.first_good_cycle.load(Ordering::Acquire) {
            let _ = n.ready();
            let _ = n.status("running: law active on plant data");
            self.ready_sent = true;
            tracing::info!("ready: first good cycle ran");
        }
        if let Some(p) = self.ping
            && alive
            && self.last_ping.elapsed() >= p
        {
            let _ = n.watchdog();
            self.last_ping = Instant::now();
        }
        if self.shared.stop.load(Ordering::Acquire) && !self.stopping_sent {
            let _ = n.stopping();
            self.stopping_sent = true;
        }
    }

    /// The controller's heartbeat for its peers, with its process state.
    fn publish_heartbeat(&mut self, alive: bool) {
        let Some(p) = &self.hb_pub else {
            return;
        };
        self.hb_seq += 1;
        let _ = p.send_copy(HeartbeatMsg {
            seq: self.hb_seq,
            t_valid_ns: self.clock.now_ns(),
            schema_version: SCHEMA_VERSION,
            role: Role::Controller.as_u32(),
            pid: std::process::id(),
            state: if self.shared.stop.load(Ordering::Acquire) {
                ProcessState::ShuttingDown.as_u32()
            } else if alive {
                ProcessState::Running.as_u32()
            } else {
                ProcessState::Safe.as_u32()
            },
        });
    }
}

/// The "stopped" log line and the summary file: the exit code.
fn report_stop(
    rec: &recorder::RecorderReport,
    end: &CycleEnd,
    report: &shield_rt::RtReport,
    cfg: &Config,
    opts: &RunOptions,
) -> u8 {
    let mut summary = summary_json(rec, end.safe_state_entries, report, end.receive_errors, cfg);
    summary["wall_elapsed_s"] = num(end.wall_elapsed_ns as f64 * 1e-9);
    let last = rec.last;
    tracing::info!(
        cycles = last.map_or(0, |r| r.timing.executed),
        skipped = last.map_or(0, |r| r.timing.skipped),
        overruns = last.map_or(0, |r| r.timing.overruns),
        wake_p50_ns = rec.wake.percentile(50.0),
        wake_p99_ns = rec.wake.percentile(99.0),
        wake_max_ns = rec.wake.max(),
        "stopped"
    );
    if let Some(path) = &opts.summary {
        let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
        if let Err(e) = std::fs::write(path, text + "\n") {
            tracing::error!("{}: {e}", path.display());
            return shield_rt::EXIT_RUNTIME;
        }
    }
    0
}

/// The black box's settings, when a directory is configured or given.
fn blackbox_settings(cfg: &Config, opts: &RunOptions) -> Option<recorder::BlackBoxSettings> {
    let dir = opts
        .record_dir
        .clone()
        .or_else(|| cfg.recording.dir.as_ref().map(PathBuf::from))?;
    Some(recorder::BlackBoxSettings {
        files: crate::blackbox::writer::writer_config(&cfg.recording, &dir, "shield"),
        info: crate::blackbox::writer::RunInfo {
            kind: "run".into(),
            software_version: crate::blackbox::SOFTWARE_VERSION.into(),
            config_source: cfg.source.clone(),
            config_toml: cfg.text.clone(),
            scenario_toml: String::new(),
            t0_ns: 0,
            wall_offset_ns: 0,
            period_ns: cfg.cycle.period_ns(),
            law: cfg.controller.law.name().into(),
            host: std::fs::read_to_string("/proc/sys/kernel/hostname")
                .map(|h| h.trim().to_string())
                .unwrap_or_default(),
        },
    })
}

fn summary_json(
    rec: &recorder::RecorderReport,
    safe_state_entries: u64,
    report: &shield_rt::RtReport,
    receive_errors: u64,
    cfg: &Config,
) -> Value {
    let last = rec.last;
    let executed = last.map_or(0, |r| r.timing.executed);
    let skipped = last.map_or(0, |r| r.timing.skipped);
    let overruns = last.map_or(0, |r| r.timing.overruns);
    let elapsed_periods = last.map_or(0, |r| r.index + 1);
    let mut o = metrics_json(&rec.metrics);
    let mut put = |k: &str, v: Value| {
        o.insert(k.to_string(), v);
    };
    put("config", json!(cfg.source));
    put("law", json!(cfg.controller.law.name()));
    put("period_s", num(cfg.cycle.period_s));
    put("cycles", json!(executed));
    put("overruns", json!(overruns));
    put("skipped_cycles", json!(skipped));
    put("elapsed_periods", json!(elapsed_periods));
    put("records", json!(rec.records));
    put("rows_written", json!(rec.rows_written));
    put(
        "dropped_records",
        json!(last.map_or(0, |r| r.timing.dropped_records)),
    );
    put("sequence_gaps", json!(last.map_or(0, |r| r.sequence_gaps)));
    put(
        "rejected_measurements",
        json!(last.map_or(0, |r| r.rejected)),
    );
    put("receive_errors", json!(receive_errors));
    put("telemetry_sent", json!(rec.telemetry_sent));
    if let Some(b) = &rec.blackbox {
        put(
            "blackbox",
            json!({
                "cycles": b.cycles,
                "files": b.files,
                "bytes": b.bytes,
                "files_deleted": b.files_deleted,
                "last_file": b.last_file.as_ref().map(|p| p.display().to_string()),
                "dropped_records": b.end.dropped_records,
                "operator_log_dropped": b.end.operator_log_dropped,
                "snapshots_missed": b.end.snapshots_missed,
                "complete": b.end.complete() && b.error.is_none(),
                "error": b.error,
            }),
        );
    }
    put("wake_latency_p50_ns", json!(rec.wake.percentile(50.0)));
    put("wake_latency_p99_ns", json!(rec.wake.percentile(99.0)));
    put("wake_latency_p999_ns", json!(rec.wake.percentile(99.9)));
    put("wake_latency_max_ns", json!(rec.wake.max()));
    put("compute_p50_ns", json!(rec.compute.percentile(50.0)));
    put("compute_p99_ns", json!(rec.compute.percentile(99.0)));
    put("compute_max_ns", json!(rec.compute.max()));
    put("safe_state_entries", json!(safe_state_entries));
    put("rt_fifo", json!(report.fifo_ok()));
    put("rt_mlock", json!(report.mlock_ok()));
    put("rt_affinity", json!(report.affinity_ok()));
    put(
        "rt_cpu_dma_latency",
        json!(report.cpu_dma_latency.is_obtained()),
    );
    put("rt_timer_slack", json!(report.timer_slack.is_obtained()));
    put("rt_report", json!(report.summary_lines()));
    Value::Object(o)
}
