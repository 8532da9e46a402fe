//! `cargo bench -p rt-controller --bench ipc`: command -> measurement round
//! trip in lockstep, iceoryx2 against a loopback UDP socket pair, in one run.
//!
//! The client is one thread set up like the controller's cycle thread
//! (pinned to `rt.cpu`, SCHED_FIFO `rt.fifo_priority`, mlockall, timer
//! slack, cpu_dma_latency held). The peers are pinned to another CPU at
//! SCHED_FIFO `rt.fifo_priority - 10` (set between fork and exec), so the
//! figures measure the transport, not where the scheduler happened to put
//! a normal process next to other load; BENCH_IPC_PEER=plain leaves them
//! unpinned at normal priority, as `plant-emulator --mode lockstep` runs in
//! the stack. One round trip = write a `ThrustCommand`
//! and wait (blocking) for the `PlantMeasurement` that answers it:
//!
//! * `iceoryx2 -> plant-emulator`: the real `plant-emulator --mode
//!   lockstep` process. The client writes the command exactly as the
//!   controller does (blackboard `update_with_copy` + `notify` on
//!   "command ready"), then waits on "measurement ready" and takes the
//!   sample from the measurement subscriber. The emulator integrates one
//!   1 ms plant period per command (about 0.4 us, see the `step` bench).
//! * `iceoryx2 -> echo process`: the same services and calls, answered by a
//!   child process (this bench re-executed) running the plant end every plant
//!   uses (`shield-plant-link`, lockstep) around a plant that does nothing: the
//!   difference to the emulator row is the emulator's physics.
//! * `UDP loopback -> echo process`: a connected 127.0.0.1 UDP socket pair,
//!   the client sends the 40 bytes of a `ThrustCommand`, the echo child
//!   answers with the 72 bytes of a `PlantMeasurement` (the same sizes).
//!
//! Each is measured back to back (N = BENCH_IPC_N, default 20000, after
//! 1000 warm-up trips) and paced at 1 kHz on an absolute grid like the
//! cycle (BENCH_IPC_PACED_N, default 5000; 0 = skip): paced, both sides go
//! idle between trips, as they do in service. Also reported: how long the
//! client's *send* call takes (the share of the cycle's compute time that
//! the command write costs).
//!
//! Children get PR_SET_PDEATHSIG and are stopped (stop message, SIGTERM,
//! SIGKILL) when the bench ends or panics.

use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use rt_controller::config::Config;
use shield_plant_link::{
    GateSettings, Pacing, PlantEndSettings, PlantIo, RunOptions, Sample, remove_stale_nodes, serve,
};
use shield_protocol::{
    CommandMode, EVENT_COMMAND_READY, EVENT_MEASUREMENT_READY, IsolatedDomain, PlantMeasurement,
    QOS_LATEST, Role, SCHEMA_VERSION, SERVICE_COMMAND, SERVICE_MEASUREMENT, SHIELD_IPC_PREFIX,
    ThrustCommand, create_board, create_node, node_config_with_prefix, open_event, open_pubsub,
};
use shield_rt::{
    Clock, LatencyHistogram, MonotonicClock, RtRequest, apply_process_wide, sleep_until_ns,
    spawn_rt_thread,
};

/// Env var that turns this executable into an echo child.
const ROLE_ENV: &str = "SHIELD_BENCH_IPC_ROLE";
/// A command with this mode tells an echo child to exit.
const STOP_MODE: u32 = 0xdead;
const WARMUP: usize = 1000;

// ---------------------------------------------------------------- children

/// A child process stopped when dropped (normal end, error or panic).
struct Guarded {
    name: &'static str,
    child: Option<Child>,
}

impl Guarded {
    fn spawn(name: &'static str, cmd: &mut Command) -> Result<Self, String> {
        let child = cmd
            .spawn()
            .map_err(|e| format!("cannot start {name}: {e}"))?;
        Ok(Self {
            name,
            child: Some(child),
        })
    }

    /// Give the child `grace` to exit by itself, then SIGTERM, then SIGKILL.
    fn stop(&mut self, grace: Duration) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        let wait = |c: &mut Child, d: Duration| {
            let end = Instant::now() + d;
            while Instant::now() < end {
                if let Ok(Some(_)) = c.try_wait() {
                    return true;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            false
        };
        if wait(&mut child, grace) {
            return;
        }
        if let Ok(pid) = libc::pid_t::try_from(child.id()) {
            // SAFETY: kill has no memory-safety preconditions; the pid is our
            // un-reaped child.
            unsafe { libc::kill(pid, libc::SIGTERM) };
        }
        if !wait(&mut child, Duration::from_secs(5)) {
            eprintln!("{}: did not stop on SIGTERM, killing", self.name);
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for Guarded {
    fn drop(&mut self) {
        self.stop(Duration::ZERO);
    }
}

/// In a child: die with the parent (a panicking bench never leaves echoes).
fn die_with_parent() {
    // SAFETY: prctl(PR_SET_PDEATHSIG) takes plain integers.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) };
}

// ---------------------------------------------------------------- messages

fn command(seq: u64, f_u_n: f64) -> ThrustCommand {
    ThrustCommand {
        seq,
        t_valid_ns: MonotonicClock.now_ns(),
        schema_version: SCHEMA_VERSION,
        mode: CommandMode::Normal.as_u32(),
        f_u_n,
        answers_measurement_seq: seq,
    }
}

/// Raw bytes of a wire message (repr(C), no padding: asserted by the
/// protocol's `message!` macro).
fn bytes_of<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: T is a padding-free repr(C) message of u64/f64/u32 fields, so
    // every byte is initialised; the slice borrows `v`.
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), size_of::<T>()) }
}

/// A wire message from raw bytes (any bit pattern is a valid value).
fn from_bytes<T: Copy + Default>(b: &[u8]) -> T {
    let mut v = T::default();
    let n = b.len().min(size_of::<T>());
    // SAFETY: T is plain u64/f64/u32 fields (every bit pattern valid); at
    // most size_of::<T>() bytes are copied into it.
    unsafe { std::ptr::copy_nonoverlapping(b.as_ptr(), (&mut v as *mut T).cast::<u8>(), n) };
    v
}

// ---------------------------------------------------------------- echo roles

/// iceoryx2 echo: the plant end every plant uses (`shield-plant-link`, lockstep, as
/// `plant-emulator --mode lockstep`) around a plant that does nothing: its actuator
/// applies the command and its sensors read zero. Stops on SIGTERM (the client's stop
/// command is a mode no plant end accepts: rejected and counted).
fn echo_iceoryx2() -> Result<(), String> {
    struct Echo(f64);
    impl PlantIo for Echo {
        type Error = std::convert::Infallible;
        fn write_thrust(&mut self, f_u_n: f64) -> Result<(), Self::Error> {
            self.0 = f_u_n;
            Ok(())
        }
        fn read_sensors(&mut self) -> Result<Sample, Self::Error> {
            Ok(Sample::new(0.0, 0.0, self.0))
        }
    }
    let term = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        let _ = signal_hook::flag::register(sig, Arc::clone(&term));
    }
    let tag = std::env::var(SHIELD_IPC_PREFIX).map_err(|_| "no SHIELD_IPC_PREFIX")?;
    let iox = node_config_with_prefix(&tag).map_err(|e| e.to_string())?;
    let cfg = Config::embedded_default();
    let settings = PlantEndSettings {
        node_name: "bench-echo".into(),
        role: Role::Emulator,
        // A long timeout: the client pauses between cases.
        gate: GateSettings::new(
            cfg.controller.interlock.p_max_n,
            10.0,
            cfg.emulator.safe_thrust_n,
        )
        .map_err(|e| e.to_string())?,
        pacing: Pacing::Lockstep,
        link: None,
        emulated: true,
    };
    let opts = RunOptions {
        period_ns: (cfg.cycle.period_s * 1e9).round() as u64,
        duration_ns: None,
    };
    serve(&iox, settings, &mut Echo(0.0), &opts, &term)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// UDP echo: prints its port, answers each command with a measurement.
fn echo_udp() -> Result<(), String> {
    let sock = UdpSocket::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    let port = sock.local_addr().map_err(|e| e.to_string())?.port();
    println!("{port}");
    let _ = std::io::Write::flush(&mut std::io::stdout());
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .map_err(|e| e.to_string())?;
    let mut buf = [0u8; 256];
    let mut seq = 0;
    loop {
        let (n, from) = sock.recv_from(&mut buf).map_err(|e| e.to_string())?;
        let cmd: ThrustCommand = from_bytes(&buf[..n]);
        if cmd.mode == STOP_MODE {
            return Ok(());
        }
        seq += 1;
        let m = PlantMeasurement {
            seq,
            t_valid_ns: MonotonicClock.now_ns(),
            cmd_seq_applied: cmd.seq,
            f_u_applied_n: cmd.f_u_n,
            ..PlantMeasurement::default()
        };
        sock.send_to(bytes_of(&m), from)
            .map_err(|e| e.to_string())?;
    }
}

// ---------------------------------------------------------------- client

/// One transport as the client sees it.
trait Exchange {
    /// Write command `seq` (the timed "send" part).
    fn send(&mut self, seq: u64) -> Result<(), String>;
    /// Block until the answer to `seq` is in.
    fn wait(&mut self, seq: u64) -> Result<(), String>;
    /// Tell the peer to stop (echo children exit on it).
    fn stop_peer(&mut self);
}

/// The controller's side of the link, as in `rt-controller run`.
struct IoxClient {
    entry: iceoryx2::port::writer::EntryHandleMut<ipc::Service, u64, ThrustCommand>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, PlantMeasurement, ()>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    f_u_n: f64,
    _writer: iceoryx2::port::writer::Writer<ipc::Service, u64>,
    _board: shield_protocol::Board,
    _node: Node<ipc::Service>,
}

impl IoxClient {
    fn open(cfg: &iceoryx2::config::Config, f_u_n: f64) -> Result<Self, String> {
        let node = create_node(cfg, "bench-client").map_err(|e| e.to_string())?;
        let ms = open_pubsub::<PlantMeasurement>(&node, SERVICE_MEASUREMENT, &QOS_LATEST)
            .map_err(|e| e.to_string())?;
        let subscriber = ms
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let board = create_board(&node, SERVICE_COMMAND, ThrustCommand::default())
            .map_err(|e| e.to_string())?;
        let writer = board
            .writer_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let entry = writer
            .entry::<ThrustCommand>(&0)
            .map_err(|e| format!("{e:?}"))?;
        let notifier = open_event(&node, EVENT_COMMAND_READY)
            .map_err(|e| e.to_string())?
            .notifier_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        let listener = open_event(&node, EVENT_MEASUREMENT_READY)
            .map_err(|e| e.to_string())?
            .listener_builder()
            .create()
            .map_err(|e| format!("{e:?}"))?;
        Ok(Self {
            entry,
            notifier,
            subscriber,
            listener,
            f_u_n,
            _writer: writer,
            _board: board,
            _node: node,
        })
    }
}

impl Exchange for IoxClient {
    fn send(&mut self, seq: u64) -> Result<(), String> {
        self.entry.update_with_copy(command(seq, self.f_u_n));
        self.notifier
            .notify()
            .map_err(|e| format!("notify: {e:?}"))?;
        Ok(())
    }

    fn wait(&mut self, seq: u64) -> Result<(), String> {
        let end = Instant::now() + Duration::from_secs(1);
        loop {
            while let Some(s) = self
                .subscriber
                .receive()
                .map_err(|e| format!("receive: {e:?}"))?
            {
                if s.cmd_seq_applied >= seq {
                    return Ok(());
                }
            }
            if Instant::now() > end {
                return Err(format!("no answer to command {seq} within 1 s"));
            }
            self.listener
                .timed_wait(|_| {}, Duration::from_millis(100))
                .map_err(|e| format!("wait: {e:?}"))?;
        }
    }

    fn stop_peer(&mut self) {
        let mut c = command(u64::MAX / 2, self.f_u_n);
        c.mode = STOP_MODE;
        self.entry.update_with_copy(c);
        let _ = self.notifier.notify();
    }
}

struct UdpClient {
    sock: UdpSocket,
    f_u_n: f64,
    buf: [u8; 256],
}

impl UdpClient {
    fn connect(port: u16, f_u_n: f64) -> Result<Self, String> {
        let sock = UdpSocket::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
        sock.connect(("127.0.0.1", port))
            .map_err(|e| e.to_string())?;
        sock.set_read_timeout(Some(Duration::from_secs(1)))
            .map_err(|e| e.to_string())?;
        Ok(Self {
            sock,
            f_u_n,
            buf: [0; 256],
        })
    }
}

impl Exchange for UdpClient {
    fn send(&mut self, seq: u64) -> Result<(), String> {
        let c = command(seq, self.f_u_n);
        self.sock
            .send(bytes_of(&c))
            .map_err(|e| format!("send: {e}"))?;
        Ok(())
    }

    fn wait(&mut self, seq: u64) -> Result<(), String> {
        loop {
            let n = self
                .sock
                .recv(&mut self.buf)
                .map_err(|e| format!("recv (command {seq}): {e}"))?;
            if n != size_of::<PlantMeasurement>() {
                return Err(format!("answer of {n} bytes"));
            }
            let m: PlantMeasurement = from_bytes(&self.buf[..n]);
            if m.cmd_seq_applied >= seq {
                return Ok(());
            }
        }
    }

    fn stop_peer(&mut self) {
        let mut c = command(0, self.f_u_n);
        c.mode = STOP_MODE;
        let _ = self.sock.send(bytes_of(&c));
    }
}

#[derive(Debug, Default)]
struct Stats {
    rtt: LatencyHistogram,
    send: LatencyHistogram,
}

/// `n` round trips; paced = one per period on an absolute grid.
fn measure(
    x: &mut dyn Exchange,
    seq: &mut u64,
    n: usize,
    period_ns: Option<u64>,
) -> Result<Stats, String> {
    let clock = MonotonicClock;
    let mut st = Stats::default();
    let mut next = clock.now_ns();
    for _ in 0..n {
        if let Some(p) = period_ns {
            next = (next / p + 1) * p;
            sleep_until_ns(next);
        }
        *seq += 1;
        let t0 = clock.now_ns();
        x.send(*seq)?;
        let t1 = clock.now_ns();
        x.wait(*seq)?;
        let t2 = clock.now_ns();
        st.send.record(t1 - t0);
        st.rtt.record(t2 - t0);
    }
    Ok(st)
}

/// Until the peer answers (it may still be opening its ports).
fn first_contact(x: &mut dyn Exchange, seq: &mut u64) -> Result<(), String> {
    let end = Instant::now() + Duration::from_secs(15);
    loop {
        *seq += 1;
        x.send(*seq)?;
        match x.wait(*seq) {
            Ok(()) => return Ok(()),
            Err(_) if Instant::now() < end => {}
            Err(e) => return Err(format!("peer never answered: {e}")),
        }
    }
}

struct Case {
    transport: &'static str,
    peer: &'static str,
    pacing: String,
    n: usize,
    stats: Stats,
}

/// The pacing column of a paced case.
fn paced_label(n: usize) -> String {
    format!("1 kHz ({} s)", n as f64 / 1000.0)
}

fn run_cases(
    x: &mut dyn Exchange,
    s: &Settings,
    transport: &'static str,
    peer: &'static str,
) -> Result<Vec<Case>, String> {
    let mut seq = 0;
    first_contact(x, &mut seq)?;
    measure(x, &mut seq, WARMUP, None)?;
    let mut out = vec![Case {
        transport,
        peer,
        pacing: "back to back".into(),
        n: s.n,
        stats: measure(x, &mut seq, s.n, None)?,
    }];
    if s.paced_n > 0 {
        out.push(Case {
            transport,
            peer,
            pacing: paced_label(s.paced_n),
            n: s.paced_n,
            stats: measure(x, &mut seq, s.paced_n, Some(s.period_ns))?,
        });
    }
    Ok(out)
}

// ---------------------------------------------------------------- parent

#[derive(Debug, Clone)]
struct Settings {
    /// Peers pinned to this CPU at this SCHED_FIFO priority; None = plain
    /// (normal scheduling, unpinned, as `plant-emulator --mode lockstep`).
    peer: Option<(usize, i32)>,
    n: usize,
    paced_n: usize,
    period_ns: u64,
    f_u_n: f64,
    rt: RtRequest,
    cfg: Config,
}

fn env_usize(name: &str, default: usize) -> Result<usize, String> {
    match std::env::var(name) {
        Ok(v) => v.parse().map_err(|_| format!("{name}={v:?}: not a count")),
        Err(_) => Ok(default),
    }
}

fn settings() -> Result<Settings, String> {
    let cfg = Config::embedded_default();
    let r = &cfg.rt;
    let client_cpu = r.cpu.filter(|&c| c < shield_rt::online_cpus());
    let peer_cpu = (0..shield_rt::online_cpus()).find(|&c| Some(c) != client_cpu);
    let plain = std::env::var("BENCH_IPC_PEER").is_ok_and(|v| v == "plain");
    let peer = match (plain, peer_cpu, r.fifo_priority) {
        (false, Some(c), Some(p)) => Some((c, (p - 10).max(1))),
        _ => None,
    };
    Ok(Settings {
        peer,
        n: env_usize("BENCH_IPC_N", 20_000)?.max(1),
        paced_n: env_usize("BENCH_IPC_PACED_N", 5_000)?,
        period_ns: (cfg.cycle.period_s * 1e9).round() as u64,
        f_u_n: cfg.controller.f_u0_n,
        rt: RtRequest {
            cpu: r.cpu.filter(|&c| c < shield_rt::online_cpus()),
            fifo_priority: r.fifo_priority,
            lock_memory: r.lock_memory,
            prefault_stack_bytes: r.prefault_stack_bytes,
            timer_slack_ns: r.timer_slack_ns,
            hold_cpu_dma_latency: r.hold_cpu_dma_latency,
        },
        cfg,
    })
}

/// Start a peer on its own CPU at SCHED_FIFO (set between fork and exec, so
/// the plant-emulator binary needs no option for it).
fn place_peer(cmd: &mut Command, peer: Option<(usize, i32)>) {
    use std::os::unix::process::CommandExt;
    let Some((cpu, prio)) = peer else {
        return;
    };
    // SAFETY: the closure runs between fork and exec; it only fills plain
    // structs on the stack and makes two syscalls (async-signal-safe), no
    // allocation, no locks.
    unsafe {
        cmd.pre_exec(move || {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            let param = libc::sched_param {
                sched_priority: prio,
            };
            if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

/// SIGTERM to the child if this bench dies without its destructors.
fn term_with_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: the closure runs between fork and exec and only calls prctl
    // with integer arguments (async-signal-safe, no allocation).
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

fn emulator_binary() -> Result<PathBuf, String> {
    let controller = PathBuf::from(env!("CARGO_BIN_EXE_rt-controller"));
    let dir = controller.parent().ok_or("no target directory")?;
    if let Some(cargo) = std::env::var_os("CARGO") {
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
        let ok = Command::new(cargo)
            .args([
                "build",
                "--quiet",
                "--profile",
                "bench",
                "-p",
                "plant-emulator",
            ])
            .arg("--manifest-path")
            .arg(&manifest)
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            eprintln!("warning: building plant-emulator failed; using the existing binary");
        }
    }
    let emu = dir.join("plant-emulator");
    if emu.exists() {
        Ok(emu)
    } else {
        Err(format!(
            "{} missing: cargo build --release --bins",
            emu.display()
        ))
    }
}

/// Run `f` on a thread set up like the controller's cycle thread.
fn on_rt_thread<T: Send + 'static>(
    s: &Settings,
    f: impl FnOnce() -> Result<T, String> + Send + 'static,
) -> Result<T, String> {
    let h = spawn_rt_thread("bench-ipc-client", s.rt.clone(), move |report| {
        if !report.fifo_ok() {
            eprintln!(
                "warning: client without SCHED_FIFO: {:?}",
                report.summary_lines()
            );
        }
        f()
    })
    .map_err(|e| e.to_string())?;
    h.join().map_err(|_| "client thread panicked".to_string())?
}

fn iceoryx2_vs(
    s: &Settings,
    peer: &'static str,
    mut child_cmd: Command,
) -> Result<Vec<Case>, String> {
    let domain = IsolatedDomain::new("bench-ipc").map_err(|e| e.to_string())?;
    let cfg = domain.config().clone();
    let tag = domain.tag().to_string();
    child_cmd.env(SHIELD_IPC_PREFIX, &tag);
    // Spawned from this (normal) thread: a child forked from the client
    // thread would inherit its CPU pinning and SCHED_FIFO. The peer polls
    // for the command board, which the client creates (as the controller).
    let mut child = Guarded::spawn(peer, &mut child_cmd)?;
    let s2 = s.clone();
    let res = on_rt_thread(s, move || {
        let mut client = IoxClient::open(&cfg, s2.f_u_n)?;
        let r = run_cases(
            &mut client,
            &s2,
            "iceoryx2 (blackboard + event / pub-sub + event)",
            peer,
        );
        client.stop_peer();
        r
    });
    child.stop(Duration::from_millis(500));
    remove_stale_nodes(domain.config());
    drop(domain);
    res
}

fn udp_vs_echo(s: &Settings) -> Result<Vec<Case>, String> {
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let mut cmd = Command::new(exe);
    cmd.env(ROLE_ENV, "udp").stdout(Stdio::piped());
    place_peer(&mut cmd, s.peer);
    let mut child = Guarded::spawn("udp echo", &mut cmd)?;
    let out = child
        .child
        .as_mut()
        .and_then(|c| c.stdout.take())
        .ok_or("udp echo: no stdout")?;
    let mut line = String::new();
    BufReader::new(out)
        .read_line(&mut line)
        .map_err(|e| e.to_string())?;
    let port: u16 = line
        .trim()
        .parse()
        .map_err(|_| format!("udp echo said {line:?}"))?;
    let s2 = s.clone();
    let res = on_rt_thread(s, move || {
        let mut c = UdpClient::connect(port, s2.f_u_n)?;
        let r = run_cases(
            &mut c,
            &s2,
            "UDP loopback (connected sockets)",
            "echo process",
        );
        c.stop_peer();
        r
    });
    child.stop(Duration::from_millis(500));
    res
}

fn fmt_us(ns: u64) -> String {
    let us = ns as f64 * 1e-3;
    if us < 1000.0 {
        format!("{us:.1} us")
    } else {
        format!("{:.2} ms", us * 1e-3)
    }
}

fn sh(cmd: &str) -> String {
    Command::new("sh")
        .args(["-c", cmd])
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

fn main() {
    match std::env::var(ROLE_ENV).as_deref() {
        Ok("iceoryx2") => {
            die_with_parent();
            if let Err(e) = echo_iceoryx2() {
                eprintln!("iceoryx2 echo: {e}");
                std::process::exit(1);
            }
            return;
        }
        Ok("udp") => {
            die_with_parent();
            if let Err(e) = echo_udp() {
                eprintln!("udp echo: {e}");
                std::process::exit(1);
            }
            return;
        }
        _ => {}
    }
    // `cargo test --benches` runs this without `--bench`: skip the real work.
    if !std::env::args().any(|a| a == "--bench") {
        println!("ipc bench: skipped (run it with `cargo bench -p rt-controller --bench ipc`)");
        return;
    }
    let s = match settings() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let (_report, _dma) = apply_process_wide(&s.rt);
    println!(
        "machine: {} CPUs, {}, kernel {}, load average {}",
        sh("nproc"),
        sh("grep -m1 'model name' /proc/cpuinfo | cut -d: -f2-"),
        sh("uname -r"),
        sh("cut -d' ' -f1-3 /proc/loadavg")
    );
    println!("date: {}", sh("date -u '+%Y-%m-%d %H:%M UTC'"));
    println!(
        "client: CPU {:?}, SCHED_FIFO {:?} (as the cycle thread); peers: {}; ThrustCommand {} B, PlantMeasurement {} B; {WARMUP} warm-up trips",
        s.rt.cpu,
        s.rt.fifo_priority,
        match s.peer {
            Some((c, p)) => format!("pinned to CPU {c}, SCHED_FIFO {p}"),
            None => "normal scheduling, unpinned (BENCH_IPC_PEER=plain)".into(),
        },
        size_of::<ThrustCommand>(),
        size_of::<PlantMeasurement>()
    );
    println!();

    let mut cases: Vec<Result<Vec<Case>, String>> = Vec::new();
    match emulator_binary() {
        Ok(emu) => {
            let mut cmd = Command::new(emu);
            term_with_parent(&mut cmd);
            place_peer(&mut cmd, s.peer);
            // Ends by itself, should every other stop fail; SIGTERM if we die.
            let budget = 120 + 2 * (s.n + s.paced_n) / 1000;
            cmd.args(["--mode", "lockstep", "--duration"])
                .arg(budget.to_string())
                .env("RUST_LOG", "warn")
                .stdout(Stdio::null())
                .stderr(Stdio::null());
            cases.push(iceoryx2_vs(&s, "plant-emulator (lockstep)", cmd));
        }
        Err(e) => cases.push(Err(e)),
    }
    match std::env::current_exe() {
        Ok(exe) => {
            let mut cmd = Command::new(exe);
            cmd.env(ROLE_ENV, "iceoryx2").stdout(Stdio::null());
            place_peer(&mut cmd, s.peer);
            cases.push(iceoryx2_vs(&s, "echo process", cmd));
        }
        Err(e) => cases.push(Err(e.to_string())),
    }
    cases.push(udp_vs_echo(&s));
    let _ = &s.cfg;

    println!(
        "| transport | peer | pacing | N | RTT p50 | RTT p90 | RTT p99 | RTT p99.9 | RTT max | send call p50 | send call p99 |"
    );
    println!("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut p50 = std::collections::BTreeMap::new();
    for r in &cases {
        match r {
            Ok(v) => {
                for c in v {
                    let h = &c.stats.rtt;
                    println!(
                        "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                        c.transport,
                        c.peer,
                        c.pacing,
                        c.n,
                        fmt_us(h.percentile(50.0)),
                        fmt_us(h.percentile(90.0)),
                        fmt_us(h.percentile(99.0)),
                        fmt_us(h.percentile(99.9)),
                        fmt_us(h.max()),
                        fmt_us(c.stats.send.percentile(50.0)),
                        fmt_us(c.stats.send.percentile(99.0)),
                    );
                    p50.insert(
                        (c.pacing.clone(), c.transport.starts_with("UDP"), c.peer),
                        (h.percentile(50.0), h.percentile(99.0)),
                    );
                }
            }
            Err(e) => println!("| FAILED: {e} | | | | | | | | | | |"),
        }
    }
    println!();
    for pacing in ["back to back".to_string(), paced_label(s.paced_n)] {
        let iox = p50.get(&(pacing.clone(), false, "echo process"));
        let udp = p50.get(&(pacing.clone(), true, "echo process"));
        if let (Some(a), Some(b)) = (iox, udp) {
            println!(
                "{pacing}: iceoryx2 / UDP (both to an echo process): p50 {:.2}, p99 {:.2}",
                a.0 as f64 / b.0 as f64,
                a.1 as f64 / b.1 as f64
            );
        }
    }
}
